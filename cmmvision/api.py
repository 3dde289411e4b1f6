"""The few entry points a script needs, importable from :mod:`cmmvision` itself.

::

    import cmmvision as cv

    session = cv.load_session("sessions/paper")
    cal = cv.calibrate(session, out="sessions/paper/calibration.json")
    scene = cv.load_scene(cv.data_path("collision", "demo", "scene.toml"))
    move = cv.check_move(scene, (350, 500, 200), (350, 500, 150))

Each function validates its arguments, delegates to the sub-package that does
the work (the same code the command line runs) and returns that package's
typed result: frozen dataclasses such as
:class:`~cmmvision.calibration.result.Calibration`,
:class:`~cmmvision.calibration.check.CheckReport`,
:class:`~cmmvision.collision.scene.Scene`,
:class:`~cmmvision.monitor.pathcheck.PathMove` and
:class:`~cmmvision.monitor.pathcheck.PathReport`,
:class:`~cmmvision.tracking.tracker.FrameReport`.  Heavy modules (fcl,
open3d, opencv) are imported when a function is called, never by
``import cmmvision``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from cmmvision.resources import data_path

if TYPE_CHECKING:
    import numpy as np

    from cmmvision.calibration.check import CheckLimits, CheckReport
    from cmmvision.calibration.result import Calibration
    from cmmvision.calibration.session import Session
    from cmmvision.collision.engine import Engine
    from cmmvision.collision.scene import Scene
    from cmmvision.ippdme.client import SyncClient
    from cmmvision.ippdme.program import ProgramStep
    from cmmvision.monitor.pathcheck import PathMove, PathReport
    from cmmvision.tracking.tracker import FrameReport

__all__ = ["calibrate", "check_calibration", "check_move", "check_program", "connect",
           "data_path", "load_calibration", "load_scene", "load_session", "make_engine",
           "simulate_session", "track_image"]

PathLike = str | Path


# ---------------------------------------------------------------- calibration

def load_session(path: PathLike) -> Session:
    """Read a calibration session folder (or its ``session.toml``).

    Parameters
    ----------
    path : str or Path
        The folder holding ``session.toml``, ``camera.yaml``, ``spheres.csv``
        and the images.

    Returns
    -------
    Session

    Raises
    ------
    InputError
        A missing or malformed file, naming the file, row and key.
    """
    from cmmvision.calibration.session import load_session as _load

    return _load(path)


def simulate_session(out_dir: PathLike, preset: str | PathLike = "paper", *,
                     seed: int | None = None, groups: int | None = None,
                     positions: int | None = None) -> Path:
    """Write a simulated calibration session (with ``truth.json``) into ``out_dir``.

    Parameters
    ----------
    out_dir : str or Path
        A new or empty folder (an earlier simulated session is replaced).
    preset : str or Path
        A built-in preset (``paper``, ``wide``, ``noisy``) or a preset TOML file.
    seed, groups, positions : int, optional
        Override the preset's seed, group count and good positions per group
        (a small session: ``groups=1, positions=8``).

    Returns
    -------
    Path
        The session folder.

    Raises
    ------
    InputError
        An unknown preset, a bad preset file, or an ``out_dir`` that holds
        something else.
    """
    from cmmvision.sim.sessions import simulate_session as _simulate

    return _simulate(preset, out_dir, seed=seed, groups=groups, positions=positions)


def calibrate(session: Session | PathLike, *, method: str | None = None, processes: int = 1,
              out: PathLike | None = None) -> Calibration:
    """Calibrate the camera to the CMM from a session (what ``cmmvision calibrate`` does).

    Parameters
    ----------
    session : Session, str or Path
        A loaded session or its folder.
    method : str, optional
        The centre-image method (``cone``, ``paper``, ``conic``,
        ``conventional``); default the project's default (``cone``).
    processes : int
        Processes measuring images in parallel.
    out : str or Path, optional
        Also write ``calibration.json`` here.

    Returns
    -------
    Calibration
        ``cmm2camera`` (``X_cam = R X_cmm + T``), the camera, the figures
        (``reprojection_mean_um``, ``reprojection_rms_px``), the covariance and
        one observation per image (unusable ones with their ``error``).

    Raises
    ------
    InputError
        Bad session files.
    CalibrationError
        Fewer than 6 usable images, or the pose could not be computed from the
        observations (``out`` is written all the same, with ``"status": "failed"``
        and every row with its error).
    """
    from cmmvision.calibration.centers import DEFAULT_METHOD
    from cmmvision.calibration.pipeline import calibrate_session
    from cmmvision.calibration.result import FailedCalibration, write_calibration
    from cmmvision.exceptions import CalibrationError

    sess = load_session(session) if isinstance(session, str | Path) else session
    if not isinstance(processes, int) or processes < 1:
        raise ValueError(f"processes must be a positive int, got {processes!r}")
    cal, _ = calibrate_session(sess, method or DEFAULT_METHOD, processes=processes)
    if out is not None:
        write_calibration(cal, out)
    if isinstance(cal, FailedCalibration):
        raise CalibrationError(f"calibration failed: {cal.reason}")
    return cal


def load_calibration(path: PathLike) -> Calibration:
    """Read a ``calibration.json`` (its ``camera.yaml`` is found relative to it).

    Raises
    ------
    InputError
        A missing or malformed file, naming the key.
    """
    from cmmvision.calibration.result import load_calibration as _load

    return _load(path)


def check_calibration(session: Session | PathLike, calibration: Calibration | PathLike, *,
                      limits: CheckLimits | None = None,
                      max_reprojection_um: float | None = None,
                      max_reprojection_px: float | None = None,
                      max_pose_change_mm: float | None = None,
                      method: str | None = None) -> CheckReport:
    """Re-measure a session against a calibration: has the camera moved?

    Parameters
    ----------
    session : Session, str or Path
        New images of the sphere (same camera).
    calibration : Calibration, str or Path
        The calibration to check, or its ``calibration.json``.
    limits : CheckLimits, optional
        Thresholds (e.g. from :func:`cmmvision.calibration.check.load_limits`);
        the keyword thresholds below override them.
    max_reprojection_um, max_reprojection_px, max_pose_change_mm : float, optional
        Fail when the mean reprojection distance (um), the RMS reprojection
        (px) or the largest move of a point of the working volume (mm) exceeds
        this.
    method : str, optional
        Centre-image method (default: the calibration's).

    Returns
    -------
    CheckReport
        ``passed``, the one-line ``verdict``, the figures and the ``failures``.

    Raises
    ------
    InputError
        Bad files, another camera than the calibration's, fewer than 6 usable images.
    """
    from cmmvision.calibration.check import CheckLimits, run_check

    sess = load_session(session) if isinstance(session, str | Path) else session
    cal = load_calibration(calibration) if isinstance(calibration, str | Path) else calibration
    lim = (limits or CheckLimits()).override(max_reprojection_um=max_reprojection_um,
                                             max_reprojection_px=max_reprojection_px,
                                             max_pose_change_mm=max_pose_change_mm)
    return run_check(sess, cal, lim, method=method)


# ---------------------------------------------------------------- collision

def load_scene(path: PathLike) -> Scene:
    """Read a ``scene.toml`` (or the folder holding it): objects, machine, probe, safety.

    Raises
    ------
    InputError
        A missing or malformed file (the scene's or a mesh, machine or probe
        file it names), naming the file and key.
    """
    from cmmvision.collision.scene import load_scene as _load

    return _load(path)


def make_engine(scene: Scene) -> Engine:
    """The collision engine over a scene's world (build it once to check many moves).

    Parameters
    ----------
    scene : Scene

    Returns
    -------
    Engine
        Pass it to :func:`check_move` and :func:`check_program` instead of the
        scene: building the engine (meshes into FCL) is the slow part.
    """
    from cmmvision.collision.engine import Engine
    from cmmvision.collision.world import World

    return Engine(World.from_scene(scene))


def _engine(scene: Scene | Engine) -> Engine:
    from cmmvision.collision.engine import Engine

    return scene if isinstance(scene, Engine) else make_engine(scene)


def _point(value: Sequence[float] | np.ndarray, name: str) -> tuple[float, float, float]:
    try:
        vals = [float(v) for v in value]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be three numbers (X, Y, Z in mm), got {value!r}"
                         ) from None
    if len(vals) != 3 or not all(math.isfinite(v) and abs(v) < 1e9 for v in vals):
        raise ValueError(f"{name} must be three finite numbers (X, Y, Z in mm), got {value!r}")
    return vals[0], vals[1], vals[2]


def check_move(scene: Scene | Engine, start_mm: Sequence[float] | np.ndarray,
               end_mm: Sequence[float] | np.ndarray) -> PathMove:
    """Check one straight move of the probe tip (a ``GoTo``) against the scene.

    The move is checked as ``check-path`` checks a ``GoTo`` line: the whole
    probe and machine swept from ``start_mm`` to ``end_mm`` with the scene's
    probe and head angles, judged by the scene's ``[safety]`` margins.

    Parameters
    ----------
    scene : Scene or Engine
        The cell (an :func:`make_engine` engine to check many moves quickly).
    start_mm, end_mm : array_like, shape (3,), mm
        Tip centre before and after the move, CMM coordinates.

    Returns
    -------
    PathMove
        ``status`` (``clear``, ``warn`` or ``collision``), ``min_clearance_mm``
        and the ``closest`` approach or the first ``contact`` (object, probe
        part, point).

    Raises
    ------
    ValueError
        A point that is not three finite numbers.

    Notes
    -----
    A start inside an object, or a move beyond the machine's travel, is a
    ``collision`` (fail closed), not an error.
    """
    from cmmvision.ippdme.program import ProgramStep
    from cmmvision.ippdme.protocol import parse_command

    start = _point(start_mm, "start_mm")
    x, y, z = _point(end_mm, "end_mm")
    step = ProgramStep(1, parse_command(f"00001 GoTo(X({x:.6f}), Y({y:.6f}), Z({z:.6f}))"))
    report = check_program(scene, [step], start)
    if len(report.moves) != 1:
        raise RuntimeError(f"check_move: expected one checked move, got {len(report.moves)}")
    return report.moves[0]


def check_program(scene: Scene | Engine, program: PathLike | Sequence[ProgramStep],
                  start_mm: Sequence[float] | np.ndarray) -> PathReport:
    """Check every move of an I++ DME program offline (what ``cmmvision check-path`` does).

    Parameters
    ----------
    scene : Scene or Engine
        The cell.
    program : str, Path or sequence of ProgramStep
        A program file, or steps from :func:`cmmvision.ippdme.program.parse_program`.
    start_mm : array_like, shape (3,), mm
        Tip centre before the first command.

    Returns
    -------
    PathReport
        ``moves`` (one :class:`~cmmvision.monitor.pathcheck.PathMove` per
        moving command), ``notes`` (commands that were not checked and why),
        ``summary()`` (counts per status) and ``exit_code`` (1 when a move is a
        collision).

    Raises
    ------
    InputError
        A program file that cannot be read or a moving command with bad
        arguments (naming the file and line).
    """
    from cmmvision.ippdme.program import read_program
    from cmmvision.monitor.pathcheck import check_program as _check

    start = _point(start_mm, "start_mm")
    if isinstance(program, str | Path):
        steps = read_program(program)
        lines = Path(program).read_text(encoding="ascii").splitlines()
        return _check(_engine(scene), steps, start, lines=lines, source=str(program))
    return _check(_engine(scene), list(program), start)


# ---------------------------------------------------------------- I++ DME

def connect(host: str = "127.0.0.1", port: int = 1294, *, timeout_s: float = 120.0
            ) -> SyncClient:
    """Connect to an I++ DME server (a CMM controller, ``cmmvision serve`` or the guard).

    Parameters
    ----------
    host : str
    port : int
    timeout_s : float
        How long a command may take before it fails, s.

    Returns
    -------
    SyncClient
        A blocking client: ``start_session()``, ``home()``, ``goto(x=, y=, z=)``,
        ``ptmeas(x, y, z, ijk=)``, ``end_session()``, ``close()`` (also a context
        manager).

    Raises
    ------
    OSError
        When nothing listens there.
    """
    from cmmvision.ippdme.client import SyncClient

    return SyncClient(host, port, timeout=timeout_s)


# ---------------------------------------------------------------- tracking

def track_image(scene: Scene, calibration: Calibration,
                image: PathLike | np.ndarray, *,
                reference: PathLike | np.ndarray | None = None) -> FrameReport:
    """Find the scene's marker-tracked objects (and unknown obstacles) in one image.

    Parameters
    ----------
    scene : Scene
        Objects with an ``[object.marker]`` are looked for.
    calibration : Calibration
        The camera and its pose (``cmm2camera``).
    image : str, Path or ndarray, shape (H, W), uint8
        The camera's image (an 8- or 16-bit file is read as 8-bit grey).
    reference : str, Path or ndarray, optional
        The empty table from the same camera; without it unknown objects are
        not looked for.

    Returns
    -------
    FrameReport
        ``objects`` (per tracked object: ``detected``, ``pose``,
        ``deviation_mm``, ``deviation_deg``) and ``seen_unknown``.  For a
        stream of frames keep one
        :class:`~cmmvision.tracking.tracker.WorkspaceTracker` instead.

    Raises
    ------
    InputError
        An unreadable image or one of another size than the camera's.
    """
    import numpy as np

    from cmmvision.exceptions import InputError
    from cmmvision.fileio import read_grey
    from cmmvision.tracking.tracker import WorkspaceTracker

    cam = calibration.camera

    def grey(value: PathLike | np.ndarray, what: str) -> np.ndarray:
        img = read_grey(Path(value), where=what) if isinstance(value, str | Path) \
            else np.asarray(value)
        if img.shape[:2] != (cam.height, cam.width):
            raise InputError(f"image is {img.shape[1]}x{img.shape[0]}", where=what,
                             expected=f"{cam.width}x{cam.height} like the camera")
        return img

    ref = None if reference is None else grey(reference, "reference")
    tracker = WorkspaceTracker(scene, calibration, reference_image=ref)
    return tracker.process(grey(image, "image"))
