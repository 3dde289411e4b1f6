"""Default Rerun blueprints, built in code (docs/development.md: viz/ may import rerun).

:func:`monitor_blueprint` lays out a live-monitor recording for a person who
opens it for the first time::

    +---------------------------+------------------------------+
    |  camera: frames, markers, |  3D cell: table, objects,    |
    |  changed regions          |  unknown obstacles, machine, |
    |                           |  probe, envelope, frustum    |
    +---------------------------+------------------------------+
    |  clearance now / envelope |  events (text log)           |
    |  speed, braking distance  |                              |
    +---------------------------+------------------------------+

with the time panel on the ``cmm_time`` timeline.  The entity paths are those
of :mod:`cmmvision.monitor.loop`.  rerun is imported inside the function.
"""

from __future__ import annotations

from typing import Any


def monitor_blueprint(*, timeline: str = "cmm_time") -> Any:
    """The default blueprint of a monitor recording.

    Parameters
    ----------
    timeline : str
        The timeline the time panel shows first (``cmm_time`` or ``frame``).

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    import rerun.blueprint as rrb

    camera = rrb.Spatial2DView(name="camera", origin="world/camera/image")
    cell = rrb.Spatial3DView(name="cell", origin="world",
                             contents=["world/cell/**", "world/camera/**",
                                       "world/guard/**", "world/objects/**"])
    clearance = rrb.TimeSeriesView(name="clearance (mm)", origin="metrics/clearance_mm")
    motion = rrb.TimeSeriesView(name="speed (mm/s), braking (mm), status",
                                origin="metrics",
                                contents=["metrics/speed_mm_s", "metrics/braking_mm",
                                          "metrics/status_level"])
    events = rrb.TextLogView(name="events", origin="events")
    layout = rrb.Vertical(
        rrb.Horizontal(camera, cell, column_shares=[1, 1]),
        rrb.Horizontal(rrb.Vertical(clearance, motion, row_shares=[2, 1]), events,
                       column_shares=[1, 1]),
        row_shares=[3, 2],
    )
    return rrb.Blueprint(layout, rrb.TimePanel(timeline=timeline), collapse_panels=False)
