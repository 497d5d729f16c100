"""``anisotropic`` [x, y, θ, λx, λy]: one scale per source axis (a pixel aspect ratio)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib.fit.lsq import robust_cost
from calib.fit.model import Hypothesis, Solution, apply_matrix
from calib.fit.models._handed import HandedModel
from calib.fit.models.affine import affine_closed, affine_minimal
from calib.fit.moments import Moments

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Anisotropic(HandedModel):
    name = "anisotropic"
    param_names = ("x", "y", "theta", "scale_x", "scale_y")
    param_units = ("{t}", "{t}", "rad", "{t}/{s}", "{t}/{s}")
    min_pairs = 3
    summary_scales = "xy"
    reason = "anisotropic: the pixel aspect ratio λy/λx = {aspect:.6f} differs from 1"

    def scales(self, p: FloatArray) -> tuple[float, float]:
        return p[3], p[4]

    def _scale_columns(self, jac, c, s, my, u, v) -> None:  # noqa: ANN001
        jac[3, 0] = c * u
        jac[3, 1] = s * u
        jac[4, 0] = (-s * my) * v
        jac[4, 1] = (c * my) * v

    def solve(self, src: FloatArray, dst: FloatArray, w: FloatArray | None,
              mo: Moments) -> Solution:
        """A start from the affine closed form, decomposed into (θ, λx, λy)."""
        pa = affine_closed(mo)
        lin = np.array([[pa[2], pa[3]], [pa[4], pa[5]]])
        if self.mirrored:
            lin = lin * np.array([1.0, -1.0])
        th = math.atan2(lin[1, 0], lin[0, 0])
        lx = math.hypot(lin[0, 0], lin[1, 0])
        ly = -math.sin(th) * lin[0, 1] + math.cos(th) * lin[1, 1]
        ly = max(ly, 1e-6 * lx)
        return Solution(np.array([pa[0], pa[1], th, lx, ly]), self, math.inf, mo=mo)

    def refine(self, sol: Solution, src: FloatArray, dst: FloatArray, w: FloatArray | None,
               loss: str, f_scale: float) -> Solution:
        out = super().refine(sol, src, dst, w, loss, f_scale)
        p = out.p
        if (p[3] <= 0 or p[4] <= 0) and sol.mo is not None:
            # the optimiser crossed into the other handedness: the best map of this one
            # lies on its boundary, where one source axis collapses (λx or λy → 0). Its
            # cost is that of the collapsed map, not infinity: with near-collinear points
            # it is barely worse than the other handedness, and mirror="auto" must say so.
            out.cost = _collapsed_cost(sol.mo, src, dst, w, loss, f_scale)
        return out

    def minimal(self, src: FloatArray, dst: FloatArray) -> Hypothesis | None:
        return affine_minimal(src, dst)


def _collapsed_cost(
    mo: Moments,
    src: FloatArray,
    dst: FloatArray,
    w: FloatArray | None,
    loss: str,
    f_scale: float,
) -> float:
    """Cost of the best map that collapses one source axis (rank-1 linear part).

    ``q_c ≈ a p_c[j]`` for j = u or v, in closed form from the moments; the smaller
    of the two costs (with the loss evaluated at the least-squares map).
    """
    costs = []
    for j in (0, 1):
        if not mo.cpp[j, j] > 0:
            continue
        lin = np.zeros((2, 2))
        lin[:, j] = mo.cross[j, :] / mo.cpp[j, j]
        m = np.eye(3)
        m[:2, :2] = lin
        m[:2, 2] = mo.qbar - lin @ mo.pbar
        r = dst - apply_matrix(m, src)
        if w is not None:
            r = r * np.sqrt(w)[:, None]
        costs.append(robust_cost(loss, r, f_scale))
    return min(costs) if costs else math.inf
