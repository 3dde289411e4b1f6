"""The workspace tracker with several cameras: one pose per marker, one visual hull.

::

    tracker = MultiCameraTracker(scene, {"front": cal_front, "side": cal_side},
                                 references={"front": empty_front, "side": empty_side})
    report = tracker.process({"front": img_front, "side": img_side},
                             machine_pivot_mm=pivot, extra_meshes_cmm=probe)
    tracker.apply(report, world)

Per frame and camera (two threads: OpenCV, numpy and open3d release the GIL),
each camera's :class:`~cmmvision.tracking.tracker.WorkspaceTracker` finds and
measures the markers it sees (regions of interest from the joint poses, a
measurement reused while its corners stand still).  Every marker seen by one or
more cameras then gets one pose from all their edge points jointly
(:func:`~cmmvision.tracking.joint.joint_object_pose`, with its covariance); a
camera whose fit to the marker leaves more than ``max_marker_rms_px`` (a marker
partly hidden from it) is left out of that marker's fit.  The poses pass one
hysteresis filter per object, shared by the cameras' trackers, which mask the
known world at those poses.

Unknown obstacles: each camera's tracker gives its change mask against its
reference (and the known objects' learned look), the blocks its known world
covers and the depth of the known surfaces; :class:`~cmmvision.tracking.carving.
VisualHullCarver` keeps what no camera can rule out (the intersection of the
per-camera visual hulls, cut at the table and the known surfaces, hidden pixels
decided by the other cameras, unseen space occupied) and returns closed meshes,
which become the :class:`~cmmvision.tracking.obstacles.UnknownRegion` of the
report, their ``aabb_mm`` boxes in the JSON as before, the carved mesh in the
collision world.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import trimesh

from cmmvision.camera import Camera
from cmmvision.frames import RigidTransform
from cmmvision.tracking.carving import CameraEvidence, VisualHullCarver, evidence_stamp
from cmmvision.tracking.joint import MarkerView, joint_object_pose
from cmmvision.tracking.markers import (
    MarkerDetection,
    PoseEstimate,
    PoseFilter,
    object_deviation,
    object_pose,
    refine_many,
)
from cmmvision.tracking.obstacles import UnknownRegion
from cmmvision.tracking.tracker import (
    FrameReport,
    ObjectObservation,
    TrackerOptions,
    UnknownBook,
    WorkspaceTracker,
    aabb_xy_iou,
    apply_report,
    machine_meshes,
)

if TYPE_CHECKING:  # pragma: no cover
    from cmmvision.collision.scene import Scene
    from cmmvision.collision.world import World


@dataclass(frozen=True)
class CarveOptions:
    """Tuning of the multi-camera unknown-obstacle carving.

    Parameters
    ----------
    factor : int
        Block size of the cameras' change masks, px (finer than the one-camera
        tracker's 4: the blocks bound how tight the hull is).
    levels_mm : tuple of float
        Voxel sizes, coarsest first, halving (:class:`~cmmvision.tracking.carving.
        VisualHullCarver`); the finest bounds the hull's excess (1.09-1.23x the exact
        visual hull at 1 mm, docs/benchmarks.md; a 2 mm finest level costs about a
        quarter of the time for a little more: 1.22x on one box).
    domain_mm : array_like, shape (2, 3), optional
        The working volume's corners; default: the box around the table area that
        every camera sees (searched within ``reach_mm`` of where the first camera's
        optical axis meets the table), from the table up to ``[tracking]
        max_height_mm``.  Nothing outside it is monitored.
    reach_mm : float
        See ``domain_mm``.
    dilate_blocks : int
        The change masks are grown by this many blocks (0: the change mask's own
        hysteresis finds the partly covered blocks along an outline, and each voxel's
        footprint is grown by half a pixel).
    threads : int
        Cameras processed in parallel (1: one after the other).
    """

    factor: int = 2
    levels_mm: tuple[float, ...] = (32.0, 16.0, 8.0, 4.0, 2.0, 1.0)
    domain_mm: Any = None
    reach_mm: float = 1500.0
    dilate_blocks: int = 0
    threads: int = 2


def _calibration_pair(cal: Any) -> tuple[Camera, RigidTransform]:
    if isinstance(cal, tuple):
        camera, cmm2camera = cal
    else:
        camera, cmm2camera = cal.camera, cal.cmm2camera
    if not isinstance(camera, Camera) or not isinstance(cmm2camera, RigidTransform):
        raise TypeError("each camera must be a Calibration or a (Camera, RigidTransform)")
    return camera, cmm2camera


class MultiCameraTracker:
    """Markers and unknown obstacles, frame by frame, from several cameras.

    Parameters
    ----------
    scene : Scene
    cameras : mapping of name to Calibration or (Camera, RigidTransform)
        One or more cameras (anything with ``.camera`` and ``.cmm2camera``).
    references : mapping of name to ndarray, optional
        Empty-table images; unknown obstacles are sought only when every camera
        has one (a camera without one could rule nothing out).
    options : TrackerOptions, optional
        Marker and lifecycle tuning, as for one camera (``factor`` is replaced by
        ``carve.factor``).
    carve : CarveOptions, optional
    """

    def __init__(self, scene: Scene, cameras: Mapping[str, Any],
                 references: Mapping[str, np.ndarray] | None = None, *,
                 options: TrackerOptions | None = None,
                 carve: CarveOptions | None = None) -> None:
        if not cameras:
            raise ValueError("MultiCameraTracker needs at least one camera")
        self.scene = scene
        self.carve_options = carve or CarveOptions()
        self.options = replace(options or TrackerOptions(), factor=self.carve_options.factor,
                               learn_outline=True)
        refs = dict(references or {})
        unknown_names = set(refs) - set(cameras)
        if unknown_names:
            raise ValueError(f"references for unknown cameras: {sorted(unknown_names)}")
        self.names = tuple(cameras)
        self._views: dict[str, WorkspaceTracker] = {}
        for name, cal in cameras.items():
            pair = _calibration_pair(cal)
            self._views[name] = WorkspaceTracker(scene, pair, refs.get(name),
                                                 options=self.options)
        first = self._views[self.names[0]]
        self.max_height_mm = first.max_height_mm
        self.max_deviation_mm = first.max_deviation_mm
        self.table_z_mm = first.table_z_mm
        self._tracked = first._tracked
        self.unknown_checked = all(v._obstacles is not None for v in self._views.values())
        self._carver: VisualHullCarver | None = None
        if self.unknown_checked:
            lo, hi = self._domain()
            self._carver = VisualHullCarver(lo, hi, levels_mm=self.carve_options.levels_mm,
                                            gap_mm=self.options.gap_mm)
        self._solids_key: Any = None
        self._solids: list[trimesh.Trimesh] = []
        self._pool = ThreadPoolExecutor(max_workers=max(1, self.carve_options.threads))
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
        for v in self._views.values():
            v.reset()
            v.use_filters(self._filters)
        self._unknown = UnknownBook(o.clear_frames, o.unknown_update_mm, aabb_xy_iou)
        self._frame = 0
        self._seen_by: dict[str, set[str]] = {n: set() for n in self.names}
        self._joint: dict[str, tuple[Any, PoseEstimate]] = {}

    def close(self) -> None:
        """Stop the worker threads."""
        self._pool.shutdown(wait=False)

    @property
    def tracked_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self._tracked)

    def current_pose(self, name: str) -> RigidTransform:
        """The reported pose of an object (its nominal pose until tracked)."""
        return self._views[self.names[0]].current_pose(name)

    def _domain(self) -> tuple[np.ndarray, np.ndarray]:
        """The working volume: over the table area every camera sees (its box), from the
        table to ``max_height_mm``; or ``CarveOptions.domain_mm``."""
        c = self.carve_options
        z0, z1 = self.table_z_mm, self.table_z_mm + self.max_height_mm
        if c.domain_mm is not None:
            d = np.asarray(c.domain_mm, dtype=np.float64).reshape(2, 3)
            return d[0], d[1]
        common: np.ndarray | None = None
        grid_xy: np.ndarray | None = None
        for v in self._views.values():
            cam, c2w = v.camera, v.cmm2camera.inverse()
            axis = c2w.rotation[:, 2]
            eye = c2w.translation
            centre = eye[:2] + axis[:2] * ((z0 - eye[2]) / axis[2]) if axis[2] < 0 else eye[:2]
            if grid_xy is None:
                r = c.reach_mm
                g = np.mgrid[-r:r:10.0, -r:r:10.0].reshape(2, -1).T + centre
                grid_xy = g
            pts = np.column_stack([grid_xy, np.full(len(grid_xy), z0)])
            pc = v.cmm2camera.apply(pts)
            ok = pc[:, 2] > 1.0
            px = np.full((len(pts), 2), -1.0)
            px[ok] = cam.project(pc[ok])
            seen = ok & (px[:, 0] >= 0) & (px[:, 1] >= 0) & (px[:, 0] <= cam.width - 1) \
                & (px[:, 1] <= cam.height - 1)
            common = seen if common is None else common & seen
        assert common is not None and grid_xy is not None
        if not common.any():
            raise ValueError("the cameras see no part of the table together; give "
                             "CarveOptions.domain_mm")
        xy = grid_xy[common]
        return (np.array([*(xy.min(axis=0) - 10.0), z0]), np.array([*(xy.max(axis=0) + 10.0), z1]))

    # ------------------------------------------------------------ per frame
    def process(self, frames: Mapping[str, np.ndarray], *, machine_pivot_mm: Any = None,
                extra_meshes_cmm: Sequence[trimesh.Trimesh] = ()) -> FrameReport:
        """Track one frame from every camera.

        Parameters
        ----------
        frames : mapping of camera name to ndarray, shape (H, W), uint8
            One image per camera, taken together.  A camera without an image this
            frame rules nothing out (its view counts as hidden).
        machine_pivot_mm : array_like, shape (3,), optional
        extra_meshes_cmm : sequence of trimesh.Trimesh
            More known geometry (the probe), CMM coordinates.

        Returns
        -------
        FrameReport
            Its observations carry the cameras that measured each marker and the
            joint covariance.
        """
        unknown_names = set(frames) - set(self.names)
        if unknown_names:
            raise ValueError(f"frames from unknown cameras: {sorted(unknown_names)}")
        imgs = {}
        for name, img in frames.items():
            a = np.asarray(img)
            cam = self._views[name].camera
            if a.shape[:2] != (cam.height, cam.width):
                raise ValueError(f"camera {name!r}: frame is {a.shape[1]}x{a.shape[0]}, the "
                                 f"camera {cam.width}x{cam.height}")
            imgs[name] = a
        t0 = time.perf_counter()
        measured = dict(zip(imgs, self._pool.map(self._markers, imgs, imgs.values()),
                            strict=True))
        observations = [self._observe(t, measured) for t in self._tracked]
        t1 = time.perf_counter()
        seen: list[UnknownRegion] = []
        removed: list[str] = []
        if self._carver is not None:
            moving = self._moving(machine_pivot_mm, extra_meshes_cmm)
            evidence = list(self._pool.map(
                lambda n: self._evidence(n, imgs[n], machine_pivot_mm, extra_meshes_cmm),
                imgs))
            volumes = self._carver.carve(evidence, known_solids=self._known_solids(),
                                         moving=moving)
            stamp = evidence_stamp(moving)
            seen = [UnknownRegion(v.vertices_mm, v.aabb_mm, v.pixels, v.bbox_px,
                                  faces=v.faces, moving_stamp=stamp if v.near_moving else "")
                    for v in volumes]
            removed = self._unknown.update(seen)
        t2 = time.perf_counter()
        self._frame += 1
        for v in self._views.values():
            v._frame = self._frame
        return FrameReport(
            frame_index=self._frame - 1, objects=tuple(observations),
            unknown=self._unknown.held, seen_unknown=tuple(seen), removed=tuple(removed),
            unknown_checked=self._carver is not None,
            timings_ms={"markers": 1e3 * (t1 - t0), "unknown": 1e3 * (t2 - t1),
                        "total": 1e3 * (t2 - t0)})

    def _markers(self, name: str, img: np.ndarray
                 ) -> dict[tuple[str, int], tuple[MarkerDetection, PoseEstimate]]:
        """One camera's refined detections and single-camera estimates of its markers."""
        v = self._views[name]
        o = self.options
        expected = self._seen_by[name]
        rois = v._rois(expected) if expected else None
        if rois is not None and not rois:
            rois = None
        dets = v._detector.detect(img, rois)
        keys = {(d.dictionary, d.marker_id) for d in dets}
        tracked = {(t.marker.dictionary, int(t.marker.id)): t for t in self._tracked}
        names_now = {tracked[k].name for k in keys if k in tracked}
        if rois is not None and not expected <= names_now:
            dets = v._detector.detect(img)
            keys = {(d.dictionary, d.marker_id) for d in dets}
            names_now = {tracked[k].name for k in keys if k in tracked}
        if rois is None:
            self._seen_by[name] = names_now
        v._all_found_last = True  # its ROIs cover what it saw at the last full search
        fresh = []
        for d in dets:
            key = (d.dictionary, d.marker_id)
            last = v._measured.get(key)
            if key not in tracked or (last is not None and o.reuse_px > 0 and np.max(
                    np.abs(d.corners_px - last[0])) <= o.reuse_px):
                continue
            fresh.append(d)
        for coarse, d in zip(fresh, refine_many(img, fresh, v.camera), strict=True):
            key = (d.dictionary, d.marker_id)
            t = tracked[key]
            est = object_pose(d, t.marker, v.camera, v.cmm2camera, t.nominal)
            v._measured[key] = (np.array(coarse.corners_px, copy=True), d, est)
        out = {}
        for key in keys:
            held = v._measured.get(key)
            if key in tracked and held is not None:
                out[key] = (held[1], held[2])
        return out

    def _observe(self, t: Any, measured: Mapping[str, Mapping[tuple[str, int], tuple[
            MarkerDetection, PoseEstimate]]]) -> ObjectObservation:
        key = (t.marker.dictionary, int(t.marker.id))
        mid = int(t.marker.id)
        flt = self._filters[t.name]
        limit = self.options.max_marker_rms_px
        views, ests, names, worst = [], [], [], None
        for name, per in measured.items():
            if key not in per:
                continue
            det, est = per[key]
            if not est.rms_px <= limit:
                worst = (name, est, det) if worst is None or est.rms_px > worst[1].rms_px \
                    else worst
                continue
            v = self._views[name]
            views.append(MarkerView(det, v.camera, v.cmm2camera))
            ests.append(est)
            names.append(name)
        if not views:
            pose = flt.reported
            dev = object_deviation(pose, t.nominal, t.extreme_mm) if pose is not None \
                else (None, None)
            if worst is None:
                return ObjectObservation(t.name, False, pose, None, dev[0], dev[1], False, mid,
                                         why=f"marker {mid} not visible")
            cam, est, det = worst
            return ObjectObservation(
                t.name, False, pose, est.object2cmm, dev[0], dev[1], False, mid, est.rms_px,
                det.corners_px, why=f"marker {mid} fits its pattern to {est.rms_px:.2f} px RMS "
                f"(> {limit:g}) in camera {cam!r}: partly hidden?")
        # the joint fit is redone only when one of its views was measured again
        stamp = tuple((n, id(e)) for n, e in zip(names, ests, strict=True))
        held = self._joint.get(t.name)
        if held is not None and held[0] == stamp:
            est = held[1]
        else:
            start = max(ests, key=lambda e: e.points)
            est = joint_object_pose(views, t.marker, t.nominal, start=start)
            self._joint[t.name] = (stamp, est)
        pose, changed = flt.update(est.object2cmm)
        d_mm, d_deg = object_deviation(pose, t.nominal, t.extreme_mm)
        first = views[int(np.argmax([e.points for e in ests]))].detection
        return ObjectObservation(t.name, True, pose, est.object2cmm, d_mm, d_deg, changed, mid,
                                 est.rms_px, first.corners_px, covariance=est.covariance,
                                 cameras=tuple(names) if len(self.names) > 1 else ())

    # -------------------------------------------------------------- unknown
    def _moving(self, pivot: Any, extra: Sequence[trimesh.Trimesh]) -> list[trimesh.Trimesh]:
        machine = getattr(self.scene, "machine", None)
        out = list(extra)
        if machine is not None and pivot is not None:
            out = machine_meshes(machine, pivot) + out
        return out

    def _known_solids(self) -> list[trimesh.Trimesh]:
        objs = self.scene.objects
        poses = [self.current_pose(o.name) for o in objs]
        key = tuple(p.as_matrix().tobytes() for p in poses)
        if key != self._solids_key:
            solids = []
            for o, p in zip(objs, poses, strict=True):
                m = o.mesh.copy()
                m.apply_transform(p.as_matrix())
                solids.append(m)
            self._solids, self._solids_key = solids, key
        return self._solids

    def _evidence(self, name: str, img: np.ndarray, pivot: Any,
                  extra: Sequence[trimesh.Trimesh]) -> CameraEvidence:
        v = self._views[name]
        assert v._obstacles is not None
        mask, _, surfaces = v._known_mask(img, pivot, extra)
        changed = v._obstacles.changed_mask(img, mask)
        f = v._obstacles.factor
        n, labels, stats, _ = cv2.connectedComponentsWithStats(changed.astype(np.uint8),
                                                               connectivity=8)
        small = stats[:, cv2.CC_STAT_AREA] * f * f < self.options.min_pixels
        small[0] = True
        changed = ~small[np.asarray(labels, dtype=np.int64)]
        d = self.carve_options.dilate_blocks
        if d > 0 and changed.any():
            k = np.ones((2 * d + 1, 2 * d + 1), np.uint8)
            changed = cv2.dilate(changed.astype(np.uint8), k).astype(bool)
        free = ~mask & ~changed
        hs, ws = mask.shape
        # the known objects' depth; a block that sees the table has none (inf): every
        # voxel of the working volume lies above the table, so in front of it
        corner, _, _, _ = surfaces.view.spans(surfaces.static, (0, 0, hs + 1, ws + 1))
        depth = np.minimum(np.minimum(corner[:-1, :-1], corner[:-1, 1:]),
                           np.minimum(corner[1:, :-1], corner[1:, 1:]))
        return CameraEvidence(name, v.camera, v.cmm2camera, f, free, changed & ~mask, depth)

    # ---------------------------------------------------------------- world
    def apply(self, report: FrameReport, world: World) -> int:
        """Bring a collision World up to date with a report (see
        :func:`~cmmvision.tracking.tracker.apply_report`)."""
        return apply_report(report, world)
