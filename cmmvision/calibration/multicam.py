"""Several cameras calibrated from the same sphere positions: relative poses, joint fit.

Each camera is registered to the CMM on its own
(:func:`cmmvision.calibration.pipeline.calibrate_cameras`); the pose of one
camera relative to another follows from the two (:func:`relative_pose`): with
``X_a = R_a X + T_a`` and ``X_b = R_b X + T_b``, ``a2b`` is
``X_b = R_ab X_a + T_ab``, ``R_ab = R_b R_a^T``, ``T_ab = T_b - R_ab T_a``.  Its
covariance is propagated from the two cameras' 6x6 pose covariances
(``(alpha, beta, gamma, tx, ty, tz)``, rad and mm) through the Jacobian of that
composition (central differences), the two treated as independent.

:func:`refine_jointly` fits every pose and the sphere positions together, the
CMM readings taken as noisy (a given sigma per axis), so that the cameras
triangulate the positions.  Measured against the simulator's truth
(``benchmarks/bench_calibration.py`` part 5, docs/benchmarks.md): with the
presets' 0.5 um CMM it changes the pose errors by less than 4 % (the
CMM reads the sphere more precisely than an image locates it), with a 20 um CMM
it halves each camera's rotation error and cuts the relative poses' 4-7x (modelling the
CMM's noise in each camera alone gains almost nothing: the gain is the sharing).  So
the separate fits are the default and ``calibrate --cmm-sigma-um`` asks for the
joint one (:func:`with_joint_pose` writes it into each camera's calibration).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cmmvision.calibration.result import Calibration
from cmmvision.frames import RigidTransform, matrix_to_euler_xyz, relative_angle

PARAMS = ("alpha_rad", "beta_rad", "gamma_rad", "tx_mm", "ty_mm", "tz_mm")


def _params(pose: RigidTransform) -> np.ndarray:
    return np.concatenate([pose.euler_xyz_rad, pose.translation])


def _pose(p: np.ndarray) -> RigidTransform:
    return RigidTransform.from_euler_xyz(p[:3], p[3:])


def _relative(pa: np.ndarray, pb: np.ndarray, ref_euler: np.ndarray) -> np.ndarray:
    a, b = _pose(pa), _pose(pb)
    rab = b.rotation @ a.rotation.T
    e = matrix_to_euler_xyz(rab)
    e = ref_euler + (e - ref_euler + np.pi) % (2 * np.pi) - np.pi  # no wrap between samples
    return np.concatenate([e, b.translation - rab @ a.translation])


def _centre(p: np.ndarray) -> np.ndarray:
    pose = _pose(p)
    return -pose.rotation.T @ pose.translation


@dataclass(frozen=True)
class RelativePose:
    """The pose of camera ``to`` relative to camera ``frm`` and its uncertainty.

    Parameters
    ----------
    frm, to : str
        The cameras' names.
    a2b : RigidTransform
        ``X_to = R @ X_frm + T`` (camera frames, mm).
    covariance : ndarray, shape (6, 6), or None
        Of ``a2b``'s ``(alpha, beta, gamma, tx, ty, tz)``, rad and mm; None when a
        camera's calibration has no covariance.
    baseline_mm : float
        Distance between the two camera centres.
    baseline_std_mm : float or None
    rotation_deg : float
        The angle of ``R``.
    """

    frm: str
    to: str
    a2b: RigidTransform
    covariance: np.ndarray | None
    baseline_mm: float
    baseline_std_mm: float | None
    rotation_deg: float

    @property
    def std(self) -> np.ndarray | None:
        """Standard deviations of ``(alpha, beta, gamma, tx, ty, tz)``, or None."""
        return None if self.covariance is None else np.sqrt(np.diag(self.covariance))

    def to_json(self) -> dict[str, Any]:
        """The ``relative_poses`` item of calibration.json."""
        out: dict[str, Any] = {"from": self.frm, "to": self.to,
                               "camera_to_camera": self.a2b.to_json(),
                               "baseline_mm": self.baseline_mm,
                               "baseline_std_mm": self.baseline_std_mm,
                               "rotation_deg": self.rotation_deg}
        if self.covariance is not None:
            out["covariance"] = np.asarray(self.covariance).tolist()
            out["std"] = {k: float(v) for k, v in
                          zip(PARAMS, np.sqrt(np.diag(self.covariance)))}
        return out


def relative_pose(frm: str, a: Calibration, to: str, b: Calibration) -> RelativePose:
    """The pose of camera ``b`` relative to camera ``a`` (see the module docstring).

    Parameters
    ----------
    frm, to : str
        Names of ``a`` and ``b``.
    a, b : Calibration
    """
    cov = None
    if a.covariance is not None and b.covariance is not None:
        cov = np.zeros((12, 12))
        cov[:6, :6] = a.covariance
        cov[6:, 6:] = b.covariance
    return _relative_pose(frm, a.cmm2camera, to, b.cmm2camera, cov)


def _relative_pose(frm: str, a: RigidTransform, to: str, b: RigidTransform,
                   joint: np.ndarray | None, step: float = 1e-7) -> RelativePose:
    """``b`` relative to ``a``; ``joint``: the 12x12 covariance of both cameras' parameters
    (central-difference Jacobian, ``step`` in rad and mm)."""
    pa, pb = _params(a), _params(b)
    a2b = b @ a.inverse()
    ref = a2b.euler_xyz_rad
    base = float(np.linalg.norm(_centre(pa) - _centre(pb)))
    cov = base_std = None
    if joint is not None:
        p = np.concatenate([pa, pb])
        jac = np.empty((6, 12))
        jb = np.empty(12)
        for k in range(12):
            dp = np.zeros(12)
            dp[k] = step
            hi, lo = p + dp, p - dp
            jac[:, k] = (_relative(hi[:6], hi[6:], ref) - _relative(lo[:6], lo[6:], ref)) \
                / (2 * step)
            jb[k] = (np.linalg.norm(_centre(hi[:6]) - _centre(hi[6:]))
                     - np.linalg.norm(_centre(lo[:6]) - _centre(lo[6:]))) / (2 * step)
        cov = jac @ joint @ jac.T
        cov = 0.5 * (cov + cov.T)
        base_std = float(np.sqrt(max(float(jb @ joint @ jb), 0.0)))
    return RelativePose(frm, to, a2b, cov, base, base_std,
                        float(np.rad2deg(relative_angle(a2b.rotation, np.eye(3)))))


def relative_poses(calibrations: Sequence[tuple[str, Calibration]]) -> list[RelativePose]:
    """Every pair ``(i < j)`` of calibrated cameras: the pose of ``j`` relative to ``i``."""
    out = []
    for i, (na, ca) in enumerate(calibrations):
        for nb, cb in calibrations[i + 1:]:
            out.append(relative_pose(na, ca, nb, cb))
    return out


@dataclass(frozen=True)
class JointRefinement:
    """Every camera's pose refined together with the sphere positions (:func:`refine_jointly`).

    Parameters
    ----------
    names : tuple of str
    poses : tuple of RigidTransform
        ``cmm2camera`` of each camera.
    covariance : ndarray, shape (6 C, 6 C)
        Of every camera's ``(alpha, beta, gamma, tx, ty, tz)``, in ``names`` order,
        with the cross terms the shared positions give; rad and mm.
    positions_mm : ndarray, shape (P, 3)
        The refined sphere positions (CMM frame).
    cmm_sigma_mm : float
        The CMM's standard deviation per axis the fit assumed.
    """

    names: tuple[str, ...]
    poses: tuple[RigidTransform, ...]
    covariance: np.ndarray
    positions_mm: np.ndarray
    cmm_sigma_mm: float

    def camera_covariance(self, k: int) -> np.ndarray:
        return self.covariance[6 * k:6 * k + 6, 6 * k:6 * k + 6]

    def relative(self, i: int, j: int) -> RelativePose:
        """The pose of camera ``j`` relative to camera ``i``, with the joint covariance."""
        cov = np.zeros((12, 12))
        idx = [*range(6 * i, 6 * i + 6), *range(6 * j, 6 * j + 6)]
        cov[:, :] = self.covariance[np.ix_(idx, idx)]
        return _relative_pose(self.names[i], self.poses[i], self.names[j], self.poses[j], cov)


def refine_jointly(calibrations: Sequence[tuple[str, Calibration]], cmm_sigma_mm: float
                   ) -> JointRefinement:
    """Refine every camera's pose and the sphere positions together.

    The CMM points are not taken as exact: each position ``j`` has an unknown
    true centre ``X_j`` with the CMM's reading ``Y_j = X_j + e_j``, ``e_j ~
    N(0, cmm_sigma^2 I)``, and every camera that saw it observes
    ``u_cj = project_c(R_c X_j + T_c) + n_cj`` (``n_cj`` with the centre
    covariance of the observation plus the camera's own isotropic term,
    re-estimated after a first pass).  Rows of different cameras are the same
    position when their group and CMM point are equal.  Gauss-Newton /
    Levenberg-Marquardt over all poses and positions from the separate fits.

    Parameters
    ----------
    calibrations : sequence of (name, Calibration)
        The cameras' separate calibrations (their usable, non-outlier rows are used).
    cmm_sigma_mm : float
        The CMM's standard deviation per axis, mm (> 0).
    """
    import cv2
    from scipy.optimize import least_squares

    from cmmvision.calibration.registration import euler_jacobian
    from cmmvision.frames import rotvec_to_matrix

    if not cmm_sigma_mm > 0:
        raise ValueError(f"cmm_sigma_mm must be > 0, got {cmm_sigma_mm}")
    keys: dict[tuple[int, tuple[float, ...]], int] = {}
    cams = []
    for _, cal in calibrations:
        rows = [o for o in cal.observations if o.usable and not o.outlier and o.cmm_mm is not None]
        idx = []
        for o in rows:
            assert o.cmm_mm is not None
            key = (o.group, tuple(np.round(o.cmm_mm, 9)))
            idx.append(keys.setdefault(key, len(keys)))
        uv = np.array([o.center_px for o in rows], dtype=float)
        cov = np.array([np.zeros((2, 2)) if o.center_cov_px2 is None
                        else np.asarray(o.center_cov_px2, dtype=float) for o in rows])
        cams.append((cal, np.array(idx), uv, cov))
    y = np.zeros((len(keys), 3))
    for (_, xyz), j in keys.items():
        y[j] = xyz
    nc, npos = len(cams), len(y)
    r0 = [cal.cmm2camera.rotation for cal, *_ in cams]
    p0 = np.concatenate([np.concatenate([np.zeros(3), cal.cmm2camera.translation])
                         for cal, *_ in cams] + [np.zeros(3 * npos)])

    def whitening(s2: list[float]) -> list[np.ndarray]:
        return [np.linalg.inv(np.linalg.cholesky(cov + (s + 1e-12) * np.eye(2)))
                for (_, _, _, cov), s in zip(cams, s2)]

    def model(p: np.ndarray, white: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        x = y + p[6 * nc:].reshape(npos, 3)
        res, rows = [], []
        for k, (cal, idx, uv, _cov) in enumerate(cams):
            w, t = p[6 * k:6 * k + 3], p[6 * k + 3:6 * k + 6]
            rk = rotvec_to_matrix(w) @ r0[k]
            proj, jac = cv2.projectPoints(x[idx] @ r0[k].T, w.reshape(3, 1), t.reshape(3, 1),
                                          cal.camera.matrix, cal.camera.distortion)
            jac = jac[:, :6].reshape(len(idx), 2, 6)
            wh = white[k]
            res.append(np.einsum("nij,nj->ni", wh, proj.reshape(-1, 2) - uv).ravel())
            block = np.zeros((len(idx), 2, len(p)))
            block[:, :, 6 * k:6 * k + 6] = jac
            jx = jac[:, :, 3:] @ rk                       # d uv / d X = d uv / d X_cam @ R
            for n, j in enumerate(idx):
                block[n, :, 6 * nc + 3 * j:6 * nc + 3 * j + 3] = jx[n]
            rows.append(np.einsum("nij,njk->nik", wh, block).reshape(-1, len(p)))
        prior = np.zeros((3 * npos, len(p)))
        prior[:, 6 * nc:] = np.eye(3 * npos) / cmm_sigma_mm
        res.append(p[6 * nc:] / cmm_sigma_mm)
        rows.append(prior)
        return np.concatenate(res), np.vstack(rows)

    s2 = [0.0] * nc
    p = p0
    for _ in range(2):
        white = whitening(s2)
        sol = least_squares(lambda q, wh=white: model(q, wh)[0], p,
                            jac=lambda q, wh=white: model(q, wh)[1], method="lm",
                            xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
        p = sol.x
        # each camera's isotropic term: what its centre covariances leave unexplained
        # (moments: E|r|^2 = trace(C) + 2 s^2)
        raw = model(p, [np.broadcast_to(np.eye(2), (len(c[1]), 2, 2)) for c in cams])[0]
        start = 0
        for k, (_, rows_k, _, cov) in enumerate(cams):
            n = len(rows_k)
            r = raw[start:start + 2 * n].reshape(n, 2)
            start += 2 * n
            excess = float(np.mean(np.sum(r * r, axis=1) - np.trace(cov, axis1=1, axis2=2)))
            s2[k] = max(0.0, 0.5 * excess)
    white = whitening(s2)
    _, jac = model(p, white)
    cov_all = np.linalg.pinv(jac.T @ jac)
    poses, blocks = [], np.zeros((6 * nc, 6 * len(p)))
    for k in range(nc):
        rk = rotvec_to_matrix(p[6 * k:6 * k + 3]) @ r0[k]
        poses.append(RigidTransform(rk, p[6 * k + 3:6 * k + 6]))
        blocks[6 * k:6 * k + 3, 6 * k:6 * k + 3] = euler_jacobian(rk)
        blocks[6 * k + 3:6 * k + 6, 6 * k + 3:6 * k + 6] = np.eye(3)
    blocks = blocks[:, :len(p)]
    cov = blocks @ cov_all @ blocks.T
    return JointRefinement(tuple(n for n, _ in calibrations), tuple(poses),
                           0.5 * (cov + cov.T), y + p[6 * nc:].reshape(npos, 3), cmm_sigma_mm)


def with_joint_pose(cal: Calibration, joint: JointRefinement, k: int) -> Calibration:
    """``cal`` with camera ``k``'s pose and covariance from ``joint``.

    The residuals and figures (``residual_px``, F_RT, RMS) are recomputed against
    the new pose and the CMM points as read, and ``registration`` gains
    ``joint``: the CMM sigma assumed, the cameras and positions refined together,
    and the separate fit's pose (``separate_cmm_to_camera``).
    """
    from dataclasses import replace

    pose = joint.poses[k]
    obs = []
    dist = []
    for o in cal.observations:
        if o.center_px is None or o.cmm_mm is None:
            obs.append(o)
            continue
        res = o.center_px - cal.camera.project(pose.apply(o.cmm_mm))
        res = np.asarray(res, dtype=float).reshape(2)
        obs.append(replace(o, residual_px=res))
        if not o.outlier:
            dist.append(float(np.hypot(res[0], res[1])))
    d = np.array(dist)
    pix = cal.camera.pixel_size_mm
    reg = dict(cal.registration)
    reg["joint"] = {"cmm_sigma_um": joint.cmm_sigma_mm * 1e3, "cameras": list(joint.names),
                    "positions": int(len(joint.positions_mm)),
                    "separate_cmm_to_camera": cal.cmm2camera.to_json()}
    return replace(cal, cmm2camera=pose, covariance=joint.camera_covariance(k),
                   observations=obs, registration=reg,
                   reprojection_rms_px=float(np.sqrt(np.mean(d * d))) if len(d) else float("nan"),
                   reprojection_mean_um=None if pix is None or not len(d)
                   else float(np.mean(d) * pix * 1e3))
