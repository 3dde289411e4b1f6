"""Where the data cmmvision ships is: presets, the demo cell, models, example checks.

The repository's top-level ``calibration/``, ``collision/`` and ``models/``
folders are the source of truth (docs/development.md: data, no Python).  The wheel
carries copies of them as package data under ``cmmvision/_data/`` (the
``force-include`` table of pyproject.toml), laid out as in the repository, so
the relative paths inside the files (``collision/demo/scene.toml`` names
``../../models/cmm/bridge.toml``) hold in both places.

:func:`data_path` is the one way to reach them: in a checkout (an editable
install, or ``PYTHONPATH`` pointing at the repository) the repository's
folders, otherwise the installed package data, read through
:mod:`importlib.resources`.  (An editable install also gets a copy under
``site-packages/cmmvision/_data``, since hatchling copies force-included files
into editable wheels too; the checkout's folders win, so edits show at once.)
"""

from __future__ import annotations

from functools import cache
from importlib import resources
from pathlib import Path

from cmmvision.exceptions import InputError

__all__ = ["DATA_FOLDERS", "checkout_root", "data_path", "data_root", "require"]

#: The shipped data folders (top-level in the repository, under ``_data/`` in the wheel).
DATA_FOLDERS: tuple[str, ...] = ("calibration", "collision", "models")


@cache
def checkout_root() -> Path | None:
    """The repository this package is imported from, or None for an installed package.

    A checkout is recognised by ``pyproject.toml`` and the data folders beside
    the ``cmmvision`` package folder.
    """
    root = Path(__file__).resolve().parents[1]
    if (root / "pyproject.toml").is_file() and all((root / d).is_dir() for d in DATA_FOLDERS):
        return root
    return None


@cache
def data_root() -> Path:
    """The folder holding ``calibration/``, ``collision/`` and ``models/``.

    The checkout's root when the package is imported from one, else the
    installed package's ``_data`` folder (which a broken install may lack:
    :func:`require` names it then).
    """
    root = checkout_root()
    if root is not None:
        return root
    # an unpacked wheel gives a real folder; the scene files' relative paths need one
    return Path(str(resources.files("cmmvision") / "_data"))


def require(path: Path) -> Path:
    """``path`` if it exists, else an :class:`InputError` saying the data is not installed.

    Raises
    ------
    InputError
        When ``path`` (a file of the shipped data) is missing.
    """
    if path.exists():
        return path
    raise InputError("shipped data file not found", file=path,
                     expected="an installed cmmvision wheel (its cmmvision/_data folder) "
                              "or a checkout of the repository; reinstall cmmvision")


def data_path(*parts: str) -> Path:
    """A file or folder of the shipped data, e.g. ``data_path("collision", "demo")``.

    Parameters
    ----------
    *parts : str
        Path components below the data root; the first is one of
        :data:`DATA_FOLDERS`.

    Returns
    -------
    Path
        The path (not checked: :func:`require` checks it).

    Raises
    ------
    ValueError
        If the first component is not a data folder.
    """
    if not parts or parts[0] not in DATA_FOLDERS:
        raise ValueError(f"data_path: the first part must be one of {DATA_FOLDERS}, "
                         f"got {parts[:1]}")
    return data_root().joinpath(*parts)
