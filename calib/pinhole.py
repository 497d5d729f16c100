r"""A pinhole camera over the stage: the pixel → stage map at any height.

A 2D calibration maps pixels to one plane. A real camera is a perspective camera: what it
sees on a plane ``dz`` closer is ``dz / D`` larger (``D`` its working distance), and a
camera tilted by ``t`` moves the stage point under the image centre by ``dz · tan t``.
This module is the 3D model behind :mod:`calib.height`: a pinhole camera whose ray through
a pixel meets the horizontal plane at the asked height.

Conventions
-----------
Stage frame: x, y in mm (the calibration's target frame: ``stage``, or ``head`` for a
camera on the stage) and z up, mm (heights: larger is higher, 0 = the bed or the frame's
reference plane). Pixels: *ideal* (undistorted) pixels, OpenCV's convention; a lens is
removed before (``calib.lens``). Camera frame: OpenCV's (x right in the image, y down,
z along the optical axis into the scene).

Parameters (:class:`Pinhole`): focal length ``f`` (px, square pixels, no skew), principal
point ``cx, cy`` (px), ``flip`` (+1, or −1 when the image is mirrored against what the
camera's side would give: a camera looking down at a right-handed stage sees a mirrored
image, one looking up does not), ``R`` (3×3, stage → camera rotation) and ``C`` (the
camera's centre in stage coordinates, mm). Projection::

    Xc = R (X − C),   u = cx + flip · f · Xc / Zc,   v = cy + f · Yc / Zc

Everything is pure and vectorised over points; fitting lives in :func:`fit_pinhole`
(``scipy.optimize.least_squares``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import DegenerateGeometryError, InsufficientDataError, InvalidInputError

__all__ = ["Pinhole", "PinholeFit", "HeightSet", "camera_from_map", "rotation_xyz",
           "fit_pinhole", "LOOKING", "MIN_HEIGHT_SPAN_MM"]

FloatArray = NDArray[np.float64]

LOOKING = ("down", "up")

#: Two measured heights closer than this are one plane: focal length and working
#: distance cannot be told apart.
MIN_HEIGHT_SPAN_MM = 0.05


def _rodrigues(w: FloatArray) -> FloatArray:
    """Rotation matrix of the rotation vector ``w`` (rad)."""
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * kx + (1.0 - math.cos(th)) * (kx @ kx)


def rotation_xyz(tilt_x_deg: float = 0.0, tilt_y_deg: float = 0.0) -> FloatArray:
    """The mounting tilt: rotation about the stage's X, then its Y axis (degrees)."""
    ax, ay = math.radians(tilt_x_deg), math.radians(tilt_y_deg)
    rx = np.array([[1.0, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1.0, 0], [-math.sin(ay), 0, math.cos(ay)]])
    return ry @ rx


@dataclass(frozen=True)
class Pinhole:
    """A pinhole camera over the stage (see the module's conventions).

    Attributes
    ----------
    f : float
        Focal length, px.
    cx, cy : float
        Principal point, ideal px.
    R : ndarray, shape (3, 3)
        Stage → camera rotation.
    C : ndarray, shape (3,)
        The camera's centre, stage mm (z: its height).
    flip : int
        +1, or −1 for an image mirrored against the camera's side.
    """

    f: float
    cx: float
    cy: float
    R: FloatArray
    C: FloatArray
    flip: int = 1

    @property
    def looking(self) -> str:
        """``"down"`` (the camera sees lower planes) or ``"up"``."""
        return "down" if self.R[2, 2] < 0 else "up"

    @property
    def axis(self) -> FloatArray:
        """The optical axis (unit vector into the scene) in stage coordinates."""
        return np.asarray(self.R[2], float)

    def tilt_deg(self) -> tuple[float, float]:
        """The optical axis's tilt from vertical, as angles about stage X and Y (degrees).

        A camera looking straight down (up) has (0, 0); positive about X tips the axis
        towards −y (down-looking), about Y towards +x.
        """
        a = self.axis * (-1.0 if self.looking == "down" else 1.0)
        return (math.degrees(math.atan2(-a[1], a[2])), math.degrees(math.atan2(a[0], a[2])))

    def distance_to(self, z: float | ArrayLike) -> FloatArray:
        """Distance along the optical axis from the camera to the plane at height ``z`` (mm)
        through the principal point's ray."""
        zz = np.asarray(z, float)
        return (zz - self.C[2]) / self.axis[2]

    def scale_at(self, z: float | ArrayLike) -> FloatArray:
        """mm per pixel at the principal point on the plane at height ``z``."""
        return np.abs(self.distance_to(z)) / self.f

    # ------------------------------------------------------------ maps
    def project(self, xyz: ArrayLike) -> FloatArray:
        """Stage points (N, 3) → ideal pixels (N, 2).

        Raises
        ------
        InvalidInputError
            A point behind the camera (or on its centre's plane).
        """
        p = np.atleast_2d(np.asarray(xyz, float))
        xc = (p - self.C) @ self.R.T
        if np.any(xc[:, 2] <= 1e-9):
            raise InvalidInputError("a stage point lies behind the camera (or level with its "
                                    "centre): it has no image")
        return np.column_stack([self.cx + self.flip * self.f * xc[:, 0] / xc[:, 2],
                                self.cy + self.f * xc[:, 1] / xc[:, 2]])

    def rays(self, uv: ArrayLike) -> FloatArray:
        """Ideal pixels (N, 2) → ray directions in stage coordinates (N, 3), z-component
        towards the scene."""
        q = np.atleast_2d(np.asarray(uv, float))
        d = np.column_stack([(q[:, 0] - self.cx) / (self.flip * self.f),
                             (q[:, 1] - self.cy) / self.f, np.ones(len(q))])
        return d @ self.R

    def pixel_to_plane(self, uv: ArrayLike, z: float | ArrayLike) -> FloatArray:
        """Where the rays of ideal pixels (N, 2) meet the plane at height ``z`` (scalar or
        per point): stage x, y (N, 2)."""
        d = self.rays(uv)
        zz = np.broadcast_to(np.asarray(z, float), (len(d),))
        lam = (zz - self.C[2]) / d[:, 2]
        if np.any(lam <= 0):
            raise InvalidInputError(f"the plane at z = {float(np.min(zz)):g} mm is behind the "
                                    f"camera (its centre is at z = {self.C[2]:g} mm)")
        return self.C[:2] + lam[:, None] * d[:, :2]

    def pixel_H_plane(self, z: float) -> FloatArray:
        """The homography stage plane at height ``z`` (x, y, 1) → ideal pixels (3×3)."""
        k = np.array([[self.flip * self.f, 0.0, self.cx], [0.0, self.f, self.cy],
                      [0.0, 0.0, 1.0]])
        m = np.column_stack([self.R[:, 0], self.R[:, 1], self.R[:, 2] * z - self.R @ self.C])
        return k @ m

    def to_dict(self) -> dict[str, object]:
        """JSON-ready parameters (``R`` as a rotation matrix, row-major)."""
        return {"f_px": self.f, "cx": self.cx, "cy": self.cy, "flip": self.flip,
                "R": self.R.tolist(), "C_mm": self.C.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> Pinhole:
        r = np.asarray(d["R"], float)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6):
            raise InvalidInputError("R must be a 3×3 rotation matrix")
        c = np.asarray(d["C_mm"], float)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise InvalidInputError("C_mm must be three finite numbers")
        flip = int(d.get("flip", 1))  # type: ignore[call-overload]
        if flip not in (1, -1):
            raise InvalidInputError(f"flip must be 1 or -1, got {flip}")
        return cls(float(d["f_px"]), float(d["cx"]), float(d["cy"]), r, c, flip)  # type: ignore[arg-type]


def camera_from_map(matrix: ArrayLike, centre_px: Sequence[float], *, z_ref: float = 0.0,
                    working_distance_mm: float, looking: str = "down",
                    tilt_deg: Sequence[float] = (0.0, 0.0)) -> Pinhole:
    """The pinhole camera that sees the plane at ``z_ref`` as the 2D map ``matrix`` does at
    its principal point, at a working distance, with a mounting tilt.

    ``matrix`` (3×3, ideal pixels → stage mm at ``z_ref``, a similarity: scale, rotation,
    mirror) gives the image's orientation and scale; the principal point ``centre_px``
    sees the same stage point as through ``matrix``, and its ray is ``working_distance_mm``
    long to that plane. The tilt (about stage X, then Y) turns the camera about that stage
    point (the camera stays aimed at it), so the 2D map's meaning at the principal point
    is kept. This is what the simulator uses to turn a configured 2D truth into a
    perspective camera.

    Raises
    ------
    InvalidInputError
        A non-positive working distance, an unknown ``looking``, a singular map.
    """
    if looking not in LOOKING:
        raise InvalidInputError(f"looking must be one of {LOOKING}, got {looking!r}")
    if not (working_distance_mm > 0 and math.isfinite(working_distance_mm)):
        raise InvalidInputError(f"working_distance_mm must be > 0, got {working_distance_mm!r}")
    m = np.asarray(matrix, float)
    a = m[:2, :2]
    det = float(np.linalg.det(a))
    if not abs(det) > 0:
        raise InvalidInputError("the 2D map is singular: no camera sees the plane like that")
    s = math.sqrt(abs(det))
    natural = (det < 0) == (looking == "down")  # down-looking cameras see a mirrored map
    flip = 1 if natural else -1
    ex = np.array([flip * a[0, 0], flip * a[1, 0], 0.0]) / s
    ey = np.array([a[0, 1], a[1, 1], 0.0]) / s
    ez = np.array([0.0, 0.0, -1.0 if looking == "down" else 1.0])
    cam_in_stage = rotation_xyz(*tilt_deg) @ np.column_stack([ex, ey, ez])
    u, _, vt = np.linalg.svd(cam_in_stage)  # re-orthonormalise a not-quite-similarity
    cam_in_stage = u @ vt
    c = np.asarray(centre_px, float)
    x0 = m @ np.array([c[0], c[1], 1.0])
    x0 = np.array([x0[0] / x0[2], x0[1] / x0[2], z_ref])
    centre = x0 - working_distance_mm * cam_in_stage[:, 2]
    return Pinhole(working_distance_mm / s, float(c[0]), float(c[1]), cam_in_stage.T, centre,
                   flip)


@dataclass(frozen=True)
class HeightSet:
    """Correspondences measured at one height.

    Attributes
    ----------
    uv : ndarray (N, 2)
        Ideal pixels.
    xy : ndarray (N, 2)
        Their stage (target frame) positions, mm.
    z : float
        The height of the plane they lie on, mm.
    sigma_px : float or ndarray (N,)
        1σ of each pixel position (px).
    known_offset : bool
        True when ``xy`` is in the same frame as the other sets (the stage carried the mark
        between the heights, or the nozzle put it there); False when the mark was placed
        anew at this height and its xy are known only up to an offset (then fitted: the
        first set's frame is the result's).
    """

    uv: FloatArray
    xy: FloatArray
    z: float
    sigma_px: float | FloatArray = 1.0
    known_offset: bool = True


@dataclass
class PinholeFit:
    """A fitted pinhole camera with its covariance.

    Attributes
    ----------
    camera : Pinhole
    params : ndarray
        The fitted vector (:attr:`param_names`).
    param_names : list of str
    cov : ndarray
        Covariance of :attr:`params`.
    heights : list of float
        The measured heights, mm.
    offsets : ndarray (n_sets, 2)
        The fitted offsets of sets with ``known_offset=False`` (0 for the others).
    rms_px, max_px : float
        Reprojection residuals.
    n_points : int
    fixed_principal_point : bool
    """

    camera: Pinhole
    params: FloatArray
    param_names: list[str]
    cov: FloatArray
    heights: list[float]
    offsets: FloatArray
    rms_px: float
    max_px: float
    n_points: int
    fixed_principal_point: bool
    r0: FloatArray = field(repr=False, default_factory=lambda: np.eye(3))

    def camera_at(self, p: FloatArray) -> Pinhole:
        """The camera for a parameter vector near :attr:`params` (for error propagation)."""
        return _unpack(p, self.camera, self.r0, self.fixed_principal_point)[0]


def _unpack(p: FloatArray, base: Pinhole, r0: FloatArray,
            fixed_pp: bool) -> tuple[Pinhole, FloatArray]:
    f, w, c = p[0], p[1:4], p[4:7]
    k = 7
    cx, cy = (base.cx, base.cy) if fixed_pp else (p[7], p[8])
    if not fixed_pp:
        k = 9
    # R (stage → camera) = r0 · rot(w): w rotates the camera about stage axes
    r = r0 @ _rodrigues(w).T
    return Pinhole(float(f), float(cx), float(cy), r, np.asarray(c, float), base.flip), p[k:]


def _initial(sets: Sequence[HeightSet], centre_px: Sequence[float],
             looking: str) -> Pinhole:
    """A starting camera: a similarity per height, the scale's change with height gives the
    focal length and the working distance."""
    zs, scales, maps = [], [], []
    for s in sets:
        n = len(s.uv)
        a = np.column_stack([s.uv, np.ones(n)])
        sol, *_ = np.linalg.lstsq(a, s.xy, rcond=None)  # affine uv -> xy
        maps.append(sol)
        zs.append(s.z)
        scales.append(math.sqrt(abs(np.linalg.det(sol[:2, :2]))))
    zs_a, sc = np.asarray(zs), np.asarray(scales)
    slope, icpt = np.polyfit(zs_a, sc, 1)
    sign = -1.0 if looking == "down" else 1.0  # scale = (Cz - z)/f looking down
    if not (sign * slope > 1e-12):
        raise DegenerateGeometryError(
            "the scale does not change with height as a camera looking "
            f"{looking} would see it (scales {', '.join(f'{v * 1000:.4f}' for v in sc)} µm/px "
            f"at z = {', '.join(f'{z:g}' for z in zs)} mm): check the heights and the "
            "camera's side")
    f = 1.0 / abs(slope)
    i0 = int(np.argmin(np.abs(zs_a - zs_a.mean())))
    aff = maps[i0]
    mat = np.array([[aff[0, 0], aff[1, 0], aff[2, 0]], [aff[0, 1], aff[1, 1], aff[2, 1]],
                    [0.0, 0.0, 1.0]])
    d = sc[i0] * f
    return camera_from_map(mat, centre_px, z_ref=float(zs_a[i0]), working_distance_mm=d,
                           looking=looking)


def _residuals(p: FloatArray, sets: Sequence[HeightSet], base: Pinhole, r0: FloatArray,
               fixed_pp: bool, free: list[int]) -> FloatArray:
    cam, rest = _unpack(p, base, r0, fixed_pp)
    out = []
    for i, s in enumerate(sets):
        off = rest[2 * free.index(i): 2 * free.index(i) + 2] if i in free else np.zeros(2)
        xyz = np.column_stack([s.xy + off, np.full(len(s.xy), s.z)])
        xc = (xyz - cam.C) @ cam.R.T
        zc = np.where(np.abs(xc[:, 2]) < 1e-9, 1e-9, xc[:, 2])
        u = cam.cx + cam.flip * cam.f * xc[:, 0] / zc
        v = cam.cy + cam.f * xc[:, 1] / zc
        sig = np.broadcast_to(np.asarray(s.sigma_px, float), (len(s.uv),))
        out.append(((u - s.uv[:, 0]) / sig, (v - s.uv[:, 1]) / sig))
    return np.concatenate([np.concatenate(o) for o in out])


def fit_pinhole(sets: Sequence[HeightSet], *, image_size: Sequence[int] | None = None,
                principal_point: Sequence[float] | None = None, looking: str = "auto",
                fix_principal_point: bool = True,
                scale_by_residuals: bool = True) -> PinholeFit:
    """Fit one pinhole camera to correspondences measured at two or more heights.

    Parameters
    ----------
    sets : sequence of HeightSet
        At least two distinct heights (≥ :data:`MIN_HEIGHT_SPAN_MM` apart), ≥ 4 points each.
    image_size : (w, h), optional
        The principal point's default: the image centre ``((w − 1)/2, (h − 1)/2)``.
    principal_point : (cx, cy), optional
        Overrides ``image_size`` (a lens calibration's ``cx, cy``).
    looking : {"down", "up", "auto"}
        The camera's side: a head camera looks down, a bottom camera up; ``auto``: the
        side towards which the measured scale (mm/px) shrinks.
    fix_principal_point : bool
        Keep the principal point (default): over a narrow field a shift of it and a tilt
        of the camera look the same but for a keystone below the noise; the tilt then is
        the optical axis's through that point. False fits it too (wide fields).
    scale_by_residuals : bool
        Scale the covariance by the residuals' χ²/dof (the pixel σ's are relative).

    Returns
    -------
    PinholeFit
        Parameters ``f, wx, wy, wz`` (rotation of the camera about stage axes from the
        start, rad), ``Cx, Cy, Cz`` (mm), [``cx, cy``], then one offset pair per set with
        ``known_offset=False`` (after the first), with their covariance.

    Raises
    ------
    InvalidInputError
        Bad shapes, non-finite values, an unknown ``looking``.
    InsufficientDataError
        Fewer than two sets or four points in one.
    DegenerateGeometryError
        The heights coincide (closer than :data:`MIN_HEIGHT_SPAN_MM`), or the scale does
        not change with height the way the camera's side says.
    """
    from scipy.optimize import least_squares

    if looking not in (*LOOKING, "auto"):
        raise InvalidInputError(f"looking must be one of {LOOKING} or 'auto', got {looking!r}")
    clean = []
    for i, s in enumerate(sets):
        uv, xy = np.asarray(s.uv, float).reshape(-1, 2), np.asarray(s.xy, float).reshape(-1, 2)
        if len(uv) != len(xy):
            raise InvalidInputError(f"height set {i}: {len(uv)} pixels but {len(xy)} positions")
        if not (np.all(np.isfinite(uv)) and np.all(np.isfinite(xy)) and math.isfinite(s.z)):
            raise InvalidInputError(f"height set {i} (z = {s.z}): non-finite values")
        if len(uv) < 4:
            raise InsufficientDataError(f"height set {i} (z = {s.z:g} mm): {len(uv)} points, "
                                        "need at least 4")
        clean.append(HeightSet(uv, xy, float(s.z), s.sigma_px, s.known_offset))
    if len(clean) < 2:
        raise InsufficientDataError(f"{len(clean)} height(s): a camera model that knows "
                                    "heights needs the camera measured at two or more")
    zs = [s.z for s in clean]
    if max(zs) - min(zs) < MIN_HEIGHT_SPAN_MM:
        raise DegenerateGeometryError(
            f"the measured heights {', '.join(f'{z:g}' for z in zs)} mm coincide (span below "
            f"{MIN_HEIGHT_SPAN_MM} mm): the two planes are one, focal length and working "
            "distance cannot be told apart — measure on a spacer of a few mm")
    if principal_point is not None:
        centre = [float(principal_point[0]), float(principal_point[1])]
    elif image_size is not None:
        centre = [(image_size[0] - 1) / 2.0, (image_size[1] - 1) / 2.0]
    else:
        allv = np.concatenate([s.uv for s in clean])
        centre = list((allv.min(axis=0) + allv.max(axis=0)) / 2.0)
    if looking == "auto":  # the side whose scale grows towards the camera
        zs_a = np.array([s.z for s in clean])
        sc = np.array([math.sqrt(abs(np.linalg.det(np.linalg.lstsq(
            np.column_stack([s.uv, np.ones(len(s.uv))]), s.xy, rcond=None)[0][:2])))
            for s in clean])
        looking = "down" if np.polyfit(zs_a, sc, 1)[0] < 0 else "up"
    cam0 = _initial(clean, centre, looking)
    # the first set fixes the frame; others without known offsets get a free one
    free = [i for i, s in enumerate(clean) if not s.known_offset and i != 0]
    p0 = [cam0.f, 0.0, 0.0, 0.0, *cam0.C]
    names = ["f", "wx", "wy", "wz", "Cx", "Cy", "Cz"]
    if not fix_principal_point:
        p0 += [cam0.cx, cam0.cy]
        names += ["cx", "cy"]
    for i in free:
        p0 += [0.0, 0.0]
        names += [f"offset{i}_x", f"offset{i}_y"]
    r0 = cam0.R
    x0 = np.asarray(p0, float)
    scale = np.array([cam0.f * 1e-3, 1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2]
                     + ([1.0, 1.0] if not fix_principal_point else []) + [1e-2] * 2 * len(free))
    res = least_squares(_residuals, x0, args=(clean, cam0, r0, fix_principal_point, free),
                        x_scale=scale, method="lm", xtol=1e-14, ftol=1e-14, max_nfev=2000)
    r = res.fun
    n = len(r)
    dof = max(n - len(x0), 1)
    j = res.jac
    try:
        cov = np.linalg.pinv(j.T @ j, rcond=1e-15)
    except np.linalg.LinAlgError as exc:  # pragma: no cover - pinv hardly fails
        raise DegenerateGeometryError(f"the pinhole fit is singular: {exc}") from None
    if scale_by_residuals:
        cov = cov * float(r @ r) / dof
    cam, rest = _unpack(res.x, cam0, r0, fix_principal_point)
    offsets = np.zeros((len(clean), 2))
    for k, i in enumerate(free):
        offsets[i] = rest[2 * k: 2 * k + 2]
    # residuals in pixels (not normalised)
    raw = []
    for i, s in enumerate(clean):
        xyz = np.column_stack([s.xy + offsets[i], np.full(len(s.xy), s.z)])
        raw.append(np.linalg.norm(cam.project(xyz) - s.uv, axis=1))
    rr = np.concatenate(raw)
    return PinholeFit(cam, res.x, names, cov, sorted(set(zs)), offsets,
                      float(np.sqrt(np.mean(rr**2))), float(rr.max()), len(rr),
                      fix_principal_point, r0)
