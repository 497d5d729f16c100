"""AprilTag backend: the AprilTag 3 C library through ``apriltag-python``.

Chosen over ``pupil-apriltags`` after measuring both (README, section vision):
on the real photos of ``../shared/real-images`` its corners match the AprilTag 3
reference corners to 0.0005 px mean (pupil-apriltags 0.0025 px, max 0.14 px), and
on rendered truth its centres scatter half as much. The old ``apriltag`` 0.0.16
package (AprilTag 2) is not used.

Conventions absorbed here:

* the C library measures from the pixel *corner* (centre of the top-left pixel
  = (0.5, 0.5)): every coordinate is shifted by -0.5 px to OpenCV's convention;
* it returns the corners counter-clockwise on screen from the bottom-left of the
  official tag image (``lb-rb-rt-lt``); they are reordered to the fixed order
  (top-left, top-right, bottom-right, bottom-left as printed).

Settings: the library's own edge refinement is on (on rendered truth it cuts
the library's centre error from 0.054 to 0.014 px rms at 200 px). Quads are found at
full resolution (``decimate=1``: at half resolution marks under ~30 px are
lost), except when :func:`calib.detect.detect` looks for one ``tag_id`` with
our edge refinement on top: then ``decimate=2`` first (4x faster, final error
unchanged since the initial corners only need to be within a pixel), and full
resolution if that id is not among the quads found.

One detector per (family, settings) is created per process and kept for its
lifetime (creating and destroying detectors repeatedly is what was seen
crashing a binding at interpreter exit). The C detector keeps per-call state,
so calls on one detector are serialised with a lock (threads stay safe).
"""

from __future__ import annotations

import threading
from functools import cache

import numpy as np
from numpy.typing import NDArray

from calib.detect.families import Family
from calib.errors import InvalidInputError

__all__ = ["detect_raw", "make_detector", "APRILTAG_TO_OPENCV"]

#: Offset from the AprilTag C library's pixel convention to OpenCV's, px.
APRILTAG_TO_OPENCV = -0.5

_ORDER = [3, 2, 1, 0]  # lb, rb, rt, lt  ->  lt, rt, rb, lb
_LOCK = threading.Lock()


@cache  # lru_cache is thread-safe: one detector per settings, created once
def make_detector(family: str, decimate: float = 1.0, refine_edges: bool = True):  # noqa: ANN201
    """A cached ``apriltag.apriltag`` detector (one thread, max 1 corrected bit)."""
    try:
        import apriltag
    except ImportError as exc:  # pragma: no cover - installed with calib
        raise InvalidInputError(
            "backend 'apriltag' needs the apriltag-python package (pip install apriltag-python)"
        ) from exc
    return apriltag.apriltag(family, threads=1, maxhamming=1, decimate=float(decimate),
                             blur=0.0, refine_edges=bool(refine_edges))


def detect_raw(
    gray8: NDArray[np.uint8], family: Family, *, decimate: float = 1.0,
    refine_edges: bool = True,
) -> list[tuple[int, NDArray[np.float64], float, int]]:
    """Run the C library; return ``(id, corners, decision_margin, hamming)`` per tag.

    Corners are (4, 2) in the fixed order and OpenCV's pixel convention.
    """
    if family.apriltag_name is None:
        raise InvalidInputError(
            f"marker family {family.name!r} is an ArUco dictionary; the apriltag backend "
            "reads AprilTag families only (use backend='opencv')"
        )
    det = make_detector(family.apriltag_name, float(decimate), bool(refine_edges))
    out = []
    with _LOCK:
        found = det.detect(gray8)
    for d in found:
        c = np.asarray(d["lb-rb-rt-lt"], dtype=np.float64).reshape(4, 2)[_ORDER]
        out.append((int(d["id"]), c + APRILTAG_TO_OPENCV, float(d["margin"]), int(d["hamming"])))
    return out
