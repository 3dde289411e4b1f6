"""``cmmvision track --camera NAME=... --images NAME=DIR``: several cameras end to end."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import tomli_w
import trimesh

from cmmvision.calibration.result import Calibration, write_calibration
from cmmvision.cli import run
from cmmvision.frames import RigidTransform
from cmmvision.sim.workspace import Body, WorkspaceRenderer, camera_rig, scene_bodies

from .conftest import make_scene, scene_dict


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """Two cameras, each with its folder (calibration, reference, frames); frame 0002 (an
    intruder) only in the front camera's folder."""
    root = tmp_path_factory.mktemp("cell2")
    (root / "scene.toml").write_text(tomli_w.dumps(scene_dict()))
    scene = make_scene(folder=root)
    bodies, markers = scene_bodies(scene)
    box = Body("intruder", trimesh.creation.box((40.0, 40.0, 60.0)),
               RigidTransform.from_euler_xyz_deg((0, 0, 0), (340.0, 170.0, 30.0)))
    for k, (name, (cam, pose)) in enumerate(camera_rig(2).items()):
        folder = root / name
        (folder / "frames").mkdir(parents=True)
        write_calibration(Calibration(pose, cam, "paper", 0.5, 0.1), folder / "calibration.json")
        r = WorkspaceRenderer(cam, pose)
        rng = np.random.default_rng
        cv2.imwrite(str(folder / "empty.png"), r.render(bodies, markers, rng=rng(k)).image)
        cv2.imwrite(str(folder / "frames" / "0001.png"),
                    r.render(bodies, markers, rng=rng(10 + k)).image)
        if name == "front":
            cv2.imwrite(str(folder / "frames" / "0002.png"),
                        r.render([*bodies, box], markers, rng=rng(20)).image)
    return root


ARGS = ["--camera", "front=front/calibration.json", "--camera", "right=right/calibration.json",
        "--images", "front=front/frames", "--images", "right=right/frames",
        "--reference", "front=front/empty.png", "--reference", "right=right/empty.png"]


def test_track_two_cameras_one_line_per_frame(cell, capsys, monkeypatch):
    monkeypatch.chdir(cell)
    code = run(["-q", "track", "--json", "scene.toml", *ARGS])
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert code == 1
    first, second, summary = lines
    assert first["image"] == "0001.png" and second["image"] == "0002.png"
    plate = first["objects"][0]
    assert plate["detected"] and plate["cameras"] == ["front", "right"]
    assert plate["deviation_mm"] < 0.5
    assert first["unknown"] == [] and "cameras_missing" not in first
    assert second["cameras_missing"] == ["right"]
    assert len(second["unknown"]) >= 1
    lo, hi = second["unknown"][0]["aabb_mm"]
    assert lo[0] <= 320.0 and hi[0] >= 360.0 and lo[1] <= 150.0 and hi[1] >= 190.0
    assert second["unknown"][0]["volume_mm3"] > 40.0 * 40.0 * 60.0
    assert summary["images"] == 2 and summary["cameras"] == ["front", "right"]
    assert summary["unknown_checked"] is True and summary["ok"] is False


@pytest.mark.parametrize(("extra", "message"), [
    (["--images", "side=front/frames"], "no --camera side"),
    (["--calibration", "front/calibration.json"], "--calibration with --camera"),
    (["--camera", "front=x.json"], "camera 'front' given twice"),
    (["--reference", "rightempty.png"], "expected NAME=EMPTY.png"),
])
def test_track_multi_bad_options_exit_2(cell, capsys, monkeypatch, extra, message):
    monkeypatch.chdir(cell)
    code = run(["-q", "track", "scene.toml", *ARGS, *extra])
    assert code == 2
    assert message in capsys.readouterr().err


def test_track_without_any_camera_exits_2(cell, capsys, monkeypatch):
    monkeypatch.chdir(cell)
    assert run(["-q", "track", "scene.toml", "--images", "front/frames"]) == 2
    assert "no camera given" in capsys.readouterr().err


def test_track_takes_the_scenes_cameras(cell, capsys, monkeypatch):
    monkeypatch.chdir(cell)
    data = scene_dict()
    data["camera"] = [{"name": n, "calibration": f"{n}/calibration.json",
                       "reference": f"{n}/empty.png"} for n in ("front", "right")]
    (cell / "scene_cams.toml").write_text(tomli_w.dumps(data))
    code = run(["-q", "track", "--json", "scene_cams.toml", "--images", "front=front/frames",
                "--images", "right=right/frames"])
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert code == 1
    assert lines[0]["objects"][0]["cameras"] == ["front", "right"]
    assert lines[-1]["cameras"] == ["front", "right"] and lines[-1]["unknown_checked"]
    assert lines[1]["cameras_missing"] == ["right"] and lines[1]["unknown"]
