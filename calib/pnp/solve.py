"""Observations of a cell calibration -> every link, with a joint covariance and loop closures.

The steps (see the README's pick-and-place section) give, with ``s`` the head position
read back from the controller, ``c`` an image centre and ``R`` a rotation:

``down``
    the slide on the bed at ``M``, the head camera at ``s_i``: ``s_i + D(uv_i) = M``.
    ``calib.fit(uv, -s)`` gives ``D_raw = D - M``; with the head frame's origin at the
    head camera's image centre (``D(c) = 0``), ``M = -D_raw(c)``.
``up``
    the slide on the nozzle, θ = 0, over the bottom camera: ``U(uv_j) = s_j + a + q``
    (``a`` the θ axis in the head frame, ``q`` the mark's arm from it): ``calib.fit(uv, s)``
    gives ``U_raw = U - (a + q)``.
``theta``
    at ``s_c``, θ turning: the mark circles the axis (``calib.circle.fit_circle`` in up
    pixels, centre ``c_p``): ``U_raw(c_p) = s_c - q``.
``pick`` / ``place`` + ``look``
    the nozzle gripped the slide at ``(s_k, θ_k)`` where the head camera had seen it
    (``M``), and put it down at ``(s_p, θ_p)``, where the head camera sees it again at
    ``W = s_l + D(uv_l)``: ``a = M - s_k - R(θ_k) q = W - s_p - R(θ_p) q``. Two
    measurements of one link: their mean is ``a``, their difference the loop closure.
``tip``
    the bare nozzle over the bottom camera at angles θ_t: the tip is at
    ``U_raw(uv_t) - s_t = -q' + R(θ_t) r`` (linear least squares: axis ``-q'`` and runout
    ``r``); ``q'`` must equal ``q`` (second loop closure: the θ axis seen two ways).

Every link is a function of the primary estimates ``z`` (the two fits' parameters, the
circle centre, the tip fit, and the stage/detection noise of the single-shot
positions), which come from independent data; their covariance is block-diagonal and
the links' joint covariance is ``J Σ_z Jᵀ`` (numerical Jacobian).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import InsufficientDataError, InvalidInputError
from calib.frames import LoopClosure
from calib.pnp.geometry import (
    LINK_NAMES,
    CameraKeystone,
    CameraLens,
    CellLinks,
    numeric_jacobian,
    rot,
)

__all__ = ["CellObservations", "CellSolution", "LoopCheck", "solve_cell", "image_centre",
           "fit_camera", "field_coverage", "CAMERA_MODELS"]

FloatArray = NDArray[np.float64]


def image_centre(size_wh: tuple[int, int]) -> FloatArray:
    """Centre of an image in OpenCV pixels (centre of the top-left pixel = (0, 0))."""
    return np.array([(size_wh[0] - 1) / 2.0, (size_wh[1] - 1) / 2.0])


def _arr(v: ArrayLike, shape_tail: tuple[int, ...], what: str) -> FloatArray:
    a = np.asarray(v, dtype=float)
    if a.ndim != len(shape_tail) + 1 or a.shape[1:] != shape_tail or not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{what}: expected finite values of shape (N, "
                                f"{', '.join(map(str, shape_tail))}), got {a.shape}")
    return a


@dataclass
class CellObservations:
    """What the steps measured (pixels: mean detected centres; positions: read back, mm).

    Attributes
    ----------
    down_size, up_size : (int, int)
        Image sizes of the head and bottom cameras (width, height).
    down_uv, down_s : (N, 2)
        Step ``down``: the slide's mark in the head camera and the head positions.
    pick_s, pick_theta_deg : (2,), float
        Where the nozzle gripped the slide.
    up_uv, up_s : (M, 2)
        Step ``up`` (θ = 0).
    theta_uv, theta_s, theta_deg : (K, 2), (K, 2), (K,)
        Step ``theta``.
    place_s, place_theta_deg : (2,), float
        Where the nozzle put the slide down.
    look_uv, look_s : (L, 2)
        Step ``look``: the placed mark in the head camera.
    tip_uv, tip_s, tip_theta_deg : (J, 2), (J, 2), (J,), optional
        Step ``tip``: the bare nozzle tip in the bottom camera.
    slip_uv, slip_s : (2,), optional; slip_ref : int
        The first ``up`` point revisited at the end of the carry (``slip_ref`` indexes it).
    stage_sigma_mm : float, optional
        1σ per axis of one positioning (repeatability + detection); default: the
        head camera fit's residual σ.
    down_corners, up_corners : (N, 4, 2) / (M, 4, 2), optional
        The marks' corners at the ``down`` / ``up`` points (raw px, measured through the
        camera's lens; NaN rows: none): a lens fit is then refined with them (the shape
        term, :func:`calib.fit.shape.refine_with_shape`), as ``calib session`` does.
    """

    down_size: tuple[int, int]
    up_size: tuple[int, int]
    down_uv: FloatArray
    down_s: FloatArray
    pick_s: FloatArray
    pick_theta_deg: float
    up_uv: FloatArray
    up_s: FloatArray
    theta_uv: FloatArray
    theta_s: FloatArray
    theta_deg: FloatArray
    place_s: FloatArray
    place_theta_deg: float
    look_uv: FloatArray
    look_s: FloatArray
    tip_uv: FloatArray | None = None
    tip_s: FloatArray | None = None
    tip_theta_deg: FloatArray | None = None
    slip_uv: FloatArray | None = None
    slip_s: FloatArray | None = None
    slip_ref: int = 0
    stage_sigma_mm: float | None = None
    down_corners: FloatArray | None = None
    up_corners: FloatArray | None = None

    def __post_init__(self) -> None:
        for name in ("down_uv", "down_s", "up_uv", "up_s", "theta_uv", "theta_s",
                     "look_uv", "look_s"):
            setattr(self, name, _arr(getattr(self, name), (2,), name))
        self.theta_deg = np.asarray(self.theta_deg, float).reshape(-1)
        self.pick_s = np.asarray(self.pick_s, float).reshape(2)
        self.place_s = np.asarray(self.place_s, float).reshape(2)
        if self.tip_uv is not None:
            self.tip_uv = _arr(self.tip_uv, (2,), "tip_uv")
            self.tip_s = _arr(self.tip_s, (2,), "tip_s")
            self.tip_theta_deg = np.asarray(self.tip_theta_deg, float).reshape(-1)
        for a, b in (("down_uv", "down_s"), ("up_uv", "up_s"), ("theta_uv", "theta_s"),
                     ("look_uv", "look_s")):
            if len(getattr(self, a)) != len(getattr(self, b)):
                raise InvalidInputError(f"{a} and {b} differ in length")
        if len(self.theta_deg) != len(self.theta_uv):
            raise InvalidInputError("theta_deg and theta_uv differ in length")


@dataclass(frozen=True)
class LoopCheck:
    """A link measured twice: the difference, its predicted 1σ and the verdict.

    Attributes
    ----------
    name : str
    what : str
        What the two measurements are.
    delta_mm : (float, float)
        Second minus first, mm.
    norm_mm : float
    mahalanobis : float
        ``sqrt(δᵀ C⁻¹ δ)``: how many σ the difference is (≈ 1 when consistent).
    tolerance_mm : float
    ok : bool
        Within the tolerance.
    closure : LoopClosure
        The same as a frame-graph loop closure.
    """

    name: str
    what: str
    delta_mm: tuple[float, float]
    norm_mm: float
    mahalanobis: float
    sigma_mm: float
    tolerance_mm: float
    ok: bool
    closure: LoopClosure

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "what": self.what, "delta_mm": list(self.delta_mm),
                "norm_mm": self.norm_mm, "mahalanobis": self.mahalanobis,
                "sigma_mm": self.sigma_mm, "tolerance_mm": self.tolerance_mm, "ok": self.ok,
                "cycle": list(self.closure.cycle)}


@dataclass
class CellSolution:
    """Every link of the cell, how well each step fitted, and the consistency checks.

    Attributes
    ----------
    links : CellLinks
        Values and joint covariance.
    arm_mm : (2,)
        The slide mark's arm from the θ axis at θ = 0 (q).
    mark_xy : (2,)
        Where the slide lay at the start (M), stage mm.
    theta_gain : float
        Measured rotation of the mark per commanded degree (1 for a healthy θ axis).
    loops : list of LoopCheck
    slip_mm : float or None
        Shift of the slide on the nozzle between the first ``up`` point and its revisit.
    steps : dict
        Per step: the fit summary (rms, points, rejected, ...).
    stage_sigma_mm : float
        The per-positioning 1σ used for the single-shot positions.
    warnings : list of str
    """

    links: CellLinks
    arm_mm: FloatArray
    mark_xy: FloatArray
    theta_gain: float
    loops: list[LoopCheck]
    slip_mm: float | None
    steps: dict[str, Any]
    stage_sigma_mm: float
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(lp.ok for lp in self.loops)

    def to_dict(self) -> dict[str, Any]:
        return {
            "links": self.links.to_dict(),
            "arm_mm": self.arm_mm.tolist(),
            "mark_xy": self.mark_xy.tolist(),
            "theta_gain": self.theta_gain,
            "loop_closures": [lp.to_dict() for lp in self.loops],
            "slip_mm": self.slip_mm,
            "steps": self.steps,
            "stage_sigma_mm": self.stage_sigma_mm,
            "warnings": list(self.warnings),
        }


def _sim_params(t: Any) -> FloatArray:
    return np.array([t.x, t.y, t.theta, t.scale])


def _apply(p: FloatArray, mirrored: bool, uv: FloatArray) -> FloatArray:
    """Similarity (x, y, θ rad, λ) applied to (N, 2) points."""
    m = np.diag([1.0, -1.0]) if mirrored else np.eye(2)
    lin = p[3] * rot(p[2]) @ m
    return uv @ lin.T + p[:2]


def _linear(p: FloatArray, mirrored: bool) -> FloatArray:
    m = np.diag([1.0, -1.0]) if mirrored else np.eye(2)
    return p[3] * rot(p[2]) @ m


def _tip_lsq(y: FloatArray, theta_deg: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``y_k = c + R(θ_k) r``: least squares for (c, r) and its covariance."""
    th = np.radians(theta_deg)
    c, s = np.cos(th), np.sin(th)
    n = len(th)
    a = np.zeros((2 * n, 4))
    a[0::2, 0] = 1.0
    a[1::2, 1] = 1.0
    a[0::2, 2], a[0::2, 3] = c, -s
    a[1::2, 2], a[1::2, 3] = s, c
    b = y.reshape(-1)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    dof = max(2 * n - 4, 1)
    s2 = float(np.sum((a @ sol - b) ** 2) / dof)
    cov = s2 * np.linalg.pinv(a.T @ a)
    return sol, cov


def _loop(name: str, what: str, cycle: tuple[str, ...], d: FloatArray, cov: FloatArray,
          tol: float) -> LoopCheck:
    try:
        mah = float(math.sqrt(max(float(d @ np.linalg.solve(cov, d)), 0.0)))
    except np.linalg.LinAlgError:
        mah = math.inf
    norm = float(np.linalg.norm(d))
    sig = float(math.sqrt(max(np.trace(cov) / 2.0, 0.0)))
    return LoopCheck(name, what, (float(d[0]), float(d[1])), norm, mah, sig, tol,
                     bool(norm <= tol), LoopClosure(cycle, norm, 0.0, 0.0))


#: The camera models of a cell's camera step (``fit.model``): their plane map must be a
#: similarity (the links are similarities), after a tilted camera's keystone for the
#: ``*keystone*`` ones (:class:`calib.pnp.geometry.CameraKeystone`); ``auto`` chooses
#: among them.
CAMERA_MODELS: tuple[str, ...] = ("auto", "similarity", "keystone", "lens_similarity",
                                  "lens_keystone", "lens_similarity_k3", "lens_keystone_k3")


def fit_camera(uv: FloatArray, target: FloatArray, size_wh: tuple[int, int], *,
               model: str = "auto", ransac_mm: float | None = 0.05, source: str = "pixel",
               target_frame: str = "stage", step: str = "",
               corners: FloatArray | None = None) -> tuple[Any, Any]:
    """One camera step's fit, with the session's model selection and lens models.

    ``auto`` compares a similarity, the same after a tilted camera's keystone
    (``keystone``: the two perspective terms of a homography about the image centre,
    :func:`calib.fit.models.lens.keystone_apply`) and the lens models on either plane
    map (``lens_similarity``, ``lens_keystone``, and their ``k3`` orders) by the BIC rule
    of :func:`calib.fit.compare_models` (one MSAC inlier set for all: the largest
    consensus any of them finds) and keeps the one it recommends: a lens, a keystone,
    only when the data need them. A model the points cannot support (too few, too
    little of the image covered) is skipped in ``auto`` (the comparison says why);
    named, it is an error.

    Returns
    -------
    (FitResult, ModelComparison or None)

    Raises
    ------
    InvalidInputError
        A model that is not one of :data:`CAMERA_MODELS`.
    calib.errors.InsufficientDataError
        A named lens model the points do not determine (the message names the step).
    """
    from calib.errors import CalibError
    from calib.fit import compare_models, fit
    from calib.fit.models.lens import keystone_model, lens_model

    if model not in CAMERA_MODELS:
        raise InvalidInputError(f"step {step!r}: camera model {model!r} is not one of "
                                f"{', '.join(CAMERA_MODELS)}")
    kw: dict[str, Any] = {"mirror": "auto", "ransac": ransac_mm, "source": source,
                          "target": target_frame}
    lenses = {"keystone": keystone_model(size_wh),
              "lens_similarity": lens_model(size_wh, base="similarity", order="k2"),
              "lens_keystone": keystone_model(size_wh, order="k2"),
              "lens_similarity_k3": lens_model(size_wh, base="similarity", order="k3"),
              "lens_keystone_k3": keystone_model(size_wh, order="k3")}
    if model == "similarity":
        return fit(uv, target, "similarity", **kw), None
    if model != "auto":
        try:
            return _with_corners(fit(uv, target, lenses[model], **kw), corners, None), None
        except CalibError as exc:
            raise type(exc)(f"step {step!r}: {exc}") from None
    # a lens the points cannot determine is no candidate (said, not fitted: the check
    # is the lens model's own, before its costly robust fit)
    candidates: list[Any] = ["similarity"]
    skipped: dict[str, str] = {}
    for name, spec in lenses.items():
        try:
            spec._check_points(np.asarray(uv, float))
        except CalibError as exc:
            skipped[name] = str(exc)
        else:
            candidates.append(spec)
    comparison = compare_models(uv, target, candidates, same_units=False, **kw)
    comparison.skipped.update(skipped)
    from calib.fit.models.lens import AUTO_ORDERS

    return _with_corners(comparison.results[comparison.recommended], corners,
                         AUTO_ORDERS), comparison


def _with_corners(result: Any, corners: FloatArray | None, orders: Any) -> Any:
    """A lens fit refined with the marks' corners (anything else unchanged)."""
    from calib.fit import refine_with_shape

    if corners is None or _camera_lens(result, "down") is None:
        return result
    return refine_with_shape(result, np.asarray(corners, float), orders=orders)


def _camera_lens(result: Any, camera: str) -> CameraLens | None:
    """The :class:`CameraLens` of a camera fit (None: no lens model)."""
    from calib.fit.models.lens import LensModel

    m = getattr(result, "_model", None)
    if not isinstance(m, LensModel) or not m.coeffs:
        return None
    return CameraLens(camera, m.nominal, tuple(m.coeffs))


def _camera_keystone(result: Any, camera: str) -> CameraKeystone | None:
    """The :class:`CameraKeystone` of a camera fit (None: its plane map has none)."""
    m = getattr(result, "_model", None)
    if getattr(m, "base", None) != "keystone":
        return None
    c = m.centre  # type: ignore[union-attr]
    return CameraKeystone(camera, (float(c[0]), float(c[1])))


def _pixel_maps(lens: CameraLens | None, ks: CameraKeystone | None) -> tuple[Any, Any]:
    """A camera's (ideal(extra, uv), raw(extra, q)): raw pixels -> the pixels its similarity
    maps (undistort, then the keystone) and back, ``extra`` its fit's parameters after the
    similarity's four (keystone terms first, then the lens coefficients)."""
    nk = 0 if ks is None else 2

    def ideal(extra: FloatArray, uv: FloatArray) -> FloatArray:
        out = uv if lens is None else np.asarray(
            lens.lens(extra[nk:]).undistort(uv), float).reshape(uv.shape)
        return out if ks is None else ks.rectify(extra[:nk], out).reshape(uv.shape)

    def raw(extra: FloatArray, q: FloatArray) -> FloatArray:
        out = q if ks is None else ks.rectify(-np.asarray(extra[:nk]), q).reshape(q.shape)
        return out if lens is None else np.asarray(
            lens.lens(extra[nk:]).distort(out), float).reshape(q.shape)

    return ideal, raw


def _camera_params(result: Any) -> FloatArray:
    """(x, y, θ rad, λ[, keystone terms][, lens coefficients]) of a camera fit, in its
    covariance's order."""
    if result.transform is not None:
        return _sim_params(result.transform)
    return np.asarray(result._p, float).copy()


def solve_cell(
    obs: CellObservations,
    *,
    ransac_mm: float | None = 0.05,
    loop_tolerance_mm: float = 0.010,
    slip_tolerance_mm: float = 0.005,
    provenance: dict[str, str] | None = None,
    model: str = "auto",
) -> CellSolution:
    """Every link of the cell from the observations of one calibration.

    Parameters
    ----------
    obs : CellObservations
    ransac_mm : float, optional
        MSAC inlier threshold of the two camera fits.
    loop_tolerance_mm : float
        Largest acceptable loop-closure difference.
    slip_tolerance_mm : float
        Largest acceptable shift of the slide on the nozzle (else a warning here; the
        acquisition stops at once).
    provenance : dict, optional
        Link name -> where it came from (stored in the frame graph).
    model : str
        The camera model of both camera steps (:data:`CAMERA_MODELS`, see
        :func:`fit_camera`): ``auto`` fits a lens per camera when its data need it.
        With a lens every other pixel of that camera (the θ circle, the look, the tip,
        the slip) is undistorted through it, and the lens's coefficients join the link
        vector with their covariance.

    Raises
    ------
    InsufficientDataError
        Too few points in a step (the message names the step).
    """
    from calib.circle import fit_circle

    warnings: list[str] = []
    for name, n, need in (("down", len(obs.down_uv), 3), ("up", len(obs.up_uv), 3),
                          ("theta", len(obs.theta_uv), 3), ("look", len(obs.look_uv), 1)):
        if n < need:
            raise InsufficientDataError(f"step {name!r}: {n} usable point(s), need at least "
                                        f"{need}; check that its mark was found")
    cd = image_centre(obs.down_size)
    fd, cmp_d = fit_camera(obs.down_uv, -obs.down_s, obs.down_size, model=model,
                           ransac_mm=ransac_mm, source="downpixel", target_frame="head",
                           step="down", corners=obs.down_corners)
    fu, cmp_u = fit_camera(obs.up_uv, obs.up_s, obs.up_size, model=model,
                           ransac_mm=ransac_mm, source="uppixel", target_frame="stage",
                           step="up", corners=obs.up_corners)
    for w in (*fd.warnings, *fu.warnings):
        warnings.append(str(w))
    ld, lu = _camera_lens(fd, "down"), _camera_lens(fu, "up")
    kd, ku = _camera_keystone(fd, "down"), _camera_keystone(fu, "up")
    lenses = tuple(x for x in (ld, lu) if x is not None)
    keystones = tuple(x for x in (kd, ku) if x is not None)
    zd, zu = _camera_params(fd), _camera_params(fu)
    nd, nu = len(zd), len(zu)
    idd, _ = _pixel_maps(ld, kd)  # raw px -> the pixels the similarity maps, and back
    idu, rawu = _pixel_maps(lu, ku)

    theta_ideal = idu(zu[4:], obs.theta_uv)
    circ = fit_circle(theta_ideal)
    warnings.extend(f"step 'theta': {w}" for w in circ.warnings)
    # the circle's centre as a raw pixel: a change of the lens (or keystone) moves it as
    # it moves a point
    c_raw = rawu(zu[4:], circ.center[None])[0]
    sigma_stage = float(obs.stage_sigma_mm if obs.stage_sigma_mm is not None else fd.sigma0)
    sigma_stage = max(sigma_stage, 1e-6)
    has_tip = obs.tip_uv is not None and len(obs.tip_uv) >= 3
    if not has_tip:
        warnings.append("step 'tip' missing: runout not measured (taken as 0)")
    s_c = obs.theta_s.mean(axis=0)
    look_mean_s = obs.look_s.mean(axis=0)
    dm, um = bool(fd.mirrored), bool(fu.mirrored)

    def tip_fit(up_p: FloatArray) -> tuple[FloatArray, FloatArray]:
        assert obs.tip_uv is not None and obs.tip_s is not None
        y = _apply(up_p, um, idu(up_p[4:], obs.tip_uv)) - obs.tip_s
        return _tip_lsq(y, np.asarray(obs.tip_theta_deg))

    tip0, tip_cov = tip_fit(zu) if has_tip else (np.zeros(4), np.zeros((4, 4)))
    tip_cov[:2, :2] += np.eye(2) * sigma_stage**2 * has_tip
    # z = [D_raw(4 + lens), U_raw(4 + lens), circle centre px(2), look noise(2),
    #      place noise(2), pick noise(2), tip noise(4)]
    oc = nd + nu
    z0 = np.concatenate([zd, zu, circ.center, np.zeros(2), np.zeros(2), np.zeros(2),
                         np.zeros(4)])
    nz = oc + 12
    cov_z = np.zeros((nz, nz))
    cov_z[0:nd, 0:nd] = fd.cov
    cov_z[nd:oc, nd:oc] = fu.cov
    # (cx, cy, radius); the θ points share one x, y positioning (only θ moves between
    # them), whose error moves the whole circle: its scatter cannot show it (same for the
    # tip's axis)
    shared_px = sigma_stage / max(float(zu[3]), 1e-12)
    cov_z[oc:oc + 2, oc:oc + 2] = np.asarray(circ.cov)[:2, :2] + np.eye(2) * shared_px**2
    cov_z[oc + 2:oc + 4, oc + 2:oc + 4] = np.eye(2) * sigma_stage**2 / len(obs.look_uv)
    cov_z[oc + 4:oc + 6, oc + 4:oc + 6] = np.eye(2) * sigma_stage**2
    cov_z[oc + 6:oc + 8, oc + 6:oc + 8] = np.eye(2) * sigma_stage**2
    cov_z[oc + 8:oc + 12, oc + 8:oc + 12] = tip_cov
    rp = rot(math.radians(obs.place_theta_deg))
    rk = rot(math.radians(obs.pick_theta_deg))
    c_ideal0 = idu(zu[4:], c_raw[None])[0]

    def derived(z: FloatArray) -> FloatArray:
        d_raw, u_raw = z[0:nd], z[nd:oc]
        cp = z[oc:oc + 2] + (idu(u_raw[4:], c_raw[None])[0] - c_ideal0)
        ld_lin = _linear(d_raw, dm)
        c_id = idd(d_raw[4:], cd[None])[0]  # the raw image centre's ideal pixel
        t_d = -ld_lin @ c_id
        m_xy = -_apply(d_raw, dm, c_id[None])[0]
        q = s_c - _apply(u_raw, um, cp[None])[0]
        look_c = idd(d_raw[4:], obs.look_uv) - c_id
        w = look_mean_s + (look_c @ ld_lin.T).mean(axis=0) + z[oc + 2:oc + 4]
        a_place = w - (obs.place_s + z[oc + 4:oc + 6]) - rp @ q
        a_pick = m_xy - (obs.pick_s + z[oc + 6:oc + 8]) - rk @ q
        a = 0.5 * (a_place + a_pick)
        t_u = u_raw[:2] + a + q
        if has_tip:
            tip = (tip_fit(u_raw)[0] if not np.array_equal(u_raw, zu) else tip0) \
                + z[oc + 8:oc + 12]
            r, loop2 = tip[2:4], tip[0:2] + q
        else:
            r, loop2 = np.zeros(2), np.zeros(2)
        links = [t_d[0], t_d[1], d_raw[2], d_raw[3], t_u[0], t_u[1], u_raw[2], u_raw[3],
                 a[0], a[1], r[0], r[1]]
        return np.concatenate([links, d_raw[4:], u_raw[4:], q, m_xy, a_place - a_pick, loop2])

    steps_h = np.full(nz, 1e-5)
    steps_h[2], steps_h[nd + 2] = 1e-6, 1e-6
    steps_h[3], steps_h[nd + 3] = 1e-6 * zd[3], 1e-6 * zu[3]
    steps_h[4:nd], steps_h[nd + 4:oc] = 1e-6, 1e-6
    for first, ks in ((4, kd), (nd + 4, ku)):  # keystone terms (1/px): 0.001 px at 320 px
        if ks is not None:
            steps_h[first:first + 2] = 1e-8
    steps_h[oc:oc + 2] = 1e-3
    out0 = derived(z0)
    jac = numeric_jacobian(derived, z0, steps_h)
    cov_all = jac @ cov_z @ jac.T
    nl = len(LINK_NAMES) + (nd - 4) + (nu - 4)
    links = CellLinks(out0[:nl], cov_all[:nl, :nl], dm, um, dict(provenance or {}), lenses,
                      keystones)
    q, m_xy = out0[nl:nl + 2], out0[nl + 2:nl + 4]
    loops = [_loop("nozzle_offset", "θ axis in the head frame from the pick (where the "
                   "head camera saw the slide before) and from the place (where it sees it "
                   "after)", ("head", "nozzle[place]", "nozzle[pick]", "head"),
                   out0[nl + 4:nl + 6], cov_all[nl + 4:nl + 6, nl + 4:nl + 6],
                   loop_tolerance_mm)]
    if has_tip:
        loops.append(_loop("theta_axis", "θ axis in the bottom camera from the slide's "
                           "circle and from the bare tip's", ("uppixel", "nozzle[slide]",
                                                              "nozzle[tip]", "uppixel"),
                           out0[nl + 6:nl + 8], cov_all[nl + 6:nl + 8, nl + 6:nl + 8],
                           loop_tolerance_mm))
    for lp in loops:
        if not lp.ok:
            warnings.append(
                f"loop closure {lp.name!r}: the two measurements differ by "
                f"{lp.norm_mm * 1000:.1f} µm (tolerance {lp.tolerance_mm * 1000:.1f} µm, "
                f"{lp.mahalanobis:.1f}σ): {lp.what}; check that the slide did not move on "
                "the nozzle or on the bed, and that the bed is flat at the park place")
    # the θ axis gain: measured mark angle about the centre vs commanded θ
    pts = _apply(zu, um, theta_ideal)
    ctr = _apply(zu, um, circ.center[None])[0]
    ang = np.unwrap(np.arctan2(pts[:, 1] - ctr[1], pts[:, 0] - ctr[0]))
    th = np.radians(obs.theta_deg)
    gain = float(np.polyfit(th, ang, 1)[0]) if np.ptp(th) > 0 else math.nan
    if math.isfinite(gain) and abs(gain - 1.0) > 0.01:
        warnings.append(f"step 'theta': the mark turned {gain:.4f}° per commanded degree "
                        "(expected 1): check the θ axis steps/degree and its direction")
    slip = None
    if obs.slip_uv is not None and obs.slip_s is not None:
        both = idu(zu[4:], np.vstack([np.asarray(obs.slip_uv, float).reshape(1, 2),
                                      obs.up_uv[obs.slip_ref][None]]))
        p1 = _apply(zu, um, both[:1])[0] - obs.slip_s
        p0 = _apply(zu, um, both[1:])[0] - obs.up_s[obs.slip_ref]
        slip = float(np.linalg.norm(p1 - p0))
        if slip > slip_tolerance_mm:
            warnings.append(f"step 'slip': the slide moved {slip * 1000:.1f} µm on the nozzle "
                            f"during the carry (tolerance {slip_tolerance_mm * 1000:.1f} µm): "
                            "check the vacuum and the nozzle tip")
    steps = {
        "down": _fit_summary(fd, cmp_d, dm, obs.down_uv, obs.down_size),
        "up": _fit_summary(fu, cmp_u, um, obs.up_uv, obs.up_size),
        "theta": {"points": int(len(obs.theta_uv)), "radius_px": circ.radius,
                  "rms_px": circ.rms, "center_px": circ.center.tolist(),
                  "arc_deg": circ.arc_deg, "gain": gain},
        "look": {"points": int(len(obs.look_uv))},
        "tip": ({"points": int(len(obs.tip_uv)),  # type: ignore[arg-type]
                 "runout_um": float(np.linalg.norm(out0[10:12]) * 1000)}
                if has_tip else None),
    }
    for cam, size in (("down", obs.down_size), ("up", obs.up_size)):
        if links.keystone(cam) is not None:  # what the similarity alone misses at worst
            steps[cam]["keystone_max_mm"] = links.keystone_loss_mm(cam, size)
    return CellSolution(links, q, m_xy, gain, loops, slip, steps, sigma_stage, warnings)


def field_coverage(uv: FloatArray, size_wh: tuple[int, int]) -> dict[str, float]:
    """How much of the image a step's marks covered: their extent as fractions of the
    width and height, and their reach from the centre as a fraction of the half diagonal
    (what a lens fit needs: :data:`calib.fit.models.lens.MIN_COVERAGE`)."""
    w, h = size_wh
    c = image_centre(size_wh)
    ext = np.ptp(uv, axis=0) if len(uv) else np.zeros(2)
    reach = float(np.max(np.linalg.norm(uv - c, axis=1))) if len(uv) else 0.0
    return {"width": float(ext[0] / w), "height": float(ext[1] / h),
            "reach": reach / float(np.hypot(w - 1, h - 1) / 2.0),
            "u_px": [float(uv[:, 0].min()), float(uv[:, 0].max())] if len(uv) else None,
            "v_px": [float(uv[:, 1].min()), float(uv[:, 1].max())] if len(uv) else None}


def _fit_summary(result: Any, comparison: Any, mirrored: bool, uv: FloatArray,
                 size_wh: tuple[int, int]) -> dict[str, Any]:
    """A camera step's entry of ``steps``: the fit's figures, the model and why."""
    out: dict[str, Any] = {
        "points": result.n_points, "rejected": int(result.n_rejected), "rms_mm": result.rms,
        "max_mm": result.max, "mirrored": mirrored, "sigma0_mm": result.sigma0,
        "model": result.model, "field": field_coverage(uv, size_wh)}
    if comparison is not None:
        out["model_reason"] = comparison.reason
        out["models"] = {r["model"]: {"k": r["k"], "rms_mm": r["rms"], "bic": r["bic"]}
                         for r in comparison.rows}
        out["models_skipped"] = {k: str(v) for k, v in comparison.skipped.items()}
    return out
