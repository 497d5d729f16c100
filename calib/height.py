"""A camera model that knows heights: one pinhole camera fitted at two or more heights.

A calibration made at one height maps pixels to that plane only: a head camera 60 mm
above the bed sees a 1.6 mm board 2.7 % larger, and a camera tilted 1° moves the stage
point under its image centre by 28 µm per 1.6 mm. :class:`HeightModel` is the camera
measured at several heights (the mark on the bed and on a spacer, or carried by the
nozzle at two Z) and fitted as one :class:`calib.pinhole.Pinhole`: the pixel → stage map
at any height, with its 1σ there, and a flag when the height lies far outside the
measured ones (``z`` beyond the measured span by more than the span itself, at least
:data:`Z_MARGIN_MIN_MM`: the σ is then an extrapolation of a straight line, and it says
so — the map is not refused).

``calibration.json`` keeps the model as ``height_model`` (see :meth:`HeightModel.to_dict`)
and :meth:`calib.calibration.Calibration.pixel_to_stage` takes ``z=``.

>>> import calib
>>> cal = calib.load("runs/heights/calibration.json")                    # doctest: +SKIP
>>> cal.pixel_to_stage([[640.0, 512.0]], z=1.6, with_sigma=True)          # doctest: +SKIP
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import ConfigError, InvalidInputError
from calib.pinhole import HeightSet, Pinhole, PinholeFit, fit_pinhole

__all__ = ["HeightModel", "fit_height_model", "height_sets_from_calibrations",
           "check_heights", "Z_MARGIN_MIN_MM"]

FloatArray = NDArray[np.float64]

#: The smallest margin beyond the measured heights that is still not "far outside".
Z_MARGIN_MIN_MM = 0.5


def _as_z(z: Any, n: int) -> FloatArray:
    zz = np.asarray(z, float)
    if zz.ndim > 1 or (zz.ndim == 1 and len(zz) != n):
        raise InvalidInputError(f"z must be one height or one per point ({n}), got shape "
                                f"{zz.shape}")
    if not np.all(np.isfinite(zz)):
        raise InvalidInputError(f"z must be finite (mm), got {z!r}")
    return np.broadcast_to(zz, (n,)).astype(float)


@dataclass
class HeightModel:
    """The pixel → stage map at any height, with 1σ.

    Attributes
    ----------
    camera : Pinhole
        Ideal (undistorted) pixels; the calibration's target frame (``stage`` or ``head``).
    param_names : list of str
    params, cov : ndarray
        The fit's parameter vector and covariance (error propagation to any height).
    heights : list of float
        The measured heights, mm.
    rms_px : float
    n_points : int
    fixed_principal_point : bool
    r0 : ndarray (3, 3)
        The fit's starting rotation (the parameters rotate from it).
    """

    camera: Pinhole
    param_names: list[str]
    params: FloatArray
    cov: FloatArray
    heights: list[float]
    rms_px: float
    n_points: int
    fixed_principal_point: bool
    r0: FloatArray

    @classmethod
    def from_fit(cls, fit: PinholeFit) -> HeightModel:
        return cls(fit.camera, list(fit.param_names), fit.params, fit.cov, list(fit.heights),
                   fit.rms_px, fit.n_points, fit.fixed_principal_point, fit.r0)

    # ----------------------------------------------------------- heights
    @property
    def reach_z(self) -> tuple[float, float]:
        """Heights (mm) within which the map is not flagged as extrapolated."""
        lo, hi = min(self.heights), max(self.heights)
        margin = max(hi - lo, Z_MARGIN_MIN_MM)
        return lo - margin, hi + margin

    def extrapolated_z(self, z: float | ArrayLike) -> NDArray[np.bool_]:
        """True for heights far outside the measured ones (beyond :attr:`reach_z`)."""
        zz = np.asarray(z, float)
        lo, hi = self.reach_z
        return (zz < lo) | (zz > hi)

    # ----------------------------------------------------------- maps
    def pixel_to_stage(self, uv: ArrayLike, z: float | ArrayLike) -> FloatArray:
        """Ideal pixels (N, 2) → target-frame x, y (N, 2) on the plane at height ``z``."""
        q = np.atleast_2d(np.asarray(uv, float))
        return self.camera.pixel_to_plane(q, _as_z(z, len(q)))

    def stage_to_pixel(self, xy: ArrayLike, z: float | ArrayLike) -> FloatArray:
        """Target-frame x, y (N, 2) at height ``z`` → ideal pixels (N, 2)."""
        p = np.atleast_2d(np.asarray(xy, float))
        return self.camera.project(np.column_stack([p, _as_z(z, len(p))]))

    def _unpack(self, p: FloatArray) -> Pinhole:
        from calib.pinhole import _unpack

        return _unpack(p, self.camera, self.r0, self.fixed_principal_point)[0]

    def sigma(self, uv: ArrayLike, z: float | ArrayLike) -> FloatArray:
        """Predicted 1σ (mm, radial: ``sqrt(σx² + σy²)``) of :meth:`pixel_to_stage` at
        ideal pixels and height ``z``, from the fit's covariance."""
        q = np.atleast_2d(np.asarray(uv, float))
        zz = _as_z(z, len(q))
        k = 7 if self.fixed_principal_point else 9  # camera parameters (not the offsets)
        base = self.camera.pixel_to_plane(q, zz)
        jac = np.empty((len(q), 2, k))
        for i in range(k):
            step = 1e-6 * max(abs(float(self.params[i])), 1e-3)
            p = self.params.copy()
            p[i] += step
            jac[:, :, i] = (self._unpack(p).pixel_to_plane(q, zz) - base) / step
        c = self.cov[:k, :k]
        var = np.einsum("nai,ij,naj->n", jac, c, jac)
        return np.sqrt(np.maximum(var, 0.0))

    def scale_at(self, z: float | ArrayLike) -> FloatArray:
        """mm per ideal pixel at the principal point, at height ``z``."""
        return self.camera.scale_at(z)

    def centre_at(self, z: float | ArrayLike) -> FloatArray:
        """Where the principal point's ray meets the plane at height ``z``, (N, 2) mm."""
        zz = np.atleast_1d(np.asarray(z, float))
        c = np.array([[self.camera.cx, self.camera.cy]])
        return self.camera.pixel_to_plane(np.repeat(c, len(zz), axis=0), zz)

    def summary(self) -> dict[str, Any]:
        """What a person reads: focal length, working distance, tilt, heights."""
        tx, ty = self.camera.tilt_deg()
        z0 = min(self.heights)
        return {"focal_px": self.camera.f,
                "working_distance_mm": float(abs(self.camera.distance_to(z0))),
                "tilt_x_deg": tx, "tilt_y_deg": ty, "looking": self.camera.looking,
                "heights_mm": list(self.heights), "reach_z_mm": list(self.reach_z),
                "rms_px": self.rms_px}

    # ----------------------------------------------------------- file
    def to_dict(self) -> dict[str, Any]:
        """The ``height_model`` entry of calibration.json."""
        return {"kind": "pinhole", "camera": self.camera.to_dict(),
                "param_names": list(self.param_names), "params": self.params.tolist(),
                "cov": self.cov.tolist(), "heights_mm": list(self.heights),
                "reach_z_mm": list(self.reach_z), "rms_px": self.rms_px,
                "n_points": self.n_points, "fixed_principal_point": self.fixed_principal_point,
                "r0": self.r0.tolist(), "summary": self.summary()}

    @classmethod
    def from_dict(cls, d: Any, where: str = "height_model") -> HeightModel:
        """Read a ``height_model`` entry; errors name the field."""
        if not isinstance(d, dict):
            raise InvalidInputError(f"{where}: expected a table, got {type(d).__name__}")
        try:
            cam = Pinhole.from_dict(d["camera"])
            names = [str(n) for n in d["param_names"]]
            params = np.asarray(d["params"], float)
            cov = np.asarray(d["cov"], float)
            heights = [float(h) for h in d["heights_mm"]]
            r0 = np.asarray(d["r0"], float)
        except KeyError as exc:
            raise InvalidInputError(f"{where}: missing {exc.args[0]!r}") from None
        except (TypeError, ValueError, InvalidInputError) as exc:
            raise InvalidInputError(f"{where}: {exc}") from None
        if params.shape != (len(names),) or cov.shape != (len(names), len(names)):
            raise InvalidInputError(f"{where}: params/cov do not match param_names "
                                    f"({len(names)})")
        if len(heights) < 2 or not all(math.isfinite(h) for h in heights):
            raise InvalidInputError(f"{where}.heights_mm: two or more finite heights expected")
        return cls(cam, names, params, cov, heights, float(d.get("rms_px", float("nan"))),
                   int(d.get("n_points", 0)), bool(d.get("fixed_principal_point", True)), r0)


def fit_height_model(sets: Sequence[HeightSet], **kwargs: Any) -> HeightModel:
    """:func:`calib.pinhole.fit_pinhole` as a :class:`HeightModel` (same arguments)."""
    return HeightModel.from_fit(fit_pinhole(sets, **kwargs))


def height_sets_from_calibrations(cals: Sequence[Any], heights: Sequence[float], *,
                                  same_frame: bool | None = None) -> list[HeightSet]:
    """The correspondences of calibrations each made at one height.

    Parameters
    ----------
    cals : sequence of calib.calibration.Calibration
        One per height, the same camera (same mount mode and image size).
    heights : sequence of float
        The height of the mark's plane in each, mm.
    same_frame : bool, optional
        Whether the calibrations' target positions share one frame. Default: yes for
        ``fixed_camera`` (the stage carried the mark to each height: the nozzle at two
        Z), no for ``camera_on_stage`` (the mark was placed anew, on the bed and on a
        spacer: its xy at the second height is fitted).

    Returns
    -------
    list of HeightSet
        Ideal pixels (the calibration's lens removed) of the fit's inlier grid points,
        weighted by their recorded scatter (at least 0.01 px; the fit's covariance is
        scaled by its residuals).
    """
    from calib.mount import fit_targets

    if len(cals) != len(heights):
        raise InvalidInputError(f"{len(cals)} calibrations but {len(heights)} heights")
    modes = {c.mount_mode for c in cals}
    if len(modes) != 1:
        raise InvalidInputError(f"the calibrations have different mount modes {sorted(modes)}: "
                                "one camera's heights are one mount mode")
    mode = modes.pop()
    if same_frame is None:
        same_frame = mode == "fixed_camera"
    out = []
    for cal, z in zip(cals, heights, strict=True):
        pts = [p for p in cal.points if p.get("used", True) and p.get("inlier", True)]
        if not pts:
            raise InvalidInputError(f"{cal.path or 'calibration'}: no inlier points")
        uv = np.array([p["pixel"] for p in pts], float)
        if cal.lens is not None:
            uv = cal.lens.undistort(uv)
        xy = fit_targets(mode, np.array([p["stage"] for p in pts], float), cal.fixed_mark_xy)
        sig = np.array([math.sqrt(np.mean(np.square(np.asarray(p.get("scatter_px") or [0.05],
                                                               float)))) for p in pts])
        out.append(HeightSet(uv, xy, float(z), np.maximum(sig, 0.01), known_offset=same_frame))
    return out


def check_heights(heights: Sequence[float], *, key: str, z_limits: Sequence[float] | None = None,
                  where: str = "") -> None:
    """Validate configured heights: two distinct planes, inside the Z limits.

    Raises
    ------
    ConfigError
        Naming ``key`` (and ``where``, the file): heights that coincide, or outside
        ``z_limits``.
    """
    pre = f"{where}: " if where else ""
    hs = [float(h) for h in heights]
    if len(hs) < 2 or max(hs) - min(hs) < 0.05:
        raise ConfigError(f"{pre}{key}: the heights {', '.join(f'{h:g}' for h in hs)} mm make "
                          "the two planes coincide: a height model needs two planes at least "
                          "0.05 mm apart (a spacer of a few mm)")
    if z_limits is not None:
        lo, hi = float(z_limits[0]), float(z_limits[1])
        bad = [h for h in hs if not lo <= h <= hi]
        if bad:
            raise ConfigError(f"{pre}{key}: height {bad[0]:g} mm lies outside the Z limits "
                              f"[{lo:g}, {hi:g}] (stage.limits.z)")


# ------------------------------------------------------------------ the script API's side
def read_height_model(d: Any, where: str = "calibration") -> HeightModel | None:
    """The ``height_model`` entry of a calibration file (None when absent); a bad one is a
    :class:`calib.errors.CalibrationFileError` naming the field."""
    from calib.errors import CalibrationFileError

    if d is None:
        return None
    try:
        return HeightModel.from_dict(d, f"{where}: height_model")
    except InvalidInputError as exc:
        raise CalibrationFileError(str(exc)) from None


def _need_model(cal: Any) -> HeightModel:
    hm = cal.height_model
    if hm is None:
        raise InvalidInputError(
            "z= needs a camera model that knows heights, and this calibration was measured "
            "at one height only (no height_model): calibrate the camera at two heights "
            "(calib.height.add_height_model) or leave z out for the calibration's own plane")
    return hm


def at_height(cal: Any, ideal: FloatArray, raw: FloatArray, z: Any, stage_xy: Any,
              theta_deg: Any, with_sigma: bool, single: bool, is_points: bool) -> Any:
    """:meth:`calib.calibration.Calibration.pixel_to_stage` with ``z=`` (ideal pixels in)."""
    from calib import mount
    from calib.sigmamap import Located
    from calib.transform import Points

    hm = _need_model(cal)
    if theta_deg is not None:
        raise InvalidInputError("theta_deg and z together are not supported: the rotation "
                                "centre was measured at one height")
    zz = _as_z(z, len(ideal))
    out = hm.pixel_to_stage(ideal, zz)
    if cal.mount_mode == "camera_on_stage":
        if stage_xy is None:
            raise InvalidInputError("mount mode camera_on_stage: pass stage_xy, the stage "
                                    "position at which the image was taken")
        out = out + mount.stage_positions(stage_xy, len(out))
    elif stage_xy is not None:
        raise InvalidInputError("stage_xy only applies to mount mode camera_on_stage")
    res = Points(out, "stage") if is_points else out[0] if single else out
    if not with_sigma:
        return res
    sig = hm.sigma(ideal, zz)
    ext = cal.extrapolated(raw) | hm.extrapolated_z(zz)
    return Located(res, sig[0] if single else sig, ext[0] if single else ext)


def to_pixel_at_height(cal: Any, xy: FloatArray, z: Any, stage_xy: Any) -> FloatArray:
    """:meth:`calib.calibration.Calibration.stage_to_pixel` with ``z=`` (ideal pixels out)."""
    from calib import mount

    hm = _need_model(cal)
    if cal.mount_mode == "camera_on_stage":
        if stage_xy is None:
            raise InvalidInputError("mount mode camera_on_stage: pass stage_xy, the stage "
                                    "position of the camera")
        xy = xy - mount.stage_positions(stage_xy, len(xy))
    elif stage_xy is not None:
        raise InvalidInputError("stage_xy only applies to mount mode camera_on_stage")
    return hm.stage_to_pixel(xy, _as_z(z, len(xy)))


def add_height_model(cal: Any, others: Sequence[Any], heights: Sequence[float], *,
                     same_frame: bool | None = None, z_limits: Sequence[float] | None = None,
                     key: str = "heights", looking: str = "auto") -> dict[str, Any]:
    """The calibration.json content of ``cal`` with a ``height_model`` fitted from it and
    ``others`` (the same camera at other heights; ``heights[0]`` is ``cal``'s plane).

    The 2D map of ``cal`` is kept (it stays the answer without ``z``); the model's
    frame is ``cal``'s. A note of the measured heights goes to ``warnings``.
    """
    import copy

    check_heights(heights, key=key, z_limits=z_limits)
    cals = [cal, *others]
    sets = height_sets_from_calibrations(cals, heights, same_frame=same_frame)
    size = cal.image_size
    pp = None if cal.lens is None else (cal.lens.cx, cal.lens.cy)
    model = fit_height_model(sets, image_size=size, principal_point=pp, looking=looking)
    data = copy.deepcopy(cal.to_dict())
    data["height_model"] = model.to_dict()
    data.setdefault("warnings", []).append(
        f"height model: measured at {', '.join(f'{h:g}' for h in model.heights)} mm; "
        f"flagged as extrapolated outside [{model.reach_z[0]:g}, {model.reach_z[1]:g}] mm")
    return data
