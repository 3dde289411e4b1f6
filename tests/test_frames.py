from __future__ import annotations

import math

import numpy as np
import pytest

from cmmvision.exceptions import InputError
from cmmvision.frames import (
    RigidTransform,
    euler_xyz_to_matrix,
    matrix_to_euler_xyz,
    relative_angle,
    rotation_angle,
    vector_angle,
)


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(b):
    c, s = np.cos(b), np.sin(b)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(g):
    c, s = np.cos(g), np.sin(g)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_euler_matches_paper_equation_9():
    a, b, g = 1.574, -0.014, -0.008
    np.testing.assert_allclose(euler_xyz_to_matrix([a, b, g]), _rz(g) @ _ry(b) @ _rx(a),
                               atol=1e-15)


def test_euler_roundtrip(rng):
    for _ in range(50):
        ang = rng.uniform([-3, -1.5, -3], [3, 1.5, 3])
        np.testing.assert_allclose(matrix_to_euler_xyz(euler_xyz_to_matrix(ang)), ang, atol=1e-12)


def test_transform_inverse_compose_and_json(rng):
    t = RigidTransform.from_euler_xyz([1.574, -0.014, -0.008], [-94, -395, 446])
    pts = rng.normal(size=(10, 3)) * 100
    np.testing.assert_allclose(t.inverse().apply(t.apply(pts)), pts, atol=1e-10)
    np.testing.assert_allclose((t.inverse() @ t).as_matrix(), np.eye(4), atol=1e-12)
    back = RigidTransform.from_json(t.to_json())
    np.testing.assert_allclose(back.as_matrix(), t.as_matrix())
    only_euler = {"translation_mm": [1, 2, 3], "euler_xyz_rad": [0.1, 0.2, 0.3]}
    np.testing.assert_allclose(RigidTransform.from_json(only_euler).euler_xyz_rad, [0.1, 0.2, 0.3])


def test_transform_from_json_names_key():
    with pytest.raises(InputError, match=r"cal.json: cmm_to_camera.translation_mm: missing"):
        RigidTransform.from_json({"rotation": np.eye(3).tolist()}, file="cal.json")
    with pytest.raises(InputError, match="rotation"):
        RigidTransform.from_json({"rotation": [[1, 0], [0, 1]], "translation_mm": [0, 0, 0]})


def test_transform_rejects_improper_rotation():
    with pytest.raises(ValueError, match="orthonormal"):
        RigidTransform(np.diag([1.0, 1.0, -1.0]), np.zeros(3))


def test_rotation_angle_resolves_tiny_and_large_angles():
    rng = np.random.default_rng(3)
    for angle in (0.0, 1e-12, 3e-9, 2e-8, 1e-4, 1.0, 3.0, math.pi):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        from scipy.spatial.transform import Rotation

        r = Rotation.from_rotvec(axis * angle).as_matrix()
        # arccos((trace - 1) / 2) gives 0 below ~2e-8 rad; the atan2 form keeps it
        assert abs(rotation_angle(r) - angle) <= 1e-15 + 1e-12 * angle
        base = Rotation.random(random_state=int(rng.integers(1000))).as_matrix()
        assert abs(relative_angle(r @ base, base) - angle) <= 1e-14 + 1e-12 * angle


def test_vector_angle_is_precise_for_nearly_parallel_vectors():
    assert vector_angle([0, 0, 1], [1e-10, 0, 1]) == pytest.approx(1e-10, rel=1e-9)
    assert vector_angle([1, 0, 0], [-1, 0, 0]) == pytest.approx(math.pi)
    assert vector_angle([1, 0, 0], [0, 5, 0]) == pytest.approx(math.pi / 2)
