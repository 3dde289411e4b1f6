"""The I++ DME formatter: syntax tree nodes to their canonical wire text.  No I/O.

Numbers as plain decimals (no exponent, at most 16 characters, ``-0`` as
``0``), strings quoted, ``", "`` between arguments, error method names quoted
and table texts exact.
"""

from __future__ import annotations

import math

from cmmvision.ippdme.protocol.scanner import ILLEGAL
from cmmvision.ippdme.protocol.syntax import (
    ACK,
    DATA,
    DONE,
    ERROR,
    Arg,
    Command,
    Error,
    EventTag,
    Name,
    Number,
    Response,
    String,
    check_tag,
    is_event_name,
)

__all__ = ["format_number", "format_arg", "format_args", "format_command", "format_response"]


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
    if not s or '"' in s or ILLEGAL.search(s):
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
