"""The motion model: each command's exact path and the state after it, or why not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cmmvision.collision.probe import ProbeSpec
from cmmvision.collision.probe import head_direction as probe_head_direction
from cmmvision.ippdme.protocol import parse_command
from cmmvision.motion import (
    DEFAULT_GOTO,
    DEFAULT_PTMEAS,
    CsyTransform,
    Head,
    MachineState,
    Plan,
    Rotation,
    Segment,
    Travel,
    Unpredictable,
    head_direction,
    plan,
    tools_table,
)

PROBE = ProbeSpec(tip_diameter_mm=4.0, stylus_length_mm=50.0, stylus_diameter_mm=2.5,
                  body_length_mm=60.0, body_diameter_mm=25.0)
SHORT = ProbeSpec(tip_diameter_mm=2.0, stylus_length_mm=20.0, stylus_diameter_mm=1.5,
                  body_length_mm=40.0, body_diameter_mm=20.0)
L = PROBE.total_length_mm  # 110


def state(**kw) -> MachineState:
    base = dict(tip_mm=(100.0, 200.0, 300.0), tool="Probe1", probe=PROBE,
                ptmeas=DEFAULT_PTMEAS, gotopar=DEFAULT_GOTO, tool_defaults=DEFAULT_PTMEAS,
                travel=Travel((0.0, 0.0, 30.0), (700.0, 1000.0, 690.0)),
                home_pivot_mm=(0.0, 0.0, 690.0), change_actions=(("*", "Switch", None),))
    base.update(kw)
    return MachineState(**base)


def run(s: MachineState, line: str, **kw) -> Plan | Unpredictable:
    return plan(s, parse_command("00001 " + line, strict=False), **kw)


def ok(s: MachineState, line: str, **kw) -> Plan:
    p = run(s, line, **kw)
    assert isinstance(p, Plan), p
    return p


def refused(s: MachineState, line: str, **kw) -> Unpredictable:
    p = run(s, line, **kw)
    assert isinstance(p, Unpredictable) and not p, p
    return p


def test_head_direction_matches_the_probe_module():
    rng = np.random.default_rng(3)
    for ab in rng.uniform(-180, 180, size=(20, 2)):
        np.testing.assert_allclose(head_direction(ab), probe_head_direction(ab), atol=1e-12)


def test_goto_keeps_axes_not_named_and_locked_axes():
    p = ok(state(), "GoTo(X(150),Z(250))")
    (seg,) = p.steps
    assert isinstance(seg, Segment) and seg.kind == "move"
    np.testing.assert_allclose(seg.start_mm, [100, 200, 300])
    np.testing.assert_allclose(seg.end_mm, [150, 200, 250])
    assert p.after.tip_mm == (150.0, 200.0, 250.0)
    locked = ok(state(locked_axes=frozenset({"Z"})), "GoTo(X(150),Z(250))")
    assert locked.after.tip_mm == (150.0, 200.0, 300.0)


def test_goto_head_angles_index_to_what_the_head_reaches():
    # 44 deg is not a 7.5 deg step: the head reaches 45, and the tip swings about the pivot
    p = ok(state(), "GoTo(Tool.A(44),Tool.B(91))")
    rot = p.steps[0]
    assert isinstance(rot, Rotation) and rot.end_deg == (45.0, 90.0)
    pivot = np.array([100.0, 200.0, 300.0 + L])
    np.testing.assert_allclose(rot.pivot_mm, pivot)
    np.testing.assert_allclose(p.after.tip_mm, pivot - L * head_direction((45.0, 90.0)))
    assert p.after.head_deg == (45.0, 90.0)
    # a continuous head goes exactly there
    free = ok(state(head=Head(index_deg=0.0)), "GoTo(Tool.A(44))")
    assert free.after.head_deg == (44.0, 0.0)
    # out of the head's range: the CMM refuses without moving
    assert refused(state(), "GoTo(Tool.A(200))").code == 2505


def test_goto_rotation_then_named_axes():
    p = ok(state(), "GoTo(Tool.A(90),Tool.B(90),Z(350))")
    rot, seg = p.steps
    assert isinstance(rot, Rotation) and isinstance(seg, Segment)
    # u = (1, 0, 0): tip at pivot - 110 u; Z named, X and Y from the swing
    np.testing.assert_allclose(seg.start_mm, [100 - L, 200, 300 + L], atol=1e-9)
    np.testing.assert_allclose(seg.end_mm, [100 - L, 200, 350], atol=1e-9)


@pytest.mark.parametrize("line, code", [
    ("GoTo(X(1E+300),Y(300),Z(50))", 1008),
    ("GoTo(X(1e309))", 509),
    ("GoTo(X(800))", 1008),            # pivot beyond x = 700
    ("GoTo(Z(600))", 1008),            # pivot at 710 > 690
    ("GoTo()", 502),
    ("GoTo(X(1),X(2))", 509),
    ("PtMeas(X(200),Y(300),Z(50),IJK(1E+200,0,0))", 509),
    ("PtMeas(X(200),Y(300),Z(50),IJK(0,0,0))", 1010),
    ("PtMeas(X(200),Y(300),Z(50),IJK(1E-12,0,0))", 1010),
    ("PtMeas(X(100),Y(200),Z(300))", 1010),  # no IJK and the nominal point is the start
    ("PtMeas(IJK(0,0,1))", 502),
    ("ScanOnLine(0,0,0,10,0,0,1E+200,0,0,1)", 509),
    ("AlignTool(0,0,0,0)", 1010),
    ("AlignTool(0,0,2,0)", 502),
])
def test_bad_numbers_and_targets_are_refused_with_the_cmm_code(line, code):
    r = refused(state(), line)
    assert r.code == code, r
    assert r.need is None


def test_travel_of_the_tip_from_a_scene():
    s = state(travel=Travel((-50.0, -50.0, -700.0), (750.0, 1050.0, 10.0), of="tip"))
    assert refused(s.replace(tip_mm=(0.0, 0.0, 0.0)), "GoTo(Z(20))").travel
    assert ok(s.replace(tip_mm=(0.0, 0.0, 0.0)), "GoTo(Z(5))").after.tip_mm == (0.0, 0.0, 5.0)


def test_ptmeas_searches_to_the_end_of_the_search_distance():
    s = state(ptmeas=DEFAULT_PTMEAS.with_value("Search", 8.0))
    p = ok(s, "PtMeas(X(100),Y(200),Z(50),IJK(0,0,1))")
    approach, search, retract = p.steps
    assert [x.kind for x in p.steps] == ["move", "search", "retract"]
    # A = P + (3 + 2) n, S = P - 8 n, retract from C = P + r n by 3
    np.testing.assert_allclose(approach.end_mm, [100, 200, 55])
    np.testing.assert_allclose(search.start_mm, [100, 200, 55])
    np.testing.assert_allclose(search.end_mm, [100, 200, 42])
    np.testing.assert_allclose(retract.start_mm, [100, 200, 52])
    np.testing.assert_allclose(retract.end_mm, [100, 200, 55])
    assert search.speed_mm_s == DEFAULT_PTMEAS.speed_mm_s
    assert p.probing is not None and not p.probing.clipped
    np.testing.assert_allclose(p.probing.retract_from(np.array([100, 200, 51.0])),
                               [100, 200, 54])
    neg = ok(s.replace(ptmeas=s.ptmeas.with_value("Retract", -1.0)),
             "PtMeas(X(100),Y(200),Z(50),IJK(0,0,1))")
    np.testing.assert_allclose(neg.steps[2].end_mm, [100, 200, 55])


def test_ptmeas_without_ijk_and_the_search_clipped_by_travel():
    p = ok(state(), "PtMeas(X(100),Y(200),Z(100))")
    assert p.probing is not None
    np.testing.assert_allclose(p.probing.normal, [0, 0, 1])
    # the pivot may go down to z = 30: a tip at -80; the search end below is clipped
    low = ok(state(tip_mm=(100.0, 200.0, -60.0)), "PtMeas(X(100),Y(200),Z(-77),IJK(0,0,1))")
    assert low.probing is not None and low.probing.clipped
    np.testing.assert_allclose(low.steps[1].end_mm, [100, 200, -80.0])


def test_ptmeas_needs_the_probing_distances_and_the_position():
    r = refused(state(ptmeas=DEFAULT_PTMEAS.with_value("Search", None)),
                "PtMeas(X(1),Y(2),Z(3),IJK(0,0,1))")
    assert r.need == "probing"
    assert refused(state(tip_mm=None), "GoTo(X(1))").need == "position"
    # a fully given PtMeas needs the start too: the approach starts there
    assert refused(state(tip_mm=None), "PtMeas(X(1),Y(2),Z(3),IJK(0,0,1))").need == "position"


def test_align_tool_reaches_the_nearest_index_and_checks_alpha():
    # stylus pointing -(i, j, k); u = (i, j, k): A = 40 deg is not a step: 37.5 or 45
    a = math.radians(40.0)
    u = (0.0, -math.sin(a), math.cos(a))
    v = ",".join(f"{x:.12f}" for x in u)
    p = ok(state(), f"AlignTool({v},0)")
    assert p.after.head_deg == (37.5, 0.0)
    rot = p.steps[0]
    assert isinstance(rot, Rotation)
    np.testing.assert_allclose(p.after.tip_mm, rot.pivot_mm - L * head_direction((37.5, 0.0)))
    assert refused(state(), f"AlignTool({v},1)").code == 1502


def test_home_goes_up_then_across():
    p = ok(state(), "Home()")
    up, across = p.steps
    np.testing.assert_allclose(up.end_mm, [100, 200, 690 - L])
    np.testing.assert_allclose(across.end_mm, [0, 0, 690 - L])
    assert refused(state(home_pivot_mm=None), "Home()").need == "home"


def test_coordinate_systems_move_in_part_coordinates():
    s = state()
    s = ok(s, "SetCsyTransformation(PartCsy, -400, 300, -200, 0, 90, 0)").after
    s = ok(s, "SetCoordSystem(PartCsy)").after
    assert s.csy == "PartCsy"
    p = ok(s, "GoTo(X(0),Y(0),Z(0))")
    tf = CsyTransform((-400.0, 300.0, -200.0), 0.0, 90.0, 0.0)
    np.testing.assert_allclose(p.after.tip_mm, [300, 400, 200], atol=1e-9)
    np.testing.assert_allclose(p.after.tip_mm, tf.to_machine([0, 0, 0]))
    np.testing.assert_allclose(tf.from_machine(p.after.tip_mm), [0, 0, 0], atol=1e-12)
    # an active system whose transformation is not known: ask, do not assume identity
    unknown = state(csy="PartCsy")
    assert refused(unknown, "GoTo(X(1))").need == "csy"
    assert refused(state(csy=None), "GoTo(X(1))").need == "csy"
    assert refused(state(), "SetCsyTransformation(PartCsy, 0, 0, 0, 200, 0, 0)").code == 1007


def test_tool_changes_use_the_declared_geometry():
    tools = tools_table({"Probe1": PROBE, "Short": SHORT})
    p = ok(state(), 'ChangeTool("Short")', tools=tools)
    (place,) = p.steps
    assert isinstance(place, Segment) and place.kind == "place" and place.probe == SHORT
    pivot = np.array([100.0, 200.0, 300.0 + L])
    np.testing.assert_allclose(p.after.tip_mm, pivot - SHORT.total_length_mm * np.array(
        [0, 0, 1.0]))
    assert p.after.probe == SHORT and p.after.ptmeas == DEFAULT_PTMEAS
    r = refused(state(), 'ChangeTool("Long")', tools=tools)
    assert r.need == "tool" and "no known geometry" in r.reason
    # SetTool moves no axis, but the tip is now another tool's: undeclared, refused too
    assert refused(state(), 'SetTool("Long")', tools=tools).need == "tool"
    assert refused(state(probe=None), "GoTo(X(1))").need == "tool"
    assert refused(state(change_actions=()), 'ChangeTool("Short")',
                   tools=tools).need == "change-action"
    auto = ok(state(change_actions=(("Short", "MoveAuto", (10.0, 20.0, 400.0)),)),
              'ChangeTool("Short")', tools=tools)
    assert auto.after.tip_mm is None and auto.steps[0].end_mm.tolist() == [10, 20, 400]


def test_tool_names_with_angles_turn_the_head():
    p = ok(state(), 'SetTool("T1_A90B0")')
    (rot,) = p.steps
    assert isinstance(rot, Rotation) and rot.end_deg == (90.0, 0.0)
    assert p.after.tool == "T1_A90B0"
    assert ok(state(), 'SetTool("Probe1")').steps == ()


def test_changing_to_the_mounted_tool_moves_nothing_wherever_the_tip_is():
    # through the pivot and back rounds for about a third of all positions; a 'place'
    # step of the same tool at the same pose was then checked (and refused within
    # stop_mm: a probe left against a part could not even re-select its own tool)
    rng = np.random.default_rng(3)
    for tip in rng.uniform(40.0, 500.0, (40, 3)):
        s = state(tip_mm=tuple(float(v) for v in tip))
        for line in ('ChangeTool("Probe1")', 'SetTool("Probe1")'):
            p = ok(s, line)
            assert p.steps == (), (tip, line)
            assert p.after.tip_mm == s.tip_mm


def test_scan_on_line_ends_with_the_retract():
    p = ok(state(), "ScanOnLine(100,200,50,140,200,50,0,0,1,10)")
    assert p.scan is not None and len(p.scan.stations_mm) == 5
    kinds = [s.kind for s in p.steps]
    assert kinds[:2] == ["move", "search"] and kinds[-1] == "retract"
    assert set(kinds[2:-1]) == {"slide"}
    np.testing.assert_allclose(p.steps[-1].end_mm, [140, 200, 55])
    np.testing.assert_allclose(p.after.tip_mm, [140, 200, 55])
    with_scanpar = ok(state(scan=DEFAULT_PTMEAS.with_value("Retract", 10.0)),
                      "ScanOnLine(100,200,50,140,200,50,0,0,1,10)")
    np.testing.assert_allclose(with_scanpar.after.tip_mm, [140, 200, 62])


def test_scan_on_circle_follows_the_arc_within_the_chord_tolerance():
    p = ok(state(tip_mm=(150.0, 200.0, 100.0)),
           "ScanOnCircle(100,200,50,120,200,50,0,0,1,90,0,5)")
    assert p.scan is not None
    slides = [s for s in p.steps if isinstance(s, Segment) and s.kind == "slide"]
    for s in slides:  # every piece within 0.01 mm of the arc at radius 20 + 2
        mid = 0.5 * (s.start_mm + s.end_mm)
        assert 22.0 - math.hypot(mid[0] - 100, mid[1] - 200) <= 0.0101


@pytest.mark.parametrize("line", ["AlignPart(1,0,0,0,0,1,0)", "ReQualify()",
                                  "XX.Spin(3)", "Frobnicate()", "EnableUser()",
                                  "ScanInPlaneEndIsSphere(1,2,3,4,5,6,7,8,9,10,11,12,13,14)"])
def test_commands_whose_path_is_not_known_are_unpredictable(line):
    r = refused(state(), line)
    assert r.code == 8004 and r.need is None and r.command in line


def test_non_moving_commands_keep_the_state_and_setprop_sets_it():
    s = state()
    for line in ("Get(X(),Y(),Z())", "OnPtMeasReport(X(),Y(),Z(),IJK())", "IsHomed()"):
        p = ok(s, line)
        assert p.steps == () and p.after == s
    p = ok(s, "SetProp(Tool.PtMeasPar.Search(12),Tool.GoToPar.Speed(50),"
              "Tool.ScanPar.Retract.Act(4))")
    assert p.after.ptmeas.search_mm == 12.0 and p.after.gotopar.speed_mm_s == 50.0
    assert p.after.scan.retract_mm == 4.0
    assert ok(s, "LockAxis(Z)").after.locked_axes == frozenset({"Z"})


def test_state_rejects_non_finite_values():
    with pytest.raises(ValueError, match="tip_mm"):
        MachineState(tip_mm=(0.0, math.nan, 0.0))
    with pytest.raises(ValueError, match="finite"):
        CsyTransform((0.0, 0.0, 0.0), math.inf)
    with pytest.raises(ValueError, match="lo < hi"):
        Travel((0.0, 0.0, 0.0), (1.0, -1.0, 1.0))
