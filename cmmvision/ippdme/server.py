"""The I++ DME server side: sessions, queues, transaction order, error state, daemons.

:class:`IppServer` speaks the protocol to one client at a time (a CMM
accepts one connection; a second one waits until the first has gone) and
hands every well-formed command to a :class:`Backend` (the machine, e.g.
:class:`~cmmvision.virtualcmm.cmm.VirtualCMM`).  It owns everything that
is protocol, not machine [S 4, 6.2-6.3]:

* **Framing and parsing** through :mod:`~cmmvision.ippdme.transport` and
  :mod:`~cmmvision.ippdme.protocol` (NIST-strict command grammar).  A line
  whose tag cannot be read is answered ``E0000 ! Error(2, 0001, ...)`` with
  no ``&``/``%`` (as NIST's server does); any other malformed line gets its
  ``&``, ``!`` and ``%`` under its own tag, in transaction order.
* **Two queues.**  Commands with a command tag go to the normal FIFO queue
  and run one after another; ``E``-tagged commands (``AbortE``,
  ``GetErrStatusE``, ``GetPropE``, ``OnMoveReportE``) are executed as soon
  as they are read, overtaking the queue.  Every accepted command is
  acknowledged (``&``) on receipt; when ``max_pending`` commands are waiting
  the next ``&`` is delayed until the queue moves on (the flow control of
  [S 6.2.3]), while the server goes on reading so that an ``AbortE`` is
  never held up; only beyond twice that does it stop reading.
* **Order.**  Lines of a later transaction never precede the ``%`` of an
  earlier one (the queue runs sequentially, and a queued parse error waits
  its turn); lines with an event tag may come at any time.
* **Sessions.**  Before ``StartSession()`` only ``StartSession``/``EndSession``
  are accepted (others: 0507, like NIST's checker).  ``StartSession`` while
  a session runs is 0008; ``EndSession`` never fails and stops the daemons.
* **Error state.**  An error of class >= 2 answers every command still
  queued behind it with 0006 and then accepts only ``GetErrStatusE``,
  ``GetXtdErrStatus``, ``ClearAllErrors`` (plus ``EndSession``,
  ``StartSession`` and ``AbortE``); everything else gets 0514 until
  ``ClearAllErrors()``.  Warnings (class 0, 1; e.g. 0504 on a clamped
  property) do not disturb anything.
* **AbortE** stops the machine at once, ends the running command with 0006,
  answers each pending one with 0006 and ``%``, then sends its own ``%``
  last; the server is then in error state.  Daemons survive [S 6.3.1.5].
* **Daemons.**  ``OnMoveReportE(Time(s), Dis(d), items)`` reports the
  position under its own E tag while the machine moves: when ``s`` seconds
  passed or the tip moved ``d`` mm since the last report, polled at most 10
  times per simulated second, plus one report after a virtual move (tool
  or coordinate-system change).  One daemon at a time (a second is 0515, as
  NIST's server); daemons survive errors and ``AbortE``.  ``StopDaemon`` /
  ``StopAllDaemons`` / ``EndSession`` stop them before their own ``%``.
* **Slow clients.**  A client that stops reading while responses pile up
  (``max_unsent`` lines) is disconnected; the machine stops, the server goes
  back to listening.  :meth:`IppServer.emergency_stop` simulates the
  emergency-stop button.
* **Unsolicited events** (``E0000 #`` / ``E0000 !``): :meth:`IppServer.post_event`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Final, Protocol

import numpy as np

from cmmvision.exceptions import ConnectionClosed
from cmmvision.ippdme.errors import ERRORS
from cmmvision.ippdme.protocol import (
    ACK,
    DATA,
    DONE,
    ERROR,
    EVENT_TAG,
    Arg,
    Command,
    Error,
    EventTag,
    Name,
    ParseError,
    Response,
    format_response,
    parse_command,
    prop,
)
from cmmvision.ippdme.transport import (
    DEFAULT_PORT,
    FramingError,
    LineStream,
    start_server,
)

__all__ = ["CommandError", "Reply", "Backend", "IppServer", "ERROR_STATE_ALLOWED",
           "DAEMON_MIN_PERIOD_S"]

log = logging.getLogger(__name__)

#: Commands accepted in error state (others get 0514).
ERROR_STATE_ALLOWED: Final = frozenset({"GetErrStatusE", "GetXtdErrStatus", "ClearAllErrors",
                                        "EndSession", "StartSession", "AbortE"})
#: Commands accepted outside a session.
_NO_SESSION_ALLOWED: Final = frozenset({"StartSession", "EndSession"})
#: Shortest interval between daemon reports, in simulated seconds (10 per second).
DAEMON_MIN_PERIOD_S: Final = 0.1
#: Shortest real polling interval of a daemon (keeps CPU use bounded at high speed factors).
_POLL_MIN_REAL_S: Final = 0.005


class CommandError(Exception):
    """A command failed with an I++ error (the server sends ``!`` then ``%``).

    Parameters
    ----------
    error : Error
        The error record (severity, code, method, text).
    """

    def __init__(self, error: Error) -> None:
        self.error = error
        super().__init__(f"{error.code:04d} {error.text} ({error.method})")

    @classmethod
    def of(cls, code: int, method: str, *, text: str | None = None,
           severity: int | None = None) -> CommandError:
        """An error with the table's text and default class for ``code``."""
        return cls(Error.from_code(code, method or "?", severity=severity, text=text))


class Reply:
    """What a command handler may send: ``#`` data lines and warnings.

    The ``&`` before and the ``%`` (and errors that end the command, raised
    as :class:`CommandError`) are the server's.
    """

    def __init__(self, send: Callable[[str], None], tag: str, method: str) -> None:
        self._send = send
        self.tag = tag
        self.method = method
        self.lines = 0

    def data(self, *items: Arg) -> None:
        """One ``#`` line with these items."""
        self._send(format_response(Response(self.tag, DATA, tuple(items))))
        self.lines += 1

    def warning(self, error: Error) -> None:
        """A class 0/1 ``!`` line; the command goes on.

        Raises
        ------
        ValueError
            For an error of class >= 2 (raise :class:`CommandError` instead).
        """
        if error.severity >= 2:
            raise ValueError("errors of class >= 2 end the command: raise CommandError")
        self._send(format_response(Response(self.tag, ERROR, error)))


class Backend(Protocol):
    """The machine behind the server (see :class:`~cmmvision.virtualcmm.cmm.VirtualCMM`)."""

    speed_factor: float
    version: int

    @property
    def moving(self) -> bool: ...

    def now_s(self) -> float: ...

    def tip_machine_mm(self) -> np.ndarray: ...

    def values(self, names: Iterable[str]) -> tuple[Name, ...]: ...

    def xtd_status(self) -> tuple[Name, ...]: ...

    def start_session(self) -> None: ...

    def end_session(self) -> None: ...

    def abort(self) -> None: ...

    async def execute(self, cmd: Command, reply: Reply) -> None: ...


@dataclass
class _Job:
    """A queued transaction: a parsed command, or a line that failed to parse."""

    tag: str
    cmd: Command | None
    error: Error | None = None
    acked: bool = False


_DAEMON_ITEMS: Final = frozenset({"X", "Y", "Z", "R", "Tool.A", "Tool.B", "Tool.C"})


class _Connection:
    """State of one client connection (one I++ session at a time)."""

    def __init__(self, server: IppServer, stream: LineStream) -> None:
        self.server = server
        self.backend = server.backend
        self.stream = stream
        self.out: asyncio.Queue[str | None] = asyncio.Queue()
        # the normal queue: jobs beyond max_pending wait un-acknowledged (the flow
        # control of [S 6.2.3]) while the reader goes on reading, so that an
        # E-tagged AbortE is never held up behind them; beyond twice that the
        # reader stops reading
        self.queue: asyncio.Queue[_Job] = asyncio.Queue()
        self.unacked: list[_Job] = []
        self.room = asyncio.Event()
        self.room.set()
        self.session = False
        self.error_state = False
        self.running: tuple[Command, asyncio.Task[None]] | None = None
        self.daemons: dict[str, asyncio.Task[None]] = {}
        self.closed = False

    # ------------------------------------------------------------- output
    def send(self, line: str) -> None:
        if self.closed:
            return
        if self.out.qsize() >= self.server.max_unsent:
            # the client stopped reading (daemon reports pile up): drop it, as a
            # socket whose buffers are full would be; the machine is stopped
            log.warning("I++ client %s does not read its responses: disconnecting",
                        self.stream.peer)
            self.closed = True
            self.stream.abort()
            return
        self.out.put_nowait(line)

    def send_error(self, tag: str, error: Error) -> None:
        self.send(format_response(Response(tag, ERROR, error)))

    def ack(self, tag: str) -> None:
        self.send(f"{tag} {ACK}")

    def done(self, tag: str) -> None:
        self.send(f"{tag} {DONE}")

    async def writer(self) -> None:
        while True:
            line = await self.out.get()
            if line is None:
                return
            batch = [line]
            while not self.out.empty():
                nxt = self.out.get_nowait()
                if nxt is None:
                    await self.stream.write_lines(batch)
                    return
                batch.append(nxt)
            await self.stream.write_lines(batch)

    # ------------------------------------------------------------- input
    async def reader(self) -> None:
        while True:
            try:
                line = await self.stream.read_line()
            except FramingError as exc:
                await self._bad_line(exc.tag, Error.from_code(7, "Framing"))
                continue
            except ConnectionClosed:
                return
            await self._line(line)

    async def _bad_line(self, tag: str | None, error: Error) -> None:
        if tag is None:
            self.send_error(EVENT_TAG, error)
            return
        if tag.startswith("E"):
            self.ack(tag)
            self.send_error(tag, error)
            self._maybe_error_state(error)
            self.done(tag)
            return
        await self._enqueue(_Job(tag, None, error))

    async def _line(self, line: str) -> None:
        try:
            cmd = parse_command(line, strict=self.server.strict)
        except ParseError as exc:
            code = exc.code if exc.code in ERRORS else 8
            sev = 2 if code == 1 else None
            await self._bad_line(exc.tag, Error.from_code(code, exc.name or "Parser",
                                                          severity=sev))
            return
        if cmd.is_event:
            await self._fast(cmd)
            return
        await self._enqueue(_Job(cmd.tag, cmd))

    async def _enqueue(self, job: _Job) -> None:
        """Queue a normal job; acknowledge it now, or once there is room for it."""
        self.queue.put_nowait(job)
        if self.queue.qsize() <= self.server.max_pending and not self.unacked:
            job.acked = True
            self.ack(job.tag)
        else:
            self.unacked.append(job)
            if len(self.unacked) >= self.server.max_pending:
                self.room.clear()
                await self.room.wait()   # stop reading until the queue moves on

    def _ack_waiting(self) -> None:
        """Acknowledge waiting jobs as the queue makes room (oldest first)."""
        while self.unacked and self.queue.qsize() - len(self.unacked) < \
                self.server.max_pending:
            job = self.unacked.pop(0)
            job.acked = True
            self.ack(job.tag)
        if len(self.unacked) < self.server.max_pending:
            self.room.set()

    # --------------------------------------------------------- fast queue
    async def _fast(self, cmd: Command) -> None:
        tag = cmd.tag
        self.ack(tag)
        if not self.session:
            self.send_error(tag, Error.from_code(507, cmd.name))
            self.done(tag)
            return
        if cmd.name == "AbortE":
            await self._abort(cmd)
            return
        if cmd.name == "GetErrStatusE":
            self.send(format_response(Response(tag, DATA, (
                prop("ErrStatus", 1 if self.error_state else 0),))))
            self.done(tag)
            return
        if self.error_state:
            self.send_error(tag, Error.from_code(514, cmd.name))
            self.done(tag)
            return
        try:
            if cmd.name == "OnMoveReportE":
                self._start_daemon(cmd)
            else:
                await self.backend.execute(cmd, Reply(self.send, tag, cmd.name))
        except CommandError as exc:
            self._failed(tag, exc.error)
        except Exception:  # a backend bug must not kill the connection
            self._backend_bug(tag, cmd)
        self.done(tag)

    def _failed(self, tag: str, error: Error) -> None:
        """A command of ``tag`` failed with ``error`` (its ``!``; class 2+ sets the error
        state)."""
        self.send_error(tag, error)
        self._maybe_error_state(error)

    def _backend_bug(self, tag: str, cmd: Command) -> None:
        """The backend raised something not an I++ error: logged, answered 0511."""
        log.exception("I++ command %s failed", cmd.format())
        self._failed(tag, Error.from_code(511, cmd.name))

    async def _abort(self, cmd: Command | None, event: Error | None = None) -> None:
        """Stop now: the running and pending commands end with 0006 (``event``: an
        unsolicited ``E0000 !`` first, e.g. an emergency stop), then ``cmd``'s ``%``."""
        self.backend.abort()
        self.error_state = True
        pending = self._take_pending()
        running = self.running
        self.running = None
        if event is not None:
            self.send_error(EVENT_TAG, event)
        if running is not None:
            rcmd, task = running
            task.cancel()
            await asyncio.wait([task])
            self.send_error(rcmd.tag, Error.from_code(6, rcmd.name))
            self.done(rcmd.tag)
        self._fail_pending(pending)
        if cmd is not None:
            self.done(cmd.tag)

    def _take_pending(self) -> list[_Job]:
        jobs = []
        while not self.queue.empty():
            jobs.append(self.queue.get_nowait())
        self.unacked.clear()
        self.room.set()
        return jobs

    def _fail_pending(self, jobs: Sequence[_Job]) -> None:
        for job in jobs:
            if not job.acked:
                job.acked = True
                self.ack(job.tag)
            name = job.cmd.name if job.cmd is not None else job.error.method if job.error \
                else "?"
            self.send_error(job.tag, Error.from_code(6, name))
            self.done(job.tag)

    def _maybe_error_state(self, error: Error) -> None:
        if error.severity >= 2 and self.session:
            self.error_state = True

    # -------------------------------------------------------- normal queue
    async def worker(self) -> None:
        while True:
            job = await self.queue.get()
            self._ack_waiting()
            if not job.acked:       # (cannot happen: acked oldest first) keep & before %
                job.acked = True
                self.ack(job.tag)
            if job.cmd is None:
                assert job.error is not None
                self.send_error(job.tag, job.error)
                self._maybe_error_state(job.error)
                self.done(job.tag)
            else:
                cmd = job.cmd
                if not self.session and cmd.name not in _NO_SESSION_ALLOWED:
                    self.send_error(cmd.tag, Error.from_code(507, cmd.name))
                    self.done(cmd.tag)
                    continue
                if self.error_state and cmd.name not in ERROR_STATE_ALLOWED:
                    self.send_error(cmd.tag, Error.from_code(514, cmd.name))
                    self.done(cmd.tag)
                    continue
                task = asyncio.get_running_loop().create_task(self._run(cmd))
                self.running = (cmd, task)
                await asyncio.wait([task])
                if self.running is not None and self.running[1] is task:
                    self.running = None
            if self.error_state:
                self._fail_pending(self._take_pending())

    async def _run(self, cmd: Command) -> None:
        tag = cmd.tag
        try:
            await self._execute(cmd)
        except CommandError as exc:
            self._failed(tag, exc.error)
        except asyncio.CancelledError:
            raise
        except Exception:  # a backend bug must not kill the connection
            self._backend_bug(tag, cmd)
        self.done(tag)

    async def _execute(self, cmd: Command) -> None:
        name = cmd.name
        if name == "StartSession":
            if self.session:
                raise CommandError.of(8, name)
            self._stop_daemons()
            self.session = True
            self.error_state = False
            self.backend.start_session()
        elif name == "EndSession":
            self._stop_daemons()
            if self.session:
                self.backend.end_session()
            self.session = False
            self.error_state = False
        elif name == "ClearAllErrors":
            self.error_state = False
        elif name == "GetXtdErrStatus":
            for item in self.backend.xtd_status():
                self.send(format_response(Response(cmd.tag, DATA, (item,))))
        elif name == "StopDaemon":
            arg = cmd.args[0] if cmd.args else None
            etag = arg.tag if isinstance(arg, EventTag) else None
            task = self.daemons.pop(etag, None) if etag else None
            if task is None:
                raise CommandError.of(513, name)
            task.cancel()
        elif name == "StopAllDaemons":
            if not self.daemons:
                Reply(self.send, cmd.tag, name).warning(Error.from_code(512, name))
            self._stop_daemons()
        else:
            await self.backend.execute(cmd, Reply(self.send, cmd.tag, name))

    # ------------------------------------------------------------ daemons
    def _start_daemon(self, cmd: Command) -> None:
        if self.daemons:  # one at a time: stop the old one first [S 6.3.2.7]
            raise CommandError.of(515, cmd.name)
        period = dis = math.nan
        items: list[str] = []
        for a in cmd.args:
            if not isinstance(a, Name) or a.args is None:
                raise CommandError.of(510, cmd.name)
            if a.path in ("Time", "Dis"):
                try:
                    v = a.value()
                except ValueError:
                    raise CommandError.of(509, cmd.name) from None
                if a.path == "Time":
                    if v < DAEMON_MIN_PERIOD_S:
                        raise CommandError.of(509, cmd.name)
                    period = v
                else:
                    if v < 0:
                        raise CommandError.of(509, cmd.name)
                    dis = v
            elif a.path in _DAEMON_ITEMS and not a.args and a.path not in items:
                items.append(a.path)
            else:
                raise CommandError.of(510, cmd.name)
        if not items:  # NIST's server accepts a daemon without items: report X, Y, Z
            items = ["X", "Y", "Z"]
        if math.isnan(period) and math.isnan(dis):
            period = DAEMON_MIN_PERIOD_S
        self.daemons[cmd.tag] = asyncio.get_running_loop().create_task(
            self._daemon(cmd.tag, period, dis, tuple(items)))

    async def _daemon(self, tag: str, period_s: float, dis_mm: float,
                      items: tuple[str, ...]) -> None:
        b = self.backend
        last_pos = b.tip_machine_mm()
        last_t = b.now_s()
        last_version = b.version
        poll = max(DAEMON_MIN_PERIOD_S / b.speed_factor, _POLL_MIN_REAL_S)
        while True:
            await asyncio.sleep(poll)
            now = b.now_s()
            if now - last_t < DAEMON_MIN_PERIOD_S * 0.999:
                continue
            pos = b.tip_machine_mm()
            moved = float(np.linalg.norm(pos - last_pos))
            changed = b.version != last_version
            if not (b.moving or moved > 0 or changed):
                continue
            due = (not math.isnan(period_s) and now - last_t >= period_s * 0.999) or \
                  (not math.isnan(dis_mm) and moved >= dis_mm and moved > 0)
            virtual = changed and not b.moving and moved == 0
            if not (due or virtual):
                continue
            self.send(format_response(Response(tag, DATA, b.values(items))))
            last_pos, last_t, last_version = pos, now, b.version

    def _stop_daemons(self) -> None:
        for task in self.daemons.values():
            task.cancel()
        self.daemons.clear()

    # ------------------------------------------------------------ closing
    async def shutdown(self) -> None:
        self.closed = True
        self._stop_daemons()
        running = self.running
        self.running = None
        if running is not None:
            self.backend.abort()
            running[1].cancel()
            await asyncio.wait([running[1]])
        if self.session:
            self.backend.end_session()
        self.session = False


class IppServer:
    """An I++ DME server in front of a :class:`Backend`; one client at a time.

    Parameters
    ----------
    backend : Backend
        The machine (a :class:`~cmmvision.virtualcmm.cmm.VirtualCMM`).
    strict : bool
        Parse commands with NIST's 1.4 rules (default); ``False`` accepts any
        well-formed name (the backend then answers 0501 for what it does not know).
    max_pending : int
        Commands that may wait in the normal queue before acks are delayed.
    max_unsent : int
        Response lines that may wait for a client that does not read; beyond
        that the client is disconnected (the machine stops, the server goes
        back to listening).

    Examples
    --------
    >>> server = IppServer(VirtualCMM(scene, speed_factor=20))      # doctest: +SKIP
    >>> tcp = await server.serve_tcp("127.0.0.1", 1294)              # doctest: +SKIP
    >>> mem = await network.start_server(server.handle, "cmm")       # doctest: +SKIP
    """

    def __init__(self, backend: Backend, *, strict: bool = True, max_pending: int = 64,
                 max_unsent: int = 100_000) -> None:
        if max_pending < 1 or max_unsent < 1:
            raise ValueError(f"max_pending and max_unsent must be >= 1, got {max_pending}, "
                             f"{max_unsent}")
        self.max_unsent = int(max_unsent)
        self.backend = backend
        self.strict = bool(strict)
        self.max_pending = int(max_pending)
        self._lock = asyncio.Lock()
        self._conn: _Connection | None = None
        #: Connections served so far.
        self.connections = 0

    @property
    def connected(self) -> bool:
        """Whether a client is connected now."""
        return self._conn is not None

    @property
    def in_error(self) -> bool:
        """Whether the current connection's server is in error state."""
        return self._conn is not None and self._conn.error_state

    async def handle(self, stream: LineStream) -> None:
        """Serve one connection (a :data:`~cmmvision.ippdme.transport.Handler`).

        A second connection waits here until the first has closed.
        """
        async with self._lock:
            self.connections += 1
            conn = _Connection(self, stream)
            self._conn = conn
            loop = asyncio.get_running_loop()
            writer = loop.create_task(conn.writer())
            worker = loop.create_task(conn.worker())
            try:
                await conn.reader()
            finally:
                self._conn = None
                await conn.shutdown()
                worker.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await worker
                conn.out.put_nowait(None)
                with contextlib.suppress(ConnectionClosed, asyncio.CancelledError):
                    await asyncio.wait_for(writer, 1.0)
                if not writer.done():
                    writer.cancel()

    def post_event(self, *items: Arg) -> bool:
        """Send an unsolicited ``E0000 # ...`` line; False when no client is connected."""
        if self._conn is None:
            return False
        self._conn.send(format_response(Response(EVENT_TAG, DATA, tuple(items))))
        return True

    def post_error(self, error: Error) -> bool:
        """Send an unsolicited ``E0000 ! Error(...)``; class >= 2 puts the server in error state."""
        if self._conn is None:
            return False
        self._conn.send_error(EVENT_TAG, error)
        self._conn._maybe_error_state(error)
        return True

    async def emergency_stop(self) -> bool:
        """Simulate the emergency-stop button: the machine stops at once, the client
        gets ``E0000 ! Error(3, 0500, "EmergencyStop", "Emergency stop")``, the
        running and pending commands end with 0006, and the server is in error
        state.  False when no client is connected (the machine is stopped anyway)."""
        conn = self._conn
        if conn is None:
            self.backend.abort()
            return False
        await conn._abort(None, Error.from_code(500, "EmergencyStop"))
        return True

    async def serve_tcp(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT
                        ) -> asyncio.Server:
        """Listen on TCP (127.0.0.1 unless told otherwise; ``port=0`` picks one)."""
        return await start_server(self.handle, host, port)



