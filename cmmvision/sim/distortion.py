"""The projection error of a sphere's image (the seed paper's figure 7), exactly.

A sphere of radius ``R`` whose centre is at distance ``L`` from a pinhole camera,
at angle ``phi`` off the optical axis, is seen under the tangent cone of half
angle ``rho = asin(R / L)`` around the centre's direction.  The image plane
(at focal distance ``f``) cuts the cone in an ellipse.  By symmetry about the
plane holding the optical axis and the centre's direction, the ellipse's major
axis lies on the radial line through the principal point, and its two ends are
the images of the cone generators in that plane, at field angles
``phi - rho`` and ``phi + rho``: radial distances ``f tan(phi -+ rho)``.  So::

    ellipse centre      r_e = f (tan(phi + rho) + tan(phi - rho)) / 2
    image of the centre r_c = f tan(phi)
    error               e   = r_e - r_c      (radial, outward)

exactly (valid while ``phi + rho < 90 deg``, i.e. the section is an ellipse).
Expanding in ``rho`` gives ``e = f rho^2 tan(phi) sec^2(phi) + O(rho^4)``, the
paper's second-order estimate ``f (R/L)^2 tan(phi) sec^2(phi)``.

The map follows the paper: sphere centres ``Z (tan tx, tan ty, 1)`` in the plane
``Z = distance`` for horizontal and vertical field angles ``tx, ty``; then
``tan(phi) = sqrt(tan^2 tx + tan^2 ty)`` and ``L = Z sqrt(1 + tan^2 phi)``.
The error depends on the lens only through ``f``: it is the pinhole geometry
of the sphere, with no lens distortion.

:func:`camera_distortion_map` is the same map for a real camera (``camera.yaml``):
the distance between the centre of the best-fit ellipse of the exact *captured*
outline (lens distortion included, :func:`cmmvision.sim.spheres.exact_ellipse_px`)
and ``cv2.projectPoints`` of the centre, over the grid points whose silhouette
lies inside the image.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from cmmvision.camera import Camera
from cmmvision.fileio import atomic_open

__all__ = [
    "DistortionMap",
    "camera_distortion_map",
    "distortion_map",
    "draw_map_png",
    "projection_error_mm",
    "second_order_error_mm",
    "write_map_csv",
]


def projection_error_mm(radius_mm: float, distance_mm: Any, phi_rad: Any,
                        focal_mm: float) -> np.ndarray:
    """Exact distance on the sensor between the ellipse centre and the centre's image, mm.

    Parameters
    ----------
    radius_mm : float
        Sphere radius ``R``.
    distance_mm : array_like
        Distance ``L`` from the camera centre to the sphere centre (> R).
    phi_rad : array_like
        Angle of the centre off the optical axis, rad.
    focal_mm : float

    Returns
    -------
    ndarray
        ``f ((tan(phi + rho) + tan(phi - rho)) / 2 - tan(phi))``, ``rho = asin(R / L)``;
        NaN where ``phi + rho >= pi / 2`` (the silhouette is no ellipse).
    """
    L = np.asarray(distance_mm, dtype=np.float64)
    phi = np.abs(np.asarray(phi_rad, dtype=np.float64))
    if np.any(L <= radius_mm):
        raise ValueError("distance_mm must exceed radius_mm (the camera is outside the sphere)")
    rho = np.arcsin(radius_mm / L)
    # tan(a+b) + tan(a-b) - 2 tan(a) = 2 tan(a) tan(b)^2 sec(a)^2 / (1 - tan(a)^2 tan(b)^2),
    # which is free of the cancellation of the direct difference for small rho
    ta, tb = np.tan(phi), np.tan(rho)
    denom = 1.0 - (ta * tb) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        e = focal_mm * ta * tb**2 * (1.0 + ta**2) / denom
    return np.where((phi + rho < np.pi / 2) & (denom > 0), e, np.nan)


def second_order_error_mm(radius_mm: float, distance_mm: Any, phi_rad: Any,
                          focal_mm: float) -> np.ndarray:
    """The paper's estimate ``f (R/L)^2 tan(phi) sec^2(phi)``, mm."""
    L = np.asarray(distance_mm, dtype=np.float64)
    phi = np.abs(np.asarray(phi_rad, dtype=np.float64))
    return focal_mm * (radius_mm / L) ** 2 * np.tan(phi) / np.cos(phi) ** 2


@dataclass(frozen=True)
class DistortionMap:
    """The projection error over a grid of field angles.

    Parameters
    ----------
    radius_mm, distance_mm, focal_mm : float
        Sphere radius, the plane ``Z = distance_mm``, focal length.
    tx_deg : ndarray, shape (n,)
        Horizontal field angles.
    ty_deg : ndarray, shape (m,)
        Vertical field angles.
    error_um : ndarray, shape (m, n)
        ``error_um[j, i]`` at ``(tx_deg[i], ty_deg[j])``, micrometres.
    note : str
        What the map is of (shown on the plot), e.g. "pinhole" or a camera file.
    """

    radius_mm: float
    distance_mm: float
    focal_mm: float
    tx_deg: np.ndarray
    ty_deg: np.ndarray
    error_um: np.ndarray
    note: str = "pinhole camera (no lens distortion)"

    @property
    def mean_um(self) -> float:
        return float(np.nanmean(self.error_um))

    @property
    def max_um(self) -> float:
        return float(np.nanmax(self.error_um))

    def argmax_deg(self) -> tuple[float, float]:
        j, i = np.unravel_index(int(np.nanargmax(self.error_um)), self.error_um.shape)
        return float(self.tx_deg[i]), float(self.ty_deg[j])


def distortion_map(radius_mm: float, distance_mm: float, focal_mm: float,
                   fov_deg: float = 45.0, step_deg: float = 1.0) -> DistortionMap:
    """The exact projection error for centres ``Z (tan tx, tan ty, 1)``, tx, ty in [-fov, fov].

    Raises
    ------
    ValueError
        For non-positive sizes, a step that does not fit, or a field angle >= 90 deg.
    """
    for name, v in (("radius_mm", radius_mm), ("distance_mm", distance_mm),
                    ("focal_mm", focal_mm), ("step_deg", step_deg)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be positive, got {v}")
    if not 0 < fov_deg < 90:
        raise ValueError(f"fov_deg must be in (0, 90), got {fov_deg}")
    if distance_mm <= radius_mm:
        raise ValueError("distance_mm must exceed radius_mm")
    k = int(np.floor(fov_deg / step_deg + 1e-9))
    angles = np.arange(-k, k + 1) * step_deg
    tx, ty = np.meshgrid(np.deg2rad(angles), np.deg2rad(angles))
    tan_phi = np.hypot(np.tan(tx), np.tan(ty))
    L = distance_mm * np.sqrt(1.0 + tan_phi**2)
    err = projection_error_mm(radius_mm, L, np.arctan(tan_phi), focal_mm) * 1e3
    return DistortionMap(float(radius_mm), float(distance_mm), float(focal_mm),
                         angles.copy(), angles.copy(), err)


def camera_distortion_map(camera: Camera, radius_mm: float, distance_mm: float,
                          fov_deg: float = 45.0, step_deg: float = 5.0,
                          progress: Any = None) -> DistortionMap:
    """The projection error of a real camera (distortion included) over the field.

    Parameters
    ----------
    camera : cmmvision.camera.Camera
        Needs ``pixel_size_mm`` (the error is reported in micrometres on the sensor).
    radius_mm, distance_mm, fov_deg, step_deg : float
        As :func:`distortion_map`.
    progress : callable, optional
        ``progress(iterable, total=..., desc=...)`` wrapping the grid rows.

    Returns
    -------
    DistortionMap
        NaN where the silhouette is not wholly inside the image; ``focal_mm`` is
        the camera's.
    """
    from cmmvision.sim.spheres import exact_ellipse_px, exact_outline_px, true_center_px

    focal_mm = camera.focal_mm
    if camera.pixel_size_mm is None or focal_mm is None:
        raise ValueError("the camera needs pixel_size_mm for a map in micrometres")
    base = distortion_map(radius_mm, distance_mm, float(focal_mm), fov_deg, step_deg)
    err = np.full(base.error_um.shape, np.nan)
    rows = range(len(base.ty_deg))
    wrap = progress or (lambda it, **_: it)
    for j in wrap(rows, total=len(base.ty_deg), desc="field rows"):
        for i, tx in enumerate(base.tx_deg):
            ty = base.ty_deg[j]
            c = distance_mm * np.array([np.tan(np.deg2rad(tx)), np.tan(np.deg2rad(ty)), 1.0])
            pts = exact_outline_px(camera, c, 2 * radius_mm, 64, uniform="angle")
            if (pts.min() < 0 or pts[:, 0].max() > camera.width - 1
                    or pts[:, 1].max() > camera.height - 1):
                continue
            ell = exact_ellipse_px(camera, c, 2 * radius_mm, 360)
            d_px = float(np.hypot(*(ell.center_px - true_center_px(camera, c))))
            err[j, i] = d_px * camera.pixel_size_mm * 1e3
    return DistortionMap(base.radius_mm, base.distance_mm, base.focal_mm, base.tx_deg,
                         base.ty_deg, err, note="camera with its lens distortion")


def write_map_csv(path: str | Path, m: DistortionMap) -> Path:
    """docs/formats/simulator.md: ``tx_deg,ty_deg,error_um``, one row per grid point.

    Grid points without a value (NaN: outside a camera's image) are left out.
    """
    p = Path(path)
    with atomic_open(p, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["tx_deg", "ty_deg", "error_um"])
        for j, ty in enumerate(m.ty_deg):
            for i, tx in enumerate(m.tx_deg):
                if not np.isfinite(m.error_um[j, i]):
                    continue  # outside the image (camera maps)
                w.writerow([repr(round(float(tx), 6)), repr(round(float(ty), 6)),
                            f"{m.error_um[j, i]:.6f}"])
    return p


def draw_map_png(m: DistortionMap, *, cell_px: int | None = None) -> np.ndarray:
    """A heat map of the error with axes, ticks, labels and a colour bar (BGR uint8 image).

    Drawn with OpenCV only (``cv2.applyColorMap`` and ``cv2.putText``): ``ty`` grows
    upward, as in the paper's plots.
    """
    import cv2

    n, mrows = len(m.tx_deg), len(m.ty_deg)
    cell = cell_px or max(2, int(np.ceil(540 / max(n, mrows))))
    w, h = n * cell, mrows * cell
    lo, hi = 0.0, max(m.max_um, 1e-12)
    norm = np.nan_to_num((m.error_um - lo) / (hi - lo), nan=0.0)
    grid = np.flipud(np.clip(norm * 255, 0, 255).astype(np.uint8))  # ty up
    heat = cv2.applyColorMap(cv2.resize(grid, (w, h), interpolation=cv2.INTER_NEAREST),
                             cv2.COLORMAP_VIRIDIS)
    missing = np.flipud(~np.isfinite(m.error_um)).astype(np.uint8)
    if missing.any():  # grid points outside a camera's image: grey
        heat[cv2.resize(missing, (w, h), interpolation=cv2.INTER_NEAREST) > 0] = (190, 190, 190)
    left, top, right, bottom = 90, 60, 150, 70
    canvas = np.full((top + h + bottom, left + w + right, 3), 255, np.uint8)
    canvas[top:top + h, left:left + w] = heat
    black = (0, 0, 0)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.rectangle(canvas, (left - 1, top - 1), (left + w, top + h), black, 1)

    def x_of(deg: float) -> int:
        return int(round(left + (deg - m.tx_deg[0]) / (m.tx_deg[-1] - m.tx_deg[0] or 1)
                         * (w - cell) + cell / 2))

    def y_of(deg: float) -> int:
        return int(round(top + h - cell / 2 - (deg - m.ty_deg[0])
                         / (m.ty_deg[-1] - m.ty_deg[0] or 1) * (h - cell)))

    span = m.tx_deg[-1] - m.tx_deg[0]
    step = next(s for s in (1, 2, 5, 10, 15, 30, 45, 90) if span / s <= 8)
    ticks = np.arange(np.ceil(m.tx_deg[0] / step) * step, m.tx_deg[-1] + 1e-9, step)
    for t in ticks:
        x = x_of(float(t))
        cv2.line(canvas, (x, top + h), (x, top + h + 6), black, 1)
        label = f"{t:g}"
        (tw, th), _ = cv2.getTextSize(label, font, 0.45, 1)
        cv2.putText(canvas, label, (x - tw // 2, top + h + 22), font, 0.45, black, 1,
                    cv2.LINE_AA)
        y = y_of(float(t))
        cv2.line(canvas, (left - 6, y), (left, y), black, 1)
        cv2.putText(canvas, label, (left - 12 - tw, y + th // 2), font, 0.45, black, 1,
                    cv2.LINE_AA)
    cv2.putText(canvas, "tx (deg)", (left + w // 2 - 35, top + h + 50), font, 0.55, black, 1,
                cv2.LINE_AA)
    cv2.putText(canvas, "ty", (15, top + h // 2 - 8), font, 0.55, black, 1, cv2.LINE_AA)
    cv2.putText(canvas, "(deg)", (8, top + h // 2 + 14), font, 0.45, black, 1, cv2.LINE_AA)
    title = (f"projection error (um): R = {m.radius_mm:g} mm, Z = {m.distance_mm:g} mm, "
             f"f = {m.focal_mm:g} mm")
    cv2.putText(canvas, title, (left, 25), font, 0.5, black, 1, cv2.LINE_AA)
    cv2.putText(canvas, f"{m.note}; mean {m.mean_um:.4g} um, max {m.max_um:.4g} um",
                (left, 47), font, 0.45, black, 1, cv2.LINE_AA)
    # colour bar
    bx, bw = left + w + 25, 22
    ramp = np.linspace(255, 0, h).astype(np.uint8)[:, None].repeat(bw, axis=1)
    canvas[top:top + h, bx:bx + bw] = cv2.applyColorMap(ramp, cv2.COLORMAP_VIRIDIS)
    cv2.rectangle(canvas, (bx - 1, top - 1), (bx + bw, top + h), black, 1)
    for q in np.linspace(0, 1, 6):
        y = int(round(top + h - 1 - q * (h - 1)))
        cv2.line(canvas, (bx + bw, y), (bx + bw + 5, y), black, 1)
        cv2.putText(canvas, f"{lo + q * (hi - lo):.3g}", (bx + bw + 8, y + 5), font, 0.42,
                    black, 1, cv2.LINE_AA)
    cv2.putText(canvas, "um", (bx, top - 10), font, 0.45, black, 1, cv2.LINE_AA)
    return canvas
