"""Speed of the collision engine against raw python-fcl and dense sampling.

Run from the repository root (takes about a minute; one core)::

    .venv/bin/python benchmarks/bench_collision.py [--sizes 1k,20k,200k,1M] [--queries 200]
        [--repeats 3]

For closed bumpy spheres of about 1k, 20k, 200k and 1M triangles (the part is
a BVH mesh, the probe a 4 mm tip, a 50 x 2.5 mm stylus and a 60 x 25 mm body)
it prints, per scene:

* BVH build time (first sync) and the reload time of the same mesh (cache hit);
* median times of ``Engine.clearance`` (one position), ``Engine.check_move``
  without clearance (the verdict) and with the minimum clearance, for
  positions and 1-30 mm moves 0.5-10 mm off the surface;
* beside each, the median time spent inside the raw python-fcl ``collide`` /
  ``distance`` calls that query made (timed call by call in a second pass),
  and the ratio of the two (the wrapper's overhead: broad phase, building
  swept shapes, inside tests, Python);
* beside the move check, dense sampling of the same moves (fcl distance of the
  probe at every 0.02 mm), extrapolated from a timed subset, and the speed-up;
* in a separate process, the peak resident memory with the 1M-triangle scene
  loaded and queried.

Targets (median, one core, 200k scene): verdict < 1 ms, with minimum
clearance < 3 ms, overhead < 1.5x; BVH build of 1M < 5 s and cached.

Times are the CPU time of the benchmark's thread (``time.thread_time``;
fcl and the engine's open3d inside test run on the calling thread), so a
machine shared with other jobs inflates them less; on an idle core they
equal the wall time.  Each query is timed ``--repeats`` times (both the
plain and the instrumented pass) and its smallest time kept, for the
wrapper and for the raw calls alike, before the median over the queries:
that filters the cache and frequency noise of a loaded machine out of both
sides of the ratio.  The load average is printed with the table.
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import subprocess
import sys
import time
from typing import Any

import numpy as np
import trimesh

from cmmvision.collision import backends, solids
from cmmvision.collision.engine import Engine
from cmmvision.collision.probe import ProbeSpec
from cmmvision.collision.scene import Safety
from cmmvision.collision.world import World, WorldObject
from cmmvision.frames import RigidTransform
from cmmvision.monitor.policy import status_of

SIZES = {"1k": 16, "20k": 71, "200k": 224, "1M": 500}
PROBE = ProbeSpec()


def bumpy_sphere(count: int) -> trimesh.Trimesh:
    """A closed UV sphere (radius ~100 mm, 4 count^2 triangles) with 3 mm bumps."""
    m = trimesh.creation.uv_sphere(radius=100.0, count=[count, count])
    v = m.vertices
    r = 100.0 + 3.0 * np.sin(v[:, 0] / 7.0) * np.cos(v[:, 1] / 9.0)
    m.vertices = v / np.linalg.norm(v, axis=1, keepdims=True) * r[:, None]
    return m


def world_of(mesh: trimesh.Trimesh) -> World:
    pose = RigidTransform(np.eye(3), np.zeros(3))
    return World([WorldObject("part", "mesh", mesh, pose)], probe=PROBE,
                 safety=Safety(clearance_mm=5.0, stop_mm=0.5), table_z_mm=-1000.0)


def near_positions(rng: np.random.Generator, n: int) -> np.ndarray:
    """Tip centres 0.5-10 mm above the upper half of the sphere (stylus pointing away)."""
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.3
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * (103.0 + 2.0 + rng.uniform(0.5, 10.0, size=(n, 1)))


class Recorder:
    """Stands in for the collision library inside a backend module and times its raw
    ``collide`` / ``distance`` calls."""

    def __init__(self, lib: Any) -> None:
        self.seconds = 0.0
        self.calls = 0
        self._fcl = lib

    def __getattr__(self, name: str) -> Any:
        return getattr(self._fcl, name)

    def collide(self, o1: Any, o2: Any, req: Any, res: Any) -> Any:
        t0 = time.thread_time()
        out = self._fcl.collide(o1, o2, req, res)
        self.seconds += time.thread_time() - t0
        self.calls += 1
        return out

    def distance(self, o1: Any, o2: Any, req: Any, res: Any) -> Any:
        t0 = time.thread_time()
        out = self._fcl.distance(o1, o2, req, res)
        self.seconds += time.thread_time() - t0
        self.calls += 1
        return out


def timed(fn: Any, args_list: list[tuple[Any, ...]], repeats: int = 1,
          backend: str = "fcl") -> tuple[np.ndarray, np.ndarray]:
    """Per-query time of ``fn`` and the time spent inside the raw fcl calls it made.

    Two passes over the same queries: the time without instrumentation,
    then the time inside each fcl ``collide`` / ``distance`` call with the
    backend's library module replaced by a timing stand-in (which slows the
    wrapper, not the calls).  With ``repeats > 1`` both passes run that many times and
    each query keeps its smallest time of each kind.
    """
    walls, raws = [], []
    for _ in range(max(1, repeats)):
        wall, raw = [], []
        for args in args_list:
            t0 = time.thread_time()
            fn(*args)
            wall.append(time.thread_time() - t0)
        mod = backends.load(backend)
        lib = backends.BACKENDS[backend]
        rec = Recorder(getattr(mod, lib))
        setattr(mod, lib, rec)
        try:
            for args in args_list:
                rec.seconds = 0.0
                fn(*args)
                raw.append(rec.seconds)
        finally:
            setattr(mod, lib, rec._fcl)
        walls.append(wall)
        raws.append(raw)
    return np.min(walls, axis=0), np.min(raws, axis=0)


def dense_move(engine: Engine, a: np.ndarray, b: np.ndarray, step_mm: float = 0.02,
               limit: int | None = None) -> tuple[float, int]:
    """Dense sampling of a move with fcl distances of the probe (time of ``limit`` samples)."""
    import fcl

    parts = engine._parts(None)[:3]
    part = engine._obstacles["part"]
    n = int(np.ceil(np.linalg.norm(b - a) / step_mm)) + 1
    ts = np.linspace(0.0, 1.0, n)[: limit or n]
    t0 = time.thread_time()
    for t in ts:
        p = a + t * (b - a)
        for q in parts:
            q.obj.setTranslation(q.center(p))
            res = fcl.CollisionResult()
            if not fcl.collide(q.obj, part.obj, fcl.CollisionRequest(), res):
                fcl.distance(q.obj, part.obj, fcl.DistanceRequest(True), fcl.DistanceResult())
    return (time.thread_time() - t0) / len(ts) * n, n


def raw_queries(engine: Engine, pos: np.ndarray, repeats: int) -> tuple[float, float]:
    """Median time of one backend ``collide`` and one ``distance`` of the tip sphere
    against the part at each position (the library call and the backend's normalising
    of its answer, no engine)."""
    b = engine._b
    tip = engine._parts(None)[0].obj
    part = engine._obstacles["part"].obj
    tc, td = [], []
    for p in pos:
        tip.setTranslation(p)
        best_c = best_d = math.inf
        for _ in range(max(1, repeats)):
            t0 = time.thread_time()
            b.collide(tip, part)
            t1 = time.thread_time()
            b.distance(tip, part)
            t2 = time.thread_time()
            best_c, best_d = min(best_c, t1 - t0), min(best_d, t2 - t1)
        tc.append(best_c)
        td.append(best_d)
    return float(np.median(tc)), float(np.median(td))


def bench_scene(label: str, count: int, queries: int, rng: np.random.Generator,
                repeats: int = 3, backend: str = "fcl") -> dict:
    mesh = bumpy_sphere(count)
    tri = len(mesh.faces)
    solids._BVH_CACHE.clear()
    solids._OCCUPANCY_CACHE.clear()
    world = world_of(mesh)
    engine = Engine(world, backend=backend)
    t0 = time.thread_time()
    engine._sync()
    build = time.thread_time() - t0
    t0 = time.thread_time()
    Engine(world_of(mesh), backend=backend)._sync()  # a reload: the BVH comes from the cache
    reload = time.thread_time() - t0
    pos = near_positions(rng, queries)
    dirs = rng.normal(size=(queries, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ends = pos + dirs * rng.uniform(1.0, 30.0, size=(queries, 1))
    engine.clearance(pos[0])  # warm-up (part templates, occupancy scene)
    engine.check_move(pos[0], ends[0])
    c_wall, c_raw = timed(lambda p: engine.clearance(p), [(p,) for p in pos], repeats,
                          backend)
    v_wall, v_raw = timed(lambda a, b: engine.check_move(a, b, clearance=False),
                          list(zip(pos, ends)), repeats, backend)
    m_wall, m_raw = timed(lambda a, b: engine.check_move(a, b), list(zip(pos, ends)), repeats,
                          backend)
    collide_s, distance_s = raw_queries(engine, pos, repeats)
    statuses = [status_of(engine.check_move(a, b), engine.safety) for a, b in zip(pos, ends)]
    dense = ([dense_move(engine, a, b, limit=40)[0] for a, b in zip(pos[:10], ends[:10])]
             if backend == "fcl" else [math.nan])
    return {"scene": label, "backend": backend, "triangles": tri, "build_s": build,
            "reload_s": reload, "collide_us": collide_s * 1e6, "distance_us": distance_s * 1e6,
            "clear_ms": np.median(c_wall) * 1e3, "clear_raw_ms": np.median(c_raw) * 1e3,
            "verdict_ms": np.median(v_wall) * 1e3, "verdict_raw_ms": np.median(v_raw) * 1e3,
            "move_ms": np.median(m_wall) * 1e3, "move_raw_ms": np.median(m_raw) * 1e3,
            "dense_ms": float(np.median(dense)) * 1e3,
            "collisions": sum(s == "collision" for s in statuses), "queries": queries}


def memory_child() -> None:
    """Load and query the 1M-triangle scene; print the peak RSS in MiB."""
    mesh = bumpy_sphere(SIZES["1M"])
    engine = Engine(world_of(mesh))
    p = near_positions(np.random.default_rng(1), 20)
    for a in p:
        engine.clearance(a)
        engine.check_move(a, a + [5.0, 0.0, -2.0])
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)


BIG_SUBDIVISIONS = 7  # an icosphere of 20 * 4^7 = 327,680 triangles


def restart_child(scene_path: str, backend: str) -> None:
    """One start: load the scene, build the engine, check the first move, then check-path's
    per-move cost on the demo inspection; print JSON (seconds, ms per move)."""
    import json

    from cmmvision import api
    from cmmvision.collision.scene import load_scene
    from cmmvision.resources import data_path

    t0 = time.perf_counter()
    scene = load_scene(scene_path)
    engine = Engine(World.from_scene(scene), backend=backend)
    engine.check_move([350.0, 500.0, 200.0], [350.0, 500.0, 150.0])
    start_s = time.perf_counter() - t0
    prg = data_path("collision", "demo", "inspection.prg")
    api.check_program(engine, prg, (350, 500, 200))  # warm-up (head-angle layouts)
    t1 = time.perf_counter()
    report = api.check_program(engine, prg, (350, 500, 200))
    per_move_ms = (time.perf_counter() - t1) * 1e3 / max(1, len(report.moves))
    print(json.dumps({"start_s": start_s, "per_move_ms": per_move_ms,
                      "moves": len(report.moves)}))


def restart_bench(names: list[str]) -> None:
    """Restart cost: a fresh process on the demo cell, and on the demo cell with the
    bracket replaced by a 327,680-triangle mesh: without the disk cache (every start as
    before it), then with it cold and warm."""
    import json
    import tempfile
    from pathlib import Path

    from cmmvision.resources import data_path

    demo = Path(data_path("collision", "demo", "scene.toml"))
    with tempfile.TemporaryDirectory() as tmp:
        mesh = trimesh.creation.icosphere(subdivisions=BIG_SUBDIVISIONS, radius=40.0)
        mesh.apply_translation([0.0, 0.0, 40.0])
        mesh.export(Path(tmp) / "big.stl")
        text = demo.read_text().replace("../../models/", f"{demo.parents[2].as_posix()}/models/")
        small = Path(tmp) / "small.toml"
        small.write_text(text)
        big = Path(tmp) / "big.toml"
        big.write_text(text.replace(f"{demo.parents[2].as_posix()}/models/parts/bracket.stl",
                                    (Path(tmp) / "big.stl").as_posix()))
        rows = []
        for name in names:
            cache = Path(tmp) / f"cache-{name}"
            for label, scene, where in (
                    ("demo cell, cache off", small, "off"), ("327,680 triangles, cache off", big,
                                                           "off"),
                    ("demo cell, warm cache", small, str(cache)),
                    ("327,680 triangles, cold cache", big, str(cache)),
                    ("327,680 triangles, warm cache", big, str(cache))):
                if label.startswith("demo cell, warm"):  # fill the cache with the demo cell
                    subprocess.run([sys.executable, __file__, "--restart-child", str(scene),
                                    "--backends", name], capture_output=True, check=True,
                                   env=dict(os.environ, CMMVISION_CACHE_DIR=where))
                env = dict(os.environ, CMMVISION_CACHE_DIR=where)
                out = subprocess.run([sys.executable, __file__, "--restart-child", str(scene),
                                      "--backends", name], capture_output=True, text=True,
                                     check=True, env=env)
                r = json.loads(out.stdout.strip().splitlines()[-1])
                rows.append([name, label, f"{r['start_s']:.2f}", f"{r['per_move_ms']:.2f}",
                             str(r["moves"]), f"{os.getloadavg()[0]:.1f}"])
    print("start = load the scene, build the engine, check one move (fresh process);"
          " per move = check-path of the demo inspection")
    print_table(["backend", "cell", "start s", "per move ms", "moves", "load"], rows)


def print_table(head: list[str], table: list[list[str]]) -> None:
    widths = [max(len(h), *(len(row[i]) for row in table)) for i, h in enumerate(head)]
    print("  ".join(h.rjust(w) for h, w in zip(head, widths)))
    for row in table:
        print("  ".join(c.rjust(w) for c, w in zip(row, widths)))


def side_by_side(rows: list[dict]) -> None:
    """One line per scene and query type: each backend's median and the faster one."""
    names = sorted({r["backend"] for r in rows})
    queries = [("collide", "collide_us", "us"), ("distance", "distance_us", "us"),
               ("swept verdict", "verdict_ms", "ms"), ("move + clearance", "move_ms", "ms"),
               ("clearance", "clear_ms", "ms"), ("BVH build", "build_s", "s")]
    table = []
    for scene in dict.fromkeys(r["scene"] for r in rows):
        by = {r["backend"]: r for r in rows if r["scene"] == scene}
        for label, key, unit in queries:
            vals = {n: by[n][key] for n in names if n in by}
            fast = min(vals, key=vals.__getitem__)
            ratio = max(vals.values()) / vals[fast] if len(vals) > 1 else 1.0
            table.append([scene, label] + [f"{vals[n]:.3f} {unit}" if n in vals else "-"
                                           for n in names] + [fast, f"{ratio:.2f}x"])
    print_table(["scene", "query"] + names + ["faster", "by"], table)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="1k,20k,200k,1M")
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3,
                    help="time each query this often and keep its smallest time")
    ap.add_argument("--backends", default=",".join(backends.available()),
                    help="collision backends to run, side by side (default: all installed)")
    ap.add_argument("--restart", action="store_true",
                    help="only the restart cost: demo cell against a 327,680-triangle cell")
    ap.add_argument("--memory-child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--restart-child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.memory_child:
        memory_child()
        return
    if args.restart_child:
        restart_child(args.restart_child, args.backends)
        return
    if args.restart:
        restart_bench(args.backends.split(","))
        return
    load0 = os.getloadavg()[0]
    rows = []
    for s in args.sizes.split(","):
        for name in args.backends.split(","):
            rng = np.random.default_rng(2026)  # the same queries for every backend
            rows.append(bench_scene(s, SIZES[s], args.queries, rng, args.repeats, name))
    head = ["scene", "backend", "triangles", "BVH build s", "reload s", "clearance ms",
            "raw ms", "ratio", "verdict ms", "raw ms", "ratio", "move+clear ms", "raw ms",
            "ratio", "dense 0.02 mm ms", "speed-up", "collisions"]
    table = [[r["scene"], r["backend"], str(r["triangles"]), f"{r['build_s']:.2f}",
              f"{r['reload_s']:.4f}",
              f"{r['clear_ms']:.3f}", f"{r['clear_raw_ms']:.3f}",
              f"{r['clear_ms'] / r['clear_raw_ms']:.2f}",
              f"{r['verdict_ms']:.3f}", f"{r['verdict_raw_ms']:.3f}",
              f"{r['verdict_ms'] / r['verdict_raw_ms']:.2f}",
              f"{r['move_ms']:.3f}", f"{r['move_raw_ms']:.3f}",
              f"{r['move_ms'] / r['move_raw_ms']:.2f}",
              f"{r['dense_ms']:.1f}", f"{r['dense_ms'] / r['move_ms']:.0f}x",
              f"{r['collisions']}/{r['queries']}"] for r in rows]
    print(f"median CPU time per query, best of {args.repeats} per query; load average "
          f"{load0:.1f} before, {os.getloadavg()[0]:.1f} after")
    print_table(head, table)
    if len(args.backends.split(",")) > 1:
        print()
        side_by_side(rows)
    if "1M" in args.sizes.split(","):
        out = subprocess.run([sys.executable, __file__, "--memory-child"], capture_output=True,
                             text=True, check=True)
        print(f"peak resident memory, 1M-triangle scene loaded and queried: "
              f"{float(out.stdout.strip()):.0f} MiB")


if __name__ == "__main__":
    main()
