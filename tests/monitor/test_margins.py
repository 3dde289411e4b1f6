"""Margins as grown solids: a sphere of radius R with margin m judges like a sphere R + m."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cmmvision.collision.engine import Engine
from cmmvision.collision.scene import scene_from_dict
from cmmvision.collision.world import World
from cmmvision.ippdme.program import parse_program
from cmmvision.monitor import margins
from cmmvision.monitor.pathcheck import check_program
from cmmvision.monitor.policy import move_status


def _scene(radius_mm: float):
    return scene_from_dict({
        "units": "mm", "safety": {"clearance_mm": 5.0, "stop_mm": 0.5},
        "object": [
            {"name": "ball", "sphere_mm": radius_mm, "translation_mm": [300.0, 300.0, 50.0]},
            {"name": "block", "box_mm": [40.0, 40.0, 40.0],
             "translation_mm": [100.0, 100.0, 20.0]}]}, file=Path("scene.toml"))


def _world(radius_mm: float, margin_mm: float = 0.0) -> World:
    world = World.from_scene(_scene(radius_mm))
    if margin_mm:
        world.set_margin("ball", margin_mm)
    return world


MOVES = [  # tip moves past, towards and through the ball (its centre at z 50, r 20)
    ([240.0, 325.0, 50.0], [360.0, 325.0, 50.0]),   # 25 mm off the centre line: 3 mm gap
    ([240.0, 323.5, 50.0], [360.0, 323.5, 50.0]),   # 1.5 mm gap
    ([240.0, 300.0, 50.0], [360.0, 300.0, 50.0]),   # straight through
    ([300.0, 400.0, 50.0], [300.0, 330.0, 50.0]),   # head on, stops 8 mm short
]


@pytest.mark.parametrize("m", [0.7, 2.5])
@pytest.mark.parametrize("move", MOVES)
def test_margin_move_equals_the_grown_sphere(move, m):
    grown = Engine(_world(20.0 + m))
    inflated = Engine(_world(20.0, m))
    a, b = (np.array(p) for p in move)
    want = grown.check_move(a, b)
    got = margins.check_move(inflated, a, b)
    assert move_status(got.check, inflated.safety) == move_status(want, grown.safety)
    assert got.check.min_clearance_mm == pytest.approx(want.min_clearance_mm, abs=1e-4)
    if move_status(want, grown.safety) == "collision":
        assert got.check.contact is not None and want.contact is not None
        assert got.check.contact.object == want.contact.object == "ball"
        assert got.check.contact.fraction == pytest.approx(want.contact.fraction, abs=1e-5)
        np.testing.assert_allclose(got.check.contact.point_mm, want.contact.point_mm, atol=0.05)
        assert got.margin_mm == m
    else:
        assert got.check.closest is not None and want.closest is not None
        assert got.check.closest.object == want.closest.object


def test_margin_clearance_and_check_path_row_report_it():
    world = _world(20.0, 1.5)
    engine = Engine(world)
    c = engine.clearance([300.0, 300.0, 75.0], within_mm=5.0 + 1.5)
    got, m = margins.inflate_clearance(c, world.margins)
    assert m == 1.5
    assert got.min_clearance_mm == pytest.approx(c.min_clearance_mm - 1.5, abs=1e-9)
    assert got.closest is not None and got.closest.object == "ball"
    # the same program: without a margin a warning, with it a refused move naming it
    prog = parse_program("GoTo(X(360), Y(324.9), Z(50))\n")  # 2.9 mm from the ball
    plain = check_program(Engine(_world(20.0)), prog, [240.0, 324.9, 50.0])
    row = plain.moves[0].to_json()
    assert row["status"] == "warn" and "margin_mm" not in row
    report = check_program(Engine(_world(20.0, 2.6)), prog, [240.0, 324.9, 50.0])
    row = report.moves[0].to_json()
    assert row["status"] == "collision" and row["margin_mm"] == 2.6
    assert row["contact"]["object"] == "ball"
    assert row["min_clearance_mm"] == pytest.approx(2.9 - 2.6, abs=1e-3)


def test_world_margin_rejects_bad_values_and_forgets_removed_objects():
    world = _world(20.0)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="margin_mm"):
            world.set_margin("ball", bad)
    with pytest.raises(KeyError):
        world.set_margin("nothing", 1.0)
    assert world.set_margin("ball", 1.0) and not world.set_margin("ball", 1.0)
    v = world.margin_version
    world.remove("ball")
    assert world.margins == {} and world.margin_version == v + 1


@pytest.fixture(scope="module")
def two_calibrations(tmp_path_factory):
    """A good and a worse calibration of the same geometry (simulated, through the file):
    the paper preset from 12 images, the noisy preset from 6."""
    from cmmvision.calibration.pipeline import calibrate_session
    from cmmvision.calibration.result import load_calibration, write_calibration
    from cmmvision.calibration.session import load_session
    from cmmvision.sim.sessions import simulate_session

    out = {}
    for preset, groups in (("paper", 2), ("noisy", 1)):
        folder = tmp_path_factory.mktemp("cal") / preset
        simulate_session(preset, folder, seed=3, groups=groups, positions=6)
        cal, _ = calibrate_session(load_session(folder))
        assert cal, preset
        out[preset] = load_calibration(write_calibration(cal, folder / "calibration.json"))
    return out


def _cube_world_and_report(cal, rests: bool):
    from cmmvision.tracking.tracker import FrameReport, ObjectObservation

    centre = np.mean([o.cmm_mm for o in cal.usable], axis=0)
    scene = scene_from_dict({"units": "mm", "object": [
        {"name": "cube", "box_mm": [100.0, 100.0, 100.0],
         "translation_mm": [float(v) for v in centre],
         "marker": {"dictionary": "DICT_APRILTAG_36h11", "id": 3, "size_mm": 40.0,
                    "translation_mm": [0.0, 0.0, 50.0], "rests_on_table": rests}}]},
        file=Path("scene.toml"))
    world = World.from_scene(scene)
    pose = world.get("cube").pose
    obs = ObjectObservation("cube", True, pose, pose, 0.0, 0.0, True, 3,
                            covariance=np.diag([1e-6] * 3 + [1e-10] * 3))
    return world, FrameReport(0, (obs,), (), ())


@pytest.mark.parametrize("rests", [False, True])
def test_a_worse_calibration_gives_a_larger_margin(two_calibrations, rests):
    got = {}
    for name, cal in two_calibrations.items():
        assert cal.covariance is not None  # read back from calibration.json
        world, report = _cube_world_and_report(cal, rests)
        book = margins.MarginBook(3.0, cal.cmm2camera, cal.covariance)
        assert book.update(report, world) == {"cube": world.margin_mm("cube")}
        got[name] = world.margin_mm("cube")
        # k = 0: no margin; an exact calibration: the marker fit's 1 um (x3) and a
        # rotation of 10 urad times the lever arm
        w0, r0 = _cube_world_and_report(cal, rests)
        margins.MarginBook(0.0, cal.cmm2camera, cal.covariance).update(r0, w0)
        assert w0.margins == {}
        w1, r1 = _cube_world_and_report(cal, rests)
        margins.MarginBook(3.0, cal.cmm2camera, None).update(r1, w1)
        assert 0.003 <= w1.margin_mm("cube") < got[name]
    assert got["noisy"] > 10.0 * got["paper"] > 0.0


class _OneReport:
    """A tracker that sees the ball where the scene has it, with a calibration covariance."""

    max_deviation_mm = 2.0

    def __init__(self, world: World, covariance: np.ndarray) -> None:
        from cmmvision.frames import RigidTransform

        self.cmm2camera = RigidTransform(np.diag([1.0, -1.0, -1.0]),
                                         np.array([-300.0, 300.0, 1000.0]))
        self.covariance = covariance
        self.pose = world.get("ball").pose

    def process(self, frame, machine_pivot_mm=None, extra_meshes_cmm=()):
        from cmmvision.tracking.tracker import FrameReport, ObjectObservation

        obs = ObjectObservation("ball", True, self.pose, self.pose, 0.0, 0.0, True, 1,
                                covariance=np.diag([1e-6] * 3 + [1e-10] * 3))
        return FrameReport(0, (obs,), (), ())


def test_monitor_reports_the_margin_it_judged_with():
    from cmmvision.monitor.loop import Monitor

    scene = _scene(20.0)
    world = World.from_scene(scene)
    scene_k = world.safety.uncertainty_k
    tracker = _OneReport(world, np.diag([1e-8, 1e-8, 1e-8, 0.2, 0.2, 0.4]) ** 1)
    m = Monitor(scene, world, Engine(world), tracker, clock=lambda: 0.0)
    tip = (300.0, 326.0, 50.0)  # 4 mm from the ball: clear of stop_mm, a warning
    before = m.on_position(tip, 0.0)
    assert before.verdict.status == "warn" and before.margin_mm == 0.0
    assert "margin_mm" not in before.to_json()
    m.on_frame(np.zeros((4, 4), np.uint8), 0.01)
    margin = world.margin_mm("ball")
    assert scene_k == 3.0 and 0.5 < margin < 4.0
    r = m.last_position
    assert r is not None and r.margin_mm == margin
    assert r.verdict.clearance_mm == pytest.approx(4.0 - margin, abs=1e-6)
    assert f"uncertainty margin {margin:.3f} mm of ball included" in r.verdict.reason
    assert r.to_json()["margin_mm"] == round(margin, 4)
    assert any(text.startswith(f"uncertainty margin of ball: {margin:.3f} mm (k = 3)")
               for _, _, text in m.events)


def test_guard_refuses_within_the_margin_and_says_so(tmp_path):
    import json

    from .test_guard import PROBE, _session, _setup, cube_world, exchange, run

    r = PROBE.tip_radius_mm
    z = 100.0 + r + 1.2  # the tip passes 1.2 mm over the cube's top

    async def main() -> None:
        world = cube_world(tmp_path)
        guard, fake, client, _ = await _setup(tmp_path, world=world)
        await _session(client)
        fake.position = (120.0, 200.0, z)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        got = await exchange(client, f"00003 GoTo(X(280), Y(200), Z({z}))")
        assert got[-1] == "00003 %" and "Error" not in got[1]  # a warning: passed
        world.set_margin("cube", 0.9)  # a camera placed the cube: 0.3 mm from the grown one
        got = await exchange(client, f"00004 GoTo(X(120), Y(200), Z({z}))")
        assert "Predicted collision: tip would hit cube" in got[1]
        assert "uncertainty margin 0.900 mm of cube included" in got[1]
        rec = [json.loads(x) for x in (tmp_path / "decisions.jsonl").read_text().splitlines()]
        assert rec[-2]["status"] == "warn" and "margin" not in rec[-2]["reason"]
        assert rec[-1]["status"] == "collision"
        assert rec[-1]["min_clearance_mm"] == pytest.approx(0.3, abs=1e-3)
        assert "uncertainty margin 0.900 mm of cube included" in rec[-1]["reason"]
    run(main)
