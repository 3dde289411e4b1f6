"""The swept shapes of the moving parts and the first-contact search along a move.

The axes only translate, so a convex part sweeps the Minkowski sum of itself
and the move segment: the tip a capsule (exact), a cylinder moving along its
axis a longer cylinder (exact), a stylus whose caps lie inside its neighbours
a swept capsule (:meth:`~cmmvision.collision.shapes.ShapePool.swept_capsule`),
boxes and other cylinders the exact sweep of a polytope (a circumscribed prism:
low by at most its sagitta).  The fraction of first contact is found by
bisection on the swept prefix ``hull(start, start + t d)``.  A part of
:class:`~cmmvision.collision.engine.Engine` (a mixin over its backend, shape
pool and world).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from cmmvision.collision.results import Closest, Contact
from cmmvision.collision.scene import TABLE
from cmmvision.collision.shapes import _Part, quat_z
from cmmvision.collision.solids import _box_inside
from cmmvision.collision.sweep import bisect_first, box_polytope, sweep_polytope
from cmmvision.collision.world import World


def _norm(v: np.ndarray) -> float:
    # hypot does not overflow on a backend's occasional garbage points (~1e200).
    return math.hypot(float(v[0]), float(v[1]), float(v[2]))


def _fraction_tol(d: np.ndarray) -> float:
    """Bisection tolerance on the fraction: 1e-4, finer for long moves (<= 1 um)."""
    length = _norm(d)
    return min(1e-4, 1e-3 / length) if length > 0 else 1e-4


class SweptParts:
    """The engine's swept shapes and first-contact search (see the module docstring)."""

    world: World
    _b: Any  # the backend module
    _shapes: Any  # its ShapePool

    def _lowest_point(self, part: _Part, c: np.ndarray) -> np.ndarray:
        raise NotImplementedError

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
        return [self._b.obj(self._b.convex(poly.vertices, poly.faces), part.rotation, start_c)]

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
        return [self._b.obj(self._b.convex(poly.vertices, poly.faces), part.rotation, c0)]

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
                not self._b.collide(self._box_around(part, c0, pd, m), ob.obj):
            return True
        return not self._b.collide_any(self._inflated(part, c0, pd, m), ob.obj)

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
        centre = (cx + xc * ux + yc * ex, cy + xc * uy + yc * ey, cz + xc * uz + yc * ez)
        rot = np.array([[ux, ex, nx], [uy, ey, ny], [uz, ez, nz]])
        size = (x1 - x0 + 2.0 * rho, perp + 2.0 * rho, 2.0 * rho)
        return self._shapes.box("around", part.name, 0, rot, centre, size)

    def _pair_collides(self, part: _Part, ob: Any, c0: np.ndarray, pd: np.ndarray,
                       swept: Callable[[_Part, np.ndarray, np.ndarray], list[Any]]) -> bool:
        """Surface contact of a swept part; parts with costly sweeps are pre-tested on a
        box and on a bounding capsule sweep (no contact there, no contact at all)."""
        if part.bound and (pd[0] or pd[1] or pd[2]) and (
                not self._b.collide(self._box_around(part, c0, pd, 0.0), ob.obj) or
                not self._b.collide_any(self._bound_sweep(part, c0, pd), ob.obj)):
            return False
        return self._b.collide_any(swept(part, c0, pd), ob.obj)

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
            q = quat_z(*(pd / length).tolist()) if part.kind == "sphere" and length > 0 \
                else None

            def hit(t: float, part: _Part = part, ob: Any = ob, c0: np.ndarray = c0,
                    pd: np.ndarray = pd, ext: np.ndarray = ext, length: float = length,
                    q: Any = q) -> bool:
                if t == 0.0:
                    part.obj.setTranslation(c0)
                    return self._b.collide(part.obj, ob.obj) or (
                        _box_inside(c0 - ext, c0 + ext, ob.bounds) and ob.contains(c0))
                if q is not None:
                    x, y, z = (c0 + (0.5 * t) * pd).tolist()
                    cap = self._shapes._capsule_at("prefix", part.name, 0, part.radius_mm,
                                                   t * length, q, x, y, z)
                    return self._b.collide(cap, ob.obj)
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
        if t > 0.0 and not self._b.collide(part.obj, ob.obj):
            delta, pa, pb, _ = self._b.distance(part.obj, ob.obj)
            speed = float(np.linalg.norm(pd))
            return (min(t, t_lo + delta / speed) if speed > 0 else t), pb
        part.obj.setTranslation(c0 + t * pd)
        p = self._b.contact_point(part.obj, ob.obj)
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
                sw = self._swept(part, c0, t * pd, "prefix")
                return bool(self._b.distance_min(sw, ob.obj)[0] < stop)

            upper = 1.0 if best is None else best.fraction
            if best is not None and not within(upper):
                continue
            t = bisect_first(within, tol, upper)
            part.obj.setTranslation(c0 + t * pd)
            _, pa, pb, _ = self._b.distance(part.obj, ob.obj)
            best = Contact(ob.name, part.name, float(t), pb, False)
        assert best is not None
        return best
