"""σ where no mark reached: the marks' reach, and the model's uncertainty beyond it.

A fit's covariance says how well the pairs determine the parameters of *its* model.
Inside the reach of the marks that is the whole story (the misfit check guards the
model there: a model that does not describe the data is refused). Beyond the marks the
model is extrapolated, and the covariance cannot see that another model, one that
fits the same pairs equally well, predicts something else there: a lens with a ``k3``
term that the marks could not see bends the image corners by micrometres, and the
``k2`` fit's σ there says a few tenths of one.

So a fit that was compared with other models carries them as *rivals*: the models
whose BIC is at most :data:`RIVAL_EVIDENCE` above its own (not excluded by "very
strong" evidence on Kass & Raftery's scale; a nested model with one parameter more
that fits no better costs ``ln n`` ≈ 5–7). Beyond the reach the predicted variance
gains the largest, over the rivals, of

    max(0, σ_r²(u) − σ²(u)) + |T_r(u) − T(u)|²

(``σ_r`` a rival's own predicted σ, ``T_r`` its map): the spread a rival model would
have there, and how far its map is from this one. Inside the reach nothing is added
(where the data exist the models agree to within their covariance, and the honest σ
stays the covariance's). With a poorly determined ``k3`` (sparse marks) the rival's own
σ at the corners is large, and so is the result's: the data cannot say whether the lens
has a ``k3``, and the σ says so.

The *reach* is the convex hull of the inliers' source points (the marks' centres in the
image); a point outside it is *extrapolated*.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = ["RIVAL_EVIDENCE", "hull_of", "outside_hull", "rivals_from_bic", "model_variance"]

#: ΔBIC above the result's own within which another model counts as a rival (fits the
#: data about as well): below "very strong" evidence against it.
RIVAL_EVIDENCE = 10.0


def hull_of(points: ArrayLike) -> FloatArray | None:
    """The convex hull of 2D points as its vertices in order (M, 2); None if they span
    no area (fewer than 3 points, or all on a line)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.shape[0] < 3:
        return None
    from scipy.spatial import ConvexHull, QhullError

    try:
        h = ConvexHull(pts)
    except (QhullError, ValueError):
        return None
    return pts[h.vertices]


def outside_hull(hull: ArrayLike | None, points: ArrayLike, tol: float = 1e-6) -> NDArray[np.bool_]:
    """True for the points outside a convex polygon (vertices in order, either winding);
    every point when there is no polygon."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if hull is None:
        return np.ones(pts.shape[0], dtype=bool)
    v = np.asarray(hull, dtype=float).reshape(-1, 2)
    if v.shape[0] < 3:
        return np.ones(pts.shape[0], dtype=bool)
    e = np.roll(v, -1, axis=0) - v  # edges
    # signed area: the winding, so "inside" is on the same side of every edge
    area = float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
    sign = 1.0 if area > 0 else -1.0
    rel = pts[:, None, :] - v[None, :, :]  # (N, M, 2)
    cross = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
    scale = np.hypot(e[:, 0], e[:, 1])[None, :]
    return np.any(sign * cross < -tol * scale, axis=1)


def rivals_from_bic(results: dict[str, Any], bic: dict[str, float], name: str
                    ) -> tuple[tuple[Any, float], ...]:
    """The rivals of ``results[name]``: (result, ΔBIC) of every other model whose BIC is
    at most :data:`RIVAL_EVIDENCE` above its own, best first."""
    own = bic.get(name, np.inf)
    if not np.isfinite(own):
        return ()
    out = [(results[m], float(b - own)) for m, b in bic.items()
           if m != name and m in results and np.isfinite(b) and b - own <= RIVAL_EVIDENCE]
    return tuple(sorted(out, key=lambda rd: rd[1]))


def _data_var(result: Any, pts: FloatArray) -> FloatArray:
    c = result.predict_cov(pts)
    return c[:, 0, 0] + c[:, 1, 1]


def model_variance(result: Any, pts: ArrayLike) -> FloatArray:
    """The model term at source points (target units², not masked by the reach):
    the largest over the rivals of ``max(0, σ_r² − σ²) + |T_r − T|²``; 0 without rivals.

    A rival that cannot map a point (a lens that cannot be inverted there) is left out
    at that point.
    """
    p = np.asarray(pts, dtype=float).reshape(-1, 2)
    out = np.zeros(p.shape[0])
    rivals = getattr(result, "rivals", ()) or ()
    if not rivals:
        return out
    own_var = _data_var(result, p)
    own = result.predict(p)
    from calib.errors import CalibError

    for rival, _ in rivals:
        try:
            d = rival.predict(p) - own
            extra = np.maximum(_data_var(rival, p) - own_var, 0.0)
        except (CalibError, np.linalg.LinAlgError, ValueError):
            continue
        term = extra + np.sum(d * d, axis=1)
        out = np.fmax(out, np.where(np.isfinite(term), term, 0.0))
    return out
