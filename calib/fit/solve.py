"""One fit of one model to a set of pairs: the handednesses tried, solved, refined, compared."""

from __future__ import annotations

from typing import TYPE_CHECKING

from numpy.typing import NDArray

from calib.fit.moments import Moments, moments

if TYPE_CHECKING:
    import numpy as np

    from calib.fit.model import Model, Solution

__all__ = ["estimate", "handedness_options"]


def handedness_options(model: Model, mirror: object) -> list[Model]:
    """The model instances to try: both handednesses under mirror="auto", else one."""
    if not model.handed:
        return [model]
    if mirror == "auto":
        return [model.with_handedness(False), model.with_handedness(True)]
    return [model.with_handedness(bool(mirror))]


def estimate(
    model: Model,
    src: NDArray[np.float64],
    dst: NDArray[np.float64],
    w: NDArray[np.float64] | None,
    mirror: object,
    loss: str,
    f_scale: float,
    mo: Moments | None = None,
) -> Solution:
    """The model's best solution for the pairs (the better handedness under "auto").

    ``model.solve`` gives the closed form or a start; ``model.refine`` follows
    unless the solve is already the least-squares optimum and the loss is linear.
    """
    if mo is None:
        mo = moments(src, dst, w)
    cands = []
    for m in handedness_options(model, mirror):
        sol = m.solve(src, dst, w, mo)
        if not (sol.closed and loss == "linear"):
            sol = m.refine(sol, src, dst, w, loss, f_scale)
            sol.closed = False
        sol.mo = mo
        cands.append(sol)
    cands.sort(key=lambda c: c.cost)
    best = cands[0]
    best.other_cost = cands[1].cost if len(cands) > 1 else None
    return best
