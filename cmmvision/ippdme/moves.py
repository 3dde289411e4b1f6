"""Motion commands of the virtual CMM: ``Home``, ``GoTo``, ``AlignTool``, and jogging.

Every move is checked for contacts before it starts
(:class:`~cmmvision.ippdme.contact.ContactChecks`); a move that hits the
scene runs up to just before the first contact (``_CRASH_STOP_MM``), stops
there and fails with **2504 Collision**, so an unguarded program visibly
crashes the machine.  Straight moves follow the ``Tool.GoToPar`` trapezoid
(:class:`~cmmvision.ippdme.motion.Trapezoid`); a head rotation
(``GoTo(Tool.A/B)``, ``AlignTool``) turns the probe about the fixed head
pivot in ``_ROTATE_S`` simulated seconds, the tip swinging round.  ``Home``
raises Z to the home height, then moves in X/Y.  Targets whose pivot is
outside the travel are refused before moving (1008, as NIST's server does).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Final

import numpy as np

from cmmvision.collision.probe import head_direction
from cmmvision.frames import vector_angle
from cmmvision.ippdme.cmm_state import cmd_error, number_value, unit_vector
from cmmvision.ippdme.contact import ContactChecks
from cmmvision.ippdme.motion import Motion
from cmmvision.ippdme.protocol import Command, Name, Number
from cmmvision.ippdme.server import CommandError, Reply

__all__ = ["MoveCommands"]

#: Time an indexing head needs per rotation, s (simulated).
_ROTATE_S: Final = 1.0
#: A crashed move stops this far before the first contact (mm), where it is still clear.
_CRASH_STOP_MM: Final = 0.005
#: Head angle ranges (A, B) and the indexing step of the head, deg.
_A_RANGE_DEG: Final = (0.0, 115.0)
_B_RANGE_DEG: Final = (-180.0, 180.0)
_INDEX_STEP_DEG: Final = 7.5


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

    def _check_angles(self, angles: np.ndarray, cmd: Command) -> None:
        """Refuse (2505) head angles outside the head's A and B ranges."""
        a, b = angles[0], angles[1]
        if not (_A_RANGE_DEG[0] - 1e-9 <= a <= _A_RANGE_DEG[1] + 1e-9
                and _B_RANGE_DEG[0] - 1e-9 <= b <= _B_RANGE_DEG[1] + 1e-9):
            raise cmd_error(2505, cmd)

    async def _home(self, cmd: Command, reply: Reply) -> None:
        """Home(): up to the home height (or stay higher), then across to the home pivot."""
        if self.moving:
            raise cmd_error(508, cmd)
        self.user_enabled = False
        speed, accel = self._gotopar()
        tip, ang = self.state()
        home_tip = self.home_pivot_mm - self._probe_length() * head_direction(ang[:2])
        up = np.array([tip[0], tip[1], max(tip[2], home_tip[2])])
        self.homed = False
        await self.move_linear(up, cmd, speed=speed, accel=accel)
        await self.move_linear(home_tip, cmd, speed=speed, accel=accel)
        self.homed = True

    async def _goto(self, cmd: Command, reply: Reply) -> None:
        """GoTo(X(), Y(), Z(), Tool.A(), Tool.B(), Tool.C()) in the active csy [S 6.3.2.12]."""
        self._need_homed(cmd)
        self.user_enabled = False
        tip, ang = self.state()
        new_ang = ang.copy()
        named: dict[int, float] = {}
        seen: set[str] = set()
        for a in cmd.args:
            if not isinstance(a, Name) or a.path in seen:
                raise cmd_error(509, cmd)
            seen.add(a.path)
            try:
                v = a.value()
            except ValueError:
                raise cmd_error(509, cmd) from None
            if a.path in ("X", "Y", "Z"):
                if a.path not in self.locked:  # locked axes silently stay [S 13.4]
                    named["XYZ".index(a.path)] = v
            elif a.path in ("Tool.A", "Tool.B", "Tool.C"):
                new_ang["ABC".index(a.path[-1])] = v
            elif a.path == "R":
                if v != 0.0:
                    raise cmd_error(1002, cmd, severity=3)
            else:
                raise cmd_error(509, cmd)
        if not seen:
            raise cmd_error(502, cmd)
        self._check_angles(new_ang, cmd)
        # the head turns first about the fixed pivot (the axes do not move, so the
        # tool point swings round); then the straight move to the named axes, the
        # others keeping their values after the rotation
        pivot = tip + self._probe_length() * head_direction(ang[:2])
        turned = pivot - self._probe_length() * head_direction(new_ang[:2])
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
        """AlignTool(i, j, k, alpha) or (i1, j1, k1, i2, j2, k2, alpha, beta).

        Turns the head to the indexed position (``_INDEX_STEP_DEG``) nearest to
        the wanted probe direction; 1502 when that is more than ``alpha``
        degrees off (``alpha`` 0: no check).  Answers the direction reached
        (and the second vector as given) as a bare vector list.
        """
        self._need_homed(cmd)
        self.user_enabled = False
        try:
            nums = [number_value(a) for a in cmd.args]
        except ValueError:
            raise cmd_error(509, cmd) from None
        if len(nums) not in (4, 8):
            raise cmd_error(502, cmd)
        v1 = unit_vector(np.array(nums[:3]))
        v2 = unit_vector(np.array(nums[3:6])) if len(nums) == 8 else None
        if v1 is None or (len(nums) == 8 and v2 is None):
            raise cmd_error(1010, cmd)
        for vec in (nums[:3], nums[3:6] if len(nums) == 8 else None):
            if vec is not None and abs(math.sqrt(sum(x * x for x in vec)) - 1.0) > 1e-6:
                raise cmd_error(502, cmd)  # NIST: the vectors must be unit vectors
        alpha = nums[3] if len(nums) == 4 else nums[6]
        u = self.dir_to_machine(v1)
        a_deg = math.degrees(math.atan2(math.hypot(u[0], u[1]), u[2]))
        # below 1e-6 deg the stylus is vertical and B is rounding noise: keep it
        b_deg = math.degrees(math.atan2(u[0], -u[1])) if a_deg > 1e-6 else self.angles_deg[1]
        a_deg = min(max(round(a_deg / _INDEX_STEP_DEG) * _INDEX_STEP_DEG, _A_RANGE_DEG[0]),
                    _A_RANGE_DEG[1])
        b_deg = round(b_deg / _INDEX_STEP_DEG) * _INDEX_STEP_DEG
        if b_deg > 180.0:
            b_deg -= 360.0
        reached = head_direction((a_deg, b_deg))
        off = math.degrees(vector_angle(reached, u))
        if alpha > 0 and off > alpha:
            raise cmd_error(1502, cmd)
        new_ang = np.array([a_deg, b_deg, self.angles_deg[2]])
        tip, ang = self.state()
        pivot = tip + self._probe_length() * head_direction(ang[:2])
        self._check_travel(pivot - self._probe_length() * reached, new_ang, cmd)
        await self.rotate_to(new_ang, cmd)
        out = [float(x) for x in self.dir_from_machine(reached)]
        if v2 is not None:
            out += [float(x) for x in v2]
        reply.data(Name("", tuple(Number(x) for x in out)))

