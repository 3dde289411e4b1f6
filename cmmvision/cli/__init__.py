"""The ``cmmvision`` command line.

Each command lives in its own module of this package and is imported only
when used, so ``cmmvision --help`` stays fast.  Commands validate their input
and delegate to the library; :func:`main` turns input errors into one readable
line and exit code 2, and other cmmvision errors into exit code 1.

The convention every command follows (docs/cli.md):

- the global options ``-q/--quiet``, ``-v/--verbose`` and ``--json`` are
  accepted before or after the command name (:func:`add_global_options` gives
  them to every command as it is loaded);
- ``--json``: the machine-readable result on stdout and nothing else there
  (messages, warnings and progress always go to stderr);
- ``--out``: the command's main output (a file or a folder, named in its help);
- exit codes 0 (done, nothing found), 1 (a finding: a failed check, a
  predicted collision, a stop), 2 (bad input or usage), listed in each
  command's help (:func:`exit_codes`);
- progress bars only when stderr is a terminal;
- the same default for the same thing (:mod:`cmmvision.cli.options`).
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


def _set_console_flag(attr: str) -> Any:
    def callback(ctx: click.Context, param: click.Parameter, value: bool) -> None:
        if value:
            setattr(ctx.ensure_object(Console), attr, True)

    return callback


def global_options() -> list[click.Option]:
    """Fresh ``-q/--quiet``, ``-v/--verbose`` and ``--json`` options.

    They set the flags of the context's :class:`Console` (``quiet``, ``verbose``,
    ``as_json``), so a command reads them from its console whether they were
    given before or after its name.
    """
    return [
        click.Option(["-q", "--quiet"], is_flag=True, expose_value=False,
                     callback=_set_console_flag("quiet"),
                     help="No progress bars or messages on stderr (errors and warnings stay)."),
        click.Option(["-v", "--verbose"], is_flag=True, expose_value=False,
                     callback=_set_console_flag("verbose"),
                     help="Debug messages on stderr."),
        click.Option(["--json", "as_json"], is_flag=True, expose_value=False,
                     callback=_set_console_flag("as_json"),
                     help="The machine-readable result on stdout (nothing else there)."),
    ]


def add_global_options(cmd: click.Command) -> click.Command:
    """Give ``cmd`` (and, for a group, each of its commands) the global options."""
    have = {o for p in cmd.params for o in p.opts}
    cmd.params.extend(o for o in global_options() if not have & set(o.opts))
    if isinstance(cmd, click.Group):
        for sub in cmd.commands.values():
            add_global_options(sub)
    return cmd


def exit_codes(ok: str, finding: str | None = None) -> str:
    """The ``Exit codes`` block of a command's help (its epilog).

    Parameters
    ----------
    ok : str
        What exit 0 means for this command.
    finding : str, optional
        What exit 1 means (None: the command has no finding; 1 then means a
        cmmvision error that is not the user's input).
    """
    lines = ["\b", "Exit codes:", f"  0  {ok}"]
    lines.append(f"  1  {finding}" if finding is not None
                 else "  1  an error that is not bad input (the message says which)")
    lines.append("  2  bad input or usage (the message names the file, key or option)")
    return "\n".join(lines) + "\n"


class LazyGroup(click.Group):
    """A click group that imports each command's module on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        names = [n for n in COMMANDS if self._load(n) is not None]
        return sorted(set(names) | set(super().list_commands(ctx)))

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        cmd = super().get_command(ctx, cmd_name)
        return cmd if cmd is not None else self._load(cmd_name)

    def invoke(self, ctx: click.Context) -> Any:
        """Run the command; its int result and cmmvision's errors become the exit code.

        A command returns 0 or 1; :class:`InputError` is printed as one line and
        exits 2, another :class:`CmmvisionError` exits 1.  Done here (not only in
        :func:`run`) so that click's own runner (``click.testing.CliRunner``) and
        the console script give the same exit codes.
        """
        try:
            result = super().invoke(ctx)
        except InputError as exc:
            ctx.ensure_object(Console).error(exc.describe())
            raise click.exceptions.Exit(2) from None
        except CmmvisionError as exc:
            ctx.ensure_object(Console).error(str(exc))
            raise click.exceptions.Exit(1) from None
        if isinstance(result, int) and not isinstance(result, bool) and result != 0:
            raise click.exceptions.Exit(result)
        return result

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
        return add_global_options(cmd) if isinstance(cmd, click.Command) else None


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
(from a wheel install the example files are under the folder printed by
  python -c "import cmmvision; print(cmmvision.data_path('collision').parent)")

\b
Global options (-q, -v, --json) go before or after the command name.
--json prints the command's machine-readable result on stdout, nothing else.

\b
Exit codes: 0 done, 1 a finding (a failed check, a predicted collision, a
stop), 2 bad input or usage; each command's --help says what they mean there.
"""


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]},
             epilog=EPILOG)
@click.version_option(__version__, "--version", prog_name="cmmvision")
@click.pass_context
def cli(ctx: click.Context) -> None:
    """cmmvision: camera-to-CMM calibration, collision checks and an I++ DME guard.

    Run `cmmvision demo` to see the whole system work on a simulated cell.
    """
    ctx.ensure_object(Console)


add_global_options(cli)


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
        result: Any = cli.main(args=argv, prog_name="cmmvision", standalone_mode=False,
                               obj=console)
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
