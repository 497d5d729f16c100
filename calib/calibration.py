"""``calibration.json``: the result of a session, and the script API that uses it.

>>> import calib
>>> cal = calib.load("runs/sim-20261213-220000/calibration.json")   # doctest: +SKIP
>>> cal.pixel_to_stage([[640.0, 512.0], [0.0, 0.0]])                 # doctest: +SKIP

File format (schema ``calib.calibration``, ``schema_version`` 2; version 1 files, which
have no ``lens``, still load; the JSON Schema ships as
``calib/schemas/calibration.schema.json``). Top-level keys:

``schema``, ``schema_version``, ``created`` (ISO 8601 UTC), ``calib_version``
    Identification.
``cell``
    ``name``, ``config_sha256`` (of the configuration's text), ``config_file``.
``camera``
    ``id``, ``image_size`` [w, h], ``intrinsics`` (file used to undistort, or null:
    pixels are then raw image pixels, OpenCV convention).
``mark``
    ``family``, ``id``, ``size_mm``.
``mount``
    ``mode`` (``fixed_camera`` | ``camera_on_stage``), ``fixed_mark_xy`` [mm].
``model``, ``mirrored``
    The transform model and whether the map flips handedness.
``transforms``
    ``{"stage_T_pixel": {"target": "stage", "source": "pixel", "matrix": 3×3}}``
    (``head_T_pixel`` for camera_on_stage; see :mod:`calib.mount`). The matrix
    maps (u, v, 1) to (x, y, 1). With a ``lens`` it is ``stage_T_undistorted``
    (``head_T_undistorted``): the matrix maps *undistorted* pixels (frame
    ``undistorted``: the lens removed, same camera matrix) to the stage.
``lens``
    null, or OpenCV's camera model of the raw image (the lens models): ``fx, fy, cx, cy``
    (px) and ``k1, k2, p1, p2, k3`` (and ``k4, k5, k6`` for a rational lens; absent:
    0), plus ``fitted`` (the coefficients estimated: the model's order), ``sigma``
    (their 1σ), ``base`` (the plane map's model), ``displacement_px`` (largest
    distortion over the image). ``pixel_to_stage`` undistorts first (iteratively, to
    1e-10 px), ``stage_to_pixel`` distorts last (closed form): exact inverses.
``params``, ``sigma``, ``param_names``, ``cov``
    Parameters of the model (x, y in mm, theta_deg, scale in mm/px, ...), their
    1σ, and the covariance in ``param_names`` order.
``fit``
    The ``calib fit --json`` object (model, matrix, scale, theta_deg, x, y, mirrored,
    rms, max, n_points, n_rejected, sigma).
``residuals``
    ``rms_mm``, ``max_mm`` (inliers), ``loo_rms_mm``, ``loo_max_mm`` (leave-one-out
    prediction errors), ``n_points``, ``n_inliers``, ``n_rejected``.
``points``
    One entry per point: ``index``, ``kind`` (grid | theta), ``images``, ``pixel``
    [u, v], ``scatter_px``, ``stage`` [x, y] (read back), ``commanded``, ``theta``,
    ``residual_mm`` [dx, dy], ``residual_norm_mm``, ``loo_error_mm``, ``inlier``,
    ``used`` (false for θ points, which do not enter the xy fit).
``model_comparison``
    ``rows`` (model, k, rms, max, aic, bic), ``recommended``, ``reason``, ``requested``.
``rotation_centre``
    null, or ``pixel`` [u, v] and ``pixel_sigma``, ``stage`` [x, y] mm and
    ``stage_sigma``, ``radius_px``, ``arc_deg``, ``rms_px``, ``measured_at`` (stage x, y
    of the θ points), ``n_points``.
``scale_check``
    λ from the mark's physical size against the fitted λ: ``mark_side_px``,
    ``scale_from_mark``, ``scale_fit``, ``relative_difference``, ``ok``.
``height_model``
    Optional: the camera measured at two or more heights as one pinhole camera
    (:meth:`calib.height.HeightModel.to_dict`: focal length, principal point, pose,
    covariance, ``heights_mm``); ``pixel_to_stage(uv, z=...)`` uses it.
``sigma_map``
    ``u``, ``v``, ``sigma_mm`` (len(v) × len(u)): the predicted 1σ position error over
    the field of view, beyond the marks' reach with the model's uncertainty; and
    ``data_sigma_mm``, ``model_sigma_mm`` (its two parts) and
    ``reach_px`` (the marks' convex hull; older files have only ``sigma_mm``): see
    :mod:`calib.sigmamap`.
``skipped``
    ``[{"image", "reason"}]``: frames where no usable mark was found.
``truth``
    Simulated cells: the configured ground truth and the errors against it.
``warnings``
    Human-readable warnings.
``accepted``, ``failed_checks``
    False, with the reasons, when the result failed an acceptance check of the
    configuration's ``[tolerances]`` (fit RMS, rejected fraction). :func:`load`
    refuses such a file unless asked with ``allow_failed=True``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import mount as _mount
from calib.backlash import MotionOfCalibration
from calib.errors import (
    CalibrationFileError,
    FrameMismatchError,
    InvalidInputError,
    UnknownFrameError,
)
from calib.frames import FrameGraph
from calib.lens import Lens
from calib.sigmamap import Located, SigmaMap
from calib.transform import Points, Transform2D, as_xy

__all__ = [
    "SCHEMA_NAME",
    "SCHEMA_VERSION",
    "Calibration",
    "Located",
    "Param",
    "RotationCentre",
    "load",
    "write_calibration",
    "schema_path",
]

SCHEMA_NAME = "calib.calibration"
SCHEMA_VERSION = 2
#: Versions :func:`load` reads (1: no ``lens`` key, written before the lens model).
READABLE_VERSIONS = (1, 2)

_REQUIRED = ("schema", "schema_version", "created", "mount", "model", "mirrored",
             "transforms", "params", "sigma")


def schema_path() -> Path:
    """Path of the JSON Schema of ``calibration.json`` shipped in the package."""
    return Path(__file__).resolve().parent / "schemas" / "calibration.schema.json"


@dataclass(frozen=True)
class Param:
    """A parameter value with its 1σ uncertainty."""

    value: float
    sigma: float
    unit: str = ""

    def __float__(self) -> float:
        return float(self.value)

    def __str__(self) -> str:
        u = f" {self.unit}" if self.unit else ""
        return f"{self.value:.6g} ± {self.sigma:.2g}{u}"


_UNITS = {"x": "mm", "y": "mm", "theta_deg": "deg", "scale": "mm/px", "scale_x": "mm/px",
          "scale_y": "mm/px", "shear": "", "skew": ""}


@dataclass(frozen=True)
class RotationCentre:
    """Where the θ axis is, from the θ points (fixed_camera only).

    Attributes
    ----------
    pixel, pixel_sigma : ndarray, shape (2,)
        Centre in the image and its 1σ, px.
    stage, stage_sigma : ndarray, shape (2,)
        The same point in the stage frame and its 1σ, mm.
    measured_at : ndarray, shape (2,)
        Stage x, y (mm) at which the θ points were taken.
    radius_px, arc_deg, rms_px : float
        Circle radius, angular span of the θ points, circle-fit RMS.
    """

    pixel: NDArray[np.float64]
    pixel_sigma: NDArray[np.float64]
    stage: NDArray[np.float64]
    stage_sigma: NDArray[np.float64]
    measured_at: NDArray[np.float64]
    radius_px: float
    arc_deg: float
    rms_px: float


class Calibration(MotionOfCalibration):
    """A loaded calibration: pixel ↔ stage maps, parameters with 1σ, the frame graph.

    Build with :func:`load` (or ``Calibration(dict)``). Frames: ``pixel`` and
    ``stage`` (fixed camera) or ``head`` (camera on stage, see :mod:`calib.mount`);
    add your own to :attr:`frames` (nozzle, board, feeder) and ask for any
    transform between them with :meth:`transform_between`.

    Examples
    --------
    >>> cal = load("calibration.json")                                   # doctest: +SKIP
    >>> cal.frames.add(Transform2D.from_xytheta(1.5, -2.0, 0, target="stage",
    ...                source="nozzle"), provenance="nozzle offset")   # doctest: +SKIP
    >>> cal.transform_between("nozzle", "pixel")                          # doctest: +SKIP
    """

    def __init__(self, data: dict[str, Any], *, path: str | Path | None = None) -> None:
        where = str(path) if path is not None else "calibration"
        _validate(data, where)
        self.data = data
        self.path = Path(path) if path is not None else None
        self.mount_mode: str = data["mount"]["mode"]
        self.fixed_mark_xy = np.asarray(data["mount"].get("fixed_mark_xy", [0.0, 0.0]), float)
        self.lens: Lens | None = _read_lens(data.get("lens"), where)
        source = "pixel" if self.lens is None else "undistorted"
        name = f"{_mount.target_frame(self.mount_mode)}_T_{source}"
        try:
            self.transform: Transform2D = Transform2D.from_dict(data["transforms"][name])
        except KeyError:
            raise CalibrationFileError(f"{where}: transforms lacks {name!r} (mount mode "
                                       f"{self.mount_mode})") from None
        except InvalidInputError as exc:
            raise CalibrationFileError(f"{where}: transforms.{name}: {exc}") from None
        if (self.transform.target, self.transform.source) != (
            _mount.target_frame(self.mount_mode), source
        ):
            raise CalibrationFileError(
                f"{where}: transforms.{name} has frames {self.transform.target}_T_"
                f"{self.transform.source}, expected {name}"
            )
        self.frames = FrameGraph()
        self.frames.add(self.transform, provenance=f"calibration {data.get('created', '')}")
        self._sigma = SigmaMap(data.get("sigma_map"), data.get("points"))
        from calib.height import read_height_model
        self.height_model = read_height_model(data.get("height_model"), where)

    # ------------------------------------------------------------- properties
    @property
    def model(self) -> str:
        """The transform model (``similarity``, ``affine``, ...)."""
        return str(self.data["model"])

    @property
    def mirrored(self) -> bool:
        """True when the image is mirrored against the stage."""
        return bool(self.data["mirrored"])

    @property
    def created(self) -> str:
        """ISO 8601 time the calibration was computed."""
        return str(self.data["created"])

    def _no_lens(self, name: str) -> None:
        if self.lens is not None:
            frame = _mount.target_frame(self.mount_mode)
            raise InvalidInputError(
                f"this calibration has a lens model: {name} is not a matrix (pixels are "
                f"undistorted first); use pixel_to_stage()/stage_to_pixel(), or "
                f"{frame}_T_undistorted (cal.transform) with cal.undistort(uv)"
            )

    @property
    def stage_T_pixel(self) -> Transform2D:
        """The fitted map of a fixed camera (raises for camera_on_stage, or with a lens)."""
        self._no_lens("stage_T_pixel")
        if self.mount_mode != "fixed_camera":
            raise InvalidInputError("camera_on_stage calibrations hold head_T_pixel; use "
                                    "pixel_to_stage(uv, stage_xy=...) or head_T_pixel")
        return self.transform

    @property
    def head_T_pixel(self) -> Transform2D:
        """The fitted map of a camera on the stage (raises for fixed_camera, or with a lens)."""
        self._no_lens("head_T_pixel")
        if self.mount_mode != "camera_on_stage":
            raise InvalidInputError("fixed_camera calibrations hold stage_T_pixel")
        return self.transform

    @property
    def params(self) -> dict[str, Param]:
        """Model parameters with their 1σ (x, y mm; theta_deg; scale mm/px; ...)."""
        sig = self.data.get("sigma", {})
        return {
            k: Param(float(v), float(sig.get(k, math.nan) if sig.get(k) is not None
                                     else math.nan), _UNITS.get(k, ""))
            for k, v in self.data["params"].items()
            if isinstance(v, int | float) and not isinstance(v, bool)
        }

    @property
    def cov(self) -> NDArray[np.float64] | None:
        """Covariance of the parameters in :attr:`param_names` order."""
        c = self.data.get("cov")
        return None if c is None else np.asarray(c, dtype=float)

    @property
    def param_names(self) -> list[str]:
        return list(self.data.get("param_names", []))

    @property
    def accepted(self) -> bool:
        """False when the result failed an acceptance check (see ``failed_checks``)."""
        return self.data.get("accepted") is not False

    @property
    def rehearsal(self) -> bool:
        """True for a rehearsal (a real stage, the simulated camera): of no camera."""
        return self.data.get("rehearsal") is True

    @property
    def failed_checks(self) -> list[str]:
        """Why the result was not accepted (empty when it was)."""
        return list(self.data.get("failed_checks") or [])

    @property
    def rms(self) -> float:
        """RMS residual of the inliers, mm."""
        return float(self.data.get("residuals", {}).get("rms_mm", math.nan))

    @property
    def points(self) -> list[dict[str, Any]]:
        """The point table (see the module docstring)."""
        return list(self.data.get("points", []))

    @property
    def image_size(self) -> tuple[int, int] | None:
        s = self.data.get("camera", {}).get("image_size")
        return None if s is None else (int(s[0]), int(s[1]))

    @property
    def rotation_centre(self) -> RotationCentre | None:
        """The rotation centre, when θ points were measured."""
        rc = self.data.get("rotation_centre")
        if not rc:
            return None
        # a σ is null when it is undetermined (a circle through exactly three points)
        a = lambda k: np.asarray([math.nan if x is None else x for x in rc[k]],  # noqa: E731
                                 dtype=float)
        return RotationCentre(a("pixel"), a("pixel_sigma"), a("stage"), a("stage_sigma"),
                              a("measured_at"), float(rc["radius_px"]), float(rc["arc_deg"]),
                              float(rc.get("rms_px", math.nan)))

    # ------------------------------------------------------------- mapping
    def undistort(self, uv: ArrayLike) -> NDArray[np.float64]:
        """Raw pixels -> undistorted pixels (frame of :attr:`transform`); a copy without a lens.

        Raises
        ------
        calib.lens.LensError
            A point where the lens cannot be inverted (far outside the image).
        """
        pts, single = as_xy(uv, "pixel positions")
        out = pts.copy() if self.lens is None else self.lens.undistort(pts)
        return out[0] if single else out

    def distort(self, uv: ArrayLike) -> NDArray[np.float64]:
        """Undistorted pixels -> raw pixels (inverse of :meth:`undistort`)."""
        pts, single = as_xy(uv, "undistorted pixel positions")
        out = pts.copy() if self.lens is None else self.lens.distort(pts)
        return out[0] if single else out

    def pixel_to_stage(
        self,
        uv: ArrayLike | Points,
        *,
        theta_deg: float | None = None,
        stage_xy: ArrayLike | None = None,
        with_sigma: bool = False,
        z: float | ArrayLike | None = None,
    ) -> NDArray[np.float64] | Points | Located:
        """Map pixel positions to stage positions (mm), vectorised.

        Parameters
        ----------
        uv : array_like, shape (2,) or (N, 2), or Points in frame ``pixel``
            Pixel positions (OpenCV convention; undistorted if the calibration
            used intrinsics).
        theta_deg : float, optional
            fixed_camera with a measured rotation centre: the θ at which the
            points were seen, for points carried by the θ axis. The result is
            where they are at θ = 0 (rotated back about the rotation centre).
        stage_xy : array_like, shape (2,) or (N, 2), optional
            camera_on_stage (required): where the stage was when the image was
            taken. fixed_camera with ``theta_deg``: the stage x, y at that time
            (default: where the θ points were measured).
        with_sigma : bool
            Also return each point's predicted 1σ and whether it is extrapolated
            (beyond the marks' reach, where the σ includes the model's uncertainty):
            a :class:`Located` ``(xy, sigma_mm, extrapolated)``.
        z : float or array_like, optional
            The height (mm) of what is seen, with a ``height_model`` (the camera measured
            at two or more heights): the map and its 1σ at that height; ``extrapolated``
            also flags heights far outside the measured ones. Default: the plane of the
            2D map (the height the calibration was made at).

        Returns
        -------
        ndarray, same shape as ``uv``, or Points in frame ``stage``; with
        ``with_sigma`` a :class:`Located` of it, the σ (mm) and the flags

        Raises
        ------
        FrameMismatchError
            ``uv`` is Points in another frame than ``pixel``.
        InvalidInputError
            Bad shapes, or ``theta_deg``/``stage_xy`` not applicable here.
        """
        xy, single, is_points = _take(uv, "pixel")
        uv_in = xy
        if self.lens is not None:
            xy = self.lens.undistort(xy)
        if z is not None:
            from calib.height import at_height
            return at_height(self, xy, uv_in, z, stage_xy, theta_deg, with_sigma, single,
                             is_points)
        if theta_deg is not None:
            out = self._derotate(xy, float(theta_deg), stage_xy)
        else:
            out = _mount.pixel_to_stage(self.mount_mode, self.transform, xy, stage_xy)
        res: NDArray[np.float64] | Points = (Points(out, "stage") if is_points else
                                             out[0] if single else out)
        if not with_sigma:
            return res
        sig, ext = self.predict_sigma(uv_in), self.extrapolated(uv_in)
        return Located(res, sig[0] if single else sig, ext[0] if single else ext)

    def stage_to_pixel(
        self, xy: ArrayLike | Points, *, stage_xy: ArrayLike | None = None,
        z: float | ArrayLike | None = None,
    ) -> NDArray[np.float64] | Points:
        """Map stage positions (mm) to pixel positions, vectorised.

        Parameters
        ----------
        xy : array_like, shape (2,) or (N, 2), or Points in frame ``stage``
        stage_xy : array_like, optional
            camera_on_stage (required): where the stage (and camera) is.
        z : float or array_like, optional
            The points' height (mm), with a ``height_model``.

        Returns
        -------
        ndarray, same shape as ``xy``, or Points in frame ``pixel``
        """
        pts, single, is_points = _take(xy, "stage")
        if z is not None:
            from calib.height import to_pixel_at_height
            out = to_pixel_at_height(self, pts, z, stage_xy)
        else:
            out = _mount.stage_to_pixel(self.mount_mode, self.transform, pts, stage_xy)
        if self.lens is not None:
            out = self.lens.distort(out)
        if is_points:
            return Points(out, "pixel")
        return out[0] if single else out

    def _derotate(self, uv: NDArray[np.float64], theta_deg: float,
                  stage_xy: ArrayLike | None) -> NDArray[np.float64]:
        rc = self.rotation_centre
        if self.mount_mode != "fixed_camera":
            raise InvalidInputError("theta_deg applies to fixed_camera calibrations only")
        if rc is None:
            raise InvalidInputError("theta_deg needs a rotation centre: this calibration "
                                    "has no θ points (pattern.theta_deg)")
        c = rc.stage if stage_xy is None else (
            rc.stage + _mount.stage_positions(stage_xy, uv.shape[0]) - rc.measured_at
        )
        p = self.transform.apply(uv)
        th = math.radians(-theta_deg)
        r = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        return c + (p - c) @ r.T

    def transform_between(self, target: str, source: str) -> Transform2D:
        """``target_T_source`` through the frame graph (pixel, stage/head, your frames).

        Target first, like every transform name here: ``transform_between("nozzle",
        "pixel")`` returns ``nozzle_T_pixel``, which maps pixel points to nozzle
        coordinates (``nozzle_T_pixel @ Points(uv, "pixel")`` is in frame ``nozzle``).

        Parameters
        ----------
        target, source : str
            Frame names: the result maps points in ``source`` to points in ``target``.

        Returns
        -------
        Transform2D
            ``target_T_source``, composed along the graph's path (inverses as needed).

        Raises
        ------
        UnknownFrameError
            A frame not in the graph. For camera_on_stage, ``stage`` is there only once
            you add ``stage_T_head`` for a stage position (the head moves with it).
        """
        if self.lens is not None and "pixel" in (target, source) and "pixel" not in self.frames:
            raise UnknownFrameError(
                f"no transform {target}_T_{source}: this calibration has a lens model, so raw "
                "pixels reach the other frames only through the lens (not a matrix); the frame "
                "graph holds the frame 'undistorted' instead: use cal.undistort(uv) with "
                "transform_between(..., 'undistorted'), or pixel_to_stage()"
            )
        try:
            return self.frames.get(target, source)
        except UnknownFrameError as exc:
            if (self.mount_mode == "camera_on_stage" and "stage" in (target, source)
                    and "stage" not in self.frames):
                raise UnknownFrameError(
                    f"{exc}; with the camera on the stage the head frame moves with the "
                    "carriage: add stage_T_head for the stage position s first, "
                    "cal.frames.add(Transform2D.from_xytheta(sx, sy, 0, target=\"stage\", "
                    "source=\"head\"), replace=True), or use pixel_to_stage(uv, stage_xy=s)"
                ) from None
            raise

    def predict_sigma(self, uv: ArrayLike) -> NDArray[np.float64]:
        """Predicted 1σ position error (mm) of the map at pixel positions.

        Interpolated from ``sigma_map`` (:mod:`calib.sigmamap`): the fit's covariance,
        and beyond the marks' reach (:meth:`extrapolated`) the model's uncertainty there
        (how much models that fit the marks equally well disagree, e.g. lens orders).

        Parameters
        ----------
        uv : array_like, shape (2,) or (N, 2)

        Returns
        -------
        ndarray, shape (N,)
        """
        pts, _ = as_xy(uv, "pixel positions")
        return self._sigma.sigma(pts)

    def extrapolated(self, uv: ArrayLike) -> NDArray[np.bool_]:
        """True for pixel positions beyond the marks' reach (outside the convex hull of
        the fit's inlier points): the map is extrapolated there, shape (N,)."""
        pts, _ = as_xy(uv, "pixel positions")
        return self._sigma.extrapolated(pts)

    # ------------------------------------------------------------- output
    def to_dict(self) -> dict[str, Any]:
        """The calibration.json content."""
        return self.data

    def summary(self) -> str:
        """A few lines for a person."""
        p = self.params
        lines = [f"{self.transform.target}_T_pixel  model {self.model}"
                 f"{', mirrored' if self.mirrored else ''}  ({self.mount_mode})"]
        lines += [f"  {k:10s} {v}" for k, v in p.items()]
        lines.append(f"  rms {self.rms * 1000:.2f} µm over "
                     f"{self.data.get('residuals', {}).get('n_inliers', '?')} points")
        return "\n".join(lines)

    def __repr__(self) -> str:
        return (f"Calibration({self.transform.target}_T_pixel, model={self.model!r}, "
                f"mount={self.mount_mode!r}, rms={self.rms * 1000:.3g} µm)")


def _take(pts: ArrayLike | Points, frame: str) -> tuple[NDArray[np.float64], bool, bool]:
    if isinstance(pts, Points):
        if pts.frame != frame:
            raise FrameMismatchError(
                f"expected points in frame {frame!r}, got points in frame {pts.frame!r}"
            )
        return np.array(pts.xy), False, True
    try:
        xy, single = as_xy(pts, f"{frame} positions")
    except InvalidInputError:
        raise
    except (TypeError, ValueError):
        raise InvalidInputError(f"{frame} positions must be numbers of shape (2,) or (N, 2), "
                                f"got {pts!r:.80}") from None
    return xy, single, False


def _read_lens(d: Any, where: str) -> Lens | None:
    """The ``lens`` block as a :class:`~calib.lens.Lens` (None when absent or null)."""
    if d is None:
        return None
    if not isinstance(d, dict):
        raise CalibrationFileError(f"{where}: lens must be an object or null, got {d!r:.60}")
    keys = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    missing = [k for k in keys if k not in d]
    if missing:
        raise CalibrationFileError(f"{where}: lens lacks key(s) {', '.join(missing)}")
    try:
        return Lens(**{k: d[k] for k in (*keys, "k4", "k5", "k6") if k in d})
    except InvalidInputError as exc:
        raise CalibrationFileError(f"{where}: lens: {exc}") from None


def _validate(d: Any, where: str) -> None:
    """Check what a :class:`Calibration` needs: identification, the keys it reads, the mode.

    Raises
    ------
    CalibrationFileError
        Naming ``where`` (the file) and the field, with what was expected.
    """
    if not isinstance(d, dict):
        raise CalibrationFileError(f"{where}: expected a JSON object at the top level")
    if d.get("schema") != SCHEMA_NAME:
        raise CalibrationFileError(f"{where}: not a calibration file (schema "
                                   f"{d.get('schema')!r}, expected {SCHEMA_NAME!r})")
    if d.get("schema_version") not in READABLE_VERSIONS:
        raise CalibrationFileError(
            f"{where}: unsupported schema_version {d.get('schema_version')!r} (this calib "
            f"reads versions {', '.join(map(str, READABLE_VERSIONS))})"
        )
    if d.get("schema_version") == 1 and d.get("lens") is not None:
        raise CalibrationFileError(f"{where}: schema_version 1 has no 'lens' key (found one)")
    missing = [k for k in _REQUIRED if k not in d]
    if missing:
        raise CalibrationFileError(f"{where}: missing key(s) {', '.join(missing)}")
    mode = d["mount"].get("mode") if isinstance(d["mount"], dict) else None
    if mode not in _mount.MODES:
        raise CalibrationFileError(f"{where}: mount.mode must be one of {_mount.MODES}, got "
                                   f"{mode!r}")


def validate_file(d: Any, where: str) -> None:
    """Check a whole ``calibration.json``: the JSON Schema, then numeric sanity.

    Done by :func:`load` (and before :func:`write_calibration` writes), so every command
    that reads a calibration refuses a hand-edited one naming the field.

    Raises
    ------
    CalibrationFileError
        Naming ``where`` (the file) and the field, with what was expected.
    """
    _validate(d, where)
    _check_schema(d, where)
    _check_numbers(d, where)


def _field(path: Any) -> str:
    """``params.scale``, ``points[3].pixel``: a JSON path as a person writes it."""
    out = ""
    for k in path:
        out += f"[{k}]" if isinstance(k, int) else (f".{k}" if out else str(k))
    return out or "(top level)"


_validator_cache: list[Any] = []


def _schema_validator() -> Any:
    if not _validator_cache:
        import jsonschema

        schema = json.loads(schema_path().read_text(encoding="utf-8"))
        _validator_cache.append(jsonschema.Draft202012Validator(schema))
    return _validator_cache[0]


def _most_relevant(err: Any) -> Any:
    """Descend into a ``oneOf`` (value or null) to the branch the value was meant for."""
    from jsonschema.exceptions import best_match

    while err.context:
        meant = [c for c in err.context
                 if not (c.validator == "type" and not list(c.relative_path))]
        if not meant:
            break
        err = best_match(meant)
    return err


def _check_schema(d: dict[str, Any], where: str) -> None:
    from jsonschema.exceptions import best_match

    err = best_match(_schema_validator().iter_errors(d))
    if err is None:
        return
    err = _most_relevant(err)
    path = list(err.absolute_path)
    if err.validator == "required":
        msg = err.message.replace(" is a required property", "")
        raise CalibrationFileError(f"{where}: {_field(path)}: missing key {msg}")
    if err.validator == "additionalProperties" and not path:
        raise CalibrationFileError(f"{where}: unknown top-level key(s): {err.message}")
    value = json.dumps(err.instance, default=str)
    value = value if len(value) <= 60 else value[:57] + "..."
    expected = {
        "type": lambda: f"expected {_or(err.validator_value)}",
        "enum": lambda: f"expected one of {', '.join(map(str, err.validator_value))}",
        "const": lambda: f"expected {err.validator_value!r}",
    }.get(err.validator, lambda: err.message if len(err.message) < 160
          else f"fails the schema's {err.validator!r} rule ({err.validator_value!r:.60})")()
    raise CalibrationFileError(f"{where}: {_field(path)}: {expected}, got {value} (the layout "
                               f"is calib/schemas/{schema_path().name})")


def _or(types: Any) -> str:
    names = {"number": "a number", "integer": "an integer", "string": "a string",
             "boolean": "true or false", "null": "null", "array": "an array",
             "object": "an object"}
    ts = [types] if isinstance(types, str) else list(types)
    return " or ".join(names.get(t, t) for t in ts)


def _plane_projective(model: str) -> bool:
    """Whether the model's stored plane map is a general homography (the model says so:
    ``plane_projective`` of the fit plug-in protocol, :class:`calib.fit.Model`)."""
    from calib.fit.registry import get_model

    return bool(get_model(model).plane_projective)


def _check_numbers(d: dict[str, Any], where: str) -> None:
    """Numeric sanity the schema cannot express (NaN/inf, shapes, agreement with the matrix)."""

    def fail(field: str, why: str) -> CalibrationFileError:
        return CalibrationFileError(f"{where}: {field}: {why}")

    def finite(field: str, v: Any) -> NDArray[np.float64]:
        a = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(a)):
            raise fail(field, "expected finite numbers (NaN or Infinity found)")
        return a

    source = "pixel" if d.get("lens") is None else "undistorted"
    name = f"{_mount.target_frame(d['mount']['mode'])}_T_{source}"
    if name not in d["transforms"]:
        raise fail("transforms", f"lacks {name!r} (mount mode {d['mount']['mode']})")
    m = finite(f"transforms.{name}.matrix", d["transforms"][name]["matrix"])
    det = float(np.linalg.det(m))
    if not abs(det) > 1e-300:
        raise fail(f"transforms.{name}.matrix", "is singular (determinant 0): it maps the "
                   "image onto a line or a point")
    projective = _plane_projective(d["model"])
    if not projective and not np.allclose(m[2], [0.0, 0.0, 1.0], rtol=0, atol=1e-12):
        raise fail(f"transforms.{name}.matrix", f"last row must be [0, 0, 1] for model "
                   f"{d['model']!r} (its plane map is affine), got {m[2].tolist()}")
    if bool(d["mirrored"]) != (det < 0):
        raise fail("mirrored", f"is {str(d['mirrored']).lower()} but the matrix "
                   f"{'flips' if det < 0 else 'keeps'} handedness (determinant {det:.3g})")
    for k in ("x", "y", "theta_deg", "scale"):
        v = d["params"][k]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise fail(f"params.{k}", f"expected a finite number, got {json.dumps(v)}")
    for k, v in d["sigma"].items():
        if isinstance(v, int | float) and not isinstance(v, bool) and v < 0:
            raise fail(f"sigma.{k}", f"expected a 1σ >= 0 (or null), got {v}")
    if not projective:
        # every stored parameter the matrix determines must agree with it (a hand edit of
        # one of them would make the exports disagree with the map)
        truth = Transform2D(m, name.split("_T_")[0], source).params()
        for k, ref in truth.items():
            v = d["params"].get(k)
            if k == "mirrored" or isinstance(v, bool) or not isinstance(v, int | float):
                continue
            diff = abs(v - ref)
            if k == "theta_deg":
                diff = abs((v - ref + 180.0) % 360.0 - 180.0)
            if diff > 1e-6 * max(1.0, abs(ref)):
                raise fail(f"params.{k}", f"{v!r} disagrees with the matrix "
                           f"transforms.{name} ({ref:.10g}): edit both or neither")
    names = d.get("param_names") or []
    cov = d.get("cov")
    if cov is not None:
        try:
            c = np.asarray([[math.nan if x is None else x for x in row] for row in cov], float)
        except (TypeError, ValueError):
            raise fail("cov", "expected a square matrix of numbers") from None
        n = len(names)
        if c.shape != (n, n):
            raise fail("cov", f"expected {n}×{n} (param_names has {n} names), got shape "
                       f"{'×'.join(map(str, c.shape))}")
        diag = np.diag(c)
        if np.any(diag[np.isfinite(diag)] < 0):
            raise fail("cov", "negative variance on the diagonal")
    sm = d.get("sigma_map")
    if sm:
        u = finite("sigma_map.u", sm["u"])
        v = finite("sigma_map.v", sm["v"])
        for axis, a in (("u", u), ("v", v)):
            if np.any(np.diff(a) <= 0):
                raise fail(f"sigma_map.{axis}", "expected strictly increasing positions")
        try:
            s = np.asarray(sm["sigma_mm"], dtype=float)
        except (TypeError, ValueError):
            raise fail("sigma_map.sigma_mm", "expected len(v) rows of len(u) numbers") from None
        if s.shape != (v.size, u.size):
            raise fail("sigma_map.sigma_mm", f"expected {v.size}×{u.size} (len(v)×len(u)), "
                       f"got shape {'×'.join(map(str, s.shape))}")
        if not np.all(np.isfinite(s) & (s >= 0)):
            raise fail("sigma_map.sigma_mm", "expected finite values >= 0")
    rc = d.get("rotation_centre")
    if rc:
        for k in ("pixel", "stage", "measured_at", "radius_px"):
            finite(f"rotation_centre.{k}", rc[k])
    for i, pt in enumerate(d.get("points") or []):
        finite(f"points[{i}].pixel", pt["pixel"])
        finite(f"points[{i}].stage", pt["stage"])
    try:
        datetime.fromisoformat(str(d["created"]))
    except ValueError:
        raise fail("created", f"expected an ISO 8601 time, got {d['created']!r}") from None


#: What a rehearsal calibration is, in the words every refusal of one uses.
REHEARSAL_WORDS = ("this is a REHEARSAL calibration (the real stage with the simulated camera: "
                   "its numbers come from rendered images, not from the machine's camera); "
                   "calibrate with the real camera (camera.source) for use")


def load(path: str | Path, *, allow_failed: bool = False,
         allow_rehearsal: bool = False) -> Calibration:
    """Load a ``calibration.json``.

    Parameters
    ----------
    path : str or Path
        The file (or a session folder containing ``calibration.json``).
    allow_failed : bool
        Also load a calibration that failed its acceptance checks (for reports and
        diagnosis; never for production use).
    allow_rehearsal : bool
        Also load a rehearsal (a real stage with the simulated camera: ``rehearsal`` in
        the file), whose numbers come from rendered images, not from any camera.

    Raises
    ------
    CalibrationFileError
        Missing file, invalid JSON (with line and column), wrong schema or version, a
        field that breaks the JSON Schema or numeric sanity (NaN, a singular matrix,
        ``params`` or ``mirrored`` disagreeing with the matrix, a ``cov`` of the wrong
        shape; the message names the field), or a calibration that failed its
        acceptance checks (unless ``allow_failed``), or a rehearsal (unless
        ``allow_rehearsal``).
    """
    p = Path(path)
    if p.is_dir():
        p = p / "calibration.json"
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationFileError(f"{p}: no such calibration file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationFileError(f"{p}: cannot read: {exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationFileError(f"{p}:{exc.lineno}:{exc.colno}: invalid JSON: "
                                   f"{exc.msg}") from None
    except RecursionError:
        raise CalibrationFileError(f"{p}: invalid calibration: nested too deeply to "
                                   "read") from None
    validate_file(data, str(p))
    cal = Calibration(data, path=p)
    if not allow_rehearsal and cal.rehearsal:
        raise CalibrationFileError(f"{p}: {REHEARSAL_WORDS}; pass allow_rehearsal=True to "
                                   "inspect it anyway")
    if not allow_failed and data.get("accepted") is False:
        reasons = "; ".join(data.get("failed_checks") or ["no reason recorded"])
        raise CalibrationFileError(
            f"{p}: this calibration failed its acceptance checks ({reasons}); "
            "re-run the session, or pass allow_failed=True to inspect it anyway"
        )
    return cal


def write_calibration(path: str | Path, data: dict[str, Any], *,
                      reads: Any = (), recordings: Any = ()) -> Path | None:
    """Write ``calibration.json`` atomically, never overwriting one silently.

    The rule of every output (:mod:`calib.output`): an existing file is first kept as
    ``calibration.<its created time>.json`` (or its modification time), and that name is
    returned so the caller can say so; ``-`` or ``/dev/stdout`` writes to standard
    output; a device, named pipe or folder is refused, as are ``reads`` (files the caller
    reads) and the own files of ``recordings``.

    Returns
    -------
    Path or None
        Where the previous calibration was kept, or None when there was none.

    Raises
    ------
    CalibrationFileError
        ``path`` is a folder, a device or a pipe, an input or a recording's own file, its
        folder does not exist, or the file cannot be written.
    """
    from calib.output import check_output, write_output
    from calib.recording import json_text

    validate_file(data, str(path))  # validate before writing anything
    Calibration(data, path=path)
    out = check_output(path, option="the calibration", reads=reads,
                       recordings=recordings, example="calibration.json",
                       error=CalibrationFileError)
    return write_output(out, json_text(data), stamp=_created_stamp,
                        error=CalibrationFileError)


def _created_stamp(p: Path) -> str | None:
    """A calibration's backup is named for the time it was created (None: unknown)."""
    try:
        stamp = str(json.loads(p.read_text(encoding="utf-8")).get("created", ""))
        return datetime.fromisoformat(stamp).strftime("%Y%m%dT%H%M%S")
    except (ValueError, OSError, AttributeError, json.JSONDecodeError, UnicodeDecodeError):
        return None
