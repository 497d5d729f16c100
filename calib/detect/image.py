"""Image loading and conversion to the 8-bit grayscale the detectors want."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from calib.errors import ImageReadError, InvalidInputError

__all__ = ["load_image", "to_gray8", "image_name"]


def load_image(path: str | os.PathLike[str]) -> NDArray:
    """Read an image file as stored (8/16-bit, gray or colour).

    Parameters
    ----------
    path : str or path-like
        PNG, TIFF, JPEG, BMP or anything else OpenCV reads.

    Returns
    -------
    ndarray, shape (H, W) or (H, W, C)
        uint8 or uint16; colour images are BGR(A) as OpenCV reads them.

    Raises
    ------
    ImageReadError
        The file is missing, empty, or not a readable image; the message names it.
    """
    import cv2

    p = Path(path)
    if p.is_dir():
        raise ImageReadError(f"image file {str(p)!r} is a directory, not an image file")
    if not p.is_file():
        raise ImageReadError(f"image file {str(p)!r} does not exist or is not a file")
    try:
        empty = p.stat().st_size == 0
        data = np.fromfile(p, dtype=np.uint8)  # works with non-ASCII paths too
    except OSError as exc:  # permission denied, I/O error, file vanished
        raise ImageReadError(
            f"image file {str(p)!r} cannot be read: {exc.strerror or exc}"
        ) from exc
    if empty or data.size == 0:
        raise ImageReadError(f"image file {str(p)!r} is empty (0 bytes)")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise ImageReadError(
            f"image file {str(p)!r} is not a readable image (OpenCV cannot decode it)"
        )
    return img


def image_name(image: object) -> str:
    """A short description of an image argument for error messages."""
    if isinstance(image, str | os.PathLike):
        return repr(str(image))
    shape = getattr(image, "shape", None)
    return f"the image array of shape {shape}" if shape is not None else "the image"


def to_gray8(image: NDArray) -> NDArray[np.uint8]:
    """Convert an image array to contiguous 8-bit grayscale.

    Parameters
    ----------
    image : ndarray, shape (H, W), (H, W, 1), (H, W, 3) or (H, W, 4)
        uint8 is used as is; uint16, other integer and float images are scaled
        linearly so that their min..max spans 0..255 (a 12-bit camera stored in
        16 bits stays usable). Colour is BGR(A), OpenCV's order.

    Returns
    -------
    ndarray of uint8, shape (H, W)

    Raises
    ------
    InvalidInputError
        Wrong number of dimensions or channels, empty, boolean or complex data.
    """
    import cv2

    arr = np.asarray(image)
    if arr.size == 0:
        raise InvalidInputError(f"image is empty (shape {arr.shape})")
    if arr.dtype == bool or np.iscomplexobj(arr) or arr.dtype.kind not in "uif":
        raise InvalidInputError(f"image must have an integer or float dtype, got {arr.dtype}")
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim == 3 and arr.shape[2] in (3, 4):
        if arr.dtype not in (np.uint8, np.uint16, np.float32):
            arr = arr.astype(np.float32)
        code = cv2.COLOR_BGR2GRAY if arr.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        arr = cv2.cvtColor(np.ascontiguousarray(arr), code)
    if arr.ndim != 2:
        raise InvalidInputError(
            f"image must be 2-D grayscale or (H, W, 3|4) colour, got shape {np.shape(image)}"
        )
    if arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    f = arr.astype(np.float32)
    finite = np.isfinite(f)
    if not finite.all():
        raise InvalidInputError("image contains NaN or infinite values")
    lo, hi = float(f.min()), float(f.max())
    if hi <= lo:
        return np.zeros(f.shape, dtype=np.uint8)
    return np.clip(np.rint((f - lo) * (255.0 / (hi - lo))), 0, 255).astype(np.uint8)
