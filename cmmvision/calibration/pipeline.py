"""The calibration pipeline: a session folder -> observations -> fits -> :class:`Calibration`.

Per image (independent, optionally in a process pool): read, find the sphere
(:func:`~cmmvision.calibration.detect.find_sphere`), sub-pixel edges
(:func:`~cmmvision.calibration.edges.extract_edges`), the centre image by the
chosen method (:func:`~cmmvision.calibration.centers.estimate_center`).  An
image that fails at any step becomes an observation with ``center_px`` None
and an ``error``; the others are registered
(:func:`~cmmvision.calibration.registration.register`): over every usable
observation, then per group, then the stability over the groups.

The I/O (reading images, the Rerun recording) is in :func:`measure_file`,
:func:`calibrate_session` and :func:`record_calibration`; the core,
:func:`calibrate_measurements`, works on measured edge points only.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cmmvision.calibration.centers import (
    DEFAULT_METHOD,
    METHODS,
    CenterEstimate,
    estimate_center,
)
from cmmvision.calibration.conics import FailedFit
from cmmvision.calibration.registration import MIN_OBSERVATIONS, register, stability
from cmmvision.calibration.result import Calibration, GroupResult, ObservationResult
from cmmvision.calibration.session import Session
from cmmvision.camera import Camera
from cmmvision.exceptions import InputError
from cmmvision.frames import RigidTransform


@dataclass(frozen=True)
class ImageMeasurement:
    """What one image gave: edge points and the centre estimate, or an error.

    Parameters
    ----------
    edges_px : ndarray, shape (N, 2), px
        Sub-pixel edge points, captured pixels (empty on failure).
    center : CenterEstimate or None
    error : str or None
    """

    edges_px: np.ndarray
    center: CenterEstimate | None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.center is not None


def read_image(path: str | Path) -> np.ndarray | str:
    """An image as an array (8/16-bit, grey or colour), or the reason it cannot be read."""
    p = Path(path)
    if not p.is_file():
        return f"image not found: {p}"
    try:
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    except cv2.error:
        img = None
    if img is None or img.size == 0:
        return "corrupt or unreadable image"
    return np.asarray(img)


def measure_image(image: np.ndarray, camera: Camera, method: str = DEFAULT_METHOD, *,
                  diameter_mm: float | None = None) -> ImageMeasurement:
    """Find the sphere, extract its edges and estimate the centre image in one image array."""
    from cmmvision.calibration.detect import find_sphere
    from cmmvision.calibration.edges import EdgeOptions, extract_edges

    if image.shape[:2] != (camera.height, camera.width):
        return ImageMeasurement(np.zeros((0, 2)), None,
                                f"image is {image.shape[1]}x{image.shape[0]} px, the camera "
                                f"{camera.width}x{camera.height}")
    try:
        cand = find_sphere(image)
    except ValueError as exc:
        return ImageMeasurement(np.zeros((0, 2)), None, f"unusable image: {exc}")
    if not cand:
        return ImageMeasurement(np.zeros((0, 2)), None, str(getattr(cand, "reason", cand)))
    # The shading-aware edge model needs the camera: the limb's surface normals are
    # those of the rays (through the lens model) meeting the sphere, exact in
    # perspective for off-axis spheres (see edges.EdgeOptions.camera).
    edges = extract_edges(image, cand, options=EdgeOptions(camera=camera))
    if not edges.ok:
        return ImageMeasurement(np.zeros((0, 2)), None, edges.reason or "no usable edge")
    est = estimate_center(edges.points_px, camera, method, diameter_mm=diameter_mm)
    if isinstance(est, FailedFit):
        return ImageMeasurement(edges.points_px, None, f"fit failed: {est.reason}")
    return ImageMeasurement(edges.points_px, est)


def measure_file(path: str | Path, camera: Camera, method: str = DEFAULT_METHOD, *,
                 diameter_mm: float | None = None) -> ImageMeasurement:
    """:func:`measure_image` on an image file; an unreadable file is an error value."""
    img = read_image(path)
    if isinstance(img, str):
        return ImageMeasurement(np.zeros((0, 2)), None, img)
    return measure_image(img, camera, method, diameter_mm=diameter_mm)


def _measure_job(args: tuple[str, Camera, str, float]) -> ImageMeasurement:
    path, camera, method, dia = args
    return measure_file(path, camera, method, diameter_mm=dia)


def measure_session(session: Session, method: str = DEFAULT_METHOD, *, processes: int = 1,
                    progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
                    ) -> list[ImageMeasurement]:
    """Measure every image of a session, in order (a pool of ``processes`` when > 1)."""
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}", where="--method",
                         expected=", ".join(METHODS))
    jobs = [(str(r.image), session.camera, method, session.diameter_mm) for r in session.rows]
    wrap = progress or (lambda it, n: it)
    if processes <= 1 or len(jobs) < 4:
        return list(wrap((_measure_job(j) for j in jobs), len(jobs)))
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=processes) as pool:
        it: Iterator[ImageMeasurement] = pool.map(_measure_job, jobs, chunksize=4)
        return list(wrap(it, len(jobs)))


def _group_fit(cmm: np.ndarray, uv: np.ndarray, camera: Camera) -> Any:
    return register(cmm, uv, camera)


def calibrate_measurements(session: Session, measurements: list[ImageMeasurement],
                           method: str = DEFAULT_METHOD) -> Calibration:
    """Register the camera from measured centre images (no I/O).

    Parameters
    ----------
    session : Session
    measurements : list of ImageMeasurement
        One per session row, in order.
    method : str

    Returns
    -------
    Calibration

    Raises
    ------
    InputError
        When fewer than 6 observations are usable (naming the unusable rows).
    """
    rows = session.rows
    if len(measurements) != len(rows):
        raise ValueError(f"{len(measurements)} measurements for {len(rows)} rows")
    camera = session.camera
    usable = [i for i, m in enumerate(measurements) if m.ok]
    if len(usable) < MIN_OBSERVATIONS:
        bad = [f"line {rows[i].line} ({rows[i].name}: {measurements[i].error})"
               for i in range(len(rows)) if not measurements[i].ok]
        raise InputError(
            f"only {len(usable)} usable observation{'s' if len(usable) != 1 else ''}; "
            f"unusable: {'; '.join(bad[:5])}{' ...' if len(bad) > 5 else ''}",
            file=session.points_path, expected=f"at least {MIN_OBSERVATIONS} usable rows")
    cmm = np.array([rows[i].cmm_mm for i in usable])
    uv = np.array([measurements[i].center.center_px for i in usable])  # type: ignore[union-attr]
    reg = register(cmm, uv, camera)
    outlier_rows = {usable[k] for k in reg.outliers}

    groups: list[GroupResult] = []
    poses: list[RigidTransform] = []
    for g in session.groups:
        sel = [k for k, i in enumerate(usable) if rows[i].group == g and i not in outlier_rows]
        if len(sel) < MIN_OBSERVATIONS:
            continue
        gr = register(cmm[sel], uv[sel], camera)
        groups.append(GroupResult(g, gr.cmm2camera, gr.mean_um, gr.rms_px,
                                  int(gr.inliers.sum())))
        poses.append(gr.cmm2camera)
    stab = stab_paper = None
    if len(poses) >= 2:
        stab, stab_paper = stability(poses)

    obs: list[ObservationResult] = []
    pos = {i: k for k, i in enumerate(usable)}
    for i, (row, m) in enumerate(zip(rows, measurements)):
        if m.center is None:
            obs.append(ObservationResult(row.name, row.group, None, None, len(m.edges_px),
                                         None, m.error or "unusable", row.cmm_mm, row.line))
            continue
        c = m.center
        obs.append(ObservationResult(
            row.name, row.group, c.center_px, c.ellipse_px.to_json(), len(m.edges_px),
            reg.residuals_px[pos[i]], None, row.cmm_mm, row.line, i in outlier_rows,
            c.center_cam_mm))
    return Calibration(
        cmm2camera=reg.cmm2camera, camera=camera, method=method,
        reprojection_mean_um=reg.mean_um, reprojection_rms_px=reg.rms_px, groups=groups,
        stability=stab, stability_paper=stab_paper, observations=obs,
        covariance=reg.covariance, camera_path=session.camera_path.resolve(),
        session=session.root.resolve())


def calibrate_session(session: Session, method: str = DEFAULT_METHOD, *, processes: int = 1,
                      progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
                      ) -> tuple[Calibration, list[ImageMeasurement]]:
    """Measure every image and register: the whole pipeline (see the module docstring)."""
    meas = measure_session(session, method, processes=processes, progress=progress)
    return calibrate_measurements(session, meas, method), meas


# ------------------------------------------------------------------- rerun
def record_calibration(recorder: Any, session: Session, calibration: Calibration,
                       measurements: list[ImageMeasurement], *,
                       jpeg_quality: int | None = 75) -> None:
    """Log a calibration to a :class:`~cmmvision.viz.rerun_log.Recorder`.

    Per image (timeline ``image``): the image, its edge points, fitted ellipse,
    ellipse centre and centre image, under ``calibration/image``; the 3D scene
    in CMM coordinates under ``world/``: sphere positions, the camera as a
    pinhole frustum at its calibrated pose (``world/camera``), and residual
    segments from each CMM point to the back-projected centre image ray.
    """
    from cmmvision.viz.rerun_log import color

    cam = calibration.camera
    cal2 = calibration.cmm2camera.inverse()  # camera2cmm
    recorder.transform("world/camera", cal2.rotation, cal2.translation, static=True)
    recorder.pinhole("world/camera/image", cam.matrix, cam.width, cam.height,
                     image_plane_distance=50.0)
    pts = np.array([r.cmm_mm for r in session.rows])
    labels = [r.name for r in session.rows]
    recorder.points3d("world/spheres", pts, rgba=color("cmm_point"),
                      radii=0.5 * session.diameter_mm, labels=labels, static=True)
    segs = []
    for row, obs in zip(session.rows, calibration.observations):
        if obs.center_px is None:
            continue
        ray_cam = cam.rays(obs.center_px)[0]
        x_cam = calibration.cmm2camera.apply(row.cmm_mm)
        foot = ray_cam * float(ray_cam @ x_cam)  # closest point of the ray to the CMM point
        segs.append(np.array([row.cmm_mm, cal2.apply(foot)]))
    if segs:
        recorder.lines3d("world/residuals", segs, rgba=color("residual"), static=True)
    recorder.text("events", f"calibration ({calibration.method}): "
                            f"F_RT {calibration.reprojection_mean_um} um, "
                            f"RMS {calibration.reprojection_rms_px:.4f} px")
    for k, (row, m, obs) in enumerate(zip(session.rows, measurements,
                                          calibration.observations)):
        recorder.set_time("image", sequence=k)
        img = read_image(row.image)
        if not isinstance(img, str):
            recorder.image("calibration/image", img, jpeg_quality=jpeg_quality)
        if len(m.edges_px):
            recorder.points2d("calibration/image/edges", m.edges_px, rgba=color("edge"),
                              radii=0.5)
        if m.center is not None:
            e = m.center.ellipse_px
            curve = e.sample(180)
            recorder.lines2d("calibration/image/ellipse", [np.vstack([curve, curve[:1]])],
                             rgba=color("ellipse"))
            recorder.points2d("calibration/image/ellipse_center", e.center,
                              rgba=color("ellipse_center"), radii=2.0)
            recorder.points2d("calibration/image/center", m.center.center_px,
                              rgba=color("center"), radii=2.0)
            if obs.residual_px is not None:
                proj = m.center.center_px - obs.residual_px
                recorder.points2d("calibration/image/projected_cmm", proj,
                                  rgba=color("cmm_point"), radii=1.5)
        else:
            recorder.text("events", f"{row.name}: {m.error}", level="WARN")
