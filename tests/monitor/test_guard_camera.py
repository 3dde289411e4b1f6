"""The guard with a camera (``guard --calibration --camera``): the live world, fail closed.

The guard's world follows a simulated camera watching the demo cell; a move is
checked only once a frame has been tracked with the machine masked where the
guard knows it is, and motion is refused (8003) while no frame is tracked.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import cv2
import pytest

from cmmvision.calibration.result import Calibration, write_calibration
from cmmvision.cli.ippdme import _CameraWatch
from cmmvision.collision.engine import Engine
from cmmvision.collision.scene import load_scene
from cmmvision.collision.world import World
from cmmvision.ippdme.client import Client, IppError
from cmmvision.ippdme.server import IppServer
from cmmvision.ippdme.transport import server_address
from cmmvision.monitor.guard import CODE_STALE_WORLD, Guard, GuardPolicy
from cmmvision.sim.workspace import paper_workspace_camera
from cmmvision.virtualcmm import VirtualCMM
from cmmvision.viz.rerun_log import Recorder

SCENE = Path(__file__).resolve().parents[2] / "collision" / "demo" / "scene.toml"


@pytest.fixture(scope="module")
def calibration_file(tmp_path_factory) -> Path:
    cam, cmm2camera = paper_workspace_camera()
    path = tmp_path_factory.mktemp("cal") / "calibration.json"
    write_calibration(Calibration(cmm2camera, cam, "cone", 0.1, 0.02), path)
    return path


async def _session(calibration: Path, camera: str, *, frame_timeout_s: float,
                   stale_wait_s: float, moves: list[tuple[float, float, float]],
                   settle_s: float = 0.0) -> tuple[list[object], Guard]:
    scene = load_scene(SCENE)
    world = World.from_scene(scene)
    server = await IppServer(VirtualCMM(scene, speed_factor=50.0)).serve_tcp("127.0.0.1", 0)
    watch = _CameraWatch(scene, world, calibration, camera, None, 10.0, frame_timeout_s,
                         Recorder.disabled())
    guard = Guard(world, Engine(world), ("127.0.0.1", server_address(server)[1]),
                  policy=GuardPolicy(stale_wait_s=stale_wait_s), world_ok=watch.world_ok)
    gserver = await guard.start(("127.0.0.1", 0))
    tasks = watch.start(guard)
    await asyncio.sleep(settle_s)  # the camera may read (and drop) frames meanwhile
    outcomes: list[object] = []
    try:
        client = await Client.connect("127.0.0.1", server_address(gserver)[1])
        await client.start_session()
        for cmd in ("home", *moves):
            try:
                if cmd == "home":
                    await client.home(timeout=60)
                else:
                    x, y, z = cmd
                    await client.goto(x, y, z, timeout=60)
                outcomes.append("ok")
            except IppError as exc:
                outcomes.append(exc)
                await client.clear_all_errors()
        await client.end_session()
        await client.close()
    finally:
        for t in tasks:
            t.cancel()
        watch.close()
        guard.close()
        gserver.close()
        server.close()
    return outcomes, guard


def test_guard_with_simulated_camera_checks_moves_on_the_tracked_world(calibration_file):
    outcomes, guard = asyncio.run(_session(
        calibration_file, "sim", frame_timeout_s=30.0, stale_wait_s=60.0,
        moves=[(380.0, 430.0, 120.0), (380.0, 430.0, 100.0)]))
    assert outcomes == ["ok", "ok", "ok"]
    stats = guard.stats.to_json()
    assert stats["refused"] == 0 and stats["moves_checked"] >= 3


def test_guard_refuses_motion_while_no_frame_is_tracked(calibration_file, tmp_path):
    # one frame in a folder: it arrives before any client connected, so before the
    # guard knows the position (it cannot be tracked with the machine masked), then
    # the camera runs out.
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "0001.png"), (cv2.UMat(1024, 1280, cv2.CV_8UC1, 0)).get())
    outcomes, guard = asyncio.run(_session(
        calibration_file, str(frames), frame_timeout_s=1.0, stale_wait_s=0.3, moves=[],
        settle_s=0.5))
    assert len(outcomes) == 1 and isinstance(outcomes[0], IppError)
    assert outcomes[0].code == CODE_STALE_WORLD
    assert "no camera frame tracked yet" in outcomes[0].text


def test_guard_cli_needs_calibration_and_camera_together(calibration_file, capsys):
    from cmmvision.cli import run

    code = run(["guard", "--cmm", "127.0.0.1:1", "--scene", str(SCENE),
                "--calibration", str(calibration_file)])
    assert code == 2
    assert "--calibration and --camera go together" in capsys.readouterr().err
