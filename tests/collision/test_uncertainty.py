"""Pose covariance -> the largest one-sigma displacement of an object's points."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cmmvision.collision.scene import scene_from_dict
from cmmvision.collision.uncertainty import (
    camera_points_sigma_mm,
    camera_pose_jacobian,
    margin_mm,
    pose_sigma_mm,
    tracked_covariance,
)
from cmmvision.exceptions import InputError
from cmmvision.frames import RigidTransform, rotvec_to_matrix

CORNERS = np.array([[x, y, z] for x in (-50.0, 50.0) for y in (-30.0, 30.0)
                    for z in (0.0, 40.0)])


def test_pose_sigma_is_rotation_times_lever_arm_plus_translation():
    pose = RigidTransform.from_euler_xyz_deg([0.0, 0.0, 90.0], [400.0, 300.0, 20.0])
    cov = np.zeros((6, 6))
    cov[5, 5] = 1e-3 ** 2  # 1 mrad about z
    far = float(np.max(np.hypot(CORNERS[:, 0], CORNERS[:, 1])))
    assert pose_sigma_mm(pose, cov, CORNERS) == pytest.approx(1e-3 * far, rel=1e-9)
    # 0.3 mm along x; turned 90 deg the corners' lever arms are (-+30, +-50): the turn
    # adds 1 mrad x 50 mm along x
    cov[:3, :3] = np.diag([0.09, 0.01, 0.04])
    s = pose_sigma_mm(pose, cov, CORNERS)
    want = 0.0
    for lx, ly in ((-30.0, 50.0), (30.0, 50.0)):
        c3 = np.diag([0.09, 0.01, 0.04]) + 1e-6 * np.array(
            [[ly * ly, -lx * ly, 0.0], [-lx * ly, lx * lx, 0.0], [0.0, 0.0, 0.0]])
        want = max(want, float(np.sqrt(np.linalg.eigvalsh(c3)[-1])))
    assert s == pytest.approx(want, rel=1e-9) and s > 0.3 + 1e-3


def _samples(cov: np.ndarray, n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).multivariate_normal(np.zeros(6), cov, size=n)


def test_free_object_follows_the_camera_like_monte_carlo():
    cal = RigidTransform.from_euler_xyz([2.3, 0.1, -0.4], [-80.0, 120.0, 900.0])
    obj = RigidTransform.from_euler_xyz_deg([10.0, -5.0, 30.0], [350.0, 250.0, 80.0])
    cal_cov = np.diag([2e-4, 1e-4, 3e-4, 0.2, 0.1, 0.5]) ** 2
    k = camera_pose_jacobian(cal, obj)
    want = obj.apply(CORNERS)
    obj2cam = cal @ obj
    moves = []
    for d in _samples(cal_cov, 4000, 1):
        c = RigidTransform.from_euler_xyz(cal.euler_xyz_rad + d[:3], cal.translation + d[3:])
        moves.append((c.inverse() @ obj2cam).apply(CORNERS) - want)
    emp = np.cov(np.asarray(moves).reshape(len(moves), -1).T)
    emp_max = max(np.sqrt(np.linalg.eigvalsh(emp[3 * i:3 * i + 3, 3 * i:3 * i + 3])[-1])
                  for i in range(len(CORNERS)))
    pred = pose_sigma_mm(obj, k @ cal_cov @ k.T, CORNERS)
    assert pred == pytest.approx(emp_max, rel=0.05)
    # the same figure from the points themselves (an unknown obstacle's vertices)
    assert camera_points_sigma_mm(cal, cal_cov, want) == pytest.approx(pred, rel=1e-4)


def test_table_object_slides_along_its_rays():
    # a camera straight above: a table object's (x, y, yaw) follow the camera as a free
    # one's would, and z, roll and pitch stay; a tilted camera: the slide along the ray
    # makes a height error a sideways one
    obj = RigidTransform.from_euler_xyz_deg([0.0, 0.0, 20.0], [300.0, 300.0, 10.0])
    marker = obj.apply(np.array([[-20.0, -20.0, 10.0], [20.0, -20.0, 10.0],
                                 [20.0, 20.0, 10.0], [-20.0, 20.0, 10.0]]))
    above = RigidTransform(np.diag([1.0, -1.0, -1.0]), -np.diag([1.0, -1.0, -1.0])
                           @ np.array([300.0, 300.0, 1000.0]))
    k_free = camera_pose_jacobian(above, obj)
    k_tab = camera_pose_jacobian(above, obj, rests_on_table=True, marker_points_mm=marker)
    assert np.allclose(k_tab[2:5], 0.0)
    # translation of a camera above by tx moves the object the same in x and y
    np.testing.assert_allclose(k_tab[[0, 1], 3:5], k_free[[0, 1], 3:5], atol=1e-6)
    tilt = RigidTransform(rotvec_to_matrix(np.array([0.6, 0.0, 0.0])), np.zeros(3)) @ above
    k_tilt = camera_pose_jacobian(tilt, obj, rests_on_table=True, marker_points_mm=marker)
    # a camera shifted along its optical axis: no slide seen from above, a slide when tilted
    along = np.zeros(6)
    along[5] = 1.0
    assert abs((k_tab @ along)[:2]).max() < 1e-6
    assert abs((k_tilt @ along)[:2]).max() > 0.3
    cov = tracked_covariance(obj, np.diag([1e-4, 1e-4, 0, 0, 0, 1e-8]), tilt,
                             np.diag([1e-8] * 3 + [0.01] * 3), rests_on_table=True,
                             marker_points_mm=marker)
    assert cov[2, 2] == 0.0 and cov[0, 0] > 1e-4


def test_margin_is_k_sigma_and_rejects_nonsense():
    assert margin_mm(3.0, 0.2) == pytest.approx(0.6)
    assert margin_mm(0.0, 5.0) == 0.0
    for k, s in ((-1.0, 0.1), (float("nan"), 0.1), (3.0, float("inf"))):
        with pytest.raises(ValueError, match="k_sigma"):
            margin_mm(k, s)
    with pytest.raises(ValueError, match="symmetric"):
        pose_sigma_mm(RigidTransform.identity(), np.triu(np.ones((6, 6))), CORNERS)
    with pytest.raises(ValueError, match="6x6"):
        pose_sigma_mm(RigidTransform.identity(), np.eye(3), CORNERS)


@pytest.mark.parametrize("value", [-0.5, 11.0, "three", True, float("nan"), float("inf")])
def test_scene_uncertainty_k_bad_values_name_the_key(value):
    with pytest.raises(InputError, match=r"\[safety\]\.uncertainty_k"):
        scene_from_dict({"units": "mm", "safety": {"uncertainty_k": value}},
                        file=Path("scene.toml"))


def test_scene_uncertainty_k_default_and_given():
    f = Path("scene.toml")
    assert scene_from_dict({"units": "mm"}, file=f).safety.uncertainty_k == 3.0
    assert scene_from_dict({"units": "mm", "safety": {"uncertainty_k": 0}},
                           file=f).safety.uncertainty_k == 0.0
    assert scene_from_dict({"units": "mm", "safety": {"uncertainty_k": 2.5}},
                           file=f).safety.uncertainty_k == 2.5
