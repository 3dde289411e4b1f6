"""Image side of the calibration: speed per stage, and the edge bias against truth.

Run:  .venv/bin/python benchmarks/bench_edges.py [--quick]

Images come from the project's simulator (``cmmvision.sim.spheres``: exact
silhouette of a perspective sphere, Lambertian + ambient shading, Gaussian
PSF, shot and read noise, 8-bit) on the seed paper's camera (1280 x 1024).

Table 1 (speed, ONE core: OpenCV and BLAS limited to one thread): median and
p90 ms of ``find_sphere``, of ``extract_edges`` without the bias correction
(Canny, chains, Gaussian interpolation, filtering) and with it (the edge-model
fits), for spheres 30, 100 and 300 px across.

Table 2 (bias): noise-free 16-bit renders (the quantisation is negligible) at
several PSF widths and sizes, the sphere on the axis and 25 deg off it.  Signed
distance of the edge points from the exact silhouette outline (negative =
inside): ``gauss`` is the paper's Gaussian-interpolated gradient maximum,
``pooled`` the pooled profile-model offset alone, ``model`` the default without
the camera, ``+focal`` the default given ``focal_px``, ``+camera`` the default
given the camera (exact perspective normals; what the calibration pipeline uses).
Beside them, the error of the centre of the ellipse fitted to the points
against the exact outline's ellipse centre: an inward edge shift that varies
around the outline (an oblique light on an off-axis sphere) moves it.

Table 3 (noise): the paper preset's noise (10 000 e- full well, 8 bit), Monte
Carlo over seeds on one geometry: mean edge offset (bias) and the per-point
scatter, for each edge estimator.

Table 4 (what a camera does after the sensor, which the renderer does not
model): the paper preset's renders (10 positions of its session x 2 noise
seeds) post-processed by JPEG compression, unsharp-mask sharpening (gain k,
Gaussian sigma s) and vignetting (``cos^4`` of the off-axis angle), then the
centre image (``cone``) with the paper's Gaussian edge (``none``), the edge
model always (``model``) and the per-image choice (``auto``): centre RMS
against truth (px), how often ``auto`` used the model, and the ratio of
``auto`` to the better of the other two (the target: at most 1.1).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from cmmvision.calibration.detect import find_sphere  # noqa: E402
from cmmvision.calibration.edges import EdgeOptions, extract_edges  # noqa: E402
from cmmvision.camera import Camera  # noqa: E402
from cmmvision.sim.spheres import (  # noqa: E402
    RenderOptions,
    exact_ellipse_center_px,
    exact_outline_px,
    fit_ellipse_px,
    render_sphere,
)

DIAMETER_MM = 25.0
GAUSS = EdgeOptions(bias_correction="none")
POOLED = EdgeOptions(per_point_model=False)
MODEL = EdgeOptions()
FOCAL = EdgeOptions(focal_px=1132.0755)  # the paper camera's 6 mm / 5.3 um


def paper_camera() -> Camera:
    return Camera.from_focal(1280, 1024, 6.0, 0.0053,
                             distortion=(-0.12, 0.08, 2e-4, -1e-4, -0.01),
                             principal_px=(641.3, 509.8))


def sphere_at(camera: Camera, diameter_px: float, off_axis_deg: float,
              azimuth_deg: float = 30.0) -> np.ndarray:
    """Camera-frame centre (mm) of a sphere ~diameter_px across, off_axis_deg off the axis."""
    phi, az = np.deg2rad(off_axis_deg), np.deg2rad(azimuth_deg)
    dist = camera.fx * DIAMETER_MM / diameter_px
    d = np.array([np.sin(phi) * np.cos(az), np.sin(phi) * np.sin(az), np.cos(phi)])
    return d * dist


def signed_outline_distance(points: np.ndarray, outline: np.ndarray, center: np.ndarray
                            ) -> np.ndarray:
    """Distance of points to a dense closed polyline, negative inside."""
    tree = cKDTree(outline)
    _, i = tree.query(points)
    n = len(outline)
    a, b = outline[(i - 1) % n], outline[(i + 1) % n]
    tang = b - a
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    normal = np.stack([tang[:, 1], -tang[:, 0]], axis=1)
    # orient outward (away from the outline's centroid)
    flip = np.sum(normal * (outline[i] - center), axis=1) < 0
    normal[flip] *= -1
    return np.asarray(np.sum((points - outline[i]) * normal, axis=1))


def timed(fn, reps: int) -> np.ndarray:
    """CPU time per call, ms (process time: on a shared machine the wall clock also
    counts the time other processes hold the core; the process runs one thread)."""
    fn()
    out = []
    for _ in range(reps):
        t0 = time.process_time()
        fn()
        out.append((time.process_time() - t0) * 1e3)
    return np.asarray(out)


def speed_table(reps: int) -> None:
    cv2.setNumThreads(1)
    cam = paper_camera()
    print("\nTable 1: speed on one core (CPU ms per image), 1280x1024 8-bit, paper preset noise")
    print(f"{'diam px':>8} {'points':>7} | {'find med':>8} {'p90':>6} | {'edges(gauss)':>12} "
          f"{'p90':>6} | {'find+edges med':>14} {'p90':>6} | {'find+edges +focal':>17} "
          f"{'p90':>6} | {'find+edges +camera':>18} {'p90':>6}")
    camera = EdgeOptions(camera=cam)
    for d_px in (30.0, 100.0, 300.0):
        c = sphere_at(cam, d_px, 20.0)
        img = render_sphere(cam, c, DIAMETER_MM, rng=np.random.default_rng(3))
        cand = find_sphere(img)
        t_find = timed(lambda img=img: find_sphere(img), reps)
        t_gauss = timed(lambda img=img, cand=cand: extract_edges(img, cand, options=GAUSS), reps)
        t_all = timed(lambda img=img: extract_edges(img), reps)
        t_foc = timed(lambda img=img: extract_edges(img, options=FOCAL), reps)
        t_cam = timed(lambda img=img: extract_edges(img, options=camera), reps)
        n = extract_edges(img).kept_count
        print(f"{d_px:8.0f} {n:7d} | {np.median(t_find):8.2f} {np.percentile(t_find, 90):6.2f} | "
              f"{np.median(t_gauss):12.2f} {np.percentile(t_gauss, 90):6.2f} | "
              f"{np.median(t_all):14.2f} {np.percentile(t_all, 90):6.2f} | "
              f"{np.median(t_foc):17.2f} {np.percentile(t_foc, 90):6.2f} | "
              f"{np.median(t_cam):18.2f} {np.percentile(t_cam, 90):6.2f}")
    print("target: find + edges (incl. the model fits) well under 50 ms median")


def bias_table(quick: bool) -> None:
    cam = paper_camera()
    psfs = (0.7, 1.0, 1.3) if not quick else (0.7,)
    sizes = (30.0, 100.0, 300.0) if not quick else (30.0, 100.0)
    print("\nTable 2: edge offset from the exact silhouette, noise-free 16-bit (px; - = inside)")
    print(f"{'psf px':>6} {'diam px':>7} {'off deg':>7} | {'gauss mean':>10} {'std':>6} | "
          f"{'pooled':>7} {'std':>6} | {'model':>7} {'std':>6} | {'+focal':>7} {'std':>6} "
          f"{'max|d|':>6} | {'+camera':>7} {'std':>6} | {'blur est':>8} | "
          f"{'ctr err gauss':>13} {'pooled':>7} {'model':>7} {'+focal':>7} {'+camera':>7}")
    camera = EdgeOptions(camera=cam)
    worst = 0.0
    for psf in psfs:
        opts = RenderOptions(psf_sigma_px=psf, full_well_e=None, bit_depth=16)
        for d_px in sizes:
            for off in (0.0, 25.0):
                c = sphere_at(cam, d_px, off)
                img = render_sphere(cam, c, DIAMETER_MM, options=opts)
                outline = exact_outline_px(cam, c, DIAMETER_MM, n=6000)
                truth_ctr = exact_ellipse_center_px(cam, c, DIAMETER_MM)
                centre = outline.mean(axis=0)
                row = []
                for o in (GAUSS, POOLED, MODEL, FOCAL, camera):
                    e = extract_edges(img, options=o)
                    d = signed_outline_distance(e.points_px, outline, centre)
                    ctr = fit_ellipse_px(e.points_px).center_px
                    row.append((d.mean(), d.std(), np.abs(d).max(),
                                float(np.linalg.norm(ctr - truth_ctr)), e.blur_sigma_px))
                g, pl, m, f, k = row
                if off == 0.0:
                    worst = max(worst, abs(f[0]))
                print(f"{psf:6.2f} {d_px:7.0f} {off:7.0f} | {g[0]:+10.4f} {g[1]:6.4f} | "
                      f"{pl[0]:+7.4f} {pl[1]:6.4f} | {m[0]:+7.4f} {m[1]:6.4f} | "
                      f"{f[0]:+7.4f} {f[1]:6.4f} {f[2]:6.3f} | {k[0]:+7.4f} {k[1]:6.4f} | "
                      f"{f[4]:8.3f} | {g[3]:13.4f} {pl[3]:7.4f} {m[3]:7.4f} {f[3]:7.4f} "
                      f"{k[3]:7.4f}")
    print(f"worst |mean offset| on axis, model + focal: {worst:.4f} px (target < 0.02)")


def noise_table(quick: bool) -> None:
    cam = paper_camera()
    seeds = 8 if not quick else 3
    print("\nTable 3: paper preset noise (8 bit, 10000 e-), Monte Carlo over "
          f"{seeds} seeds, 100 px sphere 25 deg off axis (px)")
    c = sphere_at(cam, 100.0, 25.0)
    outline = exact_outline_px(cam, c, DIAMETER_MM, n=6000)
    centre = outline.mean(axis=0)
    print(f"{'estimator':>10} | {'bias (mean)':>11} {'sd of mean':>10} | {'per-point sd':>12} |"
          f" {'points':>6}")
    for name, o in (("gauss", GAUSS), ("pooled", POOLED), ("model", MODEL), ("+focal", FOCAL),
                    ("+camera", EdgeOptions(camera=cam))):
        means, sds, counts = [], [], []
        for s in range(seeds):
            img = render_sphere(cam, c, DIAMETER_MM, rng=np.random.default_rng(100 + s))
            e = extract_edges(img, options=o)
            d = signed_outline_distance(e.points_px, outline, centre)
            means.append(d.mean())
            sds.append(d.std())
            counts.append(e.kept_count)
        print(f"{name:>10} | {np.mean(means):+11.4f} {np.std(means, ddof=1):10.4f} | "
              f"{np.mean(sds):12.4f} | {int(np.mean(counts)):6d}")


def _jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return np.asarray(cv2.imdecode(buf, cv2.IMREAD_UNCHANGED))


def _sharpen(img: np.ndarray, gain: float, sigma_px: float = 1.0) -> np.ndarray:
    f = img.astype(np.float32)
    return np.clip(f + gain * (f - cv2.GaussianBlur(f, (0, 0), sigma_px)), 0, 255).astype(np.uint8)


def _vignette(img: np.ndarray, cam: Camera) -> np.ndarray:
    h, w = img.shape
    y, x = np.mgrid[0:h, 0:w]
    r2 = ((x - cam.cx) ** 2 + (y - cam.cy) ** 2) / cam.fx ** 2
    return np.clip(img.astype(np.float32) / (1.0 + r2) ** 2, 0, 255).astype(np.uint8)


POST = {
    "none (the renders)": lambda im, cam: im,
    "JPEG q75": lambda im, cam: _jpeg(im, 75),
    "sharpen k=1 + JPEG q85": lambda im, cam: _jpeg(_sharpen(im, 1.0), 85),
    "sharpen k=3 s=0.7 + JPEG q80": lambda im, cam: _jpeg(_sharpen(im, 3.0, 0.7), 80),
    "sharpen k=4": lambda im, cam: _sharpen(im, 4.0),
    "sharpen k=5 + JPEG q90": lambda im, cam: _jpeg(_sharpen(im, 5.0), 90),
    "vignetting cos^4": lambda im, cam: _vignette(im, cam),
}


def post_table(quick: bool) -> None:
    import tempfile
    from pathlib import Path

    from cmmvision.calibration.centers import estimate_center
    from cmmvision.calibration.session import load_truth
    from cmmvision.sim.sessions import load_preset, simulate_session

    p = load_preset("paper")
    seeds = (500,) if quick else (500, 501)
    print("\nTable 4: camera post-processing the renderer does not model; paper preset, "
          f"10 positions x {len(seeds)} seeds, cone centre RMS against truth (px)")
    print("| post-processing | none | model | auto | auto used the model | "
          "ratio auto / better |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory(prefix="bench_edges_") as d:
        folder = Path(d) / "paper"
        simulate_session("paper", folder, seed=1, groups=1, positions=10)
        obs = load_truth(folder).observations[:10]
        for name, post in POST.items():
            errs: dict[str, list[float]] = {"none": [], "model": [], "auto": []}
            used = seen = 0
            for s in seeds:
                for o in obs:
                    img = render_sphere(p.camera, o.center_cam_mm, p.diameter_mm,
                                        options=p.render, rng=np.random.default_rng(s))
                    img = post(img, p.camera)
                    cand = find_sphere(img)
                    if not cand:
                        continue
                    for bc, out in errs.items():
                        e = extract_edges(img, cand, options=EdgeOptions(
                            camera=p.camera, bias_correction=bc))
                        est = estimate_center(e.points_px, p.camera, "cone",
                                              diameter_mm=p.diameter_mm) if e.ok else None
                        out.append(float(np.linalg.norm(est.center_px - o.center_px))
                                   if est else float("nan"))
                        if bc == "auto" and e.ok:
                            used += e.model_report.get("edge") == "model"
                            seen += 1
            rms = {k: float(np.sqrt(np.nanmean(np.square(v)))) for k, v in errs.items()}
            best = min(rms["none"], rms["model"])
            print(f"| {name} | {rms['none']:.4f} | {rms['model']:.4f} | {rms['auto']:.4f} | "
                  f"{used} / {seen} | {rms['auto'] / best:.3f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions and cases")
    ap.add_argument("--tables", default="1,2,3,4", help="comma list of the tables to print")
    args = ap.parse_args()
    tables = set(args.tables.split(","))
    if "1" in tables:
        speed_table(5 if args.quick else 21)
    if "2" in tables:
        bias_table(args.quick)
    if "3" in tables:
        noise_table(args.quick)
    if "4" in tables:
        post_table(args.quick)


if __name__ == "__main__":
    main()
