"""The BVH disk cache: a restart loads what the last start built, and trusts nothing else."""

from __future__ import annotations

import os

import numpy as np
import pytest
import trimesh

from cmmvision.collision import bvhcache, solids
from cmmvision.collision.backends import coal_backend
from cmmvision.collision.engine import Engine
from cmmvision.collision.probe import ProbeSpec
from cmmvision.collision.scene import Safety
from cmmvision.collision.world import World, WorldObject, mesh_key
from cmmvision.exceptions import InputError
from cmmvision.frames import RigidTransform


def _world(mesh: trimesh.Trimesh) -> World:
    return World([WorldObject("part", "mesh", mesh, RigidTransform.identity())],
                 probe=ProbeSpec(), safety=Safety(5.0, 0.5), table_z_mm=-1000.0)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(bvhcache.ENV, str(tmp_path))
    solids._BVH_CACHE.clear()
    yield tmp_path / "bvh"
    solids._BVH_CACHE.clear()


def _clearance(mesh: trimesh.Trimesh) -> float:
    solids._BVH_CACHE.clear()  # a new process
    return Engine(_world(mesh), backend="coal").clearance([0.0, 0.0, 40.0]).min_clearance_mm


def test_restart_loads_the_bvh_the_first_start_built(cache, monkeypatch):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    first = _clearance(mesh)
    files = list(cache.glob("coal-*.bin"))
    assert len(files) == 1 and mesh_key(mesh) in files[0].name
    assert files[0].stat().st_mode & 0o077 == 0

    def no_build(*a, **kw):
        raise AssertionError("rebuilt although the cache holds it")

    monkeypatch.setattr(coal_backend, "mesh", no_build)
    assert _clearance(mesh) == pytest.approx(first, abs=1e-12)
    assert first == pytest.approx(40.0 - 2.0 - 20.0, abs=0.1)


@pytest.mark.parametrize("damage", ["truncated", "foreign", "group-writable", "other mesh"])
def test_a_damaged_or_untrusted_cache_file_is_rebuilt(cache, damage):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    first = _clearance(mesh)
    (path,) = cache.glob("coal-*.bin")
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[:500])
    elif damage == "foreign":
        path.write_bytes(b"\x00" * 4096)
    elif damage == "group-writable":
        os.chmod(path, 0o660)
    else:  # another mesh's BVH filed under this mesh's key
        other = trimesh.creation.icosphere(subdivisions=3, radius=5.0)
        coal_backend.save_mesh(coal_backend.mesh(other.vertices, other.faces), path)
    built = []
    real = coal_backend.mesh

    def counted(v, f):
        built.append(1)
        return real(v, f)

    coal_backend_mesh = coal_backend.mesh
    coal_backend.mesh = counted
    try:
        again = _clearance(mesh)
    finally:
        coal_backend.mesh = coal_backend_mesh
    assert built == [1] and again == pytest.approx(first, abs=1e-12)
    # and the rebuilt BVH replaced the bad file
    assert coal_backend.mesh_matches(coal_backend.load_mesh(path),
                                     np.asarray(mesh.vertices, dtype=np.float64),
                                     len(mesh.faces))


def test_cache_off_and_python_fcl_build_every_time(cache, monkeypatch):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=20.0)
    Engine(_world(mesh), backend="fcl").clearance([0.0, 0.0, 40.0])
    assert not cache.exists()  # python-fcl cannot serialise a BVH
    monkeypatch.setenv(bvhcache.ENV, "off")
    assert bvhcache.cache_dir() is None
    _clearance(mesh)
    assert not cache.exists()


def test_a_restart_reads_the_repaired_mesh_from_the_cache(cache, tmp_path, monkeypatch):
    from cmmvision.collision import scene as scene_mod

    path = tmp_path / "part.stl"
    trimesh.creation.icosphere(subdivisions=3, radius=20.0).export(path)
    scene_mod._MESH_CACHE.clear()
    first = scene_mod.load_mesh(path)
    entries = list((cache.parent / "mesh").glob("*.npz"))
    assert len(entries) == 1

    def no_load(*a, **kw):
        raise AssertionError("read and repaired again although the cache holds it")

    scene_mod._MESH_CACHE.clear()
    monkeypatch.setattr(scene_mod.trimesh, "load", no_load)
    again = scene_mod.load_mesh(path)
    np.testing.assert_array_equal(again.vertices, first.vertices)
    np.testing.assert_array_equal(again.faces, first.faces)
    assert mesh_key(again) == mesh_key(first)
    # a damaged entry is not trusted: the file is read again (and here that fails loudly)
    entries[0].write_bytes(b"PK\x03\x04 not a zip")
    scene_mod._MESH_CACHE.clear()
    with pytest.raises(InputError, match="read and repaired again"):
        scene_mod.load_mesh(path)
