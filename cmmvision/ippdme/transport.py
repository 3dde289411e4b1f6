"""CR LF line framing over asyncio streams, on TCP or an in-memory network.

Every I++ DME line, both ways, ends in CR LF and holds only bytes 32..126
[S 6.1.1, 6.2].  :class:`LineStream` wraps an ``asyncio.StreamReader`` /
``StreamWriter`` pair and

* returns each line without its CR LF (:meth:`LineStream.read_line`);
* refuses a line longer than ``max_line`` bytes including CR LF (65536 by
  default, NIST's reading of 1.4.3) with :class:`LineTooLong`, and a line
  with any other byte (8-bit data, NUL, a stray CR or LF) with
  :class:`IllegalCharacter`; both carry I++ error 0007 "Illegal character",
  the offending line's tag when it has one, and leave the stream usable:
  the next call returns the next line;
* bounds the data it buffers (``max_buffer``): the reader stops reading from
  the peer (TCP flow control) and a writer's ``drain`` waits while the peer
  does not read;
* turns the end of the peer's data (orderly close or half-close) and
  connection resets into :class:`~cmmvision.exceptions.ConnectionClosed`;
  after a half-close by the peer this side can still write.

The same class runs over TCP (:func:`open_connection`, :func:`start_server`,
which bind 127.0.0.1 by default, port 1294) and over :class:`MemoryNetwork`
/ :func:`memory_pipe`: connected in-memory stream pairs with the same flow
control, EOF and reset behaviour, so tests need no ports.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from typing import Any, Final

from cmmvision.exceptions import ConnectionClosed, ProtocolError

__all__ = ["DEFAULT_PORT", "MAX_LINE", "MAX_BUFFER", "LineStream", "FramingError",
           "IllegalCharacter", "LineTooLong", "Handler", "open_connection", "start_server",
           "server_address", "parse_address", "MemoryNetwork", "MemoryServer", "memory_pipe"]

log = logging.getLogger(__name__)

DEFAULT_PORT: Final = 1294
MAX_LINE: Final = 65536          # bytes including CR LF
MAX_BUFFER: Final = 1 << 20      # bytes buffered per direction before flow control
_CHUNK: Final = 1 << 16
_ILLEGAL_BYTES = re.compile(rb"[^\x20-\x7e]")
_ILLEGAL_TEXT = re.compile(r"[^\x20-\x7e]")

Handler = Callable[["LineStream"], Awaitable[None]]


class FramingError(ProtocolError):
    """A line that could not be delivered; the stream stays usable.

    Attributes
    ----------
    raw : bytes
        The offending line without CR LF (truncated to ``max_line`` bytes).
    tag : str or None
        The line's tag when its first six bytes form a valid one.
    """

    def __init__(self, message: str, raw: bytes) -> None:
        self.raw = raw
        head = raw[:6]
        self.tag: str | None = None
        if len(head) == 6 and head[5:6] == b" " and head[1:5].isdigit() and (
                head[:1] == b"E" or head[:1].isdigit()):
            self.tag = head[:5].decode("ascii")
        super().__init__(message, code=7)


class IllegalCharacter(FramingError):
    """A line with a byte outside 32..126 (I++ error 0007)."""


class LineTooLong(FramingError):
    """A line longer than the stream's ``max_line`` (reported as I++ error 0007)."""


class LineStream:
    """One I++ DME connection end: CR LF lines in and out.

    Parameters
    ----------
    reader, writer : asyncio.StreamReader, asyncio.StreamWriter
        The byte streams (TCP or in-memory).
    max_line : int
        Longest accepted line in bytes, CR LF included (at least 65536 is
        what the spec asks a server to accept).
    max_buffer : int
        High-water mark of the write buffer; :meth:`write_line` waits above it.
    """

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, *,
                 max_line: int = MAX_LINE, max_buffer: int = MAX_BUFFER) -> None:
        if max_line < 8:
            raise ValueError(f"max_line must be at least 8 bytes, got {max_line}")
        self._reader = reader
        self._writer = writer
        self.max_line = int(max_line)
        self.max_buffer = int(max_buffer)
        self._buf = bytearray()
        self._pos = 0
        self._scan = 0
        self._dropping = False
        self._dropped = 0
        self._first_dropped = b""
        self._closed_reason: str | None = None
        self.lines_in = 0
        self.lines_out = 0
        self.bytes_in = 0
        self.bytes_out = 0
        with contextlib.suppress(AttributeError, NotImplementedError, RuntimeError):
            writer.transport.set_write_buffer_limits(high=self.max_buffer)

    # ------------------------------------------------------------------ info

    @property
    def peer(self) -> Any:
        """The peer's address (``(host, port)`` on TCP, a name in memory)."""
        return self._writer.get_extra_info("peername")

    @property
    def at_eof(self) -> bool:
        """Whether the peer's data has ended (and every line was read)."""
        return self._closed_reason is not None

    @property
    def is_closing(self) -> bool:
        """Whether this side was closed or the connection was lost."""
        return self._writer.is_closing()

    def buffered(self) -> int:
        """Bytes received and not yet returned as lines."""
        return len(self._buf) - self._pos

    def write_buffer_size(self) -> int:
        """Bytes written and not yet taken by the peer (0 in memory: writes are direct)."""
        try:
            return int(self._writer.transport.get_write_buffer_size())
        except (AttributeError, NotImplementedError, RuntimeError):
            return 0

    # --------------------------------------------------------------- reading

    async def read_line(self, timeout: float | None = None) -> str:
        """The next line, without CR LF.

        Parameters
        ----------
        timeout : float, optional
            Seconds to wait; ``TimeoutError`` after that (the stream stays
            consistent: a later call continues where this one stopped).

        Raises
        ------
        IllegalCharacter, LineTooLong
            For a bad line (already consumed; the next call reads the next line).
        ConnectionClosed
            When the peer closed or reset the connection (also on every later call).
        TimeoutError
            When ``timeout`` passed without a complete line.
        """
        if timeout is None:
            return await self._read_line()
        async with asyncio.timeout(timeout):
            return await self._read_line()

    async def _read_line(self) -> str:
        buf = self._buf
        while True:
            idx = buf.find(b"\r\n", self._scan)
            if idx >= 0:
                raw = bytes(buf[self._pos:idx])
                self._pos = self._scan = idx + 2
                if self._pos >= len(buf) or self._pos > _CHUNK:
                    del buf[:self._pos]
                    self._pos = self._scan = 0
                if self._dropping:
                    total = self._dropped + len(raw) + 2
                    first = self._first_dropped
                    self._dropping, self._dropped, self._first_dropped = False, 0, b""
                    raise LineTooLong(f"line of {total} bytes exceeds {self.max_line}", first)
                if len(raw) + 2 > self.max_line:
                    raise LineTooLong(f"line of {len(raw) + 2} bytes exceeds {self.max_line}",
                                      raw[:self.max_line])
                m = _ILLEGAL_BYTES.search(raw)
                if m is not None:
                    raise IllegalCharacter(
                        f"Illegal character {raw[m.start()]:#04x} at column {m.start() + 1}",
                        raw)
                self.lines_in += 1
                return raw.decode("ascii")
            # no complete line buffered: an overlong partial line is dropped as it
            # arrives (keeping a final CR, which may start the CR LF)
            pending = len(buf) - self._pos
            keep_cr = 1 if pending and buf[-1] == 13 else 0
            if self._dropping or pending - keep_cr > self.max_line - 2:
                if not self._dropping:
                    self._dropping = True
                    self._first_dropped = bytes(buf[self._pos:self._pos + self.max_line])
                self._dropped += pending - keep_cr
                del buf[:len(buf) - keep_cr]
                self._pos = 0
            self._scan = max(self._pos, len(buf) - 1)
            if self._closed_reason is not None:
                raise ConnectionClosed(self._closed_reason)
            try:
                chunk = await self._reader.read(_CHUNK)
            except (ConnectionError, OSError) as exc:
                self._closed_reason = f"connection reset: {exc}"
                raise ConnectionClosed(self._closed_reason) from exc
            if not chunk:
                partial = len(buf) - self._pos + self._dropped
                self._closed_reason = ("peer closed the connection"
                                       + (f" in the middle of a line ({partial} bytes dropped)"
                                          if partial else ""))
                del buf[:]
                self._pos = self._scan = self._dropped = 0
                self._dropping = False
                raise ConnectionClosed(self._closed_reason)
            self.bytes_in += len(chunk)
            buf += chunk

    def __aiter__(self) -> AsyncIterator[str]:
        return self._iter()

    async def _iter(self) -> AsyncIterator[str]:
        """Lines until the peer closes (framing errors propagate)."""
        while True:
            try:
                line = await self.read_line()
            except ConnectionClosed:
                return
            yield line

    # --------------------------------------------------------------- writing

    def _encode(self, line: str) -> bytes:
        m = _ILLEGAL_TEXT.search(line)
        if m is not None:
            raise ValueError(f"I++ lines hold only characters 32..126, got {m.group()!r} "
                             f"at column {m.start() + 1}")
        if len(line) + 2 > self.max_line:
            raise ValueError(f"line of {len(line) + 2} bytes exceeds {self.max_line}")
        return line.encode("ascii") + b"\r\n"

    def _check_open(self) -> None:
        if self._writer.is_closing():
            raise ConnectionClosed("connection is closed")

    async def write_line(self, line: str) -> None:
        """Send one line (CR LF appended) and wait while the peer is not reading.

        Raises
        ------
        ValueError
            If the line holds a character outside 32..126 or is too long.
        ConnectionClosed
            If the connection is closed or was reset.
        """
        data = self._encode(line)
        self._check_open()
        self._writer.write(data)
        self.lines_out += 1
        self.bytes_out += len(data)
        await self.drain()

    async def write_lines(self, lines: Iterable[str]) -> None:
        """Send several lines in one write (then drain once)."""
        data = b"".join([self._encode(line) for line in lines])
        if not data:
            return
        self._check_open()
        self._writer.write(data)
        self.lines_out += data.count(b"\r\n")
        self.bytes_out += len(data)
        await self.drain()

    def write_raw(self, data: bytes) -> None:
        """Queue bytes exactly as given (a proxy forwarding a peer's bytes; tests).

        Raises
        ------
        ConnectionClosed
            If the connection is closed.
        """
        self._check_open()
        self._writer.write(data)
        self.bytes_out += len(data)

    async def drain(self) -> None:
        """Wait until the write buffer is below ``max_buffer``.

        Raises
        ------
        ConnectionClosed
            If the connection was lost.
        """
        try:
            await self._writer.drain()
        except (ConnectionError, OSError) as exc:
            raise ConnectionClosed(f"connection reset: {exc}") from exc

    async def write_eof(self) -> None:
        """Half-close: the peer sees the end of data; this side can still read."""
        if self._writer.can_write_eof() and not self._writer.is_closing():
            self._writer.write_eof()

    # --------------------------------------------------------------- closing

    def close(self) -> None:
        """Close this side (the peer sees the end of data)."""
        self._writer.close()

    def abort(self) -> None:
        """Drop the connection at once (the peer sees a reset)."""
        self._writer.transport.abort()

    async def aclose(self) -> None:
        """Close and wait until the connection is gone."""
        self._writer.close()
        with contextlib.suppress(ConnectionError, OSError):
            await self._writer.wait_closed()

    async def __aenter__(self) -> LineStream:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()


# --------------------------------------------------------------------- TCP


async def open_connection(host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                          max_line: int = MAX_LINE, max_buffer: int = MAX_BUFFER,
                          timeout: float | None = 10.0) -> LineStream:
    """Connect to an I++ DME server over TCP.

    Raises
    ------
    OSError
        If the connection cannot be made (refused, unreachable).
    TimeoutError
        If it takes longer than ``timeout`` seconds.
    """
    async with asyncio.timeout(timeout):
        reader, writer = await asyncio.open_connection(host, port, limit=max_buffer)
    return LineStream(reader, writer, max_line=max_line, max_buffer=max_buffer)


async def _serve_one(handler: Handler, stream: LineStream) -> None:
    try:
        await handler(stream)
    except ConnectionClosed:
        pass
    except Exception:  # a handler's bug must not take the server down
        log.exception("I++ connection handler for %s failed", stream.peer)
    finally:
        await stream.aclose()


async def start_server(handler: Handler, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                       *, max_line: int = MAX_LINE, max_buffer: int = MAX_BUFFER
                       ) -> asyncio.Server:
    """Serve I++ DME over TCP: ``handler(stream)`` runs once per connection.

    Binds 127.0.0.1 unless told otherwise; ``port=0`` picks a free port (see
    :func:`server_address`).  The stream is closed when the handler returns;
    ``ConnectionClosed`` ends a handler quietly, other exceptions are logged
    and do not stop the server.
    """
    async def connected(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        stream = LineStream(reader, writer, max_line=max_line, max_buffer=max_buffer)
        try:
            await _serve_one(handler, stream)
        except asyncio.CancelledError:
            # this task is the top of the connection (shutdown cancels it); ending
            # it normally avoids Python 3.11's "Exception in callback" log from
            # StreamReaderProtocol, which calls task.exception() on it
            writer.transport.abort()

    return await asyncio.start_server(connected, host, port, limit=max_buffer)


def server_address(server: asyncio.Server) -> tuple[str, int]:
    """The ``(host, port)`` a TCP server listens on."""
    sock = server.sockets[0]
    host, port = sock.getsockname()[:2]
    return str(host), int(port)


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


# ---------------------------------------------------------------- in memory


class _MemoryTransport(asyncio.Transport):
    """One end of an in-memory byte pipe with TCP-like close, reset and flow control."""

    def __init__(self, loop: asyncio.AbstractEventLoop, name: str) -> None:
        super().__init__()
        self._loop = loop
        self._name = name
        self._protocol: Any = None
        self.peer: _MemoryTransport | None = None
        self._closing = False
        self._eof_sent = False
        self._lost = False
        self._paused_peer = False

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        if name == "peername":
            return self.peer._name if self.peer is not None else default
        if name == "sockname":
            return self._name
        return default

    def set_protocol(self, protocol: Any) -> None:
        self._protocol = protocol

    def get_protocol(self) -> Any:
        return self._protocol

    def is_closing(self) -> bool:
        return self._closing

    def write(self, data: bytes | bytearray | memoryview) -> None:
        peer = self.peer
        if self._closing or self._eof_sent or peer is None or peer._lost or peer._closing:
            return  # like a socket whose peer is gone: the data is lost
        if data:
            peer._protocol.data_received(bytes(data))

    def can_write_eof(self) -> bool:
        return True

    def write_eof(self) -> None:
        if self._eof_sent or self._closing:
            return
        self._eof_sent = True
        peer = self.peer
        if peer is not None and not peer._lost:
            peer._protocol.eof_received()

    def close(self) -> None:
        if self._closing:
            return
        self.write_eof()
        self._closing = True
        self._loop.call_soon(self._lose, None)

    def abort(self) -> None:
        if self._lost:
            return
        self._closing = True
        peer = self.peer
        if peer is not None and not peer._lost:
            peer._closing = True
            self._loop.call_soon(peer._lose, ConnectionResetError("connection reset by peer"))
        self._loop.call_soon(self._lose, None)

    def _lose(self, exc: BaseException | None) -> None:
        if self._lost:
            return
        self._lost = True
        self._closing = True
        if self._paused_peer and self.peer is not None and not self.peer._lost:
            self._paused_peer = False
            self.peer._protocol.resume_writing()
        self._protocol.connection_lost(exc)

    # our reader is full: hold the peer's writer (its drain() waits)
    def pause_reading(self) -> None:
        peer = self.peer
        if not self._paused_peer and peer is not None and not peer._lost:
            self._paused_peer = True
            peer._protocol.pause_writing()

    def resume_reading(self) -> None:
        peer = self.peer
        if self._paused_peer and peer is not None and not peer._lost:
            self._paused_peer = False
            peer._protocol.resume_writing()

    def is_reading(self) -> bool:
        return not self._lost

    def get_write_buffer_size(self) -> int:
        return 0

    def set_write_buffer_limits(self, high: int | None = None, low: int | None = None) -> None:
        return None


def _memory_end(loop: asyncio.AbstractEventLoop, transport: _MemoryTransport, limit: int
                ) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    reader = asyncio.StreamReader(limit=limit, loop=loop)
    protocol = asyncio.StreamReaderProtocol(reader, loop=loop)
    transport.set_protocol(protocol)
    protocol.connection_made(transport)
    return reader, asyncio.StreamWriter(transport, protocol, reader, loop)


async def memory_pipe(*, max_line: int = MAX_LINE, max_buffer: int = MAX_BUFFER,
                      names: tuple[str, str] = ("memory-a", "memory-b")
                      ) -> tuple[LineStream, LineStream]:
    """Two connected in-memory :class:`LineStream` ends (no sockets)."""
    loop = asyncio.get_running_loop()
    ta, tb = _MemoryTransport(loop, names[0]), _MemoryTransport(loop, names[1])
    ta.peer, tb.peer = tb, ta
    ra, wa = _memory_end(loop, ta, max_buffer)
    rb, wb = _memory_end(loop, tb, max_buffer)
    return (LineStream(ra, wa, max_line=max_line, max_buffer=max_buffer),
            LineStream(rb, wb, max_line=max_line, max_buffer=max_buffer))


class MemoryServer:
    """A server on a :class:`MemoryNetwork` (close it to stop accepting)."""

    def __init__(self, network: MemoryNetwork, address: str, handler: Handler,
                 max_line: int, max_buffer: int) -> None:
        self.network = network
        self.address = address
        self.handler = handler
        self.max_line = max_line
        self.max_buffer = max_buffer
        self.tasks: set[asyncio.Task[None]] = set()
        self.connections = 0
        self._closed = False

    def is_serving(self) -> bool:
        """Whether it still accepts connections."""
        return not self._closed

    def close(self) -> None:
        """Stop accepting connections (running handlers go on)."""
        self._closed = True
        if self.network._servers.get(self.address) is self:
            del self.network._servers[self.address]

    async def wait_closed(self) -> None:
        """Wait for every running handler to finish."""
        if self.tasks:
            await asyncio.gather(*list(self.tasks), return_exceptions=True)

    async def __aenter__(self) -> MemoryServer:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()
        for task in list(self.tasks):
            task.cancel()
        await self.wait_closed()


class MemoryNetwork:
    """Named in-memory servers and connections, with TCP semantics and no ports.

    Examples
    --------
    >>> net = MemoryNetwork()                                   # doctest: +SKIP
    >>> server = await net.start_server(handler, "cmm")         # doctest: +SKIP
    >>> stream = await net.open_connection("cmm")               # doctest: +SKIP
    """

    def __init__(self) -> None:
        self._servers: dict[str, MemoryServer] = {}

    async def start_server(self, handler: Handler, address: str = "cmm", *,
                           max_line: int = MAX_LINE, max_buffer: int = MAX_BUFFER
                           ) -> MemoryServer:
        """Serve ``handler(stream)`` for every connection to ``address``.

        Raises
        ------
        OSError
            If another server already listens on ``address``.
        """
        if address in self._servers:
            raise OSError(f"address {address!r} already in use")
        server = MemoryServer(self, address, handler, max_line, max_buffer)
        self._servers[address] = server
        return server

    async def open_connection(self, address: str = "cmm", *, max_line: int = MAX_LINE,
                              max_buffer: int = MAX_BUFFER) -> LineStream:
        """Connect to the server at ``address``.

        Raises
        ------
        ConnectionRefusedError
            If nothing listens there.
        """
        server = self._servers.get(address)
        if server is None or not server.is_serving():
            raise ConnectionRefusedError(f"no in-memory server at {address!r}")
        server.connections += 1
        client, served = await memory_pipe(
            max_line=max_line, max_buffer=max_buffer,
            names=(f"client-{server.connections}@{address}", address))
        served.max_line = server.max_line
        task = asyncio.get_running_loop().create_task(_serve_one(server.handler, served))
        server.tasks.add(task)
        task.add_done_callback(server.tasks.discard)
        return client
