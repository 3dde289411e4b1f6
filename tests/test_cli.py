from __future__ import annotations

import io
import json
from pathlib import Path

import click
import pytest

from cmmvision import __version__
from cmmvision.cli import COMMANDS, LazyGroup, run
from cmmvision.cli.console import Console
from cmmvision.cli.options import address, xyz
from cmmvision.exceptions import InputError


def test_cli_version(capsys):
    assert run(["--version"]) == 0
    assert __version__ in capsys.readouterr().out


def test_cli_unknown_command_is_usage_error(capsys):
    assert run(["no-such-command"]) == 2
    assert "No such command" in capsys.readouterr().err


def test_cli_help_lists_commands(capsys):
    assert run(["--help"]) == 0
    assert "Usage: cmmvision" in capsys.readouterr().out


# ---------------------------------------------------------------- the convention


def _all_commands() -> list[tuple[str, click.Command]]:
    out: list[tuple[str, click.Command]] = []
    for name in COMMANDS:
        cmd = LazyGroup._load(name)
        assert cmd is not None, name
        out.append((name, cmd))
        if isinstance(cmd, click.Group):
            out += [(f"{name} {sub}", c) for sub, c in cmd.commands.items()]
    return out


@pytest.mark.parametrize("argv", [
    ["--json", "simulate", "presets"],
    ["simulate", "--json", "presets"],
    ["simulate", "presets", "--json"],
])
def test_cli_json_is_accepted_before_or_after_the_command(argv, capsys):
    assert run(argv) == 0
    got = json.loads(capsys.readouterr().out)  # the whole of stdout is one JSON document
    assert {p["name"] for p in got} >= {"paper", "wide", "noisy"}
    paper = next(p for p in got if p["name"] == "paper")
    assert paper["groups"] > 0 and paper["positions"] > 0 and paper["focal_mm"] > 0


@pytest.mark.parametrize("argv", [["-q", "simulate", "presets"], ["simulate", "presets", "-q"],
                                  ["simulate", "presets", "--quiet"]])
def test_cli_quiet_anywhere_silences_messages(argv, capsys):
    assert run(argv) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and cap.out.startswith("preset")


def test_cli_without_quiet_messages_go_to_stderr(capsys):
    assert run(["simulate", "presets"]) == 0
    cap = capsys.readouterr()
    assert "--preset path/to/file.toml" in cap.err and "--preset" not in cap.out


def test_cli_every_command_documents_its_exit_codes_and_global_options(capsys):
    for name, cmd in _all_commands():
        assert run([*name.split(), "--help"]) == 0, name
        text = capsys.readouterr().out
        assert "Exit codes:" in text, name
        for code in ("  0  ", "  1  ", "  2  bad input or usage"):
            assert code in text, (name, code)
        for opt in ("-q, --quiet", "-v, --verbose", "--json"):
            assert opt in text, (name, opt)
        assert {"--json"} <= {o for p in cmd.params for o in p.opts}, name


def test_cli_usage_errors_exit_2(capsys):
    assert run(["check-path", "--no-such-option"]) == 2
    assert "No such option" in capsys.readouterr().err
    assert run(["check-path"]) == 2  # missing arguments
    assert "Missing argument" in capsys.readouterr().err


def test_cli_guard_and_monitor_share_camera_defaults():
    from cmmvision.monitor.defaults import CAMERA_FPS, FRAME_TIMEOUT_S
    from cmmvision.monitor.policy import Watchdogs

    defaults = {}
    for name in ("guard", "monitor"):
        cmd = LazyGroup._load(name)
        assert cmd is not None
        defaults[name] = {p.name: p.default for p in cmd.params
                          if p.name in ("frame_timeout_s", "fps")}
    assert defaults["guard"] == defaults["monitor"] == {"frame_timeout_s": FRAME_TIMEOUT_S,
                                                        "fps": CAMERA_FPS}
    assert Watchdogs().frame_timeout_s == FRAME_TIMEOUT_S


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_console_progress_bar_only_on_a_terminal(monkeypatch):
    import sys

    pipe = io.StringIO()
    monkeypatch.setattr(sys, "stderr", pipe)
    assert list(Console().progress(range(5), total=5, desc="items")) == [0, 1, 2, 3, 4]
    assert pipe.getvalue() == ""
    tty = _Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    assert list(Console().progress(range(5), total=5, desc="items")) == [0, 1, 2, 3, 4]
    assert "items:" in tty.getvalue() and "0/5" in tty.getvalue()
    quiet = _Tty()
    monkeypatch.setattr(sys, "stderr", quiet)
    assert list(Console(quiet=True).progress(range(3), total=3)) == [0, 1, 2]
    assert quiet.getvalue() == ""


DEMO = Path(__file__).resolve().parents[1] / "collision" / "demo"


@pytest.mark.parametrize("args,code", [
    (["simulate", "presets", "--json"], 0),
    (["check-path", str(DEMO / "scene.toml"), str(DEMO / "inspection.prg"), "--start",
      "350,500,200", "-q"], 1),
    (["check-path", str(DEMO / "scene.toml"), str(DEMO / "inspection.prg"), "--start",
      "1,2"], 2),
    (["check-path", str(DEMO / "nope.toml"), str(DEMO / "inspection.prg"), "--start",
      "0,0,300"], 2),
    (["check-path", "--bogus"], 2),
    (["no-such-command"], 2),
])
def test_cli_click_runner_gives_the_same_exit_codes(args, code):
    from click.testing import CliRunner

    from cmmvision.cli import cli

    result = CliRunner().invoke(cli, args)
    assert result.exit_code == code, (result.stdout, result.stderr)
    if code == 2 and args[0] == "check-path" and args[-1] != "--bogus":
        assert result.stderr.startswith("error: ") and result.stdout == ""
    if code == 1:
        assert result.stdout.splitlines()[-1] == "26 moves: 20 clear, 3 warn, 3 collision"


def test_cli_serve_json_prints_where_it_listens(capsys):
    import threading
    import time

    import cmmvision as cv

    codes: list[int] = []
    th = threading.Thread(target=lambda: codes.append(run(
        ["serve", "--port", "0", "--connections", "1", "--speed-factor", "100", "--json",
         "-q"])), daemon=True)
    th.start()
    out = ""
    for _ in range(600):
        out += capsys.readouterr().out
        if out.endswith("\n"):
            break
        time.sleep(0.05)
    listening = json.loads(out)["listening"]
    host, port = listening.rsplit(":", 1)
    assert host == "127.0.0.1" and int(port) > 0
    with cv.connect(host, int(port), timeout_s=30) as cmm:
        cmm.start_session()
        cmm.end_session()
    th.join(30)
    assert codes == [0] and capsys.readouterr().out == ""


def test_options_xyz_takes_three_finite_numbers() -> None:
    assert xyz("1, 2.5,-3", "--start") == (1.0, 2.5, -3.0)
    for bad in ("1,2", "1,2,3,4", "a,b,c", "nan,0,0", "0,inf,0", "1e12,0,0"):
        with pytest.raises(InputError,
                           match=r"--start: not three numbers: .* \(expected X,Y,Z in mm\)"):
            xyz(bad, "--start", expected="X,Y,Z in mm")
    with pytest.raises(InputError, match="not three numbers"):
        xyz("2e6,0,0", "--home", max_abs=1e6)


def test_options_address_host_port_or_port() -> None:
    assert address("10.0.0.5:1294", "--cmm") == ("10.0.0.5", 1294)
    assert address("1295", "--listen") == ("127.0.0.1", 1295)
    assert address("127.0.0.1:0", "--listen") == ("127.0.0.1", 0)  # any free port
    with pytest.raises(InputError, match=r"--cmm: port 0 in '127.0.0.1:0'"):
        address("127.0.0.1:0", "--cmm", connect=True)
    with pytest.raises(InputError, match=r"--cmm: bad port in 'host:x'"):
        address("host:x", "--cmm", connect=True)
