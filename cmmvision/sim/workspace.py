"""Synthetic workspace camera frames: a scene ray-cast with open3d.

The camera sits at the calibration's pose (``X_cam = R @ X_cmm + T``, docs/formats/index.md
section 3) and looks at the CMM table (the plane ``z = 0``, lightly textured), at
solid objects with matte (Lambert) shading, at the machine's moving parts (any
extra bodies) and at printed fiducial markers: the ``cv2.aruco`` marker image is
looked up texel by texel where a ray meets the marker's square (a "sticker" quad
with a white quiet zone around the black square).

Every pixel's ray goes through :meth:`cmmvision.camera.Camera.rays`, so the lens
distortion is that of the camera model.  Evaluating the tight Newton
undistortion on 1.3 million pixels takes seconds, so the renderer evaluates it
on a grid every ``ray_grid_px`` pixels and interpolates the normalized ray
coordinates with a bicubic spline; the test suite checks that the interpolated
rays re-project to their pixels within 1e-3 px.

Anti-aliasing is adaptive: a first pass shades one ray per pixel; pixels whose
surface, marker texel or shade differs from a neighbour (and their own
neighbours, for edges that only clip a pixel's corner) are shaded again with
``supersample x supersample`` rays (an n-rooks pattern, :func:`subsample_offsets`)
and averaged, which gives the sub-pixel edge
positions a corner detector needs at a fraction of the cost of supersampling
everything.  Rendering a 1280x1024 frame takes well under a second.

The ray casting runs in the camera frame (rays from the origin) in open3d's
float32; hit points on markers and on the table are recomputed in float64 from
the exact plane equations, so marker texels land where the marker really is.

open3d is imported inside the functions that need it (its import is slow).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import trimesh

from cmmvision.camera import Camera
from cmmvision.frames import RigidTransform
from cmmvision.tracking.markers import aruco_dictionary

if TYPE_CHECKING:
    from cmmvision.collision.machine import MachineModel
    from cmmvision.collision.scene import Scene

TABLE_INDEX = 0
"""Value of :attr:`WorkspaceFrame.body_index` for pixels that see the table."""
NOTHING_INDEX = -1
"""Value of :attr:`WorkspaceFrame.body_index` for pixels that see nothing (background)."""


def marker_texture(dictionary: str, marker_id: int) -> np.ndarray:
    """The marker's cells, one texel per cell, including the 1-cell black border.

    Returns
    -------
    ndarray, shape (n + 2, n + 2), uint8
        0 (black) or 255 (white); row 0 is the top of the printed marker.
    """
    d = aruco_dictionary(dictionary)
    n = int(d.markerSize) + 2
    if not 0 <= int(marker_id) < int(d.bytesList.shape[0]):
        raise ValueError(f"marker id {marker_id} is not in {dictionary}")
    return cv2.aruco.generateImageMarker(d, int(marker_id), n, borderBits=1)


@dataclass(frozen=True)
class MarkerDecal:
    """A printed marker stuck somewhere in the scene.

    Parameters
    ----------
    dictionary : str
        ``cv2.aruco`` predefined dictionary name.
    marker_id : int
    size_mm : float
        Edge length of the black square, mm.
    marker2cmm : RigidTransform
        Marker frame (OpenCV's: origin at the square's centre, x right, y toward the
        top of the printed image, z out of the face) in CMM coordinates.
    margin_mm : float or None
        Width of the white quiet zone around the square, mm (default ``size_mm / 4``).
    """

    dictionary: str
    marker_id: int
    size_mm: float
    marker2cmm: RigidTransform
    margin_mm: float | None = None

    @property
    def quiet_half_mm(self) -> float:
        margin = self.size_mm / 4 if self.margin_mm is None else float(self.margin_mm)
        return self.size_mm / 2 + margin

    def corners_mm(self) -> np.ndarray:
        """Black-square corners in CMM coordinates, cv2.aruco order, shape (4, 3), mm."""
        h = self.size_mm / 2
        local = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
        return self.marker2cmm.apply(local)


@dataclass(frozen=True)
class Body:
    """A solid in the scene: a mesh in its own frame and where it is.

    Parameters
    ----------
    name : str
    mesh : trimesh.Trimesh
        In the body frame, mm.
    pose : RigidTransform
        ``body2cmm``.
    albedo : float
        Matte reflectance, 0..1.
    """

    name: str
    mesh: trimesh.Trimesh
    pose: RigidTransform = field(default_factory=RigidTransform.identity)
    albedo: float = 0.5


@dataclass(frozen=True)
class WorkspaceFrame:
    """A rendered frame and its ground truth.

    Attributes
    ----------
    image : ndarray, shape (H, W), uint8
        The captured grey image (with noise).
    body_index : ndarray, shape (H, W), int32
        What the pixel centre's ray meets first: ``-1`` nothing, ``0`` the table,
        ``i + 1`` the i-th body of :attr:`names`.
    depth_mm : ndarray, shape (H, W), float64
        Camera-frame z of that point, mm (``inf`` for nothing).
    names : tuple of str
        Body names, in the order of ``body_index - 1``.
    radiance : ndarray, shape (H, W), float64, or None
        The anti-aliased shade before exposure, blur and noise (0..1), kept so that
        :meth:`WorkspaceRenderer.render_moving` can draw moving parts over it.
    """

    image: np.ndarray
    body_index: np.ndarray
    depth_mm: np.ndarray
    names: tuple[str, ...]
    radiance: np.ndarray | None = field(default=None, repr=False)


@dataclass
class _Shaded:
    value: np.ndarray  # (N,) intensity 0..1
    index: np.ndarray  # (N,) int32 body index
    code: np.ndarray  # (N,) int64: index and marker texel, for edge detection
    depth: np.ndarray  # (N,) camera z, mm


class WorkspaceRenderer:
    """Ray-cast frames of a workspace seen by one camera.

    Parameters
    ----------
    camera : Camera
    cmm2camera : RigidTransform
        ``X_cam = R @ X_cmm + T``.
    table_albedo : float
        Reflectance of the table plane ``z = 0``.
    table_texture : float
        Relative amplitude of the table's smooth texture (0 for a plain table).
    table_half_extent_mm : float or None
        The table is the square ``|x - cx|, |y - cy| <= half`` around ``table_center_mm``;
        None for an infinite plane.
    light_cmm : array_like, shape (3,)
        Direction toward a distant light, CMM frame.
    ambient : float
        Ambient fraction of the shading, 0..1.
    supersample : int
        Rays per pixel side on edge pixels (1 turns anti-aliasing off).
    ray_grid_px : int
        Step of the grid on which the exact undistortion is evaluated.
    """

    def __init__(
        self,
        camera: Camera,
        cmm2camera: RigidTransform,
        *,
        table_albedo: float = 0.62,
        table_texture: float = 0.06,
        table_center_mm: Sequence[float] = (0.0, 0.0),
        table_half_extent_mm: float | None = None,
        light_cmm: Sequence[float] = (0.35, -0.25, 1.0),
        ambient: float = 0.45,
        supersample: int = 4,
        ray_grid_px: int = 8,
    ) -> None:
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        self.camera = camera
        self.cmm2camera = cmm2camera
        self.table_albedo = float(table_albedo)
        self.table_texture = float(table_texture)
        self.table_center_mm = np.asarray(table_center_mm, dtype=np.float64)
        self.table_half_extent_mm = table_half_extent_mm
        light = np.asarray(light_cmm, dtype=np.float64)
        self.light_cam = cmm2camera.apply_vectors(light / np.linalg.norm(light))
        self.ambient = float(ambient)
        self.supersample = int(supersample)
        # The table plane in the camera frame: n . X = d.
        self._table_n = cmm2camera.rotation[:, 2].copy()
        self._table_d = float(self._table_n @ cmm2camera.translation)
        self._build_ray_spline(int(ray_grid_px))
        self._ranges: tuple[np.ndarray, ...] | None = None
        self._tex_map = _table_texture_map(self.table_texture)

    # ---------------------------------------------------------------- rays
    def _build_ray_spline(self, step: int) -> None:
        from scipy.interpolate import RectBivariateSpline

        cam = self.camera
        us = np.arange(-2.0 * step, cam.width + 2.0 * step, step, dtype=np.float64)
        vs = np.arange(-2.0 * step, cam.height + 2.0 * step, step, dtype=np.float64)
        gu, gv = np.meshgrid(us, vs)
        n = cam.undistort_points(np.column_stack([gu.ravel(), gv.ravel()]))
        if not np.all(np.isfinite(n)):
            raise ValueError("the camera's distortion cannot be inverted over the whole image")
        nx = n[:, 0].reshape(gu.shape)
        ny = n[:, 1].reshape(gu.shape)
        px = np.arange(cam.width, dtype=np.float64)
        py = np.arange(cam.height, dtype=np.float64)
        self._norm = np.stack(
            [RectBivariateSpline(vs, us, nx, kx=3, ky=3)(py, px),
             RectBivariateSpline(vs, us, ny, kx=3, ky=3)(py, px)], axis=-1
        )
        d = np.concatenate([self._norm.reshape(-1, 2), np.ones((cam.width * cam.height, 1))],
                           axis=1)
        self._pixel_dirs = d / np.linalg.norm(d, axis=1, keepdims=True)

    def rays_px(self, u_px: np.ndarray, v_px: np.ndarray) -> np.ndarray:
        """Unit camera-frame rays through captured pixels ``(u, v)``, shape (N, 3).

        Bilinear interpolation of the per-pixel normalized coordinates (which come
        from the bicubic spline of the exact undistortion); on a one-pixel scale the
        map is smooth enough that this adds well under 1e-4 px (tested: below 1e-3 px).
        """
        u = np.asarray(u_px, dtype=np.float64).ravel()
        v = np.asarray(v_px, dtype=np.float64).ravel()
        h, w = self.camera.height, self.camera.width
        i0 = np.clip(np.floor(v).astype(np.int64), 0, h - 2)
        j0 = np.clip(np.floor(u).astype(np.int64), 0, w - 2)
        fv = (v - i0)[:, None]
        fu = (u - j0)[:, None]
        g = self._norm
        xy = ((1 - fv) * ((1 - fu) * g[i0, j0] + fu * g[i0, j0 + 1])
              + fv * ((1 - fu) * g[i0 + 1, j0] + fu * g[i0 + 1, j0 + 1]))
        d = np.column_stack([xy, np.ones(len(xy))])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    # ------------------------------------------------------------- shading
    def _table_albedo(self, p_cmm: np.ndarray) -> np.ndarray:
        if self.table_texture <= 0 or not len(p_cmm):
            return np.full(len(p_cmm), self.table_albedo)
        # Texture map: 2 mm texels, repeating every 1024 mm; bilinear lookup.
        m = p_cmm[:, :2] / _TEX_MM
        f = np.floor(m)
        fr = m - f
        i = f.astype(np.int64) % _TEX_N
        i1 = (i + 1) % _TEX_N
        t = self._tex_map
        a, b = fr[:, 0], fr[:, 1]
        x0, x1, y0, y1 = i[:, 0], i1[:, 0], i[:, 1], i1[:, 1]
        val = ((1 - b) * ((1 - a) * t[y0, x0] + a * t[y0, x1])
               + b * ((1 - a) * t[y1, x0] + a * t[y1, x1]))
        return self.table_albedo * val

    def _shade(self, dirs: np.ndarray, setup: _Setup) -> _Shaded:
        o3d = _open3d()
        n_rays = len(dirs)
        rays = np.zeros((n_rays, 6), dtype=np.float32)
        rays[:, 3:] = dirs
        t_obj = np.full(n_rays, np.inf)
        index = np.full(n_rays, NOTHING_INDEX, dtype=np.int32)
        normal = np.zeros((n_rays, 3))
        albedo = np.zeros(n_rays)
        code = np.full(n_rays, -1, dtype=np.int64)
        if setup.scene is not None:
            hit = setup.scene.cast_rays(o3d.core.Tensor(rays))
            t = hit["t_hit"].numpy().astype(np.float64)
            gid = hit["geometry_ids"].numpy().astype(np.int64)
            ok = np.isfinite(t)
            t_obj[ok] = t[ok]
            body = np.where(ok, gid, -1)
            index[ok] = (body[ok] + 1).astype(np.int32)
            normal[ok] = hit["primitive_normals"].numpy()[ok]
            albedo[ok] = setup.albedo[body[ok]]
            code[ok] = 2 * (body[ok] + 1)
        # The table plane, exact in float64.
        denom = dirs @ self._table_n
        with np.errstate(divide="ignore", invalid="ignore"):
            t_tab = np.where(denom < -1e-12, self._table_d / denom, np.inf)
        t_tab[t_tab <= 0] = np.inf
        p_tab_cmm = self.cmm2camera.inverse().apply(
            np.where(np.isfinite(t_tab)[:, None], dirs * np.nan_to_num(t_tab, posinf=0)[:, None], 0)
        ) if n_rays else np.zeros((0, 3))
        if self.table_half_extent_mm is not None and n_rays:
            off = np.abs(p_tab_cmm[:, :2] - self.table_center_mm)
            t_tab[np.any(off > self.table_half_extent_mm, axis=1)] = np.inf
        on_table = t_tab < t_obj
        t_obj = np.where(on_table, t_tab, t_obj)
        index[on_table] = TABLE_INDEX
        normal[on_table] = self._table_n
        albedo[on_table] = self._table_albedo(p_tab_cmm[on_table])
        code[on_table] = 0
        # Markers: exact plane intersection, texel lookup.
        for k, m in enumerate(setup.markers):
            r_m2c = self.cmm2camera.rotation @ m.marker2cmm.rotation
            o_m = self.cmm2camera.apply(m.marker2cmm.translation)
            n_m = r_m2c[:, 2]
            # Cull to the rays within the cone around the marker's quiet zone.
            dist = float(np.linalg.norm(o_m))
            cos_cone = np.cos(min(np.arctan2(m.quiet_half_mm * 1.5, dist) * 1.05, np.pi / 2))
            idx = np.nonzero(dirs @ (o_m / dist) >= cos_cone)[0]
            if not len(idx):
                continue
            dn = dirs[idx] @ n_m
            with np.errstate(divide="ignore", invalid="ignore"):
                t_m = (n_m @ o_m) / dn
            cand = (dn < -1e-9) & (t_m > 0) & (t_m <= t_obj[idx] + setup.marker_tolerance_mm)
            idx = idx[cand]
            t_m = t_m[cand]
            if not len(idx):
                continue
            local = (dirs[idx] * t_m[:, None] - o_m) @ r_m2c
            half_q = m.quiet_half_mm
            inside = (np.abs(local[:, 0]) <= half_q) & (np.abs(local[:, 1]) <= half_q)
            idx = idx[inside]
            t_m = t_m[inside]
            local = local[inside]
            tex = setup.textures[k]
            cells = tex.shape[0]
            s = m.size_mm
            col = np.floor((local[:, 0] + s / 2) / s * cells).astype(np.int64)
            row = np.floor((s / 2 - local[:, 1]) / s * cells).astype(np.int64)
            in_sq = (col >= 0) & (col < cells) & (row >= 0) & (row < cells)
            white = np.ones(len(idx), dtype=bool)
            white[in_sq] = tex[row[in_sq], col[in_sq]] > 127
            t_obj[idx] = t_m
            normal[idx] = n_m
            albedo[idx] = np.where(white, 0.88, 0.05)
            code[idx] = 2 * (1000 + k) + white
            # A marker on a body keeps the body's index (it is part of it).
        lam = np.abs(normal @ self.light_cam)
        value = albedo * (self.ambient + (1.0 - self.ambient) * lam)
        value[index == NOTHING_INDEX] = 0.08
        depth = t_obj * dirs[:, 2]
        return _Shaded(value, index, code, depth)

    def _setup(self, bodies: Sequence[Body], markers: Sequence[MarkerDecal]) -> _Setup:
        o3d = _open3d()
        scene = None
        albedo = np.zeros(max(len(bodies), 1))
        if bodies:
            scene = o3d.t.geometry.RaycastingScene()
            for i, b in enumerate(bodies):
                body2cam = self.cmm2camera @ b.pose
                v = body2cam.apply(np.asarray(b.mesh.vertices, dtype=np.float64))
                gid = scene.add_triangles(
                    o3d.core.Tensor(v.astype(np.float32)),
                    o3d.core.Tensor(np.asarray(b.mesh.faces, dtype=np.uint32)),
                )
                if gid != i:  # pragma: no cover - open3d numbers geometries 0, 1, ...
                    raise RuntimeError("unexpected open3d geometry id")
                albedo[i] = b.albedo
        textures = [marker_texture(m.dictionary, m.marker_id) for m in markers]
        return _Setup(scene, albedo, list(markers), textures)

    # -------------------------------------------------------------- render
    def render(
        self,
        bodies: Sequence[Body] = (),
        markers: Sequence[MarkerDecal] = (),
        *,
        noise_sigma: float = 1.0,
        blur_sigma_px: float = 0.5,
        exposure: float = 255.0,
        rng: np.random.Generator | None = None,
    ) -> WorkspaceFrame:
        """Render one frame.

        Parameters
        ----------
        bodies : sequence of Body
            Objects and machine parts (their meshes need not be closed).
        markers : sequence of MarkerDecal
            Printed markers; a marker within 0.5 mm in front of or behind the surface
            under it is drawn on that surface.
        noise_sigma : float
            Standard deviation of the additive Gaussian noise, grey levels.
        blur_sigma_px : float
            Gaussian lens blur, px (0 for none).
        exposure : float
            Grey level of a white Lambert surface facing the light.
        rng : numpy Generator, optional
            For the noise (default: seeded 0).

        Returns
        -------
        WorkspaceFrame
        """
        rng = np.random.default_rng(0) if rng is None else rng
        cam = self.camera
        setup = self._setup(bodies, markers)
        first = self._shade(self._pixel_dirs, setup)
        h, w = cam.height, cam.width
        value = first.value.reshape(h, w).copy()
        code = first.code.reshape(h, w)
        if self.supersample > 1:
            rows, cols = _edge_pixels(((code, 0.0), (value, 0.02)))
            if len(rows):
                ss = self.supersample
                su, sv = _subsamples(rows, cols, ss)
                sub = self._shade(self.rays_px(su, sv), setup)
                value[rows, cols] = sub.value.reshape(-1, ss * ss).mean(axis=1)
        return WorkspaceFrame(
            image=_capture(value, exposure, blur_sigma_px, noise_sigma, rng),
            body_index=first.index.reshape(h, w),
            depth_mm=first.depth.reshape(h, w),
            names=tuple(b.name for b in bodies),
            radiance=value,
        )

    def render_moving(
        self,
        base: WorkspaceFrame,
        moving: Sequence[Body],
        *,
        noise_sigma: float = 1.0,
        blur_sigma_px: float = 0.5,
        exposure: float = 255.0,
        rng: np.random.Generator | None = None,
    ) -> WorkspaceFrame:
        """Draw moving bodies (the machine at a position) over a rendered static frame.

        Only the rays inside the moving bodies' projected bounding rectangle are
        cast; a pixel takes a moving body's shade where it is nearer than the base
        frame's surface.  Edge pixels are supersampled against the moving bodies
        and blended with the base radiance by their covered fraction.  Much faster
        than :meth:`render` for a machine moving over a static scene (a live
        simulated camera).  Moving bodies cast no light changes on the static scene
        (the renderer has no shadows anyway).

        Parameters
        ----------
        base : WorkspaceFrame
            From :meth:`render` of the static scene (it must carry ``radiance``).
        moving : sequence of Body
        noise_sigma, blur_sigma_px, exposure, rng
            As for :meth:`render`.

        Returns
        -------
        WorkspaceFrame
            Moving bodies numbered after the base frame's names.
        """
        if base.radiance is None:
            raise ValueError("the base frame has no radiance (render it with render())")
        rng = np.random.default_rng(0) if rng is None else rng
        value = base.radiance.copy()
        index = base.body_index.copy()
        depth = base.depth_mm.copy()
        rect = self._rectangle(moving)
        if rect is not None:
            o3d = _open3d()
            i0, i1, j0, j1 = rect
            scene = o3d.t.geometry.RaycastingScene()
            albedo = np.array([b.albedo for b in moving])
            for b in moving:
                v = (self.cmm2camera @ b.pose).apply(np.asarray(b.mesh.vertices, dtype=np.float64))
                scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                                    o3d.core.Tensor(np.asarray(b.mesh.faces, dtype=np.uint32)))
            hh, ww = i1 - i0, j1 - j0
            dirs = self._pixel_dirs.reshape(self.camera.height, self.camera.width, 3)[
                i0:i1, j0:j1].reshape(-1, 3)
            base_depth = depth[i0:i1, j0:j1].reshape(-1)

            def cast(d: np.ndarray, limit: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray, np.ndarray]:
                rays = np.zeros((len(d), 6), dtype=np.float32)
                rays[:, 3:] = d
                hit = scene.cast_rays(o3d.core.Tensor(rays))
                t = hit["t_hit"].numpy().astype(np.float64)
                z = t * d[:, 2]
                ok = np.isfinite(t) & (z < limit)
                gid = hit["geometry_ids"].numpy().astype(np.int64)
                nrm = hit["primitive_normals"].numpy().astype(np.float64)
                shade = np.zeros(len(d))
                if ok.any():
                    lam = np.abs(nrm[ok] @ self.light_cam)
                    shade[ok] = albedo[gid[ok]] * (self.ambient + (1 - self.ambient) * lam)
                return ok, shade, z, gid

            ok, shade, z, gid = cast(dirs, base_depth)
            ok2 = ok.reshape(hh, ww)
            sub_v = value[i0:i1, j0:j1]
            sub_v[ok2] = shade.reshape(hh, ww)[ok2]
            idx = index[i0:i1, j0:j1]
            idx[ok2] = (len(base.names) + 1 + gid.reshape(hh, ww))[ok2]
            dep = depth[i0:i1, j0:j1]
            dep[ok2] = z.reshape(hh, ww)[ok2]
            if self.supersample > 1 and ok.any():
                code = np.where(ok2, gid.reshape(hh, ww), -1)
                rows, cols = _edge_pixels(((code, 0.0),))
                if len(rows):
                    ss = self.supersample
                    su, sv = _subsamples(rows, cols, ss, i0, j0)
                    limit = np.repeat(base.depth_mm[i0:i1, j0:j1][rows, cols], ss * ss)
                    s_ok, s_shade, _, _ = cast(self.rays_px(su, sv), limit)
                    s_ok = s_ok.reshape(-1, ss * ss)
                    s_shade = s_shade.reshape(-1, ss * ss)
                    frac = s_ok.mean(axis=1)
                    hit_mean = np.where(frac > 0, (s_shade * s_ok).sum(axis=1)
                                        / np.maximum(s_ok.sum(axis=1), 1), 0.0)
                    under = base.radiance[i0:i1, j0:j1][rows, cols]
                    sub_v[rows, cols] = frac * hit_mean + (1 - frac) * under
        return WorkspaceFrame(
            image=_capture(value, exposure, blur_sigma_px, noise_sigma, rng),
            body_index=index, depth_mm=depth,
            names=base.names + tuple(b.name for b in moving), radiance=value)

    def _rectangle(self, bodies: Sequence[Body]) -> tuple[int, int, int, int] | None:
        """Pixel rows/cols ``(i0, i1, j0, j1)`` that may see any of the bodies, or None."""
        if not bodies:
            return None
        if self._ranges is None:
            n = self._norm
            self._ranges = (n[..., 0].min(axis=0), n[..., 0].max(axis=0),
                            n[..., 1].min(axis=1), n[..., 1].max(axis=1))
        cx0, cx1, ry0, ry1 = self._ranges
        pts = []
        for b in bodies:
            lo, hi = np.asarray(b.mesh.bounds[0], float), np.asarray(b.mesh.bounds[1], float)
            c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                          for z in (lo[2], hi[2])])
            pts.append(_clip_front((self.cmm2camera @ b.pose).apply(c)))
        cam_pts = np.vstack(pts)
        if len(cam_pts) == 0:
            return None
        xy = cam_pts[:, :2] / cam_pts[:, 2:3]
        grow = 2.0 / self.camera.focal_px
        lo_xy, hi_xy = xy.min(axis=0) - grow, xy.max(axis=0) + grow
        cols = np.nonzero((cx1 >= lo_xy[0]) & (cx0 <= hi_xy[0]))[0]
        rows = np.nonzero((ry1 >= lo_xy[1]) & (ry0 <= hi_xy[1]))[0]
        if len(rows) == 0 or len(cols) == 0:
            return None
        return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1

    def point_cloud(self, frame: WorkspaceFrame, *, step: int = 1,
                    noise_mm: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
        """The frame's depth as a point cloud in CMM coordinates (a simulated depth camera).

        Parameters
        ----------
        frame : WorkspaceFrame
        step : int
            Take every ``step``-th pixel in each direction.
        noise_mm : float
            Gaussian noise added along each ray, mm.

        Returns
        -------
        ndarray, shape (N, 3), mm
        """
        h, w = frame.depth_mm.shape
        depth = frame.depth_mm[::step, ::step]
        v, u = np.mgrid[0:h:step, 0:w:step]
        ok = np.isfinite(depth)
        dirs = self.rays_px(u[ok].astype(np.float64), v[ok].astype(np.float64))
        dist = depth[ok] / dirs[:, 2]
        if noise_mm > 0:
            rng = np.random.default_rng(0) if rng is None else rng
            dist = dist + rng.normal(0.0, noise_mm, dist.shape)
        return self.cmm2camera.inverse().apply(dirs * dist[:, None])


@dataclass
class _Setup:
    scene: Any
    albedo: np.ndarray
    markers: list[MarkerDecal]
    textures: list[np.ndarray]
    marker_tolerance_mm: float = 0.5


def scene_bodies(scene: Scene, poses: Mapping[str, RigidTransform] | None = None, *,
                 albedo: float = 0.35) -> tuple[list[Body], list[MarkerDecal]]:
    """A scene's objects, and the markers printed on them, as bodies and decals to render.

    Parameters
    ----------
    scene : cmmvision.collision.scene.Scene
    poses : mapping of object name to RigidTransform, optional
        True poses (object to CMM) that differ from the scene's nominal ones.
    """
    poses = poses or {}
    bodies, markers = [], []
    for o in scene.objects:
        pose = poses.get(o.name, o.pose)
        bodies.append(Body(o.name, o.mesh, pose, albedo=albedo))
        if o.marker is not None:
            markers.append(MarkerDecal(o.marker.dictionary, o.marker.id, o.marker.size_mm,
                                       pose @ o.marker.marker2object))
    return bodies, markers


def machine_bodies(machine: MachineModel, pivot_mm: Any, *, albedo: float = 0.75) -> list[Body]:
    """The machine's moving parts at a pivot position, as bodies to render.

    Parameters
    ----------
    machine : cmmvision.collision.machine.MachineModel
    pivot_mm : array_like, shape (3,)
        The head pivot's position (CMM frame).
    """
    from cmmvision.tracking.tracker import machine_meshes

    return [Body(f"machine/{part.name}", mesh, albedo=albedo)
            for part, mesh in zip(machine.parts, machine_meshes(machine, pivot_mm))]


def _clip_front(cam_pts: np.ndarray, near: float = 1.0) -> np.ndarray:
    """The 8 box corners (camera frame) clipped at z = near: corners in front + edge crossings."""
    front = cam_pts[cam_pts[:, 2] > near]
    cross = []
    for a in range(8):
        for b in range(a + 1, 8):
            if bin(a ^ b).count("1") != 1:
                continue
            za, zb = cam_pts[a, 2], cam_pts[b, 2]
            if (za - near) * (zb - near) < 0:
                t = (near - za) / (zb - za)
                cross.append(cam_pts[a] + t * (cam_pts[b] - cam_pts[a]))
    return np.vstack([front, *cross]) if cross else front


def _capture(value: np.ndarray, exposure: float, blur_sigma_px: float, noise_sigma: float,
             rng: np.random.Generator) -> np.ndarray:
    """Radiance -> the captured 8-bit image: exposure, lens blur, noise, rounding."""
    img: np.ndarray = value * exposure
    if blur_sigma_px > 0:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), blur_sigma_px), dtype=np.float64)
    if noise_sigma > 0:
        img = img + rng.normal(0.0, noise_sigma, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


_TEX_MM = 2.0
_TEX_N = 512


def _table_texture_map(amplitude: float) -> np.ndarray:
    """A smooth, seeded, periodic texture: 1 +- amplitude, float64 (512, 512)."""
    rng = np.random.default_rng(20240611)
    noise = rng.normal(0.0, 1.0, (_TEX_N, _TEX_N)).astype(np.float32)
    pad = 16
    big = np.pad(noise, pad, mode="wrap")
    smooth = cv2.GaussianBlur(big, (0, 0), 4.0)[pad:-pad, pad:-pad].astype(np.float64)
    smooth /= max(float(np.abs(smooth).max()), 1e-12)
    return 1.0 + amplitude * smooth


def look_at(eye_mm: Sequence[float] | np.ndarray, target_mm: Sequence[float] | np.ndarray,
            up_cmm: Sequence[float] | np.ndarray = (0.0, 1.0, 0.0)) -> RigidTransform:
    """``cmm2camera`` of a camera at ``eye_mm`` looking at ``target_mm``.

    The camera's z axis points at the target; its image ``v`` (down) axis is as
    close to ``-up_cmm`` as the view allows.

    Returns
    -------
    RigidTransform
        ``X_cam = R @ X_cmm + T``.
    """
    eye = np.asarray(eye_mm, dtype=np.float64)
    z = np.asarray(target_mm, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up_cmm, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("up_cmm is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.vstack([x, y, z])
    return RigidTransform(r, -r @ eye)


def paper_workspace_camera() -> tuple[Camera, RigidTransform]:
    """The seed paper's camera over a CMM table, the pose the tracking tests use.

    1280x1024 px, 5.3 um pixels, 6 mm lens with mild distortion (the fixture
    ``paper_camera`` of the tests), mounted 700 mm above the table, 326 mm in
    front (-y) of the point it looks at, (300, 250, 0) mm: the optical axis is
    tilted 25 degrees from vertical, 772 mm from the table; the view covers
    roughly 900 x 800 mm of the table, and a 40 mm marker near the centre spans
    about 55 px.
    """
    cam = Camera.from_focal(1280, 1024, 6.0, 0.0053,
                            distortion=(-0.12, 0.08, 2e-4, -1e-4, -0.01),
                            principal_px=(641.3, 509.8))
    tilt = np.deg2rad(25.0)
    height = 700.0
    target = np.array([300.0, 250.0, 0.0])
    eye = target + np.array([0.0, -height * np.tan(tilt), height])
    return cam, look_at(eye, target, up_cmm=(0.0, 1.0, 0.0))


def ray_hits(meshes: Sequence[trimesh.Trimesh], rays: np.ndarray) -> np.ndarray:
    """Where rays first meet any of ``meshes`` (open3d's ray casting).

    Parameters
    ----------
    meshes : sequence of trimesh.Trimesh
        In the rays' frame.
    rays : (N, 6) array
        Origin and direction of each ray.

    Returns
    -------
    (N,) ndarray
        The ray parameter of the first hit, in units of the direction's length
        (``inf`` where the ray meets nothing).
    """
    o3d = _open3d()
    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, dtype=np.float32)),
                            o3d.core.Tensor(np.asarray(m.faces, dtype=np.uint32)))
    hits = scene.cast_rays(o3d.core.Tensor(np.asarray(rays, dtype=np.float32)))
    return np.asarray(hits["t_hit"].numpy(), dtype=np.float64)


def _open3d() -> Any:
    """open3d, imported on first use (its import takes a second or more)."""
    import open3d

    return open3d


def _edge_pixels(layers: Sequence[tuple[np.ndarray, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of pixels next to a jump in any layer (by more than its tolerance).

    An edge may cut a pixel's corner with every 4-neighbour centre on the same
    side: the set is grown by one pixel so those are supersampled too.
    """
    shape = layers[0][0].shape
    edge = np.zeros(shape, dtype=bool)
    for arr, tol in layers:
        a = arr.astype(np.float64)
        dv = np.abs(a[1:, :] - a[:-1, :]) > tol
        dh = np.abs(a[:, 1:] - a[:, :-1]) > tol
        edge[1:, :] |= dv
        edge[:-1, :] |= dv
        edge[:, 1:] |= dh
        edge[:, :-1] |= dh
    edge = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    rows, cols = np.nonzero(edge)
    return rows, cols


def subsample_offsets(ss: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``ss * ss`` sub-sample offsets (u, v) within a pixel, in ``(-0.5, 0.5)``.

    An n-rooks ("sparse grid") pattern that is also stratified: with ``n = ss * ss``
    and sample ``k = i * ss + j``, ``u = (i ss + j + 1/2) / n`` and
    ``v = (j ss + i + 1/2) / n``, so every ``ss x ss`` cell of the pixel holds one
    sample and every one of the ``n`` rows and columns too.  An ordered ``ss x ss``
    grid resolves an edge along a pixel row or column only to ``1/ss`` px (a 4 x 4
    grid put near-axis marker edges up to 1/8 px off along their whole length); this
    pattern resolves it to ``1/n``, at the same number of rays.
    """
    k = np.arange(ss * ss)
    i, j = np.divmod(k, ss)
    n = float(ss * ss)
    return (i * ss + j + 0.5) / n - 0.5, (j * ss + i + 0.5) / n - 0.5


def _subsamples(rows: np.ndarray, cols: np.ndarray, ss: int, i0: int = 0,
                j0: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``ss * ss`` sub-sample centres (u, v) of each pixel (:func:`subsample_offsets`),
    pixel by pixel."""
    ou, ov = subsample_offsets(ss)
    su = (cols[:, None] + j0 + ou[None, :]).ravel()
    sv = (rows[:, None] + i0 + ov[None, :]).ravel()
    return su, sv


def camera_rig(count: int = 3) -> dict[str, tuple[Camera, RigidTransform]]:
    """Up to four cameras around the paper's table, each with its own lens and pose.

    ``front`` is :func:`paper_workspace_camera`; ``right`` looks from +x (8 mm
    lens, 35 degrees from vertical), ``back`` from +y and a little -x (5 mm lens,
    30 degrees), ``left`` from -x and a little -y (6.5 mm lens, 40 degrees); all look at (300, 250,
    0) mm from 650-750 mm above the table, 1280 x 1024 px of 5.3 um.

    Returns
    -------
    dict of name to (Camera, cmm2camera)
    """
    if not 1 <= count <= 4:
        raise ValueError(f"camera_rig has 1 to 4 cameras, got {count}")
    target = np.array([300.0, 250.0, 0.0])
    out = {"front": paper_workspace_camera()}
    specs = [("right", 8.0, (-0.10, 0.05, -1e-4, 2e-4, 0.0), (636.0, 514.0), 35.0, 0.0, 750.0),
             ("back", 5.0, (-0.15, 0.10, 1e-4, 1e-4, -0.02), (644.0, 506.0), 30.0, 100.0, 650.0),
             ("left", 6.5, (-0.11, 0.07, 0.0, -2e-4, -0.005), (639.0, 511.0), 40.0, 190.0, 700.0)]
    for name, f_mm, dist, pp, tilt_deg, azimuth_deg, height in specs[:count - 1]:
        cam = Camera.from_focal(1280, 1024, f_mm, 0.0053, distortion=dist, principal_px=pp)
        az = np.deg2rad(azimuth_deg)
        off = height * np.tan(np.deg2rad(tilt_deg))
        eye = target + np.array([off * np.cos(az), off * np.sin(az), height])
        out[name] = (cam, look_at(eye, target, up_cmm=(0.0, 0.0, 1.0)))
    return out


def render_views(renderers: Mapping[str, WorkspaceRenderer], bodies: Sequence[Body],
                 markers: Sequence[MarkerDecal] = (), *, seed: int = 0,
                 **kwargs: Any) -> dict[str, WorkspaceFrame]:
    """One frame of the same scene from every camera (each its own noise seed).

    Each frame's ``body_index`` and ``depth_mm`` are the exact per-pixel ground
    truth of what that camera sees first: an object's silhouette in a camera is
    ``frame.body_index == frame.names.index(name) + 1`` (where nothing nearer hides
    it; render it alone for its whole silhouette).

    Parameters
    ----------
    renderers : mapping of camera name to WorkspaceRenderer
    bodies, markers
        As for :meth:`WorkspaceRenderer.render`.
    seed : int
        Camera ``k`` (in mapping order) draws its noise from ``seed + 1000 k``.
    **kwargs
        Passed to :meth:`WorkspaceRenderer.render` (noise, blur, exposure).
    """
    return {name: r.render(bodies, markers, rng=np.random.default_rng(seed + 1000 * k),
                           **kwargs)
            for k, (name, r) in enumerate(renderers.items())}
