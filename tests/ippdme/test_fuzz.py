"""Fuzzing the I++ grammar and framing with hypothesis.

Random and mutated lines (seeds: hand-written lines below, plus the NIST
records when the NIST folder is present) must only ever raise
``ParseError``, never hang, and well-formed ASTs must survive format -> parse.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cmmvision.exceptions import ConnectionClosed
from cmmvision.ippdme.program import nist_data_dir, read_nist_records
from cmmvision.ippdme.protocol import (
    Command,
    EventTag,
    Name,
    Number,
    ParseError,
    String,
    format_command,
    format_number,
    parse_command,
    parse_number,
    parse_response,
)
from cmmvision.ippdme.transport import FramingError, memory_pipe

SEEDS = [
    "00001 StartSession()",
    "00012 GoTo(X(10), Y(20.5), Z(-3.25E+002), Tool.A(45))",
    "00015 PtMeas(X(199.998), Y(250.123), Z(300.002), IJK(0, 0, 1))",
    "00016 SetProp(Tool.PtMeasPar.Approach.Act(5))",
    "00017 GetProp(Tool.PtMeasPar.Speed(), FoundTool.Name())",
    "E0553 OnMoveReportE(Time(1), Dis(20), X(), Y(), Z())",
    "00049 StopDaemon(E0553)",
    '00003 ChangeTool("Probe1")',
    "00004 SetCsyTransformation(PartCsy, 1, 2, 3, 90, 0, 45)",
    "00005 ScanOnLine(0,0,0,10,0,0,0,0,1,0.5)",
    "00012 &",
    "00012 %",
    "00005 # X(99.93), Y(17.148), Z(.5)",
    '00003 ! Error(3, 2500, "GoTo", "Machine limit encountered [Move Out Of Limits]")',
    'E0000 # KeyPress("Done")',
    "00010 # ChangeToolAction(Switch, X(1), Y(2), Z(3))",
    "00011 # Tool.CollisionVolume(OBB,1,2,3,4,5,6,1,0,0,0,1,0,0,0,1)",
    "00007 # 1.0, 2.0, 3.0, 4, 5, 6",
]


def _nist_seeds() -> list[str]:
    root = nist_data_dir() or Path("ippdme-nist-not-found")
    folder = root / "testSuiteUtilities" / "I++test_files"
    out: list[str] = []
    if folder.is_dir():
        for name in ("allCmdOK.prg", "allResOK.res", "parserCmdErrors.prg",
                     "parserResErrors.res", "DCXpart.res"):
            with_path = folder / name
            if with_path.is_file():
                out += read_nist_records(with_path)
    return out


CORPUS = SEEDS + _nist_seeds()
ALPHABET = st.sampled_from(list('0123456789E ().,"#!&%+-eXYZIJKToolGPtMeas_\t\r\n\x00\xff'))
FUZZ = settings(max_examples=400, deadline=500,
                suppress_health_check=[HealthCheck.too_slow])


def _parse_all(line: str) -> None:
    for fn in (parse_command, parse_response):
        for strict in (True, False):
            try:
                fn(line, strict=strict)
            except ParseError as exc:
                assert 0 <= exc.code <= 9999


@FUZZ
@given(st.text(alphabet=ALPHABET, max_size=120))
def test_fuzz_random_lines_only_raise_parse_error(line: str) -> None:
    _parse_all(line)


@FUZZ
@given(st.text(max_size=80))
def test_fuzz_arbitrary_unicode_only_raises_parse_error(line: str) -> None:
    _parse_all(line)


@st.composite
def mutated(draw: st.DrawFn) -> str:
    line = list(draw(st.sampled_from(CORPUS)))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["insert", "delete", "replace", "duplicate", "truncate"]))
        pos = draw(st.integers(0, max(len(line) - 1, 0)))
        if op == "insert":
            line.insert(pos, draw(ALPHABET))
        elif op == "delete" and line:
            del line[pos]
        elif op == "replace" and line:
            line[pos] = draw(ALPHABET)
        elif op == "duplicate" and line:
            end = draw(st.integers(pos, len(line)))
            line[pos:pos] = line[pos:end]
        elif op == "truncate":
            line = line[:pos]
    return "".join(line)


@FUZZ
@given(mutated())
def test_fuzz_mutated_corpus_lines_only_raise_parse_error(line: str) -> None:
    _parse_all(line)


finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
names = st.from_regex(r"[A-Z][A-Za-z0-9]{0,8}", fullmatch=True)
leaf = st.one_of(
    finite.map(lambda v: Number(float(format_number(v)))),
    st.from_regex(r'[ -!#-~]{1,12}', fullmatch=True).map(String),
    st.integers(1, 9999).map(lambda n: EventTag(f"E{n:04d}")),
    names.map(lambda n: Name(n, None)),
)
args = st.recursive(
    leaf,
    lambda inner: st.builds(lambda p, a: Name(p, tuple(a)),
                            st.lists(names, min_size=1, max_size=3).map(".".join),
                            st.lists(inner, max_size=4)),
    max_leaves=12,
)


@settings(max_examples=150, deadline=1000, suppress_health_check=[HealthCheck.too_slow])
@given(names.filter(lambda n: not n.endswith("E")), st.integers(1, 99999),
       st.lists(args, max_size=5))
def test_fuzz_format_then_parse_is_identity_for_any_well_formed_command(
        name: str, tag: int, arguments: list) -> None:
    cmd = Command(f"{tag:05d}", name, tuple(arguments))
    assert parse_command(format_command(cmd), strict=False) == cmd


@FUZZ
@given(st.dictionaries(st.sampled_from(["X", "Y", "Z", "Tool.A", "Tool.B", "Tool.C"]),
                       finite, min_size=1))
def test_fuzz_strict_goto_accepts_every_axis_set(axes_mm: dict[str, float]) -> None:
    items = tuple(Name(k, (Number(float(format_number(v))),)) for k, v in axes_mm.items())
    cmd = Command("00001", "GoTo", items)
    assert parse_command(format_command(cmd)) == cmd


@FUZZ
@given(st.floats(allow_nan=False, allow_infinity=False, min_value=-9.99e7, max_value=9.99e7))
def test_fuzz_number_format_parses_back_within_rounding(value: float) -> None:
    text = format_number(value)
    assert len(text) <= 16 and "e" not in text
    # 6 decimals round by at most 5e-7; the float itself carries a few ulps more
    # at large magnitudes (67108864.3984375 formats as ...398438).
    assert parse_number(text) == pytest.approx(value, abs=5e-7 + 4 * math.ulp(value))


@settings(max_examples=60, deadline=2000, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.binary(max_size=300), max_size=12), st.integers(16, 200))
def test_fuzz_transport_on_random_bytes_never_hangs(chunks: list[bytes], max_line: int) -> None:
    async def main() -> int:
        a, b = await memory_pipe(max_line=max_line)
        for chunk in chunks:
            a.write_raw(chunk)
        await a.aclose()
        lines = 0
        async with asyncio.timeout(2):
            while True:
                try:
                    line = await b.read_line()
                except FramingError:
                    continue
                except ConnectionClosed:
                    return lines
                assert "\r" not in line and "\n" not in line and len(line) + 2 <= max_line
                lines += 1
    data = b"".join(chunks)
    assert asyncio.run(main()) <= data.count(b"\r\n")


@settings(max_examples=40, deadline=3000, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(mutated(), st.text(alphabet=ALPHABET, max_size=60)), max_size=15))
def test_fuzz_client_survives_any_server_lines(noise: list[str]) -> None:
    """Garbage from the server never kills the client's reader or hangs a transaction."""
    from cmmvision.ippdme.client import Client

    async def main() -> None:
        a, b = await memory_pipe()
        client = Client(a, ack_timeout=2)
        for line in noise:
            b.write_raw(line.encode("latin-1", "replace") + b"\r\n")
        home = asyncio.create_task(client.send("Home"))
        async with asyncio.timeout(2):
            sent = await b.read_line()
            b.write_raw(sent[:5].encode() + b" &\r\n" + sent[:5].encode() + b" %\r\n")
            tr = await home
            await tr.done
        assert client.closed is None
        await client.close()
    asyncio.run(main())
