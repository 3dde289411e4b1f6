"""Collision backends: one module per library behind one small contract.

A backend module (:mod:`~cmmvision.collision.backends.fcl_backend` for
python-fcl, :mod:`~cmmvision.collision.backends.coal_backend` for coal) offers:

* ``NAME``; geometry constructors ``sphere(r)``, ``box(sx, sy, sz)``,
  ``cylinder(r, lz)`` (centred, axis local z), ``convex(vertices, faces)``,
  ``mesh(vertices, faces)`` (a BVH: a surface, not a solid);
* ``obj(geom, rotation, translation)`` and ``set_pose(obj, rotation,
  translation)``; every object also has ``setTranslation(ndarray)`` and
  ``setRotation(ndarray)``, which the engine calls directly on its hot path;
* ``Shapes``, its :class:`~cmmvision.collision.shapes.ShapePool` of reusable
  query shapes;
* the queries ``collide(o1, o2)``, ``collide_any(objs, other)``,
  ``contact_point(o1, o2)`` (world frame or None), ``distance(o1, o2)`` and
  ``distance_min(objs, other)``: ``(d, point on o1, point on o2, mesh
  triangle or -1)``, world frame, for separated pairs (a penetration answer
  counts as 0, touching).

Only these modules import a collision library.  :func:`load` gives one by name;
:func:`default` is the faster installed one, as measured by
``benchmarks/bench_collision.py --backends`` (docs/benchmarks.md).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from types import ModuleType

from cmmvision.exceptions import CollisionError

__all__ = ["BACKENDS", "available", "default", "load"]

#: Backend names and the library each needs.
BACKENDS = {"fcl": "fcl", "coal": "coal"}
_MODULES = {"fcl": "cmmvision.collision.backends.fcl_backend",
            "coal": "cmmvision.collision.backends.coal_backend"}
#: Preference when several are installed, fastest first: measured on the engine's own
#: queries (collide, distance, swept verdict, clearance; 20k, 200k and 1M triangles),
#: see docs/benchmarks.md "Collision backends".
PREFERENCE = ("coal", "fcl")
#: Environment variable naming the backend to use instead of :func:`default`'s choice.
ENV = "CMMVISION_COLLISION_BACKEND"


def available() -> tuple[str, ...]:
    """The backends whose library is installed, in :data:`PREFERENCE` order."""
    return tuple(n for n in PREFERENCE if importlib.util.find_spec(BACKENDS[n]) is not None)


def default() -> str:
    """The backend an :class:`~cmmvision.collision.engine.Engine` uses when none is named:
    ``$CMMVISION_COLLISION_BACKEND`` if set, else the first of :func:`available`."""
    env = os.environ.get(ENV, "").strip()
    if env:
        return env
    have = available()
    if not have:
        raise CollisionError("no collision library installed: pip install python-fcl "
                             "(or cmmvision[coal])")
    return have[0]


def load(name: str | None = None) -> ModuleType:
    """The backend module ``name`` (default :func:`default`).

    Raises
    ------
    CollisionError
        An unknown name, or a backend whose library is not installed (saying how to
        install it).
    """
    name = default() if name is None else name
    if name not in _MODULES:
        raise CollisionError(f"unknown collision backend {name!r}: expected one of "
                             f"{', '.join(sorted(_MODULES))}")
    try:
        return importlib.import_module(_MODULES[name])
    except ImportError as exc:
        extra = " (pip install 'cmmvision[coal]')" if name == "coal" else ""
        raise CollisionError(f"collision backend {name!r} needs the {BACKENDS[name]!r} "
                             f"package{extra}: {exc}") from exc
