"""Conformance with NIST's I++ DME test suite (command and response parsers).

Runs over every record of the NIST ``.prg`` and ``.res`` files listed in
``expected_verdicts.tsv`` when the NIST data folder is present
(``$CMMVISION_NIST_DIR``, or ``shared/ippdme-nist`` beside the checkout:
``../shared/ippdme-nist`` from the repository root); it is skipped,
saying so, otherwise.  The data is read in place, never copied.
"""

from __future__ import annotations

import csv
from functools import cache

import pytest

from cmmvision.ippdme.program import nist_data_dir
from cmmvision.ippdme.protocol import (
    Name,
    Number,
    ParseError,
    format_command,
    format_response,
    parse_command,
    parse_response,
)

NIST = nist_data_dir()
pytestmark = pytest.mark.skipif(
    NIST is None,
    reason="NIST I++ DME test data not found (set CMMVISION_NIST_DIR, or put it at "
           "../shared/ippdme-nist beside the checkout); conformance test skipped",
)


@cache
def _records(rel: str) -> tuple[str, ...]:
    """The strings of a NIST .prg/.res file: each ends at a ``\\\\`` CR LF line."""
    assert NIST is not None
    data = (NIST / rel).read_bytes()
    out = []
    i = 0
    while not data.startswith(b":\r\n", i):
        j = data.find(b"\\\\\r\n", i)
        if j < 0:
            break
        text = data[i:j].decode("latin-1")
        out.append(text[:-2] if text.endswith("\r\n") else text)
        i = j + 4
    return tuple(out)


@cache
def _rows() -> tuple[dict[str, str], ...]:
    assert NIST is not None
    with open(NIST / "expected_verdicts.tsv", newline="", encoding="latin-1") as fh:
        return tuple(csv.DictReader(fh, delimiter="\t"))


def _record(row: dict[str, str]) -> str:
    text = _records(row["file"])[int(row["record"]) - 1]
    shown = text.replace("\r", "\\r").replace("\n", "\\n").replace("\t", "\\t")
    # the TSV drops the record's final line end (CR LF, or a lone LF once)
    assert shown == row["text"] or shown.removesuffix("\\n") == row["text"], row
    return text


def _verdict(row: dict[str, str], text: str, *, strict: bool) -> tuple[str, str]:
    try:
        if row["kind"] == "command":
            parse_command(text, strict=strict)
        else:
            parse_response(text, strict=strict)
    except ParseError as exc:
        return "reject", f"{exc.code:04d}"
    return "accept", ""


def test_conformance_every_nist_record_gets_nists_verdict_and_code() -> None:
    rows = _rows()
    assert len(rows) == 5307
    disagree = []
    for row in rows:
        text = _record(row)
        got, code = _verdict(row, text, strict=True)
        want = row["nist_parser"]
        want_code = row["nist_parser_ipp_error"] if row["kind"] == "command" else ""
        if got != want or (want_code and code != want_code):
            disagree.append((row["file"], row["record"], text, want, want_code, got, code))
    agreement = 1 - len(disagree) / len(rows)
    print(f"NIST parser agreement: {agreement:.2%} of {len(rows)} records")
    assert disagree == []


def test_conformance_counts_match_nist_totals() -> None:
    counts: dict[tuple[str, str], int] = {}
    for row in _rows():
        got, _ = _verdict(row, _record(row), strict=True)
        counts[row["kind"], got] = counts.get((row["kind"], got), 0) + 1
    assert counts == {("command", "accept"): 1494, ("command", "reject"): 271,
                      ("response", "accept"): 3390, ("response", "reject"): 152}


def test_conformance_lenient_accepts_everything_nist_accepts_and_server_quirks() -> None:
    quirks = 0
    for row in _rows():
        text = _record(row)
        if row["nist_parser"] == "accept":
            assert _verdict(row, text, strict=False)[0] == "accept", text
        elif row["kind"] == "response" and "Error(" in text and (
                "Incorrect Arguments" in text or "Bad Argument" in text):
            # NIST's own server capitalises these texts; a client must accept them
            resp = parse_response(text, strict=False)
            assert resp.error is not None and resp.error.code in (502, 509)
            quirks += 1
    assert quirks == 19


def _numbers(obj: object) -> list[float]:
    """Every number inside a parsed line, in order."""
    if isinstance(obj, Number):
        return [obj.value]
    if isinstance(obj, Name):
        return [v for a in obj.args or () for v in _numbers(a)]
    if isinstance(obj, (tuple, list)):
        return [v for a in obj for v in _numbers(a)]
    return []


def test_conformance_accepted_records_round_trip_through_the_formatter() -> None:
    for row in _rows():
        if row["nist_parser"] != "accept":
            continue
        text = _record(row)
        if row["kind"] == "command":
            cmd = parse_command(text)
            line = format_command(cmd)
            again = parse_command(line)
            assert format_command(again) == line and again.name == cmd.name, text
            got, want = _numbers(again.args), _numbers(cmd.args)
        else:
            resp = parse_response(text, strict=True)
            line = format_response(resp)
            back = parse_response(line, strict=True)
            assert format_response(back) == line and back.kind == resp.kind, text
            got, want = _numbers(back.items), _numbers(resp.items)
            assert back.error == resp.error
        # canonical output keeps 6 decimals: within half a unit of the 6th decimal
        assert got == pytest.approx(want, abs=5.01e-7, rel=1e-15), text


def test_conformance_recorded_nist_traffic_parses() -> None:
    """Every line of NIST's 64 recorded client/server runs parses (lenient, as a client
    or proxy reads them), except the deliberately bad commands of the two error files."""
    from cmmvision.ippdme.program import read_nist_log

    assert NIST is not None
    logs = sorted((NIST / "testSuiteUtilities" / "I++test_files" / "ClientServerLogs")
                  .glob("*Client.log"))
    assert len(logs) == 64
    entries = bad_commands = 0
    for log in logs:
        for entry in read_nist_log(log):
            entries += 1
            if entry.direction == "received":
                parse_response(entry.line)
                continue
            try:
                parse_command(entry.line, strict=False)
            except ParseError:
                assert log.name in ("parserCmdErrors_Client.log", "numbersErrorCmd_Client.log")
                bad_commands += 1
    assert entries > 6000 and bad_commands == 51
