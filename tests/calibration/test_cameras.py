"""The cameras of a scene with their calibrations (cmmvision.calibration.cameras)."""

from __future__ import annotations

import numpy as np
import pytest

from cmmvision.calibration.cameras import load_scene_cameras
from cmmvision.calibration.result import Calibration, FailedCalibration, write_calibration
from cmmvision.collision.scene import load_scene
from cmmvision.exceptions import InputError
from cmmvision.frames import RigidTransform


def _write_cal(path, camera, pose, cov):
    cal = Calibration(pose, camera, "cone", 0.5, 0.1, covariance=cov)
    return write_calibration(cal, path)


def _scene(tmp_path, text):
    p = tmp_path / "scene.toml"
    p.write_text(text)
    return load_scene(p)


def test_load_scene_cameras_reads_each_pose_and_covariance(tmp_path, paper_camera, wide_camera):
    top = RigidTransform.from_euler_xyz([3.1, 0.01, 0.02], [-300.0, 200.0, 900.0])
    side = RigidTransform.from_euler_xyz([1.6, -0.2, 0.5], [-100.0, -50.0, 700.0])
    _write_cal(tmp_path / "cals" / "top.json", paper_camera, top, np.eye(6) * 1e-8)
    _write_cal(tmp_path / "side.json", wide_camera, side, np.diag([1e-7] * 3 + [0.01] * 3))
    (tmp_path / "empty.png").write_bytes(b"")
    scene = _scene(tmp_path, '[[camera]]\nname = "top"\ncalibration = "cals/top.json"\n'
                             'source = "sim"\nreference = "empty.png"\n'
                             '[[camera]]\nname = "side"\ncalibration = "side.json"\n')
    cams = load_scene_cameras(scene)
    assert [c.name for c in cams] == ["top", "side"]
    np.testing.assert_allclose(cams[0].cmm2camera.as_matrix(), top.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(cams[1].cmm2camera.as_matrix(), side.as_matrix(), atol=1e-12)
    assert cams[0].camera.width == paper_camera.width
    assert cams[1].camera.width == wide_camera.width
    np.testing.assert_allclose(np.diag(cams[1].covariance), [1e-7] * 3 + [0.01] * 3)
    assert cams[0].source == "sim" and cams[0].reference == (tmp_path / "empty.png").resolve()
    assert cams[1].source is None and cams[1].reference is None
    only = load_scene_cameras(scene, ["side"])
    assert [c.name for c in only] == ["side"]
    assert load_scene_cameras(_scene(tmp_path, "")) == ()


def test_load_scene_cameras_errors_name_the_scene_key(tmp_path, paper_camera):
    scene = _scene(tmp_path, '[[camera]]\nname = "top"\ncalibration = "nope.json"\n')
    with pytest.raises(InputError, match=r"scene\.toml: camera 'top'\.calibration: "
                                         r"calibration file not found"):
        load_scene_cameras(scene)
    with pytest.raises(InputError, match=r"no camera 'front' in the scene.*\(expected one of "
                                         r"the scene's cameras \(top\)\)"):
        load_scene_cameras(scene, ["front"])
    pose = RigidTransform.from_euler_xyz([3.1, 0.0, 0.0], [0.0, 0.0, 900.0])
    _write_cal(tmp_path / "nope.json", paper_camera, pose, None)
    scene = _scene(tmp_path, '[[camera]]\nname = "top"\ncalibration = "nope.json"\n'
                             'reference = "missing.png"\n')
    with pytest.raises(InputError, match=r"camera 'top'\.reference: reference image not found"):
        load_scene_cameras(scene)


def test_load_scene_cameras_refuses_a_failed_calibration(tmp_path, paper_camera):
    write_calibration(FailedCalibration("only 4 usable observations", paper_camera, "cone"),
                      tmp_path / "top.json")
    scene = _scene(tmp_path, '[[camera]]\nname = "top"\ncalibration = "top.json"\n')
    with pytest.raises(InputError, match=r"top\.json: status: status is 'failed'"):
        load_scene_cameras(scene)
