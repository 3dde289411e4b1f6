"""``cmmvision track --camera NAME=calibration.json ...``: the multi-camera form.

Without ``--camera`` (and without ``--calibration``) the scene's ``[[camera]]``
tables name the cameras, their calibrations and references (``--reference
NAME=...`` overrides one); ``--images NAME=DIR`` still gives each camera's frames.

docs/formats/track-report.md: one JSON line per frame (the file name the cameras'
folders share), its poses and unknown boxes from all cameras together, then the
summary line; the exit codes of the one-camera form.  A frame missing from a
camera's folder is tracked without that camera (it rules nothing out) and its
line says ``"cameras_missing"``.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

from cmmvision.cli.console import Console
from cmmvision.cli.track import count_report
from cmmvision.exceptions import InputError
from cmmvision.fileio import atomic_open, read_grey

IMAGE_SUFFIXES = {".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm"}


def named_values(values: tuple[str, ...], option: str, what: str) -> dict[str, str]:
    """``NAME=VALUE`` options as a dict (each name once)."""
    out: dict[str, str] = {}
    for raw in values:
        name, sep, value = raw.partition("=")
        if not sep or not name or not value:
            raise InputError(f"bad value {raw!r}", where=option, expected=f"NAME={what}")
        if name in out:
            raise InputError(f"camera {name!r} given twice", where=option,
                             expected="each camera once")
        out[name] = value
    return out


def _frames(folders: dict[str, Path]) -> dict[str, dict[str, Path]]:
    """Frame name -> camera -> file, over every camera's folder."""
    frames: dict[str, dict[str, Path]] = {}
    for cam, folder in folders.items():
        if not folder.is_dir():
            raise InputError("not a folder", file=folder, where=f"--images {cam}=",
                             expected="a folder of this camera's images")
        found = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not found:
            raise InputError("no images in the folder", file=folder,
                             expected="PNG/TIFF/JPEG files")
        for p in found:
            frames.setdefault(p.name, {})[cam] = p
    return dict(sorted(frames.items()))


def run_multi(console: Console, scene_path: Path, cameras: tuple[str, ...],
              images: tuple[Path, ...], references: tuple[str, ...], out: Path | None,
              rerun: Path | None) -> int:
    """The multi-camera ``track``; returns the exit code."""
    from cmmvision.calibration.result import load_calibration
    from cmmvision.collision.scene import load_scene
    from cmmvision.tracking.multiview import MultiCameraTracker

    sc = load_scene(scene_path)
    cals_raw = named_values(cameras, "--camera", "calibration.json")
    refs_raw = named_values(references, "--reference", "EMPTY.png")
    if not cals_raw:  # the scene's [[camera]] entries, their references unless given
        from cmmvision.calibration.cameras import load_scene_cameras

        declared = load_scene_cameras(sc)
        if not declared:
            raise InputError("no camera given", where="--calibration",
                             expected="--calibration calibration.json, --camera "
                                      "NAME=calibration.json per camera, or [[camera]] "
                                      "tables in the scene")
        cals_raw = {c.name: str(c.calibration_path) for c in declared}
        for c in declared:
            if c.reference is not None and c.name not in refs_raw:
                refs_raw[c.name] = str(c.reference)
    dirs_raw = named_values(tuple(str(p) for p in images), "--images", "DIR")
    for option, given in (("--images", dirs_raw), ("--reference", refs_raw)):
        extra = sorted(set(given) - set(cals_raw))
        if extra:
            raise InputError(f"no --camera {extra[0]}=...", where=option,
                             expected=f"one of the cameras ({', '.join(cals_raw)})")
    missing = sorted(set(cals_raw) - set(dirs_raw))
    if missing:
        raise InputError(f"no images for camera {missing[0]!r}", where="--images",
                         expected=f"--images {missing[0]}=DIR")
    cals = {n: load_calibration(Path(p)) for n, p in cals_raw.items()}
    refs = {}
    for name, p in refs_raw.items():
        img = read_grey(Path(p), where=f"--reference {name}=")
        cam = cals[name].camera
        if img.shape != (cam.height, cam.width):
            raise InputError(f"image is {img.shape[1]}x{img.shape[0]}", file=Path(p),
                             where=f"--reference {name}=",
                             expected=f"{cam.width}x{cam.height} like camera {name!r}")
        refs[name] = img
    frames = _frames({n: Path(d) for n, d in dirs_raw.items()})
    checked = len(refs) == len(cals)
    if refs and not checked:
        console.info("unknown objects are looked for only with a --reference for every "
                     "camera")
    if not refs:
        console.info("no --reference images: unknown objects are not looked for")
    if rerun is not None:
        console.info("--rerun records the one-camera form only; not written")
    tracker = MultiCameraTracker(sc, cals, refs if checked else None)
    max_dev = tracker.max_deviation_mm
    counts = {"images": 0, "detected": 0, "missing": 0, "deviating": 0, "unknown": 0}
    try:
        with contextlib.ExitStack() as stack:
            sink = None if out is None else stack.enter_context(atomic_open(out, where="--out"))
            for name, files in console.progress(frames.items(), total=len(frames),
                                                desc="frames"):
                imgs = {}
                for cam_name, path in files.items():
                    img = read_grey(path)
                    cam = cals[cam_name].camera
                    if img.shape != (cam.height, cam.width):
                        raise InputError(f"image is {img.shape[1]}x{img.shape[0]}", file=path,
                                         expected=f"{cam.width}x{cam.height} like camera "
                                                  f"{cam_name!r}")
                    imgs[cam_name] = img
                tracker.reset()  # still frames are independent
                report = tracker.process(imgs)
                line: dict[str, Any] = report.to_json(name)
                absent = [c for c in cals if c not in files]
                if absent:
                    line["cameras_missing"] = absent
                for u, region in zip(line["unknown"], report.seen_unknown, strict=True):
                    u["volume_mm3"] = round(region.volume_mm3, 1)
                count_report(counts, report, max_dev)
                text = json.dumps(line, separators=(", ", ": "))
                if console.as_json:
                    console.out(text)
                else:
                    _print_frame(console, line, max_dev)
                if sink is not None:
                    sink.write(text + "\n")
            ok = counts["missing"] == 0 and counts["deviating"] == 0 and counts["unknown"] == 0
            summary = {"summary": True, **counts, "max_deviation_mm": max_dev,
                       "unknown_checked": checked, "cameras": list(cals), "ok": ok}
            text = json.dumps(summary, separators=(", ", ": "))
            if console.as_json:
                console.out(text)
            else:
                console.out(f"{counts['images']} frame(s) from {len(cals)} cameras: "
                            f"{counts['detected']} detected, {counts['missing']} missing, "
                            f"{counts['deviating']} beyond {max_dev:g} mm, "
                            f"{counts['unknown']} unknown"
                            + ("" if checked else " (not looked for)")
                            + (": ok" if ok else ": NOT OK"))
            if sink is not None:
                sink.write(text + "\n")
    finally:
        tracker.close()
    return 0 if ok else 1


def _print_frame(console: Console, line: dict[str, Any], max_dev_mm: float) -> None:
    from cmmvision.cli.track import _print_image

    _print_image(console, line, max_dev_mm)
    for o in line["objects"]:
        if o["detected"] and o.get("cameras"):
            console.out(f"{line['image']}: {o['name']}: seen by {', '.join(o['cameras'])}")
    if line.get("cameras_missing"):
        console.out(f"{line['image']}: no image from {', '.join(line['cameras_missing'])}")
