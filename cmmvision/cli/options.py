"""Defaults and options shared by several commands: one value for one thing.

``guard`` (with a camera) and ``monitor`` watch the same camera and go stale
or blind on the same frame timeout; ``serve`` and ``guard`` talk I++ DME on the
same default port.  A command that needs one of these takes the option from
here, so the defaults cannot drift apart again.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar

import click

from cmmvision.exceptions import InputError
from cmmvision.monitor.defaults import CAMERA_FPS, FRAME_TIMEOUT_S, POSITION_TIMEOUT_S

F = TypeVar("F", bound=Callable[..., Any])

#: The I++ DME port a CMM controller (or ``serve``) listens on, and the guard too.
IPP_PORT = 1294

__all__ = ["CAMERA_FPS", "FRAME_TIMEOUT_S", "IPP_PORT", "POSITION_TIMEOUT_S",
           "fps_option", "frame_timeout_option", "address", "xyz"]


def frame_timeout_option(what: str) -> Callable[[F], F]:
    """``--frame-timeout S`` with the shared default :data:`FRAME_TIMEOUT_S`."""
    return click.option("--frame-timeout", "frame_timeout_s", type=float,
                        default=FRAME_TIMEOUT_S, show_default=True,
                        help=f"No camera frame for this long {what}, s.")


def fps_option() -> Callable[[F], F]:
    """``--fps`` with the shared default :data:`CAMERA_FPS`."""
    return click.option("--fps", type=float, default=CAMERA_FPS, show_default=True,
                        help="Frame rate of a video file, an image folder or the simulated "
                             "camera, frames/s.")


def deprecated_option(old: str, name: str, new: str, **kwargs: Any) -> Callable[[F], F]:
    """A hidden old spelling of an option, kept working with a deprecation message.

    The command receives it as parameter ``name`` and merges it with the new
    option itself (:func:`merge_alias`).

    Parameters
    ----------
    old : str
        The old flag, e.g. ``"--json-out"``.
    name : str
        The parameter name it is passed as.
    new : str
        What to use instead (named in the message).
    """

    def warn(ctx: click.Context, param: click.Parameter, value: Any) -> Any:
        if value not in (None, False, ()):
            click.echo(f"warning: {old} is deprecated; use {new}", err=True)
        return value

    return click.option(old, name, hidden=True, callback=warn, expose_value=True, **kwargs)


def merge_alias(new: Any, old: Any, new_flag: str, old_flag: str) -> Any:
    """The value of an option given as ``new_flag`` or as its deprecated ``old_flag``.

    Raises
    ------
    InputError
        When both are given with different values.
    """
    from cmmvision.exceptions import InputError

    if old is None:
        return new
    if new is not None and new != old:
        raise InputError(f"both {new_flag} and {old_flag} given", where=new_flag,
                         expected=f"{new_flag} only ({old_flag} is its old name)")
    return old



def address(text: str, option: str, *, connect: bool = False) -> tuple[str, int]:
    """An option's ``HOST:PORT`` (or ``PORT``, on 127.0.0.1) as ``(host, port)``.

    ``connect``: the address of a server to connect to, where port 0 (a listener's
    "any free port") cannot be meant.

    Raises
    ------
    InputError
        Naming the option, for a missing or bad port.
    """
    from cmmvision.ippdme.transport import parse_address

    try:
        host, port = parse_address(text)
    except ValueError as exc:
        raise InputError(str(exc), where=option, expected="HOST:PORT, e.g. 127.0.0.1:1294"
                         ) from None
    if connect and port == 0:
        raise InputError(f"port 0 in {text!r}", where=option,
                         expected="the port the server listens on, e.g. 127.0.0.1:1294")
    return host, port


def xyz(text: str, option: str, *, expected: str = "X,Y,Z",
        max_abs: float = 1e9) -> tuple[float, float, float]:
    """An option's ``X,Y,Z``: three finite numbers, each of magnitude below ``max_abs``.

    Raises
    ------
    InputError
        Naming the option and what it expects (``expected``).
    """
    try:
        vals = [float(v) for v in text.replace(" ", "").split(",")]
    except ValueError:
        vals = []
    if len(vals) != 3 or not all(math.isfinite(v) and abs(v) < max_abs for v in vals):
        raise InputError(f"not three numbers: {text!r}", where=option, expected=expected)
    return vals[0], vals[1], vals[2]
