"""The guard's proxy plumbing: one client session, relayed line by line.

:class:`Session` owns the two connections (the client's, the CMM's) and
everything that keeps the wire right: the client reader (never blocks: an
``AbortE`` is forwarded the moment it is read; past ``max_pending`` waiting
commands the ``&`` is delayed, past twice that a line is answered "Buffer
full"), the worker that takes the commands in their turn, the CMM reader,
transaction order (answers the guard gives itself go out in turn), the error
state a server would be in, the guard's own queries on its tag, and a CMM
reconnect.  Commands that move nothing are relayed as they are; what may move
the machine is held until everything before it completed and then decided by
the guard's :class:`~cmmvision.monitor.guard_decide.Decider`.  Decisions,
positions and events go to the guard's
:class:`~cmmvision.monitor.guard_journal.Journal`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from cmmvision.exceptions import ConnectionClosed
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
    format_response,
    parse_command,
    parse_response,
)
from cmmvision.ippdme.transport import FramingError, LineStream
from cmmvision.monitor.guard_decide import (
    CODE_UNCHECKABLE,
    CODE_UNKNOWN_COMMAND,
    Decision,
    SessionFacts,
    error_record,
    refuse,
)
from cmmvision.monitor.policy import CommandedLegs
from cmmvision.motion import Plan, Segment

if TYPE_CHECKING:
    from cmmvision.monitor.guard import Guard

__all__ = ["Session", "LineParser", "ERROR_STATE_ALLOWED"]

log = logging.getLogger("cmmvision.monitor.guard")

#: Commands answered in error state (the others get 0514), as the server does.
ERROR_STATE_ALLOWED: Final = frozenset({"GetErrStatusE", "GetXtdErrStatus", "ClearAllErrors",
                                        "EndSession", "StartSession", "AbortE"})
#: Commands held for a decision in their turn (the rest are relayed).
_HELD: Final = MOVING_COMMANDS | {"EnableUser", "SetTool"}
#: Lines a task handles in a row before it lets the others (the client reader) run.
_YIELD_EVERY: Final = 16
#: The tag and command name of a line (read without parsing it: the flood path).
_TAG_NAME: Final = re.compile(r"(\d{5}) (?:([A-Za-z][A-Za-z0-9.]*)\()?")
_TAG_SPACE: Final = re.compile(r"(?:\d{5}|E\d{4}) ", re.ASCII)


class LineParser:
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


class Session:
    """One client connection and its CMM connection: the proxy plumbing (see the module)."""

    def __init__(self, guard: Guard, client: LineStream) -> None:
        self.guard = guard
        self.client = client
        self.cmm: LineStream | None = None
        self.cmm_lost: str | None = None
        self.state = guard.decider.new_state()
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
        #: What the decider learnt about this session (start tool, Get with head angles).
        self.facts = SessionFacts()
        # forwarded moves still open at the CMM: tag -> their straight legs (ends, probing)
        self.commanded: dict[str, list[tuple[np.ndarray, np.ndarray, bool]]] = {}
        self.standing_mm: np.ndarray | None = None  # where the last move was reported done
        #: the CMM reader and the worker (cancelled when the client goes)
        self.tasks: list[asyncio.Task[None]] = []

    # ------------------------------------------------------------ running
    async def run(self) -> None:
        """Connect to the CMM, relay until the client goes, then close both sides."""
        guard = self.guard
        loop = asyncio.get_running_loop()
        tasks = self.tasks
        try:
            try:
                self.cmm = await guard.connect_cmm()
            except (OSError, TimeoutError, ConnectionClosed) as exc:
                self.cmm_lost = f"cannot connect to the CMM: {exc}"
                guard.journal.event(self.cmm_lost, level="ERROR")
            if self.cmm is not None:
                tasks.append(loop.create_task(self.cmm_reader()))
            tasks.append(loop.create_task(self.worker()))
            guard.journal.event(f"client connected: {self.client.peer}")
            await self.client_reader()
        finally:
            self.closed = True
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
            if self.cmm is not None:
                with contextlib.suppress(Exception):
                    await self.cmm.aclose()
            guard.journal.event(f"client disconnected: {self.client.peer}")

    @property
    def aborted(self) -> bool:
        """Whether an AbortE came while the held command was decided."""
        return self.held is not None and self.held.aborted

    def commanded_legs(self) -> CommandedLegs | None:
        """The straight legs of the moves passed on and still open at the CMM (see
        :meth:`cmmvision.monitor.guard.Guard.commanded_legs`)."""
        if not self.commanded:
            if self.standing_mm is None:
                return None
            empty = np.zeros((0, 3))
            return CommandedLegs(empty, empty, (), standing_mm=self.standing_mm.copy())
        legs = [leg for legs in self.commanded.values() for leg in legs]
        return CommandedLegs(np.vstack([a for a, _, _ in legs]),
                             np.vstack([b for _, b, _ in legs]), tuple(t for _, _, t in legs))

    def _decided(self, cmd: Command, d: Decision) -> None:
        self.guard.journal.decided(cmd, d, position_known=self.state.position_known)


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
        self.guard.journal.event(f"CMM connection lost: {self.cmm_lost}", level="ERROR")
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
        guard.journal.event(f"client {self.client.peer} disconnected: it floods the guard ({why})",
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
            guard.journal.event("AbortE forwarded", level="WARN")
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
            self._decided(cmd, refuse(
                CODE_UNKNOWN_COMMAND, f"unknown command {name} refused by the guard "
                                      "(it cannot know whether it moves the machine)"))
            self.local_event(cmd.tag, error_record(cmd, CODE_UNKNOWN_COMMAND,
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
            d = refuse(CODE_UNKNOWN_COMMAND,
                        f"unknown command {name} refused by the guard (it cannot know "
                        "whether it moves the machine)")
            self._decided(cmd, d)
            self.local(cmd.tag, error_record(cmd, d.code, d.reason))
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
                decision = await guard.decider.decide(self, cmd, line)
            except Exception as exc:  # no command can wedge a session: fail closed
                log.exception("guard: the check of %s failed", cmd.name)
                decision = refuse(CODE_UNCHECKABLE, f"{cmd.name} refused: the check failed "
                                                     f"({type(exc).__name__}: {exc})")
            if held.aborted:
                return
            self.held = None  # decided: from here on answered below, not by fail_pending
            self._decided(cmd, decision)
            if decision.allowed:
                target = decision.plan.end_mm if decision.plan is not None else None
                angles = decision.plan.after.head_deg if decision.plan is not None else None
                guard.decider.passed(self, cmd)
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
            self.local(cmd.tag, error_record(cmd, decision.code, decision.reason,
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
            self.guard.journal.position(self.state.position_mm, self.state.head_angles_deg)

    async def reconnect(self) -> bool:
        """Connect to the CMM again after the connection was lost (on the client's
        ``StartSession``: a new CMM connection has no session).  Nothing is known
        about the machine on the new connection: the state is read again before
        the next move.  False when the CMM cannot be reached (the client gets 0503)."""
        guard = self.guard
        try:
            async with asyncio.timeout(guard.policy.query_timeout_s):
                cmm = await guard.connect_cmm()
        except (OSError, TimeoutError, ConnectionClosed) as exc:
            guard.journal.event(f"CMM reconnect failed: {exc}", level="ERROR")
            return False
        old, self.cmm = self.cmm, cmm
        self.cmm_lost = None
        self.state = guard.decider.new_state()
        self.swallow_ack.clear()
        self.awaiting_ack.clear()
        self.open_events.clear()
        self.error_tag = None
        self.facts.head_items = None
        self.tasks.append(asyncio.get_running_loop().create_task(self.cmm_reader()))
        if old is not None:
            with contextlib.suppress(Exception):
                await old.aclose()
        guard.journal.event("CMM connection re-established: the machine state is read again "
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


def _legs(plan: Plan | None) -> list[tuple[np.ndarray, np.ndarray, bool]]:
    """A plan's straight legs in order: (start, end, whether the tip may touch)."""
    if plan is None:
        return []
    return [(np.asarray(st.start_mm, dtype=np.float64), np.asarray(st.end_mm, dtype=np.float64),
             st.kind in ("search", "slide", "retract"))
            for st in plan.steps if isinstance(st, Segment) and st.kind != "place"]
