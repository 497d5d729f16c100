"""The result of a fit (:class:`FitResult`) and how it is assembled: covariance, derived
parameters by the delta method, warnings — for any model."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import DegenerateGeometryError, InvalidInputError
from calib.fit.lsq import loss_weights, normal_from_jacobian, robust_cov, safe_inv_psd
from calib.fit.model import DERIVED, Model, Solution
from calib.transform import Transform2D, as_xy

FloatArray = NDArray[np.float64]

__all__ = ["FitResult", "build_result"]

# Margin (in units of the residual variance s²) below which the handedness decision
# of mirror="auto" is reported as weak.
_MIRROR_MARGIN = 25.0


def _finite_or_none(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def _jsonable(v: Any) -> Any:
    """Nested dicts/lists of numbers with non-finite floats as None."""
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, float):
        return _finite_or_none(v)
    return v


@dataclass(eq=False)
class FitResult:
    """What :func:`fit` found, with its uncertainty.

    Attributes
    ----------
    transform : Transform2D or None
        ``target_T_source`` (None for a model that is not a homography: then
        :meth:`predict` is the map).
    model : str
        The model fitted.
    mirrored : bool
        Whether the fitted map flips handedness (chosen by ``mirror="auto"``).
    params, sigma : dict
        Parameters and their 1σ: x, y (target units), theta_deg, scale, scale_x,
        scale_y for every model, plus the model's own (a11…, h11…). Fixed
        parameters (λ of rigid and rigid_scale) have σ = 0.
    cov : ndarray, shape (k, k)
        Covariance of the native parameters ``param_names`` (θ in radians).
    param_names : list of str
        Names of the native parameters, in the order of ``cov``.
    residuals : ndarray, shape (N, 2)
        ``target - T(source)`` for every pair (rejected ones included).
    residual_norms : ndarray, shape (N,)
        Their lengths.
    rms, max : float
        RMS and largest residual length over the inliers (target units).
    inliers : ndarray of bool, shape (N,)
        Pairs used in the final fit.
    rejected : ndarray of int
        Indices of the pairs RANSAC rejected.
    n_points, n_rejected, dof : int
        Number of pairs, of rejected pairs, and degrees of freedom ``2n - k``.
    sigma0 : float
        Residual standard deviation per coordinate, ``sqrt(Σw|r|² / dof)``; with a
        robust loss the M-estimator's ``sqrt(Σψ² / dof) / mean(ψ')`` (outliers
        discounted, the scale its covariance uses).
    warnings : list of str
        Things worth knowing (weak handedness decision, no degrees of freedom, ...).
    source, target : str
        Frame names (``target_T_source``).
    shape : dict or None
        What :func:`calib.fit.shape.refine_with_shape` did (the mark's corners fitted
        jointly with a lens model: points and corner points used, σ of the stage
        and of the corners, the mark's matrix, rounds); None for a plain fit.
    rivals : tuple of (FitResult, float)
        Other models fitted to the same pairs that fit them about as well (BIC at most
        :data:`calib.fit.extrapolate.RIVAL_EVIDENCE` above this one's), with their ΔBIC:
        set by :func:`calib.fit.compare_models` and by ``refine_with_shape(orders=)``;
        empty for a plain fit. Beyond the marks' reach :meth:`predict_sigma` includes
        how much they disagree (:mod:`calib.fit.extrapolate`).
    """

    transform: Transform2D | None
    model: str
    mirrored: bool
    params: dict[str, float]
    sigma: dict[str, float]
    cov: FloatArray
    param_names: list[str]
    residuals: FloatArray
    residual_norms: FloatArray
    rms: float
    max: float
    inliers: NDArray[np.bool_]
    rejected: NDArray[np.intp]
    n_points: int
    n_rejected: int
    dof: int
    sigma0: float
    loss: str = "linear"
    warnings: list[str] = field(default_factory=list)
    source: str = "pixel"
    target: str = "stage"
    shape: dict[str, Any] | None = None
    rivals: tuple[tuple[Any, float], ...] = field(default=(), repr=False)
    _p: FloatArray = field(default_factory=lambda: np.zeros(0), repr=False)
    _model: Model | None = field(default=None, repr=False)
    _src: FloatArray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    _dst: FloatArray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    _w: FloatArray | None = field(default=None, repr=False)
    _closed: bool = field(default=False, repr=False)
    _f_scale: float = field(default=1.0, repr=False)

    # ------------------------------------------------------------------ the map
    def predict(self, source_pts: ArrayLike) -> FloatArray:
        """The fitted map at source points, shape (M, 2) (for any model)."""
        pts, _ = as_xy(source_pts, "source points")
        return self._model.predict(self._p, pts)  # type: ignore[union-attr]

    # ------------------------------------------------------------------ uncertainty maps
    def predict_cov(self, source_pts: ArrayLike) -> FloatArray:
        """2×2 covariance of the fitted map's output at source points.

        Parameters
        ----------
        source_pts : array_like, shape (2,) or (M, 2)

        Returns
        -------
        ndarray, shape (M, 2, 2)
        """
        pts, _ = as_xy(source_pts, "source points")
        g = self._model.jacobian(self._p, pts)  # type: ignore[union-attr]
        return np.einsum("mik,kl,mjl->mij", g, self.cov, g)

    def predict_sigma(self, source_pts: ArrayLike) -> FloatArray:
        """Predicted 1σ position error of the fitted map at source points.

        The radial value ``sqrt(σx² + σy²)`` of the mapped point, in target units,
        from the parameter covariance (it is smallest near the centroid of the
        pairs and grows outwards: the error map over a field of view); at points
        beyond the marks' reach (:meth:`extrapolated`) also the model's uncertainty
        there, from the :attr:`rivals` (:func:`calib.fit.extrapolate.model_variance`).

        Parameters
        ----------
        source_pts : array_like, shape (2,) or (M, 2)

        Returns
        -------
        ndarray, shape (M,)
        """
        data, model, out = self.predict_sigma_parts(source_pts)
        return np.sqrt(data**2 + np.where(out, model**2, 0.0))

    def predict_sigma_parts(self, source_pts: ArrayLike
                            ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """The parts of :meth:`predict_sigma` at source points, each shape (M,).

        Returns
        -------
        data : ndarray
            The covariance's 1σ (radial).
        model : ndarray
            The model term's 1σ, wherever the point is (it counts only beyond the reach);
            0 without rivals.
        extrapolated : ndarray of bool
            The point is outside the marks' reach.
        """
        from calib.fit.extrapolate import model_variance

        pts, _ = as_xy(source_pts, "source points")
        c = self.predict_cov(pts)
        data = np.sqrt(c[:, 0, 0] + c[:, 1, 1])
        return data, np.sqrt(model_variance(self, pts)), self.extrapolated(pts)

    @cached_property
    def reach(self) -> FloatArray | None:
        """The marks' reach: the convex hull of the inliers' source points (vertices in
        order, (M, 2)); None when they span no area."""
        from calib.fit.extrapolate import hull_of

        return hull_of(self._src[np.asarray(self.inliers, dtype=bool)])

    def extrapolated(self, source_pts: ArrayLike) -> NDArray[np.bool_]:
        """True for source points outside the marks' reach (:attr:`reach`), shape (M,)."""
        from calib.fit.extrapolate import outside_hull

        pts, _ = as_xy(source_pts, "source points")
        return outside_hull(self.reach, pts)

    # ------------------------------------------------------------------ leave-one-out
    @cached_property
    def loo_errors(self) -> FloatArray:
        """Leave-one-out prediction error length of each pair, shape (N,).

        ``|qᵢ - T₋ᵢ(pᵢ)|`` with ``T₋ᵢ`` fitted without pair i; NaN for rejected pairs
        (and for all pairs when dropping one leaves too few). Computed on first
        access: exact for rigid, rigid_scale and similarity (down-dated closed-form
        sums) and for affine (hat matrix); for anisotropic, projective and robust
        losses exact by refits up to 60 inliers, else a first-order (linearised hat
        matrix) approximation.
        """
        from calib.fit.loo import leave_one_out

        return leave_one_out(self)

    # ------------------------------------------------------------------ output
    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (non-finite numbers become None)."""
        return {
            "model": self.model,
            "source": self.source,
            "target": self.target,
            "matrix": None if self.transform is None else self.transform.matrix.tolist(),
            "scale": self.params["scale"],
            "scale_x": self.params["scale_x"],
            "scale_y": self.params["scale_y"],
            "theta_deg": self.params["theta_deg"],
            "x": self.params["x"],
            "y": self.params["y"],
            "mirrored": bool(self.mirrored),
            "rms": self.rms,
            "max": self.max,
            "n_points": self.n_points,
            "n_rejected": self.n_rejected,
            "rejected": self.rejected.tolist(),
            "dof": self.dof,
            "sigma0": _finite_or_none(self.sigma0),
            "params": {k: _finite_or_none(v) for k, v in self.params.items()},
            "sigma": {k: _finite_or_none(v) for k, v in self.sigma.items()},
            "loss": self.loss,
            "warnings": list(self.warnings),
        } | ({} if self.shape is None else {"shape": _jsonable(self.shape)})

    def summary(
        self, *, target_unit: str = "target units", source_unit: str = "source unit"
    ) -> str:
        """Readable multi-line summary: parameters ± 1σ, residuals, rejected pairs.

        Parameters
        ----------
        target_unit, source_unit : str
            Unit names printed with the numbers (``calib fit`` passes "mm" and "px"):
            x, y, residuals in ``target_unit``, scales in ``target_unit/source_unit``.
        """
        p, s = self.params, self.sigma
        tu, su = target_unit, source_unit
        model = self._model
        per = f"{tu}/{su}"
        lines = [
            f"{self.target}_T_{self.source}: {self.model}"
            f"{' (mirrored)' if self.mirrored else ''}, {self.n_points} pairs, "
            f"{self.n_rejected} rejected",
            f"  x        = {p['x']:.6f} ± {s['x']:.2g} {tu}",
            f"  y        = {p['y']:.6f} ± {s['y']:.2g} {tu}",
            f"  theta    = {p['theta_deg']:.5f} ± {s['theta_deg']:.2g} deg",
        ]
        if model is not None and model.summary_scales == "xy":
            lines += [
                f"  scale_x  = {p['scale_x']:.8g} ± {s['scale_x']:.2g} {per}",
                f"  scale_y  = {p['scale_y']:.8g} ± {s['scale_y']:.2g} {per}",
            ]
        else:
            fixed = " (fixed)" if model is not None and model.scale_fixed else ""
            lines.append(f"  scale    = {p['scale']:.8g} ± {s['scale']:.2g} {per}{fixed}")
        if model is not None and model.summary_native:
            lines.append(
                "  "
                + ", ".join(
                    f"{n}={p[n]:.6g}±{s[n]:.2g} {model.param_unit(n, tu, su)}"
                    for n in self.param_names
                    if n not in ("x", "y", "theta")  # θ is listed as theta_deg above
                )
            )
        lines.append(f"  rms      = {self.rms:.4g} {tu}, max = {self.max:.4g} {tu}")
        if self.shape is not None:
            sh = self.shape
            lines.append(
                f"  shape    = corners of {sh['n_corner_points']} marks fitted jointly "
                f"({sh['n_groups']} orientation group(s)), corner σ "
                f"{sh['corner_sigma_px']:.3g} {su}, stage σ {sh['stage_sigma']:.3g} {tu}"
            )
        if self.n_rejected:
            lines.append(f"  rejected = pairs {self.rejected.tolist()} (0-based)")
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def build_result(
    sol: Solution,
    src: FloatArray,
    dst: FloatArray,
    w: FloatArray | None,
    inliers: NDArray[np.bool_],
    loss: str,
    f_scale: float,
    source: str,
    target: str,
    *,
    cov: FloatArray | None = None,
) -> FitResult:
    """Residuals, covariance ``s²(JᵀWJ)⁻¹`` (or the sandwich), derived parameters, warnings.

    ``cov``: the covariance of ``sol.p`` when it was computed elsewhere (a joint fit
    with other observations: :func:`calib.fit.shape.refine_with_shape`), used as is;
    residuals, ``rms`` and ``sigma0`` are still those of the pairs.
    """
    model = sol.model
    name = model.name
    p = sol.p
    m = model.matrix(p)
    transform = None
    if m is not None:
        try:
            transform = Transform2D(m, target, source)
        except InvalidInputError as exc:
            raise DegenerateGeometryError(
                f"the fitted {name} transform is singular: {exc}"
            ) from None
    residuals = dst - model.predict(p, src)
    norms = np.hypot(residuals[:, 0], residuals[:, 1])
    all_in = bool(inliers.all())
    idx = slice(None) if all_in else np.flatnonzero(inliers)
    s_in = src[idx]
    r_in = residuals[idx]
    n_in = s_in.shape[0]
    w_in = None if w is None else w[idx]
    k = model.k
    dof = 2 * n_in - k

    # residual variance and weights per residual component
    comp_w: FloatArray | None = None
    if w_in is not None:
        comp_w = np.repeat(w_in[:, None], 2, axis=1)
    if loss != "linear":
        lw = loss_weights(loss, r_in * (1.0 if w_in is None else np.sqrt(w_in)[:, None]), f_scale)
        comp_w = lw if comp_w is None else comp_w * lw
    if comp_w is None:
        sse = float(np.einsum("ij,ij->", r_in, r_in))
    else:
        sse = float(np.sum(comp_w * r_in * r_in))
    s2 = sse / dof if dof > 0 else math.nan

    jtj = None
    if cov is not None:
        pass
    elif not (sol.cov_unscaled is not None and loss == "linear"):
        if loss == "linear" and sol.mo is not None:
            jtj = model.normal_matrix(sol, s_in, w_in)
        if jtj is None:
            jtj = normal_from_jacobian(model, p, s_in, comp_w)
    if cov is None:
        prior = model.prior(p)
        if prior is not None and jtj is not None:
            jtj = jtj + prior[1].T @ prior[1]
        cov = (sol.cov_unscaled if jtj is None else safe_inv_psd(jtj)) * s2
        if loss != "linear":
            cov, s2 = robust_cov(model, p, s_in, r_in, w_in, loss, f_scale, dof)

    # parameters and 1σ (derived ones by the delta method, numerically)
    base = model.derived(p)
    jd = np.zeros((len(DERIVED), k))
    sig_native = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    for j in range(k):
        step = max(1e-7 * abs(p[j]), 1e-4 * sig_native[j] if np.isfinite(sig_native[j]) else 0)
        step = step if step > 0 else 1e-9
        dp = np.zeros(k)
        dp[j] = step
        d = model.derived(p + dp) - model.derived(p - dp)
        d[2] = (d[2] + 180.0) % 360.0 - 180.0
        jd[:, j] = d / (2 * step)
    dcov = jd @ cov @ jd.T
    dsig = np.sqrt(np.clip(np.diag(dcov), 0.0, None))
    if not np.all(np.isfinite(cov)):
        dsig = np.full(len(DERIVED), math.nan)
    params = {n: float(v) for n, v in zip(DERIVED, base, strict=True)}
    sigma = {n: float(v) for n, v in zip(DERIVED, dsig, strict=True)}
    for n, v, sv in zip(model.param_names, p, sig_native, strict=True):
        if n == "theta":
            continue
        params.setdefault(n, float(v))
        sigma.setdefault(n, float(sv) if np.all(np.isfinite(cov)) else math.nan)
    if model.scale_fixed:
        for n in ("scale", "scale_x", "scale_y"):
            sigma[n] = 0.0

    warnings: list[str] = []
    if dof <= 0:
        warnings.append(
            f"{n_in} pairs leave no degrees of freedom for a {name} fit: the residuals "
            "are zero by construction and the uncertainty is unknown (σ = NaN)"
        )
    if sol.other_cost is not None and dof > 0 and np.isfinite(s2) and s2 > 0:
        margin = (sol.other_cost - sol.cost) / s2
        # with few degrees of freedom s² itself is uncertain (and the wrong handedness
        # can overfit): ask for the F(1, dof) quantile as well
        from scipy.special import fdtri  # the F quantile; scipy.stats costs 0.6 s to import

        if margin < max(_MIRROR_MARGIN, float(fdtri(1, dof, 0.999))):
            warnings.append(
                f"the handedness (mirrored={sol.mirrored}) is only weakly determined: "
                f"the other handedness fits worse by {margin:.3g} s² only; check the "
                "point spread or pass mirror explicitly"
            )
    if n_in:
        rms = float(math.sqrt(np.mean(norms[idx] ** 2)))
        mx = float(np.max(norms[idx]))
    else:  # pragma: no cover - guarded by the minimum-inlier check
        rms = mx = math.nan
    rejected = np.flatnonzero(~inliers)
    return FitResult(
        transform=transform,
        model=name,
        mirrored=bool(transform.mirrored) if transform is not None else sol.mirrored,
        params=params,
        sigma=sigma,
        cov=cov,
        param_names=list(model.param_names),
        residuals=residuals,
        residual_norms=norms,
        rms=rms,
        max=mx,
        inliers=inliers,
        rejected=rejected,
        n_points=int(src.shape[0]),
        n_rejected=int(rejected.size),
        dof=int(dof),
        sigma0=math.sqrt(s2) if np.isfinite(s2) else math.nan,
        loss=loss,
        warnings=warnings,
        source=source,
        target=target,
        _p=p,
        _model=model,
        _src=src,
        _dst=dst,
        _w=w,
        _closed=sol.closed,
        _f_scale=f_scale,
    )
