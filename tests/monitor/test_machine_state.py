"""MachineState: position, coordinate systems, tools and probing followed from traffic."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cmmvision.collision.probe import head_direction
from cmmvision.ippdme.program import nist_data_dir, read_nist_records
from cmmvision.ippdme.protocol import parse_command, parse_response
from cmmvision.monitor.machine_state import (
    CsyTransform,
    MachineState,
    ProbingDistances,
    head_angles_from_vector,
)

NIST = nist_data_dir() or Path("ippdme-nist-not-found")
FILES = NIST / "testSuiteUtilities" / "I++test_files"


def feed(state: MachineState, cmd_line: str, *responses: str) -> None:
    """Pass one command and its responses (tag prefixed automatically)."""
    cmd = parse_command(cmd_line, strict=False)
    state.command(cmd)
    for r in ("&", *responses, "%"):
        state.response(parse_response(r if r[:5].isdigit() or r[:1] == "E" and r[1:5].isdigit()
                                      else f"{cmd.tag} {r}"))


def test_csy_transform_matches_nist_formula() -> None:
    t = CsyTransform((1.0, 0.0, 0.0), 90.0, 0.0, 0.0)
    # NIST SetCsyTransformation.res: machine (2, 3, 4) -> (3, 4, -3)
    np.testing.assert_allclose(t.from_machine([2, 3, 4]), [3, 4, -3], atol=1e-12)
    np.testing.assert_allclose(t.to_machine([3, 4, -3]), [2, 3, 4], atol=1e-12)
    rng = np.random.default_rng(4)
    for _ in range(20):
        t = CsyTransform(tuple(rng.uniform(-100, 100, 3)), *rng.uniform(0, 180, 3))
        m = t.matrix
        np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(m) == pytest.approx(1.0)
        p = rng.uniform(-500, 500, 3)
        np.testing.assert_allclose(t.to_machine(t.from_machine(p)), p, atol=1e-9)


@pytest.mark.skipif(not FILES.is_dir(), reason="shared/ippdme-nist is absent")
def test_state_predicts_nist_get_answers_after_csy_changes() -> None:
    """Replay SetCsyTransformation.prg/.res: every predicted Get matches NIST's answer.

    NIST's simulated answers for MoveableMachineCsy ignore its transformation
    (a known inconsistency of that .res), so those records are skipped.
    """
    cmds = read_nist_records(FILES / "SetCsyTransformation.prg")
    res = [parse_response(r) for r in read_nist_records(FILES / "SetCsyTransformation.res")]
    state = MachineState()
    checked = 0
    by_tag: dict[str, list] = {}
    for r in res:
        by_tag.setdefault(r.tag, []).append(r)
    for line in cmds:
        cmd = parse_command(line)
        if cmd.name == "Get" and state.position_known and state.csy != "MoveableMachineCsy":
            predicted = state.position_active_mm()
            data = [r for r in by_tag[cmd.tag] if r.kind == "#"][0]
            got = [data.item(a).value() for a in ("X", "Y", "Z")]
            np.testing.assert_allclose(predicted, got, atol=1e-4, err_msg=line)
            checked += 1
        state.command(cmd)
        for r in by_tag.pop(cmd.tag):
            if r.kind == "#" and state.csy == "MoveableMachineCsy":
                continue  # NIST's answer here ignores the transformation
            state.response(r)
    assert checked >= 10


def test_goto_target_keeps_unnamed_axes_in_the_active_csy() -> None:
    s = MachineState()
    feed(s, "00001 Get(X(), Y(), Z())", "# X(10), Y(20), Z(30)")
    assert s.position_known and s.position_source == "Get"
    feed(s, "00002 SetCsyTransformation(PartCsy, 100, 0, 0, 0, 0, 90)")
    feed(s, "00003 SetCoordSystem(PartCsy)")
    cur = s.position_active_mm()
    target, ab = s.goto_target(parse_command("00004 GoTo(Z(5))"))
    np.testing.assert_allclose(s.from_machine(target), [cur[0], cur[1], 5.0], atol=1e-9)
    feed(s, "00004 GoTo(Z(5))")
    np.testing.assert_allclose(s.position_mm, target, atol=1e-9)
    assert ab == (0.0, 0.0)


def test_position_unknown_after_abort_motion_error_enable_user_and_tool_change() -> None:
    s = MachineState()
    assert not s.position_known and "no position" in s.unknown_reason
    feed(s, "00000 StartSession()".replace("00000", "09999"))
    feed(s, "00001 Get(X(), Y(), Z())", "# X(1), Y(2), Z(3)")
    s.abort()
    assert not s.position_known and "AbortE" in s.unknown_reason
    feed(s, "00002 Get(X(), Y(), Z())", "# X(1), Y(2), Z(3)")
    feed(s, "00003 GoTo(X(50))", '! Error(3, 2504, "GoTo", "Collision")')
    assert not s.position_known and "2504" in s.unknown_reason
    assert s.server_error
    feed(s, "00004 ClearAllErrors()")
    assert not s.server_error
    feed(s, "00005 Get(X(), Y(), Z())", "# X(1), Y(2), Z(3)")
    # an error raised before motion keeps the position
    feed(s, "00006 GoTo(X(1e6))",
         '! Error(3, 1008, "GoTo", "Target position out of machine volume")')
    np.testing.assert_allclose(s.position_mm, [1, 2, 3])
    feed(s, "00007 EnableUser()")
    assert not s.position_known and s.user_enabled
    s.response(parse_response("E0001 # X(4), Y(5), Z(6)"))  # not a daemon: ignored
    assert not s.position_known
    feed(s, "E0002 OnMoveReportE(Time(0.1), X(), Y(), Z())")
    s.response(parse_response("E0002 # X(4), Y(5), Z(6)"))
    np.testing.assert_allclose(s.position_mm, [4, 5, 6])
    feed(s, '00008 ChangeTool("Probe2")')
    assert s.tool == "Probe2" and not s.position_known and not s.probing.known


def test_probing_distances_from_setprop_getprop_and_reset_on_tool_change() -> None:
    s = MachineState()
    feed(s, "00001 SetProp(Tool.PtMeasPar.Approach(5), Tool.PtMeasPar.Search(9))")
    assert s.probing == ProbingDistances(5.0, 9.0, None)
    feed(s, "00002 GetProp(Tool.PtMeasPar.Retract())", "# Tool.PtMeasPar.Retract(2)")
    assert s.probing.known and s.probing.retract_mm == 2.0
    feed(s, "00003 SetProp(FoundTool.PtMeasPar.Approach(50))")  # another tool: no change
    assert s.probing.approach_mm == 5.0
    feed(s, "00004 SetProp(Tool.PtMeasPar.Approach(5000))",
         '! Error(1, 0504, "SetProp", "Argument out of range")')
    assert not s.probing.known  # clamped to an unknown value
    feed(s, "00005 SetProp(Tool.PtMeasPar.Approach(3), Tool.PtMeasPar.Search(4), "
            "Tool.PtMeasPar.Retract(1))")
    assert s.probing.known
    feed(s, '00006 SetTool("RefTool")')
    assert not s.probing.known


def test_position_after_ptmeas_is_the_retract_from_the_result() -> None:
    s = MachineState()
    feed(s, "00001 SetProp(Tool.PtMeasPar.Approach(5), Tool.PtMeasPar.Search(9), "
            "Tool.PtMeasPar.Retract(2))")
    feed(s, "00002 Get(X(), Y(), Z())", "# X(0), Y(0), Z(100)")
    feed(s, "00003 PtMeas(X(0), Y(0), Z(10), IJK(0, 0, 1))", "# X(0.1), Y(0), Z(11.4)")
    np.testing.assert_allclose(s.position_mm, [0.1, 0, 13.4])
    assert s.position_source == "PtMeas result + retract"


def test_session_reports_daemons_and_home() -> None:
    s = MachineState(home_tip_mm=[0.0, 0.0, 700.0])
    feed(s, "00001 StartSession()")
    assert s.in_session
    feed(s, "00002 OnPtMeasReport(X(), Y(), Z(), IJK())")
    assert s.ptmeas_report == ("X", "Y", "Z", "IJK")
    feed(s, "E0003 OnMoveReportE(Time(1), X(), Y(), Z())")
    assert "E0003" in s.daemons
    feed(s, "00004 StopDaemon(E0003)")
    assert not s.daemons
    feed(s, "00005 Home()")
    assert s.homed and s.position_source == "Home"
    np.testing.assert_allclose(s.position_mm, [0, 0, 700])
    feed(s, "00006 IsHomed()", "# IsHomed(0)")
    assert s.homed is False
    feed(s, "00007 EndSession()")
    assert not s.in_session
    s2 = MachineState()
    feed(s2, "00001 Home()")
    assert not s2.position_known and "home position" in s2.unknown_reason


def test_unsolicited_events_update_state() -> None:
    s = MachineState()
    s.response(parse_response("E0000 # GoTo(X(1), Y(2), Z(3))"))
    np.testing.assert_allclose(s.position_mm, [1, 2, 3])
    s.response(parse_response('E0000 # ChangeTool("Probe9")'))
    assert s.tool == "Probe9" and not s.position_known
    s.response(parse_response("E0000 # SetProp(Tool.PtMeasPar.Search(7))"))
    assert s.probing.search_mm == 7.0
    s.response(parse_response("E0000 # X(1), Y(2), Z(3)"))
    s.response(parse_response('E0000 ! Error(3, 0500, "Emergency", "Emergency stop")'))
    assert s.server_error and not s.position_known and "0500" in s.unknown_reason


def test_head_angles_round_trip_and_aligntool_answer() -> None:
    rng = np.random.default_rng(7)
    for _ in range(50):
        a, b = rng.uniform(1, 179), rng.uniform(-179, 179)
        a2, b2 = head_angles_from_vector(head_direction((a, b)))
        np.testing.assert_allclose(head_direction((a2, b2)), head_direction((a, b)), atol=1e-9)
    assert head_angles_from_vector([0, 0, 1]) == (0.0, 0.0)
    s = MachineState()
    feed(s, "00001 AlignTool(1, 0, 0, 0)", "# (1, 0, 0)")
    a, b = s.head_angles_deg
    np.testing.assert_allclose(head_direction((a, b)), [1, 0, 0], atol=1e-12)
    feed(s, "00002 GoTo(Tool.A(30), Tool.B(45))")
    assert s.head_angles_deg == (30.0, 45.0)


def test_locked_axes_keep_their_value_in_goto() -> None:
    s = MachineState()
    feed(s, "00001 StartSession()")
    feed(s, "00002 Get(X(), Y(), Z())", "# X(10), Y(20), Z(30)")
    feed(s, "00003 LockAxis(X(), Phi())")
    target, _ = s.goto_target(parse_command("00004 GoTo(X(100), Y(200), Z(300))"))
    np.testing.assert_allclose(target, [10, 200, 300])
    feed(s, "00005 EndSession()")
    feed(s, "00006 StartSession()")
    target, _ = s.goto_target(parse_command("00007 GoTo(X(100), Y(200), Z(300))"))
    np.testing.assert_allclose(target, [100, 200, 300])


def test_align_tool_answer_of_a_vertical_stylus_keeps_b() -> None:
    # the head does not turn B when the stylus points straight down: the model's reading
    s = MachineState()
    feed(s, "00001 GoTo(Tool.A(90), Tool.B(-90))")
    assert s.head_angles_deg == (90.0, -90.0)
    feed(s, "00002 AlignTool(0, 0, 1, 0)", "# (0, 0, 1)")
    assert s.head_angles_deg == (0.0, -90.0)
    feed(s, "00003 AlignTool(0, -1, 0, 0)", "# (0, -1, 0)")
    assert s.head_angles_deg == pytest.approx((90.0, 0.0))
