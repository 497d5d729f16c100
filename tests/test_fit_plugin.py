"""A model written outside calib.fit plugs into every generic estimator.

The test of the package's design: a pure translation, defined here in a dozen
lines, is registered and then fitted plainly, with RANSAC, with leave-one-out,
with predict_sigma and in compare_models — with no change to calib.fit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from calib.errors import InvalidInputError
from calib.fit import (
    MIN_PAIRS,
    Model,
    Solution,
    compare_models,
    fit,
    get_model,
    model_names,
    register_model,
    unregister_model,
)


@dataclass(frozen=True)
class Translation(Model):
    """dst = src + (x, y)."""

    name = "translation"
    param_names = ("x", "y")
    param_units = ("{t}", "{t}")
    min_pairs = 1
    needs_area = False
    linear_in_params = True
    scale_fixed = True
    reason = "translation: a shift explains the pairs"

    def matrix(self, p):
        return np.array([[1.0, 0.0, p[0]], [0.0, 1.0, p[1]], [0.0, 0.0, 1.0]])

    def jacobian(self, p, src):
        jac = np.zeros((src.shape[0], 2, 2))
        jac[:, 0, 0] = jac[:, 1, 1] = 1.0
        return jac

    def solve(self, src, dst, w, mo):
        p = mo.qbar - mo.pbar  # the weighted mean shift is the least-squares optimum
        return Solution(p, self, float(mo.sqq + mo.spp - 2 * np.trace(mo.cross)), closed=True)

    def minimal(self, src, dst):
        shift = dst[0] - src[0]
        return lambda pts: pts + shift


@pytest.fixture
def translation():
    model = register_model(Translation())
    yield model
    unregister_model("translation")


def _pairs(seed=0, n=30, sigma=0.01):
    rng = np.random.default_rng(seed)
    src = rng.uniform(0.0, 100.0, (n, 2))
    return src, src + [3.0, -2.0] + rng.normal(0.0, sigma, src.shape)


def test_registering_makes_the_model_a_name(translation):
    assert "translation" in model_names() and MIN_PAIRS["translation"] == 1
    assert get_model("translation") is translation
    with pytest.raises(InvalidInputError, match="already registered"):
        register_model(Translation())


def test_a_registered_toy_model_fits_with_sigma_from_the_generic_covariance(translation):
    src, dst = _pairs()
    r = fit(src, dst, "translation")
    shift = (dst - src).mean(axis=0)
    assert r.params["x"] == pytest.approx(shift[0]) and r.params["y"] == pytest.approx(shift[1])
    assert r.dof == 2 * len(src) - 2
    s2 = float(np.sum((dst - src - shift) ** 2)) / r.dof
    assert r.sigma0**2 == pytest.approx(s2)
    assert r.sigma["x"] == pytest.approx(math.sqrt(s2 / len(src)))
    assert (r.params["scale"], r.params["theta_deg"], r.sigma["scale"]) == (1.0, 0.0, 0.0)
    # predict_sigma: the same everywhere for a translation, √2 σ0/√n radially
    sig = r.predict_sigma([[0.0, 0.0], [1e4, -1e4]])
    np.testing.assert_allclose(sig, math.sqrt(2 * s2 / len(src)))
    np.testing.assert_allclose(r.predict(src), src + shift)
    assert "translation" in r.summary()


def test_a_toy_model_runs_through_ransac_and_leave_one_out(translation):
    src, dst = _pairs(1)
    dst[[4, 9]] += [1.0, 0.5]
    r = fit(src, dst, "translation", ransac=0.05)
    assert r.rejected.tolist() == [4, 9]
    # leave-one-out against refits without each pair (the hat matrix is exact here)
    keep = np.flatnonzero(r.inliers)
    for i in keep[:5]:
        others = keep[keep != i]
        shift = (dst[others] - src[others]).mean(axis=0)
        assert r.loo_errors[i] == pytest.approx(np.hypot(*(dst[i] - src[i] - shift)))
    assert np.isnan(r.loo_errors[[4, 9]]).all()


def test_compare_models_prefers_the_toy_model_on_translation_data(translation):
    src, dst = _pairs(2)
    cmp = compare_models(src, dst, models=["similarity", "translation", "affine"])
    assert [row["model"] for row in cmp.rows] == ["translation", "similarity", "affine"]
    assert cmp.recommended == "translation"
    assert cmp.reason.startswith("translation: a shift explains the pairs")


def test_an_unregistered_instance_can_be_fitted_directly():
    src, dst = _pairs(3)
    r = fit(src, dst, Translation())
    assert r.model == "translation" and "translation" not in model_names()
