"""Unknown obstacles: their cost per frame, and how they hold the truth.

Run:  OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_obstacles.py [--frames N]

The five-fixture scene of ``bench_tracking.py`` (5 markers, the bridge machine),
the paper's camera, the probe (default ``ProbeSpec``) standing or moving in
view with the machine's head and ram.  Cases:

* ``none``: no unknown object (the known-world mask and the diff only);
* ``box on table``: a 60 x 50 x 80 mm box away from the machine;
* ``box behind probe``: a 60 mm cube whose near top edge the probe hides (the
  head and ram hide more of the table behind it), the probe standing;
* ``probe moving``: the same, with the machine 1 mm further each frame (six
  rendered positions in turn), so the masks, the probe's grown shapes and the
  volume are all computed again every frame.

With ``--multi``: the several-camera tables (``cmmvision.sim.workspace.camera_rig``,
``cmmvision.tracking.multiview``): per case and for 1, 2 and 3 cameras the object's
volume, that of its exact visual hull (``cmmvision.sim.hull``) and of the carved
obstacle, and the share of the object inside; then the 3-camera frame time.

Tables printed:

1. per frame, one core (``cv2.setNumThreads(1)``, ``OMP_NUM_THREADS=1``):
   markers, unknown (known-world mask, diff, regions, volumes), total, as wall
   clock medians and p90, and the process's CPU time (less sensitive to other
   processes on a shared machine); the target is a 30 ms median frame;
2. against the truth (``cmmvision.sim.workspace`` renders): the share of a 6 x 6 x 6
   grid over the box inside the obstacle, the obstacle's volume over the ideal
   one (the rays that meet the box from the top cut to the table), and the least
   distance from the probe's surface to the obstacle (``gap_mm`` 1 mm is kept);
3. the world update when an obstacle is added: ``World.add_obstacle`` (watertight
   check) and the engine's first clearance query after it (fcl BVH build).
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
import trimesh  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_tracking import five_object_scene, render  # noqa: E402

from cmmvision.collision.engine import Engine  # noqa: E402
from cmmvision.collision.probe import ProbeSpec  # noqa: E402
from cmmvision.collision.scene import scene_from_dict  # noqa: E402
from cmmvision.collision.world import World  # noqa: E402
from cmmvision.frames import RigidTransform  # noqa: E402
from cmmvision.sim.workspace import (  # noqa: E402
    Body,
    WorkspaceRenderer,
    machine_bodies,
    paper_workspace_camera,
)
from cmmvision.testing.obstacle_scenes import (  # noqa: E402
    box_mesh,
    box_points,
    ideal_volume_mm3,
    probe_bodies,
    probe_meshes_cmm,
)
from cmmvision.tracking.tracker import WorkspaceTracker, apply_report  # noqa: E402

CUBE = ((60.0, 60.0, 60.0), RigidTransform(np.eye(3), [620.0, 190.0, 0.0]))
TABLE_BOX = ((60.0, 50.0, 80.0),
             RigidTransform.from_euler_xyz_deg((0, 0, 30), (450.0, 430.0, 0.0)))
TIP = np.array([565.0, 119.0, 110.0])  # hides the cube's near top edge


def _distance_to(region, points) -> float:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(region.hull_vertices_mm.astype(np.float32)),
                        o3d.core.Tensor(region.faces.astype(np.uint32)))
    return float(scene.compute_signed_distance(
        o3d.core.Tensor(np.asarray(points, dtype=np.float32))).numpy().min())


def cases(renderer, scene, probe):
    """(name, [(frame, tip)], box or None) per case."""
    def frame(tip, box, seed):
        pivot = probe.pivot_mm(tip)
        extra = [*machine_bodies(scene.machine, pivot), *probe_bodies(tip, probe)]
        if box is not None:
            extra.append(Body("box", box_mesh(box[0]), box[1]))
        return render(renderer, scene, {}, seed, extra=extra)

    out = [("none", [(frame(TIP, None, 1), TIP)], None),
           ("box on table", [(frame(TIP, TABLE_BOX, 2), TIP)], TABLE_BOX),
           ("box behind probe", [(frame(TIP, CUBE, 3), TIP)], CUBE)]
    moving = [TIP + [0.0, -1.0 * k, 0.0] for k in range(6)]
    out.append(("probe moving", [(frame(t, CUBE, 4 + k), t) for k, t in enumerate(moving)],
                CUBE))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=40, help="timed frames per case")
    ap.add_argument("--multi", action="store_true",
                    help="the several-camera tables instead (volumes against the exact "
                         "visual hull for 1, 2, 3 cameras; the 3-camera frame time)")
    args = ap.parse_args()
    if args.multi:
        multiview(args.frames)
        return
    cv2.setNumThreads(1)
    cam, cmm2camera = paper_workspace_camera()
    renderer = WorkspaceRenderer(cam, cmm2camera)
    scene = scene_from_dict(five_object_scene(), file=Path("bench_scene.toml"))
    probe = ProbeSpec()
    ref = renderer.render([], [], rng=np.random.default_rng(1)).image
    t0 = time.perf_counter()
    all_cases = cases(renderer, scene, probe)
    render_s = time.perf_counter() - t0
    timing_rows, truth_rows, world_rows = [], [], []
    for name, frames, box in all_cases:
        tracker = WorkspaceTracker(scene, (cam, cmm2camera), reference_image=ref)
        # learn the fixtures' look from a frame without the box, then warm up
        tip0 = frames[0][1]
        empty_cell = render(renderer, scene, {}, 0, extra=[
            *machine_bodies(scene.machine, probe.pivot_mm(tip0)), *probe_bodies(tip0, probe)])
        tracker.process(empty_cell, machine_pivot_mm=probe.pivot_mm(tip0),
                        extra_meshes_cmm=probe_meshes_cmm(tip0, probe))
        wall, cpu, markers, unknown = [], [], [], []
        report = None
        for k in range(args.frames):
            img, tip = frames[k % len(frames)]
            t = time.perf_counter()
            c = time.process_time()
            report = tracker.process(img, machine_pivot_mm=probe.pivot_mm(tip),
                                     extra_meshes_cmm=probe_meshes_cmm(tip, probe))
            cpu.append(1e3 * (time.process_time() - c))
            wall.append(1e3 * (time.perf_counter() - t))
            markers.append(report.timings_ms["markers"])
            unknown.append(report.timings_ms["unknown"])
            assert all(o.detected for o in report.objects), name
        q = statistics.quantiles(wall, n=10)
        timing_rows.append([name, args.frames, statistics.median(markers),
                            statistics.median(unknown), statistics.median(wall), q[-1],
                            statistics.median(cpu)])
        assert report is not None
        if box is None:
            assert report.seen_unknown == (), "an unknown region on the empty cell"
            continue
        size, pose = box
        (region,) = report.seen_unknown
        pts = box_points(size, pose)
        ideal = ideal_volume_mm3(cam, cmm2camera, box_mesh(size).apply_transform(
            pose.as_matrix()))
        tip = frames[(args.frames - 1) % len(frames)][1]
        probe_pts = np.vstack([trimesh.sample.sample_surface(m, 400, seed=1)[0]
                               for m in probe_meshes_cmm(tip, probe)])
        truth_rows.append([name, float(region.contains(pts).mean()), region.volume_mm3 / ideal,
                           _distance_to(region, probe_pts), len(region.faces)])
        world = World.from_scene(scene)
        engine = Engine(world)
        engine.clearance(tip)
        c = time.process_time()
        apply_report(report, world)
        add_ms = 1e3 * (time.process_time() - c)
        c = time.process_time()
        engine.clearance(tip)
        first_ms = 1e3 * (time.process_time() - c)
        c = time.process_time()
        for _ in range(20):
            engine.clearance(tip)
        again_ms = 1e3 * (time.process_time() - c) / 20
        world_rows.append([name, add_ms, first_ms, again_ms])

    load = os.getloadavg()[0]
    print("frame processing with unknown obstacles, 1280x1024, 5 markers, machine and probe "
          f"in view, one core (ms); load average {load:.1f} on {os.cpu_count()} cores")
    print(f"{'case':<18}{'n':>4}{'markers':>9}{'unknown':>9}{'median':>9}{'p90':>9}"
          f"{'cpu med':>9}")
    for r in timing_rows:
        print(f"{r[0]:<18}{r[1]:>4}{r[2]:>9.2f}{r[3]:>9.2f}{r[4]:>9.2f}{r[5]:>9.2f}"
              f"{r[6]:>9.2f}")
    print("(median/p90: wall clock; cpu med: this process's CPU time; target: median < 30 ms)")
    print()
    print("obstacles against the truth")
    print(f"{'case':<18}{'box inside':>11}{'vol/ideal':>11}{'probe gap mm':>14}{'faces':>8}")
    for r in truth_rows:
        print(f"{r[0]:<18}{r[1]:>11.3f}{r[2]:>11.2f}{r[3]:>14.2f}{r[4]:>8d}")
    print("(box inside: share of a 6x6x6 grid over the box; vol/ideal: over the rays that "
          "meet the box, top cut to table; probe gap: least distance, probe surface to "
          "obstacle)")
    print()
    print("world update when the obstacle is added (CPU ms)")
    print(f"{'case':<18}{'add':>8}{'1st clearance':>15}{'clearance':>11}")
    for r in world_rows:
        print(f"{r[0]:<18}{r[1]:>8.2f}{r[2]:>15.2f}{r[3]:>11.3f}")
    print(f"(rendering the {sum(len(c[1]) for c in all_cases)} frames took {render_s:.1f} s)")


# ------------------------------------------------------------------ several cameras
MULTI_CASES = (
    ("box on table", (60.0, 50.0, 80.0),
     RigidTransform.from_euler_xyz_deg((0, 0, 30), (450.0, 430.0, 0.0)), None),
    ("cube under probe", (60.0, 60.0, 60.0), RigidTransform(np.eye(3), [330.0, 440.0, 0.0]),
     np.array([306.0, 416.0, 66.0])),
    ("tall post", (30.0, 30.0, 160.0),
     RigidTransform.from_euler_xyz_deg((0, 0, 10), (200.0, 420.0, 0.0)), None),
)


def multiview(frames_timed: int) -> None:
    """Unknown volumes from 1, 2 and 3 cameras against the exact visual hull, and the
    3-camera frame time (``--multi``)."""
    from cmmvision.sim.hull import exact_visual_hull
    from cmmvision.sim.workspace import camera_rig, render_views, scene_bodies
    from cmmvision.tracking.multiview import MultiCameraTracker

    data = five_object_scene()
    data.pop("machine")  # the rig's cameras see the table from the sides: no bridge
    scene = scene_from_dict(data, file=Path("bench_scene.toml"))
    rig = camera_rig(3)
    rends = {n: WorkspaceRenderer(c, p) for n, (c, p) in rig.items()}
    bodies, markers = scene_bodies(scene)
    t0 = time.perf_counter()
    refs = render_views(rends, bodies, markers, seed=1)
    rendered = {}
    for k, (name, size, pose, tip) in enumerate(MULTI_CASES):
        extra = [Body("unknown", box_mesh(size), pose)]
        if tip is not None:
            extra += probe_bodies(tip)
        rendered[name] = render_views(rends, [*bodies, *extra], markers, seed=10 + k)
    render_s = time.perf_counter() - t0
    known = [o.name for o in scene.objects]
    rows, timing = [], []
    for name, size, pose, tip in MULTI_CASES:
        target = box_mesh(size)
        target.apply_transform(pose.as_matrix())
        probe = probe_meshes_cmm(tip) if tip is not None else []
        pts = np.vstack([box_points(size, pose, n=8), target.sample(2000, seed=3)])
        for names in (("front",), ("front", "right"), ("front", "right", "back")):
            tracker = MultiCameraTracker(scene, {n: rig[n] for n in names},
                                         {n: refs[n].image for n in names})
            imgs = {n: rendered[name][n].image for n in names}
            # the fixtures' look learned from the empty cell, as a live tracker would
            tracker.process({n: refs[n].image for n in names})
            report = tracker.process(imgs, extra_meshes_cmm=probe)
            hits = [u for u in report.seen_unknown if u.contains(pts).any()]
            inside = np.zeros(len(pts), dtype=bool)
            for u in hits:
                inside |= u.contains(pts)
            vol = sum(u.volume_mm3 for u in hits)
            lo = np.min([u.aabb_mm[0] for u in hits] + [target.bounds[0]], axis=0) - 6.0
            hi = np.max([u.aabb_mm[1] for u in hits] + [target.bounds[1]], axis=0) + 6.0
            floor = exact_visual_hull(
                {n: rends[n] for n in names}, {n: rendered[name][n] for n in names}, target,
                known, roi_mm=np.vstack([lo, hi]), step_mm=1.0 if len(names) > 1 else 2.0,
                known_solids=tracker._known_solids(), moving=probe)
            rows.append([name, len(names), target.volume, floor.volume_mm3, vol,
                         vol / floor.volume_mm3, float(inside.mean()), len(report.seen_unknown)])
            if len(names) == 3:
                wall, cpu, mk, un = [], [], [], []
                for _ in range(frames_timed):
                    tracker.reset()
                    tracker.process({n: refs[n].image for n in names})
                    t = time.perf_counter()
                    c = time.process_time()
                    r = tracker.process(imgs, extra_meshes_cmm=probe)
                    cpu.append(1e3 * (time.process_time() - c))
                    wall.append(1e3 * (time.perf_counter() - t))
                    mk.append(r.timings_ms["markers"])
                    un.append(r.timings_ms["unknown"])
                timing.append([name, frames_timed, statistics.median(mk),
                               statistics.median(un), statistics.median(wall),
                               statistics.median(cpu)])
            tracker.close()
    load = os.getloadavg()[0]
    print("unknown volumes from several cameras (camera_rig: front, right, back; "
          "1280x1024 each; 5 marker-tracked fixtures), mm^3")
    print(f"{'case':<18}{'cams':>5}{'object':>10}{'exact hull':>12}{'carved':>10}"
          f"{'carved/hull':>12}{'hull/obj':>9}{'inside':>8}{'regions':>8}")
    for r in rows:
        print(f"{r[0]:<18}{r[1]:>5}{r[2]:>10.0f}{r[3]:>12.0f}{r[4]:>10.0f}{r[5]:>12.3f}"
              f"{r[3] / r[2]:>9.2f}{r[6]:>8.3f}{r[7]:>8d}")
    print("(exact hull: what no camera can rule out from the simulator's exact per-pixel "
          "silhouettes, 1 mm grid, 2 mm with one camera; inside: share of an 8x8x8 grid and "
          "2000 surface points of the object inside its obstacles; target carved/hull <= 1.2, "
          "inside 1.000)")
    print()
    print(f"3-camera frame (5 markers + carving, after one empty-cell frame: a marker whose "
          f"corners stood still keeps its measurement, as live), "
          f"ms; load average {load:.1f} on {os.cpu_count()} cores")
    print(f"{'case':<18}{'n':>4}{'markers':>9}{'unknown':>9}{'median':>9}{'cpu med':>9}")
    for r in timing:
        print(f"{r[0]:<18}{r[1]:>4}{r[2]:>9.1f}{r[3]:>9.1f}{r[4]:>9.1f}{r[5]:>9.1f}")
    print(f"(target: 50 ms on 2 cores; rendering took {render_s:.1f} s)")


if __name__ == "__main__":
    main()
