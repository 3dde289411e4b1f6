"""``cmmvision check-path SCENE PROGRAM --start X,Y,Z``: an I++ program checked offline."""

from __future__ import annotations

import json
from pathlib import Path

import click

from cmmvision.cli import pass_console
from cmmvision.cli.console import Console
from cmmvision.exceptions import InputError


def _start(value: str) -> tuple[float, float, float]:
    try:
        parts = [float(v) for v in value.split(",")]
    except ValueError:
        parts = []
    if len(parts) != 3 or not all(abs(p) < 1e9 for p in parts):
        raise InputError(f"bad value {value!r}", where="--start",
                         expected="X,Y,Z in mm, e.g. --start 350,500,300")
    return parts[0], parts[1], parts[2]


@click.command("check-path")
@click.argument("scene", type=click.Path(path_type=Path))
@click.argument("program", type=click.Path(path_type=Path))
@click.option("--start", "start", required=True, metavar="X,Y,Z",
              help="Tip centre before the first command, mm (CMM coordinates).")
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="Also write the JSON lines to this file.")
@click.option("--rerun", "rerun", type=click.Path(path_type=Path), default=None,
              help="Save a Rerun recording (.rrd) of the scene and the path.")
@pass_console
def check_path(console: Console, scene: Path, program: Path, start: str, out: Path | None,
               rerun: Path | None) -> int:
    """Check every move of an I++ DME PROGRAM against SCENE (scene.toml).

    Prints one JSON line per moving command (FORMATS.md section 6), then a
    summary line.  Exit 0 when every move is clear or warn, 1 when any is a
    collision, 2 for bad input.
    """
    from cmmvision.collision.engine import Engine
    from cmmvision.collision.scene import load_scene
    from cmmvision.collision.world import World
    from cmmvision.ippdme.program import read_program
    from cmmvision.monitor.pathcheck import check_program, log_report

    start_mm = _start(start)
    sc = load_scene(scene)
    steps = read_program(program)
    lines = program.read_text(encoding="ascii").splitlines()
    engine = Engine(World.from_scene(sc))
    report = check_program(engine, steps, start_mm, lines=lines, source=str(program),
                           progress=lambda s: console.progress(s, total=len(s),
                                                               desc="check-path"))
    for note in report.notes:
        console.warn(note)
    rows = [m.to_json() for m in report.moves] + [report.summary()]
    for row in rows:
        console.json(row)
    if out is not None:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text("".join(json.dumps(r, separators=(", ", ": ")) + "\n" for r in rows))
        except OSError as exc:
            raise InputError(f"cannot write: {exc.strerror}", file=out) from None
    if rerun is not None:
        from cmmvision.viz.rerun_log import Recorder

        with Recorder("cmmvision-check-path", rerun) as rec:
            log_report(rec, engine, report)
    s = report.summary()
    console.info(f"{s['moves']} moves: {s['clear']} clear, {s['warn']} warn, "
                 f"{s['collision']} collision")
    return report.exit_code
