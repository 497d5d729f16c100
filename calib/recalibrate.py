"""Recalibration: re-detect and re-fit a recorded folder offline."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calib.config import Config, parse_config
from calib.errors import CalibError, ConfigError, InsufficientDataError, InvalidInputError
from calib.observe import (
    DetectSettings,
    LensRemeasure,
    Observation,
    detect_folder,
    detect_settings,
    duplicate_rows,
    lazy_remeasure,
    skip_kind,
)
from calib.recording import read_poses
from calib.rig import cell_meta, truth_lens, truth_transform
from calib.solve import Solution, SolveSettings, solve, solve_settings

__all__ = ["RecalibrationResult", "recalibrate", "recording_inputs", "unfinished_session"]


@dataclass
class RecalibrationResult:
    """The outcome of :func:`recalibrate`."""

    folder: Path
    solution: Solution
    skipped: list[dict[str, str]]
    observations: list[Observation]

    def to_json(self) -> dict[str, Any]:
        """The ``calib fit --json`` keys plus ``skipped`` (``image``, ``kind``, ``reason``),
        ``warnings``, ``misfit`` (the misfit check: size against the expected noise,
        ``noise`` saying what that assumed, structures; see :mod:`calib.misfit`),
        ``accepted`` and ``failed_checks`` (always there) and, for a session that was not
        finished, ``recording`` (see :func:`unfinished_session`)."""
        d = self.solution.data
        out = {**self.solution.result.to_dict(),
               "skipped": [{"image": s["image"], "kind": s.get("kind") or skip_kind(
                   s["reason"]), "reason": s["reason"]} for s in self.skipped],
               "warnings": list(d.get("warnings") or []),
               "misfit": d.get("misfit"),
               "accepted": not self.solution.failed,
               "failed_checks": list(self.solution.failed)}
        rec = (d.get("source") or {}).get("recording")
        if rec is not None:
            out["recording"] = rec
        return out


def _kinds_from_records(folder: Path, obs: list[Observation]) -> None:
    """A session folder's point records give each observation its kind and approach (the
    backlash points, approached the other way, stay out of the xy fit; poses.csv has
    neither)."""
    import json

    from calib.recording import PointRecord

    by_index = {o.index: o for o in obs}
    for path in sorted((folder / "points").glob("p*.json")):
        try:
            r = PointRecord.from_dict(json.loads(path.read_text(encoding="utf-8")),
                                      where=str(path))
        except (OSError, ValueError, CalibError):
            continue  # (a damaged record: the folder's own checks say so)
        o = by_index.get(r.index)
        if o is None:
            continue
        o.kind = r.kind if r.kind in ("grid", "theta", "backlash") else o.kind
        if r.approach is not None:
            o.approach = np.array([float(r.approach.get(a) or 0) for a in ("x", "y", "theta")])


def recalibrate(
    folder: str | Path,
    cfg: Config | None = None,
    *,
    family: str | None = None,
    tag_id: int | None = None,
    model: str | None = None,
    workers: int | None = None,
    repeatability_mm: float | None = None,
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
    repeatability_mm : float, optional
        The stage's repeatability (1σ per axis, mm) the misfit check compares the residuals
        with (``--repeatability-mm``); default ``tolerances.repeatability_mm``, else a
        healthy stage's is assumed (:data:`calib.misfit.ASSUMED_REPEATABILITY_MM`, said in
        the result).

    Raises
    ------
    RecordingError
        Missing or malformed ``poses.csv``.
    InsufficientDataError
        Too few images with a usable mark.
    """
    from calib.config import FIT_MODELS as MODELS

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
        meta = cell_meta(cfg)
    else:
        dset, sset = DetectSettings(), SolveSettings(max_rms_mm=None, max_rejected_fraction=None)
        meta = {}
    if _session_meta(f).get("rehearsal") is True:  # (rendered images stay a rehearsal's)
        meta["rehearsal"] = True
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
    if repeatability_mm is not None:
        import math

        if (isinstance(repeatability_mm, bool) or not isinstance(repeatability_mm, int | float)
                or not math.isfinite(repeatability_mm) or repeatability_mm < 0):
            raise InvalidInputError("--repeatability-mm: expected a stage repeatability ≥ 0 mm "
                                    f"(1σ per axis), got {repeatability_mm!r}")
        sset = dataclasses.replace(sset, repeatability_mm=float(repeatability_mm),
                                   repeatability_source="--repeatability-mm")
    meta.setdefault("mark", {"family": dset.family, "id": dset.tag_id,
                             "size_mm": sset.mark_size_mm})
    meta.setdefault("camera", {"id": "", "source": "folder", "intrinsics": dset.intrinsics})
    meta.setdefault("cell", {"name": "", "config_sha256": None, "config_file": None})
    meta["source"] = {"kind": "recalibrate", "folder": str(f)}
    det = detect_folder(f, dset, workers=workers)
    obs, skipped, size = det.observations, det.skipped, det.image_size
    _kinds_from_records(f, obs)
    remeasure, why_not = lazy_remeasure(lambda: LensRemeasure.from_frames(
        f, det.observations, det.frames, dset, workers=workers, windows=det.windows), dset)
    if cfg is not None and cfg.is_simulated:
        meta["truth_transform"] = truth_transform(cfg, commanded=True)
        # with camera.intrinsics the fit's pixels are undistorted (ideal) already
        meta["truth_lens"] = None if cfg.camera.intrinsics else truth_lens(cfg)
    rows = read_poses(f / "poses.csv")
    try:
        sol = solve(obs, sset, skipped=skipped, image_size=size, meta=meta,
                    remeasure=remeasure, no_remeasure=why_not)
    except InsufficientDataError as exc:
        why = nothing_usable(skipped, len(rows), f, dset)
        if why is None:
            raise
        raise InsufficientDataError(f"{exc}: {why}") from None
    unfinished = unfinished_session(f, rows)
    if unfinished is not None:
        meta["source"]["recording"] = unfinished
    dup = [*([unfinished["message"]] if unfinished else []), *det.warnings,
           *duplicate_rows(rows)]
    if dup:
        if sol.data.get("warnings") is not sol.warnings:
            sol.data["warnings"] = [*dup, *sol.data.get("warnings", [])]
        sol.warnings[:0] = dup
    return RecalibrationResult(f, sol, list(sol.data.get("skipped", skipped)),
                               sol.observations)


def _session_meta(folder: Path) -> dict[str, Any]:
    """A session folder's ``session.json`` (empty: none, or not readable)."""
    import json

    try:
        meta = json.loads((folder / "session.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return meta if isinstance(meta, dict) else {}


def unfinished_session(folder: Path, rows: list[Any]) -> dict[str, Any] | None:
    """What a session folder whose plan was not finished lacks, or None (finished, or not a
    session folder). Read-only: a session still being recorded is not disturbed.

    Returns
    -------
    dict or None
        ``status`` (session.json's), ``held_by`` (the pid of the run recording it now, or
        None), ``planned`` / ``recorded`` points, ``missing_grid`` / ``missing_theta``
        (planned points without a frame in poses.csv), ``grid_area_fraction`` (the recorded
        grid's convex hull over the planned one's), and ``message``, which says it all.
    """
    from calib.plan import plan_from_list
    from calib.recording import FolderLock

    meta = _session_meta(folder)
    try:
        plan = plan_from_list(meta.get("plan") or [], where=str(folder / "session.json"))
    except (CalibError, AttributeError, TypeError):
        return None
    if not meta:
        return None
    status, held = meta.get("status"), FolderLock.holder(folder)
    recorded = {r.point for r in rows if r.point is not None}
    missing = [p for p in plan if p.index not in recorded]
    if status == "complete" and not missing and held is None:
        return None
    grid = [p for p in plan if p.kind == "grid"]
    theta = [p for p in plan if p.kind == "theta"]
    miss_g = [p for p in missing if p.kind == "grid"]
    miss_t = [p for p in missing if p.kind == "theta"]
    frac = _area_fraction([p for p in grid if p not in miss_g], grid)
    what = ("still being recorded by another run (pid " + held + ")" if held is not None else
            f"marked {status!r} in session.json" if status != "complete" else "complete")
    lacks = []
    if miss_g:
        lacks.append(f"{len(miss_g)} of {len(grid)} grid points (the recorded ones span "
                     f"{frac * 100:.0f} % of the planned area: the calibration holds only "
                     "there)")
    if miss_t:
        got = len(theta) - len(miss_t)
        lacks.append(f"{len(miss_t)} of {len(theta)} θ points (" + (
            "no rotation centre" if got < 3 else f"the rotation centre from {got} angles")
            + ")")
    if not plan:
        lacks.append("its whole plan (no point was planned yet)")
    msg = (f"the session {folder} is not finished: {what}, {len(plan) - len(missing)} of "
           f"{len(plan)} planned points recorded; the fit lacks "
           f"{' and '.join(lacks) or 'nothing of the plan'}")
    return {"status": status, "held_by": held, "planned": len(plan),
            "recorded": len(plan) - len(missing), "missing_grid": len(miss_g),
            "missing_theta": len(miss_t), "grid_area_fraction": frac, "message": msg}


def _area_fraction(done: list[Any], planned: list[Any]) -> float:
    """The area the recorded points' convex hull covers over the planned points' (1 when
    the plan has no area)."""
    from scipy.spatial import ConvexHull, QhullError

    def area(ps: list[Any]) -> float:
        try:
            return float(ConvexHull([(p.x, p.y) for p in ps]).volume) if len(ps) >= 3 else 0.0
        except QhullError:  # (collinear)
            return 0.0

    full = area(planned)
    return area(done) / full if full > 0 else 1.0


def recording_inputs(folder: str | Path, config: str | Path | None = None) -> list[Path]:
    """The files :func:`recalibrate` reads: poses.csv, the images it names, the folder's
    config.toml and the given configuration (for the output rule, :mod:`calib.output`)."""
    from calib.errors import RecordingError

    f = Path(folder)
    files = [f / "poses.csv", f / "config.toml", *([Path(config)] if config else [])]
    try:
        files += [f / r.image for r in read_poses(f / "poses.csv")]
    except RecordingError:
        pass  # (recalibrate says what is wrong with it)
    return files


_ADVICE = {
    "outside the folder": "poses.csv names files outside the folder, which are never read",
    "file not found": "check the image column of poses.csv (names relative to {folder})",
    "unreadable": "the files are not images OpenCV can read (truncated, empty?)",
    "image size": "the images are of different sizes: a recording is one camera's",
    "no mark": "check the mark family ({family}) and that the mark is in view",
    "wrong id": "other ids are in view: the expected id is {tag_id} (--tag-id, mark.id)",
    "ambiguous": "more than one candidate mark per image: cover the others, or pass --tag-id",
    "other": "see the reasons in the skipped list",
}


def nothing_usable(skipped: list[dict[str, str]], total: int, folder: Path,
                   dset: DetectSettings) -> str | None:
    """The most common reason the frames were skipped, and what to do about it."""
    from collections import Counter

    if not skipped:
        return None
    kinds = Counter(s.get("kind") or skip_kind(s["reason"]) for s in skipped)
    kind, n = kinds.most_common(1)[0]
    noun = {"file not found": "files not found", "unreadable": "files unreadable",
            "outside the folder": "files outside the folder (refused)",
            "image size": "frames of another size",
            "no mark": "frames without a mark", "wrong id": "frames with other ids only",
            "ambiguous": "frames with more than one candidate mark"}.get(kind,
                                                                         "frames skipped")
    advice = _ADVICE[kind].format(folder=folder, family=dset.family, tag_id=dset.tag_id)
    seen = ""
    if kind == "wrong id":
        import re

        ids = sorted({int(i) for s in skipped if (s.get("kind") or "") == "wrong id"
                      for m in [re.search(r"ids seen: \[([\d, ]*)\]", s["reason"])] if m
                      for i in m.group(1).split(",") if i.strip()})
        seen = f" (ids seen: {ids})" if ids else ""
    return f"{n} of {total} {noun}{seen}: {advice}"
