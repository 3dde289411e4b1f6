"""The camera model: OpenCV pinhole plus lens distortion, and ``camera.yaml`` I/O.

Image coordinates follow OpenCV (docs/formats/index.md): ``u`` right, ``v`` down, (0, 0)
the centre of the top-left pixel.  "Normalized" coordinates are the ideal
(undistorted) ``(x / z, y / z)`` of a camera-frame point; "ideal pixels" are
those mapped through the camera matrix without distortion.

Distortion is OpenCV's model (``cv2.projectPoints``) with 4, 5, 8, 12 or 14
coefficients.  Undistortion is a Newton iteration on the exact forward model
(Jacobians from ``cv2.projectPoints``), converged until the re-distorted point
is within ``tol_px`` (default 1e-9 px) of the measured one; OpenCV's own
``undistortPoints`` stops after a few fixed-point steps and leaves errors of
several thousandths of a pixel on short lenses.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cmmvision.exceptions import InputError

VALID_DISTORTION_COUNTS = (4, 5, 8, 12, 14)


def _as_px(points: Any, name: str = "points_px") -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 2:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {arr.shape}")
    return arr


@dataclass(frozen=True)
class Camera:
    """A calibrated camera (intrinsics only).

    Parameters
    ----------
    width, height : int
        Image size, px.
    matrix : ndarray, shape (3, 3)
        Camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (a skew is kept if given).
    distortion : ndarray, shape (n,)
        OpenCV distortion coefficients, n in (4, 5, 8, 12, 14); all zeros for none.
    pixel_size_mm : float or None
        Pixel pitch on the sensor, mm; needed for results in micrometres.
    """

    width: int
    height: int
    matrix: np.ndarray
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))
    pixel_size_mm: float | None = None

    def __post_init__(self) -> None:
        k = np.asarray(self.matrix, dtype=np.float64)
        d = np.asarray(self.distortion, dtype=np.float64).reshape(-1)
        if k.shape != (3, 3):
            raise ValueError(f"camera matrix must have shape (3, 3), got {k.shape}")
        if d.size not in VALID_DISTORTION_COUNTS:
            raise ValueError(
                f"distortion must have 4, 5, 8, 12 or 14 coefficients, got {d.size}"
            )
        if not (k[0, 0] > 0 and k[1, 1] > 0 and abs(k[2, 2] - 1.0) < 1e-12):
            raise ValueError("camera matrix needs fx > 0, fy > 0 and a last row (0, 0, 1)")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if self.pixel_size_mm is not None and not float(self.pixel_size_mm) > 0:
            raise ValueError(f"pixel_size_mm must be positive, got {self.pixel_size_mm}")
        object.__setattr__(self, "matrix", k)
        object.__setattr__(self, "distortion", d)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        if self.pixel_size_mm is not None:
            object.__setattr__(self, "pixel_size_mm", float(self.pixel_size_mm))

    # ------------------------------------------------------------------ basics
    @classmethod
    def from_focal(
        cls,
        width: int,
        height: int,
        focal_mm: float,
        pixel_size_mm: float,
        distortion: Any = (0.0, 0.0, 0.0, 0.0, 0.0),
        principal_px: tuple[float, float] | None = None,
    ) -> Camera:
        """A camera from its lens focal length and pixel pitch (square pixels)."""
        f_px = focal_mm / pixel_size_mm
        cx, cy = principal_px if principal_px is not None else ((width - 1) / 2, (height - 1) / 2)
        k = np.array([[f_px, 0.0, cx], [0.0, f_px, cy], [0.0, 0.0, 1.0]])
        return cls(width, height, k, np.asarray(distortion, dtype=np.float64), pixel_size_mm)

    @property
    def fx(self) -> float:
        return float(self.matrix[0, 0])

    @property
    def fy(self) -> float:
        return float(self.matrix[1, 1])

    @property
    def cx(self) -> float:
        return float(self.matrix[0, 2])

    @property
    def cy(self) -> float:
        return float(self.matrix[1, 2])

    @property
    def principal_px(self) -> np.ndarray:
        return np.array([self.cx, self.cy])

    @property
    def focal_px(self) -> float:
        """Mean focal length in pixels, ``(fx + fy) / 2``."""
        return 0.5 * (self.fx + self.fy)

    @property
    def focal_mm(self) -> float | None:
        """Focal length in mm (needs ``pixel_size_mm``)."""
        return None if self.pixel_size_mm is None else self.focal_px * self.pixel_size_mm

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.distortion != 0.0))

    def without_distortion(self) -> Camera:
        return Camera(self.width, self.height, self.matrix, np.zeros(5), self.pixel_size_mm)

    # -------------------------------------------------------------- projection
    def project(self, points_cam: Any) -> np.ndarray:
        """Project camera-frame points (mm) to captured (distorted) pixels.

        Parameters
        ----------
        points_cam : array_like, shape (N, 3), mm
            Points in the camera frame, ``z > 0``.

        Returns
        -------
        ndarray, shape (N, 2), px
        """
        pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        if pts.shape[0] == 0:
            return np.zeros((0, 2))
        out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.matrix, self.distortion)
        return out.reshape(-1, 2)

    def distort_normalized(self, xy: Any) -> np.ndarray:
        """Normalized ideal coordinates, shape (N, 2) -> captured pixels, shape (N, 2)."""
        n = _as_px(xy, "xy")
        return self.project(np.column_stack([n, np.ones(len(n))]))

    def _distort_with_jacobian(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pts = np.column_stack([xy, np.ones(len(xy))])
        out, jac = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.matrix, self.distortion)
        # Columns 3..5 are d(pixel)/d(tvec); with rvec = 0 and z = 1 the first two
        # equal d(pixel)/d(x_normalized), d(pixel)/d(y_normalized).
        j = jac[:, 3:5].reshape(-1, 2, 2)
        return out.reshape(-1, 2), j

    def ideal_px_to_normalized(self, px: Any) -> np.ndarray:
        """Ideal (undistorted) pixels -> normalized coordinates."""
        p = _as_px(px)
        kinv = np.linalg.inv(self.matrix)
        h = np.column_stack([p, np.ones(len(p))]) @ kinv.T
        return h[:, :2] / h[:, 2:3]

    def normalized_to_ideal_px(self, xy: Any) -> np.ndarray:
        """Normalized coordinates -> ideal (undistorted) pixels."""
        n = _as_px(xy, "xy")
        h = np.column_stack([n, np.ones(len(n))]) @ self.matrix.T
        return h[:, :2] / h[:, 2:3]

    def undistort_points(
        self, points_px: Any, *, tol_px: float = 1e-9, max_iter: int = 50,
        start: Any = None,
    ) -> np.ndarray:
        """Captured pixels -> normalized ideal coordinates, tightly converged.

        Newton's method on ``distort(x) = m`` starting from the distortion-free
        guess (or ``start``); each step uses the exact Jacobian of OpenCV's model.
        Points that do not converge to ``tol_px`` (outside the model's monotonic
        region) come back as NaN.

        Parameters
        ----------
        points_px : array_like, shape (N, 2), px
        tol_px : float
            Convergence threshold on the re-distorted point, px.
        start : array_like, shape (N, 2), or "opencv", optional
            Starting normalized coordinates (e.g. those of nearby points), or
            ``"opencv"``: OpenCV's ``undistortPoints`` (a few fixed-point steps,
            within about 1e-5 px on mild lenses): fewer Newton steps to the same
            tolerance.  A start more than 1 px off (or not finite) is replaced by
            the distortion-free guess, so a poor start costs one step, never the
            result.

        Returns
        -------
        ndarray, shape (N, 2)
            Normalized coordinates ``(x / z, y / z)``.
        """
        m = _as_px(points_px)
        x_free = self.ideal_px_to_normalized(m)
        x = x_free
        if not self.has_distortion or len(m) == 0:
            return x
        guarded = False
        if isinstance(start, str):
            if start != "opencv":
                raise ValueError(f"start must be an array or 'opencv', got {start!r}")
            try:
                start = cv2.undistortPoints(m.reshape(-1, 1, 2), self.matrix,
                                            self.distortion).reshape(-1, 2)
            except cv2.error:
                start = None
        if start is not None:
            x0 = np.asarray(start, dtype=np.float64).reshape(-1, 2)
            if x0.shape != x.shape:
                raise ValueError(f"start must have shape {x.shape}, got {x0.shape}")
            x = np.where(np.isfinite(x0), x0, x_free)
            guarded = True
        done = np.zeros(len(m), dtype=bool)
        # (with a start, one evaluation more: the check of the start itself)
        for _ in range(max_iter + int(guarded)):
            f, j = self._distort_with_jacobian(x)
            r = f - m
            err = np.hypot(r[:, 0], r[:, 1])
            if guarded:
                # a start more than 1 px off: from the distortion-free guess instead
                guarded = False
                bad = ~(err <= 1.0)
                if bad.any():
                    x = np.where(bad[:, None], x_free, x)
                    continue
            done = err < tol_px
            if done.all():
                break
            det = j[:, 0, 0] * j[:, 1, 1] - j[:, 0, 1] * j[:, 1, 0]
            det = np.where(np.abs(det) < 1e-300, np.nan, det)
            dx = (j[:, 1, 1] * r[:, 0] - j[:, 0, 1] * r[:, 1]) / det
            dy = (-j[:, 1, 0] * r[:, 0] + j[:, 0, 0] * r[:, 1]) / det
            step = np.column_stack([dx, dy])
            step[done] = 0.0
            x = x - step
        else:
            f, _ = self._distort_with_jacobian(x)
            done = np.hypot(*(f - m).T) < max(tol_px, 1e-6)
        x = x.copy()
        x[~done] = np.nan
        return x

    def undistort_to_ideal_px(self, points_px: Any, **kwargs: Any) -> np.ndarray:
        """Captured pixels -> ideal (undistorted) pixels of the same camera matrix."""
        return self.normalized_to_ideal_px(self.undistort_points(points_px, **kwargs))

    def rays(self, points_px: Any) -> np.ndarray:
        """Unit viewing rays (camera frame) through captured pixels, shape (N, 3)."""
        n = self.undistort_points(points_px)
        v = np.column_stack([n, np.ones(len(n))])
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    # --------------------------------------------------------------------- I/O
    def to_dict(self) -> dict[str, Any]:
        return {
            "image_width": self.width,
            "image_height": self.height,
            "camera_matrix": self.matrix.tolist(),
            "distortion_coefficients": self.distortion.tolist(),
            "pixel_size_mm": self.pixel_size_mm,
        }

    def to_yaml(self) -> str:
        """The text of ``camera.yaml`` exactly as docs/formats/camera.md shows it.

        Written by hand rather than by ``cv2.FileStorage`` because OpenCV 5 writes a
        ``%YAML 1.2`` header, while the format (and OpenCV 4 readers) use ``%YAML:1.0``;
        both OpenCV generations read this text back.
        """

        def mat(name: str, m: np.ndarray) -> str:
            vals = ", ".join(repr(float(v)) for v in m.ravel())
            return (f"{name}: !!opencv-matrix\n   rows: {m.shape[0]}\n   cols: {m.shape[1]}\n"
                    f"   dt: d\n   data: [ {vals} ]\n")

        text = "%YAML:1.0\n---\n"
        text += f"image_width: {self.width}\nimage_height: {self.height}\n"
        text += mat("camera_matrix", self.matrix)
        text += mat("distortion_coefficients", self.distortion.reshape(1, -1))
        if self.pixel_size_mm is not None:
            text += f"pixel_size_mm: {float(self.pixel_size_mm)!r}\n"
        return text

    def save(self, path: str | Path) -> None:
        """Write ``camera.yaml`` (OpenCV FileStorage YAML), docs/formats/camera.md."""
        from cmmvision.fileio import atomic_write

        atomic_write(path, self.to_yaml())

    @classmethod
    def load(cls, path: str | Path) -> Camera:
        """Read ``camera.yaml`` (FileStorage YAML/XML) or the same keys as plain JSON.

        Raises
        ------
        InputError
            Naming the file and key when the file is missing or malformed.
        """
        p = Path(path)
        if not p.is_file():
            raise InputError("file not found", file=p, expected="a camera.yaml file")
        text = p.read_text(errors="replace")
        if p.suffix.lower() == ".json" or text.lstrip().startswith("{"):
            try:
                data = json.loads(text)
            except json.JSONDecodeError as exc:
                raise InputError(
                    f"not valid JSON: {exc.msg}", file=p, where=f"line {exc.lineno}"
                ) from None
            if not isinstance(data, dict):
                raise InputError("not an object", file=p, expected="a JSON object")
            return cls._from_mapping(data, p)
        return cls._from_filestorage(p)

    @classmethod
    def _from_filestorage(cls, p: Path) -> Camera:
        try:
            fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
        except Exception as exc:  # cv2.error, or SystemError on binary garbage
            msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else "unreadable"
            raise InputError(f"not a readable OpenCV FileStorage file ({msg})", file=p) from None
        if not fs.isOpened():
            raise InputError("not a readable OpenCV FileStorage file", file=p)
        try:
            data: dict[str, Any] = {}
            for key in ("image_width", "image_height", "pixel_size_mm"):
                node = fs.getNode(key)
                if not node.empty():
                    if not node.isReal() and not node.isInt():
                        raise InputError("not a number", file=p, where=key, expected="a number")
                    data[key] = node.real()
            for key in ("camera_matrix", "distortion_coefficients"):
                node = fs.getNode(key)
                if node.empty():
                    continue
                if node.isSeq():
                    data[key] = [node.at(i).real() for i in range(node.size())]
                else:
                    mat = node.mat()
                    if mat is None:
                        raise InputError(
                            "not a matrix", file=p, where=key, expected="an !!opencv-matrix"
                        )
                    data[key] = np.asarray(mat, dtype=np.float64)
        finally:
            fs.release()
        return cls._from_mapping(data, p)

    @classmethod
    def _from_mapping(cls, data: dict[str, Any], p: Path) -> Camera:
        def number(key: str, required: bool = True) -> float | None:
            if key not in data or data[key] is None:
                if required:
                    raise InputError("missing key", file=p, where=key, expected="a number")
                return None
            try:
                return float(data[key])
            except (TypeError, ValueError):
                raise InputError("not a number", file=p, where=key, expected="a number") from None

        def matrix(key: str) -> np.ndarray:
            if key not in data:
                raise InputError(
                    "missing key", file=p, where=key,
                    expected="an !!opencv-matrix" if key == "camera_matrix" else "coefficients",
                )
            value = data[key]
            if isinstance(value, dict) and "data" in value:
                value = value["data"]
            try:
                return np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError("not numeric", file=p, where=key) from None

        width = number("image_width")
        height = number("image_height")
        k = matrix("camera_matrix")
        if k.size != 9:
            raise InputError(
                f"has {k.size} values", file=p, where="camera_matrix", expected="3x3 = 9 values"
            )
        d = matrix("distortion_coefficients").reshape(-1) if "distortion_coefficients" in data \
            else np.zeros(5)
        if d.size not in VALID_DISTORTION_COUNTS:
            raise InputError(
                f"has {d.size} values", file=p, where="distortion_coefficients",
                expected="4, 5, 8, 12 or 14 coefficients",
            )
        pix = number("pixel_size_mm", required=False)
        assert width is not None and height is not None
        if width != int(width) or height != int(height) or width <= 0 or height <= 0:
            raise InputError(
                f"bad image size {width}x{height}", file=p, where="image_width/image_height",
                expected="positive integers",
            )
        try:
            return cls(int(width), int(height), k.reshape(3, 3), d, pix)
        except ValueError as exc:
            raise InputError(str(exc), file=p, where="camera_matrix") from None
