"""The calibration result and ``calibration.json`` (docs/formats/calibration.md).

:class:`Calibration` is what :func:`cmmvision.calibration.pipeline.calibrate`
returns and :func:`load_calibration` reads back (the tracking side uses its
``cmm2camera`` and ``camera``).  :func:`write_calibration` writes exactly the
keys of docs/formats/calibration.md, plus optional keys: per observation ``line``,
``cmm_mm``, ``outlier``, ``center_cam_mm`` (methods with a 3D centre) and
``center_cov_px2`` (the 2x2 covariance of ``center_px`` from the centre fit, px^2,
which weighted the observation in the registration); at the top level
``covariance`` (of ``(alpha, beta, gamma, tx, ty, tz)``, rad and mm; also per
group), ``std`` (their standard deviations), ``outliers``, ``registration`` (how
the fit weighted and tested the rows) and ``warnings``.

A calibration that could not be made (fewer than 6 usable rows, or no pose) is a
:class:`FailedCalibration`: falsy, with the reason and every row, written with
``"status": "failed"`` and no pose; :func:`load_calibration` refuses it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cmmvision.camera import Camera
from cmmvision.exceptions import InputError
from cmmvision.fileio import atomic_write, make_parent, read_json_object
from cmmvision.frames import RigidTransform

FORMAT = "cmmvision.calibration/1"


@dataclass(frozen=True)
class ObservationResult:
    """One image of the session, as calibration.json lists it.

    Parameters
    ----------
    image : str
        Path as written in ``spheres.csv`` (relative to the session folder).
    group : int
    center_px : ndarray, shape (2,), or None
        Image of the sphere centre, captured px; None when the image is unusable.
    ellipse : dict or None
        ``{"center_px", "semi_axes_px", "angle_rad"}`` of the fitted outline, captured px.
    edge_points : int
    residual_px : ndarray, shape (2,), or None
        ``center_px - project(cmm2camera(cmm_mm))``, px.
    error : str or None
        Why the image is unusable.
    cmm_mm : ndarray, shape (3,), or None
    line : int or None
        Line of ``spheres.csv``.
    outlier : bool
        Left out of the fit by the registration's outlier test.
    center_cam_mm : ndarray, shape (3,), or None
    found_by : str
        How the sphere was found (``seed``, ``detected``, ``predicted``, ...; see
        :class:`cmmvision.calibration.pipeline.ImageMeasurement`); "" unknown.
    edge_model : dict
        The edge estimator used and how well the image fitted it (see
        :attr:`cmmvision.calibration.edges.EdgeResult.model_report`).
    center_cov_px2 : ndarray, shape (2, 2), or None
        Covariance of ``center_px`` from the centre fit, px^2.
    """

    image: str
    group: int
    center_px: np.ndarray | None
    ellipse: dict[str, Any] | None
    edge_points: int
    residual_px: np.ndarray | None = None
    error: str | None = None
    cmm_mm: np.ndarray | None = None
    line: int | None = None
    outlier: bool = False
    center_cam_mm: np.ndarray | None = None
    found_by: str = ""
    edge_model: dict[str, Any] = field(default_factory=dict)
    center_cov_px2: np.ndarray | None = None

    @property
    def usable(self) -> bool:
        return self.center_px is not None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "image": self.image, "group": int(self.group),
            "center_px": None if self.center_px is None else [float(v) for v in self.center_px],
            "ellipse": self.ellipse,
            "edge_points": int(self.edge_points),
            "residual_px": None if self.residual_px is None
            else [float(v) for v in self.residual_px],
        }
        if self.error is not None:
            out["error"] = self.error
        if self.line is not None:
            out["line"] = int(self.line)
        if self.cmm_mm is not None:
            out["cmm_mm"] = [float(v) for v in self.cmm_mm]
        if self.outlier:
            out["outlier"] = True
        if self.center_cam_mm is not None:
            out["center_cam_mm"] = [float(v) for v in self.center_cam_mm]
        if self.found_by:
            out["found_by"] = self.found_by
        if self.edge_model:
            out["edge_model"] = dict(self.edge_model)
        if self.center_cov_px2 is not None:
            out["center_cov_px2"] = np.asarray(self.center_cov_px2, dtype=float).tolist()
        return out


@dataclass(frozen=True)
class GroupResult:
    """The fit of one group (docs/formats/calibration.md ``groups``)."""

    group: int
    cmm2camera: RigidTransform
    reprojection_mean_um: float | None
    reprojection_rms_px: float
    observations: int = 0
    covariance: np.ndarray | None = None

    def to_json(self) -> dict[str, Any]:
        out = {"group": int(self.group), "cmm_to_camera": self.cmm2camera.to_json(),
               "reprojection_mean_um": self.reprojection_mean_um,
               "reprojection_rms_px": self.reprojection_rms_px,
               "observations": int(self.observations)}
        if self.covariance is not None:
            out["covariance"] = np.asarray(self.covariance, dtype=float).tolist()
        return out


@dataclass(frozen=True)
class Calibration:
    """A camera-to-CMM calibration.

    Parameters
    ----------
    cmm2camera : RigidTransform
        ``X_camera = R @ X_cmm + T``.
    camera : Camera
    method : str
        The centre-image method used.
    reprojection_mean_um : float or None
        The paper's F_RT (needs ``camera.pixel_size_mm``), um.
    reprojection_rms_px : float
    groups : list of GroupResult
    stability, stability_paper : dict or None
        Present with 2 or more groups (docs/formats/calibration.md).
    observations : list of ObservationResult
    covariance : ndarray, shape (6, 6), or None
        Of ``(alpha, beta, gamma, tx, ty, tz)``, rad and mm.
    camera_path : Path or None
        Where the camera file is (absolute).
    session : Path or None
        The session folder (absolute).
    registration : dict
        How the fit weighted and tested the rows (``calibration.json``
        ``registration``): ``weighting``, ``extra_sigma_px``, ``outlier_sigma``,
        ``good_rows``.
    warnings : list of str
        About the input and the fit (a cut-off last line, duplicate rows, outliers,
        fewer than 6 good rows carrying the fit ...).
    camera_name : str or None
        The camera's name in a session of several cameras (``camera_name`` in
        calibration.json); None for a one-camera session.
    relative_poses : list of dict
        To each other camera of the session (``relative_poses`` in
        calibration.json, see :func:`cmmvision.calibration.multicam.relative_pose`).
    """

    cmm2camera: RigidTransform
    camera: Camera
    method: str
    reprojection_mean_um: float | None
    reprojection_rms_px: float
    groups: list[GroupResult] = field(default_factory=list)
    stability: dict[str, float] | None = None
    stability_paper: dict[str, float] | None = None
    observations: list[ObservationResult] = field(default_factory=list)
    covariance: np.ndarray | None = None
    camera_path: Path | None = None
    session: Path | None = None
    registration: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    camera_name: str | None = None
    relative_poses: list[dict[str, Any]] = field(default_factory=list)

    status = "ok"

    def __bool__(self) -> bool:
        return True

    @property
    def camera2cmm(self) -> RigidTransform:
        return self.cmm2camera.inverse()

    @property
    def usable(self) -> list[ObservationResult]:
        return [o for o in self.observations if o.usable]

    @property
    def outliers(self) -> list[str]:
        return [o.image for o in self.observations if o.outlier]

    def to_json(self, folder: str | Path | None = None) -> dict[str, Any]:
        """The calibration.json object; paths relative to ``folder`` (the output's folder)."""
        rel = _relative_to(folder)
        out: dict[str, Any] = {
            "format": FORMAT,
            "status": "ok",
            "method": self.method,
            "session": rel(self.session),
            "camera": rel(self.camera_path),
        }
        if self.camera_name is not None:
            out["camera_name"] = self.camera_name
        out.update({
            "cmm_to_camera": self.cmm2camera.to_json(),
            "reprojection_mean_um": self.reprojection_mean_um,
            "reprojection_rms_px": self.reprojection_rms_px,
            "groups": [g.to_json() for g in self.groups],
        })
        if self.relative_poses:
            out["relative_poses"] = self.relative_poses
        if self.stability is not None:
            out["stability"] = self.stability
            out["stability_paper"] = self.stability_paper
        if self.covariance is not None:
            out["covariance"] = np.asarray(self.covariance).tolist()
            out["std"] = {k: float(v) for k, v in zip(
                ("alpha_rad", "beta_rad", "gamma_rad", "tx_mm", "ty_mm", "tz_mm"),
                np.sqrt(np.diag(self.covariance)))}
        out["outliers"] = self.outliers
        if self.registration:
            out["registration"] = self.registration
        if self.warnings:
            out["warnings"] = list(self.warnings)
        out["observations"] = [o.to_json() for o in self.observations]
        return out


def _relative_to(folder: str | Path | None) -> Any:
    def rel(p: Path | None) -> str | None:
        if p is None:
            return None
        if folder is None:
            return str(p)
        return Path(os.path.relpath(Path(p).resolve(), Path(folder).resolve())).as_posix()

    return rel


@dataclass(frozen=True)
class FailedCalibration:
    """A calibration that could not be made; falsy, with the reason and every row.

    Parameters
    ----------
    reason : str
        Why (``"only 4 usable observations; a calibration needs at least 6"``).
    camera, method, observations, camera_path, session, warnings, camera_name
        As in :class:`Calibration`; every unusable observation has its ``error``.
    """

    reason: str
    camera: Camera
    method: str
    observations: list[ObservationResult] = field(default_factory=list)
    camera_path: Path | None = None
    session: Path | None = None
    warnings: list[str] = field(default_factory=list)
    camera_name: str | None = None

    status = "failed"

    def __bool__(self) -> bool:
        return False

    @property
    def usable(self) -> list[ObservationResult]:
        return [o for o in self.observations if o.usable]

    def to_json(self, folder: str | Path | None = None) -> dict[str, Any]:
        """The calibration.json object of a failed calibration (no pose; see docs/formats)."""
        rel = _relative_to(folder)
        out: dict[str, Any] = {"format": FORMAT, "status": "failed", "error": self.reason,
                               "method": self.method, "session": rel(self.session),
                               "camera": rel(self.camera_path)}
        if self.camera_name is not None:
            out["camera_name"] = self.camera_name
        if self.warnings:
            out["warnings"] = list(self.warnings)
        out["observations"] = [o.to_json() for o in self.observations]
        return out


def write_calibration(calibration: Calibration | FailedCalibration, path: str | Path) -> Path:
    """Write ``calibration.json`` (atomically); camera and session paths relative to its folder.

    If the calibration has no camera file (built in memory), ``camera.yaml`` is
    written beside the output and referenced.

    Raises
    ------
    InputError
        When the file cannot be written.
    """
    p = make_parent(path)
    cal = calibration
    if cal.camera_path is None:
        cam_path = p.parent / "camera.yaml"
        cal.camera.save(cam_path)
        cal = replace(cal, camera_path=cam_path)
    atomic_write(p, json.dumps(cal.to_json(p.parent), indent=1) + "\n")
    return p


# ------------------------------------------------------------------ reading
def _num(obj: dict[str, Any], key: str, file: Path, where: str,
         optional: bool = False) -> float | None:
    if key not in obj or obj[key] is None:
        if optional:
            return None
        raise InputError("missing key", file=file, where=f"{where}{key}", expected="a number")
    v = obj[key]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise InputError("not a number", file=file, where=f"{where}{key}", expected="a number")
    return float(v)


def _vec(v: Any, n: int, file: Path, where: str) -> np.ndarray:
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("not numeric", file=file, where=where, expected=f"{n} numbers") from None
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise InputError(f"has shape {arr.shape}", file=file, where=where,
                         expected=f"{n} finite numbers")
    return arr


def _matrix(v: Any, n: int, file: Path, where: str) -> np.ndarray | None:
    """An optional n x n covariance (symmetric, finite); None when absent."""
    if v is None:
        return None
    try:
        arr = np.asarray(v, dtype=np.float64).reshape(n, n)
    except (TypeError, ValueError):
        raise InputError(f"not a {n}x{n} matrix", file=file, where=where) from None
    if not np.all(np.isfinite(arr)) or not np.allclose(arr, arr.T, rtol=1e-6, atol=0.0):
        raise InputError(f"not a symmetric {n}x{n} matrix of finite numbers", file=file,
                         where=where, expected="a covariance")
    return arr


def load_calibration(path: str | Path) -> Calibration:
    """Read ``calibration.json``; the camera is loaded from its path relative to the file.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    Calibration

    Raises
    ------
    InputError
        Naming the file and key when the file, a key or the camera file is bad.
    """
    p = Path(path)
    data = read_json_object(p, expected="a calibration.json file", format_id=FORMAT)
    status = data.get("status", "ok")
    if status != "ok":
        raise InputError(f"status is {status!r}: {data.get('error', 'no reason given')}",
                         file=p, where="status",
                         expected="a successful calibration (\"status\": \"ok\")")
    cam_rel = data.get("camera")
    if not isinstance(cam_rel, str) or not cam_rel:
        raise InputError("missing key", file=p, where="camera",
                         expected="the camera.yaml path relative to this file")
    cam_path = (p.parent / cam_rel)
    camera = Camera.load(cam_path)
    pose = RigidTransform.from_json(data.get("cmm_to_camera"), file=p)
    method = data.get("method")
    if not isinstance(method, str):
        raise InputError("missing key", file=p, where="method", expected="a method name")
    mean_um = _num(data, "reprojection_mean_um", p, "", optional=True)
    rms = _num(data, "reprojection_rms_px", p, "", optional=True)
    groups = []
    for i, g in enumerate(data.get("groups") or []):
        w = f"groups[{i}]."
        if not isinstance(g, dict):
            raise InputError("not an object", file=p, where=f"groups[{i}]")
        gnum = g.get("group", 0)
        if isinstance(gnum, bool) or not isinstance(gnum, int):
            raise InputError("not an integer", file=p, where=f"{w}group")
        groups.append(GroupResult(
            gnum, RigidTransform.from_json(g.get("cmm_to_camera"), file=p,
                                           where=f"{w}cmm_to_camera"),
            _num(g, "reprojection_mean_um", p, w, optional=True),
            _num(g, "reprojection_rms_px", p, w, optional=True) or float("nan"),
            int(g.get("observations", 0) or 0),
            _matrix(g.get("covariance"), 6, p, f"{w}covariance")))
    obs = []
    for i, o in enumerate(data.get("observations") or []):
        w = f"observations[{i}]"
        if not isinstance(o, dict) or not isinstance(o.get("image"), str):
            raise InputError("not an observation", file=p, where=w,
                             expected="an object with image, group, center_px")
        c = o.get("center_px")
        r = o.get("residual_px")
        cm = o.get("cmm_mm")
        cc = o.get("center_cam_mm")
        cv = o.get("center_cov_px2")
        obs.append(ObservationResult(
            image=o["image"], group=int(o.get("group", 0) or 0),
            center_px=None if c is None else _vec(c, 2, p, f"{w}.center_px"),
            ellipse=o.get("ellipse"), edge_points=int(o.get("edge_points", 0) or 0),
            residual_px=None if r is None else _vec(r, 2, p, f"{w}.residual_px"),
            error=o.get("error"),
            cmm_mm=None if cm is None else _vec(cm, 3, p, f"{w}.cmm_mm"),
            line=o.get("line"), outlier=bool(o.get("outlier", False)),
            center_cam_mm=None if cc is None else _vec(cc, 3, p, f"{w}.center_cam_mm"),
            found_by=str(o.get("found_by", "") or ""),
            edge_model=dict(o["edge_model"]) if isinstance(o.get("edge_model"), dict) else {},
            center_cov_px2=_matrix(cv, 2, p, f"{w}.center_cov_px2")))
    cov_arr = _matrix(data.get("covariance"), 6, p, "covariance")
    sess = data.get("session")
    reg = data.get("registration")
    warn = data.get("warnings")
    cam_name = data.get("camera_name")
    if cam_name is not None and not isinstance(cam_name, str):
        raise InputError(f"bad value {cam_name!r}", file=p, where="camera_name",
                         expected="the camera's name")
    rel_poses = data.get("relative_poses")
    return Calibration(
        cmm2camera=pose, camera=camera, method=method, reprojection_mean_um=mean_um,
        reprojection_rms_px=float("nan") if rms is None else rms, groups=groups,
        stability=data.get("stability"), stability_paper=data.get("stability_paper"),
        observations=obs, covariance=cov_arr, camera_path=cam_path.resolve(),
        session=(p.parent / sess).resolve() if isinstance(sess, str) else None,
        registration=reg if isinstance(reg, dict) else {},
        warnings=[str(x) for x in warn] if isinstance(warn, list) else [],
        camera_name=cam_name,
        relative_poses=[r for r in rel_poses if isinstance(r, dict)]
        if isinstance(rel_poses, list) else [])
