"""Motion segments and planner blocks of the simulated controller (pure data, no I/O)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.motion import Profile

__all__ = ["Block", "Segment", "first_exit"]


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
