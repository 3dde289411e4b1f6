"""Where the live monitor's data comes from: camera frames and CMM positions.

Camera sources (:func:`open_camera`), each with ``read() -> (t_s, image) | None``
(``None`` at the end; ``t_s`` None for a live source, which the driver stamps
with its clock; the image may be a callable that renders it when called):

* :class:`DeviceCamera`: a device index (``cv2.VideoCapture``), live;
* :class:`VideoFileCamera`: a video file, timestamps from its frame rate;
* :class:`ImageFolderCamera`: the images of a folder in name order, at ``fps``;
* the simulated camera (``--camera sim``) is the CLI's
  (:class:`cmmvision.cli.simcamera.SimulatedCamera`): the monitor does not
  import the simulator.

CMM position sources:

* :class:`IppPositions`: an I++ DME connection; ``StartSession`` then an
  ``OnMoveReportE(Time(0.1), X(), Y(), Z())`` daemon (at most 10 Hz by the
  standard), polled with ``Get`` while the machine stands (the CMM must accept
  this connection, e.g. the virtual CMM ``cmmvision serve``);
* a recorded position log (:func:`read_position_log`, :func:`write_position_log`).

Position log format (CSV or JSON lines, by suffix ``.csv`` / ``.jsonl``)::

    t_s,x,y,z                     # header required; mm, machine coordinates
    0.000,150.0,300.0,200.0
    0.005,150.0,300.0,199.5

    {"t_s": 0.0, "x": 150.0, "y": 300.0, "z": 200.0}

``t_s`` is seconds from any origin, non-decreasing; ``x_mm``, ``y_mm``,
``z_mm`` are accepted for ``x``, ``y``, ``z``.  Blank lines and lines starting
with ``#`` are ignored.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import json
import math
from collections.abc import AsyncIterator, Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cmmvision.exceptions import InputError
from cmmvision.fileio import atomic_open

IMAGE_SUFFIXES = {".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm"}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm", ".mjpg", ".mjpeg"}
FrameItem = tuple[float | None, Any]


@dataclass(frozen=True)
class PositionSample:
    """One CMM position: time (s) and tip centre (mm, machine coordinates)."""

    t_s: float
    tip_mm: np.ndarray


# ------------------------------------------------------------ position logs
_AXES = (("x", "x_mm"), ("y", "y_mm"), ("z", "z_mm"))


def _row_value(row: dict[str, Any], keys: tuple[str, ...], file: Path, where: str) -> float:
    for k in keys:
        if k in row and row[k] not in (None, ""):
            try:
                v = float(row[k])
            except (TypeError, ValueError):
                raise InputError(f"bad value {row[k]!r}", file=file, where=f"{where}, {k}",
                                 expected="a number") from None
            if not math.isfinite(v):
                raise InputError(f"bad value {row[k]!r}", file=file, where=f"{where}, {k}",
                                 expected="a finite number")
            return v
    raise InputError("missing value", file=file, where=f"{where}, {keys[0]}",
                     expected="a number")


def read_position_log(path: str | Path) -> list[PositionSample]:
    """Read a position log (CSV with header ``t_s,x,y,z``, or JSON lines).

    Raises
    ------
    InputError
        Naming the file and line for a missing file, a bad header, a bad
        number or time going backwards.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError("file not found", file=p, expected="a position log (.csv or .jsonl)")
    text = p.read_text(encoding="utf-8-sig", errors="replace")
    rows: list[tuple[int, dict[str, Any]]] = []
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines())
             if ln.strip() and not ln.lstrip().startswith("#")]
    if p.suffix.lower() in (".jsonl", ".ndjson", ".json"):
        for n, ln in lines:
            try:
                obj = json.loads(ln)
            except json.JSONDecodeError as exc:
                raise InputError(f"not valid JSON: {exc.msg}", file=p, where=f"line {n}",
                                 expected='{"t_s": ..., "x": ..., "y": ..., "z": ...}') from None
            if not isinstance(obj, dict):
                raise InputError("not an object", file=p, where=f"line {n}",
                                 expected='{"t_s": ..., "x": ..., "y": ..., "z": ...}')
            rows.append((n, obj))
    else:
        if not lines:
            raise InputError("empty file", file=p, expected="a header t_s,x,y,z and rows")
        reader = csv.reader([ln for _, ln in lines])
        header = [h.strip() for h in next(reader)]
        if "t_s" not in header or not all(any(k in header for k in ks) for ks in _AXES):
            raise InputError(f"header is {','.join(header)!r}", file=p, where=f"line {lines[0][0]}",
                             expected="t_s,x,y,z (or t_s,x_mm,y_mm,z_mm)")
        for (n, _), vals in zip(lines[1:], reader):
            if len(vals) != len(header):
                raise InputError(f"{len(vals)} columns", file=p, where=f"line {n}",
                                 expected=f"{len(header)} columns like the header")
            rows.append((n, {h: v.strip() for h, v in zip(header, vals)}))
    out: list[PositionSample] = []
    last = -math.inf
    for n, row in rows:
        where = f"line {n}"
        t = _row_value(row, ("t_s",), p, where)
        if t < last:
            raise InputError(f"t_s {t} is before the previous {last}", file=p, where=where,
                             expected="non-decreasing times")
        last = t
        xyz = np.array([_row_value(row, ks, p, where) for ks in _AXES])
        out.append(PositionSample(t, xyz))
    if not out:
        raise InputError("no positions", file=p, expected="at least one row")
    return out


def write_position_log(path: str | Path, samples: Iterable[PositionSample | tuple[float, Any]]
                       ) -> Path:
    """Write a position log (CSV, or JSON lines for a ``.jsonl`` suffix)."""
    p = Path(path)
    jsonl = p.suffix.lower() in (".jsonl", ".ndjson")
    with atomic_open(p, "w", newline="") as fh:
        if not jsonl:
            fh.write("t_s,x,y,z\n")
        for s in samples:
            t, xyz = (s.t_s, s.tip_mm) if isinstance(s, PositionSample) else s
            x, y, z = (float(v) for v in np.asarray(xyz, dtype=np.float64).reshape(3))
            if jsonl:
                fh.write(json.dumps({"t_s": round(float(t), 6), "x": x, "y": y, "z": z}) + "\n")
            else:
                fh.write(f"{float(t):.6f},{x:.4f},{y:.4f},{z:.4f}\n")
    return p


class IppPositions:
    """CMM positions from an I++ DME connection (``OnMoveReportE`` daemon, ``Get`` polls).

    I++ DME allows a daemon at most 10 reports per second (``Time`` >= 0.1 s,
    [S 6.3.2.7]) and a server reports only while the machine moves, so when no
    report arrives for ``poll_s`` the position is asked with ``Get(X(), Y(), Z())``:
    a standing machine keeps the position watchdog fed.  At 10 Hz the velocity
    is a 0.1 s difference: the braking model's reaction time should cover the
    report period.  (A guard in the same process sees every position of the
    traffic; feed :meth:`Monitor.on_position` from it instead.)

    Parameters
    ----------
    host, port : str, int
    period_s : float
        Report period asked of the daemon (``Time(period_s)``, >= 0.1), s.
    poll_s : float
        Ask for the position after this long without a report, s.
    start_session : bool
        Send ``StartSession()`` first (and ``EndSession()`` on close).
    connect : async callable returning a LineStream, optional
        Instead of TCP (tests: an in-memory network).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 1294, *, period_s: float = 0.1,
                 poll_s: float = 0.1, start_session: bool = True,
                 connect: Callable[[], Any] | None = None) -> None:
        if not period_s >= 0.1:
            raise ValueError(f"period_s must be >= 0.1 (I++ DME), got {period_s}")
        self.host, self.port = host, int(port)
        self.period_s = float(period_s)
        self.poll_s = float(poll_s)
        self.start_session = start_session
        self._connect = connect
        self.client: Any = None
        self.reports = 0
        self.polls = 0

    async def __aiter__(self) -> AsyncIterator[tuple[None, np.ndarray]]:
        from cmmvision.ippdme.client import Client

        if self._connect is not None:
            self.client = Client(await self._connect())
        else:
            self.client = await Client.connect(self.host, self.port)
        client = self.client
        try:
            if self.start_session:
                await client.start_session()
            daemon = await client.on_move_report("X", "Y", "Z", time_s=self.period_s)
            while True:
                try:
                    rep = await daemon.next(timeout=self.poll_s)
                except StopAsyncIteration:
                    return
                except TimeoutError:
                    pos = await client.get_position()
                    self.polls += 1
                    yield (None, np.array([float(v) for v in pos[:3]]))
                    continue
                try:
                    xyz = np.array([float(rep["X"]), float(rep["Y"]),  # type: ignore[arg-type]
                                    float(rep["Z"])])  # type: ignore[arg-type]
                except (KeyError, TypeError, ValueError):
                    continue
                self.reports += 1
                yield (None, xyz)
        finally:
            with contextlib.suppress(Exception):
                if self.start_session and not client.closed:
                    await asyncio.wait_for(client.end_session(), 2.0)
            with contextlib.suppress(Exception):
                await client.close()


# ------------------------------------------------------------------ cameras
def _grey(img: np.ndarray) -> np.ndarray:
    import cv2

    a = np.asarray(img)
    if a.ndim == 3:
        a = np.asarray(cv2.cvtColor(a, cv2.COLOR_BGRA2GRAY if a.shape[2] == 4
                                    else cv2.COLOR_BGR2GRAY))
    if a.dtype == np.uint16:
        a = np.right_shift(a, 8).astype(np.uint8)
    return np.ascontiguousarray(a, dtype=np.uint8)


class DeviceCamera:
    """A live camera by device index (``cv2.VideoCapture``); frames stamped by the driver."""

    live = True

    def __init__(self, index: int) -> None:
        import cv2

        self.index = int(index)
        self._cap = cv2.VideoCapture(self.index)
        if not self._cap.isOpened():
            raise InputError(f"cannot open camera device {self.index}", where="--camera",
                             expected="a connected camera's device index")

    def read(self) -> FrameItem | None:
        ok, img = self._cap.read()
        return (None, _grey(img)) if ok else None

    def close(self) -> None:
        self._cap.release()


class VideoFileCamera:
    """The frames of a video file, timestamped ``i / fps`` (the file's frame rate)."""

    live = False

    def __init__(self, path: str | Path, fps: float | None = None) -> None:
        import cv2

        self.path = Path(path)
        self._cap = cv2.VideoCapture(str(self.path))
        if not self._cap.isOpened():
            raise InputError("not a readable video", file=self.path, where="--camera",
                             expected="a video file OpenCV can read")
        rate = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = float(fps) if fps else (rate if rate > 0 else 30.0)
        self._i = 0

    def read(self) -> FrameItem | None:
        ok, img = self._cap.read()
        if not ok:
            return None
        t = self._i / self.fps
        self._i += 1
        return (t, _grey(img))

    def close(self) -> None:
        self._cap.release()


class ImageFolderCamera:
    """The images of a folder in name order, timestamped ``i / fps``."""

    live = False

    def __init__(self, path: str | Path, fps: float = 30.0) -> None:
        self.path = Path(path)
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.fps = float(fps)
        self.files = sorted(q for q in self.path.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise InputError("no images in the folder", file=self.path, where="--camera",
                             expected="PNG/TIFF/JPEG files")
        self._i = 0

    def read(self) -> FrameItem | None:
        import cv2

        if self._i >= len(self.files):
            return None
        f = self.files[self._i]
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError("not a readable image", file=f, expected="an 8- or 16-bit image")
        t = self._i / self.fps
        self._i += 1
        return (t, _grey(img))

    def close(self) -> None:
        pass


def open_camera(spec: str, *, fps: float = 30.0) -> Any:
    """A camera source from a ``--camera`` value: a device index, a video file or a folder.

    (``sim`` is built by the caller, which has the scene and the calibration.)

    Raises
    ------
    InputError
        If the value is none of these.
    """
    s = str(spec).strip()
    if s.isdigit():
        return DeviceCamera(int(s))
    p = Path(s)
    if p.is_dir():
        return ImageFolderCamera(p, fps=fps)
    if p.is_file():
        if p.suffix.lower() in VIDEO_SUFFIXES:
            return VideoFileCamera(p)
        raise InputError(f"unsupported file type {p.suffix!r}", file=p, where="--camera",
                         expected="a video file (" + ", ".join(sorted(VIDEO_SUFFIXES)) + ")")
    raise InputError(f"no such camera {s!r}", where="--camera",
                     expected="a device index, a video file, an image folder or 'sim'")


def frames_of(source: Any) -> Iterator[FrameItem]:
    """Iterate a camera source's ``read()`` until it ends."""
    while True:
        item = source.read()
        if item is None:
            return
        yield item
