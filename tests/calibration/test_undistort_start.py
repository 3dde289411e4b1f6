"""``Camera.undistort_points(start=...)``: the speed path of the edge model starts its
undistortions from nearby points' (same tolerance, same answer)."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.mark.parametrize("cam_name", ["paper_camera", "wide_camera"])
def test_start_gives_the_same_tight_undistortion(request, cam_name):
    cam = request.getfixturevalue(cam_name)
    rng = np.random.default_rng(3)
    pts = rng.uniform([20.0, 20.0], [1260.0, 1004.0], size=(400, 2))
    plain = cam.undistort_points(pts)
    # (the wide lens's far corners lie outside its model's monotonic region: NaN)
    keep = np.all(np.isfinite(plain), axis=1)
    assert keep.sum() > 300
    pts, plain = pts[keep], plain[keep]
    # starts of several qualities: exact, nearby (a point 1 px away), farther (10 px,
    # replaced by the distortion-free guess: more than 1 px off), NaN (the same),
    # and OpenCV's quick undistortion
    near = cam.undistort_points(pts + np.array([1.0, -1.0]))
    far = cam.undistort_points(pts + np.array([-10.0, 10.0]))
    nan = np.full_like(plain, np.nan)
    for start in (plain, near, far, nan, "opencv"):
        got = cam.undistort_points(pts, start=start)
        assert np.all(np.isfinite(got))
        # both meet the 1e-9 px tolerance on the re-distorted point
        np.testing.assert_allclose(cam.distort_normalized(got), pts, atol=1e-8, rtol=0)
        np.testing.assert_allclose(got, plain, atol=1e-11, rtol=0)


def test_start_of_the_wrong_shape_is_refused(paper_camera):
    with pytest.raises(ValueError, match="start must have shape"):
        paper_camera.undistort_points(np.zeros((3, 2)) + 500.0, start=np.zeros((2, 2)))


def test_start_is_where_newton_begins(wide_camera):
    pts = np.array([[100.0, 120.0], [640.0, 512.0], [1150.0, 900.0]])
    exact = wide_camera.undistort_points(pts)
    # one step allowed: from the exact start it has converged, from the
    # distortion-free guess (several px off in the corners) it has not
    np.testing.assert_allclose(wide_camera.undistort_points(pts, start=exact, max_iter=1),
                               exact, atol=1e-12, rtol=0)
    cold = wide_camera.undistort_points(pts, max_iter=1)
    assert np.isnan(cold[0]).all() and np.isnan(cold[2]).all()


@pytest.mark.parametrize("cam_name", ["paper_camera", "wide_camera"])
def test_opencv_start_keeps_the_valid_region(request, cam_name):
    """Beyond the image too: the points that do not converge are the same."""
    cam = request.getfixturevalue(cam_name)
    g = np.stack(np.meshgrid(np.linspace(-20, 1299, 67), np.linspace(-20, 1043, 55)),
                 -1).reshape(-1, 2)
    plain = cam.undistort_points(g)
    fast = cam.undistort_points(g, start="opencv")
    ok = np.all(np.isfinite(plain), axis=1)
    np.testing.assert_array_equal(np.all(np.isfinite(fast), axis=1), ok)
    np.testing.assert_allclose(fast[ok], plain[ok], atol=1e-11, rtol=0)


def test_unknown_start_name_is_refused(paper_camera):
    with pytest.raises(ValueError, match="'opencv'"):
        paper_camera.undistort_points(np.zeros((3, 2)) + 500.0, start="cv")
