"""Ellipse fits to sphere outlines: the general ellipse and the paper's characteristic ellipse.

Two models, both built skimage-style by a ``from_estimate`` classmethod that
returns either the model or a falsy :class:`FailedFit` carrying the reason
(never an exception in the middle of a robust loop), and both judged by
vectorised signed orthogonal ``residuals``.

General ellipse
    A numerically stable direct least-squares conic fit (Fitzgibbon's
    ellipse-specific fit in Halir and Flusser's partitioned form) on data
    centred on its mean and scaled to unit RMS radius, then refined
    geometrically: the orthogonal (point-to-curve) distances are minimised by
    Levenberg-Marquardt over ``(cx, cy, a, b, theta)``.  The foot point on the
    curve of each data point is found by a vectorised Newton iteration on the
    eccentric anomaly, and the Jacobian follows from the envelope theorem:
    ``d dist / dp = -n . dX(t*, p)/dp`` with ``n`` the unit normal at the foot
    point ``X(t*)``.

Characteristic ellipse (the seed paper's equation 4)
    The exact image of a sphere through a pinhole is an ellipse whose major
    axis lies on the line through the principal point.  Relative to the
    principal point, with ``theta`` the direction of that line and ``d`` the
    distance of the ellipse centre along it, the outline is::

        (x cos(theta) + y sin(theta) - d)^2 / a^2
            + (-x sin(theta) + y cos(theta))^2 / b^2 = 1            (4)

    Linear start: ``theta`` from the direction of the centroid of the points;
    in the frame rotated by ``-theta`` equation 4 reads
    ``u^2 = -(a^2/b^2) v^2 + 2 d u + (a^2 - d^2)``, linear in
    ``(a^2/b^2, 2d, a^2 - d^2)``, solved with the generalised inverse
    (``np.linalg.pinv``).  Nonlinear refinement: the same orthogonal
    distances as the general ellipse with the centre ``(cx, cy) = d (cos
    theta, sin theta)`` free and the axis direction tied to it (four
    parameters; the centre is used instead of ``(theta, d)`` directly so the
    fit stays well conditioned when the sphere sits near the principal point).

Coordinates are whatever the caller passes (captured pixels for the
conventional method, normalized undistorted coordinates ``(x/z, y/z)`` for the
others, so that the principal point is the origin and ``f = 1``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

MIN_POINTS = 6


@dataclass(frozen=True)
class FailedFit:
    """A fit that could not be made; falsy, with the reason (skimage's ``FailedEstimation``)."""

    reason: str

    def __bool__(self) -> bool:
        return False

    def __str__(self) -> str:
        return self.reason


def _as_points(points: Any) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {arr.shape}")
    return arr


def _rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def _wrap_half_pi(theta: float) -> float:
    """An axis direction, wrapped into (-pi/2, pi/2]."""
    t = (theta + np.pi / 2) % np.pi - np.pi / 2
    return float(np.pi / 2 if t == -np.pi / 2 else t)


# ----------------------------------------------------------------- geometry
def foot_points(points: np.ndarray, center: np.ndarray, a: float, b: float,
                theta: float, iterations: int = 12,
                t0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest points on an ellipse: eccentric anomalies and signed distances.

    Newton's method on the foot-point condition in the eccentric anomaly ``t``,
    from ``atan2(a y, b x)`` in the ellipse's frame, or from ``t0`` (e.g. the
    anomalies for a nearby ellipse: fewer steps to the same 1e-13 rad).

    Parameters
    ----------
    points : ndarray, shape (N, 2)
    center : ndarray, shape (2,)
    a, b : float
        Semi-axes (``a`` along ``theta``).
    theta : float, rad
        Direction of the ``a`` axis.

    Returns
    -------
    t : ndarray, shape (N,), rad
        Eccentric anomaly of each foot point, ``X(t) = c + R(theta) (a cos t, b sin t)``.
    dist : ndarray, shape (N,)
        Signed orthogonal distance, positive outside the ellipse.
    """
    q = (points - center) @ _rot(theta)  # local frame: rows are R^T (p - c)
    qx, qy = q[:, 0], q[:, 1]
    t = np.arctan2(a * qy, b * qx) if t0 is None else np.array(t0, dtype=np.float64)
    ab = a * a - b * b
    for _ in range(iterations):
        st, ct = np.sin(t), np.cos(t)
        g = ab * st * ct - qx * a * st + qy * b * ct
        dg = ab * (ct * ct - st * st) - qx * a * ct - qy * b * st
        step = np.where(np.abs(dg) > 1e-300, g / np.where(dg == 0, 1.0, dg), 0.0)
        t = t - np.clip(step, -0.5, 0.5)
        if np.max(np.abs(step)) < 1e-13:
            break
    st, ct = np.sin(t), np.cos(t)
    nx, ny = b * ct, a * st
    nn = np.hypot(nx, ny)
    dist = ((qx - a * ct) * nx + (qy - b * st) * ny) / nn
    return t, dist


def _residuals_and_jacobian(p: np.ndarray, pts: np.ndarray, t0: np.ndarray | None = None,
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed orthogonal distances, their Jacobian w.r.t. ``(cx, cy, a, b, theta)``, and
    the foot points' eccentric anomalies (``t0``: their start, see :func:`foot_points`)."""
    cx, cy, a, b, th = p
    t, d = foot_points(pts, np.array([cx, cy]), a, b, th, t0=t0)
    st, ct = np.sin(t), np.cos(t)
    cth, sth = np.cos(th), np.sin(th)
    nlx, nly = b * ct, a * st
    nn = np.hypot(nlx, nly)
    nlx, nly = nlx / nn, nly / nn
    # world normal n = R(theta) n_local
    nx = cth * nlx - sth * nly
    ny = sth * nlx + cth * nly
    jac = np.empty((len(pts), 5))
    jac[:, 0] = -nx
    jac[:, 1] = -ny
    jac[:, 2] = -ct * nlx          # n . R (cos t, 0) = n_local . (cos t, 0)
    jac[:, 3] = -st * nly
    # dX/dtheta = R' (a cos t, b sin t); n . R' l = n_local . (R^T R') l, R^T R' = [[0,-1],[1,0]]
    jac[:, 4] = -(nlx * (-b * st) + nly * (a * ct))
    return d, jac, t


# ------------------------------------------------------------ direct fit
def direct_conic_fit(points: Any) -> np.ndarray | FailedFit:
    """Ellipse-specific direct least-squares conic fit (Halir-Flusser), centred and scaled.

    Parameters
    ----------
    points : array_like, shape (N, 2), N >= 6

    Returns
    -------
    ndarray, shape (6,) or FailedFit
        ``(A, B, C, D, E, F)`` of ``A x^2 + B x y + C y^2 + D x + E y + F = 0``
        in the input coordinates, normalised to unit norm with ``A + C > 0``.
    """
    pts = _as_points(points)
    if len(pts) < MIN_POINTS:
        return FailedFit(f"{len(pts)} points, an ellipse fit needs at least {MIN_POINTS}")
    if not np.all(np.isfinite(pts)):
        return FailedFit("non-finite points")
    m = pts.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((pts - m) ** 2, axis=1))))
    if not s > 0:
        return FailedFit("all points coincide")
    x = (pts[:, 0] - m[0]) / s
    y = (pts[:, 1] - m[1]) / s
    d1 = np.column_stack([x * x, x * y, y * y])
    d2 = np.column_stack([x, y, np.ones_like(x)])
    s1 = d1.T @ d1
    s2 = d1.T @ d2
    s3 = d2.T @ d2
    try:
        t = -np.linalg.solve(s3, s2.T)
    except np.linalg.LinAlgError:
        return FailedFit("degenerate point set (collinear)")
    mm = s1 + s2 @ t
    mm = np.vstack([mm[2] / 2.0, -mm[1], mm[0] / 2.0])
    try:
        evals, evecs = np.linalg.eig(mm)
    except np.linalg.LinAlgError:
        return FailedFit("eigen-decomposition failed")
    evecs = np.real(evecs)
    cond = 4 * evecs[0] * evecs[2] - evecs[1] ** 2
    ok = np.flatnonzero(cond > 0)
    if ok.size == 0:
        return FailedFit("no elliptical solution (points not on an ellipse)")
    a1 = evecs[:, ok[np.argmin(np.abs(np.real(evals[ok])))]]
    coef_n = np.concatenate([a1, t @ a1])
    # back to input coordinates: x_n = (x - mx)/s, y_n = (y - my)/s
    an, bn, cn, dn, en, fn = coef_n
    a_ = an / s**2
    b_ = bn / s**2
    c_ = cn / s**2
    d_ = dn / s - (2 * an * m[0] + bn * m[1]) / s**2
    e_ = en / s - (2 * cn * m[1] + bn * m[0]) / s**2
    f_ = (fn - (dn * m[0] + en * m[1]) / s
          + (an * m[0] ** 2 + bn * m[0] * m[1] + cn * m[1] ** 2) / s**2)
    coef = np.array([a_, b_, c_, d_, e_, f_])
    coef /= np.linalg.norm(coef)
    if coef[0] + coef[2] < 0:
        coef = -coef
    return coef


def conic_to_ellipse(coef: Any) -> tuple[np.ndarray, float, float, float] | FailedFit:
    """Geometric parameters of a conic ``(A, B, C, D, E, F)``.

    Returns
    -------
    (center, a, b, theta) or FailedFit
        Centre shape (2,), semi-axes ``a >= b``, ``theta`` the direction of ``a``
        in (-pi/2, pi/2].
    """
    A, B, C, D, E, F = np.asarray(coef, dtype=np.float64)
    M = np.array([[A, B / 2], [B / 2, C]])
    try:
        c = np.linalg.solve(2 * M, -np.array([D, E]))
    except np.linalg.LinAlgError:
        return FailedFit("conic has no centre (parabola)")
    f0 = F + 0.5 * (D * c[0] + E * c[1])
    lam, vec = np.linalg.eigh(M)
    if not (lam[0] * lam[1] > 0):
        return FailedFit("conic is not an ellipse")
    ax2 = -f0 / lam
    if not np.all(ax2 > 0):
        return FailedFit("conic is an imaginary ellipse")
    axes = np.sqrt(ax2)
    i = int(np.argmax(axes))
    theta = _wrap_half_pi(float(np.arctan2(vec[1, i], vec[0, i])))
    return c, float(axes[i]), float(axes[1 - i]), theta


def ellipse_to_conic(center: Any, a: float, b: float, theta: float) -> np.ndarray:
    """Conic ``(A, B, C, D, E, F)`` (unit norm, ``A + C > 0``) of an ellipse."""
    cx, cy = np.asarray(center, dtype=np.float64)
    c, s = np.cos(theta), np.sin(theta)
    ia, ib = 1 / a**2, 1 / b**2
    A = c * c * ia + s * s * ib
    B = 2 * c * s * (ia - ib)
    C = s * s * ia + c * c * ib
    D = -2 * A * cx - B * cy
    E = -B * cx - 2 * C * cy
    F = A * cx * cx + B * cx * cy + C * cy * cy - 1
    coef = np.array([A, B, C, D, E, F])
    return coef / np.linalg.norm(coef)


# ------------------------------------------------------------------ models
@dataclass(frozen=True)
class Ellipse:
    """An ellipse ``X(t) = c + R(theta) (a cos t, b sin t)``, ``a >= b``.

    Parameters
    ----------
    center : ndarray, shape (2,)
    a, b : float
        Semi-axes, same unit as the centre; ``a`` along ``theta``.
    theta : float, rad
        Direction of the ``a`` axis, in (-pi/2, pi/2].
    rms : float
        RMS orthogonal residual of the fit (0 when not from a fit).
    n_points : int
        Points used by the fit.
    """

    center: np.ndarray
    a: float
    b: float
    theta: float
    rms: float = 0.0
    n_points: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", np.asarray(self.center, dtype=np.float64).reshape(2))
        a, b, th = float(self.a), float(self.b), float(self.theta)
        if b > a:
            a, b, th = b, a, th + np.pi / 2
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "theta", _wrap_half_pi(th))

    def __bool__(self) -> bool:
        return True

    @property
    def conic(self) -> np.ndarray:
        """``(A, B, C, D, E, F)``, unit norm."""
        return ellipse_to_conic(self.center, self.a, self.b, self.theta)

    def residuals(self, points: Any) -> np.ndarray:
        """Signed orthogonal distances of points to the curve (positive outside), shape (N,)."""
        pts = _as_points(points)
        return foot_points(pts, self.center, self.a, self.b, self.theta)[1]

    def sample(self, n: int = 100) -> np.ndarray:
        """``n`` points along the curve (eccentric anomaly evenly spaced), shape (n, 2)."""
        t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        local = np.column_stack([self.a * np.cos(t), self.b * np.sin(t)])
        return local @ _rot(self.theta).T + self.center

    def to_json(self) -> dict[str, Any]:
        """The ``ellipse`` object of docs/formats/calibration.md (coordinates in px)."""
        return {"center_px": self.center.tolist(), "semi_axes_px": [self.a, self.b],
                "angle_rad": self.theta}

    @classmethod
    def from_estimate(cls, points: Any, *, refine: bool = True, loss: str = "linear",
                      f_scale: float = 1.0) -> Ellipse | FailedFit:
        """Fit a general ellipse: direct conic fit, then geometric refinement.

        Parameters
        ----------
        points : array_like, shape (N, 2)
        refine : bool
            Minimise the orthogonal distances (Levenberg-Marquardt) after the direct fit.
        loss, f_scale
            Passed to ``scipy.optimize.least_squares`` (``'linear'``, ``'huber'``,
            ``'soft_l1'`` ...); a robust loss uses the trust-region solver.

        Returns
        -------
        Ellipse or FailedFit
        """
        pts = _as_points(points)
        coef = direct_conic_fit(pts)
        if isinstance(coef, FailedFit):
            return coef
        geo = conic_to_ellipse(coef)
        if isinstance(geo, FailedFit):
            return geo
        c0, a0, b0, th0 = geo
        p = np.array([c0[0], c0[1], a0, b0, th0])
        if refine:
            refined = _refine(pts, p, None, loss, f_scale)
            if isinstance(refined, FailedFit):
                return refined
            p = refined
        e = cls(p[:2], p[2], p[3], p[4])
        r = e.residuals(pts)
        return cls(e.center, e.a, e.b, e.theta, float(np.sqrt(np.mean(r * r))), len(pts))


def _refine(pts: np.ndarray, p0: np.ndarray, tie: str | None, loss: str,
            f_scale: float) -> np.ndarray | FailedFit:
    """Orthogonal-distance refinement; ``tie='origin'`` ties the major axis to the origin.

    The solver asks for the residuals and then the Jacobian at the same point; both
    come from one foot-point computation (:func:`_residuals_and_jacobian`, kept for
    the last point asked), whose Newton iteration starts from the foot points of
    the previous point asked (the ellipses differ little between steps).
    """
    last: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
    anomalies: list[np.ndarray] = []

    def _residuals_cached(p: np.ndarray, pts_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = p.tobytes()
        if key not in last:
            last.clear()
            d, j, t = _residuals_and_jacobian(p, pts_q, anomalies[0] if anomalies else None)
            if np.all(np.isfinite(t)):
                anomalies[:] = [t]
            last[key] = (d, j)
        d, j = last[key]
        return d.copy(), j.copy()  # the solver may scale what it gets in place

    m = pts.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((pts - m) ** 2, axis=1))))
    q = (pts - m) / s

    if tie is None:
        def to5(x: np.ndarray) -> np.ndarray:
            return x

        x0 = np.array([(p0[0] - m[0]) / s, (p0[1] - m[1]) / s, p0[2] / s, p0[3] / s, p0[4]])

        def fun(x: np.ndarray) -> np.ndarray:
            return _residuals_cached(x, q)[0]

        def jac(x: np.ndarray) -> np.ndarray:
            return _residuals_cached(x, q)[1]
    else:
        # x = (cx, cy, a, b) in scaled coordinates, theta = atan2(cy_abs, cx_abs)
        def to5(x: np.ndarray) -> np.ndarray:
            cxa, cya = x[0] * s + m[0], x[1] * s + m[1]
            return np.array([x[0], x[1], x[2], x[3], np.arctan2(cya, cxa)])

        x0 = np.array([(p0[0] - m[0]) / s, (p0[1] - m[1]) / s, p0[2] / s, p0[3] / s])

        def fun(x: np.ndarray) -> np.ndarray:
            return _residuals_cached(to5(x), q)[0]

        def jac(x: np.ndarray) -> np.ndarray:
            j5 = _residuals_cached(to5(x), q)[1]
            cxa, cya = x[0] * s + m[0], x[1] * s + m[1]
            d2 = cxa * cxa + cya * cya
            if d2 <= 0:
                d2 = 1e-300
            dth_dx = -cya / d2 * s
            dth_dy = cxa / d2 * s
            j = j5[:, :4].copy()
            j[:, 0] += j5[:, 4] * dth_dx
            j[:, 1] += j5[:, 4] * dth_dy
            return j

    method = "lm" if loss == "linear" and len(pts) >= len(x0) else "trf"
    try:
        res = least_squares(fun, x0, jac=jac, method=method, loss=loss,  # type: ignore[arg-type]
                            f_scale=f_scale / s, xtol=1e-12, ftol=1e-12, gtol=1e-12,
                            max_nfev=200)
    except (ValueError, np.linalg.LinAlgError) as exc:
        return FailedFit(f"refinement failed: {exc}")
    x = res.x
    if not np.all(np.isfinite(x)) or x[2] <= 0 or x[3] <= 0:
        return FailedFit("refinement diverged")
    p5 = to5(x)
    return np.array([p5[0] * s + m[0], p5[1] * s + m[1], abs(p5[2]) * s, abs(p5[3]) * s, p5[4]])


@dataclass(frozen=True)
class CharacteristicEllipse:
    """The paper's characteristic ellipse (equation 4), relative to the principal point.

    Parameters
    ----------
    a, b : float
        Semi-axes; ``a`` along the line from the principal point (the origin).
    theta : float, rad
        Direction from the origin to the ellipse centre, in (-pi, pi].
    d : float
        Distance from the origin to the ellipse centre, >= 0.
    rms : float
        RMS orthogonal residual of the fit.
    n_points : int
    """

    a: float
    b: float
    theta: float
    d: float
    rms: float = 0.0
    n_points: int = 0

    def __bool__(self) -> bool:
        return True

    @property
    def center(self) -> np.ndarray:
        return self.d * np.array([np.cos(self.theta), np.sin(self.theta)])

    @property
    def ellipse(self) -> Ellipse:
        """The same curve as a general :class:`Ellipse`."""
        return Ellipse(self.center, self.a, self.b, self.theta, self.rms, self.n_points)

    def residuals(self, points: Any) -> np.ndarray:
        """Signed orthogonal distances, shape (N,)."""
        pts = _as_points(points)
        return foot_points(pts, self.center, self.a, self.b, self.theta)[1]

    @classmethod
    def from_estimate(cls, points: Any, *, refine: bool = True, loss: str = "linear",
                      f_scale: float = 1.0) -> CharacteristicEllipse | FailedFit:
        """Fit equation 4 to points given relative to the principal point.

        Linear least squares by the generalised inverse in the frame rotated to the
        centroid direction, then nonlinear refinement of the orthogonal distances
        (see the module docstring).  The refinement also runs from the general
        direct fit's ellipse, and the solution with the lower RMS residual wins:
        on short, noisy arcs the algebraic start can fall into a wrong minimum.

        Parameters
        ----------
        points : array_like, shape (N, 2)
            Undistorted points relative to the principal point (normalized
            coordinates, or ideal pixels minus the principal point).

        Returns
        -------
        CharacteristicEllipse or FailedFit
        """
        pts = _as_points(points)
        if len(pts) < MIN_POINTS:
            return FailedFit(f"{len(pts)} points, an ellipse fit needs at least {MIN_POINTS}")
        if not np.all(np.isfinite(pts)):
            return FailedFit("non-finite points")
        best: CharacteristicEllipse | FailedFit = FailedFit("no start")
        for start in ("pinv", "general"):
            fit = cls._fit_from(pts, start, refine, loss, f_scale)
            if isinstance(fit, CharacteristicEllipse) and (
                    isinstance(best, FailedFit) or fit.rms < best.rms):
                best = fit
            elif isinstance(best, FailedFit) and isinstance(fit, FailedFit):
                best = fit
        return best

    @classmethod
    def _fit_from(cls, pts: np.ndarray, start: str, refine: bool, loss: str,
                  f_scale: float) -> CharacteristicEllipse | FailedFit:
        """One fit of equation 4 from the paper's linear start or a general-ellipse start."""
        g = pts.mean(axis=0)
        theta0 = float(np.arctan2(g[1], g[0])) if np.hypot(*g) > 0 else 0.0
        c, s = np.cos(theta0), np.sin(theta0)
        u = pts[:, 0] * c + pts[:, 1] * s
        v = -pts[:, 0] * s + pts[:, 1] * c
        scale = float(np.sqrt(np.mean(u * u + v * v)))
        if not scale > 0:
            return FailedFit("all points at the principal point")
        un, vn = u / scale, v / scale
        # u^2 = -k v^2 + 2 d u + (a^2 - d^2),  k = a^2 / b^2
        design = np.column_stack([-vn * vn, 2 * un, np.ones_like(un)])
        k, d0, w = np.linalg.pinv(design) @ (un * un)
        a2 = w + d0 * d0
        if start == "general" or not (k > 0 and a2 > 0):
            # fall back to the general direct fit for the start
            coef = direct_conic_fit(pts)
            geo = coef if isinstance(coef, FailedFit) else conic_to_ellipse(coef)
            if not isinstance(geo, tuple):
                return FailedFit("linear fit of equation 4 gives no ellipse")
            cc, aa, bb, th = geo
            # the axis nearest the radial direction is the paper's a
            radial = float(np.arctan2(cc[1], cc[0]))
            if abs(np.sin(th - radial)) > np.sqrt(0.5):
                aa, bb = bb, aa
            p0 = np.array([cc[0], cc[1], aa, bb, 0.0])
        else:
            a0 = np.sqrt(a2) * scale
            b0 = a0 / np.sqrt(k)
            dd = d0 * scale
            p0 = np.array([dd * c, dd * s, a0, b0, theta0])
        if refine:
            refined = _refine(pts, p0, "origin", loss, f_scale)
            if isinstance(refined, FailedFit):
                return refined
            p = refined
        else:
            p = np.array([p0[0], p0[1], p0[2], p0[3], np.arctan2(p0[1], p0[0])])
        cx, cy, a, b = p[:4]
        theta = float(np.arctan2(cy, cx))
        out = cls(float(a), float(b), theta, float(np.hypot(cx, cy)))
        r = out.residuals(pts)
        return cls(out.a, out.b, out.theta, out.d, float(np.sqrt(np.mean(r * r))), len(pts))
