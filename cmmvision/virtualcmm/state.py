"""The state of the virtual CMM, shared by all of its command handlers.

:class:`CMMState` holds what the machine is (travel, home, tools, the
collision engine over the scene) and where it is (tip, head angles, homed,
active coordinate system, report formats), runs a :class:`Motion` leg in
(scaled) real time and converts between machine coordinates and the active
coordinate system.  The command handlers are mixins over it
(:mod:`~cmmvision.virtualcmm.contact`, :mod:`~cmmvision.virtualcmm.moves`,
:mod:`~cmmvision.virtualcmm.probing`, :mod:`~cmmvision.virtualcmm.properties`),
assembled in :class:`~cmmvision.virtualcmm.cmm.VirtualCMM`.

Coordinate systems follow NIST's reading of spec 1.4.3 section 6.3.3.3 and
its Appendix A: ``p_csy = M @ p_machine + (X0, Y0, Z0)`` with ``M = R.T`` and
``R = Rz(Psi) Rx(Theta) Rz(Phi)`` (z-x-z Euler angles, degrees).  Head angles
follow docs/formats/scene.md: ``u = Rz(B) Rx(A) (0, 0, 1)`` is the direction
from the tip toward the probe body, and the tip is ``pivot - L u`` for a probe
of length ``L``.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Final

import numpy as np
from scipy.spatial.transform import Rotation

from cmmvision.collision.machine import MachineModel
from cmmvision.collision.probe import ProbeSpec, head_direction
from cmmvision.collision.scene import Safety, Scene
from cmmvision.ippdme.protocol import Arg, Command, Name, Number, prop
from cmmvision.ippdme.server import CommandError
from cmmvision.motion import (
    DEFAULT_PTMEAS,
    CsyTransform,
    Head,
    MachineState,
    MoveSpeed,
    ProbingPar,
    Travel,
)
from cmmvision.virtualcmm.legs import Motion
from cmmvision.virtualcmm.tools import NO_PROBE, RESERVED_TOOLS, ToolState, new_params

__all__ = ["CMMState", "default_machine", "cmd_error", "number_value", "unit_vector",
           "GET_ITEMS", "SETTABLE_CSYS", "ALL_CSYS"]

#: Items ``Get`` (and OnMoveReportE) understands.
GET_ITEMS: Final = ("X", "Y", "Z", "R", "Tool.A", "Tool.B", "Tool.C")
#: Coordinate systems ``SetCoordSystem`` can activate.
SETTABLE_CSYS: Final = ("MachineCsy", "MoveableMachineCsy", "MultipleArmCsy", "PartCsy")
#: Every coordinate system that has a transformation (``Set/GetCsyTransformation``).
ALL_CSYS: Final = (*SETTABLE_CSYS, "JogDisplayCsy", "JogMoveCsy", "SensorCsy")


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


def cmd_error(code: int, cmd: Command | str, text: str | None = None,
              severity: int | None = None) -> CommandError:
    """The :class:`CommandError` of I++ error ``code`` raised by ``cmd`` (or a command name)."""
    return CommandError.of(code, cmd if isinstance(cmd, str) else cmd.name, text=text,
                           severity=severity)


def number_value(a: Arg) -> float:
    """The value of a numeric argument.

    Raises
    ------
    ValueError
        If ``a`` is not a number (the handlers answer 509).
    """
    if isinstance(a, Number):
        return a.value
    raise ValueError("not a number")


def unit_vector(v: np.ndarray) -> np.ndarray | None:
    """``v / |v|``, or None for a (near) zero vector (``|v| <= 1e-12``)."""
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else None


def _csy_rotation(theta: float, psi: float, phi: float) -> np.ndarray:
    """``R = Rz(psi) Rx(theta) Rz(phi)`` (degrees), with ``machine = R @ (p - origin)``."""
    return Rotation.from_euler("ZXZ", [psi, theta, phi], degrees=True).as_matrix()


class CMMState:
    """Machine state, time and coordinates of the virtual CMM.

    Built through :class:`~cmmvision.virtualcmm.cmm.VirtualCMM`, whose
    docstring describes the parameters.
    """

    def __init__(self, scene: Scene | None = None, *, machine: MachineModel | None = None,
                 speed_factor: float = 1.0, probing: str = "scene",
                 tools: dict[str, ProbeSpec] | None = None,
                 home_mm: Sequence[float] | None = None, collisions: bool | None = None,
                 tool: str | None = None, head_index_deg: float | None = None,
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
        home_src: Any = home_mm
        if home_src is None and scene is not None and scene.home_mm is not None:
            home_src = scene.home_mm  # the scene's [machine] home_mm
        self.home_pivot_mm = np.asarray(self.machine.home_mm if home_src is None else home_src,
                                        dtype=np.float64).reshape(3)
        #: The travel the model checks: the machine file's (of the pivot), or a scene's
        #: own ``[machine] travel_mm`` (of the tip) when it has no machine file.
        self.travel = Travel.from_array(self.machine.travel_mm, "pivot")
        if machine is None and scene is not None and scene.machine is None \
                and scene.travel_mm is not None:
            self.travel = Travel.from_array(scene.travel_mm, "tip")
        probe0 = scene.probe if scene is not None else ProbeSpec()
        named = dict(tools) if tools else {"Probe1": probe0}
        first = next(iter(named.values()))
        self.tools: dict[str, ToolState] = {
            "NoTool": ToolState("NoTool", None, new_params(measuring=False)),
            "RefTool": ToolState("RefTool", first),
            "BaseTool": ToolState("BaseTool", None),
            "UnDefTool": ToolState("UnDefTool", None)}
        for name, spec in named.items():
            if name in RESERVED_TOOLS:
                raise ValueError(f"tool name {name!r} is reserved")
            self.tools[name] = ToolState(name, spec.with_head_angles((0.0, 0.0)))
        start_tool = next(iter(named)) if tool is None else tool
        if start_tool not in self.tools or start_tool == "UnDefTool":
            raise ValueError(f"unknown tool {start_tool!r} (known: {', '.join(self.tools)})")
        self.tool = self.tools[start_tool]
        self.found_tool = self.tool
        self.angles_deg = np.zeros(3)  # A, B, C
        #: The indexing head (steps and ranges), as the motion model has it.
        self.head = Head(7.5 if head_index_deg is None else float(head_index_deg))
        self.homed = False
        self.user_enabled = False
        self.csy = "MachineCsy"
        self.csy_params: dict[str, tuple[float, ...]] = {c: (0.0,) * 6 for c in ALL_CSYS}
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
            self._engine = Engine(world, self._probe_geometry())
        self._tip_mm = self.home_pivot_mm - self._probe_length() * self._head_axis()

    def warm_up(self) -> None:
        """Build the collision engine's models now (the first query would otherwise)."""
        if self._engine is not None:
            tip, ang = self.state()
            self._engine.clearance(tip, (float(ang[0]), float(ang[1])))
            self._engine.check_move(tip, tip + np.array([0.0, 0.0, 1.0]),
                                    (float(ang[0]), float(ang[1])), clearance=False)

    # ------------------------------------------------------------ geometry
    def _probe_geometry(self, tool: ToolState | None = None) -> ProbeSpec:
        """The probe of ``tool`` (default: the mounted one); a stub for a tool without one."""
        t = tool or self.tool
        return t.probe if t.probe is not None else NO_PROBE

    def _probe_length(self, tool: ToolState | None = None) -> float:
        """Distance from the tip centre to the head pivot, mm (0 without a probe)."""
        t = tool or self.tool
        return t.probe.total_length_mm if t.probe is not None else 0.0

    def _head_axis(self, angles: np.ndarray | None = None) -> np.ndarray:
        """Unit vector from the tip toward the pivot at head ``angles`` (default: now)."""
        ang = self.angles_deg if angles is None else angles
        return head_direction(ang[:2])

    def _head_ab(self) -> tuple[float, float]:
        """The head angles A and B at rest, deg."""
        return float(self.angles_deg[0]), float(self.angles_deg[1])

    @property
    def tip_radius_mm(self) -> float:
        """Radius of the mounted tip sphere, mm (0 without a probe)."""
        return self.tool.probe.tip_radius_mm if self.tool.probe is not None else 0.0

    # -------------------------------------------------------------- model
    def motion_state(self) -> MachineState:
        """The machine at rest as :func:`cmmvision.motion.plan` sees it (the one model of
        what a command does, which this machine executes)."""
        tool = self.tool
        ptm = tool.params.get("PtMeasPar")
        ptmeas = ProbingPar() if ptm is None else ProbingPar(
            ptm["Approach"].act, ptm["Search"].act, ptm["Retract"].act, ptm["Speed"].act,
            ptm["Accel"].act)
        g = tool.params["GoToPar"]
        transforms = tuple((c, CsyTransform((v[0], v[1], v[2]), v[3], v[4], v[5]))
                           for c, v in self.csy_params.items() if c != "MachineCsy")
        tip = self._tip_mm
        return MachineState(
            tip_mm=(float(tip[0]), float(tip[1]), float(tip[2])), head_deg=self._head_ab(),
            head=self.head, tool=tool.name, probe=self._probe_geometry(), csy=self.csy,
            transforms=transforms, ptmeas=ptmeas, gotopar=MoveSpeed(g["Speed"].act,
                                                                    g["Accel"].act),
            travel=self.travel,
            home_pivot_mm=(float(self.home_pivot_mm[0]), float(self.home_pivot_mm[1]),
                           float(self.home_pivot_mm[2])),
            locked_axes=frozenset(a for a in self.locked if a in ("X", "Y", "Z")),
            tool_defaults=DEFAULT_PTMEAS, change_actions=(("*", "Switch", None),))

    def tool_table(self) -> dict[str, ProbeSpec]:
        """The geometry of every tool this machine can mount (for the model)."""
        return {name: self._probe_geometry(t) for name, t in self.tools.items()
                if name != "UnDefTool"}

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

    def tip_velocity_mm_s(self) -> np.ndarray:
        """Current tip velocity in machine coordinates, shape (3,), mm/s (simulated time;
        zero when standing): the motion's own profile, over its last millisecond."""
        m = self._motion
        if m is None:
            return np.zeros(3)
        t = min(self.now_s() - self._motion_t0, m.stop_s)
        dt = min(1e-3, t)
        if dt <= 0:
            return np.zeros(3)
        return (m.state_at(t)[0] - m.state_at(t - dt)[0]) / dt

    def pivot_mm(self) -> np.ndarray:
        """Current head pivot in machine coordinates, shape (3,), mm."""
        tip, ang = self.state()
        return tip + self._probe_length() * head_direction(ang[:2])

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
                self._engine.set_probe(self._probe_geometry().with_head_angles(self._head_ab()))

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
        return _csy_rotation(theta, psi, phi), np.array([x0, y0, z0])

    def to_machine(self, p: np.ndarray) -> np.ndarray:
        """A point of the active csy in machine coordinates, shape (3,), mm."""
        rot, origin = self.csy2machine()
        return rot @ (np.asarray(p, dtype=np.float64) - origin)

    def from_machine(self, p: np.ndarray) -> np.ndarray:
        """A machine point in the active csy, shape (3,), mm."""
        rot, origin = self.csy2machine()
        return rot.T @ np.asarray(p, dtype=np.float64) + origin

    def dir_to_machine(self, v: np.ndarray) -> np.ndarray:
        """A direction of the active csy in machine coordinates (rotation only)."""
        return self.csy2machine()[0] @ np.asarray(v, dtype=np.float64)

    def dir_from_machine(self, v: np.ndarray) -> np.ndarray:
        """A machine direction in the active csy (rotation only)."""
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

    def _need_homed(self, cmd: Command) -> None:
        """Refuse (508) a command that needs a homed machine at rest."""
        if not self.homed or self.moving:
            raise cmd_error(508, cmd)
