"""One exception tree for the whole package.

``CmmvisionError`` is the root.  ``InputError`` is what a user caused (a bad
file, a bad key, a bad argument): the CLI prints it as one readable line and
exits with code 2.  The domain errors (calibration, collision, tracking,
protocol) mean the input was readable but the job could not be done.
"""

from __future__ import annotations

from pathlib import Path


class CmmvisionError(Exception):
    """Root of every error raised on purpose by cmmvision."""


class InputError(CmmvisionError, ValueError):
    """Bad user input: a file, key, row or argument that is not as expected.

    Parameters
    ----------
    message : str
        What is wrong, in plain words.
    file : str or Path, optional
        The file in which the problem is.
    where : str, optional
        The key, row or line inside the file (``"row 4"``, ``"[safety].stop_mm"``).
    expected : str, optional
        What was expected instead.
    """

    def __init__(
        self,
        message: str,
        *,
        file: str | Path | None = None,
        where: str | None = None,
        expected: str | None = None,
    ) -> None:
        self.message = message
        self.file = None if file is None else str(file)
        self.where = where
        self.expected = expected
        super().__init__(self.describe())

    def describe(self) -> str:
        """The one-line text the CLI prints: ``file: where: message (expected ...)``."""
        parts = []
        if self.file:
            parts.append(self.file)
        if self.where:
            parts.append(self.where)
        text = ": ".join([*parts, self.message])
        if self.expected:
            text += f" (expected {self.expected})"
        return text


class CalibrationError(CmmvisionError):
    """A calibration could not be computed (too few observations, no convergence)."""


class CollisionError(CmmvisionError):
    """The collision model or engine could not answer a query."""


class TrackingError(CmmvisionError):
    """Tracking of workspace objects failed."""


class ProtocolError(CmmvisionError):
    """An I++ DME protocol violation, carrying the I++ error number.

    Parameters
    ----------
    message : str
        What is wrong.
    code : int
        The I++ DME error number (``F2``), e.g. 502 for "Incorrect arguments".
    """

    def __init__(self, message: str, code: int = 1) -> None:
        self.code = int(code)
        super().__init__(message)


class ConnectionClosed(ProtocolError):
    """The peer closed or reset the connection."""

    def __init__(self, message: str = "connection closed") -> None:
        super().__init__(message, code=0)


class GuardRefusal(CmmvisionError):
    """The guard (or a policy) refuses a move; carries the reason."""
