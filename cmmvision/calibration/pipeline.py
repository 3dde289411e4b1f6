"""The calibration pipeline: a session folder -> observations -> fits -> :class:`Calibration`.

Finding the sphere is a session-level step (:mod:`~cmmvision.calibration.locate`):
every image's candidate outlines
(:func:`~cmmvision.calibration.detect.sphere_candidates`, optionally in a
process pool), then the one candidate per image that agrees with a rough pose
of the camera (the CMM put the sphere at known points), and a local search
where the pose predicts a sphere that no candidate matched.  Then per image
(independent, optionally in a process pool): sub-pixel edges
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
from dataclasses import dataclass, field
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
from cmmvision.calibration.detect import SphereCandidate
from cmmvision.calibration.registration import MIN_OBSERVATIONS, register, stability
from cmmvision.calibration.result import (
    Calibration,
    FailedCalibration,
    GroupResult,
    ObservationResult,
)
from cmmvision.calibration.session import Session
from cmmvision.camera import Camera
from cmmvision.exceptions import CalibrationError, InputError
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
    found_by : str
        How the sphere was found: ``"seed"`` (the row's seed columns),
        ``"detected"`` (a candidate of the whole image that agrees with the
        session's rough pose), ``"predicted"`` (found by a local search where the
        rough pose put it), ``"detected, no rough pose"`` (the best candidate of
        the image, unchecked: too few images agreed on a pose), or ``""``.
    edge_model : dict
        The per-image report of the edge estimator (see
        :attr:`cmmvision.calibration.edges.EdgeResult.model_report`).
    """

    edges_px: np.ndarray
    center: CenterEstimate | None
    error: str | None = None
    found_by: str = ""
    edge_model: dict[str, Any] = field(default_factory=dict)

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


def _size_error(image: np.ndarray, camera: Camera) -> str | None:
    if image.shape[:2] != (camera.height, camera.width):
        return (f"image is {image.shape[1]}x{image.shape[0]} px, the camera "
                f"{camera.width}x{camera.height}")
    return None


def measure_image(image: np.ndarray, camera: Camera, method: str = DEFAULT_METHOD, *,
                  diameter_mm: float | None = None,
                  candidate: SphereCandidate | None = None,
                  found_by: str = "", edges: str = "auto") -> ImageMeasurement:
    """Extract the sphere's edges and estimate the centre image in one image array.

    Parameters
    ----------
    image : ndarray
    camera : Camera
    method : str
    diameter_mm : float, optional
    candidate : SphereCandidate, optional
        The sphere's approximate outline (from the session's search,
        :func:`measure_session`); None: the single-image detector
        (:func:`~cmmvision.calibration.detect.find_sphere`, else the best of
        :func:`~cmmvision.calibration.detect.sphere_candidates`).
    found_by : str
        Kept in the result (see :class:`ImageMeasurement`).
    edges : str
        The edge estimator (:class:`~cmmvision.calibration.edges.EdgeOptions`
        ``bias_correction``): ``"auto"`` (the edge model where the image fits it,
        else the paper's Gaussian edge), ``"model"`` or ``"none"``.
    """
    from cmmvision.calibration.detect import find_sphere, sphere_candidates
    from cmmvision.calibration.edges import EdgeOptions, extract_edges

    bad = _size_error(image, camera)
    if bad:
        return ImageMeasurement(np.zeros((0, 2)), None, bad)
    cand: Any = candidate
    if cand is None:
        try:
            cand = find_sphere(image)
            if not cand:
                best = sphere_candidates(image)
                cand = best[0] if best else cand
            found_by = found_by or "detected, no rough pose"
        except ValueError as exc:
            return ImageMeasurement(np.zeros((0, 2)), None, f"unusable image: {exc}")
    if not cand:
        return ImageMeasurement(np.zeros((0, 2)), None, str(getattr(cand, "reason", cand)))
    # The shading-aware edge model needs the camera: the limb's surface normals are
    # those of the rays (through the lens model) meeting the sphere, exact in
    # perspective for off-axis spheres (see edges.EdgeOptions.camera).
    try:
        res = extract_edges(image, cand, options=EdgeOptions(camera=camera,
                                                             bias_correction=edges))
    except ValueError as exc:
        return ImageMeasurement(np.zeros((0, 2)), None, f"unusable image: {exc}", found_by)
    report = res.model_report
    if not res.ok:
        return ImageMeasurement(np.zeros((0, 2)), None, res.reason or "no usable edge",
                                found_by, report)
    est = estimate_center(res.points_px, camera, method, diameter_mm=diameter_mm)
    if isinstance(est, FailedFit):
        return ImageMeasurement(res.points_px, None, f"fit failed: {est.reason}", found_by,
                                report)
    return ImageMeasurement(res.points_px, est, None, found_by, report)


def measure_file(path: str | Path, camera: Camera, method: str = DEFAULT_METHOD, *,
                 diameter_mm: float | None = None) -> ImageMeasurement:
    """:func:`measure_image` on an image file; an unreadable file is an error value."""
    img = read_image(path)
    if isinstance(img, str):
        return ImageMeasurement(np.zeros((0, 2)), None, img)
    return measure_image(img, camera, method, diameter_mm=diameter_mm)


# -------------------------------------------------------------- finding, per session
def _seed_candidate(seed: Any, shape: tuple[int, ...]) -> SphereCandidate:
    from cmmvision.calibration.detect import _candidate

    u, v, r = (float(x) for x in seed)
    return _candidate(np.array([u, v]), np.array([r, r]), 0.0, 1.0, 1.0, shape, 8.0)


def _candidates_job(args: tuple[str, Any, str | None]) -> list[SphereCandidate] | str:
    """A row's candidates (or why its image cannot be used): the seed, or the whole image."""
    from cmmvision.calibration.detect import sphere_candidates

    path, seed, problem = args
    if problem is not None:  # known bad before reading (session.SessionRow.problem)
        return problem
    img = read_image(path)
    if isinstance(img, str):
        return img
    try:
        if seed is None:
            return sphere_candidates(img)
        cand = _seed_candidate(seed, img.shape)
        # the outline near the seed (a person's seed is rough), else the seed itself
        from cmmvision.calibration.locate import Prediction, match

        pred = Prediction(cand.center_px, cand.radius_px, max(0.2 * cand.radius_px, 6.0))
        near = sphere_candidates(img, roi_px=pred.roi_px(img.shape[1], img.shape[0]),
                                 min_radius_px=0.75 * cand.radius_px,
                                 max_radius_px=1.3 * cand.radius_px)
        k = match(near, pred)
        return [near[k] if k is not None else cand]
    except ValueError as exc:
        return f"unusable image: {exc}"


def _measure_job(args: tuple[str, Camera, str, float, Any, Any, str, str, str | None]
                 ) -> ImageMeasurement:
    """Measure one row: with its chosen candidate, or after a local search at a prediction."""
    from cmmvision.calibration.detect import sphere_candidates
    from cmmvision.calibration.locate import match

    path, camera, method, dia, cand, pred, found_by, edges, problem = args
    if problem is not None:  # known bad before reading (session.SessionRow.problem)
        return ImageMeasurement(np.zeros((0, 2)), None, problem)
    img = read_image(path)
    if isinstance(img, str):
        return ImageMeasurement(np.zeros((0, 2)), None, img)
    bad = _size_error(img, camera)
    if bad:
        return ImageMeasurement(np.zeros((0, 2)), None, bad)
    if pred is not None and not pred.inside(img.shape[1], img.shape[0]):
        u, v = pred.outline_px
        return ImageMeasurement(
            np.zeros((0, 2)), None,
            f"sphere cut by the image border (about ({u:.0f}, {v:.0f}), radius "
            f"{pred.radius_px:.0f} px, from the other images' rough pose)", found_by)
    if cand is None and pred is not None:
        try:
            near = sphere_candidates(img, roi_px=pred.roi_px(img.shape[1], img.shape[0]),
                                     min_radius_px=max(2.0, 0.75 * pred.radius_px),
                                     max_radius_px=1.3 * pred.radius_px)
        except ValueError as exc:
            return ImageMeasurement(np.zeros((0, 2)), None, f"unusable image: {exc}")
        k = match(near, pred)
        if k is None:
            u, v = pred.outline_px
            return ImageMeasurement(
                np.zeros((0, 2)), None,
                f"no sphere where the CMM point puts it (about ({u:.0f}, {v:.0f}), "
                f"radius {pred.radius_px:.0f} px, from the other images' rough pose)")
        cand, found_by = near[k], "predicted"
    if cand is None:
        return ImageMeasurement(np.zeros((0, 2)), None, "no sphere found")
    meas = measure_image(img, camera, method, diameter_mm=dia, candidate=cand,
                         found_by=found_by, edges=edges)
    if pred is None or _agrees(meas, pred):
        return meas
    # the outline measured strays from where the sphere must be (its edges followed an
    # occluder or clutter): once more around the predicted outline, else a bad row
    from cmmvision.calibration.detect import _candidate

    guided = _candidate(pred.outline_px, np.array([pred.radius_px] * 2), 0.0, 0.0, 0.0,
                        img.shape, 8.0)
    again = measure_image(img, camera, method, diameter_mm=dia, candidate=guided,
                          found_by=f"{found_by}, re-measured at the prediction", edges=edges)
    if _agrees(again, pred):
        return again
    worst = again if again.ok else meas
    u, v = pred.center_px
    where = ("" if worst.center is None else
             " at ({:.0f}, {:.0f})".format(*worst.center.center_px))
    return ImageMeasurement(
        worst.edges_px, None,
        f"the sphere's centre measured{where} is not where the CMM point puts it "
        f"(about ({u:.0f}, {v:.0f}), radius {pred.radius_px:.0f} px, from the other "
        "images' rough pose): occluded or confused by clutter?", found_by, worst.edge_model)


def _agrees(meas: ImageMeasurement, pred: Any) -> bool:
    """Whether a measured centre image lies where the rough pose puts the sphere.

    Within ``max(6 px, 0.08 r)``: the rough pose predicts to a few px (its own
    candidates' centres are coarse), an outline that followed an occluder's edge
    is off by a good part of the radius.
    """
    if meas.center is None:
        return True  # a failure speaks for itself
    tol = max(_CHECK_PX, _CHECK_FRACTION * pred.radius_px)
    # centre image against centre image (the rough pose's PnP is on the candidates'
    # outline centres moved to centre images, see locate._refine; an ellipse's centre
    # is no measure of an egg-shaped outline in a distorted corner)
    return bool(np.linalg.norm(meas.center.center_px - pred.center_px) <= tol)


#: :func:`_agrees`: tolerance of a measured centre image around the rough pose's prediction.
_CHECK_PX = 6.0
_CHECK_FRACTION = 0.08


def _pool_map(fn: Callable[[Any], Any], jobs: list[Any], processes: int,
              wrap: Callable[[Iterable[Any], int], Iterable[Any]]) -> list[Any]:
    if processes <= 1 or len(jobs) < 4:
        return list(wrap((fn(j) for j in jobs), len(jobs)))
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=processes) as pool:
        it: Iterator[Any] = pool.map(fn, jobs, chunksize=4)
        return list(wrap(it, len(jobs)))


def measure_session(session: Session, method: str = DEFAULT_METHOD, *, processes: int = 1,
                    progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
                    edges: str = "auto") -> list[ImageMeasurement]:
    """Measure every image of a session, in order (a pool of ``processes`` when > 1).

    First every image's candidate outlines (a seeded row: the outline at its
    seed), then the session's choice among them
    (:func:`~cmmvision.calibration.locate.choose`: the candidates that agree with
    a rough pose of the camera; a local search where the pose predicts a sphere
    no candidate matched), then the edges and centre of each image.
    ``progress`` wraps the second, longer pass; ``edges`` is the edge estimator
    (see :func:`measure_image`).
    """
    from cmmvision.calibration.locate import choose

    if method not in METHODS:
        raise InputError(f"unknown method {method!r}", where="--method",
                         expected=", ".join(METHODS))
    _one_camera(session)
    rows = session.rows
    if not rows:
        return []
    seeds = [getattr(r, "seed_px", None) for r in rows]
    found = _pool_map(_candidates_job,
                      [(str(r.image), s, r.problem) for r, s in zip(rows, seeds)],
                      processes, lambda it, n: it)
    cands = [f if isinstance(f, list) else [] for f in found]
    choice = choose(cands, session.cmm_mm, session.camera, session.diameter_mm)
    jobs = []
    for i, r in enumerate(rows):
        k, pred = choice.index[i], choice.predictions[i]
        cand = cands[i][k] if k is not None else None
        how = ("seed" if seeds[i] is not None else
               "detected" if choice.pose is not None else "detected, no rough pose")
        jobs.append((str(r.image), session.camera, method, session.diameter_mm, cand, pred,
                     how, edges, r.problem))
    return _pool_map(_measure_job, jobs, processes, progress or (lambda it, n: it))


def _one_camera(session: Session) -> None:
    if session.cameras:
        raise ValueError("a session of several cameras: measure and calibrate each of "
                         "session.split() (calibrate_cameras)")


def _warn_few(rows: int, what: str) -> str:
    return (f"{what}: only {rows} good rows carry the fit (at least {MIN_OBSERVATIONS} "
            "are needed for a trustworthy calibration)")


def calibrate_measurements(session: Session, measurements: list[ImageMeasurement],
                           method: str = DEFAULT_METHOD) -> Calibration | FailedCalibration:
    """Register the camera from measured centre images (no I/O).

    Parameters
    ----------
    session : Session
    measurements : list of ImageMeasurement
        One per session row, in order.
    method : str

    Returns
    -------
    Calibration or FailedCalibration
        A :class:`FailedCalibration` (falsy, every row with its error) when fewer
        than 6 observations are usable or no pose is found.  The warnings
        (:attr:`Calibration.warnings`) start with the session's own (a cut-off last
        line, duplicate rows), then outliers and rows too few to carry a fit.
    """
    _one_camera(session)
    rows = session.rows
    if len(measurements) != len(rows):
        raise ValueError(f"{len(measurements)} measurements for {len(rows)} rows")
    camera = session.camera
    warnings = [f"{session.points_path or 'spheres.csv'}: {w}" for w in session.warnings]
    usable = [i for i, m in enumerate(measurements) if m.ok]

    def failed(reason: str) -> FailedCalibration:
        obs = [ObservationResult(
            row.name, row.group, None if m.center is None else m.center.center_px,
            None if m.center is None else m.center.ellipse_px.to_json(), len(m.edges_px),
            None, m.error or (None if m.ok else "unusable"), row.cmm_mm, row.line,
            center_cam_mm=None if m.center is None else m.center.center_cam_mm,
            center_cov_px2=None if m.center is None else m.center.cov_px,
            found_by=m.found_by, edge_model=m.edge_model)
            for row, m in zip(rows, measurements)]
        return FailedCalibration(reason, camera, method, obs, session.camera_path.resolve(),
                                 session.root.resolve(), warnings, session.camera_name)

    if session.problem is not None:
        return failed(session.problem)
    if len(usable) < MIN_OBSERVATIONS:
        return failed(f"only {len(usable)} usable observation{'s' if len(usable) != 1 else ''}"
                      f" of {len(rows)}; a calibration needs at least {MIN_OBSERVATIONS}")
    cmm = np.array([rows[i].cmm_mm for i in usable])
    uv = np.array([measurements[i].center.center_px for i in usable])  # type: ignore[union-attr]
    cov = _center_covariances([measurements[i] for i in usable])
    try:
        reg = register(cmm, uv, camera, center_cov_px2=cov)
    except CalibrationError as exc:
        return failed(str(exc))
    outlier_rows = {usable[k] for k in reg.outliers}
    for k in reg.outliers:
        row = rows[usable[k]]
        r = reg.residuals_px[k]
        warnings.append(f"{session.points_path}: line {row.line}: {row.name}: outlier "
                        f"(residual {r[0]:+.3f}, {r[1]:+.3f} px, "
                        f"{reg.normalized_residuals[k]:.3g} sigma), left out of the fit")
    if reg.good_rows < MIN_OBSERVATIONS:
        warnings.append(_warn_few(reg.good_rows, "the calibration"))

    groups: list[GroupResult] = []
    poses: list[RigidTransform] = []
    for g in session.groups:
        sel = [k for k, i in enumerate(usable) if rows[i].group == g and i not in outlier_rows]
        if len(sel) < MIN_OBSERVATIONS:
            if len(session.groups) > 1:
                warnings.append(f"group {g}: {len(sel)} good rows, no group fit (at least "
                                f"{MIN_OBSERVATIONS} needed)")
            continue
        try:
            gr = register(cmm[sel], uv[sel], camera,
                          center_cov_px2=None if cov is None else cov[sel])
        except CalibrationError as exc:
            warnings.append(f"group {g}: no group fit: {exc}")
            continue
        if gr.outliers and len(session.groups) > 1:
            lines = ", ".join(str(rows[usable[sel[k]]].line) for k in gr.outliers)
            warnings.append(f"group {g}: line {lines} left out of the group fit as outlier")
        groups.append(GroupResult(g, gr.cmm2camera, gr.mean_um, gr.rms_px, gr.good_rows,
                                  gr.covariance))
        poses.append(gr.cmm2camera)
    stab = stab_paper = None
    if len(poses) >= 2:
        stab, stab_paper = stability(poses)

    obs: list[ObservationResult] = []
    pos = {i: k for k, i in enumerate(usable)}
    for i, (row, m) in enumerate(zip(rows, measurements)):
        if m.center is None:
            obs.append(ObservationResult(row.name, row.group, None, None, len(m.edges_px),
                                         None, m.error or "unusable", row.cmm_mm, row.line,
                                         found_by=m.found_by, edge_model=m.edge_model))
            continue
        c = m.center
        obs.append(ObservationResult(
            row.name, row.group, c.center_px, c.ellipse_px.to_json(), len(m.edges_px),
            reg.residuals_px[pos[i]], None, row.cmm_mm, row.line, i in outlier_rows,
            c.center_cam_mm, found_by=m.found_by, edge_model=m.edge_model,
            center_cov_px2=c.cov_px))
    registration = {
        "weighting": "centre covariance + extra_sigma_px" if reg.weighted
        else "uniform (the method gives no centre covariance)",
        "extra_sigma_px": reg.extra_sigma_px, "outlier_sigma": 5.0,
        "good_rows": reg.good_rows, "usable_rows": len(usable), "rows": len(rows)}
    return Calibration(
        cmm2camera=reg.cmm2camera, camera=camera, method=method,
        reprojection_mean_um=reg.mean_um, reprojection_rms_px=reg.rms_px, groups=groups,
        stability=stab, stability_paper=stab_paper, observations=obs,
        covariance=reg.covariance, camera_path=session.camera_path.resolve(),
        session=session.root.resolve(), registration=registration, warnings=warnings,
        camera_name=session.camera_name)


def _center_covariances(measurements: list[ImageMeasurement]) -> np.ndarray | None:
    """(N, 2, 2) centre covariances of the measurements (NaN where one has none), or None."""
    covs = [None if m.center is None else m.center.cov_px for m in measurements]
    if all(c is None for c in covs):
        return None
    return np.array([np.full((2, 2), np.nan) if c is None else np.asarray(c, dtype=float)
                     for c in covs])


def calibrate_session(session: Session, method: str = DEFAULT_METHOD, *, processes: int = 1,
                      progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
                      ) -> tuple[Calibration | FailedCalibration, list[ImageMeasurement]]:
    """Measure every image and register: the whole pipeline (see the module docstring)."""
    meas = measure_session(session, method, processes=processes, progress=progress)
    return calibrate_measurements(session, meas, method), meas


@dataclass(frozen=True)
class CameraCalibration:
    """One camera of a session of several: its sub-session, calibration and measurements."""

    name: str
    session: Session
    calibration: Calibration | FailedCalibration
    measurements: list[ImageMeasurement]


def calibrate_cameras(session: Session, method: str = DEFAULT_METHOD, *, processes: int = 1,
                      progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
                      ) -> list[CameraCalibration]:
    """Calibrate every camera of a session from the same sphere positions.

    Each camera of :meth:`~cmmvision.calibration.session.Session.split` is
    measured and registered on its own (as a one-camera session); a camera that
    cannot be calibrated gives a :class:`FailedCalibration` with every row, and
    the others are calibrated all the same.  A one-camera session gives one item
    (named ``""``).  Relative poses: :mod:`cmmvision.calibration.multicam`.
    """
    out = []
    for sub in session.split():
        cal, meas = calibrate_session(sub, method, processes=processes, progress=progress)
        out.append(CameraCalibration(sub.camera_name or "", sub, cal, meas))
    return out


# ------------------------------------------------------------------- rerun
def record_calibration(recorder: Any, session: Session,
                       calibration: Calibration | FailedCalibration,
                       measurements: list[ImageMeasurement], *,
                       jpeg_quality: int | None = 75) -> None:
    """Log a calibration to a :class:`~cmmvision.viz.rerun_log.Recorder`.

    Per image (timeline ``image``): the image, its edge points, fitted ellipse,
    ellipse centre and centre image, under ``calibration/image``; the 3D scene
    in CMM coordinates under ``world/``: sphere positions, the camera as a
    pinhole frustum at its calibrated pose (``world/camera``), and residual
    segments from each CMM point to the back-projected centre image ray; F_RT and
    the RMS as scalars (``metrics/calibration/...``).  Paths: :mod:`cmmvision.viz.paths`.
    A failed calibration (no pose) logs the images, their fits and the reason.
    """
    from cmmvision.viz import paths
    from cmmvision.viz.rerun_log import color, log_event

    cam = calibration.camera
    pts = np.array([r.cmm_mm for r in session.rows])
    labels = [r.name for r in session.rows]
    recorder.points3d(paths.SPHERES, pts, rgba=color("cmm_point"),
                      radii=0.5 * session.diameter_mm, labels=labels, static=True)
    if isinstance(calibration, FailedCalibration):
        log_event(recorder, f"calibration ({calibration.method}) failed: "
                            f"{calibration.reason}", level="ERROR")
    else:
        cal2 = calibration.cmm2camera.inverse()  # camera2cmm
        recorder.transform(paths.CAMERA, cal2.rotation, cal2.translation, static=True)
        recorder.pinhole(paths.CAMERA_IMAGE, cam.matrix, cam.width, cam.height,
                         image_plane_distance=50.0)
        segs = []
        for row, obs in zip(session.rows, calibration.observations):
            if obs.center_px is None:
                continue
            ray_cam = cam.rays(obs.center_px)[0]
            x_cam = calibration.cmm2camera.apply(row.cmm_mm)
            foot = ray_cam * float(ray_cam @ x_cam)  # closest point of the ray to the CMM point
            segs.append(np.array([row.cmm_mm, cal2.apply(foot)]))
        if segs:
            recorder.lines3d(paths.RESIDUALS, segs, rgba=color("residual"), static=True)
        if calibration.reprojection_mean_um is not None:
            recorder.scalar(paths.F_RT, float(calibration.reprojection_mean_um))
        recorder.scalar(paths.RMS, float(calibration.reprojection_rms_px))
        fr = calibration.reprojection_mean_um
        log_event(recorder, f"calibration ({calibration.method}): "
                            f"F_RT {'-' if fr is None else f'{fr:.4f}'} um, "
                            f"RMS {calibration.reprojection_rms_px:.4f} px")
    for k, (row, m, obs) in enumerate(zip(session.rows, measurements,
                                          calibration.observations)):
        recorder.set_time(paths.IMAGE, sequence=k)
        img = read_image(row.image)
        if not isinstance(img, str):
            recorder.image(paths.calibration_path(), img, jpeg_quality=jpeg_quality)
        if len(m.edges_px):
            recorder.points2d(paths.calibration_path("edges"), m.edges_px, rgba=color("edge"),
                              radii=0.5)
        if m.center is not None:
            e = m.center.ellipse_px
            curve = e.sample(180)
            recorder.lines2d(paths.calibration_path("ellipse"), [np.vstack([curve, curve[:1]])],
                             rgba=color("ellipse"))
            recorder.points2d(paths.calibration_path("ellipse_center"), e.center,
                              rgba=color("ellipse_center"), radii=2.0)
            recorder.points2d(paths.calibration_path("center"), m.center.center_px,
                              rgba=color("center"), radii=2.0)
            if obs.residual_px is not None:
                proj = m.center.center_px - obs.residual_px
                recorder.points2d(paths.calibration_path("projected_cmm"), proj,
                                  rgba=color("cmm_point"), radii=1.5)
        else:
            log_event(recorder, f"{row.name}: {m.error}", level="WARN")
