"""Point clouds from a depth camera (or a stereo pair): the same world updates as the camera.

Pipeline for one cloud, in CMM coordinates (the depth camera's own calibration
brings it there):

1. voxel down-sampling (``voxel_mm``), so the cost does not depend on the sensor;
2. the table: RANSAC plane fit (open3d ``segment_plane``) among the points near
   the table height, its inliers removed (and anything below it);
3. known objects: each tracked object is registered by point-to-plane ICP
   (open3d ``registration_icp``) of the observed points near its last pose onto
   points sampled from its mesh; an object that rests on the table keeps only
   x, y and yaw of the result; the points within ``explain_mm`` of any known
   object's surface are removed;
4. unknown objects: the rest is clustered (open3d ``cluster_dbscan``), small
   clusters dropped; each cluster becomes a convex obstacle: its points plus,
   for conservativeness, their continuation away from the sensor down to the
   table (what lies in the cluster's shadow cannot be ruled out), or straight
   down to the table when the sensor position is not given.

The result is a :class:`~cmmvision.tracking.tracker.FrameReport`, so
:func:`~cmmvision.tracking.tracker.apply_report` updates the collision World
exactly as for camera frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import trimesh

from cmmvision.frames import RigidTransform, as_points
from cmmvision.tracking.markers import PoseFilter, object_deviation
from cmmvision.tracking.obstacles import UnknownRegion
from cmmvision.tracking.tracker import (
    FrameReport,
    ObjectObservation,
    UnknownBook,
    aabb_xy_iou,
    apply_report,
    extreme_points,
)

if TYPE_CHECKING:  # pragma: no cover
    from cmmvision.collision.scene import Scene
    from cmmvision.collision.world import World


def _open3d() -> Any:
    import open3d

    return open3d


def _cloud(points: np.ndarray) -> Any:
    o3d = _open3d()
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    return pc


def remove_plane(points_mm: Any, *, distance_mm: float = 1.5, near_z_mm: float | None = 0.0,
                 band_mm: float = 10.0, iterations: int = 300,
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Fit the dominant plane (RANSAC) and flag its inliers.

    Parameters
    ----------
    points_mm : array_like, shape (N, 3), mm
    distance_mm : float
        Inlier distance.
    near_z_mm : float or None
        Fit only among points within ``band_mm`` of this height (the table); None
        fits among all points.
    iterations : int
        RANSAC iterations.
    seed : int
        Seeds open3d's RANSAC (deterministic results).

    Returns
    -------
    plane : ndarray, shape (4,)
        ``(a, b, c, d)`` with ``a x + b y + c z + d = 0``, unit normal with ``c >= 0``.
    inliers : ndarray, shape (N,), bool
        Points within ``distance_mm`` of the plane, or below it.

    Raises
    ------
    ValueError
        With fewer than 3 candidate points.
    """
    o3d = _open3d()
    pts = as_points(points_mm)
    cand = np.ones(len(pts), dtype=bool) if near_z_mm is None else \
        np.abs(pts[:, 2] - near_z_mm) <= band_mm
    if cand.sum() < 3:
        raise ValueError(f"need at least 3 points near the plane, got {int(cand.sum())}")
    o3d.utility.random.seed(int(seed))
    model, _ = _cloud(pts[cand]).segment_plane(distance_threshold=float(distance_mm),
                                               ransac_n=3, num_iterations=int(iterations))
    plane = np.asarray(model, dtype=np.float64)
    plane /= np.linalg.norm(plane[:3])
    if plane[2] < 0:
        plane = -plane
    signed = pts @ plane[:3] + plane[3]
    return plane, signed <= distance_mm


def cluster(points_mm: Any, *, eps_mm: float = 8.0, min_points: int = 10) -> list[np.ndarray]:
    """DBSCAN clusters (open3d ``cluster_dbscan``): a list of index arrays, largest first."""
    pts = as_points(points_mm) if len(np.asarray(points_mm)) else np.zeros((0, 3))
    if len(pts) == 0:
        return []
    labels = np.asarray(_cloud(pts).cluster_dbscan(eps=float(eps_mm),
                                                   min_points=int(min_points)))
    groups = [np.nonzero(labels == k)[0] for k in range(int(labels.max()) + 1)]
    return sorted(groups, key=len, reverse=True)


@dataclass(frozen=True)
class Registration:
    """Result of :func:`register_mesh`.

    Attributes
    ----------
    object2cmm : RigidTransform
    fitness : float
        Fraction of the observed points with a correspondence.
    rmse_mm : float
        RMS distance of those correspondences to their nearest mesh sample, mm (so
        it includes the sample spacing, about 2 mm for 4000 samples on a fixture).
    """

    object2cmm: RigidTransform
    fitness: float
    rmse_mm: float


def register_mesh(mesh: trimesh.Trimesh, initial_object2cmm: RigidTransform, points_mm: Any, *,
                  max_correspondence_mm: float = 10.0, samples: int = 4000,
                  iterations: int = 40, seed: int = 0) -> Registration:
    """Point-to-plane ICP of observed points onto an object's mesh.

    The observed points (a partial view) are the ICP source and points sampled
    on the mesh surface at the initial pose, with their face normals, the target,
    so every observed point finds its own place on the model.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The object in its own frame.
    initial_object2cmm : RigidTransform
        Where the object was (nominal or last tracked pose).
    points_mm : array_like, shape (N, 3), mm
        Observed points on the object, CMM frame.

    Returns
    -------
    Registration
    """
    o3d = _open3d()
    pts = as_points(points_mm)
    rng = np.random.default_rng(seed)
    sample, face = trimesh.sample.sample_surface_even(mesh, samples, seed=rng)
    target_pts = initial_object2cmm.apply(np.asarray(sample, dtype=np.float64))
    target_n = initial_object2cmm.apply_vectors(mesh.face_normals[face])
    target = _cloud(target_pts)
    target.normals = o3d.utility.Vector3dVector(target_n)
    reg = o3d.pipelines.registration
    result = reg.registration_icp(
        _cloud(pts), target, float(max_correspondence_mm), np.eye(4),
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(max_iteration=int(iterations)))
    # result maps observed -> model at the initial pose; the object moved by its inverse
    correction = RigidTransform.from_matrix(np.asarray(result.transformation)).inverse()
    return Registration(correction @ initial_object2cmm, float(result.fitness),
                        float(result.inlier_rmse))


def _on_table(pose: RigidTransform, nominal: RigidTransform) -> RigidTransform:
    m = pose.rotation @ nominal.rotation.T
    yaw = float(np.arctan2(m[1, 0], m[0, 0]))
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return RigidTransform(rz @ nominal.rotation,
                          np.array([pose.translation[0], pose.translation[1],
                                    nominal.translation[2]]))


def _distance_to_mesh(mesh: trimesh.Trimesh, pose: RigidTransform, pts: np.ndarray) -> np.ndarray:
    """Distance of points to a solid (0 inside), by open3d's RaycastingScene, shape (N,)."""
    if len(pts) == 0:
        return np.zeros(0)
    o3d = _open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    q = o3d.core.Tensor(pose.inverse().apply(pts).astype(np.float32))
    if mesh.is_watertight:
        d = scene.compute_signed_distance(q).numpy().astype(np.float64)
        return np.clip(d, 0.0, None)
    return scene.compute_distance(q).numpy().astype(np.float64)


class PointCloudTracker:
    """Per-cloud tracking of known objects (ICP) and unknown clusters.

    Parameters
    ----------
    scene : cmmvision.collision.scene.Scene
    track : sequence of str, optional
        Objects registered by ICP (default: those with a marker, the ones the scene
        says may move).  Every scene object explains the points on it.
    sensor_origin_mm : array_like, shape (3,), optional
        Where the depth sensor is (CMM frame), for the shadow of unknown objects.
    voxel_mm, explain_mm, eps_mm, min_points, max_correspondence_mm : float
        Down-sampling, "on a known surface" distance, DBSCAN radius and minimum
        cluster size (in voxels), ICP correspondence distance.
    clear_frames : int
        An unknown obstacle is removed after this many clouds without it.
    """

    def __init__(self, scene: Scene, *, track: Sequence[str] | None = None,
                 sensor_origin_mm: Any = None, voxel_mm: float = 3.0, explain_mm: float = 4.0,
                 eps_mm: float = 8.0, min_points: int = 15,
                 max_correspondence_mm: float = 12.0, clear_frames: int = 3) -> None:
        self.scene = scene
        names = [o.name for o in scene.objects if o.marker is not None] if track is None \
            else list(track)
        known = {o.name for o in scene.objects}
        missing = [n for n in names if n not in known]
        if missing:
            raise ValueError(f"no objects named {missing} in the scene")
        self.track = tuple(names)
        self.sensor_origin_mm = None if sensor_origin_mm is None else \
            np.asarray(sensor_origin_mm, dtype=np.float64).reshape(3)
        self.voxel_mm = float(voxel_mm)
        self.explain_mm = float(explain_mm)
        self.eps_mm = float(eps_mm)
        self.min_points = int(min_points)
        self.max_correspondence_mm = float(max_correspondence_mm)
        self.table_z_mm = float(getattr(scene, "table_z_mm", 0.0))
        self.max_height_mm = float(getattr(getattr(scene, "tracking", None), "max_height_mm",
                                           300.0))
        self._filters = {n: PoseFilter() for n in self.track}
        self._book = UnknownBook(clear_frames, 2.0, aabb_xy_iou, prefix="unknown-pc")
        self._frame = 0

    def _pose(self, name: str) -> RigidTransform:
        f = self._filters.get(name)
        if f is not None and f.reported is not None:
            return f.reported
        return self.scene.object(name).pose

    def process(self, points_mm: Any) -> FrameReport:
        """Track one point cloud (CMM frame, mm); returns a FrameReport."""
        pts = as_points(points_mm)
        pts = np.asarray(_cloud(pts).voxel_down_sample(self.voxel_mm).points)
        _, table = remove_plane(pts, near_z_mm=self.table_z_mm)
        rest = pts[~table & (pts[:, 2] <= self.max_height_mm)]
        observations = []
        for name in self.track:
            obj = self.scene.object(name)
            guess = self._pose(name)
            near = rest[_distance_to_mesh(obj.mesh, guess, rest) <= self.max_correspondence_mm] \
                if len(rest) else rest
            flt = self._filters[name]
            if len(near) < 20:
                pose = flt.reported
                dev = object_deviation(pose, obj.pose, extreme_points(obj.mesh)) \
                    if pose is not None else (None, None)
                observations.append(ObjectObservation(
                    name, False, pose, None, dev[0], dev[1], False, -1,
                    why=f"{len(near)} points near the object"))
                continue
            reg = register_mesh(obj.mesh, guess, near,
                                max_correspondence_mm=self.max_correspondence_mm)
            est = reg.object2cmm
            if obj.marker is not None and obj.marker.rests_on_table:
                est = _on_table(est, obj.pose)
            pose, changed = flt.update(est)
            d_mm, d_deg = object_deviation(pose, obj.pose, extreme_points(obj.mesh))
            observations.append(ObjectObservation(name, True, pose, est, d_mm, d_deg, changed,
                                                  -1, rms_px=None))
        explained = np.zeros(len(rest), dtype=bool)
        for o in self.scene.objects:
            if len(rest):
                explained |= _distance_to_mesh(o.mesh, self._pose(o.name), rest) \
                    <= self.explain_mm
        left = rest[~explained]
        seen = []
        for idx in cluster(left, eps_mm=self.eps_mm, min_points=5):
            if len(idx) < self.min_points:
                continue
            seen.append(self._region(left[idx]))
        removed = self._book.update(seen)
        self._frame += 1
        return FrameReport(self._frame - 1, tuple(observations), self._book.held, tuple(seen),
                           tuple(removed), True)

    def _region(self, pts: np.ndarray) -> UnknownRegion:
        v = self.voxel_mm
        if self.sensor_origin_mm is not None and np.all(self.sensor_origin_mm[2] > pts[:, 2]):
            d = pts - self.sensor_origin_mm
            t = (self.table_z_mm - self.sensor_origin_mm[2]) / d[:, 2]
            shadow = self.sensor_origin_mm + t[:, None] * d
        else:
            shadow = np.column_stack([pts[:, :2], np.full(len(pts), self.table_z_mm)])
        # pad by a voxel in every direction (the points are voxel centres)
        corners = np.array([[sx, sy, sz] for sx in (-v, v) for sy in (-v, v) for sz in (-v, v)])
        cloud = np.vstack([pts, shadow])
        allpts = (cloud[:, None, :] + corners[None, :, :]).reshape(-1, 3)
        allpts[:, 2] = np.clip(allpts[:, 2], self.table_z_mm, None)
        hull = trimesh.convex.convex_hull(allpts)
        verts = np.asarray(hull.vertices, dtype=np.float64)
        return UnknownRegion(verts, np.vstack([verts.min(0), verts.max(0)]), len(pts),
                             (0, 0, 0, 0))

    def apply(self, report: FrameReport, world: World) -> int:
        """Update a collision World (see :func:`~cmmvision.tracking.tracker.apply_report`)."""
        return apply_report(report, world)


def signed_distance_mm(meshes_cmm: Sequence[trimesh.Trimesh], points_mm: np.ndarray
                       ) -> np.ndarray:
    """Signed distance of points to the union of closed meshes, negative inside, mm.

    open3d's ``RaycastingScene.compute_signed_distance`` (float32, about the points'
    centre to keep the rounding small); used by the visual-hull carving
    (:mod:`cmmvision.tracking.carving`) to take the known solids out of what no
    camera can rule out.  Without meshes every distance is ``inf``.

    Parameters
    ----------
    meshes_cmm : sequence of trimesh.Trimesh
        Closed meshes in CMM coordinates.
    points_mm : ndarray, shape (N, 3)

    Returns
    -------
    ndarray, shape (N,), float64
    """
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    if not len(meshes_cmm) or not len(pts):
        return np.full(len(pts), np.inf)
    o3d = _open3d()
    c = pts.mean(axis=0)
    query = o3d.core.Tensor((pts - c).astype(np.float32))
    out = np.full(len(pts), np.inf)
    for m in meshes_cmm:  # one scene per mesh: overlapping solids would flip the parity sign
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor((np.asarray(m.vertices, dtype=np.float64) - c).astype(np.float32)),
            o3d.core.Tensor(np.asarray(m.faces, dtype=np.uint32)))
        sd = np.asarray(scene.compute_signed_distance(query).numpy(), dtype=np.float64)
        out = np.minimum(out, sd)
    return out
