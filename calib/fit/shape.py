"""The shape term: refine a lens fit with the four corners of the mark in every frame.

A lens fit of the mark centres alone is limited by the stage: its repeatability
(1 µm ≈ 0.1 px) is the noise of every pair, and four lens coefficients from the
same centres cost a factor ~√(k/4) in map error against a fit that knows the lens
(Cramér–Rao), more at the extrapolated image corners. The corners of the mark carry
information the stage error does not touch: the mark is a rigid flat square fixed to
the stage, so its corners in target coordinates are

    corner_ik = target_i + e_i + M c_k

with ``c_k`` the unit square in the detector's corner order (top-left, top-right,
bottom-right, bottom-left of the printed mark), ``M`` one unknown 2×2 matrix per
*group* of frames in which the mark has the same orientation in the target frame
(mark size, rotation, mirror, print anisotropy) and ``e_i`` the stage's error at
point i (a nuisance). The residuals of point i split into

* the centre term ``T(centre_i) - target_i`` (weight ``1/σ_stage``, the fit's usual
  residual: the stage error is in it), and
* the centred corner term ``T(q_ik) - mean_k T(q_ik) - M c_k`` (weight
  ``1/σ_corner``), which ``e_i`` cancels from exactly: only the detector's corner
  noise (≈ 0.015 px per axis on rendered marks) is left, so the lens bends the
  square measurably at every point.

:func:`refine_with_shape` fits both jointly (the model's parameters and the 4
entries of each group's ``M``), estimates ``σ_stage`` and ``σ_corner`` from the two
residual groups (their degrees of freedom from the hat matrix, a few reweighting
rounds) and returns a new :class:`FitResult` of the same model whose parameters and
covariance are the joint ones (the covariance block of the model's parameters, M
marginalised). Assumptions: a flat, rigid mark whose corners the detector measures
without bias, and one orientation per group.

The principal point, which the lens models fix (at the image centre) because the
centres alone cannot separate it from the decentring terms, is fitted too when the
corners determine it (1σ ≤ :data:`PP_MAX_SIGMA_PX`, a shift ≤ :data:`PP_MAX_SHIFT`
of the half diagonal; on the benchmark's recordings 1σ ≈ 2 px): the returned model
then has it as its ``principal_point``, and the covariance carries its uncertainty
(folded into the parameters it is, to first order, a combination of). Otherwise it
stays fixed, and ``shape["principal_point_note"]`` says why.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import CalibError, InvalidInputError
from calib.fit.model import Solution, apply_matrix
from calib.fit.result import FitResult, build_result
from calib.lens import Lens, LensError

FloatArray = NDArray[np.float64]

__all__ = ["refine_with_shape", "TEMPLATE", "MIN_CORNER_POINTS", "CORNER_SIGMA_WARN_PX",
           "CORNER_OUTLIER_SIGMA", "PP_MAX_SIGMA_PX", "PP_MAX_SHIFT"]

#: The mark's corners in its own unit frame, in the detector's order (top-left,
#: top-right, bottom-right, bottom-left); centred, so ``TEMPLATEᵀ TEMPLATE = I``.
TEMPLATE = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
#: Fewest inlier points with corners for the shape term (fewer: returned unchanged).
MIN_CORNER_POINTS = 6
#: Corner scatter (px, per axis) above which a warning says the template does not fit
#: (the detector's own is ≈ 0.015 px on rendered marks).
CORNER_SIGMA_WARN_PX = 0.1
#: A point whose corner residuals' RMS exceeds this many σ_corner contributes its
#: centre only (a misdetected or partly occluded mark).
CORNER_OUTLIER_SIGMA = 5.0
#: The principal point is fitted with the corners when its 1σ is at most this (px)...
PP_MAX_SIGMA_PX = 5.0
#: ...and it moves by at most this fraction of the half diagonal; else it stays fixed.
PP_MAX_SHIFT = 0.1
_ROUNDS = 3


def _check_inputs(
    result: FitResult, corners: ArrayLike, groups: ArrayLike | None
) -> tuple[FloatArray, NDArray[np.bool_], NDArray[np.intp]]:
    """(corners (N, 4, 2), has-corners mask (N,), group labels (N,)) or InvalidInputError."""
    n = result.n_points
    try:
        q = np.asarray(corners, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"corners must be numbers, shape ({n}, 4, 2): {exc}") from None
    if q.shape != (n, 4, 2):
        raise InvalidInputError(
            f"corners must have shape ({n}, 4, 2) (the 4 raw-pixel corners of each of the "
            f"fit's {n} points, in the detector's order), got {q.shape}"
        )
    fin = np.isfinite(q).reshape(n, 8)
    has = fin.all(axis=1)
    missing = np.isnan(q).reshape(n, 8).all(axis=1)
    bad = np.flatnonzero(~has & ~missing)
    if bad.size:
        raise InvalidInputError(
            f"corners of point(s) {bad[:10].tolist()} are partly non-finite: give all 4 "
            "corners of a point as finite numbers, or a row of NaN for no corners"
        )
    if groups is None:
        g = np.zeros(n, dtype=np.intp)
    else:
        ga = np.asarray(groups)
        if ga.shape != (n,) or not (np.issubdtype(ga.dtype, np.integer)
                                    or np.issubdtype(ga.dtype, np.bool_)):
            raise InvalidInputError(
                f"groups must be integers, shape ({n},) (one label per point: points whose "
                f"mark has the same orientation share one), got {ga.dtype} {ga.shape}"
            )
        g = ga.astype(np.intp)
    return q, has, g


def _unchanged(result: FitResult, why: str) -> FitResult:
    """A copy of ``result`` with a warning that the shape term was not applied."""
    return dataclasses.replace(result, warnings=[*result.warnings,
                                                 f"shape term not applied: {why}"])


class _Problem:
    """The joint least-squares problem (whitened residuals and their Jacobian).

    Unknowns ``x = [p (k), M of each group (4G), principal point (2, if free)]``. The
    centres and the corners are mapped in one pass (one undistortion per evaluation,
    reused by the Jacobian at the same ``x``).
    """

    def __init__(self, model: Any, src: FloatArray, dst: FloatArray, sw: FloatArray,
                 q: FloatArray, g: NDArray[np.intp], n_groups: int, free_pp: bool) -> None:
        self.model, self.dst, self.sw = model, dst, sw
        self.g, self.ng, self.free_pp = g, n_groups, free_pp
        self.k = model.k
        self.n, self.nc = src.shape[0], q.shape[0]
        self.nx = self.k + 4 * n_groups + (2 if free_pp else 0)
        self.pts = np.concatenate([src, q.reshape(-1, 2)])
        self.params = model.coeffs + (("cx", "cy") if free_pp else ())
        nominal = model.nominal
        self.f, self.pp0 = nominal.fx, (nominal.cx, nominal.cy)
        self.use = np.ones(self.nc, dtype=bool)  # corners not dropped as outliers
        self.inv_s = 1.0  # 1 / σ_stage
        self.inv_c = 1.0  # 1 / σ_corner (target units)
        # ∂(M c_k)_a / ∂M_{g, a', b} = δ(a, a') c_kb: (nc, 4, 2, 4G), constant
        jm = np.zeros((self.nc, 4, 2, 4 * n_groups))
        for a in range(2):
            for b in range(2):
                jm[np.arange(self.nc), :, a, 4 * g + 2 * a + b] = TEMPLATE[:, b]
        self.jm = jm
        self._key: bytes | None = None
        self._ideal = np.zeros(0)

    def split(self, x: FloatArray) -> tuple[FloatArray, FloatArray, tuple[float, float]]:
        """(model parameters, M (G, 2, 2), principal point)."""
        k, km = self.k, self.k + 4 * self.ng
        pp = (float(x[km]), float(x[km + 1])) if self.free_pp else self.pp0
        return x[:k], x[k:km].reshape(self.ng, 2, 2), pp

    def lens(self, x: FloatArray) -> Lens:
        p, _, (cx, cy) = self.split(x)
        return Lens(fx=self.f, fy=self.f, cx=cx, cy=cy,
                    **dict(zip(self.model.coeffs, map(float, p[self.model.kb:]), strict=True)))

    def ideal(self, x: FloatArray) -> FloatArray:
        key = x.tobytes()
        if key != self._key:
            self._ideal = self.lens(x).undistort(self.pts)
            self._key = key
        return self._ideal

    def mapped(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Centres (n, 2) and corners (nc, 4, 2) mapped to the target."""
        out = apply_matrix(self.model.plane_matrix(x[:self.k]), self.ideal(x))
        return out[:self.n], out[self.n:].reshape(self.nc, 4, 2)

    def parts(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Unwhitened residuals: centres (n, 2) and centred corners (nc, 4, 2)."""
        _, m, _ = self.split(x)
        xc, xq = self.mapped(x)
        rc = (xc - self.dst) * self.sw[:, None]
        rk = xq - xq.mean(axis=1, keepdims=True) - np.einsum("kb,iab->ika", TEMPLATE, m[self.g])
        return rc, rk * self.use[:, None, None]

    def residuals(self, x: FloatArray) -> FloatArray:
        rc, rk = self.parts(x)
        return np.concatenate([(rc * self.inv_s).ravel(), (rk * self.inv_c).ravel()])

    def model_jacobian(self, x: FloatArray) -> FloatArray:
        """∂(mapped point)/∂(p, principal point) at every point, (n + 4nc, 2, k [+2])."""
        ideal, _, d_ideal = self.lens(x).undistort_jacobian(self.pts, self.params,
                                                             ideal=self.ideal(x))
        jb, jx = self.model._plane_jac(x[:self.k], ideal)
        return np.concatenate([jb, np.einsum("nij,njk->nik", jx, d_ideal)], axis=2)

    def jacobian(self, x: FloatArray) -> FloatArray:
        jall = self.model_jacobian(x)
        kk = jall.shape[2]
        jc = jall[:self.n] * (self.sw * self.inv_s)[:, None, None]
        jq = jall[self.n:].reshape(self.nc, 4, 2, kk)
        jq = jq - jq.mean(axis=1, keepdims=True)
        k = self.k
        # columns in the order of x: p, M, principal point
        jk = np.concatenate([jq[..., :k], -self.jm, jq[..., k:]], axis=3)
        jk = jk * (self.use * self.inv_c)[:, None, None, None]
        top = np.concatenate([jc[..., :k], np.zeros((self.n, 2, 4 * self.ng)), jc[..., k:]],
                             axis=2)
        return np.concatenate([top.reshape(-1, self.nx), jk.reshape(-1, self.nx)], axis=0)

    def solve(self, x0: FloatArray) -> tuple[FloatArray, int]:
        from scipy.optimize import least_squares

        bad = 1e3 * (1.0 + float(np.abs(self.dst).max())) * max(self.inv_s, self.inv_c)
        m = 2 * self.n + 8 * self.nc

        def res(x: FloatArray) -> FloatArray:
            try:
                return self.residuals(x)
            except (LensError, InvalidInputError):  # a trial step where the lens folds
                return np.full(m, bad)

        def jac(x: FloatArray) -> FloatArray:
            try:
                return self.jacobian(x)
            except (LensError, InvalidInputError):
                return np.zeros((m, x.size))

        out = least_squares(res, x0, jac=jac, method="lm", x_scale="jac")
        return out.x, int(out.nfev)


def _start_m(prob: _Problem, x: FloatArray) -> FloatArray:
    """Each group's M by linear least squares from the corners mapped with ``x``."""
    _, xq = prob.mapped(x)
    xc = xq - xq.mean(axis=1, keepdims=True)
    # Xc_i ≈ TEMPLATE Mᵀ and TEMPLATEᵀ TEMPLATE = I: Mᵀ = TEMPLATEᵀ mean_i Xc_i
    per = np.einsum("kb,ika->iab", TEMPLATE, xc)  # (nc, 2, 2) = (TEMPLATEᵀ Xc_i)ᵀ
    m = np.zeros((prob.ng, 2, 2))
    np.add.at(m, prob.g, per)
    cnt = np.bincount(prob.g, minlength=prob.ng).astype(float)
    return m / cnt[:, None, None]


def _leverage_split(j: FloatArray, n_centre_rows: int) -> tuple[float, float, FloatArray]:
    """(hat-matrix trace on the centre rows, on the corner rows, (JᵀJ)⁻¹)."""
    from calib.fit.lsq import safe_inv_psd

    jtj = j.T @ j
    # a group whose corners were all dropped has zero columns (its M is not used)
    idle = np.flatnonzero(np.diag(jtj) == 0.0)
    jtj[idle, idle] = 1.0
    inv = safe_inv_psd(jtj)
    inv[idle, idle] = 0.0
    h = np.einsum("ij,jk,ik->i", j, inv, j)
    return float(h[:n_centre_rows].sum()), float(h[n_centre_rows:].sum()), inv


def _fit_rounds(prob: _Problem, x: FloatArray, s_stage: float, s_corner: float,
                tiny: float) -> tuple[FloatArray, float, float, FloatArray, int, int]:
    """Solve, re-estimate σ_stage and σ_corner, drop outlying corners; a few rounds.

    Returns (x, σ_stage, σ_corner, (JᵀJ)⁻¹ at the final σ, rounds, function evaluations).
    """
    n_c = 2 * prob.n
    nfev = rounds = 0
    for rounds in range(1, _ROUNDS + 2):
        prob.inv_s, prob.inv_c = 1.0 / s_stage, 1.0 / s_corner
        x, nf = prob.solve(x)
        nfev += nf
        rc, rk = prob.parts(x)
        h_c, h_k, _ = _leverage_split(prob.jacobian(x), n_c)
        dof_c = max(n_c - h_c, 1.0)
        dof_k = max(6 * int(prob.use.sum()) - h_k, 1.0)
        if not (math.isfinite(dof_c) and math.isfinite(dof_k)):
            raise ValueError("the joint normal matrix is singular")
        new_s = max(math.sqrt(float(np.sum(rc**2)) / dof_c), tiny)
        new_c = max(math.sqrt(float(np.sum(rk**2)) / dof_k), tiny)
        # corners of a point far off the template: that point gives its centre only
        per = np.sqrt(np.mean(rk**2, axis=(1, 2)) * 8.0 / 6.0)
        out = prob.use & (per > CORNER_OUTLIER_SIGMA * new_c)
        converged = (abs(new_s / s_stage - 1.0) < 0.02 and abs(new_c / s_corner - 1.0) < 0.02
                     and not out.any())
        s_stage, s_corner = new_s, new_c
        if out.any() and prob.use.sum() - out.sum() >= MIN_CORNER_POINTS:
            prob.use &= ~out
        elif converged or rounds > _ROUNDS:
            break
    prob.inv_s, prob.inv_c = 1.0 / s_stage, 1.0 / s_corner
    _, _, inv = _leverage_split(prob.jacobian(x), n_c)
    return x, s_stage, s_corner, inv, rounds, nfev


def _pp_covariance(prob: _Problem, x: FloatArray, inv: FloatArray) -> FloatArray:
    """The model parameters' covariance with the principal point's uncertainty folded in.

    The result maps with the principal point fixed at its fitted value, so its
    covariance must carry what the principal point's error does to the map. To first
    order a principal-point shift is a combination ``L`` of the model's own
    parameters (decentring terms and a translation); ``L`` is the least-squares fit of
    the principal point's Jacobian columns by the parameters' over the image, and the
    covariance is that of ``p + L·pp``: ``[I L] Σ [I L]ᵀ``.
    """
    k, km = prob.k, prob.k + 4 * prob.ng
    w, h = prob.model.size
    u, v = np.meshgrid(np.linspace(0, w - 1, 9), np.linspace(0, h - 1, 9))
    grid = np.column_stack([u.ravel(), v.ravel()])
    sub = _Problem(prob.model, grid, np.zeros_like(grid), np.ones(len(grid)),
                   np.zeros((0, 4, 2)), np.zeros(0, dtype=np.intp), prob.ng, True)
    jg = sub.model_jacobian(x).reshape(-1, k + 2)
    lmat, *_ = np.linalg.lstsq(jg[:, :k], jg[:, k:], rcond=None)  # (k, 2)
    a = np.zeros((k, inv.shape[0]))
    a[:, :k] = np.eye(k)
    a[:, km:] = lmat
    return a @ inv @ a.T


def refine_with_shape(result: FitResult, corners: ArrayLike, *,
                      groups: ArrayLike | None = None,
                      orders: Sequence[str] | None = None) -> FitResult:
    """Refine a lens fit jointly with the mark's four corners in every frame.

    Parameters
    ----------
    result : FitResult
        A fit of model ``lens`` or ``lens_similarity`` (:func:`calib.fit.fit`,
        :func:`calib.fit.compare_models`): its centres ``result._src`` (raw px),
        targets and ``inliers`` are used. Any other model is returned unchanged (a
        plane model has no lens for the corners to refine).
    corners : array_like, shape (N, 4, 2)
        The raw-pixel corners of each point's mark, in the detector's order
        (top-left, top-right, bottom-right, bottom-left of the printed mark), the
        same point order as the fit; a row of NaN: no corners for that point (it
        then contributes its centre only).
    groups : array_like of int, shape (N,), optional
        Points whose mark has the same orientation in the target frame share one
        label (one mark matrix M per label); default: one group.
    orders : sequence of str, optional
        Lens orders (keys of :data:`calib.fit.models.lens.ORDERS`) to refine in, simplest
        first, on the result's base: the one the joint fit's BIC picks (centre and
        centred-corner residuals each with its own variance, on the same corners; the
        simplest within ``POSITIVE_EVIDENCE`` of the lowest) is returned. An order is
        fitted only while the one below it was chosen, so the order above the chosen
        one is always fitted: those within
        :data:`calib.fit.extrapolate.RIVAL_EVIDENCE` become the result's ``rivals``
        (its σ beyond the marks' reach), and ``shape["orders"]`` (model, order, k, bic,
        delta_bic) and ``shape["order"]`` record the choice. None: the result's own order.

    Returns
    -------
    FitResult
        A new result of the same model (same inliers, frame names, loss; the
        principal point fitted when the corners determine it), with the joint
        parameters and the covariance of the model's parameters from the joint fit
        (M marginalised), so ``predict``, ``predict_sigma``, ``lens_parts`` and
        ``to_dict`` use them; residuals, ``rms`` and ``sigma0`` are those of the
        centres. ``result.shape`` records the shape term (see below); a warning is
        added when the corner scatter is far above a detector's
        (:data:`CORNER_SIGMA_WARN_PX`: mixed orientations in one group, a mark that
        is not flat or not square to the template), or when points' corners were
        dropped as outliers. Returned unchanged, with a warning, with fewer than
        :data:`MIN_CORNER_POINTS` inlier points with corners, for a robust loss, or
        when the joint solution's lens runs away.

        ``shape`` keys: ``n_points`` (centres used), ``n_corner_points`` (points whose
        corners were used), ``corner_outliers`` (indices of points whose corners were
        dropped), ``n_groups``, ``stage_sigma`` (σ of the centre residuals per axis,
        target units, unit weight), ``corner_sigma`` (target units) and
        ``corner_sigma_px`` (over the fit's scale), ``mark_matrix`` (each group's M,
        target units per mark side), ``mark_size`` (``√|det M|`` per group),
        ``iterations`` (reweighting rounds), ``nfev``, ``principal_point`` (px, the
        returned model's), ``principal_point_fitted``, ``principal_point_sigma`` (px,
        or None when fixed), ``principal_point_note`` (why it stayed fixed, or None),
        ``coefficient_sigma`` (each fitted coefficient: its own, marginal 1σ).
        With the principal point fitted, ``p1`` and ``p2`` are the decentring about
        it (they absorbed its shift before). ``sigma`` of the coefficients is then
        the marginal one (p1, p2 trade against the principal point: z against the
        truth RMS 1.06 over 60 seeds), while ``cov`` is that of the map-equivalent
        parameters at the fitted point — what ``predict_sigma`` needs — in which
        p1, p2 would look ~13x better known than they are.

    Raises
    ------
    InvalidInputError
        ``corners`` not of shape (N, 4, 2), a row partly non-finite, ``groups`` not
        N integers.
    """
    from calib.fit.models.lens import LensModel

    model = result._model
    if not isinstance(model, LensModel):
        return result
    q_all, has, g_all = _check_inputs(result, corners, groups)
    if orders is None:
        return _refine(result, q_all, has, g_all)[0]
    return _refine_orders(result, q_all, has, g_all, tuple(orders))


def _refine_orders(result: FitResult, q_all: FloatArray, has: NDArray[np.bool_],
                   g_all: NDArray[np.intp], orders: tuple[str, ...]) -> FitResult:
    """The shape term in every lens order of ``orders``; the one the joint BIC picks."""
    from calib.fit.compare import POSITIVE_EVIDENCE
    from calib.fit.extrapolate import RIVAL_EVIDENCE
    from calib.fit.models.lens import ORDERS, in_order

    bad = [o for o in orders if o not in ORDERS]
    if bad:
        raise InvalidInputError(f"unknown lens order(s) {bad}; expected some of {list(ORDERS)}")
    model = result._model
    todo = [o for o in ORDERS if o in orders]  # simplest first
    fits: dict[str, tuple[FitResult, _Problem, FloatArray]] = {}
    bic: dict[str, float] = {}
    chosen = None
    for i, o in enumerate(todo):
        new, prob, x = _refine(result if o == model.order else in_order(result, o),
                               q_all, has, g_all)
        if prob is None or x is None:
            continue
        fits[o] = (new, prob, x)
        union = np.logical_or.reduce([pr.use for _, pr, _ in fits.values()])
        bic = {k: _joint_bic(pr, xx, union) for k, (_, pr, xx) in fits.items()}
        low = min(bic.values())
        chosen = next(k for k in fits if bic[k] - low < POSITIVE_EVIDENCE)
        # the order above the chosen one is fitted too (its rival beyond the marks);
        # a richer order is fitted only when the last one was chosen over the others
        if i >= 1 and chosen != o:
            break
    if chosen is None:
        return _refine(result, q_all, has, g_all)[0]
    best = fits[chosen][0]
    if len(fits) < 2:
        return best
    best.shape["orders"] = [
        {"model": f.model, "order": o, "k": int(prob.nx), "bic": bic[o],
         "delta_bic": bic[o] - bic[chosen]} for o, (f, prob, _) in fits.items()]
    best.shape["order"] = chosen
    best.rivals = tuple((f, bic[o] - bic[chosen]) for o, (f, _, _) in fits.items()
                        if o != chosen and bic[o] - bic[chosen] <= RIVAL_EVIDENCE)
    return best


def _joint_bic(prob: _Problem, x: FloatArray, use: NDArray[np.bool_]) -> float:
    """BIC of a joint fit on the corners of ``use``: the centre and the centred corner
    residuals, each Gaussian with its own unknown variance (6 independent components a
    point's corners: 8 less the mean)."""
    saved, prob.use = prob.use, use
    try:
        rc, rk = prob.parts(x)
    finally:
        prob.use = saved
    n_c, n_k = rc.size, 6 * int(use.sum())
    sse_c = max(float(np.sum(rc * rc)), 1e-300)
    sse_k = max(float(np.sum(rk * rk)), 1e-300)
    ll = n_c * math.log(sse_c / n_c) + (n_k * math.log(sse_k / n_k) if n_k else 0.0)
    return ll + prob.nx * math.log(n_c + n_k)


def _refine(result: FitResult, q_all: FloatArray, has: NDArray[np.bool_],
            g_all: NDArray[np.intp]) -> tuple[FitResult, _Problem | None, FloatArray | None]:
    """The shape term in the result's own model: (new result, its problem, its solution);
    (the result unchanged with a warning, None, None) when it cannot be applied."""
    model = result._model
    if result.loss != "linear":
        return _unchanged(result, f"it supports the linear loss only (the fit used "
                                  f"{result.loss!r})"), None, None
    inl = np.asarray(result.inliers, dtype=bool)
    idx = np.flatnonzero(inl)
    cidx = np.flatnonzero(inl & has)
    if cidx.size < MIN_CORNER_POINTS:
        return _unchanged(result, f"{cidx.size} inlier point(s) have corners, it needs at "
                                  f"least {MIN_CORNER_POINTS}"), None, None
    labels, g = np.unique(g_all[cidx], return_inverse=True)
    src, dst = result._src[idx], result._dst[idx]
    w = result._w
    sw = np.ones(idx.size) if w is None else np.sqrt(np.asarray(w, dtype=float)[idx])
    tiny = 1e-12 * (1.0 + float(np.abs(dst).max()))
    s0 = max(result.sigma0, tiny) if np.isfinite(result.sigma0) else tiny
    p0 = np.asarray(result._p, dtype=float)

    def attempt(free_pp: bool) -> tuple[_Problem, FloatArray, float, float, FloatArray,
                                        int, int]:
        prob = _Problem(model, src, dst, sw, q_all[cidx], g.astype(np.intp), labels.size,
                        free_pp)
        x = np.concatenate([p0, np.zeros(4 * prob.ng), prob.pp0 if free_pp else []])
        x[prob.k:prob.k + 4 * prob.ng] = _start_m(prob, x).ravel()
        _, rk0 = prob.parts(x)
        s_c = max(math.sqrt(float(np.sum(rk0**2)) / max(6 * prob.nc - 4 * prob.ng, 1)), tiny)
        return (prob, *_fit_rounds(prob, x, s0, s_c, tiny))

    pp_note = ""
    try:
        prob, x, s_stage, s_corner, inv, rounds, nfev = attempt(True)
        km = prob.k + 4 * prob.ng
        pp_sig = np.sqrt(np.clip(np.diag(inv)[km:], 0.0, None))
        shift = math.hypot(x[km] - prob.pp0[0], x[km + 1] - prob.pp0[1])
        half = 0.5 * math.hypot(*model.size)
        if not (np.all(np.isfinite(pp_sig)) and pp_sig.max() <= PP_MAX_SIGMA_PX):
            pp_note = (f"principal point not determined well enough (1σ {pp_sig.max():.3g} px "
                       f"> {PP_MAX_SIGMA_PX:g} px): kept fixed")
        elif shift > PP_MAX_SHIFT * half:
            pp_note = (f"principal point would move {shift:.0f} px (> {PP_MAX_SHIFT:.0%} of "
                       "the half diagonal): kept fixed")
        else:
            fitted = dataclasses.replace(model, principal_point=(float(x[km]),
                                                                 float(x[km + 1])))
            fitted.check_solution(x[:prob.k])
    except (CalibError, ValueError, np.linalg.LinAlgError) as exc:
        pp_note = f"principal point kept fixed: the fit with it free failed ({exc})"
    pp_free = not pp_note
    if pp_free:
        cov = _pp_covariance(prob, x, inv)
        model = fitted
    else:
        try:
            prob, x, s_stage, s_corner, inv, rounds, nfev = attempt(False)
        except (CalibError, ValueError, np.linalg.LinAlgError) as exc:
            return _unchanged(result, f"the joint fit failed ({exc})"), None, None
        cov = inv[:model.k, :model.k]
    p, m, pp = prob.split(x)
    try:
        model.check_solution(p)
    except CalibError as exc:
        return _unchanged(result, f"the joint solution was refused ({exc})"), None, None

    sol = Solution(p, model, float(np.sum(prob.parts(x)[0] ** 2)))
    new = build_result(sol, result._src, result._dst, result._w, inl, result.loss,
                       result._f_scale, result.source, result.target, cov=cov)
    scale = float(new.params.get("scale", math.nan))
    used = cidx[prob.use]
    dropped = cidx[~prob.use]
    m[np.setdiff1d(np.arange(prob.ng), prob.g[prob.use])] = np.nan  # groups with no corners left
    info: dict[str, Any] = {
        "n_points": int(idx.size),
        "n_corner_points": int(used.size),
        "corner_outliers": dropped.tolist(),
        "n_groups": int(labels.size),
        "groups": labels.tolist(),
        "stage_sigma": s_stage,
        "corner_sigma": s_corner,
        "corner_sigma_px": s_corner / scale if scale > 0 else math.nan,
        "mark_matrix": m.tolist(),
        "mark_size": [math.sqrt(abs(float(np.linalg.det(mg)))) if np.all(np.isfinite(mg))
                      else math.nan for mg in m],
        "iterations": rounds,
        "nfev": nfev,
        "principal_point": [float(v) for v in pp],
        "principal_point_fitted": pp_free,
        "principal_point_sigma": ([float(v) for v in np.sqrt(np.diag(inv)[-2:])]
                                  if pp_free else None),
        "principal_point_note": pp_note or None,
        # each coefficient's own 1σ (marginal over the joint fit); with the principal
        # point fitted the result's covariance is of the map-equivalent parameters at
        # the fitted point, whose p1, p2 σ is far smaller than how well p1, p2 are known
        "coefficient_sigma": dict(zip(
            model.param_names[model.kb:model.k],
            (float(v) for v in np.sqrt(np.clip(np.diag(inv)[model.kb:model.k], 0.0, None))),
            strict=True)),
    }
    warns = [wn for wn in result.warnings if wn not in new.warnings]
    if info["corner_sigma_px"] > CORNER_SIGMA_WARN_PX:
        warns.append(
            f"shape term: the mark's corners scatter {info['corner_sigma_px']:.3g} px (1σ "
            f"per axis) about a rigid square, far above a detector's ~0.015 px: the "
            "template does not fit (marks of different orientation in one group, a mark "
            "that is not flat, or corners from a different detector); check groups="
        )
    if dropped.size:
        warns.append(
            f"shape term: the corners of {dropped.size} point(s) {dropped[:10].tolist()} are "
            f"more than {CORNER_OUTLIER_SIGMA:g}σ off the mark's square; they contribute "
            "their centres only"
        )
    new.warnings[:0] = warns
    # each coefficient's own 1σ: with the principal point fitted, ``cov`` is that of the
    # map-equivalent parameters at the fitted point (what predict_sigma needs), in which
    # p1, p2 look ~10x better known than they are (they trade against the point)
    new.sigma.update(info["coefficient_sigma"])
    new.shape = info
    return new, prob, x
