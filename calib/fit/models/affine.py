"""``affine`` [x, y, a11, a12, a21, a22]: any linear part (adds shear), exact least squares."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib.errors import DegenerateGeometryError
from calib.fit.model import Hypothesis, Model, Solution
from calib.fit.moments import Moments

FloatArray = NDArray[np.float64]


def affine_closed(mo: Moments) -> FloatArray:
    """Weighted linear least-squares affine parameters [x, y, a11, a12, a21, a22]."""
    try:
        a = np.linalg.solve(mo.cpp, mo.cross).T  # q_c = A p_c
    except np.linalg.LinAlgError:
        raise DegenerateGeometryError(
            "source points are collinear: affine fit impossible"
        ) from None
    t = mo.qbar - a @ mo.pbar
    return np.array([t[0], t[1], a[0, 0], a[0, 1], a[1, 0], a[1, 1]])


def affine_minimal(src: FloatArray, dst: FloatArray) -> Hypothesis | None:
    """The affine map through 3 pairs (None if they are collinear)."""
    a = np.column_stack([src, np.ones(3)])
    if abs(np.linalg.det(a)) <= 1e-12 * (np.abs(a).max() ** 2):
        return None
    sol = np.linalg.solve(a, dst)  # 3×2
    m = np.eye(3)
    m[:2, :] = sol.T

    def hyp(pts: FloatArray) -> FloatArray:
        return pts @ m[:2, :2].T + m[:2, 2]

    return hyp


@dataclass(frozen=True)
class Affine(Model):
    name = "affine"
    param_names = ("x", "y", "a11", "a12", "a21", "a22")
    param_units = ("{t}", "{t}", "{t}/{s}", "{t}/{s}", "{t}/{s}", "{t}/{s}")
    min_pairs = 3
    linear_in_params = True
    summary_native = True
    reason = "affine: shear (non-perpendicular axes) is significant"

    def matrix(self, p: FloatArray) -> FloatArray:
        x, y, a11, a12, a21, a22 = p
        return np.array([[a11, a12, x], [a21, a22, y], [0.0, 0.0, 1.0]])

    def jacobian(self, p: FloatArray, src: FloatArray) -> FloatArray:
        u, v = src[:, 0], src[:, 1]
        jac = np.zeros((6, 2, src.shape[0]))
        jac[0, 0] = 1.0
        jac[1, 1] = 1.0
        jac[2, 0] = u
        jac[3, 0] = v
        jac[4, 1] = u
        jac[5, 1] = v
        return np.moveaxis(jac, (0, 1, 2), (2, 1, 0))

    def solve(self, src: FloatArray, dst: FloatArray, w: FloatArray | None,
              mo: Moments) -> Solution:
        return Solution(affine_closed(mo), self, 0.0, closed=True)

    def minimal(self, src: FloatArray, dst: FloatArray) -> Hypothesis | None:
        return affine_minimal(src, dst)

    def normal_matrix(self, sol: Solution, src: FloatArray,
                      w: FloatArray | None) -> FloatArray | None:
        if sol.mo is None:
            return None
        raw = sol.mo.source_raw()  # Σ w (1, u, v)(1, u, v)ᵀ
        jtj = np.zeros((6, 6))
        for ix in ((0, 2, 3), (1, 4, 5)):
            jtj[np.ix_(ix, ix)] = raw
        return jtj
