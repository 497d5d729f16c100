"""The whole-field plan of the cell's camera steps (calib.pnp.plan): pure functions."""

from __future__ import annotations

import numpy as np
import pytest

from calib.pnp.plan import SEEDS, field_grid_px, field_target

SIZE = (640, 480)


def _camera(xy):
    """An affine head camera over a fixed mark: head position -> the mark's pixel."""
    lin = np.array([[49.0, 3.0], [2.0, -51.0]])  # px/mm: ~20 µm/px, mirrored, turned
    return (np.asarray(xy, float) - [60.0, 50.0]) @ lin.T + [319.5, 239.5]


def _corners(uv, side=100.0):
    return np.asarray(uv) + side * np.array([[-.5, -.5], [.5, -.5], [.5, .5], [-.5, .5]])


def test_the_grid_covers_the_fill_rectangle_nearest_the_centre_first():
    uv = field_grid_px(SIZE, (50.0, 50.0), 100.0, 4, 0.9)
    assert len(uv) == 16
    r = np.hypot(*(uv - [319.5, 239.5]).T)
    assert np.all(np.diff(r) >= -1e-9)  # centre outwards
    # the marks' outlines span 90 % of each side, centred
    for axis, n in ((0, 640), (1, 480)):
        outline = (uv[:, axis].min() - 50, uv[:, axis].max() + 50)
        assert outline[1] - outline[0] == pytest.approx(0.9 * n)
        assert np.mean(outline) == pytest.approx((n - 1) / 2)


def test_seeds_step_a_quarter_image_and_the_grid_lands_where_planned():
    first = np.array([60.0, 50.0])
    c0 = _corners(_camera(first))
    seen_xy = [first]
    for k in range(1, SEEDS):  # a quarter of the image's short side, from the mark's size
        xy = field_target(k, np.zeros((0, 2)), np.zeros((0, 2)), first, SIZE, c0, 2.0, 4, 0.9)
        step = xy - first
        assert np.count_nonzero(step) == 1 and step.max() == pytest.approx(0.25 * 480 * 2 / 100)
        seen_xy.append(xy)
    want = field_grid_px(SIZE, (50.0, 50.0), 100.0, 4, 0.9)
    for k in range(SEEDS, SEEDS + 16):
        xy = field_target(k, _camera(np.array(seen_xy)), np.array(seen_xy), first, SIZE, c0,
                          2.0, 4, 0.9)
        np.testing.assert_allclose(_camera(xy), want[k - SEEDS], atol=1e-6)
        seen_xy.append(xy)


def test_no_target_without_the_first_mark_or_two_directions():
    first = np.array([60.0, 50.0])
    assert field_target(1, np.zeros((0, 2)), np.zeros((0, 2)), first, SIZE, None, 2.0, 4,
                        0.9) is None
    xy = np.array([[60.0, 50.0], [61.0, 50.0], [62.0, 50.0]])  # one direction only
    assert field_target(SEEDS, _camera(xy), xy, first, SIZE, _corners(_camera(first)), 2.0,
                        4, 0.9) is None
