"""Names that users give and files and recordings reuse (no heavy imports).

A camera's name (a session's ``[cameras]`` key, a scene's ``[[camera]] name``) also
names files (``calibration_{camera}.json``) and recording entity paths, so it is
kept to letters, digits, ``_``, ``.`` and ``-``.
"""

from __future__ import annotations

import re

#: A valid camera name.
CAMERA_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
#: What :data:`CAMERA_NAME` accepts, for messages.
CAMERA_NAME_EXPECTED = ("a name of letters, digits, '_', '.' and '-' (it names files and "
                        "recordings)")


def is_camera_name(value: object) -> bool:
    """Whether ``value`` is a string :data:`CAMERA_NAME` accepts."""
    return isinstance(value, str) and CAMERA_NAME.match(value) is not None
