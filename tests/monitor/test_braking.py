"""Braking envelope and position verdicts: distances, direction, probing, engine failure."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cmmvision.collision.engine import Engine
from cmmvision.collision.world import World
from cmmvision.exceptions import CollisionError
from cmmvision.monitor.loop import Monitor, MonitorConfig
from cmmvision.monitor.policy import (
    BrakingModel,
    CommandedLegs,
    Watchdogs,
    braking_distance_mm,
    commanded_stop,
    stands_where_commanded,
)
from cmmvision.virtualcmm.legs import Trapezoid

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


# ------------------------------------------- the envelope cut at the commanded end


def _legs(*ends, touch=False, start=(300.0, 250.0, 300.0)):
    """One leg per end, each from ``start`` (default straight above the block)."""
    starts = [[end[0], end[1], start[2]] if start is None else list(start) for end in ends]
    return CommandedLegs(np.array(starts, dtype=float), np.array(ends, dtype=float),
                         (touch,) * len(ends))


def _fast_descent(commanded=None):
    """220 mm/s straight down onto the block's top (z = 50; tip radius 2): the tip's
    surface 40 mm above it at the last sample, braking distance 59.4 mm."""
    scene = block_scene()
    world = World.from_scene(scene)
    m = Monitor(scene, world, Engine(world),
                config=MonitorConfig(braking=BrakingModel(500.0, 0.05)), commanded=commanded)
    samples = straight((300.0, 250.0, 92.0 + 5 * 220.0 / 200.0), (0.0, 0.0, -220.0), 6)
    return _run(m, samples)


def test_fast_move_ending_20_mm_before_the_part_is_not_a_stop_when_its_end_is_known():
    # the commanded GoTo ends with the tip's surface 20 mm above the block
    r = _fast_descent(lambda: _legs([300.0, 250.0, 72.0]))
    assert r.verdict.clearance_mm == pytest.approx(40.0, abs=1e-6)
    assert r.verdict.braking_mm == pytest.approx(0.05 * 220 + 220 ** 2 / 1000.0)
    assert r.status == "clear"
    assert r.verdict.envelope_mm == pytest.approx(20.0, abs=1e-6)
    assert r.commanded_stop_mm == pytest.approx([300.0, 250.0, 72.0])
    assert r.to_json()["envelope_mm"] == pytest.approx(20.0, abs=1e-6)


def test_the_same_fast_move_without_a_known_end_is_a_stop():
    r = _fast_descent()
    assert r.status == "stop" and "cannot stop in time" in r.verdict.reason
    assert r.verdict.envelope_mm is None and r.commanded_stop_mm is None
    assert "59.4 mm braking distance" in r.verdict.reason


@pytest.mark.parametrize("stops", [
    [[300.0, 250.0, 200.0]],            # behind the tip (it already passed it)
    [[310.0, 250.0, 72.0]],             # 10 mm off the line of motion (a leg beside it)
    [[300.0, 250.0, 20.0]],             # beyond the part: the cut would reach it anyway
    None,
])
def test_a_commanded_end_off_the_line_or_behind_leaves_the_full_envelope(stops):
    r = _fast_descent(lambda: None if stops is None else _legs(*stops, start=None))
    assert r.status == "stop"


def test_a_failing_commanded_hook_fails_closed():
    def broken():
        raise RuntimeError("guard gone")

    assert _fast_descent(broken).status == "stop"
    # anything but CommandedLegs (a bare array, say) is not trusted either
    assert _fast_descent(lambda: np.array([[300.0, 250.0, 72.0]])).status == "stop"


def test_the_commanded_path_into_an_obstacle_is_still_a_stop():
    # the commanded end lies inside the block: the cut envelope reaches it
    r = _fast_descent(lambda: _legs([300.0, 250.0, 40.0]))
    assert r.status == "stop" and "to the commanded end point" in r.verdict.reason


def test_on_a_probing_leg_the_tip_may_touch_at_the_commanded_speed():
    # a PtMeas search at 30 mm/s (above probing_speed_mm_s 10) toward the block's top,
    # its contact point the end of the leg: a warning, not a stop
    scene = block_scene()
    world = World.from_scene(scene)
    contact = [300.0, 250.0, 52.0]

    def run_search(touch):
        m = Monitor(scene, world, Engine(world), config=MonitorConfig(
            braking=BrakingModel(500.0, 0.05)), commanded=lambda: _legs(contact, touch=touch))
        return _run(m, straight((300.0, 250.0, 52.9), (0.0, 0.0, -30.0), 6))

    probing = run_search(True)
    assert probing.status == "warn" and probing.verdict.reason.startswith("probing: tip")
    assert run_search(False).status == "stop"


def test_commanded_stop_picks_the_leg_the_tip_is_on():
    p = np.array([0.0, 0.0, 100.0])
    v = np.array([0.0, 0.0, -200.0])
    # a PtMeas: approach to A (done), search from A to S, retract from S up to R
    legs = CommandedLegs([[0.0, 0.0, 200.0], [0.0, 0.0, 120.0], [0.0, 0.0, 60.0]],
                         [[0.0, 0.0, 120.0], [0.0, 0.0, 60.0], [0.0, 0.0, 90.0]],
                         (False, True, True))
    i, dist, u = commanded_stop(p, v, legs)
    assert (i, dist) == (1, pytest.approx(40.0)) and u == pytest.approx([0.0, 0.0, -1.0])
    # moving back up along the search leg, above the retract leg: not the commanded
    # motion, and the approach leg's end (already done) must not cut the envelope
    assert commanded_stop(p, -v, legs) is None
    assert commanded_stop([0.0, 0.0, 70.0], -v, legs)[:2] == (2, pytest.approx(20.0))
    assert commanded_stop(p, np.zeros(3), legs) is None
    assert commanded_stop(p, v, None) is None
    # a velocity from samples on either side of a corner points along the chord: the
    # leg the tip is on still decides (its direction, its end)
    chord = np.array([150.0, 0.0, -150.0])
    i3, dist3, u3 = commanded_stop(p, chord, legs)
    assert (i3, dist3) == (1, pytest.approx(40.0)) and u3 == pytest.approx([0.0, 0.0, -1.0])
    # off the leg by more than align_mm, with no end ahead on the line: unknown
    assert commanded_stop(p + [0.6, 0.0, 0.0], chord, legs) is None
    assert commanded_stop(p + [0.4, 0.0, 0.0], v, legs) is not None
    assert commanded_stop([np.nan, 0.0, 100.0], v, legs) is None


def test_commanded_legs_must_match_in_length():
    with pytest.raises(ValueError, match="one per leg"):
        CommandedLegs(np.zeros((2, 3)), np.zeros((1, 3)), (False,))


def test_standing_where_the_cmm_reported_the_move_done_sweeps_no_envelope():
    # positions that come seldom: the last two samples straddle the move's end, so the
    # velocity says 220 mm/s while the CMM already reported the target reached
    empty = np.zeros((0, 3))
    at = np.array([300.0, 250.0, 92.0])
    legs = CommandedLegs(empty, empty, (), standing_mm=at)
    assert stands_where_commanded(at + [0.3, 0.0, 0.0], legs)
    assert not stands_where_commanded(at + [0.0, 0.0, 0.6], legs)
    open_leg = _legs([300.0, 250.0, 72.0])
    assert not stands_where_commanded(at, CommandedLegs(
        open_leg.starts_mm, open_leg.ends_mm, open_leg.tip_may_touch, standing_mm=at))
    scene = block_scene()
    world = World.from_scene(scene)

    def last(commanded):
        m = Monitor(scene, world, Engine(world),
                    config=MonitorConfig(braking=BrakingModel(500.0, 0.05)), commanded=commanded)
        m.on_position(at + [0.0, 0.0, 44.0], 0.3)
        return m.on_position(at, 0.5)  # 220 mm/s over the gap

    standing = last(lambda: legs)
    assert standing.verdict.speed_mm_s == 0.0 and standing.status == "clear"
    # a machine that went on past the reported point is judged on its velocity
    moved = CommandedLegs(empty, empty, (), standing_mm=at + [0.0, 0.0, 5.0])
    assert last(lambda: moved).status == "stop"


def test_a_velocity_given_with_the_position_replaces_the_finite_difference():
    m = _monitor()
    r = m.on_position((100.0, 100.0, 200.0), 0.0, velocity_mm_s=(0.0, 0.0, -100.0))
    assert r.verdict.speed_mm_s == pytest.approx(100.0)
    assert r.verdict.braking_mm == pytest.approx(0.05 * 100 + 100 ** 2 / 1000.0)
    with pytest.raises(ValueError, match="velocity_mm_s must be finite"):
        m.on_position((100.0, 100.0, 200.0), 0.1, velocity_mm_s=(np.inf, 0.0, 0.0))
