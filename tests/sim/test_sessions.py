"""Presets and simulated sessions."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cmmvision.calibration.session import load_session, load_truth
from cmmvision.cli import run
from cmmvision.exceptions import InputError
from cmmvision.sim.sessions import (
    PRESETS_DIR,
    list_presets,
    load_preset,
    sample_positions,
    simulate_session,
)
from cmmvision.sim.spheres import exact_ellipse_px, exact_outline_px


def test_presets_builtin_load():
    assert {"paper", "wide", "noisy"} <= set(list_presets())
    paper = load_preset("paper")
    assert (paper.camera.width, paper.camera.height) == (1280, 1024)
    assert paper.camera.pixel_size_mm == 0.0053
    assert paper.camera.focal_mm == pytest.approx(6.0)
    assert (paper.groups, paper.positions, paper.diameter_mm) == (10, 10, 25.0)
    assert paper.cmm_noise_um == 0.5
    np.testing.assert_allclose(paper.cmm2camera.euler_xyz_rad, [1.574, -0.014, -0.008])
    np.testing.assert_allclose(paper.cmm2camera.translation, [-94, -395, 446])
    np.testing.assert_allclose(paper.volume_max_mm - paper.volume_min_mm, [700, 1000, 660])
    assert load_preset(PRESETS_DIR / "wide.toml").camera.focal_mm == pytest.approx(3.5)
    noisy = load_preset("noisy")
    assert noisy.no_sphere_rows == 2 and noisy.cut_rows == 1
    assert noisy.occlusion_fraction > 0 and noisy.render.clutter == 0


def test_preset_wide_distortion_invertible_everywhere():
    cam = load_preset("wide").camera
    u, v = np.meshgrid(np.linspace(0, cam.width - 1, 65), np.linspace(0, cam.height - 1, 53))
    px = np.column_stack([u.ravel(), v.ravel()])
    xy = cam.undistort_points(px)
    assert np.all(np.isfinite(xy))
    np.testing.assert_allclose(cam.distort_normalized(xy), px, atol=1e-6)


@pytest.mark.parametrize("name", ["paper", "wide"])
def test_sample_positions_in_image_and_volume(name):
    p = load_preset(name)
    c = sample_positions(p, 10, np.random.default_rng(1))
    cmm = p.cmm2camera.inverse().apply(c)
    assert np.all(cmm >= p.volume_min_mm) and np.all(cmm <= p.volume_max_mm)
    assert np.all(c[:, 2] > 0)
    diam = []
    for ci in c:
        e = exact_ellipse_px(p.camera, ci, p.diameter_mm, 180)
        lo = e.center_px - e.semi_axes_px[0]
        hi = e.center_px + e.semi_axes_px[0]
        assert np.all(lo >= 0) and hi[0] <= 1279 and hi[1] <= 1023
        diam.append(2 * e.semi_axes_px[1])
    # the Latin hypercube spreads diameters over the whole (log) range
    lo_d, hi_d = p.diameter_px
    assert min(diam) < lo_d * (hi_d / lo_d) ** 0.2 and max(diam) > lo_d * (hi_d / lo_d) ** 0.8
    u = [exact_ellipse_px(p.camera, ci, p.diameter_mm, 60).center_px[0] for ci in c]
    assert max(u) - min(u) > 500


def test_session_reproducible_and_seeded(tmp_path):
    a = simulate_session("paper", tmp_path / "a", seed=11, groups=1, positions=6)
    b = simulate_session("paper", tmp_path / "b", seed=11, groups=1, positions=6)
    c = simulate_session("paper", tmp_path / "c", seed=12, groups=1, positions=6)
    assert (a / "spheres.csv").read_text() == (b / "spheres.csv").read_text()
    assert (a / "spheres.csv").read_text() != (c / "spheres.csv").read_text()
    # more groups: the first group stays as it was
    d = simulate_session("paper", tmp_path / "d", seed=11, groups=2, positions=6)
    la = (a / "spheres.csv").read_text().splitlines()
    ld = (d / "spheres.csv").read_text().splitlines()
    assert len(ld) == 13 and ld[:7] == la
    ia = cv2.imread(str(a / "images/g00_p03.png"), cv2.IMREAD_UNCHANGED)
    ib = cv2.imread(str(b / "images/g00_p03.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(ia, ib)
    # an earlier simulated session may be overwritten; a foreign folder may not
    simulate_session("paper", a, seed=11, groups=1, positions=6)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="folder exists and is not empty"):
        simulate_session("paper", tmp_path / "other", groups=1, positions=6)


def test_session_noisy_bad_rows_occlusion_and_16bit(tmp_path):
    out = simulate_session("noisy", tmp_path / "n", seed=5, groups=2, positions=6)
    s = load_session(out)
    truth = load_truth(out)
    assert len(s.rows) == 15
    assert [(b.image, b.why) for b in truth.bad_rows] == [
        ("images/g00_p06.png", "no sphere"), ("images/g00_p07.png", "cut by the image border"),
        ("images/g01_p06.png", "no sphere")]
    assert {r.name for r in s.rows} == ({o.image for o in truth.observations}
                                        | {b.image for b in truth.bad_rows})
    for b in truth.bad_rows:
        img = cv2.imread(str(out / b.image), cv2.IMREAD_UNCHANGED)
        assert img.dtype == np.uint16
        if b.why == "no sphere":
            # nothing as bright as the sphere's lit centre (0.55 of full scale)
            assert np.percentile(img, 99.99) < 0.5 * 65535
        else:
            cam = truth.camera
            u, v = b.extra["center_px"]
            assert 0 <= u <= cam.width - 1 and 0 <= v <= cam.height - 1
            outline = exact_outline_px(cam, b.extra["center_cam_mm"], 25.0, 360)
            outside = ((outline[:, 0] < 0) | (outline[:, 0] > cam.width - 1)
                       | (outline[:, 1] < 0) | (outline[:, 1] > cam.height - 1))
            assert 0.15 < outside.mean() < 0.5
    occluded = [o for o in truth.observations if "occluded_outline_fraction" in o.extra]
    assert occluded, "the noisy preset occludes about a fifth of the images"
    for o in truth.observations:
        img = cv2.imread(str(out / o.image), cv2.IMREAD_UNCHANGED).astype(float) / 65535
        u, v = np.round(o.center_px).astype(int)
        assert img[v - 1:v + 2, u - 1:u + 2].mean() > 0.3  # the sphere is where truth says


def test_cli_simulate_session_bad_preset(tmp_path, capsys):
    assert run(["simulate", "session", "--preset", "nope", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --preset: unknown preset 'nope' (expected one of ")
    bad = tmp_path / "bad.toml"
    bad.write_text((PRESETS_DIR / "paper.toml").read_text().replace(
        "focal_mm = 6.0", 'focal_mm = "six"'))
    assert run(["simulate", "session", "--preset", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: {bad}: camera.focal_mm: not a number: 'six' (expected a number)")
    bad.write_text((PRESETS_DIR / "paper.toml").read_text().replace("[target]\n", "[tgt]\n"))
    assert run(["simulate", "session", "--preset", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "target.diameter_mm: missing key" in capsys.readouterr().err


def test_cli_simulate_image_prints_truth(tmp_path, capsys, paper_camera):
    import json

    cam_path = tmp_path / "camera.yaml"
    paper_camera.save(cam_path)
    out = tmp_path / "sphere.png"
    code = run(["-q", "--json", "simulate", "image", "--camera", str(cam_path), "--center-mm",
                "30,-20,300", "--out", str(out), "--bits", "16", "--no-noise", "--occlude", "0.2"])
    assert code == 0
    rec = json.loads(capsys.readouterr().out)
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16 and img.shape == (1024, 1280)
    u, v = np.round(rec["center_px"]).astype(int)
    assert img[v, u] > 0.5 * 65535
    np.testing.assert_allclose(rec["ellipse"]["center_px"],
                               exact_ellipse_px(paper_camera, (30, -20, 300), 25.0).center_px)
    assert run(["simulate", "image", "--camera", str(cam_path), "--center-mm", "1,2",
                "--out", str(out)]) == 2
    assert "--center-mm: not three numbers: '1,2' (expected X,Y,Z)" in capsys.readouterr().err


def test_cli_simulate_presets_lists_builtin(capsys):
    assert run(["-q", "simulate", "presets"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["preset", "groups", "x", "positions", "lens", "description"]
    names = [ln.split()[0] for ln in lines[2:]]
    assert names == sorted(list_presets()) and {"paper", "wide", "noisy"} <= set(names)
    paper = next(ln for ln in lines if ln.split()[0] == "paper")
    assert "10x10" in paper and "6 mm" in paper


def test_cli_simulate_session_out_is_a_file(tmp_path, capsys):
    target = tmp_path / "file.txt"
    target.write_text("x")
    assert run(["simulate", "session", "--out", str(target), "--groups", "1"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: {target}: --out: exists and is not a folder")


def test_defocus_and_blur_presets_and_their_image_keys(tmp_path):
    d, b = load_preset("defocus"), load_preset("blur")
    assert d.render.psf_shape == "disc" and d.render.psf_sigma_px == 1.5
    assert b.render.psf_shape == "gaussian" and b.render.psf_sigma_px == 2.0
    assert b.render.tone_exponent == 0.7 and d.render.tone_exponent == 1.0
    # about 4 DN of noise at the limb (~1/3 of full scale), 8 bit
    for p in (d, b):
        fw, read = p.render.full_well_e, p.render.read_noise_e
        dn = np.sqrt(0.33 * fw + read ** 2) / fw * 255
        assert 3.5 < dn < 4.5
    src = (PRESETS_DIR / "paper.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(src.replace("[image]\n", '[image]\npsf_shape = "box"\n'))
    with pytest.raises(InputError, match=r"bad.toml.*image.psf_shape"):
        load_preset(bad)
