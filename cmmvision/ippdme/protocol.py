"""I++ DME wire grammar: parse and format every line kind.  No I/O.

A line is one of

* a client **command**: ``TTTTT Name(arg, ...)`` with a command tag (5 digits,
  not ``00000``) or, for names ending in upper-case ``E``, an event tag
  (``E`` + 4 digits, not ``E0000``);
* a server **response**: ``TTTTT &`` (ack), ``TTTTT # data``, ``TTTTT ! Error(...)``
  and ``TTTTT %`` (transaction complete); unsolicited events use ``E0000``
  with ``#`` or ``!`` only.

Lines are given without their CR LF (one trailing CR LF is tolerated and
stripped).  See ``docs/ippdme.md`` and the 1.4.3 grammar [S 6.1.4.2].

Two modes
---------
``strict=True`` (default for commands)
    Exactly what NIST's I++ DME test suite parsers accept, with the I++ error
    number NIST assigns to each fault (0502 shape/count, 0509 bad value,
    0507 unknown command or trailing text, 0001/0002 tag faults, 1007 theta).
    Commands: the 55 commands of I++ DME 1.4 with their argument rules.
    Responses: NIST's response parser rules (error text exactly the table
    text, severity the table default, data items of the 1.4 shapes ...).
``strict=False`` (default for responses)
    The grammar only: any command name (2.x and vendor commands such as
    ``XX.Name``), any nesting, any error code and text, ``#`` without the
    space at column 8, unquoted error method names.  For a client or a proxy
    talking to real servers, which compare error *numbers*, not texts.

The scanner is hand written (single pass, no backtracking): a typical line
parses in a few microseconds (``benchmarks/bench_protocol.py``).  Numbers are
validated character by character per the grammar (sign, digits and at most
one point, at most 16 mantissa digits, an exponent of 1-3 digits) and only
then converted with :func:`float`.

Formatting emits the canonical form: numbers as plain decimals (no exponent,
at most 16 characters, ``-0`` as ``0``), strings quoted, ``", "`` between
arguments, error method names quoted and table texts exact.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Final, TypeAlias

from cmmvision.exceptions import ProtocolError
from cmmvision.ippdme.errors import ERRORS, ERRORS_143, SEVERITIES, TEXT_ALIASES

__all__ = [
    "ACK", "DATA", "DONE", "ERROR", "KINDS", "EVENT_TAG", "MOVING_COMMANDS",
    "COMMANDS_14", "Number", "String", "EventTag", "Name", "Arg", "Command", "Error",
    "Response", "ParseError", "parse_command", "parse_response", "parse_number",
    "format_number", "format_arg", "format_args", "format_command", "format_response",
    "is_event_name", "check_tag", "number", "string", "prop", "enum", "axes",
]

ACK: Final = "&"
DATA: Final = "#"
ERROR: Final = "!"
DONE: Final = "%"
KINDS: Final = frozenset({ACK, DATA, ERROR, DONE})
EVENT_TAG: Final = "E0000"

# --------------------------------------------------------------------------- AST


@dataclass(frozen=True, slots=True)
class Number:
    """A number argument.  ``text`` is the literal as received (not compared)."""

    value: float
    text: str = field(default="", compare=False, repr=False)


@dataclass(frozen=True, slots=True)
class String:
    """A quoted string argument (characters 32..126 except ``"``; no escapes)."""

    value: str


@dataclass(frozen=True, slots=True)
class EventTag:
    """An event tag used as an argument, e.g. ``StopDaemon(E0553)``."""

    tag: str


@dataclass(frozen=True, slots=True)
class Name:
    """A name, property path or call.

    ``args is None`` is a bare name or enum (``PartCsy``, ``Switch``);
    ``args == ()`` an empty call (``X()``, ``Tool.PtMeasPar.Speed()``);
    otherwise a call with arguments (``X(10)``, ``IJK(0, 0, 1)``,
    ``ChangeToolAction(Switch, X(1), Y(2), Z(3))``).  ``path == ""`` is an
    anonymous group, as in the AlignTool answer ``# (1, 0, 0)``.
    """

    path: str
    args: tuple[Arg, ...] | None = None

    def value(self) -> float:
        """The single number of ``X(10)``-like items.

        Raises
        ------
        ValueError
            If the item is not a call with exactly one number.
        """
        if self.args is None or len(self.args) != 1 or not isinstance(self.args[0], Number):
            raise ValueError(f"{self.path} does not hold exactly one number")
        return self.args[0].value

    def numbers(self) -> tuple[float, ...]:
        """The numbers of a call such as ``IJK(0, 0, 1)``.

        Raises
        ------
        ValueError
            If an argument is not a number.
        """
        out: list[float] = []
        for a in self.args or ():
            if not isinstance(a, Number):
                raise ValueError(f"{self.path} does not hold only numbers")
            out.append(a.value)
        if self.args is None:
            raise ValueError(f"{self.path} is a bare name, not a call")
        return tuple(out)


Arg: TypeAlias = Number | String | EventTag | Name


@dataclass(frozen=True, slots=True)
class Command:
    """A client command ``tag name(args)``."""

    tag: str
    name: str
    args: tuple[Arg, ...] = ()

    @property
    def is_event(self) -> bool:
        """Whether the command carries an event tag (fast queue)."""
        return self.tag[0] == "E"

    def format(self) -> str:
        """The wire line without CR LF."""
        return format_command(self)

    def arg(self, path: str) -> Name | None:
        """The first argument item named ``path`` (``"X"``, ``"IJK"``, ``"Tool.A"``), if any."""
        for a in self.args:
            if isinstance(a, Name) and a.path == path:
                return a
        return None


@dataclass(frozen=True, slots=True)
class Error:
    """An error record ``Error(F1, F2, F3, "Text")`` [S 6.1.4.2, 8.1]."""

    severity: int
    code: int
    method: str
    text: str

    @classmethod
    def from_code(cls, code: int, method: str, *, severity: int | None = None,
                  text: str | None = None) -> Error:
        """An error with the table's text and default severity for ``code``.

        Parameters
        ----------
        code : int
            The error number (F2).
        method : str
            The method that raised it (F3).
        severity : int, optional
            Overrides the table default (a server may adapt it [S 8.1]).
        text : str, optional
            Required for codes outside the table (8000-range server errors).

        Raises
        ------
        ValueError
            If ``code`` is not in the table and no ``text`` is given.
        """
        entry = ERRORS.get(int(code))
        if entry is None and (text is None or severity is None):
            raise ValueError(f"error {code:04d} is not in the table: give severity and text")
        sev = entry[0] if severity is None else severity  # type: ignore[index]
        return cls(int(sev), int(code), method, entry[1] if text is None else text)  # type: ignore[index]


Payload: TypeAlias = tuple[Arg, ...] | Error | None


@dataclass(frozen=True, slots=True)
class Response:
    """A server line: ``kind`` is one of ``& # ! %``.

    ``payload`` is ``None`` for ``&`` and ``%``, a tuple of items for ``#``
    and an :class:`Error` for ``!``.
    """

    tag: str
    kind: str
    payload: Payload = None

    @property
    def is_unsolicited(self) -> bool:
        """Whether this is a server-initiated event (tag ``E0000``)."""
        return self.tag == EVENT_TAG

    @property
    def items(self) -> tuple[Arg, ...]:
        """The data items of a ``#`` line (empty for other kinds)."""
        return self.payload if isinstance(self.payload, tuple) else ()

    @property
    def error(self) -> Error | None:
        """The error record of a ``!`` line."""
        return self.payload if isinstance(self.payload, Error) else None

    def format(self) -> str:
        """The wire line without CR LF."""
        return format_response(self)

    def item(self, path: str) -> Name | None:
        """The first data item named ``path``, if any."""
        for a in self.items:
            if isinstance(a, Name) and a.path == path:
                return a
        return None


class ParseError(ProtocolError):
    """A malformed line: ``code`` is the I++ error number, ``tag`` the line's tag.

    ``tag`` is ``None`` when the tag itself is bad (a server then answers
    with ``E0000``).  ``reason`` is NIST-style detail (``"BAD NUMBER NO DIGITS"``).
    """

    def __init__(self, reason: str, code: int, *, tag: str | None = None,
                 name: str | None = None) -> None:
        self.reason = reason
        self.tag = tag
        self.name = name
        where = f"{name}: " if name else ""
        super().__init__(f"{where}{reason} (I++ error {code:04d})", code)


# --------------------------------------------------------------------- constants

#: The commands of I++ DME 1.4 (NIST's command parser knows exactly these).
COMMANDS_14: Final[frozenset[str]] = frozenset({
    "AbortE", "AlignPart", "AlignTool", "CenterPart", "ChangeTool", "ClearAllErrors",
    "DisableUser", "EnableUser", "EndSession", "EnumAllProp", "EnumProp", "EnumTools",
    "FindTool", "Get", "GetChangeToolAction", "GetCoordSystem", "GetCsyTransformation",
    "GetDMEVersion", "GetErrorInfo", "GetErrStatusE", "GetMachineClass", "GetProp",
    "GetPropE", "GetXtdErrStatus", "GoTo", "Home", "IsHomed", "IsUserEnabled", "LockAxis",
    "OnMoveReportE", "OnPtMeasReport", "OnScanReport", "PtMeas", "ReQualify",
    "ScanInCylEndIsPlane", "ScanInCylEndIsSphere", "ScanInPlaneEndIsCyl",
    "ScanInPlaneEndIsPlane", "ScanInPlaneEndIsSphere", "ScanOnCircle", "ScanOnCircleHint",
    "ScanOnLine", "ScanOnLineHint", "ScanUnknownHint", "SetCoordSystem",
    "SetCsyTransformation", "SetProp", "SetTool", "StartSession", "StopAllDaemons",
    "StopDaemon", "TiltCenterPart", "TiltPart",
})

#: Commands that can move the machine (docs/guard.md), 1.4 and 2.x names.
MOVING_COMMANDS: Final[frozenset[str]] = frozenset({
    "GoTo", "PtMeas", "Home", "ChangeTool", "AlignTool", "ReQualify", "ScanOnLine",
    "ScanOnCircle", "ScanOnCurve", "ScanInPlaneEndIsSphere", "ScanInPlaneEndIsPlane",
    "ScanInPlaneEndIsCyl", "ScanInCylEndIsSphere", "ScanInCylEndIsPlane", "AlignPart",
    "CenterPart", "TiltPart", "TiltCenterPart", "Step", "GoToOnCircle", "GoToOnSpiral",
    "PtMeasSelfCenter", "PtMeasSelfCenterLocked", "ScanOnHelix", "DataAcquire",
})

# Keywords NIST's command parser knows (anything else is "BAD KEYWORD", 0502).
_KEYWORDS: Final = frozenset({
    "Accel", "Act", "Alignment", "Approach", "A", "B", "CollisionVolume", "C", "Def", "Dis",
    "ER", "FoundTool", "GoToPar", "Id", "IJK", "JogDisplayCsy", "JogMoveCsy", "MachineCsy",
    "Max", "Min", "MoveableMachineCsy", "MoveAuto", "MoveMan", "MultipleArmCsy", "Name",
    "OBB", "PartCsy", "Phi", "PtMeasPar", "Q", "Retract", "Rotate", "R", "Search",
    "SensorCsy", "Speed", "Switch", "Time", "Tool", "X", "Y", "Z",
})

_ILLEGAL = re.compile(r"[^\x20-\x7e]")
_IDENT = re.compile(r"[A-Za-z][A-Za-z0-9]*")
_MANTISSA = re.compile(r"[+-]?[0-9.]*")
_EXPONENT = re.compile(r"[eE][+-]?([0-9]*)")
_ETAG = re.compile(r"E[0-9]{4}")
_PUNCT: Final = "(),"
_BAD_SPACE = re.compile(r"(?<![(), ]) +(?![(), ])")

# error numbers
_TAG, _SPACE6, _CHAR, _PROTO = 1, 2, 7, 8
_ARGS, _CMD, _BADARG, _THETA = 502, 507, 509, 1007


def is_event_name(name: str) -> bool:
    """Whether a command name belongs on the fast queue (ends in upper-case ``E``)."""
    return name.endswith("E")


# ----------------------------------------------------------------------- scanner


def _strip_crlf(line: str) -> str:
    if line.endswith("\r\n"):
        return line[:-2]
    return line


def _check_chars(line: str, tag: str | None) -> None:
    m = _ILLEGAL.search(line)
    if m is not None:
        raise ParseError(f"ILLEGAL CHARACTER {ord(m.group()):#04x} AT COLUMN {m.start() + 1}",
                         _CHAR, tag=tag)


def _read_tag(line: str, *, response: bool) -> str:
    """Validate columns 1-6 (tag and its space) and return the tag."""
    if len(line) < 5 or not line[1:5].isdigit() or not line[1:5].isascii():
        raise ParseError("BAD TAG CHARACTER", _TAG)
    if len(line) < 6 or line[5] != " ":
        raise ParseError("SPACE MISSING AFTER TAG", _SPACE6)
    c0 = line[0]
    tag = line[:5]
    if c0 == "E":
        if tag == EVENT_TAG and not response:
            raise ParseError("TAG NUMBER OUT OF RANGE FOR EVENT TAG", _TAG)
    elif "0" <= c0 <= "9":
        if tag == "00000" and not response:
            raise ParseError("TAG NUMBER OUT OF RANGE FOR COMMAND TAG", _TAG)
    else:
        raise ParseError("BAD TAG CHARACTER", _TAG)
    return tag


def check_tag(tag: str, *, event: bool | None = None) -> str:
    """Validate a client tag (``00001``..``99999`` or ``E0001``..``E9999``).

    Raises
    ------
    ValueError
        If the tag is malformed, reserved, or of the wrong type for ``event``.
    """
    ok = (len(tag) == 5 and tag[1:].isdigit() and tag[1:].isascii()
          and (tag[0] == "E" or ("0" <= tag[0] <= "9"))
          and tag not in ("00000", EVENT_TAG))
    if not ok:
        raise ValueError(f"bad I++ tag {tag!r} (expected 00001..99999 or E0001..E9999)")
    if event is not None and (tag[0] == "E") != event:
        raise ValueError(f"tag {tag!r} is {'not ' if event else ''}an event tag")
    return tag


def _unspace(body: str, tag: str | None, *, trailing_ok: bool) -> str:
    """Remove the optional spaces of ``body`` (the text after the tag's space).

    Spaces are legal only next to ``(``, ``)`` or ``,`` (before or after) and
    inside strings; anything else is ILLEGAL SPACE (0502).  This runs before
    anything else is parsed, as in NIST's parser, so it decides the error
    number when a line has several faults.  ``trailing_ok`` allows spaces at
    the very end after a ``)`` (NIST accepts them; 1.4.3 does not).
    """
    if " " not in body:
        return body
    # A maximal run of spaces is illegal when neither its left neighbour nor its
    # right neighbour is one of "(),"; string contents are exempt.  Splitting
    # at the quotes leaves the outside parts at even indices, and a part's
    # ends then stand for a quote or the line end, neither of which is "(),".
    parts = body.split('"')
    for k in range(0, len(parts), 2):
        part = parts[k]
        if " " in part:
            if _BAD_SPACE.search(part) is not None:
                raise ParseError("ILLEGAL SPACE", _ARGS, tag=tag)
            parts[k] = part.replace(" ", "")
    if not trailing_ok and len(parts) % 2 == 1 and body.endswith(" "):
        raise ParseError("ILLEGAL SPACE", _ARGS, tag=tag)
    return '"'.join(parts)


def _number(s: str, i: int, tag: str | None, name: str | None) -> tuple[Number, int]:
    """Scan a number starting at ``s[i]`` (a sign, digit or point)."""
    m = _MANTISSA.match(s, i)
    assert m is not None
    mant = m.group()
    j = m.end()
    body = mant[1:] if mant[:1] in "+-" else mant
    dots = body.count(".")
    if dots > 1:
        raise ParseError("BAD NUMBER TWO DECIMAL POINTS", _BADARG, tag=tag, name=name)
    digits = len(body) - dots
    if digits == 0:
        raise ParseError("BAD NUMBER NO DIGITS", _BADARG, tag=tag, name=name)
    if digits > 16:
        raise ParseError("BAD NUMBER MORE THAN 16 DIGITS", _BADARG, tag=tag, name=name)
    if j < len(s) and s[j] in "eE":
        e = _EXPONENT.match(s, j)
        assert e is not None
        if not 1 <= len(e.group(1)) <= 3:
            raise ParseError("BAD E NUMBER EXPONENT MUST HAVE ONE TWO OR THREE DIGITS",
                             _BADARG, tag=tag, name=name)
        j = e.end()
    text = s[i:j]
    return Number(float(text), text), j


def _string(s: str, i: int, tag: str | None, name: str | None) -> tuple[String, int]:
    """Scan a string whose opening quote is ``s[i]``."""
    j = s.find('"', i + 1)
    if j < 0 or j == i + 1:
        raise ParseError("BAD STRING", _BADARG, tag=tag, name=name)
    return String(s[i + 1:j]), j + 1


def parse_number(text: str) -> float:
    """Parse one I++ number literal (the whole of ``text``).

    Raises
    ------
    ParseError
        If ``text`` is not a number per the 1.4.3 grammar (code 0509).
    """
    if not text or text[0] not in "+-.0123456789":
        raise ParseError("BAD NUMBER NO DIGITS", _BADARG)
    num, j = _number(text, 0, None, None)
    if j != len(text):
        raise ParseError("BAD CHARACTER AFTER NUMBER", _BADARG)
    return num.value


# ------------------------------------------------------- strict commands (NIST)

# component kinds of NIST's flat argument list
_COMMA, _DOT, _PEMPTY, _PNUM, _PIJK, _NUM, _STR, _KW, _ETAGK = range(9)


def _components(s: str, i: int, tag: str, name: str) -> tuple[list[tuple[int, object]], int]:
    """NIST's flat argument components of ``s`` from ``i`` up to the closing ``)``.

    Returns the components and the index after the closing parenthesis.
    Parentheses are legal only as ``()``, ``(number)`` and, after ``IJK``,
    ``(n, n, n)``: I++ DME 1.4 commands need nothing else.
    """
    comps: list[tuple[int, object]] = []
    n = len(s)
    while True:
        if i >= n:
            raise ParseError("BAD COMMAND ARGUMENTS", _ARGS, tag=tag, name=name)
        c = s[i]
        if c == ")":
            return comps, i + 1
        d = s[i + 1] if i + 1 < n else ""
        if c == ",":
            comps.append((_COMMA, None))
            i += 1
        elif c == "." and "A" <= d <= "Z":
            comps.append((_DOT, None))
            i += 1
        elif c == "(" and d == ")":
            comps.append((_PEMPTY, None))
            i += 2
        elif c == "(" and d != "" and d in "+-.0123456789":
            if comps and comps[-1] == (_KW, "IJK"):
                vals = []
                i += 1
                for k in range(3):
                    if k:
                        if i >= n or s[i] != ",":
                            raise ParseError("BAD IJK NUMBERS", _ARGS, tag=tag, name=name)
                        i += 1
                    if i >= n or s[i] not in "+-.0123456789":
                        raise ParseError("BAD IJK NUMBERS", _ARGS, tag=tag, name=name)
                    num, i = _number(s, i, tag, name)
                    vals.append(num)
                if i >= n or s[i] != ")":
                    raise ParseError("BAD IJK NUMBERS", _ARGS, tag=tag, name=name)
                comps.append((_PIJK, tuple(vals)))
                i += 1
            else:
                num, i = _number(s, i + 1, tag, name)
                if i >= n or s[i] != ")":
                    raise ParseError("BAD COMMAND ARGUMENTS", _ARGS, tag=tag, name=name)
                comps.append((_PNUM, num))
                i += 1
        elif c == '"':
            st, i = _string(s, i, tag, name)
            comps.append((_STR, st))
        elif c in "+-.0123456789":
            num, i = _number(s, i, tag, name)
            comps.append((_NUM, num))
        elif "A" <= c <= "Z":
            m = _IDENT.match(s, i)
            assert m is not None
            word = m.group()
            if _ETAG.fullmatch(word):
                comps.append((_ETAGK, word))
            elif word in _KEYWORDS:
                comps.append((_KW, word))
            else:
                raise ParseError("BAD KEYWORD", _ARGS, tag=tag, name=name)
            i = m.end()
            if i >= n or s[i] not in ".,()":
                raise ParseError("BAD CHARACTER AFTER KEYWORD", _ARGS, tag=tag, name=name)
        else:
            raise ParseError("BAD COMMAND ARGUMENTS", _ARGS, tag=tag, name=name)


_NUM_RE = r"[+-]?[0-9.]*(?:[eE][+-]?[0-9]*)?"
_FAST_ITEM = re.compile(
    r"(?:([A-Z][A-Za-z0-9]*(?:\.[A-Z][A-Za-z0-9]*)*)"          # 1 path
    rf"(\((?:({_NUM_RE})|({_NUM_RE}),({_NUM_RE}),({_NUM_RE}))?\))?"  # 2 parens, 3 value, 4-6 ijk
    rf"|({_NUM_RE})"                                             # 7 number
    r'|"([ !#-~]+)")'                                            # 8 string
    r"([,)])")                                                   # 9 delimiter


def _fast_number(text: str | None) -> Number | None:
    """A number literal if it is valid per the grammar, else ``None``."""
    if not text:
        return None
    if "e" in text or "E" in text:
        try:
            return _number(text, 0, None, None)[0]
        except ParseError:
            return None
    mant = text[1:] if text[0] in "+-" else text
    dots = mant.count(".")
    if dots > 1 or not 1 <= len(mant) - dots <= 16:
        return None
    return Number(float(text), text)


def _fast_components(s: str, i: int
                     ) -> tuple[list[tuple[int, object]], tuple[Arg, ...], int] | None:
    """Components and arguments of a well-formed argument list, in one pass.

    Covers the lines that :func:`_components` accepts (items such as
    ``Tool.PtMeasPar.Speed(5)``, ``X()``, ``IJK(0, 0, 1)``, numbers, strings,
    enums, event tags); returns ``None`` at the first doubt so that the
    careful scanner produces the exact NIST error.
    """
    comps: list[tuple[int, object]] = []
    args: list[Arg] = []
    if s[i:i + 1] == ")":
        return comps, (), i + 1
    n = len(s)
    match = _FAST_ITEM.match
    append = comps.append
    while i < n:
        m = match(s, i)
        if m is None:
            return None
        path, paren, val, ii, jj, kk, num, st, delim = m.groups()
        if path is not None:
            parts = path.split(".")
            for k, word in enumerate(parts):
                if k:
                    append((_DOT, None))
                if word in _KEYWORDS:
                    append((_KW, word))
                elif _ETAG.fullmatch(word):
                    append((_ETAGK, word))
                else:
                    return None
            if paren is None:
                if len(parts) == 1 and comps[-1][0] == _ETAGK:
                    args.append(EventTag(path))
                else:
                    args.append(Name(path, None))
            elif ii is not None:
                if parts[-1] != "IJK":
                    return None
                trio = (_fast_number(ii), _fast_number(jj), _fast_number(kk))
                if trio[0] is None or trio[1] is None or trio[2] is None:
                    return None
                append((_PIJK, trio))
                args.append(Name(path, trio))  # type: ignore[arg-type]
            elif val is not None and val != "":
                v = _fast_number(val)
                if v is None or parts[-1] == "IJK":
                    return None
                append((_PNUM, v))
                args.append(Name(path, (v,)))
            elif val == "":
                return None
            else:
                append((_PEMPTY, None))
                args.append(Name(path, ()))
        elif st is not None:
            sv = String(st)
            append((_STR, sv))
            args.append(sv)
        else:
            v = _fast_number(num)
            if v is None:
                return None
            append((_NUM, v))
            args.append(v)
        i = m.end()
        if delim == ")":
            return comps, tuple(args), i
        append((_COMMA, None))
    return None


class _Fault(Exception):
    """Internal: a NIST rule broken inside a make function."""

    def __init__(self, reason: str, code: int = _ARGS) -> None:
        self.reason = reason
        self.code = code


def _t(comps: list[tuple[int, object]], k: int) -> int:
    return comps[k][0] if 0 <= k < len(comps) else -1


def _kw(comps: list[tuple[int, object]], k: int) -> object:
    return comps[k][1] if 0 <= k < len(comps) and comps[k][0] == _KW else None


def _val(comps: list[tuple[int, object]], k: int) -> float:
    v = comps[k][1]
    return v.value if isinstance(v, Number) else math.nan


def _no_args(c: list[tuple[int, object]]) -> None:
    if c:
        raise _Fault("MUST HAVE NO ARGUMENTS")


def _one_string(c: list[tuple[int, object]]) -> None:
    if len(c) != 1:
        raise _Fault("MUST HAVE ONE ARGUMENT")
    if c[0][0] != _STR:
        raise _Fault("ARGUMENT MUST BE STRING", _BADARG)


def _numbers_only(c: list[tuple[int, object]], count: int) -> None:
    for k in range(count):
        if _t(c, 2 * k) != _NUM or (k < count - 1 and _t(c, 2 * k + 1) != _COMMA):
            raise _Fault("BAD ARGUMENTS")


def _fixed_numbers(*counts: int, message: str) -> object:
    def make(c: list[tuple[int, object]]) -> None:
        if len(c) not in [2 * k - 1 for k in counts]:
            raise _Fault(message)
        _numbers_only(c, (len(c) + 1) // 2)
    return make


def _scan(count: int, stepw: int, diameter: int | None = None,
          throughs: int | None = None) -> object:
    """The Scan* rules: count, then key fields numeric, then their signs, then all numeric."""
    def make(c: list[tuple[int, object]]) -> None:
        if len(c) != 2 * count - 1:
            raise _Fault("BAD ARGUMENTS")
        keys = [k for k in (stepw, diameter, throughs, count - 1) if k is not None]
        if any(_t(c, 2 * k) != _NUM for k in keys):
            raise _Fault("BAD ARGUMENTS")
        if _val(c, 2 * stepw) <= 0:
            raise _Fault("STEPW MUST BE POSITIVE", _BADARG)
        if diameter is not None and _val(c, 2 * diameter) <= 0:
            raise _Fault("DIAMETER MUST BE POSITIVE", _BADARG)
        if throughs is not None:
            v = _val(c, 2 * throughs)
            if v <= 0:
                raise _Fault("NUMBER THROUGH MUST BE POSITIVE", _BADARG)
            if v != int(v):
                raise _Fault("NUMBER THROUGH MUST BE INTEGER", _BADARG)
        _numbers_only(c, count)
    return make


def _scan_on_circle(c: list[tuple[int, object]]) -> None:
    if len(c) != 23 or _t(c, 22) != _NUM:
        raise _Fault("BAD ARGUMENTS")
    _numbers_only(c, 12)


def _scan_on_line(c: list[tuple[int, object]]) -> None:
    if len(c) != 19 or _t(c, 18) != _NUM:
        raise _Fault("BAD ARGUMENTS")
    if _val(c, 18) <= 0:
        raise _Fault("STEPW MUST BE POSITIVE", _BADARG)
    _numbers_only(c, 10)


def _hint2(c: list[tuple[int, object]]) -> None:
    if (len(c) != 3 or c[0][0] != _NUM or c[1][0] != _COMMA or c[2][0] != _NUM
            or _val(c, 0) < 0 or _val(c, 2) < 0):
        raise _Fault("BAD ARGUMENTS")


def _scan_unknown_hint(c: list[tuple[int, object]]) -> None:
    if len(c) != 1:
        raise _Fault("MUST HAVE ONE ARGUMENT")
    if c[0][0] != _NUM:
        raise _Fault("ARGUMENT MUST BE A NUMBER", _BADARG)
    if _val(c, 0) <= 0:
        raise _Fault("ARGUMENT MUST BE POSITIVE", _BADARG)


def _get_error_info(c: list[tuple[int, object]]) -> None:
    if len(c) != 1:
        raise _Fault("MUST HAVE ONE ARGUMENT")
    if c[0][0] != _NUM or _val(c, 0) != int(_val(c, 0)):
        raise _Fault("ARGUMENT MUST BE INTEGER", _BADARG)


def _stop_daemon(c: list[tuple[int, object]]) -> None:
    if len(c) != 1:
        raise _Fault("MUST HAVE ONE ARGUMENT")
    if c[0][0] != _ETAGK:
        raise _Fault("ARGUMENT MUST BE EVENT TAG", _BADARG)


_CSY_SET: Final = frozenset({"MachineCsy", "MultipleArmCsy", "PartCsy", "MoveableMachineCsy"})
_CSY_TRANSFORM: Final = frozenset({"JogDisplayCsy", "JogMoveCsy", "MoveableMachineCsy",
                                   "MultipleArmCsy", "PartCsy", "SensorCsy"})


def _set_coord_system(c: list[tuple[int, object]]) -> None:
    if len(c) != 1:
        raise _Fault("MUST HAVE ONE ARGUMENT")
    if _kw(c, 0) not in _CSY_SET:
        raise _Fault("BAD ARGUMENTS")


def _get_csy_transformation(c: list[tuple[int, object]]) -> None:
    if len(c) != 1:
        raise _Fault("MUST HAVE ONE ARGUMENT")
    if _kw(c, 0) not in _CSY_TRANSFORM:
        raise _Fault("BAD ARGUMENTS")


def _set_csy_transformation(c: list[tuple[int, object]]) -> None:
    if len(c) != 13:
        raise _Fault("MUST HAVE 7 ARGUMENTS")
    if c[0][0] != _KW or c[1][0] != _COMMA:
        raise _Fault("BAD ARGUMENTS")
    _numbers_only(c[2:], 6)
    if c[0][1] not in _CSY_TRANSFORM:
        raise _Fault("BAD FIRST ARGUMENT", _BADARG)
    theta = _val(c, 8)
    if not 0 <= theta <= 180:
        raise _Fault("THETA OUT OF RANGE", _THETA)


def _item_list(c: list[tuple[int, object]], *, plain: frozenset[str], tool: bool,
               value: int, min_items: int, numbered: frozenset[str] = frozenset()) -> None:
    """Get/GoTo/OnMoveReportE/OnPtMeasReport/OnScanReport: items in any order, each once.

    ``plain`` are one-letter items such as ``X``; ``tool`` allows ``Tool.A/B/C``;
    ``value`` is the component the items need (``()`` or ``(number)``);
    ``numbered`` are items that always need ``(number)`` (``Dis``, ``Time``).
    """
    if len(c) < min_items:
        raise _Fault("BAD ARGUMENTS")
    seen: set[str] = set()
    n = len(c)
    k = 0
    while k < n:
        word = _kw(c, k)
        if word is None or k + 1 == n:
            raise _Fault("BAD ARGUMENTS")
        if word in plain:
            if (c[k + 1][0] != value or (k + 2 < n and c[k + 2][0] != _COMMA)
                    or (k + 2 < n and k + 3 == n)):
                raise _Fault("BAD ARGUMENTS")
            key = str(word)
            k += 3
        elif word in numbered:
            if c[k + 1][0] != _PNUM:
                raise _Fault(f"{str(word).upper()} MUST BE FOLLOWED BY NUMBER IN PARENS",
                             _BADARG)
            key = str(word)
            if key in seen:
                raise _Fault(f"{key.upper()} ARGUMENT USED TWICE")
            seen.add(key)
            k += 3
            continue
        elif word == "Tool" and tool:
            if (k + 3 >= n or c[k + 1][0] != _DOT or c[k + 2][0] != _KW
                    or c[k + 3][0] != value or (k + 4 < n and c[k + 4][0] != _COMMA)
                    or (k + 4 < n and k + 5 == n)):
                raise _Fault("BAD ARGUMENTS")
            sub = c[k + 2][1]
            if sub not in ("A", "B", "C"):
                raise _Fault("BAD ARGUMENTS")
            key = f"TOOL {sub}"
            k += 5
        else:
            raise _Fault("BAD ARGUMENTS")
        if key in seen:
            raise _Fault(f"{key.upper()} ARGUMENT USED TWICE")
        seen.add(key)


def _make_items(plain: str, *, tool: bool, value: int, min_items: int,
                numbered: str = "") -> object:
    p = frozenset(plain.split())
    q = frozenset(numbered.split())

    def make(c: list[tuple[int, object]]) -> None:
        _item_list(c, plain=p, tool=tool, value=value, min_items=min_items, numbered=q)
    return make


def _lock_axis(c: list[tuple[int, object]]) -> None:
    if len(c) < 2:
        raise _Fault("BAD ARGUMENTS")
    seen: set[str] = set()
    n = len(c)
    for k in range(0, n, 3):
        word = _kw(c, k)
        if (word is None or k + 1 == n or c[k + 1][0] != _PEMPTY
                or (k + 2 < n and c[k + 2][0] != _COMMA) or (k + 2 < n and k + 3 == n)):
            raise _Fault("BAD ARGUMENTS")
        if word not in ("C", "Phi", "R", "X", "Y", "Z"):
            raise _Fault("BAD ARGUMENTS")
        if word in seen:
            raise _Fault(f"{str(word).upper()} ARGUMENT USED TWICE")
        seen.add(str(word))


def _pt_meas(c: list[tuple[int, object]]) -> None:
    n = len(c)
    if n not in (2, 5, 8, 11):
        raise _Fault("BAD ARGUMENTS")
    seen: set[str] = set()
    for k in range(0, n, 3):
        if c[k][0] != _KW or (k + 2 < n and c[k + 2][0] != _COMMA):
            raise _Fault("BAD ARGUMENTS")
        word = c[k][1]
        if word in ("X", "Y", "Z"):
            if c[k + 1][0] != _PNUM:
                raise _Fault(f"{word} NOT FOLLOWED BY NUMBER IN PARENS", _BADARG)
        elif word == "IJK":
            if c[k + 1][0] != _PIJK:
                raise _Fault("IJK NOT FOLLOWED BY ARGIJK")
        else:  # NIST lets other keywords through silently; refusing them is safer
            raise _Fault("BAD ARGUMENTS")
        if word in seen:
            raise _Fault(f"{word} ARGUMENT USED TWICE")
        seen.add(str(word))
    if not seen & {"X", "Y", "Z"}:
        raise _Fault("X Y Z ALL MISSING")


_GOTOPAR_KEYS: Final = frozenset({"Speed", "Accel"})
_PTMEASPAR_KEYS: Final = frozenset({"Speed", "Accel", "Approach", "Retract", "Search"})
_SUFFIXES: Final = frozenset({"Act", "Def", "Max", "Min"})


def _third_ok(block: object, key: object) -> bool:
    return key in (_GOTOPAR_KEYS if block == "GoToPar" else _PTMEASPAR_KEYS)


def _enum_prop(c: list[tuple[int, object]]) -> None:
    n = len(c)
    if n not in (2, 4, 6, 8):
        raise _Fault("BAD ARGUMENTS")
    if _kw(c, 0) not in ("Tool", "FoundTool"):
        raise _Fault("ARGUMENT FIRST PART MUST BE TOOL OR FOUNDTOOL", _BADARG)
    if c[n - 1][0] != _PEMPTY:
        raise _Fault("ARGUMENT MUST END WITH EMPTY PARENTHESES", _BADARG)
    if any(c[k][0] != _DOT for k in range(1, n - 1, 2)):
        raise _Fault("BAD DOTS")
    if n > 2 and _kw(c, 2) not in ("GoToPar", "PtMeasPar"):
        raise _Fault("ARGUMENT SECOND PART MUST BE GOTOPAR OR PTMEASPAR", _BADARG)
    if n > 4 and not (c[4][0] == _KW and _third_ok(c[2][1], c[4][1])):
        raise _Fault("ARGUMENT THIRD PART BAD", _BADARG)
    if n > 6 and _kw(c, 6) not in _SUFFIXES:
        raise _Fault("ARGUMENT FOURTH PART BAD", _BADARG)


def _get_prop(c: list[tuple[int, object]]) -> None:
    n = len(c)
    k = 0
    while k < n:
        if n < k + 4:
            raise _Fault("BAD ARGUMENTS")
        if _kw(c, k) not in ("Tool", "FoundTool"):
            raise _Fault("ARGUMENT FIRST PART MUST BE TOOL OR FOUNDTOOL", _BADARG)
        if c[k + 1][0] != _DOT:
            raise _Fault("BAD DOTS")
        if c[k + 2][0] != _KW:
            raise _Fault("ARGUMENT SECOND PART BAD", _BADARG)
        second = c[k + 2][1]
        if c[k + 3][0] == _PEMPTY:
            if c[k][1] == "FoundTool" and second in ("Alignment", "CollisionVolume"):
                raise _Fault("BAD ARGUMENTS")
            if second not in ("Alignment", "CollisionVolume", "Name", "Id"):
                raise _Fault("ARGUMENT SECOND PART BAD", _BADARG)
            k += 4
        else:
            if second not in ("GoToPar", "PtMeasPar"):
                raise _Fault("ARGUMENT SECOND PART BAD", _BADARG)
            if c[k + 3][0] != _DOT:
                raise _Fault("BAD DOTS")
            if n < k + 6:
                raise _Fault("BAD ARGUMENTS")
            if not (c[k + 4][0] == _KW and _third_ok(second, c[k + 4][1])):
                raise _Fault("ARGUMENT THIRD PART BAD", _BADARG)
            if c[k + 5][0] == _PEMPTY:
                k += 6
            elif c[k + 5][0] != _DOT:
                raise _Fault("BAD DOTS")
            elif n < k + 8:
                raise _Fault("BAD ARGUMENTS")
            elif c[k + 7][0] == _PEMPTY:
                if _kw(c, k + 6) not in _SUFFIXES:
                    raise _Fault("ARGUMENT FOURTH PART BAD", _BADARG)
                k += 8
            else:
                raise _Fault("ARGUMENT MUST END WITH EMPTY PARENTHESES", _BADARG)
        if k != n and c[k][0] != _COMMA:
            raise _Fault("BAD ARGUMENTS")
        k += 1
        if k == n:  # a trailing comma
            raise _Fault("BAD ARGUMENTS")


def _set_prop(c: list[tuple[int, object]]) -> None:
    n = len(c)
    k = 0
    while k < n:
        if n < k + 6:
            raise _Fault("BAD ARGUMENTS")
        if _kw(c, k) not in ("Tool", "FoundTool"):
            raise _Fault("ARGUMENT FIRST PART MUST BE TOOL OR FOUNDTOOL", _BADARG)
        if c[k + 1][0] != _DOT or c[k + 3][0] != _DOT:
            raise _Fault("BAD DOTS")
        if _kw(c, k + 2) not in ("GoToPar", "PtMeasPar"):
            raise _Fault("ARGUMENT SECOND PART MUST BE GOTOPAR OR PTMEASPAR", _BADARG)
        if not (c[k + 4][0] == _KW and _third_ok(c[k + 2][1], c[k + 4][1])):
            raise _Fault("ARGUMENT THIRD PART BAD", _BADARG)
        if c[k + 5][0] == _PNUM:
            k += 6
        elif c[k + 5][0] != _DOT:
            raise _Fault("BAD DOTS")
        elif n < k + 8:
            raise _Fault("BAD ARGUMENTS")
        elif c[k + 7][0] == _PNUM:
            if _kw(c, k + 6) != "Act":
                raise _Fault("ARGUMENT FOURTH PART MUST BE ACT", _BADARG)
            k += 8
        else:
            raise _Fault("ARGUMENT MUST END WITH NUMBER IN PARENTHESES", _BADARG)
        if k != n and c[k][0] != _COMMA:
            raise _Fault("BAD ARGUMENTS")
        k += 1
        if k == n:
            raise _Fault("BAD ARGUMENTS")


_NONE = _no_args
_MAKERS: Final[dict[str, object]] = {
    "AbortE": _NONE, "ClearAllErrors": _NONE, "DisableUser": _NONE, "EnableUser": _NONE,
    "EndSession": _NONE, "EnumTools": _NONE, "GetCoordSystem": _NONE,
    "GetDMEVersion": _NONE, "GetErrStatusE": _NONE, "GetMachineClass": _NONE,
    "GetXtdErrStatus": _NONE, "Home": _NONE, "IsHomed": _NONE, "IsUserEnabled": _NONE,
    "ReQualify": _NONE, "StartSession": _NONE, "StopAllDaemons": _NONE,
    "ChangeTool": _one_string, "FindTool": _one_string, "GetChangeToolAction": _one_string,
    "SetTool": _one_string,
    "AlignPart": _fixed_numbers(7, 14, message="MUST HAVE 7 OR 14 ARGUMENTS"),
    "AlignTool": _fixed_numbers(4, 8, message="MUST HAVE 4 OR 8 ARGUMENTS"),
    "CenterPart": _fixed_numbers(4, message="MUST HAVE 4 ARGUMENTS"),
    "TiltPart": _fixed_numbers(4, message="MUST HAVE 4 ARGUMENTS"),
    "TiltCenterPart": _fixed_numbers(7, message="MUST HAVE 7 ARGUMENTS"),
    "ScanInCylEndIsPlane": _scan(26, stepw=15, throughs=22),
    "ScanInCylEndIsSphere": _scan(23, stepw=15, diameter=19),
    "ScanInPlaneEndIsCyl": _scan(21, stepw=9, diameter=16, throughs=17),
    "ScanInPlaneEndIsPlane": _scan(20, stepw=9, throughs=16),
    "ScanInPlaneEndIsSphere": _scan(17, stepw=9, diameter=13),
    "ScanOnCircle": _scan_on_circle, "ScanOnLine": _scan_on_line,
    "ScanOnCircleHint": _hint2, "ScanOnLineHint": _hint2,
    "ScanUnknownHint": _scan_unknown_hint, "GetErrorInfo": _get_error_info,
    "StopDaemon": _stop_daemon, "SetCoordSystem": _set_coord_system,
    "GetCsyTransformation": _get_csy_transformation,
    "SetCsyTransformation": _set_csy_transformation,
    "Get": _make_items("R X Y Z", tool=True, value=_PEMPTY, min_items=2),
    "GoTo": _make_items("X Y Z", tool=True, value=_PNUM, min_items=2),
    "OnMoveReportE": _make_items("R X Y Z", tool=True, value=_PEMPTY, min_items=0,
                                 numbered="Dis Time"),
    "OnPtMeasReport": _make_items("ER IJK R X Y Z", tool=True, value=_PEMPTY, min_items=2),
    "OnScanReport": _make_items("ER IJK Q R X Y Z", tool=True, value=_PEMPTY, min_items=2),
    "LockAxis": _lock_axis, "PtMeas": _pt_meas,
    "EnumProp": _enum_prop, "EnumAllProp": _enum_prop,
    "GetProp": _get_prop, "GetPropE": _get_prop, "SetProp": _set_prop,
}
assert set(_MAKERS) == COMMANDS_14


def _ast_from_components(comps: list[tuple[int, object]], tag: str, name: str
                         ) -> tuple[Arg, ...]:
    """Build the typed arguments from validated NIST components."""
    args: list[Arg] = []
    k = 0
    n = len(comps)
    while k < n:
        kind, val = comps[k]
        if kind == _NUM or kind == _STR:
            args.append(val)  # type: ignore[arg-type]
            k += 1
        elif kind == _ETAGK:
            args.append(EventTag(str(val)))
            k += 1
        elif kind == _KW:
            parts = [str(val)]
            k += 1
            while k + 1 < n and comps[k][0] == _DOT and comps[k + 1][0] == _KW:
                parts.append(str(comps[k + 1][1]))
                k += 2
            cargs: tuple[Arg, ...] | None = None
            if k < n:
                kk, vv = comps[k]
                if kk == _PEMPTY:
                    cargs = ()
                    k += 1
                elif kk == _PNUM:
                    cargs = (vv,)  # type: ignore[assignment]
                    k += 1
                elif kk == _PIJK:
                    cargs = vv  # type: ignore[assignment]
                    k += 1
            args.append(Name(".".join(parts), cargs))
        else:
            raise ParseError("BAD ARGUMENTS", _ARGS, tag=tag, name=name)
        if k < n:
            if comps[k][0] != _COMMA or k + 1 == n:
                raise ParseError("BAD ARGUMENTS", _ARGS, tag=tag, name=name)
            k += 1
    return tuple(args)


# ---------------------------------------------------- grammar (recursive descent)


class _Reader:
    """Recursive descent over an unspaced argument text (the lenient grammar)."""

    __slots__ = ("s", "n", "tag", "name", "groups")

    def __init__(self, s: str, tag: str | None, name: str | None, *, groups: bool) -> None:
        self.s = s
        self.n = len(s)
        self.tag = tag
        self.name = name
        self.groups = groups

    def fail(self, reason: str, code: int = _ARGS) -> ParseError:
        return ParseError(reason, code, tag=self.tag, name=self.name)

    def arglist(self, i: int, close: str) -> tuple[tuple[Arg, ...], int]:
        """Arguments from ``i`` up to ``close`` (``")"`` or ``""`` for end of text)."""
        s, n = self.s, self.n
        args: list[Arg] = []
        if close:
            if i < n and s[i] == close:
                return (), i + 1
        elif i >= n:
            return (), i
        while True:
            a, i = self.arg(i)
            args.append(a)
            if i >= n:
                if close:
                    raise self.fail("MISSING CLOSING PARENTHESIS")
                return tuple(args), i
            c = s[i]
            if c == ",":
                i += 1
                continue
            if close and c == close:
                return tuple(args), i + 1
            raise self.fail(f"UNEXPECTED {c!r} AFTER ARGUMENT")

    def arg(self, i: int) -> tuple[Arg, int]:
        s, n = self.s, self.n
        if i >= n:
            raise self.fail("MISSING ARGUMENT")
        c = s[i]
        if c == '"':
            return _string(s, i, self.tag, self.name)
        if c in "+-.0123456789":
            return _number(s, i, self.tag, self.name)
        if c == "(" and self.groups:
            inner, j = self.arglist(i + 1, ")")
            return Name("", inner), j
        m = _IDENT.match(s, i)
        if m is None:
            raise self.fail(f"UNEXPECTED {c!r}")
        word = m.group()
        j = m.end()
        if j < n and s[j] == "." and j + 1 < n and s[j + 1].isalpha():
            parts = [word]
            while j < n and s[j] == ".":
                m = _IDENT.match(s, j + 1)
                if m is None:
                    raise self.fail("BAD DOTS")
                parts.append(m.group())
                j = m.end()
            word = ".".join(parts)
        elif _ETAG.fullmatch(word) and (j >= n or s[j] != "("):
            return EventTag(word), j
        if j < n and s[j] == "(":
            inner, j = self.arglist(j + 1, ")")
            return Name(word, inner), j
        return Name(word, None), j


# ------------------------------------------------------------------ entry points


def parse_command(line: str, *, strict: bool = True) -> Command:
    """Parse a client command line.

    Parameters
    ----------
    line : str
        ``TTTTT Name(args)``, optionally ending in CR LF.
    strict : bool
        ``True``: the I++ DME 1.4 commands with NIST's argument rules (unknown
        names are 0507).  ``False``: the grammar only (any command name,
        including dotted vendor names, any nesting).

    Returns
    -------
    Command

    Raises
    ------
    ParseError
        For a malformed line; ``.code`` is the I++ error number (0001, 0002,
        0007, 0502, 0507, 0509, 1007) and ``.tag`` the line's tag when it
        was readable.
    """
    line = _strip_crlf(line)
    bad = _ILLEGAL.search(line)
    if bad is not None:
        # junk after a complete command is NIST's "bad character after command
        # end" (0507) whatever the junk is; otherwise a stray byte is 0007
        try:
            cmd = parse_command(line[:bad.start()], strict=strict)
        except ParseError as exc:
            if exc.reason != "BAD CHARACTER AFTER COMMAND END":
                _check_chars(line, line[:5] if len(line) >= 5 else None)
            raise
        raise ParseError("BAD CHARACTER AFTER COMMAND END", _CMD, tag=cmd.tag, name=cmd.name)
    tag = _read_tag(line, response=False)
    body = _unspace(line[6:], tag, trailing_ok=False)
    m = _IDENT.match(body)
    j = m.end() if m is not None else 0
    if not strict:
        while m is not None and j < len(body) and body[j] == ".":
            m = _IDENT.match(body, j + 1)
            j = m.end() if m is not None else j
    name = body[:j]
    if not name or j >= len(body) or body[j] != "(" or (strict and name not in COMMANDS_14):
        raise ParseError("BAD COMMAND NAME", _CMD, tag=tag)
    if strict:
        fast = _fast_components(body, j + 1)
        if fast is not None:
            comps, args, end = fast
        else:
            comps, end = _components(body, j + 1, tag, name)
            args = ()
        if end != len(body):
            raise ParseError("BAD CHARACTER AFTER COMMAND END", _CMD, tag=tag, name=name)
        _check_tag_kind(tag, name)
        make = _MAKERS[name]
        try:
            make(comps)  # type: ignore[operator]
        except _Fault as fault:
            raise ParseError(fault.reason, fault.code, tag=tag, name=name) from None
        if fast is None:
            args = _ast_from_components(comps, tag, name)
        return Command(tag, name, args)
    reader = _Reader(body, tag, name, groups=False)
    args, end = reader.arglist(j + 1, ")")
    if end != len(body):
        raise ParseError("BAD CHARACTER AFTER COMMAND END", _CMD, tag=tag, name=name)
    _check_tag_kind(tag, name)
    return Command(tag, name, args)


def _check_tag_kind(tag: str, name: str) -> None:
    if is_event_name(name):
        if tag[0] != "E":
            raise ParseError("EVENT COMMAND MUST HAVE EVENT TAG", _TAG, tag=tag, name=name)
    elif tag[0] == "E":
        raise ParseError("NON EVENT COMMAND MUST NOT HAVE EVENT TAG", _TAG, tag=tag, name=name)


def parse_response(line: str, *, strict: bool = False) -> Response:
    """Parse a server line (``&``, ``#``, ``!`` or ``%``).

    Parameters
    ----------
    line : str
        The line, optionally ending in CR LF.
    strict : bool
        ``True``: reject what NIST's response parser rejects (error texts and
        severities other than the table's, codes outside the 1.4 table,
        ``E0000`` with ``&``/``%``, data items outside the 1.4 shapes, a
        missing space at column 8 ...).  ``False``: the grammar only, for
        talking to real servers (any code, text and severity digit, a ``#``
        without its column-8 space, tag ``00000`` of 2.x servers, unquoted F3).

    Raises
    ------
    ParseError
        For a malformed line (``.code`` an I++ error number, ``.tag`` the tag
        when readable).
    """
    line = _strip_crlf(line)
    tag0 = line[:5] if len(line) >= 5 else None
    _check_chars(line, tag0)
    tag = _read_tag(line, response=True)
    if strict and tag == "00000":
        raise ParseError("TAG NUMBER OUT OF RANGE FOR COMMAND TAG", _TAG)
    if len(line) < 7 or line[6] not in KINDS:
        raise ParseError("BAD SEVENTH CHARACTER IN RESPONSE", _PROTO, tag=tag)
    kind = line[6]
    rest = line[7:]
    if kind in (ACK, DONE):
        if rest and (strict or rest.strip(" ")):
            raise ParseError("BAD CHARACTER AFTER RESPONSE END", _PROTO, tag=tag)
        if strict and tag == EVENT_TAG:
            raise ParseError("ZERO TAG MUST BE SERVER INITIATED RESPONSE", _PROTO, tag=tag)
        return Response(tag, kind)
    if rest[:1] == " ":
        rest = rest[1:]
    elif strict or not rest:
        raise ParseError("SPACE MISSING AT EIGHTH CHARACTER OF RESPONSE", _PROTO, tag=tag)
    body = _unspace(rest, tag, trailing_ok=True)
    reader = _Reader(body, tag, None, groups=True)
    items, _ = reader.arglist(0, "")
    if kind == ERROR:
        return Response(tag, kind, _error_record(items, tag, strict))
    if not items:
        raise ParseError("BAD RESPONSE ITEMS", _ARGS, tag=tag)
    if strict:
        reason = _check_data(items, tag)
        if reason:
            raise ParseError(reason, _ARGS, tag=tag)
    return Response(tag, kind, items)


def _error_record(items: tuple[Arg, ...], tag: str, strict: bool) -> Error:
    def bad(reason: str) -> ParseError:
        return ParseError(f"ErrorResponse: {reason}", _ARGS, tag=tag)

    if len(items) != 1 or not isinstance(items[0], Name) or items[0].args is None:
        raise bad("BAD RESPONSE ITEMS")
    rec = items[0]
    if rec.path != "Error":
        raise bad("RESPONSE NAME MUST BE ERROR")
    fields = rec.args or ()
    if len(fields) != 4:
        raise bad("BAD RESPONSE ITEMS")
    sev, code, method, text = fields
    if not isinstance(sev, Number) or not isinstance(code, Number):
        raise bad("BAD RESPONSE ITEMS")
    if not (len(sev.text) == 1 and sev.text.isdigit()):
        raise bad("SEVERITY MUST HAVE ONE DIGIT")
    if strict and not (len(code.text) == 4 and code.text.isdigit()):
        raise bad("ERROR CODE MUST HAVE FOUR DIGITS")
    if not (code.text.isdigit() and len(code.text) <= 4):
        raise bad("ERROR CODE MUST BE AN INTEGER OF AT MOST FOUR DIGITS")
    if isinstance(method, String):
        meth = method.value
    elif not strict and isinstance(method, Name) and method.args is None:
        meth = method.path
    else:
        raise bad("BAD RESPONSE ITEMS")
    if not isinstance(text, String):
        raise bad("BAD RESPONSE ITEMS")
    n_sev, n_code = int(sev.text), int(code.text)
    if strict:
        entry = ERRORS_143.get(n_code)
        if entry is None:
            raise bad("BAD ERROR CODE")
        if text.value != entry[1] and text.value not in TEXT_ALIASES.get(n_code, ()):
            raise bad("BAD TEXT")
        if n_sev != entry[0]:
            raise bad("BAD SEVERITY")
    elif n_sev not in SEVERITIES:
        raise bad("BAD SEVERITY")
    return Error(n_sev, n_code, meth, text.value)


# ---- strict data checks (NIST's response parser)

_POS_ITEMS: Final = frozenset({"X", "Y", "Z", "R", "ER", "Tool.A", "Tool.B", "Tool.C"})
_FLAG_ITEMS: Final = frozenset({"CenterPart", "TiltPart", "TiltCenterPart", "IsHomed",
                                "IsUserEnabled", "ErrStatus"})
_CSY_ALL: Final = frozenset({"MachineCsy", "MoveableMachineCsy", "MultipleArmCsy", "PartCsy",
                             "JogDisplayCsy", "JogMoveCsy", "SensorCsy"})
_EVENTS: Final = frozenset({"KeyPress", "GoTo", "PtMeas", "ChangeTool", "SetProp"})


def _is_num_call(a: Arg, count: int | None = 1) -> bool:
    return (isinstance(a, Name) and a.args is not None
            and (count is None or len(a.args) == count)
            and all(isinstance(x, Number) for x in a.args))


def _one_string_call(a: Name) -> bool:
    return a.args is not None and len(a.args) == 1 and isinstance(a.args[0], String)


def _check_positions(items: tuple[Arg, ...], *, ijk_zero: bool) -> str:
    """PtMeas/Get data: X Y Z R ER Tool.A/B/C (one number) and IJK (three), each once."""
    seen: set[str] = set()
    for a in items:
        if not isinstance(a, Name) or a.args is None:
            return "BAD RESPONSE ITEMS"
        if a.path == "IJK":
            if not _is_num_call(a, 3):
                return "BAD RESPONSE ITEMS"
            if ijk_zero and any(x.value != 0 for x in a.args):  # type: ignore[union-attr]
                return "IJK VALUES MUST BE ZERO"
        elif a.path not in _POS_ITEMS or not _is_num_call(a):
            return "BAD RESPONSE ITEMS"
        if a.path in seen:
            return f"{a.path.replace('.', ' ').upper()} USED TWICE"
        seen.add(a.path)
    return ""


def _check_prop_item(a: Name, *, set_only: bool) -> str:
    parts = a.path.split(".")
    if parts[0] not in ("Tool", "FoundTool") or len(parts) < 2 or a.args is None:
        return "BAD RESPONSE ITEMS"
    second = parts[1]
    if len(parts) == 2 and not set_only:
        if second in ("Name", "Id"):
            return "" if _one_string_call(a) else "BAD RESPONSE ITEMS"
        if parts[0] == "FoundTool" or second not in ("Alignment", "CollisionVolume"):
            return "BAD SECOND KEYWORD"
        if second == "Alignment":
            return "" if _is_num_call(a, None) and len(a.args) in (3, 6) else "BAD RESPONSE ITEMS"
        return _check_collision_volume(a.args)
    if second not in ("GoToPar", "PtMeasPar"):
        return "BAD SECOND KEYWORD"
    if len(parts) not in (3, 4):
        return "BAD RESPONSE ITEMS"
    keys = _GOTOPAR_KEYS if second == "GoToPar" else _PTMEASPAR_KEYS
    if parts[2] not in keys:
        return "BAD GOTOPAR PROPERTY" if second == "GoToPar" else "BAD PTMEASPAR PROPERTY"
    if len(parts) == 4 and parts[3] not in (("Act",) if set_only else _SUFFIXES):
        return "BAD KEYWORD"
    return "" if _is_num_call(a) else "BAD RESPONSE ITEMS"


def _check_collision_volume(args: tuple[Arg, ...]) -> str:
    # (OBB, 15 numbers)* ; NIST lexes "OBB" as a bare keyword within the list
    k = 0
    while k < len(args):
        a = args[k]
        if not (isinstance(a, Name) and a.path == "OBB" and a.args is None):
            return "BAD RESPONSE ITEMS"
        block = args[k + 1:k + 16]
        if len(block) != 15 or not all(isinstance(x, Number) for x in block):
            return "BAD RESPONSE ITEMS"
        k += 16
    return ""


def _check_data(items: tuple[Arg, ...], tag: str) -> str:
    """NIST's response-parser rules for ``#`` data; returns a reason or ``""``."""
    first = items[0]
    if all(isinstance(a, Number) for a in items):
        return "" if tag != EVENT_TAG else "BAD RESPONSE ITEMS"
    if all(isinstance(a, String) for a in items):
        return "" if len(items) <= 2 and tag != EVENT_TAG else "BAD RESPONSE ITEMS"
    if not isinstance(first, Name):
        return "BAD RESPONSE ITEMS"
    path = first.path
    if tag == EVENT_TAG:
        if path not in _EVENTS or len(items) != 1 or first.args is None:
            return "BAD RESPONSE ITEMS"
        if path == "KeyPress" or path == "ChangeTool":
            return "" if _one_string_call(first) else "BAD RESPONSE ITEMS"
        if path == "SetProp":
            props = first.args
            if not props or not all(isinstance(p, Name) for p in props):
                return "BAD RESPONSE ITEMS"
            for p in props:
                r = _check_prop_item(p, set_only=True)  # type: ignore[arg-type]
                if r:
                    return r
            return ""
        if not first.args:
            return "BAD RESPONSE ITEMS"
        return _check_positions(first.args, ijk_zero=path == "GoTo")
    if len(items) == 1 and path == "":
        return "" if _is_num_call(first, None) and len(first.args or ()) in (3, 6) else \
            "BAD RESPONSE ITEMS"
    if path in _FLAG_ITEMS:
        if len(items) != 1 or not _is_num_call(first):
            return "BAD RESPONSE ITEMS"
        return "" if first.value() in (0, 1) else "VALUE MUST BE 0 OR 1"
    if path == "ChangeToolAction":
        a = first.args
        if (len(items) != 1 or a is None or len(a) != 4
                or not isinstance(a[0], Name) or a[0].args is not None):
            return "BAD RESPONSE ITEMS"
        if a[0].path not in ("Switch", "Rotate", "MoveAuto", "MoveMan"):
            return "FIRST ARGUMENT MUST BE SWITCH ROTATE MOVEAUTO OR MOVEMAN"
        return _check_positions(a[1:], ijk_zero=False) if [
            x.path for x in a[1:] if isinstance(x, Name)] == ["X", "Y", "Z"] else \
            "BAD RESPONSE ITEMS"
    if path == "CoordSystem":
        a = first.args
        if len(items) != 1 or a is None or len(a) != 1 or not isinstance(a[0], Name) \
                or a[0].args is not None:
            return "BAD RESPONSE ITEMS"
        return "" if a[0].path in _CSY_ALL else "BAD COORDINATE SYSTEM"
    if path == "GetCsyTransformation":
        return "" if len(items) == 1 and _is_num_call(first, 6) else "BAD RESPONSE ITEMS"
    if path == "DMEVersion":
        return "" if len(items) == 1 and _one_string_call(first) else "BAD RESPONSE ITEMS"
    if path == "GetMachineClass":
        if len(items) != 1 or first.args is None or len(first.args) != 1:
            return "BAD RESPONSE ITEMS"
        v = first.args[0]
        cls = v.value if isinstance(v, String) else v.path if isinstance(v, Name) else ""
        return "" if cls in ("CartCMM", "CartCMMWithRotaryTable") else "BAD MACHINE CLASS"
    if path.startswith(("Tool.", "FoundTool.")) and path not in _POS_ITEMS:
        for it in items:
            if not isinstance(it, Name):
                return "BAD RESPONSE ITEMS"
            r = _check_prop_item(it, set_only=False)
            if r:
                return r
        return ""
    if path in _POS_ITEMS or path == "IJK":
        return _check_positions(items, ijk_zero=False)
    return "BAD KEYWORD"


# -------------------------------------------------------------------- formatting


def format_number(value: float) -> str:
    """A number as I++ wants it on the wire: plain decimal, at most 16 characters.

    Six decimals at most, trailing zeros and a trailing point stripped, ``-0``
    written as ``0``; fewer decimals when needed to stay within 16 characters.

    Raises
    ------
    ValueError
        For NaN, infinity, or a magnitude that needs more than 16 characters.
    """
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"I++ numbers must be finite, got {value!r}")
    for decimals in (6, 5, 4, 3, 2, 1, 0):
        text = f"{v:.{decimals}f}"
        if "." in text:
            text = text.rstrip("0").rstrip(".")
        if text == "-0":
            text = "0"
        if len(text) <= 16:
            return text
    raise ValueError(f"{value!r} needs more than 16 characters")


def _check_string(s: str) -> None:
    if not s or '"' in s or _ILLEGAL.search(s):
        raise ValueError(f"I++ strings need 1+ characters in 32..126 without '\"', got {s!r}")


def format_arg(a: Arg) -> str:
    """One argument in canonical form."""
    if isinstance(a, Number):
        return format_number(a.value)
    if isinstance(a, String):
        _check_string(a.value)
        return f'"{a.value}"'
    if isinstance(a, EventTag):
        return a.tag
    if isinstance(a, Name):
        if a.args is None:
            return a.path
        return f"{a.path}({format_args(a.args)})"
    raise TypeError(f"not an I++ argument: {a!r}")


def format_args(args: tuple[Arg, ...] | list[Arg]) -> str:
    """Arguments joined by ``", "``."""
    return ", ".join([format_arg(a) for a in args])


def format_command(cmd: Command) -> str:
    """``TTTTT Name(args)`` without CR LF.

    Raises
    ------
    ValueError
        For a bad tag or a tag of the wrong kind for the name.
    """
    check_tag(cmd.tag, event=is_event_name(cmd.name))
    return f"{cmd.tag} {cmd.name}({format_args(cmd.args)})"


def format_response(resp: Response) -> str:
    """A server line without CR LF (``&``/``%`` exactly 7 characters)."""
    if resp.kind in (ACK, DONE):
        return f"{resp.tag} {resp.kind}"
    if resp.kind == ERROR:
        e = resp.payload
        if not isinstance(e, Error):
            raise TypeError("an error line needs an Error payload")
        method = e.method.replace('"', "'") or "?"
        _check_string(method)
        _check_string(e.text)
        return f'{resp.tag} ! Error({e.severity}, {e.code:04d}, "{method}", "{e.text}")'
    if resp.kind == DATA:
        if not isinstance(resp.payload, tuple) or not resp.payload:
            raise TypeError("a data line needs at least one item")
        return f"{resp.tag} # {format_args(resp.payload)}"
    raise ValueError(f"bad response kind {resp.kind!r}")


# ------------------------------------------------------------------ constructors


def number(value: float) -> Number:
    """A :class:`Number` argument."""
    return Number(float(value))


def string(value: str) -> String:
    """A :class:`String` argument."""
    return String(value)


def prop(path: str, *args: float | str | Arg) -> Name:
    """A call ``path(args)``; floats become numbers and strs become strings.

    ``prop("X", 10)`` is ``X(10)``, ``prop("X")`` is ``X()``.
    """
    conv: list[Arg] = []
    for a in args:
        if isinstance(a, (Number, String, EventTag, Name)):
            conv.append(a)
        elif isinstance(a, str):
            conv.append(String(a))
        else:
            conv.append(Number(float(a)))
    return Name(path, tuple(conv))


def enum(name: str) -> Name:
    """A bare name / enumerator such as ``PartCsy``."""
    return Name(name, None)


def axes(**values: float | None) -> tuple[Name, ...]:
    """``X(x), Y(y), Z(z) ...`` items from keyword arguments (``None`` skipped).

    Keys ``x, y, z, r`` and ``a, b, c`` (``Tool.A`` ...).
    """
    names = {"x": "X", "y": "Y", "z": "Z", "r": "R", "a": "Tool.A", "b": "Tool.B",
             "c": "Tool.C"}
    out = []
    for key, v in values.items():
        if key not in names:
            raise TypeError(f"unknown axis {key!r} (expected one of {', '.join(names)})")
        if v is not None:
            out.append(prop(names[key], v))
    return tuple(out)
