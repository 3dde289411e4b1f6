"""The public API: only names importable from ``cmmvision`` are used here."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

import cmmvision as cv

ROOT = Path(__file__).resolve().parents[1]


def test_api_import_is_light_and_every_public_name_resolves():
    code = ("import sys, cmmvision\n"
            "heavy = [m for m in ('numpy', 'cv2', 'fcl', 'open3d', 'rerun', 'trimesh',\n"
            "                     'scipy', 'click', 'tqdm') if m in sys.modules]\n"
            "print(len(heavy), heavy)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "0 []"
    for name in cv.__all__:
        assert getattr(cv, name) is not None, name
    assert set(cv.__all__) <= set(dir(cv))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        cv.nope  # noqa: B018


def test_api_py_typed_ships_with_the_package():
    assert (Path(cv.__file__).parent / "py.typed").is_file()


@pytest.fixture(scope="module")
def small_session(tmp_path_factory) -> Path:
    return cv.simulate_session(tmp_path_factory.mktemp("api") / "s", "paper", seed=3, groups=1,
                               positions=8)


def test_api_calibrates_and_checks_a_small_simulated_session(small_session, tmp_path):
    session = cv.load_session(small_session)
    assert isinstance(session, cv.Session)
    out = tmp_path / "calibration.json"
    cal = cv.calibrate(session, out=out)
    assert isinstance(cal, cv.Calibration)
    truth = json.loads((small_session / "truth.json").read_text())
    true_t = np.asarray(truth["cmm_to_camera"]["translation_mm"])
    assert np.linalg.norm(cal.cmm2camera.translation - true_t) < 0.5
    assert cal.reprojection_rms_px < 0.1 and len(cal.usable) >= 6
    again = cv.load_calibration(out)
    np.testing.assert_allclose(again.cmm2camera.translation, cal.cmm2camera.translation,
                               atol=1e-9)
    report = cv.check_calibration(small_session, out, max_pose_change_mm=0.5)
    assert isinstance(report, cv.CheckReport)
    assert report.passed and report.verdict.startswith("PASS")
    moved = cv.Calibration(**{**cal.__dict__, "cmm2camera": cv.RigidTransform(
        cal.cmm2camera.rotation, cal.cmm2camera.translation + np.array([2.0, 0.0, 0.0]))})
    bad = cv.check_calibration(session, moved, limits=cv.CheckLimits(max_pose_change_mm=0.5))
    assert not bad.passed and any("pose change" in f for f in bad.failures)


def test_api_calibrate_rejects_bad_arguments(small_session):
    with pytest.raises(ValueError, match="processes must be a positive int"):
        cv.calibrate(small_session, processes=0)
    with pytest.raises(cv.InputError, match="nowhere"):
        cv.load_session(small_session.parent / "nowhere")


@pytest.fixture(scope="module")
def demo_engine() -> cv.Engine:
    return cv.make_engine(cv.load_scene(cv.data_path("collision", "demo", "scene.toml")))


def test_api_check_move_clear_and_collision(demo_engine):
    clear = cv.check_move(demo_engine, (350, 500, 200), (350, 500, 150))
    assert isinstance(clear, cv.PathMove)
    assert clear.status == "clear" and clear.min_clearance_mm == pytest.approx(73.0, abs=1e-3)
    assert clear.closest is not None and clear.closest.object == "bracket"
    hit = cv.check_move(demo_engine, (150, 300, 120), (150, 300, 60))  # onto the pin
    assert hit.status == "collision" and hit.min_clearance_mm == 0.0
    assert hit.contact is not None and hit.contact.object == "pin"
    scene = cv.load_scene(cv.data_path("collision", "demo"))  # a scene, not an engine
    assert cv.check_move(scene, (350, 500, 200), (350, 500, 150)).status == "clear"


@pytest.mark.parametrize("start,end,message", [
    ((0, 0), (0, 0, 0), "start_mm must be three finite numbers"),
    ((0, 0, float("nan")), (0, 0, 0), "start_mm"),
    ((0, 0, 300), (0, 0, 1e300), "end_mm"),
    ((0, 0, 300), "abc", "end_mm must be three numbers"),
])
def test_api_check_move_rejects_bad_points(demo_engine, start, end, message):
    with pytest.raises(ValueError, match=message):
        cv.check_move(demo_engine, start, end)


def test_api_check_program_matches_the_expected_verdicts(demo_engine):
    demo = cv.data_path("collision", "demo")
    report = cv.check_program(demo_engine, demo / "inspection.prg", (350, 500, 200))
    assert isinstance(report, cv.PathReport)
    want = [json.loads(x) for x in (demo / "expected.jsonl").read_text().splitlines()]
    assert [m.status for m in report.moves] == [w["status"] for w in want[:-1]]
    assert report.summary() == want[-1] and report.exit_code == 1


def test_api_connect_to_a_virtual_cmm_and_move():
    from cmmvision.ippdme.server import IppServer
    from cmmvision.ippdme.transport import server_address
    from cmmvision.virtualcmm import VirtualCMM

    scene = cv.load_scene(cv.data_path("collision", "demo", "scene.toml"))
    ready, stop = threading.Event(), threading.Event()
    ports: list[int] = []

    async def serve() -> None:
        tcp = await IppServer(VirtualCMM(scene, speed_factor=500.0)).serve_tcp("127.0.0.1", 0)
        ports.append(server_address(tcp)[1])
        ready.set()
        async with tcp:
            while not stop.is_set():
                await asyncio.sleep(0.02)

    th = threading.Thread(target=lambda: asyncio.run(serve()), daemon=True)
    th.start()
    assert ready.wait(60)
    port = ports[0]
    try:
        cmm = cv.connect("127.0.0.1", port, timeout_s=30)
        assert isinstance(cmm, cv.SyncClient)
        try:
            cmm.start_session()
            cmm.home()
            cmm.goto(x=350.0, y=500.0, z=250.0)
            pos = cmm.get_position()
            cmm.end_session()
        finally:
            cmm.close()
        assert pos == pytest.approx((350.0, 500.0, 250.0), abs=1e-3)
    finally:
        stop.set()
        th.join(30)
    with pytest.raises(OSError):  # nothing listens there any more
        cv.connect("127.0.0.1", port, timeout_s=5)
