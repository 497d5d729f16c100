"""One-sided approach: every measuring point reached by a last move in the same direction.

A belt-driven stage has backlash: after a move that ends in the + direction the carriage
sits ``b/2`` short of its target, after a - move ``b/2`` beyond it. A session that visits
its points in shuffled order then records each position ±b/2 off by the direction it came
from, which no map can fit (30 µm of backlash: 15 µm RMS). Approached from one side, every
point carries the same ``-b/2``: a constant the calibration's translation absorbs (the
returned map is then the map *for moves that approach from that side*, which
:meth:`Approach.to_dict` states in calibration.json).

:func:`pre_position` says where the last move onto a point starts (``overshoot`` before it
against the approach direction, or nowhere when the direct move already approaches from the
right side by at least the overshoot); :func:`check_plan` refuses a plan whose pre-positions
leave the stage limits before anything moves; :func:`approach_signs` recovers the
directions of a recording made without it (the order of its points). Pure functions: the
session's move step (:func:`calib.session.session_procedure`) drives the stage.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import ConfigError

__all__ = ["Approach", "ApproachState", "pre_position", "moved", "check_plan", "for_point",
           "approach_signs", "AXES"]

#: The axes an approach is about, in the order of the tuples below.
AXES = ("x", "y", "theta")


@dataclass(frozen=True)
class Approach:
    """How measuring points are approached.

    Attributes
    ----------
    one_sided : bool
        Every point approached from the same side (False: straight from the last point).
    direction : (int, int, int)
        x, y, θ: +1 = the last move onto a point increases the axis, -1 decreases it.
    overshoot : (float, float, float)
        How far before the point the last move starts: mm, mm, degrees.
    """

    one_sided: bool = True
    direction: tuple[int, int, int] = (1, 1, 1)
    overshoot: tuple[float, float, float] = (0.2, 0.2, 0.5)

    @classmethod
    def from_config(cls, motion: Any) -> Approach:
        """From ``[motion]`` (:class:`calib.motionconfig.MotionConfig`)."""
        sign = {"+": 1, "-": -1}
        return cls(motion.approach == "one_sided",
                   (sign[motion.direction_x], sign[motion.direction_y],
                    sign[motion.direction_theta]),
                   (float(motion.overshoot_mm), float(motion.overshoot_mm),
                    float(motion.overshoot_deg)))

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, default: Approach | None = None) -> Approach:
        """From calibration.json's ``motion.approach`` (:meth:`to_dict`); ``default`` (or
        the one-sided default) when not recorded."""
        if not d:
            return default if default is not None else cls()
        if d.get("mode") != "one_sided":
            return cls(False)
        sign = {"+": 1, "-": -1}
        dirs = d.get("direction") or {}
        o_mm, o_deg = float(d.get("overshoot_mm", 0.2)), float(d.get("overshoot_deg", 0.5))
        return cls(True, tuple(sign.get(dirs.get(a, "+"), 1) for a in AXES),  # type: ignore[arg-type]
                   (o_mm, o_mm, o_deg))

    def to_dict(self) -> dict[str, Any]:
        """What calibration.json and the API say about the moves the map assumes."""
        if not self.one_sided:
            return {"mode": "direct", "text": "points approached straight from the previous "
                    "one (backlash not controlled)"}
        d = {a: "+" if s > 0 else "-" for a, s in zip(AXES, self.direction, strict=True)}
        return {"mode": "one_sided", "direction": d, "overshoot_mm": self.overshoot[0],
                "overshoot_deg": self.overshoot[2],
                "text": (f"valid for moves that end in the {d['x']}x {d['y']}y direction "
                         f"(approach each target from {self.overshoot[0]:g} mm before it, "
                         "as the calibration did)")}


def for_point(approach: Approach, point: Any) -> Approach:
    """The approach of one planned point: the configured one, or reversed on x and y
    (``point.approach == "reverse_xy"``) or on θ (``"reverse_theta"``): the backlash
    points (:mod:`calib.backlash`). Reversing needs the one-sided approach's overshoot, so
    a direct session reverses from it too."""
    how = getattr(point, "approach", None)
    if how is None:
        return approach
    flip = {"reverse_xy": (-1, -1, 1), "reverse_theta": (1, 1, -1)}.get(how)
    if flip is None:
        raise ConfigError(f"point {getattr(point, 'index', '?')}: unknown approach {how!r} "
                          "(expected reverse_xy or reverse_theta)")
    base = approach.direction
    return Approach(True, (base[0] * flip[0], base[1] * flip[1], base[2] * flip[2]),
                    approach.overshoot)


@dataclass
class ApproachState:
    """What the move step knows of the axes: the last commanded position and the direction
    of the last move along each axis (0 = unknown: the start of a run)."""

    last: tuple[float, float, float | None] | None = None
    direction: tuple[int, int, int] = (0, 0, 0)


def pre_position(approach: Approach, state: ApproachState,
                 target: tuple[float, float, float | None],
                 ) -> tuple[float, float, float | None] | None:
    """Where the last move onto ``target`` must start, or None when the straight move from
    the last point already approaches it from the right side on every axis.

    An axis needs no pre-position when it does not move and its last move went the right
    way, or when the straight move goes the right way by at least the overshoot (at least
    the backlash: the play is taken up). Otherwise its pre-position is the overshoot before
    the target against the approach direction.
    """
    if not approach.one_sided:
        return None
    out: list[float | None] = []
    need = False
    for i, t in enumerate(target):
        if t is None:
            out.append(None)
            continue
        want, o = approach.direction[i], approach.overshoot[i]
        last = None if state.last is None else state.last[i]
        if last is not None and (t - last) * want >= o - 1e-12:
            out.append(t)
        elif last is not None and t == last and state.direction[i] == want:
            out.append(t)
        else:
            out.append(t - want * o)
            need = True
    return (out[0], out[1], out[2]) if need else None  # type: ignore[return-value]


def moved(state: ApproachState, start: tuple[float, float, float | None] | None,
          end: tuple[float, float, float | None]) -> ApproachState:
    """The state after a straight move from ``start`` to ``end``."""
    dirs = list(state.direction)
    for i, e in enumerate(end):
        s = None if start is None else start[i]
        if e is None or s is None:
            if start is None:
                dirs[i] = 0
            continue
        if e != s:
            dirs[i] = 1 if e > s else -1
    return ApproachState(end, (dirs[0], dirs[1], dirs[2]))


def check_plan(approach: Approach, points: Sequence[Any], limits: Any) -> None:
    """Refuse, before anything moves, a plan whose pre-positions leave the stage limits.

    Parameters
    ----------
    points : sequence of PlannedPoint
    limits : calib.config.LimitsConfig or alike (``x``, ``y``, ``theta`` ranges)

    Raises
    ------
    ConfigError
        Naming the point, the axis, the limit and what to change.
    """
    rng = (limits.x, limits.y, getattr(limits, "theta", None))
    keys = ("motion.overshoot_mm", "motion.overshoot_mm", "motion.overshoot_deg")
    for p in points:
        approach_p = for_point(approach, p)
        if not approach_p.one_sided:
            continue
        for i, v in enumerate((p.x, p.y, p.theta)):
            if v is None or rng[i] is None:
                continue
            pre = v - approach_p.direction[i] * approach.overshoot[i]
            lo, hi = rng[i]
            if not lo <= pre <= hi:
                side = "below" if approach_p.direction[i] > 0 else "above"
                other = "-" if approach_p.direction[i] > 0 else "+"
                raise ConfigError(
                    f"point {p.index} ({AXES[i]} = {v:g}) lies within {keys[i]} = "
                    f"{approach.overshoot[i]:g} of the stage limit {AXES[i]} "
                    f"[{float(lo):g}, {float(hi):g}]: "
                    f"approaching it from {side} would move to {AXES[i]} = {pre:g}; keep the "
                    f"pattern {approach.overshoot[i]:g} inside the limits, or set "
                    f"motion.direction_{AXES[i]} = \"{other}\"")


def approach_signs(xy: ArrayLike) -> NDArray[np.float64]:
    """The direction (+1, -1) each point was approached from along x and y, from the
    order the points were visited in (straight moves): the sign of the last non-zero step
    of each axis up to that point; 0 for the first point (unknown).

    Parameters
    ----------
    xy : array_like, shape (N, 2)
        Commanded positions in visiting order.
    """
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    out = np.zeros_like(xy)
    last = np.zeros(2)
    for i in range(1, len(xy)):
        step = np.sign(xy[i] - xy[i - 1])
        last = np.where(step != 0, step, last)
        out[i] = last
    return out

