"""Speed of the sphere renderer: time per frame and per simulated session.

Run:  .venv/bin/python benchmarks/bench_render.py [--repeat N] [--groups G] [--positions P]

Prints two tables: per-frame render time (1280 x 1024, the paper camera) for
sphere image diameters from 30 to 300 px, with the nuisances of the `noisy`
preset, and the wall time of whole sessions (``simulate_session``: planning,
rendering, exact truth, PNG writing) per preset, with the time per image.
The target: a frame well under a second.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np

from cmmvision.sim.sessions import load_preset, simulate_session
from cmmvision.sim.spheres import (
    Occluder,
    RenderOptions,
    SphereSpec,
    exact_ellipse_px,
    render_frame_intensity,
    render_sphere,
)


def _best_of(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def frame_table(repeat: int) -> None:
    paper = load_preset("paper")
    cam = paper.camera
    rng = np.random.default_rng(0)
    rows = []
    for d_px in (30, 100, 200, 300):
        z = cam.focal_px * 25.0 / d_px
        c = np.array([0.15 * z, -0.1 * z, z])
        ell = exact_ellipse_px(cam, c, 25.0)
        occ = Occluder.covering(ell.center_px, float(ell.semi_axes_px.mean()), 0.2, 1.0)
        cases = [("8-bit, noise", paper.render),
                 ("16-bit, noise", RenderOptions(**{**paper.render.__dict__, "bit_depth": 16})),
                 ("noise-free float", None),
                 ("clutter 8 + occluder", RenderOptions(**{**paper.render.__dict__,
                                                           "clutter": 8, "occluder": occ}))]
        for label, opts in cases:
            spec = [SphereSpec((float(c[0]), float(c[1]), float(c[2])), 25.0)]
            if opts is None:
                t = _best_of(partial(render_frame_intensity, cam, spec, paper.render, rng),
                             repeat)
            else:
                t = _best_of(partial(render_sphere, cam, c, 25.0, options=opts, rng=rng), repeat)
            rows.append((d_px, label, t * 1e3))
    print("per frame (1280x1024, paper camera, 8x8 supersampling at the outline)")
    print(f"{'diameter_px':>11}  {'case':<22}  {'ms/frame':>9}  {'vs 1 s':>7}")
    for d_px, label, ms in rows:
        print(f"{d_px:>11}  {label:<22}  {ms:>9.1f}  {ms / 1000:>7.3f}")
    print()


def session_table(groups: int, positions: int) -> None:
    print(f"per session ({groups} groups x {positions} positions, PNG writing included)")
    print(f"{'preset':<7}  {'images':>6}  {'s/session':>9}  {'ms/image':>8}")
    for name in ("paper", "wide", "noisy"):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            out = simulate_session(name, Path(tmp) / "s", groups=groups, positions=positions)
            dt = time.perf_counter() - t0
            n = len(list((out / "images").glob("*.png")))
        print(f"{name:<7}  {n:>6}  {dt:>9.2f}  {dt / n * 1e3:>8.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="best of N per frame case")
    ap.add_argument("--groups", type=int, default=10)
    ap.add_argument("--positions", type=int, default=10)
    args = ap.parse_args()
    frame_table(args.repeat)
    session_table(args.groups, args.positions)


if __name__ == "__main__":
    main()
