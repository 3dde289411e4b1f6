"""The probe in the tip frame, oriented by the head angles A and B.

The probe is a stack of solids along one axis, starting at the tip centre
(the point the CMM reports)::

                 +-------+   <- top of the body: the head pivot (where the
                 |       |      indexing head / ram of the machine model sits)
                 | body  |   body_length_mm, body_diameter_mm
                 |       |
                 +-------+
                    | |      extension (optional): extension_length_mm,
                    | |      extension_diameter_mm
                    | |
                    | |      stylus: stylus_length_mm (tip centre to the next
                    | |      part), stylus_diameter_mm
                   (   )     tip: a sphere of tip_diameter_mm centred on the
                    ---           tip centre (the origin of the tip frame)

        u (unit vector from the tip toward the body) points up the stack.

Head angles (docs/formats/scene.md): ``u = Rz(B) @ Rx(A) @ (0, 0, 1)`` in CMM
coordinates.  A tilts the stylus away from straight down, B turns it about
the vertical axis::

      A = 0:  u = (0, 0, 1)        body straight above the tip (stylus along -Z)
      A = 90, B = 0:  u = (0, -1, 0)   body on the -Y side, stylus points +Y
      A = 90, B = 90: u = (1, 0, 0)    body on the +X side, stylus points -X

            z
            ^   u (A = 0)
            |  /
            | / A       Rx(A) tilts (0, 0, 1) toward -Y,
            |/          then Rz(B) turns it about z.
       -----+------> y

Every part is a solid; the stylus starts at the tip centre (inside the tip
sphere) and each part starts where the previous one ends.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cmmvision.exceptions import InputError
from cmmvision.fileio import check_keys

if TYPE_CHECKING:  # pragma: no cover
    import trimesh

PROBE_KEYS = {
    "tip_diameter_mm", "stylus_length_mm", "stylus_diameter_mm", "body_length_mm",
    "body_diameter_mm", "head_angles_deg", "extension_length_mm", "extension_diameter_mm",
    "name",
}


def head_direction(head_angles_deg: Sequence[float] | np.ndarray) -> np.ndarray:
    """Unit vector from the tip toward the probe body, ``Rz(B) @ Rx(A) @ (0, 0, 1)``.

    Parameters
    ----------
    head_angles_deg : array_like, shape (2,), deg
        ``(A, B)`` of the indexable head.

    Returns
    -------
    u : ndarray, shape (3,)
    """
    return head_rotation(head_angles_deg)[:, 2].copy()


def head_rotation(head_angles_deg: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rotation ``Rz(B) @ Rx(A)`` (shape (3, 3)) that maps the probe's local +Z to ``u``."""
    ab = np.asarray(head_angles_deg, dtype=np.float64).reshape(-1)
    if ab.shape != (2,) or not np.all(np.isfinite(ab)):
        raise ValueError(f"head angles must be 2 finite numbers (A, B) in degrees, got {ab}")
    # extrinsic x then z: R = Rz(B) @ Rx(A), written out (scipy's Rotation.from_euler("xz")
    # gives the same matrix, tested, at ~20x the cost: a head rotation's check evaluates
    # this at every sampled angle)
    a, b = math.radians(float(ab[0])), math.radians(float(ab[1]))
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    return np.array([[cb, -sb * ca, sb * sa], [sb, cb * ca, -cb * sa], [0.0, sa, ca]])


@dataclass(frozen=True)
class ProbePart:
    """One solid of the probe in the tip frame (before the head rotation).

    Parameters
    ----------
    name : str
        ``'tip'``, ``'stylus'``, ``'extension'`` or ``'body'``.
    kind : str
        ``'sphere'`` (centred at the origin) or ``'cylinder'`` (along local +Z).
    radius_mm : float
    start_mm, end_mm : float
        Extent along the probe axis ``u`` (cylinders); 0 and 0 for the tip sphere.
    """

    name: str
    kind: str
    radius_mm: float
    start_mm: float = 0.0
    end_mm: float = 0.0

    @property
    def length_mm(self) -> float:
        return self.end_mm - self.start_mm


@dataclass(frozen=True)
class ProbeSpec:
    """A probe: tip, stylus, optional extension, body, and the current head angles.

    All lengths in mm.  ``head_angles_deg`` is ``(A, B)``.
    """

    tip_diameter_mm: float = 4.0
    stylus_length_mm: float = 50.0
    stylus_diameter_mm: float = 2.5
    body_length_mm: float = 60.0
    body_diameter_mm: float = 25.0
    head_angles_deg: tuple[float, float] = (0.0, 0.0)
    extension_length_mm: float = 0.0
    extension_diameter_mm: float = 0.0
    name: str = "probe"

    def __post_init__(self) -> None:
        for key in ("tip_diameter_mm", "stylus_diameter_mm", "body_diameter_mm"):
            v = float(getattr(self, key))
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"{key} must be a positive number, got {v}")
        for key in ("stylus_length_mm", "body_length_mm", "extension_length_mm"):
            v = float(getattr(self, key))
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{key} must be a non-negative number, got {v}")
        if self.stylus_length_mm <= 0:
            raise ValueError("stylus_length_mm must be positive")
        if self.extension_length_mm > 0 and self.extension_diameter_mm <= 0:
            raise ValueError("extension_diameter_mm must be positive with an extension")
        ab = tuple(float(x) for x in self.head_angles_deg)
        if len(ab) != 2 or not all(np.isfinite(ab)):
            raise ValueError(f"head_angles_deg must be 2 numbers, got {self.head_angles_deg}")
        object.__setattr__(self, "head_angles_deg", ab)

    @property
    def tip_radius_mm(self) -> float:
        return 0.5 * self.tip_diameter_mm

    @property
    def total_length_mm(self) -> float:
        """Tip centre to the top of the body (the head pivot), mm."""
        return self.stylus_length_mm + self.extension_length_mm + self.body_length_mm

    def with_head_angles(self, head_angles_deg: Sequence[float]) -> ProbeSpec:
        """The same probe at other head angles (A, B), deg."""
        a, b = (float(x) for x in head_angles_deg)
        return replace(self, head_angles_deg=(a, b))

    def parts(self) -> tuple[ProbePart, ...]:
        """The solids, tip first, in the tip frame along local +Z."""
        out = [ProbePart("tip", "sphere", self.tip_radius_mm)]
        z = self.stylus_length_mm
        out.append(ProbePart("stylus", "cylinder", 0.5 * self.stylus_diameter_mm, 0.0, z))
        if self.extension_length_mm > 0:
            out.append(ProbePart("extension", "cylinder", 0.5 * self.extension_diameter_mm,
                                 z, z + self.extension_length_mm))
            z += self.extension_length_mm
        if self.body_length_mm > 0:
            out.append(ProbePart("body", "cylinder", 0.5 * self.body_diameter_mm,
                                 z, z + self.body_length_mm))
        return tuple(out)

    def pivot_mm(self, tip_mm: Sequence[float] | np.ndarray,
                 head_angles_deg: Sequence[float] | None = None) -> np.ndarray:
        """The top of the body (head pivot) for a tip position, shape (3,), mm."""
        ab = self.head_angles_deg if head_angles_deg is None else head_angles_deg
        return np.asarray(tip_mm, dtype=np.float64) + self.total_length_mm * head_direction(ab)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "tip_diameter_mm": self.tip_diameter_mm,
            "stylus_length_mm": self.stylus_length_mm,
            "stylus_diameter_mm": self.stylus_diameter_mm,
            "body_length_mm": self.body_length_mm,
            "body_diameter_mm": self.body_diameter_mm,
            "head_angles_deg": list(self.head_angles_deg),
        }
        if self.extension_length_mm > 0:
            d["extension_length_mm"] = self.extension_length_mm
            d["extension_diameter_mm"] = self.extension_diameter_mm
        return d


def probe_from_table(table: Mapping[str, Any], *, file: str | Path | None = None,
                     where: str = "[probe]") -> ProbeSpec:
    """Read a ``[probe]`` table (docs/formats/scene.md) into a :class:`ProbeSpec`.

    Raises
    ------
    InputError
        Unknown keys, or values that are not positive numbers, naming the key.
    """
    check_keys(table, PROBE_KEYS, file=file, where=where)
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        if key == "name":
            kwargs[key] = str(value)
            continue
        if key == "head_angles_deg":
            try:
                ab = [float(x) for x in value]
            except (TypeError, ValueError):
                ab = []
            if len(ab) != 2 or not all(np.isfinite(ab)):
                raise InputError(f"bad value {value!r}", file=file, where=f"{where}.{key}",
                                 expected="[A, B] in degrees")
            kwargs[key] = (ab[0], ab[1])
            continue
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise InputError(f"bad value {value!r}", file=file, where=f"{where}.{key}",
                             expected="a number in mm")
        kwargs[key] = float(value)
    try:
        return ProbeSpec(**kwargs)
    except ValueError as exc:
        raise InputError(str(exc), file=file, where=where) from None


def probe_meshes(probe: Any) -> list[tuple[str, trimesh.Trimesh]]:
    """The probe's solids in the tip frame (local +Z toward the body), for display and masks.

    Parameters
    ----------
    probe : ProbeSpec

    Returns
    -------
    list of (name, trimesh.Trimesh)
    """
    import trimesh

    out = []
    for part in probe.parts():
        if part.kind == "sphere":
            m = trimesh.creation.icosphere(subdivisions=2, radius=part.radius_mm)
        else:
            m = trimesh.creation.cylinder(radius=part.radius_mm, height=part.length_mm,
                                          sections=24)
            m.apply_translation([0.0, 0.0, 0.5 * (part.start_mm + part.end_mm)])
        out.append((part.name, m))
    return out
