"""The collision guard: an I++ DME proxy that refuses moves the world says would collide.

The guard sits between the measuring software (its client) and the CMM (its
server).  It is a server to the one and a client to the other
(docs/guard.md)::

    measuring software  --I++-->  Guard  --I++-->  CMM controller
                         <------         <------
                                   |
                     World + Engine (collision/), MachineState, policy

* **Forwarding.**  Every line it does not refuse goes on unchanged (the bytes
  received, CR LF re-appended); every CMM line comes back unchanged.
  :class:`~cmmvision.monitor.machine_state.MachineState` follows the state
  the geometry depends on from both directions.
* **Checks.**  Commands that can move the machine (GoTo, PtMeas, Home,
  ChangeTool, AlignTool, ReQualify, the scans except the hints, AlignPart,
  CenterPart, TiltPart, TiltCenterPart, the 2.x motion commands, and
  EnableUser by policy) are held until every earlier transaction still open
  at the CMM has completed (so the start position is the real one), then
  planned by the one motion model, :func:`cmmvision.motion.plan` (the path
  check's and the virtual CMM's too: head rotations to the indexed angles
  the head reaches, PtMeas approach, search to the end of the search
  distance and retract, Home, tool changes with the new tool's geometry,
  scans with their retract, all in the active coordinate system), and the
  plan checked by :func:`cmmvision.monitor.plancheck.check_plan` in a worker
  thread, so ``AbortE`` is never delayed: it is forwarded the moment it is
  read.  ``SetTool`` is checked too (the new tool is at the pivot).
* **Numbers and tools.**  What the model refuses is answered by the guard
  itself and never forwarded: a non-finite or absurd number (0509), a
  direction whose norm overflows (0509) or is below ``1e-9`` (1010), a target
  outside the machine's travel (1008), head angles outside the head's range
  (2505), an unreachable AlignTool (1502).  With named tools (the scene's
  ``[[tool]]``, ``tools``) motion with a tool not among them is refused; without,
  the scene's ``[probe]`` is the tool mounted at the session's start, and a
  change to any other tool is refused.  An exception in a check is a refusal
  (logged), so no command can wedge a session.
* **Refusals.**  A refused command is not forwarded; it is answered with its
  own tag: ``&``, ``! Error(3, 80xx, "Name", "...")`` (the text names the
  probe part, the object and the clearance), ``%``, in transaction order.
  The guard then behaves as a server in error state until ``ClearAllErrors``
  (or a new session): it answers 0514 to everything except
  ``GetErrStatusE``, ``GetXtdErrStatus``, ``ClearAllErrors``,
  ``StartSession``/``EndSession`` and ``AbortE``.
* **Fail closed.**  Motion is refused (with the reason) while there is no
  world, while the world is stale (:meth:`Guard.set_blind`, or a
  ``world_ok`` hook returning a reason), while the position is unknown and
  cannot be read, while the probing distances of a PtMeas are unknown, and
  for commands whose path cannot be predicted.  Unknown commands
  (vendor extensions included) are refused unless allowed by name.
* **State it cannot see.**  A CMM keeps its coordinate system, its tool and
  its head angles across sessions and guard restarts.  Before the first move
  of a session (and after anything that lost them: a new connection, a
  vendor command passed by policy, a tool change for the head angles) the
  guard asks for them on its own tag (:meth:`Guard._sync`: GetCoordSystem,
  GetCsyTransformation of the active system, GetProp(Tool.Name()),
  Get(X(), Y(), Z(), Tool.A(), Tool.B()) or GetProp(Tool.Alignment())) and
  refuses motion (8008) until it has them; the tracker follows every
  command that changes them from then on.
* **Floods.**  The client reader never waits: a command beyond
  ``max_pending`` waiting ones has its ``&`` delayed, beyond twice that it is
  answered "Buffer full" (class 2: error state) in its turn without being
  parsed, so an ``AbortE`` behind any number of commands is forwarded as
  soon as it is read (before the held commands are answered 0006).
* **Recovery.**  A GoTo or Home refused because it starts within ``stop_mm``
  (after a crash or a jog) is allowed, and logged as ``recovery``, when the
  clearance along it never falls below its start value
  (:func:`~cmmvision.monitor.policy.recovery_verdict`): the probe may back
  out; everything else stays refused.
* **Fresh data.**  When a move reaches the head of the queue and the
  position (or the probing distances, or a tool change's action) is not
  known, the guard asks the CMM itself with a tag of its own
  (:attr:`GuardPolicy.query_tag`): nothing else is open at that moment, so
  the tag cannot clash, and the answers are swallowed.
* **Mirroring.**  Where a server would refuse a motion command without
  moving (outside a session: 0507; in error state: 0514; a malformed line:
  its parse error), the guard answers exactly that itself, so the client
  sees the same answers with and without the guard.

Decisions go to a JSON-lines log (one object per checked command, flushed at
once, kept across client and CMM disconnects), to :attr:`Guard.stats`, and to
Rerun through :class:`~cmmvision.viz.rerun_log.Recorder`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import re
import time
from collections import Counter, deque
from collections.abc import Awaitable, Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Final

import numpy as np

from cmmvision.collision.engine import Engine
from cmmvision.collision.probe import ProbeSpec
from cmmvision.collision.world import World
from cmmvision.exceptions import ConnectionClosed
from cmmvision.fileio import open_live_log
from cmmvision.ippdme.errors import ERRORS
from cmmvision.ippdme.protocol import (
    ACK,
    COMMANDS_14,
    DATA,
    DONE,
    ERROR,
    EVENT_TAG,
    MOVING_COMMANDS,
    Arg,
    Command,
    Error,
    ParseError,
    Response,
    String,
    format_response,
    parse_command,
    parse_response,
)
from cmmvision.ippdme.transport import DEFAULT_PORT, FramingError, LineStream, open_connection
from cmmvision.monitor.machine_state import MachineState
from cmmvision.monitor.plancheck import check_plan
from cmmvision.monitor.policy import RECOVERY_STEP_MM, CommandedLegs, Verdict, recovery_verdict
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
from cmmvision.viz import paths
from cmmvision.viz.rerun_log import (
    Recorder,
    log_event,
    log_move,
    log_objects,
    log_probe,
    log_probe_pose,
    log_refused,
    log_table,
)

__all__ = ["GuardPolicy", "Guard", "GuardStats", "Decision", "Segment",
           "CODE_COLLISION", "CODE_UNKNOWN_POSITION", "CODE_STALE_WORLD", "CODE_UNCHECKABLE",
           "CODE_PROBING_UNKNOWN", "CODE_HOME_UNKNOWN", "CODE_UNKNOWN_COMMAND",
           "CODE_STATE_UNKNOWN", "GUARD_CODES"]

log = logging.getLogger(__name__)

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

#: Commands answered in error state (the others get 0514), as the server does.
ERROR_STATE_ALLOWED: Final = frozenset({"GetErrStatusE", "GetXtdErrStatus", "ClearAllErrors",
                                        "EndSession", "StartSession", "AbortE"})
#: Motion whose path cannot be predicted (the motion model says so): refused unless
#: allowed by name.
UNPREDICTABLE: Final = frozenset({
    "ReQualify", "ScanOnCurve", "ScanInPlaneEndIsSphere", "ScanInPlaneEndIsPlane",
    "ScanInPlaneEndIsCyl", "ScanInCylEndIsSphere", "ScanInCylEndIsPlane", "AlignPart",
    "CenterPart", "TiltPart", "TiltCenterPart", "Step", "GoToOnCircle", "GoToOnSpiral",
    "PtMeasSelfCenter", "PtMeasSelfCenterLocked", "ScanOnHelix", "DataAcquire",
})
#: Commands held for a decision in their turn (the rest are relayed).
_HELD: Final = MOVING_COMMANDS | {"EnableUser", "SetTool"}
#: Lines a task handles in a row before it lets the others (the client reader) run.
_YIELD_EVERY: Final = 16
#: The tag and command name of a line (read without parsing it: the flood path).
_TAG_NAME: Final = re.compile(r"(\d{5}) (?:([A-Za-z][A-Za-z0-9.]*)\()?")
_PTMEAS_ITEMS: Final = ("Tool.PtMeasPar.Approach()", "Tool.PtMeasPar.Search()",
                        "Tool.PtMeasPar.Retract()")


_TAG_SPACE: Final = re.compile(r"(?:\d{5}|E\d{4}) ", re.ASCII)


class _Parsed:
    """The guard's parser of the lines it relays, with the bodies of recent lines kept.

    A client repeats its queries (``Get(X(), Y(), Z())``, ``GetErrStatusE()``) and a
    CMM standing still answers them alike, so the text after the tag decides the
    parse: a line seen before costs a dict lookup instead of the grammar (most of
    the guard's pass-through latency).  ``&`` and ``%`` need no grammar at all.  Only
    lines that parsed are kept (an error is raised by the grammar each time); the
    tag is validated on every line; at most ``size`` bodies, then it starts afresh.
    """

    __slots__ = ("size", "_commands", "_data")

    def __init__(self, size: int = 1024) -> None:
        self.size = size
        self._commands: dict[str, tuple[bool, str, tuple[Arg, ...]]] = {}
        self._data: dict[str, Response] = {}

    def command(self, line: str) -> Command:
        """:func:`parse_command` (not strict)."""
        tag = line[:5]
        event = tag[:1] == "E"
        if _TAG_SPACE.match(line) is not None and tag not in ("00000", EVENT_TAG):
            hit = self._commands.get(line[5:])
            if hit is not None and hit[0] == event:
                return Command(tag, hit[1], hit[2])
        cmd = parse_command(line, strict=False)
        if len(self._commands) >= self.size:
            self._commands.clear()
        self._commands[line[5:]] = (event, cmd.name, cmd.args)
        return cmd

    def response(self, line: str) -> Response:
        """:func:`parse_response` (not strict)."""
        if _TAG_SPACE.match(line) is not None:
            kind = line[6:7]
            if len(line) == 7 and kind in (ACK, DONE):
                return Response(line[:5], kind)
            if kind == DATA:
                hit = self._data.get(line[5:])
                if hit is not None:
                    return Response(line[:5], DATA, hit.payload)
        resp = parse_response(line, strict=False)
        if resp.kind == DATA:
            if len(self._data) >= self.size:
                self._data.clear()
            self._data[line[5:]] = resp
        return resp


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


def _refuse(code: int, reason: str, **kw: Any) -> Decision:
    return Decision(False, "refused" if code != CODE_COLLISION else "collision", reason,
                    code, **kw)


def _server_refuses(reason: str) -> Decision:
    """Passed on unchecked because the CMM must refuse it without moving."""
    return Decision(True, "passed", reason)


def _mirror(code: int, name: str, *, reason: str | None = None) -> Decision:
    """Answered as the server would (it refuses without moving); with a ``reason``: a
    command the motion model refuses with that server's code (a bad number, a zero
    direction, a target outside the travel ...), status ``refused``."""
    err = ERRORS[code]
    if reason is not None:
        return Decision(False, "refused", f"{reason} (answered {code:04d} {err[1]})", code,
                        err[0], mirror=True)
    return Decision(False, "mirrored", f"answered as the CMM would: {code:04d} {err[1]}",
                    code, err[0], mirror=True)


# -------------------------------------------------------------------- stats


@dataclass
class GuardStats:
    """Counters of a guard (all connections)."""

    connections: int = 0
    commands: int = 0
    forwarded: int = 0
    moves_checked: int = 0
    refused: int = 0
    mirrored: int = 0
    aborts: int = 0
    recoveries: int = 0
    queries: int = 0
    framing_errors: int = 0
    overflows: int = 0
    reasons: Counter[str] = field(default_factory=Counter)
    check_ms: deque[float] = field(default_factory=lambda: deque(maxlen=1000))

    def to_json(self) -> dict[str, Any]:
        ms = sorted(self.check_ms)
        return {"connections": self.connections, "commands": self.commands,
                "forwarded": self.forwarded, "moves_checked": self.moves_checked,
                "refused": self.refused, "mirrored": self.mirrored, "aborts": self.aborts,
                "recoveries": self.recoveries,
                "queries": self.queries, "framing_errors": self.framing_errors,
                "overflows": self.overflows,
                "reasons": dict(self.reasons),
                "median_check_ms": ms[len(ms) // 2] if ms else None}


# ---------------------------------------------------------------- the proxy

CmmFactory = Callable[[], Awaitable[LineStream]]


@dataclass
class _Entry:
    """A client transaction in order: forwarded (open at the CMM) or answered locally."""

    tag: str
    forwarded: bool
    lines: list[str] = field(default_factory=list)  # local: the ! and % still to send


class _Held:
    """The command the worker is deciding (for AbortE to answer with 0006)."""

    def __init__(self, cmd: Command) -> None:
        self.cmd = cmd
        self.aborted = False


class _Session:
    """One client connection and its CMM connection."""

    def __init__(self, guard: Guard, client: LineStream) -> None:
        self.guard = guard
        self.client = client
        self.cmm: LineStream | None = None
        self.cmm_lost: str | None = None
        self.state = guard._new_state()
        self.order: deque[_Entry] = deque()
        self.idle = asyncio.Event()
        self.idle.set()
        # unbounded: the reader never waits for the worker (an AbortE behind a flood is
        # read at once); past ``max_pending`` commands a line is answered "Buffer full"
        self.inbox: asyncio.Queue[tuple[Command, str] | tuple[str, Error]] = asyncio.Queue()
        self.refusing: str | None = None
        self.swallow_ack: set[str] = set()
        self.acked: set[str] = set()
        self.awaiting_ack: set[str] = set()  # forwarded; the CMM's & not seen yet
        self.open_events: dict[str, str] = {}  # forwarded E-tag commands without %
        self.error_tag: str | None = None
        self.held: _Held | None = None
        self.waiting = False  # the worker waits for the next command (none is queued)
        self.query: tuple[str, asyncio.Future[list[Response]], list[Response]] | None = None
        self.closed = False
        #: The tool mounted when the session started (the scene's [probe] without named
        #: tools); "" when a change passed before its name was known.
        self.start_tool: str | None = None
        # forwarded moves still open at the CMM: tag -> their straight legs (ends, probing)
        self.commanded: dict[str, list[tuple[np.ndarray, np.ndarray, bool]]] = {}
        self.standing_mm: np.ndarray | None = None  # where the last move was reported done
        #: whether this CMM reports Tool.A/B in Get (None: not tried yet)
        self.head_items: bool | None = None
        #: the CMM reader and the worker (cancelled when the client goes)
        self.tasks: list[asyncio.Task[None]] = []

    # ---------------------------------------------------------- output
    def send(self, line: str) -> None:
        if self.closed:
            return
        try:
            self.client.write_raw(line.encode("ascii") + b"\r\n")
        except ConnectionClosed:
            self.closed = True

    def _flush(self) -> None:
        while self.order and not self.order[0].forwarded:
            entry = self.order.popleft()
            for line in entry.lines:
                self.send(line)
        if not self.order:
            self.idle.set()

    def local(self, tag: str, error: Error | None, *, data: Sequence[str] = ()) -> None:
        """Answer a normal-tag command locally, in transaction order (with its ``&``
        unless the guard acknowledged it on receipt)."""
        if tag in self.acked:
            self.acked.discard(tag)
        else:
            self.send(f"{tag} {ACK}")
        lines = [f"{tag} {DATA} {d}" for d in data]
        if error is not None:
            lines.append(format_response(Response(tag, ERROR, error)))
        lines.append(f"{tag} {DONE}")
        self.order.append(_Entry(tag, False, lines))
        self.idle.clear()
        self._flush()

    def local_event(self, tag: str, error: Error | None, data: Sequence[str] = ()) -> None:
        """Answer an E-tag command locally (event lines may go at any time)."""
        self.send(f"{tag} {ACK}")
        for d in data:
            self.send(f"{tag} {DATA} {d}")
        if error is not None:
            self.send(format_response(Response(tag, ERROR, error)))
        self.send(f"{tag} {DONE}")

    def enter_error_state(self, reason: str) -> None:
        """The guard's own error state (a server's, mirrored): 0514 until ClearAllErrors."""
        if self.state.in_session:
            self.refusing = reason

    def forward(self, cmd: Command, line: str, **state_kw: Any) -> bool:
        """Pass a command line to the CMM unchanged; False when the CMM is gone."""
        if self.cmm is None or self.cmm_lost is not None:
            return False
        try:
            self.cmm.write_raw(line.encode("ascii") + b"\r\n")
        except ConnectionClosed as exc:
            self._lose_cmm(str(exc))
            return False
        self.state.command(cmd, **state_kw)
        self.guard.stats.forwarded += 1
        if cmd.is_event:
            self.open_events[cmd.tag] = cmd.name
        else:
            if cmd.tag in self.acked:
                self.acked.discard(cmd.tag)
                self.swallow_ack.add(cmd.tag)  # the client had its & from the guard
            else:
                self.awaiting_ack.add(cmd.tag)
            self.order.append(_Entry(cmd.tag, True))
            self.idle.clear()
        return True

    def fail_pending(self) -> None:
        """AbortE: every command the guard holds would have been pending at a server,
        which answers each with 0006."""
        held = self.held
        if held is not None and not held.aborted:
            held.aborted = True
            self.local(held.cmd.tag, Error.from_code(6, held.cmd.name))
        while not self.inbox.empty():
            item = self.inbox.get_nowait()
            if isinstance(item[1], Error):
                tag, err = item[0], item[1]
                assert isinstance(tag, str)
                self.local(tag, Error.from_code(6, err.method))
            else:
                cmd = item[0]
                assert isinstance(cmd, Command)
                self.local(cmd.tag, Error.from_code(6, cmd.name))

    def _lose_cmm(self, why: str) -> None:
        if self.cmm_lost is not None:
            return
        self.cmm_lost = why or "CMM connection lost"
        self.commanded.clear()
        self.standing_mm = None
        self.state.forget_position(f"CMM connection lost ({self.cmm_lost})")
        self.guard._event(f"CMM connection lost: {self.cmm_lost}", level="ERROR")
        err = Error.from_code(503, "Guard")
        for tag in list(self.open_events):  # E-tag work open at the CMM
            self.send(format_response(Response(tag, ERROR, err)))
            self.send(f"{tag} {DONE}")
        self.open_events.clear()
        for entry in list(self.order):
            if entry.forwarded:
                entry.forwarded = False
                entry.lines = [format_response(Response(entry.tag, ERROR, err)),
                               f"{entry.tag} {DONE}"]
                if entry.tag in self.awaiting_ack:
                    self.awaiting_ack.discard(entry.tag)
                    self.send(f"{entry.tag} {ACK}")
        if self.query is not None and not self.query[1].done():
            self.query[1].set_exception(ConnectionClosed(self.cmm_lost))
        self._flush()

    # ------------------------------------------------------- client side
    async def client_reader(self) -> None:
        """Read the client's lines; never waits for the worker, the CMM or the client.

        E-tag commands (``AbortE``) are acted on the moment they are read.  A normal
        command is queued for the worker, acknowledged on receipt while fewer than
        ``max_pending`` wait; beyond that its ``&`` is delayed until its turn (the
        flow control of a busy server [S 6.2.3]: a client that waits for each ``&``
        stops there).  With twice ``max_pending`` waiting, a further command is not
        even parsed: in its turn it gets ``&``,
        ``! Error(2, 0000, ..., "Buffer full")`` and ``%`` (the guard is then in error state, so
        the client cannot go on with a gap in its program).  A client that piles up
        more than ``max_backlog`` unanswered lines, or leaves ``max_unsent`` bytes of
        answers unread, is disconnected (its CMM connection closes with it).
        """
        client = self.client
        guard = self.guard
        while True:
            try:
                line = await client.read_line()
            except FramingError as exc:
                guard.stats.framing_errors += 1
                self._bad_line(exc.tag, Error.from_code(7, "Framing"))
                continue
            except ConnectionClosed:
                return
            guard.stats.commands += 1
            if self._flooded():
                return
            waiting = self.inbox.qsize()
            if line[:1] != "E" and waiting >= 2 * guard.max_pending:
                self._overflow(line)
                continue
            try:
                cmd = guard.parsed.command(line)
            except ParseError as exc:
                # answered as a NIST-strict server answers (its error number)
                strict_exc = _strict_error(line) or exc
                code = strict_exc.code if strict_exc.code in ERRORS else 8
                self._bad_line(strict_exc.tag, Error.from_code(
                    code, strict_exc.name or "Parser", severity=2 if code == 1 else None))
                continue
            if cmd.is_event:
                self._fast(cmd, line)
                continue
            # the CMM's own ack is passed on (so the client keeps the CMM's pace; a move
            # is acknowledged once checked and passed on: the flow control of a busy
            # server [S 6.2.3]); a command that arrives while the guard holds another
            # is acknowledged on receipt, as a server acknowledges what it queues
            if self.waiting and self.idle.is_set() and not waiting and \
                    cmd.name not in _HELD and self.refusing is None and self.cmm_lost is None:
                # its turn is now (nothing queued or open, the worker idle): relayed at
                # once, which saves the hop through the worker (the pass-through latency);
                # in a burst the next lines queue behind it as before
                self._relay(cmd, line)
                continue
            if (self.held is not None or waiting) and waiting < guard.max_pending:
                self.acked.add(cmd.tag)
                self.send(f"{cmd.tag} {ACK}")
            self.inbox.put_nowait((cmd, line))

    def _overflow(self, line: str) -> None:
        """A normal command beyond ``2 max_pending`` waiting ones: "Buffer full" in its
        turn (not parsed: a flood costs the reader a few microseconds a line)."""
        self.guard.stats.overflows += 1
        m = _TAG_NAME.match(line)
        if m is None or m.group(1) == "00000":
            self._bad_line(None, Error.from_code(1, "Parser", severity=2))
            return
        tag, name = m.group(1), m.group(2) or "Guard"
        self.inbox.put_nowait((tag, Error.from_code(0, name, severity=2)))

    def _flooded(self) -> bool:
        """Disconnect a client that does not wait for answers at all (True: dropped)."""
        guard = self.guard
        backlog = self.inbox.qsize()
        unsent = self.client.write_buffer_size()
        if backlog <= guard.max_backlog and unsent <= guard.max_unsent:
            return False
        why = (f"{backlog} commands waiting" if backlog > guard.max_backlog
               else f"{unsent} bytes of answers unread")
        guard._event(f"client {self.client.peer} disconnected: it floods the guard ({why})",
                     level="ERROR")
        self.client.abort()
        return True

    def _bad_line(self, tag: str | None, error: Error) -> None:
        """A line that did not parse: answered as the server would; never forwarded."""
        if tag is None:
            self.send(format_response(Response(EVENT_TAG, ERROR, error)))
            return
        if tag.startswith("E"):
            self.local_event(tag, error)
            self.enter_error_state(f"bad line ({error.code:04d})")
            return
        self.acked.add(tag)
        self.send(f"{tag} {ACK}")
        self.inbox.put_nowait((tag, error))

    def _fast(self, cmd: Command, line: str) -> None:
        """E-tag commands: never queued behind a move being decided."""
        guard = self.guard
        name = cmd.name
        if name == "AbortE":
            guard.stats.aborts += 1
            # to the CMM first: answering what the guard holds (0006 each) comes after
            forwarded = self.forward(cmd, line)
            self._abort_pending()
            self.state.abort()
            guard._event("AbortE forwarded", level="WARN")
            if not forwarded:
                self.local_event(cmd.tag, None)
            return
        if name == "GetErrStatusE" and self.refusing is not None:
            self.local_event(cmd.tag, None, data=("ErrStatus(1)",))
            return
        if self.refusing is not None and name not in ERROR_STATE_ALLOWED:
            self.local_event(cmd.tag, Error.from_code(514, name))
            return
        if name not in COMMANDS_14 and name not in guard.policy.allow:
            guard._decided(self, cmd, _refuse(
                CODE_UNKNOWN_COMMAND, f"unknown command {name} refused by the guard "
                                      "(it cannot know whether it moves the machine)"))
            self.local_event(cmd.tag, guard._error(cmd, CODE_UNKNOWN_COMMAND,
                                                   f"Unknown command {name} refused by the "
                                                   "guard"))
            self.enter_error_state("unknown command")
            return
        if not self.forward(cmd, line):
            self.local_event(cmd.tag, Error.from_code(503, name))

    def _abort_pending(self) -> None:
        """AbortE: what the guard still holds is aborted as a server would (0006)."""
        self.fail_pending()

    # ------------------------------------------------------------ worker
    async def worker(self) -> None:
        n = 0
        while True:
            n += 1
            if n % _YIELD_EVERY == 0:
                await asyncio.sleep(0)  # a burst never keeps the reader from an AbortE
            self.waiting = True
            try:
                item = await self.inbox.get()
            finally:
                self.waiting = False
            if isinstance(item[1], Error):
                tag, err = item[0], item[1]
                assert isinstance(tag, str)
                self.local(tag, err)
                if err.severity >= 2:
                    self.enter_error_state(f"bad line ({err.code:04d})")
                continue
            cmd, line = item[0], item[1]
            assert isinstance(cmd, Command) and isinstance(line, str)
            name = cmd.name
            if self.refusing is not None and name not in ERROR_STATE_ALLOWED:
                self.local(cmd.tag, Error.from_code(514, name))
                continue
            if self.cmm_lost is not None and not (name == "StartSession"
                                                  and await self.reconnect()):
                self.local(cmd.tag, Error.from_code(503, name))
                continue
            if name in _HELD:
                await self._move(cmd, line)
                continue
            self._relay(cmd, line)

    def _relay(self, cmd: Command, line: str) -> None:
        """A command that moves nothing, in its turn: passed on (an unknown one refused)."""
        guard = self.guard
        name = cmd.name
        if name not in COMMANDS_14 and name not in guard.policy.allow:
            d = _refuse(CODE_UNKNOWN_COMMAND,
                        f"unknown command {name} refused by the guard (it cannot know "
                        "whether it moves the machine)")
            guard._decided(self, cmd, d)
            self.local(cmd.tag, guard._error(cmd, d.code, _short(d.reason)))
            self.enter_error_state(d.reason)
            return
        if name in ("ClearAllErrors", "StartSession", "EndSession"):
            self.refusing = None
        if not self.forward(cmd, line):
            self.local(cmd.tag, Error.from_code(503, name))
        elif name not in COMMANDS_14:  # allowed by name: it may have changed anything
            self.state.forget_machine(f"{name} passed unchecked (allowed by policy)")

    async def _move(self, cmd: Command, line: str) -> None:
        guard = self.guard
        held = _Held(cmd)
        self.held = held
        try:
            await self.idle.wait()  # the head of the queue: the start position is real
            if held.aborted:
                return
            try:
                decision = await guard._decide(self, cmd, line)
            except Exception as exc:  # no command can wedge a session: fail closed
                log.exception("guard: the check of %s failed", cmd.name)
                decision = _refuse(CODE_UNCHECKABLE, f"{cmd.name} refused: the check failed "
                                                     f"({type(exc).__name__}: {exc})")
            if held.aborted:
                return
            self.held = None  # decided: from here on answered below, not by fail_pending
            guard._decided(self, cmd, decision)
            if decision.allowed:
                target = decision.plan.end_mm if decision.plan is not None else None
                angles = decision.plan.after.head_deg if decision.plan is not None else None
                if cmd.name in ("ChangeTool", "SetTool") and self.start_tool is None:
                    # a change before the start tool's name was known: no later name is it
                    self.start_tool = self.state.tool or ""
                legs = _legs(decision.plan)
                if legs:
                    self.commanded[cmd.tag] = legs
                    self.standing_mm = None
                if not self.forward(cmd, line, target_mm=target, head_angles_deg=angles):
                    self.commanded.pop(cmd.tag, None)
                    self.local(cmd.tag, Error.from_code(503, cmd.name))
                return
            if decision.mirror:
                err = Error.from_code(decision.code, cmd.name)
                self.local(cmd.tag, err)
                if err.severity >= 2 and decision.code != 514:
                    self.enter_error_state(f"{cmd.name}: {err.text}")
                return
            self.local(cmd.tag, guard._error(cmd, decision.code, _short(decision.reason),
                                             severity=decision.severity))
            if decision.severity >= 2:
                self.enter_error_state(decision.reason)
        finally:
            self.held = None

    # ------------------------------------------------------- CMM side
    async def cmm_reader(self) -> None:
        assert self.cmm is not None
        cmm = self.cmm
        n = 0
        while True:
            n += 1
            if n % _YIELD_EVERY == 0:
                await asyncio.sleep(0)  # a burst never keeps the reader from an AbortE
            try:
                line = await cmm.read_line()
            except FramingError as exc:
                log.warning("guard: dropped a bad line from the CMM: %s", exc)
                continue
            except ConnectionClosed as exc:
                self._lose_cmm(str(exc))
                return
            try:
                resp = self.guard.parsed.response(line)
            except ParseError:
                self.send(line)  # not ours to judge: pass it through untouched
                continue
            if resp.kind == ACK:
                if resp.tag in self.swallow_ack:
                    self.swallow_ack.discard(resp.tag)
                    continue
                self.awaiting_ack.discard(resp.tag)
            q = self.query
            if q is not None and resp.tag == q[0]:
                q[2].append(resp)
                self.state.response(resp)
                if resp.kind == DONE and not q[1].done():
                    q[1].set_result(q[2])
                continue
            self.send(line)
            was_error = self.state.server_error
            self.state.response(resp)
            if not was_error and self.state.server_error:
                self.error_tag = resp.tag  # this transaction put the CMM in error state
            if resp.kind == DONE:
                self.swallow_ack.discard(resp.tag)
                self.awaiting_ack.discard(resp.tag)
                self.open_events.pop(resp.tag, None)
                if resp.tag[0] != "E":
                    self._completed(resp.tag)
                if resp.tag == self.error_tag:
                    # what the guard still holds is decided when its turn comes: in
                    # error state that is the server's own 0514 (mirrored)
                    self.error_tag = None
            with contextlib.suppress(ConnectionClosed):
                await self.client.drain()

    def _completed(self, tag: str) -> None:
        legs = self.commanded.pop(tag, None)
        if legs and not self.commanded and self.state.position_known:
            # the CMM reported the move done: the machine stands at its position
            self.standing_mm = np.asarray(self.state.position_mm, dtype=np.float64).copy()
        for entry in self.order:
            if entry.forwarded and entry.tag == tag:
                self.order.remove(entry)
                break
        self._flush()
        if self.state.position_known:
            self.guard._position(self.state.position_mm, self.state.head_angles_deg)

    async def reconnect(self) -> bool:
        """Connect to the CMM again after the connection was lost (on the client's
        ``StartSession``: a new CMM connection has no session).  Nothing is known
        about the machine on the new connection: the state is read again before
        the next move.  False when the CMM cannot be reached (the client gets 0503)."""
        guard = self.guard
        try:
            async with asyncio.timeout(guard.policy.query_timeout_s):
                cmm = await guard._connect_cmm()
        except (OSError, TimeoutError, ConnectionClosed) as exc:
            guard._event(f"CMM reconnect failed: {exc}", level="ERROR")
            return False
        old, self.cmm = self.cmm, cmm
        self.cmm_lost = None
        self.state = guard._new_state()
        self.swallow_ack.clear()
        self.awaiting_ack.clear()
        self.open_events.clear()
        self.error_tag = None
        self.head_items = None
        self.tasks.append(asyncio.get_running_loop().create_task(self.cmm_reader()))
        if old is not None:
            with contextlib.suppress(Exception):
                await old.aclose()
        guard._event("CMM connection re-established: the machine state is read again "
                     "before the next move")
        return True

    async def ask(self, line: str) -> list[Response]:
        """Send the guard's own query (nothing else is open) and wait for its lines."""
        assert self.cmm is not None
        fut: asyncio.Future[list[Response]] = asyncio.get_running_loop().create_future()
        cmd = parse_command(line, strict=False)
        self.query = (cmd.tag, fut, [])
        self.state.command(cmd)
        self.guard.stats.queries += 1
        try:
            self.cmm.write_raw(line.encode("ascii") + b"\r\n")
            async with asyncio.timeout(self.guard.policy.query_timeout_s):
                return await fut
        finally:
            self.query = None


def _strict_error(line: str) -> ParseError | None:
    """The error a NIST-strict server reports for ``line`` (None if it parses)."""
    try:
        parse_command(line, strict=True)
    except ParseError as exc:
        return exc
    return None


def _cannot_measure(tool: str | None) -> bool:
    """Tools a server refuses to measure with (1503 / 0507) [S 6.3.2.14]."""
    return tool in ("NoTool", "UnDefTool", "BaseTool")


def _legs(plan: Plan | None) -> list[tuple[np.ndarray, np.ndarray, bool]]:
    """A plan's straight legs in order: (start, end, whether the tip may touch)."""
    if plan is None:
        return []
    return [(np.asarray(st.start_mm, dtype=np.float64), np.asarray(st.end_mm, dtype=np.float64),
             st.kind in ("search", "slide", "retract"))
            for st in plan.steps if isinstance(st, Segment) and st.kind != "place"]


def _short(text: str) -> str:
    """An error text the wire accepts: printable, no double quotes, at most 200 chars."""
    out = "".join(c if 32 <= ord(c) <= 126 and c != '"' else "'" for c in text)
    return out[:200] or "refused"


class Guard:
    """The I++ DME collision guard (see the module docstring).

    Parameters
    ----------
    world : World or None
        The live collision world (``None``: no scene; motion is refused).
    engine : Engine, optional
        Default ``Engine(world)``.  Used from one worker thread only.
    cmm : (host, port), "host:port", or async callable returning a LineStream
        The CMM to connect to for each client connection.
    policy : GuardPolicy, optional
    recorder : Recorder, optional
        Rerun logging (probe position on ``cmm_time``, checked moves coloured
        by status, refusals as events).
    log_path : str or Path, optional
        JSON-lines decision log (appended, flushed after every line).
    world_ok : callable returning None or a reason, optional
        Asked before every check; a reason (e.g. ``"camera blind"``) refuses motion.
    tools : mapping of str to ProbeSpec or None, optional
        The geometry of each tool the CMM may mount (``None``: no probe).  The
        active tool follows ChangeTool / SetTool (and is asked for with
        ``GetProp(Tool.Name())`` when unknown); motion with a tool not in the
        mapping is refused.  ``RefTool`` defaults to the first tool, ``NoTool``
        to a stub at the head.  Without a mapping the scene's probe stands for
        every tool.
    max_pending : int
        Commands queued behind the one being decided and acknowledged on receipt;
        up to as many again are queued with their ``&`` delayed, and a further one
        is answered ``Error(2, 0000, ..., "Buffer full")`` in its turn (reading never
        pauses, so an ``AbortE`` is never held up by a flood).
    max_backlog : int
        Unanswered lines (queued or "Buffer full") beyond which a flooding client is
        disconnected.
    max_unsent : int
        Bytes of answers a client leaves unread before it is disconnected.

    Notes
    -----
    Checks run in one worker thread (so the event loop keeps reading and
    ``AbortE`` is never delayed); the engine is used from that thread only.
    The world may be updated from the event loop meanwhile (the live
    monitor): the engine reads the objects once per query, under the GIL, and
    sees either the old or the new pose of an object.

    Examples
    --------
    >>> guard = Guard(world, cmm=("127.0.0.1", 1295))              # doctest: +SKIP
    >>> await guard.serve(("127.0.0.1", 1294))                     # doctest: +SKIP
    """

    def __init__(self, world: World | None, engine: Engine | None = None,
                 cmm: tuple[str, int] | str | CmmFactory = ("127.0.0.1", DEFAULT_PORT), *,
                 policy: GuardPolicy | None = None, recorder: Recorder | None = None,
                 log_path: str | Path | None = None,
                 world_ok: Callable[[], str | None] | None = None,
                 tools: Mapping[str, ProbeSpec | None] | None = None,
                 max_pending: int = 64, max_backlog: int = 100_000,
                 max_unsent: int = 64 << 20) -> None:
        declared: dict[str, ProbeSpec | None] = dict(world.tools) if world is not None else {}
        if tools is not None:
            declared.update(tools)
        #: Named tool geometries (scene ``[[tool]]`` and ``tools``), None without any.
        self.tools = tools_table(declared) if declared else None
        self._limits = scene_limits(world) if world is not None else (None, None, Head())
        self.world = world
        self.engine = engine if engine is not None or world is None else Engine(world)
        self.policy = policy or GuardPolicy()
        self.recorder = recorder or Recorder.disabled()
        self.world_ok = world_ok
        self.max_pending = int(max_pending)
        self.max_backlog = int(max_backlog)
        self.max_unsent = int(max_unsent)
        self.stats = GuardStats()
        #: The parser of relayed lines (recent bodies kept: the pass-through latency).
        self.parsed = _Parsed()
        self._blind: str | None = None
        self._cmm = cmm
        self._lock = asyncio.Lock()
        self._session: _Session | None = None
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="guard-check")
        self._t0 = time.monotonic()
        self._moves = 0
        self._log: IO[str] | None = None
        self.log_path = None if log_path is None else Path(log_path)
        if self.log_path is not None:
            self._log = open_live_log(self.log_path)
        if world is not None:
            self._log_scene(world)

    # --------------------------------------------------------------- hooks
    def set_blind(self, reason: str) -> None:
        """Mark the world stale (the monitor is blind): motion is refused with ``reason``."""
        self._blind = str(reason) or "monitor blind"
        self._event(f"world stale: {self._blind}", level="WARN")

    async def update_world(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run ``fn(*args)`` (a change to the collision world) in the guard's check
        thread, so that it never interleaves with a move check."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, fn, *args)

    def clear_blind(self) -> None:
        """The world is live again."""
        if self._blind is not None:
            self._event("world live again")
        self._blind = None

    @property
    def blind(self) -> str | None:
        """Why the world is stale, or None."""
        return self._blind

    def commanded_legs(self) -> CommandedLegs | None:
        """The straight legs of the moves passed on and still open at the CMM, in
        command order: where each starts and stands still (machine coordinates,
        mm) and whether the tip may touch on it; with none open, where the CMM
        reported the last one done (None: nothing known).  The live monitor
        cuts its braking envelope at the end of the leg the machine is on
        (:func:`cmmvision.monitor.policy.commanded_stop`)."""
        s = self._session
        if s is None:
            return None
        if not s.commanded:
            if s.standing_mm is None:
                return None
            empty = np.zeros((0, 3))
            return CommandedLegs(empty, empty, (), standing_mm=s.standing_mm.copy())
        legs = [leg for legs in s.commanded.values() for leg in legs]
        return CommandedLegs(np.vstack([a for a, _, _ in legs]),
                             np.vstack([b for _, b, _ in legs]), tuple(t for _, _, t in legs))

    @property
    def state(self) -> MachineState | None:
        """The machine state of the current connection (None without a client)."""
        return self._session.state if self._session is not None else None

    # ------------------------------------------------------------ serving
    async def start(self, listen: tuple[str, int] = ("127.0.0.1", DEFAULT_PORT)
                    ) -> asyncio.Server:
        """Listen on TCP (127.0.0.1 unless told otherwise); returns the asyncio server."""
        from cmmvision.ippdme.transport import start_server

        host, port = listen
        return await start_server(self.handle, host, port)

    async def serve(self, listen: tuple[str, int] = ("127.0.0.1", DEFAULT_PORT)) -> None:
        """Listen and serve until cancelled."""
        server = await self.start(listen)
        async with server:
            await server.serve_forever()

    async def _connect_cmm(self) -> LineStream:
        cmm = self._cmm
        if callable(cmm):
            return await cmm()
        if isinstance(cmm, str):
            host, _, port = cmm.rpartition(":")
            return await open_connection(host or "127.0.0.1", int(port))
        return await open_connection(cmm[0], int(cmm[1]))

    async def handle(self, client: LineStream) -> None:
        """Serve one client connection (a transport Handler); one client at a time."""
        async with self._lock:
            self.stats.connections += 1
            session = _Session(self, client)
            self._session = session
            loop = asyncio.get_running_loop()
            tasks = session.tasks
            try:
                try:
                    session.cmm = await self._connect_cmm()
                except (OSError, TimeoutError, ConnectionClosed) as exc:
                    session.cmm_lost = f"cannot connect to the CMM: {exc}"
                    self._event(session.cmm_lost, level="ERROR")
                if session.cmm is not None:
                    tasks.append(loop.create_task(session.cmm_reader()))
                tasks.append(loop.create_task(session.worker()))
                self._event(f"client connected: {client.peer}")
                await session.client_reader()
            finally:
                session.closed = True
                self._session = None
                for t in tasks:
                    t.cancel()
                for t in tasks:
                    with contextlib.suppress(asyncio.CancelledError, Exception):
                        await t
                if session.cmm is not None:
                    with contextlib.suppress(Exception):
                        await session.cmm.aclose()
                self._event(f"client disconnected: {client.peer}")

    def close(self) -> None:
        """Release the worker thread and the log file (the guard can no longer check)."""
        self._executor.shutdown(wait=False)
        if self._log is not None:
            self._log.close()
            self._log = None
        self.recorder.close()

    # ------------------------------------------------------------ decide
    def _new_state(self) -> MachineState:
        ab = self.world.probe.head_angles_deg if self.world is not None else (0.0, 0.0)
        length = self.engine.probe.total_length_mm if self.engine is not None else None
        return MachineState(home_tip_mm=None, head_angles_deg=ab, probe_length_mm=length,
                            known=False)

    def _tool_table(self, s: _Session) -> dict[str, ProbeSpec]:
        """The geometry of every tool that may be mounted now (see :meth:`_active_probe`)."""
        if self.tools is not None:
            return self.tools
        table = {"NoTool": NO_PROBE, "BaseTool": NO_PROBE}
        start = s.start_tool if s.start_tool is not None else s.state.tool
        if self.world is not None:
            table["RefTool"] = self.world.probe
            if start:
                table[start] = self.world.probe
        return table

    def _active_probe(self, s: _Session) -> ProbeSpec | None:
        """The active tool's geometry, None when not known.

        With named tools (the scene's ``[[tool]]``, ``--tool``) the active tool must
        be one of them (its name known).  Without, the scene's ``[probe]`` is the tool
        mounted when the session started, whatever its name; a change to another tool
        leaves no known geometry (motion refused).
        """
        st = s.state
        if s.start_tool is None and st.tool is not None:
            s.start_tool = st.tool
        if self.tools is not None:
            return None if st.tool is None else self.tools.get(st.tool)
        if s.start_tool is None or st.tool == s.start_tool:
            return self.world.probe if self.world is not None else None
        return self._tool_table(s).get(st.tool) if st.tool is not None else None

    def _motion_state(self, s: _Session) -> MotionState:
        """The frozen state the motion model plans from (the tracker's, and the scene's
        travel, home and head)."""
        travel, home, head = self._limits
        if self.policy.home_pivot_mm is not None:
            home = tuple(float(v) for v in self.policy.home_pivot_mm)  # type: ignore[assignment]
        return s.state.motion_state(probe=self._active_probe(s), travel=travel,
                                    home_pivot_mm=home, head=head)

    async def _wait_fresh(self, wait_s: float) -> str | None:
        """:meth:`_stale`, polled for up to ``wait_s`` until the world is fresh."""
        why = self._stale()
        deadline = time.monotonic() + wait_s
        while why is not None and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
            why = self._stale()
        return why

    def _stale(self) -> str | None:
        if self.world is None or self.engine is None:
            return "no collision world (no scene loaded)"
        if self._blind is not None:
            return f"monitor blind: {self._blind}"
        if self.world_ok is not None:
            try:
                why = self.world_ok()
            except Exception as exc:  # a broken hook fails closed
                why = f"world check failed: {exc}"
            if why:
                return str(why)
        return None

    async def _decide(self, s: _Session, cmd: Command, line: str) -> Decision:
        name = cmd.name
        policy = self.policy
        st = s.state
        # what a server would answer without moving: mirror it
        if not st.in_session:
            return _mirror(507, name)
        if st.server_error:
            return _mirror(514, name)
        if name in COMMANDS_14:
            try:
                parse_command(line, strict=True)
            except ParseError as exc:
                code = exc.code if exc.code in ERRORS else 8
                return _mirror(code, name)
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
            return _refuse(CODE_UNCHECKABLE, "EnableUser refused by policy: the guard cannot "
                                             "see the operator's moves")
        if policy.stale_wait_s > 0 and policy.query and self._stale() is not None \
                and (not st.missing() or await self._sync(s) is None) \
                and not st.position_known:
            await self._fetch(s, "position")  # a Get moves nothing; a monitor needs it
        stale = await self._wait_fresh(policy.stale_wait_s)
        if stale is not None:
            return _refuse(CODE_STALE_WORLD, f"motion refused: {stale}")
        unknown = await self._sync(s) if st.missing() else None
        self._active_probe(s)  # the first tool name seen is the session's start tool
        if unknown is not None:
            if st.server_error:
                return _mirror(514, name)
            if name == "Home" and policy.home_unchecked:
                return Decision(True, "passed", f"Home passed unchecked by policy: {unknown}")
            return _refuse(CODE_STATE_UNKNOWN, f"{name} refused: {unknown}; the guard checks "
                                               "no move before it knows them")
        if name in ("ChangeTool", "SetTool") and policy.query:
            if self.tools is None and s.start_tool is None and st.tool is None:
                await self._fetch(s, "tool")  # which tool the [probe] stands for
                self._active_probe(s)
            passed = await self._change_tool(s, cmd)
            if passed is not None:
                return passed
        # what the CMM checks before the arguments (its answer comes first): measuring
        # with a tool that cannot measure, motion before Home
        measures = name == "PtMeas" or (name.startswith("Scan") and not name.endswith("Hint"))
        if measures and _cannot_measure(st.tool):
            return _mirror(1503, name)
        if st.homed is False and name in ("GoTo", "PtMeas", "AlignTool") or (
                st.homed is False and measures):
            return _mirror(508, name)
        p: Plan | Unpredictable = Unpredictable(name, "not planned")
        for _ in range(6):
            p = plan(self._motion_state(s), cmd, tools=self._tool_table(s))
            if p:
                break
            assert isinstance(p, Unpredictable)
            need = p.need
            if need == "home":
                return _refuse(CODE_HOME_UNKNOWN, f"Home refused: {p.reason}")
            if need == "probing" and _cannot_measure(st.tool):
                return _mirror(1503, name)  # the CMM refuses it without moving
            if need is None:
                if st.homed is None and policy.query and name != "Home" and \
                        await self._fetch(s, "homed") and st.homed is False:
                    return _mirror(508, name)  # before its arguments, the CMM says this
                if p.code in ERRORS:  # what the CMM itself answers, without moving
                    return _mirror(p.code, name, reason=p.reason)
                return _refuse(p.code, f"{name} refused: {p.reason} (allow it by name to "
                                       "pass it unchecked)" if p.code == CODE_UNCHECKABLE
                               else f"{name} refused: {p.reason}")
            fetched = policy.query and await self._fetch(s, need)
            if fetched:
                continue
            if st.server_error:
                return _mirror(514, name)
            if name == "Home" and need == "position" and policy.home_unchecked:
                return Decision(True, "passed", "Home passed unchecked by policy: the "
                                                "position is unknown")
            code = {"position": CODE_UNKNOWN_POSITION, "probing": CODE_PROBING_UNKNOWN}.get(
                need, CODE_UNCHECKABLE)
            return _refuse(code, f"{name} refused: {p.reason}")
        if not p:
            assert isinstance(p, Unpredictable)
            return _refuse(CODE_UNCHECKABLE, f"{name} refused: {p.reason}")
        assert isinstance(p, Plan)
        if not p.moves:
            return Decision(True, "clear", f"{name}: no motion", plan=p)
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, self._check, cmd, p)

    async def _sync(self, s: _Session) -> str | None:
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
                    s.head_items = not why  # False: this CMM reports no Tool.A/B in Get
                if why == "in error state" or (not why and what not in st.missing()):
                    break
            if why == "in error state":
                return "the CMM is in error state"
            if why or what in st.missing():
                failed[what] = why or "no usable answer"
                break  # the rest depends on it (a position needs its csy) or can wait
        if not failed:
            self._event(f"machine state read from the CMM: csy {st.csy}, tool {st.tool}, "
                        f"head {st.head_angles_deg[0]:g}/{st.head_angles_deg[1]:g} deg")
            return None
        names = {"csy": "the active coordinate system", "transform":
                 f"the transformation of {st.csy}", "tool": "the active tool",
                 "head": "the head angles"}
        return "; ".join(f"{names[w]} could not be read from the CMM ({why})"
                         for w, why in failed.items())

    async def _query(self, s: _Session, line: str) -> str:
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

    async def _fetch(self, s: _Session, what: str) -> bool:
        """Ask the CMM for the position or the probing distances; True when now known."""
        tag = self.policy.query_tag
        if what == "position":
            line = (f"{tag} Get(X(), Y(), Z(), Tool.A(), Tool.B())" if s.head_items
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

    async def _undo_query_error(self, s: _Session, lines: list[Response]) -> None:
        """An error to the guard's own query must not leave the CMM in error state."""
        aborted = s.held is not None and s.held.aborted
        if not aborted and any(r.kind == ERROR and r.error is not None
                               and r.error.severity >= 2 for r in lines):
            with contextlib.suppress(TimeoutError, ConnectionClosed):
                await s.ask(f"{self.policy.query_tag} ClearAllErrors()")

    async def _change_tool(self, s: _Session, cmd: Command) -> Decision | None:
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
            return Decision(False, res.status, text, CODE_COLLISION, 3,
                            0.0 if res.status == "collision" and clr > 0 and
                            res.contact is not None and res.contact.touching else clr,
                            part, obj, p, res.check_ms)
        reason = "clear" if res.status == "clear" else f"warn: {part} {clr:.3f} mm from {obj}"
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

    def _error(self, cmd: Command, code: int, text: str, *, severity: int = 3) -> Error:
        return Error(severity, code, cmd.name, _short(text))

    # ---------------------------------------------------------- outputs
    def _decided(self, s: _Session, cmd: Command, d: Decision) -> None:
        stats = self.stats
        if d.plan is not None or d.status in ("collision", "warn", "clear", "recovery"):
            stats.moves_checked += 1
            stats.check_ms.append(d.check_ms)
        if d.status == "recovery":
            stats.recoveries += 1
        if d.mirror:
            stats.mirrored += 1
        elif not d.allowed:
            stats.refused += 1
            stats.reasons[GUARD_CODES.get(d.code, str(d.code))] += 1
        entry = {"time_s": round(time.monotonic() - self._t0, 6), "tag": cmd.tag,
                 "command": cmd.format() if _formats(cmd) else cmd.name, **d.to_json()}
        snap = s.state.snapshot()
        entry["position_known"] = snap["position_mm"] is not None
        if self._log is not None:
            try:
                self._log.write(json.dumps(entry) + "\n")
            except (OSError, ValueError):
                log.exception("guard: cannot write the decision log")
        self._record(cmd, d)

    def _record(self, cmd: Command, d: Decision) -> None:
        """A decision to the recording: the checked path under ``world/moves``, its
        clearance under ``metrics/clearance_mm/{move,probing,refused}``, a refusal
        under ``events/refused`` (paths: :mod:`cmmvision.viz.paths`)."""
        rec = self.recorder
        if not rec.enabled:
            return
        rec.set_time(paths.CMM_TIME, seconds=time.monotonic() - self._t0)
        if d.plan is not None:
            pts: list[np.ndarray] = []
            for step in d.plan.steps:
                if isinstance(step, Segment):
                    if not pts:
                        pts.append(step.start_mm)
                    pts.append(step.end_mm)
            checked = d.status in ("clear", "warn", "collision", "recovery")
            if len(pts) >= 2 or checked:
                self._moves += 1
                probing = d.plan.probing is not None or d.plan.scan is not None
                clear = "-" if d.clearance_mm is None else f"{d.clearance_mm:.3f} mm"
                log_move(rec, self._moves, pts,
                         status="warn" if d.status == "recovery" else d.status,
                         label=f"{cmd.tag} {cmd.name}: {d.status}, clearance {clear}",
                         clearance_mm=d.clearance_mm if checked else None,
                         allowed=d.allowed, probing=probing)
        if d.status == "recovery":
            log_event(rec, f"{cmd.tag} {cmd.name} allowed as a {d.reason}", level="WARN")
        if not d.allowed and not d.mirror:
            log_refused(rec, f"{cmd.tag} {cmd.name} refused: {d.reason}")

    def _position(self, p_mm: np.ndarray | None,
                  head_angles_deg: Sequence[float] = (0.0, 0.0)) -> None:
        rec = self.recorder
        if not rec.enabled or p_mm is None:
            return
        rec.set_time(paths.CMM_TIME, seconds=time.monotonic() - self._t0)
        log_probe_pose(rec, p_mm, head_angles_deg)

    def _event(self, text: str, *, level: str = "INFO") -> None:
        log.info("guard: %s", text)
        rec = self.recorder
        if rec.enabled:
            rec.set_time(paths.CMM_TIME, seconds=time.monotonic() - self._t0)
            log_event(rec, text, level=level)

    def _log_scene(self, world: World) -> None:
        rec = self.recorder
        if not rec.enabled:
            return
        rec.set_time(paths.CMM_TIME, seconds=0.0)
        log_table(rec, world)
        log_objects(rec, world.objects)
        if self.engine is not None:
            log_probe(rec, self.engine.probe)


def _formats(cmd: Command) -> bool:
    try:
        cmd.format()
    except (ValueError, TypeError):
        return False
    return True


def parse_address(text: str, *, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``HOST:PORT`` (or ``PORT``) to ``(host, port)``.

    Raises
    ------
    ValueError
        For a missing or bad port.
    """
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = default_host, text
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"bad port in {text!r} (expected HOST:PORT)") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"port {p} out of range in {text!r}")
    return (host.strip("[]") or default_host), p


__all__ += ["parse_address"]
