"""Braking envelope and position verdicts: distances, direction, probing, engine failure."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cmmvision.collision.engine import Engine
from cmmvision.collision.world import World
from cmmvision.exceptions import CollisionError
from cmmvision.ippdme.simulator import Trapezoid
from cmmvision.monitor.loop import Monitor, MonitorConfig
from cmmvision.monitor.policy import BrakingModel, Watchdogs, braking_distance_mm

from .monitor_cells import block_scene, straight


def test_braking_distance_formula_and_validation():
    assert braking_distance_mm(100.0, 500.0) == pytest.approx(10.0)
    assert braking_distance_mm(-100.0, 500.0, 0.05) == pytest.approx(15.0)
    assert BrakingModel(1000.0, 0.0).distance_mm(200.0) == pytest.approx(20.0)
    with pytest.raises(ValueError, match="decel_mm_s2"):
        braking_distance_mm(100.0, 0.0)
    with pytest.raises(ValueError, match="reaction_s"):
        BrakingModel(500.0, -0.1)


@pytest.mark.parametrize("speed, accel", [(100.0, 500.0), (250.0, 1200.0), (40.0, 300.0)])
def test_braking_distance_matches_the_virtual_cmm_deceleration(speed, accel):
    # the simulator's trapezoid covers exactly v^2 / 2a from the start of its ramp down
    prof = Trapezoid(400.0, speed, accel)
    t_brake = prof.duration_s - prof.ramp_s
    covered = prof.length_mm - prof.distance_at(t_brake)
    assert braking_distance_mm(speed, accel) == pytest.approx(covered, rel=1e-9)


def _monitor(**cfg):
    scene = block_scene()
    world = World.from_scene(scene)
    config = MonitorConfig(braking=BrakingModel(500.0, 0.05), **cfg)
    return Monitor(scene, world, Engine(world), config=config)


def _run(monitor, samples):
    out = None
    for t, p in samples:
        out = monitor.on_position(p, t)
    return out


@pytest.mark.parametrize("speed, status", [(100.0, "stop"), (80.0, "warn"), (50.0, "clear")])
def test_envelope_decides_at_the_same_clearance_by_speed(speed, status):
    # tip 12 mm above the block top (tip radius 2: surface gap 12 - 2 = 10 mm)
    m = _monitor()
    start = np.array([300.0, 250.0, 62.0 + 5 * speed / 200.0 + 2.0])
    r = _run(m, straight(start, (0.0, 0.0, -speed), 6))
    gap = r.tip_mm[2] - 2.0 - 50.0
    assert r.verdict.clearance_mm == pytest.approx(gap, abs=1e-6)
    d = 0.05 * speed + speed ** 2 / 1000.0
    assert r.verdict.braking_mm == pytest.approx(d, rel=1e-9)
    assert r.verdict.speed_mm_s == pytest.approx(speed, rel=1e-9)
    assert r.status == status
    if status == "stop":
        assert r.verdict.probe_part == "tip" and r.verdict.object == "block"
        assert "cannot stop in time" in r.verdict.reason and "block" in r.verdict.reason
    if status == "warn":
        assert r.verdict.envelope_clearance_mm == pytest.approx(gap - d, abs=1e-3)
        assert "braking distance" in r.verdict.reason


def test_moving_away_at_the_same_place_is_clear():
    m = _monitor()
    start = np.array([300.0, 250.0, 62.0])
    down = _run(m, straight(start, (0.0, 0.0, -100.0), 6))
    assert down.status == "stop"
    m2 = _monitor()
    up = _run(m2, straight(start - [0, 0, 5.0], (0.0, 0.0, 100.0), 6))
    assert up.verdict.clearance_mm == pytest.approx(down.verdict.clearance_mm, abs=1e-6)
    assert up.status == "clear"


def test_standing_machine_has_no_envelope():
    m = _monitor()
    r = _run(m, [(k * 0.005, np.array([300.0, 250.0, 55.0])) for k in range(4)])
    assert r.verdict.braking_mm == 0.0 and r.verdict.speed_mm_s == 0.0
    assert r.status == "warn"  # 3 mm from the top: within clearance_mm 5
    assert "tip 3.00 mm from block now" in r.verdict.reason


def test_probing_tip_touch_is_a_warning_but_the_stylus_is_not_allowed():
    m = _monitor(probing_speed_mm_s=10.0)
    # tip touching the top face at 5 mm/s: PtMeas
    r = _run(m, straight((300.0, 250.0, 52.1), (0.0, 0.0, -5.0), 6))
    assert r.verdict.clearance_mm == 0.0
    assert r.status == "warn" and r.verdict.reason.startswith("probing: tip touching block")
    # the same speed sideways into the block's wall with the stylus: stop
    m2 = _monitor(probing_speed_mm_s=10.0)
    r2 = _run(m2, straight((248.0, 250.0, 40.0), (5.0, 0.0, 0.0), 6))
    assert r2.status == "stop" and r2.verdict.probe_part in ("stylus", "tip")
    assert r2.verdict.probe_part == "stylus" or "stylus" in r2.verdict.reason
    # and faster than probing speed, a tip touch is a stop
    m3 = _monitor(probing_speed_mm_s=10.0)
    r3 = _run(m3, straight((300.0, 250.0, 52.4), (0.0, 0.0, -50.0), 6))
    assert r3.status == "stop"


def test_velocity_is_estimated_over_the_window_and_reset_after_a_gap():
    m = _monitor(velocity_window_s=0.02)
    r = _run(m, straight((100.0, 100.0, 200.0), (120.0, -50.0, 0.0), 10))
    assert np.allclose(r.velocity_mm_s, [120.0, -50.0, 0.0], atol=1e-6)
    later = m.on_position((120.0, 100.0, 200.0), r.t_s + 1.0)  # after a gap: no speed
    assert later.verdict.speed_mm_s == 0.0


class _BrokenEngine(Engine):
    def clearance(self, *a, **k):  # noqa: D102
        raise CollisionError("fcl said no")


def test_engine_failure_is_a_stop():
    scene = block_scene()
    world = World.from_scene(scene)
    m = Monitor(scene, world, _BrokenEngine(world))
    r = m.on_position((0.0, 0.0, 300.0), 0.0)
    assert r.status == "stop" and "collision check failed: fcl said no" in r.verdict.reason


def test_watchdog_reasons():
    w = Watchdogs(frame_timeout_s=0.5, position_timeout_s=0.2)
    assert w.check(1.0, None, None) == "no camera frame yet; no CMM position yet"
    assert w.check(1.0, 0.9, 0.9) is None
    assert w.check(1.0, 0.4, 0.9) == "no camera frame for 0.60 s (limit 0.5 s)"
    assert w.check(1.0, 0.9, 0.7) == "no CMM position for 0.30 s (limit 0.2 s)"
    with pytest.raises(ValueError, match="frame_timeout_s"):
        Watchdogs(frame_timeout_s=0.0)
    assert math.isclose(Watchdogs().frame_timeout_s, 0.5)
