"""find_sphere / as_grey on rendered images with a known outline."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest

from cmmvision.calibration.detect import DetectFailure, SphereCandidate, as_grey, find_sphere

_spec = importlib.util.spec_from_file_location(
    "edge_render", Path(__file__).with_name("edge_render.py"))
assert _spec is not None and _spec.loader is not None
er = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(er)


@pytest.mark.parametrize(("diameter", "center", "shape"), [
    (30.0, (41.3, 230.7), (300, 400)),
    (100.0, (200.6, 150.2), (300, 400)),
    (300.0, (640.2, 511.9), (1024, 1280)),
])
def test_find_sphere_locates_sphere_anywhere(diameter, center, shape, rng):
    r = diameter / 2
    img = er.render(shape, center, (r, r), blur_sigma_px=0.8, noise_sigma=0.005, rng=rng,
                    supersample=4)
    cand = find_sphere(img)
    assert isinstance(cand, SphereCandidate) and cand
    assert np.linalg.norm(cand.center_px - center) < 1.5
    assert abs(cand.radius_px - r) < max(2.0, 0.03 * r)
    u0, v0, u1, v1 = cand.roi_px
    assert u0 <= center[0] - r and center[0] + r < u1
    assert v0 <= center[1] - r and center[1] + r < v1


def test_find_sphere_ellipse_axes_and_angle():
    img = er.render((300, 300), (150.4, 149.1), (70.0, 55.0), 0.6, blur_sigma_px=0.8)
    cand = find_sphere(img)
    assert cand
    assert abs(cand.semi_axes_px[0] - 70) < 2.5 and abs(cand.semi_axes_px[1] - 55) < 2.5
    d = (cand.angle_rad - 0.6 + np.pi / 2) % np.pi - np.pi / 2
    assert abs(d) < 0.05


def test_find_sphere_8_and_16_bit_and_colour_agree():
    base = er.render((240, 320), (150.2, 120.7), (40.0, 40.0), blur_sigma_px=0.8)
    u8 = np.rint(base * 255).astype(np.uint8)
    u16 = np.rint(base * 65535).astype(np.uint16)
    bgr = cv2.cvtColor(u8, cv2.COLOR_GRAY2BGR)
    cands = [find_sphere(x) for x in (base, u8, u16, bgr)]
    assert all(cands)
    for c in cands[1:]:
        assert np.linalg.norm(c.center_px - cands[0].center_px) < 0.5


def test_find_sphere_partly_hidden_by_fixture_edge():
    c, r = (160.3, 150.8), 60.0
    occ = ((c[0], c[1] + 0.55 * r), (0.2, 1.0), 0.15)  # hides the bottom ~28 % of the outline
    img = er.render((300, 320), c, (r, r), blur_sigma_px=0.8, occluder=occ)
    cand = find_sphere(img)
    assert cand
    assert np.linalg.norm(cand.center_px - c) < 2.0
    assert abs(cand.radius_px - r) < 3.0
    assert cand.coverage < 0.9


def test_find_sphere_on_cluttered_background(rng):
    clutter = [(0, 0, 90, 300, 0.35), (230, 20, 320, 90, 0.5), (120, 230, 300, 300, 0.3)]
    img = er.render((300, 320), (160.2, 140.6), (40.0, 40.0), blur_sigma_px=0.8,
                    noise_sigma=0.01, rng=rng, clutter=clutter)
    cand = find_sphere(img)
    assert cand
    assert np.linalg.norm(cand.center_px - (160.2, 140.6)) < 1.5


def test_find_sphere_touching_bright_clutter():
    # a bright plate touching the sphere merges with it at Otsu's level
    clutter = [(180, 100, 300, 180, 0.3)]
    img = er.render((300, 320), (150.2, 140.6), (40.0, 40.0), blur_sigma_px=0.8, clutter=clutter)
    cand = find_sphere(img)
    assert cand
    assert np.linalg.norm(cand.center_px - (150.2, 140.6)) < 2.0


def test_find_sphere_two_spheres_is_ambiguous():
    a = er.render((300, 400), (90.5, 150.5), (35.0, 35.0), blur_sigma_px=0.8)
    b = er.render((300, 400), (300.5, 140.5), (38.0, 38.0), blur_sigma_px=0.8)
    res = find_sphere(np.maximum(a, b))
    assert isinstance(res, DetectFailure) and not res
    assert res.reason.startswith("two spheres")


def test_find_sphere_no_sphere(rng):
    flat = np.full((200, 200), 0.1, np.float32)
    assert find_sphere(flat).reason == "blank image (no contrast)"
    noise = rng.random((200, 240)).astype(np.float32)
    res = find_sphere(noise)
    assert not res and res.reason == "no sphere found"
    plates = er.render((300, 300), (150, 150), (1e-3, 1e-3), clutter=[(20, 30, 200, 90, 0.4)])
    assert find_sphere(plates).reason == "no sphere found"


def test_find_sphere_ignores_flat_clutter_discs(rng):
    """Holes and washers are round but flat; the lit sphere is shaded."""
    sphere = er.render((300, 400), (300.5, 150.5), (40.0, 40.0), blur_sigma_px=0.8,
                       noise_sigma=0.005, rng=rng)
    disc = er.render((300, 400), (90.5, 140.5), (45.0, 45.0), blur_sigma_px=0.8,
                     ambient=0.45, diffuse=0.0)
    cand = find_sphere(np.maximum(sphere, disc))
    assert cand and np.linalg.norm(cand.center_px - (300.5, 150.5)) < 1.5
    res = find_sphere(disc)
    assert not res and res.reason == "no sphere found (only flat, unshaded blobs)"


def test_find_sphere_size_limits():
    img = er.render((300, 300), (150.2, 150.7), (40.0, 40.0), blur_sigma_px=0.8)
    assert find_sphere(img)
    assert find_sphere(img, min_diameter_px=120).reason == "no sphere found"
    assert find_sphere(img, max_diameter_px=50).reason == "no sphere found"


@pytest.mark.parametrize(("bad", "match"), [
    (None, "None"),
    (np.zeros((0, 10)), "empty"),
    (np.zeros(100), "shape"),
    (np.zeros((10, 10, 2)), "channels"),
    (np.zeros((4, 40)), "too small"),
    (np.array([["a"] * 10] * 10), "dtype"),
    (np.full((10, 10), np.nan), "NaN"),
])
def test_as_grey_rejects_unusable_arrays(bad, match):
    with pytest.raises(ValueError, match=match):
        as_grey(bad)
    with pytest.raises(ValueError, match=match):
        find_sphere(bad)


def test_as_grey_scales_integer_images():
    u16 = np.full((10, 10), 65535, np.uint16)
    u8 = np.full((10, 10, 3), 255, np.uint8)
    assert as_grey(u16).dtype == np.float32
    assert np.allclose(as_grey(u16), 1.0) and np.allclose(as_grey(u8), 1.0)


def test_sphere_candidates_find_a_sphere_partly_darker_than_its_background():
    from cmmvision.calibration.detect import sphere_candidates
    from cmmvision.sim.sessions import load_preset
    from cmmvision.sim.spheres import RenderOptions, render_sphere, true_center_px

    cam = load_preset("paper").camera
    centre = np.array([30.0, 10.0, 160.0])
    # a side light, no ambient, a mid-grey background: the shaded half is darker than it
    opts = RenderOptions(light_dir_cam=(-0.85, -0.1, -0.5), ambient=0.0, background=0.3,
                         albedo=0.9, clutter=6)
    img = render_sphere(cam, centre, 25.0, options=opts, rng=np.random.default_rng(3))
    true_uv, true_r = true_center_px(cam, centre), cam.fx * 12.5 / 160.0
    blob = find_sphere(img)
    assert blob and np.linalg.norm(blob.center_px - true_uv) > 10.0  # the lit half only
    cands = sphere_candidates(img)
    near = [c for c in cands if np.linalg.norm(c.center_px - true_uv) < 3.0
            and abs(c.radius_px - true_r) < 0.05 * true_r]
    assert len(near) == 1 and near[0].score > 0.8
    assert all(0.0 < c.score <= 1.0 for c in cands)
    assert [c.score for c in cands] == sorted((c.score for c in cands), reverse=True)


def test_sphere_candidates_in_a_region_and_radius_range():
    from cmmvision.calibration.detect import sphere_candidates

    img = er.render((400, 500), (300.4, 200.2), (60.0, 60.0), blur_sigma_px=0.8)
    got = sphere_candidates(img, roi_px=(200, 100, 420, 320), min_radius_px=40,
                            max_radius_px=80)
    assert got and np.linalg.norm(got[0].center_px - (300.4, 200.2)) < 1.0
    assert abs(got[0].radius_px - 60.0) < 1.5
    assert sphere_candidates(img, min_radius_px=90, max_radius_px=150) == [] or all(
        np.linalg.norm(c.center_px - (300.4, 200.2)) > 5 or c.radius_px > 85
        for c in sphere_candidates(img, min_radius_px=90, max_radius_px=150))
    with pytest.raises(ValueError, match="min_radius_px"):
        sphere_candidates(img, min_radius_px=50, max_radius_px=10)
