"""The collision engine: clearances and exact linear-move checks, on a backend.

The engine is backend-neutral (tesseract's contact managers are the model):
the request and result types (:mod:`cmmvision.collision.results`), the broad
phase and the swept shapes are here and in :mod:`cmmvision.collision.shapes`;
one module per collision library builds the shapes and answers ``collide`` /
``distance`` (:mod:`cmmvision.collision.backends`: python-fcl, the default,
and coal, an optional extra).  Only the backend modules import a library.
The engine returns geometry (distances, contacts, fractions) and never
classifies: :mod:`cmmvision.monitor.policy` makes the verdicts.

The measured facts of FCL_NOTES.md shape it: ``collide`` decides contact,
``distance`` is only asked of separated pairs; a BVH is a surface, so every
solid also has an inside test (:mod:`cmmvision.collision.solids`); shapes are
built once and re-posed (the backend's :class:`~cmmvision.collision.shapes.ShapePool`);
an Engine is not thread-safe: give each thread its own.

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
sum of itself and the move segment.  The tip sphere sweeps a capsule
(exact); a cylinder moving along its own axis sweeps a longer cylinder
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

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from cmmvision.collision import backends
from cmmvision.collision.probe import ProbeSpec, head_rotation
from cmmvision.collision.results import Clearance, Closest, Contact, MoveCheck, PairClearance
from cmmvision.collision.scene import TABLE, Safety
from cmmvision.collision.shapes import _box, _holds_cap, _Layout, _Part, _prism
from cmmvision.collision.solids import (
    _EVIDENCE_MM,
    _inside_pairs,
    _Obstacle,
    _ref_key,
)
from cmmvision.collision.sweep import (
    DEFAULT_SAGITTA_MM,
    prism_sides,
)
from cmmvision.collision.swept import SweptParts, _norm
from cmmvision.collision.world import World

__all__ = ["Engine", "Clearance", "Closest", "Contact", "MoveCheck", "PairClearance",
           "as_point", "ABSURD_MM", "MAX_ANGLE_LAYOUTS", "MAX_ROTATION_SAMPLES"]

_ZERO3 = np.zeros(3)


class Engine(SweptParts):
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
    backend : str, optional
        The collision library: ``'fcl'`` (python-fcl) or ``'coal'`` (the
        ``cmmvision[coal]`` extra); default :func:`cmmvision.collision.backends.default`
        (the faster installed one, as measured: docs/benchmarks.md).

    Notes
    -----
    Not thread-safe (backend objects carry their poses): one Engine per thread.
    """

    def __init__(self, world: World, probe: ProbeSpec | None = None, *, machine: bool = True,
                 sagitta_mm: float = DEFAULT_SAGITTA_MM, backend: str | None = None) -> None:
        self._b: Any = backends.load(backend)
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
        self._machine_objs: dict[str, tuple[Any, Any]] = {}  # (object, polytope) per part
        self._layouts: dict[tuple[float, float], _Layout] = {}
        self._shapes = self._b.Shapes()

    @property
    def backend(self) -> str:
        """The collision library this engine runs on (``'fcl'`` or ``'coal'``)."""
        return str(self._b.NAME)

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
                    self._b.set_pose(have.obj, obj.pose.rotation, obj.pose.translation)
                    have.bounds = obj.bounds_mm()
                else:
                    self._obstacles[name] = _Obstacle(obj, self._b)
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
        b = self._b
        parts = []
        specs = self._probe.parts()
        for k, pp in enumerate(specs):
            if pp.kind == "sphere":
                geom: Any = b.sphere(pp.radius_mm)
                part = _Part(pp.name, "sphere", pp.radius_mm, 0.0, 0.0, rot, np.zeros(3),
                             np.ones(3), np.zeros(3), frozenset())
            else:
                geom = b.cylinder(pp.radius_mm, pp.length_mm)
                mid = 0.5 * (pp.start_mm + pp.end_mm)
                half = 0.5 * pp.length_mm
                part = _Part(pp.name, "cylinder", pp.radius_mm, -half, half, rot,
                             rot[:, 2] * mid, np.ones(3), np.zeros(3), frozenset())
                part.poly = _prism(pp.radius_mm, -half, half,
                                   prism_sides(pp.radius_mm, self.sagitta_mm))
                part.capsule = k + 1 < len(specs) and _holds_cap(specs[k - 1], pp.radius_mm) \
                    and _holds_cap(specs[k + 1], pp.radius_mm)
                part.bound = not part.capsule
            part.obj = b.obj(geom, rot, np.zeros(3))
            parts.append(part)
        machine = self.world.machine if self.use_machine else None
        if machine is not None:
            pivot_off = self._probe.total_length_mm * rot[:, 2]
            for mp in machine.parts:
                # the machine's parts do not turn with the head: one object each, shared by
                # every head-angle layout (each query poses the parts it uses)
                tmpl = self._machine_objs.get(mp.name)
                if tmpl is None:
                    if mp.kind == "box":
                        geom = b.box(*mp.size_mm)
                        poly = _box(mp.size_mm)
                    else:
                        geom = b.cylinder(mp.size_mm[0], mp.size_mm[2])
                        poly = _prism(mp.size_mm[0], -0.5 * mp.size_mm[2], 0.5 * mp.size_mm[2],
                                      prism_sides(mp.size_mm[0], self.sagitta_mm))
                    tmpl = self._machine_objs[mp.name] = (b.obj(geom, np.eye(3), np.zeros(3)),
                                                          poly)
                half_mm = 0.5 * mp.size_mm if mp.kind == "box" else np.zeros(3)
                # centre = follows * (tip + pivot_off) + center_mm
                kind = "box" if mp.kind == "box" else "cylinder"
                part = _Part(mp.name, kind, float(mp.size_mm[0]) if kind == "cylinder" else 0.0,
                             -0.5 * mp.size_mm[2], 0.5 * mp.size_mm[2], np.eye(3),
                             mp.follows * pivot_off + mp.center_mm, mp.follows.copy(), half_mm,
                             frozenset(mp.ignore), reference="pivot")
                part.obj, part.poly = tmpl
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
                    if self._b.collide(part.obj, ob.obj):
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
            d, a, b, tri = self._b.distance(part.obj, ob.obj)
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
                dist, pa, pb, tri = self._b.distance_min(swept(part, c0, pd), ob.obj)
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
                    if self._b.distance_min(swept(part, c0, pd), ob.obj)[0] < stop:
                        within_pairs.append((part, ob))
            contact = self._first_within(a, d, within_pairs, table_best, stop)
        return MoveCheck(best, contact, closest, a, b, ab_t)

    def check_rotation(self, tip_mm: Sequence[float] | np.ndarray,
                       from_deg: Sequence[float], to_deg: Sequence[float], *,
                       max_step_deg: float = 2.0) -> MoveCheck:
        """Check a head rotation about the fixed pivot (the tip swings round).

        The angles are interpolated linearly from ``from_deg`` to ``to_deg``.
        A rotation is not a translation, so no exact sweep exists; instead the
        clearance is evaluated at angle steps of at most ``max_step_deg`` and
        an interval is accepted only when the clearance at its ends exceeds
        how far any point of the probe can move inside it (``L * dtheta / 2``
        with ``L`` the pivot-to-tip-surface distance and ``dtheta`` the angle
        the probe turns through, in radians: at most ``hypot(dA, dB)``, since the
        head's A axis (x turned by B) is perpendicular to its B axis (z), so the
        angular velocity is ``|(dA, dB)|``); otherwise it is split (down to
        1e-3 deg).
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
        turn = float(np.hypot(*(a1 - a0)))  # bound on the angle turned through, deg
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
            move = reach * math.radians(turn * (t1 - t0)) / 2.0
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


def _dist(p: np.ndarray, q: np.ndarray) -> float:
    """Distance of two 3-vectors (plain floats)."""
    return math.dist(p.tolist(), q.tolist())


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
