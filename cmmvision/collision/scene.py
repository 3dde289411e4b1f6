"""The workspace scene: ``scene.toml`` (docs/formats/scene.md) -> :class:`Scene`.

A scene lists solid objects (meshes or primitives) with their poses in CMM
coordinates, the probe, the safety thresholds, the optional machine model and
tracking limits.  :func:`load_scene` checks every key and raises
:class:`~cmmvision.exceptions.InputError` naming the file and key for
anything malformed.  Meshes are loaded with trimesh, repaired (merge
vertices, drop degenerate faces, fix normals, fill holes) and rejected when
still not watertight, because every object is a solid.  Loaded meshes are
cached in memory by (path, size, mtime), so a scene reloads fast.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from cmmvision.collision.machine import MachineModel, load_machine
from cmmvision.collision.probe import ProbeSpec, probe_from_table
from cmmvision.exceptions import InputError
from cmmvision.fileio import check_keys, read_toml
from cmmvision.frames import RigidTransform
from cmmvision.naming import CAMERA_NAME_EXPECTED, is_camera_name

SCENE_KEYS = {"units", "description", "machine", "probe", "safety", "tracking", "object", "tool",
              "camera"}
MACHINE_KEYS = {"file", "travel_mm", "home_mm", "head_index_deg"}
OBJECT_KEYS = {"name", "mesh", "box_mm", "cylinder_mm", "sphere_mm", "translation_mm",
               "euler_xyz_deg", "marker"}
SHAPE_KEYS = ("mesh", "box_mm", "cylinder_mm", "sphere_mm")
MARKER_KEYS = {"dictionary", "id", "size_mm", "translation_mm", "euler_xyz_deg",
               "rests_on_table"}
CAMERA_KEYS = {"name", "calibration", "source", "reference", "watch"}
MESH_SUFFIXES = {".stl", ".obj", ".ply", ".glb", ".gltf", ".off"}
TABLE = "table"

#: ``[safety] uncertainty_k`` when the scene does not say: 3 standard deviations.
DEFAULT_UNCERTAINTY_K = 3.0
#: The largest ``uncertainty_k`` a scene may ask for (beyond it a typo is likelier).
MAX_UNCERTAINTY_K = 10.0

_MESH_CACHE: dict[tuple[str, int, int], trimesh.Trimesh] = {}


@dataclass(frozen=True)
class Safety:
    """Thresholds of a scene: below ``clearance_mm`` a warning, below ``stop_mm`` a collision.

    ``uncertainty_k``: objects whose pose a camera measured are inflated by this many
    standard deviations of their pose uncertainty (:mod:`cmmvision.collision.uncertainty`;
    0 turns the inflation off).
    """

    clearance_mm: float = 5.0
    stop_mm: float = 0.5
    uncertainty_k: float = DEFAULT_UNCERTAINTY_K

    def __post_init__(self) -> None:
        if not (0.0 <= self.stop_mm <= self.clearance_mm) or not np.isfinite(self.clearance_mm):
            raise ValueError(f"need 0 <= stop_mm <= clearance_mm, got stop_mm={self.stop_mm}, "
                             f"clearance_mm={self.clearance_mm}")
        if not 0.0 <= self.uncertainty_k <= MAX_UNCERTAINTY_K:
            raise ValueError(f"need 0 <= uncertainty_k <= {MAX_UNCERTAINTY_K:g}, got "
                             f"{self.uncertainty_k}")


@dataclass(frozen=True)
class Tracking:
    """``[tracking]``: the height bound of unknown obstacles and the allowed pose deviation."""

    max_height_mm: float = 300.0
    max_deviation_mm: float = 2.0


@dataclass(frozen=True)
class Marker:
    """``[object.marker]``: a fiducial on an object (for the tracking engine).

    ``marker2object`` maps marker-frame points (OpenCV's marker frame) to the object frame.
    """

    dictionary: str
    id: int
    size_mm: float
    marker2object: RigidTransform
    rests_on_table: bool = False

    def corners_object_mm(self) -> np.ndarray:
        """The four corners in cv2.aruco's order, in the object frame, shape (4, 3)."""
        s = 0.5 * self.size_mm
        c = np.array([[-s, s, 0.0], [s, s, 0.0], [s, -s, 0.0], [-s, -s, 0.0]])
        return self.marker2object.apply(c)


@dataclass(frozen=True)
class SceneObject:
    """One solid of the scene.

    Parameters
    ----------
    name : str
    kind : str
        ``'mesh'``, ``'box'``, ``'cylinder'`` or ``'sphere'``.
    mesh : trimesh.Trimesh
        The solid in its object frame (primitives tessellated, for display and
        the inside test; the engine uses exact fcl primitives for them).
    pose : RigidTransform
        ``object2cmm``, the nominal pose from the file.
    marker : Marker or None
    params : tuple of float
        Primitive sizes: box ``(x, y, z)``, cylinder ``(radius, height)``, sphere ``(radius,)``.
    source : Path or None
        The mesh file.
    """

    name: str
    kind: str
    mesh: trimesh.Trimesh = field(repr=False)
    pose: RigidTransform
    marker: Marker | None = None
    params: tuple[float, ...] = ()
    source: Path | None = None


@dataclass(frozen=True)
class SceneCamera:
    """``[[camera]]``: one camera that watches the cell (docs/formats/scene.md).

    Only the declaration: the calibration is read by
    :func:`cmmvision.calibration.cameras.load_scene_cameras` (the collision package
    knows nothing of cameras).

    Parameters
    ----------
    name : str
        Unique in the scene; letters, digits, ``_``, ``.`` and ``-``.
    calibration : Path
        The camera's ``calibration.json``, absolute (the file says it relative to
        the scene's folder).
    source : str or None
        A device index (``"0"``), ``"sim"``, or a video file or image folder as an
        absolute path (resolved against the scene's folder); None: not given (a
        command line gives it).
    reference : Path or None
        Image of the empty table from this camera, absolute.
    index : int
        Position in the file (``camera[index]``), for messages.
    watch : str or None
        A scene object whose marker is fixed in this camera's view: the monitor
        re-measures it to notice a knocked camera (:mod:`cmmvision.monitor.watch`).
    """

    name: str
    calibration: Path
    source: str | None = None
    reference: Path | None = None
    index: int = 0
    watch: str | None = None

    @property
    def where(self) -> str:
        """The camera's key prefix in messages: ``camera 'top'``."""
        return f"camera {self.name!r}"


@dataclass(frozen=True)
class Scene:
    """A parsed ``scene.toml``."""

    path: Path | None
    objects: tuple[SceneObject, ...]
    probe: ProbeSpec = field(default_factory=ProbeSpec)
    safety: Safety = field(default_factory=Safety)
    tracking: Tracking = field(default_factory=Tracking)
    machine: MachineModel | None = None
    table_z_mm: float = 0.0
    #: ``[machine] travel_mm``: tip-centre limits per axis (a scene without a machine
    #: file), shape (3, 2), or None.
    travel_mm: np.ndarray | None = None
    #: ``[machine] home_mm``: the head pivot at Home (overrides the machine file's).
    home_mm: np.ndarray | None = None
    #: ``[machine] head_index_deg``: the head reaches multiples of this (0: any angle).
    head_index_deg: float = 7.5
    #: ``[[tool]]``: named tools the CMM may mount, in file order (empty: the
    #: ``[probe]`` stands for every tool).
    tools: tuple[tuple[str, ProbeSpec], ...] = ()
    #: ``[[camera]]``: the cameras that watch the cell, in file order (empty: the
    #: command line gives the camera).
    cameras: tuple[SceneCamera, ...] = ()

    def camera(self, name: str) -> SceneCamera:
        """The ``[[camera]]`` called ``name`` (KeyError if none)."""
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(name)

    def object(self, name: str) -> SceneObject:
        """The object called ``name`` (KeyError if none)."""
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise KeyError(name)


def _number(value: Any, file: Path, where: str, expected: str = "a number",
            positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise InputError(f"bad value {value!r}", file=file, where=where, expected=expected)
    if positive and value <= 0:
        raise InputError(f"bad value {value!r}", file=file, where=where,
                         expected=f"{expected} > 0")
    return float(value)


def _vector(value: Any, n: int, file: Path, where: str, expected: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n:
        raise InputError(f"bad value {value!r}", file=file, where=where, expected=expected)
    return np.array([_number(v, file, where, expected) for v in value])


def _pose(table: Mapping[str, Any], file: Path, where: str) -> RigidTransform:
    t = _vector(table.get("translation_mm", [0.0, 0.0, 0.0]), 3, file,
                f"{where}.translation_mm", "[x, y, z] in mm")
    e = _vector(table.get("euler_xyz_deg", [0.0, 0.0, 0.0]), 3, file,
                f"{where}.euler_xyz_deg", "[alpha, beta, gamma] in degrees")
    return RigidTransform.from_euler_xyz_deg(e, t)


def load_mesh(path: str | Path, *, file: str | Path | None = None,
              where: str | None = None) -> trimesh.Trimesh:
    """Load a mesh file as one watertight ``trimesh.Trimesh`` (repaired if needed).

    Parameters
    ----------
    path : str or Path
        STL, OBJ, PLY, GLB/glTF or OFF.
    file, where : optional
        The scene file and key, for error messages.

    Raises
    ------
    InputError
        Missing file, unreadable mesh, no triangles, or not watertight after repair.
    """
    p = Path(path)
    ctx_file = file if file is not None else p
    if not p.is_file():
        raise InputError(f"mesh file not found: {p}", file=ctx_file, where=where,
                         expected="an existing STL, OBJ, PLY, GLB or OFF file")
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"unsupported mesh format {p.suffix!r}", file=ctx_file, where=where,
                         expected="STL, OBJ, PLY, GLB or OFF")
    st = p.stat()
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    cached = _MESH_CACHE.get(key)
    if cached is not None:
        return cached

    def build() -> trimesh.Trimesh:
        try:
            loaded = trimesh.load(str(p), force="mesh", process=True)
        except Exception as exc:  # trimesh raises many types for bad files
            raise InputError(f"cannot read mesh {p.name} ({exc})", file=ctx_file,
                             where=where) from None
        if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
            raise InputError(f"mesh {p.name} has no triangles", file=ctx_file, where=where)
        mesh = repair_mesh(loaded)
        if not mesh.is_watertight:
            raise InputError(f"mesh {p.name} is not watertight even after repair "
                             "(merge vertices, fix normals, fill holes)", file=ctx_file,
                             where=where, expected="a closed surface (objects are solids)")
        return mesh

    from cmmvision.collision.bvhcache import cached_mesh  # (the repaired mesh, on disk)

    mesh = cached_mesh(p, build)
    _MESH_CACHE[key] = mesh
    return mesh


def repair_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Merge vertices, drop degenerate and duplicate faces, fill holes, orient outward."""
    m = mesh.copy()
    m.merge_vertices()
    m.update_faces(m.nondegenerate_faces())
    m.update_faces(m.unique_faces())
    m.remove_unreferenced_vertices()
    if not m.is_watertight:
        trimesh.repair.fill_holes(m)
    trimesh.repair.fix_normals(m)
    if m.is_watertight and m.volume < 0:
        m.invert()
    return m


def primitive_mesh(kind: str, params: tuple[float, ...]) -> trimesh.Trimesh:
    """A tessellation of a primitive centred at its origin (for display and inside tests)."""
    if kind == "box":
        return trimesh.creation.box(extents=params)
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=params[0], height=params[1], sections=64)
    if kind == "sphere":
        return trimesh.creation.icosphere(subdivisions=3, radius=params[0])
    raise ValueError(f"unknown primitive {kind!r}")


def _probe(table: Any, file: Path, where: str = "[probe]") -> ProbeSpec:
    """``[probe]`` (or a ``[[tool]]``), optionally based on a probe file (``file =
    "../models/probes/x.toml"``, an optional key: the probe file's keys, overridden by
    the scene's)."""
    if not isinstance(table, Mapping):
        raise InputError("not a table", file=file, where=where, expected="a TOML table")
    if "file" not in table:
        return probe_from_table(table, file=file, where=where)
    ref = table["file"]
    if not isinstance(ref, str):
        raise InputError(f"bad value {ref!r}", file=file, where=f"{where}.file",
                         expected="a path to a probe TOML file")
    ppath = (file.parent / ref).resolve()
    if not ppath.is_file():
        raise InputError(f"probe file not found: {ppath}", file=file, where=f"{where}.file")
    base = read_toml(ppath, expected="a probe TOML file")
    probe_from_table(base, file=ppath, where="probe")
    merged = {**base, **{k: v for k, v in table.items() if k != "file"}}
    return probe_from_table(merged, file=file, where=where)


def _marker(table: Any, file: Path, where: str) -> Marker:
    check_keys(table, MARKER_KEYS, file=file, where=where)
    for key in ("dictionary", "id", "size_mm"):
        if key not in table:
            raise InputError("missing key", file=file, where=f"{where}.{key}")
    dictionary = table["dictionary"]
    if not isinstance(dictionary, str) or not dictionary.startswith("DICT_"):
        raise InputError(f"bad value {dictionary!r}", file=file, where=f"{where}.dictionary",
                         expected="a cv2.aruco predefined dictionary such as DICT_APRILTAG_36h11")
    import cv2

    if not isinstance(getattr(cv2.aruco, dictionary, None), int):
        raise InputError(f"unknown dictionary {dictionary!r}", file=file,
                         where=f"{where}.dictionary",
                         expected="a cv2.aruco predefined dictionary such as DICT_APRILTAG_36h11")
    marker_id = table["id"]
    if isinstance(marker_id, bool) or not isinstance(marker_id, int) or marker_id < 0:
        raise InputError(f"bad value {marker_id!r}", file=file, where=f"{where}.id",
                         expected="a non-negative integer")
    size = _number(table["size_mm"], file, f"{where}.size_mm", "a length in mm", positive=True)
    rests = table.get("rests_on_table", False)
    if not isinstance(rests, bool):
        raise InputError(f"bad value {rests!r}", file=file, where=f"{where}.rests_on_table",
                         expected="true or false")
    return Marker(dictionary, int(marker_id), size, _pose(table, file, where), rests)


def _object(raw: Any, index: int, file: Path) -> SceneObject:
    where = f"object[{index}]"
    check_keys(raw, OBJECT_KEYS, file=file, where=where)
    name = raw.get("name")
    if not isinstance(name, str) or not name.strip():
        raise InputError("missing or empty name", file=file, where=f"{where}.name",
                         expected="a non-empty string")
    if name == TABLE:
        raise InputError("the name 'table' is reserved for the table plane", file=file,
                         where=f"{where}.name")
    where = f"object {name!r}"
    shapes = [k for k in SHAPE_KEYS if k in raw]
    if len(shapes) != 1:
        raise InputError(f"has {len(shapes)} shapes ({', '.join(shapes) or 'none'})", file=file,
                         where=where, expected="exactly one of mesh, box_mm, cylinder_mm, "
                         "sphere_mm")
    shape = shapes[0]
    pose = _pose(raw, file, where)
    marker = _marker(raw["marker"], file, f"{where}.marker") if "marker" in raw else None
    params: tuple[float, ...] = ()
    source = None
    if shape == "mesh":
        if not isinstance(raw["mesh"], str):
            raise InputError(f"bad value {raw['mesh']!r}", file=file, where=f"{where}.mesh",
                             expected="a path relative to the scene file")
        source = (file.parent / raw["mesh"]).resolve()
        mesh = load_mesh(source, file=file, where=f"{where}.mesh")
        kind = "mesh"
    else:
        kind = shape[: -len("_mm")]
        if kind == "box":
            vals = _vector(raw[shape], 3, file, f"{where}.{shape}", "[x, y, z] sizes > 0")
        elif kind == "cylinder":
            vals = _vector(raw[shape], 2, file, f"{where}.{shape}", "[radius, height] > 0")
        else:
            vals = np.array([_number(raw[shape], file, f"{where}.{shape}", "a radius in mm")])
        if np.any(vals <= 0):
            raise InputError(f"bad value {raw[shape]!r}", file=file, where=f"{where}.{shape}",
                             expected="positive sizes")
        params = tuple(float(v) for v in vals)
        mesh = primitive_mesh(kind, params)
    return SceneObject(name, kind, mesh, pose, marker, params, source)


def load_scene(path: str | Path) -> Scene:
    """Read ``scene.toml`` (docs/formats/scene.md).

    Parameters
    ----------
    path : str or Path
        The scene file; paths inside it are relative to its folder.

    Returns
    -------
    Scene

    Raises
    ------
    InputError
        Missing file, bad TOML, unknown keys, missing meshes, bad poses or
        thresholds, duplicate names: naming the file and key.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "scene.toml"
    data = read_toml(p, expected="a scene.toml file")
    return scene_from_dict(data, file=p)


def scene_from_dict(data: Mapping[str, Any], *, file: Path) -> Scene:
    """Build a :class:`Scene` from parsed TOML (see :func:`load_scene`)."""
    check_keys(data, SCENE_KEYS, file=file, where="scene")
    units = data.get("units", "mm")
    if units != "mm":
        raise InputError(f"bad value {units!r}", file=file, where="units", expected='"mm"')
    machine = None
    travel = home = None
    head_index = 7.5
    if "machine" in data:
        mt = data["machine"]
        check_keys(mt, MACHINE_KEYS, file=file, where="[machine]")
        if "file" in mt:
            mfile = mt["file"]
            if not isinstance(mfile, str):
                raise InputError("bad key", file=file, where="[machine].file",
                                 expected="a path to a machine TOML file")
            mpath = (file.parent / mfile).resolve()
            if not mpath.is_file():
                raise InputError(f"machine file not found: {mpath}", file=file,
                                 where="[machine].file")
            machine = load_machine(mpath)
        if "travel_mm" in mt:
            if machine is not None:
                raise InputError("travel_mm with a machine file", file=file,
                                 where="[machine].travel_mm",
                                 expected="travel_mm only without [machine].file (the "
                                          "machine file's travel_mm bounds the head pivot)")
            raw = mt["travel_mm"]
            rows = raw if isinstance(raw, list) and len(raw) == 3 else None
            if rows is None:
                raise InputError(f"bad value {raw!r}", file=file, where="[machine].travel_mm",
                                 expected="[[xmin, xmax], [ymin, ymax], [zmin, zmax]] in mm")
            travel = np.array([_vector(r, 2, file, "[machine].travel_mm",
                                       "[[xmin, xmax], [ymin, ymax], [zmin, zmax]] in mm")
                               for r in rows])
            if not np.all(travel[:, 0] < travel[:, 1]):
                raise InputError(f"bad value {raw!r}", file=file, where="[machine].travel_mm",
                                 expected="min < max on every axis")
        if "home_mm" in mt:
            home = _vector(mt["home_mm"], 3, file, "[machine].home_mm", "[x, y, z] in mm")
        if "head_index_deg" in mt:
            head_index = _number(mt["head_index_deg"], file, "[machine].head_index_deg",
                                 "an angle step in degrees (0: any angle)")
            if not 0.0 <= head_index <= 90.0:
                raise InputError(f"bad value {head_index!r}", file=file,
                                 where="[machine].head_index_deg",
                                 expected="0 <= head_index_deg <= 90")
    probe = _probe(data.get("probe", {}), file)
    safety_t = data.get("safety", {})
    check_keys(safety_t, {"clearance_mm", "stop_mm", "uncertainty_k"}, file=file,
               where="[safety]")
    clearance = _number(safety_t.get("clearance_mm", 5.0), file, "[safety].clearance_mm",
                        "a distance in mm")
    stop = _number(safety_t.get("stop_mm", 0.5), file, "[safety].stop_mm", "a distance in mm")
    if not 0.0 <= stop <= clearance:
        raise InputError(f"stop_mm = {stop} with clearance_mm = {clearance}", file=file,
                         where="[safety]", expected="0 <= stop_mm <= clearance_mm")
    k_sigma = _number(safety_t.get("uncertainty_k", DEFAULT_UNCERTAINTY_K), file,
                      "[safety].uncertainty_k", "a number of standard deviations")
    if not 0.0 <= k_sigma <= MAX_UNCERTAINTY_K:
        raise InputError(f"bad value {k_sigma!r}", file=file, where="[safety].uncertainty_k",
                         expected=f"a number of standard deviations, 0 <= uncertainty_k <= "
                                  f"{MAX_UNCERTAINTY_K:g} (0: no inflation)")
    tracking_t = data.get("tracking", {})
    check_keys(tracking_t, {"max_height_mm", "max_deviation_mm"}, file=file, where="[tracking]")
    tracking = Tracking(
        _number(tracking_t.get("max_height_mm", 300.0), file, "[tracking].max_height_mm",
                "a height in mm", positive=True),
        _number(tracking_t.get("max_deviation_mm", 2.0), file, "[tracking].max_deviation_mm",
                "a distance in mm", positive=True))
    raw_objects = data.get("object", [])
    if not isinstance(raw_objects, list):
        raise InputError("not an array of tables", file=file, where="object",
                         expected="[[object]] tables")
    objects = []
    seen: set[str] = set()
    for i, raw in enumerate(raw_objects):
        obj = _object(raw, i, file)
        if obj.name in seen:
            raise InputError(f"duplicate object name {obj.name!r}", file=file,
                             where=f"object[{i}].name", expected="unique names")
        seen.add(obj.name)
        objects.append(obj)
    tools = _tools(data.get("tool", []), file)
    cameras = _cameras(data.get("camera", []), file)
    markers = {o.name: o.marker is not None for o in objects}
    for c in cameras:
        if c.watch is not None and not markers.get(c.watch, False):
            raise InputError(f"{c.watch!r} is " + ("an object without a marker"
                                                    if c.watch in markers else "no object"),
                             file=file, where=f"{c.where}.watch",
                             expected="the name of an object with an [object.marker]")
    table_z = machine.table_z_mm if machine is not None else 0.0
    return Scene(file, tuple(objects), probe, Safety(clearance, stop, k_sigma), tracking,
                 machine, table_z, travel, home, head_index, tools, cameras)


def _path_value(table: Mapping[str, Any], key: str, file: Path, where: str,
                expected: str) -> Path | None:
    if key not in table:
        return None
    value = table[key]
    if not isinstance(value, str) or not value.strip():
        raise InputError(f"bad value {value!r}", file=file, where=f"{where}.{key}",
                         expected=expected)
    return (file.parent / value).resolve()


def _cameras(raw: Any, file: Path) -> tuple[SceneCamera, ...]:
    """``[[camera]]``: ``name``, ``calibration`` (required), ``source``, ``reference``."""
    if not isinstance(raw, list):
        raise InputError("not an array of tables", file=file, where="camera",
                         expected="[[camera]] tables")
    out: list[SceneCamera] = []
    for i, table in enumerate(raw):
        where = f"camera[{i}]"
        check_keys(table, CAMERA_KEYS, file=file, where=where)
        name = table.get("name")
        if name is None:
            raise InputError("missing key", file=file, where=f"{where}.name",
                             expected="the camera's name, e.g. \"top\"")
        if not is_camera_name(name):
            raise InputError(f"bad value {name!r}", file=file, where=f"{where}.name",
                             expected=CAMERA_NAME_EXPECTED)
        if any(c.name == name for c in out):
            raise InputError(f"duplicate camera name {name!r}", file=file,
                             where=f"{where}.name", expected="unique names")
        where = f"camera {name!r}"
        calibration = _path_value(table, "calibration", file, where,
                                  "a path to the camera's calibration.json, relative to "
                                  "the scene file")
        if calibration is None:
            raise InputError("missing key", file=file, where=f"{where}.calibration",
                             expected="the camera's calibration.json, relative to the "
                                      "scene file")
        source: str | None = None
        if "source" in table:
            value = table["source"]
            if isinstance(value, bool) or not isinstance(value, str | int) \
                    or not str(value).strip():
                raise InputError(f"bad value {value!r}", file=file, where=f"{where}.source",
                                 expected="a device index (\"0\"), \"sim\", or a video file "
                                          "or image folder relative to the scene file")
            text = str(value).strip()
            if isinstance(value, int):
                if value < 0:
                    raise InputError(f"bad value {value!r}", file=file,
                                     where=f"{where}.source",
                                     expected="a device index >= 0")
                source = text
            elif text == "sim" or text.isdigit():
                source = text
            else:
                source = str((file.parent / text).resolve())
        reference = _path_value(table, "reference", file, where,
                                "an image of the empty table, relative to the scene file")
        watch = table.get("watch")
        if watch is not None and (not isinstance(watch, str) or not watch.strip()):
            raise InputError(f"bad value {watch!r}", file=file, where=f"{where}.watch",
                             expected="the name of an object with a marker fixed in this "
                                      "camera's view")
        out.append(SceneCamera(name, calibration, source, reference, i, watch))
    return tuple(out)


def _tools(raw: Any, file: Path) -> tuple[tuple[str, ProbeSpec], ...]:
    """``[[tool]]``: ``name`` and ``file =`` a probe TOML or the [probe] keys inline."""
    if not isinstance(raw, list):
        raise InputError("not an array of tables", file=file, where="tool",
                         expected="[[tool]] tables")
    out: list[tuple[str, ProbeSpec]] = []
    for i, table in enumerate(raw):
        where = f"tool[{i}]"
        if not isinstance(table, Mapping):
            raise InputError("not a table", file=file, where=where, expected="a TOML table")
        name = table.get("name")
        if not isinstance(name, str) or not name or any(name == n for n, _ in out):
            raise InputError(f"bad or duplicate name {name!r}", file=file,
                             where=f"{where}.name", expected="a unique non-empty string")
        if name in ("BaseTool", "UnDefTool", "NoTool", "RefTool"):
            raise InputError(f"tool name {name!r} is reserved", file=file,
                             where=f"{where}.name", expected="a name of your own")
        rest = {k: v for k, v in table.items() if k != "name"}
        out.append((name, _probe(rest, file, f"tool {name!r}")))
    return tuple(out)
