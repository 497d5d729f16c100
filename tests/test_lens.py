"""calib.lens against OpenCV (projectPoints, undistortPointsIter) and itself."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from calib.errors import CalibError, InvalidInputError
from calib.lens import PARAMS, Lens, LensError, nominal_focal_px

SIZE = (1280, 1024)
ISSUE_LENS = Lens.nominal(SIZE, f=1200.0, k1=-0.08, k2=0.02, p1=4e-4, p2=-3e-4)


def _grid(size=SIZE, n=21, margin=0.5):
    w, h = size
    u, v = np.meshgrid(np.linspace(-margin, w - 1 + margin, n),
                       np.linspace(-margin, h - 1 + margin, n))
    return np.stack([u.ravel(), v.ravel()], axis=-1)


def _cv_distort(lens: Lens, ideal: np.ndarray) -> np.ndarray:
    k, d = lens.to_opencv()
    n = np.column_stack([(ideal[:, 0] - lens.cx) / lens.fx, (ideal[:, 1] - lens.cy) / lens.fy,
                         np.ones(len(ideal))])
    out, _ = cv2.projectPoints(n, np.zeros(3), np.zeros(3), k, d)
    return out.reshape(-1, 2)


def _cv_undistort(lens: Lens, raw: np.ndarray) -> np.ndarray:
    k, d = lens.to_opencv()
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    out = cv2.undistortPoints(raw.reshape(-1, 1, 2), k, d, None, None, k, crit)
    return out.reshape(-1, 2)


LENSES = [
    ISSUE_LENS,
    Lens.nominal(SIZE, k1=0.1, k2=-0.03, p1=-5e-4, p2=6e-4),              # pincushion
    Lens.nominal(SIZE, k1=-0.1, k2=0.0, k3=0.01, cx=655.0, cy=498.0),      # barrel, off-centre
    Lens(fx=1300.0, fy=1290.0, cx=630.0, cy=520.0, k1=0.05, p1=1e-3),      # non-square pixels
    Lens.nominal(SIZE, k1=-0.2, k2=0.01, k3=-0.003, k4=0.1, k5=-0.02, k6=0.004,  # rational
                 p1=3e-4, p2=-2e-4, cx=648.0, cy=505.0),
]


@pytest.mark.parametrize("lens", LENSES, ids=lambda lens: lens.describe())
def test_distort_equals_cv2_projectpoints(lens):
    ideal = _grid()
    np.testing.assert_allclose(lens.distort(ideal), _cv_distort(lens, ideal), atol=1e-9)


@pytest.mark.parametrize("lens", LENSES, ids=lambda lens: lens.describe())
def test_undistort_agrees_with_cv2_and_is_the_exact_inverse(lens):
    raw = _grid()
    ideal = lens.undistort(raw)
    np.testing.assert_allclose(lens.distort(ideal), raw, atol=1e-9)
    np.testing.assert_allclose(ideal, _cv_undistort(lens, raw), atol=1e-6)
    np.testing.assert_allclose(lens.undistort(lens.distort(_grid())), _grid(), atol=1e-9)


def test_the_issue_lens_moves_the_corners_by_about_24_px():
    assert 15.0 < ISSUE_LENS.displacement_px(SIZE) < 35.0


@st.composite
def lenses(draw):
    f = draw(st.floats(800.0, 2000.0))
    return Lens.nominal(
        SIZE, f=f,
        cx=draw(st.floats(600.0, 680.0)), cy=draw(st.floats(470.0, 550.0)),
        k1=draw(st.floats(-0.12, 0.12)), k2=draw(st.floats(-0.03, 0.03)),
        p1=draw(st.floats(-1e-3, 1e-3)), p2=draw(st.floats(-1e-3, 1e-3)),
        k3=draw(st.floats(-0.005, 0.005)),
        # OpenCV's rational model (half the lenses): the denominator's k4, k5, k6
        **(dict(k4=draw(st.floats(-0.1, 0.1)), k5=draw(st.floats(-0.02, 0.02)),
                k6=draw(st.floats(-0.003, 0.003))) if draw(st.booleans()) else {}),
    )


@settings(max_examples=60, deadline=None)
@given(lens=lenses(), seed=st.integers(0, 2**31 - 1))
def test_round_trip_property(lens, seed):
    # a lens that folds inside the image has no inverse there (test below): not a round trip
    assume(lens.fold_margin(SIZE) > 0.05)
    pts = np.random.default_rng(seed).uniform([-0.5, -0.5], [1279.5, 1023.5], (50, 2))
    np.testing.assert_allclose(lens.distort(lens.undistort(pts)), pts, atol=1e-9)
    np.testing.assert_allclose(lens.undistort(lens.distort(pts)), pts, atol=1e-8)


def test_a_lens_that_folds_inside_the_image_refuses_to_undistort_there():
    # found by the round-trip property: at r = 1.08 f this barrel lens has already turned
    # back (its distorted radius peaks at 1.06 f), so the image corner has no ideal point
    lens = Lens.nominal(SIZE, f=800.0, cx=600.0, cy=470.0, k1=-0.09375, k2=-0.015625)
    assert lens.fold_margin(SIZE) == 0.0
    with pytest.raises(LensError, match="one-to-one"):
        lens.undistort([[1275.9, 1003.9]])
    assert np.isnan(lens.undistort([[1275.9, 1003.9]], strict=False)).all()


@settings(max_examples=40, deadline=None)
@given(lens=lenses(), seed=st.integers(0, 2**31 - 1))
def test_distort_jacobians_match_finite_differences(lens, seed):
    pts = np.random.default_rng(seed).uniform([0, 0], [1279, 1023], (10, 2))
    names = tuple(p for p in PARAMS)
    _, jp, jq = lens.distort_jacobian(pts, names)
    h = 1e-4
    for i in range(2):
        e = np.zeros(2)
        e[i] = h
        fd = (lens.distort(pts + e) - lens.distort(pts - e)) / (2 * h)
        np.testing.assert_allclose(jp[:, :, i], fd, atol=1e-7)
    for j, name in enumerate(names):
        step = 1e-3 if name in ("cx", "cy", "fx", "fy", "f") else 1e-7
        def moved(s, name=name):
            if name == "f":
                return lens.with_coeffs(fx=lens.fx + s, fy=lens.fy + s)
            return lens.with_coeffs(**{name: getattr(lens, name) + s})
        fd = (moved(step).distort(pts) - moved(-step).distort(pts)) / (2 * step)
        np.testing.assert_allclose(jq[:, :, j], fd, rtol=1e-5, atol=1e-5)


def test_undistort_jacobian_matches_finite_differences():
    lens = ISSUE_LENS
    raw = _grid(n=5)
    names = ("k1", "k2", "p1", "p2", "cx", "cy")
    ideal, jr, jq = lens.undistort_jacobian(raw, names)
    np.testing.assert_allclose(ideal, lens.undistort(raw))
    e = np.array([1e-4, 0.0])
    fd = (lens.undistort(raw + e) - lens.undistort(raw - e)) / 2e-4
    np.testing.assert_allclose(jr[:, :, 0], fd, atol=1e-7)
    for j, name in enumerate(names):
        s = 1e-3 if name in ("cx", "cy") else 1e-7
        fd = (lens.with_coeffs(**{name: getattr(lens, name) + s}).undistort(raw)
              - lens.with_coeffs(**{name: getattr(lens, name) - s}).undistort(raw)) / (2 * s)
        np.testing.assert_allclose(jq[:, :, j], fd, rtol=1e-5, atol=1e-4)


def test_opencv_round_trip_of_the_parameters():
    k, d = ISSUE_LENS.to_opencv()
    assert k.shape == (3, 3) and d.shape == (5,)
    assert Lens.from_opencv(k, d) == ISSUE_LENS
    assert Lens.from_opencv(k, d[:4]).k3 == 0.0
    assert Lens.from_opencv(k, np.r_[d, np.zeros(3)]) == ISSUE_LENS
    assert Lens.from_dict(ISSUE_LENS.to_dict()) == ISSUE_LENS
    assert "k4" not in ISSUE_LENS.to_dict()  # a plumb-bob lens is written as before


def test_a_rational_lens_round_trips_through_opencv_and_its_dict():
    rational = LENSES[-1]
    k, d = rational.to_opencv()
    assert d.shape == (8,) and d[5:].tolist() == [0.1, -0.02, 0.004] and rational.is_rational
    assert Lens.from_opencv(k, d) == rational
    assert Lens.from_opencv(k, np.r_[d, np.zeros(4)]) == rational  # 12 with zero prism terms
    assert Lens.from_dict(rational.to_dict()) == rational and "k6" in rational.to_dict()


def test_unsupported_opencv_models_are_refused_by_name():
    k, d = ISSUE_LENS.to_opencv()
    with pytest.raises(InvalidInputError, match="thin-prism"):
        Lens.from_opencv(k, np.r_[d, 0.1, 0.0, 0.0, 1e-3, 0.0, 0.0, 0.0])
    skew = k.copy()
    skew[0, 1] = 0.5
    with pytest.raises(InvalidInputError, match="skew"):
        Lens.from_opencv(skew, d)
    with pytest.raises(InvalidInputError, match="4, 5, 8"):
        Lens.from_opencv(k, d[:3])
    with pytest.raises(InvalidInputError, match="fx"):
        Lens(fx=0.0, fy=1.0, cx=0.0, cy=0.0)
    with pytest.raises(InvalidInputError, match="k1"):
        Lens(fx=1.0, fy=1.0, cx=0.0, cy=0.0, k1=float("nan"))
    with pytest.raises(InvalidInputError, match="s1"):
        Lens.nominal(SIZE, s1=0.1)


def test_a_folding_lens_raises_a_typed_error_instead_of_garbage():
    # k1 = -0.5 at f = 640 px: r(1 + k1 r²) peaks at r = 0.816 (522 px); the image corner
    # (r = 1.28) has no ideal point on the one-to-one branch
    lens = Lens.nominal(SIZE, f=640.0, k1=-0.5)
    with pytest.raises(LensError, match="cannot undistort") as exc:
        lens.undistort([[0.0, 0.0], [639.5, 511.5]])
    assert isinstance(exc.value, CalibError)
    out = lens.undistort([[0.0, 0.0], [639.5, 511.5]], strict=False)
    assert np.isnan(out[0]).all() and np.allclose(out[1], [639.5, 511.5])
    assert lens.fold_margin(SIZE) <= 0.0
    assert ISSUE_LENS.fold_margin(SIZE) > 0.5


def test_identity_lens_and_shapes():
    lens = Lens.nominal(SIZE)
    assert lens.is_identity and lens.fx == nominal_focal_px(SIZE) == 1280.0
    assert (lens.cx, lens.cy) == (639.5, 511.5)
    p = np.array([3.0, 4.0])
    np.testing.assert_array_equal(lens.undistort(p), p)
    assert ISSUE_LENS.distort(p).shape == (2,)
    assert ISSUE_LENS.undistort(np.zeros((3, 4, 2))).shape == (3, 4, 2)
    with pytest.raises(InvalidInputError, match="shape"):
        ISSUE_LENS.distort(np.zeros((3, 3)))
    with pytest.raises(InvalidInputError, match="NaN"):
        ISSUE_LENS.undistort([[np.nan, 0.0]])


def test_a_raw_point_newton_solves_on_the_folded_branch_is_refused():
    # a strong barrel lens (150 px at the corners) that is one-to-one over the image; a
    # raw point 160 px beyond its corner lies past what the lens's one-to-one branch
    # reaches, but Newton converges there on the branch that has folded back (ideal
    # (4419, -1919) px: distort() gives the raw point exactly). No ideal point: refused
    lens = Lens.nominal(SIZE, k1=-0.24, k2=0.011, p1=0.004, p2=0.009)
    assert lens.fold_margin(SIZE) > 0.4
    raw = [[-160.0, 1180.0]]
    with pytest.raises(LensError, match="one-to-one"):
        lens.undistort(raw)
    assert np.isnan(lens.undistort(raw, strict=False)).all()
    inside = _grid(n=9)  # the image itself still undistorts, exactly
    np.testing.assert_allclose(lens.distort(lens.undistort(inside)), inside, atol=1e-8)


def test_a_raw_point_beyond_the_lens_reach_is_refused_not_sent_to_its_outer_branch():
    # past its fold this barrel lens turns up again (k2 > 0) and is one-to-one once more,
    # far out: raw (1260, -400) px, 400 px above the image's top-right corner, has no
    # ideal point on the lens's own branch (it reaches no closer than 42 px), yet Newton
    # converged at (-1195, 3928) px, beyond the image's opposite corner
    lens = Lens.nominal(SIZE, k1=-0.24, k2=0.011, p1=0.004, p2=0.009)
    raw = [[1260.0, -400.0], [-160.0, -400.0]]
    with pytest.raises(LensError, match="one-to-one"):
        lens.undistort(raw)
    assert np.isnan(lens.undistort(raw, strict=False)).all()
    near = np.array([[1400.0, 1200.0], [-200.0, 512.0]])  # beyond the image, in its reach
    np.testing.assert_allclose(lens.distort(lens.undistort(near)), near, atol=1e-8)



def test_the_rational_model_refuses_the_outer_branch_and_keeps_its_reach():
    # the barrel lens above in OpenCV's rational model, its denominator negligible: the
    # same raw points have no ideal point on the lens's own branch and are refused
    lens = Lens.nominal(SIZE, k1=-0.24, k2=0.011, p1=0.004, p2=0.009, k4=1e-7)
    for raw in ([[1260.0, -400.0]], [[-160.0, 1180.0]]):
        with pytest.raises(LensError, match="one-to-one"):
            lens.undistort(raw)
    # a denominator that keeps the profile rising (k4 < 0) where the numerator alone
    # would fold: 2000 px out the lens is still one-to-one, and the point undistorts
    # (it was refused as folded when only k1..k3 were looked at)
    wide = Lens.nominal(SIZE, k1=-0.24, k2=0.011, k4=-0.3)
    far = np.vstack([_grid(n=9), [[2576.27, 84.75], [-1338.98, 677.97]]])
    np.testing.assert_allclose(wide.distort(wide.undistort(far)), far, atol=1e-8)


def test_a_coefficient_at_the_edge_of_floating_point_undistorts_like_zero():
    # hypothesis found k2 = 5e-324 (the smallest subnormal): the fold check divided by it
    tiny = Lens.nominal(SIZE, k1=0.0625, k2=5e-324)
    plain = Lens.nominal(SIZE, k1=0.0625)
    pts = _grid(n=9)
    np.testing.assert_allclose(tiny.undistort(pts), plain.undistort(pts), atol=1e-9)
