"""One object pose from a marker seen by several cameras.

:func:`~cmmvision.tracking.markers.object_pose` fits an object's pose to the
pattern edges of its marker in one camera.  A single camera is weak along its
viewing ray (the marker's depth comes from its scale in the image); a second
camera that looks from another direction sees that depth as a sideways shift.
:func:`joint_object_pose` therefore fits one pose to the edge points of every
camera at once: the same Gauss-Newton over the same residuals (each edge point's
image distance to its projected pattern line, ``markers._image_lines``), summed
over the cameras, each camera's residuals in its own pixels (its normalized
distances times its focal length), so a camera with a longer lens or a nearer
view weighs more.  The start is the single-camera fit of the camera with the
most edge points; an object that rests on the table keeps its 3-DOF solve
(x, y, yaw), now from every camera.

The covariance is ``sigma^2 (sum_c J_c^T W_c J_c)^-1`` with one edge-noise sigma
estimated from all the cameras' weighted residuals (the cameras' edge noise is
the same sensor noise through the same measurement).  Like the one-camera
covariance it describes the image noise only, not the calibrations' errors.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cmmvision.camera import Camera
from cmmvision.frames import RigidTransform
from cmmvision.tracking.markers import (
    _ALL_COLUMNS,
    _TABLE_COLUMNS,
    MarkerDetection,
    MarkerSpec,
    PoseEstimate,
    _image_lines,
    _observations,
    _pose_step,
    _scatter,
    object_pose,
)


@dataclass(frozen=True)
class MarkerView:
    """One camera's refined detection of a marker.

    Parameters
    ----------
    detection : MarkerDetection
        Refined by :func:`~cmmvision.tracking.markers.refine_many` (with ``edges``),
        or only its corners.
    camera : Camera
    cmm2camera : RigidTransform
        That camera's calibration, ``X_cam = R @ X_cmm + T``.
    """

    detection: MarkerDetection
    camera: Camera
    cmm2camera: RigidTransform


def joint_object_pose(
    views: Sequence[MarkerView],
    spec: MarkerSpec,
    nominal_object2cmm: RigidTransform,
    *,
    start: PoseEstimate | None = None,
    iterations: int = 10,
    outlier_sigma: float = 4.0,
) -> PoseEstimate:
    """The object's pose in CMM coordinates from its marker in every camera that sees it.

    Parameters
    ----------
    views : sequence of MarkerView
        At least one; with one view the result is that camera's
        :func:`~cmmvision.tracking.markers.object_pose`.
    spec : MarkerSpec
        The marker (``rests_on_table`` restricts the fit to x, y and yaw).
    nominal_object2cmm : RigidTransform
        The scene file's pose (z, roll and pitch of a table-resting object).
    start : PoseEstimate, optional
        A single-camera estimate to start from (default: the fit in the view with
        the most edge points).
    iterations : int
        Gauss-Newton iterations per round.
    outlier_sigma : float
        Edge points further than this many sigmas (and 0.3 px) are dropped after the
        first round.

    Returns
    -------
    PoseEstimate
        ``rms_px`` and ``sigma_px`` over all cameras' points; ``points`` their total.

    Raises
    ------
    ValueError
        No views.
    """
    if not views:
        raise ValueError("joint_object_pose needs at least one view")
    order = sorted(range(len(views)), key=lambda k: -_n_points(views[k].detection))
    if start is None:
        best = views[order[0]]
        start = object_pose(best.detection, spec, best.camera, best.cmm2camera,
                            nominal_object2cmm, iterations=iterations,
                            outlier_sigma=outlier_sigma)
    if len(views) == 1:
        return start
    cols = _TABLE_COLUMNS if spec.rests_on_table else _ALL_COLUMNS
    rot = start.object2cmm.rotation.copy()
    pos = start.object2cmm.translation.copy()
    data = []
    for v in views:
        obs = _observations(v.detection, spec, v.camera)
        m_pts = np.column_stack([obs.points, np.ones(len(obs.points))])
        data.append((v, obs, m_pts, np.ones(len(obs.points), dtype=bool)))
    refined = all(v.detection.edges is not None for v in views)
    sigma = float("nan")
    for round_ in range(2):
        moments = [_scatter(obs, obs.weight * keep) for _, obs, _, keep in data]
        for _ in range(iterations):
            grad = np.zeros(len(cols))
            info = np.zeros((len(cols), len(cols)))
            for (v, obs, _, _), mom in zip(data, moments, strict=True):
                f2 = v.camera.focal_px ** 2
                n, dn = _image_lines(obs, rot, pos, v.cmm2camera)
                dn = dn[:, cols]
                dn_s = dn @ mom
                grad += f2 * np.tensordot(dn_s, n, axes=([0, 2], [0, 1]))
                info += f2 * np.tensordot(dn_s, dn, axes=([0, 2], [0, 2]))
            rot, pos, converged = _pose_step(rot, pos, info, grad, cols)
            if converged:
                break
        residuals = []
        for v, obs, m_pts, _ in data:
            n, _ = _image_lines(obs, rot, pos, v.cmm2camera)
            residuals.append(v.camera.focal_px * np.sum(n[obs.line] * m_pts, axis=1))
        kept = sum(int(keep.sum()) for _, _, _, keep in data)
        ss = sum(float(np.sum(obs.weight * keep * r**2))
                 for (_, obs, _, keep), r in zip(data, residuals, strict=True))
        sigma = float(np.sqrt(ss / max(kept - len(cols), 1)))
        if round_ == 1 or not refined:
            break
        any_bad = False
        for (_, obs, _, keep), r in zip(data, residuals, strict=True):
            bad = keep & (np.abs(r) * np.sqrt(obs.weight) > max(outlier_sigma * sigma, 0.3))
            if bad.any():
                keep &= ~bad
                any_bad = True
        if not any_bad:
            break
    info = np.zeros((len(cols), len(cols)))
    for v, obs, _, keep in data:
        _, dn = _image_lines(obs, rot, pos, v.cmm2camera)
        dn = dn[:, cols]
        info += v.camera.focal_px ** 2 * np.tensordot(
            dn @ _scatter(obs, obs.weight * keep), dn, axes=([0, 2], [0, 2]))
    cov = np.zeros((6, 6))
    cov[np.ix_(cols, cols)] = sigma**2 * np.linalg.pinv(info)
    all_res = np.concatenate([r[keep] for (_, _, _, keep), r in zip(data, residuals, strict=True)])
    rms = float(np.sqrt(np.mean(all_res**2))) if len(all_res) else float("nan")
    return PoseEstimate(RigidTransform(rot, pos), rms, len(cols), cov, sigma, len(all_res))


def _n_points(detection: MarkerDetection) -> int:
    return 4 if detection.edges is None else len(detection.edges.normalized)
