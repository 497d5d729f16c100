"""Frame-checked transforms: the article's algebra, checked by example and by property."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib import (
    FrameMismatchError,
    InvalidInputError,
    Points,
    Transform2D,
    compose,
)

coord = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
angle = st.floats(-179.9, 179.9, allow_nan=False)
scale = st.floats(1e-3, 1e2, allow_nan=False)
frame_names = st.sampled_from(["a", "b", "c", "d", "pixel", "stage"])


@st.composite
def transforms(draw, target: str = "a", source: str = "b", projective: bool = False):
    lx = draw(scale)
    ly = lx * draw(st.one_of(st.just(1.0), st.floats(0.1, 10.0)))  # realistic anisotropy
    t = Transform2D.from_xytheta(
        draw(coord),
        draw(coord),
        draw(angle),
        target=target,
        source=source,
        scale=(lx, ly),
        mirrored=draw(st.booleans()),
    )
    if projective:
        m = t.matrix.copy()
        m[2, 0] = draw(st.floats(-1e-4, 1e-4)) / lx
        m[2, 1] = draw(st.floats(-1e-4, 1e-4)) / ly
        t = Transform2D(m, target, source)
    return t


points_arrays = st.integers(1, 20).flatmap(
    lambda n: st.lists(st.tuples(coord, coord), min_size=n, max_size=n)
).map(np.array)


def _close(a: np.ndarray, b: np.ndarray, scale_: float = 1.0) -> bool:
    return bool(np.allclose(a, b, atol=1e-7 * max(1.0, scale_), rtol=1e-7))


# ---------------------------------------------------------------- construction
def test_from_xytheta_matches_article_matrix():
    t = Transform2D.from_xytheta(3.0, -2.0, 30.0, target="a", source="b")
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    np.testing.assert_allclose(t.matrix, [[c, -s, 3.0], [s, c, -2.0], [0, 0, 1]])


def test_radians_are_available_with_unit_keyword():
    deg = Transform2D.from_xytheta(1, 2, 90.0, target="a", source="b")
    rad = Transform2D.from_xytheta(1, 2, math.pi / 2, target="a", source="b", unit="rad")
    assert deg.allclose(rad)
    assert rad.theta == pytest.approx(math.pi / 2)


def test_scale_matrix_maps_pixels_to_millimetres():
    mm_T_px = Transform2D.from_scale(0.02, target="mm", source="px")
    np.testing.assert_allclose(mm_T_px.apply([100.0, 50.0]), [2.0, 1.0])
    assert mm_T_px.scale == pytest.approx(0.02)
    aniso = Transform2D.from_scale(0.02, 0.03, target="mm", source="px")
    assert aniso.scale_xy == pytest.approx((0.02, 0.03))


def test_from_matrix_accepts_opencv_2x3():
    t = Transform2D.from_matrix([[1, 0, 5], [0, 1, 6]], target="a", source="b")
    np.testing.assert_allclose(t.translation, [5, 6])


@pytest.mark.parametrize(
    "matrix, match",
    [
        (np.eye(2), "3x3"),
        (np.full((3, 3), np.nan), "NaN"),
        (np.zeros((3, 3)), "singular"),
    ],
)
def test_bad_matrix_is_rejected_with_reason(matrix, match):
    with pytest.raises(InvalidInputError, match=match):
        Transform2D(matrix, "a", "b")


@pytest.mark.parametrize("bad", ["", None, 3])
def test_frame_names_must_be_nonempty_strings(bad):
    with pytest.raises(InvalidInputError, match="frame name"):
        Transform2D(np.eye(3), bad, "b")


def test_bad_angle_unit_is_rejected():
    with pytest.raises(InvalidInputError, match="unit"):
        Transform2D.from_xytheta(0, 0, 1, target="a", source="b", unit="grad")  # type: ignore[arg-type]


# ---------------------------------------------------------------- frames
def test_composition_follows_the_frame_rule():
    a_T_b = Transform2D.from_xytheta(1, 0, 10, target="a", source="b")
    b_T_c = Transform2D.from_xytheta(0, 2, 20, target="b", source="c")
    a_T_c = a_T_b @ b_T_c
    assert (a_T_c.target, a_T_c.source) == ("a", "c")
    assert a_T_c.theta_deg == pytest.approx(30.0)


def test_composition_with_wrong_frames_names_both():
    a_T_b = Transform2D.identity("a", "b")
    c_T_d = Transform2D.identity("c", "d")
    with pytest.raises(FrameMismatchError, match=r"a_T_b @ c_T_d.*'b'.*'c'"):
        a_T_b @ c_T_d


def test_points_in_the_wrong_frame_raise():
    stage_T_pixel = Transform2D.from_scale(0.01, target="stage", source="pixel")
    with pytest.raises(FrameMismatchError, match="frame 'stage'.*'pixel'"):
        stage_T_pixel @ Points([[1.0, 2.0]], "stage")


def test_points_map_to_the_target_frame():
    stage_T_pixel = Transform2D.from_scale(0.01, target="stage", source="pixel")
    out = stage_T_pixel @ Points([[100.0, 200.0], [0.0, 0.0]], "pixel")
    assert out.frame == "stage"
    np.testing.assert_allclose(out.xy, [[1.0, 2.0], [0.0, 0.0]])


def test_raw_arrays_are_refused_by_matmul():
    t = Transform2D.identity("a", "b")
    with pytest.raises(TypeError, match="apply"):
        t @ np.zeros((3, 2))  # type: ignore[operator]


def test_apply_keeps_single_point_shape_and_rejects_bad_shapes():
    t = Transform2D.from_xytheta(1, 2, 0, target="a", source="b")
    assert t.apply([0.0, 0.0]).shape == (2,)
    assert t.apply(np.zeros((5, 2))).shape == (5, 2)
    with pytest.raises(InvalidInputError, match=r"shape \(2,\) or \(N, 2\)"):
        t.apply(np.zeros((5, 3)))
    with pytest.raises(InvalidInputError, match="NaN or inf at row"):
        t.apply([[0.0, np.inf]])


@pytest.mark.parametrize("bad", [[[0.0, 1.0], [2.0]], ["a", "b"], [[0.0, "x"]]])
def test_ragged_or_non_numeric_points_raise_invalid_input(bad):
    t = Transform2D.from_xytheta(1, 2, 0, target="a", source="b")
    with pytest.raises(InvalidInputError, match=r"points must be numbers of shape"):
        t.apply(bad)
    with pytest.raises(InvalidInputError, match=r"points must be numbers of shape"):
        Points(bad, "b")


def test_mirrored_transform_reports_its_rotation_not_a_flip_disguised_as_one():
    t = Transform2D.from_xytheta(0, 0, 30.0, target="stage", source="pixel", mirrored=True)
    assert t.mirrored
    assert t.theta_deg == pytest.approx(30.0)
    # pixel +u maps along the rotated x axis; pixel +v maps against the rotated y axis
    np.testing.assert_allclose(t.apply([1.0, 0.0]), [math.cos(math.pi / 6), 0.5])
    np.testing.assert_allclose(t.apply([0.0, 1.0]), [0.5, -math.cos(math.pi / 6)])


def test_handedness_of_a_homography_is_that_of_its_local_jacobian():
    # tilt row times a large translation flips the sign of the linear block alone
    m = np.array([[0.02, 0.0, 0.0], [0.0, 0.02, -300.0], [0.0, 3e-6, 1.0]])
    t = Transform2D(m, "stage", "pixel")
    tri = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])  # right-handed, near the origin
    def orientation(p):  # z of (b - a) x (c - a)
        (ax, ay), (bx, by), (cx, cy) = p
        return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)

    assert (orientation(t.apply(tri)) < 0) == t.mirrored
    shifted = Transform2D.from_xytheta(0, -312, 0, target="s2", source="stage", scale=0.03) @ t
    assert np.linalg.det(shifted.linear) < 0  # the linear block alone says "mirrored"
    assert orientation(shifted.apply(tri)) > 0 and not shifted.mirrored


def test_compose_chain_and_empty_chain():
    a_T_b = Transform2D.from_xytheta(1, 0, 0, target="a", source="b")
    b_T_c = Transform2D.from_xytheta(1, 0, 0, target="b", source="c")
    assert compose([a_T_b, b_T_c]).x == pytest.approx(2.0)
    with pytest.raises(InvalidInputError):
        compose([])


def test_dict_round_trip():
    t = Transform2D.from_xytheta(1, 2, 3, target="stage", source="pixel", scale=0.02)
    assert Transform2D.from_dict(t.to_dict()) == t
    with pytest.raises(InvalidInputError, match="matrix"):
        Transform2D.from_dict({"target": "a", "source": "b"})


def test_matrix_is_read_only():
    t = Transform2D.identity("a", "b")
    with pytest.raises(ValueError):
        t.matrix[0, 0] = 2.0


# ---------------------------------------------------------------- properties
@given(transforms(projective=True))
def test_transform_times_inverse_is_identity(t):
    ident = t @ t.inverse()
    assert (ident.target, ident.source) == ("a", "a")
    np.testing.assert_allclose(ident.matrix, np.eye(3), atol=1e-8)
    np.testing.assert_allclose(t.inverse().matrix, _normalised(np.linalg.inv(t.matrix)), rtol=1e-8,
                               atol=1e-10 * np.abs(np.linalg.inv(t.matrix)).max())


def _normalised(m: np.ndarray) -> np.ndarray:
    return m / m[2, 2]


@given(transforms("a", "b", True), transforms("b", "c", True), transforms("c", "d", True))
def test_composition_is_associative(ab, bc, cd):
    left = (ab @ bc) @ cd
    right = ab @ (bc @ cd)
    assert (left.target, left.source) == (right.target, right.source) == ("a", "d")
    np.testing.assert_allclose(left.matrix, right.matrix, rtol=1e-9,
                               atol=1e-9 * np.abs(left.matrix).max())


@given(transforms("a", "b"), transforms("b", "c"), transforms("c", "d"))
def test_inverse_of_chain_is_reversed_chain_of_inverses(ab, bc, cd):
    lhs = (ab @ bc @ cd).inverse()
    rhs = cd.inverse() @ bc.inverse() @ ab.inverse()
    assert (lhs.target, lhs.source) == ("d", "a")
    np.testing.assert_allclose(lhs.matrix, rhs.matrix, rtol=1e-7,
                               atol=1e-7 * np.abs(lhs.matrix).max())


@given(transforms(projective=True), points_arrays)
def test_points_round_trip_through_inverse(t, xy):
    back = t.inverse() @ (t @ Points(xy, "b"))
    assert back.frame == "b"
    assert _close(back.xy, xy, np.abs(xy).max())


@given(coord, coord, angle, scale, st.booleans())
def test_parameters_matrix_round_trip(x, y, theta, lam, mirrored):
    t = Transform2D.from_xytheta(x, y, theta, target="a", source="b", scale=lam,
                                 mirrored=mirrored)
    assert t.x == pytest.approx(x, abs=1e-9)
    assert t.y == pytest.approx(y, abs=1e-9)
    assert t.theta_deg == pytest.approx(theta, abs=1e-9)
    assert t.scale == pytest.approx(lam, rel=1e-9)
    assert t.mirrored is mirrored
    p = t.params()
    again = Transform2D.from_xytheta(p["x"], p["y"], p["theta_deg"], target="a", source="b",
                                     scale=(p["scale_x"], p["scale_y"]), mirrored=p["mirrored"])
    np.testing.assert_allclose(again.matrix, t.matrix, atol=1e-9 * max(1, abs(x), abs(y)))


@settings(max_examples=200)
@given(frame_names, frame_names, frame_names, frame_names)
def test_mismatch_always_raises_and_match_never_does(a, b, c, d):
    left = Transform2D.identity(a, b) if a != b else Transform2D.identity(a)
    right = Transform2D.identity(c, d) if c != d else Transform2D.identity(c)
    if b == c:
        out = left @ right
        assert (out.target, out.source) == (a, d)
    else:
        with pytest.raises(FrameMismatchError):
            left @ right
    pts = Points([[1.0, 2.0]], c)
    if b == c:
        assert (left @ pts).frame == a
    else:
        with pytest.raises(FrameMismatchError):
            left @ pts


def test_vectorised_apply_matches_matrix_product_on_a_million_points():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-100, 100, size=(1_000_000, 2))
    t = Transform2D.from_xytheta(3, 4, 25, target="a", source="b", scale=0.5)
    h = np.column_stack([xy, np.ones(len(xy))]) @ t.matrix.T
    np.testing.assert_allclose(t.apply(xy), h[:, :2], atol=1e-9)
