"""I++ DME commands: ``cmmvision serve`` (the virtual CMM)."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from cmmvision.cli import exit_codes, pass_console
from cmmvision.cli.console import Console
from cmmvision.cli.options import IPP_PORT, address, fps_option, frame_timeout_option, xyz
from cmmvision.cli.signals import sigterm_as_interrupt
from cmmvision.exceptions import InputError
from cmmvision.fileio import read_toml

if TYPE_CHECKING:
    from cmmvision.collision.probe import ProbeSpec


SERVE_EPILOG = """\b
Messages go to stderr; --json prints one line {"listening": "HOST:PORT"} on
stdout when the server is ready (useful with --port 0).

""" + exit_codes("the server stopped (after --connections, Ctrl-C or SIGTERM)")


@click.command(epilog=SERVE_EPILOG)
@click.option("--scene", "scene_path", type=click.Path(path_type=Path), default=None,
              help="scene.toml (or its folder): objects to probe and to crash into, the "
                   "machine (travel, home) and the probe.  Without it: a bare machine.")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to listen on (127.0.0.1: this computer only).")
@click.option("--port", default=IPP_PORT, show_default=True, type=int,
              help="TCP port (0 picks a free one).")
@click.option("--speed-factor", default=1.0, show_default=True, type=float,
              help="Simulated seconds per real second (10: motion 10 times faster).")
@click.option("--probing", type=click.Choice(["scene", "nominal"]), default="scene",
              show_default=True,
              help="PtMeas contact on the scene's geometry, or at the nominal point.")
@click.option("--home", "home", default=None, metavar="X,Y,Z",
              help="Head pivot at Home, machine mm (default: the machine file's home_mm).")
@click.option("--tool", "tools", multiple=True, metavar="NAME=PROBE.toml",
              help="A tool the machine knows, from a probe file (models/probes/*.toml); "
                   "repeatable.  Default: the scene's probe as Probe1.")
@click.option("--connections", default=0, show_default=True, type=int,
              help="Exit after serving this many client connections (0: run until "
                   "Ctrl-C or SIGTERM).")
@pass_console
def serve(console: Console, scene_path: Path | None, host: str, port: int,
          speed_factor: float, probing: str, home: str | None, tools: tuple[str, ...],
          connections: int) -> int:
    """Run the virtual CMM: an I++ DME server with a simulated bridge CMM.

    Moves take real (scaled) time, PtMeas probes the scene's geometry, and a
    move that hits the scene stops at the contact with error 2504 Collision.
    """
    from cmmvision.ippdme.server import IppServer
    from cmmvision.virtualcmm import VirtualCMM

    if not (speed_factor > 0 and speed_factor < 1e6):
        raise InputError(f"--speed-factor {speed_factor}", where="--speed-factor",
                         expected="a number > 0")
    if not 0 <= port <= 65535:
        raise InputError(f"--port {port}", where="--port", expected="0..65535")
    if connections < 0:
        raise InputError(f"--connections {connections}", where="--connections",
                         expected="0 or more")
    scene = None
    if scene_path is not None:
        from cmmvision.collision.scene import load_scene

        scene = load_scene(scene_path)
    home_mm = None if home is None else xyz(home, "--home", expected="X,Y,Z in mm",
                                              max_abs=1e6)
    named = _read_tools(tools)
    if not named and scene is not None and scene.tools:
        # the scene's [probe] mounted at start, and its [[tool]] tables in the changer
        named = {"Probe1": scene.probe, **dict(scene.tools)}
    head_index = scene.head_index_deg if scene is not None else None
    cmm = VirtualCMM(scene, speed_factor=speed_factor, probing=probing,
                     tools=named or None, home_mm=home_mm, head_index_deg=head_index)
    cmm.warm_up()
    server = IppServer(cmm)

    async def main() -> None:
        try:
            tcp = await server.serve_tcp(host, port)
        except OSError as exc:
            raise InputError(f"cannot listen on {host}:{port} ({exc.strerror or exc})",
                             where="--host/--port", expected="a free local port") from None
        from cmmvision.ippdme.transport import server_address

        h, p = server_address(tcp)
        what = f"scene {scene.path}" if scene is not None and scene.path else "no scene"
        if console.as_json:
            console.json({"listening": f"{h}:{p}"})
        console.info(f"virtual CMM listening on {h}:{p} ({what}, machine "
                     f"{cmm.machine.name}, speed factor {speed_factor:g}, tools "
                     f"{', '.join(n for n in cmm.tools if n not in ('BaseTool', 'UnDefTool'))})")
        async with tcp:
            while connections == 0 or server.connections < connections or server.connected:
                await asyncio.sleep(0.05)

    try:
        with sigterm_as_interrupt():
            asyncio.run(main())
    except KeyboardInterrupt:
        console.info("stopped")
    console.info(f"virtual CMM: {server.connections} connection(s) served")
    return 0


# ---------------------------------------------------------------- guard
# (appended by the guard's engineer; ``serve`` above belongs to the virtual CMM)


def _command_names(text: str | None) -> frozenset[str]:
    import re

    if not text:
        return frozenset()
    names = [n.strip() for n in text.split(",") if n.strip()]
    for n in names:
        if not re.fullmatch(r"[A-Za-z][A-Za-z0-9]*(\.[A-Za-z][A-Za-z0-9]*)*", n):
            raise InputError(f"bad command name {n!r}", where="--allow",
                             expected="I++ command names separated by commas, e.g. "
                                      "ReQualify,XX.Vendor")
    return frozenset(names)


GUARD_EPILOG = """\b
Messages go to stderr; when the guard stops it prints its statistics
(commands, moves checked, refusals and why) as text, or as one JSON object
with --json. Each decision is in the --log file.

""" + exit_codes("the guard stopped (after --connections, Ctrl-C or SIGTERM); its refusals "
                 "are in the statistics")


@click.command(epilog=GUARD_EPILOG)
@click.option("--listen", default=f"127.0.0.1:{IPP_PORT}", show_default=True,
              help="Address the measuring software connects to (127.0.0.1: this computer).")
@click.option("--cmm", "cmm_address", required=True, help="The CMM controller, HOST:PORT.")
@click.option("--scene", "scene_path", type=click.Path(path_type=Path), required=True,
              help="scene.toml (or its folder): the collision world.")
@click.option("--rerun", "rerun_path", type=click.Path(path_type=Path), default=None,
              help="Save a Rerun recording (.rrd): probe position, checked moves, refusals.")
@click.option("--allow", "allow", default=None,
              help="Commands passed on unchecked (comma separated): unknown or "
                   "unpredictable ones the guard would refuse.")
@click.option("--log", "log_path", type=click.Path(path_type=Path), default=None,
              help="JSON-lines decision log (appended).")
@click.option("--refuse-warn", is_flag=True,
              help="Refuse moves closer than the scene's clearance_mm too.")
@click.option("--allow-enable-user", is_flag=True,
              help="Pass EnableUser (the operator's moves cannot be checked).")
@click.option("--tool", "tools", multiple=True, metavar="NAME=PROBE.toml",
              help="The geometry of a tool the CMM may mount (repeatable), added to the "
                   "scene's [[tool]] tables; motion with a tool not among them is refused.  "
                   "Without any, the scene's [probe] is the tool mounted when the session "
                   "starts and a change to another tool is refused.")
@click.option("--home-unchecked", is_flag=True,
              help="Pass Home unchecked when the CMM reports no position (before homing).")
@click.option("--home", "home", default=None,
              help="Head pivot at Home, X,Y,Z in mm (when the scene has no machine model).")
@click.option("--connections", default=0, show_default=True, type=int,
              help="Exit after serving this many client connections (0: run until "
                   "Ctrl-C or SIGTERM).")
@click.option("--calibration", "calibration_path", type=click.Path(path_type=Path),
              default=None, help="calibration.json of a camera watching the table (with "
                                 "--camera): the live world follows what it sees.")
@click.option("--camera", "camera_spec", default=None,
              help="The camera (with --calibration): a device index, a video file, an image "
                   "folder, or 'sim' (frames rendered from the scene).")
@click.option("--reference", type=click.Path(path_type=Path), default=None,
              help="Image of the empty table from that camera (--camera sim renders one).")
@fps_option()
@frame_timeout_option("tracked (with --camera) makes the world stale: motion is refused, "
                      "fail closed")
@click.option("--stale-wait", "stale_wait_s", type=float, default=None,
              help="How long a move waits for a stale world to become fresh before it is "
                   "refused, s (default: 2 x --frame-timeout with a camera, else 0).")
@pass_console
def guard(console: Console, listen: str, cmm_address: str, scene_path: Path,
          rerun_path: Path | None, allow: str | None, log_path: Path | None,
          refuse_warn: bool, allow_enable_user: bool, tools: tuple[str, ...],
          home_unchecked: bool, home: str | None, connections: int,
          calibration_path: Path | None, camera_spec: str | None, reference: Path | None,
          fps: float, frame_timeout_s: float, stale_wait_s: float | None) -> int:
    """Run the collision guard between measuring software and a CMM (I++ DME proxy).

    Every command that can move the machine is checked against the scene
    before it is passed on; a predicted collision is refused with error 8001
    and the guard then answers 0514 until ClearAllErrors.  With --calibration
    and --camera, a live monitor tracks the table and keeps the guard's world
    true (moved fixtures, unknown obstacles); when it has no fresh frame the
    world is stale and motion is refused.  Prints the guard's statistics as
    JSON when it stops.
    """
    from cmmvision.collision.engine import Engine
    from cmmvision.collision.scene import load_scene
    from cmmvision.collision.world import World
    from cmmvision.monitor.guard import Guard, GuardPolicy
    from cmmvision.viz.rerun_log import Recorder

    host, port = address(listen, "--listen")
    cmm = address(cmm_address, "--cmm", connect=True)
    if connections < 0:
        raise InputError(f"--connections {connections}", where="--connections",
                         expected="0 or more")
    home_mm = None if home is None else xyz(home, "--home", expected="X,Y,Z in mm")
    if (calibration_path is None) != (camera_spec is None):
        raise InputError("--calibration and --camera go together",
                         where="--calibration / --camera", expected="both or neither")
    for name, val in (("--fps", fps), ("--frame-timeout", frame_timeout_s)):
        if not val > 0:
            raise InputError(f"{name} {val}", where=name, expected="a positive number")
    if stale_wait_s is None:
        stale_wait_s = 2.0 * frame_timeout_s if camera_spec is not None else 0.0
    if stale_wait_s < 0:
        raise InputError(f"--stale-wait {stale_wait_s}", where="--stale-wait",
                         expected="0 or more seconds")
    policy = GuardPolicy(refuse=frozenset({"collision", "warn"} if refuse_warn
                                          else {"collision"}),
                         allow=_command_names(allow), allow_enable_user=allow_enable_user,
                         home_pivot_mm=home_mm, home_unchecked=home_unchecked,
                         stale_wait_s=stale_wait_s)
    scene = load_scene(scene_path)
    world = World.from_scene(scene)
    recorder = Recorder.for_command("guard", rerun_path)
    tool_table = _read_tools(tools) or None
    watcher = (_CameraWatch(scene, world, calibration_path, camera_spec, reference, fps,
                            frame_timeout_s, recorder)
               if calibration_path is not None and camera_spec is not None else None)
    g = Guard(world, Engine(world), cmm, policy=policy, recorder=recorder, log_path=log_path,
              tools=tool_table, world_ok=None if watcher is None else watcher.world_ok)

    async def main() -> None:
        try:
            tcp = await g.start((host, port))
        except OSError as exc:
            raise InputError(f"cannot listen on {host}:{port} ({exc.strerror or exc})",
                             where="--listen", expected="a free local address") from None
        from cmmvision.ippdme.transport import server_address

        h, p = server_address(tcp)
        console.info(f"guard listening on {h}:{p}, CMM {cmm[0]}:{cmm[1]}, scene "
                     f"{scene.path or scene_path} ({len(world)} objects)"
                     + ("" if watcher is None else f", camera {camera_spec}"))
        tasks = [] if watcher is None else watcher.start(g)
        try:
            async with tcp:
                while connections == 0 or g.stats.connections < connections \
                        or g.state is not None:
                    await asyncio.sleep(0.05)
        finally:
            for t in tasks:
                t.cancel()

    try:
        with sigterm_as_interrupt():
            asyncio.run(main())
    except KeyboardInterrupt:
        console.info("stopped")
    finally:
        g.close()
        if watcher is not None:
            watcher.close()
    stats = g.stats.to_json()
    if console.as_json:
        console.json(stats)
    else:
        reasons = ", ".join(f"{k} {v}" for k, v in stats["reasons"].items()) or "none"
        median = stats["median_check_ms"]
        console.out(f"guard: {stats['connections']} connection(s), {stats['commands']} "
                    f"commands, {stats['moves_checked']} moves checked, {stats['refused']} "
                    f"refused (reasons: {reasons}), median check "
                    f"{'-' if median is None else f'{median:.2f} ms'}")
    return 0


def _read_tools(specs: tuple[str, ...]) -> dict[str, ProbeSpec]:
    """``NAME=FILE`` options -> probes (InputError naming the option or file)."""

    from cmmvision.collision.probe import probe_from_table

    out: dict[str, ProbeSpec] = {}
    for spec in specs:
        name, sep, file = spec.partition("=")
        if not sep or not name or not file:
            raise InputError(f"--tool {spec!r}", where="--tool", expected="NAME=PROBE.toml")
        if name in ("BaseTool", "UnDefTool", "NoTool", "RefTool") or name in out:
            raise InputError(f"--tool {spec!r}: the name {name!r} is reserved or repeated",
                             where="--tool", expected="a new tool name")
        path = Path(file)
        table = read_toml(path, where="--tool",
                          expected="a probe TOML file (models/probes/*.toml)")
        out[name] = probe_from_table(table, file=path, where="probe")
    return out


class _CameraWatch:
    """The live monitor inside the guard: a camera keeps the guard's world true.

    Frames are tracked with the machine masked at the guard's last known
    position, only while no motion is open at the CMM (a moving machine would be
    masked in the wrong place); every change to the world, and every position
    check of the monitor, runs in the guard's check thread
    (:meth:`~cmmvision.monitor.guard.Guard.update_world`), so a move is never
    checked against a half-updated world.  ``world_ok`` (the guard's hook)
    reports the world stale until a frame has been tracked and whenever no frame
    was tracked for ``frame_timeout_s``: the guard then refuses motion (after
    its ``stale_wait_s``).
    """

    def __init__(self, scene: Any, world: Any, calibration_path: Path, camera_spec: str,
                 reference: Path | None, fps: float, frame_timeout_s: float,
                 recorder: Any) -> None:
        from cmmvision.calibration.result import load_calibration
        from cmmvision.cli.monitor import open_camera_source
        from cmmvision.monitor.loop import Monitor, MonitorConfig
        from cmmvision.monitor.policy import Watchdogs
        from cmmvision.tracking.tracker import WorkspaceTracker

        cal = load_calibration(calibration_path)
        self._tip: Any = None
        self.camera, ref_img = open_camera_source(camera_spec, scene, cal, lambda: self._tip,
                                                  fps=fps, live=True, reference=reference)
        tracker = WorkspaceTracker(scene, cal, reference_image=ref_img)
        self.monitor = Monitor(scene, world, tracker=tracker, recorder=recorder,
                               config=MonitorConfig(watchdogs=Watchdogs(
                                   frame_timeout_s=frame_timeout_s, position_timeout_s=1.0,
                                   watch_positions=False)))
        self.frame_timeout_s = frame_timeout_s
        self._last_tracked: float | None = None
        self._period = 1.0 / fps

    def world_ok(self) -> str | None:
        """None when a frame was tracked within the frame timeout, else why not."""
        import time

        if self._last_tracked is None:
            return "no camera frame tracked yet"
        age = time.monotonic() - self._last_tracked
        if age > self.frame_timeout_s:
            return f"no camera frame tracked for {age:.2f} s (limit {self.frame_timeout_s:g} s)"
        return None

    def start(self, guard: Any) -> list[asyncio.Task[None]]:
        self.monitor.commanded = guard.commanded_legs  # the envelope ends where moves do
        loop = asyncio.get_running_loop()
        return [loop.create_task(self._positions(guard)), loop.create_task(self._frames(guard))]

    async def _positions(self, guard: Any) -> None:
        while True:
            st = guard.state
            if st is not None and st.position_known:
                self._tip = st.position_mm
                await guard.update_world(self.monitor.on_position, self._tip)
            await asyncio.sleep(0.05)

    async def _frames(self, guard: Any) -> None:
        import time

        while True:
            item = await asyncio.to_thread(self.camera.read)
            if item is None:  # a video or a folder ran out: the world goes stale
                return
            st = guard.state
            if self.monitor.last_position is None or st is None or st.moving \
                    or not st.position_known:
                await asyncio.sleep(self._period)
                continue
            _, img = item
            if callable(img):
                img = await asyncio.to_thread(img)
            t = self.monitor.clock()
            report = await asyncio.to_thread(self.monitor.track, img)
            if guard.state is None or guard.state.moving:
                continue  # the machine started moving meanwhile: the mask may be wrong
            await guard.update_world(self.monitor.apply_frame, report, t)
            self._last_tracked = time.monotonic()

    def close(self) -> None:
        self.camera.close()
        self.monitor.close()
