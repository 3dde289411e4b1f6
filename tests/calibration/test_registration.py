from __future__ import annotations

import numpy as np
import pytest

from cmmvision.calibration.registration import kabsch, pose_error, register, stability
from cmmvision.exceptions import CalibrationError
from cmmvision.frames import RigidTransform

TRUTH = RigidTransform.from_euler_xyz([2.9, 0.1, -0.4], [10.0, 20.0, 450.0])


def _data(camera, rng, n=60):
    cmm = rng.uniform([-150, -120, -60], [150, 120, 60], (n, 3))
    return cmm, camera.project(TRUTH.apply(cmm))


def test_registration_exact_data_exact_pose(paper_camera, rng):
    cmm, uv = _data(paper_camera, rng)
    reg = register(cmm, uv, paper_camera)
    rot, tr = pose_error(reg.cmm2camera, TRUTH)
    assert rot < 1e-10 and tr < 1e-8
    assert reg.outliers == () and reg.rms_px < 1e-8


def test_registration_one_bad_observation_is_reported_and_dropped(paper_camera, rng):
    cmm, uv = _data(paper_camera, rng)
    uv = uv + rng.normal(0, 0.1, uv.shape)
    bad = uv.copy()
    bad[7] += [2.0, -1.5]
    reg = register(cmm, bad, paper_camera)
    clean = register(cmm, uv, paper_camera)
    assert reg.outliers == (7,)
    assert not reg.inliers[7] and reg.inliers.sum() == len(uv) - 1
    assert clean.outliers == ()
    # the fit without the outlier is as good as the clean one
    assert pose_error(reg.cmm2camera, TRUTH)[1] < 3 * max(pose_error(clean.cmm2camera, TRUTH)[1],
                                                          0.01)
    assert np.linalg.norm(reg.residuals_px[7]) > 2.0


def test_registration_covariance_matches_scatter(paper_camera, rng):
    cmm, uv = _data(paper_camera, rng, n=30)
    params, sig = [], []
    for _ in range(60):
        reg = register(cmm, uv + rng.normal(0, 0.1, uv.shape), paper_camera)
        params.append(np.r_[reg.cmm2camera.euler_xyz_rad, reg.cmm2camera.translation])
        sig.append(reg.std_params)
    ratio = np.std(params, axis=0) / np.mean(sig, axis=0)
    assert np.all((ratio > 0.65) & (ratio < 1.4)), ratio
    assert reg.mean_um is not None and reg.mean_um == pytest.approx(
        np.mean(reg.distances_px) * 5.3, rel=1e-9)


def test_registration_needs_six_observations(paper_camera, rng):
    cmm, uv = _data(paper_camera, rng, n=5)
    with pytest.raises(CalibrationError, match="at least 6"):
        register(cmm, uv, paper_camera)


def test_registration_kabsch_recovers_transform(rng):
    a = rng.normal(0, 100, (10, 3))
    t = kabsch(a, TRUTH.apply(a))
    assert pose_error(t, TRUTH)[0] < 1e-12 and pose_error(t, TRUTH)[1] < 1e-9


def test_registration_stability_follows_formats_definition():
    poses = [RigidTransform.from_euler_xyz([0.1 + d, 0.2, 0.3 - d], [1.0, 2.0 + 2 * d, 3.0])
             for d in (0.0, 1e-3, 3e-3)]
    stab, paper = stability(poses)
    s = np.std([0.0, 1e-3, 3e-3], ddof=1)
    v = np.var([0.0, 1e-3, 3e-3], ddof=1)
    assert stab["rotation_rad"] == pytest.approx(np.sqrt(2) * s, rel=1e-6)
    assert stab["translation_mm"] == pytest.approx(2 * s, rel=1e-6)
    assert paper["rotation"] == pytest.approx(np.sqrt(2) * v, rel=1e-5)
    assert paper["translation"] == pytest.approx(4 * v, rel=1e-6)
    with pytest.raises(ValueError, match="at least 2"):
        stability(poses[:1])


def _hetero(camera, rng, n):
    """Points whose centre images have very different noise (0.02-0.6 px), and the covs."""
    cmm, uv = _data(camera, rng, n)
    sd = np.exp(rng.uniform(np.log(0.02), np.log(0.6), n))
    cov = (sd ** 2)[:, None, None] * np.eye(2)
    return cmm, uv, sd, cov


def test_registration_weighted_by_centre_covariance(paper_camera, rng):
    cmm, uv, sd, cov = _hetero(paper_camera, rng, 16)
    err_w, err_u, std_w = [], [], []
    for _ in range(30):
        noisy = uv + rng.normal(0, 1, uv.shape) * sd[:, None]
        w = register(cmm, noisy, paper_camera, center_cov_px2=cov)
        u = register(cmm, noisy, paper_camera)
        # (equal weights may call the noisiest rows outliers; the weighted fit must not)
        assert w.weighted and not u.weighted and w.outliers == ()
        err_w.append(w.cmm2camera.translation - TRUTH.translation)
        err_u.append(u.cmm2camera.translation - TRUTH.translation)
        std_w.append(w.std_params[3:])
    scatter_w, scatter_u = np.std(err_w, axis=0), np.std(err_u, axis=0)
    # weighting by the known covariances beats equal weights clearly ...
    assert np.all(scatter_w < 0.8 * scatter_u), (scatter_w, scatter_u)
    # ... and its covariance predicts its own scatter
    ratio = scatter_w / np.mean(std_w, axis=0)
    assert np.all((ratio > 0.65) & (ratio < 1.4)), ratio


def test_registration_extra_sigma_covers_underestimated_covariances(paper_camera, rng):
    cmm, uv = _data(paper_camera, rng, 40)
    cov = np.tile(np.eye(2) * 0.01 ** 2, (40, 1, 1))  # claims 0.01 px, truth is 0.1 px
    reg = register(cmm, uv + rng.normal(0, 0.1, uv.shape), paper_camera, center_cov_px2=cov)
    assert reg.extra_sigma_px == pytest.approx(0.1, rel=0.25)
    exact = register(cmm, uv + rng.normal(0, 0.01, uv.shape), paper_camera,
                     center_cov_px2=cov * 4.0)  # over-estimated: no extra term
    assert exact.extra_sigma_px == 0.0


def test_registration_wild_row_among_six_is_flagged(paper_camera, rng):
    cmm, uv = _data(paper_camera, rng, 6)
    uv = uv + rng.normal(0, 0.05, uv.shape)
    bad = cmm.copy()
    bad[5, 2] = 4.0 if bad[5, 2] > 100 else bad[5, 2] + 400.0  # a coordinate cut short
    reg = register(bad, uv, paper_camera)
    assert reg.outliers == (5,) and reg.good_rows == 5
    assert pose_error(reg.cmm2camera, TRUTH)[1] < 0.5
    assert reg.normalized_residuals[5] > 100 and np.all(reg.normalized_residuals[:5] < 5)
    # without the outlier test, the pose is far off
    assert pose_error(register(bad, uv, paper_camera, max_outliers=0).cmm2camera,
                      TRUTH)[1] > 5.0


def test_registration_two_outliers_and_no_false_ones(paper_camera, rng):
    cmm, uv = _data(paper_camera, rng, 20)
    flagged = 0
    for _ in range(12):
        noisy = uv + rng.normal(0, 0.1, uv.shape)
        flagged += len(register(cmm, noisy, paper_camera).outliers)
        assert len(register(cmm[:6], noisy[:6], paper_camera).outliers) == 0
    assert flagged == 0
    noisy[3] += [3.0, -2.0]
    noisy[8] += [-2.5, -2.5]
    assert sorted(register(cmm, noisy, paper_camera).outliers) == [3, 8]


def test_registration_point_uncertainty_propagated_into_the_image(paper_camera, rng):
    # CMM points with 3D noise (a LiDAR's, mm): near rows move their images more than far
    # ones; the point covariance through the pose weights them (errors in variables)
    truth = RigidTransform.from_euler_xyz([0.05, -0.03, 0.1], [10.0, 20.0, 0.0])
    depth = np.where(np.arange(12) % 2 == 0, 90.0, 700.0)
    cam = np.column_stack([rng.uniform(-0.35, 0.35, (12, 2)) * depth[:, None], depth])
    cmm = truth.inverse().apply(cam)
    uv = paper_camera.project(cam)
    err_w, err_u, z, std_w = [], [], [], []
    for _ in range(40):
        noisy = cmm + rng.normal(0, 0.5, cmm.shape)
        w = register(noisy, uv, paper_camera, point_cov_mm2=0.5 ** 2)
        u = register(noisy, uv, paper_camera)
        assert w.weighted and not u.weighted
        err_w.append(pose_error(w.cmm2camera, truth)[0])
        err_u.append(pose_error(u.cmm2camera, truth)[0])
        z.append(w.normalized_residuals)
        std_w.append(w.extra_sigma_px)
    # (rotation: about a third of the equal-weight fit's error on this layout)
    assert np.sqrt(np.mean(np.square(err_w))) < 0.6 * np.sqrt(np.mean(np.square(err_u)))
    # the propagated covariance explains the scatter: little extra term needed
    assert np.median(std_w) < 0.3 * 0.5 * paper_camera.fx / 700.0
    assert 0.8 < np.median(np.concatenate(z)) < 1.6  # about the Rayleigh median 1.18


def test_registration_point_covariance_shape_is_checked(paper_camera, rng):
    cmm, uv = _data(paper_camera, rng, 8)
    with pytest.raises(ValueError, match="point_cov_mm2"):
        register(cmm, uv, paper_camera, point_cov_mm2=np.eye(2))
    with pytest.raises(ValueError, match="positive semi-definite"):
        register(cmm, uv, paper_camera, point_cov_mm2=-1.0)
