"""Voxel meshes of the visual-hull carving (tracking/carving.py)."""

from __future__ import annotations

import numpy as np
import trimesh

from cmmvision.tracking.carving import voxel_mesh, well_composed


def test_voxel_mesh_is_closed_manifold_and_holds_every_voxel(rng):
    for _ in range(10):
        occ = rng.random((7, 6, 5)) < 0.35
        verts, faces, grown = voxel_mesh(occ, 2.0, (10.0, -4.0, 0.0))
        mesh = trimesh.Trimesh(verts, faces, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert grown[occ].all()  # only ever adds voxels
        assert mesh.volume == np.float64(grown.sum() * 8.0)
        centres = np.argwhere(occ) * 2.0 + (11.0, -3.0, 1.0)
        assert mesh.contains(centres).all()


def test_well_composed_fills_edge_and_corner_contacts():
    edge = np.zeros((2, 2, 1), dtype=bool)
    edge[0, 0, 0] = edge[1, 1, 0] = True
    assert well_composed(edge).sum() == 3
    corner = np.zeros((2, 2, 2), dtype=bool)
    corner[0, 0, 0] = corner[1, 1, 1] = True
    out = well_composed(corner)
    assert out[0, 0, 0] and out[1, 1, 1] and out.sum() >= 4
    box = np.ones((3, 3, 3), dtype=bool)
    assert np.array_equal(well_composed(box), box)
