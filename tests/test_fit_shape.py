"""calib.fit.shape.refine_with_shape: the lens fit refined with the marks' corners.

Against a ground truth the fit cannot see: synthetic pairs and corners from a known
lens and plane map (the mark a rigid square in target coordinates, the stage's error
moving the whole mark, corner noise on the detector side), compared with a reference
given the true lens.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.errors import InvalidInputError
from calib.fit import fit, refine_with_shape
from calib.fit.models.lens import lens_model, lens_parts
from calib.fit.shape import TEMPLATE
from calib.lens import Lens

SIZE = (1280, 1024)
SCALE = 0.01  # mm/px
# the issue's lens at the nominal focal length (the fitted coefficients' convention)
LENS = Lens.nominal(SIZE, k1=-0.09, k2=0.025, p1=4e-4, p2=-3e-4)
# its principal point 15 px off the image centre, where the lens models fix it
LENS_PP = Lens.nominal(SIZE, k1=-0.09, k2=0.025, p1=4e-4, p2=-3e-4, cx=650.5, cy=500.5)
STAGE = 0.001  # mm, 1σ per axis
CORNER = 0.015  # px, 1σ per axis


def _rot(th: float) -> np.ndarray:
    return np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])


def _grid(n: int = 10, fill: float = 0.85) -> np.ndarray:
    w, h = SIZE
    cu, cv = (w - 1) / 2, (h - 1) / 2
    u, v = np.meshgrid(np.linspace(cu - fill * w / 2, cu + fill * w / 2, n),
                       np.linspace(cv - fill * h / 2, cv + fill * h / 2, n))
    return np.column_stack([u.ravel(), v.ravel()])


def _whole() -> np.ndarray:
    u, v = np.meshgrid(np.linspace(0, SIZE[0] - 1, 17), np.linspace(0, SIZE[1] - 1, 13))
    return np.column_stack([u.ravel(), v.ravel()])


class Cell:
    """A known plane map (similarity, or a homography with a small tilt) and lens."""

    def __init__(self, *, mirrored: bool = False, tilt: bool = False, lens: Lens = LENS,
                 theta: float = 0.7) -> None:
        a = _rot(theta) * SCALE
        if mirrored:
            a = a @ np.diag([1.0, -1.0])
        h = np.eye(3)
        h[:2, :2] = a
        h[:2, 2] = (100.0, 110.0)
        if tilt:
            h = h @ np.array([[1, 0, 0], [0, 1, 0], [2e-5, -1.5e-5, 1.0]])
        self.h, self.hinv, self.lens = h, np.linalg.inv(h), lens

    @staticmethod
    def _apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
        x = pts @ m[:2, :2].T + m[:2, 2]
        return x / (pts @ m[2, :2] + m[2, 2])[:, None]

    def truth(self, raw: np.ndarray) -> np.ndarray:
        return self._apply(self.h, self.lens.undistort(raw))

    def raw(self, target: np.ndarray) -> np.ndarray:
        return self.lens.distort(self._apply(self.hinv, target))

    def sample(self, rng: np.random.Generator, *, marks: np.ndarray | None = None,
               stage: float = STAGE, corner: float = CORNER, n: int = 10):
        """(centres px, stage xy, corners px (N, 4, 2)); ``marks``: each point's M (N, 2, 2)."""
        ideal = _grid(n) + rng.uniform(-3, 3, (n * n, 2))
        xy_true = self._apply(self.h, ideal)
        m = np.broadcast_to(_rot(0.3) * 1.0, (len(ideal), 2, 2)) if marks is None else marks
        cs = xy_true[:, None, :] + np.einsum("kb,iab->ika", TEMPLATE, m)
        corners = self.raw(cs.reshape(-1, 2)).reshape(-1, 4, 2)
        corners = corners + rng.normal(0, corner, corners.shape)
        # the detector's centre: the diagonals' intersection, about half the corner noise
        centres = self.lens.distort(ideal) + rng.normal(0, corner / 2, ideal.shape)
        xy = xy_true + rng.normal(0, stage, xy_true.shape)
        return centres, xy, corners

    def map_error_um(self, predict, raw: np.ndarray | None = None) -> float:
        raw = _whole() if raw is None else raw
        e = np.hypot(*(predict(raw) - self.truth(raw)).T) * 1000.0
        return float(np.sqrt(np.mean(e * e)))

    def reference(self, centres: np.ndarray, xy: np.ndarray, model: str) -> float:
        """Map error of the fit that is given the true lens (closed form on ideal px)."""
        ref = fit(self.lens.undistort(centres), xy, model)
        return self.map_error_um(lambda q: ref.predict(self.lens.undistort(q)))


def _ratios(cell: Cell, base: str, seeds: range, ref_model: str, **kw):
    out = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        c, xy, q = cell.sample(rng, **kw)
        r = fit(c, xy, lens_model(SIZE, base=base))
        j = refine_with_shape(r, q)
        ref = cell.reference(c, xy, ref_model)
        out.append((cell.map_error_um(j.predict) / ref, cell.map_error_um(r.predict) / ref))
    return np.array(out)


# ----------------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("base,tilt,mirrored,ref_model,limit", [
    ("similarity", False, False, "similarity", 1.3),
    ("similarity", False, True, "similarity", 1.3),
    ("projective", True, False, "projective", 1.3),
    ("projective", True, True, "projective", 1.3),
])
def test_map_error_within_1_3x_of_the_true_lens_reference(base, tilt, mirrored, ref_model,
                                                          limit):
    cell = Cell(mirrored=mirrored, tilt=tilt)
    # print anisotropy and a mirrored mark in M: the template's M is free
    marks = np.broadcast_to(_rot(-0.4) @ np.diag([1.01, -0.98]), (100, 2, 2))
    r = _ratios(cell, base, range(6), ref_model, marks=marks)
    joint, centres = np.median(r, axis=0)
    assert joint <= limit, (joint, centres)
    assert joint < 0.8 * centres  # the corners are what buys it


def test_the_principal_point_is_fitted_with_the_corners():
    cell = Cell(lens=LENS_PP)
    r = _ratios(cell, "similarity", range(6), "similarity")
    joint, centres = np.median(r, axis=0)
    assert joint <= 1.3 and centres > 1.8, (joint, centres)
    c, xy, q = cell.sample(np.random.default_rng(21))
    j = refine_with_shape(fit(c, xy, lens_model(SIZE, base="similarity")), q)
    sh = j.shape
    assert sh["principal_point_fitted"] and sh["principal_point_note"] is None
    z = (np.array(sh["principal_point"]) - (650.5, 500.5)) / sh["principal_point_sigma"]
    assert np.all(np.abs(z) < 4) and max(sh["principal_point_sigma"]) < 3.0
    lens, _ = lens_parts(j)
    assert (lens.cx, lens.cy) == tuple(sh["principal_point"])


def test_a_weak_lens_keeps_the_principal_point_fixed():
    cell = Cell(lens=Lens.nominal(SIZE, k1=-0.004))
    c, xy, q = cell.sample(np.random.default_rng(4))
    r = fit(c, xy, lens_model(SIZE, base="similarity"))
    j = refine_with_shape(r, q)
    sh = j.shape
    assert not sh["principal_point_fitted"] and sh["principal_point_sigma"] is None
    assert "principal point not determined well enough" in sh["principal_point_note"]
    assert sh["principal_point"] == [639.5, 511.5] and j._model == r._model
    assert cell.map_error_um(j.predict) < 1.3 * cell.reference(c, xy, "similarity")


def test_the_result_is_a_lens_result_of_the_same_model():
    cell = Cell()
    c, xy, q = cell.sample(np.random.default_rng(3))
    r = fit(c, xy, lens_model(SIZE, base="similarity"), source="pixel", target="stage")
    j = refine_with_shape(r, q)
    assert j is not r and j.model == r.model and type(j._model) is type(r._model)
    assert j._model.principal_point == tuple(j.shape["principal_point"])
    assert j.source == "pixel" and j.target == "stage"
    assert np.array_equal(j.inliers, r.inliers)
    np.testing.assert_allclose(j.residuals, xy - j.predict(c))
    assert j.cov.shape == r.cov.shape
    lens, plane = lens_parts(j)
    assert abs(lens.k1 - LENS.k1) < abs(lens_parts(r)[0].k1 - LENS.k1) + 3 * j.sigma["k1"]
    sh = j.shape
    assert sh["n_points"] == 100 and sh["n_corner_points"] == 100 and sh["n_groups"] == 1
    assert sh["corner_sigma_px"] == pytest.approx(CORNER, rel=0.15)
    assert sh["stage_sigma"] == pytest.approx(STAGE, rel=0.2)
    assert sh["mark_size"][0] == pytest.approx(1.0, rel=1e-3)
    assert not [w for w in j.warnings if "shape" in w]
    d = json.loads(json.dumps(j.to_dict()))
    assert d["shape"]["n_corner_points"] == 100
    assert "corners of 100 marks" in j.summary(target_unit="mm", source_unit="px")
    assert "shape" not in r.to_dict() and r.shape is None


# ----------------------------------------------------------------------------- honest 1σ
@pytest.mark.parametrize("base,tilt,lens", [("similarity", False, LENS),
                                            ("projective", True, LENS),
                                            ("similarity", False, LENS_PP)])
def test_sigma_is_honest_over_seeds(base, tilt, lens):
    cell = Cell(tilt=tilt, lens=lens)
    z_coef, z_map = [], []
    probe = np.array([[0.0, 0.0], [1279.0, 1023.0], [640.0, 100.0], [300.0, 800.0]])
    for seed in range(100):
        c, xy, q = cell.sample(np.random.default_rng(1000 + seed))
        j = refine_with_shape(fit(c, xy, lens_model(SIZE, base=base)), q)
        # p1, p2 are those of the fitted principal point (they absorb its shift): the
        # radial terms are comparable with the truth's, and the map is
        z_coef += [(j.params[k] - getattr(lens, k)) / j.sigma[k] for k in ("k1", "k2")]
        err = np.hypot(*(j.predict(probe) - cell.truth(probe)).T)
        z_map += list(err / j.predict_sigma(probe))  # radial: E[z²] = 1
    rms_c = float(np.sqrt(np.mean(np.square(z_coef))))
    rms_m = float(np.sqrt(np.mean(np.square(z_map))))
    assert 0.75 <= rms_c <= 1.3, rms_c
    assert 0.75 <= rms_m <= 1.3, rms_m


# ----------------------------------------------------------------------------- the data
def test_ransac_rejected_points_are_left_out():
    cell = Cell(mirrored=True)
    rng = np.random.default_rng(5)
    c, xy, q = cell.sample(rng)
    bad = [7, 42, 77]
    xy[bad] += 0.2  # 20 px off: rejected
    q[bad] += rng.normal(0, 5.0, (3, 4, 2))  # and their corners garbage
    r = fit(c, xy, lens_model(SIZE, base="similarity"), ransac=0.02)
    assert sorted(r.rejected.tolist()) == bad
    j = refine_with_shape(r, q)
    assert sorted(j.rejected.tolist()) == bad
    assert j.shape["n_points"] == 97 and j.shape["n_corner_points"] == 97
    assert j.shape["corner_outliers"] == []
    assert j.shape["corner_sigma_px"] < 0.02
    ref = cell.reference(np.delete(c, bad, 0), np.delete(xy, bad, 0), "similarity")
    assert cell.map_error_um(j.predict) < 1.6 * ref


def test_nan_corner_rows_contribute_their_centre_only():
    cell = Cell()
    rng = np.random.default_rng(8)
    c, xy, q = cell.sample(rng)
    q[::3] = np.nan
    r = fit(c, xy, lens_model(SIZE, base="similarity"))
    j = refine_with_shape(r, q)
    assert j.shape["n_points"] == 100 and j.shape["n_corner_points"] == 66
    assert cell.map_error_um(j.predict) < cell.map_error_um(r.predict)


def test_corners_of_a_misdetected_mark_are_dropped():
    cell = Cell()
    rng = np.random.default_rng(9)
    c, xy, q = cell.sample(rng)
    q[12, 2] += (0.8, -0.5)  # one corner off by a pixel
    j = refine_with_shape(fit(c, xy, lens_model(SIZE, base="similarity")), q)
    assert j.shape["corner_outliers"] == [12]
    assert j.shape["n_corner_points"] == 99
    assert any("point(s) [12]" in w for w in j.warnings)
    assert j.shape["corner_sigma_px"] < 0.02


def test_two_orientation_groups():
    cell = Cell()
    rng = np.random.default_rng(11)
    groups = np.arange(100) % 2
    m0, m1 = _rot(0.3), _rot(0.3 + math.pi / 2) @ np.diag([1.0, 1.02])
    marks = np.where(groups[:, None, None] == 0, m0, m1)
    c, xy, q = cell.sample(rng, marks=marks)
    r = fit(c, xy, lens_model(SIZE, base="similarity"))
    j = refine_with_shape(r, q, groups=groups * 5 + 1)
    assert j.shape["n_groups"] == 2 and j.shape["groups"] == [1, 6]
    np.testing.assert_allclose(j.shape["mark_matrix"][1], m1, atol=2e-3)
    assert j.shape["corner_sigma_px"] < 0.02
    assert cell.map_error_um(j.predict) < 0.8 * cell.map_error_um(r.predict)
    # mixed in one group the square does not fit: said, not silently used
    one = refine_with_shape(r, q)
    assert any("template does not fit" in w for w in one.warnings)


def test_uniform_weights_change_nothing():
    cell = Cell()
    c, xy, q = cell.sample(np.random.default_rng(13))
    a = refine_with_shape(fit(c, xy, lens_model(SIZE, base="similarity")), q)
    b = refine_with_shape(fit(c, xy, lens_model(SIZE, base="similarity"),
                              weights=np.full(100, 4.0)), q)
    np.testing.assert_allclose(b._p, a._p, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(b.cov, a.cov, rtol=1e-5, atol=1e-20)
    assert b.shape["stage_sigma"] == pytest.approx(2.0 * a.shape["stage_sigma"], rel=1e-6)


def test_a_group_whose_corners_are_all_dropped():
    cell = Cell()
    rng = np.random.default_rng(3)
    c, xy, q = cell.sample(rng)
    groups = np.zeros(100, dtype=int)
    groups[[5, 50, 95]] = 1
    q[[5, 50, 95]] += rng.normal(0, 3.0, (3, 4, 2))
    r = fit(c, xy, lens_model(SIZE, base="similarity"))
    j = refine_with_shape(r, q, groups=groups)
    assert j.shape["corner_outliers"] == [5, 50, 95] and j.shape["n_corner_points"] == 97
    assert np.all(np.isfinite(j.cov)) and np.isnan(j.shape["mark_size"][1])
    assert json.loads(json.dumps(j.to_dict()))["shape"]["mark_size"][1] is None
    assert cell.map_error_um(j.predict) < 0.8 * cell.map_error_um(r.predict)


# ----------------------------------------------------------------------------- exact data
@settings(max_examples=12, deadline=None)
@given(k1=st.floats(-0.1, 0.1), k2=st.floats(-0.02, 0.02), p1=st.floats(-5e-4, 5e-4),
       p2=st.floats(-5e-4, 5e-4), theta=st.floats(-3.0, 3.0), mirrored=st.booleans(),
       seed=st.integers(0, 2**16))
def test_exact_corners_recover_the_lens(k1, k2, p1, p2, theta, mirrored, seed):
    lens = Lens.nominal(SIZE, k1=k1, k2=k2, p1=p1, p2=p2)
    cell = Cell(lens=lens, mirrored=mirrored, theta=theta)
    c, xy, q = cell.sample(np.random.default_rng(seed), corner=0.0, stage=STAGE, n=7)
    j = refine_with_shape(fit(c + np.random.default_rng(seed).normal(0, 0.01, c.shape), xy,
                              lens_model(SIZE, base="similarity")), q)
    got = lens_parts(j)[0]
    # exact corners fix the lens whatever the stage noise of the centres: its field, up
    # to a similarity (the plane map's). Not always its coefficients: with the principal
    # point free and k2 = 0 a shift of it and p1, p2 give the same field up to one.
    w = _whole()
    same = fit(got.undistort(w), lens.undistort(w), "similarity")
    assert np.abs(same.residuals).max() < 1e-5  # px (noise-free: convergence only)
    assert same.params["scale"] == pytest.approx(1.0, abs=1e-3)


def test_exact_data_recovers_the_map():
    cell = Cell(tilt=True)
    c, xy, q = cell.sample(np.random.default_rng(2), corner=0.0, stage=0.0)
    c = cell.raw(xy)  # exact centres too
    j = refine_with_shape(fit(c, xy, lens_model(SIZE)), q)
    w = _whole()
    np.testing.assert_allclose(j.predict(w), cell.truth(w), atol=1e-9)


# ----------------------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def lens_fit():
    cell = Cell()
    c, xy, q = cell.sample(np.random.default_rng(0))
    return fit(c, xy, lens_model(SIZE, base="similarity")), q


def test_wrong_shapes_name_what_was_expected(lens_fit):
    r, q = lens_fit
    with pytest.raises(InvalidInputError, match=r"shape \(100, 4, 2\).*got \(100, 8\)"):
        refine_with_shape(r, q.reshape(100, 8))
    with pytest.raises(InvalidInputError, match=r"groups must be integers, shape \(100,\)"):
        refine_with_shape(r, q, groups=np.zeros(99, dtype=int))
    with pytest.raises(InvalidInputError, match="groups must be integers"):
        refine_with_shape(r, q, groups=np.zeros(100))
    bad = q.copy()
    bad[4, 1, 0] = np.nan
    with pytest.raises(InvalidInputError, match=r"point\(s\) \[4\] are partly non-finite"):
        refine_with_shape(r, bad)
    bad[4, 1, 0] = np.inf
    with pytest.raises(InvalidInputError, match="partly non-finite"):
        refine_with_shape(r, bad)


def test_too_few_corner_points_returns_it_unchanged_with_a_warning(lens_fit):
    r, q = lens_fit
    few = np.full_like(q, np.nan)
    few[:5] = q[:5]
    j = refine_with_shape(r, few)
    assert j.shape is None and j is not r
    np.testing.assert_array_equal(j._p, r._p)
    assert any("5 inlier point(s) have corners" in w for w in j.warnings)
    assert not any("corners" in w for w in r.warnings)  # the input is not touched


def test_plane_models_are_returned_unchanged(lens_fit):
    r, q = lens_fit
    plain = fit(r._src, r._dst, "similarity")
    assert refine_with_shape(plain, q) is plain


def test_the_decentring_sigma_is_its_own_when_the_principal_point_is_fitted():
    """p1, p2 trade against the fitted principal point: their quoted σ is the marginal
    one (honest against the truth), not that of the map-equivalent covariance."""
    cell = Cell(lens=LENS_PP)
    z, z_cov = [], []
    for seed in range(40):
        c, xy, q = cell.sample(np.random.default_rng(3000 + seed))
        j = refine_with_shape(fit(c, xy, lens_model(SIZE, base="similarity")), q)
        assert j.shape["principal_point_fitted"]
        assert j.sigma == {**j.sigma, **j.shape["coefficient_sigma"]}
        i = list(j.param_names)
        for k in ("p1", "p2"):
            err = j.params[k] - getattr(LENS_PP, k)
            z.append(err / j.sigma[k])
            z_cov.append(err / np.sqrt(j.cov[i.index(k), i.index(k)]))
    assert 0.7 <= float(np.sqrt(np.mean(np.square(z)))) <= 1.4
    assert float(np.sqrt(np.mean(np.square(z_cov)))) > 4.0  # why cov's σ is not quoted


def test_the_corner_and_stage_sigma_are_right_on_average_over_seeds():
    # a 10 % error in either σ fails: over 12 seeds the mean ratio has a 1σ of ~0.9 %
    # (corners) and ~1.7 % (stage). The corner noise is added in raw pixels; the σ is
    # quoted in the undistorted pixels of the fit, where the barrel lens stretches it
    # (by ~2 % on average over these corners)
    cell = Cell()
    corner, stage = [], []
    for seed in range(12):
        c, xy, q = cell.sample(np.random.default_rng(2000 + seed))
        j = refine_with_shape(fit(c, xy, lens_model(SIZE, base="similarity")), q)
        _, jac, _ = LENS.undistort_jacobian(q.reshape(-1, 2))
        stretch = math.sqrt(float(np.mean(np.einsum("nij,nij->n", jac, jac))) / 2.0)
        corner.append(j.shape["corner_sigma_px"] / (CORNER * stretch))
        stage.append(j.shape["stage_sigma"] / STAGE)
    assert float(np.mean(corner)) == pytest.approx(1.0, abs=0.035), corner
    assert float(np.mean(stage)) == pytest.approx(1.0, abs=0.06), stage
