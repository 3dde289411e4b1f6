"""A content-hashed cache on disk of what a start builds from a mesh: a restart does not
rebuild it.

Two kinds of entry: the *repaired mesh* of a mesh file (:func:`cached_mesh`:
reading an STL and trimesh's merge / repair cost seconds for 327,680 triangles,
the file's bytes hash to an ``.npz`` of the watertight vertices and faces), and
the *BVH* of a mesh (:func:`load_or_build`).

Building the BVH of a large mesh costs seconds (327,680 triangles: about 2 s),
and the guard and the monitor pay it at every start.  A backend that can
serialise its BVH (coal: ``saveToBinary`` / ``loadFromBinary``) keeps one file
per mesh content and library version::

    $CMMVISION_CACHE_DIR/bvh/<backend>-<library version>-<content hash>.bin

(default ``$XDG_CACHE_HOME/cmmvision`` or ``~/.cache/cmmvision``;
``CMMVISION_CACHE_DIR=off`` turns the cache off).  The content hash is the
world's :func:`~cmmvision.collision.world.mesh_key` of the vertices and faces,
so an edited mesh never meets an old BVH.  A file is only trusted when it is
a regular file owned by this user and writable by no one else, and when the
loaded BVH has the mesh's vertices (bit for bit) and triangle count; anything
else (a missing, truncated, foreign or stale file) is rebuilt and rewritten
(atomically: a temporary file renamed into place).  python-fcl cannot
serialise a BVH: its backend builds the BVH every time (the mesh entry still
helps it).
"""

from __future__ import annotations

import hashlib
import os
import stat
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

__all__ = ["cache_dir", "cached_mesh", "load_or_build"]

ENV = "CMMVISION_CACHE_DIR"
#: Bump when :func:`cmmvision.collision.scene.repair_mesh` changes what it makes.
MESH_VERSION = b"repair-1"


def cache_dir() -> Path | None:
    """The BVH cache folder (``<cache>/bvh``), or None when the cache is off."""
    env = os.environ.get(ENV, "").strip()
    if env.lower() in ("off", "0", "none", "false"):
        return None
    if env:
        root = Path(env)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
        root = Path(xdg) / "cmmvision" if xdg else Path.home() / ".cache" / "cmmvision"
    return root / "bvh"


def cached_mesh(path: Path, build: Callable[[], trimesh.Trimesh]) -> trimesh.Trimesh:
    """The repaired mesh of a mesh file: from the cache when the file's bytes were seen
    before, else ``build()`` (load and repair; it raises on a bad mesh, and nothing is
    stored then), stored for the next start.  A cache file is trusted as in
    :func:`load_or_build` and must hold float64 (V, 3) vertices and int64 (F, 3) faces
    indexing them, else it is rebuilt."""
    folder = cache_dir()
    if folder is None:
        return build()
    digest = hashlib.blake2b(path.read_bytes(), digest_size=16)
    digest.update(MESH_VERSION)
    entry = folder.parent / "mesh" / f"{digest.hexdigest()}.npz"
    if _trusted(entry):
        try:
            with np.load(entry, allow_pickle=False) as z:
                v, f = np.asarray(z["vertices"]), np.asarray(z["faces"])
            if v.dtype == np.float64 and f.dtype == np.int64 and v.ndim == 2 and \
                    v.shape[1] == 3 and f.ndim == 2 and f.shape[1] == 3 and len(f) and \
                    np.isfinite(v).all() and f.min() >= 0 and f.max() < len(v):
                return trimesh.Trimesh(v, f, process=False)
        except (OSError, ValueError, KeyError, zipfile.BadZipFile):
            pass
    mesh = build()

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, vertices=np.ascontiguousarray(mesh.vertices, dtype=np.float64),
                     faces=np.ascontiguousarray(mesh.faces, dtype=np.int64))

    _store(entry, write)
    return mesh


def _store(path: Path, write: Callable[[Path], None]) -> None:
    """Write a cache file atomically (a temporary file renamed into place), mode 0600;
    a read-only or full disk is no error (the cache is an optimisation, not a need)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=path.suffix, dir=path.parent)
        os.close(fd)
        try:
            write(Path(tmp))
            os.chmod(tmp, 0o600)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except (OSError, RuntimeError):
        pass


def _trusted(path: Path) -> bool:
    try:
        st = path.lstat()
    except OSError:
        return False
    if not stat.S_ISREG(st.st_mode) or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return False
    return not hasattr(os, "getuid") or st.st_uid == os.getuid()


def load_or_build(backend: Any, key: str, vertices: np.ndarray, faces: np.ndarray) -> Any:
    """The backend's BVH of a mesh: from the disk cache when a valid file is there, else
    built (and stored, when the backend can serialise it).

    Parameters
    ----------
    backend : module
        A collision backend (:mod:`cmmvision.collision.backends`); caching needs its
        ``save_mesh(geom, path)``, ``load_mesh(path)`` and ``LIB_VERSION``.
    key : str
        The mesh's content hash.
    vertices : ndarray, shape (V, 3)
    faces : ndarray, shape (F, 3)
    """
    folder = cache_dir()
    if folder is None or not hasattr(backend, "load_mesh"):
        return backend.mesh(vertices, faces)
    name = f"{backend.NAME}-{backend.LIB_VERSION}-{key.replace(':', '-')}.bin"
    path = folder / name
    verts = np.ascontiguousarray(vertices, dtype=np.float64)
    if _trusted(path):
        try:
            geom = backend.load_mesh(path)
        except (RuntimeError, ValueError, OSError):
            geom = None
        if geom is not None and backend.mesh_matches(geom, verts, len(faces)):
            return geom
    geom = backend.mesh(verts, faces)
    _store(path, lambda tmp: backend.save_mesh(geom, tmp))
    return geom
