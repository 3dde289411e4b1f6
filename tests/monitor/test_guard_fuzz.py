"""Differential fuzzing of the guard (issue 11, deliverable 7): the short campaign.

Programs from :mod:`cmmvision.testing.fuzz` are played through the guard in front
of the virtual CMM of the demo's true cell, in memory.  The long campaign is
``benchmarks/bench_fuzz.py``.  Here:

* the oracle judges known refusals right (a move into the pin would crash; a
  control move far from everything passes);
* the demo's own program with real clients' habits: no crash, no hang, and the
  only refusals are of moves the CMM would crash on (no false refusal);
* random programs (hypothesis, derandomized): no 2504 ever, every command
  answered, no control move refused;
* realistic generated inspections (``FuzzRunner.realistic``: clean when the
  virtual CMM runs them alone) are never refused.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cmmvision.testing.fuzz import (
    CONTROL_FAR_MM,
    FuzzRunner,
    Program,
    RngSource,
    Step,
    demo_program,
    generate_program,
)


@pytest.fixture(scope="module")
def runner() -> Iterator[FuzzRunner]:
    r = FuzzRunner()
    yield r
    r.close()


class HypothesisSource:
    """The generator's choices drawn by hypothesis (so a failing program shrinks)."""

    def __init__(self, data: st.DataObject) -> None:
        self.data = data

    def integer(self, lo: int, hi: int) -> int:
        return int(self.data.draw(st.integers(lo, hi)))

    def real(self, lo: float, hi: float) -> float:
        return float(self.data.draw(st.floats(lo, hi, allow_nan=False, allow_infinity=False)))


def _steps(*bodies: str) -> tuple[Step, ...]:
    return tuple(Step("cmd", b) for b in bodies)


def test_fuzz_oracle_judges_a_crash_and_passes_a_control_move(runner: FuzzRunner) -> None:
    # the pin stands at (150, 300), 80 mm high: the descent onto it is refused and the
    # virtual CMM alone would crash; the control move afterwards goes far from everything
    program = Program((), _steps("StartSession()", "Home()",
                                 "GoTo(X(150), Y(300), Z(150))", "GoTo(X(150), Y(300), Z(60))",
                                 "ClearAllErrors()")
                      + (Step("control", "7"), Step("cmd", "EndSession()")))
    r = runner.run(program)
    assert not r.failures, r.report()
    assert [x.command for x in r.refusals] == ["00004 GoTo(X(150), Y(300), Z(60))"], r.report()
    refusal = r.refusals[0]
    assert refusal.verdict == "crash" and "pin" in refusal.detail and not refusal.false
    assert r.controls == 1 and not r.control_refusals
    control = [ln for ln in r.transcript if ln.startswith("> ") and "GoTo" in ln][-1]
    tag = control[2:7]
    assert f"< {tag} %" in r.transcript and not any(
        ln.startswith(f"< {tag} !") for ln in r.transcript), r.report()
    assert CONTROL_FAR_MM > runner.cell.scene.safety.stop_mm


def test_fuzz_scan_whose_stylus_lands_on_a_clamp_is_refused_and_would_crash(
        runner: FuzzRunner) -> None:
    # F11: a horizontal stylus, a ScanOnLine whose tip misses the clamp's edge while the
    # stylus lies over its top.  The implicit PtMeas finds no surface and searches on to
    # S: the stylus lands on the clamp.  The guard refuses it, and the virtual CMM alone
    # crashes on it (it once answered 1006 without the search: a "false refusal")
    program = Program(("StartSession()", "Home()", 'ChangeTool("Probe1")',
                       "GoTo(X(184.783), Y(654.008), Z(439.146))", "EndSession()"),
                      _steps("StartSession()", "ClearAllErrors()",
                             "OnPtMeasReport(X(), Y(), Z(), IJK())",
                             "GoTo(Tool.A(90), Tool.B(84))",
                             "ScanOnLine(459, 557.278, 75.0, 458.760, 578.835543747648, 75,"
                             " 0, 0, 1, 9.851)"))
    r = runner.run(program)
    assert not r.failures, r.report()
    assert [x.code for x in r.refusals] == [8001], r.report()
    refusal = r.refusals[0]
    assert "stylus would hit clamp" in refusal.reason, r.report()
    assert refusal.verdict == "crash" and "clamp" in refusal.detail, r.report()


def test_fuzz_head_rotation_after_a_tool_change_is_planned_with_the_new_tool(
        runner: FuzzRunner) -> None:
    # found by the long campaign: after SetTool("NoTool") an AlignTool's end was tracked
    # with the scene probe's length (the tip 110 mm off), so the next head rotation was
    # refused as outside the travel (1008) although the virtual CMM runs it
    program = Program((), _steps("StartSession()", "Home()",
                                 "GoTo(X(580.5515), Y(158.2427), Z(563.1922))",
                                 'SetTool("NoTool")', "AlignTool(0, -1, 0.0, 180)",
                                 "GoTo(Tool.A(52), Tool.B(-127.5))", "EndSession()"))
    r = runner.run(program)
    assert not r.failures, r.report()
    assert not r.refusals, r.report()


def test_fuzz_align_tool_to_the_head_limit_keeps_the_models_angles(
        runner: FuzzRunner) -> None:
    # found by the long campaign (seed 204): AlignTool(0, 0, -1) turns the head to A 115
    # at the top of the travel; its answer "(0, 0.906308, -0.422618)" reads as A
    # 114.99998, and the next GoTo's pivot came out 0.00002 mm above the travel (1008)
    program = Program(("StartSession()", "Home()",
                       "SetCsyTransformation(PartCsy, 197.971, 84.286, 12.418, 0, 90, 0)",
                       "SetCoordSystem(PartCsy)", "EndSession()"),
                      (Step("cmd", "StartSession()"), Step("cmd", "ClearAllErrors()"),
                       Step("cmd", "Home()"),
                       Step("cmd", "AlignTool(0.000, 0.0, -1.000, 0.0)", "none"),
                       Step("cmd", "GoTo(Y(-247.6888143414787))"),
                       Step("cmd", "EndSession()")))
    r = runner.run(program)
    assert not r.failures, r.report()
    assert not r.refusals, r.report()


@pytest.mark.parametrize("seed", range(6))
def test_fuzz_demo_program_with_client_habits_has_no_false_refusal(runner: FuzzRunner,
                                                                    seed: int) -> None:
    r = runner.run(demo_program(RngSource(np.random.default_rng([7, seed]))), seed)
    assert not r.failures, r.report()
    # the true cell has a clamp the CAD lacks: the descent beside the plate is refused, and
    # the virtual CMM alone would crash there; nothing else is refused
    assert r.refusals, r.report()
    assert all(x.verdict == "crash" for x in r.refusals), r.report()
    assert all("clamp-extra" in x.detail for x in r.refusals), r.report()


_FUZZ = settings(max_examples=20, derandomize=True, deadline=None, database=None,
                 suppress_health_check=[HealthCheck.too_slow,
                                        HealthCheck.function_scoped_fixture,
                                        HealthCheck.data_too_large])


@_FUZZ
@given(data=st.data())
def test_fuzz_random_programs_never_refuse_a_control_move(runner: FuzzRunner,
                                                          data: st.DataObject) -> None:
    # a control move: computed at rest from the CMM's true state, at least CONTROL_FAR_MM
    # from everything along its path, with a tool the guard knows
    program = generate_program(HypothesisSource(data), runner.cell, max_steps=10)
    r = runner.run(program)
    assert not r.control_refusals, r.report()


@_FUZZ
@given(data=st.data())
def test_fuzz_random_programs_never_crash_or_hang(runner: FuzzRunner,
                                                  data: st.DataObject) -> None:
    program = generate_program(HypothesisSource(data), runner.cell, max_steps=10)
    r = runner.run(program)
    assert not r.crashes, r.report()
    assert not r.hangs, r.report()


@pytest.mark.parametrize("seed", range(3))
def test_fuzz_realistic_inspections_are_never_refused(runner: FuzzRunner, seed: int) -> None:
    # programs the virtual CMM alone runs without any error, every move 2 mm from
    # everything (a PtMeas: its shank may pass a wall at 0.25 mm), with clients' habits
    program = runner.realistic(RngSource(np.random.default_rng([11, seed])), features=4)
    assert sum(s.body.startswith("PtMeas") for s in program.steps) >= 2, program.listing()
    r = runner.run(program, seed)
    assert not r.failures, r.report()
    assert not r.refusals, r.report()
