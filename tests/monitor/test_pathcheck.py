"""check-path: the demo program's verdicts, the CLI's output and exit codes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cmmvision.cli import run
from cmmvision.collision.engine import Engine
from cmmvision.collision.scene import load_scene
from cmmvision.collision.world import World
from cmmvision.ippdme.program import parse_program
from cmmvision.monitor.pathcheck import check_program, command_text, tool_angles

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "collision" / "demo"


def _rows(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def _same(got: dict, want: dict) -> None:
    assert set(got) == set(want), (got, want)
    for key, value in want.items():
        if isinstance(value, float):
            assert got[key] == pytest.approx(value, abs=2e-3), key
        elif isinstance(value, list):
            np.testing.assert_allclose(got[key], value, atol=2e-3, err_msg=key)
        elif isinstance(value, dict):
            _same(got[key], value)
        else:
            assert got[key] == value, key


def _same_closest(got: dict, want: dict) -> None:
    """Where a move's minimum clearance is attained along a stretch (a tip gliding
    parallel to a face or a hole's wall), the closest point is any point of it, and
    backends pick differently: then the tip's closest point on the same object must lie
    at the minimum clearance from the move (another part's is not compared coordinate
    by coordinate)."""
    g, w = got.get("closest"), want.get("closest")
    if not (g and w and g["probe_part"] == w["probe_part"] and g["object"] == w["object"]):
        return
    gp, wp = np.asarray(g["point_mm"]), np.asarray(w["point_mm"])
    if np.allclose(gp, wp, atol=2e-3):
        return
    if g["probe_part"] != "tip":  # (a stylus or body point: no simple distance to check)
        g["point_mm"] = w["point_mm"]
        return
    a, b = np.asarray(got["from_mm"]), np.asarray(got["to_mm"])
    t = float(np.clip((gp - a) @ (b - a) / max(float((b - a) @ (b - a)), 1e-12), 0.0, 1.0))
    r_tip = 2.0  # the demo probe's tip radius (tp20-std: 4 mm ball)
    assert float(np.linalg.norm(gp - (a + t * (b - a)))) - r_tip == pytest.approx(
        want["min_clearance_mm"], abs=2e-3)
    g["point_mm"] = w["point_mm"]


def test_check_path_demo_matches_expected_verdicts(capsys):
    code = run(["-q", "check-path", "--json", str(DEMO / "scene.toml"),
                str(DEMO / "inspection.prg"), "--start", "350,500,200"])
    assert code == 1
    got = _rows(capsys.readouterr().out)
    want = _rows((DEMO / "expected.jsonl").read_text())
    assert len(got) == len(want)
    for g, w in zip(got, want):
        _same_closest(g, w)
        _same(g, w)
    assert got[-1] == {"summary": True, "moves": 26, "clear": 20, "warn": 3, "collision": 3}
    by_line = {r["line"]: r for r in got if "line" in r}
    wall = by_line[22]  # straight through the bracket's 1 mm wall
    assert wall["contact"]["object"] == "bracket" and wall["contact"]["fraction"] == \
        pytest.approx(18.0 / 40.0, abs=1e-4)
    ram = by_line[39]  # the ram, not the probe, hits the riser block
    assert ram["contact"]["probe_part"] == "ram" and ram["contact"]["object"] == "riser-block"
    probe = by_line[10]  # PtMeas of the pocket floor: the intended touch is clear
    assert probe["status"] == "clear" and probe["target"] == "bracket"
    np.testing.assert_allclose(probe["touch_mm"], [315.0, 500.0, 37.0], atol=1e-3)


def test_check_path_out_file_and_rerun_recording(tmp_path, capsys, check_recording):
    out = tmp_path / "report.jsonl"
    rrd = tmp_path / "path.rrd"
    prg = tmp_path / "p.prg"
    prg.write_text("GoTo(X(350), Y(500), Z(150))\n00007 GoTo(X(150), Y(300), Z(60))\n")
    code = run(["-q", "check-path", "--json", str(DEMO / "scene.toml"), str(prg), "--start",
                "150,300,120", "--out", str(out), "--rerun", str(rrd)])
    assert code == 1
    printed = capsys.readouterr().out
    assert out.read_text() == printed
    rows = _rows(printed)
    assert [r.get("status") for r in rows[:2]] == ["clear", "collision"]
    assert rows[1]["line"] == 2 and rows[1]["command"] == "GoTo(X(150), Y(300), Z(60))"
    rec = check_recording(rrd, "check-path")
    assert rec.has("world/objects/bracket") and rec.has("world/probe/tip")
    assert rec.has("world/moves/00000") and rec.has("world/moves/00001")
    assert rec.has("world/contacts") and "move" in rec.timelines
    assert any("collision" in t for _, _, t in rec.texts)
    # replay --summary: the clearance of the move let through and the collision
    from cmmvision.viz.replay import summarize_recording

    s = summarize_recording(rrd)
    assert s.clearances["move"].count == 1 and s.clearances["refused"].count == 1
    assert s.min_clearance_mm == pytest.approx(rows[0]["min_clearance_mm"], abs=1e-4)
    assert s.clearances["refused"].min_mm == pytest.approx(rows[1]["min_clearance_mm"] or 0.0)


def test_check_path_text_table_without_json_and_the_same_report_file(tmp_path, capsys):
    prg = tmp_path / "p.prg"
    prg.write_text("GoTo(X(350), Y(500), Z(150))\n00007 GoTo(X(150), Y(300), Z(60))\n")
    out = tmp_path / "report.jsonl"
    code = run(["check-path", str(DEMO / "scene.toml"), str(prg), "--start", "150,300,120",
                "--out", str(out), "-q"])
    assert code == 1
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["line", "status", "clearance_mm", "nearest", "command"]
    assert lines[2].split()[:2] == ["1", "clear"]
    assert lines[3].split()[:4] == ["2", "collision", "0.0000", "pin"]
    assert lines[-1] == "2 moves: 1 clear, 0 warn, 1 collision"
    rows = _rows(out.read_text())  # --out holds the JSON report whatever stdout shows
    assert [r.get("status") for r in rows[:2]] == ["clear", "collision"]
    assert rows[-1]["summary"] is True


def test_check_path_clear_program_exits_zero(tmp_path, capsys):
    prg = tmp_path / "ok.prg"
    prg.write_text("// nothing near\nGoTo(X(100), Y(800), Z(300))\n"
                   "SetProp(Tool.GoToPar.Speed(50))\n")
    code = run(["-q", "check-path", "--json", str(DEMO / "scene.toml"), str(prg), "--start",
                "100,800,200"])
    assert code == 0
    rows = _rows(capsys.readouterr().out)
    assert rows[-1] == {"summary": True, "moves": 1, "clear": 1, "warn": 0, "collision": 0}


@pytest.mark.parametrize(("args", "message"), [
    (["--start", "1,2"], "--start"),
    (["--start", "a,b,c"], "--start"),
])
def test_check_path_bad_start_exits_two(tmp_path, capsys, args, message):
    prg = tmp_path / "p.prg"
    prg.write_text("GoTo(X(1))\n")
    code = run(["check-path", str(DEMO / "scene.toml"), str(prg), *args])
    assert code == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_check_path_bad_program_and_scene_exit_two(tmp_path, capsys):
    prg = tmp_path / "bad.prg"
    prg.write_text("GoTo(X(1))\nGoTo(X(1)\n")
    assert run(["check-path", str(DEMO / "scene.toml"), str(prg), "--start", "0,0,0"]) == 2
    err = capsys.readouterr().err
    assert "line 2" in err and str(prg) in err
    prg.write_text("PtMeas(IJK(0, 0, 1))\n")
    assert run(["check-path", str(DEMO / "scene.toml"), str(prg), "--start", "0,0,300"]) == 2
    assert "line 1" in capsys.readouterr().err
    scene = tmp_path / "scene.toml"
    scene.write_text("[safety]\nstop = 1\n")
    prg.write_text("GoTo(X(1))\n")
    assert run(["check-path", str(scene), str(prg), "--start", "0,0,0"]) == 2
    assert "[safety].stop" in capsys.readouterr().err


def test_check_program_head_rotation_swings_the_tip_about_the_pivot():
    scene = load_scene(DEMO / "scene.toml")
    engine = Engine(World.from_scene(scene))
    steps = parse_program("GoTo(Tool.A(90), Tool.B(90))\nGoTo(Tool.A(0), Tool.B(0), Z(400))\n")
    report = check_program(engine, steps, [100.0, 800.0, 300.0])
    first, second = report.moves
    # pivot (100, 800, 410) stays; u = (1, 0, 0): the tip swings to pivot - 110 u
    np.testing.assert_allclose(first.to_mm, [-10.0, 800.0, 410.0], atol=1e-9)
    assert first.status == "clear" and first.extra["head_angles_deg"] == [90.0, 90.0]
    np.testing.assert_allclose(second.to_mm, [100.0, 800.0, 400.0], atol=1e-9)


def test_check_program_rotation_into_the_table_is_a_collision():
    scene = load_scene(DEMO / "scene.toml")
    engine = Engine(World.from_scene(scene))
    # horizontal stylus low over the empty table, then index it down: the tip
    # swings below z = 0
    steps = parse_program('SetTool("A90B0")\nGoTo(X(100), Y(800), Z(40))\nSetTool("A0B0")\n')
    report = check_program(engine, steps, [100.0, 800.0, 300.0])
    assert [m.status for m in report.moves] == ["clear", "clear", "collision"]
    hit = report.moves[2].contact
    assert hit is not None and hit.object == "table" and 0.0 < hit.fraction < 1.0


def test_command_text_and_tool_angles():
    assert command_text("00012 GoTo(X(10),Y(20))  ") == "GoTo(X(10),Y(20))"
    assert command_text("GoTo(X(1))") == "GoTo(X(1))"
    assert tool_angles("T1_A90B-90") == (90.0, -90.0)
    assert tool_angles("Probe_A_45_B_7.5") == (45.0, 7.5)
    assert tool_angles("Probe1") is None


def test_check_program_travel_limits_and_home_without_machine(tmp_path):
    scene = load_scene(DEMO / "scene.toml")
    engine = Engine(World.from_scene(scene))
    # the pivot (tip + 110 mm) may rise to z = 690: a tip at z = 600 is beyond
    report = check_program(engine, parse_program("GoTo(X(100), Y(800), Z(600))\n"),
                           [100.0, 800.0, 500.0])
    move = report.moves[0]
    assert move.status == "collision" and move.extra["reason"] == "outside the machine's travel"
    assert move.contact.object == "travel-limits"
    assert move.contact.fraction == pytest.approx(80.0 / 100.0, abs=1e-6)
    bare = tmp_path / "scene.toml"
    bare.write_text('[[object]]\nname = "b"\nbox_mm = [10.0, 10.0, 10.0]\n'
                    'translation_mm = [0.0, 0.0, 5.0]\n')
    e2 = Engine(World.from_scene(load_scene(bare)))
    r2 = check_program(e2, parse_program("Home()\nGoTo(Z(5000))\n"), [0.0, 0.0, 100.0])
    # no home position known: Home is unpredictable (the guard refuses it, 8006); no travel
    home, far = r2.moves
    assert home.status == "unpredictable" and home.extra["code"] == 8006
    assert far.status == "clear" and r2.exit_code == 1
    # absurd coordinates are travel errors, answered at once (no hang)
    r3 = check_program(e2, parse_program("GoTo(X(1E+300),Y(300),Z(50))\n"), [0.0, 0.0, 100.0])
    assert r3.moves[0].status == "collision"
    assert r3.moves[0].extra["reason"] == "outside the machine's travel"


def test_check_path_reports_unpredictable_commands_and_exits_one(tmp_path, capsys):
    prg = tmp_path / "p.prg"
    prg.write_text("GoTo(X(100), Y(800), Z(300))\nAlignPart(1, 0, 0, 0, 0, 1, 0)\n"
                   "XX.Spin(3)\nPtMeas(X(100), Y(800), Z(250), IJK(1E-12, 0, 0))\n"
                   "GoTo(X(110), Y(800), Z(300))\n")
    code = run(["-q", "check-path", "--json", str(DEMO / "scene.toml"), str(prg), "--start",
                "100,800,200"])
    assert code == 1
    rows = _rows(capsys.readouterr().out)
    assert [r.get("status") for r in rows[:-1]] == ["clear", "unpredictable", "unpredictable",
                                                    "unpredictable", "clear"]
    assert [r.get("code") for r in rows[1:4]] == [8004, 8004, 1010]
    assert "AlignPart" in rows[1]["reason"] and rows[1]["to_mm"] is None
    assert rows[-1] == {"summary": True, "moves": 5, "clear": 2, "warn": 0, "collision": 0,
                        "unpredictable": 3}


def test_check_program_scene_travel_and_declared_tools(tmp_path):
    probe = tmp_path / "short.toml"
    probe.write_text("tip_diameter_mm = 2.0\nstylus_length_mm = 20.0\n"
                     "stylus_diameter_mm = 1.5\nbody_length_mm = 40.0\n"
                     "body_diameter_mm = 20.0\n")
    scene_file = tmp_path / "scene.toml"
    scene_file.write_text(
        "[machine]\ntravel_mm = [[-50, 750], [-50, 1050], [-700, 400]]\n"
        "home_mm = [0.0, 0.0, 500.0]\nhead_index_deg = 15.0\n"
        '[[tool]]\nname = "Short"\nfile = "short.toml"\n'
        '[[tool]]\nname = "Inline"\ntip_diameter_mm = 3.0\nstylus_length_mm = 30.0\n'
        '[[object]]\nname = "b"\nbox_mm = [10.0, 10.0, 10.0]\n'
        "translation_mm = [0.0, 0.0, 5.0]\n")
    scene = load_scene(scene_file)
    assert [n for n, _ in scene.tools] == ["Short", "Inline"]
    engine = Engine(World.from_scene(scene))
    report = check_program(engine, parse_program(
        'GoTo(Z(450))\nChangeTool("Short")\nGoTo(X(100))\nChangeTool("Other")\n'
        "GoTo(Tool.A(20))\nHome()\n"), [0.0, 0.0, 300.0], scene=scene)
    up, change, goto, other, turn, home = report.moves
    assert up.status == "collision" and up.extra["reason"] == "outside the machine's travel"
    assert change.status == "clear"  # mounted at the same pivot: a pose check
    # the short tool's tip hangs 50 mm higher at the same pivot (110 - 60)
    np.testing.assert_allclose(change.to_mm, [0.0, 0.0, 350.0])
    assert goto.status == "clear"
    assert other.status == "unpredictable" and "no known geometry" in other.extra["reason"]
    assert turn.extra["head_angles_deg"] == [15.0, 0.0]  # 20 deg indexes to 15
    a = np.radians(15.0)  # the tip below the home pivot at A = 15: u = (0, -sin A, cos A)
    np.testing.assert_allclose(home.to_mm, [0.0, 60.0 * np.sin(a), 500.0 - 60.0 * np.cos(a)],
                               atol=1e-9)
