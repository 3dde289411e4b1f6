"""A calibration that watches itself: a fixed reference marker re-measured in live frames.

A marker fixed in a camera's view (``[[camera]] watch_marker`` in the scene)
does not move, so its image does not move while the camera does not.  After a
calibration is loaded, the first ``baseline_frames`` frames that show it fix
its corners' image (their mean).  Every later frame measures them again
(``cv2.aruco`` and the pattern-edge refinement of
:func:`cmmvision.tracking.markers.refine_corners`) and tests the shift ``r``
(8 numbers) against what the calibration's uncertainty allows:

``d2 = r^T (J S_cal J^T + s^2 (1 + 1/N) I)^-1 r``, compared with the
``1 - alpha`` quantile of chi-square with 8 degrees of freedom,

with ``J`` the image motion of the four corners under a change of the
calibration's six parameters (``S_cal`` its covariance: a camera that moved
by less than the calibration knows its own pose anyway is still calibrated),
``s`` the corner noise (the larger of ``corner_sigma_px`` and the scatter the
baseline frames showed) and ``N`` the baseline frames.  ``confirm_frames``
frames in a row beyond the quantile make the camera **stale** (a knocked
camera), and it stays stale until a new calibration is given
(:meth:`CameraWatch.set_calibration`): the monitor then refuses, through the
guard, every move that depends on the camera.  A reference not seen for
``missing_timeout_s`` (hidden, or the camera turned away) also makes it stale.

This is statistics on the image, not a fixed pixel count: a well calibrated
camera (small ``S_cal``) is held to its corner noise, a poorly calibrated one
may wander as far as its calibration is unsure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from cmmvision.camera import Camera
from cmmvision.frames import RigidTransform

__all__ = ["WatchMarker", "WatchResult", "CameraWatch", "SelfCheck", "depends_on", "self_check_for"]


@dataclass(frozen=True)
class WatchMarker:
    """The reference marker: a ``cv2.aruco`` dictionary, its id and its size (mm)."""

    dictionary: str
    id: int
    size_mm: float

    def __post_init__(self) -> None:
        if not (self.size_mm > 0 and math.isfinite(self.size_mm)):
            raise ValueError(f"size_mm must be a positive number, got {self.size_mm}")


@dataclass(frozen=True)
class WatchResult:
    """One frame's look at the reference.

    Attributes
    ----------
    t_s : float
    seen : bool
        The reference marker was found.
    d2 : float or None
        The test statistic (None: no baseline yet, or not seen).
    limit : float
        Its ``1 - alpha`` quantile.
    shift_px : float or None
        Largest corner shift from the baseline, px.
    stale : str or None
        Why the camera is stale now (None: it is not).
    """

    t_s: float
    seen: bool
    d2: float | None
    limit: float
    shift_px: float | None
    stale: str | None


class CameraWatch:
    """Watches one camera's reference marker (see the module docstring).

    Parameters
    ----------
    name : str
        The camera's name (for messages).
    camera : Camera
    cmm2camera : RigidTransform
        The calibration.
    covariance : ndarray, shape (6, 6), or None
        Its covariance (None: the calibration counts as exact).
    marker : WatchMarker
    alpha : float
        False-alarm probability per frame of the test (default 1e-6).
    corner_sigma_px : float
        Least corner noise assumed, px.
    baseline_frames, confirm_frames : int
    missing_timeout_s : float
        A reference not seen this long makes the camera stale, s.
    """

    def __init__(self, name: str, camera: Camera, cmm2camera: RigidTransform,
                 covariance: Any, marker: WatchMarker, *, alpha: float = 1e-6,
                 corner_sigma_px: float = 0.1, baseline_frames: int = 3,
                 confirm_frames: int = 2, missing_timeout_s: float = 5.0) -> None:
        from scipy.stats import chi2

        from cmmvision.tracking.markers import MarkerDetector

        if not 0.0 < alpha < 0.5:
            raise ValueError(f"alpha must be in (0, 0.5), got {alpha}")
        if not corner_sigma_px > 0:
            raise ValueError(f"corner_sigma_px must be positive, got {corner_sigma_px}")
        if int(baseline_frames) < 1 or int(confirm_frames) < 1:
            raise ValueError("baseline_frames and confirm_frames must be >= 1")
        if not missing_timeout_s > 0:
            raise ValueError(f"missing_timeout_s must be positive, got {missing_timeout_s}")
        self.name = str(name)
        self.camera = camera
        self.marker = marker
        self.alpha = float(alpha)
        self.limit = float(chi2.ppf(1.0 - self.alpha, 8))
        self.corner_sigma_px = float(corner_sigma_px)
        self.baseline_frames = int(baseline_frames)
        self.confirm_frames = int(confirm_frames)
        self.missing_timeout_s = float(missing_timeout_s)
        self._detector = MarkerDetector([marker.dictionary])
        self.set_calibration(cmm2camera, covariance)

    # ----------------------------------------------------------------- state
    def set_calibration(self, cmm2camera: RigidTransform, covariance: Any) -> None:
        """A new calibration: the baseline is taken again and the camera is not stale."""
        self.cmm2camera = cmm2camera
        self.covariance = None if covariance is None else np.asarray(covariance, dtype=float)
        self._samples: list[np.ndarray] = []
        self._baseline: np.ndarray | None = None
        self._cov_inv: np.ndarray | None = None
        self._over = 0
        self._last_seen_t: float | None = None
        self._first_t: float | None = None
        self.stale: str | None = None
        self.last: WatchResult | None = None

    @property
    def baseline_px(self) -> np.ndarray | None:
        """The reference corners' image the frames are compared with, (4, 2) px."""
        return None if self._baseline is None else self._baseline.copy()

    def _measure(self, image: np.ndarray) -> np.ndarray | None:
        from cmmvision.tracking.markers import refine_corners

        for d in self._detector.detect(image):
            if d.marker_id == int(self.marker.id):
                try:
                    d = refine_corners(image, d, self.camera)
                except Exception:  # noqa: BLE001 - aruco's corners are still a measurement
                    pass
                return np.asarray(d.corners_px, dtype=np.float64)
        return None

    def _jacobian(self, corners_px: np.ndarray) -> np.ndarray:
        """d(corner px)/d(calibration parameters), (8, 6), for points fixed in the CMM."""
        from cmmvision.collision.uncertainty import _H_MM, _H_RAD, _perturbed
        from cmmvision.tracking.markers import MarkerDetection, marker_pose

        m2c, _ = marker_pose(MarkerDetection(self.marker.dictionary, int(self.marker.id),
                                             corners_px), self.marker.size_mm, self.camera)
        from cmmvision.tracking.markers import marker_corners_local

        cam = m2c.apply(marker_corners_local(self.marker.size_mm))
        cmm = self.cmm2camera.inverse().apply(cam)
        j = np.empty((8, 6))
        for k in range(6):
            h = _H_RAD if k < 3 else _H_MM
            plus = self.camera.project(_perturbed(self.cmm2camera, k, h).apply(cmm))
            minus = self.camera.project(_perturbed(self.cmm2camera, k, -h).apply(cmm))
            j[:, k] = ((plus - minus) / (2.0 * h)).ravel()
        return j

    def _fix_baseline(self) -> None:
        s = np.asarray(self._samples)
        base = s.mean(axis=0)
        scatter = float(np.sqrt(np.mean((s - base) ** 2) * len(s) / max(len(s) - 1, 1))) \
            if len(s) > 1 else 0.0
        sig = max(self.corner_sigma_px, scatter)
        cov = (sig ** 2) * (1.0 + 1.0 / len(s)) * np.eye(8)
        if self.covariance is not None:
            j = self._jacobian(base)
            cov = cov + j @ self.covariance @ j.T
        self._baseline = base
        self._cov_inv = np.linalg.inv(cov)

    # ----------------------------------------------------------------- frames
    def observe(self, image: np.ndarray, t_s: float) -> WatchResult:
        """Measure the reference in one frame and update the staleness.

        Parameters
        ----------
        image : ndarray, shape (H, W), uint8
        t_s : float
            The frame's time, s.
        """
        t = float(t_s)
        if self._first_t is None:
            self._first_t = t
        corners = self._measure(image)
        d2 = shift = None
        if corners is None:
            since = self._last_seen_t if self._last_seen_t is not None else self._first_t
            if self.stale is None and t - since > self.missing_timeout_s:
                self.stale = (f"camera {self.name} stale: its reference marker "
                              f"{self.marker.id} not seen for {t - since:.1f} s")
        else:
            self._last_seen_t = t
            if self._baseline is None:
                self._samples.append(corners)
                if len(self._samples) >= self.baseline_frames:
                    self._fix_baseline()
            else:
                assert self._cov_inv is not None
                r = (corners - self._baseline).ravel()
                d2 = float(r @ self._cov_inv @ r)
                shift = float(np.max(np.linalg.norm(corners - self._baseline, axis=1)))
                self._over = self._over + 1 if d2 > self.limit else 0
                if self.stale is None and self._over >= self.confirm_frames:
                    self.stale = (f"camera {self.name} stale: its reference marker "
                                  f"{self.marker.id} moved {shift:.2f} px in the image "
                                  f"(test {d2:.0f} > {self.limit:.0f}, chi2(8) at "
                                  f"alpha {self.alpha:g}: more than its calibration's "
                                  f"uncertainty allows; knocked?); re-calibrate it")
        self.last = WatchResult(t, corners is not None, d2, self.limit, shift, self.stale)
        return self.last


def depends_on(camera: Camera, cmm2camera: RigidTransform, box_mm: Any) -> bool:
    """Whether a move through ``box_mm`` depends on the camera: it sees some of that box.

    A move depends on a camera when the camera sees any part of the space it
    sweeps (``box_mm``: its bounding box, ``[[min], [max]]``, CMM mm): what is
    there, known objects' poses and unknown obstacles, is then decided by what
    that camera saw.  Conservative: a box with a corner behind the camera, or
    whose projected corners' bounding rectangle meets the image, depends on it.
    """
    b = np.asarray(box_mm, dtype=np.float64).reshape(2, 3)
    if not np.all(np.isfinite(b)):
        return True
    corners = np.array([[x, y, z] for x in b[:, 0] for y in b[:, 1] for z in b[:, 2]])
    cam = cmm2camera.apply(corners)
    if np.any(cam[:, 2] <= 1e-6):
        return True
    # the pinhole image (distortion left out: it folds far outside the field), with a
    # tenth of the image as allowance for what the distortion moves in or out
    k = camera.matrix
    px = (cam[:, :2] / cam[:, 2:3]) @ k[:2, :2].T + k[:2, 2]
    lo, hi = px.min(axis=0), px.max(axis=0)
    mx, my = 0.1 * camera.width, 0.1 * camera.height
    return bool(hi[0] >= -mx and hi[1] >= -my and lo[0] <= camera.width + mx
                and lo[1] <= camera.height + my)


class SelfCheck:
    """One camera's self-check inside the monitor: its reference watch, and its
    calibration file watched for a re-calibration.

    A re-calibration reaches a running monitor (and the guard it feeds) by
    replacing the camera's ``calibration.json`` (``cmmvision calibrate ... --out``
    writes it atomically): the file's size, modification time and inode are looked
    at, at most every ``poll_s``, with every frame and watchdog tick; a changed file
    that reads as a good calibration is taken (:meth:`poll` returns it: the tracker
    and the margins use it, the reference is measured anew, the camera is no longer
    stale); one that does not read leaves everything as it was, stale included.
    In a program, :meth:`cmmvision.monitor.loop.Monitor.set_calibration` does the same.

    Parameters
    ----------
    watch : CameraWatch
    calibration_path : path, optional
        The camera's ``calibration.json`` (None: re-calibrations come only through
        ``Monitor.set_calibration``).
    poll_s : float
        Smallest interval between two looks at the file, s.
    """

    def __init__(self, watch: CameraWatch, calibration_path: Any = None, *,
                 poll_s: float = 0.2) -> None:
        from pathlib import Path

        self.watch = watch
        self.path = None if calibration_path is None else Path(calibration_path)
        self.poll_s = float(poll_s)
        self._stamp = self._file_stamp()
        self._polled_t = -math.inf
        self.problem: str | None = None  # why the changed file was not taken

    @property
    def name(self) -> str:
        return self.watch.name

    @property
    def stale(self) -> str | None:
        """Why the camera is stale, or None."""
        return self.watch.stale

    def _file_stamp(self) -> tuple[int, int, int] | None:
        if self.path is None:
            return None
        try:
            st = self.path.stat()
        except OSError:
            return None
        return st.st_size, st.st_mtime_ns, st.st_ino

    def poll(self, t_s: float) -> Any:
        """A new calibration when the file was replaced by a good one, else None."""
        if self.path is None or t_s - self._polled_t < self.poll_s:
            return None
        self._polled_t = float(t_s)
        stamp = self._file_stamp()
        if stamp is None or stamp == self._stamp:
            return None
        from cmmvision.calibration.result import load_calibration
        from cmmvision.exceptions import CmmvisionError

        try:
            cal = load_calibration(self.path)
        except (CmmvisionError, OSError, ValueError) as exc:
            self.problem = f"camera {self.name}: {self.path.name} changed but was not taken: {exc}"
            self._stamp = stamp
            return None
        self._stamp = stamp
        self.problem = None
        self.watch.set_calibration(cal.cmm2camera, cal.covariance)
        return cal

    def plan_reason(self, points_mm: Any, reach_mm: float) -> str | None:
        """The stale reason when a move through ``points_mm`` (tip positions, CMM mm)
        grown by ``reach_mm`` (the probe and the clearance) depends on this camera."""
        why = self.watch.stale
        if why is None:
            return None
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        if not len(pts):
            return None
        box = np.vstack([pts.min(axis=0) - reach_mm, pts.max(axis=0) + reach_mm])
        if depends_on(self.watch.camera, self.watch.cmm2camera, box):
            return f"{why} (the move passes through its view)"
        return None


def self_check_for(scene: Any, name: str, calibration: Any, calibration_path: Any = None,
                   *, camera_name: str = "camera", where: str = "--watch") -> SelfCheck:
    """The self-check of a camera whose reference is the marker of the scene object
    ``name`` (an object fixed in the camera's view, e.g. a plate screwed to the table).

    Raises
    ------
    InputError
        When the scene has no such object, or it has no marker.
    """
    from cmmvision.exceptions import InputError

    names = [o.name for o in scene.objects]
    if name not in names:
        raise InputError(f"no object named {name!r} in the scene", where=where,
                         expected="an object with a marker fixed in the camera's view (one of "
                                  + ", ".join(names) + ")" if names else "an object")
    obj = scene.object(name)
    if obj.marker is None:
        raise InputError(f"object {name!r} has no marker", where=where,
                         expected="an object with an [object.marker]")
    m = obj.marker
    watch = CameraWatch(camera_name, calibration.camera, calibration.cmm2camera,
                        getattr(calibration, "covariance", None),
                        WatchMarker(m.dictionary, int(m.id), float(m.size_mm)))
    return SelfCheck(watch, calibration_path)
