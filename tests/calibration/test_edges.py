"""extract_edges on rendered images with an exact outline."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest

from cmmvision.calibration.detect import DetectFailure, SphereCandidate, find_sphere
from cmmvision.calibration.edges import EdgeOptions, EdgeResult, extract_edges

_spec = importlib.util.spec_from_file_location(
    "edge_render", Path(__file__).with_name("edge_render.py"))
assert _spec is not None and _spec.loader is not None
er = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(er)

NONE = EdgeOptions(bias_correction="none")


def _shape_for(center, axes):
    m = int(np.ceil(max(center[0], center[1]) + max(axes) + 30))
    return (m, m)


@pytest.mark.parametrize(("axes", "angle", "blur"), [
    ((15.0, 15.0), 0.0, 0.7),
    ((50.0, 46.0), 0.5, 0.7),
    ((50.0, 50.0), 0.0, 1.0),
    ((150.0, 135.0), 2.0, 1.0),
])
def test_extract_edges_corrected_points_on_exact_outline(axes, angle, blur):
    center = (axes[0] + 25.37, axes[0] + 20.81)
    img = er.render(_shape_for(center, axes), center, axes, angle, blur_sigma_px=blur,
                    ambient=0.3, diffuse=0.55, supersample=8 if axes[0] < 100 else 4)
    res = extract_edges(img)
    assert isinstance(res, EdgeResult) and res.ok and res
    d = er.outline_distance(res.points_px, center, axes, angle)
    assert abs(d.mean()) < 0.02          # the stated target on noise-free renders
    assert np.abs(d).max() < 0.2
    # nearly the whole outline is kept (a few px per chain end at most)
    assert res.kept_count > 0.9 * 2 * np.pi * np.sqrt(axes[0] * axes[1]) * 0.75
    assert res.points_px.shape == (res.kept_count, 2)
    assert res.normals.shape == (res.kept_count, 2) and res.weights.shape == (res.kept_count,)
    assert abs(res.blur_sigma_px - np.hypot(blur, 0.29)) < 0.1


def test_extract_edges_uncorrected_edge_sits_inside_the_silhouette():
    """The known systematic effect: the Gaussian (max-gradient) edge lies inside."""
    center, axes = (80.3, 80.8), (50.0, 50.0)
    img = er.render((170, 170), center, axes, blur_sigma_px=1.0, ambient=0.3, diffuse=0.55)
    raw = extract_edges(img, options=NONE)
    fixed = extract_edges(img)
    d_raw = er.outline_distance(raw.points_px, center, axes)
    d_fix = er.outline_distance(fixed.points_px, center, axes)
    assert d_raw.mean() < -0.1                 # a fraction of a pixel inside
    assert abs(d_fix.mean()) < 0.02
    assert fixed.offset_px == pytest.approx(-d_raw.mean(), abs=0.03)
    assert raw.offset_px == 0.0 and np.isnan(raw.blur_sigma_px)
    # a flat (unshaded) disc has only the small curvature shift sigma^2 / (2 R)
    flat = er.render((170, 170), center, axes, blur_sigma_px=1.0, ambient=0.85, diffuse=0.0)
    assert not find_sphere(flat)  # unshaded: find_sphere takes it for clutter
    cand = SphereCandidate(np.array([80.0, 81.0]), np.array([49.0, 49.0]), 0.0, 49.0,
                           (0, 0, 170, 170), 1.0, 1.0)
    d_flat = er.outline_distance(extract_edges(flat, cand, options=NONE).points_px,
                                 center, axes)
    assert d_flat.mean() == pytest.approx(-(1.0 + 1 / 12) / (2 * 50), abs=0.006)


def test_extract_edges_normals_point_outward():
    center, axes = (90.3, 85.8), (60.0, 50.0)
    img = er.render((180, 180), center, axes, 0.3, blur_sigma_px=0.8)
    res = extract_edges(img)
    c, s = np.cos(0.3), np.sin(0.3)
    p = res.points_px - center
    x, y = c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]
    gx, gy = x / axes[0] ** 2, y / axes[1] ** 2
    n = np.stack([c * gx - s * gy, s * gx + c * gy], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.allclose(np.linalg.norm(res.normals, axis=1), 1.0)
    assert np.min(np.sum(n * res.normals, axis=1)) > 0.97


def test_extract_edges_rejects_fixture_edge():
    center, r = (160.3, 150.8), 60.0
    occ = ((center[0], center[1] + 0.55 * r), (0.2, 1.0), 0.15)
    img = er.render((300, 320), center, (r, r), blur_sigma_px=0.8, occluder=occ,
                    ambient=0.3, diffuse=0.55)
    res = extract_edges(img)
    assert res.ok
    d = er.outline_distance(res.points_px, center, (r, r))
    assert np.abs(d).max() < 0.2 and abs(d.mean()) < 0.03
    # nothing kept on or near the fixture's edge
    n = np.array([0.2, 1.0]) / np.hypot(0.2, 1.0)
    side = (res.points_px - occ[0]) @ n
    assert side.max() < -2.0
    assert res.counts["band"] > res.kept_count


def test_extract_edges_cluttered_background(rng):
    clutter = [(0, 0, 90, 300, 0.35), (215, 20, 320, 90, 0.5), (120, 215, 300, 300, 0.3)]
    center, axes = (160.2, 140.6), (40.0, 40.0)
    img = er.render((300, 320), center, axes, blur_sigma_px=0.8, noise_sigma=0.004, rng=rng,
                    clutter=clutter, ambient=0.3, diffuse=0.55)
    res = extract_edges(img)
    d = er.outline_distance(res.points_px, center, axes)
    assert res.ok and np.abs(d).max() < 0.3 and abs(d.mean()) < 0.03


def test_extract_edges_noisy_image_is_unbiased(rng):
    center, axes = (100.4, 100.7), (70.0, 70.0)
    means = []
    for _ in range(3):
        img = er.render((200, 200), center, axes, blur_sigma_px=0.8, noise_sigma=0.01, rng=rng,
                        ambient=0.3, diffuse=0.55)
        res = extract_edges(img)
        d = er.outline_distance(res.points_px, center, axes)
        assert res.ok and np.abs(d).max() < 1.0
        means.append(d.mean())
    assert abs(np.mean(means)) < 0.03


def test_extract_edges_16_bit_and_8_bit_match_float():
    center, axes = (80.3, 80.8), (45.0, 45.0)
    img = er.render((170, 170), center, axes, blur_sigma_px=0.8, ambient=0.3, diffuse=0.55,
                    dtype=np.float64)
    outs = [extract_edges(x) for x in (img, np.rint(img * 65535).astype(np.uint16),
                                       np.rint(img * 255).astype(np.uint8),
                                       np.rint(img * 4095).astype(np.uint16))]  # 12-bit data
    dm = [er.outline_distance(o.points_px, center, axes).mean() for o in outs]
    assert abs(dm[0] - dm[1]) < 0.002 and abs(dm[2]) < 0.02 and abs(dm[3] - dm[0]) < 0.005


def test_extract_edges_failures_are_values():
    res = extract_edges(np.full((100, 100), 0.2, np.float32))
    assert not res and not res.ok and res.reason == "blank image (no contrast)"
    assert isinstance(res.candidate, DetectFailure)
    assert res.points_px.shape == (0, 2) and res.kept_count == 0
    two = np.maximum(er.render((200, 300), (60.2, 100.0), (30.0, 30.0)),
                     er.render((200, 300), (220.2, 100.0), (30.0, 30.0)))
    assert extract_edges(two).reason.startswith("two spheres")
    with pytest.raises(ValueError, match="empty"):
        extract_edges(np.zeros((0, 0)))


def test_extract_edges_too_few_points_is_not_ok():
    img = er.render((120, 120), (60.3, 60.2), (20.0, 20.0), blur_sigma_px=0.8)
    res = extract_edges(img, options=EdgeOptions(min_points=10_000))
    assert not res.ok and "too few" in res.reason


def test_extract_edges_uses_given_candidate():
    img = er.render((170, 170), (80.3, 80.8), (45.0, 45.0), blur_sigma_px=0.8)
    cand = find_sphere(img)
    assert extract_edges(img, cand).candidate is cand


def test_edges_undistorted_matches_camera(paper_camera):
    img = er.render((1024, 1280), (900.3, 300.8), (45.0, 42.0), 0.2, blur_sigma_px=0.8)
    res = extract_edges(img)
    und = res.edges_undistorted(paper_camera)
    assert und.shape == res.points_px.shape
    assert np.allclose(paper_camera.project(
        np.column_stack([paper_camera.ideal_px_to_normalized(und), np.ones(len(und))])),
        res.points_px, atol=1e-6)


@pytest.mark.parametrize(("kw", "match"), [
    ({"bias_correction": "magic"}, "bias_correction"),
    ({"band_px": -1.0}, "band_px"),
    ({"profile_step_px": 0.3}, "divide"),
])
def test_edge_options_validate(kw, match):
    with pytest.raises(ValueError, match=match):
        EdgeOptions(**kw)


def _signed_distance_to_polyline(points, outline):
    from scipy.spatial import cKDTree

    _, i = cKDTree(outline).query(points)
    n = len(outline)
    tang = outline[(i + 1) % n] - outline[(i - 1) % n]
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    normal = np.stack([tang[:, 1], -tang[:, 0]], axis=1)
    normal[np.sum(normal * (outline[i] - outline.mean(axis=0)), axis=1) < 0] *= -1
    return np.sum((points - outline[i]) * normal, axis=1)


def test_extract_edges_oblique_light_with_focal_px(paper_camera):
    """Simulator image: a lamp off to the upper left lights one side of the limb.

    The per-point shading model (given the focal length) puts the edge on the
    exact silhouette all round; the paper's Gaussian edge is inside by an amount
    that varies around the outline, which moves the fitted ellipse's centre.
    """
    from cmmvision.sim.spheres import (
        RenderOptions,
        exact_ellipse_center_px,
        exact_outline_px,
        fit_ellipse_px,
        render_sphere,
    )

    cam = paper_camera
    dist = cam.fx * 25.0 / 150.0
    phi = np.deg2rad(20.0)
    c = dist * np.array([np.sin(phi) * np.cos(0.5), np.sin(phi) * np.sin(0.5), np.cos(phi)])
    opts = RenderOptions(psf_sigma_px=1.0, full_well_e=None, bit_depth=16,
                         light_dir_cam=(-0.4, -0.5, -0.77), ambient=0.25)
    img = render_sphere(cam, c, 25.0, options=opts)
    outline = exact_outline_px(cam, c, 25.0, n=4000)
    truth = exact_ellipse_center_px(cam, c, 25.0)
    gauss = extract_edges(img, options=NONE)
    model = extract_edges(img, options=EdgeOptions(focal_px=cam.fx))
    d_g = _signed_distance_to_polyline(gauss.points_px, outline)
    d_m = _signed_distance_to_polyline(model.points_px, outline)
    assert d_g.mean() < -0.1 and d_g.std() > 0.07   # inside, and unevenly so
    assert abs(d_m.mean()) < 0.03 and d_m.std() < 0.05
    err_g = np.linalg.norm(fit_ellipse_px(gauss.points_px).center_px - truth)
    err_m = np.linalg.norm(fit_ellipse_px(model.points_px).center_px - truth)
    assert err_m < 0.025 and err_m < 0.6 * err_g


def test_edge_options_focal_px_must_be_positive():
    with pytest.raises(ValueError, match="focal_px"):
        EdgeOptions(focal_px=0.0)


def test_noisy_preset_conditions_oblique_lamp_occluder_clutter(paper_camera):
    """The `noisy` preset's worst case: a dim, noisy 16-bit image, a lamp off to the
    upper left (the lower right limb barely above the background), a fixture edge
    over part of the outline and clutter around: the sphere is found and the kept
    edge points lie on its silhouette (none on the fixture's edge)."""
    from cmmvision.sim.spheres import (
        Occluder,
        RenderOptions,
        exact_outline_px,
        render_sphere,
    )

    cam = paper_camera
    dist = cam.fx * 25.0 / 200.0
    phi = np.deg2rad(15.0)
    c = dist * np.array([np.sin(phi) * np.cos(2.0), np.sin(phi) * np.sin(2.0), np.cos(phi)])
    centre = cam.project(c[None])[0]
    occ = Occluder.covering(centre, 100.0, 0.2, np.deg2rad(-60.0))
    opts = RenderOptions(psf_sigma_px=1.3, full_well_e=1500.0, read_noise_e=25.0, bit_depth=16,
                         background=0.06, albedo=0.55, ambient=0.25,
                         light_dir_cam=(-0.4, -0.5, -0.77), clutter=8, occluder=occ)
    img = render_sphere(cam, c, 25.0, options=opts, rng=np.random.default_rng(4))
    cand = find_sphere(img)
    assert cand and np.linalg.norm(cand.center_px - centre) < 15.0  # coarse: 0.15 r
    res = extract_edges(img, cand)
    assert res.ok and res.kept_count > 150
    outline = exact_outline_px(cam, c, 25.0, n=4000)
    d = _signed_distance_to_polyline(res.points_px, outline)
    assert abs(d.mean()) < 0.15 and np.abs(d).max() < 3.0
    n = np.asarray(occ.normal) / np.linalg.norm(occ.normal)
    assert ((res.points_px - np.asarray(occ.point_px)) @ n).max() < -1.0


def test_camera_option_removes_the_off_axis_limb_bias(paper_camera):
    """A sphere 26 deg off axis, lit from the camera (the simulator's default): with
    ``camera=`` the shading model uses the exact perspective normals, so the edge
    offsets have no first harmonic around the outline and the centre image is right
    to a few thousandths of a pixel; the orthographic-disc model (``focal_px`` only)
    leaves a first harmonic and a larger centre error."""
    from cmmvision.calibration.centers import estimate_center
    from cmmvision.sim.spheres import (
        RenderOptions,
        exact_outline_px,
        render_sphere,
        true_center_px,
    )

    cam = paper_camera
    c = np.array([-99.04682874592568, -32.21551424500177, 217.60777905142209])
    img = render_sphere(cam, c, 25.0, options=RenderOptions(full_well_e=None, bit_depth=16))
    outline = exact_outline_px(cam, c, 25.0, n=4000)
    truth = true_center_px(cam, c)
    radial = truth - np.array([cam.cx, cam.cy])
    errs, harmonics = [], []
    for opts in (EdgeOptions(camera=cam), EdgeOptions(focal_px=cam.fx)):
        res = extract_edges(img, options=opts)
        assert res.ok
        d = _signed_distance_to_polyline(res.points_px, outline)
        v = res.points_px - outline.mean(axis=0)
        ang = np.arctan2(v[:, 1], v[:, 0]) - np.arctan2(radial[1], radial[0])
        design = np.column_stack([np.ones_like(ang), np.cos(ang), np.sin(ang)])
        harmonics.append(float(np.hypot(*np.linalg.lstsq(design, d, rcond=None)[0][1:])))
        est = estimate_center(res.points_px, cam, "cone", diameter_mm=25.0)
        errs.append(float(np.linalg.norm(est.center_px - truth)))
    assert harmonics[0] < 0.002 and errs[0] < 0.002
    assert harmonics[1] > 2 * harmonics[0] and errs[1] > 2 * errs[0]


def test_edge_options_camera_must_be_a_camera():
    with pytest.raises(ValueError, match="camera"):
        EdgeOptions(camera=object())


def _sectors_seen(points, centre, n=48):
    v = np.asarray(points) - centre
    a = np.arctan2(v[:, 1], v[:, 0]) % (2 * np.pi)
    return len(np.unique((a / (2 * np.pi) * n).astype(int) % n))


def test_egg_shaped_outline_in_a_distorted_corner_is_seen_all_round():
    """A 170 px sphere 50 deg off the axis of the ``wide`` preset's 3.5 mm lens: its
    captured outline is egg-shaped (4 px from the best ellipse), the detector's coarse
    ellipse misses the lit side by several px, and a band around it saw only half the
    outline (centre image 0.04 px off).  With the camera, the filters work in ideal
    pixels and a second search follows the outline predicted from the tangent cone:
    the outline is seen all round and the centre image is right to 0.01 px."""
    from cmmvision.calibration.centers import estimate_center
    from cmmvision.sim.sessions import load_preset
    from cmmvision.sim.spheres import exact_outline_px, render_sphere, true_center_px

    preset = load_preset("wide")
    cam = preset.camera
    c = np.array([-72.43822193801853, -56.707659826029804, 76.9017571518974])
    img = render_sphere(cam, c, 25.0, options=preset.render, rng=np.random.default_rng(3))
    outline = exact_outline_px(cam, c, 25.0, n=4000)
    cand = find_sphere(img)
    assert cand
    # the coarse ellipse is far from part of the outline (what made the band miss it)
    assert np.abs(cand.radial_distance_px(outline)).max() > 5.0
    res = extract_edges(img, cand, options=EdgeOptions(camera=cam))
    assert res.ok
    assert _sectors_seen(res.points_px, outline.mean(axis=0)) == 48
    d = _signed_distance_to_polyline(res.points_px, outline)
    assert abs(d.mean()) < 0.01 and np.abs(d).max() < 0.3
    for method in ("paper", "cone"):
        est = estimate_center(res.points_px, cam, method, diameter_mm=25.0)
        assert np.linalg.norm(est.center_px - true_center_px(cam, c)) < 0.01


def test_small_sphere_edge_model_is_unbiased(paper_camera):
    """A 30 px sphere on the axis under the presets' shading (35 % ambient): the
    samples of the inside are blurred shading, fitted with blurred normals (the PSF's
    Laplacian term); with the unblurred normals the fitted ambient came out low and
    the modelled edge 0.015 px outside the silhouette."""
    from cmmvision.sim.spheres import RenderOptions, exact_outline_px, render_sphere

    cam = paper_camera
    c = np.array([0.0, 0.0, cam.fx * 25.0 / 30.0])
    opts = RenderOptions(psf_sigma_px=0.7, full_well_e=None, bit_depth=16)
    img = render_sphere(cam, c, 25.0, options=opts)
    outline = exact_outline_px(cam, c, 25.0, n=4000)
    res = extract_edges(img, options=EdgeOptions(camera=cam))
    assert res.ok
    d = _signed_distance_to_polyline(res.points_px, outline)
    assert abs(d.mean()) < 0.006


def _paper_sphere_intensity(psf_sigma_px: float):
    from cmmvision.sim.sessions import load_preset
    from cmmvision.sim.spheres import RenderOptions, SphereSpec, render_frame_intensity

    p = load_preset("paper")
    spec = SphereSpec((20.0, -15.0, 200.0), 25.0)
    return p.camera, render_frame_intensity(p.camera, [spec],
                                            RenderOptions(psf_sigma_px=psf_sigma_px))


def test_edges_report_the_image_formation_they_estimated():
    from cmmvision.sim.spheres import RenderOptions, add_sensor_noise

    cam, inten = _paper_sphere_intensity(1.2)
    img = add_sensor_noise(inten, RenderOptions(), np.random.default_rng(1))
    res = extract_edges(img, find_sphere(img), options=EdgeOptions(camera=cam))
    rep = res.model_report
    assert res.ok and rep["edge"] == "model" and rep["shading_model"] is True
    assert abs(rep["blur_sigma_px"] - 1.2) < 0.15
    assert rep["profile_misfit"] < 0.02 and 0.3 < rep["limb_darkening"] <= 1.0
    assert rep["offset_px"] == pytest.approx(res.offset_px, abs=1e-4)
    assert "saturated_fraction" not in rep  # nothing clipped
    plain = extract_edges(img, find_sphere(img), options=NONE)
    assert plain.model_report == {"edge": "gaussian", "offset_px": 0.0}


def test_edges_fall_back_to_the_gaussian_edge_where_the_model_does_not_fit():
    from cmmvision.sim.spheres import RenderOptions, add_sensor_noise

    cam, inten = _paper_sphere_intensity(1.0)
    # a camera's strong sharpening: overshoot and ringing the edge model has no term for
    sharp = np.clip(inten + 6.0 * (inten - cv2.GaussianBlur(inten, (0, 0), 1.5)), 0.0, 1.0)
    img = add_sensor_noise(sharp, RenderOptions(), np.random.default_rng(1))
    cand = find_sphere(img)
    auto = extract_edges(img, cand, options=EdgeOptions(camera=cam))
    plain = extract_edges(img, cand, options=EdgeOptions(camera=cam, bias_correction="none"))
    forced = extract_edges(img, cand, options=EdgeOptions(camera=cam, bias_correction="model"))
    assert auto.model_report["edge"] == "gaussian (edge model did not fit)"
    assert auto.model_report["profile_misfit"] > 0.08
    np.testing.assert_array_equal(auto.points_px, plain.points_px)
    assert auto.offset_px == 0.0
    assert forced.model_report["edge"] == "model" and forced.offset_px != 0.0


def test_edges_drop_profiles_clipped_at_saturation():
    from cmmvision.sim.spheres import RenderOptions, add_sensor_noise

    cam, inten = _paper_sphere_intensity(0.8)
    img = add_sensor_noise(np.clip(1.7 * inten, 0.0, 1.0), RenderOptions(),
                           np.random.default_rng(1))
    from cmmvision.calibration.detect import sphere_candidates

    assert not find_sphere(img)  # the clipped inside looks flat to the blob detector
    res = extract_edges(img, sphere_candidates(img)[0], options=EdgeOptions(camera=cam))
    frac = res.model_report["saturated_fraction"]
    assert res.ok and 0.05 < frac < 0.9
    assert res.counts["saturation"] == res.kept_count
    assert res.counts["saturation"] < res.counts["curvature"]
