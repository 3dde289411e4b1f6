"""Swept volumes of translating convex solids (pure numpy, no fcl).

A Cartesian CMM only translates, so the volume a convex probe part sweeps on
a linear move ``A -> B`` is exactly the Minkowski sum of the part and the
segment ``[0, d]`` with ``d = B - A``.  For a convex polytope ``X`` that sum is
built without a hull algorithm:

* every face of ``X`` whose outward normal ``n`` has ``n . d < 0`` stays at
  the start, every other face moves to the end (``+ d``);
* every *silhouette* edge (between a start face and an end face) is extruded
  along ``d`` into a quad.

That is O(faces) numpy work (tens of microseconds), exact for polytopes.  A
cylinder is represented by a *circumscribed* regular prism (its faces touch
the cylinder, its vertices lie at ``r / cos(pi / n)``), so the polytope
always contains the cylinder: a verdict never misses a contact, and a
clearance is under-reported by at most the sagitta ``r (sec(pi / n) - 1)``,
which :func:`prism_sides` keeps below a chosen bound (default 0.004 mm).
The tip sphere sweeps a capsule, which fcl represents exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

DEFAULT_SAGITTA_MM = 0.004


@dataclass(frozen=True)
class ConvexPolytope:
    """A closed convex triangle mesh with outward face normals.

    Parameters
    ----------
    vertices : ndarray, shape (V, 3), mm
    faces : ndarray, shape (F, 3), int
        Counter-clockwise seen from outside.
    normals : ndarray, shape (F, 3)
        Unit outward normals.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    adjacency: np.ndarray | None = None

    @classmethod
    def from_mesh(cls, vertices: np.ndarray, faces: np.ndarray) -> ConvexPolytope:
        """From a closed, outward-oriented triangle mesh; computes normals and adjacency.

        ``adjacency[f, k]`` is the face across edge ``k`` (``faces[f, k] -> faces[f, k+1]``).
        """
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64)
        return cls(v, f, _normals(v, f), edge_adjacency(f, len(v)))

    def bounds(self) -> np.ndarray:
        """Axis-aligned bounds ``[[min], [max]]``, shape (2, 3), mm."""
        return np.vstack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def contains(self, points: np.ndarray, tol_mm: float = 0.0) -> np.ndarray:
        """Whether points lie inside (within ``tol_mm`` outside counts as inside), shape (N,)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        offs = np.einsum("ij,ij->i", self.normals, self.vertices[self.faces[:, 0]])
        return np.all(p @ self.normals.T <= offs + tol_mm, axis=1)


def edge_adjacency(faces: np.ndarray, vertex_count: int) -> np.ndarray:
    """The face across each edge of a closed, consistently oriented triangle mesh.

    ``adjacency[f, k]`` is the face that has the edge ``faces[f, k] -> faces[f, k+1]``
    reversed (shape (F, 3)); one sort of the directed edges, O(F log F).

    Raises
    ------
    ValueError
        When an edge has no reversed twin (an open or inconsistently oriented mesh).
    """
    f = np.asarray(faces, dtype=np.int64)
    a = f.ravel()
    b = f[:, [1, 2, 0]].ravel()
    m = np.int64(vertex_count + 1)
    key = a * m + b
    rev = b * m + a
    order = np.argsort(key)
    pos = np.searchsorted(key[order], rev)
    pos = np.clip(pos, 0, len(key) - 1)
    found = key[order][pos] == rev
    if not np.all(found):
        raise ValueError("mesh is not closed and consistently oriented")
    return (order[pos] // 3).reshape(len(f), 3)


def prism_sides(radius_mm: float, sagitta_mm: float = DEFAULT_SAGITTA_MM,
                minimum: int = 12, maximum: int = 160) -> int:
    """Number of sides of the circumscribed prism whose sagitta stays below ``sagitta_mm``.

    The circumscribed n-gon's corners stick out by ``r (1 / cos(pi / n) - 1)``.
    """
    if radius_mm <= 0:
        return minimum
    c = radius_mm / (radius_mm + sagitta_mm)
    n = math.ceil(math.pi / math.acos(c))
    return int(min(max(n, minimum), maximum))


def prism_sagitta_mm(radius_mm: float, sides: int) -> float:
    """How far the circumscribed prism's corners stick out of the cylinder, mm."""
    return radius_mm * (1.0 / math.cos(math.pi / sides) - 1.0)


def cylinder_prism(radius_mm: float, z0_mm: float, z1_mm: float, sides: int) -> ConvexPolytope:
    """A regular prism circumscribed about the cylinder ``x^2 + y^2 <= r^2``, ``z0 <= z <= z1``.

    Returns
    -------
    ConvexPolytope
        ``2 * sides`` vertices; caps fanned from their first vertex.
    """
    n = int(sides)
    rc = radius_mm / math.cos(math.pi / n)
    ang = (np.arange(n) + 0.5) * (2.0 * math.pi / n)
    ring = np.column_stack([rc * np.cos(ang), rc * np.sin(ang)])
    v = np.vstack([np.column_stack([ring, np.full(n, z0_mm)]),
                   np.column_stack([ring, np.full(n, z1_mm)])])
    i = np.arange(n)
    j = (i + 1) % n
    side = np.vstack([np.column_stack([i, j, j + n]), np.column_stack([i, j + n, i + n])])
    k = np.arange(1, n - 1)
    bottom = np.column_stack([np.zeros(n - 2, dtype=np.int64), k + 1, k])
    top = np.column_stack([np.full(n - 2, n), k + n, k + 1 + n])
    return ConvexPolytope.from_mesh(v, np.vstack([side, bottom, top]).astype(np.int64))


def box_polytope(size_mm: np.ndarray) -> ConvexPolytope:
    """An axis-aligned box centred on the origin, shape ``size_mm`` (3,)."""
    h = 0.5 * np.asarray(size_mm, dtype=np.float64)
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * h
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return ConvexPolytope.from_mesh(v, f)


def sweep_polytope(poly: ConvexPolytope, d_mm: np.ndarray) -> ConvexPolytope:
    """The Minkowski sum of a convex polytope and the segment ``[0, d]`` (exact).

    Parameters
    ----------
    poly : ConvexPolytope
    d_mm : ndarray, shape (3,), mm
        The translation, in the polytope's frame.

    Returns
    -------
    ConvexPolytope
        Only vertices that faces use; start copies first.
    """
    d = np.asarray(d_mm, dtype=np.float64)
    f = poly.faces
    nv = len(poly.vertices)
    if not np.any(d):
        return poly
    at_end = poly.normals @ d >= 0.0
    start_faces = f[~at_end]
    end_faces = f[at_end] + nv
    if poly.adjacency is None:
        poly = ConvexPolytope.from_mesh(poly.vertices, poly.faces)
    assert poly.adjacency is not None
    # silhouette: edges of start faces whose neighbour across the edge is an end face
    sil_mask = ~at_end[:, None] & at_end[poly.adjacency]
    fi, k = np.nonzero(sil_mask)
    i = f[fi, k]
    j = f[fi, (k + 1) % 3]
    quads = np.vstack([np.column_stack([j, i, i + nv]), np.column_stack([j, i + nv, j + nv])])
    faces = np.vstack([start_faces, end_faces, quads])
    verts = np.vstack([poly.vertices, poly.vertices + d])
    used = np.zeros(2 * nv, dtype=bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    faces = remap[faces]
    verts = verts[used]
    normals = np.vstack([poly.normals[~at_end], poly.normals[at_end],
                         _normals(verts, faces[len(start_faces) + len(end_faces):])])
    return ConvexPolytope(verts, faces, normals)


def _normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(length > 0, length, 1.0)


def bisect_first(predicate: Callable[[float], bool], tol: float = 1e-5,
                 upper: float = 1.0) -> float:
    """Smallest ``t`` in [0, upper] with ``predicate(t)`` true, for a monotone predicate.

    ``predicate(upper)`` is assumed true; returns 0 when ``predicate(0)`` is true.
    The answer is the upper end of the final bracket (within ``tol`` above the
    true first contact), so the probe at the returned fraction is in contact.
    """
    if predicate(0.0):
        return 0.0
    lo, hi = 0.0, upper
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if predicate(mid):
            hi = mid
        else:
            lo = mid
    return hi


def segment_aabb(lo: np.ndarray, hi: np.ndarray, d: np.ndarray) -> np.ndarray:
    """AABB of a box ``[lo, hi]`` swept by ``d``, shape (2, 3)."""
    return np.vstack([np.minimum(lo, lo + d), np.maximum(hi, hi + d)])
