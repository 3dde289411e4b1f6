"""Synthetic images of a ceramic standard sphere, and their exact ground truth.

The silhouette is exact: a captured pixel ``m`` sees the sphere when the ray
through the *undistorted* point ``m`` (the inverse of OpenCV's distortion model,
solved by Newton's method to 1e-9 px) meets the sphere, i.e. when the angle
``theta`` between the ray and the direction ``a`` to the sphere centre is at most
the tangent-cone half angle ``rho = asin(R / L)`` (``L`` the centre's distance).
Only pixels near the outline are supersampled (``n x n`` sub-samples, default
8 x 8): a pixel whose centre ray is farther than ``band_factor`` times the
pixel's angular half-diagonal from the cone is classified from its centre alone
(for a smooth ``theta`` the whole pixel then lies on one side of the cone).
Fully covered pixels within ``shade_band`` band widths of the outline, where the
shading falls off quickly toward the limb, get a coarser supersampling of their
shading.  Newton starts from a bilinear interpolation of an exactly undistorted
8-px lattice (pixel centres) or from the pixel centre's linearisation
(sub-samples), so one or two iterations finish it.

Accuracy (``benchmarks/bench_render.py``, no distortion, noise 0): the coverage
centroid lies within 0.002 px of the closed-form conic centre for 30-300 px
spheres at 8 x 8 sub-samples, and the covered area within 1e-4 of the
ellipse's.

Shading: a matte white ceramic ball, Lambertian plus ambient,
``I = albedo * (ambient + (1 - ambient) * max(0, n . l))`` with ``n`` the
surface normal at the ray's first hit and ``l`` the unit direction toward the
light (camera frame; the default ``(0, 0, -1)`` is a light at the camera),
evaluated per sub-sample.  Then a Gaussian PSF (applied only to the region
around the sphere unless clutter or an occluder cover the frame), sensor noise
(shot noise of ``full_well_e`` electrons at full scale plus Gaussian read
noise) and quantisation to 8 or 16 bits.

Truth:

- :func:`exact_outline_px`: points of the exact silhouette outline in captured
  pixels (the tangent cone's generators projected with distortion).
- :func:`exact_ellipse_px` / :func:`exact_ellipse_center_px`: the best-fit
  ellipse of that outline.  Without lens distortion the outline *is* an
  ellipse (a section of the tangent cone, a conic) and the fit reproduces it
  to rounding; with distortion the outline is only nearly an ellipse, and the
  truth is *defined* as the ellipse minimising the Sampson (first-order
  orthogonal) distances of the outline sampled uniformly in arc length
  (720 points), i.e. what an ideal edge detector followed by a geometric
  ellipse fit would find.
- :func:`true_center_px`: the image of the centre, ``cv2.projectPoints`` with
  distortion (docs/formats/simulator.md, ``center_px``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares

from cmmvision.camera import Camera

__all__ = [
    "Ellipse",
    "Occluder",
    "RenderOptions",
    "SphereSpec",
    "add_sensor_noise",
    "cone_half_angle_rad",
    "exact_ellipse_center_px",
    "exact_ellipse_px",
    "exact_outline_px",
    "fit_ellipse_px",
    "render_frame",
    "render_frame_intensity",
    "render_sphere",
    "sphere_roi_px",
    "true_center_px",
    "undistort_px",
]


# ---------------------------------------------------------------- distortion
def _distort_numpy(camera: Camera, xy: np.ndarray) -> np.ndarray:
    """OpenCV's forward model in numpy: normalized (N, 2) -> captured pixels (N, 2).

    Same equations as ``cv2.projectPoints`` for 4, 5, 8 and 12 coefficients (and 14
    with zero sensor tilt); much faster than it on large arrays because it
    computes no Jacobians and skips terms whose coefficients are zero.
    """
    d = np.zeros(14)
    d[: camera.distortion.size] = camera.distortion
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d[:12]
    x = xy[:, 0]
    y = xy[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    if k4 or k5 or k6:
        radial = radial / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial
    yd = y * radial
    if p1 or p2:
        xy2 = 2.0 * x * y
        xd = xd + p1 * xy2 + p2 * (r2 + 2.0 * x * x)
        yd = yd + p1 * (r2 + 2.0 * y * y) + p2 * xy2
    if s1 or s2 or s3 or s4:
        r4 = r2 * r2
        xd = xd + s1 * r2 + s2 * r4
        yd = yd + s3 * r2 + s4 * r4
    k = camera.matrix
    out = np.empty_like(xy)
    out[:, 0] = k[0, 0] * xd + k[0, 1] * yd + k[0, 2]
    out[:, 1] = k[1, 1] * yd + k[1, 2]
    return out


def _ideal_to_normalized(camera: Camera, m: np.ndarray) -> np.ndarray:
    k = camera.matrix
    out = np.empty_like(m)
    out[:, 1] = (m[:, 1] - k[1, 2]) / k[1, 1]
    out[:, 0] = (m[:, 0] - k[0, 2] - k[0, 1] * out[:, 1]) / k[0, 0]
    return out


def _has_tilt(camera: Camera) -> bool:
    return camera.distortion.size == 14 and bool(np.any(camera.distortion[12:] != 0.0))


def undistort_px(camera: Camera, points_px: Any, *, tol_px: float = 1e-9,
                 initial: np.ndarray | None = None) -> np.ndarray:
    """Captured pixels -> normalized ideal coordinates, like ``Camera.undistort_points``.

    The same Newton iteration on the exact forward model, but with the forward
    model in numpy and a forward-difference Jacobian, which is an order of
    magnitude faster on the 10^5 sub-samples of a frame.  Points that do not
    converge to ``tol_px`` are handed to :meth:`Camera.undistort_points` (NaN if
    that fails too).

    Parameters
    ----------
    camera : Camera
    points_px : array_like, shape (N, 2), px
    tol_px : float
        Convergence threshold on the re-distorted point, px.
    initial : ndarray, shape (N, 2), optional
        Starting guess (normalized); default the distortion-free inverse.

    Returns
    -------
    ndarray, shape (N, 2)
    """
    m = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if len(m) == 0:
        return np.zeros((0, 2))
    if not camera.has_distortion:
        return _ideal_to_normalized(camera, m)
    if _has_tilt(camera):
        return camera.undistort_points(m, tol_px=tol_px)
    x = _ideal_to_normalized(camera, m) if initial is None else np.array(initial, dtype=float)
    h = 1e-7
    step_x = np.array([h, 0.0])
    step_y = np.array([0.0, h])
    ok = np.zeros(len(m), dtype=bool)
    for _ in range(30):
        f = _distort_numpy(camera, x)
        r = f - m
        ok = np.hypot(r[:, 0], r[:, 1]) < tol_px
        if ok.all():
            break
        jx = (_distort_numpy(camera, x + step_x) - f) / h
        jy = (_distort_numpy(camera, x + step_y) - f) / h
        det = jx[:, 0] * jy[:, 1] - jy[:, 0] * jx[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (jy[:, 1] * r[:, 0] - jy[:, 0] * r[:, 1]) / det
            dy = (-jx[:, 1] * r[:, 0] + jx[:, 0] * r[:, 1]) / det
        dx[ok] = 0.0
        dy[ok] = 0.0
        x[:, 0] -= dx
        x[:, 1] -= dy
    bad = ~ok
    if np.any(bad):
        x[bad] = camera.undistort_points(m[bad], tol_px=tol_px)
    return x


def _undistort_grid(camera: Camera, us: np.ndarray, vs: np.ndarray,
                    step: int = 8) -> np.ndarray:
    """Exact normalized coordinates of every pixel centre of a box, shape (len(vs), len(us), 2).

    Newton starts from a bilinear interpolation of an exactly undistorted lattice
    every ``step`` pixels, so one or two iterations finish it.
    """
    from scipy.ndimage import map_coordinates

    gu, gv = np.meshgrid(us, vs)
    centres = np.column_stack([gu.ravel(), gv.ravel()])
    if not camera.has_distortion or len(us) * len(vs) < 4 * step * step:
        return undistort_px(camera, centres).reshape(len(vs), len(us), 2)
    lu = np.arange(us[0], us[-1] + step, step)
    lv = np.arange(vs[0], vs[-1] + step, step)
    lgu, lgv = np.meshgrid(lu, lv)
    lat = undistort_px(camera, np.column_stack([lgu.ravel(), lgv.ravel()]))
    lat = lat.reshape(len(lv), len(lu), 2)
    if not np.all(np.isfinite(lat)):
        return undistort_px(camera, centres).reshape(len(vs), len(us), 2)
    fu = (gu.ravel() - us[0]) / step
    fv = (gv.ravel() - vs[0]) / step
    guess = np.column_stack([map_coordinates(lat[:, :, k], [fv, fu], order=1, mode="nearest")
                             for k in range(2)])
    return undistort_px(camera, centres, initial=guess).reshape(len(vs), len(us), 2)


def _unit_rays(xy: np.ndarray) -> np.ndarray:
    v = np.column_stack([xy, np.ones(len(xy))])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


# -------------------------------------------------------------------- truth
def _check_sphere(center_cam_mm: Any, diameter_mm: float) -> tuple[np.ndarray, float]:
    c = np.asarray(center_cam_mm, dtype=np.float64).reshape(-1)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise ValueError(f"center_cam_mm must be 3 finite numbers, got {center_cam_mm!r}")
    r = 0.5 * float(diameter_mm)
    if not r > 0:
        raise ValueError(f"diameter_mm must be positive, got {diameter_mm}")
    if np.linalg.norm(c) <= r or c[2] <= 0:
        raise ValueError(f"the sphere at {c.tolist()} mm is not in front of the camera")
    return c, r


def cone_half_angle_rad(center_cam_mm: Any, diameter_mm: float) -> float:
    """Half angle of the tangent cone from the camera centre, ``asin(R / L)``, rad."""
    c, r = _check_sphere(center_cam_mm, diameter_mm)
    return float(np.arcsin(r / np.linalg.norm(c)))


def _cone_basis(c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a = c / np.linalg.norm(c)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    return a, e1, e2


def _outline_at(camera: Camera, c: np.ndarray, r: float, psi: np.ndarray) -> np.ndarray:
    a, e1, e2 = _cone_basis(c)
    rho = np.arcsin(r / np.linalg.norm(c))
    d = (np.cos(rho) * a[None, :]
         + np.sin(rho) * (np.cos(psi)[:, None] * e1[None, :] + np.sin(psi)[:, None] * e2[None, :]))
    return camera.project(d)


def exact_outline_px(
    camera: Camera, center_cam_mm: Any, diameter_mm: float, n: int = 360,
    *, uniform: str = "arc",
) -> np.ndarray:
    """Points of the exact silhouette outline, in captured (distorted) pixels.

    The outline is the image of the tangent cone's generators
    ``cos(rho) a + sin(rho) (cos(psi) e1 + sin(psi) e2)``, projected with the
    camera's distortion.

    Parameters
    ----------
    camera : Camera
    center_cam_mm : array_like, shape (3,), mm
        Sphere centre in the camera frame.
    diameter_mm : float
    n : int
        Number of points.
    uniform : {"arc", "angle"}
        Spacing: uniform in arc length along the captured outline, or uniform in
        the cone angle ``psi``.

    Returns
    -------
    ndarray, shape (n, 2), px
    """
    c, r = _check_sphere(center_cam_mm, diameter_mm)
    if uniform == "angle":
        return _outline_at(camera, c, r, np.linspace(0.0, 2 * np.pi, n, endpoint=False))
    if uniform != "arc":
        raise ValueError(f"uniform must be 'arc' or 'angle', got {uniform!r}")
    dense_psi = np.linspace(0.0, 2 * np.pi, 16 * n + 1)
    pts = _outline_at(camera, c, r, dense_psi)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    target = np.linspace(0.0, s[-1], n, endpoint=False)
    psi = np.interp(target, s, dense_psi)
    return _outline_at(camera, c, r, psi)


def true_center_px(camera: Camera, center_cam_mm: Any) -> np.ndarray:
    """The image of the sphere centre (``cv2.projectPoints`` with distortion), shape (2,), px."""
    c = np.asarray(center_cam_mm, dtype=np.float64).reshape(1, 3)
    return camera.project(c)[0]


@dataclass(frozen=True)
class Ellipse:
    """An ellipse in pixels.

    Parameters
    ----------
    center_px : ndarray, shape (2,)
    semi_axes_px : ndarray, shape (2,)
        ``(a, b)`` with ``a >= b``.
    angle_rad : float
        Direction of the major axis from the ``u`` axis (toward ``v``), in [0, pi).
    fit_rms_px, fit_max_px : float
        RMS and largest (Sampson) distance of the fitted points from the ellipse, px;
        for an exact outline they measure how far it is from an ellipse (NaN: unknown).
    """

    center_px: np.ndarray
    semi_axes_px: np.ndarray
    angle_rad: float
    fit_rms_px: float = float("nan")
    fit_max_px: float = float("nan")

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"center_px": [float(v) for v in self.center_px],
                               "semi_axes_px": [float(v) for v in self.semi_axes_px],
                               "angle_rad": float(self.angle_rad)}
        if np.isfinite(self.fit_rms_px):
            out["fit_rms_px"] = float(self.fit_rms_px)
            out["fit_max_px"] = float(self.fit_max_px)
        return out


def _ellipse_from_conic(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    a, b, c, d, e, f = q
    m = np.array([[a, b / 2], [b / 2, c]])
    ctr = np.linalg.solve(2 * m, [-d, -e])
    fc = a * ctr[0] ** 2 + b * ctr[0] * ctr[1] + c * ctr[1] ** 2 + d * ctr[0] + e * ctr[1] + f
    w, v = np.linalg.eigh(m)
    axes = np.sqrt(-fc / w)
    # eigh sorts ascending: the smaller eigenvalue belongs to the major axis.
    ang = float(np.arctan2(v[1, 0], v[0, 0]) % np.pi)
    return ctr, axes, ang


def fit_ellipse_px(points_px: Any) -> Ellipse:
    """Geometric best-fit ellipse of points: direct fit, then Sampson refinement.

    A direct least-squares conic fit (Halir and Flusser's stable form of
    Fitzgibbon's method) on centred and scaled points starts a Levenberg-Marquardt
    minimisation of the Sampson distances over ``(centre, semi-axes, angle)``.

    Parameters
    ----------
    points_px : array_like, shape (N, 2), N >= 5

    Returns
    -------
    Ellipse
    """
    p = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if len(p) < 5:
        raise ValueError(f"need at least 5 points for an ellipse, got {len(p)}")
    mean = p.mean(axis=0)
    scale = float(np.sqrt(((p - mean) ** 2).sum(axis=1).mean()))
    x = (p[:, 0] - mean[0]) / scale
    y = (p[:, 1] - mean[1]) / scale
    d1 = np.column_stack([x * x, x * y, y * y])
    d2 = np.column_stack([x, y, np.ones_like(x)])
    s1, s2, s3 = d1.T @ d1, d1.T @ d2, d2.T @ d2
    t = -np.linalg.solve(s3, s2.T)
    mm = s1 + s2 @ t
    mm = np.array([mm[2] / 2, -mm[1], mm[0] / 2])
    w, v = np.linalg.eig(mm)
    v = np.real(v)
    cond = 4 * v[0] * v[2] - v[1] ** 2
    a1 = v[:, int(np.argmax(cond))]
    q = np.concatenate([a1, t @ a1])
    ctr, axes, ang = _ellipse_from_conic(q)

    def resid(par: np.ndarray) -> np.ndarray:
        cx, cy, sa, sb, th = par
        ct, st = np.cos(th), np.sin(th)
        xr = (x - cx) * ct + (y - cy) * st
        yr = -(x - cx) * st + (y - cy) * ct
        qv = (xr / sa) ** 2 + (yr / sb) ** 2 - 1.0
        g = 2.0 * np.sqrt((xr / sa**2) ** 2 + (yr / sb**2) ** 2)
        return qv / g

    x0 = np.array([ctr[0], ctr[1], axes[1], axes[0], ang])  # axes[1] is the major
    sol = least_squares(resid, x0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    cx, cy, sa, sb, th = sol.x
    sa, sb = abs(sa), abs(sb)
    if sb > sa:
        sa, sb, th = sb, sa, th + np.pi / 2
    res = np.abs(sol.fun) * scale
    return Ellipse(np.array([cx, cy]) * scale + mean, np.array([sa, sb]) * scale,
                   float(th % np.pi), float(np.sqrt(np.mean(res**2))), float(res.max()))


def exact_ellipse_px(
    camera: Camera, center_cam_mm: Any, diameter_mm: float, n: int = 720
) -> Ellipse:
    """The best-fit ellipse of the exact captured outline (see the module docstring)."""
    return fit_ellipse_px(exact_outline_px(camera, center_cam_mm, diameter_mm, n, uniform="arc"))


def exact_ellipse_center_px(
    camera: Camera, center_cam_mm: Any, diameter_mm: float, n: int = 720
) -> np.ndarray:
    """Centre of the exact silhouette outline as captured, shape (2,), px.

    docs/formats/simulator.md ``ellipse_center_px``: the centre of
    :func:`exact_ellipse_px` (exactly the conic's centre without distortion).
    """
    return exact_ellipse_px(camera, center_cam_mm, diameter_mm, n).center_px


def sphere_roi_px(
    camera: Camera, center_cam_mm: Any, diameter_mm: float, pad_px: int = 4
) -> tuple[int, int, int, int] | None:
    """Pixel box ``(u0, v0, u1, v1)`` (inclusive-exclusive) holding the silhouette plus pad.

    ``None`` when the silhouette misses the image.
    """
    pts = exact_outline_px(camera, center_cam_mm, diameter_mm, 256, uniform="angle")
    lo = np.floor(pts.min(axis=0)) - pad_px
    hi = np.ceil(pts.max(axis=0)) + pad_px + 1
    u0, v0 = int(max(lo[0], 0)), int(max(lo[1], 0))
    u1, v1 = int(min(hi[0], camera.width)), int(min(hi[1], camera.height))
    if u1 <= u0 or v1 <= v0:
        return None
    return u0, v0, u1, v1


# ------------------------------------------------------------------ options
@dataclass(frozen=True)
class Occluder:
    """A fixture edge in front of the sphere: the half plane ``(p - point) . normal > 0``.

    Parameters
    ----------
    point_px : tuple of float
        A point on the edge, captured pixels.
    normal : tuple of float
        Direction into the occluded side (normalised here).
    intensity : float
        Grey level of the fixture, fraction of full scale.
    """

    point_px: tuple[float, float]
    normal: tuple[float, float]
    intensity: float = 0.22

    @classmethod
    def covering(cls, center_px: Any, radius_px: float, fraction: float,
                 direction_rad: float, intensity: float = 0.22) -> Occluder:
        """An edge hiding about ``fraction`` of a circle's outline, on side ``direction_rad``.

        A chord at distance ``r cos(pi f)`` from the centre cuts off the arc fraction ``f``.
        """
        if not 0 <= fraction < 1:
            raise ValueError(f"fraction must be in [0, 1), got {fraction}")
        n = np.array([np.cos(direction_rad), np.sin(direction_rad)])
        p = np.asarray(center_px, dtype=np.float64) + radius_px * np.cos(np.pi * fraction) * n
        return cls((float(p[0]), float(p[1])), (float(n[0]), float(n[1])), float(intensity))


@dataclass(frozen=True)
class SphereSpec:
    """One sphere in a frame: centre in the camera frame (mm) and diameter (mm)."""

    center_cam_mm: tuple[float, float, float]
    diameter_mm: float


@dataclass(frozen=True)
class RenderOptions:
    """How a frame is rendered (all intensities are fractions of full scale).

    Parameters
    ----------
    supersample : int
        Sub-samples per axis in outline pixels (>= 8 for the stated accuracy).
    band_factor : float
        Safety factor on the pixel's angular half-diagonal deciding which pixels
        are supersampled (1 is exact to first order).
    shade_band : float
        Interior pixels within this many band widths of the outline are
        supersampled too, for their shading (it changes fast near the limb).
    light_dir_cam : tuple of float
        Direction toward the light, camera frame; ``(0, 0, -1)`` is a light at the camera.
    ambient : float
        Ambient share of the sphere's shading, 0..1.
    albedo : float
        Peak sphere brightness.
    background : float
        Background level.
    psf_sigma_px : float
        PSF standard deviation per axis, px (0: none).
    psf_shape : str
        ``"gaussian"``, or ``"disc"``: the uniform disc of a defocused lens, of
        radius ``2 psf_sigma_px`` (the same per-axis standard deviation).
    tone_exponent : float
        The sensor's tone curve: the recorded level is ``intensity ** tone_exponent``
        before the noise (1: linear; a camera's gamma curve is about 0.45-0.7).
    full_well_e : float or None
        Electrons at full scale for shot noise; None: no noise at all.
    read_noise_e : float
        Read noise, electrons RMS.
    bit_depth : int
        8 or 16.
    occluder : Occluder or None
    clutter : int
        Number of random background objects (kept clear of the spheres).
    """

    supersample: int = 8
    band_factor: float = 1.5
    shade_band: float = 4.0
    light_dir_cam: tuple[float, float, float] = (0.0, 0.0, -1.0)
    ambient: float = 0.35
    albedo: float = 0.85
    background: float = 0.04
    psf_sigma_px: float = 0.7
    psf_shape: str = "gaussian"
    tone_exponent: float = 1.0
    full_well_e: float | None = 10000.0
    read_noise_e: float = 12.0
    bit_depth: int = 8
    occluder: Occluder | None = None
    clutter: int = 0

    def __post_init__(self) -> None:
        if int(self.supersample) < 1:
            raise ValueError(f"supersample must be >= 1, got {self.supersample}")
        if self.bit_depth not in (8, 16):
            raise ValueError(f"bit_depth must be 8 or 16, got {self.bit_depth}")
        if not np.linalg.norm(self.light_dir_cam) > 0:
            raise ValueError("light_dir_cam must be a non-zero vector")
        if self.psf_sigma_px < 0:
            raise ValueError(f"psf_sigma_px must be >= 0, got {self.psf_sigma_px}")
        if self.psf_shape not in ("gaussian", "disc"):
            raise ValueError(f"psf_shape must be 'gaussian' or 'disc', got {self.psf_shape!r}")
        if not 0 < self.tone_exponent <= 4:
            raise ValueError(f"tone_exponent must be in (0, 4], got {self.tone_exponent}")


# ---------------------------------------------------------------- rendering
def _shade(rays: np.ndarray, c: np.ndarray, r: float, light: np.ndarray,
           opts: RenderOptions) -> np.ndarray:
    """Lambertian + ambient brightness of the first hit of unit rays (N, 3) on the sphere."""
    b = rays @ c
    disc = np.maximum(b * b - (c @ c - r * r), 0.0)
    t = b - np.sqrt(disc)
    normal = (t[:, None] * rays - c[None, :]) / r
    lam = np.maximum(normal @ light, 0.0)
    return opts.albedo * (opts.ambient + (1.0 - opts.ambient) * lam)


def _render_sphere_into(frame: np.ndarray, camera: Camera, sphere: SphereSpec,
                        opts: RenderOptions, pad_px: int) -> tuple[int, int, int, int] | None:
    c, r = _check_sphere(sphere.center_cam_mm, sphere.diameter_mm)
    roi = sphere_roi_px(camera, c, 2 * r, pad_px)
    if roi is None:
        return None
    u0, v0, u1, v1 = roi
    us = np.arange(u0, u1, dtype=np.float64)
    vs = np.arange(v0, v1, dtype=np.float64)
    xy_c = _undistort_grid(camera, us, vs)
    rays = _unit_rays(xy_c.reshape(-1, 2)).reshape(len(vs), len(us), 3)
    a = c / np.linalg.norm(c)
    rho = float(np.arcsin(r / np.linalg.norm(c)))
    cos_t = np.clip(rays @ a, -1.0, 1.0)
    theta = np.where(np.isfinite(cos_t), np.arccos(cos_t), np.inf)
    # angular size of a pixel along u and v (chord of neighbouring unit rays)
    du = np.linalg.norm(np.diff(rays, axis=1), axis=2)
    dv = np.linalg.norm(np.diff(rays, axis=0), axis=2)
    du = np.concatenate([du, du[:, -1:]], axis=1) if du.shape[1] else np.zeros(theta.shape)
    dv = np.concatenate([dv, dv[-1:, :]], axis=0) if dv.shape[0] else np.zeros(theta.shape)
    half_diag = 0.5 * np.hypot(np.nan_to_num(du, nan=1.0), np.nan_to_num(dv, nan=1.0))
    margin = opts.band_factor * half_diag + 1e-12
    # the outline band is supersampled exactly (coverage and shading); inside it, a few
    # more pixels where the shading changes fast near the limb get a coarser supersampling
    # of their shading only (they are fully covered; rays from the local linearisation)
    band = np.abs(theta - rho) <= margin
    limb = (theta < rho - margin) & (theta >= rho - opts.shade_band * margin)
    inside = (theta < rho - margin) & ~limb
    light = np.asarray(opts.light_dir_cam, dtype=np.float64)
    light = light / np.linalg.norm(light)
    gx = np.gradient(xy_c, axis=1) if len(us) > 1 else np.zeros_like(xy_c)
    gy = np.gradient(xy_c, axis=0) if len(vs) > 1 else np.zeros_like(xy_c)

    def linearised(bv: np.ndarray, bu: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        return (xy_c[bv, bu][:, None, :]
                + offsets[None, :, 0:1] * gx[bv, bu][:, None, :]
                + offsets[None, :, 1:2] * gy[bv, bu][:, None, :]).reshape(-1, 2)

    bg = frame[v0:v1, u0:u1].astype(np.float64)
    out = bg.copy()
    if np.any(inside):
        out[inside] = _shade(rays[inside], c, r, light, opts)
    if np.any(limb):
        k = max(2, int(opts.supersample) // 2)
        offsets = _offsets(k)
        lv, lu = np.nonzero(limb)
        lrays = _unit_rays(linearised(lv, lu, offsets))
        out[lv, lu] = _shade(lrays, c, r, light, opts).reshape(-1, k * k).mean(axis=1)
    if np.any(band):
        n = int(opts.supersample)
        offsets = _offsets(n)
        bv, bu = np.nonzero(band)
        base = np.column_stack([us[bu], vs[bv]])
        sub = (base[:, None, :] + offsets[None, :, :]).reshape(-1, 2)
        # Newton from the pixel centre's solution moved along the local pixel steps
        srays = _unit_rays(undistort_px(camera, sub, initial=linearised(bv, bu, offsets)))
        hit = (srays @ a) >= np.cos(rho)
        hit &= np.isfinite(srays[:, 0])
        val = np.zeros(len(sub))
        if np.any(hit):
            val[hit] = _shade(srays[hit], c, r, light, opts)
        cover = hit.reshape(-1, n * n).mean(axis=1)
        out[bv, bu] = val.reshape(-1, n * n).mean(axis=1) + (1.0 - cover) * bg[bv, bu]
    frame[v0:v1, u0:u1] = out
    return roi


def _offsets(n: int) -> np.ndarray:
    """Sub-sample offsets from a pixel centre, an n x n grid, shape (n * n, 2)."""
    off = (np.arange(n) + 0.5) / n - 0.5
    ou, ov = np.meshgrid(off, off)
    return np.column_stack([ou.ravel(), ov.ravel()])


def _draw_clutter(frame: np.ndarray, keep_out: list[tuple[int, int, int, int]], count: int,
                  rng: np.random.Generator) -> None:
    """Random background objects: rotated plates, round holes/discs and cables.

    Objects are drawn anti-aliased (16x sub-pixel) and kept clear of ``keep_out`` boxes
    (the spheres' regions), so they never touch a silhouette.
    """
    h, w = frame.shape
    placed = 0
    tries = 0
    while placed < count and tries < 50 * max(count, 1):
        tries += 1
        kind = int(rng.integers(3))
        level = float(rng.uniform(0.08, 0.45))
        centre = np.array([rng.uniform(0, w), rng.uniform(0, h)])
        size = float(rng.uniform(15, 0.25 * min(w, h)))
        if kind == 0:
            ang = rng.uniform(0, np.pi)
            half = np.array([size, size * rng.uniform(0.2, 1.0)])
            rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
            pts = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half @ rot.T + centre
            pad = 2.0
        elif kind == 1:
            rad = 0.4 * size
            pts = np.array([centre - rad, centre + rad])
            pad = 2.0
        else:
            thick = int(rng.uniform(2, 8))
            pts = np.array([centre, centre + rng.normal(size=2) * size * 2])
            pad = thick + 2.0
        lo = np.maximum(np.floor(pts.min(axis=0) - pad), 0).astype(int)
        hi = np.minimum(np.ceil(pts.max(axis=0) + pad) + 1, [w, h]).astype(int)
        if np.any(hi <= lo):
            continue
        box = (int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))
        if any(box[0] < k[2] and k[0] < box[2] and box[1] < k[3] and k[1] < box[3]
               for k in keep_out):
            continue
        layer = np.zeros((box[3] - box[1], box[2] - box[0]), dtype=np.uint8)
        q = np.round((pts - lo) * 16).astype(np.int32)
        if kind == 0:
            cv2.fillPoly(layer, [q], 255, cv2.LINE_AA, 4)
        elif kind == 1:
            cv2.circle(layer, tuple(int(v) for v in (q[0] + q[1]) // 2), int(rad * 16), 255,
                       -1, cv2.LINE_AA, 4)
        else:
            cv2.line(layer, tuple(int(v) for v in q[0]), tuple(int(v) for v in q[1]), 255,
                     thick, cv2.LINE_AA, 4)
        cov = layer.astype(np.float64) / 255.0
        sub = frame[box[1]:box[3], box[0]:box[2]]
        sub[:] = sub * (1.0 - cov) + level * cov
        placed += 1


def _draw_occluder(frame: np.ndarray, occ: Occluder) -> None:
    h, w = frame.shape
    n = np.asarray(occ.normal, dtype=np.float64)
    n /= np.linalg.norm(n)
    t = np.array([-n[1], n[0]])
    p0 = np.asarray(occ.point_px, dtype=np.float64)
    big = 4.0 * (w + h)
    poly = np.array([p0 - big * t, p0 + big * t, p0 + big * t + big * n, p0 - big * t + big * n])
    layer = np.zeros((h, w), dtype=np.uint8)
    # pixel centres are at integer coordinates; fillPoly's sub-pixel shift uses the same.
    cv2.fillPoly(layer, [np.round(poly * 256).astype(np.int64).astype(np.int32)], 255,
                 cv2.LINE_AA, 8)
    cov = layer.astype(np.float64) / 255.0
    frame[:] = frame * (1.0 - cov) + occ.intensity * cov


def render_frame_intensity(
    camera: Camera, spheres: Sequence[SphereSpec], options: RenderOptions | None = None,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """The noise-free frame (after the PSF), float64 in [0, 1], shape (height, width).

    Parameters
    ----------
    camera : Camera
    spheres : sequence of SphereSpec
        Zero or more spheres (none gives an image with no sphere).
    options : RenderOptions
    rng : numpy.random.Generator
        For clutter.
    """
    opts = options or RenderOptions()
    rng = rng if rng is not None else np.random.default_rng(0)
    frame = np.full((camera.height, camera.width), float(opts.background), dtype=np.float64)
    pad = int(np.ceil(4.0 * opts.psf_sigma_px)) + 2
    kernel = _psf_kernel(opts)
    keep_out: list[tuple[int, int, int, int]] = []
    for s in spheres:
        roi = sphere_roi_px(camera, s.center_cam_mm, s.diameter_mm, pad + 8)
        if roi is not None:
            keep_out.append(roi)
    if opts.clutter > 0:
        _draw_clutter(frame, keep_out, int(opts.clutter), rng)
    rois = [roi for s in spheres
            if (roi := _render_sphere_into(frame, camera, s, opts, pad)) is not None]
    if opts.occluder is not None:
        _draw_occluder(frame, opts.occluder)
    if kernel is not None:
        k = kernel.shape[0]
        whole = opts.clutter > 0 or opts.occluder is not None
        if whole:
            boxes = [(0, 0, camera.width, camera.height)]
        elif len(rois) > 1:  # one union box, so that no pixel is blurred twice
            boxes = [(min(b[0] for b in rois), min(b[1] for b in rois),
                      max(b[2] for b in rois), max(b[3] for b in rois))]
        else:
            boxes = rois
        for u0, v0, u1, v1 in boxes:
            # blur a box one kernel wider than the rendered region; outside it is flat
            bu0, bv0 = max(u0 - k, 0), max(v0 - k, 0)
            bu1, bv1 = min(u1 + k, camera.width), min(v1 + k, camera.height)
            sub = np.ascontiguousarray(frame[bv0:bv1, bu0:bu1])
            if opts.psf_shape == "gaussian":
                frame[bv0:bv1, bu0:bu1] = cv2.GaussianBlur(
                    sub, (k, k), opts.psf_sigma_px, borderType=cv2.BORDER_REPLICATE)
            else:
                frame[bv0:bv1, bu0:bu1] = cv2.filter2D(sub, -1, kernel,
                                                       borderType=cv2.BORDER_REPLICATE)
    if opts.tone_exponent != 1.0:
        np.power(np.clip(frame, 0.0, None), opts.tone_exponent, out=frame)
    return frame


def _psf_kernel(opts: RenderOptions) -> np.ndarray | None:
    """The PSF as a normalised kernel (odd size), or None for no blur.

    The disc (a defocused lens) of radius ``a = 2 sigma`` is integrated over each
    kernel pixel on a 16 x 16 sub-grid.
    """
    if not opts.psf_sigma_px > 0:
        return None
    k = 2 * int(np.ceil(4.0 * opts.psf_sigma_px)) + 1
    if opts.psf_shape == "gaussian":
        g = cv2.getGaussianKernel(k, opts.psf_sigma_px)
        return np.asarray(g @ g.T)
    a = 2.0 * opts.psf_sigma_px
    sub = (np.arange(k * 16) + 0.5) / 16.0 - k / 2.0
    x, y = np.meshgrid(sub, sub)
    inside = (x * x + y * y <= a * a).astype(np.float64)
    ker = inside.reshape(k, 16, k, 16).sum(axis=(1, 3))
    return np.asarray(ker / ker.sum())


def add_sensor_noise(intensity: np.ndarray, options: RenderOptions,
                     rng: np.random.Generator | None) -> np.ndarray:
    """Shot + read noise and quantisation: float [0, 1] -> uint8 or uint16.

    Shot noise is the Gaussian limit of Poisson statistics (variance = electrons),
    accurate for the thousands of electrons of a lit sphere.
    """
    top = 255 if options.bit_depth == 8 else 65535
    if options.full_well_e is not None and options.full_well_e > 0:
        rng = rng if rng is not None else np.random.default_rng()
        fw = np.float32(options.full_well_e)
        e = np.clip(intensity, 0.0, 1.0).astype(np.float32)
        e *= fw                                            # electrons
        sigma = e + np.float32(options.read_noise_e ** 2)  # shot + read variance
        np.sqrt(sigma, out=sigma)
        noise = rng.standard_normal(e.shape, dtype=np.float32)
        noise *= sigma
        e += noise
        e *= np.float32(top) / fw
        dn = e
    else:
        dn = np.clip(intensity, 0.0, 1.0) * top
    np.clip(dn, 0, top, out=dn)
    np.rint(dn, out=dn)
    return dn.astype(np.uint8 if options.bit_depth == 8 else np.uint16)


def render_frame(
    camera: Camera, spheres: Sequence[SphereSpec], options: RenderOptions | None = None,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """A captured frame with zero or more spheres: uint8 or uint16, shape (height, width)."""
    opts = options or RenderOptions()
    rng = rng if rng is not None else np.random.default_rng()
    return add_sensor_noise(render_frame_intensity(camera, spheres, opts, rng), opts, rng)


def render_sphere(
    camera: Camera, center_cam_mm: Any, diameter_mm: float, *,
    options: RenderOptions | None = None, rng: np.random.Generator | None = None,
) -> np.ndarray:
    """A captured image of one sphere.

    Parameters
    ----------
    camera : Camera
    center_cam_mm : array_like, shape (3,), mm
        Sphere centre in the camera frame (``z > 0``).
    diameter_mm : float
    options : RenderOptions
        Shading, PSF, noise, bit depth, occluder, clutter.
    rng : numpy.random.Generator
        Noise and clutter source (pass a seeded one for reproducible images).

    Returns
    -------
    ndarray, shape (height, width), uint8 (bit_depth 8) or uint16 (bit_depth 16)
    """
    c, _ = _check_sphere(center_cam_mm, diameter_mm)
    spec = SphereSpec((float(c[0]), float(c[1]), float(c[2])), float(diameter_mm))
    return render_frame(camera, [spec], options, rng)
