"""Probing commands of the virtual CMM: ``PtMeas``, ``ScanOnLine``, ``ScanOnCircle``.

``PtMeas`` follows the spec [S 6.3.2.13]: approach point ``A = P + (Approach
+ r) n``, search toward ``S = P - Search n`` at ``PtMeasPar`` speed, contact
where the tip sphere first touches a surface (the tip alone:
:meth:`~cmmvision.virtualcmm.contact.ContactChecks._search`), the tip centre at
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

from collections.abc import Sequence
from typing import Final

import numpy as np

from cmmvision.ippdme.protocol import Arg, Command, Name, Number, prop
from cmmvision.ippdme.server import Reply
from cmmvision.motion import Plan, Probing
from cmmvision.virtualcmm.moves import MoveCommands
from cmmvision.virtualcmm.state import GET_ITEMS, cmd_error
from cmmvision.virtualcmm.tools import Param

__all__ = ["ProbeCommands"]

#: A finished search leaves the tip this far before the contact (mm), so it rests clear.
_BACKOFF_MM: Final = 5e-4


class ProbeCommands(MoveCommands):
    """Point measurement and scanning on the scene's surfaces (a mixin)."""

    async def _pt_meas(self, cmd: Command, reply: Reply) -> None:
        """PtMeas(X(), Y(), Z(), IJK()) in the active csy [S 6.3.2.13]: the model's path
        (:func:`cmmvision.motion.plan`), the contact found on the scene (see the module)."""
        self._need_homed(cmd)
        self.user_enabled = False
        if not self.tool.can_measure:
            raise cmd_error(1503, cmd)
        p = self._plan(cmd)
        pr = p.probing
        assert pr is not None
        par = self.tool.params["PtMeasPar"]
        ang = self.angles_deg.copy()
        a_pt, s_pt, n = pr.approach_mm, pr.search_end_mm, pr.normal
        await self.run_steps(Plan(p.command, p.steps[:1], p.after), cmd)
        # search: the tip alone decides the contact; any other part touching is a crash
        if self.probing == "nominal":
            # no geometry: the tip touches at the nominal point, centre P + r n
            total = float(np.linalg.norm(s_pt - a_pt))
            contact_frac: float | None = (par["Approach"].act / total if total > 0
                                          else 0.0)
            surf_normal = n
        else:
            contact_frac, surf_normal = self._search(a_pt, s_pt, ang)
        seg = float(np.linalg.norm(s_pt - a_pt))
        stop_frac = float(np.linalg.norm(pr.stop_mm - a_pt)) / seg if seg > 0 else 1.0
        if pr.clipped and (contact_frac is None or contact_frac > stop_frac):
            await self._search_move(pr.stop_mm, cmd, par)
            raise cmd_error(2500, cmd)
        if contact_frac is None:
            await self._search_move(s_pt, cmd, par)
            raise cmd_error(1006, cmd)
        back = min(_BACKOFF_MM / seg, contact_frac) if seg > 0 else 0.0
        rest = a_pt + (contact_frac - back) * (s_pt - a_pt)
        await self._search_move(rest, cmd, par)
        contact = a_pt + contact_frac * (s_pt - a_pt)
        reply.data(*self._ptmeas_items(contact, ang, surf_normal))
        speed, accel = self._gotopar()
        await self.move_linear(pr.retract_from(rest), cmd, speed=speed, accel=accel)

    async def _scan_on_line(self, cmd: Command, reply: Reply) -> None:
        """ScanOnLine(Sx, Sy, Sz, Ex, Ey, Ez, i, j, k, StepW) [S 11.2.4], simulated.

        The model's stations: S and every StepW along S->E (and E).  An
        implicit PtMeas at S along IJK (retract 0), then the tip follows the
        surface in the plane of S->E and IJK: at every station the surface is
        found along IJK within the PtMeasPar approach and search distances, and
        the tip slides there (the other parts and the machine checked for
        collisions on the way); then the retract (ScanPar, else PtMeasPar).
        Points are reported as bare numbers in the OnScanReport format, all on
        one line.  Losing the surface is 1006.
        """
        await self._scan(cmd, reply)

    async def _scan_on_circle(self, cmd: Command, reply: Reply) -> None:
        """ScanOnCircle(Cx, Cy, Cz, Sx, Sy, Sz, i, j, k, delta, sfa, StepW) [S 11.2.2].

        The arc starts at S and turns ``delta`` degrees about the axis through C
        along IJK (right-handed); stations every StepW of arc length (and at
        the end).  The model's reading of ``sfa``: the surface normal at a
        station is the radial direction turned by ``sfa`` toward the axis,
        ``n = cos(sfa) e_r + sin(sfa) IJK``: 0 an outer cylinder (probed from
        outside), 180 an inner one (a bore), 90 / 270 a plane facing +IJK / -IJK.
        Then as ScanOnLine: an implicit PtMeas at S, the surface found along n
        at every station, 1006 when it is lost.
        """
        await self._scan(cmd, reply)

    async def _scan(self, cmd: Command, reply: Reply) -> None:
        """Scan through the model's stations (machine csy) along their normals."""
        self._need_homed(cmd)
        self.user_enabled = False
        if not self.tool.can_measure:
            raise cmd_error(1503, cmd)
        p = self._plan(cmd)
        assert p.scan is not None and p.probing is not None
        ang = self.angles_deg.copy()
        par = self.tool.params["PtMeasPar"]
        approach = par["Approach"].act
        r = self.tip_radius_mm
        await self.run_steps(Plan(p.command, p.steps[:1], p.after), cmd)
        points: list[tuple[np.ndarray, np.ndarray]] = []
        for k, (q, n) in enumerate(zip(p.scan.stations_mm, p.scan.normals)):
            centre, normal = self._surface_along(q, n, ang, par)
            if k == 0 and (centre is None or p.probing.clipped):
                await self._first_search(p.probing, centre, cmd, par)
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
        n_last = p.scan.normals[-1]
        last = points[-1][0] + _BACKOFF_MM * n_last
        retract = p.scan.retract
        target = last + retract * n_last if retract >= 0 else \
            points[-1][0] + (approach + r) * n_last
        speed, accel = self._gotopar()
        await self.move_linear(target, cmd, speed=speed, accel=accel)

    async def _first_search(self, pr: Probing, centre: np.ndarray | None, cmd: Command,
                            par: dict[str, Param]) -> None:
        """The scan's implicit PtMeas when it finds no surface before its end: like a
        ``PtMeas``, the machine searches on to ``S`` (every part but the tip checked: the
        model's ``search`` step, as the guard and check-path check it) and answers 1006,
        or stops at the travel limit with 2500.  (Answering 1006 without the search let
        a stylus lying over a clamp pass here while the model refuses it: F11.)"""
        a_pt, s_pt = pr.approach_mm, pr.search_end_mm
        seg = float(np.linalg.norm(s_pt - a_pt))
        if pr.clipped:
            stop_frac = float(np.linalg.norm(pr.stop_mm - a_pt)) / seg if seg > 0 else 1.0
            frac = None if centre is None or seg <= 0 else \
                float(np.linalg.norm(centre - a_pt)) / seg
            if frac is None or frac > stop_frac:
                await self._search_move(pr.stop_mm, cmd, par)
                raise cmd_error(2500, cmd)
        if centre is None:
            await self._search_move(s_pt, cmd, par)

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
