"""The ray-cast workspace simulator: rays, marker texture geometry, truth buffers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from cmmvision.frames import RigidTransform
from cmmvision.sim.workspace import (
    NOTHING_INDEX,
    TABLE_INDEX,
    Body,
    MarkerDecal,
    WorkspaceRenderer,
    look_at,
    marker_texture,
    paper_workspace_camera,
)

DICT = "DICT_APRILTAG_36h11"


@pytest.fixture(scope="module")
def renderer() -> WorkspaceRenderer:
    cam, cmm2camera = paper_workspace_camera()
    return WorkspaceRenderer(cam, cmm2camera)


def test_paper_workspace_camera_geometry():
    cam, cmm2camera = paper_workspace_camera()
    assert (cam.width, cam.height) == (1280, 1024)
    assert cam.focal_mm == pytest.approx(6.0)
    eye = cmm2camera.inverse().translation
    assert eye[2] == pytest.approx(700.0)
    # the optical axis hits the table at the target (300, 250, 0)
    axis = cmm2camera.rotation[2]
    t = -eye[2] / axis[2]
    np.testing.assert_allclose(eye + t * axis, [300.0, 250.0, 0.0], atol=1e-9)


def test_look_at_rejects_parallel_up():
    with pytest.raises(ValueError, match="parallel"):
        look_at((0, 0, 100), (0, 0, 0), up_cmm=(0, 0, 1))


def test_rays_reproject_to_their_pixels(renderer):
    rng = np.random.default_rng(0)
    u = rng.uniform(0, 1279, 500)
    v = rng.uniform(0, 1023, 500)
    d = renderer.rays_px(u, v)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    back = renderer.camera.project(d)
    assert np.abs(back - np.column_stack([u, v])).max() < 1e-3


def test_marker_texture_is_the_aruco_image():
    tex = marker_texture(DICT, 7)
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    assert tex.shape == (d.markerSize + 2, d.markerSize + 2)
    assert (tex[0] == 0).all() and (tex[:, -1] == 0).all()
    with pytest.raises(ValueError, match="not in"):
        marker_texture(DICT, 100000)


def test_rendered_marker_is_detected_where_it_is(renderer):
    cam, cmm2camera = renderer.camera, renderer.cmm2camera
    decal = MarkerDecal(DICT, 23, 40.0,
                        RigidTransform.from_euler_xyz_deg((0, 0, 37.0), (280.0, 310.0, 0.0)))
    image = renderer.render([], [decal], rng=np.random.default_rng(1)).image
    det = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11))
    corners, ids, _ = det.detectMarkers(image)
    assert ids is not None and ids.ravel().tolist() == [23]
    truth = cam.project(cmm2camera.apply(decal.corners_mm()))
    # corner order and orientation follow docs/formats/scene.md (cv2.aruco's order)
    assert np.abs(corners[0].reshape(4, 2) - truth).max() < 1.5  # unrefined: integer px


def test_truth_buffers_table_body_and_depth(renderer):
    cam, cmm2camera = renderer.camera, renderer.cmm2camera
    box = trimesh.creation.box((80.0, 80.0, 40.0))
    pose = RigidTransform.from_euler_xyz_deg((0, 0, 0), (300.0, 250.0, 20.0))
    frame = renderer.render([Body("b", box, pose)], [], noise_sigma=0.0)
    centre = np.round(cam.project(cmm2camera.apply([300.0, 250.0, 40.0]))[0]).astype(int)
    assert frame.body_index[centre[1], centre[0]] == 1
    assert frame.names == ("b",)
    # depth at the box centre pixel: the top face z = 40
    d = renderer.rays_px(np.array([centre[0]], float), np.array([centre[1]], float))[0]
    p = cmm2camera.inverse().apply(d * frame.depth_mm[centre[1], centre[0]] / d[2])
    assert p[2] == pytest.approx(40.0, abs=0.01)
    # a table pixel, far from the box
    table_px = np.round(cam.project(cmm2camera.apply([100.0, 150.0, 0.0]))[0]).astype(int)
    assert frame.body_index[table_px[1], table_px[0]] == TABLE_INDEX
    # a bounded table: the image corner looks past it at nothing
    small = WorkspaceRenderer(cam, cmm2camera, table_half_extent_mm=100.0,
                              table_center_mm=(300.0, 250.0))
    f2 = small.render([], [], noise_sigma=0.0)
    assert f2.body_index[0, 0] == NOTHING_INDEX
    assert np.isinf(f2.depth_mm[0, 0])


def test_point_cloud_lies_on_the_surfaces(renderer):
    box = trimesh.creation.box((80.0, 80.0, 40.0))
    pose = RigidTransform.from_euler_xyz_deg((0, 0, 20), (300.0, 250.0, 20.0))
    frame = renderer.render([Body("b", box, pose)], [], noise_sigma=0.0)
    pts = renderer.point_cloud(frame, step=8)
    on_box = frame.body_index[::8, ::8][np.isfinite(frame.depth_mm[::8, ::8])] == 1
    assert on_box.sum() > 20
    # table points at z = 0, box points on the box surface
    assert np.abs(pts[~on_box, 2]).max() < 0.01
    local = pose.inverse().apply(pts[on_box])
    assert np.all(np.abs(local) <= np.array([40.0, 40.0, 20.0]) + 0.02)


def test_noise_is_seeded(renderer):
    a = renderer.render([], [], rng=np.random.default_rng(4)).image
    b = renderer.render([], [], rng=np.random.default_rng(4)).image
    c = renderer.render([], [], rng=np.random.default_rng(5)).image
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert 0.5 < np.std(a.astype(float) - c.astype(float)) / np.sqrt(2) < 1.5


def test_render_moving_matches_a_full_render(renderer):
    from pathlib import Path

    from cmmvision.collision.machine import load_machine
    from cmmvision.sim.workspace import machine_bodies

    bridge = Path(__file__).resolve().parents[2] / "models" / "cmm" / "bridge.toml"
    parts = machine_bodies(load_machine(bridge), (450.0, 250.0, 200.0))
    box = trimesh.creation.box((80.0, 60.0, 40.0))
    static = [Body("b", box, RigidTransform.from_euler_xyz_deg((0, 0, 10), (380.0, 260.0, 20.0)))]
    base = renderer.render(static, [], noise_sigma=0.0, blur_sigma_px=0.0)
    full = renderer.render(static + parts, [], noise_sigma=0.0, blur_sigma_px=0.0)
    fast = renderer.render_moving(base, parts, noise_sigma=0.0, blur_sigma_px=0.0)
    assert fast.names == full.names
    np.testing.assert_array_equal(fast.body_index, full.body_index)
    assert (full.body_index > 1).sum() > 5000  # the ram and head are in view
    diff = np.abs(fast.image.astype(int) - full.image.astype(int))
    assert diff.mean() < 0.01 and np.count_nonzero(diff > 2) < 0.01 * (full.body_index > 1).sum()
    with pytest.raises(ValueError, match="no radiance"):
        renderer.render_moving(
            type(base)(base.image, base.body_index, base.depth_mm, base.names), parts)


def test_subsample_pattern_resolves_near_axis_edges() -> None:
    """The edge pixels' sub-samples: one per ss x ss stratum and per row and column
    of n = ss^2, so a straight edge's coverage of a pixel is right to about 1/n for
    every direction (an ordered grid is off by up to 1/(2 ss) along the axes)."""
    from cmmvision.sim.workspace import subsample_offsets

    ss = 4
    u, v = subsample_offsets(ss)
    n = ss * ss
    assert len(u) == n and np.all(np.abs(u) < 0.5) and np.all(np.abs(v) < 0.5)
    assert len(np.unique(np.floor((u + 0.5) * n))) == n  # n-rooks: every column
    assert len(np.unique(np.floor((v + 0.5) * n))) == n  # and every row
    strata = np.floor((u + 0.5) * ss) * ss + np.floor((v + 0.5) * ss)
    assert len(np.unique(strata)) == n  # stratified
    rng = np.random.default_rng(5)
    worst_axis, worst = 0.0, 0.0
    for _ in range(4000):
        a = rng.uniform(-np.pi, np.pi)
        c = rng.uniform(-0.5, 0.5)
        nrm = np.array([np.cos(a), np.sin(a)])
        # exact area of {p in pixel: p . nrm < c} by a fine grid
        g = (np.arange(400) + 0.5) / 400 - 0.5
        gu, gv = np.meshgrid(g, g)
        exact = np.mean(gu * nrm[0] + gv * nrm[1] < c)
        est = np.mean(u * nrm[0] + v * nrm[1] < c)
        err = abs(est - exact)
        worst = max(worst, err)
        if min(abs(np.sin(a)), abs(np.cos(a))) < np.sin(np.radians(2.0)):
            worst_axis = max(worst_axis, err)
    assert worst_axis < 1.6 / n  # within 2 deg of an axis: ~1/16, the ordered grid 1/8
    assert worst < 0.2
