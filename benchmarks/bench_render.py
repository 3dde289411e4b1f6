"""Speed and accuracy of the sphere renderer against exact ground truth.

Run:  .venv/bin/python benchmarks/bench_render.py [--repeat N] [--groups G] [--positions P]

Prints four tables:

1. per-frame render time (1280 x 1024, the paper camera) for sphere image
   diameters from 30 to 300 px, plain and with the nuisances of the `noisy`
   preset (target: well under a second);
2. the wall time of whole sessions (``simulate_session``: planning, rendering,
   exact truth, PNG writing) per preset, and per image;
3. the renderer's silhouette against the closed-form conic (no distortion,
   noise 0, flat shading): the coverage centroid's distance from the conic
   centre and the covered area's relative error, for 4x4, 8x8 and 16x16
   sub-samples;
4. how much the definition of ``ellipse_center_px`` matters on the distorted
   presets: the Sampson best-fit centre of the exact outline vs
   ``cv2.fitEllipse`` of the same points, and the projection error itself
   (ellipse centre vs centre image).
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


def accuracy_table() -> None:
    import cv2  # noqa: F401  (same import cost as the rest of the project)

    paper = load_preset("paper")
    cam = paper.camera.without_distortion()
    flat = RenderOptions(ambient=1.0, albedo=1.0, background=0.0, psf_sigma_px=0.0,
                         full_well_e=None)
    print("renderer vs closed-form conic (no distortion, noise 0)")
    print(f"{'diameter_px':>11}  {'sub-samples':>11}  {'centroid err px':>15}  "
          f"{'area rel err':>12}")
    for d_px in (30, 100, 300):
        z = cam.focal_px * 25.0 / d_px
        c = np.array([0.2 * z, -0.15 * z, z])
        a = c / np.linalg.norm(c)
        q = np.outer(a, a) - (1 - (12.5 / np.linalg.norm(c)) ** 2) * np.eye(3)
        kinv = np.linalg.inv(cam.matrix)
        cq = kinv.T @ q @ kinv
        centre = np.linalg.solve(cq[:2, :2], -cq[:2, 2])
        ell = exact_ellipse_px(cam, c, 25.0)
        area = np.pi * float(np.prod(ell.semi_axes_px))
        for n in (4, 8, 16):
            opts = RenderOptions(**{**flat.__dict__, "supersample": n})
            img = render_frame_intensity(cam, [SphereSpec(tuple(c), 25.0)], opts)
            v, u = np.nonzero(img)
            w = img[v, u]
            cen = np.array([(w * u).sum(), (w * v).sum()]) / w.sum()
            print(f"{d_px:>11}  {f'{n}x{n}':>11}  {np.hypot(*(cen - centre)):>15.5f}  "
                  f"{w.sum() / area - 1:>12.2e}")
    print()


def truth_definition_table() -> None:
    import cv2

    from cmmvision.sim.sessions import sample_positions
    from cmmvision.sim.spheres import exact_outline_px, true_center_px

    print("ellipse_center_px definition on distorted presets (30 positions each)")
    print(f"{'preset':<7}  {'max |sampson - fitEllipse| px':>29}  {'mean proj err px':>16}  "
          f"{'max proj err px':>15}")
    for name in ("paper", "wide"):
        p = load_preset(name)
        centres = np.vstack([sample_positions(p, 10, np.random.default_rng(g))
                             for g in range(3)])
        gaps, errs = [], []
        for c in centres:
            pts = exact_outline_px(p.camera, c, p.diameter_mm, 720)
            ell = exact_ellipse_px(p.camera, c, p.diameter_mm)
            (cu, cv), _, _ = cv2.fitEllipse(pts.astype(np.float32))
            gaps.append(np.hypot(cu - ell.center_px[0], cv - ell.center_px[1]))
            errs.append(np.hypot(*(ell.center_px - true_center_px(p.camera, c))))
        print(f"{name:<7}  {max(gaps):>29.5f}  {np.mean(errs):>16.3f}  {max(errs):>15.3f}")
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="best of N per frame case")
    ap.add_argument("--groups", type=int, default=10)
    ap.add_argument("--positions", type=int, default=10)
    args = ap.parse_args()
    frame_table(args.repeat)
    accuracy_table()
    truth_definition_table()
    session_table(args.groups, args.positions)


if __name__ == "__main__":
    main()
