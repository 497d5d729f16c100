r"""Mount modes: which of camera and mark the stage carries, and what the fit means.

``fixed_camera`` — the camera is fixed; the stage carries the mark::

        camera (fixed)
          |
          v   pixel (u, v)
     ===[mark]=====  stage carriage, commanded to s = (x, y)
        <------>     stage moves the mark through the field of view

  Each point pairs the mark's pixel position with the commanded stage
  position. The fit is ``stage_T_pixel``: the stage position that puts the mark
  at pixel (u, v). When the stage moves +x the mark moves in the image along
  ``pixel_T_stage``'s image of +x.

``camera_on_stage`` — the stage carries the camera; the mark is fixed on the
table at ``M`` (``mount.fixed_mark_xy``, stage mm)::

     ===[camera]===  stage carriage at s, camera looks down
          |
          v
        [mark]       fixed at M on the table

  A point seen at pixel (u, v) with the stage at ``s`` lies at
  ``s + head_T_pixel(u, v)``: the fit is ``head_T_pixel``, where frame
  ``head`` moves with the carriage (origin at the commanded position, axes
  parallel to the stage's). Each point pairs the mark's pixel with ``M - s``:
  the sign flips — when the stage moves +x the mark moves the other way in
  the image. With ``M = (0, 0)`` positions come out relative to the mark.

All functions are pure and vectorised over points.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import InvalidInputError
from calib.transform import Transform2D, as_xy

__all__ = [
    "MODES",
    "target_frame",
    "fit_targets",
    "pixel_to_stage",
    "stage_to_pixel",
    "mark_in_target",
    "stage_positions",
]

MODES = ("fixed_camera", "camera_on_stage")


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise InvalidInputError(f"mount mode must be one of {MODES}, got {mode!r}")


def _as_points(values: ArrayLike, what: str) -> tuple[NDArray[np.float64], bool]:
    """:func:`as_xy`, with non-numeric or ragged input as InvalidInputError too."""
    try:
        return as_xy(values, what)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, InvalidInputError):
            raise
        raise InvalidInputError(f"{what} must be numbers of shape (2,) or (N, 2), got "
                                f"{values!r:.80}") from None


def stage_positions(stage_xy: ArrayLike, n: int) -> NDArray[np.float64]:
    """Validate ``stage_xy`` for ``n`` points: shape (2,), (1, 2) or (n, 2), finite.

    Returns
    -------
    ndarray, shape (1, 2) or (n, 2)

    Raises
    ------
    InvalidInputError
        Not numbers, NaN/inf, or a number of rows that is neither 1 nor ``n``.
    """
    s, _ = _as_points(stage_xy, "stage_xy")
    if s.shape[0] not in (1, n):
        raise InvalidInputError(f"stage_xy has {s.shape[0]} rows for {n} point(s): give one "
                                "stage position, or one per point")
    return s


def target_frame(mode: str) -> str:
    """Name of the frame the fitted transform maps pixels to: ``stage`` or ``head``."""
    _check_mode(mode)
    return "stage" if mode == "fixed_camera" else "head"


def fit_targets(
    mode: str, stage_xy: ArrayLike, fixed_mark_xy: ArrayLike = (0.0, 0.0)
) -> NDArray[np.float64]:
    """The target points paired with the mark's pixels for the fit.

    Parameters
    ----------
    mode : {"fixed_camera", "camera_on_stage"}
    stage_xy : array_like, shape (N, 2)
        Stage positions at capture, mm.
    fixed_mark_xy : array_like, shape (2,)
        camera_on_stage: stage position of the fixed mark.

    Returns
    -------
    ndarray, shape (N, 2)
        ``stage_xy`` (fixed camera) or ``fixed_mark_xy - stage_xy`` (camera on stage).
    """
    _check_mode(mode)
    s, _ = as_xy(stage_xy, "stage positions")
    if mode == "fixed_camera":
        return s
    m = np.asarray(fixed_mark_xy, dtype=float).reshape(2)
    return m - s


def pixel_to_stage(
    mode: str, target_T_pixel: Transform2D, uv: ArrayLike, stage_xy: ArrayLike | None = None
) -> NDArray[np.float64]:
    """Stage position of what is seen at pixel ``uv``.

    Parameters
    ----------
    mode : {"fixed_camera", "camera_on_stage"}
    target_T_pixel : Transform2D
        ``stage_T_pixel`` or ``head_T_pixel``.
    uv : array_like, shape (2,) or (N, 2)
    stage_xy : array_like, shape (2,) or (N, 2), optional
        camera_on_stage (required): where the stage was when the image was taken.

    Returns
    -------
    ndarray, same shape as ``uv``
    """
    _check_mode(mode)
    out = target_T_pixel.apply(uv)
    if mode == "fixed_camera":
        if stage_xy is not None:
            raise InvalidInputError(
                "stage_xy only applies to mount mode camera_on_stage (a fixed camera's map "
                "does not depend on where the stage is)"
            )
        return out
    if stage_xy is None:
        raise InvalidInputError(
            "mount mode camera_on_stage: pass stage_xy, the stage position at which the "
            "image was taken"
        )
    return out + stage_positions(stage_xy, out.shape[0])


def stage_to_pixel(
    mode: str, target_T_pixel: Transform2D, xy: ArrayLike, stage_xy: ArrayLike | None = None
) -> NDArray[np.float64]:
    """Pixel at which a stage position is seen (inverse of :func:`pixel_to_stage`)."""
    _check_mode(mode)
    inv = target_T_pixel.inverse()
    if mode == "fixed_camera":
        if stage_xy is not None:
            raise InvalidInputError("stage_xy only applies to mount mode camera_on_stage")
        return inv.apply(xy)
    if stage_xy is None:
        raise InvalidInputError(
            "mount mode camera_on_stage: pass stage_xy, the stage position of the camera"
        )
    pts, _ = _as_points(xy, "stage positions")
    return inv.apply(pts - stage_positions(stage_xy, pts.shape[0]))


def mark_in_target(
    mode: str,
    stage_xy: ArrayLike,
    theta_deg: float = 0.0,
    *,
    mark_offset: ArrayLike = (0.0, 0.0),
    fixed_mark_xy: ArrayLike = (0.0, 0.0),
    mark_theta_deg: float = 0.0,
    mirrored: bool = False,
) -> Transform2D:
    """Pose of the mark in the fit's target frame, ``target_T_mark`` (for simulation).

    The mark frame is the printed mark's plane: mm, origin at its centre, x right
    and y down as printed (the convention of :class:`calib.render.MarkSpec`).

    Parameters
    ----------
    mode : {"fixed_camera", "camera_on_stage"}
    stage_xy : array_like, shape (2,)
        Where the stage really is.
    theta_deg : float
        Where the θ axis really is (fixed camera: the mark turns about the θ axis).
    mark_offset : array_like, shape (2,)
        fixed_camera: the mark's offset from the θ axis at θ = 0. The target frame
        ``stage`` is offset by the same amount, so at θ = 0 the mark sits exactly
        at ``stage_xy`` in it.
    fixed_mark_xy : array_like, shape (2,)
        camera_on_stage: where the mark is fixed.
    mark_theta_deg : float
        Rotation of the printed mark on its support.
    mirrored : bool
        The camera map is mirrored: the mark's y axis is flipped here so that the
        camera sees the printed side (never a mirror image).
    """
    _check_mode(mode)
    s = np.asarray(stage_xy, dtype=float).reshape(2)
    if mode == "fixed_camera":
        d = np.asarray(mark_offset, dtype=float).reshape(2)
        th = np.radians(theta_deg)
        r = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        pos = s + r @ d - d
        rot = theta_deg + mark_theta_deg
    else:
        pos = np.asarray(fixed_mark_xy, dtype=float).reshape(2) - s
        rot = mark_theta_deg
    return Transform2D.from_xytheta(
        float(pos[0]), float(pos[1]), rot, target=target_frame(mode), source="mark",
        mirrored=mirrored,
    )
