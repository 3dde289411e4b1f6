"""``cmmvision calibrate`` and ``cmmvision check``: validate, delegate, print."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click
import numpy as np

from cmmvision.calibration.centers import DEFAULT_METHOD, METHODS
from cmmvision.cli import exit_codes, pass_console
from cmmvision.cli.console import Console
from cmmvision.cli.options import deprecated_option, merge_alias


def _progress(console: Console, desc: str) -> Any:
    def wrap(it: Any, n: int) -> Any:
        return console.progress(it, total=n, desc=desc)

    return wrap


def _fmt_px(v: Any) -> str:
    return "-" if v is None else f"{v[0]:.3f}, {v[1]:.3f}"


CALIBRATE_EPILOG = """\b
--json prints calibration.json's content (the same object --out writes); for a
session of several cameras, {"cameras": [{"camera_name", "file",
"calibration"}, ...], "relative_poses": [...]}.

\b
A session of several cameras ([cameras] in session.toml, a camera column in
spheres.csv) writes one calibration.json per camera: --out DIR writes
DIR/calibration_CAMERA.json, --out a pattern with {camera} (e.g.
cal/{camera}.json) writes each there; the default is
SESSION/calibration_CAMERA.json. --rerun takes {camera} too (else
NAME_CAMERA.rrd).

""" + exit_codes("calibrated; calibration.json written (\"status\": \"ok\"; every camera's)",
                 "calibration failed: fewer than 6 usable images or no pose (for one camera "
                 "of several: the others are written as usual); calibration.json is written "
                 "all the same (\"status\": \"failed\", every row with its error)")


@click.command(epilog=CALIBRATE_EPILOG)
@click.argument("session", type=click.Path(path_type=Path))
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="The main output: calibration.json (default SESSION/calibration.json); "
                   "several cameras: a folder or a pattern with {camera}.")
@click.option("--method", type=click.Choice(METHODS), default=DEFAULT_METHOD, show_default=True,
              help="Centre-image method.")
@click.option("--rerun", "rerun_path", type=click.Path(path_type=Path), default=None,
              help="Save a Rerun recording (.rrd) of images, fits and the 3D scene.")
@click.option("--jobs", type=click.IntRange(1, 64), default=1, show_default=True,
              help="Processes measuring images in parallel.")
@click.option("--cmm-sigma-um", type=click.FloatRange(min=0, min_open=True, max=1e4),
              default=None,
              help="Several cameras: the CMM's standard deviation per axis, um; refines "
                   "every pose and the sphere positions jointly (worth it when the CMM is "
                   "noisier than the images: docs/calibration.md).")
@pass_console
def calibrate(console: Console, session: Path, out: Path | None, method: str,
              rerun_path: Path | None, jobs: int, cmm_sigma_um: float | None) -> int:
    """Calibrate the camera to the CMM from a session folder (session.toml, camera.yaml,
    spheres.csv, images/); a session of several cameras calibrates each.

    Prints a table per image and the calibrated pose (--json: the calibration
    as JSON).  Bad rows (a missing or unreadable image, no sphere found) are
    listed, every one, and the rest calibrated; with fewer than 6 usable rows
    calibration.json (and the --rerun recording) is still written, with
    "status": "failed" (exit 1).  Several cameras: each camera's calibration,
    then the cameras' poses relative to each other with their uncertainty.
    """
    from cmmvision.calibration.pipeline import calibrate_session
    from cmmvision.calibration.result import write_calibration
    from cmmvision.calibration.session import load_session

    sess = load_session(session)
    if sess.cameras:
        return _calibrate_cameras(console, sess, out, method, rerun_path, jobs, cmm_sigma_um)
    if cmm_sigma_um is not None:
        from cmmvision.exceptions import InputError

        raise InputError("a session of one camera", where="--cmm-sigma-um",
                         expected="--cmm-sigma-um only with a session of several cameras "
                                  "(the joint refinement)")
    cal, meas = calibrate_session(sess, method, processes=jobs,
                                  progress=_progress(console, "images"))
    out_path = out if out is not None else sess.root / "calibration.json"
    write_calibration(cal, out_path)
    _warn_rows(console, sess, cal)
    if rerun_path is not None:
        _record(console, rerun_path, sess, cal, meas)
    if console.as_json:
        console.out(json.dumps(cal.to_json(out_path.parent)))
        if not cal:
            console.error(f"calibration failed: {getattr(cal, 'reason', '')}")
            return 1
        return 0
    return _print_calibration(console, cal, out_path)


def _warn_rows(console: Console, sess: Any, cal: Any) -> None:
    for o in cal.observations:  # every bad row, none left out
        if o.error:
            console.warn(f"{sess.points_path}: line {o.line}: {o.image}: {o.error}")
    for w in cal.warnings:
        console.warn(w)


def _record(console: Console, rerun_path: Path, sess: Any, cal: Any, meas: Any) -> None:
    from cmmvision.calibration.pipeline import record_calibration
    from cmmvision.viz.rerun_log import Recorder

    with Recorder.for_command("calibrate", rerun_path) as rec:
        record_calibration(rec, sess, cal, meas)
    console.info(f"recording: {rerun_path}")


def _print_calibration(console: Console, cal: Any, out_path: Path) -> int:
    """The per-image table and the pose (or why there is none); 0, or 1 when failed."""
    from cmmvision.calibration.result import FailedCalibration

    rows = []
    for o in cal.observations:
        res = None if o.residual_px is None else float((o.residual_px ** 2).sum() ** 0.5)
        rows.append([o.image, o.group, _fmt_px(o.center_px), res,
                     o.error or ("outlier" if o.outlier else "")])
    console.table(["image", "group", "center_px", "residual_px", "note"], rows)
    if isinstance(cal, FailedCalibration):
        console.out("")
        console.out(f"method {cal.method}: {len(cal.usable)}/{len(cal.observations)} images "
                    "usable; no calibration")
        console.out(f"wrote {out_path} (status failed)")
        who = f"camera {cal.camera_name}: " if cal.camera_name else ""
        console.error(f"{who}calibration failed: {cal.reason}")
        return 1
    e = cal.cmm2camera.euler_xyz_rad
    t = cal.cmm2camera.translation
    usable = len(cal.usable)
    console.out("")
    console.out(f"method {cal.method}: {usable}/{len(cal.observations)} images used, "
                f"{len(cal.outliers)} outlier(s)")
    fr = "-" if cal.reprojection_mean_um is None else f"{cal.reprojection_mean_um:.3f} um"
    console.out(f"F_RT {fr}   RMS {cal.reprojection_rms_px:.4f} px")
    console.out(f"euler_xyz_rad {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}   "
                f"translation_mm {t[0]:.3f} {t[1]:.3f} {t[2]:.3f}")
    if cal.stability is not None and cal.stability_paper is not None:
        console.out(f"stability ({len(cal.groups)} groups): rotation "
                    f"{cal.stability['rotation_rad']:.3e} rad, translation "
                    f"{cal.stability['translation_mm']:.4f} mm   (paper's figure: "
                    f"{cal.stability_paper['rotation']:.3e}, "
                    f"{cal.stability_paper['translation']:.4f})")
    console.out(f"wrote {out_path}")
    return 0


def _camera_session(sess: Any, name: str | None, default: str | None) -> Any:
    """The session of camera ``name`` (else ``default``, the calibration's) of a session of
    several cameras; a session of one camera as it is."""
    from cmmvision.exceptions import InputError

    if not sess.cameras:
        if name is not None:
            raise InputError(f"no camera {name!r}: the session has one camera",
                             file=sess.root, where="--camera",
                             expected="no --camera for a session of one camera")
        return sess
    names = sess.camera_names
    name = name or default
    if name is None:
        raise InputError(f"a session of several cameras ({', '.join(names)})", where="--camera",
                         expected="--camera NAME, or a calibration.json with its camera_name")
    for sub in sess.split():
        if sub.camera_name == name:
            return sub
    raise InputError(f"no camera {name!r} in the session", file=sess.root, where="--camera",
                     expected=f"one of {', '.join(names)}")


def camera_output(pattern: Path | None, root: Path, name: str, *, where: str = "--out",
                  default: str = "calibration_{camera}.json") -> Path:
    """Where one camera's file of a session of several goes (see ``calibrate --help``).

    ``pattern`` None: ``root/default``; a pattern with ``{camera}``: that, formatted;
    a folder (an existing one, or a path without a suffix): ``folder/default``.

    Raises
    ------
    InputError
        For a file name without ``{camera}`` (every camera would write to it).
    """
    from cmmvision.exceptions import InputError

    if pattern is None:
        return root / default.format(camera=name)
    text = str(pattern)
    if "{camera}" in text:
        return Path(text.replace("{camera}", name))
    if pattern.is_dir() or not pattern.suffix:
        return pattern / default.format(camera=name)
    raise InputError(f"one file name {text!r} for several cameras", where=where,
                     expected="a folder, or a pattern with {camera} such as "
                              "cal/{camera}.json (one file per camera)")


def _calibrate_cameras(console: Console, sess: Any, out: Path | None, method: str,
                       rerun_path: Path | None, jobs: int, cmm_sigma_um: float | None) -> int:
    """``calibrate`` on a session of several cameras."""
    from dataclasses import replace

    from cmmvision.calibration.multicam import refine_jointly, relative_poses, with_joint_pose
    from cmmvision.calibration.pipeline import calibrate_cameras
    from cmmvision.calibration.result import Calibration, write_calibration

    names = sess.camera_names
    paths = {n: camera_output(out, sess.root, n) for n in names}
    recordings = {}
    if rerun_path is not None:
        for n in names:
            recordings[n] = (Path(str(rerun_path).replace("{camera}", n))
                             if "{camera}" in str(rerun_path) else
                             rerun_path.with_name(f"{rerun_path.stem}_{n}{rerun_path.suffix}"))
    results = calibrate_cameras(sess, method, processes=jobs,
                                progress=_progress(console, "images"))
    ok = [(r.name, r.calibration) for r in results if isinstance(r.calibration, Calibration)]
    rel = relative_poses(ok)
    joined: dict[str, Calibration] = {}
    if cmm_sigma_um is not None and len(ok) >= 2:
        joint = refine_jointly(ok, cmm_sigma_um * 1e-3)
        joined = {n: with_joint_pose(c, joint, k) for k, (n, c) in enumerate(ok)}
        rel = [joint.relative(i, j) for i in range(len(ok)) for j in range(i + 1, len(ok))]
        console.info(f"joint refinement of {len(ok)} cameras and {len(joint.positions_mm)} "
                     f"sphere positions (CMM sigma {cmm_sigma_um:g} um)")
    elif cmm_sigma_um is not None:
        console.warn("--cmm-sigma-um: fewer than 2 cameras calibrated, no joint refinement")
    cals = {}
    for r in results:
        cal = joined.get(r.name, r.calibration)
        if isinstance(cal, Calibration):
            cal = replace(cal, relative_poses=[p.to_json() for p in rel
                                               if r.name in (p.frm, p.to)])
        cals[r.name] = cal
        write_calibration(cal, paths[r.name])
        _warn_rows(console, r.session, cal)
        if r.name in recordings:
            _record(console, recordings[r.name], r.session, cal, r.measurements)
    failed = [n for n in names if not cals[n]]
    if console.as_json:
        console.out(json.dumps({
            "cameras": [{"camera_name": n, "file": str(paths[n]),
                         "calibration": cals[n].to_json(paths[n].parent)} for n in names],
            "relative_poses": [p.to_json() for p in rel]}))
        for n in failed:
            console.error(f"camera {n}: calibration failed: "
                          f"{getattr(cals[n], 'reason', '')}")
        return 1 if failed else 0
    for n in names:
        console.out(f"== camera {n}")
        _print_calibration(console, cals[n], paths[n])
        console.out("")
    if rel:
        console.out("relative poses (from -> to: rotation, baseline between the camera "
                    "centres, standard deviations from both cameras' covariances):")
        rows = []
        for p in rel:
            std = p.std
            rows.append([f"{p.frm} -> {p.to}", f"{p.rotation_deg:.4f}", f"{p.baseline_mm:.3f}",
                         "-" if p.baseline_std_mm is None else f"{p.baseline_std_mm:.4f}",
                         "-" if std is None else f"{1e6 * float(np.max(std[:3])):.1f}",
                         "-" if std is None else f"{1e3 * float(np.max(std[3:])):.1f}"])
        console.table(["cameras", "rotation_deg", "baseline_mm", "baseline_std_mm",
                       "max_angle_std_urad", "max_translation_std_um"], rows)
    for n in names:
        console.out(f"camera {n}: wrote {paths[n]}"
                    + (" (status failed)" if not cals[n] else ""))
    return 1 if failed else 0


CHECK_EPILOG = """\b
Prints the verdict line (PASS, WARN or FAIL and the figures; WARN lines on
stderr); --json prints the JSON report instead (the same object --out writes);
--junit writes it as JUnit XML for CI. A pose change is judged against its
uncertainty (docs/check.md). Too few usable images (a camera that no longer
sees the sphere) is a FAIL, with its report.

""" + exit_codes("pass (or warn): no figure beyond its limit",
                 "fail: a figure beyond its limit, or too few usable images "
                 "(the verdict names it)")


@click.command(epilog=CHECK_EPILOG)
@click.argument("session", type=click.Path(path_type=Path))
@click.option("--calibration", "calibration_path", type=click.Path(path_type=Path),
              required=True, help="The calibration.json to check against.")
@click.option("--max-reprojection-um", type=click.FloatRange(min=0, min_open=True),
              default=None,
              help="Fail when the mean reprojection distance (F_RT) exceeds this, um.")
@click.option("--max-reprojection-px", type=click.FloatRange(min=0, min_open=True),
              default=None, help="Fail when the RMS reprojection distance exceeds this, px.")
@click.option("--max-pose-change-mm", type=click.FloatRange(min=0, min_open=True),
              default=None,
              help="Fail when a point of the working volume significantly moves more than "
                   "this, mm.")
@click.option("--max-rotation-deg", type=click.FloatRange(min=0, min_open=True),
              default=None, help="Fail when the camera significantly turns more than this, deg.")
@click.option("--max-image-residual-px", type=click.FloatRange(min=0, min_open=True),
              default=None,
              help="Fail when one image's reprojection distance exceeds this, px.")
@click.option("--min-usable-images", type=click.IntRange(min=6), default=None,
              help="Fail with fewer usable images (default 6).")
@click.option("--config", "config_path", type=click.Path(path_type=Path), default=None,
              help="A check file (TOML) with the thresholds (see calibration/checks/).")
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="The main output: write the JSON report to this file.")
@deprecated_option("--json-out", "json_out", "--out", type=click.Path(path_type=Path),
                   default=None)
@click.option("--junit", "junit", type=click.Path(path_type=Path), default=None,
              help="Also write the report as JUnit XML (one test case per figure).")
@click.option("--method", type=click.Choice(METHODS), default=None,
              help="Centre-image method (default: the calibration's).")
@click.option("--camera", "camera_name", default=None,
              help="A session of several cameras: the camera to check (default: the "
                   "calibration's camera_name).")
@pass_console
def check(console: Console, session: Path, calibration_path: Path,
          max_reprojection_um: float | None, max_reprojection_px: float | None,
          max_pose_change_mm: float | None, max_rotation_deg: float | None,
          max_image_residual_px: float | None, min_usable_images: int | None,
          config_path: Path | None, out: Path | None, json_out: Path | None,
          junit: Path | None, method: str | None, camera_name: str | None) -> int:
    """Re-measure SESSION against an existing calibration: has the camera moved?

    A session of several cameras is checked for one camera: --camera NAME, or the
    calibration's own camera (its camera_name)."""
    from cmmvision.calibration.check import CheckLimits, load_limits, run_check
    from cmmvision.calibration.result import load_calibration
    from cmmvision.calibration.session import load_session
    from cmmvision.fileio import atomic_write

    out = merge_alias(out, json_out, "--out", "--json-out")
    limits = load_limits(config_path) if config_path is not None else CheckLimits()
    limits = limits.override(max_reprojection_um=max_reprojection_um,
                             max_reprojection_px=max_reprojection_px,
                             max_pose_change_mm=max_pose_change_mm,
                             max_rotation_deg=max_rotation_deg,
                             max_image_residual_px=max_image_residual_px,
                             min_usable_images=min_usable_images)
    cal = load_calibration(calibration_path)
    sess = _camera_session(load_session(session), camera_name, cal.camera_name)
    inputs = {"session": str(sess.root.resolve()),
              "calibration": str(calibration_path.resolve()),
              "config": None if config_path is None else str(config_path.resolve())}
    report = run_check(sess, cal, limits, method=method,
                       progress=_progress(console, "images"), inputs=inputs)
    if out is not None:
        atomic_write(out, json.dumps(report.to_json(), indent=1) + "\n", where="--out")
    if junit is not None:
        atomic_write(junit, report.to_junit(), where="--junit")
    for w in report.warnings:
        console.warn(w)
    if console.as_json:
        console.json(report.to_json())
    else:
        console.out(report.verdict)
    return 0 if report.passed else 1
