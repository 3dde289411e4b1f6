"""The guard reads the machine state it cannot see before the first move of a session.

A CMM keeps its coordinate system, its tool and its head angles across sessions
(and across a guard restart); a guard that assumed machine coordinates, the
scene's probe and the scene's head angles would check moves in the wrong frame.
"""

from __future__ import annotations

import asyncio
import itertools
from pathlib import Path

import numpy as np

from cmmvision.collision.engine import Engine
from cmmvision.collision.probe import ProbeSpec, probe_from_table
from cmmvision.collision.scene import load_scene
from cmmvision.collision.world import World
from cmmvision.fileio import read_toml
from cmmvision.ippdme.client import Client, IppError
from cmmvision.ippdme.server import IppServer
from cmmvision.ippdme.transport import MemoryNetwork
from cmmvision.monitor.guard import CODE_COLLISION, CODE_STATE_UNKNOWN, Guard
from cmmvision.monitor.policy import status_of
from cmmvision.virtualcmm import VirtualCMM

from .test_guard import SYNC, FakeCMM, _session, _setup, exchange, run

REPO = Path(__file__).resolve().parents[2]
SCENE = REPO / "collision" / "demo" / "scene.toml"


def _tools() -> dict[str, ProbeSpec]:
    out = {}
    for name, file in (("Short", "tp20-std"), ("Long", "long-m3-100")):
        path = REPO / "models" / "probes" / f"{file}.toml"
        out[name] = probe_from_table(read_toml(path, expected="a probe"), file=path)
    return out


async def _send(client: Client, tags: itertools.count[int], line: str) -> dict[str, object]:
    tr = await client.send_raw(f"{next(tags):05d} {line}")
    return (await tr.wait(60)).values()


def test_state_left_by_an_earlier_session_is_read_before_the_first_move() -> None:
    """An earlier session leaves PartCsy (shifted by -100, -200), the long stylus and
    the head at A 90 active; a new guard checks the next moves in PartCsy with the
    long stylus swung horizontal, refuses the one into the pin (which the machine
    frame would have called clear), and follows a later SetCoordSystem."""
    scene = load_scene(SCENE)
    tools = _tools()

    async def main() -> None:
        net = MemoryNetwork()
        cmm = VirtualCMM(scene, speed_factor=1000.0, tools=tools)
        await net.start_server(IppServer(cmm).handle, "cmm")
        tags = itertools.count(1)
        earlier = Client(await net.open_connection("cmm"))
        for line in ("StartSession()", "Home()",
                     "SetCsyTransformation(PartCsy, -100, -200, 0, 0, 0, 0)",
                     "SetCoordSystem(PartCsy)", 'ChangeTool("Long")',
                     "GoTo(Tool.A(90), Tool.B(0))", "EndSession()"):
            await _send(earlier, tags, line)
        await earlier.close()
        assert cmm.csy == "PartCsy" and cmm.tool.name == "Long"

        world = World.from_scene(scene)
        guard = Guard(world, cmm=lambda: net.open_connection("cmm"), tools=tools)
        await net.start_server(guard.handle, "guard")
        client = Client(await net.open_connection("guard"))
        tags = itertools.count(1)
        await _send(client, tags, "StartSession()")
        st = guard.state
        assert st is not None and st.missing() == ["csy", "tool", "head"]
        await _send(client, tags, "GoTo(X(50), Y(60), Z(60))")  # PartCsy: machine 150, 260
        assert (st.csy, st.tool, st.head_angles_deg) == ("PartCsy", "Long", (90.0, 0.0))
        np.testing.assert_allclose(cmm.tip_machine_mm(), [150.0, 260.0, 60.0], atol=1e-6)
        np.testing.assert_allclose(st.position_mm, cmm.tip_machine_mm(), atol=1e-6)
        start = cmm.tip_machine_mm()
        # into the pin (machine 150, 300, 60): refused by the guard
        try:
            await _send(client, tags, "GoTo(X(50), Y(100), Z(60))")
            raise AssertionError("the move into the pin was not refused")
        except IppError as exc:
            assert exc.code == CODE_COLLISION and "pin" in exc.text
        np.testing.assert_allclose(cmm.tip_machine_mm(), start, atol=1e-9)
        # read as machine coordinates with the scene's vertical probe, the same move is
        # clear: that is what a guard that never asked would have let through
        naive_engine = Engine(World.from_scene(scene))
        naive = naive_engine.check_move([50.0, 60.0, 60.0], [50.0, 100.0, 60.0], (0.0, 0.0))
        assert status_of(naive, naive_engine.safety) == "clear"
        # a coordinate-system change later in the session is followed
        await _send(client, tags, "ClearAllErrors()")
        await _send(client, tags, "SetCoordSystem(MachineCsy)")
        await _send(client, tags, "GoTo(X(150), Y(260), Z(150))")
        np.testing.assert_allclose(cmm.tip_machine_mm(), [150.0, 260.0, 150.0], atol=1e-6)
        np.testing.assert_allclose(st.position_mm, cmm.tip_machine_mm(), atol=1e-6)
        await _send(client, tags, "EndSession()")
        await client.close()
        await asyncio.sleep(0.05)
        guard.close()
        # and the refused move does crash the machine when sent without the guard
        direct = Client(await net.open_connection("cmm"))
        for line in ("StartSession()", "SetCoordSystem(PartCsy)",
                     "GoTo(X(50), Y(60), Z(60))"):
            await _send(direct, tags, line)
        try:
            await _send(direct, tags, "GoTo(X(50), Y(100), Z(60))")
            raise AssertionError("the virtual CMM did not collide")
        except IppError as exc:
            assert exc.code == 2504
        await direct.close()

    asyncio.run(asyncio.wait_for(main(), 60))


def test_part_csy_state_from_a_scripted_cmm_and_a_resync_per_session(tmp_path: Path) -> None:
    async def main() -> None:
        fake = FakeCMM()
        fake.csy, fake.transform = "PartCsy", (-100.0, -200.0, 0.0, 0.0, 0.0, 0.0)
        fake.position = (100.0, 0.0, 300.0)  # PartCsy: machine (200, 200, 300), over the cube
        guard, fake, client, _ = await _setup(tmp_path, fake=fake)
        await _session(client)
        n = len(fake.received)
        got = await exchange(client, "00002 GoTo(X(100), Y(0), Z(60))")  # into the cube
        assert "8001" in got[1] and "cube" in got[1]
        assert fake.received[n:] == ["99999 GetCoordSystem()",
                                     "99999 GetCsyTransformation(PartCsy)", *SYNC[1:]]
        np.testing.assert_allclose(guard.state.position_mm, [200, 200, 300])  # type: ignore
        await exchange(client, "00003 ClearAllErrors()")
        assert await exchange(client, "00004 GoTo(X(100), Y(0), Z(310))") == [
            "00004 &", "00004 %"]
        # a new session on the same connection: asked again (StartSession restores the
        # previous session's tool and coordinate system, whatever the client did since)
        await exchange(client, "00005 EndSession()")
        await exchange(client, "00001 StartSession()")
        n = len(fake.received)
        assert await exchange(client, "00002 GoTo(X(100), Y(0), Z(320))") == [
            "00002 &", "00002 %"]
        assert fake.received[n] == "99999 GetCoordSystem()"
    run(main)


def test_motion_refused_while_the_state_cannot_be_read(tmp_path: Path) -> None:
    async def main() -> None:
        fake = FakeCMM()
        fake.fail = {"GetCoordSystem"}
        guard, fake, client, _ = await _setup(tmp_path, fake=fake)
        await _session(client)
        got = await exchange(client, "00002 GoTo(X(0), Y(0), Z(310))")
        assert got[1].startswith(f'00002 ! Error(3, {CODE_STATE_UNKNOWN}, "GoTo", "GoTo '
                                 'refused: the active coordinate system could not be read '
                                 'from the CMM (0501 Unsupported command)')
        assert not any("GoTo" in x for x in fake.received)
        # the failed query left no error state at the CMM, the guard's is the client's
        assert fake.received[-1] == "99999 ClearAllErrors()"
        await exchange(client, "00003 ClearAllErrors()")
        fake.fail = set()
        assert await exchange(client, "00004 GoTo(X(0), Y(0), Z(310))") == [
            "00004 &", "00004 %"]
    run(main)


def test_cmm_reconnect_on_start_session_reads_the_state_again(tmp_path: Path) -> None:
    """The CMM connection drops in a session: 0503 until the client starts a new
    session, which reconnects; the machine state is then read again (the CMM may
    have been changed meanwhile) before the next move."""
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        assert await exchange(client, "00002 GoTo(X(0), Y(0), Z(310))") == [
            "00002 &", "00002 %"]
        assert fake.stream is not None
        fake.stream.abort()
        await asyncio.sleep(0.05)
        got = await exchange(client, "00003 GoTo(X(0), Y(0), Z(320))")
        assert "Error(9, 0503" in got[1]
        # meanwhile someone activated a part coordinate system at the controller
        fake.csy, fake.transform = "PartCsy", (-100.0, -200.0, 0.0, 0.0, 0.0, 0.0)
        fake.position = (100.0, 0.0, 300.0)  # machine (200, 200, 300), over the cube
        assert await exchange(client, "00001 StartSession()") == ["00001 &", "00001 %"]
        st = guard.state
        assert st is not None and st.missing() == ["csy", "tool", "head"]
        n = len(fake.received)
        got = await exchange(client, "00002 GoTo(X(100), Y(0), Z(60))")  # into the cube
        assert "8001" in got[1] and "cube" in got[1]
        assert fake.received[n:n + 2] == ["99999 GetCoordSystem()",
                                          "99999 GetCsyTransformation(PartCsy)"]
        assert guard.stats.connections == 1  # the same client all along
    run(main)
