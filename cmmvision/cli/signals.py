"""SIGTERM ends a long-running command (``guard``, ``serve``, ``monitor``) as Ctrl-C does.

A service manager (systemd, a container runtime, ``kill``) stops a program with
SIGTERM, whose default action ends the process at once: no statistics, no
footer in the Rerun recording.  :func:`sigterm_as_interrupt` hands SIGTERM to
whatever handles SIGINT at that moment: inside ``asyncio.run`` that is
asyncio's handler (the main task is cancelled, ``finally`` blocks run, then
``KeyboardInterrupt``), elsewhere Python's (``KeyboardInterrupt`` at once), so
each command's Ctrl-C path does the clean stop.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType

__all__ = ["sigterm_as_interrupt"]


def _to_sigint(signum: int, frame: FrameType | None) -> None:
    handler = signal.getsignal(signal.SIGINT)
    if callable(handler):
        handler(signal.SIGINT, frame)
    else:  # SIGINT ignored or default at the C level: stop anyway
        raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block SIGTERM acts as Ctrl-C (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _to_sigint)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
