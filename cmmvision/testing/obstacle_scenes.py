"""Scenes with known truth for the unknown-obstacle tests and benchmarks.

Boxes given by their size and the pose of their bottom centre, the probe as
rendered bodies and as masks, and the *ideal* conservative volume of a box: the
camera rays that meet it, from the top cut down to the nearest known surface
behind it, integrated exactly in normalized coordinates (a point ``z (x, y, 1)``
has volume element ``z^2 dx dy dz``, so a ray cell of area ``dA`` between depths
``z0`` and ``z1`` holds ``(z1^3 - z0^3) / 3 dA``).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np
import trimesh

from cmmvision.collision.probe import ProbeSpec
from cmmvision.frames import RigidTransform
from cmmvision.sim.workspace import Body, ray_hits


def box_mesh(size: Sequence[float]) -> trimesh.Trimesh:
    """A box whose frame origin is its bottom centre."""
    mesh = trimesh.creation.box(size)
    mesh.apply_translation((0.0, 0.0, float(size[2]) / 2))
    return mesh


def box_points(size: Sequence[float], pose: RigidTransform, n: int = 6) -> np.ndarray:
    """An ``n x n x n`` grid over a box (corners, edges, faces and inside), CMM mm."""
    axes = [np.linspace(-s / 2, s / 2, n) for s in size[:2]] + [np.linspace(0.0, size[2], n)]
    return pose.apply(np.array(list(itertools.product(*axes))))


def probe_meshes_cmm(tip_mm: Sequence[float], probe: ProbeSpec | None = None
                     ) -> list[trimesh.Trimesh]:
    """A vertical probe's solids (tip, stylus, body) in CMM coordinates."""
    probe = probe or ProbeSpec()
    tip = np.asarray(tip_mm, dtype=np.float64)
    out = []
    for part in probe.parts():
        if part.kind == "sphere":
            m = trimesh.creation.icosphere(subdivisions=2, radius=part.radius_mm)
        else:
            m = trimesh.creation.cylinder(radius=part.radius_mm,
                                          height=part.end_mm - part.start_mm, sections=24)
            m.apply_translation((0.0, 0.0, 0.5 * (part.start_mm + part.end_mm)))
        m.apply_translation(tip)
        out.append(m)
    return out


def probe_bodies(tip_mm: Sequence[float], probe: ProbeSpec | None = None) -> list[Body]:
    """The probe as rendered bodies (bright metal)."""
    return [Body(f"probe-{k}", m, RigidTransform.identity(), albedo=0.8)
            for k, m in enumerate(probe_meshes_cmm(tip_mm, probe))]


def ideal_volume_mm3(camera: Any, cmm2camera: RigidTransform, box_cmm: trimesh.Trimesh,
                     known_cmm: Sequence[trimesh.Trimesh] = (), *, max_height_mm: float = 300.0,
                     table_z_mm: float = 0.0, step_px: float = 0.5) -> float:
    """The volume of the rays that meet a box, between the top cut and the nearest known
    surface behind (the table or a known mesh), ignoring what hides the box.

    Rays on a regular grid of normalized coordinates, ``step_px / focal_px`` apart,
    over the box's projected bounding rectangle.
    """
    cam_pts = cmm2camera.apply(np.asarray(box_cmm.vertices))
    xy = cam_pts[:, :2] / cam_pts[:, 2:3]
    d = step_px / camera.focal_px
    gx = np.arange(xy[:, 0].min() - d, xy[:, 0].max() + d, d)
    gy = np.arange(xy[:, 1].min() - d, xy[:, 1].max() + d, d)
    X, Y = np.meshgrid(gx, gy)
    rays_cam = np.column_stack([X.ravel(), Y.ravel(), np.ones(X.size)])
    cam2cmm = cmm2camera.inverse()
    dirs = rays_cam @ cam2cmm.rotation.T
    origin = cam2cmm.translation
    rays = np.hstack([np.broadcast_to(origin, dirs.shape), dirs]).astype(np.float32)
    hit_box = np.isfinite(ray_hits([box_cmm], rays))
    dz = dirs[:, 2]
    z_table = (table_z_mm - origin[2]) / dz
    z_top = (max_height_mm - origin[2]) / dz if origin[2] > max_height_mm else np.zeros(len(dz))
    far = z_table
    if known_cmm:
        t = ray_hits(known_cmm, rays)
        far = np.minimum(far, t)
    sel = hit_box & (dz < 0) & (far > z_top)
    return float(np.sum((far[sel] ** 3 - z_top[sel] ** 3) / 3.0) * d * d)


def points_hidden_by(camera_mm: Sequence[float], box_cmm: trimesh.Trimesh,
                     points_mm: np.ndarray) -> np.ndarray:
    """Which points the box hides from the camera (the segment camera -> point meets it)."""
    eye = np.asarray(camera_mm, dtype=np.float64)
    d = np.asarray(points_mm, dtype=np.float64) - eye
    rays = np.hstack([np.broadcast_to(eye, d.shape), d]).astype(np.float32)
    t = ray_hits([box_cmm], rays)
    return t < 1.0


def leaning_box() -> tuple[trimesh.Trimesh, RigidTransform]:
    """A 40 x 20 x 90 mm board standing on its back bottom edge at y = 268, tilted 20
    degrees toward +y so that its back face rests on the top front edge (y = 290,
    z = 60) of :func:`lean_fixture`, on the camera's side of it."""
    mesh = trimesh.creation.box(bounds=[[-20.0, -20.0, 0.0], [20.0, 0.0, 90.0]])
    pose = RigidTransform(np.eye(3), np.array([300.0, 268.0, 0.0])) \
        @ RigidTransform.from_euler_xyz_deg((-20.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    return mesh, pose


def lean_fixture() -> dict[str, Any]:
    """A known 120 x 80 x 60 mm block, front face at y = 290 (scene object)."""
    return {"name": "block", "box_mm": [120.0, 80.0, 60.0], "translation_mm": [300.0, 330.0, 30.0]}
