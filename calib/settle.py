"""Settling by sight: after a move, capture until the mark stops moving.

A fixed settle time is either too long (every point waits for the worst move's ringing)
or too short (marks blurred and shifted). Here the camera watches the mark after the move:
frames are captured one by one and the mark located in each; once ``consecutive`` frame
to frame steps are all within a threshold derived from the detection noise (``k_sigma``
times the noise of a difference of two frames, the noise from the marks' corners:
:func:`calib.misfit.corner_frame_sigma_px`), the stage has settled, and the last frames
are the point's measuring frames. A stage that does not settle within ``cap_s`` falls back
to the configured fixed settle (counted from the move's end) and a fresh capture.
The cap never comes before the ``consecutive + 1`` frames stability needs (a simulated
cell's rendering can be slower than its scaled cap).

:class:`SettleBySight` is the step's option (:class:`calib.acquire.Measure` ``settle``);
:meth:`SettleBySight.capture` returns the frames and what the point's record says of its
settle (``how``, the seconds waited, the frames looked at).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["SettleBySight", "mark_locator"]

#: A locator: ``locate(image, near) -> (centre (2,), corners (4, 2)) or None``; ``near``
#: is the last centre found (a window around it is enough), or None.
Locator = Callable[[NDArray, Any], "tuple[NDArray, NDArray] | None"]


@dataclass
class SettleBySight:
    """Capture until the mark is stable (see the module).

    Attributes
    ----------
    locate : callable
        ``locate(image, near) -> (centre, corners) or None`` (:func:`mark_locator`).
    cap_s : float
        Longest wait by sight (wall seconds), then the fallback; never before the frames
        that stability needs were looked at (a camera slower than the cap gets them).
    fallback_s : float
        The configured fixed settle (wall seconds, from the move's end).
    consecutive : int
        Frame-to-frame steps that must all be within the threshold.
    k_sigma : float
        Threshold = ``k_sigma × √2 ×`` one frame's centre noise (px).
    floor_px : float
        Smallest threshold (px): the detector's static floor.
    """

    locate: Locator
    cap_s: float
    fallback_s: float
    consecutive: int = 2
    k_sigma: float = 4.0
    floor_px: float = 0.02
    _corners: list[NDArray] = field(default_factory=list, repr=False)

    def threshold_px(self) -> float:
        """The stability threshold from the corners seen so far (px)."""
        from calib.misfit import corner_frame_sigma_px

        if not self._corners:
            return math.inf
        c = np.asarray(self._corners[-200:], dtype=float)
        sigma = corner_frame_sigma_px(c, np.ones(len(c))) or 0.0
        return max(self.k_sigma * math.sqrt(2.0) * sigma, self.floor_px)

    def capture(self, camera: Any, k: int, *, tag: int | None = None,
                ) -> tuple[list[NDArray], dict[str, Any]]:
        """The point's ``k`` frames once the mark is stable, and the record's ``settle``."""
        t0 = time.perf_counter()
        frames: list[NDArray] = []
        starts: list[float] = []
        centres: list[NDArray | None] = []
        need = self.consecutive + 1
        while True:
            starts.append(time.perf_counter())
            img = camera.capture(1, tag=tag)[0]
            frames.append(img)
            got = self.locate(img, next((c for c in reversed(centres) if c is not None), None))
            centres.append(None if got is None else np.asarray(got[0], dtype=float))
            if got is not None:
                self._corners.append(np.asarray(got[1], dtype=float).reshape(4, 2))
            last = centres[-need:]
            if len(last) == need and all(c is not None for c in last):
                steps = np.linalg.norm(np.diff(np.asarray(last), axis=0), axis=1)
                if float(np.max(steps)) <= self.threshold_px():
                    break
            if time.perf_counter() - t0 > self.cap_s and len(frames) >= need:
                wait = self.fallback_s - (time.perf_counter() - t0)
                if wait > 0:
                    time.sleep(wait)
                settled = time.perf_counter() - t0
                return camera.capture(k, tag=tag), {
                    "how": "fallback", "s": settled, "frames": len(frames) + k}
        # the stable frames are the first of the point's frames; more when k asks for them
        use = frames[-min(k, need):]
        settled = starts[len(frames) - len(use)] - t0  # the frames before them were the wait
        more = camera.capture(k - len(use), tag=tag) if k > len(use) else []
        return use + more, {"how": "sight", "s": settled, "frames": len(frames) + len(more)}


def mark_locator(settings: Any, *, window: float = 1.6) -> Locator:
    """The mark's centre and corners in one frame (:func:`calib.detect.detect_one`), in a
    window of ``window`` × the mark's size around ``near`` once it has been seen."""
    from calib.detect import detect_one
    from calib.errors import DetectionError

    size = [0.0]

    def locate(img: NDArray, near: Any) -> tuple[NDArray, NDArray] | None:
        x0 = y0 = 0
        sub = img
        if near is not None and size[0] > 0:
            h = int(window * size[0])
            x0 = max(int(near[0]) - h, 0)
            y0 = max(int(near[1]) - h, 0)
            sub = np.ascontiguousarray(img[y0:int(near[1]) + h, x0:int(near[0]) + h])
        try:
            d = detect_one(sub, family=settings.family, tag_id=settings.tag_id,
                           backend=settings.backend)
        except DetectionError:
            if sub is img:
                return None
            return locate(img, None)
        if not getattr(d, "refined", True):
            return None
        off = np.array([x0, y0], dtype=float)
        corners = np.asarray(d.corners, dtype=float) + off
        size[0] = float(np.mean(np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)))
        return np.asarray(d.center, dtype=float) + off, corners

    return locate
