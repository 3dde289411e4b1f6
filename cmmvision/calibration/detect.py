"""Find the standard sphere in a grey image (pipeline step 1).

The sphere is a nearly elliptical outline (a ceramic ball lit from the camera
side, or a large ball in a hall: partly darker than its background, partly
saturated, partly hidden) of any size, anywhere in the image.  Two entry points:

- :func:`find_sphere`: the one bright, shaded blob of an image (steps 1-6
  below), or why there is none; for a single image.
- :func:`sphere_candidates`: every plausible outline of an image, from the
  shaded blobs and from circles voted by edges (OpenCV's ``HOUGH_GRADIENT_ALT``
  on Canny edges), each refined on its outline and scored by its edge coverage;
  the calibration picks among them by the session's geometry
  (:mod:`cmmvision.calibration.locate`).

The search is coarse and fast; the sub-pixel work is done by
:mod:`cmmvision.calibration.edges`.

Method
------
1. Grey conversion (:func:`as_grey`: 8/16-bit or float, colour -> grey) and a
   downsampled, lightly smoothed copy (factor 2 for megapixel images).
2. Binary masks at a few grey levels: just above the background (the dark
   side of a sphere under an oblique lamp), half-way to Otsu's threshold,
   Otsu's and one above it (a sphere that touches bright clutter at a low
   level separates higher up).
3. The outer contour of every blob of plausible size, and a RANSAC ellipse fit
   to the contour points: 5-point hypotheses drawn from contiguous runs of the
   contour (so a straight run cut by an occluder, or a clutter blob merged with
   the sphere, is not needed by a hypothesis), scored by inlier count; the best
   is refitted to its inliers.
4. A blob is a sphere when the inliers cover most of the ellipse's perimeter
   (angular coverage >= ``min_coverage``), the axis ratio is that of a sphere's
   image, and the ellipse's inside is filled with foreground.
5. A lit sphere is shaded, a flat disc of clutter is not: when shaded
   candidates exist, the flat ones are dropped (:func:`_shading_ratio`).
6. Candidates from the different levels that describe the same sphere are
   merged (the lowest level, i.e. the fullest outline, wins); two distinct
   spheres are reported as ambiguous rather than guessed between.

The result is a value, never an exception in the middle: a
:class:`SphereCandidate` (truthy) or a :class:`DetectFailure` (falsy, with a
``reason`` the caller turns into the observation's ``error`` string).  Only
unusable arrays (empty, wrong shape or dtype, NaN) raise ``ValueError``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

__all__ = [
    "DetectFailure",
    "SphereCandidate",
    "as_grey",
    "find_sphere",
    "sphere_candidates",
]

#: Downsampled images are kept at most this many pixels on their long side.
_MAX_COARSE_SIDE_PX = 720
#: RANSAC: number of ellipse hypotheses per contour.
_N_HYPOTHESES = 64
#: ... tried in batches of this many, stopping once one fits nearly the whole contour.
_BATCH = 8
#: Least interior grey spread (over the edge contrast) of a shaded sphere, see _shading_ratio.
_MIN_SHADING = 0.2
#: Contours tried per grey level (the longest; a cluttered photograph has hundreds).
_MAX_CONTOURS = 40
#: Fixed pseudo-random generator seed: detection is deterministic.
_SEED = 20240611


def as_grey(image: Any) -> np.ndarray:
    """Check an image array and return it as a grey float32 image in [0, 1].

    Parameters
    ----------
    image : array_like, shape (H, W), (H, W, 1), (H, W, 3) or (H, W, 4)
        8-bit, 16-bit (or other integer) or floating-point image; colour is in
        OpenCV's BGR(A) order.  Integer images are scaled by their dtype's
        maximum; float images are taken as they are (any finite range).

    Returns
    -------
    ndarray, shape (H, W), float32

    Raises
    ------
    ValueError
        Empty array, wrong number of dimensions or channels, a non-numeric
        dtype, an image smaller than 8 x 8 px, or non-finite values.
    """
    if image is None:
        raise ValueError("image is None (an unreadable or missing image file?)")
    arr = np.asarray(image)
    if arr.dtype == np.bool_:
        arr = arr.astype(np.uint8) * 255
    if arr.size == 0:
        raise ValueError(f"image is empty (shape {arr.shape})")
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(f"image dtype must be integer or floating point, got {arr.dtype}")
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim == 3 and arr.shape[2] not in (3, 4):
        raise ValueError(f"colour image must have 1, 3 or 4 channels, got shape {arr.shape}")
    if arr.ndim not in (2, 3):
        raise ValueError(f"image must have shape (H, W) or (H, W, C), got {arr.shape}")
    if arr.shape[0] < 8 or arr.shape[1] < 8:
        raise ValueError(f"image too small: {arr.shape[1]}x{arr.shape[0]} px (need 8x8 or more)")
    if np.issubdtype(arr.dtype, np.integer):
        info = np.iinfo(arr.dtype)
        scale = 1.0 / float(info.max)
        if arr.ndim == 2 and arr.dtype in (np.uint8, np.uint16):
            # one pass: the cast and the scaling (the same float32 product)
            return np.ascontiguousarray(np.multiply(arr, np.float32(scale), dtype=np.float32))
        if arr.dtype in (np.uint8, np.uint16):
            grey = arr.astype(np.float32)
        else:
            grey = arr.astype(np.float64).astype(np.float32)
        if grey.ndim == 3:
            code = cv2.COLOR_BGR2GRAY if grey.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
            grey = np.asarray(cv2.cvtColor(grey, code), dtype=np.float32)
        grey *= np.float32(scale)
        if info.min < 0:
            grey = np.clip(grey, 0.0, 1.0)
        return np.ascontiguousarray(grey)
    grey = arr.astype(np.float32, copy=False)
    if not np.isfinite(grey).all():
        raise ValueError("image contains NaN or infinite values")
    if grey.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if grey.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        grey = np.asarray(cv2.cvtColor(grey, code), dtype=np.float32)
    return np.ascontiguousarray(grey)


@dataclass(frozen=True)
class SphereCandidate:
    """The sphere's approximate outline in the captured image.

    Attributes
    ----------
    center_px : ndarray, shape (2,)
        Centre ``(u, v)`` of the approximate outline ellipse, captured px
        (OpenCV convention, (0, 0) the centre of the top-left pixel).
    semi_axes_px : ndarray, shape (2,)
        Semi-axes ``(a, b)``, ``a >= b``, px.
    angle_rad : float
        Angle of the ``a`` axis from the ``u`` axis (towards ``v``), rad.
    radius_px : float
        ``sqrt(a * b)``, px.
    roi_px : tuple of int
        ``(u0, v0, u1, v1)``: the region of interest ``image[v0:v1, u0:u1]``
        holding the outline with a margin for the edge search.
    coverage : float
        Fraction (0-1) of the outline's perimeter supported by the blob's contour
        (less than 1 when part of the outline is hidden or merged with clutter).
    score : float
        Detection score (coverage times fill), for ranking.
    """

    center_px: np.ndarray
    semi_axes_px: np.ndarray
    angle_rad: float
    radius_px: float
    roi_px: tuple[int, int, int, int]
    coverage: float
    score: float

    def __bool__(self) -> bool:
        return True

    @property
    def ok(self) -> bool:
        """Always True (a :class:`DetectFailure` has ``ok`` False)."""
        return True

    @property
    def reason(self) -> str:
        """Empty: nothing went wrong."""
        return ""

    def radial_distance_px(self, points_px: Any) -> np.ndarray:
        """Approximate signed distance of points from the outline ellipse.

        The distance along the ray from the centre: ``|p - c| (1 - 1/rho)``
        with ``rho`` the point's elliptic radius; positive outside, px.  It
        exceeds the normal distance by at most a factor ``a / b``.

        Parameters
        ----------
        points_px : array_like, shape (N, 2)

        Returns
        -------
        ndarray, shape (N,)
        """
        return _radial_distance(np.asarray(points_px, dtype=np.float64), self.center_px,
                                self.semi_axes_px, self.angle_rad)

    def outward_normals(self, points_px: Any) -> np.ndarray:
        """Outward unit normals of the outline ellipse's level set through each point.

        Parameters
        ----------
        points_px : array_like, shape (N, 2)

        Returns
        -------
        ndarray, shape (N, 2)
        """
        p = np.asarray(points_px, dtype=np.float64) - self.center_px
        c, s = np.cos(self.angle_rad), np.sin(self.angle_rad)
        x = c * p[:, 0] + s * p[:, 1]
        y = -s * p[:, 0] + c * p[:, 1]
        gx = x / self.semi_axes_px[0] ** 2
        gy = y / self.semi_axes_px[1] ** 2
        n = np.stack([c * gx - s * gy, s * gx + c * gy], axis=1)
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return np.asarray(n / np.maximum(norm, 1e-300))


@dataclass(frozen=True)
class DetectFailure:
    """No usable sphere in the image.  Falsy; ``reason`` says why.

    Attributes
    ----------
    reason : str
        One line for the observation's ``error`` string, e.g. ``"no sphere
        found"`` or ``"two spheres (ambiguous): ..."``.
    """

    reason: str

    def __bool__(self) -> bool:
        return False

    @property
    def ok(self) -> bool:
        """Always False."""
        return False


def _median_u8(values: np.ndarray) -> float:
    """``np.median`` of small non-negative integers (0..255), by counting: the same value."""
    cnt = np.bincount(values.ravel(), minlength=256)
    n = int(cnt.sum())
    cum = np.cumsum(cnt)
    lo = int(np.searchsorted(cum, (n - 1) // 2, side="right"))
    hi = int(np.searchsorted(cum, n // 2, side="right"))
    return 0.5 * (lo + hi)


def _radial_distance(p: np.ndarray, c: np.ndarray, axes: np.ndarray, angle: float) -> np.ndarray:
    d = p - c
    cs, sn = np.cos(angle), np.sin(angle)
    x = cs * d[:, 0] + sn * d[:, 1]
    y = -sn * d[:, 0] + cs * d[:, 1]
    rho = np.sqrt((x / axes[0]) ** 2 + (y / axes[1]) ** 2)
    r = np.hypot(x, y)
    return np.asarray(r * (1.0 - 1.0 / np.maximum(rho, 1e-12)))


def _ellipse_params(box: tuple[Any, ...]) -> tuple[np.ndarray, np.ndarray, float]:
    """cv2.fitEllipse's RotatedRect -> centre, semi-axes (a >= b), angle of a (rad)."""
    (cx, cy), (w, h), ang = box
    a, b = w / 2.0, h / 2.0
    t = np.deg2rad(ang)
    if b > a:
        a, b = b, a
        t += np.pi / 2
    return np.array([cx, cy], dtype=np.float64), np.array([a, b], dtype=np.float64), float(t)


def _residuals_many(pts: np.ndarray, prm: np.ndarray) -> np.ndarray:
    """Radial residuals (H, M) of points (M, 2) against H ellipses (cx, cy, a, b, t)."""
    dx = pts[None, :, 0] - prm[:, 0:1]
    dy = pts[None, :, 1] - prm[:, 1:2]
    cs, sn = np.cos(prm[:, 4:5]), np.sin(prm[:, 4:5])
    x = cs * dx + sn * dy
    y = -sn * dx + cs * dy
    rho = np.sqrt((x / np.maximum(prm[:, 2:3], 1e-9)) ** 2
                  + (y / np.maximum(prm[:, 3:4], 1e-9)) ** 2)
    return np.asarray(np.abs(np.hypot(x, y) * (1.0 - 1.0 / np.maximum(rho, 1e-12))))


@dataclass(frozen=True)
class _Blob:
    center: np.ndarray
    axes: np.ndarray
    angle: float
    coverage: float
    fill: float
    score: float
    shading: float


def _fit_blob(contour: np.ndarray, mask: np.ndarray, u8: np.ndarray, r_min: float,
              r_max: float, rng: np.random.Generator, min_coverage: float) -> _Blob | None:
    """RANSAC ellipse on one blob's contour (coarse px); None when it is no sphere."""
    pts = contour.reshape(-1, 2).astype(np.float64)
    m = len(pts)
    if m < 12:
        return None
    if m > 600:  # plenty for a coarse outline: subsample evenly
        pts = pts[np.linspace(0, m - 1, 600).astype(np.int64)]
        m = len(pts)
    tol = 0.8
    # hypotheses: 5 points evenly spread over a contiguous run of the contour
    # short runs too: merged with a large blob (an occluder, a plate), the sphere's arc
    # is a small part of the contour
    fracs = np.array([0.06, 0.12, 0.2, 0.3, 0.45, 0.6, 0.8, 1.0])
    starts = rng.integers(0, m, _N_HYPOTHESES)
    # the first batch spans the whole contour (an unobstructed sphere is done at once)
    spans = fracs[rng.integers(0, len(fracs), _N_HYPOTHESES)] * m
    spans[:_BATCH] = m
    steps = np.arange(6) / 6.0
    all_idx = (starts[:, None] + spans[:, None] * steps[None, :]).astype(np.int64) % m
    pts32 = pts.astype(np.float32)
    best_count, params = -1, None
    for b0 in range(0, _N_HYPOTHESES, _BATCH):
        prm = []
        for idx in all_idx[b0:b0 + _BATCH]:
            try:
                c, ax, t = _ellipse_params(cv2.fitEllipse(pts32[idx]))
            except cv2.error:
                continue
            if not (np.all(np.isfinite(ax)) and ax[1] > 0.5 * r_min and ax[0] < 2.0 * r_max
                    and ax[0] < 2.2 * ax[1]):
                continue
            prm.append([c[0], c[1], ax[0], ax[1], t])
        if prm:
            prm_arr = np.asarray(prm)
            counts = (_residuals_many(pts, prm_arr) < tol).sum(axis=1)
            k = int(np.argmax(counts))
            if counts[k] > best_count:
                best_count, params = int(counts[k]), prm_arr[k]
        if best_count >= 0.92 * m:
            break
    if params is None:
        return None
    inl = _residuals_many(pts, params[None])[0] < tol
    for tol_k in (tol, 0.8, 0.7):  # tighten: drop the junctions with an occluder's edge
        if inl.sum() < 6:
            return None
        c, ax, t = _ellipse_params(cv2.fitEllipse(pts[inl].astype(np.float32)))
        params = np.array([c[0], c[1], ax[0], ax[1], t])
        inl = _residuals_many(pts, params[None])[0] < tol_k
    c, ax, t = params[:2], params[2:4], float(params[4])
    r = float(np.sqrt(ax[0] * ax[1]))
    if not (r_min <= r <= r_max and ax[0] <= 1.8 * ax[1]):
        return None
    # angular coverage of the inliers around the ellipse
    d = pts[inl] - c
    ang = np.arctan2(d[:, 1], d[:, 0])
    bins = np.unique(((ang + np.pi) / (2 * np.pi) * 48).astype(np.int64) % 48)
    coverage = len(bins) / 48.0
    if coverage < min_coverage:
        return None
    # fill: foreground fraction inside the ellipse (0.85 of its size)
    fill = _fill_fraction(mask, c, ax * 0.85, t)
    if fill < 0.6:
        return None
    # edge contrast: brighter just inside than just outside along most of the outline
    if _step_fraction(u8, c, ax, t) < 0.5:
        return None
    return _Blob(c, ax, t, coverage, fill, coverage * fill, _shading_ratio(u8, c, ax, t))


_UNIT_DISC = None


def _unit_disc() -> np.ndarray:
    global _UNIT_DISC
    if _UNIT_DISC is None:
        g = np.linspace(-1, 1, 15)
        x, y = np.meshgrid(g, g)
        keep = x * x + y * y <= 1.0
        _UNIT_DISC = np.stack([x[keep], y[keep]], axis=1)
    return _UNIT_DISC


def _step_fraction(u8: np.ndarray, c: np.ndarray, ax: np.ndarray, t: float) -> float:
    """Fraction of 48 directions in which the grey level drops across the outline."""
    phi = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    cs, sn = np.cos(t), np.sin(t)
    out = []
    for k in (0.85, 1.2):
        x, y = k * ax[0] * np.cos(phi), k * ax[1] * np.sin(phi)
        u = np.clip(np.rint(c[0] + cs * x - sn * y).astype(np.int64), 0, u8.shape[1] - 1)
        v = np.clip(np.rint(c[1] + sn * x + cs * y).astype(np.int64), 0, u8.shape[0] - 1)
        out.append(u8[v, u].astype(np.float64))
    return float(np.mean(out[0] - out[1] > 0.15 * 255))


def _shading_ratio(u8: np.ndarray, c: np.ndarray, ax: np.ndarray, t: float) -> float:
    """How much the inside looks like a lit sphere: Lambert slope over edge contrast.

    The grey level inside the outline (normalised radius <= 0.8, 3 px from the rim) is fitted with
    the unclipped Lambert model ``I = a + m . n`` (``n`` the normal of the
    orthographic sphere through the outline); returns ``|m|`` over the edge
    contrast (median inside minus median just outside), or 0 when the model
    explains less than half of the variance.  A lit sphere gives about 0.5-1;
    a flat disc of clutter (a hole, a washer) a few hundredths, a disc crossed
    by a cable or a plate a poor fit.
    """
    # stay 3 coarse px inside: the blurred rim of a small flat disc looks "shaded"
    q = _unit_disc() * max(0.3, min(0.8, 1.0 - 3.0 / float(ax[1])))
    cs, sn = np.cos(t), np.sin(t)
    x, y = q[:, 0] * ax[0], q[:, 1] * ax[1]
    u = np.clip(np.rint(c[0] + cs * x - sn * y).astype(np.int64), 0, u8.shape[1] - 1)
    v = np.clip(np.rint(c[1] + sn * x + cs * y).astype(np.int64), 0, u8.shape[0] - 1)
    inside = u8[v, u].astype(np.float64)
    phi = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    xo, yo = 1.25 * ax[0] * np.cos(phi), 1.25 * ax[1] * np.sin(phi)
    uo = np.clip(np.rint(c[0] + cs * xo - sn * yo).astype(np.int64), 0, u8.shape[1] - 1)
    vo = np.clip(np.rint(c[1] + sn * xo + cs * yo).astype(np.int64), 0, u8.shape[0] - 1)
    contrast = max(float(np.median(inside)) - float(np.median(u8[vo, uo])), 1.0)
    nx = cs * q[:, 0] - sn * q[:, 1]
    ny = sn * q[:, 0] + cs * q[:, 1]
    nz = -np.sqrt(np.clip(1.0 - q[:, 0] ** 2 - q[:, 1] ** 2, 0.0, 1.0))
    design = np.column_stack([np.ones(len(inside)), nx, ny, nz])
    coef = np.linalg.lstsq(design, inside, rcond=None)[0]
    resid = inside - design @ coef
    total = float(np.sum((inside - inside.mean()) ** 2))
    slope = float(np.linalg.norm(coef[1:]))
    # noise alone explains nothing: compare the fit with the variance it leaves
    if total <= 0 or float(np.sum(resid ** 2)) > 0.5 * total:
        return 0.0
    return slope / contrast


def _fill_fraction(mask: np.ndarray, c: np.ndarray, ax: np.ndarray, t: float) -> float:
    q = _unit_disc() * ax
    cs, sn = np.cos(t), np.sin(t)
    u = np.rint(c[0] + cs * q[:, 0] - sn * q[:, 1]).astype(np.int64)
    v = np.rint(c[1] + sn * q[:, 0] + cs * q[:, 1]).astype(np.int64)
    ok = (u >= 0) & (v >= 0) & (u < mask.shape[1]) & (v < mask.shape[0])
    if not ok.any():
        return 0.0
    return float(np.count_nonzero(mask[v[ok], u[ok]])) / len(u)


def _blob_candidates(grey: np.ndarray, r_min: float, r_max: float, min_coverage: float
                     ) -> tuple[list[_Blob], int] | DetectFailure:
    """Every distinct shaded blob that fits a sphere's outline (coarse px) and the factor ``ds``.

    Steps 1-6 of the module docstring, without the choice between candidates.
    """
    h, w = grey.shape
    ds = max(1, min(int(r_min // 5), int(np.ceil(max(h, w) / _MAX_COARSE_SIDE_PX))))
    small = grey if ds == 1 else cv2.resize(grey, (w // ds, h // ds), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (5, 5), 1.0)
    lo, hi, _, _ = cv2.minMaxLoc(small)
    if not hi - lo > 1e-6 * max(1.0, abs(hi)):
        return DetectFailure("blank image (no contrast)")
    u8 = np.clip((small - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
    t_otsu, _ = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    # just above the background first (the dark side of a sphere under an oblique lamp
    # is barely brighter than it), then half-way to Otsu's level, Otsu's, and above
    bg = _median_u8(u8[::4, ::4])
    noise = 1.4826 * _median_u8(np.abs(np.diff(u8[::2, ::2].astype(np.int16), axis=1)))
    noise /= np.sqrt(2.0)
    low = bg + max(6.0 * noise, 0.04 * (255.0 - bg), 3.0)
    levels = sorted({round(x, 1) for x in (low, 0.5 * t_otsu, t_otsu,
                                           t_otsu + 0.35 * (255 - t_otsu)) if x < 250})
    rs_min, rs_max = r_min / ds, r_max / ds
    rng = np.random.default_rng(_SEED)
    found: list[tuple[_Blob, int]] = []
    for li, level in enumerate(levels):
        _, mask = cv2.threshold(u8, level, 255, cv2.THRESH_BINARY)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        # shorter than half a minimal circle: no sphere; in clutter, only the longest
        # _MAX_CONTOURS (a sphere's outline is among the longest contours)
        long_ = [c for c in contours if len(c) >= np.pi * rs_min]
        if len(long_) > _MAX_CONTOURS:
            long_ = sorted(long_, key=len, reverse=True)[:_MAX_CONTOURS]
        for cont in long_:
            x, y, bw, bh = cv2.boundingRect(cont)
            if max(bw, bh) < 1.4 * rs_min:
                continue
            blob = _fit_blob(cont, mask, u8, rs_min, rs_max, rng, min_coverage)
            if blob is not None:
                found.append((blob, li))
        if any(b.coverage >= 0.9 and b.shading >= _MIN_SHADING for b, _ in found):
            break  # a complete outline: the higher levels cannot do better
    # merge the same sphere seen at several levels: keep the lowest level's outline
    found.sort(key=lambda bl: (bl[1], -bl[0].score))
    distinct: list[_Blob] = []
    for blob, _ in found:
        rb = float(np.sqrt(blob.axes[0] * blob.axes[1]))
        same = False
        for other in distinct:
            ro = float(np.sqrt(other.axes[0] * other.axes[1]))
            if np.linalg.norm(blob.center - other.center) < 0.6 * max(rb, ro):
                same = True
                break
        if not same:
            distinct.append(blob)
    return distinct, ds


def _candidate(center: np.ndarray, axes: np.ndarray, angle: float, coverage: float,
               score: float, shape: tuple[int, ...], margin_px: float,
               pad_px: float = 0.0) -> SphereCandidate:
    """A :class:`SphereCandidate` (full px) with its region of interest."""
    h, w = shape[:2]
    cs, sn = np.cos(angle), np.sin(angle)
    half_u = np.sqrt((axes[0] * cs) ** 2 + (axes[1] * sn) ** 2) + margin_px + pad_px
    half_v = np.sqrt((axes[0] * sn) ** 2 + (axes[1] * cs) ** 2) + margin_px + pad_px
    u0 = int(max(0, np.floor(center[0] - half_u)))
    v0 = int(max(0, np.floor(center[1] - half_v)))
    u1 = int(min(w, np.ceil(center[0] + half_u) + 1))
    v1 = int(min(h, np.ceil(center[1] + half_v) + 1))
    return SphereCandidate(
        center_px=np.asarray(center, dtype=np.float64),
        semi_axes_px=np.asarray(axes, dtype=np.float64),
        angle_rad=float(angle),
        radius_px=float(np.sqrt(axes[0] * axes[1])),
        roi_px=(u0, v0, u1, v1),
        coverage=float(coverage),
        score=float(score),
    )


def find_sphere(
    image: Any,
    *,
    min_diameter_px: float = 24.0,
    max_diameter_px: float | None = None,
    min_coverage: float = 0.55,
    margin_px: float = 8.0,
) -> SphereCandidate | DetectFailure:
    """Find the one bright sphere in an image.

    Parameters
    ----------
    image : array_like, shape (H, W) or (H, W, C)
        8- or 16-bit or float image (colour converted to grey), see :func:`as_grey`.
    min_diameter_px, max_diameter_px : float
        Accepted size of the sphere's image (``2 sqrt(a b)``), px; None: up to
        the image's short side.
    min_coverage : float
        Least fraction of the outline that must be visible (0-1).
    margin_px : float
        Added around the outline's bounding box for :attr:`SphereCandidate.roi_px`, px.

    Returns
    -------
    SphereCandidate or DetectFailure
        The candidate (truthy), or a falsy failure whose ``reason`` is one of
        ``"blank image (no contrast)"``, ``"no sphere found"`` or
        ``"two spheres (ambiguous): ..."``.

    Raises
    ------
    ValueError
        For an unusable array (see :func:`as_grey`).
    """
    grey = as_grey(image)
    h, w = grey.shape
    if max_diameter_px is None:
        max_diameter_px = float(min(h, w))
    r_min, r_max = 0.5 * float(min_diameter_px), 0.5 * float(max_diameter_px)
    got = _blob_candidates(grey, r_min, r_max, min_coverage)
    if isinstance(got, DetectFailure):
        return got
    distinct, ds = got
    if not distinct:
        return DetectFailure("no sphere found")
    # a shaded blob is a sphere, a flat one clutter (a hole, a washer): drop the flat ones
    distinct = [b for b in distinct if b.shading >= _MIN_SHADING]
    if not distinct:
        return DetectFailure("no sphere found (only flat, unshaded blobs)")
    if len(distinct) >= 2:
        best = sorted(distinct, key=lambda b: -b.score)
        a, b = best[0], best[1]
        if b.score >= 0.6 * a.score:
            def desc(bl: _Blob) -> str:
                cu, cv = bl.center * ds + (ds - 1) / 2.0
                return f"({cu:.0f}, {cv:.0f}) d={2 * ds * np.sqrt(bl.axes[0] * bl.axes[1]):.0f} px"
            return DetectFailure(f"two spheres (ambiguous): at {desc(a)} and {desc(b)}")
        distinct = [a]
    blob = distinct[0]
    # coarse px -> full px: pixel centres of an INTER_AREA downsample sit at ds*i + (ds-1)/2
    return _candidate(blob.center * ds + (ds - 1) / 2.0, blob.axes * ds, blob.angle,
                      blob.coverage, blob.score, grey.shape, margin_px, ds)


#: Hough circles are searched on an image downsampled so that the largest radius is at most
#: this many coarse px (and the smallest kept radius at least _HOUGH_MIN_R).
_HOUGH_MAX_R = 160.0
_HOUGH_MIN_R = 6.0
#: Edge coverage above which a shaded blob's own ellipse is kept as the candidate outline.
_FULL_OUTLINE = 0.8
#: Contour coverage (of its RANSAC ellipse) above which a shaded blob's ellipse is kept.
_FULL_CONTOUR = 0.8


def _radial_edges(gx: np.ndarray, gy: np.ndarray, noise: float, center: np.ndarray,
                  radius: float, half: float, n_dir: int = 72) -> tuple[np.ndarray, np.ndarray]:
    """Strongest radial grey-level change near a circle (coarse px), per direction.

    Returns the points (M, 2) of the directions whose strongest change within
    ``+-half`` of the circle exceeds 4 noise widths of the gradient (either
    polarity: the shaded side of a sphere may be darker than its background), and
    the mask (n_dir,) of those directions.
    """
    h, w = gx.shape
    phi = np.arange(n_dir) * (2 * np.pi / n_dir)
    steps = np.linspace(-half, half, max(5, int(np.ceil(2 * half / 0.5)) + 1))
    cs, sn = np.cos(phi)[:, None], np.sin(phi)[:, None]
    rr = radius + steps[None, :]
    u = np.rint(center[0] + cs * rr).astype(np.int64)
    v = np.rint(center[1] + sn * rr).astype(np.int64)
    inside = (u >= 0) & (v >= 0) & (u < w) & (v < h)
    uc, vc = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
    g = np.where(inside, np.abs(gx[vc, uc] * cs + gy[vc, uc] * sn), 0.0)
    k = np.argmax(g, axis=1)
    strong = g[np.arange(n_dir), k] > 4.0 * noise
    rk = radius + steps[k]
    pts = np.stack([center[0] + np.cos(phi) * rk, center[1] + np.sin(phi) * rk], axis=1)
    return pts[strong], strong


def _fit_circle(pts: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Algebraic (Kasa) circle through points (N, 2), trimmed twice at 3 robust sigma."""
    use = np.ones(len(pts), dtype=bool)
    c, r = np.zeros(2), 0.0
    for _ in range(3):
        if use.sum() < 8:
            return None
        q = pts[use]
        m = q.mean(axis=0)
        a = np.column_stack([2 * (q - m), np.ones(len(q))])
        sol = np.linalg.lstsq(a, np.sum((q - m) ** 2, axis=1), rcond=None)[0]
        r2 = sol[2] + sol[:2] @ sol[:2]
        if not r2 > 0:
            return None
        c, r = sol[:2] + m, float(np.sqrt(r2))
        e = np.abs(np.linalg.norm(pts - c, axis=1) - r)
        use = e <= max(3.0 * 1.4826 * float(np.median(e[use])), 1.0)
    return c, r


def _refine_and_score(gx: np.ndarray, gy: np.ndarray, noise: float, center: np.ndarray,
                      radius: float) -> tuple[np.ndarray, float, float]:
    """A rough circle (coarse px) refined on its edges; (centre, radius, edge coverage).

    Twice: the strongest radial change in each of 72 directions within a window
    around the circle (``+-0.1 r``, then ``+-0.04 r``), and a trimmed circle fit
    to them.  The coverage is the fraction of the 72 directions whose strongest
    change lies within ``+-max(1, 0.015 r)`` of the final circle: arcs of a true
    outline, not texture that happens to be near it.
    """
    c, r = np.asarray(center, dtype=np.float64), float(radius)
    for frac in (0.1, 0.04):
        pts, _ = _radial_edges(gx, gy, noise, c, r, max(2.0, frac * r))
        fit = _fit_circle(pts) if len(pts) >= 8 else None
        if fit is None:
            return c, r, 0.0
        c_new, r_new = fit
        if not (0.7 * r <= r_new <= 1.3 * r) or np.linalg.norm(c_new - c) > 0.3 * r:
            return c, r, 0.0
        c, r = c_new, r_new
    pts, strong = _radial_edges(gx, gy, noise, c, r, max(2.0, 0.04 * r))
    if not len(pts):
        return c, r, 0.0
    near = np.abs(np.linalg.norm(pts - c, axis=1) - r) <= max(1.0, 0.015 * r)
    return c, r, float(near.sum()) / 72.0


def sphere_candidates(
    image: Any,
    *,
    min_radius_px: float = 12.0,
    max_radius_px: float | None = None,
    roi_px: tuple[int, int, int, int] | None = None,
    max_candidates: int = 6,
    margin_px: float = 8.0,
) -> list[SphereCandidate]:
    """Every plausible sphere outline in an image, best first (the session picks among them).

    Two sources: the shaded blobs of :func:`find_sphere` (a bright sphere on a
    darker background, found at several grey levels) and circles voted by edge
    pixels (OpenCV's ``HOUGH_GRADIENT_ALT`` on Canny edges of a downsampled
    copy: a sphere partly darker than its background, partly saturated or
    partly hidden still leaves arcs of its outline).  Every candidate is scored
    by its edge support (:func:`_edge_support`: the fraction of 72 directions
    with a strong radial grey-level change on the outline, discounted by the
    scatter of those changes about the circle); the same outline found twice
    is kept once.

    Parameters
    ----------
    image : array_like, shape (H, W) or (H, W, C)
    min_radius_px, max_radius_px : float
        Radii searched, px; ``max_radius_px`` None: half the short side of the
        image (or of ``roi_px``).
    roi_px : tuple of int, optional
        ``(u0, v0, u1, v1)``: search only ``image[v0:v1, u0:u1]`` (results in
        full-image px).
    max_candidates : int
    margin_px : float
        See :func:`find_sphere`.

    Returns
    -------
    list of SphereCandidate
        Best first (``score``: edge coverage times circularity), possibly empty.

    Raises
    ------
    ValueError
        For an unusable array (see :func:`as_grey`), or a radius range that is
        empty or not positive.
    """
    grey_full = as_grey(image)
    full_shape = grey_full.shape
    off = np.zeros(2)
    grey = grey_full
    if roi_px is not None:
        u0, v0, u1, v1 = (int(x) for x in roi_px)
        u0, v0 = max(0, u0), max(0, v0)
        u1, v1 = min(full_shape[1], u1), min(full_shape[0], v1)
        if u1 - u0 < 8 or v1 - v0 < 8:
            return []
        grey = grey_full[v0:v1, u0:u1]
        off = np.array([u0, v0], dtype=np.float64)
    h, w = grey.shape
    r_max = 0.5 * min(h, w) if max_radius_px is None else float(max_radius_px)
    r_min = float(min_radius_px)
    if not (r_min > 0 and r_max >= r_min):
        raise ValueError(f"need 0 < min_radius_px <= max_radius_px, got {r_min}, {r_max}")
    # (centre, axes, angle, from a shaded blob, its contour complete), full px
    raw: list[tuple[np.ndarray, np.ndarray, float, bool, bool]] = []
    got = _blob_candidates(grey, r_min, r_max, 0.3)
    if not isinstance(got, DetectFailure):
        blobs, ds_b = got
        for b in blobs:
            # a shaded blob whose contour follows its ellipse all round: that ellipse
            # is the outline (an egg or a long ellipse in a distorted corner too)
            shaded = b.shading >= _MIN_SHADING
            raw.append((b.center * ds_b + (ds_b - 1) / 2.0, b.axes * ds_b, b.angle,
                        shaded, shaded and b.coverage >= _FULL_CONTOUR))
    # circles from edges, on a copy where the largest radius is _HOUGH_MAX_R px
    ds = max(1, int(np.ceil(r_max / _HOUGH_MAX_R)))
    small = grey if ds == 1 else cv2.resize(grey, (w // ds, h // ds), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (5, 5), 1.0)
    lo, hi, _, _ = cv2.minMaxLoc(small)
    if not hi - lo > 1e-6 * max(1.0, abs(hi)):
        return []
    u8 = np.clip((small - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
    gx = cv2.Sobel(u8, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(u8, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    # the gradient's noise: robust scale of the horizontal grey differences
    noise = max(0.5, 1.4826 * _median_u8(np.abs(np.diff(u8[::2, ::2].astype(np.int16),
                                                        axis=1))) / np.sqrt(2.0))
    rs_min = max(_HOUGH_MIN_R, r_min / ds)
    rs_max = r_max / ds
    if rs_max >= rs_min:
        circles = cv2.HoughCircles(u8, cv2.HOUGH_GRADIENT_ALT, 1.5, max(4.0, rs_min),
                                   param1=60, param2=0.5, minRadius=int(np.floor(rs_min)),
                                   maxRadius=int(np.ceil(rs_max)))
        if circles is not None:
            for cu, cv_, cr in circles[0][: 4 * max_candidates]:
                c = np.array([cu, cv_], dtype=np.float64) * ds + (ds - 1) / 2.0
                raw.append((c, np.array([cr, cr], dtype=np.float64) * ds, 0.0, False, False))
    scored: list[tuple[float, bool, np.ndarray, np.ndarray, float]] = []
    for c, ax, ang, shaded, complete in raw:
        r = float(np.sqrt(ax[0] * ax[1]))
        if not (0.8 * r_min <= r <= 1.2 * r_max):
            continue
        cs_, rs_, cov = _refine_and_score(gx, gy, noise, (c - (ds - 1) / 2.0) / ds, r / ds)
        if complete:
            # its own ellipse is the outline (no circle: a long ellipse in a distorted
            # corner fails a circle's refinement), scored by its contour's coverage
            cov = max(cov, 0.95)
        if cov <= 0.0:
            continue
        # a circle from edges, a flat blob, or a shaded blob seen only in part (its
        # ellipse then describes the lit part, not the outline): the refined circle
        shaded = complete or (shaded and cov >= _FULL_OUTLINE)
        if not shaded:
            c = cs_ * ds + (ds - 1) / 2.0
            ax = np.array([rs_, rs_]) * ds
            ang = 0.0
        scored.append((cov, shaded, c, ax, ang))
    # a shaded blob's ellipse describes its outline best: first among equal scores, and
    # it replaces a circle found for the same outline
    scored.sort(key=lambda x: (-x[0], not x[1]))
    kept: list[tuple[float, bool, np.ndarray, np.ndarray, float]] = []
    for item in scored:
        cov, shaded, c, ax, ang = item
        r = float(np.sqrt(ax[0] * ax[1]))
        dup = None
        for j, (_, _, c2, ax2, _) in enumerate(kept):
            r2 = float(np.sqrt(ax2[0] * ax2[1]))
            if (np.linalg.norm(c - c2) < 0.25 * max(r, r2)
                    and abs(r - r2) < 0.2 * max(r, r2)):
                dup = j
                break
        if dup is None:
            kept.append(item)
        elif shaded and not kept[dup][1]:
            kept[dup] = (kept[dup][0], True, c, ax, ang)
    return [_candidate(c + off, ax, ang, cov, cov, full_shape, margin_px, ds)
            for cov, _, c, ax, ang in kept[:max_candidates]]
