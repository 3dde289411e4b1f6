"""NIST's recorded client traffic replayed against the virtual CMM.

``ippdme-nist/.../ClientServerLogs/*_Server.log`` holds 64 runs of NIST's
client against NIST's server (2004): every line the server ``received`` and
``Sent``.  Each run is replayed here, line for line, against a fresh
:class:`VirtualCMM` (nominal probing, no scene, a generous travel box): a line
is sent once every transaction that NIST's server had completed before it
has completed here too, and after the previous command's ``&`` (the client
rule of [S 6.2.3]), so that commands overlap exactly where they overlapped
in the recording (``AbortE`` arrives while the ``GoTo`` still moves).

Asserted for every run:

* it completes: no hang, every transaction gets its ``%`` (NIST's bad-tag
  lines, answered ``E0000 !`` only, get exactly that);
* the responses' structure matches NIST's: per transaction the same
  sequence of line kinds (``&``, ``#``, ``!``, ``%``) and, in each ``#``
  line, the same data item names in the same order (values may differ);
* daemons report while the machine moves where NIST's did.

Where the virtual CMM deliberately answers differently from NIST's server,
the rule is written down in ``UNSUPPORTED`` / ``SPEC_OVER_NIST`` with the
reason, and a differing transaction passes only when such a rule explains it:
a command this machine does not have (a rotary table, form-tester moves,
scans of unknown contours) answered ``0501``, or a spec rule NIST's server does not follow.
After such a 0501, and after ``AbortE`` (the spec then wants
``ClearAllErrors()``, NIST's server does not), the replay sends
``ClearAllErrors()`` itself, as a client reading the answers would.
The test is skipped, saying so, when the NIST folder is absent.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from cmmvision.ippdme.program import nist_data_dir
from cmmvision.ippdme.protocol import EVENT_TAG, Name, Number, String, parse_response
from cmmvision.ippdme.server import IppServer
from cmmvision.ippdme.transport import LineStream, MemoryNetwork
from cmmvision.virtualcmm import VirtualCMM

NIST = nist_data_dir() or Path("ippdme-nist-not-found")
LOGS = NIST / "testSuiteUtilities" / "I++test_files" / "ClientServerLogs"
SPEED_FACTOR = 200.0

pytestmark = pytest.mark.skipif(not LOGS.is_dir(),
                                reason=f"NIST I++ DME test data not found at {LOGS}")

#: Commands the virtual CMM (a CartCMM with an indexing head) does not have: 0501.
UNSUPPORTED: dict[str, str] = {
    "AlignPart": "needs a rotary table (machine class CartCMM)",
    "CenterPart": "form-tester command",
    "TiltPart": "form-tester command",
    "TiltCenterPart": "form-tester command",
    "ScanInPlaneEndIsSphere": "scanning of unknown contours is not simulated",
    "ScanInPlaneEndIsPlane": "scanning of unknown contours is not simulated",
    "ScanInPlaneEndIsCyl": "scanning of unknown contours is not simulated",
    "ScanInCylEndIsSphere": "scanning of unknown contours is not simulated",
    "ScanInCylEndIsPlane": "scanning of unknown contours is not simulated",
}

#: Command name -> (our structure, reason): the spec says so, NIST's server does otherwise.
SPEC_OVER_NIST: dict[str, tuple[list[str], str]] = {
    "StopAllDaemons": (["&", "!", "%"],
                       "0512 warning when no daemon runs [S 6.3.1.4]; NIST sends none"),
}


def _logs() -> list[Path]:
    if not LOGS.is_dir():
        return []
    return sorted(LOGS.glob("*Server.log"))


@dataclass
class Transaction:
    """One command and the lines answered under its tag."""

    line: str
    tag: str
    lines: list[str] = field(default_factory=list)
    reports: int = 0          # daemon reports after the %
    done: bool = False

    def structure(self) -> list[tuple[str, tuple[str, ...]]]:
        out = []
        for raw in self.lines:
            r = parse_response(raw)
            if r.kind == "#" and all(isinstance(a, Number) for a in r.items):
                # scan data: bare numbers, as many as the points measured, on as
                # many lines as the server likes: one entry for the run of lines
                if out[-1:] != [("#", ("<numbers>",))]:
                    out.append(("#", ("<numbers>",)))
            elif r.kind == "#":
                # as a sorted tuple: NIST's server answers in its own fixed order
                # (Get(X(), R()) -> "# R(..), X(..)"), the spec (and we) in the
                # order asked [S 6.2.2.2]
                out.append(("#", tuple(sorted(_shape(a) for a in r.items))))
            elif r.kind == "!":
                out.append(("!", ()))
            else:
                out.append((r.kind, ()))
        return out


def _shape(a: object) -> str:
    if isinstance(a, Name):
        return a.path
    if isinstance(a, String):
        return "<string>"
    if isinstance(a, Number):
        return "<number>"
    return type(a).__name__


def read_log(path: Path) -> list[tuple[str, str]]:
    """``(direction, line)`` pairs, direction ``'in'`` (to the server) or ``'out'``."""
    events = []
    for raw in path.read_bytes().decode("ascii").split("\n"):
        raw = raw.rstrip("\r")
        if " received: " in raw[:30]:
            events.append(("in", raw.split(" received: ", 1)[1]))
        elif " Sent: " in raw[:30]:
            events.append(("out", raw.split(" Sent: ", 1)[1]))
    return events


class Ledger:
    """Assigns response lines to transactions (tags are reused: the latest open one)."""

    def __init__(self) -> None:
        self.transactions: list[Transaction] = []
        self.open: dict[str, Transaction] = {}
        self.daemons: dict[str, Transaction] = {}
        self.e0000 = 0
        self.injected: list[Transaction] = []
        self.changed = asyncio.Event()

    def inject(self, line: str) -> Transaction:
        """A command the replay adds (not compared with NIST's)."""
        tr = Transaction(line, line[:5])
        self.open[tr.tag] = tr
        self.injected.append(tr)
        return tr

    def command(self, line: str) -> Transaction:
        tr = Transaction(line, line[:5])
        self.transactions.append(tr)
        self.open[tr.tag] = tr
        return tr

    def response(self, line: str) -> None:
        r = parse_response(line)
        if r.tag == EVENT_TAG:
            self.e0000 += 1
        elif r.tag in self.open:
            tr = self.open[r.tag]
            tr.lines.append(line)
            if r.kind == "%":
                tr.done = True
                del self.open[r.tag]
                if tr.line[6:].startswith("OnMoveReportE") and "!" not in \
                        [x[6] for x in tr.lines]:
                    self.daemons[tr.tag] = tr
        elif r.tag in self.daemons and r.kind == "#":
            self.daemons[r.tag].reports += 1
        if r.kind == "%" and r.tag[:1] != "E":
            # StopDaemon / StopAllDaemons / EndSession end daemons
            cmd = self.transactions_by_done(r.tag)
            if cmd is not None:
                text = cmd.line[6:]
                if text.startswith(("StopAllDaemons", "EndSession")):
                    self.daemons.clear()
                elif text.startswith("StopDaemon("):
                    self.daemons.pop(text[len("StopDaemon("):][:5], None)
        self.changed.set()

    def transactions_by_done(self, tag: str) -> Transaction | None:
        for tr in reversed(self.transactions):
            if tr.tag == tag and tr.done:
                return tr
        return None


Wait = tuple[int, int, int, tuple[int, ...]]


def nist_ledger(events: list[tuple[str, str]]) -> tuple[Ledger, list[Wait]]:
    """NIST's own transactions, and per received line the wait condition:
    (index of the previous command, completed transactions count, E0000 count,
    indices of the daemons that had reported by then)."""
    led = Ledger()
    waits = []
    for direction, line in events:
        if direction == "in":
            done = sum(1 for t in led.transactions if t.done)
            reporting = tuple(i for i, t in enumerate(led.transactions) if t.reports)
            waits.append((len(led.transactions) - 1, done, led.e0000, reporting))
            led.command(line)
        else:
            led.response(line)
    return led, waits


async def replay(events: list[tuple[str, str]], waits: list[Wait], nist: Ledger) -> Ledger:
    # NIST's server (and its checker) start with NoTool mounted
    cmm = VirtualCMM(probing="nominal", speed_factor=SPEED_FACTOR, tool="NoTool")
    net = MemoryNetwork()
    server = IppServer(cmm)
    await net.start_server(server.handle, "cmm")
    stream: LineStream = await net.open_connection("cmm")
    ours = Ledger()

    async def reader() -> None:
        while True:
            line = await stream.read_line()
            ours.response(line)

    async def until(pred: Callable[[], bool]) -> None:
        while not pred():
            ours.changed.clear()
            await asyncio.wait_for(ours.changed.wait(), 20)

    sent = [line for direction, line in events if direction == "in"]
    used = {line[:5] for line in sent}
    spare = (f"{n:05d}" for n in range(99999, 0, -1) if f"{n:05d}" not in used)
    examined: set[int] = set()
    task = asyncio.get_running_loop().create_task(reader())
    k = 0
    try:
        for direction, line in events:
            if direction != "in":
                continue

            prev, n_done, n_e0000, reporting = waits[k]
            k += 1

            def ready(prev: int = prev, n_done: int = n_done, n_e0000: int = n_e0000,
                      reporting: tuple[int, ...] = reporting) -> bool:
                if any(not ours.transactions[i].reports and not _severe(ours.transactions[i])
                       for i in reporting):
                    return False
                done = sum(1 for t in ours.transactions if t.done)
                acked = prev < 0 or bool(ours.transactions[prev].lines) or \
                    ours.transactions[prev].tag[:1] not in "0123456789E"
                return done >= n_done and ours.e0000 >= n_e0000 and (acked or _bad_tag(
                    ours.transactions[prev].line))

            await until(ready)
            await _clear_if_needed(ours, nist, sent, k - 1, examined, spare, stream, until)
            ours.command(line)
            await stream.write_line(line)
        # the end: everything answered
        while ours.open and any(not _bad_tag(t.line) for t in ours.open.values()):
            ours.changed.clear()
            await asyncio.wait_for(ours.changed.wait(), 20)
        await asyncio.sleep(0.05)
    finally:
        task.cancel()
        await stream.aclose()
    return ours


def _severe(tr: Transaction) -> bool:
    return any(r.error is not None and r.error.severity >= 2
               for r in map(parse_response, tr.lines))


async def _clear_if_needed(ours: Ledger, nist: Ledger, sent: list[str], k: int,
                           examined: set[int], spare: Iterator[str], stream: LineStream,
                           until: Callable[..., Awaitable[None]]) -> None:
    """Before sending line ``k``: if a finished transaction left the virtual CMM in error
    state where NIST's server was not (a listed deviation, or ``AbortE``, after which
    the spec wants ``ClearAllErrors()`` [S 6.3.1.5, 6.3.1.7] and NIST's server does
    not), send ``ClearAllErrors()`` as a client that reads the answers would, unless
    the recorded client sends it next anyway."""
    need = False
    for j in range(k):
        tr = ours.transactions[j]
        if j in examined or not tr.done:
            continue
        examined.add(j)
        name = tr.line[6:].split("(", 1)[0]
        theirs = nist.transactions[j]
        if (name == "AbortE" and "!" not in [x[6] for x in theirs.lines]) or \
                (_severe(tr) and not _severe(theirs)):
            need = True
        elif _severe(theirs) or name in ("ClearAllErrors", "StartSession", "EndSession"):
            need = False   # the recorded client deals with its own errors
    if need and not sent[k][6:].startswith("ClearAllErrors"):
        extra = ours.inject(f"{next(spare)} ClearAllErrors()")
        await stream.write_line(extra.line)
        await until(lambda: extra.done)


def _bad_tag(line: str) -> bool:
    """A line NIST answers with E0000 only (its tag cannot be read)."""
    tag = line[:5]
    ok = len(line) >= 6 and line[5] == " " and tag[1:].isdigit() and (
        tag[0] == "E" or tag[0].isdigit()) and tag not in ("00000", "E0000")
    return not ok


@pytest.mark.parametrize("log", _logs(), ids=lambda p: p.name)
def test_nist_log_replays_with_the_same_structure(log: Path) -> None:
    events = read_log(log)
    assert events, f"{log.name}: no traffic read"
    nist, waits = nist_ledger(events)
    ours = asyncio.run(asyncio.wait_for(replay(events, waits, nist), 120))
    assert len(ours.transactions) == len(nist.transactions)
    unexplained = []
    live_daemon = aborted_with_daemon = False
    explained = 0
    for theirs, mine in zip(nist.transactions, ours.transactions):
        assert theirs.line == mine.line
        name = mine.line[6:].split("(", 1)[0]
        if _bad_tag(theirs.line):
            assert not mine.lines, f"{log.name}: {mine.line!r} answered under its tag"
            continue
        assert mine.done, f"{log.name}: no % for {mine.line!r} (got {mine.lines})"
        codes = [r.error.code for r in map(parse_response, mine.lines) if r.error]
        if mine.structure() != theirs.structure():
            why = ""
            if name in UNSUPPORTED and codes == [501]:
                why = UNSUPPORTED[name]
            elif name in SPEC_OVER_NIST and [x[6] for x in mine.lines] == \
                    SPEC_OVER_NIST[name][0]:
                why = SPEC_OVER_NIST[name][1]
            elif name == "OnMoveReportE" and codes == [515] and aborted_with_daemon:
                why = ("the daemon started before AbortE still runs (daemons survive "
                       "AbortE [S 6.3.1.5]; one at a time); NIST's server had ended it")
            if why:
                explained += 1
            else:
                unexplained.append((mine.line, theirs.lines, mine.lines))
        elif theirs.reports and not mine.reports:
            unexplained.append((mine.line, [f"{theirs.reports} daemon reports"], ["none"]))
        if name == "OnMoveReportE" and not codes:
            live_daemon = True
        elif name in ("StopDaemon", "StopAllDaemons", "EndSession") and 513 not in codes:
            live_daemon = aborted_with_daemon = False
        elif name == "AbortE" and live_daemon:
            aborted_with_daemon = True
    assert ours.e0000 == nist.e0000
    assert not unexplained, "\n".join(
        f"{log.name}: {line}\n   NIST: {t}\n   ours: {o}" for line, t, o in unexplained)
    # the deviations stay a minority: most of every run matches NIST line for line
    assert explained <= max(2, len(nist.transactions) // 2), \
        f"{log.name}: {explained} of {len(nist.transactions)} transactions deviate"
