"""``cmmvision.track_image``: the public API's one-image tracking."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import cmmvision as cv

from .conftest import make_scene, render_scene


def test_api_track_image_finds_the_fixture_and_an_intruder(workspace, empty_table, tmp_path):
    import trimesh

    from cmmvision.calibration.result import Calibration
    from cmmvision.sim.workspace import Body

    cam, cmm2camera, renderer = workspace
    scene = make_scene()
    cal = Calibration(cmm2camera, cam, "paper", 0.5, 0.1)
    nominal = render_scene(renderer, scene, seed=11)
    report = cv.track_image(scene, cal, nominal, reference=empty_table)
    assert isinstance(report, cv.FrameReport)
    plate = next(o for o in report.objects if o.name == "fixture-plate")
    assert plate.detected and plate.deviation_mm is not None and plate.deviation_mm < 0.5
    assert report.seen_unknown == ()
    box = Body("intruder", trimesh.creation.box((40.0, 40.0, 60.0)),
               cv.RigidTransform.from_euler_xyz_deg((0, 0, 0), (340.0, 170.0, 30.0)))
    path = tmp_path / "intruder.png"
    cv2.imwrite(str(path), render_scene(renderer, scene, extra=[box], seed=12))
    seen = cv.track_image(scene, cal, path, reference=empty_table)
    assert len(seen.seen_unknown) == 1
    lo, hi = seen.seen_unknown[0].aabb_mm
    assert np.all(lo <= [340.0, 170.0, 60.0]) and np.all(hi >= [340.0, 170.0, 0.0])


def test_api_track_image_rejects_a_wrong_size(workspace):
    from cmmvision.calibration.result import Calibration

    cam, cmm2camera, _ = workspace
    cal = Calibration(cmm2camera, cam, "paper", 0.5, 0.1)
    with pytest.raises(cv.InputError, match=r"image: image is 10x20 \(expected "):
        cv.track_image(make_scene(), cal, np.zeros((20, 10), np.uint8))
