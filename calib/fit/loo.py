"""Leave-one-out prediction errors of a fit, for any model.

Exact by the model's own down-dating when it has one (the rigid family's
closed-form sums), exact by the hat matrix for models linear in their
parameters (affine), by refits up to 60 inliers for the others (where the
linearised hat matrix is poor: high leverage), and to first order by the
linearised hat matrix beyond.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.errors import DegenerateGeometryError
from calib.fit.lsq import safe_inv_psd
from calib.fit.solve import estimate

FloatArray = NDArray[np.float64]

__all__ = ["leave_one_out"]

# Up to this many inliers, leave-one-out errors of the iterative models (anisotropic,
# projective, robust losses) come from refits rather than the linearised hat matrix.
_LOO_REFIT_N = 60


def leave_one_out(r: Any) -> FloatArray:
    """``|qᵢ - T₋ᵢ(pᵢ)|`` of every pair of the FitResult ``r``, NaN for rejected ones.

    (``r`` is typed Any: calib.fit.result imports this module.)
    """
    model = r._model
    assert model is not None
    out = np.full(r.n_points, np.nan)
    idx = np.flatnonzero(r.inliers)
    src, dst = r._src[idx], r._dst[idx]
    w = None if r._w is None else r._w[idx]
    if idx.size - 1 < model.min_pairs:
        return out
    if r._closed and r.loss == "linear":
        exact = model.loo_closed(src, dst, w)
        if exact is not None:
            out[idx] = exact
            return out
    if idx.size <= _LOO_REFIT_N and not (model.linear_in_params and r.loss == "linear"):
        # few pairs: the linearised hat matrix is poor exactly where it matters
        # (high leverage, e.g. a homography from 5 pairs, off by ~50 %), and refits are
        # cheap
        out[idx] = _loo_refit(r, src, dst, w)
        return out
    g = model.jacobian(r._p, src)
    ww = np.ones(idx.size) if w is None else w
    jtj = np.einsum("n,nik,nil->kl", ww, g, g)
    inv = safe_inv_psd(jtj)
    h = np.einsum("nik,kl,njl->nij", g, inv, g) * ww[:, None, None]  # (n, 2, 2)
    res = r.residuals[idx]
    eye = np.eye(2)
    with np.errstate(invalid="ignore", divide="ignore"):
        loo = np.linalg.solve(eye - h, res[:, :, None])[:, :, 0]
    out[idx] = np.linalg.norm(loo, axis=1)
    return out


def _loo_refit(
    r: Any, src: FloatArray, dst: FloatArray, w: FloatArray | None
) -> FloatArray:
    """Exact leave-one-out errors by refitting without each pair (few pairs only), (n,)."""
    model = r._model
    assert model is not None
    n = src.shape[0]
    out = np.full(n, np.nan)
    mirror = r.mirrored if model.handed else False
    for i in range(n):
        keep = np.arange(n) != i
        wk = None if w is None else w[keep]
        try:
            sol = estimate(model, src[keep], dst[keep], wk, mirror, r.loss, r._f_scale)
        except (DegenerateGeometryError, np.linalg.LinAlgError):
            continue
        if not np.isfinite(sol.cost):
            continue
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            out[i] = float(np.hypot(*(dst[i] - sol.model.predict(sol.p, src[i : i + 1]))[0]))
    return out
