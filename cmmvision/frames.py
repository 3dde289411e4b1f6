"""Rigid transforms and the seed paper's Euler angles.

Frames are named ``A2B``: ``cmm2camera`` maps CMM coordinates to camera
coordinates, ``X_camera = R @ X_cmm + T``.

The paper's equation 9 writes the rotation as ``R = Rz(gamma) Ry(beta) Rx(alpha)``:
first a rotation by alpha about the fixed x axis, then beta about the fixed y
axis, then gamma about the fixed z axis.  That is scipy's *extrinsic* ``'xyz'``
sequence, which is what every conversion here uses (no hand-written matrices).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from cmmvision.exceptions import InputError

EULER_SEQUENCE = "xyz"  # extrinsic: R = Rz(gamma) @ Ry(beta) @ Rx(alpha)


def as_points(points: Any, name: str = "points") -> np.ndarray:
    """Check and convert to a float64 array of shape (N, 3) (a single point gives N = 1).

    Raises
    ------
    ValueError
        If the input is not (3,) or (N, 3) or holds non-finite values.
    """
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 3:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} holds non-finite values")
    return arr


def euler_xyz_to_matrix(angles_rad: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rotation matrix of equation 9, ``Rz(gamma) @ Ry(beta) @ Rx(alpha)``.

    Parameters
    ----------
    angles_rad : array_like, shape (3,), rad
        ``(alpha, beta, gamma)``.

    Returns
    -------
    R : ndarray, shape (3, 3)
    """
    a = np.asarray(angles_rad, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"angles must have shape (3,), got {a.shape}")
    return Rotation.from_euler(EULER_SEQUENCE, a).as_matrix()


def matrix_to_euler_xyz(rotation: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_xyz_to_matrix`: ``(alpha, beta, gamma)`` in rad, shape (3,)."""
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3):
        raise ValueError(f"rotation must have shape (3, 3), got {r.shape}")
    return Rotation.from_matrix(r).as_euler(EULER_SEQUENCE)


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis * angle, rad), shape (3, 3)."""
    return Rotation.from_rotvec(np.asarray(rotvec, dtype=np.float64)).as_matrix()


def matrix_to_rotvec(rotation: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad) of a rotation matrix, shape (3,)."""
    return Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_rotvec()


def rotation_angle(rotation: np.ndarray) -> float:
    """Angle (rad, in [0, pi]) of a rotation matrix, exact down to rounding noise.

    ``atan2(|vee(R - R^T)| / 2, (trace(R) - 1) / 2)``: the sine comes from the
    skew part, the cosine from the trace, so small angles keep full relative
    precision (``arccos((trace - 1) / 2)`` cannot resolve angles below about
    2e-8 rad: its argument rounds to 1).

    Parameters
    ----------
    rotation : array_like, shape (3, 3)
    """
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3):
        raise ValueError(f"rotation must have shape (3, 3), got {r.shape}")
    s = 0.5 * float(np.linalg.norm([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]))
    c = 0.5 * (float(np.trace(r)) - 1.0)
    return float(np.arctan2(s, c))


def relative_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (rad) of ``a @ b.T``: how far rotation ``a`` is from rotation ``b``."""
    return rotation_angle(np.asarray(a, dtype=np.float64) @ np.asarray(b, dtype=np.float64).T)


def vector_angle(u: Sequence[float] | np.ndarray, v: Sequence[float] | np.ndarray) -> float:
    """Angle (rad, in [0, pi]) between two non-zero 3-vectors, ``atan2(|u x v|, u . v)``.

    Precise for nearly parallel vectors, where ``arccos`` of the dot product is not.
    """
    a = np.asarray(u, dtype=np.float64).reshape(3)
    b = np.asarray(v, dtype=np.float64).reshape(3)
    return float(np.arctan2(np.linalg.norm(np.cross(a, b)), float(a @ b)))


@dataclass(frozen=True)
class RigidTransform:
    """``x_B = rotation @ x_A + translation`` for a transform named ``A2B``.

    Parameters
    ----------
    rotation : ndarray, shape (3, 3)
        Proper rotation matrix.
    translation : ndarray, shape (3,), mm
    """

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation, dtype=np.float64).reshape(-1)
        if r.shape != (3, 3):
            raise ValueError(f"rotation must have shape (3, 3), got {r.shape}")
        if t.shape != (3,):
            raise ValueError(f"translation must have shape (3,), got {t.shape}")
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(t))):
            raise ValueError("transform holds non-finite values")
        if np.abs(r @ r.T - np.eye(3)).max() > 1e-6 or np.linalg.det(r) < 0:
            raise ValueError("rotation is not a proper orthonormal matrix")
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)

    @classmethod
    def identity(cls) -> RigidTransform:
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_euler_xyz(
        cls, angles_rad: Sequence[float] | np.ndarray, translation: Sequence[float] | np.ndarray
    ) -> RigidTransform:
        """From the paper's ``(alpha, beta, gamma)`` (rad) and a translation (mm)."""
        return cls(euler_xyz_to_matrix(angles_rad), np.asarray(translation, dtype=np.float64))

    @classmethod
    def from_euler_xyz_deg(
        cls, angles_deg: Sequence[float] | np.ndarray, translation: Sequence[float] | np.ndarray
    ) -> RigidTransform:
        """From ``euler_xyz_deg`` (degrees) as scene files write it, and a translation (mm)."""
        return cls.from_euler_xyz(np.deg2rad(np.asarray(angles_deg, dtype=np.float64)), translation)

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> RigidTransform:
        """From a 4x4 homogeneous matrix."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"matrix must have shape (4, 4), got {m.shape}")
        return cls(m[:3, :3], m[:3, 3])

    @property
    def euler_xyz_rad(self) -> np.ndarray:
        """``(alpha, beta, gamma)`` of equation 9, rad."""
        return matrix_to_euler_xyz(self.rotation)

    @property
    def euler_xyz_deg(self) -> np.ndarray:
        return np.rad2deg(self.euler_xyz_rad)

    def as_matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, points: Any) -> np.ndarray:
        """Transform points, shape (N, 3) -> (N, 3) (or (3,) -> (3,))."""
        arr = np.asarray(points, dtype=np.float64)
        single = arr.ndim == 1
        pts = as_points(arr)
        out = pts @ self.rotation.T + self.translation
        return out[0] if single else out

    def apply_vectors(self, vectors: Any) -> np.ndarray:
        """Rotate direction vectors (no translation)."""
        arr = np.asarray(vectors, dtype=np.float64)
        single = arr.ndim == 1
        out = as_points(arr, "vectors") @ self.rotation.T
        return out[0] if single else out

    def inverse(self) -> RigidTransform:
        """The transform ``B2A``."""
        rt = self.rotation.T
        return RigidTransform(rt, -rt @ self.translation)

    def __matmul__(self, other: RigidTransform) -> RigidTransform:
        """Composition: ``(B2C @ A2B)`` is ``A2C``."""
        return RigidTransform(
            self.rotation @ other.rotation, self.rotation @ other.translation + self.translation
        )

    def to_json(self) -> dict[str, Any]:
        """The ``cmm_to_camera`` object of docs/formats/calibration.md."""
        return {
            "rotation": self.rotation.tolist(),
            "translation_mm": self.translation.tolist(),
            "euler_xyz_rad": self.euler_xyz_rad.tolist(),
        }

    @classmethod
    def from_json(
        cls, obj: Any, *, file: str | Path | None = None, where: str = "cmm_to_camera"
    ) -> RigidTransform:
        """Read a ``cmm_to_camera`` object; ``rotation`` wins over ``euler_xyz_rad``.

        Raises
        ------
        InputError
            Naming the file and key when a value is missing or malformed.
        """
        if not isinstance(obj, Mapping):
            raise InputError("not an object", file=file, where=where, expected="a JSON object")
        try:
            t = np.asarray(obj["translation_mm"], dtype=np.float64)
        except KeyError:
            raise InputError("missing key", file=file, where=f"{where}.translation_mm") from None
        except (TypeError, ValueError):
            raise InputError(
                "not numeric", file=file, where=f"{where}.translation_mm", expected="3 numbers"
            ) from None
        if t.shape != (3,):
            raise InputError(
                f"has shape {t.shape}", file=file, where=f"{where}.translation_mm",
                expected="3 numbers",
            )
        try:
            if "rotation" in obj:
                key = "rotation"
                r = np.asarray(obj["rotation"], dtype=np.float64)
                if r.shape != (3, 3):
                    raise ValueError(f"has shape {r.shape}")
                return cls(r, t)
            key = "euler_xyz_rad"
            e = np.asarray(obj["euler_xyz_rad"], dtype=np.float64)
            return cls.from_euler_xyz(e, t)
        except KeyError:
            raise InputError(
                "missing key", file=file, where=f"{where}.rotation",
                expected="rotation (3x3) or euler_xyz_rad (3)",
            ) from None
        except (TypeError, ValueError) as exc:
            raise InputError(str(exc), file=file, where=f"{where}.{key}",
                             expected="a proper rotation") from None
