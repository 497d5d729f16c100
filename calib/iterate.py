"""Iterate detection and the lens fit: re-measure the marks through the fitted lens, refit.

Through a lens the border of a mark is curved, so the straight-edge refinement of the
first detection puts its centre off by up to a few tenths of a pixel at the image
corners (0.09 px RMS on a k1 = -0.08 lens, 0.007 px without one), and a lens fit on
those centres absorbs the bias into its coefficients. Once a lens estimate exists the
marks are measured again as the curved image of a straight square through it
(:class:`calib.observe.LensRemeasure`), the model is fitted again on the new centres
(with the same model choice), and so on until the centres stop moving.

:func:`iterate_lens` is the loop, written once for the session and ``calib
recalibrate`` (both through :func:`calib.solve.solve`); it knows nothing of how a
round is fitted or how a frame is measured: both come in as callables.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.errors import CalibError
from calib.fit.models.lens import LENS_NAMES
from calib.observe import Observation
from calib.recording import finite_json

__all__ = ["LensIteration", "iterate_lens", "LENS_MODELS", "MAX_ROUNDS", "TOL_PX", "TOL_SIGMA"]

#: The models with a lens (their fits are re-measured through it).
LENS_MODELS = LENS_NAMES
#: Re-measurements at most.
MAX_ROUNDS = 6
#: Converged when the centres moved less than this (RMS over the points, px) between
#: two rounds ...
TOL_PX = 1e-4
#: ... or no distortion coefficient changed by more than this many of its 1σ.
TOL_SIGMA = 0.01

#: ``remeasure(lens) -> (observations, skipped frames)`` (a :class:`LensRemeasure`).
Remeasure = Callable[[Any], tuple[list[Observation], list[dict[str, str]]]]


@dataclass
class LensIteration:
    """What :func:`iterate_lens` did.

    Attributes
    ----------
    observations : list of Observation
        The observations of the kept round (re-measured, unless no round was kept).
    skipped : list of dict
        The frames the kept round's re-measurement skipped (``image``, ``reason``, ``kind``).
    fit : object
        What ``fit_round`` returned for ``observations``.
    iterations : int
        Re-measurements made.
    kept : int
        Re-measurements behind the kept round (``iterations``, or fewer when a round
        was refused: see ``note``).
    centre_shift_px : list of float
        Per re-measurement, the largest move of a mark centre from the round before.
    centre_shift_rms_px : list of float
        The same, RMS over the points.
    coefficient_change_sigma : list of float or None
        Per re-measurement, the largest change of a distortion coefficient from the
        round before, in units of its 1σ (None when a σ is not known).
    converged : bool
        The last round moved the centres less than ``tol_px`` (RMS) or the coefficients
        less than ``tol_sigma``.
    note : str or None
        Why the iteration stopped before converging, when it did.
    time_s : float
        Wall time of the re-measurements and refits.
    """

    observations: list[Observation]
    skipped: list[dict[str, str]]
    fit: Any
    iterations: int = 0
    kept: int = 0
    centre_shift_px: list[float] = field(default_factory=list)
    centre_shift_rms_px: list[float] = field(default_factory=list)
    coefficient_change_sigma: list[float | None] = field(default_factory=list)
    converged: bool = False
    note: str | None = None
    time_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """The ``remeasure`` entry of the lens block of calibration.json."""
        return {
            "remeasured": self.kept > 0, "iterations": self.iterations, "kept": self.kept,
            "converged": self.converged, "centre_shift_px": finite_json(self.centre_shift_px),
            "centre_shift_rms_px": finite_json(self.centre_shift_rms_px),
            "coefficient_change_sigma": finite_json(self.coefficient_change_sigma),
            "skipped_frames": len(self.skipped), "note": self.note,
            "time_s": self.time_s,
        }


def _shift(before: Sequence[Observation], after: Sequence[Observation]) -> tuple[float, float]:
    """(max, RMS) move of the centres of the points in both lists, px."""
    old = {o.index: o.pixel for o in before}
    d = np.array([np.hypot(*(np.asarray(o.pixel) - old[o.index])) for o in after
                  if o.index in old])
    if not d.size:
        return math.inf, math.inf
    return float(d.max()), float(np.sqrt(np.mean(d * d)))


def _coefficients(result: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """(values of every coefficient of OpenCV's model, 1σ of the fitted ones (NaN for
    the others)) of a lens fit (None: not a lens fit)."""
    from calib.fit.models.lens import lens_parts
    from calib.lens import COEFFS

    parts = lens_parts(result)
    if parts is None:
        return None
    vals = np.array([float(getattr(parts[0], k)) for k in COEFFS])
    fitted = result._model.coeffs
    sig = np.array([float(result.sigma.get(k, math.nan)) if k in fitted else math.nan
                    for k in COEFFS])
    return vals, sig


def iterate_lens(
    obs: Sequence[Observation],
    first: Any,
    fit_round: Callable[[list[Observation]], Any],
    remeasure: Remeasure,
    *,
    max_rounds: int = MAX_ROUNDS,
    tol_px: float = TOL_PX,
    tol_sigma: float = TOL_SIGMA,
) -> LensIteration:
    """Re-measure through the fitted lens and refit, until the centres stop moving.

    Parameters
    ----------
    obs : sequence of Observation
        The observations ``first`` was fitted on (measured without a lens).
    first : object
        The fit of ``obs``: anything with ``.result`` (a lens FitResult) and ``.model``.
    fit_round : callable
        ``fit_round(observations) -> fit`` (same kind as ``first``): the whole fit of
        a round, model choice included.
    remeasure : callable
        ``remeasure(lens) -> (observations, skipped)``, e.g. a
        :class:`calib.observe.LensRemeasure`.
    max_rounds : int
        Re-measurements at most.
    tol_px, tol_sigma : float
        Converged when the centres moved less than ``tol_px`` (RMS) between two rounds,
        or no distortion coefficient changed by more than ``tol_sigma`` of its 1σ.

    Returns
    -------
    LensIteration
        A round whose refit does not choose a lens model, or fails (too few points
        left, a refused lens), is not kept: the iteration stops at the round before,
        and ``note`` says why.
    """
    from calib.fit.models.lens import lens_parts

    t0 = time.perf_counter()
    out = LensIteration(list(obs), [], first)
    cur_obs, cur_fit = list(obs), first
    for _ in range(max_rounds):
        parts = lens_parts(cur_fit.result)
        if parts is None:  # (only the first fit can get here: the caller checked)
            out.note = f"model {cur_fit.model} has no lens: nothing to re-measure through"
            break
        new_obs, skipped = remeasure(parts[0])
        out.iterations += 1
        mx, rms = _shift(cur_obs, new_obs)
        out.centre_shift_px.append(mx)
        out.centre_shift_rms_px.append(rms)
        try:
            new_fit = fit_round(new_obs)
        except CalibError as exc:
            out.coefficient_change_sigma.append(None)
            out.note = (f"re-measurement {out.iterations}: the refit failed ({exc}); kept "
                        f"the fit before it")
            break
        if new_fit.model not in LENS_MODELS:
            out.coefficient_change_sigma.append(None)
            out.note = (f"re-measurement {out.iterations}: the refit chose model "
                        f"{new_fit.model}, not a lens; kept the lens fit before it")
            break
        a, b = _coefficients(cur_fit.result), _coefficients(new_fit.result)
        dz = None
        fitted = None if b is None else np.isfinite(b[1])
        if a is not None and b is not None and np.all(b[1][fitted] > 0):
            # the coefficients the new round fits (one it stopped fitting counts too: it
            # moved to 0, which a finite change in σ of a fitted one cannot say)
            if np.any(a[0][~fitted] != b[0][~fitted]):
                dz = math.inf
            else:
                dz = float(np.max(np.abs(b[0] - a[0])[fitted] / b[1][fitted]))
        out.coefficient_change_sigma.append(dz)
        cur_obs, cur_fit = new_obs, new_fit
        out.observations, out.skipped, out.fit, out.kept = cur_obs, list(skipped), cur_fit, \
            out.iterations
        if rms < tol_px or (dz is not None and dz < tol_sigma):
            out.converged = True
            break
    else:
        out.note = (f"not converged after {max_rounds} re-measurements (last centre shift "
                    f"{out.centre_shift_rms_px[-1]:.2g} px RMS)")
    out.time_s = time.perf_counter() - t0
    return out
