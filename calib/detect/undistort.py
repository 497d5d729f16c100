"""Lens undistortion of detected points from OpenCV intrinsics, in pixel units."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import ConfigError, InvalidInputError

__all__ = ["Undistorter"]

_K_KEYS = ("camera_matrix", "cameraMatrix", "K", "intrinsics")
_D_KEYS = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "D", "distortion")


def _node_value(node):  # noqa: ANN001, ANN202 - cv2.FileNode
    """An ``opencv-matrix`` node as an array, a plain (nested) sequence as a list."""
    if node.isMap():
        return node.mat()
    if node.isSeq():
        return [_node_value(node.at(i)) for i in range(node.size())]
    return node.real()


class Undistorter:
    """Undistort pixel points with OpenCV's camera model, staying in pixels.

    ``undistort_points`` applies ``cv2.undistortPoints(..., P=camera_matrix)``:
    points come back as ideal pixels of a distortion-free camera with the same
    camera matrix.

    Parameters
    ----------
    camera_matrix : array_like, shape (3, 3)
    dist_coeffs : array_like, shape (4,), (5,), (8,), (12,) or (14,)
    source : str
        Where the intrinsics came from (for messages).
    """

    def __init__(self, camera_matrix: ArrayLike, dist_coeffs: ArrayLike, source: str = "") -> None:
        k = np.asarray(camera_matrix, dtype=np.float64)
        d = np.asarray(dist_coeffs, dtype=np.float64).reshape(-1)
        where = f" in {source}" if source else ""
        if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise InvalidInputError(
                f"camera_matrix{where} must be a finite 3x3 matrix with fx, fy > 0, "
                f"got {k.tolist()}"
            )
        if d.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
            raise InvalidInputError(
                f"distortion_coefficients{where} must have 4, 5, 8, 12 or 14 finite values, "
                f"got {d.size}"
            )
        self.camera_matrix = k
        self.dist_coeffs = d
        self.source = source

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> Undistorter:
        """Read ``camera_matrix`` and ``distortion_coefficients`` from a file.

        Accepts OpenCV FileStorage YAML/XML/JSON (as written by ``cv2.FileStorage``
        after ``cv2.calibrateCamera``) and plain JSON with nested lists. Common
        alternative key names (``cameraMatrix``, ``K``, ``dist_coeffs``, ``D``) work.

        Raises
        ------
        ConfigError
            Missing or unreadable file, or missing/invalid keys; names file and key.
        """
        import cv2

        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"intrinsics file {str(p)!r} does not exist")
        k = d = None
        try:
            fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
            opened = fs.isOpened()
        except cv2.error:
            opened = False
        if opened:
            for key in _K_KEYS:
                node = fs.getNode(key)
                if not node.empty():
                    k = _node_value(node)
                    break
            for key in _D_KEYS:
                node = fs.getNode(key)
                if not node.empty():
                    d = _node_value(node)
                    break
            fs.release()
        if (k is None or d is None) and p.suffix.lower() == ".json":
            try:
                data = json.loads(p.read_text())
            except (OSError, ValueError) as exc:
                raise ConfigError(f"intrinsics file {str(p)!r} is not valid JSON: {exc}") from exc
            if isinstance(data, dict):
                k = next((data[x] for x in _K_KEYS if x in data), k)
                d = next((data[x] for x in _D_KEYS if x in data), d)
                k = k.get("data", k) if isinstance(k, dict) else k
                d = d.get("data", d) if isinstance(d, dict) else d
        if k is None:
            raise ConfigError(
                f"intrinsics file {str(p)!r}: no camera matrix (expected key 'camera_matrix')"
            )
        if d is None:
            raise ConfigError(
                f"intrinsics file {str(p)!r}: no distortion coefficients "
                "(expected key 'distortion_coefficients')"
            )
        k = np.asarray(k, dtype=np.float64)
        if k.size == 9:
            k = k.reshape(3, 3)
        try:
            return cls(k, d, source=str(p))
        except InvalidInputError as exc:
            raise ConfigError(str(exc)) from exc

    def undistort_points(self, pts: ArrayLike) -> NDArray[np.float64]:
        """Map distorted pixel points to ideal pixel points.

        Parameters
        ----------
        pts : array_like, shape (2,) or (N, 2)

        Returns
        -------
        ndarray, same shape as ``pts``
        """
        import cv2

        a = np.asarray(pts, dtype=np.float64)
        shape = a.shape
        if shape[-1:] != (2,):
            raise InvalidInputError(f"points must have shape (2,) or (N, 2), got {shape}")
        # the default criteria run 5 iterations only: iterate to convergence
        out = cv2.undistortPoints(
            a.reshape(-1, 1, 2), self.camera_matrix, self.dist_coeffs, None, None,
            self.camera_matrix, (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10),
        )
        return out.reshape(shape)

    def __repr__(self) -> str:
        return f"Undistorter(source={self.source!r}, dist_coeffs={self.dist_coeffs.tolist()})"
