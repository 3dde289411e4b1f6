from __future__ import annotations

from cmmvision import __version__
from cmmvision.cli import run


def test_cli_version(capsys):
    assert run(["--version"]) == 0
    assert __version__ in capsys.readouterr().out


def test_cli_unknown_command_is_usage_error(capsys):
    assert run(["no-such-command"]) == 2
    assert "No such command" in capsys.readouterr().err


def test_cli_help_lists_commands(capsys):
    assert run(["--help"]) == 0
    assert "Usage: cmmvision" in capsys.readouterr().out
