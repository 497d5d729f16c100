"""Backlash in the simulated controller: the true position lags when an axis reverses,
reports show the commanded position."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.errors import StageConfigError
from drivers.sim import Faults, SimController
from drivers.sim.segments import take_up_play


class ManualClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _sim(**faults: float) -> tuple[SimController, ManualClock]:
    clock = ManualClock()
    s = SimController(clock=clock, homing=False, faults=Faults(**faults))
    s.connect()
    s.host_read(1 << 16, 0.0)
    return s, clock


def _go(sim: SimController, clock: ManualClock, line: str) -> None:
    sim.host_write(line.encode() + b"\n")
    sim.host_read(1 << 16, 0.0)
    clock.t += 30.0
    sim.host_read(1 << 16, 0.0)


def test_the_true_position_lags_by_half_the_play_along_the_last_direction() -> None:
    sim, clock = _sim(backlash_x_mm=0.03, backlash_y_mm=0.05, backlash_theta_deg=0.04)
    _go(sim, clock, "G1 X10 Y10 A5 F3000")  # + on every axis
    assert sim.reported_position == (10.0, 10.0, 5.0)
    assert sim.true_position == pytest.approx((9.985, 9.975, 4.98))
    _go(sim, clock, "G1 X5 Y5 A1")  # - on every axis
    assert sim.reported_position == (5.0, 5.0, 1.0)
    assert sim.true_position == pytest.approx((5.015, 5.025, 1.02))


def test_the_same_point_approached_from_both_sides_differs_by_the_play() -> None:
    sim, clock = _sim(backlash_x_mm=0.03, backlash_y_mm=0.05)
    _go(sim, clock, "G1 X9 Y20 F3000")
    _go(sim, clock, "G1 X10 Y20")
    from_below = np.array(sim.true_position[:2])
    _go(sim, clock, "G1 X11 Y21")
    _go(sim, clock, "G1 X10 Y20")
    from_above = np.array(sim.true_position[:2])
    assert from_above - from_below == pytest.approx([0.03, 0.05])


def test_a_move_in_the_same_direction_keeps_the_lag_and_one_axis_alone_keeps_the_other() -> None:
    sim, clock = _sim(backlash_x_mm=0.04, backlash_y_mm=0.04)
    _go(sim, clock, "G1 X10 Y10 F3000")
    _go(sim, clock, "G1 X12")  # x on, y unmoved
    assert sim.true_position[:2] == pytest.approx((11.98, 9.98))


def test_a_reversal_shorter_than_the_play_does_not_move_the_carriage() -> None:
    sim, clock = _sim(backlash_x_mm=0.05)
    _go(sim, clock, "G1 X10 F3000")
    before = sim.true_position[0]
    _go(sim, clock, "G1 X9.98")  # 20 µm back: inside the 50 µm play
    assert sim.true_position[0] == pytest.approx(before)
    _go(sim, clock, "G1 X9.9")  # beyond it: follows, 25 µm ahead of the command
    assert sim.true_position[0] == pytest.approx(9.925)


def test_backlash_adds_to_the_repeatability_and_homing_clears_it() -> None:
    sim, clock = _sim(backlash_x_mm=0.03, repeatability_mm=0.001, seed=2)
    ends = []
    for i in range(60):
        _go(sim, clock, "G1 X10 Y5 F3000" if i % 2 == 0 else "G1 X12 Y6")
        if i % 2 == 0:
            ends.append(sim.true_position[0])
    err = np.array(ends[1:]) - 10.0  # (the first came from the origin: from below)
    assert ends[0] == pytest.approx(10.0 - 0.015, abs=0.005)
    assert abs(err.mean() - 0.015) < 0.001  # always approached from above: +b/2
    assert 0.0005 < err.std() < 0.0016
    sim.homing_enabled = True
    _go(sim, clock, "$H")
    assert sim.true_position == sim.reported_position == (0.0, 0.0, 0.0)


@settings(max_examples=60, deadline=None)
@given(moves=st.lists(st.floats(-5.0, 5.0), min_size=1, max_size=12),
       b=st.floats(0.0, 0.2))
def test_the_play_never_exceeds_half_the_backlash_and_follows_the_last_long_move(moves, b):
    p, d = np.zeros(1), np.zeros(1)
    for m in moves:
        t = p + m
        d = take_up_play(p, d, t, np.array([b]))
        assert abs(d[0]) <= b / 2 + 1e-12
        if abs(m) >= b and m != 0:
            assert d[0] == pytest.approx(-np.sign(m) * b / 2)
        p = t


@pytest.mark.parametrize("field", ["backlash_x_mm", "backlash_y_mm", "backlash_theta_deg"])
def test_a_negative_backlash_is_refused_naming_the_field(field: str) -> None:
    with pytest.raises(StageConfigError, match=f"faults.{field}"):
        Faults(**{field: -0.01})


def test_ringing_goes_on_through_a_dwell_the_driver_s_g4_sync() -> None:
    """GrblStage confirms arrival with G4 P0: the stage keeps ringing through it."""
    sim, clock = _sim(settle_tau_s=1.0, settle_amplitude_mm=0.02, settle_frequency_hz=0.01,
                      settle_reported=False)
    sim.host_write(b"G1 X10 F3000\nG4 P0\n")
    sim.host_read(1 << 16, 0.0)
    clock.t += 0.5 + 10.0 / 50.0  # the move (accel 1000 mm/s²: ~0.25 s) and a little
    sim.host_read(1 << 16, 0.0)
    assert sim.reported_position[0] == 10.0
    assert sim.true_position[0] - 10.0 > 0.005  # still ringing (cos ≈ 1, e^-0.3 × 20 µm)
