"""Registration of the camera to the CMM from CMM points and sphere-centre images.

The pose ``X_cam = R X_cmm + T`` (``cmm2camera``; ``R = Rz(gamma) Ry(beta)
Rx(alpha)``, the seed paper's equation 9) is found from the CMM points of the
sphere centre and the images of those centres:

1. a start from OpenCV's SQPnP (a globally optimal PnP solver) on the
   tightly undistorted centre images, in normalized coordinates;
2. Levenberg-Marquardt on the reprojection error in captured pixels
   (``scipy.optimize.least_squares``, exact Jacobians from
   ``cv2.projectPoints``), over a rotation increment ``R = exp([w]x) R0``
   and ``T``;
3. robustness to bad observations by leave-one-out: the observation with
   the largest residual is left out, the pose refitted, and the left-out
   point is an outlier when its residual against that pose exceeds
   ``outlier_sigma`` robust standard deviations (from the median residual of
   the others) and ``min_outlier_px``; repeated for up to ``max_outliers``;
4. the covariance of the six parameters ``(alpha, beta, gamma, tx, ty, tz)``
   from the Jacobian: ``sigma^2 (J^T J)^-1`` with ``sigma^2`` the residual
   variance (``2N - 6`` degrees of freedom), propagated from the increment
   to the Euler angles by their (numerical) Jacobian.

:func:`kabsch` gives the 3D-3D least-squares pose (no scale) for methods that
yield 3D centres; :func:`stability` the paper's sigma_RT over group fits.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares

from cmmvision.camera import Camera
from cmmvision.exceptions import CalibrationError
from cmmvision.frames import (
    RigidTransform,
    as_points,
    matrix_to_euler_xyz,
    relative_angle,
    rotvec_to_matrix,
)

MIN_OBSERVATIONS = 6


@dataclass(frozen=True)
class Registration:
    """A fitted ``cmm2camera`` pose and how well it explains the observations.

    Parameters
    ----------
    cmm2camera : RigidTransform
    covariance : ndarray, shape (6, 6)
        Of ``(alpha, beta, gamma, tx, ty, tz)``, rad and mm.
    residuals_px : ndarray, shape (N, 2), px
        ``center_px - project(cmm2camera(X))`` for every observation given
        (outliers included, against the final pose).
    inliers : ndarray of bool, shape (N,)
    sigma_px : float
        Residual standard deviation per coordinate (inliers), px.
    """

    cmm2camera: RigidTransform
    covariance: np.ndarray
    residuals_px: np.ndarray
    inliers: np.ndarray
    sigma_px: float
    pixel_size_mm: float | None = None
    outliers: tuple[int, ...] = field(default=())

    @property
    def distances_px(self) -> np.ndarray:
        """Per-observation reprojection distance, px, shape (N,)."""
        return np.hypot(self.residuals_px[:, 0], self.residuals_px[:, 1])

    @property
    def rms_px(self) -> float:
        """RMS reprojection distance over the inliers, px."""
        d = self.distances_px[self.inliers]
        return float(np.sqrt(np.mean(d * d)))

    @property
    def mean_um(self) -> float | None:
        """The paper's F_RT: mean reprojection distance on the sensor over the inliers, um."""
        if self.pixel_size_mm is None:
            return None
        return float(np.mean(self.distances_px[self.inliers]) * self.pixel_size_mm * 1e3)

    @property
    def std_params(self) -> np.ndarray:
        """Standard deviations of ``(alpha, beta, gamma, tx, ty, tz)``, rad and mm."""
        return np.sqrt(np.diag(self.covariance))


def _project(camera: Camera, pts_r0: np.ndarray, w: np.ndarray, t: np.ndarray,
             jac: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    out, j = cv2.projectPoints(pts_r0, w.reshape(3, 1), t.reshape(3, 1), camera.matrix,
                               camera.distortion)
    return out.reshape(-1, 2), (j[:, :6] if jac else None)


def _pnp_start(cmm: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ok, rvec, tvec = cv2.solvePnP(cmm.reshape(-1, 1, 3), xy.reshape(-1, 1, 2), np.eye(3), None,
                                  flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        raise CalibrationError("PnP found no pose for the observations")
    return rotvec_to_matrix(rvec.reshape(3)), tvec.reshape(3)


def _lm(camera: Camera, cmm: np.ndarray, uv: np.ndarray, r0: np.ndarray,
        t0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LM on captured-pixel reprojection; returns R, T and the Jacobian (2N, 6) at the optimum."""
    pts = cmm @ r0.T

    def fun(p: np.ndarray) -> np.ndarray:
        return (_project(camera, pts, p[:3], p[3:], jac=False)[0] - uv).ravel()

    def jac(p: np.ndarray) -> np.ndarray:
        j = _project(camera, pts, p[:3], p[3:])[1]
        assert j is not None
        return j

    res = least_squares(fun, np.concatenate([np.zeros(3), t0]), jac=jac, method="lm",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
    w, t = res.x[:3], res.x[3:]
    r = rotvec_to_matrix(w) @ r0
    # Jacobian about the optimum itself (increment 0 on the final rotation)
    j = _project(camera, cmm @ r.T, np.zeros(3), t)[1]
    assert j is not None
    return r, t, j


def _fit(camera: Camera, cmm: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                   np.ndarray]:
    xy = camera.undistort_points(uv)
    if not np.all(np.isfinite(xy)):
        raise CalibrationError("a centre image lies outside the distortion model's valid region")
    r0, t0 = _pnp_start(cmm, xy)
    return _lm(camera, cmm, uv, r0, t0)


def _euler_jacobian(r: np.ndarray) -> np.ndarray:
    """d(alpha, beta, gamma)/d(w) for ``R(w) = exp([w]x) R`` at w = 0, shape (3, 3)."""
    e0 = matrix_to_euler_xyz(r)
    h = 1e-7
    g = np.empty((3, 3))
    for k in range(3):
        dw = np.zeros(3)
        dw[k] = h
        ep = matrix_to_euler_xyz(rotvec_to_matrix(dw) @ r)
        em = matrix_to_euler_xyz(rotvec_to_matrix(-dw) @ r)
        d = (ep - em + np.pi) % (2 * np.pi) - np.pi
        g[:, k] = d / (2 * h)
    del e0
    return g


def register(cmm_mm: Any, center_px: Any, camera: Camera, *, outlier_sigma: float = 5.0,
             min_outlier_px: float = 0.2, max_outliers: int | None = None) -> Registration:
    """Fit ``cmm2camera`` to CMM points and their centre images.

    Parameters
    ----------
    cmm_mm : array_like, shape (N, 3), mm
        Sphere centres as the CMM measured them.
    center_px : array_like, shape (N, 2), px
        Images of the sphere centres in captured pixels.
    camera : Camera
    outlier_sigma : float
        Outlier threshold in robust standard deviations of the 2D residual.
    min_outlier_px : float
        Never call a residual below this an outlier, px.
    max_outliers : int, optional
        At most this many outliers (default ``max(1, N // 10)``, keeping >= 6 inliers).

    Returns
    -------
    Registration

    Raises
    ------
    CalibrationError
        With fewer than 6 observations, or when no pose is found.
    """
    cmm = as_points(cmm_mm, "cmm_mm")
    uv = np.asarray(center_px, dtype=np.float64)
    if uv.shape != (len(cmm), 2):
        raise ValueError(f"center_px must have shape ({len(cmm)}, 2), got {uv.shape}")
    if not np.all(np.isfinite(uv)):
        raise ValueError("center_px holds non-finite values")
    n = len(cmm)
    if n < MIN_OBSERVATIONS:
        raise CalibrationError(
            f"{n} usable observations; a registration needs at least {MIN_OBSERVATIONS}")
    if max_outliers is None:
        max_outliers = max(1, n // 10)
    max_outliers = min(max_outliers, n - MIN_OBSERVATIONS)
    inl = np.ones(n, dtype=bool)
    r, t, _ = _fit(camera, cmm, uv)
    outliers: list[int] = []
    while len(outliers) < max_outliers:
        res = _project(camera, cmm @ r.T, np.zeros(3), t, jac=False)[0] - uv
        d = np.hypot(res[:, 0], res[:, 1])
        d[~inl] = -1.0
        k = int(np.argmax(d))
        trial = inl.copy()
        trial[k] = False
        r2, t2, _ = _fit(camera, cmm[trial], uv[trial])
        res2 = _project(camera, cmm @ r2.T, np.zeros(3), t2, jac=False)[0] - uv
        d2 = np.hypot(res2[:, 0], res2[:, 1])
        sigma = float(np.median(d2[trial])) / np.sqrt(2 * np.log(2))  # Rayleigh median
        if d2[k] > max(outlier_sigma * sigma, min_outlier_px):
            inl = trial
            outliers.append(k)
            r, t = r2, t2
        else:
            break
    r, t, j = _lm(camera, cmm[inl], uv[inl], r, t)
    res_all = uv - _project(camera, cmm @ r.T, np.zeros(3), t, jac=False)[0]
    e = res_all[inl].ravel()
    dof = max(2 * int(inl.sum()) - 6, 1)
    sigma2 = float(e @ e) / dof
    try:
        cov_wt = sigma2 * np.linalg.inv(j.T @ j)
    except np.linalg.LinAlgError:
        raise CalibrationError("the observations do not determine the pose "
                               "(degenerate point layout)") from None
    g = np.eye(6)
    g[:3, :3] = _euler_jacobian(r)
    cov = g @ cov_wt @ g.T
    return Registration(RigidTransform(r, t), cov, res_all, inl, float(np.sqrt(sigma2)),
                        camera.pixel_size_mm, tuple(outliers))


def kabsch(cmm_mm: Any, cam_mm: Any, weights: Any = None) -> RigidTransform:
    """Least-squares rigid transform (no scale) with ``cam ~ R cmm + T`` (Kabsch/Umeyama).

    Parameters
    ----------
    cmm_mm, cam_mm : array_like, shape (N, 3), mm
    weights : array_like, shape (N,), optional
    """
    a = as_points(cmm_mm, "cmm_mm")
    b = as_points(cam_mm, "cam_mm")
    if a.shape != b.shape or len(a) < 3:
        raise ValueError(f"need two (N, 3) arrays with N >= 3, got {a.shape} and {b.shape}")
    w = np.ones(len(a)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    ma, mb = w @ a, w @ b
    h = (a - ma).T @ ((b - mb) * w[:, None])
    u, _, vt = np.linalg.svd(h)
    s = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    r = vt.T @ s @ u.T
    return RigidTransform(r, mb - r @ ma)


def _unwrap(angles: np.ndarray) -> np.ndarray:
    ref = angles[0]
    return ref + (angles - ref + np.pi) % (2 * np.pi) - np.pi


def stability(poses: Sequence[RigidTransform]) -> tuple[dict[str, float], dict[str, float]]:
    """The paper's sigma_RT over per-group poses, both ways docs/formats/calibration.md defines it.

    Returns
    -------
    stability : dict
        ``{'rotation_rad': sqrt(sum s_e^2), 'translation_mm': sqrt(sum s_t^2)}``,
        ``s`` the sample standard deviation (ddof 1) of each Euler angle and
        translation component over the groups.
    stability_paper : dict
        ``{'rotation': sqrt(sum v_e^2), 'translation': sqrt(sum v_t^2)}`` with ``v``
        the sample variance (ddof 1), as the paper's tables compute it.

    Raises
    ------
    ValueError
        With fewer than 2 poses.
    """
    if len(poses) < 2:
        raise ValueError(f"stability needs at least 2 group poses, got {len(poses)}")
    eul = _unwrap(np.array([p.euler_xyz_rad for p in poses]))
    tr = np.array([p.translation for p in poses])
    s_e, s_t = eul.std(axis=0, ddof=1), tr.std(axis=0, ddof=1)
    v_e, v_t = eul.var(axis=0, ddof=1), tr.var(axis=0, ddof=1)
    return ({"rotation_rad": float(np.sqrt(np.sum(s_e**2))),
             "translation_mm": float(np.sqrt(np.sum(s_t**2)))},
            {"rotation": float(np.sqrt(np.sum(v_e**2))),
             "translation": float(np.sqrt(np.sum(v_t**2)))})


def pose_error(estimate: RigidTransform, truth: RigidTransform) -> tuple[float, float]:
    """Rotation error (rad, angle of ``R_est R_true^T``) and translation error (mm).

    The translation error is ``|T_est - T_true|``, of the ``translation_mm``
    parameter as calibration.json reports it.
    """
    ang = relative_angle(estimate.rotation, truth.rotation)
    return ang, float(np.linalg.norm(estimate.translation - truth.translation))
