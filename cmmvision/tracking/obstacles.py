"""Unknown obstacles: what the camera sees that the scene does not explain.

A frame is compared with a reference image of the empty table from the same
camera, after masking out the pixels the known world explains (the known
objects at their tracked poses and the machine's moving parts, rendered into the
camera with open3d's ``RaycastingScene`` by :class:`ExpectedView`).  Inside the
known objects' silhouettes the reference may be replaced by their learned
appearance (:meth:`ObstacleDetector.learn`, from a frame right after their
poses changed), so that an unknown object put on a fixture is seen; only a
band along their outlines (pose error) stays skipped.  The comparison runs on
an image downsampled by ``factor`` (area averaging, which also averages the
noise down):

1. gain-normalise (the ratio of the medians over unmasked pixels, so a global
   exposure change is not an obstacle), absolute difference;
2. threshold at ``max(threshold, k * 1.4826 * MAD)`` of the difference (robust
   to the noise level);
3. morphological opening (removes speckle) and closing (joins a region split by
   texture); hysteresis growth into connected weaker changes (a quarter of the
   threshold, at least 3 sigma: the partly covered blocks along an outline);
   connected components, small ones dropped.

The volume of a region
----------------------
Its *footprint* ``F`` is a set of blocks: the changed region, the masked blocks
it may continue behind, grown by ``margin_blocks`` (the partly covered blocks at
a sharp corner differ too little to detect), with its holes filled.  Behind an
occluding mask (a machine part, the probe, a known object whose look is not
learned) the camera cannot rule anything out, however far the mask reaches:
the footprint takes the connected components of the occluded blocks that touch
the region, limited to ``hidden_extent_mm`` from it.  A known object's outline
band (skipped for its pose error, but seen) is only crossed: ``band_blocks``.
Regions that share hidden blocks (an object that a machine part splits in the
image) are one obstacle.  Along the ray through each block corner (depth ``z`` = the
camera-frame z, the ray ``z (x, y, 1)`` in normalized coordinates) the volume
is one interval ``[near, far]``:

* ``far`` is the nearest known surface: the table plane, or the first known
  object the ray meets (:class:`KnownSurfaces` ``static``); the unknown thing
  is in front of it, so the volume ends there.  The object's depth is the
  maximum over the 3 x 3 corners around (infinite if one of them misses it),
  which keeps this conservative at its silhouette (a block whose corners all
  meet a fixture may still see past its edge);
* ``near`` is where the ray comes down to ``max_height_mm`` (the camera centre
  when the camera is lower), unless the ray meets a *moving* part (machine,
  probe: ``KnownSurfaces.moving``) before ``far``: then ``near`` is the ray's
  last exit from those parts, each grown by ``g = gap_mm + 1.5`` blocks (at
  the part's depth; :func:`grown_polytope`, a 26-DOP around it). Behind a part
  the camera rules out nothing down to the far surface; the part's own space
  is known to be the part's; and in front of a part nothing can be told from
  the part, so the space between the camera and a part, along the rays that
  meet its grown shape, is not counted (an unknown thing there that also shows
  beside the part is in the obstacle where it shows). The growth keeps the
  obstacle at least ``gap_mm`` from the part wherever the corner sampling
  could cut across the part's outline (the part's silhouette is 1.5 blocks
  inside the grown one, more than a block's diagonal), so an obstacle next to
  the probe never swallows it: the probe is not "in contact" with an obstacle
  built around it, and the monitor can let it move away (see
  :class:`KnownSurfaces`).

The obstacle is the union of those ray segments: a closed mesh made of the
``near`` sheet, the ``far`` sheet (two triangles per footprint block on its
four corner rays each, or one fan per square of blocks where the sheet is one
plane: the top cut, the table, a facet of a grown part) and walls along the
footprint's outline (:func:`ray_interval_mesh`).  Between two corner rays the sheets are planar;
no sheet crosses another (corner rays share the camera centre and
``near <= far`` on each), so the mesh is watertight and not self-intersecting.
Where ``near`` would pass ``far`` (a ray behind a part that rests on a known
surface) the interval is empty and both sheets meet there.

Without :class:`KnownSurfaces` the volume is every ray segment through the
footprint between the table and ``max_height_mm``, as before, but no longer
its convex hull: a region's footprint is kept as it is (an L-shaped region is an
L-shaped obstacle).
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import trimesh

from cmmvision.camera import Camera
from cmmvision.frames import RigidTransform

Item = tuple[Any, trimesh.Trimesh, RigidTransform]
"""A known item: a stable key, its mesh in its own frame, and its ``object2cmm``."""


@dataclass(frozen=True)
class UnknownRegion:
    """A changed image region and the volume it may hide.

    Attributes
    ----------
    hull_vertices_mm : ndarray, shape (N, 3), mm
        Vertices of the obstacle in CMM coordinates: of its closed mesh when
        ``faces`` is given, otherwise points whose convex hull is the obstacle
        (a point-cloud region).
    aabb_mm : ndarray, shape (2, 3), mm
        ``[min, max]`` corners of its axis-aligned box.
    pixels : int
        Changed pixels (full resolution); for a point-cloud region, its points.
    bbox_px : tuple of int
        ``(x0, y0, x1, y1)`` of the region in the frame, px (exclusive max).
    outline_px : ndarray, shape (M, 2), px
        The convex outline of the footprint whose rays bound the volume, in
        captured-image pixels (for drawing); empty for point-cloud regions.
    faces : ndarray, shape (K, 3), int, optional
        Triangles of the obstacle's closed (watertight, possibly non-convex)
        mesh over ``hull_vertices_mm``; None for a convex hull.
    moving_stamp : str
        Digest of the moving parts (machine, probe) that shaped the volume, with
        their poses: when it changes the volume must be replaced (its gap around
        the parts moved with them), even if its box did not move.
    """

    hull_vertices_mm: np.ndarray
    aabb_mm: np.ndarray
    pixels: int
    bbox_px: tuple[int, int, int, int]
    outline_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    faces: np.ndarray | None = field(default=None, repr=False)
    moving_stamp: str = ""

    def mesh(self) -> trimesh.Trimesh:
        """The obstacle as a closed mesh in CMM coordinates (for ``World.add_obstacle``)."""
        if self.faces is None:
            return trimesh.convex.convex_hull(self.hull_vertices_mm)
        return trimesh.Trimesh(self.hull_vertices_mm, self.faces, process=False)

    @property
    def volume_mm3(self) -> float:
        """Volume of the obstacle, mm^3."""
        return float(self.mesh().volume)

    def contains(self, points_mm: Any, tol_mm: float = 1e-3) -> np.ndarray:
        """Whether points lie inside the obstacle (or within ``tol_mm`` of it), shape (N,) bool.

        A convex hull is tested on its face planes; a mesh by open3d's signed
        distance (float32: points on the surface are within ``tol_mm``).
        """
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        if self.faces is None:
            from scipy.spatial import ConvexHull

            hull = ConvexHull(self.hull_vertices_mm)
            eq = hull.equations  # a . x + b <= 0 inside, with |a| = 1
            return np.all(pts @ eq[:, :3].T + eq[:, 3] <= tol_mm, axis=1)
        o3d = _open3d()
        scene = o3d.t.geometry.RaycastingScene()
        # in float32 around the points' centre, to keep the rounding small
        c = self.hull_vertices_mm.mean(axis=0)
        scene.add_triangles(
            o3d.core.Tensor((self.hull_vertices_mm - c).astype(np.float32)),
            o3d.core.Tensor(np.asarray(self.faces, dtype=np.uint32)))
        sd = scene.compute_signed_distance(o3d.core.Tensor((pts - c).astype(np.float32)))
        return np.asarray(sd.numpy(), dtype=np.float64) <= tol_mm

    def to_json(self) -> dict[str, Any]:
        """The ``unknown`` entry of docs/formats/track-report.md."""
        return {"aabb_mm": (np.round(self.aabb_mm, 3) + 0.0).tolist(), "pixels": int(self.pixels)}


def _grid_ranges(nxy: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per column the x range and per row the y range of a grid of normalized coordinates."""
    return (nxy[..., 0].min(axis=0), nxy[..., 0].max(axis=0),
            nxy[..., 1].min(axis=1), nxy[..., 1].max(axis=1))


def _clip_box(cam_pts: np.ndarray, near: float = 1.0) -> np.ndarray:
    """The part of a box (its 8 corners, camera frame) in front of ``z = near``: its
    corners there plus its edges' crossings of the plane (convex, so its projection
    is the hull of those points)."""
    if not np.any(cam_pts[:, 2] <= near):
        return cam_pts
    idx = np.arange(8)
    edges = [(a, b) for a in idx for b in idx if a < b and bin(a ^ b).count("1") == 1]
    cross = []
    for a, b in edges:
        za, zb = cam_pts[a, 2], cam_pts[b, 2]
        if (za - near) * (zb - near) < 0:
            t = (near - za) / (zb - za)
            cross.append(cam_pts[a] + t * (cam_pts[b] - cam_pts[a]))
    return np.vstack([cam_pts[cam_pts[:, 2] > near], *cross])


def _apply(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """A 4 x 4 rigid transform applied to points, shape (N, 3)."""
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def _box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])])


def _dop_directions() -> np.ndarray:
    """The 26 directions of a 26-DOP: the axes, the face diagonals and the corner
    diagonals (every nonzero vector of {-1, 0, 1}^3, normalized)."""
    d = np.array([(x, y, z) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)
                  if (x, y, z) != (0, 0, 0)], dtype=np.float64)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


_DOP = _dop_directions()


def grown_polytope(mesh: trimesh.Trimesh, grow_mm: float) -> tuple[trimesh.Trimesh, np.ndarray]:
    """A convex polytope containing every point within ``grow_mm`` of ``mesh``.

    The 26-DOP of the mesh's vertices pushed out by ``grow_mm``: the planes
    ``u . x = max_v (u . v) + grow_mm`` for the 26 directions ``u`` of
    :func:`_dop_directions`.  The support function of the mesh grown by a ball is
    ``h(u) + grow_mm``, so each half-space, and their intersection, contains it.
    In the mesh's frame: exact for a box along its axes (grown on its faces, its
    edges and corners cut at 45 degrees), 8 % of the radius more for a cylinder
    along an axis (an octagon around it).  At most 26 planar facets, so the
    sheets behind it are few planes.

    Returns
    -------
    mesh : trimesh.Trimesh
        The polytope (its triangles).
    facet : ndarray, shape (K,), int
        For each triangle the index of its plane's direction (0..25).
    """
    from scipy.spatial import HalfspaceIntersection

    v = np.asarray(mesh.vertices, dtype=np.float64)
    offset = (v @ _DOP.T).max(axis=0) + float(grow_mm)
    inner = v.mean(axis=0)
    hs = HalfspaceIntersection(np.column_stack([_DOP, -offset]), inner)
    poly = trimesh.convex.convex_hull(hs.intersections)
    facet = np.argmax(np.asarray(poly.face_normals) @ _DOP.T, axis=1)
    return poly, facet


class _RayGrid:
    """The viewing rays through the block corners of a ``factor`` grid, filled on demand.

    Corner ``(i, j)`` is the top-left corner of block ``(i, j)``: full-resolution
    pixel ``(j f - 0.5, i f - 0.5)``.  Rays are in the camera frame with ``z = 1``
    (normalized coordinates), so a point at depth ``z`` is ``z * ray``.
    """

    def __init__(self, camera: Camera, factor: int, *, full: bool = False) -> None:
        self.camera = camera
        self.factor = int(factor)
        self.shape = (camera.height // self.factor + 1, camera.width // self.factor + 1)
        self._xy = np.full((*self.shape, 2), np.nan)
        self._done = np.zeros(self.shape, dtype=bool)
        if full:
            self._fill(0, 0, *self.shape)

    def _fill(self, i0: int, j0: int, i1: int, j1: int) -> None:
        todo = ~self._done[i0:i1, j0:j1]
        if not todo.any():
            return
        ii, jj = np.nonzero(todo)
        ii, jj = ii + i0, jj + j0
        f = self.factor
        px = np.column_stack([jj * f - 0.5, ii * f - 0.5]).astype(np.float64)
        self._xy[ii, jj] = self.camera.undistort_points(px)
        self._done[ii, jj] = True

    def rays(self, i0: int, j0: int, i1: int, j1: int) -> np.ndarray:
        """Rays of corners ``[i0, i1) x [j0, j1)``, shape (i1 - i0, j1 - j0, 3), z = 1."""
        self._fill(i0, j0, i1, j1)
        xy = self._xy[i0:i1, j0:j1]
        return np.concatenate([xy, np.ones((*xy.shape[:2], 1))], axis=2)


class ExpectedView:
    """Which (downsampled) pixels the known world covers, and how deep, by ray casting.

    Each known item (an object, a machine part) is ray cast on its own, in its
    own frame: its open3d ``RaycastingScene`` is built once, and when it moves only
    the rays inside its projected bounding box are transformed into its frame and
    cast again.  Items that did not move keep their last mask, so a moving
    machine costs a few hundred rays per part per frame, not a full re-render.
    :meth:`spans` casts the rays through the block corners of a region against
    items (for the near and far limits of an unknown obstacle).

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
        self.shape = (camera.height // self.factor, camera.width // self.factor)
        self.corners = _RayGrid(camera, self.factor, full=True)
        hs, ws = self.shape
        c = self.corners.rays(0, 0, hs + 1, ws + 1)
        # A block's centre ray: the mean of its corners' normalized coordinates (the
        # distortion is smooth over a block; the error is far below a pixel).
        mid = 0.25 * (c[:-1, :-1] + c[:-1, 1:] + c[1:, :-1] + c[1:, 1:])
        self._rays = mid / np.linalg.norm(mid, axis=2, keepdims=True)
        self._ranges = _grid_ranges(mid[..., :2])
        self._vranges = _grid_ranges(c[..., :2])
        self._camera2cmm = cmm2camera.inverse()
        self._scenes: dict[Any, tuple[Any, Any]] = {}  # key -> (mesh, RaycastingScene)
        self._grown: dict[tuple[str, float], tuple[trimesh.Trimesh, Any, np.ndarray]] = {}
        self._parts: dict[Any, tuple[bytes, tuple[int, int], np.ndarray]] = {}
        self._spans: dict[tuple[Any, bool], tuple[Any, np.ndarray, np.ndarray | None,
                                                  np.ndarray | None]] = {}
        self._span_geo: dict[tuple[Any, bool], tuple[Any, ...]] = {}
        self._cmm2cam = cmm2camera.as_matrix()

    @staticmethod
    def _new_scene(mesh: trimesh.Trimesh) -> Any:
        o3d = _open3d()
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                            o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
        return scene

    def _scene(self, key: Any, mesh: trimesh.Trimesh) -> Any:
        held = self._scenes.get(key)
        if held is not None and held[0] is mesh:
            return held[1]
        scene = self._new_scene(mesh)
        self._scenes[key] = (mesh, scene)
        return scene

    def _grown_scene(self, mesh: trimesh.Trimesh, grow_mm: float
                     ) -> tuple[trimesh.Trimesh, Any, np.ndarray, np.ndarray]:
        """The grown polytope of ``mesh`` (:func:`grown_polytope`) and its scene, in a
        frame at ``mesh``'s first vertex.

        Cached by shape (the vertices relative to the first one, and the faces), so a
        mesh that only moves by a translation (the probe, re-made at each position)
        is grown once.  Returns the grown mesh, its scene, its triangles' facets
        and the anchor (the first vertex, in the mesh's frame).
        """
        v = np.asarray(mesh.vertices, dtype=np.float64)
        anchor = v[0].copy()
        h = hashlib.blake2b(np.round(v - anchor, 6).tobytes(), digest_size=16)
        h.update(np.asarray(mesh.faces, dtype=np.int64).tobytes())
        key = (h.hexdigest(), grow_mm)
        held = self._grown.get(key)
        if held is None:
            grown, facet = grown_polytope(
                trimesh.Trimesh(v - anchor, mesh.faces, process=False), grow_mm)
            if len(self._grown) >= 64:
                self._grown.clear()
            held = (grown, self._new_scene(grown), facet)
            self._grown[key] = held
        return held[0], held[1], held[2], anchor

    def _rect(self, box: np.ndarray, obj2cam: np.ndarray,
              ranges: tuple[np.ndarray, ...]) -> tuple[int, int, int, int]:
        """Rows and columns ``(i0, i1, j0, j1)`` of a grid that a box may cover.

        ``box`` is its 8 corners in the object's frame, ``obj2cam`` a 4 x 4 matrix.
        The (clipped, convex) box projects into the bounding rectangle of its
        vertices in normalized coordinates: exact, whatever the distortion; grown
        by 2 blocks, and taken as candidate columns by their x range and rows by
        their y range (a superset).
        """
        cam_pts = _apply(obj2cam, box)
        if np.all(cam_pts[:, 2] <= 0):
            return 0, 0, 0, 0
        cam_pts = _clip_box(cam_pts)
        if len(cam_pts) == 0:
            return 0, 0, 0, 0
        xy = cam_pts[:, :2] / cam_pts[:, 2:3]
        grow = 2.0 * self.factor / self.camera.focal_px
        lo_xy, hi_xy = xy.min(axis=0) - grow, xy.max(axis=0) + grow
        cx0, cx1, ry0, ry1 = ranges
        cols = np.nonzero((cx1 >= lo_xy[0]) & (cx0 <= hi_xy[0]))[0]
        rows = np.nonzero((ry1 >= lo_xy[1]) & (ry0 <= hi_xy[1]))[0]
        if len(rows) == 0 or len(cols) == 0:  # the item is outside the view
            return 0, 0, 0, 0
        return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1

    def _cast(self, scene: Any, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        return self._cast_ids(scene, origin, dirs)[0]

    @staticmethod
    def _cast_ids(scene: Any, origin: np.ndarray,
                  dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hit distances (in units of ``dirs``; inf for a miss) and triangle ids."""
        rays = np.empty((len(dirs), 6), dtype=np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = dirs
        o3d = _open3d()
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        return (np.asarray(hit["t_hit"].numpy(), dtype=np.float64),
                hit["primitive_ids"].numpy().astype(np.int64))

    def _part(self, key: Any, mesh: trimesh.Trimesh,
              pose: RigidTransform) -> tuple[tuple[int, int], np.ndarray]:
        stamp = pose.as_matrix().tobytes() + str(id(mesh)).encode()
        held = self._parts.get(key)
        if held is not None and held[0] == stamp:
            return held[1], held[2]
        box = _box_corners(*np.asarray(mesh.bounds, dtype=np.float64))
        i0, i1, j0, j1 = self._rect(box, self._cmm2cam @ pose.as_matrix(), self._ranges)
        if i1 <= i0 or j1 <= j0:
            origin, sub = (0, 0), np.zeros((0, 0), dtype=bool)
            self._parts[key] = (stamp, origin, sub)
            return origin, sub
        dirs = self._rays[i0:i1, j0:j1].reshape(-1, 3)
        cam2local = pose.inverse() @ self._camera2cmm
        t = self._cast(self._scene(key, mesh), cam2local.translation,
                       dirs @ cam2local.rotation.T)
        sub = np.isfinite(t).reshape(i1 - i0, j1 - j0)
        self._parts[key] = (stamp, (i0, j0), sub)
        return (i0, j0), sub

    def mask_items(self, items: Sequence[Item], *, dilate_blocks: int = 1) -> np.ndarray:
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

    def spans(self, items: Sequence[Item], rect: tuple[int, int, int, int], *,
              gap_mm: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """Where the rays through block corners enter and leave known items.

        Parameters
        ----------
        items : sequence of (key, mesh, pose)
        rect : (i0, j0, i1, j1)
            Corners ``[i0, i1) x [j0, j1)`` of the corner grid (shape ``(H / f + 1,
            W / f + 1)``).
        gap_mm : float, optional
            Grow each item first by ``g = gap_mm + 1.5 f z / focal_px``
            (:func:`grown_polytope`; ``z`` the item's farthest depth, so its
            outline moves out by 1.5 blocks at least), and find exits too.

        Returns
        -------
        entry, exit : ndarray, shape (i1 - i0, j1 - j0)
            Depth (camera z, mm) of the nearest entry into any item (inf where no
            ray meets one) and of the farthest exit (-inf; only with ``gap_mm``:
            reversed rays from beyond the item, so the last exit of each item).
        facet : ndarray, shape (i1 - i0, j1 - j0), int
            Which plane the farthest exit lies on, ``32 * item + facet`` (-1: none);
            rays with equal labels leave through one plane.
        stamp : str
            A digest of the items that some ray met and of their poses and bounds
            (it changes when one of them moves).
        """
        i0, j0, i1, j1 = rect
        entry = np.full((i1 - i0, j1 - j0), np.inf)
        leave = np.full_like(entry, -np.inf)
        label = np.full(entry.shape, -1, dtype=np.int64)
        digest = hashlib.blake2b(digest_size=12)
        if i1 <= i0 or j1 <= j0:
            return entry, leave, label, digest.hexdigest()
        f = self.factor
        cmm2cam = self._cmm2cam
        for index, (key, mesh, pose) in enumerate(items):
            pm = pose.as_matrix()
            base = (pm.tobytes(), id(mesh), gap_mm)
            slot = (key, gap_mm is None)
            geo = self._span_geo.get(slot)
            if geo is None or geo[0] != base:
                bounds = np.asarray(mesh.bounds, dtype=np.float64)
                facet: np.ndarray | None = None
                if gap_mm is None:
                    scene = self._scene(key, mesh)
                    m2c = cmm2cam @ pm
                else:
                    z = _apply(cmm2cam @ pm, _box_corners(*bounds))[:, 2]
                    g = gap_mm + 1.5 * f * max(float(z.max()), 1.0) / self.camera.focal_px
                    g = float(np.ceil(2.0 * g) / 2.0)  # half-mm steps: cached while it stands
                    grown, scene, facet, anchor = self._grown_scene(mesh, g)
                    shift = np.eye(4)
                    shift[:3, 3] = anchor
                    m2c = cmm2cam @ pm @ shift
                    bounds = np.asarray(grown.bounds, dtype=np.float64)
                box = _box_corners(*bounds)
                far = float(_apply(m2c, box)[:, 2].max()) + 1.0
                geo = (base, scene, facet, m2c, self._rect(box, m2c, self._vranges), far,
                       repr(key).encode() + base[0] + bounds.tobytes())
                self._span_geo[slot] = geo
            _, scene, facet, m2c, (r0, r1, c0, c1), far, tag = geo
            a0, a1, b0, b1 = max(r0, i0), min(r1, i1), max(c0, j0), min(c1, j1)
            if a1 <= a0 or b1 <= b0:
                continue
            shape = (a1 - a0, b1 - b0)
            stamp = (base, (a0, a1, b0, b1))
            held = self._spans.get(slot)
            if held is not None and held[0] == stamp:
                t_in, out, lab = held[1], held[2], held[3]
            else:
                cam = self.corners.rays(a0, b0, a1, b1).reshape(-1, 3)
                rot = m2c[:3, :3]
                d = cam @ rot  # camera -> local: R^T x, row-wise
                o = -(rot.T @ m2c[:3, 3])
                t_in = self._cast(scene, o, d).reshape(shape)
                out, lab = None, None
                if facet is not None:
                    t_back, ids = self._cast_ids(scene, o + far * d, -d)
                    t_back = t_back.reshape(shape)
                    ok = np.isfinite(t_in) & np.isfinite(t_back)
                    out = np.where(ok, far - t_back, -np.inf)
                    lab = np.where(ok, 32 * index + facet[np.clip(ids, 0, len(facet) - 1)]
                                   .reshape(shape), -1)
                self._spans[slot] = (stamp, t_in, out, lab)
            if np.isfinite(t_in).any():
                digest.update(tag)
            sl = (slice(a0 - i0, a1 - i0), slice(b0 - j0, b1 - j0))
            entry[sl] = np.minimum(entry[sl], t_in)
            if out is not None and lab is not None:
                later = out > leave[sl]
                label[sl] = np.where(later, lab, label[sl])
                leave[sl] = np.where(later, out, leave[sl])
        return entry, leave, label, digest.hexdigest()

    def retain(self, keys: Any) -> None:
        """Forget the cached items whose keys are not in ``keys``."""
        keep = set(keys)
        for k in [k for k in self._parts if k not in keep]:
            del self._parts[k]
        for k in [k for k in self._scenes if k not in keep]:
            del self._scenes[k]
        for cache in (self._spans, self._span_geo):
            for k2 in [k2 for k2 in cache if k2[0] not in keep]:
                del cache[k2]

    def mask(self, meshes_cmm: Sequence[trimesh.Trimesh], *, dilate_blocks: int = 1) -> np.ndarray:
        """:meth:`mask_items` for meshes already in CMM coordinates."""
        ident = RigidTransform.identity()
        return self.mask_items([(("mesh", i), m, ident) for i, m in enumerate(meshes_cmm)],
                               dilate_blocks=dilate_blocks)


@dataclass(frozen=True)
class KnownSurfaces:
    """The known world along the camera rays, which bounds an unknown obstacle.

    Attributes
    ----------
    view : ExpectedView
        Casts the rays (and caches the items' scenes).
    static : sequence of (key, mesh, pose)
        Known objects at their tracked poses: an obstacle on a ray ends at the
        first of them the ray meets (or at the table).
    moving : sequence of (key, mesh, pose)
        The machine's moving parts and the probe at the current position: an
        obstacle on a ray that meets one starts behind it (behind all of them),
        each grown by ``gap_mm`` plus 1.5 blocks.
    gap_mm : float
        Least distance kept between an obstacle and a moving part.  It is kept
        above the monitor's ``stop_mm`` (0.5 mm by default): an obstacle built
        around the probe does not put the probe "in contact" (a stop that no
        move away could clear, since every move would start in collision);
        within ``clearance_mm`` the monitor warns, and the engine still refuses
        moves toward the obstacle.
    """

    view: ExpectedView
    static: Sequence[Item] = ()
    moving: Sequence[Item] = ()
    gap_mm: float = 1.0

    def along(self, rect: tuple[int, int, int, int]
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, str]:
        """First static hit, first moving entry, last moving exit (camera z) and the
        plane it lies on over ``rect``, and the stamp of the moving parts met (see
        :meth:`ExpectedView.spans`).
        """
        s, _, _, _ = self.view.spans(self.static, rect)
        m_in, m_out, facet, stamp = self.view.spans(self.moving, rect, gap_mm=self.gap_mm)
        return s, m_in, m_out, facet, stamp


def _fill_holes(foot: np.ndarray) -> np.ndarray:
    """``foot`` with its enclosed holes filled (the outer contours drawn solid)."""
    img = foot.astype(np.uint8)
    contours, _ = cv2.findContours(img, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = np.zeros_like(img)
    cv2.drawContours(out, contours, -1, 1, thickness=cv2.FILLED)
    return out.astype(bool) | foot


def _no_pinches(foot: np.ndarray) -> np.ndarray:
    """Fill one block of every 2 x 2 window whose two blocks touch only at a corner.

    Such a corner would be shared by four walls (not a manifold mesh); filling a
    block only grows the footprint (conservative).
    """
    f = foot.copy()
    while True:
        a, b, c, d = f[:-1, :-1], f[:-1, 1:], f[1:, :-1], f[1:, 1:]
        p1 = a & d & ~b & ~c
        p2 = b & c & ~a & ~d
        if not (p1.any() or p2.any()):
            return f
        f[:-1, 1:] |= p1
        f[:-1, :-1] |= p2


@functools.lru_cache(maxsize=8)
def _perimeter(size: int) -> np.ndarray:
    """Corner offsets ``(di, dj)`` around a ``size`` x ``size`` cell, in the sense
    a -> b -> c -> d of a block (along the top to the right, down, back, up)."""
    k = np.arange(size)
    ring = np.vstack([np.column_stack([np.zeros(size), k]),
                      np.column_stack([k, np.full(size, size)]),
                      np.column_stack([np.full(size, size), size - k]),
                      np.column_stack([size - k, np.zeros(size)])]).astype(np.int64)
    ring.setflags(write=False)
    return ring


def _planar_cells(plane: np.ndarray, foot: np.ndarray, sizes: Sequence[int] = (16, 8, 4, 2)
                  ) -> tuple[list[tuple[int, int, int]], np.ndarray]:
    """Square cells of footprint blocks over which a sheet is one plane.

    Cells are aligned to their size, largest first, and taken when all their
    blocks are in the footprint and free and all their ``(s + 1)^2`` corners carry
    the same plane label (>= 0).

    Returns
    -------
    cells : list of (i, j, size)
    taken : ndarray, shape foot.shape, bool
    """
    h, w = foot.shape
    taken = np.zeros_like(foot)
    cells: list[tuple[int, int, int]] = []
    lab = plane.astype(np.float32)
    for size in sizes:
        rows, cols = h // size, w // size
        if rows == 0 or cols == 0:
            continue
        sub = (slice(0, rows * size), slice(0, cols * size))
        blocks = (foot[sub] & ~taken[sub]).reshape(rows, size, cols, size).all(axis=(1, 3))
        if not blocks.any():
            continue
        # min and max over each cell's (size + 1)^2 corners: erode / dilate with the
        # kernel anchored at its top-left, sampled at the cells' first corners
        kernel = np.ones((size + 1, size + 1), np.uint8)
        src = lab[: rows * size + 1, : cols * size + 1]
        lo = cv2.erode(src, kernel, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
        hi = cv2.dilate(src, kernel, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
        lo, hi = lo[:-1:size, :-1:size], hi[:-1:size, :-1:size]
        for i, j in np.argwhere(blocks & (lo == hi) & (lo >= 0)):
            cells.append((int(i) * size, int(j) * size, size))
            taken[i * size : (i + 1) * size, j * size : (j + 1) * size] = True
    return cells, taken


def _sheet(plane: np.ndarray, foot: np.ndarray, width: int) -> np.ndarray:
    """Triangles of one sheet over the footprint, in the sense a -> b -> c.

    Planar cells (:func:`_planar_cells`) are fans from their centre corner to every
    corner along their sides (so that their sides are the same edges as their
    neighbours'); the other blocks two triangles each.
    """
    cells, taken = _planar_cells(plane, foot)
    ii, jj = np.nonzero(foot & ~taken)
    a = ii * width + jj
    b, c, d = a + 1, a + width + 1, a + width
    tris = [np.column_stack([a, b, c]), np.column_stack([a, c, d])]
    by_size: dict[int, list[tuple[int, int]]] = {}
    for i, j, size in cells:
        by_size.setdefault(size, []).append((i, j))
    for size, corners in by_size.items():
        ring = _perimeter(size)
        ij = np.asarray(corners, dtype=np.int64)
        loop = (ij[:, None, 0] + ring[None, :, 0]) * width + ij[:, None, 1] + ring[None, :, 1]
        centre = (ij[:, 0] + size // 2) * width + ij[:, 1] + size // 2
        nxt = np.roll(loop, -1, axis=1)
        tris.append(np.column_stack([np.repeat(centre, loop.shape[1]), loop.ravel(),
                                     nxt.ravel()]))
    return np.vstack(tris)


def ray_interval_mesh(foot: np.ndarray, near: np.ndarray, far: np.ndarray,
                      rays_cam: np.ndarray, camera2cmm: RigidTransform, *,
                      near_plane: np.ndarray | None = None,
                      far_plane: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The closed mesh of the ray segments ``[near, far]`` over a footprint of blocks.

    Corner ``(i, j)`` of the corner grid carries the ray ``rays_cam[i, j]``
    (camera frame, z = 1) and an interval of depths; block ``(i, j)`` has corners
    ``a = (i, j)``, ``b = (i, j + 1)``, ``c = (i + 1, j + 1)``, ``d = (i + 1, j)``.
    Each footprint block gives two triangles of the near sheet (points
    ``near * ray``) and two of the far sheet over the same rays, and each side of
    a block whose neighbour is outside the footprint a wall quad (two
    triangles) between the sheets along that side's two rays.  Where a sheet is
    one plane (its corners labelled alike in ``near_plane`` / ``far_plane``: the
    top cut, the table, a facet of a grown machine part) over an aligned square
    of 2 to 16 blocks, the square is one fan of triangles instead (exact; a fan
    keeps every corner along its sides, so no edge ends in the middle of
    another).  Every edge is then shared by exactly two triangles
    (the footprint must have no blocks that touch only at a corner:
    :func:`_no_pinches`), with one orientation, flipped if needed so that the
    signed volume is positive.

    Parameters
    ----------
    foot : ndarray, shape (h, w), bool
    near, far : ndarray, shape (h + 1, w + 1), mm
        Depths (camera z), ``near <= far``.
    rays_cam : ndarray, shape (h + 1, w + 1, 3)
    camera2cmm : RigidTransform
    near_plane, far_plane : ndarray, shape (h + 1, w + 1), int, optional
        Which plane each corner's point lies on (equal labels: one plane; -1
        none known; default: none known).

    Returns
    -------
    vertices : ndarray, shape (N, 3), mm
        CMM coordinates, only the vertices the faces use.
    faces : ndarray, shape (K, 3), int64
    """
    h, w = foot.shape
    width = w + 1
    n = (h + 1) * width
    near_pts = near[..., None] * rays_cam
    far_pts = far[..., None] * rays_cam
    none = np.full((h + 1, width), -1, dtype=np.int64)
    tris = [_sheet(none if near_plane is None else near_plane, foot, width),
            _sheet(none if far_plane is None else far_plane, foot, width)[:, ::-1] + n]
    ii, jj = np.nonzero(foot)
    a = ii * width + jj
    pad = np.pad(foot, 1)
    outside = {  # neighbour across each directed side p -> q of the near sheet
        (0, 1): ~pad[ii, jj + 1],      # a -> b, the block above
        (1, 2): ~pad[ii + 1, jj + 2],  # b -> c, the block to the right
        (2, 3): ~pad[ii + 2, jj + 1],  # c -> d, the block below
        (3, 0): ~pad[ii + 1, jj],      # d -> a, the block to the left
    }
    corners = (a, a + 1, a + width + 1, a + width)
    for (pi, qi), out in outside.items():
        p, q = corners[pi][out], corners[qi][out]
        tris += [np.column_stack([q, p, p + n]), np.column_stack([q, p + n, q + n])]
    faces = np.vstack(tris).astype(np.int64)
    pts = np.vstack([near_pts.reshape(-1, 3), far_pts.reshape(-1, 3)])
    used = np.zeros(len(pts), dtype=bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    faces = remap[faces]
    verts = camera2cmm.apply(pts[used])
    # signed volume (divergence theorem) fixes the orientation
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    c0 = verts.mean(axis=0)
    signed = np.einsum("ij,ij->i", v0 - c0, np.cross(v1 - c0, v2 - c0)).sum()
    if signed < 0:
        faces = faces[:, ::-1].copy()
    return verts, faces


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
        The footprint is grown by this many blocks before its volume is taken (the
        partly covered blocks at a sharp outline corner differ too little to detect).
    hidden_extent_mm : float
        A region next to occluded blocks (see :meth:`detect`) continues into the
        connected occluded area (an object partly behind a machine part may
        continue there), up to this far from the region (measured in blocks of
        the table at the region's centre); 0 turns this growth off.
    band_blocks : int
        A region next to skipped blocks that are not occluded (a known outline
        band) is grown into them by this many blocks (the band's width).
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
        hidden_extent_mm: float = 150.0,
        band_blocks: int = 3,
        max_height_mm: float = 300.0,
        table_z_mm: float = 0.0,
    ) -> None:
        ref = np.asarray(reference_image)
        if ref.shape[:2] != (camera.height, camera.width):
            raise ValueError(
                f"reference image is {ref.shape[1]}x{ref.shape[0]}, the camera "
                f"{camera.width}x{camera.height}"
            )
        if not hidden_extent_mm >= 0:
            raise ValueError(f"hidden_extent_mm must be >= 0, got {hidden_extent_mm}")
        self.camera = camera
        self.cmm2camera = cmm2camera
        self.factor = int(factor)
        self.threshold = float(threshold)
        self.noise_k = float(noise_k)
        self.min_pixels = int(min_pixels)
        self.margin_blocks = int(margin_blocks)
        self.hidden_extent_mm = float(hidden_extent_mm)
        self.band_blocks = int(band_blocks)
        self.max_height_mm = float(max_height_mm)
        self.table_z_mm = float(table_z_mm)
        self._base_ref = downsample(ref, self.factor)
        self._ref = self._base_ref.copy()
        self.learned = np.zeros(self._ref.shape, dtype=bool)
        self._camera2cmm = cmm2camera.inverse()
        self._corners: _RayGrid | None = None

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

    def detect(self, image: np.ndarray, known_mask: np.ndarray | None = None,
               surfaces: KnownSurfaces | None = None, *,
               occluded: np.ndarray | None = None) -> list[UnknownRegion]:
        """Regions of ``image`` the reference and the known world do not explain.

        Parameters
        ----------
        image : ndarray, shape (H, W)
        known_mask : ndarray, shape (H / f, W / f), bool, optional
            Blocks covered by the known world (:meth:`ExpectedView.mask`), skipped
            in the comparison.
        surfaces : KnownSurfaces, optional
            The known world's surfaces, which cut the volumes (see the module
            docstring); without them a volume spans table to ``max_height_mm``.
        occluded : ndarray, shape (H / f, W / f), bool, optional
            The part of ``known_mask`` that hides what is behind it (machine
            parts, the probe, a known object whose look is not learned): a region
            continues into the connected occluded blocks it touches, up to
            ``hidden_extent_mm``.  The rest of the mask (the outline band of a
            known object whose look is learned: seen, only not compared) is
            crossed by ``band_blocks`` at most.  Default: all of ``known_mask``.

        Returns
        -------
        list of UnknownRegion
            Largest first.
        """
        changed = self.changed_mask(image, known_mask)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(changed.astype(np.uint8),
                                                               connectivity=8)
        if known_mask is None or not known_mask.any():
            known_mask = occluded = None
        elif occluded is None:
            occluded = known_mask
        else:
            occluded = occluded & known_mask
        hidden_labels = None
        if occluded is not None and self.hidden_extent_mm > 0 and occluded.any():
            _, hidden_labels = cv2.connectedComponents(occluded.astype(np.uint8),
                                                       connectivity=8)
        f = self.factor
        # each region with the masked blocks it may continue behind; regions that
        # share hidden blocks (an object split by a machine part) are one obstacle
        groups: list[tuple[np.ndarray, int]] = []
        for lab in range(1, n):
            area = int(stats[lab, cv2.CC_STAT_AREA]) * f * f
            if area < self.min_pixels:
                continue
            x, y, w, h = (int(stats[lab, k]) for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP,
                                                        cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
            seen = self._seen(labels, lab, (y, x, y + h, x + w), known_mask, occluded,
                              hidden_labels)
            for k in range(len(groups) - 1, -1, -1):
                if np.any(groups[k][0] & seen):
                    other, other_area = groups.pop(k)
                    seen, area = seen | other, area + other_area
            groups.append((seen, area))
        regions = []
        for seen, area in groups:
            ry, rx = np.nonzero(seen)
            y0, x0, y1, x1 = int(ry.min()), int(rx.min()), int(ry.max()) + 1, int(rx.max()) + 1
            vol = self._volume(*self._footprint(seen), surfaces)
            if vol is None:
                continue
            verts, faces, outline, stamp = vol
            regions.append(UnknownRegion(verts, np.vstack([verts.min(0), verts.max(0)]), area,
                                         (x0 * f, y0 * f, x1 * f, y1 * f), outline, faces,
                                         stamp))
        regions.sort(key=lambda r: -r.pixels)
        return regions

    def _grid(self, surfaces: KnownSurfaces | None) -> _RayGrid:
        if surfaces is not None and surfaces.view.factor == self.factor:
            return surfaces.view.corners
        if self._corners is None:
            self._corners = _RayGrid(self.camera, self.factor)
        return self._corners

    def _hidden_reach_blocks(self, box: tuple[int, int, int, int]) -> int:
        """``hidden_extent_mm`` in blocks of the table seen at the region's centre."""
        y0, x0, y1, x1 = box
        i, j = (y0 + y1) // 2, (x0 + x1) // 2
        ray = self._grid(None).rays(i, j, i + 1, j + 1).reshape(3)
        d = self._camera2cmm.apply_vectors(ray[None, :])[0]
        o = self._camera2cmm.translation
        hs, ws = self._ref.shape
        if d[2] >= 0 or o[2] <= self.table_z_mm:
            return max(hs, ws)
        depth = (self.table_z_mm - o[2]) / d[2]
        block_mm = self.factor * depth / self.camera.focal_px
        return int(np.ceil(self.hidden_extent_mm / block_mm))

    def _seen(self, labels: np.ndarray, lab: int, box: tuple[int, int, int, int],
              known_mask: np.ndarray | None, occluded: np.ndarray | None,
              hidden_labels: np.ndarray | None) -> np.ndarray:
        """A region and the masked blocks it may continue behind, shape (H / f, W / f) bool.

        The hidden part: the connected components of ``occluded`` that the region
        touches, within ``hidden_extent_mm`` of it, and the other masked blocks
        within ``band_blocks``.
        """
        hs, ws = labels.shape
        y0, x0, y1, x1 = box
        out = np.zeros((hs, ws), dtype=bool)
        if known_mask is None or occluded is None:
            out[y0:y1, x0:x1] = labels[y0:y1, x0:x1] == lab
            return out
        reach = self._hidden_reach_blocks(box) if hidden_labels is not None else 0
        pad = max(reach, self.band_blocks) + 1
        wy0, wx0 = max(y0 - pad, 0), max(x0 - pad, 0)
        wy1, wx1 = min(y1 + pad, hs), min(x1 + pad, ws)
        comp = labels[wy0:wy1, wx0:wx1] == lab
        win = out[wy0:wy1, wx0:wx1]
        win |= comp
        occ = occluded[wy0:wy1, wx0:wx1]
        dist = cv2.distanceTransform((~comp).astype(np.uint8), cv2.DIST_L2, 5)
        win |= known_mask[wy0:wy1, wx0:wx1] & ~occ & (dist <= self.band_blocks)
        if hidden_labels is not None:
            hl = hidden_labels[wy0:wy1, wx0:wx1]
            touch = cv2.dilate(comp.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            ids = np.unique(hl[touch & occ])
            ids = ids[ids > 0]
            if ids.size:
                win |= np.isin(hl, ids) & occ & (dist <= reach)
        return out

    def _footprint(self, seen: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
        """``seen`` grown by ``margin_blocks``, holes filled, corner-only contacts filled;
        cropped to its bounding box, with that box's top-left block."""
        m = self.margin_blocks
        foot = seen
        if m > 0:
            foot = cv2.dilate(seen.astype(np.uint8),
                              np.ones((2 * m + 1, 2 * m + 1), np.uint8)).astype(bool)
        ry, rx = np.nonzero(foot)
        fy0, fx0, fy1, fx1 = int(ry.min()), int(rx.min()), int(ry.max()) + 1, int(rx.max()) + 1
        foot = _no_pinches(_fill_holes(foot[fy0:fy1, fx0:fx1]))
        return foot, (fy0, fx0)

    def _volume(self, foot: np.ndarray, origin: tuple[int, int],
                surfaces: KnownSurfaces | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str] | None:
        """The footprint's ray-interval mesh (module docstring), or None off the table."""
        gy, gx = origin
        h, w = foot.shape
        grid = self._grid(surfaces)
        gh, gw = grid.shape
        # corners of the footprint, plus one ring for the 3 x 3 maximum of far
        r0, c0 = max(gy - 1, 0), max(gx - 1, 0)
        r1, c1 = min(gy + h + 2, gh), min(gx + w + 2, gw)
        rays = grid.rays(r0, c0, r1, c1)
        d = rays @ self._camera2cmm.rotation.T  # CMM directions, camera z = 1
        o = self._camera2cmm.translation
        dz = d[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z_table = np.where(dz < 0, (self.table_z_mm - o[2]) / dz, np.inf)
            if o[2] > self.max_height_mm:
                z_top = np.where(dz < 0, (self.max_height_mm - o[2]) / dz, np.inf)
            else:  # the camera is below the top cut: the apex of the cone
                z_top = np.full(dz.shape, 1e-3)
        far = z_table
        near = z_top
        stamp = ""
        # which plane each corner's sheet point lies on (0 the top cut or the table,
        # 1 + the facet of a moving part's polytope, -1 not known): equal labels
        # over a square make it one fan
        near_plane = np.zeros(dz.shape, dtype=np.int64)
        if surfaces is not None:
            from scipy.ndimage import maximum_filter

            s, m_in, m_out, facet, stamp = surfaces.along((r0, c0, r1, c1))
            # a known surface ends the ray only where the 3 x 3 corners around it all
            # meet one (at the farthest of them): conservative at its silhouette
            far = np.minimum(far, maximum_filter(s, size=3, mode="nearest"))
            behind = (m_in < far) & (m_out > z_top)
            near = np.where(behind, m_out, z_top)
            near_plane = np.where(behind, 1 + facet, 0)
        sl = (slice(gy - r0, gy - r0 + h + 1), slice(gx - c0, gx - c0 + w + 1))
        near, far, rays, near_plane = near[sl], far[sl], rays[sl], near_plane[sl]
        used = np.zeros((h + 1, w + 1), dtype=bool)
        for di in (0, 1):
            for dj in (0, 1):
                used[di : di + h, dj : dj + w] |= foot
        if not (np.all(np.isfinite(far[used])) and np.all(np.isfinite(near[used]))):
            return None  # rays that never reach the table: not an obstacle on it
        far_plane = np.where(far == z_table[sl], 0, -1)
        far_plane = np.where(far < near, -1, far_plane)
        far = np.maximum(far, near)  # an empty interval: both sheets meet
        near = np.where(used, near, 0.0)
        far = np.where(used, far, 0.0)
        verts, faces = ray_interval_mesh(foot, near, far, rays, self._camera2cmm,
                                         near_plane=near_plane, far_plane=far_plane)
        for z in (self.table_z_mm, self.max_height_mm):  # exactly on the cuts (no -0.0)
            verts[np.abs(verts[:, 2] - z) < 1e-6, 2] = z
        # the footprint's outer block corners, in captured pixels (for drawing)
        f = self.factor
        ring = foot & ~cv2.erode(foot.astype(np.uint8), np.ones((3, 3), np.uint8),
                                 borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
        bi, bj = np.nonzero(ring)
        lo = np.column_stack([(bj + gx) * f - 0.5, (bi + gy) * f - 0.5])
        pts = np.vstack([lo, lo + [f, 0], lo + [0, f], lo + [f, f]]).astype(np.float32)
        outline = cv2.convexHull(pts).reshape(-1, 2).astype(np.float64)
        return verts, faces, outline, stamp


def _open3d() -> Any:
    """open3d, imported on first use (its import takes a second or more)."""
    import open3d

    return open3d
