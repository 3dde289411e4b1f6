"""Replaying a recording: a session summary read back, the viewer.

* :func:`summarize_recording` reads an ``.rrd`` back through
  :func:`cmmvision.viz.rerun_log.read_recording` and condenses it into a
  :class:`SessionSummary` from the recorded values (the paths of
  :mod:`cmmvision.viz.paths`), never from the wording of the events: the
  events by level, the refused moves (``events/refused``), the clearance of
  the checked moves (``metrics/clearance_mm/{move,probing,refused}``: guard,
  check-path, demo) and of the monitored positions (``now``, ``envelope``),
  the calibration figures (``metrics/calibration/...``) and, for a demo
  recording, the demo's own summary (``summary``, JSON).  It works on any
  cmmvision recording; what is not in the file is reported as absent, and a
  file without its footer (the recording process was killed) is summarized
  as far as it goes, with a note saying so.
* :func:`viewer_available` and :func:`open_viewer` start the Rerun viewer
  (the ``rerun`` executable installed with rerun-sdk) where a display exists.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cmmvision.viz import paths
from cmmvision.viz.rerun_log import read_recording


@dataclass(frozen=True)
class ClearanceSeries:
    """One clearance series of a recording (``metrics/clearance_mm/<kind>``).

    Attributes
    ----------
    kind : str
        ``move``, ``probing``, ``refused`` (per checked move) or ``now``,
        ``envelope`` (per monitored position).
    count : int
        Values logged.
    min_mm : float
        The smallest, mm (:data:`~cmmvision.viz.paths.CLEARANCE_CAP_MM` stands for
        nothing within reach).
    """

    kind: str
    count: int
    min_mm: float

    def to_json(self) -> dict[str, Any]:
        return {"count": self.count, "min_mm": self.min_mm}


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
        The ``events`` text log (refusals included), in file order.
    refused : list of str
        The ``events/refused`` entries: one per refused move.
    min_clearance_mm : float or None
        Smallest clearance of the checked moves let through (probing excluded),
        or, in a monitor recording without checked moves, of the positions.
    calibration : dict
        ``f_rt_um`` and ``rms_px`` (None when absent).
    camera_frames : bool
        Whether the recording holds workspace camera frames.
    demo : dict or None
        The demo's own summary, when present.
    levels : dict of str to int
        Events per level.
    clearances : dict of str to ClearanceSeries
        Per clearance kind present.
    application : str or None
        Which command recorded it (``cmmvision-guard`` ...).
    complete : bool
        False when the file lacks its footer (its writer was killed): what it had
        flushed is read.
    notes : list of str
        What was wrong with the file.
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
    clearances: dict[str, ClearanceSeries] = field(default_factory=dict)
    application: str | None = None
    complete: bool = True
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"recording": str(self.path), "application": self.application,
                "complete": self.complete, "notes": list(self.notes), "entities": self.entities,
                "timelines": self.timelines,
                "events": [{"level": lv, "text": t} for lv, t in self.events],
                "event_levels": self.levels, "refused": self.refused,
                "min_clearance_mm": self.min_clearance_mm,
                "clearances": {k: c.to_json() for k, c in self.clearances.items()},
                "calibration": self.calibration,
                "camera_frames": self.camera_frames, "demo": self.demo}

    def lines(self, *, max_events: int = 40) -> list[str]:
        """Readable lines: counts, notes, calibration, clearances, refusals, events."""
        lv = ", ".join(f"{n} {k}" for k, n in sorted(self.levels.items())) or "none"
        cal = self.calibration
        app = f" ({self.application})" if self.application else ""
        out = [f"recording {self.path}{app}: {self.entities} entities, timelines "
               f"{', '.join(self.timelines) or '-'}"]
        out += list(self.notes)
        out.append(f"events: {len(self.events)} ({lv})")
        if cal.get("f_rt_um") is not None or cal.get("rms_px") is not None:
            out.append(f"calibration: F_RT {_fmt(cal.get('f_rt_um'))} um, RMS "
                       f"{_fmt(cal.get('rms_px'))} px")
        else:
            out.append("calibration: not in this recording")
        moves = [self.clearances[k] for k in paths.MOVE_KINDS if k in self.clearances]
        if moves:
            names = {"move": "let through", "probing": "probing", "refused": "refused"}
            out.append("checked moves: " + "; ".join(
                f"{c.count} {names[c.kind]} (min clearance {_mm(c.min_mm)})" for c in moves))
        positions = [self.clearances[k] for k in paths.POSITION_KINDS if k in self.clearances]
        if positions:
            names = {"now": "now", "envelope": "over the braking envelope"}
            out.append(f"monitored positions: {positions[0].count}; min clearance " + ", ".join(
                f"{names[c.kind]} {_mm(c.min_mm)}" for c in positions))
        out.append(f"refused moves: {len(self.refused)}")
        out += [f"  {r}" for r in self.refused]
        out.append("minimum clearance: " + ("-" if self.min_clearance_mm is None
                                            else _mm(self.min_clearance_mm)))
        out.append(f"camera frames: {'yes' if self.camera_frames else 'no'}")
        if self.demo is not None:
            f = self.demo.get("fixture") or {}
            out.append(f"demo: ok={self.demo.get('ok')}, {self.demo.get('moves_checked')} moves "
                       f"checked, fixture {f.get('name')} moved up to "
                       f"{_fmt(f.get('found_deviation_mm'))} mm (farthest point) from nominal, "
                       f"{len(self.demo.get('unknown_obstacles') or [])} unknown obstacle(s), "
                       f"{self.demo.get('cmm_collisions')} CMM collisions")
        shown = self.events[-max_events:] if max_events > 0 else []
        if shown:
            out.append("events" + (f" (last {len(shown)})" if len(shown) < len(self.events)
                                   else "") + ":")
            out += [f"  [{lvl or 'INFO'}] {text}" for lvl, text in shown]
        return out


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "-" if v is None else str(v)


def _mm(v: float) -> str:
    if v >= paths.CLEARANCE_CAP_MM:
        return f"nothing within {paths.CLEARANCE_CAP_MM:g} mm"
    return f"{v:.3f} mm"


def _finite(values: list[float]) -> list[float]:
    return [v for v in values if v == v and abs(v) != float("inf")]


def summarize_recording(path: str | Path) -> SessionSummary:
    """Read an ``.rrd`` back and condense it (see the module docstring).

    Raises
    ------
    InputError
        When the file is missing or not a rerun recording.
    """
    rec = read_recording(path)
    events_path = "/" + paths.EVENTS
    events = [(lvl, text) for ent, lvl, text in rec.texts
              if ent == events_path or ent.startswith(events_path + "/")]
    levels: dict[str, int] = {}
    for lvl, _ in events:
        levels[lvl or "INFO"] = levels.get(lvl or "INFO", 0) + 1
    refused = [text for ent, _, text in rec.texts if ent == "/" + paths.REFUSED]
    clearances: dict[str, ClearanceSeries] = {}
    for kind in paths.MOVE_KINDS + paths.POSITION_KINDS:
        vals = _finite(rec.scalar_series(paths.clearance_path(kind)))
        if vals:
            clearances[kind] = ClearanceSeries(kind, len(vals), min(vals))
    kept = clearances.get("move") or clearances.get("now")
    min_clear = None if kept is None else kept.min_mm
    last = {k: rec.scalar_series(e) for k, e in (("f_rt_um", paths.F_RT),
                                                  ("rms_px", paths.RMS))}
    cal: dict[str, float | None] = {k: (v[-1] if v else None) for k, v in last.items()}
    demo = None
    raw = rec.values.get(f"/{paths.SUMMARY}:{paths.SUMMARY_JSON_FIELD}")
    if raw:
        try:
            demo = json.loads(raw)
        except json.JSONDecodeError:
            demo = None
    if isinstance(demo, dict):  # the demo's own figures: calibration, the moves let through
        c = demo.get("calibration") or {}
        cal = {"f_rt_um": c.get("f_rt_um"), "rms_px": c.get("rms_px")}
        if demo.get("min_clearance_mm") is not None:
            min_clear = float(demo["min_clearance_mm"])
    else:
        demo = None
    frames = rec.components.get("/" + paths.CAMERA_IMAGE, set())
    return SessionSummary(
        path=Path(path), entities=len(rec.entities), timelines=sorted(rec.timelines),
        events=events, refused=refused, min_clearance_mm=min_clear, calibration=cal,
        camera_frames=any(c.split(":")[0] in ("EncodedImage", "Image") for c in frames),
        demo=demo, levels=levels, clearances=clearances, application=rec.application_id,
        complete=rec.complete, notes=list(rec.notes))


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
