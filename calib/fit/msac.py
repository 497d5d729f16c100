"""Robust fitting for any model: MSAC from a sampler, a scorer and a termination rule.

The parts follow OpenCV's USAC split (and ``skimage.measure.ransac``): the model
gives the minimal solver (``model.minimal``), this module the uniform sampler
(:func:`sample`), the truncated-quadratic MSAC score (:func:`score`) and the
adaptive iteration count (:func:`iterations_needed`), assembled in :func:`msac`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from calib.fit.solve import handedness_options

if TYPE_CHECKING:
    from calib.fit.model import Model
    from calib.fit.result import FitResult

FloatArray = NDArray[np.float64]

__all__ = [
    "msac",
    "sample",
    "score",
    "iterations_needed",
    "warn_second_consensus",
    "warn_beyond_threshold",
    "SECOND_SET",
]

#: Phrase of the warning that the rejected pairs form a second consistent set.
SECOND_SET = "form a second consistent set"


def sample(rng: np.random.Generator, n: int, size: int) -> NDArray[np.intp]:
    """Uniform minimal sample: ``size`` distinct indices of ``n``."""
    return rng.choice(n, size=size, replace=False)


def score(r2: FloatArray, thr2: float) -> tuple[float, NDArray[np.bool_]]:
    """MSAC score (Σ min(r², thr²), lower is better) and the inlier mask r² < thr²."""
    return float(np.sum(np.minimum(r2, thr2))), r2 < thr2


def iterations_needed(inlier_frac: float, size: int, confidence: float, max_iter: int) -> int:
    """Samples needed to draw one all-inlier sample with ``confidence`` (at most max_iter)."""
    if inlier_frac >= 1.0:
        return 0
    if inlier_frac <= 0.0:
        return max_iter
    return min(max_iter, math.ceil(math.log(1.0 - confidence) / math.log(1.0 - inlier_frac**size)))


def squared_residuals(hyp, src: FloatArray, dst: FloatArray) -> FloatArray:  # noqa: ANN001
    """|dst - hyp(src)|², infinite where the hypothesis maps to no finite point."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        d = hyp(src) - dst
        r2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
    r2[~np.isfinite(r2)] = np.inf
    return r2


def msac(
    model: Model,
    src: FloatArray,
    dst: FloatArray,
    threshold: float,
    mirror: object,
    seed: int | None,
    max_iter: int = 2000,
    confidence: float = 0.999,
) -> NDArray[np.bool_]:
    """Inlier mask of the best MSAC hypothesis (truncated squared-residual score).

    Each iteration draws one minimal sample and solves it for each handedness to
    try (both under mirror="auto" when the model's minimal solver is handed); the
    iteration count adapts to the best inlier fraction found so far.
    """
    rng = np.random.default_rng(seed)
    n = src.shape[0]
    s = model.min_pairs
    thr2 = threshold * threshold
    if model.sample_handed:
        variants = handedness_options(model, mirror)
    else:
        variants = [model.with_handedness(mirror is True)]
    best_score = math.inf
    best_mask = np.ones(n, dtype=bool)
    needed = max_iter
    it = 0
    while it < needed:
        it += 1
        idx = sample(rng, n, s)
        for m in variants:
            hyp = m.minimal(src[idx], dst[idx])
            if hyp is None:
                continue
            sc, mask = score(squared_residuals(hyp, src, dst), thr2)
            if sc < best_score:
                best_score = sc
                best_mask = mask
                frac = float(mask.mean())
                if frac > 0:
                    needed = iterations_needed(frac, s, confidence, max_iter)
    return best_mask


# ----------------------------------------------------------------------------- warnings
def warn_second_consensus(
    result: FitResult,
    model: Model,
    src: FloatArray,
    dst: FloatArray,
    threshold: float,
    mirror: object,
    seed: int | None,
    unit: str = "target units",
) -> None:
    """Warn when the rejected pairs agree among themselves (lost steps, a moved mark).

    RANSAC keeps the larger consistent set; if the rejected pairs hold another one of
    at least half its size, the data cannot say which is right.

    The search only has to find a set of that size: its iteration count is the one
    that draws an all-inlier sample from a set of ``max(need, n_in/2)`` of the
    rejected pairs with the usual confidence (24 samples for a similarity when half
    the rejected pairs would form it), not the 2 000 a search for an arbitrarily
    small set would take (1.4 s at 100 pairs with 50 % random outliers). It keeps
    the fit's handedness: a second set comes from the same camera.
    """
    rej = result.rejected
    need = model.min_pairs + 1
    n_in = int(result.inliers.sum())
    smallest = max(need, math.ceil(n_in / 2))  # the smallest set worth a warning
    if rej.size < smallest:
        return
    confidence = 0.999
    bound = iterations_needed(smallest / rej.size, model.min_pairs, confidence, 2000)
    handedness = result.mirrored if model.handed else mirror
    mask = msac(model, src[rej], dst[rej], threshold, handedness, seed,
                max_iter=max(bound, 1), confidence=confidence)
    k = int(mask.sum())
    if k < need or 2 * k < n_in:
        return
    second = rej[mask]
    offset = np.median(result.residuals[second], axis=0)
    result.warnings.append(
        f"the rejected pairs {second[:10].tolist()}{' ...' if k > 10 else ''} {SECOND_SET} "
        f"({k} pairs vs {n_in} inliers, offset by {float(np.hypot(*offset)):.3g} {unit} "
        "from the fit): lost steps or a moved mark? RANSAC kept the other set; "
        "check which one is right"
    )


def warn_beyond_threshold(result: FitResult, threshold: float) -> None:
    """Warn when pairs kept as inliers lie farther than the RANSAC threshold."""
    far = np.flatnonzero(result.inliers & (result.residual_norms >= threshold))
    if far.size:
        result.warnings.append(
            f"{far.size} pair(s) kept as inliers lie farther than the RANSAC threshold "
            f"{threshold:g} from the final {result.model} fit (indices {far[:10].tolist()}): "
            "the inlier set is not consistent with this model"
        )
