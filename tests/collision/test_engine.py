"""Engine behaviour: analytic clearances, world updates, solids, thresholds, machine, PtMeas."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from cmmvision.collision.engine import Engine
from cmmvision.collision.machine import load_machine
from cmmvision.collision.probe import ProbeSpec
from cmmvision.collision.scene import Safety
from cmmvision.collision.world import World
from cmmvision.frames import RigidTransform
from cmmvision.monitor.policy import check_ptmeas, status_of

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.usefixtures("engine_backend")
PROBE = ProbeSpec()  # tip r = 2, stylus 50 x 2.5, body 60 x 25


def _at(x: float, y: float, z: float, yaw_deg: float = 0.0) -> RigidTransform:
    return RigidTransform.from_euler_xyz_deg([0.0, 0.0, yaw_deg], [x, y, z])


def _world(**kw) -> World:
    w = World(probe=PROBE, safety=kw.pop("safety", Safety(5.0, 0.5)), **kw)
    w.add_box("block", [100.0, 100.0, 50.0], _at(200, 200, 25), origin="scene")
    w.add_obstacle("mblock", mesh=trimesh.creation.box([100.0, 100.0, 50.0]),
                   pose=_at(500, 200, 25))
    return w


@pytest.mark.parametrize("name,x", [("block", 200.0), ("mblock", 500.0)])
def test_clearance_above_a_face_is_exact(name, x):
    e = Engine(_world())
    c = e.clearance([x + 10.0, 190.0, 63.0])
    assert status_of(c, e.safety) == "clear" and not c.in_contact
    assert c.min_clearance_mm == pytest.approx(11.0, abs=1e-9)
    assert c.closest is not None
    assert c.closest.object == name and c.closest.probe_part == "tip"
    np.testing.assert_allclose(c.closest.point_mm, [x + 10.0, 190.0, 50.0], atol=1e-9)
    np.testing.assert_allclose(c.closest.probe_point_mm, [x + 10.0, 190.0, 61.0], atol=1e-9)


def test_clearance_with_a_horizontal_stylus_finds_the_body():
    e = Engine(_world())
    # A = 90, B = 90: body on the +X side; the body's end is 110 mm from the tip
    c = e.clearance([50.0, 200.0, 40.0], (90.0, 90.0))
    # body spans x = 100..160 with radius 12.5: its end face lies 150 - 160 = -10 inside
    # the block (x >= 150): a collision of the body, not of the tip
    assert c.in_contact and {p.probe_part for p in c.contacts} == {"body"}
    c2 = e.clearance([35.0, 200.0, 40.0], (90.0, 90.0))
    assert c2.min_clearance_mm == pytest.approx(150.0 - 145.0, abs=1e-6)
    assert c2.closest is not None
    assert c2.closest.probe_part == "body"


def test_world_updates_are_picked_up_by_version():
    w = _world()
    e = Engine(w)
    v0 = w.version
    assert e.clearance([200.0, 200.0, 60.0]).min_clearance_mm == pytest.approx(8.0)
    w.set_pose("block", _at(200, 200, 15))  # 20 mm lower
    assert w.version == v0 + 1
    assert e.clearance([200.0, 200.0, 60.0]).min_clearance_mm == pytest.approx(18.0)
    w.add_obstacle("hull", points=[[210, 195, 55], [210, 205, 55], [210, 200, 65],
                                   [220, 200, 60]])
    c = e.clearance([200.0, 200.0, 60.0])
    assert c.closest is not None
    assert c.closest.object == "hull" and c.min_clearance_mm == pytest.approx(8.0, abs=1e-6)
    assert status_of(e.check_move([200, 200, 60], [215, 200, 60]), e.safety) == "collision"
    w.remove("hull")
    assert status_of(e.check_move([200, 200, 60], [215, 200, 60]), e.safety) == "clear"
    with pytest.raises(KeyError):
        w.set_pose("nope", _at(0, 0, 0))
    with pytest.raises(ValueError, match="watertight"):
        w.add_obstacle("open", mesh=trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]],
                                                    [[0, 1, 2]]))
    with pytest.raises(ValueError, match="coplanar"):
        w.add_obstacle("flat", points=[[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])


def test_probe_inside_a_solid_is_a_collision():
    e = Engine(_world())
    for x in (200.0, 500.0):  # primitive and mesh
        c = e.clearance([x, 200.0, 10.0])
        assert status_of(c, e.safety) == "collision" and c.in_contact
        m = e.check_move([x, 200.0, 10.0], [x + 5.0, 205.0, 12.0])  # wholly inside
        assert m.contact is not None
        assert status_of(m, e.safety) == "collision" and m.contact.fraction == 0.0


def test_move_fraction_of_first_contact_and_table():
    e = Engine(_world())
    m = e.check_move([100.0, 200.0, 30.0], [200.0, 200.0, 30.0])
    assert m.contact is not None
    assert status_of(m, e.safety) == "collision" and m.contact.object == "block"
    assert m.contact.fraction == pytest.approx((150.0 - 2.0 - 100.0) / 100.0, abs=1e-5)
    assert m.contact.point_mm[0] == pytest.approx(150.0, abs=1e-3)
    t = e.check_move([700.0, 700.0, 40.0], [700.0, 700.0, -10.0])
    assert t.contact is not None
    assert t.contact.object == "table" and t.contact.fraction == pytest.approx(38.0 / 50.0)


def test_stop_band_is_a_collision_without_touching():
    e = Engine(_world())
    # passes 0.3 mm above the block's top (stop_mm = 0.5)
    m = e.check_move([100.0, 200.0, 52.3], [300.0, 200.0, 52.3])
    assert status_of(m, e.safety) == "collision"
    assert m.min_clearance_mm == pytest.approx(0.3, abs=1e-4)
    assert m.contact is not None and not m.contact.touching
    # the tip's sphere first comes within 0.5 of the edge x = 150 at this fraction
    dx = np.sqrt(2.5**2 - 2.3**2)
    assert m.contact.fraction == pytest.approx((150.0 - dx - 100.0) / 200.0, abs=1e-4)
    w = e.check_move([100.0, 200.0, 54.0], [300.0, 200.0, 54.0])
    assert status_of(w, e.safety) == "warn" and w.min_clearance_mm == pytest.approx(2.0, abs=1e-6)


def test_verdict_only_mode_agrees_on_status():
    e = Engine(_world())
    rng = np.random.default_rng(3)
    for _ in range(60):
        a = rng.uniform([100, 100, 20], [600, 300, 90])
        b = a + rng.normal(size=3) * 20
        full = e.check_move(a, b)
        fast = e.check_move(a, b, clearance=False)
        assert status_of(fast, e.safety) == status_of(full, e.safety)
        if status_of(full, e.safety) == "warn":
            assert fast.min_clearance_mm == pytest.approx(full.min_clearance_mm, abs=1e-9)


def test_skip_allows_pairs():
    e = Engine(_world())
    a, b = [100.0, 200.0, 30.0], [200.0, 200.0, 30.0]
    m = e.check_move(a, b, skip=lambda obj, part: obj == "block")
    assert status_of(m, e.safety) == "clear"


def test_machine_ram_hits_a_tall_part_the_probe_clears():
    machine = load_machine(ROOT / "models" / "cmm" / "bridge.toml")
    w = World(probe=PROBE, safety=Safety(5.0, 0.5), machine=machine)
    w.add_box("tower", [80.0, 80.0, 500.0], _at(600, 200, 250))
    e = Engine(w)
    # tip 40 mm beside the tower; the 90 mm ram overhangs it by 5 mm
    m = e.check_move([520.0, 200.0, 550.0], [520.0, 200.0, 300.0])
    assert m.contact is not None
    assert status_of(m, e.safety) == "collision" and m.contact.probe_part == "ram"
    # the ram's bottom (pivot + 70 = tip + 180) reaches z = 500 when the tip is at 320
    assert m.contact.fraction == pytest.approx((550.0 - 320.0) / 250.0, abs=1e-4)
    free = Engine(w, machine=False).check_move([520.0, 200.0, 550.0], [520.0, 200.0, 300.0])
    assert status_of(free, e.safety) == "clear"


def test_ptmeas_touch_is_clear_and_forbidden_contacts_are_not():
    w = _world()
    w.add_box("post", [10.0, 10.0, 80.0], _at(230, 200, 40))  # sticks 30 mm above the block
    e = Engine(w)
    ok = check_ptmeas(e, [180.0, 200.0, 100.0], [180.0, 200.0, 50.0], [0, 0, 1],
                        approach_mm=3, search_mm=5, retract_mm=3)
    assert ok.status == "clear" and ok.target == "block" and ok.surface_found
    np.testing.assert_allclose(ok.touch_mm, [180.0, 200.0, 52.0], atol=1e-6)
    # the real surface 0.6 mm below nominal: found within the search, still the target
    low = check_ptmeas(e, [180.0, 200.0, 100.0], [180.0, 200.0, 50.6], [0, 0, 1],
                         approach_mm=3, search_mm=5, retract_mm=3)
    assert low.status == "clear" and low.touch_mm[2] == pytest.approx(52.0, abs=1e-3)
    # approach from the side through the post: a collision on the approach
    bad = check_ptmeas(e, [260.0, 200.0, 54.0], [215.0, 200.0, 50.0], [0, 0, 1],
                         approach_mm=3, search_mm=5, retract_mm=3)
    assert bad.status == "collision" and bad.segment == "approach"
    assert bad.contact is not None
    assert bad.contact.object == "post"
    # nothing there: the search runs on to its end, no touch
    air = check_ptmeas(e, [700.0, 700.0, 100.0], [700.0, 700.0, 60.0], [0, 0, 1],
                         approach_mm=3, search_mm=5, retract_mm=3)
    assert not air.surface_found and air.target is None and air.status == "clear"
    # only the tip may touch: a tilted stylus whose body meets the post while probing
    body = check_ptmeas(e, [221.0, 180.0, 100.0], [221.0, 200.0, 50.0], [0, 0, 1],
                          approach_mm=3, search_mm=5, retract_mm=3, head_angles_deg=(20, 90))
    assert body.status == "collision"
    assert body.contact is not None
    assert body.contact.probe_part in {"stylus", "body"}


def test_rotation_check_cannot_miss_a_thin_obstacle():
    w = World(probe=PROBE, safety=Safety(1.0, 0.0), table_z_mm=-1000.0)
    # a 0.5 mm sheet in the plane x = 50 that the swinging tip must cross
    w.add_box("sheet", [0.5, 40.0, 40.0], _at(50.0, 0.0, 0.0))
    e = Engine(w)
    # pivot at (0, 0, 110): the tip swings in the xz plane from below the pivot to +X
    r = e.check_rotation([0.0, 0.0, 0.0], (0.0, -90.0), (90.0, -90.0), max_step_deg=30.0)
    assert r.contact is not None
    assert status_of(r, e.safety) == "collision" and r.contact.object == "sheet"
    np.testing.assert_allclose(r.end_mm, [110.0, 0.0, 110.0], atol=1e-9)


@pytest.mark.parametrize("bad", [1e200, -1e300, 1.1e7, float("nan"), float("inf")])
def test_engine_raises_on_non_finite_or_absurd_input_instead_of_answering(bad):
    # a move from far away straight through the part was answered "clear" from 1e200 up
    eng = Engine(_world())
    with pytest.raises(ValueError, match="start_mm"):
        eng.check_move([bad, 0.0, 50.0], [0.0, 0.0, 50.0])
    with pytest.raises(ValueError, match="tip_mm"):
        eng.clearance([0.0, bad, 50.0])
    with pytest.raises(ValueError, match="surface_mm"):
        check_ptmeas(eng, [0.0, 0.0, 200.0], [0.0, 0.0, bad], [0.0, 0.0, 1.0])
    # 1e6 mm is still answered (the motion model's own bound for absurd targets)
    assert status_of(eng.check_move([1e6, 0.0, 50.0], [1e6, 10.0, 50.0]), eng.safety) == "clear"


def test_rotation_check_is_bounded_work_and_fails_closed(monkeypatch):
    import cmmvision.collision.engine as engine_mod

    w = World(probe=PROBE, safety=Safety(1.0, 0.0), table_z_mm=-1000.0)
    # a sheet the swinging tip passes 0.2 mm from (stop_mm 0: only contact stops it),
    # which needs fine angle steps to certify
    w.add_box("sheet", [0.5, 40.0, 40.0], _at(110.0 + 2.0 + 0.25 + 0.2, 0.0, 110.0))
    calls = []
    e = Engine(w)
    real = e.clearance

    def counted(*a, **kw):
        calls.append(1)
        return real(*a, **kw)

    e.clearance = counted  # type: ignore[method-assign]
    free = e.check_rotation([0.0, 0.0, 0.0], (0.0, -90.0), (90.0, -90.0))
    assert status_of(free, e.safety) != "collision" and len(calls) > 20
    monkeypatch.setattr(engine_mod, "MAX_ROTATION_SAMPLES", 20)
    calls.clear()
    capped = e.check_rotation([0.0, 0.0, 0.0], (0.0, -90.0), (90.0, -90.0))
    assert status_of(capped, e.safety) == "collision" and capped.contact is not None
    assert not capped.contact.touching and len(calls) <= 22


def test_probe_layouts_per_head_angle_stay_bounded(monkeypatch):
    import cmmvision.collision.engine as engine_mod

    monkeypatch.setattr(engine_mod, "MAX_ANGLE_LAYOUTS", 8)
    e = Engine(_world())
    tip = np.array([200.0, 200.0, 200.0])
    for k in range(30):
        e.clearance(tip, (float(k), 0.0))
        assert len(e._parts_cache) <= 8 and len(e._layouts) <= 8
    # answers are unchanged by the eviction: the same pose, built again
    assert e.clearance(tip, (3.0, 0.0)).min_clearance_mm == pytest.approx(
        Engine(_world()).clearance(tip, (3.0, 0.0)).min_clearance_mm)


def test_rotation_bound_covers_the_probe_turning_about_both_axes():
    """check_rotation accepts an interval when the clearance at its ends exceeds how far
    the probe can move inside it: ``reach * dtheta / 2`` with ``dtheta`` the angle the
    probe turns through.  Turning A and B together, that angle is up to ``hypot(dA, dB)``
    (the A axis is perpendicular to the B axis), more than ``max(|dA|, |dB|)``."""
    from cmmvision.collision.probe import head_rotation

    rng = np.random.default_rng(8)
    longer = 0
    for _ in range(40):
        a0 = rng.uniform([0.0, -180.0], [90.0, 180.0])
        da = rng.uniform(-1.0, 1.0, 2) * 3.0
        t = np.linspace(0.0, 1.0, 201)
        axis = np.array([head_rotation(a0 + ti * da)[:, 2] for ti in t])
        path = float(np.linalg.norm(np.diff(axis, axis=0), axis=1).sum())  # unit reach
        assert path <= np.radians(np.hypot(*da)) * (1 + 1e-9)
        longer += path > np.radians(np.max(np.abs(da))) * 1.01
    assert longer > 5  # the old bound (the larger angle change alone) was too short


def test_head_rotation_is_scipys_extrinsic_xz():
    from scipy.spatial.transform import Rotation

    from cmmvision.collision.probe import head_rotation

    rng = np.random.default_rng(12)
    for ab in list(rng.uniform(-400.0, 400.0, (200, 2))) + [np.array([90.0, -180.0])]:
        np.testing.assert_allclose(head_rotation(ab),
                                   Rotation.from_euler("xz", ab, degrees=True).as_matrix(),
                                   atol=1e-14)
    with pytest.raises(ValueError, match="head angles"):
        head_rotation([float("nan"), 0.0])
