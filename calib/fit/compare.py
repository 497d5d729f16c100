"""Model comparison: several models fitted to the same pairs, ranked by (corrected) BIC."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import DegenerateGeometryError, InsufficientDataError
from calib.fit.api import fit
from calib.fit.extrapolate import rivals_from_bic
from calib.fit.model import Model
from calib.fit.msac import SECOND_SET, warn_beyond_threshold
from calib.fit.registry import complexity, get_model, model_names
from calib.fit.result import FitResult
from calib.transform import as_xy

FloatArray = NDArray[np.float64]

__all__ = ["ModelComparison", "compare_models", "default_models", "evidence", "POSITIVE_EVIDENCE"]

#: ΔBIC a richer model needs over a simpler one to be recommended: "positive" evidence
#: on Kass & Raftery's (1995) scale (0–2 bare mention, 2–6 positive, 6–10 strong, > 10
#: very strong). With ΔBIC ≈ 1 an interrupted and resumed run of the same cell picked
#: anisotropic where the straight run picked similarity (and was worse against the truth).
POSITIVE_EVIDENCE = 2.0


@dataclass
class ModelComparison:
    """Several models fitted to the same pairs.

    Attributes
    ----------
    results : dict
        Model name -> :class:`FitResult`.
    rows : list of dict
        One per model: model, k (number of parameters), rms, max, aic, bic.
    recommended : str
        The simplest model whose (small-sample corrected) BIC is within
        :data:`POSITIVE_EVIDENCE` (2) of the lowest.
    reason : str
        Why, in words, with the evidence (e.g. "projective: tilt is significant
        (BIC 12.3 lower than affine: very strong evidence)").
    skipped : dict
        Model name -> why it could not be fitted (too few pairs, degenerate).
    delta_bic : float or None
        ``BIC(versus) - BIC(recommended)``: the evidence for the recommendation
        against ``versus`` (negative when ``versus`` fits a little better, by
        less than positive evidence, and the simpler model is kept).
    versus : str or None
        The model the evidence is quoted against: the next simpler one if the
        recommendation beats it, else the best richer one (None if alone).
    """

    results: dict[str, FitResult]
    rows: list[dict[str, Any]]
    recommended: str
    reason: str
    skipped: dict[str, str] = field(default_factory=dict)
    delta_bic: float | None = None
    versus: str | None = None

    def table(self, *, unit: str | None = None) -> str:
        """The rows as a fixed-width text table (``unit``: of rms and max, in the header)."""
        rms, mx = ("rms", "max") if unit is None else (f"rms {unit}", f"max {unit}")
        wm = max([12, *(len(r["model"]) for r in self.rows)])  # lens_similarity: 15
        out = [f"{'model':<{wm}} {'k':>2} {rms:>10} {mx:>10} {'AIC':>10} {'BIC':>10}"]
        for r in self.rows:
            mark = "  <- recommended" if r["model"] == self.recommended else ""
            out.append(
                f"{r['model']:<{wm}} {r['k']:>2} {r['rms']:>10.4g} {r['max']:>10.4g} "
                f"{r['aic']:>10.2f} {r['bic']:>10.2f}{mark}"
            )
        return "\n".join(out)


def default_models(n: int, same_units: bool, scale: float | None) -> list[str]:
    """The default candidates of :func:`compare_models` for ``n`` pairs.

    The registered models compared by default (``rigid_scale`` too when a ``scale`` is
    given; those that need the same units on both sides only with ``same_units``) that
    ``n`` pairs can fit with a degree of freedom to spare; ``["similarity"]`` if none.
    Callers add the lens models (they need the image size:
    :func:`calib.fit.models.lens.lens_candidates`).
    """
    names = []
    for name in model_names():
        m = get_model(name)
        default = m.compare_by_default or (scale is not None and name == "rigid_scale")
        if default and not (m.needs_same_units and not same_units):
            names.append(name)
    return [m for m in names if n >= get_model(m).min_pairs + 1] or ["similarity"]


def compare_models(
    source_pts: ArrayLike,
    target_pts: ArrayLike,
    models: Sequence[str] | None = None,
    *,
    same_units: bool = True,
    **fit_kwargs: Any,
) -> ModelComparison:
    """Fit several models on the same pairs and recommend one.

    The information criteria are those of a Gaussian likelihood with unknown
    variance over the ``n = 2·inliers`` residual components:
    ``AIC = n ln(SSE/n) + 2k + c`` and ``BIC = n ln(SSE/n) + k ln n + c``, both with
    the small-sample correction of AICc, ``c = 2K(K+1)/(n-K-1)``, ``K = k + 1``
    (infinite when ``n ≤ K + 1``; negligible for many pairs; when every model's is
    infinite the uncorrected BIC decides, among the models the pairs do not determine
    exactly: zero residuals are no evidence). The recommendation is
    the simplest model whose BIC is within 2 of the lowest: a richer model must
    beat it by at least "positive" evidence (ΔBIC ≥ 2 on Kass & Raftery's scale),
    and the reason quotes the ΔBIC. Each result's ``rivals`` are the others whose BIC
    is at most :data:`calib.fit.extrapolate.RIVAL_EVIDENCE` above its own (its
    ``predict_sigma`` beyond the marks includes how they disagree). With ``ransac=``
    one inlier set serves every model:
    the largest consensus any model of the list finds (the simplest model's on a
    tie), and every model is fitted to it.

    Parameters
    ----------
    source_pts, target_pts : array_like, shape (N, 2)
    models : sequence of str, optional
        Defaults to rigid, similarity, anisotropic, affine, projective (plus
        rigid_scale when ``scale=`` is given), keeping those with enough pairs.
    same_units : bool
        Whether source and target share a unit. False for pixel → mm pairs: then
        rigid (its scale fixed at 1) is no candidate by default — its residuals
        would be the size of the field of view and only confuse the table.
    **fit_kwargs
        Passed to :func:`fit` (``scale`` only reaches rigid_scale).

    Returns
    -------
    ModelComparison
    """
    src, _ = as_xy(source_pts, "source points")
    dst, _ = as_xy(target_pts, "target points")
    scale = fit_kwargs.pop("scale", None)
    if models is None:
        models = default_models(src.shape[0], same_units, scale)
    specs: dict[str, Model] = {}
    for m in models:
        spec = get_model(m)
        specs[spec.name] = spec
    ordered = sorted(specs.values(), key=complexity)
    ransac = fit_kwargs.pop("ransac", None)
    weights = fit_kwargs.pop("weights", None)

    def kwargs_for(spec: Model) -> dict[str, Any]:
        return {"scale": scale} if spec.name == "rigid_scale" else {}

    keep = np.ones(src.shape[0], dtype=bool)
    if ransac is not None:
        # one inlier set for all: the largest consensus any model finds, the simplest
        # model's on a tie (a homography's 4-point samples can gather a set that mixes
        # good pairs with shifted ones as large as the true one; a simpler model cannot)
        errors = []
        best_n = -1
        consensus_warnings: list[str] = []
        for spec in ordered:
            try:
                cand = fit(src, dst, spec, ransac=ransac, weights=weights, **kwargs_for(spec),
                           **fit_kwargs)
            except (InsufficientDataError, DegenerateGeometryError) as exc:
                errors.append(exc)
                continue
            if int(cand.inliers.sum()) > best_n:
                best_n = int(cand.inliers.sum())
                keep = cand.inliers
                consensus_warnings = [w for w in cand.warnings if SECOND_SET in w]
        if best_n < 0:
            raise errors[0]
    results: dict[str, FitResult] = {}
    rows: list[dict[str, Any]] = []
    skipped: dict[str, str] = {}
    kept = np.flatnonzero(keep)
    w_keep = None if weights is None else np.asarray(weights, dtype=float)[kept]
    extent = float(np.ptp(dst[kept], axis=0).max()) if kept.size else 1.0
    for spec in ordered:
        m = spec.name
        kw = dict(fit_kwargs)
        kw.update(kwargs_for(spec))
        try:
            r_kept = fit(src[kept], dst[kept], spec, weights=w_keep, **kw)
        except (InsufficientDataError, DegenerateGeometryError) as exc:
            skipped[m] = str(exc)
            continue
        res = _expand(r_kept, src, dst, keep) if ransac is not None else r_kept
        if ransac is not None:
            warn_beyond_threshold(res, float(ransac))
            res.warnings.extend(consensus_warnings)
        results[m] = res
        nobs = 2 * kept.size
        k = spec.k
        rr = r_kept.residuals
        sse = float(np.sum(rr * rr)) if w_keep is None else float(np.sum(w_keep[:, None] * rr * rr))
        sse = max(sse, nobs * (1e-12 * extent) ** 2)  # exact data: let the penalty decide
        ll = nobs * math.log(sse / nobs)
        # small-sample correction (that of AICc, K = k + 1 with the variance): without
        # it, 5 pairs recommend a homography more often than not (it fits the noise)
        kk = k + 1
        corr = 2.0 * kk * (kk + 1) / (nobs - kk - 1) if nobs - kk - 1 > 0 else math.inf
        rows.append(
            {
                "model": m,
                "k": k,
                "rms": res.rms,
                "max": res.max,
                "aic": ll + 2 * k + corr,
                "bic": ll + k * math.log(nobs) + corr,
                "_bic_raw": ll + k * math.log(nobs),
                "_spare": nobs > k,
            }
        )
    if not rows:
        raise DegenerateGeometryError(
            "no model could be fitted: " + "; ".join(f"{m}: {e}" for m, e in skipped.items())
        )
    finite = [r for r in rows if math.isfinite(r["bic"])]
    key = "bic" if finite else "_bic_raw"
    # without a finite BIC (too few pairs for the correction) the raw one decides, but
    # never for a model the pairs determine exactly: its zero residuals are no evidence
    spare = [r for r in rows if r["_spare"]]
    pool = finite or spare or rows  # in order of complexity
    rec, versus, delta, reason = _choose(pool, key, specs, results)
    exact = [r["model"] for r in rows if not r["_spare"] and r not in pool]
    if exact:
        reason += (f"; {' and '.join(exact)} left out: {kept.size} pairs determine "
                   f"{'its' if len(exact) == 1 else 'their'} parameters exactly, with no "
                   "degree of freedom to spare")
    bic = {r["model"]: r[key] for r in pool}
    for name, res in results.items():  # the models that fit about as well (extrapolate)
        res.rivals = rivals_from_bic(results, bic, name)
    for r in rows:
        del r["_bic_raw"], r["_spare"]
    return ModelComparison(results, rows, rec, reason, skipped, delta_bic=delta, versus=versus)


def evidence(delta_bic: float) -> str:
    """Kass & Raftery's (1995) grade of a BIC difference (2 ln of the Bayes factor).

    "weak" (their "not worth more than a bare mention", below 2), "positive" (2–6),
    "strong" (6–10), "very strong" (above 10).
    """
    d = abs(delta_bic)
    if d < POSITIVE_EVIDENCE:
        return "weak"
    if d < 6.0:
        return "positive"
    if d < 10.0:
        return "strong"
    return "very strong"


def _choose(
    pool: list[dict[str, Any]],
    key: str,
    specs: dict[str, Model],
    results: dict[str, FitResult],
) -> tuple[str, str | None, float | None, str]:
    """The recommendation, the model the evidence is quoted against, ΔBIC, and why.

    The simplest model whose BIC is within :data:`POSITIVE_EVIDENCE` of the lowest:
    a richer model must be better by at least positive evidence to be preferred.
    ``delta`` is BIC(versus) - BIC(recommended).
    """
    low = min(pool, key=lambda r: r[key])
    rec_row = next(r for r in pool if r[key] - low[key] < POSITIVE_EVIDENCE)
    rec = rec_row["model"]
    res = results[rec]
    reason = specs[rec].reason.format(
        model=rec, aspect=res.params["scale_y"] / res.params["scale_x"]
    )
    i = pool.index(rec_row)
    simpler = [r for r in pool[:i] if specs[r["model"]].comparison_baseline]
    richer = pool[i + 1 :]
    versus: str | None = None
    delta: float | None = None
    if low is not rec_row:
        # a richer model fits a little better, but not by positive evidence
        versus, delta = low["model"], low[key] - rec_row[key]
        reason += (
            f"; {versus}'s BIC is only {-delta:.1f} lower (ΔBIC < {POSITIVE_EVIDENCE:g}: "
            "weak evidence), not enough for its extra parameters"
        )
        return rec, versus, delta, reason
    if simpler:
        nxt = simpler[-1]
        versus, delta = nxt["model"], nxt[key] - rec_row[key]
        reason += f" (BIC {delta:.1f} lower than {versus}: {evidence(delta)} evidence)"
    if richer:
        nxt = richer[0]
        d_richer = nxt[key] - rec_row[key]
        if versus is None:
            versus, delta = nxt["model"], d_richer
        reason += (
            f"; {nxt['model']} does not improve the fit enough for its extra parameters "
            f"(its BIC is {d_richer:.1f} higher)"
        )
    return rec, versus, delta, reason


def _expand(r: FitResult, src: FloatArray, dst: FloatArray, keep: NDArray[np.bool_]) -> FitResult:
    """Re-express a fit of the kept pairs over all pairs (the others as rejected)."""
    residuals = dst - r._model.predict(r._p, src)  # type: ignore[union-attr]
    rejected = np.flatnonzero(~keep)
    return dataclasses.replace(
        r,
        residuals=residuals,
        residual_norms=np.hypot(residuals[:, 0], residuals[:, 1]),
        inliers=keep.copy(),
        rejected=rejected,
        n_points=int(src.shape[0]),
        n_rejected=int(rejected.size),
        _src=src,
        _dst=dst,
        _w=None if r._w is None else _scatter(r._w, keep),
    )


def _scatter(w: FloatArray, keep: NDArray[np.bool_]) -> FloatArray:
    out = np.zeros(keep.size)
    out[keep] = w
    return out
