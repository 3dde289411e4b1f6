"""Default Rerun blueprints, built in code: what a person sees first when opening a recording.

One blueprint per recording command (:data:`COMMANDS`), over the entity paths
of :mod:`cmmvision.viz.paths`; :func:`default_blueprint` returns it and
:class:`~cmmvision.viz.rerun_log.Recorder` stores it in the file
(``rr.RecordingStream.save(default_blueprint=...)``, or ``send_blueprint``
when streaming to a viewer).  rerun is imported inside the functions.

* ``calibrate``: the 3D cell (camera frustum, sphere centres, residuals) and
  the calibration images with edges, ellipses and centres; F_RT and RMS; events.
  Time panel on ``image``.
* ``check-path``: the 3D cell with every checked move coloured by status and
  the predicted contacts; the clearance of each move; events.  Time panel on
  ``move``.
* ``guard``: the 3D cell with the checked moves and the probe; the clearance
  of each checked move; events (refusals under ``events/refused``); the camera
  when the guard watches one.  Time panel on ``cmm_time``.
* ``monitor``::

      +---------------------------+------------------------------+
      |  camera: frames, markers, |  3D cell: table, objects,    |
      |  changed regions          |  unknown obstacles, machine, |
      |                           |  probe, envelope, frustum    |
      +---------------------------+------------------------------+
      |  clearance now / envelope |  events (text log)           |
      |  speed, braking distance  |                              |
      +---------------------------+------------------------------+

* ``track``: the camera image with marker outlines and changed regions, the
  3D cell with the objects where they were found; events.  Time panel on ``frame``.
* ``demo``: the monitor's layout plus the clearance of each checked move, the
  demo's summary and the calibration images.
"""

from __future__ import annotations

from typing import Any

from cmmvision.viz import paths

COMMANDS = ("calibrate", "check-path", "guard", "monitor", "track", "demo")


def _cell(name: str = "cell") -> Any:
    import rerun.blueprint as rrb

    return rrb.Spatial3DView(name=name, origin=paths.WORLD)


def _events() -> Any:
    import rerun.blueprint as rrb

    return rrb.TextLogView(name="events", origin=paths.EVENTS)


def _move_clearance() -> Any:
    import rerun.blueprint as rrb

    return rrb.TimeSeriesView(name="clearance of each checked move (mm)", origin=paths.CLEARANCE,
                              contents=[f"{paths.clearance_path(k)}" for k in paths.MOVE_KINDS])


def _camera(name: str = "camera") -> Any:
    import rerun.blueprint as rrb

    return rrb.Spatial2DView(name=name, origin=paths.CAMERA_IMAGE)


def default_blueprint(command: str) -> Any:
    """The default blueprint of a recording made by ``command`` (one of :data:`COMMANDS`).

    Raises
    ------
    ValueError
        For an unknown command.

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    import rerun.blueprint as rrb

    if command == "calibrate":
        images = rrb.Spatial2DView(name="calibration images", origin=paths.CALIBRATION_IMAGE)
        figures = rrb.TimeSeriesView(name="F_RT (um), RMS (px)", origin=paths.CALIBRATION_METRICS)
        layout: Any = rrb.Vertical(
            rrb.Horizontal(_cell("camera and spheres"), images, column_shares=[1, 1]),
            rrb.Horizontal(figures, _events(), column_shares=[1, 2]), row_shares=[3, 1])
        timeline = paths.IMAGE
    elif command == "check-path":
        layout = rrb.Vertical(_cell("cell and checked moves"),
                              rrb.Horizontal(_move_clearance(), _events(), column_shares=[1, 1]),
                              row_shares=[3, 2])
        timeline = paths.MOVE
    elif command == "guard":
        layout = rrb.Vertical(
            rrb.Horizontal(_cell("cell and checked moves"), _camera(), column_shares=[2, 1]),
            rrb.Horizontal(_move_clearance(), _events(), column_shares=[1, 1]),
            row_shares=[3, 2])
        timeline = paths.CMM_TIME
    elif command in ("monitor", "demo"):
        clearance = rrb.TimeSeriesView(
            name="clearance now / over the braking envelope (mm)", origin=paths.CLEARANCE,
            contents=[paths.clearance_path(k) for k in paths.POSITION_KINDS])
        motion = rrb.TimeSeriesView(name="speed (mm/s), braking (mm), status", origin=paths.METRICS,
                                    contents=[paths.SPEED, paths.BRAKING, paths.STATUS_LEVEL])
        top = rrb.Horizontal(_camera("workspace camera"), _cell(), column_shares=[1, 1])
        if command == "monitor":
            layout = rrb.Vertical(
                top, rrb.Horizontal(rrb.Vertical(clearance, motion, row_shares=[2, 1]),
                                    _events(), column_shares=[1, 1]), row_shares=[3, 2])
        else:
            summary = rrb.TextDocumentView(name="summary", origin=paths.SUMMARY)
            calib = rrb.Spatial2DView(name="calibration images",
                                      origin=paths.CALIBRATION_IMAGE)
            layout = rrb.Vertical(
                top, rrb.Horizontal(rrb.Tabs(_move_clearance(), clearance, motion),
                                    rrb.Tabs(summary, _events()), rrb.Tabs(calib),
                                    column_shares=[2, 2, 1]), row_shares=[3, 2])
        timeline = paths.CMM_TIME
    elif command == "track":
        layout = rrb.Vertical(
            rrb.Horizontal(_camera(), _cell(), column_shares=[1, 1]), _events(),
            row_shares=[3, 1])
        timeline = paths.FRAME
    else:
        raise ValueError(f"no blueprint for command {command!r} (one of {COMMANDS})")
    return rrb.Blueprint(layout, rrb.TimePanel(timeline=timeline), collapse_panels=False)
