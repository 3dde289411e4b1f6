"""Workspace tracking: accuracy against simulator truth and per-frame processing time.

Run:  OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_tracking.py [--frames N] [--quick]

Camera: the seed paper's (1280x1024, 5.3 um pixels, 6 mm lens, mild distortion),
``cmmvision.sim.workspace.paper_workspace_camera``: 700 mm above the table, optical
axis tilted 25 degrees, 772 mm to the table centre.  Markers: 40 mm AprilTag 36h11.

Tables printed:
1. pose accuracy of marker-tracked objects (table-resting 3-DOF solve and free
   6-DOF), errors against the rendered truth, with the 0.5 mm / 0.2 deg target;
2. frame processing time (5 markers + unknown-object diff), one core: full-frame
   detection (every frame a fresh search) and tracking mode (ROIs predicted from
   the last poses), and tracking while the machine moves (its parts' mask
   recomputed every frame; the frames do not show the machine, so this times
   the mask, not the detection), median and 90th percentile, 30 ms target;
3. render time of one simulated frame (the simulator only; target ~1 s), and of
   the machine drawn over a static frame (``render_moving``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cmmvision.collision.scene import scene_from_dict  # noqa: E402
from cmmvision.frames import RigidTransform  # noqa: E402
from cmmvision.sim.workspace import (  # noqa: E402
    Body,
    MarkerDecal,
    WorkspaceRenderer,
    machine_bodies,
    paper_workspace_camera,
    scene_bodies,
)
from cmmvision.tracking.markers import (  # noqa: E402
    MarkerDetector,
    MarkerSpec,
    object_pose,
    pose_deviation,
    refine_corners,
)
from cmmvision.tracking.tracker import WorkspaceTracker  # noqa: E402

DICT = "DICT_APRILTAG_36h11"


def five_object_scene() -> dict:
    objs = []
    for i in range(5):
        x = 120.0 + 90.0 * i
        y = 200.0 + 60.0 * (i % 3)
        objs.append({"name": f"fixture-{i}", "box_mm": [90.0, 70.0, 20.0],
                     "translation_mm": [x, y, 10.0], "euler_xyz_deg": [0.0, 0.0, 20.0 * i],
                     "marker": {"dictionary": DICT, "id": 10 + i, "size_mm": 40.0,
                                "translation_mm": [0.0, 0.0, 10.0],
                                "euler_xyz_deg": [0.0, 0.0, 0.0], "rests_on_table": True}})
    bridge = Path(__file__).resolve().parents[1] / "models" / "cmm" / "bridge.toml"
    return {"units": "mm", "machine": {"file": str(bridge)}, "object": objs}


def render(renderer, scene, poses, seed, extra=()):
    bodies, markers = scene_bodies(scene, poses)
    return renderer.render([*bodies, *extra], markers, rng=np.random.default_rng(seed)).image


def accuracy(renderer, cam, cmm2camera, frames: int) -> list[list]:
    rng = np.random.default_rng(2024)
    det = MarkerDetector([DICT])
    rows = []
    for mode in ("table 3-DOF", "free 6-DOF"):
        errs = []
        for _ in range(frames):
            truths: list[RigidTransform] = []
            decals = []
            while len(truths) < 5:
                i = len(truths)
                if mode == "table 3-DOF":
                    t = RigidTransform.from_euler_xyz_deg(
                        (0, 0, rng.uniform(-180, 180)),
                        (rng.uniform(40, 560), rng.uniform(80, 520), 0.0))
                else:
                    t = RigidTransform.from_euler_xyz_deg(
                        (rng.uniform(-15, 15), rng.uniform(-15, 15), rng.uniform(-180, 180)),
                        (rng.uniform(40, 560), rng.uniform(80, 520), rng.uniform(0, 100)))
                # markers (with their quiet zones) must not overlap
                if any(np.linalg.norm(t.translation[:2] - u.translation[:2]) < 90.0
                       for u in truths):
                    continue
                truths.append(t)
                decals.append(MarkerDecal(DICT, 20 + i, 40.0, t))
            img = renderer.render([], decals, rng=rng).image
            for d in det.detect(img):
                k = d.marker_id - 20
                spec = MarkerSpec(DICT, d.marker_id, 40.0, rests_on_table=mode.startswith("t"))
                nominal = RigidTransform(np.eye(3), np.zeros(3))
                est = object_pose(refine_corners(img, d, cam), spec, cam, cmm2camera, nominal)
                errs.append(pose_deviation(est.object2cmm, truths[k]))
        e = np.array(errs)
        rows.append([mode, f"{len(e)}/{5 * frames}", float(np.mean(e[:, 0])),
                     float(np.percentile(e[:, 0], 95)), float(np.max(e[:, 0])),
                     float(np.mean(e[:, 1])), float(np.percentile(e[:, 1], 95)),
                     float(np.max(e[:, 1]))])
    return rows


def timing(renderer, cam, cmm2camera, frames: int) -> tuple[list[list], float]:
    scene = scene_from_dict(five_object_scene(), file=Path("bench_scene.toml"))
    ref = renderer.render([], [], rng=np.random.default_rng(1)).image
    t0 = time.perf_counter()
    imgs = [render(renderer, scene, {}, seed=s) for s in range(3)]
    render_s = (time.perf_counter() - t0) / 3
    # the machine moving over the static frame (a live simulated camera)
    static = [Body(o.name, o.mesh, o.pose, albedo=0.35) for o in scene.objects]
    base = renderer.render(static, [])
    t0 = time.perf_counter()
    for k in range(3):
        renderer.render_moving(base, machine_bodies(scene.machine, (450.0, 250.0 + 20 * k, 200.0)))
    moving_s = (time.perf_counter() - t0) / 3
    rows = []
    for mode in ("full frame", "tracking (ROIs)", "+ machine moving"):
        tracker = WorkspaceTracker(scene, (cam, cmm2camera), reference_image=ref)
        pivot0 = np.array([600.0, 700.0, 500.0])  # the ram and head in view
        tracker.process(imgs[0], machine_pivot_mm=pivot0)  # warm-up: known-world masks
        total, cpu, markers, unknown = [], [], [], []
        for k in range(frames):
            if mode == "full frame":
                tracker._all_found_last = False  # force a full-frame search every frame
            t = time.perf_counter()
            c = time.process_time()
            pivot = pivot0 + ([0.0, -2.0 * k, 0.0] if mode.startswith("+") else 0.0)
            rep = tracker.process(imgs[k % len(imgs)], machine_pivot_mm=pivot)
            cpu.append(1e3 * (time.process_time() - c))
            total.append(1e3 * (time.perf_counter() - t))
            markers.append(rep.timings_ms["markers"])
            unknown.append(rep.timings_ms["unknown"])
            assert all(o.detected for o in rep.objects)
        q = statistics.quantiles(total, n=10)
        rows.append([mode, frames, statistics.median(markers), statistics.median(unknown),
                     statistics.median(total), q[-1], statistics.median(cpu),
                     30.0 / statistics.median(total)])
    return rows, (render_s, moving_s)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=60, help="timed frames per mode")
    ap.add_argument("--accuracy-frames", type=int, default=8, help="rendered frames per mode")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    cam, cmm2camera = paper_workspace_camera()
    renderer = WorkspaceRenderer(cam, cmm2camera)
    print("pose accuracy vs truth (5 markers of 40 mm per frame, random poses on the table)")
    print(f"{'mode':<14}{'found':>7}{'mean mm':>9}{'p95 mm':>9}{'max mm':>9}{'mean deg':>10}"
          f"{'p95 deg':>9}{'max deg':>9}   target: 0.5 mm, 0.2 deg")
    for r in accuracy(renderer, cam, cmm2camera, args.accuracy_frames):
        print(f"{r[0]:<14}{r[1]:>7}{r[2]:>9.3f}{r[3]:>9.3f}{r[4]:>9.3f}{r[5]:>10.3f}"
              f"{r[6]:>9.3f}{r[7]:>9.3f}")
    rows, (render_s, moving_s) = timing(renderer, cam, cmm2camera, args.frames)
    print()
    load = os.getloadavg()[0]
    print("frame processing, 1280x1024, 5 markers + unknown-object diff, one core (ms); "
          f"load average {load:.1f} on {os.cpu_count()} cores")
    print(f"{'mode':<18}{'n':>4}{'markers':>9}{'unknown':>9}{'median':>9}{'p90':>9}"
          f"{'cpu med':>9}{'30ms/median':>13}")
    for r in rows:
        print(f"{r[0]:<18}{r[1]:>4}{r[2]:>9.2f}{r[3]:>9.2f}{r[4]:>9.2f}{r[5]:>9.2f}"
              f"{r[6]:>9.2f}{r[7]:>13.2f}")
    print("(median/p90: wall clock; cpu med: this process's CPU time, less sensitive to "
          "other processes on a shared machine; target: median < 30 ms)")
    print()
    print(f"simulator render, 1280x1024, 5 objects + 5 markers: {render_s:.3f} s per frame "
          f"(target ~1 s); the machine moving over it (render_moving): {moving_s:.3f} s")


if __name__ == "__main__":
    main()
