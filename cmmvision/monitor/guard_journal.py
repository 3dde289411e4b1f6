"""The guard's journal: statistics, the decision log and the recording.

:class:`Journal` receives every decision (:meth:`Journal.decided`), the
positions the CMM reports and the guard's events, and writes them where they
go: :class:`GuardStats`, the JSON-lines decision log (one object per checked
command, flushed at once) and Rerun (:class:`~cmmvision.viz.rerun_log.Recorder`).
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from cmmvision.collision.probe import ProbeSpec
from cmmvision.collision.world import World
from cmmvision.fileio import open_live_log
from cmmvision.ippdme.protocol import Command
from cmmvision.monitor.guard_decide import GUARD_CODES, Decision
from cmmvision.motion import Segment
from cmmvision.viz import paths
from cmmvision.viz.rerun_log import (
    Recorder,
    log_event,
    log_move,
    log_objects,
    log_probe,
    log_probe_pose,
    log_refused,
    log_table,
)

__all__ = ["GuardStats", "Journal"]

log = logging.getLogger("cmmvision.monitor.guard")


@dataclass
class GuardStats:
    """Counters of a guard (all connections)."""

    connections: int = 0
    commands: int = 0
    forwarded: int = 0
    moves_checked: int = 0
    refused: int = 0
    mirrored: int = 0
    aborts: int = 0
    recoveries: int = 0
    queries: int = 0
    framing_errors: int = 0
    overflows: int = 0
    reasons: Counter[str] = field(default_factory=Counter)
    check_ms: deque[float] = field(default_factory=lambda: deque(maxlen=1000))
    #: The allowed checked move (not a probing one) that came closest to the cell:
    #: its clearance in mm (as in the decision log) and its command; None before one.
    closest_move: tuple[float, str] | None = None

    def to_json(self) -> dict[str, Any]:
        ms = sorted(self.check_ms)
        return {"connections": self.connections, "commands": self.commands,
                "forwarded": self.forwarded, "moves_checked": self.moves_checked,
                "refused": self.refused, "mirrored": self.mirrored, "aborts": self.aborts,
                "recoveries": self.recoveries,
                "queries": self.queries, "framing_errors": self.framing_errors,
                "overflows": self.overflows,
                "reasons": dict(self.reasons),
                "median_check_ms": ms[len(ms) // 2] if ms else None}


class Journal:
    """Where the guard's decisions and events go (see the module docstring).

    Parameters
    ----------
    stats : GuardStats
    recorder : Recorder
    log_path : Path or None
        The decision log (appended, flushed after every line).
    """

    def __init__(self, stats: GuardStats, recorder: Recorder, log_path: Path | None) -> None:
        self.stats = stats
        self.recorder = recorder
        self.log_path = log_path
        #: The guard's clock origin (``time.monotonic()``): ``time_s`` of the log.
        self.t0 = time.monotonic()
        self._moves = 0
        self._log: IO[str] | None = None
        if log_path is not None:
            self._log = open_live_log(log_path)

    def close(self) -> None:
        """Close the decision log and the recording (its footer written)."""
        if self._log is not None:
            self._log.close()
            self._log = None
        self.recorder.close()

    def decided(self, cmd: Command, d: Decision, *, position_known: bool) -> None:
        """One decision: counted, one line of the decision log, the recording."""
        stats = self.stats
        if d.plan is not None or d.status in ("collision", "warn", "clear", "recovery"):
            stats.moves_checked += 1
            stats.check_ms.append(d.check_ms)
        if d.status == "recovery":
            stats.recoveries += 1
        if d.mirror:
            stats.mirrored += 1
        elif not d.allowed:
            stats.refused += 1
            stats.reasons[GUARD_CODES.get(d.code, str(d.code))] += 1
        entry = {"time_s": round(time.monotonic() - self.t0, 6), "tag": cmd.tag,
                 "command": cmd.format() if _formats(cmd) else cmd.name, **d.to_json()}
        entry["position_known"] = position_known
        clearance = entry.get("min_clearance_mm")
        if (d.allowed and d.status in ("clear", "warn", "collision") and clearance is not None
                and (d.plan is None or (d.plan.probing is None and d.plan.scan is None))
                and (stats.closest_move is None or clearance < stats.closest_move[0])):
            stats.closest_move = (float(clearance), str(entry["command"]))
        if self._log is not None:
            try:
                self._log.write(json.dumps(entry) + "\n")
            except (OSError, ValueError):
                log.exception("guard: cannot write the decision log")
        self._record(cmd, d)

    def _record(self, cmd: Command, d: Decision) -> None:
        """A decision to the recording: the checked path under ``world/moves``, its
        clearance under ``metrics/clearance_mm/{move,probing,refused}``, a refusal
        under ``events/refused`` (paths: :mod:`cmmvision.viz.paths`)."""
        rec = self.recorder
        if not rec.enabled:
            return
        rec.set_time(paths.CMM_TIME, seconds=time.monotonic() - self.t0)
        if d.plan is not None:
            pts: list[np.ndarray] = []
            for step in d.plan.steps:
                if isinstance(step, Segment):
                    if not pts:
                        pts.append(step.start_mm)
                    pts.append(step.end_mm)
            checked = d.status in ("clear", "warn", "collision", "recovery")
            if len(pts) >= 2 or checked:
                self._moves += 1
                probing = d.plan.probing is not None or d.plan.scan is not None
                clear = "-" if d.clearance_mm is None else f"{d.clearance_mm:.3f} mm"
                log_move(rec, self._moves, pts,
                         status="warn" if d.status == "recovery" else d.status,
                         label=f"{cmd.tag} {cmd.name}: {d.status}, clearance {clear}",
                         clearance_mm=d.clearance_mm if checked else None,
                         allowed=d.allowed, probing=probing)
        if d.status == "recovery":
            log_event(rec, f"{cmd.tag} {cmd.name} allowed as a {d.reason}", level="WARN")
        if not d.allowed and not d.mirror:
            log_refused(rec, f"{cmd.tag} {cmd.name} refused: {d.reason}")

    def position(self, p_mm: np.ndarray | None,
                  head_angles_deg: Sequence[float] = (0.0, 0.0)) -> None:
        rec = self.recorder
        if not rec.enabled or p_mm is None:
            return
        rec.set_time(paths.CMM_TIME, seconds=time.monotonic() - self.t0)
        log_probe_pose(rec, p_mm, head_angles_deg)

    def event(self, text: str, *, level: str = "INFO") -> None:
        log.info("guard: %s", text)
        rec = self.recorder
        if rec.enabled:
            rec.set_time(paths.CMM_TIME, seconds=time.monotonic() - self.t0)
            log_event(rec, text, level=level)

    def log_scene(self, world: World, probe: ProbeSpec | None) -> None:
        rec = self.recorder
        if not rec.enabled:
            return
        rec.set_time(paths.CMM_TIME, seconds=0.0)
        log_table(rec, world)
        log_objects(rec, world.objects)
        if probe is not None:
            log_probe(rec, probe)


def _formats(cmd: Command) -> bool:
    try:
        cmd.format()
    except (ValueError, TypeError):
        return False
    return True


