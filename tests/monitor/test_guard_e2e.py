"""End to end on loopback TCP: client -> guard -> virtual CMM.

* a program with a colliding move: the guard refuses exactly that move and
  the virtual CMM never reports 2504; without the guard it does;
* NIST's recorded client traffic replayed against the virtual CMM with and
  without the guard gives the same answers (apart from daemon reports,
  which depend on timing);
* the ``guard`` command itself, in front of a TCP virtual CMM.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import socket
import threading
from pathlib import Path
from typing import Any

import pytest

from cmmvision.cli import run as cli_run
from cmmvision.collision.probe import ProbeSpec
from cmmvision.collision.scene import load_scene
from cmmvision.collision.world import World
from cmmvision.exceptions import ConnectionClosed
from cmmvision.ippdme.program import nist_data_dir
from cmmvision.ippdme.protocol import COMMANDS_14, ParseError, parse_command
from cmmvision.ippdme.server import IppServer
from cmmvision.ippdme.transport import LineStream, open_connection, server_address
from cmmvision.monitor.guard import CODE_COLLISION, UNPREDICTABLE, Guard, GuardPolicy
from cmmvision.virtualcmm import VirtualCMM
from cmmvision.viz.paths import CLEARANCE_CAP_MM
from cmmvision.viz.replay import summarize_recording
from cmmvision.viz.rerun_log import Recorder

REPO = Path(__file__).resolve().parents[2]
SCENE = REPO / "collision" / "demo" / "scene.toml"
LOGS = ((nist_data_dir() or Path("ippdme-nist-not-found")) / "testSuiteUtilities"
        / "I++test_files" / "ClientServerLogs")

#: A short inspection on the demo cell; line 9 drives the probe into the pin's top.
PROGRAM = """\
00001 StartSession()
00002 Home()
00003 SetProp(Tool.PtMeasPar.Approach(3), Tool.PtMeasPar.Search(5), Tool.PtMeasPar.Retract(3))
00004 GoTo(X(150), Y(300), Z(150))
00005 PtMeas(X(150), Y(300), Z(80), IJK(0, 0, 1))
00006 GoTo(X(150), Y(300), Z(150))
00007 Get(X(), Y(), Z())
00008 GoTo(X(150), Y(330), Z(150))
00009 GoTo(X(150), Y(300), Z(60))
00010 GoTo(X(150), Y(300), Z(200))
00011 EndSession()
"""
COLLIDING = "00009"


async def play(stream: LineStream, steps: list[tuple[str, dict[str, int]]], *,
               timeout: float = 30.0) -> dict[str, list[str]]:
    """Send lines as the recorded client did and collect the responses by tag.

    Each step is ``(line, need)``: the line goes out once the ``%`` of every tag in
    ``need`` has arrived that many times (what the client had seen when it sent it).
    """
    got: dict[str, list[str]] = {}
    dones: dict[str, int] = {}
    changed = asyncio.Event()

    async def reader() -> None:
        try:
            while True:
                line = await stream.read_line()
                got.setdefault(line[:5], []).append(line)
                if line[6:7] == "%":
                    dones[line[:5]] = dones.get(line[:5], 0) + 1
                    changed.set()
        except ConnectionClosed:
            return

    def ready(need: dict[str, int]) -> bool:
        return all(dones.get(t, 0) >= n for t, n in need.items())

    async def wait(need: dict[str, int]) -> None:
        while not ready(need):
            changed.clear()
            await asyncio.wait_for(changed.wait(), timeout)

    task = asyncio.get_running_loop().create_task(reader())
    try:
        for line, need in steps:
            await wait(need)
            stream.write_raw(line.encode("latin-1") + b"\r\n")
        try:
            await wait(_final_need(steps))
        except TimeoutError:
            pass
        await asyncio.sleep(0.05)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    return got


def _final_need(steps: list[tuple[str, dict[str, int]]]) -> dict[str, int]:
    """``%`` counts to wait for at the end: one per sent line with a good tag."""
    need: dict[str, int] = {}
    for line, _ in steps:
        if re.match(r"(\d{5}|E\d{4}) ", line) and line[:5] not in ("00000", "E0000"):
            need[line[:5]] = need.get(line[:5], 0) + 1
    return need


def sequential(lines: list[str]) -> list[tuple[str, dict[str, int]]]:
    """A client that sends each command after the previous one's ``%``."""
    steps = []
    need: dict[str, int] = {}
    for line in lines:
        steps.append((line, dict(need)))
        need[line[:5]] = need.get(line[:5], 0) + 1
    return steps


async def _virtual_cmm(scene: Any, **kw: Any) -> tuple[VirtualCMM, asyncio.Server, int]:
    cmm = VirtualCMM(scene, speed_factor=200.0, **kw)
    tcp = await IppServer(cmm).serve_tcp("127.0.0.1", 0)
    return cmm, tcp, server_address(tcp)[1]


def test_program_with_a_colliding_move_guarded_and_unguarded(tmp_path: Path,
                                                             check_recording: Any) -> None:
    lines = PROGRAM.splitlines()
    scene = load_scene(SCENE)

    async def unguarded() -> tuple[VirtualCMM, dict[str, list[str]]]:
        cmm, tcp, port = await _virtual_cmm(scene)
        async with tcp:
            stream = await open_connection("127.0.0.1", port)
            got = await play(stream, sequential(lines))
            await stream.aclose()
        return cmm, got

    async def guarded() -> tuple[VirtualCMM, Guard, dict[str, list[str]]]:
        cmm, tcp, port = await _virtual_cmm(scene)
        world = World.from_scene(scene)
        guard = Guard(world, cmm=("127.0.0.1", port), log_path=tmp_path / "log.jsonl",
                      recorder=Recorder.for_command("guard", tmp_path / "guard.rrd"))
        gtcp = await guard.start(("127.0.0.1", 0))
        async with tcp, gtcp:
            stream = await open_connection("127.0.0.1", server_address(gtcp)[1])
            got = await play(stream, sequential(lines))
            await stream.aclose()
        guard.close()
        return cmm, guard, got

    cmm0, direct = asyncio.run(asyncio.wait_for(unguarded(), 60))
    assert any("2504" in x for x in direct[COLLIDING]), direct[COLLIDING]
    assert cmm0.last_collision is not None and cmm0.last_collision[0] == "pin"
    assert all("!" not in x for tag, v in direct.items() if tag < COLLIDING for x in v)

    cmm1, guard, through = asyncio.run(asyncio.wait_for(guarded(), 60))
    assert cmm1.last_collision is None
    assert not any("2504" in x for v in through.values() for x in v)
    refusal = [x for x in through[COLLIDING] if " ! " in x]
    assert len(refusal) == 1 and f"Error(3, {CODE_COLLISION}, \"GoTo\"" in refusal[0]
    assert "would hit pin" in refusal[0]
    # everything before the colliding move ran exactly as without the guard
    for tag in sorted(direct):
        if tag < COLLIDING and tag != "00007":
            assert through[tag] == direct[tag], tag
    assert [float(v) for v in re.findall(r"[-\d.]+", through["00007"][1][6:])] == \
        pytest.approx([float(v) for v in re.findall(r"[-\d.]+", direct["00007"][1][6:])],
                      abs=1e-3)
    # after the refusal: the error state (0514), EndSession passes
    assert "0514" in through["00010"][1]
    assert through["00011"] == ["00011 &", "00011 %"]
    assert guard.stats.refused == 1
    records = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    refused = [r for r in records if not r["allowed"]]
    assert [r["tag"] for r in refused] == [COLLIDING]
    assert refused[0]["object"] == "pin" and refused[0]["status"] == "collision"
    assert {r["tag"] for r in records if r["allowed"]} >= {"00002", "00004", "00005", "00008"}
    rec = check_recording(tmp_path / "guard.rrd", "guard")
    assert rec.has("world/objects/pin") and rec.has("world/probe/tip")
    assert rec.has("world/moves") and "cmm_time" in rec.timelines
    refusals = [t for e, level, t in rec.texts if e == "/events/refused"]
    assert len(refusals) == 1 and refusals[0].startswith(f"{COLLIDING} GoTo refused")
    # replay --summary shows the clearances of the guard's checked moves
    s = summarize_recording(tmp_path / "guard.rrd")
    # (nothing within reach is logged as CLEARANCE_CAP_MM; the log says None)
    allowed = [r["min_clearance_mm"] if r["min_clearance_mm"] is not None else CLEARANCE_CAP_MM
               for r in records if r["allowed"] and "min_clearance_mm" in r
               and "PtMeas" not in r["command"]]
    assert s.clearances["refused"].count == 1 and s.clearances["refused"].min_mm == 0.0
    assert s.clearances["move"].count == len(allowed)
    assert s.min_clearance_mm == pytest.approx(min(allowed), abs=1e-3)


# ------------------------------------------------------------- NIST replay
def _client_steps(log: Path) -> list[tuple[str, dict[str, int]]]:
    """The client's lines from a NIST client log, each with the ``%`` counts per tag
    it had received before sending it."""
    out = []
    dones: dict[str, int] = {}
    for raw in log.read_bytes().split(b"\n"):
        m = re.match(rb"\S+ (Sent|Received): (.*?)\r*$", raw)
        if not m:
            continue
        line = m.group(2).decode("latin-1")
        if m.group(1) == b"Sent":
            out.append((line, dict(dones)))
        elif line[6:7] == "%":
            dones[line[:5]] = dones.get(line[:5], 0) + 1
    # commands with a command tag wait for every earlier command's % (NIST's client
    # sometimes sent one early; a server then answers 0006 or not by a race)
    need: dict[str, int] = {}
    paced = []
    for line, recorded in out:
        if line[:1] == "E":
            paced.append((line, recorded))
            continue
        paced.append((line, dict(need)))
        if re.match(r"\d{5} ", line) and line[:5] != "00000":
            need[line[:5]] = need.get(line[:5], 0) + 1
    return paced


_QUEUED = re.compile(r'! Error\(2, 0006, "(\w+)", "Transaction aborted \(Use ClearAllErrors '
                     r'To Continue\)"\)')


def _normal(lines: list[str], *, daemon: bool) -> list[str]:
    """Responses compared apart from timing and positions.

    * numbers in data lines are masked (positions), a daemon's reports dropped;
    * acks are counted, not placed (a tag the NIST client reuses while it is
      still open interleaves differently);
    * a command queued behind one that fails gets 0006 when it was queued
      before the failure and 0514 when after: timing, so both read as 0514.
    """
    out = []
    acks = 0
    for line in lines:
        if line[6:7] == "&":
            acks += 1
            continue
        if line[6:7] == "#":
            if daemon:
                continue
            line = re.sub(r"[-+]?\d*\.?\d+(?:[eE][-+]?\d+)?", "N", line)
        line = _QUEUED.sub(r'! Error(2, 0514, "\1", "Use ClearAllErrors to continue")', line)
        out.append(line)
    return [f"{acks} acks", *out]


def _unknown_name(line: str) -> bool:
    try:
        cmd = parse_command(line, strict=False)
    except ParseError:
        return False
    return cmd.name not in COMMANDS_14


NIST_LOGS = sorted(LOGS.glob("*Client.log")) if LOGS.is_dir() else []


@pytest.mark.skipif(not NIST_LOGS, reason="shared/ippdme-nist is absent: NIST replay skipped")
def test_nist_client_traffic_is_answered_identically_through_the_guard() -> None:
    """Every recorded NIST client session, against the virtual CMM (nominal probing, no
    scene) directly and through the guard (empty world, the NIST suite's unpredictable
    motion and EnableUser allowed by policy): the same answers, tag by tag."""
    policy = GuardPolicy(allow=UNPREDICTABLE, allow_enable_user=True,
                         home_pivot_mm=(0.0, 0.0, 0.0))

    async def replay(lines: list[tuple[str, dict[str, int]]], guarded: bool
                     ) -> dict[str, list[str]]:
        cmm, tcp, port = await _virtual_cmm(None, probing="nominal")
        async with tcp:
            if not guarded:
                stream = await open_connection("127.0.0.1", port)
                got = await play(stream, lines, timeout=10)
                await stream.aclose()
                return got
            world = World((), probe=ProbeSpec(), table_z_mm=-1e6)
            guard = Guard(world, cmm=("127.0.0.1", port), policy=policy)
            gtcp = await guard.start(("127.0.0.1", 0))
            async with gtcp:
                stream = await open_connection("127.0.0.1", server_address(gtcp)[1])
                got = await play(stream, lines, timeout=10)
                await stream.aclose()
            guard.close()
            return got

    async def main() -> list[str]:
        problems = []
        for log in NIST_LOGS:
            lines = _client_steps(log)
            direct = await replay(lines, False)
            through = await replay(lines, True)
            daemons = {ln[:5] for ln, _ in lines if "OnMoveReportE" in ln}
            unknown = {ln[:5] for ln, _ in lines if _unknown_name(ln)}
            for tag in sorted(set(direct) | set(through)):
                a = _normal(direct.get(tag, []), daemon=tag in daemons)
                b = _normal(through.get(tag, []), daemon=tag in daemons)
                if tag in unknown:
                    # by design the guard refuses names it does not know (8007) where
                    # the virtual CMM says 0507 Illegal command: both refuse
                    a = [re.sub(r"! Error\(3, 0507, .*", "! unknown refused", x) for x in a]
                    b = [re.sub(r"! Error\(3, 8007, .*", "! unknown refused", x) for x in b]
                if a != b:
                    problems.append(f"{log.name} {tag}: direct {a} guarded {b}")
        return problems

    problems = asyncio.run(asyncio.wait_for(main(), 170))
    assert not problems, "\n".join(problems[:20])


# ------------------------------------------------------------------ the CLI
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_guard_command_proxies_and_refuses(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                           ) -> None:
    scene = load_scene(SCENE)
    port = _free_port()
    log = tmp_path / "guard.jsonl"
    codes: list[int] = []

    async def main() -> dict[str, list[str]]:
        cmm, tcp, cport = await _virtual_cmm(scene)
        args = ["guard", "--listen", f"127.0.0.1:{port}", "--cmm", f"127.0.0.1:{cport}",
                "--scene", str(SCENE), "--log", str(log), "--connections", "1",
                "--json"]
        th = threading.Thread(target=lambda: codes.append(cli_run(args)), daemon=True)
        th.start()
        async with tcp:
            for _ in range(200):
                try:
                    stream = await open_connection("127.0.0.1", port, timeout=1)
                    break
                except OSError:
                    await asyncio.sleep(0.05)
            got = await play(stream, sequential(PROGRAM.splitlines()))
            await stream.aclose()
            await asyncio.to_thread(th.join, 20)
        return got

    got = asyncio.run(asyncio.wait_for(main(), 60))
    assert codes == [0]
    assert f"Error(3, {CODE_COLLISION}" in got[COLLIDING][1]
    stats = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert stats["refused"] == 1 and stats["connections"] == 1
    assert stats["reasons"] == {"predicted collision": 1}
    assert any(json.loads(x)["tag"] == COLLIDING for x in log.read_text().splitlines())


def test_guard_command_rejects_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                         ) -> None:
    assert cli_run(["guard", "--cmm", "nohost:x", "--scene", str(SCENE)]) == 2
    assert "--cmm" in capsys.readouterr().err
    assert cli_run(["guard", "--cmm", "127.0.0.1:1", "--scene", str(tmp_path / "none.toml")]
                   ) == 2
    assert "none.toml" in capsys.readouterr().err
    assert cli_run(["guard", "--cmm", "127.0.0.1:1", "--scene", str(SCENE),
                    "--allow", "Good,bad name"]) == 2
    assert "--allow" in capsys.readouterr().err
    assert cli_run(["guard", "--cmm", "127.0.0.1:1", "--scene", str(SCENE),
                    "--home", "1,2"]) == 2
    assert "--home" in capsys.readouterr().err
