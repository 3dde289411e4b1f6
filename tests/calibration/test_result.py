from __future__ import annotations

import json

import numpy as np
import pytest

from cmmvision.calibration.result import (
    Calibration,
    GroupResult,
    ObservationResult,
    load_calibration,
    write_calibration,
)
from cmmvision.exceptions import InputError
from cmmvision.frames import RigidTransform


def _cal(tmp_path, camera):
    cam_path = tmp_path / "session" / "camera.yaml"
    cam_path.parent.mkdir()
    camera.save(cam_path)
    pose = RigidTransform.from_euler_xyz([1.57, -0.01, 0.02], [-94.0, -395.0, 446.0])
    obs = [ObservationResult("images/a.png", 0, np.array([10.0, 20.0]),
                             {"center_px": [10.1, 20.2], "semi_axes_px": [30.0, 29.0],
                              "angle_rad": 0.1}, 412, np.array([0.01, -0.02]), cmm_mm=np.ones(3),
                             line=2),
           ObservationResult("images/b.png", 1, None, None, 0, None, "no sphere found",
                             line=3)]
    return Calibration(pose, camera, "cone", 0.585, 0.11,
                       [GroupResult(0, pose, 0.6, 0.11, 10), GroupResult(1, pose, 0.5, 0.1, 10)],
                       {"rotation_rad": 4.6e-4, "translation_mm": 0.6},
                       {"rotation": 1.8e-7, "translation": 0.317}, obs, np.eye(6) * 1e-8,
                       cam_path, cam_path.parent)


def test_result_json_has_formats_section3_keys_and_relative_paths(tmp_path, paper_camera):
    cal = _cal(tmp_path, paper_camera)
    out = write_calibration(cal, tmp_path / "out" / "calibration.json")
    data = json.loads(out.read_text())
    for key in ("format", "method", "session", "camera", "cmm_to_camera",
                "reprojection_mean_um", "reprojection_rms_px", "groups", "stability",
                "stability_paper", "observations"):
        assert key in data
    assert data["format"] == "cmmvision.calibration/1"
    assert data["camera"] == "../session/camera.yaml"
    assert data["session"] == "../session"
    assert set(data["cmm_to_camera"]) == {"rotation", "translation_mm", "euler_xyz_rad"}
    o0, o1 = data["observations"]
    assert set(o0) >= {"image", "group", "center_px", "ellipse", "edge_points", "residual_px"}
    assert o1["center_px"] is None and o1["error"] == "no sphere found"
    assert set(data["stability"]) == {"rotation_rad", "translation_mm"}
    assert set(data["stability_paper"]) == {"rotation", "translation"}


def test_result_roundtrip_loads_camera_relative_to_file(tmp_path, paper_camera):
    cal = _cal(tmp_path, paper_camera)
    out = write_calibration(cal, tmp_path / "out" / "calibration.json")
    back = load_calibration(out)
    np.testing.assert_allclose(back.cmm2camera.rotation, cal.cmm2camera.rotation)
    np.testing.assert_allclose(back.cmm2camera.translation, cal.cmm2camera.translation)
    np.testing.assert_allclose(back.camera.matrix, paper_camera.matrix)
    assert back.method == "cone" and len(back.groups) == 2
    assert back.observations[1].center_px is None
    assert back.observations[0].edge_points == 412
    np.testing.assert_allclose(back.covariance, np.eye(6) * 1e-8)


def test_result_bad_files_name_file_and_key(tmp_path, paper_camera):
    p = tmp_path / "c.json"
    p.write_text("{not json")
    with pytest.raises(InputError, match=r"c\.json: line 1: not valid JSON"):
        load_calibration(p)
    p.write_text(json.dumps({"format": "other"}))
    with pytest.raises(InputError, match="format"):
        load_calibration(p)
    cal = _cal(tmp_path, paper_camera)
    out = write_calibration(cal, tmp_path / "calibration.json")
    data = json.loads(out.read_text())
    del data["cmm_to_camera"]["translation_mm"]
    out.write_text(json.dumps(data))
    with pytest.raises(InputError, match="cmm_to_camera.translation_mm"):
        load_calibration(out)
    with pytest.raises(InputError, match="file not found"):
        load_calibration(tmp_path / "missing.json")
