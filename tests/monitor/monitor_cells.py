"""Small cells and helpers shared by the live-monitor tests (not a test module)."""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cmmvision.collision.scene import Scene, scene_from_dict
from cmmvision.frames import RigidTransform

DICT = "DICT_APRILTAG_36h11"


def block_scene(folder: Path | None = None) -> Scene:
    """One 100 x 100 x 50 mm block on the table, top at z = 50, centred at (300, 250)."""
    data = {"units": "mm", "safety": {"clearance_mm": 5.0, "stop_mm": 0.5},
            "object": [{"name": "block", "box_mm": [100.0, 100.0, 50.0],
                        "translation_mm": [300.0, 250.0, 25.0]}]}
    return scene_from_dict(data, file=(folder or Path.cwd()) / "scene.toml")


TRACKED_TOML = f"""
units = "mm"

[safety]
clearance_mm = 5.0
stop_mm = 0.5

[tracking]
max_height_mm = 300.0
max_deviation_mm = 2.0

[[object]]
name = "fixture-plate"
box_mm = [120.0, 80.0, 20.0]
translation_mm = [250.0, 300.0, 10.0]
euler_xyz_deg = [0.0, 0.0, 15.0]

[object.marker]
dictionary = "{DICT}"
id = 7
size_mm = 40.0
translation_mm = [0.0, 0.0, 10.0]
euler_xyz_deg = [0.0, 0.0, 0.0]
rests_on_table = true

[[object]]
name = "riser"
box_mm = [60.0, 60.0, 40.0]
translation_mm = [150.0, 450.0, 20.0]
"""
"""A marker-tracked fixture plate and a plain riser, in the paper camera's view."""


def tracked_scene(folder: Path | None = None) -> Scene:
    """:data:`TRACKED_TOML` parsed (written to ``folder/scene.toml`` when given)."""
    path = (folder or Path.cwd()) / "scene.toml"
    if folder is not None:
        path.write_text(TRACKED_TOML)
    return scene_from_dict(tomllib.loads(TRACKED_TOML), file=path)


def render(renderer: Any, scene: Scene, poses: Mapping[str, RigidTransform] | None = None,
           extra: Sequence[Any] = (), seed: int = 0) -> np.ndarray:
    """A frame of the scene with some objects at true poses other than nominal."""
    from cmmvision.sim.workspace import scene_bodies

    bodies, markers = scene_bodies(scene, poses)
    return renderer.render([*bodies, *extra], markers, rng=np.random.default_rng(seed)).image


def straight(start: Sequence[float], velocity: Sequence[float], n: int, *, t0: float = 0.0,
             rate_hz: float = 200.0) -> list[tuple[float, np.ndarray]]:
    """``n`` positions at ``rate_hz`` moving with constant velocity (mm/s) from ``start``."""
    s = np.asarray(start, dtype=np.float64)
    v = np.asarray(velocity, dtype=np.float64)
    return [(t0 + k / rate_hz, s + v * (k / rate_hz)) for k in range(n)]


class FakeGuard:
    """Records the blind hook calls a Guard would receive."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str | None]] = []
        self.blind: str | None = None

    def set_blind(self, reason: str) -> None:
        self.calls.append(("set", reason))
        self.blind = reason

    def clear_blind(self) -> None:
        self.calls.append(("clear", None))
        self.blind = None
