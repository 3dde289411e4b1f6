"""What the guard knows about the machine, tracked from the I++ DME traffic alone.

The collision checks of a move depend on state that the measuring software
changes with ordinary commands (docs/guard.md): where the probe is,
which coordinate system its coordinates are in, which tool is mounted at
which head angles, and the probing distances of ``PtMeas``.  A
:class:`MachineState` follows that state from the lines a proxy sees:

* :meth:`MachineState.command` when a command is passed to the CMM,
* :meth:`MachineState.response` for every line the CMM sends back
  (transactions are followed by tag: ``&`` ... ``#`` / ``!`` ... ``%``;
  a command's effect is applied when its ``%`` arrives without an error),
* :meth:`MachineState.abort` when an ``AbortE`` is passed on.

Positions are kept in **machine coordinates** (``MachineCsy``, the frame of
the collision world), as the tip centre of the active tool.  Every
coordinate a client sends or receives is in the *active* coordinate system;
:meth:`MachineState.to_machine` / :meth:`MachineState.from_machine` convert
with the transformations set by ``SetCsyTransformation``.

Transformations (:class:`CsyTransform`) follow NIST's reading of spec 1.4.3
section 6.3.3.3 (used by NIST's server and confirmed by
``SetCsyTransformation.res``): ``X0, Y0, Z0`` are the machine origin in the
other system's coordinates and ``Theta, Psi, Phi`` are z-x-z Euler angles
(psi about Z, then theta about the new X, then phi about the new Z)::

    p_csy = M(theta, psi, phi) @ p_machine + (X0, Y0, Z0)
    p_machine = M.T @ (p_csy - (X0, Y0, Z0))

Each definable system's transformation is relative to ``MachineCsy``.

The position is *unknown* (:attr:`MachineState.position_known` false, with a
reason) at the start of a connection, after ``AbortE``, after a motion
command ended in an error that may have left the machine somewhere else,
after an emergency stop or another unsolicited error, during and after an
``EnableUser`` period, and after a tool change (the reference point is now
another tip).  Fresh data makes it known again: a ``Get`` answer with X, Y
and Z, an ``OnMoveReportE`` report, a ``PtMeas`` result, an ``E0000 # GoTo``
event, and the completion of a ``GoTo``, ``PtMeas`` or ``Home`` (when the
home position is known) from a known position.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cmmvision.frames import vector_angle
from cmmvision.ippdme.protocol import (
    ACK,
    DATA,
    DONE,
    ERROR,
    MOVING_COMMANDS,
    Arg,
    Command,
    EventTag,
    Name,
    Number,
    Response,
    String,
)
from cmmvision.motion import head_direction
from cmmvision.motion import state as motion
from cmmvision.motion.plan import head_angles_from_vector as _angles_of_unit
from cmmvision.motion.state import DEFINABLE_CSY, SELECTABLE_CSY, CsyTransform

#: How far an AlignTool answer's vector may be from the predicted one and still be
#: it (rad): the answer's printed digits.
_ANSWER_RAD = 1e-4

__all__ = ["CsyTransform", "ProbingDistances", "MachineState", "SELECTABLE_CSY",
           "DEFINABLE_CSY", "NO_MOTION_ERRORS", "head_angles_from_vector"]

#: Errors a server raises before any motion starts: the machine is where it was.
NO_MOTION_ERRORS = frozenset({
    1, 2, 7, 8, 501, 502, 504, 505, 506, 507, 508, 509, 510, 511, 512, 513, 514, 515,
    1007, 1008, 1010, 1011, 1012, 1502, 1503, 2000, 2002, 2500, 2505,
})

_POSITION_ITEMS = ("X", "Y", "Z")


# ------------------------------------------------------------------ transforms


_IDENTITY = CsyTransform()


def head_angles_from_vector(u: Sequence[float] | np.ndarray,
                            b_keep_deg: float = 0.0) -> tuple[float, float]:
    """Head angles ``(A, B)`` (deg) whose tip-to-body direction is ``u`` (normalised
    here); B is ``b_keep_deg`` for a vertical stylus (the head does not turn B there).

    :func:`cmmvision.motion.head_angles_from_vector`, for any non-zero vector.
    ``AlignTool(i, j, k, ...)`` points the stylus opposite to ``(i, j, k)``, so
    ``u = (i, j, k)`` normalised.

    Raises
    ------
    ValueError
        For a zero or non-finite vector.
    """
    v = np.asarray(u, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n == 0.0:
        raise ValueError(f"need a non-zero direction, got {v}")
    return _angles_of_unit(v / n, b_keep_deg)


# ------------------------------------------------------------------- probing


@dataclass(frozen=True)
class ProbingDistances:
    """The active tool's ``PtMeasPar`` distances (mm); ``None`` while unknown."""

    approach_mm: float | None = None
    search_mm: float | None = None
    retract_mm: float | None = None

    @property
    def known(self) -> bool:
        return None not in (self.approach_mm, self.search_mm, self.retract_mm)


# ---------------------------------------------------------------- the state


@dataclass
class _Txn:
    command: Command
    errors: list[tuple[int, int]] = field(default_factory=list)  # (severity, code)
    data: list[Response] = field(default_factory=list)
    #: machine-frame target of a checked move (set by the guard), or None
    target_mm: np.ndarray | None = None
    head_angles_deg: tuple[float, float] | None = None


def _num(a: Arg | None) -> float | None:
    if isinstance(a, Name) and a.args is not None and len(a.args) == 1 and isinstance(
            a.args[0], Number):
        return a.args[0].value
    if isinstance(a, Number):
        return a.value
    return None


def _string_arg(cmd: Command) -> str | None:
    for a in cmd.args:
        if isinstance(a, String):
            return a.value
    return None


def _items(args: Iterable[Arg]) -> dict[str, Name]:
    out: dict[str, Name] = {}
    for a in args:
        if isinstance(a, Name) and a.path not in out:
            out[a.path] = a
    return out


class MachineState:
    """The machine state a collision check depends on, followed from the traffic.

    Parameters
    ----------
    home_tip_mm : array_like, shape (3,), mm, optional
        Tip centre at ``Home`` in machine coordinates (from the machine model).
        Without it, the position after ``Home`` is unknown until reported.
    head_angles_deg : (A, B), deg
        Head angles assumed until the traffic tells otherwise.
    probe_length_mm : float, optional
        Tip centre to head pivot: a head rotation (``AlignTool``) swings the tip
        about the pivot.  Without it the position after a rotation is the
        guard's prediction, or unknown.
    known : bool
        Start from the defaults (``MachineCsy``, unseen transformations the
        identity, the given head angles).  ``False`` (the guard): nothing about
        the machine is assumed; the active coordinate system, its
        transformation, the tool and the head angles are unknown
        (:meth:`missing`) until the traffic (or the guard's own queries) tells
        them, and again after each ``StartSession`` (which restores the
        previous session's tool and coordinate system [S 6.3.1.1]).  A
        position answer while the coordinate system or its transformation is
        unknown cannot be converted and is ignored.

    Attributes
    ----------
    csy : str or None
        The active coordinate system (None: not known).
    transforms : dict of str to CsyTransform
        The transformations seen (with ``known=False`` the others are unknown).
    head_known : bool
        Whether :attr:`head_angles_deg` are the machine's (not an assumption).
    tool : str or None
        The active tool's name (``None``: not known).
    head_angles_deg : tuple of float
    probing : ProbingDistances
    ptmeas_report, scan_report : tuple of str
        Item names of ``OnPtMeasReport`` / ``OnScanReport``.
    daemons : dict of str to tuple of str
        Running ``OnMoveReportE`` daemons (E tag -> reported items).
    in_session, homed, user_enabled, server_error : bool or None
    locked_axes : frozenset of str
    """

    def __init__(self, *, home_tip_mm: Sequence[float] | np.ndarray | None = None,
                 head_angles_deg: Sequence[float] = (0.0, 0.0),
                 probe_length_mm: float | None = None, known: bool = True) -> None:
        self.assume_defaults = bool(known)
        self.probe_length_mm = None if probe_length_mm is None else float(probe_length_mm)
        self.home_tip_mm = None if home_tip_mm is None else np.asarray(
            home_tip_mm, dtype=np.float64).reshape(3).copy()
        self._position: np.ndarray | None = None
        self.position_source = ""
        self.unknown_reason = "no position seen yet on this connection"
        self.csy: str | None = "MachineCsy" if known else None
        self.transforms: dict[str, CsyTransform] = {}
        self.head_known = bool(known)
        self.tool: str | None = None
        self.found_tool: str | None = None
        self.head_angles_deg: tuple[float, float] = (float(head_angles_deg[0]),
                                                     float(head_angles_deg[1]))
        self.probing = ProbingDistances()
        self.ptmeas_report: tuple[str, ...] = ("X", "Y", "Z")
        self.scan_report: tuple[str, ...] = ("X", "Y", "Z", "Q")
        self.daemons: dict[str, tuple[str, ...]] = {}
        self.in_session = False
        self.homed: bool | None = None
        self.user_enabled = False
        self.server_error = False
        self.locked_axes: frozenset[str] = frozenset()
        self.change_tool_actions: dict[str, tuple[str, np.ndarray | None]] = {}
        self.last_error: tuple[int, int, str] | None = None
        self._open: dict[str, _Txn] = {}

    # ------------------------------------------------------------ position
    @property
    def moving(self) -> bool:
        """Whether a command that can move the machine is still open at the CMM."""
        return any(t.command.name in MOVING_COMMANDS for t in self._open.values())

    @property
    def position_known(self) -> bool:
        return self._position is not None

    @property
    def position_mm(self) -> np.ndarray | None:
        """Tip centre in machine coordinates, shape (3,), or ``None`` while unknown."""
        return None if self._position is None else self._position.copy()

    def set_position(self, p_mm: Sequence[float] | np.ndarray, source: str) -> None:
        """Record a fresh machine-frame position (``source`` names where it came from)."""
        p = np.asarray(p_mm, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(p)):
            return
        self._position = p.copy()
        self.position_source = source
        self.unknown_reason = ""

    def forget_position(self, reason: str) -> None:
        """Mark the position unknown (fail closed until fresh data arrives)."""
        self._position = None
        self.position_source = ""
        self.unknown_reason = reason

    def forget_pose(self, reason: str) -> None:
        """The machine may have stopped or been moved anywhere (AbortE, a motion
        error, an emergency stop, the operator): the position and (``known=False``)
        the head angles are unknown, a head rotation may have stopped half-way."""
        self.forget_position(reason)
        if not self.assume_defaults:
            self.head_known = False

    def transform(self, csy: str | None = None) -> CsyTransform:
        """The transformation of ``csy`` (default the active one); identity for MachineCsy.

        Raises
        ------
        ValueError
            When the coordinate system or its transformation is not known
            (``known=False`` and not yet seen).
        """
        name = self.csy if csy is None else csy
        if name == "MachineCsy":
            return _IDENTITY
        if name is None:
            raise ValueError("the active coordinate system is not known")
        t = self.transforms.get(name)
        if t is None:
            if not self.assume_defaults:
                raise ValueError(f"the transformation of {name} is not known")
            return _IDENTITY
        return t

    def frame_known(self) -> bool:
        """Whether the active coordinate system and its transformation are known."""
        return self.csy is not None and (self.csy == "MachineCsy" or self.assume_defaults
                                         or self.csy in self.transforms)

    def missing(self) -> list[str]:
        """What a move's check needs and the state does not know, in the order to ask:
        ``'csy'`` (the active system), ``'transform'`` (its transformation),
        ``'tool'`` (the active tool's name), ``'head'`` (the head angles).  The
        position is followed separately (:attr:`position_known`)."""
        out = []
        if self.csy is None:
            out.append("csy")
        elif not self.frame_known():
            out.append("transform")
        if self.tool is None and not self.assume_defaults:
            out.append("tool")
        if not self.head_known:
            out.append("head")
        return out

    def forget_machine(self, reason: str) -> None:
        """Forget everything the guard must read from the machine (a new session, a
        new CMM connection): csy, transformations, tool, head angles, position."""
        if self.assume_defaults:
            self.forget_position(reason)
            return
        self.csy = None
        self.transforms = {}
        self.tool = None
        self.head_known = False
        self.probing = ProbingDistances()
        self.forget_position(reason)

    def to_machine(self, p_mm: Sequence[float] | np.ndarray) -> np.ndarray:
        """Active-system point to machine coordinates."""
        return self.transform().to_machine(p_mm)

    def from_machine(self, p_mm: Sequence[float] | np.ndarray) -> np.ndarray:
        """Machine point to the active system."""
        return self.transform().from_machine(p_mm)

    def position_active_mm(self) -> np.ndarray | None:
        """The position in the active coordinate system, or None."""
        return None if self._position is None else self.from_machine(self._position)

    def goto_target(self, cmd: Command) -> tuple[np.ndarray | None, tuple[float, float]]:
        """Machine-frame tip target and head angles of a ``GoTo`` (axes not named, and
        axes locked by ``LockAxis``, keep their value).

        Returns ``(None, angles)`` when an axis is missing and the position is unknown.
        """
        items = _items(cmd.args)
        ab = list(self.head_angles_deg)
        for k, key in enumerate(("Tool.A", "Tool.B")):
            v = _num(items.get(key))
            if v is not None:
                ab[k] = v
        # locked axes silently stay where they are [S 13.4]
        given = [None if axis in self.locked_axes else _num(items.get(axis))
                 for axis in _POSITION_ITEMS]
        cur = self.position_active_mm()
        if cur is None:
            if any(v is None for v in given):
                return None, (ab[0], ab[1])
            cur = np.zeros(3)
        target = np.array([cur[i] if v is None else v for i, v in enumerate(given)])
        return self.to_machine(target), (ab[0], ab[1])

    def ptmeas_point(self, cmd: Command) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Nominal point (machine frame) and IJK (machine frame, or None) of a ``PtMeas``."""
        items = _items(cmd.args)
        given = [_num(items.get(axis)) for axis in _POSITION_ITEMS]
        cur = self.position_active_mm()
        if cur is None and any(v is None for v in given):
            return None, None
        base = np.zeros(3) if cur is None else cur
        p = np.array([base[i] if v is None else v for i, v in enumerate(given)])
        ijk_item = items.get("IJK")
        ijk = None
        if ijk_item is not None and ijk_item.args is not None:
            try:
                ijk = self.transform().direction_to_machine(np.array(ijk_item.numbers()))
            except ValueError:
                ijk = None
        return self.to_machine(p), ijk

    # ------------------------------------------------------------- traffic
    def command(self, cmd: Command, *, target_mm: np.ndarray | None = None,
                head_angles_deg: tuple[float, float] | None = None) -> None:
        """A command passed on to the CMM (``target_mm``: the guard's predicted end)."""
        self._open[cmd.tag] = _Txn(cmd, target_mm=None if target_mm is None else
                                   np.asarray(target_mm, dtype=np.float64).copy(),
                                   head_angles_deg=head_angles_deg)
        if cmd.name == "EnableUser":
            # the operator may move the machine as soon as the server accepts it
            self.forget_pose("EnableUser: the operator may move the machine")

    def abort(self) -> None:
        """An ``AbortE`` was passed on: motion stops somewhere unknown, and the server
        is in its error state at once (until ``ClearAllErrors``)."""
        self.forget_pose("AbortE: the machine stopped somewhere unknown")
        if self.in_session:
            self.server_error = True

    def response(self, resp: Response) -> None:
        """One line from the CMM."""
        if resp.tag == "E0000":
            self._unsolicited(resp)
            return
        txn = self._open.get(resp.tag)
        if resp.kind == ACK:
            return
        if resp.kind == ERROR:
            err = resp.error
            if err is not None:
                self.last_error = (err.severity, err.code, err.text)
                if err.severity >= 2 and self.in_session:
                    self.server_error = True
                if txn is not None:
                    txn.errors.append((err.severity, err.code))
            return
        if resp.kind == DATA:
            if txn is not None:
                txn.data.append(resp)
                self._data(txn, resp)
            elif resp.tag in self.daemons:
                self._report(resp)
            return
        if resp.kind == DONE and txn is not None:
            del self._open[resp.tag]
            try:
                self._done(txn)
            except ValueError as exc:  # coordinates in a system not known (yet)
                self.forget_position(f"{txn.command.name} completed: {exc}")

    # --------------------------------------------------------- data lines
    def _update_from_items(self, items: dict[str, Name], source: str) -> None:
        a, b = _num(items.get("Tool.A")), _num(items.get("Tool.B"))
        if a is not None or b is not None:
            self.head_angles_deg = (self.head_angles_deg[0] if a is None else a,
                                    self.head_angles_deg[1] if b is None else b)
            if a is not None and b is not None:
                self.head_known = True
        if not self.frame_known():
            return  # coordinates in a system the guard does not know: not usable
        vals = [_num(items.get(axis)) for axis in _POSITION_ITEMS]
        if all(v is not None for v in vals):
            self.set_position(self.to_machine(np.array(vals, dtype=np.float64)), source)
        elif any(v is not None for v in vals) and self._position is not None:
            cur = self.from_machine(self._position)
            p = np.array([cur[i] if v is None else v for i, v in enumerate(vals)])
            self.set_position(self.to_machine(p), source)

    def _report(self, resp: Response) -> None:
        if self.user_enabled:
            # reports during a user-enabled period are positions, but the operator may
            # move on at once; keep them as the latest known position anyway
            pass
        self._update_from_items(_items(resp.items), "OnMoveReportE")

    def _data(self, txn: _Txn, resp: Response) -> None:
        name = txn.command.name
        items = _items(resp.items)
        if name == "Get":
            self._update_from_items(items, "Get")
        elif name in ("GetProp", "GetPropE"):
            self._props(items)
        elif name in ("IsHomed", "GetXtdErrStatus"):
            v = _num(items.get("IsHomed"))
            if v is not None:
                self.homed = bool(v)
            u = _num(items.get("IsUserEnabled"))
            if u is not None:
                self.user_enabled = bool(u)
        elif name == "IsUserEnabled":
            u = _num(items.get("IsUserEnabled"))
            if u is not None:
                self.user_enabled = bool(u)
        elif name == "GetCoordSystem":
            cs = items.get("CoordSystem")
            if cs is not None and cs.args and isinstance(cs.args[0], Name):
                self.csy = cs.args[0].path
        elif name == "GetCsyTransformation":
            self._csy_answer(txn.command, resp)
        elif name == "GetChangeToolAction":
            self._change_tool_action(txn.command, items)
        elif name == "AlignTool":
            nums = [a.value for a in resp.items if isinstance(a, Number)]
            if not nums and resp.items and isinstance(resp.items[0], Name):
                try:
                    nums = list(resp.items[0].numbers())
                except ValueError:
                    nums = []
            if len(nums) >= 3:
                try:
                    uvec = self.transform().direction_to_machine(np.array(nums[:3]))
                    keep = (txn.head_angles_deg or self.head_angles_deg)[1]
                    ab = head_angles_from_vector(uvec, keep)
                    pred = txn.head_angles_deg
                    # the answer is printed to a few digits: where it agrees with the
                    # model's angles (and their target), keep those (A 114.99998 for
                    # 115 put the pivot 0.00002 mm past the travel: a false 1008)
                    if pred is None or vector_angle(
                            head_direction(ab), head_direction(pred)) > _ANSWER_RAD:
                        txn.head_angles_deg = ab
                except ValueError:
                    pass
        elif name == "OnMoveReportE":
            pass  # the daemon's reports come after its %, handled by _report

    def _props(self, items: dict[str, Name]) -> None:
        probing = self.probing
        name_item = items.get("Tool.Name")
        if name_item is not None and name_item.args and isinstance(name_item.args[0], String):
            self.tool = name_item.args[0].value
        align = items.get("Tool.Alignment")
        if align is not None and self.frame_known():
            try:
                u = self.transform().direction_to_machine(np.array(align.numbers()[:3]))
                if len(align.numbers()) == 3:
                    self.head_angles_deg = head_angles_from_vector(u, self.head_angles_deg[1])
                    self.head_known = True
            except ValueError:
                pass
        for path, item in items.items():
            key = path[:-4] if path.endswith(".Act") else path
            if not key.startswith("Tool.PtMeasPar."):
                continue
            v = _num(item)
            if v is None:
                continue
            field_name = key[len("Tool.PtMeasPar."):]
            if field_name == "Approach":
                probing = ProbingDistances(v, probing.search_mm, probing.retract_mm)
            elif field_name == "Search":
                probing = ProbingDistances(probing.approach_mm, v, probing.retract_mm)
            elif field_name == "Retract":
                probing = ProbingDistances(probing.approach_mm, probing.search_mm, v)
        self.probing = probing

    def _csy_answer(self, cmd: Command, resp: Response) -> None:
        csy = cmd.args[0].path if cmd.args and isinstance(cmd.args[0], Name) else None
        item = resp.items[0] if resp.items else None
        if csy is None or not isinstance(item, Name) or item.args is None:
            return
        try:
            v = item.numbers()
        except ValueError:
            return
        if len(v) == 6:
            self.transforms[csy] = CsyTransform((v[0], v[1], v[2]), v[3], v[4], v[5])

    def _change_tool_action(self, cmd: Command, items: dict[str, Name]) -> None:
        tool = _string_arg(cmd)
        act = items.get("ChangeToolAction")
        if tool is None or act is None or not act.args:
            return
        kind = act.args[0].path if isinstance(act.args[0], Name) else ""
        sub = _items(act.args[1:])
        xyz = [_num(sub.get(axis)) for axis in _POSITION_ITEMS]
        point = None
        if all(v is not None for v in xyz) and self.frame_known():
            point = self.to_machine(np.array(xyz, dtype=np.float64))
        self.change_tool_actions[tool] = (kind, point)

    def _unsolicited(self, resp: Response) -> None:
        if resp.kind == ERROR:
            err = resp.error
            if err is not None:
                self.last_error = (err.severity, err.code, err.text)
                if err.severity >= 2:
                    self.server_error = True
                    self.forget_pose(f"unsolicited error {err.code:04d} ({err.text})")
            return
        if resp.kind != DATA or not resp.items or not isinstance(resp.items[0], Name):
            return
        ev = resp.items[0]
        sub = _items(ev.args or ())
        if ev.path == "GoTo":
            self._update_from_items(sub, "E0000 GoTo")
        elif ev.path == "PtMeas":
            self._update_from_items(sub, "E0000 PtMeas")
        elif ev.path == "ChangeTool":
            name = next((a.value for a in ev.args or () if isinstance(a, String)), None)
            self._tool_changed(name, "the server changed the tool")
        elif ev.path == "SetProp":
            self._props(sub)

    # -------------------------------------------------------- completions
    def _tool_changed(self, name: str | None, why: str) -> None:
        self.tool = name
        self.probing = ProbingDistances()
        if not self.assume_defaults:
            self.head_known = False  # a change may turn the head (ChangeToolAction Rotate)
        self.forget_position(f"{why}: the reference point is another tip")

    def _done(self, txn: _Txn) -> None:
        """A transaction completed (``%``): what it did to the machine, by command.

        A moving command implies DisableUser; a command that ended with an error of
        class 2 or more changed nothing but, if it could have moved, the pose; the
        others go to their handler (:data:`_DONE`), and a moving command without one
        leaves the machine at an unreported position.
        """
        name = txn.command.name
        severe = [code for sev, code in txn.errors if sev >= 2]
        if _disables_user(name):
            self.user_enabled = False  # implied DisableUser
        if severe:
            if name == "StartSession" or name == "EndSession":
                return
            if any(code not in NO_MOTION_ERRORS for code in severe) and _moves(name):
                self.forget_pose(f"{name} ended with error {severe[0]:04d}")
            return
        handler = _DONE.get(name)
        if handler is not None:
            handler(self, txn)
        elif _moves(name):
            # scans, ReQualify, part moves: the end position is not predictable
            self.forget_position(f"{name} moved the machine to an unreported position")

    # the handlers of _done, one per command (the table _DONE below the class)
    def _start_session_done(self, txn: _Txn) -> None:
        # the server restores the previous session's tool and csy [S 6.3.1.1]
        self.forget_machine("StartSession: tool and coordinate system as the CMM has them")
        self.in_session = True
        self.server_error = False
        self.ptmeas_report = ("X", "Y", "Z")
        self.scan_report = ("X", "Y", "Z", "Q")
        self.daemons.clear()
        self.locked_axes = frozenset()

    def _end_session_done(self, txn: _Txn) -> None:
        self.in_session = False
        self.daemons.clear()

    def _clear_errors_done(self, txn: _Txn) -> None:
        self.server_error = False

    def _home_done(self, txn: _Txn) -> None:
        self.homed = True
        if txn.target_mm is not None:
            self.set_position(txn.target_mm, "Home")
        elif self.home_tip_mm is not None:
            self.set_position(self.home_tip_mm, "Home")
        else:
            self.forget_position("homed, but the home position is not known")

    def _goto_done(self, txn: _Txn) -> None:
        if txn.head_angles_deg is not None:
            self.head_angles_deg = txn.head_angles_deg
        if txn.target_mm is not None:
            self.set_position(txn.target_mm, "GoTo target")
            return
        target, ab = self.goto_target(txn.command)
        self.head_angles_deg = ab
        if target is not None:
            self.set_position(target, "GoTo target")

    def _align_tool_done(self, txn: _Txn) -> None:
        self._rotated(txn.head_angles_deg, txn.target_mm)

    def _tool_done(self, txn: _Txn) -> None:
        self._tool_changed(_string_arg(txn.command), txn.command.name)

    def _find_tool_done(self, txn: _Txn) -> None:
        self.found_tool = _string_arg(txn.command)

    def _set_coord_system_done(self, txn: _Txn) -> None:
        args = txn.command.args
        if args and isinstance(args[0], Name):
            self.csy = args[0].path

    def _set_csy_done(self, txn: _Txn) -> None:
        self._set_csy(txn.command)

    def _set_prop_done(self, txn: _Txn) -> None:
        items = _items(txn.command.args)
        if any(sev < 2 for sev, _ in txn.errors):
            # a value was clamped: which one is not said; forget the probing ones set
            for path in items:
                key = path[:-4] if path.endswith(".Act") else path
                if key.startswith("Tool.PtMeasPar."):
                    self.probing = ProbingDistances()
        else:
            self._props(items)

    def _ptmeas_report_done(self, txn: _Txn) -> None:
        self.ptmeas_report = _names(txn.command.args)

    def _scan_report_done(self, txn: _Txn) -> None:
        self.scan_report = _names(txn.command.args)

    def _move_report_done(self, txn: _Txn) -> None:
        self.daemons[txn.command.tag] = _names(txn.command.args)

    def _stop_daemon_done(self, txn: _Txn) -> None:
        for a in txn.command.args:
            if isinstance(a, EventTag):
                self.daemons.pop(a.tag, None)

    def _stop_all_daemons_done(self, txn: _Txn) -> None:
        self.daemons.clear()

    def _enable_user_done(self, txn: _Txn) -> None:
        self.user_enabled = True
        self.forget_pose("EnableUser: the operator may move the machine")

    def _disable_user_done(self, txn: _Txn) -> None:
        self.user_enabled = False

    def _lock_axis_done(self, txn: _Txn) -> None:
        self.locked_axes = frozenset(_names(txn.command.args))

    def _abort_done(self, txn: _Txn) -> None:
        self.server_error = True
        self.forget_pose("AbortE: the machine stopped somewhere unknown")

    def _rotated(self, angles: tuple[float, float] | None, target_mm: np.ndarray | None) -> None:
        """The head turned about its pivot to ``angles``: the tip swung round."""
        if angles is None:
            self.forget_position("head rotated to unknown angles")
            self.head_known = self.assume_defaults
            return
        old = self.head_angles_deg
        was_known = self.head_known
        self.head_angles_deg = angles
        self.head_known = True
        if not was_known:
            self.forget_position("head rotated from unknown angles")
            return
        if target_mm is not None:
            # the motion model's end, with the active tool's length (the tracker's own
            # probe_length_mm is the scene probe's: wrong after a tool change)
            self.set_position(target_mm, "head rotation (predicted)")
        elif self._position is not None and self.probe_length_mm is not None:
            from cmmvision.collision.probe import head_direction

            pivot = self._position + self.probe_length_mm * head_direction(old)
            self.set_position(pivot - self.probe_length_mm * head_direction(angles),
                              "head rotation")
        else:
            self.forget_position("head rotated: the tip moved")

    def _set_csy(self, cmd: Command) -> None:
        if len(cmd.args) != 7 or not isinstance(cmd.args[0], Name):
            return
        nums = [_num(a) for a in cmd.args[1:]]
        if any(v is None for v in nums):
            return
        v = [float(x) for x in nums if x is not None]
        self.transforms[cmd.args[0].path] = CsyTransform((v[0], v[1], v[2]), v[3],
                                                         v[4] % 360.0, v[5] % 360.0)

    def _ptmeas_done(self, txn: _Txn) -> None:
        """After PtMeas the tip is at the retract point of the measured contact.

        The reported X, Y, Z (when the report format has all three) are the tip
        centre at contact; the retract goes from there along n by ``Retract``,
        or back to the approach point when ``Retract < 0`` [S 6.3.2.13].  Without
        a full position in the report, the guard's prediction (``target_mm``) is
        used; without either the position becomes unknown.
        """
        start = self._position
        point, ijk = self.ptmeas_point(txn.command)
        contact = None
        for resp in txn.data:
            items = _items(resp.items)
            vals = [_num(items.get(axis)) for axis in _POSITION_ITEMS]
            if all(v is not None for v in vals):
                contact = self.to_machine(np.array(vals, dtype=np.float64))
            a, b = _num(items.get("Tool.A")), _num(items.get("Tool.B"))
            if a is not None or b is not None:
                self.head_angles_deg = (self.head_angles_deg[0] if a is None else a,
                                        self.head_angles_deg[1] if b is None else b)
        n = ijk
        if n is None and start is not None and point is not None:
            n = start - point
        d = self.probing
        ok_n = n is not None and float(np.linalg.norm(n)) > 1e-12
        if contact is not None and ok_n and d.known:
            assert n is not None and d.retract_mm is not None
            n = n / float(np.linalg.norm(n))
            if d.retract_mm >= 0:
                self.set_position(contact + d.retract_mm * n, "PtMeas result + retract")
                return
        if txn.target_mm is not None:
            self.set_position(txn.target_mm, "PtMeas retract (predicted)")
        elif contact is not None:
            self.set_position(contact, "PtMeas contact")
        else:
            self.forget_position("PtMeas result without a position")

    # --------------------------------------------------------------- model
    def motion_state(self, *, probe: Any, travel: motion.Travel | None = None,
                     home_pivot_mm: Sequence[float] | None = None,
                     head: motion.Head | None = None) -> motion.MachineState:
        """The frozen state :func:`cmmvision.motion.plan` plans from, as far as the traffic
        has told it: what is not known stays None (the plan then says what it needs).

        Parameters
        ----------
        probe : ProbeSpec or None
            The active tool's geometry (None: not known).
        travel, home_pivot_mm, head
            The machine's (from the scene).
        """
        p = self._position
        d = self.probing
        actions = tuple((tool, kind, None if pt is None else (float(pt[0]), float(pt[1]),
                                                               float(pt[2])))
                        for tool, (kind, pt) in self.change_tool_actions.items())
        return motion.MachineState(
            tip_mm=None if p is None else (float(p[0]), float(p[1]), float(p[2])),
            head_deg=self.head_angles_deg, head=head or motion.Head(), tool=self.tool,
            probe=probe, csy=self.csy, transforms=self._known_transforms(),
            ptmeas=motion.ProbingPar(d.approach_mm, d.search_mm, d.retract_mm),
            travel=travel, home_pivot_mm=None if home_pivot_mm is None else tuple(
                float(v) for v in home_pivot_mm),  # type: ignore[arg-type]
            locked_axes=frozenset(a for a in self.locked_axes if a in ("X", "Y", "Z")),
            change_actions=actions)

    def _known_transforms(self) -> tuple[tuple[str, CsyTransform], ...]:
        out = tuple(self.transforms.items())
        csy = self.csy
        if self.assume_defaults and csy is not None and csy != "MachineCsy" \
                and csy not in self.transforms:
            out = (*out, (csy, _IDENTITY))  # the old default: not seen is identity
        return out

    # ---------------------------------------------------------------- info
    def snapshot(self) -> dict[str, Any]:
        """A JSON-ready summary (for the decision log and ``Guard.stats``)."""
        p = self._position
        return {
            "position_mm": None if p is None else [round(float(x), 4) for x in p],
            "position_source": self.position_source,
            "unknown_reason": self.unknown_reason or None,
            "csy": self.csy,
            "tool": self.tool,
            "head_angles_deg": [round(x, 4) for x in self.head_angles_deg],
            "head_known": self.head_known,
            "probing_mm": [self.probing.approach_mm, self.probing.search_mm,
                           self.probing.retract_mm],
            "in_session": self.in_session,
            "homed": self.homed,
            "user_enabled": self.user_enabled,
            "server_error": self.server_error,
        }


#: What a completed command did, by name (:meth:`MachineState._done`).
_DONE: dict[str, Callable[[MachineState, _Txn], None]] = {
    "StartSession": MachineState._start_session_done,
    "EndSession": MachineState._end_session_done,
    "ClearAllErrors": MachineState._clear_errors_done,
    "Home": MachineState._home_done,
    "GoTo": MachineState._goto_done,
    "PtMeas": MachineState._ptmeas_done,
    "AlignTool": MachineState._align_tool_done,
    "ChangeTool": MachineState._tool_done,
    "SetTool": MachineState._tool_done,
    "FindTool": MachineState._find_tool_done,
    "SetCoordSystem": MachineState._set_coord_system_done,
    "SetCsyTransformation": MachineState._set_csy_done,
    "SetProp": MachineState._set_prop_done,
    "OnPtMeasReport": MachineState._ptmeas_report_done,
    "OnScanReport": MachineState._scan_report_done,
    "OnMoveReportE": MachineState._move_report_done,
    "StopDaemon": MachineState._stop_daemon_done,
    "StopAllDaemons": MachineState._stop_all_daemons_done,
    "EnableUser": MachineState._enable_user_done,
    "DisableUser": MachineState._disable_user_done,
    "LockAxis": MachineState._lock_axis_done,
    "AbortE": MachineState._abort_done,
}


def _names(args: Iterable[Arg]) -> tuple[str, ...]:
    """The paths of the name arguments (``X(), Y(), Tool.A()`` -> ``("X", "Y", "Tool.A")``)."""
    return tuple(a.path for a in args if isinstance(a, Name))


def _disables_user(name: str) -> bool:
    """Whether a command implies DisableUser (it moves the machine, or may)."""
    return (name in ("GoTo", "PtMeas", "Home", "ChangeTool", "AlignTool", "ReQualify",
                     "AlignPart", "CenterPart", "TiltPart", "TiltCenterPart")
            or (name.startswith("Scan") and not name.endswith("Hint")))


def _moves(name: str) -> bool:
    from cmmvision.ippdme.protocol import MOVING_COMMANDS

    return name in MOVING_COMMANDS
