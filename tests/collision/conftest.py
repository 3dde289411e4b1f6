"""The engine's contract suite runs once per collision backend (python-fcl and coal).

Modules that mark themselves with ``pytestmark = pytest.mark.usefixtures(
"engine_backend")`` run every test once per backend: an :class:`Engine` built
without a ``backend`` argument uses the one named in
``$CMMVISION_COLLISION_BACKEND``, which this fixture sets.  A backend whose
library is missing fails (no skip): CI installs ``cmmvision[coal]``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from cmmvision.collision import backends


@pytest.fixture(params=sorted(backends.BACKENDS), scope="module")
def engine_backend(request: pytest.FixtureRequest) -> Iterator[str]:
    name = str(request.param)
    backends.load(name)  # (raises, naming the extra, when the library is missing)
    old = os.environ.get(backends.ENV)
    os.environ[backends.ENV] = name
    try:
        yield name
    finally:
        if old is None:
            os.environ.pop(backends.ENV, None)
        else:
            os.environ[backends.ENV] = old
