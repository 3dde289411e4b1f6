"""Which candidate in each image is the sphere: the session's geometry decides (step 1).

:func:`~cmmvision.calibration.detect.sphere_candidates` lists every plausible
outline of an image (shaded blobs, circles voted by edges); in a cluttered
scene the sphere is often not the best-scoring one (a chair's seat, a wheel, a
lamp).  A person settles it by where the sphere *must* be: the CMM put it at
known points, so once the sphere is seen in a few images, a rough pose of the
camera predicts its centre and size in all the others.  This module does that,
with no I/O (the caller reads the images and runs the local searches):

1. Every candidate gives a rough 3D centre in the camera frame: along the ray
   through its centre, at the distance where a sphere of ``diameter_mm`` has
   the candidate's image radius (``R / sin(atan(r / f))``).
2. RANSAC over the rows: three rows and one candidate of each give a rigid
   transform CMM -> camera (Kabsch); it predicts every row's centre image and
   radius (:func:`predict`); a row supports it when one of its candidates lies
   within ``max(0.2 r, 6 px)`` of the prediction with a radius within 20 %.  The
   hypothesis with the most support (ties: the larger summed score) is refitted
   to its supporting candidates, twice.
3. :func:`choose` returns, per row, the supporting candidate (the sphere), or
   none with the prediction (the caller then searches the image locally around
   it, :func:`match`), so a wrong candidate is rejected by geometry, and a sphere
   the global search missed is found where it must be.

Rows with a seed (``seed_u_px, seed_v_px, seed_r_px`` in ``spheres.csv``)
take part with the seed as their only candidate.  When fewer than four rows
agree on one pose (or fewer than three rows have candidates) there is no
rough pose, and each row keeps its best-scoring candidate.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from cmmvision.calibration.detect import SphereCandidate
from cmmvision.calibration.registration import kabsch
from cmmvision.camera import Camera
from cmmvision.frames import RigidTransform

__all__ = ["Choice", "Prediction", "choose", "match", "predict"]

#: Matching tolerances: centre within max(_TOL_CENTER * r, _TOL_CENTER_PX), radius ratio
#: within 1 +- _TOL_RADIUS of the prediction.
_TOL_CENTER = 0.2
_TOL_CENTER_PX = 6.0
_TOL_RADIUS = 0.2
#: The first match to a pose from three rough 3D centres is this much looser.
_LOOSE = 3.0
#: Least number of rows that must agree on a rough pose.
_MIN_SUPPORT = 4
#: Candidates per row tried in the hypotheses; hypotheses at most.
_TOP = 3
_MAX_HYPOTHESES = 4000
_SEED = 20261222


@dataclass(frozen=True)
class Prediction:
    """Where the rough pose puts the sphere in one image.

    Attributes
    ----------
    center_px : ndarray, shape (2,)
        The centre's image, captured px.
    radius_px : float
        Image radius, px.
    tol_px : float
        Centre tolerance of a match, px.
    outline_center_px : ndarray, shape (2,), or None
        The centroid of the predicted outline, captured px (what a candidate's
        centre estimates: off the axis and in a distorted corner it is several px
        from ``center_px``); None: ``center_px``.
    """

    center_px: np.ndarray
    radius_px: float
    tol_px: float
    outline_center_px: np.ndarray | None = None

    @property
    def outline_px(self) -> np.ndarray:
        """The outline's centroid (``outline_center_px``, else ``center_px``), px."""
        return self.center_px if self.outline_center_px is None else self.outline_center_px

    def inside(self, width: int, height: int, margin_px: float = 1.0) -> bool:
        """Whether the predicted outline (a circle) lies inside the image."""
        u, v = self.outline_px
        r = self.radius_px + margin_px
        return bool(u - r >= -0.5 and v - r >= -0.5 and u + r <= width - 0.5
                    and v + r <= height - 0.5)

    def roi_px(self, width: int, height: int) -> tuple[int, int, int, int]:
        """Region holding the predicted outline with the tolerance and a margin, px."""
        half = 1.3 * self.radius_px + self.tol_px + 8.0
        u, v = self.outline_px
        return (int(max(0, np.floor(u - half))), int(max(0, np.floor(v - half))),
                int(min(width, np.ceil(u + half) + 1)), int(min(height, np.ceil(v + half) + 1)))


@dataclass(frozen=True)
class Choice:
    """The outcome for every row of the session.

    Attributes
    ----------
    index : list of int or None
        Per row, the chosen candidate (index into that row's list), or None.
    predictions : list of Prediction or None
        Per row, the rough pose's prediction (all None without a pose).
    pose : RigidTransform or None
        The rough CMM -> camera transform.
    support : int
        Rows that agree with it.
    """

    index: list[int | None]
    predictions: list[Prediction | None]
    pose: RigidTransform | None
    support: int


def _rough_centre(camera: Camera, cand: SphereCandidate, radius_mm: float) -> np.ndarray:
    ray = camera.rays(cand.center_px[None, :])[0]
    rho = np.arctan(cand.radius_px / camera.focal_px)
    return np.asarray(ray * (radius_mm / max(np.sin(rho), 1e-12)))


def predict(pose: RigidTransform, cmm_mm: np.ndarray, camera: Camera,
            diameter_mm: float, *, exact: bool = False) -> list[Prediction | None]:
    """The centre image and image radius of the sphere at each CMM point, under ``pose``.

    Parameters
    ----------
    pose : RigidTransform
        CMM -> camera.
    cmm_mm : ndarray, shape (N, 3), mm
    camera : Camera
    diameter_mm : float
    exact : bool
        The radius of the outline as the lens images it (``sqrt(area / pi)`` of the
        tangent cone's 36 generators projected with the distortion: off the axis
        and in a distorted corner the outline is larger than ``f tan(rho)``);
        False: ``f tan(rho)`` (``rho`` the sphere's angular radius), for screening
        many poses quickly.

    Returns
    -------
    list of Prediction or None
        None where the point is behind the camera or inside the sphere.
    """
    c = pose.apply(np.asarray(cmm_mm, dtype=np.float64).reshape(-1, 3))
    radius_mm = 0.5 * diameter_mm
    out: list[Prediction | None] = []
    dist = np.linalg.norm(c, axis=1)
    ok = (c[:, 2] > radius_mm) & (dist > radius_mm)
    uv = np.full((len(c), 2), np.nan)
    if ok.any():
        uv[ok] = camera.project(c[ok])
    for i in range(len(c)):
        if not ok[i] or not np.all(np.isfinite(uv[i])):
            out.append(None)
            continue
        r = float(camera.focal_px * np.tan(np.arcsin(radius_mm / dist[i])))
        centroid = None
        if exact:
            got = _imaged_outline(camera, c[i], radius_mm)
            if got is not None:
                r, centroid = got
        out.append(Prediction(uv[i], r, max(_TOL_CENTER * r, _TOL_CENTER_PX), centroid))
    return out


def _imaged_outline(camera: Camera, centre_mm: np.ndarray, radius_mm: float
                    ) -> tuple[float, np.ndarray] | None:
    """``sqrt(area / pi)`` and the centroid of the outline the lens images (36 generators)."""
    from cmmvision.calibration.centers import sphere_outline_px

    try:
        pts = np.asarray(sphere_outline_px(camera, centre_mm, radius_mm, 36))
    except ValueError:
        return None
    if not np.all(np.isfinite(pts)):
        return None
    x, y = pts[:, 0], pts[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = 0.5 * float(cross.sum())
    if not abs(area) > 0:
        return None
    cen = np.array([float(np.sum((x + xn) * cross)), float(np.sum((y + yn) * cross))])
    return float(np.sqrt(abs(area) / np.pi)), cen / (6.0 * area)


def _fits(cand: SphereCandidate, pred: Prediction, loose: float = 1.0) -> float | None:
    """Normalised distance of a candidate from a prediction (None: no match).

    ``loose`` widens both tolerances (a first, rough pose).
    """
    dc = float(np.linalg.norm(cand.center_px - pred.outline_px)) / (loose * pred.tol_px)
    dr = abs(cand.radius_px / pred.radius_px - 1.0) / (loose * _TOL_RADIUS)
    if dc > 1.0 or dr > 1.0:
        return None
    return float(np.hypot(dc, dr))


def match(cands: list[SphereCandidate], pred: Prediction, loose: float = 1.0) -> int | None:
    """The candidate that agrees with a prediction (closest, then best-scoring), or None."""
    best, best_d = None, np.inf
    for k, c in enumerate(cands):
        d = _fits(c, pred, loose)
        if d is not None and d - 0.5 * c.score < best_d:
            best, best_d = k, d - 0.5 * c.score
    return best


def _pnp(pose: RigidTransform, cmm: np.ndarray, uv: np.ndarray, camera: Camera
         ) -> RigidTransform | None:
    """The pose refined on the candidates' centre images (OpenCV's iterative PnP)."""
    import cv2

    rvec, _ = cv2.Rodrigues(pose.rotation)
    tvec = pose.translation.reshape(3, 1).copy()
    try:
        ok, rvec, tvec = cv2.solvePnP(cmm.astype(np.float64), uv.astype(np.float64),
                                      camera.matrix, camera.distortion, rvec, tvec,
                                      useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    except cv2.error:
        return None
    if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return None
    return RigidTransform(cv2.Rodrigues(rvec)[0], tvec.ravel())


def _support(preds: list[Prediction | None], cands: list[list[SphereCandidate]],
             loose: float = 1.0) -> tuple[int, float, list[int | None]]:
    idx: list[int | None] = []
    n, score = 0, 0.0
    for p, cs in zip(preds, cands):
        k = match(cs, p, loose) if p is not None and cs else None
        idx.append(k)
        if k is not None:
            n += 1
            score += cs[k].score
    return n, score, idx


def _refine(pose: RigidTransform, idx: list[int | None], cands: list[list[SphereCandidate]],
            cmm: np.ndarray, camera: Camera, diameter_mm: float
            ) -> tuple[RigidTransform, list[Prediction | None], int, float, list[int | None]]:
    """PnP on the matched candidates' centres, then the tight match (twice)."""
    preds = predict(pose, cmm, camera, diameter_mm, exact=True)
    n, score, cur = _support(preds, cands)
    for _ in range(3):
        rows = [i for i, k in enumerate(idx) if k is not None]
        if len(rows) < 4:
            break
        # a candidate's centre is its outline's: move it by the current pose's offset
        # between the outline's centroid and the centre image
        uv = []
        for i in rows:
            pr = preds[i]
            shift = np.zeros(2) if pr is None else pr.center_px - pr.outline_px
            uv.append(cands[i][idx[i]].center_px + shift)  # type: ignore[index]
        new = _pnp(pose, cmm[rows], np.array(uv), camera)
        if new is None:
            break
        p_new = predict(new, cmm, camera, diameter_mm, exact=True)
        n_new, s_new, i_new = _support(p_new, cands)
        if n_new < n:
            break
        pose, preds, n, score, cur = new, p_new, n_new, s_new, i_new
        idx = cur
    return pose, preds, n, score, cur


def choose(cands: list[list[SphereCandidate]], cmm_mm: np.ndarray, camera: Camera,
           diameter_mm: float) -> Choice:
    """Pick the sphere among every row's candidates by the session's geometry.

    Parameters
    ----------
    cands : list of list of SphereCandidate
        Per row, its candidates best first (a seeded row: the seed alone).
    cmm_mm : array_like, shape (N, 3), mm
        The CMM points of the rows.
    camera : Camera
    diameter_mm : float

    Returns
    -------
    Choice
        See the module docstring.
    """
    cmm = np.asarray(cmm_mm, dtype=np.float64).reshape(-1, 3)
    if len(cands) != len(cmm):
        raise ValueError(f"{len(cands)} candidate lists for {len(cmm)} CMM points")
    n_rows = len(cands)
    best_only: list[int | None] = [0 if cs else None for cs in cands]
    with_c = [i for i, cs in enumerate(cands) if cs]
    none_pred: list[Prediction | None] = [None] * n_rows
    if len(with_c) < 3:
        return Choice(best_only, none_pred, None, 0)
    radius_mm = 0.5 * diameter_mm
    x3 = [[_rough_centre(camera, c, radius_mm) for c in cands[i][:_TOP]] for i in range(n_rows)]
    spread = float(np.max(np.ptp(cmm[with_c], axis=0)))
    rng = np.random.default_rng(_SEED)
    triples: list[tuple[int, ...]] = list(itertools.combinations(with_c, 3))
    top = _TOP
    if len(triples) * top ** 3 > _MAX_HYPOTHESES:
        top = 2
        n_tri = max(1, _MAX_HYPOTHESES // top ** 3)
        if len(triples) > n_tri:
            pick = rng.choice(len(triples), n_tri, replace=False)
            triples = [triples[int(k)] for k in pick]
    else:
        triples = [triples[int(k)] for k in rng.permutation(len(triples))]
    # the rows with a candidate that is probably the sphere first (a seed, a full outline)
    triples.sort(key=lambda tri: -sum(cands[i][0].score for i in tri))
    best: tuple[int, float] = (0, -1.0)
    best_fit: tuple[RigidTransform, list[Prediction | None], list[int | None]] | None = None
    enough = max(_MIN_SUPPORT, int(np.ceil(0.9 * len(with_c))))
    for tri in triples:
        if best[0] >= enough:
            break
        a = cmm[list(tri)]
        area = float(np.linalg.norm(np.cross(a[1] - a[0], a[2] - a[0])))
        if not area > 1e-3 * spread ** 2:
            continue  # (nearly) collinear CMM points fix no rotation about their line
        for combo in itertools.product(*(range(min(top, len(cands[i]))) for i in tri)):
            b = np.array([x3[i][k] for i, k in zip(tri, combo)])
            pose = kabsch(a, b)
            # the three must agree among themselves (rigid: distances kept to 20 %)
            if np.max(np.linalg.norm(pose.apply(a) - b, axis=1)) > 0.2 * spread:
                continue
            # the depths from image radii are rough: match loosely, refine on the matched
            # centre images (PnP), then count the tight matches
            n0, _, idx0 = _support(predict(pose, cmm, camera, diameter_mm), cands, _LOOSE)
            if n0 < _MIN_SUPPORT or n0 <= best[0]:
                continue
            pose_r, preds, n, score, idx = _refine(pose, idx0, cands, cmm, camera,
                                                   diameter_mm)
            if (n, score) > best:
                best, best_fit = (n, score), (pose_r, preds, idx)
            if best[0] >= enough:
                break
    if best_fit is None or best[0] < _MIN_SUPPORT:
        return Choice(best_only, none_pred, None, best[0])
    pose, preds, idx = best_fit
    return Choice(idx, preds, pose, best[0])
