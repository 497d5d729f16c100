"""Least squares for any model: refinement, robust losses, and the covariance (linear and sandwich).

Everything here goes through the model protocol (``predict``, ``jacobian``,
``prior``): no model is named.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class Model(Protocol):
    """What this module needs of a model (see :class:`calib.fit.model.Model`)."""

    @property
    def k(self) -> int: ...

    def predict(self, p: FloatArray, src: FloatArray) -> FloatArray: ...

    def jacobian(self, p: FloatArray, src: FloatArray) -> FloatArray: ...

    def prior(self, p: FloatArray) -> tuple[FloatArray, FloatArray] | None: ...

__all__ = [
    "LOSSES",
    "refine",
    "levenberg_marquardt",
    "jac_cols",
    "safe_inv_psd",
    "loss_weights",
    "loss_curvature",
    "robust_cost",
    "robust_cov",
    "solution_cost",
]

LOSSES = ("linear", "huber", "soft_l1", "cauchy", "arctan")
# Above this many pairs, linear-loss refinement uses normal-equation LM (see
# levenberg_marquardt) instead of MINPACK.
_LARGE_N = 20_000


def jac_cols(model: Model, p: FloatArray, src: FloatArray) -> FloatArray:
    """The model's Jacobian laid out as (k, 2, N): contiguous per parameter and coordinate.

    The built-in models build it in that layout and return an (N, 2, k) view, so
    this is free for them.
    """
    return np.moveaxis(model.jacobian(p, src), (0, 1, 2), (2, 1, 0))


def safe_inv_psd(jtj: FloatArray) -> FloatArray:
    """Inverse of a symmetric PSD matrix with diagonal scaling (well-conditioned)."""
    d = np.sqrt(np.diag(jtj))
    if not np.all(d > 0):
        return np.full_like(jtj, np.nan)
    ds = jtj / np.outer(d, d)
    try:
        inv = np.linalg.inv(ds)
    except np.linalg.LinAlgError:
        return np.full_like(jtj, np.nan)
    return inv / np.outer(d, d)


# ----------------------------------------------------------------------------- losses
def loss_weights(loss: str, r: FloatArray, f_scale: float) -> FloatArray:
    """ρ'(z) of scipy's losses at z = (r / f)², the IRLS weight of each residual."""
    z = (r / f_scale) ** 2
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1e-300)))
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    if loss == "arctan":
        return 1.0 / (1.0 + z * z)
    return np.ones_like(r)


def loss_curvature(loss: str, z: FloatArray) -> FloatArray:
    """ψ'(r)/1 = ρ'(z) + 2zρ''(z) at z = (r/f)², the M-estimator's curvature weight."""
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 0.0)
    if loss == "soft_l1":
        return (1.0 + z) ** -1.5
    if loss == "cauchy":
        return (1.0 - z) / (1.0 + z) ** 2
    if loss == "arctan":
        return (1.0 - 3.0 * z * z) / (1.0 + z * z) ** 2
    return np.ones_like(z)


def robust_cost(loss: str, r: FloatArray, f_scale: float) -> float:
    """Σρ of the (whitened) residuals, in squared target units (scipy's convention ×2)."""
    z = (r / f_scale) ** 2
    if loss == "huber":
        rho = np.where(z <= 1.0, z, 2.0 * np.sqrt(z) - 1.0)
    elif loss == "soft_l1":
        rho = 2.0 * (np.sqrt(1.0 + z) - 1.0)
    elif loss == "cauchy":
        rho = np.log1p(z)
    elif loss == "arctan":
        rho = np.arctan(z)
    else:
        rho = z
    return float(np.sum(rho)) * f_scale**2


def solution_cost(
    model: Model,
    p: FloatArray,
    src: FloatArray,
    dst: FloatArray,
    w: FloatArray | None,
    loss: str,
    f_scale: float,
) -> float:
    """The fit's objective at ``p``: the loss of the weighted residuals."""
    r = model.predict(p, src) - dst
    if w is not None:
        r = r * np.sqrt(w)[:, None]
    return robust_cost(loss, r, f_scale)


# ----------------------------------------------------------------------------- refinement
def refine(
    model: Model,
    p0: FloatArray,
    src: FloatArray,
    dst: FloatArray,
    w: FloatArray | None,
    loss: str,
    f_scale: float,
) -> FloatArray:
    """Least-squares refinement of ``p0`` with scipy.optimize.least_squares.

    Minimises ``Σ ρ(wᵢ|T_p(srcᵢ) - dstᵢ|²)`` (plus the model's prior, if any) with
    the analytic Jacobian; above 20 000 pairs with the linear loss, Levenberg–
    Marquardt on the normal equations instead (:func:`levenberg_marquardt`).
    """
    from scipy.optimize import least_squares

    sw = None if w is None else np.sqrt(w)
    k = p0.size
    has_prior = model.prior(p0) is not None

    def res(p: FloatArray) -> FloatArray:
        r = (model.predict(p, src) - dst).T  # (2, N)
        r = (r if sw is None else r * sw).ravel()
        if has_prior:
            r = np.concatenate([r, model.prior(p)[0]])  # type: ignore[index]
        return r

    def jac(p: FloatArray) -> FloatArray:
        j = jac_cols(model, p, src)  # (k, 2, N)
        if sw is not None:
            j = j * sw
        j = j.reshape(k, -1).T  # (2N, k), Fortran-ordered as MINPACK wants
        if has_prior:
            j = np.vstack([j, model.prior(p)[1]])  # type: ignore[index]
        return j

    if loss == "linear" and src.shape[0] > _LARGE_N:

        def normal(p: FloatArray) -> tuple[FloatArray, FloatArray, float]:
            r = res(p)
            j = jac(p)
            return j.T @ j, j.T @ r, float(r @ r)

        return levenberg_marquardt(normal, p0)
    method = "lm" if loss == "linear" and 2 * src.shape[0] > k else "trf"
    kw: dict[str, Any] = {"method": method, "x_scale": "jac"}
    if method == "trf":
        kw.update(loss=loss, f_scale=f_scale)
    if loss in ("huber", "cauchy", "arctan"):
        # from a start the outliers pulled away, trf stalls with these losses (seen: a
        # similarity 0.08° off at 1.5-4× the cost of the truth); soft_l1 first
        p0 = least_squares(res, p0, jac=jac, **{**kw, "loss": "soft_l1"}).x
    out = least_squares(res, p0, jac=jac, **kw)
    return out.x


def levenberg_marquardt(
    normal: Any, p0: FloatArray, max_iter: int = 50, info: dict[str, Any] | None = None
) -> FloatArray:
    """Levenberg–Marquardt on the k×k normal equations, for very many residuals.

    Why not scipy: MINPACK (``least_squares(method="lm")``) QR-factorises the whole
    2N×k Jacobian at every step; for 10⁶ pairs that was about 2 s here, against the
    ≤ 0.2 s the issue asks for. Here each step is one pass over the points (``JᵀJ``
    and ``Jᵀr`` from moments or by BLAS) and a k×k solve. Started from the closed
    form it converges in a few steps. ``least_squares`` stays in use for robust
    losses and for fewer pairs, and tests/test_fit.py checks that both give the same
    fit and covariance (``test_normal_equation_lm_gives_scipys_*``).

    ``normal(p) -> (JᵀWJ, JᵀWr, rᵀWr)``; ``info`` (optional dict) receives the
    final ``jtj``.
    """
    p = p0.astype(np.float64).copy()
    jtj, g, cost = normal(p)
    mu = 1e-6
    for _ in range(max_iter):
        d = np.diag(jtj).copy()
        d[d <= 0] = 1.0
        improved = False
        for _ in range(20):
            try:
                step = -np.linalg.solve(jtj + mu * np.diag(d), g)
            except np.linalg.LinAlgError:
                mu *= 10.0
                continue
            # decrease of rᵀr the linearised model predicts (cost is rᵀr, g is Jᵀr)
            predicted = -2.0 * float(g @ step) - float(step @ jtj @ step)
            if predicted <= 1e-10 * max(cost, 1e-300):
                if info is not None:
                    info["jtj"] = jtj
                return p  # converged: no step can improve the cost measurably
            jtj_new, g_new, cost_new = normal(p + step)
            if cost_new <= cost:
                improved = True
                break
            mu *= 10.0
        if not improved:
            break
        p = p + step
        # a relative cost decrease of 1e-10 moves the parameters by ~1e-5 σ: done
        small = cost - cost_new <= 1e-10 * max(cost, 1e-300)
        jtj, g, cost = jtj_new, g_new, cost_new
        mu = max(mu / 10.0, 1e-12)
        if small:
            break
    if info is not None:
        info["jtj"] = jtj
    return p


# ----------------------------------------------------------------------------- covariance
def normal_from_jacobian(
    model: Model, p: FloatArray, src: FloatArray, comp_w: FloatArray | None
) -> FloatArray:
    """``JᵀWJ`` from the Jacobian (``comp_w``: weight per residual component, (n, 2))."""
    k = model.k
    g = jac_cols(model, p, src).reshape(k, -1)  # (k, 2n)
    if comp_w is None:
        return g @ g.T
    return (g * comp_w.T.reshape(1, -1)) @ g.T


def robust_cov(
    model: Model,
    p: FloatArray,
    s_in: FloatArray,
    r_in: FloatArray,
    w_in: FloatArray | None,
    loss: str,
    f_scale: float,
    dof: int,
) -> tuple[FloatArray, float]:
    """Sandwich covariance ``A⁻¹ B A⁻¹ · 2n/dof`` of an M-estimate, and its effective s².

    ``A = Σ ψ'(eᵢ) JᵢᵀJᵢ`` and ``B = Σ ψ(eᵢ)² JᵢᵀJᵢ`` over the whitened residual
    components ``e = √w r`` (ψ' clipped at 0 for the redescending losses). With
    ``s² = Σψ²/dof`` instead, an outlier the loss has already discounted would still
    inflate every σ (a 0.5 mm outlier among 2 µm pairs: ×3 for soft_l1).
    """
    k = model.k
    n = s_in.shape[0]
    if dof <= 0:
        return np.full((k, k), np.nan), math.nan
    sw = np.ones(n) if w_in is None else np.sqrt(w_in)
    e = (r_in * sw[:, None]).T.ravel()  # (2n,), x components first as in jac_cols
    g = jac_cols(model, p, s_in).reshape(k, -1) * np.tile(sw, 2)
    z = (e / f_scale) ** 2
    psi = loss_weights(loss, e, f_scale) * e
    dpsi = np.clip(loss_curvature(loss, z), 0.0, None)
    a_inv = safe_inv_psd((g * dpsi) @ g.T)
    cov = a_inv @ ((g * psi * psi) @ g.T) @ a_inv * (2 * n / dof)
    mean_dpsi = float(np.mean(dpsi))
    s2 = float(psi @ psi) / dof / mean_dpsi**2 if mean_dpsi > 0 else math.nan
    return cov, s2
