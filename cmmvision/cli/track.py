"""``cmmvision track``: where the scene's objects really are, and what else is there.

docs/formats/track-report.md: one JSON line per image, then a summary line; exit 0 when
every marker-tracked object was found within ``[tracking] max_deviation_mm`` of
its nominal pose and nothing unknown was seen, 1 otherwise, 2 for bad input.

``deviation_mm`` is the largest distance any point of the object moved from its
nominal pose (so a fixture turned in place is a deviation too), computed over the
vertices of its convex hull; ``deviation_deg`` the angle it turned.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

import click

from cmmvision.cli import exit_codes, pass_console
from cmmvision.cli.console import Console
from cmmvision.exceptions import InputError
from cmmvision.fileio import atomic_open, read_grey

IMAGE_SUFFIXES = {".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm"}


def _image_list(items: tuple[Path, ...]) -> list[Path]:
    out: list[Path] = []
    for p in items:
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise InputError("no images in the folder", file=p,
                                 expected="PNG/TIFF/JPEG files")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise InputError("file not found", file=p, where="--images",
                             expected="an image file or a folder of images")
    if not out:
        raise InputError("no images given", where="--images", expected="DIR or FILE...")
    return out


TRACK_EPILOG = """\b
Prints one text line per image and object, then a summary line; --json prints
the report instead: one JSON line per image, then a summary line (the same
lines --out writes).

""" + exit_codes("every tracked object within [tracking] max_deviation_mm of "
                 "nominal, nothing unknown seen",
                 "an object missing or moved beyond max_deviation_mm, or an unknown object")


@click.command(epilog=TRACK_EPILOG)
@click.argument("scene", type=click.Path(path_type=Path))
@click.argument("more_images", nargs=-1, type=click.Path(path_type=Path))
@click.option("--calibration", "calibration_path", type=click.Path(path_type=Path),
              default=None, help="calibration.json (its camera.yaml is found beside it).")
@click.option("--camera", "cameras", multiple=True, metavar="NAME=calibration.json",
              help="Several cameras: one per camera (then --images NAME=DIR and "
                   "--reference NAME=EMPTY.png name it too).")
@click.option("--images", "images", type=click.Path(path_type=Path), multiple=True,
              help="An image folder or image files (more may follow as arguments); with "
                   "--camera, NAME=DIR per camera, the frames' files named alike.")
@click.option("--reference", "references", multiple=True,
              help="An image of the empty table from the same camera (finds unknown "
                   "objects); with --camera, NAME=EMPTY.png per camera.")
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="The main output: write the report (JSON lines) to this file.")
@click.option("--rerun", "rerun", type=click.Path(path_type=Path), default=None,
              help="Save a Rerun recording (.rrd): each image with its marker outlines and "
                   "unknown regions, the scene with the objects where their markers put them.")
@pass_console
def track(console: Console, scene: Path, more_images: tuple[Path, ...],
          calibration_path: Path | None, cameras: tuple[str, ...], images: tuple[Path, ...],
          references: tuple[str, ...], out: Path | None, rerun: Path | None) -> int:
    """Find the scene's marker-tracked objects and unknown obstacles in still images."""
    if cameras or calibration_path is None:
        if calibration_path is not None:
            raise InputError("--calibration with --camera", where="--calibration",
                             expected="one camera (--calibration) or several (--camera)")
        if more_images:
            raise InputError("image arguments with several cameras", where="IMAGES",
                             expected="--images NAME=DIR per camera")
        from cmmvision.cli.track_multi import run_multi

        return run_multi(console, scene, cameras, images, references, out, rerun)
    if len(references) > 1:
        raise InputError("--reference given more than once", where="--reference",
                         expected="one empty-table image (or --camera for several cameras)")
    reference = Path(references[0]) if references else None
    from cmmvision.calibration.result import load_calibration
    from cmmvision.collision.scene import load_scene
    from cmmvision.tracking.tracker import WorkspaceTracker

    files = _image_list(tuple(images) + tuple(more_images))
    sc = load_scene(scene)
    cal = load_calibration(calibration_path)
    cam = cal.camera
    size = f"{cam.width}x{cam.height}"
    ref_img = None
    if reference is not None:
        ref_img = read_grey(reference, where="--reference")
        if ref_img.shape != (cam.height, cam.width):
            raise InputError(f"image is {ref_img.shape[1]}x{ref_img.shape[0]}", file=reference,
                             where="--reference", expected=f"{size} like the camera")
    tracker = WorkspaceTracker(sc, cal, reference_image=ref_img)
    if not tracker.tracked_names:
        console.info("the scene has no marker-tracked objects")
    if ref_img is None:
        console.info("no --reference image: unknown objects are not looked for")
    max_dev = tracker.max_deviation_mm
    counts = {"images": 0, "detected": 0, "missing": 0, "deviating": 0, "unknown": 0}
    with contextlib.ExitStack() as stack:
        # the report file appears whole when the run ends (fileio.atomic_open)
        sink = None if out is None else stack.enter_context(atomic_open(out, where="--out"))
        rec = stack.enter_context(_recorder(rerun, sc, cal))
        for index, path in enumerate(console.progress(files, total=len(files), desc="images")):
            img = read_grey(path)
            if img.shape != (cam.height, cam.width):
                raise InputError(f"image is {img.shape[1]}x{img.shape[0]}", file=path,
                                 expected=f"{size} like the camera")
            tracker.reset()  # still images are independent: no hysteresis between them
            report = tracker.process(img)
            line: dict[str, Any] = report.to_json(path.as_posix())
            _record_image(rec, index, img, report, line)
            count_report(counts, report, max_dev)
            text = json.dumps(line, separators=(", ", ": "))
            if console.as_json:
                console.out(text)
            else:
                _print_image(console, line, max_dev)
            if sink is not None:
                sink.write(text + "\n")
        ok = counts["missing"] == 0 and counts["deviating"] == 0 and counts["unknown"] == 0
        summary = {"summary": True, **counts, "max_deviation_mm": max_dev,
                   "unknown_checked": ref_img is not None, "ok": ok}
        text = json.dumps(summary, separators=(", ", ": "))
        if console.as_json:
            console.out(text)
        else:
            console.out(f"{counts['images']} image(s): {counts['detected']} detected, "
                        f"{counts['missing']} missing, {counts['deviating']} beyond "
                        f"{max_dev:g} mm, {counts['unknown']} unknown"
                        + ("" if ref_img is not None else " (not looked for)")
                        + (": ok" if ok else ": NOT OK"))
        if sink is not None:
            sink.write(text + "\n")
    return 0 if ok else 1


def _recorder(rerun: Path | None, scene: Any, cal: Any) -> Any:
    """The track recording (disabled without --rerun): the table, the scene's objects at
    their nominal poses and the calibrated camera, all static."""
    from cmmvision.viz.rerun_log import Recorder

    rec = Recorder.for_command("track", rerun)
    if rec.enabled:
        from cmmvision.collision.world import World
        from cmmvision.viz import paths
        from cmmvision.viz.rerun_log import log_objects, log_table

        world = World.from_scene(scene)
        log_table(rec, world)
        log_objects(rec, world.objects)
        cam = cal.camera
        c2w = cal.cmm2camera.inverse()
        rec.transform(paths.CAMERA, c2w.rotation, c2w.translation, static=True)
        rec.pinhole(paths.CAMERA_IMAGE, cam.matrix, cam.width, cam.height,
                    image_plane_distance=150.0)
    return rec


def _record_image(rec: Any, index: int, img: Any, report: Any, line: dict[str, Any]) -> None:
    """One image on the ``frame`` timeline: the image, what the tracker saw on it, the
    moved objects, and one event per object and unknown region."""
    if not rec.enabled:
        return
    from cmmvision.viz import paths
    from cmmvision.viz.rerun_log import log_detections, log_event

    rec.set_time(paths.FRAME, sequence=index)
    rec.image(paths.CAMERA_IMAGE, img, jpeg_quality=85)
    log_detections(rec, report)
    name = line.get("image", "-")
    for o in line["objects"]:
        if o["detected"]:
            log_event(rec, f"{name}: {o['name']}: {o['deviation_mm']:.3f} mm / "
                           f"{o['deviation_deg']:.3f} deg from nominal")
        else:
            log_event(rec, f"{name}: {o['name']}: not found ({o.get('why', 'not detected')})",
                      level="WARN")
    for u in line["unknown"]:
        lo, hi = u["aabb_mm"]
        log_event(rec, f"{name}: unknown object in the box {_xyz(lo)} .. {_xyz(hi)} mm",
                  level="WARN")


def count_report(counts: dict[str, int], report: Any, max_dev_mm: float) -> None:
    """Add one frame's report to the summary counts (images, detected, deviating, missing,
    unknown), as the one-camera and the several-camera forms of ``track`` count them."""
    counts["images"] += 1
    for o in report.objects:
        if o.detected:
            counts["detected"] += 1
            counts["deviating"] += int((o.deviation_mm or 0.0) > max_dev_mm)
        else:
            counts["missing"] += 1
    counts["unknown"] += len(report.seen_unknown)


def _print_image(console: Console, line: dict[str, Any], max_dev_mm: float) -> None:
    """The text lines of one image's report."""
    name = line.get("image", "-")
    for o in line["objects"]:
        if not o["detected"]:
            console.out(f"{name}: {o['name']}: not found ({o.get('why', 'not detected')})")
            continue
        t = o["translation_mm"]
        flag = "  BEYOND LIMIT" if o["deviation_mm"] > max_dev_mm else ""
        console.out(f"{name}: {o['name']}: at ({t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f}) mm, "
                    f"{o['deviation_mm']:.3f} mm / {o['deviation_deg']:.3f} deg from "
                    f"nominal{flag}")
    for u in line["unknown"]:
        lo, hi = u["aabb_mm"]
        console.out(f"{name}: unknown object ({u['pixels']} px) in the box "
                    f"{_xyz(lo)} .. {_xyz(hi)} mm")


def _xyz(v: list[float]) -> str:
    return "(" + ", ".join(f"{x:.1f}" for x in v) + ")"
