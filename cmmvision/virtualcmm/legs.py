"""Motion of the virtual CMM over time: speed profiles and motion legs.

:class:`Trapezoid` is the speed profile of a straight move (accelerate,
cruise, decelerate; a triangle when the move is too short to reach the
cruise speed); :class:`Motion` is one leg the machine executes, a straight
tip move along such a profile or a head rotation about the fixed pivot, and
answers where the tip and the head angles are at any time of the leg.  Pure
arithmetic, no state: :class:`~cmmvision.virtualcmm.cmm.VirtualCMM` runs
the legs in (scaled) real time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cmmvision.collision.probe import head_direction

__all__ = ["Trapezoid", "Motion"]


@dataclass(frozen=True)
class Trapezoid:
    """Trapezoidal speed profile over a straight move (a triangle when too short).

    Parameters
    ----------
    length_mm : float
        Path length.
    speed_mm_s : float
        Cruise speed (> 0).
    accel_mm_s2 : float
        Acceleration and deceleration (> 0).
    """

    length_mm: float
    speed_mm_s: float
    accel_mm_s2: float

    def __post_init__(self) -> None:
        if not (self.speed_mm_s > 0 and self.accel_mm_s2 > 0 and self.length_mm >= 0):
            raise ValueError(f"need length >= 0 and positive speed and acceleration, got {self}")

    @property
    def peak_mm_s(self) -> float:
        """Highest speed reached (the cruise speed, or less for a triangle)."""
        return min(self.speed_mm_s, math.sqrt(self.length_mm * self.accel_mm_s2))

    @property
    def ramp_s(self) -> float:
        """Duration of the acceleration (and of the deceleration) phase, s."""
        return self.peak_mm_s / self.accel_mm_s2

    @property
    def duration_s(self) -> float:
        """Total time from rest to rest, s."""
        if self.length_mm == 0:
            return 0.0
        v, ramp = self.peak_mm_s, self.ramp_s
        return 2 * ramp + (self.length_mm - v * ramp) / v

    def distance_at(self, t_s: float) -> float:
        """Distance travelled after ``t_s`` seconds, mm (clamped to ``[0, length]``)."""
        total = self.duration_s
        if t_s <= 0 or total == 0:
            return 0.0
        if t_s >= total:
            return self.length_mm
        a, v, ramp = self.accel_mm_s2, self.peak_mm_s, self.ramp_s
        if t_s < ramp:
            return 0.5 * a * t_s * t_s
        if t_s <= total - ramp:
            return 0.5 * v * ramp + v * (t_s - ramp)
        r = total - t_s
        return self.length_mm - 0.5 * a * r * r

    def time_at(self, s_mm: float) -> float:
        """Time at which the distance ``s_mm`` is reached, s (inverse of :meth:`distance_at`)."""
        length = self.length_mm
        if s_mm <= 0 or length == 0:
            return 0.0
        if s_mm >= length:
            return self.duration_s
        a, v, ramp = self.accel_mm_s2, self.peak_mm_s, self.ramp_s
        d_ramp = 0.5 * v * ramp
        if s_mm < d_ramp:
            return math.sqrt(2 * s_mm / a)
        if s_mm <= length - d_ramp:
            return ramp + (s_mm - d_ramp) / v
        return self.duration_s - math.sqrt(2 * (length - s_mm) / a)


@dataclass(frozen=True)
class Motion:
    """One leg of motion: a straight tip move, or a head rotation about the pivot.

    Parameters
    ----------
    start_mm, end_mm : ndarray, shape (3,)
        Tip centre at the start and end, machine csy, mm (for a rotation the
        tip positions of the start and end angles).
    start_deg, end_deg : ndarray, shape (3,)
        Head angles (A, B, C) at the start and end, deg.
    duration_s : float
        Simulated time from start to end.
    stop_s : float
        Simulated time after which the machine stops (``duration_s`` unless a
        collision stops it earlier).
    profile : Trapezoid or None
        The speed profile of a straight move (``None`` for a rotation).
    pivot_mm : ndarray or None
        The fixed head pivot of a rotation.
    length_mm : float
        Probe length from tip to pivot (rotations).
    """

    start_mm: np.ndarray
    end_mm: np.ndarray
    start_deg: np.ndarray
    end_deg: np.ndarray
    duration_s: float
    stop_s: float
    profile: Trapezoid | None = None
    pivot_mm: np.ndarray | None = None
    length_mm: float = 0.0

    @classmethod
    def linear(cls, start_mm: np.ndarray, end_mm: np.ndarray, angles_deg: np.ndarray,
               speed_mm_s: float, accel_mm_s2: float, stop_fraction: float = 1.0) -> Motion:
        """A straight move; ``stop_fraction`` < 1 stops it at that fraction of the path."""
        start = np.asarray(start_mm, dtype=np.float64)
        end = np.asarray(end_mm, dtype=np.float64)
        prof = Trapezoid(float(np.linalg.norm(end - start)), speed_mm_s, accel_mm_s2)
        stop = prof.time_at(stop_fraction * prof.length_mm) if stop_fraction < 1 \
            else prof.duration_s
        ang = np.asarray(angles_deg, dtype=np.float64)
        return cls(start, end, ang, ang, prof.duration_s, stop, prof)

    @classmethod
    def rotation(cls, pivot_mm: np.ndarray, length_mm: float, start_deg: np.ndarray,
                 end_deg: np.ndarray, duration_s: float, stop_fraction: float = 1.0) -> Motion:
        """A head rotation about ``pivot_mm`` with the angles interpolated linearly."""
        pivot = np.asarray(pivot_mm, dtype=np.float64)
        a0 = np.asarray(start_deg, dtype=np.float64)
        a1 = np.asarray(end_deg, dtype=np.float64)
        tip0 = pivot - length_mm * head_direction(a0[:2])
        tip1 = pivot - length_mm * head_direction(a1[:2])
        return cls(tip0, tip1, a0, a1, duration_s, stop_fraction * duration_s, None, pivot,
                   float(length_mm))

    def state_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Tip position (3,) mm and head angles (3,) deg after ``t_s`` seconds."""
        t = min(max(t_s, 0.0), self.stop_s)
        if self.profile is not None:
            length = self.profile.length_mm
            if length == 0:
                return self.start_mm.copy(), self.start_deg.copy()
            f = self.profile.distance_at(t) / length
            return self.start_mm + f * (self.end_mm - self.start_mm), self.start_deg.copy()
        f = t / self.duration_s if self.duration_s > 0 else 1.0
        ang = self.start_deg + f * (self.end_deg - self.start_deg)
        assert self.pivot_mm is not None
        return self.pivot_mm - self.length_mm * head_direction(ang[:2]), ang

    @property
    def stopped_early(self) -> bool:
        """Whether the leg stops before its end (a collision cut it short)."""
        return self.stop_s < self.duration_s

