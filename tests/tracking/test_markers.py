"""Marker detection, sub-pixel corners, poses and hysteresis on ray-cast frames."""

from __future__ import annotations

import numpy as np
import pytest

from cmmvision.frames import RigidTransform
from cmmvision.sim.workspace import MarkerDecal, WorkspaceRenderer
from cmmvision.tracking.markers import (
    MarkerDetection,
    MarkerDetector,
    MarkerEdges,
    MarkerSpec,
    PoseFilter,
    aruco_dictionary,
    marker_cells,
    object_pose,
    pattern_runs,
    pose_deviation,
    refine_corners,
    refine_many,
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
        assert ref.normalized is not None
        np.testing.assert_allclose(cam.undistort_points(ref.corners_px), ref.normalized,
                                   atol=1e-9)
        assert ref.edges is not None and len(ref.edges.normalized) > 200
    raw_rms = float(np.sqrt(np.mean(np.concatenate(raw) ** 2)))
    ref_rms = float(np.sqrt(np.mean(np.concatenate(refined) ** 2)))
    assert ref_rms < 0.02
    assert ref_rms < 0.2 * raw_rms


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


def _free_truths() -> list[RigidTransform]:
    """Tilted markers at several heights; each sticker clears the table."""
    return [RigidTransform.from_euler_xyz_deg(e, t) for e, t in (
        ((8.0, -5.0, 40.0), (320.0, 260.0, 60.0)),
        ((-14.0, 3.0, 170.0), (120.0, 120.0, 12.0)),
        ((5.0, 13.0, -100.0), (520.0, 450.0, 95.0)),
        ((-6.0, -12.0, -20.0), (150.0, 470.0, 40.0)))]


def test_object_pose_free_six_dof_within_half_mm_and_fifth_degree(workspace):
    """The Must-show accuracy holds for free (6-DOF) markers too, tilted and lifted."""
    cam, cmm2camera, renderer = workspace
    truths = _free_truths()
    decals = [MarkerDecal(DICT, 4 + i, 40.0, t) for i, t in enumerate(truths)]
    image = renderer.render([], decals, rng=np.random.default_rng(3)).image
    found = refine_many(image, MarkerDetector([DICT]).detect(image), cam)
    assert [d.marker_id for d in found] == [4, 5, 6, 7]
    for d in found:
        assert d.edges is not None and len(d.edges.normalized) > 200
        est = object_pose(d, MarkerSpec(DICT, d.marker_id, 40.0), cam, cmm2camera,
                          RigidTransform.identity())
        d_mm, d_deg = pose_deviation(est.object2cmm, truths[d.marker_id - 4])
        assert est.dof == 6
        assert d_mm < 0.5, (d.marker_id, d_mm)
        assert d_deg < 0.2, (d.marker_id, d_deg)
        assert est.rms_px < 0.1
        # the reported uncertainty is small but not zero, and largest along the ray
        assert 0.0 < est.std_mm.max() < 0.5


def test_pattern_runs_are_the_black_white_boundaries():
    cells = marker_cells(DICT, 11)
    n = cells.shape[0]
    runs = pattern_runs(DICT, 11)
    assert runs.cells == n == 8
    length = np.linalg.norm(runs.end - runs.start, axis=1)
    # the four sides of the black square, whole
    for side in range(4):
        assert np.sum(runs.outer == side) == 1
        assert length[runs.outer == side][0] == pytest.approx(1.0)
    # every unit boundary between cells of different colour (the quiet zone is white)
    ext = np.pad(cells, 1, constant_values=True)
    unit = (np.sum(ext[1:, 1:-1] != ext[:-1, 1:-1]) + np.sum(ext[1:-1, 1:] != ext[1:-1, :-1]))
    assert length.sum() * n == pytest.approx(unit)

    def white(p):
        col, row = int(np.floor((p[0] + 0.5) * n)) + 1, int(np.floor((0.5 - p[1]) * n)) + 1
        return bool(ext[row, col])

    for a, b, nu in zip(runs.start, runs.end, runs.normal):
        mid = 0.5 * (a + b)
        assert white(mid + 0.25 / n * nu) and not white(mid - 0.25 / n * nu)
    # the lines pass through the runs' end points
    h = np.column_stack([runs.start, np.ones(len(runs.start))])
    assert np.abs(np.sum(runs.lines * h, axis=1)).max() < 1e-12


def _synthetic_edges(spec, truth, cmm2camera, cam, rng, sigma_px):
    """Exact edge points of a marker seen at ``truth``, with normal noise of sigma_px."""
    runs = pattern_runs(spec.dictionary, spec.id)
    m2c = cmm2camera @ truth @ spec.marker2object
    pts, run = [], []
    for k, (a, b) in enumerate(zip(runs.start, runs.end)):
        t = np.linspace(0.1, 0.9, 8)[:, None]
        u = (a + t * (b - a)) * spec.size_mm
        x = m2c.apply(np.column_stack([u, np.zeros(len(u))]))
        n = x[:, :2] / x[:, 2:3]
        ea, eb = m2c.apply([[*a * spec.size_mm, 0.0], [*b * spec.size_mm, 0.0]])
        d = eb[:2] / eb[2] - ea[:2] / ea[2]
        nrm = np.array([d[1], -d[0]]) / np.linalg.norm(d)
        pts.append(n + rng.normal(0.0, sigma_px / cam.focal_px, (len(n), 1)) * nrm)
        run += [k] * len(n)
    q = m2c.apply(np.column_stack([np.array([[-0.5, 0.5], [0.5, 0.5], [0.5, -0.5], [-0.5, -0.5]])
                                   * spec.size_mm, np.zeros(4)]))
    corners_n = q[:, :2] / q[:, 2:3]
    edges = MarkerEdges(np.vstack(pts), np.array(run), np.ones(len(run)), runs)
    return MarkerDetection(spec.dictionary, spec.id, cam.distort_normalized(corners_n),
                           corners_n, edges)


def test_pose_fit_is_exact_and_its_covariance_matches_the_scatter(workspace):
    """Synthetic edge points on the true pattern lines: exact fit, and calibrated covariance."""
    cam, cmm2camera, _ = workspace
    spec = MarkerSpec(DICT, 11, 40.0, RigidTransform.from_euler_xyz_deg((0, 0, 30), (5, 0, 8)))
    truth = RigidTransform.from_euler_xyz_deg((9.0, -7.0, 65.0), (350.0, 300.0, 50.0))
    rng = np.random.default_rng(5)
    exact = object_pose(_synthetic_edges(spec, truth, cmm2camera, cam, rng, 0.0), spec, cam,
                        cmm2camera, RigidTransform.identity())
    assert pose_deviation(exact.object2cmm, truth)[0] < 1e-6
    assert exact.rms_px < 1e-6
    sigma = 0.05
    ests = [object_pose(_synthetic_edges(spec, truth, cmm2camera, cam, rng, sigma), spec, cam,
                        cmm2camera, RigidTransform.identity()) for _ in range(150)]
    p = np.array([e.object2cmm.translation for e in ests])
    observed = np.cov(p.T)
    predicted = np.mean([e.covariance[:3, :3] for e in ests], axis=0)
    ray = truth.translation - cmm2camera.inverse().translation
    ray /= np.linalg.norm(ray)
    ratio = np.sqrt((ray @ observed @ ray) / (ray @ predicted @ ray))
    assert 0.8 < ratio < 1.2, ratio
    assert np.mean([e.sigma_px for e in ests]) == pytest.approx(sigma, rel=0.1)
    # a table-resting fit has no z, roll or pitch uncertainty
    table = MarkerSpec(DICT, 11, 40.0, spec.marker2object, rests_on_table=True)
    flat = RigidTransform.from_euler_xyz_deg((0.0, 0.0, 65.0), (350.0, 300.0, 8.0))
    est = object_pose(_synthetic_edges(table, flat, cmm2camera, cam, rng, sigma), table, cam,
                      cmm2camera, flat)
    assert est.dof == 3
    assert np.all(est.covariance[2] == 0) and np.all(est.covariance[:, 3:5] == 0)
    assert est.covariance[0, 0] > 0 and est.covariance[5, 5] > 0


def test_object_pose_from_corners_alone(workspace):
    """Without pattern edges (refinement failed) the corners alone still give the pose."""
    cam, cmm2camera, _ = workspace
    spec = MarkerSpec(DICT, 11, 40.0)
    truth = RigidTransform.from_euler_xyz_deg((4.0, 2.0, -30.0), (250.0, 200.0, 30.0))
    full = _synthetic_edges(spec, truth, cmm2camera, cam, np.random.default_rng(0), 0.0)
    bare = MarkerDetection(DICT, 11, full.corners_px, full.normalized)
    est = object_pose(bare, spec, cam, cmm2camera, RigidTransform.identity())
    assert est.points == 8
    assert pose_deviation(est.object2cmm, truth)[0] < 1e-6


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
    assert flt.reported is not None
    assert pose_deviation(flt.reported, drift)[0] < 0.02


def test_table_marker_near_the_top_edge_foreshortened_and_axis_aligned(workspace):
    """Far, foreshortened markers near the image's top edge (the demo's sticker: ~50 x 37 px,
    cells ~4.6 px tall), nearly aligned with the pixel rows: (x, y, yaw) within 0.05 mm and
    0.02 deg.  The profile windows there are only ~2 px each side of an edge, whose ends
    are still in the blurred transition; the levels come from the cell centres instead.
    Rendered with 16 x 16 rays per edge pixel: the default ordered 4 x 4 grid puts an
    edge within a degree of a pixel axis up to 1/8 px off along its whole length, an
    error of the frame itself (0.1-0.2 mm here, whatever measures it)."""
    cam, cmm2camera, _ = workspace
    fine = WorkspaceRenderer(cam, cmm2camera, supersample=16)
    m2o = RigidTransform.from_euler_xyz_deg((0, 0, 0), (-90.0, 80.0, 0.0))
    at = {7: ((0, 0, 0.3), (264.0, 576.0, 0.0)), 11: ((0, 0, 1.5), (150.0, 590.0, 0.0))}
    truths = {i: RigidTransform.from_euler_xyz_deg(*a) @ m2o.inverse() for i, a in at.items()}
    decals = [MarkerDecal(DICT, i, 40.0, t @ m2o) for i, t in truths.items()]
    image = fine.render([], decals, rng=np.random.default_rng(4)).image
    found = refine_many(image, MarkerDetector([DICT]).detect(image), cam)
    assert sorted(d.marker_id for d in found) == [7, 11]
    for d in found:
        c = d.corners_px
        assert c[:, 1].max() < 190 and np.ptp(c[:, 1]) < 0.8 * np.ptp(c[:, 0])  # top, squashed
        truth = truths[d.marker_id]
        nominal = RigidTransform.from_euler_xyz_deg((0, 0, 0), truth.translation + (-6.0, 4.0, 0.0))
        spec = MarkerSpec(DICT, d.marker_id, 40.0, m2o, rests_on_table=True)
        est = object_pose(d, spec, cam, cmm2camera, nominal)
        d_mm, d_deg = pose_deviation(est.object2cmm, truth)
        assert d_mm < 0.05, (d.marker_id, d_mm)
        assert d_deg < 0.02, (d.marker_id, d_deg)
