"""Estimators: fit a transform ``target_T_source`` from point pairs.

Models (parameters in brackets; the linear part follows :mod:`calib.transform`,
``A = R(θ) · diag(λx, λy) · M`` with ``M = diag(1, -1)`` when mirrored):

``rigid`` [x, y, θ]
    rotation and translation, λ = 1.
``rigid_scale`` [x, y, θ]
    rigid with a known λ (``scale=``).
``similarity`` [x, y, θ, λ]
    rigid plus one scale.
``anisotropic`` [x, y, θ, λx, λy]
    one scale per source axis (pixel aspect ratio).
``affine`` [x, y, a11, a12, a21, a22]
    any linear part (adds shear).
``projective`` [h11 … h32], h33 = 1
    homography (a tilted camera).

How each is solved (all vectorised over points):

* rigid, rigid_scale, similarity: weighted Umeyama/Procrustes closed form, which
  *is* the least-squares optimum (weights included), so there is no refinement
  unless a robust ``loss`` is asked for. Both handednesses come out of the same
  2×2 cross-covariance, so ``mirror="auto"`` costs nothing.
* affine: weighted linear least squares (2×2 normal equations), exact.
* anisotropic: affine closed form decomposed into (θ, λx, λy), then
  :func:`scipy.optimize.least_squares` (Levenberg–Marquardt on the k×k normal
  equations above 20 000 pairs, where MINPACK's 2N×k factorisation gets slow).
* projective: Hartley-normalised DLT (from 3×3 moment matrices, so 10⁶ pairs need
  no 2N×9 matrix), then geometric (target-space) refinement in normalised
  coordinates: Levenberg–Marquardt on normal equations assembled from one 9×9
  Gram matrix (one Gauss–Newton step usually converges from the DLT), or
  :func:`scipy.optimize.least_squares` when a robust ``loss`` is asked for.
* robust losses (any model): :func:`scipy.optimize.least_squares` with that loss,
  from the closed form (through a soft_l1 fit first for huber, cauchy and arctan,
  where trf otherwise stalls or finds a local minimum).
* RANSAC (``ransac=``): MSAC over minimal samples (unweighted), then the model is
  refitted (with the weights) on the inliers until the inlier set is stable.

The least-squares criterion is the squared residual in *target* units:
``Σ wᵢ |qᵢ - T(pᵢ)|²``. This is the maximum-likelihood fit when the noise is
isotropic Gaussian on the target side; with the noise on the source side it is so
to first order for rigid and similarity maps (which keep it isotropic).

Uncertainty: ``cov = s² (Jᵀ W J)⁻¹`` with ``s² = Σ wᵢ|rᵢ|² / (2n - k)``, J the
analytic Jacobian of the mapped points with respect to the model parameters at
the solution (``JᵀWJ`` from moment sums for the closed forms and the homography,
so no 2N×k matrix is formed). With a robust loss it is the M-estimator's sandwich
``A⁻¹BA⁻¹·2n/dof`` (A from the loss curvature ψ', B from ψ²), so an outlier the loss
discounts does not inflate the σ (checked by Monte Carlo in the tests). Derived
parameters (x, y, θ, λ of an affine or projective fit) get their 1σ by the delta
method.

Leave-one-out prediction errors are computed on first access (lazily), so a
10⁶-pair fit does not pay for them: exactly by down-dating the closed-form sums
(rigid, rigid_scale, similarity with the linear loss), exactly by the hat matrix
(affine), by refits for other models up to 60 inliers (where the linearised hat
matrix is poor: high leverage), and to first order by the linearised hat matrix
beyond.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import DegenerateGeometryError, InsufficientDataError, InvalidInputError
from calib.transform import Transform2D, as_xy

__all__ = [
    "MODELS",
    "MIN_PAIRS",
    "fit",
    "FitResult",
    "compare_models",
    "ModelComparison",
    "read_pairs_csv",
]

FloatArray = NDArray[np.float64]
MirrorOption = Literal["auto"] | bool

MODELS: tuple[str, ...] = (
    "rigid",
    "rigid_scale",
    "similarity",
    "anisotropic",
    "affine",
    "projective",
)
#: Fewest pairs each model can be fitted from.
MIN_PAIRS: dict[str, int] = {
    "rigid": 2,
    "rigid_scale": 2,
    "similarity": 2,
    "anisotropic": 3,
    "affine": 3,
    "projective": 4,
}
_NATIVE: dict[str, tuple[str, ...]] = {
    "rigid": ("x", "y", "theta"),
    "rigid_scale": ("x", "y", "theta"),
    "similarity": ("x", "y", "theta", "scale"),
    "anisotropic": ("x", "y", "theta", "scale_x", "scale_y"),
    "affine": ("x", "y", "a11", "a12", "a21", "a22"),
    "projective": ("h11", "h12", "h13", "h21", "h22", "h23", "h31", "h32"),
}
_DERIVED = ("x", "y", "theta_deg", "scale", "scale_x", "scale_y")
_HANDED = ("rigid", "rigid_scale", "similarity", "anisotropic")
_CLOSED = ("rigid", "rigid_scale", "similarity")
_LOSSES = ("linear", "huber", "soft_l1", "cauchy", "arctan")
# Margin (in units of the residual variance s²) below which the handedness decision
# of mirror="auto" is reported as weak.
_MIRROR_MARGIN = 25.0
# Above this many pairs, linear-loss refinement uses normal-equation LM (see
# _levenberg_marquardt) instead of MINPACK.
_LARGE_N = 20_000
# Up to this many inliers, leave-one-out errors of the iterative models (anisotropic,
# projective, robust losses) come from refits rather than the linearised hat matrix.
_LOO_REFIT_N = 60
# The homography's normal equations come from one 9×9 Gram matrix (_proj_normal),
# cheaper than MINPACK at any N; scipy is used for it only with a robust loss.
_PROJ_LM_N = 0


# =============================================================================== model algebra
def _scales(model: str, p: FloatArray, fixed_scale: float | None) -> tuple[float, float]:
    """(λx, λy) of a handed model from its native parameter vector."""
    if model == "rigid":
        return 1.0, 1.0
    if model == "rigid_scale":
        return float(fixed_scale), float(fixed_scale)  # type: ignore[arg-type]
    if model == "similarity":
        return p[3], p[3]
    return p[3], p[4]


def _matrix(model: str, p: FloatArray, mirrored: bool, fixed_scale: float | None) -> FloatArray:
    """3×3 matrix of a model from its native parameter vector."""
    if model in _HANDED:
        x, y, th = p[0], p[1], p[2]
        lx, ly = _scales(model, p, fixed_scale)
        c, s = math.cos(th), math.sin(th)
        my = -1.0 if mirrored else 1.0
        return np.array([[c * lx, -s * ly * my, x], [s * lx, c * ly * my, y], [0.0, 0.0, 1.0]])
    if model == "affine":
        x, y, a11, a12, a21, a22 = p
        return np.array([[a11, a12, x], [a21, a22, y], [0.0, 0.0, 1.0]])
    return np.append(p, 1.0).reshape(3, 3)


def _apply(m: FloatArray, pts: FloatArray) -> FloatArray:
    out = pts @ m[:2, :2].T + m[:2, 2]
    if m[2, 0] != 0.0 or m[2, 1] != 0.0:
        out /= (pts @ m[2, :2] + m[2, 2])[:, None]
    return out


def _jac_cols(
    model: str, p: FloatArray, mirrored: bool, fixed_scale: float | None, pts: FloatArray
) -> FloatArray:
    """∂T(pts)/∂params laid out as (k, 2, N): contiguous per parameter and coordinate."""
    n = pts.shape[0]
    k = len(_NATIVE[model])
    jac = np.zeros((k, 2, n))
    u, v = pts[:, 0], pts[:, 1]
    if model in _HANDED:
        th = p[2]
        c, s = math.cos(th), math.sin(th)
        my = -1.0 if mirrored else 1.0
        lx, ly = _scales(model, p, fixed_scale)
        a = lx * u
        b = (ly * my) * v
        jac[0, 0] = 1.0
        jac[1, 1] = 1.0
        # mapped - t = R (a, b); its derivative in θ is R (a, b) turned by 90°
        jac[2, 0] = -(s * a + c * b)
        jac[2, 1] = c * a - s * b
        if model == "similarity":
            mv = my * v
            jac[3, 0] = c * u - s * mv
            jac[3, 1] = s * u + c * mv
        elif model == "anisotropic":
            jac[3, 0] = c * u
            jac[3, 1] = s * u
            jac[4, 0] = (-s * my) * v
            jac[4, 1] = (c * my) * v
        return jac
    if model == "affine":
        jac[0, 0] = 1.0
        jac[1, 1] = 1.0
        jac[2, 0] = u
        jac[3, 0] = v
        jac[4, 1] = u
        jac[5, 1] = v
        return jac
    h = p
    iw = 1.0 / (h[6] * u + h[7] * v + 1.0)
    xs = (h[0] * u + h[1] * v + h[2]) * iw
    ys = (h[3] * u + h[4] * v + h[5]) * iw
    ui, vi = u * iw, v * iw
    jac[0, 0] = ui
    jac[1, 0] = vi
    jac[2, 0] = iw
    jac[3, 1] = ui
    jac[4, 1] = vi
    jac[5, 1] = iw
    jac[6, 0] = -xs * ui
    jac[7, 0] = -xs * vi
    jac[6, 1] = -ys * ui
    jac[7, 1] = -ys * vi
    return jac


def _point_jac(
    model: str, p: FloatArray, mirrored: bool, fixed_scale: float | None, pts: FloatArray
) -> FloatArray:
    """∂T(pts)/∂params, shape (N, 2, k) (a view of :func:`_jac_cols`)."""
    return np.moveaxis(_jac_cols(model, p, mirrored, fixed_scale, pts), (0, 1, 2), (2, 1, 0))


def _derived(m: FloatArray) -> FloatArray:
    """(x, y, θ in degrees, λ, λx, λy) of a 3×3 matrix, as Transform2D defines them."""
    a = m[:2, :2] / m[2, 2]
    det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    col0 = a[:, 0]
    th = math.atan2(col0[1], col0[0])  # M flips the second column only
    return np.array(
        [
            m[0, 2] / m[2, 2],
            m[1, 2] / m[2, 2],
            math.degrees(th),
            math.sqrt(abs(det)),
            math.hypot(a[0, 0], a[1, 0]),
            math.hypot(a[0, 1], a[1, 1]),
        ]
    )


def _safe_inv_psd(jtj: FloatArray) -> FloatArray:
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


# =============================================================================== validation
def _a(model: str) -> str:
    """'a rigid' / 'an affine': the article for a model name."""
    return f"{'an' if model[0] in 'aeiou' else 'a'} {model}"


def _check_geometry(model: str, mo: _Moments, mirror: MirrorOption) -> None:
    """Raise DegenerateGeometryError when the points cannot determine the model."""
    for name, cov, c in (("source", mo.cpp, mo.pbar), ("target", mo.cqq, mo.qbar)):
        ev = np.linalg.eigvalsh(cov / mo.wsum)
        mag = float(np.max(np.abs(c))) + 1.0
        if ev[1] <= (1e-9 * mag) ** 2:
            raise DegenerateGeometryError(
                f"{name} points are coincident (spread {math.sqrt(max(ev[1], 0.0)):.3g}): "
                f"{_a(model)} fit needs points spread over the field"
            )
        collinear = ev[0] <= 1e-10 * ev[1]
        needs_area = model in ("anisotropic", "affine", "projective")
        if collinear and needs_area:
            raise DegenerateGeometryError(
                f"{name} points are collinear: {_a(model)} fit needs at least "
                f"{MIN_PAIRS[model]} points not on one line"
            )
        if collinear and mirror == "auto" and name == "source" and model in _HANDED:
            raise DegenerateGeometryError(
                "source points are collinear (as 2 pairs always are): mirror='auto' "
                "cannot tell the handedness from them; pass mirror=True or False, "
                "or add a pair off the line"
            )


def _validate(
    source_pts: ArrayLike,
    target_pts: ArrayLike,
    model: str,
    mirror: object,
    scale: float | None,
    weights: ArrayLike | None,
    loss: str,
) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    if model not in MODELS:
        raise InvalidInputError(f"unknown model {model!r}; expected one of {', '.join(MODELS)}")
    if not (mirror == "auto" or mirror is True or mirror is False):
        raise InvalidInputError(f"mirror must be 'auto', True or False, got {mirror!r}")
    if loss not in _LOSSES:
        raise InvalidInputError(f"unknown loss {loss!r}; expected one of {', '.join(_LOSSES)}")
    if model == "rigid_scale":
        if scale is None:
            raise InvalidInputError("model 'rigid_scale' needs the known scale: pass scale=λ")
        if not (np.isfinite(scale) and scale > 0):
            raise InvalidInputError(f"scale must be a positive finite number, got {scale!r}")
    elif scale is not None:
        raise InvalidInputError(
            f"scale= is only used by model 'rigid_scale' (got model {model!r}); "
            "use model='rigid_scale' to fit with a known scale"
        )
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
    n = src.shape[0]
    need = MIN_PAIRS[model]
    if n < need:
        raise InsufficientDataError(f"model {model!r} needs at least {need} point pairs, got {n}")
    if mirror == "auto" and model in _HANDED and n < 3:
        raise InsufficientDataError(
            f"mirror='auto' needs at least 3 pairs, not all on one line, to tell the "
            f"handedness (got {n}); pass mirror=True or False for a {model} fit from {n}"
        )
    return src, dst, w


# =============================================================================== closed forms
@dataclass
class _Moments:
    """Weighted sums of a set of pairs, centred at the weighted centroids."""

    wsum: float
    pbar: FloatArray
    qbar: FloatArray
    cpp: FloatArray  # Σ w p_c p_cᵀ (2×2)
    cross: FloatArray  # Σ w p_c q_cᵀ (2×2)
    cqq: FloatArray  # Σ w q_c q_cᵀ (2×2)

    @property
    def spp(self) -> float:
        return float(self.cpp[0, 0] + self.cpp[1, 1])

    @property
    def sqq(self) -> float:
        return float(self.cqq[0, 0] + self.cqq[1, 1])

    def source_raw(self) -> FloatArray:
        """Σ w p̃ p̃ᵀ with p̃ = (1, u, v), uncentred (3×3)."""
        sp = self.wsum * self.pbar
        m = np.empty((3, 3))
        m[0, 0] = self.wsum
        m[0, 1:] = m[1:, 0] = sp
        m[1:, 1:] = self.cpp + self.wsum * np.outer(self.pbar, self.pbar)
        return m


def _moments(src: FloatArray, dst: FloatArray, w: FloatArray | None) -> _Moments:
    """All second moments in one BLAS call on the (N, 4) centred pairs."""
    x = np.concatenate([src, dst], axis=1)
    if w is None:
        wsum = float(src.shape[0])
        c = x.mean(axis=0)
        x -= c
        m = x.T @ x
    else:
        wsum = float(w.sum())
        c = (w @ x) / wsum
        x -= c
        m = (x * w[:, None]).T @ x
    return _Moments(wsum, c[:2], c[2:], m[:2, :2], m[:2, 2:], m[2:, 2:])


def _procrustes(
    mo: _Moments, model: str, mirrored: bool, fixed_scale: float | None
) -> tuple[FloatArray, float]:
    """Closed-form rigid/similarity parameters and the weighted SSE for one handedness."""
    c = mo.cross
    if mirrored:
        a = c[0, 0] - c[1, 1]
        b = c[0, 1] + c[1, 0]
    else:
        a = c[0, 0] + c[1, 1]
        b = c[0, 1] - c[1, 0]
    th = math.atan2(b, a)
    rho = math.hypot(a, b)
    if model == "similarity":
        lam = rho / mo.spp
    elif model == "rigid":
        lam = 1.0
    else:
        lam = float(fixed_scale)  # type: ignore[arg-type]
    sse = max(mo.sqq - 2.0 * lam * rho + lam * lam * mo.spp, 0.0)
    ct, st = math.cos(th), math.sin(th)
    my = -1.0 if mirrored else 1.0
    pu, pv = mo.pbar[0], my * mo.pbar[1]
    tx = mo.qbar[0] - lam * (ct * pu - st * pv)
    ty = mo.qbar[1] - lam * (st * pu + ct * pv)
    p = [tx, ty, th] + ([lam] if model == "similarity" else [])
    return np.array(p), sse


def _affine_closed(mo: _Moments) -> FloatArray:
    """Weighted linear least-squares affine parameters [x, y, a11, a12, a21, a22]."""
    try:
        a = np.linalg.solve(mo.cpp, mo.cross).T  # q_c = A p_c
    except np.linalg.LinAlgError:
        raise DegenerateGeometryError(
            "source points are collinear: affine fit impossible"
        ) from None
    t = mo.qbar - a @ mo.pbar
    return np.array([t[0], t[1], a[0, 0], a[0, 1], a[1, 0], a[1, 1]])


def _normaliser(c: FloatArray, sum_sq: float, wsum: float) -> FloatArray:
    """Hartley normalisation: centroid ``c`` to the origin, RMS distance √2."""
    d2 = sum_sq / wsum
    s = math.sqrt(2.0 / d2) if d2 > 0 else 1.0
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def _dlt_normalised(
    uv: tuple[FloatArray, FloatArray],
    xy: tuple[FloatArray, FloatArray],
    w: FloatArray | None,
    buf: FloatArray | None = None,
) -> FloatArray:
    """Homography between normalised points (coordinate rows), from 3×3 moment matrices.

    ``AᵀA`` of the DLT system is assembled from ``Σ w p̃p̃ᵀ`` scaled by 1, x, y and
    x² + y², so no 2N×9 matrix is formed. ``buf``: optional (≥15, N) work buffer.
    """
    n = uv[0].shape[0]
    buf = np.empty((15, n)) if buf is None else buf
    ph = buf[12:15]
    ph[0] = uv[0]
    ph[1] = uv[1]
    ph[2] = 1.0
    x, y = xy
    c = buf[0:12]  # p̃ scaled by w, w x, w y, w (x² + y²)
    if w is None:
        c[0:3] = ph
    else:
        np.multiply(ph, w, out=c[0:3])
    np.multiply(c[0:3], x, out=c[3:6])
    np.multiply(c[0:3], y, out=c[6:9])
    r2 = np.multiply(x, x, out=c[11])
    r2 += y * y
    np.multiply(c[0:2], r2, out=c[9:11])
    c[11] = c[2] * r2 if w is not None else r2
    mm = ph @ c.T  # (3, 12)
    m0, mu, mv, muv = mm[:, 0:3], mm[:, 3:6], mm[:, 6:9], mm[:, 9:12]
    z = np.zeros((3, 3))
    ata = np.block([[m0, z, -mu], [z, m0, -mv], [-mu, -mv, muv]])
    evals, evecs = np.linalg.eigh(ata)
    if evals[1] <= 1e-12 * max(evals[-1], 1e-300):
        raise DegenerateGeometryError(
            "the points do not determine a homography (three or more are collinear)"
        )
    return evecs[:, 0].reshape(3, 3)


# =============================================================================== estimation
@dataclass
class _Estimate:
    p: FloatArray
    mirrored: bool
    cost: float
    other_cost: float | None = None  # cost of the other handedness (mirror="auto")
    closed: bool = False  # closed-form least-squares solution
    mo: _Moments | None = None  # moments of the pairs it was fitted to
    buf: FloatArray | None = None  # work buffer (projective), reused for the covariance
    cov_unscaled: FloatArray | None = None  # (JᵀWJ)⁻¹ when the solver already has it


def _loss_weights(loss: str, r: FloatArray, f_scale: float) -> FloatArray:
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


def _loss_curvature(loss: str, z: FloatArray) -> FloatArray:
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


def _robust_cov(
    model: str,
    est: _Estimate,
    fixed_scale: float | None,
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
    k = len(_NATIVE[model])
    n = s_in.shape[0]
    if dof <= 0:
        return np.full((k, k), np.nan), math.nan
    sw = np.ones(n) if w_in is None else np.sqrt(w_in)
    e = (r_in * sw[:, None]).T.ravel()  # (2n,), x components first as in _jac_cols
    g = _jac_cols(model, est.p, est.mirrored, fixed_scale, s_in).reshape(k, -1) * np.tile(sw, 2)
    z = (e / f_scale) ** 2
    psi = _loss_weights(loss, e, f_scale) * e
    dpsi = np.clip(_loss_curvature(loss, z), 0.0, None)
    a_inv = _safe_inv_psd((g * dpsi) @ g.T)
    cov = a_inv @ ((g * psi * psi) @ g.T) @ a_inv * (2 * n / dof)
    mean_dpsi = float(np.mean(dpsi))
    s2 = float(psi @ psi) / dof / mean_dpsi**2 if mean_dpsi > 0 else math.nan
    return cov, s2


def _robust_cost(loss: str, r: FloatArray, f_scale: float) -> float:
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


def _refine(
    model: str,
    p0: FloatArray,
    mirrored: bool,
    fixed_scale: float | None,
    src: FloatArray,
    dst: FloatArray,
    w: FloatArray | None,
    loss: str,
    f_scale: float,
) -> FloatArray:
    """Least-squares refinement with scipy.optimize.least_squares."""
    from scipy.optimize import least_squares

    sw = None if w is None else np.sqrt(w)
    k = p0.size

    def res(p: FloatArray) -> FloatArray:
        r = (_apply(_matrix(model, p, mirrored, fixed_scale), src) - dst).T  # (2, N)
        return (r if sw is None else r * sw).ravel()

    def jac(p: FloatArray) -> FloatArray:
        j = _jac_cols(model, p, mirrored, fixed_scale, src)  # (k, 2, N)
        if sw is not None:
            j *= sw
        return j.reshape(k, -1).T  # (2N, k), Fortran-ordered as MINPACK wants

    if loss == "linear" and src.shape[0] > _LARGE_N:

        def normal(p: FloatArray) -> tuple[FloatArray, FloatArray, float]:
            r = res(p)
            j = jac(p)
            return j.T @ j, j.T @ r, float(r @ r)

        return _levenberg_marquardt(normal, p0)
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


def _proj_normal(
    h: FloatArray,
    uv: tuple[FloatArray, FloatArray],
    xy: tuple[FloatArray, FloatArray] | None,
    w: FloatArray | None,
    buf: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray | None, float]:
    """Normal equations ``JᵀWJ``, ``JᵀWr`` and ``rᵀWr`` of a homography, from one Gram matrix.

    Avoids the (2N, 8) Jacobian: per point the x row is ``[a, 0, -x' b]`` and the
    y row ``[0, a, -y' b]`` with ``b = (u, v)/w``, ``a = (b, 1/w)``; every block
    of the normal equations is a block of ``Z W Zᵀ`` with ``Z = [a; x'b; y'b; rx; ry]``.
    ``uv`` and ``xy`` are contiguous coordinate rows; ``buf`` an optional (≥11, N)
    work buffer (fresh 10⁶-element arrays cost more in page faults than in flops).
    """
    u, v = uv
    n = u.shape[0]
    z = np.empty((11, n)) if buf is None else buf[:11]
    np.multiply(u, h[6], out=z[2])
    z[2] += v * h[7] if buf is None else np.multiply(v, h[7], out=z[9])
    z[2] += 1.0
    np.reciprocal(z[2], out=z[2])
    np.multiply(u, z[2], out=z[0])
    np.multiply(v, z[2], out=z[1])
    xs, ys = z[9], z[10]
    np.dot(h[0:3], z[0:3], out=xs)
    np.dot(h[3:6], z[0:3], out=ys)
    np.multiply(z[0], xs, out=z[3])
    np.multiply(z[1], xs, out=z[4])
    np.multiply(z[0], ys, out=z[5])
    np.multiply(z[1], ys, out=z[6])
    ncol = 7
    if xy is not None:
        np.subtract(xs, xy[0], out=z[7])
        np.subtract(ys, xy[1], out=z[8])
        ncol = 9
    zz = z[:ncol]
    g = zz @ zz.T if w is None else (zz * w) @ zz.T
    jtj = np.zeros((8, 8))
    jtj[0:3, 0:3] = g[0:3, 0:3]
    jtj[3:6, 3:6] = g[0:3, 0:3]
    jtj[0:3, 6:8] = -g[0:3, 3:5]
    jtj[3:6, 6:8] = -g[0:3, 5:7]
    jtj[6:8, 6:8] = g[3:5, 3:5] + g[5:7, 5:7]
    jtj[6:8, 0:6] = jtj[0:6, 6:8].T
    if xy is None:
        return jtj, None, math.nan
    jtr = np.empty(8)
    jtr[0:3] = g[0:3, 7]
    jtr[3:6] = g[0:3, 8]
    jtr[6:8] = -(g[3:5, 7] + g[5:7, 8])
    return jtj, jtr, float(g[7, 7] + g[8, 8])


def _levenberg_marquardt(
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


def _estimate_handed(
    model: str,
    src: FloatArray,
    dst: FloatArray,
    w: FloatArray | None,
    mirrored: bool,
    fixed_scale: float | None,
    loss: str,
    f_scale: float,
    mo: _Moments,
) -> tuple[FloatArray, float, bool]:
    """Parameters and cost for one handedness; returns (p, cost, closed_form)."""
    if model in _CLOSED:
        p, sse = _procrustes(mo, model, mirrored, fixed_scale)
        if loss == "linear":
            return p, sse, True
    else:  # anisotropic: from the affine closed form
        pa = _affine_closed(mo)
        lin = np.array([[pa[2], pa[3]], [pa[4], pa[5]]])
        if mirrored:
            lin = lin * np.array([1.0, -1.0])
        th = math.atan2(lin[1, 0], lin[0, 0])
        lx = math.hypot(lin[0, 0], lin[1, 0])
        ly = -math.sin(th) * lin[0, 1] + math.cos(th) * lin[1, 1]
        ly = max(ly, 1e-6 * lx)
        p = np.array([pa[0], pa[1], th, lx, ly])
    p = _refine(model, p, mirrored, fixed_scale, src, dst, w, loss, f_scale)
    if model == "anisotropic" and (p[3] <= 0 or p[4] <= 0):
        # the optimiser crossed into the other handedness: the best map of this one
        # lies on its boundary, where one source axis collapses (λx or λy → 0). Its
        # cost is that of the collapsed map, not infinity: with near-collinear points
        # it is barely worse than the other handedness, and mirror="auto" must say so.
        return p, _collapsed_cost(mo, src, dst, w, loss, f_scale), False
    r = _apply(_matrix(model, p, mirrored, fixed_scale), src) - dst
    if w is not None:
        r = r * np.sqrt(w)[:, None]
    cost = _robust_cost(loss, r, f_scale)
    return p, cost, False


def _collapsed_cost(
    mo: _Moments,
    src: FloatArray,
    dst: FloatArray,
    w: FloatArray | None,
    loss: str,
    f_scale: float,
) -> float:
    """Cost of the best map that collapses one source axis (rank-1 linear part).

    ``q_c ≈ a p_c[j]`` for j = u or v, in closed form from the moments; the smaller
    of the two costs (with the loss evaluated at the least-squares map).
    """
    costs = []
    for j in (0, 1):
        if not mo.cpp[j, j] > 0:
            continue
        lin = np.zeros((2, 2))
        lin[:, j] = mo.cross[j, :] / mo.cpp[j, j]
        m = np.eye(3)
        m[:2, :2] = lin
        m[:2, 2] = mo.qbar - lin @ mo.pbar
        r = dst - _apply(m, src)
        if w is not None:
            r = r * np.sqrt(w)[:, None]
        costs.append(_robust_cost(loss, r, f_scale))
    return min(costs) if costs else math.inf


def _estimate(
    model: str,
    src: FloatArray,
    dst: FloatArray,
    w: FloatArray | None,
    mirror: MirrorOption,
    fixed_scale: float | None,
    loss: str,
    f_scale: float,
    mo: _Moments | None = None,
) -> _Estimate:
    if mo is None:
        mo = _moments(src, dst, w)
    if model in _HANDED:
        options = [False, True] if mirror == "auto" else [bool(mirror)]
        cands = [
            (_estimate_handed(model, src, dst, w, m, fixed_scale, loss, f_scale, mo), m)
            for m in options
        ]
        cands.sort(key=lambda c: c[0][1])
        (p, cost, closed), m = cands[0]
        other = cands[1][0][1] if len(cands) > 1 else None
        return _Estimate(p, m, cost, other, closed=closed, mo=mo)
    if model == "affine":
        p = _affine_closed(mo)
        if loss != "linear":
            p = _refine(model, p, False, None, src, dst, w, loss, f_scale)
            return _Estimate(p, False, 0.0, mo=mo)
        return _Estimate(p, False, 0.0, closed=True, mo=mo)
    # projective: normalised DLT, then geometric refinement in normalised coordinates
    ts = _normaliser(mo.pbar, mo.spp, mo.wsum)
    td = _normaliser(mo.qbar, mo.sqq, mo.wsum)
    n = src.shape[0]
    buf = np.empty((19, n))  # rows 15-18: normalised u, v, x, y
    uv = (buf[15], buf[16])
    xy = (buf[17], buf[18])
    for row, col, pts, c, sc in ((15, 0, src, mo.pbar, ts), (17, 0, dst, mo.qbar, td)):
        for k in (0, 1):
            np.subtract(pts[:, col + k], c[k], out=buf[row + k])
            buf[row + k] *= sc[0, 0]
    hn = _dlt_normalised(uv, xy, w, buf)
    if abs(hn[2, 2]) < 1e-12 * np.abs(hn).max():
        raise DegenerateGeometryError("homography maps the source centroid to infinity")
    hn = hn / hn[2, 2]
    cov_unscaled = None
    if loss == "linear" and n > _PROJ_LM_N:
        info: dict[str, Any] = {}
        pn = _levenberg_marquardt(
            lambda p: _proj_normal(p, uv, xy, w, buf), hn.ravel()[:8], info=info
        )
    else:
        sn = np.column_stack(uv)
        dn = np.column_stack(xy)
        # residuals are in normalised target units there: scale the loss's f_scale too
        pn = _refine("projective", hn.ravel()[:8], False, None, sn, dn, w, loss, f_scale * td[0, 0])
    tdi = np.linalg.inv(td)
    hp = tdi @ _matrix("projective", pn, False, None) @ ts
    h = hp / hp[2, 2]
    if loss == "linear" and n > _PROJ_LM_N:
        # (JᵀWJ)⁻¹ in raw parameters from the normalised one, by the chain rule:
        # vec(H') = (Td⁻¹ ⊗ Tsᵀ) vec(Hn), h = H'/H'₃₃; normalised residuals are
        # s_t × raw ones, so (JₙᵀJₙ)⁻¹ scales by s_t² to raw units.
        g_full = (np.eye(9) - np.outer(h.ravel(), np.eye(9)[8])) / hp[2, 2] @ np.kron(tdi, ts.T)
        g = g_full[:8, :8]
        cov_unscaled = g @ _safe_inv_psd(info["jtj"]) @ g.T * td[0, 0] ** 2
    return _Estimate(h.ravel()[:8], False, 0.0, mo=mo, buf=buf, cov_unscaled=cov_unscaled)


# =============================================================================== RANSAC / MSAC
def _minimal_model(
    model: str, src: FloatArray, dst: FloatArray, mirrored: bool, fixed_scale: float | None
) -> FloatArray | None:
    """3×3 hypothesis from a minimal sample, or None when the sample is degenerate."""
    if model in _CLOSED:
        mo = _moments(src, dst, None)
        if mo.spp <= 1e-18 * (1.0 + float(np.abs(mo.pbar).max())) ** 2:
            return None
        p, _ = _procrustes(mo, model, mirrored, fixed_scale)
        if model == "similarity" and not p[3] > 0:
            return None
        return _matrix(model, p, mirrored, fixed_scale)
    if model in ("anisotropic", "affine"):
        a = np.column_stack([src, np.ones(3)])
        if abs(np.linalg.det(a)) <= 1e-12 * (np.abs(a).max() ** 2):
            return None
        sol = np.linalg.solve(a, dst)  # 3×2
        m = np.eye(3)
        m[:2, :] = sol.T
        return m
    try:
        mo = _moments(src, dst, None)
        ts = _normaliser(mo.pbar, mo.spp, mo.wsum)
        td = _normaliser(mo.qbar, mo.sqq, mo.wsum)
        sn = ((src - mo.pbar) * ts[0, 0]).T
        dn = ((dst - mo.qbar) * td[0, 0]).T
        hn = _dlt_normalised((sn[0], sn[1]), (dn[0], dn[1]), None)
        h = np.linalg.solve(td, hn @ ts)
    except (DegenerateGeometryError, np.linalg.LinAlgError):
        return None
    if abs(h[2, 2]) < 1e-12 * np.abs(h).max():
        return None
    return h / h[2, 2]


def _msac(
    model: str,
    src: FloatArray,
    dst: FloatArray,
    threshold: float,
    mirror: MirrorOption,
    fixed_scale: float | None,
    seed: int | None,
    max_iter: int = 2000,
    confidence: float = 0.999,
) -> FloatArray:
    """Inlier mask of the best MSAC hypothesis (truncated squared-residual score)."""
    rng = np.random.default_rng(seed)
    n = src.shape[0]
    s = MIN_PAIRS[model]
    thr2 = threshold * threshold
    options = [False, True] if (mirror == "auto" and model in _CLOSED) else [mirror is True]
    best_score = math.inf
    best_mask = np.ones(n, dtype=bool)
    needed = max_iter
    it = 0
    while it < needed:
        it += 1
        idx = rng.choice(n, size=s, replace=False)
        for m in options:
            h = _minimal_model(model, src[idx], dst[idx], m, fixed_scale)
            if h is None:
                continue
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                r2 = np.sum((_apply(h, src) - dst) ** 2, axis=1)
            r2 = np.where(np.isfinite(r2), r2, np.inf)
            score = float(np.sum(np.minimum(r2, thr2)))
            if score < best_score:
                best_score = score
                best_mask = r2 < thr2
                frac = best_mask.mean()
                if frac >= 1.0:
                    needed = 0
                elif frac > 0:
                    needed = min(
                        max_iter,
                        math.ceil(math.log(1.0 - confidence) / math.log(1.0 - frac**s)),
                    )
    return best_mask


# =============================================================================== result
def _finite_or_none(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


@dataclass(eq=False)
class FitResult:
    """What :func:`fit` found, with its uncertainty.

    Attributes
    ----------
    transform : Transform2D
        ``target_T_source``.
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
    """

    transform: Transform2D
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
    _p: FloatArray = field(default_factory=lambda: np.zeros(0), repr=False)
    _fixed_scale: float | None = field(default=None, repr=False)
    _src: FloatArray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    _dst: FloatArray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    _w: FloatArray | None = field(default=None, repr=False)
    _closed: bool = field(default=False, repr=False)
    _f_scale: float = field(default=1.0, repr=False)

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
        g = _point_jac(self.model, self._p, self.mirrored, self._fixed_scale, pts)
        return np.einsum("mik,kl,mjl->mij", g, self.cov, g)

    def predict_sigma(self, source_pts: ArrayLike) -> FloatArray:
        """Predicted 1σ position error of the fitted map at source points.

        The radial value ``sqrt(σx² + σy²)`` of the mapped point, in target units,
        from the parameter covariance (it is smallest near the centroid of the
        pairs and grows outwards: the error map over a field of view).

        Parameters
        ----------
        source_pts : array_like, shape (2,) or (M, 2)

        Returns
        -------
        ndarray, shape (M,)
        """
        c = self.predict_cov(source_pts)
        return np.sqrt(c[:, 0, 0] + c[:, 1, 1])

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
        out = np.full(self.n_points, np.nan)
        idx = np.flatnonzero(self.inliers)
        src, dst = self._src[idx], self._dst[idx]
        w = None if self._w is None else self._w[idx]
        if idx.size - 1 < MIN_PAIRS[self.model]:
            return out
        if self._closed and self.model in _CLOSED and self.loss == "linear":
            out[idx] = _loo_procrustes(self.model, src, dst, w, self.mirrored, self._fixed_scale)
            return out
        if idx.size <= _LOO_REFIT_N and not (self.model == "affine" and self.loss == "linear"):
            # few pairs: the linearised hat matrix is poor exactly where it matters
            # (high leverage, e.g. a homography from 5 pairs, off by ~50 %), and refits are
            # cheap
            out[idx] = _loo_refit(self, src, dst, w)
            return out
        g = _point_jac(self.model, self._p, self.mirrored, self._fixed_scale, src)
        ww = np.ones(idx.size) if w is None else w
        jtj = np.einsum("n,nik,nil->kl", ww, g, g)
        inv = _safe_inv_psd(jtj)
        h = np.einsum("nik,kl,njl->nij", g, inv, g) * ww[:, None, None]  # (n, 2, 2)
        r = self.residuals[idx]
        eye = np.eye(2)
        with np.errstate(invalid="ignore", divide="ignore"):
            loo = np.linalg.solve(eye - h, r[:, :, None])[:, :, 0]
        out[idx] = np.linalg.norm(loo, axis=1)
        return out

    # ------------------------------------------------------------------ output
    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (non-finite numbers become None)."""
        return {
            "model": self.model,
            "source": self.transform.source,
            "target": self.transform.target,
            "matrix": self.transform.matrix.tolist(),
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
        }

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
        t = self.transform
        tu, su = target_unit, source_unit
        per = f"{tu}/{su}"
        lines = [
            f"{t.target}_T_{t.source}: {self.model}"
            f"{' (mirrored)' if self.mirrored else ''}, {self.n_points} pairs, "
            f"{self.n_rejected} rejected",
            f"  x        = {p['x']:.6f} ± {s['x']:.2g} {tu}",
            f"  y        = {p['y']:.6f} ± {s['y']:.2g} {tu}",
            f"  theta    = {p['theta_deg']:.5f} ± {s['theta_deg']:.2g} deg",
        ]
        if self.model == "anisotropic":
            lines += [
                f"  scale_x  = {p['scale_x']:.8g} ± {s['scale_x']:.2g} {per}",
                f"  scale_y  = {p['scale_y']:.8g} ± {s['scale_y']:.2g} {per}",
            ]
        else:
            fixed = " (fixed)" if self.model in ("rigid", "rigid_scale") else ""
            lines.append(f"  scale    = {p['scale']:.8g} ± {s['scale']:.2g} {per}{fixed}")
        if self.model in ("affine", "projective"):
            # units of the matrix entries: linear part tu/su, translation tu, tilt 1/su
            unit = {"a11": per, "a12": per, "a21": per, "a22": per, "h11": per, "h12": per,
                    "h21": per, "h22": per, "h13": tu, "h23": tu, "h31": f"1/{su}",
                    "h32": f"1/{su}"}  # fmt: skip
            names = _NATIVE[self.model]
            lines.append(
                "  "
                + ", ".join(
                    f"{n}={p[n]:.6g}±{s[n]:.2g} {unit[n]}" for n in names if n not in "xy"
                )
            )
        lines.append(f"  rms      = {self.rms:.4g} {tu}, max = {self.max:.4g} {tu}")
        if self.n_rejected:
            lines.append(f"  rejected = pairs {self.rejected.tolist()} (0-based)")
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def _loo_refit(
    r: FitResult, src: FloatArray, dst: FloatArray, w: FloatArray | None
) -> FloatArray:
    """Exact leave-one-out errors by refitting without each pair (few pairs only), (n,)."""
    n = src.shape[0]
    out = np.full(n, np.nan)
    mirror: MirrorOption = r.mirrored if r.model in _HANDED else False
    for i in range(n):
        keep = np.arange(n) != i
        wk = None if w is None else w[keep]
        try:
            est = _estimate(
                r.model, src[keep], dst[keep], wk, mirror, r._fixed_scale, r.loss, r._f_scale
            )
        except (DegenerateGeometryError, np.linalg.LinAlgError):
            continue
        if not np.isfinite(est.cost):
            continue
        m = _matrix(r.model, est.p, est.mirrored, r._fixed_scale)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            out[i] = float(np.hypot(*(dst[i] - _apply(m, src[i : i + 1]))[0]))
    return out


def _loo_procrustes(
    model: str,
    src: FloatArray,
    dst: FloatArray,
    w: FloatArray | None,
    mirrored: bool,
    fixed_scale: float | None,
) -> FloatArray:
    """Exact leave-one-out errors of the closed form by down-dating its sums, (n,)."""
    n = src.shape[0]
    ww = np.ones(n) if w is None else w
    # shift to the full centroid for numerical safety
    c_p = (ww @ src) / ww.sum()
    c_q = (ww @ dst) / ww.sum()
    p = src - c_p
    q = dst - c_q
    if mirrored:
        p = p * np.array([1.0, -1.0])
    wp, wq = p * ww[:, None], q * ww[:, None]
    sw = ww.sum() - ww  # (n,)
    sp = wp.sum(axis=0) - wp  # (n, 2)
    sq = wq.sum(axis=0) - wq
    cxx = (wp[:, 0] @ q[:, 0]) - wp[:, 0] * q[:, 0]
    cyy = (wp[:, 1] @ q[:, 1]) - wp[:, 1] * q[:, 1]
    cxy = (wp[:, 0] @ q[:, 1]) - wp[:, 0] * q[:, 1]
    cyx = (wp[:, 1] @ q[:, 0]) - wp[:, 1] * q[:, 0]
    spp = float(np.einsum("ij,ij->", wp, p)) - np.einsum("ij,ij->i", wp, p)
    with np.errstate(invalid="ignore", divide="ignore"):
        pb, qb = sp / sw[:, None], sq / sw[:, None]
        # centre the down-dated sums
        cxx = cxx - sw * pb[:, 0] * qb[:, 0]
        cyy = cyy - sw * pb[:, 1] * qb[:, 1]
        cxy = cxy - sw * pb[:, 0] * qb[:, 1]
        cyx = cyx - sw * pb[:, 1] * qb[:, 0]
        spp = spp - sw * np.einsum("ij,ij->i", pb, pb)
        a = cxx + cyy
        b = cxy - cyx
        th = np.arctan2(b, a)
        if model == "similarity":
            lam = np.hypot(a, b) / spp
        elif model == "rigid":
            lam = np.ones(n)
        else:
            lam = np.full(n, float(fixed_scale))  # type: ignore[arg-type]
        ct, st = np.cos(th), np.sin(th)
        dx, dy = p[:, 0] - pb[:, 0], p[:, 1] - pb[:, 1]
        px = qb[:, 0] + lam * (ct * dx - st * dy)
        py = qb[:, 1] + lam * (st * dx + ct * dy)
        err = np.hypot(q[:, 0] - px, q[:, 1] - py)
    err[~(spp > 0) | ~(sw > 0)] = np.nan
    return err


def _normal_matrix(
    model: str,
    est: _Estimate,
    fixed_scale: float | None,
    src: FloatArray,
    w: FloatArray | None,
) -> FloatArray:
    """``JᵀWJ`` at the solution from moments (no (2N, k) Jacobian)."""
    assert est.mo is not None
    if model == "projective":
        buf = est.buf
        if buf is not None and buf.shape[1] == src.shape[0]:
            buf[15] = src[:, 0]
            buf[16] = src[:, 1]
            return _proj_normal(est.p, (buf[15], buf[16]), None, w, buf)[0]
        return _proj_normal(est.p, (src[:, 0].copy(), src[:, 1].copy()), None, w)[0]
    raw = est.mo.source_raw()  # Σ w (1, u, v)(1, u, v)ᵀ
    if model == "affine":
        jtj = np.zeros((6, 6))
        for ix in ((0, 2, 3), (1, 4, 5)):
            jtj[np.ix_(ix, ix)] = raw
        return jtj
    # rigid family: columns e1, e2, λ J R M p, (R M p)
    th = est.p[2]
    c, s = math.cos(th), math.sin(th)
    my = -1.0 if est.mirrored else 1.0
    sp = raw[0, 1:]
    us = np.array([c * sp[0] - s * my * sp[1], s * sp[0] + c * my * sp[1]])  # R M Σwp
    spp_raw = float(raw[1, 1] + raw[2, 2])
    lam = {"rigid": 1.0, "rigid_scale": fixed_scale, "similarity": None}[model]
    lam = est.p[3] if lam is None else float(lam)
    k = 4 if model == "similarity" else 3
    jtj = np.zeros((k, k))
    jtj[0, 0] = jtj[1, 1] = raw[0, 0]
    jtj[0:2, 2] = jtj[2, 0:2] = lam * np.array([-us[1], us[0]])
    jtj[2, 2] = lam * lam * spp_raw
    if k == 4:
        jtj[0:2, 3] = jtj[3, 0:2] = us
        jtj[3, 3] = spp_raw
    return jtj


def _build_result(
    model: str,
    est: _Estimate,
    src: FloatArray,
    dst: FloatArray,
    w: FloatArray | None,
    inliers: NDArray[np.bool_],
    fixed_scale: float | None,
    loss: str,
    f_scale: float,
    source: str,
    target: str,
) -> FitResult:
    m = _matrix(model, est.p, est.mirrored, fixed_scale)
    try:
        transform = Transform2D(m, target, source)
    except InvalidInputError as exc:
        raise DegenerateGeometryError(f"the fitted {model} transform is singular: {exc}") from None
    residuals = dst - _apply(m, src)
    norms = np.hypot(residuals[:, 0], residuals[:, 1])
    all_in = bool(inliers.all())
    idx = slice(None) if all_in else np.flatnonzero(inliers)
    s_in = src[idx]
    r_in = residuals[idx]
    n_in = s_in.shape[0]
    w_in = None if w is None else w[idx]
    k = len(_NATIVE[model])
    dof = 2 * n_in - k

    # residual variance and weights per residual component
    comp_w: FloatArray | None = None
    if w_in is not None:
        comp_w = np.repeat(w_in[:, None], 2, axis=1)
    if loss != "linear":
        lw = _loss_weights(loss, r_in * (1.0 if w_in is None else np.sqrt(w_in)[:, None]), f_scale)
        comp_w = lw if comp_w is None else comp_w * lw
    if comp_w is None:
        sse = float(np.einsum("ij,ij->", r_in, r_in))
    else:
        sse = float(np.sum(comp_w * r_in * r_in))
    s2 = sse / dof if dof > 0 else math.nan

    if est.cov_unscaled is not None and loss == "linear":
        jtj = None
    elif loss == "linear" and est.mo is not None and model != "anisotropic":
        jtj = _normal_matrix(model, est, fixed_scale, s_in, w_in)
    else:
        g = _jac_cols(model, est.p, est.mirrored, fixed_scale, s_in).reshape(k, -1)  # (k, 2n)
        if comp_w is None:
            jtj = g @ g.T
        else:
            jtj = (g * comp_w.T.reshape(1, -1)) @ g.T
    cov = (est.cov_unscaled if jtj is None else _safe_inv_psd(jtj)) * s2
    if loss != "linear":
        cov, s2 = _robust_cov(model, est, fixed_scale, s_in, r_in, w_in, loss, f_scale, dof)

    # parameters and 1σ
    native = dict(zip(_NATIVE[model], est.p.tolist(), strict=True))
    base = _derived(m)
    jd = np.zeros((len(_DERIVED), k))
    sig_native = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    for j in range(k):
        step = max(1e-7 * abs(est.p[j]), 1e-4 * sig_native[j] if np.isfinite(sig_native[j]) else 0)
        step = step if step > 0 else 1e-9
        dp = np.zeros(k)
        dp[j] = step
        d = _derived(_matrix(model, est.p + dp, est.mirrored, fixed_scale)) - _derived(
            _matrix(model, est.p - dp, est.mirrored, fixed_scale)
        )
        d[2] = (d[2] + 180.0) % 360.0 - 180.0
        jd[:, j] = d / (2 * step)
    dcov = jd @ cov @ jd.T
    dsig = np.sqrt(np.clip(np.diag(dcov), 0.0, None))
    if not np.all(np.isfinite(cov)):
        dsig = np.full(len(_DERIVED), math.nan)
    params = {name: float(v) for name, v in zip(_DERIVED, base, strict=True)}
    sigma = {name: float(v) for name, v in zip(_DERIVED, dsig, strict=True)}
    for name, v, sv in zip(_NATIVE[model], est.p, sig_native, strict=True):
        if name == "theta":
            continue
        params.setdefault(name, float(v))
        sigma.setdefault(name, float(sv) if np.all(np.isfinite(cov)) else math.nan)
    del native
    if model in ("rigid", "rigid_scale"):
        for name in ("scale", "scale_x", "scale_y"):
            sigma[name] = 0.0

    warnings: list[str] = []
    if dof <= 0:
        warnings.append(
            f"{n_in} pairs leave no degrees of freedom for a {model} fit: the residuals "
            "are zero by construction and the uncertainty is unknown (σ = NaN)"
        )
    if est.other_cost is not None and dof > 0 and np.isfinite(s2) and s2 > 0:
        margin = (est.other_cost - est.cost) / s2
        # with few degrees of freedom s² itself is uncertain (and the wrong handedness
        # can overfit): ask for the F(1, dof) quantile as well
        from scipy.special import fdtri  # the F quantile; scipy.stats costs 0.6 s to import

        if margin < max(_MIRROR_MARGIN, float(fdtri(1, dof, 0.999))):
            warnings.append(
                f"the handedness (mirrored={est.mirrored}) is only weakly determined: "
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
        model=model,
        mirrored=bool(transform.mirrored),
        params=params,
        sigma=sigma,
        cov=cov,
        param_names=list(_NATIVE[model]),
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
        _p=est.p,
        _fixed_scale=fixed_scale,
        _src=src,
        _dst=dst,
        _w=w,
        _closed=est.closed,
        _f_scale=f_scale,
    )


def _mad_scale(
    model: str, est: _Estimate, src: FloatArray, dst: FloatArray, fixed_scale: float | None
) -> float:
    """3 × the MAD-based σ of the residual components (a robust loss's f_scale)."""
    r = dst - _apply(_matrix(model, est.p, est.mirrored, fixed_scale), src)
    mad = float(np.median(np.abs(r - np.median(r, axis=0))))
    return max(3.0 * 1.4826 * mad, 1e-12 * (1.0 + float(np.abs(dst).max())))


# =============================================================================== public API
def fit(
    source_pts: ArrayLike,
    target_pts: ArrayLike,
    model: str = "similarity",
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
    model : str
        One of :data:`MODELS`.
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
    src, dst, w = _validate(source_pts, target_pts, model, mirror, scale, weights, loss)
    n = src.shape[0]
    fixed_scale = float(scale) if scale is not None else None
    if f_scale is not None and not (np.isfinite(f_scale) and f_scale > 0):
        raise InvalidInputError(f"f_scale must be a positive number, got {f_scale!r}")
    if ransac is not None:
        if not (np.isfinite(ransac) and ransac > 0):
            raise InvalidInputError(f"ransac threshold must be positive, got {ransac!r}")
        need = MIN_PAIRS[model] + (1 if mirror == "auto" and model in _CLOSED else 0)
        if n < need:
            raise InsufficientDataError(
                f"RANSAC with model {model!r} needs at least {need} pairs, got {n}"
            )
    mo: _Moments | None = None
    if ransac is None:
        inliers = np.ones(n, dtype=bool)
        mo = _moments(src, dst, w)
        _check_geometry(model, mo, mirror)
    else:
        inliers = _msac(model, src, dst, float(ransac), mirror, fixed_scale, seed)
    if loss != "linear" and f_scale is None:
        if ransac is not None:
            f_scale = float(ransac)
        else:
            # robust scale of the residuals: from the plain fit, then once more from a
            # robust fit (the plain fit is pulled by the outliers, inflating the scale)
            pre = _estimate(model, src, dst, w, mirror, fixed_scale, "linear", 1.0, mo)
            f_scale = _mad_scale(model, pre, src, dst, fixed_scale)
            pre = _estimate(model, src, dst, w, mirror, fixed_scale, loss, f_scale, mo)
            f_scale = _mad_scale(model, pre, src, dst, fixed_scale)
    fs = float(f_scale) if f_scale is not None else 1.0

    # with RANSAC, a minimal sample fits itself exactly: ask for one pair of support more
    need_in = MIN_PAIRS[model] + (0 if ransac is None else 1)
    for _ in range(10):
        n_in = int(inliers.sum())
        if n_in < need_in:
            raise InsufficientDataError(
                f"RANSAC kept {n_in} of {n} pairs within {ransac} {unit}; model "
                f"{model!r} needs at least {need_in} (its minimum {MIN_PAIRS[model]} plus "
                "one that confirms it)"
            )
        sel = slice(None) if inliers.all() else np.flatnonzero(inliers)
        s_in, d_in = src[sel], dst[sel]
        w_in = None if w is None else w[sel]
        if ransac is not None:
            mo = _moments(s_in, d_in, w_in)
            _check_geometry(model, mo, mirror)
        est = _estimate(model, s_in, d_in, w_in, mirror, fixed_scale, loss, fs, mo)
        if ransac is None:
            break
        m = _matrix(model, est.p, est.mirrored, fixed_scale)
        r = np.hypot(*(dst - _apply(m, src)).T)
        new = r < ransac
        if np.array_equal(new, inliers) or new.sum() < need_in:
            break
        inliers = new
    result = _build_result(
        model, est, src, dst, w, inliers, fixed_scale, loss, fs, source, target
    )
    if ransac is not None:
        _warn_beyond_threshold(result, float(ransac))
        _warn_second_consensus(result, src, dst, float(ransac), mirror, fixed_scale, seed,
                               unit)
    return result


_SECOND_SET = "form a second consistent set"


def _warn_second_consensus(
    result: FitResult,
    src: FloatArray,
    dst: FloatArray,
    threshold: float,
    mirror: MirrorOption,
    fixed_scale: float | None,
    seed: int | None,
    unit: str = "target units",
) -> None:
    """Warn when the rejected pairs agree among themselves (lost steps, a moved mark).

    RANSAC keeps the larger consistent set; if the rejected pairs hold another one of
    at least half its size, the data cannot say which is right.
    """
    model = result.model
    rej = result.rejected
    need = MIN_PAIRS[model] + 1
    n_in = int(result.inliers.sum())
    if rej.size < max(need, n_in // 2):
        return
    mask = _msac(model, src[rej], dst[rej], threshold, mirror, fixed_scale, seed)
    k = int(mask.sum())
    if k < need or 2 * k < n_in:
        return
    second = rej[mask]
    offset = np.median(result.residuals[second], axis=0)
    result.warnings.append(
        f"the rejected pairs {second[:10].tolist()}{' ...' if k > 10 else ''} {_SECOND_SET} "
        f"({k} pairs vs {n_in} inliers, offset by {float(np.hypot(*offset)):.3g} {unit} "
        "from the fit): lost steps or a moved mark? RANSAC kept the other set; "
        "check which one is right"
    )


def _warn_beyond_threshold(result: FitResult, threshold: float) -> None:
    """Warn when pairs kept as inliers lie farther than the RANSAC threshold."""
    far = np.flatnonzero(result.inliers & (result.residual_norms >= threshold))
    if far.size:
        result.warnings.append(
            f"{far.size} pair(s) kept as inliers lie farther than the RANSAC threshold "
            f"{threshold:g} from the final {result.model} fit (indices {far[:10].tolist()}): "
            "the inlier set is not consistent with this model"
        )


# =============================================================================== comparison
_REASONS = {
    "rigid": "rigid: the scale is 1 within the noise",
    "rigid_scale": "rigid_scale: the known scale fits within the noise",
    "similarity": "similarity: no significant aspect ratio, shear or tilt",
    "anisotropic": "anisotropic: the pixel aspect ratio λy/λx = {aspect:.6f} differs from 1",
    "affine": "affine: shear (non-perpendicular axes) is significant",
    "projective": "projective: tilt is significant",
}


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
        The model with the lowest (small-sample corrected) BIC.
    reason : str
        Why, in words (e.g. "projective: tilt is significant ...").
    skipped : dict
        Model name -> why it could not be fitted (too few pairs, degenerate).
    """

    results: dict[str, FitResult]
    rows: list[dict[str, Any]]
    recommended: str
    reason: str
    skipped: dict[str, str] = field(default_factory=dict)

    def table(self, *, unit: str | None = None) -> str:
        """The rows as a fixed-width text table (``unit``: of rms and max, in the header)."""
        rms, mx = ("rms", "max") if unit is None else (f"rms {unit}", f"max {unit}")
        out = [f"{'model':<12} {'k':>2} {rms:>10} {mx:>10} {'AIC':>10} {'BIC':>10}"]
        for r in self.rows:
            mark = "  <- recommended" if r["model"] == self.recommended else ""
            out.append(
                f"{r['model']:<12} {r['k']:>2} {r['rms']:>10.4g} {r['max']:>10.4g} "
                f"{r['aic']:>10.2f} {r['bic']:>10.2f}{mark}"
            )
        return "\n".join(out)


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
    (infinite when ``n ≤ K + 1``; negligible for many pairs); the model with the
    lowest BIC is recommended. With ``ransac=`` one inlier set serves every model:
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
        models = ["rigid", "similarity", "anisotropic", "affine", "projective"]
        if not same_units:
            models.remove("rigid")
        if scale is not None:
            models.insert(1, "rigid_scale")
        models = [m for m in models if src.shape[0] >= MIN_PAIRS[m] + 1] or ["similarity"]
    for m in models:
        if m not in MODELS:
            raise InvalidInputError(f"unknown model {m!r}; expected one of {', '.join(MODELS)}")
    ransac = fit_kwargs.pop("ransac", None)
    order = {m: i for i, m in enumerate(MODELS)}
    models = sorted(dict.fromkeys(models), key=order.__getitem__)
    weights = fit_kwargs.pop("weights", None)
    keep = np.ones(src.shape[0], dtype=bool)
    if ransac is not None:
        # one inlier set for all: the largest consensus any model finds, the simplest
        # model's on a tie (a homography's 4-point samples can gather a set that mixes
        # good pairs with shifted ones as large as the true one; a simpler model cannot)
        errors = []
        best_n = -1
        consensus_warnings: list[str] = []
        for gm in models:
            try:
                cand = fit(
                    src,
                    dst,
                    gm,
                    ransac=ransac,
                    weights=weights,
                    **({"scale": scale} if gm == "rigid_scale" else {}),
                    **fit_kwargs,
                )
            except (InsufficientDataError, DegenerateGeometryError) as exc:
                errors.append(exc)
                continue
            if int(cand.inliers.sum()) > best_n:
                best_n = int(cand.inliers.sum())
                keep = cand.inliers
                consensus_warnings = [w for w in cand.warnings if _SECOND_SET in w]
        if best_n < 0:
            raise errors[0]
    results: dict[str, FitResult] = {}
    rows: list[dict[str, Any]] = []
    skipped: dict[str, str] = {}
    kept = np.flatnonzero(keep)
    w_keep = None if weights is None else np.asarray(weights, dtype=float)[kept]
    extent = float(np.ptp(dst[kept], axis=0).max()) if kept.size else 1.0
    for m in models:
        kw = dict(fit_kwargs)
        if m == "rigid_scale":
            kw["scale"] = scale
        try:
            r_kept = fit(src[kept], dst[kept], m, weights=w_keep, **kw)
        except (InsufficientDataError, DegenerateGeometryError) as exc:
            skipped[m] = str(exc)
            continue
        res = _expand(r_kept, src, dst, keep) if ransac is not None else r_kept
        if ransac is not None:
            _warn_beyond_threshold(res, float(ransac))
            res.warnings.extend(consensus_warnings)
        results[m] = res
        nobs = 2 * kept.size
        k = len(_NATIVE[m])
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
            }
        )
    if not rows:
        raise DegenerateGeometryError(
            "no model could be fitted: " + "; ".join(f"{m}: {e}" for m, e in skipped.items())
        )
    finite = [r for r in rows if math.isfinite(r["bic"])]
    best = min(finite, key=lambda r: r["bic"]) if finite else min(rows, key=lambda r: r["_bic_raw"])
    for r in rows:
        del r["_bic_raw"]
    rec = best["model"]
    res = results[rec]
    reason = _REASONS[rec].format(aspect=res.params["scale_y"] / res.params["scale_x"])
    simpler = [r for r in rows if order[r["model"]] < order[rec] and r["model"] != "rigid_scale"]
    if simpler and rec in ("anisotropic", "affine", "projective"):
        nxt = simpler[-1]
        reason += f" (BIC {nxt['bic'] - best['bic']:.1f} lower than {nxt['model']})"
    richer = [r for r in rows if order[r["model"]] > order[rec]]
    if richer:
        reason += f"; {richer[0]['model']} does not improve the fit enough for its extra parameters"
    return ModelComparison(results, rows, rec, reason, skipped)


def _expand(r: FitResult, src: FloatArray, dst: FloatArray, keep: NDArray[np.bool_]) -> FitResult:
    """Re-express a fit of the kept pairs over all pairs (the others as rejected)."""
    residuals = dst - _apply(r.transform.matrix, src)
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


# =============================================================================== CSV input
def read_pairs_csv(path: str | Path, *, return_lines: bool = False) -> Any:
    """Read point pairs from a CSV file with a header naming columns u, v, x, y.

    Other columns (e.g. an id) are ignored; blank lines and lines starting with
    ``#`` are skipped.

    Parameters
    ----------
    path : str or Path
    return_lines : bool
        Also return the 1-based file line number of each pair.

    Returns
    -------
    uv : ndarray, shape (N, 2)
        Source (pixel) coordinates.
    xy : ndarray, shape (N, 2)
        Target (stage, mm) coordinates.
    lines : ndarray of int, shape (N,)
        Only with ``return_lines``.

    Raises
    ------
    InvalidInputError
        Unreadable file, missing columns, or a field that is not a finite number
        (the message names the file, line and column).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{path}: cannot read the pairs file: {exc}") from None
    rows = [
        (lineno, row)
        for lineno, row in enumerate(csv.reader(text.splitlines()), start=1)
        if row and any(f.strip() for f in row) and not row[0].lstrip().startswith("#")
    ]
    if not rows:
        raise InvalidInputError(f"{path}: empty file; expected a header line 'u,v,x,y'")
    hline, header = rows[0]
    names = [h.strip().lower() for h in header]
    cols = {}
    for key in ("u", "v", "x", "y"):
        if key not in names:
            raise InvalidInputError(
                f"{path}: line {hline}: header lacks column {key!r} "
                f"(got {', '.join(repr(n) for n in names)}; expected u,v,x,y)"
            )
        cols[key] = names.index(key)
    data = np.empty((len(rows) - 1, 4))
    for i, (lineno, row) in enumerate(rows[1:]):
        if len(row) != len(names):
            raise InvalidInputError(
                f"{path}: line {lineno}: expected {len(names)} fields like the header, "
                f"got {len(row)}"
            )
        for j, key in enumerate(("u", "v", "x", "y")):
            c = cols[key]
            field_ = row[c].strip()
            try:
                val = float(field_)
            except ValueError:
                val = math.nan
            if not math.isfinite(val):
                raise InvalidInputError(
                    f"{path}: line {lineno}, column {c + 1} ({key!r}): expected a finite "
                    f"number, got {field_!r}"
                )
            data[i, j] = val
    if data.shape[0] == 0:
        raise InvalidInputError(f"{path}: no data rows after the header")
    uv, xy = data[:, :2].copy(), data[:, 2:].copy()
    if return_lines:
        return uv, xy, np.array([ln for ln, _ in rows[1:]], dtype=int)
    return uv, xy
