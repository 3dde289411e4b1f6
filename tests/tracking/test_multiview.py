"""The multi-camera tracker: joint marker poses and the carved unknown volume."""

from __future__ import annotations

import numpy as np
import pytest

from cmmvision.collision.world import World
from cmmvision.frames import RigidTransform
from cmmvision.sim.hull import exact_visual_hull
from cmmvision.sim.workspace import Body, WorkspaceRenderer, camera_rig, render_views, scene_bodies
from cmmvision.testing.obstacle_scenes import box_mesh, box_points, probe_bodies, probe_meshes_cmm
from cmmvision.tracking.markers import pose_deviation
from cmmvision.tracking.multiview import MultiCameraTracker

from .conftest import make_scene

BOX = ((50.0, 40.0, 70.0), RigidTransform.from_euler_xyz_deg((0, 0, 25), (330.0, 200.0, 0.0)))
TIP = np.array([318.0, 178.0, 95.0])  # the probe stands over the box's near corner
MOVED = RigidTransform.from_euler_xyz_deg((0.0, 0.0, 19.0), (253.0, 298.5, 10.0))


@pytest.fixture(scope="module")
def cell():
    scene = make_scene()
    rig = camera_rig(3)
    rends = {n: WorkspaceRenderer(c, p) for n, (c, p) in rig.items()}
    bodies, markers = scene_bodies(scene)
    refs = render_views(rends, bodies, markers, seed=11)
    size, pose = BOX
    moved_bodies, moved_markers = scene_bodies(scene, {"fixture-plate": MOVED})
    unknown = Body("unknown", box_mesh(size), pose)
    frames = render_views(rends, [*moved_bodies, unknown, *probe_bodies(TIP)], moved_markers,
                          seed=12)
    return scene, rig, rends, refs, frames


def _track(cell, names):
    scene, rig, _, refs, frames = cell
    tracker = MultiCameraTracker(scene, {n: rig[n] for n in names},
                                 {n: refs[n].image for n in names})
    report = tracker.process({n: frames[n].image for n in names},
                             extra_meshes_cmm=probe_meshes_cmm(TIP))
    tracker.close()
    return tracker, report


def test_multiview_contains_the_box_the_probe_hides_from_one_camera(cell):
    scene, _, rends, _, frames = cell
    tracker, report = _track(cell, ("front", "right", "back"))
    size, pose = BOX
    pts = box_points(size, pose, n=8)
    inside = np.zeros(len(pts), dtype=bool)
    for u in report.seen_unknown:
        inside |= u.contains(pts)
    assert inside.all(), f"{(~inside).sum()} of {len(pts)} box points outside every obstacle"
    # tighter than the exact visual hull of the same cameras allows, within 1.3x
    target = box_mesh(size)
    target.apply_transform(pose.as_matrix())
    main = max(report.seen_unknown, key=lambda u: u.contains(pts).sum())
    roi = np.vstack([main.aabb_mm[0] - 6.0, main.aabb_mm[1] + 6.0])
    solids = tracker._known_solids()
    floor = exact_visual_hull(rends, frames, target, [o.name for o in scene.objects],
                              roi_mm=roi, step_mm=1.0, known_solids=solids,
                              moving=probe_meshes_cmm(TIP))
    assert floor.volume_mm3 < main.volume_mm3 < 1.3 * floor.volume_mm3
    # the carved mesh goes into the world as it is, and keeps the probe clear
    world = World.from_scene(scene)
    tracker.apply(report, world)
    assert all(u.name in world for u in report.unknown)
    for m in probe_meshes_cmm(TIP):
        assert not main.contains(m.vertices).any()


def test_multiview_marker_pose_from_every_camera(cell):
    _, report = _track(cell, ("front", "right", "back"))
    obs = {o.name: o for o in report.objects}
    plate = obs["fixture-plate"]
    assert plate.detected and len(plate.cameras) >= 2
    d_mm, d_deg = pose_deviation(plate.estimate, MOVED)
    assert d_mm < 0.1 and d_deg < 0.05
    assert plate.covariance is not None and plate.covariance[2, 2] == 0.0  # rests on table
    line = report.to_json("0001.png")
    assert line["objects"][0]["cameras"] == list(plate.cameras)
    assert all("aabb_mm" in u for u in line["unknown"])


def test_multiview_rejects_frames_of_unknown_cameras(cell):
    scene, rig, _, refs, frames = cell
    tracker = MultiCameraTracker(scene, {"front": rig["front"]}, {"front": refs["front"].image})
    with pytest.raises(ValueError, match="unknown cameras"):
        tracker.process({"side": frames["front"].image})
    with pytest.raises(ValueError, match="references for unknown cameras"):
        MultiCameraTracker(scene, {"front": rig["front"]}, {"top": refs["front"].image})
    tracker.close()


def test_one_camera_volume_is_a_cone_the_cameras_together_cut(cell):
    _, one = _track(cell, ("front",))
    _, three = _track(cell, ("front", "right", "back"))
    size, pose = BOX
    pts = box_points(size, pose, n=6)
    v1 = sum(u.volume_mm3 for u in one.seen_unknown if u.contains(pts).any())
    v3 = sum(u.volume_mm3 for u in three.seen_unknown if u.contains(pts).any())
    assert v3 < 0.5 * v1
