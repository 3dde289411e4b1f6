"""Registration of the camera to the CMM from CMM points and sphere-centre images.

The pose ``X_cam = R X_cmm + T`` (``cmm2camera``; ``R = Rz(gamma) Ry(beta)
Rx(alpha)``, the seed paper's equation 9) is found from the CMM points of the
sphere centre and the images of those centres:

1. a start from OpenCV's SQPnP (a globally optimal PnP solver) on the
   tightly undistorted centre images, in normalized coordinates;
2. weighted Levenberg-Marquardt on the reprojection error in captured pixels
   (``scipy.optimize.least_squares``, exact Jacobians from
   ``cv2.projectPoints``), over a rotation increment ``R = exp([w]x) R0``
   and ``T``.  Observation ``i`` has the residual covariance
   ``V_i = C_i + P_i + s^2 I``: ``C_i`` the covariance of its centre image from
   the centre fit (the ``cone`` method's; zero for methods without one),
   ``P_i = G_i Sigma_i G_i^T`` the uncertainty of its CMM point ``Sigma_i``
   (``point_cov_mm2``; zero when not given) propagated into the image through
   ``G_i = d(px)/d(X_cmm)`` at the current pose (errors in variables, the
   effective-variance form: a point far from the camera moves its image less,
   and an error along the viewing ray not at all), and ``s``
   (``extra_sigma_px``) an isotropic term for what neither models (edge-model
   errors, unmodelled point noise), estimated from the residuals so that their
   chi-square equals its degrees of freedom (``s = 0`` when ``C_i + P_i``
   already explain the scatter).  Each residual is whitened by
   ``V_i^(-1/2)``.  Without any ``C_i`` or ``P_i`` this is the plain
   unweighted fit, ``s`` its residual standard deviation;
3. an outlier test on normalized residuals, in two passes.  *Suspects*: the
   row most inconsistent with the others (for up to 12 rows every row is
   tried, beyond that the three largest standardized residuals) is left out
   and the pose refitted (with more than 12 rows, robustly: a Cauchy loss
   and ``s`` from the median of the rows' standardized residuals, so a second
   bad row cannot hide the first); its residual against that pose, normalized
   by its predicted covariance ``V_k + J_k Sigma J_k^T``, beyond ``outlier_sigma`` and
   ``min_outlier_px`` makes it a suspect, and the search repeats on the rest
   while at least ``min_inliers`` (5) rows and a majority remain.
   *Confirmation*: against the fit of the remaining rows and their own scale,
   a suspect stays an outlier only if its tail probability (F(2, 2n - 6) for
   an estimated scale, :func:`_tail`) is below that of ``outlier_sigma``
   sigma; otherwise it is re-admitted.  The median of a few rows is a noisy
   scale, the confirmation keeps it from flagging good rows in small sessions;
   a wild row (a CMM coordinate cut short) is found even among 6;
4. the covariance of the six parameters ``(alpha, beta, gamma, tx, ty, tz)``:
   ``(J^T V^-1 J)^-1`` at the final ``s``, propagated from the increment to the
   Euler angles by their (numerical) Jacobian.

:func:`kabsch` gives the 3D-3D least-squares pose (no scale) for methods that
yield 3D centres; :func:`stability` the paper's sigma_RT over group fits.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from scipy.optimize import brentq, least_squares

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
#: The outlier test never leaves fewer rows than this carrying the fit.
MIN_INLIERS = 5
_RAYLEIGH_MEDIAN2 = 2.0 * np.log(2.0)  # median of a chi-square with 2 degrees of freedom
_VAR_FLOOR_PX2 = 1e-12                 # keeps V_i invertible when s = 0 and C_i is tiny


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
        Residual standard deviation per coordinate (inliers, unweighted), px.
    pixel_size_mm : float or None
    outliers : tuple of int
        Indices of the rows the outlier test left out, in the order found.
    extra_sigma_px : float
        ``s`` of the module docstring: the isotropic error added to every
        centre covariance, px.
    normalized_residuals : ndarray, shape (N,)
        ``sqrt(r^T W r)`` with ``W`` the inverse of the residual's covariance
        (inliers: ``V - J Sigma J^T``; outliers: the prediction ``V + J Sigma J^T``);
        about 1.2 (the median of a Rayleigh variable) for good rows.
    weighted : bool
        Whether centre covariances (or point covariances) weighted the fit.
    """

    cmm2camera: RigidTransform
    covariance: np.ndarray
    residuals_px: np.ndarray
    inliers: np.ndarray
    sigma_px: float
    pixel_size_mm: float | None = None
    outliers: tuple[int, ...] = field(default=())
    extra_sigma_px: float = 0.0
    normalized_residuals: np.ndarray = field(default_factory=lambda: np.zeros(0))
    weighted: bool = False

    @property
    def distances_px(self) -> np.ndarray:
        """Per-observation reprojection distance, px, shape (N,)."""
        return np.hypot(self.residuals_px[:, 0], self.residuals_px[:, 1])

    @property
    def good_rows(self) -> int:
        """Rows carrying the fit (the inliers)."""
        return int(self.inliers.sum())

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


def _whitening(cov: np.ndarray, s2: float) -> np.ndarray:
    """``L_i^-1`` with ``L_i L_i^T = C_i + s2 I``, shape (N, 2, 2)."""
    v = cov + (max(s2, 0.0) + _VAR_FLOOR_PX2) * np.eye(2)
    return np.linalg.inv(np.linalg.cholesky(v))


def _lm(camera: Camera, cmm: np.ndarray, uv: np.ndarray, r0: np.ndarray, t0: np.ndarray,
        white: np.ndarray, robust: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Whitened LM on captured-pixel reprojection; R, T and the raw Jacobian (2N, 6).

    ``robust``: a Cauchy loss at one (whitened) sigma instead of least squares
    (trust-region reflective; for the outlier search, where another bad row must
    not drag the fit).
    """
    pts = cmm @ r0.T
    n = len(cmm)

    def fun(p: np.ndarray) -> np.ndarray:
        res = _project(camera, pts, p[:3], p[3:], jac=False)[0] - uv
        return np.einsum("nij,nj->ni", white, res).ravel()

    def jac(p: np.ndarray) -> np.ndarray:
        j = _project(camera, pts, p[:3], p[3:])[1]
        assert j is not None
        return np.einsum("nij,njk->nik", white, j.reshape(n, 2, 6)).reshape(2 * n, 6)

    if robust:
        res = least_squares(fun, np.concatenate([np.zeros(3), t0]), jac=jac, method="trf",
                            loss="cauchy", f_scale=1.0, xtol=1e-10, ftol=1e-10, gtol=1e-10,
                            max_nfev=100)
    else:
        res = least_squares(fun, np.concatenate([np.zeros(3), t0]), jac=jac, method="lm",
                            xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
    w, t = res.x[:3], res.x[3:]
    r = rotvec_to_matrix(w) @ r0
    # Jacobian about the optimum itself (increment 0 on the final rotation)
    j = _project(camera, cmm @ r.T, np.zeros(3), t)[1]
    assert j is not None
    return r, t, j


@dataclass(frozen=True)
class _Fit:
    r: np.ndarray
    t: np.ndarray
    jac: np.ndarray          # raw (2N, 6) over the rows fitted
    res: np.ndarray          # (N_all, 2): uv - project, every row
    s2: float
    sigma_cov: np.ndarray    # (6, 6) in the increment parameters
    cov: np.ndarray          # (N_all, 2, 2): C_i + P_i at this pose, every row


def _residuals(camera: Camera, cmm: np.ndarray, uv: np.ndarray, r: np.ndarray,
               t: np.ndarray) -> np.ndarray:
    return uv - _project(camera, cmm @ r.T, np.zeros(3), t, jac=False)[0]


def _chi2(res: np.ndarray, cov: np.ndarray, s2: float) -> np.ndarray:
    """Per row ``r^T (C + s2 I)^-1 r``."""
    v = cov + (max(s2, 0.0) + _VAR_FLOOR_PX2) * np.eye(2)
    return np.einsum("ni,nij,nj->n", res, np.linalg.inv(v), res)


def _solve_s2(res: np.ndarray, cov: np.ndarray, target: float, robust: bool) -> float:
    """The extra variance ``s^2`` that brings the (median or summed) chi-square to ``target``."""
    if not np.any(cov):  # no centre covariances: closed form
        r2 = np.sum(res * res, axis=1)
        return float(np.median(r2) if robust else np.sum(r2)) / target

    def stat(s2: float) -> float:
        c = _chi2(res, cov, s2)
        return float(np.median(c) if robust else np.sum(c)) - target

    if stat(0.0) <= 0.0:
        return 0.0
    hi = max(float(np.max(np.sum(res * res, axis=1))), 1e-12)
    while stat(hi) > 0.0:
        hi *= 4.0
    return float(brentq(stat, 0.0, hi, xtol=1e-18, rtol=1e-6))


def _point_term(camera: Camera, cmm: np.ndarray, r: np.ndarray, t: np.ndarray,
                pcov: np.ndarray | None) -> np.ndarray:
    """``P_i = G_i Sigma_i G_i^T``: the CMM points' covariance in the image, (N, 2, 2)."""
    if pcov is None:
        return np.zeros((len(cmm), 2, 2))
    j = _project(camera, cmm @ r.T, np.zeros(3), t)[1]
    assert j is not None
    # d(px)/d(X_cam) is the tvec block; X_cam = R X_cmm + T
    g = j[:, 3:6].reshape(-1, 2, 3) @ r
    return np.asarray(np.einsum("nij,njk,nlk->nil", g, pcov, g))


def _fit(camera: Camera, cmm: np.ndarray, uv: np.ndarray, cov: np.ndarray, sel: np.ndarray,
         *, robust: bool = False, start: tuple[np.ndarray, np.ndarray] | None = None,
         pcov: np.ndarray | None = None) -> _Fit:
    """Weighted fit over the rows ``sel``; ``s^2`` (and ``P_i``) re-estimated until settled."""
    c, u = cmm[sel], uv[sel]
    ps = None if pcov is None else pcov[sel]
    n = len(c)
    if start is None:
        xy = camera.undistort_points(u)
        if not np.all(np.isfinite(xy)):
            raise CalibrationError(
                "a centre image lies outside the distortion model's valid region")
        r, t = _pnp_start(c, xy)
    else:
        r, t = start
    cv = cov[sel] + _point_term(camera, c, r, t, ps)
    weighted = bool(np.any(cv))
    dof = max(2 * n - 6, 1)
    s2 = 0.0 if weighted else 1.0
    if robust:
        # start the scale from the least-squares fit's median residual
        r, t, j = _lm(camera, c, u, r, t, _whitening(cv, s2))
        s2 = _solve_s2(_residuals(camera, c, u, r, t) * np.sqrt(2 * n / dof), cv,
                       _RAYLEIGH_MEDIAN2, True)
    for _ in range(5 if robust else 12):
        r, t, j = _lm(camera, c, u, r, t, _whitening(cv, s2), robust)
        if ps is not None:
            cv = cov[sel] + _point_term(camera, c, r, t, ps)
        res = _residuals(camera, c, u, r, t)
        if robust:
            # median of the leverage-corrected chi-squares at the chi2(2) median
            new = _solve_s2(res * np.sqrt(2 * n / dof), cv, _RAYLEIGH_MEDIAN2, True)
        else:
            new = _solve_s2(res, cv, float(dof), False)
        done = abs(new - s2) <= (3e-2 if robust else 1e-3) * max(new, s2) + 1e-18 \
            or (not weighted and not robust)
        s2 = new
        if done:
            break
    white = _whitening(cv, s2)
    jw = np.einsum("nij,njk->nik", white, j.reshape(n, 2, 6)).reshape(2 * n, 6)
    try:
        sigma = np.linalg.inv(jw.T @ jw)
    except np.linalg.LinAlgError:
        raise CalibrationError("the observations do not determine the pose "
                               "(degenerate point layout)") from None
    return _Fit(r, t, j, _residuals(camera, cmm, uv, r, t), s2, sigma,
                cov + _point_term(camera, cmm, r, t, pcov))


def _normalized(fit: _Fit, sel: np.ndarray, camera: Camera, cmm: np.ndarray) -> np.ndarray:
    """``sqrt(r^T W r)`` per row: standardized (fitted rows) or predicted (the others)."""
    j_all = _project(camera, cmm @ fit.r.T, np.zeros(3), fit.t)[1]
    assert j_all is not None
    j3 = j_all.reshape(-1, 2, 6)
    lev = np.einsum("nik,kl,njl->nij", j3, fit.sigma_cov, j3)
    v = fit.cov + (fit.s2 + _VAR_FLOOR_PX2) * np.eye(2)
    v = np.where(sel[:, None, None], v - lev, v + lev)
    # a fitted row with leverage near 1 has no residual freedom; keep it finite
    w, q = np.linalg.eigh(v)
    w = np.maximum(w, 1e-6 * np.maximum(w.max(axis=1, keepdims=True), 1e-300))
    proj = np.einsum("nji,nj->ni", q, fit.res)
    return np.sqrt(np.sum(proj * proj / w, axis=1))


def register(cmm_mm: Any, center_px: Any, camera: Camera, *,
             center_cov_px2: Any = None, point_cov_mm2: Any = None,
             outlier_sigma: float = 5.0,
             min_outlier_px: float = 0.2, max_outliers: int | None = None,
             min_inliers: int = MIN_INLIERS) -> Registration:
    """Fit ``cmm2camera`` to CMM points and their centre images (see the module docstring).

    Parameters
    ----------
    cmm_mm : array_like, shape (N, 3), mm
        Sphere centres as the CMM measured them.
    center_px : array_like, shape (N, 2), px
        Images of the sphere centres in captured pixels.
    camera : Camera
    center_cov_px2 : array_like, shape (N, 2, 2), px^2, optional
        Covariance of each centre image (None, or a row of NaN: none known; such
        rows get the median covariance of the others).  Without any (and without
        ``point_cov_mm2``), the fit is unweighted.
    point_cov_mm2 : float, or array_like of shape (3, 3) or (N, 3, 3), mm^2, optional
        Covariance of the CMM points (a float: ``sigma^2 I`` with that variance),
        propagated into the image (``P_i`` of the module docstring).
    outlier_sigma : float
        Outlier threshold on the normalized residual (robust scale).
    min_outlier_px : float
        Never call a residual below this an outlier, px.
    max_outliers : int, optional
        At most this many outliers (default: as many as the test finds while at
        least ``min_inliers`` rows and a majority remain).
    min_inliers : int
        The outlier test never leaves fewer rows (at least 4).

    Returns
    -------
    Registration

    Raises
    ------
    CalibrationError
        With fewer than 6 observations, or when no pose is found.
    ValueError
        For arrays of the wrong shape or non-finite centre images.
    """
    cmm = as_points(cmm_mm, "cmm_mm")
    uv = np.asarray(center_px, dtype=np.float64)
    if uv.shape != (len(cmm), 2):
        raise ValueError(f"center_px must have shape ({len(cmm)}, 2), got {uv.shape}")
    if not np.all(np.isfinite(uv)):
        raise ValueError("center_px holds non-finite values")
    n = len(cmm)
    cov = _covariances(center_cov_px2, n)
    pcov = _point_covariances(point_cov_mm2, n)
    if n < MIN_OBSERVATIONS:
        raise CalibrationError(
            f"{n} usable observations; a registration needs at least {MIN_OBSERVATIONS}")
    min_inliers = max(int(min_inliers), 4)
    limit = n - max(min_inliers, n // 2 + 1)
    if max_outliers is not None:
        limit = min(limit, int(max_outliers))
    inl = np.ones(n, dtype=bool)
    fit = _fit(camera, cmm, uv, cov, inl, pcov=pcov)
    # 1. suspects: rows far beyond the others on a robust scale, by deletion
    suspects: list[int] = []
    while len(suspects) < limit:
        z = _normalized(fit, inl, camera, cmm)
        idx = np.flatnonzero(inl)
        if len(idx) > 12:
            # screening: nothing to search when even on a robust scale every
            # standardized residual is well inside the threshold
            rob = _solve_s2(fit.res[idx] * np.sqrt(2 * len(idx) / (2 * len(idx) - 6)),
                            fit.cov[idx], _RAYLEIGH_MEDIAN2, True)
            z_rob = _normalized(replace(fit, s2=max(rob, 0.0)), inl, camera, cmm)
            if float(np.max(z_rob[idx])) < 0.7 * outlier_sigma:
                break
        cands = idx if len(idx) <= 12 else idx[np.argsort(-z[idx])[:3]]
        best: tuple[float, int, _Fit] | None = None
        for k in cands:
            trial = inl.copy()
            trial[k] = False
            try:
                # (a robust fit needs rows to spare: with few, it fits a subset exactly)
                tf = _fit(camera, cmm, uv, cov, trial, robust=len(idx) > 12, pcov=pcov)
            except CalibrationError:
                continue
            zk = float(_normalized(tf, trial, camera, cmm)[k])
            if best is None or zk > best[0]:
                best = (zk, int(k), tf)
        if best is None:
            break
        zk, k, tf = best
        if not (zk > outlier_sigma and float(np.hypot(*tf.res[k])) > min_outlier_px):
            break
        inl[k] = False
        suspects.append(k)
        fit = _fit(camera, cmm, uv, cov, inl, start=(tf.r, tf.t), pcov=pcov)
    # 2. confirmation against the clean rows' own scale (small-sample exact tail):
    #    a suspect whose tail probability is not below that of outlier_sigma is re-admitted
    alpha = float(np.exp(-0.5 * outlier_sigma ** 2))
    while suspects:
        z = _normalized(fit, inl, camera, cmm)
        p = _tail(z, fit, int(inl.sum()), bool(np.any(fit.cov)))
        weak = [k for k in suspects if p[k] >= alpha
                or float(np.hypot(*fit.res[k])) <= min_outlier_px]
        if not weak:
            break
        k = max(weak, key=lambda i: p[i])
        suspects.remove(k)
        inl[k] = True
        fit = _fit(camera, cmm, uv, cov, inl, start=(fit.r, fit.t), pcov=pcov)
    outliers = sorted(suspects, key=lambda i: -float(np.hypot(*fit.res[i])))
    z = _normalized(fit, inl, camera, cmm)
    g = np.eye(6)
    g[:3, :3] = euler_jacobian(fit.r)
    e = fit.res[inl].ravel()
    sigma_px = float(np.sqrt(float(e @ e) / max(2 * int(inl.sum()) - 6, 1)))
    return Registration(RigidTransform(fit.r, fit.t), g @ fit.sigma_cov @ g.T, fit.res, inl,
                        sigma_px, camera.pixel_size_mm, tuple(outliers),
                        float(np.sqrt(fit.s2)), z, bool(np.any(fit.cov)))


def _tail(z: np.ndarray, fit: _Fit, n_fit: int, weighted: bool) -> np.ndarray:
    """Tail probability of each normalized residual as a deletion residual.

    With the scale estimated from the ``2 n - 6`` residual degrees of freedom
    (``s > 0``, or no centre covariances) ``z^2 / 2`` follows F(2, dof), whose
    tail is ``(1 + z^2 / dof)^(-dof / 2)``; with the centre covariances alone
    (``s = 0``) ``z^2`` is chi-square(2), tail ``exp(-z^2 / 2)``.  Both equal
    ``exp(-k^2 / 2)`` at ``z = k`` for many rows; for few, F's heavier tail asks
    more (6 rows: ``z`` about 45 for the 5-sigma level).
    """
    if weighted and fit.s2 == 0.0:
        return np.exp(-0.5 * z * z)
    dof = max(2 * n_fit - 6, 1)
    return np.power(1.0 + z * z / dof, -0.5 * dof)


def _covariances(value: Any, n: int) -> np.ndarray:
    """Centre covariances as (N, 2, 2); zeros without any, the median for missing rows."""
    if value is None:
        return np.zeros((n, 2, 2))
    cov = np.asarray(value, dtype=np.float64)
    if cov.shape != (n, 2, 2):
        raise ValueError(f"center_cov_px2 must have shape ({n}, 2, 2), got {cov.shape}")
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    ok = np.all(np.isfinite(cov), axis=(1, 2))
    ok[ok] &= np.all(np.linalg.eigvalsh(cov[ok]) >= 0.0, axis=1)
    if not ok.any():
        return np.zeros((n, 2, 2))
    if not ok.all():
        cov = cov.copy()
        cov[~ok] = np.median(cov[ok], axis=0)
    return cov


def _point_covariances(value: Any, n: int) -> np.ndarray | None:
    """CMM point covariances as (N, 3, 3), or None without any."""
    if value is None:
        return None
    v = np.asarray(value, dtype=np.float64)
    if v.ndim == 0:
        v = float(v) * np.eye(3)
    if v.shape == (3, 3):
        v = np.broadcast_to(v, (n, 3, 3))
    if v.shape != (n, 3, 3):
        raise ValueError(f"point_cov_mm2 must be a variance, a (3, 3) or an ({n}, 3, 3) "
                         f"covariance, got shape {v.shape}")
    v = 0.5 * (v + np.swapaxes(v, 1, 2))
    if not (np.all(np.isfinite(v)) and np.all(np.linalg.eigvalsh(v) >= 0.0)):
        raise ValueError("point_cov_mm2 must be finite and positive semi-definite")
    return np.array(v)


def euler_jacobian(r: np.ndarray) -> np.ndarray:
    """d(alpha, beta, gamma)/d(w) for ``R(w) = exp([w]x) R`` at w = 0, shape (3, 3)."""
    h = 1e-7
    g = np.empty((3, 3))
    for k in range(3):
        dw = np.zeros(3)
        dw[k] = h
        ep = matrix_to_euler_xyz(rotvec_to_matrix(dw) @ r)
        em = matrix_to_euler_xyz(rotvec_to_matrix(-dw) @ r)
        d = (ep - em + np.pi) % (2 * np.pi) - np.pi
        g[:, k] = d / (2 * h)
    return g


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
