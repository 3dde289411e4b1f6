from __future__ import annotations

import numpy as np
import pytest

from cmmvision.calibration.conics import (
    CharacteristicEllipse,
    Ellipse,
    FailedFit,
    conic_to_ellipse,
    direct_conic_fit,
    ellipse_to_conic,
)


def _noisy(e: Ellipse, n: int, sigma: float, rng: np.random.Generator) -> np.ndarray:
    return e.sample(n) + rng.normal(0.0, sigma, (n, 2))


def test_conics_exact_points_recover_ellipse_far_from_origin():
    # far from the origin and large offsets: the direct fit must be centred and scaled
    truth = Ellipse([2.0e4, -1.3e4], 40.0, 22.0, 0.7)
    fit = Ellipse.from_estimate(truth.sample(50))
    assert fit
    np.testing.assert_allclose(fit.center, truth.center, atol=1e-6)
    assert fit.a == pytest.approx(40.0, abs=1e-8)
    assert fit.b == pytest.approx(22.0, abs=1e-8)
    assert fit.theta == pytest.approx(0.7, abs=1e-10)
    assert fit.rms < 1e-8


def test_conics_direct_fit_alone_is_exact_on_exact_points():
    truth = Ellipse([300.0, 200.0], 50.0, 30.0, -0.4)
    coef = direct_conic_fit(truth.sample(40))
    assert not isinstance(coef, FailedFit)
    np.testing.assert_allclose(coef, truth.conic, atol=1e-10)
    c, a, b, th = conic_to_ellipse(ellipse_to_conic([1.0, 2.0], 3.0, 2.0, 0.3))
    np.testing.assert_allclose(c, [1.0, 2.0])
    assert (a, b, th) == pytest.approx((3.0, 2.0, 0.3))


def test_conics_geometric_refinement_beats_direct_fit_on_partial_arc(rng):
    # a short arc with noise: the algebraic fit is biased, orthogonal distances are not
    truth = Ellipse([0.0, 0.0], 60.0, 45.0, 0.2)
    t = np.linspace(-1.2, 1.2, 300)
    local = np.column_stack([60 * np.cos(t), 45 * np.sin(t)])
    errs_direct, errs_geo = [], []
    for _ in range(30):
        pts = local @ np.array([[np.cos(0.2), np.sin(0.2)], [-np.sin(0.2), np.cos(0.2)]])
        pts = pts + rng.normal(0, 0.3, pts.shape)
        direct = Ellipse.from_estimate(pts, refine=False)
        geo = Ellipse.from_estimate(pts)
        errs_direct.append(np.linalg.norm(direct.center - truth.center))
        errs_geo.append(np.linalg.norm(geo.center - truth.center))
    assert np.mean(errs_geo) < 0.8 * np.mean(errs_direct)


def test_conics_residuals_are_signed_orthogonal_distances():
    e = Ellipse([10.0, -5.0], 8.0, 3.0, 0.0)
    pts = np.array([[20.0, -5.0], [10.0, -7.0], [10.0, 0.0]])
    np.testing.assert_allclose(e.residuals(pts), [2.0, -1.0, 2.0], atol=1e-12)


def test_conics_failed_fit_is_falsy_with_reason():
    few = Ellipse.from_estimate(np.zeros((3, 2)) + [[0, 0], [1, 0], [0, 1]])
    assert not few and isinstance(few, FailedFit) and "at least 6" in few.reason
    line = Ellipse.from_estimate(np.column_stack([np.arange(20.0), 2 * np.arange(20.0)]))
    assert not line and isinstance(line, FailedFit)
    with pytest.raises(ValueError, match="shape"):
        Ellipse.from_estimate(np.zeros((10, 3)))


def test_conics_characteristic_ellipse_exact_and_tied_to_origin(rng):
    theta = 2.3
    truth = Ellipse(0.35 * np.array([np.cos(theta), np.sin(theta)]), 0.05, 0.04, theta)
    ce = CharacteristicEllipse.from_estimate(truth.sample(200))
    assert ce
    assert (ce.a, ce.b, ce.theta, ce.d) == pytest.approx((0.05, 0.04, theta, 0.35), abs=1e-10)
    # noisy: the fitted major axis passes through the origin by construction
    noisy = CharacteristicEllipse.from_estimate(_noisy(truth, 300, 2e-4, rng))
    assert noisy
    e = noisy.ellipse
    direction = e.center / np.linalg.norm(e.center)
    axis = np.array([np.cos(e.theta), np.sin(e.theta)])
    assert abs(direction[0] * axis[1] - direction[1] * axis[0]) < 1e-12
    assert noisy.d == pytest.approx(0.35, abs=1e-4)


def test_conics_characteristic_ellipse_near_principal_point(rng):
    truth = Ellipse([1e-4, -2e-4], 0.03, 0.0299, np.arctan2(-2e-4, 1e-4))
    ce = CharacteristicEllipse.from_estimate(_noisy(truth, 300, 1e-5, rng))
    assert ce
    np.testing.assert_allclose(ce.center, truth.center, atol=3e-5)
