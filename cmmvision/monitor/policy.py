"""The verdict on a move: ``clear``, ``warn`` or ``collision``, and why.

Pure functions over the engine's results and the scene's thresholds
(:class:`~cmmvision.collision.scene.Safety`): below ``clearance_mm`` a move is
a warning, below ``stop_mm`` or touching it is a (predicted) collision.  The
path check and the guard decide through :func:`decide`, so that later
refinements (a braking envelope that grows ``stop_mm`` with speed, watchdogs)
change every decision in one place.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from cmmvision.collision.scene import Safety

STATUSES = ("clear", "warn", "collision")
_RANK = {s: i for i, s in enumerate(STATUSES)}


@dataclass(frozen=True)
class Verdict:
    """A decision: ``status`` and a one-line ``reason``."""

    status: str
    reason: str

    @property
    def allowed(self) -> bool:
        """Whether the move may run (clear or warn)."""
        return self.status != "collision"


def classify(min_clearance_mm: float, in_contact: bool, safety: Safety) -> str:
    """``'collision'`` when touching or below ``stop_mm``, ``'warn'`` below
    ``clearance_mm``, else ``'clear'``.

    Parameters
    ----------
    min_clearance_mm : float
        Smallest clearance over the move, mm (``inf`` when nothing is near).
    in_contact : bool
        Whether some part touches an object (or starts inside a solid).
    safety : Safety
    """
    if in_contact or (not math.isnan(min_clearance_mm) and min_clearance_mm < safety.stop_mm):
        return "collision"
    if min_clearance_mm < safety.clearance_mm:
        return "warn"
    return "clear"


def decide(min_clearance_mm: float, in_contact: bool, safety: Safety, *,
           what: str = "", outside_travel: bool = False) -> Verdict:
    """The :class:`Verdict` for a move's clearance, with a readable reason.

    Parameters
    ----------
    min_clearance_mm : float
    in_contact : bool
    safety : Safety
    what : str
        The nearest or touching pair, e.g. ``"tip / bracket"``.
    outside_travel : bool
        The move leaves the machine's travel: refused as a collision.
    """
    if outside_travel:
        return Verdict("collision", "outside the machine's travel")
    status = classify(min_clearance_mm, in_contact, safety)
    pair = f" ({what})" if what else ""
    if status == "collision":
        if in_contact:
            return Verdict(status, f"contact{pair}")
        return Verdict(status, f"clearance {min_clearance_mm:.3f} mm below stop_mm "
                               f"{safety.stop_mm:g}{pair}")
    if status == "warn":
        return Verdict(status, f"clearance {min_clearance_mm:.3f} mm below clearance_mm "
                               f"{safety.clearance_mm:g}{pair}")
    return Verdict(status, "clear")


def worst(statuses: Iterable[str]) -> str:
    """The most severe of some statuses (``'clear'`` for none)."""
    out = "clear"
    for s in statuses:
        if _RANK[s] > _RANK[out]:
            out = s
    return out
