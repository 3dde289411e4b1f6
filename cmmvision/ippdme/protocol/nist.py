"""NIST's rules: what the I++ DME test suite's parsers accept, and the error numbers.

The strict mode of :mod:`cmmvision.ippdme.protocol` is these rules on top of
the grammar.  No I/O.

* **Commands** (:func:`check_command`): one rule per I++ DME 1.4 command
  (:data:`COMMAND_RULES`) over the command's flat tokens
  (:func:`~cmmvision.ippdme.protocol.scanner.nist_tokens`), raising NIST's
  reason with its error number: 0502 for shape and count, 0509 for a bad
  value, 1007 for SetCsyTransformation's theta.  Where NIST lets something
  through silently that no 1.4 command means (other keywords in PtMeas), the
  rule refuses it: the guard fails closed.
* **Error records** (:func:`error_record`): the four fields of ``Error(...)``;
  strict: the 1.4 table's code, text (or a NIST alias) and severity.
* **Data** (:func:`check_data`): the shapes of ``#`` items the 1.4 commands
  answer, one small rule per item name (:data:`_DATA_RULES`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Final, TypeAlias

from cmmvision.ippdme.errors import ERRORS_143, SEVERITIES, TEXT_ALIASES
from cmmvision.ippdme.protocol.scanner import (
    COMMA,
    DOT,
    ETAGK,
    KW,
    NUM,
    PEMPTY,
    PIJK,
    PNUM,
    STR,
    Tok,
    Token,
)
from cmmvision.ippdme.protocol.syntax import (
    CODE_ARGS,
    CODE_BADARG,
    CODE_THETA,
    COMMANDS_14,
    EVENT_TAG,
    Arg,
    Error,
    Name,
    Number,
    ParseError,
    String,
)

__all__ = ["COMMAND_RULES", "Rule", "check_command", "error_record", "check_data"]

#: A command rule: raises :class:`_Fault` for the first rule the tokens break.
Rule: TypeAlias = Callable[[list[Token]], None]

# -------------------------------------------------------------------- commands


class _Fault(Exception):
    """Internal: a NIST rule broken inside a rule function."""

    def __init__(self, reason: str, code: int = CODE_ARGS) -> None:
        self.reason = reason
        self.code = code


def _t(comps: list[Token], k: int) -> int:
    return comps[k][0] if 0 <= k < len(comps) else -1


def _kw(comps: list[Token], k: int) -> object:
    return comps[k][1] if 0 <= k < len(comps) and comps[k][0] == KW else None


def _val(comps: list[Token], k: int) -> float:
    v = comps[k][1]
    return v.value if isinstance(v, Number) else math.nan


def _no_args(c: list[Token]) -> None:
    if c:
        raise _Fault("MUST HAVE NO ARGUMENTS")


def _one_string(c: list[Token]) -> None:
    if len(c) != 1:
        raise _Fault("MUST HAVE ONE ARGUMENT")
    if c[0][0] != STR:
        raise _Fault("ARGUMENT MUST BE STRING", CODE_BADARG)


def _numbers_only(c: list[Token], count: int) -> None:
    for k in range(count):
        if _t(c, 2 * k) != NUM or (k < count - 1 and _t(c, 2 * k + 1) != COMMA):
            raise _Fault("BAD ARGUMENTS")


def _fixed_numbers(*counts: int, message: str) -> Rule:
    def make(c: list[Token]) -> None:
        if len(c) not in [2 * k - 1 for k in counts]:
            raise _Fault(message)
        _numbers_only(c, (len(c) + 1) // 2)
    return make


def _scan(count: int, stepw: int, diameter: int | None = None,
          throughs: int | None = None) -> Rule:
    """The Scan* rules: count, then key fields numeric, then their signs, then all numeric."""
    def make(c: list[Token]) -> None:
        if len(c) != 2 * count - 1:
            raise _Fault("BAD ARGUMENTS")
        keys = [k for k in (stepw, diameter, throughs, count - 1) if k is not None]
        if any(_t(c, 2 * k) != NUM for k in keys):
            raise _Fault("BAD ARGUMENTS")
        if _val(c, 2 * stepw) <= 0:
            raise _Fault("STEPW MUST BE POSITIVE", CODE_BADARG)
        if diameter is not None and _val(c, 2 * diameter) <= 0:
            raise _Fault("DIAMETER MUST BE POSITIVE", CODE_BADARG)
        if throughs is not None:
            v = _val(c, 2 * throughs)
            if v <= 0:
                raise _Fault("NUMBER THROUGH MUST BE POSITIVE", CODE_BADARG)
            if v != int(v):
                raise _Fault("NUMBER THROUGH MUST BE INTEGER", CODE_BADARG)
        _numbers_only(c, count)
    return make


def _scan_on_circle(c: list[Token]) -> None:
    if len(c) != 23 or _t(c, 22) != NUM:
        raise _Fault("BAD ARGUMENTS")
    _numbers_only(c, 12)


def _scan_on_line(c: list[Token]) -> None:
    if len(c) != 19 or _t(c, 18) != NUM:
        raise _Fault("BAD ARGUMENTS")
    if _val(c, 18) <= 0:
        raise _Fault("STEPW MUST BE POSITIVE", CODE_BADARG)
    _numbers_only(c, 10)


def _hint2(c: list[Token]) -> None:
    if (len(c) != 3 or c[0][0] != NUM or c[1][0] != COMMA or c[2][0] != NUM
            or _val(c, 0) < 0 or _val(c, 2) < 0):
        raise _Fault("BAD ARGUMENTS")


def _scan_unknown_hint(c: list[Token]) -> None:
    if len(c) != 1:
        raise _Fault("MUST HAVE ONE ARGUMENT")
    if c[0][0] != NUM:
        raise _Fault("ARGUMENT MUST BE A NUMBER", CODE_BADARG)
    if _val(c, 0) <= 0:
        raise _Fault("ARGUMENT MUST BE POSITIVE", CODE_BADARG)


def _get_error_info(c: list[Token]) -> None:
    if len(c) != 1:
        raise _Fault("MUST HAVE ONE ARGUMENT")
    if c[0][0] != NUM or _val(c, 0) != int(_val(c, 0)):
        raise _Fault("ARGUMENT MUST BE INTEGER", CODE_BADARG)


def _stop_daemon(c: list[Token]) -> None:
    if len(c) != 1:
        raise _Fault("MUST HAVE ONE ARGUMENT")
    if c[0][0] != ETAGK:
        raise _Fault("ARGUMENT MUST BE EVENT TAG", CODE_BADARG)


_CSY_SET: Final = frozenset({"MachineCsy", "MultipleArmCsy", "PartCsy", "MoveableMachineCsy"})
_CSY_TRANSFORM: Final = frozenset({"JogDisplayCsy", "JogMoveCsy", "MoveableMachineCsy",
                                   "MultipleArmCsy", "PartCsy", "SensorCsy"})


def _set_coord_system(c: list[Token]) -> None:
    if len(c) != 1:
        raise _Fault("MUST HAVE ONE ARGUMENT")
    if _kw(c, 0) not in _CSY_SET:
        raise _Fault("BAD ARGUMENTS")


def _get_csy_transformation(c: list[Token]) -> None:
    if len(c) != 1:
        raise _Fault("MUST HAVE ONE ARGUMENT")
    if _kw(c, 0) not in _CSY_TRANSFORM:
        raise _Fault("BAD ARGUMENTS")


def _set_csy_transformation(c: list[Token]) -> None:
    if len(c) != 13:
        raise _Fault("MUST HAVE 7 ARGUMENTS")
    if c[0][0] != KW or c[1][0] != COMMA:
        raise _Fault("BAD ARGUMENTS")
    _numbers_only(c[2:], 6)
    if c[0][1] not in _CSY_TRANSFORM:
        raise _Fault("BAD FIRST ARGUMENT", CODE_BADARG)
    theta = _val(c, 8)
    if not 0 <= theta <= 180:
        raise _Fault("THETA OUT OF RANGE", CODE_THETA)


def _item_list(c: list[Token], *, plain: frozenset[str], tool: bool,
               value: Tok, min_items: int, numbered: frozenset[str] = frozenset()) -> None:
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
            if (c[k + 1][0] != value or (k + 2 < n and c[k + 2][0] != COMMA)
                    or (k + 2 < n and k + 3 == n)):
                raise _Fault("BAD ARGUMENTS")
            key = str(word)
            k += 3
        elif word in numbered:
            if c[k + 1][0] != PNUM:
                raise _Fault(f"{str(word).upper()} MUST BE FOLLOWED BY NUMBER IN PARENS",
                             CODE_BADARG)
            key = str(word)
            if key in seen:
                raise _Fault(f"{key.upper()} ARGUMENT USED TWICE")
            seen.add(key)
            k += 3
            continue
        elif word == "Tool" and tool:
            if (k + 3 >= n or c[k + 1][0] != DOT or c[k + 2][0] != KW
                    or c[k + 3][0] != value or (k + 4 < n and c[k + 4][0] != COMMA)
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


def _make_items(plain: str, *, tool: bool, value: Tok, min_items: int,
                numbered: str = "") -> Rule:
    p = frozenset(plain.split())
    q = frozenset(numbered.split())

    def make(c: list[Token]) -> None:
        _item_list(c, plain=p, tool=tool, value=value, min_items=min_items, numbered=q)
    return make


def _lock_axis(c: list[Token]) -> None:
    if len(c) < 2:
        raise _Fault("BAD ARGUMENTS")
    seen: set[str] = set()
    n = len(c)
    for k in range(0, n, 3):
        word = _kw(c, k)
        if (word is None or k + 1 == n or c[k + 1][0] != PEMPTY
                or (k + 2 < n and c[k + 2][0] != COMMA) or (k + 2 < n and k + 3 == n)):
            raise _Fault("BAD ARGUMENTS")
        if word not in ("C", "Phi", "R", "X", "Y", "Z"):
            raise _Fault("BAD ARGUMENTS")
        if word in seen:
            raise _Fault(f"{str(word).upper()} ARGUMENT USED TWICE")
        seen.add(str(word))


def _pt_meas(c: list[Token]) -> None:
    n = len(c)
    if n not in (2, 5, 8, 11):
        raise _Fault("BAD ARGUMENTS")
    seen: set[str] = set()
    for k in range(0, n, 3):
        if c[k][0] != KW or (k + 2 < n and c[k + 2][0] != COMMA):
            raise _Fault("BAD ARGUMENTS")
        word = c[k][1]
        if word in ("X", "Y", "Z"):
            if c[k + 1][0] != PNUM:
                raise _Fault(f"{word} NOT FOLLOWED BY NUMBER IN PARENS", CODE_BADARG)
        elif word == "IJK":
            if c[k + 1][0] != PIJK:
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


def _enum_prop(c: list[Token]) -> None:
    n = len(c)
    if n not in (2, 4, 6, 8):
        raise _Fault("BAD ARGUMENTS")
    if _kw(c, 0) not in ("Tool", "FoundTool"):
        raise _Fault("ARGUMENT FIRST PART MUST BE TOOL OR FOUNDTOOL", CODE_BADARG)
    if c[n - 1][0] != PEMPTY:
        raise _Fault("ARGUMENT MUST END WITH EMPTY PARENTHESES", CODE_BADARG)
    if any(c[k][0] != DOT for k in range(1, n - 1, 2)):
        raise _Fault("BAD DOTS")
    if n > 2 and _kw(c, 2) not in ("GoToPar", "PtMeasPar"):
        raise _Fault("ARGUMENT SECOND PART MUST BE GOTOPAR OR PTMEASPAR", CODE_BADARG)
    if n > 4 and not (c[4][0] == KW and _third_ok(c[2][1], c[4][1])):
        raise _Fault("ARGUMENT THIRD PART BAD", CODE_BADARG)
    if n > 6 and _kw(c, 6) not in _SUFFIXES:
        raise _Fault("ARGUMENT FOURTH PART BAD", CODE_BADARG)


def _get_prop(c: list[Token]) -> None:
    n = len(c)
    k = 0
    while k < n:
        if n < k + 4:
            raise _Fault("BAD ARGUMENTS")
        if _kw(c, k) not in ("Tool", "FoundTool"):
            raise _Fault("ARGUMENT FIRST PART MUST BE TOOL OR FOUNDTOOL", CODE_BADARG)
        if c[k + 1][0] != DOT:
            raise _Fault("BAD DOTS")
        if c[k + 2][0] != KW:
            raise _Fault("ARGUMENT SECOND PART BAD", CODE_BADARG)
        second = c[k + 2][1]
        if c[k + 3][0] == PEMPTY:
            if c[k][1] == "FoundTool" and second in ("Alignment", "CollisionVolume"):
                raise _Fault("BAD ARGUMENTS")
            if second not in ("Alignment", "CollisionVolume", "Name", "Id"):
                raise _Fault("ARGUMENT SECOND PART BAD", CODE_BADARG)
            k += 4
        else:
            if second not in ("GoToPar", "PtMeasPar"):
                raise _Fault("ARGUMENT SECOND PART BAD", CODE_BADARG)
            if c[k + 3][0] != DOT:
                raise _Fault("BAD DOTS")
            if n < k + 6:
                raise _Fault("BAD ARGUMENTS")
            if not (c[k + 4][0] == KW and _third_ok(second, c[k + 4][1])):
                raise _Fault("ARGUMENT THIRD PART BAD", CODE_BADARG)
            if c[k + 5][0] == PEMPTY:
                k += 6
            elif c[k + 5][0] != DOT:
                raise _Fault("BAD DOTS")
            elif n < k + 8:
                raise _Fault("BAD ARGUMENTS")
            elif c[k + 7][0] == PEMPTY:
                if _kw(c, k + 6) not in _SUFFIXES:
                    raise _Fault("ARGUMENT FOURTH PART BAD", CODE_BADARG)
                k += 8
            else:
                raise _Fault("ARGUMENT MUST END WITH EMPTY PARENTHESES", CODE_BADARG)
        if k != n and c[k][0] != COMMA:
            raise _Fault("BAD ARGUMENTS")
        k += 1
        if k == n:  # a trailing comma
            raise _Fault("BAD ARGUMENTS")


def _set_prop(c: list[Token]) -> None:
    n = len(c)
    k = 0
    while k < n:
        if n < k + 6:
            raise _Fault("BAD ARGUMENTS")
        if _kw(c, k) not in ("Tool", "FoundTool"):
            raise _Fault("ARGUMENT FIRST PART MUST BE TOOL OR FOUNDTOOL", CODE_BADARG)
        if c[k + 1][0] != DOT or c[k + 3][0] != DOT:
            raise _Fault("BAD DOTS")
        if _kw(c, k + 2) not in ("GoToPar", "PtMeasPar"):
            raise _Fault("ARGUMENT SECOND PART MUST BE GOTOPAR OR PTMEASPAR", CODE_BADARG)
        if not (c[k + 4][0] == KW and _third_ok(c[k + 2][1], c[k + 4][1])):
            raise _Fault("ARGUMENT THIRD PART BAD", CODE_BADARG)
        if c[k + 5][0] == PNUM:
            k += 6
        elif c[k + 5][0] != DOT:
            raise _Fault("BAD DOTS")
        elif n < k + 8:
            raise _Fault("BAD ARGUMENTS")
        elif c[k + 7][0] == PNUM:
            if _kw(c, k + 6) != "Act":
                raise _Fault("ARGUMENT FOURTH PART MUST BE ACT", CODE_BADARG)
            k += 8
        else:
            raise _Fault("ARGUMENT MUST END WITH NUMBER IN PARENTHESES", CODE_BADARG)
        if k != n and c[k][0] != COMMA:
            raise _Fault("BAD ARGUMENTS")
        k += 1
        if k == n:
            raise _Fault("BAD ARGUMENTS")


_NONE = _no_args
#: NIST's argument rule of every I++ DME 1.4 command.
COMMAND_RULES: Final[dict[str, Rule]] = {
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
    "Get": _make_items("R X Y Z", tool=True, value=PEMPTY, min_items=2),
    "GoTo": _make_items("X Y Z", tool=True, value=PNUM, min_items=2),
    "OnMoveReportE": _make_items("R X Y Z", tool=True, value=PEMPTY, min_items=0,
                                 numbered="Dis Time"),
    "OnPtMeasReport": _make_items("ER IJK R X Y Z", tool=True, value=PEMPTY, min_items=2),
    "OnScanReport": _make_items("ER IJK Q R X Y Z", tool=True, value=PEMPTY, min_items=2),
    "LockAxis": _lock_axis, "PtMeas": _pt_meas,
    "EnumProp": _enum_prop, "EnumAllProp": _enum_prop,
    "GetProp": _get_prop, "GetPropE": _get_prop, "SetProp": _set_prop,
}
assert set(COMMAND_RULES) == COMMANDS_14


def check_command(name: str, tokens: list[Token], tag: str) -> None:
    """Apply NIST's argument rule of command ``name`` to its flat tokens.

    Raises
    ------
    ParseError
        With NIST's reason and error number (0502, 0509 or 1007).
    KeyError
        If ``name`` is not an I++ DME 1.4 command (the caller checks first).
    """
    try:
        COMMAND_RULES[name](tokens)
    except _Fault as fault:
        raise ParseError(fault.reason, fault.code, tag=tag, name=name) from None


# ---------------------------------------------------------------- error records


def error_record(items: tuple[Arg, ...], tag: str, strict: bool) -> Error:
    """The :class:`Error` of a ``!`` line's items, checked (NIST's rules when ``strict``).

    Raises
    ------
    ParseError
        ``ErrorResponse: ...`` (0502) for a malformed record; when ``strict``
        also a code outside the 1.4 table, a text or severity not the table's.
    """
    def bad(reason: str) -> ParseError:
        return ParseError(f"ErrorResponse: {reason}", CODE_ARGS, tag=tag)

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


# ------------------------------------------------------------------------- data

_POS_ITEMS: Final = frozenset({"X", "Y", "Z", "R", "ER", "Tool.A", "Tool.B", "Tool.C"})
_FLAG_ITEMS: Final = frozenset({"CenterPart", "TiltPart", "TiltCenterPart", "IsHomed",
                                "IsUserEnabled", "ErrStatus"})
_CSY_ALL: Final = frozenset({"MachineCsy", "MoveableMachineCsy", "MultipleArmCsy", "PartCsy",
                             "JogDisplayCsy", "JogMoveCsy", "SensorCsy"})
_EVENTS: Final = frozenset({"KeyPress", "GoTo", "PtMeas", "ChangeTool", "SetProp"})
_BAD: Final = "BAD RESPONSE ITEMS"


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


def _check_event(first: Name, items: tuple[Arg, ...]) -> str:
    """An unsolicited ``E0000 #`` event: one of :data:`_EVENTS`, alone."""
    path = first.path
    if path not in _EVENTS or len(items) != 1 or first.args is None:
        return _BAD
    if path == "KeyPress" or path == "ChangeTool":
        return "" if _one_string_call(first) else _BAD
    if path == "SetProp":
        props = [p for p in first.args if isinstance(p, Name)]
        if not props or len(props) != len(first.args):
            return _BAD
        for p in props:
            r = _check_prop_item(p, set_only=True)
            if r:
                return r
        return ""
    if not first.args:
        return _BAD
    return _check_positions(first.args, ijk_zero=path == "GoTo")


def _check_flag(first: Name, items: tuple[Arg, ...]) -> str:
    if len(items) != 1 or not _is_num_call(first):
        return _BAD
    return "" if first.value() in (0, 1) else "VALUE MUST BE 0 OR 1"


def _check_change_tool_action(first: Name, items: tuple[Arg, ...]) -> str:
    a = first.args
    if (len(items) != 1 or a is None or len(a) != 4
            or not isinstance(a[0], Name) or a[0].args is not None):
        return _BAD
    if a[0].path not in ("Switch", "Rotate", "MoveAuto", "MoveMan"):
        return "FIRST ARGUMENT MUST BE SWITCH ROTATE MOVEAUTO OR MOVEMAN"
    if [x.path for x in a[1:] if isinstance(x, Name)] != ["X", "Y", "Z"]:
        return _BAD
    return _check_positions(a[1:], ijk_zero=False)


def _check_coord_system(first: Name, items: tuple[Arg, ...]) -> str:
    a = first.args
    if (len(items) != 1 or a is None or len(a) != 1 or not isinstance(a[0], Name)
            or a[0].args is not None):
        return _BAD
    return "" if a[0].path in _CSY_ALL else "BAD COORDINATE SYSTEM"


def _check_csy_transformation(first: Name, items: tuple[Arg, ...]) -> str:
    return "" if len(items) == 1 and _is_num_call(first, 6) else _BAD


def _check_dme_version(first: Name, items: tuple[Arg, ...]) -> str:
    return "" if len(items) == 1 and _one_string_call(first) else _BAD


def _check_machine_class(first: Name, items: tuple[Arg, ...]) -> str:
    if len(items) != 1 or first.args is None or len(first.args) != 1:
        return _BAD
    v = first.args[0]
    cls = v.value if isinstance(v, String) else v.path if isinstance(v, Name) else ""
    return "" if cls in ("CartCMM", "CartCMMWithRotaryTable") else "BAD MACHINE CLASS"


def _check_props(first: Name, items: tuple[Arg, ...]) -> str:
    for it in items:
        if not isinstance(it, Name):
            return _BAD
        r = _check_prop_item(it, set_only=False)
        if r:
            return r
    return ""


def _check_position_items(first: Name, items: tuple[Arg, ...]) -> str:
    return _check_positions(items, ijk_zero=False)


_DataRule: TypeAlias = Callable[[Name, tuple[Arg, ...]], str]

#: The rule of a ``#`` line by its first item's name (the other names: below).
_DATA_RULES: Final[dict[str, _DataRule]] = {
    **dict.fromkeys(_FLAG_ITEMS, _check_flag),
    **dict.fromkeys(_POS_ITEMS | {"IJK"}, _check_position_items),
    "ChangeToolAction": _check_change_tool_action,
    "CoordSystem": _check_coord_system,
    "GetCsyTransformation": _check_csy_transformation,
    "DMEVersion": _check_dme_version,
    "GetMachineClass": _check_machine_class,
}


def check_data(items: tuple[Arg, ...], tag: str) -> str:
    """NIST's response-parser rules for ``#`` data; returns a reason or ``""``.

    Plain numbers or (at most two) strings, an unsolicited event, the
    anonymous AlignTool group ``(i, j, k[, i2, j2, k2])``, then one rule per
    first item's name (:data:`_DATA_RULES`; ``Tool.*`` / ``FoundTool.*``
    properties otherwise); any other name is ``BAD KEYWORD``.
    """
    first = items[0]
    if all(isinstance(a, Number) for a in items):
        return "" if tag != EVENT_TAG else _BAD
    if all(isinstance(a, String) for a in items):
        return "" if len(items) <= 2 and tag != EVENT_TAG else _BAD
    if not isinstance(first, Name):
        return _BAD
    if tag == EVENT_TAG:
        return _check_event(first, items)
    path = first.path
    if len(items) == 1 and path == "":
        return "" if _is_num_call(first, None) and len(first.args or ()) in (3, 6) else _BAD
    rule = _DATA_RULES.get(path)
    if rule is not None:
        return rule(first, items)
    if path.startswith(("Tool.", "FoundTool.")):
        return _check_props(first, items)
    return "BAD KEYWORD"
