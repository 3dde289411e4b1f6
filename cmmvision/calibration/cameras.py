"""The cameras of a cell: a scene's ``[[camera]]`` tables with their calibrations.

:func:`load_scene_cameras` turns the declarations of
:class:`cmmvision.collision.scene.Scene` (``scene.cameras``) into
:class:`CellCamera` values: the intrinsics (:class:`~cmmvision.camera.Camera`), the
pose ``cmm2camera`` and its 6x6 covariance, read from each camera's
``calibration.json``.  The monitor, the guard and the tracker take these (one
camera or several); the collision package only parses the declarations.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cmmvision.calibration.result import Calibration, load_calibration
from cmmvision.camera import Camera
from cmmvision.collision.scene import Scene, SceneCamera
from cmmvision.exceptions import InputError
from cmmvision.frames import RigidTransform


@dataclass(frozen=True)
class CellCamera:
    """One calibrated camera of the cell.

    Parameters
    ----------
    name : str
        The scene's ``[[camera]] name``.
    calibration : Calibration
        Its ``calibration.json``.
    calibration_path : Path
        Where that file is (absolute).
    source : str or None
        ``[[camera]] source``: a device index, ``"sim"``, or an absolute path to a
        video file or image folder; None when the scene gives none.
    reference : Path or None
        ``[[camera]] reference``: the empty-table image, absolute.
    """

    name: str
    calibration: Calibration
    calibration_path: Path
    source: str | None = None
    reference: Path | None = None

    @property
    def camera(self) -> Camera:
        """The intrinsics."""
        return self.calibration.camera

    @property
    def cmm2camera(self) -> RigidTransform:
        """``X_camera = R @ X_cmm + T``."""
        return self.calibration.cmm2camera

    @property
    def covariance(self) -> np.ndarray | None:
        """Covariance of ``(alpha, beta, gamma, tx, ty, tz)`` of ``cmm2camera``, shape (6, 6),
        rad and mm; None when the file has none."""
        return self.calibration.covariance


def load_scene_cameras(scene: Scene, names: Iterable[str] | None = None
                       ) -> tuple[CellCamera, ...]:
    """Load the calibration of every ``[[camera]]`` of ``scene`` (or of those named).

    Parameters
    ----------
    scene : Scene
    names : iterable of str, optional
        Only these cameras, in this order (default: all, in file order).

    Returns
    -------
    tuple of CellCamera
        Empty when the scene declares no camera.

    Raises
    ------
    InputError
        A name the scene does not declare (naming the scene's cameras); a missing
        calibration or reference file (naming the scene file and the camera's key);
        a bad or failed ``calibration.json`` (naming that file and its key).
    """
    declared = scene.cameras
    if names is None:
        chosen: list[SceneCamera] = list(declared)
    else:
        chosen = []
        for name in names:
            try:
                chosen.append(scene.camera(name))
            except KeyError:
                known = ", ".join(c.name for c in declared) or "none"
                raise InputError(f"no camera {name!r} in the scene", file=scene.path,
                                 where="[[camera]]",
                                 expected=f"one of the scene's cameras ({known})") from None
    out = []
    for decl in chosen:
        if not decl.calibration.is_file():
            raise InputError(f"calibration file not found: {decl.calibration}",
                             file=scene.path, where=f"{decl.where}.calibration",
                             expected="the camera's calibration.json (cmmvision calibrate "
                                      "writes it)")
        if decl.reference is not None and not decl.reference.is_file():
            raise InputError(f"reference image not found: {decl.reference}",
                             file=scene.path, where=f"{decl.where}.reference",
                             expected="an image of the empty table from this camera")
        cal = load_calibration(decl.calibration)
        out.append(CellCamera(decl.name, cal, decl.calibration, decl.source, decl.reference))
    return tuple(out)
