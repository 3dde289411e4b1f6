"""The only module that imports rerun: the recorder, colours, the cell logged once, read-back.

Every part of cmmvision logs through a :class:`Recorder`, a thin wrapper over
one ``rr.RecordingStream`` that saves to an ``.rrd`` file (``--rerun FILE``),
streams to a viewer (``connect=True``) or does nothing (``Recorder.disabled()``),
so callers never test for ``None``.

Entity paths and timelines are those of :mod:`cmmvision.viz.paths` (one
scheme for every command, listed in ``docs/recordings.md``); the helpers here
(:func:`log_table`, :func:`log_objects`, :func:`log_probe`, :func:`log_move`
...) log the pieces several commands share, so the guard, the monitor and
check-path put the same thing in the same place the same way.  Meshes and
coordinate frames are logged ``static=True``; poses that tracking may change
are transforms on the timeline.  :func:`read_recording` reads a file back,
also one without its footer (a process killed while recording).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cmmvision.viz import paths

COLORS: dict[str, tuple[int, int, int, int]] = {
    "clear": (60, 180, 75, 255),
    "warn": (255, 180, 0, 255),
    "collision": (230, 25, 75, 255),
    "stop": (230, 25, 75, 255),
    "blind": (128, 128, 128, 255),
    "probe": (70, 130, 230, 255),
    "machine": (170, 170, 180, 120),
    "object": (200, 200, 200, 255),
    "unknown": (255, 105, 180, 160),
    "edge": (0, 220, 255, 255),
    "ellipse": (255, 200, 0, 255),
    "ellipse_center": (255, 80, 80, 255),
    "center": (80, 255, 80, 255),
    "cmm_point": (255, 255, 255, 255),
    "residual": (255, 60, 60, 255),
    "marker": (0, 255, 255, 255),
}


#: How often logged data is flushed to the file or viewer, s.
FLUSH_S = 0.2


def color(name: str) -> tuple[int, int, int, int]:
    """RGBA of a named status or role (``'clear'``, ``'warn'``, ``'collision'`` ...)."""
    return COLORS.get(name, (255, 255, 255, 255))


class Recorder:
    """Log to Rerun.

    Parameters
    ----------
    application_id : str
        Shown by the viewer (``cmmvision-calibrate``, ``cmmvision-demo`` ...).
    path : str or Path, optional
        Save to this ``.rrd`` file.
    connect : bool
        Stream to a running viewer (``rerun`` on this machine) instead.
    enabled : bool
        ``False`` gives a recorder whose methods do nothing.
    """

    def __init__(
        self,
        application_id: str,
        path: str | Path | None = None,
        *,
        connect: bool = False,
        enabled: bool = True,
        blueprint: Any = None,
    ) -> None:
        self.enabled = enabled and (path is not None or connect)
        self.path = None if path is None else Path(path)
        self._rec: Any = None
        self._owner = True  # close() closes the stream (False for a shared() view)
        self._time_scale = 1.0  # divides cmm_time seconds (see shared())
        if not self.enabled:
            return
        import rerun as rr

        self._rr = rr
        # batches go out every FLUSH_S whatever RERUN_FLUSH_TICK_SECS says: a killed
        # program leaves a file (without its footer) that holds all but the last moment
        self._rec = rr.RecordingStream(application_id, batcher_config=rr.ChunkBatcherConfig(
            flush_tick=FLUSH_S))
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._rec.save(str(self.path), default_blueprint=blueprint)
        else:
            self._rec.connect_grpc()
            if blueprint is not None:
                self._rec.send_blueprint(blueprint)

    @classmethod
    def for_command(cls, command: str, path: str | Path | None = None, *,
                    connect: bool = False) -> Recorder:
        """The recorder of a command's recording: application ``cmmvision-<command>`` and
        that command's default blueprint (:func:`cmmvision.viz.blueprint.default_blueprint`);
        disabled when neither ``path`` nor ``connect`` is given."""
        if path is None and not connect:
            return cls.disabled()
        from cmmvision.viz.blueprint import default_blueprint

        return cls(f"cmmvision-{command}", path, connect=connect,
                   blueprint=default_blueprint(command))

    @classmethod
    def disabled(cls) -> Recorder:
        return cls("cmmvision", enabled=False)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def flush(self) -> None:
        """Write what is buffered to the file (or viewer) now, keeping the stream open: a
        process killed later leaves a file that reads back up to here (without footer)."""
        if self._rec is not None:
            self._rec.flush()

    def shared(self, *, time_scale: float = 1.0) -> Recorder:
        """A recorder on this one's stream whose :meth:`close` leaves the stream open.

        For a part that closes its recorder when it stops (the guard, the monitor)
        inside a program that closes the recording itself (the demo).

        Parameters
        ----------
        time_scale : float
            Divides the seconds set on the ``cmm_time`` timeline through the view:
            a part running on a clock ``time_scale`` times faster than real time
            (the virtual CMM's simulated clock) logs on the recording's real time.

        Raises
        ------
        ValueError
            If ``time_scale`` is not a finite positive number.
        """
        if not (math.isfinite(time_scale) and time_scale > 0):
            raise ValueError(f"time_scale must be finite and > 0, got {time_scale!r}")
        view = copy.copy(self)
        view._owner = False
        view._time_scale = self._time_scale * float(time_scale)
        return view

    def close(self) -> None:
        """Flush and close the file, writing its footer (idempotent; nothing for a
        :meth:`shared` view: the stream's owner closes it)."""
        if not self._owner:
            return
        if self._rec is not None:
            self._rec.flush()
            self._rec.disconnect()
            self._rec = None

    # ------------------------------------------------------------------ time
    def set_time(self, timeline: str, *, seconds: float | None = None,
                 sequence: int | None = None) -> None:
        """Set the current time on a timeline (seconds as a duration, or a sequence number)."""
        if self._rec is None:
            return
        if seconds is not None:
            if timeline == paths.CMM_TIME:
                seconds = seconds / self._time_scale
            self._rec.set_time(timeline, duration=float(seconds))
        elif sequence is not None:
            self._rec.set_time(timeline, sequence=int(sequence))

    def log(self, entity: str, archetype: Any, *, static: bool = False) -> None:
        """Log any rerun archetype (escape hatch; prefer the typed methods)."""
        if self._rec is not None:
            self._rec.log(entity, archetype, static=static)

    @property
    def rr(self) -> Any:
        """The rerun module (only when enabled), for archetypes not wrapped here."""
        import rerun as rr

        return rr

    # ------------------------------------------------------------- archetypes
    def mesh(self, entity: str, vertices: np.ndarray, faces: np.ndarray, *,
             rgba: Sequence[int] = COLORS["object"], static: bool = True,
             normals: np.ndarray | None = None) -> None:
        if self._rec is None:
            return
        rr = self._rr
        self._rec.log(entity, rr.Mesh3D(
            vertex_positions=np.asarray(vertices, dtype=np.float32),
            triangle_indices=np.asarray(faces, dtype=np.uint32),
            vertex_normals=None if normals is None else np.asarray(normals, dtype=np.float32),
            albedo_factor=tuple(rgba)), static=static)

    def transform(self, entity: str, rotation: np.ndarray | None = None,
                  translation: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0), *,
                  static: bool = False) -> None:
        """Pose of ``entity`` in its parent: ``x_parent = rotation @ x_entity + translation``."""
        if self._rec is None:
            return
        rr = self._rr
        kwargs: dict[str, Any] = {"translation": np.asarray(translation, dtype=np.float64)}
        if rotation is not None:
            kwargs["mat3x3"] = np.asarray(rotation, dtype=np.float64)
        self._rec.log(entity, rr.Transform3D(**kwargs), static=static)

    def points3d(self, entity: str, points: np.ndarray, *, rgba: Any = None,
                 radii: Any = None, labels: Sequence[str] | None = None,
                 static: bool = False) -> None:
        if self._rec is None:
            return
        self._rec.log(entity, self._rr.Points3D(np.asarray(points, dtype=np.float64).reshape(-1, 3),
                                                colors=rgba, radii=radii, labels=labels),
                      static=static)

    def points2d(self, entity: str, points: np.ndarray, *, rgba: Any = None,
                 radii: Any = None, labels: Sequence[str] | None = None) -> None:
        if self._rec is None:
            return
        self._rec.log(entity, self._rr.Points2D(np.asarray(points, dtype=np.float64).reshape(-1, 2),
                                                colors=rgba, radii=radii, labels=labels))

    def lines3d(self, entity: str, strips: Iterable[np.ndarray], *, rgba: Any = None,
                radii: Any = None, labels: Sequence[str] | None = None,
                static: bool = False) -> None:
        if self._rec is None:
            return
        self._rec.log(entity, self._rr.LineStrips3D(
            [np.asarray(s, dtype=np.float64).reshape(-1, 3) for s in strips],
            colors=rgba, radii=radii, labels=labels), static=static)

    def lines2d(self, entity: str, strips: Iterable[np.ndarray], *, rgba: Any = None,
                radii: Any = None) -> None:
        if self._rec is None:
            return
        self._rec.log(entity, self._rr.LineStrips2D(
            [np.asarray(s, dtype=np.float64).reshape(-1, 2) for s in strips],
            colors=rgba, radii=radii))

    def boxes3d(self, entity: str, mins: np.ndarray, maxs: np.ndarray, *, rgba: Any = None,
                labels: Sequence[str] | None = None, static: bool = False) -> None:
        if self._rec is None:
            return
        lo = np.asarray(mins, dtype=np.float64).reshape(-1, 3)
        hi = np.asarray(maxs, dtype=np.float64).reshape(-1, 3)
        self._rec.log(entity, self._rr.Boxes3D(mins=lo, sizes=hi - lo, colors=rgba,
                                               labels=labels), static=static)

    def image(self, entity: str, image: np.ndarray, *, jpeg_quality: int | None = None) -> None:
        """A grey or colour image (uint8/uint16); optionally JPEG-compressed to keep files small."""
        if self._rec is None:
            return
        rr = self._rr
        img = np.asarray(image)
        if jpeg_quality is not None:
            if img.dtype != np.uint8:
                img = (img / max(1, int(img.max())) * 255).astype(np.uint8)
            self._rec.log(entity, rr.Image(img).compress(jpeg_quality=jpeg_quality))
        else:
            self._rec.log(entity, rr.Image(img))

    def pinhole(self, entity: str, matrix: np.ndarray, width: int, height: int, *,
                static: bool = True, image_plane_distance: float | None = None) -> None:
        """A pinhole camera (OpenCV convention: x right, y down, z forward)."""
        if self._rec is None:
            return
        rr = self._rr
        self._rec.log(entity, rr.Pinhole(image_from_camera=np.asarray(matrix, dtype=np.float64),
                                         resolution=[width, height],
                                         camera_xyz=rr.ViewCoordinates.RDF,
                                         image_plane_distance=image_plane_distance), static=static)

    def scalar(self, entity: str, value: float) -> None:
        if self._rec is None:
            return
        self._rec.log(entity, self._rr.Scalars([float(value)]))

    def text(self, entity: str, text: str, *, level: str = "INFO") -> None:
        """A text-log event (level INFO, WARN, ERROR, DEBUG)."""
        if self._rec is None:
            return
        self._rec.log(entity, self._rr.TextLog(text, level=level))

    def values(self, entity: str, *, static: bool = True, **fields: str) -> None:
        """Named string values (``rr.AnyValues``), e.g. the demo's summary as JSON."""
        if self._rec is None:
            return
        values: dict[str, Any] = dict(fields)
        self._rec.log(entity, self._rr.AnyValues(**values), static=static)

    def document(self, entity: str, markdown: str, *, static: bool = True) -> None:
        if self._rec is None:
            return
        rr = self._rr
        self._rec.log(entity, rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN),
                      static=static)


# ------------------------------------------------------ shared pieces of the cell
def log_table(rec: Recorder, world: Any) -> None:
    """The table top under the machine's travel (static), at ``world.table_z_mm``."""
    if not rec.enabled:
        return
    import trimesh

    lo = np.array([-100.0, -100.0])
    hi = np.array([1000.0, 1000.0])
    machine = getattr(world, "machine", None)
    if machine is not None:
        lo = machine.travel_mm[:2, 0] - 100.0
        hi = machine.travel_mm[:2, 1] + 100.0
    z = float(getattr(world, "table_z_mm", 0.0))
    table = trimesh.creation.box(bounds=[[lo[0], lo[1], z - 40.0], [hi[0], hi[1], z]])
    rec.mesh(paths.TABLE, table.vertices, table.faces, rgba=(90, 90, 100, 255))


def log_objects(rec: Recorder, objects: Iterable[Any]) -> None:
    """Scene objects: each mesh in its own frame (static) and its pose (on the timeline,
    so tracking can move it later with :func:`log_object_pose`)."""
    if not rec.enabled:
        return
    for obj in objects:
        rec.mesh(paths.object_path(obj.name), obj.mesh.vertices, obj.mesh.faces,
                 rgba=color("object"))
        log_object_pose(rec, obj.name, obj.pose)


def log_object_pose(rec: Recorder, name: str, pose: Any) -> None:
    """Where object ``name`` is now (``object2cmm``)."""
    rec.transform(paths.object_path(name), pose.rotation, pose.translation)


def log_probe(rec: Recorder, probe: Any) -> None:
    """The probe's solids in the tip frame under ``world/probe/<part>`` (static)."""
    if not rec.enabled or probe is None:
        return
    from cmmvision.collision.probe import probe_meshes

    for name, mesh in probe_meshes(probe):
        rec.mesh(paths.probe_path(name), mesh.vertices, mesh.faces, rgba=color("probe"))


def log_probe_pose(rec: Recorder, tip_mm: Any, head_angles_deg: Sequence[float]) -> None:
    """The probe at a tip position (CMM coordinates) with the head at (A, B) degrees."""
    if not rec.enabled:
        return
    from cmmvision.collision.probe import head_rotation

    a, b = (float(x) for x in head_angles_deg[:2])
    rec.transform(paths.PROBE, head_rotation((a, b)), np.asarray(tip_mm, dtype=np.float64))


def log_machine(rec: Recorder, machine: Any) -> None:
    """The machine's parts as meshes about their own centres (static)."""
    if not rec.enabled or machine is None:
        return
    import trimesh

    for part in machine.parts:
        if part.kind == "box":
            m = trimesh.creation.box(np.asarray(part.size_mm, dtype=np.float64))
        else:
            m = trimesh.creation.cylinder(radius=float(part.size_mm[0]),
                                          height=float(part.size_mm[2]), sections=32)
        rec.mesh(paths.machine_path(part.name), m.vertices, m.faces, rgba=color("machine"))


def log_machine_pose(rec: Recorder, machine: Any, pivot_mm: Any) -> None:
    """The machine's parts with the head pivot at ``pivot_mm``."""
    if not rec.enabled or machine is None:
        return
    for part in machine.parts:
        rec.transform(paths.machine_path(part.name), None, part.center_at(pivot_mm))


def log_move(rec: Recorder, index: int, points_mm: Any, *, status: str, label: str,
             clearance_mm: float | None, allowed: bool, probing: bool) -> None:
    """A checked move: its path under ``world/moves/<index>`` coloured by status and
    labelled, and its clearance under ``metrics/clearance_mm/<kind>``
    (:func:`cmmvision.viz.paths.move_kind`; clipped to
    :data:`~cmmvision.viz.paths.CLEARANCE_CAP_MM`; none when unknown)."""
    if not rec.enabled:
        return
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    if len(pts) >= 2:
        shade = status if status in ("clear", "warn", "collision") else "blind"
        rec.lines3d(paths.move_path(index), [pts], rgba=[color(shade)], radii=[0.5],
                    labels=[label])
    if clearance_mm is not None and clearance_mm == clearance_mm:
        kind = paths.move_kind(allowed=allowed, probing=probing)
        rec.scalar(paths.clearance_path(kind), min(float(clearance_mm), paths.CLEARANCE_CAP_MM))


def log_detections(rec: Recorder, report: Any) -> None:
    """What the tracker saw in one frame (a ``FrameReport``): marker outlines and changed
    regions on the camera image, and the objects where their markers put them."""
    if not rec.enabled:
        return
    quads = [np.vstack([o.corners_px, o.corners_px[:1]]) for o in report.objects
             if o.detected and o.corners_px is not None]
    rec.lines2d(paths.CAMERA_MARKERS, quads, rgba=[color("marker")], radii=[1.5])
    boxes = [np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]], dtype=np.float64)
             for (x0, y0, x1, y1) in (r.bbox_px for r in report.seen_unknown)]
    rec.lines2d(paths.CAMERA_UNKNOWN, boxes, rgba=[color("unknown")], radii=[2.0])
    for obs in report.objects:
        if obs.changed and obs.pose is not None:
            log_object_pose(rec, obs.name, obs.pose)


def log_event(rec: Recorder, text: str, *, level: str = "INFO") -> None:
    """One line of the ``events`` log."""
    rec.text(paths.EVENTS, text, level=level)


def log_refused(rec: Recorder, text: str) -> None:
    """A refused move: ``events/refused`` (shown with the events; counted by replay)."""
    rec.text(paths.REFUSED, text, level="WARN")


# ---------------------------------------------------------------- read-back
@dataclass
class RecordingContents:
    """What an ``.rrd`` holds, read back with the rerun SDK.

    Attributes
    ----------
    entities : dict of str to int
        Entity path (with its leading '/') -> rows.
    texts : list of (entity, level, text)
        Text-log entries in file order.
    scalars : dict of str to list of float
        Scalar series per entity, in file order.
    timelines : set of str
        Timelines used (``log_time`` left out).
    documents : dict of str to str
        Text documents per entity.
    components : dict of str to set of str
        The component columns logged per entity (``EncodedImage:blob`` ...).
    values : dict of str to str
        ``entity:field`` -> the last string of an ``AnyValues`` field (the demo's
        summary JSON).
    application_id : str or None
        The recording's application (``cmmvision-guard`` ...).
    complete : bool
        Whether the file ends with its footer (False: the writer did not close it,
        e.g. killed; what was written is read all the same).
    notes : list of str
        What was wrong with the file and how it was read.
    """

    entities: dict[str, int] = field(default_factory=dict)
    texts: list[tuple[str, str, str]] = field(default_factory=list)
    scalars: dict[str, list[float]] = field(default_factory=dict)
    timelines: set[str] = field(default_factory=set)
    documents: dict[str, str] = field(default_factory=dict)
    components: dict[str, set[str]] = field(default_factory=dict)
    values: dict[str, str] = field(default_factory=dict)
    application_id: str | None = None
    complete: bool = True
    notes: list[str] = field(default_factory=list)

    def has(self, prefix: str) -> bool:
        """Whether some entity path starts with ``prefix`` (leading '/' optional)."""
        p = "/" + prefix.lstrip("/")
        return any(e == p or e.startswith(p.rstrip("/") + "/") for e in self.entities)

    def scalar_series(self, entity: str) -> list[float]:
        """The values logged to ``entity`` (leading '/' optional; [] when absent)."""
        return self.scalars.get("/" + entity.lstrip("/"), [])


def _first(v: Any) -> Any:
    return v[0] if isinstance(v, list) and v else (None if isinstance(v, list) else v)


def _chunks(p: Path) -> tuple[list[Any], str | None, bool, list[str]]:
    """The chunks of a file's first recording, its application id, whether the footer
    was there, and notes.  A footer-less file (its writer killed) is scanned as a
    stream; one cut inside a message is first salvaged with ``rerun rrd merge
    --continue-on-error`` (the SDK's own tool) into a temporary file."""
    import tempfile
    import warnings

    from rerun.chunk import RrdReader

    notes: list[str] = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            reader = RrdReader(str(p))
            recs = reader.recordings()
        app = recs[0].application_id if recs else None
        if not any("no footer" in str(w.message) for w in caught):
            return list(reader.store().stream()), app, True, notes
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            chunks = list(reader.stream())
        notes.append("incomplete: the file has no footer (the program was killed, or is "
                     "still writing); this is what it had flushed")
        return chunks, app, False, notes
    except Exception as exc:  # the SDK raises its own error types
        first_error = exc
    # cut inside a message: salvage the complete ones
    salvaged = _salvage(p)
    if salvaged is None:
        raise first_error
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "salvaged.rrd"
        out.write_bytes(salvaged)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = RrdReader(str(out))
            recs = reader.recordings()
            app = recs[0].application_id if recs else None
            chunks = list(reader.store().stream())
    notes.append("incomplete: the file has no footer and ends inside a message (cut while "
                 "writing); this is what it holds up to its last complete message")
    return chunks, app, False, notes


def _salvage(p: Path) -> bytes | None:
    """The complete messages of a cut ``.rrd`` as a new file (with a footer), through the
    ``rerun`` command of rerun-sdk; None when it is not installed or fails."""
    import shutil
    import subprocess
    import sys
    import tempfile

    exe = Path(sys.executable).with_name("rerun")
    found = str(exe) if exe.is_file() else shutil.which("rerun")
    if found is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "merged.rrd"
        try:
            res = subprocess.run([found, "rrd", "merge", "--continue-on-error", str(p),  # noqa: S603
                                  "-o", str(out)], capture_output=True, timeout=300,
                                 check=False)
        except (OSError, subprocess.TimeoutExpired):
            return None
        if res.returncode != 0 or not out.is_file() or out.stat().st_size == 0:
            return None
        return out.read_bytes()


def read_recording(path: str | Path) -> RecordingContents:
    """Read an ``.rrd`` back: entity paths, text logs, scalars, documents and timelines.

    A file without its footer (the process that wrote it was killed) is read as
    far as it goes; :attr:`RecordingContents.complete` is then False and
    :attr:`RecordingContents.notes` say so.

    Raises
    ------
    InputError
        When the file is missing or not a rerun recording.
    """
    from cmmvision.exceptions import InputError

    p = Path(path)
    if not p.is_file():
        raise InputError("file not found", file=p, expected="a .rrd recording")
    try:
        chunks, app, footer, notes = _chunks(p)
    except Exception as exc:  # the SDK raises its own error types
        raise InputError(f"not a readable rerun recording ({exc})", file=p) from None
    out = RecordingContents(application_id=app, complete=footer, notes=notes)
    for ch in chunks:
        ent = ch.entity_path
        out.entities[ent] = out.entities.get(ent, 0) + ch.num_rows
        out.timelines.update(t for t in ch.timeline_names if t != "log_time")
        rb = ch.to_record_batch()
        names = rb.schema.names
        out.components.setdefault(ent, set()).update(
            n for n in names if ":" in n and not n.startswith("rerun."))
        text_col = next((n for n in names if n.endswith("TextLog:text")), None)
        if text_col is not None:
            lvl_col = next((n for n in names if n.endswith("TextLog:level")), None)
            texts = rb.column(text_col).to_pylist()
            levels = rb.column(lvl_col).to_pylist() if lvl_col else [None] * len(texts)
            for t, lv in zip(texts, levels):
                t0, l0 = _first(t), _first(lv)
                if t0 is not None:
                    out.texts.append((ent, str(l0 or ""), str(t0)))
        doc_col = next((n for n in names if n.endswith("TextDocument:text")), None)
        if doc_col is not None:
            for v in rb.column(doc_col).to_pylist():
                v0 = _first(v)
                if v0:
                    out.documents[ent] = str(v0)
        sc_col = next((n for n in names if n.endswith("Scalars:scalars")), None)
        if sc_col is not None:
            for v in rb.column(sc_col).to_pylist():
                if v:
                    out.scalars.setdefault(ent, []).extend(float(x) for x in v)
        if ent.lstrip("/") == paths.SUMMARY and paths.SUMMARY_JSON_FIELD in names:
            for v in rb.column(paths.SUMMARY_JSON_FIELD).to_pylist():
                v0 = _first(v)
                if v0:
                    out.values[f"{ent}:{paths.SUMMARY_JSON_FIELD}"] = str(v0)
    return out
