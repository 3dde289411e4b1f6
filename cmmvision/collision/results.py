"""What the collision engine answers: geometry only (distances, contacts, fractions).

The engine never classifies: :mod:`cmmvision.monitor.policy` turns these into
clear / warn / collision.  Points are CMM coordinates, mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Closest", "Contact", "PairClearance", "Clearance", "MoveCheck"]


@dataclass(frozen=True)
class Closest:
    """The nearest pair: object, probe (or machine) part, and the nearest points.

    ``point_mm`` lies on the object, ``probe_point_mm`` on the part; both (3,), CMM mm.
    """

    object: str
    probe_part: str
    distance_mm: float
    point_mm: np.ndarray
    probe_point_mm: np.ndarray

    def to_json(self) -> dict[str, Any]:
        return {"object": self.object, "probe_part": self.probe_part,
                "point_mm": _round(self.point_mm)}


@dataclass(frozen=True)
class Contact:
    """A contact (or the first approach within ``stop_mm``) along a move.

    ``fraction`` is how far along the move (0 to 1); ``point_mm`` (3,) is on the object.
    """

    object: str
    probe_part: str
    fraction: float
    point_mm: np.ndarray
    touching: bool = True

    def to_json(self) -> dict[str, Any]:
        return {"object": self.object, "probe_part": self.probe_part,
                "fraction": round(float(self.fraction), 6), "point_mm": _round(self.point_mm)}


@dataclass(frozen=True)
class PairClearance:
    """Distance of one (part, object) pair; ``0`` and ``in_contact`` when they touch."""

    object: str
    probe_part: str
    distance_mm: float
    in_contact: bool
    point_mm: np.ndarray | None = None
    probe_point_mm: np.ndarray | None = None


@dataclass(frozen=True)
class Clearance:
    """Result of :meth:`Engine.clearance` at one probe position.

    Geometry only: :func:`cmmvision.monitor.policy.position_status` makes the
    verdict.

    Parameters
    ----------
    min_clearance_mm : float
        Smallest distance from any probe/machine part to any object or the table; 0 in contact.
    in_contact : bool
    closest : Closest or None
        The nearest pair when separated.
    contacts : tuple of PairClearance
        The pairs in contact (surface contact or a part inside a solid).
    pairs : tuple of PairClearance
        Every pair within ``within_mm`` (default the warn threshold), nearest first.
    """

    min_clearance_mm: float
    in_contact: bool
    closest: Closest | None
    contacts: tuple[PairClearance, ...] = ()
    pairs: tuple[PairClearance, ...] = ()


@dataclass(frozen=True)
class MoveCheck:
    """Result of :meth:`Engine.check_move` for a linear move.

    Geometry only: :func:`cmmvision.monitor.policy.move_status` makes the
    verdict.

    Parameters
    ----------
    min_clearance_mm : float
        Minimum clearance over the whole move (0 when touching); ``inf`` when
        not computed (``clearance=False`` and nothing within ``clearance_mm``).
    contact : Contact or None
        The first contact (``touching``), or else the first approach within
        ``stop_mm`` (``touching`` False); None when the move never comes that close.
    closest : Closest or None
        Where the minimum clearance is attained, when separated.
    start_mm, end_mm : ndarray, shape (3,)
    head_angles_deg : tuple of float
    """

    min_clearance_mm: float
    contact: Contact | None
    closest: Closest | None
    start_mm: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(3))
    end_mm: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(3))
    head_angles_deg: tuple[float, float] = (0.0, 0.0)

    @property
    def touching(self) -> bool:
        """Whether some part touches an object (or starts inside a solid) on the move."""
        return self.contact is not None and self.contact.touching


def _round(v: np.ndarray, nd: int = 4) -> list[float]:
    return [round(float(x), nd) for x in np.asarray(v).reshape(-1)]
