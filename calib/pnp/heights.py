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

__all__ = ["fit_up_heights", "fit_down_heights", "need_model", "read_up_model",
           "to_calibrated_height", "shift_sigma_mm", "summary_sigma"]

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


def fit_down_heights(cfg: Any, recording: Any, lens: Any = None,
                     stage_sigma_mm: float = 0.0) -> dict[str, Any] | None:
    """The head camera's height model from the ``look``, ``downz`` and ``down`` records (None
    without ``downz`` points), in ideal pixels (the records' raw centres through the head
    camera's fitted ``lens`` first).

    The slide was picked at the place pose and put on the spacer at the same θ, so its mark
    moved by exactly the head's move between the two (``zpick`` → ``zplace`` read back): the
    ``downz`` points are in the frame of the ``look`` points (the mark at the bed's height
    just before), which fix the frame; the ``down`` grid (the mark where it first lay, an
    offset nobody measured) adds the bed height's scale with its own offset fitted.

    The move itself is read back from two positionings, each ``stage_sigma_mm`` (per axis)
    from the truth: an error common to every ``downz`` point that the residuals cannot
    show, added to the model's covariance through the fit's sensitivity to the move.
    """
    from calib.pnp.plan import spacer_z

    recs = sorted(recording.records.values(), key=lambda r: r.index)
    acts = [r for r in recs if r.kind in ("zpick", "zplace")]
    if len(acts) < 2 or not any(r.kind == "downz" for r in recs):
        return None
    move = np.array([acts[1].readback["x"] - acts[0].readback["x"],
                     acts[1].readback["y"] - acts[0].readback["y"]])
    z = spacer_z(cfg)
    data = []
    for kind, zz, known in (("look", z["bed"], True), ("downz", z["top"], True),
                            ("down", z["bed"], False)):
        rs = [r for r in recs if r.kind == kind and r.ok]
        if len(rs) < 4:
            return None
        uv = np.array([r.center for r in rs], float)
        if lens is not None:
            uv = lens.undistort(uv)
        s = np.array([[r.readback["x"], r.readback["y"]] for r in rs], float)
        data.append((uv, s, zz, known, kind == "downz"))

    def fit(d: FloatArray) -> Any:
        sets = [HeightSet(uv, (move + d if moved else np.zeros(2)) - s, zz, 0.05,
                          known_offset=known) for uv, s, zz, known, moved in data]
        return fit_pinhole(sets, image_size=_size(cfg, "head"), looking="down")

    best = fit(np.zeros(2))
    hm = HeightModel.from_fit(best)
    if stage_sigma_mm > 0:  # the move's own error (see above)
        h = 1e-3
        jac = np.column_stack([(fit(np.array(e) * h).params - best.params) / h
                               for e in ((1.0, 0.0), (0.0, 1.0))])
        hm.cov = hm.cov + jac @ jac.T * 2.0 * float(stage_sigma_mm) ** 2
    return {"model": hm.to_dict(), "z_cal": z["bed"]}


def _size(cfg: Any, which: str = "bottom") -> tuple[int, int] | None:
    from calib.pnp.cameras import camera_size

    size = camera_size(cfg, which)
    return None if size is None else (int(size[0]), int(size[1]))


def read_up_model(meta: dict[str, Any], where: str = "calibration",
                  camera: str = "up") -> tuple[HeightModel, float] | None:
    """A camera's height model of a cell calibration file (``camera``: ``"up"`` the bottom
    camera's, ``"down"`` the head camera's) and its calibration height, or None."""
    d = (meta.get("height_models") or {}).get(camera)
    if d is None:
        return None
    return (HeightModel.from_dict(d["model"], f"{where}: height_models.{camera}"),
            float(d["z_cal"]))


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


def summary_sigma(hm: HeightModel) -> dict[str, float]:
    """1σ of the figures a person reads (:meth:`HeightModel.summary`): working distance (mm)
    and the tilts about X and Y (degrees), from the fit's covariance."""
    k = 7 if hm.fixed_principal_point else 9

    def figures(p: FloatArray) -> FloatArray:
        cam = hm._unpack(p)
        return np.array([float(abs(cam.distance_to(min(hm.heights)))), *cam.tilt_deg()])

    base = figures(hm.params)
    jac = np.empty((3, k))
    for i in range(k):
        step = 1e-6 * max(abs(float(hm.params[i])), 1e-3)
        p = hm.params.copy()
        p[i] += step
        jac[:, i] = (figures(p) - base) / step
    sd = np.sqrt(np.maximum(np.diag(jac @ hm.cov[:k, :k] @ jac.T), 0.0))
    return {"working_distance_mm": float(sd[0]), "tilt_x_deg": float(sd[1]),
            "tilt_y_deg": float(sd[2])}


def need_model(meta: dict[str, Any], camera: str = "up") -> tuple[HeightModel, float]:
    """The camera's height model, or an error that says how to get one."""
    got = read_up_model(meta, camera=camera)
    if got is None and camera == "down":
        raise InvalidInputError(
            "board_mm: this cell calibration measured the head camera at one height only (no "
            "height_models.down): configure a [spacer] and calibrate again, or leave board_mm "
            "at 0 (the point at the height of the slide at its park place)")
    if got is None:
        raise InvalidInputError(
            "part_mm: this cell calibration measured the bottom camera at one height only "
            "(no height_models.up): set steps.up_second_z and calibrate again, or leave "
            "part_mm at 0 (the part's mark at the slide's height)")
    return got
