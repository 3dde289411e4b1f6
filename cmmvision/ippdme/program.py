"""I++ DME program files (docs/formats/programs.md) and NIST command files.

A program is a text file of I++ DME commands, one per line, with or without
the tag prefix::

    // park above the part
    00010 StartSession()
    GoTo(X(50), Y(50), Z(175))
    # comments start with // or #; blank lines are ignored
    PtMeas(X(75), Y(50), Z(40), IJK(-1, 0, 0))

:func:`read_program` turns it into a list of :class:`ProgramStep`
``(line, command)``; commands written without a tag get one (command and
event tags counted separately, never reusing a tag written in the file).
:func:`assign_tags` re-tags a command list for sending through a client.
:func:`read_nist_records` reads NIST's ``.prg``/``.res`` framing (strings
separated by ``\\\\`` lines, ended by two ``:`` lines) and :func:`read_nist_log`
NIST's recorded client/server traffic (``ClientServerLogs/*.log``), for replays.

Only :func:`read_program` and :func:`read_nist_records` touch files.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

from cmmvision.exceptions import InputError
from cmmvision.ippdme.protocol import Command, ParseError, is_event_name, parse_command

__all__ = ["ProgramStep", "TagCounter", "parse_program", "read_program", "assign_tags",
           "read_nist_records", "program_text", "LogEntry", "parse_nist_log", "read_nist_log"]

_TAGGED = re.compile(r"[0-9E][0-9]{4} ")
_NAME = re.compile(r"[A-Za-z][A-Za-z0-9.]*")
_EXPECTED = "an I++ DME command such as 'GoTo(X(10), Y(20), Z(30))', optionally tagged"


class ProgramStep(NamedTuple):
    """One command of a program: its 1-based line number and the parsed command."""

    line: int
    command: Command


class TagCounter:
    """Hands out fresh tags: ``00001``.. for commands and ``E0001``.. for events.

    Parameters
    ----------
    start : int
        First number of both counters.
    skip : iterable of str
        Tags never to hand out (e.g. written explicitly in a file or in use).
    """

    def __init__(self, start: int = 1, skip: Iterable[str] = ()) -> None:
        if not 1 <= start <= 9999:
            raise ValueError(f"start must be in 1..9999, got {start}")
        self._next = {False: start, True: start}
        self._skip = set(skip)

    def next(self, event: bool) -> str:
        """The next free tag of the given kind (wraps around, skipping reserved ones).

        Raises
        ------
        RuntimeError
            When every tag of the kind is taken.
        """
        limit = 9999 if event else 99999
        for _ in range(limit):
            n = self._next[event]
            self._next[event] = 1 if n >= limit else n + 1
            tag = f"E{n:04d}" if event else f"{n:05d}"
            if tag not in self._skip:
                return tag
        raise RuntimeError("no free I++ tag left")

    def for_name(self, name: str) -> str:
        """The next tag for command ``name`` (an event tag for names ending in ``E``)."""
        return self.next(is_event_name(name))


def _split_comment(raw: str) -> str | None:
    text = raw.strip()
    if not text or text.startswith(("//", "#")):
        return None
    return text


def parse_program(text: str, *, source: str = "<program>", strict: bool = False,
                  first_tag: int = 1) -> list[ProgramStep]:
    """Parse the text of a program file.

    Parameters
    ----------
    text : str
        The file's contents.
    source : str
        Name used in error messages (the file path).
    strict : bool
        Apply NIST's I++ DME 1.4 argument rules (unknown commands refused);
        the default accepts any well-formed command (2.x, vendor extensions).
    first_tag : int
        First number for tags assigned to untagged lines.

    Returns
    -------
    list of ProgramStep
        ``(line, command)`` in file order.

    Raises
    ------
    InputError
        For a line that is not a command, naming the file and line, the I++
        error number and what was expected.
    """
    rows: list[tuple[int, str]] = []
    explicit: set[str] = set()
    for number, raw in enumerate(text.splitlines(), start=1):
        body = _split_comment(raw)
        if body is None:
            continue
        rows.append((number, body))
        if _TAGGED.match(body):
            explicit.add(body[:5])
    tags = TagCounter(first_tag, skip=explicit)
    steps: list[ProgramStep] = []
    for number, body in rows:
        tagged = _TAGGED.match(body) is not None
        if tagged:
            line = body
        else:
            m = _NAME.match(body)
            name = m.group() if m else ""
            line = f"{tags.for_name(name)} {body}"
        try:
            cmd = parse_command(line, strict=strict)
        except ParseError as exc:
            raise InputError(f"{exc.reason} (I++ error {exc.code:04d}): {body!r}",
                             file=source, where=f"line {number}", expected=_EXPECTED
                             ) from exc
        steps.append(ProgramStep(number, cmd))
    return steps


def read_program(path: str | Path, *, strict: bool = False,
                 first_tag: int = 1) -> list[ProgramStep]:
    """Read a program file (see :func:`parse_program`).

    Raises
    ------
    InputError
        If the file cannot be read, is not 7-bit text, or has a bad line.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read program: {exc.strerror}", file=p) from exc
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise InputError(f"byte {data[exc.start]:#04x} is not 7-bit ASCII", file=p,
                         where=f"line {line}", expected="I++ DME text (ASCII 32..126)"
                         ) from exc
    return parse_program(text, source=str(p), strict=strict, first_tag=first_tag)


def assign_tags(commands: Iterable[Command], *, start: int = 1,
                skip: Iterable[str] = ()) -> list[Command]:
    """The commands re-tagged with fresh sequential tags (separate event counter)."""
    tags = TagCounter(start, skip=skip)
    return [replace(c, tag=tags.for_name(c.name)) for c in commands]


def program_text(steps: Iterable[ProgramStep | Command]) -> str:
    """A program file's text for steps or commands (one tagged line each)."""
    lines = []
    for s in steps:
        cmd = s.command if isinstance(s, ProgramStep) else s
        lines.append(cmd.format())
    return "\n".join(lines) + "\n"


NIST_ENV = "CMMVISION_NIST_DIR"


def nist_data_dir() -> Path | None:
    """Where NIST's I++ DME test-suite data is, or None (it is never copied into the repo).

    Looks at ``$CMMVISION_NIST_DIR``, then, when the package is imported from a
    checkout, at ``shared/ippdme-nist`` beside it.  Tests and benchmarks that
    need the data skip, saying so, when this is None.
    """
    import os

    from cmmvision.resources import checkout_root

    repo = checkout_root()
    beside = None if repo is None else repo.parent / "shared" / "ippdme-nist"
    for cand in (os.environ.get(NIST_ENV), beside):
        if cand and (Path(cand) / "testSuiteUtilities").is_dir():
            return Path(cand)
    return None


def _records(data: bytes) -> Iterator[str]:
    i = 0
    while not data.startswith(b":\r\n", i):
        j = data.find(b"\\\\\r\n", i)
        if j < 0:
            break
        text = data[i:j].decode("latin-1")
        yield text[:-2] if text.endswith("\r\n") else text
        i = j + 4


def read_nist_records(path: str | Path) -> list[str]:
    """The strings of a NIST ``.prg`` or ``.res`` file, each without its final CR LF.

    NIST separates strings by a line holding ``\\\\`` and ends the file with
    two ``:`` lines; a string may contain stray CR or LF bytes on purpose.

    Raises
    ------
    InputError
        If the file cannot be read or holds no record.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read NIST file: {exc.strerror}", file=p) from exc
    out = list(_records(data))
    if not out and not data.startswith(b":\r\n"):
        raise InputError("no NIST records found", file=p,
                         expected="strings separated by '\\\\' lines, ended by ':' lines")
    return out


class LogEntry(NamedTuple):
    """One wire line of a NIST client/server log.

    ``direction`` is ``"sent"`` or ``"received"`` as seen by the program that
    wrote the log; ``time_s`` the time of day in seconds (1 s resolution);
    ``stamp`` the original ``YY:MM:DD_hh:mm:ss`` text.
    """

    time_s: float
    direction: str
    line: str
    stamp: str


_LOG_LINE = re.compile(r"(\d\d):(\d\d):(\d\d)_(\d\d):(\d\d):(\d\d) (Sent|[Rr]eceived): (.*)")


def parse_nist_log(text: str) -> list[LogEntry]:
    """The wire lines of a NIST log's text (banner and blank lines skipped).

    Each entry looks like ``04:08:12_08:20:57 Sent: 00001 StartSession()``,
    the line ending CR CR LF; the wire line is returned without line ends.
    """
    out: list[LogEntry] = []
    for raw in text.split("\n"):
        m = _LOG_LINE.fullmatch(raw.rstrip("\r"))
        if m is None:
            continue
        hh, mm, ss = int(m.group(4)), int(m.group(5)), int(m.group(6))
        out.append(LogEntry(hh * 3600.0 + mm * 60.0 + ss, m.group(7).lower(), m.group(8),
                            raw[:17]))
    return out


def read_nist_log(path: str | Path) -> list[LogEntry]:
    """Read a NIST ``ClientServerLogs/*.log`` file (see :func:`parse_nist_log`).

    Raises
    ------
    InputError
        If the file cannot be read or holds no log line.
    """
    p = Path(path)
    try:
        text = p.read_bytes().decode("latin-1")
    except OSError as exc:
        raise InputError(f"cannot read NIST log: {exc.strerror}", file=p) from exc
    entries = parse_nist_log(text)
    if not entries:
        raise InputError("no log lines found", file=p,
                         expected="lines like '04:08:12_08:20:57 Sent: 00001 StartSession()'")
    return entries
