"""The per-frame workspace tracker: frames in, world updates out.

::

    tracker = WorkspaceTracker(scene, calibration, reference_image=empty_table)
    world = World.from_scene(scene)
    for frame in frames:
        report = tracker.process(frame)            # FrameReport: objects, unknown
        changes = tracker.apply(report, world)     # set_pose / add_obstacle / remove

``process`` is pure computation on one image (no I/O), fast enough for a live
camera: markers are searched in regions of interest predicted from the last
poses (with a full-frame search every ``full_frame_every`` frames and whenever
a marker is missing), and the unknown-object comparison runs on a downsampled
image; the known-world mask is ray cast per item and only for what moved (a
moving machine costs ~2 ms).  Pass ``machine_pivot_mm`` so the machine's moving
parts are masked, and ``extra_meshes_cmm`` for anything else known (the probe).

The objects' look is learned from the first frame after their poses change
(``TrackerOptions.learn_known``), so an unknown object put on a fixture later is
seen; one already there at that moment is taken for part of the fixture (and its
spot shows as unknown once it is gone, until :meth:`WorkspaceTracker.relearn`).

State kept between frames: each object's :class:`~cmmvision.tracking.markers.PoseFilter`
(hysteresis), the unknown obstacles with the number of frames each has been
clear (an obstacle is added at once, conservative, and removed after
``clear_frames`` frames without its region), and the last poses for the ROIs.
Call :meth:`WorkspaceTracker.reset` between unrelated images (the ``track``
command does).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import trimesh

from cmmvision.camera import Camera
from cmmvision.frames import RigidTransform
from cmmvision.tracking.markers import (
    MarkerDetection,
    MarkerDetector,
    PoseEstimate,
    PoseFilter,
    marker_corners_local,
    object_deviation,
    object_pose,
    refine_many,
)
from cmmvision.tracking.obstacles import (
    ExpectedView,
    KnownSurfaces,
    ObstacleDetector,
    UnknownRegion,
)

if TYPE_CHECKING:  # pragma: no cover
    from cmmvision.calibration.result import Calibration
    from cmmvision.collision.machine import MachineModel
    from cmmvision.collision.scene import Scene
    from cmmvision.collision.world import World


@dataclass(frozen=True)
class TrackerOptions:
    """Tuning of :class:`WorkspaceTracker` (the defaults suit the paper's camera).

    Parameters
    ----------
    factor : int
        Downsampling of the unknown-object comparison.
    roi_margin : float
        ROI margin around a predicted marker, in marker sizes.
    min_roi_px : int
        Smallest ROI side, px.
    full_frame_every : int
        Search the whole frame every this many frames (new markers, lost ones).
    move_mm, move_deg, consistent_frames : float, float, int
        Pose hysteresis (:class:`~cmmvision.tracking.markers.PoseFilter`) of objects
        that rest on the table.
    move_free_mm, move_free_deg : float
        The jump thresholds of free (6-DOF) objects, whose estimates jitter more
        along the viewing ray.
    clear_frames : int
        An unknown obstacle is removed after this many frames without its region.
    unknown_update_mm : float
        A tracked obstacle's volume is replaced when its box moves by more than this.
    known_dilate_blocks : int
        Margin of the known-world mask, in downsampled blocks.
    threshold : float
        Grey-level change threshold of the unknown-object comparison.
    min_pixels : int
        Smallest unknown region, px.
    learn_known : bool
        Learn the known objects' appearance so unknown objects on them are seen
        (otherwise the known objects' whole silhouettes are skipped).
    learn_outline : bool
        Learn their outline band too, so it is compared, not skipped (the
        multi-camera tracker: a skipped band is hidden from that camera, and the
        bands of three cameras leave chunks of hidden space around every fixture).
    hidden_extent_mm : float
        How far an unknown region may continue behind the skipped (known-world)
        blocks it touches (:class:`~cmmvision.tracking.obstacles.ObstacleDetector`).
    gap_mm : float
        Least distance between an unknown volume and the machine or probe
        (:class:`~cmmvision.tracking.obstacles.KnownSurfaces`); keep it above the
        scene's ``stop_mm``.
    max_marker_rms_px : float
        A marker pose whose pattern-edge fit leaves a larger RMS residual is not
        used (the marker is partly hidden or smudged: a hidden corner of its black
        square moved poses by tens of mm at an RMS of 1-2 px, where a clean marker
        fits to about 0.05 px); the object keeps its last reported pose and the
        observation says why.
    reuse_px : float
        A marker whose coarse (aruco) corners are all within this many px of
        those it had when it was last measured keeps that measurement (its
        pattern edges and pose fit, about 3 ms per marker): a standing fixture
        costs only its detection.  Aruco's corners jitter by up to 0.15 px with
        the sensor noise at the paper's geometry; 0.3 px is 0.2 mm on the table,
        below the pose hysteresis (``move_mm``), and a slow creep is caught
        because the comparison is with the last measurement, not the last frame.
        0 measures every frame.
    """

    factor: int = 4
    roi_margin: float = 0.5
    min_roi_px: int = 200
    full_frame_every: int = 15
    move_mm: float = 0.5
    move_deg: float = 0.3
    move_free_mm: float = 1.5
    move_free_deg: float = 0.5
    consistent_frames: int = 5
    clear_frames: int = 3
    unknown_update_mm: float = 2.0
    known_dilate_blocks: int = 1
    threshold: float = 18.0
    min_pixels: int = 200
    learn_known: bool = True
    learn_outline: bool = False
    hidden_extent_mm: float = 150.0
    gap_mm: float = 1.0
    max_marker_rms_px: float = 0.5
    reuse_px: float = 0.3


@dataclass(frozen=True)
class ObjectObservation:
    """What one frame says about one marker-tracked object.

    Attributes
    ----------
    name : str
    detected : bool
        Its marker was found in this frame.
    pose : RigidTransform or None
        The reported (hysteresis-filtered) ``object2cmm``; the last one when not detected.
    estimate : RigidTransform or None
        This frame's unfiltered estimate.
    deviation_mm, deviation_deg : float or None
        Of ``pose`` from the nominal pose: the largest distance any point of the
        object moved (so a turn in place counts), and the rotation angle
        (:func:`~cmmvision.tracking.markers.object_deviation`).
    changed : bool
        ``pose`` differs from the previously reported one (the world needs updating).
    marker_id : int
    rms_px : float or None
        RMS residual of the estimate's fit to the marker's pattern edges, px
        (also when the estimate was rejected for it).
    corners_px : ndarray, shape (4, 2), or None
        The refined marker corners.
    why : str or None
        Why the object was not detected.
    covariance : ndarray, shape (6, 6), or None
        Of this frame's estimate (:class:`~cmmvision.tracking.markers.PoseEstimate`).
    cameras : tuple of str
        The cameras whose views of the marker the estimate used (multi-camera
        tracking; empty for one camera).
    """

    name: str
    detected: bool
    pose: RigidTransform | None
    estimate: RigidTransform | None
    deviation_mm: float | None
    deviation_deg: float | None
    changed: bool
    marker_id: int
    rms_px: float | None = None
    corners_px: np.ndarray | None = None
    why: str | None = None
    covariance: np.ndarray | None = field(default=None, repr=False)
    cameras: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """The ``objects`` entry of docs/formats/track-report.md."""
        if not self.detected or self.pose is None:
            return {"name": self.name, "detected": False, "why": self.why or "not detected"}
        extra: dict[str, Any] = {"cameras": list(self.cameras)} if self.cameras else {}
        return {
            "name": self.name,
            "detected": True,
            "translation_mm": [round(float(v), 3) + 0.0 for v in self.pose.translation],
            "euler_xyz_deg": [round(float(v), 4) + 0.0 for v in self.pose.euler_xyz_deg],
            "deviation_mm": round(float(self.deviation_mm or 0.0), 3),
            "deviation_deg": round(float(self.deviation_deg or 0.0), 4),
        } | extra


@dataclass(frozen=True)
class TrackedUnknown:
    """An unknown obstacle the tracker holds: a stable name and its current region."""

    name: str
    region: UnknownRegion
    changed: bool
    age_frames: int = 1


@dataclass(frozen=True)
class FrameReport:
    """Everything one frame says about the workspace.

    Attributes
    ----------
    frame_index : int
    objects : tuple of ObjectObservation
        One per marker-tracked object of the scene, in scene order.
    unknown : tuple of TrackedUnknown
        The unknown obstacles held after this frame (including ones not seen for
        fewer than ``clear_frames`` frames).
    seen_unknown : tuple of UnknownRegion
        The regions found in this very frame.
    removed : tuple of str
        Unknown obstacles that cleared in this frame.
    unknown_checked : bool
        False when the tracker has no reference image.
    timings_ms : dict
        ``markers``, ``unknown``, ``total``.
    """

    frame_index: int
    objects: tuple[ObjectObservation, ...]
    unknown: tuple[TrackedUnknown, ...]
    seen_unknown: tuple[UnknownRegion, ...]
    removed: tuple[str, ...] = ()
    unknown_checked: bool = True
    timings_ms: dict[str, float] = field(default_factory=dict)

    def to_json(self, image: str | None = None) -> dict[str, Any]:
        """One line of the ``track`` report (docs/formats/track-report.md)."""
        out: dict[str, Any] = {}
        if image is not None:
            out["image"] = image
        out["objects"] = [o.to_json() for o in self.objects]
        out["unknown"] = [r.to_json() for r in self.seen_unknown]
        return out


@dataclass(frozen=True)
class _Tracked:
    name: str
    mesh: trimesh.Trimesh
    nominal: RigidTransform
    marker: Any  # scene Marker or tracking MarkerSpec: dictionary, id, size_mm, marker2object, ...
    extreme_mm: np.ndarray  # the mesh's convex-hull vertices (object frame)


def extreme_points(mesh: trimesh.Trimesh) -> np.ndarray:
    """The vertices of a mesh's convex hull, shape (N, 3) (all vertices if qhull fails)."""
    try:
        return np.asarray(mesh.convex_hull.vertices, dtype=np.float64)
    except Exception:  # degenerate (flat) meshes
        return np.asarray(mesh.vertices, dtype=np.float64)


def _check_markers(scene: Any) -> None:
    """Every marker id must exist in its dictionary and belong to one object only."""
    from cmmvision.exceptions import InputError
    from cmmvision.tracking.markers import aruco_dictionary

    seen: dict[tuple[str, int], str] = {}
    for i, o in enumerate(scene.objects):
        m = o.marker
        if m is None:
            continue
        where = f"object[{i}].marker.id"
        n = int(aruco_dictionary(m.dictionary).bytesList.shape[0])
        if not 0 <= int(m.id) < n:
            raise InputError(f"marker id {m.id} is not in {m.dictionary}", file=scene.path,
                             where=where, expected=f"an id from 0 to {n - 1}")
        key = (m.dictionary, int(m.id))
        if key in seen:
            raise InputError(f"marker {m.id} ({m.dictionary}) is also on {seen[key]!r}",
                             file=scene.path, where=where, expected="one object per marker")
        seen[key] = o.name


def bbox_iou(a: UnknownRegion, b: UnknownRegion) -> float:
    """Overlap of two regions' image boxes (intersection over union)."""
    return _iou(a.bbox_px, b.bbox_px)


def aabb_xy_iou(a: UnknownRegion, b: UnknownRegion) -> float:
    """Overlap of two regions' table footprints (their boxes in x, y)."""
    lo = np.maximum(a.aabb_mm[0, :2], b.aabb_mm[0, :2])
    hi = np.minimum(a.aabb_mm[1, :2], b.aabb_mm[1, :2])
    inter = float(np.prod(np.clip(hi - lo, 0, None)))
    area = (float(np.prod(a.aabb_mm[1, :2] - a.aabb_mm[0, :2]))
            + float(np.prod(b.aabb_mm[1, :2] - b.aabb_mm[0, :2])) - inter)
    return inter / area if area > 0 else 0.0


class UnknownBook:
    """The lifecycle of unknown obstacles: stable names, add at once, remove when clear.

    A region seen in a frame is matched to a held obstacle by ``overlap`` (> 0.2);
    a held obstacle's volume is replaced when its box moves by more than
    ``update_mm``, or when the machine parts that shaped it moved (its gap around
    the probe must follow the probe: ``UnknownRegion.moving_stamp``); an obstacle
    not seen for ``clear_frames`` frames is removed.

    Parameters
    ----------
    clear_frames : int
    update_mm : float
    overlap : callable (UnknownRegion, UnknownRegion) -> float
    prefix : str
        Names are ``prefix-1``, ``prefix-2``, ...
    """

    def __init__(self, clear_frames: int, update_mm: float,
                 overlap: Any = bbox_iou, prefix: str = "unknown") -> None:
        self.clear_frames = int(clear_frames)
        self.update_mm = float(update_mm)
        self.overlap = overlap
        self.prefix = prefix
        self._held: dict[str, tuple[TrackedUnknown, int]] = {}
        self._next = 1

    @property
    def held(self) -> tuple[TrackedUnknown, ...]:
        return tuple(u for u, _ in self._held.values())

    def update(self, seen: Sequence[UnknownRegion]) -> list[str]:
        """Feed one frame's regions; returns the names removed in this frame."""
        matched: set[str] = set()
        new: dict[str, tuple[TrackedUnknown, int]] = {}
        for region in seen:
            best, best_iou = None, 0.0
            for name, (held, _) in self._held.items():
                if name in matched:
                    continue
                iou = self.overlap(region, held.region)
                if iou > best_iou:
                    best, best_iou = name, iou
            if best is not None and best_iou > 0.2:
                held = self._held[best][0]
                moved = float(np.abs(region.aabb_mm - held.region.aabb_mm).max())
                if moved > self.update_mm or region.moving_stamp != held.region.moving_stamp:
                    item = TrackedUnknown(best, region, True, held.age_frames + 1)
                else:
                    item = TrackedUnknown(best, held.region, False, held.age_frames + 1)
                matched.add(best)
                new[best] = (item, 0)
            else:
                name = f"{self.prefix}-{self._next}"
                self._next += 1
                new[name] = (TrackedUnknown(name, region, True), 0)
                matched.add(name)
        removed = []
        for name, (held, clear) in self._held.items():
            if name in matched:
                continue
            if clear + 1 >= self.clear_frames:
                removed.append(name)
            else:
                new[name] = (replace(held, changed=False), clear + 1)
        self._held = new
        return removed


def _part_mesh(part: Any) -> trimesh.Trimesh:
    """A machine part's mesh centred at the origin (a box, or a vertical cylinder)."""
    if part.kind == "box":
        return trimesh.creation.box(np.asarray(part.size_mm, dtype=np.float64))
    return trimesh.creation.cylinder(radius=float(part.size_mm[0]),
                                     height=float(part.size_mm[2]), sections=32)


def machine_meshes(machine: MachineModel, pivot_mm: Any) -> list[trimesh.Trimesh]:
    """The machine's parts as meshes in CMM coordinates for a pivot position.

    Parameters
    ----------
    machine : cmmvision.collision.machine.MachineModel
    pivot_mm : array_like, shape (3,)
    """
    out = []
    for part in machine.parts:
        m = _part_mesh(part)
        m.apply_translation(part.center_at(np.asarray(pivot_mm, dtype=np.float64)))
        out.append(m)
    return out


class WorkspaceTracker:
    """Markers and unknown obstacles, frame by frame.

    Parameters
    ----------
    scene : cmmvision.collision.scene.Scene
        Objects (mesh, nominal pose, optional marker), ``tracking`` bounds, machine.
    calibration : Calibration or (Camera, RigidTransform)
        The camera and ``cmm2camera``; anything with ``.camera`` and ``.cmm2camera``.
    reference_image : ndarray, shape (H, W), optional
        The empty table from the same camera; without it no unknown objects are sought.
    options : TrackerOptions, optional
    """

    def __init__(self, scene: Scene, calibration: Calibration | tuple[Camera, RigidTransform],
                 reference_image: np.ndarray | None = None, *,
                 options: TrackerOptions | None = None) -> None:
        if isinstance(calibration, tuple):
            camera, cmm2camera = calibration
        else:
            camera, cmm2camera = calibration.camera, calibration.cmm2camera
        if not isinstance(camera, Camera) or not isinstance(cmm2camera, RigidTransform):
            raise TypeError("calibration must be a Calibration or a (Camera, RigidTransform)")
        self.camera: Camera = camera
        self.cmm2camera: RigidTransform = cmm2camera
        #: The calibration's 6 x 6 covariance (None: not known), for the margins.
        self.covariance: np.ndarray | None = getattr(calibration, "covariance", None)
        self.scene = scene
        self.options = options or TrackerOptions()
        self.max_height_mm = float(getattr(getattr(scene, "tracking", None), "max_height_mm",
                                           300.0))
        self.max_deviation_mm = float(getattr(getattr(scene, "tracking", None),
                                              "max_deviation_mm", 2.0))
        self.table_z_mm = float(getattr(scene, "table_z_mm", 0.0))
        self._objects = [o for o in scene.objects]
        self._tracked = [_Tracked(o.name, o.mesh, o.pose, o.marker, extreme_points(o.mesh))
                         for o in scene.objects if o.marker is not None]
        _check_markers(scene)
        self._detector = MarkerDetector(t.marker.dictionary for t in self._tracked)
        self._obstacles: ObstacleDetector | None = None
        self._view: ExpectedView | None = None
        self._reference: np.ndarray | None = None
        if reference_image is not None:
            self.set_reference(reference_image)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget all state (poses, hysteresis, unknown obstacles)."""
        o = self.options
        self._filters = {
            t.name: PoseFilter(o.move_mm, o.move_deg, o.consistent_frames)
            if t.marker.rests_on_table else
            PoseFilter(o.move_free_mm, o.move_free_deg, o.consistent_frames, settle_mm=0.3,
                       settle_deg=0.1)
            for t in self._tracked}
        self._frame = 0
        self._unknown = UnknownBook(o.clear_frames, o.unknown_update_mm, bbox_iou)
        self._part_meshes: dict[str, trimesh.Trimesh] = {}
        self._learned_key: tuple[Any, ...] | None = None
        if self._obstacles is not None:
            self._obstacles.forget()
        self._all_found_last = False
        # per marker: its coarse corners when last measured, that refined detection,
        # and the pose estimate made from it
        self._measured: dict[tuple[str, int], tuple[np.ndarray, MarkerDetection,
                                                    PoseEstimate]] = {}

    def set_calibration(self, calibration: Calibration | tuple[Camera, RigidTransform]
                        ) -> None:
        """A new calibration of the camera (a re-calibration): the state is forgotten
        (:meth:`reset`) and the reference image, if any, is used again with it."""
        if isinstance(calibration, tuple):
            camera, cmm2camera = calibration
        else:
            camera, cmm2camera = calibration.camera, calibration.cmm2camera
        if not isinstance(camera, Camera) or not isinstance(cmm2camera, RigidTransform):
            raise TypeError("calibration must be a Calibration or a (Camera, RigidTransform)")
        self.camera, self.cmm2camera = camera, cmm2camera
        self.covariance = getattr(calibration, "covariance", None)
        self._obstacles = None
        self._view = None
        if self._reference is not None:
            self.set_reference(self._reference)
        self.reset()

    def set_reference(self, reference_image: np.ndarray) -> None:
        """Use a new empty-table reference image."""
        self._reference = reference_image
        o = self.options
        self._obstacles = ObstacleDetector(
            self.camera, self.cmm2camera, reference_image, factor=o.factor,
            threshold=o.threshold, min_pixels=o.min_pixels, max_height_mm=self.max_height_mm,
            table_z_mm=self.table_z_mm, hidden_extent_mm=o.hidden_extent_mm,
            band_blocks=2 * o.known_dilate_blocks + 1)
        if self._view is None:
            self._view = ExpectedView(self.camera, self.cmm2camera, o.factor)
        self._learned_key = None

    def relearn(self) -> None:
        """Learn the known objects' look again from the next frame.

        For when something lay on a fixture while its look was learned, and its
        spot now shows as unknown (the safe way to be wrong) after it went away.
        """
        self._learned_key = None

    @property
    def tracked_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self._tracked)

    def current_pose(self, name: str) -> RigidTransform:
        """The reported pose of an object (its nominal pose until tracked)."""
        f = self._filters.get(name)
        if f is not None and f.reported is not None:
            return f.reported
        for o in self._objects:
            if o.name == name:
                return o.pose
        raise KeyError(name)

    # ------------------------------------------------------------ per frame
    def use_filters(self, filters: dict[str, PoseFilter]) -> None:
        """Report (and mask with) the poses of shared filters, the multi-camera tracker's
        (:class:`~cmmvision.tracking.multiview.MultiCameraTracker`); until :meth:`reset`."""
        self._filters = filters

    def _rois(self, names: Any = None) -> list[tuple[int, int, int, int]] | None:
        """Regions to search for the markers (of the objects ``names``, default all),
        predicted from their poses; None: search the whole frame."""
        o = self.options
        if not self._all_found_last or self._frame % o.full_frame_every == 0:
            return None
        rois = []
        for t in self._tracked:
            if names is not None and t.name not in names:
                continue
            pose = self.current_pose(t.name)
            pts = (self.cmm2camera @ pose @ t.marker.marker2object).apply(
                marker_corners_local(t.marker.size_mm))
            if np.any(pts[:, 2] <= 0):
                return None
            px = self.camera.project(pts)
            lo, hi = px.min(axis=0), px.max(axis=0)
            # cv2.aruco misses markers in tight crops: keep every crop >= min_roi_px square
            half = np.maximum((0.5 + o.roi_margin) * (hi - lo) + 8.0, 0.5 * o.min_roi_px)
            c = 0.5 * (lo + hi)
            rois.append((int(c[0] - half[0]), int(c[1] - half[1]),
                         int(c[0] + half[0]) + 1, int(c[1] + half[1]) + 1))
        return _merge_boxes(rois)

    def process(self, frame: np.ndarray, *, machine_pivot_mm: Any = None,
                extra_meshes_cmm: Sequence[trimesh.Trimesh] = ()) -> FrameReport:
        """Track one frame.

        Parameters
        ----------
        frame : ndarray, shape (H, W) or (H, W, 3), uint8 or uint16
        machine_pivot_mm : array_like, shape (3,), optional
            Where the machine is (masks its moving parts out of the unknown search).
        extra_meshes_cmm : sequence of trimesh.Trimesh
            More known geometry to mask (the probe, say), in CMM coordinates.

        Returns
        -------
        FrameReport
        """
        img = np.asarray(frame)
        if img.shape[:2] != (self.camera.height, self.camera.width):
            raise ValueError(f"frame is {img.shape[1]}x{img.shape[0]}, the camera "
                             f"{self.camera.width}x{self.camera.height}")
        t0 = time.perf_counter()
        rois = self._rois()
        detections = self._detector.detect(img, rois)
        if rois is not None and len(detections) < len(self._tracked):
            detections = self._detector.detect(img)
        tracked = {(t.marker.dictionary, int(t.marker.id)): t for t in self._tracked}
        fresh = []
        for d in detections:
            key = (d.dictionary, d.marker_id)
            last = self._measured.get(key)
            if key not in tracked or (
                    last is not None and self.options.reuse_px > 0
                    and np.max(np.abs(d.corners_px - last[0])) <= self.options.reuse_px):
                continue  # not ours, or standing still since it was measured
            fresh.append(d)
        for coarse, d in zip(fresh, refine_many(img, fresh, self.camera), strict=True):
            key = (d.dictionary, d.marker_id)
            t = tracked[key]
            est = object_pose(d, t.marker, self.camera, self.cmm2camera, t.nominal)
            self._measured[key] = (np.array(coarse.corners_px, copy=True), d, est)
        seen_now = {(d.dictionary, d.marker_id) for d in detections}
        observations = []
        found_all = True
        for key, t in tracked.items():
            last = self._measured.get(key) if key in seen_now else None
            observations.append(self._observe(t, None if last is None else last[1:]))
            found_all &= observations[-1].detected
        self._all_found_last = found_all
        t1 = time.perf_counter()
        seen: list[UnknownRegion] = []
        removed: list[str] = []
        checked = self._obstacles is not None
        if self._obstacles is not None:
            mask, occluded, surfaces = self._known_mask(img, machine_pivot_mm,
                                                        extra_meshes_cmm)
            seen = self._obstacles.detect(img, mask, surfaces, occluded=occluded)
            removed = self._unknown.update(seen)
        t2 = time.perf_counter()
        self._frame += 1
        held = self._unknown.held
        return FrameReport(
            frame_index=self._frame - 1, objects=tuple(observations), unknown=held,
            seen_unknown=tuple(seen), removed=tuple(removed), unknown_checked=checked,
            timings_ms={"markers": 1e3 * (t1 - t0), "unknown": 1e3 * (t2 - t1),
                        "total": 1e3 * (t2 - t0)})

    def _observe(self, t: _Tracked, measured: tuple[MarkerDetection, PoseEstimate] | None
                 ) -> ObjectObservation:
        """This frame's observation of ``t`` from its marker's refined detection and
        pose estimate (None: the marker is not in the frame)."""
        flt = self._filters[t.name]
        mid = int(t.marker.id)
        if measured is None or not measured[1].rms_px <= self.options.max_marker_rms_px:
            # not seen, or not usable (also a NaN residual): the last pose stays
            pose = flt.reported
            dev = object_deviation(pose, t.nominal, t.extreme_mm) if pose is not None \
                else (None, None)
            if measured is None:
                return ObjectObservation(t.name, False, pose, None, dev[0], dev[1], False, mid,
                                         why=f"marker {mid} not visible")
            det, est = measured
            return ObjectObservation(
                t.name, False, pose, est.object2cmm, dev[0], dev[1], False, mid, est.rms_px,
                det.corners_px, why=f"marker {mid} fits its pattern to {est.rms_px:.2f} px RMS "
                f"(> {self.options.max_marker_rms_px:g}): partly hidden?")
        det, est = measured
        pose, changed = flt.update(est.object2cmm)
        d_mm, d_deg = object_deviation(pose, t.nominal, t.extreme_mm)
        return ObjectObservation(t.name, True, pose, est.object2cmm, d_mm, d_deg, changed, mid,
                                 est.rms_px, det.corners_px, covariance=est.covariance)

    def _known_mask(self, img: np.ndarray, pivot: Any, extra: Sequence[trimesh.Trimesh]
                    ) -> tuple[np.ndarray, np.ndarray, KnownSurfaces]:
        """The blocks the unknown search must skip, the part of them that hides
        what is behind (all but the outline bands around learned interiors), and
        the known surfaces that cut the unknown volumes; learns the known objects'
        look.

        Machine parts and extra meshes are always skipped (and an unknown volume
        starts behind them); known objects are skipped only along their outline
        (a pose error band), and an unknown volume ends at their surfaces.  Inside
        the band they are compared with their own appearance, learned from the
        first frame after their poses last changed, so an unknown object put on a
        fixture is found.
        """
        assert self._view is not None and self._obstacles is not None
        view, det = self._view, self._obstacles
        d = self.options.known_dilate_blocks
        obj_items: list[tuple[Any, trimesh.Trimesh, RigidTransform]] = [
            (("object", o.name), o.mesh, self.current_pose(o.name)) for o in self._objects]
        other: list[tuple[Any, trimesh.Trimesh, RigidTransform]] = []
        machine = getattr(self.scene, "machine", None)
        if machine is not None and pivot is not None:
            p = np.asarray(pivot, dtype=np.float64)
            for part in machine.parts:
                other.append((("machine", part.name), self._part_mesh(part),
                              RigidTransform(np.eye(3), part.center_at(p))))
        ident = RigidTransform.identity()
        other += [(("extra", i), m, ident) for i, m in enumerate(extra)]
        view.retain([k for k, _, _ in obj_items + other])
        objects = view.mask_items(obj_items, dilate_blocks=0)
        moving = view.mask_items(other, dilate_blocks=d)
        key = tuple((k, pose.as_matrix().tobytes()) for k, _, pose in obj_items)
        if key != self._learned_key:
            k3 = np.ones((2 * d + 1, 2 * d + 1), np.uint8)
            inner = cv2.dilate if self.options.learn_outline else cv2.erode
            interior = inner(objects.astype(np.uint8), k3).astype(bool) & ~moving
            if self.options.learn_known:
                det.learn(img, interior)
            self._learned_key = key
        band = cv2.dilate(objects.astype(np.uint8),
                          np.ones((2 * d + 1, 2 * d + 1), np.uint8)).astype(bool)
        surfaces = KnownSurfaces(view, tuple(obj_items), tuple(other), self.options.gap_mm)
        skipped = band & ~det.learned
        k = 2 * (2 * d + 1) + 1
        near_learned = cv2.dilate(det.learned.astype(np.uint8),
                                  np.ones((k, k), np.uint8)).astype(bool)
        return moving | skipped, moving | (skipped & ~near_learned), surfaces

    def _part_mesh(self, part: Any) -> trimesh.Trimesh:
        mesh = self._part_meshes.get(part.name)
        if mesh is None:
            mesh = _part_mesh(part)
            self._part_meshes[part.name] = mesh
        return mesh

    # ---------------------------------------------------------------- world
    def apply(self, report: FrameReport, world: World) -> int:
        """Bring a collision World up to date with a report (see :func:`apply_report`)."""
        return apply_report(report, world)


def apply_report(report: FrameReport, world: World) -> int:
    """Bring a collision World up to date with a report; returns the number of changes.

    Tracked objects that moved get ``world.set_pose``; new or grown unknown
    obstacles ``world.add_obstacle`` (their closed mesh, or the convex hull of a
    point-cloud region's points); cleared
    ones ``world.remove``.  Used for camera and point-cloud reports alike.
    """
    changes = 0
    for obs in report.objects:
        if obs.changed and obs.pose is not None and obs.name in world:
            world.set_pose(obs.name, obs.pose)
            changes += 1
    for u in report.unknown:
        if u.changed or u.name not in world:
            if u.region.faces is None:
                world.add_obstacle(u.name, points=u.region.hull_vertices_mm)
            else:
                world.add_obstacle(u.name, mesh=u.region.mesh())
            changes += 1
    for name in report.removed:
        if name in world:
            world.remove(name)
            changes += 1
    return changes


def _merge_boxes(boxes: list[tuple[int, int, int, int]]) -> list[tuple[int, int, int, int]]:
    """Merge overlapping boxes (x0, y0, x1, y1) until none overlap."""
    out = list(boxes)
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i], out[j]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    out[i] = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return out


def _iou(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> float:
    ix = max(0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0
