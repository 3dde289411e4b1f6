"""Generate the small meshes in ``models/`` with trimesh booleans (manifold3d).

Run from the repository root::

    .venv/bin/python benchmarks/make_models.py

Writes binary STL files (each closed and outward-oriented):

* ``models/fixtures/plate.stl``: a 300 x 200 x 15 mm fixture plate with a 5 x 3
  grid of 8.5 mm through holes; frame origin at the centre of its underside.
* ``models/fixtures/clamp.stl``: a step clamp (riser, bar with a slot, bolt).
* ``models/parts/bracket.stl``: a 120 x 80 x 60 mm block with a pocket whose
  outer wall is 1.0 mm thin, a second pocket, three vertical through holes,
  a blind hole and a horizontal cross hole; origin at the centre of its base.
* ``models/parts/thin-plate.stl``: a free-standing 1.0 mm wall, 100 x 60 mm.

Also :func:`sphere_scene_mesh` builds large test meshes for the benchmark
(not committed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from trimesh.creation import box, cylinder

ROOT = Path(__file__).resolve().parents[1]
SECTIONS = 32


def _at(mesh: trimesh.Trimesh, xyz: tuple[float, float, float]) -> trimesh.Trimesh:
    m = mesh.copy()
    m.apply_translation(xyz)
    return m


def _box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> trimesh.Trimesh:
    lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
    return _at(box(extents=hi_a - lo_a), tuple(0.5 * (lo_a + hi_a)))


def _vcyl(x: float, y: float, z0: float, z1: float, r: float) -> trimesh.Trimesh:
    return _at(cylinder(radius=r, height=z1 - z0, sections=SECTIONS), (x, y, 0.5 * (z0 + z1)))


def plate() -> trimesh.Trimesh:
    body = _box((-150, -100, 0), (150, 100, 15))
    holes = [_vcyl(x, y, -1, 16, 4.25) for x in (-120, -60, 0, 60, 120) for y in (-60, 0, 60)]
    return body.difference(trimesh.util.concatenate(holes), engine="manifold")


def clamp() -> trimesh.Trimesh:
    riser = _box((30, -12.5, 0), (50, 12.5, 30))
    bar = _box((-40, -12.5, 30), (50, 12.5, 42))
    slot = _box((-20, -4.5, 29), (10, 4.5, 43))
    bolt = _vcyl(-5, 0, 0, 60, 4.0)
    nut = _vcyl(-5, 0, 42, 50, 8.0)
    bar = bar.difference(slot, engine="manifold")
    return trimesh.boolean.union([riser, bar, bolt, nut], engine="manifold")


def bracket() -> trimesh.Trimesh:
    block = _box((-60, -40, 0), (60, 40, 60))
    thin_pocket = _box((-59, -30, 20), (-10, 30, 61))      # leaves a 1.0 mm wall at x = -60
    pocket2 = _box((0, -30, 35), (30, 0, 61))
    holes = [_vcyl(45, -25, -1, 61, 5.0), _vcyl(45, 25, -1, 61, 5.0), _vcyl(15, 20, -1, 61, 5.0)]
    blind = _vcyl(45, 0, 30, 61, 4.0)
    cross = _at(cylinder(radius=6.0, height=82, sections=SECTIONS), (30, 0, 15))
    cross.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0],
                                                                  point=(30, 0, 15)))
    cutters = trimesh.util.concatenate([thin_pocket, pocket2, *holes, blind, cross])
    return block.difference(cutters, engine="manifold")


def thin_plate() -> trimesh.Trimesh:
    return _box((-50, -0.5, 0), (50, 0.5, 60))


def sphere_scene_mesh(triangles: int) -> trimesh.Trimesh:
    """A closed bumpy sphere (radius ~100 mm) with about ``triangles`` faces (benchmarks)."""
    sub = max(1, int(round(np.log(triangles / 20.0) / np.log(4.0))))
    m = trimesh.creation.icosphere(subdivisions=sub, radius=100.0)
    v = m.vertices
    r = 100.0 + 3.0 * np.sin(v[:, 0] / 7.0) * np.cos(v[:, 1] / 9.0)
    m.vertices = v / np.linalg.norm(v, axis=1, keepdims=True) * r[:, None]
    return m


def main() -> None:
    out = {
        "fixtures/plate.stl": plate(),
        "fixtures/clamp.stl": clamp(),
        "parts/bracket.stl": bracket(),
        "parts/thin-plate.stl": thin_plate(),
    }
    for rel, mesh in out.items():
        assert mesh.is_watertight and mesh.volume > 0, rel
        path = ROOT / "models" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        mesh.export(path)
        print(f"{rel}: {len(mesh.faces)} triangles, {path.stat().st_size} bytes")


if __name__ == "__main__":
    main()
