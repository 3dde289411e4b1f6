from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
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


def test_cli_missing_image_is_a_bad_row_and_the_rest_calibrated(sessions, tmp_path, capsys):
    s = _copy(sessions / "b", tmp_path / "s1")
    csv = (s / "spheres.csv").read_text().splitlines()
    csv[3] = csv[3].replace("images/g00_p02.png", "images/missing.png")
    (s / "spheres.csv").write_text("\n".join(csv) + "\n")
    assert run(["-q", "calibrate", str(s)]) == 0
    err = capsys.readouterr().err
    assert f"warning: {s / 'spheres.csv'}: line 4: images/missing.png: image not found\n" in err
    data = json.loads((s / "calibration.json").read_text())
    assert data["status"] == "ok"
    bad = [o for o in data["observations"] if o["center_px"] is None]
    assert bad == [{"image": "images/missing.png", "group": 0, "center_px": None,
                    "ellipse": None, "edge_points": 0, "residual_px": None,
                    "error": "image not found", "line": 4, "cmm_mm": bad[0]["cmm_mm"]}]
    assert data["registration"]["good_rows"] == 6


def test_cli_too_few_usable_rows_writes_failed_file_and_recording(sessions, tmp_path, capsys):
    from cmmvision.viz.rerun_log import read_recording

    s = _copy(sessions / "b", tmp_path / "s4")
    images = sorted((s / "images").glob("*.png"))
    for p in images[:6]:  # six of seven unreadable: more than five failures, all listed
        p.write_bytes(b"not an image")
    out, rrd = tmp_path / "o" / "cal.json", tmp_path / "o" / "cal.rrd"
    assert run(["-q", "calibrate", str(s), "--out", str(out), "--rerun", str(rrd)]) == 1
    captured = capsys.readouterr()
    for line in range(2, 8):
        assert f"spheres.csv: line {line}: images/g00_p0{line - 2}.png: corrupt or " \
               "unreadable image" in captured.err
    assert captured.err.rstrip().endswith(
        "error: calibration failed: only 1 usable observation of 7; a calibration needs at "
        "least 6")
    assert f"wrote {out} (status failed)" in captured.out
    data = json.loads(out.read_text())
    assert data["status"] == "failed" and "cmm_to_camera" not in data
    assert data["error"] == "only 1 usable observation of 7; a calibration needs at least 6"
    assert [o.get("error") for o in data["observations"]] == \
        ["corrupt or unreadable image"] * 6 + [None]
    assert data["observations"][6]["center_px"] is not None
    rec = read_recording(rrd)
    assert rec.has("calibration/image") and rec.has("world/spheres")
    assert not rec.has("world/camera")
    # a failed calibration is not usable downstream
    from cmmvision.calibration.result import load_calibration
    from cmmvision.exceptions import InputError

    with pytest.raises(InputError, match="status: status is 'failed': only 1 usable"):
        load_calibration(out)


def test_cli_failed_json_output_exit_1(sessions, tmp_path, capsys):
    s = _copy(sessions / "b", tmp_path / "s5")
    for p in sorted((s / "images").glob("*.png"))[:2]:
        p.unlink()
    assert run(["-q", "calibrate", str(s), "--json"]) == 1
    captured = capsys.readouterr()
    data = json.loads(captured.out)
    assert data["status"] == "failed" and data["error"].startswith("only 5 usable")
    assert [o.get("error") for o in data["observations"][:2]] == ["image not found"] * 2


def test_cli_cut_last_line_is_an_outlier_with_warnings(tmp_path, capsys):
    # A spheres.csv cut inside its last number (what an interrupted copy leaves): the
    # row's z is wrong by ~400 mm.  With 6 rows the fit cannot afford to drop it under
    # the old rule (6 inliers needed); now it is flagged and both problems are warned.
    s = tmp_path / "cut"
    simulate_session("paper", s, seed=3, groups=1, positions=6)
    text = (s / "spheres.csv").read_text()
    (s / "spheres.csv").write_text(text[:-10])
    assert (s / "spheres.csv").read_text().endswith(",-4")
    out = tmp_path / "cal.json"
    assert run(["-q", "calibrate", str(s), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    pts = s / "spheres.csv"
    assert f"warning: {pts}: line 7: no line end at the end of the file (cut off while " \
           "being written?); its row is used as read" in captured.err
    assert f"warning: {pts}: line 7: images/g00_p05.png: outlier (residual " in captured.err
    assert "warning: the calibration: only 5 good rows carry the fit (at least 6 are " \
           "needed for a trustworthy calibration)" in captured.err
    assert "6/6 images used, 1 outlier(s)" in captured.out
    data = json.loads(out.read_text())
    assert data["outliers"] == ["images/g00_p05.png"]
    assert data["registration"]["good_rows"] == 5
    truth = json.loads((s / "truth.json").read_text())["cmm_to_camera"]
    assert np.allclose(data["cmm_to_camera"]["translation_mm"], truth["translation_mm"],
                       atol=0.05)
    assert data["reprojection_mean_um"] < 0.5
    assert len(data["warnings"]) == 3


def test_cli_duplicate_rows_are_warned_and_used_once(sessions, tmp_path, capsys):
    s = _copy(sessions / "b", tmp_path / "dup")
    lines = (s / "spheres.csv").read_text().splitlines()
    lines.insert(4, lines[2])  # line 5 repeats line 3
    (s / "spheres.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "cal.json"
    assert run(["-q", "calibrate", str(s), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"warning: {s / 'spheres.csv'}: line 5: an exact duplicate of line 3; the row " \
           "is used once" in err
    data = json.loads(out.read_text())
    assert data["observations"][3]["error"] == "exact duplicate of line 3 (used once)"
    assert data["registration"]["good_rows"] == 7 and data["registration"]["rows"] == 8


def test_cli_oversized_csv_field_is_exit_2(sessions, tmp_path, capsys):
    s = _copy(sessions / "b", tmp_path / "big")
    lines = (s / "spheres.csv").read_text().splitlines()
    lines[3] = '"' + "x" * 200_000 + '",0,1,2,3'
    (s / "spheres.csv").write_text("\n".join(lines) + "\n")
    assert run(["calibrate", str(s)]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1].startswith(
        f"error: {s / 'spheres.csv'}: line 4: not valid CSV: field larger than field limit")
    assert "Traceback" not in err


def test_cli_unwritable_output_is_exit_2(sessions, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("a file, not a folder")
    assert run(["-q", "calibrate", str(sessions / "b"), "--out",
                str(blocker / "sub" / "cal.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {blocker / 'sub' / 'cal.json'}: cannot write: ")
    assert len(err.strip().splitlines()) == 1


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
