"""Shared fixtures."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import settings

from cmmvision.camera import Camera

# Property tests are reproducible in CI: the same examples every run, no example
# database carried between runs.
settings.register_profile("cmmvision", derandomize=True, database=None)
settings.load_profile("cmmvision")


@pytest.fixture
def paper_camera() -> Camera:
    """The seed paper's camera: 1280x1024, 5.3 um pixels, 6 mm lens, mild distortion."""
    return Camera.from_focal(1280, 1024, 6.0, 0.0053,
                             distortion=(-0.12, 0.08, 2e-4, -1e-4, -0.01),
                             principal_px=(641.3, 509.8))


@pytest.fixture
def wide_camera() -> Camera:
    """A short lens with strong distortion."""
    return Camera.from_focal(1280, 1024, 3.5, 0.0053,
                             distortion=(-0.32, 0.12, 5e-4, -3e-4, -0.02),
                             principal_px=(644.0, 515.0))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
