"""Unknown obstacles: changed regions against the empty table, as conservative volumes.

Truth from the simulator: the true box's points must lie inside the obstacle;
"not absurdly larger" is a bound on the obstacle's volume over the ideal one
(the rays that meet the true box, from the top cut to the nearest known surface
behind it: :func:`obstacle_scenes.ideal_volume_mm3`).  The footprint's margin
(2 blocks) and the corner sampling make the obstacle 1.2-1.5 times the ideal
here; the bound is 2.
"""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest
import trimesh

from cmmvision.frames import RigidTransform
from cmmvision.sim.workspace import Body
from cmmvision.testing.obstacle_scenes import (
    box_mesh,
    box_points,
    ideal_volume_mm3,
    probe_bodies,
    probe_meshes_cmm,
)
from cmmvision.tracking.obstacles import ExpectedView, KnownSurfaces, ObstacleDetector

VOLUME_RATIO_MAX = 2.0


def _box(size, pose):
    mesh = trimesh.creation.box(size)
    mesh.apply_translation((0.0, 0.0, size[2] / 2))
    corners = np.array(list(itertools.product(*[(-s / 2, s / 2) for s in size[:2]],
                                              (0.0, size[2]))))
    return mesh, pose.apply(corners)


@pytest.mark.parametrize("size,xy,yaw", [((60.0, 50.0, 80.0), (450.0, 150.0), 30.0),
                                         ((30.0, 120.0, 25.0), (200.0, 420.0), -60.0)])
def test_unknown_box_becomes_obstacle_containing_it(workspace, empty_table, size, xy, yaw):
    cam, cmm2camera, renderer = workspace
    pose = RigidTransform.from_euler_xyz_deg((0, 0, yaw), (*xy, 0.0))
    mesh, corners = _box(size, pose)
    image = renderer.render([Body("box", mesh, pose)], [], rng=np.random.default_rng(5)).image
    det = ObstacleDetector(cam, cmm2camera, empty_table, max_height_mm=300.0)
    regions = det.detect(image)
    assert len(regions) == 1
    (r,) = regions
    assert r.contains(corners).all()
    assert r.contains(box_points(size, pose)).all()  # the volume is not convex: inside too
    ideal = ideal_volume_mm3(cam, cmm2camera, mesh.copy().apply_transform(pose.as_matrix()))
    assert ideal < r.volume_mm3 < VOLUME_RATIO_MAX * ideal
    assert r.aabb_mm[0, 2] == pytest.approx(0.0, abs=1e-9)
    assert r.aabb_mm[1, 2] == pytest.approx(300.0, abs=1e-9)
    assert np.all(r.aabb_mm[0] <= corners.min(axis=0) + 1e-9)
    assert np.all(r.aabb_mm[1] >= corners.max(axis=0) - 1e-9)
    mesh_hull = r.mesh()
    assert mesh_hull.is_watertight and mesh_hull.volume > trimesh.creation.box(size).volume
    # conservative but not absurd: the footprint at the table is near the box's
    low = r.hull_vertices_mm[r.hull_vertices_mm[:, 2] < 1e-6]
    assert np.linalg.norm(low[:, :2].mean(axis=0) - corners[:, :2].mean(axis=0)) < 40.0
    assert r.pixels > 500
    # the drawn outline encloses the box's image
    box_px = cam.project(cmm2camera.apply(corners)).astype(np.float32)
    outline = r.outline_px.astype(np.float32).reshape(-1, 1, 2)
    assert all(cv2.pointPolygonTest(outline, (float(u), float(v)), False) > 0
               for u, v in box_px)


def test_no_obstacle_on_empty_table_even_with_exposure_change(workspace, empty_table):
    cam, cmm2camera, renderer = workspace
    det = ObstacleDetector(cam, cmm2camera, empty_table)
    other = renderer.render([], [], rng=np.random.default_rng(6), exposure=255.0 * 1.12).image
    assert det.detect(other) == []
    assert not det.changed_mask(other).any()


def test_known_objects_are_masked_out(workspace, empty_table):
    cam, cmm2camera, renderer = workspace
    pose = RigidTransform.from_euler_xyz_deg((0, 0, 10), (300.0, 250.0, 0.0))
    mesh, _ = _box((100.0, 70.0, 40.0), pose)
    image = renderer.render([Body("known", mesh, pose)], [], rng=np.random.default_rng(8)).image
    det = ObstacleDetector(cam, cmm2camera, empty_table)
    assert len(det.detect(image)) == 1
    view = ExpectedView(cam, cmm2camera, det.factor)
    mask = view.mask([mesh.copy().apply_transform(pose.as_matrix())])
    assert mask.sum() > 100
    assert det.detect(image, mask) == []


def test_detector_rejects_reference_of_wrong_size(workspace):
    cam, cmm2camera, _ = workspace
    with pytest.raises(ValueError, match="reference image is 640x480, the camera 1280x1024"):
        ObstacleDetector(cam, cmm2camera, np.zeros((480, 640), np.uint8))


def test_low_camera_uses_apex_as_top(workspace, empty_table):
    """Below max_height_mm, the volume reaches up to the camera centre, not beyond."""
    cam, cmm2camera, renderer = workspace
    pose = RigidTransform.from_euler_xyz_deg((0, 0, 0), (300.0, 250.0, 0.0))
    mesh, corners = _box((50.0, 50.0, 50.0), pose)
    image = renderer.render([Body("box", mesh, pose)], [], rng=np.random.default_rng(9)).image
    det = ObstacleDetector(cam, cmm2camera, empty_table, max_height_mm=5000.0)
    (r,) = det.detect(image)
    eye = cmm2camera.inverse().translation
    assert r.aabb_mm[1, 2] == pytest.approx(eye[2], abs=0.01)  # the apex (1 um in front)
    assert r.contains(corners).all()


def test_expected_view_parts_match_a_full_render(workspace):
    """Per-item casting in bounding rectangles = casting every ray at the whole world."""
    from cmmvision.tracking.obstacles import _open3d

    cam, cmm2camera, _ = workspace
    view = ExpectedView(cam, cmm2camera, 4)
    rng = np.random.default_rng(11)
    eye = cmm2camera.inverse().translation
    items = []
    for k in range(4):
        mesh = trimesh.creation.box(rng.uniform(20, 120, 3))
        pose = RigidTransform.from_euler_xyz_deg(rng.uniform(-30, 30, 3),
                                                 (*rng.uniform(50, 550, 2), 40.0))
        items.append((k, mesh, pose))
    # a tall column next to the camera: crosses the camera's z = 0 plane
    column = trimesh.creation.box((80.0, 80.0, 1200.0))
    items.append(("column", column, RigidTransform(np.eye(3), eye + [120.0, 60.0, 0.0])))
    got = view.mask_items(items, dilate_blocks=0)
    o3d = _open3d()
    scene = o3d.t.geometry.RaycastingScene()
    for _, mesh, pose in items:
        v = (cmm2camera @ pose).apply(np.asarray(mesh.vertices))
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                            o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    rays = np.zeros((view._rays.size // 3, 6), dtype=np.float32)
    rays[:, 3:] = view._rays.reshape(-1, 3)
    full = np.isfinite(scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()).reshape(
        view.shape)
    assert full.sum() > 2000
    assert np.count_nonzero(got != full) <= 3  # float32 ties on silhouette edges only
    # moving one item recasts only it; the others keep their masks
    moved = (0, items[0][1], RigidTransform(items[0][2].rotation,
                                            items[0][2].translation + [30.0, 0.0, 0.0]))
    again = view.mask_items([moved, *items[1:]], dilate_blocks=0)
    assert np.count_nonzero(again != got) > 10


def test_expected_view_item_outside_the_view_masks_nothing(workspace):
    cam, cmm2camera, _ = workspace
    view = ExpectedView(cam, cmm2camera, 4)
    far_left = RigidTransform(np.eye(3), [-3000.0, 250.0, 0.0])  # in no column of the view
    behind = RigidTransform(np.eye(3), cmm2camera.inverse().translation + [0.0, -800.0, 0.0])
    box = trimesh.creation.box((50.0, 50.0, 50.0))
    mask = view.mask_items([("left", box, far_left), ("behind", box, behind)])
    assert not mask.any()


def _signed_distance(region, points):
    """Signed distance of points to the obstacle's surface (negative inside), mm."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(region.hull_vertices_mm.astype(np.float32)),
                        o3d.core.Tensor(region.faces.astype(np.uint32)))
    return scene.compute_signed_distance(o3d.core.Tensor(
        np.asarray(points, dtype=np.float32))).numpy()


@pytest.fixture(scope="module")
def behind_probe(workspace, empty_table):
    """A 60 mm cube on the table with the probe between it and the camera (the probe's
    body hides the cube's near top edge), 30 mm and more from the cube."""
    cam, cmm2camera, renderer = workspace
    size = (60.0, 60.0, 60.0)
    pose = RigidTransform(np.eye(3), [300.0, 260.0, 0.0])
    tip = (300.0, 185.0, 110.0)
    frame = renderer.render([Body("box", box_mesh(size), pose), *probe_bodies(tip)], [],
                            rng=np.random.default_rng(6))
    view = ExpectedView(cam, cmm2camera, 4)
    probe = tuple((("probe", k), m, RigidTransform.identity())
                  for k, m in enumerate(probe_meshes_cmm(tip)))
    mask = view.mask_items(probe, dilate_blocks=1)
    return {"image": frame.image, "mask": mask, "view": view, "probe": probe, "size": size,
            "pose": pose, "tip": tip}


def test_box_partly_behind_the_probe_is_inside_and_the_probe_is_not(workspace, empty_table,
                                                                    behind_probe):
    cam, cmm2camera, _ = workspace
    s = behind_probe
    assert s["mask"].sum() > 100
    surfaces = KnownSurfaces(s["view"], (), s["probe"], gap_mm=1.0)
    det = ObstacleDetector(cam, cmm2camera, empty_table)
    # the probe splits the cube's image in two; the hidden part behind it joins them
    changed = det.changed_mask(s["image"], s["mask"]).astype(np.uint8)
    assert cv2.connectedComponents(changed, connectivity=8)[0] - 1 == 2
    (r,) = det.detect(s["image"], s["mask"], surfaces)
    assert r.mesh().is_watertight
    pts = box_points(s["size"], s["pose"])
    assert r.contains(pts).all()
    box = box_mesh(s["size"]).apply_transform(s["pose"].as_matrix())
    ideal = ideal_volume_mm3(cam, cmm2camera, box)
    assert r.volume_mm3 < VOLUME_RATIO_MAX * ideal
    # the probe's own space stays out, with at least gap_mm to spare
    probe_pts = np.vstack([trimesh.sample.sample_surface(m, 400, seed=1)[0]
                           for _, m, _ in s["probe"]])
    assert _signed_distance(r, probe_pts).min() >= 1.0
    # what the old growth by a few blocks missed: the cube continues behind the probe
    short = ObstacleDetector(cam, cmm2camera, empty_table, hidden_extent_mm=0.0)
    cut = short.detect(s["image"], s["mask"], surfaces)
    assert not np.any([c.contains(pts) for c in cut], axis=0).all()
    # and without the known surfaces the volume swallows the probe
    (blind,) = det.detect(s["image"], s["mask"])
    assert blind.contains(probe_pts).mean() > 0.5


def test_region_clear_of_moving_parts_is_not_cut(workspace, empty_table, behind_probe):
    """Far from the probe, the known surfaces change nothing: the ray volume is the same."""
    cam, cmm2camera, renderer = workspace
    size = (60.0, 50.0, 80.0)
    pose = RigidTransform.from_euler_xyz_deg((0, 0, 30), (450.0, 150.0, 0.0))
    image = renderer.render([Body("box", box_mesh(size), pose)], [],
                            rng=np.random.default_rng(5)).image
    det = ObstacleDetector(cam, cmm2camera, empty_table)
    surfaces = KnownSurfaces(behind_probe["view"], (), behind_probe["probe"])
    (a,) = det.detect(image)
    (b,) = det.detect(image, behind_probe["mask"], surfaces)
    assert b.volume_mm3 == pytest.approx(a.volume_mm3, rel=1e-9)
    assert np.allclose(a.aabb_mm, b.aabb_mm)
