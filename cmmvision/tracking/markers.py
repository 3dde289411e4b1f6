"""Fiducial markers: detection, sub-pixel corners, poses, and hysteresis.

Pipeline for one frame:

1. :class:`MarkerDetector` finds ``cv2.aruco`` markers (one detector per
   dictionary in use), on the full frame or on regions of interest predicted
   from the last poses.
2. Corners are refined by :func:`refine_corners`: cv2.aruco's corner
   refinement (``CORNER_REFINE_SUBPIX``) is biased toward the inside of a
   blurred convex corner by 0.15-0.2 px on a ~50 px marker, so each side of
   the black square is instead located by sub-pixel edge points (the area
   estimator on the intensity profile across the edge, normalized between the
   local black and white levels: neither blur nor pixel locking moves it),
   undistorted
   through the camera model, fitted with a straight line (the sides are straight
   after undistortion), and adjacent lines intersected.  On simulated frames
   this brings the corner error from ~0.2 px to a few hundredths.
3. :func:`marker_pose` solves each marker's pose with ``cv2.solvePnP``
   (``SOLVEPNP_IPPE_SQUARE``) on the undistorted (normalized) corners.
4. :func:`object_pose` turns that into the object's pose in CMM coordinates
   through the calibration (``object2cmm = camera2cmm @ marker2camera @
   object2marker``).  An object that rests on the table may only slide and
   turn on it: its pose is ``T(x, y, z0) Rz(yaw) R0`` about its nominal pose
   (z0, R0), and (x, y, yaw) are solved by Gauss-Newton (analytic Jacobian)
   on the corner reprojection errors (a single camera is weak along its viewing ray, the
   table removes exactly that weakness).
5. :class:`PoseFilter` holds the reported pose so noise does not flicker the
   world: a new estimate replaces it when it moves more than a threshold, or
   when N consecutive estimates agree on a smaller but real change.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from cmmvision.camera import Camera
from cmmvision.frames import RigidTransform, rotvec_to_matrix

_HALF_CORNERS = np.array([[-1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [1.0, -1.0, 0.0], [-1.0, -1.0, 0.0]])


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The ``cv2.aruco`` predefined dictionary called ``name`` (e.g. ``"DICT_APRILTAG_36h11"``).

    Raises
    ------
    ValueError
        If OpenCV has no predefined dictionary of that name.
    """
    code = getattr(cv2.aruco, str(name), None)
    if not isinstance(code, int) or not str(name).startswith("DICT_"):
        raise ValueError(f"unknown cv2.aruco dictionary {name!r}")
    return cv2.aruco.getPredefinedDictionary(code)


def marker_corners_local(size_mm: float) -> np.ndarray:
    """The black square's corners in the marker frame, cv2.aruco order, shape (4, 3), mm.

    ``(-s/2, s/2, 0), (s/2, s/2, 0), (s/2, -s/2, 0), (-s/2, -s/2, 0)`` (FORMATS.md section 4).
    """
    return _HALF_CORNERS * (float(size_mm) / 2.0)


@dataclass(frozen=True)
class MarkerSpec:
    """A marker that tracks an object (the ``[object.marker]`` table of a scene).

    The scene's own ``cmmvision.collision.scene.Marker`` has the same fields and may be
    passed wherever a MarkerSpec is expected.

    Parameters
    ----------
    dictionary : str
        ``cv2.aruco`` predefined dictionary name.
    id : int
        The marker id (the name the scene file uses).
    size_mm : float
        Black square's edge length, mm.
    marker2object : RigidTransform
        The marker's frame in the object's frame.
    rests_on_table : bool
        Only x, y and yaw of the object may change.
    """

    dictionary: str
    id: int
    size_mm: float
    marker2object: RigidTransform = field(default_factory=RigidTransform.identity)
    rests_on_table: bool = False


@dataclass(frozen=True)
class MarkerDetection:
    """One detected marker.

    Attributes
    ----------
    dictionary : str
    marker_id : int
    corners_px : ndarray, shape (4, 2), px
        Captured-image corners in cv2.aruco order (refined when refinement succeeded).
    normalized : ndarray or None, shape (4, 2)
        The same corners undistorted to normalized coordinates (set by refinement).
    """

    dictionary: str
    marker_id: int
    corners_px: np.ndarray
    normalized: np.ndarray | None = None


class MarkerDetector:
    """``cv2.aruco`` detection for the dictionaries a scene uses.

    Parameters
    ----------
    dictionaries : iterable of str
        Predefined dictionary names.
    """

    def __init__(self, dictionaries: Iterable[str]) -> None:
        self._detectors: dict[str, cv2.aruco.ArucoDetector] = {}
        for name in sorted(set(dictionaries)):
            params = cv2.aruco.DetectorParameters()
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
            self._detectors[name] = cv2.aruco.ArucoDetector(aruco_dictionary(name), params)

    @property
    def dictionaries(self) -> tuple[str, ...]:
        return tuple(self._detectors)

    def detect(
        self, image: np.ndarray, rois: Sequence[tuple[int, int, int, int]] | None = None
    ) -> list[MarkerDetection]:
        """Detect markers.

        Parameters
        ----------
        image : ndarray, shape (H, W), uint8
            Grey image.
        rois : sequence of (x0, y0, x1, y1), optional
            Search only these pixel rectangles (clipped to the image); markers found
            in several overlapping rectangles are reported once.

        Returns
        -------
        list of MarkerDetection
            Sorted by (dictionary, id); a marker id seen twice keeps its first hit.
        """
        img = _as_grey(image)
        h, w = img.shape
        boxes = [(0, 0, w, h)] if rois is None else [
            (max(0, int(x0)), max(0, int(y0)), min(w, int(x1)), min(h, int(y1)))
            for x0, y0, x1, y1 in rois
        ]
        found: dict[tuple[str, int], MarkerDetection] = {}
        for x0, y0, x1, y1 in boxes:
            if x1 - x0 < 8 or y1 - y0 < 8:
                continue
            crop = img[y0:y1, x0:x1]
            for name, det in self._detectors.items():
                corners, ids, _ = det.detectMarkers(crop)
                if ids is None:
                    continue
                for c, i in zip(corners, ids.ravel()):
                    key = (name, int(i))
                    if key not in found:
                        pts = c.reshape(4, 2).astype(np.float64) + (x0, y0)
                        found[key] = MarkerDetection(name, int(i), pts)
        return [found[k] for k in sorted(found)]


def _as_grey(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim != 2:
        raise ValueError(f"image must have shape (H, W) or (H, W, 3), got {img.shape}")
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        else:
            img = np.clip(img, 0, 255).astype(np.uint8)
    return img


def refine_corners(
    image: np.ndarray, detection: MarkerDetection, camera: Camera, *, cells: int = 8
) -> MarkerDetection:
    """Sub-pixel corners of one marker; see :func:`refine_many`."""
    return refine_many(image, [detection], camera, cells=cells)[0]


def _side_edges(img: np.ndarray, c: np.ndarray, cells: int) -> list[np.ndarray] | None:
    """Sub-pixel edge points along the 4 sides of a marker with corners ``c`` (captured px)."""
    h, w = img.shape
    side_px = float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
    half = float(np.clip(0.45 * side_px / cells, 1.0, 4.0))
    n_samp = int(np.clip(side_px * 0.7, 6, 120))
    t = np.linspace(0.15, 0.85, n_samp)
    offs = np.linspace(-half, half, int(np.ceil(2 * half / 0.25)) + 1)
    # Work on a float crop around the marker (never convert the whole frame).
    pad = int(np.ceil(half)) + 3
    x0 = max(int(np.floor(c[:, 0].min())) - pad, 0)
    y0 = max(int(np.floor(c[:, 1].min())) - pad, 0)
    x1 = min(int(np.ceil(c[:, 0].max())) + pad + 1, w)
    y1 = min(int(np.ceil(c[:, 1].max())) + pad + 1, h)
    if x1 - x0 < 4 or y1 - y0 < 4:
        return None
    crop = img[y0:y1, x0:x1].astype(np.float32)
    origin = np.array([x0, y0], dtype=np.float64)
    center = c.mean(axis=0)
    third = max(len(offs) // 3, 1)
    edges = []
    for k in range(4):
        a, b = c[k], c[(k + 1) % 4]
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([d[1], -d[0]])
        if n @ (a - center) < 0:
            n = -n  # outward
        base = a[None, :] + t[:, None] * (b - a)[None, :]
        pts = base[:, None, :] + offs[None, :, None] * n[None, None, :] - origin
        prof = cv2.remap(crop, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
        dark = prof[:, :third].mean(axis=1)
        bright = prof[:, -third:].mean(axis=1)
        contrast = bright - dark
        rows = np.nonzero(contrast > 20)[0]
        if len(rows) < 4:
            return None
        # Area estimator: for a monotone step, the edge lies where the normalized
        # profile's integral says; unlike a threshold crossing of interpolated
        # samples it has no pixel-locking bias (pixel values integrate the step).
        q = np.clip((prof[rows] - dark[rows, None]) / contrast[rows, None], 0.0, 1.0)
        step = offs[1] - offs[0]
        s = offs[-1] - step * (q.sum(axis=1) - 0.5 * (q[:, 0] + q[:, -1]))
        edges.append(base[rows] + s[:, None] * n[None, :])
    return edges


def _line(q: np.ndarray) -> np.ndarray:
    q = q[np.all(np.isfinite(q), axis=1)]
    mu = q.mean(axis=0)
    _, _, vt = np.linalg.svd(q - mu, full_matrices=False)
    nrm = vt[1]
    return np.array([nrm[0], nrm[1], -nrm @ mu])


def refine_many(
    image: np.ndarray, detections: Sequence[MarkerDetection], camera: Camera, *, cells: int = 8
) -> list[MarkerDetection]:
    """Sub-pixel corners from straight-line fits to the black squares' sides.

    For each side, edge points come from intensity profiles across the side over
    its middle 70 %: the profile is normalized between the local black and white
    levels (means of its outer thirds) and the edge put where its integral says (the
    area estimator, free of the pixel-locking bias of a threshold crossing); they
    are undistorted to normalized coordinates (one batched Newton solve for all
    markers) and fitted with a total-least-squares line; adjacent lines meet at
    the corners.

    Parameters
    ----------
    image : ndarray, shape (H, W), uint8
    detections : sequence of MarkerDetection
        With approximate corners (a pixel or so).
    camera : Camera
    cells : int
        Cells across the marker including its border (sets the search width: half
        a border cell).

    Returns
    -------
    list of MarkerDetection
        Refined ``corners_px`` and ``normalized``; a detection whose sides have too
        few edge points, or whose corners would move by more than 3 px, comes back
        with its own corners (and ``normalized`` from the plain undistortion).
    """
    img = _as_grey(image)
    per: list[list[np.ndarray] | None] = [_side_edges(img, d.corners_px, cells)
                                          for d in detections]
    chunks = [e for edges in per if edges is not None for e in edges]
    plain = [d.corners_px for d in detections]
    all_pts = np.vstack(chunks + plain) if chunks or plain else np.zeros((0, 2))
    norm_all = camera.undistort_points(all_pts) if len(all_pts) else all_pts
    out_n: list[np.ndarray | None] = []
    start = 0
    for edges in per:
        if edges is None:
            out_n.append(None)
            continue
        lines = []
        for e in edges:
            lines.append(_line(norm_all[start : start + len(e)]))
            start += len(e)
        corners = np.zeros((4, 2))
        ok = True
        for k in range(4):  # corner k joins side k-1 (corner k-1 to k) and side k
            p = np.cross(lines[k - 1], lines[k])
            if abs(p[2]) < 1e-15:
                ok = False
                break
            corners[k] = p[:2] / p[2]
        out_n.append(corners if ok else None)
    plain_n = norm_all[start:].reshape(-1, 4, 2)
    fine = [n for n in out_n if n is not None]
    fine_px = (camera.distort_normalized(np.vstack(fine)).reshape(-1, 4, 2) if fine
               else np.zeros((0, 4, 2)))
    result = []
    j = 0
    for i, (d, n) in enumerate(zip(detections, out_n)):
        if n is not None:
            px = fine_px[j]
            j += 1
            if np.max(np.linalg.norm(px - d.corners_px, axis=1)) <= 3.0:
                result.append(MarkerDetection(d.dictionary, d.marker_id, px, n))
                continue
        result.append(MarkerDetection(d.dictionary, d.marker_id, d.corners_px, plain_n[i]))
    return result


def _normalized(detection: MarkerDetection, camera: Camera) -> np.ndarray:
    if detection.normalized is not None:
        return detection.normalized
    return camera.undistort_points(detection.corners_px)


def marker_pose(
    detection: MarkerDetection, size_mm: float, camera: Camera
) -> tuple[RigidTransform, float]:
    """The marker's pose in the camera frame (IPPE on the square), and its RMS residual.

    Parameters
    ----------
    detection : MarkerDetection
    size_mm : float
    camera : Camera

    Returns
    -------
    marker2camera : RigidTransform
    rms_px : float
        RMS corner reprojection error, in pixels of the mean focal length.
    """
    n = _normalized(detection, camera)
    obj = marker_corners_local(size_mm)
    ok, rvec, tvec = cv2.solvePnP(obj, n.reshape(-1, 1, 2), np.eye(3), None,
                                  flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        raise ValueError("solvePnP failed on the marker's corners")
    pose = RigidTransform(rotvec_to_matrix(rvec.ravel()), tvec.ravel())
    return pose, _rms_px(pose, obj, n, camera)


def _rms_px(marker2camera: RigidTransform, obj: np.ndarray, n: np.ndarray,
            camera: Camera) -> float:
    p = marker2camera.apply(obj)
    r = p[:, :2] / p[:, 2:3] - n
    return float(np.sqrt(np.mean(np.sum(r**2, axis=1))) * camera.focal_px)


@dataclass(frozen=True)
class PoseEstimate:
    """An object's pose from one frame.

    Attributes
    ----------
    object2cmm : RigidTransform
    rms_px : float
        RMS corner reprojection error, px.
    dof : int
        6, or 3 for a table-constrained solve.
    """

    object2cmm: RigidTransform
    rms_px: float
    dof: int


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def object_pose(
    detection: MarkerDetection,
    spec: MarkerSpec,
    camera: Camera,
    cmm2camera: RigidTransform,
    nominal_object2cmm: RigidTransform,
    *,
    iterations: int = 8,
) -> PoseEstimate:
    """The object's pose in CMM coordinates from its marker.

    Parameters
    ----------
    detection : MarkerDetection
        The object's marker, corners refined or not.
    spec : MarkerSpec
    camera : Camera
    cmm2camera : RigidTransform
        The calibration, ``X_cam = R @ X_cmm + T``.
    nominal_object2cmm : RigidTransform
        The scene file's pose: it fixes z, roll and pitch of an object that rests on
        the table.
    iterations : int
        Gauss-Newton iterations of the table-constrained solve.

    Returns
    -------
    PoseEstimate
    """
    n = _normalized(detection, camera)
    m2c, rms = marker_pose(detection, spec.size_mm, camera)
    object2marker = spec.marker2object.inverse()
    free = cmm2camera.inverse() @ m2c @ object2marker
    if not spec.rests_on_table:
        return PoseEstimate(free, rms, 6)
    r0 = nominal_object2cmm.rotation
    z0 = float(nominal_object2cmm.translation[2])
    # Start from the free solution projected onto the constraint.
    m = free.rotation @ r0.T
    params = np.array([free.translation[0], free.translation[1], np.arctan2(m[1, 0], m[0, 0])])
    # Corners in the object frame, and the camera transform.
    corners_obj = spec.marker2object.apply(marker_corners_local(spec.size_mm))
    r_c, t_c = cmm2camera.rotation, cmm2camera.translation
    f = camera.focal_px

    def residual_jacobian(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        off = corners_obj @ (_rz(p[2]) @ r0).T  # rotated corner offsets, (4, 3)
        x_cam = (off + np.array([p[0], p[1], z0])) @ r_c.T + t_c
        z = x_cam[:, 2:3]
        proj = x_cam[:, :2] / z
        res = ((proj - n) * f).ravel()
        # d x_cam / d(x, y, yaw): columns of R_c times e_x, e_y and (-off_y, off_x, 0)
        d_x = np.broadcast_to(r_c[:, 0], (4, 3))
        d_y = np.broadcast_to(r_c[:, 1], (4, 3))
        d_t = np.column_stack([-off[:, 1], off[:, 0], np.zeros(4)]) @ r_c.T
        jac = np.empty((8, 3))
        for k, dx in enumerate((d_x, d_y, d_t)):
            jac[:, k] = (f * (dx[:, :2] - proj * dx[:, 2:3]) / z).ravel()
        return res, jac

    r, jac = residual_jacobian(params)
    for _ in range(iterations):
        delta, *_ = np.linalg.lstsq(jac, -r, rcond=None)
        params = params + delta
        r, jac = residual_jacobian(params)
        if np.abs(delta[:2]).max() < 1e-7 and abs(delta[2]) < 1e-10:
            break
    pose = RigidTransform(_rz(params[2]) @ r0, np.array([params[0], params[1], z0]))
    rms3 = float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2 @ np.ones(2))))
    return PoseEstimate(pose, rms3, 3)


def pose_deviation(a: RigidTransform, b: RigidTransform) -> tuple[float, float]:
    """Translation distance (mm) and rotation angle (deg) between two poses."""
    d_mm = float(np.linalg.norm(a.translation - b.translation))
    rel = a.rotation @ b.rotation.T
    cos = np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0)
    return d_mm, float(np.degrees(np.arccos(cos)))


def object_deviation(a: RigidTransform, b: RigidTransform,
                     points_mm: np.ndarray) -> tuple[float, float]:
    """How far an object moved between two poses: largest point displacement and angle.

    Parameters
    ----------
    a, b : RigidTransform
        ``object2cmm`` poses.
    points_mm : ndarray, shape (N, 3)
        The object's extreme points in its own frame (its convex hull's vertices: the
        displacement ``|(Ra - Rb) p + (ta - tb)|`` is convex in ``p``, so its maximum
        over the solid is at one of them).

    Returns
    -------
    deviation_mm : float
        The largest distance any point of the object moved, mm (a turn in place
        counts, unlike the distance between the origins).
    deviation_deg : float
        The rotation angle between the poses, deg.
    """
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    d = pts @ (a.rotation - b.rotation).T + (a.translation - b.translation)
    d_mm = float(np.sqrt((d**2).sum(axis=1)).max()) if len(d) else \
        float(np.linalg.norm(a.translation - b.translation))
    return d_mm, pose_deviation(a, b)[1]


class PoseFilter:
    """Hysteresis on one object's pose, so noise does not flicker the world.

    The reported pose changes only when a new estimate moves more than
    ``move_mm`` / ``move_deg`` from it (a real move: reported at once), or when
    ``consistent_frames`` estimates in a row all lie within ``move_mm`` /
    ``move_deg`` of their own mean and that mean differs from the reported pose by
    more than ``settle_mm`` / ``settle_deg`` (a small real change: reported as the
    mean).  Otherwise the last reported pose stands.

    Parameters
    ----------
    move_mm, move_deg : float
        Jump threshold.
    consistent_frames : int
        N for the slow path.
    settle_mm, settle_deg : float
        Smallest change the slow path reports.
    """

    def __init__(self, move_mm: float = 0.5, move_deg: float = 0.3, consistent_frames: int = 5,
                 settle_mm: float = 0.1, settle_deg: float = 0.05) -> None:
        self.move_mm = float(move_mm)
        self.move_deg = float(move_deg)
        self.consistent_frames = int(consistent_frames)
        self.settle_mm = float(settle_mm)
        self.settle_deg = float(settle_deg)
        self.reported: RigidTransform | None = None
        self._recent: list[RigidTransform] = []

    def reset(self) -> None:
        self.reported = None
        self._recent = []

    def update(self, estimate: RigidTransform) -> tuple[RigidTransform, bool]:
        """Feed one estimate; return the reported pose and whether it changed."""
        if self.reported is None:
            self.reported = estimate
            self._recent = []
            return estimate, True
        d_mm, d_deg = pose_deviation(estimate, self.reported)
        if d_mm > self.move_mm or d_deg > self.move_deg:
            self.reported = estimate
            self._recent = []
            return estimate, True
        self._recent.append(estimate)
        self._recent = self._recent[-self.consistent_frames :]
        if len(self._recent) < self.consistent_frames:
            return self.reported, False
        mean = _mean_pose(self._recent)
        spread = [pose_deviation(p, mean) for p in self._recent]
        if max(s[0] for s in spread) > self.move_mm or max(s[1] for s in spread) > self.move_deg:
            return self.reported, False
        m_mm, m_deg = pose_deviation(mean, self.reported)
        if m_mm > self.settle_mm or m_deg > self.settle_deg:
            self.reported = mean
            self._recent = []
            return mean, True
        return self.reported, False


def _mean_pose(poses: Sequence[RigidTransform]) -> RigidTransform:
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_matrix(np.stack([p.rotation for p in poses])).mean().as_matrix()
    return RigidTransform(rot, np.mean([p.translation for p in poses], axis=0))
