"""``similarity`` [x, y, θ, λ]: rigid plus one scale (the usual camera-to-stage map)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib.fit.models._handed import ProcrustesModel


@dataclass(frozen=True)
class Similarity(ProcrustesModel):
    name = "similarity"
    param_names = ("x", "y", "theta", "scale")
    param_units = ("{t}", "{t}", "rad", "{t}/{s}")
    min_pairs = 2
    reason = "similarity: no significant aspect ratio, shear or tilt"

    def scales(self, p: NDArray[np.float64]) -> tuple[float, float]:
        return p[3], p[3]

    def _scale_columns(self, jac, c, s, my, u, v) -> None:  # noqa: ANN001
        mv = my * v
        jac[3, 0] = c * u - s * mv
        jac[3, 1] = s * u + c * mv
