"""The projection-error map (the paper's figure 7) against independent computations."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest

from cmmvision.camera import Camera
from cmmvision.cli import run
from cmmvision.sim import spheres as S
from cmmvision.sim.distortion import (
    camera_distortion_map,
    distortion_map,
    projection_error_mm,
    second_order_error_mm,
)

PANELS = {"A": (10.0, 1000.0), "B": (20.0, 1000.0), "C": (20.0, 1500.0)}  # R, Z; f = 8 mm


def _cone_conic_center_mm(center, radius, f_mm):
    """Independent: the tangent cone's section by the plane z = f, centre of the conic."""
    c = np.asarray(center, float)
    a = c / np.linalg.norm(c)
    q = np.outer(a, a) - (1 - (radius / np.linalg.norm(c)) ** 2) * np.eye(3)
    k = np.diag([f_mm, f_mm, 1.0])
    kinv = np.linalg.inv(k)
    cq = kinv.T @ q @ kinv
    return np.linalg.solve(cq[:2, :2], -cq[:2, 2])


def test_exact_error_equals_cone_section_centre(rng):
    f = 8.0
    for _ in range(50):
        tx, ty = np.deg2rad(rng.uniform(-45, 45, size=2))
        z = rng.uniform(300, 2000)
        r = rng.uniform(5, 40)
        c = z * np.array([np.tan(tx), np.tan(ty), 1.0])
        centre = _cone_conic_center_mm(c, r, f)
        true = f * c[:2] / c[2]
        want = np.linalg.norm(centre - true)
        phi = np.arctan(np.hypot(np.tan(tx), np.tan(ty)))
        got = projection_error_mm(r, np.linalg.norm(c), phi, f)
        assert got == pytest.approx(want, rel=1e-7, abs=1e-13)
        # and the shift is radial, outward
        assert np.dot(centre - true, true) >= 0


def test_map_matches_second_order_estimate_for_small_r_over_l():
    for r, z in PANELS.values():
        m = distortion_map(r, z, 8.0, 45.0, 1.0)
        tx, ty = np.meshgrid(np.deg2rad(m.tx_deg), np.deg2rad(m.ty_deg))
        tan_phi = np.hypot(np.tan(tx), np.tan(ty))
        est = second_order_error_mm(r, z * np.sqrt(1 + tan_phi**2), np.arctan(tan_phi), 8.0)
        off = tan_phi > 0
        rel = np.abs(m.error_um[off] / (est[off] * 1e3) - 1)
        assert rel.max() < 2e-3
        np.testing.assert_allclose(m.error_um[~off], 0.0, atol=1e-15)
    # the gap is fourth order: halving R/L divides the relative gap by about 4
    phi = np.deg2rad(40.0)
    gaps = [projection_error_mm(r, 1000.0, phi, 8.0) / second_order_error_mm(r, 1000.0, phi, 8.0)
            - 1 for r in (40.0, 20.0, 10.0)]
    assert gaps[0] / gaps[1] == pytest.approx(4.0, rel=0.02)
    assert gaps[1] / gaps[2] == pytest.approx(4.0, rel=0.02)


def test_map_reproduces_paper_conclusions():
    maps = {k: distortion_map(r, z, 8.0, 45.0, 1.0) for k, (r, z) in PANELS.items()}
    for m in maps.values():
        i0 = len(m.tx_deg) // 2
        row = m.error_um[i0, i0:]                     # ty = 0, tx = 0 .. 45
        diag = np.diagonal(m.error_um)[i0:]           # tx = ty = 0 .. 45
        assert np.all(np.diff(row) > 0) and np.all(np.diff(diag) > 0)   # larger field angle
        assert m.argmax_deg() in {(-45.0, -45.0), (45.0, 45.0), (-45.0, 45.0), (45.0, -45.0)}
    a, b, c = maps["A"].error_um, maps["B"].error_um, maps["C"].error_um
    off = a > 0
    assert np.all(b[off] > a[off])        # larger sphere, same distance
    assert np.all(b[off] > c[off])        # nearer sphere, same size
    assert maps["B"].mean_um > maps["A"].mean_um and maps["B"].mean_um > maps["C"].mean_um
    # R = 20 mm at 1 m, f = 8 mm reaches 4.527 um in the corners (docs/formats/simulator.md)
    assert maps["B"].max_um == pytest.approx(4.5273, abs=5e-5)


@pytest.mark.parametrize("tx_deg, ty_deg", [(25.0, -15.0), (-10.0, 30.0)])
def test_map_value_matches_rendered_silhouette(tx_deg, ty_deg):
    """Render the sphere (pinhole, f = 8 mm, 5.3 um pixels), take the silhouette's
    moment centre (an ellipse's area centroid is its centre) and compare its distance to
    the centre's image with the map."""
    pix = 0.0053
    cam = Camera.from_focal(2600, 2200, 8.0, pix)
    r, z = 20.0, 400.0
    c = z * np.array([np.tan(np.deg2rad(tx_deg)), np.tan(np.deg2rad(ty_deg)), 1.0])
    opts = S.RenderOptions(ambient=1.0, albedo=1.0, background=0.0, psf_sigma_px=0.0,
                           full_well_e=None)
    img = S.render_frame_intensity(cam, [S.SphereSpec(tuple(c), 2 * r)], opts)
    v, u = np.nonzero(img)
    w = img[v, u]
    centroid = np.array([(w * u).sum(), (w * v).sum()]) / w.sum()
    measured_um = np.linalg.norm(centroid - S.true_center_px(cam, c)) * pix * 1e3
    phi = np.arctan(np.hypot(*(c[:2] / c[2])))
    exact_um = float(projection_error_mm(r, np.linalg.norm(c), phi, 8.0)) * 1e3
    assert exact_um > 5.0  # a shift of several pixels: the comparison is meaningful
    assert abs(measured_um - exact_um) < 0.02 * pix * 1e3
    # the grid of the CLI holds the same value at whole degrees
    m = distortion_map(r, z, 8.0, 45.0, 5.0)
    i = int(np.nonzero(m.tx_deg == tx_deg)[0][0])
    j = int(np.nonzero(m.ty_deg == ty_deg)[0][0])
    assert m.error_um[j, i] == pytest.approx(exact_um, rel=1e-12)


def test_cli_distortion_map_writes_png_and_csv(tmp_path, capsys):
    out = tmp_path / "map.png"
    code = run(["-q", "simulate", "distortion-map", "--radius-mm", "20", "--distance-mm", "1000",
                "--focal-mm", "8", "--fov-deg", "45", "--out", str(out),
                "--pixel-size-mm", "0.0053"])
    assert code == 0
    assert capsys.readouterr().out == (
        "projection error over 91x91 field angles: mean 2.2150 um, max 4.5273 um at "
        "tx=-45, ty=-45 deg (mean 0.4179 px, max 0.8542 px)\n")
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 400
    with (tmp_path / "map.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["tx_deg", "ty_deg", "error_um"]
    assert len(rows) == 1 + 91 * 91
    assert rows[1][:2] == ["-45.0", "-45.0"] and float(rows[1][2]) == pytest.approx(4.5273,
                                                                                    abs=1e-4)
    vals = {(float(a), float(b)): float(e) for a, b, e in rows[1:]}
    assert vals[(0.0, 0.0)] == 0.0 and vals[(10.0, -20.0)] == vals[(-10.0, 20.0)]
    # --csv alone, with a step
    only = tmp_path / "grid.csv"
    assert run(["-q", "simulate", "distortion-map", "--radius-mm", "10", "--distance-mm", "1000",
                "--focal-mm", "8", "--step-deg", "5", "--csv", str(only)]) == 0
    assert len(only.read_text().splitlines()) == 1 + 19 * 19


def test_cli_distortion_map_bad_input(tmp_path, capsys):
    base = ["simulate", "distortion-map", "--radius-mm", "20", "--focal-mm", "8"]
    assert run([*base, "--distance-mm", "10", "--out", str(tmp_path / "m.png")]) == 2
    assert capsys.readouterr().err.strip() == (
        "error: --distance-mm: distance 10.0 mm <= radius 20.0 mm "
        "(expected a sphere in front of the camera)")
    assert run([*base, "--distance-mm", "1000"]) == 2
    assert "nothing to write" in capsys.readouterr().err
    assert run([*base, "--distance-mm", "1000", "--out", str(tmp_path / "m.jpg")]) == 2
    assert "unsupported suffix '.jpg'" in capsys.readouterr().err


def test_camera_map_without_distortion_equals_closed_form():
    cam = Camera.from_focal(4000, 4000, 8.0, 0.0053)   # a sensor wide enough for +-30 deg
    m = camera_distortion_map(cam, 20.0, 1000.0, 30.0, 10.0)
    ref = distortion_map(20.0, 1000.0, 8.0, 30.0, 10.0)
    assert np.all(np.isfinite(m.error_um))
    np.testing.assert_allclose(m.error_um, ref.error_um, atol=1e-6)


def test_camera_map_with_distortion_leaves_out_what_the_image_misses(tmp_path, paper_camera,
                                                                     capsys):
    m = camera_distortion_map(paper_camera, 12.5, 300.0, 30.0, 10.0)
    ref = distortion_map(12.5, 300.0, float(paper_camera.focal_mm), 30.0, 10.0)
    valid = np.isfinite(m.error_um)
    assert 0 < valid.sum() < valid.size and valid[3, 3]          # centre in, corners out
    assert not valid[0, 0] and not valid[-1, -1]
    diff = np.abs(m.error_um[valid] - ref.error_um[valid])
    assert diff.max() > 0.05                                     # the lens matters ...
    assert np.all(diff < 0.6 * ref.error_um[valid] + 0.05)       # ... but does not dominate
    cam_path = tmp_path / "camera.yaml"
    paper_camera.save(cam_path)
    out = tmp_path / "cam.png"
    assert run(["-q", "simulate", "distortion-map", "--radius-mm", "12.5", "--distance-mm",
                "300", "--camera", str(cam_path), "--fov-deg", "30", "--step-deg", "10",
                "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"projection error over 7x7 field angles ({int(valid.sum())} inside "
                           "the image): ")
    rows = (tmp_path / "cam.csv").read_text().splitlines()
    assert len(rows) == 1 + valid.sum()
    # exactly one of --focal-mm and --camera
    assert run(["simulate", "distortion-map", "--radius-mm", "12.5", "--distance-mm", "300",
                "--camera", str(cam_path), "--focal-mm", "6", "--out", str(out)]) == 2
    assert "give exactly one of them" in capsys.readouterr().err
    Camera(1280, 1024, paper_camera.matrix).save(cam_path)   # no pixel_size_mm
    assert run(["simulate", "distortion-map", "--radius-mm", "12.5", "--distance-mm", "300",
                "--camera", str(cam_path), "--out", str(out)]) == 2
    assert "pixel_size_mm: missing key" in capsys.readouterr().err
