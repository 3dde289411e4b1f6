"""The guard's deciding part: every held command planned, checked and judged.

:class:`Decider` answers one question for the proxy
(:mod:`cmmvision.monitor.guard_session`): may this command go to the CMM?
It plans the command with the one motion model (:func:`cmmvision.motion.plan`,
from the tracker's state: the same model as ``check-path`` and the virtual
CMM), checks the plan against the world
(:func:`cmmvision.monitor.plancheck.check_plan`, in the check thread) and
turns the result into a :class:`Decision` through the policy (refused
verdicts, recovery).  What the model needs and the guard does not know it
asks the CMM on its own tag through the session (:meth:`SessionView.ask`):
nothing of the client's is open at that moment.  It holds no socket: the
session it decides for is seen through :class:`SessionView`.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Final, Protocol

import numpy as np

from cmmvision.collision.engine import Engine
from cmmvision.collision.probe import ProbeSpec
from cmmvision.collision.world import World
from cmmvision.exceptions import ConnectionClosed
from cmmvision.ippdme.errors import ERRORS
from cmmvision.ippdme.protocol import (
    COMMANDS_14,
    ERROR,
    Command,
    Error,
    ParseError,
    Response,
    String,
    parse_command,
)
from cmmvision.monitor.machine_state import MachineState
from cmmvision.monitor.plancheck import check_plan
from cmmvision.monitor.policy import RECOVERY_STEP_MM, Verdict, recovery_verdict
from cmmvision.motion import (
    NO_PROBE,
    Head,
    Plan,
    Segment,
    Unpredictable,
    plan,
    scene_limits,
    tools_table,
)
from cmmvision.motion import MachineState as MotionState

__all__ = ["GuardPolicy", "Decision", "Decider", "SessionFacts", "SessionView", "refuse",
           "mirror", "error_record", "short_text", "CODE_COLLISION", "CODE_UNKNOWN_POSITION",
           "CODE_STALE_WORLD", "CODE_UNCHECKABLE", "CODE_PROBING_UNKNOWN",
           "CODE_HOME_UNKNOWN", "CODE_UNKNOWN_COMMAND", "CODE_STATE_UNKNOWN", "GUARD_CODES",
           "UNPREDICTABLE"]

# Server-defined error numbers (8000-8999) of the guard's refusals.
CODE_COLLISION: Final = 8001
CODE_UNKNOWN_POSITION: Final = 8002
CODE_STALE_WORLD: Final = 8003
CODE_UNCHECKABLE: Final = 8004
CODE_PROBING_UNKNOWN: Final = 8005
CODE_HOME_UNKNOWN: Final = 8006
CODE_UNKNOWN_COMMAND: Final = 8007
CODE_STATE_UNKNOWN: Final = 8008
GUARD_CODES: Final = {
    CODE_COLLISION: "predicted collision",
    CODE_UNKNOWN_POSITION: "position unknown",
    CODE_STALE_WORLD: "collision world not available or stale",
    CODE_UNCHECKABLE: "motion cannot be predicted",
    CODE_PROBING_UNKNOWN: "probing distances unknown",
    CODE_HOME_UNKNOWN: "home position unknown",
    CODE_UNKNOWN_COMMAND: "unknown command",
    CODE_STATE_UNKNOWN: "machine state unknown",
}
#: Motion whose path cannot be predicted (the motion model says so): refused unless
#: allowed by name.
UNPREDICTABLE: Final = frozenset({
    "ReQualify", "ScanOnCurve", "ScanInPlaneEndIsSphere", "ScanInPlaneEndIsPlane",
    "ScanInPlaneEndIsCyl", "ScanInCylEndIsSphere", "ScanInCylEndIsPlane", "AlignPart",
    "CenterPart", "TiltPart", "TiltCenterPart", "Step", "GoToOnCircle", "GoToOnSpiral",
    "PtMeasSelfCenter", "PtMeasSelfCenterLocked", "ScanOnHelix", "DataAcquire",
})
_PTMEAS_ITEMS: Final = ("Tool.PtMeasPar.Approach()", "Tool.PtMeasPar.Search()",
                        "Tool.PtMeasPar.Retract()")


# ------------------------------------------------------------------- policy


@dataclass(frozen=True)
class GuardPolicy:
    """How the guard decides.

    Parameters
    ----------
    refuse : frozenset of str
        Verdicts refused (``{'collision'}``; add ``'warn'`` to refuse moves
        closer than ``clearance_mm`` too).
    allow : frozenset of str
        Command names passed on without a check (unknown commands, vendor
        extensions, motion whose path cannot be predicted).  The position is
        unknown after such a command until fresh data arrives.
    allow_enable_user : bool
        Pass ``EnableUser`` (the operator may jog the machine; the guard
        cannot see those moves, and the position is unknown afterwards).
    query : bool
        Ask the CMM for missing state (position, probing distances, a tool
        change's action) with :attr:`query_tag` before checking a move.
    query_tag : str
        The command tag of the guard's own queries (used only while nothing
        else is open at the CMM).
    clearance : bool
        Compute every move's minimum clearance (for the log); otherwise only
        pairs within ``clearance_mm`` are measured, which is enough for the verdict.
    home_pivot_mm : tuple of 3 float, optional
        Head pivot at Home when the world has no machine model.
    query_timeout_s : float
        How long to wait for an answer to the guard's own query.
    home_unchecked : bool
        Pass ``Home`` unchecked when the position cannot be known (a controller
        that reports no position before it is homed); otherwise it is refused
        (8002) like any move from an unknown position.
    stale_wait_s : float
        How long a moving command waits for a stale world (a blind monitor) to
        become fresh before it is refused, s.  With a wait, an unknown position is
        first asked of the CMM (a ``Get``, which moves nothing) so that a monitor
        fed from the guard's position can mask the machine and track a frame.
        0: refuse at once.
    """

    refuse: frozenset[str] = frozenset({"collision"})
    allow: frozenset[str] = frozenset()
    allow_enable_user: bool = False
    query: bool = True
    query_tag: str = "99999"
    clearance: bool = False
    home_pivot_mm: tuple[float, float, float] | None = None
    query_timeout_s: float = 30.0
    home_unchecked: bool = False
    stale_wait_s: float = 0.0


# ---------------------------------------------------------------- decisions


@dataclass(frozen=True)
class Decision:
    """The guard's verdict on one command.

    ``status`` is ``'clear'``, ``'warn'``, ``'collision'`` (checked moves),
    ``'recovery'`` (a move out of a position within ``stop_mm`` that backs out,
    allowed: :func:`~cmmvision.monitor.policy.recovery_verdict`),
    ``'refused'`` (not checkable: fail closed), ``'passed'`` (forwarded
    unchecked: allowed by policy, or a command the CMM must refuse without
    moving) or ``'mirrored'`` (answered locally exactly as the CMM would).
    """

    allowed: bool
    status: str
    reason: str
    code: int = 0
    severity: int = 3
    clearance_mm: float | None = None
    probe_part: str | None = None
    object: str | None = None
    plan: Plan | None = None
    check_ms: float = 0.0
    mirror: bool = False  # answered as the server would (no guard error state of its own)

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"status": self.status, "allowed": self.allowed,
                             "reason": self.reason}
        if self.code:
            d["code"] = self.code
        if self.clearance_mm is not None:
            d["min_clearance_mm"] = (None if math.isinf(self.clearance_mm)
                                     else round(float(self.clearance_mm), 4))
        if self.probe_part:
            d["probe_part"] = self.probe_part
        if self.object:
            d["object"] = self.object
        if self.plan is not None:
            pts = [s.start_mm for s in self.plan.steps if isinstance(s, Segment)]
            if pts:
                d["from_mm"] = [round(float(x), 4) for x in pts[0]]
            if self.plan.end_mm is not None:
                d["to_mm"] = [round(float(x), 4) for x in self.plan.end_mm]
        d["check_ms"] = round(self.check_ms, 3)
        return d


def refuse(code: int, reason: str, **kw: Any) -> Decision:
    """A refusal of the guard's own (status ``collision`` for 8001, else ``refused``)."""
    return Decision(False, "refused" if code != CODE_COLLISION else "collision", reason,
                    code, **kw)


def mirror(code: int, name: str, *, reason: str | None = None) -> Decision:
    """Answered as the server would (it refuses without moving); with a ``reason``: a
    command the motion model refuses with that server's code (a bad number, a zero
    direction, a target outside the travel ...), status ``refused``."""
    err = ERRORS[code]
    if reason is not None:
        return Decision(False, "refused", f"{reason} (answered {code:04d} {err[1]})", code,
                        err[0], mirror=True)
    return Decision(False, "mirrored", f"answered as the CMM would: {code:04d} {err[1]}",
                    code, err[0], mirror=True)


def error_record(cmd: Command, code: int, text: str, *, severity: int = 3) -> Error:
    """The guard's error record for a refused command (text made wire-safe)."""
    return Error(severity, code, cmd.name, short_text(text))


def short_text(text: str) -> str:
    """An error text the wire accepts: printable, no double quotes, at most 200 chars."""
    out = "".join(c if 32 <= ord(c) <= 126 and c != '"' else "'" for c in text)
    return out[:200] or "refused"


#: Straight moves a plan may have to be checked on the event loop (:func:`_short_plan`).
_INLINE_STEPS: Final = 3


def _short_plan(p: Plan) -> bool:
    """A plan quick to check: at most :data:`_INLINE_STEPS` straight moves of one tool
    at one head pose (no rotation, probing, tool change: those may take long)."""
    steps = p.steps
    return (len(steps) <= _INLINE_STEPS and p.probing is None and p.scan is None
            and all(isinstance(st, Segment) and st.kind == "move" for st in steps)
            and len({(id(st.probe), st.head_deg) for st in steps}) == 1)


def _cannot_measure(tool: str | None) -> bool:
    """Tools a server refuses to measure with (1503 / 0507) [S 6.3.2.14]."""
    return tool in ("NoTool", "UnDefTool", "BaseTool")


# ----------------------------------------------------------------- sessions


@dataclass
class SessionFacts:
    """What the decider learns about one client session (kept by the session).

    ``start_tool``: the tool mounted when the session started (the scene's
    ``[probe]`` stands for it without named tools); ``""`` when a change passed
    before its name was known.  ``head_items``: whether this CMM reports
    ``Tool.A``/``Tool.B`` in ``Get`` (None: not tried yet on this connection).
    """

    start_tool: str | None = None
    head_items: bool | None = None


class SessionView(Protocol):
    """What :class:`Decider` needs of the session it decides for."""

    @property
    def state(self) -> MachineState:
        """The tracker of this connection (the guard's view of the CMM)."""

    @property
    def facts(self) -> SessionFacts:
        """What the decider learnt about this session."""

    @property
    def aborted(self) -> bool:
        """Whether an AbortE came while the current command was decided."""

    async def ask(self, line: str) -> list[Response]:
        """Send one query of the guard's own (nothing else open) and wait for its lines."""


class EventSink(Protocol):
    """Where the decider reports events (the guard's journal)."""

    def event(self, text: str, *, level: str = "INFO") -> None:
        """An event for the log and the recording."""


# ------------------------------------------------------------------ decider


class Decider:
    """Plans, checks and judges the commands a session holds (see the module docstring).

    Parameters
    ----------
    world : World or None
        The live collision world (``None``: motion is refused).
    engine : Engine or None
        Used from the check thread only.
    policy : GuardPolicy
    tools : mapping of str to ProbeSpec or None, optional
        Named tool geometries (added to the scene's ``[[tool]]``).
    world_ok : callable returning None or a reason, optional
        Asked before every check; a reason refuses motion.
    journal : EventSink
        Receives the decider's events.
    """

    def __init__(self, world: World | None, engine: Engine | None, policy: GuardPolicy, *,
                 tools: Mapping[str, ProbeSpec | None] | None = None,
                 world_ok: Callable[[], str | None] | None = None,
                 journal: EventSink) -> None:
        declared: dict[str, ProbeSpec | None] = dict(world.tools) if world is not None else {}
        if tools is not None:
            declared.update(tools)
        #: Named tool geometries (scene ``[[tool]]`` and ``tools``), None without any.
        self.tools = tools_table(declared) if declared else None
        self._limits = scene_limits(world) if world is not None else (None, None, Head())
        self.world = world
        self.engine = engine
        self.policy = policy
        self.world_ok = world_ok
        #: Why the world is stale (the monitor is blind), or None.
        self.blind: str | None = None
        #: Asked with every plan before its check: a reason (a stale camera the move
        #: depends on, :meth:`cmmvision.monitor.loop.Monitor.plan_ok`) refuses it.
        self.plan_ok: Callable[[Plan], str | None] | None = None
        self._journal = journal
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="guard-check")
        self._in_flight = 0  # jobs in the check thread (a world update, a long check)

    async def run_in_check_thread(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run ``fn(*args)`` in the check thread (never interleaved with a check)."""
        self._in_flight += 1
        try:
            return await asyncio.get_running_loop().run_in_executor(self._executor, fn, *args)
        finally:
            self._in_flight -= 1

    def close(self) -> None:
        """Release the check thread."""
        self._executor.shutdown(wait=False)

    def passed(self, s: SessionView, cmd: Command) -> None:
        """A command the decider allowed goes to the CMM (``s.state`` still before it)."""
        if cmd.name in ("ChangeTool", "SetTool") and s.facts.start_tool is None:
            # a change before the start tool's name was known: no later name is it
            s.facts.start_tool = s.state.tool or ""

    def new_state(self) -> MachineState:
        ab = self.world.probe.head_angles_deg if self.world is not None else (0.0, 0.0)
        length = self.engine.probe.total_length_mm if self.engine is not None else None
        return MachineState(home_tip_mm=None, head_angles_deg=ab, probe_length_mm=length,
                            known=False)

    def _tool_table(self, s: SessionView) -> dict[str, ProbeSpec]:
        """The geometry of every tool that may be mounted now (see :meth:`_active_probe`)."""
        if self.tools is not None:
            return self.tools
        table = {"NoTool": NO_PROBE, "BaseTool": NO_PROBE}
        start = s.facts.start_tool if s.facts.start_tool is not None else s.state.tool
        if self.world is not None:
            table["RefTool"] = self.world.probe
            if start:
                table[start] = self.world.probe
        return table

    def _active_probe(self, s: SessionView) -> ProbeSpec | None:
        """The active tool's geometry, None when not known.

        With named tools (the scene's ``[[tool]]``, ``--tool``) the active tool must
        be one of them (its name known).  Without, the scene's ``[probe]`` is the tool
        mounted when the session started, whatever its name; a change to another tool
        leaves no known geometry (motion refused).
        """
        st = s.state
        if s.facts.start_tool is None and st.tool is not None:
            s.facts.start_tool = st.tool
        if self.tools is not None:
            return None if st.tool is None else self.tools.get(st.tool)
        if s.facts.start_tool is None or st.tool == s.facts.start_tool:
            return self.world.probe if self.world is not None else None
        return self._tool_table(s).get(st.tool) if st.tool is not None else None

    def _motion_state(self, s: SessionView) -> MotionState:
        """The frozen state the motion model plans from (the tracker's, and the scene's
        travel, home and head)."""
        travel, home, head = self._limits
        if self.policy.home_pivot_mm is not None:
            home = tuple(float(v) for v in self.policy.home_pivot_mm)  # type: ignore[assignment]
        return s.state.motion_state(probe=self._active_probe(s), travel=travel,
                                    home_pivot_mm=home, head=head)

    async def _wait_fresh(self, wait_s: float) -> str | None:
        """:meth:`_stale`, polled for up to ``wait_s`` until the world is fresh."""
        why = self.stale()
        deadline = time.monotonic() + wait_s
        while why is not None and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
            why = self.stale()
        return why

    def stale(self) -> str | None:
        if self.world is None or self.engine is None:
            return "no collision world (no scene loaded)"
        if self.blind is not None:
            return f"monitor blind: {self.blind}"
        if self.world_ok is not None:
            try:
                why = self.world_ok()
            except Exception as exc:  # a broken hook fails closed
                why = f"world check failed: {exc}"
            if why:
                return str(why)
        return None

    async def decide(self, s: SessionView, cmd: Command, line: str) -> Decision:
        name = cmd.name
        policy = self.policy
        st = s.state
        # what a server would answer without moving: mirror it
        if not st.in_session:
            return mirror(507, name)
        if st.server_error:
            return mirror(514, name)
        if name in COMMANDS_14:
            try:
                parse_command(line, strict=True)
            except ParseError as exc:
                code = exc.code if exc.code in ERRORS else 8
                return mirror(code, name)
        if name in policy.allow:
            why = f"{name} passed unchecked (allowed by policy)"
            if name in COMMANDS_14:
                st.forget_position(why)
            else:  # a vendor command may change anything
                st.forget_machine(why)
            return Decision(True, "passed", f"{name} allowed unchecked by policy")
        if name == "EnableUser":
            if policy.allow_enable_user:
                return Decision(True, "passed", "EnableUser allowed by policy; the position "
                                                "is unknown until reported")
            return refuse(CODE_UNCHECKABLE, "EnableUser refused by policy: the guard cannot "
                                             "see the operator's moves")
        if policy.stale_wait_s > 0 and policy.query and self.stale() is not None \
                and (not st.missing() or await self._sync(s) is None) \
                and not st.position_known:
            await self._fetch(s, "position")  # a Get moves nothing; a monitor needs it
        stale = await self._wait_fresh(policy.stale_wait_s)
        if stale is not None:
            return refuse(CODE_STALE_WORLD, f"motion refused: {stale}")
        unknown = await self._sync(s) if st.missing() else None
        self._active_probe(s)  # the first tool name seen is the session's start tool
        if unknown is not None:
            if st.server_error:
                return mirror(514, name)
            if name == "Home" and policy.home_unchecked:
                return Decision(True, "passed", f"Home passed unchecked by policy: {unknown}")
            return refuse(CODE_STATE_UNKNOWN, f"{name} refused: {unknown}; the guard checks "
                                               "no move before it knows them")
        if name in ("ChangeTool", "SetTool") and policy.query:
            if self.tools is None and s.facts.start_tool is None and st.tool is None:
                await self._fetch(s, "tool")  # which tool the [probe] stands for
                self._active_probe(s)
            passed = await self._change_tool(s, cmd)
            if passed is not None:
                return passed
        # what the CMM checks before the arguments (its answer comes first): measuring
        # with a tool that cannot measure, motion before Home
        measures = name == "PtMeas" or (name.startswith("Scan") and not name.endswith("Hint"))
        if measures and _cannot_measure(st.tool):
            return mirror(1503, name)
        if st.homed is False and name in ("GoTo", "PtMeas", "AlignTool") or (
                st.homed is False and measures):
            return mirror(508, name)
        p: Plan | Unpredictable = Unpredictable(name, "not planned")
        for _ in range(6):
            p = plan(self._motion_state(s), cmd, tools=self._tool_table(s))
            if p:
                break
            assert isinstance(p, Unpredictable)
            need = p.need
            if need == "home":
                return refuse(CODE_HOME_UNKNOWN, f"Home refused: {p.reason}")
            if need == "probing" and _cannot_measure(st.tool):
                return mirror(1503, name)  # the CMM refuses it without moving
            if need is None:
                if st.homed is None and policy.query and name != "Home" and \
                        await self._fetch(s, "homed") and st.homed is False:
                    return mirror(508, name)  # before its arguments, the CMM says this
                if p.code in ERRORS:  # what the CMM itself answers, without moving
                    return mirror(p.code, name, reason=p.reason)
                return refuse(p.code, f"{name} refused: {p.reason} (allow it by name to "
                                       "pass it unchecked)" if p.code == CODE_UNCHECKABLE
                               else f"{name} refused: {p.reason}")
            fetched = policy.query and await self._fetch(s, need)
            if fetched:
                continue
            if st.server_error:
                return mirror(514, name)
            if name == "Home" and need == "position" and policy.home_unchecked:
                return Decision(True, "passed", "Home passed unchecked by policy: the "
                                                "position is unknown")
            code = {"position": CODE_UNKNOWN_POSITION, "probing": CODE_PROBING_UNKNOWN}.get(
                need, CODE_UNCHECKABLE)
            return refuse(code, f"{name} refused: {p.reason}")
        if not p:
            assert isinstance(p, Unpredictable)
            return refuse(CODE_UNCHECKABLE, f"{name} refused: {p.reason}")
        assert isinstance(p, Plan)
        if not p.moves:
            return Decision(True, "clear", f"{name}: no motion", plan=p)
        if self._in_flight == 0 and _short_plan(p):
            # a few straight moves (GoTo, Home) cost about 0.3 ms to check: on the event
            # loop itself, since a hop to the check thread and back costs more under load
            # (two thread wake-ups).  Nothing else uses the engine meanwhile: the check
            # thread is idle and cannot be given work while the loop is busy here
            return self._check(cmd, p)
        return await self.run_in_check_thread(self._check, cmd, p)

    async def _sync(self, s: SessionView) -> str | None:
        """Ask the CMM for the state a check needs and the guard does not know: the
        active coordinate system, its transformation, the tool, the head angles
        (with the position).  None when all are known now, else what is missing.

        Runs at the head of the queue (nothing of the client's is open at the CMM), on
        the guard's own tag; the answers are swallowed.  At session start, after a
        reconnect (a new connection starts with nothing known) and whenever the
        state was lost (a vendor command passed by policy, a tool change for the
        head angles).
        """
        st = s.state
        if not self.policy.query:
            return f"the machine state is not known ({', '.join(st.missing())}) and the " \
                   "guard may not ask the CMM (query off)"
        tag = self.policy.query_tag
        failed: dict[str, str] = {}
        for _ in range(6):
            need = [w for w in st.missing() if w not in failed]
            if not need:
                break
            what = need[0]
            if what == "csy":
                lines = [f"{tag} GetCoordSystem()"]
            elif what == "transform":
                lines = [f"{tag} GetCsyTransformation({st.csy})"]
            elif what == "tool":
                lines = [f"{tag} GetProp(Tool.Name())"]
            else:  # head angles, with the position when the CMM reports them together
                lines = [f"{tag} Get(X(), Y(), Z(), Tool.A(), Tool.B())",
                         f"{tag} GetProp(Tool.Alignment())"]
            why = ""
            for line in lines:
                why = await self._query(s, line)
                if what == "head" and "Get(" in line:
                    s.facts.head_items = not why  # False: this CMM reports no Tool.A/B in Get
                if why == "in error state" or (not why and what not in st.missing()):
                    break
            if why == "in error state":
                return "the CMM is in error state"
            if why or what in st.missing():
                failed[what] = why or "no usable answer"
                break  # the rest depends on it (a position needs its csy) or can wait
        if not failed:
            self._journal.event(f"machine state read from the CMM: csy {st.csy}, tool {st.tool}, "
                        f"head {st.head_angles_deg[0]:g}/{st.head_angles_deg[1]:g} deg")
            return None
        names = {"csy": "the active coordinate system", "transform":
                 f"the transformation of {st.csy}", "tool": "the active tool",
                 "head": "the head angles"}
        return "; ".join(f"{names[w]} could not be read from the CMM ({why})"
                         for w, why in failed.items())

    async def _query(self, s: SessionView, line: str) -> str:
        """One query of the guard's own; '' when answered, else why not (a failed
        query's error state is cleared at the CMM again)."""
        was_error = s.state.server_error
        try:
            lines = await s.ask(line)
        except TimeoutError:
            return "no answer"
        except ConnectionClosed:
            return "CMM connection lost"
        errors = [r.error for r in lines if r.kind == ERROR and r.error is not None]
        if any(e.code == 514 for e in errors):
            s.state.server_error = True  # the CMM is in error state: it says so
            return "in error state"
        if not was_error:
            await self._undo_query_error(s, lines)
        if errors:
            e = errors[0]
            return f"{e.code:04d} {e.text}"
        return ""

    async def _fetch(self, s: SessionView, what: str) -> bool:
        """Ask the CMM for the position or the probing distances; True when now known."""
        tag = self.policy.query_tag
        if what == "position":
            line = (f"{tag} Get(X(), Y(), Z(), Tool.A(), Tool.B())" if s.facts.head_items
                    else f"{tag} Get(X(), Y(), Z())")
        elif what == "probing":
            line = f"{tag} GetProp({', '.join(_PTMEAS_ITEMS)})"
        elif what == "csy":
            csy = s.state.csy
            line = (f"{tag} GetCoordSystem()" if csy is None
                    else f"{tag} GetCsyTransformation({csy})")
        elif what == "homed":
            line = f"{tag} IsHomed()"
        elif what == "tool":
            if s.state.tool is not None:
                return False  # known, and its geometry is not: asking again changes nothing
            line = f"{tag} GetProp(Tool.Name())"
        else:
            return False
        was_error = s.state.server_error
        try:
            lines = await s.ask(line)
        except (TimeoutError, ConnectionClosed):
            return False
        if any(r.kind == ERROR and r.error is not None and r.error.code == 514
               for r in lines):
            s.state.server_error = True  # the CMM is in error state: it says so
            return False
        if not was_error:
            await self._undo_query_error(s, lines)
        if what == "position":
            return s.state.position_known
        if what == "csy":
            return s.state.csy is not None and (
                s.state.csy == "MachineCsy" or s.state.csy in s.state.transforms)
        if what == "tool":
            return s.state.tool is not None
        if what == "homed":
            return s.state.homed is not None
        return s.state.probing.known

    async def _undo_query_error(self, s: SessionView, lines: list[Response]) -> None:
        """An error to the guard's own query must not leave the CMM in error state."""
        if not s.aborted and any(r.kind == ERROR and r.error is not None
                               and r.error.severity >= 2 for r in lines):
            with contextlib.suppress(TimeoutError, ConnectionClosed):
                await s.ask(f"{self.policy.query_tag} ClearAllErrors()")

    async def _change_tool(self, s: SessionView, cmd: Command) -> Decision | None:
        """Ask the CMM how a ``ChangeTool`` moves (``GetChangeToolAction``), for the model.

        Returns a decision only when the CMM does not know the tool (it refuses the
        change without moving: passed on for its own answer); None to plan it.
        """
        tool = next((a.value for a in cmd.args if isinstance(a, String)), None)
        if tool is None or tool in s.state.change_tool_actions:
            return None
        was_error = s.state.server_error
        try:
            lines = await s.ask(f'{self.policy.query_tag} GetChangeToolAction("{tool}")')
        except (TimeoutError, ConnectionClosed):
            lines = []
        failed = any(r.kind == ERROR for r in lines)
        if not was_error:
            await self._undo_query_error(s, lines)
        if failed:
            return Decision(True, "passed", f"{cmd.name}: the CMM does not know {tool!r} "
                                            "(it will refuse without moving)")
        return None

    def _check(self, cmd: Command, p: Plan) -> Decision:
        """Check a plan with the engine (runs in the worker thread): the verdict of
        :func:`cmmvision.monitor.plancheck.check_plan`, refused when the policy says so."""
        assert self.engine is not None
        if self.plan_ok is not None:
            try:
                why = self.plan_ok(p)
            except Exception as exc:  # a broken hook fails closed
                why = f"camera check failed: {exc}"
            if why:
                return refuse(CODE_STALE_WORLD, f"motion refused: {why}")
        res = check_plan(self.engine, p, clearance=self.policy.clearance)
        safety = self.engine.safety
        part, obj = res.pair
        clr = res.min_clearance_mm
        if res.status in self.policy.refuse and cmd.name in ("GoTo", "Home"):
            back = self._recovery(p)
            if back is not None and back.allowed:
                return Decision(True, "recovery", f"{back.reason}: {part} / {obj}", 0, 0,
                                clr, part, obj, p, res.check_ms)
        if res.status in self.policy.refuse:
            label = res.label or cmd.name
            text = (f"Predicted collision: {part or 'probe'} would hit {obj or 'an object'} "
                    f"({label}, clearance {max(clr, 0.0):.3f} mm < stop "
                    f"{safety.stop_mm:g} mm)" if res.status == "collision" else
                    f"Refused ({res.status}): {part} near {obj} ({label}, clearance "
                    f"{clr:.3f} mm; {res.reason})")
            text += _margin_note(res.margin_mm, obj)
            return Decision(False, res.status, text, CODE_COLLISION, 3,
                            0.0 if res.status == "collision" and clr > 0 and
                            res.contact is not None and res.contact.touching else clr,
                            part, obj, p, res.check_ms)
        reason = "clear" if res.status == "clear" else f"warn: {part} {clr:.3f} mm from {obj}"
        reason += _margin_note(res.margin_mm, obj)
        return Decision(True, res.status, reason, 0, 0, clr, part, obj, p, res.check_ms)

    def _recovery(self, plan: Plan) -> Verdict | None:
        """:func:`~cmmvision.monitor.policy.recovery_verdict` for a refused plan of
        straight segments (GoTo, Home) that starts within ``stop_mm``: the clearance at
        the start, one small step along, and its minimum over the rest of the path."""
        assert self.engine is not None
        steps = plan.steps
        if not steps or not all(isinstance(st, Segment) and st.kind == "move" for st in steps):
            return None  # head rotations and probing are not recoveries
        engine = self.engine
        within = engine.safety.clearance_mm
        first = steps[0]
        assert isinstance(first, Segment)

        def at(p: np.ndarray, ab: tuple[float, float]) -> float:
            c = engine.clearance(p, ab, within_mm=within)
            return 0.0 if c.in_contact else float(c.min_clearance_mm)

        start = at(first.start_mm, first.head_deg)
        if not start < engine.safety.stop_mm:
            return None
        d = first.end_mm - first.start_mm
        length = float(np.linalg.norm(d))
        if not length > 0.0:
            return None
        step = min(RECOVERY_STEP_MM, 0.5 * length)
        p1 = first.start_mm + d * (step / length)
        rest = math.inf
        legs = [(p1, first.end_mm, first.head_deg)] + [
            (st.start_mm, st.end_mm, st.head_deg) for st in steps[1:]
            if isinstance(st, Segment)]
        for a, b, ab in legs:
            mc = engine.check_move(a, b, ab, clearance=False)
            rest = min(rest, 0.0 if mc.contact is not None and mc.contact.touching
                       else float(mc.min_clearance_mm))
        return recovery_verdict(start, at(p1, first.head_deg), rest, engine.safety)


def _margin_note(margin_mm: float, obj: str | None) -> str:
    """`` (uncertainty margin 0.412 mm of fixture included)`` when the deciding object
    has a margin (its clearance is to the object grown by it), else ``""``."""
    if not margin_mm > 0:
        return ""
    return f" (uncertainty margin {margin_mm:.3f} mm of {obj or 'the object'} included)"
