"""``cmmvision demo`` and ``cmmvision replay``.

``demo`` runs :func:`cmmvision.demo.run_demo` (calibration, tracking, the
virtual CMM and the guard on a simulated cell) and prints its summary; exit 0
when the guard refused exactly the move into the clamp and the virtual CMM hit
nothing, 1 otherwise.

``replay`` opens a recording in the Rerun viewer where a display is available,
or prints a summary of it read back with the rerun SDK
(:func:`cmmvision.viz.replay.summarize_recording`).
"""

from __future__ import annotations

from pathlib import Path

import click

from cmmvision.cli import exit_codes, pass_console
from cmmvision.cli.console import Console
from cmmvision.exceptions import InputError

DEMO_EPILOG = """\b
Examples:
  cmmvision demo                      # the full demo into demo-out/
  cmmvision demo --quick --out /tmp/d # a shorter run
  cmmvision demo --json --quiet       # the summary as one JSON line
  cmmvision replay demo-out/demo.rrd  # look at the recording

\b
Writes into --out: calibration-session/ (the simulated sphere images),
calibration.json, guard-log.jsonl (one line per guard decision),
summary.json and demo.rrd (unless --no-rrd).

""" + exit_codes("the guard refused exactly the move into the clamp and the virtual CMM "
                 "hit nothing", "the demo did not show that (the summary says what differed)")

REPLAY_EPILOG = """\b
Examples:
  cmmvision replay demo-out/demo.rrd            # the viewer, or a summary without a display
  cmmvision replay demo-out/demo.rrd --summary  # always the summary
  cmmvision replay demo-out/demo.rrd --json     # the summary as JSON

""" + exit_codes("the viewer started, or the summary was printed")


@click.command(epilog=DEMO_EPILOG)
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=Path("demo-out"),
              show_default=True, help="Output folder (the demo's files in it are replaced).")
@click.option("--quick", is_flag=True,
              help="A smaller calibration session and fewer camera frames (about half the time).")
@click.option("--no-rrd", is_flag=True, help="Do not write the Rerun recording demo.rrd.")
@click.option("--seed", type=int, default=7, show_default=True,
              help="Seed of the calibration session and the camera noise.")
@pass_console
def demo(console: Console, out_dir: Path, quick: bool, no_rrd: bool, seed: int) -> int:
    """Run the whole system on a simulated cell and print what happened.

    Builds the demo cell (collision/demo/scene.toml: bridge CMM, probe, fixture
    plate, bracket, clamp, pin), simulates and calibrates the workspace camera,
    starts the virtual CMM and the guard on loopback, and plays
    collision/demo/demo.prg through the guard while the synthetic camera sees a
    clamp the CAD scene lacks and the fixture shifted from its nominal place.
    The guard refuses the move that would hit the clamp; the run ends with a
    summary and a recording. Exit 0 when the demo showed that, 1 otherwise.
    """
    import time

    from cmmvision.demo import run_demo
    from cmmvision.viz.rerun_log import Recorder

    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("not a folder", file=out_dir, where="--out", expected="a folder")
    t0 = time.perf_counter()
    summary = run_demo(out_dir, quick=quick, progress=console.progress,
                       recorder=Recorder.disabled() if no_rrd else None,
                       info=console.info, seed=seed)
    console.debug(f"demo: wall time {time.perf_counter() - t0:.2f} s")
    if console.as_json:
        console.json(summary.to_json())
    else:
        for line in summary.lines():
            console.out(line)
    return 0 if summary.ok else 1


@click.command(epilog=REPLAY_EPILOG)
@click.argument("recording", type=click.Path(path_type=Path))
@click.option("--summary", "summary_only", is_flag=True,
              help="Print the summary even where a viewer could open.")
@click.option("--max-events", type=click.IntRange(min=0), default=40, show_default=True,
              help="Events listed in the text summary (the last ones).")
@pass_console
def replay(console: Console, recording: Path, summary_only: bool, max_events: int) -> int:
    """Open RECORDING (.rrd) in the Rerun viewer, or summarise it.

    With a display (DISPLAY or WAYLAND_DISPLAY set, or macOS/Windows) and
    neither --summary nor --json, starts the viewer (the `rerun` program of
    rerun-sdk) and returns. Otherwise prints the session read back with the
    rerun SDK: events, refused moves, minimum clearance, calibration figures
    and, for a demo recording, the demo's summary.
    """
    from cmmvision.viz.replay import open_viewer, summarize_recording, viewer_available

    if not recording.is_file():
        raise InputError("file not found", file=recording, expected="a .rrd recording")
    if not (summary_only or console.as_json) and viewer_available():
        try:
            pid = open_viewer(recording)
        except FileNotFoundError as exc:
            console.warn(f"cannot open the viewer ({exc} not found); printing the summary")
        else:
            console.info(f"replay: Rerun viewer started (pid {pid}) on {recording}")
            return 0
    s = summarize_recording(recording)
    if console.as_json:
        console.json(s.to_json())
    else:
        for line in s.lines(max_events=max_events):
            console.out(line)
    return 0
