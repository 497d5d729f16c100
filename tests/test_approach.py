"""One-sided approach: the session's moves make backlash the same at every point."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from calib.approach import (
    Approach,
    ApproachState,
    approach_signs,
    check_plan,
    moved,
    pre_position,
)
from calib.errors import ConfigError
from calib.misfit import backlash_split
from calib.plan import PlannedPoint
from calib.recording import Recording
from calib.session import run_session
from tests.test_session import write_config

PLUS = Approach(True, (1, 1, 1), (0.2, 0.2, 0.5))


def test_the_first_point_is_approached_from_the_overshoot_before_it() -> None:
    assert pre_position(PLUS, ApproachState(), (10.0, 5.0, 0.0)) == (9.8, 4.8, -0.5)


def test_a_straight_move_already_from_the_right_side_needs_no_pre_position() -> None:
    state = ApproachState((9.0, 4.0, 0.0), (1, 1, 1))
    assert pre_position(PLUS, state, (10.0, 5.0, 0.0)) is None  # both up by >= 0.2, θ kept


def test_an_axis_moving_back_or_too_little_gets_its_pre_position_the_others_go_straight():
    state = ApproachState((11.0, 4.0, 0.0), (1, 1, 1))
    assert pre_position(PLUS, state, (10.0, 5.0, 0.0)) == (9.8, 5.0, 0.0)
    state = ApproachState((9.9, 4.0, 0.0), (1, 1, 1))  # up by 0.1 < the overshoot
    assert pre_position(PLUS, state, (10.0, 5.0, 0.0)) == (9.8, 5.0, 0.0)


def test_the_minus_direction_approaches_from_above_and_direct_never_pre_positions() -> None:
    minus = Approach(True, (-1, -1, -1), (0.2, 0.2, 0.5))
    assert pre_position(minus, ApproachState(), (10.0, 5.0, None)) == (10.2, 5.2, None)
    assert pre_position(Approach(False), ApproachState(), (10.0, 5.0, 0.0)) is None


def test_the_state_remembers_each_axis_direction() -> None:
    s = moved(ApproachState((10.0, 5.0, 0.0), (1, 1, 1)), (10.0, 5.0, 0.0), (9.0, 5.0, 0.0))
    assert s.direction == (-1, 1, 1) and s.last == (9.0, 5.0, 0.0)


def test_a_point_whose_pre_position_leaves_the_limits_is_refused_naming_the_fix() -> None:
    limits = SimpleNamespace(x=(0.0, 300.0), y=(0.0, 200.0), theta=None)
    check_plan(PLUS, [PlannedPoint(0, "grid", 0.2, 10.0)], limits)
    with pytest.raises(ConfigError, match=r"point 1 \(x = 0.1\) lies within motion.overshoot_mm"
                                          r" = 0.2 of the stage limit x \[0, 300\].*"
                                          r'motion.direction_x = "-"'):
        check_plan(PLUS, [PlannedPoint(0, "grid", 5.0, 10.0), PlannedPoint(1, "grid", 0.1, 9.0)],
                   limits)


def test_approach_signs_follow_the_visiting_order() -> None:
    xy = [(0, 0), (1, 1), (0.5, 1), (0.5, 0)]
    assert approach_signs(xy).tolist() == [[0, 0], [1, 1], [-1, 1], [-1, -1]]


def test_residuals_split_by_direction_are_named_backlash_and_one_direction_is_not() -> None:
    rng = np.random.default_rng(0)
    signs = rng.choice([-1.0, 1.0], size=(40, 2))
    r = rng.normal(0, 0.001, (40, 2))
    found = backlash_split(r + 0.012 * signs, signs)
    assert found is not None and found.group == "backlash"
    assert "24 µm in x, 24 µm in y apart" in found.suggestion
    assert backlash_split(r, signs) is None
    assert backlash_split(r + 0.012, np.ones((40, 2))) is None  # every point the same way


# ------------------------------------------------------------------ the session, end to end
BACKLASH = {"sim.faults.backlash_x_mm": "0.03", "sim.faults.backlash_y_mm": "0.05",
            "sim.faults.backlash_theta_deg": "0.05", "sim.faults.repeatability_mm": "0.001",
            "pattern.nx": "5", "pattern.ny": "5", "motion.backlash_points": "3"}


def test_a_session_on_a_stage_with_backlash_approaches_every_point_from_one_side(
        tmp_path: Path) -> None:
    res = run_session(write_config(tmp_path, **BACKLASH), out=tmp_path / "s", quiet=True)
    data = json.loads(res.calibration_path.read_text())
    assert data["accepted"] and data["misfit"]["ok"]
    assert data["residuals"]["rms_mm"] < 0.003
    # the map is the one for moves approaching from +x +y: the truth shifted by b/2
    assert data["truth"]["map_error_um"]["rms"] < 2.0
    assert data["motion"]["approach"]["mode"] == "one_sided"
    assert data["motion"]["approach"]["direction"] == {"x": "+", "y": "+", "theta": "+"}
    rec = Recording.open(tmp_path / "s")
    grid = [r for r in rec.records.values() if r.kind != "backlash"]
    assert {(r.approach["x"], r.approach["y"]) for r in grid} == {(1, 1)}
    back = [r for r in rec.records.values() if r.kind == "backlash"]
    assert [(r.approach["x"], r.approach["y"]) for r in back[:3]] == [(-1, -1)] * 3
    # the backlash measured against the simulator's own (seeded), within 4σ
    b = data["motion"]["backlash"]
    for axis, true in (("x", 0.03), ("y", 0.05), ("theta", 0.05)):
        assert b[axis]["sigma"] < (0.003 if axis != "theta" else 0.01), b
        assert abs(b[axis]["value"] - true) < 4 * b[axis]["sigma"], (axis, b[axis])
    assert b["x"]["n"] == 3 and b["theta"]["n"] == 1


@pytest.mark.slow
def test_the_same_stage_approached_directly_is_refused_naming_backlash(tmp_path: Path) -> None:
    cfg = write_config(tmp_path, **BACKLASH, **{"motion.approach": '"direct"'})
    from calib.errors import CalibError

    try:
        res = run_session(cfg, out=tmp_path / "s", quiet=True)
        data = json.loads(res.calibration_path.read_text())
    except CalibError:
        data = json.loads((tmp_path / "s" / "calibration.json").read_text())
    assert not data["accepted"]
    failed = " ".join(data["failed_checks"])
    assert "approached from" in failed and "backlash" in failed
    assert data["motion"]["approach"]["mode"] == "direct"


def test_a_backlash_larger_than_the_plan_s_step_or_the_overshoot_is_a_clear_failure() -> None:
    from calib.backlash import backlash_checks, backlash_line

    b = {"x": {"value": 0.8, "sigma": 0.001, "n": 3}, "y": {"value": 0.03, "sigma": 0.001,
                                                             "n": 3}, "theta": None}
    failed = backlash_checks(b, overshoot_mm=0.2, overshoot_deg=0.5, step_mm=0.5)
    assert any("backlash in x (0.8 mm) is larger than motion.overshoot_mm = 0.2" in f
               and "set motion.overshoot_mm above 1.2" in f for f in failed), failed
    assert any("larger than the step of the plan (0.5 mm between neighbouring points)" in f
               for f in failed), failed
    assert not any(" y " in f for f in failed)
    assert backlash_checks({"x": {"value": 0.03}, "y": {"value": 0.05}, "theta": None},
                           overshoot_mm=0.2, overshoot_deg=0.5, step_mm=1.0) == []
    assert backlash_line(b).startswith("backlash (1σ): x 800.0 ± 1.0 µm, y 30.0 ± 1.0 µm")
