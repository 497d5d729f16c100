"""The lens models (calib.fit.models.lens): joint fit, covariance, selection, refusals."""

from __future__ import annotations

import numpy as np
import pytest

from calib.errors import DegenerateGeometryError, InsufficientDataError
from calib.fit import compare_models, fit
from calib.fit.models.lens import LensDataError, lens_candidates, lens_model, lens_parts
from calib.lens import Lens
from calib.transform import Transform2D

SIZE = (1280, 1024)
BARREL = Lens.nominal(SIZE, f=1200.0, k1=-0.08, k2=0.02, p1=4e-4, p2=-3e-4)
PINCUSHION = Lens.nominal(SIZE, f=1280.0, k1=0.1, k2=-0.02, p1=-4e-4, p2=5e-4)
NONE = Lens.nominal(SIZE)


def _plane(mirrored: bool = True, tilt: float = 0.0) -> Transform2D:
    t = Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="undistorted",
                                 scale=0.01, mirrored=mirrored)
    m = t.matrix.copy()
    m[2, 0] = tilt
    return Transform2D(m, target="stage", source="undistorted")


def _grid(n: int = 10, fill: float = 0.9) -> np.ndarray:
    w, h = SIZE
    cu, cv = (w - 1) / 2, (h - 1) / 2
    u, v = np.meshgrid(np.linspace(cu - fill * w / 2, cu + fill * w / 2, n),
                       np.linspace(cv - fill * h / 2, cv + fill * h / 2, n))
    return np.column_stack([u.ravel(), v.ravel()])


def _whole_image(n: int = 25) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(0, SIZE[0] - 1, n), np.linspace(0, SIZE[1] - 1, n))
    return np.column_stack([u.ravel(), v.ravel()])


def _pairs(lens: Lens, seed: int = 0, *, plane: Transform2D | None = None, n: int = 10,
           fill: float = 0.9, stage_sigma: float = 0.001, px_sigma: float = 0.01):
    plane = _plane() if plane is None else plane
    rng = np.random.default_rng(seed)
    uv = _grid(n, fill)
    xy = plane.apply(lens.undistort(uv)) + rng.normal(0, stage_sigma, uv.shape)
    return uv + rng.normal(0, px_sigma, uv.shape), xy, plane


def _truth(lens: Lens, plane: Transform2D, uv: np.ndarray) -> np.ndarray:
    return plane.apply(lens.undistort(uv))


@pytest.mark.parametrize("base", ["similarity", "projective"])
@pytest.mark.parametrize("mirrored", [True, False])
def test_exact_pairs_give_the_exact_map_over_the_whole_image(base, mirrored):
    uv, xy, plane = _pairs(BARREL, plane=_plane(mirrored), stage_sigma=0, px_sigma=0)
    r = fit(uv, xy, lens_model(SIZE, base=base))
    w = _whole_image()
    np.testing.assert_allclose(r.predict(w), _truth(BARREL, plane, w), rtol=0, atol=1e-9)
    assert r.mirrored is mirrored and r.transform is None
    lens, m = lens_parts(r)
    # the coefficients are those of the true lens in the nominal-focal-length gauge
    s = 1280.0 / 1200.0
    assert lens.k1 == pytest.approx(BARREL.k1 * s**2, rel=1e-6)
    assert lens.p1 == pytest.approx(BARREL.p1 * s, rel=1e-6)
    pred = Transform2D(m, target="stage", source="undistorted").apply(lens.undistort(w))
    np.testing.assert_allclose(pred, r.predict(w), atol=1e-12)
    for k in ("k1", "k2", "p1", "p2", "x", "y", "theta_deg", "scale"):
        assert k in r.params and k in r.sigma


@pytest.mark.parametrize("lens", [BARREL, PINCUSHION], ids=["barrel", "pincushion"])
def test_noisy_fit_is_near_the_truth_and_its_sigma_is_honest(lens):
    w = _whole_image(9)
    z = []
    for seed in range(20):
        uv, xy, plane = _pairs(lens, seed)
        r = fit(uv, xy, lens_model(SIZE, base="similarity"))
        err = r.predict(w) - _truth(lens, plane, w)
        cov = r.predict_cov(w)
        z.append(np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err))
        assert np.max(np.hypot(*err.T)) < 0.004  # mm: the 1 µm stage noise, extrapolated
    # Mahalanobis² over 20 seeds: χ²(2) has mean 2
    assert 1.4 < float(np.mean(z)) < 2.8


@pytest.mark.parametrize("order", ["k2", "k3"])
@pytest.mark.parametrize("base", ["similarity", "projective"])
def test_jacobian_matches_finite_differences(base, order):
    uv, xy, _ = _pairs(PINCUSHION, 3)
    r = fit(uv, xy, lens_model(SIZE, base=base, order=order))
    model, p = r._model, r._p
    j = model.jacobian(p, uv[:7])
    for k in range(p.size):
        h = 1e-5 * max(abs(p[k]), 1e-3)
        e = np.zeros(p.size)
        e[k] = h
        fd = (model.predict(p + e, uv[:7]) - model.predict(p - e, uv[:7])) / (2 * h)
        np.testing.assert_allclose(j[:, :, k], fd, rtol=1e-4, atol=1e-9)


def _recommended(lens: Lens, seed: int, **kw) -> str:
    uv, xy, _ = _pairs(lens, seed, **kw)
    models = ["similarity", "anisotropic", "affine", "projective", *lens_candidates(SIZE)]
    return compare_models(uv, xy, models, same_units=False).recommended


def test_auto_picks_a_lens_model_when_the_data_need_it():
    mild = Lens.nominal(SIZE, k1=-0.01)  # 2.6 px at the corners
    assert all(_recommended(mild, s).startswith("lens") for s in range(5))
    assert _recommended(BARREL, 0) == "lens_similarity"
    assert _recommended(BARREL, 0, plane=_plane(tilt=3e-6)) == "lens"


def test_auto_rarely_picks_a_lens_without_distortion():
    picks = [_recommended(NONE, s) for s in range(60)]
    assert sum(p.startswith("lens") for p in picks) <= 3  # ≤ 5 %


def test_ransac_rejects_a_misdetection_but_keeps_the_distorted_corners():
    uv, xy, plane = _pairs(BARREL, 4)
    xy[17] += [0.3, -0.2]
    r = fit(uv, xy, lens_model(SIZE, base="similarity"), ransac=0.05)
    assert r.rejected.tolist() == [17]
    models = ["similarity", "projective", *lens_candidates(SIZE)]
    c = compare_models(uv, xy, models, same_units=False, ransac=0.05)
    assert c.recommended.startswith("lens")
    assert c.results[c.recommended].rejected.tolist() == [17]


def test_too_few_points_or_too_small_a_field_is_refused_naming_it():
    uv, xy, _ = _pairs(BARREL, 0, n=3)
    with pytest.raises(LensDataError, match="at least 12 points.*got 9"):
        fit(uv, xy, lens_model(SIZE, base="similarity"))
    uv, xy, _ = _pairs(BARREL, 0, fill=0.3)
    with pytest.raises(InsufficientDataError, match="reach only .* image corners"):
        fit(uv, xy, lens_model(SIZE))
    with pytest.raises(InsufficientDataError, match="needs the image size"):
        fit(*_pairs(BARREL, 0)[:2], "lens")
    # in a comparison a lens model that cannot be fitted is skipped with the reason
    c = compare_models(*_pairs(BARREL, 0, fill=0.3)[:2], ["similarity", *lens_candidates(SIZE)],
                       same_units=False)
    assert "reach only" in c.skipped["lens"]


def test_a_lens_beyond_the_model_is_refused_not_extrapolated():
    wild = Lens.nominal(SIZE, f=700.0, k1=-0.3, k2=0.05)  # ~20 % at the corners
    uv, xy, _ = _pairs(wild, 0, fill=0.98)
    with pytest.raises(DegenerateGeometryError, match="run away"):
        fit(uv, xy, lens_model(SIZE, base="similarity"))
