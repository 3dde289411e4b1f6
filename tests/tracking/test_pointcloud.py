"""Point-cloud tracking: plane removal, clustering, ICP, unknown clusters, world updates."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import trimesh

from cmmvision.collision.engine import Engine
from cmmvision.collision.world import World
from cmmvision.frames import RigidTransform
from cmmvision.monitor.policy import status_of
from cmmvision.sim.workspace import Body
from cmmvision.tracking.markers import pose_deviation
from cmmvision.tracking.pointcloud import (
    PointCloudTracker,
    cluster,
    register_mesh,
    remove_plane,
)

from .conftest import make_scene


def test_remove_plane_and_cluster_on_synthetic_points():
    rng = np.random.default_rng(0)
    table = np.column_stack([rng.uniform(0, 500, (3000, 2)), rng.normal(0, 0.2, 3000)])
    blob_a = rng.normal([100, 100, 30], 5, (200, 3))
    blob_b = rng.normal([350, 300, 50], 5, (150, 3))
    pts = np.vstack([table, blob_a, blob_b])
    plane, inliers = remove_plane(pts, distance_mm=1.0)
    np.testing.assert_allclose(plane[:3], [0, 0, 1], atol=2e-3)
    assert inliers[:3000].mean() > 0.99 and not inliers[3000:].any()
    rest = pts[~inliers]
    groups = cluster(rest, eps_mm=8.0, min_points=5)
    assert len(groups[0]) >= 195 and len(groups[1]) >= 145  # a stray outlier may be noise
    assert sum(len(g) for g in groups[2:]) <= 5
    np.testing.assert_allclose(rest[groups[0]].mean(axis=0), [100, 100, 30], atol=1.5)
    np.testing.assert_allclose(rest[groups[1]].mean(axis=0), [350, 300, 50], atol=1.5)
    with pytest.raises(ValueError, match="at least 3 points"):
        remove_plane(np.array([[0.0, 0.0, 100.0]] * 5))


def test_register_mesh_recovers_a_small_move():
    box = trimesh.creation.box((80.0, 60.0, 30.0))
    truth = RigidTransform.from_euler_xyz_deg((0, 0, 25), (203.0, 96.0, 15.0))
    start = RigidTransform.from_euler_xyz_deg((0, 0, 21), (200.0, 100.0, 15.0))
    # a partial view: the top, the -y and the +x sides (three faces fix all 6 DOF)
    pts, face = trimesh.sample.sample_surface_even(box, 3000, seed=np.random.default_rng(1))
    normals = box.face_normals[face]
    keep = (normals[:, 2] > 0.9) | (normals[:, 1] < -0.9) | (normals[:, 0] > 0.9)
    obs = truth.apply(np.asarray(pts)[keep])
    reg = register_mesh(box, start, obs)
    d_mm, d_deg = pose_deviation(reg.object2cmm, truth)
    assert d_mm < 0.3 and d_deg < 0.2
    assert reg.fitness > 0.95 and reg.rmse_mm < 2.0  # to the nearest of ~2 mm spaced samples


def test_point_cloud_tracker_moves_fixture_and_finds_intruder(workspace):
    cam, cmm2camera, renderer = workspace
    scene = make_scene()
    truth = RigidTransform.from_euler_xyz_deg((0, 0, 19.0), (256.0, 295.0, 10.0))
    size = (50.0, 40.0, 70.0)
    box_pose = RigidTransform.from_euler_xyz_deg((0, 0, 25.0), (330.0, 160.0, 35.0))
    bodies = [Body(o.name, o.mesh, truth if o.name == "fixture-plate" else o.pose)
              for o in scene.objects]
    bodies.append(Body("intruder", trimesh.creation.box(size), box_pose))
    frame = renderer.render(bodies, [], noise_sigma=0.0)
    cloud = renderer.point_cloud(frame, step=3, noise_mm=0.2, rng=np.random.default_rng(2))
    eye = cmm2camera.inverse().translation
    tracker = PointCloudTracker(scene, sensor_origin_mm=eye)
    report = tracker.process(cloud)
    plate, vise = report.objects
    assert plate.detected and vise.detected
    d_mm, d_deg = pose_deviation(plate.pose, truth)
    assert d_mm < 1.0 and d_deg < 0.5
    assert plate.pose.translation[2] == pytest.approx(10.0)  # rests on the table
    assert vise.deviation_mm < 1.0
    (u,) = report.unknown
    corners = box_pose.apply(np.array(list(itertools.product(*[(-s / 2, s / 2) for s in size]))))
    assert u.region.contains(corners).all()
    assert u.region.aabb_mm[0, 2] == pytest.approx(0.0)

    world = World.from_scene(scene)
    engine = Engine(world)
    move = ((260.0, 160.0, 40.0), (400.0, 160.0, 40.0))
    assert status_of(engine.check_move(*move), engine.safety) == "clear"
    assert tracker.apply(report, world) == 3
    assert status_of(engine.check_move(*move), engine.safety) == "collision"
    assert pose_deviation(world.get("fixture-plate").pose, truth)[0] < 1.0


def test_point_cloud_tracker_rejects_unknown_names():
    with pytest.raises(ValueError, match="no objects named"):
        PointCloudTracker(make_scene(), track=["nope"])
