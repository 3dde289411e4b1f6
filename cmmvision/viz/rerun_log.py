"""The only module that imports rerun: entity paths, colours, timelines, read-back.

Every part of cmmvision logs through a :class:`Recorder`, a thin wrapper over
one ``rr.RecordingStream`` that saves to an ``.rrd`` file (``--rerun FILE``),
streams to a viewer (``connect=True``) or does nothing (``Recorder.disabled()``),
so callers never test for ``None``.

Conventions
-----------
* Timelines: ``cmm_time`` (seconds, a duration), ``frame`` (camera frame
  sequence), ``image`` (calibration image index), ``move`` (path-check move index).
* 3D data in CMM coordinates under ``world/``; the camera under ``world/camera``
  (its transform is camera-to-CMM; its pinhole at ``world/camera/image``).
* Events go to ``events`` as ``TextLog``; scalars under ``metrics/...``.
* Meshes and coordinate frames are logged ``static=True``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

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
    def disabled(cls) -> Recorder:
        return cls("cmmvision", enabled=False)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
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

    def document(self, entity: str, markdown: str, *, static: bool = True) -> None:
        if self._rec is None:
            return
        rr = self._rr
        self._rec.log(entity, rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN),
                      static=static)


# ---------------------------------------------------------------- read-back
@dataclass
class RecordingContents:
    """What an ``.rrd`` holds, read back with the rerun SDK."""

    entities: dict[str, int] = field(default_factory=dict)  # entity path -> rows
    texts: list[tuple[str, str, str]] = field(default_factory=list)  # (entity, level, text)
    scalars: dict[str, list[float]] = field(default_factory=dict)
    timelines: set[str] = field(default_factory=set)
    documents: dict[str, str] = field(default_factory=dict)
    #: False for a file without its footer: the writer never closed it (killed),
    #: so what is here is what it had flushed
    complete: bool = True

    def has(self, prefix: str) -> bool:
        """Whether some entity path starts with ``prefix`` (leading '/' optional)."""
        p = "/" + prefix.lstrip("/")
        return any(e == p or e.startswith(p.rstrip("/") + "/") for e in self.entities)


def read_recording(path: str | Path) -> RecordingContents:
    """Read an ``.rrd`` back: entity paths, text logs, scalars and timelines.

    Raises
    ------
    InputError
        When the file is missing or not a rerun recording.
    """
    from cmmvision.exceptions import InputError

    p = Path(path)
    if not p.is_file():
        raise InputError("file not found", file=p, expected="a .rrd recording")
    import warnings

    from rerun.chunk import RrdReader

    complete = True
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "no footer": answered below
            reader = RrdReader(str(p))
        try:
            chunks = list(reader.store().stream())
        except Exception:  # no footer (a killed writer): read what was flushed
            complete = False
            chunks = list(reader.stream())
    except Exception as exc:  # the SDK raises its own error types
        raise InputError(f"not a readable rerun recording ({exc})", file=p) from None
    out = RecordingContents(complete=complete)
    for ch in chunks:
        ent = ch.entity_path
        out.entities[ent] = out.entities.get(ent, 0) + ch.num_rows
        out.timelines.update(t for t in ch.timeline_names if t != "log_time")
        rb = ch.to_record_batch()
        names = rb.schema.names
        text_col = next((n for n in names if n.endswith("TextLog:text")), None)
        if text_col is not None:
            lvl_col = next((n for n in names if n.endswith("TextLog:level")), None)
            texts = rb.column(text_col).to_pylist()
            levels = rb.column(lvl_col).to_pylist() if lvl_col else [None] * len(texts)
            for t, lv in zip(texts, levels):
                t0 = t[0] if isinstance(t, list) and t else t
                l0 = lv[0] if isinstance(lv, list) and lv else lv
                if t0 is not None:
                    out.texts.append((ent, str(l0 or ""), str(t0)))
        doc_col = next((n for n in names if n.endswith("TextDocument:text")), None)
        if doc_col is not None:
            vals = rb.column(doc_col).to_pylist()
            for v in vals:
                v0 = v[0] if isinstance(v, list) and v else v
                if v0:
                    out.documents[ent] = str(v0)
        sc_col = next((n for n in names if n.endswith("Scalars:scalars")), None)
        if sc_col is not None:
            for v in rb.column(sc_col).to_pylist():
                if v:
                    out.scalars.setdefault(ent, []).extend(float(x) for x in v)
    return out
