"""Synthetic calibration sessions with ground truth.

A *preset* (a TOML file, see ``calibration/presets/*.toml`` and
``calibration/README.md``) describes the camera, its pose relative to the CMM,
the sphere, the CMM volume and noise, how sphere positions are spread over the
image, the image formation (shading, PSF, sensor noise, bit depth) and the
nuisances (clutter, a fixture edge occluding the outline, extra rows whose image
shows no sphere or a sphere cut by the image border, listed in ``bad_rows``).

:func:`simulate_session` writes the session folder of docs/formats/session.md
plus ``truth.json`` (docs/formats/simulator.md).  Positions of one group are
drawn as a Latin hypercube over (u, v, log image diameter): each of the ``positions`` strata of
the image width, height and diameter range holds one sphere, so every group
spreads over the whole field and over near and far.  A position is kept only if
the whole silhouette (plus ``margin_px``) lies inside the image and the CMM
point inside the CMM volume; otherwise it is redrawn.

Random numbers: one ``numpy.random.SeedSequence(seed)``; each group and each
image gets its own child stream, so a session is reproducible bit for bit, and
a ``--groups`` override keeps the first groups of the full session unchanged
(for presets without bad rows, which are dealt to the groups in turn).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from cmmvision.calibration.session import (
    BadRow,
    Truth,
    TruthObservation,
    write_session,
    write_session_cameras,
    write_truth,
)
from cmmvision.camera import Camera
from cmmvision.exceptions import CmmvisionError, InputError
from cmmvision.fileio import atomic_write_image, read_toml
from cmmvision.frames import RigidTransform
from cmmvision.resources import data_path
from cmmvision.sim.spheres import (
    Ellipse,
    Occluder,
    RenderOptions,
    SphereSpec,
    exact_ellipse_px,
    exact_outline_px,
    render_frame,
    true_center_px,
    undistort_px,
)

__all__ = ["Preset", "PresetCamera", "PRESETS_DIR", "list_presets", "load_preset",
           "sample_cut_position", "sample_positions", "sample_positions_cmm",
           "simulate_session"]

T = TypeVar("T")
ProgressFn = Callable[..., Iterator[Any]]

#: The built-in presets: ``calibration/presets/`` of the checkout or of the installed
#: package data (:func:`cmmvision.resources.data_path`).
PRESETS_DIR = data_path("calibration", "presets")


@dataclass(frozen=True)
class Preset:
    """A simulation preset (one TOML file).

    Parameters
    ----------
    name, description : str
    source : Path or None
        The TOML file it was read from.
    seed : int
        Default seed.
    groups, positions : int
        Groups of the session and good positions per group.
    camera : Camera
    cmm2camera : RigidTransform
        ``X_cam = R @ X_cmm + T``.
    diameter_mm : float
    volume_min_mm, volume_max_mm : ndarray, shape (3,)
        The CMM volume holding every sphere centre.
    cmm_noise_um : float
        Standard deviation per axis of the CMM points written to spheres.csv.
    diameter_px : tuple of float
        Range of sphere image diameters.
    margin_px : float
        Minimum distance of every silhouette from the image border.
    render : RenderOptions
        Image formation (no occluder, no clutter: those are per image).
    clutter_fraction : float
    clutter_objects : int
    occlusion_fraction : float
    occlusion_outline : tuple of float
        Range of the fraction of the outline an occluder hides.
    occlusion_intensity : float
    no_sphere_rows : int
        Extra rows whose image shows no sphere.
    cut_rows : int
        Extra rows whose sphere is cut by the image border (part of the outline outside).
    """

    name: str
    description: str
    source: Path | None
    seed: int
    groups: int
    positions: int
    camera: Camera
    cmm2camera: RigidTransform
    diameter_mm: float
    volume_min_mm: np.ndarray
    volume_max_mm: np.ndarray
    cmm_noise_um: float
    diameter_px: tuple[float, float]
    margin_px: float
    render: RenderOptions
    clutter_fraction: float = 0.0
    clutter_objects: int = 6
    occlusion_fraction: float = 0.0
    occlusion_outline: tuple[float, float] = (0.1, 0.3)
    occlusion_intensity: float = 0.22
    no_sphere_rows: int = 0
    cut_rows: int = 0
    #: Several cameras (``[[camera]]`` tables): every one, the first also as
    #: ``camera`` / ``cmm2camera``; empty for a one-camera preset.
    cameras: tuple[PresetCamera, ...] = ()


@dataclass(frozen=True)
class PresetCamera:
    """One camera of a preset with several: its name, intrinsics and ``cmm2camera``."""

    name: str
    camera: Camera
    cmm2camera: RigidTransform


def list_presets() -> list[str]:
    """Names of the built-in presets."""
    return sorted(p.stem for p in PRESETS_DIR.glob("*.toml")) if PRESETS_DIR.is_dir() else []


class _Reader:
    """Typed access to a parsed TOML document with errors naming file and key."""

    def __init__(self, data: dict[str, Any], file: Path, prefix: str = "") -> None:
        self.data = data
        self.file = file
        self.prefix = prefix

    def _get(self, key: str, default: Any) -> Any:
        node: Any = self.data
        parts = key.split(".")
        for i, part in enumerate(parts):
            if not isinstance(node, dict):
                raise InputError("not a table", file=self.file, where=".".join(parts[:i]))
            if part not in node:
                if default is _REQUIRED:
                    raise InputError("missing key", file=self.file, where=self.prefix + key)
                return default
            node = node[part]
        return node

    def number(self, key: str, default: Any = None, *, lo: float | None = None,
               hi: float | None = None, positive: bool = False) -> float:
        v = self._get(key, _REQUIRED if default is None else default)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise InputError(f"not a number: {v!r}", file=self.file, where=self.prefix + key,
                             expected="a number")
        v = float(v)
        if positive and not v > 0:
            raise InputError(f"must be positive, got {v}", file=self.file, where=self.prefix + key)
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise InputError(f"out of range: {v}", file=self.file, where=self.prefix + key,
                             expected=f"a number in [{lo}, {hi}]")
        return v

    def integer(self, key: str, default: Any = None, *, lo: int = 0) -> int:
        v = self._get(key, _REQUIRED if default is None else default)
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise InputError(f"not an integer >= {lo}: {v!r}", file=self.file,
                             where=self.prefix + key,
                             expected=f"an integer >= {lo}")
        return int(v)

    def vector(self, key: str, n: int | tuple[int, ...], default: Any = None) -> np.ndarray:
        v = self._get(key, _REQUIRED if default is None else default)
        sizes = (n,) if isinstance(n, int) else n
        ok = (isinstance(v, list) and len(v) in sizes
              and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v))
        if not ok:
            want = " or ".join(str(s) for s in sizes)
            raise InputError(f"not a list of {want} numbers: {v!r}", file=self.file,
                             where=self.prefix + key,
                             expected=f"[{', '.join(['number'] * sizes[0])}]")
        return np.asarray(v, dtype=np.float64)

    def text(self, key: str, default: str) -> str:
        v = self._get(key, default)
        if not isinstance(v, str):
            raise InputError(f"not a string: {v!r}", file=self.file, where=self.prefix + key)
        return v


_REQUIRED = object()


def _resolve_preset(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix.lower() == ".toml" or p.exists() or len(p.parts) > 1:
        if not p.is_file():
            raise InputError("file not found", file=p, expected="a preset TOML file")
        return p
    candidate = PRESETS_DIR / f"{name_or_path}.toml"
    if not candidate.is_file():
        names = ", ".join(list_presets()) or "none found"
        raise InputError(f"unknown preset {str(name_or_path)!r}", where="--preset",
                         expected=f"one of {names}, or a path to a .toml file")
    return candidate


def load_preset(name_or_path: str | Path) -> Preset:
    """Read a preset by built-in name (``paper``, ``wide``, ``noisy``) or TOML path.

    Raises
    ------
    InputError
        Unknown name, missing file, invalid TOML, or a key missing or out of range
        (the message names the file and key).
    """
    path = _resolve_preset(name_or_path)
    data = read_toml(path, expected="a preset TOML file")
    r = _Reader(data, path)
    cameras: tuple[PresetCamera, ...] = ()
    if isinstance(data.get("camera"), list):
        cameras = _preset_cameras(data["camera"], path)
        camera, pose = cameras[0].camera, cameras[0].cmm2camera
    else:
        camera = _preset_camera(r, "camera.")
        pose = RigidTransform.from_euler_xyz(r.vector("pose.euler_xyz_rad", 3),
                                             r.vector("pose.translation_mm", 3))
    vmin = r.vector("cmm.volume_min_mm", 3)
    vmax = r.vector("cmm.volume_max_mm", 3)
    if np.any(vmax <= vmin):
        raise InputError("volume_max_mm must exceed volume_min_mm on every axis", file=path,
                         where="cmm.volume_max_mm")
    dpx = r.vector("sampling.diameter_px", 2)
    if not 0 < dpx[0] <= dpx[1]:
        raise InputError(f"bad range {dpx.tolist()}", file=path, where="sampling.diameter_px",
                         expected="[smallest, largest] image diameter in px, 0 < smallest")
    light = r.vector("image.light_dir_cam", 3, [0.0, 0.0, -1.0])
    if not np.linalg.norm(light) > 0:
        raise InputError("zero vector", file=path, where="image.light_dir_cam")
    bits = r.integer("image.bit_depth", 8, lo=8)
    if bits not in (8, 16):
        raise InputError(f"bit_depth is {bits}", file=path, where="image.bit_depth",
                         expected="8 or 16")
    full_well = r.number("image.full_well_e", 10000.0, lo=0.0)
    psf_shape = r.text("image.psf_shape", "gaussian")
    if psf_shape not in ("gaussian", "disc"):
        raise InputError(f"psf_shape is {psf_shape!r}", file=path, where="image.psf_shape",
                         expected='"gaussian" or "disc"')
    render = RenderOptions(
        supersample=r.integer("image.supersample", 8, lo=1),
        light_dir_cam=(float(light[0]), float(light[1]), float(light[2])),
        ambient=r.number("image.ambient", 0.35, lo=0.0, hi=1.0),
        albedo=r.number("image.albedo", 0.85, lo=0.0, hi=1.0),
        background=r.number("image.background", 0.04, lo=0.0, hi=1.0),
        psf_sigma_px=r.number("image.psf_sigma_px", 0.7, lo=0.0),
        psf_shape=psf_shape,
        tone_exponent=r.number("image.tone_exponent", 1.0, lo=0.05, hi=4.0),
        full_well_e=full_well if full_well > 0 else None,
        read_noise_e=r.number("image.read_noise_e", 12.0, lo=0.0),
        bit_depth=bits,
    )
    occ = r.vector("occlusion.outline_fraction", 2, [0.1, 0.3])
    if not 0 <= occ[0] <= occ[1] < 1:
        raise InputError(f"bad range {occ.tolist()}", file=path,
                         where="occlusion.outline_fraction", expected="0 <= low <= high < 1")
    return Preset(
        name=r.text("name", path.stem),
        description=r.text("description", ""),
        source=path,
        seed=r.integer("seed", 0),
        groups=r.integer("groups", 10, lo=1),
        positions=r.integer("positions", 10, lo=1),
        camera=camera,
        cmm2camera=pose,
        diameter_mm=r.number("target.diameter_mm", positive=True),
        volume_min_mm=vmin,
        volume_max_mm=vmax,
        cmm_noise_um=r.number("cmm.noise_um", 0.5, lo=0.0),
        diameter_px=(float(dpx[0]), float(dpx[1])),
        margin_px=r.number("sampling.margin_px", 10.0, lo=0.0),
        render=render,
        clutter_fraction=r.number("clutter.fraction_of_images", 0.0, lo=0.0, hi=1.0),
        clutter_objects=r.integer("clutter.objects", 6),
        occlusion_fraction=r.number("occlusion.fraction_of_images", 0.0, lo=0.0, hi=1.0),
        occlusion_outline=(float(occ[0]), float(occ[1])),
        occlusion_intensity=r.number("occlusion.intensity", 0.22, lo=0.0, hi=1.0),
        no_sphere_rows=r.integer("bad_rows.no_sphere", 0),
        cut_rows=r.integer("bad_rows.cut_by_border", 0),
        cameras=cameras,
    )


def _preset_camera(r: _Reader, prefix: str) -> Camera:
    width = r.integer(f"{prefix}width", lo=1)
    height = r.integer(f"{prefix}height", lo=1)
    pix = r.number(f"{prefix}pixel_size_mm", positive=True)
    focal = r.number(f"{prefix}focal_mm", positive=True)
    pp = r.vector(f"{prefix}principal_px", 2, [(width - 1) / 2, (height - 1) / 2])
    dist = r.vector(f"{prefix}distortion", (4, 5, 8, 12, 14), [0.0] * 5)
    return Camera.from_focal(width, height, focal, pix, distortion=dist,
                             principal_px=(float(pp[0]), float(pp[1])))


def _preset_cameras(tables: list[Any], path: Path) -> tuple[PresetCamera, ...]:
    """``[[camera]]``: name, the ``[camera]`` keys and the ``[pose]`` keys of each camera."""
    from cmmvision.naming import CAMERA_NAME_EXPECTED, is_camera_name

    out: list[PresetCamera] = []
    for i, table in enumerate(tables):
        where = f"camera[{i}]"
        if not isinstance(table, dict):
            raise InputError("not a table", file=path, where=where, expected="a TOML table")
        name = table.get("name")
        if not is_camera_name(name) or any(c.name == name for c in out):
            raise InputError(f"bad or repeated name {name!r}", file=path, where=f"{where}.name",
                             expected=f"a unique {CAMERA_NAME_EXPECTED}")
        r = _Reader(table, path, prefix=f"{where}.")
        pose = RigidTransform.from_euler_xyz(r.vector("euler_xyz_rad", 3),
                                             r.vector("translation_mm", 3))
        out.append(PresetCamera(str(name), _preset_camera(r, ""), pose))
    if len(out) < 2:
        raise InputError(f"{len(out)} [[camera]] table{'s' if len(out) != 1 else ''}",
                         file=path, where="camera",
                         expected="a [camera] table, or two or more [[camera]] tables")
    return tuple(out)


# ------------------------------------------------------------------ sampling
def _position_ok(preset: Preset, center_cam: np.ndarray) -> bool:
    cam = preset.camera
    if center_cam[2] <= preset.diameter_mm:
        return False
    x_cmm = preset.cmm2camera.inverse().apply(center_cam)
    if np.any(x_cmm < preset.volume_min_mm) or np.any(x_cmm > preset.volume_max_mm):
        return False
    pts = exact_outline_px(cam, center_cam, preset.diameter_mm, 128, uniform="angle")
    m = preset.margin_px
    return bool(np.all(np.isfinite(pts)) and pts[:, 0].min() >= m and pts[:, 1].min() >= m
                and pts[:, 0].max() <= cam.width - 1 - m and pts[:, 1].max() <= cam.height - 1 - m)


def sample_positions(preset: Preset, n: int, rng: np.random.Generator,
                     max_tries: int = 400) -> np.ndarray:
    """Sphere centres of one group in the camera frame, shape (n, 3), mm.

    Latin hypercube over (u, v, log diameter); each draw is kept only when the
    silhouette is inside the image (with ``margin_px``) and the CMM point inside
    the CMM volume, else redrawn in the same diameter stratum.

    Raises
    ------
    CmmvisionError
        When the preset's constraints cannot be met (e.g. a volume the camera
        does not see).
    """
    cam = preset.camera
    f_px = cam.focal_px
    lo, hi = np.log(preset.diameter_px[0]), np.log(preset.diameter_px[1])
    strata = np.column_stack([rng.permutation(n) for _ in range(3)]).astype(np.float64)
    out = np.zeros((n, 3))
    for i in range(n):
        for attempt in range(max_tries):
            q = (strata[i] + rng.uniform(size=3)) / n
            if attempt >= max_tries // 2:  # give up the u, v strata, keep the diameter one
                q[:2] = rng.uniform(size=2)
            d_px = float(np.exp(lo + q[2] * (hi - lo)))
            rad = 0.5 * d_px + preset.margin_px
            u = rad + q[0] * max(cam.width - 1 - 2 * rad, 0.0)
            v = rad + q[1] * max(cam.height - 1 - 2 * rad, 0.0)
            xy = undistort_px(cam, np.array([[u, v]]))[0]
            if not np.all(np.isfinite(xy)):
                continue
            ray = np.array([xy[0], xy[1], 1.0])
            ray /= np.linalg.norm(ray)
            dist = f_px * preset.diameter_mm / d_px
            centre = dist * ray
            if _position_ok(preset, centre):
                out[i] = centre
                break
        else:
            raise CmmvisionError(
                f"preset {preset.name!r}: no sphere position of about {d_px:.0f} px found "
                f"inside both the image and the CMM volume after {max_tries} tries; "
                "check [pose], [cmm] and [sampling]")
    return out


def _visible_to_all(preset: Preset, x_cmm: np.ndarray) -> bool:
    """Whether every camera of a preset with several sees the whole sphere at ``x_cmm``
    (with ``margin_px``) at an image diameter within ``diameter_px``."""
    m = preset.margin_px
    for pc in preset.cameras:
        cam = pc.camera
        c = pc.cmm2camera.apply(x_cmm)
        if c[2] <= preset.diameter_mm:
            return False
        d_px = cam.focal_px * preset.diameter_mm / float(np.linalg.norm(c))
        if not preset.diameter_px[0] <= d_px <= preset.diameter_px[1]:
            return False
        pts = exact_outline_px(cam, c, preset.diameter_mm, 64, uniform="angle")
        if not (np.all(np.isfinite(pts)) and pts[:, 0].min() >= m and pts[:, 1].min() >= m
                and pts[:, 0].max() <= cam.width - 1 - m
                and pts[:, 1].max() <= cam.height - 1 - m):
            return False
    return True


def sample_positions_cmm(preset: Preset, n: int, rng: np.random.Generator,
                         max_tries: int = 2000) -> np.ndarray:
    """Sphere centres of one group for a preset with several cameras, CMM frame, shape (n, 3).

    A Latin hypercube over the CMM volume (``volume_min_mm`` .. ``volume_max_mm``);
    a draw is kept only when every camera sees the whole sphere
    (:func:`_visible_to_all`), else redrawn (after half the tries, anywhere in the
    volume).

    Raises
    ------
    CmmvisionError
        When no such position is found (cameras that do not share the volume).
    """
    lo, hi = preset.volume_min_mm, preset.volume_max_mm
    strata = np.column_stack([rng.permutation(n) for _ in range(3)]).astype(np.float64)
    out = np.zeros((n, 3))
    for i in range(n):
        for attempt in range(max_tries):
            q = (strata[i] + rng.uniform(size=3)) / n
            if attempt >= max_tries // 2:
                q = rng.uniform(size=3)
            x = lo + q * (hi - lo)
            if _visible_to_all(preset, x):
                out[i] = x
                break
        else:
            raise CmmvisionError(
                f"preset {preset.name!r}: no sphere position inside the CMM volume that "
                f"every camera sees whole after {max_tries} tries; check the cameras' poses, "
                "[cmm] and [sampling]")
    return out


def sample_cut_position(preset: Preset, rng: np.random.Generator,
                        max_tries: int = 400) -> np.ndarray:
    """A sphere centre (camera frame, mm) whose silhouette the image border cuts.

    The centre's image lies inside the image, 20-60 % of the image radius from
    one border, so a good part of the outline is outside the image.
    """
    cam = preset.camera
    lo, hi = np.log(preset.diameter_px[0]), np.log(preset.diameter_px[1])
    for _ in range(max_tries):
        d_px = float(np.exp(rng.uniform(lo, hi)))
        rad = 0.5 * d_px
        depth = rad * rng.uniform(0.2, 0.6)
        side = int(rng.integers(4))
        along = rng.uniform(rad, (cam.height if side < 2 else cam.width) - 1 - rad)
        if side == 0:
            uv = (depth, along)
        elif side == 1:
            uv = (cam.width - 1 - depth, along)
        elif side == 2:
            uv = (along, depth)
        else:
            uv = (along, cam.height - 1 - depth)
        xy = undistort_px(cam, np.array([uv]))[0]
        if not np.all(np.isfinite(xy)):
            continue
        ray = np.array([xy[0], xy[1], 1.0])
        centre = cam.focal_px * preset.diameter_mm / d_px * ray / np.linalg.norm(ray)
        x_cmm = preset.cmm2camera.inverse().apply(centre)
        if (centre[2] > preset.diameter_mm and np.all(x_cmm >= preset.volume_min_mm)
                and np.all(x_cmm <= preset.volume_max_mm)):
            return centre
    raise CmmvisionError(f"preset {preset.name!r}: no position cut by the image border found "
                         "inside the CMM volume")


# ------------------------------------------------------------------- writing
def _identity_progress(iterable: Iterable[T], *, total: int | None = None,
                       desc: str = "") -> Iterator[T]:
    yield from iterable


_STALE = re.compile(r"^g\d+_p\d+\.(png|tif|tiff)$")


def _prepare_out(out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("exists and is not a folder", file=out_dir, where="--out")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / "truth.json").is_file():
        raise InputError("folder exists and is not empty", file=out_dir, where="--out",
                         expected="a new or empty folder, or an earlier simulated session")
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    for old in (out_dir / "images").iterdir():
        if _STALE.match(old.name):
            old.unlink()


def simulate_session(
    preset: Preset | str | Path,
    out_dir: str | Path,
    seed: int | None = None,
    groups: int | None = None,
    positions: int | None = None,
    progress: ProgressFn | None = None,
) -> Path:
    """Write a simulated calibration session with ``truth.json``.

    Parameters
    ----------
    preset : Preset, or a preset name or TOML path
    out_dir : str or Path
        New or empty folder (an earlier simulated session is overwritten).
    seed : int, optional
        Overrides the preset's seed.
    groups, positions : int, optional
        Override the preset's group count and good positions per group.
    progress : callable, optional
        ``progress(iterable, total=..., desc=...)`` wrapping the image loop
        (e.g. :meth:`cmmvision.cli.console.Console.progress`).

    Returns
    -------
    Path
        The session folder.
    """
    p = preset if isinstance(preset, Preset) else load_preset(preset)
    if groups is not None:
        p = replace(p, groups=int(groups))
    if positions is not None:
        p = replace(p, positions=int(positions))
    if p.groups < 1 or p.positions < 1:
        raise InputError(f"groups={p.groups}, positions={p.positions}",
                         where="--groups/--positions", expected="at least 1 each")
    seed = p.seed if seed is None else int(seed)
    out = Path(out_dir)
    if p.cameras:
        return _simulate_cameras(p, out, seed, progress)
    _prepare_out(out)
    cam = p.camera
    pose = p.cmm2camera
    to_cmm = pose.inverse()
    root_seq = np.random.SeedSequence(seed)
    group_seqs = root_seq.spawn(p.groups)

    # plan every row first (geometry only), then render
    plan: list[dict[str, Any]] = []
    for g in range(p.groups):
        geo_seq, img_seq = group_seqs[g].spawn(2)
        grng = np.random.default_rng(geo_seq)
        # bad rows are dealt to the groups in turn: first the no-sphere ones, then the cut ones
        kinds = ["no sphere"] * p.no_sphere_rows + ["cut by the image border"] * p.cut_rows
        mine = [k for j, k in enumerate(kinds) if j % p.groups == g]
        n_none = mine.count("no sphere")
        centres = list(sample_positions(p, p.positions + n_none, grng))
        centres += [sample_cut_position(p, grng) for k in mine if k != "no sphere"]
        bad: list[str | None] = [None] * p.positions + sorted(mine, key=kinds.index)
        img_rngs = [np.random.default_rng(s) for s in img_seq.spawn(len(centres))]
        for i, c in enumerate(centres):
            plan.append({"group": g, "index": i, "center_cam": np.asarray(c), "bad": bad[i],
                         "rng": img_rngs[i]})

    rows: list[tuple[str, int, np.ndarray]] = []
    observations: list[TruthObservation] = []
    bad_rows: list[BadRow] = []
    wrap = progress or _identity_progress
    for item in wrap(plan, total=len(plan), desc="rendering"):
        g, i, c = item["group"], item["index"], item["center_cam"]
        rng: np.random.Generator = item["rng"]
        name = f"images/g{g:02d}_p{i:02d}.png"
        cmm_true = to_cmm.apply(c)
        cmm_noisy = cmm_true + rng.normal(scale=p.cmm_noise_um * 1e-3, size=3)
        clutter = p.clutter_objects if rng.uniform() < p.clutter_fraction else 0
        opts = replace(p.render, clutter=clutter)
        extra: dict[str, Any] = {}
        spec = SphereSpec((float(c[0]), float(c[1]), float(c[2])), p.diameter_mm)
        if item["bad"] == "no sphere":
            img = render_frame(cam, [], opts, rng)
            bad_rows.append(BadRow(name, "no sphere",
                                   {"group": g, "cmm_mm": [float(v) for v in cmm_true]}))
        elif item["bad"] is not None:
            img = render_frame(cam, [spec], opts, rng)
            bad_rows.append(BadRow(name, item["bad"], {
                "group": g, "cmm_mm": [float(v) for v in cmm_true],
                "center_cam_mm": [float(v) for v in c],
                "center_px": [float(v) for v in true_center_px(cam, c)]}))
        else:
            ell = exact_ellipse_px(cam, c, p.diameter_mm)
            opts = _maybe_occlude(p, rng, ell, opts, extra)
            if clutter:
                extra["clutter"] = clutter
            img = render_frame(cam, [spec], opts, rng)
            observations.append(TruthObservation(
                image=name, group=g, cmm_mm=cmm_true, center_cam_mm=c,
                center_px=true_center_px(cam, c), ellipse_center_px=ell.center_px,
                extra={"ellipse": ell.to_json(), **extra}))
        atomic_write_image(out / name, img)
        rows.append((name, g, cmm_noisy))

    write_session(out, cam, p.diameter_mm, rows)
    truth = Truth(camera=cam, sphere_diameter_mm=p.diameter_mm, cmm2camera=pose,
                  observations=observations, bad_rows=bad_rows,
                  extra={"preset": p.name, "seed": seed, "groups": p.groups,
                         "positions": p.positions, "cmm_noise_um": p.cmm_noise_um,
                         "ellipse_center_definition":
                             "best-fit (Sampson) ellipse of the exact captured outline, "
                             "720 points uniform in arc length"})
    write_truth(out / "truth.json", truth)
    return out


def _maybe_occlude(p: Preset, rng: np.random.Generator, ell: Ellipse, opts: RenderOptions,
                   extra: dict[str, Any]) -> RenderOptions:
    """The preset's occluder over part of the sphere's outline, drawn with its chance
    (``occlusion_fraction``), noted in the row's truth ``extra``; the render options to use."""
    if rng.uniform() < p.occlusion_fraction:
        frac = float(rng.uniform(*p.occlusion_outline))
        direction = float(rng.uniform(0, 2 * np.pi))
        occ = Occluder.covering(ell.center_px, float(np.mean(ell.semi_axes_px)), frac,
                                direction, p.occlusion_intensity)
        opts = replace(opts, occluder=occ)
        extra["occluded_outline_fraction"] = round(frac, 4)
        extra["occluder"] = {"point_px": list(occ.point_px), "normal": list(occ.normal)}
    return opts


def _simulate_cameras(p: Preset, out: Path, seed: int, progress: ProgressFn | None) -> Path:
    """A session of several cameras (see :func:`simulate_session`).

    Per group, ``positions`` CMM points every camera sees whole
    (:func:`sample_positions_cmm`); at each, every camera takes one image
    (``images/{camera}/gGG_pPP.png``) and the CMM reports one point, the same
    noisy point in every camera's row.  ``truth.json``'s top level is the first
    camera's (docs/formats/simulator.md); ``cameras`` holds each camera's
    intrinsics and ``cmm_to_camera``, and each observation its ``camera``.
    """
    if p.no_sphere_rows or p.cut_rows:
        raise InputError("bad rows are not simulated with several cameras", file=p.source,
                         where="[bad_rows]", expected="no_sphere = 0 and cut_by_border = 0")
    _prepare_out(out)
    for pc in p.cameras:
        folder = out / "images" / pc.name
        folder.mkdir(parents=True, exist_ok=True)
        for old in folder.iterdir():
            if _STALE.match(old.name):
                old.unlink()
    root_seq = np.random.SeedSequence(seed)
    plan: list[dict[str, Any]] = []
    for g, gseq in enumerate(root_seq.spawn(p.groups)):
        geo_seq, cmm_seq, img_seq = gseq.spawn(3)
        xs = sample_positions_cmm(p, p.positions, np.random.default_rng(geo_seq))
        cmm_rng = np.random.default_rng(cmm_seq)
        noisy = xs + cmm_rng.normal(scale=p.cmm_noise_um * 1e-3, size=xs.shape)
        img_seqs = img_seq.spawn(len(xs) * len(p.cameras))
        for i, x in enumerate(xs):
            for k, pc in enumerate(p.cameras):
                plan.append({"group": g, "index": i, "camera": pc, "cmm": x,
                             "cmm_noisy": noisy[i],
                             "rng": np.random.default_rng(img_seqs[i * len(p.cameras) + k])})
    rows: list[tuple[str, int, str, np.ndarray]] = []
    observations: list[TruthObservation] = []
    wrap = progress or _identity_progress
    for item in wrap(plan, total=len(plan), desc="rendering"):
        g, i, pc = item["group"], item["index"], item["camera"]
        rng: np.random.Generator = item["rng"]
        cam = pc.camera
        c = pc.cmm2camera.apply(item["cmm"])
        name = f"images/{pc.name}/g{g:02d}_p{i:02d}.png"
        clutter = p.clutter_objects if rng.uniform() < p.clutter_fraction else 0
        opts = replace(p.render, clutter=clutter)
        extra: dict[str, Any] = {"camera": pc.name}
        ell = exact_ellipse_px(cam, c, p.diameter_mm)
        opts = _maybe_occlude(p, rng, ell, opts, extra)
        if clutter:
            extra["clutter"] = clutter
        img = render_frame(cam, [SphereSpec((float(c[0]), float(c[1]), float(c[2])),
                                            p.diameter_mm)], opts, rng)
        observations.append(TruthObservation(
            image=name, group=g, cmm_mm=item["cmm"], center_cam_mm=c,
            center_px=true_center_px(cam, c), ellipse_center_px=ell.center_px,
            extra={"ellipse": ell.to_json(), **extra}))
        atomic_write_image(out / name, img)
        rows.append((name, g, pc.name, item["cmm_noisy"]))
    write_session_cameras(out, [(pc.name, pc.camera) for pc in p.cameras], p.diameter_mm,
                          rows)
    first = p.cameras[0]
    truth = Truth(camera=first.camera, sphere_diameter_mm=p.diameter_mm,
                  cmm2camera=first.cmm2camera, observations=observations,
                  extra={"preset": p.name, "seed": seed, "groups": p.groups,
                         "positions": p.positions, "cmm_noise_um": p.cmm_noise_um,
                         "ellipse_center_definition":
                             "best-fit (Sampson) ellipse of the exact captured outline, "
                             "720 points uniform in arc length"},
                  cameras={pc.name: (pc.camera, pc.cmm2camera) for pc in p.cameras})
    write_truth(out / "truth.json", truth)
    return out
