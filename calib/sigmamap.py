"""The σ map of ``calibration.json``: the predicted 1σ over the image, and the marks' reach.

Written by the solve step from the final fit (:func:`sigma_map`), read by
:class:`calib.calibration.Calibration` (:class:`SigmaMap`). Keys of ``sigma_map``:

``u``, ``v``
    The grid's pixel positions (a :data:`GRID` × :data:`GRID` grid over the image).
``sigma_mm``
    len(v) × len(u): the predicted 1σ (mm, radial) of the map at the grid's nodes, the
    model's uncertainty included where a node is beyond the marks' reach
    (:meth:`calib.fit.FitResult.predict_sigma`).
``data_sigma_mm``, ``model_sigma_mm``
    The same split into the fit's covariance and the model term (the latter wherever
    the node is: it counts only beyond the reach). Absent in files written before
    them; then ``sigma_mm`` is interpolated as it is.
``reach_px``
    The marks' reach: the convex hull of the inlier points' pixels (a polygon, its
    vertices in order), or null when they span no area. Absent in older files: then
    the hull of the points table's used inliers.

:meth:`SigmaMap.sigma` interpolates the two parts separately (bilinear, the grid's
edge values beyond it) and adds the model term only beyond the reach, so a point just
inside the marks' reach is not given the model term of a node outside it.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.fit.extrapolate import hull_of, outside_hull

__all__ = ["GRID", "sigma_map", "SigmaMap", "Located"]

FloatArray = NDArray[np.float64]

#: Nodes per side of the stored grid (the model term grows steeply at the corners).
GRID = 17


def sigma_map(result: Any, size: tuple[int, int] | None, n: int = GRID) -> dict[str, Any] | None:
    """The ``sigma_map`` entry of a fit over an image of ``size`` (None without a size)."""
    if size is None:
        return None
    u = np.linspace(0.0, size[0] - 1.0, n)
    v = np.linspace(0.0, size[1] - 1.0, n)
    uu, vv = np.meshgrid(u, v)
    grid = np.column_stack([uu.ravel(), vv.ravel()])
    data, model, out = result.predict_sigma_parts(grid)
    total = np.sqrt(data**2 + np.where(out, model**2, 0.0))
    reach = result.reach

    def rows(a: FloatArray) -> list[list[float]]:
        return np.asarray(a, dtype=float).reshape(n, n).tolist()

    return {"u": u.tolist(), "v": v.tolist(), "sigma_mm": rows(total),
            "data_sigma_mm": rows(data), "model_sigma_mm": rows(model),
            "reach_px": None if reach is None else np.asarray(reach, dtype=float).tolist()}


class Located(NamedTuple):
    """Stage positions with their predicted 1σ (``pixel_to_stage(..., with_sigma=True)``).

    Attributes
    ----------
    xy : ndarray or Points
        What ``pixel_to_stage`` returns.
    sigma_mm : ndarray or float
        Predicted 1σ (mm, radial) of each position: the fit's covariance, and beyond the
        marks' reach the model's uncertainty too (:mod:`calib.sigmamap`).
    extrapolated : ndarray of bool, or bool
        The pixel is beyond the marks' reach (outside the convex hull of the fit's points).
    """

    xy: Any
    sigma_mm: Any
    extrapolated: Any


def _interpolator(u: FloatArray, v: FloatArray, s: Any) -> Any:
    from scipy.interpolate import RegularGridInterpolator

    return RegularGridInterpolator((v, u), np.asarray(s, dtype=float), bounds_error=False,
                                   fill_value=None)


class SigmaMap:
    """A stored σ map, for :meth:`calib.calibration.Calibration.predict_sigma`.

    Parameters
    ----------
    sm : dict or None
        The ``sigma_map`` entry (None: no map; :meth:`sigma` then raises).
    points : list of dict
        The points table (for the reach of files that do not store it).
    """

    def __init__(self, sm: dict[str, Any] | None, points: list[dict[str, Any]] | None = None
                 ) -> None:
        self.present = bool(sm)
        sm = sm or {}
        if "reach_px" in sm:
            r = sm["reach_px"]
            self.reach = None if r is None else np.asarray(r, dtype=float).reshape(-1, 2)
        else:
            used = [p["pixel"] for p in points or [] if p.get("used") and p.get("inlier")]
            self.reach = hull_of(used) if used else None
        if not self.present:
            return
        u = np.asarray(sm["u"], dtype=float)
        v = np.asarray(sm["v"], dtype=float)
        self.split = "data_sigma_mm" in sm and "model_sigma_mm" in sm
        if self.split:
            self._data = _interpolator(u, v, sm["data_sigma_mm"])
            self._model = _interpolator(u, v, sm["model_sigma_mm"])
        else:
            self._total = _interpolator(u, v, sm["sigma_mm"])

    def extrapolated(self, uv: ArrayLike) -> NDArray[np.bool_]:
        """True for pixel positions (N, 2) beyond the marks' reach."""
        pts = np.asarray(uv, dtype=float).reshape(-1, 2)
        if self.reach is None:
            return np.ones(pts.shape[0], dtype=bool)
        return outside_hull(self.reach, pts)

    def parts(self, uv: ArrayLike) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """(covariance 1σ, model term 1σ (0 in a file without it), extrapolated) at pixel
        positions (N, 2); a file without the split has its whole σ as the first."""
        from calib.errors import CalibrationFileError

        if not self.present:
            raise CalibrationFileError("this calibration has no sigma_map")
        pts = np.asarray(uv, dtype=float).reshape(-1, 2)
        vu = pts[:, ::-1]
        out = self.extrapolated(pts)
        if not self.split:
            return np.asarray(self._total(vu), dtype=float), np.zeros(pts.shape[0]), out
        data = np.maximum(np.asarray(self._data(vu), dtype=float), 0.0)
        return data, np.maximum(np.asarray(self._model(vu), dtype=float), 0.0), out

    def sigma(self, uv: ArrayLike) -> FloatArray:
        """Predicted 1σ (mm) at pixel positions (N, 2): the model term beyond the reach."""
        data, model, out = self.parts(uv)
        return np.sqrt(data**2 + np.where(out, model**2, 0.0))
