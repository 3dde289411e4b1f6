"""One I++ DME command -> the exact path the machine sweeps, and the state after it.

:func:`plan` is the one model of what a command does to the machine.  The
path check (:mod:`cmmvision.monitor.pathcheck`) and the guard
(:mod:`cmmvision.monitor.guard`) check the steps it returns; the virtual CMM
(:mod:`cmmvision.virtualcmm.cmm`) executes them.  It is pure: no I/O, no
collision geometry, no clock.

What each command sweeps (machine coordinates, tip centre of the active tool):

* ``GoTo(X, Y, Z, Tool.A, Tool.B, Tool.C)``: axes not named (and axes locked by
  ``LockAxis``) keep their value; when the head angles change the head first
  turns about the fixed pivot to the angles it **really reaches** (the
  nearest indexed position, :meth:`~cmmvision.motion.state.Head.reach`), the
  tip swinging round (:class:`Rotation`); then one straight segment.
* ``PtMeas(X, Y, Z, IJK)`` [S 6.3.2.13]: approach ``start -> A = P + (Approach
  + r) n``; search ``A -> S = P - Search n``, to the **end of the search
  distance** (the machine stops earlier where the tip touches; where the
  search leaves the travel it stops there, 2500); retract from the contact by
  ``Retract`` along ``n`` (to ``A`` when negative).  Without ``IJK`` ``n``
  points from ``P`` to the start.  :class:`Probing` holds these points; the
  retract segment of the plan starts at the nominal contact ``C = P + r n``.
* ``AlignTool(i, j, k, alpha[, ...])``: a head rotation to the indexed
  position nearest to the stylus direction ``-(i, j, k)``; 1502 when that is
  more than ``alpha`` off.
* ``Home()``: straight up to the home height (or stay higher), then across to
  the home point (the tip below the home pivot).
* ``ChangeTool`` / ``SetTool``: by the change action (``Switch``: the new tool
  at the same pivot, a ``place`` step; ``MoveAuto`` / ``MoveMan``: a straight
  move to the check-in point, then the position is unknown); a tool whose name
  carries angles (``"T1_A90B-90"``) is at those angles: a head rotation.  A
  tool with no known geometry is unpredictable.
* ``ScanOnLine`` / ``ScanOnCircle`` [S 11.2.2, 11.2.4]: an implicit PtMeas at
  the start point (retract 0), the tip sliding along the nominal contour
  (``slide`` steps; :class:`ScanPath` gives the stations), then the final
  retract (``ScanPar.Retract``, else ``PtMeasPar.Retract``).
* ``SetCoordSystem``, ``SetCsyTransformation``, ``SetProp`` (``PtMeasPar``,
  ``ScanPar``, ``GoToPar``), ``LockAxis``: no motion, a new state.
* Every other I++ 1.4 command: no motion, the same state.

Anything else is :class:`Unpredictable` with the reason and the I++ error
number to answer with: vendor extensions and unknown names, ``AlignPart``,
``ReQualify``, scans of unknown contours, ``EnableUser`` (the operator's
moves), non-finite or absurd numbers (beyond :data:`MAX_COORD_MM`), a
direction whose norm overflows or is below :data:`MIN_NORM` (1010), a target
outside the travel (1008), head angles outside the head's range (2505), and
state the plan needs but the state does not know (``need``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Final

import numpy as np

from cmmvision.collision.probe import ProbeSpec
from cmmvision.frames import vector_angle
from cmmvision.ippdme.protocol import COMMANDS_14, Command, Name, Number, String
from cmmvision.motion.state import (
    DEFINABLE_CSY,
    SELECTABLE_CSY,
    CsyTransform,
    MachineState,
    ProbingPar,
)

__all__ = ["Segment", "Rotation", "Probing", "ScanPath", "Plan", "Unpredictable", "plan",
           "head_direction", "head_angles_from_vector", "tool_angles", "MAX_COORD_MM",
           "MIN_NORM", "MAX_NORM", "CODE_UNPREDICTABLE", "CODE_NEED_POSITION",
           "CODE_NEED_PROBING", "CODE_NEED_HOME", "PLANNED", "STATE_ONLY"]

#: Coordinates beyond this (mm) are absurd for any CMM: refused as outside the volume.
MAX_COORD_MM: Final = 1e6
#: Directions with a norm below this are zero (1010 Vector has no norm).
MIN_NORM: Final = 1e-9
#: Directions with a norm above this (or not finite) are refused (0509 Bad argument).
MAX_NORM: Final = 1e6
#: Most stations one scan may have (the virtual CMM's limit; more is 0509).
MAX_SCAN_POINTS: Final = 10000
#: Largest chord error of the polyline that stands for a scanned arc, mm.
ARC_CHORD_MM: Final = 0.01
#: Most straight pieces of a scanned arc (bounded work per command).
MAX_ARC_PIECES: Final = 720

#: Server-defined error numbers of the guard's refusals (8000-8999).
CODE_NEED_POSITION: Final = 8002
CODE_UNPREDICTABLE: Final = 8004
CODE_NEED_PROBING: Final = 8005
CODE_NEED_HOME: Final = 8006

#: Commands with a path :func:`plan` predicts.
PLANNED: Final = frozenset({"GoTo", "PtMeas", "Home", "AlignTool", "ChangeTool", "SetTool",
                            "ScanOnLine", "ScanOnCircle"})
#: Non-moving commands that change the state.
STATE_ONLY: Final = frozenset({"SetCoordSystem", "SetCsyTransformation", "SetProp",
                               "LockAxis"})

_TOOL_ANGLES = re.compile(r"A_?(-?\d+(?:\.\d+)?)_?B_?(-?\d+(?:\.\d+)?)", re.IGNORECASE)


# ------------------------------------------------------------------- results


@dataclass(frozen=True)
class Segment:
    """A straight move of the tip, machine coordinates (mm).

    ``kind``: ``'move'`` (nothing may touch), ``'search'`` (the probing search:
    the tip may touch the target surface, where the machine stops),
    ``'slide'`` (a scan: the tip slides on the surface), ``'retract'`` (from
    a contact; starts at the nominal contact), ``'place'`` (no motion: a pose,
    e.g. a new tool mounted).  ``speed_mm_s`` / ``accel_mm_s2``: the
    parameter block that drives it (``None``: not known).
    """

    start_mm: np.ndarray
    end_mm: np.ndarray
    head_deg: tuple[float, float]
    probe: ProbeSpec
    label: str
    kind: str = "move"
    speed_mm_s: float | None = None
    accel_mm_s2: float | None = None

    @property
    def length_mm(self) -> float:
        d = self.end_mm - self.start_mm
        return math.hypot(float(d[0]), float(d[1]), float(d[2]))


@dataclass(frozen=True)
class Rotation:
    """A head rotation about the fixed pivot, angles interpolated linearly (A, B, deg)."""

    pivot_mm: np.ndarray
    start_deg: tuple[float, float]
    end_deg: tuple[float, float]
    probe: ProbeSpec
    label: str = "head rotation"

    @property
    def start_mm(self) -> np.ndarray:
        """Tip before the rotation."""
        return self.pivot_mm - self.probe.total_length_mm * head_direction(self.start_deg)

    @property
    def end_mm(self) -> np.ndarray:
        """Tip after the rotation."""
        return self.pivot_mm - self.probe.total_length_mm * head_direction(self.end_deg)

    @property
    def head_deg(self) -> tuple[float, float]:
        return self.end_deg


Step = Segment | Rotation


@dataclass(frozen=True)
class Probing:
    """The points of one probing (``PtMeas``, or a scan's implicit PtMeas), machine mm.

    ``point_mm`` P (nominal surface point), ``normal`` n (unit, out of the
    material), ``approach_mm`` A, ``contact_mm`` C = P + r n (the tip centre
    touching at P), ``search_end_mm`` S = P - Search n, ``stop_mm`` where the
    search stops without a contact (S, or where it leaves the travel:
    ``clipped``), ``retract`` the retract distance (< 0: back to A).
    """

    point_mm: np.ndarray
    normal: np.ndarray
    approach_mm: np.ndarray
    contact_mm: np.ndarray
    search_end_mm: np.ndarray
    stop_mm: np.ndarray
    clipped: bool
    retract: float

    def retract_from(self, contact_mm: np.ndarray) -> np.ndarray:
        """Where the retract from a contact (tip centre) ends."""
        if self.retract >= 0:
            return np.asarray(contact_mm, dtype=np.float64) + self.retract * self.normal
        return self.approach_mm.copy()


@dataclass(frozen=True)
class ScanPath:
    """The stations of a scan: nominal surface points and normals (machine, (N, 3))."""

    stations_mm: np.ndarray
    normals: np.ndarray
    retract: float
    approach: float
    search: float


@dataclass(frozen=True)
class Plan:
    """The motion of one command: steps in order, and the state after it.

    ``after`` assumes the nominal outcome (a PtMeas touching at ``P``); the
    executor and the guard correct it from the real contact.  ``probing`` /
    ``scan`` describe probing commands; ``moves`` is whether anything moves.
    """

    command: str
    steps: tuple[Step, ...]
    after: MachineState
    probing: Probing | None = None
    scan: ScanPath | None = None

    def __bool__(self) -> bool:
        return True

    @property
    def moves(self) -> bool:
        return bool(self.steps)

    @property
    def start_mm(self) -> np.ndarray | None:
        return self.steps[0].start_mm if self.steps else None

    @property
    def end_mm(self) -> np.ndarray | None:
        return None if self.after.tip_mm is None else np.array(self.after.tip_mm)


@dataclass(frozen=True)
class Unpredictable:
    """Why a command's path cannot be predicted (falsy).

    Parameters
    ----------
    command : str
    reason : str
    code : int
        The I++ error number to answer with (a table code when the CMM would
        refuse the command itself, e.g. 1010, 1008, 2505, 0509; else 80xx).
    need : str or None
        State that is missing and could be asked of the CMM: ``'position'``,
        ``'probing'``, ``'home'``, ``'csy'``, ``'tool'``, ``'change-action'``.
    attempt : tuple of Segment
        The path that was refused (a target outside the travel), for reports.
    travel : bool
        The refusal is the machine's travel (or an absurd coordinate).
    malformed : bool
        The command itself is malformed (argument count or kind): bad input to
        an offline check, rather than a verdict.
    """

    command: str
    reason: str
    code: int = CODE_UNPREDICTABLE
    need: str | None = None
    attempt: tuple[Segment, ...] = ()
    travel: bool = False
    malformed: bool = False

    def __bool__(self) -> bool:
        return False


class _Stop(Exception):
    def __init__(self, result: Unpredictable) -> None:
        self.result = result


# ------------------------------------------------------------------ helpers


def head_direction(head_deg: tuple[float, float] | np.ndarray) -> np.ndarray:
    """``u = Rz(B) Rx(A) (0, 0, 1) = (sin A sin B, -sin A cos B, cos A)``, shape (3,).

    The same vector as :func:`cmmvision.collision.probe.head_direction`, in
    plain floats (a plan computes several per command).
    """
    a, b = math.radians(float(head_deg[0])), math.radians(float(head_deg[1]))
    sa = math.sin(a)
    return np.array([sa * math.sin(b), -sa * math.cos(b), math.cos(a)])


def head_angles_from_vector(u: np.ndarray, b_keep_deg: float = 0.0) -> tuple[float, float]:
    """Head angles ``(A, B)`` whose tip-to-body direction is the unit vector ``u``
    (B is ``b_keep_deg`` for a vertical stylus, where it is rounding noise)."""
    a = math.degrees(math.atan2(math.hypot(float(u[0]), float(u[1])), float(u[2])))
    b = math.degrees(math.atan2(float(u[0]), float(-u[1]))) if a > 1e-6 else b_keep_deg
    return a, b


def tool_angles(name: str) -> tuple[float, float] | None:
    """Head angles (A, B) encoded in a tool name such as ``"A90B-90"``, or None."""
    m = _TOOL_ANGLES.search(name)
    if m is None:
        return None
    return float(m.group(1)), float(m.group(2))


def _stop(cmd: Command, reason: str, code: int = CODE_UNPREDICTABLE, *,
          need: str | None = None, attempt: tuple[Segment, ...] = (),
          travel: bool = False, malformed: bool | None = None) -> _Stop:
    return _Stop(Unpredictable(cmd.name, reason, code, need, attempt, travel,
                               code == 502 if malformed is None else malformed))


def _coord(cmd: Command, a: Name) -> float:
    """The single number of ``X(10)``-like items; 0509 unless finite and not absurd,
    1008 beyond :data:`MAX_COORD_MM`."""
    try:
        v = a.value()
    except ValueError:
        raise _stop(cmd, f"{a.path} needs one number", 509, malformed=True) from None
    if not math.isfinite(v):
        raise _stop(cmd, f"{a.path}({v}) is not a finite number", 509)
    if abs(v) > MAX_COORD_MM:
        raise _stop(cmd, f"{a.path}({v:g}) is outside any machine's volume", 1008,
                    travel=True)
    return v


def _numbers(cmd: Command) -> list[float]:
    out: list[float] = []
    for a in cmd.args:
        if not isinstance(a, Number):
            raise _stop(cmd, f"{cmd.name} takes numbers only", 509, malformed=True)
        v = a.value
        if not math.isfinite(v):
            raise _stop(cmd, f"{cmd.name}: {v} is not a finite number", 509)
        out.append(v)
    return out


def _direction(cmd: Command, v: np.ndarray | list[float], what: str = "direction"
               ) -> np.ndarray:
    """``v / |v|``: 0509 for a non-finite or overflowing norm (> MAX_NORM), 1010 below
    MIN_NORM."""
    x, y, z = (float(c) for c in v)
    if not all(map(math.isfinite, (x, y, z))):
        raise _stop(cmd, f"the {what} ({x}, {y}, {z}) is not finite", 509)
    n = math.hypot(x, y, z)
    if not math.isfinite(n) or n > MAX_NORM:
        raise _stop(cmd, f"the {what} ({x:g}, {y:g}, {z:g}) has an absurd norm", 509)
    if n < MIN_NORM:
        raise _stop(cmd, f"the {what} ({x:g}, {y:g}, {z:g}) has no norm", 1010)
    return np.array([x / n, y / n, z / n])


def _transform(state: MachineState, cmd: Command) -> CsyTransform:
    tf = state.transform()
    if tf is None:
        what = "the active coordinate system" if state.csy is None else \
            f"the transformation of {state.csy}"
        raise _stop(cmd, f"{what} is not known", need="csy")
    return tf


def _start(state: MachineState, cmd: Command) -> np.ndarray:
    if state.tip_mm is None:
        raise _stop(cmd, f"{cmd.name}: the position is not known", CODE_NEED_POSITION,
                    need="position")
    return np.array(state.tip_mm)


def _probe(state: MachineState, cmd: Command) -> ProbeSpec:
    if state.probe is None:
        raise _stop(cmd, f"{cmd.name}: the geometry of the active tool "
                         f"{state.tool or '(unknown)'} is not known", need="tool")
    return state.probe


def _check_travel(state: MachineState, cmd: Command, tip: np.ndarray,
                  head_deg: tuple[float, float], probe: ProbeSpec,
                  attempt: tuple[Segment, ...] = ()) -> None:
    """1008 for a tip whose bounded point (pivot or tip) is outside the travel."""
    x, y, z = tip.tolist()
    if not (abs(x) <= MAX_COORD_MM and abs(y) <= MAX_COORD_MM and abs(z) <= MAX_COORD_MM):
        raise _stop(cmd, f"{cmd.name}: target outside any machine's volume", 1008,
                    attempt=attempt, travel=True)
    tr = state.travel
    if tr is None:
        return
    p = tr.point(tip, probe.total_length_mm * head_direction(head_deg))
    if not tr.contains(p):
        raise _stop(cmd, f"{cmd.name}: target outside the machine's travel "
                         f"({tr.of} at {_fmt(p)})", 1008, attempt=attempt, travel=True)


def _fmt(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{float(v):.6g}" for v in p) + ")"


def _reach(state: MachineState, cmd: Command, a: float, b: float) -> tuple[float, float]:
    if not (math.isfinite(a) and math.isfinite(b)):
        raise _stop(cmd, "head angles must be finite", 509)
    if not state.head.in_range(a, b):
        raise _stop(cmd, f"head angles ({a:g}, {b:g}) outside the head's range", 2505)
    return state.head.reach(a, b)


def _items(cmd: Command) -> dict[str, Name]:
    """Named arguments; 0509 for a repeated one or one that is not a name."""
    out: dict[str, Name] = {}
    for a in cmd.args:
        if not isinstance(a, Name) or a.path in out:
            raise _stop(cmd, f"{cmd.name}: bad or repeated argument", 509, malformed=True)
        out[a.path] = a
    return out


def _rotation(state: MachineState, probe: ProbeSpec, tip: np.ndarray,
              ab0: tuple[float, float], ab1: tuple[float, float], label: str
              ) -> tuple[Rotation, np.ndarray]:
    pivot = tip + probe.total_length_mm * head_direction(ab0)
    rot = Rotation(pivot, ab0, ab1, probe, label)
    return rot, pivot - probe.total_length_mm * head_direction(ab1)


# ---------------------------------------------------------------- planners


def _goto(state: MachineState, cmd: Command, tools: Mapping[str, ProbeSpec] | None) -> Plan:
    items = _items(cmd)
    if not items:
        raise _stop(cmd, "GoTo needs at least one axis", 502)
    named: dict[int, float] = {}
    ab = list(state.head_deg)
    for path, a in items.items():
        if path in ("X", "Y", "Z"):
            v = _coord(cmd, a)
            if path not in state.locked_axes:  # locked axes silently stay [S 13.4]
                named["XYZ".index(path)] = v
        elif path in ("Tool.A", "Tool.B"):
            ab["AB".index(path[-1])] = _coord(cmd, a)
        elif path == "Tool.C":
            _coord(cmd, a)  # turns the stylus about its own axis: no geometric effect
        elif path == "R":
            if _coord(cmd, a) != 0.0:
                raise _stop(cmd, "GoTo(R(...)): no rotary table", 1002)
        else:
            raise _stop(cmd, f"GoTo: unknown axis {path}", 509, malformed=True)
    probe = _probe(state, cmd)
    start = _start(state, cmd)
    tf = _transform(state, cmd)
    ab0 = state.head_deg
    ab1 = _reach(state, cmd, ab[0], ab[1]) if (ab[0], ab[1]) != ab0 else ab0
    steps: list[Step] = []
    tip = start
    if ab1 != ab0:
        rot, tip = _rotation(state, probe, start, ab0, ab1, "GoTo: head rotation")
        steps.append(rot)
        _check_travel(state, cmd, tip, ab1, probe)
    if named:
        target_a = tip.copy() if tf.is_identity else tf.from_machine(tip)
        for k, v in named.items():
            target_a[k] = v
        target = target_a if tf.is_identity else tf.to_machine(target_a)
    else:
        target = tip
    seg = Segment(tip, target, ab1, probe, "GoTo", "move", state.gotopar.speed_mm_s,
                  state.gotopar.accel_mm_s2)
    _check_travel(state, cmd, target, ab1, probe, (seg,))
    if not steps or not np.array_equal(tip, target):
        steps.append(seg)
    x, y, z = target.tolist()
    return Plan(cmd.name, tuple(steps), replace(state, tip_mm=(x, y, z), head_deg=ab1))


def _ptmeas_args(state: MachineState, cmd: Command) -> tuple[np.ndarray, np.ndarray | None]:
    items = _items(cmd)
    given: dict[int, float] = {}
    ijk = None
    for path, a in items.items():
        if path in ("X", "Y", "Z"):
            given["XYZ".index(path)] = _coord(cmd, a)
        elif path == "IJK":
            try:
                nums = a.numbers()
            except ValueError:
                raise _stop(cmd, "IJK needs 3 numbers", 509, malformed=True) from None
            if len(nums) != 3:
                raise _stop(cmd, "IJK needs 3 numbers", 502)
            ijk = nums
        else:
            raise _stop(cmd, f"PtMeas: unknown argument {path}", 509, malformed=True)
    if not given:
        raise _stop(cmd, "PtMeas needs at least one of X, Y, Z", 502)
    tf = _transform(state, cmd)
    ijk_m = None if ijk is None else tf.direction_to_machine(_direction(cmd, list(ijk), "IJK"))
    if len(given) < 3 or ijk is None:
        cur = state.tip_active_mm()
        if cur is None:
            raise _stop(cmd, "PtMeas: the position is not known", CODE_NEED_POSITION,
                        need="position")
    else:
        cur = np.zeros(3)
    p = cur.copy()
    for k, v in given.items():
        p[k] = v
    return tf.to_machine(p), ijk_m


def _probing(state: MachineState, cmd: Command, start: np.ndarray, point: np.ndarray,
             normal: np.ndarray | None, probe: ProbeSpec, par: ProbingPar,
             retract: float) -> Probing:
    if not par.known:
        raise _stop(cmd, "the active tool's probing distances are not known",
                    CODE_NEED_PROBING, need="probing")
    assert par.approach_mm is not None and par.search_mm is not None
    n = _direction(cmd, start - point if normal is None else normal,
                   "approach direction")
    r = probe.tip_radius_mm
    a_pt = point + (par.approach_mm + r) * n
    contact = point + r * n
    s_pt = point - par.search_mm * n
    stop = s_pt
    clipped = False
    tr = state.travel
    if tr is not None:
        off = probe.total_length_mm * head_direction(state.head_deg)
        f = tr.exit_fraction(tr.point(a_pt, off), tr.point(s_pt, off))
        if f < 1.0:
            stop, clipped = a_pt + f * (s_pt - a_pt), True
    return Probing(point, n, a_pt, contact, s_pt, stop, clipped, float(retract))


def _ptmeas(state: MachineState, cmd: Command, tools: Mapping[str, ProbeSpec] | None) -> Plan:
    point, ijk = _ptmeas_args(state, cmd)
    probe = _probe(state, cmd)
    start = _start(state, cmd)
    par = state.ptmeas
    pr = _probing(state, cmd, start, point, ijk, probe, par,
                  par.retract_mm if par.retract_mm is not None else 0.0)
    ab = state.head_deg
    g = state.gotopar
    approach = Segment(start, pr.approach_mm, ab, probe, "PtMeas approach", "move",
                       g.speed_mm_s, g.accel_mm_s2)
    _check_travel(state, cmd, pr.approach_mm, ab, probe, (approach,))
    back = pr.retract_from(pr.contact_mm)
    steps = (approach,
             Segment(pr.approach_mm, pr.stop_mm, ab, probe, "PtMeas search", "search",
                     par.speed_mm_s, par.accel_mm_s2),
             Segment(pr.contact_mm, back, ab, probe, "PtMeas retract", "retract",
                     g.speed_mm_s, g.accel_mm_s2))
    return Plan(cmd.name, steps, replace(state, tip_mm=tuple(back)), probing=pr)


def _home(state: MachineState, cmd: Command, tools: Mapping[str, ProbeSpec] | None) -> Plan:
    if cmd.args:
        raise _stop(cmd, "Home takes no arguments", 502)
    if state.home_pivot_mm is None:
        raise _stop(cmd, "Home: the home position is not known (no machine model in the "
                         "scene and no home given)", CODE_NEED_HOME, need="home")
    probe = _probe(state, cmd)
    start = _start(state, cmd)
    ab = state.head_deg
    home_tip = np.array(state.home_pivot_mm) - probe.total_length_mm * head_direction(ab)
    up = np.array([start[0], start[1], max(float(start[2]), float(home_tip[2]))])
    g = state.gotopar
    steps = []
    if not np.array_equal(up, start):
        steps.append(Segment(start, up, ab, probe, "Home: Z up", "move", g.speed_mm_s,
                             g.accel_mm_s2))
    steps.append(Segment(up, home_tip, ab, probe, "Home: to the home point", "move",
                         g.speed_mm_s, g.accel_mm_s2))
    return Plan(cmd.name, tuple(steps), replace(state, tip_mm=tuple(home_tip)))


def _align_tool(state: MachineState, cmd: Command,
                tools: Mapping[str, ProbeSpec] | None) -> Plan:
    nums = _numbers(cmd)
    if len(nums) not in (4, 8):
        raise _stop(cmd, "AlignTool needs 4 or 8 numbers", 502)
    vecs = [nums[0:3]] + ([nums[3:6]] if len(nums) == 8 else [])
    units = [_direction(cmd, v, "AlignTool vector") for v in vecs]
    for v in vecs:  # NIST: the vectors must be unit vectors
        if abs(math.hypot(*v) - 1.0) > 1e-6:
            raise _stop(cmd, "AlignTool vectors must be unit vectors", 502)
    alpha = nums[3] if len(nums) == 4 else nums[6]
    tf = _transform(state, cmd)
    probe = _probe(state, cmd)
    start = _start(state, cmd)
    u = tf.direction_to_machine(units[0])
    a, b = head_angles_from_vector(u, state.head_deg[1])
    ab1 = state.head.reach(a, b)
    reached = head_direction(ab1)
    if alpha > 0 and math.degrees(vector_angle(reached, u)) > alpha:
        raise _stop(cmd, f"AlignTool: the head cannot reach within {alpha:g} deg of the "
                         "direction", 1502)
    steps: list[Step] = []
    tip = start
    if ab1 != state.head_deg:
        rot, tip = _rotation(state, probe, start, state.head_deg, ab1, "AlignTool")
        steps.append(rot)
        _check_travel(state, cmd, tip, ab1, probe)
    return Plan(cmd.name, tuple(steps), replace(state, tip_mm=tuple(tip), head_deg=ab1))


def _tool(state: MachineState, cmd: Command, tools: Mapping[str, ProbeSpec] | None) -> Plan:
    a = cmd.args[0] if len(cmd.args) == 1 else None
    if not isinstance(a, String):
        raise _stop(cmd, f"{cmd.name} needs one tool name", 509, malformed=True)
    name = a.value
    if tools is None:
        new_probe = state.probe  # one geometry for every tool
    else:
        new_probe = tools.get(name)
        if new_probe is None:
            raise _stop(cmd, f"{cmd.name}: tool {name!r} has no known geometry (declare it "
                             "in the scene's [[tool]] or with --tool)", need="tool")
    if new_probe is None:
        raise _stop(cmd, f"{cmd.name}: the geometry of tool {name!r} is not known",
                    need="tool")
    ptmeas = state.tool_defaults if state.tool_defaults is not None else ProbingPar()
    after = replace(state, tool=name, probe=new_probe, ptmeas=ptmeas, scan=ProbingPar())
    angles = tool_angles(name)
    if cmd.name == "SetTool":
        action: tuple[str, tuple[float, float, float] | None] | None = ("Switch", None)
    else:
        action = state.change_action(name)
        if action is None:
            raise _stop(cmd, f"ChangeTool: how the change to {name!r} moves the machine is "
                             "not known", need="change-action")
    assert action is not None
    kind, point = action
    if state.tip_mm is None and kind != "MoveMan":
        if angles is None and kind == "Switch" and state.probe is not None and \
                new_probe.total_length_mm == state.probe.total_length_mm:
            return Plan(cmd.name, (), after)  # nothing moves and the tip stays unknown
        _start(state, cmd)
    old = state.probe
    if kind in ("MoveAuto", "MoveMan"):
        if point is None or old is None:
            raise _stop(cmd, f"ChangeTool: a {kind} change without a check-in point")
        start = _start(state, cmd)
        seg = Segment(start, np.array(point), state.head_deg, old,
                      f"ChangeTool to {name}: to the check-in point", "move",
                      state.gotopar.speed_mm_s, state.gotopar.accel_mm_s2)
        _check_travel(state, cmd, seg.end_mm, state.head_deg, old, (seg,))
        return Plan(cmd.name, (seg,), replace(after, tip_mm=None))
    if kind not in ("Switch", "Rotate"):
        raise _stop(cmd, f"ChangeTool: a {kind!r} change cannot be predicted")
    if old is None and cmd.name == "SetTool" and angles is None:
        # which tool was mounted is not known (so neither is the pivot): SetTool moves
        # no axis; the new tool's tip is somewhere unknown until a position is read
        return Plan(cmd.name, (), replace(after, tip_mm=None))
    if old is None:
        raise _stop(cmd, f"{cmd.name}: the geometry of the active tool is not known",
                    need="tool")
    start = _start(state, cmd)
    if new_probe.total_length_mm == old.total_length_mm:
        tip = start.copy()  # exact: through the pivot and back rounds (a 'place' of no change)
    else:
        pivot = start + old.total_length_mm * head_direction(state.head_deg)
        tip = pivot - new_probe.total_length_mm * head_direction(state.head_deg)
    steps: list[Step] = []
    if new_probe != old or not np.array_equal(tip, start):
        steps.append(Segment(tip, tip, state.head_deg, new_probe,
                             f"{cmd.name}: {name} mounted", "place"))
    ab1 = state.head_deg
    if angles is not None:
        ab1 = _reach(state, cmd, *angles)
        if ab1 != state.head_deg:
            rot, tip = _rotation(state, new_probe, tip, state.head_deg, ab1,
                                 f"{cmd.name}: head to {name}")
            steps.append(rot)
    _check_travel(state, cmd, tip, ab1, new_probe)
    return Plan(cmd.name, tuple(steps), replace(after, tip_mm=tuple(tip), head_deg=ab1))


def _scan_par(state: MachineState, cmd: Command) -> tuple[ProbingPar, float]:
    par = state.ptmeas
    if not par.known:
        raise _stop(cmd, "the active tool's probing distances are not known",
                    CODE_NEED_PROBING, need="probing")
    assert par.retract_mm is not None
    retract = state.scan.retract_mm if state.scan.retract_mm is not None else par.retract_mm
    return par, retract


def _scan_on_line(state: MachineState, cmd: Command,
                  tools: Mapping[str, ProbeSpec] | None) -> Plan:
    nums = _numbers(cmd)
    if len(nums) != 10:
        raise _stop(cmd, "ScanOnLine needs 10 numbers", 502)
    if any(abs(v) > MAX_COORD_MM for v in nums[0:6]):
        raise _stop(cmd, "ScanOnLine: a point outside any machine's volume", 1008,
                    travel=True)
    tf = _transform(state, cmd)
    s_p, e_p = np.array(nums[0:3]), np.array(nums[3:6])
    n_p = _direction(cmd, nums[6:9], "scan normal")
    step = nums[9]
    along = e_p - s_p
    length = float(np.linalg.norm(along))
    if not step > 0 or length / step > MAX_SCAN_POINTS:
        raise _stop(cmd, "ScanOnLine: bad step width", 509)
    count = int(math.floor(length / step + 1e-9)) + 1
    stations = [s_p + min(k * step, length) / length * along if length > 0 else s_p
                for k in range(count)]
    if length > 0 and np.linalg.norm(stations[-1] - e_p) > 1e-9:
        stations.append(e_p)
    pts = np.array([tf.to_machine(q) for q in stations])
    n = tf.direction_to_machine(n_p)
    return _scan(state, cmd, pts, np.tile(n, (len(pts), 1)), dense=None)


def _scan_on_circle(state: MachineState, cmd: Command,
                    tools: Mapping[str, ProbeSpec] | None) -> Plan:
    nums = _numbers(cmd)
    if len(nums) != 12:
        raise _stop(cmd, "ScanOnCircle needs 12 numbers", 502)
    if any(abs(v) > MAX_COORD_MM for v in nums[0:6]):
        raise _stop(cmd, "ScanOnCircle: a point outside any machine's volume", 1008,
                    travel=True)
    tf = _transform(state, cmd)
    c_p, s_p = np.array(nums[0:3]), np.array(nums[3:6])
    axis = _direction(cmd, nums[6:9], "scan axis")
    delta, sfa, step = nums[9], nums[10], nums[11]
    radial = (s_p - c_p) - ((s_p - c_p) @ axis) * axis
    radius = float(np.linalg.norm(radial))
    if radius < 1e-9 or not step > 0 or abs(delta) > 3600.0:
        raise _stop(cmd, "ScanOnCircle: bad radius, step width or angle", 509)
    arc = radius * math.radians(abs(delta))
    if arc / step > MAX_SCAN_POINTS:
        raise _stop(cmd, "ScanOnCircle: too many points", 509)
    angles = [math.copysign(min(k * step, arc) / radius, delta)
              for k in range(int(math.floor(arc / step + 1e-9)) + 1)]
    if arc > 0 and abs(abs(angles[-1]) - math.radians(abs(delta))) > 1e-12:
        angles.append(math.radians(delta))
    foot = s_p - radial
    e1 = radial / radius
    e2 = np.cross(axis, e1)
    c_sfa, s_sfa = math.cos(math.radians(sfa)), math.sin(math.radians(sfa))

    def at(t: float) -> tuple[np.ndarray, np.ndarray]:
        e_r = math.cos(t) * e1 + math.sin(t) * e2
        return foot + radius * e_r, c_sfa * e_r + s_sfa * axis

    st = [at(t) for t in angles]
    pts = np.array([tf.to_machine(p) for p, _ in st])
    nrm = np.array([tf.direction_to_machine(v) for _, v in st])
    # the contour between stations, as a polyline within ARC_CHORD_MM of the arc
    span = math.radians(delta)
    r_tip = radius + (_probe(state, cmd).tip_radius_mm * c_sfa)
    max_step = 2.0 * math.acos(max(-1.0, 1.0 - ARC_CHORD_MM / max(abs(r_tip), 1e-9)))
    k = min(MAX_ARC_PIECES, max(1, int(math.ceil(abs(span) / max(max_step, 1e-6)))))
    dense = [at(span * i / k) for i in range(k + 1)]
    dpts = np.array([tf.to_machine(p) for p, _ in dense])
    dn = np.array([tf.direction_to_machine(v) for _, v in dense])
    return _scan(state, cmd, pts, nrm, dense=(dpts, dn))


def _scan(state: MachineState, cmd: Command, pts: np.ndarray, normals: np.ndarray,
          dense: tuple[np.ndarray, np.ndarray] | None) -> Plan:
    probe = _probe(state, cmd)
    start = _start(state, cmd)
    par, retract = _scan_par(state, cmd)
    assert par.approach_mm is not None and par.search_mm is not None
    n0 = _direction(cmd, normals[0], "scan normal")
    pr = _probing(state, cmd, start, pts[0], n0, probe, par, 0.0)
    ab = state.head_deg
    g = state.gotopar
    r = probe.tip_radius_mm
    approach = Segment(start, pr.approach_mm, ab, probe, f"{cmd.name} approach", "move",
                       g.speed_mm_s, g.accel_mm_s2)
    _check_travel(state, cmd, pr.approach_mm, ab, probe, (approach,))
    steps: list[Step] = [
        approach,
        Segment(pr.approach_mm, pr.stop_mm, ab, probe, f"{cmd.name} search", "search",
                par.speed_mm_s, par.accel_mm_s2)]
    cp, cn = dense if dense is not None else (pts, normals)
    centres = cp + r * cn
    prev = pr.contact_mm
    for c in centres[1:]:
        _check_travel(state, cmd, c, ab, probe)
        steps.append(Segment(prev, c, ab, probe, f"{cmd.name} scan", "slide",
                             par.speed_mm_s, par.accel_mm_s2))
        prev = c
    n_last = normals[-1]
    back = prev + retract * n_last if retract >= 0 else \
        pts[-1] + (par.approach_mm + r) * n_last
    steps.append(Segment(prev, back, ab, probe, f"{cmd.name} retract", "retract",
                         g.speed_mm_s, g.accel_mm_s2))
    scan = ScanPath(pts, normals, retract, par.approach_mm, par.search_mm)
    return Plan(cmd.name, tuple(steps), replace(state, tip_mm=tuple(back)), probing=pr,
                scan=scan)


# --------------------------------------------------------- state commands


def _set_coord_system(state: MachineState, cmd: Command,
                      tools: Mapping[str, ProbeSpec] | None) -> Plan:
    a = cmd.args[0] if len(cmd.args) == 1 else None
    if not isinstance(a, Name) or a.args is not None or a.path not in SELECTABLE_CSY:
        raise _stop(cmd, "SetCoordSystem needs MachineCsy, MoveableMachineCsy, "
                         "MultipleArmCsy or PartCsy", 509, malformed=True)
    return Plan(cmd.name, (), replace(state, csy=a.path))


def _set_csy_transformation(state: MachineState, cmd: Command,
                            tools: Mapping[str, ProbeSpec] | None) -> Plan:
    a = cmd.args
    if len(a) != 7 or not isinstance(a[0], Name) or a[0].path not in DEFINABLE_CSY:
        raise _stop(cmd, "SetCsyTransformation(csy, X0, Y0, Z0, Theta, Psi, Phi)", 509,
                    malformed=True)
    vals = []
    for v in a[1:]:
        if not isinstance(v, Number) or not math.isfinite(v.value):
            raise _stop(cmd, "SetCsyTransformation takes finite numbers", 509)
        vals.append(v.value)
    if any(abs(v) > MAX_COORD_MM for v in vals[:3]):
        raise _stop(cmd, "SetCsyTransformation: an origin outside any machine's volume", 509)
    if not 0.0 <= vals[3] <= 180.0:
        raise _stop(cmd, "SetCsyTransformation: theta outside 0..180", 1007)
    tf = CsyTransform((vals[0], vals[1], vals[2]), vals[3], vals[4] % 360.0, vals[5] % 360.0)
    return Plan(cmd.name, (), state.with_transform(a[0].path, tf))


_BLOCKS: Final = ("PtMeasPar", "ScanPar")


def _set_prop(state: MachineState, cmd: Command,
              tools: Mapping[str, ProbeSpec] | None) -> Plan:
    """SetProp(Tool.PtMeasPar.X(v), ...): the values asked for (a server clamps a value
    outside Min..Max and warns, 0504: the follower of the replies corrects it)."""
    after = state
    for a in cmd.args:
        if not isinstance(a, Name) or not a.args:
            continue
        key = a.path.split(".")
        if key[-1] == "Act":
            key = key[:-1]
        if len(key) != 3 or key[0] != "Tool":
            continue
        try:
            v = a.value()
        except ValueError:
            raise _stop(cmd, f"SetProp: {a.path} needs one number", 509, malformed=True) from None
        if not math.isfinite(v) or abs(v) > MAX_COORD_MM:
            raise _stop(cmd, f"SetProp: {a.path}({v:g}) is not a usable number", 509)
        block, name = key[1], key[2]
        if block in _BLOCKS and name in ("Approach", "Search", "Retract", "Speed", "Accel"):
            if block == "PtMeasPar":
                after = replace(after, ptmeas=after.ptmeas.with_value(name, v))
            else:
                after = replace(after, scan=after.scan.with_value(name, v))
        elif block == "GoToPar" and name in ("Speed", "Accel"):
            g = after.gotopar
            after = replace(after, gotopar=replace(
                g, **{"speed_mm_s" if name == "Speed" else "accel_mm_s2": v}))
    return Plan(cmd.name, (), after)


def _lock_axis(state: MachineState, cmd: Command,
               tools: Mapping[str, ProbeSpec] | None) -> Plan:
    names = []
    for a in cmd.args:
        if not isinstance(a, Name) or a.args or a.path not in ("X", "Y", "Z", "R", "C", "Phi"):
            raise _stop(cmd, "LockAxis takes axis names", 509, malformed=True)
        names.append(a.path)
    return Plan(cmd.name, (), replace(state, locked_axes=frozenset(names)))


_Planner = Callable[[MachineState, Command, "Mapping[str, ProbeSpec] | None"], Plan]
_PLANNERS: Final[dict[str, _Planner]] = {
    "GoTo": _goto, "PtMeas": _ptmeas, "Home": _home, "AlignTool": _align_tool,
    "ChangeTool": _tool, "SetTool": _tool, "ScanOnLine": _scan_on_line,
    "ScanOnCircle": _scan_on_circle, "SetCoordSystem": _set_coord_system,
    "SetCsyTransformation": _set_csy_transformation, "SetProp": _set_prop,
    "LockAxis": _lock_axis,
}

#: I++ 1.4 commands whose path cannot be predicted (they move, or hand motion over).
_UNPREDICTABLE_14: Final = frozenset({
    "ReQualify", "ScanInCylEndIsPlane", "ScanInCylEndIsSphere", "ScanInPlaneEndIsCyl",
    "ScanInPlaneEndIsPlane", "ScanInPlaneEndIsSphere", "AlignPart", "CenterPart",
    "TiltPart", "TiltCenterPart", "EnableUser",
})


def plan(state: MachineState, command: Command, *,
         tools: Mapping[str, ProbeSpec] | None = None) -> Plan | Unpredictable:
    """What ``command`` does to a machine in ``state`` (see the module docstring).

    Parameters
    ----------
    state : MachineState
    command : Command
        One parsed I++ DME command.
    tools : mapping of str to ProbeSpec, optional
        The geometry of each tool that may be mounted
        (:func:`~cmmvision.motion.state.tools_table`); a change to a tool not
        in it is unpredictable.  None: every tool has the active tool's geometry.

    Returns
    -------
    Plan or Unpredictable
        A plan (truthy) with the steps swept, in order, and the state after;
        or why the path cannot be predicted (falsy), with the error number to
        answer with.
    """
    name = command.name
    fn = _PLANNERS.get(name)
    if fn is None:
        if name in COMMANDS_14 and name not in _UNPREDICTABLE_14:
            return Plan(name, (), state)
        if name in _UNPREDICTABLE_14:
            why = "the operator's moves cannot be seen in advance" if name == "EnableUser" \
                else "its path cannot be predicted"
        else:
            why = "an unknown command (or a vendor extension): whether and how it moves " \
                  "the machine is not known"
        return Unpredictable(name, f"{name}: {why}")
    try:
        return fn(state, command, tools)
    except _Stop as stop:
        return stop.result

