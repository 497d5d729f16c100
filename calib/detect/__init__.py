"""Fiducial-mark detection with sub-pixel, perspective-unbiased centres.

One interface, two backends:

``"opencv"``
    ``cv2.aruco.ArucoDetector``: every ArUco dictionary and OpenCV's AprilTag
    families (:mod:`calib.detect.opencv_backend`).
``"apriltag"``
    The AprilTag 3 C library through ``apriltag-python``
    (:mod:`calib.detect.apriltag_backend`).

Conventions (the same for both backends, checked against rendered truth):

* Pixel coordinates are OpenCV's: the centre of the top-left pixel is (0, 0).
* ``Detection.corners`` are the outer corners of the black border in the fixed
  order **top-left, top-right, bottom-right, bottom-left of the mark as
  printed** (the official AprilTag image for AprilTag families, OpenCV's image
  for ArUco dictionaries). On an upright, unmirrored image this is clockwise on
  screen.
* ``Detection.center`` is the intersection of the diagonals, the exact image of
  the mark centre under any perspective (the mean of the corners is not).
* ``refine="edges"`` (default) refines the corners from the four border edges
  (:mod:`calib.detect.refine`); ``refine="library"`` keeps the library's corners.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.detect.families import (
    FAMILIES,
    Family,
    check_tag_id,
    known_families,
    resolve_family,
)
from calib.detect.image import image_name, load_image, to_gray8
from calib.detect.refine import center_from_corners, read_bits, refine_edges
from calib.detect.undistort import Undistorter
from calib.errors import (
    AmbiguousMarkError,
    ImageReadError,
    InsufficientDataError,
    InvalidInputError,
    NoMarkError,
    WrongIdError,
)

__all__ = [
    "Detection",
    "AveragedDetection",
    "detect",
    "detect_one",
    "average_detections",
    "refine_detection",
    "load_image",
    "to_gray8",
    "Undistorter",
    "resolve_family",
    "known_families",
    "FAMILIES",
    "BACKENDS",
    "REFINEMENTS",
]

BACKENDS = ("opencv", "apriltag")
REFINEMENTS = ("edges", "library")
FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Detection:
    """One detected mark.

    Attributes
    ----------
    family : str
        Canonical family name (``"tag36h11"``, ``"DICT_4X4_50"``).
    id : int
    corners : ndarray, shape (4, 2)
        Outer corners of the black border, px (OpenCV convention): top-left,
        top-right, bottom-right, bottom-left of the printed mark.
    center : ndarray, shape (2,)
        Intersection of the diagonals, px.
    decision_margin : float
        AprilTag: the library's decision margin. OpenCV: the smallest distance of
        a data cell's grey level from the black/white threshold, DN. Higher is safer.
    hamming : int
        Bits corrected to decode the id.
    sharpness : float
        Peak slope of the normalised edge profile, 1/px (≈ 1/(σ√(2π)) for a
        Gaussian blur σ); NaN when the edges could not be measured.
    backend : str
    contrast : float
        White minus black level at the border edges, DN of the 8-bit image.
    edge_rms : float
        RMS scatter of edge points about the fitted border lines, px.
    refined : bool
        True when the edge refinement succeeded. False: corners and centre are the
        decoder's quad (1-3 px off), not a precise measurement; the session skips
        such frames ("not refined").
    undistorted : bool
        True when corners and centre are ideal (undistorted) pixels.
    lens_refined : bool
        True when the mark was measured through a given lens (``lens=``): corners
        and centre are raw image pixels, the images through the lens of the ideal
        corners and of the ideal centre (the intersection of the ideal diagonals;
        not that of the raw corners, which a lens bends).
    """

    family: str
    id: int
    corners: FloatArray
    center: FloatArray
    decision_margin: float
    hamming: int
    sharpness: float
    backend: str
    contrast: float = float("nan")
    edge_rms: float = float("nan")
    refined: bool = False
    undistorted: bool = False
    lens_refined: bool = False

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (lists for arrays, None for NaN)."""

        def num(v: float) -> float | None:
            return None if not math.isfinite(v) else float(v)

        return {
            "family": self.family,
            "id": int(self.id),
            "center": [float(v) for v in self.center],
            "corners": [[float(a), float(b)] for a, b in self.corners],
            "decision_margin": num(self.decision_margin),
            "hamming": int(self.hamming),
            "sharpness": num(self.sharpness),
            "contrast": num(self.contrast),
            "edge_rms": num(self.edge_rms),
            "refined": bool(self.refined),
            "undistorted": bool(self.undistorted),
            "lens_refined": bool(self.lens_refined),
            "backend": self.backend,
        }


@dataclass(frozen=True, eq=False)
class AveragedDetection:
    """The average of k detections of the same mark at the same pose.

    Attributes
    ----------
    center : ndarray, shape (2,)
        Mean centre, px.
    scatter_px : float
        Per-frame scatter of the centre: sqrt(std_x² + std_y²) (ddof=1), px; NaN for n = 1.
    scatter_xy_px : ndarray, shape (2,)
        Per-axis standard deviation of the per-frame centres (ddof=1), px.
    sigma_center_px : ndarray, shape (2,)
        Standard error of the mean centre, ``scatter_xy_px / sqrt(n)``.
    n : int
    detection : Detection
        A detection with mean corners and centre (other fields from the first frame,
        ``decision_margin`` and ``sharpness`` the minimum over the frames that measured
        them, NaN if none did; ``refined`` only if every frame was).
    centers : ndarray, shape (n, 2)
        The per-frame centres.
    """

    center: FloatArray
    scatter_px: float
    scatter_xy_px: FloatArray
    sigma_center_px: FloatArray
    n: int
    detection: Detection
    centers: FloatArray = field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        fin = math.isfinite(self.scatter_px)
        return {
            "center": [float(v) for v in self.center],
            "scatter_px": float(self.scatter_px) if fin else None,
            "scatter_xy_px": [float(v) for v in self.scatter_xy_px] if fin else None,
            "n": self.n,
            "detection": self.detection.to_dict(),
        }


def _check_choice(value: str, allowed: Sequence[str], what: str) -> str:
    if value not in allowed:
        raise InvalidInputError(f"unknown {what} {value!r}; expected one of {', '.join(allowed)}")
    return value


def _raw(gray8: NDArray[np.uint8], fam: Family, backend: str, refine: str,
         tag_id: int | None, fast: bool) -> list[tuple]:
    if backend == "opencv":
        from calib.detect import opencv_backend

        if fast and refine == "edges" and tag_id is not None and min(gray8.shape) >= 400:
            # looking for one id: find quads at half resolution (corners within a pixel
            # are all the edge fit needs); full resolution when the id is not among them
            found = opencv_backend.detect_raw(gray8, fam, decimate=2)
            if any(i == tag_id for i, _ in found):
                return [(i, c, math.nan, -1) for i, c in found]
        return [(i, c, math.nan, -1) for i, c in opencv_backend.detect_raw(gray8, fam)]
    from calib.detect import apriltag_backend

    if fast and refine == "edges" and tag_id is not None:
        # looking for one id: quads found at half resolution are good enough to start
        # the edge fit from (4x faster); full resolution when the id is not among them
        found = apriltag_backend.detect_raw(gray8, fam, decimate=2.0)
        if any(d[0] == tag_id for d in found):
            return found
    return apriltag_backend.detect_raw(gray8, fam, decimate=1.0)


def _gray8(image: NDArray | str | os.PathLike[str]) -> NDArray[np.uint8]:
    """8-bit grayscale of an array or image file; a file whose pixels cannot be used
    (NaN, two channels, ...) is an ImageReadError naming the file."""
    if not isinstance(image, str | os.PathLike):
        return to_gray8(image)
    arr = load_image(image)
    try:
        return to_gray8(arr)
    except InvalidInputError as exc:
        raise ImageReadError(f"image file {str(image)!r} cannot be used: {exc}") from exc


def _n_cells(fam: Family) -> int:
    from calib.detect.families import cv_dictionary

    if fam.cv_name is not None:
        return int(cv_dictionary(fam.name).markerSize) + 2
    # AprilTag-only families: the black border spans width_at_border cells
    return {"tagCircle21h7": 5, "tagCircle49h12": 5, "tagStandard41h12": 5,
            "tagStandard52h13": 6, "tagCustom48h12": 6}.get(fam.name, 8)


def _hamming_cv(fam: Family, tag_id: int, bits: NDArray[np.uint8]) -> int:
    from calib.detect.families import cv_dictionary

    d = cv_dictionary(fam.name)
    b = bits[::-1, ::-1] if fam.cv_rotated_180 else bits
    return int(d.getDistanceToId(np.ascontiguousarray(b), int(tag_id), False))


def detect(
    image: NDArray | str | os.PathLike[str],
    *,
    family: str = "tag36h11",
    backend: str = "opencv",
    tag_id: int | None = None,
    undistorter: Undistorter | None = None,
    refine: str = "edges",
    lens: Any = None,
) -> list[Detection]:
    """Detect every mark of a family in an image (full-resolution search).

    Parameters
    ----------
    image : ndarray or path
        8/16-bit grayscale, BGR(A) colour, or a file path (see :func:`load_image`).
    family : str
        Any spelling accepted by :func:`resolve_family`.
    backend : {"opencv", "apriltag"}
    tag_id : int or None
        Keep only this id (None: all); must be in the family's id range.
    undistorter : Undistorter or None
        Return ideal (undistorted) pixel coordinates; the border lines are fitted
        to undistorted edge points, so the centre stays perspective-exact.
    refine : {"edges", "library"}
    lens : calib.lens.Lens or None
        The camera's lens (an estimate, or the truth on a simulated cell): the
        border is measured as the curved image of a straight square (see
        :mod:`calib.detect.refine`) but the results stay in raw image pixels:
        ``corners`` = distort(ideal corners), ``center`` = distort(ideal centre),
        ``lens_refined`` True. A lens fit given these centres sees no bias from the
        bent edges. Exclusive with ``undistorter``.

    Returns
    -------
    list of Detection
        Sorted by id, then by centre (y, x).

    Raises
    ------
    ImageReadError
        Unreadable file, or a file whose pixels cannot be used (NaN, 2 channels).
    InvalidInputError
        Unknown family, backend or refinement, a tag id out of the family's range,
        a bad image array, or both ``lens`` and ``undistorter``.
    """
    return _detect(image, family=family, backend=backend, tag_id=tag_id,
                   undistorter=undistorter, refine=refine, fast=False, lens=lens)


def _detect(
    image: NDArray | str | os.PathLike[str], *, family: str, backend: str,
    tag_id: int | None, undistorter: Undistorter | None, refine: str, fast: bool,
    lens: Any = None,
) -> list[Detection]:
    """:func:`detect`; ``fast``: with a ``tag_id``, quads from half resolution when the id
    is among them (a further, smaller copy of the id may then go unseen)."""
    fam = resolve_family(family)
    _check_choice(backend, BACKENDS, "backend")
    _check_choice(refine, REFINEMENTS, "refinement")
    _check_lens(lens, undistorter)
    if tag_id is not None:
        tag_id = check_tag_id(fam, tag_id)
    gray8 = _gray8(image)
    n_cells = _n_cells(fam)
    out = [
        _measure(gray8, fam, n_cells, tid, corners, margin, hamming, backend=backend,
                 refine=refine, undistorter=undistorter, lens=lens)
        for tid, corners, margin, hamming in _raw(gray8, fam, backend, refine, tag_id, fast)
        if tag_id is None or tid == tag_id
    ]
    out.sort(key=lambda d: (d.id, float(d.center[1]), float(d.center[0])))
    return out


def _check_lens(lens: Any, undistorter: Undistorter | None) -> None:
    if lens is None:
        return
    if undistorter is not None:
        raise InvalidInputError(
            "pass either lens= (results in raw image pixels) or undistorter= (results in "
            "ideal pixels), not both"
        )
    if not (callable(getattr(lens, "distort", None))
            and callable(getattr(lens, "undistort", None))):
        raise InvalidInputError(
            f"lens must have distort(xy) and undistort(xy) methods (calib.lens.Lens), got "
            f"{type(lens).__name__}"
        )


def _measure(
    gray8: NDArray[np.uint8], fam: Family, n_cells: int, tid: int, corners: FloatArray,
    margin: float, hamming: int, *, backend: str, refine: str,
    undistorter: Undistorter | None, lens: Any, read: bool = True,
) -> Detection:
    """One mark from the library's quad: edge refinement (through the lens or the
    undistorter when given), bits re-read on the refined corners, the centre."""
    corners = np.asarray(corners, dtype=np.float64)
    through = lens if lens is not None else undistorter
    sharp = contrast = edge_rms = math.nan
    refined = False
    ideal = None  # corners in ideal pixels (with a lens or an undistorter)
    image_corners = corners  # in the (distorted) image, for reading the bits
    if refine == "edges":
        fit = refine_edges(gray8, corners, n_cells, lens=through)
        if fit.ok:
            refined = True
            sharp, contrast, edge_rms = fit.sharpness, fit.contrast, fit.edge_rms
            if through is None:
                image_corners = fit.corners
            else:
                ideal = fit.corners
                image_corners = np.asarray(through.distort(ideal), dtype=np.float64)
    if through is not None and ideal is None:
        ideal = np.asarray(through.undistort(corners), dtype=np.float64)
    if read and backend == "opencv" and fam.cv_name is not None:
        try:
            bits, margin, _ = read_bits(gray8, image_corners, n_cells)
            hamming = _hamming_cv(fam, tid, bits)
        except Exception:  # noqa: BLE001 - diagnostics only, never fail a detection
            hamming = -1
    if lens is not None:
        final = image_corners
        center = np.asarray(lens.distort(center_from_corners(ideal)), dtype=np.float64)
    else:
        final = ideal if undistorter is not None else image_corners
        center = center_from_corners(final)
    return Detection(
        family=fam.name, id=int(tid), corners=np.asarray(final, dtype=np.float64),
        center=center.reshape(2), decision_margin=float(margin), hamming=int(hamming),
        sharpness=float(sharp), backend=backend, contrast=float(contrast),
        edge_rms=float(edge_rms), refined=refined, undistorted=undistorter is not None,
        lens_refined=lens is not None,
    )


def detect_one(
    image: NDArray | str | os.PathLike[str],
    *,
    family: str = "tag36h11",
    backend: str = "opencv",
    tag_id: int | None = None,
    undistorter: Undistorter | None = None,
    refine: str = "edges",
    lens: Any = None,
) -> Detection:
    """Detect exactly one mark (of ``tag_id`` if given).

    Parameters are those of :func:`detect`. With a ``tag_id`` (and ``refine="edges"``)
    quads are first searched at half resolution, which is 2-4x faster; only when the
    id is not among them, or when the edge fit from its half-resolution quad fails
    (that quad can be 1-3 px off), is the image searched at full resolution. When the
    edges still cannot be refined the detection is returned with ``refined`` False:
    its corners and centre are the library's quad, not a precise measurement (callers
    that need one must check ``refined``; the session skips such frames). A second copy of
    the id that is visible at half resolution raises AmbiguousMarkError; a second copy
    too small to be seen there (under about 30 px) is not noticed: use :func:`detect`,
    which always searches at full resolution, to list every copy.

    Raises
    ------
    NoMarkError
        No mark of the family at all.
    WrongIdError
        Marks found, none with ``tag_id``; the message lists the ids seen.
    AmbiguousMarkError
        More than one candidate; the message lists their centres.
    """
    name = image_name(image)
    fam = resolve_family(family)
    image = _gray8(image)  # once, for both searches below
    kw = dict(family=fam.name, backend=backend, undistorter=undistorter, refine=refine,
              lens=lens)
    dets = _detect(image, tag_id=tag_id, fast=True, **kw)  # with an id: the fast search
    if not dets:
        others = detect(image, **kw) if tag_id is not None else []
        if not others:
            raise NoMarkError(f"no {fam.name} mark found in {name} (backend {backend})")
        seen = sorted({d.id for d in others})
        raise WrongIdError(f"{fam.name} mark id {tag_id} not found in {name}; ids seen: {seen}")
    if len(dets) > 1:
        where = ", ".join(f"id {d.id} at ({d.center[0]:.1f}, {d.center[1]:.1f})" for d in dets)
        hint = (f"the id {tag_id} appears more than once: mask the image or cover the other "
                "copies" if tag_id is not None else "pass tag_id or mask the image")
        raise AmbiguousMarkError(
            f"{len(dets)} candidate {fam.name} marks in {name}: {where}; {hint}"
        )
    if not dets[0].refined and refine == "edges" and tag_id is not None:
        # the edge fit failed from the half-resolution quad (seen 3 in 324 rendered
        # frames): the full-resolution quad, refined again
        full = [d for d in _detect(image, tag_id=tag_id, fast=False, **kw) if d.refined]
        if len(full) == 1:
            return full[0]
    return dets[0]


def refine_detection(
    image: NDArray | str | os.PathLike[str],
    detection: Detection | ArrayLike,
    *,
    lens: Any = None,
    family: str | None = None,
    tag_id: int | None = None,
    backend: str = "opencv",
) -> Detection:
    """Measure a mark again from its recorded corners, without searching or decoding.

    The cheap step of "detect, fit the lens, re-detect with the estimated lens": the
    edge refinement of :func:`detect` restarted from the recorded corners (raw image
    pixels) through ``lens``. Nothing is decoded: id, family and backend come from
    ``detection`` (or the keywords), decision margin and Hamming distance are kept.

    Parameters
    ----------
    image : ndarray or path
        The frame the detection came from.
    detection : Detection or array_like, shape (4, 2)
        A detection in raw image pixels (``undistorted`` False), refined through a
        lens or not; or just its corners in the documented order (as a session's
        point record keeps them), with ``family`` and ``tag_id``.
    lens : calib.lens.Lens or None
        None measures without a lens (as :func:`detect` does).
    family, tag_id, backend
        The mark, when ``detection`` is an array of corners.

    Returns
    -------
    Detection
        As :func:`detect` with ``lens=`` returns it (``refined`` False when the edge
        fit failed: the recorded corners are kept, the centre still taken through
        the lens).

    Raises
    ------
    InvalidInputError
        An undistorted (ideal-pixel) detection, corners that are not (4, 2) finite
        numbers, corners without ``family`` and ``tag_id``, or a lens without
        distort/undistort.
    ImageReadError
        Unreadable image.
    """
    if isinstance(detection, Detection):
        if detection.undistorted:
            raise InvalidInputError(
                "refine_detection needs a detection in raw image pixels; this one is in "
                "ideal (undistorted) pixels"
            )
        fam_name, tid, backend = detection.family, detection.id, detection.backend
        corners = detection.corners
        margin, hamming = detection.decision_margin, detection.hamming
    else:
        if family is None or tag_id is None:
            raise InvalidInputError(
                "refine_detection given corners needs family= and tag_id= (or pass a Detection)"
            )
        corners = np.asarray(detection, dtype=np.float64)
        if corners.shape != (4, 2) or not np.all(np.isfinite(corners)):
            raise InvalidInputError(
                f"refine_detection needs 4 finite corners, shape (4, 2), got {corners.shape}"
            )
        fam_name, tid, margin, hamming = family, int(tag_id), math.nan, -1
        _check_choice(backend, BACKENDS, "backend")
    _check_lens(lens, None)
    fam = resolve_family(fam_name)
    gray8 = _gray8(image)
    return _measure(gray8, fam, _n_cells(fam), tid, corners, margin, hamming,
                    backend=backend, refine="edges", undistorter=None, lens=lens, read=False)


def average_detections(dets: Sequence[Detection]) -> AveragedDetection:
    """Average k detections of the same mark at the same pose.

    Parameters
    ----------
    dets : sequence of Detection
        Same family and id.

    Returns
    -------
    AveragedDetection

    Raises
    ------
    InsufficientDataError
        Empty sequence.
    InvalidInputError
        Not Detection objects, detections of different marks, or a mix of raw and
        undistorted detections.
    """
    dets = list(dets)
    if not dets:
        raise InsufficientDataError("average_detections needs at least one detection, got 0")
    bad = [i for i, d in enumerate(dets) if not isinstance(d, Detection)]
    if bad:
        raise InvalidInputError(
            f"average_detections needs Detection objects; item {bad[0]} is "
            f"{type(dets[bad[0]]).__name__}"
        )
    keys = {(d.family, d.id) for d in dets}
    if len(keys) > 1:
        raise InvalidInputError(
            f"average_detections needs detections of one mark, got {sorted(keys)}"
        )
    if len({d.undistorted for d in dets}) > 1:
        n_und = sum(d.undistorted for d in dets)
        raise InvalidInputError(
            f"average_detections: {n_und} of {len(dets)} detections are undistorted (ideal) "
            "pixels and the others raw pixels; detect all frames with the same undistorter"
        )
    if len({d.lens_refined for d in dets}) > 1:
        n_lens = sum(d.lens_refined for d in dets)
        raise InvalidInputError(
            f"average_detections: {n_lens} of {len(dets)} detections were measured through "
            "a lens and the others not; detect all frames with the same lens"
        )
    centers = np.array([d.center for d in dets], dtype=np.float64)
    corners = np.mean([d.corners for d in dets], axis=0)
    # through a lens the centre is not the raw corners' diagonal intersection: average it
    mean_center = centers.mean(axis=0) if dets[0].lens_refined else center_from_corners(corners)
    n = len(dets)
    if n > 1:
        sxy = centers.std(axis=0, ddof=1)
        scatter = float(np.hypot(*sxy))
    else:
        sxy = np.full(2, np.nan)
        scatter = math.nan
    first = dets[0]

    def worst(values: list[float]) -> float:  # the minimum over the frames that measured it
        v = np.asarray(values, dtype=np.float64)
        return float(v[np.isfinite(v)].min()) if np.isfinite(v).any() else math.nan

    avg = replace(
        first, corners=corners, center=mean_center,
        decision_margin=worst([d.decision_margin for d in dets]),
        sharpness=worst([d.sharpness for d in dets]),
        refined=all(d.refined for d in dets),
    )
    return AveragedDetection(
        center=avg.center, scatter_px=scatter, scatter_xy_px=sxy,
        sigma_center_px=sxy / math.sqrt(n), n=n, detection=avg, centers=centers,
    )
