"""What a camera's view is worth before a run relies on it: exposure and focus figures.

Pure functions of one image (grayscale, uint8 or uint16): :func:`view_figures` gives the
exposure (mean level, the share of saturated and of black pixels, the bright end of the
histogram) and a focus figure; :func:`exposure_problem` says in the operator's words what
is wrong with the exposure, or None. With a mark in view, the mark's own edge blur (from
the detector's edge profile, :attr:`calib.detect.Detection.sharpness`) is the focus
figure that matters: :func:`edge_blur_px` and :func:`focus_problem`. ``calib cell`` checks
both cameras this way at its start (:mod:`calib.pnp.viewcheck`); ``calib devices`` prints
the figures of each camera's still.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["ViewFigures", "view_figures", "exposure_problem", "edge_blur_px",
           "focus_problem", "SATURATED_MAX", "DARK_P99", "BLUR_MAX_PX"]

#: Over-exposed: more than this share of the pixels at the top grey level.
SATURATED_MAX = 0.02
#: Under-exposed: the 99th percentile below this (DN of the 8-bit scale): no white in view.
DARK_P99 = 50.0
#: Out of focus: the mark's edges blurred over more than this Gaussian σ (px).
BLUR_MAX_PX = 2.5


@dataclass(frozen=True)
class ViewFigures:
    """Exposure and focus figures of one image (grey levels on the 8-bit scale).

    Attributes
    ----------
    width, height : int
    mean : float
        Mean grey level, DN.
    p01, p99 : float
        1st and 99th percentiles, DN.
    saturated : float
        Share of the pixels at the top grey level (255, or 65535 for 16 bits).
    black : float
        Share of the pixels at 0.
    focus : float
        Variance of the Laplacian (8-bit scale): larger is sharper. It depends on the
        scene, so it compares views of one scene (focusing a camera), not cameras.
    """

    width: int
    height: int
    mean: float
    p01: float
    p99: float
    saturated: float
    black: float
    focus: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def view_figures(image: NDArray) -> ViewFigures:
    """The exposure and focus figures of a grayscale (or BGR) image."""
    import cv2

    img = np.asarray(image)
    if img.ndim == 3:
        from calib.camera import to_gray

        img = to_gray(img)
    top = 65535 if img.dtype == np.uint16 else 255
    scale = 255.0 / top
    f = img.astype(np.float32) * np.float32(scale)
    p01, p99 = (float(v) for v in np.percentile(f, [1.0, 99.0]))
    lap = cv2.Laplacian(f, cv2.CV_32F, ksize=3)
    return ViewFigures(int(img.shape[1]), int(img.shape[0]), float(f.mean()), p01, p99,
                       float(np.mean(img >= top)), float(np.mean(img == 0)),
                       float(lap.var()))


def exposure_problem(fig: ViewFigures) -> str | None:
    """What is wrong with the exposure, in the operator's words, or None."""
    if fig.saturated > SATURATED_MAX:
        return (f"over-exposed: {fig.saturated:.0%} of the image is saturated (at most "
                f"{SATURATED_MAX:.0%}): less light or a shorter exposure")
    if fig.p99 < DARK_P99:
        return (f"under-exposed: the image is dark (99% of it below {fig.p99:.0f} of 255; "
                f"white paper should be above {DARK_P99:.0f}): more light, a longer "
                "exposure, or the lens cap")
    return None


def edge_blur_px(sharpness: float | None) -> float:
    """The Gaussian σ (px) of a mark's edges from its edge sharpness (peak slope of the
    normalised edge profile, ``1 / (σ √(2π))``); NaN when unknown."""
    if sharpness is None or not math.isfinite(sharpness) or sharpness <= 0:
        return math.nan
    return 1.0 / (float(sharpness) * math.sqrt(2.0 * math.pi))


def focus_problem(sharpness: float | None) -> str | None:
    """"out of focus" when the mark's edges are blurred over :data:`BLUR_MAX_PX`."""
    blur = edge_blur_px(sharpness)
    if math.isfinite(blur) and blur > BLUR_MAX_PX:
        return (f"out of focus: the mark's edges are blurred over σ = {blur:.1f} px (sharp: "
                f"≤ {BLUR_MAX_PX:g} px): focus the camera at the working height")
    return None
