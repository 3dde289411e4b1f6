"""Differential fuzzing campaign: random programs through the guard in front of the virtual CMM.

Each program (:func:`cmmvision.testing.fuzz.generate_program`, seeded by
``(seed, index)``) is played through the guard in front of the virtual CMM of
the demo's true cell, in memory; every refusal is judged by the virtual CMM
alone from the state at the refusal (:mod:`cmmvision.testing.fuzz`).  Also
played: ``--realistic`` variants of the demo's own program with real
clients' habits, where any refusal other than one that saves the machine is
a false one.

    .venv/bin/python benchmarks/bench_fuzz.py [--programs 10000] [--seed 0]
        [--realistic 50] [--report fuzz-report.txt]

Prints: programs, commands, crashes (2504), hangs, refusals by the oracle's
verdict, false refusals grouped by the guard's reason, time.  ``--report``
writes one reproducer (program, problems, wire transcript) per kind of
failure.  Target (issue 11): 0 crashes, 0 hangs, false refusals counted and
explained, none on the realistic programs.  Exit status 1 when a crash, a
hang or a false refusal of a control or realistic program was seen.
"""

from __future__ import annotations

import argparse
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
    ap.add_argument("--realistic", type=int, default=50,
                    help="demo programs with client habits (50)")
    ap.add_argument("--max-steps", type=int, default=25, help="most steps per program (25)")
    ap.add_argument("--report", type=Path, default=None,
                    help="write reproducers of the failures here")
    args = ap.parse_args(argv)
    if args.programs < 0 or args.realistic < 0 or args.max_steps < 1:
        ap.error("--programs and --realistic must be >= 0, --max-steps >= 1")

    runner = FuzzRunner()
    fuzz, real = Campaign(), Campaign()
    t0 = time.perf_counter()
    try:
        for i in tqdm(range(args.realistic), desc="realistic", file=sys.stderr):
            src = RngSource(np.random.default_rng([args.seed, 1, i]))
            real.add(runner.run(demo_program(src), i))
        real.seconds = time.perf_counter() - t0
        t1 = time.perf_counter()
        for i in tqdm(range(args.programs), desc="random", file=sys.stderr):
            src = RngSource(np.random.default_rng([args.seed, 0, i]))
            fuzz.add(runner.run(generate_program(src, runner.cell, max_steps=args.max_steps),
                                i))
        fuzz.seconds = time.perf_counter() - t1
    finally:
        runner.close()

    print(f"== realistic programs (collision/demo/demo.prg with client habits, seed "
          f"{args.seed})")
    print(real.table())
    print()
    print(f"== random programs (seed {args.seed}, at most {args.max_steps} steps)")
    print(fuzz.table())
    if args.report is not None:
        parts = [f"### {kind}\n{res.report()}\n" for camp in (real, fuzz)
                 for kind, res in camp.examples.items()]
        args.report.write_text("\n".join(parts) or "nothing to report\n", encoding="utf-8")
        print(f"\nreproducers: {args.report}")
    bad_real = [r for r in real.refusals if r.verdict not in ("crash", "cmm-refuses")]
    bad = (fuzz.failures or real.failures or bad_real
           or any(r.control for r in fuzz.refusals))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
