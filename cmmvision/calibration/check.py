"""Scripted checks: has the camera moved since it was calibrated?

A new session (a few sphere positions, docs/formats/session.md) is measured with
the calibration's centre-image method and compared with an existing
calibration.  Each figure is one *check item* with a status PASS, WARN or FAIL
(or SKIP when it cannot be evaluated); the check's status is the worst of them,
and it passes unless an item FAILs.

* **usable images**: at least ``min_usable_images`` (default 6) images must show
  a usable sphere; a camera that no longer sees it FAILs here, with a report.
* **reprojection**: the new CMM points projected through the *old* pose against
  the newly measured centre images: the paper's F_RT (mean distance on the
  sensor, um) and the RMS in px.  Beyond its limit such a figure FAILs when the
  pose change is significant (below); when it is not, the excess is the check
  images' own scatter (noisy images, not a moved camera: the same figure
  through the check session's own pose is reported beside it), and the item is
  a WARN.  **Per image**, the largest single residual
  (``max_image_residual_px``, naming the images beyond it) is a plain limit: it
  catches one bad image or position whatever the pose.
* **pose change** and **rotation**: the pose refitted from the new session
  alone (weighted, with its outlier test), compared with the old one as the
  largest displacement of the corners of the new session's CMM bounding box in
  the camera frame (``max |T_new(X) - T_old(X)|``, mm: what the change means for
  a point of the working volume) and as the angle of ``R_new R_old^T`` (deg).
  Both are judged against their uncertainty: the six-parameter difference ``d``
  of the two poses and its combined covariance ``S = S_old + S_new`` (the two
  sessions are independent) give the Mahalanobis distance
  ``m = sqrt(d^T S^-1 d)``, compared with the chi-square(6) quantile at the
  coverage of ``k_sigma`` standard deviations (k = 3: m = 4.48).

  - not significant (``m`` below it): the camera has not measurably moved; PASS,
    whatever the apparent change (noisy images make a larger one), but WARN when
    the expanded uncertainty ``k u`` of the figure exceeds its limit: the check
    session cannot resolve the limit (take more or larger sphere images);
  - significant: the camera moved; FAIL beyond the limit, WARN beyond the warn
    level, PASS otherwise.

  ``u`` is the standard uncertainty of the figure from ``S`` (the largest
  direction of the worst corner's displacement covariance; of the rotation
  vector's).  A calibration.json without a covariance is judged by the plain
  limits, and the item says so.

Limits come from the command line or a check file (TOML, see
``calibration/checks/``)::

    [limits]
    max_reprojection_um = 2.0     # F_RT
    max_reprojection_px = 0.5     # RMS, for cameras without pixel_size_mm
    max_pose_change_mm = 0.5
    max_rotation_deg = 0.05
    max_image_residual_px = 1.0
    min_usable_images = 6
    k_sigma = 3.0                 # significance of a pose change
    [warn]                        # optional: the same keys, a WARN level inside the limits
    max_pose_change_mm = 0.2

Without any limit given, the defaults above apply for F_RT (or the RMS, for a
camera without pixel size) and the pose change; ``min_usable_images`` is 6.

:meth:`CheckReport.to_json` is the report (``cmmvision.check/1``: status,
timestamp, software version, inputs, every item, the observations);
:meth:`CheckReport.to_junit` the same as JUnit XML for CI systems, written with
the standard library's ``xml.etree`` (no dependency for a dozen elements; the
``junit-xml`` package adds nothing here and is unmaintained since 2020).
"""

from __future__ import annotations

import itertools
import math
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from cmmvision.calibration.pipeline import measure_session
from cmmvision.calibration.registration import MIN_OBSERVATIONS, euler_jacobian, register
from cmmvision.calibration.result import Calibration
from cmmvision.calibration.session import Session
from cmmvision.exceptions import CalibrationError, InputError
from cmmvision.fileio import check_keys, read_toml
from cmmvision.frames import RigidTransform, euler_xyz_to_matrix, relative_angle

CHECK_FORMAT = "cmmvision.check/1"
_MAX_KEYS = ("max_reprojection_um", "max_reprojection_px", "max_pose_change_mm",
             "max_rotation_deg", "max_image_residual_px")
_LIMIT_KEYS = (*_MAX_KEYS, "min_usable_images")
_STATUS_ORDER = {"PASS": 0, "SKIP": 0, "WARN": 1, "FAIL": 2}


@dataclass(frozen=True)
class CheckLimits:
    """Thresholds of a check; None means "not checked" (see the module docstring).

    Parameters
    ----------
    max_reprojection_um, max_reprojection_px, max_pose_change_mm, max_rotation_deg,
    max_image_residual_px : float or None
        FAIL beyond these (the pose figures only when the change is significant).
    min_usable_images : int or None
        FAIL with fewer usable images (default 6, the fewest a pose needs).
    k_sigma : float
        Coverage factor of the uncertainty judgement.
    warn : dict
        WARN levels: the same keys, inside the limits.
    """

    max_reprojection_um: float | None = None
    max_reprojection_px: float | None = None
    max_pose_change_mm: float | None = None
    max_rotation_deg: float | None = None
    max_image_residual_px: float | None = None
    min_usable_images: int | None = None
    k_sigma: float = 3.0
    warn: dict[str, float] = field(default_factory=dict)

    def override(self, **kw: Any) -> CheckLimits:
        """These limits with the given non-None values replaced."""
        return replace(self, **{k: v for k, v in kw.items() if v is not None})

    @property
    def empty(self) -> bool:
        return all(getattr(self, k) is None for k in _MAX_KEYS)

    def with_defaults(self, has_pixel_size: bool) -> CheckLimits:
        """The defaults of the module docstring where nothing was given."""
        lim = self
        if lim.empty:
            lim = replace(lim, max_reprojection_um=2.0 if has_pixel_size else None,
                          max_reprojection_px=None if has_pixel_size else 0.5,
                          max_pose_change_mm=0.5)
        if lim.min_usable_images is None:
            lim = replace(lim, min_usable_images=MIN_OBSERVATIONS)
        return lim

    def to_json(self) -> dict[str, Any]:
        return {**{k: getattr(self, k) for k in _LIMIT_KEYS}, "k_sigma": self.k_sigma}


def _positive(v: Any, p: Path, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
        raise InputError(f"not a positive number: {v!r}", file=p, where=where,
                         expected="a positive number")
    return float(v)


def load_limits(path: str | Path) -> CheckLimits:
    """Read a check file's ``[limits]`` (and optional ``[warn]``) table.

    Raises
    ------
    InputError
        For a missing file, bad TOML, an unknown key, a non-positive number, or a
        warn level beyond its limit.
    """
    p = Path(path)
    data = read_toml(p, expected="a check file (TOML)")
    lim = data.get("limits")
    if not isinstance(lim, dict):
        raise InputError("missing table", file=p, where="[limits]",
                         expected=f"a [limits] table with {', '.join(_LIMIT_KEYS)}")
    check_keys(lim, (*_LIMIT_KEYS, "k_sigma"), file=p, where="limits")
    vals: dict[str, Any] = {}
    for k, v in lim.items():
        vals[k] = _positive(v, p, f"limits.{k}")
        if k == "min_usable_images":
            if vals[k] != int(vals[k]) or vals[k] < MIN_OBSERVATIONS:
                raise InputError(f"not an integer >= {MIN_OBSERVATIONS}: {v!r}", file=p,
                                 where=f"limits.{k}",
                                 expected=f"a whole number of images, at least "
                                          f"{MIN_OBSERVATIONS}")
            vals[k] = int(vals[k])
    warn_raw = check_keys(data.get("warn", {}), _LIMIT_KEYS, file=p, where="warn")
    warn: dict[str, float] = {}
    for k, v in warn_raw.items():
        warn[k] = _positive(v, p, f"warn.{k}")
        if k in vals and (warn[k] > vals[k] if k != "min_usable_images" else warn[k] < vals[k]):
            raise InputError(f"warn level {warn[k]:g} is beyond the limit {vals[k]:g}", file=p,
                             where=f"warn.{k}", expected="a warn level inside the limit")
    unknown = set(data) - {"limits", "warn"}
    if unknown:
        raise InputError("unknown table", file=p, where=sorted(unknown)[0],
                         expected="[limits] and optionally [warn]")
    return CheckLimits(**vals, warn=warn)


@dataclass(frozen=True)
class CheckItem:
    """One judged figure of a check.

    Parameters
    ----------
    name : str
        ``usable images``, ``F_RT``, ``RMS``, ``image residual``, ``pose change``,
        ``rotation``.
    status : {'PASS', 'WARN', 'FAIL', 'SKIP'}
    value : float or None
    unit : str
    limit, warn : float or None
    uncertainty : float or None
        Standard uncertainty of ``value`` (pose figures), same unit.
    detail : str
        Why, in words (the verdict and the JUnit message use it).
    """

    name: str
    status: str
    value: float | None
    unit: str
    limit: float | None = None
    warn: float | None = None
    uncertainty: float | None = None
    detail: str = ""

    def to_json(self) -> dict[str, Any]:
        out = {"name": self.name, "status": self.status, "value": self.value,
               "unit": self.unit, "limit": self.limit, "warn": self.warn,
               "uncertainty": self.uncertainty, "detail": self.detail}
        return {k: v for k, v in out.items() if v is not None and v != ""}


@dataclass(frozen=True)
class CheckReport:
    """Outcome of a check; ``to_json`` is the report written by ``--out``."""

    passed: bool
    verdict: str
    figures: dict[str, Any]
    limits: CheckLimits
    failures: list[str]
    observations: list[dict[str, Any]]
    status: str = "PASS"
    items: list[CheckItem] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    created_utc: str = ""
    software: dict[str, str] = field(default_factory=dict)
    inputs: dict[str, str | None] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"format": CHECK_FORMAT, "status": self.status, "passed": self.passed,
                "verdict": self.verdict, "created_utc": self.created_utc,
                "software": self.software, "inputs": self.inputs,
                **self.figures,
                "limits": self.limits.to_json(), "warn": dict(self.limits.warn),
                "checks": [i.to_json() for i in self.items],
                "failures": self.failures, "warnings": self.warnings,
                "observations": self.observations}

    def to_junit(self) -> str:
        """The report as JUnit XML: one test case per check item (WARN in system-out)."""
        fails = sum(i.status == "FAIL" for i in self.items)
        skips = sum(i.status == "SKIP" for i in self.items)
        suites = ET.Element("testsuites", name="cmmvision check", tests=str(len(self.items)),
                            failures=str(fails), errors="0", skipped=str(skips))
        suite = ET.SubElement(suites, "testsuite", name="cmmvision check",
                              tests=str(len(self.items)), failures=str(fails), errors="0",
                              skipped=str(skips), timestamp=self.created_utc,
                              hostname="", time="0")
        props = ET.SubElement(suite, "properties")
        for k, v in [("status", self.status), ("verdict", self.verdict),
                     *(("software." + k, v) for k, v in self.software.items()),
                     *(("input." + k, v or "") for k, v in self.inputs.items())]:
            ET.SubElement(props, "property", name=k, value=str(v))
        for item in self.items:
            case = ET.SubElement(suite, "testcase", classname="cmmvision.check",
                                 name=item.name, time="0")
            text = f"{item.status}: {item.detail}"
            if item.status == "FAIL":
                ET.SubElement(case, "failure", message=item.detail, type="FAIL").text = text
            elif item.status == "SKIP":
                ET.SubElement(case, "skipped", message=item.detail)
            else:
                ET.SubElement(case, "system-out").text = text
        ET.indent(suites)
        return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(
            suites, encoding="unicode") + "\n"


def _box_corners(pts: np.ndarray) -> np.ndarray:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                     for i, j, k in itertools.product((0, 1), repeat=3)])


def _params(pose: RigidTransform) -> np.ndarray:
    return np.r_[pose.euler_xyz_rad, pose.translation]


def _point_jacobian(pose: RigidTransform, x: np.ndarray) -> np.ndarray:
    """d(R(e) x + t)/d(e, t), shape (3, 6), at one point."""
    e = pose.euler_xyz_rad
    j = np.zeros((3, 6))
    h = 1e-7
    for k in range(3):
        de = np.zeros(3)
        de[k] = h
        j[:, k] = (euler_xyz_to_matrix(e + de) @ x - euler_xyz_to_matrix(e - de) @ x) / (2 * h)
    j[:, 3:] = np.eye(3)
    return j


def _rotvec_cov(pose: RigidTransform, cov: np.ndarray) -> np.ndarray:
    """Covariance of the rotation increment ``w`` (rad^2) from that of the Euler angles."""
    g_inv = np.linalg.inv(euler_jacobian(pose.rotation))
    return g_inv @ cov[:3, :3] @ g_inv.T


def _chi2_quantile(k_sigma: float, dof: int) -> float:
    """The chi-square(dof) quantile at the coverage of ``k_sigma`` normal sigmas."""
    from scipy.stats import chi2

    return float(chi2.ppf(math.erf(k_sigma / math.sqrt(2.0)), dof))


def _judge_max(name: str, value: float | None, limit: float | None, warn: float | None,
               unit: str, missing: str = "") -> CheckItem | None:
    if limit is None and warn is None:
        return None
    if value is None:
        return CheckItem(name, "FAIL" if limit is not None else "WARN", None, unit, limit, warn,
                         detail=f"{name} unknown ({missing})")
    if limit is not None and value > limit:
        return CheckItem(name, "FAIL", value, unit, limit, warn,
                         detail=f"{name} {value:.3f} {unit} exceeds {limit:g} {unit}")
    if warn is not None and value > warn:
        return CheckItem(name, "WARN", value, unit, limit, warn,
                         detail=f"{name} {value:.3f} {unit} beyond the warn level {warn:g} {unit}")
    bound = limit if limit is not None else warn
    return CheckItem(name, "PASS", value, unit, limit, warn,
                     detail=f"{name} {value:.3f} {unit} <= {bound:g} {unit}")


def _judge_pose(name: str, value: float, u: float | None, limit: float | None,
                warn: float | None, unit: str, significant: bool | None, k: float,
                sig_text: str) -> CheckItem | None:
    if limit is None and warn is None:
        return None
    if significant is None:  # no covariance to judge with: the plain limits
        item = _judge_max(name, value, limit, warn, unit)
        assert item is not None
        return replace(item, detail=item.detail + " (no covariance in calibration.json: "
                                                  "judged without uncertainty)")
    fig = f"{name} {value:.3f} +- {k:g} x {u:.3f} {unit}"
    if not significant:
        if limit is not None and u is not None and k * u > limit:
            return CheckItem(name, "WARN", value, unit, limit, warn, u,
                             f"{fig}, not significant ({sig_text}), but the check cannot "
                             f"resolve the limit {limit:g} {unit}: take more or larger sphere "
                             "images")
        return CheckItem(name, "PASS", value, unit, limit, warn, u,
                         f"{fig}, not significant ({sig_text}): the camera has not "
                         "measurably moved")
    if limit is not None and value > limit:
        return CheckItem(name, "FAIL", value, unit, limit, warn, u,
                         f"{fig}, significant ({sig_text}), exceeds {limit:g} {unit}")
    if warn is not None and value > warn:
        return CheckItem(name, "WARN", value, unit, limit, warn, u,
                         f"{fig}, significant ({sig_text}), beyond the warn level "
                         f"{warn:g} {unit}")
    bound = limit if limit is not None else warn
    return CheckItem(name, "PASS", value, unit, limit, warn, u,
                     f"{fig}, significant ({sig_text}) but <= {bound:g} {unit}")


def run_check(session: Session, calibration: Calibration, limits: CheckLimits, *,
              method: str | None = None,
              progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None,
              inputs: dict[str, str | None] | None = None,
              ) -> CheckReport:
    """Measure ``session`` and compare it with ``calibration`` (see the module docstring).

    Parameters
    ----------
    session : Session
    calibration : Calibration
    limits : CheckLimits
    method : str, optional
        Centre-image method (default: the calibration's).
    progress : callable, optional
    inputs : dict, optional
        The input paths for the report (``session``, ``calibration``, ``config``);
        the session folder by default.

    Returns
    -------
    CheckReport
        Too few usable images, or no pose from them, is a FAIL report, not an error.

    Raises
    ------
    InputError
        When the session's camera differs from the calibration's.
    """
    from cmmvision import __version__

    cam = calibration.camera
    if (session.camera.width, session.camera.height) != (cam.width, cam.height) or \
            not np.allclose(session.camera.matrix, cam.matrix, rtol=1e-9, atol=1e-9):
        raise InputError("the session's camera is not the calibration's camera",
                         file=session.camera_path,
                         expected="the camera.yaml the calibration was made with")
    created = datetime.now(UTC).isoformat(timespec="seconds")
    method = method or calibration.method
    lim = limits.with_defaults(cam.pixel_size_mm is not None)
    warn = lim.warn
    meas = measure_session(session, method, progress=progress)
    ok = [i for i, m in enumerate(meas) if m.ok]
    items: list[CheckItem] = []
    warnings = [f"{session.points_path}: {w}" for w in session.warnings]
    need = int(lim.min_usable_images or MIN_OBSERVATIONS)
    n_ok = len(ok)
    if n_ok < need:
        items.append(CheckItem("usable images", "FAIL", float(n_ok), "images", float(need),
                               detail=f"{n_ok} of {len(meas)} images usable, fewer than "
                                      f"{need}" + (": the camera does not see the sphere"
                                                   if n_ok == 0 else "")))
    else:
        w_n = warn.get("min_usable_images")
        few = w_n is not None and n_ok < w_n
        how = f"fewer than the warn level {w_n:g}" if few and w_n else f"at least {need}"
        items.append(CheckItem("usable images", "WARN" if few else "PASS", float(n_ok),
                               "images", float(need), w_n,
                               detail=f"{n_ok} of {len(meas)} images usable ({how})"))
    cmm = np.array([session.rows[i].cmm_mm for i in ok]).reshape(-1, 3)
    uv = np.array([meas[i].center.center_px for i in ok]).reshape(-1, 2)  # type: ignore[union-attr]
    res = uv - cam.project(calibration.cmm2camera.apply(cmm)) if n_ok else np.zeros((0, 2))
    d = np.hypot(res[:, 0], res[:, 1])
    rms_px = float(np.sqrt(np.mean(d * d))) if n_ok else None
    mean_um = None if (cam.pixel_size_mm is None or not n_ok) else \
        float(np.mean(d) * cam.pixel_size_mm * 1e3)
    new: RigidTransform | None = None
    new_cov: np.ndarray | None = None
    pose_error = None
    outliers: list[int] = []
    own_um: float | None = None
    own_px: float | None = None
    if n_ok >= MIN_OBSERVATIONS:
        covs = [meas[i].center.cov_px for i in ok]  # type: ignore[union-attr]
        cov = None if any(c is None for c in covs) else np.array(covs)
        try:
            reg = register(cmm, uv, cam, center_cov_px2=cov)
            new, new_cov, outliers = reg.cmm2camera, reg.covariance, list(reg.outliers)
            own_um, own_px = reg.mean_um, reg.rms_px
        except CalibrationError as exc:
            pose_error = str(exc)
    for k in outliers:
        row = session.rows[ok[k]]
        warnings.append(f"{session.points_path}: line {row.line}: {row.name}: an outlier of "
                        "the new pose fit, left out of it")

    reproj: list[tuple[CheckItem, str]] = []
    miss = "camera.yaml has no pixel_size_mm" if n_ok else "no usable image"
    for item, own in ((_judge_max("F_RT", mean_um, lim.max_reprojection_um,
                                  warn.get("max_reprojection_um"), "um", miss),
                       None if own_um is None else f"{own_um:.3f} um"),
                      (_judge_max("RMS", rms_px, lim.max_reprojection_px,
                                  warn.get("max_reprojection_px"), "px", "no usable image"),
                       None if own_px is None else f"{own_px:.3f} px")):
        if item is not None:
            items.append(item)
            reproj.append((item, own or ""))
    lim_img, warn_img = lim.max_image_residual_px, warn.get("max_image_residual_px")
    if lim_img is not None or warn_img is not None:
        worst = float(d.max()) if n_ok else None
        item = _judge_max("image residual", worst, lim_img, warn_img, "px", "no usable image")
        assert item is not None
        bound = lim_img if item.status == "FAIL" else warn_img
        if item.status in ("FAIL", "WARN") and worst is not None and bound is not None:
            names = [f"{session.rows[ok[i]].name} (line {session.rows[ok[i]].line}, "
                     f"{d[i]:.3f} px)" for i in np.argsort(-d) if d[i] > bound]
            item = replace(item, detail=item.detail + ": " + ", ".join(names))
        items.append(item)

    change = rot_deg = u_change = u_rot = m_dist = None
    significant: bool | None = None
    k_sig = float(lim.k_sigma)
    q = math.sqrt(_chi2_quantile(k_sig, 6))
    sig_text = ""
    if new is not None:
        old = calibration.cmm2camera
        corners = _box_corners(cmm)
        disp = new.apply(corners) - old.apply(corners)
        norms = np.linalg.norm(disp, axis=1)
        c = int(np.argmax(norms))
        change = float(norms[c])
        rot_deg = math.degrees(relative_angle(new.rotation, old.rotation))
        old_cov = calibration.covariance
        if old_cov is not None and new_cov is not None:
            s = old_cov + new_cov
            dp = _params(new) - _params(old)
            dp[:3] = (dp[:3] + np.pi) % (2 * np.pi) - np.pi
            try:
                m_dist = float(np.sqrt(max(float(dp @ np.linalg.solve(s, dp)), 0.0)))
            except np.linalg.LinAlgError:
                m_dist = None
            if m_dist is not None:
                significant = m_dist > q
                sig_text = (f"m = {m_dist:.2f} {'>' if significant else '<='} {q:.2f} "
                            f"at k = {k_sig:g}")
                j_new = _point_jacobian(new, corners[c])
                j_old = _point_jacobian(old, corners[c])
                cov_d = j_new @ new_cov @ j_new.T + j_old @ old_cov @ j_old.T
                u_change = float(np.sqrt(max(np.linalg.eigvalsh(cov_d)[-1], 0.0)))
                cov_w = _rotvec_cov(new, new_cov) + _rotvec_cov(old, old_cov)
                u_rot = math.degrees(float(np.sqrt(max(np.linalg.eigvalsh(cov_w)[-1], 0.0))))
        for item in (_judge_pose("pose change", change, u_change, lim.max_pose_change_mm,
                                 warn.get("max_pose_change_mm"), "mm", significant, k_sig,
                                 sig_text),
                     _judge_pose("rotation", rot_deg, u_rot, lim.max_rotation_deg,
                                 warn.get("max_rotation_deg"), "deg", significant, k_sig,
                                 sig_text)):
            if item is not None:
                items.append(item)
    else:
        why = pose_error or f"{n_ok} usable images, a pose needs {MIN_OBSERVATIONS}"
        for name, key in (("pose change", "max_pose_change_mm"),
                          ("rotation", "max_rotation_deg")):
            if getattr(lim, key) is not None:
                items.append(CheckItem(name, "FAIL", None, "mm" if name == "pose change"
                                       else "deg", getattr(lim, key), warn.get(key),
                                       detail=f"{name} unknown: no new pose ({why})"))

    if significant is False:  # reprojection beyond its limit, yet the camera has not moved
        for item, own in reproj:
            if item.status == "FAIL":
                k = items.index(item)
                items[k] = replace(item, status="WARN", detail=(
                    f"{item.detail}, but the pose change is not significant: the check "
                    f"images' own scatter ({item.name} through their own pose {own})"))
    status = max((i.status for i in items), key=lambda s: _STATUS_ORDER[s], default="PASS")
    status = "PASS" if status == "SKIP" else status
    passed = status != "FAIL"
    bad = len(meas) - n_ok
    shown = [i for i in items if i.name != "usable images" or i.status != "PASS"]
    parts = [i.detail for i in shown if i.status in ("FAIL", "WARN")] or \
        [i.detail for i in shown]
    verdict = (f"{status}: {'; '.join(parts)} "
               f"({n_ok} images" + (f" of {len(meas)} usable)" if bad else ")"))
    observations = []
    j = 0
    for row, m in zip(session.rows, meas):
        o: dict[str, Any] = {"image": row.name, "line": row.line}
        if m.center is None:
            o.update(center_px=None, error=m.error)
        else:
            o.update(center_px=m.center.center_px.tolist(), residual_px=res[j].tolist())
            j += 1
        observations.append(o)
    figures = {"method": method, "images": len(meas), "usable": n_ok,
               "reprojection_mean_um": mean_um, "reprojection_rms_px": rms_px,
               "max_image_residual_px": float(d.max()) if n_ok else None,
               "pose_change_mm": change, "pose_change_u_mm": u_change,
               "rotation_deg": rot_deg, "rotation_u_deg": u_rot,
               "mahalanobis": m_dist, "mahalanobis_limit": q if m_dist is not None else None,
               "significant": significant,
               "cmm_to_camera_new": None if new is None else new.to_json(),
               "covariance_new": None if new_cov is None else new_cov.tolist()}
    paths: dict[str, str | None] = {"session": str(session.root.resolve())}
    paths.update(inputs or {})
    failures = [i.detail for i in items if i.status == "FAIL"]
    return CheckReport(passed, verdict, figures, lim, failures, observations, status, items,
                       warnings + [i.detail for i in items if i.status == "WARN"], created,
                       {"name": "cmmvision", "version": __version__}, paths)
