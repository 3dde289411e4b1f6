"""The offline path check: an I++ DME program checked move by move against a scene.

:func:`check_program` walks the parsed program (:mod:`cmmvision.ippdme.program`)
through the one motion model, :func:`cmmvision.motion.plan` (the guard and
the virtual CMM use the same), starting from the scene's machine
(:func:`cmmvision.motion.scene_state`: travel, home, head indexing, the
``[probe]`` at its head angles, the virtual CMM's ``PtMeasPar`` defaults 3,
5, 3 mm), and checks every command that moves with
:func:`cmmvision.monitor.plancheck.check_plan`, the guard's check.  What the
model says a command sweeps (see :mod:`cmmvision.motion.plan`): GoTo with
head rotations to the indexed angles the head reaches; PtMeas approach,
search to the end of the search distance and retract; AlignTool; Home (up,
then across); ChangeTool / SetTool (the ``[[tool]]`` geometry; tool names
carrying angles, ``"A90B-90"``, turn the head); ScanOnLine / ScanOnCircle;
coordinate-system changes.  Tool changes are assumed to be ``Switch``
changes (no motion).

A row per moving command (docs/formats/check-path-report.md).  Two kinds of row besides
the engine's verdicts:

* a target outside the machine's travel (or an absurd coordinate such as
  ``1E+300``) is a ``collision`` with ``"reason": "outside the machine's
  travel"`` and a ``travel-limits`` contact where the path leaves the travel
  (the machine refuses it);
* a command whose path the model cannot predict (vendor extensions,
  AlignPart, ReQualify, scans of unknown contours, EnableUser, a zero
  direction, a tool with no known geometry, Home without a home position) is
  ``"status": "unpredictable"`` with ``reason`` and the I++ ``code`` the guard
  refuses it with; the state stays as before it (the guard does not pass it).

Malformed commands (a wrong argument count or kind) are bad input:
:class:`~cmmvision.exceptions.InputError` naming the line.  Work per move is
bounded (the model refuses absurd numbers; scans are capped), so the check
never hangs.  Optional extra keys of a row: ``reason``, ``code``, ``segment``
(PtMeas: ``approach`` / ``search`` / ``retract``), ``touch_mm`` and
``target`` (PtMeas), ``head_angles_deg`` (when not [0, 0]).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cmmvision.collision.engine import Closest, Contact, Engine
from cmmvision.collision.probe import ProbeSpec
from cmmvision.exceptions import InputError
from cmmvision.ippdme.program import ProgramStep
from cmmvision.monitor import policy
from cmmvision.monitor.plancheck import check_plan
from cmmvision.motion import (
    DEFAULT_GOTO,
    DEFAULT_PTMEAS,
    MachineState,
    Plan,
    Unpredictable,
    head_direction,
    plan,
    scene_state,
    scene_tools,
    tool_angles,
)

__all__ = ["PathMove", "PathReport", "check_program", "command_text", "tool_angles",
           "start_state", "STATUSES", "log_report"]

#: Statuses of a row: the policy's, and a path the model cannot predict.
STATUSES = (*policy.STATUSES, "unpredictable")
_TAG = re.compile(r"^\s*[0-9E][0-9]{4} ")


@dataclass(frozen=True)
class PathMove:
    """One checked moving command (a row of docs/formats/check-path-report.md)."""

    line: int
    command: str
    from_mm: np.ndarray
    to_mm: np.ndarray | None
    status: str
    min_clearance_mm: float
    closest: Closest | None = None
    contact: Contact | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The JSON object of docs/formats/check-path-report.md."""
        out: dict[str, Any] = {"line": self.line, "command": self.command,
                               "from_mm": _r(self.from_mm),
                               "to_mm": None if self.to_mm is None else _r(self.to_mm),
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
        """``{"summary": true, "moves": n, "clear": .., "warn": .., "collision": ..}``, and
        ``"unpredictable"`` when there are any."""
        counts = {s: sum(m.status == s for m in self.moves) for s in policy.STATUSES}
        out: dict[str, Any] = {"summary": True, "moves": len(self.moves), **counts}
        n = sum(m.status == "unpredictable" for m in self.moves)
        if n:
            out["unpredictable"] = n
        return out

    @property
    def exit_code(self) -> int:
        """0 when every move is clear or warn, 1 when any is a collision or unpredictable."""
        return 1 if any(m.status in ("collision", "unpredictable") for m in self.moves) else 0


def _r(v: np.ndarray) -> list[float]:
    return [round(float(x), 4) + 0.0 for x in np.asarray(v).reshape(-1)]


def _clear(v: float) -> float | None:
    if not math.isfinite(v):
        return None
    return round(float(v), 4) + 0.0


def command_text(raw_line: str) -> str:
    """The command as written in the file, without its tag and surrounding blanks."""
    return _TAG.sub("", raw_line.strip(), count=1).strip()


def _text(cmd: Any) -> str:
    try:
        return command_text(cmd.format())
    except ValueError:  # a number the wire cannot carry (1E+300 as written)
        return f"{cmd.name}(...)"


def start_state(engine: Engine, start_mm: Sequence[float], scene: Any = None
                ) -> MachineState:
    """The machine before a program: the scene's travel, home and head (from ``scene``,
    else the engine's world), the engine's probe at its head angles, the virtual CMM's
    ``PtMeasPar`` and ``GoToPar`` defaults, tool changes assumed ``Switch``."""
    src = scene if scene is not None else _WorldScene(engine)
    return scene_state(src, start_mm, probe=engine.probe,
                       head_deg=tuple(engine.probe.head_angles_deg), ptmeas=DEFAULT_PTMEAS,
                       gotopar=DEFAULT_GOTO, tool_defaults=DEFAULT_PTMEAS,
                       change_actions=(("*", "Switch", None),))


class _WorldScene:
    """The parts of a scene a state needs, from an engine's world (no scene given)."""

    def __init__(self, engine: Engine) -> None:
        world = engine.world
        self.machine = world.machine
        self.probe = engine.probe
        self.travel_mm = getattr(world, "travel_mm", None)
        self.home_mm = getattr(world, "home_mm", None)
        self.head_index_deg = getattr(world, "head_index_deg", 7.5)
        self.tools = getattr(world, "tools", ())


def check_program(engine: Engine, steps: Sequence[ProgramStep], start_mm: Sequence[float], *,
                  lines: Sequence[str] | None = None, source: str = "<program>",
                  progress: Any = None, scene: Any = None,
                  tools: Mapping[str, ProbeSpec | None] | None = None) -> PathReport:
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
    scene : Scene, optional
        For the machine's travel, home, head indexing and ``[[tool]]`` tables
        (default: what the engine's world knows).
    tools : mapping of str to ProbeSpec, optional
        More named tools (``--tool``).  With neither these nor ``[[tool]]``, the
        ``[probe]`` stands for every tool.

    Returns
    -------
    PathReport

    Raises
    ------
    InputError
        A moving command with malformed arguments (naming the file and line).
    """
    state = start_state(engine, start_mm, scene)
    src = scene if scene is not None else _WorldScene(engine)
    declared = bool(getattr(src, "tools", ())) or bool(tools)
    table = scene_tools(src, tools) if declared else None
    moves: list[PathMove] = []
    notes: list[str] = []
    it: Iterable[ProgramStep] = steps if progress is None else progress(steps)
    for step in it:
        cmd = step.command
        text = command_text(lines[step.line - 1]) if lines is not None else _text(cmd)
        result = plan(state, cmd, tools=table)
        if not result:
            assert isinstance(result, Unpredictable)
            if result.malformed:
                raise InputError(result.reason, file=source, where=f"line {step.line}",
                                 expected="a well-formed motion command")
            moves.append(_refused(state, result, step.line, text))
            continue
        assert isinstance(result, Plan)
        if result.moves:
            moves.append(_row(engine, state, result, step.line, text))
        state = result.after
        if state.tip_mm is None:
            notes.append(f"line {step.line}: the position after {cmd.name} is not known")
    return PathReport(tuple(moves), tuple(notes))


def _angles_extra(state: MachineState, extra: dict[str, Any]) -> None:
    if any(abs(x) > 1e-12 for x in state.head_deg):
        extra["head_angles_deg"] = [float(x) for x in state.head_deg]


def _refused(state: MachineState, r: Unpredictable, line: int, text: str) -> PathMove:
    start = np.array(state.tip_mm) if state.tip_mm is not None else np.full(3, np.nan)
    if r.travel:
        extra: dict[str, Any] = {"reason": "outside the machine's travel"}
        _angles_extra(state, extra)
        frac, point, end = 0.0, start, start
        if r.attempt and state.travel is not None and state.probe is not None:
            total = sum(s.length_mm for s in r.attempt)
            off = state.probe.total_length_mm
            done = 0.0
            for seg in r.attempt:
                o = off * head_direction(seg.head_deg)
                f = state.travel.exit_fraction(state.travel.point(seg.start_mm, o),
                                               state.travel.point(seg.end_mm, o))
                end = seg.end_mm
                if f < 1.0:
                    point = seg.start_mm + f * (seg.end_mm - seg.start_mm)
                    frac = (done + f * seg.length_mm) / total if total > 0 else 0.0
                    break
                done += seg.length_mm
        elif r.attempt:
            end = r.attempt[-1].end_mm
        contact = Contact("travel-limits", "machine", frac, point, False)
        return PathMove(line, text, start, end if np.all(np.isfinite(end)) else None,
                        "collision", math.inf, None, contact, extra)
    extra = {"reason": r.reason, "code": r.code}
    _angles_extra(state, extra)
    return PathMove(line, text, start, None, "unpredictable", math.inf, None, None, extra)


def _row(engine: Engine, state: MachineState, p: Plan, line: int, text: str) -> PathMove:
    res = check_plan(engine, p)
    start = p.steps[0].start_mm if p.probing is None else np.array(state.tip_mm)
    extra: dict[str, Any] = {}
    end = p.end_mm
    ptm = res.ptmeas
    if p.command == "PtMeas" and ptm is not None:
        extra["touch_mm"] = _r(ptm.touch_mm)
        if ptm.target is not None:
            extra["target"] = ptm.target
        if not ptm.surface_found:
            extra["reason"] = "surface not found"
        if ptm.segment is not None and res.status == "collision":
            extra["segment"] = ptm.segment
        end = ptm.retract_mm
    _angles_extra(p.after, extra)
    if res.margin_mm > 0:
        extra["margin_mm"] = round(float(res.margin_mm), 4)
    if end is None:
        end = p.steps[-1].end_mm
    return PathMove(line, text, start, end, res.status, res.min_clearance_mm, res.closest,
                    res.contact, extra)


def log_report(recorder: Any, engine: Engine, report: PathReport) -> None:
    """Log the scene, the probe along the path, moves coloured by status, and contacts.

    On the ``move`` timeline (one step per checked move): the table and the
    objects, the probe at each move's end, each move under ``world/moves``
    (labelled with its line, command and status), its clearance under
    ``metrics/clearance_mm/{move,probing,refused}`` (``refused``: a predicted
    collision), predicted contacts and one event per move.  Paths:
    :mod:`cmmvision.viz.paths`.

    Parameters
    ----------
    recorder : cmmvision.viz.rerun_log.Recorder
    engine : Engine
    report : PathReport
    """
    from cmmvision.viz import paths
    from cmmvision.viz.rerun_log import (
        color,
        log_event,
        log_move,
        log_objects,
        log_probe,
        log_probe_pose,
        log_table,
    )

    world = engine.world
    recorder.set_time(paths.MOVE, sequence=0)
    log_table(recorder, world)
    log_objects(recorder, world.objects)
    log_probe(recorder, engine.probe)
    for i, move in enumerate(report.moves):
        recorder.set_time(paths.MOVE, sequence=i)
        if move.to_mm is None or not np.all(np.isfinite(move.from_mm)):
            log_event(recorder, f"line {move.line}: {move.command}: {move.status}",
                      level="ERROR")
            continue
        angles = move.extra.get("head_angles_deg", [0.0, 0.0])
        log_probe_pose(recorder, move.to_mm, (float(angles[0]), float(angles[1])))
        checked = move.status in ("clear", "warn", "collision")
        log_move(recorder, i, [move.from_mm, move.to_mm], status=move.status,
                 label=f"line {move.line}: {move.command}: {move.status}",
                 clearance_mm=move.min_clearance_mm if checked else None,
                 allowed=move.status in ("clear", "warn"), probing="touch_mm" in move.extra)
        if move.status == "collision" and move.contact is not None:
            recorder.points3d(paths.CONTACTS, move.contact.point_mm, rgba=[color("collision")],
                              radii=[2.0],
                              labels=[f"{move.contact.probe_part} / {move.contact.object}"])
        level = {"clear": "INFO", "warn": "WARN", "collision": "ERROR",
                 "unpredictable": "ERROR"}[move.status]
        log_event(recorder, f"line {move.line}: {move.command}: {move.status}", level=level)
