"""The cell's heights: the bottom camera measured at two nozzle heights.

With ``steps.up_second_z`` the cell repeats the ``up`` grid with the slide on the nozzle at
that second height (step ``upz``, the same head positions). The stage carries the slide
between the heights, so both grids are in one frame and one pinhole camera
(:func:`calib.pinhole.fit_pinhole`) gives the bottom camera's focal length, working
distance and tilt. The cell's 2D link ``stage_T_uppixel`` stays the map at the
calibration height ``z_cal`` (``heights.bottom_focus_z``); a part whose mark is seen
``part_mm`` lower (its underside) is mapped through the pinhole: its pixel is moved to
where the same stage point would be seen at ``z_cal`` (:func:`to_calibrated_height`), and
the 2D link takes it from there. The slide's unknown place on the nozzle is a constant
offset of both grids: it cancels in that correction.

``cell_calibration.json`` keeps ``height_models.up`` = ``{"model": HeightModel.to_dict(),
"z_cal": ...}``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import InvalidInputError
from calib.height import HeightModel
from calib.pinhole import HeightSet, fit_pinhole

__all__ = ["fit_up_heights", "to_calibrated_height", "shift_sigma_mm", "read_up_model"]

FloatArray = NDArray[np.float64]


def fit_up_heights(cfg: Any, recording: Any, lens: Any = None) -> dict[str, Any] | None:
    """The bottom camera's height model from the ``up`` and ``upz`` records (None without
    ``upz`` points), in ideal pixels: the records' raw centres go through the camera's
    fitted ``lens`` first (a :class:`calib.lens.Lens`; none: the pixels as they are)."""
    plan = {p.index: p for p in recording.plan}
    sets = []
    for kind in ("up", "upz"):
        recs = [r for r in recording.records.values() if r.kind == kind and r.ok]
        if not recs:
            return None
        uv = np.array([r.center for r in recs], float)
        if lens is not None:
            uv = lens.undistort(uv)
        xy = np.array([[r.readback["x"], r.readback["y"]] for r in recs], float)
        z = float(plan[recs[0].index].z)  # type: ignore[arg-type]
        sets.append(HeightSet(uv, xy, z, 0.05, known_offset=True))
    fit = fit_pinhole(sets, image_size=_size(cfg), looking="up")
    return {"model": HeightModel.from_fit(fit).to_dict(),
            "z_cal": float(cfg.heights.bottom_focus_z)}


def _size(cfg: Any) -> tuple[int, int] | None:
    import importlib

    try:  # real cameras know their size (calib.pnp.cameras, when it exists)
        cams = importlib.import_module("calib.pnp.cameras")
        return tuple(cams.camera_size(cfg, "bottom"))  # type: ignore[return-value]
    except ImportError:
        t = cfg.sim.bottom_camera if cfg.sim is not None else None
        return None if t is None else (int(t.width), int(t.height))


def read_up_model(meta: dict[str, Any], where: str = "calibration") -> tuple[HeightModel,
                                                                             float] | None:
    """The bottom camera's height model of a cell calibration file, or None."""
    d = (meta.get("height_models") or {}).get("up")
    if d is None:
        return None
    return HeightModel.from_dict(d["model"], f"{where}: height_models.up"), float(d["z_cal"])


def to_calibrated_height(hm: HeightModel, z_cal: float, uv: ArrayLike,
                         z: float) -> FloatArray:
    """Ideal pixels of points seen at height ``z`` → the pixels where the same stage
    points would be seen at ``z_cal`` (what the cell's 2D link maps)."""
    q = np.atleast_2d(np.asarray(uv, float))
    return hm.stage_to_pixel(hm.pixel_to_stage(q, z), z_cal)


def shift_sigma_mm(hm: HeightModel, z_cal: float, uv: ArrayLike, z: float) -> FloatArray:
    """1σ (mm, radial) of the map's change from ``z_cal`` to ``z`` at ideal pixels ``uv``
    (the model's uncertainty that the height correction adds)."""
    if z == z_cal:
        return np.zeros(len(np.atleast_2d(uv)))
    q = np.atleast_2d(np.asarray(uv, float))
    k = 7 if hm.fixed_principal_point else 9

    def shift(p: FloatArray) -> FloatArray:
        cam = hm._unpack(p)
        return cam.pixel_to_plane(q, z) - cam.pixel_to_plane(q, z_cal)

    base = shift(hm.params)
    jac = np.empty((len(q), 2, k))
    for i in range(k):
        step = 1e-6 * max(abs(float(hm.params[i])), 1e-3)
        p = hm.params.copy()
        p[i] += step
        jac[:, :, i] = (shift(p) - base) / step
    var = np.einsum("nai,ij,naj->n", jac, hm.cov[:k, :k], jac)
    return np.sqrt(np.maximum(var, 0.0))


def need_model(meta: dict[str, Any]) -> tuple[HeightModel, float]:
    got = read_up_model(meta)
    if got is None:
        raise InvalidInputError(
            "part_mm: this cell calibration measured the bottom camera at one height only "
            "(no height_models.up): set steps.up_second_z and calibrate again, or leave "
            "part_mm at 0 (the part's mark at the slide's height)")
    return got
