"""``cmmvision monitor``: the live monitor on a camera and a CMM position stream.

Validates the inputs and delegates to :mod:`cmmvision.monitor.loop`.  With a
recorded camera (image folder, video) and ``--positions LOG`` the run is a
replay at full speed (``--speed 0``, the default for recordings) or paced at
``--speed`` times real time; a device camera, ``--cmm`` or ``--camera sim``
with ``--speed`` > 0 run live.  Results: one line per status change (one per
position with ``--each-position``), then a summary line; text, or JSON lines
with ``--json``.  Exit 0 when the run ended without a ``stop``, 1 when some
position was a ``stop``, 2 for bad input.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from cmmvision.cli import exit_codes, pass_console
from cmmvision.cli.console import Console
from cmmvision.cli.options import POSITION_TIMEOUT_S, address, fps_option, frame_timeout_option
from cmmvision.cli.signals import sigterm_as_interrupt
from cmmvision.exceptions import InputError

if TYPE_CHECKING:
    from collections.abc import Callable

    from cmmvision.calibration.result import Calibration
    from cmmvision.collision.scene import Scene


MONITOR_EPILOG = """\b
Prints one line per status change (clear, warn, stop, blind), then a summary
line; --each-position prints one line per position instead; --json makes
every line a JSON object (the summary: {"summary": true, ...}).  Ctrl-C or
SIGTERM ends a run cleanly: the summary so far (marked interrupted), the
recording closed.

""" + exit_codes("the run ended without a stop", "some position was a stop")


@click.command(epilog=MONITOR_EPILOG)
@click.option("--scene", "scene_path", type=click.Path(path_type=Path), required=True,
              help="The cell's scene.toml.")
@click.option("--calibration", "calibration_path", type=click.Path(path_type=Path),
              required=True, help="calibration.json (its camera.yaml is found beside it).")
@click.option("--camera", "camera_spec", default=None,
              help="A device index, a video file, an image folder, or 'sim'.")
@click.option("--reference", type=click.Path(path_type=Path), default=None,
              help="Image of the empty table (finds unknown obstacles; --camera sim renders one).")
@click.option("--cmm", "cmm", default=None, help="HOST:PORT of an I++ DME server.")
@click.option("--positions", "positions_path", type=click.Path(path_type=Path), default=None,
              help="A recorded position log (CSV t_s,x,y,z or JSON lines).")
@click.option("--rerun", "rerun_path", type=click.Path(path_type=Path), default=None,
              help="Save the Rerun recording to this .rrd file.")
@click.option("--rerun-connect", is_flag=True, help="Stream to a running Rerun viewer.")
@click.option("--duration", "duration_s", type=float, default=None,
              help="Stop after this many seconds.")
@frame_timeout_option("makes the monitor blind (and a guard in front of it refuse motion)")
@click.option("--position-timeout", "position_timeout_s", type=float,
              default=POSITION_TIMEOUT_S, show_default=True,
              help="No CMM position for this long makes it blind, s.")
@click.option("--decel", "decel_mm_s2", type=float, default=500.0, show_default=True,
              help="Braking deceleration, mm/s^2.")
@click.option("--reaction", "reaction_s", type=float, default=0.05, show_default=True,
              help="Reaction time before braking, s.")
@fps_option()
@click.option("--speed", type=float, default=None,
              help="Pace of recorded timestamps (1 = real time, 0 = as fast as possible; "
                   "default 0 for recordings, 1 otherwise).")
@click.option("--each-position", is_flag=True,
              help="One line per CMM position (default: per status change).")
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="The main output: write the lines (as JSON lines, with the summary) "
                   "to this file.")
@click.option("--watch", "watch_name", default=None, metavar="OBJECT",
              help="A scene object whose marker is fixed in the camera's view: re-measured "
                   "in every frame, it marks the camera stale when it moves (knocked); "
                   "default: the watch of the scene's [[camera]] with this calibration.")
@click.option("--sim-knock", "sim_knock_s", type=float, default=None, metavar="SECONDS",
              help="With --camera sim: knock the simulated camera by 0.5 deg this many "
                   "seconds into the run.")
@pass_console
def monitor(console: Console, scene_path: Path, calibration_path: Path, camera_spec: str | None,
            reference: Path | None, cmm: str | None, positions_path: Path | None,
            rerun_path: Path | None, rerun_connect: bool, duration_s: float | None,
            frame_timeout_s: float, position_timeout_s: float, decel_mm_s2: float,
            reaction_s: float, fps: float, speed: float | None, each_position: bool,
            out: Path | None, watch_name: str | None = None,
            sim_knock_s: float | None = None) -> int:
    """Watch a running CMM: clearance now and over the braking envelope, per position.

    Needs a position source (--cmm or --positions).
    """
    from cmmvision.calibration.result import load_calibration
    from cmmvision.collision.scene import load_scene
    from cmmvision.collision.world import World
    from cmmvision.monitor import sources as src
    from cmmvision.monitor.loop import Monitor, MonitorConfig, RunStats, replay, run_live
    from cmmvision.monitor.policy import BrakingModel, Watchdogs
    from cmmvision.tracking.tracker import WorkspaceTracker
    from cmmvision.viz.rerun_log import Recorder

    if (cmm is None) == (positions_path is None):
        raise InputError("give exactly one position source", where="--cmm / --positions",
                         expected="--cmm HOST:PORT or --positions LOG")
    if rerun_path is not None and rerun_connect:
        raise InputError("both --rerun and --rerun-connect", where="--rerun",
                         expected="one of them")
    for name, val in (("--frame-timeout", frame_timeout_s),
                      ("--position-timeout", position_timeout_s), ("--decel", decel_mm_s2),
                      ("--fps", fps)):
        if not val > 0:
            raise InputError(f"{name} {val}", where=name, expected="a positive number")
    if reaction_s < 0:
        raise InputError(f"--reaction {reaction_s}", where="--reaction", expected=">= 0")
    if speed is not None and speed < 0:
        raise InputError(f"--speed {speed}", where="--speed", expected=">= 0")
    if duration_s is not None and not duration_s > 0:
        raise InputError(f"--duration {duration_s}", where="--duration",
                         expected="a positive number of seconds")
    cmm_at = address(cmm, "--cmm", connect=True) if cmm is not None else None
    scene = load_scene(scene_path)
    cal = load_calibration(calibration_path)
    samples = src.read_position_log(positions_path) if positions_path is not None else None

    monitor_ref: list[Any] = []

    def current_tip() -> Any:
        m = monitor_ref[0]
        return None if m.last_position is None else m.last_position.tip_mm

    camera: Any = None
    ref_img = None
    if camera_spec is not None:
        live_sim = samples is None or (speed is not None and speed > 0)
        camera, ref_img = open_camera_source(camera_spec, scene, cal, current_tip, fps=fps,
                                             live=live_sim, reference=reference,
                                             knock_at_s=sim_knock_s)
    elif sim_knock_s is not None:
        raise InputError("--sim-knock without --camera sim", where="--sim-knock",
                         expected="--camera sim")
    self_check = None
    if watch_name is None and camera_spec is not None:  # the scene's [[camera]] may name one
        here = calibration_path.resolve()
        watch_name = next((c.watch for c in scene.cameras
                           if c.watch is not None and c.calibration == here), None)
    if watch_name is not None:
        from cmmvision.monitor.watch import self_check_for

        if camera_spec is None:
            raise InputError("--watch without --camera", where="--watch",
                             expected="a camera to watch")
        self_check = self_check_for(scene, watch_name, cal, calibration_path,
                                    camera_name=getattr(cal, "camera_name", None)
                                    or calibration_path.stem)
    world = World.from_scene(scene)
    tracker = WorkspaceTracker(scene, cal, reference_image=ref_img) if camera is not None \
        else None
    if camera is None:
        console.info("no --camera: the world stays as the scene file says")
    recorder = Recorder.for_command("monitor", rerun_path, connect=rerun_connect)
    config = MonitorConfig(braking=BrakingModel(decel_mm_s2, reaction_s),
                           watchdogs=Watchdogs(frame_timeout_s, position_timeout_s))
    stops = 0
    counts = {"clear": 0, "warn": 0, "stop": 0, "blind": 0}
    min_clearance = float("inf")

    try:
        sink = None if out is None else out.open("w", encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot write: {exc.strerror}", file=out, where="--out") from None

    def emit(row: dict[str, Any]) -> None:
        _print_position(console, row)
        if sink is not None:
            sink.write(json.dumps(row, separators=(", ", ": ")) + "\n")

    def on_status(report: Any) -> None:
        if not each_position:
            emit({"event": "status", **report.to_json()})

    def on_report(r: Any) -> None:
        nonlocal stops, min_clearance
        counts[r.status] += 1
        stops += r.verdict.status == "stop"
        min_clearance = min(min_clearance, r.verdict.clearance_mm)
        if each_position:
            emit(r.to_json())

    mon = Monitor(scene, world, tracker=tracker, recorder=recorder, config=config,
                  on_status=on_status, on_report=on_report, self_check=self_check)
    monitor_ref.append(mon)
    stats = RunStats()
    interrupted = False
    try:
        recorded = (samples is not None and (camera is None or not getattr(camera, "live", True)))
        pace = (0.0 if recorded else 1.0) if speed is None else speed
        with sigterm_as_interrupt():  # SIGTERM stops as Ctrl-C: summary, recording closed
            if recorded and pace == 0:
                frames = src.frames_of(camera) if camera is not None else ()
                replay(mon, frames, samples or (), duration_s=duration_s, stats=stats)
            else:
                positions: Any
                if cmm_at is not None:
                    positions = src.IppPositions(*cmm_at)
                else:
                    positions = samples
                asyncio.run(run_live(mon, camera, positions, duration_s=duration_s,
                                     speed=pace or 1.0, stats=stats))
    except KeyboardInterrupt:
        interrupted = True
        console.info("stopped")
    except OSError as exc:
        raise InputError(f"cannot connect: {exc}", where="--cmm", expected="a reachable "
                         "I++ DME server") from None
    finally:
        if camera is not None:
            camera.close()
        mon.close()
    summary = {"summary": True, **stats.summary(), "statuses": counts,
               "min_clearance_mm": None if min_clearance == float("inf")
               else round(min_clearance, 4),
               "events": len(mon.events), "ok": stops == 0}
    if interrupted:
        summary["interrupted"] = True
    if mon.stale_cameras:
        summary["stale_cameras"] = mon.stale_cameras
        for why in mon.stale_cameras.values():
            console.warn(why)
    if sink is not None:
        sink.write(json.dumps(summary, separators=(", ", ": ")) + "\n")
        sink.close()
    if console.as_json:
        console.out(json.dumps(summary, separators=(", ", ": ")))
    else:
        mc = summary["min_clearance_mm"]
        console.out(f"{summary.get('positions', 0)} positions, {summary.get('frames', 0)} "
                    f"frames: {counts['clear']} clear, {counts['warn']} warn, "
                    f"{counts['stop']} stop, {counts['blind']} blind; minimum clearance "
                    f"{'-' if mc is None else f'{mc:.3f} mm'}"
                    + ("" if stops == 0 else ": STOPPED")
                    + (" (interrupted)" if interrupted else ""))
    if rerun_path is not None:
        console.info(f"recording: {rerun_path}")
    return 0 if stops == 0 else 1


def _print_position(console: Console, row: dict[str, Any]) -> None:
    """One line of the monitor's result: JSON with --json, else text."""
    if console.as_json:
        console.json(row)
        return
    clearance = row.get("clearance_mm")
    tip = ", ".join(f"{v:.2f}" for v in row["tip_mm"])
    text = (f"t {row['t_s']:.3f} s  {row['status']:<5}  tip ({tip}) mm  "
            f"{row['speed_mm_s']:.1f} mm/s  clearance "
            f"{'-' if clearance is None else f'{clearance:.3f} mm'}")
    if row.get("object"):
        text += f" to {row['object']} ({row.get('probe_part')})"
    if row.get("blind"):
        text += f"  blind: {row['blind']}"
    elif row.get("reason"):
        text += f"  {row['reason']}"
    console.out(text)


def open_camera_source(spec: str, scene: Scene, calibration: Calibration,
                       tip: Callable[[], Any], *, fps: float,
                       live: bool, reference: Path | None,
                       knock_at_s: float | None = None) -> tuple[Any, Any]:
    """The ``--camera`` source and the empty-table reference image (or None).

    ``sim`` renders frames of ``scene`` with the machine where ``tip()`` says
    (and renders its own reference unless ``--reference`` is given); anything
    else is a device index, a video file or an image folder.

    Raises
    ------
    InputError
        For a source that cannot be opened or a reference of the wrong size.
    """
    from cmmvision.monitor import sources as src

    cam = calibration.camera
    ref_img = None
    if spec.strip().lower() == "sim":
        from cmmvision.cli.simcamera import SimulatedCamera

        camera: Any = SimulatedCamera(scene, cam, calibration.cmm2camera, tip, fps=fps,
                                      live=live, knock_at_s=knock_at_s)
        ref_img = camera.empty_table() if reference is None else None
    else:
        if knock_at_s is not None:
            raise InputError("--sim-knock with a real camera", where="--sim-knock",
                             expected="--camera sim")
        camera = src.open_camera(spec, fps=fps)
    if reference is not None:
        from cmmvision.cli.track import read_grey

        ref_img = read_grey(reference, where="--reference")
        if ref_img.shape != (cam.height, cam.width):
            raise InputError(f"image is {ref_img.shape[1]}x{ref_img.shape[0]}",
                             file=reference, where="--reference",
                             expected=f"{cam.width}x{cam.height} like the camera")
    return camera, ref_img
