"""The built-in demo end to end (the --quick variant), through the CLI.

One run (module fixture) is checked for: exactly the clamp move refused, with
the reason naming the unknown obstacle; no collision at the virtual CMM; the
fixture found where it truly is; a calibration close to the true pose; and a
recording whose read-back holds the cell, the probe, the camera frames, the
calibration images, the clearance series and events with the refusal.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cmmvision.calibration.result import load_calibration
from cmmvision.cli import run
from cmmvision.collision.world import World
from cmmvision.demo import (
    CLAMP_MOVE_LINE,
    PROGRAM_FILE,
    demo_cell,
    pose_error,
)
from cmmvision.frames import RigidTransform


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("demo") / "out"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = run(["demo", "--quick", "--out", str(out), "--json", "--quiet"])
    lines = buf.getvalue().splitlines()
    assert len(lines) == 1, lines
    return code, json.loads(lines[0]), out


def test_demo_program_line_is_the_clamp_descent() -> None:
    # the constant the demo and this test rely on names the descent beside the plate
    line = PROGRAM_FILE.read_text(encoding="utf-8").splitlines()[CLAMP_MOVE_LINE - 1]
    assert line == "GoTo(X(175), Y(520), Z(8))"


def test_demo_refuses_exactly_the_clamp_move(demo_run: tuple[int, dict[str, Any], Path]) -> None:
    code, summary, _ = demo_run
    assert code == 0
    assert summary["ok"] is True
    refused = summary["moves_refused"]
    assert len(refused) == 1
    move = refused[0]
    assert move["line"] == CLAMP_MOVE_LINE
    assert move["command"].endswith("GoTo(X(175), Y(520), Z(8))")
    assert move["code"] == 8001
    assert "unknown-1" in move["reason"]
    assert summary["cmm_collisions"] == 0
    assert summary["stopped_at"].startswith(f"line {CLAMP_MOVE_LINE} ")
    # every move before it was checked and let through
    assert summary["moves_checked"] >= 15
    assert summary["min_clearance_mm"] is not None and summary["min_clearance_mm"] > 0.5


def test_demo_guard_log_has_one_refusal(demo_run: tuple[int, dict[str, Any], Path]) -> None:
    _, summary, out = demo_run
    records = [json.loads(x) for x in (out / "guard-log.jsonl").read_text().splitlines()]
    refused = [r for r in records if not r["allowed"]]
    assert len(refused) == 1
    assert refused[0]["object"] == "unknown-1" and refused[0]["status"] == "collision"
    assert {r["status"] for r in records if r["allowed"]} <= {"clear", "warn"}
    # the summary's closest move (the guard's own statistic) is the log's closest
    # allowed move that does not probe
    passed = [r for r in records if r["allowed"] and r.get("min_clearance_mm") is not None
              and "PtMeas" not in r["command"]]
    best = min(passed, key=lambda r: r["min_clearance_mm"])
    assert summary["min_clearance_mm"] == best["min_clearance_mm"]
    assert summary["min_clearance_command"] == best["command"]


def test_demo_finds_the_fixture_and_the_clamp(demo_run: tuple[int, dict[str, Any], Path]) -> None:
    _, summary, _ = demo_run
    f = summary["fixture"]
    assert f["name"] == "fixture-plate"
    # the farthest point of the plate moved 11.72 mm (its origin 7.21 mm): one definition
    assert f["true_deviation_mm"] == pytest.approx(11.72, abs=0.01)
    assert f["error_mm"] < 0.5
    assert abs(f["found_deviation_deg"] - f["true_deviation_deg"]) < 0.3
    unknown = summary["unknown_obstacles"]
    assert [u["name"] for u in unknown] == ["unknown-1"]
    lo, hi = unknown[0]["aabb_mm"]
    # the box holds the extra clamp (x 110..200, y 507.5..532.5, z 0..60)
    assert lo[0] <= 110 and hi[0] >= 200 and lo[1] <= 507.5 and hi[1] >= 532.5
    assert lo[2] <= 0.0 and hi[2] >= 60.0
    # its volume holds the clamp's own (90 x 25 x 60 mm at most: 0.135 l)
    u = unknown[0]
    assert 0.135 < u["volume_l"] < (hi[0] - lo[0]) * (hi[1] - lo[1]) * (hi[2] - lo[2]) * 1e-6
    assert u["cameras"] == 1  # the first camera tracks


def test_demo_reports_the_margins(demo_run: tuple[int, dict[str, Any], Path]) -> None:
    _, summary, _ = demo_run
    margins = summary["margins_mm"]
    if not hasattr(World, "margins"):  # a world without uncertainty margins
        assert margins is None
        return
    # the objects the cameras placed carry k sigma of their pose uncertainty; the
    # scene's own objects none
    assert margins is not None and margins.get("fixture-plate", 0.0) > 0.0
    assert all(v > 0.0 for v in margins.values())
    assert not {"bracket", "clamp", "pin"} & set(margins)


def test_demo_calibration_quality(demo_run: tuple[int, dict[str, Any], Path]) -> None:
    _, summary, out = demo_run
    c = summary["calibration"]
    assert c["usable"] == c["images"] == 16
    assert 0 < c["f_rt_um"] < 0.5
    assert c["rotation_error_deg"] < 0.01 and c["translation_error_mm"] < 0.2
    # calibration.json holds the calibrated pose, close to the true one
    cal = load_calibration(out / "calibration.json")
    rot, trans = pose_error(cal.cmm2camera, demo_cell().cmm2camera)
    assert rot == pytest.approx(c["rotation_error_deg"], abs=1e-4)
    assert trans == pytest.approx(c["translation_error_mm"], abs=1e-3)


def test_demo_calibrates_two_cameras_from_one_session(
        demo_run: tuple[int, dict[str, Any], Path]) -> None:
    _, summary, out = demo_run
    cams = summary["calibration"]["cameras"]
    assert [k["name"] for k in cams] == ["front", "right"]
    assert [k["file"] for k in cams] == ["calibration.json", "calibration_right.json"]
    truth = {name: pose for name, _, pose in demo_cell().cameras}
    # the same sphere positions: one CMM point per position in both cameras' rows
    rows = (out / "calibration-session" / "spheres.csv").read_text().splitlines()
    for k in cams:
        assert k["usable"] == k["images"] == 16
        assert k["rotation_error_deg"] < 0.01 and k["translation_error_mm"] < 0.2
        cal = load_calibration(out / k["file"])
        assert cal.camera_name == k["name"]
        rot, trans = pose_error(cal.cmm2camera, truth[k["name"]])
        assert trans == pytest.approx(k["translation_error_mm"], abs=1e-3)
        assert [r["to" if r["from"] == k["name"] else "from"] for r in cal.relative_poses] \
            == [n for n in truth if n != k["name"]]
    points: dict[str, list[str]] = {"front": [], "right": []}
    for r in rows[1:]:
        cells = r.split(",")
        points[cells[2]].append(",".join(cells[3:]))
    assert len(points["front"]) == 16 and points["front"] == points["right"]
    # the calibrated baseline against the true distance between the camera centres
    (rel,) = summary["calibration"]["relative_poses"]
    centres = [truth[n].inverse().translation for n in ("front", "right")]
    assert (rel["from"], rel["to"]) == ("front", "right")
    assert rel["baseline_mm"] == pytest.approx(float(np.linalg.norm(centres[0] - centres[1])),
                                               abs=0.2)


def test_demo_recording_contents(demo_run: tuple[int, dict[str, Any], Path],
                                 check_recording: Any) -> None:
    _, summary, out = demo_run
    rrd = out / "demo.rrd"
    assert summary["recording"] == str(rrd)
    # the demo's blueprint is in the file; guard, monitor and calibration share one scheme
    rec = check_recording(rrd, "demo")
    for entity in ("world/objects/fixture-plate", "world/objects/bracket",
                   "world/objects/clamp", "world/table", "world/machine",
                   "world/unknown/unknown-1", "world/probe", "world/probe/tip",
                   "world/truth/clamp-extra", "world/camera", "world/camera/image",
                   "world/camera/image/markers", "world/camera/image/unknown",
                   "world/moves", "world/envelope", "calibration/image",
                   "metrics/clearance_mm/move", "metrics/clearance_mm/now",
                   "metrics/calibration/f_rt_um", "events/refused", "summary"):
        assert rec.has(entity), entity
    assert {"cmm_time", "frame", "image"} <= rec.timelines
    events = [t for e, _, t in rec.texts if e == "/events"]
    refusals = [t for e, _, t in rec.texts if e == "/events/refused"]
    assert len(refusals) == 1 and "GoTo" in refusals[0] and "unknown-1" in refusals[0]
    assert any(t.startswith("unknown obstacle unknown-1 added") for t in events)
    assert any(t.startswith("fixture-plate at (356.0, 496.0, 0.0) mm") for t in events)
    assert min(rec.scalars["/metrics/clearance_mm/move"]) > 0.5
    assert rec.scalars["/metrics/clearance_mm/refused"] == [0.0]
    assert '"ok": true' in rec.documents["/summary"]
    assert json.loads(rec.values["/summary:summary_json"])["ok"] is True
    # the monitor, told the commanded moves by the guard, never judged a position a stop
    # (status level 2): no false alarms on the fast moves far from anything
    levels = rec.scalars["/metrics/status_level"]
    assert levels and 2.0 not in levels


def test_demo_replay_summary_of_the_recording(demo_run: tuple[int, dict[str, Any], Path],
                                              capsys: pytest.CaptureFixture[str]) -> None:
    _, summary, out = demo_run
    capsys.readouterr()
    assert run(["replay", str(out / "demo.rrd"), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert len(got["refused"]) == 1 and "unknown-1" in got["refused"][0]
    assert got["min_clearance_mm"] == pytest.approx(summary["min_clearance_mm"], abs=1e-3)
    assert got["calibration"]["f_rt_um"] == summary["calibration"]["f_rt_um"]
    assert got["camera_frames"] is True
    assert got["demo"]["moves_refused"][0]["line"] == CLAMP_MOVE_LINE


def test_demo_cell_differs_from_the_cad_scene() -> None:
    cell = demo_cell()
    cad = {o.name for o in cell.scene.objects}
    true = {o.name for o in cell.true_scene.objects}
    assert true - cad == {"clamp-extra"}
    nominal = cell.scene.object("fixture-plate").pose
    moved = cell.true_scene.object("fixture-plate").pose
    assert moved.translation[:2] - nominal.translation[:2] == pytest.approx([6.0, -4.0])
    rot, _ = pose_error(moved, nominal)
    assert rot == pytest.approx(1.5, abs=1e-9)


def test_pose_error_of_a_known_offset() -> None:
    truth = RigidTransform.from_euler_xyz_deg((10.0, -5.0, 30.0), (1.0, 2.0, 3.0))
    est = RigidTransform.from_euler_xyz_deg((0.0, 0.0, 0.2), (0.0, 0.0, 0.0)) @ truth
    rot, trans = pose_error(est, truth)
    assert rot == pytest.approx(0.2, abs=1e-9)
    assert trans == pytest.approx(0.0, abs=1e-9)  # a turn about the camera centre
    shifted = RigidTransform(truth.rotation, truth.translation + truth.rotation @ [3.0, 4.0, 0.0])
    rot, trans = pose_error(shifted, truth)
    assert rot == pytest.approx(0.0, abs=1e-6) and trans == pytest.approx(5.0)


def test_demo_out_must_be_a_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    assert run(["demo", "--out", str(f)]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_every_command_has_complete_help(capsys: pytest.CaptureFixture[str]) -> None:
    from cmmvision.cli import COMMANDS

    assert run(["--help"]) == 0
    top = capsys.readouterr().out
    assert "Examples (from the repository root):" in top and "cmmvision demo" in top
    for name in COMMANDS:
        assert run([name, "--help"]) == 0, name
        text = capsys.readouterr().out
        assert text.startswith(f"Usage: cmmvision {name} "), name
        summary = text.split("\n\n")[1].strip()
        assert len(summary) > 20, (name, summary)
    for name in ("demo", "replay"):
        assert run([name, "--help"]) == 0
        assert "Examples:" in capsys.readouterr().out
