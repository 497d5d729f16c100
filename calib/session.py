"""``calib session``: plan -> move -> capture k frames -> detect -> record -> solve.

:func:`run_session` drives a rig (:mod:`calib.rig`: the stage and its one camera) from
its configuration through the acquisition engine (:mod:`calib.acquire`): the session's
procedure has two steps, ``grid`` and ``theta`` points, both measured with the camera and
the mark detector, pipelined (the stage moves to point i+1 while point i is written and
detected; at most one point is ever in flight, so killing the process loses at most the
point in progress, and ``--resume`` continues from the next one). Without
``pattern.x/y`` the procedure's ``prepare`` finds the field of view from the first moves
(:mod:`calib.field`) and plans the grid over it.

At the end :func:`calib.solve.solve` fits the observations and the result is written
to ``calibration.json`` (see :mod:`calib.calibration`). The steps live in their own
modules: :mod:`calib.rig` (stage, camera, simulator), :mod:`calib.acquire` (the engine),
:mod:`calib.observe` (frames -> observations), :mod:`calib.solve`, :mod:`calib.live` (the
progress view) and :mod:`calib.summary`; :mod:`calib.recalibrate` does the same offline
from a folder.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.acquire import (
    MarkDetector,
    Measure,
    PointEvent,
    Procedure,
    acquire,
    kept_message,
    move_approach,
)
from calib.approach import Approach, check_plan
from calib.calibration import write_calibration
from calib.config import Config, load_config, parse_config
from calib.errors import CalibError, CalibrationFileError, ConfigError, RecordingError
from calib.live import RunningFit, View
from calib.observe import (
    DetectSettings,
    LensRemeasure,
    detect_settings,
    lazy_remeasure,
    observations_from_records,
)
from calib.plan import plan_points
from calib.recording import Recording
from calib.rig import cell_meta, is_rehearsal, open_rig, truth_lens, truth_transform
from calib.solve import Solution, solve, solve_settings
from calib.summary import print_summary

__all__ = ["PointEvent", "SessionResult", "run_session", "new_session_folder",
           "write_report_or_warn", "session_procedure"]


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
        The acquisition's account (a finished session resumed, i.e. only re-fitted: the
        one ``session.json`` recorded when it was acquired): ``wall_s`` (the acquisition
        loop), ``motion_s``, ``settle_s``, ``exposure_s``, ``render_s`` (simulator
        rendering), ``accounted_s`` and ``ratio`` = wall / accounted, ``points``.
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
        recording = Recording.open(folder, lock=True)  # (held for the run)
        cfg = _load_resumed_config(folder, recording.meta, cfg)
        plan = recording.plan
    else:
        if cfg is None:
            cfg = load_config(default_config_path())
        # the whole field (no pattern.x/y) is planned from the first moves, cell open
        plan = [] if cfg.pattern.whole_field else plan_points(
            cfg.pattern, has_theta=cfg.stage.limits.theta is not None,
            backlash_points=cfg.motion.backlash_points)
        _check_approach(cfg, plan)
        folder = Path(out) if out is not None else new_session_folder(cfg)
        Recording.check_new(folder)  # before any hardware is touched
        recording = None  # created once the cell is open: a failed start leaves no folder
    new_cfg = cfg

    def create() -> Recording:
        return Recording.create(folder, config_text=new_cfg.text, plan=plan,
                                meta=cell_meta(new_cfg))

    if console is None and not quiet:
        from rich.console import Console

        console = Console(stderr=True)
    view = View(console if not quiet else None, len(plan))
    dset = detect_settings(cfg)
    sset = solve_settings(cfg)
    und = dset.undistorter()
    pending = recording.pending() if recording is not None else list(plan)
    timing: dict[str, float] = {}
    # the frames' windows around the mark, cut in memory for a re-measurement through a
    # lens (calib.iterate); frames of points recorded before a resume are read back
    windows: dict[str, tuple[NDArray, Any]] | None = None if dset.intrinsics else {}
    if recording is None or pending or not recording.plan:
        # (a finished folder is only re-fitted: nothing moves)
        space = free_space_warning(folder, cfg, recording, len(pending) or _planned(cfg))
        if space:
            _warn(console if not quiet else None, space)
        procedure = session_procedure(cfg, dset, und, windows=windows, view=view)
        recording, timing = acquire(procedure, lambda: open_rig(new_cfg), recording, create,
                                    view, on_point, resumed=resume is not None,
                                    pipeline=pipeline)
    assert recording is not None
    acquired = bool(timing)
    if not acquired:  # a finished folder re-fitted: its recorded acquisition timing stays
        timing = dict(recording.meta.get("timing") or {})
    path = folder / "calibration.json"
    try:
        solution = _solve_recording(cfg, recording, folder, dset, sset, windows)
        backup = write_calibration(path, solution.data)
        recording.set_status("complete", timing=timing)
    except (CalibrationFileError, OSError) as exc:
        _interrupted_unless_complete(recording)
        if isinstance(exc, OSError) and isinstance(exc, CalibError):
            raise
        raise RecordingError(f"{exc}. {kept_message(recording)}") from None
    except KeyboardInterrupt as exc:  # Ctrl-C / SIGTERM in the final solve
        _interrupted_unless_complete(recording)
        exc.add_note(kept_message(recording))
        raise
    except BaseException:  # a fit that cannot be made: not left "running"
        _interrupted_unless_complete(recording)
        raise
    report = write_report_or_warn(folder, console if not quiet else None)
    if console is not None and not quiet:
        print_summary(console, solution, path, backup, timing if acquired else None)
        if report is not None:
            console.print(f"report: {report}")
    return SessionResult(folder, solution, path, backup, timing)


def _solve_recording(cfg: Config, recording: Recording, folder: Path, dset: DetectSettings,
                     sset: Any, windows: dict[str, Any] | None) -> Solution:
    """The final fit of every recorded point (:func:`calib.solve.solve`)."""
    records = list(recording.records.values())
    obs, skipped = observations_from_records(records)
    remeasure, why_not = lazy_remeasure(
        lambda: LensRemeasure(folder, records, dset, windows=windows), dset)
    size = _image_size(recording)
    meta = {**cell_meta(cfg), "source": {"kind": "session", "folder": str(folder)}}
    if cfg.is_simulated:
        meta["truth_transform"] = truth_transform(cfg, commanded=True)
        # with camera.intrinsics the fit's pixels are undistorted (ideal) already
        meta["truth_lens"] = None if cfg.camera.intrinsics else truth_lens(cfg)
    return solve(obs, sset, skipped=skipped, image_size=size, meta=meta,
                 remeasure=remeasure, no_remeasure=why_not)


def _interrupted_unless_complete(recording: Recording) -> None:
    """Mark a run stopped after its acquisition ``interrupted`` (a finished folder that is
    only re-fitted stays ``complete``: its calibration.json is untouched)."""
    if recording.meta.get("status") != "complete":
        with contextlib.suppress(Exception):
            recording.set_status("interrupted")
    recording.close()


def write_report_or_warn(folder: Path, console: Any,
                         write: Callable[[Path], Path] | None = None) -> Path | None:
    """Write the HTML report; a failure here is a warning, never a lost calibration.

    Parameters
    ----------
    folder : Path
        The session folder (its calibration is already written).
    console : rich.console.Console or None
        Where a failure is reported as a warning (None: silently).
    write : callable, optional
        The report writer, ``write(folder) -> Path``; default
        :func:`calib.report.write_report` (the pick-and-place cell passes its own).

    Returns
    -------
    Path or None
        The report, or None when it could not be written.
    """
    if write is None:
        from calib.report import write_report as write

    try:
        return write(folder)
    except Exception as exc:  # noqa: BLE001 - the calibration is already safely written
        if console is not None:
            console.print(f"[yellow]warning: could not write the report: {exc}[/]")
        return None


def session_procedure(cfg: Config, dset: DetectSettings, und: Any, *,
                      windows: dict[str, Any] | None = None, view: View | None = None,
                      ) -> Procedure:
    """The session's procedure on the engine: grid, backlash and θ points, each measured
    with the camera and the mark, the x, y (θ) move with its approach
    (:func:`calib.acquire.move_approach`); the whole field planned first when
    ``pattern.x/y`` are not given.

    Parameters
    ----------
    windows : dict, optional
        Filled with the windows around each frame's mark (for the lens re-measurement).
    view : calib.live.View, optional
        Where the whole-field search reports the field it found.
    """
    sight = None
    # a rehearsal's camera renders where the stage says it is: nothing to watch settle
    if cfg.motion.settle == "sight" and not is_rehearsal(cfg):
        from calib.settle import SettleBySight, mark_locator

        ts = cfg.sim.time_scale if cfg.is_simulated and cfg.sim is not None else 1.0
        sight = SettleBySight(mark_locator(dset), cap_s=cfg.motion.settle_cap_s * ts,
                              fallback_s=cfg.stage.settle_s * ts,
                              consecutive=cfg.motion.settle_consecutive)
    measure = Measure("camera", MarkDetector(dset, und, windows=windows),
                      cfg.pattern.frames_per_point, settle=sight)

    def prepare(rig: Any, recording: Recording) -> dict[str, float]:
        if recording.plan:
            return {"field_s": 0.0}
        t0 = time.perf_counter()  # the whole field: find it, plan, store the plan
        _plan_whole_field(cfg, rig, recording, dset, view)
        _check_approach(cfg, recording.plan)
        return {"field_s": time.perf_counter() - t0}

    return Procedure("calib session", {"grid": measure, "theta": measure, "backlash": measure},
                     move_approach(cfg.stage.feed_mm_min, Approach.from_config(cfg.motion),
                                   settle_by_sight=sight is not None),
                     home=cfg.stage.home,
                     running=RunningFit(cfg), prepare=prepare)


def _check_approach(cfg: Config, plan: list[Any]) -> None:
    """The one-sided approach's pre-positions inside the stage limits (before any move)."""
    try:
        check_plan(Approach.from_config(cfg.motion), plan, cfg.stage.limits)
    except ConfigError as exc:
        raise ConfigError(f"{cfg.path}: `motion`: {exc}") from None


def _plan_whole_field(cfg: Config, rig: Any, recording: Recording, dset: DetectSettings,
                      view: View | None) -> None:
    """Find the field of view from the first moves (:mod:`calib.field`), plan the grid
    over it and store the plan (and the field) in ``session.json``."""
    from calib.detect import detect_one
    from calib.errors import DetectionError
    from calib.field import FieldError, probe_field
    from calib.plan import plan_field_points

    lim = cfg.stage.limits
    th0 = 0.0 if lim.theta is not None else None
    feed = cfg.stage.feed_mm_min

    def move(x: float, y: float) -> None:
        rig.stage.move_to(x, y, th0, feed=feed)
        rig.moves += 1

    def look() -> tuple[Any, Any] | None:
        img = rig.camera.capture(1)[0]
        try:  # raw pixels: the search is about where the mark is in the image
            d = detect_one(img, family=dset.family, tag_id=dset.tag_id, backend=dset.backend)
        except DetectionError:
            return None
        h, w = img.shape[:2]
        q = float(np.mean(np.linalg.norm(d.corners - np.roll(d.corners, -1, axis=0),
                                         axis=1))) / 8
        c = d.corners
        if c[:, 0].min() < q or c[:, 1].min() < q or c[:, 0].max() > w - 1 - q \
                or c[:, 1].max() > h - 1 - q:
            return None  # at the edge: about to leave the image
        return d.center, d.corners

    if cfg.pattern.start_xy is not None:
        start = cfg.pattern.start_xy
    else:
        pos = rig.stage.position()
        start = (pos.x, pos.y)
    move(float(start[0]), float(start[1]))
    frame = rig.camera.capture(1)[0]
    size = (int(frame.shape[1]), int(frame.shape[0]))
    try:
        field = probe_field(move, look, start_xy=start, size_wh=size,
                            mark_size_mm=cfg.mark.size_mm, limits=(lim.x, lim.y),
                            fill=cfg.pattern.fill)
    except FieldError as exc:
        raise ConfigError(f"{cfg.path}: `pattern`: {exc}") from None
    notes = list(field.notes)
    plan = plan_field_points(cfg.pattern, field, has_theta=lim.theta is not None,
                             limits=(lim.x, lim.y), notes=notes,
                             backlash_points=cfg.motion.backlash_points)
    recording.set_plan(plan, field={**field.to_dict(), "notes": notes})
    if view is not None and view.console is not None:
        u0, u1, v0, v1 = field.rect
        view.console.print(
            f"field of view: {len(field.probes)} probe moves, {field.mm_per_px * 1000:.3f} µm/px; "
            f"grid {cfg.pattern.nx}×{cfg.pattern.ny} over pixels u {u0:.0f}..{u1:.0f}, "
            f"v {v0:.0f}..{v1:.0f} (marks span {cfg.pattern.fill:g} of the image)")
        for n in notes:
            view.console.print(f"[yellow]note:[/] {n}")


def _planned(cfg: Config) -> int:
    """Points a whole-field session will plan once it has found the field."""
    n = cfg.motion.backlash_points
    theta = len(cfg.pattern.theta_deg)
    return (cfg.pattern.nx * cfg.pattern.ny + n + theta
            + (1 if n and 0.0 in cfg.pattern.theta_deg else 0))


#: Bytes per pixel of a recorded PNG frame, for the free-space estimate: the simulated
#: camera's frames compress to ~0.54 B/px (a default session: 90 frames, 61 MB); a real
#: camera's noise compresses less.
_PNG_BYTES_PER_PX = {"sim": 0.55, "other": 1.0}


def expected_session_bytes(cfg: Config, recording: Recording | None, n_points: int) -> int:
    """Expected size of the images still to record: ``n_points`` × frames × bytes/frame.

    From the frames already recorded when resuming, else from the image size
    (``sim.width`` × ``sim.height``, ``camera.width`` × ``camera.height``, or 1280 × 1024).
    """
    k = cfg.pattern.frames_per_point
    if recording is not None and recording.records:
        sizes = [(recording.folder / f.image).stat().st_size
                 for r in recording.records.values() for f in r.frames
                 if (recording.folder / f.image).is_file()]
        if sizes:
            return int(n_points * k * float(np.mean(sizes)) * 1.1)
    if cfg.is_simulated and cfg.sim is not None:
        w, h, b = cfg.sim.width, cfg.sim.height, _PNG_BYTES_PER_PX["sim"]
    else:
        w, h = (cfg.camera.width or 1280), (cfg.camera.height or 1024)
        b = _PNG_BYTES_PER_PX["other"]
    return int(n_points * k * w * h * b)


def free_space_warning(folder: Path, cfg: Config, recording: Recording | None,
                       n_points: int) -> str | None:
    """A warning when the file system of ``folder`` has less space than the session needs."""
    import shutil

    where = folder
    while not where.exists() and where != where.parent:
        where = where.parent
    try:
        free = shutil.disk_usage(where).free
    except OSError:
        return None
    need = expected_session_bytes(cfg, recording, n_points)
    if free >= need:
        return None
    return (f"only {free / 1e6:.1f} MB free on the file system of {where}, the session needs "
            f"about {need / 1e6:.0f} MB ({n_points} points × {cfg.pattern.frames_per_point} "
            "frames): it will stop when the disk is full (nothing recorded is lost; free "
            "space and --resume)")


def _warn(console: Any, message: str) -> None:
    if console is not None:
        from rich.markup import escape

        console.print(f"[bold yellow]warning:[/] {escape(message)}")
    else:
        import sys

        print(f"calib session: warning: {message}", file=sys.stderr)


def _image_size(recording: Recording) -> tuple[int, int] | None:
    import cv2

    for r in sorted(recording.records.values(), key=lambda r: r.index):
        for f in r.frames:
            img = cv2.imread(str(recording.folder / f.image), cv2.IMREAD_UNCHANGED)
            if img is not None:
                return int(img.shape[1]), int(img.shape[0])
    return None


