"""Uncertainty margins from the calibration presets, against the simulator's true error.

Run:  .venv/bin/python benchmarks/bench_margins.py [--quick] [--presets a,b] [--k 3]

For each preset and session size (the preset's geometry; ``2 x 6`` and ``1 x 6``
images by default, far fewer than the presets' own 100, so that a run takes
minutes), a session is simulated (``cmmvision.sim.sessions.simulate_session``),
calibrated with the default method, written and read back as ``calibration.json``
(the margin comes from the file's ``covariance``).  A 100 mm cube is placed at
the centre of the session's sphere positions, and its margin is computed the way
the monitor does (:mod:`cmmvision.collision.uncertainty`), from the calibration
alone (no marker noise):

- ``free``: a free object (or an unknown obstacle): it moves with the camera
  frame;
- ``table``: a table-resting fixture whose 40 mm marker lies on its top: it
  slides along the marker corners' viewing rays.

Against the truth: ``true err`` is the largest displacement of the cube's
corners between where the estimated and the true calibration put a point the
camera saw (the free object's real error), and ``err/sigma`` its ratio to the
free one-sigma figure (should lie well below k).  Columns: images used, the
reprojection RMS (px), the largest standard deviation of the three angles (urad)
and of the three translations (mm), sigma and margin (k sigma) of each kind, mm.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from cmmvision.calibration.pipeline import calibrate_session
from cmmvision.calibration.result import load_calibration, write_calibration
from cmmvision.calibration.session import load_session, load_truth
from cmmvision.collision.uncertainty import (
    camera_points_sigma_mm,
    pose_sigma_mm,
    tracked_covariance,
)
from cmmvision.frames import RigidTransform
from cmmvision.sim.sessions import simulate_session

PRESETS = ("paper", "wide", "noisy", "blur", "defocus")
SIZES = ((2, 6), (1, 6))
CUBE = np.array([[x, y, z] for x in (-50.0, 50.0) for y in (-50.0, 50.0)
                 for z in (-50.0, 50.0)])
MARKER = np.array([[-20.0, -20.0, 50.0], [20.0, -20.0, 50.0], [20.0, 20.0, 50.0],
                   [-20.0, 20.0, 50.0]])


def one(preset: str, groups: int, positions: int, k: float, folder: Path) -> dict[str, Any]:
    sess = folder / f"{preset}_{groups}x{positions}"
    simulate_session(preset, sess, groups=groups, positions=positions)
    cal, _ = calibrate_session(load_session(sess))
    if not cal:
        return {"preset": preset, "size": f"{groups}x{positions}", "failed": str(cal.reason)}
    path = write_calibration(cal, folder / f"{sess.name}.json")
    cal = load_calibration(path)
    assert cal.covariance is not None
    truth = load_truth(sess)
    cmm = np.array([o.cmm_mm for o in cal.usable if o.cmm_mm is not None])
    centre = cmm.mean(axis=0)
    obj = RigidTransform(np.eye(3), centre)
    pts = obj.apply(CUBE)
    free = camera_points_sigma_mm(cal.cmm2camera, cal.covariance, pts)
    cov = tracked_covariance(obj, np.zeros((6, 6)), cal.cmm2camera, cal.covariance,
                             rests_on_table=True, marker_points_mm=obj.apply(MARKER))
    table = pose_sigma_mm(obj, cov, CUBE)
    seen = truth.cmm2camera.apply(pts)
    err = float(np.max(np.linalg.norm(cal.cmm2camera.inverse().apply(seen) - pts, axis=1)))
    std = np.sqrt(np.diag(cal.covariance))
    return {"preset": preset, "size": f"{groups}x{positions}", "images": len(cal.usable),
            "rms_px": cal.reprojection_rms_px, "rot_urad": 1e6 * float(std[:3].max()),
            "t_mm": float(std[3:].max()), "free": free, "table": table, "k": k, "err": err}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="paper and noisy, 2 x 6 only")
    ap.add_argument("--presets", default=",".join(PRESETS))
    ap.add_argument("--k", type=float, default=3.0, help="uncertainty_k")
    args = ap.parse_args(argv)
    presets = ("paper", "noisy") if args.quick else tuple(args.presets.split(","))
    sizes = SIZES[:1] if args.quick else SIZES
    t0 = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for p in presets:
            for g, n in sizes:
                rows.append(one(p, g, n, args.k, Path(tmp)))
                print(f"  {p} {g}x{n} done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    k = args.k
    print(f"| preset | session | images | RMS px | max std angle (urad) | max std t (mm) "
          f"| free sigma / margin k={k:g} (mm) | table sigma / margin (mm) | true err (mm) "
          f"| err/sigma |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "failed" in r:
            print(f"| {r['preset']} | {r['size']} | failed: {r['failed']} |")
            continue
        free, table, err = r["free"], r["table"], r["err"]
        print(f"| {r['preset']} | {r['size']} | {r['images']} | {r['rms_px']:.3f} "
              f"| {r['rot_urad']:.1f} | {r['t_mm']:.4f} "
              f"| {free:.4f} / {k * free:.4f} | {table:.4f} / {k * table:.4f} | {err:.4f} "
              f"| {err / free if free > 0 else float('nan'):.2f} |")
    print(f"\n({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
