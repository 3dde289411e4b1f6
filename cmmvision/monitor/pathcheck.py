"""The offline path check: an I++ DME program checked move by move against a scene.

:func:`check_program` walks the parsed program (:mod:`cmmvision.ippdme.program`)
with the machine state a CMM would have (tip position, head angles,
``Tool.PtMeasPar`` values) and asks the collision engine about every command
that moves:

* ``GoTo(X(), Y(), Z(), Tool.A(), Tool.B())``: axes not named keep their
  value; when the head angles change the head turns first about the fixed
  pivot (the tip swings round, checked by :meth:`Engine.check_rotation`), then
  the tip moves in a straight line (:meth:`Engine.check_move`), as the
  virtual CMM does;
* ``PtMeas(X(), Y(), Z(), IJK())``: approach, search and retract
  (:meth:`Engine.check_ptmeas`); without ``IJK`` the direction is from the
  nominal point toward the position before the command;
* ``Home()``: straight up to the home height, then across to home (the
  machine file's ``home_mm`` is the pivot at Home);
* ``SetTool("...")`` / ``ChangeTool("...")``: a tool name carrying angles, as
  in ``"A90B-90"`` or ``"T1_A45_B90"``, indexes the head (a rotation about the
  pivot, checked and reported as a moving command); other names change nothing;
* ``SetProp(Tool.PtMeasPar.Approach(..), .Search(..), .Retract(..))`` sets the
  probing distances (defaults 3, 5, 3 mm as the virtual CMM's);
  ``Tool.GoToPar.Speed`` and other properties are recorded and passed over;
* every other command passes through as non-moving.

A move whose head pivot leaves the machine's travel is a collision (the
machine refuses it) with ``"reason": "outside the machine's travel"``.
The records are the JSON lines of FORMATS.md section 6; optional extra keys:
``reason``, ``segment`` (PtMeas: ``approach`` / ``search`` / ``retract``),
``touch_mm`` and ``target`` (PtMeas), ``head_angles_deg`` (when not [0, 0]).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cmmvision.collision.engine import Closest, Contact, Engine, MoveCheck
from cmmvision.exceptions import InputError
from cmmvision.ippdme.program import ProgramStep
from cmmvision.ippdme.protocol import Name, String
from cmmvision.monitor import policy

DEFAULT_PTMEAS = {"Approach": 3.0, "Search": 5.0, "Retract": 3.0}
_TOOL_ANGLES = re.compile(r"A_?(-?\d+(?:\.\d+)?)_?B_?(-?\d+(?:\.\d+)?)", re.IGNORECASE)
_TAG = re.compile(r"^\s*[0-9E][0-9]{4} ")


@dataclass(frozen=True)
class PathMove:
    """One checked moving command (a row of FORMATS.md section 6)."""

    line: int
    command: str
    from_mm: np.ndarray
    to_mm: np.ndarray
    status: str
    min_clearance_mm: float
    closest: Closest | None = None
    contact: Contact | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The JSON object of FORMATS.md section 6."""
        out: dict[str, Any] = {"line": self.line, "command": self.command,
                               "from_mm": _r(self.from_mm), "to_mm": _r(self.to_mm),
                               "status": self.status,
                               "min_clearance_mm": _clear(self.min_clearance_mm)}
        if self.contact is not None and self.status == "collision":
            out["contact"] = self.contact.to_json()
        elif self.closest is not None:
            out["closest"] = self.closest.to_json()
        out.update(self.extra)
        return out


@dataclass(frozen=True)
class PathReport:
    """All checked moves of a program and the summary line."""

    moves: tuple[PathMove, ...]
    notes: tuple[str, ...] = ()

    def summary(self) -> dict[str, Any]:
        counts = {s: sum(m.status == s for m in self.moves) for s in policy.STATUSES}
        return {"summary": True, "moves": len(self.moves), **counts}

    @property
    def exit_code(self) -> int:
        """0 when every move is clear or warn, 1 when any is a collision."""
        return 1 if any(m.status == "collision" for m in self.moves) else 0


def _r(v: np.ndarray) -> list[float]:
    return [round(float(x), 4) + 0.0 for x in np.asarray(v).reshape(-1)]


def _clear(v: float) -> float | None:
    if not math.isfinite(v):
        return None
    return round(float(v), 4) + 0.0


def command_text(raw_line: str) -> str:
    """The command as written in the file, without its tag and surrounding blanks."""
    return _TAG.sub("", raw_line.strip(), count=1).strip()


def tool_angles(name: str) -> tuple[float, float] | None:
    """Head angles (A, B) encoded in a tool name such as ``"A90B-90"``, or None."""
    m = _TOOL_ANGLES.search(name)
    if m is None:
        return None
    return float(m.group(1)), float(m.group(2))


class _State:
    def __init__(self, engine: Engine, start_mm: np.ndarray) -> None:
        self.engine = engine
        self.tip = start_mm
        ab = engine.probe.head_angles_deg
        self.angles: tuple[float, float] = (float(ab[0]), float(ab[1]))
        self.ptmeas = dict(DEFAULT_PTMEAS)
        self.props: dict[str, float] = {}


def check_program(engine: Engine, steps: Sequence[ProgramStep], start_mm: Sequence[float], *,
                  lines: Sequence[str] | None = None, source: str = "<program>",
                  progress: Any = None) -> PathReport:
    """Check every moving command of a program, in order.

    Parameters
    ----------
    engine : Engine
        Over the scene's World (its probe and head angles are the start state).
    steps : sequence of ProgramStep
        From :func:`cmmvision.ippdme.program.read_program`.
    start_mm : (3,) mm
        Tip centre before the first command.
    lines : sequence of str, optional
        The program's text lines (for the ``command`` field as written).
    source : str
        The program file, for error messages.
    progress : callable, optional
        Wraps the iteration (e.g. ``console.progress``).

    Returns
    -------
    PathReport

    Raises
    ------
    InputError
        A moving command with bad arguments (naming the file and line).
    """
    state = _State(engine, np.asarray(start_mm, dtype=np.float64).reshape(3))
    moves: list[PathMove] = []
    notes: list[str] = []
    it: Iterable[ProgramStep] = steps if progress is None else progress(steps)
    for step in it:
        cmd = step.command
        text = command_text(lines[step.line - 1]) if lines is not None else \
            command_text(cmd.format())
        try:
            move = _step(state, cmd.name, cmd.args, step.line, text, notes)
        except ValueError as exc:
            raise InputError(str(exc), file=source, where=f"line {step.line}",
                             expected="a well-formed motion command") from None
        if move is not None:
            moves.append(move)
    return PathReport(tuple(moves), tuple(notes))


def _num(arg: Name) -> float:
    v = arg.value()
    if not math.isfinite(v):
        raise ValueError(f"{arg.path} is not a finite number")
    return v


def _step(state: _State, name: str, args: tuple[Any, ...], line: int, text: str,
          notes: list[str]) -> PathMove | None:
    eng = state.engine
    if name == "GoTo":
        target = state.tip.copy()
        named = np.zeros(3, dtype=bool)
        angles = state.angles
        for a in args:
            if not isinstance(a, Name):
                raise ValueError(f"GoTo argument {a!r} is not an axis")
            if a.path in ("X", "Y", "Z"):
                target["XYZ".index(a.path)] = _num(a)
                named["XYZ".index(a.path)] = True
            elif a.path == "Tool.A":
                angles = (_num(a), angles[1])
            elif a.path == "Tool.B":
                angles = (angles[0], _num(a))
        return _goto(state, target, named, angles, line, text)
    if name == "PtMeas":
        return _ptmeas(state, args, line, text)
    if name == "Home":
        machine = eng.world.machine
        if machine is None:
            notes.append(f"line {line}: Home() without a machine model: position unchanged")
            return None
        u = eng.probe.with_head_angles(state.angles)
        home_tip = machine.home_tip_mm(u.total_length_mm, _u(state.angles))
        up = np.array([state.tip[0], state.tip[1], max(state.tip[2], home_tip[2])])
        start = state.tip.copy()
        checks = [eng.check_move(start, up, state.angles), eng.check_move(up, home_tip,
                                                                           state.angles)]
        state.tip = home_tip
        return _combine(line, text, start, home_tip, checks, state)
    if name in ("SetTool", "ChangeTool"):
        if args and isinstance(args[0], String):
            ab = tool_angles(args[0].value)
            if ab is not None and ab != state.angles:
                return _goto(state, state.tip.copy(), np.zeros(3, dtype=bool), ab, line, text)
        return None
    if name == "SetProp":
        for a in args:
            if isinstance(a, Name) and a.args:
                key = a.path.split(".")
                try:
                    value = a.value()
                except ValueError:
                    continue
                if len(key) >= 3 and key[0] == "Tool" and key[1] == "PtMeasPar" and \
                        key[2] in DEFAULT_PTMEAS and (len(key) == 3 or key[3] == "Act"):
                    state.ptmeas[key[2]] = value
                else:
                    state.props[a.path] = value
        return None
    return None


def _u(angles: tuple[float, float]) -> np.ndarray:
    from cmmvision.collision.probe import head_direction

    return head_direction(angles)


def _goto(state: _State, target: np.ndarray, named: np.ndarray, angles: tuple[float, float],
          line: int, text: str) -> PathMove:
    eng = state.engine
    start = state.tip.copy()
    checks: list[MoveCheck] = []
    rotations: list[bool] = []
    tip = start
    if angles != state.angles:
        rot = eng.check_rotation(tip, state.angles, angles)
        checks.append(rot)
        rotations.append(True)
        swung = rot.end_mm
        # axes named in the GoTo keep their value; the others come from the swing
        tip = swung
        target = np.where(named, target, swung)
        state.angles = angles
    if not np.array_equal(tip, target) or not checks:
        checks.append(eng.check_move(tip, target, angles))
        rotations.append(False)
    state.tip = target
    return _combine(line, text, start, target, checks, state, rotations=rotations)


def _travel_fraction(state: _State, a: np.ndarray, b: np.ndarray,
                     angles: tuple[float, float]) -> float | None:
    """Where the pivot first leaves the machine's travel on a -> b (None: never)."""
    machine = state.engine.world.machine
    if machine is None:
        return None
    probe = state.engine.probe
    off = probe.total_length_mm * _u(angles)
    pa, pb = a + off, b + off
    lo, hi = machine.travel_mm[:, 0] - 1e-6, machine.travel_mm[:, 1] + 1e-6
    if machine.within_travel(pa) and machine.within_travel(pb):
        return None
    if not machine.within_travel(pa):
        return 0.0
    d = pb - pa
    t_exit = 1.0
    for k in range(3):
        if d[k] > 0 and pb[k] > hi[k]:
            t_exit = min(t_exit, (hi[k] - pa[k]) / d[k])
        elif d[k] < 0 and pb[k] < lo[k]:
            t_exit = min(t_exit, (lo[k] - pa[k]) / d[k])
    return float(max(0.0, t_exit))


def _combine(line: int, text: str, start: np.ndarray, end: np.ndarray,
             checks: Sequence[MoveCheck], state: _State, *,
             rotations: Sequence[bool] | None = None) -> PathMove:
    """One report row from consecutive legs (fractions scaled to the whole path)."""
    rotations = list(rotations) if rotations is not None else [False] * len(checks)
    extra: dict[str, Any] = {}
    safety = state.engine.safety
    if any(abs(x) > 1e-12 for x in state.angles):
        extra["head_angles_deg"] = [float(x) for x in state.angles]
    lengths = [float(np.linalg.norm(c.end_mm - c.start_mm)) for c in checks]
    total = sum(lengths)
    offset = 0.0
    best = math.inf
    closest: Closest | None = None
    contact: Contact | None = None
    for chk, length, rot in zip(checks, lengths, rotations):
        if rot:  # the pivot stays put: check it once, at the end angles
            travel = _travel_fraction(state, chk.end_mm, chk.end_mm, chk.head_angles_deg)
        else:
            travel = _travel_fraction(state, chk.start_mm, chk.end_mm, chk.head_angles_deg)
        if contact is None and chk.status == "collision" and chk.contact is not None:
            frac = (offset + chk.contact.fraction * length) / total if total > 0 else 0.0
            contact = Contact(chk.contact.object, chk.contact.probe_part, frac,
                              chk.contact.point_mm, chk.contact.touching)
        if contact is None and travel is not None:
            frac = (offset + travel * length) / total if total > 0 else 0.0
            contact = Contact("travel-limits", "machine", frac,
                              chk.start_mm + travel * (chk.end_mm - chk.start_mm), False)
            extra["reason"] = "outside the machine's travel"
        if chk.min_clearance_mm < best:
            best, closest = chk.min_clearance_mm, chk.closest
        offset += length
    touching = contact is not None and contact.touching
    if contact is not None:
        best = 0.0 if touching else best
    verdict = policy.decide(best, touching, safety,
                            outside_travel="reason" in extra)
    status = verdict.status
    if status == "collision" and contact is None:  # below stop_mm at the closest point
        contact = Contact(closest.object if closest else "", closest.probe_part if closest
                          else "", 0.0, closest.point_mm if closest else start, False)
    return PathMove(line, text, start, end, status, best, closest, contact, extra)


def _ptmeas(state: _State, args: tuple[Any, ...], line: int, text: str) -> PathMove:
    eng = state.engine
    p = state.tip.copy()
    named = set()
    normal = None
    for a in args:
        if not isinstance(a, Name):
            raise ValueError(f"PtMeas argument {a!r} is not an axis")
        if a.path in ("X", "Y", "Z"):
            p["XYZ".index(a.path)] = _num(a)
            named.add(a.path)
        elif a.path == "IJK":
            nums = a.numbers()
            if len(nums) != 3 or not all(math.isfinite(x) for x in nums):
                raise ValueError("IJK needs 3 finite numbers")
            normal = np.array(nums, dtype=np.float64)
    if not named:
        raise ValueError("PtMeas needs at least one of X, Y, Z")
    if normal is None:
        normal = state.tip - p
    if float(np.linalg.norm(normal)) < 1e-12:
        raise ValueError("PtMeas direction has no length (IJK or the current position)")
    par = state.ptmeas
    start = state.tip.copy()
    res = eng.check_ptmeas(start, p, normal, approach_mm=par["Approach"],
                           search_mm=par["Search"], retract_mm=par["Retract"],
                           head_angles_deg=state.angles)
    state.tip = res.retract_mm
    extra: dict[str, Any] = {"touch_mm": _r(res.touch_mm)}
    if res.target is not None:
        extra["target"] = res.target
    if not res.surface_found:
        extra["reason"] = "surface not found"
    if res.segment is not None and res.status == "collision":
        extra["segment"] = res.segment
    if any(abs(x) > 1e-12 for x in state.angles):
        extra["head_angles_deg"] = [float(x) for x in state.angles]
    travel = _travel_fraction(state, start, res.approach_mm, state.angles)
    if travel is None:
        travel = _travel_fraction(state, res.approach_mm, res.touch_mm, state.angles)
    contact = res.contact
    status = res.status
    if travel is not None and status != "collision":
        status = "collision"
        extra["reason"] = "outside the machine's travel"
        contact = Contact("travel-limits", "machine", 0.0, res.approach_mm, False)
    return PathMove(line, text, start, res.retract_mm, status, res.min_clearance_mm,
                    res.closest, contact, extra)


def log_report(recorder: Any, engine: Engine, report: PathReport) -> None:
    """Log the scene, the probe along the path, moves coloured by status, and contacts.

    Parameters
    ----------
    recorder : cmmvision.viz.rerun_log.Recorder
    engine : Engine
    report : PathReport
    """
    from cmmvision.viz.rerun_log import color

    world = engine.world
    for obj in world.objects:
        ent = f"world/objects/{obj.name}"
        recorder.transform(ent, obj.pose.rotation, obj.pose.translation, static=True)
        recorder.mesh(ent, obj.mesh.vertices, obj.mesh.faces, rgba=color("object"))
    recorder.boxes3d("world/table", [[-100.0, -100.0, world.table_z_mm - 20.0]],
                     [[900.0, 1200.0, world.table_z_mm]], rgba=[(90, 90, 100, 255)],
                     static=True)
    probe = engine.probe
    for i, move in enumerate(report.moves):
        recorder.set_time("move", sequence=i)
        rgba = color(move.status)
        recorder.lines3d("world/path/move", [np.vstack([move.from_mm, move.to_mm])],
                         rgba=[rgba], radii=[0.8], labels=[f"line {move.line}: {move.status}"])
        recorder.lines3d(f"world/path/all/{i:04d}", [np.vstack([move.from_mm, move.to_mm])],
                         rgba=[rgba], radii=[0.4], static=True)
        angles = move.extra.get("head_angles_deg", [0.0, 0.0])
        u = _u((float(angles[0]), float(angles[1])))
        tip = move.to_mm
        top = tip + probe.stylus_length_mm * u
        recorder.points3d("world/probe/tip", tip, rgba=[color("probe")],
                          radii=[probe.tip_radius_mm])
        recorder.lines3d("world/probe/stylus", [np.vstack([tip, top])], rgba=[color("probe")],
                         radii=[0.5 * probe.stylus_diameter_mm])
        recorder.lines3d("world/probe/body", [np.vstack([top, tip + probe.total_length_mm * u])],
                         rgba=[color("probe")], radii=[0.5 * probe.body_diameter_mm])
        if move.status == "collision" and move.contact is not None:
            recorder.points3d("world/contacts", move.contact.point_mm, rgba=[rgba], radii=[2.0],
                              labels=[f"{move.contact.probe_part} / {move.contact.object}"])
        recorder.scalar("metrics/min_clearance_mm",
                        move.min_clearance_mm if math.isfinite(move.min_clearance_mm) else -1.0)
        level = {"clear": "INFO", "warn": "WARN", "collision": "ERROR"}[move.status]
        recorder.text("events", f"line {move.line}: {move.command}: {move.status}", level=level)
