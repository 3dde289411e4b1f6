"""Response latency of the virtual CMM (I++ DME server + simulator).

Run:  .venv/bin/python benchmarks/bench_server.py [--n 300] [--scene collision/demo]

For each transport (the in-memory network, TCP on 127.0.0.1) and each
world (no scene; the demo cell with its meshes and the bridge machine) the
median and 95th percentile time from writing a command line to reading its
``%`` for

* ``Get(X(), Y(), Z())`` (no motion: protocol and queue overhead),
* a short ``GoTo`` (1 mm, alternating) at speed factor 1e5, so that the
  simulated motion (about 0.1 s) costs about 1 us and the time is the
  server's: parsing, the travel check and the collision check of the move,
* ``PtMeas`` on the demo cell's bracket top (approach, search, contact
  refinement, retract: four engine queries).

The guard's latency benchmark compares guard vs direct on this server; these
are the "direct" numbers.

Then the probing accuracy against ground truth: ``PtMeas`` on a sphere of
radius 25 mm (an exact primitive) from random directions over the upper
hemisphere; the reported tip centre must lie at ``R + r`` from the sphere's
centre.  Error = ``| |c - centre| - (R + r) |`` in micrometres (median, max),
and the angle between the reported ``IJK()`` and the true surface normal.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import time
from pathlib import Path

from cmmvision.collision.scene import Scene, load_scene
from cmmvision.ippdme.protocol import prop
from cmmvision.ippdme.server import IppServer
from cmmvision.ippdme.transport import LineStream, MemoryNetwork, open_connection, server_address
from cmmvision.virtualcmm import VirtualCMM

REPO = Path(__file__).resolve().parents[1]


async def _transact(stream: LineStream, line: str) -> float:
    t0 = time.perf_counter()
    await stream.write_line(line)
    done = f"{line[:5]} %"
    while True:
        got = await stream.read_line(timeout=10)
        if got == done:
            return time.perf_counter() - t0
        if "!" in got[6:7]:
            raise RuntimeError(f"{line!r}: {got}")


async def _session(stream: LineStream, scene: Scene | None) -> tuple[str, str]:
    for line in ("00001 StartSession()", "00002 Home()",
                 "00003 SetProp(Tool.GoToPar.Speed(500), Tool.GoToPar.Accel(3000))"):
        await _transact(stream, line)
    if scene is None:
        await _transact(stream, "00004 GoTo(X(0), Y(0), Z(0))")
        return "GoTo(X(1), Y(0), Z(0))", "GoTo(X(0), Y(0), Z(0))"
    await _transact(stream, "00004 GoTo(X(300), Y(470), Z(150))")
    return "GoTo(X(301), Y(470), Z(150))", "GoTo(X(300), Y(470), Z(150))"


async def _measure(stream: LineStream, scene: Scene | None, n: int) -> dict[str, list[float]]:
    a, b = await _session(stream, scene)
    out: dict[str, list[float]] = {"Get": [], "GoTo 1 mm": []}
    if scene is not None:
        out["PtMeas"] = []
    tag = 10
    for i in range(n):
        tag += 1
        out["Get"].append(await _transact(stream, f"{tag:05d} Get(X(), Y(), Z())"))
        tag += 1
        out["GoTo 1 mm"].append(await _transact(stream, f"{tag:05d} {a if i % 2 == 0 else b}"))
    if scene is not None:
        for _ in range(max(10, n // 10)):
            tag += 1
            out["PtMeas"].append(await _transact(
                stream, f"{tag:05d} PtMeas(X(300), Y(470), Z(75), IJK(0, 0, 1))"))
            tag += 1
            await _transact(stream, f"{tag:05d} {b}")
    return out


async def _run(transport: str, scene: Scene | None, n: int) -> dict[str, list[float]]:
    cmm = VirtualCMM(scene, speed_factor=1e5)
    server = IppServer(cmm)
    if transport == "memory":
        net = MemoryNetwork()
        await net.start_server(server.handle, "cmm")
        stream = await net.open_connection("cmm")
        try:
            return await _measure(stream, scene, n)
        finally:
            await stream.aclose()
    tcp = await server.serve_tcp("127.0.0.1", 0)
    async with tcp:
        host, port = server_address(tcp)
        stream = await open_connection(host, port)
        try:
            return await _measure(stream, scene, n)
        finally:
            await stream.aclose()


async def _accuracy(n: int, seed: int = 7) -> tuple[list[float], list[float]]:
    import numpy as np

    from cmmvision.collision.scene import scene_from_dict
    from cmmvision.ippdme.client import Client

    centre = np.array([300.0, 300.0, 100.0])
    radius = 25.0
    scene = scene_from_dict({"units": "mm", "object": [
        {"name": "sphere", "sphere_mm": radius, "translation_mm": centre.tolist()}]},
        file=REPO / "scene.toml")
    cmm = VirtualCMM(scene, speed_factor=1e5)
    r_tip = cmm.tip_radius_mm
    server = IppServer(cmm)
    net = MemoryNetwork()
    await net.start_server(server.handle, "cmm")
    c = Client(await net.open_connection("cmm"))
    await c.start_session()
    await c.home()
    await c.call("OnPtMeasReport", *[prop(p) for p in ("X", "Y", "Z", "IJK")])
    rng = np.random.default_rng(seed)
    errors_um: list[float] = []
    angles_deg: list[float] = []
    for _ in range(n):
        v = rng.normal(size=3)
        v[2] = abs(v[2]) + 0.3          # upper part: the stylus comes from above
        v /= np.linalg.norm(v)
        nominal = centre + (radius + rng.uniform(-1.0, 1.0)) * v
        park = centre + (radius + 30.0) * v
        safe_z = centre[2] + radius + 150.0
        await c.goto(z=safe_z)
        await c.goto(park[0], park[1], safe_z)
        await c.goto(*park)
        res = await c.ptmeas(*nominal, ijk=tuple(v))
        p = np.array([res["X"], res["Y"], res["Z"]], dtype=float)
        errors_um.append(abs(float(np.linalg.norm(p - centre)) - (radius + r_tip)) * 1e3)
        ijk = np.array(res["IJK"], dtype=float)
        true_n = (p - centre) / np.linalg.norm(p - centre)
        # arctan2 of |cross| and dot: arccos is ill-conditioned at small angles
        angles_deg.append(float(np.degrees(np.arctan2(np.linalg.norm(np.cross(ijk, true_n)),
                                                      float(ijk @ true_n)))))
    await c.close()
    return errors_um, angles_deg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=300, help="repetitions per command")
    ap.add_argument("--scene", type=Path, default=REPO / "collision" / "demo")
    args = ap.parse_args()
    scene = load_scene(args.scene)
    rows = []
    for transport in ("memory", "tcp"):
        for label, sc in (("no scene", None), (scene.path.parent.name if scene.path else "scene",
                                               scene)):
            res = asyncio.run(_run(transport, sc, args.n))
            for cmd, ts in res.items():
                ms = sorted(t * 1e3 for t in ts)
                p95 = ms[min(len(ms) - 1, int(0.95 * len(ms)))]
                rows.append((transport, label, cmd, len(ms), statistics.median(ms), p95))
    print(f"{'transport':<9}  {'world':<9}  {'command':<10}  {'n':>4}  {'median ms':>9}  "
          f"{'p95 ms':>7}")
    print("-" * 58)
    for t, w, c, n, med, p95 in rows:
        print(f"{t:<9}  {w:<9}  {c:<10}  {n:>4}  {med:>9.3f}  {p95:>7.3f}")
    get = {(t, w): med for t, w, c, _, med, _ in rows if c == "Get"}
    goto = {(t, w): med for t, w, c, _, med, _ in rows if c == "GoTo 1 mm"}
    print()
    for key in get:
        print(f"{key[0]:<6} {key[1]:<9}  GoTo/Get median ratio {goto[key] / get[key]:.1f}")
    errs, angs = asyncio.run(_accuracy(max(20, args.n // 5)))
    print()
    print(f"PtMeas on a 25 mm sphere, {len(errs)} points from random directions:")
    print(f"  radial error  median {statistics.median(errs):.2e} um   max {max(errs):.2e} um")
    print(f"  IJK vs true normal  median {statistics.median(angs):.2e} deg   "
          f"max {max(angs):.2e} deg")


if __name__ == "__main__":
    main()
