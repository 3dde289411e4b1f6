"""Accuracy and speed of the calibration against simulator ground truth.

Run:  .venv/bin/python benchmarks/bench_calibration.py [--quick] [--seeds N] [--mc K]

1. Sessions: for the ``paper`` and ``wide`` presets and several seeds, a
   simulated session (``cmmvision.sim.sessions.simulate_session``) is measured
   once (sphere finding and sub-pixel edges do not depend on the method), then
   every centre-image method runs on the same edge points and is registered.
   Against ``truth.json``: RMS and max centre-image error (px), pose error
   (rotation angle of R_est R_true^T in urad, |T_est - T_true| in mm), F_RT
   (um) and the stability sigma_RT over the groups.  Ratios paper/conventional
   and default/paper.
2. Bias and scatter (Monte Carlo): fixed sphere positions (taken from a
   session's truth, spread over the field), rendered K times with different
   noise seeds; per method the bias (|mean error|), the scatter (RMS deviation
   from the mean) and the total RMS error, in px, RMS over the positions; the
   scatter is compared with the standard deviation the cone fit reports
   (``sqrt(trace cov_px)``: the correlated-error covariance of
   :func:`~cmmvision.calibration.centers.correlated_covariance`) and with the
   plain independent-points formula ``sigma^2 (J^T J)^-1`` (``iid``), as
   ratios observed / predicted pooled over the positions (1: honest), and per
   position for the cone.
3. Edges: the edge estimators on simulated sessions whose image formation the
   edge model was not tuned to (``defocus``: a disc PSF of 1.5 px standard
   deviation and ~4 DN of noise; ``blur``: a 2 px Gaussian PSF, a camera tone
   curve and ~4 DN) beside ``paper``, ``wide`` and ``noisy``: the whole pipeline
   (the session-level sphere finding) with the paper's Gaussian edge (``none``),
   the edge model always (``model``) and the default per-image choice (``auto``),
   all with the default centre method; centre RMS against truth, pose error,
   images used and the share where the model was used; ratio auto / the better
   of the other two.
4. The real photographs (``../shared/real/spherecalib-va`` beside the checkout,
   or ``$CMMVISION_REAL_SESSION``): images found, reprojection RMS with all
   eight and with S5 (the LiDAR outlier) left out, per edge estimator; then,
   on the default edges, the registration weighted by the centre covariances
   (the default), unweighted, and with the LiDAR's point uncertainty (1, 2,
   3 mm per axis) propagated into the image: RMS, the extra sigma the fit
   needed and the normalized residuals.
5. Several cameras (``two-cameras``, ``three-cameras``): every camera calibrated
   from the same sphere positions, then all poses and the positions refined
   jointly (:func:`cmmvision.calibration.multicam.refine_jointly`, the CMM's
   noise given); at the preset's CMM noise (0.5 um) and at a poor CMM's
   (20 um, the same images and measurements, only spheres.csv redrawn); beside
   them each camera alone with the CMM's noise propagated into its images
   (``register(point_cov_mm2=)``, errors in variables).  Per camera the pose
   error against truth (rotation urad, translation um) and the
   relative pose error of every pair, separate vs joint, and the errors in units
   of their reported standard deviation (|error| / sigma, RMS over the
   translation's three axes: about 1 when the uncertainty is honest).
6. Speed: median CPU time per stage of one image (read, find, edges, fits and
   centre; 30 images, one core, the machine's load average printed), and the
   time of a whole session calibration incl. I/O.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cmmvision.calibration.centers import DEFAULT_METHOD, METHODS, estimate_center
from cmmvision.calibration.conics import FailedFit
from cmmvision.calibration.detect import find_sphere
from cmmvision.calibration.edges import EdgeOptions, extract_edges
from cmmvision.calibration.pipeline import (
    ImageMeasurement,
    _center_covariances,
    calibrate_measurements,
    calibrate_session,
    measure_session,
)
from cmmvision.calibration.registration import kabsch, pose_error, register
from cmmvision.calibration.session import load_session, load_truth
from cmmvision.sim.sessions import load_preset, simulate_session
from cmmvision.sim.spheres import render_sphere


def _remeasure(meas: list[ImageMeasurement], camera, method: str, dia: float
               ) -> list[ImageMeasurement]:
    out = []
    for m in meas:
        if not m.ok:
            out.append(m)
            continue
        est = estimate_center(m.edges_px, camera, method, diameter_mm=dia)
        out.append(ImageMeasurement(m.edges_px, None if isinstance(est, FailedFit) else est,
                                    None if not isinstance(est, FailedFit) else est.reason))
    return out


def bench_sessions(presets: list[str], seeds: list[int], groups: int, positions: int,
                   tmp: Path) -> dict[str, dict[str, dict[str, list[float]]]]:
    res: dict[str, dict[str, dict[str, list[float]]]] = {}
    for preset in presets:
        res[preset] = {m: {} for m in METHODS}
        for seed in seeds:
            folder = tmp / f"{preset}_{seed}"
            simulate_session(preset, folder, seed=seed, groups=groups, positions=positions)
            sess = load_session(folder)
            truth = load_truth(folder)
            by = truth.by_image()
            base = measure_session(sess, "conventional")
            for method in METHODS:
                meas = _remeasure(base, sess.camera, method, sess.diameter_mm)
                errs = [np.linalg.norm(m.center.center_px - by[r.name].center_px)
                        for r, m in zip(sess.rows, meas) if m.center is not None and r.name in by]
                cal = calibrate_measurements(sess, meas, method)
                rot, tr = pose_error(cal.cmm2camera, truth.cmm2camera)
                d = res[preset][method]
                e = np.array(errs)
                d.setdefault("center_rms_px", []).append(float(np.sqrt(np.mean(e * e))))
                d.setdefault("center_max_px", []).append(float(e.max()))
                d.setdefault("center_med_px", []).append(float(np.median(e)))
                d.setdefault("rot_urad", []).append(rot * 1e6)
                d.setdefault("trans_mm", []).append(tr)
                d.setdefault("frt_um", []).append(cal.reprojection_mean_um or float("nan"))
                if cal.stability is not None:
                    d.setdefault("stab_rot_urad", []).append(cal.stability["rotation_rad"] * 1e6)
                    d.setdefault("stab_trans_mm", []).append(cal.stability["translation_mm"])
                d.setdefault("outliers", []).append(float(len(cal.outliers)))
                if method == DEFAULT_METHOD:
                    # the alternative the cone's 3D centres allow: 3D-3D (Kabsch) registration
                    pairs = [(r.cmm_mm, m.center.center_cam_mm) for r, m in zip(sess.rows, meas)
                             if m.center is not None and m.center.center_cam_mm is not None]
                    k3 = kabsch(np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs]))
                    rot3, tr3 = pose_error(k3, truth.cmm2camera)
                    d.setdefault("kabsch_rot_urad", []).append(rot3 * 1e6)
                    d.setdefault("kabsch_trans_mm", []).append(tr3)
            print(f"  {preset} seed {seed}: {len(sess.rows)} images, "
                  f"{sum(m.ok for m in base)} usable", file=sys.stderr)
    return res


COLS = [("center_rms_px", "ctr RMS px", "{:.4f}"), ("center_med_px", "ctr median px", "{:.4f}"),
        ("center_max_px", "ctr max px", "{:.4f}"),
        ("rot_urad", "rot urad", "{:.1f}"), ("trans_mm", "trans mm", "{:.4f}"),
        ("frt_um", "F_RT um", "{:.4f}"), ("stab_rot_urad", "stab rot urad", "{:.1f}"),
        ("stab_trans_mm", "stab trans mm", "{:.4f}")]


def _mean(d: dict[str, list[float]], k: str) -> float:
    v = d.get(k)
    return float(np.mean(v)) if v else float("nan")


def print_session_table(res: dict[str, dict[str, dict[str, list[float]]]], nseeds: int) -> None:
    print(f"\n## Sessions: mean over {nseeds} seed(s) per preset")
    head = "| preset | method | " + " | ".join(c[1] for c in COLS) + " |"
    print(head)
    print("|" + "---|" * (len(COLS) + 2))
    for preset, per in res.items():
        for method in METHODS:
            d = per[method]
            print(f"| {preset} | {method} | " + " | ".join(
                c[2].format(_mean(d, c[0])) for c in COLS) + " |")
        k = per[DEFAULT_METHOD]
        print(f"| {preset} | {DEFAULT_METHOD}, 3D-3D Kabsch pose instead | | | | "
              f"{_mean(k, 'kabsch_rot_urad'):.1f} | {_mean(k, 'kabsch_trans_mm'):.4f} | | | |")
        for num, den in (("paper", "conventional"), (DEFAULT_METHOD, "paper")):
            print(f"| {preset} | ratio {num}/{den} | " + " | ".join(
                f"{_mean(per[num], c[0]) / _mean(per[den], c[0]):.3f}" for c in COLS) + " |")


def _z_rms(est: np.ndarray, true: np.ndarray, cov: np.ndarray | None) -> float:
    """RMS of the translation error per axis over its standard deviation."""
    if cov is None:
        return float("nan")
    return float(np.sqrt(np.mean(((est - true) / np.sqrt(np.diag(cov)[3:])) ** 2)))


def bench_cameras(presets: list[str], seeds: list[int], groups: int, positions: int,
                  tmp: Path, noises_um: tuple[float, ...] = (0.5, 20.0)) -> None:
    """Part 5 of the module docstring: several cameras, separate and joint."""
    from cmmvision.calibration.multicam import refine_jointly, relative_poses
    from cmmvision.calibration.result import Calibration

    rows: dict[tuple[str, float, str, str], list[tuple[float, ...]]] = {}
    for preset in presets:
        for seed in seeds:
            folder = tmp / f"{preset}_{seed}"
            simulate_session(preset, folder, seed=seed, groups=groups, positions=positions)
            sess = load_session(folder)
            truth = load_truth(folder)
            subs = sess.split()
            meas = [measure_session(sub) for sub in subs]
            true_cmm = {o.image: o.cmm_mm for o in truth.observations}
            for noise in noises_um:
                rng = np.random.default_rng(seed)
                pos_noise: dict[tuple[int, tuple[float, ...]], np.ndarray] = {}
                cals = []
                eiv = []
                for sub, m in zip(subs, meas):
                    new_rows = []
                    for r in sub.rows:
                        key = (r.group, tuple(np.round(true_cmm[r.name], 9)))
                        if key not in pos_noise:  # one CMM reading per position
                            pos_noise[key] = rng.normal(scale=noise * 1e-3, size=3)
                        new_rows.append(dataclasses.replace(
                            r, cmm_mm=true_cmm[r.name] + pos_noise[key]))
                    cal = calibrate_measurements(dataclasses.replace(sub, rows=new_rows), m)
                    assert isinstance(cal, Calibration), cal
                    cals.append((sub.camera_name or "", cal))
                    # the camera alone with the CMM's noise modelled (errors in variables)
                    ok = [i for i, mm in enumerate(m) if mm.ok]
                    eiv.append(register(
                        np.array([new_rows[i].cmm_mm for i in ok]),
                        np.array([m[i].center.center_px for i in ok]),
                        sub.camera, center_cov_px2=_center_covariances([m[i] for i in ok]),
                        point_cov_mm2=(noise * 1e-3) ** 2))
                joint = refine_jointly(cals, noise * 1e-3)
                for k, (name, cal) in enumerate(cals):
                    tp = truth.cameras[name][1]
                    for how, pose, cov in (("separate", cal.cmm2camera, cal.covariance),
                                           ("eiv", eiv[k].cmm2camera, eiv[k].covariance),
                                           ("joint", joint.poses[k],
                                            joint.camera_covariance(k))):
                        rot, tr = pose_error(pose, tp)
                        rows.setdefault((preset, noise, name, how), []).append(
                            (rot * 1e6, tr * 1e3,
                             _z_rms(pose.translation, tp.translation, cov)))
                for rel in relative_poses(cals):
                    a, b = joint.names.index(rel.frm), joint.names.index(rel.to)
                    true_rel = truth.cameras[rel.to][1] @ truth.cameras[rel.frm][1].inverse()
                    jr = joint.relative(a, b)
                    for how, r in (("separate", rel), ("joint", jr)):
                        rot, tr = pose_error(r.a2b, true_rel)
                        rows.setdefault((preset, noise, f"{rel.frm}->{rel.to}", how), []).append(
                            (rot * 1e6, tr * 1e3,
                             _z_rms(r.a2b.translation, true_rel.translation, r.covariance)))
            print(f"  {preset} seed {seed}: {len(sess.rows)} images", file=sys.stderr)
    print(f"\n## Several cameras: pose errors against truth, mean over {len(seeds)} seed(s) "
          f"({groups} x {positions} positions, every camera)")
    print("(separate: each camera alone, the CMM points exact; eiv: each camera alone with "
          "the CMM's noise propagated into its images; joint: every pose and the positions "
          "together. Relative poses: separate from the two separate fits.)")
    hows = ("separate", "eiv", "joint")
    print("| preset | CMM noise um | camera or pair | rot urad " + " / ".join(hows)
          + " | trans um " + " / ".join(hows) + " | z " + " / ".join(hows) + " |")
    print("|---|---|---|---|---|---|")
    keys = sorted({k[:3] for k in rows}, key=lambda k: (k[0], k[1], "->" in k[2]))
    for preset, noise, who in keys:
        vals = {h: np.array(rows[(preset, noise, who, h)]) for h in hows
                if (preset, noise, who, h) in rows}
        cells = [" / ".join(f"{vals[h][:, c].mean():.2f}" if h in vals else "-" for h in hows)
                 for c in range(3)]
        print(f"| {preset} | {noise:g} | {who} | " + " | ".join(cells) + " |")


def bench_monte_carlo(presets: list[str], k: int, n_pos: int, tmp: Path,
                      view_light: bool = False) -> None:
    """Bias, scatter and CRB; ``view_light`` renders with the light along each sphere's
    viewing ray (a diagnostic: symmetric limb shading, so no edge asymmetry)."""
    print(f"\n## Bias and scatter: {n_pos} fixed positions x {k} noise seeds (px, RMS over "
          f"positions){' -- diagnostic: light along the viewing ray' if view_light else ''}")
    print("| preset | method | bias | scatter | total | total/scatter | "
          "scatter / reported sigma (cone) | scatter / iid sigma | per position |")
    print("|---|---|---|---|---|---|---|---|---|")
    for preset in presets:
        p = load_preset(preset)
        folder = tmp / f"{preset}_geom"
        if not (folder / "truth.json").is_file():
            simulate_session(preset, folder, seed=1, groups=1, positions=max(n_pos, 6))
        truth = load_truth(folder)
        obs = truth.observations[:n_pos]
        errs: dict[str, list[list[np.ndarray]]] = {m: [[] for _ in obs] for m in METHODS}
        crb: list[list[float]] = [[] for _ in obs]
        iid: list[list[float]] = [[] for _ in obs]
        for j, o in enumerate(obs):
            opts = p.render
            if view_light:
                c = np.asarray(o.center_cam_mm, dtype=float)
                opts = dataclasses.replace(opts, light_dir_cam=tuple(-c / np.linalg.norm(c)))
            for s in range(k):
                img = render_sphere(p.camera, o.center_cam_mm, p.diameter_mm, options=opts,
                                    rng=np.random.default_rng(1000 + s))
                cand = find_sphere(img)
                if not cand:
                    continue
                edges = extract_edges(img, cand, options=EdgeOptions(camera=p.camera))
                if not edges.ok:
                    continue
                for method in METHODS:
                    est = estimate_center(edges.points_px, p.camera, method,
                                          diameter_mm=p.diameter_mm)
                    if isinstance(est, FailedFit):
                        continue
                    errs[method][j].append(est.center_px - o.center_px)
                    if method == "cone" and est.cov_px is not None:
                        crb[j].append(float(np.trace(est.cov_px)))
                        plain = estimate_center(edges.points_px, p.camera, method,
                                                diameter_mm=p.diameter_mm, correlated=False)
                        if not isinstance(plain, FailedFit) and plain.cov_px is not None:
                            iid[j].append(float(np.trace(plain.cov_px)))
        crb_pos = np.array([np.mean(c) for c in crb])
        iid_pos = np.array([np.mean(c) for c in iid])
        for method in METHODS:
            bias, scat, tot = [], [], []
            for e in errs[method]:
                a = np.array(e)
                mu = a.mean(axis=0)
                bias.append(float(np.linalg.norm(mu)))
                scat.append(float(np.sqrt(np.mean(np.sum((a - mu) ** 2, axis=1)))))
                tot.append(float(np.sqrt(np.mean(np.sum(a * a, axis=1)))))
            b = float(np.sqrt(np.mean(np.square(bias))))
            sc = float(np.sqrt(np.mean(np.square(scat))))
            t = float(np.sqrt(np.mean(np.square(tot))))
            ratio = float(np.sqrt(np.mean(np.square(scat)) / np.mean(crb_pos)))
            ratio_iid = float(np.sqrt(np.mean(np.square(scat)) / np.mean(iid_pos)))
            per = "" if method != "cone" else " ".join(
                f"{s_ / np.sqrt(c_):.2f}" for s_, c_ in zip(scat, crb_pos))
            print(f"| {preset} | {method} | {b:.4f} | {sc:.4f} | {t:.4f} | {t / sc:.2f} | "
                  f"{ratio:.2f} | {ratio_iid:.2f} | {per} |")


EDGE_VARIANTS = ("none", "model", "auto")


def bench_edges(presets: list[str], seeds: list[int], groups: int, positions: int,
                tmp: Path) -> None:
    """Table 3: the edge estimators through the whole pipeline, against truth."""
    print(f"\n## Edge estimators: whole pipeline, {DEFAULT_METHOD} centres, mean over "
          f"{len(seeds)} seed(s) x {groups * positions} positions per preset")
    print("| preset | edges | ctr RMS px | ctr max px | rot urad | trans mm | images used | "
          "model used |")
    print("|---|---|---|---|---|---|---|---|")
    for preset in presets:
        acc: dict[str, dict[str, list[float]]] = {v: {} for v in EDGE_VARIANTS}
        for seed in seeds:
            folder = tmp / f"edges_{preset}_{seed}"
            if not (folder / "truth.json").is_file():
                simulate_session(preset, folder, seed=seed, groups=groups, positions=positions)
            sess = load_session(folder)
            truth = load_truth(folder)
            by = truth.by_image()
            for variant in EDGE_VARIANTS:
                meas = measure_session(sess, DEFAULT_METHOD, edges=variant)
                e = np.array([np.linalg.norm(m.center.center_px - by[r.name].center_px)
                              for r, m in zip(sess.rows, meas)
                              if m.center is not None and r.name in by])
                cal = calibrate_measurements(sess, meas, DEFAULT_METHOD)
                rot, tr = pose_error(cal.cmm2camera, truth.cmm2camera)
                d = acc[variant]
                d.setdefault("rms", []).append(float(np.sqrt(np.mean(e * e))))
                d.setdefault("max", []).append(float(e.max()))
                d.setdefault("rot", []).append(rot * 1e6)
                d.setdefault("tr", []).append(tr)
                d.setdefault("used", []).append(float(sum(m.ok for m in meas)))
                d.setdefault("n", []).append(float(len(by)))
                d.setdefault("model", []).append(float(np.mean(
                    [m.edge_model.get("edge") == "model" for m in meas if m.ok])))
            print(f"  edges {preset} seed {seed} done", file=sys.stderr)
        for variant in EDGE_VARIANTS:
            d = acc[variant]
            print(f"| {preset} | {variant} | {_mean(d, 'rms'):.4f} | {_mean(d, 'max'):.4f} | "
                  f"{_mean(d, 'rot'):.1f} | {_mean(d, 'tr'):.4f} | "
                  f"{sum(d['used']):.0f} / {sum(d['n']):.0f} | {100 * _mean(d, 'model'):.0f} % |")
        best = min(_mean(acc["none"], "rms"), _mean(acc["model"], "rms"))
        print(f"| {preset} | ratio auto / better of none, model | "
              f"{_mean(acc['auto'], 'rms') / best:.3f} | | | | | |")


def real_session_dir() -> Path | None:
    """The real photographs' session: ``$CMMVISION_REAL_SESSION`` or ``../shared/real/...``."""
    from cmmvision.resources import checkout_root

    repo = checkout_root()
    beside = None if repo is None else repo.parent / "shared" / "real" / "spherecalib-va"
    for cand in (os.environ.get("CMMVISION_REAL_SESSION"), beside):
        if cand and (Path(cand) / "session.toml").is_file():
            return Path(cand)
    return None


def bench_real() -> None:
    """Table 4: the real photographs (no ground truth: the LiDAR's points)."""
    from cmmvision.calibration.registration import register

    folder = real_session_dir()
    print("\n## Real photographs (spherecalib-va: a 600 mm ball, 8 LiDAR-measured positions)")
    if folder is None:
        print("(not found: set CMMVISION_REAL_SESSION or put it at ../shared/real/"
              "spherecalib-va beside the checkout)")
        return
    sess = load_session(folder)
    print("| edges | found | how | reprojection RMS px, all 8 | without S5 (LiDAR outlier) | "
          "edge points | model used |")
    print("|---|---|---|---|---|---|---|")
    for variant in EDGE_VARIANTS:
        meas = measure_session(sess, DEFAULT_METHOD, edges=variant)
        ok = [i for i, m in enumerate(meas) if m.ok]
        uv = np.array([meas[i].center.center_px for i in ok])  # type: ignore[union-attr]
        cmm = sess.cmm_mm[ok]
        rms_all = register(cmm, uv, sess.camera).rms_px if len(ok) >= 6 else float("nan")
        keep = [k for k, i in enumerate(ok) if "S5" not in sess.rows[i].name]
        rms_5 = (register(cmm[keep], uv[keep], sess.camera).rms_px if len(keep) >= 6
                 else float("nan"))
        hows = sorted({m.found_by for m in meas if m.ok})
        npts = [len(m.edges_px) for m in meas if m.ok]
        model = np.mean([m.edge_model.get("edge") == "model" for m in meas if m.ok])
        print(f"| {variant} | {len(ok)} / {len(meas)} | {', '.join(hows)} | {rms_all:.3f} | "
              f"{rms_5:.3f} | {min(npts)}-{max(npts)} | {100 * model:.0f} % |")
        if variant == "auto":
            last = (meas, ok, uv, cmm, keep)
    meas, ok, uv, cmm, keep = last
    cov = np.array([meas[i].center.cov_px for i in ok])  # type: ignore[union-attr]
    sig = np.sqrt(np.trace(cov, axis1=1, axis2=2))
    print(f"\ncentre sigma the cone fit reports (sqrt trace): {sig.min():.2f}-{sig.max():.2f} px")
    print("| registration | RMS px, all 8 | extra sigma px | normalized residuals | "
          "RMS px without S5 | extra sigma px |")
    print("|---|---|---|---|---|---|")
    variants = [("weighted by the centre covariances (default)", cov, None),
                ("unweighted", None, None)]
    variants += [(f"+ LiDAR points {s_:.0f} mm per axis, propagated", cov, s_ ** 2)
                 for s_ in (1.0, 2.0, 3.0)]
    for label, c, pc in variants:
        r8 = register(cmm, uv, sess.camera, center_cov_px2=c, point_cov_mm2=pc)
        r7 = register(cmm[keep], uv[keep], sess.camera,
                      center_cov_px2=None if c is None else c[keep], point_cov_mm2=pc)
        z = " ".join(f"{v:.2f}" for v in r8.normalized_residuals)
        print(f"| {label} | {r8.rms_px:.3f} | {r8.extra_sigma_px:.2f} | {z} | {r7.rms_px:.3f} | "
              f"{r7.extra_sigma_px:.2f} |")


def bench_speed(tmp: Path, n_images: int, reps: int = 3) -> None:
    """CPU time (``time.process_time``: robust on a shared, loaded machine) per stage of
    one image, medians over 30 images (at least), and the time of a whole session.

    Every image is processed ``reps`` times: the first run's times (median over the
    images), and each image's best run (median over the images: the load-robust
    figure, as ``timeit`` takes the best of its repeats; other processes on the
    shared cores slow a run down, never speed it up).  The load average of the
    machine (``os.getloadavg``, 1 min) is printed before and after.
    """
    from cmmvision.calibration.pipeline import read_image

    folder = tmp / "speed"
    n_sim = max(n_images, 30)
    simulate_session("paper", folder, seed=7, groups=max(1, -(-n_sim // 10)), positions=10)
    sess = load_session(folder)
    load0 = os.getloadavg()[0]
    keys = ("read", "find", "edges", "fit", "process", "total")
    first: dict[str, list[float]] = {k: [] for k in keys}
    best: dict[str, list[float]] = {k: [] for k in keys}
    walls = []
    opts = EdgeOptions(camera=sess.camera)
    for r in sess.rows[:30]:
        runs = []
        for rep in range(reps):
            w0, c0 = time.perf_counter(), time.process_time()
            img = read_image(r.image)
            c1 = time.process_time()
            cand = find_sphere(img)
            c2 = time.process_time()
            edges = extract_edges(img, cand, options=opts)
            c3 = time.process_time()
            estimate_center(edges.points_px, sess.camera, DEFAULT_METHOD,
                            diameter_mm=sess.diameter_mm)
            c4 = time.process_time()
            if rep == 0:
                walls.append(time.perf_counter() - w0)
            runs.append((c1 - c0, c2 - c1, c3 - c2, c4 - c3, c4 - c1, c4 - c0))
        for i, k in enumerate(keys):
            first[k].append(runs[0][i])
            best[k].append(min(run[i] for run in runs))
    rows = sess.rows[:n_images]
    sess_n = dataclasses.replace(sess, rows=rows) if len(rows) < len(sess.rows) else sess
    t0, c0 = time.perf_counter(), time.process_time()
    calibrate_session(sess_n, DEFAULT_METHOD)
    wall1, cpu1 = time.perf_counter() - t0, time.process_time() - c0
    t0 = time.perf_counter()
    calibrate_session(sess_n, DEFAULT_METHOD, processes=2)
    wall2 = time.perf_counter() - t0
    load1 = os.getloadavg()[0]
    n = len(sess_n.rows)
    print(f"\n## Speed (1280x1024 images, paper preset; CPU = process time of this process, "
          f"one core; medians over {len(first['total'])} images; load average {load0:.1f} "
          f"before, {load1:.1f} after, on {os.cpu_count()} cores)")
    print(f"| measure | first run | best of {reps} | target | ratio (first / best) |")
    print("|---|---|---|---|---|")
    names = {"read": "one image, read", "find": "one image, find",
             "edges": "one image, edges", "fit": "one image, fits and centre",
             "process": "one image processed (find, edges, fits, centre)",
             "total": "one image incl. read"}
    for k in keys:
        m1, mb = statistics.median(first[k]) * 1e3, statistics.median(best[k]) * 1e3
        tgt = k in ("process", "total")
        print(f"| {names[k]}, median CPU | {m1:.1f} ms | {mb:.1f} ms | {'50 ms' if tgt else ''} | "
              + (f"{m1 / 50:.2f} / {mb / 50:.2f} |" if tgt else "|"))
    medw = statistics.median(walls) * 1e3
    print(f"| one image incl. read, median wall | {medw:.1f} ms | | 50 ms | {medw / 50:.2f} |")
    for label, v in ((f"{n}-image session incl. I/O, 1 process, CPU", cpu1),
                     (f"{n}-image session incl. I/O, 1 process, wall", wall1),
                     (f"{n}-image session incl. I/O, 2 processes, wall", wall2)):
        print(f"| {label} | {v:.2f} s | | {n / 10:.0f} s | {v / (n / 10):.2f} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a short run (1 seed, small sessions)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--mc", type=int, default=20, help="noise seeds of the Monte Carlo")
    ap.add_argument("--positions", type=int, default=6, help="positions of the Monte Carlo")
    ap.add_argument("--presets", default="paper,wide,noisy,defocus,blur",
                    help="presets of the session and edge parts (the Monte Carlo uses paper "
                         "and wide)")
    ap.add_argument("--mc-presets", default="paper,wide",
                    help="presets of the Monte Carlo (bias, scatter, reported sigma)")
    ap.add_argument("--edge-groups", type=int, default=2,
                    help="groups of 10 positions per seed in the edge part")
    ap.add_argument("--skip", default="",
                    help="comma list of parts to skip: sessions,mc,mcview,edges,real,cameras,"
                         "speed")
    args = ap.parse_args(argv)
    skip = set(filter(None, args.skip.split(",")))
    presets = [p for p in args.presets.split(",") if p]
    if args.quick:
        seeds, groups, positions, mc, npos, nspeed = [1], 3, 8, 6, 3, 20
    else:
        seeds, groups, positions, mc, npos, nspeed = (list(range(1, args.seeds + 1)), 10, 10,
                                                      args.mc, args.positions, 100)
    with tempfile.TemporaryDirectory(prefix="bench_cal_") as d:
        tmp = Path(d)
        if "sessions" not in skip:
            res = bench_sessions(presets, seeds, groups, positions, tmp)
            print_session_table(res, len(seeds))
        if "edges" not in skip:
            bench_edges(presets, seeds[:2], 1 if args.quick else args.edge_groups, 10, tmp)
        if "real" not in skip:
            bench_real()
        if "mc" not in skip:
            bench_monte_carlo([p for p in args.mc_presets.split(",") if p], mc, npos, tmp)
        if "mcview" not in skip:
            bench_monte_carlo(["paper", "wide"], mc, npos, tmp, view_light=True)
        if "cameras" not in skip:
            bench_cameras(["two-cameras", "three-cameras"], seeds, 2 if args.quick else 4, 10,
                          tmp)
        if "speed" not in skip:
            bench_speed(tmp, nspeed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
