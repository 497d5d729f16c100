"""``rigid`` [x, y, θ]: rotation and translation, λ = 1 (stage to stage, same units)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib.fit.models._handed import ProcrustesModel


@dataclass(frozen=True)
class Rigid(ProcrustesModel):
    name = "rigid"
    param_names = ("x", "y", "theta")
    param_units = ("{t}", "{t}", "rad")
    min_pairs = 2
    scale_fixed = True
    needs_same_units = True
    reason = "rigid: the scale is 1 within the noise"

    def known_scale(self) -> float:
        return 1.0

    def scales(self, p: NDArray[np.float64]) -> tuple[float, float]:
        return 1.0, 1.0
