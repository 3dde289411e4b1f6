"""Fiducial markers: detection, sub-pixel corners, poses, and hysteresis.

Pipeline for one frame:

1. :class:`MarkerDetector` finds ``cv2.aruco`` markers (one detector per
   dictionary in use), on the full frame or on regions of interest predicted
   from the last poses.
2. :func:`refine_many` measures the whole printed pattern.  A marker is a known
   planar pattern: besides the black square's four sides, every boundary
   between a black and a white cell is a known line segment of the marker plane
   (:func:`pattern_runs`, from the decoded id's bits).  The homography from the
   marker plane to the undistorted image (from cv2.aruco's corners, whose
   ``CORNER_REFINE_SUBPIX`` refinement is biased 0.15-0.2 px toward the inside of a
   blurred convex corner on a ~50 px marker) predicts each boundary; sub-pixel
   edge points are measured across it (the area estimator on intensity profiles,
   normalized between levels read symmetrically at the profile's two ends, so
   that neither blur nor pixel locking moves it; on profiles too short for the
   edge to settle at their ends, between the marker's black and white plateaus
   read at its cell centres), taken to normalized (undistorted)
   coordinates, and a new homography is fitted to all of them (points on known
   lines); a second pass centres every profile on its edge.  The corners are the
   homography's images of the square's corners (a few thousandths of a pixel
   on simulated frames), and the ~300-500 edge points are kept for the pose.
3. :func:`marker_pose` solves each marker's pose with ``cv2.solvePnP``
   (``SOLVEPNP_IPPE_SQUARE``) on the undistorted (normalized) corners: the start.
4. :func:`object_pose` turns that into the object's pose in CMM coordinates
   through the calibration (``object2cmm = camera2cmm @ marker2camera @
   object2marker``) and fits it by Gauss-Newton (analytic Jacobian) to all
   edge points: the image distances of the points to their projected pattern
   lines, weighted by the local contrast.  Many points on lines across the whole
   marker pin its scale, hence its depth, far better than four corners.  An
   object that rests on the table may only slide and turn on it: its pose is
   ``T(x, y, z0) Rz(yaw) R0`` about its nominal pose (z0, R0), and only (x, y,
   yaw) are fitted (a single camera is weak along its viewing ray, the table
   removes exactly that weakness).  The estimate carries its covariance
   (``sigma^2 (J^T W J)^-1``, sigma from the residuals).
5. :class:`PoseFilter` holds the reported pose so noise does not flicker the
   world: a new estimate replaces it when it moves more than a threshold, or
   when N consecutive estimates agree on a smaller but real change.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from cmmvision.camera import Camera
from cmmvision.frames import RigidTransform, relative_angle, rotvec_to_matrix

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

    ``(-s/2, s/2, 0), (s/2, s/2, 0), (s/2, -s/2, 0), (-s/2, -s/2, 0)`` (docs/formats/scene.md).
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
    edges : MarkerEdges or None
        Sub-pixel edge points of the whole pattern (set by refinement).
    """

    dictionary: str
    marker_id: int
    corners_px: np.ndarray
    normalized: np.ndarray | None = None
    edges: MarkerEdges | None = field(default=None, repr=False)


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


@functools.lru_cache(maxsize=512)
def marker_cells(dictionary: str, marker_id: int) -> np.ndarray:
    """The marker's cells, True where white, including the 1-cell black border.

    Returns
    -------
    ndarray, shape (n, n), bool
        ``n = markerSize + 2``; row 0 is the top of the printed marker (+y of the
        marker frame), column 0 its left (-x).  Read-only (cached).

    Raises
    ------
    ValueError
        Unknown dictionary, or an id the dictionary does not have.
    """
    d = aruco_dictionary(dictionary)
    if not 0 <= int(marker_id) < int(d.bytesList.shape[0]):
        raise ValueError(f"marker id {marker_id} is not in {dictionary}")
    n = int(d.markerSize) + 2
    cells = cv2.aruco.generateImageMarker(d, int(marker_id), n, borderBits=1) > 127
    cells.setflags(write=False)
    return cells


@dataclass(frozen=True)
class PatternRuns:
    """The straight black/white boundaries of a marker's printed pattern.

    A marker of ``n x n`` cells (border included, a white quiet zone around it)
    is a known planar pattern: every boundary between a black and a white cell
    (and between the black border and the quiet zone) is a known line segment.
    Collinear neighbouring unit boundaries of the same polarity are merged into
    one run.  Coordinates are *unit* marker coordinates: the marker frame divided
    by the black square's edge length, so the square is ``[-1/2, 1/2]^2``.

    Attributes
    ----------
    start, end : ndarray, shape (K, 2)
        Run end points, unit coordinates.
    normal : ndarray, shape (K, 2)
        Unit normal in the marker plane, from the black side to the white side.
    outer : ndarray, shape (K,), int
        Which side of the black square the run is (0..3: side k joins corner k and
        k + 1 in cv2.aruco's order), -1 for an inner boundary.
    cells : int
        ``n``.
    """

    start: np.ndarray
    end: np.ndarray
    normal: np.ndarray
    outer: np.ndarray
    cells: int

    @property
    def lines(self) -> np.ndarray:
        """Homogeneous lines ``(a, b, c)``, ``a x + b y + c = 0``, unit coords, shape (K, 3)."""
        return np.column_stack([self.normal, -np.sum(self.normal * self.start, axis=1)])


@functools.lru_cache(maxsize=512)
def pattern_runs(dictionary: str, marker_id: int) -> PatternRuns:
    """The boundary runs of one marker (:class:`PatternRuns`; cached)."""
    cells = marker_cells(dictionary, marker_id)
    n = cells.shape[0]
    ext = np.pad(cells, 1, constant_values=True)  # the white quiet zone around it
    start, end, normal, outer = [], [], [], []

    def runs(flags: np.ndarray, pol: np.ndarray) -> list[tuple[int, int, bool]]:
        out, k = [], 0
        while k < len(flags):
            if not flags[k]:
                k += 1
                continue
            j = k
            while j + 1 < len(flags) and flags[j + 1] and pol[j + 1] == pol[k]:
                j += 1
            out.append((k, j, bool(pol[k])))
            k = j + 1
        return out

    for i in range(1, n + 2):  # horizontal boundary between ext rows i-1 and i
        y = 0.5 - (i - 1) / n
        below = ext[i, 1 : n + 1]
        for k, j, white_below in runs(ext[i - 1, 1 : n + 1] != below, below):
            start.append((-0.5 + k / n, y))
            end.append((-0.5 + (j + 1) / n, y))
            normal.append((0.0, -1.0) if white_below else (0.0, 1.0))
            outer.append(0 if i == 1 else 2 if i == n + 1 else -1)
    for j in range(1, n + 2):  # vertical boundary between ext columns j-1 and j
        x = -0.5 + (j - 1) / n
        right = ext[1 : n + 1, j]
        for k, i, white_right in runs(ext[1 : n + 1, j - 1] != right, right):
            start.append((x, 0.5 - k / n))
            end.append((x, 0.5 - (i + 1) / n))
            normal.append((1.0, 0.0) if white_right else (-1.0, 0.0))
            outer.append(3 if j == 1 else 1 if j == n + 1 else -1)
    pr = PatternRuns(np.array(start), np.array(end), np.array(normal),
                     np.array(outer, dtype=np.int64), n)
    for a in (pr.start, pr.end, pr.normal, pr.outer):
        a.setflags(write=False)
    return pr


@dataclass(frozen=True)
class MarkerEdges:
    """Sub-pixel edge points of a marker's pattern, each on a known run.

    Attributes
    ----------
    normalized : ndarray, shape (N, 2)
        Edge points undistorted to normalized coordinates.
    run : ndarray, shape (N,), int
        The run (index into ``runs``) each point lies on.
    weight : ndarray, shape (N,)
        Relative inverse variance (the square of the local black/white contrast,
        normalized to mean 1): the area estimator's noise is inversely proportional
        to the contrast.
    runs : PatternRuns
    """

    normalized: np.ndarray
    run: np.ndarray
    weight: np.ndarray
    runs: PatternRuns


_UNIT_CORNERS = _HALF_CORNERS[:, :2] / 2.0


def _homogeneous_apply(h: np.ndarray, unit: np.ndarray) -> np.ndarray:
    """``h[i] @ (x, y, 1)`` dehomogenized, row by row: shapes (N, 3, 3), (N, 2) -> (N, 2)."""
    q = np.einsum("nij,nj->ni", h[:, :, :2], unit) + h[:, :, 2]
    return q[:, :2] / q[:, 2:3]


@dataclass
class _Samples:
    """Profile positions of a batch of markers (all arrays per sample, grouped by marker)."""

    marker: np.ndarray  # (N,) index into the batch
    run: np.ndarray  # (N,) run of that marker's pattern
    base_px: np.ndarray  # (N, 2) predicted edge point, captured px
    base_n: np.ndarray  # (N, 2) the same, normalized
    normal_px: np.ndarray  # (N, 2) unit image direction across the edge, black to white
    dn_dpx: np.ndarray  # (N, 2) normalized displacement per px along normal_px
    half_px: np.ndarray  # (N,) half window along normal_px, px


def _sample_positions(homs: np.ndarray, runs: Sequence[PatternRuns], camera: Camera,
                      spacing_px: float, margin_px: float) -> _Samples:
    """Where to measure the edges of each marker of a batch (see :func:`_measure`).

    Each sample's predicted edge point is projected exactly; the profile direction,
    its normalized-coordinate scale and the window width come from the run's middle
    (they vary slowly along a run, and a slightly oblique profile still crosses the
    edge where it measures it).
    """
    marker, run, u, first_run = [], [], [], []
    n_runs = 0
    corners = camera.distort_normalized(_homogeneous_apply(
        np.repeat(homs, 4, axis=0), np.tile(_UNIT_CORNERS, (len(homs), 1)))).reshape(-1, 4, 2)
    for i, r in enumerate(runs):
        first_run.append(n_runs)
        n_runs += len(r.start)
        side_px = float(np.mean(np.linalg.norm(corners[i] - np.roll(corners[i], -1, axis=0),
                                               axis=1)))
        if not np.isfinite(side_px) or side_px < 8:
            continue
        length = np.linalg.norm(r.end - r.start, axis=1)
        usable = length * side_px - 2 * margin_px
        count = np.where(usable >= 0, np.floor(usable / spacing_px).astype(np.int64) + 1, 0)
        k_run = np.repeat(np.arange(len(length)), count)
        first = np.cumsum(count) - count
        k = np.arange(len(k_run)) - first[k_run]
        along = 0.5 * length[k_run] + (k - 0.5 * (count[k_run] - 1)) * spacing_px / side_px
        d = (r.end - r.start) / length[:, None]
        marker.append(np.full(len(k_run), i))
        run.append(k_run)
        u.append(r.start[k_run] + along[:, None] * d[k_run])
    if not marker:
        z = np.zeros((0, 2))
        return _Samples(np.zeros(0, np.int64), np.zeros(0, np.int64), z, z, z, z, np.zeros(0))
    mk, k_run, uu = np.concatenate(marker), np.concatenate(run), np.concatenate(u)
    # per run: its middle, a point just across it (toward white) and the cell centres
    # on both sides (half a cell away): the window must stay inside the two cells
    rm = np.repeat(np.arange(len(runs)), [len(r.start) for r in runs])
    mid = np.concatenate([0.5 * (r.start + r.end) for r in runs])
    nu = np.concatenate([r.normal for r in runs])
    hc = np.concatenate([np.full(len(r.start), 0.5 / r.cells) for r in runs])[:, None]
    m, k = len(mk), len(rm)
    norm = _homogeneous_apply(
        np.concatenate([homs[mk], homs[rm], homs[rm], homs[rm], homs[rm]]),
        np.concatenate([uu, mid, mid + 0.02 * hc * nu, mid - hc * nu, mid + hc * nu]))
    px = camera.distort_normalized(norm)
    base = px[:m]
    mid_px, ahead, black_c, white_c = (px[m + j * k : m + (j + 1) * k] for j in range(4))
    step = ahead - mid_px
    step_len = np.linalg.norm(step, axis=1)
    nrm = step / step_len[:, None]
    reach = np.minimum(np.abs(np.sum((black_c - mid_px) * nrm, axis=1)),
                       np.abs(np.sum((white_c - mid_px) * nrm, axis=1)))
    dn = (norm[m + k : m + 2 * k] - norm[m : m + k]) / step_len[:, None]
    g = np.asarray(first_run)[mk] + k_run  # global run index of each sample
    return _Samples(mk, k_run, base, norm[:m], nrm[g], dn[g], 0.9 * reach[g])


def _cell_levels(img: np.ndarray, homs: np.ndarray, runs: Sequence[PatternRuns],
                 cells: Sequence[np.ndarray], camera: Camera, need: np.ndarray) -> np.ndarray:
    """Black and white levels of each marker of a batch, as affine functions of the pixel.

    The printed pattern has two inks, so on a planar marker under smooth light the
    black level and the white level are each a slowly varying function of the image
    position.  Both are read at the centres of the marker's cells (half a cell from
    every boundary, where the blurred edges have settled: the known pattern says
    which are black and which are white) and fitted by least squares with
    ``level(x, y) = c0 + c1 (x - x_m) + c2 (y - y_m)`` about the marker's centre
    ``(x_m, y_m)`` (a constant when a colour has fewer than 6 cells); centres more
    than 4 robust sigmas (and 8 grey levels) off the first fit (occluded cells) are
    dropped and the fit repeated.  These are the plateaus themselves, which the
    ends of a profile only ~2 px long are not (see :func:`_measure`).  Their noise
    is common to all of a marker's edges, though (a level off by ``d`` of the
    contrast moves every edge by ``~d h`` toward one colour: a scale change), so
    :func:`_measure` uses them only where the profile is that short.

    Parameters
    ----------
    need : ndarray, shape (M,), bool
        The markers to measure (the others get NaN).

    Returns
    -------
    ndarray, shape (M, 2, 5)
        Per marker, for black (0) and white (1): ``(c0, c1, c2, x_m, y_m)``; NaN
        when a colour has fewer than 3 usable cells or the marker is not in the image.
    """
    out = np.full((len(runs), 2, 5), np.nan)
    hh, ww = img.shape
    for i, (r, white) in enumerate(zip(runs, cells)):
        if not need[i]:
            continue
        n = r.cells
        c = (np.arange(n) + 0.5) / n
        ux, uy = np.meshgrid(-0.5 + c, 0.5 - c)  # row 0 is +y, column 0 is -x
        unit = np.column_stack([ux.ravel(), uy.ravel()])
        px = camera.distort_normalized(_homogeneous_apply(
            np.broadcast_to(homs[i], (len(unit), 3, 3)), unit))
        inside = (np.all(np.isfinite(px), axis=1) & (px[:, 0] >= 0) & (px[:, 1] >= 0)
                  & (px[:, 0] <= ww - 1) & (px[:, 1] <= hh - 1))
        if inside.sum() < 6:
            continue
        x0, y0 = np.floor(px[inside].min(axis=0)).astype(int)
        x1, y1 = np.ceil(px[inside].max(axis=0)).astype(int) + 2
        rel = (px - (x0, y0)).astype(np.float32)
        v = cv2.remap(img[y0:y1, x0:x1].astype(np.float32), rel[:, 0:1], rel[:, 1:2],
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel().astype(np.float64)
        centre = px[inside].mean(axis=0)
        for colour in (0, 1):
            sel = inside & (white.ravel() == bool(colour))
            if sel.sum() < 3:
                continue
            a = np.column_stack([np.ones(int(sel.sum())), px[sel] - centre])
            if len(a) < 6:
                a = a[:, :1]
            y = v[sel]
            keep = np.ones(len(y), dtype=bool)
            for _ in range(2):
                coef = np.linalg.lstsq(a[keep], y[keep], rcond=None)[0]
                res = y - a @ coef
                mad = 1.4826 * float(np.median(np.abs(res[keep])))
                keep = np.abs(res) <= max(4.0 * mad, 8.0)
                if keep.sum() < a.shape[1] + 2:
                    break
            out[i, colour, : len(coef)] = coef
            out[i, colour, len(coef) : 3] = 0.0
            out[i, colour, 3:] = centre
    return out


def _level_at(levels: np.ndarray, marker: np.ndarray, px: np.ndarray) -> np.ndarray:
    """The affine levels of :func:`_cell_levels` (shape (M, 5)) at pixels ``px`` of markers."""
    c = levels[marker]
    return c[:, 0] + c[:, 1] * (px[:, 0] - c[:, 3]) + c[:, 2] * (px[:, 1] - c[:, 4])


def _measure(img: np.ndarray, s: _Samples, samples: int, levels: int,
             plateaus: np.ndarray | None = None, plateau_below_px: float = 0.0
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edge offsets along the profiles of :func:`_sample_positions`.

    Across each predicted edge point an intensity profile of ``samples`` values over
    ``[-h, h]`` (``h`` = 0.45 cell along the image normal, so the profile stays inside
    the two cells the edge separates) is sampled with ``cv2.remap`` (bilinear, on a
    float crop around each marker), and the edge put where its integral says (the
    area estimator): with the profile normalized between the black level ``b`` and
    the white level ``w``, ``q(s) = (I(s) - b) / (w - b)``, an edge at ``e`` has
    ``e = h - integral_{-h}^{h} q ds`` (trapezoid rule) whatever the blur, and none of
    the pixel locking of a threshold crossing.  ``b`` and ``w`` are the means of the
    ``levels`` outermost samples at each end: the blurred transition pulls them toward
    each other by the same amount on both sides when the window is centred on the edge,
    which cancels (a window off-centre by 0.2 px with levels averaged over its outer
    thirds moved the edges inward by ~0.01 px: 0.3 mm of depth at 0.8 m; levels from
    each profile's own two cell centres are pulled by neighbouring cells unevenly, which
    moved them outward on small markers).  That cancellation needs ends where the edge
    has settled: on a short window (``h`` below ``plateau_below_px``: a far,
    foreshortened marker whose cells are ~4.6 px tall has ``h`` ~2 px, against a blurred
    edge that spans ~+-1.5 px) the ends are still in the transition, sampled at the
    edge's sub-pixel phase, which moved whole axis-aligned edges by a phase-dependent
    0.01-0.02 px (0.03 mm, 0.015 deg on the demo's sticker); there ``b`` and ``w`` are
    the marker's plateaus read at its cell centres (``plateaus``, from
    :func:`_cell_levels`) instead.  ``q`` is not clipped, so zero-mean noise stays
    zero-mean.

    Returns
    -------
    offset_px : ndarray, shape (N,)
        Edge position along ``normal_px`` from ``base_px``.
    contrast : ndarray, shape (N,)
        ``w - b``, grey levels.
    ok : ndarray, shape (N,), bool
        Contrast above 20 grey levels and the edge inside the middle half of its window.
    """
    n_pts = len(s.marker)
    offs = np.linspace(-1.0, 1.0, samples)[None, :] * s.half_px[:, None]
    pts = s.base_px[:, None, :] + offs[:, :, None] * s.normal_px[:, None, :]
    prof = np.full((n_pts, samples), np.nan)
    hh, ww = img.shape
    bounds = np.flatnonzero(np.diff(s.marker)) + 1
    for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, n_pts]):
        p = pts[lo:hi].reshape(-1, 2)
        if not np.all(np.isfinite(p)):
            continue
        x0 = max(int(np.floor(p[:, 0].min())) - 2, 0)
        y0 = max(int(np.floor(p[:, 1].min())) - 2, 0)
        x1 = min(int(np.ceil(p[:, 0].max())) + 3, ww)
        y1 = min(int(np.ceil(p[:, 1].max())) + 3, hh)
        if x1 - x0 < 4 or y1 - y0 < 4:
            continue
        crop = img[y0:y1, x0:x1].astype(np.float32)
        rel = (p - (x0, y0)).astype(np.float32)
        prof[lo:hi] = cv2.remap(crop, rel[:, 0:1], rel[:, 1:2], cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE).reshape(hi - lo, samples)
    dark = prof[:, :levels].mean(axis=1)
    bright = prof[:, -levels:].mean(axis=1)
    if plateaus is not None:
        b = _level_at(plateaus[:, 0], s.marker, s.base_px)
        w = _level_at(plateaus[:, 1], s.marker, s.base_px)
        known = np.isfinite(b) & np.isfinite(w) & (s.half_px < plateau_below_px)
        dark = np.where(known, b, dark)
        bright = np.where(known, w, bright)
    contrast = bright - dark
    with np.errstate(divide="ignore", invalid="ignore"):
        q = (prof - dark[:, None]) / contrast[:, None]
        step = 2.0 * s.half_px / (samples - 1)
        e = s.half_px - step * (q.sum(axis=1) - 0.5 * (q[:, 0] + q[:, -1]))
        ok = (contrast > 20.0) & np.isfinite(e) & (np.abs(e) < 0.5 * s.half_px)
    return e, contrast, ok


def _fit_homography(points_n: np.ndarray, lines: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Homography (unit marker coords -> normalized image) from points on known lines.

    A point ``m`` (homogeneous, normalized image) on the model line ``L`` (homogeneous,
    unit marker coordinates) satisfies ``L^T G m = 0`` with ``G = H^-1``: linear in
    the nine entries of ``G`` (``kron(L, m) . vec(G) = 0``), solved in the weighted
    least-squares sense (the least eigenvector of ``A^T W A``).  The algebraic residual
    is the point's distance to the line in the marker plane (up to the local scale of
    ``G m``), a close stand-in for the geometric one on a marker this small; it
    serves to centre the next profile windows and to give the corners, the pose fit
    is geometric.
    """
    m = np.column_stack([points_n, np.ones(len(points_n))])
    a = (lines[:, :, None] * m[:, None, :]).reshape(len(m), 9)
    # the right singular vector of the smallest singular value of sqrt(w) a:
    # the eigenvector of a^T W a with the smallest eigenvalue (entries are O(1))
    _, vec = np.linalg.eigh((a * weight[:, None]).T @ a)
    hom = np.linalg.inv(vec[:, 0].reshape(3, 3))
    return hom / hom[2, 2]


def refine_many(
    image: np.ndarray, detections: Sequence[MarkerDetection], camera: Camera, *,
    passes: int = 2, spacing_px: float = 1.0, margin_px: float = 2.0, samples: int = 13,
    levels: int = 2, min_side_points: int = 4, plateau_below_px: float = 2.5,
) -> list[MarkerDetection]:
    """Sub-pixel edges of the markers' whole patterns, and corners from them.

    Every black/white boundary of a marker's known pattern (:func:`pattern_runs`) is
    predicted in the image by the homography from the marker plane to the normalized
    image (first from cv2.aruco's corners, then from the previous pass); edge points
    are measured across it every ``spacing_px`` except ``margin_px`` at its ends,
    where a crossing boundary's blur reaches in (``_measure``: the area estimator),
    taken to normalized coordinates (the offset along the profile through the local
    derivative of the undistortion, exact to second order in an offset of a tenth of
    a pixel), and a new homography is fitted to all of them (points on known lines,
    ``_fit_homography``).  The second pass centres each profile window on its edge,
    which the level estimate needs.  The corners are the last homography's images of
    the black square's corners; the edge points are kept (``MarkerDetection.edges``)
    for the geometric pose fit of :func:`object_pose`.  All markers of a frame are
    measured together (one projection call per pass).

    Parameters
    ----------
    image : ndarray, shape (H, W), uint8
    detections : sequence of MarkerDetection
        With approximate corners (a pixel or so).
    camera : Camera
    passes : int
        Measure-and-fit passes.
    spacing_px, margin_px : float
        Edge points every ``spacing_px`` along a run, none within ``margin_px`` of
        its ends.
    samples, levels : int
        Samples per profile, and how many at each end give the black and white levels.
    plateau_below_px : float
        Profiles with a half window shorter than this take the marker's black and
        white levels from its cell centres instead (``_measure``; 0: never).
    min_side_points : int
        Fewest edge points on each side of the black square.

    Returns
    -------
    list of MarkerDetection
        Refined ``corners_px``, ``normalized`` and ``edges``; a detection with fewer
        than ``min_side_points`` edge points on some side of its square, or whose
        corners would move by more than 3 px, comes back with its own corners,
        ``normalized`` from their plain undistortion and no ``edges``.
    """
    img = _as_grey(image)
    plain = (camera.undistort_points(np.vstack([d.corners_px for d in detections]))
             .reshape(-1, 4, 2) if detections else np.zeros((0, 4, 2)))
    out = [MarkerDetection(d.dictionary, d.marker_id, d.corners_px, n)
           for d, n in zip(detections, plain)]
    live = [i for i, d in enumerate(out)
            if d.normalized is not None and np.all(np.isfinite(d.normalized))]
    homs = {i: cv2.getPerspectiveTransform(_UNIT_CORNERS.astype(np.float32),
                                           np.asarray(out[i].normalized, dtype=np.float32)
                                           ).astype(np.float64) for i in live}
    runs = {i: pattern_runs(out[i].dictionary, out[i].marker_id) for i in live}
    edges: dict[int, MarkerEdges] = {}
    n_pass = max(1, int(passes))
    for p in range(n_pass):
        if not live:
            break
        # the passes before the last only centre the windows: half the points
        s = _sample_positions(np.stack([homs[i] for i in live]), [runs[i] for i in live],
                              camera, spacing_px * (1 if p == n_pass - 1 else 2), margin_px)
        short = np.bincount(s.marker[s.half_px < plateau_below_px], minlength=len(live)) > 0
        plateaus = (_cell_levels(img, np.stack([homs[i] for i in live]),
                                 [runs[i] for i in live],
                                 [marker_cells(out[i].dictionary, out[i].marker_id)
                                  for i in live], camera, short) if short.any() else None)
        e, contrast, ok = _measure(img, s, samples, levels, plateaus, plateau_below_px)
        pts_n = s.base_n + e[:, None] * s.dn_dpx
        still = []
        for j, i in enumerate(live):
            sel = ok & (s.marker == j)
            r = runs[i]
            side = r.outer[s.run[sel]]
            if np.bincount(side[side >= 0], minlength=4).min() < min_side_points:
                edges.pop(i, None)
                continue
            w = contrast[sel] ** 2
            edges[i] = MarkerEdges(pts_n[sel], s.run[sel], w / w.mean(), r)
            homs[i] = _fit_homography(edges[i].normalized, r.lines[edges[i].run],
                                      edges[i].weight)
            still.append(i)
        live = still
    for i in live:
        d = out[i]
        q = np.column_stack([_UNIT_CORNERS, np.ones(4)]) @ homs[i].T
        corners_n = q[:, :2] / q[:, 2:3]
        px = camera.distort_normalized(corners_n)
        if np.max(np.linalg.norm(px - d.corners_px, axis=1)) <= 3.0:
            out[i] = MarkerDetection(d.dictionary, d.marker_id, px, corners_n, edges[i])
    return out


def refine_corners(image: np.ndarray, detection: MarkerDetection, camera: Camera,
                   **kwargs: Any) -> MarkerDetection:
    """Sub-pixel corners and pattern edges of one marker; see :func:`refine_many`."""
    return refine_many(image, [detection], camera, **kwargs)[0]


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


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` over the last axis with broadcasting (np.cross without its axis shuffling)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


@dataclass(frozen=True)
class _Observations:
    """Image points on model lines: what the pose fit matches."""

    points: np.ndarray  # (N, 2) normalized image coordinates
    line: np.ndarray  # (N,) index of the model segment each point lies on
    a_obj: np.ndarray  # (K, 3) segment end points in the object frame, mm
    b_obj: np.ndarray  # (K, 3)
    weight: np.ndarray  # (N,) relative inverse variance, mean 1


def _observations(detection: MarkerDetection, spec: MarkerSpec,
                  camera: Camera) -> _Observations:
    """The pattern's edge points on their runs, or else the 4 corners each on its 2 sides."""
    s = float(spec.size_mm)
    e = detection.edges
    if e is not None:
        a = np.column_stack([e.runs.start * s, np.zeros(len(e.runs.start))])
        b = np.column_stack([e.runs.end * s, np.zeros(len(e.runs.end))])
        return _Observations(e.normalized, e.run, spec.marker2object.apply(a),
                             spec.marker2object.apply(b), e.weight)
    corners = spec.marker2object.apply(marker_corners_local(s))
    n = _normalized(detection, camera)
    # corner k is on side k-1 (corners k-1, k) and side k (corners k, k+1)
    line = np.array([3, 0, 0, 1, 1, 2, 2, 3])
    return _Observations(np.repeat(n, 2, axis=0), line, corners, np.roll(corners, -1, axis=0),
                         np.ones(8))



def _pose_step(rot: np.ndarray, pos: np.ndarray, info: np.ndarray, grad: np.ndarray,
               cols: Any) -> tuple[np.ndarray, np.ndarray, bool]:
    """One Gauss-Newton step of a marker pose over the free columns ``cols`` (translation
    mm, then rotation vector rad): the new rotation and position, and whether the step was
    below 1e-4 mm and 1e-7 rad (converged)."""
    delta = np.linalg.solve(info, -grad)
    step = np.zeros(6)
    step[cols] = delta
    rot = rotvec_to_matrix(step[3:]) @ rot
    pos = pos + step[:3]
    return rot, pos, bool(np.abs(step[:3]).max() < 1e-4 and np.abs(step[3:]).max() < 1e-7)

def _image_lines(obs: _Observations, rot: np.ndarray, pos: np.ndarray,
                 cmm2camera: RigidTransform) -> tuple[np.ndarray, np.ndarray]:
    """The model segments' image lines, scaled to give distances, and their Jacobian.

    A segment with end points ``A, B`` (object frame) lies at ``a = R_c (R A + p) + T_c``
    and ``b`` likewise in the camera frame; its image is the line ``l = a x b``
    (homogeneous, normalized coordinates: a perspective camera maps a line to a
    line, and undistorted points are in that ideal image).  Scaled to
    ``n = l / |(l_0, l_1)|``, a point ``m = (x, y, 1)`` is at ``d = n . m`` from it
    (``f d`` pixels of the mean focal length).  The pose is perturbed in the CMM
    frame about the object's origin, ``R <- exp([w]_x) R``, ``p <- p + delta``, so
    ``da = R_c (delta + w x R A)``, ``dl = da x b + a x db`` and
    ``dn = dl / |l_xy| - l (l_xy . dl_xy) / |l_xy|^3``.

    Returns
    -------
    n : ndarray, shape (K, 3)
    dn : ndarray, shape (K, 6, 3)
        Derivatives along ``(delta_x, delta_y, delta_z, w_x, w_y, w_z)`` (mm, rad).
    """
    r_c, t_c = cmm2camera.rotation, cmm2camera.translation
    ua = obs.a_obj @ rot.T
    ub = obs.b_obj @ rot.T
    a = (ua + pos) @ r_c.T + t_c
    b = (ub + pos) @ r_c.T + t_c
    # d(point)/d(param) as (K, 6, 3): rows delta_j -> R_c e_j, w_j -> R_c (e_j x R A)
    eye = np.eye(3)
    da = np.concatenate([np.broadcast_to(r_c.T, (len(a), 3, 3)),
                         _cross(eye[None], ua[:, None, :]) @ r_c.T], axis=1)
    db = np.concatenate([np.broadcast_to(r_c.T, (len(b), 3, 3)),
                         _cross(eye[None], ub[:, None, :]) @ r_c.T], axis=1)
    lines = _cross(a, b)
    dl = _cross(da, b[:, None, :]) + _cross(a[:, None, :], db)  # (K, 6, 3)
    den = np.hypot(lines[:, 0], lines[:, 1])
    dden = (lines[:, None, 0] * dl[:, :, 0] + lines[:, None, 1] * dl[:, :, 1]) / den[:, None]
    n = lines / den[:, None]
    dn = dl / den[:, None, None] - n[:, None, :] * (dden / den[:, None])[:, :, None]
    return n, dn


def _scatter(obs: _Observations, weight: np.ndarray) -> np.ndarray:
    """Per segment ``S_k = sum_i w_i m_i m_i^T`` over its points, shape (K, 3, 3).

    The weighted sum of squared distances of a segment's points to a line ``n`` is
    ``n^T S_k n``, so Gauss-Newton needs only these 3 x 3 moments, not the points.
    """
    m = np.column_stack([obs.points, np.ones(len(obs.points))])
    outer = (weight[:, None, None] * m[:, :, None] * m[:, None, :]).reshape(-1, 9)
    k = len(obs.a_obj)
    sums = np.stack([np.bincount(obs.line, outer[:, j], minlength=k) for j in range(9)], axis=1)
    return sums.reshape(k, 3, 3)


@dataclass(frozen=True)
class PoseEstimate:
    """An object's pose from one frame.

    Attributes
    ----------
    object2cmm : RigidTransform
    rms_px : float
        RMS residual of the fit, px: edge points to their projected pattern lines
        (or the corners to their sides when only the corners were available).
    dof : int
        6, or 3 for a table-constrained solve.
    covariance : ndarray, shape (6, 6)
        Of the pose's perturbation in the CMM frame about the object's origin,
        ``(dx, dy, dz)`` mm and ``(wx, wy, wz)`` rad (``R <- exp([w]_x) R``):
        ``sigma^2 (J^T W J)^-1`` from the fit's Jacobian, with the edge noise
        ``sigma`` estimated from the weighted residuals.  Rows and columns of the
        parameters a table-resting object does not have are zero.  It describes
        the image noise only, not systematic errors (calibration, print, blur
        asymmetry), and edge-point errors that are correlated along an edge
        (aliasing) make it optimistic: see the README for its check against scatter.
    sigma_px : float
        The estimated edge-point noise (weighted RMS with the dof subtracted), px.
    points : int
        Edge points (or corner residual pairs) the fit used.
    """

    object2cmm: RigidTransform
    rms_px: float
    dof: int
    covariance: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    sigma_px: float = float("nan")
    points: int = 0

    @property
    def std_mm(self) -> np.ndarray:
        """Standard deviations of the object origin's x, y, z (CMM frame), mm."""
        return np.sqrt(np.diag(self.covariance)[:3])

    @property
    def std_deg(self) -> np.ndarray:
        """Standard deviations of the small rotations about the CMM axes, deg."""
        return np.degrees(np.sqrt(np.diag(self.covariance)[3:]))


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_TABLE_COLUMNS = np.array([0, 1, 5])  # dx, dy, wz
_ALL_COLUMNS = np.arange(6)


def object_pose(
    detection: MarkerDetection,
    spec: MarkerSpec,
    camera: Camera,
    cmm2camera: RigidTransform,
    nominal_object2cmm: RigidTransform,
    *,
    iterations: int = 10,
    outlier_sigma: float = 4.0,
) -> PoseEstimate:
    """The object's pose in CMM coordinates from its marker.

    The start is IPPE on the corners (:func:`marker_pose`), through the calibration
    (``object2cmm = camera2cmm @ marker2camera @ object2marker``).  The pose is then
    fitted by Gauss-Newton to every edge point of the marker's pattern that
    :func:`refine_many` measured (``MarkerDetection.edges``): the weighted sum of
    squared image distances of the points to their projected pattern lines
    (``_image_lines``, analytic Jacobian; the points enter through their per-segment
    moments, ``_scatter``), over all six parameters, or for an
    object that rests on the table over (x, y, yaw) only: its pose is
    ``T(x, y, z0) Rz(yaw) R0`` with the nominal pose's z0 and R0 (a single camera is
    weak along its viewing ray; the table removes exactly that weakness).  Points
    more than ``outlier_sigma`` estimated sigmas (and 0.3 px) off after the first
    convergence are dropped and the fit repeated once.  A detection without edge
    points uses its 4 corners, each as a point on its two sides.

    Parameters
    ----------
    detection : MarkerDetection
        The object's marker, refined (with ``edges``) or not.
    spec : MarkerSpec
    camera : Camera
    cmm2camera : RigidTransform
        The calibration, ``X_cam = R @ X_cmm + T``.
    nominal_object2cmm : RigidTransform
        The scene file's pose: it fixes z, roll and pitch of an object that rests on
        the table.
    iterations : int
        Gauss-Newton iterations (per round).
    outlier_sigma : float
        Rejection threshold.

    Returns
    -------
    PoseEstimate
    """
    m2c, _ = marker_pose(detection, spec.size_mm, camera)
    free = cmm2camera.inverse() @ m2c @ spec.marker2object.inverse()
    rot, pos = free.rotation, free.translation.copy()
    cols = _ALL_COLUMNS
    if spec.rests_on_table:
        r0 = nominal_object2cmm.rotation
        m = rot @ r0.T
        rot = _rz(float(np.arctan2(m[1, 0], m[0, 0]))) @ r0
        pos[2] = float(nominal_object2cmm.translation[2])
        cols = _TABLE_COLUMNS
    obs = _observations(detection, spec, camera)
    f = camera.focal_px
    m_pts = np.column_stack([obs.points, np.ones(len(obs.points))])
    keep = np.ones(len(obs.points), dtype=bool)
    for round_ in range(2):
        w = obs.weight * keep
        moments = _scatter(obs, w)
        for _ in range(iterations):
            n, dn = _image_lines(obs, rot, pos, cmm2camera)
            dn = dn[:, cols]
            dn_s = dn @ moments  # (K, c, 3)
            grad = np.tensordot(dn_s, n, axes=([0, 2], [0, 1]))
            info = np.tensordot(dn_s, dn, axes=([0, 2], [0, 2]))
            rot, pos, converged = _pose_step(rot, pos, info, grad, cols)
            if converged:
                break
        n, dn = _image_lines(obs, rot, pos, cmm2camera)
        res = f * np.sum(n[obs.line] * m_pts, axis=1)  # px
        dof_left = max(int(keep.sum()) - len(cols), 1)
        sigma = float(np.sqrt(np.sum(w * res**2) / dof_left))
        if round_ == 1 or detection.edges is None:
            break
        bad = keep & (np.abs(res) * np.sqrt(obs.weight) > max(outlier_sigma * sigma, 0.3))
        if not bad.any():
            break
        keep &= ~bad
    dn = dn[:, cols]
    info = f**2 * np.tensordot(dn @ moments, dn, axes=([0, 2], [0, 2]))
    cov = np.zeros((6, 6))
    cov[np.ix_(cols, cols)] = sigma**2 * np.linalg.pinv(info)
    rms = float(np.sqrt(np.mean(res[keep] ** 2)))
    return PoseEstimate(RigidTransform(rot, pos), rms, len(cols), cov, sigma, int(keep.sum()))


def pose_deviation(a: RigidTransform, b: RigidTransform) -> tuple[float, float]:
    """Translation distance (mm) and rotation angle (deg) between two poses."""
    d_mm = float(np.linalg.norm(a.translation - b.translation))
    return d_mm, math.degrees(relative_angle(a.rotation, b.rotation))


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


def deviation_text(name: str, translation_mm: Any, deviation_mm: float | None,
                   deviation_deg: float | None) -> str:
    """The one sentence for where a tracked object is and how far it moved (events of
    the monitor and of ``track --rerun``): its origin, then the largest displacement of
    any of its points (:func:`object_deviation`) and the angle it turned."""
    x, y, z = (float(v) for v in translation_mm)
    return (f"{name} at ({x:.1f}, {y:.1f}, {z:.1f}) mm (origin): moved up to "
            f"{deviation_mm or 0.0:.2f} mm (farthest point) / {deviation_deg or 0.0:.2f} deg "
            "from nominal")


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
