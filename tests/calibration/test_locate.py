"""Finding the sphere by the session's geometry: locate.choose, and the real photographs."""

from __future__ import annotations

import csv
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from cmmvision.calibration.detect import SphereCandidate
from cmmvision.calibration.locate import Prediction, choose, match, predict
from cmmvision.calibration.pipeline import calibrate_measurements, measure_session
from cmmvision.calibration.registration import register
from cmmvision.calibration.session import load_session
from cmmvision.frames import RigidTransform
from cmmvision.resources import checkout_root
from cmmvision.sim.sessions import load_preset


def _cand(u: float, v: float, r: float, score: float) -> SphereCandidate:
    return SphereCandidate(np.array([u, v]), np.array([r, r]), 0.0, r,
                           (int(u - r), int(v - r), int(u + r), int(v + r)), score, score)


def _truth_rows(n: int, rng: np.random.Generator):
    p = load_preset("paper")
    lo, hi = p.volume_min_mm, p.volume_max_mm
    cmm = lo + (hi - lo) * rng.uniform(0.2, 0.8, size=(n, 3))
    preds = predict(p.cmm2camera, cmm, p.camera, p.diameter_mm)
    return p, cmm, preds


def test_choose_rejects_better_scoring_clutter_by_geometry(rng):
    p, cmm, preds = _truth_rows(10, rng)
    cands = []
    for k, pr in enumerate(preds):
        assert pr is not None
        u, v = pr.center_px + rng.normal(scale=1.0, size=2)
        true = _cand(u, v, pr.radius_px * 1.04, 0.4)
        clutter = [_cand(*rng.uniform([50, 50], [1200, 950]), rng.uniform(15, 150), 0.9)
                   for _ in range(2)]
        # clutter first (better scores) in every row; row 3 has no true candidate at all
        cands.append(clutter if k == 3 else [*clutter, true])
    got = choose(cands, cmm, p.camera, p.diameter_mm)
    assert got.pose is not None and got.support == 9
    for k in range(10):
        if k == 3:
            assert got.index[k] is None
        else:
            assert got.index[k] == 2
        pr = got.predictions[k]
        assert pr is not None and np.linalg.norm(pr.center_px - preds[k].center_px) < 3.0
    # the rough pose is close to the true one (PnP on the candidates' centres)
    d = got.pose.apply(cmm) - p.cmm2camera.apply(cmm)
    assert float(np.max(np.linalg.norm(d, axis=1))) < 5.0


def test_choose_without_enough_agreement_keeps_best_candidates(rng):
    p, cmm, preds = _truth_rows(6, rng)
    cands = [[_cand(*rng.uniform([50, 50], [1200, 950]), rng.uniform(15, 150), 0.5)]
             for _ in range(6)]
    got = choose(cands, cmm, p.camera, p.diameter_mm)
    assert got.pose is None and got.index == [0] * 6
    assert got.predictions == [None] * 6


def test_match_and_prediction_tolerances():
    pred = Prediction(np.array([500.0, 400.0]), 100.0, 20.0)
    assert match([_cand(515.0, 400.0, 110.0, 0.1)], pred) == 0
    assert match([_cand(525.0, 400.0, 100.0, 0.9)], pred) is None  # centre beyond 20 px
    assert match([_cand(500.0, 400.0, 125.0, 0.9)], pred) is None  # radius beyond 20 %
    assert pred.inside(1280, 1024) and not Prediction(np.array([50.0, 400.0]), 60.0,
                                                      12.0).inside(1280, 1024)
    behind = predict(RigidTransform(np.eye(3), np.zeros(3)), np.array([[0.0, 0.0, -500.0]]),
                     load_preset("paper").camera, 25.0)
    assert behind == [None]


# ------------------------------------------------------------- the real photographs
def _real_session() -> Path | None:
    env = os.environ.get("CMMVISION_REAL_SESSION")
    repo = checkout_root()
    beside = None if repo is None else repo.parent / "shared" / "real" / "spherecalib-va"
    for cand in (env, beside):
        if cand and (Path(cand) / "session.toml").is_file():
            return Path(cand)
    return None


REAL = _real_session()
real_only = pytest.mark.skipif(
    REAL is None, reason="real session not found (set CMMVISION_REAL_SESSION, or put it at "
                         "../shared/real/spherecalib-va beside the checkout)")

#: The ball's centre image in each photograph, checked by eye on the edge overlay
#: (the other candidates of these images lie 100 px or more away, or differ in size).
HAND_CHECKED = {"S1": (540, 508), "S2": (399, 550), "S3": (971, 584), "S4": (808, 606),
                "S5": (994, 587), "S6": (612, 555), "S7": (646, 481), "S8": (918, 491)}


@pytest.fixture(scope="module")
def real_measured():
    assert REAL is not None
    sess = load_session(REAL)
    return sess, measure_session(sess)


@real_only
def test_real_session_finds_the_ball_in_all_eight(real_measured):
    sess, meas = real_measured
    assert len(meas) == 8 and all(m.ok for m in meas), [m.error for m in meas]
    for row, m in zip(sess.rows, meas):
        want = np.array(HAND_CHECKED[Path(row.name).stem[:2]], dtype=float)
        assert m.center is not None
        assert np.linalg.norm(m.center.center_px - want) < 12.0, row.name
        assert 180.0 < min(m.center.ellipse_px.a, m.center.ellipse_px.b) < 280.0
        assert m.found_by == "detected"
        assert m.edge_model["edge"] in ("model", "gaussian (edge model did not fit)")
        assert m.edge_model["saturated_fraction"] >= 0.0
        assert 500 < len(m.edges_px) < 1400


@real_only
def test_real_session_reprojection_within_the_lidar_floor(real_measured):
    sess, meas = real_measured
    cal = calibrate_measurements(sess, meas)
    # All eight carry the fit: S5 (its LiDAR fit about 8 mm off, shared/real/README) is
    # 3.2 sigma from the other seven's fit, a tail of 0.035 under F(2, 8): not an outlier
    # eight rows can show (registration's confirmation step); the old median-scale rule
    # dropped it.  2.28 px measured with all eight (README: 2.2 px, seeded).
    assert cal.outliers == [] and cal.reprojection_rms_px <= 2.3
    keep = [i for i, r in enumerate(sess.rows) if "S5" not in r.name]
    reg = register(sess.cmm_mm[keep], np.array([meas[i].center.center_px for i in keep]),
                   sess.camera)
    # 1.61 px over the seven (README: 1.4 px, seeded); the old registration's <= 1.4 came
    # from dropping one more good row of the seven as an "outlier" (2.3 px residual)
    assert reg.outliers == () and reg.rms_px <= 1.65
    obs = cal.to_json()["observations"]
    assert all(o["found_by"] == "detected" and "edge" in o["edge_model"] for o in obs)


@real_only
def test_real_session_seed_columns_point_at_the_ball(tmp_path):
    assert REAL is not None
    folder = tmp_path / "s"
    shutil.copytree(REAL, folder)
    src = (folder / "spheres.csv").read_text().splitlines()
    out = [src[0] + ",seed_u_px,seed_v_px,seed_r_px"]
    for line in src[1:]:
        # S8's ball ranks third among its image's candidates: a person points at it,
        # roughly (20 px off, radius 10 % small); the others carry empty seed fields
        out.append(line + (",900,480,225" if "S8" in line else ",,,"))
    (folder / "spheres.csv").write_text("\n".join(out) + "\n")
    sess = load_session(folder)
    assert [r.seed_px is not None for r in sess.rows] == ["S8" in r.name for r in sess.rows]
    meas = measure_session(sess)
    by = {Path(r.name).stem[:2]: m for r, m in zip(sess.rows, meas)}
    assert by["S8"].found_by == "seed" and by["S8"].center is not None
    assert np.linalg.norm(by["S8"].center.center_px - np.array(HAND_CHECKED["S8"])) < 12.0
    assert all(m.ok for m in meas)


def test_seed_columns_must_come_together_and_be_numbers(tmp_path):
    from cmmvision.exceptions import InputError
    from cmmvision.sim.sessions import simulate_session

    folder = simulate_session("paper", tmp_path / "s", groups=1, positions=6)
    pts = folder / "spheres.csv"
    rows = list(csv.reader(pts.open()))
    pts.write_text("\n".join(",".join([*r, "seed_u_px" if i == 0 else "1"])
                             for i, r in enumerate(rows)) + "\n")
    with pytest.raises(InputError, match=r"line 1.*seed columns seed_u_px without"):
        load_session(folder)
    head = ",".join([*rows[0], "seed_u_px", "seed_v_px", "seed_r_px"])
    body = [",".join([*r, "10", "20", "-3" if i == 2 else "5"]) for i, r in enumerate(rows[1:])]
    pts.write_text("\n".join([head, *body]) + "\n")
    with pytest.raises(InputError, match=r"line 4.*seed_r_px is not a positive number"):
        load_session(folder)
