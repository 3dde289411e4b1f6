"""Unit tests of the I++ DME grammar (cmmvision.ippdme.protocol)."""

from __future__ import annotations

import math

import pytest

from cmmvision.exceptions import ProtocolError
from cmmvision.ippdme import errors
from cmmvision.ippdme.protocol import (
    ACK,
    DATA,
    DONE,
    ERROR,
    Command,
    Error,
    EventTag,
    Name,
    Number,
    ParseError,
    Response,
    String,
    axes,
    enum,
    format_command,
    format_number,
    format_response,
    parse_command,
    parse_number,
    parse_response,
    prop,
)


def code_of(fn, line: str, **kw) -> int:
    with pytest.raises(ParseError) as info:
        fn(line, **kw)
    return info.value.code


# ------------------------------------------------------------------- commands


def test_parse_command_goto_gives_typed_axes() -> None:
    cmd = parse_command("00012 GoTo(X(10), Y(-2.5e1), Z(.5))\r\n")
    assert cmd == Command("00012", "GoTo", axes(x=10, y=-25, z=0.5))
    assert not cmd.is_event
    assert cmd.arg("Y") is not None and cmd.arg("Y").value() == -25.0  # type: ignore[union-attr]
    assert cmd.args[0].args[0].text == "10"  # type: ignore[union-attr]


def test_parse_command_ptmeas_ijk_and_property_paths() -> None:
    cmd = parse_command("00015 PtMeas(X(1), Z(3), IJK(0, 0, 1))")
    assert cmd.arg("IJK").numbers() == (0.0, 0.0, 1.0)  # type: ignore[union-attr]
    cmd = parse_command("00016 SetProp(Tool.PtMeasPar.Approach.Act(5))")
    assert cmd.args == (Name("Tool.PtMeasPar.Approach.Act", (Number(5.0),)),)
    cmd = parse_command("00017 GetProp(Tool.PtMeasPar.Speed(), FoundTool.Name())")
    assert [a.path for a in cmd.args] == ["Tool.PtMeasPar.Speed", "FoundTool.Name"]  # type: ignore[union-attr]
    assert cmd.args[0] == Name("Tool.PtMeasPar.Speed", ())


def test_parse_command_event_tag_argument_and_enums() -> None:
    assert parse_command("00049 StopDaemon(E0553)").args == (EventTag("E0553"),)
    cmd = parse_command("00002 SetCsyTransformation(PartCsy, 1, 2, 3, 90, 0, 45)")
    assert cmd.args[0] == enum("PartCsy") and cmd.args[4] == Number(90.0)
    assert parse_command('00003 ChangeTool("Probe 1")').args == (String("Probe 1"),)


@pytest.mark.parametrize(("line", "code"), [
    ("A2345 GoTo(X(3.1))", 1),            # bad tag character
    ("012345 GoTo(X(3.1))", 2),           # no space at column 6
    ("00000 GoTo(X(2.1))", 1),            # reserved command tag
    ("E0000 AbortE()", 1),                # E0000 is the server's
    ("00001 AbortE()", 1),                # fast-queue command needs an E tag
    ("E0001 GoTo(X(1))", 1),              # ... and only those may have one
    ("00001 home()", 507),                # case sensitive: unknown name
    ("00001 Home", 507),                  # no argument list
    ("00001 Home()x", 507),               # text after the final parenthesis
    ("00001 Home() ", 502),               # no space after the final parenthesis
    ("00001 Go To(X(1))", 502),           # space inside a name
    ("00001 GoTo(X(1 ))", 0),             # space before ')' is fine (0 = accepted)
    ("00001 GoTo ( X(1) , Y(2) )", 0),    # around '(' and ',' too
    ("00001 GoTo(X(1),)", 502),           # trailing comma
    ("00001 GoTo(X(1), X(2))", 502),      # duplicated axis
    ("00001 GoTo(X())", 502),             # GoTo needs values
    ("00001 Get(X(1))", 502),             # Get takes empty items
    ("00001 GoTo(X(1.2.3))", 509),        # two points
    ("00001 GoTo(X(+))", 509),            # no digits
    ("00001 GoTo(X(12345678901234567))", 509),  # 17 digits
    ("00001 GoTo(X(1E1234))", 509),       # 4 exponent digits
    ("00001 GoTo(X(1 E2))", 502),         # space inside a number
    ('00001 ChangeTool("")', 509),        # empty string
    ('00001 ChangeTool("abc)', 509),      # unterminated string
    ("00001 ChangeTool(3)", 509),         # must be a string
    ("00001 StopDaemon(00012)", 509),     # must be an event tag
    ("00001 SetCsyTransformation(PartCsy, 0, 0, 0, 180.1, 0, 0)", 1007),
    ("00001 GoTo(X(1)\x07)", 7),          # a control character
    ("00001 GoTo(X(1\xe9))", 7),          # 8-bit byte
    ("00001 SetProp(Tool.PtMeasPar.Speed.Max(3))", 509),  # only .Act is settable
    ("00001 PtMeas(IJK(0,0,1))", 502),    # IJK alone
    ("00001 PtMeas(X(1), Q(2))", 502),    # not a PtMeas item
])
def test_parse_command_strict_error_numbers(line: str, code: int) -> None:
    if code == 0:
        parse_command(line)
    else:
        assert code_of(parse_command, line) == code


def test_parse_error_carries_tag_and_name_and_is_a_protocol_error() -> None:
    with pytest.raises(ProtocolError, match=r"GoTo: X ARGUMENT USED TWICE \(I\+\+ error 0502\)"):
        parse_command("00077 GoTo(X(1), X(2))")
    with pytest.raises(ParseError) as info:
        parse_command("00077 GoTo(X(1), X(2))")
    assert (info.value.tag, info.value.name, info.value.code) == ("00077", "GoTo", 502)
    with pytest.raises(ParseError) as info:
        parse_command("0x077 GoTo(X(1))")
    assert info.value.tag is None


def test_parse_command_lenient_accepts_2x_and_vendor_commands() -> None:
    assert code_of(parse_command, "00001 GetSupportedCommands()") == 507
    cmd = parse_command("00001 GetSupportedCommands()", strict=False)
    assert cmd.name == "GetSupportedCommands" and cmd.args == ()
    cmd = parse_command("00002 XX.Frobnicate(Mode(Fast), 3, IJK(1, 0, 0))", strict=False)
    assert cmd.name == "XX.Frobnicate"
    assert cmd.args == (prop("Mode", enum("Fast")), Number(3.0), prop("IJK", 1, 0, 0))
    # the lenient grammar still enforces tags, numbers, strings and spaces
    assert code_of(parse_command, "00000 Foo()", strict=False) == 1
    assert code_of(parse_command, "00003 Foo(1..2)", strict=False) == 509
    assert code_of(parse_command, "00003 Foo(a b)", strict=False) == 502
    assert code_of(parse_command, "00003 Foo(X(1)", strict=False) == 502
    assert code_of(parse_command, "00003 FooE()", strict=False) == 1


@pytest.mark.parametrize("text", ["5", "5.", ".5", "-0.75", "+1.2", "1e3", "1.2E-003",
                                  "0000000000000001", "1234567890.123456", "7E+12"])
def test_parse_number_accepts_the_grammar(text: str) -> None:
    assert parse_number(text) == float(text)


@pytest.mark.parametrize("text", ["", "-", "+.", "1.2.3", "1e", "1e1234", "1 ", "0x10",
                                  "NaN", "inf", "12345678901234567", "1,5", "--1"])
def test_parse_number_rejects_everything_else(text: str) -> None:
    with pytest.raises(ParseError) as info:
        parse_number(text)
    assert info.value.code == 509


# ------------------------------------------------------------------ responses


def test_parse_response_kinds() -> None:
    assert parse_response("00012 &") == Response("00012", ACK)
    assert parse_response("00012 %\r\n") == Response("00012", DONE)
    data = parse_response("00005 # X(99.93), Y(17.148)")
    assert data.kind == DATA and data.item("Y").value() == 17.148  # type: ignore[union-attr]
    scan = parse_response("00007 # 1.0, 2.0, 3.0, 4, 5, 6")
    assert [a.value for a in scan.items] == [1, 2, 3, 4, 5, 6]  # type: ignore[union-attr]
    align = parse_response("00008 # (1, 0, 0)", strict=True)
    assert align.items == (Name("", (Number(1.0), Number(0.0), Number(0.0))),)
    ev = parse_response('E0000 # KeyPress("Done")', strict=True)
    assert ev.is_unsolicited and ev.items == (prop("KeyPress", "Done"),)


def test_parse_response_error_record_strict_and_lenient() -> None:
    line = '00003 ! Error(3, 2500, "GoTo", "Machine limit encountered [Move Out Of Limits]")'
    resp = parse_response(line, strict=True)
    assert resp.error == Error(3, 2500, "GoTo", "Machine limit encountered [Move Out Of Limits]")
    # the spec's own example: F3 unquoted; lenient only
    bare = '00003 ! Error(3, 2500, GoTo, "Machine limit encountered [Move Out Of Limits]")'
    assert parse_response(bare).error == resp.error
    assert code_of(parse_response, bare, strict=True) == 502
    # NIST's server texts and server-defined codes: lenient only
    for text in ('00010 ! Error(3, 0502, "x", "Incorrect Arguments")',
                 '00010 ! Error(2, 0512, "me", "No daemons are active")',
                 '00010 ! Error(3, 8001, "GoTo", "guard: stylus hits vise, clearance 0.0 mm")'):
        assert parse_response(text).error is not None
        assert code_of(parse_response, text, strict=True) == 502
    assert code_of(parse_response, '00010 ! Error(12, 0512, "a", "b")') == 502
    assert code_of(parse_response, '00010 ! Error(1, 0512, "a")') == 502


@pytest.mark.parametrize(("line", "strict_ok", "lenient_ok"), [
    ("E0000 &", False, True),             # E0000 only for # and !
    ("00001 & ", False, True),            # & is exactly 7 characters
    ("00001 &x", False, False),
    ("00001 #X(3)", False, True),         # 2.x servers may omit the column-8 space
    ("00000 %", False, True),             # pyippdme's tag for unreadable lines
    ("00001 $ X(3)", False, False),
    ("00001 # ", False, False),           # data line without data
    ("00001 # X(3), Q(4)", False, True),  # Q is no Get/PtMeas item in 1.4
    ("00001 # IsHomed(2)", False, True),
    ("00001 # Tool.CollisionVolume(OBB,1,2,3,4,5,6,1,0,0,0,1,0,0,0,1)", True, True),
    ("00001 # ChangeToolAction(Switch, X(1), Y(2), Z(3))", True, True),
    ("E0000 # PtMeas (X(1), Y(2)) ", True, True),  # NIST accepts these spaces
    ("00001 # Tool. GoToPar.Speed(3)", False, False),
])
def test_parse_response_strict_versus_lenient(line: str, strict_ok: bool,
                                              lenient_ok: bool) -> None:
    for strict, ok in ((True, strict_ok), (False, lenient_ok)):
        if ok:
            parse_response(line, strict=strict)
        else:
            with pytest.raises(ParseError):
                parse_response(line, strict=strict)


# ------------------------------------------------------------------ formatting


@pytest.mark.parametrize(("value", "text"), [
    (10, "10"), (-0.0, "0"), (-1e-9, "0"), (0.5, "0.5"), (1 / 3, "0.333333"),
    (-43.000001, "-43.000001"), (1e-7, "0"), (123456789.123456, "123456789.123456"),
    (12345678901.25, "12345678901.25"), (-1234567890123.4, "-1234567890123.4"),
])
def test_format_number_plain_decimal_at_most_16_chars(value: float, text: str) -> None:
    out = format_number(value)
    assert out == text and len(out) <= 16 and "e" not in out.lower()
    assert parse_number(out) == pytest.approx(value, abs=5e-7)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 1e17])
def test_format_number_refuses_what_cannot_be_sent(value: float) -> None:
    with pytest.raises(ValueError):
        format_number(value)


def test_format_command_and_response_canonical_lines() -> None:
    cmd = Command("00012", "GoTo", axes(x=10, y=20.25, z=-0.0))
    assert format_command(cmd) == "00012 GoTo(X(10), Y(20.25), Z(0))"
    assert Command("E0001", "OnMoveReportE", (prop("Time", 1), prop("X"))).format() \
        == "E0001 OnMoveReportE(Time(1), X())"
    with pytest.raises(ValueError, match="event tag"):
        format_command(Command("00001", "AbortE"))
    with pytest.raises(ValueError, match="bad I\\+\\+ tag"):
        format_command(Command("E0000", "AbortE"))
    assert format_response(Response("00012", ACK)) == "00012 &"
    err = Error.from_code(2504, "GoTo")
    assert err == Error(3, 2504, "GoTo", "Collision")
    assert format_response(Response("00012", ERROR, err)) == \
        '00012 ! Error(3, 2504, "GoTo", "Collision")'
    assert format_response(Response("00012", DATA, (prop("IsHomed", 1),))) == \
        "00012 # IsHomed(1)"
    with pytest.raises(ValueError):
        Error.from_code(8001, "GoTo")
    own = Error.from_code(8001, "GoTo", severity=3, text="guard: tip hits vise")
    assert parse_response(Response("00001", ERROR, own).format()).error == own
    with pytest.raises(ValueError):
        format_command(Command("00001", "ChangeTool", (String('a"b'),)))


def test_error_table_has_the_50_entries_and_exact_texts() -> None:
    # NIST's 1.4 table (50 codes, 0003-0005 "Reserved") plus 1011 and 1012 of 1.4.3
    assert len(errors.ERRORS_143) == 52
    assert errors.error_text(6) == "Transaction aborted (Use ClearAllErrors To Continue)"
    assert errors.error_text(2500) == "Machine limit encountered [Move Out Of Limits]"
    assert errors.default_severity(504) == 1 and errors.default_severity(2504) == 3
    assert errors.is_table_code(1504) and not errors.is_table_code(1504, include_2x=False)
    assert errors.needs_clear(2) and not errors.needs_clear(1)
