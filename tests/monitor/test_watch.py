"""A calibration that watches itself: a knocked simulated camera is marked stale within a
second, the guard refuses the moves that depend on it, and a re-calibration (the file
replaced) lets them run again."""

from __future__ import annotations

import asyncio
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from cmmvision.calibration.result import Calibration, write_calibration
from cmmvision.cli.simcamera import SimulatedCamera, default_knock
from cmmvision.collision.engine import Engine
from cmmvision.collision.scene import scene_from_dict
from cmmvision.collision.world import World
from cmmvision.monitor.loop import Monitor, MonitorConfig
from cmmvision.monitor.policy import Watchdogs
from cmmvision.monitor.watch import CameraWatch, SelfCheck, WatchMarker, depends_on
from cmmvision.tracking.tracker import WorkspaceTracker

from .monitor_cells import DICT, TRACKED_TOML
from .test_guard import _session, _setup, exchange

REF = """
[[object]]
name = "ref-plate"
box_mm = [60.0, 60.0, 4.0]
translation_mm = [120.0, 160.0, 2.0]

[object.marker]
dictionary = "DICT_APRILTAG_36h11"
id = 11
size_mm = 40.0
translation_mm = [0.0, 0.0, 2.0]
rests_on_table = true

[[camera]]
name = "top"
calibration = "cal_top.json"
watch = "ref-plate"
"""
COV = np.diag([5e-5, 5e-5, 5e-5, 0.05, 0.05, 0.05]) ** 2


def _scene(folder: Path):
    text = TRACKED_TOML + REF
    (folder / "scene.toml").write_text(text)
    return scene_from_dict(tomllib.loads(text), file=folder / "scene.toml")


def _calibration(cam, cmm2camera) -> Calibration:
    return Calibration(cmm2camera, cam, "cone", None, 0.05, covariance=COV)


def test_knocked_camera_refused_within_a_second_and_allowed_after_recalibration(tmp_path):
    from cmmvision.sim.workspace import paper_workspace_camera

    cam, cmm2camera = paper_workspace_camera()
    scene = _scene(tmp_path)
    cal_file = write_calibration(_calibration(cam, cmm2camera), tmp_path / "cal_top.json")
    tip = np.array([250.0, 300.0, 300.0])
    sim = SimulatedCamera(scene, cam, cmm2camera, lambda: tip, fps=10.0, knock_at_s=1.0)
    watch = CameraWatch("top", cam, cmm2camera, COV, WatchMarker(DICT, 11, 40.0))
    world = World.from_scene(scene)
    tracker = WorkspaceTracker(scene, _calibration(cam, cmm2camera))  # no unknown search
    now = [0.0]
    events: list[tuple[float, str]] = []

    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path, world=world)
        try:
            m = Monitor(scene, world, Engine(world), tracker, guard=guard,
                        clock=lambda: now[0], self_check=SelfCheck(watch, cal_file),
                        config=MonitorConfig(watchdogs=Watchdogs(1.0, 1.0)))
            await _session(client)
            fake.position = tuple(tip)
            await exchange(client, "00002 Get(X(), Y(), Z())")
            tag = 3
            x = 250.0

            async def goto() -> list[str]:
                nonlocal tag, x
                x = 260.0 if x == 250.0 else 250.0
                got = await exchange(client, f"{tag:05d} GoTo(X({x}), Y(300), Z(300))")
                tag += 1
                if "Error" not in got[1]:
                    fake.position = (x, 300.0, 300.0)
                    tip[:] = fake.position
                else:  # stay where the CMM is: the next command goes there again
                    x = 260.0 if x == 250.0 else 250.0
                    await exchange(client, f"{tag:05d} ClearAllErrors()")
                    tag += 1
                return got

            refused_at = allowed_again_at = None
            recalibrated_at = None
            for i in range(40):
                t = i / 10.0
                now[0] = t
                m.on_position(tip, t)
                item = sim.read()
                assert item is not None
                m.on_frame(item[1](), t)
                got = await goto()
                refused = "Error" in got[1]
                if t < 1.0:
                    assert not refused, (t, got)
                    assert m.stale_cameras == {}
                elif refused_at is None and refused:
                    refused_at = t
                    assert "8003" in got[1] and "camera top stale" in got[1]
                    assert "reference marker 11 moved" in got[1]
                    # re-calibration: the knocked pose written over the file
                    write_calibration(_calibration(cam, default_knock() @ cmm2camera),
                                      cal_file)
                    recalibrated_at = t
                elif refused_at is not None and not refused and allowed_again_at is None:
                    allowed_again_at = t
                    break
            assert refused_at is not None and refused_at - 1.0 <= 1.0
            assert allowed_again_at is not None and allowed_again_at - recalibrated_at <= 0.5
            assert m.stale_cameras == {}
            events.extend((e[0], e[2]) for e in m.events)
            rec = [json.loads(x) for x in (tmp_path / "decisions.jsonl").read_text()
                   .splitlines()]
            stale = [r for r in rec if "camera top stale" in r.get("reason", "")]
            assert stale and all(not r["allowed"] for r in stale)
        finally:
            guard.close()

    asyncio.run(asyncio.wait_for(main(), 600))  # rendering ~40 frames on a loaded machine
    texts = [x for _, x in events]
    assert any(x.startswith("camera top stale: its reference marker 11 moved") for x in texts)
    assert any(x.startswith("camera top re-calibrated") for x in texts)


def test_watch_holds_an_unmoved_camera_and_a_view_defines_dependence(tmp_path):
    from cmmvision.sim.workspace import paper_workspace_camera

    cam, cmm2camera = paper_workspace_camera()
    scene = _scene(tmp_path)
    sim = SimulatedCamera(scene, cam, cmm2camera, lambda: None, fps=10.0)
    watch = CameraWatch("top", cam, cmm2camera, COV, WatchMarker(DICT, 11, 40.0))
    d2 = []
    for i in range(5):  # image noise of every frame: never stale
        item = sim.read()
        assert item is not None
        # (each frame a fresh noise seed: the frame cache is per position)
        sim._cache.clear()
        r = watch.observe(item[1](), i / 10.0)
        assert r.seen and r.stale is None
        if r.d2 is not None:
            d2.append(r.d2)
    assert len(d2) == 2 and max(d2) < watch.limit
    # the same marker seen through a 0.5 deg knock: one frame over the limit is not yet
    # stale (confirm_frames = 2), the second is
    knocked = SimulatedCamera(scene, cam, cmm2camera, lambda: None, knock_at_s=0.0)
    for k in range(2):
        item = knocked.read()
        assert item is not None
        r = watch.observe(item[1](), 1.0 + k / 10.0)
        assert r.d2 is not None and r.d2 > 100 * watch.limit
        assert (r.stale is None) == (k == 0)
    assert r.shift_px is not None and r.shift_px > 3.0
    # dependence: the cell under the camera depends on it, a box far away does not
    assert depends_on(cam, cmm2camera, [[200.0, 200.0, 0.0], [300.0, 300.0, 100.0]])
    assert not depends_on(cam, cmm2camera, [[3000.0, 3000.0, 0.0], [3100.0, 3100.0, 50.0]])
    assert depends_on(cam, cmm2camera, [[-1e4, -1e4, -10.0], [1e4, 1e4, 2000.0]])
    assert depends_on(cam, cmm2camera, [[0.0, 0.0, float("nan")], [1.0, 1.0, 1.0]])


@pytest.mark.parametrize("kw, match", [({"alpha": 0.0}, "alpha"),
                                       ({"corner_sigma_px": -1.0}, "corner_sigma_px"),
                                       ({"baseline_frames": 0}, "baseline_frames"),
                                       ({"missing_timeout_s": 0.0}, "missing_timeout_s")])
def test_watch_rejects_bad_settings(kw, match):
    from cmmvision.sim.workspace import paper_workspace_camera

    cam, cmm2camera = paper_workspace_camera()
    with pytest.raises(ValueError, match=match):
        CameraWatch("top", cam, cmm2camera, COV, WatchMarker(DICT, 11, 40.0), **kw)


def _cli_cell(folder: Path) -> None:
    from cmmvision.sim.workspace import paper_workspace_camera

    cam, cmm2camera = paper_workspace_camera()
    _scene(folder)
    write_calibration(_calibration(cam, cmm2camera), folder / "cal_top.json")
    (folder / "pos.csv").write_text("t_s,x,y,z\n" + "".join(
        f"{i / 10:.1f},250,300,300\n" for i in range(10)))


def test_monitor_cli_watch_and_sim_knock(tmp_path, capsys):
    from cmmvision.cli import run as cli

    _cli_cell(tmp_path)
    base = ["monitor", "--scene", str(tmp_path / "scene.toml"), "--calibration",
            str(tmp_path / "cal_top.json"), "--camera", "sim", "--positions",
            str(tmp_path / "pos.csv"), "--fps", "10", "--json"]
    assert cli([*base, "--watch", "riser"]) == 2
    assert "object 'riser' has no marker" in capsys.readouterr().err
    assert cli([*base, "--watch", "nothing"]) == 2
    assert "no object named 'nothing' in the scene" in capsys.readouterr().err
    assert cli([*base, "--sim-knock", "0.5"]) == 0  # the watch of the scene's [[camera]]
    cap = capsys.readouterr()
    summary = json.loads(cap.out.splitlines()[-1])
    why = summary["stale_cameras"]["cal_top"]
    assert why.startswith("camera cal_top stale: its reference marker 11 moved")
    assert "warning: camera cal_top stale" in cap.err


@pytest.mark.parametrize("watch, where, expected", [
    (3, "camera 'top'.watch: bad value 3", "the name of an object with a marker"),
    ("nothing", "camera 'top'.watch: 'nothing' is no object", "an [object.marker]"),
    ("riser", "camera 'top'.watch: 'riser' is an object without a marker", "[object.marker]"),
])
def test_scene_camera_watch_names_an_object_with_a_marker(tmp_path, watch, where, expected):
    from cmmvision.exceptions import InputError

    data = tomllib.loads(TRACKED_TOML + REF)
    assert scene_from_dict(data, file=tmp_path / "s.toml").cameras[0].watch == "ref-plate"
    data["camera"][0]["watch"] = watch
    with pytest.raises(InputError) as err:
        scene_from_dict(data, file=tmp_path / "s.toml")
    assert where in str(err.value) and expected in str(err.value)
