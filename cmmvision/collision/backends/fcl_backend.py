"""The python-fcl backend (the default): the engine's queries in python-fcl calls.

One of the two backend modules (the other is
:mod:`cmmvision.collision.backends.coal_backend`); only they import a collision
library.  It follows the measured facts of FCL_NOTES.md (pitfall numbers in
brackets):

* fresh ``CollisionResult`` / ``DistanceResult`` per query [2];
* ``distance`` is only asked of separated pairs; its penetration answers count
  as touching [3];
* nearest points are normalised in one place, :func:`_nearest_points` [4];
* transforms only from (rotation matrix, translation), capsule rotations from
  unit quaternions in fcl's (w, x, y, z) order [9];
* cylinders and capsules are centred on their origin [10];
* ``fcl.Convex`` faces are flattened with a count before each face [11];
* ``fcl.continuousCollide`` is never called [1];
* fcl objects are built once and moved with ``setTransform`` [13] (reusable
  shape slots, :class:`Shapes`); not thread-safe [8].
"""

from __future__ import annotations

import array
import math
import threading
from collections.abc import Sequence
from typing import Any

import fcl
import numpy as np

from cmmvision.collision.shapes import _SLAB_FACES, _SLAB_QUAD_COUNT, Deferred, ShapePool
from cmmvision.exceptions import CollisionError

NAME = "fcl"
_CREQ = fcl.CollisionRequest()
_CREQ_CONTACT = fcl.CollisionRequest(num_max_contacts=1, enable_contact=True)
_DREQ = fcl.DistanceRequest(enable_nearest_points=True)
_BVH_NODE = fcl.CollisionObject(fcl.BVHModel()).getNodeType()
_SPHERE_NODE = fcl.CollisionObject(fcl.Sphere(1.0)).getNodeType()


def _norm(v: np.ndarray) -> float:
    # hypot does not overflow on fcl's occasional garbage points (~1e200).
    return math.hypot(float(v[0]), float(v[1]), float(v[2]))


def sphere(r: float) -> Any:
    """A sphere geometry of radius ``r``."""
    return fcl.Sphere(float(r))


def box(sx: float, sy: float, sz: float) -> Any:
    """A box geometry of edge lengths ``(sx, sy, sz)`` centred on its origin."""
    return fcl.Box(float(sx), float(sy), float(sz))


def cylinder(r: float, lz: float) -> Any:
    """A cylinder geometry of radius ``r`` and length ``lz`` along local z, centred [10]."""
    return fcl.Cylinder(float(r), float(lz))


def obj(geom: Any, rotation: np.ndarray, translation: np.ndarray) -> Any:
    """A collision object of ``geom`` at the pose (rotation matrix, translation)."""
    return fcl.CollisionObject(geom, _tf(rotation, translation))


def set_pose(o: Any, rotation: np.ndarray, translation: np.ndarray) -> None:
    """Move a collision object to the pose (rotation matrix, translation)."""
    o.setTransform(_tf(rotation, translation))


def _tf(rotation: np.ndarray, translation: np.ndarray) -> Any:
    """An fcl.Transform from a 3x3 rotation matrix and a translation only [9]."""
    return fcl.Transform(np.asarray(rotation, dtype=np.float64),
                         np.asarray(translation, dtype=np.float64))


def mesh(vertices: np.ndarray, faces: np.ndarray) -> Any:
    """An fcl BVHModel (OBBRSS) of a triangle mesh."""
    m = fcl.BVHModel()
    m.beginModel(len(vertices), len(faces))
    m.addSubModel(np.ascontiguousarray(vertices, dtype=np.float64),
                  np.ascontiguousarray(faces, dtype=np.int64))
    m.endModel()
    return m


def convex(vertices: np.ndarray, faces: np.ndarray) -> Any:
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


def collide_any(objs: list[Any], other: Any) -> bool:
    """Whether any of the objects (or :class:`~cmmvision.collision.shapes.Deferred`
    objects) touches ``other`` (:func:`collide` inlined: this loop runs for every swept
    part)."""
    mod = fcl  # (looked up per call: the benchmark swaps the module for a timing stand-in)
    for o in objs:
        if type(o) is Deferred:
            o = o.get()
        if mod.collide(o, other, _CREQ, mod.CollisionResult()) > 0:
            return True
    return False


class Shapes(ShapePool):
    """python-fcl's :class:`~cmmvision.collision.shapes.ShapePool`.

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
        obj.setTranslation(c if type(c) is np.ndarray else _Vertex("d", c))
        return obj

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
        obj.setTranslation(c if type(c) is np.ndarray else _Vertex("d", c))
        return obj

    def box(self, role: str, name: str, k: int, rotation: np.ndarray,
            c: np.ndarray | Sequence[float], size: np.ndarray | Sequence[float]) -> Any:
        """The box of edge lengths ``size`` centred on ``c`` (an array or :class:`_Vertex`),
        axes ``rotation``."""
        geom, obj = self._slot(("box", role, name, k))
        geom.side = size
        geom.computeLocalAABB()
        obj.setRotation(rotation)
        obj.setTranslation(c if type(c) is np.ndarray else _Vertex("d", c))
        return obj

    def slab(self, role: str, name: str, *g: float) -> Any:
        return slab_object(*g)  # (a fresh object: python-fcl's Convex copies its vertices)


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


def distance(o1: Any, o2: Any) -> tuple[float, np.ndarray, np.ndarray, int]:
    """Distance and nearest points (on o1, on o2, world frame) of two *separated* objects
    [3], and the index of the mesh triangle holding the nearest point (-1 without a
    mesh operand).  Measured on python-fcl 0.7: the mesh's triangle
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


def distance_min(objs: list[Any], other: Any) -> tuple[float, np.ndarray, np.ndarray, int]:
    """Smallest distance (and nearest points: on the swept part, on ``other``; and the
    mesh triangle of the latter, see :func:`distance`)."""
    best: tuple[float, Any, Any] | None = None
    for o in objs:
        if type(o) is Deferred:
            o = o.get()
        d, res = _distance_raw(o, other)
        if best is None or d < best[0]:
            best = (d, o, res)
    assert best is not None
    d, o, res = best
    a, b = _nearest_points(o, other, res, d)  # (only for the nearest shape)
    return d, a, b, int(res.b1)
