"""One pose from a marker seen by several cameras (tracking/joint.py)."""

from __future__ import annotations

import numpy as np
import pytest

from cmmvision.frames import RigidTransform
from cmmvision.sim.workspace import MarkerDecal, WorkspaceRenderer, camera_rig, render_views
from cmmvision.tracking.joint import MarkerView, joint_object_pose
from cmmvision.tracking.markers import (
    MarkerDetector,
    MarkerSpec,
    object_pose,
    pose_deviation,
    refine_many,
)

DICT = "DICT_APRILTAG_36h11"


@pytest.fixture(scope="module")
def two_views():
    """Three free markers (tilted, lifted) rendered by the rig's front and right cameras."""
    rig = camera_rig(2)
    rends = {n: WorkspaceRenderer(c, p) for n, (c, p) in rig.items()}
    truths = [RigidTransform.from_euler_xyz_deg((12.0, -8.0, 35.0), (260.0, 230.0, 60.0)),
              RigidTransform.from_euler_xyz_deg((-10.0, 14.0, -70.0), (380.0, 300.0, 90.0)),
              RigidTransform.from_euler_xyz_deg((5.0, 9.0, 150.0), (320.0, 140.0, 30.0))]
    decals = [MarkerDecal(DICT, 30 + i, 40.0, t) for i, t in enumerate(truths)]
    frames = render_views(rends, [], decals, seed=5)
    det = MarkerDetector([DICT])
    found = {}
    for name, fr in frames.items():
        cam = rends[name].camera
        for d in refine_many(fr.image, det.detect(fr.image), cam):
            found.setdefault(d.marker_id, []).append(
                MarkerView(d, cam, rends[name].cmm2camera))
    return truths, found


def test_joint_pose_of_free_markers_within_a_tenth_mm_and_twentieth_degree(two_views):
    truths, found = two_views
    ident = RigidTransform.identity()
    for i, truth in enumerate(truths):
        views = found[30 + i]
        assert len(views) == 2, f"marker {30 + i} seen by {len(views)} cameras"
        spec = MarkerSpec(DICT, 30 + i, 40.0)
        est = joint_object_pose(views, spec, ident)
        d_mm, d_deg = pose_deviation(est.object2cmm, truth)
        assert d_mm < 0.1 and d_deg < 0.05, (i, d_mm, d_deg)
        assert est.points > 0.9 * sum(len(v.detection.edges.normalized) for v in views)
        # one camera alone is weaker along its ray: the joint covariance is smaller
        singles = [object_pose(v.detection, spec, v.camera, v.cmm2camera, ident) for v in views]
        for s in singles:
            assert np.trace(est.covariance[:3, :3]) < np.trace(s.covariance[:3, :3])


def test_joint_pose_keeps_a_table_resting_object_on_the_table(two_views):
    truths, found = two_views
    views = found[32]
    spec = MarkerSpec(DICT, 32, 40.0, rests_on_table=True)
    nominal = RigidTransform(truths[2].rotation, truths[2].translation + (5.0, -3.0, 0.0))
    est = joint_object_pose(views, spec, nominal)
    assert est.dof == 3
    assert est.object2cmm.translation[2] == pytest.approx(nominal.translation[2], abs=1e-9)
    assert np.all(est.covariance[2, :] == 0) and np.all(est.covariance[:, 3:5] == 0)
    assert np.linalg.norm(est.object2cmm.translation - truths[2].translation) < 0.1


def test_joint_pose_needs_a_view():
    with pytest.raises(ValueError, match="at least one view"):
        joint_object_pose([], MarkerSpec(DICT, 1, 40.0), RigidTransform.identity())
