"""I++ DME grammar: robustness on >= 100k random and mutated lines, and speed.

Run:  .venv/bin/python benchmarks/bench_protocol.py [--lines N] [--seed S]

1. Robustness: N lines (default 100 000; half random text over an I++-ish
   alphabet with control and 8-bit characters, half mutations of a seed
   corpus: insert / delete / replace / duplicate / truncate, 1-4 edits each)
   go through all four parsers (command and response, strict and lenient).
   Reported: lines accepted and rejected per parser, crashes (any exception
   other than ``ParseError``; must be 0), median and worst time per line
   (a hang would show as a huge worst time).  Times are this thread's CPU
   time (``time.thread_time``), so other processes on a shared machine do
   not inflate them.
2. Speed: median microseconds per call for typical lines (strict command
   parse, lenient response parse, formatting) and lines/s.  The guard's
   budget is 0.2 ms per non-moving command in total, so a parse must be
   well under 50 us.
3. Transport: wall-clock round trip of one line through an echo peer
   (write_line -> read_line -> write_line -> read_line) over the in-memory
   pipe and over TCP loopback, median and p99 over 2000 round trips; this is
   the floor of what any proxy hop adds.

The seed corpus is a few hand-written lines plus, when present, NIST's
command and response files (read in place from ``$CMMVISION_NIST_DIR`` or
``../shared/ippdme-nist`` beside the checkout; never copied).
"""

from __future__ import annotations

import argparse
import asyncio
import random
import statistics
import sys
import time
from pathlib import Path

from cmmvision.ippdme.program import nist_data_dir, read_nist_records
from cmmvision.ippdme.protocol import (
    ParseError,
    format_command,
    format_response,
    parse_command,
    parse_response,
)
from cmmvision.ippdme.transport import (
    LineStream,
    memory_pipe,
    open_connection,
    server_address,
    start_server,
)

SEEDS = [
    "00001 StartSession()",
    "00012 GoTo(X(10), Y(20.5), Z(-3.25E+002), Tool.A(45))",
    "00015 PtMeas(X(199.998), Y(250.123), Z(300.002), IJK(0, 0, 1))",
    "00016 SetProp(Tool.PtMeasPar.Approach.Act(5))",
    "00017 GetProp(Tool.PtMeasPar.Speed(), FoundTool.Name())",
    "E0553 OnMoveReportE(Time(1), Dis(20), X(), Y(), Z())",
    '00003 ChangeTool("Probe1")',
    "00012 &",
    "00005 # X(99.93), Y(17.148), Z(.5)",
    '00003 ! Error(3, 2500, "GoTo", "Machine limit encountered [Move Out Of Limits]")',
    'E0000 # KeyPress("Done")',
]
ALPHABET = list('0123456789E ().,"#!&%+-eXYZIJKToolGPtMeas') + ["\t", "\r", "\n", "\x00",
                                                                "\xff", "\x7f"]
PARSERS = {
    "command strict": lambda s: parse_command(s, strict=True),
    "command lenient": lambda s: parse_command(s, strict=False),
    "response strict": lambda s: parse_response(s, strict=True),
    "response lenient": lambda s: parse_response(s, strict=False),
}


def corpus() -> list[str]:
    root = nist_data_dir() or Path("ippdme-nist-not-found")
    folder = root / "testSuiteUtilities" / "I++test_files"
    lines = list(SEEDS)
    if folder.is_dir():
        for path in sorted(folder.glob("*.prg")) + sorted(folder.glob("*.res")):
            lines += read_nist_records(path)
    return lines


def mutate(rng: random.Random, line: str) -> str:
    chars = list(line)
    for _ in range(rng.randint(1, 4)):
        op = rng.choice(("insert", "delete", "replace", "duplicate", "truncate"))
        pos = rng.randrange(len(chars) + 1)
        if op == "insert":
            chars.insert(pos, rng.choice(ALPHABET))
        elif op == "delete" and pos < len(chars):
            del chars[pos]
        elif op == "replace" and pos < len(chars):
            chars[pos] = rng.choice(ALPHABET)
        elif op == "duplicate":
            end = rng.randint(pos, len(chars))
            chars[pos:pos] = chars[pos:end]
        elif op == "truncate":
            chars = chars[:pos]
    return "".join(chars)


def random_line(rng: random.Random) -> str:
    n = rng.randint(0, 100)
    head = rng.choice(["", "00001 ", "E0001 ", "00001 # ", "00001 ! ", "E0000 # "])
    return head + "".join(rng.choice(ALPHABET) for _ in range(n))


def robustness(n_lines: int, seed: int) -> int:
    rng = random.Random(seed)
    seeds = corpus()
    lines = [random_line(rng) if k % 2 else mutate(rng, rng.choice(seeds))
             for k in range(n_lines)]
    print(f"\n1. Robustness: {n_lines} lines ({n_lines - n_lines // 2} mutated from "
          f"{len(seeds)} seed lines, {n_lines // 2} random), seed {seed}")
    print(f"{'parser':<18}{'accepted':>10}{'rejected':>10}{'crashes':>9}"
          f"{'median us':>11}{'p99.9 us':>10}{'worst us':>10}")
    total_crashes = 0
    for name, fn in PARSERS.items():
        accepted = rejected = crashes = 0
        times = []
        for line in lines:
            t0 = time.thread_time()
            try:
                fn(line)
                accepted += 1
            except ParseError:
                rejected += 1
            except Exception as exc:  # a crash: must never happen
                crashes += 1
                if crashes <= 3:
                    print(f"   CRASH {type(exc).__name__}: {exc} on {line!r}")
            times.append(time.thread_time() - t0)
        total_crashes += crashes
        print(f"{name:<18}{accepted:>10}{rejected:>10}{crashes:>9}"
              f"{statistics.median(times) * 1e6:>11.1f}"
              f"{sorted(times)[int(len(times) * 0.999)] * 1e6:>10.1f}{max(times) * 1e6:>10.0f}")
    print(f"crashes in total: {total_crashes}")
    return total_crashes


def per_call_us(fn, arg, repeat: int = 7, number: int = 2000) -> float:
    best = []
    for _ in range(repeat):
        t0 = time.thread_time()
        for _ in range(number):
            fn(arg)
        best.append((time.thread_time() - t0) / number)
    return statistics.median(best) * 1e6


def speed() -> None:
    cases = [
        ("parse command strict", lambda s: parse_command(s), "00012 GoTo(X(10), Y(20), Z(30))"),
        ("parse command strict", lambda s: parse_command(s),
         "00015 PtMeas(X(199.998), Y(250.123), Z(300.002), IJK(0, 0, 1))"),
        ("parse command strict", lambda s: parse_command(s), "00005 Get(X(), Y(), Z())"),
        ("parse command lenient", lambda s: parse_command(s, strict=False),
         "00012 GoTo(X(10), Y(20), Z(30))"),
        ("parse response", lambda s: parse_response(s), "00005 # X(99.93), Y(17.148), Z(3.5)"),
        ("parse response", lambda s: parse_response(s), "00012 &"),
        ("parse response", lambda s: parse_response(s),
         '00003 ! Error(3, 2500, "GoTo", "Machine limit encountered [Move Out Of Limits]")'),
    ]
    goto = parse_command("00015 PtMeas(X(199.998), Y(250.123), Z(300.002), IJK(0, 0, 1))")
    data = parse_response("00005 # X(99.93), Y(17.148), Z(3.5)")
    print("\n2. Speed (CPU time, median of 7 x 2000 calls; budget per parse << 50 us)")
    print(f"{'operation':<24}{'us/call':>9}{'lines/s':>10}  line")
    rows = [(label, per_call_us(fn, line), line) for label, fn, line in cases]
    rows.append(("format command", per_call_us(format_command, goto), goto.format()))
    rows.append(("format response", per_call_us(format_response, data), data.format()))
    for label, us, line in rows:
        print(f"{label:<24}{us:>9.1f}{1e6 / us:>10.0f}  {line[:60]}")
    worst = max(us for label, us, _ in rows if label.startswith("parse"))
    print(f"slowest typical parse: {worst:.1f} us = {worst / 50:.2f} x the 50 us ceiling, "
          f"{worst / 200:.3f} x the guard's 0.2 ms budget")


async def _round_trips(client: LineStream, n: int) -> list[float]:
    line = "00012 GoTo(X(10), Y(20), Z(30))"
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        await client.write_line(line)
        await client.read_line()
        times.append(time.perf_counter() - t0)
    return times


async def _echo(stream: LineStream) -> None:
    async for line in stream:
        await stream.write_line(line)


async def _transport(n: int) -> list[tuple[str, list[float]]]:
    a, b = await memory_pipe()
    echo = asyncio.create_task(_echo(b))
    mem = await _round_trips(a, n)
    await a.aclose()
    await echo
    server = await start_server(_echo, port=0)
    async with server:
        client = await open_connection(*server_address(server))
        tcp = await _round_trips(client, n)
        await client.aclose()
    return [("memory pipe", mem), ("TCP loopback", tcp)]


def transport(n: int = 2000) -> None:
    print(f"\n3. Transport round trip of one line through an echo peer ({n} trips, wall clock)")
    print(f"{'link':<16}{'median us':>10}{'p99 us':>10}")
    for label, times in asyncio.run(_transport(n)):
        times.sort()
        print(f"{label:<16}{statistics.median(times) * 1e6:>10.1f}"
              f"{times[int(len(times) * 0.99)] * 1e6:>10.1f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lines", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=20261213)
    args = ap.parse_args(argv)
    crashes = robustness(args.lines, args.seed)
    speed()
    transport()
    return 1 if crashes else 0


if __name__ == "__main__":
    sys.exit(main())
