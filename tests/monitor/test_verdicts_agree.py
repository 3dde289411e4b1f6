"""check-path and the guard judge the same programs the same, move by move.

Both plan with the one motion model (:func:`cmmvision.motion.plan`) and check with
:func:`cmmvision.monitor.plancheck.check_plan`; here each program runs once through
``check_program`` and once through a guard (in-memory transport) in front of the
virtual CMM on the demo cell, and the verdicts are compared line by line: clear,
warn, collision, and the refusals (a target outside the travel, a path that cannot
be predicted, a bad number) with the same I++ code.  The guard-driven client sends
``ClearAllErrors()`` after each refusal, as a measuring program's operator would;
a refused move does not run, so the programs put moves the guard refuses where the
next verdict does not depend on where the machine is.
"""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import pytest

from cmmvision.collision.engine import Engine
from cmmvision.collision.scene import load_scene
from cmmvision.collision.world import World
from cmmvision.ippdme.program import parse_program
from cmmvision.ippdme.server import IppServer
from cmmvision.ippdme.transport import MemoryNetwork
from cmmvision.monitor.guard import Guard
from cmmvision.monitor.pathcheck import check_program
from cmmvision.virtualcmm import VirtualCMM

REPO = Path(__file__).resolve().parents[2]
SCENE = REPO / "collision" / "demo" / "scene.toml"
DEMO_PROGRAM = (REPO / "collision" / "demo" / "demo.prg").read_text()

A40 = math.radians(40.0)
PROGRAMS = {
    "demo": DEMO_PROGRAM,
    # the blind hole's bottom (8 mm deep, the stylus down the hole: clear, not warn), the
    # pocket floor behind the 1 mm wall, a close pass above the bracket (warn), a search
    # that reaches past the nominal point to the bottom (the machine stops at the touch,
    # 5 mm beyond), and last a move straight through the 1 mm wall (collision)
    "probing": """\
StartSession()
Home()
SetProp(Tool.PtMeasPar.Approach(3), Tool.PtMeasPar.Search(8), Tool.PtMeasPar.Retract(3))
GoTo(X(395), Y(500), Z(120))
PtMeas(X(395), Y(500), Z(45), IJK(0, 0, 1))
GoTo(X(395), Y(500), Z(120))
GoTo(X(315), Y(500), Z(120))
PtMeas(X(315), Y(500), Z(35), IJK(0, 0, 1))
GoTo(X(315), Y(500), Z(120))
GoTo(X(320), Y(535), Z(120))
GoTo(Z(78.5))
GoTo(X(395), Y(500), Z(120))
PtMeas(X(395), Y(500), Z(50), IJK(0, 0, 1))
GoTo(X(395), Y(500), Z(120))
GoTo(X(270), Y(500), Z(120))
GoTo(X(270), Y(500), Z(50))
GoTo(X(310), Y(500), Z(50))
EndSession()
""",
    # AlignTool and GoTo(Tool.A/B) to angles the head cannot reach: it indexes to 7.5 deg
    "head": f"""\
StartSession()
Home()
GoTo(X(300), Y(800), Z(300))
AlignTool(0, {-math.sin(A40):.12f}, {math.cos(A40):.12f}, 0)
GoTo(X(300), Y(800), Z(250))
GoTo(Tool.A(44), Tool.B(91))
GoTo(X(250), Y(800), Z(250))
AlignTool(0, 0, 1, 0)
GoTo(Tool.B(0))
GoTo(X(300), Y(700), Z(300))
EndSession()
""",
    # a part coordinate system at the bracket: the blind hole probed in part coordinates
    "csy": """\
StartSession()
Home()
SetCsyTransformation(PartCsy, -350, -500, -15, 0, 0, 0)
SetCoordSystem(PartCsy)
GoTo(X(0), Y(0), Z(150))
GoTo(X(45), Y(0), Z(105))
PtMeas(X(45), Y(0), Z(30), IJK(0, 0, 1))
GoTo(X(45), Y(0), Z(105))
SetCsyTransformation(PartCsy, -500, 350, -15, 0, 90, 0)
GoTo(X(0), Y(-45), Z(105))
PtMeas(X(0), Y(-45), Z(30), IJK(0, 0, 1))
GoTo(X(0), Y(-45), Z(135))
SetCoordSystem(MachineCsy)
GoTo(X(395), Y(500), Z(150))
EndSession()
""",
    # what neither may pass: absurd and non-finite numbers, directions that overflow or
    # vanish, targets outside the travel, unpredictable commands
    "refusals": """\
StartSession()
Home()
GoTo(X(200), Y(300), Z(200))
GoTo(X(1E+300), Y(300), Z(50))
PtMeas(X(200), Y(300), Z(50), IJK(1E+200, 0, 0))
PtMeas(X(200), Y(300), Z(50), IJK(0, 0, 0))
GoTo(X(200), Y(300), Z(650))
AlignPart(1, 0, 0, 0, 0, 1, 0)
ReQualify()
XX.Spin(3)
GoTo(X(250), Y(300), Z(200))
EndSession()
""",
}


def _canonical_path(row: dict) -> str:
    if row["status"] == "collision" and row.get("reason") == "outside the machine's travel":
        return "refused 1008"
    if row["status"] == "unpredictable":
        return "refused unpredictable" if row["code"] in (8004, 8007) else \
            f"refused {row['code']}"
    return row["status"]


def _canonical_guard(entry: dict) -> str:
    status = entry["status"]
    if status in ("refused", "mirrored"):
        code = entry.get("code")
        return "refused unpredictable" if code in (8004, 8007) else f"refused {code}"
    return status


def through_check_path(text: str, start: tuple[float, float, float]) -> dict[int, str]:
    scene = load_scene(SCENE)
    engine = Engine(World.from_scene(scene))
    report = check_program(engine, parse_program(text), start, scene=scene)
    return {m.line: _canonical_path(m.to_json()) for m in report.moves}


async def through_guard(text: str, log: Path) -> tuple[dict[int, str], list[str]]:
    """Each line to the guard (in memory) in front of the virtual CMM; the verdicts from
    the guard's decision log, and every CMM error seen by the client."""
    scene = load_scene(SCENE)
    net = MemoryNetwork()
    cmm = VirtualCMM(scene, speed_factor=2000.0)
    server = IppServer(cmm)
    await net.start_server(server.handle, "cmm")
    guard = Guard(World.from_scene(scene), cmm=lambda: net.open_connection("cmm"),
                  log_path=log)
    await net.start_server(guard.handle, "guard")
    client = await net.open_connection("guard")
    tags: dict[str, int] = {}
    errors: list[str] = []
    n = 0

    async def send(line: str) -> list[str]:
        nonlocal n
        n += 1
        tag = f"{n:05d}"
        await client.write_line(f"{tag} {line}")
        out = []
        while True:
            got = await asyncio.wait_for(client.read_line(), 30)
            out.append(got)
            if got.startswith(f"{tag} %"):
                return out

    try:
        for step in parse_program(text):
            line = text.splitlines()[step.line - 1].strip()  # as written (1E+300 too)
            tags[f"{n + 1:05d}"] = step.line
            got = await send(line)
            bad = [g for g in got if " ! " in g]
            errors += [g for g in bad if "Error(3, 2504" in g or "Error(3, 1006" in g]
            if bad:
                await send("ClearAllErrors()")
    finally:
        await client.aclose()
        guard.close()
    verdicts: dict[int, str] = {}
    for raw in log.read_text().splitlines():
        entry = json.loads(raw)
        if entry["tag"] in tags:
            verdicts[tags[entry["tag"]]] = _canonical_guard(entry)
    return verdicts, errors


@pytest.mark.parametrize("name", sorted(PROGRAMS))
def test_check_path_and_guard_give_the_same_verdict_move_by_move(name, tmp_path):
    text = PROGRAMS[name]
    home_tip = (0.0, 0.0, 690.0 - load_scene(SCENE).probe.total_length_mm)
    offline = through_check_path(text, home_tip)  # the virtual CMM starts at Home
    online, errors = asyncio.run(through_guard(text, tmp_path / "decisions.jsonl"))
    assert offline, "the program has moves"
    assert online == offline, "\n".join(
        f"line {k}: check-path {offline.get(k)}, guard {online.get(k)}"
        for k in sorted(set(offline) | set(online)) if offline.get(k) != online.get(k))
    assert not errors, errors  # nothing the guard let through crashed or lost the surface


def test_the_programs_cover_what_the_issue_names():
    """Not vacuous: the verdicts compared include each kind."""
    home_tip = (0.0, 0.0, 690.0 - load_scene(SCENE).probe.total_length_mm)
    seen = set()
    for text in PROGRAMS.values():
        seen |= set(through_check_path(text, home_tip).values())
    assert {"clear", "warn", "collision", "refused 1008", "refused 509", "refused 1010",
            "refused unpredictable"} <= seen, seen
