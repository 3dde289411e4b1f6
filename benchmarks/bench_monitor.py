"""Live monitor: position checks, frame processing and a 60 s simulated run.

Run:  OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_monitor.py [--seconds 60] [--quick]

Cell: five marker-tracked fixtures (90 x 70 x 20 mm, 40 mm AprilTags) on the
table under the 700 x 1000 x 660 bridge CMM (``models/cmm/bridge.toml``) with
the TP20 probe; the seed paper's camera (``paper_workspace_camera``,
1280x1024).  The probe runs a loop over the fixtures at 100 mm/s with dips
toward them (clear, warn and stop positions), sampled at 200 Hz.

Tables printed:
1. position check (``Monitor.on_position``: clearance now + braking envelope
   sweep + verdict), median / p90 / p99 per status, without and with Rerun
   logging (target: median < 1 ms);
2. frame processing (``Monitor.on_frame``: tracker with the machine and
   probe masked at the current position, world update, JPEG + detections to
   Rerun), with the machine standing (mask cached) and moving (mask re-rendered
   every frame) (target: median < 30 ms);
3. a simulated run: 30 fps frames and 200 Hz positions for ``--seconds``,
   replayed through :func:`cmmvision.monitor.loop.replay` in one thread; lag
   = when an event is done minus its timestamp, in a real-time schedule where
   each event starts once it has arrived and the previous one is done.  Frames
   are pre-rendered (4 images, cycled): rendering is the simulator's cost, not
   the monitor's.  The frames do not show the machine (the monitor masks it
   anyway).  Keeping up = the lag stays bounded (p99, max) and the load
   (processing time / run time) is below 1.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cmmvision.collision.engine import Engine  # noqa: E402
from cmmvision.collision.scene import scene_from_dict  # noqa: E402
from cmmvision.collision.world import World  # noqa: E402
from cmmvision.monitor.loop import Monitor, MonitorConfig, replay  # noqa: E402
from cmmvision.sim.workspace import (  # noqa: E402
    WorkspaceRenderer,
    paper_workspace_camera,
    scene_bodies,
)
from cmmvision.tracking.tracker import WorkspaceTracker  # noqa: E402
from cmmvision.viz.blueprint import monitor_blueprint  # noqa: E402
from cmmvision.viz.rerun_log import Recorder  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
from bench_tracking import five_object_scene  # noqa: E402


def cell_scene():
    """The tracking benchmark's five marker-tracked fixtures, with the bridge and a probe."""
    objs = five_object_scene()["object"]
    data = {"units": "mm", "machine": {"file": "../models/cmm/bridge.toml"},
            "probe": {"file": "../models/probes/tp20-std.toml"},
            "safety": {"clearance_mm": 5.0, "stop_mm": 0.5}, "object": objs}
    return scene_from_dict(data, file=REPO / "benchmarks" / "bench_scene.toml")


def path_positions(seconds: float, rate_hz: float = 200.0, speed: float = 100.0):
    """A loop over the fixtures at z 80 with dips to 2-25 mm above their tops, constant speed."""
    way = []
    for i in range(5):
        x = 120.0 + 90.0 * i
        y = 200.0 + 60.0 * (i % 3)
        way += [(x, y, 80.0), (x, y, 22.0 + 2.0 + [2.0, 5.0, 10.0, 25.0, 3.0][i]), (x, y, 80.0)]
    way.append(way[0])
    pts = np.array(way)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    n = int(seconds * rate_hz)
    s = (np.arange(n) / rate_hz * speed) % cum[-1]
    out = np.column_stack([np.interp(s, cum, pts[:, k]) for k in range(3)])
    return [(k / rate_hz, out[k]) for k in range(n)]


def render(renderer, scene, seed):
    bodies, markers = scene_bodies(scene)
    return renderer.render(bodies, markers, rng=np.random.default_rng(seed)).image


def make_monitor(scene, cal, ref, recorder=None):
    world = World.from_scene(scene)
    tracker = WorkspaceTracker(scene, cal, reference_image=ref) if cal is not None else None
    return Monitor(scene, world, Engine(world), tracker, recorder, MonitorConfig(),
                   clock=lambda: 0.0)


def q(xs, p):
    return float(np.percentile(xs, p)) if len(xs) else float("nan")


def position_table(scene, positions, tmp):
    rows = []
    for label in ("no logging", "rerun .rrd"):
        rec = Recorder("bench", Path(tmp) / "pos.rrd") if label != "no logging" else None
        m = make_monitor(scene, None, None, rec)
        m.on_position(positions[0][1], 0.0)  # warm-up (BVH build)
        by: dict[str, list[tuple[float, float]]] = {}
        for t, p in positions:
            c0 = time.thread_time()
            t0 = time.perf_counter()
            r = m.on_position(p, t)
            by.setdefault(r.verdict.status, []).append(
                (1e3 * (time.perf_counter() - t0), 1e3 * (time.thread_time() - c0)))
        m.close()
        groups = [("all", [x for v in by.values() for x in v])]
        groups += [(st, by[st]) for st in ("clear", "warn", "stop") if st in by]
        for st, pairs in groups:
            w = [a for a, _ in pairs]
            c = [b for _, b in pairs]
            rows.append((label, st, len(w), statistics.median(w), q(w, 90), q(w, 99),
                         statistics.median(c), q(c, 90)))
    return rows


def frame_table(scene, cal, ref, images, frames, tmp):
    rows = []
    for label in ("machine standing", "machine moving"):
        rec = Recorder("bench", Path(tmp) / "frames.rrd")
        m = make_monitor(scene, cal, ref, rec)
        m.on_position((300.0, 250.0, 200.0), 0.0)
        m.on_frame(images[0], 0.0)  # warm-up: open3d, the known-world mask
        tot, trk, cpu = [], [], []
        for k in range(frames):
            t = (k + 1) / 30.0
            if label == "machine moving":
                m.on_position((300.0 + 3.3 * (k + 1), 250.0, 200.0), t)
            c = time.process_time()
            r = m.on_frame(images[k % len(images)], t)
            cpu.append(1e3 * (time.process_time() - c))
            tot.append(r.total_ms)
            trk.append(r.track_ms)
            assert all(o.detected for o in r.report.objects) and not r.report.seen_unknown
        m.close()
        rows.append((label, frames, statistics.median(trk), statistics.median(tot), q(tot, 90),
                     statistics.median(cpu)))
    return rows


class CachedFrames:
    """A recorded camera: pre-rendered images cycled at 30 fps."""

    live = False

    def __init__(self, images, n):
        self.images, self.n, self.k = images, n, 0

    def read(self):
        if self.k >= self.n:
            return None
        k = self.k
        self.k += 1
        return (k / 30.0, self.images[k % len(self.images)])

    def close(self):
        pass


def run_table(scene, cal, ref, images, seconds, tmp, live_seconds):
    positions = path_positions(seconds)
    frames = [(k / 30.0, images[k % len(images)]) for k in range(int(seconds * 30))]
    out = []
    for label, timer in (("wall", time.perf_counter), ("thread cpu", time.thread_time)):
        rec = Recorder("bench", Path(tmp) / "run.rrd", blueprint=monitor_blueprint())
        m = make_monitor(scene, cal, ref, rec)
        m.on_position(positions[0][1], -1.0)
        m.on_frame(images[0], -1.0)  # warm-up outside the timed run
        t0 = time.perf_counter()
        stats = replay(m, frames, positions, timer=timer)
        wall = time.perf_counter() - t0
        m.close()
        size = (Path(tmp) / "run.rrd").stat().st_size / 1e6
        busy = (sum(stats.position_ms) + sum(stats.frame_ms)) / 1e3
        out.append((f"replay, {label}", stats, busy / stats.duration_s, wall, size))
    if live_seconds > 0:
        import asyncio

        from cmmvision.monitor.loop import run_live

        rec = Recorder("bench", Path(tmp) / "live.rrd", blueprint=monitor_blueprint())
        m = make_monitor(scene, cal, ref, rec)
        m.clock = time.monotonic
        m.on_position(positions[0][1], time.monotonic())
        m.on_frame(images[0], time.monotonic())
        cam = CachedFrames(images, int(live_seconds * 30))
        live_pos = path_positions(live_seconds)
        c0 = time.process_time()
        t0 = time.perf_counter()
        stats = asyncio.run(run_live(m, cam, live_pos, speed=1.0))
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        m.close()
        size = (Path(tmp) / "live.rrd").stat().st_size / 1e6
        out.append(("live, threaded camera", stats, cpu / wall, wall, size))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the simulated run")
    ap.add_argument("--frames", type=int, default=60, help="timed frames per mode")
    ap.add_argument("--live-seconds", type=float, default=60.0,
                    help="length of the real-time run (0: skip)")
    ap.add_argument("--quick", action="store_true", help="10 s runs, 20 frames")
    args = ap.parse_args()
    if args.quick:
        args.seconds, args.frames, args.live_seconds = 10.0, 20, 10.0
    cv2.setNumThreads(1)
    scene = cell_scene()
    cam, cmm2camera = paper_workspace_camera()
    cal = (cam, cmm2camera)
    renderer = WorkspaceRenderer(cam, cmm2camera)
    ref = renderer.render([], [], rng=np.random.default_rng(1)).image
    images = [render(renderer, scene, s) for s in range(4)]
    load = os.getloadavg()[0]
    print(f"load average {load:.1f} on {os.cpu_count()} cores; times in ms (wall clock)")
    with tempfile.TemporaryDirectory() as tmp:
        print("\n1. position check (clearance now + braking envelope + verdict), "
              "200 Hz path over 5 fixtures at 100 mm/s; target: median < 1 ms")
        print(f"{'logging':<12}{'status':<8}{'n':>7}{'median':>9}{'p90':>9}{'p99':>9}"
              f"{'cpu med':>9}{'cpu p90':>9}")
        for r in position_table(scene, path_positions(10.0), tmp):
            print(f"{r[0]:<12}{r[1]:<8}{r[2]:>7}{r[3]:>9.3f}{r[4]:>9.3f}{r[5]:>9.3f}"
                  f"{r[6]:>9.3f}{r[7]:>9.3f}")
        print("\n2. frame processing, 1280x1024, 5 markers + unknown-object diff, "
              "machine and probe masked, world update, JPEG to Rerun; target: median < 30 ms")
        print(f"{'mode':<18}{'n':>4}{'track':>9}{'total':>9}{'p90':>9}{'cpu med':>9}"
              f"{'30ms/total':>12}")
        for r in frame_table(scene, cal, ref, images, args.frames, tmp):
            print(f"{r[0]:<18}{r[1]:>4}{r[2]:>9.2f}{r[3]:>9.2f}{r[4]:>9.2f}{r[5]:>9.2f}"
                  f"{30.0 / r[3]:>12.2f}")
        print("\n3. simulated run: 30 fps frames + 200 Hz positions, pre-rendered frames, "
              "Rerun .rrd with JPEG frames")
        print(f"{'run':<24}{'positions':>10}{'frames':>7}{'drop':>6}{'load':>6}{'lag med':>9}"
              f"{'lag p99':>9}{'lag max':>9}{'wall s':>8}{'rrd MB':>8}")
        for label, st, load_, wall, size in run_table(scene, cal, ref, images, args.seconds,
                                                      tmp, args.live_seconds):
            s = st.summary()
            print(f"{label:<24}{st.positions:>10}{st.frames:>7}{st.dropped:>6}{load_:>6.2f}"
                  f"{s['lag_ms_median']:>9.2f}{s['lag_ms_p99']:>9.2f}{s['lag_ms_max']:>9.2f}"
                  f"{wall:>8.1f}{size:>8.1f}")
        print("(replay: one thread, events in time order, load = processing / simulated time,"
              " < 1 keeps up; 'wall' times each event by the clock (includes other processes"
              " on a shared machine), 'thread cpu' by this thread's CPU time (an idle core).  "
              "A position arriving during a frame waits for it.\n live: run_live in real time,"
              " camera read and tracked in a worker thread, lag by the clock; a frame more than "
              "0.1 s late is dropped (the newest is taken, as from a live camera); load = "
              "process CPU / wall.)")


if __name__ == "__main__":
    main()
