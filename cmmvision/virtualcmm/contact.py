"""Collision geometry of the virtual CMM: contacts along moves, and travel limits.

The queries every motion of :class:`~cmmvision.virtualcmm.cmm.VirtualCMM`
runs before it starts, over the collision
:class:`~cmmvision.collision.engine.Engine` of the scene (physical contact
only, ``stop_mm = 0``):

* a straight move's first contact (:meth:`ContactChecks.check_linear`, the
  engine's swept check, sampled every 0.1 mm where fcl degenerates);
* a head rotation's first contact, checked at angle steps of at most
  :data:`ROTATION_STEP_DEG`;
* the contact of the tip sphere alone along a probing search
  (:meth:`ContactChecks._search`), sharpened by conservative advancement, and
  the surface normal there;
* the travel of the head pivot (:meth:`ContactChecks._check_travel`,
  :meth:`ContactChecks._travel_fraction`).

Without a scene (no engine) nothing is ever touched.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Final, NoReturn

import numpy as np

from cmmvision.collision.probe import head_direction
from cmmvision.exceptions import CollisionError
from cmmvision.ippdme.protocol import Command
from cmmvision.virtualcmm.state import CMMState, cmd_error, unit_vector

__all__ = ["ContactChecks", "ROTATION_STEP_DEG"]

#: Largest head-angle step between collision checks of a rotation, deg.
ROTATION_STEP_DEG: Final = 2.0
#: A move starting in contact may back out upward if it is free after this distance (mm).
_BACK_OUT_MM: Final = 50.0


class ContactChecks(CMMState):
    """Contact and travel queries of the virtual CMM (a mixin of its state).

    A hit is reported as ``(object, probe part)``: the scene object touched and
    the part of the probe or machine that touches it.
    """

    def check_linear(self, start_mm: np.ndarray, end_mm: np.ndarray, angles: np.ndarray,
                     skip: Callable[[str, str], bool] | None = None
                     ) -> tuple[float, tuple[str, str] | None]:
        """Fraction of the move ``start -> end`` before the first contact (1.0 when clear)."""
        if self._engine is None or np.allclose(start_mm, end_mm):
            return 1.0, None
        frac, hit, _ = self._first_contact(start_mm, end_mm, angles, skip)
        return frac, hit

    def _first_contact(self, start_mm: np.ndarray, end_mm: np.ndarray, angles: np.ndarray,
                       skip: Callable[[str, str], bool] | None
                       ) -> tuple[float, tuple[str, str] | None, np.ndarray | None]:
        """The engine's first contact along a move: (fraction, (object, part), point).

        fcl's distance degenerates for pairs that touch exactly; the engine then
        raises CollisionError, and the move is checked by sampling instead
        (steps of at most 0.1 mm, a contact counted where the pose touches).
        """
        ab = (float(angles[0]), float(angles[1]))
        try:
            check = self._engine.check_move(start_mm, end_mm, ab, clearance=False, skip=skip)
        except CollisionError:
            length = float(np.linalg.norm(end_mm - start_mm))
            steps = max(1, int(math.ceil(length / 0.1)))
            for k in range(steps + 1):
                f = k / steps
                tip = start_mm + f * (end_mm - start_mm)
                try:
                    c = self._engine.clearance(tip, ab, within_mm=0.0)
                    pairs = [p for p in c.contacts if not (skip and skip(p.object,
                                                                         p.probe_part))]
                except CollisionError:
                    pairs = []
                    if not (skip and skip("surface", "tip")):
                        return f, ("surface", "probe"), None
                if pairs:
                    return f, (pairs[0].object, pairs[0].probe_part), None
            return 1.0, None, None
        if check.contact is None:
            return 1.0, None, None
        return (float(check.contact.fraction), (check.contact.object, check.contact.probe_part),
                np.asarray(check.contact.point_mm, dtype=np.float64))

    def check_rotation(self, pivot_mm: np.ndarray, a0: np.ndarray, a1: np.ndarray
                       ) -> tuple[float, tuple[str, str] | None]:
        """Fraction of a head rotation before the probe first touches something."""
        if self._engine is None:
            return 1.0, None
        span = float(np.max(np.abs(a1[:2] - a0[:2])))
        steps = max(1, int(math.ceil(span / ROTATION_STEP_DEG)))
        length = self._probe_length()
        for k in range(1, steps + 1):
            f = k / steps
            ang = a0 + f * (a1 - a0)
            tip = pivot_mm - length * head_direction(ang[:2])
            hit = self.in_contact(tip, ang)
            if hit is not None:
                return (k - 1) / steps, hit
        return 1.0, None

    def in_contact(self, tip_mm: np.ndarray | None = None,
                   angles_deg: np.ndarray | None = None) -> tuple[str, str] | None:
        """What the probe or machine touches at a pose (default: now), if anything."""
        if self._engine is None:
            return None
        if tip_mm is None or angles_deg is None:
            tip_mm, angles_deg = self.state()
        try:
            c = self._engine.clearance(tip_mm, (float(angles_deg[0]), float(angles_deg[1])),
                                       within_mm=0.0)
        except CollisionError:  # fcl degenerates exactly at a touch: that is a contact
            return ("surface", "probe")
        if not c.in_contact:
            return None
        return c.contacts[0].object, c.contacts[0].probe_part

    def _backs_out(self, start: np.ndarray, target: np.ndarray, ang: np.ndarray,
                   skip: Callable[[str, str], bool] | None) -> bool:
        """Whether a move that starts in contact (a tool mounted into the part) backs out:
        it goes up (within 25 deg of +Z, as an operator raises the ram after a crash),
        leaves the contact within ``_BACK_OUT_MM`` and is clear from there on."""
        d = target - start
        length = float(np.linalg.norm(d))
        if length == 0.0 or d[2] < math.cos(math.radians(25.0)) * length \
                or self.in_contact(start, ang) is None:
            return False
        for s_mm in np.arange(0.5, min(length, _BACK_OUT_MM) + 1e-9, 0.5):
            out = start + (s_mm / length) * d
            if self.in_contact(out, ang) is None:
                return self.check_linear(out, target, ang, skip)[1] is None
        return False

    def _collided(self, hit: tuple[str, str], cmd: Command) -> NoReturn:
        """Record what was hit (:attr:`last_collision`) and fail with 2504 Collision."""
        self.last_collision = hit
        raise cmd_error(2504, cmd)

    def _search(self, a_pt: np.ndarray, s_pt: np.ndarray, ang: np.ndarray
                ) -> tuple[float | None, np.ndarray]:
        """First-contact fraction of the tip alone along the search, and the surface normal."""
        n_default = unit_vector(a_pt - s_pt)
        assert n_default is not None
        if self._engine is None:
            return None, n_default
        f0, hit, point = self._first_contact(a_pt, s_pt, ang,
                                             lambda obj, part: part != "tip")
        if hit is None:
            return None, n_default
        f, normal = self._refine_contact(a_pt, s_pt, f0, ang)
        if normal is None and point is not None:
            normal = unit_vector(a_pt + f * (s_pt - a_pt) - point)
        return f, (normal if normal is not None else n_default)

    def _tip_distance(self, tip_mm: np.ndarray, ang: np.ndarray, within_mm: float
                      ) -> tuple[float, np.ndarray | None]:
        """Distance from the tip sphere to the nearest surface, and that surface point."""
        try:
            c = self._engine.clearance(tip_mm, (float(ang[0]), float(ang[1])),
                                       within_mm=within_mm)
        except CollisionError:  # fcl's nearest points degenerate at a distance of ~0
            return 0.0, None
        if c.in_contact and any(p.probe_part == "tip" for p in c.contacts):
            return 0.0, None
        best = min((p for p in c.pairs if p.probe_part == "tip"),
                   key=lambda p: p.distance_mm, default=None)
        if best is None:
            return math.inf, None
        return best.distance_mm, best.point_mm

    def _refine_contact(self, a_pt: np.ndarray, s_pt: np.ndarray, f: float,
                        ang: np.ndarray) -> tuple[float, np.ndarray | None]:
        """Sharpen the engine's first-contact fraction of the tip by conservative advancement.

        Starts just before the bisection's bracket (not touching) and steps
        along the search by the tip's distance to the nearest surface, which
        can never step through it, until that distance is below 1e-6 mm.

        Returns
        -------
        fraction : float
        normal : ndarray, shape (3,), or None
            The surface normal at the contact: from the nearest surface point to
            the tip centre at the last step that was still apart.
        """
        seg = float(np.linalg.norm(s_pt - a_pt))
        if seg == 0.0:
            return f, None
        d = (s_pt - a_pt) / seg
        s = max(0.0, f * seg - 2e-3)
        normal = None
        for _ in range(50):
            centre = a_pt + s * d
            dist, point = self._tip_distance(centre, ang, 0.5)
            if point is not None and dist > 1e-9:
                normal = unit_vector(centre - point)
            if dist <= 1e-6:
                break
            if not math.isfinite(dist) or s + dist > f * seg + 0.01:
                # no surface near the engine's contact (its collide test may call a
                # touch some 10-100 nm early, hence the margin): keep its answer
                return f, normal
            s += dist
        return s / seg, normal

    def _travel_fraction(self, a: np.ndarray, b: np.ndarray, ang: np.ndarray) -> float:
        """How far along ``a -> b`` (0..1) the pivot stays within the travel."""
        off = self._probe_length() * head_direction(ang[:2])
        tr = self.travel
        return tr.exit_fraction(tr.point(a, off), tr.point(b, off))

    def _check_travel(self, tip_mm: np.ndarray, angles: np.ndarray, cmd: Command,
                      code: int = 1008) -> None:
        """Refuse (``code``) a tip position whose head pivot (or tip, for a scene's own
        travel) is outside the travel."""
        off = self._probe_length() * head_direction(angles[:2])
        if not self.travel.contains(self.travel.point(tip_mm, off)):
            raise cmd_error(code, cmd)
