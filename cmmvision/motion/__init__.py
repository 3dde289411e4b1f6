"""What each I++ DME command does to the machine, and nothing else.

A frozen :class:`MachineState` (position, head angles and indexing, tool,
coordinate systems, probing parameters, speeds, travel) and one command go
into :func:`plan`; out comes the exact path swept (:class:`Segment`,
:class:`Rotation`) and the state after it, or :class:`Unpredictable` with the
reason.  Pure: no I/O, no collision geometry.  check-path and the guard check
what it returns; the virtual CMM executes it.
"""

from cmmvision.motion.plan import (
    CODE_UNPREDICTABLE,
    MAX_COORD_MM,
    MIN_NORM,
    Plan,
    Probing,
    Rotation,
    ScanPath,
    Segment,
    Unpredictable,
    head_angles_from_vector,
    head_direction,
    plan,
    tool_angles,
)
from cmmvision.motion.state import (
    DEFAULT_GOTO,
    DEFAULT_PTMEAS,
    NO_PROBE,
    CsyTransform,
    Head,
    MachineState,
    MoveSpeed,
    ProbingPar,
    Travel,
    scene_limits,
    scene_state,
    scene_tools,
    tools_table,
)

__all__ = ["MachineState", "CsyTransform", "Head", "Travel", "ProbingPar", "MoveSpeed",
           "NO_PROBE", "DEFAULT_PTMEAS", "DEFAULT_GOTO", "tools_table", "scene_limits",
           "scene_tools", "scene_state", "plan", "Plan",
           "Unpredictable", "Segment", "Rotation", "Probing", "ScanPath", "head_direction",
           "head_angles_from_vector", "tool_angles", "MAX_COORD_MM", "MIN_NORM",
           "CODE_UNPREDICTABLE"]
