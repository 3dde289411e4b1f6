"""Motion commands of the virtual CMM: ``Home``, ``GoTo``, ``AlignTool``, and jogging.

What a command sweeps comes from the one motion model,
:func:`cmmvision.motion.plan` (the path check and the guard check the same
plan): its refusals are this machine's I++ errors (1008 outside the travel,
2505 head angles out of range, 1010 a zero direction, 0509 bad numbers ...),
and its steps are executed here.  Every move is checked for contacts before
it starts (:class:`~cmmvision.virtualcmm.contact.ContactChecks`); a move that
hits the scene runs up to just before the first contact (``_CRASH_STOP_MM``),
stops there and fails with **2504 Collision**, so an unguarded program
visibly crashes the machine.  Straight moves follow the ``Tool.GoToPar``
trapezoid (:class:`~cmmvision.virtualcmm.legs.Trapezoid`); a head rotation
turns the probe about the fixed head pivot in ``_ROTATE_S`` simulated
seconds, the tip swinging round.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Final

import numpy as np

from cmmvision.collision.probe import head_direction
from cmmvision.ippdme.errors import ERRORS
from cmmvision.ippdme.protocol import Command, Name, Number
from cmmvision.ippdme.server import CommandError, Reply
from cmmvision.motion import Plan, Rotation, Unpredictable, plan
from cmmvision.virtualcmm.contact import ContactChecks
from cmmvision.virtualcmm.legs import Motion
from cmmvision.virtualcmm.state import cmd_error, number_value

__all__ = ["MoveCommands"]

#: Time an indexing head needs per rotation, s (simulated).
_ROTATE_S: Final = 1.0
#: A crashed move stops this far before the first contact (mm), where it is still clear.
_CRASH_STOP_MM: Final = 0.005


class MoveCommands(ContactChecks):
    """Moves of the tip and the head, and the commands made of them (a mixin)."""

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

    async def rotate_to(self, angles: np.ndarray, cmd: Command) -> None:
        """Turn the head to ``angles`` (A, B, C) about the fixed pivot; 2504 on a collision."""
        tip, a0 = self.state()
        if np.allclose(a0, angles):
            return
        pivot = tip + self._probe_length() * head_direction(a0[:2])
        frac, hit = self.check_rotation(pivot, a0, angles)
        await self.run(Motion.rotation(pivot, self._probe_length(), a0, angles, _ROTATE_S, frac))
        if hit is not None:
            self._collided(hit, cmd)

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

    def _gotopar(self) -> tuple[float, float]:
        """The mounted tool's ``GoToPar`` speed (mm/s) and acceleration (mm/s^2)."""
        p = self.tool.params["GoToPar"]
        return p["Speed"].act, p["Accel"].act

    def _plan(self, cmd: Command) -> Plan:
        """The motion model's plan of ``cmd`` from here; its refusal as the I++ error."""
        p = plan(self.motion_state(), cmd, tools=self.tool_table())
        if not p:
            assert isinstance(p, Unpredictable)
            raise cmd_error(p.code if p.code in ERRORS else 511, cmd,
                            severity=3 if p.code == 1002 else None)
        assert isinstance(p, Plan)
        return p

    async def _home(self, cmd: Command, reply: Reply) -> None:
        """Home(): the model's path (up to the home height, then across to the home pivot)."""
        if self.moving:
            raise cmd_error(508, cmd)
        self.user_enabled = False
        p = self._plan(cmd)
        self.homed = False
        await self.run_steps(p, cmd)
        self.homed = True

    async def run_steps(self, p: Plan, cmd: Command, c_deg: float | None = None) -> None:
        """Execute the straight moves and head rotations of a plan in order (2504 on a
        collision, the machine stopping just before it)."""
        c = self.angles_deg[2] if c_deg is None else c_deg
        for step in p.steps:
            if isinstance(step, Rotation):
                await self.rotate_to(np.array([*step.end_deg, c]), cmd)
            elif step.kind == "move":
                speed, accel = self._gotopar()
                await self.move_linear(step.end_mm, cmd,
                                       speed=step.speed_mm_s or speed,
                                       accel=step.accel_mm_s2 or accel)
            else:  # pragma: no cover - probing steps are run by their commands
                raise AssertionError(f"{step.kind} step outside a probing command")

    async def _goto(self, cmd: Command, reply: Reply) -> None:
        """GoTo(X(), Y(), Z(), Tool.A(), Tool.B(), Tool.C()) in the active csy
        [S 6.3.2.12], as :func:`cmmvision.motion.plan` has it: the head turns first
        (to the indexed angles it reaches) about the fixed pivot, then the straight move."""
        self._need_homed(cmd)
        self.user_enabled = False
        p = self._plan(cmd)
        c_arg = cmd.arg("Tool.C")
        await self.run_steps(p, cmd, None if c_arg is None else c_arg.value())

    async def _align_tool(self, cmd: Command, reply: Reply) -> None:
        """AlignTool(i, j, k, alpha) or (i1, j1, k1, i2, j2, k2, alpha, beta).

        Turns the head to the indexed position nearest to the wanted probe
        direction (the model's); 1502 when that is more than ``alpha`` degrees
        off (``alpha`` 0: no check).  Answers the direction reached (and the
        second vector as given) as a bare vector list.
        """
        self._need_homed(cmd)
        self.user_enabled = False
        p = self._plan(cmd)
        await self.run_steps(p, cmd)
        reached = head_direction(p.after.head_deg)
        out = [float(x) for x in self.dir_from_machine(reached)]
        nums = [number_value(a) for a in cmd.args]
        if len(nums) == 8:
            v2 = np.array(nums[3:6])
            out += [float(x) for x in v2 / float(np.linalg.norm(v2))]
        reply.data(Name("", tuple(Number(x) for x in out)))
