"""The I++ DME syntax tree: typed nodes of commands and responses, and the constants.

Every parser of :mod:`cmmvision.ippdme.protocol` returns these nodes and the
formatter writes them back; nothing here reads or writes text except the
nodes' ``format`` shortcuts.

* Arguments (:data:`Arg`): :class:`Number` (value and the literal as
  received), :class:`String`, :class:`EventTag` (``StopDaemon(E0553)``) and
  :class:`Name` (a bare name or enum, an empty call ``X()``, a call with
  arguments ``IJK(0, 0, 1)``, or an anonymous group ``(1, 0, 0)``);
* lines: :class:`Command` (``tag name(args)``) and :class:`Response`
  (``& # ! %``, with data items or an :class:`Error` record);
* :class:`ParseError`, the one error every parser raises, carrying the I++
  error number and the line's tag;
* the constructors :func:`number`, :func:`string`, :func:`prop`,
  :func:`enum` and :func:`axes` for building commands in code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final, TypeAlias

from cmmvision.exceptions import ProtocolError
from cmmvision.ippdme.errors import ERRORS

__all__ = [
    "ACK", "DATA", "DONE", "ERROR", "KINDS", "EVENT_TAG", "MOVING_COMMANDS", "COMMANDS_14",
    "Number", "String", "EventTag", "Name", "Arg", "Command", "Error", "Payload",
    "Response", "ParseError", "is_event_name", "check_tag", "number", "string", "prop",
    "enum", "axes",
]

ACK: Final = "&"
DATA: Final = "#"
ERROR: Final = "!"
DONE: Final = "%"
KINDS: Final = frozenset({ACK, DATA, ERROR, DONE})
EVENT_TAG: Final = "E0000"

# ------------------------------------------------------------------------ nodes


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
        """The wire line without CR LF (:func:`~cmmvision.ippdme.protocol.format_command`)."""
        return _formatter.format_command(self)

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
        """The wire line without CR LF (:func:`~cmmvision.ippdme.protocol.format_response`)."""
        return _formatter.format_response(self)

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

# I++ error numbers the parsers raise (the table is cmmvision.ippdme.errors)
CODE_TAG, CODE_SPACE6, CODE_CHAR, CODE_PROTO = 1, 2, 7, 8
CODE_ARGS, CODE_CMD, CODE_BADARG, CODE_THETA = 502, 507, 509, 1007


def is_event_name(name: str) -> bool:
    """Whether a command name belongs on the fast queue (ends in upper-case ``E``)."""
    return name.endswith("E")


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


# Last, for the nodes' format() shortcuts: the formatter needs the nodes above
# (imported here, the cycle resolves in either import order).
from cmmvision.ippdme.protocol import formatter as _formatter  # noqa: E402
