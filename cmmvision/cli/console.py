"""One object owns printing: results to stdout, progress and messages to stderr."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Iterator, Sequence
from typing import Any, TypeVar

T = TypeVar("T")


class Console:
    """Printing for the CLI.

    Parameters
    ----------
    quiet : bool
        Suppress progress bars and informational messages (results, warnings and
        errors still print).
    verbose : bool
        Print debug messages too.
    as_json : bool
        The command prints its machine-readable result (JSON) on stdout instead
        of text; nothing else goes to stdout.
    """

    def __init__(self, quiet: bool = False, verbose: bool = False,
                 as_json: bool = False) -> None:
        self.quiet = quiet
        self.verbose = verbose
        self.as_json = as_json

    def out(self, text: str = "") -> None:
        """A result line on stdout."""
        sys.stdout.write(text + "\n")
        sys.stdout.flush()

    def json(self, obj: Any) -> None:
        """A result as one JSON line on stdout."""
        self.out(json.dumps(obj, separators=(", ", ": ")))

    def info(self, text: str) -> None:
        if not self.quiet:
            sys.stderr.write(text + "\n")
            sys.stderr.flush()

    def debug(self, text: str) -> None:
        if self.verbose:
            sys.stderr.write(text + "\n")
            sys.stderr.flush()

    def warn(self, text: str) -> None:
        sys.stderr.write(f"warning: {text}\n")
        sys.stderr.flush()

    def error(self, text: str) -> None:
        sys.stderr.write(f"error: {text}\n")
        sys.stderr.flush()

    def progress(
        self, iterable: Iterable[T], *, total: int | None = None, desc: str = ""
    ) -> Iterator[T]:
        """Wrap an iterable in a progress bar on stderr.

        The bar is drawn only when stderr is a terminal and the console is not
        quiet; otherwise the items pass through untouched.
        """
        if self.quiet or not _is_terminal(sys.stderr):
            yield from iterable
            return
        from tqdm import tqdm

        yield from tqdm(iterable, total=total, desc=desc, file=sys.stderr, leave=False,
                        dynamic_ncols=True)

    def table(self, headers: Sequence[str], rows: Iterable[Sequence[Any]],
              *, stream: str = "out") -> None:
        """Print an aligned text table (stdout by default, or ``stream='err'``).

        Numbers are right-aligned, text left-aligned; trailing blanks are cut.
        """
        raw = [list(r) for r in rows]
        cells = [[_fmt(c) for c in r] for r in raw]
        widths = [len(h) for h in headers]
        for r in cells:
            for i, c in enumerate(r):
                widths[i] = max(widths[i], len(c))

        def cell(value: Any, text: str, w: int) -> str:
            number = isinstance(value, int | float) and not isinstance(value, bool)
            return text.rjust(w) if number or value is None else text.ljust(w)

        lines = ["  ".join(h.ljust(w) for h, w in zip(headers, widths)).rstrip(),
                 "  ".join("-" * w for w in widths)]
        lines += ["  ".join(cell(v, c, w) for v, c, w in zip(rv, r, widths)).rstrip()
                  for rv, r in zip(raw, cells)]
        for line in lines:
            if stream == "out":
                self.out(line)
            else:
                self.info(line)


def _is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a replaced or closed stream
        return False


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        if value != value:
            return "nan"
        if value == 0 or 1e-3 <= abs(value) < 1e6:
            return f"{value:.4f}"
        return f"{value:.3e}"
    if value is None:
        return "-"
    return str(value)
