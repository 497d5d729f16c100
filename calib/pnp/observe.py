"""The cell's detect steps: frames of one point -> the slide's mark or the nozzle tip.

The mark goes through :func:`calib.observe.detect_frames` (the session's frame loop; a
camera that looks up sees the printed mark mirrored: ``flip``), the point's centre the
mean of the frames' centres. The nozzle tip is a dark disc on a lit background: its
centre is the intensity-weighted centroid of the darkening in a disc-sized window
(unbiased for any symmetric blur), started from the largest dark blob.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.errors import DetectionError, NoMarkError
from calib.observe import DetectSettings
from calib.recording import FrameObs

__all__ = ["detect_mark_frames", "flip_hint", "FLIP_HINT",
           "detect_disc", "detect_tip_frames", "settings_for",
           "MarkFrames", "TipFrames"]

FloatArray = NDArray[np.float64]


def _mean(frames: Sequence[FrameObs]) -> tuple[list[float] | None, list[float] | None]:
    ok = [f for f in frames if f.ok and f.center is not None]
    if not ok:
        return None, None
    c = np.array([f.center for f in ok], dtype=float)
    scatter = c.std(axis=0, ddof=1) if len(c) > 1 else np.full(2, math.nan)
    return c.mean(axis=0).tolist(), scatter.tolist()


def detect_mark_frames(images: Sequence[NDArray], names: Sequence[str],
                       settings: DetectSettings, *, flip: bool = False, lens: Any = None,
                       flip_key: str | None = None
                       ) -> tuple[list[FrameObs], list[float] | None, list[float] | None]:
    """Detect the slide's mark in each frame (ideal pixels when ``lens`` is given).

    With ``flip_key`` (``"head_camera.flip"``), when no frame shows the mark the first
    one is tried the other way round (mirrored when ``flip`` is off, as it is when on):
    if the mark decodes so, every frame's reason ends with "set `flip_key = ...`".

    Returns
    -------
    frames : list of FrameObs
    center, scatter_px : list or None
        Mean centre and per-axis scatter over the frames where the mark was found.
    """
    from calib.observe import detect_frames

    frames, _ = detect_frames(images, names, settings, lens, flip=flip)
    c, s = _mean(frames)
    if c is None and flip_key is not None and images:
        hint = flip_hint(images[0], settings, flip=flip, key=flip_key)
        if hint is not None:
            frames = [dataclasses.replace(f, error=f"{f.error}; {hint}") for f in frames]
    return frames, c, s


#: The words that end a frame's reason when its mark reads only the other way round.
FLIP_HINT = "the mark reads only in the mirrored image"


def flip_hint(image: NDArray, settings: DetectSettings, *, flip: bool, key: str
              ) -> str | None:
    """"set flip" when the mark decodes in the image flipped the other way, else None.

    AprilTag and ArUco decoders read only the printed side of a tag: a camera whose image
    is mirrored (looking up at the mark, or a driver that mirrors) finds no mark at all.
    """
    from calib.detect import detect_one

    src = np.ascontiguousarray(image[:, ::-1]) if not flip else image
    try:
        detect_one(src, family=settings.family, backend=settings.backend,
                   tag_id=settings.tag_id)
    except DetectionError:
        return None
    return (f"{FLIP_HINT if not flip else 'the mark reads only unmirrored'}: set "
            f"`{key} = {'true' if not flip else 'false'}`")


def detect_disc(image: NDArray, diameter_px: float) -> FloatArray:
    """Centre of a dark disc (the nozzle tip seen from below), pixels.

    Raises
    ------
    NoMarkError
        No dark blob of about the expected size.
    """
    import cv2

    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 3:
        img = img.mean(axis=2)
    bg = float(np.median(img))
    lo = float(np.percentile(img, 0.05))
    if bg - lo < 20:
        raise NoMarkError("no dark disc (nozzle tip) in the image: nothing darker than the "
                          "background")
    mask = (img < (bg + lo) / 2).astype(np.uint8)
    n, _, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
    want = math.pi * (diameter_px / 2) ** 2
    best, err = None, math.inf
    for i in range(1, n):
        area = float(stats[i, cv2.CC_STAT_AREA])
        e = abs(math.log(max(area, 1.0) / want))
        if e < err:
            best, err = i, e
    if best is None or err > math.log(3.0):
        raise NoMarkError(f"no dark disc of about {diameter_px:.0f} px (nozzle tip) in the image")
    c = np.asarray(cents[best], dtype=float)
    r = diameter_px / 2 + 6.0
    h, w = img.shape
    for _ in range(3):
        x0, x1 = max(int(c[0] - r), 0), min(int(c[0] + r) + 2, w)
        y0, y1 = max(int(c[1] - r), 0), min(int(c[1] + r) + 2, h)
        yy, xx = np.mgrid[y0:y1, x0:x1]
        inside = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 <= r**2
        wgt = (bg - img[y0:y1, x0:x1]) * inside
        tot = float(wgt.sum())
        if tot <= 0:
            break
        c = np.array([float((wgt * xx).sum() / tot), float((wgt * yy).sum() / tot)])
    return c


def detect_tip_frames(images: Sequence[NDArray], names: Sequence[str], diameter_px: float,
                      lens: Any = None
                      ) -> tuple[list[FrameObs], list[float] | None, list[float] | None]:
    """Detect the nozzle tip in each frame (like :func:`detect_mark_frames`)."""
    frames = []
    for img, name in zip(images, names, strict=True):
        try:
            c = detect_disc(img, diameter_px)
            if lens is not None:
                c = np.asarray(lens.undistort(c), float).reshape(2)
        except DetectionError as exc:
            frames.append(FrameObs(name, False, f"{type(exc).__name__}: {exc}"))
            continue
        frames.append(FrameObs(name, True, None, [float(c[0]), float(c[1])], None,
                               float(diameter_px)))
    c, s = _mean(frames)
    return frames, c, s


def settings_for(cfg: Any) -> DetectSettings:
    """Detection settings of the slide's mark."""
    s = cfg.slide
    return DetectSettings(s.family, s.id, s.backend, None)


class MarkFrames:
    """The detect step of a cell point that sees the slide's mark (:func:`detect_mark_frames`)."""

    def __init__(self, settings: DetectSettings, *, flip: bool = False, lens: Any = None,
                 flip_key: str | None = None) -> None:
        self.settings, self.flip, self.lens = settings, flip, lens
        self.flip_key = flip_key

    def __call__(self, images: Sequence[NDArray], names: Sequence[str]) -> Any:
        from calib.acquire import Detected

        frames, c, s = detect_mark_frames(images, names, self.settings, flip=self.flip,
                                          lens=self.lens, flip_key=self.flip_key)
        return Detected(frames, c, s, sum(1 for f in frames if f.ok))


class TipFrames:
    """The detect step of a cell point that sees the bare nozzle tip (:func:`detect_tip_frames`)."""

    def __init__(self, diameter_px: float | Callable[[], float], lens: Any = None) -> None:
        self.diameter_px, self.lens = diameter_px, lens

    def __call__(self, images: Sequence[NDArray], names: Sequence[str]) -> Any:
        from calib.acquire import Detected

        d = self.diameter_px() if callable(self.diameter_px) else self.diameter_px
        frames, c, s = detect_tip_frames(images, names, d, self.lens)
        return Detected(frames, c, s, sum(1 for f in frames if f.ok))
