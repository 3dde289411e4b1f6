"""Unknown obstacles: what the camera sees that the scene does not explain.

A frame is compared with a reference image of the empty table from the same
camera, after masking out the pixels the known world explains (the known
objects at their tracked poses and the machine's moving parts, rendered into the
camera with open3d's ``RaycastingScene`` by :class:`ExpectedView`).  Inside the
known objects' silhouettes the reference may be replaced by their learned
appearance (:meth:`ObstacleDetector.learn`, from a frame right after their
poses changed), so that an unknown object put on a fixture is seen; only a
band along their outlines (pose error) stays skipped, and a region next to
skipped blocks is grown into them (what they hide cannot be ruled out).  The
comparison runs on an image downsampled by ``factor`` (area averaging, which
also averages the noise down):

1. gain-normalise (the ratio of the medians over unmasked pixels, so a global
   exposure change is not an obstacle), absolute difference;
2. threshold at ``max(threshold, k * 1.4826 * MAD)`` of the difference (robust
   to the noise level);
3. morphological opening (removes speckle) and closing (joins a region split by
   texture); hysteresis growth into connected weaker changes (a quarter of the
   threshold, at least 3 sigma: the partly covered blocks along an outline);
   connected components, small ones dropped.

Each region becomes a conservative volume: everything on the rays through the
region between the table plane and ``max_height_mm``.  The region is dilated by
``margin_blocks`` blocks, the outer corners of its boundary blocks are undistorted through the
camera model, their 2-D convex hull (in normalized coordinates, where the
region's rays form a convex cone over it) is intersected with the two planes, and
the convex hull of those points is the obstacle: the exact cone-slab
intersection over a superset of the region, so it is never smaller than what
the camera cannot rule out.  (When the camera is lower than ``max_height_mm``
the apex of the cone, the camera centre, replaces the top cut.)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import trimesh

from cmmvision.camera import Camera
from cmmvision.frames import RigidTransform


@dataclass(frozen=True)
class UnknownRegion:
    """A changed image region and the volume it may hide.

    Attributes
    ----------
    hull_vertices_mm : ndarray, shape (N, 3), mm
        Vertices of the convex obstacle in CMM coordinates.
    aabb_mm : ndarray, shape (2, 3), mm
        ``[min, max]`` corners of its axis-aligned box.
    pixels : int
        Changed pixels (full resolution); for a point-cloud region, its points.
    bbox_px : tuple of int
        ``(x0, y0, x1, y1)`` of the region in the frame, px (exclusive max).
    outline_px : ndarray, shape (M, 2), px
        The convex outline whose rays bound the volume, in captured-image pixels (for
        drawing); empty for point-cloud regions.
    """

    hull_vertices_mm: np.ndarray
    aabb_mm: np.ndarray
    pixels: int
    bbox_px: tuple[int, int, int, int]
    outline_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)

    def mesh(self) -> trimesh.Trimesh:
        """The obstacle as a closed convex mesh in CMM coordinates (for ``World.add_obstacle``)."""
        return trimesh.convex.convex_hull(self.hull_vertices_mm)

    def contains(self, points_mm: Any, tol_mm: float = 1e-6) -> np.ndarray:
        """Whether points lie inside the obstacle (within ``tol_mm``), shape (N,) bool."""
        from scipy.spatial import ConvexHull

        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        hull = ConvexHull(self.hull_vertices_mm)
        eq = hull.equations  # a . x + b <= 0 inside, with |a| = 1
        return np.all(pts @ eq[:, :3].T + eq[:, 3] <= tol_mm, axis=1)

    def to_json(self) -> dict[str, Any]:
        """The ``unknown`` entry of FORMATS.md section 9."""
        return {"aabb_mm": (np.round(self.aabb_mm, 3) + 0.0).tolist(), "pixels": int(self.pixels)}


def _block_grid(camera: Camera, factor: int) -> tuple[np.ndarray, np.ndarray]:
    hs, ws = camera.height // factor, camera.width // factor
    v, u = np.mgrid[0:hs, 0:ws].astype(np.float64)
    # Centre of a factor x factor block of full-resolution pixels.
    return u * factor + (factor - 1) / 2.0, v * factor + (factor - 1) / 2.0


class ExpectedView:
    """Which (downsampled) pixels the known world covers, by ray casting.

    Each known item (an object, a machine part) is ray cast on its own, in its
    own frame: its open3d ``RaycastingScene`` is built once, and when it moves only
    the rays inside its projected bounding box are transformed into its frame and
    cast again.  Items that did not move keep their last mask, so a moving
    machine costs a few hundred rays per part per frame, not a full re-render.

    Parameters
    ----------
    camera : Camera
    cmm2camera : RigidTransform
    factor : int
        Downsampling factor of the mask (block size, px).
    """

    def __init__(self, camera: Camera, cmm2camera: RigidTransform, factor: int = 4) -> None:
        self.camera = camera
        self.cmm2camera = cmm2camera
        self.factor = int(factor)
        u, v = _block_grid(camera, self.factor)
        self.shape = u.shape
        self._rays = camera.rays(np.column_stack([u.ravel(), v.ravel()])).reshape(
            (*self.shape, 3))
        nxy = self._rays[..., :2] / self._rays[..., 2:3]
        self._ranges = (nxy[..., 0].min(axis=0), nxy[..., 0].max(axis=0),
                        nxy[..., 1].min(axis=1), nxy[..., 1].max(axis=1))
        self._camera2cmm = cmm2camera.inverse()
        self._scenes: dict[Any, tuple[Any, Any]] = {}  # key -> (mesh, RaycastingScene)
        self._parts: dict[Any, tuple[bytes, tuple[int, int], np.ndarray]] = {}

    def _scene(self, key: Any, mesh: trimesh.Trimesh) -> Any:
        held = self._scenes.get(key)
        if held is not None and held[0] is mesh:
            return held[1]
        o3d = _open3d()
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                            o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
        self._scenes[key] = (mesh, scene)
        return scene

    def _part(self, key: Any, mesh: trimesh.Trimesh,
              pose: RigidTransform) -> tuple[tuple[int, int], np.ndarray]:
        stamp = pose.as_matrix().tobytes() + str(id(mesh)).encode()
        held = self._parts.get(key)
        if held is not None and held[0] == stamp:
            return held[1], held[2]
        f = self.factor
        hs, ws = self.shape
        lo, hi = np.asarray(mesh.bounds[0], float), np.asarray(mesh.bounds[1], float)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        cam_pts = (self.cmm2camera @ pose).apply(corners)
        if np.all(cam_pts[:, 2] <= 0):
            origin, sub = (0, 0), np.zeros((0, 0), dtype=bool)
            self._parts[key] = (stamp, origin, sub)
            return origin, sub
        near = 1.0  # mm: keep the part of the box in front of the camera
        if np.any(cam_pts[:, 2] <= near):
            # clip the box at z = near: its corners in front plus its edges' crossings
            idx = np.arange(8)
            edges = [(a, b) for a in idx for b in idx if a < b and bin(a ^ b).count("1") == 1]
            cross = []
            for a, b in edges:
                za, zb = cam_pts[a, 2], cam_pts[b, 2]
                if (za - near) * (zb - near) < 0:
                    t = (near - za) / (zb - za)
                    cross.append(cam_pts[a] + t * (cam_pts[b] - cam_pts[a]))
            cam_pts = np.vstack([cam_pts[cam_pts[:, 2] > near], *cross])
        if len(cam_pts) == 0:
            i0, j0, i1, j1 = 0, 0, 0, 0
        else:
            # The (clipped, convex) box projects into the bounding rectangle of its
            # vertices in normalized coordinates: exact, whatever the distortion.
            xy = cam_pts[:, :2] / cam_pts[:, 2:3]
            grow = 2.0 * f / self.camera.focal_px
            lo_xy, hi_xy = xy.min(axis=0) - grow, xy.max(axis=0) + grow
            # candidate columns by their x range, rows by their y range (a superset)
            cx0, cx1, ry0, ry1 = self._ranges
            cols = np.nonzero((cx1 >= lo_xy[0]) & (cx0 <= hi_xy[0]))[0]
            rows = np.nonzero((ry1 >= lo_xy[1]) & (ry0 <= hi_xy[1]))[0]
            if len(rows) == 0 or len(cols) == 0:  # the item is outside the view
                i0, j0, i1, j1 = 0, 0, 0, 0
            else:
                i0, i1, j0, j1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        if i1 <= i0 or j1 <= j0:
            origin, sub = (0, 0), np.zeros((0, 0), dtype=bool)
            self._parts[key] = (stamp, origin, sub)
            return origin, sub
        dirs = self._rays[i0:i1, j0:j1].reshape(-1, 3)
        cam2local = pose.inverse() @ self._camera2cmm
        rays = np.empty((len(dirs), 6), dtype=np.float32)
        rays[:, :3] = cam2local.translation
        rays[:, 3:] = dirs @ cam2local.rotation.T
        o3d = _open3d()
        hit = self._scene(key, mesh).cast_rays(o3d.core.Tensor(rays))
        sub = np.isfinite(hit["t_hit"].numpy()).reshape(i1 - i0, j1 - j0)
        self._parts[key] = (stamp, (i0, j0), sub)
        return (i0, j0), sub

    def mask_items(self, items: Sequence[tuple[Any, trimesh.Trimesh, RigidTransform]], *,
                   dilate_blocks: int = 1) -> np.ndarray:
        """Blocks whose centre ray meets a known item, dilated; shape (H / f, W / f) bool.

        Parameters
        ----------
        items : sequence of (key, mesh, pose)
            A stable key per item, its mesh in its own frame and its ``object2cmm``.
        dilate_blocks : int
            Margin, in blocks.
        """
        out = np.zeros(self.shape, dtype=bool)
        for key, mesh, pose in items:
            (i0, j0), sub = self._part(key, mesh, pose)
            if sub.size:
                out[i0 : i0 + sub.shape[0], j0 : j0 + sub.shape[1]] |= sub
        if dilate_blocks > 0:
            k = 2 * dilate_blocks + 1
            out = cv2.dilate(out.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        return out

    def retain(self, keys: Any) -> None:
        """Forget the cached items whose keys are not in ``keys``."""
        keep = set(keys)
        for k in [k for k in self._parts if k not in keep]:
            del self._parts[k]
            self._scenes.pop(k, None)

    def mask(self, meshes_cmm: Sequence[trimesh.Trimesh], *, dilate_blocks: int = 1) -> np.ndarray:
        """:meth:`mask_items` for meshes already in CMM coordinates."""
        ident = RigidTransform.identity()
        return self.mask_items([(("mesh", i), m, ident) for i, m in enumerate(meshes_cmm)],
                               dilate_blocks=dilate_blocks)


def downsample(image: np.ndarray, factor: int) -> np.ndarray:
    """Area-average an image by an integer factor (cropping the remainder), float32."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    h, w = img.shape[0] // factor, img.shape[1] // factor
    img = img[: h * factor, : w * factor].astype(np.float32)
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


class ObstacleDetector:
    """Changed regions of a frame against the empty-table reference, as obstacles.

    Parameters
    ----------
    camera : Camera
    cmm2camera : RigidTransform
    reference_image : ndarray, shape (H, W)
        The empty table from the same camera.
    factor : int
        Downsampling factor for the comparison.
    threshold : float
        Smallest grey-level difference that counts as a change.
    noise_k : float
        The threshold is at least ``noise_k`` robust sigmas of the difference.
    min_pixels : int
        Smallest region kept, full-resolution pixels.
    margin_blocks : int
        The region is grown by this many blocks before its volume is taken (the
        partly covered blocks at a sharp outline corner differ too little to detect).
    hidden_blocks : int
        A region next to skipped (known-world) blocks is grown into them by up to
        this many blocks: an object partly behind a known outline band or a machine
        part may continue there.
    max_height_mm : float
        Top of the volume an obstacle may fill (the scene's ``[tracking] max_height_mm``).
    table_z_mm : float
        The table plane.
    """

    def __init__(
        self,
        camera: Camera,
        cmm2camera: RigidTransform,
        reference_image: np.ndarray,
        *,
        factor: int = 4,
        threshold: float = 18.0,
        noise_k: float = 6.0,
        min_pixels: int = 200,
        margin_blocks: int = 2,
        hidden_blocks: int = 3,
        max_height_mm: float = 300.0,
        table_z_mm: float = 0.0,
    ) -> None:
        ref = np.asarray(reference_image)
        if ref.shape[:2] != (camera.height, camera.width):
            raise ValueError(
                f"reference image is {ref.shape[1]}x{ref.shape[0]}, the camera "
                f"{camera.width}x{camera.height}"
            )
        self.camera = camera
        self.cmm2camera = cmm2camera
        self.factor = int(factor)
        self.threshold = float(threshold)
        self.noise_k = float(noise_k)
        self.min_pixels = int(min_pixels)
        self.margin_blocks = int(margin_blocks)
        self.hidden_blocks = int(hidden_blocks)
        self.max_height_mm = float(max_height_mm)
        self.table_z_mm = float(table_z_mm)
        self._base_ref = downsample(ref, self.factor)
        self._ref = self._base_ref.copy()
        self.learned = np.zeros(self._ref.shape, dtype=bool)
        self._camera2cmm = cmm2camera.inverse()

    def _gain(self, img: np.ndarray, sub: np.ndarray) -> float:
        return float(np.median(img[sub])) / max(float(np.median(self._ref[sub])), 1e-6)

    def learn(self, image: np.ndarray, blocks: np.ndarray) -> None:
        """Take ``image`` as the reference inside ``blocks`` (the known objects' interiors).

        The empty-table reference cannot say what a known object looks like; this
        lets later frames be compared there too, so an unknown object put on a known
        fixture is seen.  Replaces what an earlier call learned.

        Parameters
        ----------
        image : ndarray, shape (H, W)
        blocks : ndarray, shape (H / f, W / f), bool
        """
        img = downsample(image, self.factor)
        self._ref = self._base_ref.copy()
        self.learned = np.zeros(self._ref.shape, dtype=bool)
        table = ~blocks
        sub = np.zeros_like(table)
        sub.flat[::7] = table.flat[::7]
        gain = self._gain(img, sub) if sub.sum() >= 16 else 1.0
        self._ref[blocks] = img[blocks] / max(gain, 1e-6)
        self.learned = blocks.copy()

    def forget(self) -> None:
        """Back to the empty-table reference everywhere."""
        self._ref = self._base_ref.copy()
        self.learned = np.zeros(self._ref.shape, dtype=bool)

    def changed_mask(self, image: np.ndarray, known_mask: np.ndarray | None = None) -> np.ndarray:
        """The cleaned change mask at the downsampled resolution, bool."""
        img = downsample(image, self.factor)
        if img.shape != self._ref.shape:
            raise ValueError(f"frame is {image.shape[1]}x{image.shape[0]}, the reference is not")
        valid = np.ones(img.shape, dtype=bool) if known_mask is None else ~known_mask
        if valid.sum() < 16:
            return np.zeros(img.shape, dtype=bool)
        # Medians on every 7th valid block: as robust, a seventh of the cost.
        sub = np.zeros_like(valid)
        sub.flat[::7] = valid.flat[::7]
        gain = self._gain(img, sub)
        diff = np.abs(img - gain * self._ref)
        ds = diff[sub]
        mad = float(np.median(np.abs(ds - np.median(ds))))
        sigma = 1.4826 * mad
        thr = max(self.threshold, self.noise_k * sigma)
        strong = ((diff > thr) & valid).astype(np.uint8)
        k3 = np.ones((3, 3), np.uint8)
        strong = cv2.morphologyEx(strong, cv2.MORPH_OPEN, k3)
        strong = cv2.morphologyEx(strong, cv2.MORPH_CLOSE, k3)
        # Hysteresis: grow the strong regions into connected weak changes (the partly
        # covered blocks at an object's outline).
        low = max(0.25 * thr, 3.0 * sigma)
        weak = ((diff > low) & valid).astype(np.uint8) | strong
        n, labels = cv2.connectedComponents(weak, connectivity=8)
        keep = np.zeros(n, dtype=bool)
        keep[np.unique(labels[strong.astype(bool)])] = True
        keep[0] = False
        return keep[labels] & valid

    def detect(self, image: np.ndarray,
               known_mask: np.ndarray | None = None) -> list[UnknownRegion]:
        """Regions of ``image`` the reference and the known world do not explain.

        Parameters
        ----------
        image : ndarray, shape (H, W)
        known_mask : ndarray, shape (H / f, W / f), bool, optional
            Blocks covered by the known world (:meth:`ExpectedView.mask`).

        Returns
        -------
        list of UnknownRegion
            Largest first.
        """
        changed = self.changed_mask(image, known_mask)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(changed.astype(np.uint8),
                                                               connectivity=8)
        f = self.factor
        regions = []
        for lab in range(1, n):
            area = int(stats[lab, cv2.CC_STAT_AREA]) * f * f
            if area < self.min_pixels:
                continue
            x, y, w, h = (int(stats[lab, k]) for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP,
                                                        cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
            if known_mask is not None and self.hidden_blocks > 0:
                # What the skipped blocks next to the region hide cannot be ruled out:
                # grow the region into them, up to hidden_blocks.
                g = self.hidden_blocks
                hs, ws = changed.shape
                x, y = max(x - g, 0), max(y - g, 0)
                w, h = min(x + w + 2 * g, ws) - x, min(y + h + 2 * g, hs) - y
                comp = labels[y : y + h, x : x + w] == lab
                near = cv2.dilate(comp.astype(np.uint8),
                                  np.ones((2 * g + 1, 2 * g + 1), np.uint8)).astype(bool)
                comp = comp | (near & known_mask[y : y + h, x : x + w])
            else:
                comp = labels[y : y + h, x : x + w] == lab
            vol = self._volume(comp.astype(np.uint8), x, y)
            if vol is None:
                continue
            region, outline = vol
            bbox = (x * f, y * f, (x + w) * f, (y + h) * f)
            regions.append(UnknownRegion(region, np.vstack([region.min(0), region.max(0)]),
                                         area, bbox, outline))
        regions.sort(key=lambda r: -r.pixels)
        return regions

    def _volume(self, comp: np.ndarray, x0: int,
                y0: int) -> tuple[np.ndarray, np.ndarray] | None:
        f = self.factor
        m = self.margin_blocks
        grown = cv2.dilate(np.pad(comp, m), np.ones((2 * m + 1, 2 * m + 1), np.uint8))
        contours, _ = cv2.findContours(grown, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return None
        pts = np.vstack([c.reshape(-1, 2) for c in contours]).astype(np.float64)
        pts += np.array([x0 - m, y0 - m], dtype=np.float64)  # undo the pad
        # Each block (i, j) covers full-res pixels [j f - 0.5, (j + 1) f - 0.5].
        lo = pts * f - 0.5
        corners = np.vstack([lo, lo + [f, 0], lo + [0, f], lo + [f, f]])
        norm = self.camera.undistort_points(corners)
        norm = norm[np.all(np.isfinite(norm), axis=1)]
        if len(norm) < 3:
            return None
        from scipy.spatial import ConvexHull

        hull2 = norm[ConvexHull(norm).vertices]
        rays_cam = np.column_stack([hull2, np.ones(len(hull2))])
        rays = self._camera2cmm.apply_vectors(rays_cam)
        origin = self._camera2cmm.translation
        out = []
        for z in (self.table_z_mm, self.max_height_mm):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (z - origin[2]) / rays[:, 2]
            if np.all(t > 0):
                out.append(origin + t[:, None] * rays)
            elif z == self.max_height_mm:
                out.append(origin[None, :])  # camera below the top cut: the apex
            else:
                return None  # rays that never reach the table: not an obstacle on it
        return np.vstack(out), self.camera.distort_normalized(hull2)


def _open3d() -> Any:
    """open3d, imported on first use (its import takes a second or more)."""
    import open3d

    return open3d
