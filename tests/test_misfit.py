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
