"""The calibration session: plan → move → capture k frames → detect → record → fit.

:func:`run_session` drives a cell from its configuration. For each planned point
it moves the stage (waiting for completion and the settle time), captures k
frames, and hands them to a worker thread that writes them, detects the mark,
commits the point's record and updates the running fit — while the main thread
already moves the stage to the next point. Before capturing point i+1 the main
thread waits for point i to be committed, so at most one point is ever in
flight: killing the process loses at most the point in progress, and
``--resume`` continues from the next one.

At the end :func:`solve` fits the model (configured, or the recommendation of
:func:`calib.fit.compare_models`), rejects outliers (MSAC), computes the
leave-one-out errors, the rotation centre from the θ points, the λ check from
the mark's physical size, and the result is written to ``calibration.json``
(see :mod:`calib.calibration`). :func:`recalibrate` does the same offline from a
recorded folder, re-detecting every image (in parallel threads).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

import calib
from calib import mount as _mount
from calib.calibration import SCHEMA_NAME, SCHEMA_VERSION, Calibration, write_calibration
from calib.camera import Camera, FolderCamera, OpenCVCamera, SimCamera
from calib.config import Config, load_config, parse_config
from calib.errors import (
    CalibError,
    ConfigError,
    DetectionError,
    InsufficientDataError,
    InvalidInputError,
    RecordingError,
)
from calib.plan import PlannedPoint, plan_points
from calib.recording import FrameObs, PointRecord, Recording, now_iso, read_poses
from calib.transform import Transform2D

__all__ = [
    "DetectSettings",
    "SolveSettings",
    "Observation",
    "Solution",
    "Cell",
    "SessionResult",
    "RecalibrationResult",
    "detect_settings",
    "solve_settings",
    "detect_frames",
    "observations_from_records",
    "observations_from_folder",
    "solve",
    "truth_transform",
    "compare_to_truth",
    "open_cell",
    "run_session",
    "recalibrate",
    "new_session_folder",
]

FloatArray = NDArray[np.float64]


# =============================================================================== settings
@dataclass(frozen=True)
class DetectSettings:
    """How marks are detected (from ``[mark]`` and ``camera.intrinsics``)."""

    family: str = "tag36h11"
    tag_id: int | None = None
    backend: str = "opencv"
    intrinsics: str | None = None

    def undistorter(self) -> Any:
        if not self.intrinsics:
            return None
        from calib.detect import Undistorter

        return Undistorter.from_file(self.intrinsics)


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


def detect_settings(cfg: Config) -> DetectSettings:
    """Detection settings of a configuration."""
    intr = str(cfg.resolve(cfg.camera.intrinsics)) if cfg.camera.intrinsics else None
    return DetectSettings(cfg.mark.family, cfg.mark.id, cfg.mark.backend, intr)


def solve_settings(cfg: Config) -> SolveSettings:
    """Fit settings of a configuration."""
    return SolveSettings(
        model=cfg.fit.model, mirror=cfg.fit.mirror, ransac_mm=cfg.fit.ransac_mm,
        scale=cfg.fit.scale, mode=cfg.mount.mode,
        fixed_mark_xy=tuple(cfg.mount.fixed_mark_xy),  # type: ignore[arg-type]
        mark_size_mm=cfg.mark.size_mm, scale_check_rel=cfg.tolerances.scale_check_rel,
        max_rms_mm=cfg.tolerances.max_rms_mm,
        max_rejected_fraction=cfg.tolerances.max_rejected_fraction,
    )


# =============================================================================== detection
def _side_px(corners: FloatArray) -> float:
    c = np.asarray(corners, dtype=float)
    return float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))


def detect_frames(
    images: Sequence[NDArray], names: Sequence[str], settings: DetectSettings,
    undistorter: Any = None,
) -> tuple[list[FrameObs], Any]:
    """Detect the mark in the frames of one point and average them.

    Parameters
    ----------
    images : sequence of ndarray
        The frames.
    names : sequence of str
        Their file names (recorded; used in messages).
    settings : DetectSettings
    undistorter : calib.detect.Undistorter, optional

    Returns
    -------
    frames : list of FrameObs
        One per image; ``ok`` false with the reason when no single mark was found.
    average : calib.detect.AveragedDetection or None
        The average over the frames where the mark was found (None if none).
    """
    from calib.detect import average_detections, detect_one

    frames: list[FrameObs] = []
    dets = []
    for img, name in zip(images, names, strict=True):
        try:
            d = detect_one(img, family=settings.family, backend=settings.backend,
                           tag_id=settings.tag_id, undistorter=undistorter)
        except DetectionError as exc:
            frames.append(FrameObs(name, False, f"{type(exc).__name__}: {exc}"))
            continue
        dets.append(d)
        frames.append(FrameObs(
            name, True, None, [float(v) for v in d.center], np.asarray(d.corners).tolist(),
            _side_px(d.corners), _num(d.decision_margin), _num(d.sharpness),
        ))
    return frames, (average_detections(dets) if dets else None)


def _num(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


# =============================================================================== observations
@dataclass
class Observation:
    """One point ready for the fit.

    Attributes
    ----------
    index : int
    images : list of str
    pixel : ndarray, shape (2,)
        Mean detected centre, px.
    scatter_px : ndarray, shape (2,) or None
        Per-axis frame-to-frame scatter, px.
    stage : ndarray, shape (2,)
        Stage position at capture (read back), mm.
    commanded : ndarray, shape (2,) or None
    theta : float or None
        Stage θ at capture, degrees.
    side_px : float
        Mean side length of the detected mark, px.
    kind : str
        ``grid`` or ``theta`` (assigned by :func:`solve` when not known).
    """

    index: int
    images: list[str]
    pixel: FloatArray
    scatter_px: FloatArray | None
    stage: FloatArray
    commanded: FloatArray | None
    theta: float | None
    side_px: float
    kind: str = ""


def observations_from_records(
    records: Sequence[PointRecord],
) -> tuple[list[Observation], list[dict[str, str]]]:
    """Observations (and skipped frames) from a session's point records."""
    obs: list[Observation] = []
    skipped: list[dict[str, str]] = []
    for r in sorted(records, key=lambda r: r.index):
        skipped += [{"image": f.image, "reason": f.error or "no mark"} for f in r.frames
                    if not f.ok]
        if not r.ok:
            continue
        sides = [f.side_px for f in r.frames if f.ok and f.side_px is not None]
        cmd = r.commanded
        obs.append(Observation(
            r.index, r.images, np.asarray(r.center, dtype=float),
            None if r.scatter_px is None or None in r.scatter_px
            else np.asarray(r.scatter_px, dtype=float),
            np.array([r.readback["x"], r.readback["y"]], dtype=float),
            np.array([cmd["x"], cmd["y"]], dtype=float),
            None if r.readback.get("theta") is None else float(r.readback["theta"]),
            float(np.mean(sides)) if sides else math.nan, r.kind,
        ))
    return obs, skipped


def observations_from_folder(
    folder: str | Path, settings: DetectSettings, *, workers: int | None = None,
) -> tuple[list[Observation], list[dict[str, str]], tuple[int, int] | None]:
    """Re-detect every image of a recorded folder.

    Parameters
    ----------
    folder : str or Path
        A folder with ``poses.csv`` (columns ``image,x,y`` at least; see
        :mod:`calib.recording`) and the images it names.
    settings : DetectSettings
    workers : int, optional
        Detection threads (default: the number of CPUs, at most 8). OpenCV
        releases the GIL, so threads run in parallel.

    Returns
    -------
    observations : list of Observation
        One per point (rows sharing a ``point`` value are frames of one point;
        without that column every row is a point).
    skipped : list of dict
        ``{"image", "reason"}`` for every frame without a usable mark.
    image_size : (int, int) or None
        (width, height) of the first readable image.

    Raises
    ------
    RecordingError
        Missing or malformed ``poses.csv`` (names file, line and column).
    """
    from calib.detect import load_image

    f = Path(folder)
    if not f.is_dir():
        raise RecordingError(f"{f}: not a folder")
    rows = read_poses(f / "poses.csv")
    und = settings.undistorter()
    groups: dict[Any, list[Any]] = {}
    for i, row in enumerate(rows):
        groups.setdefault(("p", row.point) if row.point is not None else ("r", i), []).append(row)
    size: list[tuple[int, int]] = []
    size_lock = threading.Lock()

    def work(key: Any) -> tuple[list[FrameObs], Any]:
        imgs, names, errs = [], [], []
        for row in groups[key]:
            try:
                img = load_image(f / row.image)
            except DetectionError as exc:
                errs.append(FrameObs(row.image, False, f"{type(exc).__name__}: {exc}"))
                continue
            with size_lock:
                if not size:
                    size.append((int(img.shape[1]), int(img.shape[0])))
            imgs.append(img)
            names.append(row.image)
        frames, avg = detect_frames(imgs, names, settings, und)
        return errs + frames, avg

    n = workers or min(8, os.cpu_count() or 1)
    keys = list(groups)
    with ThreadPoolExecutor(max_workers=n) as pool:
        results = list(pool.map(work, keys))
    obs: list[Observation] = []
    skipped: list[dict[str, str]] = []
    for k, key in enumerate(keys):
        frames, avg = results[k]
        skipped += [{"image": fr.image, "reason": fr.error or "no mark"} for fr in frames
                    if not fr.ok]
        if avg is None:
            continue
        rs = groups[key]
        thetas = [r.theta for r in rs if r.theta is not None]
        sides = [fr.side_px for fr in frames if fr.ok and fr.side_px is not None]
        sc = avg.scatter_xy_px
        obs.append(Observation(
            rs[0].point if rs[0].point is not None else k, [r.image for r in rs],
            np.asarray(avg.center, dtype=float),
            None if not np.all(np.isfinite(sc)) else np.asarray(sc, dtype=float),
            np.array([np.mean([r.x for r in rs]), np.mean([r.y for r in rs])]), None,
            float(np.mean(thetas)) if thetas else None,
            float(np.mean(sides)) if sides else math.nan,
        ))
    return obs, skipped, (size[0] if size else None)


# =============================================================================== solve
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
    """

    data: dict[str, Any]
    result: Any
    comparison: Any
    circle: Any
    warnings: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)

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
        if o.theta is None:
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


def _grid_sigma(result: Any, size: tuple[int, int] | None, n: int = 9) -> dict[str, Any] | None:
    if size is None:
        return None
    u = np.linspace(0.0, size[0] - 1.0, n)
    v = np.linspace(0.0, size[1] - 1.0, n)
    uu, vv = np.meshgrid(u, v)
    s = result.predict_sigma(np.column_stack([uu.ravel(), vv.ravel()])).reshape(n, n)
    return {"u": u.tolist(), "v": v.tolist(), "sigma_mm": s.tolist()}


def _jacobian(t: Transform2D, p: FloatArray, h: float = 0.5) -> FloatArray:
    """d t(p) / d p, 2×2, by central differences (exact for affine maps)."""
    e = np.eye(2) * h
    return np.column_stack([(t.apply(p + e[k]) - t.apply(p - e[k])) / (2 * h) for k in range(2)])


def solve(
    obs: Sequence[Observation],
    settings: SolveSettings,
    *,
    skipped: Sequence[dict[str, str]] = (),
    image_size: tuple[int, int] | None = None,
    meta: dict[str, Any] | None = None,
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

    Raises
    ------
    InsufficientDataError
        Too few usable points for the model.
    """
    from calib.fit import MIN_PAIRS, compare_models, fit

    meta = dict(meta or {})
    warnings: list[str] = []
    obs = list(obs)
    tgroup = set(_theta_group(obs))
    for i, o in enumerate(obs):
        if not o.kind:
            o.kind = "theta" if i in tgroup else "grid"
    used = [i for i, o in enumerate(obs) if not _is_rotated(o)]
    model_req = settings.model
    need = MIN_PAIRS.get(model_req if model_req != "auto" else "similarity", 2) + 1
    if len(used) < need:
        raise InsufficientDataError(
            f"only {len(used)} usable point(s) with the mark found (θ = 0); model "
            f"{model_req!r} needs at least {need}"
        )
    pix = np.array([obs[i].pixel for i in used])
    stage = np.array([obs[i].stage for i in used])
    tgt = _mount.fit_targets(settings.mode, stage, settings.fixed_mark_xy)
    frame = _mount.target_frame(settings.mode)
    kw: dict[str, Any] = {"mirror": settings.mirror, "ransac": settings.ransac_mm,
                          "source": "pixel", "target": frame, "unit": "mm"}
    comparison = None
    try:
        comparison = compare_models(pix, tgt, scale=settings.scale, same_units=False, **kw)
    except CalibError as exc:
        warnings.append(f"model comparison failed: {exc}")
    if model_req == "auto":
        if comparison is None:
            model = "similarity"
            result = fit(pix, tgt, model, **kw)
        else:
            model = comparison.recommended
            result = comparison.results[model]
    else:
        model = model_req
        result = fit(pix, tgt, model, scale=settings.scale, **kw)
    warnings += list(result.warnings)
    loo = np.asarray(result.loo_errors, dtype=float)
    t = result.transform

    # ---------------------------------------------------------------- rotation centre
    circle = None
    rc = None
    if len(tgroup) >= 3:
        from calib.circle import fit_circle

        members = sorted(tgroup)
        cpix = np.array([obs[i].pixel for i in members])
        thr = None
        if settings.ransac_mm is not None:
            thr = settings.ransac_mm / max(result.params["scale"], 1e-12)
        try:
            circle = fit_circle(cpix, outlier_threshold=thr)
        except CalibError as exc:
            warnings.append(f"rotation centre not determined: {exc}")
        if circle is not None:
            warnings += [f"rotation centre: {w}" for w in circle.warnings]
            c = np.asarray(circle.center, dtype=float)
            j = _jacobian(t, c)
            cov = j @ np.diag(np.asarray(circle.sigma_center, dtype=float) ** 2) @ j.T
            cov = cov + result.predict_cov(c)[0]
            o0 = obs[members[0]]
            at = o0.commanded if o0.commanded is not None else o0.stage
            rc = {
                "pixel": c.tolist(), "pixel_sigma": np.asarray(circle.sigma_center).tolist(),
                "stage": t.apply(c).tolist(), "stage_sigma": np.sqrt(np.diag(cov)).tolist(),
                "measured_at": np.asarray(at, dtype=float).tolist(),
                "radius_px": float(circle.radius), "arc_deg": float(circle.arc_deg),
                "rms_px": _num(float(circle.rms)), "n_points": len(members),
            }
    elif any(_is_rotated(o) for o in obs):
        warnings.append("θ points present, but fewer than 3 distinct angles at one position: "
                        "no rotation centre")

    # ---------------------------------------------------------------- λ check
    scale_check = None
    sides = np.array([obs[i].side_px for i in used], dtype=float)
    sides = sides[np.isfinite(sides)]
    if settings.mark_size_mm and sides.size:
        side = float(np.median(sides))
        from_mark = settings.mark_size_mm / side
        fitted = float(result.params["scale"])
        rel = from_mark / fitted - 1.0
        ok = abs(rel) <= settings.scale_check_rel
        scale_check = {
            "mark_side_px": side, "scale_from_mark": from_mark, "scale_fit": fitted,
            "relative_difference": rel, "tolerance": settings.scale_check_rel, "ok": ok,
        }
        if not ok:
            warnings.append(
                f"λ check: the mark's size ({settings.mark_size_mm:g} mm over {side:.1f} px) "
                f"gives {from_mark * 1000:.4f} µm/px but the fit says {fitted * 1000:.4f} µm/px "
                f"({rel * 100:+.2f} %): check mark.size_mm, or the stage's steps/mm"
            )

    # ---------------------------------------------------------------- points table
    points = []
    pos_in_fit = {i: k for k, i in enumerate(used)}
    circle_in = {}
    if circle is not None:
        for k, i in enumerate(sorted(tgroup)):
            circle_in[i] = bool(np.asarray(circle.inliers)[k])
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

    # ---------------------------------------------------------------- tolerances
    failed = []
    if settings.max_rms_mm is not None and result.rms > settings.max_rms_mm:
        failed.append(f"fit RMS {result.rms * 1000:.2f} µm exceeds tolerances.max_rms_mm = "
                      f"{settings.max_rms_mm * 1000:g} µm")
    frac = result.n_rejected / max(result.n_points, 1)
    if settings.max_rejected_fraction is not None and frac > settings.max_rejected_fraction:
        failed.append(f"{result.n_rejected} of {result.n_points} points rejected as outliers "
                      f"({frac:.0%} > tolerances.max_rejected_fraction = "
                      f"{settings.max_rejected_fraction:.0%})")
    warnings += failed
    in_loo = loo[np.isfinite(loo)]
    fd = result.to_dict()
    data: dict[str, Any] = {
        "schema": SCHEMA_NAME, "schema_version": SCHEMA_VERSION, "created": now_iso(),
        "calib_version": calib.__version__,
        "cell": meta.get("cell", {"name": "", "config_sha256": None, "config_file": None}),
        "camera": {**meta.get("camera", {"id": "", "intrinsics": None}),
                   "image_size": list(image_size) if image_size else None},
        "mark": meta.get("mark", {"family": "", "id": None, "size_mm": settings.mark_size_mm}),
        "mount": {"mode": settings.mode, "fixed_mark_xy": list(settings.fixed_mark_xy)},
        "model": model, "mirrored": bool(result.mirrored),
        "transforms": {f"{frame}_T_pixel": t.to_dict()},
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
            "reason": comparison.reason, "requested": model_req,
        },
        "rotation_centre": rc,
        "scale_check": scale_check,
        "sigma_map": _grid_sigma(result, image_size),
        "skipped": list(skipped),
        "truth": None,
        "warnings": warnings,
        "accepted": not failed,
        "failed_checks": list(failed),
        "source": meta.get("source", {"kind": "recalibrate", "folder": None}),
    }
    truth = meta.get("truth_transform")
    if truth is not None:
        data["truth"] = compare_to_truth(result, truth, image_size)
    return Solution(data, result, comparison, circle, warnings, failed)


def truth_transform(cfg: Config) -> Transform2D:
    """The simulated cell's ground truth ``stage_T_pixel`` (or ``head_T_pixel``)."""
    if cfg.sim is None:
        raise ConfigError(f"{cfg.path}: no [sim] table: not a simulated cell")
    tr = cfg.sim.truth
    return Transform2D.from_xytheta(
        tr.x, tr.y, tr.theta_deg, target=_mount.target_frame(cfg.mount.mode), source="pixel",
        scale=(tr.scale, tr.scale_y if tr.scale_y is not None else tr.scale),
        mirrored=tr.mirrored,
    )


def compare_to_truth(result: Any, truth: Transform2D,
                     image_size: tuple[int, int] | None) -> dict[str, Any]:
    """How far a fit is from the ground truth.

    Returns
    -------
    dict
        ``params`` (true values), ``param_error`` (fit - truth), ``param_error_sigma``
        (in units of the fit's own 1σ), and at the field corners (when the image
        size is known) ``corners_px``, ``corner_error_um`` and ``corner_sigma_um``
        (the fit's predicted 1σ there).
    """
    tp = truth.params()
    out: dict[str, Any] = {"params": {k: v for k, v in tp.items() if k != "mirrored"},
                           "mirrored": bool(tp["mirrored"]), "param_error": {},
                           "param_error_sigma": {}}
    keys = ["x", "y", "theta_deg", "scale"]
    if result.model in ("anisotropic", "affine", "projective"):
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
        err = np.linalg.norm(result.transform.apply(c) - truth.apply(c), axis=1)
        out["corners_px"] = c.tolist()
        out["corner_error_um"] = (err * 1000).tolist()
        out["corner_sigma_um"] = (result.predict_sigma(c) * 1000).tolist()
    return out


# =============================================================================== the cell
@dataclass
class Cell:
    """An open cell: stage and camera, and the simulator when simulated.

    Attributes
    ----------
    stage : drivers.base.Stage
    camera : Camera
    controller : drivers.sim.SimController or None
    settle_wall_s : float
        Settle time per move, wall seconds.
    time_scale : float
        Wall seconds per simulated second (1 for a real cell).
    """

    stage: Any
    camera: Camera
    controller: Any = None
    settle_wall_s: float = 0.0
    time_scale: float = 1.0
    moves: int = 0
    _closers: list[Callable[[], None]] = field(default_factory=list)

    def true_position(self) -> tuple[float, float, float | None] | None:
        """Simulated cells: where the stage really is."""
        return None if self.controller is None else tuple(self.controller.true_position)

    def accounted_s(self) -> dict[str, float]:
        """Motion, settle and exposure time accounted so far (wall seconds)."""
        motion = (float(self.controller.motion_time_s) * self.time_scale
                  if self.controller is not None else math.nan)
        return {"motion_s": motion, "settle_s": self.moves * self.settle_wall_s,
                "exposure_s": float(self.camera.exposure_accounted_s)}

    def close(self) -> None:
        for fn in reversed(self._closers):
            with contextlib.suppress(Exception):
                fn()
        self._closers.clear()


def _limits(cfg: Config) -> Any:
    from drivers.base import Limits

    lim = cfg.stage.limits
    return Limits(x=lim.x, y=lim.y, theta=lim.theta, max_feed=lim.max_feed_mm_min)


@contextlib.contextmanager
def open_cell(cfg: Config) -> Iterator[Cell]:
    """Open the stage and camera of a configuration (the simulator too, when simulated).

    Raises
    ------
    ConfigError
        Simulator options the controller rejects.
    drivers.errors.StageError
        The stage cannot be opened.
    """
    from drivers import open_stage

    time_scale = 1.0
    controller = None
    closers: list[Callable[[], None]] = []
    url = cfg.stage.port
    try:
        if cfg.is_simulated:
            assert cfg.sim is not None
            controller, url, time_scale, sim_closer = _start_simulator(cfg)
            closers.append(sim_closer)
        settle = cfg.stage.settle_s * time_scale
        opts: dict[str, Any] = {"limits": _limits(cfg), "baudrate": cfg.stage.baud,
                                "settle_s": settle, "feed": cfg.stage.feed_mm_min,
                                "command_timeout_s": cfg.stage.timeout_s}
        if cfg.is_simulated:
            opts["time_scale"] = time_scale
        stage = open_stage(cfg.stage.driver, url, **opts)  # opened
        closers.append(stage.close)
        camera = _make_camera(cfg, controller, time_scale)
        camera.open()
        closers.append(camera.close)
        cell = Cell(stage, camera, controller, settle, time_scale, 0, closers)
    except BaseException:
        for fn in reversed(closers):
            with contextlib.suppress(Exception):
                fn()
        raise
    try:
        yield cell
    finally:
        cell.close()


def _start_simulator(cfg: Config) -> tuple[Any, str, float, Callable[[], None]]:
    import drivers.sim as dsim
    from drivers.errors import StageConfigError

    assert cfg.sim is not None
    lim = cfg.stage.limits
    sim = cfg.sim
    opts: dict[str, Any] = {
        "axes": "XYZA" if lim.theta is not None else "XYZ",
        "travel": {"X": lim.x, "Y": lim.y, **({"A": lim.theta} if lim.theta else {})},
        "homing": cfg.stage.home, "time_scale": sim.time_scale,
        "max_rate_mm_min": {"X": lim.max_feed_mm_min, "Y": lim.max_feed_mm_min},
    }
    opts.update(sim.controller)
    try:
        faults = dsim.Faults(**sim.faults)
    except TypeError as exc:
        raise ConfigError(f"{cfg.path}: `sim.faults`: {exc}") from None
    except StageConfigError as exc:
        raise ConfigError(f"{cfg.path}: `sim.{exc}`") from None
    try:
        controller = dsim.SimController(faults=faults, **opts)
    except TypeError as exc:
        raise ConfigError(f"{cfg.path}: `sim.controller`: {exc}") from None
    except StageConfigError as exc:
        raise ConfigError(f"{cfg.path}: `sim.controller`: {exc}") from None
    name = f"{cfg.stage.port[len('sim://'):].split('?')[0] or 'cell'}-{uuid.uuid4().hex[:8]}"
    if sim.transport == "pty":
        server = dsim.PtyServer(controller)
        server.start()
        return controller, server.path, sim.time_scale, server.stop
    dsim.register(name, controller)
    return controller, f"sim://{name}", sim.time_scale, lambda: dsim.unregister(name)


def _make_camera(cfg: Config, controller: Any, time_scale: float) -> Camera:
    c = cfg.camera
    if c.source == "opencv":
        return OpenCVCamera(c.device, width=c.width, height=c.height, exposure=c.exposure,
                            flush_frames=c.flush_frames, camera_id=cfg.camera_id())
    if c.source == "folder":
        return FolderCamera(cfg.resolve(c.folder), camera_id=cfg.camera_id())
    assert cfg.sim is not None and controller is not None
    s = cfg.sim
    if cfg.mark.id is None:
        raise ConfigError(f"{cfg.path}: `mark.id`: the simulated camera needs the id of the "
                          "mark it renders")
    return SimCamera(
        lambda: controller.true_position, truth=truth_transform(cfg), mode=cfg.mount.mode,
        family=cfg.mark.family, tag_id=cfg.mark.id, size_mm=cfg.mark.size_mm,
        size_wh=(s.width, s.height), mark_offset=s.mark_offset_mm,
        fixed_mark_xy=cfg.mount.fixed_mark_xy, mark_theta_deg=s.mark_theta_deg,
        exposure_s=s.exposure_ms / 1000.0 * time_scale, seed=s.seed,
        camera_id=cfg.camera_id(),
        render_options={"blur_sigma": s.blur_sigma, "noise_sigma": s.noise_sigma,
                        "supersample": s.supersample, "vignetting": s.vignetting,
                        "radial_k1": s.radial_k1},
    )


# =============================================================================== session
@dataclass
class PointEvent:
    """What the progress display (and test hooks) see after each committed point.

    Because of the pipelining, the event for point i arrives when the stage has
    already moved to point i+1 (and before that point is captured): a change made
    by a hook (e.g. a simulated fault) takes effect from the move to point i+2.
    """

    record: PointRecord
    done: int
    total: int
    running_rms_mm: float | None
    outlier_mm: float | None
    cell: Cell
    recording: Recording


@dataclass
class SessionResult:
    """The outcome of :func:`run_session`.

    Attributes
    ----------
    folder : Path
    solution : Solution
    calibration_path : Path
    backup : Path or None
        Where a previous calibration.json was kept (resumed finished sessions).
    timing : dict
        ``wall_s`` (the acquisition loop), ``motion_s``, ``settle_s``, ``exposure_s``,
        ``render_s`` (simulator rendering), ``accounted_s`` and ``ratio`` = wall /
        accounted, ``points``.
    """

    folder: Path
    solution: Solution
    calibration_path: Path
    backup: Path | None
    timing: dict[str, float]


def new_session_folder(cfg: Config, parent: str | Path | None = None) -> Path:
    """A fresh folder ``<output.folder>/<cell>-<YYYYmmdd-HHMMSS>`` (suffixed if taken)."""
    base = Path(parent if parent is not None else cfg.output.folder)
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    p = base / f"{cfg.cell.name}-{stamp}"
    n = 2
    while p.exists():
        p = base / f"{cfg.cell.name}-{stamp}-{n}"
        n += 1
    return p


def _session_meta(cfg: Config) -> dict[str, Any]:
    return {
        "cell": {"name": cfg.cell.name, "config_sha256": cfg.sha256,
                 "config_file": str(cfg.path) if cfg.path else None},
        "camera": {"id": cfg.camera_id(), "source": cfg.camera.source,
                   "intrinsics": str(cfg.resolve(cfg.camera.intrinsics))
                   if cfg.camera.intrinsics else None},
        "mark": {"family": cfg.mark.family, "id": cfg.mark.id, "size_mm": cfg.mark.size_mm},
        "mount": {"mode": cfg.mount.mode, "fixed_mark_xy": list(cfg.mount.fixed_mark_xy)},
    }


def _load_resumed_config(folder: Path, meta: dict[str, Any], given: Config | None) -> Config:
    text_path = folder / "config.toml"
    try:
        text = text_path.read_text(encoding="utf-8")
    except OSError as exc:
        raise RecordingError(
            f"{text_path}: cannot read the recorded configuration: {exc}"
        ) from None
    original = meta.get("cell", {}).get("config_file")
    where = Path(original) if original and Path(original).is_file() else text_path
    cfg = parse_config(text, path=where)
    recorded = meta.get("cell", {}).get("config_sha256")
    if recorded and recorded != cfg.sha256:
        raise RecordingError(
            f"{text_path}: edited since the session started (sha256 {cfg.sha256[:12]}…, "
            f"session.json records {recorded[:12]}…); the recorded points were taken with "
            "the original configuration: restore it, or start a new session"
        )
    if given is not None and given.sha256 != cfg.sha256:
        raise ConfigError(
            f"{given.path}: differs from the configuration {folder} was recorded with "
            f"(sha256 {cfg.sha256[:12]}… vs {given.sha256[:12]}…); --resume always uses the "
            "recorded configuration: drop --config"
        )
    return cfg


def run_session(
    cfg: Config | str | Path | None = None,
    *,
    out: str | Path | None = None,
    resume: str | Path | None = None,
    console: Any = None,
    quiet: bool = False,
    on_point: Callable[[PointEvent], None] | None = None,
    pipeline: bool = True,
) -> SessionResult:
    """Run (or resume) a calibration session.

    Parameters
    ----------
    cfg : Config, path or None
        The configuration (default: the packaged ``sim.toml``). With ``resume``
        the recorded configuration is used (a different ``cfg`` is an error).
    out : path, optional
        The session folder (must not exist or be empty); default a new
        ``<output.folder>/<cell>-<timestamp>``.
    resume : path, optional
        An interrupted session folder to continue from its next point.
    console : rich.console.Console, optional
    quiet : bool
        No progress display.
    on_point : callable, optional
        Called with a :class:`PointEvent` after each point is committed (tests use
        it to inject faults or interrupt the session).
    pipeline : bool
        Detect and record point i while the stage moves to i+1 (default). False
        does everything in turn (the benchmark's baseline).

    Returns
    -------
    SessionResult

    Raises
    ------
    ConfigError, RecordingError, drivers.errors.StageError
        The session folder keeps every committed point and is marked
        ``interrupted``; resume it with ``resume=``.
    """
    from calib.config import default_config_path

    if isinstance(cfg, str | Path):
        cfg = load_config(cfg)
    if resume is not None:
        folder = Path(resume)
        recording = Recording.open(folder)
        cfg = _load_resumed_config(folder, recording.meta, cfg)
        plan = recording.plan
    else:
        if cfg is None:
            cfg = load_config(default_config_path())
        plan = plan_points(cfg.pattern, has_theta=cfg.stage.limits.theta is not None)
        folder = Path(out) if out is not None else new_session_folder(cfg)
        recording = Recording.create(folder, config_text=cfg.text, plan=plan,
                                     meta=_session_meta(cfg))
    if console is None and not quiet:
        from rich.console import Console

        console = Console(stderr=True)
    view = _View(console if not quiet else None, len(plan))
    dset = detect_settings(cfg)
    sset = solve_settings(cfg)
    und = dset.undistorter()
    pending = recording.pending()
    timing: dict[str, float] = {}
    if pending:  # (a finished folder is only re-fitted: nothing moves)
        timing = _run_acquisition(cfg, recording, pending, dset, und, view, on_point, pipeline,
                                  resumed=resume is not None)
    obs, skipped = observations_from_records(list(recording.records.values()))
    size = _image_size(recording)
    meta = {**_session_meta(cfg), "source": {"kind": "session", "folder": str(folder)}}
    if cfg.is_simulated:
        meta["truth_transform"] = truth_transform(cfg)
    solution = solve(obs, sset, skipped=skipped, image_size=size, meta=meta)
    path = folder / "calibration.json"
    backup = write_calibration(path, solution.data)
    recording.set_status("complete", timing=timing)
    report = _write_report(folder, console if not quiet else None)
    if console is not None and not quiet:
        print_summary(console, solution, path, backup, timing)
        if report is not None:
            console.print(f"report: {report}")
    return SessionResult(folder, solution, path, backup, timing)


def _write_report(folder: Path, console: Any) -> Path | None:
    """Write the HTML report; a failure here is a warning, never a lost calibration."""
    from calib.report import write_report

    try:
        return write_report(folder)
    except Exception as exc:  # noqa: BLE001 - the calibration is already safely written
        if console is not None:
            console.print(f"[yellow]warning: could not write the report: {exc}[/]")
        return None


def _warm_imports() -> None:
    """Import now what the detection worker will need, so that no first-time import
    (hundreds of ms, holding the GIL) stalls the stage loop in the middle of a move."""
    import scipy.special  # noqa: F401  (calib.fit's handedness test)

    import calib.detect  # noqa: F401


def _run_acquisition(cfg: Config, recording: Recording, pending: list[PlannedPoint],
                     dset: DetectSettings, und: Any, view: _View,
                     on_point: Callable[[PointEvent], None] | None, pipeline: bool, *,
                     resumed: bool) -> dict[str, float]:
    """Open the cell, acquire the pending points; returns the timing account."""
    done = False
    try:
        with open_cell(cfg) as cell:
            if cfg.stage.home:
                cell.stage.home()
            view.start(len(recording.records), resumed=resumed, folder=recording.folder)
            _warm_imports()
            t0 = time.perf_counter()
            _acquire(cfg, cell, recording, pending, dset, und, view, on_point, pipeline)
            wall = time.perf_counter() - t0
            acc = cell.accounted_s()
        done = True
    finally:
        view.stop()
        if not done:
            with contextlib.suppress(Exception):
                recording.set_status("interrupted")
    total = acc["motion_s"] + acc["settle_s"] + acc["exposure_s"]
    return {"wall_s": wall, **acc, "accounted_s": total,
            "ratio": wall / total if total > 0 else math.nan,
            "render_s": float(getattr(cell.camera, "render_s", 0.0)),
            "points": float(len(pending))}


def _image_size(recording: Recording) -> tuple[int, int] | None:
    import cv2

    for r in sorted(recording.records.values(), key=lambda r: r.index):
        for f in r.frames:
            img = cv2.imread(str(recording.folder / f.image), cv2.IMREAD_UNCHANGED)
            if img is not None:
                return int(img.shape[1]), int(img.shape[0])
    return None


def _acquire(cfg: Config, cell: Cell, recording: Recording, pending: list[PlannedPoint],
             dset: DetectSettings, und: Any, view: _View,
             on_point: Callable[[PointEvent], None] | None, pipeline: bool = True) -> None:
    """The pipelined loop: move i+1 while point i is written and detected."""
    k = cfg.pattern.frames_per_point
    feed = cfg.stage.feed_mm_min
    running = _RunningFit(cfg)
    for r in recording.records.values():
        running.add(r)
    fut: Future | None = None
    total = len(recording.plan)

    def finish(f: Future) -> None:
        record, rms, outlier = f.result()
        view.point_done(record, rms, outlier, len(recording.records))
        if on_point is not None:
            on_point(PointEvent(record, len(recording.records), total, rms, outlier, cell,
                                recording))

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="calib-detect") as pool:
        try:
            for p in pending:
                view.moving(p)
                readback = cell.stage.move_to(p.x, p.y, p.theta, feed=feed)
                cell.moves += 1
                true = cell.true_position()
                if fut is not None:
                    f, fut = fut, None
                    finish(f)
                images = cell.camera.capture(k, tag=p.index)
                stamp = now_iso()
                fut = pool.submit(_process_point, recording, p, images, readback, true, stamp,
                                  dset, und, running)
                if not pipeline:
                    f, fut = fut, None
                    finish(f)
            if fut is not None:
                f, fut = fut, None
                finish(f)
        finally:
            if fut is not None:  # commit the point already captured, whatever happened
                with contextlib.suppress(Exception):
                    fut.result()


def _pos(p: Any) -> dict[str, float | None]:
    if p is None:
        return {"x": None, "y": None, "theta": None}
    if isinstance(p, tuple | list):
        x, y, th = (list(p) + [None])[:3]
    else:
        x, y, th = p.x, p.y, getattr(p, "theta", None)
    return {"x": float(x), "y": float(y), "theta": None if th is None else float(th)}


def _process_point(recording: Recording, p: PlannedPoint, images: list[NDArray], readback: Any,
                   true: Any, stamp: str, dset: DetectSettings, und: Any,
                   running: _RunningFit) -> tuple[PointRecord, float | None, float | None]:
    names = recording.write_images(p.index, images)
    frames, avg = detect_frames(images, names, dset, und)
    record = PointRecord(
        index=p.index, kind=p.kind, commanded={"x": p.x, "y": p.y, "theta": p.theta},
        readback=_pos(readback), frames=frames, true=None if true is None else _pos(true),
        center=None if avg is None else [float(v) for v in avg.center],
        scatter_px=None if avg is None or not np.all(np.isfinite(avg.scatter_xy_px))
        else [float(v) for v in avg.scatter_xy_px],
        n_ok=0 if avg is None else int(avg.n), time=stamp,
    )
    recording.commit_point(record)
    rms, outlier = running.add(record)
    return record, rms, outlier


class _RunningFit:
    """The similarity fit over the points so far, to flag outliers as they come."""

    def __init__(self, cfg: Config) -> None:
        self.mode = cfg.mount.mode
        self.mark = tuple(cfg.mount.fixed_mark_xy)
        self.mirror = cfg.fit.mirror
        self.thr = cfg.fit.ransac_mm
        self.pix: list[FloatArray] = []
        self.stage: list[FloatArray] = []

    def add(self, r: PointRecord) -> tuple[float | None, float | None]:
        """Add a point; return (rms of the running fit, this point's residual if outlier)."""
        from calib.fit import fit

        th = r.readback.get("theta")
        if not r.ok or (th is not None and abs(th) > THETA_ZERO_TOL_DEG):
            return None, None
        self.pix.append(np.asarray(r.center, dtype=float))
        self.stage.append(np.array([r.readback["x"], r.readback["y"]], dtype=float))
        if len(self.pix) < 5:
            return None, None
        src = np.array(self.pix)
        tgt = _mount.fit_targets(self.mode, np.array(self.stage), self.mark)
        try:
            res = fit(src, tgt, "similarity", mirror=self.mirror, ransac=self.thr)
        except CalibError:
            return None, None
        out = float(res.residual_norms[-1]) if not res.inliers[-1] else None
        return float(res.rms), out


# =============================================================================== display
class _View:
    """Live progress with rich (no-op without a console)."""

    def __init__(self, console: Any, total: int) -> None:
        self.console = console
        self.total = total
        self.progress: Any = None
        self.task: Any = None
        self.rms: float | None = None

    def start(self, done: int, *, resumed: bool, folder: Path) -> None:
        if self.console is None:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        verb = "resuming" if resumed else "recording"
        self.console.print(f"[bold]calib session[/] {verb} into [cyan]{folder}[/]")
        self.progress = Progress(
            TextColumn("[progress.description]{task.description}"), BarColumn(),
            MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("{task.fields[info]}"),
            console=self.console, transient=False,
        )
        self.progress.start()
        self.task = self.progress.add_task("points", total=self.total, completed=done, info="")

    def moving(self, p: PlannedPoint) -> None:
        if self.progress is None:
            return
        th = "" if p.theta is None else f" θ {p.theta:+.1f}°"
        self.progress.update(self.task, description=f"point {p.index + 1:>3} "
                             f"({p.x:.2f}, {p.y:.2f}){th}")

    def point_done(self, r: PointRecord, rms: float | None, outlier: float | None,
                   done: int) -> None:
        if rms is not None:
            self.rms = rms
        if self.progress is None:
            return
        info = "" if self.rms is None else f"running rms {self.rms * 1000:.2f} µm"
        self.progress.update(self.task, completed=done, info=info)
        if not r.ok:
            errs = "; ".join(f.error or "" for f in r.frames if not f.ok)[:160]
            self.progress.console.print(f"[yellow]warning:[/] point {r.index}: no mark ({errs})")
        elif outlier is not None:
            self.progress.console.print(
                f"[bold yellow]warning:[/] point {r.index} at ({r.commanded['x']:.3f}, "
                f"{r.commanded['y']:.3f}) is an outlier: {outlier * 1000:.1f} µm off the "
                "running fit"
            )

    def stop(self) -> None:
        if self.progress is not None:
            self.progress.stop()
            self.progress = None


def print_summary(console: Any, sol: Solution, path: Path | str | None, backup: Path | None,
                  timing: dict[str, float] | None = None) -> None:
    """Print the result of a session or recalibration for a person."""
    from rich.table import Table

    d = sol.data
    r = sol.result
    frame = next(iter(d["transforms"]))
    console.print(f"\n[bold]{frame}[/]: model [bold]{d['model']}[/]"
                  f"{' (mirrored)' if d['mirrored'] else ''}, mount {d['mount']['mode']}")
    tab = Table(show_header=True, header_style="bold", box=None)
    tab.add_column("parameter")
    tab.add_column("value", justify="right")
    tab.add_column("1σ", justify="right")
    for k in ("x", "y", "theta_deg", "scale", "scale_x", "scale_y"):
        if k in ("scale_x", "scale_y") and d["model"] not in ("anisotropic", "affine",
                                                               "projective"):
            continue
        v, s = r.params[k], r.sigma.get(k, math.nan)
        unit = {"x": "mm", "y": "mm", "theta_deg": "°"}.get(k, "µm/px")
        f = 1000.0 if unit == "µm/px" else 1.0
        tab.add_row(f"{k} [{unit}]", f"{v * f:.6f}", f"{s * f:.2g}")
    console.print(tab)
    res = d["residuals"]
    loo = res["loo_rms_mm"]
    console.print(f"residuals: rms {res['rms_mm'] * 1000:.2f} µm, max {res['max_mm'] * 1000:.2f} "
                  f"µm over {res['n_inliers']} points; leave-one-out rms "
                  f"{'—' if loo is None else f'{loo * 1000:.2f} µm'}; "
                  f"{res['n_rejected']} rejected")
    rej = [p for p in d["points"] if p["used"] and not p["inlier"]]
    for p in rej:
        console.print(f"  [yellow]rejected[/] point {p['index']} at stage "
                      f"({p['stage'][0]:.3f}, {p['stage'][1]:.3f}): "
                      f"{p['residual_norm_mm'] * 1000:.1f} µm off")
    if sol.comparison is not None:
        console.print(f"model comparison: {d['model_comparison']['reason']}")
    rc = d["rotation_centre"]
    if rc:
        console.print(
            f"rotation centre: pixel ({rc['pixel'][0]:.2f}, {rc['pixel'][1]:.2f}) ± "
            f"({rc['pixel_sigma'][0]:.2g}, {rc['pixel_sigma'][1]:.2g}) px = stage "
            f"({rc['stage'][0]:.4f}, {rc['stage'][1]:.4f}) mm ± "
            f"({rc['stage_sigma'][0] * 1000:.2g}, {rc['stage_sigma'][1] * 1000:.2g}) µm"
        )
    sc = d["scale_check"]
    if sc:
        colour = "green" if sc["ok"] else "yellow"
        console.print(f"λ check: mark {sc['mark_side_px']:.1f} px → "
                      f"{sc['scale_from_mark'] * 1000:.4f} µm/px vs fit "
                      f"{sc['scale_fit'] * 1000:.4f} µm/px: [{colour}]"
                      f"{sc['relative_difference'] * 100:+.2f} %[/]")
    if d["skipped"]:
        console.print(f"[yellow]{len(d['skipped'])} frame(s) skipped[/] (no usable mark): "
                      + ", ".join(s["image"] for s in d["skipped"][:10])
                      + (" ..." if len(d["skipped"]) > 10 else ""))
    tr = d.get("truth")
    if tr:
        console.print("[bold]against the simulated ground truth:[/]")
        if "corner_error_um" in tr:
            errs = ", ".join(f"{e:.2f}" for e in tr["corner_error_um"])
            sig = ", ".join(f"{s:.2f}" for s in tr["corner_sigma_um"])
            console.print(f"  error at the field corners: {errs} µm (predicted 1σ {sig} µm)")
        z = ", ".join(f"{k} {v:+.2f}σ" for k, v in tr["param_error_sigma"].items()
                      if v is not None)
        console.print(f"  parameter errors: {z}")
    for w in d["warnings"]:
        console.print(f"[yellow]warning:[/] {w}")
    if timing:
        console.print(
            f"acquisition {timing['wall_s']:.2f} s for motion {timing['motion_s']:.2f} s + "
            f"settle {timing['settle_s']:.2f} s + exposure {timing['exposure_s']:.2f} s "
            f"(ratio {timing['ratio']:.3f})"
        )
    if backup is not None:
        console.print(f"previous calibration kept as [cyan]{backup}[/]")
    verdict = "[bold red]FAILED[/]" if sol.failed else "[bold green]OK[/]"
    where = f"wrote [cyan]{path}[/]" if path is not None else "not written (use --out FILE)"
    console.print(f"{verdict}: {where}")


# =============================================================================== recalibrate
@dataclass
class RecalibrationResult:
    """The outcome of :func:`recalibrate`."""

    folder: Path
    solution: Solution
    skipped: list[dict[str, str]]
    observations: list[Observation]

    def to_json(self) -> dict[str, Any]:
        """The ``calib fit --json`` keys plus ``skipped`` (image names)."""
        return {**self.solution.result.to_dict(),
                "skipped": [s["image"] for s in self.skipped]}


def recalibrate(
    folder: str | Path,
    cfg: Config | None = None,
    *,
    family: str | None = None,
    tag_id: int | None = None,
    model: str | None = None,
    workers: int | None = None,
) -> RecalibrationResult:
    """Re-detect and re-fit a recorded folder.

    Settings come from (first wins): the arguments, ``cfg``, the folder's own
    ``config.toml`` (a session folder), the defaults of the configuration schema.

    Parameters
    ----------
    folder : path
        Images plus ``poses.csv`` (``image,x,y[,theta]``), or a session folder.
    cfg : Config, optional
    family, tag_id, model : optional overrides.
    workers : int, optional
        Detection threads.

    Raises
    ------
    RecordingError
        Missing or malformed ``poses.csv``.
    InsufficientDataError
        Too few images with a usable mark.
    """
    from calib.fit import MODELS

    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 1):
        raise InvalidInputError(f"workers: expected a number of threads ≥ 1, got {workers!r}")
    f = Path(folder)
    if cfg is None and (f / "config.toml").is_file() and (f / "session.json").is_file():
        # a session folder's own settings (mount mode, mark, intrinsics, model); when they
        # do not load, falling back to the defaults would fit silently wrong: say so
        try:
            cfg = parse_config((f / "config.toml").read_text(encoding="utf-8"),
                               path=f / "config.toml")
        except (ConfigError, OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{exc} (the settings of session folder {f}; pass --config "
                              "CFG to recalibrate it with another configuration)") from None
    if cfg is not None:
        dset, sset = detect_settings(cfg), solve_settings(cfg)
        meta = _session_meta(cfg)
    else:
        dset, sset = DetectSettings(), SolveSettings(max_rms_mm=None, max_rejected_fraction=None)
        meta = {}
    if family is not None or tag_id is not None:
        dset = DetectSettings(family or dset.family, tag_id if tag_id is not None else dset.tag_id,
                              dset.backend, dset.intrinsics)
        if family is not None:
            meta["mark"] = {**meta.get("mark", {"size_mm": sset.mark_size_mm}),
                            "family": family, "id": dset.tag_id}
    if model is not None:
        if model not in ("auto", *MODELS):
            raise ConfigError(f"--model: expected auto or one of {', '.join(MODELS)}, got "
                              f"{model!r}")
        sset = dataclasses.replace(sset, model=model)
    meta.setdefault("mark", {"family": dset.family, "id": dset.tag_id,
                             "size_mm": sset.mark_size_mm})
    meta.setdefault("camera", {"id": "", "source": "folder", "intrinsics": dset.intrinsics})
    meta.setdefault("cell", {"name": "", "config_sha256": None, "config_file": None})
    meta["source"] = {"kind": "recalibrate", "folder": str(f)}
    obs, skipped, size = observations_from_folder(f, dset, workers=workers)
    if cfg is not None and cfg.is_simulated:
        meta["truth_transform"] = truth_transform(cfg)
    sol = solve(obs, sset, skipped=skipped, image_size=size, meta=meta)
    return RecalibrationResult(f, sol, skipped, obs)
