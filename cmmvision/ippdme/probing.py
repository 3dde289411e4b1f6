"""Probing commands of the virtual CMM: ``PtMeas``, ``ScanOnLine``, ``ScanOnCircle``.

``PtMeas`` follows the spec [S 6.3.2.13]: approach point ``A = P + (Approach
+ r) n``, search toward ``S = P - Search n`` at ``PtMeasPar`` speed, contact
where the tip sphere first touches a surface (the tip alone:
:meth:`~cmmvision.ippdme.contact.ContactChecks._search`), the tip centre at
contact reported in the ``OnPtMeasReport`` format, retract; no contact by
``S`` is **1006 Surface not found**, a search that runs into the travel limit
stops there with **2500**.  Any other part of the probe or the machine
touching something on the way is a 2504.  With ``probing = "nominal"`` (no
scene geometry, for protocol replays) the tip touches at the nominal point
``P + r n``.

The scans are an implicit PtMeas at the start, then the surface found at
every StepW along the line or arc (the tip sliding on it, every other part
checked), reported in the ``OnScanReport`` format; scans of unknown contours
(``ScanIn*``) are not implemented (0501).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Final

import numpy as np
from scipy.spatial.transform import Rotation

from cmmvision.ippdme.cmm_state import GET_ITEMS, cmd_error, number_value, unit_vector
from cmmvision.ippdme.moves import MoveCommands
from cmmvision.ippdme.protocol import Arg, Command, Name, Number, prop
from cmmvision.ippdme.server import Reply
from cmmvision.ippdme.tools import Param

__all__ = ["ProbeCommands"]

#: A finished search leaves the tip this far before the contact (mm), so it rests clear.
_BACKOFF_MM: Final = 5e-4
#: Most points one scan may measure.
_SCAN_MAX_POINTS: Final = 10000


class ProbeCommands(MoveCommands):
    """Point measurement and scanning on the scene's surfaces (a mixin)."""

    async def _pt_meas(self, cmd: Command, reply: Reply) -> None:
        """PtMeas(X(), Y(), Z(), IJK()) in the active csy [S 6.3.2.13] (see the module)."""
        self._need_homed(cmd)
        self.user_enabled = False
        if not self.tool.can_measure:
            raise cmd_error(1503, cmd)
        tip, ang = self.state()
        start_p = self.from_machine(tip)
        nominal = start_p.copy()
        ijk: np.ndarray | None = None
        given = False
        for a in cmd.args:
            if not isinstance(a, Name) or a.args is None:
                raise cmd_error(509, cmd)
            if a.path == "IJK":
                try:
                    ijk = np.array(a.numbers(), dtype=np.float64)
                except ValueError:
                    raise cmd_error(509, cmd) from None
                if ijk.shape != (3,):
                    raise cmd_error(502, cmd)
            elif a.path in ("X", "Y", "Z"):
                nominal["XYZ".index(a.path)] = a.value()
                given = True
            else:
                raise cmd_error(509, cmd)
        if not given:
            raise cmd_error(502, cmd)
        n_p = unit_vector(ijk) if ijk is not None else unit_vector(start_p - nominal)
        if n_p is None:
            raise cmd_error(1010, cmd)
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
            raise cmd_error(2500, cmd)
        if contact_frac is None:
            await self._search_move(s_pt, cmd, par)
            raise cmd_error(1006, cmd)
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
            nums = [number_value(a) for a in cmd.args]
        except ValueError:
            raise cmd_error(509, cmd) from None
        if len(nums) != 10:
            raise cmd_error(502, cmd)
        s_p, e_p, ijk = np.array(nums[0:3]), np.array(nums[3:6]), np.array(nums[6:9])
        step = nums[9]
        n_p = unit_vector(ijk)
        if n_p is None:
            raise cmd_error(1010, cmd)
        along = e_p - s_p
        length = float(np.linalg.norm(along))
        if not step > 0 or length / step > _SCAN_MAX_POINTS:
            raise cmd_error(509, cmd)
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
            nums = [number_value(a) for a in cmd.args]
        except ValueError:
            raise cmd_error(509, cmd) from None
        if len(nums) != 12:
            raise cmd_error(502, cmd)
        c_p, s_p, ijk = np.array(nums[0:3]), np.array(nums[3:6]), np.array(nums[6:9])
        delta, sfa, step = nums[9], nums[10], nums[11]
        axis = unit_vector(ijk)
        if axis is None:
            raise cmd_error(1010, cmd)
        radial = (s_p - c_p) - ((s_p - c_p) @ axis) * axis
        radius = float(np.linalg.norm(radial))
        if radius < 1e-9 or not step > 0:
            raise cmd_error(509, cmd)
        arc = radius * math.radians(abs(delta))
        if arc / step > _SCAN_MAX_POINTS:
            raise cmd_error(509, cmd)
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
            raise cmd_error(1503, cmd)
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
                raise cmd_error(1006, cmd)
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
        """Move at ``PtMeasPar`` speed with the tip allowed to touch (a search or a slide)."""
        await self.move_linear(target, cmd, speed=par["Speed"].act, accel=par["Accel"].act,
                               skip=lambda obj, part: part == "tip")

    def _ptmeas_items(self, centre_mm: np.ndarray, ang: np.ndarray,
                      normal_m: np.ndarray, names: Sequence[str] | None = None
                      ) -> tuple[Name, ...]:
        """Report items of a measured point (tip centre, machine csy) in the ``names``
        format (default: the OnPtMeasReport format), in the active csy."""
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
