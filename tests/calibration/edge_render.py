"""Test-only renderer of shaded, blurred sphere images with an exact outline.

The silhouette is an exact ellipse (centre, semi-axes, angle); inside it the
grey level is Lambertian for a light along the view direction,
``ambient + diffuse * sqrt(1 - rho^2)`` with ``rho`` the elliptic radius, so the
shading falls to ``ambient`` at the limb.  Each pixel is the mean of
``supersample^2`` point samples (pixel centres at integer coordinates, OpenCV
convention); then a Gaussian PSF and noise.  Small and exact enough to measure
edge offsets to a thousandth of a pixel.
"""

from __future__ import annotations

import cv2
import numpy as np


def render(
    shape=(256, 256),
    center=(128.3, 127.6),
    axes=(50.0, 50.0),
    angle_rad=0.0,
    *,
    background=0.08,
    ambient=0.25,
    diffuse=0.6,
    blur_sigma_px=1.0,
    noise_sigma=0.0,
    supersample=8,
    rng=None,
    occluder=None,
    dtype=np.float32,
    clutter=None,
):
    """Render one sphere image.

    occluder: (point, normal, level): pixels whose centre-relative position p has
    (p - point) . normal > 0 are covered by a flat fixture of grey ``level``
    (drawn after the sphere, before the blur).
    clutter: list of (u0, v0, u1, v1, level) bright rectangles drawn under the sphere.
    """
    h, w = shape
    img = np.full((h, w), background, dtype=np.float64)
    if clutter:
        for u0, v0, u1, v1, lev in clutter:
            img[v0:v1, u0:u1] = lev
    a, b = axes
    cu, cv = center
    pad = 3
    u0 = max(0, int(np.floor(cu - max(a, b))) - pad)
    u1 = min(w, int(np.ceil(cu + max(a, b))) + pad + 1)
    v0 = max(0, int(np.floor(cv - max(a, b))) - pad)
    v1 = min(h, int(np.ceil(cv + max(a, b))) + pad + 1)
    s = supersample
    off = (np.arange(s) + 0.5) / s - 0.5
    uu = (np.arange(u0, u1)[:, None] + off[None, :]).ravel()
    vv = (np.arange(v0, v1)[:, None] + off[None, :]).ravel()
    U, V = np.meshgrid(uu, vv)
    c, sn = np.cos(angle_rad), np.sin(angle_rad)
    x = c * (U - cu) + sn * (V - cv)
    y = -sn * (U - cu) + c * (V - cv)
    rho2 = (x / a) ** 2 + (y / b) ** 2
    inside = rho2 < 1.0
    patch = img[v0:v1, u0:u1]
    big = np.repeat(np.repeat(patch, s, axis=0), s, axis=1)
    big = np.where(inside, ambient + diffuse * np.sqrt(np.clip(1.0 - rho2, 0.0, 1.0)), big)
    if occluder is not None:
        (pu, pv), (nu, nv), lev = occluder
        cover = (U - pu) * nu + (V - pv) * nv > 0
        big = np.where(cover, lev, big)
    img[v0:v1, u0:u1] = big.reshape(v1 - v0, s, u1 - u0, s).mean(axis=(1, 3))
    if occluder is not None:
        (pu, pv), (nu, nv), lev = occluder
        Uf, Vf = np.meshgrid(np.arange(w), np.arange(h))
        outside_patch = np.ones((h, w), bool)
        outside_patch[v0:v1, u0:u1] = False
        cover = ((Uf - pu) * nu + (Vf - pv) * nv > 0) & outside_patch
        img[cover] = lev
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
    if noise_sigma > 0:
        rng = rng if rng is not None else np.random.default_rng(0)
        img = img + rng.normal(0.0, noise_sigma, img.shape)
    img = np.clip(img, 0.0, 1.0)
    if dtype == np.uint8:
        return np.rint(img * 255).astype(np.uint8)
    if dtype == np.uint16:
        return np.rint(img * 65535).astype(np.uint16)
    return img.astype(dtype)


def outline_distance(points, center, axes, angle_rad=0.0):
    """Signed normal distance (px) of points from the exact outline ellipse (+ outside)."""
    p = np.asarray(points, dtype=np.float64) - np.asarray(center, dtype=np.float64)
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    x = c * p[:, 0] + s * p[:, 1]
    y = -s * p[:, 0] + c * p[:, 1]
    a, b = axes
    if abs(a - b) < 1e-12:
        return np.hypot(x, y) - a
    # Newton on the foot point parameter for each point (exact normal distance)
    t = np.arctan2(a * y, b * x)
    for _ in range(30):
        ct, st = np.cos(t), np.sin(t)
        ex, ey = a * ct, b * st
        dx, dy = -a * st, b * ct
        f = (ex - x) * dx + (ey - y) * dy
        df = dx * dx + dy * dy + (ex - x) * (-a * ct) + (ey - y) * (-b * st)
        t = t - f / df
    ex, ey = a * np.cos(t), b * np.sin(t)
    d = np.hypot(x - ex, y - ey)
    sign = np.where((x / a) ** 2 + (y / b) ** 2 >= 1.0, 1.0, -1.0)
    return sign * d
