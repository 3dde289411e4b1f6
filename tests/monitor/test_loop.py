"""The live monitor: watchdogs and the guard hook, world updates from tracked frames,
sources (position logs, I++ DME daemon), the replay and live drivers."""

from __future__ import annotations

import asyncio
import itertools

import numpy as np
import pytest
import trimesh

from cmmvision.collision.engine import Engine
from cmmvision.collision.world import World
from cmmvision.exceptions import InputError
from cmmvision.frames import RigidTransform
from cmmvision.ippdme.server import IppServer
from cmmvision.ippdme.transport import MemoryNetwork
from cmmvision.monitor.guard import Guard
from cmmvision.monitor.loop import Monitor, MonitorConfig, replay, run_live
from cmmvision.monitor.policy import Watchdogs, status_of
from cmmvision.monitor.sources import (
    IppPositions,
    PositionSample,
    read_position_log,
    write_position_log,
)
from cmmvision.tracking.tracker import FrameReport, TrackerOptions, WorkspaceTracker
from cmmvision.virtualcmm import VirtualCMM

from .monitor_cells import FakeGuard, block_scene, render, straight, tracked_scene


class _EmptyTracker:
    """Sees nothing, every frame (the frame watchdog only needs frames to arrive)."""

    max_deviation_mm = 2.0

    def __init__(self) -> None:
        self.calls = 0

    def process(self, frame, machine_pivot_mm=None, extra_meshes_cmm=()):
        self.calls += 1
        return FrameReport(self.calls - 1, (), (), ())


def _blind_monitor(guard, *, blind_is_stop=True, clock=None):
    scene = block_scene()
    world = World.from_scene(scene)
    cfg = MonitorConfig(watchdogs=Watchdogs(frame_timeout_s=0.5, position_timeout_s=0.2,
                                            blind_is_stop=blind_is_stop))
    return Monitor(scene, world, tracker=_EmptyTracker(), config=cfg, guard=guard,
                   clock=clock or (lambda: 0.0))


def test_blind_until_both_inputs_then_watchdogs_fire_and_the_guard_follows():
    guard = FakeGuard()
    m = _blind_monitor(guard)
    frame = np.zeros((4, 4), np.uint8)
    assert m.status == "blind" and m.blind == "no camera frame yet; no CMM position yet"
    assert guard.calls == [("set", "no camera frame yet; no CMM position yet")]
    r = m.on_position((0.0, 0.0, 300.0), 0.0)
    assert r.status == "blind" and r.verdict.status == "clear"
    assert m.on_frame(frame, 0.01).report.frame_index == 0
    assert m.blind is None and m.status == "clear" and guard.blind is None
    assert m.on_position((0.0, 0.0, 300.0), 0.1).status == "clear"
    # positions stop: blind after position_timeout_s, at the next tick
    assert m.tick(0.25) is None
    assert m.tick(0.31) == "no CMM position for 0.21 s (limit 0.2 s)"
    assert m.status == "blind" and guard.blind == m.blind
    m.on_position((0.0, 0.0, 300.0), 0.32)
    assert m.status == "clear" and guard.blind is None
    # frames stop: blind again
    assert m.on_position((0.0, 0.0, 300.0), 0.50).status == "clear"
    r = m.on_position((0.0, 0.0, 300.0), 0.53)
    assert r.status == "blind" and r.blind == "no camera frame for 0.52 s (limit 0.5 s)"
    assert [c[0] for c in guard.calls] == ["set", "clear", "set", "clear", "set"]
    texts = [e[2] for e in m.events]
    assert texts.count("monitor live: camera and positions fresh") == 2
    assert "monitor blind: no camera frame for 0.52 s (limit 0.5 s)" in texts


def test_blind_does_not_stop_the_guard_when_configured_otherwise():
    guard = FakeGuard()
    m = _blind_monitor(guard, blind_is_stop=False)
    assert m.status == "blind" and guard.calls == []
    assert m.world_ok() is None


def test_a_real_guard_refuses_while_the_monitor_is_blind():
    scene = block_scene()
    world = World.from_scene(scene)
    guard = Guard(world)
    now = [0.0]
    try:
        m = Monitor(scene, world, tracker=_EmptyTracker(), guard=guard, clock=lambda: now[0],
                    config=MonitorConfig(watchdogs=Watchdogs(0.5, 0.2)))
        assert guard.blind == "no camera frame yet; no CMM position yet"
        assert guard.stale() == "monitor blind: no camera frame yet; no CMM position yet"
        m.on_position((0.0, 0.0, 300.0), 0.0)
        m.on_frame(np.zeros((2, 2), np.uint8), 0.0)
        assert guard.blind is None and guard.stale() is None
        # the world_ok hook runs the watchdogs at the clock's time
        now[0] = 0.3
        assert m.world_ok() == "no CMM position for 0.30 s (limit 0.2 s)"
        assert guard.blind == "no CMM position for 0.30 s (limit 0.2 s)"
    finally:
        guard.close()


# ------------------------------------------------------------- tracked frames
@pytest.fixture(scope="module")
def cell():
    from cmmvision.sim.workspace import Body, WorkspaceRenderer, paper_workspace_camera

    cam, cmm2camera = paper_workspace_camera()
    renderer = WorkspaceRenderer(cam, cmm2camera)
    scene = tracked_scene()
    moved = RigidTransform.from_euler_xyz_deg((0, 0, 35.0), (310.0, 300.0, 10.0))
    size = (50.0, 40.0, 70.0)
    box_pose = RigidTransform.from_euler_xyz_deg((0, 0, 25.0), (330.0, 160.0, 35.0))
    box = Body("intruder", trimesh.creation.box(size), box_pose)
    corners = box_pose.apply(np.array(list(itertools.product(*[(-s / 2, s / 2)
                                                                for s in size]))))
    return {
        "camera": (cam, cmm2camera), "scene": scene, "moved": moved, "box_corners": corners,
        "renderer": renderer, "box": box,
        "empty": renderer.render([], [], rng=np.random.default_rng(99)).image,
        "nominal": render(renderer, scene, seed=1),
        "moved_img": render(renderer, scene, {"fixture-plate": moved}, seed=2),
        "box_img": render(renderer, scene, {"fixture-plate": moved}, extra=[box], seed=3),
    }


def test_frames_move_objects_add_and_remove_unknowns_and_change_the_verdict(cell):
    scene = cell["scene"]
    world = World.from_scene(scene)
    tracker = WorkspaceTracker(scene, cell["camera"], reference_image=cell["empty"],
                               options=TrackerOptions(consistent_frames=2, clear_frames=2))
    m = Monitor(scene, world, Engine(world), tracker, clock=lambda: 0.0)
    over_plate = (355.0, 300.0, 24.0)   # 2 mm above the moved plate's top, off the nominal one
    near_box = (330.0, 160.0, 80.0)     # 10 mm above the unknown box
    t = 0.0
    m.on_position(over_plate, t)
    r = m.on_frame(cell["nominal"], t)
    assert r.report.objects[0].detected
    assert m.on_position(over_plate, t).status == "clear"
    changes = []
    for _ in range(3):  # hysteresis: the move is taken after 2 consistent frames
        t += 1 / 30
        m.on_position(over_plate, t)
        changes.append(m.on_frame(cell["moved_img"], t).changes)
    assert sum(changes) == 1
    pose = world.get("fixture-plate").pose
    assert np.linalg.norm(pose.translation - cell["moved"].translation) < 0.5
    v = m.last_position
    assert v.status == "warn" and v.verdict.object == "fixture-plate"
    assert v.verdict.clearance_mm == pytest.approx(2.0, abs=0.5)
    # an unknown box: it becomes an obstacle over the box, and a stop
    t += 1 / 30
    m.on_position(near_box, t)
    fr = m.on_frame(cell["box_img"], t)
    names = [u.name for u in fr.report.unknown]
    assert names == ["unknown-1"] and "unknown-1" in world
    # (containment is the tracker's test; here the probe, masked out, hides part of it)
    lo, hi = world.get("unknown-1").bounds_mm()
    box_lo, box_hi = cell["box_corners"].min(axis=0), cell["box_corners"].max(axis=0)
    assert np.all(lo[:2] < box_hi[:2]) and np.all(hi[:2] > box_lo[:2]) and hi[2] >= 70.0
    assert m.status == "stop" and m.last_position.verdict.object == "unknown-1"
    # the box goes away: removed after clear_frames frames, clear again
    for _ in range(2):
        t += 1 / 30
        m.on_position(near_box, t)
        fr = m.on_frame(cell["moved_img"], t)
    assert fr.report.removed == ("unknown-1",) and "unknown-1" not in world
    assert m.status == "clear"
    texts = [e[2] for e in m.events]
    assert any(x.startswith("fixture-plate at (310.") and "from nominal" in x for x in texts)
    assert any(x.startswith("unknown obstacle unknown-1 added: box") for x in texts)
    assert "unknown obstacle unknown-1 removed (region clear)" in texts
    assert any(x.startswith("clear -> stop:") and "unknown-1" in x for x in texts)


def test_unknown_box_behind_the_probe_is_held_whole_and_the_probe_may_back_off(cell):
    """The standing probe hides the near top of an unknown box (both in the frame).

    The obstacle holds the whole box (it continues behind the probe's mask), but not
    the probe: the obstacle keeps gap_mm (1 mm) off it, so the monitor does not see
    the probe "in contact" (a stop that no move could clear, every move starting in
    collision).  Moves toward the box are refused; backing off along the camera's
    line of sight is clear.
    """
    from cmmvision.testing.obstacle_scenes import probe_bodies

    scene = cell["scene"]
    world = World.from_scene(scene)
    engine = Engine(world)
    tracker = WorkspaceTracker(scene, cell["camera"], reference_image=cell["empty"])
    m = Monitor(scene, world, engine, tracker, clock=lambda: 0.0)
    tip = np.array([325.0, 105.0, 110.0])  # 30 mm and more from the box, camera side
    renderer = cell["renderer"]
    with_probe = render(renderer, scene, extra=[*probe_bodies(tip)], seed=11)
    both = render(renderer, scene, extra=[cell["box"], *probe_bodies(tip)], seed=12)
    m.on_position(tip, 0.0)
    assert m.on_frame(with_probe, 0.0).report.seen_unknown == ()  # the probe is masked
    m.on_position(tip, 0.1)
    fr = m.on_frame(both, 0.1)
    (u,) = fr.report.unknown
    assert "unknown-1" in world
    # the whole box, including what the probe hides, is inside
    assert u.region.contains(cell["box_corners"]).all()
    box_pose = cell["box"].pose
    grid = box_pose.apply(np.array(list(itertools.product(
        *[np.linspace(-s / 2, s / 2, 6) for s in (50.0, 40.0, 70.0)]))))
    assert u.region.contains(grid).all()
    # the probe is not swallowed: a warning at most, the obstacle 1 mm or more away
    v = m.last_position.verdict
    assert v.status in ("clear", "warn") and m.status in ("clear", "warn")
    assert engine.clearance(tip).min_clearance_mm >= 1.0
    # toward the box: refused; back along the line of sight: clear
    toward = engine.check_move(tip, tip + [0.0, 60.0, 0.0])
    assert status_of(toward, engine.safety) == "collision"
    eye = cell["camera"][1].inverse().translation
    mid = tip + [0.0, 0.0, 55.0]  # the probe's middle
    back = 40.0 * (eye - mid) / np.linalg.norm(eye - mid)
    assert status_of(engine.check_move(tip, tip + back), engine.safety) == "warn"
    # (sideways the probe would enter rays through which the camera sees the box, at
    # a depth it cannot tell: those moves are refused too)
    side = engine.check_move(tip, tip + [20.0, 0.0, 0.0])
    assert status_of(side, engine.safety) == "collision"


def test_frames_before_the_first_position_are_not_tracked(cell):
    scene = cell["scene"]
    world = World.from_scene(scene)
    tracker = WorkspaceTracker(scene, cell["camera"], reference_image=cell["empty"])
    m = Monitor(scene, world, Engine(world), tracker, clock=lambda: 0.0)
    v0 = world.version
    r = m.on_frame(cell["box_img"], 0.0)
    assert r.report.frame_index == -1 and r.changes == 0 and world.version == v0
    assert m.events[-1][2].startswith("frame not tracked: no CMM position yet")


# ------------------------------------------------------------------ sources
def test_position_log_round_trip_csv_and_jsonl(tmp_path):
    rows = straight((1.0, 2.0, 3.0), (10.0, 0.0, -5.0), 5)
    for name in ("pos.csv", "pos.jsonl"):
        p = write_position_log(tmp_path / name, rows)
        back = read_position_log(p)
        assert [s.t_s for s in back] == pytest.approx([r[0] for r in rows])
        assert np.allclose([s.tip_mm for s in back], [r[1] for r in rows], atol=1e-4)
    (tmp_path / "mm.csv").write_text("# recorded\nt_s,x_mm,y_mm,z_mm\n0,1,2,3\n\n0.5,4,5,6\n")
    back = read_position_log(tmp_path / "mm.csv")
    assert back[1].t_s == 0.5 and back[1].tip_mm.tolist() == [4.0, 5.0, 6.0]


@pytest.mark.parametrize("text, where, expected", [
    ("t,x,y,z\n0,1,2,3\n", "line 1", "t_s,x,y,z"),
    ("t_s,x,y,z\n0,1,2\n", "line 2", "4 columns"),
    ("t_s,x,y,z\n0,1,2,3\n1,a,2,3\n", "line 3, x", "a number"),
    ("t_s,x,y,z\n1,1,2,3\n0.5,1,2,3\n", "line 3", "non-decreasing"),
    ("t_s,x,y,z\n0,nan,2,3\n", "line 2, x", "finite"),
])
def test_bad_position_logs_name_the_line(tmp_path, text, where, expected):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(InputError) as info:
        read_position_log(p)
    msg = info.value.describe()
    assert str(p) in msg and where in msg and expected in msg


def test_bad_jsonl_line(tmp_path):
    p = tmp_path / "bad.jsonl"
    p.write_text('{"t_s": 0, "x": 1, "y": 2, "z": 3}\n{"t_s": 1, "x": 1,\n')
    with pytest.raises(InputError, match="line 2"):
        read_position_log(p)


def test_ipp_positions_from_a_virtual_cmm_daemon():
    cmm = VirtualCMM(block_scene())
    scene = block_scene()
    world = World.from_scene(scene)
    m = Monitor(scene, world)

    async def main():
        net = MemoryNetwork()
        await net.start_server(IppServer(cmm).handle, "cmm")
        src = IppPositions(poll_s=0.05, connect=lambda: net.open_connection("cmm"))
        stats = await run_live(m, None, src, duration_s=0.5)
        return stats, src

    stats, src = asyncio.run(asyncio.wait_for(main(), 30))
    # a standing machine sends no reports: the position is polled (Get)
    assert stats.positions >= 4 and src.polls == stats.positions
    assert np.allclose(m.last_position.tip_mm, cmm.tip_machine_mm())
    assert m.status == "clear" and m.blind is None
    assert src.client.closed is not None


# ------------------------------------------------------------------ drivers
def test_replay_merges_by_time_and_reports_lag():
    scene = block_scene()
    world = World.from_scene(scene)
    tracker = _EmptyTracker()
    m = Monitor(scene, world, tracker=tracker, clock=lambda: 0.0)
    positions = [PositionSample(t, p) for t, p in
                 straight((300.0, 250.0, 150.0), (0.0, 0.0, -100.0), 200)]
    frames = [(k / 30.0, np.zeros((2, 2), np.uint8)) for k in range(30)]
    seen = []
    m.on_report = lambda r: seen.append(("p", r.t_s))
    stats = replay(m, frames, positions)
    assert stats.positions == 200 and stats.frames == 30 and tracker.calls == 30
    assert [t for _, t in seen] == sorted(t for _, t in seen)
    assert len(stats.lag_ms) == 230 and min(stats.lag_ms) >= 0
    assert stats.duration_s == pytest.approx(0.995)
    # at 100 mm/s toward the block top at z 52: stop once within the envelope
    assert m.status == "stop"
    assert replay(Monitor(scene, World.from_scene(scene)), (), positions,
                  duration_s=0.5).positions == 101


def test_run_live_paces_a_recorded_log():
    scene = block_scene()
    m = Monitor(scene, World.from_scene(scene))
    positions = straight((0.0, 0.0, 300.0), (50.0, 0.0, 0.0), 40)
    stats = asyncio.run(run_live(m, None, positions, speed=2.0))
    assert stats.positions == 40
    assert stats.duration_s == pytest.approx(39 / 200 / 2.0, abs=0.1)
    assert m.last_position.verdict.speed_mm_s == pytest.approx(50.0, rel=0.2)
