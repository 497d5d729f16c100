"""Pattern planning: grid coverage, visiting order, θ points, round trip."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from calib.config import PatternConfig
from calib.errors import RecordingError
from calib.plan import plan_from_list, plan_points, plan_to_list


def pattern(**kw: object) -> PatternConfig:
    return dataclasses.replace(PatternConfig(x=(10.0, 20.0), y=(5.0, 9.0)), **kw)


def test_grid_covers_the_area_with_nx_times_ny_distinct_points() -> None:
    plan = plan_points(pattern(nx=4, ny=3))
    xy = np.array([(p.x, p.y) for p in plan])
    assert len(plan) == 12 and len({(p.x, p.y) for p in plan}) == 12
    assert xy[:, 0].min() == 10.0 and xy[:, 0].max() == 20.0
    assert xy[:, 1].min() == 5.0 and xy[:, 1].max() == 9.0
    assert sorted(set(xy[:, 0])) == pytest.approx(np.linspace(10, 20, 4))
    assert [p.index for p in plan] == list(range(12))
    assert all(p.kind == "grid" and p.theta is None for p in plan)


def test_unshuffled_grid_is_visited_in_serpentine_order() -> None:
    plan = plan_points(pattern(nx=4, ny=3))
    xy = np.array([(p.x, p.y) for p in plan])
    steps = np.abs(np.diff(xy, axis=0))
    dx, dy = 10.0 / 3, 2.0
    # every step moves to a neighbour: one grid step along exactly one axis
    one_axis = ((np.isclose(steps[:, 0], dx) & np.isclose(steps[:, 1], 0))
                | (np.isclose(steps[:, 0], 0) & np.isclose(steps[:, 1], dy)))
    assert one_axis.all()


def test_shuffle_is_a_seeded_permutation_of_the_grid() -> None:
    a = plan_points(pattern(nx=5, ny=5, shuffle=True, seed=1))
    b = plan_points(pattern(nx=5, ny=5, shuffle=True, seed=1))
    c = plan_points(pattern(nx=5, ny=5, shuffle=True, seed=2))
    grid = plan_points(pattern(nx=5, ny=5))
    assert a == b
    assert [(p.x, p.y) for p in a] != [(p.x, p.y) for p in c]
    assert sorted((p.x, p.y) for p in a) == sorted((p.x, p.y) for p in grid)


def test_theta_points_follow_the_grid_at_the_centre_in_increasing_angle() -> None:
    plan = plan_points(pattern(nx=2, ny=2, theta_deg=[30.0, -30.0, 0.0]), has_theta=True)
    grid, theta = plan[:4], plan[4:]
    assert all(p.kind == "grid" and p.theta == 0.0 for p in grid)
    assert [p.theta for p in theta] == [-30.0, 0.0, 30.0]
    assert all(p.kind == "theta" and (p.x, p.y) == (15.0, 7.0) for p in theta)
    assert [p.index for p in plan] == list(range(7))


def test_theta_points_at_a_configured_position() -> None:
    plan = plan_points(pattern(nx=2, ny=2, theta_deg=[0, 10, 20], theta_xy=(12.0, 6.0)),
                       has_theta=True)
    assert {(p.x, p.y) for p in plan if p.kind == "theta"} == {(12.0, 6.0)}


def test_plan_round_trips_through_json_form() -> None:
    plan = plan_points(pattern(nx=3, ny=2, shuffle=True, theta_deg=[0, 45, 90]), has_theta=True)
    assert plan_from_list(plan_to_list(plan)) == plan


def test_plan_with_indices_out_of_order_is_refused() -> None:
    items = plan_to_list(plan_points(pattern(nx=2, ny=2)))
    items[1], items[2] = items[2], items[1]
    with pytest.raises(RecordingError, match="session.json: point 1 has index 2, expected 1"):
        plan_from_list(items, where="session.json")
    with pytest.raises(RecordingError, match="point 0 is malformed"):
        plan_from_list([{"index": 0}], where="session.json")
