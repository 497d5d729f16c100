"""Rotation-centre (circle) fit against known circles."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.circle import fit_circle
from calib.errors import DegenerateGeometryError, InsufficientDataError, InvalidInputError

CENTER = np.array([153.2, 87.6])
RADIUS = 12.5


def arc(start_deg: float, span_deg: float, n: int, sigma: float, seed: int = 0) -> np.ndarray:
    """n points over span_deg degrees (the last one short of the end, like stage steps)."""
    rng = np.random.default_rng(seed)
    a = np.radians(start_deg + span_deg * np.arange(n) / (n - 1))
    pts = CENTER + RADIUS * np.column_stack([np.cos(a), np.sin(a)])
    return pts + rng.normal(0.0, sigma, pts.shape)


@pytest.mark.parametrize("span", [360.0 * 11 / 12, 180.0, 90.0])
def test_recovers_centre_and_radius_within_their_sigma(span):
    c = fit_circle(arc(20.0, span, 12, 0.002))
    assert np.all(np.abs(c.center - CENTER) < 5 * c.sigma_center)
    assert abs(c.radius - RADIUS) < 5 * c.sigma_radius
    assert c.inliers.all() and c.warnings == []
    assert c.arc_deg == pytest.approx(span, abs=0.1)
    assert 0.001 < c.rms < 0.003


def test_exact_points_give_the_exact_circle():
    c = fit_circle(arc(-40.0, 200.0, 7, 0.0))
    np.testing.assert_allclose(c.center, CENTER, atol=1e-9)
    assert c.radius == pytest.approx(RADIUS, abs=1e-9)


def test_sigma_matches_monte_carlo_scatter():
    est, pred = [], []
    for seed in range(300):
        c = fit_circle(arc(0.0, 120.0, 10, 0.003, seed=seed))
        est.append([*c.center, c.radius])
        pred.append([*c.sigma_center, c.sigma_radius])
    ratio = np.std(est, axis=0, ddof=1) / np.mean(pred, axis=0)
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio


def test_rejects_a_gross_outlier_automatically():
    pts = arc(0.0, 300.0, 15, 0.002)
    pts[6] += [0.4, -0.3]
    c = fit_circle(pts)
    assert c.rejected.tolist() == [6]
    assert np.all(np.abs(c.center - CENTER) < 5 * c.sigma_center)
    assert any("rejected 1 of 15" in w for w in c.warnings)


def test_explicit_outlier_threshold_is_applied():
    pts = arc(0.0, 300.0, 15, 0.002)
    pts[[2, 9]] += [[0.05, 0.0], [0.0, -0.5]]
    assert fit_circle(pts, outlier_threshold=0.02).rejected.tolist() == [2, 9]
    assert fit_circle(pts, outlier_threshold=1.0).rejected.tolist() == []


def test_short_arc_is_warned_about_and_has_large_sigma():
    short = fit_circle(arc(10.0, 15.0, 10, 0.002))
    long = fit_circle(arc(10.0, 180.0, 10, 0.002))
    assert any("arc of only 14." in w for w in short.warnings)
    assert short.sigma_center.max() > 20 * long.sigma_center.max()


def test_three_points_fit_exactly_with_unknown_sigma():
    c = fit_circle(arc(0.0, 90.0, 3, 0.0))
    assert c.radius == pytest.approx(RADIUS)
    assert math.isnan(c.sigma_radius)
    assert any("exactly" in w for w in c.warnings)


def test_too_few_points_raise():
    with pytest.raises(InsufficientDataError, match="at least 3 points, got 2"):
        fit_circle(arc(0.0, 90.0, 2, 0.0))


def test_collinear_points_raise():
    pts = np.column_stack([np.linspace(0, 10, 8), np.linspace(5, 25, 8)])
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        fit_circle(pts)


def test_coincident_points_raise():
    with pytest.raises(DegenerateGeometryError, match="coincident"):
        fit_circle(np.tile(CENTER, (5, 1)))


def test_bad_input_raises():
    with pytest.raises(InvalidInputError, match=r"NaN or inf at row\(s\) \[1\]"):
        fit_circle([[0.0, 1.0], [np.nan, 0.0], [1.0, 1.0]])
    with pytest.raises(InvalidInputError, match="shape"):
        fit_circle(np.zeros((4, 3)))
    with pytest.raises(InvalidInputError, match="outlier_threshold"):
        fit_circle(arc(0.0, 90.0, 5, 0.0), outlier_threshold=-1.0)


def test_to_dict_is_json_friendly():
    import json

    d = fit_circle(arc(0.0, 90.0, 3, 0.0)).to_dict()
    json.dumps(d, allow_nan=False)
    assert d["sigma_radius"] is None and d["n_points"] == 3


@settings(max_examples=40, deadline=None)
@given(
    cx=st.floats(-1e3, 1e3),
    cy=st.floats(-1e3, 1e3),
    radius=st.floats(1.0, 500.0),
    start=st.floats(-180.0, 180.0),
    span=st.floats(40.0, 350.0),
    n=st.integers(3, 30),
)
def test_exact_points_on_any_arc_give_the_exact_circle(cx, cy, radius, start, span, n):
    ang = np.radians(start + np.linspace(0.0, span, n))
    pts = np.column_stack([cx + radius * np.cos(ang), cy + radius * np.sin(ang)])
    c = fit_circle(pts)
    tol = 1e-6 * (radius + abs(cx) + abs(cy))
    np.testing.assert_allclose(c.center, [cx, cy], atol=tol)
    assert c.radius == pytest.approx(radius, abs=tol)
    assert c.inliers.all()
