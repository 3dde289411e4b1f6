"""The collision engine: clearances and exact linear-move checks on python-fcl.

This is the only module that imports ``fcl``.  It follows the measured facts
of ``FCL_NOTES.md`` (pitfall numbers in brackets):

* fresh ``CollisionResult`` / ``DistanceResult`` per query [2];
* ``collide`` decides contact, ``distance`` is only asked of separated pairs [3];
* nearest points are normalised in one place, :func:`_nearest_points` [4];
* a BVH is a surface, so every solid also has an inside test [5]:
  primitives and hulls analytically; a mesh by a box rule (a probe that
  sticks out of the solid's bounding box is outside), else by the sign of a
  distance fcl measured anyway (angle-weighted pseudo-normal at the nearest
  triangle, :class:`_MeshSide`), else by open3d's ray-casting occupancy
  (built lazily);
* transforms only from (rotation matrix, translation), and capsule
  rotations from unit quaternions in fcl's (w, x, y, z) order built by
  :func:`_quat_z` (tested against ``getRotation``) [9];
* cylinders and capsules are centred on their origin [10];
* ``fcl.Convex`` faces are flattened with a count before each face [11];
* ``fcl.continuousCollide`` is never called [1];
* fcl objects are built once and moved with ``setTransform`` [13]; the
  shapes a query needs (swept capsules, inflated shapes) live in reusable
  slots that are re-sized and re-posed (:class:`_Shapes`); an Engine is
  therefore not thread-safe [8]: give each thread its own.

Broad phase.  Every obstacle's world AABB is kept in one numpy array,
refreshed only for objects whose revision changed (the World's version
counter tells when to look).  A query computes the moving parts' AABBs and
the AABB-to-AABB distance to every obstacle in one vectorised step; only
pairs whose AABBs overlap are given to ``collide``, and distances are
computed best-first by that lower bound, stopping as soon as the bound
exceeds the best distance found (branch and bound); a pair is first tested
with shapes inflated by the bound, which costs a ``collide`` instead of a
``distance``, unless the boxes already prove it closer.  For a move's
minimum clearance the contact tests of the parts other than the tip wait
for that branch and bound: a pair proven farther than the best distance so
far cannot touch.  Far objects cost one row of a numpy comparison.  (fcl's
``DynamicAABBTreeCollisionManager`` gives the same pruning but needs a
Python callback per candidate pair and an ``update()`` after every move
[12]; for tens of objects the array is faster.)

The table is the solid half-space below ``table_z_mm``; its distance, contact
and first-contact fraction are computed analytically from each part's lowest
point (exact, and free).

Linear moves.  The axes only translate, so a convex part sweeps the Minkowski
sum of itself and the move segment.  The tip sphere sweeps an fcl ``Capsule``
(exact); a cylinder moving along its own axis sweeps a longer ``Cylinder``
(exact); otherwise a cylinder sweeps the exact sum of its circumscribed
prism and the segment (:mod:`cmmvision.collision.sweep`), so a verdict never
misses a contact and a clearance is low by at most the prism's sagitta
(default 0.004 mm, see :attr:`Engine.sagitta_mm`).  Machine boxes sweep exact
polytopes.  Obstacles stay BVH meshes (non-convex parts need no
decomposition because only the convex probe moves).  One ``collide`` per
candidate pair gives the verdict; the fraction of first contact is found by
bisection on the swept prefix ``hull(start, start + t d)``.
"""

from __future__ import annotations

import array
import math
import threading
from collections.abc import Callable, Sequence, Set
from dataclasses import dataclass, field
from typing import Any

import fcl
import numpy as np

from cmmvision.collision.probe import ProbeSpec, head_rotation
from cmmvision.collision.scene import TABLE, Safety
from cmmvision.collision.sweep import (
    DEFAULT_SAGITTA_MM,
    ConvexPolytope,
    bisect_first,
    box_polytope,
    cylinder_prism,
    edge_adjacency,
    prism_sides,
    sweep_polytope,
)
from cmmvision.collision.world import World, WorldObject
from cmmvision.exceptions import CollisionError

_BVH_CACHE: dict[str, Any] = {}
_OCCUPANCY_CACHE: dict[str, Any] = {}
_SIDE_CACHE: dict[str, Any] = {}
_CREQ = fcl.CollisionRequest()
_CREQ_CONTACT = fcl.CollisionRequest(num_max_contacts=1, enable_contact=True)
_DREQ = fcl.DistanceRequest(enable_nearest_points=True)
_BVH_NODE = fcl.CollisionObject(fcl.BVHModel()).getNodeType()
_SPHERE_NODE = fcl.CollisionObject(fcl.Sphere(1.0)).getNodeType()


# ------------------------------------------------------------------ results
@dataclass(frozen=True)
class Closest:
    """The nearest pair: object, probe (or machine) part, and the nearest points.

    ``point_mm`` lies on the object, ``probe_point_mm`` on the part; both (3,), CMM mm.
    """

    object: str
    probe_part: str
    distance_mm: float
    point_mm: np.ndarray
    probe_point_mm: np.ndarray

    def to_json(self) -> dict[str, Any]:
        return {"object": self.object, "probe_part": self.probe_part,
                "point_mm": _round(self.point_mm)}


@dataclass(frozen=True)
class Contact:
    """A contact (or the first approach within ``stop_mm``) along a move.

    ``fraction`` is how far along the move (0 to 1); ``point_mm`` (3,) is on the object.
    """

    object: str
    probe_part: str
    fraction: float
    point_mm: np.ndarray
    touching: bool = True

    def to_json(self) -> dict[str, Any]:
        return {"object": self.object, "probe_part": self.probe_part,
                "fraction": round(float(self.fraction), 6), "point_mm": _round(self.point_mm)}


@dataclass(frozen=True)
class PairClearance:
    """Distance of one (part, object) pair; ``0`` and ``in_contact`` when they touch."""

    object: str
    probe_part: str
    distance_mm: float
    in_contact: bool
    point_mm: np.ndarray | None = None
    probe_point_mm: np.ndarray | None = None


@dataclass(frozen=True)
class Clearance:
    """Result of :meth:`Engine.clearance` at one probe position.

    Geometry only: :func:`cmmvision.monitor.policy.position_status` makes the
    verdict.

    Parameters
    ----------
    min_clearance_mm : float
        Smallest distance from any probe/machine part to any object or the table; 0 in contact.
    in_contact : bool
    closest : Closest or None
        The nearest pair when separated.
    contacts : tuple of PairClearance
        The pairs in contact (surface contact or a part inside a solid).
    pairs : tuple of PairClearance
        Every pair within ``within_mm`` (default the warn threshold), nearest first.
    """

    min_clearance_mm: float
    in_contact: bool
    closest: Closest | None
    contacts: tuple[PairClearance, ...] = ()
    pairs: tuple[PairClearance, ...] = ()


@dataclass(frozen=True)
class MoveCheck:
    """Result of :meth:`Engine.check_move` for a linear move.

    Geometry only: :func:`cmmvision.monitor.policy.move_status` makes the
    verdict.

    Parameters
    ----------
    min_clearance_mm : float
        Minimum clearance over the whole move (0 when touching); ``inf`` when
        not computed (``clearance=False`` and nothing within ``clearance_mm``).
    contact : Contact or None
        The first contact (``touching``), or else the first approach within
        ``stop_mm`` (``touching`` False); None when the move never comes that close.
    closest : Closest or None
        Where the minimum clearance is attained, when separated.
    start_mm, end_mm : ndarray, shape (3,)
    head_angles_deg : tuple of float
    """

    min_clearance_mm: float
    contact: Contact | None
    closest: Closest | None
    start_mm: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(3))
    end_mm: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(3))
    head_angles_deg: tuple[float, float] = (0.0, 0.0)

    @property
    def touching(self) -> bool:
        """Whether some part touches an object (or starts inside a solid) on the move."""
        return self.contact is not None and self.contact.touching


def _round(v: np.ndarray, nd: int = 4) -> list[float]:
    return [round(float(x), nd) for x in np.asarray(v).reshape(-1)]


# ------------------------------------------------------------- fcl helpers
def _tf(rotation: np.ndarray, translation: np.ndarray) -> Any:
    """An fcl.Transform from a 3x3 rotation matrix and a translation only [9]."""
    return fcl.Transform(np.asarray(rotation, dtype=np.float64),
                         np.asarray(translation, dtype=np.float64))


def bvh_model(vertices: np.ndarray, faces: np.ndarray) -> Any:
    """An fcl BVHModel (OBBRSS) of a triangle mesh."""
    m = fcl.BVHModel()
    m.beginModel(len(vertices), len(faces))
    m.addSubModel(np.ascontiguousarray(vertices, dtype=np.float64),
                  np.ascontiguousarray(faces, dtype=np.int64))
    m.endModel()
    return m


def convex_geometry(vertices: np.ndarray, faces: np.ndarray) -> Any:
    """An fcl.Convex with faces flattened as ``[3, i, j, k, 3, ...]`` [11]."""
    f = np.asarray(faces, dtype=np.int64)
    flat = np.empty((len(f), 4), dtype=np.int64)
    flat[:, 0] = 3
    flat[:, 1:] = f
    return fcl.Convex(np.ascontiguousarray(vertices, dtype=np.float64), len(f), flat.ravel())


def collide(o1: Any, o2: Any) -> bool:
    """Whether two fcl objects touch (fresh result per call [2])."""
    return bool(fcl.collide(o1, o2, _CREQ, fcl.CollisionResult()) > 0)


def contact_point(o1: Any, o2: Any) -> np.ndarray | None:
    """One contact position (world frame) of two touching objects, or None."""
    res = fcl.CollisionResult()
    if fcl.collide(o1, o2, _CREQ_CONTACT, res) and res.contacts:
        return np.asarray(res.contacts[0].pos, dtype=np.float64)
    return None


def _quat_z(ux: float, uy: float, uz: float) -> tuple[float, float, float, float]:
    """A unit quaternion ``(w, x, y, z)`` (fcl's order [9]) turning ``e_z`` onto ``u``.

    The shortest arc: a turn by ``theta = atan2(s, u_z)`` (``s = |(u_x, u_y)|``)
    about the axis ``e_z x u / s = (-u_y, u_x, 0) / s``, so
    ``q = (cos(theta / 2), -u_y / s sin(theta / 2), u_x / s sin(theta / 2), 0)``;
    accurate for every direction (``u = -e_z``: the half turn about x).
    """
    s = math.hypot(ux, uy)
    if s == 0.0:
        return (1.0, 0.0, 0.0, 0.0) if uz >= 0.0 else (0.0, 1.0, 0.0, 0.0)
    half = 0.5 * math.atan2(s, uz)
    k = math.sin(half) / s
    return (math.cos(half), -uy * k, ux * k, 0.0)


class _Shapes:
    """Reusable fcl objects for the shapes a query builds (capsules, spheres, cylinders, boxes).

    Building a geometry, a transform and a ``CollisionObject`` costs several
    microseconds of Python per shape, more than a ``collide`` that the AABBs
    reject, and every dropped object leaks [13].  So each shape lives in a
    *slot* ``(kind, role, part, index)``, built once and then re-sized in
    place (``radius``, ``lz``, ``side`` are fcl properties; ``computeLocalAABB``
    refreshes the bounding data the object's pose uses) and re-posed with
    ``setQuatRotation`` / ``setRotation`` and ``setTranslation``.  A slot's
    object is valid until that slot is filled again, so shapes that must live
    together use different roles: ``'sweep'`` (a part's sweep over the whole
    move), ``'prefix'`` (sweeps during the bisection), ``'inflate'``,
    ``'bound'``.  Not thread-safe, like the Engine that owns it [8].
    """

    def __init__(self) -> None:
        self._slots: dict[tuple[str, str, str, int], tuple[Any, Any]] = {}

    def _slot(self, key: tuple[str, str, str, int]) -> tuple[Any, Any]:
        s = self._slots.get(key)
        if s is None:
            kind = key[0]
            geom = (fcl.Sphere(1.0) if kind == "sphere" else fcl.Capsule(1.0, 1.0)
                    if kind == "capsule" else fcl.Cylinder(1.0, 1.0) if kind == "cylinder"
                    else fcl.Box(1.0, 1.0, 1.0))
            s = self._slots[key] = (geom, fcl.CollisionObject(geom))
        return s

    def sphere(self, role: str, name: str, k: int, c: np.ndarray, r: float) -> Any:
        """The ball of radius ``r`` about ``c``."""
        geom, obj = self._slot(("sphere", role, name, k))
        geom.radius = r
        geom.computeLocalAABB()
        obj.setTranslation(c)
        return obj

    def capsule(self, role: str, name: str, k: int, p0: np.ndarray, p1: np.ndarray,
                r: float) -> Any:
        """The capsule ``[p0, p1] (+) ball(r)`` (a ball when ``p0 == p1``) [10]."""
        x0, y0, z0 = p0.tolist()
        x1, y1, z1 = p1.tolist()
        ax, ay, az = x1 - x0, y1 - y0, z1 - z0
        length = math.sqrt(ax * ax + ay * ay + az * az)
        if length == 0.0:
            return self.sphere(role, name, k, p0, r)
        return self._capsule_at(role, name, k, r, length,
                                _quat_z(ax / length, ay / length, az / length),
                                x0 + 0.5 * ax, y0 + 0.5 * ay, z0 + 0.5 * az)

    def _capsule_at(self, role: str, name: str, k: int, r: float, length: float,
                    q: tuple[float, float, float, float], x: float, y: float, z: float) -> Any:
        """A capsule of radius ``r``, segment ``length``, rotation ``q``, centre (x, y, z)."""
        geom, obj = self._slot(("capsule", role, name, k))
        geom.radius = r
        geom.lz = length
        geom.computeLocalAABB()
        obj.setQuatRotation(q)
        obj.setTranslation(_Vertex("d", (x, y, z)))
        return obj

    def cylinder(self, role: str, name: str, k: int, rotation: np.ndarray, c: np.ndarray,
                 r: float, lz: float) -> Any:
        """The cylinder of radius ``r``, length ``lz``, centre ``c``, axis ``rotation[:, 2]``."""
        geom, obj = self._slot(("cylinder", role, name, k))
        geom.radius = r
        geom.lz = lz
        geom.computeLocalAABB()
        obj.setRotation(rotation)
        obj.setTranslation(c)
        return obj

    def box(self, role: str, name: str, k: int, rotation: np.ndarray,
            c: np.ndarray | Sequence[float], size: np.ndarray | Sequence[float]) -> Any:
        """The box of edge lengths ``size`` centred on ``c`` (an array or :class:`_Vertex`),
        axes ``rotation``."""
        geom, obj = self._slot(("box", role, name, k))
        geom.side = size
        geom.computeLocalAABB()
        obj.setRotation(rotation)
        obj.setTranslation(c)
        return obj

    def swept_capsule(self, role: str, name: str, c: np.ndarray,
                      ends: tuple[tuple[float, float, float], tuple[float, float, float]],
                      r: float, d: np.ndarray, *, start_edge: bool = False,
                      qa: tuple[float, float, float, float] | None = None) -> list[Any]:
        """The capsule ``[p0, p1] (+) ball(r)`` swept by ``d``, exactly, as fcl objects,
        with ``p0, p1 = c + ends`` (``ends``: offsets as floats, :meth:`_Part.end_offsets`).

        The sweep is ``parallelogram (+) ball(r)``: the parallelogram thickened by
        ``r`` on both sides (a parallelepiped, an fcl.Convex) together with capsules
        on its edges.  The edge ``[p0, p0 + d]`` is left out unless ``start_edge``: for
        a stylus it lies inside the tip's own sweep (the tip's radius is at least ``r``).
        """
        cx, cy, cz = c.tolist()
        (ux, uy, uz), (vx, vy, vz) = ends
        x0, y0, z0 = cx + ux, cy + uy, cz + uz
        x1, y1, z1 = cx + vx, cy + vy, cz + vz
        dx, dy, dz = d.tolist()
        ax, ay, az = x1 - x0, y1 - y0, z1 - z0
        la = math.sqrt(ax * ax + ay * ay + az * az)
        ld = math.sqrt(dx * dx + dy * dy + dz * dz)
        if la == 0.0 or ld == 0.0:  # a ball, or no move: no parallelogram
            p0 = np.array([x0, y0, z0])
            out = [self.capsule(role, name, 0, p0, np.array([x1, y1, z1]), r),
                   self.capsule(role, name, 1, p0, p0 + d, r)]
            return out
        # plain floats: these are built several times per query
        if qa is None:  # (``qa``: the rotation to the axis direction, when known)
            qa = _quat_z(ax / la, ay / la, az / la)
        qd = _quat_z(dx / ld, dy / ld, dz / ld)
        mx, my, mz = x0 + 0.5 * ax, y0 + 0.5 * ay, z0 + 0.5 * az
        out = [self._capsule_at(role, name, 0, r, la, qa, mx, my, mz),
               self._capsule_at(role, name, 1, r, la, qa, mx + dx, my + dy, mz + dz),
               self._capsule_at(role, name, 2, r, ld, qd, x1 + 0.5 * dx, y1 + 0.5 * dy,
                                z1 + 0.5 * dz)]
        if start_edge:
            out.append(self._capsule_at(role, name, 3, r, ld, qd, x0 + 0.5 * dx,
                                        y0 + 0.5 * dy, z0 + 0.5 * dz))
        nx, ny, nz = ay * dz - az * dy, az * dx - ax * dz, ax * dy - ay * dx  # axis x d
        nn = math.sqrt(nx * nx + ny * ny + nz * nz)
        if nn > 1e-12:
            f = r / nn
            out.append(_Deferred(slab_object, (x0, y0, z0, ax, ay, az, dx, dy, dz,
                                               nx * f, ny * f, nz * f)))
        return out


class _Vertex(array.array):
    """A float64 3-vector that python-fcl's ``Convex`` takes without a copy.

    python-fcl converts each vertex with ``vertex.astype(numpy.float64)`` into a
    typed memoryview; an ``array.array('d')`` that returns itself skips that
    numpy call (about 0.5 us a vertex, a third of a slab's construction).
    """

    __slots__ = ()

    def astype(self, dtype: Any) -> _Vertex:
        return self


_LOCAL = threading.local()  # per thread: the slab's 8 reused vertices


def slab_object(*g: float) -> Any:
    """An fcl object of the hexahedron ``p0 + i a + j d + k n`` (``i, j`` in {0, 1},
    ``k`` in {-1, 1}; ``g = (p0, a, d, n)`` as 12 floats, ``(a, d, n)`` right handed),
    built from its six quad faces [11].

    Its 8 corners (``_SLAB`` order: index ``4 i + 2 j + (k + 1) / 2``) are written
    in plain floats into reused vertices (python-fcl's ``Convex`` copies them), no
    numpy on the way.
    """
    x, y, z, ax, ay, az, dx, dy, dz, nx, ny, nz = g
    vs = getattr(_LOCAL, "slab", None)
    if vs is None:
        vs = _LOCAL.slab = [_Vertex("d", (0.0, 0.0, 0.0)) for _ in range(8)]
    v0, v1, v2, v3, v4, v5, v6, v7 = vs
    mx, my, mz = x - nx, y - ny, z - nz  # (i, j) = (0, 0), k = -1 and + 1
    px, py, pz = x + nx, y + ny, z + nz
    v0[0], v0[1], v0[2] = mx, my, mz
    v1[0], v1[1], v1[2] = px, py, pz
    v2[0], v2[1], v2[2] = mx + dx, my + dy, mz + dz  # (0, 1)
    v3[0], v3[1], v3[2] = px + dx, py + dy, pz + dz
    mx, my, mz, px, py, pz = mx + ax, my + ay, mz + az, px + ax, py + ay, pz + az  # (1, 0)
    v4[0], v4[1], v4[2] = mx, my, mz
    v5[0], v5[1], v5[2] = px, py, pz
    v6[0], v6[1], v6[2] = mx + dx, my + dy, mz + dz  # (1, 1)
    v7[0], v7[1], v7[2] = px + dx, py + dy, pz + dz
    return fcl.CollisionObject(fcl.Convex(vs, _SLAB_QUAD_COUNT, _SLAB_FACES))


def _nearest_points(o1: Any, o2: Any, res: Any, d: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest points of ``distance(o1, o2)`` as (on o1, on o2), world frame [4].

    Measured on python-fcl 0.7: with a BVHModel operand the mesh point comes
    first whatever the argument order, and for a Sphere both points are in
    the objects' local frames; shape-shape pairs come in (o1, o2) order in
    the world frame.  The interpretation is checked against the distance.
    """
    p, q = (np.asarray(x, dtype=np.float64) for x in res.nearest_points)
    t1, t2 = o1.getNodeType(), o2.getNodeType()
    mesh1, mesh2 = t1 == _BVH_NODE, t2 == _BVH_NODE
    if mesh1 or mesh2:
        mesh_obj, shape_obj = (o1, o2) if mesh1 else (o2, o1)
        pm, ps = p, q
        if shape_obj.getNodeType() == _SPHERE_NODE:
            pm = mesh_obj.getRotation() @ pm + mesh_obj.getTranslation()
            ps = shape_obj.getRotation() @ ps + shape_obj.getTranslation()
        a, b = (pm, ps) if mesh1 else (ps, pm)
    else:
        a, b = p, q
    # Touching (d = 0, or fcl's denormal "distance" of a penetrating primitive,
    # FCL_NOTES pitfall 3): fcl's points are arbitrary there, so no check.
    if d > 1e-12 and abs(_norm(a - b) - d) > 1e-6 + 1e-6 * abs(d):
        if abs(_norm(b - a) - d) > 1e-4 + 1e-4 * abs(d):
            raise CollisionError(f"fcl nearest points inconsistent with distance {d}")
    return a, b


def distance(o1: Any, o2: Any) -> tuple[float, np.ndarray, np.ndarray]:
    """Distance and nearest points (on o1, on o2) of two *separated* objects [3]."""
    return _distance_tri(o1, o2)[:3]


def _distance_tri(o1: Any, o2: Any) -> tuple[float, np.ndarray, np.ndarray, int]:
    """:func:`distance` and the index of the mesh triangle holding the nearest point
    (-1 without a mesh operand).  Measured on python-fcl 0.7: the mesh's triangle
    comes in ``b1`` whatever the argument order (``b2`` is -1 for a shape)."""
    d, res = _distance_raw(o1, o2)
    a, b = _nearest_points(o1, o2, res, d)
    return d, a, b, int(res.b1)


def _distance_raw(o1: Any, o2: Any) -> tuple[float, Any]:
    """fcl's distance (0 for its penetration answers) and its raw DistanceResult."""
    res = fcl.DistanceResult()
    d = float(fcl.distance(o1, o2, _DREQ, res))
    if not d > 0.0:
        # fcl's answer for a pair it finds penetrating (-1 for convex shapes, a
        # denormal for a primitive in a mesh, FCL_NOTES pitfall 3), even where
        # collide() said separated: count it as touching, the safe side.
        d = 0.0
    return d, res


# --------------------------------------------------------------- obstacles
class _Obstacle:
    """An object of the world as fcl sees it, with an inside test."""

    def __init__(self, obj: WorldObject) -> None:
        self.name = obj.name
        self.kind = obj.kind
        self.revision = obj.revision
        self.key = obj.key
        self.world2object = obj.pose.inverse()
        self.poly: ConvexPolytope | None = None
        self.params = obj.params
        self.mesh = obj.mesh
        if obj.kind == "box":
            geom: Any = fcl.Box(*obj.params)
        elif obj.kind == "cylinder":
            geom = fcl.Cylinder(obj.params[0], obj.params[1])
        elif obj.kind == "sphere":
            geom = fcl.Sphere(obj.params[0])
        elif obj.kind == "convex":
            self.poly = ConvexPolytope.from_mesh(obj.mesh.vertices, obj.mesh.faces)
            geom = convex_geometry(self.poly.vertices, self.poly.faces)
        else:
            geom = _BVH_CACHE.get(obj.key)
            if geom is None:
                geom = bvh_model(obj.mesh.vertices, obj.mesh.faces)
                _BVH_CACHE[obj.key] = geom
        self.geometry = geom
        self.fcl = fcl.CollisionObject(geom, _tf(obj.pose.rotation, obj.pose.translation))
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


# ------------------------------------------------------------ moving parts
@dataclass
class _Part:
    """A probe or machine part: its stationary fcl object and sweep templates."""

    name: str
    kind: str  # 'sphere' | 'cylinder' | 'box'
    radius_mm: float
    local_z0: float  # cylinder extent along the local axis (probe parts)
    local_z1: float
    rotation: np.ndarray  # part frame -> CMM (head rotation, or identity for machine)
    offset_mm: np.ndarray  # centre of the part relative to the reference point
    follows: np.ndarray  # how the part moves with the tip displacement (1 = fully)
    half_mm: np.ndarray  # box half sizes
    ignore: frozenset[str]
    obj: Any = None
    poly: ConvexPolytope | None = None  # circumscribed prism / box, in the part frame
    reference: str = "tip"
    capsule: bool = False  # its end caps lie inside the neighbours: sweep it as a capsule
    bound: bool = False  # prism sweep (costly): pre-test on a bounding capsule sweep
    _extent: np.ndarray | None = None
    _ends: tuple[np.ndarray, np.ndarray] | None = None
    _end_offsets: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    _quat: tuple[float, float, float, float] | None = None

    def center(self, ref_mm: np.ndarray) -> np.ndarray:
        return ref_mm * self.follows + self.offset_mm

    def axis(self) -> np.ndarray:
        return self.rotation[:, 2]

    def ends(self) -> tuple[np.ndarray, np.ndarray]:
        """Offsets of the ends of the part's axis segment from its centre (cached)."""
        if self._ends is None:
            u = self.axis()
            self._ends = (self.local_z0 * u, self.local_z1 * u)
        return self._ends

    def end_offsets(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """:meth:`ends` as plain floats (cached), for :meth:`_Shapes.swept_capsule`."""
        if self._end_offsets is None:
            e0, e1 = self.ends()
            x0, y0, z0 = e0.tolist()
            x1, y1, z1 = e1.tolist()
            self._end_offsets = ((x0, y0, z0), (x1, y1, z1))
        return self._end_offsets

    def axis_quat(self) -> tuple[float, float, float, float]:
        """The rotation taking ``e_z`` to the part's axis, as fcl's quaternion (cached)."""
        if self._quat is None:
            self._quat = _quat_z(*self.axis().tolist())
        return self._quat

    def extent(self) -> np.ndarray:
        """Half sizes (3,) of the part's CMM-axis-aligned bounding box (it only translates).

        A cylinder of axis ``u``, half length ``h`` and radius ``r`` reaches
        ``|u_i| h + r sqrt(1 - u_i^2)`` along axis ``i``; a box ``|R| half``.
        """
        e = self._extent
        if e is None:
            if self.kind == "sphere":
                e = np.full(3, self.radius_mm)
            elif self.kind == "cylinder":
                u = self.axis()
                half = 0.5 * (self.local_z1 - self.local_z0)
                e = np.abs(u) * half + self.radius_mm * np.sqrt(np.clip(1.0 - u * u, 0.0, 1.0))
            else:
                e = np.abs(self.rotation) @ self.half_mm
            self._extent = e
        return e

    def aabb(self, center: np.ndarray) -> np.ndarray:
        e = self.extent()
        return np.vstack([center - e, center + e])

    def lowest_z(self, center: np.ndarray) -> float:
        return float(self.aabb(center)[0, 2])




@dataclass(frozen=True)
class _Layout:
    """The moving parts as arrays, for one vectorised broad phase per query.

    Part ``k``'s centre is ``ref * follows[k] + offsets[k]`` and its CMM-axis
    box ``centre -+ extents[k]``; ``tip[k]`` tells the parts of the joined probe,
    which follow the tip fully, so their union box is ``tip + [probe_lo, probe_hi]``.
    ``signs`` (``[follows, -follows]``, (P, 2, 3)) and ``signed_offsets``
    (``[offsets - extents, -(offsets + extents)]``) give the boxes as ``[lo, -hi]``
    in one product: ``ref * signs + signed_offsets``.
    """

    follows: np.ndarray  # (P, 3)
    offsets: np.ndarray  # (P, 3)
    extents: np.ndarray  # (P, 3)
    tip: np.ndarray  # (P,) bool
    probe_lo: np.ndarray  # (3,)
    probe_hi: np.ndarray  # (3,)
    signs: np.ndarray  # (P, 2, 3)
    signed_offsets: np.ndarray  # (P, 2, 3)

    @classmethod
    def of(cls, parts: Sequence[_Part]) -> _Layout:
        follows = np.array([p.follows for p in parts])
        offsets = np.array([p.offset_mm for p in parts])
        extents = np.array([p.extent() for p in parts])
        tip = np.array([p.reference == "tip" for p in parts])
        return cls(follows, offsets, extents, tip, (offsets - extents)[tip].min(axis=0),
                   (offsets + extents)[tip].max(axis=0),
                   np.stack([follows, -follows], axis=1),
                   np.stack([offsets - extents, -(offsets + extents)], axis=1))


class Engine:
    """Clearance and move checks of the probe (and machine) against a :class:`World`.

    Parameters
    ----------
    world : World
        Read at every query; changes are picked up through ``world.version``.
    probe : ProbeSpec, optional
        The probe; default ``world.probe``.  Change with :meth:`set_probe`.
    machine : bool
        Include the machine's moving parts (when the world has a machine).
    sagitta_mm : float
        Bound on how far the circumscribed prisms of swept cylinders stick
        out (the clearance of a swept cylinder is low by at most this).

    Notes
    -----
    Not thread-safe (fcl objects carry their poses): one Engine per thread.
    """

    def __init__(self, world: World, probe: ProbeSpec | None = None, *, machine: bool = True,
                 sagitta_mm: float = DEFAULT_SAGITTA_MM) -> None:
        self.world = world
        self.sagitta_mm = float(sagitta_mm)
        self.use_machine = bool(machine)
        self._probe = probe or world.probe
        self._obstacles: dict[str, _Obstacle] = {}
        self._names: list[str] = []
        self._lo = np.zeros((0, 3))
        self._hi = np.zeros((0, 3))
        self._box6 = np.zeros((0, 6))
        self._diag: list[float] = []  # diagonal of each obstacle's box
        self._synced = -1
        self._parts_cache: dict[tuple[float, float], list[_Part]] = {}
        self._layouts: dict[tuple[float, float], _Layout] = {}
        self._shapes = _Shapes()

    # ------------------------------------------------------------ settings
    @property
    def probe(self) -> ProbeSpec:
        return self._probe

    @property
    def safety(self) -> Safety:
        return self.world.safety

    def set_probe(self, probe: ProbeSpec) -> None:
        """Mount another probe (stylus, head angles); rebuilds the part templates."""
        self._probe = probe
        self._parts_cache.clear()
        self._layouts.clear()

    def set_head_angles(self, head_angles_deg: Sequence[float]) -> None:
        """Index the head to ``(A, B)`` degrees (the default for later queries)."""
        self._probe = self._probe.with_head_angles(head_angles_deg)

    # ----------------------------------------------------------- world sync
    def _sync(self) -> None:
        if self._synced == self.world.version:
            return
        current = {o.name: o for o in self.world.objects}
        for name in list(self._obstacles):
            if name not in current:
                del self._obstacles[name]
        for name, obj in current.items():
            have = self._obstacles.get(name)
            if have is None or have.revision != obj.revision:
                if have is not None and have.key == obj.key:
                    have.revision = obj.revision
                    have.world2object = obj.pose.inverse()
                    have.fcl.setTransform(_tf(obj.pose.rotation, obj.pose.translation))
                    have.bounds = obj.bounds_mm()
                else:
                    self._obstacles[name] = _Obstacle(obj)
        self._names = list(self._obstacles)
        obs = [self._obstacles[n] for n in self._names]
        self._lo = np.array([o.bounds[0] for o in obs]).reshape(-1, 3)
        self._hi = np.array([o.bounds[1] for o in obs]).reshape(-1, 3)
        self._box6 = np.concatenate([-self._hi, self._lo], axis=1)  # [-hi, lo], (N, 6)
        self._diag = np.linalg.norm(self._hi - self._lo, axis=1).tolist()
        self._synced = self.world.version

    def _parts(self, head_angles_deg: Sequence[float] | None) -> list[_Part]:
        ab = tuple(float(x) for x in (self._probe.head_angles_deg if head_angles_deg is None
                                      else head_angles_deg))
        if len(ab) != 2:
            raise ValueError(f"head_angles_deg must be (A, B), got {head_angles_deg}")
        key = (ab[0], ab[1])
        parts = self._parts_cache.get(key)
        if parts is not None:
            return parts
        if len(self._parts_cache) >= MAX_ANGLE_LAYOUTS:
            # a long-running guard sees new head angles at every rotation it checks:
            # keep the caches bounded (a dropped fcl object leaks ~32 bytes, a kept one
            # its whole geometry)
            self._parts_cache.clear()
            self._layouts.clear()
        rot = head_rotation(key)
        parts = []
        specs = self._probe.parts()
        for k, pp in enumerate(specs):
            if pp.kind == "sphere":
                geom: Any = fcl.Sphere(pp.radius_mm)
                part = _Part(pp.name, "sphere", pp.radius_mm, 0.0, 0.0, rot, np.zeros(3),
                             np.ones(3), np.zeros(3), frozenset())
            else:
                geom = fcl.Cylinder(pp.radius_mm, pp.length_mm)
                mid = 0.5 * (pp.start_mm + pp.end_mm)
                half = 0.5 * pp.length_mm
                part = _Part(pp.name, "cylinder", pp.radius_mm, -half, half, rot,
                             rot[:, 2] * mid, np.ones(3), np.zeros(3), frozenset())
                part.poly = _prism(pp.radius_mm, -half, half,
                                   prism_sides(pp.radius_mm, self.sagitta_mm))
                part.capsule = k + 1 < len(specs) and _holds_cap(specs[k - 1], pp.radius_mm) \
                    and _holds_cap(specs[k + 1], pp.radius_mm)
                part.bound = not part.capsule
            part.obj = fcl.CollisionObject(geom, _tf(rot, np.zeros(3)))
            parts.append(part)
        machine = self.world.machine if self.use_machine else None
        if machine is not None:
            pivot_off = self._probe.total_length_mm * rot[:, 2]
            for mp in machine.parts:
                if mp.kind == "box":
                    geom = fcl.Box(*mp.size_mm)
                    poly = _box(mp.size_mm)
                    half_mm = 0.5 * mp.size_mm
                else:
                    geom = fcl.Cylinder(mp.size_mm[0], mp.size_mm[2])
                    poly = _prism(mp.size_mm[0], -0.5 * mp.size_mm[2], 0.5 * mp.size_mm[2],
                                  prism_sides(mp.size_mm[0], self.sagitta_mm))
                    half_mm = np.zeros(3)
                # centre = follows * (tip + pivot_off) + center_mm
                kind = "box" if mp.kind == "box" else "cylinder"
                part = _Part(mp.name, kind, float(mp.size_mm[0]) if kind == "cylinder" else 0.0,
                             -0.5 * mp.size_mm[2], 0.5 * mp.size_mm[2], np.eye(3),
                             mp.follows * pivot_off + mp.center_mm, mp.follows.copy(), half_mm,
                             frozenset(mp.ignore), reference="pivot")
                part.poly = poly
                part.obj = fcl.CollisionObject(geom, _tf(np.eye(3), np.zeros(3)))
                parts.append(part)
        self._parts_cache[key] = parts
        self._layouts[key] = _Layout.of(parts)
        return parts

    def _layout(self, head_angles_deg: Sequence[float] | None) -> tuple[list[_Part], _Layout]:
        """The parts and their :class:`_Layout` at head angles ``(A, B)``."""
        ab = self._probe.head_angles_deg if head_angles_deg is None else head_angles_deg
        if len(ab) == 2:
            key = (float(ab[0]), float(ab[1]))
            lay = self._layouts.get(key)
            if lay is not None:
                return self._parts_cache[key], lay
        parts = self._parts(head_angles_deg)  # (builds, or raises on bad angles)
        ab = self._probe.head_angles_deg if head_angles_deg is None else head_angles_deg
        return parts, self._layouts[(float(ab[0]), float(ab[1]))]

    # ---------------------------------------------------------- primitives
    def _candidates(self, box: np.ndarray) -> np.ndarray:
        """Lower bounds (AABB distances) from P boxes given as ``[lo, -hi]`` (P, 2, 3)
        to every obstacle, shape (P, N).

        Along each axis the gaps ``lo - hi_ob`` and ``lo_ob - hi`` cannot both be
        positive (their sum is minus both widths), so the squared distance is the
        sum of the six squared positive parts: one (P, N, 6) broadcast.
        """
        gap = box.reshape(len(box), 1, 6) + self._box6
        np.maximum(gap, 0.0, out=gap)
        gap *= gap
        return np.sqrt(gap.sum(axis=2))

    def _table_distance(self, low_z: float) -> float:
        return low_z - self.world.table_z_mm

    # ------------------------------------------------------------ queries
    def clearance(self, tip_mm: Sequence[float] | np.ndarray,
                  head_angles_deg: Sequence[float] | None = None, *,
                  within_mm: float | None = None) -> Clearance:
        """Clearance of the probe (and machine) at a tip position.

        Parameters
        ----------
        tip_mm : array_like, shape (3,), mm
            Tip centre in CMM coordinates.
        head_angles_deg : (A, B), optional
            Default: the probe's current head angles.
        within_mm : float, optional
            List every pair closer than this in ``pairs`` (default ``clearance_mm``).

        Returns
        -------
        Clearance
        """
        tip = as_point(tip_mm, "tip_mm")
        self._sync()
        within = self.safety.clearance_mm if within_mm is None else float(within_mm)
        parts, lay = self._layout(head_angles_deg)
        contacts: list[PairClearance] = []
        pending: list[tuple[float, int, int]] = []  # (lower bound, part, obstacle)
        overlap: list[tuple[_Part, Any, np.ndarray]] = []
        touched: set[str] = set()
        table_parts: list[tuple[float, int]] = []  # (distance to the table, part)
        evidence: dict[tuple[str, str], tuple[np.ndarray, np.ndarray, int]] = {}
        centres = tip * lay.follows + lay.offsets
        box = tip * lay.signs + lay.signed_offsets  # [lo, -hi] per part
        los, his = box[:, 0], -box[:, 1]
        probe_lo, probe_hi = tip + lay.probe_lo, tip + lay.probe_hi
        table_z = self.world.table_z_mm
        dzs = (los[:, 2] - table_z).tolist()
        lbs = self._candidates(box).tolist() if self._names else None
        w = his - los
        diags = np.sqrt(np.einsum("ij,ij->i", w, w)).tolist()
        for k, part in enumerate(parts):
            c = centres[k]
            part.obj.setTranslation(c)
            dz = dzs[k]
            if TABLE not in part.ignore:
                if dz <= 0:
                    contacts.append(PairClearance(TABLE, part.name, 0.0, True))
                else:
                    table_parts.append((dz, k))
            if lbs is None:
                continue
            for i, lb_i in enumerate(lbs[k]):
                ob = self._obstacles[self._names[i]]
                if ob.name in part.ignore:
                    continue
                if lb_i <= 0.0:
                    if collide(part.obj, ob.fcl):
                        contacts.append(PairClearance(ob.name, part.name, 0.0, True))
                        touched.add(ob.name)
                        continue
                    overlap.append((part, ob, c))
                pending.append((lb_i, k, i))
        pending.sort(key=lambda x: x[0])
        best = min((dz for dz, _ in table_parts), default=math.inf)
        pairs: list[PairClearance] = []
        closest: Closest | None = None
        for dz, k in table_parts:  # nearest points only where they are reported
            if dz < within or dz == best:
                lowest = self._lowest_point(parts[k], centres[k])
                on_table = np.array([lowest[0], lowest[1], table_z])
                if dz < within:
                    pairs.append(PairClearance(TABLE, parts[k].name, dz, False, on_table, lowest))
                if dz == best:
                    closest = Closest(TABLE, parts[k].name, best, on_table, lowest)
        for lb_i, k, i in pending:
            part = parts[k]
            bound = max(best, within)
            if lb_i >= bound:
                break
            ob = self._obstacles[self._names[i]]
            c = centres[k]
            # (no test when the boxes prove the pair closer than `bound` anyway)
            if bound < lb_i + diags[k] + self._diag[i] and \
                    self._apart(part, c, _ZERO3, bound, ob):
                continue  # at least `bound` away
            part.obj.setTranslation(c)
            d, a, b, tri = _distance_tri(part.obj, ob.fcl)
            if d > _EVIDENCE_MM:
                evidence.setdefault((_ref_key(part), ob.name), (a, b, tri))
            if d < within:
                pairs.append(PairClearance(ob.name, part.name, d, False, b, a))
            if d < best:
                best = d
                closest = Closest(ob.name, part.name, d, b, a)
        # a part without surface contact is wholly inside or outside a solid; the
        # probe's parts are joined, so one point decides for all of them
        for part, ob in _inside_pairs(overlap, tip, (probe_lo, probe_hi), skip_tip_of=touched,
                                      evidence=evidence):
            contacts.append(PairClearance(ob.name, part.name, 0.0, True))
        pairs.sort(key=lambda p: p.distance_mm)
        if contacts:
            return Clearance(0.0, True, None, tuple(contacts), tuple(contacts) + tuple(pairs))
        return Clearance(best, False, closest, (), tuple(pairs))

    def _lowest_point(self, part: _Part, c: np.ndarray) -> np.ndarray:
        if part.kind == "sphere":
            return c - np.array([0.0, 0.0, part.radius_mm])
        if part.kind == "box":
            return np.array([c[0], c[1], c[2] - float((np.abs(part.rotation) @ part.half_mm)[2])])
        u = part.axis()
        half = 0.5 * (part.local_z1 - part.local_z0)
        end = c - np.sign(u[2]) * half * u if u[2] != 0 else c
        w = np.array([u[0] * u[2], u[1] * u[2], u[2] * u[2] - 1.0])  # -z with u removed
        n = _norm(w)
        return end + (w / n * part.radius_mm if n > 1e-12 else np.zeros(3))

    # ---------------------------------------------------------------- moves
    def _swept(self, part: _Part, start_c: np.ndarray, d: np.ndarray,
               role: str = "sweep") -> list[Any]:
        """fcl objects whose union is the part swept from centre ``start_c`` by ``d``.

        Exact for the tip (a capsule), for a cylinder moving along its axis (a
        longer cylinder), for a stylus whose caps lie inside its neighbours
        (a capsule swept: a parallelepiped slab plus three capsules) and for
        boxes; a conservative circumscribed prism sweep otherwise.
        """
        length = _norm(d)
        if length == 0.0:
            part.obj.setTranslation(start_c)
            return [part.obj]
        shapes = self._shapes
        if part.kind == "sphere":
            return [shapes.capsule(role, part.name, 0, start_c, start_c + d, part.radius_mm)]
        if part.kind == "cylinder":
            u = part.axis()
            along = float(d @ u)
            across = d - along * u
            if _norm(across) <= 1e-9 * max(1.0, length):
                total = (part.local_z1 - part.local_z0) + abs(along)
                return [shapes.cylinder(role, part.name, 0, part.rotation, start_c + 0.5 * d,
                                        part.radius_mm, total)]
            if part.capsule:
                return shapes.swept_capsule(role, part.name, start_c, part.end_offsets(),
                                            part.radius_mm, d, qa=part.axis_quat())
        assert part.poly is not None
        d_local = part.rotation.T @ d
        poly = sweep_polytope(part.poly, d_local)
        return [fcl.CollisionObject(convex_geometry(poly.vertices, poly.faces),
                                    _tf(part.rotation, start_c))]

    def _inflated(self, part: _Part, c0: np.ndarray, pd: np.ndarray, m: float) -> list[Any]:
        """fcl objects containing every point within ``m`` of the part's sweep.

        No collision with them proves the sweep's distance is at least ``m``
        (a collide costs about 10 us even on large meshes, a distance 0.3-2 ms):
        the branch and bound uses it to skip pairs that cannot beat the best
        distance so far, and the verdict to skip pairs beyond ``clearance_mm``.
        Exact (capsules of radius ``r + m``) for the tip and a capsule stylus,
        a bounding capsule or box otherwise.
        """
        shapes = self._shapes
        still = not (pd[0] or pd[1] or pd[2])
        if part.kind == "sphere":
            if still:
                return [shapes.sphere("inflate", part.name, 0, c0, part.radius_mm + m)]
            return [shapes.capsule("inflate", part.name, 0, c0, c0 + pd, part.radius_mm + m)]
        if part.kind == "cylinder":
            if still:
                e0, e1 = part.ends()
                return [shapes.capsule("inflate", part.name, 0, c0 + e0, c0 + e1,
                                       part.radius_mm + m)]
            return shapes.swept_capsule("inflate", part.name, c0, part.end_offsets(),
                                        part.radius_mm + m, pd,
                                        qa=part.axis_quat(),
                                        start_edge=not part.capsule)
        size = 2.0 * part.half_mm + 2.0 * m
        if still:
            return [shapes.box("inflate", part.name, 0, part.rotation, c0, size)]
        poly = sweep_polytope(box_polytope(size), part.rotation.T @ pd)
        return [fcl.CollisionObject(convex_geometry(poly.vertices, poly.faces),
                                    _tf(part.rotation, c0))]

    def _bound_sweep(self, part: _Part, c0: np.ndarray, pd: np.ndarray) -> list[Any]:
        """A cheap superset of the part's sweep: its bounding capsule swept (exactly)."""
        return self._shapes.swept_capsule("bound", part.name, c0, part.end_offsets(),
                                          part.radius_mm, pd, qa=part.axis_quat(),
                                          start_edge=True)

    def _apart(self, part: _Part, c0: np.ndarray, pd: np.ndarray, m: float, ob: Any) -> bool:
        """Whether the part swept from ``c0`` by ``pd`` stays at least ``m`` from ``ob``
        (no contact of the :meth:`_inflated` shapes).

        (A swept bounding ball as a cheaper first test was measured and rejected:
        fcl's cost grows with the mesh area near a shape, and a loose ball near
        the surface cost more than the several exact shapes it would save.)
        """
        if part.bound and (pd[0] or pd[1] or pd[2]) and \
                not collide(self._box_around(part, c0, pd, m), ob.fcl):
            return True
        return not _collide_any(self._inflated(part, c0, pd, m), ob.fcl)

    def _box_around(self, part: _Part, c0: np.ndarray, pd: np.ndarray, m: float) -> Any:
        """One box holding the cylinder part's sweep inflated by ``m``: a cheap first test
        for parts whose sweeps take several fcl objects (one pooled Box, no Convex).

        With the part's axis ``a`` (unit), its segment ``[z0, z1]`` along it and the move
        ``d = d_par a + d_perp e`` (``e`` a unit vector across ``a``), the segment sweeps
        the parallelogram ``{(z0 + s (z1 - z0) + t d_par) a + t d_perp e}``, whose
        bounding rectangle in (a, e), grown by ``rho = r + m`` on every side and
        ``+-rho`` along ``a x e``, holds the swept capsule of radius ``rho``.
        """
        u = part.axis()
        ux, uy, uz = u.tolist()
        dx, dy, dz = pd.tolist()
        par = dx * ux + dy * uy + dz * uz
        ex, ey, ez = dx - par * ux, dy - par * uy, dz - par * uz
        perp = math.sqrt(ex * ex + ey * ey + ez * ez)
        if perp > 1e-9:
            ex, ey, ez = ex / perp, ey / perp, ez / perp
        else:  # a move along the axis: any direction across it
            ex, ey, ez = (-uy, ux, 0.0) if abs(uz) < 0.9 else (0.0, -uz, uy)
            n = math.sqrt(ex * ex + ey * ey + ez * ez)
            ex, ey, ez = ex / n, ey / n, ez / n
        nx, ny, nz = uy * ez - uz * ey, uz * ex - ux * ez, ux * ey - uy * ex
        x0 = part.local_z0 + min(0.0, par)
        x1 = part.local_z1 + max(0.0, par)
        rho = part.radius_mm + m
        xc, yc = 0.5 * (x0 + x1), 0.5 * perp
        cx, cy, cz = c0.tolist()
        centre = _Vertex("d", (cx + xc * ux + yc * ex, cy + xc * uy + yc * ey,
                               cz + xc * uz + yc * ez))
        rot = np.array([[ux, ex, nx], [uy, ey, ny], [uz, ez, nz]])
        size = (x1 - x0 + 2.0 * rho, perp + 2.0 * rho, 2.0 * rho)
        return self._shapes.box("around", part.name, 0, rot, centre, size)

    def _pair_collides(self, part: _Part, ob: Any, c0: np.ndarray, pd: np.ndarray,
                       swept: Callable[[_Part, np.ndarray, np.ndarray], list[Any]]) -> bool:
        """Surface contact of a swept part; parts with costly sweeps are pre-tested on a
        box and on a bounding capsule sweep (no contact there, no contact at all)."""
        if part.bound and (pd[0] or pd[1] or pd[2]) and (
                not collide(self._box_around(part, c0, pd, 0.0), ob.fcl) or
                not _collide_any(self._bound_sweep(part, c0, pd), ob.fcl)):
            return False
        return _collide_any(swept(part, c0, pd), ob.fcl)

    def check_move(self, start_mm: Sequence[float] | np.ndarray,
                   end_mm: Sequence[float] | np.ndarray,
                   head_angles_deg: Sequence[float] | None = None, *,
                   clearance: bool = True,
                   skip: Callable[[str, str], bool] | None = None) -> MoveCheck:
        """Check a linear move of the tip from ``start_mm`` to ``end_mm``.

        Parameters
        ----------
        start_mm, end_mm : array_like, shape (3,), mm
            Tip centre positions in CMM coordinates.
        head_angles_deg : (A, B), optional
            Default: the probe's current head angles.
        clearance : bool
            Also compute the minimum clearance over the move (branch and bound
            over distances).  With ``False`` only pairs whose bounding boxes
            come within ``clearance_mm`` are measured, which is enough for the
            status; ``min_clearance_mm`` is then ``inf`` for a clear move.
        skip : callable (object, part) -> bool, optional
            Allowed contacts: pairs for which it returns True are not checked.

        Returns
        -------
        MoveCheck
        """
        a = as_point(start_mm, "start_mm")
        b = as_point(end_mm, "end_mm")
        self._sync()
        ab = self._probe.head_angles_deg if head_angles_deg is None else head_angles_deg
        ab_t = (float(ab[0]), float(ab[1]))
        d = b - a
        safety = self.safety
        stop = safety.stop_mm
        parts, lay = self._layout(ab_t)
        touches: list[tuple[str, _Part, Any]] = []  # (object, part, obstacle or None)
        # (lower bound, part, (start centre, displacement), obstacle, known within
        # clearance_mm, (part index, obstacle index))
        near: list[tuple[float, _Part, Any, Any, bool, tuple[int, int]]] = []
        table_best = (math.inf, None)  # type: tuple[float, _Part | None]
        limit = math.inf if clearance else safety.clearance_mm
        m0 = safety.clearance_mm
        swept_cache: dict[str, list[Any]] = {}
        overlap: list[tuple[_Part, Any, np.ndarray]] = []
        touched: set[str] = set()
        unknown: set[tuple[str, str]] = set()  # (part, obstacle) pairs not yet contact-tested

        def swept(part: _Part, c0: np.ndarray, pd: np.ndarray) -> list[Any]:
            sw = swept_cache.get(part.name)
            if sw is None:
                sw = self._swept(part, c0, pd)
                swept_cache[part.name] = sw
            return sw

        starts = a * lay.follows + lay.offsets  # part centres at the start, (P, 3)
        pds = d * lay.follows  # their displacements
        # swept boxes as [lo, -hi]: the start boxes, lo lowered by min(pd, 0) and -hi
        # by min(-pd, 0)
        box = a * lay.signs + lay.signed_offsets
        grow = d * lay.signs
        np.minimum(grow, 0.0, out=grow)
        box += grow
        table_z = self.world.table_z_mm
        dzs = box[:, 0, 2].tolist()
        lbs = self._candidates(box).tolist() if self._names else None
        unsure: set[str] = set()  # obstacles a probe part is allowed to touch
        for k, part in enumerate(parts):
            pd = pds[k]
            c0 = starts[k]
            if TABLE not in part.ignore and not (skip and skip(TABLE, part.name)):
                dz = dzs[k] - table_z
                if dz <= 0:
                    touches.append((TABLE, part, None))
                elif dz < table_best[0]:
                    table_best = (dz, part)
            if lbs is None:
                continue
            for i, lb_i in enumerate(lbs[k]):
                if lb_i >= limit:
                    continue
                ob = self._obstacles[self._names[i]]
                if ob.name in part.ignore or (skip and skip(ob.name, part.name)):
                    if part.reference == "tip":
                        unsure.add(ob.name)
                    continue
                pre = False
                if lb_i <= 0.0:
                    # the verdict first asks whether the pair comes within clearance_mm
                    # at all (for the minimum clearance that was measured to cost more
                    # raw fcl time than it saves)
                    if not clearance and m0 > 0.0:
                        if self._apart(part, c0, pd, m0, ob):
                            # at least clearance_mm away: no contact, not even a warning
                            # (but the inside test below still applies)
                            overlap.append((part, ob, c0))
                            continue
                        pre = True
                    if clearance and part.kind != "sphere":
                        # contact test deferred to the branch and bound below: a pair
                        # proven farther than the best distance so far cannot touch
                        unknown.add((part.name, ob.name))
                    elif self._pair_collides(part, ob, c0, pd, swept):
                        touches.append((ob.name, part, ob))
                        touched.add(ob.name)
                        continue
                    else:
                        overlap.append((part, ob, c0))
                near.append((lb_i, part, (c0, pd), ob, pre, (k, i)))
        best = table_best[0]
        closest: Closest | None = None
        measured: list[tuple[float, _Part, Any]] = []

        def settle(part: _Part, c0: np.ndarray, pd: np.ndarray, ob: Any) -> bool:
            """Contact test of a deferred pair; True when it touches."""
            unknown.discard((part.name, ob.name))
            if self._pair_collides(part, ob, c0, pd, swept):
                touches.append((ob.name, part, ob))
                return True
            overlap.append((part, ob, c0))
            return False

        if not touches:
            # distances (the minimum clearance), best first by lower bound
            near.sort(key=lambda x: x[0])
            evidence: dict[tuple[str, str], tuple[np.ndarray, np.ndarray, int]] = {}
            for lb_i, part, (c0, pd), ob, pre, (k, i) in near:
                bound = best if clearance else min(best, m0)
                # any two points of the part's sweep and the obstacle are closer than ub
                ub = lb_i + _norm(box[k, 0] + box[k, 1]) + self._diag[i]  # (lo - hi)
                deferred = (part.name, ob.name) in unknown
                if lb_i >= bound and not deferred:
                    break
                # (pre: the same test with bound = clearance_mm came out positive above)
                if bound < ub and not (pre and bound >= m0) and \
                        self._apart(part, c0, pd, bound, ob):
                    if deferred:  # at least `bound` > 0 away: no contact
                        unknown.discard((part.name, ob.name))
                        overlap.append((part, ob, c0))
                    continue  # this pair is at least `bound` away
                if deferred and settle(part, c0, pd, ob):
                    break  # a contact: the move is a collision
                if lb_i >= bound:
                    continue  # (a deferred pair, now settled)
                dist, pa, pb, tri = _distance_min(swept(part, c0, pd), ob.fcl)
                measured.append((dist, part, ob))
                if dist > _EVIDENCE_MM and (part.reference != "tip" or ob.name not in unsure):
                    evidence.setdefault((_ref_key(part), ob.name), (pa, pb, tri))
                if dist < best:
                    best = dist
                    closest = Closest(ob.name, part.name, dist, pb, pa)
        # deferred pairs the loop did not settle: after a contact they only matter if
        # they touch before it (the first-contact search tests them that far); when
        # a zero bound ended the loop they are tested here
        maybe = [(ob.name, part, ob) for _lb, part, _, ob, _, _ in near
                 if (part.name, ob.name) in unknown]
        if not touches:
            for _name, part, ob in maybe:
                settle(part, part.center(a), d * part.follows, ob)
            maybe = []
        if not touches:
            # no surface contact: the (joined) probe is wholly inside or outside
            inside = _inside_pairs(overlap, a, (a + lay.probe_lo, a + lay.probe_hi),
                                   unsure=unsure, evidence=evidence) if overlap else []
            if inside:  # it starts inside a solid: contact at once
                part, ob = inside[0]
                first = Contact(ob.name, part.name, 0.0, part.center(a))
                return MoveCheck(0.0, first, None, a, b, ab_t)
        if touches:
            first = self._first_contact(a, d, touches + maybe)
            return MoveCheck(0.0, first, None, a, b, ab_t)
        if table_best[1] is not None and (closest is None or best == table_best[0]):
            if clearance or best < safety.clearance_mm:
                closest = self._table_closest(table_best[1], a, d)
        if not clearance and best >= safety.clearance_mm:
            # pairs beyond clearance_mm were not measured: only a bound is known
            return MoveCheck(math.inf, None, None, a, b, ab_t)
        contact: Contact | None = None
        if best < stop:  # the first approach within stop_mm
            done = {(id(m[1]), id(m[2])) for m in measured}
            within_pairs = [(m[1], m[2]) for m in measured if m[0] < stop]
            for lb_i, part, (c0, pd), ob, _, _ in near:
                if lb_i < stop and (id(part), id(ob)) not in done and \
                        not self._apart(part, c0, pd, stop, ob):
                    if _distance_min(swept(part, c0, pd), ob.fcl)[0] < stop:
                        within_pairs.append((part, ob))
            contact = self._first_within(a, d, within_pairs, table_best, stop)
        return MoveCheck(best, contact, closest, a, b, ab_t)

    def _table_closest(self, part: _Part, a: np.ndarray, d: np.ndarray) -> Closest:
        pd = d * part.follows
        c = part.center(a) + (pd if pd[2] < 0 else 0.0)
        low = self._lowest_point(part, c)
        point = np.array([low[0], low[1], self.world.table_z_mm])
        return Closest(TABLE, part.name, float(low[2] - point[2]), point, low)

    def _first_contact(self, a: np.ndarray, d: np.ndarray,
                       touches: list[tuple[str, _Part, Any]]) -> Contact:
        """The earliest touching pair's fraction by bisection on swept prefixes.

        The first entry must touch; later ones are searched only up to the
        earliest contact found so far (so they need not touch at all).
        """
        tol = _fraction_tol(d)

        def prefix(part: _Part, c0: np.ndarray, pd: np.ndarray) -> list[Any]:
            return self._swept(part, c0, pd, "prefix")

        best: Contact | None = None
        for name, part, ob in touches:
            if best is not None and best.fraction == 0.0:
                break
            pd = d * part.follows
            c0 = part.center(a)
            upper = 1.0 if best is None else best.fraction
            if ob is None:  # the table, analytic
                low0 = part.lowest_z(c0) - self.world.table_z_mm
                if low0 <= 0:
                    t = 0.0
                else:
                    t = low0 / -pd[2] if pd[2] < 0 else 1.0
                if best is not None and t >= best.fraction:
                    continue
                low = self._lowest_point(part, c0 + t * pd)
                best = Contact(TABLE, part.name, float(t),
                               np.array([low[0], low[1], self.world.table_z_mm]))
                continue

            ext = part.extent()
            length = _norm(pd)
            # the tip's prefix sweeps are capsules of one direction: only the length changes
            q = _quat_z(*(pd / length).tolist()) if part.kind == "sphere" and length > 0 \
                else None

            def hit(t: float, part: _Part = part, ob: Any = ob, c0: np.ndarray = c0,
                    pd: np.ndarray = pd, ext: np.ndarray = ext, length: float = length,
                    q: Any = q) -> bool:
                if t == 0.0:
                    part.obj.setTranslation(c0)
                    return collide(part.obj, ob.fcl) or (
                        _box_inside(c0 - ext, c0 + ext, ob.bounds) and ob.contains(c0))
                if q is not None:
                    x, y, z = (c0 + (0.5 * t) * pd).tolist()
                    cap = self._shapes._capsule_at("prefix", part.name, 0, part.radius_mm,
                                                   t * length, q, x, y, z)
                    return collide(cap, ob.fcl)
                return self._pair_collides(part, ob, c0, t * pd, prefix)

            if best is not None and not hit(upper):
                continue
            t = bisect_first(hit, tol, upper)
            t, point = self._contact_point(part, ob, c0, pd, t, tol)
            best = Contact(name, part.name, float(t), point)
        assert best is not None
        return best

    def _contact_point(self, part: _Part, ob: Any, c0: np.ndarray, pd: np.ndarray, t: float,
                       tol: float) -> tuple[float, np.ndarray]:
        """Refined first-contact fraction and a point on the obstacle where the part touches.

        ``t`` is the upper end of the bisection bracket.  At ``t - tol`` the
        pair is separated by ``delta``, and the part cannot close that gap
        faster than it moves, so contact is at or after ``t - tol + delta / |d|``
        (exact when approaching along the surface normal); the smaller of
        that and ``t`` is returned.
        """
        t_lo = max(0.0, t - tol)
        part.obj.setTranslation(c0 + t_lo * pd)
        if t > 0.0 and not collide(part.obj, ob.fcl):
            delta, pa, pb = distance(part.obj, ob.fcl)
            speed = float(np.linalg.norm(pd))
            return (min(t, t_lo + delta / speed) if speed > 0 else t), pb
        part.obj.setTranslation(c0 + t * pd)
        p = contact_point(part.obj, ob.fcl)
        return t, (p if p is not None else c0 + t * pd)

    def _first_within(self, a: np.ndarray, d: np.ndarray, pairs: list[tuple[_Part, Any]],
                      table_best: tuple[float, _Part | None], stop: float) -> Contact:
        """Where a move that does not touch first comes within ``stop_mm`` of anything."""
        tol = _fraction_tol(d)
        best: Contact | None = None
        tpart = table_best[1]
        if tpart is not None and table_best[0] < stop:
            pd = d * tpart.follows
            c0 = tpart.center(a)
            low0 = tpart.lowest_z(c0) - self.world.table_z_mm
            t = 0.0 if low0 < stop else (low0 - stop) / -pd[2]
            t = float(min(max(t, 0.0), 1.0))
            low = self._lowest_point(tpart, c0 + t * pd)
            best = Contact(TABLE, tpart.name, t,
                           np.array([low[0], low[1], self.world.table_z_mm]), False)
        for part, ob in pairs:
            pd = d * part.follows
            c0 = part.center(a)

            def within(t: float, part: _Part = part, ob: Any = ob, c0: np.ndarray = c0,
                       pd: np.ndarray = pd) -> bool:
                return _distance_min(self._swept(part, c0, t * pd, "prefix"), ob.fcl)[0] < stop

            upper = 1.0 if best is None else best.fraction
            if best is not None and not within(upper):
                continue
            t = bisect_first(within, tol, upper)
            part.obj.setTranslation(c0 + t * pd)
            _, pa, pb = distance(part.obj, ob.fcl)
            best = Contact(ob.name, part.name, float(t), pb, False)
        assert best is not None
        return best

    def check_rotation(self, tip_mm: Sequence[float] | np.ndarray,
                       from_deg: Sequence[float], to_deg: Sequence[float], *,
                       max_step_deg: float = 2.0) -> MoveCheck:
        """Check a head rotation about the fixed pivot (the tip swings round).

        The angles are interpolated linearly from ``from_deg`` to ``to_deg``.
        A rotation is not a translation, so no exact sweep exists; instead the
        clearance is evaluated at angle steps of at most ``max_step_deg`` and
        an interval is accepted only when the clearance at its ends exceeds
        how far any point of the probe can move inside it (``L * dtheta / 2``
        with ``L`` the pivot-to-tip-surface distance and ``dtheta`` the larger
        angle change in radians); otherwise it is split (down to 1e-3 deg).
        So contact between samples cannot be missed.  Machine parts do not
        move during a rotation.

        Parameters
        ----------
        tip_mm : (3,) mm
            Tip centre before the rotation.
        from_deg, to_deg : (A, B), deg

        Returns
        -------
        MoveCheck
            ``start_mm`` / ``end_mm`` are the tip before and after; the
            ``fraction`` of a contact is the share of the angle change.
        """
        tip = as_point(tip_mm, "tip_mm")
        a0 = np.asarray(from_deg, dtype=np.float64).reshape(2)
        a1 = np.asarray(to_deg, dtype=np.float64).reshape(2)
        length = self._probe.total_length_mm
        pivot = tip + length * head_rotation(a0)[:, 2]
        reach = length + self._probe.tip_radius_mm

        def at(t: float) -> tuple[np.ndarray, np.ndarray]:
            ang = a0 + t * (a1 - a0)
            return pivot - length * head_rotation(ang)[:, 2], ang

        end_tip = at(1.0)[0]
        span = float(np.max(np.abs(a1 - a0)))
        n = max(1, int(math.ceil(span / max_step_deg)))
        cache: dict[float, Clearance] = {}

        def clear_at(t: float) -> Clearance:
            c = cache.get(t)
            if c is None:
                p, ang = at(t)
                c = cache[t] = self.clearance(p, (float(ang[0]), float(ang[1])), within_mm=0.0)
            return c

        best = math.inf
        best_c: Clearance | None = None
        stack = [(i / n, (i + 1) / n) for i in range(n - 1, -1, -1)]
        first_contact: float | None = None
        while stack:
            t0, t1 = stack.pop()
            if len(cache) >= MAX_ROTATION_SAMPLES and (t0 not in cache or t1 not in cache):
                # bounded work: a rotation that skims a surface for its whole span (e.g.
                # with stop_mm = 0) cannot be certified clear here; where it stopped
                # being certified counts as its first approach within stop_mm
                first_contact = t0 if first_contact is None else min(first_contact, t0)
                continue
            c0, c1 = clear_at(t0), clear_at(t1)
            for t, c in ((t0, c0), (t1, c1)):
                if c.in_contact or c.min_clearance_mm < self.safety.stop_mm:
                    first_contact = t if first_contact is None else min(first_contact, t)
                if c.min_clearance_mm < best:
                    best, best_c = c.min_clearance_mm, c
            if first_contact is not None and t0 >= first_contact:
                continue
            move = reach * math.radians(span * (t1 - t0)) / 2.0
            if min(c0.min_clearance_mm, c1.min_clearance_mm) <= move and \
                    span * (t1 - t0) > 1e-3:
                mid = 0.5 * (t0 + t1)
                stack.append((mid, t1))
                stack.append((t0, mid))
        ab_end = (float(a1[0]), float(a1[1]))
        if first_contact is not None:
            c = clear_at(first_contact)
            where = c.contacts[0] if c.contacts else None
            p, _ = at(first_contact)
            if where is not None:
                contact = Contact(where.object, where.probe_part, first_contact, p)
                return MoveCheck(0.0, contact, None, tip, end_tip, ab_end)
            if c.closest is None:  # not certified (MAX_ROTATION_SAMPLES) and nothing near
                contact = Contact("", "probe", first_contact, p, False)
                return MoveCheck(c.min_clearance_mm, contact, None, tip, end_tip,
                                 ab_end)
            contact = Contact(c.closest.object, c.closest.probe_part, first_contact,
                              c.closest.point_mm, False)
            return MoveCheck(c.min_clearance_mm, contact, None, tip, end_tip,
                             ab_end)
        closest = best_c.closest if best_c is not None else None
        return MoveCheck(best, None, closest, tip, end_tip, ab_end)


_PRISMS: dict[tuple[float, float, float, int], ConvexPolytope] = {}
_SLAB = box_polytope(np.array([2.0, 2.0, 2.0]))  # topology of a hexahedron, corners (+-1)^3
# its six faces as outward quads (corner index 4 x + 2 y + z for x, y, z in {0, 1}), flattened
# for fcl.Convex with a count before each face [11]: fewer faces build faster than triangles
_SLAB_QUADS = ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3))
_SLAB_FACES = [x for q in _SLAB_QUADS for x in (4, *q)]
_SLAB_QUAD_COUNT = len(_SLAB_QUADS)
# slab corner = p0 + _SLAB_COEF @ [axis, d, n]: coefficients (0/1, 0/1, -1/1) of its 8 corners
_SLAB_COEF = np.column_stack([0.5 * (_SLAB.vertices[:, :2] + 1.0), _SLAB.vertices[:, 2]])
_ZERO3 = np.zeros(3)


def _prism(radius: float, z0: float, z1: float, sides: int) -> ConvexPolytope:
    key = (radius, z0, z1, sides)
    poly = _PRISMS.get(key)
    if poly is None:
        poly = _PRISMS[key] = cylinder_prism(radius, z0, z1, sides)
    return poly


_BOXES: dict[tuple[float, float, float], ConvexPolytope] = {}


def _box(size_mm: np.ndarray) -> ConvexPolytope:
    """:func:`box_polytope` of a size, built once (a machine part's box is rebuilt for
    every new head-angle pair otherwise: most of a head rotation's check)."""
    x, y, z = (float(v) for v in size_mm)
    poly = _BOXES.get((x, y, z))
    if poly is None:
        poly = _BOXES[(x, y, z)] = box_polytope(np.array([x, y, z]))
    return poly


def _holds_cap(neighbour: Any, radius: float) -> bool:
    """Whether a probe part contains the hemispherical cap of radius ``radius`` at its joint."""
    if neighbour.kind == "sphere":
        return bool(neighbour.radius_mm >= radius)
    return bool(neighbour.radius_mm >= radius and neighbour.length_mm >= radius)


def _collide_any(objs: list[Any], other: Any) -> bool:
    """Whether any of the objects (or :class:`_Deferred` objects) touches ``other``
    (:func:`collide` inlined: this loop runs for every swept part)."""
    mod = fcl  # (looked up per call: the benchmark swaps the module for a timing stand-in)
    for o in objs:
        if type(o) is _Deferred:
            o = o.get()
        if mod.collide(o, other, _CREQ, mod.CollisionResult()) > 0:
            return True
    return False


class _Deferred:
    """An fcl object ``make(*args)`` built on first use: the slab of a swept capsule,
    which is not needed when one of the capsules before it in the list already touches."""

    __slots__ = ("_make", "_args", "_obj")

    def __init__(self, make: Callable[..., Any], args: tuple[Any, ...] = ()) -> None:
        self._make: Callable[..., Any] | None = make
        self._args = args
        self._obj: Any = None

    def get(self) -> Any:
        if self._make is not None:
            self._obj = self._make(*self._args)
            self._make = None
        return self._obj


def _distance_min(objs: list[Any], other: Any) -> tuple[float, np.ndarray, np.ndarray, int]:
    """Smallest distance (and nearest points: on the swept part, on ``other``; and the
    mesh triangle of the latter, see :func:`_distance_tri`)."""
    best: tuple[float, Any, Any] | None = None
    for o in objs:
        if type(o) is _Deferred:
            o = o.get()
        d, res = _distance_raw(o, other)
        if best is None or d < best[0]:
            best = (d, o, res)
    assert best is not None
    d, o, res = best
    a, b = _nearest_points(o, other, res, d)  # (only for the nearest shape)
    return d, a, b, int(res.b1)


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


def _fraction_tol(d: np.ndarray) -> float:
    """Bisection tolerance on the fraction: 1e-4, finer for long moves (<= 1 um)."""
    length = _norm(d)
    return min(1e-4, 1e-3 / length) if length > 0 else 1e-4


def _dist(p: np.ndarray, q: np.ndarray) -> float:
    """Distance of two 3-vectors (plain floats)."""
    return math.dist(p.tolist(), q.tolist())


def _norm(v: np.ndarray) -> float:
    # hypot does not overflow on fcl's occasional garbage points (~1e200).
    return math.hypot(float(v[0]), float(v[1]), float(v[2]))


#: Head-angle pairs whose probe parts the engine keeps built (a rotation's check adds
#: one per sampled angle).
MAX_ANGLE_LAYOUTS = 1024
#: Most clearance evaluations of one head rotation's check (bounded work per move).
MAX_ROTATION_SAMPLES = 4000
#: Coordinates beyond this (mm) are absurd: the engine raises instead of answering (fcl
#: loses all precision there and would call a move through a part clear).
ABSURD_MM = 1e7


def as_point(value: Any, name: str) -> np.ndarray:
    """``value`` as a float64 (3,) array of finite coordinates within :data:`ABSURD_MM`.

    Raises
    ------
    ValueError
        Naming ``name``: not three numbers, non-finite, or absurdly far.
    """
    if type(value) is np.ndarray and value.shape == (3,) and value.dtype == np.float64:
        x, y, z = value.tolist()
        if -ABSURD_MM <= x <= ABSURD_MM and -ABSURD_MM <= y <= ABSURD_MM and \
                -ABSURD_MM <= z <= ABSURD_MM:
            return value
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not all(map(math.isfinite, arr.tolist())):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    if not all(abs(v) <= ABSURD_MM for v in arr.tolist()):
        raise ValueError(f"{name} must be within {ABSURD_MM:g} mm of the origin, got "
                         f"{value!r}")
    return arr
