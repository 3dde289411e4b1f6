"""The exact visual hull of simulated frames: the floor of any camera-only method.

From the renderer's per-pixel ground truth (:class:`~cmmvision.sim.workspace.
WorkspaceFrame` ``body_index`` and ``depth_mm``) a point is *ruled out* by a
camera when the pixel it projects to shows the table or a known object
(``known``) and the point lies in front of that surface; pixels that show an
unknown object decide nothing, nor do pixels the machine or the probe covers,
nor points outside the image.  What no camera rules out, less the known solids
and the ``gap_mm`` shell around the moving parts (as the tracker does), and
connected to the unknown object, is its exact visual hull from those cameras:
no method that sees only these images can tell that any of it is empty.  The
volume is counted on a grid of ``step_mm`` (each point stands for its cube).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import trimesh

from cmmvision.sim.workspace import TABLE_INDEX, WorkspaceFrame, WorkspaceRenderer


@dataclass(frozen=True)
class HullVolume:
    """The exact visual hull of one object (the component that holds it).

    Attributes
    ----------
    volume_mm3 : float
    aabb_mm : ndarray, shape (2, 3)
        Of the hull's grid points.
    object_volume_mm3 : float
        The object's own volume (its mesh).
    """

    volume_mm3: float
    aabb_mm: np.ndarray
    object_volume_mm3: float


def exact_visual_hull(renderers: Mapping[str, WorkspaceRenderer],
                      frames: Mapping[str, WorkspaceFrame], target: trimesh.Trimesh,
                      known: Sequence[str], *, roi_mm: np.ndarray, step_mm: float = 1.0,
                      table_z_mm: float = 0.0, known_solids: Sequence[trimesh.Trimesh] = (),
                      moving: Sequence[trimesh.Trimesh] = (), gap_mm: float = 1.0
                      ) -> HullVolume:
    """The exact visual hull of ``target`` (CMM coordinates) from the frames' silhouettes.

    Parameters
    ----------
    renderers, frames : mappings by camera name
        The cameras and what they rendered (the same keys).
    target : trimesh.Trimesh
        The unknown object, CMM coordinates (closed).
    known : sequence of str
        Body names the tracker knows (they and the table rule out what is in front).
    roi_mm : ndarray, shape (2, 3)
        The box searched (it must hold the whole hull component).
    step_mm : float
    table_z_mm : float
    known_solids, moving : sequences of trimesh.Trimesh
        Taken out of the hull: the known solids, and the moving parts grown by
        ``gap_mm``.

    Returns
    -------
    HullVolume
    """
    from scipy import ndimage

    from cmmvision.tracking.pointcloud import signed_distance_mm

    lo = np.maximum(np.asarray(roi_mm[0], dtype=np.float64), [-np.inf, -np.inf, table_z_mm])
    hi = np.asarray(roi_mm[1], dtype=np.float64)
    axes = [np.arange(a + step_mm / 2, b, step_mm) for a, b in zip(lo, hi, strict=True)]
    shape = tuple(len(a) for a in axes)
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    alive = np.ones(len(pts), dtype=bool)
    for name, r in renderers.items():
        fr = frames[name]
        free_index = {TABLE_INDEX} | {fr.names.index(k) + 1 for k in known if k in fr.names}
        free = np.isin(fr.body_index, sorted(free_index))
        sel = np.nonzero(alive)[0]
        pc = r.cmm2camera.apply(pts[sel])
        ok = pc[:, 2] > 1.0
        px = np.full((len(sel), 2), -1.0)
        px[ok] = r.camera.project(pc[ok])
        u = np.rint(px[:, 0]).astype(np.int64)
        v = np.rint(px[:, 1]).astype(np.int64)
        h, w = fr.body_index.shape
        inside = ok & (u >= 0) & (v >= 0) & (u < w) & (v < h)
        idx = np.nonzero(inside)[0]
        ruled = free[v[idx], u[idx]] & (pc[idx, 2] < fr.depth_mm[v[idx], u[idx]])
        alive[sel[idx[ruled]]] = False
    sel = np.nonzero(alive)[0]
    if len(known_solids):
        sd = signed_distance_mm(known_solids, pts[sel])
        alive[sel[sd < 0]] = False
        sel = np.nonzero(alive)[0]
    if len(moving):
        sd = signed_distance_mm(moving, pts[sel])
        alive[sel[sd < gap_mm]] = False
    grid = alive.reshape(shape)
    labels, _ = ndimage.label(grid, structure=np.ones((3, 3, 3)))
    inner = signed_distance_mm([target], pts) < 0
    hit = np.unique(labels.reshape(-1)[inner & alive])
    hit = hit[hit > 0]
    comp = np.isin(labels.reshape(-1), hit)
    cp = pts[comp]
    aabb = np.vstack([cp.min(axis=0), cp.max(axis=0)]) if len(cp) else np.zeros((2, 3))
    return HullVolume(float(comp.sum()) * step_mm**3, aabb, float(abs(target.volume)))
