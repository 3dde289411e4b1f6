"""The sphere renderer against independent computations of the silhouette."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from cmmvision.camera import Camera
from cmmvision.sim import spheres as S

FLAT = S.RenderOptions(ambient=1.0, psf_sigma_px=0.0, full_well_e=None, background=0.0,
                       albedo=1.0)


def conic_center_px(camera: Camera, center_cam, diameter_mm):
    """Closed form, no distortion: the tangent cone x^T (a a^T - cos^2(rho) I) x = 0
    mapped to pixels by K^-T Q K^-1; its centre solves the conic's 2x2 linear system."""
    c = np.asarray(center_cam, float)
    a = c / np.linalg.norm(c)
    cos2 = 1.0 - (diameter_mm / 2 / np.linalg.norm(c)) ** 2
    q = np.outer(a, a) - cos2 * np.eye(3)
    kinv = np.linalg.inv(camera.matrix)
    cq = kinv.T @ q @ kinv
    return np.linalg.solve(cq[:2, :2], -cq[:2, 2])


def subpixel_edges(img, center, radius, n=720):
    """Half-level crossings of a coverage image along rays from an interior point."""
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    t = np.linspace(0.4 * radius, 1.6 * radius, int(2.4 * radius * 8))
    pts = []
    for a in ang:
        u = center[0] + t * np.cos(a)
        v = center[1] + t * np.sin(a)
        prof = map_coordinates(img, [v, u], order=1)
        k = np.nonzero((prof[:-1] >= 0.5) & (prof[1:] < 0.5))[0][-1]
        f = (prof[k] - 0.5) / (prof[k] - prof[k + 1])
        pts.append([u[k] + f * (u[k + 1] - u[k]), v[k] + f * (v[k + 1] - v[k])])
    return np.array(pts)


def test_numpy_distortion_matches_opencv(rng):
    for d in ([-0.12, 0.08, 2e-4, -1e-4], [-0.12, 0.08, 2e-4, -1e-4, -0.01],
              [-0.2, 0.05, 1e-3, -2e-3, 0.01, 0.1, -0.02, 0.005],
              [-0.2, 0.05, 1e-3, -2e-3, 0.01, 0.1, -0.02, 0.005, 1e-3, -2e-3, 3e-4, 1e-4]):
        cam = Camera.from_focal(1280, 1024, 6.0, 0.0053, distortion=d)
        xy = rng.uniform(-0.6, 0.6, size=(500, 2))
        want = cam.project(np.column_stack([xy, np.ones(500)]))
        np.testing.assert_allclose(S._distort_numpy(cam, xy), want, atol=1e-9)


def test_undistort_px_matches_camera(paper_camera, rng):
    wide = Camera.from_focal(1280, 1024, 3.5, 0.0053, distortion=(-0.25, 0.06, 3e-4, -2e-4, 0),
                             principal_px=(644.0, 515.0))
    for cam in (paper_camera, wide):
        px = rng.uniform([0, 0], [1279, 1023], size=(3000, 2))
        fast = S.undistort_px(cam, px)
        assert np.all(np.isfinite(fast))
        np.testing.assert_allclose(fast, cam.undistort_points(px), atol=1e-12)
        np.testing.assert_allclose(cam.distort_normalized(fast), px, atol=1e-8)


def test_exact_outline_lies_on_tangent_cone(paper_camera):
    c = np.array([60.0, -35.0, 420.0])
    pts = S.exact_outline_px(paper_camera, c, 25.0, 400)
    rays = paper_camera.rays(pts)
    ang = np.arccos(rays @ (c / np.linalg.norm(c)))
    np.testing.assert_allclose(ang, np.arcsin(12.5 / np.linalg.norm(c)), atol=1e-10)
    # uniform in arc length
    seg = np.hypot(*np.diff(np.vstack([pts, pts[:1]]), axis=0).T)
    assert seg.std() / seg.mean() < 1e-3


def test_exact_ellipse_center_equals_conic_center_without_distortion(paper_camera):
    cam = paper_camera.without_distortion()
    for c in ([0.0, 0.0, 300.0], [80.0, -60.0, 250.0], [-140.0, 90.0, 330.0]):
        got = S.exact_ellipse_center_px(cam, c, 25.0)
        np.testing.assert_allclose(got, conic_center_px(cam, c, 25.0), atol=1e-7)
        assert S.exact_ellipse_px(cam, c, 25.0).fit_max_px < 1e-9  # the outline is an ellipse
    # with distortion it is only nearly one; the fit reports by how much
    ell = S.exact_ellipse_px(paper_camera, [-140.0, 90.0, 330.0], 25.0)
    assert 1e-5 < ell.fit_max_px < 0.05 and ell.fit_rms_px < ell.fit_max_px
    assert set(ell.to_json()) == {"center_px", "semi_axes_px", "angle_rad", "fit_rms_px",
                                  "fit_max_px"}


def test_render_centroid_equals_conic_center_without_distortion(paper_camera):
    """The area centroid of an ellipse is its centre: the coverage-weighted centroid of a
    flat-shaded render must sit on the closed-form conic centre."""
    cam = paper_camera.without_distortion()
    for c in ([0.0, 0.0, 300.0], [80.0, -60.0, 250.0], [-140.0, 90.0, 330.0]):
        img = S.render_frame_intensity(cam, [S.SphereSpec(tuple(c), 25.0)], FLAT)
        v, u = np.nonzero(img)
        w = img[v, u]
        centroid = np.array([(w * u).sum(), (w * v).sum()]) / w.sum()
        exact = conic_center_px(cam, c, 25.0)
        assert np.hypot(*(centroid - exact)) < 0.005
        # and the covered area is the ellipse's area (8x8 sub-samples: within 0.05 %)
        ell = S.exact_ellipse_px(cam, c, 25.0)
        assert w.sum() == pytest.approx(np.pi * np.prod(ell.semi_axes_px), rel=5e-4)


@pytest.mark.parametrize("center", [[0.0, 0.0, 160.0], [95.0, -70.0, 230.0],
                                    [-150.0, 100.0, 300.0]])
def test_render_fitted_ellipse_center_matches_exact(paper_camera, center):
    """With distortion, noise 0: cv2.fitEllipse on sub-pixel edges of the rendered silhouette
    agrees with the exact outline's ellipse centre to 0.02 px."""
    img = S.render_frame_intensity(paper_camera, [S.SphereSpec(tuple(center), 25.0)], FLAT)
    ell = S.exact_ellipse_px(paper_camera, center, 25.0)
    edges = subpixel_edges(img, ell.center_px, float(ell.semi_axes_px.mean()))
    (cu, cv), _, _ = cv2.fitEllipse(edges.astype(np.float32))
    assert np.hypot(cu - ell.center_px[0], cv - ell.center_px[1]) < 0.02
    # the edge points themselves lie on the exact outline
    assert np.abs(np.linalg.norm(edges - ell.center_px, axis=1).mean()
                  - ell.semi_axes_px.mean()) < 0.5


def test_on_axis_true_center_equals_ellipse_center(paper_camera):
    radial = Camera(1280, 1024, paper_camera.matrix, np.array([-0.12, 0.08, 0, 0, -0.01]),
                    0.0053)
    for cam in (paper_camera.without_distortion(), radial):
        c = np.array([0.0, 0.0, 200.0])
        np.testing.assert_allclose(S.true_center_px(cam, c), cam.principal_px, atol=1e-12)
        np.testing.assert_allclose(S.exact_ellipse_center_px(cam, c, 25.0), cam.principal_px,
                                   atol=1e-6)
        img = S.render_frame_intensity(cam, [S.SphereSpec(tuple(c), 25.0)], FLAT)
        v, u = np.nonzero(img)
        w = img[v, u]
        centroid = np.array([(w * u).sum(), (w * v).sum()]) / w.sum()
        assert np.hypot(*(centroid - cam.principal_px)) < 0.005


def test_band_shortcut_equals_full_supersampling(paper_camera):
    """Classifying pixels away from the outline from their centre changes no coverage."""
    spec = [S.SphereSpec((40.0, 30.0, 400.0), 25.0), S.SphereSpec((-160.0, 120.0, 900.0), 25.0)]
    fast = S.render_frame_intensity(paper_camera, spec, FLAT)
    full = S.render_frame_intensity(paper_camera, spec,
                                    S.RenderOptions(**{**FLAT.__dict__, "band_factor": 1e6}))
    partial = (full > 0) & (full < 1)
    assert partial.sum() > 300
    np.testing.assert_allclose(fast, full, atol=1e-12)
    # with shading, only the interior (centre-sampled vs sub-sample mean) may differ, slightly
    opts = S.RenderOptions(psf_sigma_px=0.0, full_well_e=None, light_dir_cam=(-0.3, -0.4, -0.8))
    fast = S.render_frame_intensity(paper_camera, spec, opts)
    full = S.render_frame_intensity(paper_camera, spec,
                                    S.RenderOptions(**{**opts.__dict__, "band_factor": 1e6}))
    np.testing.assert_allclose(fast[partial], full[partial], atol=1e-12)
    assert np.abs(fast - full).max() < 2e-3


def test_render_bit_depth_noise_and_range(paper_camera, rng):
    c = (20.0, 10.0, 300.0)
    img8 = S.render_sphere(paper_camera, c, 25.0, rng=np.random.default_rng(1))
    assert img8.dtype == np.uint8 and img8.shape == (1024, 1280)
    img16 = S.render_sphere(paper_camera, c, 25.0,
                            options=S.RenderOptions(bit_depth=16), rng=np.random.default_rng(1))
    assert img16.dtype == np.uint16
    # background noise: shot + read noise of 0.04 * 10000 e- and 12 e- RMS
    bg = img16[:200, :200].astype(float) / 65535
    expected = np.sqrt(0.04 * 10000 + 12**2) / 10000
    assert bg.mean() == pytest.approx(0.04, abs=2e-4)
    assert bg.std() == pytest.approx(expected, rel=0.03)
    # the sphere is bright where it is, dark elsewhere
    u, v = S.true_center_px(paper_camera, c)
    assert img8[int(round(v)), int(round(u))] > 180
    # same seed, same image
    again = S.render_sphere(paper_camera, c, 25.0, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(img8, again)


def test_psf_blur_preserves_centroid(paper_camera):
    cam = paper_camera.without_distortion()
    c = (70.0, -40.0, 260.0)
    sharp = S.render_frame_intensity(cam, [S.SphereSpec(c, 25.0)], FLAT)
    blurred = S.render_frame_intensity(
        cam, [S.SphereSpec(c, 25.0)], S.RenderOptions(**{**FLAT.__dict__, "psf_sigma_px": 1.5}))
    assert blurred.max() <= 1.0 and np.abs(blurred - sharp).max() > 0.2
    v, u = np.mgrid[0:1024, 0:1280]
    for img in (sharp, blurred):
        cen = np.array([(img * u).sum(), (img * v).sum()]) / img.sum()
        assert np.hypot(*(cen - conic_center_px(cam, c, 25.0))) < 0.005
    assert blurred.sum() == pytest.approx(sharp.sum(), rel=1e-6)


def test_occluder_hides_outline_and_clutter_stays_clear(paper_camera):
    c = (10.0, 5.0, 200.0)
    spec = [S.SphereSpec(c, 25.0)]
    ell = S.exact_ellipse_px(paper_camera, c, 25.0)
    occ = S.Occluder.covering(ell.center_px, float(ell.semi_axes_px.mean()), 0.25, 0.0, 0.6)
    base = S.RenderOptions(full_well_e=None, psf_sigma_px=0.0)
    clean = S.render_frame_intensity(paper_camera, spec, base)
    hidden = S.render_frame_intensity(paper_camera, spec,
                                      S.RenderOptions(**{**base.__dict__, "occluder": occ}))
    outline = S.exact_outline_px(paper_camera, c, 25.0, 360, uniform="angle")
    iu, iv = np.round(outline).astype(int).T
    changed = np.abs(hidden[iv, iu] - 0.6) < 1e-9
    assert 0.18 < changed.mean() < 0.32
    # the hidden arc faces +u (direction 0)
    assert outline[changed, 0].min() > ell.center_px[0]
    cluttered = S.render_frame_intensity(paper_camera, spec,
                                         S.RenderOptions(**{**base.__dict__, "clutter": 12}),
                                         np.random.default_rng(5))
    u0, v0, u1, v1 = S.sphere_roi_px(paper_camera, c, 25.0, 4)
    np.testing.assert_allclose(cluttered[v0:v1, u0:u1], clean[v0:v1, u0:u1], atol=1e-12)
    assert (np.abs(cluttered - clean) > 0.05).sum() > 1000


def test_render_rejects_bad_input(paper_camera):
    with pytest.raises(ValueError, match="not in front of the camera"):
        S.render_sphere(paper_camera, (0, 0, -100), 25.0)
    with pytest.raises(ValueError, match="diameter_mm must be positive"):
        S.render_sphere(paper_camera, (0, 0, 100), 0.0)
    with pytest.raises(ValueError, match="bit_depth must be 8 or 16"):
        S.RenderOptions(bit_depth=12)


def test_two_spheres_blur_like_the_whole_frame(paper_camera):
    """Blurring only the rendered region equals blurring the whole frame."""
    spec = [S.SphereSpec((-60.0, 0.0, 400.0), 25.0), S.SphereSpec((-40.0, 10.0, 420.0), 25.0)]
    opts = S.RenderOptions(full_well_e=None, psf_sigma_px=1.2)
    roi_blur = S.render_frame_intensity(paper_camera, spec, opts)
    sharp = S.render_frame_intensity(paper_camera, spec,
                                     S.RenderOptions(**{**opts.__dict__, "psf_sigma_px": 0.0}))
    k = 2 * int(np.ceil(4 * 1.2)) + 1
    whole = cv2.GaussianBlur(sharp, (k, k), 1.2, borderType=cv2.BORDER_REPLICATE)
    np.testing.assert_allclose(roi_blur, whole, atol=1e-12)


@pytest.mark.parametrize("center", [[0.0, 0.0, 160.0], [95.0, -70.0, 230.0],
                                    [-150.0, 100.0, 300.0], [260.0, 190.0, 520.0]])
def test_render_silhouette_matches_exact_outline_polygon(paper_camera, center):
    """With distortion: the rendered coverage has the area and the centroid of the polygon
    through 4000 exact outline points (shoelace formulas), independently of any fit."""
    img = S.render_frame_intensity(paper_camera, [S.SphereSpec(tuple(center), 25.0)], FLAT)
    v, u = np.nonzero(img)
    w = img[v, u]
    centroid = np.array([(w * u).sum(), (w * v).sum()]) / w.sum()
    p = S.exact_outline_px(paper_camera, center, 25.0, 4000)
    x, y = p[:, 0], p[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2
    poly_centroid = np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6 * area)
    assert w.sum() == pytest.approx(abs(area), rel=3e-4)
    assert np.hypot(*(centroid - poly_centroid)) < 0.005


def test_disc_psf_has_the_stated_width_and_the_tone_curve_applies():
    from cmmvision.sim.spheres import (
        RenderOptions,
        SphereSpec,
        _psf_kernel,
        render_frame_intensity,
    )

    disc = _psf_kernel(RenderOptions(psf_sigma_px=1.5, psf_shape="disc"))
    assert disc is not None and disc.sum() == pytest.approx(1.0)
    k = disc.shape[0] // 2
    x = np.arange(-k, k + 1)
    var_x = float(np.sum(disc.sum(axis=0) * x ** 2))
    assert var_x == pytest.approx(1.5 ** 2 + 1.0 / 12.0, rel=0.03)  # + the pixel's own
    assert disc[k, k] == pytest.approx(disc[k, k + 1])  # flat inside, not a Gaussian
    cam = Camera.from_focal(320, 240, 6.0, 0.0053)
    spec = [SphereSpec((0.0, 0.0, 150.0), 25.0)]
    lin = render_frame_intensity(cam, spec, RenderOptions(psf_sigma_px=1.0))
    toned = render_frame_intensity(cam, spec, RenderOptions(psf_sigma_px=1.0,
                                                            tone_exponent=0.5))
    np.testing.assert_allclose(toned, np.sqrt(lin), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="psf_shape"):
        RenderOptions(psf_shape="box")
    with pytest.raises(ValueError, match="tone_exponent"):
        RenderOptions(tone_exponent=0.0)
