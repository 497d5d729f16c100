"""Solving: observations -> Solution (model choice, outliers, rotation centre, λ check, truth)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

import calib
from calib import mount as _mount
from calib.calibration import SCHEMA_NAME, SCHEMA_VERSION, Calibration
from calib.config import Config
from calib.errors import CalibError, InsufficientDataError, reword
from calib.iterate import LENS_MODELS, Remeasure, iterate_lens
from calib.observe import Observation
from calib.recording import finite_json, now_iso
from calib.sigmamap import sigma_map
from calib.transform import Transform2D

__all__ = [
    "SolveSettings",
    "Solution",
    "solve_settings",
    "solve",
    "compare_to_truth",
    "THETA_ZERO_TOL_DEG",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SolveSettings:
    """How the fit is done (from ``[fit]``, ``[mount]``, ``[tolerances]``, ``[mark]``)."""

    model: str = "auto"
    mirror: bool | str = "auto"
    ransac_mm: float | None = 0.05
    scale: float | None = None
    mode: str = "fixed_camera"
    fixed_mark_xy: tuple[float, float] = (0.0, 0.0)
    mark_size_mm: float | None = None
    scale_check_rel: float = 0.05
    max_rms_mm: float | None = None
    max_rejected_fraction: float | None = None
    #: Stage positioning repeatability (1σ per axis, mm) the residuals are compared with
    #: (None: not configured; the misfit check assumes a healthy stage's and says so,
    #: :func:`calib.misfit.expected_noise`).
    repeatability_mm: float | None = None
    #: Where it came from (``tolerances.repeatability_mm``, ``sim.faults.repeatability_mm``,
    #: ``--repeatability-mm``), said in the misfit check's result.
    repeatability_source: str = "tolerances.repeatability_mm"


def _repeatability(cfg: Config) -> tuple[float | None, str]:
    """``tolerances.repeatability_mm``, or on a simulated cell the simulator's own; and
    which of them it is."""
    rep = getattr(cfg.tolerances, "repeatability_mm", None)
    if rep is None and cfg.is_simulated and cfg.sim is not None:
        return float(cfg.sim.faults.get("repeatability_mm", 0.0)), "sim.faults.repeatability_mm"
    return rep, "tolerances.repeatability_mm"


def solve_settings(cfg: Config) -> SolveSettings:
    """Fit settings of a configuration."""
    rep, rep_source = _repeatability(cfg)
    return SolveSettings(
        model=cfg.fit.model, mirror=cfg.fit.mirror, ransac_mm=cfg.fit.ransac_mm,
        scale=cfg.fit.scale, mode=cfg.mount.mode,
        fixed_mark_xy=tuple(cfg.mount.fixed_mark_xy),  # type: ignore[arg-type]
        mark_size_mm=cfg.mark.size_mm, scale_check_rel=cfg.tolerances.scale_check_rel,
        max_rms_mm=cfg.tolerances.max_rms_mm,
        max_rejected_fraction=cfg.tolerances.max_rejected_fraction,
        repeatability_mm=rep, repeatability_source=rep_source,
    )


@dataclass
class Solution:
    """What :func:`solve` found.

    Attributes
    ----------
    data : dict
        The calibration.json content.
    result : calib.fit.FitResult
        The final fit.
    comparison : calib.fit.ModelComparison or None
    circle : calib.circle.CircleFit or None
    warnings : list of str
    failed : list of str
        Tolerances the result violates (the session exits non-zero).
    observations : list of Observation
        The observations of the final fit (re-measured through the lens when the
        iteration ran, see :mod:`calib.iterate`).
    iteration : calib.iterate.LensIteration or None
        What the re-measurement through the lens did (None: it did not run).
    """

    data: dict[str, Any]
    result: Any
    comparison: Any
    circle: Any
    warnings: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    observations: list[Observation] = field(default_factory=list)
    iteration: Any = None

    @property
    def calibration(self) -> Calibration:
        return Calibration(self.data)


#: Positions closer than this (mm) count as one θ position (read-back jitter of a
#: foreign recording must not split the θ points of one position).
THETA_POSITION_TOL_MM = 0.02


def _theta_group(obs: Sequence[Observation]) -> list[int]:
    """Indices (into obs) of the θ points: the position with the most distinct θ (≥ 3)."""
    anchors: list[FloatArray] = []
    groups: list[list[int]] = []
    for i, o in enumerate(obs):
        if o.theta is None or o.kind == "backlash":
            continue
        pos = np.asarray(o.commanded if o.commanded is not None else o.stage, dtype=float)
        for k, a in enumerate(anchors):
            if float(np.max(np.abs(pos - a))) <= THETA_POSITION_TOL_MM:
                groups[k].append(i)
                break
        else:
            anchors.append(pos)
            groups.append([i])
    best: list[int] = []
    for members in groups:
        distinct = {round(obs[i].theta, 6) for i in members}  # type: ignore[arg-type]
        if len(distinct) >= 3 and len(distinct) > len({round(obs[i].theta, 6)  # type: ignore[arg-type]
                                                      for i in best}):
            best = members
    return best


#: |θ| up to this (degrees) counts as θ = 0: the last digit of a controller's report
#: (GRBL prints 3 decimals) or an encoder's read-back jitter must not take a grid point
#: out of the xy fit. 0.001° moves a mark 10 mm off the axis by 0.17 µm.
THETA_ZERO_TOL_DEG = 1e-3


def _is_rotated(o: Observation) -> bool:
    return o.theta is not None and abs(o.theta) > THETA_ZERO_TOL_DEG


def _map(result: Any, p: FloatArray) -> FloatArray:
    """The fitted map at one pixel (2,) (any model, the lens model included)."""
    return np.asarray(result.predict(np.asarray(p, dtype=float).reshape(1, 2)))[0]


def _jacobian(result: Any, p: FloatArray, h: float = 0.5) -> FloatArray:
    """d map(p) / d p, 2×2, by central differences (exact for affine maps)."""
    e = np.eye(2) * h
    return np.column_stack([(_map(result, p + e[k]) - _map(result, p - e[k])) / (2 * h)
                            for k in range(2)])


def _num(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def solve(
    obs: Sequence[Observation],
    settings: SolveSettings,
    *,
    skipped: Sequence[dict[str, str]] = (),
    image_size: tuple[int, int] | None = None,
    meta: dict[str, Any] | None = None,
    remeasure: Remeasure | None = None,
    no_remeasure: str | None = None,
    shape: bool = True,
) -> Solution:
    """Fit the calibration from observations and assemble calibration.json.

    Parameters
    ----------
    obs : sequence of Observation
    settings : SolveSettings
    skipped : sequence of dict
        Frames without a usable mark (recorded in the file).
    image_size : (int, int), optional
        (width, height), for the σ map and the field corners.
    meta : dict, optional
        ``cell``, ``camera``, ``mark``, ``source`` and ``truth`` entries of the file.
    remeasure : callable, optional
        ``remeasure(lens) -> (observations, skipped)`` (a
        :class:`calib.observe.LensRemeasure` of the same frames). When the chosen model
        is a lens model, the marks are re-measured through the fitted lens and the
        model fitted again (model choice included), until the centres stop moving
        (:func:`calib.iterate.iterate_lens`); the lens block of the file records it
        (``remeasure``) and the frames a re-measurement skips are among ``skipped``.
        Without it the fit is made once, on ``obs``.
    no_remeasure : str, optional
        Why no ``remeasure`` could be given (e.g. ``camera.intrinsics`` is set): a
        warning when a lens model is chosen.
    shape : bool
        In every round of the re-measurement, refine the lens fit jointly with the
        re-measured corners of the marks (:func:`calib.fit.shape.refine_with_shape`, one
        mark template: the fit's points are all at θ = 0; the next round re-measures
        through that lens); with model ``auto`` in the lens order the joint fit's BIC
        picks (k2, k3, and rational once k3 is chosen: ``AUTO_ORDERS``), the orders it
        was compared with its rivals beyond the marks' reach
        (:mod:`calib.fit.extrapolate`); the lens block records it (``shape``, its
        ``orders``). False: centres only.
        (The first fit, of the straight-edge corners, never has it: they are biased.)

    Raises
    ------
    InsufficientDataError
        Too few usable points for the model.
    """
    meta = dict(meta or {})
    warnings: list[str] = []
    obs = list(obs)
    rnd = _fit_round(obs, settings, image_size)
    iteration = None
    if rnd.model in LENS_MODELS and remeasure is not None:
        iteration = iterate_lens(
            obs, rnd, lambda o: _fit_round(o, settings, image_size, shape=shape), remeasure)
        obs, rnd = iteration.observations, iteration.fit
        skipped = [*skipped, *iteration.skipped]
        if iteration.note:
            warnings.append(f"lens re-measurement: {iteration.note}")
    elif rnd.model in LENS_MODELS and no_remeasure:
        warnings.append(f"model {rnd.model}: the marks were not re-measured through the "
                        f"fitted lens ({no_remeasure}); their centres keep the bias of "
                        "straight-edge refinement under distortion")
    used, pix, tgt, model, result, comparison = (rnd.used, rnd.pix, rnd.tgt, rnd.model,
                                                  rnd.result, rnd.comparison)
    warnings += rnd.warnings
    tgroup, frame = rnd.tgroup, _mount.target_frame(settings.mode)
    circle, rc = _rotation_centre(obs, tgroup, result, settings, warnings)
    scale_check = _scale_check(obs, used, result, settings, warnings)
    points = _points_table(obs, used, tgroup, result, circle)
    failed = _failed_tolerances(result, settings)
    misfit = _misfit(obs, used, result, settings, image_size, comparison, pix, tgt, frame)
    if misfit is not None and not misfit["ok"]:
        failed.append(misfit["message"])
    motion = _backlash(obs, used, result, settings, meta, misfit, failed)
    warnings += failed
    warnings[:] = [config_words(w) for w in warnings]
    data = _calibration_data(
        result, settings, meta, model=model, frame=frame, comparison=comparison, rc=rc,
        scale_check=scale_check, points=points, skipped=skipped, image_size=image_size,
        warnings=warnings, failed=failed,
    )
    data["misfit"] = misfit
    if motion is not None:
        data["motion"] = motion
    if data["lens"] is not None and iteration is not None:
        data["lens"]["remeasure"] = iteration.to_dict()
        data["lens"]["shape"] = finite_json(getattr(result, "shape", None))
    truth = meta.get("truth_transform")
    if truth is not None:
        data["truth"] = compare_to_truth(result, truth, image_size, lens=meta.get("truth_lens"))
    return Solution(data, result, comparison, circle, warnings, failed, obs, iteration)


def _with_shape(result: Any, used: Sequence[Observation], warnings: list[str],
                orders: tuple[str, ...] | None = None) -> Any:
    """``result`` refined with the corners of its points' marks (the shape term); with
    ``orders``, in the lens order the joint fit's BIC picks among them."""
    from calib.fit import refine_with_shape

    corners = np.full((len(used), 4, 2), np.nan)
    for k, o in enumerate(used):
        if o.corners is not None:
            corners[k] = o.corners
    new = refine_with_shape(result, corners, orders=orders)
    warnings += [w for w in new.warnings if w not in result.warnings]
    return new


@dataclass
class _Round:
    """One fit of a set of observations (model choice included)."""

    used: list[int]
    pix: FloatArray
    tgt: FloatArray
    model: str
    result: Any
    comparison: Any
    tgroup: set[int]
    warnings: list[str]


def _fit_round(obs: list[Observation], settings: SolveSettings,
               image_size: tuple[int, int] | None, *, shape: bool = False) -> _Round:
    """Kinds, the usable points and the model comparison and fit of ``obs``; with
    ``shape`` a lens fit is then refined with the marks' corners."""
    tgroup = _assign_kinds(obs)
    used = _usable_points(obs, settings.model)
    pix = np.array([obs[i].pixel for i in used])
    stage = np.array([obs[i].stage for i in used])
    tgt = _mount.fit_targets(settings.mode, stage, settings.fixed_mark_xy)
    frame = _mount.target_frame(settings.mode)
    warnings: list[str] = []
    try:
        model, result, comparison = _fit_model(pix, tgt, frame, settings, warnings, image_size)
    except CalibError as exc:  # in the configuration's words, not the library's
        worded = config_words(str(exc))
        if worded == str(exc):
            raise
        raise type(exc)(worded) from None
    if shape and model in LENS_MODELS:
        from calib.fit.models.lens import AUTO_ORDERS

        # auto: the corners choose the lens order (the centres rarely see a k3)
        orders = AUTO_ORDERS if settings.model == "auto" else None
        result = _with_shape(result, [obs[i] for i in used], warnings, orders)
        model = result.model
    return _Round(used, pix, tgt, model, result, comparison, tgroup, warnings)


def _assign_kinds(obs: list[Observation]) -> set[int]:
    """Mark each observation without a kind ``theta`` or ``grid``; return the θ group."""
    tgroup = set(_theta_group(obs))
    for i, o in enumerate(obs):
        if not o.kind:
            o.kind = "theta" if i in tgroup else "grid"
    return tgroup


def _usable_points(obs: Sequence[Observation], model_req: str) -> list[int]:
    """Indices of the points the xy fit uses (θ = 0); too few for the model is an error."""
    from calib.fit import MIN_PAIRS

    used = [i for i, o in enumerate(obs) if not _is_rotated(o) and o.kind != "backlash"]
    need = MIN_PAIRS.get(model_req if model_req != "auto" else "similarity", 2) + 1
    if len(used) < need:
        raise InsufficientDataError(
            f"only {len(used)} usable point(s) with the mark found (θ = 0); model "
            f"{model_req!r} needs at least {need}"
        )
    return used


def _model_spec(name: str, image_size: tuple[int, int] | None) -> Any:
    """The model to fit for a configured name (a lens model configured for the image)."""
    from calib.fit import get_model
    from calib.fit.models.lens import LensModel, lens_model

    spec = get_model(name)
    if not isinstance(spec, LensModel):
        return name
    if image_size is None:
        raise InsufficientDataError(
            f"model {name!r} needs the image size (it fixes the nominal focal length and "
            "the principal point), and none is known for these observations"
        )
    return lens_model(image_size, base=spec.base, order=spec.order)


#: The fitting library's words for an option, and the configuration key that sets it.
_CONFIG_WORDS = (
    ("pass mirror=True or False", "set fit.mirror = true or false in the configuration"),
    ("pass mirror explicitly", "set fit.mirror = true or false in the configuration"),
    ("mirror='auto'", 'fit.mirror = "auto"'),
)


def config_words(text: str) -> str:
    """A fitting message in the words of the cell configuration (sessions, recalibrate)."""
    return reword(text, _CONFIG_WORDS)


def _fit_model(pix: FloatArray, tgt: FloatArray, frame: str, settings: SolveSettings,
               warnings: list[str], image_size: tuple[int, int] | None = None,
               ) -> tuple[str, Any, Any]:
    """The model comparison and the final fit: (model, FitResult, ModelComparison or None).

    The comparison has the lens models as candidates when the image size is known.
    """
    from calib.fit import compare_models, default_models, fit
    from calib.fit.models.lens import lens_candidates

    kw: dict[str, Any] = {"mirror": settings.mirror, "ransac": settings.ransac_mm,
                          "source": "pixel", "target": frame, "unit": "mm"}
    comparison = None
    models = [*default_models(len(pix), False, settings.scale), *lens_candidates(image_size)]
    try:
        comparison = compare_models(pix, tgt, models, scale=settings.scale, same_units=False,
                                    **kw)
    except CalibError as exc:
        warnings.append(f"model comparison failed: {exc}")
    if settings.model == "auto":
        if comparison is None:
            model = "similarity"
            result = fit(pix, tgt, model, **kw)
        else:
            model = comparison.recommended
            result = comparison.results[model]
    else:
        model = settings.model
        result = fit(pix, tgt, _model_spec(model, image_size), scale=settings.scale, **kw)
    warnings += list(result.warnings)
    return model, result, comparison


def _linear_part(result: Any) -> FloatArray:
    """The fitted map's 2×2 linear part (mm/px) at the image: its Jacobian at the centroid."""
    from calib.fit.models.lens import lens_parts

    parts = lens_parts(result)
    m = parts[1] if parts is not None else result.transform.matrix
    return np.asarray(m, dtype=float)[:2, :2] / float(m[2, 2])


def _misfit(obs: Sequence[Observation], used: list[int], result: Any, settings: SolveSettings,
            image_size: tuple[int, int] | None, comparison: Any, pix: FloatArray,
            tgt: FloatArray, frame: str) -> dict[str, Any] | None:
    """Residuals against the noise and their spatial structure (:mod:`calib.misfit`)."""
    from calib.fit.models.lens import lens_parts
    from calib.misfit import backlash_split, check_misfit, expected_noise

    inl = np.asarray(result.inliers, dtype=bool)
    if inl.sum() < 3:
        return None
    idx = [used[k] for k in np.flatnonzero(inl)]
    scatter = np.array([np.full(2, np.nan) if obs[i].scatter_px is None
                        else np.asarray(obs[i].scatter_px, dtype=float) for i in idx])
    frames = np.array([max(len(obs[i].images), 1) for i in idx])
    corners = np.array([np.full((4, 2), np.nan) if obs[i].corners is None
                        else np.asarray(obs[i].corners, dtype=float) for i in idx])
    parts = lens_parts(result)
    sigma, noise = expected_noise(
        scatter, frames, float(result.params["scale"]), settings.repeatability_mm,
        repeatability_source=settings.repeatability_source, corners=corners,
        undistort=None if parts is None else parts[0].undistort)
    report = check_misfit(pix[inl], result.residuals[inl], _linear_part(result),
                          model=result.model, n_params=len(result.param_names), sigma_mm=sigma,
                          image_size=image_size, noise=noise)
    # backlash: the split by approach direction over every point (RANSAC may have rejected
    # the points it moved most as outliers)
    split = backlash_split(result.residuals, _approach_of(obs)[np.asarray(used, dtype=int)],
                           uv=pix, n_params=len(result.param_names))
    if split is not None:
        report.structures.append(split)
        report.structures.sort(key=lambda s: (s.p_value, -s.explained))
    out = report.to_dict()
    out["repeatability_mm"] = noise.repeatability_mm
    if report.ok:
        return out
    better = report.suggested_model
    names = _lens_variants(better) if better in LENS_MODELS else (better,)
    skipped = [] if comparison is None else [m for m in names if m in comparison.skipped]
    if better is not None and skipped and len(skipped) == len(names):
        out["message"] += f" (model {skipped[0]} could not be fitted here: " \
                          f"{comparison.skipped[skipped[0]]})"
    elif better is not None and result.n_rejected:
        out.update(_not_outliers(result, better, settings, image_size, pix, tgt, frame, used,
                                 obs))
        if out.get("not_outliers"):
            pts = ", ".join(str(p) for p in out["not_outliers"])
            out["message"] += (f"; the {len(out['not_outliers'])} point(s) rejected as outliers "
                               f"(point {pts}) fit model {better} within "
                               f"{out['not_outliers_max_mm'] * 1000:.1f} µm: they are not "
                               "outliers, the model is wrong")
    return out


def _backlash(obs: Sequence[Observation], used: list[int], result: Any,
              settings: SolveSettings, meta: dict[str, Any], misfit: dict[str, Any] | None,
              failed: list[str]) -> dict[str, Any] | None:
    """calibration.json ``motion``: the approach the points were taken with and the
    backlash measured from the points approached the other way (:mod:`calib.backlash`);
    its checks join ``failed``."""
    from calib.backlash import backlash_checks, measure_backlash
    from calib.misfit import CENTRE_PER_CORNER

    motion = meta.get("motion")
    if not motion:
        return None
    motion = {**motion}
    approach = motion.get("approach") or {}
    if approach.get("mode") != "one_sided":
        return motion
    sign = {"+": 1, "-": -1}
    direction = [sign[approach["direction"][a]] for a in ("x", "y", "theta")]
    noise = (misfit or {}).get("noise") or {}
    rep = float(noise.get("repeatability_mm") or 0.0)
    det = float(noise.get("detection_rms_mm") or 0.0)
    frame_px = noise.get("frame_px")
    sides = [o.side_px for o in obs if o.kind == "backlash" and math.isfinite(o.side_px)]
    k = max((len(o.images) for o in obs if o.kind == "backlash"), default=1) or 1
    theta_sigma = None
    if frame_px and sides:  # two captures' mark angles: corner noise over the side
        theta_sigma = math.degrees(math.sqrt(2.0) * float(frame_px) / CENTRE_PER_CORNER
                                   / math.sqrt(k) / float(np.mean(sides)))
    measured = measure_backlash(
        obs, lambda p: np.asarray(result.predict(p)), mode=settings.mode,
        fixed_mark_xy=settings.fixed_mark_xy, direction=direction,
        point_sigma_mm=math.hypot(rep, det), mirrored=bool(result.mirrored),
        theta_sigma_deg=theta_sigma)
    motion["backlash"] = measured
    grid = [i for i in used if obs[i].kind == "grid"] or used  # (θ = 0 can be near one)
    cmd = np.array([obs[i].commanded for i in grid if obs[i].commanded is not None])
    step = None  # the plan's step: the smallest distance between two distinct points
    if len(cmd) > 1:
        dist = np.linalg.norm(cmd[:, None, :] - cmd[None, :, :], axis=2)
        dist = dist[dist > 1e-6]
        step = float(dist.min()) if dist.size else None
    failed += backlash_checks(measured, overshoot_mm=float(approach["overshoot_mm"]),
                              overshoot_deg=float(approach["overshoot_deg"]), step_mm=step)
    return motion


def _approach_of(obs: Sequence[Observation]) -> FloatArray:
    """Each observation's approach direction along x, y: as recorded, else from the order
    the points were visited in (:func:`calib.approach.approach_signs`)."""
    from calib.approach import approach_signs

    if obs and all(o.approach is not None for o in obs):
        return np.array([np.asarray(o.approach)[:2] for o in obs], dtype=float)
    order = np.argsort([o.index for o in obs], kind="stable")
    xy = np.array([o.commanded if o.commanded is not None else o.stage for o in obs],
                  dtype=float).reshape(-1, 2)
    out = np.zeros_like(xy)
    out[order] = approach_signs(xy[order])
    return out


def _lens_variants(name: str) -> tuple[str, str]:
    """The lens model of that order on both bases: (similarity, projective)."""
    from calib.fit import get_model
    from calib.fit.models.lens import with_order

    order = get_model(name).order  # type: ignore[attr-defined]
    return tuple(with_order(get_model(n), order).name  # type: ignore[return-value,arg-type]
                 for n in ("lens_similarity", "lens"))


def _not_outliers(result: Any, better: str, settings: SolveSettings,
                  image_size: tuple[int, int] | None, pix: FloatArray, tgt: FloatArray,
                  frame: str, used: list[int], obs: Sequence[Observation]) -> dict[str, Any]:
    """The rejected points that the better model fits (they were no outliers)."""
    from calib.fit import fit

    try:
        simple = result.model in ("rigid", "rigid_scale", "similarity")
        spec = _model_spec(_lens_variants(better)[0] if better in LENS_MODELS and simple
                           else better, image_size)
        alt = fit(pix, tgt, spec, mirror=settings.mirror, ransac=settings.ransac_mm,
                  source="pixel", target=frame, unit="mm")
    except CalibError:
        return {}
    rej = np.asarray(result.rejected, dtype=int)
    ok = rej[np.asarray(alt.inliers, dtype=bool)[rej]]
    if not ok.size:
        return {}
    return {"not_outliers": [int(obs[used[k]].index) for k in ok],
            "not_outliers_max_mm": float(np.max(alt.residual_norms[ok]))}


def _rotation_centre(obs: Sequence[Observation], tgroup: set[int], result: Any,
                     settings: SolveSettings,
                     warnings: list[str]) -> tuple[Any, dict[str, Any] | None]:
    """The circle through the θ points and the rotation centre entry (both None if none)."""
    if len(tgroup) < 3:
        if any(_is_rotated(o) for o in obs):
            warnings.append("θ points present, but fewer than 3 distinct angles at one "
                            "position: no rotation centre")
        return None, None
    from calib.circle import fit_circle

    members = sorted(tgroup)
    cpix, at = _at_one_position(obs, members, result, settings)
    thr = None
    if settings.ransac_mm is not None:
        thr = settings.ransac_mm / max(result.params["scale"], 1e-12)
    try:
        circle = fit_circle(cpix, outlier_threshold=thr)
    except CalibError as exc:
        warnings.append(f"rotation centre not determined: {exc}")
        return None, None
    warnings += [f"rotation centre: {w}" for w in circle.warnings]
    c = np.asarray(circle.center, dtype=float)
    j = _jacobian(result, c)
    cov = j @ np.diag(np.asarray(circle.sigma_center, dtype=float) ** 2) @ j.T
    cov = cov + result.predict_cov(c)[0]
    # the θ points share one x, y positioning (only θ moves between them): its error
    # moves the whole circle, which the circle's own scatter cannot show
    cov = cov + np.eye(2) * float(settings.repeatability_mm or 0.0) ** 2
    rc = {
        "pixel": c.tolist(), "pixel_sigma": np.asarray(circle.sigma_center).tolist(),
        "stage": _map(result, c).tolist(), "stage_sigma": np.sqrt(np.diag(cov)).tolist(),
        "measured_at": np.asarray(at, dtype=float).tolist(),
        "radius_px": float(circle.radius), "arc_deg": float(circle.arc_deg),
        "rms_px": _num(float(circle.rms)), "n_points": len(members),
    }
    return circle, rc


def _at_one_position(obs: Sequence[Observation], members: list[int], result: Any,
                     settings: SolveSettings) -> tuple[FloatArray, FloatArray]:
    """The θ group's pixels as seen from one stage position (a θ point's), and that
    position: a member commanded a little elsewhere (a grid point within
    :data:`THETA_POSITION_TOL_MM`) is moved by the map's inverse Jacobian, so the circle
    is not bent by a point that is not on it (13 µm off: 8.6 µm of centre σ)."""
    def pos(o: Observation) -> FloatArray:
        return np.asarray(o.commanded if o.commanded is not None else o.stage, dtype=float)

    anchor = pos(next((obs[i] for i in members if obs[i].kind == "theta"), obs[members[0]]))
    out = []
    for i in members:
        o = obs[i]
        p = np.asarray(o.pixel, dtype=float)
        d = (_mount.fit_targets(settings.mode, anchor[None, :], settings.fixed_mark_xy)
             - _mount.fit_targets(settings.mode, pos(o)[None, :], settings.fixed_mark_xy))[0]
        if np.any(d != 0.0):
            p = p + np.linalg.solve(_jacobian(result, p), d)
        out.append(p)
    return np.array(out), anchor


def _scale_check(obs: Sequence[Observation], used: list[int], result: Any,
                 settings: SolveSettings, warnings: list[str]) -> dict[str, Any] | None:
    """λ from the mark's physical size against the fitted λ (None without a size).

    With a lens model the fitted λ is that of undistorted pixels, so the mark's side is
    measured there too: its corners undistorted through the fitted lens (in raw pixels a
    barrel lens shrinks the marks towards the corners, which read as a λ error).
    """
    from calib.fit.models.lens import lens_parts

    sides = np.array([obs[i].side_px for i in used], dtype=float)
    parts = lens_parts(result)
    if parts is not None and any(obs[i].corners is not None for i in used):
        sides = np.array([_undistorted_side(parts[0], obs[i].corners) for i in used])
    sides = sides[np.isfinite(sides)]
    if not (settings.mark_size_mm and sides.size):
        return None
    side = float(np.median(sides))
    from_mark = settings.mark_size_mm / side
    fitted = float(result.params["scale"])
    rel = from_mark / fitted - 1.0
    ok = abs(rel) <= settings.scale_check_rel
    if not ok:
        warnings.append(
            f"λ check: the mark's size ({settings.mark_size_mm:g} mm over {side:.1f} px) "
            f"gives {from_mark * 1000:.4f} µm/px but the fit says {fitted * 1000:.4f} µm/px "
            f"({rel * 100:+.2f} %): check mark.size_mm, or the stage's steps/mm"
        )
    return {
        "mark_side_px": side, "scale_from_mark": from_mark, "scale_fit": fitted,
        "relative_difference": rel, "tolerance": settings.scale_check_rel, "ok": ok,
    }


def _undistorted_side(lens: Any, corners: FloatArray | None) -> float:
    """Mean side (px) of a mark's corners undistorted through ``lens`` (NaN without them)."""
    if corners is None:
        return math.nan
    try:
        c = lens.undistort(np.asarray(corners, dtype=float))
    except CalibError:
        return math.nan
    return float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))


def _points_table(obs: Sequence[Observation], used: list[int], tgroup: set[int], result: Any,
                  circle: Any) -> list[dict[str, Any]]:
    """One row per observation: what was measured and how the fit treats it."""
    loo = np.asarray(result.loo_errors, dtype=float)
    pos_in_fit = {i: k for k, i in enumerate(used)}
    circle_in = {}
    if circle is not None:
        for k, i in enumerate(sorted(tgroup)):
            circle_in[i] = bool(np.asarray(circle.inliers)[k])
    points = []
    for i, o in enumerate(obs):
        k = pos_in_fit.get(i)
        row: dict[str, Any] = {
            "index": int(o.index), "kind": o.kind, "images": list(o.images),
            "pixel": o.pixel.tolist(),
            "scatter_px": None if o.scatter_px is None else o.scatter_px.tolist(),
            "stage": o.stage.tolist(),
            "commanded": None if o.commanded is None else o.commanded.tolist(),
            "theta": o.theta, "side_px": _num(o.side_px), "used": k is not None,
        }
        if k is not None:
            row.update(residual_mm=result.residuals[k].tolist(),
                       residual_norm_mm=float(result.residual_norms[k]),
                       loo_error_mm=_num(float(loo[k])), inlier=bool(result.inliers[k]))
        else:
            row.update(residual_mm=None, residual_norm_mm=None, loo_error_mm=None,
                       inlier=circle_in.get(i, False))
        points.append(row)
    return points


def _failed_tolerances(result: Any, settings: SolveSettings) -> list[str]:
    """The ``[tolerances]`` the fit violates (the session then exits non-zero)."""
    failed = []
    if settings.max_rms_mm is not None and result.rms > settings.max_rms_mm:
        failed.append(f"fit RMS {result.rms * 1000:.2f} µm exceeds tolerances.max_rms_mm = "
                      f"{settings.max_rms_mm * 1000:g} µm")
    frac = result.n_rejected / max(result.n_points, 1)
    if settings.max_rejected_fraction is not None and frac > settings.max_rejected_fraction:
        failed.append(f"{result.n_rejected} of {result.n_points} points rejected as outliers "
                      f"({frac:.0%} > tolerances.max_rejected_fraction = "
                      f"{settings.max_rejected_fraction:.0%})")
    return failed


def _calibration_data(
    result: Any, settings: SolveSettings, meta: dict[str, Any], *, model: str, frame: str,
    comparison: Any, rc: dict[str, Any] | None, scale_check: dict[str, Any] | None,
    points: list[dict[str, Any]], skipped: Sequence[dict[str, str]],
    image_size: tuple[int, int] | None, warnings: list[str], failed: list[str],
) -> dict[str, Any]:
    """The calibration.json content (``truth`` still None)."""
    from calib.fit.models.lens import lens_parts

    loo = np.asarray(result.loo_errors, dtype=float)
    in_loo = loo[np.isfinite(loo)]
    fd = result.to_dict()
    parts = lens_parts(result)
    lens_block = None
    if parts is None:
        transforms = {f"{frame}_T_pixel": result.transform.to_dict()}
    else:
        lens, plane = parts
        transforms = {f"{frame}_T_undistorted":
                      Transform2D(plane, target=frame, source="undistorted").to_dict()}
        fd["matrix"] = np.asarray(plane, dtype=float).tolist()  # of undistorted pixels
        coeffs = result._model.coeffs
        lens_block = {
            **lens.to_dict(), "fitted": list(coeffs),
            "sigma": {k: _num(result.sigma.get(k, math.nan)) for k in coeffs},
            "base": result._model.base,
            "displacement_px": None if image_size is None else lens.displacement_px(image_size),
        }
        shape = getattr(result, "shape", None) or {}
        if shape.get("principal_point_fitted"):  # the corners determined it (fit.shape)
            lens_block["fitted"] += ["cx", "cy"]
            pps = shape.get("principal_point_sigma") or (math.nan, math.nan)
            lens_block["sigma"].update(cx=_num(float(pps[0])), cy=_num(float(pps[1])))
    return {
        "schema": SCHEMA_NAME, "schema_version": SCHEMA_VERSION, "created": now_iso(),
        "calib_version": calib.__version__,
        "cell": meta.get("cell", {"name": "", "config_sha256": None, "config_file": None}),
        "camera": {**meta.get("camera", {"id": "", "intrinsics": None}),
                   "image_size": list(image_size) if image_size else None},
        "mark": meta.get("mark", {"family": "", "id": None, "size_mm": settings.mark_size_mm}),
        "mount": {"mode": settings.mode, "fixed_mark_xy": list(settings.fixed_mark_xy)},
        **({"motion": meta["motion"]} if meta.get("motion") else {}),
        "model": model, "mirrored": bool(result.mirrored),
        "transforms": transforms,
        "lens": lens_block,
        "params": fd["params"], "sigma": fd["sigma"], "param_names": list(result.param_names),
        "cov": np.asarray(result.cov).tolist(),
        "fit": fd,
        "residuals": {
            "rms_mm": float(result.rms), "max_mm": float(result.max),
            "loo_rms_mm": float(np.sqrt(np.mean(in_loo**2))) if in_loo.size else None,
            "loo_max_mm": float(in_loo.max()) if in_loo.size else None,
            "n_points": int(result.n_points), "n_inliers": int(np.sum(result.inliers)),
            "n_rejected": int(result.n_rejected),
        },
        "points": points,
        "model_comparison": None if comparison is None else {
            "rows": comparison.rows, "recommended": comparison.recommended,
            "reason": comparison.reason, "requested": settings.model,
        },
        "rotation_centre": rc,
        "scale_check": scale_check,
        "sigma_map": sigma_map(result, image_size),
        "skipped": list(skipped),
        "truth": None,
        "warnings": warnings,
        "accepted": not failed,
        "failed_checks": list(failed),
        "source": meta.get("source", {"kind": "recalibrate", "folder": None}),
        "rehearsal": bool(meta.get("rehearsal", False)),
    }


def compare_to_truth(result: Any, truth: Transform2D,
                     image_size: tuple[int, int] | None, *, lens: Any = None) -> dict[str, Any]:
    """How far a fit is from the ground truth.

    ``truth`` maps ideal pixels; with the simulated cell's ``lens`` (calib.lens.Lens)
    the true position of a raw pixel p is ``truth(lens.undistort(p))``. A perspective
    camera's truth is projective (a tilt's keystone): a projective fit's parameters are
    compared with the homography's own (the same definition: pixel (0, 0), the matrix's
    linear part); any other fit's with the truth's tangent map at the image centre
    (``truth_at``: ``"image centre"``), the similarity the camera is there. The corner and
    map errors compare the whole homography.

    Returns
    -------
    dict
        ``params`` (true values), ``param_error`` (fit - truth), ``param_error_sigma``
        (in units of the fit's own 1σ), and at the field corners (when the image
        size is known) ``corners_px``, ``corner_error_um`` and ``corner_sigma_um``
        (the fit's predicted 1σ there), ``corner_data_sigma_um`` (its covariance part)
        and ``corner_extrapolated`` (beyond the marks' reach), and ``map_error_um``
        (``rms``, ``max`` over a 17×13 grid of the whole image).
    """
    from calib.fit import get_model

    tp = truth.params()
    projective_fit = get_model(result.model).plane_projective
    tangent = truth.is_projective and image_size is not None and not projective_fit
    if tangent:
        assert image_size is not None
        tp = _tangent_map(truth, ((image_size[0] - 1) / 2.0, (image_size[1] - 1) / 2.0)).params()
    out: dict[str, Any] = {"params": {k: v for k, v in tp.items() if k != "mirrored"},
                           "mirrored": bool(tp["mirrored"]), "param_error": {},
                           "param_error_sigma": {}}
    if tangent:
        out["truth_at"] = "image centre"
    keys = ["x", "y", "theta_deg", "scale"]
    if result.model in ("anisotropic", "affine") or projective_fit:
        keys += ["scale_x", "scale_y"]
    for k in keys:
        err = float(result.params[k]) - float(tp[k])
        if k == "theta_deg":
            err = (err + 180.0) % 360.0 - 180.0
        s = float(result.sigma.get(k, math.nan))
        out["param_error"][k] = err
        out["param_error_sigma"][k] = err / s if s > 0 else None
    if image_size is not None:
        w, h = image_size
        c = np.array([[0.0, 0.0], [w - 1.0, 0.0], [w - 1.0, h - 1.0], [0.0, h - 1.0]])
        def true_map(p: FloatArray) -> FloatArray:
            return truth.apply(p if lens is None else lens.undistort(p))

        err = np.linalg.norm(result.predict(c) - true_map(c), axis=1)
        gu, gv = np.meshgrid(np.linspace(0.0, w - 1.0, 17), np.linspace(0.0, h - 1.0, 13))
        g = np.column_stack([gu.ravel(), gv.ravel()])
        e = np.linalg.norm(result.predict(g) - true_map(g), axis=1)
        out["map_error_um"] = {"rms": float(np.sqrt(np.mean(e * e))) * 1000,
                               "max": float(e.max()) * 1000}
        data, model, ext = result.predict_sigma_parts(c)
        out["corners_px"] = c.tolist()
        out["corner_error_um"] = (err * 1000).tolist()
        out["corner_sigma_um"] = (np.sqrt(data**2 + np.where(ext, model**2, 0.0)) * 1000
                                  ).tolist()
        out["corner_data_sigma_um"] = (data * 1000).tolist()
        out["corner_extrapolated"] = [bool(x) for x in ext]
    return out



def _tangent_map(h: Transform2D, c: tuple[float, float]) -> Transform2D:
    """The affine map that agrees with the projective ``h`` to first order at pixel ``c``."""
    m = h.matrix
    w = m @ np.array([c[0], c[1], 1.0])
    x = w[:2] / w[2]
    jac = (m[:2, :2] - np.outer(x, m[2, :2])) / w[2]
    a = np.eye(3)
    a[:2, :2], a[:2, 2] = jac, x - jac @ np.asarray(c, float)
    return Transform2D(a, target=h.target, source=h.source)
