"""calib.misfit: residuals far above the noise, or with a spatial shape, are named."""

from __future__ import annotations

import numpy as np
import pytest

from calib import fit
from calib.lens import Lens
from calib.misfit import check_misfit, point_sigma
from calib.transform import Transform2D

SIZE = (1280, 1024)
TRUTH = Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="pixel",
                                 scale=0.01, mirrored=True)


def _grid(n=9, fill=0.9):
    w, h = SIZE
    u, v = np.meshgrid(np.linspace((w - 1) / 2 - fill * w / 2, (w - 1) / 2 + fill * w / 2, n),
                       np.linspace((h - 1) / 2 - fill * h / 2, (h - 1) / 2 + fill * h / 2, n))
    return np.column_stack([u.ravel(), v.ravel()])


def _pairs(seed, *, lens=None, tilt=0.0, stage_sigma=0.001, px_sigma=0.01):
    rng = np.random.default_rng(seed)
    uv = _grid()
    ideal = uv if lens is None else lens.undistort(uv)
    m = TRUTH.matrix.copy()
    m[2, 0] = tilt
    t = Transform2D(m, target="stage", source="pixel")
    xy = t.apply(ideal) + rng.normal(0, stage_sigma, uv.shape)
    return uv + rng.normal(0, px_sigma, uv.shape), xy


def _check(uv, xy, model="similarity", sigma=0.001):
    r = fit(uv, xy, model)
    s = point_sigma(np.full((len(uv), 2), 0.02), np.full(len(uv), 3), 0.01, sigma)
    return check_misfit(uv, r.residuals, r.transform.matrix[:2, :2], model=model,
                        n_params=len(r.param_names), sigma_mm=s, image_size=SIZE)


def test_a_lens_misfit_is_named_with_its_remedy():
    lens = Lens.nominal(SIZE, k1=0.01 * (1280 / 819.6) ** 2)  # the sim.radial_k1 = 0.01
    rep = _check(*_pairs(0, lens=lens))
    assert not rep.ok and rep.too_large and rep.ratio > 3
    assert rep.suggested_model == "lens"
    assert "residuals grow with radius: lens distortion" in rep.message()
    assert "use model lens" in rep.message()


def test_a_tilt_is_named_projective_and_a_projective_fit_is_then_ok():
    uv, xy = _pairs(1, tilt=2e-6)
    assert "projective" in {s.model for s in _check(uv, xy).structures}
    rep = _check(uv, xy, "affine")
    assert rep.suggested_model == "projective" and "tilted" in rep.message()
    assert _check(uv, xy, "projective").ok


def test_residuals_far_above_the_noise_fail_even_without_a_shape():
    rep = _check(*_pairs(2, stage_sigma=0.005), sigma=0.001)
    assert rep.too_large and not rep.structures and rep.ratio == pytest.approx(5, rel=0.25)
    assert "x what the noise explains" in rep.message()
    assert "no simple spatial pattern" in rep.message()


def test_the_size_test_is_skipped_without_a_repeatability():
    uv, xy = _pairs(3, stage_sigma=0.005)
    r = fit(uv, xy, "similarity")
    rep = check_misfit(uv, r.residuals, r.transform.matrix[:2, :2], model="similarity",
                       n_params=4, sigma_mm=None)
    assert rep.ratio is None and rep.ok


def test_correct_models_pass_nearly_always():
    bad = sum(not _check(*_pairs(seed)).ok for seed in range(100))
    assert bad <= 2
    ratios = [_check(*_pairs(seed)).ratio for seed in range(20)]
    assert 0.85 < float(np.median(ratios)) < 1.15


def test_point_sigma_combines_stage_and_frames():
    s = point_sigma([[0.1, 0.1]], [4], 0.01, 0.001, floor_px=0.0)
    assert s[0] == pytest.approx(np.hypot(0.001, 0.01 * 0.1 / 2))
    s = point_sigma([[0.1, 0.1]], [4], 0.01, 0.0)
    assert s[0] == pytest.approx(0.01 * np.hypot(0.1 / 2, 0.02))
    assert point_sigma([[0.1, 0.1]], [4], 0.01, None) is None


# ------------------------------------------------------------------ thresholds on both sides
def _fit_check(uv, xy, model="similarity", sigma=0.001):
    """The check of a ``model`` fit with a known 1σ per point (no frame scatter term)."""
    r = fit(uv, xy, model)
    return check_misfit(uv, r.residuals, r.transform.matrix[:2, :2], model=model,
                        n_params=len(r.param_names), sigma_mm=np.full(len(uv), sigma),
                        image_size=SIZE)


@pytest.mark.parametrize(("model", "k"), [("similarity", 4), ("affine", 6), ("projective", 8)])
def test_the_residual_degrees_of_freedom_are_2n_minus_the_models_parameters(model, k):
    rng = np.random.default_rng(7)
    uv = _grid(3)  # 9 points: the parameters taken out are a large share of 2n = 18
    xy = TRUTH.apply(uv) + rng.normal(0, 0.001, uv.shape)
    rep = _fit_check(uv, xy, model)
    assert rep.dof == 18 - k and rep.to_dict()["dof"] == 18 - k
    # s0 is normalised by them: s0² · dof is the χ² of the residuals
    r = fit(uv, xy, model).residuals
    assert rep.ratio**2 * rep.dof == pytest.approx(float(np.sum(r * r)) / 0.001**2, rel=1e-9)


def test_s0_is_1_on_average_for_few_points_when_the_noise_is_as_configured():
    # 6 points, similarity: 12 residual components, 8 degrees of freedom; with 2n (or
    # 2n - k ± 1) in the denominator the mean s0² would be 0.67 (0.89, 1.14)
    uv = _grid(3)[[0, 2, 4, 6, 7, 8]]
    s2 = []
    for seed in range(400):
        rng = np.random.default_rng(seed)
        xy = TRUTH.apply(uv) + rng.normal(0, 0.001, uv.shape)
        s2.append(_fit_check(uv, xy).ratio ** 2)
    assert float(np.mean(s2)) == pytest.approx(1.0, abs=0.06)  # 1σ of the mean: 0.025


def test_unequal_pixel_scales_under_a_similarity_are_named_affine_with_the_remedy():
    # a cell whose pixels are 0.3 % taller than wide, fitted as a similarity
    t = Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="pixel",
                                 scale=(0.01, 0.01 * 1.003), mirrored=True)
    rng = np.random.default_rng(3)
    uv = _grid()
    xy = t.apply(uv) + rng.normal(0, 0.001, uv.shape)
    uv = uv + rng.normal(0, 0.01, uv.shape)
    rep = _check(uv, xy)
    assert not rep.ok and rep.suggested_model == "affine"
    assert rep.structures[0].group == "affine" and rep.structures[0].explained > 0.8
    assert "unequal pixel scales or shear" in rep.message() and "use model affine" in rep.message()
    assert _check(uv, xy, "affine").ok and _check(uv, xy, "anisotropic").ok


def _weak_lens_pairs(k1, seed=0, n=15):
    rng = np.random.default_rng(seed)
    uv = _grid(n)
    xy = TRUTH.apply(Lens.nominal(SIZE, k1=k1).undistort(uv)) + rng.normal(0, 0.001, uv.shape)
    return uv, xy


def test_a_significant_structure_that_explains_too_small_a_share_leaves_the_check_ok():
    # 225 points: a radial term explaining ~13 % of the residuals is significant (F-test
    # p ~ 1e-12) but not material (< 25 %); at ~50 % it is named
    small = _fit_check(*_weak_lens_pairs(1.4e-3))
    assert small.ok and small.structures == [] and small.message() == ""
    large = _fit_check(*_weak_lens_pairs(4e-3))
    assert not large.ok and large.suggested_model == "lens" and not large.too_large
    assert 0.3 < large.structures[0].explained < 0.8
    assert "have a spatial structure" in large.message()


def test_stage_noise_1_5x_the_configured_value_is_accepted_2_5x_is_not():
    # between 1 and 2 the χ² test alone would fail the check (p ~ 1e-12 with 81 points):
    # the ratio limit decides
    for seed in range(5):
        rep = _check(*_pairs(seed, stage_sigma=0.0015))
        assert 1.25 < rep.ratio < 1.7 and rep.p_value < 1e-4
        assert rep.ok and not rep.too_large and rep.message() == ""
        rep = _check(*_pairs(seed, stage_sigma=0.0025))
        assert 2.1 < rep.ratio < 2.7 and rep.too_large and not rep.ok
