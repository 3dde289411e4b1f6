"""A content-hashed cache of mesh BVHs on disk: a restart does not rebuild them.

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
serialise a BVH: its backend builds every time.
"""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["cache_dir", "load_or_build"]

ENV = "CMMVISION_CACHE_DIR"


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
    try:
        folder.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".bin", dir=folder)
        os.close(fd)
        try:
            backend.save_mesh(geom, Path(tmp))
            os.chmod(tmp, 0o600)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except (OSError, RuntimeError):
        pass  # a read-only or full disk: the cache is an optimisation, not a need
    return geom
