"""The obstacles as a backend holds them, and whether a probe part is inside a solid.

A BVH is a surface, not a solid (FCL_NOTES 5), so every solid also has an
inside test: primitives and hulls analytically; a mesh by a box rule (a probe
that sticks out of the solid's bounding box is outside), else by the sign of a
distance the backend measured anyway (angle-weighted pseudo-normal at the
nearest triangle, :class:`_MeshSide`), else by open3d's ray-casting occupancy
(built lazily).  Mesh geometries are built once per backend and content key
(:func:`mesh_geometry`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence, Set
from typing import Any

import numpy as np

from cmmvision.collision import bvhcache
from cmmvision.collision.sweep import ConvexPolytope, edge_adjacency
from cmmvision.collision.world import WorldObject

_BVH_CACHE: dict[tuple[str, str], Any] = {}
_OCCUPANCY_CACHE: dict[str, Any] = {}
_SIDE_CACHE: dict[str, Any] = {}


def mesh_geometry(backend: Any, key: str, mesh: Any) -> Any:
    """The backend's BVH of a mesh, built once per (backend, content key) and process,
    and kept on disk where the backend can (:mod:`cmmvision.collision.bvhcache`)."""
    k = (backend.NAME, key)
    geom = _BVH_CACHE.get(k)
    if geom is None:
        geom = _BVH_CACHE[k] = bvhcache.load_or_build(backend, key, mesh.vertices, mesh.faces)
    return geom


class _Obstacle:
    """An object of the world as a backend sees it (``obj``: its collision object), with an
    inside test."""

    def __init__(self, obj: WorldObject, backend: Any) -> None:
        self.name = obj.name
        self.kind = obj.kind
        self.revision = obj.revision
        self.key = obj.key
        self.world2object = obj.pose.inverse()
        self.poly: ConvexPolytope | None = None
        self.params = obj.params
        self.mesh = obj.mesh
        b = backend
        if obj.kind == "box":
            geom: Any = b.box(*obj.params)
        elif obj.kind == "cylinder":
            geom = b.cylinder(obj.params[0], obj.params[1])
        elif obj.kind == "sphere":
            geom = b.sphere(obj.params[0])
        elif obj.kind == "convex":
            self.poly = ConvexPolytope.from_mesh(obj.mesh.vertices, obj.mesh.faces)
            geom = b.convex(self.poly.vertices, self.poly.faces)
        else:
            geom = mesh_geometry(b, obj.key, obj.mesh)
        self.geometry = geom
        self.obj = b.obj(geom, obj.pose.rotation, obj.pose.translation)
        self.bounds = obj.bounds_mm()
        self.local_bounds = np.asarray(obj.mesh.bounds, dtype=np.float64)

    def inside_from(self, part_point_mm: np.ndarray, surface_point_mm: np.ndarray,
                    tri: int) -> bool | None:
        """Whether ``part_point_mm`` is inside this solid, given the nearest point on the
        surface (``surface_point_mm``, on mesh triangle ``tri``) from a distance query;
        None when undecided (see :class:`_MeshSide`).  Primitives answer exactly."""
        if self.kind != "mesh":
            return self.contains(part_point_mm)
        side = _mesh_side(self.key, self.mesh)
        if side is None:
            return None
        out = side.outside(self.world2object.apply(part_point_mm),
                           self.world2object.apply(surface_point_mm), tri)
        return None if out is None else not out

    def contains(self, point_mm: np.ndarray) -> bool:
        """Whether a CMM point is inside this solid."""
        if np.any(point_mm < self.bounds[0]) or np.any(point_mm > self.bounds[1]):
            return False
        p = self.world2object.apply(point_mm)
        if self.kind == "box":
            return bool(np.all(np.abs(p) <= 0.5 * np.asarray(self.params)))
        if self.kind == "cylinder":
            r, h = self.params
            return bool(p[0] ** 2 + p[1] ** 2 <= r * r and abs(p[2]) <= 0.5 * h)
        if self.kind == "sphere":
            return bool(p @ p <= self.params[0] ** 2)
        if self.kind == "convex":
            assert self.poly is not None
            return bool(self.poly.contains(p)[0])
        return _mesh_contains(self.key, self.mesh, p)


def _mesh_contains(key: str, mesh: Any, p_local: np.ndarray) -> bool:
    """Point-in-solid for a watertight mesh (open3d ray-casting occupancy, cached)."""
    scene = _OCCUPANCY_CACHE.get(key)
    if scene is None:
        try:
            import open3d as o3d
        except ImportError:  # pragma: no cover - open3d is a dependency
            return bool(mesh.contains(p_local[None, :])[0])
        core: Any = o3d.core
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                            core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
        _OCCUPANCY_CACHE[key] = scene
    import open3d as o3d

    tensor: Any = o3d.core.Tensor
    q = tensor(np.asarray(p_local, dtype=np.float32).reshape(1, 3))
    return bool(scene.compute_occupancy(q, nthreads=1, nsamples=3).numpy()[0] > 0.5)


class _MeshSide:
    """Which side of a closed mesh a point is on, from its nearest surface point.

    For a point ``p`` whose nearest point on a closed, consistently oriented
    triangle mesh is ``q``, ``p`` is outside iff ``(p - q) . n(q) > 0`` where
    ``n(q)`` is the angle-weighted pseudo-normal at ``q`` (Baerentzen & Aanaes
    2005, "Signed distance computation using the angle weighted pseudonormal"):
    the face normal inside a face, the normalised sum of the two face normals
    on an edge, and the angle-weighted vertex normal at a vertex (trimesh's
    ``weighted_vertex_normals``).  fcl's distance query gives ``p``, ``q`` and
    the triangle of ``q``, so a pair whose distance is measured anyway needs
    no ray casting.  Where the answer is not certain (``q`` not on the
    triangle fcl named, or ``p - q`` nearly tangent) :meth:`outside` returns
    None and the caller casts rays.  Built lazily (an edge sort and the vertex
    normals: about a second and 60 MB for 1M triangles).
    """

    BARY_TOL = 1e-7  # barycentric coordinate counted as 0 (q on an edge / at a vertex)
    PLANE_TOL = 1e-6  # q farther than this (relative) from fcl's triangle: not trusted
    COS_TOL = 1e-6  # |cos(p - q, n)| below this: too tangent to decide

    def __init__(self, mesh: Any) -> None:
        import trimesh

        self.vertices = np.asarray(mesh.vertices, dtype=np.float64)
        self.faces = np.asarray(mesh.faces, dtype=np.int64)
        self.face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        self.adjacency = edge_adjacency(self.faces, len(self.vertices)).astype(np.int32)
        self.vertex_normals = np.asarray(trimesh.geometry.weighted_vertex_normals(
            len(self.vertices), self.faces, self.face_normals, mesh.face_angles))

    def outside(self, p: np.ndarray, q: np.ndarray, tri: int) -> bool | None:
        """Whether ``p`` (mesh frame) is outside, given its nearest mesh point ``q`` on
        triangle ``tri``; None when undecided."""
        if not 0 <= tri < len(self.faces):
            return None
        f = self.faces[tri]
        (ax, ay, az), (bx, by, bz), (cx, cy, cz) = self.vertices[f].tolist()
        qx, qy, qz = q.tolist()
        e0 = (bx - ax, by - ay, bz - az)
        e1 = (cx - ax, cy - ay, cz - az)
        w = (qx - ax, qy - ay, qz - az)
        d00 = e0[0] * e0[0] + e0[1] * e0[1] + e0[2] * e0[2]
        d01 = e0[0] * e1[0] + e0[1] * e1[1] + e0[2] * e1[2]
        d11 = e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2]
        d20 = w[0] * e0[0] + w[1] * e0[1] + w[2] * e0[2]
        d21 = w[0] * e1[0] + w[1] * e1[1] + w[2] * e1[2]
        den = d00 * d11 - d01 * d01
        if not den > 0.0:
            return None  # degenerate triangle
        u1 = (d11 * d20 - d01 * d21) / den  # weight of B
        u2 = (d00 * d21 - d01 * d20) / den  # weight of C
        u0 = 1.0 - u1 - u2  # weight of A
        fn = self.face_normals[tri].tolist()
        scale = math.sqrt(max(d00, d11))
        off_plane = abs(w[0] * fn[0] + w[1] * fn[1] + w[2] * fn[2])
        tol = self.BARY_TOL
        if off_plane > self.PLANE_TOL * scale or min(u0, u1, u2) < -1e3 * tol:
            return None  # q is not on this triangle: do not trust the index
        zero = (u0 <= tol, u1 <= tol, u2 <= tol)
        nz = zero[0] + zero[1] + zero[2]
        if nz == 0:
            n = fn
        elif nz == 1:  # on the edge opposite the zero weight; edge k runs f[k] -> f[k+1]
            k = 1 if zero[0] else 2 if zero[1] else 0
            gn = self.face_normals[int(self.adjacency[tri, k])].tolist()
            n = [fn[0] + gn[0], fn[1] + gn[1], fn[2] + gn[2]]
        else:  # at the vertex with the non-zero weight
            v = int(f[0] if not zero[0] else f[1] if not zero[1] else f[2])
            n = self.vertex_normals[v].tolist()
        px, py, pz = p.tolist()
        sx, sy, sz = px - qx, py - qy, pz - qz
        dot = sx * n[0] + sy * n[1] + sz * n[2]
        size = math.sqrt((sx * sx + sy * sy + sz * sz) * (n[0] ** 2 + n[1] ** 2 + n[2] ** 2))
        if not abs(dot) > self.COS_TOL * size:
            return None
        return dot > 0.0


def _mesh_side(key: str, mesh: Any) -> _MeshSide | None:
    """The cached :class:`_MeshSide` of a mesh; None for a mesh that is not closed."""
    if key not in _SIDE_CACHE:
        try:
            _SIDE_CACHE[key] = _MeshSide(mesh)
        except ValueError:  # open or inconsistently oriented: rays decide
            _SIDE_CACHE[key] = None
    return _SIDE_CACHE[key]


def _inside_pairs(overlap: Sequence[tuple[Any, Any, np.ndarray]], tip_mm: np.ndarray,
                  probe_box: tuple[np.ndarray, np.ndarray] | None, *,
                  skip_tip_of: Set[str] = frozenset(),
                  unsure: Set[str] = frozenset(),
                  evidence: dict[tuple[str, str], tuple[np.ndarray, np.ndarray, int]] | None
                  = None) -> list[tuple[Any, Any]]:
    """The (part, obstacle) pairs of ``overlap`` (no surface contact) where the part is
    inside the solid.

    A part without surface contact is wholly inside or wholly outside a solid.
    The probe's parts are joined, so for every part that follows the tip one
    point decides, once per obstacle: if the probe's bounding box
    ``probe_box`` (the union of its parts' tight boxes, so some point of the
    probe lies on each of its faces) is not inside the obstacle's box, a point
    of the probe is outside the solid and so is all of it (no point test);
    otherwise any point of the probe decides: the part point of a measured
    distance to the obstacle (``evidence[("tip", obstacle)]``: part point,
    surface point, triangle) by the surface's pseudo-normal
    (:meth:`_Obstacle.inside_from`), else the tip by a point test.  Other parts
    (machine) are decided the same way by their own box, evidence (keyed by
    the part's name) and centre.  Obstacles in ``skip_tip_of`` are already in
    contact with the tip; for obstacles in ``unsure`` some probe part was not
    checked (an allowed contact), so neither the box rule nor evidence from
    another part applies and the tip decides.
    """
    ev = evidence or {}
    inside: dict[str, bool] = {}
    hits = []
    for part, ob, c in overlap:
        if part.reference == "tip":
            if ob.name in skip_tip_of:
                continue
            hit = inside.get(ob.name)
            if hit is None:
                sure = ob.name not in unsure
                if sure and probe_box is not None and \
                        not _box_inside(probe_box[0], probe_box[1], ob.bounds):
                    hit = False
                else:
                    got = ev.get(("tip", ob.name)) if sure else None
                    hit = ob.inside_from(*got) if got is not None else None
                    if hit is None:
                        hit = ob.contains(tip_mm)
                inside[ob.name] = hit
        else:
            e = part.extent()
            hit = _box_inside(c - e, c + e, ob.bounds)
            if hit:
                got = ev.get((part.name, ob.name))
                known = ob.inside_from(*got) if got is not None else None
                hit = ob.contains(c) if known is None else known
        if hit:
            hits.append((part, ob))
    return hits


_EVIDENCE_MM = 1e-6  # a measured distance above this decides inside/outside by its points


def _ref_key(part: Any) -> str:
    """Evidence key: the joined probe (``'tip'``) or the machine part's name."""
    return "tip" if part.reference == "tip" else str(part.name)


def _box_inside(lo: np.ndarray, hi: np.ndarray, bounds: np.ndarray) -> bool:
    """Whether the box ``[lo, hi]`` lies inside ``bounds`` (``[[min], [max]]``)."""
    (x0, y0, z0), (x1, y1, z1) = lo.tolist(), hi.tolist()
    (a0, b0, c0), (a1, b1, c1) = bounds.tolist()
    return a0 <= x0 and b0 <= y0 and c0 <= z0 and x1 <= a1 and y1 <= b1 and z1 <= c1
