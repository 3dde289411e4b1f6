"""Reading and writing the project's files, with one error wording for all of them.

Every reader of a user file (scene, machine, probe, preset, session, check,
calibration, truth) opens it here, so a missing file or a syntax error gives
the same one-line :class:`~cmmvision.exceptions.InputError` everywhere:
``FILE: file not found (expected ...)``, ``FILE: not valid TOML: ...`` or
``FILE: line N: not valid JSON: ...``.

Writing: every output file goes through :func:`atomic_open` /
:func:`atomic_write` / :func:`atomic_write_image` (a temporary file in the
same folder, then ``os.replace``), so a reader never sees half a file and a
failed write leaves the old one; a file that cannot be written is one
``FILE: cannot write: REASON`` :class:`~cmmvision.exceptions.InputError`
(exit 2).  Logs appended while a process runs are opened by
:func:`open_live_log` (flushed per line) instead; Rerun recordings are streamed
by the SDK as logged (readable after a crash, see ``viz/rerun_log.py``).
"""

from __future__ import annotations

import json
import os
import secrets
import tomllib
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from cmmvision.exceptions import InputError

if TYPE_CHECKING:
    import numpy as np


def _require_file(path: str | Path, expected: str, where: str | None) -> Path:
    p = Path(path)
    if not p.is_file():
        raise InputError("file not found", file=p, where=where, expected=expected)
    return p


def read_toml(path: str | Path, *, expected: str, where: str | None = None) -> dict[str, Any]:
    """Parse a TOML file (UTF-8, a byte-order mark allowed).

    Parameters
    ----------
    path : str or Path
    expected : str
        What the file should be, for the "file not found" message
        (``"a scene.toml file"``).
    where : str, optional
        The option or key that named the file (``"--tool"``), if any.

    Raises
    ------
    InputError
        When the file is missing, not UTF-8 or not valid TOML.
    """
    p = _require_file(path, expected, where)
    try:
        return tomllib.loads(p.read_text(encoding="utf-8-sig"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid TOML: {exc}", file=p, where=where) from None


def check_keys(table: Any, allowed: Iterable[str], *, file: str | Path | None,
               where: str | None = None) -> Mapping[str, Any]:
    """A TOML table whose keys are all known: the one key checker of every reader.

    Parameters
    ----------
    table : Any
        The parsed value that must be a table.
    allowed : iterable of str
        Its known keys.
    file : str or Path or None
        The file, for the message.
    where : str, optional
        The table's place (``"object[0]"``, ``"[safety]"``); None for the top level.

    Returns
    -------
    Mapping
        ``table``.

    Raises
    ------
    InputError
        When ``table`` is not a table, or for the first unknown key (in sorted
        order): ``WHERE.KEY: unknown key 'KEY' (expected one of ...)``.
    """
    if not isinstance(table, Mapping):
        raise InputError("not a table", file=file, where=where, expected="a TOML table")
    known = set(allowed)
    unknown = sorted(set(table) - known)
    if unknown:
        key = unknown[0]
        raise InputError(f"unknown key {key!r}", file=file,
                         where=key if where is None else f"{where}.{key}",
                         expected="one of " + ", ".join(sorted(known)))
    return table


def read_json_object(
    path: str | Path, *, expected: str, format_id: str | None = None
) -> dict[str, Any]:
    """Parse a JSON file whose top level is an object, optionally of a given ``format``.

    Parameters
    ----------
    path : str or Path
    expected : str
        What the file should be, for the "file not found" message.
    format_id : str, optional
        The required value of the top-level ``"format"`` key
        (``"cmmvision.calibration/1"``).

    Raises
    ------
    InputError
        When the file is missing, not valid JSON, not an object, or of another format.
    """
    p = _require_file(path, expected, None)
    try:
        data = json.loads(p.read_text(encoding="utf-8-sig", errors="replace"))
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON: {exc.msg}", file=p, where=f"line {exc.lineno}") \
            from None
    if not isinstance(data, dict):
        raise InputError("not an object", file=p, expected="a JSON object")
    if format_id is not None and data.get("format") != format_id:
        raise InputError(f"format is {data.get('format')!r}", file=p, where="format",
                         expected=repr(format_id))
    return data


def read_grey(path: Path, *, where: str | None = None) -> np.ndarray:
    """An 8- or 16-bit image file as 8-bit grey, shape (H, W).

    Raises
    ------
    InputError
        If the file is missing or not a readable image.
    """
    import cv2
    import numpy as np

    if not path.is_file():
        raise InputError("file not found", file=path, where=where, expected="an image file")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError("not a readable image", file=path, where=where,
                         expected="an 8- or 16-bit PNG/TIFF/JPEG image")
    img = np.asarray(raw)
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = np.asarray(cv2.cvtColor(img, code))
    if img.dtype == np.uint16:
        img = np.right_shift(img.astype(np.uint16), 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise InputError(f"pixel type {img.dtype}", file=path, where=where,
                         expected="an 8- or 16-bit image")
    return np.ascontiguousarray(img)


# ------------------------------------------------------------------ writing
def write_error(path: str | Path, exc: OSError, where: str | None = None) -> InputError:
    """The one-line error for a file that cannot be written (read-only folder, ...)."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    return InputError(f"cannot write: {reason}", file=path, where=where)


def _temp_path(p: Path) -> Path:
    # Same folder (os.replace is atomic only within one file system), a hidden name
    # unique per process and call, and the target's suffix (cv2 and rerun choose the
    # format by it).
    return p.with_name(f".{p.stem}.{os.getpid()}.{secrets.token_hex(4)}.tmp{p.suffix}")


def make_parent(path: str | Path, *, where: str | None = None) -> Path:
    """Create the folder of an output file if needed; a failure is one :class:`InputError`."""
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise write_error(p, exc, where) from None
    return p


@contextmanager
def atomic_open(path: str | Path, mode: str = "w", *, encoding: str | None = "utf-8",
                newline: str | None = None, where: str | None = None,
                parents: bool = True) -> Iterator[IO[Any]]:
    """Open an output file that appears whole or not at all.

    The data go to a temporary file in the same folder, which replaces ``path``
    (``os.replace``, atomic on POSIX and Windows) when the ``with`` block ends
    without an exception; on an exception the temporary file is removed and an
    existing ``path`` is left as it was.  Every output file of every command is
    written through this (or :func:`atomic_write`); streams appended live (the
    guard's decision log) are line-buffered instead, see :func:`open_live_log`.

    Parameters
    ----------
    path : str or Path
    mode : {'w', 'wb'}
    encoding, newline : as for :func:`open` (text mode only)
    where : str, optional
        The option that named the file (``"--out"``), for the error message.
    parents : bool
        Create missing parent folders.

    Raises
    ------
    InputError
        When the file cannot be written (read-only folder, a parent that is a
        file, disk full): ``FILE: cannot write: REASON``.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    p = Path(path)
    if parents:
        make_parent(p, where=where)
    if p.is_dir():
        raise InputError("cannot write: is a folder", file=p, where=where,
                         expected="a file name")
    tmp = _temp_path(p)
    try:
        if mode == "wb":
            fh: IO[Any] = open(tmp, "wb")  # noqa: SIM115 - closed below
        else:
            fh = open(tmp, "w", encoding=encoding, newline=newline)  # noqa: SIM115
    except OSError as exc:
        raise write_error(p, exc, where) from None
    done = False
    try:
        with fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
        done = True
    except OSError as exc:
        raise write_error(p, exc, where) from None
    finally:
        if not done:
            tmp.unlink(missing_ok=True)


def atomic_write(path: str | Path, data: str | bytes, *, where: str | None = None,
                 parents: bool = True) -> Path:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` atomically (see :func:`atomic_open`).

    Returns
    -------
    Path
    """
    p = Path(path)
    if isinstance(data, bytes):
        with atomic_open(p, "wb", where=where, parents=parents) as fh:
            fh.write(data)
    else:
        with atomic_open(p, "w", where=where, parents=parents, newline="") as fh:
            fh.write(data)
    return p


def atomic_write_image(path: str | Path, image: Any, *, where: str | None = None,
                       parents: bool = True) -> Path:
    """Encode an image by its suffix (``cv2.imencode``) and write it atomically.

    Raises
    ------
    InputError
        For a suffix OpenCV cannot encode, or a file that cannot be written.
    """
    import cv2

    p = Path(path)
    try:
        ok, buf = cv2.imencode(p.suffix or ".png", image)
    except cv2.error:
        ok, buf = False, None
    if not ok or buf is None:
        raise InputError(f"cannot encode an image as {p.suffix or '(no suffix)'}", file=p,
                         where=where, expected="a .png, .tif, .jpg or .bmp file name")
    return atomic_write(p, buf.tobytes(), where=where, parents=parents)


def open_live_log(path: str | Path, *, where: str | None = None) -> IO[str]:
    """Open a log that is appended while a process runs (line-buffered: each line is on
    disk when written, a crash loses at most the line being written).

    Raises
    ------
    InputError
        When the file cannot be opened for appending.
    """
    p = make_parent(path, where=where)
    try:
        return p.open("a", encoding="utf-8", buffering=1)
    except OSError as exc:
        raise write_error(p, exc, where) from None
