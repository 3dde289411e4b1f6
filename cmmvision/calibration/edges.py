"""Sub-pixel edge points of the sphere's outline (pipeline step 2).

Input: a grey image and the approximate outline from
:func:`cmmvision.calibration.detect.find_sphere`.  Output: an :class:`EdgeResult`
with edge points in CAPTURED pixel coordinates (OpenCV convention, (0, 0) the
centre of the top-left pixel), their outward unit normals, weights and
diagnostics.  Undistortion is the caller's (``Camera.undistort_points``,
tightly converged), or :meth:`EdgeResult.edges_undistorted`.

Stages (all vectorised over the edge points; no Python loop per pixel)
----------------------------------------------------------------------
1. **Pixel edges**: Canny (L2 gradient, thresholds from the gradient inside the
   band) in the region of interest, kept only inside a band of half-width
   ``band_px`` around the approximate outline (shading noise inside the disc
   and clutter outside cannot reach the fit), and only where the grey-level
   gradient points inward within ``max_normal_angle_deg`` of the outline's
   normal (a bright sphere).  Edge pixels failing that test are *foreign*
   (a fixture edge crossing the outline, clutter); points closer than
   ``guard_px`` to a foreign pixel are dropped, since their profiles are mixed.
2. **Contour tracing**: the kept edge pixels are grouped in 8-connected chains;
   chains shorter than ``min_chain_px`` are noise and are dropped.
3. **Gaussian interpolation** (the paper's sub-pixel step): the grey level is
   sampled along the gradient direction through each edge pixel (cubic-spline
   interpolation, ``profile_step_px`` spacing); its derivative is the gradient
   profile ``g(t)``; the parabola through ``ln g`` at the maximum and its two
   neighbours 1 px away is the log of a Gaussian, whose vertex is the edge:
   ``t* = t0 + (ln g- - ln g+) / (2 (ln g- - 2 ln g0 + ln g+))``.
4. **Curvature / outlier filtering**: a RANSAC ellipse through the sub-pixel
   points, a smooth radial-residual model (ellipse plus a low-order Fourier
   series in the polar angle, which absorbs lens distortion of the outline)
   fitted robustly to the inliers; points farther than ``max(k sigma, floor)``
   from it are outliers; the chains are re-traced from the inliers, short runs
   dropped, and each run of at least ``curvature_min_px`` pixels must bend like
   the outline (its fitted-circle curvature within ``curvature_tol`` of the
   ellipse's, and towards the sphere centre): a straight fixture edge that
   happens to touch the outline is rejected as a whole.  With ``camera`` these
   filters work on the points undistorted to ideal pixels, where a sphere's
   outline is an exact ellipse (in a strongly distorted corner the captured
   outline is egg-shaped, several px from any ellipse, and an ellipse band or
   RANSAC there keeps only part of it).  When the points kept still leave
   part of the outline unseen (more than 2 of 48 sectors: the detector's coarse
   ellipse missed the lit side of an egg-shaped outline by 10 px), the search
   is repeated once in a band around the whole outline predicted from the
   points seen (their tangent cone projected through the lens model).
5. **Bias correction** (``bias_correction="auto"``, the default, or ``"model"``): the
   maximum-gradient edge of a shaded, blurred sphere lies INSIDE the
   silhouette (the Lambertian shading falls toward the limb, so the blurred
   profile's steepest point moves inward; a curved edge blurred in 2-D moves
   inward by a further ``sigma^2 / (2 R)``); the centre image then moves outward
   by about ``2 delta rho tan(phi)``.  Two models remove it:

   a. *pooled*: all profiles, aligned on their Gaussian edge and normalised,
      are fitted with one profile ``[(1 - beta) + beta sqrt(w (2R - w)) / R] H(w)``
      (``w`` the depth inside the silhouette) convolved with a Gaussian PSF in
      closed form (parabolic cylinder functions); this gives the PSF width
      ``sigma`` and the silhouette's offset ``delta`` from the Gaussian edge,
      applied to every point;
   b. *shading-aware, per point* (when the sphere is at least ``10 sigma`` in
      radius, seen nearly all round, its inside obeys the model, and either
      ``focal_px`` is given or the radius is below ``max_radius_without_focal_px``):
      the inside is fitted with ``I = a + b max(0, n . l)`` (ambient + Lambert,
      light direction ``l`` free, the limb's normals leaning toward the camera
      by the sphere's angular radius ``atan(r / f)``); this predicts the
      unblurred profile across the limb in every direction (an oblique light
      leaves one side of the limb lit and the other dark, which a single pooled
      profile cannot describe); blurred by the PSF (36 direction sectors) it is
      fitted to every profile for its own silhouette position (level and gain
      free, vectorised Gauss-Newton).  With ``camera`` (recommended) the
      normals are exact in perspective: the sphere's tangent cone comes from
      the silhouette points undistorted (a conic there; refined once from the
      per-point positions), and each sample's normal is where its ray meets
      the sphere; the orthographic disc model without it is symmetric about
      the ellipse centre, which an off-axis sphere's limb is not (a first
      harmonic of ~0.01 px in the edge offsets, the same in the centre image).

   Every point then moves outward by its offset plus ``sigma^2 / (2 R_k)``
   (``R_k`` the outline's local radius of curvature).  The diagnostics keep the
   pooled ``delta`` (``offset_px``) and ``sigma`` (``blur_sigma_px``).
   Measured against the exact silhouette in ``benchmarks/bench_edges.py``.

   With ``"auto"`` (the default) the model is used only where this image's
   edges fit it: the pooled fit's misfit beyond the profiles' own scatter at
   most ``_MAX_MISFIT`` of the edge step and a blur inside the fit's range;
   elsewhere the paper's Gaussian edge is kept (a camera's strong sharpening,
   a profile the model has no term for).  Before all this, where the sphere is
   clipped at the image's top level, the points whose profile reaches it near
   the edge are dropped (a clipped profile's gradient peak and any model of it
   are biased).  :attr:`EdgeResult.model_report` says what was estimated and
   used.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from scipy import fft as sfft
from scipy import ndimage, optimize, special

from cmmvision.calibration.detect import (
    DetectFailure,
    SphereCandidate,
    _residuals_many,
    as_grey,
    find_sphere,
)

if TYPE_CHECKING:
    from cmmvision.camera import Camera

__all__ = ["EdgeOptions", "EdgeResult", "extract_edges"]


@dataclass(frozen=True)
class EdgeOptions:
    """Tuning of :func:`extract_edges` (defaults suit 30-300 px spheres).

    Attributes
    ----------
    band_px : float or None
        Half-width of the band around the approximate outline in which edges
        are searched, px; None: ``max(4, 0.05 r)`` with ``r`` the candidate's radius.
    max_normal_angle_deg : float
        Largest angle between an edge pixel's inward gradient and the outline's
        normal, deg.
    guard_px : float
        Points closer than this to a foreign edge pixel are dropped, px.
    min_chain_px : int
        Shortest chain of edge pixels kept (contour tracing), px.
    profile_half_px, profile_step_px : float
        Grey profiles along the gradient direction span ``+-profile_half_px``
        at ``profile_step_px`` spacing, px.
    outlier_sigma, outlier_floor_px : float
        Outliers are farther than ``max(outlier_sigma * sigma_robust,
        outlier_floor_px)`` from the smooth outline model, px.
    harmonics : int
        Order of the Fourier series of radial residuals (distortion of the outline).
    curvature_min_px : int
        Chains at least this long are checked for curvature, px.
    curvature_tol : float
        Allowed relative difference between a chain's curvature and the outline's.
    bias_correction : str
        ``"auto"`` (the default: the edge model where this image's edges fit it,
        else the paper's Gaussian edge; see :attr:`EdgeResult.model_report`),
        ``"model"`` (always fit the edge profile and move the points to the
        silhouette) or ``"none"`` (the paper's Gaussian-interpolated gradient
        maximum).
    per_point_model : bool
        With the edge model (``bias_correction`` "auto" or "model"): where it
        applies (see ``focal_px``), fit the shading-aware edge model to every
        profile (the silhouette position per point) rather than shifting all
        Gaussian edges by the pooled offset.
    profile_smoothing_px : float
        With the edge model: Gaussian smoothing (px) of the profiles
        before the gradient peak is located (the peak only aligns the profiles
        for the model fit, which measures its shift); 0: none.
    focal_px : float or None
        Focal length of the camera, px (``camera.fx``): gives the sphere's
        angular radius (the lean of the limb's normals toward the camera) to the
        shading model.  Recommended; without it the shading model is used only
        for spheres smaller than ``max_radius_without_focal_px`` (lean neglected)
        and larger ones get the pooled correction.
    camera : cmmvision.camera.Camera or None
        The camera (recommended; it implies ``focal_px``): makes the shading
        model exact in perspective.  The sphere's tangent cone is recovered
        from the outline ellipse (undistorted), and every sample's surface
        normal is that of its ray (through the lens model) meeting the sphere.
        Without it the normals are those of an orthographic sphere through the
        ellipse with the limb leaning by the angular radius, which is symmetric
        about the ellipse centre; an off-axis sphere's limb is not (its far side
        is stretched by the projection), which left a first harmonic of about
        0.01 px in the edge positions around the outline and the same error in
        the centre image (noise-free renders of the ``paper`` preset).
    max_radius_without_focal_px : float
        See ``focal_px``, px.
    min_points : int
        Fewer kept points than this make the result not ``ok``.
    """

    band_px: float | None = None
    max_normal_angle_deg: float = 30.0
    guard_px: float = 3.0
    min_chain_px: int = 5
    profile_half_px: float = 6.0
    profile_step_px: float = 0.5
    outlier_sigma: float = 3.5
    outlier_floor_px: float = 0.1
    harmonics: int = 6
    curvature_min_px: int = 12
    curvature_tol: float = 0.5
    bias_correction: str = "auto"
    per_point_model: bool = True
    profile_smoothing_px: float = 0.0
    focal_px: float | None = None
    camera: Camera | None = None
    max_radius_without_focal_px: float = 40.0
    min_points: int = 20

    def __post_init__(self) -> None:
        if self.bias_correction not in ("auto", "model", "none"):
            raise ValueError(
                "bias_correction must be 'auto', 'model' or 'none', got "
                f"{self.bias_correction!r}"
            )
        if self.band_px is not None and not self.band_px > 0:
            raise ValueError(f"band_px must be positive, got {self.band_px}")
        if not (self.profile_step_px > 0 and self.profile_half_px >= 3 * self.profile_step_px
                and self.profile_half_px >= 2.5):
            raise ValueError("need profile_step_px > 0 and profile_half_px >= 2.5 px")
        if self.focal_px is not None and not self.focal_px > 0:
            raise ValueError(f"focal_px must be positive, got {self.focal_px}")
        if self.camera is not None and not hasattr(self.camera, "undistort_points"):
            raise ValueError("camera must be a cmmvision.camera.Camera")
        if abs(1.0 / self.profile_step_px - round(1.0 / self.profile_step_px)) > 1e-9:
            raise ValueError("profile_step_px must divide 1 px (0.5, 0.25, ...)")


@dataclass(frozen=True)
class EdgeResult:
    """Sub-pixel edge points of one sphere image.

    Attributes
    ----------
    points_px : ndarray, shape (N, 2)
        Edge points in captured pixel coordinates (OpenCV convention), px.
        With the edge model they estimate the silhouette itself.
    normals : ndarray, shape (N, 2)
        Outward unit normals (from the grey-level gradient).
    weights : ndarray, shape (N,)
        Quality in [0, 1]: edge strength relative to the median, times a
        bisquare weight of the point's residual from the smooth outline.
    raw_count : int
        Canny edge pixels inside the band (before any filtering).
    kept_count : int
        ``N``.
    candidate : SphereCandidate or DetectFailure
        The approximate outline used (or why none was found).
    ok : bool
        True when ``N >= min_points``.
    reason : str
        Why the result is not ok ("" when it is).
    offset_px : float
        Outward shift applied to every Gaussian edge point by the bias
        correction (without the per-point curvature term), px; 0 without it.
    blur_sigma_px : float
        Width of the Gaussian PSF estimated from the profiles, px (NaN if unknown).
    counts : dict
        Points after each stage: ``band``, ``chains``, ``subpixel``, ``guard``,
        ``ransac``, ``curvature``.
    residual_rms_px : float
        RMS distance of the kept points from the smooth outline model, px.
    model_report : dict
        This image's formation as the edge step estimated it, and the estimator
        used (calibration.json's ``edge_model``): ``edge`` (``"model"``,
        ``"gaussian"``, or ``"gaussian (edge model did not fit)"``: the
        fallback), ``blur_sigma_px`` (the PSF width fitted to the pooled
        profiles), ``limb_darkening`` (0: a flat disc .. 1: a Lambertian limb),
        ``contrast`` (the edge step, fraction of full scale), ``profile_misfit``
        (the model's RMS misfit to the pooled profile beyond their scatter,
        fraction of the edge step; the model is used up to 0.08),
        ``shading_model`` (the per-point shading model applied), ``offset_px``
        (the pooled outward shift applied), and, when part of the sphere is
        clipped at the image's top level, ``saturated_fraction`` (the share of
        edge points whose profile reached it; they are dropped).
    """

    points_px: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    raw_count: int
    kept_count: int
    candidate: SphereCandidate | DetectFailure
    ok: bool
    reason: str = ""
    offset_px: float = 0.0
    blur_sigma_px: float = float("nan")
    counts: dict[str, int] = field(default_factory=dict)
    residual_rms_px: float = float("nan")
    model_report: dict[str, Any] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return self.ok

    def edges_undistorted(self, camera: Camera) -> np.ndarray:
        """The edge points undistorted to IDEAL pixels of ``camera`` (tight Newton).

        Parameters
        ----------
        camera : cmmvision.camera.Camera

        Returns
        -------
        ndarray, shape (N, 2)
            ``camera.undistort_to_ideal_px(points_px)``, px; for normalized
            coordinates call ``camera.undistort_points(points_px)``.
        """
        if len(self.points_px) == 0:
            return np.zeros((0, 2))
        return np.asarray(camera.undistort_to_ideal_px(self.points_px))


def _failed(reason: str, candidate: SphereCandidate | DetectFailure, raw: int = 0,
            counts: dict[str, int] | None = None) -> EdgeResult:
    z = np.zeros((0, 2))
    return EdgeResult(z, z.copy(), np.zeros(0), raw, 0, candidate, False, reason,
                      counts=counts or {})


# ----------------------------------------------------------------------------- helpers
def _ellipse_frame(p: np.ndarray, c: np.ndarray, ang: float) -> tuple[np.ndarray, np.ndarray]:
    d = p - c
    cs, sn = np.cos(ang), np.sin(ang)
    return cs * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + cs * d[:, 1]


def _radial_residual(p: np.ndarray, c: np.ndarray, ax: np.ndarray, ang: float) -> np.ndarray:
    x, y = _ellipse_frame(p, c, ang)
    rho = np.sqrt((x / ax[0]) ** 2 + (y / ax[1]) ** 2)
    return np.asarray(np.hypot(x, y) * (1.0 - 1.0 / np.maximum(rho, 1e-12)))


def _curvature_radius(p: np.ndarray, c: np.ndarray, ax: np.ndarray, ang: float) -> np.ndarray:
    """Radius of curvature of the ellipse at the points' polar parameters, px."""
    x, y = _ellipse_frame(p, c, ang)
    t = np.arctan2(y / ax[1], x / ax[0])
    a, b = ax
    return np.asarray(((a * np.sin(t)) ** 2 + (b * np.cos(t)) ** 2) ** 1.5 / (a * b))


def _ellipse_from_box(box: Any) -> tuple[np.ndarray, np.ndarray, float]:
    (cx, cy), (w, h), deg = box
    a, b, t = w / 2.0, h / 2.0, np.deg2rad(deg)
    if b > a:
        a, b, t = b, a, t + np.pi / 2
    return np.array([cx, cy]), np.array([a, b]), float(t)


def _ransac_ellipse(p: np.ndarray, tol: float, rng: np.random.Generator,
                    n_hyp: int = 64) -> np.ndarray:
    """Inlier mask of the best ellipse through points (N, 2) (6-point hypotheses).

    Hypotheses are scored on at most 300 of the points (all hypotheses at once).
    """
    n = len(p)
    p32 = p.astype(np.float32)
    idx = rng.integers(0, n, size=(n_hyp, 6))
    probe = p if n <= 300 else p[np.linspace(0, n - 1, 300).astype(np.int64)]
    prm: list[list[float]] = []
    for k, row in enumerate(idx):
        try:
            c, ax, t = _ellipse_from_box(cv2.fitEllipse(p32[row]))
        except cv2.error:
            continue
        if np.all(np.isfinite(ax)) and ax[1] > 1.0 and ax[0] < 4 * ax[1]:
            prm.append([c[0], c[1], ax[0], ax[1], t])
        if k % 8 == 7 and prm:  # stop early once one ellipse explains nearly every point
            sc = (_residuals_many(probe, np.asarray(prm)) < tol).sum(axis=1)
            if sc.max() >= 0.95 * len(probe):
                break
    if not prm:
        return np.zeros(n, dtype=bool)
    prm_arr = np.asarray(prm)
    score = (_residuals_many(probe, prm_arr) < tol).sum(axis=1)
    best = prm_arr[int(np.argmax(score))]
    return np.asarray(np.abs(_radial_residual(p, best[:2], best[2:4], float(best[4]))) < tol)


def _fourier_design(phi: np.ndarray, order: int) -> np.ndarray:
    """Columns ``1, cos(k phi), sin(k phi)`` for k = 1..order, shape (N, 2 order + 1).

    The harmonics by the angle-addition recurrence (one cos and one sin per point).
    """
    out = np.empty((len(phi), 2 * order + 1))
    out[:, 0] = 1.0
    if order == 0:
        return out
    c1, s1 = np.cos(phi), np.sin(phi)
    out[:, 1], out[:, 2] = c1, s1
    for k in range(2, order + 1):
        ck, sk = out[:, 2 * k - 3], out[:, 2 * k - 2]
        out[:, 2 * k - 1] = ck * c1 - sk * s1
        out[:, 2 * k] = sk * c1 + ck * s1
    return out


def _fourier_fit(values: np.ndarray, phi: np.ndarray, order: int,
                 mask: np.ndarray) -> tuple[np.ndarray, int, float]:
    """Huber-IRLS Fourier series in the angle ``phi`` fitted to ``values[mask]``.

    Each reweighted least-squares step solves the normal equations
    ``D^T W D c = D^T W r`` (a small, well-conditioned system: the harmonics are
    nearly orthogonal over the outline; SVD least squares if it is singular).

    Returns
    -------
    coef : ndarray
    order : int
        The order used (lowered when there are few points).
    sigma : float
        Robust (MAD) scale of the fit's residuals.
    """
    order = max(0, min(order, (int(mask.sum()) - 1) // 6))
    design = _fourier_design(phi[mask], order)
    r = values[mask]
    w = np.ones(len(r))
    coef = np.zeros(design.shape[1])
    sigma = 1.0
    for _ in range(4):
        dw = design * w[:, None]
        try:
            coef = np.linalg.solve(dw.T @ design, dw.T @ r)
        except np.linalg.LinAlgError:
            sw = np.sqrt(w)
            coef = np.linalg.lstsq(design * sw[:, None], r * sw, rcond=None)[0]
        e = r - design @ coef
        sigma = 1.4826 * float(np.median(np.abs(e))) + 1e-6
        w = np.minimum(1.0, 1.5 * sigma / np.maximum(np.abs(e), 1e-12))
    return coef, order, sigma


def _smooth_residual(res: np.ndarray, phi: np.ndarray, order: int,
                     mask: np.ndarray) -> tuple[np.ndarray, float]:
    """Robust Fourier model of residuals vs angle fitted on ``mask``: (model at all, sigma)."""
    coef, order, sigma = _fourier_fit(res, phi, order, mask)
    return _fourier_design(phi, order) @ coef, sigma


def _chains(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """8-connected chains of a binary mask: (labels image, pixel count per label)."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    return labels, stats[:, cv2.CC_STAT_AREA]


def _interp_rows(prof: np.ndarray, t: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Linear interpolation of each row of ``prof`` (on the uniform grid ``t``) at ``at``."""
    x = (at - t[0]) / (t[1] - t[0])
    i = np.clip(np.floor(x).astype(np.int64), 0, len(t) - 2)
    f = np.clip(x - i, 0.0, 1.0)
    rows = np.arange(len(prof))
    return np.asarray(prof[rows, i] * (1 - f) + prof[rows, i + 1] * f)


#: Largest RMS misfit of the pooled edge-profile model (fraction of the edge step) for
#: which the model's correction is used; above it the plain Gaussian edge is kept.
_MAX_MISFIT = 0.08


def _saturation_level(roi: np.ndarray) -> float | None:
    """The grey level at which the region is clipped, or None (not saturated).

    Saturated when at least 0.2 % of the region's pixels (and 20) share its
    maximum and the maximum is the top of the value range seen (a clipped
    highlight is a plateau at one level, an unclipped one is not).
    """
    top = float(roi.max())
    n_top = int(np.count_nonzero(roi >= top - 1e-6))
    if n_top >= max(20, 0.002 * roi.size):
        return top
    return None


def _quick_blur(prof: np.ndarray, t: np.ndarray, tpk: np.ndarray) -> float:
    """Rough PSF width (px) from the 25-75 % rise of the median profile about the edges."""
    grid = np.arange(-4.0, 4.01, 0.25)
    med = np.median(_interp_rows_many(prof, t, tpk[:, None] + grid[None, :]), axis=0)
    lo, hi = med[-1], med[0]
    if not hi > lo:
        return 1.0
    yn = (med - lo) / (hi - lo)
    u25 = float(np.interp(0.25, yn[::-1], grid[::-1]))
    u75 = float(np.interp(0.75, yn[::-1], grid[::-1]))
    return float(np.clip(abs(u25 - u75) / 1.349, 0.3, 4.0))


def _interp_rows_many(prof: np.ndarray, t: np.ndarray, at: np.ndarray) -> np.ndarray:
    """:func:`_interp_rows` at several positions per row, ``at`` shape (N, M)."""
    x = (at - t[0]) / (t[1] - t[0])
    i = np.clip(np.floor(x).astype(np.int64), 0, len(t) - 2)
    f = np.clip(x - i, 0.0, 1.0)
    rows = np.arange(len(prof))[:, None]
    return np.asarray(prof[rows, i] * (1 - f) + prof[rows, i + 1] * f)


_POWER_X0, _POWER_X1, _POWER_DX = -9.0, 14.0, 0.004
_POWER_TABLES: dict[float, np.ndarray] = {}


def _blurred_power_exact(nu: float, x: np.ndarray) -> np.ndarray:
    """``F_nu(x) = integral_0^inf w^nu phi(x - w) dw`` (phi the unit Gaussian).

    The unit-Gaussian blur of the ramp ``max(0, w)^nu`` at depth ``x``, in
    closed form through the parabolic cylinder function:
    ``Gamma(nu + 1) / sqrt(2 pi) exp(-x^2 / 4) D_{-nu-1}(-x)``; ``F_0`` is the
    normal CDF.
    """
    xc = np.clip(x, _POWER_X0, _POWER_X1)
    d, _ = special.pbdv(-nu - 1.0, -xc)
    return np.asarray(special.gamma(nu + 1.0) / np.sqrt(2 * np.pi) * np.exp(-xc * xc / 4) * d)


def _blurred_power(nu: float, x: np.ndarray) -> np.ndarray:
    """:func:`_blurred_power_exact` from a table (linear interpolation, error < 1e-6)."""
    table = _POWER_TABLES.get(nu)
    if table is None:
        grid = np.arange(_POWER_X0, _POWER_X1 + _POWER_DX / 2, _POWER_DX)
        table = _blurred_power_exact(nu, grid)
        _POWER_TABLES[nu] = table
    pos = (np.clip(x, _POWER_X0, _POWER_X1 - 1e-9) - _POWER_X0) / _POWER_DX
    i = pos.astype(np.int64)
    f = pos - i
    return np.asarray(table[i] * (1.0 - f) + table[i + 1] * f)


@dataclass(frozen=True)
class _Shading:
    """Lambertian + ambient model of the sphere's inside: ``I = a + b max(0, n . l)``.

    ``n`` is the surface normal in the sphere's local view frame (x, y along the
    image axes, z away from the camera) of the orthographic sphere through the
    outline ellipse, ``l`` the unit direction toward the light (``(0, 0, -1)``:
    a light at the camera).
    """

    a: float
    b: float
    light: np.ndarray
    limb_tilt_rad: float = 0.0
    sphere: _PerspectiveSphere | None = None


def _cos_polar(rho: np.ndarray, tilt: float) -> np.ndarray:
    """Cosine of the angle between the surface normal and the central view ray.

    For a sphere of angular radius ``tilt`` seen in perspective, the point
    imaged at normalised radius ``rho`` (1 on the outline) has
    ``cos(alpha) = k rho^2 + sqrt((1 - rho^2) (1 - k^2 rho^2))`` with
    ``k = sin(tilt)`` (exact for the ray at ``sin(theta) = k rho``); ``k = 0`` is
    the orthographic ``sqrt(1 - rho^2)``; on the outline ``cos(alpha) = k``: the
    limb's normals lean toward the camera.
    """
    k = np.sin(tilt)
    r2 = np.clip(rho * rho, 0.0, 1.0)
    return np.asarray(k * r2 + np.sqrt((1.0 - r2) * (1.0 - k * k * r2)))


def _disc_normals(xn: np.ndarray, yn: np.ndarray, ang: float, tilt: float = 0.0) -> np.ndarray:
    """Unit normals (N, 3) at normalised ellipse coordinates (see :func:`_cos_polar`)."""
    cs, sn = np.cos(ang), np.sin(ang)
    rho = np.hypot(xn, yn)
    ca = _cos_polar(rho, tilt)
    sa = np.sqrt(np.clip(1.0 - ca * ca, 0.0, 1.0))
    scale = np.where(rho > 0, sa / np.maximum(rho, 1e-12), 0.0)
    nx = scale * (cs * xn - sn * yn)
    ny = scale * (sn * xn + cs * yn)
    return np.stack([nx, ny, -ca], axis=1)


@dataclass(frozen=True)
class _PerspectiveSphere:
    """The sphere of unit radius whose tangent cone projects to an outline ellipse.

    ``centre`` is the sphere centre in the camera frame (distance ``1 / sin(rho)``,
    ``rho`` the cone's half angle); ``camera`` (a :class:`cmmvision.camera.Camera`)
    turns captured pixels into rays (tightly converged undistortion).  The
    outline points, undistorted to normalised coordinates (where a partial arc
    too is an exact conic), are fitted with a conic ``M`` (the cone
    ``x^T M x = 0``); for a circular cone
    ``cos^2(rho) I - a a^T`` its eigenvalues are ``cos^2(rho)`` (twice) and
    ``-sin^2(rho)`` (the axis ``a``), so ``tan^2(rho) = -mu / lambda``.
    """

    centre: np.ndarray
    camera: Any

    @classmethod
    def from_points(cls, pts_px: np.ndarray, camera: Any) -> _PerspectiveSphere | None:
        """From outline points in captured pixels (undistorted, the outline is a conic)."""
        from cmmvision.calibration.conics import direct_conic_fit

        xy = np.asarray(camera.undistort_points(pts_px, start="opencv"))
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        if len(xy) < 6:
            return None
        q = direct_conic_fit(xy)
        if not isinstance(q, np.ndarray):
            return None
        cone = np.array([[q[0], q[1] / 2, q[3] / 2], [q[1] / 2, q[2], q[4] / 2],
                         [q[3] / 2, q[4] / 2, q[5]]])
        w, v = np.linalg.eigh(cone)
        signs = np.sign(w)
        odd = [i for i in range(3) if np.sum(signs == signs[i]) == 1]
        if len(odd) != 1:
            return None
        i = odd[0]
        lam = float(np.mean(np.delete(w, i)))
        tan2 = -float(w[i]) / lam
        if not tan2 > 0:
            return None
        a = v[:, i] * (1.0 if v[2, i] > 0 else -1.0)
        sin_rho = float(np.sqrt(tan2 / (1.0 + tan2)))
        return cls(a / sin_rho, camera)

    def rays(self, pts_px: np.ndarray) -> np.ndarray:
        xy = np.asarray(self.camera.undistort_points(pts_px))
        return self._unit(xy)

    @staticmethod
    def _unit(xy: np.ndarray) -> np.ndarray:
        d = np.column_stack([xy, np.ones(len(xy))])
        return np.asarray(d / np.linalg.norm(d, axis=1, keepdims=True))

    def discriminant(self, pts_px: np.ndarray) -> np.ndarray:
        """``(d . C)^2 - |C|^2 + 1``: positive for rays meeting the sphere."""
        return self._disc(self.rays(pts_px))

    def _disc(self, d: np.ndarray) -> np.ndarray:
        b = d @ self.centre
        return np.asarray(b * b - float(self.centre @ self.centre) + 1.0)

    def _normals_of_rays(self, d: np.ndarray) -> np.ndarray:
        b = d @ self.centre
        disc = np.clip(b * b - float(self.centre @ self.centre) + 1.0, 0.0, None)
        t = b - np.sqrt(disc)
        n = t[:, None] * d - self.centre[None, :]
        return np.asarray(n / np.linalg.norm(n, axis=1, keepdims=True))

    def normals(self, pts_px: np.ndarray) -> np.ndarray:
        """Unit surface normals (N, 3) where the rays through ``pts_px`` first meet the sphere.

        Camera frame (x, y along the image axes, z away from the camera); rays that
        miss are clamped to the limb (the tangent point).
        """
        return self._normals_of_rays(self.rays(pts_px))

    def limb_lambert(self, lines: _LimbLines, w: np.ndarray, light: np.ndarray) -> np.ndarray:
        """``n . l`` at depths ``w`` (px, 0..12) inside this sphere's silhouette, (K, len(w)).

        Along the line ``k`` of ``lines`` (through ``base[k]`` in the outward image
        direction ``dirs[k]``) the silhouette is where the ray becomes tangent (the
        discriminant's root, found on the lines' 161 samples and interpolated
        linearly); depth ``w`` is measured from it.  With the unit ray ``d`` at depth
        ``w``, ``b = d . C`` and ``t = b - sqrt(b^2 - |C|^2 + 1)`` (clamped to the limb
        for a ray that misses), the normal is ``n = (t d - C) / |t d - C|`` with
        ``|t d - C|^2 = t^2 - 2 t b + |C|^2``, so ``n . l`` needs no 3-vector per ray.
        """
        k = len(lines.dirs)
        s = lines.s
        disc = self._disc(lines.rays_s).reshape(k, len(s))
        out = disc <= 0
        j = np.where(out.any(axis=1), np.argmax(out, axis=1), len(s) - 1)
        jm = np.maximum(j - 1, 0)
        rows = np.arange(k)
        d0, d1 = disc[rows, jm], disc[rows, j]
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(d0 != d1, d0 / (d0 - d1), 1.0)
        s0 = np.where(j == 0, s[0], s[jm] + (s[j] - s[jm]) * frac)
        # unique depths only (the table clips w at 0 outside the silhouette)
        wu, inv = _unique_depths(w)
        x, y = lines.line_xy(s0[:, None] - wu[None, :])
        cx, cy, cz = (float(v) for v in self.centre)
        c2 = cx * cx + cy * cy + cz * cz
        inv_n = 1.0 / np.sqrt(x * x + y * y + 1.0)
        b = (x * cx + y * cy + cz) * inv_n
        t = b - np.sqrt(np.clip(b * b - c2 + 1.0, 0.0, None))
        dl = (x * float(light[0]) + y * float(light[1]) + float(light[2])) * inv_n
        cl = float(self.centre @ light)
        lam = (t * dl - cl) / np.sqrt(np.maximum(t * t - 2.0 * t * b + c2, 1e-300))
        return np.asarray(lam[:, inv.reshape(-1)])


_UNIQUE_DEPTHS: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}


def _unique_depths(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(w, return_inverse=True)``, kept for the depths asked again (the table's)."""
    key = w.tobytes()
    if key not in _UNIQUE_DEPTHS:
        if len(_UNIQUE_DEPTHS) > 8:
            _UNIQUE_DEPTHS.clear()
        _UNIQUE_DEPTHS[key] = np.unique(w, return_inverse=True)
    return _UNIQUE_DEPTHS[key]


class _LimbLines:
    """The lines across the limb of :meth:`_PerspectiveSphere.limb_lambert`, per image.

    Line ``k`` runs through ``base[k]`` (captured px) in the outward image
    direction ``dirs[k]``; it is undistorted exactly every 1 px from 16 px inside
    to 6 px outside and interpolated linearly in between (the lens model is
    smooth: errors far below 1e-6 px).  The unit rays of its 161 samples
    ``s = -4 .. 4`` px (where the silhouette is searched) are kept too: none of
    this depends on the sphere, so the two passes of the shading model share it.
    """

    def __init__(self, base: np.ndarray, dirs: np.ndarray, camera: Any) -> None:
        self.dirs = dirs
        k = len(base)
        u = np.column_stack([np.cos(dirs), np.sin(dirs)])
        self.knots = np.arange(-16.0, 6.0 + 0.5, 1.0)
        kp = base[:, None, :] + self.knots[None, :, None] * u[:, None, :]
        xy_k = np.asarray(camera.undistort_points(kp.reshape(-1, 2), start="opencv")).reshape(
            k, len(self.knots), 2)
        # per knot interval: (x, dx, y, dy), one gather per lookup
        nk = len(self.knots)
        seg = np.zeros((k, nk, 4))
        seg[:, :, 0], seg[:, :, 2] = xy_k[..., 0], xy_k[..., 1]
        seg[:, :-1, 1] = np.diff(xy_k[..., 0], axis=1)
        seg[:, :-1, 3] = np.diff(xy_k[..., 1], axis=1)
        self.seg = seg.reshape(-1, 4)
        self.s = np.linspace(-4.0, 4.0, 161)
        xs, ys = self.line_xy(np.broadcast_to(self.s, (k, len(self.s))))
        self.rays_s = _PerspectiveSphere._unit(np.column_stack([xs.ravel(), ys.ravel()]))

    def line_xy(self, sv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised coordinates (x, y) at line positions ``sv`` (K, M), linear interpolation."""
        nk = len(self.knots)
        pos = np.clip(sv - self.knots[0], 0.0, nk - 1.000001)
        i = pos.astype(np.int64)
        f = pos - i
        i += (np.arange(len(self.dirs)) * nk)[:, None]
        g = self.seg[i]
        return g[..., 0] + f * g[..., 1], g[..., 2] + f * g[..., 3]


@dataclass(frozen=True)
class _ShadingSamples:
    """The grey levels inside the outline that :func:`_fit_shading` fits (one image).

    A polar grid (normalised radius 0.1 to ``rho_max``, kept 3 PSF widths inside
    the outline so the blur of the steep limb does not enter) in the directions
    where the outline is seen; ``xn, yn`` normalised ellipse coordinates, ``vals``
    the grey levels (cubic spline), ``spread`` their 5-95 % range, ``rays`` the
    unit viewing rays of the samples (with a camera: the exact perspective normals
    of every sphere the passes try are then cheap), ``ax`` the outline's semi-axes
    (px) and ``blur_px`` the PSF width.
    """

    xn: np.ndarray
    yn: np.ndarray
    vals: np.ndarray
    spread: float
    ang: float
    rays: np.ndarray | None
    blur_px: float = 0.0
    ax: np.ndarray = field(default_factory=lambda: np.ones(2))

    @classmethod
    def take(cls, coeffs: np.ndarray, origin: np.ndarray, c: np.ndarray, ax: np.ndarray,
             ang: float, seen_dirs: np.ndarray, rho_max: float = 0.85,
             camera: Any = None, blur_px: float = 0.0) -> _ShadingSamples | None:
        """Sample the inside; None when the outline is seen in fewer than 12 of 48 directions.

        With ``camera`` and ``blur_px > 0`` the rays are those of the 5-point stencil
        (the sample, then 1 px right, left, down, up), shape (5 N, 3).
        """
        rho = np.linspace(0.1, max(0.3, min(0.85, rho_max)), 10)
        psi = (np.arange(48) + 0.5) * (2 * np.pi / 48)
        psi = psi[seen_dirs]
        if len(psi) < 12:
            return None
        rr, pp = np.meshgrid(rho, psi)
        xn, yn = (rr * np.cos(pp)).ravel(), (rr * np.sin(pp)).ravel()
        cs, sn = np.cos(ang), np.sin(ang)
        px = c[0] + cs * ax[0] * xn - sn * ax[1] * yn - origin[0]
        py = c[1] + sn * ax[0] * xn + cs * ax[1] * yn - origin[1]
        vals = ndimage.map_coordinates(coeffs, [py, px], order=3, mode="nearest",
                                       prefilter=False)
        spread = float(np.percentile(vals, 95) - np.percentile(vals, 5)) + 1e-6
        rays = None
        if camera is not None:
            q = np.column_stack([px + origin[0], py + origin[1]])
            if blur_px > 0:
                steps = np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
                q = (q[None, :, :] + steps[:, None, :]).reshape(-1, 2)
            # (Newton from OpenCV's quick undistortion: the same tight result, fewer steps)
            xy = np.asarray(camera.undistort_points(q, start="opencv"))
            rays = _PerspectiveSphere._unit(xy)
        return cls(xn, yn, vals, spread, float(ang), rays, float(blur_px),
                   np.asarray(ax, dtype=np.float64))


def _fit_shading(samples: _ShadingSamples, tilt_rad: float | None = None,
                 sphere: _PerspectiveSphere | None = None) -> _Shading | None:
    """Fit :class:`_Shading` to the grey levels inside the outline (``samples``).

    ``tilt_rad`` (the sphere's angular radius) fixes the limb tilt; None fits it.
    ``sphere``: the exact perspective normals of every sample instead (the tilt
    is then unused; needs ``samples.rays``).  With ``samples.blur_px``, the
    image's PSF width (px), and ``sphere`` (or a known ``tilt_rad``: the disc's
    normals): the samples are blurred shading, and a Gaussian blur
    of ``sigma`` adds ``sigma^2 / 2`` times the image Laplacian to a smooth field,
    so the model's normals are ``n + sigma^2 / 2 * lap(n)`` (the shading is linear
    in ``n`` where lit; the Laplacian by central differences 1 px apart, from the
    rays of the 5-point stencil).  Without it the shading falls faster toward the
    limb than the model (for a 46 px sphere at a 0.75 px PSF the fit's ambient
    came out 0.01 low, which moved the modelled edge outward by 0.05 px where the
    limb is dark).

    The samples (:class:`_ShadingSamples`) lie where the outline is seen, so an
    occluder is mostly avoided; a linear start (no clipping), then
    Levenberg-Marquardt with the analytic Jacobian, trimmed twice at 3 robust
    sigma (an occluder, clutter, a highlight).
    """
    xn, yn, vals, ang = samples.xn, samples.yn, samples.vals, samples.ang
    cs, sn = np.cos(ang), np.sin(ang)
    normals = _disc_normals(xn, yn, ang)
    exact_n = None
    if sphere is not None and samples.rays is not None:
        if samples.blur_px > 0:
            n5 = sphere._normals_of_rays(samples.rays).reshape(5, len(vals), 3)
            exact_n = n5[0] + 0.5 * samples.blur_px ** 2 * (n5[1:].sum(axis=0) - 4.0 * n5[0])
        else:
            exact_n = sphere._normals_of_rays(samples.rays)
        normals = exact_n
    elif samples.blur_px > 0 and tilt_rad is not None:
        # the same blur term for the orthographic disc's normals (the limb leaning by
        # the known tilt), from the samples' image offsets moved by 1 px
        ax, blur_px = samples.ax, samples.blur_px
        big_x = cs * ax[0] * xn - sn * ax[1] * yn
        big_y = sn * ax[0] * xn + cs * ax[1] * yn
        nd = [_disc_normals((cs * (big_x + dx) + sn * (big_y + dy)) / ax[0],
                            (-sn * (big_x + dx) + cs * (big_y + dy)) / ax[1], ang, float(tilt_rad))
              for dx, dy in ((0.0, 0.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))]
        exact_n = nd[0] + 0.5 * blur_px ** 2 * (nd[1] + nd[2] + nd[3] + nd[4] - 4.0 * nd[0])
        normals = exact_n
    design = np.column_stack([np.ones(len(vals)), normals])
    sol = np.linalg.lstsq(design, vals, rcond=None)[0]
    m = sol[1:]
    if not np.linalg.norm(m) > 0:
        return None
    l0 = m / np.linalg.norm(m)
    spread = samples.spread

    use = np.ones(len(vals), dtype=bool)

    fit_tilt = tilt_rad is None and exact_n is None

    def unpack(q: np.ndarray) -> tuple[float, float, np.ndarray, float]:
        th, ph = q[2], q[3]
        light = np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)])
        if fit_tilt:
            tilt = 0.6 / (1.0 + np.exp(-np.clip(q[4], -30.0, 30.0)))
        else:
            tilt = float(tilt_rad or 0.0)
        return float(q[0]), float(q[1]), light, float(tilt)

    # per-sample constants: squared normalised radius and the image direction
    r2_all = xn * xn + yn * yn
    rn = np.sqrt(np.maximum(r2_all, 1e-24))
    dx_all = (cs * xn - sn * yn) / rn
    dy_all = (sn * xn + cs * yn) / rn
    if exact_n is not None:
        # exact normals: write n = (sa dxu, sa dyu, -ca) with the sample's own values
        sa_all = np.hypot(exact_n[:, 0], exact_n[:, 1])
        ca_all = -exact_n[:, 2]
        dx_all = np.where(sa_all > 0, exact_n[:, 0] / np.maximum(sa_all, 1e-300), 0.0)
        dy_all = np.where(sa_all > 0, exact_n[:, 1] / np.maximum(sa_all, 1e-300), 0.0)

    # the samples in use (refreshed after each trim)
    cur: dict[str, np.ndarray] = {}
    last: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def select() -> None:
        last.clear()
        cur.update(r2=r2_all[use], dxu=dx_all[use], dyu=dy_all[use], vals=vals[use])
        if exact_n is not None:
            cur.update(sa=sa_all[use], ca=ca_all[use])

    select()

    def model(q: np.ndarray, want_jac: bool) -> tuple[np.ndarray, np.ndarray | None]:
        a_q, b_q, light, tilt = unpack(q)
        r2, dxu, dyu = cur["r2"], cur["dxu"], cur["dyu"]
        if exact_n is not None:
            sa, ca = cur["sa"], cur["ca"]
            root = np.ones_like(sa)
            k = 0.0
        else:
            k = np.sin(tilt)
            root = np.sqrt((1.0 - r2) * (1.0 - k * k * r2))
            ca = k * r2 + root
            sa = np.sqrt(np.clip(1.0 - ca * ca, 0.0, 1.0))
        lam = sa * (dxu * light[0] + dyu * light[1]) - ca * light[2]
        lit = lam > 0
        f = (a_q + b_q * np.where(lit, lam, 0.0) - cur["vals"]) / spread
        if not want_jac:
            return f, None
        th, ph = q[2], q[3]
        dl_th = np.array([np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), np.sin(th)])
        dl_ph = np.array([-np.sin(th) * np.sin(ph), np.sin(th) * np.cos(ph), 0.0])
        gb = b_q * lit / spread
        cols = [np.ones_like(f) / spread, np.where(lit, lam, 0.0) / spread,
                gb * (sa * (dxu * dl_th[0] + dyu * dl_th[1]) - ca * dl_th[2]),
                gb * (sa * (dxu * dl_ph[0] + dyu * dl_ph[1]))]
        if fit_tilt:
            sig = 1.0 / (1.0 + np.exp(-np.clip(q[4], -30, 30)))
            dk_dz = np.cos(tilt) * 0.6 * sig * (1.0 - sig)
            dca = r2 - k * r2 * (1.0 - r2) / np.maximum(root, 1e-12)
            dsa = -ca / np.maximum(sa, 1e-12) * dca
            dlam = dsa * (dxu * light[0] + dyu * light[1]) - dca * light[2]
            cols.append(gb * dlam * dk_dz)
        return f, np.stack(cols, axis=1)

    # the solver asks for the residuals, then the Jacobian at the same point: both
    # from one evaluation (forgotten when the samples in use change, see select)

    def both(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = q.tobytes()
        if key not in last:
            f, j = model(q, True)
            assert j is not None
            last.clear()
            last[key] = (f, j)
        return last[key]

    def fun(q: np.ndarray) -> np.ndarray:
        return both(q)[0].copy()

    def jac(q: np.ndarray) -> np.ndarray:
        return both(q)[1].copy()

    th0 = float(np.arccos(np.clip(-l0[2], -1.0, 1.0)))
    ph0 = float(np.arctan2(l0[1], l0[0]))
    q0 = np.array([sol[0], float(np.linalg.norm(m)), th0, ph0] + ([-2.3] if fit_tilt else []))
    # Levenberg-Marquardt (MINPACK), then twice: trim what the model cannot explain
    # (an occluder, clutter, a highlight: beyond 3 robust sigma) and refit
    try:
        res = optimize.least_squares(fun, q0, jac=jac, method="lm", max_nfev=100)
        for _ in range(2):
            e = np.abs(fun(res.x))
            keep = e < max(3.0 * 1.4826 * float(np.median(e)), 0.005)
            if keep.all() or keep.sum() < 40:
                break
            use[np.nonzero(use)[0][~keep]] = False
            select()
            res = optimize.least_squares(fun, res.x, jac=jac, method="lm", max_nfev=100)
    except ValueError:
        return None
    a_, b_, light, tilt = unpack(res.x)
    if not b_ > 0 or not -light[2] > -1.0:
        return None
    # trust the model only where it explains the inside well
    e = fun(res.x) * spread
    v = vals[use]
    if float(np.sum(e ** 2)) > 0.05 * float(np.sum((v - v.mean()) ** 2)):
        return None
    return _Shading(float(a_), float(b_), light, float(tilt), sphere)


_TAB_U0, _TAB_DU, _TAB_N = -10.0, 0.02, 1001


def _profile_tables(shade: _Shading, background: float, sigma: float,
                    radii: np.ndarray, dirs: np.ndarray,
                    lines: _LimbLines | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Blurred edge profiles ``P_k(u)`` (u outward from the silhouette, px) per direction.

    For each sector ``k`` (outward image direction ``dirs[k]``, rad; the outline's
    radius ``radii[k]`` px) the inside is ``shade`` along the depth ``w``
    (normalised radius ``1 - w / R_k``) minus ``background``, the outside 0;
    convolved with the Gaussian PSF.  Returns the table (K, _TAB_N) on the grid
    ``_TAB_U0 + i _TAB_DU`` and its derivative in u.  With ``shade.sphere`` (exact
    perspective normals) the sector's profile is that of ``lines`` (the line across
    the limb through the outline point whose outward normal is ``dirs[k]``).
    """
    u = _TAB_U0 + _TAB_DU * np.arange(_TAB_N)
    if shade.sphere is not None and lines is not None:
        lam = shade.sphere.limb_lambert(lines, np.clip(-u, 0.0, None), shade.light)
    else:
        w = np.clip(-u[None, :], 0.0, None)
        rho = np.clip(1.0 - w / radii[:, None], 0.0, 1.0)
        lxy = shade.light[0] * np.cos(dirs) + shade.light[1] * np.sin(dirs)
        cos_a = _cos_polar(rho, shade.limb_tilt_rad)
        lam = (lxy[:, None] * np.sqrt(np.clip(1.0 - cos_a ** 2, 0.0, 1.0))
               + (-shade.light[2]) * cos_a)
    f = np.where(u[None, :] <= 0, shade.a + shade.b * np.maximum(lam, 0.0) - background, 0.0)
    # the step sits on the node u = 0: half weight there keeps it centred
    i0 = int(round(-_TAB_U0 / _TAB_DU))
    f[:, i0] *= 0.5
    half = int(np.ceil(5.0 * sigma / _TAB_DU))
    xk = np.arange(-half, half + 1) * _TAB_DU
    kernel = np.exp(-0.5 * (xk / sigma) ** 2)
    kernel /= kernel.sum()
    # the profile continued by its end values (``half`` samples each side), blurred:
    # the 'valid' part of the linear convolution, by real FFTs.  Outside (u > 0) the
    # profile and its continuation are 0, so only the part up to u = 0 is transformed
    # (the convolution is 0 past its support)
    padded = np.concatenate([np.repeat(f[:, :1], half, axis=1), f[:, :i0 + 1]], axis=1)
    n_full = padded.shape[1] + len(kernel) - 1
    nfft = sfft.next_fast_len(n_full, real=True)
    spec = sfft.rfft(padded, nfft, axis=1) * sfft.rfft(kernel, nfft)[None, :]
    full = sfft.irfft(spec, nfft, axis=1)
    tab = np.zeros((len(f), _TAB_N))
    m = min(_TAB_N, n_full - (len(kernel) - 1))
    tab[:, :m] = full[:, len(kernel) - 1: len(kernel) - 1 + m]
    dtab = np.asarray(np.gradient(tab, _TAB_DU, axis=1))
    return tab, dtab


def _table_lookup(tab: np.ndarray, dtab: np.ndarray, rows: np.ndarray, u: np.ndarray,
                  rows_hi: np.ndarray | None = None, frac: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The tables ``tab`` and ``dtab`` (K, _TAB_N) of rows ``rows`` (N,) at ``u`` (N, M).

    Linear in u; with ``rows_hi`` and ``frac`` (N,) also linear between the two rows
    (neighbouring direction sectors).  One index computation (flat indices)
    serves both tables.
    """
    pos = (u - _TAB_U0) * (1.0 / _TAB_DU)
    np.clip(pos, 0.0, _TAB_N - 1.000001, out=pos)
    i = pos.astype(np.int64)
    f = pos - i
    i_lo = i + (rows * _TAB_N)[:, None]
    i_hi = None
    w = None
    if rows_hi is not None and frac is not None:
        i_hi = i + (rows_hi * _TAB_N)[:, None]
        w = frac[:, None]
    out = []
    for tb in (tab, dtab):
        fl = tb.reshape(-1)
        lo = fl[i_lo]
        v = fl[i_lo + 1]
        v -= lo
        v *= f
        v += lo
        if i_hi is not None and w is not None:
            lo2 = fl[i_hi]
            v2 = fl[i_hi + 1]
            v2 -= lo2
            v2 *= f
            v2 += lo2
            v2 -= v
            v2 *= w
            v += v2
        out.append(v)
    return out[0], out[1]


def _solve_sym3(a00: np.ndarray, a01: np.ndarray, a02: np.ndarray, a11: np.ndarray,
                a12: np.ndarray, a22: np.ndarray, b0: np.ndarray, b1: np.ndarray,
                b2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Many symmetric 3 x 3 systems ``A x = b`` at once (cofactors / Cramer's rule)."""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    inv_det = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
    return ((c00 * b0 + c01 * b1 + c02 * b2) * inv_det,
            (c01 * b0 + c11 * b1 + c12 * b2) * inv_det,
            (c02 * b0 + c12 * b1 + c22 * b2) * inv_det)


def _fit_points_table(prof: np.ndarray, t: np.ndarray, mask: np.ndarray, s0: np.ndarray,
                      tab: np.ndarray, dtab: np.ndarray, rows: np.ndarray,
                      iterations: int = 3, rows_hi: np.ndarray | None = None,
                      frac: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-profile silhouette positions: ``y = c0 + c1 P_row(t - s)``, Gauss-Newton.

    With ``rows_hi`` and ``frac`` the profile is interpolated between two rows
    (the point's direction between two sectors' centres).

    The first iteration starts from the linear least-squares ``(c0, c1)`` at
    ``s0``; every iteration solves the 3 x 3 normal equations of ``(c0, c1, s)``
    per profile (weighted by ``mask``, regularised by ``1e-12 I``; the sums formed
    directly and the systems solved in closed form, all profiles at once), the
    step in ``s`` clipped to 0.5 px.

    Returns ``s`` (px along the outward normal) and an ok mask (converged, positive
    contrast, within 1.5 px of the start).
    """
    s = s0.astype(np.float64).copy()
    wgt = mask.astype(np.float64)
    c0 = np.zeros(len(prof))
    c1 = np.zeros(len(prof))
    eps = 1e-12
    ones = np.ones(prof.shape[1])

    def rdot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Row-wise dot products (N, M), (N, M) -> (N,)."""
        return np.asarray(np.einsum("ij,ij->i", x, y))

    sw = wgt @ ones + eps
    wy = wgt * prof
    for it in range(iterations):
        pu, dpu = _table_lookup(tab, dtab, rows, t[None, :] - s[:, None], rows_hi, frac)
        wp = wgt * pu
        sp = wp @ ones
        spp = rdot(wp, pu) + eps
        if it == 0:
            # linear least squares of (c0, c1) at s0 (2 x 2, closed form)
            by0, by1 = wy @ ones, rdot(wy, pu)
            inv_det = 1.0 / (sw * spp - sp * sp)
            c0 = (spp * by0 - sp * by1) * inv_det
            c1 = (sw * by1 - sp * by0) * inv_det
        dy = dpu
        dy *= -c1[:, None]
        r = prof - c0[:, None] - c1[:, None] * pu
        wd = wgt * dy
        wr = wgt * r
        d0, d1, d2 = _solve_sym3(sw, sp, wd @ ones, spp, rdot(wd, pu), rdot(wd, dy) + eps,
                                 wr @ ones, rdot(wr, pu), rdot(wr, dy))
        c0 = c0 + d0
        c1 = c1 + d1
        s = s + np.clip(d2, -0.5, 0.5)
    ok = np.isfinite(s) & (c1 > 0.3) & (c1 < 3.0) & (np.abs(s - s0) < 1.5)
    return s, ok


def _profile_model(u: np.ndarray, s: float, sigma: float, beta: float, radius: float,
                   ref_in: float, ref_out: float) -> np.ndarray:
    """Normalised model profile at outward distances ``u`` (px) from the Gaussian edge.

    Unblurred: ``(1 - beta) + beta sqrt(w (2R - w)) / R`` inside the silhouette
    (``w = s - u > 0``, the Lambertian limb of a sphere lit from the camera,
    expanded as ``sqrt(2/R) w^0.5 - sqrt(2) / (4 R^1.5) w^1.5``), 0 outside;
    blurred by a Gaussian of ``sigma`` in closed form (:func:`_blurred_power`);
    normalised to 0 at ``ref_out`` and 1 at ``ref_in`` like the data.
    """
    return _profile_model_rows(u, [(s, sigma, beta)], radius, ref_in, ref_out)[0]


def _profile_model_rows(u: np.ndarray, params: list[tuple[float, float, float]],
                        radius: float, ref_in: float, ref_out: float) -> np.ndarray:
    """:func:`_profile_model` for several ``(s, sigma, beta)`` at once, shape (P, len(u)).

    Every row is computed with exactly the operations of a single evaluation
    (the per-row constants as scalars), so a row equals :func:`_profile_model` bit
    for bit.
    """
    uu = np.concatenate([u, [ref_in, ref_out]])
    k12, k32 = math.sqrt(2.0 / radius), math.sqrt(2.0) / (4.0 * radius ** 1.5)
    cols = np.array([(float(s), float(sg), float(b), k12 * math.sqrt(sg), k32 * sg ** 1.5)
                     for s, sg, b in params])
    s_col, sig_col, b_col, c12, c32 = (cols[:, i:i + 1] for i in range(5))
    x = (s_col - uu[None, :]) / sig_col
    val = ((1.0 - b_col) * special.ndtr(x)
           + b_col * (c12 * _blurred_power(0.5, x) - c32 * _blurred_power(1.5, x)))
    top, bottom = val[:, -2:-1], val[:, -1:]
    return np.asarray((val[:, :-2] - bottom) / (top - bottom + 1e-12))


#: ``least_squares`` takes ``workers`` (scipy >= 1.16): its finite differences are then
#: evaluated in one vectorised call.
_LSQ_WORKERS = "workers" in inspect.signature(optimize.least_squares).parameters


def _fit_profile(u: np.ndarray, y: np.ndarray, radius: float, ref_in: float,
                 ref_out: float) -> tuple[float, float, float, float]:
    """Fit (s, sigma) of the pooled normalised profiles; returns (s, sigma, beta, misfit).

    ``s`` and ``sigma`` in px; ``beta`` the limb-darkening share of the profile
    (0: a flat disc, 1: a pure Lambertian limb); ``misfit`` the RMS of the
    fit's residuals over the binned profile, in units of the edge step (how well
    the model describes this image's edges).

    Levenberg-Marquardt over ``(s, log sigma, logit beta)`` with a forward-difference
    Jacobian; its three evaluations are done in one vectorised call
    (:func:`_profile_model_rows`, through ``least_squares``' ``workers``).
    """
    # bin the pooled samples (mean per 0.1 px bin) to keep the fit small
    which = np.floor((u - (ref_in - 0.55)) / 0.1).astype(np.int64)
    which -= which.min()
    cnt = np.bincount(which)
    used = cnt >= 3
    ub_arr = (np.bincount(which, weights=u)[used] / cnt[used])
    yb_arr = (np.bincount(which, weights=y)[used] / cnt[used])
    # the scatter of the bin means from the samples' spread in each bin (noise, and the
    # profile's real change around the outline): the part of the misfit it explains
    y2 = np.bincount(which, weights=y * y)[used] / cnt[used]
    var_mean = np.maximum(y2 - yb_arr ** 2, 0.0) / np.maximum(cnt[used] - 1, 1)

    def params(q: np.ndarray) -> tuple[float, float, float]:
        s, log_sigma, z_beta = q
        sigma = float(np.exp(np.clip(log_sigma, np.log(0.15), np.log(5.0))))
        beta = 1.0 / (1.0 + np.exp(-np.clip(z_beta, -30.0, 30.0)))
        return s, sigma, beta

    def fun(q: np.ndarray) -> np.ndarray:
        return _profile_model_rows(ub_arr, [params(q)], radius, ref_in, ref_out)[0] - yb_arr

    def many(_f: Any, qs: Any) -> np.ndarray:
        rows = [params(q) for q in qs]
        return _profile_model_rows(ub_arr, rows, radius, ref_in, ref_out) - yb_arr[None, :]

    # Levenberg-Marquardt (MINPACK); beta = logistic(z) keeps it in (0, 1)
    kw: dict[str, Any] = {"workers": many} if _LSQ_WORKERS else {}
    sol = optimize.least_squares(fun, x0=np.array([0.3, 0.0, 0.0]), method="lm",
                                 x_scale=np.array([0.1, 0.1, 0.5]), max_nfev=300, **kw)
    s_fit, sigma, beta = params(sol.x)
    misfit = float("nan")
    if len(ub_arr):
        excess = float(np.mean(fun(sol.x) ** 2) - np.mean(var_mean))
        misfit = float(np.sqrt(max(excess, 0.0)))
    return float(np.clip(s_fit, -2.0, 3.0)), sigma, float(beta), misfit


def _model_shift(pr: np.ndarray, t: np.ndarray, tpk: np.ndarray, shift0: np.ndarray,
                 pts: np.ndarray, nrm: np.ndarray, coeffs: np.ndarray, origin: np.ndarray,
                 c: np.ndarray, ax: np.ndarray, ang: float, blur: float, ref_in: float,
                 ref_out: float, tilt_rad: float | None,
                 camera: Any = None) -> np.ndarray:
    """Per-point silhouette offsets along the normals from the shading-aware edge model.

    The sphere's inside is fitted with a Lambertian + ambient model
    (:func:`_fit_shading`), which predicts the unblurred profile across the limb
    in every direction (an oblique light makes one side of the limb lit and the
    other dark); blurred with the PSF (:func:`_profile_tables`, 36 sectors) it is
    fitted to every profile for its silhouette position (offset and gain free).
    Falls back to ``shift0`` (the pooled correction) where a fit fails, and for
    the whole image when the outline is seen in less than 3/4 of the directions
    or the shading model leaves more than 5 % of the inside's grey variance
    unexplained (a dim, noisy sphere under an oblique lamp).
    """
    d = pts - c
    phi = np.arctan2(d[:, 1], d[:, 0])
    seen = np.zeros(48, dtype=bool)
    seen[((phi % (2 * np.pi)) / (2 * np.pi) * 48).astype(np.int64) % 48] = True
    if seen.sum() < 36:  # the outline must be seen nearly all round to map the shading
        return shift0
    rho_max = 1.0 - 3.0 * blur / float(np.sqrt(ax[0] * ax[1]))
    out_samples = t[None, :] >= (tpk[:, None] + ref_out - 0.5)
    bg = float(np.median(pr[out_samples])) if out_samples.any() else 0.0
    k = 36
    # each point's profile: interpolated between the two sectors whose centre
    # directions bracket its normal (the limb's profile changes fast with the
    # direction where the terminator meets the limb)
    spos = (np.arctan2(nrm[:, 1], nrm[:, 0]) % (2 * np.pi)) / (2 * np.pi) * k - 0.5
    sfloor = np.floor(spos)
    sector = sfloor.astype(np.int64) % k
    sector_hi = (sector + 1) % k
    sfrac = spos - sfloor
    dirs = (np.arange(k) + 0.5) * (2 * np.pi / k)
    # the outline's radius in each direction (radial distance to the ellipse)
    cs, sn = np.cos(dirs - ang), np.sin(dirs - ang)
    radii = 1.0 / np.sqrt((cs / ax[0]) ** 2 + (sn / ax[1]) ** 2)
    # the outline point whose outward normal is dirs[k]: parameter atan2(b sin, a cos)
    par = np.arctan2(ax[1] * sn, ax[0] * cs)
    ca_, sa_ = np.cos(ang), np.sin(ang)
    lx, ly = ax[0] * np.cos(par), ax[1] * np.sin(par)
    base = np.column_stack([c[0] + ca_ * lx - sa_ * ly, c[1] + sa_ * lx + ca_ * ly])
    win = ((t[None, :] >= (tpk[:, None] + ref_in - 0.5))
           & (t[None, :] <= (tpk[:, None] + ref_out)))
    cols = np.nonzero(win.any(axis=0))[0]  # only the samples some window uses
    sl = slice(int(cols[0]), int(cols[-1]) + 1) if len(cols) else slice(0, len(t))
    shift = shift0
    samples = _ShadingSamples.take(coeffs, origin, c, ax, ang, seen, rho_max, camera, blur)
    if samples is None:
        return shift0
    lines = _LimbLines(base, dirs, camera) if camera is not None else None
    # with the camera: the silhouette points give the sphere's tangent cone (first from
    # the pooled correction, then once more from the per-point one)
    for _ in range(2 if camera is not None else 1):
        sphere = None
        if camera is not None:
            # pts are the Gaussian edges (at tpk along the normals), shift is from the pixel
            sphere = _PerspectiveSphere.from_points(pts + (shift - tpk)[:, None] * nrm, camera)
        shade = _fit_shading(samples, tilt_rad, sphere)
        if shade is None:
            break
        tab, dtab = _profile_tables(shade, bg, blur, radii, dirs, lines)
        s_fit, ok = _fit_points_table(pr[:, sl], t[sl], win[:, sl], shift0, tab, dtab, sector,
                                      rows_hi=sector_hi, frac=sfrac)
        shift = np.asarray(np.where(ok, s_fit, shift0))
    return shift


# -------------------------------------------------------------------------- the stage
def extract_edges(
    image: Any,
    candidate: SphereCandidate | DetectFailure | None = None,
    *,
    options: EdgeOptions | None = None,
) -> EdgeResult:
    """Sub-pixel edge points of the sphere's outline in one image.

    Parameters
    ----------
    image : array_like, shape (H, W) or (H, W, C)
        8- or 16-bit or float image; colour is converted to grey.
    candidate : SphereCandidate or DetectFailure, optional
        The approximate outline; None: :func:`find_sphere` is called.
    options : EdgeOptions, optional

    Returns
    -------
    EdgeResult
        ``ok`` False (with ``reason``) when no sphere was found or too few
        edge points survive; the points are in captured pixels.

    Raises
    ------
    ValueError
        For an unusable image array (empty, wrong shape or dtype, NaN).
    """
    opt = options if options is not None else EdgeOptions()
    arr = np.asarray(image) if image is not None else None
    grey: np.ndarray | _GreyRegions
    if (candidate is not None and arr is not None and arr.ndim == 2
            and arr.dtype in (np.uint8, np.uint16) and min(arr.shape) >= 8):
        grey = _GreyRegions(arr)  # only the regions searched are converted
    else:
        grey = as_grey(image)
    cand = find_sphere(grey) if candidate is None else candidate
    if not isinstance(cand, SphereCandidate):
        reason = cand.reason if isinstance(cand, DetectFailure) else "no sphere candidate"
        return _failed(reason, cand)
    return _extract(grey, cand, cand, opt, passes_left=2)


def _guide_distance(guide: np.ndarray, origin: np.ndarray, shape: tuple[int, ...]
                    ) -> np.ndarray:
    """Signed distance (px, + outside) of every ROI pixel from a closed outline polyline.

    The polyline (captured px, shape (M, 2)) is drawn with 1/16 px precision and
    measured by OpenCV's exact Euclidean distance transform; good to about
    0.5 px, which is all a search band needs.
    """
    poly = np.round((guide - origin) * 16.0).astype(np.int32)[None]
    inside = np.zeros(shape[:2], np.uint8)
    cv2.fillPoly(inside, poly, 1, cv2.LINE_8, 4)
    line = np.full(shape[:2], 255, np.uint8)
    cv2.polylines(line, poly, True, 0, 1, cv2.LINE_8, 4)
    dist = cv2.distanceTransform(line, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.asarray(np.where(inside > 0, -dist, dist))


def _predicted_outline(points_px: np.ndarray, camera: Any) -> np.ndarray | None:
    """The whole outline predicted from outline points (captured px) through the lens model.

    The points, undistorted, give the sphere's tangent cone
    (:meth:`_PerspectiveSphere.from_points`: exact for a partial arc too); its
    generators projected with the distortion are the outline all round, however
    far it is from an ellipse in the captured image (a large sphere in a strongly
    distorted corner is egg-shaped).  Spacing below 1 px; None when no cone fits.
    """
    sphere = _PerspectiveSphere.from_points(points_px, camera)
    if sphere is None:
        return None
    from cmmvision.calibration.centers import tangent_cone_rays

    span = np.ptp(points_px, axis=0)
    n = int(min(4096, max(360, 4.0 * np.pi * float(np.max(span)))))
    try:
        out = np.asarray(camera.project(tangent_cone_rays(sphere.centre, 1.0, n)))
    except ValueError:
        return None
    return out if np.all(np.isfinite(out)) else None


class _GreyRegions:
    """An 8- or 16-bit grey image seen as :func:`as_grey`'s float image, converted only
    where it is sliced: the edge search reads regions around the outline (the same
    values as converting the whole frame, without converting it)."""

    def __init__(self, arr: np.ndarray) -> None:
        self.arr = arr
        self.shape = arr.shape

    def __getitem__(self, index: Any) -> np.ndarray:
        return as_grey(self.arr[index])


def _extract(grey: np.ndarray | _GreyRegions, cand: SphereCandidate, band_cand: SphereCandidate,
             opt: EdgeOptions, passes_left: int,
             guide: np.ndarray | None = None) -> EdgeResult:
    """:func:`extract_edges` with the band around ``band_cand`` (or ``guide``).

    When the outline fitted to the edge points lies well off the band's centre
    line (a coarse candidate skewed by an occluder), the search is repeated
    around the fitted outline (``passes_left`` more times at most).  With the
    camera, a band that left part of the outline unseen (a coarse ellipse on an
    egg-shaped outline) is replaced by the outline predicted from the points
    seen (``guide``, captured px, see :func:`_predicted_outline`), and the
    search is repeated around it once.
    """
    h, w = grey.shape
    r = float(band_cand.radius_px)
    band = float(opt.band_px) if opt.band_px is not None else max(4.0, 0.05 * r)
    c0, ax0, ang0 = band_cand.center_px, band_cand.semi_axes_px, float(band_cand.angle_rad)
    # ROI holding the band plus the profile half-length
    pad = band + opt.profile_half_px + 3.0
    if guide is not None:
        lo_g, hi_g = guide.min(axis=0) - pad, guide.max(axis=0) + pad
        u0, v0 = int(max(0, np.floor(lo_g[0]))), int(max(0, np.floor(lo_g[1])))
        u1, v1 = int(min(w, np.ceil(hi_g[0]) + 1)), int(min(h, np.ceil(hi_g[1]) + 1))
    else:
        cs, sn = np.cos(ang0), np.sin(ang0)
        hu = np.sqrt((ax0[0] * cs) ** 2 + (ax0[1] * sn) ** 2) + pad
        hv = np.sqrt((ax0[0] * sn) ** 2 + (ax0[1] * cs) ** 2) + pad
        u0, v0 = int(max(0, np.floor(c0[0] - hu))), int(max(0, np.floor(c0[1] - hv)))
        u1, v1 = int(min(w, np.ceil(c0[0] + hu) + 1)), int(min(h, np.ceil(c0[1] + hv) + 1))
    if u1 - u0 < 8 or v1 - v0 < 8:
        return _failed("sphere outline outside the image", cand)
    roi = grey[v0:v1, u0:u1]
    origin = np.array([u0, v0], dtype=np.float64)

    # ---- 1. pixel edges in the band
    lo_v, hi_v, _, _ = cv2.minMaxLoc(roi)
    if not hi_v - lo_v > 0:
        return _failed("no contrast around the sphere", cand)
    u8 = np.clip((roi - lo_v) * (255.0 / (hi_v - lo_v)), 0, 255).astype(np.uint8)
    dx16 = cv2.Sobel(u8, cv2.CV_16S, 1, 0, ksize=3)
    dy16 = cv2.Sobel(u8, cv2.CV_16S, 0, 1, ksize=3)
    # edge-strength scale for Canny's thresholds: the gradient inside the band,
    # sampled on every other pixel (the band from the candidate ellipse)
    vv, uu = np.mgrid[0:roi.shape[0]:2, 0:roi.shape[1]:2]
    sdist = _guide_distance(guide, origin, roi.shape) if guide is not None else None
    if sdist is not None:
        near = np.abs(sdist[vv.ravel(), uu.ravel()]) <= band
    else:
        pix = np.stack([uu.ravel() + u0, vv.ravel() + v0], axis=1).astype(np.float64)
        near = np.abs(_radial_residual(pix, c0, ax0, ang0)) <= band
    sel_v, sel_u = vv.ravel()[near], uu.ravel()[near]
    band_mag = np.hypot(dx16[sel_v, sel_u].astype(np.float32),
                        dy16[sel_v, sel_u].astype(np.float32))
    if band_mag.size == 0:
        return _failed("empty edge band", cand)
    top = float(np.percentile(band_mag, 97))
    if not top > 0:
        return _failed("no edge around the sphere", cand)
    canny = cv2.Canny(dx16, dy16, 0.2 * top, 0.45 * top, L2gradient=True)
    ev, eu = np.nonzero(canny)
    if sdist is not None:
        dist_e = sdist[ev, eu].astype(np.float64)
    else:
        dist_e = _radial_residual(np.stack([eu + u0, ev + v0], axis=1).astype(np.float64),
                                  c0, ax0, ang0)
    keep_e = np.abs(dist_e) <= band + opt.guard_px + 1.0
    ev, eu, dist_e = ev[keep_e], eu[keep_e], dist_e[keep_e]
    if len(ev) == 0:
        return _failed("no edge pixels around the sphere", cand)
    # float gradient for directions
    gx = cv2.Scharr(roi, cv2.CV_32F, 1, 0)
    gy = cv2.Scharr(roi, cv2.CV_32F, 0, 1)
    g = np.stack([gx[ev, eu], gy[ev, eu]], axis=1).astype(np.float64)
    gn = np.linalg.norm(g, axis=1)
    p_all = np.stack([eu, ev], axis=1).astype(np.float64) + origin
    n_model = band_cand.outward_normals(p_all)
    n_meas = -g / np.maximum(gn, 1e-12)[:, None]  # bright sphere: outward = -gradient
    cos_ok = np.cos(np.deg2rad(opt.max_normal_angle_deg))
    agrees = (np.sum(n_meas * n_model, axis=1) >= cos_ok) & (gn > 0)
    in_b = np.abs(dist_e) <= band
    raw_count = int(in_b.sum())
    counts: dict[str, int] = {"band": raw_count}
    good_px = agrees & in_b
    foreign = ~agrees
    if foreign.any():  # a foreign edge is a structure (a chain), not a noise speck
        fmask0 = np.zeros(roi.shape, np.uint8)
        fmask0[ev[foreign], eu[foreign]] = 1
        flab, fsizes = _chains(fmask0)
        foreign &= fsizes[flab[ev, eu]] >= opt.min_chain_px
    # ---- 2. chains
    good_mask = np.zeros(roi.shape, np.uint8)
    good_mask[ev[good_px], eu[good_px]] = 1
    labels, sizes = _chains(good_mask)
    lab = labels[ev, eu]
    keep = good_px & (sizes[lab] >= opt.min_chain_px)
    counts["chains"] = int(keep.sum())
    # guard: distance of every edge pixel to the nearest foreign edge pixel
    if foreign.any():
        fmask = np.full(roi.shape, 255, np.uint8)
        fmask[ev[foreign], eu[foreign]] = 0
        dguard = cv2.distanceTransform(fmask, cv2.DIST_L2, 3)
        near_foreign = dguard[ev, eu] < opt.guard_px
    else:
        near_foreign = np.zeros(len(ev), dtype=bool)

    idx = np.nonzero(keep)[0]
    if len(idx) < opt.min_points:
        return _failed(f"too few edge pixels ({len(idx)})", cand, raw_count, counts)
    p = p_all[idx]
    nrm = n_meas[idx]
    nf = near_foreign[idx]

    # ---- 3. profiles along the normals and Gaussian interpolation
    step = opt.profile_step_px
    nsteps = int(round(opt.profile_half_px / step))
    t = np.arange(-nsteps, nsteps + 1) * step
    coeffs = ndimage.spline_filter(roi.astype(np.float64), order=3, mode="nearest")
    q = (p - origin)[:, None, :] + t[None, :, None] * nrm[:, None, :]
    prof = ndimage.map_coordinates(coeffs, [q[..., 1].ravel(), q[..., 0].ravel()], order=3,
                                   mode="nearest", prefilter=False).reshape(len(p), len(t))
    k1 = int(round(1.0 / step))  # samples per px
    half = k1 // 2 if k1 >= 2 else 1
    # gradient profile (outward decrease) with a 1 px baseline, at t[half:-half]
    # with the model correction the peak is only the alignment of the profiles, so it
    # may be found on a smoothed profile (less noise; its systematic shift is measured
    # by the pooled model fit like the rest); the paper's estimator uses the raw one
    pk = prof
    if opt.bias_correction != "none" and opt.profile_smoothing_px > 0:
        pk = ndimage.gaussian_filter1d(prof, opt.profile_smoothing_px / step, axis=1,
                                       mode="nearest")
    gprof = pk[:, : len(t) - 2 * half] - pk[:, 2 * half:]
    tg = t[half: len(t) - half]
    centre_zone = np.abs(tg) <= 1.0 + 1e-9
    gz = np.where(centre_zone[None, :], gprof, -np.inf)
    kmax = np.argmax(gz, axis=1)
    rows = np.arange(len(p))
    ok = (kmax - k1 >= 0) & (kmax + k1 < gprof.shape[1])
    km = np.clip(kmax - k1, 0, gprof.shape[1] - 1)
    kp = np.clip(kmax + k1, 0, gprof.shape[1] - 1)
    g0, gm, gp = gprof[rows, kmax], gprof[rows, km], gprof[rows, kp]
    ok &= (g0 > 0) & (gm > 0) & (gp > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        lm, l0, lp = np.log(gm), np.log(g0), np.log(gp)
        den = lm - 2 * l0 + lp
        off = np.where(den < 0, 0.5 * (lm - lp) / den, np.nan)
    ok &= np.isfinite(off) & (np.abs(off) <= 1.0)
    tpk = tg[kmax] + np.where(ok, off, 0.0)
    amp = np.where(ok, g0, 0.0)
    med_amp = float(np.median(amp[ok])) if ok.any() else 0.0
    ok &= amp > 0.25 * med_amp
    counts["subpixel"] = int(ok.sum())
    ok &= ~nf
    counts["guard"] = int(ok.sum())
    if ok.sum() < opt.min_points:
        return _failed(f"too few sub-pixel edge points ({int(ok.sum())})", cand, raw_count, counts)
    sub = p + tpk[:, None] * nrm
    # the outline filters work where a sphere's outline is an exact ellipse: in ideal
    # (undistorted) pixels when the camera is known; a large sphere in a strongly
    # distorted corner is egg-shaped in the captured image, several px from any ellipse
    cam = opt.camera
    sub_f = sub
    if cam is not None:
        sub_f = np.asarray(cam.undistort_to_ideal_px(sub, start="opencv"), dtype=np.float64)
        fin = np.all(np.isfinite(sub_f), axis=1)
        ok &= fin
        sub_f = np.where(fin[:, None], sub_f, sub)

    # ---- 4. RANSAC ellipse + smooth outline model + chains + curvature
    rng = np.random.default_rng(7)
    tol = max(1.0, 0.01 * r)
    sel = np.nonzero(ok)[0]
    inl = np.zeros(len(p), dtype=bool)
    inl[sel] = _ransac_ellipse(sub_f[sel], tol, rng)
    if inl.sum() < opt.min_points:
        return _failed("no consistent outline among the edge points", cand, raw_count, counts)
    c1 = c0
    ax1, ang1 = ax0, ang0
    res = np.zeros(len(p))
    sigma = 1.0
    for _ in range(2):
        c1, ax1, ang1 = _ellipse_from_box(cv2.fitEllipse(sub_f[inl].astype(np.float32)))
        res = _radial_residual(sub_f, c1, ax1, ang1)
        d = sub_f - c1
        phi = np.arctan2(d[:, 1], d[:, 0])
        smooth, sigma = _smooth_residual(res, phi, opt.harmonics, inl)
        res = res - smooth
        thr = max(opt.outlier_sigma * sigma, opt.outlier_floor_px)
        inl = ok & (np.abs(res) <= thr)
        if inl.sum() < opt.min_points:
            return _failed("no consistent outline among the edge points", cand, raw_count,
                           counts)
    counts["ransac"] = int(inl.sum())
    # re-trace chains on the inliers; drop short runs; curvature test on long runs
    imask = np.zeros(roi.shape, np.uint8)
    pin = (p[inl] - origin).astype(np.int64)
    imask[pin[:, 1], pin[:, 0]] = 1
    labels2, sizes2 = _chains(imask)
    lab2 = np.zeros(len(p), dtype=np.int64)
    lab2[inl] = labels2[pin[:, 1], pin[:, 0]]
    inl &= sizes2[lab2] >= opt.min_chain_px
    rc = _curvature_radius(sub_f, c1, ax1, ang1)
    for lbl in np.unique(lab2[inl]):
        members = np.nonzero(inl & (lab2 == lbl))[0]
        if len(members) < opt.curvature_min_px:
            continue
        pts = sub_f[members]
        m = pts.mean(axis=0)
        a_mat = np.column_stack([2 * (pts - m), np.ones(len(pts))])
        b_vec = np.sum((pts - m) ** 2, axis=1)
        sol, *_ = np.linalg.lstsq(a_mat, b_vec, rcond=None)
        cc = sol[:2] + m
        rad2 = sol[2] + sol[:2] @ sol[:2]
        kappa_chain = 1.0 / np.sqrt(rad2) if rad2 > 0 else 0.0
        # a chain bending away from the sphere (centre of curvature outside) has the
        # wrong sign; judged against the points' inward normals
        if float(np.mean(np.sum((cc - pts) * (-nrm[members]), axis=1))) < 0:
            kappa_chain = -kappa_chain
        kappa_ell = float(np.mean(1.0 / rc[members]))
        n_m = float(len(members))
        # the test only means something when the chain is long enough for the
        # allowed curvature error to bend it by 3 noise widths (sagitta k L^2 / 8)
        if opt.curvature_tol * kappa_ell * n_m ** 2 / 8.0 < 3.0 * sigma:
            continue
        # curvature noise of a least-squares arc of n unit-spaced points, 4 sigma
        kappa_noise = 27.0 * sigma / (np.sqrt(n_m) * n_m ** 2)
        if abs(kappa_chain - kappa_ell) > opt.curvature_tol * kappa_ell + 4.0 * kappa_noise:
            inl[members] = False
    counts["curvature"] = int(inl.sum())
    if inl.sum() < opt.min_points:
        return _failed(f"too few edge points after filtering ({int(inl.sum())})", cand,
                       raw_count, counts)
    if cam is not None:
        # the outline seen in ideal pixels leaves gaps (more than 2 of 48 sectors): the
        # band missed part of it; search again around the whole outline predicted from
        # the points seen (the sphere's tangent cone through the lens model)
        if passes_left > 0 and guide is None:
            d_f = sub_f[inl] - c1
            sec = ((np.arctan2(d_f[:, 1], d_f[:, 0]) % (2 * np.pi)) / (2 * np.pi) * 48)
            if len(np.unique(sec.astype(np.int64) % 48)) < 46:
                pred = _predicted_outline(sub[inl], cam)
                if pred is not None:
                    gc, gax, gang = _ellipse_from_box(cv2.fitEllipse(pred.astype(np.float32)))
                    around = SphereCandidate(gc, np.asarray(gax, dtype=np.float64), float(gang),
                                             float(np.sqrt(gax[0] * gax[1])), cand.roi_px,
                                             cand.coverage, cand.score)
                    guided = _extract(grey, cand, around, opt, passes_left - 1, pred)
                    if guided.ok:
                        return guided
        # from here on the frame is the captured image's: the outline's ellipse there
        # (the shading model's frame) and its local radius of curvature (the PSF's term)
        c1, ax1, ang1 = _ellipse_from_box(cv2.fitEllipse(sub[inl].astype(np.float32)))
        rc = _curvature_radius(sub, c1, ax1, ang1)
        passes_left = 0
    # the fitted outline strays from the band's centre line: search again around it
    probe = c1 + np.array([[np.cos(q), np.sin(q)] for q in np.linspace(0, 2 * np.pi, 16,
                                                                        endpoint=False)])
    dirs = probe - c1
    cs1, sn1 = np.cos(ang1), np.sin(ang1)
    xr, yr = cs1 * dirs[:, 0] + sn1 * dirs[:, 1], -sn1 * dirs[:, 0] + cs1 * dirs[:, 1]
    on_fit = c1 + dirs / np.sqrt((xr / ax1[0]) ** 2 + (yr / ax1[1]) ** 2)[:, None]
    stray = float(np.max(np.abs(_radial_residual(on_fit, c0, ax0, ang0))))
    # ... and points crowd the band's limits (some of the outline may lie outside)
    at_limit = float(np.mean(np.abs(dist_e[idx][inl]) > band - 1.5))
    if passes_left > 0 and stray > 0.5 * band and at_limit > 0.02:
        refined = SphereCandidate(c1, np.asarray(ax1, dtype=np.float64), float(ang1),
                                  float(np.sqrt(ax1[0] * ax1[1])), cand.roi_px,
                                  cand.coverage, cand.score)
        return _extract(grey, cand, refined, opt, passes_left - 1)

    # ---- 5. bias correction from the pooled edge profile
    offset, blur = 0.0, float("nan")
    keep_idx = np.nonzero(inl)[0]
    report: dict[str, Any] = {"edge": "gaussian"}
    # saturation: where the inside of a profile reaches the image's top level near the
    # edge, the clipped profile's gradient peak (and any model of it) is biased; such
    # points are dropped while enough of the outline remains
    sat_level = _saturation_level(roi)
    if sat_level is not None:
        depth = 1.5 + 2.0 * _quick_blur(prof[keep_idx], t, tpk[keep_idx])
        y_in2 = _interp_rows(prof[keep_idx], t, tpk[keep_idx] - depth)
        y_out2 = _interp_rows(prof[keep_idx], t, tpk[keep_idx] + depth)
        clipped = y_in2 >= y_out2 + 0.95 * (sat_level - y_out2)
        report["saturated_fraction"] = round(float(np.mean(clipped)), 4)
        if clipped.any() and (~clipped).sum() >= max(opt.min_points, 0.3 * len(keep_idx)):
            inl[keep_idx[clipped]] = False
            keep_idx = keep_idx[~clipped]
        counts["saturation"] = len(keep_idx)
    shift = tpk[keep_idx].copy()
    if opt.bias_correction != "none":
        ref_out = min(4.0, opt.profile_half_px - 1.0)
        ref_in = -min(4.0, opt.profile_half_px - 1.5, 0.3 * r)
        u_all = t[None, :] - tpk[keep_idx, None]
        pr = prof[keep_idx]
        # per-profile normalisation: 0 at ref_out, 1 at ref_in (linear interpolation)
        y_out = _interp_rows(pr, t, ref_out + tpk[keep_idx])
        y_in = _interp_rows(pr, t, ref_in + tpk[keep_idx])
        span = y_in - y_out
        good = span > 0.25 * float(np.median(span))
        yn = (pr[good] - y_out[good, None]) / span[good, None]
        uu_pool = u_all[good]
        inside = (uu_pool >= ref_in - 0.5) & (uu_pool <= ref_out)
        offset, blur, beta, misfit = _fit_profile(uu_pool[inside], yn[inside], r, ref_in,
                                                  ref_out)
        report.update(blur_sigma_px=round(blur, 4), limb_darkening=round(beta, 4),
                      contrast=round(float(np.median(span)), 5),
                      profile_misfit=round(misfit, 5))
        # the model is trusted where it describes the image's edges: a profile it fits
        # (misfit below _MAX_MISFIT of the edge step) and a blur inside its range; else
        # the plain Gaussian edge (the seed paper's) is kept
        fits = (np.isfinite(misfit) and misfit <= _MAX_MISFIT and 0.16 < blur < 4.9)
        if not fits and opt.bias_correction == "auto":
            offset, blur = 0.0, float("nan")
            report["edge"] = "gaussian (edge model did not fit)"
        else:
            report["edge"] = "model"
            shift = shift + offset
            # the shading model needs the limb's lean toward the camera (the sphere's
            # angular radius): from the focal length; without it, only small spheres
            # (radius < 40 px, lean < ~0.04 rad for usual lenses) use the model with the
            # lean neglected, larger ones keep the pooled correction (fitting the lean
            # from the shading proved too noisy: it scatters the centre image)
            use_model = opt.per_point_model and r >= 10.0 * blur
            focal = opt.focal_px if opt.focal_px is not None else (
                float(opt.camera.fx) if opt.camera is not None else None)
            if focal is None and r >= opt.max_radius_without_focal_px:
                use_model = False
            if use_model:
                # the silhouette ellipse: the Gaussian-edge ellipse grown by the pooled offset
                ax_sil = ax1 + offset + blur ** 2 / (2.0 * r)
                tilt = 0.0
                if focal is not None:
                    tilt = float(np.arctan(np.sqrt(ax_sil[0] * ax_sil[1]) / focal))
                pooled = shift
                shift = _model_shift(pr, t, tpk[keep_idx], shift, sub[keep_idx],
                                     nrm[keep_idx], coeffs, origin, c1, ax_sil, ang1, blur,
                                     ref_in, ref_out, tilt, opt.camera)
                report["shading_model"] = bool(np.any(shift != pooled))
            shift = shift + blur ** 2 / (2.0 * rc[keep_idx])
    report["offset_px"] = round(float(offset), 5)
    pts_out = p[keep_idx] + shift[:, None] * nrm[keep_idx]
    amp_k = np.clip(amp[keep_idx] / max(med_amp, 1e-12), 0.0, 1.0)
    thr = max(opt.outlier_sigma * sigma, opt.outlier_floor_px)
    bis = np.clip(1.0 - (res[keep_idx] / thr) ** 2, 0.0, 1.0) ** 2
    weights = amp_k * bis
    rms = float(np.sqrt(np.mean(res[keep_idx] ** 2)))
    n_kept = len(keep_idx)
    ok_final = n_kept >= opt.min_points
    return EdgeResult(
        points_px=pts_out,
        normals=nrm[keep_idx].copy(),
        weights=weights,
        raw_count=raw_count,
        kept_count=n_kept,
        candidate=cand,
        ok=ok_final,
        reason="" if ok_final else f"too few edge points ({n_kept})",
        offset_px=float(offset),
        blur_sigma_px=float(blur),
        counts=counts,
        residual_rms_px=rms,
        model_report=report,
    )
