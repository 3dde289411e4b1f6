"""The ``monitor`` command end to end: a replay writes an .rrd that ``rerun rrd verify``
accepts and that reads back with the expected entities, timelines and events."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from cmmvision.calibration.result import Calibration, write_calibration
from cmmvision.cli import run
from cmmvision.monitor.sources import write_position_log

from .monitor_cells import render, straight, tracked_scene

RERUN = Path(sys.executable).parent / "rerun"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """scene.toml, calibration.json, 3 frames at 10 fps, 1 s of positions at 200 Hz."""
    from cmmvision.sim.workspace import WorkspaceRenderer, paper_workspace_camera

    folder = tmp_path_factory.mktemp("cell")
    scene = tracked_scene(folder)
    cam, cmm2camera = paper_workspace_camera()
    write_calibration(Calibration(cmm2camera, cam, "paper", None, 0.1),
                      folder / "calibration.json")
    renderer = WorkspaceRenderer(cam, cmm2camera)
    (folder / "frames").mkdir()
    first = render(renderer, scene, seed=1)
    cv2.imwrite(str(folder / "frames" / "0000.png"), first)
    cv2.imwrite(str(folder / "frames" / "0001.png"), render(renderer, scene, seed=2))
    cv2.imwrite(str(folder / "frames" / "0002.png"), first)
    cv2.imwrite(str(folder / "empty.png"),
                renderer.render([], [], rng=np.random.default_rng(99)).image)
    # straight down onto the riser's top (z = 40) at 100 mm/s: the tip gets there at 0.78 s
    write_position_log(folder / "pos.csv", straight((150.0, 450.0, 120.0), (0.0, 0.0, -100.0),
                                                    200))
    return folder


def _args(folder: Path, *more: str) -> list[str]:
    return ["monitor", "--scene", str(folder / "scene.toml"),
            "--calibration", str(folder / "calibration.json"),
            "--camera", str(folder / "frames"), "--fps", "10",
            "--reference", str(folder / "empty.png"),
            "--positions", str(folder / "pos.csv"), *more]


def test_monitor_replay_writes_a_verified_rrd_with_entities_and_events(recorded, tmp_path,
                                                                        capsys, check_recording):
    rrd = tmp_path / "monitor.rrd"
    code = run(_args(recorded, "--rerun", str(rrd), "--json"))
    out = capsys.readouterr().out.strip().splitlines()
    assert code == 1  # the probe is driven into the riser
    summary = json.loads(out[-1])
    assert summary["summary"] is True and summary["ok"] is False
    assert summary["positions"] == 200 and summary["frames"] == 3
    assert summary["statuses"]["stop"] > 0 and summary["statuses"]["blind"] > 0
    assert summary["min_clearance_mm"] == 0.0
    changes = [json.loads(x) for x in out[:-1]]
    assert all(c["event"] == "status" for c in changes)
    first_stop = next(c for c in changes if c["status"] == "stop")
    # stop while still clear of it: 100 mm/s needs 15 mm to stop (500 mm/s^2, 50 ms)
    assert first_stop["object"] == "riser" and first_stop["probe_part"] == "tip"
    assert first_stop["braking_mm"] == pytest.approx(15.0)
    assert 13.0 < first_stop["clearance_mm"] <= 15.5

    if RERUN.exists():
        res = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True,
                             text=True, timeout=120)
        assert res.returncode == 0, res.stderr
    # the default blueprint is stored beside the data; only documented paths
    rec = check_recording(rrd, "monitor")
    assert {"cmm_time", "frame"} <= rec.timelines
    for entity in ("world/camera", "world/camera/image", "world/camera/image/markers",
                   "world/camera/image/unknown", "world/table",
                   "world/objects/fixture-plate", "world/objects/riser",
                   "world/probe", "world/probe/tip", "world/envelope",
                   "metrics/clearance_mm/now", "metrics/clearance_mm/envelope",
                   "metrics/speed_mm_s", "metrics/braking_mm", "events"):
        assert rec.has(entity), entity
    assert rec.entities["/world/camera/image"] == 3  # the pinhole and frames 0 and 2 as JPEG
    now = rec.scalars["/metrics/clearance_mm/now"]
    assert len(now) >= 200
    assert now[0] == pytest.approx(120.0 - 2.0 - 40.0) and min(now) == 0.0
    texts = [t for _, _, t in rec.texts]
    levels = {t: lv for _, lv, t in rec.texts}
    assert texts[0] == "monitor blind: no camera frame yet; no CMM position yet"
    assert any(t.startswith("fixture-plate at (250.") for t in texts)
    assert "monitor live: camera and positions fresh" in texts
    blind = [t for t in texts if t.startswith("monitor blind: no camera frame for")]
    assert blind and levels[blind[0]] == "WARN"
    stop = [t for t in texts if "warn -> stop: cannot stop in time: tip comes within stop_mm "
            "0.5 of riser" in t]
    assert stop and levels[stop[0]] == "ERROR"


def test_monitor_json_lines_per_position(recorded, capsys):
    code = run(_args(recorded, "--json", "--each-position", "--duration", "0.2"))
    out = capsys.readouterr().out.strip().splitlines()
    assert code == 0
    rows = [json.loads(x) for x in out[:-1]]
    assert len(rows) >= 41 and all("event" not in r for r in rows)
    assert rows[0]["tip_mm"] == [150.0, 450.0, 120.0] and rows[0]["status"] == "blind"
    assert rows[-1]["status"] == "clear" and rows[-1]["speed_mm_s"] == pytest.approx(100.0)
    assert json.loads(out[-1])["ok"] is True


def test_monitor_text_lines_by_default(recorded, capsys, tmp_path):
    report = tmp_path / "monitor.jsonl"
    code = run(_args(recorded, "--duration", "0.2", "-q", "--out", str(report)))
    out = capsys.readouterr().out.strip().splitlines()
    assert code == 0
    rows = [json.loads(x) for x in report.read_text().splitlines()]  # --out: JSON lines
    assert len(rows) == len(out) and rows[-1]["summary"] is True and rows[-1]["ok"] is True
    assert rows[0]["event"] == "status" and rows[0]["status"] == "blind"
    assert run(_args(recorded, "--duration", "0.2", "-q", "--json")) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[:-1] == report.read_text().splitlines()[:-1]  # the summary holds timings
    assert json.loads(printed[-1])["statuses"] == rows[-1]["statuses"]
    assert out[0].startswith("t 0.000 s  blind  tip (150.00, 450.00, 120.00) mm")
    assert "blind: no camera frame yet" in out[0]
    assert out[-1].startswith("41 positions, ") and out[-1].endswith(" mm")
    assert not any(line.startswith("{") for line in out)


@pytest.mark.parametrize("drop, add, message", [
    (("--positions",), (), "give exactly one position source"),
    ((), ("--cmm", "localhost:99999"), "give exactly one position source"),
    ((), ("--frame-timeout", "0"), "--frame-timeout"),
])
def test_monitor_bad_options_exit_2(recorded, capsys, drop, add, message):
    args = _args(recorded, *add)
    for opt in drop:
        i = args.index(opt)
        del args[i:i + 2]
    assert run(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err


def test_monitor_bad_position_log_names_the_line(recorded, tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,x,y,z\n0,1,2,3\n0.1,1,two,3\n")
    args = _args(recorded)
    args[args.index("--positions") + 1] = str(bad)
    assert run(args) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "line 3, y" in err


def test_monitor_missing_camera_folder(recorded, tmp_path, capsys):
    args = _args(recorded)
    args[args.index("--camera") + 1] = str(tmp_path / "nowhere")
    assert run(args) == 2
    assert "no such camera" in capsys.readouterr().err


def test_monitor_with_the_simulated_camera(recorded, tmp_path, capsys):
    # a standing machine: the simulator renders one frame (cached) and the empty table;
    # the simulated camera never ends: the run ends with the positions
    pos = write_position_log(tmp_path / "stand.jsonl",
                             [(k / 200.0, (150.0, 450.0, 120.0)) for k in range(80)])
    args = _args(recorded, "--json", "--each-position")
    args[args.index("--camera") + 1] = "sim"
    args[args.index("--fps") + 1] = "20"
    args[args.index("--positions") + 1] = str(pos)
    i = args.index("--reference")
    del args[i:i + 2]
    assert run(args) == 0
    out = capsys.readouterr().out.strip().splitlines()
    summary = json.loads(out[-1])
    assert summary["frames"] == 8 and summary["positions"] == 80
    rows = [json.loads(x) for x in out[:-1]]
    assert rows[-1]["status"] == "clear" and rows[-1]["clearance_mm"] == pytest.approx(78.0)
