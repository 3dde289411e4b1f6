"""Calibration sessions (docs/formats/session.md) and simulator truth (docs/formats/simulator.md).

A session is a folder::

    session/
      session.toml      camera = "camera.yaml", points = "spheres.csv", [target] diameter_mm
      camera.yaml
      spheres.csv       image,group,x_mm,y_mm,z_mm  (group optional, default 0)
      images/...

A session of several cameras maps each camera's name to its intrinsics in a
``[cameras]`` table of ``session.toml`` (instead of ``camera``), and the
``camera`` column of ``spheres.csv`` names the camera of each row.
:meth:`Session.split` gives one single-camera session per camera, which the
pipeline calibrates as it does any session.  There a camera with fewer than 6
rows in a group is no input error (the other cameras are fine): its
sub-session carries the reason (:attr:`Session.problem`) and calibrates to a
failed calibration with every row.

:func:`load_session` reads and checks it completely (every coordinate is a
number, every group has at least 6 rows) and raises one
:class:`~cmmvision.exceptions.InputError` naming the file, the key or CSV line,
and what was expected.  Following docs/formats/session.md, a row whose image is
missing or not an image file is kept (the pipeline reports it as a bad row with
its error, :attr:`SessionRow.problem`), and a last line without a line end or an
exact duplicate row is a warning naming the lines (:attr:`Session.warnings`; a
duplicate row is reported once more as a bad row, never used twice).
:func:`write_session` writes the three text files.

``truth.json`` sits beside a simulated session; :func:`load_truth` reads it
into a :class:`Truth`, :func:`write_truth` writes it.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cmmvision.camera import Camera
from cmmvision.exceptions import InputError
from cmmvision.fileio import atomic_open, atomic_write, read_json_object, read_toml
from cmmvision.frames import RigidTransform
from cmmvision.naming import CAMERA_NAME_EXPECTED, is_camera_name

__all__ = [
    "BadRow",
    "MIN_ROWS_PER_GROUP",
    "Session",
    "SessionCamera",
    "SessionRow",
    "Truth",
    "TruthObservation",
    "load_session",
    "load_truth",
    "write_session",
    "write_session_cameras",
    "write_truth",
]

MIN_ROWS_PER_GROUP = 6
TRUTH_FORMAT = "cmmvision.truth/1"
_IMAGE_SUFFIXES = {".png", ".tif", ".tiff", ".jpg", ".jpeg", ".pgm", ".bmp"}


@dataclass(frozen=True)
class SessionRow:
    """One row of ``spheres.csv``.

    Parameters
    ----------
    image : Path
        Absolute path of the image.
    group : int
    cmm_mm : ndarray, shape (3,), mm
        The sphere centre the CMM reported.
    line : int
        Line number in ``spheres.csv`` (the header is line 1).
    name : str
        The image path as written in the CSV (relative to the session folder).
    seed_px : tuple of float or None
        ``(u, v, r)``: the optional seed columns ``seed_u_px, seed_v_px, seed_r_px``,
        an approximate centre and radius of the sphere's image (px) for an image
        where a person has to point at it; None when the row has none.
    problem : str or None
        Why the row is bad before its image is read: the image file is missing
        or not an image file name, or the row duplicates an earlier one.
    camera : str or None
        The ``camera`` column: the name of the row's camera (a session of several
        cameras); None in a one-camera session.
    """

    image: Path
    group: int
    cmm_mm: np.ndarray
    line: int
    name: str = ""
    seed_px: tuple[float, float, float] | None = None
    problem: str | None = None
    camera: str | None = None

    @property
    def usable(self) -> bool:
        """False for a row known to be bad before its image is read (see ``problem``)."""
        return self.problem is None


@dataclass(frozen=True)
class SessionCamera:
    """One camera of a session with several (``[cameras]`` in ``session.toml``)."""

    name: str
    camera: Camera
    path: Path


@dataclass(frozen=True)
class Session:
    """A calibration session read from its folder.

    Parameters
    ----------
    root : Path
        The session folder.
    camera : Camera
    camera_path : Path
    diameter_mm : float
        Diameter of the target sphere.
    rows : list of SessionRow
    points_path : Path
        The ``spheres.csv`` file.
    warnings : tuple of str
        About ``spheres.csv``, each starting with ``line N:`` (a last line without
        a line end, exact duplicate rows).
    cameras : tuple of SessionCamera
        A session of several cameras: every camera, in ``[cameras]`` order (then
        ``camera``/``camera_path`` are the first one's, and the rows are every
        camera's: calibrate the sessions of :meth:`split`).  Empty for one camera.
    camera_name : str or None
        The camera's name, in a session :meth:`split` made.
    problems : tuple of (str, str)
        ``(camera, reason)``: a camera that cannot be calibrated from its rows (a
        group with fewer than 6); its sub-session's :attr:`problem`.
    """

    root: Path
    camera: Camera
    camera_path: Path
    diameter_mm: float
    rows: list[SessionRow]
    points_path: Path | None = None
    warnings: tuple[str, ...] = ()
    cameras: tuple[SessionCamera, ...] = ()
    camera_name: str | None = None
    problems: tuple[tuple[str, str], ...] = ()

    @property
    def problem(self) -> str | None:
        """Why this (one-camera) session's calibration cannot be made, or None."""
        for name, reason in self.problems:
            if name == self.camera_name:
                return reason
        return None

    @property
    def camera_names(self) -> list[str]:
        """The cameras' names (a session of several cameras), else ``[]``."""
        return [c.name for c in self.cameras]

    def split(self) -> list[Session]:
        """One single-camera session per camera, in ``[cameras]`` order.

        A one-camera session gives ``[self]``.  Each sub-session has the camera's
        rows only (their ``line`` still that of ``spheres.csv``), the camera's
        name (:attr:`camera_name`) and its :attr:`problem`, if any; the
        warnings of ``spheres.csv`` go with the camera whose rows they name, or
        with the first camera.
        """
        if not self.cameras:
            return [self]
        line_camera = {f"line {r.line}": r.camera for r in self.rows}
        first = self.cameras[0].name

        def owner(warning: str) -> str | None:
            return line_camera.get(warning.split(":", 1)[0], first)

        out = []
        for cam in self.cameras:
            rows = [r for r in self.rows if r.camera == cam.name]
            warns = tuple(w for w in self.warnings if owner(w) == cam.name)
            out.append(Session(root=self.root, camera=cam.camera, camera_path=cam.path,
                               diameter_mm=self.diameter_mm, rows=rows,
                               points_path=self.points_path, warnings=warns,
                               camera_name=cam.name,
                               problems=tuple(p for p in self.problems if p[0] == cam.name)))
        return out

    @property
    def groups(self) -> list[int]:
        """The distinct group numbers, sorted."""
        return sorted({r.group for r in self.rows})

    def rows_of(self, group: int) -> list[SessionRow]:
        return [r for r in self.rows if r.group == group]

    @property
    def cmm_mm(self) -> np.ndarray:
        """All CMM points, shape (N, 3), mm."""
        return np.array([r.cmm_mm for r in self.rows], dtype=np.float64).reshape(-1, 3)


def _session_toml(path: Path) -> tuple[Path, Path]:
    """(folder, session.toml) from a folder or a session.toml path."""
    if path.is_dir():
        return path, path / "session.toml"
    return path.parent, path


def load_session(path: str | Path) -> Session:
    """Read a session folder (or its ``session.toml``) and check every row.

    Parameters
    ----------
    path : str or Path
        The session folder or its ``session.toml``.

    Returns
    -------
    Session

    Raises
    ------
    InputError
        For a missing or malformed file, key or row; the message names the file,
        the key or ``line N`` of ``spheres.csv``, and what was expected.
    """
    root, toml_path = _session_toml(Path(path))
    meta = read_toml(toml_path,
                     expected="a session folder with session.toml (docs/formats/session.md)")

    def text_key(key: str, default: str) -> str:
        value = meta.get(key, default)
        if not isinstance(value, str) or not value:
            raise InputError("not a path", file=toml_path, where=key,
                             expected="a file name relative to the session folder")
        return value

    cameras = _cameras_table(meta, toml_path, root)
    camera_path = cameras[0].path if cameras else root / text_key("camera", "camera.yaml")
    points_path = root / text_key("points", "spheres.csv")
    target = meta.get("target")
    if not isinstance(target, dict):
        raise InputError("missing table", file=toml_path, where="[target]",
                         expected="a [target] table with diameter_mm")
    dia = target.get("diameter_mm")
    if isinstance(dia, bool) or not isinstance(dia, int | float):
        raise InputError("missing or not a number" if dia is None else "not a number",
                         file=toml_path, where="target.diameter_mm",
                         expected="the sphere diameter in mm, e.g. 25.0")
    if not (math.isfinite(dia) and dia > 0):
        raise InputError(f"must be positive, got {dia}", file=toml_path,
                         where="target.diameter_mm", expected="a positive diameter in mm")
    camera = cameras[0].camera if cameras else Camera.load(camera_path)
    names = tuple(c.name for c in cameras) or None
    rows, warnings, problems = _read_points(points_path, root, names)
    return Session(root=root, camera=camera, camera_path=camera_path, diameter_mm=float(dia),
                   rows=rows, points_path=points_path, warnings=tuple(warnings),
                   cameras=cameras, problems=tuple(problems))


def _cameras_table(meta: dict[str, Any], toml_path: Path, root: Path
                   ) -> tuple[SessionCamera, ...]:
    """``[cameras]``: name -> intrinsics file, each loaded; ``()`` without the table."""
    if "cameras" not in meta:
        return ()
    if "camera" in meta:
        raise InputError("both camera and [cameras]", file=toml_path, where="camera",
                         expected="camera = FILE for one camera, or a [cameras] table "
                                  "(name = FILE) for several")
    table = meta["cameras"]
    if not isinstance(table, dict) or not table:
        raise InputError("not a table of cameras", file=toml_path, where="[cameras]",
                         expected='a table name = "intrinsics.yaml", e.g. top = "top.yaml"')
    out = []
    for name, value in table.items():
        if not is_camera_name(name):
            raise InputError(f"bad camera name {name!r}", file=toml_path,
                             where=f"[cameras].{name}", expected=CAMERA_NAME_EXPECTED)
        if not isinstance(value, str) or not value:
            raise InputError(f"bad value {value!r}", file=toml_path, where=f"[cameras].{name}",
                             expected="the camera's intrinsics file relative to the "
                                      "session folder")
        path = root / value
        out.append(SessionCamera(name, Camera.load(path), path))
    return tuple(out)


def _read_points(path: Path, root: Path, cameras: tuple[str, ...] | None = None
                 ) -> tuple[list[SessionRow], list[str], list[tuple[str, str]]]:
    if not path.is_file():
        raise InputError("file not found", file=path,
                         expected="spheres.csv with columns image,group,x_mm,y_mm,z_mm")
    try:
        raw_text = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", file=path) from None
    text = raw_text.decode("utf-8-sig", errors="replace")
    warnings: list[str] = []
    lines = text.splitlines()
    cut_line = None
    if text and not text.endswith(("\n", "\r")):
        cut_line = len(lines)
    reader = csv.reader(io.StringIO(text, newline=""))
    problems: list[tuple[str, str]] = []
    try:
        rows = _parse_points(reader, path, root, cut_line, warnings, cameras, problems)
        if cut_line is not None:  # (after the rows' own warnings: in line order)
            warnings.append(f"line {cut_line}: no line end at the end of the file (cut off "
                            "while being written?); its row is used as read")
        return rows, warnings, problems
    except csv.Error as exc:
        # oversized fields (beyond csv.field_size_limit), NUL bytes, a stray quote
        raise InputError(f"not valid CSV: {exc}", file=path, where=f"line {reader.line_num}",
                         expected="one row per image: image,group,x_mm,y_mm,z_mm") from None


def _parse_points(reader: Any, path: Path, root: Path, cut_line: int | None,
                  warnings: list[str], cameras: tuple[str, ...] | None = None,
                  problems: list[tuple[str, str]] | None = None) -> list[SessionRow]:
    try:
        header = next(reader)
    except StopIteration:
        raise InputError("empty file", file=path, where="line 1",
                         expected="a header image,group,x_mm,y_mm,z_mm") from None
    names = [h.strip() for h in header]
    missing = [c for c in ("image", "x_mm", "y_mm", "z_mm") if c not in names]
    if missing:
        raise InputError(f"missing column{'s' if len(missing) > 1 else ''} "
                         f"{', '.join(missing)}", file=path, where="line 1",
                         expected="a header image,group,x_mm,y_mm,z_mm (group optional)")
    col = {n: names.index(n) for n in ("image", "group", "x_mm", "y_mm", "z_mm", "camera",
                                       *_SEED_COLS)
           if n in names}
    if "camera" in col and cameras is None:
        raise InputError("a camera column in a session of one camera", file=path,
                         where="line 1",
                         expected="no camera column, or a [cameras] table in session.toml "
                                  "naming each camera's intrinsics file")
    if cameras is not None and len(cameras) > 1 and "camera" not in col:
        raise InputError("missing column camera", file=path, where="line 1",
                         expected="a camera column naming each row's camera (one of "
                                  f"{', '.join(cameras)}, the [cameras] of session.toml)")
    seeds_given = [c for c in _SEED_COLS if c in col]
    if seeds_given and len(seeds_given) != len(_SEED_COLS):
        raise InputError(f"seed columns {', '.join(seeds_given)} without "
                         f"{', '.join(c for c in _SEED_COLS if c not in col)}",
                         file=path, where="line 1",
                         expected="all three of seed_u_px,seed_v_px,seed_r_px or none")
    rows: list[SessionRow] = []
    seen: dict[tuple[str, ...], int] = {}
    duplicates: set[int] = set()

    def bad(message: str, lineno: int, expected: str) -> InputError:
        if lineno == cut_line:
            message += " (the last line has no line end: cut off while being written?)"
        return InputError(message, file=path, where=f"line {lineno}", expected=expected)

    while True:
        try:
            rec = next(reader)
        except StopIteration:
            break
        lineno = reader.line_num
        if not rec or all(not f.strip() for f in rec):
            continue
        if len(rec) < len(names):
            raise bad(f"has {len(rec)} fields", lineno,
                      f"{len(names)} fields ({','.join(names)})")
        name = rec[col["image"]].strip()
        if not name:
            raise bad("empty image path", lineno,
                      "an image file relative to the session folder")
        xyz = []
        for key in ("x_mm", "y_mm", "z_mm"):
            raw = rec[col[key]].strip()
            try:
                value = float(raw)
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                raise bad(f"{key} is not a number: {raw!r}", lineno, "a coordinate in mm")
            xyz.append(value)
        group = 0
        if "group" in col:
            raw = rec[col["group"]].strip()
            if raw:
                try:
                    group = int(raw)
                except ValueError:
                    raise bad(f"group is not an integer: {raw!r}", lineno,
                              "an integer group number") from None
        row_camera = None
        if cameras is not None:
            row_camera = rec[col["camera"]].strip() if "camera" in col else cameras[0]
            if row_camera not in cameras:
                raise bad(f"unknown camera {row_camera!r}" if row_camera else "no camera",
                          lineno, f"one of {', '.join(cameras)} (the [cameras] of "
                                  "session.toml)")
        image = root / name
        problem = None
        fields = tuple(f.strip() for f in rec)
        if fields in seen:
            duplicates.add(lineno)
            problem = f"exact duplicate of line {seen[fields]} (used once)"
            warnings.append(f"line {lineno}: an exact duplicate of line {seen[fields]}; "
                            "the row is used once")
        else:
            seen[fields] = lineno
            if not image_suffix_ok(name):
                problem = ("not an image file name (expected .png, .tif, .tiff, .jpg, "
                           ".jpeg, .pgm or .bmp)")
            elif not image.is_file():
                problem = "image not found"
        rows.append(SessionRow(image=image, group=group, cmm_mm=np.array(xyz), line=lineno,
                               name=name, seed_px=_seed(rec, col, path, lineno),
                               problem=problem, camera=row_camera))
    if not rows:
        raise InputError("no rows", file=path, expected="one row per image")
    if cameras is not None:
        _camera_problems(rows, duplicates, cameras, path, problems)
        return rows
    counts = Counter(r.group for r in rows if r.line not in duplicates)
    for g, k in sorted(counts.items()):
        if k < MIN_ROWS_PER_GROUP:
            first = next(r.line for r in rows if r.group == g)
            raise InputError(f"group {g} has {k} row{'s' if k != 1 else ''}", file=path,
                             where=f"line {first}",
                             expected=f"at least {MIN_ROWS_PER_GROUP} rows per group")
    return rows


def _camera_problems(rows: list[SessionRow], duplicates: set[int], cameras: tuple[str, ...],
                     path: Path, problems: list[tuple[str, str]] | None) -> None:
    """Each camera needs at least 6 rows per group: else a problem of that camera only."""
    for cam in cameras:
        mine = [r for r in rows if r.camera == cam and r.line not in duplicates]
        if not mine:
            reason = f"{path}: no row names camera {cam!r}"
        else:
            counts = Counter(r.group for r in mine)
            short = [(g, k) for g, k in sorted(counts.items()) if k < MIN_ROWS_PER_GROUP]
            if not short:
                continue
            g, k = short[0]
            first = next(r.line for r in mine if r.group == g)
            reason = (f"{path}: line {first}: camera {cam!r} has {k} row{'s' if k != 1 else ''}"
                      f" in group {g} (at least {MIN_ROWS_PER_GROUP} rows per group and "
                      "camera)")
        if problems is not None:
            problems.append((cam, reason))


_SEED_COLS = ("seed_u_px", "seed_v_px", "seed_r_px")


def _seed(rec: list[str], col: dict[str, int], path: Path, lineno: int
          ) -> tuple[float, float, float] | None:
    """The row's seed ``(u, v, r)`` px, None when its seed fields are empty (or absent)."""
    if _SEED_COLS[0] not in col:
        return None
    raw = [rec[col[c]].strip() if col[c] < len(rec) else "" for c in _SEED_COLS]
    if not any(raw):
        return None
    vals = []
    for key, text in zip(_SEED_COLS, raw):
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        if not math.isfinite(v) or (key == "seed_r_px" and not v > 0):
            raise InputError(f"{key} is not {'a positive' if key == 'seed_r_px' else 'a'} "
                             f"number: {text!r}", file=path, where=f"line {lineno}",
                             expected="the three seed columns empty, or an approximate "
                                      "centre (px) and radius (px, > 0) of the sphere's image")
        vals.append(v)
    return vals[0], vals[1], vals[2]


def write_session(
    root: str | Path, camera: Camera, diameter_mm: float,
    rows: Iterable[tuple[str, int, Any]],
    *, camera_name: str = "camera.yaml", points_name: str = "spheres.csv",
) -> Path:
    """Write ``session.toml``, ``camera.yaml`` and ``spheres.csv`` into ``root``.

    Parameters
    ----------
    root : str or Path
        The session folder (created if needed); images are the caller's.
    camera : Camera
    diameter_mm : float
    rows : iterable of (image, group, (x_mm, y_mm, z_mm))
        ``image`` relative to ``root``.

    Returns
    -------
    Path
        The folder.
    """
    root = Path(root)
    atomic_write(root / "session.toml",
                 f'camera = "{camera_name}"\npoints = "{points_name}"\n\n'
                 f"[target]\ndiameter_mm = {float(diameter_mm)!r}   # the standard sphere\n")
    camera.save(root / camera_name)
    with atomic_open(root / points_name, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["image", "group", "x_mm", "y_mm", "z_mm"])
        for image, group, xyz in rows:
            w.writerow([image, int(group), *(f"{float(v):.6f}" for v in xyz)])
    return root


def write_session_cameras(
    root: str | Path, cameras: Iterable[tuple[str, Camera]], diameter_mm: float,
    rows: Iterable[tuple[str, int, str, Any]], *, points_name: str = "spheres.csv",
) -> Path:
    """Write a session of several cameras: ``session.toml`` with ``[cameras]``, one
    ``NAME.yaml`` per camera and ``spheres.csv`` with the ``camera`` column.

    Parameters
    ----------
    root : str or Path
    cameras : iterable of (name, Camera)
    diameter_mm : float
    rows : iterable of (image, group, camera name, (x_mm, y_mm, z_mm))

    Returns
    -------
    Path
        The folder.
    """
    root = Path(root)
    cams = list(cameras)
    for name, _ in cams:
        if not is_camera_name(name):
            raise ValueError(f"bad camera name {name!r}: {CAMERA_NAME_EXPECTED}")
    table = "".join(f'{name} = "{name}.yaml"\n' for name, _ in cams)
    atomic_write(root / "session.toml",
                 f'points = "{points_name}"\n\n[cameras]\n{table}\n'
                 f"[target]\ndiameter_mm = {float(diameter_mm)!r}   # the standard sphere\n")
    for name, cam in cams:
        cam.save(root / f"{name}.yaml")
    with atomic_open(root / points_name, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["image", "group", "camera", "x_mm", "y_mm", "z_mm"])
        for image, group, cam_name, xyz in rows:
            w.writerow([image, int(group), cam_name, *(f"{float(v):.6f}" for v in xyz)])
    return root


# -------------------------------------------------------------------- truth
@dataclass(frozen=True)
class TruthObservation:
    """One image's ground truth (docs/formats/simulator.md ``observations``).

    ``extra`` holds the optional keys (e.g. ``diameter_px``, ``occluded_fraction``,
    ``clutter``).
    """

    image: str
    group: int
    cmm_mm: np.ndarray
    center_cam_mm: np.ndarray
    center_px: np.ndarray
    ellipse_center_px: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"image": self.image, "group": int(self.group),
                "cmm_mm": [float(v) for v in self.cmm_mm],
                "center_cam_mm": [float(v) for v in self.center_cam_mm],
                "center_px": [float(v) for v in self.center_px],
                "ellipse_center_px": [float(v) for v in self.ellipse_center_px],
                **self.extra}


@dataclass(frozen=True)
class BadRow:
    """A row made unusable on purpose (``why``: e.g. "no sphere")."""

    image: str
    why: str
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"image": self.image, "why": self.why, **self.extra}


@dataclass(frozen=True)
class Truth:
    """The simulator's ground truth of a session (``truth.json``).

    Parameters
    ----------
    camera : Camera
    sphere_diameter_mm : float
    cmm2camera : RigidTransform
        ``X_camera = R @ X_cmm + T`` (equation 9 angles in ``euler_xyz_rad``).
    observations : list of TruthObservation
    bad_rows : list of BadRow
    extra : dict
        Other top-level keys (preset name, seed, ...).
    cameras : dict
        A session of several cameras: name -> (Camera, cmm2camera) of every camera
        (``cameras`` in truth.json; the top level is the first camera's, and each
        observation has its ``camera`` in ``extra``).  Empty for one camera.
    """

    camera: Camera
    sphere_diameter_mm: float
    cmm2camera: RigidTransform
    observations: list[TruthObservation]
    bad_rows: list[BadRow] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    cameras: dict[str, tuple[Camera, RigidTransform]] = field(default_factory=dict)

    def by_image(self) -> dict[str, TruthObservation]:
        return {o.image: o for o in self.observations}

    def for_camera(self, name: str) -> Truth:
        """The truth of one camera of a session of several (KeyError if none)."""
        camera, pose = self.cameras[name]
        return Truth(camera, self.sphere_diameter_mm, pose,
                     [o for o in self.observations if o.extra.get("camera") == name],
                     [b for b in self.bad_rows if b.extra.get("camera") == name],
                     dict(self.extra))

    def to_json(self) -> dict[str, Any]:
        cam = self.camera.to_dict()
        out = {"format": TRUTH_FORMAT, "camera": cam,
               "sphere_diameter_mm": float(self.sphere_diameter_mm),
               "cmm_to_camera": self.cmm2camera.to_json()}
        if self.cameras:
            out["cameras"] = {name: {"camera": c.to_dict(), "cmm_to_camera": pose.to_json()}
                              for name, (c, pose) in self.cameras.items()}
        return {**out,
                "observations": [o.to_json() for o in self.observations],
                "bad_rows": [b.to_json() for b in self.bad_rows],
                **self.extra}


def write_truth(path: str | Path, truth: Truth) -> Path:
    """Write ``truth.json`` (docs/formats/simulator.md), one observation per line."""
    p = Path(path)
    data = truth.to_json()
    lines = []
    for key, value in data.items():
        if key in ("observations", "bad_rows") and value:
            body = ",\n".join("  " + json.dumps(v) for v in value)
            lines.append(f"{json.dumps(key)}: [\n{body}\n ]")
        else:
            lines.append(f"{json.dumps(key)}: {json.dumps(value)}")
    atomic_write(p, "{\n " + ",\n ".join(lines) + "\n}\n")
    return p


def _vec(obj: dict[str, Any], key: str, n: int, file: Path, where: str) -> np.ndarray:
    if key not in obj:
        raise InputError("missing key", file=file, where=f"{where}.{key}",
                         expected=f"{n} numbers")
    try:
        v = np.asarray(obj[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("not numeric", file=file, where=f"{where}.{key}",
                         expected=f"{n} numbers") from None
    if v.shape != (n,):
        raise InputError(f"has shape {v.shape}", file=file, where=f"{where}.{key}",
                         expected=f"{n} numbers")
    return v


def load_truth(path: str | Path) -> Truth:
    """Read ``truth.json`` (a path to it, or the session folder holding it).

    Raises
    ------
    InputError
        Naming the file and key for a missing or malformed file.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "truth.json"
    data = read_json_object(p, expected="truth.json (docs/formats/simulator.md)",
                            format_id=TRUTH_FORMAT)
    if not isinstance(data.get("camera"), dict):
        raise InputError("missing key", file=p, where="camera", expected="a camera object")
    camera = Camera._from_mapping(data["camera"], p)
    dia = data.get("sphere_diameter_mm")
    if isinstance(dia, bool) or not isinstance(dia, int | float) or not dia > 0:
        raise InputError("missing or not positive", file=p, where="sphere_diameter_mm",
                         expected="a diameter in mm")
    pose = RigidTransform.from_json(data.get("cmm_to_camera"), file=p)
    obs_raw = data.get("observations")
    if not isinstance(obs_raw, list):
        raise InputError("missing key", file=p, where="observations", expected="a list")
    known = {"image", "group", "cmm_mm", "center_cam_mm", "center_px", "ellipse_center_px"}
    obs = []
    for i, o in enumerate(obs_raw):
        where = f"observations[{i}]"
        if not isinstance(o, dict) or not isinstance(o.get("image"), str):
            raise InputError("not an observation", file=p, where=where,
                             expected="an object with image, cmm_mm, center_px, ...")
        obs.append(TruthObservation(
            image=o["image"], group=int(o.get("group", 0)),
            cmm_mm=_vec(o, "cmm_mm", 3, p, where),
            center_cam_mm=_vec(o, "center_cam_mm", 3, p, where),
            center_px=_vec(o, "center_px", 2, p, where),
            ellipse_center_px=_vec(o, "ellipse_center_px", 2, p, where),
            extra={k: v for k, v in o.items() if k not in known}))
    bad = []
    for i, b in enumerate(data.get("bad_rows", []) or []):
        if not isinstance(b, dict) or not isinstance(b.get("image"), str):
            raise InputError("not a bad row", file=p, where=f"bad_rows[{i}]",
                             expected='{"image": ..., "why": ...}')
        bad.append(BadRow(b["image"], str(b.get("why", "")),
                          {k: v for k, v in b.items() if k not in ("image", "why")}))
    cameras: dict[str, tuple[Camera, RigidTransform]] = {}
    raw_cams = data.get("cameras", {})
    if not isinstance(raw_cams, dict):
        raise InputError("not an object", file=p, where="cameras",
                         expected="camera name -> {camera, cmm_to_camera}")
    for name, entry in raw_cams.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("camera"), dict):
            raise InputError("not a camera", file=p, where=f"cameras.{name}",
                             expected="an object with camera and cmm_to_camera")
        cameras[name] = (Camera._from_mapping(entry["camera"], p),
                         RigidTransform.from_json(entry.get("cmm_to_camera"), file=p,
                                                  where=f"cameras.{name}.cmm_to_camera"))
    top = {"format", "camera", "sphere_diameter_mm", "cmm_to_camera", "observations",
           "bad_rows", "cameras"}
    return Truth(camera=camera, sphere_diameter_mm=float(dia), cmm2camera=pose,
                 observations=obs, bad_rows=bad,
                 extra={k: v for k, v in data.items() if k not in top}, cameras=cameras)


def image_suffix_ok(name: str) -> bool:
    """Whether a file name has one of the image suffixes docs/formats/session.md allows."""
    return Path(name).suffix.lower() in _IMAGE_SUFFIXES
