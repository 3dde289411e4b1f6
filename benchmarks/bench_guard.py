"""Latency the guard adds: non-moving commands and checked moves, guard vs direct.

One run, one process, loopback TCP: a fast scripted CMM (answers at once, so
the CMM itself adds nothing), a client talking to it directly and a client
talking to it through the guard, alternating command by command so drift
cancels.  The world holds a ~200k-triangle mesh (a UV sphere, radius 80 mm)
and the moves pass it at 1-40 mm (so the engine measures real pairs), plus
far-away moves.  Also: how long an ``AbortE`` takes to reach the CMM while
the guard is checking a move.

    .venv/bin/python benchmarks/bench_guard.py [--n 300] [--triangles 200000]

The row "a line proxy parsing nothing" is the floor of any proxy on the same
sockets (what the guard's own work is measured above).

Targets (issue 5): median added latency < 0.2 ms per non-moving command and
< 2 ms per checked move against a 200k-triangle scene; (issue 11) an AbortE
reaches the CMM within 50 ms however many commands are piled up before it.
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import statistics
import threading
import time
from collections.abc import Awaitable, Callable

import numpy as np
import trimesh

from cmmvision.collision.engine import Engine
from cmmvision.collision.probe import ProbeSpec
from cmmvision.collision.world import World, WorldObject, mesh_key
from cmmvision.exceptions import ConnectionClosed
from cmmvision.frames import RigidTransform
from cmmvision.ippdme.protocol import parse_command
from cmmvision.ippdme.transport import LineStream, open_connection, server_address, start_server
from cmmvision.monitor.guard import Guard

CENTER = np.array([300.0, 300.0, 100.0])
RADIUS = 80.0


#: Answers to the guard's session-start queries (machine csy, one tool).
SYNC_ANSWERS = {"GetCoordSystem": "CoordSystem(MachineCsy)",
                "GetProp": 'Tool.Name("Probe1")'}


class FastCMM:
    """Answers every command at once (& then %, Get with its position)."""

    def __init__(self) -> None:
        self.arrivals: dict[str, float] = {}

    async def handle(self, stream: LineStream) -> None:
        pos = "X(0), Y(0), Z(400)"
        while True:
            line = await stream.read_line()
            cmd = parse_command(line, strict=False)
            self.arrivals[cmd.tag] = time.perf_counter()
            tag = cmd.tag
            if cmd.name == "Get":
                head = ", Tool.A(0), Tool.B(0)" if "Tool.A" in line else ""
                await stream.write_lines([f"{tag} &", f"{tag} # {pos}{head}", f"{tag} %"])
            elif cmd.name in SYNC_ANSWERS:  # what the guard asks at session start
                await stream.write_lines([f"{tag} &", f"{tag} # {SYNC_ANSWERS[cmd.name]}",
                                          f"{tag} %"])
            else:
                if cmd.name == "GoTo":
                    pos = ", ".join(f"{a.path}({a.args[0].value:g})" for a in cmd.args
                                    if a.args)
                await stream.write_lines([f"{tag} &", f"{tag} %"])


def sphere_world(triangles: int) -> World:
    n = max(8, int(round(np.sqrt(triangles / 4.0))))
    mesh = trimesh.creation.uv_sphere(radius=RADIUS, count=[n, n])
    obj = WorldObject("sphere", "mesh", mesh, RigidTransform.from_euler_xyz_deg(
        (0.0, 0.0, 0.0), CENTER), key=mesh_key(mesh))
    return World([obj], probe=ProbeSpec(), table_z_mm=0.0)


def moves(rng: np.random.Generator, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Move pairs: 2/3 pass the sphere's top at 1-40 mm, 1/3 far away."""
    out = []
    for k in range(n):
        if k % 3 == 2:
            a = np.array([600.0, 800.0, 300.0]) + rng.uniform(-50, 50, 3)
            b = a + rng.uniform(-80, 80, 3)
        else:
            gap = rng.uniform(1.0, 40.0)
            z = CENTER[2] + RADIUS + 2.0 + gap  # tip radius 2
            a = np.array([CENTER[0] - 150.0, CENTER[1] + rng.uniform(-30, 30), z])
            b = np.array([CENTER[0] + 150.0, a[1], z])
        out.append((a, b))
    return out


def line_proxy(host: str, port: int) -> Callable[[LineStream], Awaitable[None]]:
    """A proxy that relays lines both ways and parses nothing: the floor of any proxy
    (two more sockets per round trip), the row the guard's own work is measured above."""
    async def handle(client: LineStream) -> None:
        up = await open_connection(host, port)

        async def back() -> None:
            while True:
                client.write_raw((await up.read_line()).encode("ascii") + b"\r\n")

        task = asyncio.get_running_loop().create_task(back())
        try:
            while True:
                up.write_raw((await client.read_line()).encode("ascii") + b"\r\n")
        except ConnectionClosed:
            pass
        finally:
            task.cancel()
            await up.aclose()
    return handle


async def roundtrip(stream: LineStream, line: str) -> float:
    t0 = time.perf_counter()
    await stream.write_line(line)
    end = f"{line[:5]} %"
    while True:
        got = await stream.read_line()
        if got == end:
            return (time.perf_counter() - t0) * 1e3
        if " ! " in got:
            raise RuntimeError(f"unexpected error: {got}")


class ThreadCMM(threading.Thread):
    """A CMM on a blocking socket in its own thread: answers & % (Get with a
    position) to every line and notes when the bytes of each AbortE arrived."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.address = self.listener.getsockname()[:2]
        self.abort_arrivals: list[float] = []

    def run(self) -> None:
        conn, _ = self.listener.accept()
        buf = b""
        while True:
            chunk = conn.recv(1 << 16)
            t = time.perf_counter()
            if not chunk:
                return
            buf += chunk
            *lines, buf = buf.split(b"\r\n")
            out = []
            for raw in lines:
                tag = raw[:5].decode()
                if b" AbortE(" in raw:
                    self.abort_arrivals.append(t)
                out.append(f"{tag} &")
                if b" Get(" in raw:
                    out.append(f"{tag} # X(0), Y(0), Z(400)"
                               + (", Tool.A(0), Tool.B(0)" if b"Tool.A" in raw else ""))
                for name, answer in SYNC_ANSWERS.items():
                    if f" {name}(".encode() in raw:
                        out.append(f"{tag} # {answer}")
                out.append(f"{tag} %")
            conn.sendall("".join(x + "\r\n" for x in out).encode())


async def flood_abort(world: World, engine: Engine, rng: np.random.Generator) -> list[float]:
    cmm = ThreadCMM()
    cmm.start()
    guard = Guard(world, engine, cmm.address)
    gserver = await guard.start(("127.0.0.1", 0))
    via = await open_connection(*server_address(gserver))
    await roundtrip(via, "00001 StartSession()")
    await roundtrip(via, "00002 Get(X(), Y(), Z())")
    out = []
    k = 3
    for a, _ in moves(rng, 10):
        await roundtrip(via, f"{k:05d} ClearAllErrors()")
        lines = [f"{k + 1:05d} GoTo(X({a[0]:.3f}), Y({a[1]:.3f}), Z({a[2]:.3f}))"]
        lines += [f"{k + 2 + i:05d} Get(X(), Y(), Z())" for i in range(1000)]
        k += 1002
        await via.write_lines(lines)
        t0 = time.perf_counter()
        await via.write_line(f"E{len(out) + 1:04d} AbortE()")
        pending = {f"E{len(out) + 1:04d} %", f"{lines[-1][:5]} %"}
        while pending:
            pending.discard(await via.read_line())
        out.append((cmm.abort_arrivals[-1] - t0) * 1e3)
    await via.aclose()
    guard.close()
    gserver.close()
    return out


async def main(n: int, triangles: int) -> None:
    world = sphere_world(triangles)
    ntri = sum(len(o.mesh.faces) for o in world.objects)
    engine = Engine(world)
    engine.check_move([0, 0, 400], [1, 1, 400])  # build the BVH before timing
    cmm = FastCMM()
    server = await start_server(cmm.handle, "127.0.0.1", 0)
    host, port = server_address(server)
    guard = Guard(world, engine, (host, port))
    gserver = await guard.start(("127.0.0.1", 0))
    pserver = await start_server(line_proxy(host, port), "127.0.0.1", 0)
    direct = await open_connection(host, port)
    via = await open_connection(*server_address(gserver))
    proxied = await open_connection(*server_address(pserver))
    tags = iter(range(1, 99000))

    def tag() -> str:
        return f"{next(tags):05d}"

    for s in (direct, via):
        await roundtrip(s, f"{tag()} StartSession()")
        await roundtrip(s, f"{tag()} Get(X(), Y(), Z())")
    rng = np.random.default_rng(1)
    plain = {"GetDMEVersion()": ([], []), "Get(X(), Y(), Z())": ([], []),
             "SetProp(Tool.GoToPar.Speed(100))": ([], [])}
    floor: tuple[list[float], list[float]] = ([], [])
    await roundtrip(proxied, f"{tag()} StartSession()")
    for _ in range(n):
        for cmd, (d, g) in plain.items():
            d.append(await roundtrip(direct, f"{tag()} {cmd}"))
            g.append(await roundtrip(via, f"{tag()} {cmd}"))
        floor[0].append(await roundtrip(direct, f"{tag()} GetDMEVersion()"))
        floor[1].append(await roundtrip(proxied, f"{tag()} GetDMEVersion()"))
    move_d: list[float] = []
    move_g: list[float] = []
    for a, b in moves(rng, n):
        for s, out in ((direct, move_d), (via, move_g)):
            await roundtrip(s, f"{tag()} GoTo(X({a[0]:.3f}), Y({a[1]:.3f}), Z({a[2]:.3f}))")
            out.append(await roundtrip(
                s, f"{tag()} GoTo(X({b[0]:.3f}), Y({b[1]:.3f}), Z({b[2]:.3f}))"))
    # AbortE while a move is being checked: time until the CMM has it
    abort_ms = []
    for a, b in moves(rng, 30)[:20]:
        await roundtrip(via, f"{tag()} ClearAllErrors()")
        await roundtrip(via, f"{tag()} GoTo(X({a[0]:.3f}), Y({a[1]:.3f}), Z({a[2]:.3f}))")
        t_move, t_abort = tag(), f"E{next(tags) % 9000 + 1:04d}"
        await via.write_line(f"{t_move} GoTo(X({b[0]:.3f}), Y({b[1]:.3f}), Z({b[2]:.3f}))")
        t0 = time.perf_counter()
        await via.write_line(f"{t_abort} AbortE()")
        pending = {f"{t_abort} %", f"{t_move} %"}  # the fake CMM does not abort moves
        while pending:
            pending.discard(await via.read_line())
        abort_ms.append((cmm.arrivals[t_abort] - t0) * 1e3)
        await roundtrip(via, f"{tag()} Get(X(), Y(), Z())")

    # AbortE behind a flood: a move and 1000 commands sent at once without waiting for
    # any ack, then AbortE; time from sending the AbortE until its bytes reach the CMM
    # (a CMM in its own thread that timestamps on receipt, so the fake CMM's own work
    # on this event loop is not counted)
    flood_ms = await flood_abort(world, engine, rng)

    def med(x: list[float]) -> float:
        return statistics.median(x)

    def p90(x: list[float]) -> float:
        return float(np.percentile(x, 90))

    print(f"guard latency: loopback TCP, {n} samples per row, scene {ntri} triangles, "
          f"median check {med(list(guard.stats.check_ms)):.3f} ms in the engine")
    head = (f"{'command':36s} {'direct ms':>10s} {'guard ms':>10s} {'added ms':>10s} "
            f"{'added p90':>10s} {'target ms':>10s} {'ratio':>7s}")
    print(head)
    print("-" * len(head))
    rows = [(c, d, g, 0.2) for c, (d, g) in plain.items()]
    rows.append(("(a line proxy parsing nothing)", floor[0], floor[1], 0.2))
    rows.append(("GoTo near the 200k mesh (checked)", move_d, move_g, 2.0))
    for name, d, g, target in rows:
        added = [y - x for x, y in zip(d, g)]
        print(f"{name:36s} {med(d):10.3f} {med(g):10.3f} {med(added):10.3f} "
              f"{p90(added):10.3f} {target:10.3f} {med(added) / target:7.2f}")
    print(f"{'AbortE during a check: reaches CMM':36s} {'':10s} {'':10s} "
          f"{med(abort_ms):10.3f} {p90(abort_ms):10.3f}")
    print(f"{'AbortE behind 1000 piled commands':36s} {'':10s} {'':10s} "
          f"{med(flood_ms):10.3f} {max(flood_ms):10.3f} {50.0:10.3f} "
          f"{med(flood_ms) / 50.0:7.2f}  (p90 column: max)")
    print(f"moves checked {guard.stats.moves_checked}, refused {guard.stats.refused}")
    for s in (direct, via, proxied):
        await s.aclose()
    guard.close()
    gserver.close()
    pserver.close()
    server.close()


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300, help="samples per row")
    ap.add_argument("--triangles", type=int, default=200_000)
    args = ap.parse_args()
    asyncio.run(main(args.n, args.triangles))
