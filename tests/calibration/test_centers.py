from __future__ import annotations

import numpy as np
import pytest

from cmmvision.calibration.centers import (
    METHODS,
    estimate_center,
    sphere_outline_px,
    tangent_cone_rays,
)
from cmmvision.calibration.conics import FailedFit

RADIUS = 12.5


def _case(camera, center):
    c = np.asarray(center, dtype=float)
    return c, camera.project(c)[0], sphere_outline_px(camera, c, RADIUS, 500)


def test_centers_tangent_rays_touch_the_sphere():
    c = np.array([40.0, -30.0, 250.0])
    rays = tangent_cone_rays(c, RADIUS, 64)
    # distance from C to each ray equals R, and rays are unit
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0)
    np.testing.assert_allclose(np.linalg.norm(np.cross(rays, c), axis=1), RADIUS, rtol=1e-12)


@pytest.mark.parametrize("method", ["paper", "conic", "cone"])
def test_centers_exact_outline_gives_exact_centre(wide_camera, method):
    # far off axis on a strongly distorted lens: every exact method is exact
    c, truth, outline = _case(wide_camera, [170.0, -120.0, 320.0])
    est = estimate_center(outline, wide_camera, method, diameter_mm=2 * RADIUS)
    assert est
    np.testing.assert_allclose(est.center_px, truth, atol=1e-6)
    assert est.method == method


def test_centers_conventional_is_biased_off_axis(wide_camera):
    c, truth, outline = _case(wide_camera, [170.0, -120.0, 320.0])
    est = estimate_center(outline, wide_camera, "conventional")
    err = np.linalg.norm(est.center_px - truth)
    assert err > 0.02  # the outline's centre is not the centre's image
    # on the optical axis there is no perspective bias
    c0, truth0, outline0 = _case(wide_camera.without_distortion(), [0.0, 0.0, 320.0])
    est0 = estimate_center(outline0, wide_camera.without_distortion(), "conventional")
    assert np.linalg.norm(est0.center_px - truth0) < 1e-6


def test_centers_cone_gives_3d_centre_and_honest_covariance(paper_camera, rng):
    c, truth, outline = _case(paper_camera, [60.0, 40.0, 420.0])
    errs, sig = [], []
    for _ in range(40):
        pts = outline + rng.normal(0, 0.05, outline.shape)
        est = estimate_center(pts, paper_camera, "cone", diameter_mm=2 * RADIUS)
        errs.append(est.center_px - truth)
        sig.append(np.sqrt(np.diag(est.cov_px)))
        assert est.center_cam_mm is not None
        assert np.linalg.norm(est.center_cam_mm - c) < 1.0
    errs = np.array(errs)
    # the reported sigma matches the Monte-Carlo scatter within 35 %
    ratio = errs.std(axis=0) / np.mean(sig, axis=0)
    assert np.all((ratio > 0.65) & (ratio < 1.35)), ratio
    # and there is no bias beyond 3 standard errors
    assert np.all(np.abs(errs.mean(axis=0)) < 3 * errs.std(axis=0) / np.sqrt(len(errs)) + 1e-4)


def test_centers_cone_estimates_known_edge_shift(paper_camera, rng):
    c, truth, outline = _case(paper_camera, [150.0, 110.0, 380.0])
    centre = outline.mean(axis=0)
    inward = (centre - outline) / np.linalg.norm(centre - outline, axis=1)[:, None]
    pts = outline + 0.3 * inward + rng.normal(0, 0.02, outline.shape)
    est = estimate_center(pts, paper_camera, "cone", diameter_mm=2 * RADIUS,
                          distance_mm=float(np.linalg.norm(c)))
    assert est.edge_offset_px == pytest.approx(0.3, abs=0.01)
    np.testing.assert_allclose(est.center_px, truth, atol=0.01)
    known = estimate_center(pts, paper_camera, "cone", diameter_mm=2 * RADIUS,
                            edge_offset_px=0.3)
    assert np.linalg.norm(known.center_cam_mm - c) < 0.2


def test_centers_failures_are_values(paper_camera):
    est = estimate_center(np.array([[1.0, 2.0], [3.0, 4.0]]), paper_camera, "paper")
    assert not est and isinstance(est, FailedFit)
    with pytest.raises(ValueError, match="unknown method"):
        estimate_center(np.zeros((10, 2)), paper_camera, "magic")
    with pytest.raises(ValueError, match="diameter"):
        estimate_center(np.zeros((10, 2)), paper_camera, "cone")
    assert set(METHODS) == {"conventional", "paper", "conic", "cone"}


def test_centers_occluder_run_does_not_bias_the_fit(paper_camera, rng):
    # 25 % of the outline replaced by a straight occluder edge through it
    c = np.array([120.0, -60.0, 380.0])
    truth = paper_camera.project(c)[0]
    outline = sphere_outline_px(paper_camera, c, RADIUS, 400)
    centre = outline.mean(axis=0)
    direction = np.array([0.6, 0.8])
    depth = (outline - centre) @ direction
    hidden = depth > np.quantile(depth, 0.75)
    cut = float(np.min(depth[hidden]))
    line = outline[hidden] - ((depth[hidden] - cut)[:, None] * direction[None, :])
    pts = np.vstack([outline[~hidden], line]) + rng.normal(0, 0.05, (400, 2))
    for method in ("paper", "conic", "cone"):
        est = estimate_center(pts, paper_camera, method, diameter_mm=2 * RADIUS)
        assert np.linalg.norm(est.center_px - truth) < 0.05, method
        assert est.n_points < 330
        plain = estimate_center(pts, paper_camera, method, diameter_mm=2 * RADIUS, robust=False)
        assert np.linalg.norm(plain.center_px - truth) > 0.5


def test_centers_cone_covariance_counts_correlated_edge_noise(paper_camera, rng):
    # edge errors correlated over neighbouring points (a blurred image spreads one
    # pixel's noise over several): the independent-points formula claims too much
    from scipy.ndimage import gaussian_filter1d

    c, truth, outline = _case(paper_camera, [60.0, 40.0, 420.0])
    outline = sphere_outline_px(paper_camera, c, RADIUS, 700)
    inward = outline.mean(axis=0) - outline
    inward /= np.linalg.norm(inward, axis=1)[:, None]
    errs, sig, naive = [], [], []
    for _ in range(120):
        e = gaussian_filter1d(rng.normal(0, 1, len(outline)), 2.0, mode="wrap")
        pts = outline + 0.1 * (e / e.std())[:, None] * inward
        est = estimate_center(pts, paper_camera, "cone", diameter_mm=2 * RADIUS, robust=False)
        errs.append(est.center_px - truth)
        sig.append(np.trace(est.cov_px))
        naive.append(0.1 ** 2 * 2 / len(pts))  # sigma^2 (J^T J)^-1 of the centre, roughly
    observed = np.trace(np.cov(np.array(errs).T))
    ratio = np.sqrt(observed / np.mean(sig))
    assert 0.8 < ratio < 1.3, ratio
    # the formula for independent points would be off by far more
    assert np.sqrt(observed / np.mean(naive)) > 2.0


def test_correlated_covariance_is_the_plain_one_for_independent_errors(rng):
    from cmmvision.calibration.centers import correlated_covariance

    ang = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    xy = np.column_stack([np.cos(ang), np.sin(ang)])
    jac = np.column_stack([np.cos(ang), np.sin(ang), np.ones_like(ang)])
    e = rng.normal(0, 0.3, 400)
    e -= jac @ np.linalg.lstsq(jac, e, rcond=None)[0]  # a fit's residuals
    cov, lag = correlated_covariance(jac, e, xy)
    plain = float(e @ e) / (400 - 3) * np.linalg.inv(jac.T @ jac)
    assert lag < 3.0
    np.testing.assert_allclose(np.diag(cov), np.diag(plain), rtol=0.35)
    # a smooth error pattern (a whole arc off the model) gets a long bandwidth
    e2 = e + 0.5 * np.sin(3 * ang)
    assert correlated_covariance(jac, e2, xy)[1] > 10.0
