from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from cmmvision.calibration.pipeline import calibrate_session, measure_file
from cmmvision.calibration.registration import pose_error
from cmmvision.calibration.result import FailedCalibration
from cmmvision.calibration.session import load_session, load_truth
from cmmvision.sim.sessions import load_preset, simulate_session
from cmmvision.sim.spheres import SphereSpec, render_frame


@pytest.fixture(scope="module")
def small_session(tmp_path_factory):
    """A rendered paper-preset session: 2 groups x 6 positions, with truth."""
    folder = tmp_path_factory.mktemp("calgeo") / "paper"
    simulate_session("paper", folder, seed=3, groups=2, positions=6)
    return folder


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_pipeline_cone_beats_conventional_against_truth(small_session):
    sess = load_session(small_session)
    truth = load_truth(small_session)
    by = truth.by_image()
    cal, meas = calibrate_session(sess, "cone")
    cal_conv, _ = calibrate_session(sess, "conventional")
    err = [np.linalg.norm(o.center_px - by[o.image].center_px) for o in cal.observations]
    err_conv = [np.linalg.norm(o.center_px - by[o.image].center_px)
                for o in cal_conv.observations]
    assert max(err) < 0.15
    assert np.sqrt(np.mean(np.square(err))) < 0.3 * np.sqrt(np.mean(np.square(err_conv)))
    rot, tr = pose_error(cal.cmm2camera, truth.cmm2camera)
    assert rot < 1e-4 and tr < 0.05
    assert len(cal.groups) == 2 and cal.stability is not None
    assert cal.reprojection_mean_um is not None and cal.reprojection_mean_um < 1.0
    assert all(o.center_cam_mm is not None for o in cal.observations)


def test_pipeline_unusable_images_are_listed_and_the_rest_calibrated(small_session, tmp_path):
    folder = _copy(small_session, tmp_path / "s")
    sess = load_session(folder)
    rows = sess.rows
    rows[0].image.write_bytes(b"\x89PNG\r\n\x1a\n this is not a png")
    cam = sess.camera
    cv2.imwrite(str(rows[1].image), np.full((cam.height, cam.width), 10, np.uint8))
    preset = load_preset("paper")
    two = render_frame(cam, [SphereSpec((-60.0, 0.0, 400.0), 25.0),
                             SphereSpec((60.0, 0.0, 400.0), 25.0)], preset.render,
                       np.random.default_rng(0))
    cv2.imwrite(str(rows[2].image), two)
    cal, _ = calibrate_session(sess, "cone")
    errs = [o.error for o in cal.observations[:3]]
    assert all(o.center_px is None for o in cal.observations[:3])
    assert "corrupt" in errs[0]
    assert "no sphere" in errs[1] or "blank" in errs[1] or "contrast" in errs[1]
    # two spheres, neither where the CMM put this row's sphere: the session's rough
    # pose rejects both (a single-image detector could only call it ambiguous)
    assert "no sphere where the CMM point puts it" in errs[2]
    assert all(o.center_px is not None for o in cal.observations[3:])
    assert len(cal.usable) == len(rows) - 3


def test_pipeline_fewer_than_six_usable_is_a_failed_calibration(small_session, tmp_path):
    folder = _copy(small_session, tmp_path / "s")
    sess = load_session(folder)
    for r in sess.rows[:7]:
        r.image.write_bytes(b"garbage")
    cal, _ = calibrate_session(sess, "paper")
    assert isinstance(cal, FailedCalibration) and not cal
    assert cal.reason == (f"only 5 usable observations of {len(sess.rows)}; a calibration "
                          "needs at least 6")
    assert [o.error for o in cal.observations[:7]] == ["corrupt or unreadable image"] * 7
    assert all(o.error is None and o.center_px is not None for o in cal.observations[7:])
    assert cal.to_json()["status"] == "failed"


def test_pipeline_measure_file_reports_missing_and_wrong_size(small_session, tmp_path,
                                                             paper_camera):
    sess = load_session(small_session)
    m = measure_file(tmp_path / "nope.png", sess.camera, "cone", diameter_mm=25.0)
    assert not m.ok and "not found" in m.error
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((100, 120), np.uint8))
    m = measure_file(small, sess.camera, "cone", diameter_mm=25.0)
    assert not m.ok and "120x100" in m.error
