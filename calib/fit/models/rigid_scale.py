"""``rigid_scale`` [x, y, θ]: rigid with a known λ (``fit(..., scale=λ)``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib.errors import InvalidInputError
from calib.fit.models._handed import ProcrustesModel


@dataclass(frozen=True)
class RigidScale(ProcrustesModel):
    name = "rigid_scale"
    param_names = ("x", "y", "theta")
    param_units = ("{t}", "{t}", "rad")
    min_pairs = 2
    scale_fixed = True
    compare_by_default = False  # a candidate only when scale= is given
    comparison_baseline = False
    reason = "rigid_scale: the known scale fits within the noise"
    #: The known λ (target units per source unit).
    scale: float | None = None

    def configure(self, *, scale: float | None = None) -> RigidScale:
        if scale is None:
            raise InvalidInputError("model 'rigid_scale' needs the known scale: pass scale=λ")
        if not (np.isfinite(scale) and scale > 0):
            raise InvalidInputError(f"scale must be a positive finite number, got {scale!r}")
        return RigidScale(mirrored=self.mirrored, scale=float(scale))

    def known_scale(self) -> float:
        return float(self.scale)  # type: ignore[arg-type]

    def scales(self, p: NDArray[np.float64]) -> tuple[float, float]:
        return float(self.scale), float(self.scale)  # type: ignore[arg-type]
