"""Marker detection, sub-pixel corners, poses and hysteresis on ray-cast frames."""

from __future__ import annotations

import numpy as np
import pytest

from cmmvision.frames import RigidTransform
from cmmvision.sim.workspace import MarkerDecal
from cmmvision.tracking.markers import (
    MarkerDetector,
    MarkerSpec,
    PoseFilter,
    aruco_dictionary,
    object_pose,
    pose_deviation,
    refine_corners,
)

DICT = "DICT_APRILTAG_36h11"


def _marker_frame(workspace, rng):
    cam, cmm2camera, renderer = workspace
    decals = []
    for i in range(5):
        yaw = rng.uniform(-180, 180)
        xy = (120 + 70 * i + rng.uniform(-10, 10), 180 + 60 * i + rng.uniform(-10, 10))
        decals.append(MarkerDecal(DICT, i, 40.0,
                                  RigidTransform.from_euler_xyz_deg((0, 0, yaw), (*xy, 0.0))))
    image = renderer.render([], decals, rng=rng).image
    return image, decals


def test_aruco_dictionary_rejects_unknown_name():
    with pytest.raises(ValueError, match="unknown cv2.aruco dictionary 'DICT_NOPE'"):
        aruco_dictionary("DICT_NOPE")


def test_refine_corners_beats_subpix_bias(workspace, rng):
    cam, cmm2camera, _ = workspace
    image, decals = _marker_frame(workspace, rng)
    found = MarkerDetector([DICT]).detect(image)
    assert [d.marker_id for d in found] == [0, 1, 2, 3, 4]
    raw, refined = [], []
    for det in found:
        truth = cam.project(cmm2camera.apply(decals[det.marker_id].corners_mm()))
        raw.append(np.linalg.norm(det.corners_px - truth, axis=1))
        ref = refine_corners(image, det, cam)
        refined.append(np.linalg.norm(ref.corners_px - truth, axis=1))
        # normalized corners are the undistorted refined ones
        np.testing.assert_allclose(cam.undistort_points(ref.corners_px), ref.normalized,
                                   atol=1e-9)
    raw_rms = float(np.sqrt(np.mean(np.concatenate(raw) ** 2)))
    ref_rms = float(np.sqrt(np.mean(np.concatenate(refined) ** 2)))
    assert ref_rms < 0.06
    assert ref_rms < 0.5 * raw_rms


def test_object_pose_on_table_within_half_mm_and_fifth_degree(workspace):
    """The Must-show accuracy: table-resting objects at the paper's camera geometry."""
    cam, cmm2camera, renderer = workspace
    rng = np.random.default_rng(7)
    spec_m2o = RigidTransform.from_euler_xyz_deg((0, 0, 90), (10.0, -5.0, 25.0))
    nominal = RigidTransform.from_euler_xyz_deg((0, 0, 0), (300.0, 300.0, 25.0))
    spec = MarkerSpec(DICT, 11, 40.0, spec_m2o, rests_on_table=True)
    errs = []
    for k in range(4):
        truth = RigidTransform.from_euler_xyz_deg(
            (0, 0, rng.uniform(-180, 180)),
            (100 + 130 * k + rng.uniform(-20, 20), 150 + 90 * k + rng.uniform(-20, 20), 25.0))
        decal = MarkerDecal(DICT, 11, 40.0, truth @ spec_m2o)
        image = renderer.render([], [decal], rng=rng).image
        (det,) = MarkerDetector([DICT]).detect(image)
        est = object_pose(refine_corners(image, det, cam), spec, cam, cmm2camera, nominal)
        assert est.dof == 3
        assert est.object2cmm.translation[2] == pytest.approx(25.0)
        errs.append(pose_deviation(est.object2cmm, truth))
    errs_a = np.array(errs)
    assert errs_a[:, 0].max() < 0.5, errs
    assert errs_a[:, 1].max() < 0.2, errs


def test_object_pose_free_six_dof_is_weaker_but_close(workspace):
    """A marker of 40 mm seen from 0.8 m: 6-DOF is good to ~1-2 mm along the viewing ray."""
    cam, cmm2camera, renderer = workspace
    rng = np.random.default_rng(3)
    truth = RigidTransform.from_euler_xyz_deg((8.0, -5.0, 40.0), (320.0, 260.0, 60.0))
    decal = MarkerDecal(DICT, 4, 40.0, truth)
    image = renderer.render([], [decal], rng=rng).image
    (det,) = MarkerDetector([DICT]).detect(image)
    spec = MarkerSpec(DICT, 4, 40.0)
    est = object_pose(refine_corners(image, det, cam), spec, cam, cmm2camera,
                      RigidTransform.identity())
    d_mm, d_deg = pose_deviation(est.object2cmm, truth)
    assert est.dof == 6
    assert d_mm < 3.0
    assert d_deg < 2.0
    assert est.rms_px < 0.2


def test_detector_rois_find_marker_and_skip_elsewhere(workspace, rng):
    image, decals = _marker_frame(workspace, rng)
    det = MarkerDetector([DICT])
    full = {d.marker_id: d for d in det.detect(image)}
    c = full[2].corners_px
    x0, y0 = c.min(axis=0) - 30
    x1, y1 = c.max(axis=0) + 30
    found = det.detect(image, rois=[(x0, y0, x1, y1)])
    assert [d.marker_id for d in found] == [2]
    np.testing.assert_allclose(found[0].corners_px, c, atol=0.05)


def test_pose_filter_holds_noise_follows_moves_and_drift():
    rng = np.random.default_rng(1)
    base = RigidTransform.from_euler_xyz_deg((0, 0, 10), (100.0, 50.0, 0.0))
    flt = PoseFilter(move_mm=0.5, move_deg=0.3, consistent_frames=5, settle_mm=0.1)
    first, changed = flt.update(base)
    assert changed and first is base

    def noisy(p, s=0.05):
        return RigidTransform(p.rotation, p.translation + rng.normal(0, s, 3))

    for _ in range(10):
        rep, changed = flt.update(noisy(base))
        assert not changed and rep is base
    moved = RigidTransform.from_euler_xyz_deg((0, 0, 10), (103.0, 50.0, 0.0))
    rep, changed = flt.update(moved)
    assert changed and rep is moved
    # a small but consistent shift of 0.3 mm (below the jump threshold): after 5 frames
    drift = RigidTransform.from_euler_xyz_deg((0, 0, 10), (103.3, 50.0, 0.0))
    results = [flt.update(noisy(drift, 0.01)) for _ in range(5)]
    assert [c for _, c in results] == [False, False, False, False, True]
    assert pose_deviation(flt.reported, drift)[0] < 0.02
