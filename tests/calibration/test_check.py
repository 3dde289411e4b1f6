"""``cmmvision check``: pose change judged against its uncertainty, items, report, JUnit."""

from __future__ import annotations

import json
import re
import shutil
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from cmmvision import __version__
from cmmvision.cli import run
from cmmvision.sim.sessions import simulate_session


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("check_cli")
    simulate_session("paper", root / "a", seed=5, groups=2, positions=6)
    simulate_session("paper", root / "b", seed=6, groups=1, positions=7)
    assert run(["-q", "calibrate", str(root / "a"), "--out", str(root / "cal.json")]) == 0
    return root


def _check(sessions, *args):
    return run(["-q", "check", str(sessions / "b"), "--calibration", str(sessions / "cal.json"),
                *map(str, args)])


def _moved(sessions, tmp_path, d_t=(0.0, 0.0, 0.0), d_gamma=0.0):
    data = json.loads((sessions / "cal.json").read_text())
    data["cmm_to_camera"].pop("rotation")
    data["cmm_to_camera"]["translation_mm"] = list(
        np.add(data["cmm_to_camera"]["translation_mm"], d_t))
    data["cmm_to_camera"]["euler_xyz_rad"][2] += d_gamma
    data["camera"] = str((sessions / "a" / "camera.yaml").resolve())
    p = tmp_path / "moved.json"
    p.write_text(json.dumps(data))
    return p


def test_check_unmoved_camera_passes_however_tight_the_pose_limit(sessions, tmp_path, capsys):
    # The apparent change of an unmoved camera is noise: not significant, so it never
    # fails; a limit tighter than the check can resolve is a WARN (exit 0), not a FAIL.
    out = tmp_path / "r.json"
    assert _check(sessions, "--max-pose-change-mm", "0.0001", "--out", out) == 0
    rep = json.loads(out.read_text())
    item = next(i for i in rep["checks"] if i["name"] == "pose change")
    assert rep["significant"] is False and rep["mahalanobis"] < rep["mahalanobis_limit"]
    assert rep["pose_change_mm"] > 0.0001  # beyond the limit, as the old check failed it
    assert item["status"] == "WARN" and rep["status"] == "WARN" and rep["passed"] is True
    assert "not significant (m = " in item["detail"]
    assert "the check cannot resolve the limit 0.0001 mm" in item["detail"]
    assert "warning: pose change " in capsys.readouterr().err
    # a limit the check resolves: a plain PASS
    assert _check(sessions, "--max-pose-change-mm", "0.05", "--out", out) == 0
    rep = json.loads(out.read_text())
    assert rep["status"] == "PASS" and 3 * rep["pose_change_u_mm"] < 0.05
    assert rep["mahalanobis_limit"] == pytest.approx(4.4791, abs=1e-3)  # chi2(6) at 3 sigma


def test_check_moved_camera_is_significant_and_fails(sessions, tmp_path, capsys):
    moved = _moved(sessions, tmp_path, d_t=(0.3, 0.0, 0.0))
    code = run(["check", str(sessions / "b"), "--calibration", str(moved),
                "--max-pose-change-mm", "0.2", "--json"])
    rep = json.loads(capsys.readouterr().out)
    assert code == 1 and rep["status"] == "FAIL" and rep["significant"] is True
    item = next(i for i in rep["checks"] if i["name"] == "pose change")
    assert item["status"] == "FAIL" and item["value"] == pytest.approx(0.3, abs=0.02)
    assert re.search(r"significant \(m = [\d.]+ > 4\.48 at k = 3\), exceeds 0\.2 mm",
                     item["detail"])
    # the same change within a wider limit: significant, yet a pass
    assert run(["-q", "check", str(sessions / "b"), "--calibration", str(moved),
                "--max-pose-change-mm", "0.5", "--max-reprojection-px", "50"]) == 0
    assert "significant (m = " in capsys.readouterr().out


def test_check_rotation_and_image_residual_limits(sessions, tmp_path, capsys):
    moved = _moved(sessions, tmp_path, d_gamma=np.deg2rad(0.02))
    code = run(["check", str(sessions / "b"), "--calibration", str(moved),
                "--max-rotation-deg", "0.01", "--max-image-residual-px", "0.05", "--json"])
    rep = json.loads(capsys.readouterr().out)
    assert code == 1
    items = {i["name"]: i for i in rep["checks"]}
    assert items["rotation"]["status"] == "FAIL"
    assert items["rotation"]["value"] == pytest.approx(0.02, rel=0.05)
    assert items["image residual"]["status"] == "FAIL"
    assert re.search(r"exceeds 0\.05 px: images/g00_p0\d\.png \(line \d, [\d.]+ px\)",
                     items["image residual"]["detail"])


def test_check_camera_that_sees_no_sphere_fails_with_report_and_junit(sessions, tmp_path,
                                                                      capsys):
    s = shutil.copytree(sessions / "b", tmp_path / "blind")
    for p in (s / "images").glob("*.png"):
        p.write_bytes(b"\x89PNG broken")
    out, junit = tmp_path / "r.json", tmp_path / "junit.xml"
    code = run(["check", str(s), "--calibration", str(sessions / "cal.json"), "--out", str(out),
                "--junit", str(junit)])
    text = capsys.readouterr().out
    assert code == 1
    assert text.startswith("FAIL: 0 of 7 images usable, fewer than 6: the camera does not "
                           "see the sphere;")
    rep = json.loads(out.read_text())
    assert rep["status"] == "FAIL" and rep["usable"] == 0
    assert [o["error"] for o in rep["observations"]] == ["corrupt or unreadable image"] * 7
    suite = ET.parse(junit).getroot().find("testsuite")
    assert suite is not None and int(suite.get("failures")) >= 2
    names = [c.get("name") for c in suite.iter("testcase")]
    assert names[0] == "usable images" and "pose change" in names
    fail = suite.find("testcase[@name='usable images']/failure")
    assert fail is not None and fail.get("message").startswith("0 of 7 images usable")


def test_check_report_has_time_version_inputs_and_junit_cases(sessions, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[limits]\nmax_reprojection_um = 2.0\nmax_pose_change_mm = 0.5\n"
                   "[warn]\nmax_reprojection_um = 0.001\n")
    out, junit = tmp_path / "r.json", tmp_path / "j.xml"
    assert _check(sessions, "--config", cfg, "--out", out, "--junit", junit) == 0
    rep = json.loads(out.read_text())
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00", rep["created_utc"])
    assert rep["software"] == {"name": "cmmvision", "version": __version__}
    assert rep["inputs"] == {"session": str((sessions / "b").resolve()),
                             "calibration": str((sessions / "cal.json").resolve()),
                             "config": str(cfg.resolve())}
    assert rep["status"] == "WARN" and rep["warn"] == {"max_reprojection_um": 0.001}
    assert rep["verdict"].startswith("WARN: F_RT ") and "beyond the warn level 0.001 um" in \
        rep["verdict"]
    root = ET.parse(junit).getroot()
    suite = root.find("testsuite")
    assert suite is not None and suite.get("failures") == "0"
    assert suite.get("timestamp") == rep["created_utc"]
    cases = {c.get("name"): c for c in suite.iter("testcase")}
    assert set(cases) == {"usable images", "F_RT", "pose change"}
    assert cases["F_RT"].findtext("system-out").startswith("WARN: F_RT ")
    props = {p.get("name"): p.get("value") for p in suite.iter("property")}
    assert props["software.version"] == __version__ and props["status"] == "WARN"


def test_check_config_errors_are_exit_2(sessions, tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[limits]\nmax_pose_change_mm = 0.5\n[warn]\nmax_pose_change_mm = 0.8\n")
    assert _check(sessions, "--config", cfg) == 2
    assert "c.toml: warn.max_pose_change_mm: warn level 0.8 is beyond the limit 0.5" in \
        capsys.readouterr().err
    cfg.write_text("[limits]\nmin_usable_images = 4\n")
    assert _check(sessions, "--config", cfg) == 2
    assert "limits.min_usable_images: not an integer >= 6: 4" in capsys.readouterr().err
    assert _check(sessions, "--junit", tmp_path / "plain" / "x.xml",
                  "--out", tmp_path) == 2
    assert "cannot write: is a folder" in capsys.readouterr().err
