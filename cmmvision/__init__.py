"""cmmvision: keep coordinate measuring machines from crashing.

A camera registered to the CMM from images of a standard sphere watches the
workspace; a live 3D model of the cell checks every probe move before the
machine makes it.

The entry points a script needs are importable from here (docs/python-api.md)::

    import cmmvision as cv

    scene = cv.load_scene(cv.data_path("collision", "demo", "scene.toml"))
    move = cv.check_move(scene, (350, 500, 200), (350, 500, 150))
    print(move.status, move.min_clearance_mm)

They are imported on first use (:func:`__getattr__`), so ``import cmmvision``
imports nothing heavy: no numpy, opencv, fcl, open3d or rerun.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# public name -> module that defines it
_LAZY: dict[str, str] = {
    "load_session": "cmmvision.api",
    "simulate_session": "cmmvision.api",
    "calibrate": "cmmvision.api",
    "load_calibration": "cmmvision.api",
    "check_calibration": "cmmvision.api",
    "load_scene": "cmmvision.api",
    "make_engine": "cmmvision.api",
    "check_move": "cmmvision.api",
    "check_program": "cmmvision.api",
    "connect": "cmmvision.api",
    "track_image": "cmmvision.api",
    "data_path": "cmmvision.resources",
    # the result and input types the functions take and return
    "Session": "cmmvision.calibration.session",
    "Calibration": "cmmvision.calibration.result",
    "CheckLimits": "cmmvision.calibration.check",
    "CheckReport": "cmmvision.calibration.check",
    "Scene": "cmmvision.collision.scene",
    "Engine": "cmmvision.collision.engine",
    "PathMove": "cmmvision.monitor.pathcheck",
    "PathReport": "cmmvision.monitor.pathcheck",
    "FrameReport": "cmmvision.tracking.tracker",
    "SyncClient": "cmmvision.ippdme.client",
    "RigidTransform": "cmmvision.frames",
    "CmmvisionError": "cmmvision.exceptions",
    "InputError": "cmmvision.exceptions",
}

__all__ = [
    "__version__",
    "load_session", "simulate_session", "calibrate", "load_calibration", "check_calibration",
    "load_scene", "make_engine", "check_move", "check_program", "connect", "track_image",
    "data_path",
    "Session", "Calibration", "CheckLimits", "CheckReport", "Scene", "Engine", "PathMove",
    "PathReport", "FrameReport", "SyncClient", "RigidTransform", "CmmvisionError", "InputError",
]

if TYPE_CHECKING:
    from cmmvision.api import (
        calibrate,
        check_calibration,
        check_move,
        check_program,
        connect,
        load_calibration,
        load_scene,
        load_session,
        make_engine,
        simulate_session,
        track_image,
    )
    from cmmvision.calibration.check import CheckLimits, CheckReport
    from cmmvision.calibration.result import Calibration
    from cmmvision.calibration.session import Session
    from cmmvision.collision.engine import Engine
    from cmmvision.collision.scene import Scene
    from cmmvision.exceptions import CmmvisionError, InputError
    from cmmvision.frames import RigidTransform
    from cmmvision.ippdme.client import SyncClient
    from cmmvision.monitor.pathcheck import PathMove, PathReport
    from cmmvision.resources import data_path
    from cmmvision.tracking.tracker import FrameReport


def __getattr__(name: str) -> Any:
    """Import a public name's module on first use (PEP 562)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'cmmvision' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
