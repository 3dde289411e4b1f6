"""Tool commands of the virtual CMM: tool selection and the tool properties.

``EnumTools``, ``FindTool``, ``SetTool``, ``ChangeTool`` (a ``Switch`` change:
no motion, the tip moves to the new tool's point about the fixed pivot; a new
stylus that lands in the part is mounted and fails with 2504),
``GetChangeToolAction``, ``ReQualify``, and the property commands
``GetProp`` / ``GetPropE`` / ``SetProp`` / ``EnumProp`` / ``EnumAllProp``
on ``Tool`` and ``FoundTool`` [S 6.3.1.9-13, 6.3.10-6.3.14]: the parameter
blocks of :class:`~cmmvision.virtualcmm.tools.ToolState` plus the geometry
items ``Name``, ``Id``, ``AvrRadius``, ``Alignment``, ``CollisionVolume``
and ``AlignmentVolume`` (directions and boxes in the active csy).
"""

from __future__ import annotations

import numpy as np

from cmmvision.ippdme.protocol import Arg, Command, Name, Number, String, enum, prop
from cmmvision.ippdme.server import Reply
from cmmvision.motion import Plan, Rotation
from cmmvision.virtualcmm.moves import MoveCommands
from cmmvision.virtualcmm.state import cmd_error, number_value
from cmmvision.virtualcmm.tools import PARAM_SUFFIXES, ToolState

__all__ = ["ToolCommands"]


class ToolCommands(MoveCommands):
    """Tool selection and tool properties (a mixin)."""

    # ----------------------------------------------------------- tools
    def _tool_arg(self, cmd: Command) -> ToolState:
        """The tool named by the command's string argument (509 not a string, 1502 unknown)."""
        a = cmd.args[0] if cmd.args else None
        if not isinstance(a, String):
            raise cmd_error(509, cmd)
        tool = self.tools.get(a.value)
        if tool is None or a.value == "UnDefTool":
            raise cmd_error(1502, cmd)
        return tool

    def _enum_tools(self, cmd: Command, reply: Reply) -> None:
        """EnumTools(): one line per usable tool (not BaseTool, not UnDefTool)."""
        for name in self.tools:
            if name not in ("BaseTool", "UnDefTool"):
                reply.data(String(name))

    def _find_tool(self, cmd: Command, reply: Reply) -> None:
        self.found_tool = self._tool_arg(cmd)

    async def _set_tool(self, cmd: Command, reply: Reply) -> None:
        await self._tool_change(cmd)

    def _get_change_tool_action(self, cmd: Command, reply: Reply) -> None:
        """GetChangeToolAction(name): always ``Switch`` at the current position."""
        self._tool_arg(cmd)
        p = self.values(("X", "Y", "Z"))
        reply.data(prop("ChangeToolAction", enum("Switch"), *p))

    async def _change_tool(self, cmd: Command, reply: Reply) -> None:
        await self._tool_change(cmd)

    async def _tool_change(self, cmd: Command) -> None:
        """A ``Switch`` change (the model's): no motion, the tip moves to the new tool's
        point about the fixed pivot; a tool whose name carries head angles
        (``"T1_A90B0"``) is then turned to them."""
        tool = self._tool_arg(cmd)
        if self.moving:
            raise cmd_error(508, cmd.name)
        p = self._plan(cmd)
        self._mount(tool, cmd.name)
        turns = tuple(s for s in p.steps if isinstance(s, Rotation))
        if turns:
            await self.run_steps(Plan(p.command, turns, p.after), cmd)

    def _mount(self, tool: ToolState, method: str = "ChangeTool") -> None:
        """Mount ``tool`` at the current pivot (its parameters back to their defaults)."""
        if self.moving:
            raise cmd_error(508, method)
        pivot = self.pivot_mm()
        tool.reset()
        self.tool = tool
        self._tip_mm = pivot - self._probe_length() * self._head_axis()
        if self._engine is not None:
            self._engine.set_probe(self._probe_geometry().with_head_angles(self._head_ab()))
        self.version += 1
        hit = self.in_contact()
        if hit is not None:  # the new stylus is in the part: mounted, and a crash
            self._collided(hit, Command("00001", method))

    def _requalify(self, cmd: Command, reply: Reply) -> None:
        """ReQualify: a simulated tool is always qualified (no reference sphere is probed)."""
        self._need_homed(cmd)
        if not self.tool.can_measure:
            raise cmd_error(1503, cmd)

    # ------------------------------------------------------- properties
    def _prop_target(self, path: str, cmd: Command) -> tuple[ToolState, list[str]]:
        """The tool a property path starts at (``Tool`` or ``FoundTool``) and the rest."""
        parts = path.split(".")
        if parts[0] == "Tool":
            return self.tool, parts[1:]
        if parts[0] == "FoundTool":
            return self.found_tool, parts[1:]
        raise cmd_error(510, cmd)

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
            return prop(path, *(float(x) for x in self.dir_from_machine(self._head_axis())))
        if rest == ["CollisionVolume"]:
            return Name(path, self._collision_volume(tool))
        if rest == ["AlignmentVolume"]:
            length = self._probe_length(tool)
            c = self.dir_from_machine(self._head_axis() * length)
            return Name(path, (enum("SPH"), *(Number(float(x)) for x in c),
                               Number(length + (tool.probe.tip_radius_mm if tool.probe else 0))))
        param = tool.param(rest) if len(rest) in (2, 3) else None
        if param is not None:
            suffix = rest[2] if len(rest) == 3 else "Act"
            if suffix not in PARAM_SUFFIXES:
                raise cmd_error(510, cmd)
            return prop(path, param.get(suffix))
        raise cmd_error(510, cmd)

    def _collision_volume(self, tool: ToolState) -> tuple[Arg, ...]:
        """One OBB around the probe (stylus, tip and body), relative to the tool point.

        Centre ``u (L - r) / 2`` on the probe axis ``u``, half-lengths ``(R, R,
        (L + r) / 2)`` with ``R`` the largest of tip, stylus and body radius,
        axes ``x, y`` perpendicular to ``u`` and ``z = u``, all in the active csy.
        """
        geo = self._probe_geometry(tool)
        u = self._head_axis()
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
        """GetProp / GetPropE: one line with an item per path."""
        items = []
        for a in cmd.args:
            if not isinstance(a, Name) or a.args:
                raise cmd_error(510, cmd)
            items.append(self.prop_value(a.path, cmd))
        if not items:
            raise cmd_error(502, cmd)
        reply.data(*items)

    def _set_prop(self, cmd: Command, reply: Reply) -> None:
        """SetProp(Tool.GoToPar.Speed(v), ...): a value outside [Min, Max] is clamped (504)."""
        for a in cmd.args:
            if not isinstance(a, Name) or not a.args or len(a.args) != 1:
                raise cmd_error(510, cmd)
            tool, rest = self._prop_target(a.path, cmd)
            if rest[-1:] == ["Act"]:
                rest = rest[:-1]
            param = tool.param(rest) if len(rest) == 2 else None
            if param is None:
                raise cmd_error(510, cmd)
            try:
                value = number_value(a.args[0])
            except ValueError:
                raise cmd_error(509, cmd) from None
            if param.set(value) != value:
                reply.warning(cmd_error(504, cmd).error)

    def _enum_prop(self, cmd: Command, reply: Reply) -> None:
        self._enum(cmd, reply, deep=False)

    def _enum_all_prop(self, cmd: Command, reply: Reply) -> None:
        self._enum(cmd, reply, deep=True)

    def _enum(self, cmd: Command, reply: Reply, *, deep: bool) -> None:
        """EnumProp / EnumAllProp: ``# "name", "kind"`` lines (see ToolState.enum_lines)."""
        a = cmd.args[0] if cmd.args else None
        if not isinstance(a, Name):
            raise cmd_error(510, cmd)
        tool, rest = self._prop_target(a.path, cmd)
        lines = tool.enum_lines(rest, deep=deep)
        if lines is None:
            raise cmd_error(510, cmd)
        for name, kind in lines:
            reply.data(String(name), String(kind))
