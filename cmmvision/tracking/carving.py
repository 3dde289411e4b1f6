"""Unknown obstacles from several cameras: what no camera can rule out (a visual hull).

Each camera says, per block of its image (``factor`` pixels square), one of three
things (:class:`CameraEvidence`):

* **free**: the block shows the known world as expected (the empty table, or a
  known object as it looked when learned), at the depth ``depth_mm`` of that
  known surface: the space along its rays *in front of* that surface is empty;
* **changed**: the block differs (something unknown is on those rays);
* neither (**hidden**): a machine part, the probe or an unlearned outline band
  covers it; the camera can tell nothing along those rays.

A point is ruled out when one camera sees it in front of a free surface.  The
obstacle is what remains: the intersection of the per-camera visual hulls, each
cut at the table and at the known surfaces that camera sees in front of
them; pixels the probe hides from one camera are decided by another, and space
that no camera sees (outside every image, or hidden in every one) stays
occupied.  Known solids are taken out of it (a fixture's inside is the
fixture's), and so is a ``gap_mm`` shell around the moving parts (the machine,
the probe: an obstacle built around the probe must not put it in contact).
Only the parts of what remains that some camera sees as changed are unknown
obstacles (the rest is hidden space with nothing seen in it: under a fixture,
behind the probe).

Carving is hierarchical over a voxel grid of the working volume (the cameras'
view of the table, up to ``max_height_mm``): voxels of ``levels_mm[0]`` are
classified as *out* (some camera rules all of the voxel out), *in* (no point of
it is ruled out) or *boundary*; boundary voxels are split into 8 and classified
again, down to ``levels_mm[-1]``, where boundary voxels are kept.  The test is
conservative: a voxel is out only when every block its (over-estimated)
footprint covers is free and the whole voxel lies in front of the nearest
known surface over those blocks, so no point an unknown object occupies is
ever carved away; the volume exceeds the exact visual hull by about one
finest voxel and one block along the hull's surface.  The connected parts of
the coarsest level are the obstacles; each becomes a closed, manifold mesh of
its finest-level voxels (:func:`voxel_mesh`).

The coarsest level's projections are computed once per camera (the cameras do
not move); finer voxels are projected as they appear, and each camera is asked
only about the voxels the cameras before it could not rule out.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import trimesh

from cmmvision.camera import Camera
from cmmvision.frames import RigidTransform

_SQRT3 = float(np.sqrt(3.0))
_DEPTH_RADII = (1, 2, 4, 8, 16, 32, 64)


@dataclass(frozen=True)
class CameraEvidence:
    """What one camera's frame says, block by block.

    Attributes
    ----------
    key : str
        A stable name of the camera (caches its projections).
    camera : Camera
    cmm2camera : RigidTransform
    factor : int
        Block size, px.
    free : ndarray, shape (H / f, W / f), bool
        Blocks that show the known world as expected.
    changed : ndarray, shape (H / f, W / f), bool
        Blocks that differ from it.
    depth_mm : ndarray, shape (H / f, W / f), float
        Camera-frame z of the known object seen in the block, the nearest over the
        block; ``inf`` where it sees the table (or nothing): the working volume lies
        above the table, so every voxel is in front of it.
    """

    key: str
    camera: Camera
    cmm2camera: RigidTransform
    factor: int
    free: np.ndarray
    changed: np.ndarray
    depth_mm: np.ndarray


@dataclass(frozen=True)
class CarvedVolume:
    """One unknown obstacle: voxels no camera rules out, that some camera sees changed.

    Attributes
    ----------
    vertices_mm, faces : ndarray
        Its closed, manifold mesh (CMM coordinates).
    volume_mm3 : float
    aabb_mm : ndarray, shape (2, 3)
    pixels : int
        Changed pixels it explains, in the camera that sees most of it.
    cameras : int
        Cameras whose changed blocks it explains.
    bbox_px : tuple of int
        Its changed blocks' box ``(x0, y0, x1, y1)`` in that camera, px.
    camera_key : str
        That camera.
    near_moving : bool
        Moving parts (machine, probe) shaped it (it must follow them).
    """

    vertices_mm: np.ndarray
    faces: np.ndarray
    volume_mm3: float
    aabb_mm: np.ndarray
    pixels: int
    cameras: int
    bbox_px: tuple[int, int, int, int]
    camera_key: str
    near_moving: bool = False


@dataclass
class _CamState:
    cam: CameraEvidence
    free_sum: np.ndarray
    changed_sum: np.ndarray
    dmin: list[np.ndarray]
    dmax: list[np.ndarray]


@dataclass
class _Projection:
    bi: np.ndarray  # block row of the centre
    bj: np.ndarray
    z: np.ndarray  # camera depth
    valid: np.ndarray
    xn: np.ndarray  # normalized (ideal) image coordinates
    yn: np.ndarray

    def take(self, idx: np.ndarray) -> _Projection:
        return _Projection(self.bi[idx], self.bj[idx], self.z[idx], self.valid[idx],
                           self.xn[idx], self.yn[idx])


@dataclass
class _Level:
    size_mm: float
    ijk: np.ndarray  # (N, 3) int64 voxel indices at this level
    label: np.ndarray  # (N,) coarse component
    extra: dict[str, Any] = field(default_factory=dict)


class VisualHullCarver:
    """Carves the working volume with several cameras' evidence.

    Parameters
    ----------
    lo_mm, hi_mm : array_like, shape (3,)
        The working volume (``lo_mm[2]`` the table, ``hi_mm[2]`` the top cut).
    levels_mm : sequence of float
        Voxel sizes, coarsest first, each half the one before.
    gap_mm : float
        Least distance kept from the moving parts.
    footprint_slack : float
        The footprint is over-estimated by this factor beyond the largest local
        magnification of the lens over the pinhole (measured once per camera: 1
        for barrel distortion), for the projection's curvature across a voxel.
    depth_tol_mm : float
        A voxel must be this much in front of a free surface to be ruled out.
    """

    def __init__(self, lo_mm: Any, hi_mm: Any, *, levels_mm: Sequence[float] = (32, 16, 8, 4, 2),
                 gap_mm: float = 1.0, footprint_slack: float = 1.03,
                 depth_tol_mm: float = 1.0) -> None:
        lv = [float(s) for s in levels_mm]
        if not lv or any(b * 2 != a for a, b in zip(lv, lv[1:], strict=False)):
            raise ValueError(f"levels_mm must halve at every step, got {levels_mm}")
        self.lo = np.asarray(lo_mm, dtype=np.float64).reshape(3)
        self.hi = np.asarray(hi_mm, dtype=np.float64).reshape(3)
        if not np.all(self.hi > self.lo):
            raise ValueError(f"empty working volume {self.lo} .. {self.hi}")
        self.levels = lv
        self.gap_mm = float(gap_mm)
        self.slack = float(footprint_slack)
        self.depth_tol_mm = float(depth_tol_mm)
        n = np.ceil((self.hi - self.lo) / lv[0]).astype(np.int64)
        self.coarse_shape = tuple(int(v) for v in n)
        g = np.indices(self.coarse_shape).reshape(3, -1).T
        self._coarse_ijk = g.astype(np.int64)
        self._coarse_proj: dict[str, _Projection] = {}
        self._slack: dict[str, float] = {}

    # -------------------------------------------------------------- geometry
    def centres(self, ijk: np.ndarray, size_mm: float) -> np.ndarray:
        return self.lo + (ijk + 0.5) * size_mm

    def _project(self, cam: CameraEvidence, pts: np.ndarray) -> _Projection:
        pc = cam.cmm2camera.apply(pts)
        z = pc[:, 2]
        valid = z > 1.0
        bi = np.full(len(pts), -1.0)
        bj = np.full(len(pts), -1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = np.where(valid, pc[:, 0] / z, 0.0)
            yn = np.where(valid, pc[:, 1] / z, 0.0)
        if valid.any():
            px = cam.camera.project(pc[valid])
            f = cam.factor
            bj[valid] = (px[:, 0] + 0.5) / f
            bi[valid] = (px[:, 1] + 0.5) / f
        return _Projection(bi, bj, z, valid, xn, yn)

    def _lens_slack(self, cam: CameraEvidence) -> float:
        """How much the lens magnifies a small step over the pinhole, at most over the
        image (1 for barrel distortion), times ``footprint_slack``; once per camera."""
        held = self._slack.get(cam.key)
        if held is None:
            c = cam.camera
            u, v = np.meshgrid(np.linspace(0, c.width - 1, 17), np.linspace(0, c.height - 1, 17))
            n = c.undistort_points(np.column_stack([u.ravel(), v.ravel()]))
            n = n[np.all(np.isfinite(n), axis=1)]
            eps = 1e-4
            ratio = 1.0
            for d in ((eps, 0.0), (0.0, eps), (eps, eps), (eps, -eps)):
                step = np.asarray(d)
                a = c.distort_normalized(n)
                b = c.distort_normalized(n + step)
                moved = np.linalg.norm(b - a, axis=1) / (np.linalg.norm(step) * c.focal_px)
                ratio = max(ratio, float(moved.max()))
            held = self.slack * ratio
            self._slack[cam.key] = held
        return held

    def _half_extent(self, cam: CameraEvidence, proj: _Projection, half_mm: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Half-widths (blocks) of a cube's image along v (rows) and u (columns), and the
        half-depth of the cube (mm), at the valid voxels.

        The pinhole's Jacobian at the centre, ``d(x/z)/dX = (R_0 - x_n R_2) / z``
        (and likewise for y), sums the cube's three half-edges; the near face's larger
        scale (``z - half-depth``), ``footprint_slack`` for the lens distortion and half a
        pixel for the partly covered pixel are added.
        """
        r = cam.cmm2camera.rotation
        v = proj.valid
        xn, yn, z = proj.xn[v], proj.yn[v], proj.z[v]
        hz = half_mm * np.abs(r[2]).sum()
        zn = np.maximum(z - hz, 1.0)
        ju = np.abs(r[0][None, :] - xn[:, None] * r[2][None, :]).sum(axis=1)
        jv = np.abs(r[1][None, :] - yn[:, None] * r[2][None, :]).sum(axis=1)
        k = self._lens_slack(cam) * half_mm * cam.camera.focal_px / zn
        f = cam.factor
        return (k * jv + 0.5) / f, (k * ju + 0.5) / f, np.full(len(z), hz)

    def _coarse(self, cam: CameraEvidence) -> _Projection:
        p = self._coarse_proj.get(cam.key)
        if p is None:
            p = self._project(cam, self.centres(self._coarse_ijk, self.levels[0]))
            self._coarse_proj[cam.key] = p
        return p

    # ---------------------------------------------------------- per camera
    @staticmethod
    def _state(cam: CameraEvidence) -> _CamState:
        free = cam.free.astype(np.uint8)
        changed = cam.changed.astype(np.uint8)
        depth = np.where(cam.free, cam.depth_mm, np.inf).astype(np.float32)
        # max filters over free blocks only (for "wholly behind the surface")
        depth_hi = np.where(cam.free, cam.depth_mm, -np.inf).astype(np.float32)
        dmin, dmax = [], []
        for r in _DEPTH_RADII:
            k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
            dmin.append(cv2.erode(depth, k, borderType=cv2.BORDER_CONSTANT,
                                  borderValue=float("inf")))
            dmax.append(cv2.dilate(depth_hi, k, borderType=cv2.BORDER_CONSTANT,
                                   borderValue=float("-inf")))
        return _CamState(cam, cv2.integral(free, sdepth=cv2.CV_32S),
                         cv2.integral(changed, sdepth=cv2.CV_32S), dmin, dmax)

    def _touches(self, st: _CamState, proj: _Projection, half_mm: float) -> np.ndarray:
        """Per voxel: its footprint meets this camera's image."""
        cam = st.cam
        h, w = cam.free.shape
        ri = np.zeros(len(proj.z))
        rj = np.zeros(len(proj.z))
        v = proj.valid
        if v.any():
            ri[v], rj[v], _ = self._half_extent(cam, proj, half_mm)
        return v & (proj.bi + ri >= 0) & (proj.bj + rj >= 0) & (proj.bi - ri < h) \
            & (proj.bj - rj < w)

    def _classify(self, st: _CamState, proj: _Projection, half_mm: float,
                  alone: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per voxel: ruled out by this camera, wholly undecided by it ("in"), and
        whether its footprint holds changed blocks.  ``alone``: voxels no other
        camera sees, which this one rules out when the part of their footprint in
        its image is free (the rest is seen by no camera: not monitored)."""
        cam = st.cam
        h, w = cam.free.shape
        n = len(proj.z)
        out = np.zeros(n, dtype=bool)
        inside = np.ones(n, dtype=bool)
        evidence = np.zeros(n, dtype=bool)
        v = proj.valid
        if not v.any():
            return out, inside, evidence
        z = proj.z[v]
        ri, rj, rad_mm = self._half_extent(cam, proj, half_mm)
        rb = np.maximum(ri, rj)
        bi, bj = proj.bi[v], proj.bj[v]
        i0 = np.floor(bi - ri).astype(np.int64)
        i1 = np.floor(bi + ri).astype(np.int64) + 1
        j0 = np.floor(bj - rj).astype(np.int64)
        j1 = np.floor(bj + rj).astype(np.int64) + 1
        whole = (i0 >= 0) & (j0 >= 0) & (i1 <= h) & (j1 <= w)
        a0, a1 = np.clip(i0, 0, h), np.clip(i1, 0, h)
        b0, b1 = np.clip(j0, 0, w), np.clip(j1, 0, w)
        touches = (a1 > a0) & (b1 > b0)

        def box(s: np.ndarray) -> np.ndarray:
            return s[a1, b1] - s[a0, b1] - s[a1, b0] + s[a0, b0]

        n_free = box(st.free_sum)
        n_changed = box(st.changed_sum)
        area = (i1 - i0) * (j1 - j0)
        level = np.searchsorted(np.asarray(_DEPTH_RADII), np.ceil(rb)).clip(
            0, len(_DEPTH_RADII) - 1)
        ci = np.clip(np.floor(bi).astype(np.int64), 0, h - 1)
        cj = np.clip(np.floor(bj).astype(np.int64), 0, w - 1)
        dmin = np.empty(len(z))
        dmax = np.empty(len(z))
        for k in np.unique(level):
            sel = level == k
            dmin[sel] = st.dmin[k][ci[sel], cj[sel]]
            dmax[sel] = st.dmax[k][ci[sel], cj[sel]]
        if alone is None:
            seen_all = whole & (n_free == area)
        else:
            clipped = (a1 - a0) * (b1 - b0)
            seen_all = np.where(alone[v], touches & (n_free == clipped), whole & (n_free == area))
        o = seen_all & (z + rad_mm < dmin - self.depth_tol_mm)
        ins = ~touches | (n_free == 0) | (z - rad_mm > dmax + self.depth_tol_mm)
        out[v] = o
        inside[v] = ins & ~o
        evidence[v] = touches & (n_changed > 0)
        return out, inside, evidence

    # ------------------------------------------------------------ carving
    def carve(self, cameras: Sequence[CameraEvidence], *,
              known_solids: Sequence[trimesh.Trimesh] = (),
              moving: Sequence[trimesh.Trimesh] = ()) -> list[CarvedVolume]:
        """The unknown obstacles of one frame.

        Parameters
        ----------
        cameras : sequence of CameraEvidence
        known_solids : sequence of trimesh.Trimesh
            The known objects at their tracked poses, CMM coordinates (closed).
        moving : sequence of trimesh.Trimesh
            The machine's moving parts and the probe, CMM coordinates (closed).

        Returns
        -------
        list of CarvedVolume
            Largest first.
        """
        from scipy import ndimage

        if not cameras or not any(c.changed.any() for c in cameras):
            return []
        states = [self._state(c) for c in cameras]
        # level 0: cached projections, camera after camera on what is left
        size = self.levels[0]
        seen_by = np.array([self._touches(st, self._coarse(st.cam), size / 2)
                            for st in states])
        idx = np.nonzero(seen_by.any(axis=0))[0]  # what no camera sees is not monitored
        alone = seen_by[:, idx].sum(axis=0) == 1
        inside = np.ones(len(idx), dtype=bool)
        evidence = np.zeros(len(idx), dtype=bool)
        for st in states:
            p = self._coarse(st.cam)
            sub = p.take(idx)
            o, ins, ev = self._classify(st, sub, size / 2, alone)
            keep = ~o
            idx, inside, evidence = idx[keep], (inside & ins)[keep], (evidence | ev)[keep]
            alone = alone[keep]
        ijk = self._coarse_ijk[idx]
        ijk, inside, keep = self._solids(ijk, size, inside, known_solids, moving,
                                         final=len(self.levels) == 1)
        evidence = evidence[keep]
        grid = np.zeros(self.coarse_shape, dtype=bool)
        grid[tuple(ijk.T)] = True
        labels, n_lab = ndimage.label(grid, structure=np.ones((3, 3, 3)))
        lab = labels[tuple(ijk.T)]
        seen = np.zeros(n_lab + 1, dtype=bool)
        seen[np.unique(lab[evidence])] = True
        keep = seen[lab]
        ijk, inside, lab = ijk[keep], inside[keep], lab[keep]
        final: list[tuple[np.ndarray, np.ndarray, float]] = []  # (ijk, label, size)
        for level_i in range(1, len(self.levels)):
            final.append((ijk[inside], lab[inside], size))
            b_ijk, b_lab = ijk[~inside], lab[~inside]
            size = self.levels[level_i]
            ijk = (b_ijk[:, None, :] * 2 + _OCTANTS[None]).reshape(-1, 3)
            lab = np.repeat(b_lab, 8)
            if not len(ijk):
                break
            inside = np.ones(len(ijk), dtype=bool)
            alive = self._in_domain(ijk, size)
            evid = np.zeros(len(ijk), dtype=bool)
            pts = self.centres(ijk, size)
            projs = [self._project(st.cam, pts) for st in states]
            count = np.sum([self._touches(st, p, size / 2) for st, p in
                            zip(states, projs, strict=True)], axis=0)
            alive &= count > 0
            for st, p in zip(states, projs, strict=True):
                sel = np.nonzero(alive)[0]
                o, i_c, e_c = self._classify(st, p.take(sel), size / 2, count[sel] == 1)
                alive[sel[o]] = False
                inside[sel] &= i_c
                evid[sel] |= e_c
            ijk, inside, lab, evid = ijk[alive], inside[alive], lab[alive], evid[alive]
            last = level_i == len(self.levels) - 1
            if not last:
                ijk, inside, lab, final = self._prune(ijk, inside, lab, evid, final, size)
            ijk, inside, keep = self._solids(ijk, size, inside, known_solids, moving, final=last)
            lab = lab[keep]
        final.append((ijk, lab, size))
        return self._volumes(final, states, moving)

    def _prune(self, ijk: np.ndarray, inside: np.ndarray, lab: np.ndarray, evid: np.ndarray,
               final: list[tuple[np.ndarray, np.ndarray, float]], size: float,
               max_cells: int = 4_000_000) -> tuple[Any, ...]:
        """Drop the parts (connected at this level, with the voxels kept whole before)
        that no camera sees changed, and relabel what stays by those parts."""
        from scipy import ndimage

        shape = tuple(int(v) for v in np.ceil((self.hi - self.lo) / size) + 1)
        if int(np.prod(shape)) > max_cells or not len(ijk):
            return ijk, inside, lab, final
        grid = np.zeros(shape, dtype=bool)
        grid[tuple(ijk.T)] = True
        for f_ijk, _, f_size in final:
            m = int(round(f_size / size))
            off = np.indices((m, m, m)).reshape(3, -1).T
            cells = (f_ijk[:, None, :] * m + off[None]).reshape(-1, 3)
            cells = cells[np.all(cells < shape, axis=1)]
            grid[tuple(cells.T)] = True
        labels, n = ndimage.label(grid, structure=np.ones((3, 3, 3)))
        good = np.zeros(n + 1, dtype=bool)
        good[labels[tuple(ijk[evid].T)]] = True
        good[0] = False
        new_lab = labels[tuple(ijk.T)]
        keep = good[new_lab]
        pruned = []
        for f_ijk, _, f_size in final:
            m = int(round(f_size / size))
            f_lab = labels[tuple(np.minimum(f_ijk * m, np.array(shape) - 1).T)]
            k = good[f_lab]
            pruned.append((f_ijk[k], f_lab[k], f_size))
        return ijk[keep], inside[keep], new_lab[keep], pruned

    def _in_domain(self, ijk: np.ndarray, size: float) -> np.ndarray:
        """Voxels that overlap the working volume (the grid's last row may stick out)."""
        return np.all(self.lo + ijk * size < self.hi, axis=1)

    def _solids(self, ijk: np.ndarray, size: float, inside: np.ndarray,
                known: Sequence[trimesh.Trimesh], moving: Sequence[trimesh.Trimesh], *,
                final: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Take out voxels inside known solids and within ``gap_mm`` of moving parts.

        Voxels that straddle a known surface become boundary voxels (split further)
        and stay at the final level (conservative); voxels that straddle the gap
        shell around a moving part are split, and go at the final level (the gap
        wins: an obstacle never comes within ``gap_mm`` of the probe).

        Returns
        -------
        ijk, inside : the voxels kept
        keep : ndarray, bool, over the input
        """
        from cmmvision.tracking.pointcloud import signed_distance_mm

        n = len(ijk)
        rad = size / 2 * _SQRT3
        remove = np.zeros(n, dtype=bool)
        inside = inside.copy()
        if n:
            pts = self.centres(ijk, size)
            for meshes, grow, is_moving in ((known, 0.0, False), (moving, self.gap_mm, True)):
                if not meshes:
                    continue
                lo = np.min([m.bounds[0] for m in meshes], axis=0) - rad - grow
                hi = np.max([m.bounds[1] for m in meshes], axis=0) + rad + grow
                near = np.nonzero(np.all((pts >= lo) & (pts <= hi), axis=1))[0]
                if not len(near):
                    continue
                sd = signed_distance_mm(meshes, pts[near])
                if is_moving:
                    gone = sd < (grow + rad if final else -rad)
                    straddle = ~gone & (sd < grow + rad)
                else:
                    gone = sd < -rad
                    straddle = ~gone & (sd < rad)
                remove[near[gone]] = True
                inside[near[straddle]] = False
        keep = ~remove
        return ijk[keep], inside[keep], keep

    def _volumes(self, parts: list[tuple[np.ndarray, np.ndarray, float]],
                 states: Sequence[_CamState], moving: Sequence[trimesh.Trimesh]
                 ) -> list[CarvedVolume]:
        """Each coarse component at the finest level: its connected parts (26-neighbours)
        that some camera sees changed, as closed meshes."""
        from scipy import ndimage

        fine = self.levels[-1]
        labels: list[int] = np.unique(np.concatenate([lab for _, lab, _ in parts])).tolist() \
            if parts else []
        out = []
        for label in labels:
            cells = []
            for ijk, lab, size in parts:
                sel = ijk[lab == label]
                if not len(sel):
                    continue
                m = int(round(size / fine))
                off = np.indices((m, m, m)).reshape(3, -1).T
                cells.append((sel[:, None, :] * m + off[None]).reshape(-1, 3))
            if not cells:
                continue
            c = np.concatenate(cells)
            base = c.min(axis=0)
            occ = np.zeros(tuple(c.max(axis=0) - base + 1), dtype=bool)
            occ[tuple((c - base).T)] = True
            comp, n_comp = ndimage.label(occ, structure=np.ones((3, 3, 3)))
            # the kept voxels at their own sizes (far fewer than the finest cells), each
            # in the part of its first cell
            vox = [(ijk[lab == label], size) for ijk, lab, size in parts]
            centres = np.concatenate([self.centres(v, sz) for v, sz in vox if len(v)])
            first = np.concatenate([v * int(round(sz / fine)) for v, sz in vox if len(v)])
            cell_comp = comp[tuple((first - base).T)]
            hits = []  # per camera: (block row, col) of each voxel, and whether changed
            for st in states:
                p = self._project(st.cam, centres)
                hh, ww = st.cam.changed.shape
                ok = p.valid & (p.bi >= 0) & (p.bj >= 0) & (p.bi < hh) & (p.bj < ww)
                bi = np.where(ok, p.bi, 0).astype(np.int64)
                bj = np.where(ok, p.bj, 0).astype(np.int64)
                hits.append((bi, bj, ok & st.cam.changed[bi, bj]))
            seen = np.zeros(n_comp + 1, dtype=bool)
            for _, _, hit in hits:
                seen[cell_comp[hit]] = True
            objects = ndimage.find_objects(comp)
            for k in np.nonzero(seen)[0]:
                if k == 0:
                    continue
                mine = cell_comp == k
                sl = objects[k - 1]
                lo_c = np.array([q.start for q in sl])
                sub = comp[sl] == k
                verts, faces, grown = voxel_mesh(sub, fine, self.lo + (base + lo_c) * fine)
                best = (0, (0, 0, 0, 0), "")
                n_cams = 0
                for st, (bi, bj, hit) in zip(states, hits, strict=True):
                    h_k = hit & mine
                    if not h_k.any():
                        continue
                    n_cams += 1
                    ww = st.cam.changed.shape[1]
                    blocks = np.unique(bi[h_k] * ww + bj[h_k])
                    f = st.cam.factor
                    px = len(blocks) * f * f
                    if px > best[0]:
                        rr, cc = np.divmod(blocks, ww)
                        best = (px, (int(cc.min()) * f, int(rr.min()) * f,
                                     (int(cc.max()) + 1) * f, (int(rr.max()) + 1) * f),
                                st.cam.key)
                box = np.vstack([verts.min(axis=0), verts.max(axis=0)])
                reach = self.gap_mm + 2.0 * fine
                near = any(np.all(m.bounds[0] - reach <= box[1]) and
                           np.all(box[0] <= m.bounds[1] + reach) for m in moving)
                out.append(CarvedVolume(verts, faces, float(grown.sum()) * fine**3, box,
                                        best[0], n_cams, best[1], best[2], near))
        out.sort(key=lambda v: -v.volume_mm3)
        return out


_WELL_COMPOSED_ROUNDS = 64
_OCTANTS = np.indices((2, 2, 2)).reshape(3, -1).T.astype(np.int64)


def well_composed(occ: np.ndarray) -> np.ndarray:
    """``occ`` with voxels added until no two occupied voxels meet only at an edge or a
    corner (so that its boundary is a 2-manifold); only ever adds voxels."""
    occ = np.pad(occ, 1)
    for _ in range(_WELL_COMPOSED_ROUNDS):
        add = np.zeros_like(occ)
        # edge-only contacts in each pair of axes: a, d set; b, c clear
        for ax0, ax1 in ((0, 1), (0, 2), (1, 2)):
            a = _sl(occ, ax0, 0, ax1, 0)
            b = _sl(occ, ax0, 1, ax1, 0)
            c = _sl(occ, ax0, 0, ax1, 1)
            d = _sl(occ, ax0, 1, ax1, 1)
            bad1 = a & d & ~b & ~c
            bad2 = b & c & ~a & ~d
            _sl(add, ax0, 1, ax1, 0)[...] |= bad1
            _sl(add, ax0, 0, ax1, 0)[...] |= bad2
        # corner-only contacts in a 2 x 2 x 2 cube
        cube = [occ[x:occ.shape[0] - 1 + x, y:occ.shape[1] - 1 + y, z:occ.shape[2] - 1 + z]
                for x in (0, 1) for y in (0, 1) for z in (0, 1)]
        count = sum(q.astype(np.int8) for q in cube)
        for k in range(4):
            p, q = cube[k], cube[7 - k]
            lone = p & q & (count == 2)
            x, y, z = (k >> 2) & 1, (k >> 1) & 1, k & 1
            # fill the neighbour of p along x
            tgt = add[1 - x:add.shape[0] - x, y:add.shape[1] - 1 + y, z:add.shape[2] - 1 + z]
            tgt |= lone
            # two opposite corners free, the other six set: fill corner k
            hole = ~p & ~q & (count == 6)
            add[x:add.shape[0] - 1 + x, y:add.shape[1] - 1 + y, z:add.shape[2] - 1 + z] |= hole
        add &= ~occ
        if not add.any():
            break
        occ = occ | add
    return occ[1:-1, 1:-1, 1:-1]


def _sl(a: np.ndarray, ax0: int, o0: int, ax1: int, o1: int) -> np.ndarray:
    idx: list[slice] = [slice(None)] * 3
    idx[ax0] = slice(o0, a.shape[ax0] - 1 + o0)
    idx[ax1] = slice(o1, a.shape[ax1] - 1 + o1)
    return a[tuple(idx)]


def voxel_mesh(occ: np.ndarray, size_mm: float, origin_mm: Any
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closed, manifold boundary mesh of a voxel set.

    The set is first made well-composed (:func:`well_composed`, which may add
    voxels); then every face between an occupied and a free voxel becomes two
    triangles, wound outward, on the shared lattice vertices.

    Parameters
    ----------
    occ : ndarray, shape (nx, ny, nz), bool
    size_mm : float
    origin_mm : array_like, shape (3,)
        The corner of voxel (0, 0, 0).

    Returns
    -------
    vertices_mm : ndarray, shape (V, 3)
    faces : ndarray, shape (F, 3), int64
    occ : ndarray
        The well-composed set the mesh bounds.
    """
    occ = well_composed(np.asarray(occ, dtype=bool))
    p = np.pad(occ, 1)
    shape = np.array(p.shape) + 1
    quads = []
    unit = np.eye(3, dtype=np.int64)
    for ax in range(3):
        a, b = [k for k in range(3) if k != ax]
        lo = np.take(p, range(0, p.shape[ax] - 1), axis=ax)
        hi = np.take(p, range(1, p.shape[ax]), axis=ax)
        for sign, mask in ((1, lo & ~hi), (-1, hi & ~lo)):
            cells = np.argwhere(mask)
            if not len(cells):
                continue
            base = cells.copy()
            base[:, ax] += 1  # the face plane between the two cells
            c0 = base
            c1 = base + unit[a]
            c2 = base + unit[a] + unit[b]
            c3 = base + unit[b]
            # (a, b, ax) right-handed when ax's cyclic order holds
            right = (a, b) == ((ax + 1) % 3, (ax + 2) % 3)
            if (sign > 0) == right:
                quads.append(np.stack([c0, c1, c2, c3], axis=1))
            else:
                quads.append(np.stack([c0, c3, c2, c1], axis=1))
    if not quads:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), occ
    q = np.concatenate(quads)  # (Q, 4, 3) lattice points of the padded grid
    flat = np.ravel_multi_index(q.reshape(-1, 3).T, tuple(shape))
    uniq, inv = np.unique(flat, return_inverse=True)
    qi = inv.reshape(-1, 4)
    faces = np.concatenate([qi[:, [0, 1, 2]], qi[:, [0, 2, 3]]])
    lattice = np.column_stack(np.unravel_index(uniq, tuple(shape)))
    verts = np.asarray(origin_mm, dtype=np.float64) + (lattice - 1) * float(size_mm)
    return verts, faces.astype(np.int64), occ


def evidence_stamp(meshes: Sequence[trimesh.Trimesh]) -> str:
    """A digest of meshes' bounds (the moving parts' positions)."""
    h = hashlib.blake2b(digest_size=12)
    for m in meshes:
        h.update(np.asarray(m.bounds, dtype=np.float64).tobytes())
    return h.hexdigest()
