"""``cmmvision check-path SCENE PROGRAM --start X,Y,Z``: an I++ program checked offline."""

from __future__ import annotations

import json
from pathlib import Path

import click

from cmmvision.cli import exit_codes, pass_console
from cmmvision.cli.console import Console
from cmmvision.cli.options import xyz
from cmmvision.fileio import atomic_write

CHECK_PATH_EPILOG = """\b
Prints a table of the moves and a summary line; --json prints the report
instead: one JSON line per moving command, then a summary line (the same
lines --out writes).

""" + exit_codes("every move is clear or warn",
                "a move is a predicted collision, or a command whose path cannot be "
                "predicted (unpredictable: the guard refuses it)")


@click.command("check-path", epilog=CHECK_PATH_EPILOG)
@click.argument("scene", type=click.Path(path_type=Path))
@click.argument("program", type=click.Path(path_type=Path))
@click.option("--start", "start", required=True, metavar="X,Y,Z",
              help="Tip centre before the first command, mm (CMM coordinates).")
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="The main output: write the report (JSON lines) to this file.")
@click.option("--rerun", "rerun", type=click.Path(path_type=Path), default=None,
              help="Save a Rerun recording (.rrd) of the scene and the path.")
@pass_console
def check_path(console: Console, scene: Path, program: Path, start: str, out: Path | None,
               rerun: Path | None) -> int:
    """Check every move of an I++ DME PROGRAM against SCENE (scene.toml) offline."""
    from cmmvision.collision.engine import Engine
    from cmmvision.collision.scene import load_scene
    from cmmvision.collision.world import World
    from cmmvision.ippdme.program import read_program
    from cmmvision.monitor.pathcheck import check_program, log_report

    start_mm = xyz(start, "--start", expected="X,Y,Z in mm, e.g. --start 350,500,300")
    sc = load_scene(scene)
    steps = read_program(program)
    lines = program.read_text(encoding="ascii").splitlines()
    engine = Engine(World.from_scene(sc))
    report = check_program(engine, steps, start_mm, lines=lines, source=str(program), scene=sc,
                           progress=lambda s: console.progress(s, total=len(s),
                                                               desc="check-path"))
    for note in report.notes:
        console.warn(note)
    rows = [m.to_json() for m in report.moves] + [report.summary()]
    if console.as_json:
        for row in rows:
            console.json(row)
    else:
        _print_table(console, rows[:-1])
    if out is not None:
        atomic_write(out, "".join(json.dumps(r, separators=(", ", ": ")) + "\n" for r in rows),
                     where="--out")
    if rerun is not None:
        from cmmvision.viz.rerun_log import Recorder

        with Recorder.for_command("check-path", rerun) as rec:
            log_report(rec, engine, report)
    s = report.summary()
    unpredictable = f", {s['unpredictable']} unpredictable" if "unpredictable" in s else ""
    text = (f"{s['moves']} moves: {s['clear']} clear, {s['warn']} warn, "
            f"{s['collision']} collision{unpredictable}")
    if console.as_json:
        console.info(text)
    else:
        console.out(text)
    return report.exit_code


def _print_table(console: Console, rows: list[dict[str, object]]) -> None:
    """One line per move: program line, status, clearance, what is nearest, the command."""
    table = []
    for r in rows:
        near = r.get("contact") or r.get("closest")
        what = "-"
        if isinstance(near, dict):
            what = f"{near.get('object')} ({near.get('probe_part')})"
        command = str(r["command"])
        table.append([r["line"], r["status"], r["min_clearance_mm"], what,
                      command if len(command) <= 48 else command[:45] + "..."])
    console.table(["line", "status", "clearance_mm", "nearest", "command"], table)
