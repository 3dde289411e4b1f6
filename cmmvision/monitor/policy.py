"""The verdict on a move: ``clear``, ``warn`` or ``collision``, and why.

Pure functions over the engine's results and the scene's thresholds
(:class:`~cmmvision.collision.scene.Safety`): below ``clearance_mm`` a move is
a warning, below ``stop_mm`` or touching it is a (predicted) collision.  The
path check and the guard decide through :func:`decide`, so that later
refinements change every decision in one place.  The engine returns geometry
only; :func:`move_status` and :func:`position_status` classify its results,
and the probing rules (which parts may touch during a ``PtMeas``) are
:func:`check_ptmeas`.  A move that starts within
``stop_mm`` (after a crash or a jog) and backs out is a recovery
(:func:`recovery_verdict`).

The live monitor judges positions rather than commanded moves: the braking
envelope (:class:`BrakingModel`, ``d = v t_r + v^2 / (2 a)``) is swept along
the current velocity, cut at the commanded end point of the move when the
guard knows it (:func:`commanded_stop`), and :func:`judge_position` gives
``clear`` / ``warn`` / ``stop`` with the pair that decided; :class:`Watchdogs` say when the monitor
is ``blind`` (no fresh frame or position), which the guard treats as stop.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from cmmvision.collision.scene import Safety
from cmmvision.monitor.defaults import FRAME_TIMEOUT_S, POSITION_TIMEOUT_S

if TYPE_CHECKING:  # (the engine imports the collision backend: only for the types here)
    from cmmvision.collision.engine import Clearance, Closest, Contact, Engine, MoveCheck

STATUSES = ("clear", "warn", "collision")
#: How far from the nominal point a PtMeas's first touch may lie and still be the
#: intended measurement: anywhere on the search (the machine stops at the first touch
#: of the tip, so nothing beyond it is swept).
PROBE_TOUCH_TOLERANCE_MM = math.inf
_RANK = {s: i for i, s in enumerate(STATUSES)}


@dataclass(frozen=True)
class Verdict:
    """A decision: ``status`` and a one-line ``reason``."""

    status: str
    reason: str

    @property
    def allowed(self) -> bool:
        """Whether the move may run (clear, warn or recovery)."""
        return self.status != "collision"


def classify(min_clearance_mm: float, in_contact: bool, safety: Safety) -> str:
    """``'collision'`` when touching or below ``stop_mm``, ``'warn'`` below
    ``clearance_mm``, else ``'clear'``.

    Parameters
    ----------
    min_clearance_mm : float
        Smallest clearance over the move, mm (``inf`` when nothing is near).
    in_contact : bool
        Whether some part touches an object (or starts inside a solid).
    safety : Safety
    """
    if in_contact or (not math.isnan(min_clearance_mm) and min_clearance_mm < safety.stop_mm):
        return "collision"
    if min_clearance_mm < safety.clearance_mm:
        return "warn"
    return "clear"


def move_status(check: MoveCheck, safety: Safety) -> str:
    """The status of an engine :class:`~cmmvision.collision.engine.MoveCheck` (a straight
    move or a head rotation): ``'collision'`` when it touches or comes within
    ``stop_mm`` (the engine reports that first approach as its ``contact``), else by
    its minimum clearance (:func:`classify`)."""
    if check.contact is not None:
        return "collision"
    return classify(check.min_clearance_mm, False, safety)


def position_status(clearance: Clearance, safety: Safety) -> str:
    """The status of an engine :class:`~cmmvision.collision.engine.Clearance` (one pose)."""
    return classify(clearance.min_clearance_mm, clearance.in_contact, safety)


def status_of(result: MoveCheck | Clearance, safety: Safety) -> str:
    """:func:`move_status` of a move or rotation, :func:`position_status` of a pose."""
    if hasattr(result, "contacts"):  # a Clearance
        return position_status(result, safety)  # type: ignore[arg-type]
    return move_status(result, safety)  # type: ignore[arg-type]


def decide(min_clearance_mm: float, in_contact: bool, safety: Safety, *,
           what: str = "", outside_travel: bool = False) -> Verdict:
    """The :class:`Verdict` for a move's clearance, with a readable reason.

    Parameters
    ----------
    min_clearance_mm : float
    in_contact : bool
    safety : Safety
    what : str
        The nearest or touching pair, e.g. ``"tip / bracket"``.
    outside_travel : bool
        The move leaves the machine's travel: refused as a collision.
    """
    if outside_travel:
        return Verdict("collision", "outside the machine's travel")
    status = classify(min_clearance_mm, in_contact, safety)
    pair = f" ({what})" if what else ""
    if status == "collision":
        if in_contact:
            return Verdict(status, f"contact{pair}")
        return Verdict(status, f"clearance {min_clearance_mm:.3f} mm below stop_mm "
                               f"{safety.stop_mm:g}{pair}")
    if status == "warn":
        return Verdict(status, f"clearance {min_clearance_mm:.3f} mm below clearance_mm "
                               f"{safety.clearance_mm:g}{pair}")
    return Verdict(status, "clear")


#: How far along a recovery move the clearance is first measured again (mm): the
#: start may be a contact (clearance 0), where only the next step shows the direction.
RECOVERY_STEP_MM = 0.01
#: Rounding allowance when comparing the clearances of a recovery move, mm.
RECOVERY_TOLERANCE_MM = 1e-6


def recovery_verdict(start_mm: float, step_mm: float, rest_mm: float,
                     safety: Safety) -> Verdict | None:
    """Whether a move that starts within ``stop_mm`` backs out (a recovery).

    After a crash or a jog the probe may be left within ``stop_mm`` of an
    object (or touching it); every move from there comes within ``stop_mm``
    and would be refused, the move out too.  A move is a recovery when the
    clearance along it never falls below where it started: it is allowed
    (status ``'recovery'``), everything else stays a collision.

    Parameters
    ----------
    start_mm : float
        Clearance at the start of the move, mm (0 in contact).
    step_mm : float
        Clearance :data:`RECOVERY_STEP_MM` along the move, mm (0 in contact).
    rest_mm : float
        Smallest clearance over the rest of the move from that point on, mm
        (0 where it touches).
    safety : Safety

    Returns
    -------
    Verdict or None
        None when the move does not start within ``stop_mm`` (the ordinary
        rules apply); else ``'recovery'`` or ``'collision'`` with the reason.
    """
    if not start_mm < safety.stop_mm:
        return None
    # from a contact, what counts is the clearance once the move has begun
    ref = start_mm if start_mm > 0.0 else step_mm
    if not ref > 0.0:
        return Verdict("collision", f"starts in contact and stays in contact "
                                    f"({RECOVERY_STEP_MM:g} mm along the move)")
    if not rest_mm >= ref - RECOVERY_TOLERANCE_MM:
        return Verdict("collision", f"starts {start_mm:.3f} mm from an object (within stop_mm "
                                    f"{safety.stop_mm:g}) and comes closer ({rest_mm:.3f} mm)")
    return Verdict("recovery", f"recovery: starts {start_mm:.3f} mm from an object (within "
                               f"stop_mm {safety.stop_mm:g}) and backs out (never below "
                               f"{ref:.3f} mm)")


def worst(statuses: Iterable[str]) -> str:
    """The most severe of some statuses (``'clear'`` for none)."""
    return max(statuses, key=_RANK.__getitem__, default="clear")


# ----------------------------------------------------------- probing rules
#
# Which parts may touch during a probing: the allowed-contact rules, applied to the
# engine's geometry (each motion a straight move, with the allowed pairs skipped).


@dataclass(frozen=True)
class PtMeasCheck:
    """Result of :func:`check_ptmeas`: the three motions of one probing.

    Parameters
    ----------
    status : str
        Worst status of the three segments, where the tip's intended touch of
        the target surface at the nominal point does not count.
    min_clearance_mm : float
        Over all segments, without the allowed tip-target contact.
    contact : Contact or None
        The first forbidden contact (``segment`` tells in which motion).
    segment : str or None
        ``'approach'``, ``'search'`` or ``'retract'`` of ``contact`` / ``closest``.
    closest : Closest or None
    approach_mm, touch_mm, retract_mm : ndarray, shape (3,)
        Tip centre at the approach point, at the touch, and after the retract.
    target : str or None
        The object the tip touches as intended (None: no allowed touch).
    surface_found : bool
        Whether the search touches a surface (else the tip runs on to the end
        of the search, and a real CMM reports "surface not found").
    moves : tuple of MoveCheck
        The underlying move checks (approach, search parts, retract parts).
    """

    status: str
    min_clearance_mm: float
    contact: Contact | None
    segment: str | None
    closest: Closest | None
    approach_mm: np.ndarray
    touch_mm: np.ndarray
    retract_mm: np.ndarray
    target: str | None
    surface_found: bool
    moves: tuple[MoveCheck, ...] = ()


def check_ptmeas(engine: Engine, current_mm: Sequence[float] | np.ndarray,
                 surface_mm: Sequence[float] | np.ndarray,
                 normal: Sequence[float] | np.ndarray, *, approach_mm: float = 2.0,
                 search_mm: float = 2.0, retract_mm: float = 2.0,
                 head_angles_deg: Sequence[float] | None = None,
                 touch_tolerance_mm: float = 1.0,
                 safety: Safety | None = None) -> PtMeasCheck:
    """Check one I++ ``PtMeas``: approach, search (touch) and retract.

    The motions (docs/ippdme.md; ``n`` the unit normal, ``r`` the
    tip radius, ``P`` the nominal surface point):

    1. approach from ``current_mm`` to ``A = P + (approach_mm + r) n``;
    2. search from ``A`` toward ``S = P - search_mm n`` until the tip
       touches (nominally at ``C = P + r n``);
    3. retract from the touch by ``retract_mm`` along ``n`` (back to ``A``
       when negative).

    Allowed contact, by pair and region: only the tip may touch, only the
    object it first touches on the search line (the *target*), and only
    if that first contact lies within ``touch_tolerance_mm`` of ``P``
    (the path check and the guard pass ``inf``: the machine stops at the
    first touch wherever it is on the search).  The tip's approach to its
    target is exempt from the warn and stop thresholds (it is meant to come
    close) but a contact with the target anywhere else (on the approach, on
    the retract) is a collision.  The stylus, body and machine are checked
    against everything with the normal thresholds, the tip against every
    other object; against the target, on the search and the retract (at
    the surface), only their contact counts.  When the
    search finds no surface the tip runs on to ``S`` (a real CMM answers
    "surface not found") and the whole search is checked like a move.

    Parameters
    ----------
    engine : Engine
        The geometry: each motion is one :meth:`Engine.check_move` with the
        allowed pairs skipped.
    current_mm : (3,) mm
        Tip centre before the command.
    surface_mm : (3,) mm
        Nominal surface point ``P``.
    normal : (3,)
        Approach direction, out of the material (normalised here).
    approach_mm, search_mm, retract_mm : float
        ``Tool.PtMeasPar`` values.
    head_angles_deg : (A, B), optional
    touch_tolerance_mm : float
        How far from ``P`` the tip's first contact may lie.
    safety : Safety, optional
        The margins; default the engine's world's.

    Returns
    -------
    PtMeasCheck

    Raises
    ------
    ValueError
        A zero normal or non-finite input.
    """
    from cmmvision.collision.engine import as_point

    safety = engine.safety if safety is None else safety
    cur = as_point(current_mm, "current_mm")
    p = as_point(surface_mm, "surface_mm")
    n = as_point(normal, "normal")
    norm = float(np.linalg.norm(n))
    if not norm >= 1e-12 or not math.isfinite(norm):
        raise ValueError("the PtMeas normal (IJK) has no length")
    n = n / norm
    r = engine.probe.tip_radius_mm
    ha = head_angles_deg
    approach = p + (float(approach_mm) + r) * n
    end = p - float(search_mm) * n

    def tip_only(obj: str, part: str) -> bool:
        return part != "tip"

    probe = engine.check_move(approach, end, ha, skip=tip_only, clearance=False)
    first = probe.contact
    # (segment, check, mode): 'full' thresholds, 'stop' (no warn), 'contact' (touch only)
    segs: list[tuple[str, MoveCheck, str]] = []
    target: str | None = None
    found = first is not None and first.touching
    if first is not None and first.touching:
        touch = approach + first.fraction * (end - approach)
        if first.fraction == 0.0 or float(np.linalg.norm(first.point_mm - p)) > \
                float(touch_tolerance_mm):
            segs.append(("search", probe, "full"))
        else:
            target = first.object
    else:
        touch = end
    ret = touch + float(retract_mm) * n if retract_mm >= 0 else approach
    if target is None:
        segs.insert(0, ("approach", engine.check_move(cur, approach, ha), "full"))
        if segs[-1][0] != "search":
            segs.append(("search", engine.check_move(approach, end, ha), "full"))
        segs.append(("retract", engine.check_move(touch, ret, ha), "full"))
    else:
        tgt = target

        def others(obj: str, part: str) -> bool:
            return obj == tgt

        def shank(obj: str, part: str) -> bool:
            return obj != tgt or part == "tip"

        def pair(obj: str, part: str) -> bool:
            return not (part == "tip" and obj == tgt)

        length = float(np.linalg.norm(ret - touch))
        off = min(safety.stop_mm + 0.01, length)
        start = touch + off * (ret - touch) / max(length, 1e-12)
        for seg, a0, a1, b0 in (("approach", cur, approach, cur),
                                ("search", approach, touch, approach),
                                ("retract", touch, ret, start)):
            segs.append((seg, engine.check_move(a0, a1, ha, skip=others), "full"))
            # the stylus of a thin probe is closer to the target than stop_mm when the
            # tip touches a flat face (r_tip - r_stylus): at the surface, only a real
            # contact of the shank with the target counts
            segs.append((seg, engine.check_move(a0, a1, ha, skip=shank),
                         "stop" if seg == "approach" else "contact"))
            if seg != "search" and float(np.linalg.norm(a1 - b0)) > 0:
                segs.append((seg, engine.check_move(b0, a1, ha, skip=pair,
                                                    clearance=False), "contact"))
    status = "clear"
    best = math.inf
    contact: Contact | None = None
    closest: Closest | None = None
    segment: str | None = None
    for seg, chk, mode in segs:
        if mode == "contact":
            if chk.touching and status != "collision":
                status, contact, segment, best = "collision", chk.contact, seg, 0.0
            continue
        chk_status = move_status(chk, safety)
        if chk_status == "collision" and status != "collision":
            status, contact, segment = "collision", chk.contact, seg
        elif mode == "full" and _RANK[chk_status] > _RANK[status]:
            status = chk_status
        if mode == "full" and chk.min_clearance_mm < best:
            best = chk.min_clearance_mm
            closest = chk.closest
            if status != "collision":
                segment = seg
    if status == "collision":
        closest = None
        if contact is not None and contact.touching:
            best = 0.0
    return PtMeasCheck(status, best, contact, segment, closest, approach, touch, ret,
                       target, found, tuple(c for _, c, _ in segs))


# ------------------------------------------------------------ live monitor
#
# The monitor judges a *position* (where the machine is and how fast it goes),
# not a commanded move: can the machine still stop before it hits something?

MONITOR_STATUSES = ("clear", "warn", "stop", "blind")
"""Statuses of the live monitor, least to most severe."""
_MONITOR_RANK = {s: i for i, s in enumerate(MONITOR_STATUSES)}


@dataclass(frozen=True)
class BrakingModel:
    """How far the machine travels before it stands still.

    Parameters
    ----------
    decel_mm_s2 : float
        Deceleration the controller achieves when stopping, mm/s^2 (> 0).  The
        virtual CMM's default ``Tool.GoToPar.Accel`` is 500 mm/s^2.
    reaction_s : float
        Time from the position sample to the start of braking (monitor latency,
        controller reaction), s (>= 0).
    min_speed_mm_s : float
        Below this speed the machine counts as standing (no envelope sweep).
    """

    decel_mm_s2: float = 500.0
    reaction_s: float = 0.05
    min_speed_mm_s: float = 0.5

    def __post_init__(self) -> None:
        if not (self.decel_mm_s2 > 0 and math.isfinite(self.decel_mm_s2)):
            raise ValueError(f"decel_mm_s2 must be a positive number, got {self.decel_mm_s2}")
        if not (self.reaction_s >= 0 and math.isfinite(self.reaction_s)):
            raise ValueError(f"reaction_s must be >= 0, got {self.reaction_s}")
        if not self.min_speed_mm_s >= 0:
            raise ValueError(f"min_speed_mm_s must be >= 0, got {self.min_speed_mm_s}")

    def distance_mm(self, speed_mm_s: float) -> float:
        """Stopping distance ``d = v t_r + v^2 / (2 a)`` at speed ``v``, mm."""
        return braking_distance_mm(speed_mm_s, self.decel_mm_s2, self.reaction_s)


def braking_distance_mm(speed_mm_s: float, decel_mm_s2: float, reaction_s: float = 0.0) -> float:
    """Distance to stand still from speed ``v``: ``v * reaction_s + v^2 / (2 a)``, mm.

    Parameters
    ----------
    speed_mm_s : float
        Current speed (its magnitude is used), mm/s.
    decel_mm_s2 : float
        Braking deceleration, mm/s^2 (> 0).
    reaction_s : float
        Dead time before braking starts, s.

    Raises
    ------
    ValueError
        If ``decel_mm_s2`` is not positive or ``reaction_s`` negative.
    """
    if not decel_mm_s2 > 0:
        raise ValueError(f"decel_mm_s2 must be positive, got {decel_mm_s2}")
    if not reaction_s >= 0:
        raise ValueError(f"reaction_s must be >= 0, got {reaction_s}")
    v = abs(float(speed_mm_s))
    return v * float(reaction_s) + v * v / (2.0 * float(decel_mm_s2))


#: How far (mm) the tip may lie off a commanded leg and still count as moving along it
#: (see :func:`commanded_stop`).
COMMANDED_ALIGN_MM = 0.5


@dataclass(frozen=True)
class CommandedLegs:
    """The straight legs of the moves passed on to the CMM and still open there.

    Attributes
    ----------
    starts_mm, ends_mm : ndarray, shape (K, 3)
        Where each leg starts and ends (the tip centre, machine coordinates, mm),
        in command order.
    tip_may_touch : tuple of bool, length K
        The leg is a probing leg (a PtMeas search or retract, a scan): the tip may
        touch there, as the guard checked it.
    standing_mm : ndarray, shape (3,), or None
        With no leg open: where the CMM reported the last move done (its ``%``:
        the target reached, the machine standing there).
    """

    starts_mm: np.ndarray
    ends_mm: np.ndarray
    tip_may_touch: tuple[bool, ...]
    standing_mm: np.ndarray | None = None

    def __post_init__(self) -> None:
        starts = np.asarray(self.starts_mm, dtype=np.float64).reshape(-1, 3)
        ends = np.asarray(self.ends_mm, dtype=np.float64).reshape(-1, 3)
        object.__setattr__(self, "starts_mm", starts)
        object.__setattr__(self, "ends_mm", ends)
        if len(starts) != len(ends) or len(self.tip_may_touch) != len(ends):
            raise ValueError(f"{len(starts)} starts, {len(ends)} ends and "
                             f"{len(self.tip_may_touch)} tip_may_touch flags: one per leg")


def stands_where_commanded(tip_mm: Any, legs: CommandedLegs | None, *,
                           align_mm: float = COMMANDED_ALIGN_MM) -> bool:
    """Whether the machine stands where the CMM reported its last move done.

    With no commanded leg open and the tip within ``align_mm`` of the point the
    CMM reported reached (its ``%``), the machine stands: a velocity then seen
    is that of samples taken before it stopped (positions that come seldom),
    and no braking envelope is swept.  Anywhere else, or with a leg open, the
    velocity counts (fail closed: a machine that moves on without a command
    leaves that point at once).
    """
    if legs is None or legs.standing_mm is None or len(legs.ends_mm):
        return False
    p = np.asarray(tip_mm, dtype=np.float64).reshape(3)
    d = float(np.linalg.norm(p - np.asarray(legs.standing_mm, dtype=np.float64)))
    return math.isfinite(d) and d <= align_mm


def commanded_stop(tip_mm: Any, velocity_mm_s: Any, legs: CommandedLegs | None, *,
                   align_mm: float = COMMANDED_ALIGN_MM
                   ) -> tuple[int, float, np.ndarray] | None:
    """The commanded leg the machine is on, and how far it still goes along it.

    A commanded straight move decelerates to stand still at its end point, so
    the braking envelope never reaches beyond it: it is swept along the leg and
    cut at its end.  The leg is the first one, in command order, that the tip
    lies on (within ``align_mm`` of the segment, before its end) while the
    velocity has a component along it.  A tip off every leg (past its end
    included), a machine moving backward along it, or no legs at all leave the
    full envelope along the velocity (fail closed: a machine that overshoots,
    turns off its path or moves unguarded is judged as before; the end of a
    leg already done never cuts anything).  The leg, not the velocity, gives
    the direction: where positions come seldom, a velocity from two samples
    on either side of a corner points along the chord.

    Parameters
    ----------
    tip_mm : array_like, shape (3,)
        Tip centre now, mm.
    velocity_mm_s : array_like, shape (3,)
        Current velocity, mm/s.
    legs : CommandedLegs or None
    align_mm : float
        Largest distance of the tip from the leg, mm.

    Returns
    -------
    (index, distance_mm, direction) or None
        Which leg, the distance from the tip to its end (mm), and the unit
        direction to sweep the envelope along.
    """
    if legs is None or not len(legs.ends_mm):
        return None
    p = np.asarray(tip_mm, dtype=np.float64).reshape(3)
    v = np.asarray(velocity_mm_s, dtype=np.float64).reshape(3)
    speed = float(np.linalg.norm(v))
    if not (speed > 0 and math.isfinite(speed)) or not np.all(np.isfinite(p)):
        return None
    for i, (a, b) in enumerate(zip(legs.starts_mm, legs.ends_mm)):
        seg = b - a
        length = float(np.linalg.norm(seg))
        if not (length > 0 and math.isfinite(length)):
            continue
        w = seg / length
        along = float((p - a) @ w)
        if not (-align_mm <= along < length) or not float(v @ w) > 0:
            continue
        if float(np.linalg.norm(p - a - along * w)) <= align_mm:
            d = b - p
            dist = float(np.linalg.norm(d))
            return i, dist, d / dist if dist > 0 else w
    return None


@dataclass(frozen=True)
class Watchdogs:
    """When the monitor goes ``blind``, and what blind means for the guard.

    Parameters
    ----------
    frame_timeout_s : float
        Longest gap between camera frames before the world counts as stale, s.
    position_timeout_s : float
        Longest gap between CMM positions before the position counts as unknown, s.
    blind_is_stop : bool
        A blind monitor refuses motion through the guard (fail closed).  Set
        False only where another safeguard covers the cell.
    watch_positions : bool
        Whether stale positions make the monitor blind.  False where a guard
        owns the position (it refuses motion from an unknown position itself)
        and feeds the monitor only what it knows.
    """

    frame_timeout_s: float = FRAME_TIMEOUT_S
    position_timeout_s: float = POSITION_TIMEOUT_S
    blind_is_stop: bool = True
    watch_positions: bool = True

    def __post_init__(self) -> None:
        for name in ("frame_timeout_s", "position_timeout_s"):
            v = getattr(self, name)
            if not v > 0:
                raise ValueError(f"{name} must be positive, got {v}")

    def check(self, now_s: float, last_frame_s: float | None,
              last_position_s: float | None) -> str | None:
        """Why the monitor is blind at ``now_s``, or None when both inputs are fresh.

        Parameters
        ----------
        now_s : float
            The monitor's current time, s.
        last_frame_s, last_position_s : float or None
            Time of the newest camera frame and CMM position (None: none yet), s.
        """
        reasons = []
        if last_frame_s is None:
            reasons.append("no camera frame yet")
        elif now_s - last_frame_s > self.frame_timeout_s:
            reasons.append(f"no camera frame for {now_s - last_frame_s:.2f} s "
                           f"(limit {self.frame_timeout_s:g} s)")
        if not self.watch_positions:
            pass
        elif last_position_s is None:
            reasons.append("no CMM position yet")
        elif now_s - last_position_s > self.position_timeout_s:
            reasons.append(f"no CMM position for {now_s - last_position_s:.2f} s "
                           f"(limit {self.position_timeout_s:g} s)")
        return "; ".join(reasons) or None


@dataclass(frozen=True)
class PositionVerdict:
    """The monitor's judgement of one machine position.

    Attributes
    ----------
    status : str
        ``'clear'``, ``'warn'``, ``'stop'`` (in contact, or the machine cannot
        stop before coming within ``stop_mm``) or ``'blind'``.
    reason : str
        One line: which probe part, which object, how far.
    probe_part, object : str or None
        The pair that decided (the nearest, or the first contact).
    clearance_mm : float
        Clearance now (0 in contact), mm.
    envelope_clearance_mm : float or None
        Smallest clearance over the braking envelope; ``None`` when it is only
        known to be at least ``clearance_mm`` (not measured further).
    braking_mm : float
        Braking distance at this speed, mm.
    speed_mm_s : float
    envelope_mm : float or None
        Length of the envelope swept when it was cut at the commanded end point
        of the move (:func:`commanded_stop`); None when the full braking
        distance was swept.
    """

    status: str
    reason: str
    probe_part: str | None
    object: str | None
    clearance_mm: float
    envelope_clearance_mm: float | None
    braking_mm: float
    speed_mm_s: float
    envelope_mm: float | None = None

    @property
    def allowed(self) -> bool:
        """Whether the machine may go on (clear or warn)."""
        return self.status in ("clear", "warn")


def judge_position(now: Any, envelope: Any, safety: Safety, *, braking_mm: float,
                   speed_mm_s: float, tip_may_touch: bool = False,
                   envelope_mm: float | None = None) -> PositionVerdict:
    """Verdict on a position from the clearance now and the braking-envelope sweep.

    Parameters
    ----------
    now : cmmvision.collision.engine.Clearance
        :meth:`Engine.clearance` at the current tip position.
    envelope : cmmvision.collision.engine.MoveCheck or None
        :meth:`Engine.check_move` from the current position over ``braking_mm``
        along the velocity; None when the machine stands.
    safety : Safety
    braking_mm, speed_mm_s : float
    tip_may_touch : bool
        Probing: the machine moves at probing speed, so the tip touching (or
        nearing) a surface is expected.  The tip's own pairs are left out of
        the verdict while it is within ``stop_mm`` (a warning instead; the
        envelope should then be swept without the tip); every other part,
        and the tip farther away, are judged as usual.

    Returns
    -------
    PositionVerdict
        ``stop`` when touching now or when the envelope comes within
        ``stop_mm``; ``warn`` when either comes within ``clearance_mm`` (or
        the tip touches while probing).
    envelope_mm : float, optional
        The envelope was swept only this far, to the commanded end point of
        the move (shorter than ``braking_mm``); the reasons say so.
    """
    d_now = float(now.min_clearance_mm)
    if envelope is None:
        env: float | None = d_now
    else:
        e = float(envelope.min_clearance_mm)
        env = min(e, d_now) if math.isfinite(e) else None

    def verdict(status: str, reason: str, part: str | None, obj: str | None) -> PositionVerdict:
        return PositionVerdict(status, reason, part, obj, d_now, env, float(braking_mm),
                               float(speed_mm_s), cut_mm)

    cut_mm = None if envelope_mm is None or not envelope_mm < braking_mm else float(envelope_mm)
    reach = (f"the {braking_mm:.1f} mm braking distance" if cut_mm is None else
             f"the {cut_mm:.1f} mm to the commanded end point (braking distance "
             f"{braking_mm:.1f} mm)")

    contacts = list(now.contacts)
    closest = now.closest
    d_judge = d_now
    tip_note = ""
    tip_obj: str | None = None
    if tip_may_touch:
        probing = [p for p in now.pairs
                   if p.probe_part == "tip" and (p.in_contact or p.distance_mm < safety.stop_mm)]
        if probing:
            contacts = [c for c in contacts if c.probe_part != "tip"]
            tp = min(probing, key=lambda p: p.distance_mm)
            tip_obj = tp.object
            verb = "touching" if tp.in_contact else f"{tp.distance_mm:.2f} mm from"
            tip_note = f"probing: tip {verb} {tp.object} at {speed_mm_s:.1f} mm/s"
            skip_ids = {id(p) for p in probing}
            rest = [p for p in now.pairs if id(p) not in skip_ids and not p.in_contact]
            if rest:
                nearest = min(rest, key=lambda p: p.distance_mm)
                d_judge = nearest.distance_mm
                closest = nearest
            else:
                d_judge = math.inf
                closest = None
    if contacts:
        c = contacts[0]
        return verdict("stop", f"{c.probe_part} in contact with {c.object}", c.probe_part,
                       c.object)
    if envelope is not None and envelope.contact is not None:
        ct = envelope.contact
        part, obj = (ct.probe_part, ct.object) if ct is not None else (None, None)
        swept = braking_mm if cut_mm is None else cut_mm
        at = f" {ct.fraction * swept:.1f} mm ahead" if ct is not None else ""
        verb = "reaches" if ct is None or ct.touching else \
            f"comes within stop_mm {safety.stop_mm:g} of"
        return verdict(
            "stop", f"cannot stop in time: {part or 'probe'} {verb} {obj or 'an object'}{at} "
                    f"within {reach} at {speed_mm_s:.0f} mm/s "
                    f"(clearance now {d_now:.2f} mm)", part, obj)
    part, obj = (closest.probe_part, closest.object) if closest is not None else (None, None)
    if d_judge < safety.stop_mm:
        return verdict("stop", f"{part} {d_judge:.2f} mm from {obj}, below stop_mm "
                               f"{safety.stop_mm:g}", part, obj)
    worst_mm = d_judge if env is None else min(env, d_judge)
    if worst_mm < safety.clearance_mm:
        use_env = (envelope is not None and env is not None and env < d_judge
                   and envelope.closest is not None)
        if use_env:
            part, obj = envelope.closest.probe_part, envelope.closest.object
        where = f"within {reach}" if use_env else "now"
        text = (f"{part} {worst_mm:.2f} mm from {obj} {where}, below clearance_mm "
                f"{safety.clearance_mm:g}")
        return verdict("warn", f"{tip_note}; {text}" if tip_note else text,
                       part, obj)
    if tip_note:
        return verdict("warn", tip_note, "tip", tip_obj)
    if part is None:
        return verdict("clear", "clear", None, None)
    return verdict("clear", f"clear: nearest {part} {d_judge:.1f} mm from {obj}",
                   part, obj)


def monitor_worst(statuses: Iterable[str]) -> str:
    """The most severe of some monitor statuses (``'clear'`` for none)."""
    return max(statuses, key=_MONITOR_RANK.__getitem__, default="clear")
