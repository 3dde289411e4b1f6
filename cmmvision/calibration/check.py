"""Scripted checks: has the camera moved since it was calibrated?

A new session (a few sphere positions, docs/formats/session.md) is measured with
the calibration's centre-image method and compared with an existing
calibration in two ways:

* **reprojection**: the new CMM points projected through the *old* pose
  against the newly measured centre images: the paper's F_RT (mean distance on
  the sensor, um) and the RMS in px.  A moved or bumped camera shows up here
  first.
* **pose change**: the pose refitted from the new session alone, compared with
  the old one as the largest displacement, in the camera frame, of the corners
  of the new session's CMM bounding box (``max |T_new(X) - T_old(X)|``, mm):
  what the change means for a point of the working volume.

Limits come from the command line or a check file (TOML, see
``calibration/checks/``)::

    [limits]
    max_reprojection_um = 2.0     # F_RT
    max_reprojection_px = 0.5     # RMS, for cameras without pixel_size_mm
    max_pose_change_mm = 0.5

The check passes when every limit holds; without any limit given, the
defaults above apply (the um limit only when the camera has a pixel size).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from cmmvision.calibration.pipeline import measure_session
from cmmvision.calibration.registration import MIN_OBSERVATIONS, register
from cmmvision.calibration.result import Calibration
from cmmvision.calibration.session import Session
from cmmvision.exceptions import CalibrationError, InputError
from cmmvision.fileio import read_toml

CHECK_FORMAT = "cmmvision.check/1"
_LIMIT_KEYS = ("max_reprojection_um", "max_reprojection_px", "max_pose_change_mm")


@dataclass(frozen=True)
class CheckLimits:
    """Thresholds of a check; None means "not checked" (see the module docstring)."""

    max_reprojection_um: float | None = None
    max_reprojection_px: float | None = None
    max_pose_change_mm: float | None = None

    def override(self, **kw: float | None) -> CheckLimits:
        """These limits with the given non-None values replaced."""
        return replace(self, **{k: v for k, v in kw.items() if v is not None})

    @property
    def empty(self) -> bool:
        return all(getattr(self, k) is None for k in _LIMIT_KEYS)

    def with_defaults(self, has_pixel_size: bool) -> CheckLimits:
        if not self.empty:
            return self
        return CheckLimits(2.0 if has_pixel_size else None, None if has_pixel_size else 0.5, 0.5)


def load_limits(path: str | Path) -> CheckLimits:
    """Read a check file's ``[limits]`` table.

    Raises
    ------
    InputError
        For a missing file, bad TOML, an unknown key or a non-positive number.
    """
    p = Path(path)
    data = read_toml(p, expected="a check file (TOML)")
    lim = data.get("limits")
    if not isinstance(lim, dict):
        raise InputError("missing table", file=p, where="[limits]",
                         expected=f"a [limits] table with {', '.join(_LIMIT_KEYS)}")
    vals: dict[str, float] = {}
    for k, v in lim.items():
        if k not in _LIMIT_KEYS:
            raise InputError("unknown key", file=p, where=f"limits.{k}",
                             expected=", ".join(_LIMIT_KEYS))
        if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:
            raise InputError(f"not a positive number: {v!r}", file=p, where=f"limits.{k}",
                             expected="a positive number")
        vals[k] = float(v)
    return CheckLimits(**vals)


@dataclass(frozen=True)
class CheckReport:
    """Outcome of a check; ``to_json`` is the report written by ``--json-out``."""

    passed: bool
    verdict: str
    figures: dict[str, Any]
    limits: CheckLimits
    failures: list[str]
    observations: list[dict[str, Any]]

    def to_json(self) -> dict[str, Any]:
        return {"format": CHECK_FORMAT, "passed": self.passed, "verdict": self.verdict,
                **self.figures,
                "limits": {k: getattr(self.limits, k) for k in _LIMIT_KEYS},
                "failures": self.failures, "observations": self.observations}


def _box_corners(pts: np.ndarray) -> np.ndarray:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                     for i, j, k in itertools.product((0, 1), repeat=3)])


def run_check(session: Session, calibration: Calibration, limits: CheckLimits, *,
              method: str | None = None,
              progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
              ) -> CheckReport:
    """Measure ``session`` and compare it with ``calibration`` (see the module docstring).

    Raises
    ------
    InputError
        When the session's camera differs from the calibration's, or fewer than
        6 images are usable.
    """
    cam = calibration.camera
    if (session.camera.width, session.camera.height) != (cam.width, cam.height) or \
            not np.allclose(session.camera.matrix, cam.matrix, rtol=1e-9, atol=1e-9):
        raise InputError("the session's camera is not the calibration's camera",
                         file=session.camera_path,
                         expected="the camera.yaml the calibration was made with")
    method = method or calibration.method
    meas = measure_session(session, method, progress=progress)
    ok = [i for i, m in enumerate(meas) if m.ok]
    if len(ok) < MIN_OBSERVATIONS:
        raise InputError(f"only {len(ok)} usable images", file=session.points_path,
                         expected=f"at least {MIN_OBSERVATIONS} usable rows")
    cmm = np.array([session.rows[i].cmm_mm for i in ok])
    uv = np.array([meas[i].center.center_px for i in ok])  # type: ignore[union-attr]
    x_cam = calibration.cmm2camera.apply(cmm)
    res = uv - cam.project(x_cam)
    d = np.hypot(res[:, 0], res[:, 1])
    rms_px = float(np.sqrt(np.mean(d * d)))
    mean_um = None if cam.pixel_size_mm is None else float(np.mean(d) * cam.pixel_size_mm * 1e3)
    try:
        new = register(cmm, uv, cam).cmm2camera
    except CalibrationError as exc:
        raise InputError(str(exc), file=session.points_path) from None
    corners = _box_corners(cmm)
    change = float(np.max(np.linalg.norm(new.apply(corners) - calibration.cmm2camera.apply(
        corners), axis=1)))
    lim = limits.with_defaults(cam.pixel_size_mm is not None)
    failures: list[str] = []
    parts: list[str] = []

    def judge(name: str, value: float | None, limit: float | None, unit: str) -> None:
        if limit is None:
            return
        if value is None:
            failures.append(f"{name} unknown (camera.yaml has no pixel_size_mm)")
            parts.append(f"{name} unknown")
            return
        ok_ = value <= limit
        parts.append(f"{name} {value:.3f} {unit} {'<=' if ok_ else '>'} {limit:g} {unit}")
        if not ok_:
            failures.append(f"{name} {value:.3f} {unit} exceeds {limit:g} {unit}")

    judge("F_RT", mean_um, lim.max_reprojection_um, "um")
    judge("RMS", rms_px, lim.max_reprojection_px, "px")
    judge("pose change", change, lim.max_pose_change_mm, "mm")
    passed = not failures
    bad = len(meas) - len(ok)
    verdict = (f"{'PASS' if passed else 'FAIL'}: {'; '.join(parts)} "
               f"({len(ok)} images{f', {bad} unusable' if bad else ''})")
    observations = []
    k = 0
    for row, m in zip(session.rows, meas):
        o: dict[str, Any] = {"image": row.name, "line": row.line}
        if m.center is None:
            o.update(center_px=None, error=m.error)
        else:
            o.update(center_px=m.center.center_px.tolist(), residual_px=res[k].tolist())
            k += 1
        observations.append(o)
    figures = {"method": method, "images": len(meas), "usable": len(ok),
               "reprojection_mean_um": mean_um, "reprojection_rms_px": rms_px,
               "pose_change_mm": change, "cmm_to_camera_new": new.to_json()}
    return CheckReport(passed, verdict, figures, lim, failures, observations)
