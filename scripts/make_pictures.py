"""Generate the README pictures into docs/images/ (small PNGs, checked in).

    .venv/bin/python scripts/make_pictures.py [--out docs/images]

* ``distortion-map.png``: the paper's figure 7, the sensor distance between a
  sphere's ellipse centre and the image of its centre over the field
  (:func:`cmmvision.sim.distortion.distortion_map`, 20 mm sphere 1500 mm away,
  8 mm lens).
* ``calibration-residuals.png``: the demo's calibration (the workspace camera,
  4 x 10 sphere images): each centre image on the sensor with its residual
  vector magnified, and the histogram of residual lengths.
* ``demo-cell.png``: the workspace camera's view of the demo's true cell, with
  what the system made of it: the tracked fixture marker, the unknown region
  (the clamp the CAD scene lacks), the CAD objects' outlines at their world
  poses and the program's moves as checked by the guard (green clear, orange
  warn, red refused), projected with the calibrated camera.

Drawn with OpenCV only.  Runs the demo once (about a minute) into a temporary
folder.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cmmvision.calibration.result import load_calibration  # noqa: E402
from cmmvision.demo import _Camera, demo_cell, run_demo  # noqa: E402
from cmmvision.sim.distortion import distortion_map, draw_map_png  # noqa: E402
from cmmvision.tracking.tracker import WorkspaceTracker  # noqa: E402
from cmmvision.viz.rerun_log import Recorder  # noqa: E402

FONT = cv2.FONT_HERSHEY_SIMPLEX
BGR = {"clear": (75, 180, 60), "warn": (0, 180, 255), "collision": (75, 25, 230),
       "marker": (255, 255, 0), "unknown": (180, 105, 255), "cad": (230, 230, 230)}


def _write(path: Path, img: np.ndarray) -> None:
    cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"{path}: {img.shape[1]}x{img.shape[0]}, {path.stat().st_size / 1024:.0f} kB")


def distortion_picture(out: Path) -> None:
    m = distortion_map(20.0, 1500.0, 8.0, fov_deg=45.0, step_deg=1.0)
    img = draw_map_png(m)
    cv2.putText(img, "ellipse centre vs centre image (um), 20 mm sphere at 1500 mm, f = 8 mm",
                (10, 25), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    _write(out / "distortion-map.png", img)


def residual_picture(out: Path, demo_out: Path) -> None:
    cal = load_calibration(demo_out / "calibration.json")
    cam = cal.camera
    scale = 0.5
    w, h = int(cam.width * scale), int(cam.height * scale)
    hist_h = 180
    img = np.full((h + hist_h + 60, w + 40, 3), 255, np.uint8)
    ox, oy = 20, 40
    cv2.rectangle(img, (ox, oy), (ox + w, oy + h), (0, 0, 0), 1)
    mag = 2000.0
    lengths = []
    for o in cal.usable:
        c = np.asarray(o.center_px, dtype=np.float64)
        r = np.asarray(o.residual_px, dtype=np.float64)
        lengths.append(float(np.linalg.norm(r)))
        p0 = (int(ox + c[0] * scale), int(oy + c[1] * scale))
        p1 = (int(ox + (c[0] + mag * r[0]) * scale), int(oy + (c[1] + mag * r[1]) * scale))
        cv2.circle(img, p0, 3, (60, 60, 60), -1, cv2.LINE_AA)
        cv2.arrowedLine(img, p0, p1, BGR["collision"], 1, cv2.LINE_AA, tipLength=0.2)
    f_rt = cal.reprojection_mean_um or float("nan")
    cv2.putText(img, f"calibration residuals x{mag:.0f} on the sensor: {len(lengths)} images, "
                     f"F_RT {f_rt:.3f} um, RMS {cal.reprojection_rms_px:.4f} px",
                (ox, 25), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    # histogram of residual lengths
    top = oy + h + 30
    bins = np.linspace(0.0, max(lengths) * 1.05, 21)
    counts, _ = np.histogram(lengths, bins)
    bw = w / len(counts)
    for i, n in enumerate(counts):
        bh = int((hist_h - 30) * n / max(counts.max(), 1))
        x0 = int(ox + i * bw)
        cv2.rectangle(img, (x0, top + hist_h - 30 - bh), (int(x0 + bw) - 2, top + hist_h - 30),
                      (200, 130, 70), -1)
    cv2.line(img, (ox, top + hist_h - 30), (ox + w, top + hist_h - 30), (0, 0, 0), 1)
    cv2.putText(img, "0", (ox, top + hist_h - 12), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{bins[-1]:.3f} px", (ox + w - 70, top + hist_h - 12), FONT, 0.45,
                (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "residual length", (ox + w // 2 - 60, top + hist_h - 12), FONT, 0.45,
                (0, 0, 0), 1, cv2.LINE_AA)
    _write(out / "calibration-residuals.png", img)


def _project(cal: object, pts: np.ndarray) -> np.ndarray:
    cam = cal.camera  # type: ignore[attr-defined]
    x_cam = cal.cmm2camera.apply(pts)  # type: ignore[attr-defined]
    return np.asarray(cam.project(x_cam), dtype=np.float64)


def cell_picture(out: Path, demo_out: Path) -> None:
    cell = demo_cell()
    cal = load_calibration(demo_out / "calibration.json")
    camera = _Camera(cell, seed=3)
    home = np.array([0.0, 0.0, 810.0])
    tracker = WorkspaceTracker(cell.scene, cal, reference_image=camera.empty(home))
    frame = camera.frame(home)
    report = tracker.process(frame, machine_pivot_mm=home)
    img = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    # CAD objects at their world poses (the fixture where its marker says), silhouette edges
    for o in cell.scene.objects:
        pose = tracker.current_pose(o.name)
        v = pose.apply(o.mesh.vertices)
        px = _project(cal, v)
        hull = cv2.convexHull(px.astype(np.float32))
        cv2.polylines(img, [hull.astype(np.int32)], True, BGR["cad"], 1, cv2.LINE_AA)
    for obs in report.objects:
        if obs.detected and obs.corners_px is not None:
            cv2.polylines(img, [obs.corners_px.astype(np.int32)], True, BGR["marker"], 2,
                          cv2.LINE_AA)
    for r in report.seen_unknown:
        x0, y0, x1, y1 = r.bbox_px
        cv2.rectangle(img, (x0, y0), (x1, y1), BGR["unknown"], 2, cv2.LINE_AA)
        cv2.putText(img, "unknown-1 (clamp not in CAD)", (x0 - 60, y1 + 22), FONT, 0.6,
                    BGR["unknown"], 2, cv2.LINE_AA)
    records = [json.loads(x) for x in (demo_out / "guard-log.jsonl").read_text().splitlines()]
    for rec in records:
        if "from_mm" not in rec or "to_mm" not in rec:
            continue
        a, b = np.array(rec["from_mm"]), np.array(rec["to_mm"])
        seg = a + np.linspace(0.0, 1.0, 30)[:, None] * (b - a)
        px = _project(cal, seg).astype(np.int32)
        status = rec["status"] if rec["allowed"] else "collision"
        cv2.polylines(img, [px], False, BGR.get(status, BGR["clear"]),
                      3 if status == "collision" else 2, cv2.LINE_AA)
    cv2.putText(img, "demo cell seen by the workspace camera: marker (cyan), unknown region "
                     "(pink), moves clear (green) / refused (red)", (15, 30), FONT, 0.6,
                (255, 255, 255), 2, cv2.LINE_AA)
    small = cv2.resize(img, (800, 640), interpolation=cv2.INTER_AREA)
    _write(out / "demo-cell.png", small)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images")
    ap.add_argument("--demo-out", type=Path, default=None,
                    help="Use an existing demo output folder instead of running the demo.")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    distortion_picture(args.out)
    with tempfile.TemporaryDirectory() as tmp:
        demo_out = args.demo_out
        if demo_out is None:
            demo_out = Path(tmp) / "demo"
            run_demo(demo_out, recorder=Recorder.disabled())
        residual_picture(args.out, demo_out)
        cell_picture(args.out, demo_out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
