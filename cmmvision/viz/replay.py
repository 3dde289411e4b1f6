"""Replaying a recording: the demo's blueprint, a session summary read back, the viewer.

* :func:`demo_blueprint` lays out a demo recording (camera frames, 3D cell,
  clearance, events, calibration images); rerun is imported inside it (viz/
  is where rerun may be imported).
* :func:`summarize_recording` reads an ``.rrd`` back through
  :func:`cmmvision.viz.rerun_log.read_recording` and condenses it into a
  :class:`SessionSummary`: the events by level, the refused moves, the minimum
  clearance, the calibration figures and, for a demo recording, the demo's own
  summary document.  It works on any cmmvision recording (``calibrate --rerun``,
  ``guard --rerun``, ``monitor``, ``demo``): what is not in the file is reported
  as absent.
* :func:`viewer_available` and :func:`open_viewer` start the Rerun viewer
  (the ``rerun`` executable installed with rerun-sdk) where a display exists.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cmmvision.viz.rerun_log import read_recording

_FRT = re.compile(r"F_RT\s+([-+\d.eE]+|nan|None)\s*um")
_RMS = re.compile(r"RMS\s+([-+\d.eE]+)\s*px")
_JSON_BLOCK = re.compile(r"```json\n(.*?)\n```", re.S)


def demo_blueprint() -> Any:
    """The default blueprint of a demo recording.

    Top: the workspace camera (frames, marker outlines, changed regions) and the
    3D cell (CAD objects, true cell ghosts, tracked fixture, unknown obstacles,
    the guard's checked moves coloured by status, the probe, the camera frustum).
    Bottom: clearance per checked move, the events, the calibration images.

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    import rerun.blueprint as rrb

    camera = rrb.Spatial2DView(name="workspace camera", origin="world/camera/image")
    cell = rrb.Spatial3DView(name="cell", origin="world")
    clearance = rrb.TimeSeriesView(name="clearance of each checked move (mm)",
                                   origin="metrics/clearance_mm")
    events = rrb.TextLogView(name="events", origin="events")
    calib = rrb.Spatial2DView(name="calibration images", origin="calibration/image")
    summary = rrb.TextDocumentView(name="summary", origin="summary")
    layout = rrb.Vertical(
        rrb.Horizontal(camera, cell, column_shares=[1, 1]),
        rrb.Horizontal(rrb.Vertical(clearance, summary, row_shares=[1, 1]), events,
                       rrb.Tabs(calib), column_shares=[2, 2, 1]),
        row_shares=[3, 2],
    )
    return rrb.Blueprint(layout, rrb.TimePanel(timeline="cmm_time"), collapse_panels=False)


@dataclass(frozen=True)
class SessionSummary:
    """A recording condensed (what ``cmmvision replay --summary`` prints).

    Attributes
    ----------
    path : Path
    entities : int
        Entity paths in the file.
    timelines : list of str
    events : list of (level, text)
        The ``events`` text log, in file order.
    refused : list of str
        Event lines of refused moves.
    min_clearance_mm : float or None
        Smallest value of the ``metrics/clearance_mm/...`` series.
    calibration : dict
        ``f_rt_um`` and ``rms_px`` found in the events (None when absent).
    camera_frames : bool
        Whether the recording holds workspace camera frames.
    demo : dict or None
        The demo's own summary (``summary`` document), when present.
    complete : bool
        False when the file has no footer (its writer was killed): what it had
        flushed (every 0.2 s) is read.
    """

    path: Path
    entities: int
    timelines: list[str]
    events: list[tuple[str, str]]
    refused: list[str]
    min_clearance_mm: float | None
    calibration: dict[str, float | None]
    camera_frames: bool
    demo: dict[str, Any] | None = None
    levels: dict[str, int] = field(default_factory=dict)
    complete: bool = True

    def to_json(self) -> dict[str, Any]:
        return {"recording": str(self.path), "entities": self.entities,
                "timelines": self.timelines,
                "events": [{"level": lv, "text": t} for lv, t in self.events],
                "event_levels": self.levels, "refused": self.refused,
                "min_clearance_mm": self.min_clearance_mm, "calibration": self.calibration,
                "camera_frames": self.camera_frames, "demo": self.demo,
                "complete": self.complete}

    def lines(self, *, max_events: int = 40) -> list[str]:
        """Readable lines: counts, calibration, refusals, minimum clearance, events."""
        lv = ", ".join(f"{n} {k}" for k, n in sorted(self.levels.items())) or "none"
        cal = self.calibration
        out = [f"recording {self.path}: {self.entities} entities, timelines "
               f"{', '.join(self.timelines) or '-'}",
               f"events: {len(self.events)} ({lv})"]
        if not self.complete:
            out.insert(1, "incomplete: the file has no footer (the program was killed); "
                          "this is what it had flushed")
        if cal.get("f_rt_um") is not None or cal.get("rms_px") is not None:
            out.append(f"calibration: F_RT {_fmt(cal.get('f_rt_um'))} um, RMS "
                       f"{_fmt(cal.get('rms_px'))} px")
        else:
            out.append("calibration: not in this recording")
        out.append(f"refused moves: {len(self.refused)}")
        out += [f"  {r}" for r in self.refused]
        out.append("minimum clearance: " + ("-" if self.min_clearance_mm is None
                                            else f"{self.min_clearance_mm:.3f} mm"))
        out.append(f"camera frames: {'yes' if self.camera_frames else 'no'}")
        if self.demo is not None:
            f = self.demo.get("fixture") or {}
            out.append(f"demo: ok={self.demo.get('ok')}, {self.demo.get('moves_checked')} moves "
                       f"checked, fixture {f.get('name')} found "
                       f"{_fmt(f.get('found_deviation_mm'))} mm from nominal, "
                       f"{len(self.demo.get('unknown_obstacles') or [])} unknown obstacle(s), "
                       f"{self.demo.get('cmm_collisions')} CMM collisions")
        shown = self.events[-max_events:]
        if shown:
            out.append("events" + (f" (last {len(shown)})" if len(shown) < len(self.events)
                                   else "") + ":")
            out += [f"  [{lvl or 'INFO'}] {text}" for lvl, text in shown]
        return out


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "-" if v is None else str(v)


def _number(text: str | None) -> float | None:
    if text is None or text in ("nan", "None"):
        return None
    try:
        return float(text)
    except ValueError:
        return None


def summarize_recording(path: str | Path) -> SessionSummary:
    """Read an ``.rrd`` back and condense it (see the module docstring).

    Raises
    ------
    InputError
        When the file is missing or not a rerun recording.
    """
    rec = read_recording(path)
    events = [(lvl, text) for ent, lvl, text in rec.texts if ent.lstrip("/") == "events"]
    levels: dict[str, int] = {}
    for lvl, _ in events:
        levels[lvl or "INFO"] = levels.get(lvl or "INFO", 0) + 1
    refused = [t for _, t in events if " refused: " in t]
    # refused moves and probing (the tip touches by design) are not clearances kept
    clear = [v for ent, vals in rec.scalars.items()
             if ent.lstrip("/").startswith("metrics/clearance_mm")
             and not ent.rstrip("/").endswith(("/refused", "/probing")) for v in vals]
    finite = [v for v in clear if v == v and abs(v) != float("inf")]
    cal: dict[str, float | None] = {"f_rt_um": None, "rms_px": None}
    for _, t in events:
        if "F_RT" in t and cal["f_rt_um"] is None:
            m = _FRT.search(t)
            cal["f_rt_um"] = _number(m.group(1)) if m else None
            r = _RMS.search(t)
            cal["rms_px"] = _number(r.group(1)) if r else None
    demo = None
    doc = rec.documents.get("/summary") or rec.documents.get("summary")
    if doc:
        m = _JSON_BLOCK.search(doc)
        if m:
            try:
                demo = json.loads(m.group(1))
            except json.JSONDecodeError:
                demo = None
    if demo is not None:  # the demo's own figures: calibration, and the moves let through
        c = demo.get("calibration") or {}
        cal = {"f_rt_um": c.get("f_rt_um"), "rms_px": c.get("rms_px")}
        if demo.get("min_clearance_mm") is not None:
            finite = [float(demo["min_clearance_mm"])]
    return SessionSummary(
        path=Path(path), entities=len(rec.entities), timelines=sorted(rec.timelines),
        events=events, refused=refused, min_clearance_mm=min(finite) if finite else None,
        calibration=cal, camera_frames="/world/camera/image" in rec.entities,
        demo=demo, levels=levels, complete=rec.complete)


def viewer_available(env: dict[str, str] | None = None, platform: str | None = None) -> bool:
    """Whether a viewer window can open: a display (X11 or Wayland), or macOS / Windows."""
    e = os.environ if env is None else env
    plat = sys.platform if platform is None else platform
    if plat == "darwin" or plat.startswith("win"):
        return True
    return bool(e.get("DISPLAY") or e.get("WAYLAND_DISPLAY"))


def viewer_command(path: str | Path) -> list[str]:
    """The command that opens ``path`` in the Rerun viewer (the venv's ``rerun``).

    Raises
    ------
    FileNotFoundError
        When no ``rerun`` executable is installed.
    """
    exe = Path(sys.executable).with_name("rerun")
    found = str(exe) if exe.is_file() else shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("the rerun viewer executable (installed with rerun-sdk)")
    return [found, str(path)]


def open_viewer(path: str | Path) -> int:
    """Start the viewer on ``path`` (detached); returns its process id."""
    proc = subprocess.Popen(viewer_command(path), stdin=subprocess.DEVNULL,  # noqa: S603
                            start_new_session=True)
    return int(proc.pid)
