"""The report's numbers: residuals in the image's axes, the worst points, the σ map (pure)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.calibration import Calibration
from calib.errors import CalibError

__all__ = ["N_THUMBS", "residuals_in_image_axes", "worst_points", "sigma_grid", "refit"]

FloatArray = NDArray[np.float64]

#: Thumbnails of this many worst points.
N_THUMBS = 6


def _linear_part(t: Any, uv: FloatArray, h: float = 0.5) -> FloatArray:
    """Jacobians of the map at pixel points, shape (N, 2, 2) (central differences)."""
    cols = []
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        cols.append((t.apply(uv + e) - t.apply(uv - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def residuals_in_image_axes(transform: Any, uv: Any, residual_mm: Any) -> FloatArray:
    """Residual vectors turned into the image's axes, keeping their length in µm.

    A residual is a stage-frame vector (mm). Drawn over the image it must point
    where that displacement goes in the image: ``J⁻¹ r`` with ``J`` the map's
    Jacobian at the point, rescaled to the length ``|r|``.

    Parameters
    ----------
    transform : Transform2D
        ``stage_T_pixel`` (or ``head_T_pixel``).
    uv : array_like, shape (N, 2)
    residual_mm : array_like, shape (N, 2)

    Returns
    -------
    ndarray, shape (N, 2)
        (du, dv) in µm along the image's u (right) and v (down) axes.
    """
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    r = np.asarray(residual_mm, dtype=float).reshape(-1, 2)
    if len(uv) == 0:
        return np.zeros((0, 2))
    j = _linear_part(transform, uv)
    d = np.linalg.solve(j, r[..., None])[..., 0]
    n = np.linalg.norm(d, axis=1, keepdims=True)
    out = np.divide(d, n, out=np.zeros_like(d), where=n > 0)
    return out * np.linalg.norm(r, axis=1, keepdims=True) * 1000.0


def worst_points(points: Sequence[dict[str, Any]], n: int = N_THUMBS) -> list[dict[str, Any]]:
    """The ``n`` used points with the largest residuals, worst first."""
    used = [p for p in points if p.get("used") and p.get("residual_norm_mm") is not None]
    return sorted(used, key=lambda p: -float(p["residual_norm_mm"]))[:n]


def sigma_grid(cal: Calibration, nu: int = 65, nv: int | None = None
               ) -> tuple[FloatArray, FloatArray, FloatArray, str] | None:
    """Predicted 1σ position error (mm) over the field of view.

    Returns
    -------
    (u, v, sigma_mm, how) or None
        Grid axes (px), ``sigma_mm`` shape (len(v), len(u)), and ``how``: ``"refit"``
        (exact, from re-fitting the recorded pairs) or ``"stored"`` (interpolated
        from calibration.json's ``sigma_map``). None without an image size.
    """
    size = cal.image_size
    if size is None:
        return None
    w, h = size
    nv = nv or max(2, round(nu * h / w))
    u = np.linspace(0.0, w - 1.0, nu)
    v = np.linspace(0.0, h - 1.0, nv)
    uu, vv = np.meshgrid(u, v)
    grid = np.column_stack([uu.ravel(), vv.ravel()])
    res = refit(cal)
    if res is not None:
        # the refit knows the covariance exactly; the model term beyond the marks' reach
        # (from the models compared in the solve) only the stored map has
        from calib.sigmamap import SigmaMap

        data = res.predict_sigma_parts(grid)[0]
        stored = SigmaMap(cal.data.get("sigma_map"), cal.points)
        if stored.split:
            _, model, out = stored.parts(grid)
            data = np.sqrt(data**2 + np.where(out, model**2, 0.0))
        return u, v, data.reshape(nv, nu), "refit"
    try:
        return u, v, cal.predict_sigma(grid).reshape(nv, nu), "stored"
    except CalibError:
        return None


def refit(cal: Calibration) -> Any:
    """Re-fit the stored inlier pairs; the FitResult if it reproduces the stored map."""
    from calib import mount as _mount
    from calib.fit import fit

    pts = [p for p in cal.points if p.get("used") and p.get("inlier")]
    if len(pts) < 3:
        return None
    pix = np.array([p["pixel"] for p in pts], dtype=float)
    stage = np.array([p["stage"] for p in pts], dtype=float)
    tgt = _mount.fit_targets(cal.mount_mode, stage, cal.fixed_mark_xy)
    model: Any = cal.model
    if cal.lens is not None:  # the lens model, configured as it was fitted
        from calib.fit import get_model
        from calib.fit.models.lens import lens_model

        if cal.image_size is None:
            return None
        lens = cal.lens
        named = get_model(cal.model)
        model = lens_model(cal.image_size, principal_point=(lens.cx, lens.cy),
                           focal_px=lens.fx, base=named.base,  # type: ignore[attr-defined]
                           order=named.order)  # type: ignore[attr-defined]
    scale = cal.params["scale"].value if model == "rigid_scale" else None
    mirror: Any = cal.mirrored if model in ("rigid", "rigid_scale", "similarity",
                                            "anisotropic") else "auto"
    try:
        res = fit(pix, tgt, model, mirror=mirror, scale=scale, ransac=None,
                  source="pixel", target=cal.transform.target)
    except CalibError:
        return None
    size = cal.image_size or (int(pix[:, 0].max()) + 1, int(pix[:, 1].max()) + 1)
    c = np.array([[0.0, 0.0], [size[0] - 1.0, 0.0], [0.0, size[1] - 1.0],
                  [size[0] - 1.0, size[1] - 1.0]])
    stored = cal.transform.apply(cal.undistort(c))
    if np.max(np.abs(res.predict(c) - stored)) > 1e-6:
        return None  # not the stored fit (e.g. weights we do not know about)
    return res
