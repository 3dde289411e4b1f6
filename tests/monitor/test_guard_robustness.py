"""The guard under abuse: oversized lines, binary garbage, floods, abrupt disconnects.

Each case checks that the guard stays up, refuses motion while the state is not
clean (its error state, an unknown position), and lets motion through again once
a clean state returns.  A property test checks the safety invariant on random
and mutated traffic: no motion command ever reaches the CMM unless the guard's
decision log holds an "allowed" verdict for it.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cmmvision.exceptions import ConnectionClosed
from cmmvision.ippdme.protocol import MOVING_COMMANDS, ParseError, parse_command
from cmmvision.ippdme.transport import LineStream

from .test_guard import SYNC, FakeCMM, _session, _setup, exchange, run


async def _read_until(client: LineStream, line: str, timeout: float = 10.0) -> list[str]:
    out = []
    async with asyncio.timeout(timeout):
        while True:
            got = await client.read_line()
            out.append(got)
            if got == line:
                return out


async def _motion_works(client: LineStream, tag: str) -> None:
    got = await exchange(client, f"{tag} GoTo(X(0), Y(0), Z(310))")
    assert got == [f"{tag} &", f"{tag} %"], got


async def _motion_refused(client: LineStream, tag: str) -> str:
    got = await exchange(client, f"{tag} GoTo(X(0), Y(0), Z(320))")
    assert len(got) == 3 and " ! Error(" in got[1], got
    return got[1]


def test_oversized_line_is_answered_and_guard_refuses_until_cleared(tmp_path: Path) -> None:
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        n = len(fake.received)
        client.write_raw(b"00003 GoTo(X(" + b"1" * 200_000 + b"))\r\n")
        got = await _read_until(client, "00003 %")
        assert got == ["00003 &", '00003 ! Error(3, 0007, "Framing", "Illegal character")',
                       "00003 %"]
        assert len(fake.received) == n  # never forwarded
        assert "0514" in await _motion_refused(client, "00004")
        await exchange(client, "00005 ClearAllErrors()")
        await _motion_works(client, "00006")
        assert guard.stats.framing_errors == 1
    run(main)


def test_binary_garbage_then_clean_state(tmp_path: Path) -> None:
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        rng = np.random.default_rng(11)
        n = len(fake.received)
        blobs = [bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8))
                 for _ in range(200)]
        for b in blobs:
            client.write_raw(b + b"\r\n")
        client.write_raw(b"00003 GoTo(X(\xff\x00))\r\n")  # a tag, then bytes
        await client.drain()
        # the guard is still there and answers in order
        got = await exchange(client, "00004 GetDMEVersion()")
        assert got[-1] == "00004 %"
        forwarded = fake.received[n:]
        assert all(parse_command(x, strict=False).name != "GoTo" for x in forwarded)
        assert "0514" in await _motion_refused(client, "00005")
        await exchange(client, "00006 ClearAllErrors()")
        await _motion_works(client, "00007")
        assert guard.stats.framing_errors >= 1
    run(main)


def test_flood_of_pipelined_commands_all_answered_in_order(tmp_path: Path) -> None:
    """3000 lines at once: every one answered in order; what does not fit the queue
    (twice ``max_pending``) gets "Buffer full" and puts the guard in error state."""
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        lines = []
        for k in range(3, 3003):
            lines.append(f"{k:05d} GoTo(X({k % 7}), Y(0), Z(310))" if k % 10 == 0
                         else f"{k:05d} GetDMEVersion()")
        # no waiting for acks at all: the client breaks flow control on purpose
        await client.write_lines(lines)
        done: list[str] = []
        errors: dict[str, str] = {}
        async with asyncio.timeout(60):
            while len(done) < len(lines):
                got = await client.read_line()
                if got[6:7] == "%":
                    done.append(got[:5])
                elif got[6:7] == "!":
                    errors[got[:5]] = got
        assert done == [x[:5] for x in lines]  # every transaction, in order
        # the queue holds 2 * max_pending, behind the first line (relayed at once: nothing
        # was open) and one more if the worker took the next one early
        first = next(k for k, x in enumerate(lines) if x[:5] in errors)
        assert 2 * guard.max_pending <= first <= 2 * guard.max_pending + 2
        full = [x[:5] for x in lines[first:]]
        assert all(errors[t][6:].startswith("! Error(2, 0000, ") and "Buffer full" in errors[t]
                   for t in full)
        fit = first - 1
        assert guard.stats.overflows == len(full)
        moves = [x for x in fake.received if "GoTo" in x]
        assert moves == [x for x in lines[:fit + 1] if "GoTo" in x]
        assert "0514" in await _motion_refused(client, "04000")
        await exchange(client, "04001 ClearAllErrors()")
        await _motion_works(client, "04002")
    run(main)


def test_aborte_behind_a_flood_reaches_the_cmm_while_the_move_runs(tmp_path: Path) -> None:
    """A move held at the CMM, 1000 commands piled behind it, then AbortE: the reader
    never stops, so the AbortE is at the CMM while the move still runs, and every
    piled command is answered (0006 or Buffer full) in order, AbortE's % last."""
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        fake.hold = {"GoTo"}
        fake.silent = {"AbortE"}
        await client.write_line("00003 GoTo(X(0), Y(0), Z(310))")
        assert await client.read_line() == "00003 &"
        flood = [f"{k:05d} Get(X(), Y(), Z())" for k in range(4, 1004)]
        await client.write_lines([*flood, "E1004 AbortE()"])
        async with asyncio.timeout(5):
            while "E1004 AbortE()" not in fake.received:
                await asyncio.sleep(0.005)
        assert fake.held == ["00003"]  # the move is still running at the CMM
        assert not any(x.startswith(("00004 ", "01003 ")) for x in fake.received)
        assert fake.stream is not None
        aborted = '! Error(2, 0006, "GoTo", "Transaction aborted (Use ClearAllErrors To ' \
                  'Continue)")'
        await fake.stream.write_lines(["E1004 &", f"00003 {aborted}", "00003 %", "E1004 %"])
        fake.held.clear()
        done: list[str] = []
        errors: dict[str, str] = {}
        async with asyncio.timeout(30):
            while "E1004" not in done:
                got = await client.read_line()
                if got[6:7] == "%":
                    done.append(got[:5])
                elif got[6:7] == "!":
                    errors[got[:5]] = got[6:]
        assert done == ["00003", *(x[:5] for x in flood), "E1004"]
        assert all(errors[x[:5]].startswith(("! Error(2, 0006, ", "! Error(2, 0000, "))
                   for x in flood)
        assert not any(x.startswith("00004 ") for x in fake.received)
    run(main)


def test_abrupt_disconnects_leave_the_guard_serving(tmp_path: Path) -> None:
    async def main() -> None:
        fake = FakeCMM()
        guard, fake, client, net = await _setup(tmp_path, fake=fake)
        await _session(client)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        fake.hold = {"GoTo"}
        await client.write_line("00003 GoTo(X(10))")
        assert await client.read_line() == "00003 &"
        await client.write_line("00004 GoTo(X(20))")  # held by the guard
        client.write_raw(b"00005 GetDMEV")  # half a line
        client.abort()  # reset in the middle of everything
        await asyncio.sleep(0.1)
        # a new client: fresh CMM connection, nothing known, motion refused until the
        # state is read (the guard asks for it)
        fake.hold = set()
        c2 = await net.open_connection("guard")
        await _session(c2)
        assert guard.state is not None and not guard.state.position_known
        got = await exchange(c2, "00002 GoTo(X(0), Y(0), Z(310))")
        assert got == ["00002 &", "00002 %"]
        assert fake.received[-4:] == [*SYNC, "00002 GoTo(X(0), Y(0), Z(310))"]
        # the CMM resets the connection: open work fails with 0503, motion refused
        fake.hold = {"GoTo"}
        await c2.write_line("00003 GoTo(X(0), Y(0), Z(320))")
        assert await c2.read_line() == "00003 &"
        assert fake.stream is not None
        fake.stream.abort()
        got = await _read_until(c2, "00003 %")
        assert "Error(9, 0503" in got[0]
        got = await exchange(c2, "00004 GoTo(X(1))")
        assert "Error(9, 0503" in got[1]
        await c2.aclose()
        # and yet another client gets a working guard again
        fake.hold = set()
        c3 = await net.open_connection("guard")
        await _session(c3)
        await exchange(c3, "00002 Get(X(), Y(), Z())")
        await _motion_works(c3, "00003")
        lines = (tmp_path / "decisions.jsonl").read_text().splitlines()
        assert all(json.loads(x)["tag"] for x in lines)  # every record intact
        assert guard.stats.connections == 3
    run(main)


# ------------------------------------------------------------- property test
_VALID = [
    "GoTo(X(0), Y(0), Z(310))", "GoTo(X(200), Y(200), Z(50))", "GoTo(Z(400))",
    "PtMeas(X(200), Y(200), Z(100), IJK(0, 0, 1))", "Home()", "Get(X(), Y(), Z())",
    "ClearAllErrors()", "GetDMEVersion()", "SetProp(Tool.PtMeasPar.Approach(2))",
    "AlignTool(1, 0, 0, 0)", 'ChangeTool("Probe1")', "EnableUser()", "ReQualify()",
    "XX.Move(1)", "ScanOnLine(2,2,2,4,4,4,1,1,1,.1)", "SetCoordSystem(PartCsy)",
    "SetCsyTransformation(PartCsy, 10, 0, 0, 0, 0, 90)",
]


@st.composite
def traffic(draw: st.DrawFn) -> list[bytes]:
    out = []
    for k in range(draw(st.integers(5, 25))):
        body = draw(st.sampled_from(_VALID))
        tag = f"{k + 2:05d} "
        line = (tag + body).encode()
        mode = draw(st.integers(0, 5))
        if mode == 1:  # mutate one byte
            i = draw(st.integers(0, len(line) - 1))
            line = line[:i] + bytes([draw(st.integers(0, 255))]) + line[i + 1:]
        elif mode == 2:  # cut
            line = line[:draw(st.integers(0, len(line)))]
        elif mode == 3:  # random printable junk
            line = tag.encode() + draw(st.binary(max_size=40))
        out.append(line.replace(b"\r", b"").replace(b"\n", b""))
    return out


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(lines=traffic())
def test_no_motion_reaches_the_cmm_without_an_allowed_verdict(tmp_path: Path,
                                                              lines: list[bytes]) -> None:
    log = tmp_path / "decisions.jsonl"
    if log.exists():
        log.unlink()

    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        for line in lines:
            client.write_raw(line + b"\r\n")
        client.write_raw(b"09999 GetDMEVersion()\r\n")
        try:
            await _read_until(client, "09999 %", timeout=20)
        except ConnectionClosed:  # pragma: no cover - the guard must not drop us
            pytest.fail("the guard closed the connection")
        allowed = {json.loads(x)["tag"] for x in log.read_text().splitlines()
                   if json.loads(x)["allowed"]} if log.exists() else set()
        for raw in fake.received:
            try:
                cmd = parse_command(raw, strict=False)
            except ParseError:
                pytest.fail(f"the guard forwarded an unparseable line {raw!r}")
            if cmd.tag == "99999":
                assert cmd.name in ("Get", "GetProp", "GetChangeToolAction", "GetCoordSystem",
                                    "IsHomed",
                                    "GetCsyTransformation",
                                    "ClearAllErrors")
                continue
            if cmd.name in MOVING_COMMANDS or cmd.name == "EnableUser":
                assert cmd.tag in allowed, raw
        guard.close()
    run(main)


def test_cmm_loss_completes_every_open_transaction(tmp_path: Path) -> None:
    async def main() -> None:
        guard, fake, client, _ = await _setup(tmp_path)
        await _session(client)
        await exchange(client, "00002 Get(X(), Y(), Z())")
        fake.silent = {"GoTo", "GetPropE"}  # the CMM never even acknowledges these
        await client.write_line("E0003 GetPropE(Tool.PtMeasPar.Speed())")
        await client.write_line("00004 GoTo(X(0), Y(0), Z(310))")
        await asyncio.sleep(0.1)
        assert fake.received[-1] == "00004 GoTo(X(0), Y(0), Z(310))"
        assert fake.stream is not None
        fake.stream.abort()
        got = await _read_until(client, "00004 %")
        assert "E0003 %" in got and "00004 &" in got
        assert got.index("00004 &") < got.index("00004 %")
        assert sum("Error(9, 0503" in x for x in got) == 2
    run(main)
