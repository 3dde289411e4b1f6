"""The virtual CMM: a simulated bridge CMM behind :mod:`cmmvision.ippdme.server`.

:class:`VirtualCMM` keeps the machine state (tip position, head angles, homed,
tools and their parameters, coordinate systems, report formats) and runs the
motion commands over time:

* **Motion.**  ``GoTo`` moves the tip on the straight segment with a
  trapezoidal speed profile (``Tool.GoToPar.Speed`` / ``Accel``; a triangle
  when the move is too short to reach the speed); ``Home`` raises Z to the
  home height, then moves in X/Y; head rotations (``GoTo(Tool.A/B)``,
  ``AlignTool``) turn the probe about the fixed head pivot, the tip swinging
  round.  Time runs ``speed_factor`` times faster than real time, so tests
  and demos need not wait.  ``%`` comes when the target is reached.
* **Collisions.**  Every move is checked from the current position with the
  collision :class:`~cmmvision.collision.engine.Engine` before it starts
  (physical contact only: ``stop_mm = 0``); a move that hits the scene runs
  up to the first contact, stops there and fails with **2504 Collision**, so
  an unguarded program visibly crashes the machine.  A head rotation is
  checked at angle steps of at most ``ROTATION_STEP_DEG``.
* **Probing.**  ``PtMeas`` follows the spec [S 6.3.2.13]: approach point
  ``A = P + (Approach + r) n``, search toward ``S = P - Search n`` at
  ``PtMeasPar`` speed, contact where the tip sphere first touches a surface
  (the engine's first-contact fraction of the tip alone), the tip centre at
  contact reported in the ``OnPtMeasReport`` format, retract; no contact by
  ``S`` is **1006 Surface not found**.  Any other part of the probe or the
  machine touching something on the way is a 2504.  With ``probing =
  "nominal"`` (no scene geometry, for protocol replays) the tip touches at
  the nominal point ``P + r n``.
* **Scanning.**  ``ScanOnLine`` and ``ScanOnCircle``: an implicit PtMeas at
  the start, then the surface found at every StepW along the line or arc
  (the tip sliding on it, every other part checked), reported in the
  ``OnScanReport`` format; scans of unknown contours (``ScanIn*``) are 0501.
* **Limits.**  Targets outside the travel of the head pivot are refused
  before moving (1008, as NIST's server does); a search that runs into the
  travel limit stops there with 2500.

Coordinates on the wire are the tip centre in the active coordinate system.
``SetCsyTransformation(csy, X0, Y0, Z0, Theta, Psi, Phi)`` follows NIST's
reading of spec 1.4.3 section 6.3.3.3 and its Appendix A matrix (NIST's
server, ``SetCsyTransformation.res``, and the guard's
:mod:`cmmvision.monitor.machine_state` agree): ``p_csy = M @ p_machine + (X0,
Y0, Z0)`` with ``M = R.T`` and ``R = Rz(Psi) Rx(Theta) Rz(Phi)`` (z-x-z Euler
angles, degrees), so ``(X0, Y0, Z0)`` is the machine origin in that system.
Head angles follow FORMATS.md section 4: ``u = Rz(B) Rx(A) (0, 0, 1)`` is the
direction from the tip toward the probe body; Tool.C turns the stylus about
its own axis (no geometric effect for the straight styli modelled here).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from scipy.spatial.transform import Rotation

from cmmvision.collision.machine import MachineModel
from cmmvision.collision.probe import ProbeSpec, head_direction
from cmmvision.collision.scene import Safety, Scene
from cmmvision.exceptions import CollisionError
from cmmvision.ippdme.protocol import (
    Arg,
    Command,
    Name,
    Number,
    String,
    enum,
    prop,
)
from cmmvision.ippdme.server import CommandError, Reply

__all__ = ["Trapezoid", "Motion", "Param", "ToolState", "VirtualCMM", "default_machine",
           "ROTATION_STEP_DEG", "GET_ITEMS"]

#: Largest head-angle step between collision checks of a rotation, deg.
ROTATION_STEP_DEG: Final = 2.0
#: Items ``Get`` (and OnMoveReportE) understands.
GET_ITEMS: Final = ("X", "Y", "Z", "R", "Tool.A", "Tool.B", "Tool.C")
_PTMEAS_ITEMS: Final = frozenset({*GET_ITEMS, "IJK", "ER", "Q"})
_CSYS: Final = ("MachineCsy", "MoveableMachineCsy", "MultipleArmCsy", "PartCsy")
_CSY_ALL: Final = (*_CSYS, "JogDisplayCsy", "JogMoveCsy", "SensorCsy")
_RESERVED_TOOLS: Final = ("BaseTool", "UnDefTool", "NoTool", "RefTool")
#: Time an indexing head needs per rotation, s (simulated).
_ROTATE_S: Final = 1.0
#: A finished search leaves the tip this far before the contact (mm), so it rests clear.
_BACKOFF_MM: Final = 5e-4
#: A crashed move stops this far before the first contact (mm), where it is still clear.
_CRASH_STOP_MM: Final = 0.005
#: A move starting in contact may back out upward if it is free after this distance (mm).
_BACK_OUT_MM: Final = 50.0
#: Most points one ScanOnLine may measure.
_SCAN_MAX_POINTS: Final = 10000
_A_RANGE_DEG: Final = (0.0, 115.0)
_B_RANGE_DEG: Final = (-180.0, 180.0)
_INDEX_STEP_DEG: Final = 7.5


# ------------------------------------------------------------------ profiles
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
        return self.stop_s < self.duration_s


# ----------------------------------------------------------------- tools
@dataclass
class Param:
    """One numeric tool parameter with its ``Min``/``Max``/``Def`` and actual value."""

    min: float
    max: float
    default: float
    act: float = math.nan

    def __post_init__(self) -> None:
        if math.isnan(self.act):
            self.act = self.default

    def get(self, suffix: str) -> float:
        return {"Act": self.act, "Def": self.default, "Min": self.min, "Max": self.max}[suffix]


_PARAM_BLOCKS: Final = {
    "GoToPar": {"Speed": (1.0, 500.0, 100.0), "Accel": (1.0, 3000.0, 500.0)},
    "PtMeasPar": {"Speed": (0.1, 500.0, 5.0), "Accel": (1.0, 1000.0, 100.0),
                  "Approach": (0.0, 100.0, 3.0), "Search": (0.0, 100.0, 5.0),
                  "Retract": (-1.0, 100.0, 3.0)},
}


def _new_params(measuring: bool = True) -> dict[str, dict[str, Param]]:
    """Fresh parameter blocks; a tool that cannot measure (NoTool) has no PtMeasPar."""
    return {block: {key: Param(*vals) for key, vals in keys.items()}
            for block, keys in _PARAM_BLOCKS.items() if measuring or block != "PtMeasPar"}


@dataclass
class ToolState:
    """A tool the server knows: its probe geometry (``None``: no probe) and parameters."""

    name: str
    probe: ProbeSpec | None
    params: dict[str, dict[str, Param]] = field(default_factory=_new_params)

    def reset(self) -> None:
        """Every ``.Act`` back to its ``.Def`` (on a tool change)."""
        for block in self.params.values():
            for p in block.values():
                p.act = p.default

    @property
    def can_measure(self) -> bool:
        return self.probe is not None and self.name not in ("NoTool", "BaseTool", "UnDefTool")


#: Geometry used for a head with no probe (NoTool): a stub at the pivot.
_STUB = ProbeSpec(tip_diameter_mm=1.0, stylus_length_mm=0.5, stylus_diameter_mm=1.0,
                  body_length_mm=0.0, body_diameter_mm=1.0, name="no-probe")


def default_machine(travel_mm: Sequence[Sequence[float]] | None = None,
                    home_mm: Sequence[float] = (0.0, 0.0, 500.0)) -> MachineModel:
    """A machine with no moving parts: travel (of the pivot) and home only.

    Default travel: +-2000 mm on every axis (a generous box for protocol
    replays, whose coordinates come from other machines), home 500 mm above
    the origin.
    """
    travel = np.asarray(travel_mm if travel_mm is not None else [[-2000.0, 2000.0]] * 3,
                        dtype=np.float64)
    return MachineModel("virtual", (), travel, np.asarray(home_mm, dtype=np.float64), -1e9)


# --------------------------------------------------------------- helpers
def _err(code: int, cmd: Command | str, text: str | None = None,
         severity: int | None = None) -> CommandError:
    return CommandError.of(code, cmd if isinstance(cmd, str) else cmd.name, text=text,
                           severity=severity)


def _rot(theta: float, psi: float, phi: float) -> np.ndarray:
    return Rotation.from_euler("ZXZ", [psi, theta, phi], degrees=True).as_matrix()


def _num(a: Arg) -> float:
    if isinstance(a, Number):
        return a.value
    raise ValueError("not a number")


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else None


class VirtualCMM:
    """A simulated bridge CMM: state, motion over time, probing and collisions.

    Parameters
    ----------
    scene : Scene, optional
        The cell: objects to probe and to crash into, the machine model
        (travel, home, moving parts) and the probe.  Without one the machine
        is :func:`default_machine` and nothing can be touched.
    machine : MachineModel, optional
        Overrides the scene's machine.
    speed_factor : float
        Simulated seconds per real second (1 is real time).
    probing : str
        ``'scene'`` (contact on the scene's geometry; 1006 when none) or
        ``'nominal'`` (contact at the nominal point; for protocol replays).
    tools : dict of str to ProbeSpec, optional
        Named probes; default ``{"Probe1": scene.probe}``.  ``RefTool`` has
        the geometry of the first one, ``NoTool`` none.
    home_mm : array_like, shape (3,), optional
        Head pivot at Home; default the machine's ``home_mm``.
    collisions : bool
        Check moves against the scene (default True when there is a scene).
    tool : str, optional
        The tool mounted at start (default: the first named probe).
    clock : callable
        Real-time clock in seconds (``time.monotonic``).
    """

    machine_class = "CartCMM"
    dme_version = "1.4"

    def __init__(self, scene: Scene | None = None, *, machine: MachineModel | None = None,
                 speed_factor: float = 1.0, probing: str = "scene",
                 tools: dict[str, ProbeSpec] | None = None,
                 home_mm: Sequence[float] | None = None, collisions: bool | None = None,
                 tool: str | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not (speed_factor > 0 and math.isfinite(speed_factor)):
            raise ValueError(f"speed_factor must be a positive number, got {speed_factor}")
        if probing not in ("scene", "nominal"):
            raise ValueError(f"probing must be 'scene' or 'nominal', got {probing!r}")
        self.scene = scene
        self.machine = machine or (scene.machine if scene is not None else None) \
            or default_machine()
        self.speed_factor = float(speed_factor)
        self.probing = probing
        self._clock = clock
        self.home_pivot_mm = np.asarray(self.machine.home_mm if home_mm is None else home_mm,
                                        dtype=np.float64).reshape(3)
        probe0 = scene.probe if scene is not None else ProbeSpec()
        named = dict(tools) if tools else {"Probe1": probe0}
        first = next(iter(named.values()))
        self.tools: dict[str, ToolState] = {
            "NoTool": ToolState("NoTool", None, _new_params(measuring=False)),
            "RefTool": ToolState("RefTool", first),
            "BaseTool": ToolState("BaseTool", None),
            "UnDefTool": ToolState("UnDefTool", None)}
        for name, spec in named.items():
            if name in _RESERVED_TOOLS:
                raise ValueError(f"tool name {name!r} is reserved")
            self.tools[name] = ToolState(name, spec.with_head_angles((0.0, 0.0)))
        start_tool = next(iter(named)) if tool is None else tool
        if start_tool not in self.tools or start_tool == "UnDefTool":
            raise ValueError(f"unknown tool {start_tool!r} (known: {', '.join(self.tools)})")
        self.tool = self.tools[start_tool]
        self.found_tool = self.tool
        self.angles_deg = np.zeros(3)  # A, B, C
        self.homed = False
        self.user_enabled = False
        self.csy = "MachineCsy"
        self.csy_params: dict[str, tuple[float, ...]] = {c: (0.0,) * 6 for c in _CSY_ALL}
        self.locked: frozenset[str] = frozenset()
        self.ptmeas_format: tuple[str, ...] = ("X", "Y", "Z")
        self.scan_format: tuple[str, ...] = ("X", "Y", "Z", "Q")
        self._motion: Motion | None = None
        self._motion_t0 = 0.0
        #: Bumped by every virtual move: a change of what the position means
        #: (coordinate system, tool), not by motion.
        self.version = 0
        #: What the last collision hit, for messages: (object, probe part) or None.
        self.last_collision: tuple[str, str] | None = None
        self._engine: Any = None
        use_collisions = (scene is not None) if collisions is None else collisions
        if use_collisions and scene is not None:
            from cmmvision.collision.engine import Engine
            from cmmvision.collision.world import World

            world = World.from_scene(scene)
            # the machine itself: physical contact only (a tiny clearance band
            # so that the engine looks at touching pairs at all)
            world.safety = Safety(clearance_mm=1e-3, stop_mm=0.0)
            self._engine = Engine(world, self._geometry())
        self._tip_mm = self.home_pivot_mm - self._length() * self._u()

    def warm_up(self) -> None:
        """Build the collision engine's models now (the first query would otherwise)."""
        if self._engine is not None:
            tip, ang = self.state()
            self._engine.clearance(tip, (float(ang[0]), float(ang[1])))
            self._engine.check_move(tip, tip + np.array([0.0, 0.0, 1.0]),
                                    (float(ang[0]), float(ang[1])), clearance=False)

    # ------------------------------------------------------------ geometry
    def _geometry(self, tool: ToolState | None = None) -> ProbeSpec:
        t = tool or self.tool
        return t.probe if t.probe is not None else _STUB

    def _length(self, tool: ToolState | None = None) -> float:
        t = tool or self.tool
        return t.probe.total_length_mm if t.probe is not None else 0.0

    def _u(self, angles: np.ndarray | None = None) -> np.ndarray:
        ang = self.angles_deg if angles is None else angles
        return head_direction(ang[:2])

    def _ab(self) -> tuple[float, float]:
        return float(self.angles_deg[0]), float(self.angles_deg[1])

    @property
    def tip_radius_mm(self) -> float:
        return self.tool.probe.tip_radius_mm if self.tool.probe is not None else 0.0

    # --------------------------------------------------------------- time
    def now_s(self) -> float:
        """Simulated time, s."""
        return self._clock() * self.speed_factor

    @property
    def moving(self) -> bool:
        """Whether a motion is in progress."""
        return self._motion is not None

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Current tip centre (3,) in machine csy, mm, and head angles (A, B, C), deg."""
        m = self._motion
        if m is None:
            return self._tip_mm.copy(), self.angles_deg.copy()
        return m.state_at(self.now_s() - self._motion_t0)

    def tip_machine_mm(self) -> np.ndarray:
        """Current tip centre in machine coordinates, shape (3,), mm."""
        return self.state()[0]

    def pivot_mm(self) -> np.ndarray:
        """Current head pivot in machine coordinates, shape (3,), mm."""
        tip, ang = self.state()
        return tip + self._length() * head_direction(ang[:2])

    async def run(self, motion: Motion) -> None:
        """Execute ``motion`` in (scaled) real time; cancelling stops the machine at once."""
        self._motion = motion
        self._motion_t0 = self.now_s()
        try:
            while True:
                left = motion.stop_s - (self.now_s() - self._motion_t0)
                if left <= 0:
                    break
                await asyncio.sleep(left / self.speed_factor)
            self._tip_mm, self.angles_deg = motion.state_at(motion.stop_s)
        except asyncio.CancelledError:
            self._tip_mm, self.angles_deg = self.state()
            raise
        finally:
            self._motion = None
            if self._engine is not None:
                self._engine.set_probe(self._geometry().with_head_angles(self._ab()))

    async def jog(self, target_mm: Sequence[float]) -> tuple[str, str] | None:
        """The operator jogs the machine (after ``EnableUser()``): a straight move of the
        tip to ``target_mm`` (machine csy) at GoToPar speed, unseen by the client except
        through ``OnMoveReportE`` reports.

        Returns
        -------
        (object, probe part) or None
            What the jog crashed into (the machine stopped just before it), if anything.

        Raises
        ------
        RuntimeError
            If the user is not enabled or the machine is moving.
        """
        if not self.user_enabled or self.moving:
            raise RuntimeError("jogging needs EnableUser() and a machine at rest")
        speed, accel = self._gotopar()
        try:
            await self.move_linear(np.asarray(target_mm, dtype=np.float64).reshape(3),
                                   Command("00001", "Jog"), speed=speed, accel=accel)
        except CommandError:
            return self.last_collision
        return None

    def abort(self) -> None:
        """Stop at once (the running :meth:`run` is cancelled by the server)."""
        if self._motion is not None:
            self._tip_mm, self.angles_deg = self.state()

    # --------------------------------------------------------- coordinates
    def csy2machine(self, csy: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(R, origin)`` with ``machine = R @ (p - origin)`` for the (active) csy."""
        c = csy or self.csy
        if c == "MachineCsy":
            return np.eye(3), np.zeros(3)
        x0, y0, z0, theta, psi, phi = self.csy_params[c]
        return _rot(theta, psi, phi), np.array([x0, y0, z0])

    def to_machine(self, p: np.ndarray) -> np.ndarray:
        rot, origin = self.csy2machine()
        return rot @ (np.asarray(p, dtype=np.float64) - origin)

    def from_machine(self, p: np.ndarray) -> np.ndarray:
        rot, origin = self.csy2machine()
        return rot.T @ np.asarray(p, dtype=np.float64) + origin

    def dir_to_machine(self, v: np.ndarray) -> np.ndarray:
        return self.csy2machine()[0] @ np.asarray(v, dtype=np.float64)

    def dir_from_machine(self, v: np.ndarray) -> np.ndarray:
        return self.csy2machine()[0].T @ np.asarray(v, dtype=np.float64)

    # ------------------------------------------------------------ reports
    def values(self, names: Iterable[str], tip_mm: np.ndarray | None = None,
               angles_deg: np.ndarray | None = None) -> tuple[Name, ...]:
        """``X(..), Y(..)`` ... items for Get-like reports, in the active csy."""
        if tip_mm is None or angles_deg is None:
            tip_mm, angles_deg = self.state()
        p = self.from_machine(tip_mm)
        vals = {"X": p[0], "Y": p[1], "Z": p[2], "R": 0.0, "Tool.A": angles_deg[0],
                "Tool.B": angles_deg[1], "Tool.C": angles_deg[2]}
        return tuple(prop(n, float(vals[n])) for n in names)

    # ---------------------------------------------------------- sessions
    def start_session(self) -> None:
        """StartSession: report formats back to their defaults [S 6.3.1.1]."""
        self.ptmeas_format = ("X", "Y", "Z")
        self.scan_format = ("X", "Y", "Z", "Q")
        self.user_enabled = False
        self.locked = frozenset()

    def end_session(self) -> None:
        """EndSession: tool and csy are kept for the next session."""

    # ------------------------------------------------------------ dispatch
    async def execute(self, cmd: Command, reply: Reply) -> None:
        """Execute one command of the normal queue (or GetPropE).

        Raises
        ------
        CommandError
            The I++ error of a failed command (the server sends ``!`` and ``%``).
        """
        handler = _HANDLERS.get(cmd.name)
        if handler is None:
            raise _err(501, cmd)
        result = handler(self, cmd, reply)
        if asyncio.iscoroutine(result):
            await result

    # -------------------------------------------------------- simple ones
    def _get_machine_class(self, cmd: Command, reply: Reply) -> None:
        reply.data(prop("GetMachineClass", enum(self.machine_class)))

    def _get_dme_version(self, cmd: Command, reply: Reply) -> None:
        reply.data(prop("DMEVersion", self.dme_version))

    def _get_error_info(self, cmd: Command, reply: Reply) -> None:
        from cmmvision.ippdme.errors import ERRORS

        code = int(_num(cmd.args[0])) if cmd.args else -1
        entry = ERRORS.get(code)
        if entry is None:  # as NIST's server: a warning, no text
            reply.warning(_err(504, cmd).error)
            return
        reply.data(String(entry[1]))

    def _is_homed(self, cmd: Command, reply: Reply) -> None:
        reply.data(prop("IsHomed", 1 if self.homed else 0))

    def _is_user_enabled(self, cmd: Command, reply: Reply) -> None:
        reply.data(prop("IsUserEnabled", 1 if self.user_enabled else 0))

    def _enable_user(self, cmd: Command, reply: Reply) -> None:
        self.user_enabled = True

    def _disable_user(self, cmd: Command, reply: Reply) -> None:
        self.user_enabled = False

    def xtd_status(self) -> tuple[Name, ...]:
        """The ``#`` items of GetXtdErrStatus, one per line."""
        return (prop("IsUserEnabled", 1 if self.user_enabled else 0),
                prop("IsHomed", 1 if self.homed else 0))

    def _lock_axis(self, cmd: Command, reply: Reply) -> None:
        """LockAxis: the named axes stay where they are in later moves [S 13.4]."""
        names = []
        for a in cmd.args:
            if not isinstance(a, Name) or a.args or a.path not in ("X", "Y", "Z", "R", "C",
                                                                   "Phi"):
                raise _err(509, cmd)
            names.append(a.path)
        self.locked = frozenset(names)

    def _no_motion(self, cmd: Command, reply: Reply) -> None:
        """Scan hints only tune scanning speed: nothing to simulate."""

    def _requalify(self, cmd: Command, reply: Reply) -> None:
        """ReQualify: a simulated tool is always qualified (no reference sphere is probed)."""
        self._need_homed(cmd)
        if not self.tool.can_measure:
            raise _err(1503, cmd)

    def _get(self, cmd: Command, reply: Reply) -> None:
        names = []
        for a in cmd.args:
            if not isinstance(a, Name) or a.path not in GET_ITEMS or a.args:
                raise _err(509, cmd)
            names.append(a.path)
        if not names:
            raise _err(502, cmd)
        reply.data(*self.values(names))

    def _on_ptmeas_report(self, cmd: Command, reply: Reply) -> None:
        names = self._report_items(cmd, _PTMEAS_ITEMS)
        self.ptmeas_format = names

    def _on_scan_report(self, cmd: Command, reply: Reply) -> None:
        self.scan_format = self._report_items(cmd, _PTMEAS_ITEMS)

    def _report_items(self, cmd: Command, allowed: frozenset[str]) -> tuple[str, ...]:
        names: list[str] = []
        for a in cmd.args:
            if not isinstance(a, Name) or a.path not in allowed or a.args:
                raise _err(510, cmd)
            names.append(a.path)
        if not names:
            raise _err(510, cmd)
        return tuple(names)

    # ------------------------------------------------------------ csy
    def _set_coord_system(self, cmd: Command, reply: Reply) -> None:
        a = cmd.args[0] if cmd.args else None
        if not isinstance(a, Name) or a.args is not None or a.path not in _CSYS:
            raise _err(509, cmd)
        self.csy = a.path
        self.version += 1

    def _get_coord_system(self, cmd: Command, reply: Reply) -> None:
        reply.data(prop("CoordSystem", enum(self.csy)))

    def _set_csy_transformation(self, cmd: Command, reply: Reply) -> None:
        a = cmd.args
        if len(a) != 7 or not isinstance(a[0], Name) or a[0].path not in _CSY_ALL \
                or a[0].path == "MachineCsy":
            raise _err(509, cmd)
        try:
            x0, y0, z0, theta, psi, phi = (_num(v) for v in a[1:])
        except ValueError:
            raise _err(509, cmd) from None
        if not 0.0 <= theta <= 180.0:
            raise _err(1007, cmd)
        self.csy_params[a[0].path] = (x0, y0, z0, theta, psi % 360.0, phi % 360.0)
        self.version += 1

    def _get_csy_transformation(self, cmd: Command, reply: Reply) -> None:
        a = cmd.args[0] if cmd.args else None
        if not isinstance(a, Name) or a.path not in _CSY_ALL:
            raise _err(509, cmd)
        vals = self.csy_params.get(a.path, (0.0,) * 6)
        reply.data(prop("GetCsyTransformation", *vals))

    # ----------------------------------------------------------- tools
    def _tool_arg(self, cmd: Command) -> ToolState:
        a = cmd.args[0] if cmd.args else None
        if not isinstance(a, String):
            raise _err(509, cmd)
        tool = self.tools.get(a.value)
        if tool is None or a.value == "UnDefTool":
            raise _err(1502, cmd)
        return tool

    def _enum_tools(self, cmd: Command, reply: Reply) -> None:
        for name in self.tools:
            if name not in ("BaseTool", "UnDefTool"):
                reply.data(String(name))

    def _find_tool(self, cmd: Command, reply: Reply) -> None:
        self.found_tool = self._tool_arg(cmd)

    def _set_tool(self, cmd: Command, reply: Reply) -> None:
        self._mount(self._tool_arg(cmd))

    def _get_change_tool_action(self, cmd: Command, reply: Reply) -> None:
        self._tool_arg(cmd)
        p = self.values(("X", "Y", "Z"))
        reply.data(prop("ChangeToolAction", enum("Switch"), *p))

    def _change_tool(self, cmd: Command, reply: Reply) -> None:
        # a "Switch" change: no motion; the tip moves to the new tool's point
        self._mount(self._tool_arg(cmd))

    def _mount(self, tool: ToolState) -> None:
        if self.moving:
            raise _err(508, "ChangeTool")
        pivot = self.pivot_mm()
        tool.reset()
        self.tool = tool
        self._tip_mm = pivot - self._length() * self._u()
        if self._engine is not None:
            self._engine.set_probe(self._geometry().with_head_angles(self._ab()))
        self.version += 1
        hit = self.in_contact()
        if hit is not None:  # the new stylus is in the part: mounted, and a crash
            self._collided(hit, Command("00001", "ChangeTool"))

    # ------------------------------------------------------- properties
    def _prop_target(self, path: str, cmd: Command) -> tuple[ToolState, list[str]]:
        parts = path.split(".")
        if parts[0] == "Tool":
            return self.tool, parts[1:]
        if parts[0] == "FoundTool":
            return self.found_tool, parts[1:]
        raise _err(510, cmd)

    def prop_value(self, path: str, cmd: Command) -> Name:
        """The answer item of one ``GetProp`` path (``Tool.GoToPar.Speed``)."""
        tool, rest = self._prop_target(path, cmd)
        if rest == ["Name"]:
            return prop(path, tool.name)
        if rest == ["Id"]:
            return prop(path, f"{tool.name}Id")
        if rest == ["AvrRadius"]:
            return prop(path, tool.probe.tip_radius_mm if tool.probe else 0.0)
        if rest == ["Alignment"]:
            return prop(path, *(float(x) for x in self.dir_from_machine(self._u())))
        if rest == ["CollisionVolume"]:
            return Name(path, self._collision_volume(tool))
        if rest == ["AlignmentVolume"]:
            length = self._length(tool)
            c = self.dir_from_machine(self._u() * length)
            return Name(path, (enum("SPH"), *(Number(float(x)) for x in c),
                               Number(length + (tool.probe.tip_radius_mm if tool.probe else 0))))
        if len(rest) in (2, 3) and rest[0] in tool.params and rest[1] in tool.params[rest[0]]:
            suffix = rest[2] if len(rest) == 3 else "Act"
            if suffix not in ("Act", "Def", "Min", "Max"):
                raise _err(510, cmd)
            return prop(path, tool.params[rest[0]][rest[1]].get(suffix))
        raise _err(510, cmd)

    def _collision_volume(self, tool: ToolState) -> tuple[Arg, ...]:
        """One OBB around the probe (stylus, tip and body), relative to the tool point."""
        geo = self._geometry(tool)
        u = self._u()
        half_len = 0.5 * (geo.total_length_mm + geo.tip_radius_mm)
        centre = u * (0.5 * (geo.total_length_mm - geo.tip_radius_mm))
        radius = max(geo.tip_radius_mm, 0.5 * geo.body_diameter_mm,
                     0.5 * geo.stylus_diameter_mm)
        z = u
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        axes = [self.dir_from_machine(v) for v in (x, y, z)]
        nums = [*self.dir_from_machine(centre), radius, radius, half_len,
                *axes[0], *axes[1], *axes[2]]
        return (enum("OBB"), *(Number(float(v)) for v in nums))

    def _get_prop(self, cmd: Command, reply: Reply) -> None:
        items = []
        for a in cmd.args:
            if not isinstance(a, Name) or a.args:
                raise _err(510, cmd)
            items.append(self.prop_value(a.path, cmd))
        if not items:
            raise _err(502, cmd)
        reply.data(*items)

    def _set_prop(self, cmd: Command, reply: Reply) -> None:
        for a in cmd.args:
            if not isinstance(a, Name) or not a.args or len(a.args) != 1:
                raise _err(510, cmd)
            tool, rest = self._prop_target(a.path, cmd)
            if rest[-1:] == ["Act"]:
                rest = rest[:-1]
            if len(rest) != 2 or rest[0] not in tool.params or rest[1] not in tool.params[
                    rest[0]]:
                raise _err(510, cmd)
            try:
                value = _num(a.args[0])
            except ValueError:
                raise _err(509, cmd) from None
            p = tool.params[rest[0]][rest[1]]
            clamped = min(max(value, p.min), p.max)
            p.act = clamped
            if clamped != value:
                reply.warning(_err(504, cmd).error)

    def _enum_prop(self, cmd: Command, reply: Reply) -> None:
        self._enum(cmd, reply, deep=False)

    def _enum_all_prop(self, cmd: Command, reply: Reply) -> None:
        self._enum(cmd, reply, deep=True)

    def _enum(self, cmd: Command, reply: Reply, *, deep: bool) -> None:
        a = cmd.args[0] if cmd.args else None
        if not isinstance(a, Name):
            raise _err(510, cmd)
        tool, rest = self._prop_target(a.path, cmd)
        lines: list[tuple[str, str]] = []

        def block(name: str, prefix: str, deep_keys: bool) -> None:
            for key in tool.params[name]:
                lines.append((prefix + key, "Number"))
                lines.append((prefix + key, "Property"))
                if deep_keys:
                    for suffix in ("Act", "Def", "Max", "Min"):
                        lines.append((f"{prefix}{key}.{suffix}", "Number"))

        if not rest:
            for name in tool.params:
                lines.append((name, "Property"))
                if deep:
                    block(name, "", True)
        elif len(rest) == 1 and rest[0] in tool.params:
            block(rest[0], "", deep)
        elif len(rest) == 2 and rest[0] in tool.params and rest[1] in tool.params[rest[0]]:
            for suffix in ("Act", "Def", "Max", "Min"):
                lines.append((suffix, "Number"))
        elif len(rest) == 3 and rest[0] in tool.params and rest[1] in tool.params[rest[0]] \
                and rest[2] in ("Act", "Def", "Max", "Min"):
            pass  # a number: nothing below it
        else:
            raise _err(510, cmd)
        for name, kind in lines:
            reply.data(String(name), String(kind))

    # --------------------------------------------------------- motion
    def _need_homed(self, cmd: Command) -> None:
        if not self.homed:
            raise _err(508, cmd, text=None)
        if self.moving:
            raise _err(508, cmd)

    def _check_travel(self, tip_mm: np.ndarray, angles: np.ndarray, cmd: Command,
                      code: int = 1008) -> None:
        pivot = tip_mm + self._length() * head_direction(angles[:2])
        if not self.machine.within_travel(pivot):
            raise _err(code, cmd)

    def _check_angles(self, angles: np.ndarray, cmd: Command) -> None:
        a, b = angles[0], angles[1]
        if not (_A_RANGE_DEG[0] - 1e-9 <= a <= _A_RANGE_DEG[1] + 1e-9
                and _B_RANGE_DEG[0] - 1e-9 <= b <= _B_RANGE_DEG[1] + 1e-9):
            raise _err(2505, cmd)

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
        if check.status != "collision" or check.contact is None:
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
        length = self._length()
        for k in range(1, steps + 1):
            f = k / steps
            ang = a0 + f * (a1 - a0)
            tip = pivot_mm - length * head_direction(ang[:2])
            hit = self.in_contact(tip, ang)
            if hit is not None:
                return (k - 1) / steps, hit
        return 1.0, None

    async def move_linear(self, target_mm: np.ndarray, cmd: Command, *, speed: float,
                          accel: float,
                          skip: Callable[[str, str], bool] | None = None) -> None:
        """Move the tip straight to ``target_mm`` (machine csy); 2504 on a collision."""
        start, ang = self.state()
        frac, hit = self.check_linear(start, target_mm, ang, skip)
        if hit is not None and frac == 0.0 and self._backs_out(start, target_mm, ang, skip):
            frac, hit = 1.0, None
        if hit is not None:
            # stop at the first contact, just short of it (the engine's fraction is
            # within 1 um above the contact), so that the machine can back away
            length = float(np.linalg.norm(target_mm - start))
            frac = max(0.0, frac - _CRASH_STOP_MM / length) if length > 0 else 0.0
        await self.run(Motion.linear(start, target_mm, ang, speed, accel, frac))
        if hit is not None:
            self._collided(hit, cmd)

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

    def _collided(self, hit: tuple[str, str], cmd: Command) -> None:
        self.last_collision = hit
        raise _err(2504, cmd)

    async def rotate_to(self, angles: np.ndarray, cmd: Command) -> None:
        """Turn the head to ``angles`` (A, B, C) about the fixed pivot; 2504 on a collision."""
        tip, a0 = self.state()
        if np.allclose(a0, angles):
            return
        pivot = tip + self._length() * head_direction(a0[:2])
        frac, hit = self.check_rotation(pivot, a0, angles)
        await self.run(Motion.rotation(pivot, self._length(), a0, angles, _ROTATE_S, frac))
        if hit is not None:
            self._collided(hit, cmd)

    def _gotopar(self) -> tuple[float, float]:
        p = self.tool.params["GoToPar"]
        return p["Speed"].act, p["Accel"].act

    async def _home(self, cmd: Command, reply: Reply) -> None:
        if self.moving:
            raise _err(508, cmd)
        self.user_enabled = False
        speed, accel = self._gotopar()
        tip, ang = self.state()
        home_tip = self.home_pivot_mm - self._length() * head_direction(ang[:2])
        up = np.array([tip[0], tip[1], max(tip[2], home_tip[2])])
        self.homed = False
        await self.move_linear(up, cmd, speed=speed, accel=accel)
        await self.move_linear(home_tip, cmd, speed=speed, accel=accel)
        self.homed = True

    async def _goto(self, cmd: Command, reply: Reply) -> None:
        self._need_homed(cmd)
        self.user_enabled = False
        tip, ang = self.state()
        new_ang = ang.copy()
        named: dict[int, float] = {}
        seen: set[str] = set()
        for a in cmd.args:
            if not isinstance(a, Name) or a.path in seen:
                raise _err(509, cmd)
            seen.add(a.path)
            try:
                v = a.value()
            except ValueError:
                raise _err(509, cmd) from None
            if a.path in ("X", "Y", "Z"):
                if a.path not in self.locked:  # locked axes silently stay [S 13.4]
                    named["XYZ".index(a.path)] = v
            elif a.path in ("Tool.A", "Tool.B", "Tool.C"):
                new_ang["ABC".index(a.path[-1])] = v
            elif a.path == "R":
                if v != 0.0:
                    raise _err(1002, cmd, severity=3)
            else:
                raise _err(509, cmd)
        if not seen:
            raise _err(502, cmd)
        self._check_angles(new_ang, cmd)
        # the head turns first about the fixed pivot (the axes do not move, so the
        # tool point swings round); then the straight move to the named axes, the
        # others keeping their values after the rotation
        pivot = tip + self._length() * head_direction(ang[:2])
        turned = pivot - self._length() * head_direction(new_ang[:2])
        target = self.from_machine(turned)
        for k, v in named.items():
            target[k] = v
        target_m = self.to_machine(target)
        if not np.allclose(new_ang, ang):
            self._check_travel(turned, new_ang, cmd)
        self._check_travel(target_m, new_ang, cmd)
        await self.rotate_to(new_ang, cmd)
        speed, accel = self._gotopar()
        await self.move_linear(target_m, cmd, speed=speed, accel=accel)

    async def _align_tool(self, cmd: Command, reply: Reply) -> None:
        self._need_homed(cmd)
        self.user_enabled = False
        try:
            nums = [_num(a) for a in cmd.args]
        except ValueError:
            raise _err(509, cmd) from None
        if len(nums) not in (4, 8):
            raise _err(502, cmd)
        v1 = _unit(np.array(nums[:3]))
        v2 = _unit(np.array(nums[3:6])) if len(nums) == 8 else None
        if v1 is None or (len(nums) == 8 and v2 is None):
            raise _err(1010, cmd)
        for vec in (nums[:3], nums[3:6] if len(nums) == 8 else None):
            if vec is not None and abs(math.sqrt(sum(x * x for x in vec)) - 1.0) > 1e-6:
                raise _err(502, cmd)  # NIST: the vectors must be unit vectors
        alpha = nums[3] if len(nums) == 4 else nums[6]
        u = self.dir_to_machine(v1)
        a_deg = math.degrees(math.acos(max(-1.0, min(1.0, u[2]))))
        b_deg = math.degrees(math.atan2(u[0], -u[1])) if a_deg > 1e-9 else self.angles_deg[1]
        a_deg = min(max(round(a_deg / _INDEX_STEP_DEG) * _INDEX_STEP_DEG, _A_RANGE_DEG[0]),
                    _A_RANGE_DEG[1])
        b_deg = round(b_deg / _INDEX_STEP_DEG) * _INDEX_STEP_DEG
        if b_deg > 180.0:
            b_deg -= 360.0
        reached = head_direction((a_deg, b_deg))
        off = math.degrees(math.acos(max(-1.0, min(1.0, float(reached @ u)))))
        if alpha > 0 and off > alpha:
            raise _err(1502, cmd)
        new_ang = np.array([a_deg, b_deg, self.angles_deg[2]])
        tip, ang = self.state()
        pivot = tip + self._length() * head_direction(ang[:2])
        self._check_travel(pivot - self._length() * reached, new_ang, cmd)
        await self.rotate_to(new_ang, cmd)
        out = [float(x) for x in self.dir_from_machine(reached)]
        if v2 is not None:
            out += [float(x) for x in v2]
        reply.data(Name("", tuple(Number(x) for x in out)))

    async def _pt_meas(self, cmd: Command, reply: Reply) -> None:
        self._need_homed(cmd)
        self.user_enabled = False
        if not self.tool.can_measure:
            raise _err(1503, cmd)
        tip, ang = self.state()
        start_p = self.from_machine(tip)
        nominal = start_p.copy()
        ijk: np.ndarray | None = None
        given = False
        for a in cmd.args:
            if not isinstance(a, Name) or a.args is None:
                raise _err(509, cmd)
            if a.path == "IJK":
                try:
                    ijk = np.array(a.numbers(), dtype=np.float64)
                except ValueError:
                    raise _err(509, cmd) from None
                if ijk.shape != (3,):
                    raise _err(502, cmd)
            elif a.path in ("X", "Y", "Z"):
                nominal["XYZ".index(a.path)] = a.value()
                given = True
            else:
                raise _err(509, cmd)
        if not given:
            raise _err(502, cmd)
        n_p = _unit(ijk) if ijk is not None else _unit(start_p - nominal)
        if n_p is None:
            raise _err(1010, cmd)
        par = self.tool.params["PtMeasPar"]
        approach, search, retract = (par["Approach"].act, par["Search"].act,
                                     par["Retract"].act)
        r = self.tip_radius_mm
        p_m = self.to_machine(nominal)
        n = self.dir_to_machine(n_p)
        a_pt = p_m + (approach + r) * n
        s_pt = p_m - search * n
        self._check_travel(a_pt, ang, cmd)
        speed, accel = self._gotopar()
        await self.move_linear(a_pt, cmd, speed=speed, accel=accel)
        # search: the tip alone decides the contact; any other part touching is a crash
        if self.probing == "nominal":
            # no geometry: the tip touches at the nominal point, centre P + r n
            total = approach + r + search
            contact_frac: float | None = approach / total if total > 0 else 0.0
            surf_normal = n
        else:
            contact_frac, surf_normal = self._search(a_pt, s_pt, ang)
        end = s_pt if contact_frac is None else a_pt + contact_frac * (s_pt - a_pt)
        limit_frac = self._travel_fraction(a_pt, end, ang)
        if limit_frac < 1.0:
            stop = a_pt + limit_frac * (end - a_pt)
            await self._search_move(stop, cmd, par)
            raise _err(2500, cmd)
        if contact_frac is None:
            await self._search_move(s_pt, cmd, par)
            raise _err(1006, cmd)
        seg = float(np.linalg.norm(s_pt - a_pt))
        back = min(_BACKOFF_MM / seg, contact_frac) if seg > 0 else 0.0
        rest = a_pt + (contact_frac - back) * (s_pt - a_pt)
        await self._search_move(rest, cmd, par)
        contact = end
        reply.data(*self._ptmeas_items(contact, ang, surf_normal))
        if retract >= 0:
            target = rest + retract * n
        else:
            target = a_pt
        await self.move_linear(target, cmd, speed=speed, accel=accel)

    async def _scan_on_line(self, cmd: Command, reply: Reply) -> None:
        """ScanOnLine(Sx, Sy, Sz, Ex, Ey, Ez, i, j, k, StepW) [S 11.2.4], simulated.

        An implicit PtMeas at S along IJK (retract 0), then the tip follows the
        surface in the plane of S->E and IJK: at every StepW along S->E (and at
        E) the surface is found along IJK within the PtMeasPar approach and
        search distances, and the tip slides there (the other parts and the
        machine checked for collisions on the way); then the PtMeasPar retract.
        Points are reported as bare numbers in the OnScanReport format, all on
        one line.  Losing the surface is 1006.  ScanPar is not modelled:
        PtMeasPar speed and distances are used.
        """
        try:
            nums = [_num(a) for a in cmd.args]
        except ValueError:
            raise _err(509, cmd) from None
        if len(nums) != 10:
            raise _err(502, cmd)
        s_p, e_p, ijk = np.array(nums[0:3]), np.array(nums[3:6]), np.array(nums[6:9])
        step = nums[9]
        n_p = _unit(ijk)
        if n_p is None:
            raise _err(1010, cmd)
        along = e_p - s_p
        length = float(np.linalg.norm(along))
        if not step > 0 or length / step > _SCAN_MAX_POINTS:
            raise _err(509, cmd)
        stations = [s_p + min(k * step, length) / length * along if length > 0 else s_p
                    for k in range(int(math.floor(length / step + 1e-9)) + 1)]
        if length > 0 and np.linalg.norm(stations[-1] - e_p) > 1e-9:
            stations.append(e_p)
        await self._scan(cmd, reply, stations, [n_p] * len(stations))

    async def _scan_on_circle(self, cmd: Command, reply: Reply) -> None:
        """ScanOnCircle(Cx, Cy, Cz, Sx, Sy, Sz, i, j, k, delta, sfa, StepW) [S 11.2.2].

        The arc starts at S and turns ``delta`` degrees about the axis through C
        along IJK (right-handed); stations every StepW of arc length (and at
        the end).  The simulator's reading of ``sfa``: the surface normal at a
        station is the radial direction turned by ``sfa`` toward the axis,
        ``n = cos(sfa) e_r + sin(sfa) IJK``: 0 an outer cylinder (probed from
        outside), 180 an inner one (a bore), 90 / 270 a plane facing +IJK / -IJK.
        Then as ScanOnLine: an implicit PtMeas at S, the surface found along n
        at every station, 1006 when it is lost.
        """
        try:
            nums = [_num(a) for a in cmd.args]
        except ValueError:
            raise _err(509, cmd) from None
        if len(nums) != 12:
            raise _err(502, cmd)
        c_p, s_p, ijk = np.array(nums[0:3]), np.array(nums[3:6]), np.array(nums[6:9])
        delta, sfa, step = nums[9], nums[10], nums[11]
        axis = _unit(ijk)
        if axis is None:
            raise _err(1010, cmd)
        radial = (s_p - c_p) - ((s_p - c_p) @ axis) * axis
        radius = float(np.linalg.norm(radial))
        if radius < 1e-9 or not step > 0:
            raise _err(509, cmd)
        arc = radius * math.radians(abs(delta))
        if arc / step > _SCAN_MAX_POINTS:
            raise _err(509, cmd)
        angles = [math.copysign(min(k * step, arc) / radius, delta)
                  for k in range(int(math.floor(arc / step + 1e-9)) + 1)]
        if arc > 0 and abs(abs(angles[-1]) - math.radians(abs(delta))) > 1e-12:
            angles.append(math.radians(delta))
        foot = s_p - radial
        stations, normals = [], []
        c_sfa, s_sfa = math.cos(math.radians(sfa)), math.sin(math.radians(sfa))
        for t in angles:
            rot = Rotation.from_rotvec(t * axis).as_matrix()
            e_r = rot @ radial / radius
            stations.append(foot + radius * e_r)
            normals.append(c_sfa * e_r + s_sfa * axis)
        await self._scan(cmd, reply, stations, normals)

    async def _scan(self, cmd: Command, reply: Reply, stations: list[np.ndarray],
                    normals_p: list[np.ndarray]) -> None:
        """Scan through ``stations`` (active csy) with surface normals ``normals_p``."""
        self._need_homed(cmd)
        self.user_enabled = False
        if not self.tool.can_measure:
            raise _err(1503, cmd)
        tip, ang = self.state()
        par = self.tool.params["PtMeasPar"]
        approach, retract = par["Approach"].act, par["Retract"].act
        r = self.tip_radius_mm
        speed, accel = self._gotopar()
        n0 = self.dir_to_machine(normals_p[0])
        a_pt = self.to_machine(stations[0]) + (approach + r) * n0
        self._check_travel(a_pt, ang, cmd)
        await self.move_linear(a_pt, cmd, speed=speed, accel=accel)
        points: list[tuple[np.ndarray, np.ndarray]] = []
        for q_p, nq_p in zip(stations, normals_p):
            q, n = self.to_machine(q_p), self.dir_to_machine(nq_p)
            centre, normal = self._surface_along(q, n, ang, par)
            if centre is None:  # the surface is lost
                raise _err(1006, cmd)
            self._check_travel(centre, ang, cmd, code=2500)
            await self._search_move(centre + _BACKOFF_MM * n, cmd, par)
            points.append((centre, normal))
        numbers: list[Arg] = []
        for centre, normal in points:
            for item in self._ptmeas_items(centre, ang, normal, self.scan_format):
                numbers.extend(a for a in (item.args or ()) if isinstance(a, Number))
        reply.data(*numbers)
        n_last = self.dir_to_machine(normals_p[-1])
        last = points[-1][0] + _BACKOFF_MM * n_last
        target = last + retract * n_last if retract >= 0 else \
            points[-1][0] + (approach + r) * n_last
        await self.move_linear(target, cmd, speed=speed, accel=accel)

    def _surface_along(self, q: np.ndarray, n: np.ndarray, ang: np.ndarray,
                       par: dict[str, Param]) -> tuple[np.ndarray | None, np.ndarray]:
        """Tip centre touching the surface on the line through ``q`` along ``n`` (within the
        PtMeasPar approach and search distances), and the surface normal there."""
        r = self.tip_radius_mm
        if self.probing == "nominal":
            return q + r * n, n
        a_pt = q + (par["Approach"].act + r) * n
        s_pt = q - par["Search"].act * n
        frac, normal = self._search(a_pt, s_pt, ang)
        if frac is None:
            return None, n
        return a_pt + frac * (s_pt - a_pt), normal

    async def _search_move(self, target: np.ndarray, cmd: Command,
                           par: dict[str, Param]) -> None:
        await self.move_linear(target, cmd, speed=par["Speed"].act, accel=par["Accel"].act,
                               skip=lambda obj, part: part == "tip")

    def _search(self, a_pt: np.ndarray, s_pt: np.ndarray, ang: np.ndarray
                ) -> tuple[float | None, np.ndarray]:
        """First-contact fraction of the tip alone along the search, and the surface normal."""
        n_default = _unit(a_pt - s_pt)
        assert n_default is not None
        if self._engine is None:
            return None, n_default
        f0, hit, point = self._first_contact(a_pt, s_pt, ang,
                                             lambda obj, part: part != "tip")
        if hit is None:
            return None, n_default
        f, normal = self._refine_contact(a_pt, s_pt, f0, ang)
        if normal is None and point is not None:
            normal = _unit(a_pt + f * (s_pt - a_pt) - point)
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
                normal = _unit(centre - point)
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
        off = self._length() * head_direction(ang[:2])
        pa, pb = a + off, b + off
        lo, hi = self.machine.travel_mm[:, 0], self.machine.travel_mm[:, 1]
        t = 1.0
        d = pb - pa
        for k in range(3):
            if d[k] > 0 and pb[k] > hi[k]:
                t = min(t, (hi[k] - pa[k]) / d[k])
            elif d[k] < 0 and pb[k] < lo[k]:
                t = min(t, (lo[k] - pa[k]) / d[k])
        return max(0.0, t)

    def _ptmeas_items(self, centre_mm: np.ndarray, ang: np.ndarray,
                      normal_m: np.ndarray, names: Sequence[str] | None = None
                      ) -> tuple[Name, ...]:
        out: list[Name] = []
        base = {n.path: n for n in self.values(GET_ITEMS, centre_mm, ang)}
        for name in self.ptmeas_format if names is None else names:
            if name == "IJK":
                out.append(prop("IJK", *(float(x) for x in self.dir_from_machine(normal_m))))
            elif name == "ER":
                out.append(prop("ER", self.tip_radius_mm))
            elif name == "Q":
                out.append(prop("Q", 0))
            else:
                out.append(base[name])
        return tuple(out)


_HANDLERS: Final[dict[str, Callable[..., Any]]] = {
    "GetMachineClass": VirtualCMM._get_machine_class,
    "GetDMEVersion": VirtualCMM._get_dme_version,
    "GetErrorInfo": VirtualCMM._get_error_info,
    "IsHomed": VirtualCMM._is_homed,
    "IsUserEnabled": VirtualCMM._is_user_enabled,
    "EnableUser": VirtualCMM._enable_user,
    "LockAxis": VirtualCMM._lock_axis,
    "ScanOnLineHint": VirtualCMM._no_motion,
    "ScanOnCircleHint": VirtualCMM._no_motion,
    "ScanUnknownHint": VirtualCMM._no_motion,
    "ReQualify": VirtualCMM._requalify,
    "DisableUser": VirtualCMM._disable_user,
    "Get": VirtualCMM._get,
    "OnPtMeasReport": VirtualCMM._on_ptmeas_report,
    "OnScanReport": VirtualCMM._on_scan_report,
    "SetCoordSystem": VirtualCMM._set_coord_system,
    "GetCoordSystem": VirtualCMM._get_coord_system,
    "SetCsyTransformation": VirtualCMM._set_csy_transformation,
    "GetCsyTransformation": VirtualCMM._get_csy_transformation,
    "EnumTools": VirtualCMM._enum_tools,
    "FindTool": VirtualCMM._find_tool,
    "SetTool": VirtualCMM._set_tool,
    "ChangeTool": VirtualCMM._change_tool,
    "GetChangeToolAction": VirtualCMM._get_change_tool_action,
    "GetProp": VirtualCMM._get_prop,
    "GetPropE": VirtualCMM._get_prop,
    "SetProp": VirtualCMM._set_prop,
    "EnumProp": VirtualCMM._enum_prop,
    "EnumAllProp": VirtualCMM._enum_all_prop,
    "Home": VirtualCMM._home,
    "GoTo": VirtualCMM._goto,
    "AlignTool": VirtualCMM._align_tool,
    "PtMeas": VirtualCMM._pt_meas,
    "ScanOnLine": VirtualCMM._scan_on_line,
    "ScanOnCircle": VirtualCMM._scan_on_circle,
}
