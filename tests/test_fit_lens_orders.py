"""The lens orders (k2, k3, rational): exact fits, model selection of the order by the
marks' corners, and the σ beyond the marks' reach (calib.fit.extrapolate).

Against a ground truth the fits cannot see: pairs and corners from a known OpenCV lens
(k1 = -0.12, k2 = 0.03 and a k3 term, the issue's lenses) and a known plane map.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib.errors import DegenerateGeometryError
from calib.fit import compare_models, fit, refine_with_shape
from calib.fit.compare import default_models
from calib.fit.extrapolate import outside_hull
from calib.fit.models.lens import (
    AUTO_ORDERS,
    LENS_CLASSES,
    lens_candidates,
    lens_model,
    lens_parts,
)
from calib.fit.shape import TEMPLATE
from calib.lens import Lens

SIZE = (1280, 1024)
SCALE = 0.01


def _lens(k3: float, **kw: float) -> Lens:
    return Lens.nominal(SIZE, k1=-0.12, k2=0.03, k3=k3, p1=2e-4, p2=-1e-4, **kw)


def _plane(mirrored: bool = True) -> np.ndarray:
    th = 0.7
    a = SCALE * np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    if mirrored:
        a = a @ np.diag([1.0, -1.0])
    h = np.eye(3)
    h[:2, :2], h[:2, 2] = a, (100.0, 110.0)
    return h


def _apply(h: np.ndarray, p: np.ndarray) -> np.ndarray:
    q = p @ h[:2, :2].T + h[:2, 2]
    return q / (p @ h[2, :2] + h[2, 2])[:, None]


def _sample(lens: Lens, seed: int, *, n: int = 10, fill: float = 0.85, h=None,
            stage: float = 0.001, px: float = 0.01, corner: float = 0.015):
    """(raw centres, stage xy, raw corners (N, 4, 2), the plane map) of a grid of marks."""
    h = _plane() if h is None else h
    rng = np.random.default_rng(seed)
    w, hh = SIZE
    u, v = np.meshgrid(np.linspace((w - 1) / 2 - fill * w / 2, (w - 1) / 2 + fill * w / 2, n),
                       np.linspace((hh - 1) / 2 - fill * hh / 2, (hh - 1) / 2 + fill * hh / 2, n))
    ideal = np.column_stack([u.ravel(), v.ravel()]) + rng.uniform(-3, 3, (n * n, 2))
    xy = _apply(h, ideal) + rng.normal(0, stage, ideal.shape)
    raw = lens.distort(ideal) + rng.normal(0, px, ideal.shape)
    q = lens.distort((ideal[:, None, :] + 100.0 * TEMPLATE[None]).reshape(-1, 2))
    return raw, xy, q.reshape(-1, 4, 2) + rng.normal(0, corner, (n * n, 4, 2)), h


def _whole(n: int = 33, m: int = 27) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(0, SIZE[0] - 1, n), np.linspace(0, SIZE[1] - 1, m))
    return np.column_stack([u.ravel(), v.ravel()])


W = _whole()
_C = np.array([(SIZE[0] - 1) / 2, (SIZE[1] - 1) / 2])
#: The far corners: beyond 90 % of the half diagonal.
FAR = np.hypot(*(W - _C).T) > 0.9 * 0.5 * math.hypot(*SIZE)


def _truth(lens: Lens, h: np.ndarray, raw: np.ndarray) -> np.ndarray:
    return _apply(h, lens.undistort(raw))


# ----------------------------------------------------------------------------- the models
def _order_lens(cls) -> Lens:
    """A lens of the order of a lens model class, off-centre."""
    return _lens(0.03 if "k3" in cls.coeffs else 0.0, cx=651.5, cy=500.5,
                 k4=0.05 if "k4" in cls.coeffs else 0.0)


@pytest.mark.parametrize("cls", LENS_CLASSES, ids=lambda c: c.name)
def test_every_order_fits_exact_pairs_of_its_own_lens_exactly(cls):
    lens = _order_lens(cls)
    h = _plane()
    if cls.base == "projective":
        h = h @ np.array([[1, 0, 0], [0, 1, 0], [2e-5, -1.5e-5, 1.0]])
    raw, xy, _, _ = _sample(lens, 0, h=h, stage=0.0, px=0.0, n=11, fill=0.95)
    model = lens_model(SIZE, base=cls.base, order=cls.order, principal_point=(651.5, 500.5))
    r = fit(raw, xy, model)
    assert r.model == cls.name and type(r._model) is cls
    np.testing.assert_allclose(r.predict(W), _truth(lens, h, W), rtol=0, atol=1e-8)
    fitted = lens_parts(r)[0]
    for k in cls.coeffs:
        assert getattr(fitted, k) == pytest.approx(getattr(lens, k), abs=1e-7), k
        assert k in r.params and k in r.sigma
    # and its Jacobian is the map's derivative (the covariance and predict_sigma use it)
    model, p = r._model, r._p
    j = model.jacobian(p, raw[:5])
    for k in range(p.size):
        step = 1e-5 * max(abs(p[k]), 1e-3)
        e = np.zeros(p.size)
        e[k] = step
        fd = (model.predict(p + e, raw[:5]) - model.predict(p - e, raw[:5])) / (2 * step)
        np.testing.assert_allclose(j[:, :, k], fd, rtol=1e-4, atol=1e-9)


def test_a_rational_fit_with_a_pole_in_the_image_is_refused():
    # from the centres of a k3 lens, k4 runs along its valley with k1 to a pole near r = 0.55
    raw, xy, _, _ = _sample(_lens(0.03), 1)
    with pytest.raises(DegenerateGeometryError, match="pole"):
        fit(raw, xy, lens_model(SIZE, base="similarity", order="rational"))


def test_the_comparison_has_the_k3_models_and_rarely_a_k3_on_the_centres_alone():
    raw, xy, _, _ = _sample(_lens(0.03), 2)
    models = [*default_models(len(raw), False, None), *lens_candidates(SIZE)]
    c = compare_models(raw, xy, models, same_units=False, ransac=0.05)
    names = [r["model"] for r in c.rows]
    assert {"lens_similarity", "lens", "lens_similarity_k3", "lens_k3"} <= set(names)
    assert not any("rational" in n for n in names)  # the corners' order only
    assert c.recommended.startswith("lens_similarity")


# ----------------------------------------------------------------------------- the order
@pytest.mark.parametrize("k3", [-0.05, 0.03])
def test_the_corners_choose_k3_for_a_k3_lens_and_the_image_corners_come_right(k3):
    lens = _lens(k3, cx=659.5, cy=501.5)  # the principal point 20 px off
    raw, xy, q, h = _sample(lens, 3)
    r = fit(raw, xy, lens_model(SIZE, base="similarity"))
    plain = refine_with_shape(r, q)
    chosen = refine_with_shape(r, q, orders=("k2", "k3"))
    assert chosen.model == "lens_similarity_k3", chosen.shape["orders"]
    rows = {o["order"]: o for o in chosen.shape["orders"]}
    assert rows["k2"]["delta_bic"] > 10 and rows["k3"]["delta_bic"] == 0.0
    assert chosen.shape["order"] == "k3"
    truth = _truth(lens, h, W)
    far_k2 = np.max(np.hypot(*(plain.predict(W) - truth).T)[FAR])
    far_k3 = np.max(np.hypot(*(chosen.predict(W) - truth).T)[FAR])
    assert far_k2 > 0.004 and far_k3 < 0.25 * far_k2  # mm: µm-sized error at the corners
    assert lens_parts(chosen)[0].k3 == pytest.approx(k3, abs=0.01)


def test_without_k3_the_corners_keep_the_simpler_order_and_it_is_the_rival():
    lens = _lens(0.0)
    raw, xy, q, _ = _sample(lens, 4)
    r = fit(raw, xy, lens_model(SIZE, base="similarity"))
    chosen = refine_with_shape(r, q, orders=AUTO_ORDERS)
    assert chosen.model == "lens_similarity"
    # the order above a rejected one is not fitted: no rational without a k3
    assert [o["order"] for o in chosen.shape["orders"]] == ["k2", "k3"]
    assert [rv.model for rv, _ in chosen.rivals] == ["lens_similarity_k3"]
    assert all(0.0 < d <= 10.0 for _, d in chosen.rivals)


# ----------------------------------------------------------------------------- σ beyond
def test_once_k3_is_chosen_the_rational_order_is_fitted_as_its_rival():
    lens = _lens(0.05)
    raw, xy, q, _ = _sample(lens, 7)
    r = fit(raw, xy, lens_model(SIZE, base="similarity"))
    chosen = refine_with_shape(r, q, orders=AUTO_ORDERS)
    assert [o["order"] for o in chosen.shape["orders"]] == ["k2", "k3", "rational"]
    assert chosen.model == "lens_similarity_k3"
    assert [rv.model for rv, _ in chosen.rivals] == ["lens_similarity_rational"]
    data, model, out = chosen.predict_sigma_parts(W)
    assert np.all(chosen.predict_sigma(W)[FAR] >= data[FAR]) and model[FAR].max() > 0


def test_outside_hull_of_a_convex_polygon_either_winding():
    sq = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    pts = np.array([[5.0, 5.0], [0.0, 5.0], [10.0, 10.0], [-0.1, 5.0], [5.0, 10.2], [20, 20]])
    expect = [False, False, False, True, True, True]
    assert outside_hull(sq, pts).tolist() == expect
    assert outside_hull(sq[::-1], pts).tolist() == expect
    assert outside_hull(None, pts).all()


def test_inside_the_reach_the_sigma_is_the_covariances_and_beyond_it_grows():
    lens = _lens(0.0)
    raw, xy, q, _ = _sample(lens, 5, n=6, fill=0.6)
    r = fit(raw, xy, lens_model(SIZE, base="similarity"))
    j = refine_with_shape(r, q, orders=("k2", "k3"))
    assert j.rivals
    data, model, out = j.predict_sigma_parts(W)
    sig = j.predict_sigma(W)
    assert out.any() and not out.all()
    np.testing.assert_array_equal(sig[~out], data[~out])  # not inflated where data exist
    assert np.all(sig[out] >= data[out]) and np.median(sig[FAR] / data[FAR]) > 2.0
    assert (j.extrapolated(W) == out).all()
    assert not j.extrapolated(raw[j.inliers]).any()  # the marks are inside their reach


def test_a_plain_fit_has_no_rivals_and_its_sigma_is_the_covariances():
    raw, xy, _, _ = _sample(_lens(0.03), 6)
    r = fit(raw, xy, lens_model(SIZE, base="similarity"))
    c = r.predict_cov(W)
    assert r.rivals == ()
    np.testing.assert_allclose(r.predict_sigma(W), np.sqrt(c[:, 0, 0] + c[:, 1, 1]))


@pytest.mark.slow
def test_the_predicted_sigma_at_the_far_corners_covers_the_true_error():
    """The issue's target: over k3 lenses (up to ±0.05), the principal point 20 px off,
    mirrored and not, a tangential-dominant lens and sparse patterns, predicted σ at the
    far corners ≥ 0.7× the true error RMS there — per case, over seeds."""
    cases = [
        (_lens(0.05, cx=659.5, cy=501.5), True, 10, 0.85),
        (_lens(-0.03), False, 10, 0.85),
        (_lens(0.01, cx=619.5, cy=521.5), True, 10, 0.85),
        (Lens.nominal(SIZE, k1=-0.02, k2=0.005, k3=0.02, p1=2e-3, p2=-1.5e-3), False, 10, 0.85),
        (_lens(0.05, cx=659.5, cy=501.5), True, 6, 0.6),  # sparse
        (_lens(-0.03), False, 5, 0.7),  # sparse
    ]
    for lens, mirrored, n, fill in cases:
        err2, sig2 = [], []
        for seed in range(6):
            raw, xy, q, h = _sample(lens, 100 + seed, n=n, fill=fill, h=_plane(mirrored))
            models = [*default_models(len(raw), False, None), *lens_candidates(SIZE)]
            c = compare_models(raw, xy, models, same_units=False, ransac=0.05)
            j = refine_with_shape(c.results[c.recommended], q, orders=AUTO_ORDERS)
            e = np.hypot(*(j.predict(W) - _truth(lens, h, W)).T)[FAR]
            err2.append(np.mean(e**2))
            sig2.append(np.mean(j.predict_sigma(W)[FAR] ** 2))
            assert j.extrapolated(W)[FAR].all()
        ratio = math.sqrt(np.mean(sig2) / np.mean(err2))
        assert ratio >= 0.7, (lens.describe(), n, fill, ratio)
