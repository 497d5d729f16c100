"""Exact checks of the estimators' bookkeeping on fixed data.

The Monte Carlo tests in test_fit.py bound σ within 0.8–1.25, which cannot see a
degrees-of-freedom slip (``s² = SSE/(dof + 1)`` is a 1–7 % change). These tests
recompute each number from its definition, independently of calib.fit's code:
the residual variance ``s² = Σw|r|²/(2n − k)``, the covariance ``s²(JᵀWJ)⁻¹``
with J a numeric Jacobian built here, the circle fit's ``Σr²/(n − 3)``, the
information criteria of compare_models, and the MSAC inlier test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib.circle import fit_circle
from calib.fit import MODELS, compare_models, fit
from calib.transform import Transform2D

FOV = (1280.0, 1024.0)


def _grid(n: int = 6) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(40, FOV[0] - 40, n), np.linspace(40, FOV[1] - 40, n))
    return np.column_stack([u.ravel(), v.ravel()])


def _truth(model: str) -> Transform2D:
    lam = (0.02, 0.02 * 1.004) if model == "anisotropic" else 0.02
    if model == "rigid":
        return Transform2D.from_xytheta(12.0, -4.0, 1.3, target="stage", source="pixel",
                                        mirrored=True)
    t = Transform2D.from_xytheta(150.0, 80.0, 1.3, target="stage", source="pixel", scale=lam,
                                 mirrored=True)
    m = t.matrix.copy()
    if model == "affine":
        m[:2, :2] = m[:2, :2] @ np.array([[1.0, 0.004], [0.0, 1.0]])
    if model == "projective":
        m[2, :2] = [3e-6, -2e-6]
    return Transform2D(m, "stage", "pixel")


def _matrix(model: str, p: np.ndarray, mirrored: bool, scale: float | None) -> np.ndarray:
    """The model's 3×3 matrix from its native parameters, written from the definitions
    in calib.fit's docstring (A = R(θ)·diag(λx, λy)·M), not from its code."""
    if model in ("rigid", "rigid_scale", "similarity", "anisotropic"):
        x, y, th = p[:3]
        lx, ly = {"rigid": (1.0, 1.0), "rigid_scale": (scale, scale),
                  "similarity": (p[3:4].sum(), p[3:4].sum())}.get(model, tuple(p[3:5]))
        rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        lin = rot @ np.diag([lx, ly]) @ np.diag([1.0, -1.0 if mirrored else 1.0])
        return np.array([[*lin[0], x], [*lin[1], y], [0.0, 0.0, 1.0]])
    if model == "affine":
        x, y, a11, a12, a21, a22 = p
        return np.array([[a11, a12, x], [a21, a22, y], [0.0, 0.0, 1.0]])
    return np.append(p, 1.0).reshape(3, 3)


def _native(r) -> np.ndarray:
    """The native parameter vector of a result, from its public params (θ from degrees)."""
    return np.array([math.radians(r.params["theta_deg"]) if n == "theta" else r.params[n]
                     for n in r.param_names])


def _numeric_jacobian(model, p, mirrored, scale, src) -> np.ndarray:
    """∂T(src)/∂p by central differences, shape (2N, k), x and y rows interleaved."""
    def mapped(q):
        return Transform2D(_matrix(model, q, mirrored, scale), "stage", "pixel").apply(src)

    cols = []
    for j in range(p.size):
        h = 1e-6 * max(abs(p[j]), 1e-3)
        dp = np.zeros(p.size)
        dp[j] = h
        cols.append(((mapped(p + dp) - mapped(p - dp)) / (2 * h)).ravel())
    return np.column_stack(cols)


@pytest.mark.parametrize("weighted", [False, True], ids=["unweighted", "weighted"])
@pytest.mark.parametrize("model", MODELS)
def test_sigma0_and_covariance_follow_their_definitions(model, weighted):
    rng = np.random.default_rng(41)
    src = _grid()
    dst = _truth(model).apply(src) + rng.normal(0.0, 0.003, src.shape)
    w = rng.uniform(0.5, 2.0, len(src)) if weighted else None
    scale = 0.02 if model == "rigid_scale" else None
    kw = {"scale": scale} if scale is not None else {}
    r = fit(src, dst, model, weights=w, **kw)
    n, k = len(src), len(r.param_names)
    assert r.dof == 2 * n - k
    ww = np.ones(n) if w is None else w
    resid = dst - Transform2D(_matrix(model, _native(r), r.mirrored, scale), "s", "p").apply(src)
    np.testing.assert_allclose(resid, r.residuals, atol=1e-9)
    s2 = float(np.sum(ww[:, None] * resid**2)) / (2 * n - k)
    assert r.sigma0**2 == pytest.approx(s2, rel=1e-9)
    jac = _numeric_jacobian(model, _native(r), r.mirrored, scale, src)
    wj = jac * np.repeat(ww, 2)[:, None]
    cov = s2 * np.linalg.inv(jac.T @ wj)
    scale_ = np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    np.testing.assert_allclose(r.cov / scale_, cov / scale_, atol=1e-5)
    np.testing.assert_allclose(np.diag(r.cov), np.diag(cov), rtol=1e-5)


def test_circle_fit_sigma_uses_n_minus_3_degrees_of_freedom():
    rng = np.random.default_rng(42)
    ang = np.radians(np.linspace(-70.0, 80.0, 9))
    c, radius = np.array([3.0, -2.0]), 12.5
    pts = c + radius * np.column_stack([np.cos(ang), np.sin(ang)])
    pts += rng.normal(0.0, 0.004, pts.shape)
    f = fit_circle(pts)
    assert f.inliers.all()
    d = pts - f.center
    rr = np.hypot(d[:, 0], d[:, 1])
    res = rr - f.radius
    np.testing.assert_allclose(res, f.residuals, atol=1e-9)
    s2 = float(res @ res) / (len(pts) - 3)
    jac = np.column_stack([-d[:, 0] / rr, -d[:, 1] / rr, -np.ones(len(pts))])
    cov = s2 * np.linalg.inv(jac.T @ jac)
    np.testing.assert_allclose(f.cov, cov, rtol=1e-6, atol=1e-15)
    assert f.sigma_radius == pytest.approx(math.sqrt(cov[2, 2]), rel=1e-6)
    np.testing.assert_allclose(f.sigma_center, np.sqrt(np.diag(cov)[:2]), rtol=1e-6)


def _aspect_pairs(eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Similarity-like pairs whose y scale is (1 + eps) × the x scale."""
    t = Transform2D.from_xytheta(150.0, 80.0, 1.3, target="stage", source="pixel",
                                 scale=(0.02, 0.02 * (1 + eps)), mirrored=True)
    rng = np.random.default_rng(5)
    src = _grid()
    return src, t.apply(src) + rng.normal(0.0, 0.002, src.shape)


def test_information_criteria_have_their_documented_values():
    src, dst = _aspect_pairs(1.5e-4)
    cmp = compare_models(src, dst)
    nobs = 2 * len(src)
    for row in cmp.rows:
        r = cmp.results[row["model"]]
        k = row["k"]
        assert k == len(r.param_names)
        sse = float(np.sum(r.residuals**2))
        ll = nobs * math.log(sse / nobs)
        corr = 2.0 * (k + 1) * (k + 2) / (nobs - k - 2)
        assert row["aic"] == pytest.approx(ll + 2 * k + corr, abs=1e-9), row["model"]
        assert row["bic"] == pytest.approx(ll + k * math.log(nobs) + corr, abs=1e-9), row["model"]


def test_aic_and_bic_can_rank_two_models_differently():
    # an aspect ratio just large enough for AIC (penalty 2 per parameter) but not
    # for BIC (ln 72 = 4.3 per parameter): the recommendation follows BIC
    src, dst = _aspect_pairs(1.5e-4)
    cmp = compare_models(src, dst, models=["similarity", "anisotropic"])
    rows = {r["model"]: r for r in cmp.rows}
    assert rows["anisotropic"]["aic"] < rows["similarity"]["aic"]
    assert rows["similarity"]["bic"] < rows["anisotropic"]["bic"]
    assert cmp.recommended == "similarity"


# ------------------------------------------------------------------ MSAC inlier test
def _msac_mask(src, dst, threshold):
    from calib.fit import get_model
    from calib.fit.msac import msac

    return msac(get_model("similarity"), src, dst, threshold, False, 0)


@pytest.mark.parametrize("threshold", [0.05, 4.0])
def test_msac_inliers_compare_squared_residuals_with_the_squared_threshold(threshold):
    # exact pairs plus three displaced: by 0.9·thr (in), 1.1·thr (out), and by a
    # distance between thr and √thr, which a mask r² < thr gets wrong either way
    t = Transform2D.from_xytheta(5.0, 3.0, 20.0, target="stage", source="pixel", scale=1.0)
    src = _grid(5)
    dst = t.apply(src)
    between = math.sqrt(threshold) * (0.9 if threshold > 1 else 1.1)
    between = 0.5 * (between + threshold)
    offsets = {3: 0.9 * threshold, 7: 1.1 * threshold, 11: between}
    for i, d in offsets.items():
        dst[i] += [d, 0.0]
    mask = _msac_mask(src, dst, threshold)
    assert mask[3] and not mask[7]
    assert mask[11] == (between < threshold)
    assert mask.sum() == len(src) - 1 - (0 if between < threshold else 1)


# ------------------------------------------------------------------ model choice stability
def test_a_bic_only_1_lower_does_not_make_the_richer_model_the_choice():
    # the interrupted-and-resumed kind of case: anisotropic's BIC a little lower
    # (ΔBIC ≈ 1.3, "not worth more than a bare mention"): similarity stays
    src, dst = _aspect_pairs(1.8e-4)
    cmp = compare_models(src, dst, same_units=False)
    rows = {r["model"]: r for r in cmp.rows}
    gap = rows["similarity"]["bic"] - rows["anisotropic"]["bic"]
    assert 1.0 < gap < 2.0
    assert min(cmp.rows, key=lambda r: r["bic"])["model"] == "anisotropic"
    assert cmp.recommended == "similarity"
    assert (cmp.versus, cmp.delta_bic) == ("anisotropic", pytest.approx(-gap))
    assert f"anisotropic's BIC is only {gap:.1f} lower (ΔBIC < 2: weak evidence)" in cmp.reason


def test_positive_evidence_makes_the_richer_model_the_choice():
    src, dst = _aspect_pairs(1.9e-4)
    cmp = compare_models(src, dst, same_units=False)
    rows = {r["model"]: r for r in cmp.rows}
    gap = rows["similarity"]["bic"] - rows["anisotropic"]["bic"]
    assert 2.0 <= gap < 2.5
    assert cmp.recommended == "anisotropic"
    assert (cmp.versus, cmp.delta_bic) == ("similarity", pytest.approx(gap))
    assert f"(BIC {gap:.1f} lower than similarity: positive evidence)" in cmp.reason


@pytest.mark.parametrize("eps", [0.0, 1.2e-4, 1.7e-4, 1.8e-4, 2.2e-4, 4e-4])
def test_the_recommendation_is_the_simplest_model_within_2_of_the_lowest_bic(eps):
    src, dst = _aspect_pairs(eps)
    cmp = compare_models(src, dst)
    low = min(r["bic"] for r in cmp.rows)
    names = [r["model"] for r in cmp.rows]  # simplest first
    rec = names.index(cmp.recommended)
    assert cmp.rows[rec]["bic"] - low < 2.0
    assert all(r["bic"] - low >= 2.0 for r in cmp.rows[:rec])
    assert "BIC" in cmp.reason


# ------------------------------------------------------------------ at the minimum of pairs
def _few_pairs(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    t = Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="pixel",
                                 scale=0.01, mirrored=True)
    rng = np.random.default_rng(seed)
    src = rng.uniform([40, 40], [1240, 984], (n, 2))
    return src, t.apply(src) + rng.normal(0, 0.002, src.shape)


@pytest.mark.parametrize("same_units", [True, False])
@pytest.mark.parametrize("seed", range(5))
def test_three_pairs_by_default_never_recommend_affine_which_fits_them_exactly(same_units,
                                                                               seed):
    src, dst = _few_pairs(3, seed)
    cmp = compare_models(src, dst, same_units=same_units)
    assert cmp.recommended != "affine" and "affine" not in cmp.results, cmp.table()


@pytest.mark.parametrize(("models", "n", "exact"), [
    (["similarity", "affine"], 3, "affine"),
    (["similarity", "anisotropic", "affine"], 3, "affine"),
    (["similarity", "projective"], 4, "projective"),
    (["affine", "projective"], 4, "projective"),
])
def test_a_model_with_no_spare_degree_of_freedom_is_not_recommended(models, n, exact):
    # with exactly its minimum of pairs a model reproduces the noise: zero residuals
    # are no evidence for it, whatever the (corrected) information criteria say
    for seed in range(5):
        src, dst = _few_pairs(n, seed)
        cmp = compare_models(src, dst, models, same_units=False)
        assert cmp.results[exact].rms < 1e-9  # it does fit them exactly
        assert cmp.recommended != exact, (seed, cmp.table())
