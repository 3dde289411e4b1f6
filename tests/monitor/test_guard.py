"""The guard proxy against a scripted fake CMM (in memory): forwarding, refusals, order."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cmmvision.collision.probe import ProbeSpec, head_direction
from cmmvision.collision.scene import scene_from_dict
from cmmvision.collision.world import World
from cmmvision.exceptions import ConnectionClosed
from cmmvision.ippdme.protocol import Name, parse_command
from cmmvision.ippdme.transport import LineStream, MemoryNetwork
from cmmvision.monitor.guard import (
    CODE_COLLISION,
    CODE_STALE_WORLD,
    CODE_UNCHECKABLE,
    CODE_UNKNOWN_COMMAND,
    CODE_UNKNOWN_POSITION,
    Guard,
    GuardPolicy,
    parse_address,
)

PROBE = ProbeSpec(tip_diameter_mm=4.0, stylus_length_mm=50.0, stylus_diameter_mm=2.5,
                  body_length_mm=60.0, body_diameter_mm=25.0)


def cube_world(tmp_path: Path) -> World:
    """A 100 mm cube centred at (200, 200, 50) on the table; no machine model."""
    data = {"units": "mm", "probe": PROBE.to_dict(),
            "object": [{"name": "cube", "box_mm": [100.0, 100.0, 100.0],
                        "translation_mm": [200.0, 200.0, 50.0]}]}
    return World.from_scene(scene_from_dict(data, file=tmp_path / "scene.toml"))


#: The guard's queries before the first move of a session on a machine-csy CMM.
SYNC = ["99999 GetCoordSystem()", "99999 GetProp(Tool.Name())",
        "99999 Get(X(), Y(), Z(), Tool.A(), Tool.B())"]


class FakeCMM:
    """A scripted CMM: records every raw line; answers ``&`` and ``%`` (plus scripted
    data), holding the ``%`` of commands whose name is in ``hold`` until released.

    Answers: ``Get`` the asked items of ``position`` / ``head``; ``GetProp`` the asked
    items (tool name, probing distances, alignment); ``GetCoordSystem`` /
    ``GetCsyTransformation`` from ``csy`` / ``transform``.
    """

    def __init__(self) -> None:
        self.received: list[str] = []
        self.position = (0.0, 0.0, 300.0)
        self.head = (0.0, 0.0)
        self.csy = "MachineCsy"
        self.transform = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.tool = "Probe1"
        self.hold: set[str] = set()
        self.held: list[str] = []
        self.stream: LineStream | None = None
        self.get_error = False
        self.silent: set[str] = set()
        self.fail: set[str] = set()  # command names answered 0501

    def props(self) -> dict[str, str]:
        return {"Tool.Name": f'"{self.tool}"', "Tool.PtMeasPar.Approach": "3",
                "Tool.PtMeasPar.Search": "5", "Tool.PtMeasPar.Retract": "3",
                "X": f"{self.position[0]:g}", "Y": f"{self.position[1]:g}",
                "Z": f"{self.position[2]:g}", "Tool.A": f"{self.head[0]:g}",
                "Tool.B": f"{self.head[1]:g}",
                "Tool.Alignment": ", ".join(f"{v:g}" for v in head_direction(self.head))}

    async def handler(self, stream: LineStream) -> None:
        self.stream = stream
        while True:
            try:
                line = await stream.read_line()
            except ConnectionClosed:
                return
            self.received.append(line)
            cmd = parse_command(line, strict=False)
            tag = cmd.tag
            if cmd.name in self.silent:
                continue
            out = [f"{tag} &"]
            if cmd.name in self.hold:
                self.held.append(tag)
                await stream.write_lines(out)
                continue
            vals = self.props()
            asked = [a.path for a in cmd.args if isinstance(a, Name)]
            if cmd.name in self.fail:
                out.append(f'{tag} ! Error(3, 0501, "{cmd.name}", "Unsupported command")')
            elif cmd.name == "Get":
                if self.get_error or any(p not in vals for p in asked):
                    out.append(f'{tag} ! Error(3, 0511, "Get", "Error processing method")')
                else:
                    out.append(f"{tag} # " + ", ".join(f"{p}({vals[p]})" for p in asked))
            elif cmd.name == "GetErrStatusE":
                out.append(f"{tag} # ErrStatus(0)")
            elif cmd.name == "GetProp":
                if all(p in vals for p in asked):
                    out.append(f"{tag} # " + ", ".join(f"{p}({vals[p]})" for p in asked))
                else:
                    out.append(f'{tag} ! Error(3, 0510, "GetProp", "Bad property")')
            elif cmd.name == "GetCoordSystem":
                out.append(f"{tag} # CoordSystem({self.csy})")
            elif cmd.name == "GetCsyTransformation":
                out.append(f"{tag} # GetCsyTransformation("
                           + ", ".join(f"{v:g}" for v in self.transform) + ")")
            out.append(f"{tag} %")
            await stream.write_lines(out)

    async def release(self) -> None:
        assert self.stream is not None
        lines = [f"{tag} %" for tag in self.held]
        self.held.clear()
        await self.stream.write_lines(lines)


async def _setup(tmp_path: Path, *, world: World | None | str = "cube",
                 policy: GuardPolicy | None = None, fake: FakeCMM | None = None,
                 **kw: Any) -> tuple[Guard, FakeCMM, LineStream, MemoryNetwork]:
    net = MemoryNetwork()
    fake = fake or FakeCMM()
    await net.start_server(fake.handler, "cmm")
    w = cube_world(tmp_path) if world == "cube" else world
    assert w is None or isinstance(w, World)
    guard = Guard(w, cmm=lambda: net.open_connection("cmm"), policy=policy,
                  log_path=tmp_path / "decisions.jsonl", **kw)
    await net.start_server(guard.handle, "guard")
    client = await net.open_connection("guard")
    return guard, fake, client, net


async def exchange(client: LineStream, line: str, *, until: str | None = None,
                   timeout: float = 5.0) -> list[str]:
    """Send one line and read responses until the line ``until`` (default: tag + ' %')."""
    await client.write_line(line)
    end = until or f"{line[:5]} %"
    out: list[str] = []
    async with asyncio.timeout(timeout):
        while True:
            got = await client.read_line()
            out.append(got)
            if got == end:
                return out


def run(coro_fn: Callable[[], Awaitable[Any]]) -> Any:
    return asyncio.run(asyncio.wait_for(coro_fn(), 30))


async def _session(client: LineStream) -> None:
    assert await exchange(client, "00001 StartSession()") == ["00001 &", "00001 %"]


# ------------------------------------------------------------------ tests
def test_guard_forwards_non_moving_lines_unchanged(tmp_path: Path) -> None:
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        lines = ["00002 GetDMEVersion()", "00003 SetProp(Tool.PtMeasPar.Approach( 5 ))",
                 "00004 Get(X(), Y(), Z())", "00005 OnPtMeasReport(X(),Y(),Z(),IJK())"]
        for line in lines:
            await exchange(client, line)
        got = await exchange(client, "E0006 GetErrStatusE()")
        assert got == ["E0006 &", "E0006 # ErrStatus(0)", "E0006 %"]
        assert fake.received == ["00001 StartSession()", *lines, "E0006 GetErrStatusE()"]
        assert guard.state is not None and guard.state.probing.approach_mm == 5.0
        # the Get answer is in a coordinate system the guard has not read yet: unused
        assert guard.state.position_mm is None and guard.state.csy is None
        assert guard.stats.forwarded == 6 and guard.stats.refused == 0
    run(main)


def test_colliding_goto_refused_with_its_own_tag_then_error_state(tmp_path: Path) -> None:
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        fake.position = (200.0, 200.0, 200.0)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        got = await exchange(client, "00003 GoTo(X(200), Y(200), Z(50))")
        assert got[0] == "00003 &" and got[-1] == "00003 %" and len(got) == 3
        assert got[1].startswith(f'00003 ! Error(3, {CODE_COLLISION}, "GoTo", "Predicted '
                                 'collision: tip would hit cube')
        assert "clearance 0.000 mm" in got[1]
        assert not any("GoTo" in r for r in fake.received)
        # error state: 0514 for everything but the error commands
        got = await exchange(client, "00004 GoTo(X(200), Y(200), Z(300))")
        assert got == ["00004 &", '00004 ! Error(2, 0514, "GoTo", "Use ClearAllErrors to '
                                  'continue")', "00004 %"]
        got = await exchange(client, "00005 GetDMEVersion()")
        assert got[1].startswith("00005 ! Error(2, 0514")
        assert await exchange(client, "E0006 GetErrStatusE()") == [
            "E0006 &", "E0006 # ErrStatus(1)", "E0006 %"]
        assert await exchange(client, "00007 ClearAllErrors()") == ["00007 &", "00007 %"]
        assert fake.received[-1] == "00007 ClearAllErrors()"
        assert await exchange(client, "00008 GoTo(X(200), Y(200), Z(300))") == [
            "00008 &", "00008 %"]
        assert fake.received[-1] == "00008 GoTo(X(200), Y(200), Z(300))"
        assert guard.stats.refused == 1 and guard.stats.reasons["predicted collision"] == 1
        records = [json.loads(x) for x in (tmp_path / "decisions.jsonl").read_text().splitlines()]
        assert [r["status"] for r in records] == ["collision", "clear"]
        assert records[0]["code"] == CODE_COLLISION and records[0]["object"] == "cube"
        assert records[0]["probe_part"] == "tip" and records[0]["min_clearance_mm"] == 0.0
        assert records[1]["from_mm"] == [200.0, 200.0, 200.0]
    run(main)


def test_move_waits_for_open_transactions_and_refusal_keeps_order(tmp_path: Path) -> None:
    """A move is checked only once the CMM finished everything before it; a local answer
    never overtakes an earlier transaction's ``%``."""
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        fake.position = (200.0, 200.0, 200.0)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        fake.hold = {"GoTo"}
        await client.write_line("00003 GoTo(X(200), Y(200), Z(400))")
        assert await client.read_line() == "00003 &"  # forwarded, % held by the CMM
        await client.write_line("00004 GoTo(X(200), Y(200), Z(40))")  # would collide
        # held: not acknowledged (flow control) nor answered before 00003 is done
        with pytest.raises(TimeoutError):
            await client.read_line(timeout=0.2)
        fake.position = (200.0, 200.0, 400.0)
        await fake.release()
        assert await client.read_line() == "00003 %"
        got = [await client.read_line() for _ in range(3)]
        assert got[0] == "00004 &" and "8001" in got[1] and got[2] == "00004 %"
        # checked from the position the first move reached: its start is Z 400
        rec = [json.loads(x) for x in (tmp_path / "decisions.jsonl").read_text().splitlines()]
        assert rec[-1]["from_mm"] == [200.0, 200.0, 400.0]
        # an unknown command behind an open transaction: ! and % wait for its %
        fake.hold = {"GetProp"}
        await exchange(client, "00005 ClearAllErrors()")
        await client.write_line("00006 GetProp(Tool.PtMeasPar.Speed())")
        assert await client.read_line() == "00006 &"
        await client.write_line("00007 XX.Vendor(1)")
        assert await client.read_line() == "00007 &"
        with pytest.raises(TimeoutError):
            await client.read_line(timeout=0.2)
        await fake.release()
        assert await client.read_line() == "00006 %"
        assert (await client.read_line()).startswith(
            f'00007 ! Error(3, {CODE_UNKNOWN_COMMAND}, "XX.Vendor"')
        assert await client.read_line() == "00007 %"
        assert "00007 XX.Vendor(1)" not in fake.received
    run(main)


def test_aborte_is_forwarded_at_once_while_a_move_is_held(tmp_path: Path) -> None:
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        fake.position = (200.0, 200.0, 300.0)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        fake.hold = {"GoTo"}
        fake.silent = {"AbortE"}
        await client.write_line("00003 GoTo(X(300))")
        assert await client.read_line() == "00003 &"
        await client.write_line("00004 GoTo(X(400))")  # held by the guard (00003 open)
        await asyncio.sleep(0.05)
        assert fake.received[-1] == "00003 GoTo(X(300))"
        await client.write_line("E0005 AbortE()")
        await asyncio.sleep(0.05)
        assert fake.received[-1] == "E0005 AbortE()"  # not delayed behind 00004
        # the CMM aborts its running command; the guard answers the held one with 0006
        assert fake.stream is not None
        aborted = '! Error(2, 0006, "GoTo", "Transaction aborted (Use ClearAllErrors To ' \
                  'Continue)")'
        await fake.stream.write_lines(["E0005 &", f"00003 {aborted}", "00003 %", "E0005 %"])
        fake.held.clear()
        got = [await client.read_line() for _ in range(7)]
        # the held move is acknowledged and aborted in order, AbortE's % last
        assert got == ["00004 &", "E0005 &", f"00003 {aborted}", "00003 %",
                       f"00004 {aborted}", "00004 %", "E0005 %"]
        assert "00004 GoTo(X(400))" not in fake.received
        st = guard.state
        assert st is not None and not st.position_known and "AbortE" in st.unknown_reason
        # after ClearAllErrors the next move first reads a fresh position and the head
        # angles (a rotation may have stopped half-way)
        fake.hold = set()
        fake.head = (15.0, 0.0)
        await exchange(client, "00006 ClearAllErrors()")
        n = len(fake.received)
        assert await exchange(client, "00007 GoTo(X(250))") == ["00007 &", "00007 %"]
        assert fake.received[n:] == ["99999 Get(X(), Y(), Z(), Tool.A(), Tool.B())",
                                     "00007 GoTo(X(250))"]
        assert guard.state.head_angles_deg == (15.0, 0.0)  # type: ignore[union-attr]
    run(main)


def test_fail_closed_blind_no_world_unknown_position_enable_user(tmp_path: Path) -> None:
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        guard.set_blind("no camera frame for 2.0 s")
        got = await exchange(client, "00003 GoTo(X(10))")
        assert f"Error(3, {CODE_STALE_WORLD}" in got[1] and "no camera frame" in got[1]
        guard.clear_blind()
        await exchange(client, "00004 ClearAllErrors()")
        got = await exchange(client, "00005 EnableUser()")
        assert f"Error(3, {CODE_UNCHECKABLE}" in got[1] and "EnableUser" in got[1]
        await exchange(client, "00006 ClearAllErrors()")
        fake.get_error = True  # the position cannot be read
        guard.state.forget_position("test")  # type: ignore[union-attr]
        got = await exchange(client, "00007 GoTo(X(10))")
        assert f"Error(3, {CODE_UNKNOWN_POSITION}" in got[1]
        # the guard's failed query was cleared at the CMM, the move never sent
        # (the session's first query, Get with the head angles, failed the same way:
        # the head angles came from Tool.Alignment, the position is asked with X, Y, Z)
        assert fake.received[-2:] == ["99999 Get(X(), Y(), Z())", "99999 ClearAllErrors()"]
        await exchange(client, "00008 ClearAllErrors()")
        got = await exchange(client, "00009 ScanInPlaneEndIsSphere(0,0,0,0,0,1,2,0,0,0.5,9,"
                                     "0,0,1.4,0,0,1)")
        assert f"Error(3, {CODE_UNCHECKABLE}" in got[1] and "cannot be predicted" in got[1]
    run(main)

    async def no_world() -> None:
        guard, fake, client, _ = await _setup(tmp_path, world=None)
        await _session(client)
        got = await exchange(client, "00002 Home()")
        assert f"Error(3, {CODE_STALE_WORLD}" in got[1] and "no scene" in got[1]
        assert fake.received == ["00001 StartSession()"]
    run(no_world)

    async def hook() -> None:
        reasons = ["tracking lost"]
        guard, fake, client, _ = await _setup(tmp_path, world_ok=lambda: reasons[0])
        await _session(client)
        got = await exchange(client, "00002 GoTo(X(1))")
        assert "tracking lost" in got[1]
    run(hook)


def test_allow_list_passes_unknown_commands_and_mirrors_server_answers(tmp_path: Path) -> None:
    async def main() -> None:
        policy = GuardPolicy(allow=frozenset({"XX.Vendor", "ReQualify"}))
        guard, fake, client, _ = await _setup(tmp_path, policy=policy)
        # outside a session a motion command gets the server's own 0507
        got = await exchange(client, "00001 GoTo(X(1))")
        assert got == ["00001 &", '00001 ! Error(3, 0507, "GoTo", "Illegal command")',
                       "00001 %"]
        await exchange(client, "00002 StartSession()")
        assert await exchange(client, "00003 XX.Vendor(1)") == ["00003 &", "00003 %"]
        assert await exchange(client, "00004 ReQualify()") == ["00004 &", "00004 %"]
        assert fake.received[-2:] == ["00003 XX.Vendor(1)", "00004 ReQualify()"]
        assert guard.state is not None and not guard.state.position_known
        # a malformed motion command: the server's parse error, not forwarded
        got = await exchange(client, "00005 GoTo(X(1), X(2))")
        assert got[0] == "00005 &" and "Error(3, 0502" in got[1]
        assert "00005 GoTo(X(1), X(2))" not in fake.received
        # garbage without a readable tag: an E0000 error line only
        await client.write_line("garbage")
        assert (await client.read_line()).startswith("E0000 ! Error(2, 0001")
        # a vendor command passed by name may have changed anything: asked again
        await exchange(client, "00006 ClearAllErrors()")
        await exchange(client, "00007 GoTo(X(0), Y(0), Z(310))")
        await exchange(client, "00008 XX.Vendor(2)")
        assert guard.state.missing() == ["csy", "tool", "head"]
        n = len(fake.received)
        assert await exchange(client, "00009 GoTo(X(0), Y(0), Z(320))") == [
            "00009 &", "00009 %"]
        assert fake.received[n:] == [*SYNC, "00009 GoTo(X(0), Y(0), Z(320))"]
    run(main)


def test_ptmeas_reads_probing_distances_and_checks_the_path(tmp_path: Path) -> None:
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        fake.position = (200.0, 200.0, 200.0)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        n = len(fake.received)
        assert await exchange(client, "00003 PtMeas(X(200), Y(200), Z(100), IJK(0, 0, 1))") \
            == ["00003 &", "00003 %"]
        assert fake.received[n:] == [
            *SYNC, "99999 GetProp(Tool.PtMeasPar.Approach(), Tool.PtMeasPar.Search(), "
            "Tool.PtMeasPar.Retract())", "00003 PtMeas(X(200), Y(200), Z(100), IJK(0, 0, 1))"]
        # the fake reported no point: the guard predicts the retract point (contact + 3)
        np.testing.assert_allclose(guard.state.position_mm, [200, 200, 105])  # type: ignore
        # probing from the side through the cube's far wall: the body hits
        got = await exchange(client, "00004 PtMeas(X(150), Y(200), Z(10), IJK(-1, 0, 0))")
        assert f"Error(3, {CODE_COLLISION}" in got[1] and "cube" in got[1]
    run(main)


def test_one_client_at_a_time_and_log_survives_disconnects(tmp_path: Path) -> None:
    async def main() -> None:
        guard, fake, client, net = await _setup(tmp_path)
        await _session(client)
        fake.position = (200.0, 200.0, 200.0)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        await exchange(client, "00003 GoTo(X(200), Y(200), Z(40))")
        second = await net.open_connection("guard")
        await second.write_line("00001 StartSession()")
        with pytest.raises(TimeoutError):
            await second.read_line(timeout=0.2)  # waits while the first is connected
        client.abort()  # abrupt disconnect
        assert await second.read_line(timeout=5) == "00001 &"
        assert await second.read_line(timeout=5) == "00001 %"
        assert fake.stream is not None
        fake.stream.abort()  # the CMM drops the connection
        got = await exchange(second, "00002 GoTo(X(1))")
        assert got[0] == "00002 &" and "Error(9, 0503" in got[1]
        lines = (tmp_path / "decisions.jsonl").read_text().splitlines()
        assert json.loads(lines[0])["status"] == "collision"
        assert guard.stats.connections == 2
        await second.aclose()
        guard.close()
    run(main)


def test_parse_address() -> None:
    assert parse_address("127.0.0.1:1294") == ("127.0.0.1", 1294)
    assert parse_address("1295") == ("127.0.0.1", 1295)
    assert parse_address("[::1]:7") == ("::1", 7)
    with pytest.raises(ValueError, match="bad port"):
        parse_address("host:x")
    with pytest.raises(ValueError, match="out of range"):
        parse_address("host:70000")


def test_scans_are_checked_along_their_contour(tmp_path: Path) -> None:
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        fake.position = (200.0, 200.0, 200.0)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        # along the cube's top: the tip slides on it, nothing else comes close
        assert await exchange(client, "00003 ScanOnLine(170,200,100,230,200,100,0,0,1,0.5)"
                              ) == ["00003 &", "00003 %"]
        await exchange(client, "00004 Get(X(), Y(), Z())")
        assert await exchange(client, "00005 ScanOnCircle(200,200,100,220,200,100,0,0,1,360,"
                                      "90,0.5)") == ["00005 &", "00005 %"]
        await exchange(client, "00006 Get(X(), Y(), Z())")
        # a "line" that dives into the cube: the stylus would enter it
        got = await exchange(client, "00007 ScanOnLine(200,200,100,200,200,40,0,0,1,0.5)")
        assert f"Error(3, {CODE_COLLISION}" in got[1] and "cube" in got[1], got
        assert "00007 ScanOnLine(200,200,100,200,200,40,0,0,1,0.5)" not in fake.received
        # a bore scan (inner cylinder) where the cube is solid: refused
        await exchange(client, "00008 ClearAllErrors()")
        got = await exchange(client, "00009 ScanOnCircle(200,200,50,210,200,50,0,0,1,90,180,"
                                     "0.5)")
        assert f"Error(3, {CODE_COLLISION}" in got[1]
        records = [json.loads(x) for x in (tmp_path / "decisions.jsonl").read_text()
                   .splitlines()]
        assert [r["allowed"] for r in records] == [True, True, False, False]
    run(main)


def test_part_csy_moves_are_checked_in_machine_coordinates(tmp_path: Path) -> None:
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        fake.position = (0.0, 0.0, 300.0)  # answered in the active system
        # part = machine + (-100, -100, 0): the cube's centre (200, 200) is (100, 100)
        await exchange(client, "00002 SetCsyTransformation(PartCsy, -100, -100, 0, 0, 0, 0)")
        await exchange(client, "00003 SetCoordSystem(PartCsy)")
        await exchange(client, "00004 Get(X(), Y(), Z())")
        np.testing.assert_allclose(guard.state.position_mm, [100, 100, 300])  # type: ignore
        assert await exchange(client, "00005 GoTo(X(0), Y(0), Z(50))") == ["00005 &",
                                                                          "00005 %"]
        got = await exchange(client, "00006 GoTo(X(100), Y(100), Z(50))")
        assert f"Error(3, {CODE_COLLISION}" in got[1] and "cube" in got[1]
        rec = [json.loads(x) for x in (tmp_path / "decisions.jsonl").read_text().splitlines()]
        assert rec[-1]["from_mm"] == [100.0, 100.0, 50.0] and rec[-1]["to_mm"] == [200.0,
                                                                                 200.0, 50.0]
    run(main)


def test_head_rotations_swing_the_probe_about_the_pivot(tmp_path: Path) -> None:
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        # tip 28 mm beside the cube's +X face, low; the probe hangs above it
        fake.position = (280.0, 200.0, 60.0)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        # u = (-1, 0, 0): the tip swings round to +X, away from the cube: clear
        assert await exchange(client, "00003 AlignTool(-1, 0, 0, 0)") == ["00003 &", "00003 %"]
        st = guard.state
        assert st is not None
        # the tip swung round the fixed pivot (110 mm above it before, beside it after)
        np.testing.assert_allclose(st.position_mm, [390.0, 200.0, 170.0], atol=1e-9)
        # back to vertical: B stays where it was (-90, rounding noise for a vertical
        # stylus), as the head does; then B to 0 (the vertical probe turns on its axis)
        await exchange(client, "00004 AlignTool(0, 0, 1, 0)")
        np.testing.assert_allclose(st.position_mm, [280.0, 200.0, 60.0], atol=1e-9)
        assert st.head_angles_deg == (0.0, -90.0)
        await exchange(client, "00005 GoTo(Tool.B(0))")
        # u = (1, 0, 0): the tip swings to -X, through the cube
        got = await exchange(client, "00006 GoTo(Tool.A(90), Tool.B(90))")
        assert f"Error(3, {CODE_COLLISION}" in got[1] and "head rotation" in got[1], got
    run(main)


def test_refuse_warn_policy_refuses_close_moves(tmp_path: Path) -> None:
    async def main() -> None:
        policy = GuardPolicy(refuse=frozenset({"collision", "warn"}))
        guard, fake, client, _ = await _setup(tmp_path, policy=policy)
        await _session(client)
        fake.position = (200.0, 200.0, 200.0)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        assert await exchange(client, "00003 GoTo(X(200), Y(200), Z(150))") == [
            "00003 &", "00003 %"]
        got = await exchange(client, "00004 GoTo(X(200), Y(200), Z(104))")  # 2 mm over
        assert f"Error(3, {CODE_COLLISION}" in got[1] and "Refused (warn)" in got[1], got
    run(main)


def test_home_from_an_unknown_position_needs_the_policy(tmp_path: Path) -> None:
    async def main(policy: GuardPolicy) -> list[str]:
        fake = FakeCMM()
        fake.get_error = True  # a controller that reports no position before homing
        guard, fake, client, _ = await _setup(tmp_path, fake=fake, policy=policy)
        await _session(client)
        got = await exchange(client, "00002 Home()")
        guard.close()
        return got

    got = run(lambda: main(GuardPolicy(home_pivot_mm=(0.0, 0.0, 500.0))))
    assert f"Error(3, {CODE_UNKNOWN_POSITION}" in got[1]
    got = run(lambda: main(GuardPolicy(home_pivot_mm=(0.0, 0.0, 500.0), home_unchecked=True)))
    assert got == ["00002 &", "00002 %"]


def test_tool_table_gives_each_tool_its_geometry(tmp_path: Path) -> None:
    long = ProbeSpec(tip_diameter_mm=3.0, stylus_length_mm=150.0, stylus_diameter_mm=2.0,
                     body_length_mm=60.0, body_diameter_mm=25.0)
    tools = {"Short": PROBE, "Long": long}

    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path, tools=tools)
        await _session(client)
        fake.position = (200.0, 200.0, 160.0)  # 60 mm above the cube's top
        await exchange(client, "00002 Get(X(), Y(), Z())")
        # unknown tool: the guard asks for its name; the fake does not say: refused
        got = await exchange(client, "00003 GoTo(X(200), Y(200), Z(170))")
        assert f"Error(3, {CODE_UNCHECKABLE}" in got[1] and "geometry" in got[1]
        assert "99999 GetProp(Tool.Name())" in fake.received
        await exchange(client, "00004 ClearAllErrors()")
        # beside the cube's +X face, the tip 40 mm high: the short probe's body (from
        # 50 mm above the tip) reaches below the cube's top, the long one's does not
        await exchange(client, '00005 SetTool("Short")')
        fake.position = (280.0, 200.0, 40.0)
        await exchange(client, "00006 Get(X(), Y(), Z())")
        got = await exchange(client, "00007 GoTo(X(258), Y(200), Z(40))")
        assert f"Error(3, {CODE_COLLISION}" in got[1] and "body would hit cube" in got[1]
        await exchange(client, "00008 ClearAllErrors()")
        # a tool change keeps the head pivot: the long stylus's tip hangs 100 mm lower, so
        # changing at the tip 40 mm high puts it into the table (refused); from 140 mm not
        got = await exchange(client, '00009 SetTool("Long")')
        assert f"Error(3, {CODE_COLLISION}" in got[1] and "table" in got[1], got
        await exchange(client, "00010 ClearAllErrors()")
        fake.position = (280.0, 200.0, 140.0)
        await exchange(client, "00011 Get(X(), Y(), Z())")
        assert await exchange(client, '00012 SetTool("Long")') == ["00012 &", "00012 %"]
        fake.position = (280.0, 200.0, 40.0)
        await exchange(client, "00010 Get(X(), Y(), Z())")
        assert await exchange(client, "00011 GoTo(X(258), Y(200), Z(40))") == [
            "00011 &", "00011 %"]
    run(main)


def test_commanded_stops_are_the_open_moves_leg_ends(tmp_path: Path) -> None:
    """What the live monitor cuts its braking envelope at: the end of a move passed on
    and still open at the CMM; nothing once it completed."""
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        assert guard.commanded_legs() is None
        fake.position = (200.0, 200.0, 200.0)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        fake.hold = {"GoTo"}
        await client.write_line("00003 GoTo(X(200), Y(200), Z(400))")
        assert await client.read_line() == "00003 &"
        legs = guard.commanded_legs()
        assert legs is not None and legs.tip_may_touch == (False,)
        np.testing.assert_allclose(legs.ends_mm, [[200.0, 200.0, 400.0]])
        np.testing.assert_allclose(legs.starts_mm, [[200.0, 200.0, 200.0]])
        await fake.release()
        assert await client.read_line() == "00003 %"
        # done: no leg open, the machine stands where the CMM reported it
        done = guard.commanded_legs()
        assert done is not None and len(done.ends_mm) == 0
        np.testing.assert_allclose(done.standing_mm, [200.0, 200.0, 400.0])
        # a refused move is never a commanded one
        await exchange(client, "00004 GoTo(X(200), Y(200), Z(40))")
        after = guard.commanded_legs()
        assert after is not None and len(after.ends_mm) == 0
    run(main)


def test_an_exception_in_a_check_is_a_logged_refusal_not_a_wedged_session(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        fake.position = (0.0, 0.0, 300.0)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        assert guard.engine is not None

        def broken(*args: Any, **kw: Any) -> Any:
            raise RuntimeError("engine exploded")

        guard.engine.check_move = broken  # type: ignore[method-assign]
        got = await exchange(client, "00003 GoTo(X(10), Y(0), Z(300))")
        assert f"Error(3, {CODE_UNCHECKABLE}" in got[1] and "the check failed" in got[1]
        assert not any(r.startswith("00003") for r in fake.received)  # never forwarded
        # the guard's error state, as a server's: 0514 until ClearAllErrors, then on
        got = await exchange(client, "00004 GoTo(X(20), Y(0), Z(300))")
        assert "0514" in got[1]
        assert await exchange(client, "00005 ClearAllErrors()") == ["00005 &", "00005 %"]
        assert await exchange(client, "00006 Get(X(), Y(), Z())") == [
            "00006 &", "00006 # X(0), Y(0), Z(300)", "00006 %"]
        guard.close()
        entry = [json.loads(x) for x in (tmp_path / "decisions.jsonl").read_text().splitlines()
                 if json.loads(x)["tag"] == "00003"][0]
        assert entry["status"] == "refused" and "engine exploded" in entry["reason"]
    with caplog.at_level("ERROR"):
        run(main)
    assert any("the check of GoTo failed" in r.getMessage() for r in caplog.records)
