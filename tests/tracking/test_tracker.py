"""The per-frame tracker on ray-cast frames: poses, unknown obstacles, world updates."""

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
from cmmvision.tracking.tracker import TrackerOptions, WorkspaceTracker

from .conftest import make_scene, render_scene


@pytest.fixture(scope="module")
def scene():
    return make_scene()


def test_moved_fixture_moves_in_world_and_changes_the_verdict(workspace, scene):
    cam, cmm2camera, renderer = workspace
    truth = RigidTransform.from_euler_xyz_deg((0, 0, 35.0), (310.0, 300.0, 10.0))
    image = render_scene(renderer, scene, {"fixture-plate": truth}, seed=1)
    tracker = WorkspaceTracker(scene, (cam, cmm2camera))
    report = tracker.process(image)
    plate, vise = report.objects
    assert plate.name == "fixture-plate" and plate.detected and plate.changed
    d_mm, d_deg = pose_deviation(plate.pose, truth)
    assert d_mm < 0.5 and d_deg < 0.2
    # deviation_mm is the largest displacement of the plate's corners, turn included
    nominal = scene.object("fixture-plate").pose
    corners = np.array(list(itertools.product((-60.0, 60.0), (-40.0, 40.0), (-10.0, 10.0))))
    expected = np.linalg.norm(truth.apply(corners) - nominal.apply(corners), axis=1).max()
    assert expected > 70.0  # 60 mm of translation and 20 degrees of turn
    assert plate.deviation_mm == pytest.approx(expected, abs=0.5)
    assert plate.deviation_deg == pytest.approx(20.0, abs=0.2)
    assert vise.detected and vise.deviation_mm < 0.5 and vise.deviation_deg < 0.2
    assert report.unknown_checked is False and report.unknown == ()

    world = World.from_scene(scene)
    engine = Engine(world)
    down = ((355.0, 300.0, 100.0), (355.0, 300.0, 10.0))
    assert status_of(engine.check_move(*down), engine.safety) == "clear"
    assert tracker.apply(report, world) == 2
    assert pose_deviation(world.get("fixture-plate").pose, truth)[0] < 0.5
    assert status_of(engine.check_move(*down), engine.safety) == "collision"

    # the next frame (new noise, ROI search) changes nothing: no flicker
    again = tracker.process(render_scene(renderer, scene, {"fixture-plate": truth}, seed=2))
    assert all(o.detected and not o.changed for o in again.objects)
    assert again.objects[0].pose is plate.pose
    version = world.version
    assert tracker.apply(again, world) == 0 and world.version == version


def test_hidden_marker_is_reported_not_detected(workspace, scene):
    cam, cmm2camera, renderer = workspace
    # a lid over the vise marker hides it
    lid = trimesh.creation.box((70.0, 70.0, 2.0))
    vise = scene.object("vise").pose
    lid_pose = RigidTransform(vise.rotation, vise.translation + [0.0, 0.0, 40.0])
    image = render_scene(renderer, scene, extra=[Body("lid", lid, lid_pose)], seed=3)
    report = WorkspaceTracker(scene, (cam, cmm2camera)).process(image)
    plate, v = report.objects
    assert plate.detected
    assert not v.detected and v.pose is None
    assert v.to_json() == {"name": "vise", "detected": False, "why": "marker 9 not visible"}


@pytest.mark.parametrize(("dx", "dy", "side"), [(16.0, 16.0, 10.0), (-18.0, 18.0, 12.0)])
def test_partly_hidden_marker_is_not_used(workspace, scene, dx, dy, side):
    """A chip over a corner of the marker's black square: aruco still decodes the
    marker, but its pose would be off by 0.7-2 mm; the pattern fit's residual
    (1-3 px against ~0.04 px for a clean marker) rejects it."""
    cam, cmm2camera, renderer = workspace
    vise = scene.object("vise").pose
    chip = trimesh.creation.box((side, side, 1.0))
    chip_pose = RigidTransform(vise.rotation, vise.apply(np.array([dx, dy, 27.0])))
    image = render_scene(renderer, scene, extra=[Body("chip", chip, chip_pose)], seed=3)
    accept_all = TrackerOptions(max_marker_rms_px=float("inf"))
    loose = WorkspaceTracker(scene, (cam, cmm2camera), options=accept_all).process(image)
    assert loose.objects[1].detected
    assert pose_deviation(loose.objects[1].pose, vise)[0] > 0.5  # what is avoided
    report = WorkspaceTracker(scene, (cam, cmm2camera)).process(image)
    plate, v = report.objects
    assert plate.detected
    assert not v.detected and v.pose is None and v.rms_px is not None and v.rms_px > 0.5
    assert v.to_json()["why"].startswith("marker 9 fits its pattern to ")
    assert "partly hidden" in v.to_json()["why"]
    # a chip beside the marker's black square (on its white margin) changes nothing
    beside = RigidTransform(vise.rotation, vise.apply(np.array([0.0, 20.0, 27.0])))
    image = render_scene(renderer, scene, extra=[Body("chip", trimesh.creation.box(
        (8.0, 8.0, 1.0)), beside)], seed=3)
    v = WorkspaceTracker(scene, (cam, cmm2camera)).process(image).objects[1]
    assert v.detected and v.rms_px < 0.1 and pose_deviation(v.pose, vise)[0] < 0.05


def test_standing_marker_keeps_its_measurement_a_moved_one_is_measured_again(workspace, scene):
    cam, cmm2camera, renderer = workspace
    nominal = scene.object("fixture-plate").pose
    frames = [render_scene(renderer, scene, seed=s) for s in (11, 12)]
    tracker = WorkspaceTracker(scene, (cam, cmm2camera))
    first = tracker.process(frames[0]).objects[0]
    again = tracker.process(frames[1]).objects[0]
    # new sensor noise moves aruco's corners by < 0.15 px: the measurement is kept
    assert np.array_equal(again.estimate.as_matrix(), first.estimate.as_matrix())
    every = WorkspaceTracker(scene, (cam, cmm2camera), options=TrackerOptions(reuse_px=0.0))
    e0 = every.process(frames[0]).objects[0].estimate
    e1 = every.process(frames[1]).objects[0].estimate
    assert np.array_equal(e0.as_matrix(), first.estimate.as_matrix())
    assert not np.array_equal(e1.as_matrix(), e0.as_matrix())  # measured again: other noise
    assert pose_deviation(e1, nominal)[0] < 0.05
    assert pose_deviation(first.estimate, nominal)[0] < 0.05
    # moved by 1 mm (1.5 px): measured again, and found where it is
    moved = RigidTransform(nominal.rotation, nominal.translation + [1.0, 0.0, 0.0])
    third = tracker.process(render_scene(renderer, scene, {"fixture-plate": moved}, seed=13))
    assert pose_deviation(third.objects[0].estimate, moved)[0] < 0.05


def test_unknown_box_added_to_world_then_removed_when_clear(workspace, scene, empty_table):
    cam, cmm2camera, renderer = workspace
    size = (50.0, 40.0, 70.0)
    pose = RigidTransform.from_euler_xyz_deg((0, 0, 25.0), (330.0, 160.0, 35.0))
    box = Body("intruder", trimesh.creation.box(size), pose)
    corners = pose.apply(np.array(list(itertools.product(*[(-s / 2, s / 2) for s in size]))))
    tracker = WorkspaceTracker(scene, (cam, cmm2camera), reference_image=empty_table,
                               options=TrackerOptions(clear_frames=2))
    world = World.from_scene(scene)
    engine = Engine(world)
    move = ((260.0, 160.0, 40.0), (400.0, 160.0, 40.0))
    assert status_of(engine.check_move(*move), engine.safety) == "clear"

    report = tracker.process(render_scene(renderer, scene, extra=[box], seed=4))
    assert len(report.seen_unknown) == 1  # the known fixtures and the riser are masked
    (u,) = report.unknown
    assert u.name == "unknown-1" and u.changed
    assert u.region.contains(corners).all()
    line = report.to_json("frames/0001.png")
    assert line["unknown"][0]["pixels"] == u.region.pixels
    assert np.all(np.array(line["unknown"][0]["aabb_mm"][0]) <= corners.min(axis=0) + 1e-3)
    tracker.apply(report, world)
    assert "unknown-1" in world
    assert status_of(engine.check_move(*move), engine.safety) == "collision"

    clear_frame = render_scene(renderer, scene, seed=5)
    r1 = tracker.process(clear_frame)
    assert r1.seen_unknown == () and [x.name for x in r1.unknown] == ["unknown-1"]
    assert r1.removed == ()
    r2 = tracker.process(clear_frame)
    assert r2.unknown == () and r2.removed == ("unknown-1",)
    tracker.apply(r2, world)
    assert "unknown-1" not in world
    assert status_of(engine.check_move(*move), engine.safety) == "clear"


def test_tracker_rejects_bad_inputs(workspace, scene):
    cam, cmm2camera, _ = workspace
    with pytest.raises(TypeError, match="Calibration or a"):
        WorkspaceTracker(scene, (cmm2camera, cam))
    tracker = WorkspaceTracker(scene, (cam, cmm2camera))
    with pytest.raises(ValueError, match="frame is 640x480, the camera 1280x1024"):
        tracker.process(np.zeros((480, 640), np.uint8))


def test_machine_parts_are_masked_at_the_pivot(workspace, scene, empty_table):
    from pathlib import Path

    from cmmvision.sim.workspace import machine_bodies

    from .conftest import scene_dict

    cam, cmm2camera, renderer = workspace
    models = Path(__file__).resolve().parents[2] / "models" / "cmm" / "bridge.toml"
    data = scene_dict()
    data["machine"] = {"file": str(models)}
    with_machine = make_scene(data)
    pivot = (450.0, 250.0, 200.0)
    parts = machine_bodies(with_machine.machine, pivot)
    image = render_scene(renderer, with_machine, extra=parts, seed=6)
    tracker = WorkspaceTracker(with_machine, (cam, cmm2camera), reference_image=empty_table)
    assert tracker.process(image, machine_pivot_mm=pivot).seen_unknown == ()
    tracker.reset()
    # without the machine's position the ram and head are unknown
    assert len(tracker.process(image).seen_unknown) >= 1


def test_unknown_object_on_a_known_fixture_is_seen(workspace, scene, empty_table):
    """The fixtures' look is learned from the first frame, so a clamp put on one shows."""
    cam, cmm2camera, renderer = workspace
    plate = scene.object("fixture-plate").pose
    size = (30.0, 20.0, 25.0)
    clamp_pose = plate @ RigidTransform.from_euler_xyz_deg((0, 0, 10), (-40.0, 20.0, 22.5))
    clamp = Body("clamp", trimesh.creation.box(size), clamp_pose)
    corners = clamp_pose.apply(np.array(list(itertools.product(*[(-s / 2, s / 2)
                                                                for s in size]))))
    before = render_scene(renderer, scene, seed=7)
    after = render_scene(renderer, scene, extra=[clamp], seed=8)
    tracker = WorkspaceTracker(scene, (cam, cmm2camera), reference_image=empty_table)
    assert tracker.process(before).seen_unknown == ()
    report = tracker.process(after)
    (region,) = report.seen_unknown
    assert region.contains(corners).all()
    # learned with the clamp on: its spot shows once it is gone, until relearn()
    tracker.relearn()
    assert tracker.process(after).seen_unknown == ()
    assert len(tracker.process(before).seen_unknown) == 1
    tracker.relearn()
    assert tracker.process(before).seen_unknown == ()
    # without learning, the fixture's whole silhouette is skipped and the clamp is missed
    blind = WorkspaceTracker(scene, (cam, cmm2camera), reference_image=empty_table,
                             options=TrackerOptions(learn_known=False))
    blind.process(before)
    assert blind.process(after).seen_unknown == ()


def _known_cell(workspace, empty_table, fixture, unknown_body, clear_frames=2):
    """A scene of one known fixture, the tracker after a frame without and one with the
    unknown body (the fixture's look is learned from the first)."""
    from .conftest import make_scene as _make

    cam, cmm2camera, renderer = workspace
    scene = _make({"units": "mm", "tracking": {"max_height_mm": 300.0}, "object": [fixture]})
    before = render_scene(renderer, scene, seed=21)
    after = render_scene(renderer, scene, extra=[unknown_body], seed=22)
    tracker = WorkspaceTracker(scene, (cam, cmm2camera), reference_image=empty_table,
                               options=TrackerOptions(clear_frames=clear_frames))
    assert tracker.process(before).seen_unknown == ()
    report = tracker.process(after)
    known = [o.mesh.copy().apply_transform(o.pose.as_matrix()) for o in scene.objects]
    return tracker, report, before, known


def _fixture_grid(center, size, inset_mm):
    """Points inside a box fixture, at least ``inset_mm`` from its faces."""
    axes = [np.linspace(c - s / 2 + inset_mm, c + s / 2 - inset_mm, 12)
            for c, s in zip(center, size, strict=True)]
    return np.array(list(itertools.product(*axes)))


def test_box_leaning_on_a_known_fixture_is_cut_at_its_face(workspace, empty_table):
    """The board leans on the fixture's front edge, between it and the camera: its
    volume ends at the fixture (and takes in the fixture's outline band it crosses)."""
    from cmmvision.testing.obstacle_scenes import (
        ideal_volume_mm3,
        lean_fixture,
        leaning_box,
        points_hidden_by,
    )

    cam, cmm2camera, _ = workspace
    mesh, pose = leaning_box()
    board = mesh.copy().apply_transform(pose.as_matrix())
    tracker, report, before, known = _known_cell(workspace, empty_table, lean_fixture(),
                                                 Body("board", mesh, pose))
    (r,) = report.seen_unknown
    inside = trimesh.sample.volume_mesh(board, 400)
    assert r.contains(np.vstack([board.vertices, inside])).all()
    ideal = ideal_volume_mm3(cam, cmm2camera, board, known)
    assert ideal < r.volume_mm3 < 2.0 * ideal
    # the fixture behind the board (10 mm and more inside it) is not in the obstacle,
    # though the board hides it: the volume stops at the fixture's surface
    block = lean_fixture()
    grid = _fixture_grid(block["translation_mm"], block["box_mm"], 10.0)
    hidden = points_hidden_by(cmm2camera.inverse().translation, board, grid)
    assert hidden.sum() > 100
    assert not r.contains(grid[hidden]).any()
    # the board is removed when it is gone
    assert tracker.process(before).removed == ()
    gone = tracker.process(before)
    assert gone.unknown == () and gone.removed == ("unknown-1",)


def test_box_on_a_known_fixture_stands_on_its_top(workspace, empty_table):
    from cmmvision.testing.obstacle_scenes import box_mesh, box_points, ideal_volume_mm3

    cam, cmm2camera, _ = workspace
    fixture = {"name": "plate", "box_mm": [160.0, 120.0, 40.0],
               "translation_mm": [250.0, 300.0, 20.0]}
    size = (40.0, 30.0, 30.0)
    pose = RigidTransform.from_euler_xyz_deg((0, 0, 20), (250.0, 300.0, 40.0))
    box = box_mesh(size).apply_transform(pose.as_matrix())
    tracker, report, _, known = _known_cell(workspace, empty_table, fixture,
                                            Body("box", box_mesh(size), pose))
    (r,) = report.seen_unknown
    assert r.contains(box_points(size, pose)).all()
    # cut at the plate's top (40 mm), within the corner sampling: not down to the table
    assert 36.0 < r.aabb_mm[0, 2] <= 40.0
    assert r.aabb_mm[1, 2] == pytest.approx(300.0)
    ideal = ideal_volume_mm3(cam, cmm2camera, box, known)
    assert ideal < r.volume_mm3 < 2.0 * ideal
    world = World.from_scene(tracker.scene)
    tracker.apply(report, world)
    assert world.get("unknown-1").mesh.is_watertight


def test_held_obstacle_follows_the_machine_parts_that_shaped_it():
    """Same box, but the probe it keeps its gap around moved: the volume is replaced."""
    from cmmvision.tracking.obstacles import UnknownRegion
    from cmmvision.tracking.tracker import UnknownBook

    verts = np.array(list(itertools.product((0.0, 10.0), (0.0, 10.0), (0.0, 10.0))))
    aabb = np.vstack([verts.min(0), verts.max(0)])
    book = UnknownBook(clear_frames=2, update_mm=2.0)

    def region(stamp):
        return UnknownRegion(verts, aabb, 500, (0, 0, 40, 40), moving_stamp=stamp)

    book.update([region("probe at A")])
    book.update([region("probe at A")])
    assert not book.held[0].changed
    book.update([region("probe at B")])
    (u,) = book.held
    assert u.changed and u.region.moving_stamp == "probe at B"
