"""``[motion]``: how a session moves onto its measuring points (backlash, settling).

A table of its own (beside :mod:`calib.config`'s) with the same schema helpers
(:mod:`calib.configschema`); the moves themselves are :mod:`calib.approach`.
"""

from __future__ import annotations

from dataclasses import dataclass

from calib.configschema import _f

__all__ = ["MotionConfig"]

_DIRECTIONS = ("+", "-")


@dataclass(frozen=True)
class MotionConfig:
    """``[motion]``: the one-sided approach that makes backlash the same at every point,
    the backlash measurement, and settling by sight."""

    approach: str = _f(
        "one_sided: every measuring point is approached from the same side on each axis (the "
        "last move starts motion.overshoot_mm before the point and moves in motion.direction_*), "
        "so the stage's backlash is the same at every point and the fit absorbs it; direct: "
        "straight from the previous point (each point then carries ±b/2 of backlash by the "
        "direction it came from)", "one_sided", choices=("one_sided", "direct"))
    direction_x: str = _f("one_sided: direction of the last move along x onto every point "
                          "(\"+\" = increasing x)", "+", choices=_DIRECTIONS)
    direction_y: str = _f("one_sided: direction of the last move along y", "+",
                          choices=_DIRECTIONS)
    direction_theta: str = _f("one_sided: direction of the last move along θ", "+",
                              choices=_DIRECTIONS)
    overshoot_mm: float = _f("one_sided: the last move onto a point starts this far before it "
                             "on x and y; must exceed the stage's backlash", 0.2, unit="mm",
                             lo=0.0, lo_open=True, hi=10.0)
    overshoot_deg: float = _f("one_sided: the same on θ", 0.5, unit="deg", lo=0.0,
                              lo_open=True, hi=30.0)
    backlash_points: int = _f(
        "points approached against motion.direction_* after the grid, to measure each axis's "
        "backlash with its 1σ (calibration.json motion.backlash; with θ points one more at "
        "θ = 0 for θ's); 0 = not measured", 3, lo=0, hi=50)
    settle: str = _f(
        "sight: after each move the camera captures until the mark is stable "
        "(motion.settle_consecutive frame-to-frame steps within 4√2 × the detection noise), "
        "at most motion.settle_cap_s, else stage.settle_s as the fallback; fixed: wait "
        "stage.settle_s after every move", "sight", choices=("sight", "fixed"))
    settle_cap_s: float = _f("sight: the longest wait by sight before the fixed settle takes "
                             "over", 1.0, unit="s", lo=0.0, lo_open=True, hi=60.0)
    settle_consecutive: int = _f("sight: frame-to-frame steps that must all be within the "
                                 "threshold", 2, lo=1, hi=20)
