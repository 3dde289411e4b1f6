"""The image of the sphere centre from its edge points: four methods.

Every method takes the sub-pixel edge points of one sphere in captured
(distorted) pixels and returns the image of the sphere centre in the same
captured pixels (docs/formats/calibration.md), as a :class:`CenterEstimate`, or a
falsy :class:`~cmmvision.calibration.conics.FailedFit` with the reason.

``conventional``
    The centre of the general ellipse fitted to the raw, distorted edge
    points: common practice, and the baseline the seed paper compares against.
    Biased twice: a sphere's outline is not centred on the centre's image under
    perspective, and distortion bends the outline.

``paper``
    The seed paper's method: undistort the edge points, fit the characteristic
    ellipse (equation 4, major axis through the principal point; see
    :mod:`cmmvision.calibration.conics`), then equations 7 and 8::

        l = f tan((atan((d + a) / f) + atan((d - a) / f)) / 2)          (7)
        (u, v) = (l cos(theta), l sin(theta)) + principal point           (8)

    i.e. the ray to the centre bisects the two extreme rays of the outline in
    the plane through the optical axis.  Computed in normalized coordinates
    (``f = 1``, origin at the principal point), which equals the paper's pixel
    form when ``fx = fy`` and stays exact when they differ; the result is
    re-distorted into captured pixels.

``conic``
    The exact centre direction from the conic of the tangent cone.  The edge
    rays of a sphere form a right circular cone ``(a . x)^2 = cos^2(rho) |x|^2``
    (``a`` the unit direction to the centre, ``rho = asin(R / |C|)`` its
    half-angle), whose matrix ``a a^T - cos^2(rho) I`` has ``a`` as the
    eigenvector of the one eigenvalue (``sin^2 rho``) whose sign differs from
    the other two (``-cos^2 rho``, double).  The general ellipse fitted to the
    undistorted points in normalized coordinates gives that matrix up to scale
    (``[[A, B/2, D/2], [B/2, C, E/2], [D/2, E/2, F]]``); its distinct-sign
    eigenvector is the centre direction (Wang et al.'s sphere-centre formula).

``cone`` (the default)
    A direct maximum-likelihood fit of the sphere's tangent cone to the edge
    rays with the known sphere radius ``R``.  Unknown: the 3D centre ``C`` in
    the camera frame (mm).  For the edge ray ``r_i`` (unit, from the tightly
    undistorted edge point), the angle to the axis is ``phi_i = angle(r_i, C)``
    and the model is ``phi_i = rho(C) = asin(R / |C|)``.  The residual is that
    angle mismatch converted to captured pixels along the outline's normal::

        e_i = (phi_i - rho) / |grad_u phi_i| + delta

    with ``grad_u phi = J^-T grad_x phi`` (``J`` the distortion Jacobian
    d(pixel)/d(normalized) at the edge point), so ``e_i`` is, to first order,
    the orthogonal distance in the captured image between the edge point and
    the predicted outline: least squares on ``e_i`` is the maximum-likelihood
    estimate under isotropic Gaussian edge noise, with every pixel of
    distortion modelled exactly.  ``delta`` (px) is the known inward shift of
    the detected edge (positive inward; 0 when the edge detector already
    removed it).  The fit gives ``C`` with its covariance
    ``sigma^2 (J^T J)^-1`` and the centre image ``project(C)``, exact.

    With ``distance_mm`` given (the distance of the centre from the camera,
    e.g. from a first registration), the fit instead estimates the centre
    direction and ``delta``: the known radius and distance fix the cone's
    half-angle, so the size of the outline measures the edge shift.  The
    calibration pipeline uses this to remove the edge bias of the detector
    (a maximum-gradient edge of a shaded, blurred sphere sits a fraction of
    a pixel inside the silhouette, shifting a centre image outward by about
    ``2 delta rho tan(phi)``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares

from cmmvision.calibration.conics import CharacteristicEllipse, Ellipse, FailedFit
from cmmvision.camera import Camera

METHODS = ("conventional", "paper", "conic", "cone")
DEFAULT_METHOD = "cone"


@dataclass(frozen=True)
class CenterEstimate:
    """The image of a sphere centre, and what was fitted to find it.

    Parameters
    ----------
    method : str
    center_px : ndarray, shape (2,), px
        Image of the sphere centre in captured (distorted) pixels.
    direction : ndarray, shape (3,)
        Unit ray from the camera to the sphere centre (camera frame).
    ellipse_px : Ellipse
        The general ellipse fitted to the captured edge points (reported outline).
    rms_px : float
        RMS residual of the method's own fit, px (captured px for ``conventional``
        and ``cone``; normalized residuals times the focal length otherwise).
    n_points : int
    center_cam_mm : ndarray, shape (3,), or None
        3D centre in the camera frame (``cone`` and ``conic``; ``conic`` from the
        cone half-angle, much less precise).
    cov_cam_mm2 : ndarray, shape (3, 3), or None
        Covariance of ``center_cam_mm`` (``cone``), mm^2.
    cov_px : ndarray, shape (2, 2), or None
        Covariance of ``center_px`` (``cone``), px^2.
    edge_offset_px : float
        Inward edge shift used or estimated by ``cone``, px.
    """

    method: str
    center_px: np.ndarray
    direction: np.ndarray
    ellipse_px: Ellipse
    rms_px: float
    n_points: int
    center_cam_mm: np.ndarray | None = None
    cov_cam_mm2: np.ndarray | None = None
    cov_px: np.ndarray | None = None
    edge_offset_px: float = 0.0

    def __bool__(self) -> bool:
        return True


# ------------------------------------------------------------------ helpers
def tangent_cone_rays(center_cam_mm: Any, radius_mm: float, n: int = 360) -> np.ndarray:
    """Unit rays tangent to a sphere (its exact silhouette), shape (n, 3).

    Parameters
    ----------
    center_cam_mm : array_like, shape (3,), mm
        Sphere centre in the camera frame (in front of the camera, ``|C| > R``).
    radius_mm : float
    n : int
        Number of rays, evenly spaced around the cone.
    """
    c = np.asarray(center_cam_mm, dtype=np.float64).reshape(3)
    dist = float(np.linalg.norm(c))
    if not dist > radius_mm > 0:
        raise ValueError(f"need |C| > R > 0, got |C| = {dist}, R = {radius_mm}")
    a = c / dist
    rho = np.arcsin(radius_mm / dist)
    e1 = np.cross(a, [0.0, 0.0, 1.0] if abs(a[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    psi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return (np.cos(rho) * a[None, :]
            + np.sin(rho) * (np.cos(psi)[:, None] * e1 + np.sin(psi)[:, None] * e2))


def sphere_outline_px(camera: Camera, center_cam_mm: Any, radius_mm: float,
                      n: int = 360) -> np.ndarray:
    """The exact captured outline of a sphere: tangent rays through ``Camera.project``, (n, 2)."""
    return camera.project(tangent_cone_rays(center_cam_mm, radius_mm, n))


def _distortion_jacobian(camera: Camera, xy: np.ndarray) -> np.ndarray:
    """d(captured px)/d(normalized) at normalized points, shape (N, 2, 2)."""
    pts = np.column_stack([xy, np.ones(len(xy))])
    _, jac = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), camera.matrix, camera.distortion)
    return jac[:, 3:5].reshape(-1, 2, 2)


def _projection_jacobian(camera: Camera, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Captured pixel of a camera-frame point and d(px)/d(point), shapes (2,), (2, 3)."""
    px, jac = cv2.projectPoints(c.reshape(1, 3), np.zeros(3), c.reshape(3, 1) * 0.0,
                                camera.matrix, camera.distortion)
    # with rvec = tvec = 0 the object point is the camera point: d/dtvec = d/dpoint
    return px.reshape(2), jac[:, 3:6].reshape(2, 3)


def _undistorted(points_px: np.ndarray, camera: Camera) -> np.ndarray | FailedFit:
    xy = camera.undistort_points(points_px)
    good = np.all(np.isfinite(xy), axis=1)
    if good.sum() < 6:
        return FailedFit("edge points outside the distortion model's valid region")
    return xy[good]


def _cone_axis_from_conic(ell: Ellipse) -> tuple[np.ndarray, float] | FailedFit:
    """Unit axis and half-angle (rad) of the cone through an ellipse in normalized coordinates."""
    A, B, C, D, E, F = ell.conic
    q = np.array([[A, B / 2, D / 2], [B / 2, C, E / 2], [D / 2, E / 2, F]])
    lam, vec = np.linalg.eigh(q)
    signs = np.sign(lam)
    if np.all(signs == signs[0]) or np.any(lam == 0):
        return FailedFit("conic is not a real cone")
    unique = int(np.flatnonzero(signs != np.sign(np.sum(signs)))[0])
    axis = vec[:, unique]
    if axis[2] < 0:
        axis = -axis
    others = np.delete(lam, unique)
    tan2 = -lam[unique] / float(np.mean(others))
    if not tan2 > 0:
        return FailedFit("conic is not a real cone")
    return axis / np.linalg.norm(axis), float(np.arctan(np.sqrt(tan2)))


# ------------------------------------------------------------------ the cone
@dataclass(frozen=True)
class ConeFit:
    """Result of :func:`fit_cone`.

    Parameters
    ----------
    center_cam_mm : ndarray, shape (3,), mm
    cov_cam_mm2 : ndarray, shape (3, 3), mm^2
        Covariance of the centre (``sigma^2 (J^T J)^-1``, sigma from the residuals);
        with ``distance_mm`` given it is that of the direction only (rank 2).
    edge_offset_px : float
        The inward edge shift used (or estimated, with ``distance_mm``), px.
    edge_offset_sigma_px : float
        Its standard deviation when estimated, else 0.
    residuals_px : ndarray, shape (N,), px
    correlation_lag : float
        The bandwidth of :func:`correlated_covariance` (neighbouring edge points
        whose errors the covariance counts as correlated; 0: independent).
    """

    center_cam_mm: np.ndarray
    cov_cam_mm2: np.ndarray
    edge_offset_px: float
    edge_offset_sigma_px: float
    residuals_px: np.ndarray
    correlation_lag: float = 0.0

    def __bool__(self) -> bool:
        return True

    @property
    def rms_px(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_px**2)))


#: Bandwidth cap of :func:`correlated_covariance`, as a fraction of the points.
_MAX_LAG_FRACTION = 0.25


def correlated_covariance(jac: np.ndarray, residuals: np.ndarray, xy: np.ndarray, *,
                          correlated: bool = True) -> tuple[np.ndarray, float]:
    """Covariance of a least-squares fit to edge points whose errors are correlated.

    The errors of neighbouring edge points are not independent: the blur and
    the edge operator spread one pixel's noise over several points, and on a
    real object the outline departs from the model over whole arcs.  The
    textbook ``sigma^2 (J^T J)^-1`` then claims too much (about 1.3-1.4 x too
    small a standard deviation on the simulator's renders).  This is the
    heteroskedasticity-and-autocorrelation-consistent (Newey-West) estimate::

        B = (J^T J)^-1,   S = sum_i g_i g_i^T
                              + sum_(k=1..L) w_k sum_i (g_i g_(i+k)^T + g_(i+k) g_i^T),
        cov = n / (n - p) B S B,   g_i = e_i J_i,   w_k = 1 - k / (L + 1)

    over the points in their order along the outline (by angle about their
    mean, starting after the largest gap so an occluded arc is not bridged),
    with the Bartlett weights ``w_k`` and the bandwidth ``L`` chosen from the
    data by Andrews' (1991) AR(1) plug-in rule: ``rho`` the lag-one
    autocorrelation of the ordered residuals,
    ``L = 1.1447 (4 rho^2 / ((1 - rho)^2 (1 + rho)^2) n)^(1/3)``, at most a
    quarter of the points.  Independent errors (``rho = 0``) give ``L = 0``:
    the plain estimate, with the residuals' own scale.

    Parameters
    ----------
    jac : ndarray, shape (N, P)
        Jacobian of the residuals at the optimum.
    residuals : ndarray, shape (N,)
    xy : ndarray, shape (N, 2)
        The points (any planar coordinates), for their order along the outline.
    correlated : bool
        False: the plain ``sigma^2 (J^T J)^-1`` (independent errors; ``L = 0``).

    Returns
    -------
    (ndarray of shape (P, P), float)
        The covariance and the bandwidth ``L`` used.

    Raises
    ------
    numpy.linalg.LinAlgError
        When ``J^T J`` is singular.
    """
    n, p = jac.shape
    bread = np.linalg.inv(jac.T @ jac)
    if not correlated:
        return float(residuals @ residuals) / max(n - p, 1) * bread, 0.0
    ang = np.arctan2(*(xy - xy.mean(axis=0)).T[::-1])
    order = np.argsort(ang)
    gaps = np.diff(np.concatenate([ang[order], ang[order[:1]] + 2 * np.pi]))
    order = np.roll(order, -(int(np.argmax(gaps)) + 1))
    e = residuals[order]
    g = jac[order] * e[:, None]
    den = float(e @ e)
    rho = float(e[:-1] @ e[1:]) / den if den > 0 else 0.0
    rho = min(max(rho, 0.0), 0.97)
    alpha = 4.0 * rho * rho / ((1.0 - rho) ** 2 * (1.0 + rho) ** 2)
    lag = min(1.1447 * (alpha * n) ** (1.0 / 3.0), _MAX_LAG_FRACTION * n)
    meat = g.T @ g
    for k in range(1, int(np.floor(lag)) + 1):
        c = g[:-k].T @ g[k:]
        meat += (1.0 - k / (lag + 1.0)) * (c + c.T)
    return n / max(n - p, 1) * bread @ meat @ bread, float(lag)


def fit_cone(xy: np.ndarray, camera: Camera, radius_mm: float, start_cam_mm: np.ndarray, *,
             edge_offset_px: float = 0.0, distance_mm: float | None = None,
             loss: str = "linear", f_scale_px: float = 1.0,
             correlated: bool = True) -> ConeFit | FailedFit:
    """Fit the tangent cone of a sphere of known radius to undistorted edge points.

    Parameters
    ----------
    xy : ndarray, shape (N, 2)
        Undistorted edge points, normalized coordinates.
    camera : Camera
        For the distortion Jacobian (residuals in captured pixels).
    radius_mm : float
        Sphere radius.
    start_cam_mm : ndarray, shape (3,), mm
        Starting centre (e.g. from the ``conic`` method).
    edge_offset_px : float
        Known inward edge shift, px (used when ``distance_mm`` is None).
    distance_mm : float, optional
        Known ``|C|``: fit the direction and the edge shift instead.
    loss, f_scale_px
        Robust loss for ``scipy.optimize.least_squares`` (f_scale in px).
    correlated : bool
        The covariance of :func:`correlated_covariance` (True), or the plain one
        for independent edge errors.

    Returns
    -------
    ConeFit or FailedFit
    """
    n = len(xy)
    v = np.column_stack([xy, np.ones(n)])
    nv = np.linalg.norm(v, axis=1)
    r = v / nv[:, None]
    jd = _distortion_jacobian(camera, xy)
    try:
        jinv_t = np.linalg.inv(jd).transpose(0, 2, 1)
    except np.linalg.LinAlgError:
        return FailedFit("singular distortion at an edge point")

    def weights(c: np.ndarray) -> np.ndarray:
        a = c / np.linalg.norm(c)
        cos_phi = r @ a
        sin_phi = np.linalg.norm(np.cross(r, a), axis=1)
        g3 = -(a[None, :] - cos_phi[:, None] * r) / (np.maximum(sin_phi, 1e-15) * nv)[:, None]
        gu = np.einsum("nij,nj->ni", jinv_t, g3[:, :2])
        return 1.0 / np.linalg.norm(gu, axis=1)

    last: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def core(c: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residual without delta, and its Jacobian w.r.t. C, shapes (N,), (N, 3).

        The solver asks for the residuals, then the Jacobian at the same point: the
        last point's values are kept (copies handed out) and ``w`` is always the same.
        """
        key = c.tobytes()
        if key not in last:
            last.clear()
            last[key] = core_eval(c, w)
        e, j = last[key]
        return e.copy(), j.copy()

    def core_eval(c: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dist = float(np.linalg.norm(c))
        a = c / dist
        cos_phi = r @ a
        # |r x a| by components (np.cross is slow on short rows)
        cx_ = r[:, 1] * a[2] - r[:, 2] * a[1]
        cy_ = r[:, 2] * a[0] - r[:, 0] * a[2]
        cz_ = r[:, 0] * a[1] - r[:, 1] * a[0]
        sin_phi = np.sqrt(cx_ * cx_ + cy_ * cy_ + cz_ * cz_)
        phi = np.arctan2(sin_phi, cos_phi)
        s_rho = radius_mm / dist
        rho = np.arcsin(min(s_rho, 1.0))
        e = (phi - rho) * w
        dphi = -(r - cos_phi[:, None] * a[None, :]) / (np.maximum(sin_phi, 1e-15) * dist)[:, None]
        drho = -radius_mm / (dist * dist * np.sqrt(max(1.0 - s_rho * s_rho, 1e-300))) * a
        return e, (dphi - drho[None, :]) * w[:, None]

    c0 = np.asarray(start_cam_mm, dtype=np.float64).reshape(3)
    if distance_mm is not None:
        c0 = c0 / np.linalg.norm(c0) * float(distance_mm)
    if not np.linalg.norm(c0) > radius_mm:
        return FailedFit("start of the cone fit lies inside the sphere")
    w = weights(c0)
    method = "lm" if loss == "linear" else "trf"
    kw: dict[str, Any] = {"method": method, "loss": loss, "f_scale": f_scale_px,
                          "xtol": 1e-14, "ftol": 1e-14, "gtol": 1e-14, "max_nfev": 100}
    try:
        if distance_mm is None:
            def fun3(c: np.ndarray) -> np.ndarray:
                return core(c, w)[0] + edge_offset_px

            def jac3(c: np.ndarray) -> np.ndarray:
                return core(c, w)[1]

            scale = np.linalg.norm(c0)
            res = least_squares(lambda p: fun3(p * scale), c0 / scale,
                                jac=lambda p: jac3(p * scale) * scale, **kw)
            c = res.x * scale
            e = fun3(c)
            jac = jac3(c)
            try:
                cov, lag = correlated_covariance(jac, e, xy, correlated=correlated)
            except np.linalg.LinAlgError:
                return FailedFit("cone fit is singular")
            return ConeFit(c, cov, float(edge_offset_px), 0.0, e, lag)
        dist = float(distance_mm)

        def centre(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            vv = np.array([p[0], p[1], 1.0])
            nvv = np.linalg.norm(vv)
            a = vv / nvv
            dc = dist * (np.eye(3) - np.outer(a, a)) / nvv
            return dist * a, dc[:, :2]

        def fun_d(p: np.ndarray) -> np.ndarray:
            return core(centre(p)[0], w)[0] + p[2]

        def jac_d(p: np.ndarray) -> np.ndarray:
            c, dc = centre(p)
            j = np.empty((n, 3))
            j[:, :2] = core(c, w)[1] @ dc
            j[:, 2] = 1.0
            return j

        p0 = np.array([c0[0] / c0[2], c0[1] / c0[2], 0.0])
        res = least_squares(fun_d, p0, jac=jac_d, **kw)
        p = res.x
        c, dc = centre(p)
        e = fun_d(p)
        jac = jac_d(p)
        try:
            cov_p, lag = correlated_covariance(jac, e, xy, correlated=correlated)
        except np.linalg.LinAlgError:
            return FailedFit("cone fit is singular")
        cov = dc @ cov_p[:2, :2] @ dc.T
        return ConeFit(c, cov, float(p[2]), float(np.sqrt(cov_p[2, 2])), e, lag)
    except (ValueError, np.linalg.LinAlgError) as exc:
        return FailedFit(f"cone fit failed: {exc}")


# ------------------------------------------------------------- entry point
def _ransac_conic(pts: np.ndarray, threshold: float, n_hyp: int, rng: np.random.Generator,
                  shape_check: Any = None) -> np.ndarray:
    """Inlier mask of the best 5-point ellipse hypothesis (Sampson distance <= threshold)."""
    n = len(pts)
    m = pts.mean(axis=0)
    sc = float(np.sqrt(np.mean(np.sum((pts - m) ** 2, axis=1)))) or 1.0
    q = (pts - m) / sc
    x, y = q[:, 0], q[:, 1]
    design = np.column_stack([x * x, x * y, y * y, x, y, np.ones(n)])
    idx = np.array([rng.choice(n, 5, replace=False) for _ in range(n_hyp)])
    _, _, vt = np.linalg.svd(design[idx])
    conics = vt[:, -1, :]                                    # (H, 6)
    A, B, C, D, E = (conics[:, i:i + 1] for i in range(5))
    ell_ok = (B[:, 0] ** 2 - 4 * A[:, 0] * C[:, 0]) < 0
    val = conics @ design.T                                  # (H, N)
    gx = 2 * A * x + B * y + D
    gy = B * x + 2 * C * y + E
    dist = np.abs(val) / np.maximum(np.hypot(gx, gy), 1e-300) * sc
    inl = dist <= threshold
    if shape_check is not None:
        ell_ok &= shape_check(conics, m, sc)
    score = np.where(ell_ok, inl.sum(axis=1), -1)
    return np.asarray(inl[int(np.argmax(score))])


def _sphere_like(conics: np.ndarray, m: np.ndarray, sc: float, f: float,
                 tol: float = 0.15) -> np.ndarray:
    """Which hypothesis conics (in centred, scaled ideal pixels) can be a sphere's outline.

    The undistorted outline of a sphere is the section of a right circular cone
    by the plane z = 1: its major axis points at the principal point, and with
    ``tan(phi +- rho) = d +- a`` (``d`` the centre's distance from the
    principal point, ``a`` the semi-major axis, normalized units) the semi-minor
    axis is ``b = sin(rho) / sqrt(cos^2 phi - sin^2 rho)``.  A hypothesis whose
    minor axis or orientation is off by more than ``tol`` (relative) is not a
    sphere (e.g. an ellipse bent through an occluder's straight edge).
    """
    A, B, C, D, E, F = conics.T
    det = 4 * A * C - B * B
    with np.errstate(all="ignore"):
        cx = (B * E - 2 * C * D) / det
        cy = (B * D - 2 * A * E) / det
        f0 = F + 0.5 * (D * cx + E * cy)
        tr, dd = A + C, np.sqrt((A - C) ** 2 + B * B)
        l1, l2 = (tr - dd) / 2, (tr + dd) / 2           # l1 <= l2: a along l1
        a = np.sqrt(-f0 / l1) * sc / f
        b = np.sqrt(-f0 / l2) * sc / f
        ang = 0.5 * np.arctan2(B, A - C) + np.pi / 2     # direction of the l1 eigenvector
        c = np.column_stack([cx, cy]) * sc + m          # ideal px relative to principal pt
        d = np.hypot(c[:, 0], c[:, 1]) / f
        t1, t2 = np.arctan(d + a), np.arctan(d - a)
        phi, rho = (t1 + t2) / 2, (t1 - t2) / 2
        b_pred = np.sin(rho) / np.sqrt(np.cos(phi) ** 2 - np.sin(rho) ** 2)
        ok = np.abs(b - b_pred) <= tol * a
        radial = np.arctan2(c[:, 1], c[:, 0])
        mis = np.abs(np.sin(ang - radial))
        ecc = 1 - b / a
        ok &= (mis <= 0.35) | (ecc < 0.02)
    return np.asarray(np.nan_to_num(ok, nan=0.0).astype(bool))


def robust_ellipse(points: np.ndarray, *, threshold: float = 1.0, k_sigma: float = 3.5,
                   floor: float = 0.1, n_hypotheses: int = 200, iterations: int = 5,
                   focal_px: float | None = None, min_fraction: float = 0.5,
                   min_coverage: float = 0.6) -> tuple[Ellipse, np.ndarray] | FailedFit:
    """The general ellipse of edge points, with outlying points removed.

    Edge runs of an occluder or of clutter that survived the edge filter must
    not bias any fit.  When no point of a plain direct fit is off by more than
    the threshold, one trimming pass of that fit is all (the fast path).
    Otherwise RANSAC first: ``n_hypotheses`` ellipses through 5 random
    points (vectorised SVD), scored by the number of points within ``threshold``
    (Sampson distance); then trimming: the ellipse is refitted (direct fit +
    orthogonal refinement) to the inliers, and points whose orthogonal residual
    deviates from the median by more than ``max(k_sigma * 1.4826 MAD, floor)``
    (never more than twice the RANSAC threshold) are dropped, until the inlier
    set is stable.  The RANSAC threshold is ``threshold`` or 3 times the edge
    noise, whichever is larger; the noise is estimated from the differences of
    a plain fit's residuals between neighbouring points along the outline
    (runs of outliers are smooth, noise is not).  When the inliers are fewer
    than ``min_fraction`` of the points, or cover less than ``min_coverage``
    of the angular extent of all points, outliers cannot be told apart and the
    plain fit to every point is returned.  The random generator has a
    fixed seed: results are reproducible.

    Parameters
    ----------
    points : ndarray, shape (N, 2)
        In pixel units (undistorted ideal pixels for a sphere outline, where it is
        an exact ellipse); ``threshold`` and ``floor`` are in the same units.
    focal_px : float, optional
        With it, ``points`` are taken relative to the principal point and only
        hypotheses shaped like a sphere's outline count (:func:`_sphere_like`).

    Returns
    -------
    (Ellipse, inlier mask of shape (N,)) or FailedFit
    """
    n = len(points)
    if n < 6:
        return FailedFit(f"{n} points, an ellipse fit needs at least 6")
    plain = Ellipse.from_estimate(points, refine=False)
    if isinstance(plain, FailedFit):
        return plain
    everything = (plain, np.ones(n, dtype=bool))
    if n < 12:
        return everything
    res0 = plain.residuals(points)
    ang0 = np.arctan2(*(points - plain.center).T[::-1])
    order = np.argsort(ang0)
    # point-to-point noise along the outline: outlier runs are smooth, noise is not
    noise = 1.4826 * float(np.median(np.abs(np.diff(res0[order])))) / np.sqrt(2)
    thr = max(threshold, 3.0 * noise)
    dev0 = np.abs(res0 - np.median(res0))
    if float(dev0.max()) <= thr:
        # fast path, no point off by more than the threshold: one trimming pass
        sigma0 = 1.4826 * float(np.median(dev0))
        keep0 = dev0 <= max(k_sigma * sigma0, floor)
        return (plain, keep0) if keep0.sum() >= max(6, min_fraction * n) else everything
    cover_all = _coverage(ang0)
    check = None
    if focal_px is not None:
        fp = float(focal_px)

        def check(cn: np.ndarray, m: np.ndarray, sc: float) -> np.ndarray:
            return _sphere_like(cn, m, sc, fp)

    keep = _ransac_conic(points, thr, n_hypotheses, np.random.default_rng(7), check)
    if keep.sum() < max(6, min_fraction * n):
        return everything
    ell = Ellipse.from_estimate(points[keep])
    if isinstance(ell, FailedFit):
        return everything
    for _ in range(iterations):
        res = ell.residuals(points)
        med = float(np.median(res[keep]))
        sigma = 1.4826 * float(np.median(np.abs(res[keep] - med)))
        new = np.abs(res - med) <= min(max(k_sigma * sigma, floor), 2.0 * thr)
        if new.sum() < max(6, min_fraction * n):
            return everything
        if np.array_equal(new, keep):
            break
        keep = new
        refit = Ellipse.from_estimate(points[keep])
        if isinstance(refit, FailedFit):
            return everything
        ell = refit
    # never trade the whole outline for a short arc: the kept points must surround the centre
    if _coverage(np.arctan2(*(points[keep] - ell.center).T[::-1])) < min_coverage * cover_all:
        return everything
    return ell, keep


def _coverage(angles: np.ndarray) -> float:
    """Angular extent (rad) of directions: 2 pi minus the largest gap."""
    a = np.sort(angles)
    return float(2 * np.pi - np.max(np.diff(np.concatenate([a, a[:1] + 2 * np.pi]))))


def estimate_center(points_px: Any, camera: Camera, method: str = DEFAULT_METHOD, *,
                    diameter_mm: float | None = None, edge_offset_px: float = 0.0,
                    distance_mm: float | None = None, robust: bool = True,
                    correlated: bool = True) -> CenterEstimate | FailedFit:
    """The image of the sphere centre from captured edge points.

    Parameters
    ----------
    points_px : array_like, shape (N, 2), px
        Sub-pixel edge points in captured (distorted) pixels.
    camera : Camera
    method : {'conventional', 'paper', 'conic', 'cone'}
    diameter_mm : float, optional
        Sphere diameter; required by ``cone``.
    edge_offset_px : float
        Known inward edge shift for ``cone``, px.
    distance_mm : float, optional
        Known distance of the centre (``cone`` then estimates the edge shift).
    robust : bool
        Select the inlier edge points first (:func:`robust_ellipse`, shared by
        every method); False fits every point.
    correlated : bool
        ``cone``'s covariance counts correlated edge errors
        (:func:`correlated_covariance`); False: the plain independent-points one.

    Returns
    -------
    CenterEstimate or FailedFit
        A fit whose centre image lands outside the circle around the edge points'
        mean that holds them all (a diverged fit on a short or contaminated arc)
        is a FailedFit.

    Raises
    ------
    ValueError
        For an unknown method, or ``cone`` without ``diameter_mm``.
    """
    est = _estimate(points_px, camera, method, diameter_mm=diameter_mm,
                    edge_offset_px=edge_offset_px, distance_mm=distance_mm, robust=robust,
                    correlated=correlated)
    if isinstance(est, FailedFit):
        return est
    pts = np.asarray(points_px, dtype=np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    mean = pts.mean(axis=0)
    reach = float(np.max(np.linalg.norm(pts - mean, axis=1)))
    if not (np.all(np.isfinite(est.center_px))
            and np.linalg.norm(est.center_px - mean) <= reach):
        return FailedFit(f"{method} fit diverged (centre outside the edge points)")
    return est


def _estimate(points_px: Any, camera: Camera, method: str = DEFAULT_METHOD, *,
                    diameter_mm: float | None = None, edge_offset_px: float = 0.0,
                    distance_mm: float | None = None, robust: bool = True,
                    correlated: bool = True) -> CenterEstimate | FailedFit:
    """The work of :func:`estimate_center` (without its final sanity check)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    if method == "cone" and not (diameter_mm is not None and diameter_mm > 0):
        raise ValueError("method 'cone' needs the sphere diameter (diameter_mm > 0)")
    pts = np.asarray(points_px, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points_px must have shape (N, 2), got {pts.shape}")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < 6:
        return FailedFit(f"{len(pts)} edge points, a fit needs at least 6")
    f = camera.focal_px
    # (Newton from OpenCV's quick undistortion: the same tight result, fewer steps)
    xy_all = camera.undistort_points(pts, start="opencv")
    good = np.all(np.isfinite(xy_all), axis=1)
    if good.sum() < 6:
        return FailedFit("edge points outside the distortion model's valid region")
    pts, xy_all = pts[good], xy_all[good]
    # common inlier selection, in undistorted coordinates scaled to pixels (exact ellipse there)
    if robust:
        sel = robust_ellipse(xy_all * f, focal_px=f)
        if isinstance(sel, FailedFit):
            return sel
        keep = sel[1]
        pts, xy = pts[keep], xy_all[keep]
    else:
        xy = xy_all
    ell_px = Ellipse.from_estimate(pts)
    if isinstance(ell_px, FailedFit):
        return ell_px

    if method == "conventional":
        c_px = ell_px.center
        xy_c = camera.undistort_points(c_px)[0]
        d = np.array([xy_c[0], xy_c[1], 1.0])
        return CenterEstimate(method, c_px, d / np.linalg.norm(d), ell_px, ell_px.rms,
                              len(pts))

    if method == "paper":
        ce = CharacteristicEllipse.from_estimate(xy)
        if isinstance(ce, FailedFit):
            return ce
        # equations 7 and 8 with f = 1 (normalized coordinates)
        l_n = np.tan(0.5 * (np.arctan(ce.d + ce.a) + np.arctan(ce.d - ce.a)))
        xy_c = l_n * np.array([np.cos(ce.theta), np.sin(ce.theta)])
        c_px = camera.distort_normalized(xy_c)[0]
        d = np.array([xy_c[0], xy_c[1], 1.0])
        return CenterEstimate(method, c_px, d / np.linalg.norm(d), ell_px, ce.rms * f, len(xy))

    # the conic method needs the refined ellipse; as the cone fit's start the direct fit will do
    ell_n = Ellipse.from_estimate(xy, refine=method == "conic")
    if isinstance(ell_n, FailedFit):
        return ell_n
    cone = _cone_axis_from_conic(ell_n)
    if isinstance(cone, FailedFit):
        return cone
    axis, rho = cone
    if method == "conic":
        c_px = camera.distort_normalized(axis[:2] / axis[2])[0]
        c3 = None
        if diameter_mm:
            c3 = axis * (0.5 * diameter_mm / np.sin(rho))
        return CenterEstimate(method, c_px, axis, ell_px, ell_n.rms * f, len(xy), c3)

    assert diameter_mm is not None
    radius = 0.5 * float(diameter_mm)
    start = axis * (radius / np.sin(rho))
    fit = fit_cone(xy, camera, radius, start, edge_offset_px=edge_offset_px,
                   distance_mm=distance_mm, correlated=correlated)
    if isinstance(fit, FailedFit):
        return fit
    c3 = fit.center_cam_mm
    c_px, jp = _projection_jacobian(camera, c3)
    cov_px = jp @ fit.cov_cam_mm2 @ jp.T
    return CenterEstimate(method, c_px, c3 / np.linalg.norm(c3), ell_px, fit.rms_px, len(xy),
                          c3, fit.cov_cam_mm2, cov_px, fit.edge_offset_px)
