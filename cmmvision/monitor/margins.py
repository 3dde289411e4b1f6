"""Safety margins applied to the engine's geometry: the distance to each solid grown by its margin.

An object a camera placed carries a margin in the world
(:meth:`cmmvision.collision.world.World.set_margin`: ``[safety] uncertainty_k``
standard deviations of its pose uncertainty, see
:mod:`cmmvision.collision.uncertainty`).  The engine measures the solids as
they are; here an object's margin ``m`` is subtracted from every distance to
it, which is the distance to the solid grown by ``m`` (a Minkowski sum with a
ball), and the policy's thresholds apply to that: a move is a warning within
``clearance_mm`` of the grown solid and a collision within ``stop_mm`` of it.

* A position (:func:`inflate_clearance`): the engine lists every pair within
  ``clearance_mm`` plus the largest margin; each pair's distance is lowered by
  its object's margin.
* A straight move (:func:`check_move`): one engine query over the objects
  without a margin (and the table), and one more per distinct margin value,
  restricted (``skip=``) to the objects that carry it, its minimum clearance
  lowered by that margin.  Where a group comes within ``stop_mm + m``, the
  first point of that approach is found by bisection on prefixes of the move
  (only for refused moves).  Without margins it is one plain engine query.
* A head rotation and a probing (the engine's own multi-step checks) have no
  per-object filter: they are judged with the largest margin of any object
  (conservative), except that the tip's intended touch of a PtMeas target
  keeps no margin (the tip must reach the surface).

Every result says the margin that decided (``margin_mm``), for the reports.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from cmmvision.collision.engine import Clearance, Closest, Contact, Engine, MoveCheck

__all__ = ["MarginBook", "MarginMove", "check_move", "inflate_clearance", "largest_margin",
           "margin_mm_of", "margins_of"]

#: Bisection steps for the first approach within ``stop_mm + margin`` (2^-24 of the move).
_BISECT_STEPS = 24


def margins_of(engine: Engine) -> dict[str, float]:
    """The world's margins (> 0) of objects it holds, mm."""
    world = engine.world
    margins = getattr(world, "margins", None)
    if not margins:
        return {}
    return {n: float(m) for n, m in margins.items() if m > 0 and n in world}


def largest_margin(margins: Mapping[str, float]) -> float:
    """The largest margin (0 for none), mm."""
    return max(margins.values(), default=0.0)


def inflate_clearance(c: Clearance, margins: Mapping[str, float]
                      ) -> tuple[Clearance, float]:
    """A position's clearance to the grown solids, and the margin of its nearest pair.

    ``c`` must list every pair within ``clearance_mm + largest_margin(margins)``
    (``Engine.clearance(..., within_mm=...)``); contacts stay contacts.

    Returns
    -------
    (Clearance, margin_mm)
    """
    if not margins:
        return c, 0.0
    pairs = tuple(replace(p, distance_mm=max(p.distance_mm - margins.get(p.object, 0.0), 0.0))
                  if not p.in_contact else p for p in c.pairs)
    pairs = tuple(sorted(pairs, key=lambda p: p.distance_mm))
    if c.in_contact:
        return replace(c, pairs=pairs), 0.0
    free = [p for p in pairs if not p.in_contact]
    if free:
        p = free[0]
        best = p.distance_mm
        closest: Closest | None = Closest(
            p.object, p.probe_part, best,
            p.point_mm if p.point_mm is not None else np.full(3, np.nan),
            p.probe_point_mm if p.probe_point_mm is not None else np.full(3, np.nan))
        m = margins.get(p.object, 0.0)
    else:
        m = margins.get(c.closest.object, 0.0) if c.closest is not None else 0.0
        best = c.min_clearance_mm - m
        closest = replace(c.closest, distance_mm=best) if c.closest is not None else None
    return Clearance(best, False, closest, c.contacts, pairs), m


@dataclass(frozen=True)
class MarginMove:
    """A move checked against the grown solids.

    ``check`` is shaped like the engine's (its clearance, closest distance and first
    approach are to the grown solids); ``margin_mm`` is the margin of the object that
    decided (the contact's, else the closest's).
    """

    check: MoveCheck
    margin_mm: float


def check_move(engine: Engine, start_mm: Any, end_mm: Any,
               head_angles_deg: Sequence[float] | None = None, *, clearance: bool = True,
               skip: Callable[[str, str], bool] | None = None,
               margins: Mapping[str, float] | None = None) -> MarginMove:
    """:meth:`Engine.check_move` with each object's margin (module docstring).

    Parameters
    ----------
    engine : Engine
    start_mm, end_mm, head_angles_deg, clearance, skip
        As for :meth:`Engine.check_move`.
    margins : mapping of str to float, optional
        Default: the world's (:func:`margins_of`).

    Returns
    -------
    MarginMove
    """
    m = margins_of(engine) if margins is None else {k: float(v) for k, v in margins.items()
                                                    if v > 0}
    if not m:
        return MarginMove(engine.check_move(start_mm, end_mm, head_angles_deg,
                                            clearance=clearance, skip=skip), 0.0)
    safety = engine.safety
    names = set(m)

    def base_skip(obj: str, part: str) -> bool:
        return obj in names or (skip is not None and skip(obj, part))

    base = engine.check_move(start_mm, end_mm, head_angles_deg, clearance=clearance,
                             skip=base_skip)
    a, b = base.start_mm, base.end_mm
    groups: dict[float, set[str]] = {}
    for n, v in m.items():
        groups.setdefault(v, set()).add(n)
    # (effective clearance, margin, check, skip of the group)
    found: list[tuple[float, float, MoveCheck, Callable[[str, str], bool] | None]] = [
        (0.0 if base.contact is not None and base.contact.touching else base.min_clearance_mm,
         0.0, base, base_skip)]
    for v, grp in sorted(groups.items()):
        gskip = _group_skip(grp, skip)
        r = engine.check_move(a, b, head_angles_deg, clearance=True, skip=gskip)
        raw = 0.0 if r.contact is not None and r.contact.touching else r.min_clearance_mm
        found.append((raw - v, v, r, gskip))
    best_eff, best_m, best_r, _ = min(found, key=lambda x: x[0])
    contacts: list[tuple[Contact, float]] = []
    if base.contact is not None:
        contacts.append((base.contact, 0.0))
    for eff, v, r, group_skip in found[1:]:
        if eff < safety.stop_mm:
            # touching the grown solid: where it first touches; else where it first
            # comes within stop_mm of it (docs/formats/check-path-report.md)
            limit = v if eff <= 0.0 else safety.stop_mm + v
            contacts.append((_first_within(engine, a, b, head_angles_deg, group_skip, limit, r,
                                           eff <= 0.0, v), v))
    head = base.head_angles_deg
    if contacts:
        first, fm = min(contacts, key=lambda x: x[0].fraction)
        return MarginMove(MoveCheck(max(best_eff, 0.0), first, None, a, b, head), fm)
    closest = None if best_r.closest is None else replace(best_r.closest,
                                                          distance_mm=best_eff)
    if not clearance and best_eff >= safety.clearance_mm:
        return MarginMove(MoveCheck(math.inf, None, None, a, b, head), 0.0)
    return MarginMove(MoveCheck(best_eff, None, closest, a, b, head), best_m)


def _group_skip(group: set[str], skip: Callable[[str, str], bool] | None
                ) -> Callable[[str, str], bool]:
    """Skip every pair but those with an object of ``group`` (and what ``skip`` skips)."""
    def gskip(obj: str, part: str) -> bool:
        return obj not in group or (skip is not None and skip(obj, part))

    return gskip


def _first_within(engine: Engine, a: np.ndarray, b: np.ndarray,
                  head_angles_deg: Sequence[float] | None,
                  skip: Callable[[str, str], bool] | None, limit_mm: float,
                  whole: MoveCheck, touching: bool, margin_mm: float) -> Contact:
    """Where a move first comes within ``limit_mm`` of the objects ``skip`` leaves
    (bisection on the prefix ``a -> a + t (b - a)``)."""
    d = b - a

    def near(t: float) -> MoveCheck | None:
        r = engine.check_move(a, a + t * d, head_angles_deg, clearance=True, skip=skip)
        hit = r.contact is not None and r.contact.touching
        return r if hit or r.min_clearance_mm <= limit_mm else None

    lo, hi, hit = 0.0, 1.0, whole
    at0 = near(0.0)
    if at0 is not None:
        return _contact(at0, 0.0, a, touching, margin_mm)
    if float(np.linalg.norm(d)) > 0.0:
        for _ in range(_BISECT_STEPS):
            mid = 0.5 * (lo + hi)
            r = near(mid)
            if r is None:
                lo = mid
            else:
                hi, hit = mid, r
    return _contact(hit, hi, a + hi * d, touching, margin_mm)


def _contact(r: MoveCheck, fraction: float, where: np.ndarray, touching: bool,
             margin_mm: float) -> Contact:
    """The approach found on a prefix check (``touching``: the grown solid is touched);
    its point on the grown solid (the nearest point moved by the margin toward the part)."""
    if r.closest is not None:
        c = r.closest
        gap = c.probe_point_mm - c.point_mm
        n = float(np.linalg.norm(gap))
        point = c.point_mm + gap * (min(margin_mm, n) / n) if n > 0 else c.point_mm
        return Contact(c.object, c.probe_part, fraction, point, touching)
    if r.contact is not None:
        return Contact(r.contact.object, r.contact.probe_part, fraction, r.contact.point_mm,
                       touching)
    return Contact("", "", fraction, where, touching)


# ---------------------------------------------------------------- from a frame
def _hull_points(mesh: Any) -> np.ndarray:
    try:
        return np.asarray(mesh.convex_hull.vertices, dtype=np.float64)
    except Exception:  # noqa: BLE001 - a degenerate mesh: all its vertices
        return np.asarray(mesh.vertices, dtype=np.float64)


@dataclass
class MarginBook:
    """Turns what the cameras measured into the world's margins, frame by frame.

    Parameters
    ----------
    k_sigma : float
        ``[safety] uncertainty_k``.
    cmm2camera : RigidTransform
        The calibration of the camera the reports come from.
    calibration_covariance : ndarray, shape (6, 6), or None
        Its covariance (None: the calibration counts as exact; only the marker
        fits' noise is left).

    Notes
    -----
    A tracked object gets its margin from the frame that gave its reported pose
    (set when that pose is first reported or changes, so not every frame)
    (its estimate's covariance plus the calibration's, propagated by
    :func:`cmmvision.collision.uncertainty.tracked_covariance`) and keeps it while
    its marker is not seen; one never seen keeps none (its pose is the scene
    file's).  An unknown obstacle's points were found in the camera frame: its
    margin is the calibration's alone
    (:func:`~cmmvision.collision.uncertainty.camera_points_sigma_mm`).
    """

    k_sigma: float
    cmm2camera: Any
    calibration_covariance: np.ndarray | None = None

    def __post_init__(self) -> None:
        self._points: dict[str, np.ndarray] = {}
        self._done: set[str] = set()  # objects whose margin is set for their pose

    def _object_points(self, world: Any, name: str) -> np.ndarray:
        obj = world.get(name)
        key = f"{name}:{obj.key}"
        pts = self._points.get(key)
        if pts is None:
            pts = _hull_points(obj.mesh)
            self._points[key] = pts
        return pts

    def update(self, report: Any, world: Any) -> dict[str, float]:
        """Set the margins of the objects ``report`` placed; returns those that changed."""
        from cmmvision.collision.uncertainty import (
            camera_points_sigma_mm,
            pose_sigma_mm,
            tracked_covariance,
        )
        from cmmvision.tracking.markers import marker_corners_local

        changed: dict[str, float] = {}
        k = float(self.k_sigma)
        cal_cov = self.calibration_covariance

        def put(name: str, m: float) -> None:
            self._done.add(name)
            if world.set_margin(name, m):
                changed[name] = m

        for name in report.removed:
            self._done.discard(name)
        for obs in report.objects:
            if obs.name not in world:
                continue
            if not obs.detected or obs.pose is None or obs.covariance is None:
                continue  # not seen now: the last margin stays (none if never seen)
            if obs.name in self._done and not obs.changed:
                continue  # the reported pose (and so its margin) stays
            if k == 0.0:
                put(obs.name, 0.0)
                continue
            obj = world.get(obs.name)
            marker = obj.marker
            rests = bool(getattr(marker, "rests_on_table", False))
            corners = None
            if marker is not None:
                corners = (obs.pose @ marker.marker2object).apply(
                    marker_corners_local(marker.size_mm))
            cov = tracked_covariance(obs.pose, obs.covariance, self.cmm2camera, cal_cov,
                                     rests_on_table=rests and corners is not None,
                                     marker_points_mm=corners)
            put(obs.name, margin_mm_of(k, pose_sigma_mm(obs.pose, cov,
                                                        self._object_points(world, obs.name))))
        for u in report.unknown:
            if u.name not in world or (u.name in self._done and not u.changed):
                continue
            if k == 0.0 or cal_cov is None:
                put(u.name, 0.0)
                continue
            obj = world.get(u.name)
            pts = obj.pose.apply(_hull_points(obj.mesh))
            put(u.name, margin_mm_of(k, camera_points_sigma_mm(self.cmm2camera, cal_cov, pts)))
        return changed


def margin_mm_of(k_sigma: float, sigma_mm: float) -> float:
    """``k sigma`` rounded up to 1 nm (so a margin does not flicker at the last digit)."""
    return math.ceil(float(k_sigma) * float(sigma_mm) * 1e6) / 1e6
