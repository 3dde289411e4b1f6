"""A bridge CMM's moving structure: parts attached to the axes, travel limits, home.

Axis assignment (the usual one for a moving-bridge CMM)::

            leg      bridge beam (moves with Y)       leg
           +--+==================================+--+
           |  |        +----------+              |  |
           |  |        | carriage |  (moves with X along the beam, and with Y)
           |  |        +--+----+--+              |  |
           |  |           |ram |   (moves with X, Y and Z)
           |  |           |    |
           |  |           +----+
           |  |           |head|   indexing head; the probe hangs below it
     ======+==+===========+====+=================+==+====  table top, z = 0
        y -> into the page (the bridge travels along Y)

* **Y** moves the whole bridge (beam and legs) along the table;
* **X** moves the carriage along the beam;
* **Z** moves the ram (quill) up and down through the carriage.

The machine position is the **head pivot**: the top of the probe body, that
is the tip centre plus ``total_length_mm * u`` (see :mod:`cmmvision.collision.probe`).
A part's centre at machine position ``p`` is ``center_mm + follows * p``,
where ``follows`` masks the axes the part moves with (``"xyz"`` for the ram,
``"xy"`` for the carriage, ``"y"`` for the bridge).  ``travel_mm`` bounds the
pivot.  File format (``models/cmm/*.toml``)::

    name = "bridge-700x1000x660"
    table_z_mm = 0.0
    travel_mm = [[0.0, 700.0], [0.0, 1000.0], [30.0, 690.0]]    # pivot x, y, z
    home_mm = [0.0, 0.0, 690.0]                                 # pivot at Home

    [[part]]
    name = "ram"
    box_mm = [90.0, 90.0, 900.0]      # size (or cylinder_mm = [radius, height])
    center_mm = [0.0, 0.0, 510.0]     # centre when the pivot is at (0, 0, 0)
    follows = "xyz"
    ignore = []                       # objects this part may touch (e.g. "table")
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cmmvision.exceptions import InputError
from cmmvision.fileio import check_keys, read_toml

MACHINE_KEYS = {"name", "description", "table_z_mm", "travel_mm", "home_mm", "part"}
PART_KEYS = {"name", "box_mm", "cylinder_mm", "center_mm", "follows", "ignore"}


@dataclass(frozen=True)
class MachinePart:
    """One rigid part of the machine, an axis-aligned box or a vertical cylinder.

    Parameters
    ----------
    name : str
    kind : str
        ``'box'`` or ``'cylinder'``.
    size_mm : ndarray, shape (3,)
        Box edge lengths; for a cylinder ``(radius, radius, height)``.
    center_mm : ndarray, shape (3,)
        Centre when the pivot is at the origin.
    follows : ndarray, shape (3,)
        1.0 for each axis the part moves with, else 0.0.
    ignore : tuple of str
        Objects the part is allowed to touch (a leg rides beside the table).
    """

    name: str
    kind: str
    size_mm: np.ndarray
    center_mm: np.ndarray
    follows: np.ndarray
    ignore: tuple[str, ...] = ()

    def center_at(self, pivot_mm: np.ndarray) -> np.ndarray:
        """Centre of the part for a pivot position, shape (3,), mm."""
        return self.center_mm + self.follows * np.asarray(pivot_mm, dtype=np.float64)

    @property
    def half_extent_mm(self) -> np.ndarray:
        if self.kind == "box":
            return 0.5 * self.size_mm
        return np.array([self.size_mm[0], self.size_mm[0], 0.5 * self.size_mm[2]])


@dataclass(frozen=True)
class MachineModel:
    """The moving structure of a CMM, its travel (of the pivot) and home position."""

    name: str
    parts: tuple[MachinePart, ...]
    travel_mm: np.ndarray  # (3, 2): [[xmin, xmax], [ymin, ymax], [zmin, zmax]] of the pivot
    home_mm: np.ndarray  # (3,): pivot at Home
    table_z_mm: float = 0.0
    path: Path | None = None

    def within_travel(self, pivot_mm: np.ndarray, tol_mm: float = 1e-6) -> bool:
        """Whether a pivot position lies inside the travel limits."""
        p = np.asarray(pivot_mm, dtype=np.float64)
        return bool(np.all(p >= self.travel_mm[:, 0] - tol_mm)
                    and np.all(p <= self.travel_mm[:, 1] + tol_mm))

    def home_tip_mm(self, probe_total_length_mm: float, u: np.ndarray) -> np.ndarray:
        """Tip centre at Home for a probe of the given length and direction ``u``."""
        return self.home_mm - probe_total_length_mm * np.asarray(u, dtype=np.float64)


def _vec(value: Any, n: int, file: Path, where: str, expected: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"bad value {value!r}", file=file, where=where,
                         expected=expected) from None
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise InputError(f"bad value {value!r}", file=file, where=where, expected=expected)
    return arr


def load_machine(path: str | Path) -> MachineModel:
    """Read a machine file (``models/cmm/*.toml``, format in the module docstring).

    Raises
    ------
    InputError
        Missing file, TOML syntax, unknown keys or malformed values, naming the key.
    """
    p = Path(path)
    data = read_toml(p, expected="a machine TOML file")
    return machine_from_dict(data, file=p)


def machine_from_dict(data: Mapping[str, Any], *, file: Path) -> MachineModel:
    """Build a :class:`MachineModel` from parsed TOML (see :func:`load_machine`)."""
    check_keys(data, MACHINE_KEYS, file=file)
    for key in ("travel_mm", "home_mm"):
        if key not in data:
            raise InputError("missing key", file=file, where=key)
    try:
        travel = np.asarray(data["travel_mm"], dtype=np.float64)
    except (TypeError, ValueError):
        travel = np.zeros(0)
    if travel.shape != (3, 2) or not np.all(travel[:, 0] < travel[:, 1]):
        raise InputError(f"bad value {data['travel_mm']!r}", file=file, where="travel_mm",
                         expected="[[xmin, xmax], [ymin, ymax], [zmin, zmax]] with min < max")
    home = _vec(data["home_mm"], 3, file, "home_mm", "[x, y, z] in mm")
    table_z = data.get("table_z_mm", 0.0)
    if isinstance(table_z, bool) or not isinstance(table_z, int | float):
        raise InputError(f"bad value {table_z!r}", file=file, where="table_z_mm",
                         expected="a number in mm")
    parts = []
    raw_parts = data.get("part", [])
    if not isinstance(raw_parts, list):
        raise InputError("not an array of tables", file=file, where="part",
                         expected="[[part]] tables")
    names: set[str] = set()
    for i, raw in enumerate(raw_parts):
        where = f"part[{i}]"
        check_keys(raw, PART_KEYS, file=file, where=where)
        name = raw.get("name")
        if not isinstance(name, str) or not name or name in names:
            raise InputError(f"bad or duplicate name {name!r}", file=file, where=f"{where}.name",
                             expected="a unique non-empty string")
        names.add(name)
        where = f"part {name!r}"
        if ("box_mm" in raw) == ("cylinder_mm" in raw):
            raise InputError("needs exactly one shape", file=file, where=where,
                             expected="box_mm = [x, y, z] or cylinder_mm = [radius, height]")
        if "box_mm" in raw:
            kind = "box"
            size = _vec(raw["box_mm"], 3, file, f"{where}.box_mm", "3 positive numbers")
        else:
            kind = "cylinder"
            rh = _vec(raw["cylinder_mm"], 2, file, f"{where}.cylinder_mm",
                      "[radius, height], positive")
            size = np.array([rh[0], rh[0], rh[1]])
        if np.any(size <= 0):
            raise InputError("sizes must be positive", file=file, where=f"{where}.{kind}_mm")
        center = _vec(raw.get("center_mm", [0.0, 0.0, 0.0]), 3, file, f"{where}.center_mm",
                      "[x, y, z] in mm")
        follows_s = raw.get("follows", "")
        if not isinstance(follows_s, str) or set(follows_s) - set("xyz"):
            raise InputError(f"bad value {follows_s!r}", file=file, where=f"{where}.follows",
                             expected="a subset of 'xyz'")
        follows = np.array([float(c in follows_s) for c in "xyz"])
        ignore = raw.get("ignore", [])
        if not isinstance(ignore, list) or not all(isinstance(s, str) for s in ignore):
            raise InputError(f"bad value {ignore!r}", file=file, where=f"{where}.ignore",
                             expected="a list of object names")
        parts.append(MachinePart(name, kind, size, center, follows, tuple(ignore)))
    return MachineModel(str(data.get("name", file.stem)), tuple(parts), travel, home,
                        float(table_z), file)
