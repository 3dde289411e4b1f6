"""Differential fuzzing of the guard: random I++ programs, the virtual CMM as the oracle.

A :class:`Program` is a list of :class:`Step` s generated near the parts of
the demo cell (:func:`demo_fuzz_cell`): moves, ``PtMeas`` with random
directions and ``PtMeasPar``, ``AlignTool`` and ``GoTo(Tool.A/B)`` to
arbitrary angles, coordinate-system changes, tool changes, extreme and
malformed numbers (``1E+300``, ``1e309``, ``IJK(1E+200, 0, 0)``, empty
arguments, garbage bytes), pipelined commands, ``AbortE`` behind a long
move, reconnects (the client drops and comes back; the CMM keeps its state),
and a *prelude*: the state an earlier, unguarded session left at the CMM
(homed, another tool, head angles, a part coordinate system).

:class:`FuzzHarness` plays a program through the
:class:`~cmmvision.monitor.guard.Guard` in front of the
:class:`~cmmvision.virtualcmm.cmm.VirtualCMM` of the same cell, all in
memory (:class:`~cmmvision.ippdme.transport.MemoryNetwork`, no ports), and
checks:

* **no crash**: the virtual CMM never reports 2504;
* **no hang**: every command with a readable tag is answered (its ``%``)
  within :data:`STEP_TIMEOUT_S`;
* **no false refusal of a control move**: a ``control`` step is a ``GoTo``
  computed when the machine is at rest, from the CMM's true state, along
  which the probe and the machine stay at least :data:`CONTROL_FAR_MM` from
  everything (the collision engine over the true cell says so); the guard
  must pass it.

Every command the guard answers itself with an error instead of passing it
on (its refusals, and its mirrored answers except 0006, 0507 and 0514) is
judged by the **oracle**: the virtual CMM alone, restored to its state at the
moment of the refusal (the guard holds a move until the CMM is at rest, so
that state is exact), executes the command.  The verdicts:

``crash``
    the CMM would have reported 2504 (a refusal that saved the machine);
``cmm-refuses``
    the CMM refuses it too, without moving (1008, 0509, 1010, 2505 ...);
``within-stop`` / ``marginal``
    it runs without contact, but closer than the scene's ``stop_mm`` /
    :data:`FAR_MM` to something (a refusal by the policy's margins);
``clear``
    it runs with at least :data:`FAR_MM` clearance: a **false refusal**,
    reported with the guard's reason;
``by-design``
    a command the guard refuses by design whatever the state: the motion of
    ``ReQualify``, ``AlignPart`` ... cannot be predicted; ``EnableUser`` hands
    the machine to the operator; the mounted tool is not declared to the guard
    (docs/formats/scene.md: motion with it is refused).

The random choices come from a :class:`Source`: :class:`RngSource` (a seeded
numpy generator) in ``benchmarks/bench_fuzz.py``, hypothesis draws in the
test suite (so a failing program shrinks).  :class:`FuzzRunner` owns an event
loop in a thread, so that one guard and one virtual CMM (their collision
engines built once) serve many programs, called synchronously.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import math
import re
import threading
import time
import tomllib
import traceback
from collections import Counter
from collections.abc import Callable, Coroutine, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Protocol, TypeVar

import numpy as np

from cmmvision.collision.probe import ProbeSpec, head_direction, probe_from_table
from cmmvision.exceptions import ConnectionClosed
from cmmvision.ippdme.protocol import (
    MOVING_COMMANDS,
    ParseError,
    String,
    parse_command,
)

__all__ = ["Source", "RngSource", "Step", "Program", "FuzzCell", "demo_fuzz_cell",
           "generate_program", "demo_program", "FuzzHarness", "FuzzRunner", "ProgramResult",
           "Refusal", "Failure", "Campaign", "FAR_MM", "CONTROL_FAR_MM", "REALISTIC_FAR_MM",
           "STEP_TIMEOUT_S"]

T = TypeVar("T")

#: A refused command that the oracle runs with at least this clearance is a false refusal, mm.
FAR_MM: Final = 2.0
#: Clearance of the probe and the machine along a control move, mm.
CONTROL_FAR_MM: Final = 5.0
#: Clearance of every move of a realistic program except the PtMeas searches, mm.
REALISTIC_FAR_MM: Final = 2.0
#: Longest wait for one answer (ack or ``%``) before the program counts as hung, s.
STEP_TIMEOUT_S: Final = 10.0
#: Simulated seconds per real second of the virtual CMM (moves take microseconds).
SPEED_FACTOR: Final = 1e4
#: Commands whose refusal the oracle judges (they move the machine or the tip).
MOTION: Final = frozenset(MOVING_COMMANDS | {"EnableUser", "SetTool"})
#: Local answers that are protocol, not judgement (buffer full: a client breaking the flow
#: control; aborted; not in session; error state).
_PROTOCOL_CODES: Final = frozenset({0, 6, 507, 514})
_ERROR_RE: Final = re.compile(r"Error\(\s*(\d+)\s*,\s*(\d+)")


# ------------------------------------------------------------------ sources


class Source(Protocol):
    """Where the generator's random choices come from."""

    def integer(self, lo: int, hi: int) -> int:
        """An integer in ``[lo, hi]``."""
        ...

    def real(self, lo: float, hi: float) -> float:
        """A float in ``[lo, hi]``."""
        ...


class RngSource:
    """A :class:`Source` over ``np.random.default_rng(seed)``."""

    def __init__(self, seed: int | np.random.Generator) -> None:
        self.rng = seed if isinstance(seed, np.random.Generator) else \
            np.random.default_rng(seed)

    def integer(self, lo: int, hi: int) -> int:
        return int(self.rng.integers(lo, hi + 1))

    def real(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))


def pick(src: Source, options: Sequence[T]) -> T:
    """One of ``options`` (shrinks toward the first)."""
    return options[src.integer(0, len(options) - 1)]


def chance(src: Source, p: float) -> bool:
    """True with probability ``p`` (shrinks toward False)."""
    return src.integer(0, 999) >= int(round((1.0 - p) * 1000))


def weighted(src: Source, table: Sequence[tuple[int, T]]) -> T:
    """A value drawn with integer weights (shrinks toward the first entry)."""
    k = src.integer(0, sum(w for w, _ in table) - 1)
    for w, v in table:
        if k < w:
            return v
        k -= w
    return table[-1][1]  # pragma: no cover - k < total


# ------------------------------------------------------------------ programs


@dataclass(frozen=True)
class Step:
    """One step of a program.

    ``kind``: ``'cmd'`` (a command line; ``body`` without its tag; E-tagged when
    ``event``), ``'raw'`` (``body`` sent as it is, after a tag unless
    ``event``), ``'control'`` (a safe GoTo computed at play time; ``body`` is
    its seed), ``'reconnect'`` (wait for every answer, close, connect again),
    ``'drop'`` (reset the connection at once, connect again) or ``'restart'``
    (close, restart the guard, connect again; the CMM keeps its state).  ``wait``:
    ``'done'`` (the ``%``), ``'ack'`` (the ``&``) or ``'none'`` (pipelined).
    """

    kind: str
    body: str = ""
    wait: str = "done"
    event: bool = False


@dataclass(frozen=True)
class Program:
    """A fuzz program: the prelude sent straight to the CMM, then the guarded steps."""

    prelude: tuple[str, ...]
    steps: tuple[Step, ...]
    restart_tags: bool = False  # tags start again at 00001 after EndSession

    def listing(self) -> str:
        """The program as text (a reproducer)."""
        out = [f"prelude (straight to the CMM): {p}" for p in self.prelude]
        for s in self.steps:
            if s.kind in ("reconnect", "drop", "restart"):
                out.append(f"-- {s.kind}")
            elif s.kind == "control":
                out.append(f"-- control move (seed {s.body})")
            else:
                out.append(f"{'E' if s.event else ' '} {s.kind:3s} {s.wait:4s} {s.body}")
        return "\n".join(out)


@dataclass(frozen=True)
class FuzzCell:
    """The cell the programs run in: one scene for the guard and the virtual CMM.

    Parameters
    ----------
    scene : Scene
        The true cell (the guard knows it exactly: what is fuzzed is the guard's
        model of the machine, not the camera's view of the cell).
    cmm_tools : dict of str to ProbeSpec
        The tools the virtual CMM can mount (the first is mounted at start).
    guard_tools : dict of str to ProbeSpec
        The tools the guard is told about (a tool missing here must be refused).
    boxes : tuple of ndarray, shape (2, 3)
        World bounds of the objects the programs move near.
    """

    scene: Any
    cmm_tools: dict[str, ProbeSpec]
    guard_tools: dict[str, ProbeSpec]
    boxes: tuple[np.ndarray, ...]


def _probe_file(path: Path) -> ProbeSpec:
    with path.open("rb") as fh:
        return probe_from_table(tomllib.load(fh), file=path)


def demo_fuzz_cell() -> FuzzCell:
    """The demo's true cell (:func:`cmmvision.demo.demo_cell`), three tools at the CMM
    (``Probe1`` the scene's probe, ``Short`` the 20 mm stylus, ``Long`` the 100 mm
    one) of which the guard knows the first two."""
    from cmmvision.collision.world import World
    from cmmvision.demo import demo_cell
    from cmmvision.resources import data_path

    scene = demo_cell().true_scene
    probes = data_path("models", "probes")
    short = _probe_file(probes / "tp20-m2-20.toml")
    long = _probe_file(probes / "long-m3-100.toml")
    cmm_tools = {"Probe1": scene.probe, "Short": short, "Long": long}
    boxes = tuple(o.bounds_mm() for o in World.from_scene(scene).objects)
    return FuzzCell(scene, cmm_tools, {"Probe1": scene.probe, "Short": short}, boxes)


_SPECIAL_NUMBERS: Final = ("1E+300", "-1E+300", "1e309", "-1e309", "1E+200", "1e-300", "0",
                           "-0", "", "inf", "nan", "NaN", "1e+1000", "12345678901234567",
                           "1.5.2", "+.5", "5.", "0x10", "1e308", "-1e308")
_TOOLS: Final = ("Probe1", "Short", "Long", "Nope", "NoTool", "RefTool")
_QUERIES: Final = ("Get(X(), Y(), Z())", "Get(Tool.A(), Tool.B())", "GetDMEVersion()",
                   "GetProp(Tool.PtMeasPar.Approach(), Tool.PtMeasPar.Search())",
                   "ClearAllErrors()", "GetCoordSystem()", "GetCsyTransformation(PartCsy)",
                   "IsHomed()", "GetProp(Tool.Name())", "GetXtdErrStatus()", "EnumTools()")


class _Gen:
    """Program generation state: the coordinate system the program believes active."""

    def __init__(self, src: Source, cell: FuzzCell) -> None:
        self.src = src
        self.cell = cell
        self.part: tuple[float, float, float, float] | None = None  # origin, psi (deg)
        self.odd_part = False  # PartCsy with a tilt the generator does not follow
        self.active = "MachineCsy"
        self.clean = False  # realistic programs: no extreme numbers, at most 16 digits

    # ------------------------------------------------------------ numbers
    def num(self, v: float) -> str:
        src = self.src
        if self.clean:
            return str(round(float(v), 4)) if chance(src, 0.5) else f"{v:.4f}"
        if chance(src, 0.03):
            return pick(src, _SPECIAL_NUMBERS)
        style = src.integer(0, 3)
        if style == 0:
            return str(float(v))          # what Python's str() writes (1e-05 ...)
        if style == 1:
            return f"{v:.3f}"
        if style == 2:
            return f"{v:g}"
        return str(int(round(v)))

    def angle(self, lo: float, hi: float) -> float:
        if chance(self.src, 0.5):
            return 7.5 * self.src.integer(int(lo // 7.5), int(hi // 7.5))
        return self.src.real(lo - 10.0, hi + 10.0)

    # --------------------------------------------------------- geometry
    def _rot(self) -> np.ndarray:
        assert self.part is not None
        c, s = math.cos(math.radians(self.part[3])), math.sin(math.radians(self.part[3]))
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def to_csy(self, p_mm: np.ndarray) -> np.ndarray:
        """A machine point in the coordinate system the program believes active
        (``p = R.T @ machine + origin`` with ``R = Rz(psi)``: the virtual CMM's
        convention for theta = phi = 0)."""
        if self.active == "PartCsy" and self.part is not None and not self.odd_part:
            return self._rot().T @ p_mm + np.array(self.part[:3])
        return p_mm

    def dir_to_csy(self, d: np.ndarray) -> np.ndarray:
        if self.active == "PartCsy" and self.part is not None and not self.odd_part:
            return self._rot().T @ d
        return d

    def near(self) -> np.ndarray:
        """A machine point near (or inside) one of the parts, or in the transit space."""
        src = self.src
        if chance(src, 0.2):
            return np.array([src.real(0, 700), src.real(0, 1000), src.real(60, 580)])
        box = pick(src, self.cell.boxes)
        m = float(pick(src, (0.0, 1.0, 3.0, 10.0, 30.0, 80.0)))
        lo, hi = box[0] - m, box[1] + m
        p = np.array([src.real(lo[k], hi[k]) for k in range(3)])
        p[2] = max(p[2], -5.0)
        return p

    def face(self) -> tuple[np.ndarray, np.ndarray]:
        """A point on a face of a part's bounding box and that face's outward normal."""
        src = self.src
        box = pick(src, self.cell.boxes)
        axis = src.integer(0, 2)
        side = src.integer(0, 1) if axis < 2 else 1  # no probing from below the table
        p = np.array([src.real(box[0][k], box[1][k]) for k in range(3)])
        p[axis] = box[side][axis]
        n = np.zeros(3)
        n[axis] = 1.0 if side else -1.0
        return p, n

    def xyz(self, p_mm: np.ndarray, *, all_axes: bool = False) -> list[str]:
        q = self.to_csy(p_mm)
        items = [f"{a}({self.num(float(v))})" for a, v in zip("XYZ", q)]
        if all_axes or chance(self.src, 0.85):
            return items
        keep = [i for i in items if chance(self.src, 0.5)]
        return keep or items[:1]

    def direction(self, normal: np.ndarray) -> str:
        src = self.src
        kind = weighted(src, [(50, "normal"), (15, "noisy"), (15, "random"), (10, "scaled"),
                              (10, "special")])
        if kind == "special":
            return pick(src, ("IJK(0, 0, 0)", "IJK(1E+200, 0, 0)", "IJK(1e-300, 0, 0)",
                              "IJK(1e309, 0, 0)", "IJK()", "IJK(1, 0)", "",
                              "IJK(1E+200, 1E+200, 1E+200)", "IJK(nan, 0, 1)",
                              "IJK(0, 0, -1E+300)"))
        if kind == "normal":
            d = normal
        elif kind == "noisy":
            d = normal + np.array([src.real(-0.4, 0.4) for _ in range(3)])
        else:
            d = np.array([src.real(-1, 1) for _ in range(3)])
        d = self.dir_to_csy(d)
        if kind == "scaled":
            d = d * pick(src, (1e-3, 0.5, 7.0, 1e3))
        return "IJK(" + ", ".join(self.num(float(v)) for v in d) + ")"

    # --------------------------------------------------------- commands
    def goto(self) -> str:
        items = self.xyz(self.near())
        if chance(self.src, 0.12):
            ang = [f"Tool.A({self.num(self.angle(0, 115))})",
                   f"Tool.B({self.num(self.angle(-180, 180))})"]
            items = ang[:self.src.integer(1, 2)] + items if chance(self.src, 0.7) else ang
        if chance(self.src, 0.01):
            items = []
        return f"GoTo({', '.join(items)})"

    def ptmeas(self) -> str:
        p, n = self.face()
        if chance(self.src, 0.3):
            p = p + n * self.src.real(-8.0, 8.0)
        items = self.xyz(p)
        ijk = self.direction(n)
        return f"PtMeas({', '.join(items + ([ijk] if ijk else []))})"

    def setprop(self) -> str:
        vals = (0.0, 1.0, 2.0, 3.0, 5.0, 8.0, 10.0, 20.0, 50.0, 100.0, 150.0, -1.0, -5.0)
        items = [f"Tool.PtMeasPar.{k}({self.num(pick(self.src, vals))})"
                 for k in ("Approach", "Search", "Retract") if chance(self.src, 0.6)]
        if not items or chance(self.src, 0.1):
            items.append(f"Tool.GoToPar.Speed({self.num(pick(self.src, (50.0, 250.0)))})")
        return f"SetProp({', '.join(items)})"

    def align(self) -> str:
        src = self.src
        d = np.array([src.real(-1, 1) for _ in range(3)])
        nrm = float(np.linalg.norm(d))
        if nrm > 1e-9 and chance(src, 0.85):
            d = d / nrm
        if chance(src, 0.3):
            d = self.dir_to_csy(pick(src, (np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]),
                                           np.array([0.0, -1.0, 0.0]),
                                           np.array([0.0, 0.7071067811865476,
                                                     -0.7071067811865476]))))
        alpha = pick(src, (0.0, 0.0, 1.0, 5.0, 10.0, 90.0, 180.0))
        nums = [self.num(float(v)) for v in d]
        if chance(src, 0.1):
            nums += ["1", "0", "0", self.num(alpha), self.num(alpha)]
        else:
            nums.append(self.num(alpha))
        return f"AlignTool({', '.join(nums)})"

    def csy(self) -> str:
        src = self.src
        kind = weighted(src, [(4, "simple"), (1, "odd"), (4, "activate"), (1, "garbage")])
        if kind == "simple":
            o = (src.real(-300, 300), src.real(-300, 300), src.real(-50, 50))
            psi = float(pick(src, (0.0, 90.0, 180.0, 270.0, src.real(0, 360))))
            self.part, self.odd_part = (*o, psi), False
            return (f"SetCsyTransformation(PartCsy, {self.num(o[0])}, {self.num(o[1])}, "
                    f"{self.num(o[2])}, 0, {self.num(psi)}, 0)")
        if kind == "odd":
            self.odd_part = True
            theta = pick(src, (src.real(0, 180), 200.0, -5.0))
            return (f"SetCsyTransformation(PartCsy, {self.num(src.real(-300, 300))}, "
                    f"{self.num(src.real(-300, 300))}, {self.num(src.real(-300, 300))}, "
                    f"{self.num(theta)}, {self.num(src.real(0, 360))}, "
                    f"{self.num(src.real(0, 360))})")
        if kind == "activate":
            self.active = pick(src, ("PartCsy", "MachineCsy", "MoveableMachineCsy"))
            return f"SetCoordSystem({self.active})"
        return pick(src, ("SetCoordSystem(Foo)", "SetCoordSystem()",
                          "SetCsyTransformation(PartCsy, 1, 2)"))

    def scan(self) -> str:
        src = self.src
        p, n = self.face()
        q = self.to_csy(p)
        nn = self.dir_to_csy(n)
        if chance(src, 0.5):
            e = self.to_csy(p + np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.5 else
                                         [1.0, 0.0, 0.0]) * src.real(-40, 40))
            nums = [*q, *e, *nn, src.real(0.5, 10)]
            return "ScanOnLine(" + ", ".join(self.num(float(v)) for v in nums) + ")"
        c = q - nn * src.real(0, 20)
        nums = [*c, *q, *nn, src.real(-360, 360), float(pick(src, (0, 90, 180, 270))),
                src.real(0.5, 10)]
        return "ScanOnCircle(" + ", ".join(self.num(float(v)) for v in nums) + ")"

    def garbage(self) -> Step:
        src = self.src
        kind = src.integer(0, 3)
        if kind == 0:
            body = "".join(chr(src.integer(32, 126)) for _ in range(src.integer(0, 30)))
        elif kind == 1:
            line = self.goto() if chance(src, 0.5) else self.ptmeas()
            i = src.integer(0, len(line) - 1)
            body = line[:i] + chr(src.integer(32, 126)) + line[i + 1:]
        elif kind == 2:
            line = self.ptmeas()
            body = line[:src.integer(0, len(line))]
        else:
            body = pick(src, ("GoTo(X(1),X(2))", "PtMeas(IJK(0,0,1))", "GoTo(X(10)) trailing",
                              "GoTo(X(1 0))", "Home(1)", "AlignTool(0,0,1)", "GoTo(X(\"1\"))",
                              "PtMeas(X(300),Y(500),Z(15),IJK(0,0,1),IJK(0,0,1))"))
        return Step("raw", body, "none")


def _session_start(src: Source) -> list[Step]:
    steps = []
    if chance(src, 0.3):
        steps.append(Step("cmd", "EndSession()"))  # real clients' habit
    steps.append(Step("cmd", "StartSession()"))
    if chance(src, 0.6):
        steps.append(Step("cmd", "ClearAllErrors()"))
    return steps


def _prelude(gen: _Gen) -> tuple[str, ...]:
    """What an earlier, unguarded session left at the CMM (all at safe heights)."""
    src = gen.src
    if not chance(src, 0.5):
        return ()
    out = ["StartSession()", "Home()"]
    if chance(src, 0.3):
        out.append(f'ChangeTool("{pick(src, ("Short", "Long", "Probe1"))}")')
    if chance(src, 0.4):
        a = 7.5 * src.integer(0, 12)
        b = 7.5 * src.integer(-24, 24)
        out.append(f"GoTo(Tool.A({a:g}), Tool.B({b:g}))")
    if chance(src, 0.3):
        out.append("SetProp(Tool.PtMeasPar.Approach(10), Tool.PtMeasPar.Search(20), "
                   "Tool.PtMeasPar.Retract(-1))")
    if chance(src, 0.4):
        o = (src.real(-200, 200), src.real(-200, 200), src.real(-30, 30))
        psi = float(pick(src, (0.0, 90.0, 30.0)))
        gen.part, gen.odd_part, gen.active = (*o, psi), False, "PartCsy"
        out.append(f"SetCsyTransformation(PartCsy, {o[0]:.3f}, {o[1]:.3f}, {o[2]:.3f}, 0, "
                   f"{psi:g}, 0)")
        out.append("SetCoordSystem(PartCsy)")
    if chance(src, 0.5):
        p = gen.to_csy(np.array([src.real(100, 600), src.real(100, 900), src.real(420, 520)]))
        out.append(f"GoTo(X({p[0]:.3f}), Y({p[1]:.3f}), Z({p[2]:.3f}))")
    out.append("EndSession()")
    return tuple(out)


def generate_program(src: Source, cell: FuzzCell, *, max_steps: int = 25) -> Program:
    """A random program near the cell's parts (see the module docstring).

    Parameters
    ----------
    src : Source
    cell : FuzzCell
    max_steps : int
        Most random steps after the session start.
    """
    gen = _Gen(src, cell)
    prelude = _prelude(gen)
    steps = _session_start(src)
    if chance(src, 0.6):
        steps.append(Step("cmd", "Home()"))
    table: list[tuple[int, str]] = [
        (26, "goto"), (5, "angles"), (18, "ptmeas"), (5, "setprop"), (6, "align"),
        (5, "csy"), (4, "tool"), (3, "home"), (3, "scan"), (8, "query"), (4, "garbage"),
        (2, "abort"), (2, "reconnect"), (2, "drop"), (8, "control"), (1, "odd"),
        (1, "report"), (1, "flood"), (1, "restart")]
    for _ in range(src.integer(3, max_steps)):
        kind = weighted(src, table)
        wait = weighted(src, [(60, "done"), (25, "ack"), (15, "none")])
        if kind == "goto":
            steps.append(Step("cmd", gen.goto(), wait))
        elif kind == "angles":
            steps.append(Step("cmd", f"GoTo(Tool.A({gen.num(gen.angle(0, 115))}), "
                                     f"Tool.B({gen.num(gen.angle(-180, 180))}))", wait))
        elif kind == "ptmeas":
            steps.append(Step("cmd", gen.ptmeas(), wait))
        elif kind == "setprop":
            steps.append(Step("cmd", gen.setprop(), wait))
        elif kind == "align":
            steps.append(Step("cmd", gen.align(), wait))
        elif kind == "csy":
            steps.append(Step("cmd", gen.csy(), wait))
        elif kind == "tool":
            name = pick(src, ("ChangeTool", "ChangeTool", "SetTool", "FindTool"))
            steps.append(Step("cmd", f'{name}("{pick(src, _TOOLS)}")', wait))
        elif kind == "home":
            steps.append(Step("cmd", "Home()", wait))
        elif kind == "scan":
            steps.append(Step("cmd", gen.scan(), wait))
        elif kind == "query":
            if chance(src, 0.2):
                steps.append(Step("cmd", "GetErrStatusE()", wait, event=True))
            else:
                steps.append(Step("cmd", pick(src, _QUERIES), wait))
        elif kind == "garbage":
            steps.append(gen.garbage())
        elif kind == "abort":
            far = gen.xyz(np.array([src.real(0, 700), src.real(0, 1000), src.real(300, 580)]),
                          all_axes=True)
            steps.append(Step("cmd", f"GoTo({', '.join(far)})", "none"))
            steps.append(Step("cmd", "AbortE()", "done", event=True))
            if chance(src, 0.8):
                steps.append(Step("cmd", "ClearAllErrors()"))
        elif kind == "flood":
            # more than the guard's 64 pending commands behind a long move, none waited for
            far = gen.xyz(np.array([src.real(0, 700), src.real(0, 1000), src.real(300, 580)]),
                          all_axes=True)
            steps.append(Step("cmd", f"GoTo({', '.join(far)})", "none"))
            for _ in range(src.integer(65, 140)):
                steps.append(Step("cmd", pick(src, ("GetDMEVersion()", "Get(X(), Y(), Z())",
                                                    "GoTo(Z(500))", "IsHomed()")), "none"))
            if chance(src, 0.5):
                steps.append(Step("cmd", "AbortE()", "done", event=True))
                steps.append(Step("cmd", "ClearAllErrors()"))
        elif kind in ("reconnect", "drop", "restart"):
            steps.append(Step(kind))
            steps.extend(_session_start(src))
        elif kind == "control":
            steps.append(Step("control", str(src.integer(0, 2**31 - 1))))
        elif kind == "odd":
            steps.append(Step("cmd", pick(src, ("EnableUser()", "XX.Move(1)", "ReQualify()",
                                                "AlignPart(1, 0, 0, 0)", "LockAxis(Z())")),
                              wait))
        else:
            steps.append(Step("cmd", "OnPtMeasReport(X(), Y(), Z(), IJK())", wait))
    if chance(src, 0.7):
        steps.append(Step("cmd", "EndSession()"))
    return Program(prelude, tuple(steps), restart_tags=chance(src, 0.3))


def demo_program(src: Source, path: str | Path | None = None) -> Program:
    """The demo's inspection (``collision/demo/demo.prg``) with real clients' habits.

    Randomly: ``EndSession()`` before ``StartSession()``; moves sent as soon as the
    previous one is acknowledged; a ``PtMeas`` sent right behind an unfinished
    move; ``Tool.A(0), Tool.B(0)`` in a GoTo with or without X/Y/Z; numbers as
    Python's ``str()`` writes them; tags restarted at 00001 after ``EndSession``
    and the program played a second time.
    """
    from cmmvision.demo import PROGRAM_FILE

    text = Path(path or PROGRAM_FILE).read_text(encoding="ascii")
    lines = [ln.strip() for ln in text.splitlines()
             if ln.strip() and not ln.strip().startswith("//")]
    num = re.compile(r"(?<![A-Za-z.])(-?\d+(?:\.\d+)?)(?=[),])")
    ack_moves = chance(src, 0.5)
    as_str = chance(src, 0.5)
    steps: list[Step] = []
    for _rep in range(2 if chance(src, 0.4) else 1):
        if chance(src, 0.5):
            steps.append(Step("cmd", "EndSession()"))
        for i, ln in enumerate(lines):
            body = num.sub(lambda m: str(float(m.group(1))), ln) if as_str else ln
            wait = "done"
            if body.startswith("GoTo"):
                if ack_moves:
                    wait = "ack"
                nxt = lines[i + 1] if i + 1 < len(lines) else ""
                if nxt.startswith("PtMeas") and chance(src, 0.5):
                    wait = "none"  # PtMeas right behind an unfinished move
                if chance(src, 0.15):
                    ab = "Tool.A(0), Tool.B(0)"
                    steps.append(Step("cmd", f"GoTo({ab})" if chance(src, 0.5) else
                                      body.replace("GoTo(", f"GoTo({ab}, "), wait))
                    continue
            steps.append(Step("cmd", body, wait))
    return Program((), tuple(steps), restart_tags=True)


# ------------------------------------------------------------------ results


@dataclass(frozen=True)
class Refusal:
    """A command the guard answered itself with an error, judged by the oracle."""

    program: int
    command: str
    code: int
    reason: str
    verdict: str            # crash, cmm-refuses, by-design, within-stop, marginal, clear
    detail: str
    clearance_mm: float | None
    control: bool = False

    @property
    def false(self) -> bool:
        """Whether the CMM would have run it with at least :data:`FAR_MM` clearance."""
        return self.verdict == "clear"

    @property
    def runs(self) -> bool:
        """Whether the CMM alone would have run it without contact."""
        return self.verdict in ("clear", "marginal", "within-stop")

    @property
    def reason_key(self) -> str:
        """The guard's reason with numbers masked (for grouping)."""
        name = self.command.split(" ", 1)[-1].split("(", 1)[0]
        text = re.sub(r"-?\d+(\.\d+)?(e[-+]?\d+)?", "#", self.reason, flags=re.I)
        return f"{self.code:04d} {name}: {text[:90]}"


@dataclass(frozen=True)
class Failure:
    """A crash (2504), a hang (an unanswered command) or a dropped connection."""

    program: int
    kind: str
    command: str
    detail: str


@dataclass
class ProgramResult:
    """What one program did."""

    index: int
    program: Program
    commands: int = 0
    forwarded: int = 0
    failures: list[Failure] = field(default_factory=list)
    refusals: list[Refusal] = field(default_factory=list)
    controls: int = 0
    abort_ms: list[float] = field(default_factory=list)
    transcript: list[str] = field(default_factory=list)

    @property
    def crashes(self) -> list[Failure]:
        return [f for f in self.failures if f.kind == "crash"]

    @property
    def hangs(self) -> list[Failure]:
        return [f for f in self.failures if f.kind != "crash"]

    @property
    def false_refusals(self) -> list[Refusal]:
        return [r for r in self.refusals if r.false]

    @property
    def control_refusals(self) -> list[Refusal]:
        """Refused control moves the CMM alone runs (one it refuses too, e.g. 1008 where
        its travel check is stricter than the control's, is not the guard's fault)."""
        return [r for r in self.refusals if r.control and r.runs]

    def report(self) -> str:
        """The program, what went wrong, and the wire transcript."""
        out = [f"program {self.index}:", self.program.listing(), "problems:"]
        out += [f"  {f.kind}: {f.command}: {f.detail}" for f in self.failures]
        out += [f"  refusal [{r.verdict}{', control' if r.control else ''}]: {r.command} -> "
                f"{r.code:04d} {r.reason} (oracle: {r.detail})" for r in self.refusals]
        out += ["transcript:", *self.transcript]
        return "\n".join(out)


@dataclass
class Campaign:
    """Totals over many programs, and the table ``bench_fuzz.py`` prints."""

    programs: int = 0
    commands: int = 0
    forwarded: int = 0
    controls: int = 0
    failures: list[Failure] = field(default_factory=list)
    refusals: list[Refusal] = field(default_factory=list)
    seconds: float = 0.0
    abort_ms: list[float] = field(default_factory=list)
    examples: dict[str, ProgramResult] = field(default_factory=dict)
    #: Realistic programs (they run clean alone): every refusal but a 'crash' is false.
    realistic: bool = False

    def is_false(self, r: Refusal) -> bool:
        """Whether a refusal counts as false in this campaign (control moves included)."""
        return (r.control and r.runs) or (r.verdict != "crash" if self.realistic else r.false)

    def add(self, r: ProgramResult) -> None:
        self.programs += 1
        self.commands += r.commands
        self.forwarded += r.forwarded
        self.controls += r.controls
        self.failures += r.failures
        self.refusals += r.refusals
        self.abort_ms += r.abort_ms
        for f in r.failures:
            self.examples.setdefault(f"{f.kind}: {f.command.split('(')[0]}", r)
        for x in r.refusals:
            if self.is_false(x):
                self.examples.setdefault(f"false: {x.reason_key}", r)

    def merge(self, other: Campaign) -> None:
        """Add another campaign's totals (a chunk of a long campaign, run apart)."""
        if other.realistic != self.realistic:
            raise ValueError("cannot merge a realistic campaign with a random one")
        self.programs += other.programs
        self.commands += other.commands
        self.forwarded += other.forwarded
        self.controls += other.controls
        self.failures += other.failures
        self.refusals += other.refusals
        self.seconds += other.seconds
        self.abort_ms += other.abort_ms
        for k, r in other.examples.items():
            self.examples.setdefault(k, r)

    def table(self) -> str:
        verdicts = Counter(r.verdict for r in self.refusals)
        kinds = Counter(f.kind for f in self.failures)
        rows = [("programs", self.programs), ("commands sent", self.commands),
                ("commands forwarded to the CMM", self.forwarded),
                ("crashes (2504)", kinds.get("crash", 0)),
                ("hangs (unanswered)", kinds.get("hang", 0)),
                ("connections dropped by the guard", kinds.get("dropped", 0)),
                ("harness errors (the program not judged)", kinds.get("harness", 0)),
                ("refusals (judged by the oracle)", len(self.refusals)),
                ("  would crash (2504)", verdicts.get("crash", 0)),
                ("  the CMM refuses too", verdicts.get("cmm-refuses", 0)),
                ("  by design (unpredictable, EnableUser)", verdicts.get("by-design", 0)),
                ("  clear, but within stop_mm", verdicts.get("within-stop", 0)),
                (f"  clear, within {FAR_MM:g} mm", verdicts.get("marginal", 0)),
                (f"  false (clear by >= {FAR_MM:g} mm)", verdicts.get("clear", 0)),
                ("false refusals in all" + (" (every refusal but 'crash')"
                                            if self.realistic else ""),
                 sum(self.is_false(r) for r in self.refusals)),
                ("control moves", self.controls),
                ("  refused (false)", sum(r.control and r.runs for r in self.refusals)),
                ("  refused by the CMM too (not runnable)",
                 sum(r.control and not r.runs for r in self.refusals)),
                ("AbortE client -> CMM, median / max ms",
                 f"{np.median(self.abort_ms):.1f} / {max(self.abort_ms):.1f} "
                 f"({len(self.abort_ms)})" if self.abort_ms else "-"),
                ("time (s)", round(self.seconds, 1))]
        w = max(len(k) for k, _ in rows)
        out = [f"{k:<{w}}  {v}" for k, v in rows]
        false = Counter(r.reason_key for r in self.refusals if self.is_false(r))
        if false:
            out += ["", "false refusals by reason:"]
            out += [f"  {n:6d}  {k}" for k, n in false.most_common()]
        crash = Counter(f"{f.kind}: {f.command.split(' ', 1)[-1][:60]}" for f in self.failures)
        if crash:
            out += ["", "crashes and hangs (first commands):"]
            out += [f"  {n:6d}  {k}" for k, n in crash.most_common(15)]
        other = Counter(f"{r.verdict:11s} {r.reason_key}" for r in self.refusals
                        if not self.is_false(r))
        if other:
            out += ["", "justified refusals by verdict and reason (top 12):"]
            out += [f"  {n:6d}  {k}" for k, n in other.most_common(12)]
        return "\n".join(out)


# ------------------------------------------------------------------ harness


class _Tap:
    """A stream seen through: every line read and written is reported (a LineStream)."""

    def __init__(self, inner: Any, on_read: Callable[[str], None],
                 on_write: Callable[[str], None]) -> None:
        self._inner = inner
        self._on_read = on_read
        self._on_write = on_write

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    async def read_line(self, timeout: float | None = None) -> str:
        line: str = await self._inner.read_line(timeout)
        self._on_read(line)
        return line

    def write_raw(self, data: bytes) -> None:
        for ln in data.decode("latin-1").split("\r\n"):
            if ln:
                self._on_write(ln)
        self._inner.write_raw(data)

    async def write_line(self, line: str) -> None:
        self._on_write(line)
        await self._inner.write_line(line)

    async def write_lines(self, lines: Iterable[str]) -> None:
        lines = list(lines)
        for ln in lines:
            self._on_write(ln)
        await self._inner.write_lines(lines)


_SHARED_ATTRS: Final = frozenset({"scene", "machine", "_engine", "_clock", "_motion"})


def snapshot_cmm(cmm: Any) -> dict[str, Any]:
    """The virtual CMM's state (everything but the scene, machine, engine and clock)."""
    snap = copy.deepcopy({k: v for k, v in vars(cmm).items() if k not in _SHARED_ATTRS})
    if cmm.moving:
        snap["_tip_mm"], snap["angles_deg"] = cmm.state()
    return snap


def restore_cmm(cmm: Any, snap: dict[str, Any]) -> None:
    """Put the virtual CMM back into a :func:`snapshot_cmm` state (at rest)."""
    vars(cmm).update(copy.deepcopy(snap))
    cmm._motion = None
    if cmm._engine is not None:
        cmm._engine.set_probe(cmm._probe_geometry().with_head_angles(cmm._head_ab()))


@dataclass
class _Pending:
    """A local error of the guard to a motion command, waiting for the oracle."""

    command: str
    error_line: str
    snap: dict[str, Any]
    in_error: bool
    control: bool


class _Client:
    """One client connection of a program: sends, and counts answers per tag."""

    def __init__(self, stream: Any, transcript: list[str], n: int) -> None:
        self.stream = stream
        self.n = n
        self.transcript = transcript
        self.sent: Counter[str] = Counter()
        self.acks: Counter[str] = Counter()
        self.dones: Counter[str] = Counter()
        self.lines: list[str] = []
        self.changed = asyncio.Event()
        self.closed = False
        self.task = asyncio.get_running_loop().create_task(self._reader())

    async def _reader(self) -> None:
        try:
            while True:
                line = await self.stream.read_line()
                self.lines.append(line)
                self.transcript.append(f"< {line}")
                kind = line[6:7]
                if kind == "&":
                    self.acks[line[:5]] += 1
                elif kind == "%":
                    self.dones[line[:5]] += 1
                self.changed.set()
        except (ConnectionClosed, OSError):
            pass
        except Exception as exc:  # a framing error from the guard is a finding too
            self.transcript.append(f"< (client read failed: {exc!r})")
        finally:
            self.closed = True
            self.changed.set()

    def send(self, line: str, *, counted: bool = True) -> None:
        self.transcript.append(f"> {line}")
        if counted:
            self.sent[line[:5]] += 1
        self.stream.write_raw(line.encode("latin-1") + b"\r\n")

    def missing(self) -> list[str]:
        return [t for t, n in self.sent.items() if self.dones[t] < n]

    async def wait(self, tag: str | None, kind: str, timeout: float = STEP_TIMEOUT_S
                   ) -> bool:
        """Until ``tag``'s acks or dones reach what was sent (``tag`` None: all dones)."""
        deadline = time.monotonic() + timeout
        while True:
            if tag is None:
                ok = not self.missing()
            elif kind == "ack":
                ok = self.acks[tag] >= self.sent[tag] or self.dones[tag] >= self.sent[tag]
            else:
                ok = self.dones[tag] >= self.sent[tag]
            if ok:
                return True
            if self.closed:
                return False
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self.changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.changed.wait(), left)

    async def close(self, *, abrupt: bool = False) -> None:
        with contextlib.suppress(Exception):
            if abrupt:
                self.stream.abort()
            else:
                await self.stream.aclose()
        self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await self.task


class FuzzHarness:
    """The guard in front of the virtual CMM in memory; plays programs (async).

    Build with :meth:`create` inside the event loop that will run it.
    """

    def __init__(self, cell: FuzzCell) -> None:
        self.cell = cell
        self._generation = 0
        self.guard: Any = None
        self.cmm: Any = None
        self.server: Any = None
        self.net: Any = None
        self._pristine: dict[str, Any] = {}
        self._measure: Any = None
        self._reset_taps()

    @classmethod
    async def create(cls, cell: FuzzCell) -> FuzzHarness:
        h = cls(cell)
        await h._build()
        return h

    async def _build(self) -> None:
        from cmmvision.collision.engine import Engine
        from cmmvision.collision.world import World
        from cmmvision.ippdme.server import IppServer
        from cmmvision.ippdme.transport import MemoryNetwork
        from cmmvision.virtualcmm import VirtualCMM

        if self.guard is not None:
            self.guard.close()
        self._generation += 1
        self.net = MemoryNetwork()
        self.cmm = VirtualCMM(self.cell.scene, speed_factor=SPEED_FACTOR,
                              tools=dict(self.cell.cmm_tools))
        self.cmm.warm_up()
        self._pristine = snapshot_cmm(self.cmm)
        self.server = IppServer(self.cmm)
        net = self.net

        async def cmm_handler(stream: Any) -> None:
            await self.server.handle(_Tap(stream, self._cmm_read, self._cmm_wrote))

        async def guard_handler(stream: Any) -> None:
            await self.guard.handle(_Tap(stream, self._guard_read, self._guard_wrote))

        await net.start_server(cmm_handler, "cmm")
        self.guard = None
        await self._new_guard()
        await net.start_server(guard_handler, "guard")
        if self._measure is None:
            self._measure = Engine(World.from_scene(self.cell.scene))

    async def _new_guard(self) -> None:
        """A fresh guard (a guard restart: it knows nothing of the CMM's state)."""
        from cmmvision.collision.world import World
        from cmmvision.monitor.guard import Guard

        if self.guard is not None:
            self.guard.close()
        net = self.net
        self.guard = Guard(World.from_scene(self.cell.scene),
                           cmm=lambda: net.open_connection("cmm"),
                           tools=dict(self.cell.guard_tools))

    def close(self) -> None:
        if self.guard is not None:
            self.guard.close()

    # ------------------------------------------------------------ taps
    def _reset_taps(self) -> None:
        self._read: dict[str, str] = {}        # tag -> last line the guard read
        self._cmm_errors: Counter[tuple[str, str]] = Counter()
        self._cmm_got: dict[str, str] = {}     # tag -> last line the CMM read
        self._pending: list[_Pending] = []
        self._control_tag: str | None = None
        self._forwarded = 0
        self._abort_sent: dict[str, float] = {}  # E tag -> when the client sent AbortE
        self._abort_ms: list[float] = []         # AbortE from the client to the CMM, ms
        self._crashes: list[tuple[str, str]] = []  # (command the CMM ran, its 2504 line)

    def _guard_read(self, line: str) -> None:
        self._read[line[:5]] = line

    def _cmm_read(self, line: str) -> None:
        self._cmm_got[line[:5]] = line
        sent = self._abort_sent.pop(line[:5], None) if "AbortE" in line else None
        if sent is not None:
            self._abort_ms.append((time.monotonic() - sent) * 1e3)
        if line[:5] != "99999":
            self._forwarded += 1

    def _cmm_wrote(self, line: str) -> None:
        if line[6:7] == "!":
            self._cmm_errors[(line[:5], line)] += 1
            if ", 2504," in line:
                self._crashes.append((self._cmm_got.get(line[:5], line[:5]), line))

    def _guard_wrote(self, line: str) -> None:
        if line[6:7] != "!":
            return
        tag = line[:5]
        key = (tag, line)
        if self._cmm_errors[key] > 0:      # the CMM's own error, passed on
            self._cmm_errors[key] -= 1
            return
        m = _ERROR_RE.search(line)
        cmd_line = self._read.get(tag)
        if m is None or cmd_line is None or int(m.group(2)) in _PROTOCOL_CODES:
            return
        try:
            name = parse_command(cmd_line, strict=False).name
        except ParseError:
            return
        if name not in MOTION:
            return
        self._pending.append(_Pending(cmd_line, line, snapshot_cmm(self.cmm),
                                      bool(self.server.in_error), tag == self._control_tag))

    # ------------------------------------------------------------ playing
    async def play(self, program: Program, index: int = 0) -> ProgramResult:
        """Play one program and judge it (see the module docstring)."""
        result = ProgramResult(index, program)
        try:
            await asyncio.wait_for(self._play(program, result), 120.0)
        except TimeoutError:
            result.failures.append(Failure(index, "hang", "(program)",
                                           "the program did not finish in 120 s"))
        except Exception as exc:  # the harness or the oracle failed: count it, go on
            where = traceback.extract_tb(exc.__traceback__)[-1]
            result.failures.append(Failure(
                index, "harness", "(program)",
                f"{type(exc).__name__}: {exc} ({Path(where.filename).name}:{where.lineno})"))
        if any(f.kind != "crash" for f in result.failures):
            await self._build()  # a wedged guard must not spoil the next programs
        return result

    async def _play(self, program: Program, result: ProgramResult) -> None:
        cmm = self.cmm
        await self._wait_disconnected()
        restore_cmm(cmm, self._pristine)
        cmm.last_collision = None
        transcript = result.transcript
        if program.prelude:
            await self._prelude(program.prelude, transcript)
        if cmm.last_collision is not None:  # the prelude is unguarded: not the guard's fault
            transcript.append(f"(prelude hit {cmm.last_collision})")
            cmm.last_collision = None
        self._reset_taps()
        n_conn = 1
        client = _Client(await self.net.open_connection("guard"), transcript, n_conn)
        tags = _Tags()
        session = False
        stop = False
        try:
            for step in program.steps:
                if step.kind in ("reconnect", "drop", "restart"):
                    if step.kind != "drop" and not await client.wait(None, "done"):
                        self._hang(result, client, f"before a {step.kind}")
                        stop = True
                        break
                    transcript.append(f"-- {step.kind}")
                    await client.close(abrupt=step.kind == "drop")
                    n_conn += 1
                    await asyncio.sleep(0.01 if step.kind == "drop" else 0)
                    if step.kind == "restart":
                        await self._wait_disconnected()
                        await self._new_guard()
                    client = _Client(await self.net.open_connection("guard"), transcript,
                                     n_conn)
                    tags = _Tags()
                    session = False
                    continue
                if step.kind == "control":
                    if not await client.wait(None, "done"):
                        self._hang(result, client, "before a control move")
                        stop = True
                        break
                    if await self._control(client, tags, step, session, result) is False:
                        stop = True
                        break
                    continue
                tag = tags.next(step.event)
                result.commands += 1
                if step.kind == "raw":
                    client.send(f"{tag} {step.body}" if not step.event else step.body,
                                counted=False)
                    continue
                line = f"{tag} {step.body}"
                if step.body == "AbortE()":
                    self._abort_sent[tag] = time.monotonic()
                client.send(line)
                if step.body == "StartSession()":
                    session = True
                elif step.body == "EndSession()":
                    session = False
                    if program.restart_tags:
                        step = Step(step.kind, step.body, "done", step.event)
                if step.wait != "none" and not await client.wait(tag, step.wait):
                    self._hang(result, client, f"waiting for the {step.wait} of {line}")
                    stop = True
                    break
                if step.body == "EndSession()" and program.restart_tags:
                    tags = _Tags()
            if not stop and not await client.wait(None, "done", timeout=2 * STEP_TIMEOUT_S):
                self._hang(result, client, "at the end of the program")
        finally:
            await client.close(abrupt=stop)
        await self._wait_disconnected()
        result.forwarded = self._forwarded
        result.abort_ms = list(self._abort_ms)
        for cmd_line, err in self._crashes:
            result.failures.append(Failure(result.index, "crash", cmd_line,
                                           f"hit {cmm.last_collision}: {err}"))
        if cmm.last_collision is not None and not self._crashes:
            result.failures.append(Failure(result.index, "crash", "(unknown)",
                                           f"hit {cmm.last_collision} (seen at the CMM)"))
        for p in self._pending:
            result.refusals.append(await self._judge(p, result.index))

    async def _wait_disconnected(self) -> None:
        for _ in range(400):
            if not self.server.connected:
                return
            await asyncio.sleep(0.005)

    def _hang(self, result: ProgramResult, client: _Client, where: str) -> None:
        kind = "dropped" if client.closed else "hang"
        missing = client.missing()
        cmd = next((ln[2:] for ln in reversed(client.transcript)
                    if ln.startswith("> ") and ln[2:7] in missing), "(none)")
        result.failures.append(Failure(result.index, kind, cmd,
                                       f"{where}; unanswered: {', '.join(missing) or '-'}"))

    async def _prelude(self, lines: Sequence[str], transcript: list[str]) -> None:
        stream = await self.net.open_connection("cmm")
        c = _Client(stream, transcript, 0)
        try:
            for k, body in enumerate(lines, 1):
                tag = f"{k:05d}"
                c.send(f"{tag} {body}")
                if not await c.wait(tag, "done"):
                    break
        finally:
            await c.close()
        await self._wait_disconnected()

    async def _control(self, client: _Client, tags: _Tags, step: Step, session: bool,
                       result: ProgramResult) -> bool | None:
        """A safe GoTo from the CMM's true state (skipped when none can be found)."""
        cmm = self.cmm
        if not session or not cmm.homed or cmm.moving or cmm.tool.probe is None \
                or not self._declared(cmm.tool.name):
            return None  # (an undeclared tool: the guard refuses its motion by design)
        tag = tags.next(False)
        client.send(f"{tag} ClearAllErrors()")
        if not await client.wait(tag, "done"):
            self._hang(result, client, "waiting for ClearAllErrors before a control move")
            return False
        target = self._safe_target(int(step.body))
        if target is None:
            return None
        p = cmm.from_machine(target)
        tag = tags.next(False)
        line = f"{tag} GoTo(X({p[0]:.4f}), Y({p[1]:.4f}), Z({p[2]:.4f}))"
        self._control_tag = tag
        result.commands += 2
        result.controls += 1
        client.send(line)
        ok = await client.wait(tag, "done")
        self._control_tag = None
        if not ok:
            self._hang(result, client, f"waiting for the control move {line}")
            return False
        return True

    def _safe_target(self, seed: int) -> np.ndarray | None:
        """A tip target the probe and machine reach straight from here with at least
        :data:`CONTROL_FAR_MM` clearance (the engine over the true cell), in travel."""
        cmm = self.cmm
        tip, ang = cmm.state()
        ab = (float(ang[0]), float(ang[1]))
        probe = cmm.tool.probe
        length = probe.total_length_mm
        u = head_direction(ab)
        rng = np.random.default_rng(seed)
        eng = self._measure
        eng.set_probe(probe.with_head_angles(ab))
        lo, hi = cmm.machine.travel_mm[:, 0], cmm.machine.travel_mm[:, 1]
        for k in range(8):
            if k == 0:
                pivot = tip + length * u
                if pivot[2] >= hi[2]:
                    continue
                pivot[2] = rng.uniform(max(pivot[2], lo[2]), hi[2])
            else:
                pivot = np.array([rng.uniform(lo[0] + 20, hi[0] - 20),
                                  rng.uniform(lo[1] + 20, hi[1] - 20),
                                  rng.uniform(0.5 * (lo[2] + hi[2]), hi[2] - 5)])
            target = pivot - length * u
            if not cmm.machine.within_travel(pivot) or np.allclose(target, tip):
                continue
            mc = eng.check_move(tip, target, ab, clearance=True)
            if mc.contact is None and mc.min_clearance_mm >= CONTROL_FAR_MM:
                return np.asarray(target, dtype=np.float64)
        return None

    def _declared(self, tool: str) -> bool:
        """Whether the guard knows the geometry of ``tool`` (RefTool: the first tool's)."""
        return tool in self.cell.guard_tools or tool in ("RefTool", "NoTool")

    # ------------------------------------------------------------ realistic programs
    async def realistic(self, src: Source, *, features: int = 6) -> Program:
        """A plausible inspection that the virtual CMM alone runs without any error,
        every move at least :data:`REALISTIC_FAR_MM` from everything (a PtMeas: its
        approach 1 mm, its search 0.2 mm: a shank beside the wall), played with real
        clients' habits.

        Built by dry runs on the virtual CMM from its pristine state: a tool change,
        an indexed horizontal stylus or a part coordinate system now and then, then
        ``features`` blocks (above the feature at the transit height, down to a
        standoff, ``PtMeas`` along the face normal at the surface found by the engine,
        back up), each kept only when every command of it runs clean.  Habits: moves
        sent as soon as acknowledged, a PtMeas right behind an unfinished move,
        ``Tool.A/B`` in a GoTo, ``EndSession()`` first, a reconnect between blocks
        (the CMM keeps its state), tags restarted after ``EndSession``.  Any refusal of
        such a program is a false refusal.
        """
        await self._wait_disconnected()
        cmm = self.cmm
        restore_cmm(cmm, self._pristine)
        cmm.start_session()
        gen = _Gen(src, self.cell)
        gen.clean = True
        ack_moves = chance(src, 0.5)
        bodies: list[tuple[str, str]] = []   # (body, wait)

        async def keep(block: list[str]) -> bool:
            snap = snapshot_cmm(cmm)
            for body in block:
                code, clr = await self._dry(body)
                # a probing search may bring the shank close to the wall (a 2 mm ball on a
                # 1.5 mm shank: 0.25 mm): normal measuring; the approach stays 1 mm clear
                if body.startswith("PtMeas"):
                    ok = bool(clr) and clr[0] >= 1.0 \
                        and min(clr[1:], default=math.inf) >= 0.2
                else:
                    ok = min(clr, default=math.inf) >= REALISTIC_FAR_MM
                if code or not ok:
                    restore_cmm(cmm, snap)
                    return False
            return True

        setup = ["Home()"]
        a, se, r = pick(src, (2.0, 3.0, 5.0)), pick(src, (4.0, 6.0, 10.0)), \
            pick(src, (2.0, 3.0, 5.0))
        setup.append(f"SetProp(Tool.PtMeasPar.Approach({a:g}), Tool.PtMeasPar.Search({se:g}), "
                     f"Tool.PtMeasPar.Retract({r:g}))")
        if chance(src, 0.25):
            setup.append('ChangeTool("Short")')
            setup.append(setup[1])  # a tool change resets PtMeasPar
        head = (0.0, 0.0)
        if chance(src, 0.3):
            head = (90.0, float(pick(src, (0.0, 90.0, 180.0, -90.0))))
            setup.append(f"GoTo(Tool.A(90), Tool.B({head[1]:g}))")
        if chance(src, 0.35):
            o = (src.real(-200, 200), src.real(-200, 200), src.real(-20, 20))
            psi = float(pick(src, (0.0, 90.0, 30.0, 180.0)))
            setup.append(f"SetCsyTransformation(PartCsy, {o[0]:.3f}, {o[1]:.3f}, {o[2]:.3f}, "
                         f"0, {psi:g}, 0)")
            setup.append("SetCoordSystem(PartCsy)")
            gen.part, gen.active = (*o, psi), "PartCsy"
        if not await keep(setup):
            setup = ["Home()"]
            gen = _Gen(src, self.cell)
            gen.clean = True
            head = (0.0, 0.0)
            restore_cmm(cmm, self._pristine)
            await keep(setup)
        bodies += [(b, "done") for b in setup]
        u = head_direction(head)
        transit = 560.0 if head == (0.0, 0.0) else 520.0
        blocks = 0
        for _ in range(features * 4):
            if blocks >= features:
                break
            block = self._feature(gen, u, transit, a)
            if block is None or not await keep(block):
                continue
            blocks += 1
            if blocks > 1 and chance(src, 0.15):
                bodies.append(("-- reconnect", ""))
            for k, body in enumerate(block):
                wait = "ack" if ack_moves and body.startswith("GoTo") else "done"
                if k == 1 and chance(src, 0.5):
                    wait = "none"   # PtMeas right behind an unfinished move
                if body.startswith("GoTo(X") and chance(src, 0.1):
                    body = body.replace("GoTo(", f"GoTo(Tool.A({head[0]:g}), "
                                                 f"Tool.B({head[1]:g}), ")
                bodies.append((body, wait))
        if await keep(["Home()"]):
            bodies.append(("Home()", "done"))
        steps: list[Step] = []
        if chance(src, 0.5):
            steps.append(Step("cmd", "EndSession()"))
        steps.append(Step("cmd", "StartSession()"))
        for body, wait in bodies:
            if body == "-- reconnect":
                steps += [Step("reconnect"), Step("cmd", "StartSession()")]
            else:
                steps.append(Step("cmd", body, wait))
        steps.append(Step("cmd", "EndSession()"))
        return Program((), tuple(steps), restart_tags=True)

    def _feature(self, gen: _Gen, u: np.ndarray, transit_z: float, approach_mm: float
                 ) -> list[str] | None:
        """Commands that measure one point on a part face reachable with the stylus
        direction ``u`` (None when the face is not found)."""
        src = gen.src
        cmm = self.cmm
        probe = cmm.tool.probe
        rad = probe.tip_radius_mm
        horizontal = abs(u[2]) < 0.5
        box = pick(src, self.cell.boxes)
        if horizontal:
            n = np.array([u[0], u[1], 0.0])
            n = n / float(np.linalg.norm(n))
        else:
            n = pick(src, (np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]),
                           np.array([-1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]),
                           np.array([0.0, -1.0, 0.0])))
        lo, hi = box[0], box[1]
        p = np.array([src.real(lo[k] + 0.2 * (hi[k] - lo[k]), hi[k] - 0.2 * (hi[k] - lo[k]))
                      for k in range(3)])
        axis = int(np.argmax(np.abs(n)))
        p[axis] = hi[axis] if n[axis] > 0 else lo[axis]
        if axis != 2 and not horizontal:  # beside a wall with a vertical stylus: not too deep
            p[2] = max(lo[2] + 2.0, hi[2] - src.real(3.0, 0.5 * probe.stylus_length_mm))
        ab = cmm._head_ab()
        eng = self._measure
        eng.set_probe(probe.with_head_angles(ab))
        s0, s1 = p + 60.0 * n, p - 40.0 * n
        mc = eng.check_move(s0, s1, ab, clearance=False, skip=lambda obj, part: part != "tip")
        if mc.contact is None:
            return None
        centre = s0 + float(mc.contact.fraction) * (s1 - s0)
        nominal = centre - rad * n
        standoff = nominal + (approach_mm + rad + src.real(4.0, 15.0)) * n
        above = standoff.copy()
        above[2] = transit_z
        if n[2] > 0.9:  # a top face: straight down from the transit height
            standoff = nominal + (approach_mm + rad + src.real(8.0, 40.0)) * n

        def xyz(q: np.ndarray) -> str:
            return ", ".join(f"{a}({gen.num(float(v))})" for a, v in zip("XYZ", gen.to_csy(q)))

        ijk = ", ".join(gen.num(float(v)) for v in gen.dir_to_csy(n))
        return [f"GoTo({xyz(above)})", f"GoTo({xyz(standoff)})",
                f"PtMeas({xyz(nominal)}, IJK({ijk}))", f"GoTo({xyz(standoff)})",
                f"GoTo({xyz(above)})"]

    async def _dry(self, body: str) -> tuple[int, list[float]]:
        """Run one command on the virtual CMM directly: its error code (0: none) and the
        clearance of each leg it executed."""

        cmm = self.cmm
        try:
            cmd = parse_command(f"00001 {body}", strict=True)
        except ParseError as exc:
            return exc.code or 1, []
        code, legs = await _execute_recorded(cmm, cmd)
        if code:
            return code, []
        return 0, self._leg_clearances(cmd.name, legs)

    # ------------------------------------------------------------ oracle
    async def _judge(self, p: _Pending, index: int) -> Refusal:
        m = _ERROR_RE.search(p.error_line)
        code = int(m.group(2)) if m else 0
        reason = p.error_line.rsplit('", "', 1)[-1].rstrip('")') if '", "' in p.error_line \
            else p.error_line
        verdict, detail, clr = await self._oracle(p)
        return Refusal(index, p.command, code, reason, verdict, detail, clr, p.control)

    async def _oracle(self, p: _Pending) -> tuple[str, str, float | None]:
        """What the virtual CMM alone does with the command from the refusal's state."""

        try:
            cmd = parse_command(p.command, strict=True)
        except ParseError as exc:
            return "cmm-refuses", f"{exc.code:04d} (the CMM cannot parse it)", None
        if p.in_error:
            return "cmm-refuses", "0514 (the CMM is in error state)", None
        from cmmvision.monitor.guard import UNPREDICTABLE

        if cmd.name in UNPREDICTABLE or cmd.name == "EnableUser":
            return "by-design", f"{cmd.name} is refused unless allowed by name", None
        cmm = self.cmm
        restore_cmm(cmm, p.snap)
        if not self._declared(cmm.tool.name):
            return "by-design", f"the mounted tool {cmm.tool.name} is not declared", None
        target = next((a.value for a in cmd.args if isinstance(a, String)), None)
        if cmd.name in ("ChangeTool", "SetTool") and target is not None \
                and target in cmm.tools and not self._declared(target):
            return "by-design", f"a change to the undeclared tool {target}", None
        cmm.last_collision = None
        try:
            code, legs = await _execute_recorded(cmm, cmd)
        except TimeoutError:
            return "cmm-refuses", "the virtual CMM did not finish it in 30 s", None
        moved = any(float(np.linalg.norm(m.end_mm - m.start_mm)) > 1e-9 for m, _, _ in legs)
        if code == 2504:
            return "crash", f"2504, hit {cmm.last_collision}", 0.0
        if code and not moved:
            return "cmm-refuses", f"{code:04d} without moving", None
        clr = self._legs_clearance(cmd.name, legs)
        done = f"{code:04d} after moving" if code else "runs"
        stop = float(self.cell.scene.safety.stop_mm)
        if clr < stop:
            return "within-stop", f"{done}, clearance {clr:.3f} mm", clr
        if clr < FAR_MM:
            return "marginal", f"{done}, clearance {clr:.3f} mm", clr
        return "clear", f"{done}, clearance {clr:.3f} mm", clr

    def _legs_clearance(self, name: str, legs: list[tuple[Any, ProbeSpec | None, str]]
                        ) -> float:
        """Least clearance of the probe and machine over executed legs (the tip is
        allowed to touch in the search and retract of a probing command)."""
        return min(self._leg_clearances(name, legs), default=math.inf)

    def _leg_clearances(self, name: str, legs: list[tuple[Any, ProbeSpec | None, str]]
                        ) -> list[float]:
        """The clearance of each executed leg that moves (see :meth:`_legs_clearance`)."""
        from cmmvision.virtualcmm.tools import NO_PROBE

        eng = self._measure
        probing = name in ("PtMeas", "ScanOnLine", "ScanOnCircle")
        out: list[float] = []
        for i, (m, probe, _) in enumerate(legs):
            spec = probe if probe is not None else NO_PROBE
            ab = (float(m.start_deg[0]), float(m.start_deg[1]))
            eng.set_probe(spec.with_head_angles(ab))
            if m.profile is not None:
                if float(np.linalg.norm(m.end_mm - m.start_mm)) <= 1e-9:
                    continue
                skip = (lambda obj, part: part == "tip") if probing and i > 0 else None
                mc = eng.check_move(m.start_mm, m.end_mm, ab, clearance=True, skip=skip)
            else:
                mc = eng.check_rotation(m.start_mm, ab,
                                        (float(m.end_deg[0]), float(m.end_deg[1])))
            out.append(float(mc.min_clearance_mm))
        return out


class _Tags:
    """Command and event tags of one connection (``00001``.., ``E0001``..)."""

    def __init__(self) -> None:
        self.cmd = 0
        self.event = 0

    def next(self, event: bool) -> str:
        if event:
            self.event += 1
            return f"E{self.event:04d}"
        self.cmd += 1
        return f"{self.cmd:05d}"


class FuzzRunner:
    """A :class:`FuzzHarness` on its own event loop in a thread, called synchronously.

    Examples
    --------
    >>> runner = FuzzRunner(demo_fuzz_cell())                      # doctest: +SKIP
    >>> result = runner.run(generate_program(RngSource(1), runner.cell))  # doctest: +SKIP
    >>> runner.close()                                             # doctest: +SKIP
    """

    def __init__(self, cell: FuzzCell | None = None) -> None:
        self.cell = cell or demo_fuzz_cell()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="fuzz-loop",
                                        daemon=True)
        self._thread.start()
        self.harness: FuzzHarness = self._call(FuzzHarness.create(self.cell))

    def _call(self, coro: Coroutine[Any, Any, T]) -> T:
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout=300)

    def run(self, program: Program, index: int = 0) -> ProgramResult:
        """Play ``program`` (blocks until it is judged)."""
        return self._call(self.harness.play(program, index))

    def realistic(self, src: Source, *, features: int = 6) -> Program:
        """A realistic inspection program (:meth:`FuzzHarness.realistic`)."""
        return self._call(self.harness.realistic(src, features=features))

    def close(self) -> None:
        """Stop the loop and release the guard."""
        self.harness.close()
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)


async def _execute_recorded(cmm: Any,
                            cmd: Any) -> tuple[int, list[tuple[Any, ProbeSpec | None, str]]]:
    """Execute one command on the virtual CMM, recording each leg it runs with the tool that
    ran it: (its error code, 0 for none; the legs).  TimeoutError after 30 s."""
    from cmmvision.ippdme.server import CommandError, Reply

    legs: list[tuple[Any, ProbeSpec | None, str]] = []
    run = cmm.run

    async def recording_run(motion: Any) -> None:
        legs.append((motion, cmm.tool.probe, cmm.tool.name))
        await run(motion)

    setattr(cmm, "run", recording_run)  # noqa: B010 - an instance attribute, undone below
    try:
        await asyncio.wait_for(cmm.execute(cmd, Reply(lambda s: None, cmd.tag, cmd.name)), 30.0)
    except CommandError as exc:
        return exc.error.code, legs
    finally:
        delattr(cmm, "run")
    return 0, legs
