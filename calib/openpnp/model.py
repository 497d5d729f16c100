"""OpenPnP's camera and nozzle geometry, as its source code computes it: pure functions.

Every convention here is cited from OpenPnP's source (``openpnp/openpnp``, ``src/main/java/
org/openpnp/``) and OpenCV's:

Image steps — ``machine/reference/camera/ReferenceCamera.java``, ``transformImage()``:
    the raw capture is (crop, white balance,) **undistorted** (``undistort()``:
    ``initUndistortRectifyMap`` with the camera matrix as the new camera matrix, so the
    undistorted image is the ideal pixel grid of the same camera matrix), (scaled,)
    **rotated** (``rotate()``: ``getRotationMatrix2D`` about ``(W/2, H/2)`` by ``rotation``
    degrees, onto the frame of ``RotatedRect(centre, size, rotation).boundingRect()``, the
    matrix shifted by the new frame's half size minus the old one's), (offset,) then
    **flipped** (``flip()``: "flipX means to flip about the x-axis which is a vertical
    flip and flipY means to flip about the y-axis which is a horizontal flip",
    ``Core.flip`` code 0 / 1 / −1). Each step runs only when it is enabled
    (``isRotated()`` is ``rotation != 0``, ``isFlipped()`` ``flipX || flipY``). The camera's
    width and height are then those of the transformed image.
Pixels to machine — ``util/VisionUtils.java``, ``getPixelCenterOffsets()`` /
    ``getPixelOffsets()``: the offset of pixel ``(x, y)`` is ``(x − width/2, y − height/2)``
    (OpenPnP's centre is pixel ``(W/2, H/2)`` of the transformed image, in OpenCV's pixel
    convention, not the geometric centre ``((W−1)/2, (H−1)/2)``), times units per pixel,
    **Y negated** ("Convert to right-handed"), added to the camera's location
    (``getPixelLocation()``).
Locations — ``spi/base/AbstractHeadMountable.java``, ``getLocation()`` /
    ``toHeadLocation()``: a head-mountable is at the head's location plus its
    ``head-offsets`` (a camera not on a head — the up-looking camera — has no axes, so its
    ``head-offsets`` is its absolute machine location).
The nozzle move with runout — ``machine/reference/ReferenceNozzle.java``,
    ``toHeadLocation()``: the head goes to ``location − runout(rotation) − head-offsets``;
    ``ReferenceNozzleTipCalibration.java``, ``ModelBasedRunoutCompensation.getRunout()``:
    ``radius · (cos(angle − phaseShift), sin(angle − phaseShift))`` (a positive phase shift
    delays the curve: ``SimulationModeMachine.java`` simulates runout as
    ``(r, 0).rotateXy(rotation − phase)`` and the calibration measures that phase), plus
    ``(centerX, centerY)`` in ``getOffset()`` for the plain model only.

Units per pixel at a height — ``spi/base/AbstractCamera.java`` (openpnp/openpnp 5bd404c),
    ``getUnitsPerPixel(viewingPlaneZ)``: with ``enableUnitsPerPixel3D`` and a secondary
    measurement, the x and y units per pixel are interpolated (and extrapolated) linearly
    in the *camera-relative* Z: ``relZ1 = unitsPerPixel.z − cameraPrimaryZ``, ``relZ2 =
    unitsPerPixelSecondary.z − cameraSecondaryZ``, ``relZ = viewingPlaneZ − the camera's
    physical Z`` (``getCameraPhysicalLocation()``: its location with a virtual axis
    replaced by 0, i.e. its ``head-offsets`` z), ``k = (relZ − relZ2) / (relZ1 − relZ2)``,
    ``upp = k·(upp1 − upp2) + upp2``; the camera's location does not change with the
    height (``VisionUtils.getPixelLocation()`` adds the scaled offsets to it).

Our frames: pixels are OpenCV's (centre of the top-left pixel = (0, 0)); a camera map sends
*ideal* pixels (through the lens, when there is one) to mm; OpenPnP's lens undistortion
gives those same ideal pixels, so the lens is written unchanged, for the raw image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import InvalidInputError

__all__ = [
    "ImageSteps",
    "CameraFit",
    "rotated_frame",
    "fit_camera",
    "openpnp_pixel_to_mm",
    "runout_model",
    "runout_offset",
    "upp_at_z",
    "keystone_loss",
]

FloatArray = NDArray[np.float64]

#: Flip settings (flip_x, flip_y) by handedness of the pixel-to-machine map:
#: OpenPnP's Y negation mirrors, so an unflipped image is the *mirrored* case.
_FLIPS_KEEP = ((False, False), (True, True))
_FLIPS_MIRROR = ((True, False), (False, True))


def rotated_frame(width: int, height: int, rotation_deg: float) -> tuple[int, int]:
    """Size of OpenPnP's rotated image: ``RotatedRect(centre, size, angle).boundingRect()``.

    OpenCV's Java ``RotatedRect.points()`` / ``boundingRect()`` (``modules/core/misc/java/
    src/java/core+RotatedRect.java``): the corners with ``b = cos(a)·0.5``,
    ``a = sin(a)·0.5``, then ``floor`` of the smallest and ``ceil`` of the largest corner
    coordinate, width ``= ceil(max) − floor(min) + 1`` (one more than the span: an
    inclusive pixel count). Computed in the same order of floating-point operations.
    """
    if rotation_deg == 0.0:  # ReferenceCamera.isRotated(): no rotate step at all
        return int(width), int(height)
    cx, cy = width / 2.0, height / 2.0  # new Point(mat.width() / 2D, mat.height() / 2D)
    ang = rotation_deg * math.pi / 180.0
    b = math.cos(ang) * 0.5
    a = math.sin(ang) * 0.5
    p0 = (cx - a * height - b * width, cy + b * height - a * width)
    p1 = (cx + a * height - b * width, cy - b * height - a * width)
    p2 = (2 * cx - p0[0], 2 * cy - p0[1])
    p3 = (2 * cx - p1[0], 2 * cy - p1[1])
    xs = (p0[0], p1[0], p2[0], p3[0])
    ys = (p0[1], p1[1], p2[1], p3[1])
    x0, y0 = math.floor(min(xs)), math.floor(min(ys))
    x1, y1 = math.ceil(max(xs)), math.ceil(max(ys))
    return int(x1 - x0 + 1), int(y1 - y0 + 1)


@dataclass(frozen=True)
class ImageSteps:
    """The geometric image steps of an OpenPnP camera (undistorted image onward).

    Parameters
    ----------
    width, height : int
        The raw (and undistorted) image size, px.
    rotation_deg : float
        ``rotation`` of the camera element.
    flip_x, flip_y : bool
        ``flip-x`` (a *vertical* flip, about the x axis) and ``flip-y`` (horizontal).
    """

    width: int
    height: int
    rotation_deg: float = 0.0
    flip_x: bool = False
    flip_y: bool = False

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the transformed image (what ``camera.getWidth()`` returns)."""
        return rotated_frame(self.width, self.height, self.rotation_deg)

    @property
    def centre(self) -> FloatArray:
        """OpenPnP's centre pixel: ``(width/2, height/2)`` of the transformed image."""
        w, h = self.size
        return np.array([w / 2.0, h / 2.0])

    @property
    def matrix(self) -> FloatArray:
        """3×3 affine map: undistorted pixel → transformed pixel (rotate, then flip)."""
        m = np.eye(3)
        bw, bh = self.size
        if self.rotation_deg != 0.0:
            # Imgproc.getRotationMatrix2D(center, angle, 1): [[α, β, (1−α)cx − β cy],
            # [−β, α, β cx + (1−α) cy]], then the shift onto the bounding rectangle
            cx, cy = self.width / 2.0, self.height / 2.0
            ang = self.rotation_deg * math.pi / 180.0
            al, be = math.cos(ang), math.sin(ang)
            m = np.array([[al, be, (1 - al) * cx - be * cy + bw / 2.0 - cx],
                          [-be, al, be * cx + (1 - al) * cy + bh / 2.0 - cy],
                          [0.0, 0.0, 1.0]])
        f = np.eye(3)
        if self.flip_y:  # horizontal flip (Core.flip code 1, or −1 with both)
            f[0] = [-1.0, 0.0, bw - 1.0]
        if self.flip_x:  # vertical flip (Core.flip code 0, or −1 with both)
            f[1] = [0.0, -1.0, bh - 1.0]
        return f @ m

    def apply(self, uv: ArrayLike) -> FloatArray:
        """Undistorted pixels (N, 2) → pixels of the transformed image."""
        p = np.asarray(uv, float).reshape(-1, 2)
        m = self.matrix
        return p @ m[:2, :2].T + m[:2, 2]

    def invert(self, q: ArrayLike) -> FloatArray:
        """Pixels of the transformed image (N, 2) → undistorted pixels."""
        p = np.asarray(q, float).reshape(-1, 2)
        m = np.linalg.inv(self.matrix)
        return p @ m[:2, :2].T + m[:2, 2]


def openpnp_pixel_to_mm(q: ArrayLike, steps: ImageSteps, upp: tuple[float, float],
                        location: ArrayLike) -> FloatArray:
    """``VisionUtils.getPixelLocation``: transformed pixels → machine mm (x, y).

    ``location`` is the camera's location (head position + ``head-offsets``, or the
    up-looking camera's ``head-offsets``).
    """
    p = np.asarray(q, float).reshape(-1, 2)
    off = p - steps.centre
    return np.asarray(location, float).reshape(2) + np.column_stack(
        [off[:, 0] * upp[0], -off[:, 1] * upp[1]])


@dataclass(frozen=True)
class CameraFit:
    """OpenPnP camera settings that reproduce a camera map, and what they lose.

    Attributes
    ----------
    steps : ImageSteps
        Rotation and flips (with the raw image size).
    upp : (float, float)
        ``units-per-pixel`` x and y, mm/px.
    location : ndarray, shape (2,)
        What OpenPnP's centre pixel sees, in the map's frame (mm): the head camera's
        ``head-offsets`` when the map is ``head_T_…``, the up camera's when ``stage_T_…``.
    loss_mm : float
        Largest distance, over the image, between OpenPnP's map with these settings and
        the given one (0 to rounding for a similarity).
    loss_at_px : ndarray, shape (2,)
        The ideal pixel where that largest distance is.
    """

    steps: ImageSteps
    upp: tuple[float, float]
    location: FloatArray
    loss_mm: float
    loss_at_px: FloatArray

    def to_mm(self, ideal_px: ArrayLike, origin: ArrayLike = (0.0, 0.0)) -> FloatArray:
        """OpenPnP's map of ideal pixels, the camera located at ``origin + location``."""
        loc = np.asarray(origin, float).reshape(2) + self.location
        return openpnp_pixel_to_mm(self.steps.apply(ideal_px), self.steps, self.upp, loc)


def _apply(m: FloatArray, p: FloatArray) -> FloatArray:
    h = p @ m[:, :2].T + m[:, 2]
    return h[:, :2] / h[:, 2:3]


def _grid(width: int, height: int, n: int = 21) -> FloatArray:
    gx, gy = np.meshgrid(np.linspace(0.0, width - 1.0, n), np.linspace(0.0, height - 1.0, n))
    return np.column_stack([gx.ravel(), gy.ravel()])


def _linear_of(flips: tuple[bool, bool], rotation_deg: float, upp: tuple[float, float]
               ) -> FloatArray:
    """OpenPnP's linear map undistorted px → mm: diag(upp_x, −upp_y) · flip · rotate."""
    ang = math.radians(rotation_deg)
    al, be = math.cos(ang), math.sin(ang)
    r = np.array([[al, be], [-be, al]])
    f = np.diag([-1.0 if flips[1] else 1.0, -1.0 if flips[0] else 1.0])
    return np.diag([upp[0], -upp[1]]) @ f @ r


def _solve_linear(a: FloatArray, flips: tuple[bool, bool], pts: FloatArray
                  ) -> tuple[float, tuple[float, float]]:
    """Rotation and units per pixel whose linear map is nearest ``a`` over ``pts``."""
    s = math.sqrt(abs(np.linalg.det(a)))
    f = np.diag([-1.0 if flips[1] else 1.0, -1.0 if flips[0] else 1.0])
    r = f @ np.diag([1.0, -1.0]) @ a / s  # ≈ [[cos, sin], [−sin, cos]]
    rot = math.degrees(math.atan2(r[0, 1] - r[1, 0], r[0, 0] + r[1, 1]))
    upp = (s, s)
    if np.allclose(_linear_of(flips, rot, upp), a, rtol=0.0, atol=1e-14 * s):
        return rot, upp
    from scipy.optimize import least_squares  # an affine map: the nearest in the image

    d = pts - pts.mean(axis=0)
    want = d @ a.T

    def res(x: FloatArray) -> FloatArray:
        return (d @ _linear_of(flips, x[0], (x[1], x[2])).T - want).ravel()

    x = least_squares(res, [rot, s, s], x_scale=[1.0, s, s], xtol=1e-15, ftol=1e-15,
                      gtol=1e-15).x
    return float(x[0]), (float(x[1]), float(x[2]))


def _normal_deg(v: float) -> float:
    v = math.fmod(v, 360.0)
    if v > 180.0:
        v -= 360.0
    elif v <= -180.0:
        v += 360.0
    return 0.0 if v == 0.0 else v


def fit_camera(pixel_to_mm: ArrayLike, size_wh: tuple[int, int], *,
               flips: tuple[bool, bool] | None = None) -> CameraFit:
    """The OpenPnP settings (rotation, flips, units per pixel, location) of a camera map.

    Parameters
    ----------
    pixel_to_mm : array_like, shape (3, 3)
        Ideal pixels → mm (a similarity is represented exactly; an affine or projective
        map as nearly as OpenPnP's model allows, the rest is :attr:`CameraFit.loss_mm`).
    size_wh : (int, int)
        Raw image size.
    flips : (flip_x, flip_y), optional
        The camera's present flips: kept when they have the handedness the map needs
        (the transformed image is the same with either pair of that handedness: only
        the rotation differs by 180°); otherwise the pair needing the smaller rotation.

    Raises
    ------
    InvalidInputError
        A singular map or a bad image size.
    """
    m = np.asarray(pixel_to_mm, float).reshape(3, 3)
    w, h = (int(v) for v in size_wh)
    if w < 1 or h < 1:
        raise InvalidInputError(f"image size must be positive, got {size_wh!r}")
    pts = _grid(w, h)
    if np.array_equal(m[2, :2], [0.0, 0.0]) and m[2, 2] != 0.0:
        a = m[:2, :2] / m[2, 2]
    else:  # projective: the affine map nearest it over the image
        design = np.column_stack([pts, np.ones(len(pts))])
        coef, *_ = np.linalg.lstsq(design, _apply(m, pts), rcond=None)
        a = coef[:2].T
    det = float(np.linalg.det(a))
    if not math.isfinite(det) or det == 0.0:
        raise InvalidInputError("the camera map is singular: no OpenPnP settings reproduce it")
    choices = _FLIPS_KEEP if det < 0 else _FLIPS_MIRROR
    solved = {fl: _solve_linear(a, fl, pts) for fl in choices}
    if flips is not None and tuple(flips) in solved:
        fl = tuple(flips)
    else:
        fl = min(choices, key=lambda c: abs(_normal_deg(solved[c][0])))
    rot, upp = solved[fl]
    rot = _normal_deg(rot)
    s = math.sqrt(abs(det))
    if abs(math.radians(rot)) * math.hypot(w, h) * s < 1e-9:  # < 1 nm at the corners:
        rot = 0.0  # no rotate step at all (no enlarged frame, no resampling)
    steps = ImageSteps(w, h, rot, fl[0], fl[1])
    p0 = steps.invert(steps.centre)
    location = _apply(m, p0)[0]
    fit = CameraFit(steps, upp, location, 0.0, np.zeros(2))
    dense = _grid(w, h, 41)
    err = np.linalg.norm(fit.to_mm(dense) - _apply(m, dense), axis=1)
    k = int(np.argmax(err))
    return CameraFit(steps, upp, location, float(err[k]), dense[k])


def runout_model(runout_xy: ArrayLike) -> tuple[float, float]:
    """(radius mm, phase-shift degrees) of OpenPnP's model for our runout at θ = 0.

    Ours: the tip at ``R(θ) r`` from the θ axis. OpenPnP's
    ``ModelBasedRunoutCompensation.getRunout(angle)``:
    ``radius · (cos(angle − phaseShift), sin(angle − phaseShift))``; equal for every θ
    with ``radius = |r|`` and ``phaseShift = −atan2(r_y, r_x)``.
    """
    r = np.asarray(runout_xy, float).reshape(2)
    radius = float(np.hypot(r[0], r[1]))
    phase = _normal_deg(-math.degrees(math.atan2(r[1], r[0]))) if radius > 0 else 0.0
    return radius, phase


def runout_offset(radius: float, phase_deg: float, angle_deg: ArrayLike) -> FloatArray:
    """``getRunout(angle)`` of OpenPnP's model (mm), for each angle."""
    ang = np.radians(np.asarray(angle_deg, float) - phase_deg)
    return np.column_stack([radius * np.cos(ang), radius * np.sin(ang)])


def upp_at_z(primary: tuple[float, float, float], camera_primary_z: float,
             secondary: tuple[float, float, float], camera_secondary_z: float,
             camera_z: float, viewing_z: float) -> tuple[float, float]:
    """``AbstractCamera.getUnitsPerPixel(viewingPlaneZ)`` with 3D units per pixel on.

    Parameters
    ----------
    primary, secondary : (x, y, z)
        ``units-per-pixel`` and ``units-per-pixel-secondary``: mm/px and the object Z of
        each measurement.
    camera_primary_z, camera_secondary_z : float
        ``camera-primary-z`` / ``camera-secondary-z``: the camera's Z at each measurement.
    camera_z : float
        The camera's physical Z now (its ``head-offsets`` z).
    viewing_z : float
        The object's Z.
    """
    rel1 = primary[2] - camera_primary_z
    rel2 = secondary[2] - camera_secondary_z
    if rel1 == rel2:  # "Calibration wasn't performed at two different Z / camera Z"
        return float(primary[0]), float(primary[1])
    k = ((viewing_z - camera_z) - rel2) / (rel1 - rel2)
    return (k * (primary[0] - secondary[0]) + secondary[0],
            k * (primary[1] - secondary[1]) + secondary[1])


def keystone_loss(matrix: ArrayLike, size_wh: tuple[int, int], centre: ArrayLike,
                  g: ArrayLike, radius_px: float | None = None) -> tuple[float, FloatArray]:
    """mm lost at worst (and the ideal pixel where) by mapping ideal pixels through
    ``matrix`` alone instead of through the keystone ``q → c + (q − c) / (1 + g·(q − c))``
    first, over the image or within ``radius_px`` of ``c``."""
    m = np.asarray(matrix, float).reshape(3, 3)
    c = np.asarray(centre, float).reshape(2)
    gg = np.asarray(g, float).reshape(2)
    w, h = size_wh
    uv = _grid(w, h, 41)
    if radius_px is not None:
        ang = np.linspace(0.0, 2 * math.pi, 72, endpoint=False)
        rings = [c + r * np.column_stack([np.cos(ang), np.sin(ang)])
                 for r in np.linspace(radius_px / 4, radius_px, 4)]
        uv = np.vstack([c[None], *rings])
    d = uv - c
    k = c + d / (1.0 + d @ gg)[:, None]
    err = np.linalg.norm(_apply(m, k) - _apply(m, uv), axis=1)
    i = int(np.argmax(err))
    return float(err[i]), uv[i]
