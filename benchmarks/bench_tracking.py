"""Workspace tracking: accuracy against simulator truth and per-frame processing time.

Run:  OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_tracking.py [--frames N]
      [--accuracy-frames N] [--seeds N] [--cov-sets N]

Camera: the seed paper's (1280x1024, 5.3 um pixels, 6 mm lens, mild distortion),
``cmmvision.sim.workspace.paper_workspace_camera``: 700 mm above the table, optical
axis tilted 25 degrees, 772 mm to the table centre.  Markers: 40 mm AprilTag 36h11.

Tables printed:
1. pose accuracy of marker-tracked objects (table-resting 3-DOF solve and free
   6-DOF, the latter also on noise-free frames, the systematic part, and on
   frames anti-aliased with 8 x 8 rays per edge pixel instead of 4 x 4), errors
   against the rendered truth, with the 0.5 mm / 0.2 deg target, and the CPU
   cost per marker of the pattern-edge measurement and of the pose fit;
   then the pose covariance the fit reports against the scatter of free
   markers over several noise seeds (along and across the viewing ray);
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
    refine_many,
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


def random_truths(rng: np.random.Generator, mode: str, n: int = 5) -> list[RigidTransform]:
    """``n`` random marker poses that do not overlap (markers with their quiet zones).

    ``table``: flat on the table, any yaw.  ``free``: tilted up to 15 degrees about x
    and y, any yaw, 0-100 mm high; lifted where needed so that the whole sticker
    (the square and its quiet zone, 30 mm from the centre) clears the table by 1 mm
    (a marker tilted at z = 0 would be half inside the table, whose plane hides
    it: a cut quiet zone is an occlusion, not a pose error).
    """
    truths: list[RigidTransform] = []
    quiet = np.array([[x, y, 0.0] for x in (-30.0, 30.0) for y in (-30.0, 30.0)])
    while len(truths) < n:
        if mode == "table":
            t = RigidTransform.from_euler_xyz_deg(
                (0, 0, rng.uniform(-180, 180)),
                (rng.uniform(40, 560), rng.uniform(80, 520), 0.0))
        else:
            t = RigidTransform.from_euler_xyz_deg(
                (rng.uniform(-15, 15), rng.uniform(-15, 15), rng.uniform(-180, 180)),
                (rng.uniform(40, 560), rng.uniform(80, 520), rng.uniform(0, 100)))
            low = float(t.apply(quiet)[:, 2].min())
            if low < 1.0:
                t = RigidTransform(t.rotation, t.translation + (0.0, 0.0, 1.0 - low))
        if any(np.linalg.norm(t.translation[:2] - u.translation[:2]) < 90.0 for u in truths):
            continue
        truths.append(t)
    return truths


def _estimates(renderer, cam, cmm2camera, truths, mode, noise, seed):
    """Render the markers, track them; (estimate, truth) per found marker, and CPU ms."""
    det = MarkerDetector([DICT])
    decals = [MarkerDecal(DICT, 20 + i, 40.0, t) for i, t in enumerate(truths)]
    img = renderer.render([], decals, noise_sigma=noise, rng=np.random.default_rng(seed)).image
    out, cpu = [], []
    found = det.detect(img)
    c0 = time.process_time()
    refined = refine_many(img, found, cam)
    refine_ms = 1e3 * (time.process_time() - c0) / max(len(found), 1)
    for d in refined:
        spec = MarkerSpec(DICT, d.marker_id, 40.0, rests_on_table=mode == "table")
        c0 = time.process_time()
        est = object_pose(d, spec, cam, cmm2camera, RigidTransform.identity())
        cpu.append(1e3 * (time.process_time() - c0))
        out.append((d.marker_id - 20, est, truths[d.marker_id - 20]))
    return out, refine_ms, cpu


def _row(name: str, errs: list, found: int, total: int) -> list:
    e = np.array(errs)
    return [name, f"{found}/{total}", float(np.mean(e[:, 0])), float(np.percentile(e[:, 0], 95)),
            float(np.max(e[:, 0])), float(np.mean(e[:, 1])), float(np.percentile(e[:, 1], 95)),
            float(np.max(e[:, 1]))]


def accuracy(renderer, fine, cam, cmm2camera, frames: int) -> tuple[list[list], dict]:
    """Errors against the truth: table 3-DOF, free 6-DOF (also without noise, and rendered
    with 8 x 8 instead of 4 x 4 rays per edge pixel: ``fine``)."""
    rng = np.random.default_rng(2024)
    rows = []
    cost: dict[str, list[float]] = {"refine": [], "pose3": [], "pose6": []}
    for mode in ("table", "free"):
        sets = [random_truths(rng, mode) for _ in range(frames)]
        cases = ([(renderer, 1.0, "")] if mode == "table" else
                 [(renderer, 1.0, ""), (renderer, 0.0, ", no noise"),
                  (fine, 1.0, ", 8x8 aa"), (fine, 0.0, ", 8x8 aa, no noise")])
        for ren, noise, label in cases:
            errs = []
            for k, truths in enumerate(sets):
                got, refine_ms, cpu = _estimates(ren, cam, cmm2camera, truths, mode, noise,
                                                 seed=100 + k)
                errs += [pose_deviation(est.object2cmm, t) for _, est, t in got]
                if noise > 0 and ren is renderer:
                    cost["refine"].append(refine_ms)
                    cost["pose3" if mode == "table" else "pose6"] += cpu
            name = ("table 3-DOF" if mode == "table" else "free 6-DOF") + label
            rows.append(_row(name, errs, len(errs), 5 * frames))
    return rows, {k: statistics.median(v) for k, v in cost.items()}


def covariance_check(renderer, cam, cmm2camera, sets: int, seeds: int) -> list[list]:
    """The pose covariance against the scatter over noise seeds (free 6-DOF).

    Per marker: the position along the viewing ray and across it, over ``seeds``
    renders with different noise; the observed standard deviation against the
    predicted one (``PoseEstimate.covariance``, mean over the seeds); and the
    error of the mean against the truth (what noise cannot explain: the bias).
    """
    rng = np.random.default_rng(77)
    cam_pos = cmm2camera.inverse().translation
    per: dict[tuple[int, int], list] = {}
    for s in range(sets):
        truths = random_truths(rng, "free")
        for k in range(seeds):
            got, _, _ = _estimates(renderer, cam, cmm2camera, truths, "free", 1.0, 1000 + k)
            for i, est, t in got:
                per.setdefault((s, i), []).append((est, t))
    rows = []
    for obs in per.values():
        t = obs[0][1]
        ray = t.translation - cam_pos
        ray /= np.linalg.norm(ray)
        p = np.array([e.object2cmm.translation for e, _ in obs])
        along = (p - t.translation) @ ray
        across = np.linalg.norm((p - t.translation) - along[:, None] * ray, axis=1)
        pred_along = np.mean([np.sqrt(ray @ e.covariance[:3, :3] @ ray) for e, _ in obs])
        cov_t = np.mean([e.covariance[:3, :3] for e, _ in obs], axis=0)
        proj = np.eye(3) - np.outer(ray, ray)
        pred_across = float(np.sqrt(np.trace(proj @ cov_t @ proj)))
        obs_across = float(np.sqrt(np.mean(np.sum(((p - p.mean(axis=0)) @ proj) ** 2, axis=1))))
        rows.append([float(np.std(along, ddof=1)), float(pred_along), obs_across, pred_across,
                     float(np.mean(along)), float(np.mean(across)),
                     float(np.mean([e.sigma_px for e, _ in obs])),
                     float(np.sqrt(np.mean(along**2)) / pred_along)])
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
    ap.add_argument("--seeds", type=int, default=5,
                    help="noise seeds per pose set of the covariance check (1: skip it)")
    ap.add_argument("--cov-sets", type=int, default=4,
                    help="pose sets (5 free markers each) of the covariance check")
    ap.add_argument("--multi", action="store_true",
                    help="only the several-camera table: free markers from 1, 2, 3 cameras")
    args = ap.parse_args()
    if args.multi:
        multiview(args.accuracy_frames)
        return
    cv2.setNumThreads(1)
    cam, cmm2camera = paper_workspace_camera()
    renderer = WorkspaceRenderer(cam, cmm2camera)
    print("pose accuracy vs truth (5 markers of 40 mm per frame, random poses; noise "
          "sigma 1 grey level unless said)")
    print(f"{'mode':<30}{'found':>7}{'mean mm':>9}{'p95 mm':>9}{'max mm':>9}{'mean deg':>10}"
          f"{'p95 deg':>9}{'max deg':>9}   target: 0.5 mm, 0.2 deg")
    fine = WorkspaceRenderer(cam, cmm2camera, supersample=8)
    rows, cost = accuracy(renderer, fine, cam, cmm2camera, args.accuracy_frames)
    for r in rows:
        print(f"{r[0]:<30}{r[1]:>7}{r[2]:>9.3f}{r[3]:>9.3f}{r[4]:>9.3f}{r[5]:>10.3f}"
              f"{r[6]:>9.3f}{r[7]:>9.3f}")
    print(f"CPU per marker (median): pattern edges {cost['refine']:.2f} ms (2 passes), "
          f"pose fit {cost['pose6']:.2f} ms (6 DOF), {cost['pose3']:.2f} ms (3 DOF)")
    if args.seeds > 1:
        cov = np.array(covariance_check(renderer, cam, cmm2camera, args.cov_sets, args.seeds))
        print()
        print(f"pose covariance vs scatter over {args.seeds} noise seeds, free 6-DOF, "
              f"{len(cov)} markers (mm; along / across the viewing ray)")
        print(f"{'':<26}{'median':>9}{'max':>9}")
        for name, col in (("observed std along", 0), ("predicted std along", 1),
                          ("observed rms across", 2), ("predicted rms across", 3)):
            print(f"{name:<26}{np.median(cov[:, col]):>9.4f}{np.max(cov[:, col]):>9.4f}")
        ratio = cov[:, 0] / cov[:, 1]
        print(f"{'observed/predicted along':<26}{np.median(ratio):>9.2f}{np.max(ratio):>9.2f}")
        print(f"{'|bias| along (mean err)':<26}{np.median(np.abs(cov[:, 4])):>9.4f}"
              f"{np.max(np.abs(cov[:, 4])):>9.4f}")
        print(f"{'rms error along/predicted':<26}{np.median(cov[:, 7]):>9.2f}"
              f"{np.max(cov[:, 7]):>9.2f}")
        print(f"{'edge sigma px (fit)':<26}{np.median(cov[:, 6]):>9.4f}{np.max(cov[:, 6]):>9.4f}")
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



def multiview(n_frames: int) -> None:
    """Free (6-DOF) markers seen by 1, 2 and 3 cameras of ``camera_rig``: the joint pose
    (``cmmvision.tracking.joint``) against the rendered truth."""
    from cmmvision.sim.workspace import camera_rig, render_views
    from cmmvision.tracking.joint import MarkerView, joint_object_pose

    rig = camera_rig(3)
    rends = {n: WorkspaceRenderer(c, p) for n, (c, p) in rig.items()}
    det = MarkerDetector([DICT])
    ident = RigidTransform.identity()
    errs: dict[int, list[tuple[float, float]]] = {1: [], 2: [], 3: []}
    cpu: dict[int, list[float]] = {1: [], 2: [], 3: []}
    for k in range(n_frames):
        rng = np.random.default_rng(100 + k)
        truths = random_truths(rng, "free")
        decals = [MarkerDecal(DICT, 20 + i, 40.0, t) for i, t in enumerate(truths)]
        frames = render_views(rends, [], decals, seed=200 + k)
        views: dict[int, dict[str, MarkerView]] = {}
        for name, fr in frames.items():
            cam = rends[name].camera
            for d in refine_many(fr.image, det.detect(fr.image), cam):
                views.setdefault(d.marker_id, {})[name] = MarkerView(
                    d, cam, rends[name].cmm2camera)
        for i, truth in enumerate(truths):
            seen = views.get(20 + i, {})
            spec = MarkerSpec(DICT, 20 + i, 40.0)
            for n, names in ((1, ("front",)), (2, ("front", "right")),
                             (3, ("front", "right", "back"))):
                use = [seen[c] for c in names if c in seen]
                if len(use) < n:
                    continue
                c0 = time.process_time()
                est = joint_object_pose(use, spec, ident)
                cpu[n].append(1e3 * (time.process_time() - c0))
                errs[n].append(pose_deviation(est.object2cmm, truth))
    print("free markers (40 mm, tilted up to 15 deg, 0-100 mm high) from several cameras "
          "(camera_rig: front, right, back), pose error vs truth")
    print(f"{'cameras':<9}{'n':>4}{'mean mm':>9}{'max mm':>9}{'mean deg':>10}{'max deg':>9}"
          f"{'fit ms':>8}")
    for n in (1, 2, 3):
        e = np.array(errs[n]) if errs[n] else np.zeros((0, 2))
        if not len(e):
            continue
        print(f"{n:<9}{len(e):>4}{e[:, 0].mean():>9.4f}{e[:, 0].max():>9.4f}"
              f"{e[:, 1].mean():>10.4f}{e[:, 1].max():>9.4f}{statistics.median(cpu[n]):>8.2f}")
    print("(target with two or more cameras: 0.1 mm / 0.05 deg; 1: the front camera alone, "
          "the one-camera fit; fit ms: the pose fit's CPU time, edges measured before)")


if __name__ == "__main__":
    main()
