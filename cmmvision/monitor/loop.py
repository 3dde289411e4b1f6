"""The live monitor: camera frames and CMM positions in, a verdict per position out.

::

    monitor = Monitor(scene, world, engine, tracker, recorder, config, guard=guard)
    monitor.on_frame(image, t)          # tracker -> world updates (objects, unknowns)
    v = monitor.on_position(xyz, t)     # clearance now and over the braking envelope
    monitor.status, monitor.blind       # 'clear' / 'warn' / 'stop' / 'blind', and why
    Guard(world, world_ok=monitor.world_ok)   # or pass guard=: set_blind / clear_blind

Per position (:meth:`Monitor.on_position`):

1. the velocity is the finite difference over the last ``velocity_window_s``
   of positions (a position log or ``OnMoveReportE`` carries positions only);
2. the clearance now is :meth:`Engine.clearance` at the tip;
3. the braking envelope is the straight path the tip still covers while
   braking, ``d = v t_r + v^2 / (2 a)`` along the velocity
   (:class:`~cmmvision.monitor.policy.BrakingModel`), cut at the end point
   of the commanded move when the guard knows it (``commanded``, e.g.
   :meth:`Guard.commanded_legs`; :func:`~cmmvision.monitor.policy.commanded_stop`:
   a move decelerates to stand still at its end point, so it does not reach
   what lies beyond; on a probing leg of a PtMeas or scan the tip may touch),
   checked as one exact swept move
   (:meth:`Engine.check_move`) unless the clearance now exceeds
   ``d + clearance_mm`` (a translation by at most ``d`` cannot lower a
   distance by more than ``d``, so the sweep could only say clear);
4. :func:`~cmmvision.monitor.policy.judge_position` gives clear / warn / stop
   with the probe part, the object and the distance.  At or below
   ``probing_speed_mm_s`` the tip may touch (PtMeas); the other parts may not.

Per frame (:meth:`Monitor.on_frame`): the tracker (markers, unknown
obstacles; the machine and the probe at the current position are masked out)
reports, :func:`~cmmvision.tracking.tracker.apply_report` updates the World,
and the last position is judged again against the new world.

Watchdogs (:class:`~cmmvision.monitor.policy.Watchdogs`): no frame for
``frame_timeout_s`` or no position for ``position_timeout_s`` (or none yet)
makes the monitor ``blind``.  A blind monitor marks a guard in the same
process stale (:meth:`Guard.set_blind`), so it refuses motion (fail closed),
unless ``blind_is_stop`` is False.  :meth:`Monitor.tick` runs the watchdogs
without new data (a driver calls it periodically); :meth:`Monitor.world_ok`
is the same check shaped as the guard's ``world_ok`` hook.

Time.  Every entry point takes the time ``t`` of its sample, in seconds of one
clock (the injected ``clock``, default :func:`time.monotonic` from the monitor's
creation, is used when ``t`` is omitted), so replays and tests are deterministic.

Rerun (through :class:`~cmmvision.viz.rerun_log.Recorder`, two timelines:
``cmm_time`` in seconds and ``frame``): ``world/camera/image`` (JPEG frames,
``markers`` outlines, ``unknown`` changed regions), ``world/cell/...`` (table,
objects at their tracked poses, unknown obstacles, machine parts, probe,
braking ``envelope``), ``metrics/clearance_mm/{now,envelope}``,
``metrics/braking_mm``, ``metrics/speed_mm_s``, ``metrics/status_level`` and
the ``events`` text log.  The clearances are logged at every position; the 3D
poses and the other scalars at most every ``pose_log_interval_s`` (and at
every status change).  Paths are separate from
the guard's (``world/objects``, ``world/probe/tip``) so both can share one
recording.

The monitor is single-threaded: call it from one thread (the event loop).
:meth:`Monitor.track` alone (pure computation on the tracker) may run in a
worker thread, followed by :meth:`Monitor.apply_frame` in the loop thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import trimesh

from cmmvision.collision.engine import Engine, MoveCheck
from cmmvision.collision.probe import head_rotation, probe_meshes
from cmmvision.exceptions import CollisionError
from cmmvision.monitor import margins as margin_rules
from cmmvision.monitor.policy import (
    MONITOR_STATUSES,
    BrakingModel,
    CommandedLegs,
    PositionVerdict,
    Watchdogs,
    commanded_stop,
    judge_position,
    stands_where_commanded,
)
from cmmvision.viz import paths
from cmmvision.viz.rerun_log import (
    Recorder,
    color,
    log_detections,
    log_event,
    log_machine,
    log_machine_pose,
    log_objects,
    log_probe,
    log_probe_pose,
    log_table,
)

if TYPE_CHECKING:  # pragma: no cover
    from cmmvision.collision.scene import Scene
    from cmmvision.collision.world import World
    from cmmvision.monitor.watch import SelfCheck
    from cmmvision.tracking.tracker import FrameReport, WorkspaceTracker

__all__ = ["MonitorConfig", "PositionReport", "FrameResult", "Monitor", "RunStats", "probe_meshes",
           "replay", "run_live"]

STATUS_LEVEL = {s: i for i, s in enumerate(MONITOR_STATUSES)}
_TIP = "tip"


@dataclass(frozen=True)
class MonitorConfig:
    """Settings of the live monitor.

    Parameters
    ----------
    braking : BrakingModel
        Deceleration and reaction time of the braking envelope.
    watchdogs : Watchdogs
        Frame and position timeouts; whether blind refuses motion.
    velocity_window_s : float
        The velocity is estimated over this span of positions, s.
    probing_speed_mm_s : float
        At or below this speed the tip may touch (probing); 0 never allows it.
    exact_envelope : bool
        Measure the envelope's clearance even when it is above ``clearance_mm``
        (slower; otherwise it is only known to be at least that).
    jpeg_quality : int
        JPEG quality of the logged camera images (1..100).
    image_every : int
        Log every n-th camera image (detections and regions are logged for all);
        the default 2 keeps 15 of 30 frames per second, half the file and the
        JPEG time.
    pose_log_interval_s : float
        Smallest interval between logged 3D poses of the probe and machine, s.
    """

    braking: BrakingModel = field(default_factory=BrakingModel)
    watchdogs: Watchdogs = field(default_factory=Watchdogs)
    velocity_window_s: float = 0.03
    probing_speed_mm_s: float = 10.0
    exact_envelope: bool = False
    jpeg_quality: int = 70
    image_every: int = 2
    pose_log_interval_s: float = 1.0 / 30.0

    def __post_init__(self) -> None:
        if not self.velocity_window_s > 0:
            raise ValueError(f"velocity_window_s must be positive, got {self.velocity_window_s}")
        if not 1 <= int(self.jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be 1..100, got {self.jpeg_quality}")
        if int(self.image_every) < 1:
            raise ValueError(f"image_every must be >= 1, got {self.image_every}")


@dataclass(frozen=True)
class PositionReport:
    """One judged position.

    Attributes
    ----------
    t_s : float
    tip_mm : ndarray, shape (3,)
        Tip centre, CMM coordinates, mm.
    velocity_mm_s : ndarray, shape (3,)
    verdict : PositionVerdict
        The geometric verdict (clear / warn / stop) with its reason.
    status : str
        ``verdict.status``, or ``'blind'`` while a watchdog fires.
    blind : str or None
        Why the monitor is blind.
    check_ms : float
        Time spent in the engine for this position, ms.
    commanded_stop_mm : ndarray, shape (3,), or None
        The commanded end point the braking envelope was cut at (None: the
        full braking distance was swept).
    margin_mm : float
        The uncertainty margin of the object that decided (0: none); its
        distances are to the object grown by it (:mod:`cmmvision.monitor.margins`).
    """

    t_s: float
    tip_mm: np.ndarray
    velocity_mm_s: np.ndarray
    verdict: PositionVerdict
    status: str
    blind: str | None
    check_ms: float
    commanded_stop_mm: np.ndarray | None = None
    margin_mm: float = 0.0

    def to_json(self) -> dict[str, Any]:
        v = self.verdict
        env = v.envelope_clearance_mm
        out = {"t_s": round(self.t_s, 6), "tip_mm": [round(float(x), 4) for x in self.tip_mm],
                "speed_mm_s": round(v.speed_mm_s, 3), "status": self.status,
                "verdict": v.status, "reason": v.reason, "probe_part": v.probe_part,
                "object": v.object, "clearance_mm": _num(v.clearance_mm),
                "envelope_clearance_mm": None if env is None else _num(env),
                "braking_mm": round(v.braking_mm, 4),
                "envelope_mm": None if v.envelope_mm is None else round(v.envelope_mm, 4),
                "commanded_stop_mm": None if self.commanded_stop_mm is None
                else [round(float(x), 4) for x in self.commanded_stop_mm],
                "blind": self.blind}
        if self.margin_mm > 0:
            out["margin_mm"] = round(self.margin_mm, 4)
        return out


@dataclass(frozen=True)
class FrameResult:
    """One processed camera frame.

    Attributes
    ----------
    t_s : float
    index : int
        Frame sequence number (the ``frame`` timeline).
    report : FrameReport
        What the tracker saw.
    changes : int
        World updates made (moved objects, added and removed obstacles).
    events : tuple of str
        The event lines this frame produced.
    track_ms, total_ms : float
        Tracker time and the whole frame's time (tracking, world update, logging), ms.
    """

    t_s: float
    index: int
    report: FrameReport
    changes: int
    events: tuple[str, ...]
    track_ms: float
    total_ms: float


def _num(x: float) -> float | None:
    return round(float(x), 4) if math.isfinite(x) else None


class Monitor:
    """The live monitor (see the module docstring).

    Parameters
    ----------
    scene : Scene
        The cell (machine model, probe, safety thresholds, object meshes).
    world : World
        The live collision world; the monitor updates it from the tracker.
    engine : Engine, optional
        Default ``Engine(world)``; used from the monitor's thread only.
    tracker : WorkspaceTracker, optional
        Without one, no frames are expected (the frame watchdog is off).
    recorder : Recorder, optional
        Rerun logging (default: disabled).
    config : MonitorConfig, optional
    guard : Guard, optional
        A guard in the same process: marked stale while the monitor is blind.
    clock : callable returning seconds, optional
        Used where a time is not given; default :func:`time.monotonic` counted
        from the monitor's creation (so ``cmm_time`` starts near 0).
    on_status : callable (PositionReport) -> None, optional
        Called when the status changes.
    on_report : callable (PositionReport) -> None, optional
        Called with every judged position (also the re-judgement after a world change).
    commanded : callable returning CommandedLegs or None, optional
        The legs of the commanded moves still open at the CMM
        (:meth:`Guard.commanded_legs`): the braking envelope is cut at the end
        of the leg the machine is on, and the tip may touch on a probing leg.
        Default: the ``guard``'s, when one is given; without either, the full
        braking distance is swept.  May be set later (``monitor.commanded = ...``).
    self_check : SelfCheck, optional
        The camera's reference watch and calibration file
        (:mod:`cmmvision.monitor.watch`): a knocked camera is marked stale, and the
        ``guard`` refuses every move that depends on it (:meth:`plan_ok`) until a
        re-calibration (the file replaced, or :meth:`set_calibration`).
    """

    def __init__(self, scene: Scene, world: World, engine: Engine | None = None,
                 tracker: WorkspaceTracker | None = None, recorder: Recorder | None = None,
                 config: MonitorConfig | None = None, *, guard: Any = None,
                 clock: Callable[[], float] | None = None,
                 on_status: Callable[[PositionReport], Any] | None = None,
                 on_report: Callable[[PositionReport], Any] | None = None,
                 commanded: Callable[[], Any] | None = None,
                 self_check: SelfCheck | None = None) -> None:
        self.scene = scene
        self.world = world
        self.engine = engine if engine is not None else Engine(world)
        self.tracker = tracker
        self.recorder = recorder or Recorder.disabled()
        self.config = config or MonitorConfig()
        self.guard = guard
        if clock is None:
            origin = time.monotonic()

            def clock() -> float:
                return time.monotonic() - origin
        self.clock = clock
        self.on_status = on_status
        self.on_report = on_report
        if commanded is None and guard is not None:
            commanded = getattr(guard, "commanded_legs", None)
        self.commanded = commanded
        self.events: deque[tuple[float, str, str]] = deque(maxlen=10000)
        self.positions = 0
        self.frames = 0
        self._history: deque[tuple[float, np.ndarray]] = deque()
        self._velocity = np.zeros(3)
        self._last_position: PositionReport | None = None
        self._last_frame: FrameResult | None = None
        self._last_frame_t: float | None = None
        self._last_position_t: float | None = None
        self._blind: str | None = None
        self._status = "blind"
        self._head: tuple[float, float] | None = None
        self._probe_local = probe_meshes(self.engine.probe)
        self._probe_cache: tuple[tuple[Any, ...], list[trimesh.Trimesh]] | None = None
        self._pose_logged_t = -math.inf
        self._detected: dict[str, bool] = {}
        self._held_unknown: set[str] = set()
        self._skip_logged = False
        cal = getattr(tracker, "cmm2camera", None)
        self._margins = None if cal is None else margin_rules.MarginBook(
            scene.safety.uncertainty_k, cal, getattr(tracker, "covariance", None))
        self.self_check = self_check
        decider = getattr(guard, "decider", None)
        if self_check is not None and decider is not None:
            decider.plan_ok = self.plan_ok
        self._log_static()
        self._start_blind()

    # ------------------------------------------------------------ state
    @property
    def status(self) -> str:
        """``'clear'``, ``'warn'``, ``'stop'`` or ``'blind'`` (blind until both inputs arrive)."""
        return self._status

    @property
    def blind(self) -> str | None:
        """Why the monitor is blind, or None."""
        return self._blind

    @property
    def last_position(self) -> PositionReport | None:
        return self._last_position

    @property
    def last_frame(self) -> FrameResult | None:
        return self._last_frame

    @property
    def head_angles_deg(self) -> tuple[float, float]:
        """The head angles used for the checks (the engine's probe unless set)."""
        if self._head is not None:
            return self._head
        a, b = self.engine.probe.head_angles_deg
        return float(a), float(b)

    def set_head_angles(self, head_angles_deg: Sequence[float]) -> None:
        """The head was indexed to (A, B) degrees."""
        a, b = (float(x) for x in head_angles_deg)
        self._head = (a, b)
        self._probe_cache = None

    # -------------------------------------------------------- watchdogs
    def tick(self, t: float | None = None) -> str | None:
        """Run the watchdogs at time ``t`` (default: the clock); returns the blind reason."""
        tt = self.clock() if t is None else float(t)
        self._poll_calibration(tt)
        self._update_blind(tt)
        return self._blind

    # ------------------------------------------------------- self-check
    @property
    def stale_cameras(self) -> dict[str, str]:
        """Cameras marked stale (knocked), with why."""
        sc = self.self_check
        return {} if sc is None or sc.stale is None else {sc.name: sc.stale}

    def plan_ok(self, plan: Any) -> str | None:
        """The guard's per-move hook: why ``plan`` may not run (it depends on a stale
        camera: the camera sees some of the space it sweeps, the probe and
        ``clearance_mm`` around its tip path included), or None."""
        sc = self.self_check
        if sc is None or sc.stale is None:
            return None
        pts = [getattr(st, k) for st in plan.steps for k in ("start_mm", "end_mm")
               if getattr(st, k, None) is not None]
        reach = self.engine.probe.total_length_mm + self.engine.safety.clearance_mm
        return sc.plan_reason(pts, reach)

    def set_calibration(self, calibration: Any, t: float | None = None) -> None:
        """A re-calibration of the camera: the tracker, the margins and the reference
        watch use it; obstacles the old one placed are dropped (the next frame places
        them anew) and the camera is no longer stale."""
        tt = self.clock() if t is None else float(t)
        tr = self.tracker
        if tr is not None and hasattr(tr, "set_calibration"):
            tr.set_calibration(calibration)
        for obj in self.world.objects:
            if obj.origin == "obstacle":
                self.world.remove(obj.name)
        self._held_unknown = set()
        if self._margins is not None:
            self._margins = margin_rules.MarginBook(
                self.scene.safety.uncertainty_k, calibration.cmm2camera,
                getattr(calibration, "covariance", None))
        sc = self.self_check
        if sc is not None and (sc.watch.cmm2camera is not calibration.cmm2camera):
            sc.watch.set_calibration(calibration.cmm2camera,
                                     getattr(calibration, "covariance", None))
        name = sc.name if sc is not None else "camera"
        self._event(tt, f"camera {name} re-calibrated: the new calibration is in use, its "
                        "reference is measured anew")

    def _poll_calibration(self, t: float) -> None:
        sc = self.self_check
        if sc is None:
            return
        cal = sc.poll(t)
        if cal is not None:
            self.set_calibration(cal, t)
        elif sc.problem is not None:
            self._event(t, sc.problem, "WARN")
            sc.problem = None

    def _self_check_frame(self, frame: np.ndarray, t: float) -> None:
        sc = self.self_check
        if sc is None:
            return
        self._poll_calibration(t)
        was = sc.stale
        sc.watch.observe(frame, t)
        if sc.stale is not None and was is None:
            self._event(t, sc.stale, "ERROR")

    def world_ok(self) -> str | None:
        """The guard's ``world_ok`` hook: the blind reason when blind counts as stop."""
        why = self.tick()
        return why if why is not None and self.config.watchdogs.blind_is_stop else None

    def _update_blind(self, t: float) -> None:
        frame_t = self._last_frame_t if self.tracker is not None else t
        reason = self.config.watchdogs.check(t, frame_t, self._last_position_t)
        was = self._blind
        self._blind = reason
        guard = self.guard if self.config.watchdogs.blind_is_stop else None
        if reason is not None and was is None:
            self._event(t, f"monitor blind: {reason}", "WARN")
            if guard is not None:
                guard.set_blind(reason)
        elif reason is None and was is not None:
            self._event(t, "monitor live: camera and positions fresh" if self.tracker
                        is not None else "monitor live: positions fresh")
            if guard is not None:
                guard.clear_blind()
        if reason is not None and self._status != "blind":
            self._set_status("blind", t)
        elif reason is None and self._status == "blind" and self._last_position is not None:
            self._set_status(self._last_position.verdict.status, t)

    def _start_blind(self) -> None:
        waiting = "no CMM position yet" if self.tracker is None else \
            "no camera frame yet; no CMM position yet"
        self._blind = waiting
        t = self.clock()
        self._event(t, f"monitor blind: {waiting}", "WARN")
        if self.guard is not None and self.config.watchdogs.blind_is_stop:
            self.guard.set_blind(waiting)

    # -------------------------------------------------------- positions
    def _velocity_at(self, t: float, p: np.ndarray) -> np.ndarray:
        hist = self._history
        if hist and (t - hist[-1][0] > self.config.watchdogs.position_timeout_s
                     or t < hist[-1][0]):
            hist.clear()  # a gap (or time going back): the old samples say nothing
            self._velocity = np.zeros(3)
        hist.append((t, p))
        window = self.config.velocity_window_s
        while len(hist) > 2 and t - hist[1][0] >= window:
            hist.popleft()
        t0, p0 = hist[0]
        if t - t0 > 0:
            self._velocity = (p - p0) / (t - t0)
        return self._velocity

    def on_position(self, tip_mm: Sequence[float] | np.ndarray, t: float | None = None, *,
                    head_angles_deg: Sequence[float] | None = None,
                    velocity_mm_s: Sequence[float] | np.ndarray | None = None
                    ) -> PositionReport:
        """Judge a new CMM position.

        Parameters
        ----------
        tip_mm : array_like, shape (3,), mm
            Tip centre in CMM (machine) coordinates.
        t : float, optional
            Sample time, s (default: the clock).
        head_angles_deg : (A, B), optional
            The head angles, when they changed.
        velocity_mm_s : array_like, shape (3,), optional
            The tip's velocity, from a source that knows it (the virtual CMM);
            otherwise the finite difference over ``velocity_window_s``.

        Returns
        -------
        PositionReport
        """
        p = np.asarray(tip_mm, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(p)):
            raise ValueError(f"tip_mm must be finite, got {p}")
        t = self.clock() if t is None else float(t)
        if head_angles_deg is not None:
            self.set_head_angles(head_angles_deg)
        v = self._velocity_at(t, p).copy()
        if velocity_mm_s is not None:
            given = np.asarray(velocity_mm_s, dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(given)):
                raise ValueError(f"velocity_mm_s must be finite, got {given}")
            v = given.copy()
        self._last_position_t = t
        self.positions += 1
        return self._judge(p, v, t)

    def _judge(self, p: np.ndarray, v: np.ndarray, t: float) -> PositionReport:
        cfg = self.config
        head = self.head_angles_deg
        t0 = time.perf_counter()
        legs = self._commanded_legs()
        if stands_where_commanded(p, legs):
            v = np.zeros(3)  # the CMM reported the move done here: the machine stands
        speed = float(np.linalg.norm(v))
        moving = speed >= cfg.braking.min_speed_mm_s and speed > 0
        braking = cfg.braking.distance_mm(speed) if moving else 0.0
        probing = moving and speed <= cfg.probing_speed_mm_s or \
            (not moving and cfg.probing_speed_mm_s > 0)
        stop = self._commanded_stop(p, v, legs) if moving and braking > 0 else None
        length = braking if stop is None else min(braking, stop[1])
        if stop is not None and stop[2]:
            probing = True  # a PtMeas search / retract or a scan: the tip may touch
        margins = margin_rules.margins_of(self.engine)
        safety = self.engine.safety
        try:
            now, _ = margin_rules.inflate_clearance(
                self.engine.clearance(p, head, within_mm=safety.clearance_mm
                                      + margin_rules.largest_margin(margins)),
                margins)
            envelope = None
            if moving and braking > 0 and not cfg.exact_envelope \
                    and now.min_clearance_mm - length >= self.engine.safety.clearance_mm:
                # a translation by at most d lowers any distance by at most d: the
                # envelope stays beyond clearance_mm, no sweep needed
                envelope = MoveCheck(math.inf, None, None)
            elif moving and braking > 0:
                if stop is None:
                    end = p + v * (braking / speed)
                elif stop[1] < braking:
                    end = stop[0]  # the leg's end: the machine stands still there
                else:
                    end = p + stop[3] * braking  # along the commanded leg
                skip = (lambda obj, part: part == _TIP) if probing else None
                envelope = margin_rules.check_move(self.engine, p, end, head,
                                                   clearance=cfg.exact_envelope, skip=skip,
                                                   margins=margins).check
            verdict = judge_position(now, envelope, self.engine.safety, braking_mm=braking,
                                     speed_mm_s=speed, tip_may_touch=probing,
                                     envelope_mm=length if length < braking else None)
        except CollisionError as exc:  # fail closed: an engine failure is a stop
            verdict = PositionVerdict("stop", f"collision check failed: {exc}", None, None,
                                      0.0, None, braking, speed)
        check_ms = 1e3 * (time.perf_counter() - t0)
        m_used = margins.get(verdict.object, 0.0) if verdict.object else 0.0
        if m_used > 0 and verdict.status != "clear":
            verdict = replace(verdict, reason=f"{verdict.reason} (uncertainty margin "
                                              f"{m_used:.3f} mm of {verdict.object} included)")
        self._update_blind(t)
        status = "blind" if self._blind is not None else verdict.status
        report = PositionReport(t, p, v, verdict, status, self._blind, check_ms,
                                None if verdict.envelope_mm is None or stop is None
                                else stop[0], m_used)
        self._last_position = report
        self._log_position(report)
        if status != self._status:
            self._set_status(status, t, report)
        if self.on_report is not None:
            self.on_report(report)
        return report

    def _commanded_legs(self) -> CommandedLegs | None:
        """The guard's commanded legs, or None (fail closed: a failing ``commanded``
        hook, or anything but :class:`CommandedLegs`, counts as not known)."""
        if self.commanded is None:
            return None
        try:
            legs = self.commanded()
        except Exception:  # noqa: BLE001 - any failure means: not known
            return None
        return legs if isinstance(legs, CommandedLegs) else None

    @staticmethod
    def _commanded_stop(p: np.ndarray, v: np.ndarray, legs: CommandedLegs | None
                        ) -> tuple[np.ndarray, float, bool, np.ndarray] | None:
        """The commanded leg the machine is on: (its end, the distance to it, whether
        the tip may touch, the direction to sweep), or None (the full envelope along
        the velocity)."""
        found = commanded_stop(p, v, legs)
        if found is None or legs is None:
            return None
        i, dist, direction = found
        return legs.ends_mm[i].copy(), dist, legs.tip_may_touch[i], direction

    def _set_status(self, status: str, t: float | None, report: PositionReport | None = None
                    ) -> None:
        old, self._status = self._status, status
        if report is None:
            report = self._last_position
        if status in ("clear", "warn", "stop") and report is not None:
            level = {"clear": "INFO", "warn": "WARN", "stop": "ERROR"}[status]
            self._event(t, f"{old} -> {status}: {report.verdict.reason}", level)
        if self.on_status is not None and report is not None:
            self.on_status(report)

    # ----------------------------------------------------------- frames
    def _pivot(self) -> np.ndarray | None:
        if self._last_position is None:
            return None
        return self.engine.probe.pivot_mm(self._last_position.tip_mm, self.head_angles_deg)

    def _probe_in_cmm(self) -> list[trimesh.Trimesh]:
        if self._last_position is None:
            return []
        tip = self._last_position.tip_mm
        key = (tuple(np.round(tip, 2)), self.head_angles_deg)
        if self._probe_cache is not None and self._probe_cache[0] == key:
            return self._probe_cache[1]
        m = np.eye(4)
        m[:3, :3] = head_rotation(self.head_angles_deg)
        m[:3, 3] = tip
        meshes = [mesh.copy().apply_transform(m) for _, mesh in self._probe_local]
        self._probe_cache = (key, meshes)
        return meshes

    def track(self, frame: np.ndarray) -> FrameReport:
        """Run the tracker on one frame (no world update; may run in a worker thread).

        Raises
        ------
        RuntimeError
            If the monitor has no tracker.
        """
        if self.tracker is None:
            raise RuntimeError("this monitor has no tracker (no camera)")
        pivot = self._pivot() if self.world.machine is not None else None
        return self.tracker.process(frame, machine_pivot_mm=pivot,
                                    extra_meshes_cmm=self._probe_in_cmm())

    def on_frame(self, frame: np.ndarray, t: float | None = None) -> FrameResult:
        """Track one camera frame and bring the world up to date.

        Parameters
        ----------
        frame : ndarray, shape (H, W), uint8
        t : float, optional
            Capture time, s (default: the clock).

        Returns
        -------
        FrameResult
        """
        t = self.clock() if t is None else float(t)
        t0 = time.perf_counter()
        self._self_check_frame(frame, t)
        if self._last_position is None:
            return self._skip_frame(t, t0)
        report = self.track(frame)
        track_ms = 1e3 * (time.perf_counter() - t0)
        return self.apply_frame(report, t, frame=frame, track_ms=track_ms, started=t0)

    def _skip_frame(self, t: float, t0: float) -> FrameResult:
        """A frame before any position: the machine and probe cannot be masked out, so
        it is not tracked (they would become unknown obstacles); it still feeds the
        frame watchdog."""
        from cmmvision.tracking.tracker import FrameReport

        index = self.frames
        self.frames += 1
        if not self._skip_logged:
            self._skip_logged = True
            self._event(t, "frame not tracked: no CMM position yet (the machine cannot be "
                           "masked out)", "WARN")
        self._last_frame_t = t
        self._update_blind(t)
        result = FrameResult(t, index, FrameReport(-1, (), (), ()), 0, (), 0.0,
                             1e3 * (time.perf_counter() - t0))
        self._last_frame = result
        return result

    def apply_frame(self, report: FrameReport, t: float, *, frame: np.ndarray | None = None,
                    track_ms: float = 0.0, started: float | None = None) -> FrameResult:
        """Apply a tracker report to the world, log it, and judge the position again.

        Parameters
        ----------
        report : FrameReport
        t : float
            Capture time of the frame, s.
        frame : ndarray, optional
            The image, for the log.
        track_ms : float
            Time the tracker took (for the result).
        """
        from cmmvision.tracking.tracker import apply_report

        t0 = time.perf_counter() if started is None else started
        index = self.frames
        self.frames += 1
        rec = self.recorder
        rec.set_time(paths.FRAME, sequence=index)
        rec.set_time(paths.CMM_TIME, seconds=t)
        changes = apply_report(report, self.world)
        events = self._frame_events(report, t)
        moved: dict[str, float] = {}
        if self._margins is not None:
            moved = self._margins.update(report, self.world)
            for name, m in moved.items():
                text = f"uncertainty margin of {name}: {m:.3f} mm " \
                       f"(k = {self._margins.k_sigma:g})"
                events.append(text)
                self._event(t, text)
        self._last_frame_t = t
        self._log_frame(report, frame, index)
        self._update_blind(t)
        if (changes or moved) and self._last_position is not None:
            last = self._last_position
            self._judge(last.tip_mm, last.velocity_mm_s, max(t, last.t_s))
        result = FrameResult(t, index, report, changes, tuple(events), track_ms,
                             1e3 * (time.perf_counter() - t0))
        self._last_frame = result
        rec.scalar(paths.FRAME_MS, result.total_ms)
        return result

    def _frame_events(self, report: FrameReport, t: float) -> list[str]:
        from cmmvision.tracking.markers import deviation_text

        out: list[tuple[str, str]] = []
        for obs in report.objects:
            before = self._detected.get(obs.name)
            if not obs.detected and before is not False:
                out.append(("WARN", f"{obs.name}: {obs.why or 'not detected'}"))
            elif obs.detected and before is False:
                out.append(("INFO", f"{obs.name}: marker {obs.marker_id} seen again"))
            self._detected[obs.name] = obs.detected
            if obs.changed and obs.pose is not None:
                out.append(("WARN" if (obs.deviation_mm or 0.0) > _max_dev(self) else "INFO",
                            deviation_text(obs.name, obs.pose.translation, obs.deviation_mm,
                                           obs.deviation_deg)))
        held = {u.name for u in report.unknown}
        for u in report.unknown:
            if u.name not in self._held_unknown:
                lo, hi = u.region.aabb_mm
                out.append(("WARN", f"unknown obstacle {u.name} added: box "
                                    f"[{lo[0]:.0f}, {lo[1]:.0f}, {lo[2]:.0f}] - "
                                    f"[{hi[0]:.0f}, {hi[1]:.0f}, {hi[2]:.0f}] mm"))
        for name in report.removed:
            out.append(("INFO", f"unknown obstacle {name} removed (region clear)"))
        self._held_unknown = held
        for level, text in out:
            self._event(t, text, level)
        return [text for _, text in out]

    # ---------------------------------------------------------- logging
    def _event(self, t: float | None, text: str, level: str = "INFO") -> None:
        tt = self.clock() if t is None else t
        self.events.append((tt, level, text))
        rec = self.recorder
        if rec.enabled:
            rec.set_time(paths.CMM_TIME, seconds=tt)
            log_event(rec, text, level=level)

    def _log_static(self) -> None:
        rec = self.recorder
        if not rec.enabled:
            return
        rec.set_time(paths.CMM_TIME, seconds=0.0)
        rec.set_time(paths.FRAME, sequence=0)
        log_table(rec, self.world)
        log_objects(rec, self.world.objects)
        log_probe(rec, self.engine.probe)
        log_machine(rec, self.world.machine)
        tr = self.tracker
        if tr is not None:
            cam = tr.camera
            c2w = tr.cmm2camera.inverse()
            rec.transform(paths.CAMERA, c2w.rotation, c2w.translation, static=True)
            rec.pinhole(paths.CAMERA_IMAGE, cam.matrix, cam.width, cam.height,
                        image_plane_distance=150.0)

    def _log_position(self, r: PositionReport) -> None:
        rec = self.recorder
        if not rec.enabled:
            return
        rec.set_time(paths.CMM_TIME, seconds=r.t_s)
        v = r.verdict
        cap = paths.CLEARANCE_CAP_MM
        rec.scalar(paths.clearance_path("now"), min(v.clearance_mm, cap))
        if v.envelope_clearance_mm is not None:
            rec.scalar(paths.clearance_path("envelope"), min(v.envelope_clearance_mm, cap))
        if r.t_s - self._pose_logged_t < self.config.pose_log_interval_s \
                and r.status == self._status:
            return
        self._pose_logged_t = r.t_s
        rec.scalar(paths.BRAKING, v.braking_mm)
        rec.scalar(paths.SPEED, v.speed_mm_s)
        rec.scalar(paths.STATUS_LEVEL, STATUS_LEVEL[r.status])
        log_probe_pose(rec, r.tip_mm, self.head_angles_deg)
        machine = self.world.machine
        if machine is not None:
            log_machine_pose(rec, machine, self.engine.probe.pivot_mm(r.tip_mm,
                                                                     self.head_angles_deg))
        speed = v.speed_mm_s
        if r.commanded_stop_mm is not None:
            rec.lines3d(paths.ENVELOPE, [np.array([r.tip_mm, r.commanded_stop_mm])],
                        rgba=[color(r.status)], radii=[1.5])
        elif v.braking_mm > 0 and speed > 0:
            end = r.tip_mm + r.velocity_mm_s * (v.braking_mm / speed)
            rec.lines3d(paths.ENVELOPE, [np.array([r.tip_mm, end])],
                        rgba=[color(r.status)], radii=[1.5])
        else:
            rec.points3d(paths.ENVELOPE, r.tip_mm, rgba=[color(r.status)], radii=[3.0])

    def _log_frame(self, report: FrameReport, frame: np.ndarray | None, index: int) -> None:
        rec = self.recorder
        if not rec.enabled:
            return
        cfg = self.config
        if frame is not None and index % cfg.image_every == 0:
            _log_jpeg(rec, paths.CAMERA_IMAGE, frame, cfg.jpeg_quality)
        log_detections(rec, report)
        for u in report.unknown:
            if u.changed and u.name in self.world:
                hull = self.world.get(u.name).mesh
                rec.mesh(paths.unknown_path(u.name), hull.vertices, hull.faces,
                         rgba=color("unknown"), static=False)
        for name in report.removed:
            rec.log(paths.unknown_path(name), rec.rr.Clear(recursive=True))

    def close(self) -> None:
        """Close the recorder (flushes the .rrd)."""
        self.recorder.close()


def _log_jpeg(rec: Recorder, entity: str, image: np.ndarray, quality: int) -> None:
    """Log a frame as JPEG encoded by OpenCV (about twice as fast as the SDK's encoder)."""
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = (img / max(1, int(img.max())) * 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        rec.image(entity, img, jpeg_quality=quality)
        return
    rec.log(entity, rec.rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))


def _max_dev(monitor: Monitor) -> float:
    tr = monitor.tracker
    return float(tr.max_deviation_mm) if tr is not None else 2.0


# ------------------------------------------------------------------ drivers
@dataclass
class RunStats:
    """What a driver did: counts, per-event processing times and lag.

    ``lag_ms`` is, per event, how long after its timestamp it was done
    (replay: in a simulated real-time schedule where each event starts when
    both it has arrived and the previous one is done; live: wall clock).
    """

    positions: int = 0
    frames: int = 0
    dropped: int = 0
    position_ms: list[float] = field(default_factory=list)
    frame_ms: list[float] = field(default_factory=list)
    lag_ms: list[float] = field(default_factory=list)
    duration_s: float = 0.0

    def summary(self) -> dict[str, Any]:
        def q(xs: list[float], p: float) -> float | None:
            return round(float(np.percentile(xs, p)), 3) if xs else None

        return {"positions": self.positions, "frames": self.frames, "dropped": self.dropped,
                "duration_s": round(self.duration_s, 3),
                "position_ms_median": q(self.position_ms, 50),
                "frame_ms_median": q(self.frame_ms, 50),
                "lag_ms_median": q(self.lag_ms, 50), "lag_ms_p99": q(self.lag_ms, 99),
                "lag_ms_max": round(max(self.lag_ms), 3) if self.lag_ms else None}


def replay(monitor: Monitor, frames: Any = (), positions: Any = (), *,
           duration_s: float | None = None,
           timer: Callable[[], float] = time.perf_counter,
           stats: RunStats | None = None) -> RunStats:
    """Feed recorded frames and positions to the monitor in timestamp order, at full speed.

    Parameters
    ----------
    monitor : Monitor
    frames : iterable of (t_s, image or callable returning an image)
    positions : iterable of PositionSample or (t_s, xyz)
    duration_s : float, optional
        Stop after this much recorded time (from the first sample).
    timer : callable returning seconds
        Measures each event's processing time (``time.thread_time`` gives the
        lag on an otherwise idle core).
    stats : RunStats, optional
        Filled in as the run goes (so an interrupted run keeps what it counted).

    The run ends with the last position (or, without positions, the last frame).

    Returns
    -------
    RunStats
        ``lag_ms`` as if the samples arrived in real time: an event starts at
        ``max(its time, the previous event's end)``, so a lag that stays small
        means the monitor keeps up.
    """
    stats = RunStats() if stats is None else stats
    fi = iter(frames)
    pi = iter(positions)

    def nxt(it: Any) -> Any:
        item = next(it, None)
        if item is None:
            return None
        t, payload = (item.t_s, item.tip_mm) if hasattr(item, "tip_mm") else item
        return float(t), payload

    f, p = nxt(fi), nxt(pi)
    start = min(x[0] for x in (f, p) if x is not None) if (f or p) else 0.0
    busy_until = -math.inf
    last_t = start
    had_positions = p is not None
    while f is not None or p is not None:
        if had_positions and p is None:
            break  # the positions define the run (a simulated camera never ends)
        take_frame = p is None or (f is not None and f[0] < p[0])
        t, payload = f if take_frame else p  # type: ignore[misc]
        if duration_s is not None and t - start > duration_s:
            break
        img: Any = None
        if take_frame:
            img = payload() if callable(payload) else payload  # rendering is not timed
        t0 = timer()
        if take_frame:
            monitor.on_frame(img, t)
            stats.frames += 1
            f = nxt(fi)
        else:
            monitor.on_position(payload, t)
            stats.positions += 1
            p = nxt(pi)
        dt = timer() - t0
        (stats.frame_ms if take_frame else stats.position_ms).append(1e3 * dt)
        begin = max(t, busy_until)
        busy_until = begin + dt
        stats.lag_ms.append(1e3 * (busy_until - t))
        last_t = t
    stats.duration_s = last_t - start
    return stats


async def run_live(monitor: Monitor, camera: Any = None, positions: Any = None, *,
                   duration_s: float | None = None, tick_s: float = 0.02,
                   speed: float = 1.0, max_frame_lag_s: float = 0.1,
                   stats: RunStats | None = None) -> RunStats:
    """Run the monitor on live (or paced recorded) sources until the positions end
    (or, without positions, the camera), or ``duration_s`` runs out.

    The camera is read in a worker thread (its ``read()`` blocks) and tracked
    there too (:meth:`Monitor.track`); the world update, the position checks
    and the logging run in the event loop, so positions are judged while a
    frame is tracked.  Recorded timestamps are paced at ``speed`` times real
    time and keep their recorded spacing on the monitor's timeline (velocities
    and watchdogs see recorded time); live samples are stamped with the
    monitor's clock (use ``speed=1`` with live sources and with a guard, whose
    ``world_ok`` hook reads the clock).

    Parameters
    ----------
    monitor : Monitor
    camera : camera source with ``read()``, optional
    positions : async iterable or iterable of PositionSample / (t_s or None, xyz), optional
    duration_s : float, optional
    tick_s : float
        Period of the watchdog tick, s.
    speed : float
        Pace of recorded timestamps (> 0).
    max_frame_lag_s : float
        A recorded frame older than this when its turn comes is dropped (counted
        in ``RunStats.dropped``): the monitor works on the newest frame rather
        than a backlog, as with a live camera.
    stats : RunStats, optional
        Filled in as the run goes (a cancelled run keeps what it counted).
    """
    if not speed > 0:
        raise ValueError(f"speed must be positive, got {speed}")
    stats = RunStats() if stats is None else stats
    clock = monitor.clock
    t_start = clock()
    offsets: dict[str, float] = {}

    def now_mon() -> float:
        """Monitor time: the clock, run ``speed`` times faster for paced recordings."""
        return t_start + (clock() - t_start) * speed

    def stamp(kind: str, t: float | None) -> tuple[float, float]:
        """(monitor time, due clock time) of a sample; recorded times keep their spacing."""
        if t is None:
            now = now_mon()
            return now, clock()
        if kind not in offsets:
            offsets[kind] = t
        rel = t - offsets[kind]
        return t_start + rel, t_start + rel / speed

    async def wait_until(due: float) -> None:
        delay = due - clock()
        if delay > 0:
            await asyncio.sleep(delay)

    async def camera_task() -> None:
        while True:
            item = await asyncio.to_thread(camera.read)
            if item is None:
                return
            t_mon, due = stamp("frame", item[0])
            await wait_until(due)
            if item[0] is not None and now_mon() - t_mon > max_frame_lag_s:
                stats.dropped += 1  # behind: take the newest frame, as a live camera does
                continue
            img = item[1]
            t0 = time.perf_counter()
            if callable(img):
                img = await asyncio.to_thread(img)
            t1 = time.perf_counter()
            if monitor.last_position is None:
                monitor.on_frame(img, t_mon)  # not tracked before the first position
                continue
            report = await asyncio.to_thread(monitor.track, img)
            track_ms = 1e3 * (time.perf_counter() - t1)
            monitor.apply_frame(report, t_mon, frame=img, track_ms=track_ms, started=t1)
            stats.frames += 1
            stats.frame_ms.append(1e3 * (time.perf_counter() - t0))
            stats.lag_ms.append(1e3 * (now_mon() - t_mon) / speed)

    async def position_task() -> None:
        async def items() -> AsyncIterator[Any]:
            if hasattr(positions, "__aiter__"):
                async for it in positions:
                    yield it
            else:
                for it in positions:
                    yield it

        async for item in items():
            t, xyz = (item.t_s, item.tip_mm) if hasattr(item, "tip_mm") else item
            t_mon, due = stamp("position", t)
            await wait_until(due)
            t0 = time.perf_counter()
            monitor.on_position(xyz, t_mon)
            stats.positions += 1
            stats.position_ms.append(1e3 * (time.perf_counter() - t0))
            stats.lag_ms.append(1e3 * (now_mon() - t_mon) / speed)

    async def ticker() -> None:
        while True:
            await asyncio.sleep(tick_s)
            monitor.tick(now_mon())

    tasks = []
    if camera is not None:
        tasks.append(asyncio.ensure_future(camera_task()))
    if positions is not None:
        tasks.append(asyncio.ensure_future(position_task()))
    tick = asyncio.ensure_future(ticker())
    try:
        if tasks:
            # the positions define the run (a live or simulated camera never ends)
            main = tasks[-1:] if positions is not None else tasks
            done, pending = await asyncio.wait(
                main, timeout=duration_s, return_when=asyncio.ALL_COMPLETED)
            for d in [*done, *(t for t in tasks if t.done())]:
                if not d.cancelled() and d.exception() is not None:
                    raise d.exception()  # type: ignore[misc]
        elif duration_s is not None:
            await asyncio.sleep(duration_s)
    finally:
        for task in [*tasks, tick]:
            task.cancel()
        for task in [*tasks, tick]:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        stats.duration_s = clock() - t_start
    return stats
