"""Motion segments and planner blocks of the simulated controller (pure data, no I/O)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.motion import Profile

__all__ = ["Block", "Segment", "first_exit", "backlash_of", "take_up_play"]


@dataclass
class Block:
    kind: str  # "move" | "dwell"
    target: np.ndarray  # machine coordinates
    feed: float  # mm/min, inf for G0
    line: str
    dwell_s: float = 0.0


@dataclass
class Segment:
    id: int
    kind: str  # "move" | "home" | "hold" | "dwell"
    t_start: float
    start: np.ndarray
    delta: np.ndarray
    profile: Profile
    loss: np.ndarray  # true - reported offset accrued over the segment
    block: Block | None

    def frac(self, t: float) -> float:
        if self.profile.length <= 0.0:
            return 1.0 if t >= self.t_start + self.profile.duration else 0.0
        return self.profile.distance_at(t - self.t_start) / self.profile.length

    def pos(self, t: float) -> np.ndarray:
        return self.start + self.delta * self.frac(t)

    @property
    def t_end(self) -> float:
        return self.t_start + self.profile.duration


def first_exit(p0: np.ndarray, p1: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float | None:
    """First fraction s in [0, 1] at which p0 + s (p1 - p0) leaves the box [lo, hi]."""
    d = p1 - p0
    s_best = None
    for i in range(len(p0)):
        if p1[i] > hi[i] and d[i] > 0:
            s = max(0.0, (hi[i] - p0[i]) / d[i])
        elif p1[i] < lo[i] and d[i] < 0:
            s = max(0.0, (lo[i] - p0[i]) / d[i])
        else:
            continue
        s_best = s if s_best is None else min(s_best, s)
    return s_best


def backlash_of(faults: Any, axes: str) -> np.ndarray:
    """Each axis's play from :class:`~drivers.sim.faults.Faults` (X, Y mm; A, B, C degrees;
    Z none)."""
    per = {"X": faults.backlash_x_mm, "Y": faults.backlash_y_mm}
    return np.array([per.get(a, faults.backlash_theta_deg if a in "ABC" else 0.0)
                     for a in axes], dtype=np.float64)


def take_up_play(start: np.ndarray, play: np.ndarray, target: np.ndarray,
                 backlash: np.ndarray) -> np.ndarray:
    """The play (true - commanded) after a move from ``start`` to ``target`` (commanded).

    The carriage follows the drive only once the play is taken up (``c = clamp(c, p - b/2,
    p + b/2)``, the play operator; each axis moves monotonically in a straight move, so the
    end state is exact): it ends ``b/2`` behind the target along the move's direction on
    every axis that moved at least ``b`` against its last direction (less on a shorter
    reversal), unchanged on an axis that kept its direction.
    """
    half = 0.5 * np.asarray(backlash, dtype=np.float64)
    return np.clip(start + play - target, -half, half)
