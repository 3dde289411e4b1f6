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


@pytest.fixture(autouse=True, scope="session")
def _bvh_cache_in_tmp(tmp_path_factory: pytest.TempPathFactory):
    """The engine's BVH disk cache in a temporary folder, not the user's cache."""
    import os

    old = os.environ.get("CMMVISION_CACHE_DIR")
    os.environ["CMMVISION_CACHE_DIR"] = str(tmp_path_factory.mktemp("cmmvision-cache"))
    yield
    if old is None:
        os.environ.pop("CMMVISION_CACHE_DIR", None)
    else:
        os.environ["CMMVISION_CACHE_DIR"] = old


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


def _check_recording(path, command):
    """A command's recording: its default blueprint is in the file, its application is
    ``cmmvision-<command>``, and every entity path is one of docs/recordings.md's
    (:data:`cmmvision.viz.paths.DOCUMENTED`).  Returns the read-back contents."""
    from rerun.chunk import RrdReader

    from cmmvision.viz.paths import is_documented
    from cmmvision.viz.rerun_log import read_recording

    app = f"cmmvision-{command}"
    assert [b.application_id for b in RrdReader(str(path)).blueprints()] == [app]
    rec = read_recording(path)
    assert rec.application_id == app and rec.complete
    undocumented = sorted(e for e in rec.entities if not is_documented(e))
    assert undocumented == [], undocumented
    return rec


@pytest.fixture
def check_recording():
    """:func:`_check_recording` (blueprint, application, documented paths)."""
    return _check_recording
