"""The session folder reader/writer (docs/formats/session.md) and truth.json
(docs/formats/simulator.md)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from cmmvision.calibration.session import (
    load_session,
    load_truth,
    write_session,
)
from cmmvision.cli import run
from cmmvision.exceptions import InputError


def _hand_session(tmp_path, camera, n=6, groups=(0,)):
    """A session written by hand: tiny black PNGs, rows in the given groups."""
    (tmp_path / "images").mkdir()
    rows = []
    for g in groups:
        for i in range(n):
            name = f"images/g{g}_{i}.png"
            cv2.imwrite(str(tmp_path / name), np.zeros((4, 4), np.uint8))
            rows.append((name, g, (10.0 * i, -5.0 * g, 1.25)))
    write_session(tmp_path, camera, 25.0, rows)
    return tmp_path


def test_session_simulated_paper_reads_back(tmp_path, capsys):
    out = tmp_path / "s"
    code = run(["-q", "simulate", "session", "--preset", "paper", "--out", str(out),
                "--groups", "2", "--positions", "6", "--seed", "3"])
    assert code == 0
    assert capsys.readouterr().out.strip() == (
        f"{out}: 12 images in 2 groups (0 bad rows), preset paper, seed 3")
    s = load_session(out)
    assert s.diameter_mm == 25.0
    assert len(s.rows) == 12 and s.groups == [0, 1]
    assert all(r.image.is_file() for r in s.rows)
    assert s.rows[0].name == "images/g00_p00.png" and s.rows[0].line == 2
    # camera.yaml as OpenCV itself reads it
    fs = cv2.FileStorage(str(s.camera_path), cv2.FILE_STORAGE_READ)
    k = fs.getNode("camera_matrix").mat()
    d = fs.getNode("distortion_coefficients").mat().ravel()
    assert fs.getNode("image_width").real() == 1280
    assert fs.getNode("image_height").real() == 1024
    assert fs.getNode("pixel_size_mm").real() == pytest.approx(0.0053)
    fs.release()
    np.testing.assert_allclose(k[0, 0], 6.0 / 0.0053)
    np.testing.assert_allclose(d, [-0.12, 0.08, 2e-4, -1e-4, -0.01])
    # the truth agrees with the session: CMM noise of 0.5 um per axis, pose maps CMM to camera
    truth = load_truth(out)
    assert len(truth.observations) == 12 and truth.bad_rows == []
    by = truth.by_image()
    diffs = np.array([r.cmm_mm - by[r.name].cmm_mm for r in s.rows])
    assert 0 < np.abs(diffs).max() < 5 * 0.5e-3
    for o in truth.observations:
        np.testing.assert_allclose(truth.cmm2camera.apply(o.cmm_mm), o.center_cam_mm, atol=1e-9)
        proj, _ = cv2.projectPoints(o.center_cam_mm[None], np.zeros(3), np.zeros(3), k, d)
        np.testing.assert_allclose(proj.ravel(), o.center_px, atol=1e-9)
        assert 0 < np.hypot(*(o.center_px - o.ellipse_center_px)) < 10.0
        np.testing.assert_array_equal(o.ellipse_center_px, o.extra["ellipse"]["center_px"])
    np.testing.assert_allclose(truth.cmm2camera.euler_xyz_rad, [1.574, -0.014, -0.008],
                               atol=1e-12)
    img = cv2.imread(str(s.rows[0].image), cv2.IMREAD_UNCHANGED)
    assert img.shape == (1024, 1280) and img.dtype == np.uint8


def test_session_roundtrip_by_hand(tmp_path, paper_camera):
    root = _hand_session(tmp_path, paper_camera, groups=(0, 3))
    s = load_session(root / "session.toml")
    assert s.groups == [0, 3]
    assert [r.line for r in s.rows] == list(range(2, 14))
    np.testing.assert_allclose(s.cmm_mm[7], [10.0, -15.0, 1.25])
    np.testing.assert_allclose(s.camera.matrix, paper_camera.matrix)


def test_session_csv_with_bom_and_crlf(tmp_path, paper_camera):
    root = _hand_session(tmp_path, paper_camera)
    text = (root / "spheres.csv").read_text()
    (root / "spheres.csv").write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode())
    s = load_session(root)
    assert len(s.rows) == 6 and s.rows[-1].line == 7


def test_session_group_column_is_optional(tmp_path, paper_camera):
    root = _hand_session(tmp_path, paper_camera)
    lines = (root / "spheres.csv").read_text().splitlines()
    out = ["image,x_mm,y_mm,z_mm"] + [",".join([ln.split(",")[0], *ln.split(",")[2:]])
                                       for ln in lines[1:]]
    (root / "spheres.csv").write_text("\n".join(out) + "\n")
    assert load_session(root).groups == [0]


def test_session_missing_image_is_a_bad_row(tmp_path, paper_camera):
    root = _hand_session(tmp_path, paper_camera)
    (root / "images" / "g0_3.png").unlink()
    rows = load_session(root).rows
    assert [(r.line, r.problem) for r in rows if not r.usable] == [(5, "image not found")]
    assert rows[3].name == "images/g0_3.png" and rows[3].image == root / "images/g0_3.png"


def test_session_non_numeric_coordinate_names_row(tmp_path, paper_camera):
    root = _hand_session(tmp_path, paper_camera)
    text = (root / "spheres.csv").read_text().replace("images/g0_2.png,0,20.000000",
                                                      "images/g0_2.png,0,twenty")
    (root / "spheres.csv").write_text(text)
    with pytest.raises(InputError, match=r"spheres\.csv: line 4: x_mm is not a number: "
                                         r"'twenty'"):
        load_session(root)


def test_session_row_that_is_not_an_image(tmp_path, paper_camera):
    root = _hand_session(tmp_path, paper_camera)
    (root / "notes.txt").write_text("x")
    text = (root / "spheres.csv").read_text().replace("images/g0_4.png", "notes.txt")
    (root / "spheres.csv").write_text(text)
    bad = [r for r in load_session(root).rows if not r.usable]
    assert [(r.line, r.name) for r in bad] == [(6, "notes.txt")]
    assert bad[0].problem == ("not an image file name (expected .png, .tif, .tiff, .jpg, "
                              ".jpeg, .pgm or .bmp)")


def test_session_cut_last_line_and_duplicates_are_warnings(tmp_path, paper_camera):
    root = _hand_session(tmp_path, paper_camera)
    lines = (root / "spheres.csv").read_text().splitlines()
    lines.insert(3, lines[1])  # line 4 repeats line 2
    (root / "spheres.csv").write_text("\n".join(lines)[:-5])  # cut inside the last number
    s = load_session(root)
    assert s.warnings == (
        "line 4: an exact duplicate of line 2; the row is used once",
        "line 8: no line end at the end of the file (cut off while being written?); its "
        "row is used as read")
    assert [r.problem for r in s.rows].count("exact duplicate of line 2 (used once)") == 1
    assert s.rows[-1].cmm_mm[2] == 1.2  # 1.250000 cut to 1.2
    (tmp_path / "clean").mkdir()
    assert load_session(_hand_session(tmp_path / "clean", paper_camera)).warnings == ()


def test_session_cut_last_line_that_does_not_parse_says_so(tmp_path, paper_camera):
    root = _hand_session(tmp_path, paper_camera)
    text = (root / "spheres.csv").read_text()
    (root / "spheres.csv").write_text(text[:text.rindex(",") + 1])
    with pytest.raises(InputError, match=r"spheres\.csv: line 7: z_mm is not a number: '' "
                                         r"\(the last line has no line end: cut off while "
                                         r"being written\?\) \(expected a coordinate in mm\)"):
        load_session(root)


def test_session_nul_byte_in_image_name_is_a_bad_row(tmp_path, paper_camera):
    root = _hand_session(tmp_path, paper_camera)
    text = (root / "spheres.csv").read_text().replace("images/g0_2.png", "images/g0\x002.png")
    (root / "spheres.csv").write_text(text)
    bad = [(r.line, r.problem) for r in load_session(root).rows if not r.usable]
    assert bad == [(4, "image not found")]


def test_session_missing_columns(tmp_path, paper_camera):
    root = _hand_session(tmp_path, paper_camera)
    text = (root / "spheres.csv").read_text().replace("image,group,x_mm,y_mm,z_mm",
                                                      "image,group,x_mm,y_mm")
    (root / "spheres.csv").write_text(text)
    with pytest.raises(InputError, match=r"spheres\.csv: line 1: missing column z_mm"):
        load_session(root)


def test_session_too_few_rows_per_group(tmp_path, paper_camera):
    root = _hand_session(tmp_path, paper_camera, n=6, groups=(0,))
    lines = (root / "spheres.csv").read_text().splitlines()
    lines[-1] = lines[-1].replace("images/g0_5.png,0,", "images/g0_5.png,1,")
    (root / "spheres.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"group 0 has 5 rows .*at least 6 rows per group"):
        load_session(root)


def test_session_camera_without_matrix(tmp_path, paper_camera):
    root = _hand_session(tmp_path, paper_camera)
    (root / "camera.yaml").write_text("%YAML:1.0\n---\nimage_width: 1280\nimage_height: 1024\n")
    with pytest.raises(InputError, match=r"camera\.yaml: camera_matrix: missing key"):
        load_session(root)


def test_session_toml_errors(tmp_path, paper_camera):
    with pytest.raises(InputError, match=r"session\.toml: file not found"):
        load_session(tmp_path)
    root = _hand_session(tmp_path, paper_camera)
    (root / "session.toml").write_text('camera = "camera.yaml"\n[target]\ndiameter_mm = "big"\n')
    with pytest.raises(InputError, match=r"target\.diameter_mm: not a number"):
        load_session(root)
    (root / "session.toml").write_text('camera = "camera.yaml"\n')
    with pytest.raises(InputError, match=r"\[target\]: missing table"):
        load_session(root)
    (root / "session.toml").write_text("camera = \n")
    with pytest.raises(InputError, match=r"session\.toml: not valid TOML"):
        load_session(root)


def test_session_cli_error_is_one_line(tmp_path, paper_camera, capsys):
    """A bad session given to the simulator's reader through the CLI path: exit 2, one line."""
    code = run(["simulate", "session", "--preset", str(tmp_path / "nope.toml"),
                "--out", str(tmp_path / "x")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {tmp_path / 'nope.toml'}: file not found (expected a preset TOML "
                   "file)"]


def test_truth_bad_format(tmp_path):
    p = tmp_path / "truth.json"
    p.write_text(json.dumps({"format": "other"}))
    with pytest.raises(InputError, match=r"truth\.json: format: format is 'other'"):
        load_truth(tmp_path)


@pytest.mark.slow
def test_session_full_paper_preset_as_documented(tmp_path, capsys):
    """The exact command of the issue: the whole paper session (10 groups x 10 positions)."""
    out = tmp_path / "paper"
    assert run(["-q", "simulate", "session", "--preset", "paper", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == (
        f"{out}: 100 images in 10 groups (0 bad rows), preset paper, seed 20240")
    s = load_session(out)
    assert len(s.rows) == 100 and s.groups == list(range(10))
    assert all(len(s.rows_of(g)) == 10 for g in s.groups)
    truth = load_truth(out)
    diam = np.array([2 * o.extra["ellipse"]["semi_axes_px"][1] for o in truth.observations])
    assert diam.min() >= 30 and diam.max() <= 300 * 1.05
    assert diam.min() < 40 and diam.max() > 200     # near and far in every session
    for o in truth.observations:
        c, (a, _) = np.array(o.extra["ellipse"]["center_px"]), o.extra["ellipse"]["semi_axes_px"]
        assert np.all(c - a >= 0) and c[0] + a <= 1279 and c[1] + a <= 1023
    cmm = np.array([o.cmm_mm for o in truth.observations])
    assert np.all(np.ptp(cmm, axis=0) > [200, 300, 150])   # spread through the CMM volume
    fs = cv2.FileStorage(str(s.camera_path), cv2.FILE_STORAGE_READ)
    assert fs.getNode("camera_matrix").mat().shape == (3, 3)
    fs.release()
