"""OpenCV ArUco backend (``cv2.aruco.ArucoDetector``, the OpenCV >= 4.7 object API).

Every ArUco dictionary and the AprilTag families OpenCV knows. OpenCV returns
corners clockwise from the top-left corner *of its own marker image*; for the
``DICT_APRILTAG_*`` dictionaries that image is the official one rotated by 180°,
so their corners are rolled by two to the fixed order of :mod:`calib.detect`.
Ids may come back as a 1-D array (OpenCV 5) or (N, 1) (OpenCV 4); both are handled.
OpenCV's coordinates already follow its own convention (pixel centre = integer).
"""

from __future__ import annotations

from functools import cache

import numpy as np
from numpy.typing import NDArray

from calib.detect.families import Family, cv_dictionary
from calib.errors import InvalidInputError

__all__ = ["detect_raw", "CORNER_REFINEMENTS", "make_detector"]

#: Names accepted for OpenCV's own corner refinement.
CORNER_REFINEMENTS = ("none", "subpix", "contour", "apriltag")


@cache
def make_detector(family: str, corner_refinement: str = "subpix"):  # noqa: ANN201 - cv2 type
    """A cached ``cv2.aruco.ArucoDetector`` for a canonical family name.

    ``corner_refinement="subpix"`` uses ``CORNER_REFINE_SUBPIX`` with a 9 px
    window and 0.001 px accuracy: measured best of OpenCV's methods on rendered
    truth (see README, section vision).
    """
    import cv2

    if corner_refinement not in CORNER_REFINEMENTS:
        raise InvalidInputError(
            f"unknown OpenCV corner refinement {corner_refinement!r}; "
            f"expected one of {', '.join(CORNER_REFINEMENTS)}"
        )
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = {
        "none": cv2.aruco.CORNER_REFINE_NONE,
        "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
        "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
        "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
    }[corner_refinement]
    params.cornerRefinementWinSize = 9
    params.cornerRefinementMinAccuracy = 0.001
    params.cornerRefinementMaxIterations = 100
    return cv2.aruco.ArucoDetector(cv_dictionary(family), params)


def detect_raw(
    gray8: NDArray[np.uint8], family: Family, corner_refinement: str = "subpix",
    decimate: int = 1,
) -> list[tuple[int, NDArray[np.float64]]]:
    """Run OpenCV and return ``(id, corners)`` with corners (4, 2) in the fixed order.

    Parameters
    ----------
    gray8 : ndarray of uint8, shape (H, W)
    family : Family
    corner_refinement : str
        One of :data:`CORNER_REFINEMENTS`.
    decimate : int
        Detect on the image area-averaged by this factor (corners are mapped back
        to full-resolution pixels: ``x = f·x' + (f - 1)/2``); 1 = full resolution.

    Returns
    -------
    list of (int, ndarray (4, 2))
    """
    import cv2

    det = make_detector(family.name, corner_refinement)
    f = int(decimate)
    if f > 1:
        h, w = gray8.shape[:2]
        small = cv2.resize(gray8[: h - h % f, : w - w % f], (w // f, h // f),
                           interpolation=cv2.INTER_AREA)
        corners, ids, _rejected = det.detectMarkers(small)
        corners = [np.asarray(c, np.float64) * f + (f - 1) / 2.0 for c in corners]
    else:
        corners, ids, _rejected = det.detectMarkers(gray8)
    if ids is None or len(corners) == 0:
        return []
    ids = np.asarray(ids).reshape(-1)
    out = []
    for i, c in zip(ids, corners, strict=True):
        c = np.asarray(c, dtype=np.float64).reshape(4, 2)
        if family.cv_rotated_180:
            c = np.roll(c, -2, axis=0)
        out.append((int(i), c))
    return out
