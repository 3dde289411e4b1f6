"""Tools of the virtual CMM: the probes it knows and their parameter blocks.

A :class:`ToolState` is one tool the server offers (``EnumTools``): its probe
geometry (``None`` for the reserved tools that have none) and its parameter
blocks ``GoToPar`` and ``PtMeasPar``, each a set of :class:`Param` with the
``Act`` / ``Def`` / ``Min`` / ``Max`` values the I++ property paths
(``Tool.GoToPar.Speed.Max``) read [S 6.3.6, 6.3.7, 7.6-7.8].  The path logic
that needs no machine state (which paths exist, the ``EnumProp`` listing)
lives here; the command handlers that use it are in
:mod:`cmmvision.virtualcmm.properties`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Final

from cmmvision.collision.probe import ProbeSpec
from cmmvision.motion.state import NO_PROBE  # a head with no probe (NoTool): a stub

__all__ = ["Param", "ToolState", "PARAM_BLOCKS", "PARAM_SUFFIXES", "RESERVED_TOOLS",
           "NO_PROBE", "new_params"]

#: Tool names the server defines itself; a named probe may not use them.
RESERVED_TOOLS: Final = ("BaseTool", "UnDefTool", "NoTool", "RefTool")
#: The values below a parameter, in the order ``EnumProp`` lists them.
PARAM_SUFFIXES: Final = ("Act", "Def", "Max", "Min")
#: Parameter blocks of a tool: ``{block: {key: (min, max, default)}}``.
PARAM_BLOCKS: Final = {
    "GoToPar": {"Speed": (1.0, 500.0, 100.0), "Accel": (1.0, 3000.0, 500.0)},
    "PtMeasPar": {"Speed": (0.1, 500.0, 5.0), "Accel": (1.0, 1000.0, 100.0),
                  "Approach": (0.0, 100.0, 3.0), "Search": (0.0, 100.0, 5.0),
                  "Retract": (-1.0, 100.0, 3.0)},
}


@dataclass
class Param:
    """One numeric tool parameter with its ``Min``/``Max``/``Def`` and actual value."""

    min: float
    max: float
    default: float
    act: float = math.nan

    def __post_init__(self) -> None:
        if math.isnan(self.act):
            self.act = self.default

    def get(self, suffix: str) -> float:
        """The value named by a property suffix: ``Act``, ``Def``, ``Min`` or ``Max``."""
        return {"Act": self.act, "Def": self.default, "Min": self.min, "Max": self.max}[suffix]

    def set(self, value: float) -> float:
        """Set ``Act`` to ``value`` clamped to ``[Min, Max]``; returns the value set."""
        self.act = min(max(value, self.min), self.max)
        return self.act


def new_params(measuring: bool = True) -> dict[str, dict[str, Param]]:
    """Fresh parameter blocks; a tool that cannot measure (NoTool) has no PtMeasPar."""
    return {block: {key: Param(*vals) for key, vals in keys.items()}
            for block, keys in PARAM_BLOCKS.items() if measuring or block != "PtMeasPar"}


@dataclass
class ToolState:
    """A tool the server knows: its probe geometry (``None``: no probe) and parameters."""

    name: str
    probe: ProbeSpec | None
    params: dict[str, dict[str, Param]] = field(default_factory=new_params)

    def reset(self) -> None:
        """Every ``.Act`` back to its ``.Def`` (on a tool change)."""
        for block in self.params.values():
            for p in block.values():
                p.act = p.default

    @property
    def can_measure(self) -> bool:
        """Whether the tool can probe (a real probe, not one of the reserved tools)."""
        return self.probe is not None and self.name not in ("NoTool", "BaseTool", "UnDefTool")

    def param(self, path: Sequence[str]) -> Param | None:
        """The parameter at ``(block, key)`` (``["GoToPar", "Speed"]``), or None."""
        if len(path) < 2 or path[0] not in self.params:
            return None
        return self.params[path[0]].get(path[1])

    def enum_lines(self, path: Sequence[str], *, deep: bool) -> list[tuple[str, str]] | None:
        """The ``(name, kind)`` lines ``EnumProp`` (``deep``: ``EnumAllProp``) answers for
        the property ``path`` below the tool (``[]`` the tool itself), or None when the
        tool has no such property.

        A block lists its keys (each once as a ``Number`` and once as a
        ``Property``), a key its four values, a value nothing; ``deep``
        descends to the values.
        """
        lines: list[tuple[str, str]] = []

        def block(name: str, deep_keys: bool) -> None:
            for key in self.params[name]:
                lines.append((key, "Number"))
                lines.append((key, "Property"))
                if deep_keys:
                    for suffix in PARAM_SUFFIXES:
                        lines.append((f"{key}.{suffix}", "Number"))

        if not path:
            for name in self.params:
                lines.append((name, "Property"))
                if deep:
                    block(name, True)
        elif len(path) == 1 and path[0] in self.params:
            block(path[0], deep)
        elif len(path) == 2 and self.param(path) is not None:
            lines.extend((suffix, "Number") for suffix in PARAM_SUFFIXES)
        elif not (len(path) == 3 and self.param(path) is not None
                  and path[2] in PARAM_SUFFIXES):
            return None  # (a value: nothing below it)
        return lines


