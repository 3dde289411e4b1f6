"""Backend-neutral shapes: the moving parts, their layouts and the swept-capsule recipe.

The engine describes what it needs (a tip capsule of a radius and length at a
pose, the exact sweep of a capsule along a move, a slab) and a backend's
:class:`ShapePool` builds it in its library.  Rotations of capsules are unit
quaternions ``(w, x, y, z)`` from :func:`quat_z` (python-fcl's order, FCL_NOTES 9).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cmmvision.collision.sweep import ConvexPolytope, box_polytope, cylinder_prism


def quat_z(ux: float, uy: float, uz: float) -> tuple[float, float, float, float]:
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



class Deferred:
    """A backend object ``make(*args)`` built on first use: the slab of a swept capsule,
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



class ShapePool:
    """Reusable backend objects for the shapes a query builds (capsules, spheres, cylinders,
    boxes); each backend subclasses it with its library's shapes.

    Building a geometry, a transform and a collision object costs several
    microseconds of Python per shape, more than a ``collide`` that the AABBs
    reject, and every dropped python-fcl object leaks (FCL_NOTES 13).  So each
    shape lives in a *slot* ``(kind, role, part, index)``, built once and then
    re-sized and re-posed in place.  A slot's object is valid until that slot
    is filled again, so shapes that must live together use different roles:
    ``'sweep'`` (a part's sweep over the whole move), ``'prefix'`` (sweeps during
    the bisection), ``'inflate'``, ``'bound'``, ``'around'``.  Not thread-safe,
    like the Engine that owns it.

    A backend implements :meth:`sphere`, :meth:`_capsule_at`, :meth:`cylinder`,
    :meth:`box` and :meth:`slab`; the capsule sweeps are built from them here.
    """

    def sphere(self, role: str, name: str, k: int, c: np.ndarray, r: float) -> Any:
        """The ball of radius ``r`` about ``c``."""
        raise NotImplementedError

    def _capsule_at(self, role: str, name: str, k: int, r: float, length: float,
                    q: tuple[float, float, float, float], x: float, y: float, z: float) -> Any:
        """A capsule of radius ``r``, segment ``length`` (caps excluded), rotation ``q``
        (unit quaternion ``(w, x, y, z)`` turning ``e_z`` onto its axis), centre (x, y, z)."""
        raise NotImplementedError

    def cylinder(self, role: str, name: str, k: int, rotation: np.ndarray, c: np.ndarray,
                 r: float, lz: float) -> Any:
        """The cylinder of radius ``r``, length ``lz``, centre ``c``, axis ``rotation[:, 2]``."""
        raise NotImplementedError

    def box(self, role: str, name: str, k: int, rotation: np.ndarray,
            c: np.ndarray | tuple[float, float, float], size: Sequence[float]) -> Any:
        """The box of edge lengths ``size`` centred on ``c``, axes ``rotation``."""
        raise NotImplementedError

    def slab(self, role: str, name: str, *g: float) -> Any:
        """The hexahedron ``p0 + i a + j d + k n`` (``i, j`` in {0, 1}, ``k`` in {-1, 1};
        ``g = (p0, a, d, n)`` as 12 floats, ``(a, d, n)`` right handed), valid like the
        slot ``(role, name)``'s capsules."""
        raise NotImplementedError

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
                                quat_z(ax / length, ay / length, az / length),
                                x0 + 0.5 * ax, y0 + 0.5 * ay, z0 + 0.5 * az)

    def swept_capsule(self, role: str, name: str, c: np.ndarray,
                      ends: tuple[tuple[float, float, float], tuple[float, float, float]],
                      r: float, d: np.ndarray, *, start_edge: bool = False,
                      qa: tuple[float, float, float, float] | None = None) -> list[Any]:
        """The capsule ``[p0, p1] (+) ball(r)`` swept by ``d``, exactly, as backend objects,
        with ``p0, p1 = c + ends`` (``ends``: offsets as floats, :meth:`_Part.end_offsets`).

        The sweep is ``parallelogram (+) ball(r)``: the parallelogram thickened by
        ``r`` on both sides (a parallelepiped, :meth:`slab`) together with capsules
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
            qa = quat_z(ax / la, ay / la, az / la)
        qd = quat_z(dx / ld, dy / ld, dz / ld)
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
            out.append(Deferred(self.slab, (role, name, x0, y0, z0, ax, ay, az, dx, dy, dz,
                                            nx * f, ny * f, nz * f)))
        return out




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


@dataclass
class _Part:
    """A probe or machine part: its stationary backend object and sweep templates."""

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
        """The rotation taking ``e_z`` to the part's axis, as a (w, x, y, z) quaternion (cached)."""
        if self._quat is None:
            self._quat = quat_z(*self.axis().tolist())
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
