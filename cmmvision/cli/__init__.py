"""The ``cmmvision`` command line.

Each command lives in its own module of this package and is imported only
when used, so ``cmmvision --help`` stays fast.  Commands validate their input
and delegate to the library; :func:`main` turns input errors into one readable
line and exit code 2, and other cmmvision errors into exit code 1.
"""

from __future__ import annotations

import importlib
import sys
from typing import Any

import click

from cmmvision import __version__
from cmmvision.cli.console import Console
from cmmvision.exceptions import CmmvisionError, InputError

# command name -> (module, attribute); a module that does not exist yet is skipped.
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("cmmvision.cli.simulate", "simulate"),
    "calibrate": ("cmmvision.cli.calibrate", "calibrate"),
    "check": ("cmmvision.cli.calibrate", "check"),
    "check-path": ("cmmvision.cli.pathcheck", "check_path"),
    "track": ("cmmvision.cli.track", "track"),
    "serve": ("cmmvision.cli.ippdme", "serve"),
    "guard": ("cmmvision.cli.ippdme", "guard"),
    "monitor": ("cmmvision.cli.monitor", "monitor"),
    "demo": ("cmmvision.cli.demo", "demo"),
    "replay": ("cmmvision.cli.demo", "replay"),
}


class LazyGroup(click.Group):
    """A click group that imports each command's module on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        names = [n for n in COMMANDS if self._load(n) is not None]
        return sorted(set(names) | set(super().list_commands(ctx)))

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        cmd = super().get_command(ctx, cmd_name)
        return cmd if cmd is not None else self._load(cmd_name)

    @staticmethod
    def _load(name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        module_name, attr = COMMANDS[name]
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                return None
            raise
        cmd = getattr(module, attr, None)
        return cmd if isinstance(cmd, click.Command) else None


EPILOG = """\b
Examples (from the repository root):
  cmmvision demo                                   # the whole system on a simulated cell
  cmmvision simulate session --preset paper --out sessions/paper
  cmmvision calibrate sessions/paper               # -> sessions/paper/calibration.json
  cmmvision check sessions/paper --calibration sessions/paper/calibration.json
  cmmvision check-path collision/demo/scene.toml collision/demo/inspection.prg --start 350,500,200
  cmmvision serve --scene collision/demo --port 1295
  cmmvision guard --cmm 127.0.0.1:1295 --scene collision/demo/scene.toml
  cmmvision replay demo-out/demo.rrd --summary

\b
Exit codes: 0 success, 1 a failed check or a predicted collision, 2 bad input.
"""


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]},
             epilog=EPILOG)
@click.version_option(__version__, "--version", prog_name="cmmvision")
@click.option("-q", "--quiet", is_flag=True, help="No progress bars or messages; results only.")
@click.option("-v", "--verbose", is_flag=True, help="Print debug messages to stderr.")
@click.pass_context
def cli(ctx: click.Context, quiet: bool, verbose: bool) -> None:
    """cmmvision: camera-to-CMM calibration, collision checks and an I++ DME guard.

    Run `cmmvision demo` to see the whole system work on a simulated cell.
    """
    ctx.obj = Console(quiet=quiet, verbose=verbose)


pass_console = click.make_pass_decorator(Console, ensure=True)


def main(argv: list[str] | None = None) -> None:
    """Entry point of the console script; never shows a bare traceback for user errors."""
    console = Console()
    code = run(argv, console)
    sys.exit(code)


def run(argv: list[str] | None, console: Console | None = None) -> int:
    """Run the CLI and return its exit code (used by :func:`main` and by tests)."""
    console = console or Console()
    try:
        result: Any = cli.main(args=argv, prog_name="cmmvision", standalone_mode=False)
        return int(result) if isinstance(result, int) else 0
    except click.exceptions.Exit as exc:
        return int(exc.exit_code)
    except click.ClickException as exc:
        exc.show()
        return int(exc.exit_code)
    except click.exceptions.Abort:
        console.error("aborted")
        return 130
    except InputError as exc:
        console.error(exc.describe())
        return 2
    except CmmvisionError as exc:
        console.error(str(exc))
        return 1
    except KeyboardInterrupt:
        console.error("interrupted")
        return 130
    except BrokenPipeError:
        return 0
