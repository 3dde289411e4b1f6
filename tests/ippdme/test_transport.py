"""Tests of CR LF framing, limits, closes and resets (cmmvision.ippdme.transport)."""

from __future__ import annotations

import asyncio
import logging

import pytest

from cmmvision.exceptions import ConnectionClosed
from cmmvision.ippdme.transport import (
    IllegalCharacter,
    LineStream,
    LineTooLong,
    MemoryNetwork,
    memory_pipe,
    open_connection,
    server_address,
    start_server,
)

from .aio import run


@run
async def test_lines_round_trip_and_split_across_writes() -> None:
    a, b = await memory_pipe()
    await a.write_line("00001 StartSession()")
    await a.write_lines(["00002 Home()", "00003 IsHomed()"])
    a.write_raw(b"00004 Get(X(), ")
    a.write_raw(b"Y())\r")
    a.write_raw(b"\n00005 EndSession()\r\n")
    got = [await b.read_line() for _ in range(5)]
    assert got == ["00001 StartSession()", "00002 Home()", "00003 IsHomed()",
                   "00004 Get(X(), Y())", "00005 EndSession()"]
    assert (a.lines_out, b.lines_in) == (3, 5)
    assert b.buffered() == 0


@run
async def test_illegal_bytes_are_0007_with_tag_and_the_stream_recovers() -> None:
    a, b = await memory_pipe()
    a.write_raw(b"00007 GoTo(X(\xff))\r\n00008 Go\nTo()\r\n00009 Home()\r\n")
    with pytest.raises(IllegalCharacter, match="0xff at column 14") as info:
        await b.read_line()
    assert (info.value.code, info.value.tag) == (7, "00007")
    with pytest.raises(IllegalCharacter, match="0x0a") as info:  # a stray LF
        await b.read_line()
    assert info.value.tag == "00008"
    assert await b.read_line() == "00009 Home()"


@run
async def test_line_length_limit_counts_cr_lf_and_recovers() -> None:
    a, b = await memory_pipe(max_line=64)
    fits = "00001 " + "X" * 56                      # 62 + CR LF = 64
    await a.write_line(fits)
    a.write_raw(("00002 " + "Y" * 57).encode() + b"\r\n")  # 65 bytes
    a.write_raw(b"00003 " + b"Z" * 30)                 # an overlong line in pieces
    for _ in range(10):
        a.write_raw(b"Z" * 30)
        await asyncio.sleep(0)
    a.write_raw(b"\r\n00004 Home()\r\n")
    assert await b.read_line() == fits
    with pytest.raises(LineTooLong, match="65 bytes exceeds 64") as info:
        await b.read_line()
    assert info.value.tag == "00002" and info.value.code == 7
    with pytest.raises(LineTooLong, match="338 bytes exceeds 64") as info:
        await b.read_line()
    assert info.value.tag == "00003"
    assert await b.read_line() == "00004 Home()"
    assert b.buffered() == 0
    with pytest.raises(ValueError, match="exceeds 64"):
        await a.write_line("00005 " + "Q" * 60)


@run
async def test_default_limit_accepts_65536_bytes_with_cr_lf() -> None:
    a, b = await memory_pipe()
    line = "00001 " + "A" * (65536 - 8)
    await a.write_line(line)
    assert await b.read_line() == line
    a.write_raw(line.encode() + b"B\r\n")
    with pytest.raises(LineTooLong):
        await b.read_line()


@run
async def test_write_refuses_characters_outside_32_126() -> None:
    a, _ = await memory_pipe()
    for bad in ("00001 Home()\r", "00001 Ho\nme()", "00001 Gr\xfc\xdfe()"):
        with pytest.raises(ValueError, match="32..126"):
            await a.write_line(bad)


@run
async def test_half_close_delivers_the_rest_then_connection_closed() -> None:
    a, b = await memory_pipe()
    await a.write_line("00001 Home()")
    await a.write_eof()
    assert await b.read_line() == "00001 Home()"
    with pytest.raises(ConnectionClosed, match="peer closed"):
        await b.read_line()
    with pytest.raises(ConnectionClosed):  # and again: the state sticks
        await b.read_line()
    assert b.at_eof
    await b.write_line("00001 &")          # the other direction still works
    assert await a.read_line() == "00001 &"


@run
async def test_close_in_the_middle_of_a_line_is_reported() -> None:
    a, b = await memory_pipe()
    a.write_raw(b"00001 Ho")
    await a.aclose()
    with pytest.raises(ConnectionClosed, match="middle of a line"):
        await b.read_line()


@run
async def test_reset_raises_connection_closed_both_ways() -> None:
    a, b = await memory_pipe()
    await a.write_line("00001 Home()")
    a.abort()
    await asyncio.sleep(0)
    with pytest.raises(ConnectionClosed, match="reset"):
        await b.read_line()
    with pytest.raises(ConnectionClosed):
        await b.write_line("00001 &")


@run
async def test_read_timeout_keeps_the_stream_consistent() -> None:
    a, b = await memory_pipe()
    a.write_raw(b"00001 Ho")
    with pytest.raises(TimeoutError):
        await b.read_line(timeout=0.05)
    a.write_raw(b"me()\r\n")
    assert await b.read_line(timeout=1) == "00001 Home()"


@run
async def test_flow_control_bounds_buffered_data() -> None:
    a, b = await memory_pipe(max_buffer=16 * 1024)
    lines = [f"{n % 99999 + 1:05d} # " + "1," * 500 + "1" for n in range(400)]  # ~400 kB

    async def flood() -> None:
        for chunk in range(0, len(lines), 10):
            await a.write_lines(lines[chunk:chunk + 10])

    writer = asyncio.create_task(flood())
    await asyncio.sleep(0.05)
    assert not writer.done()                     # held by the reader's flow control
    assert b._reader._buffer.__len__() <= 3 * 16 * 1024 + 11 * 1010  # type: ignore[attr-defined]
    got = [await b.read_line() for _ in range(len(lines))]
    await writer
    assert got == lines


@run
async def test_async_iteration_ends_at_close() -> None:
    a, b = await memory_pipe()
    await a.write_lines(["00001 Home()", "00002 IsHomed()"])
    await a.aclose()
    assert [line async for line in b] == ["00001 Home()", "00002 IsHomed()"]


@run
async def test_memory_network_serves_refuses_and_survives_handler_bugs(
        caplog: pytest.LogCaptureFixture) -> None:
    net = MemoryNetwork()

    async def echo(stream: LineStream) -> None:
        async for line in stream:
            if line.endswith("Crash()"):
                raise RuntimeError("handler bug")
            await stream.write_line(line[:5] + " &")

    server = await net.start_server(echo, "cmm")
    with pytest.raises(OSError, match="in use"):
        await net.start_server(echo, "cmm")
    with pytest.raises(ConnectionRefusedError):
        await net.open_connection("guard")
    c1 = await net.open_connection("cmm")
    await c1.write_line("00001 Home()")
    assert await c1.read_line() == "00001 &"
    assert c1.peer == "cmm"
    with caplog.at_level(logging.ERROR, logger="cmmvision.ippdme.transport"):
        await c1.write_line("00002 Crash()")
        with pytest.raises(ConnectionClosed):
            await c1.read_line()
    assert "handler for" in caplog.text
    c2 = await net.open_connection("cmm")      # the server is still up
    await c2.write_line("00003 Home()")
    assert await c2.read_line() == "00003 &"
    await c2.aclose()
    server.close()
    await server.wait_closed()
    with pytest.raises(ConnectionRefusedError):
        await net.open_connection("cmm")


@run
async def test_tcp_loopback_server_and_client() -> None:
    async def ack(stream: LineStream) -> None:
        line = await stream.read_line()
        await stream.write_lines([line[:5] + " &", line[:5] + " %"])

    server = await start_server(ack, port=0)
    host, port = server_address(server)
    assert host == "127.0.0.1"
    async with server:
        client = await open_connection(host, port)
        await client.write_line("00001 StartSession()")
        assert [await client.read_line(timeout=2) for _ in range(2)] == ["00001 &", "00001 %"]
        with pytest.raises(ConnectionClosed):
            await client.read_line(timeout=2)
        await client.aclose()


@run
async def test_tcp_half_close_and_reset_are_clean() -> None:
    seen: list[str] = []
    ended: asyncio.Queue[str] = asyncio.Queue()

    async def server_side(stream: LineStream) -> None:
        while True:
            try:
                line = await stream.read_line()
            except ConnectionClosed as exc:
                await ended.put(str(exc))
                break
            seen.append(line)
        if line == "00001 Home()":   # after the peer's FIN this side can still write
            await stream.write_line('E0000 # KeyPress("bye")')

    server = await start_server(server_side, port=0)
    async with server:
        host, port = server_address(server)
        c1 = await open_connection(host, port)
        await c1.write_line("00001 Home()")
        await c1.write_eof()
        assert "peer closed" in await asyncio.wait_for(ended.get(), 2)
        assert await c1.read_line(timeout=2) == 'E0000 # KeyPress("bye")'
        with pytest.raises(ConnectionClosed):       # the server closed after its line
            await c1.read_line(timeout=2)
        await c1.aclose()
        c2 = await open_connection(host, port)
        await c2.write_line("00002 Home()")
        await asyncio.sleep(0.05)
        c2.abort()
        why = await asyncio.wait_for(ended.get(), 2)
        assert why.startswith(("connection reset", "peer closed")), why
        assert seen == ["00001 Home()", "00002 Home()"]
