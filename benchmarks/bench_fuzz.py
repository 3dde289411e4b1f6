"""Differential fuzzing campaign: random programs through the guard in front of the virtual CMM.

Each program (:func:`cmmvision.testing.fuzz.generate_program`, seeded by
``(seed, index)``) is played through the guard in front of the virtual CMM of
the demo's true cell, in memory; every refusal is judged by the virtual CMM
alone from the state at the refusal (:mod:`cmmvision.testing.fuzz`).  Also
played, with real clients' habits: ``--demo`` variants of the demo's own
program and ``--realistic`` generated inspections that the virtual CMM alone
runs without any error, at least 2 mm from everything (:meth:`FuzzHarness.realistic`):
there, any refusal other than one that saves the machine is a false one.

    .venv/bin/python benchmarks/bench_fuzz.py [--programs 10000] [--seed 0]
        [--demo 20] [--realistic 100] [--report fuzz-report.txt] [--save chunk.pickle]
    .venv/bin/python benchmarks/bench_fuzz.py --merge chunk1.pickle chunk2.pickle ...

A long campaign runs in chunks (different seeds, side by side); ``--save`` keeps a
chunk's totals (every 50 random programs too), ``--merge`` prints the tables of
all chunks together.  Ctrl-C or SIGTERM ends a run early with the tables (and
``--save``) of what was played.

Prints: programs, commands, crashes (2504), hangs, refusals by the oracle's
verdict, false refusals grouped by the guard's reason, time.  ``--report``
writes one reproducer (program, problems, wire transcript) per kind of
failure.  Target (issue 11): 0 crashes, 0 hangs, false refusals counted and
explained, none on the realistic programs.  Exit status 1 when a crash, a
hang or a false refusal of a control or realistic program was seen.
"""

from __future__ import annotations

import argparse
import pickle
import signal
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cmmvision.testing.fuzz import (
    Campaign,
    FuzzRunner,
    RngSource,
    demo_program,
    generate_program,
)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--programs", type=int, default=10000, help="random programs (10000)")
    ap.add_argument("--seed", type=int, default=0, help="campaign seed (0)")
    ap.add_argument("--demo", type=int, default=20,
                    help="demo programs with client habits (20)")
    ap.add_argument("--realistic", type=int, default=100,
                    help="generated realistic inspections (100)")
    ap.add_argument("--max-steps", type=int, default=25, help="most steps per program (25)")
    ap.add_argument("--report", type=Path, default=None,
                    help="write reproducers of the failures here")
    ap.add_argument("--save", type=Path, default=None,
                    help="keep this run's totals (a pickle) for --merge")
    ap.add_argument("--merge", type=Path, nargs="+", default=None,
                    help="print the tables of saved chunks together (plays nothing)")
    args = ap.parse_args(argv)
    if args.merge:
        return _merge(args.merge, args.report)
    if min(args.programs, args.demo, args.realistic) < 0 or args.max_steps < 1:
        ap.error("--programs, --demo and --realistic must be >= 0, --max-steps >= 1")

    def stop(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)  # like Ctrl-C: the tables of what was played
    runner = FuzzRunner()
    fuzz, demo, real = Campaign(), Campaign(realistic=True), Campaign(realistic=True)

    def save() -> None:
        if args.save is not None:  # written whole: a killed run keeps its last save
            tmp = args.save.with_name(args.save.name + ".tmp")
            with tmp.open("wb") as fh:
                pickle.dump({"seed": args.seed, "max_steps": args.max_steps, "demo": demo,
                             "realistic": real, "random": fuzz}, fh)
            tmp.replace(args.save)
    t0 = t1 = time.perf_counter()
    interrupted = False
    try:
        for i in tqdm(range(args.demo), desc="demo", file=sys.stderr):
            src = RngSource(np.random.default_rng([args.seed, 1, i]))
            demo.add(runner.run(demo_program(src), i))
        demo.seconds = time.perf_counter() - t0
        t1 = time.perf_counter()
        for i in tqdm(range(args.realistic), desc="realistic", file=sys.stderr):
            src = RngSource(np.random.default_rng([args.seed, 2, i]))
            real.add(runner.run(runner.realistic(src), i))
            if (i + 1) % 10 == 0:
                real.seconds = time.perf_counter() - t1
                save()
        real.seconds = time.perf_counter() - t1
        t1 = time.perf_counter()
        for i in tqdm(range(args.programs), desc="random", file=sys.stderr):
            src = RngSource(np.random.default_rng([args.seed, 0, i]))
            fuzz.add(runner.run(generate_program(src, runner.cell, max_steps=args.max_steps),
                                i))
            if (i + 1) % 50 == 0:
                fuzz.seconds = time.perf_counter() - t1
                save()
    except KeyboardInterrupt:  # Ctrl-C: the table of what was played so far
        interrupted = True
    finally:
        fuzz.seconds = time.perf_counter() - t1
        runner.close()
    if interrupted:
        print("(interrupted: the tables count the programs played so far)")

    save()
    return _report(demo, real, fuzz, f"seed {args.seed}", args.max_steps, args.report)


def _report(demo: Campaign, real: Campaign, fuzz: Campaign, seeds: str, max_steps: int,
            report: Path | None) -> int:
    print(f"== the demo's program with client habits (collision/demo/demo.prg, {seeds})")
    print(demo.table())
    print()
    print(f"== realistic inspections (generated, clean when run alone; {seeds}; "
          "every refusal but 'crash' is false)")
    print(real.table())
    print()
    print(f"== random programs ({seeds}, at most {max_steps} steps)")
    print(fuzz.table())
    if report is not None:
        parts = [f"### {name}: {kind}\n{res.report()}\n"
                 for name, camp in (("demo", demo), ("realistic", real), ("random", fuzz))
                 for kind, res in camp.examples.items()]
        report.write_text("\n".join(parts) or "nothing to report\n", encoding="utf-8")
        print(f"\nreproducers: {report}")
    bad_real = [r for c in (demo, real) for r in c.refusals if r.verdict != "crash"]
    bad = (fuzz.failures or demo.failures or real.failures or bad_real
           or any(r.control and r.runs for r in fuzz.refusals))
    return 1 if bad else 0


def _merge(files: list[Path], report: Path | None) -> int:
    """The tables of saved chunks together (``--save`` of each chunk)."""
    fuzz, demo, real = Campaign(), Campaign(realistic=True), Campaign(realistic=True)
    seeds, steps = [], set()
    for path in files:
        with path.open("rb") as fh:
            chunk = pickle.load(fh)  # noqa: S301 - our own chunk files
        seeds.append(str(chunk["seed"]))
        steps.add(chunk["max_steps"])
        demo.merge(chunk["demo"])
        real.merge(chunk["realistic"])
        fuzz.merge(chunk["random"])
    print(f"(merged {len(files)} chunks; times are summed over the chunks)")
    return _report(demo, real, fuzz, f"seeds {', '.join(seeds)}", max(steps), report)


if __name__ == "__main__":
    sys.exit(main())
