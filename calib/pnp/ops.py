"""The operations a vision team needs, frame-checked and with 1σ.

All take and return stage mm and degrees; pixel inputs may be plain arrays or
:class:`~calib.transform.Points` in the right frame (``downpixel`` for the head
camera, ``uppixel`` for the bottom camera; a point in another frame raises
:class:`~calib.errors.FrameMismatchError`). Pixels are the camera's raw pixels, as
its detector gives them: a camera calibrated with a lens (``links.lenses``) maps them
through it (undistort, then the link's similarity), its coefficients' uncertainty
included in every 1σ; a tilted camera's keystone (``links.keystones``) likewise
(undistort, rectify, then the similarity). Uncertainties come from the links' joint
covariance (:class:`~calib.pnp.geometry.CellLinks`) plus the measurement's own noise,
propagated through the same functions by a numerical Jacobian.

>>> cal = CellCalibration.load("runs/pnp-.../cell_calibration.json")   # doctest: +SKIP
>>> move = cal.nozzle_over([320.0, 240.0], head_xy=(50, 40))             # doctest: +SKIP
>>> part = cal.part_on_nozzle(det.center, corners=det.corners, head_xy=s, theta_deg=0)
>>> place = cal.place(part, target_xy=(80, 60), target_deg=90)           # doctest: +SKIP
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import CalibrationFileError, FrameMismatchError, InvalidInputError
from calib.pnp.geometry import CellLinks, jacobian_steps, numeric_jacobian, rot
from calib.transform import Points

__all__ = ["CellCalibration", "HeadMove", "PartOnNozzle", "angle_from_corners"]

FloatArray = NDArray[np.float64]

#: Schema of the calibration file ``calib cell`` writes.
CELL_SCHEMA = "calib.cell_calibration"
CELL_VERSION = 1


def _xy(value: ArrayLike | Points, frame: str, what: str) -> FloatArray:
    if isinstance(value, Points):
        if value.frame != frame:
            raise FrameMismatchError(f"{what} must be in frame {frame!r}, got points in "
                                     f"frame {value.frame!r}")
        value = value.xy
    a = np.asarray(value, dtype=float).reshape(-1)
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{what}: expected one finite point (x, y), got {value!r}")
    return a


def angle_from_corners(corners: ArrayLike) -> float:
    """Direction of a detected mark's printed x axis in the image, degrees.

    ``corners`` in the detector's order (top-left, top-right, bottom-right,
    bottom-left of the mark as printed), shape (4, 2), pixels.
    """
    c = np.asarray(corners, dtype=float).reshape(4, 2)
    d = (c[1] + c[2]) / 2 - (c[0] + c[3]) / 2
    return math.degrees(math.atan2(d[1], d[0]))


@dataclass(frozen=True)
class HeadMove:
    """A head position and θ to command, with 1σ.

    Attributes
    ----------
    xy : ndarray, shape (2,)
        Head position, stage mm.
    theta_deg : float
    cov : ndarray, shape (3, 3)
        Covariance of (x mm, y mm, θ deg).
    approach : dict or None
        How the move must be made for the calibration to hold (the calibration's
        ``motion.approach``: ``mode`` one_sided / direct, ``direction`` per axis,
        ``overshoot_mm``, ``overshoot_deg``, ``text``): with backlash, a target reached by a
        last move from the other side lands the play away. One-sided: end the move with a
        last leg in ``direction`` from ``overshoot`` before it (``calib.pnp.head.CellHead.goto``
        does). None: a calibration made before the approach was recorded.
    extrapolated : bool
        ``board_mm`` put the point far outside the heights the head camera was measured at
        (:attr:`calib.height.HeightModel.reach_z`): its σ is the height model's
        extrapolation.
    """

    xy: FloatArray
    theta_deg: float
    cov: FloatArray
    approach: dict[str, Any] | None = None
    extrapolated: bool = False

    @property
    def sigma(self) -> FloatArray:
        """1σ of (x, y, θ): mm, mm, degrees."""
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0))

    @property
    def point(self) -> Points:
        return Points(self.xy, "stage")


@dataclass(frozen=True)
class PartOnNozzle:
    """A part measured by the bottom camera: where it sits on the nozzle.

    Attributes
    ----------
    offset_xy : ndarray, shape (2,)
        The part's centre relative to the θ axis, in the nozzle frame (mm): where it is
        relative to the axis when θ = 0.
    rotation_deg : float
        The part's angle minus θ: its angle in stage coordinates at θ = 0.
    cov : ndarray, shape (3, 3)
        Covariance of (x mm, y mm, rotation deg).
    measurement : tuple
        (centre uv, image angle deg, head xy, θ deg, their noise) it was computed from.
    extrapolated : bool
        ``part_mm`` put the part's mark far outside the heights the bottom camera was
        measured at (:attr:`calib.height.HeightModel.reach_z`): its σ is the height
        model's extrapolation.
    """

    offset_xy: FloatArray
    rotation_deg: float
    cov: FloatArray
    measurement: tuple[Any, ...]
    extrapolated: bool = False

    @property
    def sigma(self) -> FloatArray:
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0))


# ----------------------------------------------------------------------- pure maps
def _over(links: CellLinks, v: FloatArray, uv: FloatArray, s: FloatArray,
          theta_deg: float) -> FloatArray:
    p = s + links.downpixel_to_head(uv, v)
    return p - v[8:10] - rot(math.radians(theta_deg)) @ v[10:12]


def _ideal_direction(links: CellLinks, camera: str, v: FloatArray, uv: FloatArray,
                     angle: float) -> FloatArray:
    """A direction (radians in the raw image) at raw pixel ``uv`` as an ideal-pixel vector."""
    d = np.array([math.cos(angle), math.sin(angle)])
    if links.maps_raw(camera):
        return d
    h = 0.5
    ends = links.ideal(camera, np.vstack([uv + h * d, uv - h * d]), v)
    return (ends[0] - ends[1]) / (2 * h)


def _part(links: CellLinks, v: FloatArray, m: FloatArray) -> FloatArray:
    """m = (u, v, image angle rad, head x, head y, θ rad) -> (ox, oy, rotation rad)."""
    u = links.stage_T_uppixel_of(v)
    p = links.uppixel_to_stage(m[0:2], v)
    d = u.linear @ _ideal_direction(links, "up", v, m[0:2], float(m[2]))
    phi = math.atan2(d[1], d[0])
    o = rot(-m[5]) @ (p - m[3:5] - v[8:10])
    return np.array([o[0], o[1], phi - m[5]])


def _place(v: FloatArray, part: FloatArray, target: FloatArray) -> FloatArray:
    """part (ox, oy, rot rad), target (x, y, φ rad) -> head (x, y, θ rad)."""
    th = target[2] - part[2]
    s = target[:2] - v[8:10] - rot(th) @ part[:2]
    return np.array([s[0], s[1], th])


_M_STEPS = np.array([1e-3, 1e-3, 1e-5, 1e-4, 1e-4, 1e-6])


class CellCalibration:
    """A calibrated cell: the links and the operations on them.

    Parameters
    ----------
    links : CellLinks
    stage_sigma_mm : float
        1σ per axis of one head positioning (repeatability), added where a single
        move enters a result.
    meta : dict, optional
        The rest of the calibration file (steps, loop closures, ...).
    """

    def __init__(self, links: CellLinks, *, stage_sigma_mm: float = 0.0,
                 meta: dict[str, Any] | None = None) -> None:
        self.links = links
        self.stage_sigma_mm = float(stage_sigma_mm)
        self.meta = dict(meta or {})

    # ------------------------------------------------------------------ file
    @classmethod
    def load(cls, path: str | Path, *, allow_rehearsal: bool = False) -> CellCalibration:
        """Read a ``cell_calibration.json`` written by ``calib cell``.

        Parameters
        ----------
        allow_rehearsal : bool
            Also read a rehearsal's (a real controller with simulated cameras:
            ``rehearsal`` in the file), whose links come from rendered images.

        Raises
        ------
        CalibrationFileError
            Missing, not JSON, another schema, or malformed links (names the file); a
            rehearsal unless ``allow_rehearsal``.
        """
        p = Path(path)
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise CalibrationFileError(f"{p}: no such calibration file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CalibrationFileError(f"{p}: not a readable JSON file ({exc})") from None
        cal = cls.from_dict(d, where=str(p))
        if d.get("rehearsal") is True and not allow_rehearsal:
            raise CalibrationFileError(
                f"{p}: this is a REHEARSAL cell calibration (a real controller with the "
                "simulated cameras: its links come from rendered images, not from the "
                "machine's cameras); calibrate with the real cameras for use, or pass "
                "allow_rehearsal=True to inspect it anyway")
        return cal

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, where: str = "calibration") -> CellCalibration:
        if not isinstance(d, dict) or d.get("schema") != CELL_SCHEMA:
            raise CalibrationFileError(f"{where}: not a cell calibration (schema "
                                       f"{d.get('schema') if isinstance(d, dict) else None!r})")
        try:
            links = CellLinks.from_dict(d["links"], where=f"{where}: links")
        except (KeyError, InvalidInputError) as exc:
            raise CalibrationFileError(f"{where}: {exc}") from None
        return cls(links, stage_sigma_mm=float(d.get("stage_sigma_mm", 0.0)), meta=d)

    @property
    def approach(self) -> dict[str, Any] | None:
        """How the calibration's moves approached their points (``motion.approach`` of the
        file: ``mode``, ``direction``, ``overshoot_mm``, ``overshoot_deg``, ``text``): every
        returned :class:`HeadMove` holds for moves made the same way; None in a file made
        before it was recorded."""
        return (self.meta.get("motion") or {}).get("approach")

    @property
    def backlash(self) -> dict[str, Any] | None:
        """The backlash the cell measured (``motion.backlash``: ``x``, ``y`` in mm, ``theta``
        in degrees, each ``{value, sigma, n}``: the total play), or None."""
        return (self.meta.get("motion") or {}).get("backlash")

    # ------------------------------------------------------------------ operations
    def nozzle_over(self, uv: ArrayLike | Points, *, head_xy: ArrayLike | Points,
                    theta_deg: float = 0.0, uv_sigma_px: float = 0.0,
                    board_mm: float = 0.0) -> HeadMove:
        """The head position that brings the nozzle tip (at θ) over a point the head camera sees.

        Parameters
        ----------
        uv : (2,) or Points in frame ``downpixel``
            Where the head camera sees the point.
        head_xy : (2,) or Points in frame ``stage``
            Where the head was when it saw it.
        theta_deg : float
            The nozzle's θ at the pick (the runout turns with it).
        uv_sigma_px : float
            1σ per axis of the detected point.
        board_mm : float
            How far above the height the head camera was calibrated at (the slide's top at
            its park place) the point lies: a board's top. Needs the head camera measured at
            two heights (``height_models.down``: a ``[spacer]``); the 1σ then includes the
            height model's, and ``extrapolated`` flags a height far outside the measured ones.

        Raises
        ------
        InvalidInputError
            ``board_mm`` without a height model, or not finite.
        """
        uv = _xy(uv, "downpixel", "uv")
        s = _xy(head_xy, "stage", "head_xy")
        uv, extra, far = self._to_board(uv, board_mm)
        v = self.links.values
        out = _over(self.links, v, uv, s, theta_deg)
        jl = numeric_jacobian(lambda x: _over(self.links, x, uv, s, theta_deg), v,
                              jacobian_steps(v, self.links.names))
        cov2 = jl @ self.links.cov @ jl.T + np.eye(2) * self.stage_sigma_mm**2
        if uv_sigma_px:
            lin = numeric_jacobian(lambda x: self.links.downpixel_to_head(x), uv,
                                   np.full(2, 1e-3))
            cov2 = cov2 + lin @ lin.T * uv_sigma_px**2
        cov = np.zeros((3, 3))
        cov[:2, :2] = cov2 + np.eye(2) * extra**2 / 2  # the height correction's (radial σ)
        return HeadMove(out, float(theta_deg), cov, self.approach, far)

    def _to_board(self, uv: FloatArray, board_mm: float) -> tuple[FloatArray, float, bool]:
        """Raw head camera pixels of a point ``board_mm`` above the calibrated height -> the
        raw pixels where the same stage point would be seen at that height (what the 2D
        link maps), the height correction's 1σ (mm, radial), and whether it extrapolates."""
        if not math.isfinite(float(board_mm)):
            raise InvalidInputError(f"board_mm must be a finite height (mm), got {board_mm!r}")
        if not board_mm:
            return uv, 0.0, False
        from calib.pnp.heights import need_model, shift_sigma_mm, to_calibrated_height

        hm, z_cal = need_model(self.meta, "down")
        z = z_cal + float(board_mm)
        lens = self.links.lens("down")  # the height model is of ideal pixels
        ideal = np.atleast_2d(uv) if lens is None else lens.undistort(np.atleast_2d(uv))
        out = to_calibrated_height(hm, z_cal, ideal, z)
        out = out if lens is None else lens.distort(out)
        extra = float(shift_sigma_mm(hm, z_cal, ideal, z)[0])
        return np.asarray(out, float).reshape(-1)[:2], extra, bool(hm.extrapolated_z(z))

    def part_on_nozzle(self, center_uv: ArrayLike | Points, *, head_xy: ArrayLike | Points,
                       theta_deg: float, angle_px_deg: float | None = None,
                       corners: ArrayLike | None = None, uv_sigma_px: float = 0.0,
                       angle_sigma_deg: float = 0.0, part_mm: float = 0.0) -> PartOnNozzle:
        """From the bottom camera's view of a part on the nozzle: its offset and rotation.

        Parameters
        ----------
        center_uv : (2,) or Points in frame ``uppixel``
            The part's centre in the bottom camera image.
        head_xy : (2,) or Points in frame ``stage``
            Head position at the capture; ``theta_deg`` the nozzle's θ.
        angle_px_deg, corners
            The part's printed x axis in the image (degrees), or the detector's corners
            (:func:`angle_from_corners`); one of the two.
        uv_sigma_px, angle_sigma_deg : float
            Measurement noise of the centre (per axis) and of the angle.
        part_mm : float
            How far below the height the bottom camera was calibrated at the part's mark is
            seen (its underside: its thickness). Needs the bottom camera measured at two
            heights (``height_models.up``: ``steps.up_second_z``); the 1σ then includes the
            height model's.

        Raises
        ------
        InvalidInputError
            ``part_mm`` without a height model.
        """
        c = _xy(center_uv, "uppixel", "center_uv")
        extra, far = 0.0, False
        if part_mm:
            from calib.pnp.heights import need_model, shift_sigma_mm, to_calibrated_height

            if not math.isfinite(float(part_mm)):
                raise InvalidInputError(f"part_mm must be a finite thickness (mm), got {part_mm!r}")
            hm, z_cal = need_model(self.meta)
            z = z_cal - float(part_mm)
            far = bool(hm.extrapolated_z(z))
            lens = self.links.lens("up")  # the height model is of ideal pixels

            def shifted(uv: ArrayLike) -> NDArray[np.float64]:
                ideal = np.atleast_2d(uv) if lens is None else lens.undistort(np.atleast_2d(uv))
                out = to_calibrated_height(hm, z_cal, ideal, z)
                return out if lens is None else lens.distort(out)

            c0 = c if lens is None else lens.undistort(np.atleast_2d(c))[0]
            c = shifted(c)[0]
            if corners is not None and angle_px_deg is None:
                corners = shifted(corners)
            extra = float(shift_sigma_mm(hm, z_cal, c0, z)[0])
        s = _xy(head_xy, "stage", "head_xy")
        if angle_px_deg is None:
            if corners is None:
                raise InvalidInputError("part_on_nozzle needs angle_px_deg or corners")
            angle_px_deg = angle_from_corners(corners)
        m = np.array([c[0], c[1], math.radians(angle_px_deg), s[0], s[1],
                      math.radians(theta_deg)])
        cov_m = np.diag([uv_sigma_px**2, uv_sigma_px**2, math.radians(angle_sigma_deg)**2,
                         self.stage_sigma_mm**2, self.stage_sigma_mm**2, 0.0])
        v = self.links.values
        out = _part(self.links, v, m)
        jl = numeric_jacobian(lambda x: _part(self.links, x, m), v,
                              jacobian_steps(v, self.links.names))
        jm = numeric_jacobian(lambda x: _part(self.links, v, x), m, _M_STEPS)
        cov = jl @ self.links.cov @ jl.T + jm @ cov_m @ jm.T
        cov[:2, :2] += np.eye(2) * extra**2 / 2  # the height correction's (radial σ)
        k = np.diag([1.0, 1.0, math.degrees(1.0)])
        return PartOnNozzle(out[:2], math.degrees(out[2]), k @ cov @ k, (m, cov_m), far)

    def place(self, part: PartOnNozzle, *, target_xy: ArrayLike | Points,
              target_deg: float) -> HeadMove:
        """The head position and θ that put a part measured on the nozzle at a target pose.

        The covariance is that of the placed part's pose (x, y mm; angle deg) about the
        target: the links' uncertainty, the part measurement's and one positioning.
        """
        t = _xy(target_xy, "stage", "target_xy")
        target = np.array([t[0], t[1], math.radians(target_deg)])
        m, cov_m = part.measurement
        v = self.links.values
        cmd = _place(v, _part(self.links, v, m), target)
        o_true = _part(self.links, v, m)

        def placed(x: FloatArray, mm: FloatArray) -> FloatArray:
            c = _place(x, _part(self.links, x, mm), target)
            p = c[:2] + v[8:10] + rot(c[2]) @ o_true[:2]
            return np.array([p[0], p[1], c[2] + o_true[2]])

        jl = numeric_jacobian(lambda x: placed(x, m), v, jacobian_steps(v, self.links.names))
        jm = numeric_jacobian(lambda x: placed(v, x), m, _M_STEPS)
        cov = jl @ self.links.cov @ jl.T + jm @ cov_m @ jm.T
        cov[:2, :2] += np.eye(2) * self.stage_sigma_mm**2
        k = np.diag([1.0, 1.0, math.degrees(1.0)])
        return HeadMove(cmd[:2], math.degrees(cmd[2]), k @ cov @ k, self.approach)

    # ------------------------------------------------------------------ convenience
    def downpixel_to_stage(self, uv: ArrayLike | Points, *, head_xy: ArrayLike | Points,
                           board_mm: float = 0.0, with_sigma: bool = False) -> Any:
        """Where a point the head camera sees is, stage mm (through its lens, if any).

        ``board_mm``: the point lies that far above the height the head camera was
        calibrated at (a board's top; needs ``height_models.down``, as
        :meth:`nozzle_over`). ``with_sigma``: a :class:`calib.sigmamap.Located` (xy, 1σ mm
        radial: the links', one positioning's and the height model's; ``extrapolated``: the
        height far outside the measured ones).
        """
        from calib.sigmamap import Located

        uv = _xy(uv, "downpixel", "uv")
        s = _xy(head_xy, "stage", "head_xy")
        q, extra, far = self._to_board(uv, board_mm)
        xy = s + self.links.downpixel_to_head(q)
        if not with_sigma:
            return xy
        v = self.links.values
        jl = numeric_jacobian(lambda x: self.links.downpixel_to_head(q, x), v,
                              jacobian_steps(v))
        cov = jl @ self.links.cov @ jl.T + np.eye(2) * self.stage_sigma_mm**2
        return Located(xy, float(np.sqrt(max(np.trace(cov), 0.0) + extra**2)), far)

    def uppixel_to_stage(self, uv: ArrayLike | Points) -> FloatArray:
        """Where a point the bottom camera sees is, stage mm (through its lens, if any)."""
        return self.links.uppixel_to_stage(_xy(uv, "uppixel", "uv"))

    def head_angle_deg(self, uv: ArrayLike | Points, angle_px_deg: float) -> float:
        """A direction the head camera sees at pixel ``uv`` (degrees in its image) as an
        angle in the head frame (= stage axes), degrees."""
        uv = _xy(uv, "downpixel", "uv")
        d = self.links.head_T_downpixel.linear @ _ideal_direction(
            self.links, "down", self.links.values, uv, math.radians(angle_px_deg))
        return math.degrees(math.atan2(d[1], d[0]))
