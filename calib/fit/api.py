"""``fit``: validation, the RANSAC refit loop and the assembly of the result, for any model."""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import InsufficientDataError, InvalidInputError
from calib.fit.lsq import LOSSES
from calib.fit.model import Model, Solution
from calib.fit.moments import Moments, moments
from calib.fit.msac import msac, warn_beyond_threshold, warn_second_consensus
from calib.fit.registry import get_model
from calib.fit.result import FitResult, build_result
from calib.fit.solve import estimate
from calib.transform import as_xy

FloatArray = NDArray[np.float64]
MirrorOption = Literal["auto"] | bool

__all__ = ["fit"]


#: Largest coordinate the fit takes: its squares and products stay far from overflow.
MAX_COORDINATE = 1e100
#: A point farther from the others' median than this many times their typical distance
#: from it is no measurement of the same field (a mistyped or overflowed value).
FAR_RATIO = 1e6


def far_points(pts: FloatArray) -> NDArray[np.intp]:
    """Indices of points ``FAR_RATIO`` times farther from the median than the typical
    point is (median distance), or of points beyond ±``MAX_COORDINATE``; shape (N, 2)."""
    with np.errstate(over="ignore", invalid="ignore"):
        huge = np.any(np.abs(pts) > MAX_COORDINATE, axis=1)
        if pts.shape[0] < 3:
            return np.flatnonzero(huge)
        dev = pts - np.median(pts, axis=0)
        d = np.hypot(dev[:, 0], dev[:, 1])  # (no overflow in the squares)
        typical = float(np.median(d))
        far = d > FAR_RATIO * typical if typical > 0 else np.zeros(len(d), dtype=bool)
    return np.flatnonzero(huge | far)


def check_magnitudes(pts: FloatArray, side: str, names: ArrayLike | None = None) -> None:
    """Raise InvalidInputError naming the points :func:`far_points` finds.

    ``names`` labels the points in the message (default their 0-based indices; the
    command line passes CSV line numbers as ``"line 7"``...).
    """
    bad = far_points(pts)
    if not bad.size:
        return
    label = (np.asarray(names, dtype=object)[bad] if names is not None
             else [f"{side} point {i} (0-based)" for i in bad])
    i = int(bad[0])
    at = f"{', '.join(map(str, label[:5]))}{' ...' if bad.size > 5 else ''}: ({pts[i, 0]:.6g}, " \
         f"{pts[i, 1]:.6g})"
    if np.any(np.abs(pts[bad]) > MAX_COORDINATE):
        why = f"beyond ±{MAX_COORDINATE:g}, where double precision cannot fit their squares"
    else:
        dev = pts - np.median(pts, axis=0)
        d = np.hypot(dev[:, 0], dev[:, 1])
        why = (f"{d[i] / np.median(d):.2g} times farther from the {side} points' median than "
               f"they typically are ({np.median(d):.3g}): not a point of the same field")
    raise InvalidInputError(f"{at} lies {why} (a mistyped or overflowed value?)")


def _validate(
    source_pts: ArrayLike,
    target_pts: ArrayLike,
    model: str | Model,
    mirror: object,
    scale: float | None,
    weights: ArrayLike | None,
    loss: str,
) -> tuple[Model, FloatArray, FloatArray, FloatArray | None]:
    spec = get_model(model)
    if not (mirror == "auto" or mirror is True or mirror is False):
        raise InvalidInputError(f"mirror must be 'auto', True or False, got {mirror!r}")
    if loss not in LOSSES:
        raise InvalidInputError(f"unknown loss {loss!r}; expected one of {', '.join(LOSSES)}")
    spec = spec.configure(scale=scale) if isinstance(model, str) or scale is not None else spec
    src, _ = as_xy(source_pts, "source points")
    dst, _ = as_xy(target_pts, "target points")
    if src.shape[0] != dst.shape[0]:
        raise InvalidInputError(
            f"source and target points differ in length: {src.shape[0]} source vs "
            f"{dst.shape[0]} target points"
        )
    w = None
    if weights is not None:
        try:
            w = np.asarray(weights, dtype=np.float64)
        except (ValueError, TypeError) as exc:
            raise InvalidInputError(f"weights must be numbers, one per pair: {exc}") from None
        if w.shape != (src.shape[0],):
            raise InvalidInputError(
                f"weights must have shape ({src.shape[0]},) (one per pair), got {w.shape}"
            )
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            bad = np.flatnonzero(~(np.isfinite(w) & (w >= 0)))
            raise InvalidInputError(
                f"weights must be finite and >= 0; bad at index(es) {bad[:10].tolist()}"
            )
        if not np.any(w > 0):
            raise InvalidInputError("weights are all zero")
    for side, pts in (("source", src), ("target", dst)):
        check_magnitudes(pts, side)
    n = src.shape[0]
    need = spec.min_pairs
    name = spec.name
    if n < need:
        raise InsufficientDataError(f"model {name!r} needs at least {need} point pairs, got {n}")
    if mirror == "auto" and spec.handed and n < 3:
        raise InsufficientDataError(
            f"mirror='auto' needs at least 3 pairs, not all on one line, to tell the "
            f"handedness (got {n}); pass mirror=True or False for a {name} fit from {n}"
        )
    return spec, src, dst, w


def _mad_scale(sol: Solution, src: FloatArray, dst: FloatArray) -> float:
    """3 × the MAD-based σ of the residual components (a robust loss's f_scale)."""
    r = dst - sol.model.predict(sol.p, src)
    mad = float(np.median(np.abs(r - np.median(r, axis=0))))
    return max(3.0 * 1.4826 * mad, 1e-12 * (1.0 + float(np.abs(dst).max())))


def fit(
    source_pts: ArrayLike,
    target_pts: ArrayLike,
    model: str | Model = "similarity",
    *,
    mirror: MirrorOption = "auto",
    scale: float | None = None,
    weights: ArrayLike | None = None,
    ransac: float | None = None,
    seed: int | None = 0,
    loss: str = "linear",
    f_scale: float | None = None,
    source: str = "pixel",
    target: str = "stage",
    unit: str = "target units",
) -> FitResult:
    """Fit ``target_T_source`` to point pairs.

    Parameters
    ----------
    source_pts, target_pts : array_like, shape (N, 2)
        Matching points: ``target_pts[i] ≈ T(source_pts[i])``.
    model : str or Model
        A registered model's name (:data:`MODELS` and any added with
        :func:`register_model`), or a configured :class:`Model` instance.
    mirror : {"auto", True, False}
        Handedness. "auto" fits both and keeps the better one (for collinear
        source points it refuses, since they cannot tell). Ignored for affine and
        projective, whose handedness follows from the fit (reported in the result).
    scale : float, optional
        The known λ of ``rigid_scale`` (target units per source unit).
    weights : array_like, shape (N,), optional
        Relative weights (e.g. ``1/σᵢ²``) of the pairs.
    ransac : float, optional
        MSAC inlier threshold in target units: pairs farther than this from the
        best hypothesis are rejected, then the model is refitted on the inliers
        (repeated until the inlier set is stable).
    seed : int or None
        Seed of the RANSAC sampler (deterministic by default).
    loss : {"linear", "huber", "soft_l1", "cauchy", "arctan"}
        Robust loss of :func:`scipy.optimize.least_squares` applied to the residual
        components; "linear" is plain least squares.
    f_scale : float, optional
        Soft inlier scale of a robust loss (target units); defaults to the RANSAC
        threshold, or else 3× a robust (MAD) estimate of the residual scale.
    source, target : str
        Frame names of the returned transform (``target_T_source``).

    unit : str
        Name of the target unit in warning and error messages (``"mm"`` for stage
        coordinates).

    Returns
    -------
    FitResult

    Raises
    ------
    InvalidInputError
        Wrong shape, different lengths, NaN/inf, bad option.
    InsufficientDataError
        Fewer pairs (or RANSAC inliers) than the model needs.
    DegenerateGeometryError
        Coincident points, or collinear points where the model needs spread.
    """
    spec, src, dst, w = _validate(source_pts, target_pts, model, mirror, scale, weights, loss)
    name = spec.name
    n = src.shape[0]
    if f_scale is not None and not (np.isfinite(f_scale) and f_scale > 0):
        raise InvalidInputError(f"f_scale must be a positive number, got {f_scale!r}")
    if ransac is not None:
        if not (np.isfinite(ransac) and ransac > 0):
            raise InvalidInputError(f"ransac threshold must be positive, got {ransac!r}")
        need = spec.min_pairs + (1 if mirror == "auto" and spec.sample_handed else 0)
        if n < need:
            raise InsufficientDataError(
                f"RANSAC with model {name!r} needs at least {need} pairs, got {n}"
            )
    mo: Moments | None = None
    if ransac is None:
        inliers = np.ones(n, dtype=bool)
        mo = moments(src, dst, w)
        spec.check_geometry(mo, mirror)
    else:
        inliers = msac(spec, src, dst, float(ransac), mirror, seed)
    if loss != "linear" and f_scale is None:
        if ransac is not None:
            f_scale = float(ransac)
        else:
            # robust scale of the residuals: from the plain fit, then once more from a
            # robust fit (the plain fit is pulled by the outliers, inflating the scale)
            pre = estimate(spec, src, dst, w, mirror, "linear", 1.0, mo)
            f_scale = _mad_scale(pre, src, dst)
            pre = estimate(spec, src, dst, w, mirror, loss, f_scale, mo)
            f_scale = _mad_scale(pre, src, dst)
    fs = float(f_scale) if f_scale is not None else 1.0

    # with RANSAC, a minimal sample fits itself exactly: ask for one pair of support more
    need_in = spec.min_pairs + (0 if ransac is None else 1)
    for _ in range(10):
        n_in = int(inliers.sum())
        if n_in < need_in:
            raise InsufficientDataError(
                f"RANSAC kept {n_in} of {n} pairs within {ransac} {unit}; model "
                f"{name!r} needs at least {need_in} (its minimum {spec.min_pairs} plus "
                "one that confirms it)"
            )
        sel = slice(None) if inliers.all() else np.flatnonzero(inliers)
        s_in, d_in = src[sel], dst[sel]
        w_in = None if w is None else w[sel]
        if ransac is not None:
            mo = moments(s_in, d_in, w_in)
            spec.check_geometry(mo, mirror)
        sol = estimate(spec, s_in, d_in, w_in, mirror, loss, fs, mo)
        if ransac is None:
            break
        r = np.hypot(*(dst - sol.model.predict(sol.p, src)).T)
        new = r < ransac
        if np.array_equal(new, inliers) or new.sum() < need_in:
            break
        inliers = new
    result = build_result(sol, src, dst, w, inliers, loss, fs, source, target)
    if ransac is not None:
        warn_beyond_threshold(result, float(ransac))
        warn_second_consensus(result, spec, src, dst, float(ransac), mirror, seed, unit)
    return result
