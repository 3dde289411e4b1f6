"""``cmmvision track`` end to end on ray-cast frames (docs/formats/track-report.md)."""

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
from cmmvision.sim.workspace import Body

from .conftest import make_scene, render_scene, scene_dict


@pytest.fixture(scope="module")
def cell(tmp_path_factory, workspace, empty_table):
    """A folder with scene.toml, calibration.json + camera.yaml, frames and a reference."""
    cam, cmm2camera, renderer = workspace
    root = tmp_path_factory.mktemp("cell")
    (root / "scene.toml").write_text(tomli_w.dumps(scene_dict()))
    write_calibration(Calibration(cmm2camera, cam, "paper", 0.5, 0.1), root / "calibration.json")
    cv2.imwrite(str(root / "empty.png"), empty_table)
    scene = make_scene(folder=root)
    frames = root / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "0001.png"), render_scene(renderer, scene, seed=11))
    moved = RigidTransform.from_euler_xyz_deg((0, 0, 18.0), (253.0, 296.0, 10.0))
    box = Body("intruder", trimesh.creation.box((40.0, 40.0, 60.0)),
               RigidTransform.from_euler_xyz_deg((0, 0, 0), (340.0, 170.0, 30.0)))
    cv2.imwrite(str(frames / "0002.png"),
                render_scene(renderer, scene, {"fixture-plate": moved}, extra=[box], seed=12))
    return root


def _lines(text):
    return [json.loads(line) for line in text.strip().splitlines()]


def test_track_nominal_scene_exits_0(cell, capsys, monkeypatch):
    monkeypatch.chdir(cell)
    code = run(["-q", "track", "--json", "scene.toml", "--calibration", "calibration.json",
                "--images", "frames/0001.png", "--reference", "empty.png"])
    out = _lines(capsys.readouterr().out)
    assert code == 0
    first, summary = out
    assert first["image"] == "frames/0001.png"
    assert [o["name"] for o in first["objects"]] == ["fixture-plate", "vise"]
    plate = first["objects"][0]
    assert plate["detected"] is True
    assert set(plate) == {"name", "detected", "translation_mm", "euler_xyz_deg",
                          "deviation_mm", "deviation_deg"}
    np.testing.assert_allclose(plate["translation_mm"], [250.0, 300.0, 10.0], atol=0.5)
    np.testing.assert_allclose(plate["euler_xyz_deg"], [0.0, 0.0, 15.0], atol=0.2)
    assert plate["deviation_mm"] < 0.5
    assert first["unknown"] == []
    assert summary == {"summary": True, "images": 1, "detected": 2, "missing": 0,
                       "deviating": 0, "unknown": 0, "max_deviation_mm": 2.0,
                       "unknown_checked": True, "ok": True}


def test_track_folder_with_moved_fixture_and_intruder_exits_1(cell, capsys, monkeypatch,
                                                              tmp_path):
    monkeypatch.chdir(cell)
    out_file = tmp_path / "track.jsonl"
    code = run(["-q", "track", "--json", "scene.toml", "--calibration", "calibration.json",
                "--images", "frames", "--reference", "empty.png", "--out", str(out_file)])
    text = capsys.readouterr().out
    assert code == 1
    assert out_file.read_text() == text
    first, second, summary = _lines(text)
    assert [first["image"], second["image"]] == ["frames/0001.png", "frames/0002.png"]
    plate = second["objects"][0]
    # moved by (3, -4) mm and turned by 3 degrees: its corners moved up to 8.4 mm
    nominal = RigidTransform.from_euler_xyz_deg((0, 0, 15.0), (250.0, 300.0, 10.0))
    moved = RigidTransform.from_euler_xyz_deg((0, 0, 18.0), (253.0, 296.0, 10.0))
    corners = np.array([[x, y, z] for x in (-60, 60) for y in (-40, 40) for z in (-10, 10)])
    expected = np.linalg.norm(moved.apply(corners) - nominal.apply(corners), axis=1).max()
    assert plate["deviation_mm"] == pytest.approx(expected, abs=0.3)
    assert expected > 7.0
    assert plate["deviation_deg"] == pytest.approx(3.0, abs=0.2)
    (unknown,) = second["unknown"]
    lo, hi = np.array(unknown["aabb_mm"])
    assert np.all(lo <= [320.0, 150.0, 0.0]) and np.all(hi >= [360.0, 190.0, 60.0])
    assert hi[2] == pytest.approx(300.0)
    assert summary["images"] == 2 and summary["deviating"] == 1 and summary["unknown"] == 1
    assert summary["ok"] is False


def test_track_without_reference_skips_unknown_and_accepts_trailing_files(cell, capsys,
                                                                          monkeypatch):
    monkeypatch.chdir(cell)
    code = run(["track", "scene.toml", "--calibration", "calibration.json",
                "--images", "frames/0001.png", "frames/0001.png", "--json"])
    cap = capsys.readouterr()
    assert code == 0
    assert "no --reference image: unknown objects are not looked for" in cap.err
    lines = _lines(cap.out)
    assert len(lines) == 3 and lines[-1]["unknown_checked"] is False


@pytest.mark.parametrize("args,message", [
    (["--images", "frames/nope.png"],
     "error: frames/nope.png: --images: file not found (expected an image file or a folder"),
    (["--images", "frames/0001.png", "--reference", "scene.toml"],
     "error: scene.toml: --reference: not a readable image (expected an 8- or 16-bit"),
    (["--images", "scene.toml"],
     "error: scene.toml: not a readable image"),
])
def test_track_bad_input_exits_2(cell, capsys, monkeypatch, args, message):
    monkeypatch.chdir(cell)
    code = run(["-q", "track", "--json", "scene.toml", "--calibration", "calibration.json", *args])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith(message), err
    assert err.count("\n") == 1  # one line, no traceback


def test_track_wrong_image_size_and_missing_calibration_exit_2(cell, capsys, monkeypatch,
                                                               tmp_path):
    monkeypatch.chdir(cell)
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((480, 640), np.uint8))
    code = run(["track", "scene.toml", "--calibration", "calibration.json", "--images",
                str(small)])
    assert code == 2
    assert "image is 640x480 (expected 1280x1024 like the camera)" in capsys.readouterr().err
    code = run(["track", "scene.toml", "--calibration", "missing.json", "--images", "frames"])
    assert code == 2
    assert "missing.json: file not found" in capsys.readouterr().err


@pytest.mark.parametrize("change,message", [
    ({"id": 7}, "object[1].marker.id: marker 7 (DICT_APRILTAG_36h11) is also on 'fixture-plate' "
                "(expected one object per marker)"),
    ({"id": 600}, "object[1].marker.id: marker id 600 is not in DICT_APRILTAG_36h11 "
                  "(expected an id from 0 to 586)"),
])
def test_track_rejects_bad_marker_ids(cell, capsys, tmp_path, change, message):
    data = scene_dict()
    data["object"][1]["marker"].update(change)
    scene = tmp_path / "scene.toml"
    scene.write_text(tomli_w.dumps(data))
    code = run(["-q", "track", "--json", str(scene), "--calibration",
                str(cell / "calibration.json"), "--images", str(cell / "frames" / "0001.png")])
    assert code == 2
    assert capsys.readouterr().err == f"error: {scene}: {message}\n"


def test_track_reads_16_bit_and_colour_frames_like_8_bit(cell, capsys, tmp_path):
    grey = cv2.imread(str(cell / "frames" / "0001.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(tmp_path / "a16.png"), grey.astype(np.uint16) * 257)
    cv2.imwrite(str(tmp_path / "bgr.png"), cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR))
    code = run(["-q", "track", "--json", str(cell / "scene.toml"), "--calibration",
                str(cell / "calibration.json"), "--images", str(tmp_path / "a16.png"),
                str(tmp_path / "bgr.png"), "--reference", str(cell / "empty.png")])
    a, b, summary = _lines(capsys.readouterr().out)
    assert code == 0
    assert a["objects"] == b["objects"]
    assert summary["detected"] == 4 and summary["unknown"] == 0


def test_track_rerun_records_each_image_with_its_findings(cell, capsys, monkeypatch, tmp_path,
                                                          check_recording):
    monkeypatch.chdir(cell)
    rrd = tmp_path / "track.rrd"
    code = run(["-q", "track", "scene.toml", "--calibration", "calibration.json",
                "--images", "frames", "--reference", "empty.png", "--rerun", str(rrd)])
    capsys.readouterr()
    assert code == 1
    rec = check_recording(rrd, "track")
    for path in ("/world/table", "/world/objects/fixture-plate", "/world/camera",
                 "/world/camera/image", "/world/camera/image/markers",
                 "/world/camera/image/unknown", "/events"):
        assert rec.has(path), path
    assert "frame" in rec.timelines
    warns = [text for entity, level, text in rec.texts if entity == "/events" and level == "WARN"]
    # the second image: the intruder is an unknown region (the first image has none)
    assert len(warns) == 1 and warns[0].startswith("frames/0002.png: unknown object in the box")
    infos = [text for entity, level, text in rec.texts if level == "INFO"]
    assert any(t.startswith("frames/0002.png: fixture-plate: ") for t in infos)
