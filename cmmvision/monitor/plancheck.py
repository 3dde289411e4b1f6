"""A motion plan checked against the collision world: one verdict per command.

:func:`check_plan` is where the path check and the guard meet geometry: it
walks the steps :func:`cmmvision.motion.plan` returned, asks the
:class:`~cmmvision.collision.engine.Engine` for each (a straight move, a
head rotation, a pose, a probing), and turns the geometry into one
:class:`PlanCheck` through :mod:`cmmvision.monitor.policy` (clear / warn /
collision, the decisive pair, the first contact as a fraction of the whole
command's path).  Both callers use it, so a program gets the same verdicts
offline and through the guard, move by move.

Probing rules (the allowed contact) are the policy's
:func:`~cmmvision.monitor.policy.check_ptmeas`: only the tip may
touch, only the object it first touches on the search line, and only near
the nominal point; the search runs to the end of the search distance (or
where the model clips it at the travel).  A scan's slide lets the tip touch
(it follows the surface); every other part is checked throughout.

Margins: objects the cameras placed carry a safety margin in the world; every
leg is judged against the solids grown by them (:mod:`cmmvision.monitor.margins`),
and the result says the margin that decided (``margin_mm``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from cmmvision.collision.engine import Closest, Contact, Engine, MoveCheck
from cmmvision.collision.probe import ProbeSpec
from cmmvision.monitor import margins as margin_rules
from cmmvision.monitor import policy
from cmmvision.monitor.policy import PtMeasCheck
from cmmvision.motion import Plan, Rotation, Segment

__all__ = ["PlanCheck", "check_plan", "StepResult"]


@dataclass(frozen=True)
class StepResult:
    """The geometry of one checked leg: clearance, first contact (its own fraction)."""

    label: str
    length_mm: float
    min_clearance_mm: float
    contact: Contact | None
    closest: Closest | None
    start_mm: np.ndarray
    end_mm: np.ndarray
    margin_mm: float = 0.0


@dataclass(frozen=True)
class PlanCheck:
    """The verdict on one command's plan.

    ``contact`` is the first forbidden contact (or first approach within
    ``stop_mm``) with ``fraction`` over the whole path; ``label`` the step it
    is in (or the step of the minimum clearance); ``ptmeas`` the probing's
    own result (touch point, target) for PtMeas and scans; ``margin_mm`` the
    safety margin of the object that decided (0: none, see
    :mod:`cmmvision.monitor.margins`).
    """

    status: str
    min_clearance_mm: float
    contact: Contact | None
    closest: Closest | None
    label: str | None
    reason: str
    ptmeas: PtMeasCheck | None = None
    check_ms: float = 0.0
    steps: tuple[StepResult, ...] = field(default=(), repr=False)
    margin_mm: float = 0.0

    @property
    def pair(self) -> tuple[str | None, str | None]:
        """(probe part, object) of the contact, else of the closest pair."""
        if self.contact is not None:
            return self.contact.probe_part, self.contact.object
        if self.closest is not None:
            return self.closest.probe_part, self.closest.object
        return None, None


def _use_probe(engine: Engine, probe: ProbeSpec, head_deg: tuple[float, float]) -> None:
    cur = engine.probe
    if probe.with_head_angles(cur.head_angles_deg) != cur:
        engine.set_probe(probe.with_head_angles(head_deg))


def _tip_only(obj: str, part: str) -> bool:
    return part == "tip"


def _leg(label: str, chk: MoveCheck, length: float, margin_mm: float = 0.0) -> StepResult:
    return StepResult(label, length, chk.min_clearance_mm, chk.contact, chk.closest,
                      chk.start_mm, chk.end_mm, margin_mm)


def _move(engine: Engine, seg: Segment, clearance: bool,
          skip: Callable[[str, str], bool] | None = None) -> StepResult:
    _use_probe(engine, seg.probe, seg.head_deg)
    res = margin_rules.check_move(engine, seg.start_mm, seg.end_mm, seg.head_deg,
                                  clearance=clearance, skip=skip)
    return _leg(seg.label, res.check, seg.length_mm, res.margin_mm)


def _largest(engine: Engine, leg: StepResult, keep: str | None = None) -> StepResult:
    """A leg judged with the largest margin of any object (rotations, probing: no
    per-object filter); the tip's intended touch of ``keep`` keeps none."""
    m = margin_rules.largest_margin(margin_rules.margins_of(engine))
    cl = leg.closest
    if not m > 0 or leg.contact is not None or (
            cl is not None and cl.probe_part == "tip" and cl.object == keep):
        return leg
    eff = leg.min_clearance_mm - m
    contact = None
    if eff < engine.safety.stop_mm:
        contact = Contact(cl.object if cl else "", cl.probe_part if cl else "", 0.0,
                          cl.point_mm if cl else leg.start_mm, False)
    return replace(leg, min_clearance_mm=eff, contact=contact,
                   closest=replace(cl, distance_mm=eff) if cl is not None else None,
                   margin_mm=m)


def _place(engine: Engine, seg: Segment) -> StepResult:
    _use_probe(engine, seg.probe, seg.head_deg)
    margins = margin_rules.margins_of(engine)
    within = engine.safety.clearance_mm + margin_rules.largest_margin(margins)
    c, m = margin_rules.inflate_clearance(
        engine.clearance(seg.start_mm, seg.head_deg, within_mm=within), margins)
    contact = None
    if c.in_contact:
        hit = c.contacts[0]
        contact = Contact(hit.object, hit.probe_part, 0.0,
                          hit.point_mm if hit.point_mm is not None else seg.start_mm)
    elif c.min_clearance_mm < engine.safety.stop_mm and c.closest is not None:
        contact = Contact(c.closest.object, c.closest.probe_part, 0.0, c.closest.point_mm,
                          False)
    return StepResult(seg.label, 0.0, 0.0 if c.in_contact else c.min_clearance_mm, contact,
                      c.closest, seg.start_mm, seg.end_mm, 0.0 if c.in_contact else m)


def _rotation(engine: Engine, rot: Rotation) -> StepResult:
    _use_probe(engine, rot.probe, rot.start_deg)
    chk = engine.check_rotation(rot.start_mm, rot.start_deg, rot.end_deg)
    return _largest(engine, _leg(rot.label, chk,
                                 float(np.linalg.norm(rot.end_mm - rot.start_mm))))


def _probing(engine: Engine, p: Plan, first: int, retract: float | None
             ) -> tuple[PtMeasCheck, float]:
    """The engine's probing check of the approach (``steps[first]``) and the search."""
    pr = p.probing
    assert pr is not None
    approach = p.steps[first]
    assert isinstance(approach, Segment)
    _use_probe(engine, approach.probe, approach.head_deg)
    r = approach.probe.tip_radius_mm
    n = pr.normal
    approach_mm = float((pr.approach_mm - pr.point_mm) @ n) - r
    search_mm = float((pr.point_mm - pr.stop_mm) @ n)
    res = policy.check_ptmeas(engine, approach.start_mm, pr.point_mm, n,
                              approach_mm=approach_mm, search_mm=search_mm,
                              retract_mm=pr.retract if retract is None else retract,
                              head_angles_deg=approach.head_deg,
                              touch_tolerance_mm=policy.PROBE_TOUCH_TOLERANCE_MM)
    length = float(np.linalg.norm(approach.end_mm - approach.start_mm)) + float(
        np.linalg.norm(res.touch_mm - pr.approach_mm))
    return res, length


def check_plan(engine: Engine, p: Plan, *, clearance: bool = True) -> PlanCheck:
    """Check every step of a plan (see the module docstring).

    Parameters
    ----------
    engine : Engine
        Over the live world; its probe is switched to each step's tool geometry.
    p : Plan
        From :func:`cmmvision.motion.plan`; a plan without steps is clear.
    clearance : bool
        Compute the minimum clearance of every move (for reports); otherwise only
        pairs within ``clearance_mm`` are measured, which decides the same verdict.

    Returns
    -------
    PlanCheck
    """
    t0 = time.perf_counter()
    legs: list[StepResult] = []
    ptm: PtMeasCheck | None = None
    steps = p.steps
    if p.command == "PtMeas" and p.probing is not None:
        ptm, length = _probing(engine, p, 0, None)
        legs.append(_largest(engine, StepResult(
            f"PtMeas {ptm.segment or 'approach'}", length, ptm.min_clearance_mm,
            ptm.contact if ptm.status == "collision" else None, ptm.closest,
            steps[0].start_mm, ptm.retract_mm), keep=ptm.target))
        steps = ()
    elif p.scan is not None and p.probing is not None:
        ptm, length = _probing(engine, p, 0, 0.0)
        legs.append(_largest(engine, StepResult(
            f"{p.command} {ptm.segment or 'approach'}", length, ptm.min_clearance_mm,
            ptm.contact if ptm.status == "collision" else None, ptm.closest,
            steps[0].start_mm, ptm.touch_mm), keep=ptm.target))
        steps = steps[2:]
    for step in steps:
        if legs and legs[-1].contact is not None:
            break  # the machine stops at the first contact
        if isinstance(step, Rotation):
            legs.append(_rotation(engine, step))
        elif step.kind == "place":
            legs.append(_place(engine, step))
        elif step.kind in ("slide", "retract", "search"):
            legs.append(_move(engine, step, clearance, skip=_tip_only))
        else:
            legs.append(_move(engine, step, clearance))
    return _combine(engine, legs, ptm, (time.perf_counter() - t0) * 1e3)


def _combine(engine: Engine, legs: list[StepResult], ptm: PtMeasCheck | None,
             ms: float) -> PlanCheck:
    safety = engine.safety
    total = sum(leg.length_mm for leg in legs)
    offset = 0.0
    best = math.inf
    closest: Closest | None = None
    label: str | None = None
    contact: Contact | None = None
    margin = 0.0
    best_margin = 0.0
    for leg in legs:
        if contact is None and leg.contact is not None:
            c = leg.contact
            frac = (offset + c.fraction * leg.length_mm) / total if total > 0 else 0.0
            contact = Contact(c.object, c.probe_part, frac, c.point_mm, c.touching)
            label = leg.label
            margin = leg.margin_mm
        if leg.min_clearance_mm < best:
            best, closest = leg.min_clearance_mm, leg.closest
            best_margin = leg.margin_mm
            if contact is None:
                label = leg.label
        offset += leg.length_mm
    if contact is None:
        margin = best_margin
    touching = contact is not None and contact.touching
    if touching:
        best = 0.0
    what = ""
    if contact is not None:
        what = f"{contact.probe_part} / {contact.object}"
    elif closest is not None:
        what = f"{closest.probe_part} / {closest.object}"
    verdict = policy.decide(best, touching, safety, what=what)
    status = "collision" if contact is not None else verdict.status
    reason = verdict.reason if status == verdict.status else \
        f"clearance {max(best, 0.0):.3f} mm below stop_mm {safety.stop_mm:g} ({what})"
    if status == "collision":
        closest = None if touching else closest
        if contact is None:  # below stop_mm at the closest point
            cl = closest
            contact = Contact(cl.object if cl else "", cl.probe_part if cl else "", 0.0,
                              cl.point_mm if cl else legs[0].start_mm, False)
    return PlanCheck(status, best, contact, closest, label, reason, ptm, ms, tuple(legs),
                     margin)
