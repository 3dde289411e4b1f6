"""Stopping the long-running commands with real signals, in real subprocesses.

SIGTERM (what a service manager sends) ends ``serve``, ``guard`` and ``monitor``
as Ctrl-C does: statistics printed, the decision log complete, the Rerun
recording closed with its footer (``rerun rrd verify`` passes).  After a SIGKILL
(nothing runs any more) ``cmmvision replay`` reads what had been flushed.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from cmmvision.calibration.result import Calibration, write_calibration
from cmmvision.ippdme.client import Client, IppError
from cmmvision.sim.workspace import paper_workspace_camera

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "collision" / "demo" / "scene.toml"
RERUN = Path(sys.executable).parent / "rerun"
START_S = 90.0  # a cold interpreter on a loaded machine


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _start(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "cmmvision", *args], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_listening(proc: subprocess.Popen[str], port: int) -> None:
    deadline = time.monotonic() + START_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"exited early ({proc.returncode}): {proc.stderr.read()}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"nothing listens on {port}")


def _stop(proc: subprocess.Popen[str], sig: int) -> tuple[int, str, str]:
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    return proc.returncode, out, err


@pytest.fixture()
def cmm() -> Iterator[tuple[subprocess.Popen[str], int]]:
    port = _free_port()
    proc = _start("serve", "--scene", str(SCENE), "--port", str(port), "--speed-factor", "50")
    try:
        _wait_listening(proc, port)
        yield proc, port
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=30)


async def _program(port: int) -> list[str]:
    """A short session through the guard: one move refused, the others run."""
    client = await Client.connect("127.0.0.1", port)
    tags = itertools.count(1)
    answers = []
    for line in ("StartSession()", "Home()", "GoTo(X(150), Y(300), Z(150))",
                 "GoTo(X(150), Y(300), Z(60))", "ClearAllErrors()",
                 "GoTo(X(150), Y(330), Z(150))"):
        try:
            await (await client.send_raw(f"{next(tags):05d} {line}")).wait(60)
            answers.append("ok")
        except IppError as exc:
            answers.append(str(exc.code))
    await client.close()
    return answers


def _guard(cmm_port: int, tmp: Path) -> tuple[subprocess.Popen[str], int]:
    port = _free_port()
    proc = _start("guard", "--listen", f"127.0.0.1:{port}", "--cmm", f"127.0.0.1:{cmm_port}",
                  "--scene", str(SCENE), "--rerun", str(tmp / "guard.rrd"),
                  "--log", str(tmp / "decisions.jsonl"))
    _wait_listening(proc, port)
    return proc, port


def test_sigterm_stops_guard_and_serve_cleanly(cmm: tuple[subprocess.Popen[str], int],
                                               tmp_path: Path) -> None:
    serve, cmm_port = cmm
    guard, port = _guard(cmm_port, tmp_path)
    assert asyncio.run(_program(port)) == ["ok", "ok", "ok", "8001", "ok", "ok"]
    code, out, err = _stop(guard, signal.SIGTERM)
    assert code == 0, err
    assert "stopped" in err
    # the statistics (the readiness probe was a connection too)
    assert "guard: 2 connection(s)" in out and "4 moves checked, 1 refused" in out, out
    log = [json.loads(x) for x in (tmp_path / "decisions.jsonl").read_text().splitlines()]
    assert [r["status"] for r in log if r["status"] != "passed"].count("collision") == 1
    res = subprocess.run([str(RERUN), "rrd", "verify", str(tmp_path / "guard.rrd")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    code, out, err = _stop(serve, signal.SIGTERM)
    assert code == 0 and "stopped" in err and re.search(r"\d connection\(s\) served", err), err


def test_after_sigkill_replay_reads_what_the_guard_flushed(
        cmm: tuple[subprocess.Popen[str], int], tmp_path: Path) -> None:
    _, cmm_port = cmm
    guard, port = _guard(cmm_port, tmp_path)
    assert asyncio.run(_program(port))[3] == "8001"
    time.sleep(1.0)  # a few of the recorder's flush periods (0.2 s)
    code, _, _ = _stop(guard, signal.SIGKILL)
    assert code == -signal.SIGKILL
    rrd = tmp_path / "guard.rrd"
    res = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode != 0  # no footer: the program never closed it
    res = subprocess.run([sys.executable, "-m", "cmmvision", "replay", "--summary", str(rrd)],
                         env=_env(), capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "incomplete: the file has no footer" in res.stdout
    assert "refused moves: 1" in res.stdout and "would hit pin" in res.stdout, res.stdout
    lines = (tmp_path / "decisions.jsonl").read_text().splitlines()
    assert sum(json.loads(x)["status"] == "collision" for x in lines) == 1


def test_sigterm_stops_monitor_with_its_summary(tmp_path: Path) -> None:
    cam, cmm2camera = paper_workspace_camera()
    cal = tmp_path / "calibration.json"
    write_calibration(Calibration(cmm2camera, cam, "cone", 0.1, 0.02), cal)
    positions = tmp_path / "positions.csv"
    rows = ["t_s,x,y,z"] + [f"{k * 0.01:.2f},150.0,{250.0 + k * 0.01:.2f},200.0"
                            for k in range(6000)]  # a minute at 100 Hz
    positions.write_text("\n".join(rows) + "\n")
    rrd = tmp_path / "monitor.rrd"
    proc = _start("monitor", "--scene", str(SCENE), "--calibration", str(cal),
                  "--positions", str(positions), "--speed", "1", "--rerun", str(rrd))
    deadline = time.monotonic() + START_S
    while not (rrd.is_file() and rrd.stat().st_size > 0) and time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        time.sleep(0.1)
    time.sleep(1.5)  # some positions judged
    code, out, err = _stop(proc, signal.SIGTERM)
    assert code == 0, err
    assert "stopped" in err and "(interrupted)" in out, out
    assert " positions" in out and not out.startswith("0 positions"), out
    res = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stderr
