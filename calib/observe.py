"""Observations: detection settings, frames -> observations (live points or a recorded folder)."""

from __future__ import annotations

import dataclasses
import math
import os
import threading
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.config import Config
from calib.errors import DetectionError, InvalidInputError, RecordingError
from calib.recording import FrameObs, PointRecord, read_poses

__all__ = [
    "DetectSettings",
    "Observation",
    "detect_settings",
    "detect_frames",
    "observations_from_records",
    "observations_from_folder",
    "FolderDetection",
    "detect_folder",
    "SKIP_KINDS",
    "skip_kind",
    "reason_text",
    "unrefined_reason",
    "leaves_folder",
    "duplicate_rows",
    "distinct_rows",
    "group_rows",
    "LensRemeasure",
    "frame_window",
    "lazy_remeasure",
    "mirrored_lens",
    "flip_detection",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class DetectSettings:
    """How marks are detected (from ``[mark]`` and ``camera.intrinsics``)."""

    family: str = "tag36h11"
    tag_id: int | None = None
    backend: str = "opencv"
    intrinsics: str | None = None

    def undistorter(self) -> Any:
        if not self.intrinsics:
            return None
        from calib.detect import Undistorter

        return Undistorter.from_file(self.intrinsics)


def detect_settings(cfg: Config) -> DetectSettings:
    """Detection settings of a configuration."""
    intr = str(cfg.resolve(cfg.camera.intrinsics)) if cfg.camera.intrinsics else None
    return DetectSettings(cfg.mark.family, cfg.mark.id, cfg.mark.backend, intr)


# =============================================================================== detection
def _side_px(corners: FloatArray) -> float:
    c = np.asarray(corners, dtype=float)
    return float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))


def detect_frames(
    images: Sequence[NDArray], names: Sequence[str], settings: DetectSettings,
    undistorter: Any = None, lens: Any = None, *, flip: bool = False,
) -> tuple[list[FrameObs], Any]:
    """Detect the mark in the frames of one point and average them.

    Parameters
    ----------
    images : sequence of ndarray
        The frames.
    names : sequence of str
        Their file names (recorded; used in messages).
    settings : DetectSettings
    undistorter : calib.detect.Undistorter or calib.lens.Lens, optional
        Detections in ideal (undistorted) pixels.
    lens : calib.lens.Lens, optional
        Measure the mark through this lens (its border as the curved image of a straight
        square, :func:`calib.detect.detect_one`'s ``lens=``); centres stay raw pixels.
        What ``calib check`` does with a lens calibration, so that it measures as the
        calibration's converged re-measurement did.
    flip : bool
        The frames are mirrored views of the printed mark (a camera looking up at it):
        AprilTag/ArUco decoders read only the printed side, so each frame is flipped
        left-right before detection (a lens with it, :func:`mirrored_lens`) and the
        detection flipped back (:func:`flip_detection`): results are always in the
        camera's own pixels.

    Returns
    -------
    frames : list of FrameObs
        One per image; ``ok`` false with the reason when no single mark was found or
        its edges could not be refined (see :func:`unrefined_reason`).
    average : calib.detect.AveragedDetection or None
        The average over the frames where the mark was found and refined (None if none).
    """
    from calib.detect import average_detections, detect_one

    frames: list[FrameObs] = []
    dets = []
    for img, name in zip(images, names, strict=True):
        width = int(img.shape[1])
        src, und, through = img, undistorter, lens
        if flip:
            src = np.ascontiguousarray(img[:, ::-1])
            und = None if und is None else mirrored_lens(und, width)
            through = None if through is None else mirrored_lens(through, width)
        try:
            d = detect_one(src, family=settings.family, backend=settings.backend,
                           tag_id=settings.tag_id, undistorter=und, lens=through)
        except DetectionError as exc:
            frames.append(FrameObs(name, False, f"{type(exc).__name__}: {exc}"))
            continue
        if not d.refined:
            frames.append(FrameObs(name, False, unrefined_reason(name)))
            continue
        side = _side_px(d.corners)  # (a mirror keeps it)
        if flip:
            d = flip_detection(d, width)
        dets.append(d)
        frames.append(FrameObs(
            name, True, None, [float(v) for v in d.center], np.asarray(d.corners).tolist(),
            side, _num(d.decision_margin), _num(d.sharpness),
        ))
    return frames, (average_detections(dets) if dets else None)


def mirrored_lens(lens: Any, width: int) -> Any:
    """The lens of the left-right flipped image (principal point mirrored, p2 negated).

    Raises
    ------
    InvalidInputError
        Not a :class:`calib.lens.Lens` (an intrinsics file's undistorter cannot be
        mirrored here).
    """
    from calib.lens import Lens

    if not isinstance(lens, Lens):
        raise InvalidInputError(f"a flipped camera needs its lens as calib.lens.Lens, got "
                                f"{type(lens).__name__}")
    return dataclasses.replace(lens, cx=(width - 1) - lens.cx, p2=-lens.p2)


def flip_detection(d: Any, width: int) -> Any:
    """A detection made on a left-right flipped image, in the original image's pixels
    (``u -> width - 1 - u``)."""
    w1 = float(width - 1)
    c = np.asarray(d.corners, dtype=float)
    corners = np.column_stack([w1 - c[:, 0], c[:, 1]])
    center = np.array([w1 - float(d.center[0]), float(d.center[1])])
    return dataclasses.replace(d, corners=corners, center=center)


def _num(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


# =============================================================================== skips
#: Why a frame was skipped, as :func:`skip_kind` names it (``kind`` in ``skipped``).
SKIP_KINDS = ("outside the folder", "file not found", "unreadable", "image size", "no mark",
              "wrong id", "ambiguous", "not refined", "other")

#: Head of the reason of a frame whose image size differs from the recording's.
ODD_SIZE = "OtherImageSize"

#: Head of the reason of a frame whose mark was found but whose border edges could not be
#: refined (its centre is the decoder's quad, 1-3 px off: never used as a measurement).
UNREFINED = "UnrefinedMark"


def unrefined_reason(name: str) -> str:
    """The skip reason of a frame whose mark's edges could not be refined."""
    return (f"{UNREFINED}: the border edges of the mark in {name} could not be refined "
            "(also at full resolution); its centre is not precise, frame not used")


def skip_kind(reason: str) -> str:
    """The kind of a skip reason (``"NoMarkError: ..."`` -> ``"no mark"``, see SKIP_KINDS)."""
    head, _, text = reason.partition(": ")
    if head == "OutsideFolder":
        return "outside the folder"
    if head == ODD_SIZE:
        return "image size"
    if head == "ImageReadError":
        return "file not found" if "does not exist" in text else "unreadable"
    kinds = {"NoMarkError": "no mark", "WrongIdError": "wrong id",
             "AmbiguousMarkError": "ambiguous", UNREFINED: "not refined"}
    return kinds.get(head, "no mark" if reason == "no mark" else "other")


def reason_text(reason: str) -> str:
    """A recorded skip reason in a person's words: without the machine-readable head the
    records keep for :func:`skip_kind` (``"ImageReadError: x.png does not exist"`` ->
    ``"x.png does not exist"``)."""
    head, sep, text = reason.partition(": ")
    known = (head.endswith("Error") and head.isidentifier()) or head in (
        "OutsideFolder", UNREFINED, ODD_SIZE)
    return text if sep and known else reason


def _skip(image: str, reason: str) -> dict[str, str]:
    return {"image": image, "reason": reason_text(reason), "kind": skip_kind(reason)}


def leaves_folder(name: str) -> bool:
    """True when a file name from ``poses.csv`` is absolute or climbs out of its folder.

    Lexical (either separator, a Windows drive too): a symlink inside the folder is the
    folder's own business.
    """
    import posixpath
    from pathlib import PurePosixPath, PureWindowsPath

    w = PureWindowsPath(name)
    if PurePosixPath(name).is_absolute() or w.drive or w.root:
        return True
    return posixpath.normpath(name.replace("\\", "/")).split("/")[0] == ".."


def duplicate_rows(rows: Sequence[Any]) -> list[str]:
    """Warnings for an image named on more than one row of ``poses.csv`` with another pose."""
    first: dict[str, Any] = {}
    out = []
    for r in rows:
        prev = first.setdefault(r.image, r)
        if prev is r:
            continue
        if (prev.x, prev.y, prev.theta) != (r.x, r.y, r.theta):
            th = lambda v: "" if v is None else f", θ {v:g}°"  # noqa: E731
            out.append(f"poses.csv lines {prev.line} and {r.line} both name {r.image} with "
                       f"different poses ({prev.x:g}, {prev.y:g}{th(prev.theta)}) and "
                       f"({r.x:g}, {r.y:g}{th(r.theta)}) mm: the same image cannot have "
                       "been taken at both; both rows are used")
    return out


#: Rows sharing a ``point`` id are frames of one point when their poses agree this well
#: (mm, degrees); farther apart they are different points (ids reused, files joined).
POINT_POSE_TOL = (0.05, 0.05)


def distinct_rows(rows: Sequence[Any]) -> tuple[list[Any], list[str]]:
    """The rows of ``poses.csv`` without exact repeats (the same image at the same pose,
    e.g. a row pasted twice: one frame counted twice would make its point's scatter and
    the fit's 1σ too small), and a warning naming the repeated lines."""
    seen: dict[tuple[Any, ...], Any] = {}
    kept, rep = [], []
    for r in rows:
        key = (r.image, r.x, r.y, r.theta, r.point)
        if key in seen:
            rep.append(f"{r.line} (= {seen[key].line})")
            continue
        seen[key] = r
        kept.append(r)
    if not rep:
        return kept, []
    more = " ..." if len(rep) > 10 else ""
    return kept, [f"poses.csv line(s) {', '.join(rep[:10])}{more} repeat an earlier row "
                  "exactly (the same image at the same pose): each used once"]


def group_rows(rows: Sequence[Any]) -> tuple[dict[Any, list[Any]], list[str]]:
    """Rows grouped into points: by ``point`` id (each row its own point without one), a
    group whose poses lie farther apart than :data:`POINT_POSE_TOL` split into one point
    per pose (a new id each, past the largest), with a warning for each such id."""
    groups: dict[Any, list[Any]] = {}
    for i, row in enumerate(rows):
        groups.setdefault(("p", row.point) if row.point is not None else ("r", i), []).append(row)
    ids = [r.point for r in rows if r.point is not None]
    next_id = max(ids, default=-1) + 1
    out: dict[Any, list[Any]] = {}
    warnings: list[str] = []
    tol_xy, tol_th = POINT_POSE_TOL
    for key, rs in groups.items():
        poses: list[list[Any]] = []
        for r in rs:
            for c in poses:
                c0 = c[0]
                if (math.hypot(r.x - c0.x, r.y - c0.y) <= tol_xy
                        and abs((r.theta or 0.0) - (c0.theta or 0.0)) <= tol_th):
                    c.append(r)
                    break
            else:
                poses.append([r])
        out[key] = poses[0]
        if len(poses) == 1:
            continue
        new = list(range(next_id, next_id + len(poses) - 1))
        next_id += len(poses) - 1
        for pid, c in zip(new, poses[1:], strict=True):
            out[("p", pid)] = [dataclasses.replace(r, point=pid) for r in c]
        far = max(math.hypot(r.x - rs[0].x, r.y - rs[0].y) for r in rs)
        where = "; ".join(f"lines {', '.join(str(r.line) for r in c)}" for c in poses)
        warnings.append(
            f"poses.csv: the rows of point {key[1]} are at {len(poses)} poses up to {far:.3f} "
            f"mm apart ({where}): not frames of one point, so not averaged; fitted as points "
            f"{', '.join(map(str, [key[1], *new]))}")
    return out, warnings


# =============================================================================== observations
@dataclass
class Observation:
    """One point ready for the fit.

    Attributes
    ----------
    index : int
    images : list of str
    pixel : ndarray, shape (2,)
        Mean detected centre, px.
    scatter_px : ndarray, shape (2,) or None
        Per-axis frame-to-frame scatter, px.
    stage : ndarray, shape (2,)
        Stage position at capture (read back), mm.
    commanded : ndarray, shape (2,) or None
    theta : float or None
        Stage θ at capture, degrees.
    side_px : float
        Mean side length of the detected mark, px.
    kind : str
        ``grid`` or ``theta`` (assigned by :func:`calib.solve.solve` when not known).
    corners : ndarray, shape (4, 2) or None
        The mark's corners, raw image pixels, in the detector's order (the same in every
        frame): the mean over the point's frames (None when not known). Through a lens
        (:class:`LensRemeasure`) they are the corners of the lens-refined border.
    approach : ndarray, shape (3,) or None
        The direction (+1, -1, 0) of the last move along x, y and θ onto the point, as the
        session recorded it (None: not recorded; :func:`calib.approach.approach_signs`
        derives it from the visiting order).
    """

    index: int
    images: list[str]
    pixel: FloatArray
    scatter_px: FloatArray | None
    stage: FloatArray
    commanded: FloatArray | None
    theta: float | None
    side_px: float
    kind: str = ""
    corners: FloatArray | None = None
    approach: FloatArray | None = None


def observations_from_records(
    records: Sequence[PointRecord],
) -> tuple[list[Observation], list[dict[str, str]]]:
    """Observations (and skipped frames) from a session's point records."""
    obs: list[Observation] = []
    skipped: list[dict[str, str]] = []
    for r in sorted(records, key=lambda r: r.index):
        skipped += [_skip(f.image, f.error or "no mark") for f in r.frames if not f.ok]
        if not r.ok:
            continue
        obs.append(_record_observation(r))
    return obs, skipped


def _record_observation(r: PointRecord) -> Observation:
    """The observation of one usable point record (as recorded: no re-measurement)."""
    ok = [f for f in r.frames if f.ok]
    sides = [f.side_px for f in ok if f.side_px is not None]
    corners = [np.asarray(f.corners, dtype=float) for f in ok if f.corners is not None]
    cmd = r.commanded
    return Observation(
        r.index, r.images, np.asarray(r.center, dtype=float),
        None if r.scatter_px is None or None in r.scatter_px
        else np.asarray(r.scatter_px, dtype=float),
        np.array([r.readback["x"], r.readback["y"]], dtype=float),
        np.array([cmd["x"], cmd["y"]], dtype=float),
        None if r.readback.get("theta") is None else float(r.readback["theta"]),
        float(np.mean(sides)) if sides else math.nan, r.kind,
        _mean_corners(corners),
        None if r.approach is None else np.array(
            [float(r.approach.get(a) or 0) for a in ("x", "y", "theta")]),
    )


def _mean_corners(corners: Sequence[FloatArray]) -> FloatArray | None:
    """Mean (4, 2) of per-frame corners (None without any, or when not all are (4, 2))."""
    if not corners or any(np.shape(c) != (4, 2) for c in corners):
        return None
    return np.mean(np.asarray(corners, dtype=float), axis=0)


def observations_from_folder(
    folder: str | Path, settings: DetectSettings, *, workers: int | None = None,
) -> tuple[list[Observation], list[dict[str, str]], tuple[int, int] | None]:
    """Re-detect every image of a recorded folder.

    Parameters
    ----------
    folder : str or Path
        A folder with ``poses.csv`` (columns ``image,x,y`` at least; see
        :mod:`calib.recording`) and the images it names.
    settings : DetectSettings
    workers : int, optional
        Detection threads (default: the number of CPUs, at most 8). OpenCV
        releases the GIL, so threads run in parallel.

    Returns
    -------
    observations : list of Observation
        One per point (rows sharing a ``point`` value are frames of one point;
        without that column every row is a point).
    skipped : list of dict
        ``{"image", "reason", "kind"}`` for every frame without a usable mark (``kind``
        one of :data:`SKIP_KINDS`; a name that leaves the folder is refused, never read).
    image_size : (int, int) or None
        (width, height) most of the readable images have (frames of another size are
        skipped with that reason).

    Raises
    ------
    RecordingError
        Missing or malformed ``poses.csv`` (names file, line and column).

    See Also
    --------
    detect_folder : the same, with each observation's frames (for :class:`LensRemeasure`).
    """
    d = detect_folder(folder, settings, workers=workers)
    return d.observations, d.skipped, d.image_size


@dataclass
class FolderDetection:
    """What :func:`detect_folder` found (see :func:`observations_from_folder`).

    ``frames[k]`` are the frames of ``observations[k]`` (the detections of its images,
    usable or not), from which :meth:`LensRemeasure.from_frames` re-measures them;
    ``windows`` the windows around their marks (:func:`frame_window`; none with
    ``camera.intrinsics``), cut while the images were in memory.
    """

    observations: list[Observation]
    skipped: list[dict[str, str]]
    image_size: tuple[int, int] | None
    frames: list[list[FrameObs]]
    windows: dict[str, tuple[NDArray, FloatArray]] = dataclasses.field(default_factory=dict)
    warnings: list[str] = dataclasses.field(default_factory=list)


def detect_folder(folder: str | Path, settings: DetectSettings, *,
                  workers: int | None = None) -> FolderDetection:
    """:func:`observations_from_folder`, with each observation's frames kept.

    Rows that repeat an earlier one exactly are used once, and rows sharing a ``point``
    id at poses far apart are separate points (:func:`distinct_rows`,
    :func:`group_rows`); frames whose size differs from the recording's (the size most
    of its images have) are skipped with that reason. ``warnings`` says each.
    """
    from collections import Counter

    from calib.detect import load_image

    f = Path(folder)
    if not f.is_dir():
        raise RecordingError(f"{f}: not a folder")
    rows, warnings = distinct_rows(read_poses(f / "poses.csv"))
    groups, split = group_rows(rows)
    warnings += split
    und = settings.undistorter()
    sizes: dict[str, tuple[int, int]] = {}
    lock = threading.Lock()
    windows: dict[str, tuple[NDArray, FloatArray]] = {}

    def work(key: Any, odd: Mapping[str, str] | None = None) -> tuple[list[FrameObs], Any]:
        imgs, names, errs = [], [], []
        for row in groups[key]:
            if leaves_folder(row.image):  # a recording's images are inside it
                errs.append(FrameObs(row.image, False, f"OutsideFolder: poses.csv line "
                                     f"{row.line} names a file outside {f}; refused"))
                continue
            if odd and row.image in odd:
                errs.append(FrameObs(row.image, False, odd[row.image]))
                continue
            try:
                img = load_image(f / row.image)
            except DetectionError as exc:
                errs.append(FrameObs(row.image, False, f"{type(exc).__name__}: {exc}"))
                continue
            with lock:
                sizes[row.image] = (int(img.shape[1]), int(img.shape[0]))
            imgs.append(img)
            names.append(row.image)
        frames, avg = detect_frames(imgs, names, settings, und)
        if und is None:
            for img, fr in zip(imgs, frames, strict=True):
                if fr.ok and fr.corners is not None:
                    with lock:
                        windows[fr.image] = frame_window(img, fr.corners)
        return errs + frames, avg

    n = workers or min(8, os.cpu_count() or 1)
    keys = list(groups)
    with ThreadPoolExecutor(max_workers=n) as pool:
        results = list(pool.map(work, keys))
    size = Counter(sizes.values()).most_common(1)[0][0] if sizes else None
    odd = {name: f"{ODD_SIZE}: {name} is {w}×{h} px, the recording's images are "
                 f"{size[0]}×{size[1]} px (another camera or resolution?); frame not used"
           for name, (w, h) in sizes.items() if size is not None and (w, h) != size}
    if odd:  # the points with such a frame, measured again without it
        for name in odd:
            windows.pop(name, None)
        for k, key in enumerate(keys):
            if any(r.image in odd for r in groups[key]):
                results[k] = work(key, odd)
    obs: list[Observation] = []
    skipped: list[dict[str, str]] = []
    kept: list[list[FrameObs]] = []
    for k, key in enumerate(keys):
        frames, avg = results[k]
        skipped += [_skip(fr.image, fr.error or "no mark") for fr in frames if not fr.ok]
        if avg is None:
            continue
        rs = [r for r in groups[key] if r.image not in odd]
        thetas = [r.theta for r in rs if r.theta is not None]
        sides = [fr.side_px for fr in frames if fr.ok and fr.side_px is not None]
        sc = avg.scatter_xy_px
        obs.append(Observation(
            rs[0].point if rs[0].point is not None else k, [r.image for r in rs],
            np.asarray(avg.center, dtype=float),
            None if not np.all(np.isfinite(sc)) else np.asarray(sc, dtype=float),
            np.array([np.mean([r.x for r in rs]), np.mean([r.y for r in rs])]), None,
            float(np.mean(thetas)) if thetas else None,
            float(np.mean(sides)) if sides else math.nan,
            corners=_mean_corners([np.asarray(fr.corners, dtype=float) for fr in frames
                                   if fr.ok and fr.corners is not None]),
        ))
        kept.append(frames)
    return FolderDetection(obs, skipped, size, kept, windows, warnings)


# =============================================================================== through a lens
class _Shifted:
    """A lens seen from a window whose origin is at ``offset`` of the full image."""

    def __init__(self, lens: Any, offset: FloatArray) -> None:
        self.lens, self.offset = lens, offset

    def distort(self, xy: Any) -> FloatArray:
        return np.asarray(self.lens.distort(np.asarray(xy) + self.offset)) - self.offset

    def undistort(self, xy: Any) -> FloatArray:
        return np.asarray(self.lens.undistort(np.asarray(xy) + self.offset)) - self.offset


@dataclass
class _Frame:
    point: int  # position in LensRemeasure.points
    image: str
    window: NDArray  # 8-bit gray around the recorded mark
    offset: FloatArray  # (x0, y0) of the window in the image
    corners: FloatArray  # recorded corners, raw image pixels


#: Margin (px) of the window kept around a frame's recorded corners.
_PAD = 16


def frame_window(image: NDArray, corners: Any) -> tuple[NDArray, FloatArray]:
    """The 8-bit window around a mark's ``corners`` (raw px) in ``image``, and its offset.

    What :class:`LensRemeasure` keeps of a frame; the session cuts it from the frame in
    memory (``windows=``) so that nothing is read back from disk.
    """
    from calib.detect import to_gray8

    corners = np.asarray(corners, dtype=np.float64)
    img = to_gray8(image)
    h, w = img.shape[:2]
    x0 = max(int(np.floor(corners[:, 0].min())) - _PAD, 0)
    y0 = max(int(np.floor(corners[:, 1].min())) - _PAD, 0)
    x1 = min(int(np.ceil(corners[:, 0].max())) + _PAD + 1, w)
    y1 = min(int(np.ceil(corners[:, 1].max())) + _PAD + 1, h)
    return np.ascontiguousarray(img[y0:y1, x0:x1]), np.array([x0, y0], dtype=np.float64)


def _window(folder: Path, image: str, corners: FloatArray) -> tuple[NDArray, FloatArray]:
    """:func:`frame_window` of a frame file (reads it)."""
    from calib.detect import load_image

    return frame_window(load_image(folder / image), corners)


class LensRemeasure:
    """Re-measure a session's recorded frames through a lens, cheaply and repeatedly.

    The step "re-detect with the estimated lens" of an iterated lens fit (detect ->
    fit the lens -> re-measure through it -> refit, to convergence; see
    :func:`calib.solve.solve`). Built once from the point records (or, offline, from
    :func:`detect_folder`): every frame image is read once (in threads) and only a
    window around its recorded corners is kept (a few kB each). Calling it with a lens
    re-runs the edge refinement (:func:`calib.detect.refine_detection`) on those
    windows through the lens, from the recorded corners: no search, no decoding, no
    file access; about 2-4 ms per frame.

    Parameters
    ----------
    folder : str or Path
        The session folder (image paths in the records are relative to it).
    records : sequence of PointRecord
        The recorded points; frames without a usable mark are left out (they are
        skipped already).
    settings : DetectSettings
        The mark's family and id.
    workers : int, optional
        Threads reading the images (default: the number of CPUs, at most 8).
    windows : mapping, optional
        ``image name -> (window, offset)`` already cut (:func:`frame_window`) from
        the frames in memory: those frames are not read again.

    Attributes
    ----------
    points : list of Observation
        The observations as recorded (the templates of every call's observations).
    frames : list
        The frames kept (one window each).
    lost : list of dict
        Frames that could not be read again (``{"image", "reason", "kind"}``); every
        call reports them among its skips.

    Raises
    ------
    InvalidInputError
        With ``camera.intrinsics`` (``settings.intrinsics``): the recorded corners are
        undistorted pixels, not the raw pixels a lens maps.

    Examples
    --------
    >>> remeasure = LensRemeasure(folder, recording.records.values(), settings)  # doctest: +SKIP
    >>> obs, skipped = remeasure(lens)  # Observations in raw pixels, centres via the lens
    """

    def __init__(self, folder: str | Path, records: Sequence[PointRecord],
                 settings: DetectSettings, *, workers: int | None = None,
                 windows: Mapping[str, tuple[NDArray, FloatArray]] | None = None) -> None:
        recs = sorted((r for r in records if r.ok), key=lambda r: r.index)
        self._build(folder, [_record_observation(r) for r in recs],
                    [r.frames for r in recs], settings, workers, windows)
        self.records = recs

    @classmethod
    def from_frames(cls, folder: str | Path, observations: Sequence[Observation],
                    frames: Sequence[Sequence[FrameObs]], settings: DetectSettings, *,
                    workers: int | None = None,
                    windows: Mapping[str, tuple[NDArray, FloatArray]] | None = None,
                    ) -> LensRemeasure:
        """From observations and their frames (:func:`detect_folder`; ``calib recalibrate``)."""
        self = cls.__new__(cls)
        self._build(folder, list(observations), list(frames), settings, workers, windows)
        self.records = []
        return self

    def _build(self, folder: str | Path, points: list[Observation],
               frames: list[Sequence[FrameObs]], settings: DetectSettings,
               workers: int | None,
               windows: Mapping[str, tuple[NDArray, FloatArray]] | None = None) -> None:
        if settings.intrinsics:
            raise InvalidInputError(
                "LensRemeasure needs corners in raw image pixels; with camera.intrinsics "
                f"({settings.intrinsics}) the recorded corners are undistorted pixels"
            )
        if len(points) != len(frames):
            raise InvalidInputError(f"LensRemeasure: {len(points)} observations but "
                                    f"{len(frames)} lists of frames")
        self.folder = Path(folder)
        self.settings = settings
        self.points = points
        todo = [(k, fr) for k, frs in enumerate(frames) for fr in frs
                if fr.ok and fr.corners is not None and not leaves_folder(fr.image)]

        def read(item: tuple[int, FrameObs]) -> _Frame | dict[str, str]:
            k, fr = item
            c = np.asarray(fr.corners, dtype=np.float64)
            if windows is not None and fr.image in windows:
                return _Frame(k, fr.image, *windows[fr.image], c)
            try:
                win, off = _window(self.folder, fr.image, c)
            except DetectionError as exc:  # the image is gone since it was detected
                return _skip(fr.image, f"{type(exc).__name__}: {exc}")
            return _Frame(k, fr.image, win, off, c)

        n = workers or min(8, os.cpu_count() or 1)
        with ThreadPoolExecutor(max_workers=n) as pool:
            got = list(pool.map(read, todo))
        self.frames = [g for g in got if isinstance(g, _Frame)]
        self.lost = [g for g in got if isinstance(g, dict)]

    def __call__(self, lens: Any = None) -> tuple[list[Observation], list[dict[str, str]]]:
        """Observations with every frame re-measured through ``lens`` (None: without one).

        Returns
        -------
        observations : list of Observation
            As :func:`observations_from_records`, with ``pixel`` the mean of the frames'
            centres through the lens (raw image pixels), their scatter, side and
            ``corners``. A point none of whose frames could be re-measured is left out.
        skipped : list of dict
            ``{"image", "reason", "kind"}`` for frames whose edges could not be refined
            again (kind ``not refined``) and frames that could not be read again
            (:attr:`lost`).
        """
        from calib.detect import refine_detection

        s = self.settings
        per_point: dict[int, list[tuple[FloatArray, float, FloatArray]]] = {}
        skipped: list[dict[str, str]] = list(self.lost)
        for f in self.frames:
            shifted = None if lens is None else _Shifted(lens, f.offset)
            d = refine_detection(f.window, f.corners - f.offset, lens=shifted,
                                 family=s.family, tag_id=int(s.tag_id or 0),
                                 backend=s.backend)
            if not d.refined:
                skipped.append(_skip(f.image, (
                    f"{UNREFINED}: the border edges of the mark in {f.image} could not be "
                    "refined again through the estimated lens; frame not used")))
                continue
            corners = np.asarray(d.corners, dtype=float)
            per_point.setdefault(f.point, []).append(
                (np.asarray(d.center) + f.offset, _side_px(corners), corners + f.offset))
        obs: list[Observation] = []
        for k, meas in sorted(per_point.items()):
            centres = np.array([m[0] for m in meas])
            sc = centres.std(axis=0, ddof=1) if len(meas) > 1 else None
            obs.append(dataclasses.replace(
                self.points[k], pixel=centres.mean(axis=0), scatter_px=sc,
                side_px=float(np.mean([m[1] for m in meas])),
                corners=_mean_corners([m[2] for m in meas]),
                stage=self.points[k].stage.copy(),
                commanded=None if self.points[k].commanded is None
                else self.points[k].commanded.copy(),
            ))
        return obs, skipped


def lazy_remeasure(build: Any, settings: DetectSettings) -> tuple[Any, str | None]:
    """A re-measure callable built on its first call (``build()`` -> LensRemeasure).

    For :func:`calib.solve.solve`'s ``remeasure``: reading the frames again is only
    worth it when a lens model is chosen. Returns ``(callable, None)``, or ``(None,
    reason)`` when the frames cannot be re-measured (``camera.intrinsics`` is set).
    """
    if settings.intrinsics:
        return None, (f"camera.intrinsics ({settings.intrinsics}) is set: the detected "
                      "corners are undistorted pixels, not the raw pixels a fitted lens maps")
    made: list[LensRemeasure] = []

    def remeasure(lens: Any) -> tuple[list[Observation], list[dict[str, str]]]:
        if not made:
            made.append(build())
        return made[0](lens)

    return remeasure, None
