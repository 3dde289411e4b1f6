"""Tests of I++ program files (cmmvision.ippdme.program)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cmmvision.exceptions import InputError
from cmmvision.ippdme.program import (
    ProgramStep,
    TagCounter,
    assign_tags,
    parse_program,
    program_text,
    read_nist_records,
    read_program,
)
from cmmvision.ippdme.protocol import Command, axes, parse_command

PROGRAM = """\
// park above the part
00010 StartSession()

GoTo(X(50), Y(50), Z(175))
   # an indented comment
E0001 OnMoveReportE(Time(0.5), X(), Y(), Z())
PtMeas(X(75), Y(50), Z(40), IJK(-1, 0, 0))
AbortE()
00002 EndSession()
"""


def test_read_program_keeps_line_numbers_and_tags(tmp_path: Path) -> None:
    path = tmp_path / "prog.txt"
    path.write_text(PROGRAM)
    steps = read_program(path)
    assert [s.line for s in steps] == [2, 4, 6, 7, 8, 9]
    assert [s.command.name for s in steps] == ["StartSession", "GoTo", "OnMoveReportE",
                                               "PtMeas", "AbortE", "EndSession"]
    # written tags are kept; assigned ones never reuse them (00002, E0001 taken)
    assert [s.command.tag for s in steps] == ["00010", "00001", "E0001", "00003", "E0002",
                                              "00002"]
    line, cmd = steps[1]
    assert line == 4 and cmd.args == axes(x=50, y=50, z=175)


def test_read_program_bad_line_names_file_line_and_code(tmp_path: Path) -> None:
    path = tmp_path / "bad.prg"
    path.write_text("GoTo(X(1))\n\nGoTo(X(1.2.3))\n")
    with pytest.raises(InputError) as info:
        read_program(path)
    err = info.value
    assert err.file == str(path) and err.where == "line 3"
    assert "I++ error 0509" in str(err) and "BAD NUMBER TWO DECIMAL POINTS" in str(err)
    assert "expected an I++ DME command" in str(err)


def test_read_program_rejects_binary_and_missing_files(tmp_path: Path) -> None:
    path = tmp_path / "bin.prg"
    path.write_bytes(b"GoTo(X(1))\nGoTo(X(\xff))\n")
    with pytest.raises(InputError, match=r"line 2: byte 0xff is not 7-bit ASCII"):
        read_program(path)
    with pytest.raises(InputError, match="cannot read program"):
        read_program(tmp_path / "missing.prg")


def test_parse_program_strict_refuses_unknown_commands() -> None:
    text = "Home()\nGetSupportedCommands()\n"
    assert [s.command.name for s in parse_program(text)] == ["Home", "GetSupportedCommands"]
    with pytest.raises(InputError, match=r"<program>: line 2: BAD COMMAND NAME \(I\+\+ error 0507"):
        parse_program(text, strict=True)


def test_assign_tags_separate_counters_and_skip() -> None:
    cmds = [parse_command("00007 Home()"), parse_command("E0009 AbortE()"),
            parse_command("00007 ClearAllErrors()")]
    fresh = assign_tags(cmds, start=5, skip={"00006"})
    assert [c.tag for c in fresh] == ["00005", "E0005", "00007"]
    assert [c.name for c in fresh] == [c.name for c in cmds]


def test_tag_counter_wraps_and_reports_exhaustion() -> None:
    counter = TagCounter(9999)
    assert [counter.next(True), counter.next(True)] == ["E9999", "E0001"]
    full = TagCounter(1, skip={f"E{n:04d}" for n in range(1, 10000)})
    with pytest.raises(RuntimeError, match="no free"):
        full.next(True)


def test_program_text_round_trips() -> None:
    steps = parse_program(PROGRAM)
    again = parse_program(program_text(steps))
    assert [s.command for s in again] == [s.command for s in steps]
    assert program_text([Command("00001", "Home")]) == "00001 Home()\n"
    assert isinstance(steps[0], ProgramStep)


def test_read_nist_records_framing(tmp_path: Path) -> None:
    path = tmp_path / "x.prg"
    path.write_bytes(b"00001 StartSession()\r\n\\\\\r\n00002 Get(X()\r\n)\r\n\\\\\r\n"
                     b":\r\n:\r\ncomment\r\n")
    assert read_nist_records(path) == ["00001 StartSession()", "00002 Get(X()\r\n)"]
    (tmp_path / "empty.prg").write_bytes(b"hello\r\n")
    with pytest.raises(InputError, match="no NIST records"):
        read_nist_records(tmp_path / "empty.prg")


def test_read_nist_log_entries(tmp_path: Path) -> None:
    from cmmvision.ippdme.program import LogEntry, read_nist_log

    path = tmp_path / "GoTo_Client.log"
    path.write_bytes(b"04:08:12_08:20:57 *********** Starting DME file: x.prg **********\r\n"
                     b"04:08:12_08:20:57 Sent: 00001 StartSession()\r\r\n\r\n"
                     b"04:08:12_08:20:58 Received: 00001 &\r\r\n\r\n"
                     b"04:08:12_08:21:00 received: 00001 %\r\r\n")
    assert read_nist_log(path) == [
        LogEntry(30057.0, "sent", "00001 StartSession()", "04:08:12_08:20:57"),
        LogEntry(30058.0, "received", "00001 &", "04:08:12_08:20:58"),
        LogEntry(30060.0, "received", "00001 %", "04:08:12_08:21:00"),
    ]
    (tmp_path / "empty.log").write_text("nothing here\n")
    with pytest.raises(InputError, match="no log lines"):
        read_nist_log(tmp_path / "empty.log")
