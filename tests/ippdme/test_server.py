"""The I++ DME server side: sessions, queues, transaction order, error state, daemons.

Most tests talk raw wire lines to an :class:`IppServer` over the in-memory
network, so the exact lines and their order are asserted; one TCP smoke test.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cmmvision.cli import run as cli_run
from cmmvision.collision.scene import Scene, scene_from_dict
from cmmvision.exceptions import ConnectionClosed
from cmmvision.ippdme.client import Client
from cmmvision.ippdme.protocol import Response, parse_response, prop
from cmmvision.ippdme.server import IppServer
from cmmvision.ippdme.transport import LineStream, MemoryNetwork, open_connection
from cmmvision.virtualcmm import VirtualCMM


class Wire:
    """Raw lines to and from the server; every received line is kept in ``lines``."""

    def __init__(self, stream: LineStream) -> None:
        self.stream = stream
        self.lines: list[str] = []

    async def send(self, *lines: str) -> None:
        for line in lines:
            await self.stream.write_line(line)

    async def read(self, timeout: float = 10.0) -> str:
        line = await self.stream.read_line(timeout=timeout)
        parse_response(line)  # every server line is well formed
        self.lines.append(line)
        return line

    async def until(self, last: str, timeout: float = 10.0) -> list[str]:
        """Read up to and including the line ``last``; returns those lines."""
        got = []
        while True:
            line = await self.read(timeout)
            got.append(line)
            if line == last:
                return got

    async def transact(self, line: str) -> list[str]:
        """Send one command and read to its ``%`` (other tags' lines included)."""
        await self.send(line)
        return await self.until(f"{line[:5]} %")

    async def quiet(self, seconds: float = 0.2) -> list[str]:
        """Lines arriving within ``seconds`` (expecting none, usually)."""
        got = []
        try:
            while True:
                got.append(await self.read(seconds))
        except TimeoutError:
            return got


def box_scene(tmp_path: Path) -> Scene:
    data = {"units": "mm",
            "object": [{"name": "cube", "box_mm": [100.0, 100.0, 100.0],
                        "translation_mm": [200.0, 200.0, 50.0]}]}
    return scene_from_dict(data, file=tmp_path / "scene.toml")


def run(body: Callable[[Wire], Awaitable[Any]], cmm: VirtualCMM | None = None,
        server: IppServer | None = None) -> Any:
    async def main() -> Any:
        net = MemoryNetwork()
        srv = server or IppServer(cmm or VirtualCMM(speed_factor=50.0))
        await net.start_server(srv.handle, "cmm")
        wire = Wire(await net.open_connection("cmm"))
        try:
            return await body(wire)
        finally:
            await wire.stream.aclose()
    return asyncio.run(asyncio.wait_for(main(), 60))


def kinds(lines: list[str], tag: str) -> list[str]:
    return [line[6] for line in lines if line.startswith(tag)]


def error_codes(lines: list[str], tag: str) -> list[int]:
    out = []
    for line in lines:
        r = parse_response(line)
        if r.tag == tag and r.error is not None:
            out.append(r.error.code)
    return out


def assert_transaction_order(lines: list[str]) -> None:
    """Each tag's lines: & first, % last; no command-tag line after a later tag's start
    before the earlier % (the ordering rule), E-tag lines exempt."""
    seen_done: set[str] = set()
    open_order: list[str] = []
    for line in lines:
        r: Response = parse_response(line)
        if r.tag.startswith("E"):
            continue
        if r.kind == "&":
            open_order.append(r.tag)
            continue
        assert r.tag not in seen_done, f"line after % for {r.tag}: {line}"
        # every command-tag transaction acked before this one must be complete
        idx = open_order.index(r.tag)
        for earlier in open_order[:idx]:
            assert earlier in seen_done, f"{line!r} before the % of {earlier}"
        if r.kind == "%":
            seen_done.add(r.tag)


# ------------------------------------------------------------------ sessions
def test_commands_outside_a_session_are_refused() -> None:
    async def body(w: Wire) -> None:
        assert await w.transact("00001 Get(X())") == [
            "00001 &", '00001 ! Error(3, 0507, "Get", "Illegal command")', "00001 %"]
        assert await w.transact("00002 StartSession()") == ["00002 &", "00002 %"]
        got = await w.transact("00003 StartSession()")
        assert error_codes(got, "00003") == [8]
        await w.transact("00004 ClearAllErrors()")
        got = await w.transact("00005 Get(X(), Y())")
        assert kinds(got, "00005") == ["&", "#", "%"]
        assert await w.transact("00006 EndSession()") == ["00006 &", "00006 %"]
        got = await w.transact("00007 Home()")
        assert error_codes(got, "00007") == [507]
        assert await w.transact("00008 EndSession()") == ["00008 &", "00008 %"]
    run(body)


def test_bad_tag_is_answered_under_e0000_only() -> None:
    async def body(w: Wire) -> None:
        await w.transact("00001 StartSession()")
        await w.send("0x001 Get(X())")
        line = await w.read()
        assert line.startswith("E0000 ! Error(2, 0001, ")
        assert await w.quiet() == []                     # no & or % for it
        # not an error state: the session goes on
        got = await w.transact("00002 Get(X())")
        assert kinds(got, "00002") == ["&", "#", "%"]
    run(body)


def test_malformed_lines_get_their_own_tag_and_the_error_state() -> None:
    async def body(w: Wire) -> None:
        await w.transact("00001 StartSession()")
        got = await w.transact("00002 Get(X(1,,2))")
        assert kinds(got, "00002") == ["&", "!", "%"]
        assert error_codes(got, "00002")[0] in (502, 509)
        got = await w.transact("00003 Get(X())")
        assert error_codes(got, "00003") == [514]       # error state: ClearAllErrors first
        await w.transact("00004 ClearAllErrors()")
        got = await w.transact("00005 NoSuchCommand()")
        assert error_codes(got, "00005") == [507]
        got = await w.transact("E0006 GetErrStatusE()")
        assert got == ["E0006 &", "E0006 # ErrStatus(1)", "E0006 %"]
    run(body)


def test_illegal_bytes_and_long_lines_are_0007_and_the_server_stays_up() -> None:
    async def body(w: Wire) -> None:
        await w.transact("00001 StartSession()")
        w.stream.write_raw(b"00002 Get(X(\xff))\r\n")
        got = await w.until("00002 %")
        assert error_codes(got, "00002") == [7]
        await w.transact("00003 ClearAllErrors()")
        w.stream.write_raw(b"00004 Get(" + b"X()," * 20000 + b"X())\r\n")
        got = await w.until("00004 %")
        assert error_codes(got, "00004") == [7]
        await w.transact("00005 ClearAllErrors()")
        got = await w.transact("00006 Get(X())")
        assert kinds(got, "00006") == ["&", "#", "%"]
    run(body)


# ------------------------------------------------------- queues and ordering
def test_transactions_complete_in_order_while_a_move_runs() -> None:
    async def body(w: Wire) -> None:
        await w.transact("00001 StartSession()")
        await w.transact("00002 Home()")
        await w.transact("00003 SetProp(Tool.GoToPar.Speed(50))")
        # a 2 s (simulated) move, then queued commands, one of them malformed
        await w.send("00004 GoTo(X(100))", "00005 Get(X())", "00006 IsHomed()",
                     "E0007 GetErrStatusE()")
        got = await w.until("00006 %")
        assert_transaction_order(w.lines)
        # the E-tagged command overtakes the running move
        assert got.index("E0007 %") < got.index("00004 %")
        # Get runs after the move: it sees the target
        assert "00005 # X(100)" in got
        assert got.index("00004 %") < got.index("00005 &") or \
            got.index("00005 &") < got.index("00004 %")  # acks come on receipt
        assert got.index("00005 &") < got.index("00004 %")
    run(body)


def test_an_error_aborts_the_pending_commands_with_0006() -> None:
    async def body(w: Wire) -> None:
        await w.transact("00001 StartSession()")
        await w.transact("00002 Home()")
        await w.send("00003 GoTo(X(1000000))", "00004 Get(X())", "00005 GoTo(X(10))")
        got = await w.until("00005 %")
        assert_transaction_order(w.lines)
        assert error_codes(got, "00003") == [1008]
        assert error_codes(got, "00004") == [6]
        assert error_codes(got, "00005") == [6]
        got = await w.transact("00006 Get(X())")
        assert error_codes(got, "00006") == [514]
        got = await w.transact("00007 GetXtdErrStatus()")
        assert kinds(got, "00007") == ["&", "#", "#", "%"]
        await w.transact("00008 ClearAllErrors()")
        got = await w.transact("E0009 GetErrStatusE()")
        assert "E0009 # ErrStatus(0)" in got
    run(body)


def test_aborte_stops_motion_and_fails_running_and_pending() -> None:
    cmm = VirtualCMM(speed_factor=10.0)

    async def body(w: Wire) -> None:
        await w.transact("00001 StartSession()")
        await w.transact("00002 Home()")
        await w.transact("00003 SetProp(Tool.GoToPar.Speed(20))")
        start = cmm.tip_machine_mm()
        await w.send("00004 GoTo(X(200))", "00005 Get(X())", "00006 Home()")
        await w.until("00006 &")
        await asyncio.sleep(0.2)
        assert cmm.moving
        got = await w.transact("E0007 AbortE()")
        # running and pending end with 0006 each, AbortE's % comes last
        assert got[-1] == "E0007 %"
        assert error_codes(got, "00004") == [6]
        assert error_codes(got, "00005") == [6]
        assert error_codes(got, "00006") == [6]
        assert_transaction_order(w.lines)
        assert not cmm.moving
        stopped = cmm.tip_machine_mm()
        assert 0 < stopped[0] - start[0] < 200              # stopped part-way
        await asyncio.sleep(0.2)
        assert cmm.tip_machine_mm() == pytest.approx(stopped)  # and stays there
        got = await w.transact("00008 Get(X())")
        assert error_codes(got, "00008") == [514]
        await w.transact("00009 ClearAllErrors()")
        got = await w.transact("00010 Get(X())")
        r = parse_response(got[1])
        assert r.item("X") is not None and r.item("X").value() == pytest.approx(stopped[0])  # type: ignore[union-attr]
    run(body, cmm)


def test_flow_control_delays_acks_when_the_queue_is_full() -> None:
    cmm = VirtualCMM(speed_factor=10.0)
    server = IppServer(cmm, max_pending=2)

    async def body(w: Wire) -> None:
        await w.transact("00001 StartSession()")
        await w.transact("00002 Home()")
        await w.transact("00003 SetProp(Tool.GoToPar.Speed(50))")
        await w.send("00004 GoTo(X(300))", "00005 Get(X())", "00006 Get(X())",
                     "00007 Get(X())", "00008 Get(X())")
        early = await w.quiet(0.1)
        assert "00004 &" in early and "00008 &" not in early   # acks held back
        got = early + await w.until("00008 %")
        assert_transaction_order(w.lines)
        assert all(kinds(got, f"0000{k}") == ["&", "#", "%"] for k in (5, 6, 7, 8))
    run(body, server=server)


# ------------------------------------------------------------------- daemons
def test_on_move_report_streams_while_moving_and_stops_cleanly() -> None:
    cmm = VirtualCMM(speed_factor=10.0)

    async def body(w: Wire) -> None:
        await w.transact("00001 StartSession()")
        await w.transact("00002 Home()")
        await w.transact("00003 SetProp(Tool.GoToPar.Speed(100), Tool.GoToPar.Accel(1000))")
        assert await w.transact("E0004 OnMoveReportE(Dis(10), X(), Y(), Z())") == [
            "E0004 &", "E0004 %"]
        assert await w.quiet(0.2) == []                       # no reports at rest
        got = await w.transact("00005 GoTo(X(100), Y(0), Z(300))")
        reports = [parse_response(x) for x in got if x.startswith("E0004 #")]
        assert len(reports) >= 5
        pts = np.array([[a.value() for a in r.items] for r in reports])  # type: ignore[union-attr]
        steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        assert np.all(steps >= 10 - 1e-9)                            # Dis semantics
        assert [r.items and [a.path for a in r.items] for r in reports][0] == ["X", "Y", "Z"]  # type: ignore[union-attr]
        got = await w.transact("E0006 OnMoveReportE(Time(1), X())")
        assert error_codes(got, "E0006") == [515]            # one daemon at a time
        await w.transact("00007 ClearAllErrors()")
        await w.send("00008 GoTo(X(0))")
        await asyncio.sleep(0.3)
        got = await w.transact("00009 StopDaemon(E0004)")     # queued behind the move
        assert got.index("00008 %") < got.index("00009 %")
        assert any(x.startswith("E0004 #") for x in got)
        await w.transact("00010 GoTo(X(50))")
        assert not any(x.startswith("E0004") for x in w.lines[w.lines.index("00009 %"):])
        got = await w.transact("00016 StopDaemon(E0004)")
        assert error_codes(got, "00016") == [513]
        await w.transact("00011 ClearAllErrors()")
        await w.transact("E0015 OnMoveReportE(Time(1), X())")
        assert kinds(await w.transact("00012 StopAllDaemons()"), "00012") == ["&", "%"]
        got = await w.transact("00013 StopAllDaemons()")
        assert error_codes(got, "00013") == [512]            # a warning ...
        got = await w.transact("E0014 GetErrStatusE()")
        assert "E0014 # ErrStatus(0)" in got                 # ... not an error state
    run(body, cmm)


def test_time_daemon_reports_at_most_ten_per_second() -> None:
    cmm = VirtualCMM(speed_factor=1.0)

    async def body(w: Wire) -> None:
        await w.transact("00001 StartSession()")
        cmm.homed = True
        await w.transact("00002 SetProp(Tool.GoToPar.Speed(100), Tool.GoToPar.Accel(3000))")
        await w.transact("E0003 OnMoveReportE(Time(0.1), Dis(0), X())")
        x0 = cmm.tip_machine_mm()[0]
        t0 = asyncio.get_running_loop().time()
        got = await w.transact(f"00004 GoTo(X({x0 + 60:g}))")
        seconds = asyncio.get_running_loop().time() - t0
        n = sum(1 for x in got if x.startswith("E0003 #"))
        assert 2 <= n <= 10 * seconds + 1
    run(body, cmm)


def test_daemon_reports_once_after_a_virtual_move() -> None:
    async def body(w: Wire) -> None:
        await w.transact("00001 StartSession()")
        await w.transact("E0002 OnMoveReportE(Time(1), X(), Y(), Z())")
        await w.transact("00003 SetCsyTransformation(PartCsy, 10, 0, 0, 0, 0, 0)")
        await w.transact("00004 SetCoordSystem(PartCsy)")
        got = await w.quiet(0.5)
        assert len([x for x in got if x.startswith("E0002 #")]) == 1
    run(body)


def test_end_session_stops_daemons() -> None:
    async def body(w: Wire) -> None:
        await w.transact("00001 StartSession()")
        await w.transact("E0002 OnMoveReportE(Time(0.1), X())")
        await w.transact("00003 EndSession()")
        await w.transact("00004 StartSession()")
        got = await w.transact("00005 StopDaemon(E0002)")
        assert error_codes(got, "00005") == [513]
    run(body)


# -------------------------------------------------------------- connections
def test_one_client_at_a_time_and_state_survives_a_disconnect() -> None:
    cmm = VirtualCMM(speed_factor=20.0)

    async def main() -> None:
        net = MemoryNetwork()
        server = IppServer(cmm)
        await net.start_server(server.handle, "cmm")
        first = Wire(await net.open_connection("cmm"))
        await first.transact("00001 StartSession()")
        await first.transact("00002 Home()")
        second = Wire(await net.open_connection("cmm"))
        await second.send("00001 StartSession()")
        with pytest.raises(TimeoutError):
            await second.read(0.3)                           # waits for the first client
        await first.send("00003 GoTo(X(300))")
        await first.until("00003 &")
        first.stream.abort()                                 # drop mid-move
        assert await second.until("00001 %") == ["00001 &", "00001 %"]
        assert not cmm.moving                                # the move was stopped
        got = await second.transact("00002 IsHomed()")
        assert "00002 # IsHomed(1)" in got                   # the machine keeps its state
        await second.stream.aclose()
        assert server.connections == 2
    asyncio.run(asyncio.wait_for(main(), 30))


def test_unsolicited_events_use_e0000() -> None:
    cmm = VirtualCMM()
    server = IppServer(cmm)

    async def body(w: Wire) -> None:
        await w.transact("00001 StartSession()")
        assert server.post_event(prop("KeyPress", "Done"))
        assert await w.read() == 'E0000 # KeyPress("Done")'
        from cmmvision.ippdme.protocol import Error
        server.post_error(Error.from_code(500, "EmergencyStop"))
        assert await w.read() == 'E0000 ! Error(3, 0500, "EmergencyStop", "Emergency stop")'
        got = await w.transact("E0002 GetErrStatusE()")
        assert "E0002 # ErrStatus(1)" in got
    run(body, server=server)


def test_collision_program_run_directly_reports_2504(tmp_path: Path) -> None:
    """What the guard test contrasts with: no guard, the machine crashes."""
    cmm = VirtualCMM(box_scene(tmp_path), speed_factor=100.0)

    async def body(w: Wire) -> None:
        for line in ("00001 StartSession()", "00002 Home()",
                     "00003 GoTo(X(200), Y(200), Z(300))"):
            got = await w.transact(line)
            assert not error_codes(got, line[:5])
        got = await w.transact("00004 GoTo(X(200), Y(200), Z(0))")
        assert got[1:] == ['00004 ! Error(3, 2504, "GoTo", "Collision")', "00004 %"]
        pos = cmm.tip_machine_mm()
        assert pos[2] > 100.0                                 # stopped at the cube's top
    run(body, cmm)


def test_server_survives_the_client_vanishing_with_lines_pending() -> None:
    cmm = VirtualCMM(speed_factor=20.0)

    async def main() -> None:
        net = MemoryNetwork()
        server = IppServer(cmm)
        await net.start_server(server.handle, "cmm")
        w = Wire(await net.open_connection("cmm"))
        await w.send("00001 StartSession()", "00002 Home()",
                     "E0003 OnMoveReportE(Time(0.1), X())", "00004 GoTo(X(100))")
        await w.stream.aclose()
        await asyncio.sleep(0.3)
        assert not server.connected
        w2 = Wire(await net.open_connection("cmm"))
        assert await w2.transact("00001 StartSession()") == ["00001 &", "00001 %"]
        await w2.stream.aclose()
    asyncio.run(asyncio.wait_for(main(), 30))


# -------------------------------------------------------------------- CLI
def test_serve_rejects_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_run(["serve", "--scene", str(tmp_path / "missing.toml")]) == 2
    assert "file not found" in capsys.readouterr().err
    assert cli_run(["serve", "--speed-factor", "0"]) == 2
    assert "--speed-factor" in capsys.readouterr().err
    assert cli_run(["serve", "--port", "70000"]) == 2
    assert cli_run(["serve", "--home", "1,2"]) == 2
    assert "X,Y,Z" in capsys.readouterr().err


def test_serve_tool_option_is_validated(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                        ) -> None:
    assert cli_run(["serve", "--tool", "nameonly"]) == 2
    assert "NAME=PROBE.toml" in capsys.readouterr().err
    assert cli_run(["serve", "--tool", f"P2={tmp_path / 'none.toml'}"]) == 2
    assert "file not found" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("tip_diameter_mm = -1\n")
    assert cli_run(["serve", "--tool", f"P2={bad}"]) == 2
    assert "tip_diameter_mm" in capsys.readouterr().err


def test_client_that_stops_reading_is_disconnected() -> None:
    cmm = VirtualCMM(speed_factor=1.0)
    server = IppServer(cmm, max_unsent=50)

    async def main() -> None:
        net = MemoryNetwork()
        await net.start_server(server.handle, "cmm")
        w = Wire(await net.open_connection("cmm", max_buffer=1024))
        await w.transact("00001 StartSession()")
        # flood without reading: the client's buffer fills, the server's writer
        # waits, and the answers pile up beyond max_unsent
        with contextlib.suppress(ConnectionClosed):         # cut off mid-flood
            await w.send(*[f"{k:05d} Get(X(), Y(), Z())" for k in range(2, 400)])
        for _ in range(100):
            if not server.connected:
                break
            await asyncio.sleep(0.02)
        assert not server.connected
        w2 = Wire(await net.open_connection("cmm"))          # the server goes on
        assert await w2.transact("00001 StartSession()") == ["00001 &", "00001 %"]
        await w2.stream.aclose()
    asyncio.run(asyncio.wait_for(main(), 30))


def test_emergency_stop_stops_the_machine_and_reports_e0000() -> None:
    cmm = VirtualCMM(speed_factor=10.0)
    server = IppServer(cmm)

    async def body(w: Wire) -> None:
        await w.transact("00001 StartSession()")
        await w.transact("00002 Home()")
        await w.transact("00003 SetProp(Tool.GoToPar.Speed(20))")
        await w.send("00004 GoTo(X(200))", "00005 Get(X())")
        await w.until("00005 &")
        await asyncio.sleep(0.1)
        assert await server.emergency_stop()
        got = await w.until("00005 %")
        assert got[0] == 'E0000 ! Error(3, 0500, "EmergencyStop", "Emergency stop")'
        assert error_codes(got, "00004") == [6] and error_codes(got, "00005") == [6]
        assert not cmm.moving
        got = await w.transact("00006 Get(X())")
        assert error_codes(got, "00006") == [514]
    run(body, server=server)


def test_serve_command_over_tcp(tmp_path: Path) -> None:
    """`cmmvision serve` end to end: one client, then it exits 0 (--connections 1)."""
    import socket
    import threading

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    scene = tmp_path / "scene.toml"
    scene.write_text('units = "mm"\n[[object]]\nname = "cube"\nbox_mm = [100, 100, 100]\n'
                     'translation_mm = [200, 200, 50]\n')
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(cli_run(
        ["-q", "serve", "--scene", str(scene), "--port", str(port), "--speed-factor", "100",
         "--home", "100,100,400", "--connections", "1"])), daemon=True)
    thread.start()

    async def client() -> tuple[tuple[float, ...], tuple[float, ...]]:
        for _ in range(100):
            try:
                c = Client(await open_connection("127.0.0.1", port, timeout=1.0))
                break
            except OSError:
                await asyncio.sleep(0.05)
        else:
            raise AssertionError("serve did not start listening")
        await c.start_session()
        await c.home()
        home = await c.get_position()
        await c.goto(200, 200, 300)
        pos = await c.get_position()
        await c.end_session()
        await c.close()
        return home, pos

    home, pos = asyncio.run(asyncio.wait_for(client(), 30))
    assert home == pytest.approx((100, 100, 400 - 110))   # pivot minus the default probe
    assert pos == pytest.approx((200, 200, 300))
    thread.join(10)
    assert result == [0]


# ------------------------------------------------------- property: any traffic
_POOL = [
    "Get(X(), Y(), Z())", "Home()", "GoTo(X(10), Y(5))", "GoTo(X(0))", "GoTo(Z(-3))",
    "GoTo(X(1e7))", "PtMeas(X(1), Y(1), Z(-20), IJK(0, 0, 1))", "IsHomed()",
    "ClearAllErrors()", "StartSession()", "EndSession()", "GetXtdErrStatus()",
    "SetProp(Tool.GoToPar.Speed(1e9))", "GetProp(Tool.GoToPar.Speed())", "StopAllDaemons()",
    "EnumTools()", "ChangeTool(\"Nope\")", "GoTo(Tool.A(90), Tool.B(45))", "NoSuch()",
    "Get(X(1,,))", "GoTo(X(1) Y(2))",
]
_FAST = ["GetErrStatusE()", "AbortE()", "GetPropE(Tool.Name())", "GetErrStatusE(1)"]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(
    st.tuples(st.just("cmd"), st.sampled_from(_POOL)),
    st.tuples(st.just("fast"), st.sampled_from(_FAST)),
    st.tuples(st.just("bad"), st.sampled_from(["0x01 Get(X())", "Get(X())", "00000 Home()",
                                               "E0000 AbortE()", "12345Get(X())"]))),
    min_size=1, max_size=25))
def test_any_traffic_gets_complete_ordered_answers(script: list[tuple[str, str]]) -> None:
    """Whatever arrives, every readable tag gets one & and one %, in transaction order,
    and every line whose tag cannot be read one E0000 error; the server stays up."""
    cmm = VirtualCMM(speed_factor=1000.0, probing="nominal")
    lines, expect_tags, bad = [], [], 0
    n_cmd = n_fast = 0
    for kind, text in script:
        if kind == "cmd":
            n_cmd += 1
            tag = f"{n_cmd:05d}"
        elif kind == "fast":
            n_fast += 1
            tag = f"E{n_fast:04d}"
        else:
            lines.append(text)
            bad += text[:5] in ("0x01 ", "Get(X", "12345") or text.startswith(("00000",
                                                                                "E0000"))
            continue
        lines.append(f"{tag} {text}")
        expect_tags.append(tag)

    async def body(w: Wire) -> None:
        await w.transact("99999 StartSession()")
        first = len(w.lines)
        await w.send(*lines)
        pending = set(expect_tags)
        while pending:
            line = await w.read(10)
            if line[6] == "%" and line[:5] in pending:
                pending.discard(line[:5])
        await w.quiet(0.05)
        got = w.lines[first:]
        for tag in expect_tags:
            mine = [x for x in got if x[:5] == tag]
            assert mine[0] == f"{tag} &" and mine[-1] == f"{tag} %", mine
            assert mine.count(f"{tag} &") == 1 and mine.count(f"{tag} %") == 1, mine
        assert sum(1 for x in got if x.startswith("E0000 !")) == bad
        assert_transaction_order(w.lines)
        # and the server still answers
        got = await w.transact("99998 IsHomed()")
        assert got[0] == "99998 &" and got[-1] == "99998 %"
    run(body, cmm)


def test_aborte_is_not_held_up_by_a_full_queue() -> None:
    cmm = VirtualCMM(speed_factor=10.0)
    server = IppServer(cmm, max_pending=2)

    async def body(w: Wire) -> None:
        await w.transact("00001 StartSession()")
        await w.transact("00002 Home()")
        await w.transact("00003 SetProp(Tool.GoToPar.Speed(20))")
        await w.send("00004 GoTo(X(300))", "00005 Get(X())", "00006 Get(X())",
                     "00007 Get(X())")
        early = await w.quiet(0.1)
        assert "00007 &" not in early                       # no room: not acknowledged
        got = await w.transact("E0008 AbortE()")
        assert cmm.tip_machine_mm()[0] < 300                 # stopped mid-move
        assert got[-1] == "E0008 %"
        for tag in ("00004", "00005", "00006", "00007"):
            assert kinds(w.lines, tag) == ["&", "!", "%"]    # & first, even when late
            assert error_codes(w.lines, tag) == [6]
        assert_transaction_order(w.lines)
    run(body, server=server)
