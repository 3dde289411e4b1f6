"""Recovery: a probe left within stop_mm may back out through the guard, and only that."""

from __future__ import annotations

import asyncio
import itertools
import json
from pathlib import Path

import pytest

from cmmvision.collision.scene import Safety, load_scene
from cmmvision.collision.world import World
from cmmvision.ippdme.client import Client, IppError
from cmmvision.ippdme.server import IppServer
from cmmvision.ippdme.transport import MemoryNetwork
from cmmvision.monitor.guard import CODE_COLLISION, Guard
from cmmvision.monitor.policy import recovery_verdict
from cmmvision.virtualcmm import VirtualCMM

from .test_guard import _session, _setup, exchange, run

REPO = Path(__file__).resolve().parents[2]
SCENE = REPO / "collision" / "demo" / "scene.toml"
SAFETY = Safety(clearance_mm=2.0, stop_mm=0.5)


def test_recovery_verdict_backing_out_only() -> None:
    assert recovery_verdict(0.6, 0.61, 0.6, SAFETY) is None  # not within stop_mm
    v = recovery_verdict(0.3, 0.31, 0.31, SAFETY)
    assert v is not None and v.status == "recovery" and v.allowed
    v = recovery_verdict(0.3, 0.3, 0.3, SAFETY)  # along the surface at 0.3: never below
    assert v is not None and v.allowed
    v = recovery_verdict(0.3, 0.31, 0.29, SAFETY)  # away first, then closer than the start
    assert v is not None and v.status == "collision" and "comes closer" in v.reason
    v = recovery_verdict(0.0, 0.007, 0.007, SAFETY)  # out of a contact
    assert v is not None and v.allowed
    v = recovery_verdict(0.0, 0.0, 0.0, SAFETY)  # stays in contact (sliding, or deeper)
    assert v is not None and not v.allowed and "contact" in v.reason


def test_trapped_probe_backs_out_and_nothing_else_passes() -> None:
    """The issue's case: the virtual CMM's probe left 0.3 mm above the pin (stop_mm
    0.5) by an unguarded session; through the guard the move up is a logged recovery,
    moves closer or along a descending line are refused, and no 2504 happens."""
    scene = load_scene(SCENE)

    async def main(tmp: Path) -> None:
        net = MemoryNetwork()
        cmm = VirtualCMM(scene, speed_factor=1000.0)
        await net.start_server(IppServer(cmm).handle, "cmm")
        tags = itertools.count(1)

        async def send(c: Client, line: str) -> None:
            await (await c.send_raw(f"{next(tags):05d} {line}")).wait(60)

        jog = Client(await net.open_connection("cmm"))
        top = 80.0 + scene.probe.tip_radius_mm  # the pin's top face, tip centre on it
        for line in ("StartSession()", "Home()", "GoTo(X(150), Y(300), Z(150))",
                     f"GoTo(X(150), Y(300), Z({top + 0.3}))", "EndSession()"):
            await send(jog, line)
        await jog.close()
        guard = Guard(World.from_scene(scene), cmm=lambda: net.open_connection("cmm"),
                      log_path=tmp / "decisions.jsonl")
        await net.start_server(guard.handle, "guard")
        client = Client(await net.open_connection("guard"))
        await send(client, "StartSession()")
        for line in (f"GoTo(X(150), Y(300), Z({top + 0.1}))",       # closer
                     f"GoTo(X(160), Y(300), Z({top + 0.2}))",       # sideways and down
                     f"GoTo(X(150), Y(300), Z({top - 5}))"):        # into the pin
            with pytest.raises(IppError) as err:
                await send(client, line)
            assert err.value.code == CODE_COLLISION
            await send(client, "ClearAllErrors()")
        assert cmm.tip_machine_mm()[2] == pytest.approx(top + 0.3)
        await send(client, f"GoTo(X(150), Y(300), Z({top + 40}))")  # straight up: out
        assert cmm.tip_machine_mm()[2] == pytest.approx(top + 40)
        assert guard.stats.recoveries == 1 and guard.stats.refused == 3
        await send(client, "EndSession()")
        await client.close()
        await asyncio.sleep(0.05)
        guard.close()
        log = [json.loads(x) for x in (tmp / "decisions.jsonl").read_text().splitlines()]
        assert [r["status"] for r in log] == ["collision"] * 3 + ["recovery"]
        assert "backs out" in log[-1]["reason"] and log[-1]["allowed"] is True
        assert cmm.last_collision is None

    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        asyncio.run(asyncio.wait_for(main(Path(tmp)), 60))


def test_recovery_from_contact_and_only_for_straight_moves(tmp_path: Path) -> None:
    """A tip touching the cube's top (scripted CMM): lifting off is a recovery; a move
    along the face is not; a head rotation from there is not either."""
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        fake.position = (200.0, 200.0, 102.0)  # tip radius 2 on the top at z 100
        await _session(client)
        got = await exchange(client, "00002 GoTo(X(210), Y(200), Z(102))")
        assert f"Error(3, {CODE_COLLISION}" in got[1]
        await exchange(client, "00003 ClearAllErrors()")
        got = await exchange(client, "00004 GoTo(Tool.A(90), Tool.B(0))")
        assert f"Error(3, {CODE_COLLISION}" in got[1]
        await exchange(client, "00005 ClearAllErrors()")
        assert await exchange(client, "00006 GoTo(X(205), Y(200), Z(130))") == [
            "00006 &", "00006 %"]
        assert guard.stats.recoveries == 1
    run(main)
