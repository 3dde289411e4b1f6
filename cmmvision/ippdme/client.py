"""An I++ DME client: sessions, tags, transactions, events and daemons.

:class:`Client` (asyncio) drives a CMM controller, a virtual CMM or the
guard over a :class:`~cmmvision.ippdme.transport.LineStream`::

    async with await Client.connect("127.0.0.1", 1294) as cmm:
        await cmm.start_session()
        await cmm.home()
        await cmm.goto(x=100, y=200, z=300)
        point = await cmm.ptmeas(100, 200, 250, ijk=(0, 0, 1))
        async with cmm.on_move_report(time_s=0.2) as daemon:
            async for pos in daemon: ...

Rules it follows [S 6.2.1-6.2.5, docs/ippdme.md]:

* tags: command tags ``00001``.. and event tags ``E0001``.. from separate
  counters, never one still in use (pending transaction or live daemon);
  names ending in ``E`` get an event tag;
* flow control: the next command is sent only after the previous one's
  ``&``; ``StartSession()`` is waited for up to its ``%`` before anything
  else; event commands (``AbortE``, ``GetErrStatusE`` ...) do not wait for a
  pending ack, so an abort is never held up;
* a :class:`Transaction` collects ``#`` data and ``!`` errors up to ``%``;
  transactions overlap freely after their acks.  Awaiting one raises
  :class:`IppError` if the server sent an error of class 2 or higher
  (class 0/1 errors are kept as ``warnings``);
* daemons (``OnMoveReportE``): the reports that keep arriving with the
  daemon's tag go to a :class:`Daemon` (async iterator, callback, latest
  value) until ``StopDaemon``/``StopAllDaemons``/``EndSession`` completes;
* unsolicited ``E0000`` lines go to event callbacks and :meth:`Client.next_event`;
* a lost connection fails every pending transaction with
  :class:`~cmmvision.exceptions.ConnectionClosed`.

:class:`SyncClient` wraps it for scripts (an event loop in a thread).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections import deque
from collections.abc import AsyncIterator, Callable, Coroutine, Iterable, Mapping
from typing import Any, TypeVar

from cmmvision.exceptions import ConnectionClosed, ProtocolError
from cmmvision.ippdme.program import TagCounter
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
    Number,
    ParseError,
    Response,
    String,
    axes,
    enum,
    format_command,
    is_event_name,
    parse_command,
    parse_response,
    prop,
)
from cmmvision.ippdme.transport import DEFAULT_PORT, FramingError, LineStream, open_connection

__all__ = ["IppError", "Transaction", "Daemon", "Client", "SyncClient", "item_values"]

log = logging.getLogger(__name__)
T = TypeVar("T")

Value = float | str | tuple[float, ...] | None

# errors a server answers without the command's tag, for a line it could not read
_LINE_ERRORS = frozenset({1, 2, 7, 8})


class IppError(ProtocolError):
    """An error the server reported (``! Error(...)``) for a command.

    Attributes
    ----------
    code, severity, text, method : int, int, str, str
        The record's F2, F1, text and F3.
    tag : str
        The command's tag.
    errors : list of Error
        Every error record of the transaction (the first severe one is ``code``).
    """

    def __init__(self, error: Error, *, tag: str = "", command: str = "",
                 errors: list[Error] | None = None) -> None:
        self.error = error
        self.severity = error.severity
        self.text = error.text
        self.method = error.method
        self.tag = tag
        self.command = command
        self.errors = errors or [error]
        where = f"{command} [{tag}]: " if command else ""
        super().__init__(f"{where}I++ error {error.code:04d} (class {error.severity}) "
                         f"{error.text}", error.code)


def item_values(items: Iterable[Arg]) -> dict[str, Value]:
    """Data items as a mapping: ``X(1)`` -> ``{"X": 1.0}``, ``IJK(0, 0, 1)`` -> tuple.

    A one-string call gives the string (``Tool.Name("P1")``), an empty call or
    a bare name gives ``None``; unnamed numbers (scan data) are left out.
    """
    out: dict[str, Value] = {}
    for a in items:
        if not isinstance(a, Name):
            continue
        args = a.args or ()
        if len(args) == 1 and isinstance(args[0], Number):
            out[a.path] = args[0].value
        elif len(args) == 1 and isinstance(args[0], String):
            out[a.path] = args[0].value
        elif args and all(isinstance(x, Number) for x in args):
            out[a.path] = tuple(x.value for x in args if isinstance(x, Number))
        else:
            out[a.path] = None
    return out


class Transaction:
    """One command and its responses (ack -> data -> done / error)."""

    def __init__(self, command: Command, line: str, loop: asyncio.AbstractEventLoop) -> None:
        self.command = command
        self.line = line
        self.tag = command.tag
        self.data: list[Response] = []
        self.errors: list[Error] = []
        self.acked: asyncio.Future[None] = loop.create_future()
        self.done: asyncio.Future[None] = loop.create_future()
        self.daemon: Daemon | None = None

    def __repr__(self) -> str:
        state = "done" if self.done.done() else "acked" if self.acked.done() else "sent"
        return f"<Transaction {self.line!r} {state}>"

    @property
    def warnings(self) -> list[Error]:
        """Errors of class 0 and 1 (information and warnings such as 0504)."""
        return [e for e in self.errors if e.severity < 2]

    @property
    def items(self) -> tuple[Arg, ...]:
        """All data items of all ``#`` lines, in order."""
        return tuple(a for r in self.data for a in r.items)

    def values(self) -> dict[str, Value]:
        """The data items by name (see :func:`item_values`)."""
        return item_values(self.items)

    def failure(self) -> IppError | None:
        """The error to raise: the first of class 2 or higher, if any."""
        severe = [e for e in self.errors if e.severity >= 2]
        if not severe:
            return None
        return IppError(severe[0], tag=self.tag, command=self.command.name, errors=self.errors)

    async def wait(self, timeout: float | None = None) -> Transaction:
        """Wait for ``%``; raise :class:`IppError` for a severe error.

        Raises
        ------
        IppError
            If the server reported an error of class >= 2.
        ConnectionClosed
            If the connection was lost first.
        TimeoutError
            After ``timeout`` seconds (the transaction stays pending).
        """
        await asyncio.wait_for(asyncio.shield(self.done), timeout)
        err = self.failure()
        if err is not None:
            raise err
        return self

    def __await__(self) -> Any:
        return self.wait().__await__()

    # called by the client's reader
    def _feed(self, resp: Response) -> None:
        if resp.kind == ACK:
            if not self.acked.done():
                self.acked.set_result(None)
        elif resp.kind == DATA:
            if self.daemon is not None:
                self.daemon._report(resp)
            else:
                self.data.append(resp)
        elif resp.kind == ERROR:
            if resp.error is not None:
                self.errors.append(resp.error)
        elif resp.kind == DONE:
            if not self.acked.done():
                self.acked.set_result(None)
            if not self.done.done():
                self.done.set_result(None)

    def _fail(self, exc: BaseException) -> None:
        for fut in (self.acked, self.done):
            if not fut.done():
                fut.set_exception(exc)
                fut.exception()  # mark retrieved: nobody may be waiting


class Daemon:
    """A position-report daemon (``OnMoveReportE``): an async iterator of reports.

    Each report is a mapping such as ``{"X": 10.0, "Y": 20.0, "Z": 30.0}``.
    ``latest`` holds the newest; a ``callback`` (if given) is called with each.
    The iterator ends when the daemon is stopped or the connection is lost.
    Up to ``maxlen`` unread reports are kept (older ones are dropped).
    """

    _END: Any = object()

    def __init__(self, client: Client, tag: str,
                 callback: Callable[[dict[str, Value]], Any] | None = None,
                 maxlen: int = 1000) -> None:
        self.client = client
        self.tag = tag
        self.callback = callback
        self.latest: dict[str, Value] | None = None
        self.count = 0
        self.stopped = False
        self._queue: deque[Any] = deque(maxlen=maxlen)
        self._wake = asyncio.Event()
        self.transaction: Transaction | None = None

    def _report(self, resp: Response) -> None:
        if self.stopped:
            return
        values = item_values(resp.items)
        self.latest = values
        self.count += 1
        self._queue.append(values)
        self._wake.set()
        if self.callback is not None:
            try:
                self.callback(values)
            except Exception:
                log.exception("daemon %s callback failed", self.tag)

    def _stop(self) -> None:
        if not self.stopped:
            self.stopped = True
            self._queue.append(self._END)
            self._wake.set()

    def __aiter__(self) -> AsyncIterator[dict[str, Value]]:
        return self._iter()

    async def _iter(self) -> AsyncIterator[dict[str, Value]]:
        while True:
            while not self._queue:
                self._wake.clear()
                await self._wake.wait()
            item = self._queue.popleft()
            if item is self._END:
                return
            yield item

    async def next(self, timeout: float | None = None) -> dict[str, Value]:
        """The next report.

        Raises
        ------
        StopAsyncIteration
            If the daemon was stopped.
        TimeoutError
            If none arrives within ``timeout`` seconds.
        """
        async def one() -> dict[str, Value]:
            async for item in self:
                return item
            raise StopAsyncIteration
        return await asyncio.wait_for(one(), timeout)

    async def stop(self, timeout: float | None = None) -> None:
        """Send ``StopDaemon(tag)`` and wait for it."""
        await self.client.stop_daemon(self, timeout=timeout)

    async def __aenter__(self) -> Daemon:
        if self.transaction is not None:
            await self.transaction.wait()
        return self

    async def __aexit__(self, *exc: object) -> None:
        if not self.stopped and not self.client.closed:
            with contextlib.suppress(ConnectionClosed, IppError):
                await self.stop()


class Client:
    """Asynchronous I++ DME client over one :class:`LineStream`.

    Parameters
    ----------
    stream : LineStream
        A connected stream (TCP or in-memory).
    timeout : float
        Default seconds to wait for a transaction's ``%`` in the convenience
        methods (moves can take long).
    ack_timeout : float
        Seconds to wait for an ``&`` before :meth:`send` raises ``TimeoutError``.
    strict : bool
        Parse responses strictly (NIST rules) instead of leniently.
    """

    def __init__(self, stream: LineStream, *, timeout: float = 120.0,
                 ack_timeout: float = 30.0, strict: bool = False,
                 first_tag: int = 1) -> None:
        self.stream = stream
        self.timeout = timeout
        self.ack_timeout = ack_timeout
        self.strict = strict
        self._loop = asyncio.get_running_loop()
        self._pending: dict[str, Transaction] = {}
        self._daemons: dict[str, Daemon] = {}
        self._tags = TagCounter(first_tag)
        self._ack_gate = asyncio.Lock()
        self._write_lock = asyncio.Lock()
        self._event_handlers: list[Callable[[Response], Any]] = []
        self._events: deque[Response] = deque(maxlen=1000)
        self._event_wake = asyncio.Event()
        self.anomalies: list[str] = []
        self.closed: BaseException | None = None
        self._awaiting_ack: Transaction | None = None
        self._reader = self._loop.create_task(self._read_loop())

    # ------------------------------------------------------------ lifecycle

    @classmethod
    async def connect(cls, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                      **kwargs: Any) -> Client:
        """Open a TCP connection and wrap it."""
        return cls(await open_connection(host, port), **kwargs)

    async def close(self) -> None:
        """Close the connection (pending transactions fail with ConnectionClosed)."""
        await self.stream.aclose()
        self._reader.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._reader
        self._shutdown(ConnectionClosed("client closed"))

    async def __aenter__(self) -> Client:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # --------------------------------------------------------------- reading

    async def _read_loop(self) -> None:
        try:
            while True:
                try:
                    line = await self.stream.read_line()
                except FramingError as exc:
                    self._anomaly(f"bad line from server: {exc}")
                    continue
                try:
                    resp = parse_response(line, strict=self.strict)
                except ParseError as exc:
                    self._anomaly(f"unparseable server line {line!r}: {exc}")
                    continue
                self._dispatch(resp)
        except ConnectionClosed as exc:
            self._shutdown(exc)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a bug here must not hang the callers
            log.exception("I++ client reader failed")
            self._shutdown(ConnectionClosed(f"client reader failed: {exc}"))

    def _anomaly(self, text: str) -> None:
        log.warning("%s", text)
        self.anomalies.append(text)
        del self.anomalies[:-100]

    def _dispatch(self, resp: Response) -> None:
        if resp.tag == EVENT_TAG or (resp.tag == "00000" and resp.kind != DATA):
            err = resp.error
            tr = self._awaiting_ack
            if (err is not None and err.code in _LINE_ERRORS and tr is not None
                    and not tr.acked.done()):
                # the server could not read our line, so it answered without
                # our tag (NIST: E0000 !, pyippdme: 00000 !): that line failed
                tr.errors.append(err)
                self._pending.pop(tr.tag, None)
                self._daemons.pop(tr.tag, None)
                tr._feed(Response(tr.tag, DONE))
            self._events.append(resp)
            self._event_wake.set()
            for handler in list(self._event_handlers):
                try:
                    handler(resp)
                except Exception:
                    log.exception("I++ event handler failed")
            return
        tr = self._pending.get(resp.tag)
        if tr is not None:
            tr._feed(resp)
            if resp.kind == DONE:
                del self._pending[resp.tag]
                self._completed(tr)
            return
        daemon = self._daemons.get(resp.tag)
        if daemon is not None and resp.kind == DATA:
            daemon._report(resp)
            return
        self._anomaly(f"line for no open transaction: {resp.format()!r}")

    def _completed(self, tr: Transaction) -> None:
        name = tr.command.name
        if tr.daemon is not None and tr.failure() is not None:
            self._drop_daemon(tr.tag)
        elif name == "StopDaemon" and not tr.failure():
            arg = tr.command.args[0] if tr.command.args else None
            if isinstance(arg, EventTag):
                self._drop_daemon(arg.tag)
        elif name in ("StopAllDaemons", "EndSession"):
            for tag in list(self._daemons):
                self._drop_daemon(tag)

    def _drop_daemon(self, tag: str) -> None:
        daemon = self._daemons.pop(tag, None)
        if daemon is not None:
            daemon._stop()

    def _shutdown(self, exc: BaseException) -> None:
        if self.closed is None:
            self.closed = exc
        for tr in list(self._pending.values()):
            tr._fail(exc)
        self._pending.clear()
        for tag in list(self._daemons):
            self._drop_daemon(tag)
        self._event_wake.set()

    # ---------------------------------------------------------------- events

    def on_event(self, handler: Callable[[Response], Any]) -> Callable[[], None]:
        """Call ``handler(response)`` for every unsolicited ``E0000`` line.

        Returns a function that unsubscribes the handler.
        """
        self._event_handlers.append(handler)
        return lambda: self._event_handlers.remove(handler)

    async def next_event(self, timeout: float | None = None) -> Response:
        """The oldest unread unsolicited line (``E0000 #`` or ``E0000 !``).

        Raises
        ------
        TimeoutError, ConnectionClosed
        """
        async def one() -> Response:
            while not self._events:
                if self.closed is not None:
                    raise ConnectionClosed(str(self.closed))
                self._event_wake.clear()
                await self._event_wake.wait()
            return self._events.popleft()
        return await asyncio.wait_for(one(), timeout)

    # --------------------------------------------------------------- sending

    def in_use(self, tag: str) -> bool:
        """Whether ``tag`` belongs to a pending transaction or a live daemon."""
        return tag in self._pending or tag in self._daemons

    def _new_tag(self, name: str) -> str:
        event = is_event_name(name)
        for _ in range(100000):
            tag = self._tags.next(event)
            if not self.in_use(tag):
                return tag
        raise RuntimeError("no free I++ tag")

    async def send(self, name: str, *args: Arg, timeout: float | None = None) -> Transaction:
        """Send ``name(args)`` with a fresh tag; returns once the server acked it.

        Raises
        ------
        ConnectionClosed
            If the connection is lost.
        TimeoutError
            If no ack arrives within ``ack_timeout`` (or ``timeout``).
        """
        tag = self._new_tag(name)
        return await self.send_command(Command(tag, name, tuple(args)), timeout=timeout)

    async def send_command(self, command: Command, *,
                           timeout: float | None = None) -> Transaction:
        """Send a prepared command with its own tag (see :meth:`send`).

        Raises
        ------
        ValueError
            If the tag is still in use.
        """
        return await self._send(command, format_command(command), timeout)

    async def send_raw(self, line: str, *, timeout: float | None = None) -> Transaction:
        """Send a command line verbatim (playing a program file; ``line`` without CR LF).

        The line must be a well-formed command (any name); its tag is used as is.

        Raises
        ------
        ParseError
            If the line is not a command.
        ValueError
            If its tag is still in use.
        """
        return await self._send(parse_command(line, strict=False), line, timeout)

    async def _send(self, command: Command, line: str,
                    timeout: float | None) -> Transaction:
        if self.closed is not None:
            raise ConnectionClosed(f"connection closed: {self.closed}")
        wait_ack = self.ack_timeout if timeout is None else timeout
        if command.is_event:
            # the fast queue: never held up by a command waiting for its ack
            return await self._write(command, line)
        async with self._ack_gate:
            tr = await self._write(command, line)
            self._awaiting_ack = tr
            try:
                if command.name == "StartSession":
                    # nothing else may go out before StartSession's %
                    await asyncio.wait_for(asyncio.shield(tr.done), wait_ack)
                else:
                    await asyncio.wait_for(asyncio.shield(tr.acked), wait_ack)
            except TimeoutError:
                raise TimeoutError(f"no ack for {line!r} within {wait_ack} s") from None
            finally:
                self._awaiting_ack = None
        return tr

    async def _write(self, command: Command, line: str) -> Transaction:
        if self.in_use(command.tag):
            raise ValueError(f"tag {command.tag} is still in use")
        tr = Transaction(command, line, self._loop)
        if command.name == "OnMoveReportE" or command.name.endswith("ReportE"):
            daemon = Daemon(self, command.tag)
            tr.daemon = daemon
            daemon.transaction = tr
            self._daemons[command.tag] = daemon
        self._pending[command.tag] = tr
        try:
            async with self._write_lock:
                await self.stream.write_line(line)
        except BaseException:
            self._pending.pop(command.tag, None)
            self._daemons.pop(command.tag, None)
            raise
        return tr

    async def run_program(self, steps: Iterable[Any], *, stop_on_error: bool = True,
                          timeout: float | None = None,
                          on_step: Callable[[Any, Transaction], Any] | None = None
                          ) -> list[Transaction]:
        """Play a program: send each command in order and wait for its ``%``.

        Parameters
        ----------
        steps : iterable of ProgramStep, Command or str
            Program steps (:func:`~cmmvision.ippdme.program.read_program`),
            commands, or raw lines (sent verbatim).
        stop_on_error : bool
            Raise the first :class:`IppError` (class >= 2); otherwise go on and
            leave the errors in the returned transactions.
        on_step : callable, optional
            Called with ``(step, transaction)`` after each completed step.

        Returns
        -------
        list of Transaction
            One per step, in order.
        """
        done: list[Transaction] = []
        limit = self.timeout if timeout is None else timeout
        for step in steps:
            cmd = getattr(step, "command", step)
            tr = await (self.send_raw(cmd) if isinstance(cmd, str) else self.send_command(cmd))
            await asyncio.wait_for(asyncio.shield(tr.done), limit)
            done.append(tr)
            if on_step is not None:
                on_step(step, tr)
            failure = tr.failure()
            if failure is not None and stop_on_error:
                raise failure
        return done

    async def call(self, name: str, *args: Arg, timeout: float | None = None) -> Transaction:
        """Send and wait for completion (``%``); raises :class:`IppError` on a severe error."""
        tr = await self.send(name, *args)
        return await tr.wait(self.timeout if timeout is None else timeout)

    # ----------------------------------------------------------- convenience

    async def start_session(self) -> None:
        """``StartSession()``."""
        await self.call("StartSession")

    async def end_session(self) -> None:
        """``EndSession()`` (also ends every daemon)."""
        await self.call("EndSession")

    async def home(self, timeout: float | None = None) -> None:
        """``Home()``: moves the machine to its home position."""
        await self.call("Home", timeout=timeout)

    async def is_homed(self) -> bool:
        """``IsHomed()``."""
        return bool((await self.call("IsHomed")).values().get("IsHomed"))

    async def goto(self, x: float | None = None, y: float | None = None,
                   z: float | None = None, *, a: float | None = None, b: float | None = None,
                   c: float | None = None, r: float | None = None,
                   timeout: float | None = None) -> None:
        """``GoTo(X(x), Y(y), Z(z), ...)`` with the given axes (mm, degrees)."""
        items = axes(x=x, y=y, z=z, r=r, a=a, b=b, c=c)
        if not items:
            raise ValueError("goto needs at least one axis")
        await self.call("GoTo", *items, timeout=timeout)

    async def ptmeas(self, x: float | None = None, y: float | None = None,
                     z: float | None = None, ijk: tuple[float, float, float] | None = None,
                     *, timeout: float | None = None) -> dict[str, Value]:
        """``PtMeas(X(x), Y(y), Z(z), IJK(i, j, k))``: the measured point's reported items."""
        items: list[Arg] = list(axes(x=x, y=y, z=z))
        if not items:
            raise ValueError("ptmeas needs at least one of x, y, z")
        if ijk is not None:
            items.append(prop("IJK", *ijk))
        return (await self.call("PtMeas", *items, timeout=timeout)).values()

    async def get(self, *paths: str) -> dict[str, Value]:
        """``Get(P(), ...)`` for the given items (``"X"``, ``"Tool.A"`` ...)."""
        return (await self.call("Get", *[Name(p, ()) for p in paths])).values()

    async def get_position(self, *paths: str) -> tuple[float, ...]:
        """The current position, ``Get(X(), Y(), Z())`` by default, as floats."""
        paths = paths or ("X", "Y", "Z")
        values = await self.get(*paths)
        try:
            return tuple(float(values[p]) for p in paths)  # type: ignore[arg-type]
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(f"server answered Get without {exc}", code=8) from exc

    async def set_prop(self, path: str | Mapping[str, float], value: float | None = None
                       ) -> list[Error]:
        """``SetProp(path(value), ...)``; returns the warnings (0504: value clamped)."""
        pairs = dict(path) if isinstance(path, Mapping) else {path: value}
        if any(v is None for v in pairs.values()):
            raise ValueError("set_prop needs a value for every property")
        tr = await self.call("SetProp", *[prop(p, v) for p, v in pairs.items()])  # type: ignore[arg-type]
        return tr.warnings

    async def get_prop(self, *paths: str) -> Any:
        """``GetProp(path(), ...)``: one value for one path, else a mapping."""
        tr = await self.call("GetProp", *[Name(p, ()) for p in paths])
        values = tr.values()
        return values.get(paths[0]) if len(paths) == 1 else values

    async def change_tool(self, name: str, timeout: float | None = None) -> None:
        """``ChangeTool("name")`` (may move the machine)."""
        await self.call("ChangeTool", String(name), timeout=timeout)

    async def set_tool(self, name: str) -> None:
        """``SetTool("name")``: tell the server which tool is mounted."""
        await self.call("SetTool", String(name))

    async def find_tool(self, name: str) -> None:
        """``FindTool("name")``."""
        await self.call("FindTool", String(name))

    async def enum_tools(self) -> list[str]:
        """``EnumTools()``: the tool names."""
        tr = await self.call("EnumTools")
        return [a.value for a in tr.items if isinstance(a, String)]

    async def set_coord_system(self, csy: str) -> None:
        """``SetCoordSystem(csy)`` (``MachineCsy``, ``PartCsy`` ...)."""
        await self.call("SetCoordSystem", enum(csy))

    async def clear_all_errors(self) -> None:
        """``ClearAllErrors()``."""
        await self.call("ClearAllErrors")

    async def abort(self, timeout: float | None = None) -> None:
        """``AbortE()``: stop motion now; returns after its ``%``.

        Afterwards the server wants ``ClearAllErrors()`` before anything else.
        """
        await self.call("AbortE", timeout=timeout)

    async def get_err_status(self) -> bool:
        """``GetErrStatusE()``: whether the server is in its error state."""
        return bool((await self.call("GetErrStatusE")).values().get("ErrStatus"))

    def on_move_report(self, *items: str, time_s: float | None = None,
                       dis_mm: float | None = None,
                       callback: Callable[[dict[str, Value]], Any] | None = None
                       ) -> _DaemonStart:
        """Start ``OnMoveReportE(Time(t), Dis(d), X(), Y(), Z() ...)``.

        Use as ``daemon = await cmm.on_move_report(time_s=0.1)`` or
        ``async with cmm.on_move_report(...) as daemon`` (stopped on exit).
        """
        args: list[Arg] = []
        if time_s is not None:
            args.append(prop("Time", time_s))
        if dis_mm is not None:
            args.append(prop("Dis", dis_mm))
        args += [Name(p, ()) for p in (items or ("X", "Y", "Z"))]
        return _DaemonStart(self, args, callback)

    async def stop_daemon(self, daemon: Daemon | str, timeout: float | None = None) -> None:
        """``StopDaemon(Etag)``; no reports of that daemon are delivered after it."""
        tag = daemon.tag if isinstance(daemon, Daemon) else daemon
        await self.call("StopDaemon", EventTag(tag), timeout=timeout)

    async def stop_all_daemons(self) -> None:
        """``StopAllDaemons()``."""
        await self.call("StopAllDaemons")


class _DaemonStart:
    """Awaitable / async context manager returned by :meth:`Client.on_move_report`."""

    def __init__(self, client: Client, args: list[Arg],
                 callback: Callable[[dict[str, Value]], Any] | None) -> None:
        self.client = client
        self.args = args
        self.callback = callback
        self.daemon: Daemon | None = None

    async def start(self) -> Daemon:
        tr = await self.client.send("OnMoveReportE", *self.args)
        assert tr.daemon is not None
        tr.daemon.callback = self.callback
        await tr.wait(self.client.timeout)
        self.daemon = tr.daemon
        return tr.daemon

    def __await__(self) -> Any:
        return self.start().__await__()

    async def __aenter__(self) -> Daemon:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        if self.daemon is not None:
            await self.daemon.__aexit__(*exc)


class SyncClient:
    """A blocking wrapper of :class:`Client` for scripts (the loop runs in a thread).

    Every public coroutine method of :class:`Client` is available as a plain
    method with the same arguments, e.g. ``SyncClient("127.0.0.1").goto(x=10)``.
    Daemon callbacks run in the client's thread.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 timeout: float = 120.0, **kwargs: Any) -> None:
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="ippdme-client",
                                        daemon=True)
        self._thread.start()
        self.timeout = timeout
        try:
            self.client: Client = self._run(Client.connect(host, port, timeout=timeout,
                                                           **kwargs))
        except BaseException:
            self._stop_loop()
            raise

    def _run(self, coro: Coroutine[Any, Any, T], timeout: float | None = None) -> T:
        fut = asyncio.run_coroutine_threadsafe(coro, self._loop)
        return fut.result(None if timeout is None else timeout)

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self.__dict__.get("client"), name)
        if not asyncio.iscoroutinefunction(attr):
            return attr

        def call(*args: Any, **kwargs: Any) -> Any:
            return self._run(attr(*args, **kwargs))
        call.__doc__ = attr.__doc__
        return call

    # the common commands, typed (the rest pass through __getattr__)
    def start_session(self) -> None:
        """``StartSession()`` (see :meth:`Client.start_session`)."""
        self._run(self.client.start_session())

    def end_session(self) -> None:
        """``EndSession()``."""
        self._run(self.client.end_session())

    def home(self, timeout: float | None = None) -> None:
        """``Home()``."""
        self._run(self.client.home(timeout=timeout))

    def goto(self, x: float | None = None, y: float | None = None, z: float | None = None, *,
             a: float | None = None, b: float | None = None, c: float | None = None,
             r: float | None = None, timeout: float | None = None) -> None:
        """``GoTo(X(x), Y(y), Z(z), ...)`` with the given axes (mm, degrees)."""
        self._run(self.client.goto(x, y, z, a=a, b=b, c=c, r=r, timeout=timeout))

    def ptmeas(self, x: float | None = None, y: float | None = None, z: float | None = None,
               ijk: tuple[float, float, float] | None = None, *,
               timeout: float | None = None) -> dict[str, Value]:
        """``PtMeas(X(x), Y(y), Z(z), IJK(i, j, k))``: the measured point's reported items."""
        return self._run(self.client.ptmeas(x, y, z, ijk, timeout=timeout))

    def get_position(self, *paths: str) -> tuple[float, ...]:
        """The current position, ``Get(X(), Y(), Z())`` by default, as floats."""
        return self._run(self.client.get_position(*paths))

    def on_move_report(self, *items: str, time_s: float | None = None,
                       dis_mm: float | None = None,
                       callback: Callable[[dict[str, Value]], Any] | None = None) -> Daemon:
        """Start a daemon; read ``daemon.latest`` or pass a callback; stop with ``stop_daemon``."""
        start = self.client.on_move_report(*items, time_s=time_s, dis_mm=dis_mm,
                                           callback=callback)
        return self._run(start.start())

    def send_raw(self, line: str) -> Transaction:
        """Send a line verbatim and wait for its ``%`` (raises IppError on a severe error)."""
        async def go() -> Transaction:
            tr = await self.client.send_raw(line)
            return await tr.wait(self.timeout)
        return self._run(go())

    def _stop_loop(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)
        self._loop.close()

    def close(self) -> None:
        """Close the connection and stop the thread."""
        if "client" in self.__dict__:
            with contextlib.suppress(Exception):
                self._run(self.client.close(), timeout=5)
        self._stop_loop()

    def __enter__(self) -> SyncClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
