"""Pose uncertainty -> safety margin: how far an object may really be from where we think.

A camera places objects in CMM coordinates through its calibration
(``cmm2camera``, with the 6 x 6 covariance of ``(alpha, beta, gamma, tx, ty,
tz)`` in ``calibration.json``), and a tracked marker adds the noise of its own
fit (:class:`cmmvision.tracking.markers.PoseEstimate` ``covariance``).  Both are
propagated here to one number per object: the largest one-sigma displacement of
any point of the object (:func:`pose_sigma_mm`; the rotation's share is the
rotation times the lever arm from the object's origin), which ``k`` times
(``[safety] uncertainty_k``) is the object's margin (:func:`margin_mm`).

Pose perturbations are ``q = (dx, dy, dz, wx, wy, wz)`` in the CMM frame about
the object's origin, mm and rad (``R <- exp([w]x) R``, ``t <- t + d``), the
parametrisation of the marker fit.  A point ``p`` of the object then moves by
``dX = d + w x (R p) = G q`` with ``G = [I, -[R p]x]``, and its covariance is
``G S G^T``; its largest one-sigma displacement is the square root of the
largest eigenvalue.  The displacement is linear in ``p``, so its worst case
over a convex solid is at a vertex of its hull (the callers pass hull
vertices; over any point set the maximum is taken over the points given).

Camera pose error (:func:`camera_pose_jacobian`): what the camera measured
is fixed in the camera frame; a calibration off by ``delta`` moves it in CMM
coordinates by ``K delta``.  A free (6-DOF) object moves with the camera
frame.  An object that rests on the table is fitted over ``(x, y, yaw)`` only
(its z, roll and pitch are the scene's), so it slides: each marker corner
moves along its viewing ray back to its own height, and the table pose that
best fits those corner moves (least squares) is the object's error.  An
unknown obstacle's points were found in the camera frame and move with it
(:func:`camera_points_sigma_mm`).

Nothing here opens a file or imports fcl.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cmmvision.frames import RigidTransform, as_points

__all__ = ["camera_pose_jacobian", "camera_points_sigma_mm", "margin_mm", "pose_sigma_mm",
           "tracked_covariance", "check_covariance"]

#: Finite-difference steps of the calibration's Euler angles (rad) and translation (mm).
_H_RAD = 1e-6
_H_MM = 1e-3
#: A viewing ray flatter than this (|z| of its unit direction) is taken at this slope
#: when a table-resting object slides along it (a grazing view is weak: a large margin).
_MIN_RAY_Z = 1e-3


def check_covariance(cov: Any, n: int = 6, name: str = "covariance") -> np.ndarray:
    """A finite, symmetric n x n covariance as float64 (negative eigenvalues clipped to 0).

    Raises
    ------
    ValueError
        Wrong shape, NaN / infinite entries or not symmetric.
    """
    c = np.asarray(cov, dtype=np.float64)
    if c.shape != (n, n):
        raise ValueError(f"{name} must be {n}x{n}, got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError(f"{name} has NaN or infinite entries")
    scale = float(np.max(np.abs(c))) if c.size else 0.0
    if not np.allclose(c, c.T, rtol=1e-6, atol=1e-12 * max(scale, 1e-300)):
        raise ValueError(f"{name} is not symmetric")
    return 0.5 * (c + c.T)


def _lambda_max(cov3: np.ndarray) -> np.ndarray:
    """Largest eigenvalue of each (N, 3, 3) symmetric matrix (>= 0)."""
    return np.maximum(np.linalg.eigvalsh(cov3)[..., -1], 0.0)


def pose_sigma_mm(object2cmm: RigidTransform, covariance: Any, points_mm: Any) -> float:
    """The largest one-sigma displacement of any of the object's points, mm.

    Parameters
    ----------
    object2cmm : RigidTransform
        The object's pose (only its rotation matters: the lever arms are ``R p``).
    covariance : array_like, shape (6, 6)
        Of ``(dx, dy, dz, wx, wy, wz)`` (see the module docstring), mm^2 / rad^2.
    points_mm : array_like, shape (N, 3)
        Points of the object in its own frame (its hull's vertices).

    Returns
    -------
    float
        ``max_p sqrt(lambda_max(G(p) S G(p)^T))``, mm.
    """
    s = check_covariance(covariance)
    pts = as_points(points_mm, "points_mm")
    if not len(pts):
        pts = np.zeros((1, 3))
    lever = pts @ object2cmm.rotation.T
    return _max_sigma(lever, s)


def _max_sigma(lever: np.ndarray, s: np.ndarray) -> float:
    n = len(lever)
    g = np.zeros((n, 3, 6))
    g[:, :, :3] = np.eye(3)
    # w x l = -[l]x w
    lx, ly, lz = lever[:, 0], lever[:, 1], lever[:, 2]
    g[:, 0, 4], g[:, 0, 5] = lz, -ly
    g[:, 1, 3], g[:, 1, 5] = -lz, lx
    g[:, 2, 3], g[:, 2, 4] = ly, -lx
    cov3 = g @ s @ g.transpose(0, 2, 1)
    return float(math.sqrt(float(np.max(_lambda_max(cov3)))))


def _perturbed(cmm2camera: RigidTransform, j: int, h: float) -> RigidTransform:
    e = cmm2camera.euler_xyz_rad.copy()
    t = cmm2camera.translation.copy()
    if j < 3:
        e[j] += h
    else:
        t[j - 3] += h
    return RigidTransform.from_euler_xyz(e, t)


def _camera_moves(cmm2camera: RigidTransform, points_cmm: np.ndarray) -> np.ndarray:
    """d X_cmm / d (alpha, beta, gamma, tx, ty, tz) of points fixed in the camera frame,
    shape (N, 3, 6) (central differences)."""
    cam = cmm2camera.apply(points_cmm)
    out = np.empty((len(points_cmm), 3, 6))
    for j in range(6):
        h = _H_RAD if j < 3 else _H_MM
        plus = _perturbed(cmm2camera, j, h).inverse().apply(cam)
        minus = _perturbed(cmm2camera, j, -h).inverse().apply(cam)
        out[:, :, j] = (plus - minus) / (2.0 * h)
    return out


def camera_pose_jacobian(cmm2camera: RigidTransform, object2cmm: RigidTransform, *,
                         rests_on_table: bool = False,
                         marker_points_mm: Any = None) -> np.ndarray:
    """How a calibration error moves an object the camera placed, shape (6, 6).

    ``q = K delta``: ``delta`` the error of the calibration's ``(alpha, beta, gamma,
    tx, ty, tz)`` (rad, mm), ``q`` the object's pose error (module docstring).

    Parameters
    ----------
    cmm2camera : RigidTransform
        The calibration.
    object2cmm : RigidTransform
        The object's measured pose.
    rests_on_table : bool
        The object's pose was fitted over (x, y, yaw) only: it slides along the
        viewing rays of ``marker_points_mm`` (see the module docstring).
    marker_points_mm : array_like, shape (M, 3), optional
        The marker's corners in CMM coordinates (needed with ``rests_on_table``;
        M >= 2).
    """
    if not rests_on_table:
        # the moves of the origin and of unit offsets from it: d = dX(t), w x e_i =
        # dX(t + e_i) - dX(t)
        t = object2cmm.translation
        mv = _camera_moves(cmm2camera, np.vstack([t, t + np.eye(3)]))  # (4, 3, 6)
        rel = mv[1:] - mv[0]  # rel[i] = w x e_i = [w]x[:, i]
        k = np.zeros((6, 6))
        k[:3] = mv[0]
        k[3] = 0.5 * (rel[1, 2] - rel[2, 1])  # w_x = (W[2,1] - W[1,2]) / 2
        k[4] = 0.5 * (rel[2, 0] - rel[0, 2])
        k[5] = 0.5 * (rel[0, 1] - rel[1, 0])
        return k
    if marker_points_mm is None:
        raise ValueError("a table-resting object needs marker_points_mm")
    pts = as_points(marker_points_mm, "marker_points_mm")
    if len(pts) < 2:
        raise ValueError(f"need at least 2 marker points, got {len(pts)}")
    centre = cmm2camera.inverse().translation
    ray = pts - centre
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    rz = np.where(np.abs(ray[:, 2]) < _MIN_RAY_Z, np.copysign(_MIN_RAY_Z, ray[:, 2] + 0.0),
                  ray[:, 2])
    moves = _camera_moves(cmm2camera, pts)  # (M, 3, 6)
    # slide each corner along its ray back to its own height: dX - (dX_z / r_z) r
    slid = moves - (moves[:, 2:3, :] / rz[:, None, None]) * ray[:, :, None]
    rel = pts - object2cmm.translation
    # (dx, dy, wz) -> corner xy moves: [1, 0, -y], [0, 1, x]
    a = np.zeros((2 * len(pts), 3))
    a[0::2, 0] = 1.0
    a[1::2, 1] = 1.0
    a[0::2, 2] = -rel[:, 1]
    a[1::2, 2] = rel[:, 0]
    b = slid[:, :2, :].reshape(2 * len(pts), 6)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)  # (3, 6)
    k = np.zeros((6, 6))
    k[0], k[1], k[5] = sol[0], sol[1], sol[2]
    return k


def tracked_covariance(object2cmm: RigidTransform, marker_covariance: Any,
                       cmm2camera: RigidTransform, calibration_covariance: Any = None, *,
                       rests_on_table: bool = False, marker_points_mm: Any = None
                       ) -> np.ndarray:
    """The pose covariance of a marker-tracked object: its fit's plus the calibration's.

    ``S = S_marker + K S_cal K^T`` (:func:`camera_pose_jacobian`), shape (6, 6).
    Without a calibration covariance only the fit's counts.
    """
    s = check_covariance(marker_covariance, name="marker covariance")
    if calibration_covariance is None:
        return s
    c = check_covariance(calibration_covariance, name="calibration covariance")
    k = camera_pose_jacobian(cmm2camera, object2cmm, rests_on_table=rests_on_table,
                             marker_points_mm=marker_points_mm)
    return s + k @ c @ k.T


def camera_points_sigma_mm(cmm2camera: RigidTransform, calibration_covariance: Any,
                           points_mm: Any) -> float:
    """The largest one-sigma displacement of points a camera found (fixed in its frame), mm.

    Parameters
    ----------
    cmm2camera : RigidTransform
    calibration_covariance : array_like, shape (6, 6)
    points_mm : array_like, shape (N, 3)
        In CMM coordinates (an unknown obstacle's hull vertices).
    """
    c = check_covariance(calibration_covariance, name="calibration covariance")
    pts = as_points(points_mm, "points_mm")
    if not len(pts):
        return 0.0
    j = _camera_moves(cmm2camera, pts)
    cov3 = j @ c @ j.transpose(0, 2, 1)
    return float(math.sqrt(float(np.max(_lambda_max(cov3)))))


def margin_mm(k_sigma: float, sigma_mm: float) -> float:
    """``k * sigma``, mm; 0 for ``k = 0``.

    Raises
    ------
    ValueError
        If ``k_sigma`` or ``sigma_mm`` is negative or not finite.
    """
    k, s = float(k_sigma), float(sigma_mm)
    if not (k >= 0 and math.isfinite(k)) or not (s >= 0 and math.isfinite(s)):
        raise ValueError(f"need finite k_sigma >= 0 and sigma_mm >= 0, got {k_sigma}, "
                         f"{sigma_mm}")
    return k * s
