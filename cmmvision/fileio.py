"""Reading the project's TOML, JSON and image files, with one error wording for all of them.

Every reader of a user file (scene, machine, probe, preset, session, check,
calibration, truth) opens it here, so a missing file or a syntax error gives
the same one-line :class:`~cmmvision.exceptions.InputError` everywhere:
``FILE: file not found (expected ...)``, ``FILE: not valid TOML: ...`` or
``FILE: line N: not valid JSON: ...``.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Any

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
