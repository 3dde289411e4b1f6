from __future__ import annotations

import cv2
import numpy as np
import pytest

from cmmvision.camera import Camera
from cmmvision.exceptions import InputError


def test_camera_yaml_roundtrip_is_read_by_opencv(tmp_path, paper_camera):
    path = tmp_path / "camera.yaml"
    paper_camera.save(path)
    text = path.read_text()
    assert text.startswith("%YAML:1.0")
    assert "!!opencv-matrix" in text
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), paper_camera.matrix)
    np.testing.assert_allclose(fs.getNode("distortion_coefficients").mat().ravel(),
                               paper_camera.distortion)
    assert int(fs.getNode("image_width").real()) == 1280
    assert fs.getNode("pixel_size_mm").real() == pytest.approx(0.0053)
    fs.release()
    back = Camera.load(path)
    np.testing.assert_allclose(back.matrix, paper_camera.matrix)
    np.testing.assert_allclose(back.distortion, paper_camera.distortion)
    assert back.pixel_size_mm == pytest.approx(0.0053)
    assert (back.width, back.height) == (1280, 1024)


def test_camera_json_with_same_keys(tmp_path, paper_camera):
    import json

    path = tmp_path / "camera.json"
    d = paper_camera.to_dict()
    d["camera_matrix"] = {"rows": 3, "cols": 3, "data": np.ravel(d["camera_matrix"]).tolist()}
    path.write_text(json.dumps(d))
    back = Camera.load(path)
    np.testing.assert_allclose(back.matrix, paper_camera.matrix)


def test_camera_without_matrix_names_key(tmp_path):
    path = tmp_path / "camera.yaml"
    path.write_text("%YAML:1.0\n---\nimage_width: 1280\nimage_height: 1024\n")
    with pytest.raises(InputError, match=r"camera\.yaml: camera_matrix: missing key"):
        Camera.load(path)


def test_camera_bad_distortion_count(tmp_path):
    path = tmp_path / "camera.json"
    path.write_text('{"image_width": 10, "image_height": 10, "camera_matrix": '
                    '[[5,0,5],[0,5,5],[0,0,1]], "distortion_coefficients": [0.1, 0.2, 0.3]}')
    with pytest.raises(InputError, match="distortion_coefficients.*4, 5, 8, 12 or 14"):
        Camera.load(path)


def test_camera_missing_file(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        Camera.load(tmp_path / "nope.yaml")


def test_camera_garbage_yaml(tmp_path):
    path = tmp_path / "camera.yaml"
    path.write_bytes(b"\x00\x01garbage: [unclosed\n")
    with pytest.raises(InputError, match="camera.yaml"):
        Camera.load(path)


@pytest.mark.parametrize("ncoef", [4, 5, 8, 12, 14])
def test_undistort_inverts_projection_tightly(ncoef, rng):
    d = np.zeros(ncoef)
    base = [-0.3, 0.1, 4e-4, -3e-4, -0.02, 0.01, 0.005, -0.002, 1e-3, -1e-3, 5e-4, 2e-4, 0.01,
            -0.008]
    d[:] = base[:ncoef]
    cam = Camera.from_focal(1280, 1024, 3.5, 0.0053, distortion=d)
    xy = rng.uniform(-0.8, 0.8, size=(500, 2))
    px = cam.distort_normalized(xy)
    back = cam.undistort_points(px)
    # residual in the image, through the forward model: < 1e-6 px
    redist = cam.distort_normalized(back)
    assert np.abs(redist - px).max() < 1e-6
    np.testing.assert_allclose(back, xy, atol=1e-9)


def test_undistort_beats_opencv_default(wide_camera, rng):
    xy = rng.uniform(-0.9, 0.9, size=(300, 2))
    px = wide_camera.distort_normalized(xy)
    ours = wide_camera.undistort_points(px)
    cv = cv2.undistortPoints(px.reshape(-1, 1, 2), wide_camera.matrix,
                             wide_camera.distortion).reshape(-1, 2)
    err_ours = np.abs(wide_camera.distort_normalized(ours) - px).max()
    err_cv = np.abs(wide_camera.distort_normalized(cv) - px).max()
    assert err_ours < 1e-6
    assert err_cv > 100 * err_ours


def test_project_matches_pinhole_without_distortion():
    cam = Camera.from_focal(640, 480, 8.0, 0.005)
    p = cam.project([[10.0, -5.0, 1000.0]])
    f = 8.0 / 0.005
    np.testing.assert_allclose(p[0], [cam.cx + f * 0.01, cam.cy - f * 0.005])
    assert cam.focal_mm == pytest.approx(8.0)


def test_rays_are_unit_and_point_through_pixels(paper_camera, rng):
    pts = np.column_stack([rng.uniform(-100, 100, (20, 2)), rng.uniform(300, 900, 20)])
    px = paper_camera.project(pts)
    rays = paper_camera.rays(px)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0)
    unit = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    np.testing.assert_allclose(rays, unit, atol=1e-10)
