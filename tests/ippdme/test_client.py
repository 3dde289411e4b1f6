"""Tests of the I++ DME client against a small scripted server (in memory, and one TCP)."""

from __future__ import annotations

import asyncio
import time
from typing import Any

import pytest

from cmmvision.exceptions import ConnectionClosed
from cmmvision.ippdme.client import Client, IppError, SyncClient, item_values
from cmmvision.ippdme.protocol import (
    Command,
    Error,
    Response,
    format_response,
    parse_command,
    parse_response,
    prop,
)
from cmmvision.ippdme.transport import (
    LineStream,
    MemoryNetwork,
    server_address,
    start_server,
)

from .aio import run


def err(tag: str, code: int, method: str, **kw: Any) -> str:
    return format_response(Response(tag, "!", Error.from_code(code, method, **kw)))


class ScriptedCmm:
    """A tiny scripted server: records what it receives, answers per command name."""

    def __init__(self) -> None:
        self.received: list[tuple[float, str]] = []
        self.sent: list[tuple[float, str]] = []
        self.delays: dict[str, float] = {}      # name -> delay before the ack
        self.done_delays: dict[str, float] = {}  # name -> delay before the %
        self.report_count = 3
        self.stream: LineStream | None = None
        self.tasks: list[asyncio.Task[None]] = []

    async def send(self, line: str) -> None:
        assert self.stream is not None
        self.sent.append((time.monotonic(), line))
        await self.stream.write_line(line)

    async def handle(self, stream: LineStream) -> None:
        self.stream = stream
        async for line in stream:
            self.received.append((time.monotonic(), line))
            cmd = parse_command(line, strict=False)
            self.tasks.append(asyncio.create_task(self.answer(cmd)))

    async def answer(self, cmd: Command) -> None:
        t = cmd.tag
        await asyncio.sleep(self.delays.get(cmd.name, 0))
        await self.send(f"{t} &")
        await asyncio.sleep(self.done_delays.get(cmd.name, 0))
        if cmd.name == "Get":
            values = {"X": 1.5, "Y": -2, "Z": 300, "Tool.A": 90}
            await self.send(f"{t} # " + ", ".join(f"{a.path}({values[a.path]})"  # type: ignore[union-attr]
                                                 for a in cmd.args))
        elif cmd.name == "PtMeas":
            x = cmd.arg("X").value()  # type: ignore[union-attr]
            await self.send(f"{t} # X({x + 0.001}), Y(2), Z(3)")
        elif cmd.name == "GoTo" and cmd.arg("X") is not None and cmd.arg("X").value() > 1000:  # type: ignore[union-attr]
            await self.send(err(t, 2500, "GoTo"))
        elif cmd.name == "SetProp":
            await self.send(err(t, 504, "SetProp"))
        elif cmd.name == "EnumTools":
            await self.send(f'{t} # "Probe1"')
            await self.send(f'{t} # "RefTool"')
        elif cmd.name == "OnMoveReportE":
            await self.send(f"{t} %")

            async def reports() -> None:
                for k in range(self.report_count):
                    await asyncio.sleep(0.01)
                    await self.send(f"{t} # X({k}), Y(0), Z(100)")
            self.tasks.append(asyncio.create_task(reports()))
            return
        await self.send(f"{t} %")


async def connected(cmm: ScriptedCmm, **kw: Any) -> Client:
    net = MemoryNetwork()
    await net.start_server(cmm.handle, "cmm")
    client = Client(await net.open_connection("cmm"), **kw)
    while cmm.stream is None:
        await asyncio.sleep(0)
    return client


@run
async def test_start_session_is_completed_before_anything_else_is_sent() -> None:
    cmm = ScriptedCmm()
    cmm.done_delays["StartSession"] = 0.1
    client = await connected(cmm)
    first = asyncio.create_task(client.start_session())
    await asyncio.sleep(0.01)
    await client.home()
    await first
    names = [parse_command(line).name for _, line in cmm.received]
    assert names == ["StartSession", "Home"]
    done_at = next(ts for ts, line in cmm.sent if line == "00001 %")
    home_at = cmm.received[1][0]
    assert home_at >= done_at
    await client.close()


@run
async def test_next_command_waits_for_the_ack_but_abort_does_not() -> None:
    cmm = ScriptedCmm()
    cmm.delays["GoTo"] = 0.15
    client = await connected(cmm)
    slow = asyncio.create_task(client.goto(x=10))
    await asyncio.sleep(0.02)
    follow = asyncio.create_task(client.home())
    await asyncio.sleep(0.02)
    await client.abort()   # overtakes the Home that waits for GoTo's ack
    await asyncio.gather(slow, follow)
    names = [parse_command(line).name for _, line in cmm.received]
    assert names == ["GoTo", "AbortE", "Home"]
    ack_at = next(ts for ts, line in cmm.sent if line == "00001 &")
    assert cmm.received[2][0] >= ack_at
    await client.close()


@run
async def test_transaction_data_errors_and_warnings() -> None:
    cmm = ScriptedCmm()
    client = await connected(cmm)
    assert await client.get_position() == (1.5, -2.0, 300.0)
    assert await client.get("Tool.A", "X") == {"Tool.A": 90.0, "X": 1.5}
    point = await client.ptmeas(10, 20, 30, ijk=(0, 0, 1))
    assert point == {"X": pytest.approx(10.001), "Y": 2.0, "Z": 3.0}
    assert parse_command(cmm.received[-1][1]).arg("IJK").numbers() == (0, 0, 1)  # type: ignore[union-attr]
    assert await client.enum_tools() == ["Probe1", "RefTool"]
    warnings = await client.set_prop("Tool.GoToPar.Speed", 9999)
    assert [w.code for w in warnings] == [504]
    with pytest.raises(IppError) as info:
        await client.goto(x=5000)
    e = info.value
    assert (e.code, e.severity, e.text, e.tag, e.command) == (
        2500, 3, "Machine limit encountered [Move Out Of Limits]", "00006", "GoTo")
    assert "I++ error 2500 (class 3)" in str(e)
    await client.close()


@run
async def test_overlapping_transactions_and_separate_tag_counters() -> None:
    cmm = ScriptedCmm()
    cmm.done_delays["GoTo"] = 0.05
    client = await connected(cmm)
    t1 = await client.send("GoTo", prop("X", 1))
    t2 = await client.send("GoTo", prop("X", 2))       # sent after t1's ack, before its %
    t3 = await client.send("GetErrStatusE")
    assert (t1.tag, t2.tag, t3.tag) == ("00001", "00002", "E0001")
    assert not t1.done.done()
    await asyncio.gather(t1.wait(), t2.wait(), t3.wait())
    cmm.done_delays["Home"] = 0.2
    home = await client.send_command(Command("00009", "Home"))
    with pytest.raises(ValueError, match="tag 00009 is still in use"):
        await client.send_command(Command("00009", "Home"))
    await home.wait()
    await (await client.send_command(Command("00009", "Home"))).wait()  # free again
    await client.close()


@run
async def test_daemon_reports_stream_until_stopped_and_tags_are_not_reused() -> None:
    cmm = ScriptedCmm()
    client = await connected(cmm)
    seen: list[dict[str, Any]] = []
    async with client.on_move_report("X", "Y", "Z", time_s=0.01, callback=seen.append) as d:
        assert d.tag == "E0001"
        tr = await client.send("GetErrStatusE")       # E0001 is taken by the daemon
        assert tr.tag == "E0002"
        got = [await d.next(timeout=1) for _ in range(3)]
    assert [g["X"] for g in got] == [0.0, 1.0, 2.0]
    assert seen == got and d.latest == {"X": 2.0, "Y": 0.0, "Z": 100.0}
    assert d.stopped and not client.in_use("E0001")
    assert [a async for a in d] == []                # the iterator has ended
    stop = parse_command(cmm.received[-1][1])
    assert stop.name == "StopDaemon" and stop.format() == "00001 StopDaemon(E0001)"
    await client.close()


@run
async def test_unsolicited_events_go_to_handlers_and_queue() -> None:
    cmm = ScriptedCmm()
    client = await connected(cmm)
    heard: list[Response] = []
    unsubscribe = client.on_event(heard.append)
    await cmm.send('E0000 # KeyPress("Done")')
    await cmm.send(err("E0000", 1009, "Machine"))
    ev1 = await client.next_event(timeout=1)
    ev2 = await client.next_event(timeout=1)
    assert item_values(ev1.items) == {"KeyPress": "Done"}
    assert ev2.error is not None and ev2.error.code == 1009
    assert heard == [ev1, ev2]
    unsubscribe()
    with pytest.raises(TimeoutError):
        await client.next_event(timeout=0.02)
    await client.close()


@run
async def test_ack_timeout_and_garbage_from_the_server() -> None:
    cmm = ScriptedCmm()
    cmm.delays["Home"] = 5
    client = await connected(cmm, ack_timeout=0.05)
    with pytest.raises(TimeoutError, match="no ack"):
        await client.home()
    await cmm.send("00077 # X(1)")                 # nobody asked
    assert cmm.stream is not None
    cmm.stream.write_raw(b"\xff\xfe garbage\r\n")   # not a line at all
    await asyncio.sleep(0.02)
    assert any("no open transaction" in a for a in client.anomalies)
    assert any("bad line" in a for a in client.anomalies)
    assert client.closed is None                     # still connected
    await client.close()


@run
async def test_connection_loss_fails_pending_transactions() -> None:
    cmm = ScriptedCmm()
    cmm.done_delays["GoTo"] = 5
    client = await connected(cmm)
    tr = await client.send("GoTo", prop("X", 1))
    assert cmm.stream is not None
    cmm.stream.abort()
    with pytest.raises(ConnectionClosed):
        await tr.wait(timeout=1)
    with pytest.raises(ConnectionClosed):
        await client.home()
    await client.close()


@run
async def test_send_raw_sends_program_lines_verbatim() -> None:
    cmm = ScriptedCmm()
    client = await connected(cmm)
    lines = ["00010 StartSession()", "00020 GoTo(X(1.500), Y(2),Z(3))",
             "E0030 GetErrStatusE()", "09999 EndSession()"]
    for line in lines:
        await (await client.send_raw(line)).wait()
    assert [line for _, line in cmm.received] == lines
    await client.close()


def test_sync_client_over_tcp() -> None:
    cmm = ScriptedCmm()
    loop = asyncio.new_event_loop()
    server = loop.run_until_complete(start_server(cmm.handle, port=0))
    import threading
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    try:
        host, port = server_address(server)
        with SyncClient(host, port, timeout=5) as cmm_client:
            cmm_client.start_session()
            cmm_client.goto(x=1, y=2, z=3)
            assert cmm_client.get_position() == (1.5, -2.0, 300.0)
            with pytest.raises(IppError, match="2500"):
                cmm_client.goto(x=2000)
            tr = cmm_client.send_raw("00100 Home()")
            assert tr.done.done() and tr.errors == []
            daemon = cmm_client.on_move_report(time_s=0.01)
            deadline = time.monotonic() + 2
            while daemon.count < 3 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert daemon.latest == {"X": 2.0, "Y": 0.0, "Z": 100.0}
            cmm_client.stop_daemon(daemon)
    finally:
        loop.call_soon_threadsafe(server.close)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
    assert [parse_command(line).name for _, line in cmm.received][:3] == [
        "StartSession", "GoTo", "Get"]
    assert parse_response("00001 %") == Response("00001", "%")


@run
async def test_run_program_plays_steps_in_order_and_stops_on_error() -> None:
    from cmmvision.ippdme.program import parse_program

    cmm = ScriptedCmm()
    client = await connected(cmm)
    steps = parse_program("StartSession()\nGoTo(X(10))\n// far out\nGoTo(X(5000))\n"
                          "GoTo(X(20))\nEndSession()\n")
    seen: list[str] = []
    with pytest.raises(IppError, match="2500") as info:
        await client.run_program(steps, on_step=lambda st, tr: seen.append(tr.tag))
    assert info.value.tag == "00003" and seen == ["00001", "00002", "00003"]
    done = await client.run_program([s.command for s in steps[3:]] + ["00099 Home()"],
                                    stop_on_error=False)
    assert [t.command.name for t in done] == ["GoTo", "EndSession", "Home"]
    assert [line for _, line in cmm.received][-3:] == [
        "00004 GoTo(X(20))", "00005 EndSession()", "00099 Home()"]
    await client.close()


@run
async def test_a_line_the_server_cannot_read_fails_its_transaction() -> None:
    """NIST answers a bad tag with ``E0000 !`` and pyippdme with ``00000 !``: no & for us."""
    net = MemoryNetwork()

    async def picky(stream: LineStream) -> None:
        async for line in stream:
            if line.endswith(" Home()"):
                await stream.write_line(err("E0000", 1, line[:30]))
            elif "IsHomed" in line:
                await stream.write_lines([err("00000", 8, "parser", severity=3,
                                              text="Protocol error"), "00000 %"])
            else:
                await stream.write_lines([line[:5] + " &", line[:5] + " %"])

    await net.start_server(picky, "cmm")
    client = Client(await net.open_connection("cmm"), ack_timeout=2)
    with pytest.raises(IppError) as info:
        await client.home()
    assert info.value.code == 1 and info.value.tag == "00001"
    with pytest.raises(IppError, match="0008"):
        await client.is_homed()
    await client.clear_all_errors()                    # and the session goes on
    assert not client.in_use("00001") and client.anomalies == []
    assert (await client.next_event(timeout=1)).error.code == 1  # type: ignore[union-attr]
    await client.close()
