"""``cmmvision simulate``: synthetic sessions, sphere images and the projection-error map."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import click

from cmmvision.cli import exit_codes, pass_console
from cmmvision.cli.console import Console
from cmmvision.cli.options import xyz
from cmmvision.exceptions import InputError
from cmmvision.fileio import atomic_write_image


@click.group(epilog=exit_codes("written"))
def simulate() -> None:
    """Simulate sphere images, calibration sessions with truth, and error maps."""


@simulate.command("session", epilog="""\b
Prints one line saying what was written; --json prints it as an object
{"session", "images", "groups", "bad_rows", "preset", "seed"} (and "cameras",
their names, for a preset of several cameras).

""" + exit_codes("the session was written"))
@click.option("--preset", default="paper", show_default=True,
              help="Built-in preset (paper, wide, noisy, defocus, blur) or a path to a "
                   "preset .toml file.")
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Session folder to write (new, empty, or an earlier simulated session).")
@click.option("--seed", type=int, default=None, help="Random seed (default: the preset's).")
@click.option("--groups", type=click.IntRange(min=1), default=None,
              help="Number of groups (default: the preset's).")
@click.option("--positions", type=click.IntRange(min=1), default=None,
              help="Good positions per group (default: the preset's).")
@pass_console
def session(console: Console, preset: str, out_dir: Path, seed: int | None,
            groups: int | None, positions: int | None) -> int:
    """Write a calibration session (session.toml, camera.yaml, spheres.csv, images/)
    plus truth.json."""
    from cmmvision.sim.sessions import load_preset, simulate_session

    p = load_preset(preset)
    out = simulate_session(p, out_dir, seed=seed, groups=groups, positions=positions,
                           progress=console.progress)
    from cmmvision.calibration.session import load_truth

    truth = load_truth(out)
    n_obs, n_bad = len(truth.observations), len(truth.bad_rows)
    cams = list(truth.cameras)
    if console.as_json:
        console.json({"session": str(out), "images": n_obs + n_bad,
                      "groups": truth.extra["groups"], "bad_rows": n_bad, "preset": p.name,
                      "seed": truth.extra["seed"], **({"cameras": cams} if cams else {})})
    else:
        who = f" from {len(cams)} cameras ({', '.join(cams)})" if cams else ""
        console.out(f"{out}: {n_obs + n_bad} images{who} in {truth.extra['groups']} groups "
                    f"({n_bad} bad rows), preset {p.name}, seed {truth.extra['seed']}")
    return 0


@simulate.command("presets", epilog="""\b
Prints a table; --json prints a list of objects {"name", "groups",
"positions", "focal_mm", "description"}.

""" + exit_codes("listed"))
@pass_console
def presets(console: Console) -> int:
    """List the built-in presets (calibration/presets/*.toml)."""
    from cmmvision.sim.sessions import PRESETS_DIR, list_presets, load_preset

    rows = []
    items = []
    for name in list_presets():
        p = load_preset(name)
        rows.append((name, f"{p.groups}x{p.positions}", f"{p.camera.focal_mm:g} mm",
                     p.description))
        items.append({"name": name, "groups": p.groups, "positions": p.positions,
                      "focal_mm": p.camera.focal_mm, "description": p.description})
    if console.as_json:
        console.json(items)
        return 0
    console.table(["preset", "groups x positions", "lens", "description"], rows)
    console.info(f"(in {PRESETS_DIR}; pass --preset path/to/file.toml for your own)")
    return 0


@simulate.command("image", epilog="""\b
Prints the sphere's true image centre; --json prints the truth as an object
{"image", "center_cam_mm", "center_px", "ellipse"}.

""" + exit_codes("the image was written"))
@click.option("--camera", "camera_path", required=True, type=click.Path(path_type=Path),
              help="camera.yaml of the camera.")
@click.option("--center-mm", "center", required=True,
              help="Sphere centre in the camera frame, mm: X,Y,Z (Z > 0).")
@click.option("--diameter-mm", type=click.FloatRange(min=0, min_open=True), default=25.0,
              show_default=True)
@click.option("--out", "out_path", required=True, type=click.Path(path_type=Path),
              help="Image file to write (.png or .tif).")
@click.option("--bits", type=click.Choice(["8", "16"]), default="8", show_default=True)
@click.option("--noise/--no-noise", default=True, show_default=True,
              help="Shot and read noise.")
@click.option("--psf-sigma-px", type=click.FloatRange(min=0), default=0.7, show_default=True)
@click.option("--light", default="0,0,-1", show_default=True,
              help="Direction toward the light in the camera frame.")
@click.option("--ambient", type=click.FloatRange(0, 1), default=0.35, show_default=True)
@click.option("--clutter", type=click.IntRange(min=0), default=0, show_default=True,
              help="Number of background objects.")
@click.option("--occlude", type=click.FloatRange(0, 0.95), default=0.0, show_default=True,
              help="Fraction of the outline hidden by a fixture edge.")
@click.option("--occlude-deg", type=float, default=0.0, show_default=True,
              help="Side the fixture edge comes from (degrees from +u toward +v).")
@click.option("--seed", type=int, default=0, show_default=True)
@pass_console
def image(console: Console, camera_path: Path, center: str, diameter_mm: float, out_path: Path,
          bits: str, noise: bool, psf_sigma_px: float, light: str, ambient: float, clutter: int,
          occlude: float, occlude_deg: float, seed: int) -> int:
    """Render one sphere image and print its truth."""
    import numpy as np

    from cmmvision.camera import Camera
    from cmmvision.sim.spheres import (
        Occluder,
        RenderOptions,
        exact_ellipse_px,
        render_sphere,
        true_center_px,
    )

    cam = Camera.load(camera_path)
    c = xyz(center, "--center-mm")
    if c[2] <= diameter_mm / 2:
        raise InputError(f"Z = {c[2]} mm", where="--center-mm",
                         expected="a sphere in front of the camera (Z > radius)")
    opts = RenderOptions(bit_depth=int(bits), full_well_e=10000.0 if noise else None,
                         psf_sigma_px=psf_sigma_px, light_dir_cam=xyz(light, "--light"),
                         ambient=ambient, clutter=clutter)
    ell = exact_ellipse_px(cam, c, diameter_mm)
    if occlude > 0:
        occ = Occluder.covering(ell.center_px, float(np.mean(ell.semi_axes_px)), occlude,
                                float(np.deg2rad(occlude_deg)))
        opts = replace(opts, occluder=occ)
    img = render_sphere(cam, c, diameter_mm, options=opts, rng=np.random.default_rng(seed))
    if out_path.suffix.lower() not in (".png", ".tif", ".tiff"):
        raise InputError(f"unsupported suffix {out_path.suffix!r}", where="--out",
                         expected=".png, .tif or .tiff")
    atomic_write_image(out_path, img, where="--out")
    truth = {"image": str(out_path), "center_cam_mm": list(c),
             "center_px": true_center_px(cam, c).tolist(), "ellipse": ell.to_json()}
    if console.as_json:
        console.json(truth)
    else:
        u, v = truth["center_px"]
        console.out(f"{out_path}: sphere centre's image at ({u:.4f}, {v:.4f}) px, "
                    f"ellipse centre ({ell.center_px[0]:.4f}, {ell.center_px[1]:.4f}) px")
    return 0


@simulate.command("distortion-map", epilog="""\b
Prints the mean and the largest error; --json prints them as an object
{"mean_um", "max_um", "argmax_deg", "grid", "valid", "files"} (with
"mean_px", "max_px" when the pixel size is known).

""" + exit_codes("the map was written"))
@click.option("--radius-mm", type=click.FloatRange(min=0, min_open=True), required=True,
              help="Sphere radius R, mm.")
@click.option("--distance-mm", type=click.FloatRange(min=0, min_open=True), required=True,
              help="Distance Z of the plane of sphere centres in front of the camera, mm.")
@click.option("--focal-mm", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Focal length f, mm (pinhole map).")
@click.option("--camera", "camera_path", type=click.Path(path_type=Path), default=None,
              help="Instead of --focal-mm: a camera.yaml; the map then includes its lens "
                   "distortion (exact captured outlines; grid points outside the image are "
                   "left out).")
@click.option("--fov-deg", type=click.FloatRange(min=0, max=90, min_open=True, max_open=True),
              default=45.0, show_default=True, help="Field angles tx, ty in [-fov, fov].")
@click.option("--step-deg", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Grid step of the field angles [1; 5 with --camera].")
@click.option("--out", "out_path", type=click.Path(path_type=Path), default=None,
              help="Heat map PNG; the CSV is written beside it (same name, .csv).")
@click.option("--csv", "csv_path", type=click.Path(path_type=Path), default=None,
              help="Also (or only) write the CSV grid here.")
@click.option("--pixel-size-mm", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Pixel pitch, to report the error in pixels too.")
@pass_console
def distortion_map_cmd(console: Console, radius_mm: float, distance_mm: float,
                       focal_mm: float | None, camera_path: Path | None, fov_deg: float,
                       step_deg: float | None, out_path: Path | None, csv_path: Path | None,
                       pixel_size_mm: float | None) -> int:
    """Exact sensor distance between a sphere's ellipse centre and its centre's image over the
    field (the paper's figure 7); prints mean and max in micrometres."""
    import numpy as np

    from cmmvision.sim.distortion import (
        camera_distortion_map,
        distortion_map,
        draw_map_png,
        write_map_csv,
    )

    if (focal_mm is None) == (camera_path is None):
        raise InputError("give exactly one of them", where="--focal-mm/--camera",
                         expected="--focal-mm F for the pinhole map or --camera camera.yaml")
    step = step_deg if step_deg is not None else (1.0 if camera_path is None else 5.0)
    if out_path is None and csv_path is None:
        raise InputError("nothing to write", where="--out/--csv",
                         expected="--out map.png and/or --csv map.csv")
    if out_path is not None and out_path.suffix.lower() != ".png":
        raise InputError(f"unsupported suffix {out_path.suffix!r}", where="--out",
                         expected="a .png file")
    if distance_mm <= radius_mm:
        raise InputError(f"distance {distance_mm} mm <= radius {radius_mm} mm",
                         where="--distance-mm", expected="a sphere in front of the camera")
    if step > fov_deg:
        raise InputError(f"step {step} > fov {fov_deg}", where="--step-deg",
                         expected="a step no larger than --fov-deg")
    if camera_path is not None:
        from cmmvision.camera import Camera

        cam = Camera.load(camera_path)
        if cam.pixel_size_mm is None:
            raise InputError("missing key", file=camera_path, where="pixel_size_mm",
                             expected="the pixel size, for a map in micrometres")
        pixel_size_mm = pixel_size_mm or cam.pixel_size_mm
        m = camera_distortion_map(cam, radius_mm, distance_mm, fov_deg, step,
                                  progress=console.progress)
        m = replace(m, note=f"{camera_path.name} with its distortion")
        if not np.isfinite(m.error_um).any():
            raise InputError("no sphere of the grid is wholly inside the image",
                             where="--distance-mm/--fov-deg",
                             expected="a distance and field that the camera sees")
    else:
        assert focal_mm is not None
        m = distortion_map(radius_mm, distance_mm, focal_mm, fov_deg, step)
    written = []
    if out_path is not None:
        atomic_write_image(out_path, draw_map_png(m), where="--out")
        written += [out_path, write_map_csv(out_path.with_suffix(".csv"), m)]
    if csv_path is not None:
        written.append(write_map_csv(csv_path, m))
    for p in written:
        console.info(f"wrote {p}")
    tx, ty = m.argmax_deg()
    n_valid = int(np.isfinite(m.error_um).sum())
    where = f"{len(m.tx_deg)}x{len(m.ty_deg)} field angles"
    if n_valid < m.error_um.size:
        where += f" ({n_valid} inside the image)"
    line = (f"projection error over {where}: "
            f"mean {m.mean_um:.4f} um, max {m.max_um:.4f} um at tx={tx:g}, ty={ty:g} deg")
    result: dict[str, object] = {
        "mean_um": float(m.mean_um), "max_um": float(m.max_um),
        "argmax_deg": [float(tx), float(ty)], "grid": [len(m.tx_deg), len(m.ty_deg)],
        "valid": n_valid, "files": [str(p) for p in written]}
    if pixel_size_mm is not None:
        px = 1e-3 / pixel_size_mm
        line += f" (mean {m.mean_um * px:.4f} px, max {m.max_um * px:.4f} px)"
        result.update(mean_px=float(m.mean_um * px), max_px=float(m.max_um * px))
    if console.as_json:
        console.json(result)
    else:
        console.out(line)
    return 0
