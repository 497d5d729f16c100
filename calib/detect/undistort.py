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
    """A FileStorage node as an array or (nested) list of numbers.

    ``!!opencv-matrix`` nodes (``rows``, ``cols``, ``dt``, ``data``), maps with
    ``rows``/``cols``/``data`` but no ``dt`` (ROS camera_info YAML) and plain
    (nested) sequences. Raises ``ValueError`` for anything else.
    """
    if node.isMap():
        if node.getNode("dt").empty() and not node.getNode("data").empty():
            data = np.asarray(_node_value(node.getNode("data")), dtype=np.float64)
            rows, cols = node.getNode("rows"), node.getNode("cols")
            if not rows.empty() and not cols.empty():
                data = data.reshape(int(rows.real()), int(cols.real()))
            return data
        mat = node.mat()
        if mat is None:
            raise ValueError("a map that is not an opencv-matrix")
        return mat
    if node.isSeq():
        return [_node_value(node.at(i)) for i in range(node.size())]
    if node.isInt() or node.isReal():
        return node.real()
    raise ValueError("not a number, a list of numbers or an opencv-matrix")


def _find(getter, keys: tuple[str, ...], what: str, path: str):  # noqa: ANN001, ANN202
    """The first of ``keys`` present, converted by ``getter(key)`` (None if absent)."""
    for key in keys:
        try:
            value = getter(key)
        except (ValueError, TypeError) as exc:
            raise ConfigError(
                f"intrinsics file {path!r}: key {key!r} ({what}) is not readable as a "
                f"matrix of numbers: {exc}"
            ) from exc
        except Exception as exc:  # noqa: BLE001 - cv2.error and friends from a malformed node
            raise ConfigError(
                f"intrinsics file {path!r}: key {key!r} ({what}) is not a valid matrix "
                f"({type(exc).__name__}: {str(exc).strip().splitlines()[-1][:200]})"
            ) from exc
        if value is not None:
            return key, value
    return None, None


def _as_float_array(value, key: str, path: str) -> NDArray[np.float64]:  # noqa: ANN001
    if isinstance(value, dict):
        value = value.get("data", value)
    try:
        return np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError) as exc:
        raise ConfigError(
            f"intrinsics file {path!r}: key {key!r} must be a matrix of numbers "
            f"(nested lists, or a dict with 'data'), got {str(value)[:80]}"
        ) from exc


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
        where = str(p)
        if not p.is_file():
            raise ConfigError(f"intrinsics file {where!r} does not exist or is not a file")
        if p.stat().st_size == 0:
            raise ConfigError(f"intrinsics file {where!r} is empty")
        k = d = None
        k_key, d_key = _K_KEYS[0], _D_KEYS[0]
        fs = None
        try:
            fs = cv2.FileStorage(where, cv2.FILE_STORAGE_READ)
            opened = fs.isOpened()
            top_is_map = opened and fs.root().isMap()
        except Exception:  # noqa: BLE001 - cv2.error or SystemError on a file it cannot parse
            opened = top_is_map = False
        parse_error = opened and not top_is_map
        if top_is_map:
            def node(key: str):  # noqa: ANN202
                n = fs.getNode(key)
                return None if n.empty() else _node_value(n)

            try:
                k_key, k = _find(node, _K_KEYS, "camera matrix", where)
                d_key, d = _find(node, _D_KEYS, "distortion coefficients", where)
            finally:
                fs.release()
        if (k is None or d is None) and p.suffix.lower() == ".json":
            try:
                data = json.loads(p.read_text())
            except (OSError, ValueError) as exc:
                raise ConfigError(f"intrinsics file {where!r} is not valid JSON: {exc}") from exc
            if not isinstance(data, dict):
                raise ConfigError(
                    f"intrinsics file {where!r}: expected a JSON object with keys "
                    f"'camera_matrix' and 'distortion_coefficients', got {type(data).__name__}"
                )
            k_key, k = _find(data.get, _K_KEYS, "camera matrix", where)
            d_key, d = _find(data.get, _D_KEYS, "distortion coefficients", where)
        elif not opened or parse_error:
            raise ConfigError(
                f"intrinsics file {where!r} is not readable as OpenCV FileStorage "
                "YAML/XML/JSON (a map with keys 'camera_matrix' and 'distortion_coefficients')"
            )
        if k is None:
            raise ConfigError(
                f"intrinsics file {where!r}: no camera matrix (expected key 'camera_matrix'; "
                f"also accepted: {', '.join(_K_KEYS[1:])})"
            )
        if d is None:
            raise ConfigError(
                f"intrinsics file {where!r}: no distortion coefficients "
                f"(expected key 'distortion_coefficients'; also accepted: "
                f"{', '.join(_D_KEYS[1:])})"
            )
        k = _as_float_array(k, k_key, where)
        d = _as_float_array(d, d_key, where)
        if k.size == 9:
            k = k.reshape(3, 3)
        try:
            return cls(k, d, source=where)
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

    def undistort(self, pts: ArrayLike) -> NDArray[np.float64]:
        """Alias of :meth:`undistort_points` (the lens interface of :mod:`calib.detect.refine`)."""
        return self.undistort_points(pts)

    def distort(self, pts: ArrayLike) -> NDArray[np.float64]:
        """Map ideal pixel points to distorted (raw) pixel points: ``cv2.projectPoints``.

        Parameters
        ----------
        pts : array_like, shape (..., 2)

        Returns
        -------
        ndarray, same shape as ``pts``
        """
        import cv2

        a = np.asarray(pts, dtype=np.float64)
        shape = a.shape
        if shape[-1:] != (2,):
            raise InvalidInputError(f"points must have shape (..., 2), got {shape}")
        k = self.camera_matrix
        flat = a.reshape(-1, 2)
        xn = (flat[:, 0] - k[0, 2] - k[0, 1] * (flat[:, 1] - k[1, 2]) / k[1, 1]) / k[0, 0]
        yn = (flat[:, 1] - k[1, 2]) / k[1, 1]
        obj = np.column_stack([xn, yn, np.ones_like(xn)]).reshape(-1, 1, 3)
        out, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), k, self.dist_coeffs)
        return out.reshape(shape)

    def __repr__(self) -> str:
        return f"Undistorter(source={self.source!r}, dist_coeffs={self.dist_coeffs.tolist()})"
