"""Weighted second moments of point pairs: the sums the closed forms are made of."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = ["Moments", "moments", "normaliser"]


@dataclass
class Moments:
    """Weighted sums of a set of pairs, centred at the weighted centroids."""

    wsum: float
    pbar: FloatArray
    qbar: FloatArray
    cpp: FloatArray  # Σ w p_c p_cᵀ (2×2)
    cross: FloatArray  # Σ w p_c q_cᵀ (2×2)
    cqq: FloatArray  # Σ w q_c q_cᵀ (2×2)

    @property
    def spp(self) -> float:
        return float(self.cpp[0, 0] + self.cpp[1, 1])

    @property
    def sqq(self) -> float:
        return float(self.cqq[0, 0] + self.cqq[1, 1])

    def source_raw(self) -> FloatArray:
        """Σ w p̃ p̃ᵀ with p̃ = (1, u, v), uncentred (3×3)."""
        sp = self.wsum * self.pbar
        m = np.empty((3, 3))
        m[0, 0] = self.wsum
        m[0, 1:] = m[1:, 0] = sp
        m[1:, 1:] = self.cpp + self.wsum * np.outer(self.pbar, self.pbar)
        return m


def moments(src: FloatArray, dst: FloatArray, w: FloatArray | None) -> Moments:
    """All second moments in one BLAS call on the (N, 4) centred pairs."""
    x = np.concatenate([src, dst], axis=1)
    if w is None:
        wsum = float(src.shape[0])
        c = np.add.reduce(x, axis=0) / wsum  # x.mean(axis=0), without its overhead
        x -= c
        m = x.T @ x
    else:
        wsum = float(w.sum())
        c = (w @ x) / wsum
        x -= c
        m = (x * w[:, None]).T @ x
    return Moments(wsum, c[:2], c[2:], m[:2, :2], m[:2, 2:], m[2:, 2:])


def normaliser(c: FloatArray, sum_sq: float, wsum: float) -> FloatArray:
    """Hartley normalisation: centroid ``c`` to the origin, RMS distance √2."""
    d2 = sum_sq / wsum
    s = math.sqrt(2.0 / d2) if d2 > 0 else 1.0
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])
