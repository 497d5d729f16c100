"""Estimators of calib.fit against ground truth they cannot see."""

from __future__ import annotations

import importlib
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.errors import DegenerateGeometryError, InsufficientDataError, InvalidInputError
from calib.fit import MIN_PAIRS, MODELS, compare_models, fit
from calib.transform import Transform2D

FOV = (1280.0, 1024.0)


def truth(model: str, *, mirrored: bool, theta: float = 1.3, lam: float = 0.02) -> Transform2D:
    """A realistic stage_T_pixel of each model."""
    if model == "rigid":
        return Transform2D.from_xytheta(
            12.0, -4.0, theta, target="stage", source="pixel", mirrored=mirrored
        )
    if model == "anisotropic":
        lam = (lam, lam * 1.004)
    t = Transform2D.from_xytheta(
        150.0, 80.0, theta, target="stage", source="pixel", scale=lam, mirrored=mirrored
    )
    m = t.matrix.copy()
    if model == "affine":
        m[:2, :2] = m[:2, :2] @ np.array([[1.0, 0.004], [0.0, 1.0]])  # shear
    if model == "projective":
        m[2, :2] = [3e-6, -2e-6]  # tilt
    return Transform2D(m, "stage", "pixel")


def grid(n: int = 6) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(40, FOV[0] - 40, n), np.linspace(40, FOV[1] - 40, n))
    return np.column_stack([u.ravel(), v.ravel()])


def noisy_pairs(t: Transform2D, sigma: float, rng: np.random.Generator, pts=None):
    src = grid() if pts is None else pts
    dst = t.apply(src) + rng.normal(0.0, sigma, src.shape)
    return src, dst


def fov_error(a: Transform2D, b: Transform2D) -> float:
    g = grid(9)
    return float(np.max(np.linalg.norm(a.apply(g) - b.apply(g), axis=1)))


# ------------------------------------------------------------------ ground truth
@pytest.mark.parametrize("mirrored", [False, True], ids=["right-handed", "mirrored"])
@pytest.mark.parametrize("model", MODELS)
def test_recovers_noisy_truth_for_every_model_and_handedness(model, mirrored):
    rng = np.random.default_rng(0)
    t = truth("similarity" if model == "rigid_scale" else model, mirrored=mirrored)
    sigma = 0.002
    src, dst = noisy_pairs(t, sigma, rng)
    kw = {"scale": 0.02} if model == "rigid_scale" else {}
    r = fit(src, dst, model, **kw)
    assert r.mirrored == mirrored
    assert r.transform.target == "stage" and r.transform.source == "pixel"
    # the mapped field agrees with the truth to a few noise-sigmas of the fit
    assert fov_error(r.transform, t) < 6 * float(np.max(r.predict_sigma(grid(9))))
    assert abs(r.params["theta_deg"] - t.theta_deg) < 6 * r.sigma["theta_deg"] + 1e-9
    # residuals look like the noise that went in
    assert 0.7 * sigma < r.sigma0 < 1.3 * sigma


@pytest.mark.parametrize("model", ["rigid_scale", "similarity", "anisotropic"])
@pytest.mark.parametrize("theta", [-170.0, -90.0, 0.0, 37.0, 179.0])
def test_mirrored_camera_never_comes_back_as_a_wrong_rotation(model, theta):
    rng = np.random.default_rng(1)
    t = truth("similarity" if model == "rigid_scale" else model, mirrored=True, theta=theta)
    src, dst = noisy_pairs(t, 0.003, rng)
    kw = {"scale": 0.02} if model == "rigid_scale" else {}
    r = fit(src, dst, model, **kw)
    assert r.mirrored is True
    dth = (r.params["theta_deg"] - theta + 180.0) % 360.0 - 180.0
    assert abs(dth) < 0.01
    assert r.rms < 0.01


def test_rigid_recovers_stage_to_stage_truth_with_either_handedness():
    rng = np.random.default_rng(2)
    for mirrored in (False, True):
        t = truth("rigid", mirrored=mirrored, theta=-33.0)
        src = rng.uniform(-50, 50, (20, 2))
        r = fit(src, t.apply(src) + rng.normal(0, 1e-3, src.shape), "rigid")
        assert r.mirrored == mirrored
        assert r.params["theta_deg"] == pytest.approx(-33.0, abs=0.01)
        assert r.params["scale"] == 1.0 and r.sigma["scale"] == 0.0


def test_forcing_the_wrong_handedness_shows_in_the_residuals():
    rng = np.random.default_rng(3)
    t = truth("similarity", mirrored=True)
    src, dst = noisy_pairs(t, 0.002, rng)
    wrong = fit(src, dst, mirror=False)
    right = fit(src, dst, mirror=True)
    assert wrong.mirrored is False and right.mirrored is True
    assert wrong.rms > 100 * right.rms


def test_weak_handedness_decision_is_warned_about():
    rng = np.random.default_rng(4)
    t = truth("similarity", mirrored=True)
    src = np.column_stack([np.linspace(0, 1000, 10), 500 + rng.normal(0, 0.05, 10)])
    r = fit(src, t.apply(src) + rng.normal(0, 0.01, src.shape))
    assert any("weakly determined" in w for w in r.warnings)


@pytest.mark.parametrize("model", ["rigid_scale", "similarity", "anisotropic"])
@pytest.mark.parametrize("layout", ["near-collinear", "clustered"])
def test_few_pairs_give_the_true_handedness_or_a_warning(model, layout):
    """3 pairs, nearly collinear or within a few pixels: either mirrored or warned."""
    silent_wrong = []
    for seed in range(150):
        rng = np.random.default_rng(seed)
        t = truth(
            "similarity" if model == "rigid_scale" else model,
            mirrored=True,
            theta=rng.uniform(-180, 180),
        )
        if layout == "near-collinear":
            u = rng.uniform(0, 1000, 3)
            src = np.column_stack([u, 500 + rng.normal(0, 2, 3)])
        else:
            src = 500 + rng.normal(0, 5, (3, 2))
        dst = t.apply(src) + rng.normal(0, 0.002, src.shape)
        kw = {"scale": 0.02} if model == "rigid_scale" else {}
        try:
            r = fit(src, dst, model, **kw)
        except DegenerateGeometryError:
            continue
        if not r.mirrored and not any("weakly determined" in w for w in r.warnings):
            silent_wrong.append(seed)
    assert silent_wrong == []


def test_mirror_auto_warns_when_the_anisotropic_fit_crosses_handedness():
    # the unmirrored start runs into λy < 0; its cost was taken as infinite, so the
    # decision looked certain although both handednesses fit these points equally well
    rng = np.random.default_rng(0)
    t = truth("anisotropic", mirrored=True, theta=179.75)
    src = np.array([[100.0, 500.0], [400.0, 500.03], [900.0, 499.98]])
    dst = t.apply(src) + rng.normal(0, 0.002, src.shape)
    r = fit(src, dst, "anisotropic")
    other = fit(src, dst, "anisotropic", mirror=not r.mirrored)
    assert other.rms < 10 * r.rms  # the points cannot tell
    assert any("weakly determined" in w for w in r.warnings)


# ------------------------------------------------------------------ properties (hypothesis)
transforms = st.builds(
    lambda x, y, th, lam, aspect, mir: (x, y, th, lam, aspect, mir),
    st.floats(-500, 500),
    st.floats(-500, 500),
    st.floats(-179.9, 179.9),
    st.floats(1e-3, 10.0),
    st.floats(0.5, 2.0),
    st.booleans(),
)


def _make(params, model):
    x, y, th, lam, aspect, mir = params
    if model == "rigid":
        lam = 1.0
    scale = (lam, lam * aspect) if model in ("anisotropic", "affine", "projective") else lam
    t = Transform2D.from_xytheta(x, y, th, target="b", source="a", scale=scale, mirrored=mir)
    m = t.matrix.copy()
    if model in ("affine", "projective"):
        m[:2, :2] = m[:2, :2] @ np.array([[1.0, 0.1], [0.0, 1.0]])
    if model == "projective":
        m[2, :2] = [1e-4, -2e-4]
    return Transform2D(m, "b", "a")


@settings(max_examples=25, deadline=None)
@given(params=transforms, model=st.sampled_from(MODELS))
def test_noise_free_pairs_are_recovered_exactly(params, model):
    t = _make(params, "similarity" if model == "rigid_scale" else model)
    src = grid(4)
    kw = {"scale": params[3]} if model == "rigid_scale" else {}
    r = fit(src, t.apply(src), model, source="a", target="b", **kw)
    extent = float(np.ptp(t.apply(src), axis=0).max())
    assert fov_error(r.transform, t) <= 1e-7 * extent + 1e-9
    assert r.mirrored == t.mirrored


@settings(max_examples=25, deadline=None)
@given(params=transforms, model=st.sampled_from(["similarity", "affine", "projective"]))
def test_fit_is_invariant_to_a_similarity_of_the_source(params, model):
    """fit(S(p), q) = fit(p, q) ∘ S⁻¹ for any similarity S of the source points."""
    rng = np.random.default_rng(5)
    t = truth(model, mirrored=True)
    src, dst = noisy_pairs(t, 0.002, rng)
    x, y, th, lam, _, mir = params
    s = Transform2D.from_xytheta(x, y, th, target="pixel", source="pixel", scale=lam, mirrored=mir)
    direct = fit(src, dst, model).transform
    moved = fit(s.apply(src), dst, model).transform
    np.testing.assert_allclose(
        moved.apply(s.apply(grid(5))), direct.apply(grid(5)), atol=1e-7, rtol=0
    )


@settings(max_examples=25, deadline=None)
@given(
    params=transforms, model=st.sampled_from(["similarity", "anisotropic", "affine", "projective"])
)
def test_fit_is_equivariant_to_a_similarity_of_the_target(params, model):
    """fit(p, S(q)) = S ∘ fit(p, q): residuals in target units scale uniformly under S."""
    rng = np.random.default_rng(27)
    t = truth(model, mirrored=True)
    src, dst = noisy_pairs(t, 0.002, rng)
    x, y, th, lam, _, mir = params
    s = Transform2D.from_xytheta(x, y, th, target="stage", source="stage", scale=lam, mirrored=mir)
    direct = fit(src, dst, model)
    moved = fit(src, s.apply(dst), model)
    assert moved.mirrored == (direct.mirrored != mir)
    np.testing.assert_allclose(
        moved.transform.apply(grid(5)), s.apply(direct.transform.apply(grid(5))),
        atol=1e-7 * lam * 30.0, rtol=0,
    )  # fmt: skip
    assert moved.rms == pytest.approx(lam * direct.rms, rel=1e-6)


@settings(max_examples=40, deadline=None)
@given(
    params=transforms,
    n=st.integers(4, 12),
    seed=st.integers(0, 2**31 - 1),
    model=st.sampled_from(["similarity", "anisotropic"]),
)
def test_mirror_auto_gives_the_true_handedness_or_says_it_is_weak(params, n, seed, model):
    """A mirrored (or not) camera never comes back silently as a rotation of the other."""
    rng = np.random.default_rng(seed)
    t = _make(params, "similarity" if model == "similarity" else "anisotropic")
    src = rng.uniform([0, 0], FOV, (n, 2))
    extent = float(np.ptp(t.apply(src), axis=0).max())
    dst = t.apply(src) + rng.normal(0, 1e-4 * extent, src.shape)
    try:
        r = fit(src, dst, model, source="a", target="b")
    except DegenerateGeometryError:
        return
    assert r.mirrored == t.mirrored or any("weakly determined" in w for w in r.warnings)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_fit_does_not_depend_on_the_order_of_the_pairs(seed):
    rng = np.random.default_rng(seed)
    src, dst = noisy_pairs(truth("similarity", mirrored=True), 0.002, rng)
    perm = rng.permutation(len(src))
    a, b = fit(src, dst), fit(src[perm], dst[perm])
    np.testing.assert_allclose(a.transform.matrix, b.transform.matrix, rtol=1e-9, atol=1e-12)


def test_similarity_of_swapped_pairs_is_the_inverse_on_exact_data():
    t = truth("similarity", mirrored=True)
    src = grid()
    fwd = fit(src, t.apply(src))
    back = fit(t.apply(src), src, source="stage", target="pixel")
    comp = back.transform @ fwd.transform
    np.testing.assert_allclose(comp.matrix, np.eye(3), atol=1e-9)


# ------------------------------------------------------------------ weights, robust loss, RANSAC
def test_integer_weights_equal_repeated_pairs():
    rng = np.random.default_rng(6)
    src, dst = noisy_pairs(truth("similarity", mirrored=True), 0.01, rng)
    w = rng.integers(1, 4, len(src)).astype(float)
    rep = np.repeat(np.arange(len(src)), w.astype(int))
    for model in ("similarity", "affine", "projective", "anisotropic"):
        a = fit(src, dst, model, weights=w)
        b = fit(src[rep], dst[rep], model)
        np.testing.assert_allclose(a.transform.matrix, b.transform.matrix, rtol=1e-7, atol=1e-9)


def test_zero_weight_removes_a_pair():
    rng = np.random.default_rng(7)
    src, dst = noisy_pairs(truth("similarity", mirrored=True), 0.002, rng)
    dst[3] += 5.0
    w = np.ones(len(src))
    w[3] = 0.0
    a = fit(src, dst, weights=w)
    b = fit(np.delete(src, 3, 0), np.delete(dst, 3, 0))
    np.testing.assert_allclose(a.transform.matrix, b.transform.matrix, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("model", ["similarity", "anisotropic", "affine", "projective"])
def test_robust_loss_resists_a_gross_outlier(model):
    rng = np.random.default_rng(8)
    t = truth(model, mirrored=True)
    src, dst = noisy_pairs(t, 0.002, rng)
    dst[5] += [0.8, -0.5]
    plain = fit(src, dst, model)
    robust = fit(src, dst, model, loss="soft_l1")
    assert fov_error(robust.transform, t) < 0.2 * fov_error(plain.transform, t)
    assert robust.loss == "soft_l1" and np.isfinite(robust.sigma["theta_deg"])


@pytest.mark.parametrize("model", ["similarity", "rigid_scale", "affine", "projective"])
def test_ransac_rejects_gross_outliers_and_refits_on_inliers(model):
    rng = np.random.default_rng(9)
    t = truth("similarity" if model == "rigid_scale" else model, mirrored=True)
    src, dst = noisy_pairs(t, 0.002, rng)
    bad = [2, 17, 30]
    dst[bad] += rng.uniform(0.5, 2.0, (3, 2))
    kw = {"scale": 0.02} if model == "rigid_scale" else {}
    r = fit(src, dst, model, ransac=0.05, **kw)
    assert r.rejected.tolist() == bad
    assert r.n_rejected == 3 and not r.inliers[bad].any()
    clean = fit(np.delete(src, bad, 0), np.delete(dst, bad, 0), model, **kw)
    np.testing.assert_allclose(r.transform.matrix, clean.transform.matrix, rtol=1e-9, atol=1e-12)
    assert r.max < 0.05 and r.residual_norms[bad].min() > 0.05
    assert np.isnan(r.loo_errors[bad]).all() and np.isfinite(r.loo_errors[r.inliers]).all()


def test_ransac_inliers_beyond_the_threshold_after_the_refit_are_warned_about():
    # 4 near-collinear pairs and one outlier: an affine 3-point hypothesis can take the
    # outlier in, the anisotropic refit cannot, and too few would remain to drop it
    cases = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        t = truth("anisotropic", mirrored=True, theta=rng.uniform(-180, 180))
        src = np.column_stack([rng.uniform(0, 1000, 4), 500 + rng.normal(0, 3, 4)])
        dst = t.apply(src) + rng.normal(0, 0.002, src.shape)
        dst[1] += rng.uniform(-3, 3, 2)
        try:
            r = fit(src, dst, "anisotropic", ransac=0.05)
        except (InsufficientDataError, DegenerateGeometryError):
            continue
        if r.max >= 0.05:
            cases += 1
            assert any("farther than the RANSAC threshold" in w for w in r.warnings)
        else:
            assert not any("RANSAC threshold" in w for w in r.warnings)
    assert cases > 0


def test_ransac_warns_when_the_rejected_pairs_are_a_second_consistent_set():
    # lost steps: the last 5 of 10 stage positions are 5 mm off; either half fits
    rng = np.random.default_rng(3)
    t = truth("similarity", mirrored=True)
    src = rng.uniform([40, 40], [1240, 984], (10, 2))
    dst = t.apply(src) + rng.normal(0, 0.002, src.shape)
    dst[5:] += [4.0, -3.0]
    r = fit(src, dst, ransac=0.05)
    second = [w for w in r.warnings if "second consistent set" in w]
    assert len(second) == 1 and "offset by 5 target units" in second[0]
    in_mm = fit(src, dst, ransac=0.05, unit="mm")
    assert any("offset by 5 mm from the fit" in w for w in in_mm.warnings)
    cmp = compare_models(src, dst, ransac=0.05, unit="mm")
    assert any("second consistent set" in w and " mm " in w
               for w in cmp.results[cmp.recommended].warnings)
    # as many outliers, each off in its own direction, are not a consistent set
    dst[5:] = t.apply(src[5:]) + rng.uniform(-5.0, 5.0, (5, 2))
    r = fit(src, dst, ransac=0.05)
    assert r.rejected.tolist() == [5, 6, 7, 8, 9]
    assert not any("second consistent" in w for w in r.warnings)


@pytest.mark.parametrize("model", ["similarity", "affine", "projective"])
def test_a_second_set_among_random_outliers_is_still_found(model):
    # the second-consensus search is bounded by the size of the set worth a warning
    # (half the inliers): 40 good pairs, 20 shifted by a lost step, 40 random outliers
    t = truth(model, mirrored=True)
    warned = 0
    for seed in range(10):
        rng = np.random.default_rng(seed)
        src = rng.uniform([40, 40], [1240, 984], (100, 2))
        dst = t.apply(src) + rng.normal(0, 0.002, src.shape)
        dst[40:60] += [4.0, -3.0]
        dst[60:] = rng.uniform(dst.min(axis=0), dst.max(axis=0), (40, 2))
        r = fit(src, dst, model, ransac=0.05)
        assert r.rejected.tolist() == list(range(40, 100)), seed
        second = [w for w in r.warnings if "second consistent set" in w]
        warned += len(second) == 1 and "(20 pairs vs 40 inliers, offset by 5 " in second[0]
    assert warned == 10


def test_ransac_is_deterministic_with_a_seed():
    rng = np.random.default_rng(10)
    src, dst = noisy_pairs(truth("similarity", mirrored=True), 0.002, rng)
    dst[rng.choice(len(src), 10, replace=False)] += rng.uniform(-3, 3, (10, 2))
    a = fit(src, dst, ransac=0.02, seed=3)
    b = fit(src, dst, ransac=0.02, seed=3)
    assert a.rejected.tolist() == b.rejected.tolist()
    assert np.array_equal(a.transform.matrix, b.transform.matrix)
    assert a.n_rejected == 10


def test_ransac_with_too_few_inliers_raises():
    rng = np.random.default_rng(11)
    src = grid(3)
    dst = rng.uniform(0, 100, src.shape)
    with pytest.raises(InsufficientDataError, match="RANSAC kept"):
        fit(src, dst, "projective", ransac=1e-6)


# ------------------------------------------------------------------ uncertainty
def _monte_carlo(model, n_trials, sigma, mirrored=True):
    rng = np.random.default_rng(12)
    t = truth(model, mirrored=mirrored)
    src = grid(5)
    corner = np.array([[0.0, 0.0]])
    est, pred, corner_err, corner_pred = [], [], [], []
    for _ in range(n_trials):
        r = fit(src, t.apply(src) + rng.normal(0, sigma, src.shape), model)
        est.append([r.params["x"], r.params["theta_deg"], r.params["scale"]])
        pred.append([r.sigma["x"], r.sigma["theta_deg"], r.sigma["scale"]])
        corner_err.append(r.transform.apply(corner)[0] - t.apply(corner)[0])
        corner_pred.append(r.predict_sigma(corner)[0])
    scatter = np.std(np.array(est), axis=0, ddof=1)
    radial = math.sqrt(np.mean(np.sum(np.array(corner_err) ** 2, axis=1)))
    return scatter / np.mean(pred, axis=0), radial / np.mean(corner_pred)


@pytest.mark.parametrize("model", ["similarity", "affine", "projective"])
def test_one_sigma_from_covariance_matches_monte_carlo_scatter(model):
    ratios, corner_ratio = _monte_carlo(model, 300, 0.003)
    assert np.all((ratios > 0.8) & (ratios < 1.25)), ratios
    assert 0.8 < corner_ratio < 1.25


def _outlier_trials(n_trials, seed):
    """Pairs with 3 µm noise and one 0.5 mm outlier at a random pair, per trial."""
    rng = np.random.default_rng(seed)
    t = truth("similarity", mirrored=True)
    src = grid()
    for _ in range(n_trials):
        dst = t.apply(src) + rng.normal(0, 0.003, src.shape)
        dst[rng.integers(len(src))] += rng.normal(0, 0.5, 2)
        yield t, src, dst


@pytest.mark.parametrize("loss", ["soft_l1", "huber", "cauchy"])
def test_robust_one_sigma_matches_monte_carlo_scatter_despite_an_outlier(loss):
    # s² = Σρ'r²/dof let the discounted outlier inflate every σ about 3×
    est, pred = [], []
    for _, src, dst in _outlier_trials(100, 26):
        r = fit(src, dst, loss=loss)
        est.append([r.params["x"], r.params["theta_deg"], r.params["scale"]])
        pred.append([r.sigma["x"], r.sigma["theta_deg"], r.sigma["scale"]])
    ratios = np.std(np.array(est), axis=0, ddof=1) / np.mean(pred, axis=0)
    assert np.all((ratios > 0.8) & (ratios < 1.25)), ratios


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_refinement_does_not_stall_short_of_the_optimum(loss):
    # trials 229 and 252 of this seed: trf stopped 0.08-0.1° off, at 1.5-4× the cost
    trials = list(_outlier_trials(253, 1))
    for i in (229, 252):
        t, src, dst = trials[i]
        r = fit(src, dst, loss=loss)
        assert abs(r.params["theta_deg"] - t.theta_deg) < 0.02


def test_predicted_sigma_is_smallest_at_the_centroid_and_grows_outwards():
    rng = np.random.default_rng(13)
    src, dst = noisy_pairs(truth("similarity", mirrored=True), 0.002, rng)
    r = fit(src, dst)
    c = src.mean(axis=0)
    s = r.predict_sigma([c, c + [300, 0], c + [600, 0], c + [1200, 0]])
    assert np.all(np.diff(s) > 0)
    # at the centroid: translation only, sqrt(2) σ0 / sqrt(N) for the radial value
    assert s[0] == pytest.approx(math.sqrt(2) * r.sigma0 / math.sqrt(len(src)), rel=1e-6)
    assert r.predict_sigma(c).shape == (1,)


def test_minimum_pairs_leave_no_dof_and_say_so():
    t = truth("similarity", mirrored=True)
    src = grid()[[0, 5, 30]]
    r = fit(src, t.apply(src), "affine")
    assert r.dof == 0 and math.isnan(r.sigma["x"])
    assert any("no degrees of freedom" in w for w in r.warnings)
    json.dumps(r.to_dict(), allow_nan=False)


# ------------------------------------------------------------------ leave-one-out
def _brute_loo(src, dst, model, **kw):
    out = []
    for i in range(len(src)):
        keep = np.arange(len(src)) != i
        r = fit(src[keep], dst[keep], model, **kw)
        out.append(np.linalg.norm(dst[i] - r.transform.apply(src[i])))
    return np.array(out)


@pytest.mark.parametrize("weighted", [False, True], ids=["unweighted", "weighted"])
@pytest.mark.parametrize("model", ["rigid_scale", "similarity", "affine"])
def test_leave_one_out_is_exact_for_closed_forms(model, weighted):
    rng = np.random.default_rng(14)
    t = truth("similarity", mirrored=True)
    src, dst = noisy_pairs(t, 0.005, rng, grid(4))
    kw = {"scale": 0.02} if model == "rigid_scale" else {}
    w = rng.uniform(0.5, 2.0, len(src)) if weighted else None
    r = fit(src, dst, model, mirror=True, weights=w, **kw)
    brute = []
    for i in range(len(src)):
        keep = np.arange(len(src)) != i
        wk = None if w is None else w[keep]
        ri = fit(src[keep], dst[keep], model, mirror=True, weights=wk, **kw)
        brute.append(np.linalg.norm(dst[i] - ri.transform.apply(src[i])))
    np.testing.assert_allclose(r.loo_errors, brute, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("model", ["anisotropic", "projective"])
def test_leave_one_out_is_close_to_refits_for_iterative_models(model):
    rng = np.random.default_rng(15)
    t = truth(model, mirrored=True)
    src, dst = noisy_pairs(t, 0.005, rng, grid(4))
    r = fit(src, dst, model, mirror=True)
    np.testing.assert_allclose(r.loo_errors, _brute_loo(src, dst, model, mirror=True), rtol=0.05)


def test_leave_one_out_is_exact_for_a_homography_from_few_inliers():
    # lost steps: the last 5 of 10 stage positions are off by 5 mm; RANSAC keeps 5 pairs,
    # so each leave-one-out refit is a homography through 4 points (high leverage, where
    # the linearised hat matrix was 30 % off)
    rng = np.random.default_rng(20)
    t = truth("similarity", mirrored=True, theta=1.3)
    src = rng.uniform([40, 40], [1240, 984], (10, 2))
    dst = t.apply(src) + rng.normal(0, 0.002, src.shape)
    dst[5:] += [4.0, -3.0]
    r = fit(src, dst, "projective", ransac=0.05)
    assert r.rejected.tolist() == [0, 1, 2, 3, 4]
    keep = r.inliers
    brute = _brute_loo(src[keep], dst[keep], "projective")
    np.testing.assert_allclose(r.loo_errors[keep], brute, rtol=1e-6)
    assert np.isnan(r.loo_errors[~keep]).all()


@pytest.mark.parametrize("model", ["similarity", "anisotropic", "projective"])
def test_leave_one_out_with_a_robust_loss_matches_refits_with_that_loss(model):
    rng = np.random.default_rng(24)
    t = truth(model, mirrored=True)
    src, dst = noisy_pairs(t, 0.003, rng, grid(3))
    dst[4] += [0.3, -0.2]
    r = fit(src, dst, model, mirror=True, loss="soft_l1", f_scale=0.01)
    brute = _brute_loo(src, dst, model, mirror=True, loss="soft_l1", f_scale=0.01)
    np.testing.assert_allclose(r.loo_errors, brute, rtol=1e-5)


def test_leave_one_out_flags_the_pair_that_was_wrong():
    rng = np.random.default_rng(16)
    src, dst = noisy_pairs(truth("similarity", mirrored=True), 0.002, rng)
    dst[7] += 0.05
    r = fit(src, dst)
    assert int(np.argmax(r.loo_errors)) == 7
    assert r.loo_errors[7] > r.residual_norms[7]


# ------------------------------------------------------------------ model comparison
@pytest.mark.parametrize(
    ("model", "expected"),
    [
        ("similarity", "similarity"),
        ("anisotropic", "anisotropic"),
        ("affine", "affine"),
        ("projective", "projective"),
    ],
)
def test_compare_models_recommends_the_model_that_made_the_data(model, expected):
    rng = np.random.default_rng(17)
    src, dst = noisy_pairs(truth(model, mirrored=True), 0.002, rng)
    cmp = compare_models(src, dst)
    assert cmp.recommended == expected, cmp.table()
    assert cmp.reason.startswith(expected)
    assert {r["model"] for r in cmp.rows} == set(cmp.results)
    assert all({"model", "k", "rms", "max", "aic", "bic"} <= set(r) for r in cmp.rows)


@pytest.mark.parametrize("n", [5, 6, 8])
def test_compare_models_does_not_overfit_few_pairs(n):
    # similarity data: BIC alone recommended a homography for most 5-pair sets
    t = truth("similarity", mirrored=True)
    picks = []
    for seed in range(30):
        rng = np.random.default_rng(seed)
        src = rng.uniform([40, 40], [1240, 984], (n, 2))
        picks.append(compare_models(src, t.apply(src) + rng.normal(0, 0.002, src.shape)))
    assert sum(c.recommended == "similarity" for c in picks) >= 27
    assert all(np.isfinite(c.rows[0]["bic"]) for c in picks)


def test_compare_models_after_lost_steps_recommends_the_true_model():
    # the last 5 of 10 stage positions are off by 5 mm: RANSAC keeps 5 pairs, from
    # which a homography (recommended before) extrapolates by millimetres
    t = truth("similarity", mirrored=True)
    picks = []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        src = rng.uniform([40, 40], [1240, 984], (10, 2))
        dst = t.apply(src) + rng.normal(0, 0.002, src.shape)
        dst[5:] += [4.0, -3.0]
        cmp = compare_models(src, dst, ransac=0.05)
        picks.append(cmp.recommended)
        # the common inlier set is one of the two consistent halves (seed 15: a
        # homography's consensus mixed them, and similarity kept a pair 1.9 mm off)
        res = cmp.results[cmp.recommended]
        assert res.rejected.tolist() in ([0, 1, 2, 3, 4], [5, 6, 7, 8, 9]), seed
        assert res.max < 0.05
    assert picks.count("similarity") >= 18, picks


def test_compare_models_says_tilt_is_significant_for_a_tilted_camera():
    rng = np.random.default_rng(18)
    src, dst = noisy_pairs(truth("projective", mirrored=True), 0.002, rng)
    assert "tilt is significant" in compare_models(src, dst).reason


def test_compare_models_with_ransac_uses_one_inlier_set():
    rng = np.random.default_rng(19)
    src, dst = noisy_pairs(truth("similarity", mirrored=True), 0.002, rng)
    dst[4] += 1.0
    cmp = compare_models(src, dst, ransac=0.05)
    assert cmp.recommended == "similarity"
    assert all(r.rejected.tolist() == [4] for r in cmp.results.values())


def test_compare_models_skips_models_the_points_cannot_determine():
    t = truth("similarity", mirrored=True)
    u = np.linspace(0, 1000, 8)
    src = np.column_stack([u, 0.5 * u + 5.0])  # collinear: only a forced-handedness similarity
    cmp = compare_models(src, t.apply(src), models=["similarity", "affine"], mirror=True)
    assert cmp.recommended == "similarity"
    assert "collinear" in cmp.skipped["affine"]
    with pytest.raises(DegenerateGeometryError, match="no model could be fitted"):
        compare_models(src, t.apply(src), models=["affine", "projective"])


# ------------------------------------------------------------------ result object
def test_to_dict_has_the_cli_keys_and_is_json():
    rng = np.random.default_rng(20)
    src, dst = noisy_pairs(truth("similarity", mirrored=True), 0.002, rng)
    d = fit(src, dst).to_dict()
    keys = {"model", "matrix", "scale", "theta_deg", "x", "y", "mirrored", "rms", "max"}
    assert keys | {"n_points", "n_rejected", "sigma"} <= set(d)
    assert np.asarray(d["matrix"]).shape == (3, 3)
    assert {"x", "y", "theta_deg", "scale"} <= set(d["sigma"])
    json.dumps(d, allow_nan=False)


def test_summary_shows_parameters_with_sigma():
    rng = np.random.default_rng(21)
    src, dst = noisy_pairs(truth("similarity", mirrored=True), 0.002, rng)
    dst[0] += 1.0
    text = fit(src, dst, ransac=0.05).summary()
    assert "±" in text and "mirrored" in text and "rejected = pairs [0]" in text


def test_frame_names_come_from_the_keywords():
    src = grid(3)
    r = fit(src, src * 2.0, source="camera", target="tool")
    assert (r.transform.target, r.transform.source) == ("tool", "camera")


def test_residuals_are_target_minus_mapped_source():
    rng = np.random.default_rng(22)
    src, dst = noisy_pairs(truth("affine", mirrored=False), 0.01, rng)
    r = fit(src, dst, "affine")
    np.testing.assert_allclose(r.residuals, dst - r.transform.apply(src))
    assert r.rms == pytest.approx(math.sqrt(np.mean(np.sum(r.residuals**2, axis=1))))
    assert r.max == pytest.approx(np.max(r.residual_norms))


def test_normal_equation_refinement_agrees_with_scipy(monkeypatch):
    lsq = importlib.import_module("calib.fit.lsq")  # calib.fit the attribute is the function
    proj = importlib.import_module("calib.fit.models.projective")

    rng = np.random.default_rng(23)
    t = truth("projective", mirrored=True)
    src = rng.uniform([0, 0], FOV, (3000, 2))
    dst = t.apply(src) + rng.normal(0, 0.005, src.shape)
    for model in ("projective", "anisotropic"):
        monkeypatch.setattr(lsq, "_LARGE_N", 20_000)
        monkeypatch.setattr(proj, "_PROJ_LM_N", 20_000)
        scipy_fit = fit(src, dst, model)
        monkeypatch.setattr(lsq, "_LARGE_N", 100)
        monkeypatch.setattr(proj, "_PROJ_LM_N", 0)
        normal_fit = fit(src, dst, model)
        assert fov_error(scipy_fit.transform, normal_fit.transform) < 1e-6


@pytest.mark.parametrize("model", ["projective", "anisotropic"])
def test_normal_equation_lm_gives_scipys_weighted_fit_and_covariance(monkeypatch, model):
    """The hand-written LM (used above 20 000 pairs) against least_squares, with weights."""
    lsq = importlib.import_module("calib.fit.lsq")  # calib.fit the attribute is the function
    proj = importlib.import_module("calib.fit.models.projective")
    rng = np.random.default_rng(25)
    t = truth(model, mirrored=True)
    src = rng.uniform([0, 0], FOV, (3000, 2))
    dst = t.apply(src) + rng.normal(0, 0.005, src.shape)
    w = rng.uniform(0.5, 2.0, len(src))
    monkeypatch.setattr(lsq, "_LARGE_N", 20_000)
    monkeypatch.setattr(proj, "_PROJ_LM_N", 20_000)
    ref = fit(src, dst, model, weights=w)
    monkeypatch.setattr(lsq, "_LARGE_N", 100)
    monkeypatch.setattr(proj, "_PROJ_LM_N", 0)
    ours = fit(src, dst, model, weights=w)
    assert fov_error(ref.transform, ours.transform) < 1e-6
    assert ours.sigma0 == pytest.approx(ref.sigma0, rel=1e-9)
    scale = np.sqrt(np.outer(np.diag(ref.cov), np.diag(ref.cov)))
    np.testing.assert_allclose(ours.cov / scale, ref.cov / scale, atol=1e-6)


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("model", MODELS)
def test_too_few_pairs_names_the_model_and_the_minimum(model):
    n = MIN_PAIRS[model] - 1
    kw = {"scale": 1.0} if model == "rigid_scale" else {}
    with pytest.raises(InsufficientDataError, match=rf"{model}.*at least {MIN_PAIRS[model]}"):
        fit(grid()[:n], grid()[:n], model, **kw)


def test_two_pairs_cannot_tell_the_handedness():
    src = grid()[[0, 35]]
    with pytest.raises(InsufficientDataError, match="mirror='auto' needs at least 3 pairs"):
        fit(src, src * 0.02)
    r = fit(src, src * 0.02, mirror=False)
    assert r.params["scale"] == pytest.approx(0.02) and r.dof == 0


def test_coincident_points_are_degenerate():
    src = np.tile([[100.0, 200.0]], (5, 1))
    with pytest.raises(DegenerateGeometryError, match="coincident"):
        fit(src, src + 1.0)


def test_coincident_targets_are_degenerate():
    with pytest.raises(DegenerateGeometryError, match="target points are coincident"):
        fit(grid(3), np.zeros((9, 2)), "affine")


@pytest.mark.parametrize("model", ["anisotropic", "affine", "projective"])
def test_collinear_points_are_degenerate_for_models_needing_area(model):
    src = np.column_stack([np.arange(6.0), 2.0 * np.arange(6.0) + 1.0])
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        fit(src, src, model)


def test_collinear_points_cannot_tell_the_handedness():
    src = np.column_stack([np.arange(6.0), np.zeros(6)])
    with pytest.raises(DegenerateGeometryError, match="handedness"):
        fit(src, src)
    assert fit(src, src, mirror=False).rms < 1e-12


def test_three_collinear_of_four_is_degenerate_for_a_homography():
    src = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    with pytest.raises(DegenerateGeometryError, match="homography"):
        fit(src, src, "projective")


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_points_are_rejected_naming_the_row(bad):
    src = grid(3)
    dst = src.copy()
    dst[4, 1] = bad
    msg = r"target points contain NaN or inf at row\(s\) \[4\]"
    with pytest.raises(InvalidInputError, match=msg):
        fit(src, dst)


def test_different_lengths_are_rejected():
    with pytest.raises(InvalidInputError, match="9 source vs 8 target"):
        fit(grid(3), grid(3)[:8])


@pytest.mark.parametrize("bad", [[[1.0, 2.0], [3.0]], [["1", "x"], ["2", "3"]], None])
def test_ragged_or_non_numeric_points_are_invalid_input(bad):
    with pytest.raises(InvalidInputError, match="source points must"):
        fit(bad, [[1.0, 2.0], [3.0, 4.0]])


def test_wrong_shape_is_rejected():
    with pytest.raises(InvalidInputError, match=r"source points must have shape"):
        fit(np.zeros((5, 3)), np.zeros((5, 2)))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"model": "perspective"}, "unknown model 'perspective'"),
        ({"mirror": "yes"}, "mirror must be"),
        ({"model": "rigid_scale"}, "needs the known scale"),
        ({"model": "similarity", "scale": 0.02}, "only used by model 'rigid_scale'"),
        ({"model": "rigid_scale", "scale": -1.0}, "positive"),
        ({"loss": "l1"}, "unknown loss"),
        ({"ransac": -1.0}, "ransac threshold must be positive"),
        ({"weights": np.ones(3)}, r"weights must have shape \(9,\)"),
        ({"weights": -np.ones(9)}, "finite and >= 0"),
        ({"weights": np.zeros(9)}, "all zero"),
        ({"weights": ["a"] * 9}, "weights must be numbers"),
        ({"loss": "soft_l1", "f_scale": -1.0}, "f_scale must be a positive number"),
        ({"loss": "huber", "f_scale": float("nan")}, "f_scale must be a positive number"),
    ],
)
def test_bad_options_raise_invalid_input(kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        fit(grid(3), grid(3) * 0.02, **kwargs)


def test_compare_models_for_pixel_to_mm_pairs_leaves_rigid_out():
    rng = np.random.default_rng(7)
    src = rng.uniform(0, 1000, (20, 2))
    t = Transform2D.from_xytheta(5, 6, 1.0, target="stage", source="pixel", scale=0.02,
                                 mirrored=True)
    dst = t.apply(src) + rng.normal(0, 0.001, src.shape)
    assert "rigid" in compare_models(src, dst).results
    cmp = compare_models(src, dst, same_units=False)
    assert "rigid" not in cmp.results and [r["model"] for r in cmp.rows][0] == "similarity"
