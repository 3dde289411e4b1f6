"""The machine state a motion depends on, as one frozen value.

:class:`MachineState` is everything :func:`cmmvision.motion.plan` needs to
know to turn one I++ DME command into the path the machine sweeps: where the
tip is (machine coordinates), the head angles and how the head indexes, the
active tool and its geometry, the active coordinate system and the known
transformations, the ``PtMeasPar`` / ``ScanPar`` / ``GoToPar`` values, the
travel limits and the home position.  A value that is not known is ``None``;
a plan that needs it is :class:`~cmmvision.motion.plan.Unpredictable` with
``need`` naming it (the guard then asks the CMM, or refuses).

Coordinate systems follow NIST's reading of spec 1.4.3 section 6.3.3.3
(NIST's server and ``SetCsyTransformation.res`` agree): ``X0, Y0, Z0`` are
the machine origin in the other system's coordinates and ``Theta, Psi, Phi``
z-x-z Euler angles::

    p_csy = M(theta, psi, phi) @ p_machine + (X0, Y0, Z0)
    p_machine = M.T @ (p_csy - (X0, Y0, Z0))

Head angles follow docs/formats/scene.md: ``u = Rz(B) Rx(A) (0, 0, 1)`` from
the tip toward the probe body; the head pivot is ``tip + L u`` for a probe of
length ``L`` (tip centre to pivot).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any, Final

import numpy as np

from cmmvision.collision.probe import ProbeSpec, head_direction

__all__ = ["CsyTransform", "ProbingPar", "MoveSpeed", "Travel", "Head", "MachineState",
           "scene_limits", "scene_tools", "scene_state", "tools_table",
           "MACHINE_CSY", "SELECTABLE_CSY", "DEFINABLE_CSY", "NO_PROBE",
           "DEFAULT_PTMEAS", "DEFAULT_GOTO"]

MACHINE_CSY: Final = "MachineCsy"
#: Systems ``SetCoordSystem`` may select [S 6.3.3.1].
SELECTABLE_CSY: Final = ("MachineCsy", "MoveableMachineCsy", "MultipleArmCsy", "PartCsy")
#: Systems ``SetCsyTransformation`` may define [S 6.3.3.3].
DEFINABLE_CSY: Final = ("PartCsy", "JogDisplayCsy", "JogMoveCsy", "SensorCsy",
                        "MoveableMachineCsy", "MultipleArmCsy")
#: The geometry of NoTool: a small stub at the head.
NO_PROBE: Final = ProbeSpec(tip_diameter_mm=1.0, stylus_length_mm=0.5, stylus_diameter_mm=1.0,
                            body_length_mm=0.0, body_diameter_mm=1.0, name="no-probe")


def _finite3(v: Sequence[float] | np.ndarray, what: str) -> tuple[float, float, float]:
    if type(v) is tuple and len(v) == 3:
        x, y, z = v
        if type(x) is float and type(y) is float and type(z) is float and \
                math.isfinite(x) and math.isfinite(y) and math.isfinite(z):
            return v  # type: ignore[return-value]
    t = tuple(float(x) for x in np.asarray(v, dtype=np.float64).reshape(-1))
    if len(t) != 3 or not all(map(math.isfinite, t)):
        raise ValueError(f"{what} must be 3 finite numbers, got {v!r}")
    return t[0], t[1], t[2]


# ------------------------------------------------------------------ transforms


@dataclass(frozen=True)
class CsyTransform:
    """A coordinate system defined by ``SetCsyTransformation(csy, X0, Y0, Z0, Theta, Psi, Phi)``.

    Parameters
    ----------
    origin_mm : tuple of 3 float, mm
        ``(X0, Y0, Z0)``: the machine origin in this system's coordinates.
    theta_deg, psi_deg, phi_deg : float, deg
        z-x-z Euler angles (spec Appendix A's matrix; see the module docstring).
    """

    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    theta_deg: float = 0.0
    psi_deg: float = 0.0
    phi_deg: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "origin_mm", _finite3(self.origin_mm, "origin_mm"))
        for key in ("theta_deg", "psi_deg", "phi_deg"):
            v = float(getattr(self, key))
            if not math.isfinite(v):
                raise ValueError(f"{key} must be finite, got {v}")
            object.__setattr__(self, key, v)

    @classmethod
    def identity(cls) -> CsyTransform:
        return cls()

    @cached_property
    def matrix(self) -> np.ndarray:
        """``M``, shape (3, 3): machine directions to this system's directions."""
        t, p, f = (math.radians(a) for a in (self.theta_deg, self.psi_deg, self.phi_deg))
        c1, s1, c2, s2, c3, s3 = (math.cos(t), math.sin(t), math.cos(p), math.sin(p),
                                  math.cos(f), math.sin(f))
        return np.array([
            [c2 * c3 - c1 * s2 * s3, s2 * c3 + c1 * c2 * s3, s1 * s3],
            [-c2 * s3 - c1 * s2 * c3, -s2 * s3 + c1 * c2 * c3, s1 * c3],
            [s1 * s2, -s1 * c2, c1],
        ])

    @cached_property
    def is_identity(self) -> bool:
        return (self.origin_mm == (0.0, 0.0, 0.0) and self.theta_deg == 0.0
                and self.psi_deg % 360.0 == 0.0 and self.phi_deg % 360.0 == 0.0)

    def from_machine(self, p_mm: Sequence[float] | np.ndarray) -> np.ndarray:
        """A machine point in this system, shape (3,), mm."""
        if self.is_identity:
            return np.array(p_mm, dtype=np.float64)
        return self.matrix @ np.asarray(p_mm, dtype=np.float64) + np.asarray(self.origin_mm)

    def to_machine(self, p_mm: Sequence[float] | np.ndarray) -> np.ndarray:
        """A point of this system in machine coordinates, shape (3,), mm."""
        if self.is_identity:
            return np.array(p_mm, dtype=np.float64)
        return self.matrix.T @ (np.asarray(p_mm, dtype=np.float64) - np.asarray(self.origin_mm))

    def direction_to_machine(self, v: Sequence[float] | np.ndarray) -> np.ndarray:
        """A direction of this system in machine coordinates (no translation), shape (3,)."""
        if self.is_identity:
            return np.array(v, dtype=np.float64)
        return self.matrix.T @ np.asarray(v, dtype=np.float64)

    def direction_from_machine(self, v: Sequence[float] | np.ndarray) -> np.ndarray:
        """A machine direction in this system (no translation), shape (3,)."""
        if self.is_identity:
            return np.array(v, dtype=np.float64)
        return self.matrix @ np.asarray(v, dtype=np.float64)

    def as_tuple(self) -> tuple[float, float, float, float, float, float]:
        """``(X0, Y0, Z0, Theta, Psi, Phi)`` as ``GetCsyTransformation`` answers them."""
        return (*self.origin_mm, self.theta_deg, self.psi_deg, self.phi_deg)


IDENTITY: Final = CsyTransform()


# ----------------------------------------------------------------- parameters


@dataclass(frozen=True)
class ProbingPar:
    """``Tool.PtMeasPar`` (or ``Tool.ScanPar``): distances mm, speed mm/s, accel mm/s^2.

    ``None`` for a value not known.  ``ScanPar`` has no approach or search.
    """

    approach_mm: float | None = None
    search_mm: float | None = None
    retract_mm: float | None = None
    speed_mm_s: float | None = None
    accel_mm_s2: float | None = None

    @property
    def known(self) -> bool:
        """Whether the three distances are known."""
        return None not in (self.approach_mm, self.search_mm, self.retract_mm)

    def with_value(self, key: str, value: float | None) -> ProbingPar:
        """A copy with one I++ key (``Approach``, ``Search``, ``Retract``, ``Speed``,
        ``Accel``) set; other keys raise KeyError."""
        return replace(self, **{_PAR_FIELDS[key]: value})


_PAR_FIELDS: Final = {"Approach": "approach_mm", "Search": "search_mm", "Retract": "retract_mm",
                      "Speed": "speed_mm_s", "Accel": "accel_mm_s2"}


@dataclass(frozen=True)
class MoveSpeed:
    """``Tool.GoToPar``: speed mm/s and acceleration mm/s^2 (``None``: not known)."""

    speed_mm_s: float | None = None
    accel_mm_s2: float | None = None


#: The virtual CMM's defaults (``cmmvision.virtualcmm.tools``), also check-path's.
DEFAULT_PTMEAS: Final = ProbingPar(3.0, 5.0, 3.0, 5.0, 100.0)
DEFAULT_GOTO: Final = MoveSpeed(100.0, 500.0)


# ---------------------------------------------------------------- the machine


@dataclass(frozen=True)
class Travel:
    """The machine's travel: an axis-aligned box of the head pivot or of the tip centre.

    Parameters
    ----------
    lo_mm, hi_mm : tuple of 3 float, mm
    of : str
        ``'pivot'`` (a machine file's ``travel_mm``) or ``'tip'`` (a scene's
        ``[machine] travel_mm``, docs/formats/scene.md).
    """

    lo_mm: tuple[float, float, float]
    hi_mm: tuple[float, float, float]
    of: str = "pivot"

    def __post_init__(self) -> None:
        lo, hi = _finite3(self.lo_mm, "lo_mm"), _finite3(self.hi_mm, "hi_mm")
        if not all(a < b for a, b in zip(lo, hi)):
            raise ValueError(f"travel needs lo < hi per axis, got {lo}, {hi}")
        if self.of not in ("pivot", "tip"):
            raise ValueError(f"travel 'of' must be 'pivot' or 'tip', got {self.of!r}")
        object.__setattr__(self, "lo_mm", lo)
        object.__setattr__(self, "hi_mm", hi)

    @classmethod
    def from_array(cls, travel_mm: Any, of: str = "pivot") -> Travel:
        """From ``[[xmin, xmax], [ymin, ymax], [zmin, zmax]]``."""
        t = np.asarray(travel_mm, dtype=np.float64).reshape(3, 2)
        return cls(_finite3(t[:, 0], "travel"), _finite3(t[:, 1], "travel"), of)

    def point(self, tip_mm: np.ndarray, offset_mm: np.ndarray) -> np.ndarray:
        """The bounded point: the tip, or the pivot ``tip + offset``."""
        return tip_mm + offset_mm if self.of == "pivot" else tip_mm

    def contains(self, p_mm: np.ndarray, tol_mm: float = 1e-6) -> bool:
        """Whether a bounded point lies inside (within ``tol_mm``)."""
        x, y, z = p_mm.tolist() if isinstance(p_mm, np.ndarray) else p_mm
        (a, b, c), (d, e, f) = self.lo_mm, self.hi_mm
        return (a - tol_mm <= x <= d + tol_mm and b - tol_mm <= y <= e + tol_mm
                and c - tol_mm <= z <= f + tol_mm)

    def exit_fraction(self, pa: np.ndarray, pb: np.ndarray, tol_mm: float = 1e-6) -> float:
        """How far along ``pa -> pb`` (0..1) the bounded point stays inside (1: throughout;
        0: ``pa`` is outside)."""
        if not self.contains(pa, tol_mm):
            return 0.0
        t = 1.0
        for k in range(3):
            a, b = float(pa[k]), float(pb[k])
            lo, hi = self.lo_mm[k] - tol_mm, self.hi_mm[k] + tol_mm
            d = b - a
            if d > 0 and b > hi:
                t = min(t, (hi - a) / d)
            elif d < 0 and b < lo:
                t = min(t, (lo - a) / d)
        return max(0.0, t)


@dataclass(frozen=True)
class Head:
    """An indexable (or continuous) probe head.

    Parameters
    ----------
    index_deg : float
        The head reaches multiples of this in A and B (0: any angle, an
        articulating head).  Default 7.5, a PH10-style head (and the virtual CMM's).
    a_range_deg, b_range_deg : (min, max), deg
        Angles outside are refused by the CMM (2505).
    """

    index_deg: float = 7.5
    a_range_deg: tuple[float, float] = (0.0, 115.0)
    b_range_deg: tuple[float, float] = (-180.0, 180.0)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.index_deg) and 0.0 <= self.index_deg <= 90.0):
            raise ValueError(f"index_deg must be in [0, 90], got {self.index_deg}")

    def in_range(self, a_deg: float, b_deg: float) -> bool:
        """Whether ``(A, B)`` is inside the head's ranges."""
        (a0, a1), (b0, b1) = self.a_range_deg, self.b_range_deg
        return a0 - 1e-9 <= a_deg <= a1 + 1e-9 and b0 - 1e-9 <= b_deg <= b1 + 1e-9

    def reach(self, a_deg: float, b_deg: float) -> tuple[float, float]:
        """The angles the head really reaches when told ``(A, B)``: the nearest indexed
        position (A clamped to its range, B wrapped into it)."""
        step = self.index_deg
        if step > 0:
            a_deg = round(a_deg / step) * step
            b_deg = round(b_deg / step) * step
        a_deg = min(max(a_deg, self.a_range_deg[0]), self.a_range_deg[1])
        lo, hi = self.b_range_deg
        if b_deg > hi and b_deg - 360.0 >= lo - 1e-9:
            b_deg -= 360.0
        elif b_deg < lo and b_deg + 360.0 <= hi + 1e-9:
            b_deg += 360.0
        return float(a_deg) + 0.0, float(b_deg) + 0.0


@dataclass(frozen=True)
class MachineState:
    """What a motion depends on (see the module docstring); ``None``: not known.

    Parameters
    ----------
    tip_mm : tuple of 3 float or None, mm
        Tip centre of the active tool, machine coordinates.
    head_deg : (A, B), deg
        Head angles now.
    head : Head
        How the head indexes and its ranges.
    tool : str or None
        The active tool's name.
    probe : ProbeSpec or None
        The active tool's geometry (its own ``head_angles_deg`` is ignored).
    csy : str or None
        The active coordinate system.
    transforms : tuple of (str, CsyTransform)
        Known transformations of definable systems (``MachineCsy`` is identity).
    ptmeas, scan : ProbingPar
        ``Tool.PtMeasPar`` and ``Tool.ScanPar`` of the active tool.
    gotopar : MoveSpeed
    travel : Travel or None
        None: no limits known (only :data:`cmmvision.motion.plan.MAX_COORD_MM`).
    home_pivot_mm : tuple of 3 float or None
        Head pivot at Home.
    locked_axes : frozenset of str
        Axes ``LockAxis`` keeps where they are.
    tool_defaults : ProbingPar or None
        ``PtMeasPar`` a tool change resets to (None: unknown after a change).
    change_actions : tuple of (tool, kind, point or None)
        What ``ChangeTool`` does per tool (``GetChangeToolAction``: ``Switch``,
        ``Rotate``, ``MoveAuto``, ``MoveMan`` and the check-in point, machine
        coordinates); tool ``"*"`` stands for every tool.
    """

    tip_mm: tuple[float, float, float] | None = None
    head_deg: tuple[float, float] = (0.0, 0.0)
    head: Head = field(default_factory=Head)
    tool: str | None = None
    probe: ProbeSpec | None = None
    csy: str | None = MACHINE_CSY
    transforms: tuple[tuple[str, CsyTransform], ...] = ()
    ptmeas: ProbingPar = field(default_factory=ProbingPar)
    scan: ProbingPar = field(default_factory=ProbingPar)
    gotopar: MoveSpeed = field(default_factory=MoveSpeed)
    travel: Travel | None = None
    home_pivot_mm: tuple[float, float, float] | None = None
    locked_axes: frozenset[str] = frozenset()
    tool_defaults: ProbingPar | None = None
    change_actions: tuple[tuple[str, str, tuple[float, float, float] | None], ...] = ()

    def __post_init__(self) -> None:
        if self.tip_mm is not None:
            object.__setattr__(self, "tip_mm", _finite3(self.tip_mm, "tip_mm"))
        if self.home_pivot_mm is not None:
            object.__setattr__(self, "home_pivot_mm",
                               _finite3(self.home_pivot_mm, "home_pivot_mm"))
        ab = self.head_deg
        if not (type(ab) is tuple and len(ab) == 2 and type(ab[0]) is float
                and type(ab[1]) is float):
            ab = tuple(float(x) for x in ab)  # type: ignore[assignment]
        if len(ab) != 2 or not (math.isfinite(ab[0]) and math.isfinite(ab[1])):
            raise ValueError(f"head_deg must be 2 finite numbers, got {self.head_deg!r}")
        object.__setattr__(self, "head_deg", ab)

    # ------------------------------------------------------------ geometry
    @property
    def probe_length_mm(self) -> float | None:
        """Tip centre to head pivot of the active tool (None: geometry unknown)."""
        return None if self.probe is None else self.probe.total_length_mm

    @property
    def tip_radius_mm(self) -> float | None:
        return None if self.probe is None else self.probe.tip_radius_mm

    def tip(self) -> np.ndarray | None:
        """The tip as an array, shape (3,), or None."""
        return None if self.tip_mm is None else np.array(self.tip_mm)

    def pivot_mm(self) -> np.ndarray | None:
        """The head pivot, shape (3,), or None (tip or geometry unknown)."""
        if self.tip_mm is None or self.probe is None:
            return None
        return np.array(self.tip_mm) + self.probe.total_length_mm * head_direction(self.head_deg)

    # ---------------------------------------------------------- coordinates
    def transform(self, csy: str | None = None) -> CsyTransform | None:
        """The transformation of ``csy`` (default the active one); None when not known."""
        name = self.csy if csy is None else csy
        if name is None:
            return None
        if name == MACHINE_CSY:
            return IDENTITY
        for key, tf in self.transforms:
            if key == name:
                return tf
        return None

    def with_transform(self, csy: str, tf: CsyTransform) -> MachineState:
        """A copy with ``csy``'s transformation set."""
        rest = tuple((k, v) for k, v in self.transforms if k != csy)
        return replace(self, transforms=(*rest, (csy, tf)))

    def tip_active_mm(self) -> np.ndarray | None:
        """The tip in the active coordinate system, or None."""
        tf = self.transform()
        if self.tip_mm is None or tf is None:
            return None
        return tf.from_machine(self.tip_mm)

    def change_action(self, tool: str) -> tuple[str, tuple[float, float, float] | None] | None:
        """What ``ChangeTool(tool)`` does: (kind, check-in point), or None if not known."""
        wild = None
        for name, kind, point in self.change_actions:
            if name == tool:
                return kind, point
            if name == "*":
                wild = (kind, point)
        return wild

    def with_change_action(self, tool: str, kind: str,
                           point: tuple[float, float, float] | None) -> MachineState:
        rest = tuple(a for a in self.change_actions if a[0] != tool)
        return replace(self, change_actions=(*rest, (tool, kind, point)))

    def replace(self, **changes: Any) -> MachineState:
        """:func:`dataclasses.replace` (a copy with some fields changed)."""
        return replace(self, **changes)

    def snapshot(self) -> dict[str, Any]:
        """A JSON-ready summary (decision logs)."""
        return {
            "tip_mm": None if self.tip_mm is None else [round(v, 4) for v in self.tip_mm],
            "head_deg": [round(v, 4) for v in self.head_deg],
            "tool": self.tool, "csy": self.csy,
            "ptmeas_mm": [self.ptmeas.approach_mm, self.ptmeas.search_mm,
                          self.ptmeas.retract_mm],
        }


def tools_table(tools: Mapping[str, ProbeSpec | None] | None) -> dict[str, ProbeSpec] | None:
    """A tool-name -> geometry table with the reserved tools filled in: ``NoTool`` a stub,
    ``RefTool`` the first named tool (None stays None: every tool has the active geometry)."""
    if tools is None:
        return None
    out: dict[str, ProbeSpec] = {k: (v if v is not None else NO_PROBE) for k, v in tools.items()}
    out.setdefault("NoTool", NO_PROBE)
    out.setdefault("BaseTool", NO_PROBE)  # the template tool: no stylus of its own
    first = next((v for k, v in tools.items() if v is not None and k != "NoTool"), None)
    if first is not None:
        out.setdefault("RefTool", first)
    return out


def scene_limits(scene: Any) -> tuple[Travel | None, tuple[float, float, float] | None, Head]:
    """The travel, home pivot and head of a :class:`~cmmvision.collision.scene.Scene`.

    The machine file's ``travel_mm`` bounds the head pivot; a scene's own
    ``[machine] travel_mm`` the tip centre (docs/formats/scene.md); the scene's
    ``home_mm`` overrides the machine file's.
    """
    machine = getattr(scene, "machine", None)
    travel = None
    if machine is not None:
        travel = Travel.from_array(machine.travel_mm, "pivot")
    elif getattr(scene, "travel_mm", None) is not None:
        travel = Travel.from_array(scene.travel_mm, "tip")
    home_raw = getattr(scene, "home_mm", None)
    if home_raw is None and machine is not None:
        home_raw = machine.home_mm
    home = None if home_raw is None else _finite3(home_raw, "home_mm")
    return travel, home, Head(float(getattr(scene, "head_index_deg", 7.5)))


def scene_tools(scene: Any, extra: Mapping[str, ProbeSpec | None] | None = None,
                start_tool: str | None = None) -> dict[str, ProbeSpec]:
    """The geometry of every tool that may be mounted: the scene's ``[[tool]]`` tables and
    ``extra`` (``--tool``), ``NoTool`` (a stub), ``RefTool`` (the first), and the tool
    mounted at the start (``start_tool``, when named): the scene's ``[probe]`` unless
    declared.  A tool not in it has no known geometry: moving with it is refused."""
    named: dict[str, ProbeSpec | None] = dict(getattr(scene, "tools", ()) or ())
    if extra:
        named.update(extra)
    table = tools_table(named) or {}
    table.setdefault("NoTool", NO_PROBE)
    if start_tool is not None and start_tool not in table:
        table[start_tool] = scene.probe
    return table


def scene_state(scene: Any, tip_mm: Sequence[float] | None = None, *,
                tool: str | None = None, **changes: Any) -> MachineState:
    """A :class:`MachineState` of a scene's machine: its travel, home, head, the
    ``[probe]`` mounted at its ``head_angles_deg`` (as ``tool``), in ``MachineCsy``."""
    travel, home, head = scene_limits(scene)
    probe = scene.probe
    base: dict[str, Any] = dict(
        tip_mm=None if tip_mm is None else _finite3(tip_mm, "tip_mm"),
        head_deg=tuple(probe.head_angles_deg), head=head, tool=tool, probe=probe,
        csy=MACHINE_CSY, travel=travel, home_pivot_mm=home)
    base.update(changes)
    return MachineState(**base)
