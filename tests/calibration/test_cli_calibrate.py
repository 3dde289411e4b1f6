from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from cmmvision.calibration.result import load_calibration
from cmmvision.cli import run
from cmmvision.sim.sessions import simulate_session

CHECKS = Path(__file__).resolve().parents[2] / "calibration" / "checks"


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("calgeo_cli")
    simulate_session("paper", root / "a", seed=5, groups=2, positions=6)
    simulate_session("paper", root / "b", seed=6, groups=1, positions=7)
    code = run(["-q", "calibrate", str(root / "a"), "--out", str(root / "out" / "cal.json")])
    assert code == 0
    return root


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_cli_calibrate_writes_json_and_prints_table(sessions, tmp_path, capsys):
    out = tmp_path / "c" / "calibration.json"
    code = run(["-q", "calibrate", str(sessions / "a"), "--out", str(out), "--method", "paper"])
    text = capsys.readouterr().out
    assert code == 0
    assert "g00_p00.png" in text and "F_RT" in text and "stability (2 groups)" in text
    data = json.loads(out.read_text())
    assert data["method"] == "paper" and len(data["observations"]) == 12
    cal = load_calibration(out)
    assert cal.camera_path == (sessions / "a" / "camera.yaml").resolve()


def test_cli_calibrate_json_output(sessions, tmp_path, capsys):
    code = run(["-q", "calibrate", str(sessions / "a"), "--out", str(tmp_path / "c.json"),
                "--json"])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    assert data["method"] == "cone" and data["reprojection_rms_px"] < 0.2


def test_cli_calibrate_rerun_recording(sessions, tmp_path, check_recording):
    rrd = tmp_path / "cal.rrd"
    code = run(["-q", "calibrate", str(sessions / "b"), "--out", str(tmp_path / "c.json"),
                "--rerun", str(rrd)])
    assert code == 0
    rec = check_recording(rrd, "calibrate")
    for ent in ("world/camera", "world/camera/image", "world/spheres", "world/residuals",
                "calibration/image", "calibration/image/edges", "calibration/image/ellipse",
                "calibration/image/ellipse_center", "calibration/image/center",
                "metrics/calibration/rms_px"):
        assert rec.has(ent), ent
    assert "image" in rec.timelines
    # the figures as values, what replay --summary reports
    from cmmvision.calibration.result import load_calibration
    from cmmvision.viz.replay import summarize_recording

    cal = load_calibration(tmp_path / "c.json")
    s = summarize_recording(rrd)
    assert s.calibration["rms_px"] == pytest.approx(cal.reprojection_rms_px)


def test_cli_bad_input_exit_2_with_file_and_row(sessions, tmp_path, capsys):
    s = _copy(sessions / "b", tmp_path / "s1")
    csv = (s / "spheres.csv").read_text().splitlines()
    csv[3] = csv[3].replace("images/g00_p02.png", "images/missing.png")
    (s / "spheres.csv").write_text("\n".join(csv) + "\n")
    assert run(["calibrate", str(s)]) == 2
    err = capsys.readouterr().err
    assert "spheres.csv: line 4: image not found: images/missing.png" in err

    s = _copy(sessions / "b", tmp_path / "s2")
    csv = (s / "spheres.csv").read_text().splitlines()
    parts = csv[2].split(",")
    parts[2] = "12.x"
    csv[2] = ",".join(parts)
    (s / "spheres.csv").write_text("\n".join(csv) + "\n")
    assert run(["calibrate", str(s)]) == 2
    assert "spheres.csv: line 3: x_mm is not a number" in capsys.readouterr().err

    s = _copy(sessions / "b", tmp_path / "s3")
    text = (s / "camera.yaml").read_text()
    start = text.index("camera_matrix")
    end = text.index("distortion_coefficients")
    (s / "camera.yaml").write_text(text[:start] + text[end:])
    assert run(["calibrate", str(s)]) == 2
    assert "camera.yaml: camera_matrix: missing key" in capsys.readouterr().err

    s = _copy(sessions / "b", tmp_path / "s4")
    for p in sorted((s / "images").glob("*.png"))[:2]:
        p.write_bytes(b"not an image")
    assert run(["calibrate", str(s)]) == 2
    err = capsys.readouterr().err
    assert "spheres.csv" in err and "only 5 usable observations" in err and "line 2" in err


def test_cli_corrupt_image_is_listed_and_rest_calibrated(sessions, tmp_path, capsys):
    s = _copy(sessions / "b", tmp_path / "s")
    (s / "images" / "g00_p01.png").write_bytes(b"\x89PNG broken")
    out = tmp_path / "c.json"
    assert run(["calibrate", str(s), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "line 3: images/g00_p01.png: corrupt or unreadable image" in err
    data = json.loads(out.read_text())
    bad = [o for o in data["observations"] if o["center_px"] is None]
    assert [o["image"] for o in bad] == ["images/g00_p01.png"]
    assert bad[0]["error"] == "corrupt or unreadable image"


def test_cli_check_passes_on_unmoved_camera(sessions, tmp_path, capsys):
    report = tmp_path / "r.json"
    code = run(["check", str(sessions / "b"), "--calibration", str(sessions / "out" / "cal.json"),
                "--config", str(CHECKS / "nightly.toml"), "--out", str(report)])
    out = capsys.readouterr().out.splitlines()
    assert code == 0, out
    assert len(out) == 1 and out[0].startswith("PASS: F_RT ")
    data = json.loads(report.read_text())
    assert data["passed"] is True and data["usable"] == 7
    assert data["pose_change_mm"] < 0.5 and data["reprojection_mean_um"] < 2.0


def test_cli_check_fails_on_moved_camera(sessions, tmp_path, capsys):
    cal_path = sessions / "out" / "cal.json"
    data = json.loads(cal_path.read_text())
    data["cmm_to_camera"].pop("rotation")
    data["cmm_to_camera"]["translation_mm"][0] += 1.0  # the camera moved 1 mm
    data["camera"] = str((sessions / "a" / "camera.yaml").resolve())
    moved = tmp_path / "moved.json"
    moved.write_text(json.dumps(data))
    code = run(["check", str(sessions / "b"), "--calibration", str(moved),
                "--max-pose-change-mm", "0.3", "--max-reprojection-um", "2", "--json"])
    out = capsys.readouterr().out.splitlines()
    assert code == 1
    assert len(out) == 1  # --json: the report and nothing else on stdout
    rep = json.loads(out[0])
    assert rep["verdict"].startswith("FAIL: F_RT ")
    assert rep["pose_change_mm"] == pytest.approx(1.0, abs=0.1)
    assert any("pose change" in f for f in rep["failures"])


def test_cli_check_old_json_out_still_writes_with_a_deprecation(sessions, tmp_path, capsys):
    report = tmp_path / "old.json"
    code = run(["check", str(sessions / "b"), "--calibration", str(sessions / "out" / "cal.json"),
                "--config", str(CHECKS / "nightly.toml"), "--json-out", str(report)])
    cap = capsys.readouterr()
    assert code == 0
    assert "warning: --json-out is deprecated; use --out" in cap.err
    assert json.loads(report.read_text())["passed"] is True
    code = run(["check", str(sessions / "b"), "--calibration", str(sessions / "out" / "cal.json"),
                "--out", str(tmp_path / "a.json"), "--json-out", str(report)])
    assert code == 2
    assert "--out: both --out and --json-out given" in capsys.readouterr().err


def test_cli_check_bad_config_is_exit_2(sessions, tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[limits]\nmax_pose_change_mm = -1\n")
    code = run(["check", str(sessions / "b"), "--calibration",
                str(sessions / "out" / "cal.json"), "--config", str(cfg)])
    assert code == 2
    assert "c.toml: limits.max_pose_change_mm: not a positive number" in capsys.readouterr().err
