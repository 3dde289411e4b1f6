"""The coal backend (the ``cmmvision[coal]`` extra): the engine's queries in coal calls.

coal (PyPI ``coal``, the maintained successor of FCL, formerly hpp-fcl) has
the same object model as python-fcl; what differs, as checked against its own
docstrings and by the same engine test suite (tests/collision run against both
backends):

* shapes keep half sizes (``Capsule.halfLength``, ``Box.halfSide``); a resized
  shape needs ``computeLocalAABB()``;
* collision objects take (rotation matrix, translation) as numpy arrays and
  have no quaternion setter: capsule rotations are turned into matrices here;
* ``distance`` returns nearest points in the world frame and in (o1, o2) order
  for every pair, the mesh triangle in ``b1`` whatever the argument order
  (like python-fcl), and a negative signed distance for a penetrating pair
  (counted as 0, touching; contact is decided by ``collide`` first);
* a BVH is a surface, not a solid, as in python-fcl (the engine's inside tests
  apply);
* ``Convex`` takes triangles only, and building one costs tens of
  microseconds: the swept capsule's slab is one pooled hexahedron per slot whose
  8 points are rewritten in place (``Convex.points()`` is a view of its memory).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import coal
import numpy as np

from cmmvision.collision.shapes import _SLAB, _SLAB_COEF, Deferred, ShapePool

NAME = "coal"
LIB_VERSION = str(getattr(coal, "__version__", "unknown"))
_CREQ = coal.CollisionRequest()
_CREQ_CONTACT = coal.CollisionRequest(coal.CollisionRequestFlag.CONTACT, 1)
_DREQ = coal.DistanceRequest(True, 0.0, 0.0)
_SLAB_TRIANGLES = [tuple(int(i) for i in f) for f in _SLAB.faces]


def _vec3s(vertices: np.ndarray) -> Any:
    pts = coal.StdVec_Vec3s()
    pts.extend(list(np.ascontiguousarray(vertices, dtype=np.float64)))
    return pts


def _triangles(faces: Sequence[Sequence[int]] | np.ndarray) -> Any:
    tris = coal.StdVec_Triangle()
    for f in np.asarray(faces, dtype=np.int64).tolist():
        tris.append(coal.Triangle(f[0], f[1], f[2]))
    return tris


def sphere(r: float) -> Any:
    """A sphere geometry of radius ``r``."""
    return coal.Sphere(float(r))


def box(sx: float, sy: float, sz: float) -> Any:
    """A box geometry of edge lengths ``(sx, sy, sz)`` centred on its origin."""
    return coal.Box(float(sx), float(sy), float(sz))


def cylinder(r: float, lz: float) -> Any:
    """A cylinder geometry of radius ``r`` and length ``lz`` along local z, centred."""
    return coal.Cylinder(float(r), float(lz))


def convex(vertices: np.ndarray, faces: np.ndarray) -> Any:
    """A ``coal.Convex`` of a convex polytope's vertices and outward triangles."""
    return coal.Convex(_vec3s(vertices), _triangles(faces))


def mesh(vertices: np.ndarray, faces: np.ndarray) -> Any:
    """A coal BVH (OBBRSS) of a triangle mesh."""
    m = coal.BVHModelOBBRSS()
    m.beginModel(len(faces), len(vertices))
    m.addVertices(np.ascontiguousarray(vertices, dtype=np.float64))
    m.addTriangles(np.ascontiguousarray(faces, dtype=np.int64))
    m.endModel()
    return m


def save_mesh(geom: Any, path: Path) -> None:
    """Write a BVH to a binary file (:mod:`cmmvision.collision.bvhcache`)."""
    geom.saveToBinary(str(path))


def load_mesh(path: Path) -> Any:
    """A BVH read back from :func:`save_mesh`'s file (raises on a bad file)."""
    m = coal.BVHModelOBBRSS()
    m.loadFromBinary(str(path))
    return m


def mesh_matches(geom: Any, vertices: np.ndarray, n_faces: int) -> bool:
    """Whether a loaded BVH holds exactly these vertices and this many triangles."""
    if int(geom.num_tris) != n_faces or int(geom.num_vertices) != len(vertices):
        return False
    return bool(np.array_equal(np.asarray(geom.vertices()), vertices))


def obj(geom: Any, rotation: np.ndarray, translation: np.ndarray) -> Any:
    """A collision object of ``geom`` at the pose (rotation matrix, translation)."""
    return coal.CollisionObject(geom, np.asarray(rotation, dtype=np.float64),
                                np.asarray(translation, dtype=np.float64))


def set_pose(o: Any, rotation: np.ndarray, translation: np.ndarray) -> None:
    """Move a collision object to the pose (rotation matrix, translation)."""
    o.setRotation(np.asarray(rotation, dtype=np.float64))
    o.setTranslation(np.asarray(translation, dtype=np.float64))


def collide(o1: Any, o2: Any) -> bool:
    """Whether two objects touch (fresh result per call)."""
    return bool(coal.collide(o1, o2, _CREQ, coal.CollisionResult()) > 0)


def collide_any(objs: list[Any], other: Any) -> bool:
    """Whether any of the objects (or :class:`~cmmvision.collision.shapes.Deferred`
    objects) touches ``other``."""
    mod = coal  # (looked up per call: the benchmark swaps the module for a timing stand-in)
    for o in objs:
        if type(o) is Deferred:
            o = o.get()
        if mod.collide(o, other, _CREQ, mod.CollisionResult()) > 0:
            return True
    return False


def contact_point(o1: Any, o2: Any) -> np.ndarray | None:
    """One contact position (world frame) of two touching objects, or None."""
    res = coal.CollisionResult()
    if coal.collide(o1, o2, _CREQ_CONTACT, res) and res.numContacts():
        return np.asarray(res.getContact(0).pos, dtype=np.float64)
    return None


def _distance_raw(o1: Any, o2: Any) -> tuple[float, Any]:
    res = coal.DistanceResult()
    d = float(coal.distance(o1, o2, _DREQ, res))
    if not d > 0.0:  # coal's signed answer for a penetrating pair: touching
        d = 0.0
    return d, res


def distance(o1: Any, o2: Any) -> tuple[float, np.ndarray, np.ndarray, int]:
    """Distance, nearest points (on o1, on o2, world frame) of two *separated* objects,
    and the mesh triangle of the nearest point (-1 without a mesh operand)."""
    d, res = _distance_raw(o1, o2)
    return (d, np.array(res.getNearestPoint1()), np.array(res.getNearestPoint2()),
            int(res.b1))


def distance_min(objs: list[Any], other: Any) -> tuple[float, np.ndarray, np.ndarray, int]:
    """Smallest distance of several objects to ``other``, as :func:`distance`."""
    best: tuple[float, Any] | None = None
    for o in objs:
        if type(o) is Deferred:
            o = o.get()
        d, res = _distance_raw(o, other)
        if best is None or d < best[0]:
            best = (d, res)
    assert best is not None
    d, res = best
    return (d, np.array(res.getNearestPoint1()), np.array(res.getNearestPoint2()),
            int(res.b1))


def _rotation(q: tuple[float, float, float, float]) -> np.ndarray:
    """The rotation matrix of a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


class Shapes(ShapePool):
    """coal's :class:`~cmmvision.collision.shapes.ShapePool`: slots of coal shapes re-sized
    in place (``radius``, ``halfLength``, ``halfSide``, then ``computeLocalAABB``) and
    re-posed; the slab is a hexahedron per slot, its points rewritten in place."""

    def __init__(self) -> None:
        self._slots: dict[tuple[str, str, str, int], tuple[Any, Any]] = {}
        self._points: dict[tuple[str, str, str, int], np.ndarray] = {}

    def _slot(self, key: tuple[str, str, str, int]) -> tuple[Any, Any]:
        s = self._slots.get(key)
        if s is None:
            kind = key[0]
            geom = (coal.Sphere(1.0) if kind == "sphere" else coal.Capsule(1.0, 1.0)
                    if kind == "capsule" else coal.Cylinder(1.0, 1.0) if kind == "cylinder"
                    else coal.Box(1.0, 1.0, 1.0))
            s = self._slots[key] = (geom, coal.CollisionObject(geom, np.eye(3), np.zeros(3)))
        return s

    def sphere(self, role: str, name: str, k: int, c: np.ndarray, r: float) -> Any:
        geom, o = self._slot(("sphere", role, name, k))
        geom.radius = r
        geom.computeLocalAABB()
        o.setTranslation(c)
        return o

    def _capsule_at(self, role: str, name: str, k: int, r: float, length: float,
                    q: tuple[float, float, float, float], x: float, y: float, z: float) -> Any:
        geom, o = self._slot(("capsule", role, name, k))
        geom.radius = r
        geom.halfLength = 0.5 * length
        geom.computeLocalAABB()
        o.setRotation(_rotation(q))
        o.setTranslation(np.array([x, y, z]))
        return o

    def cylinder(self, role: str, name: str, k: int, rotation: np.ndarray, c: np.ndarray,
                 r: float, lz: float) -> Any:
        geom, o = self._slot(("cylinder", role, name, k))
        geom.radius = r
        geom.halfLength = 0.5 * lz
        geom.computeLocalAABB()
        o.setRotation(rotation)
        o.setTranslation(c)
        return o

    def box(self, role: str, name: str, k: int, rotation: np.ndarray,
            c: np.ndarray | tuple[float, float, float], size: Sequence[float]) -> Any:
        geom, o = self._slot(("box", role, name, k))
        geom.halfSide = 0.5 * np.asarray(size, dtype=np.float64)
        geom.computeLocalAABB()
        o.setRotation(rotation)
        o.setTranslation(np.asarray(c, dtype=np.float64))
        return o

    def slab(self, role: str, name: str, *g: float) -> Any:
        """A hexahedron in the slot ``(role, name)`` (see :meth:`ShapePool.slab`), its 8
        points rewritten in place."""
        key = ("slab", role, name, 0)
        s = self._slots.get(key)
        if s is None:
            geom = coal.Convex(_vec3s(_SLAB.vertices), _triangles(_SLAB_TRIANGLES))
            s = self._slots[key] = (geom, coal.CollisionObject(geom, np.eye(3), np.zeros(3)))
            self._points[key] = geom.points()
        geom, o = s
        x, y, z, ax, ay, az, dx, dy, dz, nx, ny, nz = g
        self._points[key][:] = np.array([x, y, z]) + _SLAB_COEF @ np.array(
            [[ax, ay, az], [dx, dy, dz], [nx, ny, nz]])
        geom.computeLocalAABB()
        return o
