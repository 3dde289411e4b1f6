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
Head angles follow docs/formats/scene.md: ``u = Rz(B) Rx(A) (0, 0, 1)`` is the
direction from the tip toward the probe body; Tool.C turns the stylus about
its own axis (no geometric effect for the straight styli modelled here).

The class is assembled from one module per concern; this module keeps the
session, information, coordinate-system and report-format commands and the
command table:

* :mod:`~cmmvision.virtualcmm.legs`: the trapezoid profile and motion legs;
* :mod:`~cmmvision.virtualcmm.tools`: tools and their parameter blocks;
* :mod:`~cmmvision.virtualcmm.state`: machine state, time, coordinate systems;
* :mod:`~cmmvision.virtualcmm.contact`: collision geometry and travel limits;
* :mod:`~cmmvision.virtualcmm.moves`: Home, GoTo, AlignTool, jogging;
* :mod:`~cmmvision.virtualcmm.probing`: PtMeas and the scans;
* :mod:`~cmmvision.virtualcmm.properties`: tool selection and tool properties.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any, Final

from cmmvision.ippdme.protocol import Command, Name, String, enum, prop
from cmmvision.ippdme.server import Reply
from cmmvision.virtualcmm.contact import ROTATION_STEP_DEG
from cmmvision.virtualcmm.legs import Motion, Trapezoid
from cmmvision.virtualcmm.probing import ProbeCommands
from cmmvision.virtualcmm.properties import ToolCommands
from cmmvision.virtualcmm.state import (
    ALL_CSYS,
    GET_ITEMS,
    SETTABLE_CSYS,
    cmd_error,
    default_machine,
    number_value,
)
from cmmvision.virtualcmm.tools import Param, ToolState

__all__ = ["Trapezoid", "Motion", "Param", "ToolState", "VirtualCMM", "default_machine",
           "ROTATION_STEP_DEG", "GET_ITEMS"]

#: Items OnPtMeasReport and OnScanReport understand.
_REPORT_ITEMS: Final = frozenset({*GET_ITEMS, "IJK", "ER", "Q"})


class VirtualCMM(ProbeCommands, ToolCommands):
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
            raise cmd_error(501, cmd)
        result = handler(self, cmd, reply)
        if asyncio.iscoroutine(result):
            await result

    # -------------------------------------------------------- simple ones
    def _get_machine_class(self, cmd: Command, reply: Reply) -> None:
        reply.data(prop("GetMachineClass", enum(self.machine_class)))

    def _get_dme_version(self, cmd: Command, reply: Reply) -> None:
        reply.data(prop("DMEVersion", self.dme_version))

    def _get_error_info(self, cmd: Command, reply: Reply) -> None:
        """GetErrorInfo(code): the table text of an error number (504 when unknown)."""
        from cmmvision.ippdme.errors import ERRORS

        code = int(number_value(cmd.args[0])) if cmd.args else -1
        entry = ERRORS.get(code)
        if entry is None:  # as NIST's server: a warning, no text
            reply.warning(cmd_error(504, cmd).error)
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
                raise cmd_error(509, cmd)
            names.append(a.path)
        self.locked = frozenset(names)

    def _no_motion(self, cmd: Command, reply: Reply) -> None:
        """Scan hints only tune scanning speed: nothing to simulate."""

    def _get(self, cmd: Command, reply: Reply) -> None:
        """Get(X(), Y(), ...): the named items of the current position, in the active csy."""
        names = []
        for a in cmd.args:
            if not isinstance(a, Name) or a.path not in GET_ITEMS or a.args:
                raise cmd_error(509, cmd)
            names.append(a.path)
        if not names:
            raise cmd_error(502, cmd)
        reply.data(*self.values(names))

    def _on_ptmeas_report(self, cmd: Command, reply: Reply) -> None:
        """OnPtMeasReport(...): the items PtMeas answers from now on."""
        self.ptmeas_format = self._report_items(cmd, _REPORT_ITEMS)

    def _on_scan_report(self, cmd: Command, reply: Reply) -> None:
        """OnScanReport(...): the items every scanned point is reported with."""
        self.scan_format = self._report_items(cmd, _REPORT_ITEMS)

    def _report_items(self, cmd: Command, allowed: frozenset[str]) -> tuple[str, ...]:
        """The item names of a report-format command (510 for an unknown or empty list)."""
        names: list[str] = []
        for a in cmd.args:
            if not isinstance(a, Name) or a.path not in allowed or a.args:
                raise cmd_error(510, cmd)
            names.append(a.path)
        if not names:
            raise cmd_error(510, cmd)
        return tuple(names)

    # ------------------------------------------------------------ csy
    def _set_coord_system(self, cmd: Command, reply: Reply) -> None:
        a = cmd.args[0] if cmd.args else None
        if not isinstance(a, Name) or a.args is not None or a.path not in SETTABLE_CSYS:
            raise cmd_error(509, cmd)
        self.csy = a.path
        self.version += 1

    def _get_coord_system(self, cmd: Command, reply: Reply) -> None:
        reply.data(prop("CoordSystem", enum(self.csy)))

    def _set_csy_transformation(self, cmd: Command, reply: Reply) -> None:
        """SetCsyTransformation(csy, X0, Y0, Z0, Theta, Psi, Phi) (see the module docstring)."""
        a = cmd.args
        if len(a) != 7 or not isinstance(a[0], Name) or a[0].path not in ALL_CSYS \
                or a[0].path == "MachineCsy":
            raise cmd_error(509, cmd)
        # the motion model's checks (finite numbers, an origin within any machine's
        # volume, theta 0..180): a non-finite origin once got in here and made every
        # later command's state unbuildable
        tf = dict(self._plan(cmd).after.transforms)[a[0].path]
        self.csy_params[a[0].path] = (*tf.origin_mm, tf.theta_deg, tf.psi_deg, tf.phi_deg)
        self.version += 1

    def _get_csy_transformation(self, cmd: Command, reply: Reply) -> None:
        a = cmd.args[0] if cmd.args else None
        if not isinstance(a, Name) or a.path not in ALL_CSYS:
            raise cmd_error(509, cmd)
        vals = self.csy_params.get(a.path, (0.0,) * 6)
        reply.data(prop("GetCsyTransformation", *vals))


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
