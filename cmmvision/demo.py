"""The built-in demo: calibration, tracking, the virtual CMM and the guard on one cell.

:func:`run_demo` ties every part of cmmvision together on the demo cell of
``collision/demo/scene.toml`` (the bridge CMM, a probe, a fixture plate with a
marker, a bracket, a clamp and a pin)::

    simulate a calibration session (two workspace cameras)  ->  calibrate each
    true cell = CAD scene + a clamp the CAD lacks + the fixture shifted
    camera frames of the true cell  ->  WorkspaceTracker  ->  World (the guard's)
    measuring software (ippdme Client)  ->  Guard  ->  virtual CMM (true cell)

1. **Calibration.**  Two cameras watch the table (:data:`CAMERA_NAMES`, from
   :func:`cmmvision.sim.workspace.camera_rig`): ``front``, the seed paper's
   camera at the tracking pose (700 mm above the table, tilted 25 degrees), and
   ``right``, looking across it from +x.  One session of sphere images at CMM
   positions both cameras see is simulated
   (:func:`cmmvision.sim.sessions.simulate_session`, one CMM point per position
   and an image from each camera) and each camera calibrated
   (:func:`cmmvision.calibration.pipeline.calibrate_cameras`, relative poses from
   :mod:`cmmvision.calibration.multicam`); F_RT, the reprojection RMS and the pose
   error against the true pose are reported per camera.  From here on the
   tracker uses the *calibrated* pose of ``front``, the renderer the true one.
2. **The true cell** differs from the CAD scene in two ways: the fixture plate
   lies shifted and turned from its nominal place (its marker says where), and a
   second clamp (``models/fixtures/clamp.stl``) stands on the table left of the
   plate where the CAD has nothing.
3. **Virtual CMM and guard** run in this process on loopback TCP (127.0.0.1,
   ephemeral ports, so parallel runs do not clash): the
   :class:`~cmmvision.virtualcmm.cmm.VirtualCMM` simulates the *true* cell (it
   would report 2504 if the probe hit the clamp); the
   :class:`~cmmvision.monitor.guard.Guard` checks every move against the
   collision :class:`~cmmvision.collision.world.World` that the tracker keeps up
   to date.
4. **The program** (``collision/demo/demo.prg``) is played line by line with
   the :class:`~cmmvision.ippdme.client.Client`, as measurement software does:
   each command is sent when the previous one has completed.  Camera frames are
   taken between commands (the program is the demo's clock), rendered at the
   machine's current position and processed by the
   :class:`~cmmvision.tracking.tracker.WorkspaceTracker`; the tracker's report
   updates the world (the fixture moves to where its marker says; the clamp
   becomes the unknown obstacle ``unknown-1``), through the live
   :class:`~cmmvision.monitor.loop.Monitor`, which also judges the CMM position
   (sampled at 50 Hz real time, on the
   virtual CMM's simulated clock) and logs the clearance.  World updates happen only while
   no guard check is in flight, so the world never changes under a check.
5. **On a refusal** the demo does what measuring software does with an error of
   class 3: it stops the program, then sends ``ClearAllErrors`` and
   ``EndSession``.  The refused move is the descent beside the plate that would
   hit the clamp; its error names ``unknown-1``.

The summary (:class:`DemoSummary`) goes to ``summary.json``; the recording
(``demo.rrd``, unless a disabled recorder is given) holds the calibration
images, the 3D cell, the guard's checked moves coloured by status, the camera
frames with marker detections and changed regions, the events, the clearance
time series and the summary as a document.  Files written in ``out_dir``:
``calibration-session/``, ``calibration.json`` (``front``),
``calibration_right.json``, ``frames/`` (the empty-table
reference and the first camera frame), ``guard-log.jsonl``, ``summary.json``,
``demo.rrd``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import shutil
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from cmmvision.exceptions import CalibrationError, InputError
from cmmvision.fileio import atomic_write, atomic_write_image
from cmmvision.frames import RigidTransform, relative_angle
from cmmvision.resources import data_path, require
from cmmvision.viz import paths
from cmmvision.viz.rerun_log import log_event

if TYPE_CHECKING:
    from cmmvision.camera import Camera
    from cmmvision.collision.scene import Scene
    from cmmvision.sim.sessions import Preset
    from cmmvision.viz.rerun_log import Recorder

T = TypeVar("T")
ProgressFn = Callable[..., Iterator[Any]]

#: The demo cell's files: shipped data (the checkout's or the installed package's).
DEMO_DIR = data_path("collision", "demo")
SCENE_FILE = DEMO_DIR / "scene.toml"
PROGRAM_FILE = DEMO_DIR / "demo.prg"
CLAMP_MESH = data_path("models", "fixtures", "clamp.stl")

#: The fixture plate's true pose relative to its nominal one: (dx, dy) mm and yaw deg.
FIXTURE_SHIFT_MM: tuple[float, float] = (6.0, -4.0)
FIXTURE_YAW_DEG: float = 1.5
#: Where the clamp the CAD scene lacks stands (on the table, left of the plate).
EXTRA_CLAMP_NAME = "clamp-extra"
EXTRA_CLAMP_POSE = RigidTransform.from_euler_xyz_deg((0.0, 0.0, 0.0), (150.0, 520.0, 0.0))
#: The program line (1-based, in demo.prg) of the descent that would hit the clamp.
CLAMP_MOVE_LINE = 31
#: The demo's cameras (:func:`cmmvision.sim.workspace.camera_rig`): ``front``, the
#: paper's camera looking along +y, tracks (``calibration.json``); ``right`` looks
#: from +x, across it (8 mm lens, 35 degrees from vertical; ``calibration_right.json``);
#: both are calibrated from the same sphere positions.
CAMERA_NAMES = ("front", "right")
#: Simulated seconds of the virtual CMM per real second.
SPEED_FACTOR = 25.0
#: Refusal codes of the guard are 8001..8007 (cmmvision.monitor.guard.GUARD_CODES).
CMM_COLLISION_CODE = 2504


@dataclass(frozen=True)
class RefusedMove:
    """A command the guard refused.

    Attributes
    ----------
    tag : str
    line : int
        Line of the program file.
    command : str
    code : int
        The guard's error number (8001 predicted collision ...).
    reason : str
        The error text sent to the client.
    """

    tag: str
    line: int
    command: str
    code: int
    reason: str

    def to_json(self) -> dict[str, Any]:
        return {"tag": self.tag, "line": self.line, "command": self.command,
                "code": self.code, "reason": self.reason}


@dataclass(frozen=True)
class DemoSummary:
    """What a demo run found (``summary.json``).

    Attributes
    ----------
    out_dir : Path
    recording : Path or None
        ``demo.rrd`` (None when recording was off).
    wall_time_s : float
    stages_s : dict of str to float
        Wall time per stage, s.
    calibration : dict
        The tracking (first) camera's ``images``, ``usable``, ``f_rt_um`` (the
        paper's mean reprojection error), ``rms_px``, ``rotation_error_deg`` and
        ``translation_error_mm`` of the calibrated pose against the true one;
        ``cameras``: the same per camera with its ``name`` and ``file``;
        ``relative_poses``: ``from``, ``to``, ``baseline_mm``, ``rotation_deg``,
        ``baseline_std_mm`` of each pair of calibrated cameras.
    frames : int
        Camera frames tracked.
    fixture : dict
        ``name``, ``found_deviation_mm`` / ``found_deviation_deg`` (tracked pose vs
        nominal), ``true_deviation_mm`` / ``true_deviation_deg``, ``error_mm`` (tracked
        vs true pose).  The ``_mm`` figures are the largest displacement of any point
        of the fixture (over its convex hull), the definition of ``cmmvision track``'s
        ``deviation_mm`` and of the monitor's events
        (:func:`cmmvision.tracking.markers.object_deviation`); not the distance
        between the origins, which a turn in place leaves at zero.
    unknown_obstacles : list of dict
        ``name``, ``aabb_mm``, ``volume_l`` (litres) and ``cameras`` (how many
        cameras' frames made it) of each unknown obstacle in the world at the end.
    commands : int
        Program commands sent (including the clean-up after a refusal).
    moves_checked : int
    moves_refused : list of RefusedMove
    min_clearance_mm : float or None
        Smallest clearance of the moves the guard let through.
    min_clearance_command : str or None
    cmm_collisions : int
        2504 errors the virtual CMM reported (0: nothing was hit).
    stopped_at : str or None
        The program line where the program stopped, or None when it ran to the end.
    margins_mm : dict of str to float, or None
        The safety margin of each object a camera placed (``k`` sigma of its pose
        uncertainty, ``[safety] uncertainty_k``) in the world at the end; None where
        the world carries no margins.
    """

    out_dir: Path
    recording: Path | None
    wall_time_s: float
    stages_s: dict[str, float]
    calibration: dict[str, Any]
    frames: int
    fixture: dict[str, Any]
    unknown_obstacles: list[dict[str, Any]]
    commands: int
    moves_checked: int
    moves_refused: list[RefusedMove]
    min_clearance_mm: float | None
    min_clearance_command: str | None
    cmm_collisions: int
    stopped_at: str | None
    margins_mm: dict[str, float] | None = None
    quick: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """The demo showed what it should: exactly the clamp move refused, no crash."""
        return (self.cmm_collisions == 0 and len(self.moves_refused) == 1
                and self.moves_refused[0].line == CLAMP_MOVE_LINE)

    def to_json(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "quick": self.quick,
            "out_dir": str(self.out_dir),
            "recording": None if self.recording is None else str(self.recording),
            "wall_time_s": round(self.wall_time_s, 2),
            "stages_s": {k: round(v, 2) for k, v in self.stages_s.items()},
            "calibration": self.calibration,
            "frames": self.frames,
            "fixture": self.fixture,
            "unknown_obstacles": self.unknown_obstacles,
            "commands": self.commands,
            "moves_checked": self.moves_checked,
            "moves_refused": [m.to_json() for m in self.moves_refused],
            "min_clearance_mm": self.min_clearance_mm,
            "min_clearance_command": self.min_clearance_command,
            "cmm_collisions": self.cmm_collisions,
            "stopped_at": self.stopped_at,
            "margins_mm": self.margins_mm,
            "notes": list(self.notes),
        }

    def lines(self) -> list[str]:
        """The human-readable summary (what ``cmmvision demo`` prints)."""
        c = self.calibration
        f = self.fixture
        out = [
            f"demo {'(quick) ' if self.quick else ''}finished in {self.wall_time_s:.1f} s"
            f" ({', '.join(f'{k} {v:.1f} s' for k, v in self.stages_s.items())})",
            *(f"calibration of {k['name']}: {k['usable']}/{k['images']} images, F_RT "
              f"{k['f_rt_um']:.3f} um, RMS {k['rms_px']:.4f} px; pose vs truth "
              f"{k['rotation_error_deg']:.4f} deg, {k['translation_error_mm']:.3f} mm"
              for k in c.get("cameras", [{"name": "camera", **c}])),
            *(f"cameras {r['from']} -> {r['to']}: baseline {r['baseline_mm']:.2f} mm, "
              f"rotation {r['rotation_deg']:.2f} deg (calibrated)"
              for r in c.get("relative_poses", [])),
            f"tracking: {self.frames} frames; {f['name']} found moved up to "
            f"{f['found_deviation_mm']:.2f} mm (farthest point) / "
            f"{f['found_deviation_deg']:.2f} deg from nominal (true "
            f"{f['true_deviation_mm']:.2f} mm / {f['true_deviation_deg']:.2f} deg, "
            f"error {f['error_mm']:.3f} mm)",
        ]
        if self.unknown_obstacles:
            for u in self.unknown_obstacles:
                lo, hi = u["aabb_mm"]
                n = u.get("cameras", 1)
                vol = (f" ({u['volume_l']:.2f} l from {n} camera{'s' if n > 1 else ''})"
                       if "volume_l" in u else "")
                out.append(f"unknown obstacle {u['name']}: "
                           f"[{lo[0]:.0f}, {lo[1]:.0f}, {lo[2]:.0f}]..[{hi[0]:.0f}, "
                           f"{hi[1]:.0f}, {hi[2]:.0f}] mm{vol}")
        else:
            out.append("unknown obstacles: none seen")
        if self.margins_mm is not None:
            out.append("margins (k sigma of each tracked object's pose uncertainty): " + (
                ", ".join(f"{k} {v:.3f} mm" for k, v in self.margins_mm.items())
                or "none"))
        clear = ("-" if self.min_clearance_mm is None
                 else f"{self.min_clearance_mm:.2f} mm ({self.min_clearance_command})")
        out.append(f"guard: {self.commands} commands, {self.moves_checked} moves checked, "
                   f"{len(self.moves_refused)} refused; minimum clearance of the moves let "
                   f"through (probing excluded) {clear}")
        for m in self.moves_refused:
            out.append(f"refused: line {m.line} {m.command}: {m.code} {m.reason}")
        out.append(f"virtual CMM: {self.cmm_collisions} collisions (2504)"
                   + (f"; program stopped at {self.stopped_at}" if self.stopped_at else ""))
        if self.recording is not None:
            out.append(f"recording: {self.recording}  (cmmvision replay {self.recording})")
        out.append("result: " + ("OK, the guard refused the move into the clamp and nothing "
                                 "was hit" if self.ok else "UNEXPECTED, see above"))
        return out


# ------------------------------------------------------------------ the cell


@dataclass(frozen=True)
class DemoCell:
    """The demo cell: the CAD scene, the true cell, the cameras and their true poses.

    ``camera`` / ``cmm2camera`` are the first camera's (``front``, the one that
    tracks); ``cameras`` holds every camera as ``(name, camera, cmm2camera)``.
    """

    scene: Scene  # the CAD
    true_scene: Scene  # the same with the fixture moved and the extra clamp
    camera: Camera
    cmm2camera: RigidTransform  # the true pose
    fixture: str
    fixture_true_pose: RigidTransform
    cameras: tuple[tuple[str, Camera, RigidTransform], ...] = ()


def demo_cell(scene_path: str | Path = SCENE_FILE) -> DemoCell:
    """Load the demo scene and build the true cell (no rendering).

    Raises
    ------
    InputError
        When the demo's data files are missing (a broken install).
    """
    from cmmvision.collision.scene import SceneObject, load_mesh, load_scene
    from cmmvision.sim.workspace import camera_rig

    shipped = (PROGRAM_FILE, CLAMP_MESH) + ((SCENE_FILE,) if Path(scene_path) == SCENE_FILE
                                            else ())
    for p in shipped:  # another scene is checked by load_scene
        require(p)
    scene = load_scene(scene_path)
    fixture = next((o for o in scene.objects if o.marker is not None), None)
    if fixture is None:
        raise InputError("no object with a marker", file=scene_path,
                         expected="a fixture with an [object.marker]")
    shift = RigidTransform.from_euler_xyz_deg(
        (0.0, 0.0, FIXTURE_YAW_DEG), (FIXTURE_SHIFT_MM[0], FIXTURE_SHIFT_MM[1], 0.0))
    # shifted and turned about its own origin, in the table plane
    true_pose = RigidTransform(shift.rotation @ fixture.pose.rotation,
                               fixture.pose.translation + shift.translation)
    clamp = SceneObject(EXTRA_CLAMP_NAME, "mesh", load_mesh(CLAMP_MESH), EXTRA_CLAMP_POSE,
                        source=CLAMP_MESH)
    objects = tuple(replace(o, pose=true_pose) if o.name == fixture.name else o
                    for o in scene.objects) + (clamp,)
    rig = camera_rig(len(CAMERA_NAMES))
    cameras = tuple((name, *rig[name]) for name in CAMERA_NAMES)
    camera, cmm2camera = rig[CAMERA_NAMES[0]]
    return DemoCell(scene, replace(scene, objects=objects), camera, cmm2camera,
                    fixture.name, true_pose, cameras=cameras)


def calibration_preset(cell: DemoCell, *, quick: bool) -> Preset:
    """A simulation preset for the demo's two cameras: the paper's optics and image
    formation, the cell's camera poses.

    The sphere is carried over the table (x 20..680, y 20..600, z 60..450 mm,
    inside the bridge CMM's reach) where both cameras see it whole at 36..90 px
    image diameters; at each position both take an image and the CMM reports one
    point.  Quick: 2 groups of 8 positions; otherwise 4 of 10.
    """
    from cmmvision.sim.sessions import PresetCamera, load_preset

    p = load_preset("paper")
    return replace(p, name="demo", description="the demo cell's two workspace cameras",
                   camera=cell.camera, cmm2camera=cell.cmm2camera,
                   cameras=tuple(PresetCamera(n, c, pose) for n, c, pose in cell.cameras),
                   volume_min_mm=np.array([20.0, 20.0, 60.0]),
                   volume_max_mm=np.array([680.0, 600.0, 450.0]),
                   diameter_px=(36.0, 90.0), groups=2 if quick else 4,
                   positions=8 if quick else 10)


def pose_error(estimate: RigidTransform, truth: RigidTransform) -> tuple[float, float]:
    """Rotation (deg) and camera-centre position (mm) error of a ``cmm2camera`` estimate."""
    ang = math.degrees(relative_angle(estimate.rotation, truth.rotation))
    c_est = estimate.inverse().translation
    c_true = truth.inverse().translation
    return ang, float(np.linalg.norm(c_est - c_true))


def _identity(iterable: Iterable[T], **_: Any) -> Iterator[T]:
    yield from iterable


# ------------------------------------------------------------------ frames


class _Camera:
    """A synthetic workspace camera (default the first): frames of the true cell at a
    machine position."""

    def __init__(self, cell: DemoCell, seed: int, camera: Camera | None = None,
                 cmm2camera: RigidTransform | None = None) -> None:
        from cmmvision.sim.workspace import Body, WorkspaceRenderer, scene_bodies

        self.cell = cell
        # the default 4 x 4 rays per edge pixel in an n-rooks pattern: the fixture's
        # sticker is turned only 1.5 degrees, and an ordered 4 x 4 grid put its nearly
        # axis-aligned edges up to 1/8 px off (0.1 mm of the plate's position, an error
        # of the frame, not of the tracking); the n-rooks pattern resolves 1/16 px
        self.renderer = WorkspaceRenderer(camera or cell.camera,
                                          cmm2camera or cell.cmm2camera, ray_grid_px=16)
        self._body = Body
        self.bodies, self.markers = scene_bodies(cell.true_scene)
        self.rng = np.random.default_rng(seed)

    def _machine(self, pivot_mm: np.ndarray) -> list[Any]:
        from cmmvision.tracking.tracker import machine_meshes

        machine = self.cell.scene.machine
        if machine is None:
            return []
        return [self._body(f"machine-{i}", m, albedo=0.55)
                for i, m in enumerate(machine_meshes(machine, pivot_mm))]

    def empty(self, pivot_mm: np.ndarray) -> np.ndarray:
        """The reference image: the empty table (the machine parked at ``pivot_mm``)."""
        img: np.ndarray = self.renderer.render(self._machine(pivot_mm), [], rng=self.rng).image
        return img

    def frame(self, pivot_mm: np.ndarray) -> np.ndarray:
        img: np.ndarray = self.renderer.render([*self.bodies, *self._machine(pivot_mm)],
                                               self.markers, rng=self.rng).image
        return img


# ------------------------------------------------------------------- run


def run_demo(out_dir: str | Path = "demo-out", *, quick: bool = False,
             progress: ProgressFn | None = None, recorder: Recorder | None = None,
             info: Callable[[str], None] | None = None, seed: int = 7,
             frame_every: int | None = None) -> DemoSummary:
    """Run the demo (see the module docstring) and return its summary.

    Parameters
    ----------
    out_dir : str or Path
        Output folder (created; the demo's own files in it are replaced).
    quick : bool
        A smaller calibration session and fewer camera frames (for tests).
    progress : callable, optional
        ``progress(iterable, total=..., desc=...)``, e.g.
        :meth:`cmmvision.cli.console.Console.progress`.
    recorder : Recorder, optional
        Where to log; default a recorder writing ``out_dir/demo.rrd`` with the
        demo's blueprint.  Pass ``Recorder.disabled()`` for none.
    info : callable, optional
        Called with one line per stage (progress messages).
    seed : int
        Seeds the calibration session and the camera noise.
    frame_every : int, optional
        Take a camera frame before every n-th motion command (default 3, quick 8);
        one frame (quick) or two are taken before the program starts.

    Returns
    -------
    DemoSummary

    Raises
    ------
    InputError
        When the demo data files are missing.
    CmmvisionError
        When a stage fails (calibration, connections).
    """
    from cmmvision.viz.rerun_log import Recorder

    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = info or (lambda _text: None)
    wrap = progress or _identity
    own_recorder = recorder is None
    if recorder is None:
        recorder = Recorder.for_command("demo", out / "demo.rrd")
    stages: dict[str, float] = {}
    try:
        cell = demo_cell()
        t0 = time.perf_counter()
        say("calibration: simulating the sphere session of the two workspace cameras")
        cal_info, calibrations = _calibrate(cell, out, quick=quick, seed=seed, wrap=wrap,
                                           recorder=recorder)
        stages["calibration"] = time.perf_counter() - t0
        say(f"calibration: F_RT {cal_info['f_rt_um']:.3f} um, RMS {cal_info['rms_px']:.4f} px, "
            f"pose error {cal_info['rotation_error_deg']:.4f} deg / "
            f"{cal_info['translation_error_mm']:.3f} mm")
        t0 = time.perf_counter()
        every = frame_every or (8 if quick else 3)
        result = asyncio.run(_session(cell, calibrations, out, recorder=recorder, say=say,
                                      wrap=wrap, seed=seed, frame_every=every,
                                      first_frames=1 if quick else 2))
        frame_s = float(result.pop("frame_s"))
        stages["camera frames"] = frame_s
        stages["guarded program"] = time.perf_counter() - t0 - frame_s
        summary = DemoSummary(
            out_dir=out, recording=recorder.path if recorder.enabled else None,
            wall_time_s=time.perf_counter() - t_start, stages_s=stages, calibration=cal_info,
            quick=quick, **result)
        atomic_write(out / "summary.json", json.dumps(summary.to_json(), indent=2) + "\n")
        _record_summary(recorder, summary)
    finally:
        if own_recorder:
            recorder.close()
    return summary


def _calibrate(cell: DemoCell, out: Path, *, quick: bool, seed: int, wrap: ProgressFn,
               recorder: Any) -> tuple[dict[str, Any], Any]:
    """Both cameras from one simulated session (one CMM point per position, an image
    from each camera): one calibration.json per camera, the relative pose in each;
    the first camera's is ``calibration.json``, the others ``calibration_NAME.json``.
    Returns the summary's ``calibration`` (the first camera's figures at the top
    level, every camera under ``cameras``) and every camera's calibration by name
    (the first first)."""
    from cmmvision.calibration.multicam import relative_poses
    from cmmvision.calibration.pipeline import calibrate_cameras, record_calibration
    from cmmvision.calibration.result import Calibration, write_calibration
    from cmmvision.calibration.session import load_session
    from cmmvision.sim.sessions import simulate_session

    session_dir = out / "calibration-session"
    if session_dir.exists():
        shutil.rmtree(session_dir)
    preset = calibration_preset(cell, quick=quick)
    simulate_session(preset, session_dir, seed=seed, progress=wrap)
    session = load_session(session_dir)

    def measure_progress(it: Iterable[Any], n: int) -> Iterator[Any]:
        return wrap(it, total=n, desc="calibrating")

    results = calibrate_cameras(session, progress=measure_progress)
    truth = {name: pose for name, _, pose in cell.cameras}
    ok = [(r.name, r.calibration) for r in results if isinstance(r.calibration, Calibration)]
    rel = relative_poses(ok)
    cameras: list[dict[str, Any]] = []
    calibrations: dict[str, Any] = {}
    for k, r in enumerate(results):
        cal = r.calibration
        if isinstance(cal, Calibration):
            cal = replace(cal, relative_poses=[p.to_json() for p in rel
                                               if r.name in (p.frm, p.to)])
        file = out / ("calibration.json" if k == 0 else f"calibration_{r.name}.json")
        write_calibration(cal, file)
        if not isinstance(cal, Calibration):
            raise CalibrationError(f"demo calibration of camera {r.name} failed: {cal.reason}")
        calibrations[r.name] = cal
        rot, trans = pose_error(cal.cmm2camera, truth[r.name])
        cameras.append({
            "name": r.name, "file": file.name, "images": len(r.session.rows),
            "usable": len(cal.usable), "method": cal.method,
            "f_rt_um": round(float(cal.reprojection_mean_um or float("nan")), 4),
            "rms_px": round(float(cal.reprojection_rms_px), 5),
            "rotation_error_deg": round(rot, 5), "translation_error_mm": round(trans, 4)})
        if k == 0:  # the tracking camera: its images, pose and residuals in the recording
            record_calibration(recorder, r.session, cal, r.measurements, jpeg_quality=60)
        c = cameras[-1]
        log_event(recorder, f"calibration of camera {r.name}: F_RT {c['f_rt_um']} um, RMS "
                            f"{c['rms_px']} px, pose error {c['rotation_error_deg']} deg / "
                            f"{c['translation_error_mm']} mm vs truth")
    info = {**{k: v for k, v in cameras[0].items() if k not in ("name", "file")},
            "cameras": cameras,
            "relative_poses": [{"from": p.frm, "to": p.to,
                                "baseline_mm": round(float(p.baseline_mm), 3),
                                "rotation_deg": round(float(p.rotation_deg), 4),
                                "baseline_std_mm": (None if p.baseline_std_mm is None else
                                                    round(float(p.baseline_std_mm), 5))}
                               for p in rel]}
    for p in info["relative_poses"]:
        log_event(recorder, f"cameras {p['from']} -> {p['to']}: baseline "
                            f"{p['baseline_mm']} mm, rotation {p['rotation_deg']} deg")
    return info, calibrations


@dataclass
class _Run:
    """What playing the program counted (filled by :func:`_play`)."""

    frames: int = 0
    frame_s: float = 0.0
    commands: int = 0
    moving: int = 0
    collisions: int = 0
    refused: list[RefusedMove] = field(default_factory=list)
    stopped_at: str | None = None


async def _session(cell: DemoCell, calibrations: dict[str, Any], out: Path, *, recorder: Any,
                   say: Callable[[str], None], wrap: ProgressFn, seed: int,
                   frame_every: int, first_frames: int) -> dict[str, Any]:
    """The cell live: the virtual CMM of the true cell behind the guard, the monitor
    tracking camera frames into the guard's world, the program played to its end or
    to the first refusal; the session part of the summary.

    The first camera tracks (its one-camera tracker through the monitor); the
    frame taker renders every camera of ``cameras`` and hands a tracker of
    several cameras all their images."""
    from cmmvision.collision.world import World
    from cmmvision.ippdme.client import Client
    from cmmvision.ippdme.program import read_program
    from cmmvision.ippdme.server import IppServer
    from cmmvision.ippdme.transport import server_address
    from cmmvision.monitor.guard import Guard, GuardPolicy
    from cmmvision.tracking.tracker import WorkspaceTracker
    from cmmvision.virtualcmm import VirtualCMM

    steps = read_program(PROGRAM_FILE)
    first = next(iter(calibrations))
    names = [first]
    cameras = {name: _Camera(cell, seed + 1000 * k, cam, pose)
               for k, (name, cam, pose) in enumerate(cell.cameras) if name in names}
    vcmm = VirtualCMM(cell.true_scene, speed_factor=SPEED_FACTOR)
    say("tracking: the reference image of the empty table")
    frames_dir = out / "frames"
    frames_dir.mkdir(exist_ok=True)
    references = {}
    for name, camera in cameras.items():
        references[name] = await asyncio.to_thread(camera.empty, vcmm.pivot_mm())
        _write_png(frames_dir / ("reference.png" if name == first else
                                 f"reference_{name}.png"), references[name])
    tracker = WorkspaceTracker(cell.scene, calibrations[first], reference_image=references[first])
    world = World.from_scene(cell.scene)
    _record_cell(recorder, cell, calibrations[first])

    log_path = out / "guard-log.jsonl"
    log_path.unlink(missing_ok=True)
    server = await IppServer(vcmm).serve_tcp("127.0.0.1", 0)
    cmm_port = server_address(server)[1]
    guard = Guard(world, cmm=("127.0.0.1", cmm_port), policy=GuardPolicy(clearance=True),
                  recorder=recorder.shared(), log_path=log_path)
    gserver = await guard.start(("127.0.0.1", 0))
    guard_port = server_address(gserver)[1]
    say(f"virtual CMM on 127.0.0.1:{cmm_port}, guard on 127.0.0.1:{guard_port}")
    monitor = _monitor(cell, world, tracker, recorder, vcmm, guard)
    run = _Run()
    client = await Client.connect("127.0.0.1", guard_port, timeout=60.0)
    try:
        await _play(steps, client, _FrameTaker(cameras, vcmm, monitor, frames_dir, run),
                    vcmm, monitor, run, say=say, wrap=wrap, frame_every=frame_every,
                    first_frames=first_frames)
    finally:
        await client.close()
        gserver.close()
        server.close()
        with _suppress():
            await gserver.wait_closed()
        with _suppress():
            await server.wait_closed()
        await asyncio.sleep(0)
        guard.close()
        monitor.close()
    if vcmm.last_collision is not None:
        run.collisions = max(run.collisions, 1)
    # the decisions: moves checked, and the closest allowed move (probing moves touch
    # the part by design: the guard's closest move is over the other moves)
    closest = guard.stats.closest_move
    unknown = [{"name": o.name, "aabb_mm": [[round(float(v), 1) for v in row]
                                            for row in o.bounds_mm()],
                "volume_l": round(_volume_mm3(o) * 1e-6, 3), "cameras": len(names)}
               for o in world.objects if o.origin == "obstacle"]
    # margins: k sigma of each camera-placed object's pose uncertainty, where this
    # cmmvision's world carries them (World.margins)
    margins = getattr(world, "margins", None)
    return {"frames": run.frames, "frame_s": run.frame_s, "fixture": _fixture_report(cell, tracker),
            "unknown_obstacles": unknown,
            "margins_mm": (None if margins is None else
                           {k: round(float(v), 4) for k, v in sorted(margins.items())}),
            "commands": run.commands, "moves_checked": guard.stats.moves_checked,
            "moves_refused": run.refused,
            "min_clearance_mm": None if closest is None else closest[0],
            "min_clearance_command": None if closest is None else closest[1],
            "cmm_collisions": run.collisions, "stopped_at": run.stopped_at}


def _monitor(cell: DemoCell, world: Any, tracker: Any, recorder: Any, vcmm: Any,
             guard: Any) -> Any:
    """The live monitor of the demo: it owns the tracker and the world updates (and logs
    frames, detections, the cell and the clearance time series).

    Its watchdogs do not blind the guard here because frames come between commands,
    not at 30 Hz.  It runs on the virtual CMM's simulated clock (the machine moves
    SPEED_FACTOR times faster than real time), so speeds and braking distances are the
    machine's; its cmm_time is logged in real seconds like the guard's.
    """
    from cmmvision.monitor.loop import Monitor, MonitorConfig
    from cmmvision.monitor.policy import Watchdogs

    sim_t0 = vcmm.now_s() - SPEED_FACTOR * (time.monotonic() - guard.started_s)
    return Monitor(cell.scene, world, tracker=tracker,
                   recorder=recorder.shared(time_scale=SPEED_FACTOR),
                   config=MonitorConfig(watchdogs=Watchdogs(
                       frame_timeout_s=3600.0, position_timeout_s=3600.0,
                       blind_is_stop=False)),
                   clock=lambda: vcmm.now_s() - sim_t0,
                   commanded=guard.commanded_legs)


class _FrameTaker:
    """One frame from every camera at the machine's current position, through the
    monitor (a tracker of one camera gets the first camera's image)."""

    def __init__(self, cameras: dict[str, _Camera], vcmm: Any, monitor: Any,
                 frames_dir: Path, run: _Run) -> None:
        self.cameras, self.vcmm, self.monitor = cameras, vcmm, monitor
        self.first = next(iter(cameras))
        self.frames_dir, self.run = frames_dir, run

    def _render(self, pivot_mm: np.ndarray) -> dict[str, np.ndarray]:
        return {name: cam.frame(pivot_mm) for name, cam in self.cameras.items()}

    async def __call__(self) -> None:
        run, monitor, vcmm = self.run, self.monitor, self.vcmm
        tf = time.perf_counter()
        monitor.on_position(vcmm.tip_machine_mm(),  # where the machine is, to mask it
                            velocity_mm_s=vcmm.tip_velocity_mm_s())
        imgs = await asyncio.to_thread(self._render, vcmm.pivot_mm())
        img = imgs[self.first]
        t_capture = monitor.clock()
        report = await asyncio.to_thread(monitor.track, imgs if len(imgs) > 1 else img)
        monitor.apply_frame(report, t_capture, frame=img)  # no guard check is in flight
        run.frames += 1
        if run.frames == 1:  # one frame kept for `cmmvision track` (README)
            for name, one in imgs.items():
                _write_png(self.frames_dir / ("0001.png" if name == self.first else
                                              f"0001_{name}.png"), one)
        run.frame_s += time.perf_counter() - tf


async def _play(steps: list[Any], client: Any, take_frame: _FrameTaker, vcmm: Any,
                monitor: Any, run: _Run, *, say: Callable[[str], None], wrap: ProgressFn,
                frame_every: int, first_frames: int) -> None:
    """The program line by line, each command sent when the previous one completed, a
    frame every ``frame_every`` moves; the CMM position sampled meanwhile.  At the
    first failure: ``ClearAllErrors``, ``EndSession``, stop (as measuring software
    does after an error of class 3)."""
    from cmmvision.monitor.guard import GUARD_CODES

    async def sample_positions() -> None:
        while True:  # the CMM position at 50 Hz real time while the program runs
            # with its velocity from the virtual CMM's motion profile: at 50 Hz real time
            # (2 Hz simulated) a finite difference would span corners and stops
            monitor.on_position(vcmm.tip_machine_mm(), velocity_mm_s=vcmm.tip_velocity_mm_s())
            await asyncio.sleep(0.02)

    sampler: asyncio.Task[None] | None = None
    try:
        # the camera watches before the program starts
        for _ in wrap(range(first_frames), total=first_frames, desc="first frames"):
            await take_frame()
        sampler = asyncio.get_running_loop().create_task(sample_positions())
        for step in wrap(steps, total=len(steps), desc="program"):
            cmd = step.command
            if cmd.name in ("GoTo", "PtMeas", "Home"):
                run.moving += 1
                if run.moving % frame_every == 0:
                    await take_frame()
            tr = await client.send_command(cmd)
            await asyncio.wait_for(asyncio.shield(tr.done), 60.0)
            run.commands += 1
            run.collisions += sum(1 for e in tr.errors if e.code == CMM_COLLISION_CODE)
            fail = tr.failure()
            if fail is None:
                continue
            err = fail.error
            if err.code in GUARD_CODES:
                run.refused.append(RefusedMove(cmd.tag, step.line, cmd.format(), err.code,
                                               err.text))
                say(f"guard refused line {step.line}: {cmd.format()}: {err.text}")
            else:
                say(f"line {step.line} {cmd.format()} failed: {err.code} {err.text}")
            run.stopped_at = f"line {step.line} ({cmd.tag} {cmd.name})"
            for name in ("ClearAllErrors", "EndSession"):
                t2 = await client.send(name)
                await asyncio.wait_for(asyncio.shield(t2.done), 60.0)
                run.commands += 1
            break
    finally:
        if sampler is not None:
            sampler.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sampler


def _fixture_report(cell: DemoCell, tracker: Any) -> dict[str, Any]:
    """Where the tracker found the fixture against its nominal and true poses.

    One definition of how far an object moved, as in `cmmvision track` and the
    events: the largest displacement of any point of the object (its hull's vertices).
    """
    from cmmvision.tracking.markers import object_deviation
    from cmmvision.tracking.tracker import extreme_points

    tracked = tracker.current_pose(cell.fixture)
    fixture_obj = cell.scene.object(cell.fixture)
    nominal = fixture_obj.pose
    hull = extreme_points(fixture_obj.mesh)
    found_mm, found_deg = object_deviation(tracked, nominal, hull)
    true_mm, true_deg = object_deviation(cell.fixture_true_pose, nominal, hull)
    error_mm, _ = object_deviation(tracked, cell.fixture_true_pose, hull)
    return {"name": cell.fixture, "found_deviation_mm": round(float(found_mm), 4),
            "found_deviation_deg": round(float(found_deg), 4),
            "true_deviation_mm": round(float(true_mm), 4),
            "true_deviation_deg": round(float(true_deg), 4),
            "error_mm": round(float(error_mm), 4)}


def _volume_mm3(obj: Any) -> float:
    """The volume of a world object's solid (its mesh; a box or hull when not closed)."""
    mesh = obj.mesh
    if mesh.is_volume:
        return float(abs(mesh.volume))
    return float(mesh.convex_hull.volume)


class _suppress:
    def __enter__(self) -> None:
        return None

    def __exit__(self, exc_type: Any, *_: Any) -> bool:
        return exc_type is not None and issubclass(exc_type, Exception)


def _write_png(path: Path, image: np.ndarray) -> None:
    atomic_write_image(path, image)


# ------------------------------------------------------------------ rerun


def _record_cell(recorder: Any, cell: DemoCell, calibration: Any) -> None:
    """The true cell (static, dim) so the recording shows what the CAD scene lacks."""
    if not recorder.enabled:
        return
    for o in cell.true_scene.objects:
        if o.name in (EXTRA_CLAMP_NAME, cell.fixture):
            recorder.mesh(paths.truth_path(o.name), o.pose.apply(o.mesh.vertices), o.mesh.faces,
                          rgba=(255, 255, 255, 60))
    log_event(recorder, f"true cell: {cell.fixture} shifted by {FIXTURE_SHIFT_MM} mm and "
                            f"{FIXTURE_YAW_DEG} deg; {EXTRA_CLAMP_NAME} not in the CAD scene")


def _record_summary(recorder: Any, summary: DemoSummary) -> None:
    if not recorder.enabled:
        return
    text = "\n".join(["# cmmvision demo", "", *[f"- {line}" for line in summary.lines()], "",
                      "```json", json.dumps(summary.to_json(), indent=1), "```", ""])
    recorder.document(paths.SUMMARY, text)
    recorder.values(paths.SUMMARY, **{paths.SUMMARY_JSON_FIELD: json.dumps(summary.to_json())})


__all__ = ["run_demo", "DemoSummary", "RefusedMove", "DemoCell", "demo_cell",
           "calibration_preset", "pose_error", "CLAMP_MOVE_LINE"]
