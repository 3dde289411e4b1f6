"""``cmmvision calibrate`` and ``cmmvision check``: validate, delegate, print."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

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
--json prints calibration.json's content (the same object --out writes).

""" + exit_codes("calibrated; calibration.json written (\"status\": \"ok\")",
                 "calibration failed: fewer than 6 usable images or no pose; calibration.json "
                 "is written all the same (\"status\": \"failed\", every row with its error)")


@click.command(epilog=CALIBRATE_EPILOG)
@click.argument("session", type=click.Path(path_type=Path))
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="The main output: calibration.json (default SESSION/calibration.json).")
@click.option("--method", type=click.Choice(METHODS), default=DEFAULT_METHOD, show_default=True,
              help="Centre-image method.")
@click.option("--rerun", "rerun_path", type=click.Path(path_type=Path), default=None,
              help="Save a Rerun recording (.rrd) of images, fits and the 3D scene.")
@click.option("--jobs", type=click.IntRange(1, 64), default=1, show_default=True,
              help="Processes measuring images in parallel.")
@pass_console
def calibrate(console: Console, session: Path, out: Path | None, method: str,
              rerun_path: Path | None, jobs: int) -> int:
    """Calibrate the camera to the CMM from a session folder (session.toml, camera.yaml,
    spheres.csv, images/).

    Prints a table per image and the calibrated pose (--json: the calibration
    as JSON).  Bad rows (a missing or unreadable image, no sphere found) are
    listed, every one, and the rest calibrated; with fewer than 6 usable rows
    calibration.json (and the --rerun recording) is still written, with
    "status": "failed" (exit 1).
    """
    from cmmvision.calibration.pipeline import calibrate_session, record_calibration
    from cmmvision.calibration.result import FailedCalibration, write_calibration
    from cmmvision.calibration.session import load_session

    sess = load_session(session)
    cal, meas = calibrate_session(sess, method, processes=jobs,
                                  progress=_progress(console, "images"))
    out_path = out if out is not None else sess.root / "calibration.json"
    write_calibration(cal, out_path)
    for o in cal.observations:  # every bad row, none left out
        if o.error:
            console.warn(f"{sess.points_path}: line {o.line}: {o.image}: {o.error}")
    for w in cal.warnings:
        console.warn(w)
    if rerun_path is not None:
        from cmmvision.viz.rerun_log import Recorder

        with Recorder.for_command("calibrate", rerun_path) as rec:
            record_calibration(rec, sess, cal, meas)
        console.info(f"recording: {rerun_path}")
    if console.as_json:
        console.out(json.dumps(cal.to_json(out_path.parent)))
        if isinstance(cal, FailedCalibration):
            console.error(f"calibration failed: {cal.reason}")
            return 1
        return 0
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
        console.error(f"calibration failed: {cal.reason}")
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
@pass_console
def check(console: Console, session: Path, calibration_path: Path,
          max_reprojection_um: float | None, max_reprojection_px: float | None,
          max_pose_change_mm: float | None, max_rotation_deg: float | None,
          max_image_residual_px: float | None, min_usable_images: int | None,
          config_path: Path | None, out: Path | None, json_out: Path | None,
          junit: Path | None, method: str | None) -> int:
    """Re-measure SESSION against an existing calibration: has the camera moved?"""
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
    sess = load_session(session)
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
