"""Shared fixtures of the tracking tests: the paper's camera over a table, a small scene."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cmmvision.collision.scene import Scene, scene_from_dict
from cmmvision.frames import RigidTransform
from cmmvision.sim.workspace import (
    Body,
    WorkspaceRenderer,
    paper_workspace_camera,
    scene_bodies,
)

DICT = "DICT_APRILTAG_36h11"


def scene_dict() -> dict[str, Any]:
    """Two table-resting fixtures with markers, one free block with a marker, one plain box."""
    return {
        "units": "mm",
        "tracking": {"max_height_mm": 300.0, "max_deviation_mm": 2.0},
        "object": [
            {"name": "fixture-plate", "box_mm": [120.0, 80.0, 20.0],
             "translation_mm": [250.0, 300.0, 10.0], "euler_xyz_deg": [0.0, 0.0, 15.0],
             "marker": {"dictionary": DICT, "id": 7, "size_mm": 40.0,
                        "translation_mm": [0.0, 0.0, 10.0], "euler_xyz_deg": [0.0, 0.0, 0.0],
                        "rests_on_table": True}},
            {"name": "vise", "box_mm": [80.0, 60.0, 50.0],
             "translation_mm": [420.0, 380.0, 25.0], "euler_xyz_deg": [0.0, 0.0, -30.0],
             "marker": {"dictionary": DICT, "id": 9, "size_mm": 40.0,
                        "translation_mm": [0.0, 0.0, 25.0], "euler_xyz_deg": [0.0, 0.0, 90.0],
                        "rests_on_table": True}},
            {"name": "riser", "box_mm": [60.0, 60.0, 40.0],
             "translation_mm": [150.0, 450.0, 20.0], "euler_xyz_deg": [0.0, 0.0, 0.0]},
        ],
    }


def make_scene(data: Mapping[str, Any] | None = None, folder: Path | None = None) -> Scene:
    return scene_from_dict(data or scene_dict(), file=(folder or Path.cwd()) / "scene.toml")


def render_scene(renderer: WorkspaceRenderer, scene: Scene,
                 poses: Mapping[str, RigidTransform] | None = None,
                 extra: Sequence[Body] = (), seed: int = 0, **kwargs: Any) -> np.ndarray:
    """A frame of the scene with some objects at true poses other than nominal."""
    bodies, markers = scene_bodies(scene, poses)
    frame = renderer.render([*bodies, *extra], markers, rng=np.random.default_rng(seed), **kwargs)
    return frame.image


@pytest.fixture(scope="session")
def workspace() -> tuple[Any, RigidTransform, WorkspaceRenderer]:
    cam, cmm2camera = paper_workspace_camera()
    return cam, cmm2camera, WorkspaceRenderer(cam, cmm2camera)


@pytest.fixture(scope="session")
def empty_table(workspace: Any) -> np.ndarray:
    return workspace[2].render([], [], rng=np.random.default_rng(99)).image
