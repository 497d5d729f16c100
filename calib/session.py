"""The acquisition loop: plan -> move -> capture k frames -> detect -> record -> solve.

:func:`run_session` drives a cell from its configuration. For each planned point
it moves the stage (waiting for completion and the settle time), captures k
frames, and hands them to a worker thread that writes them, detects the mark,
commits the point's record and updates the running fit — while the main thread
already moves the stage to the next point. Before capturing point i+1 the main
thread waits for point i to be committed, so at most one point is ever in
flight: killing the process loses at most the point in progress, and
``--resume`` continues from the next one.

At the end :func:`calib.solve.solve` fits the observations and the result is written
to ``calibration.json`` (see :mod:`calib.calibration`). The steps live in their own
modules: :mod:`calib.cell` (stage, camera, simulator), :mod:`calib.observe` (frames ->
observations), :mod:`calib.solve`, :mod:`calib.live` (the progress view) and
:mod:`calib.summary`; :mod:`calib.recalibrate` does the same offline from a folder.
"""

from __future__ import annotations

import contextlib
import math
import re
import shlex
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.calibration import write_calibration
from calib.cell import Cell, cell_meta, open_cell, truth_lens, truth_transform
from calib.config import Config, load_config, parse_config
from calib.errors import CalibError, CalibrationFileError, ConfigError, RecordingError
from calib.live import RunningFit, View
from calib.observe import (
    DetectSettings,
    LensRemeasure,
    detect_frames,
    detect_settings,
    frame_window,
    lazy_remeasure,
    observations_from_records,
)
from calib.plan import PlannedPoint, plan_points
from calib.recording import PointRecord, Recording, now_iso, pose_dict
from calib.solve import Solution, solve, solve_settings
from calib.summary import print_summary

__all__ = ["PointEvent", "SessionResult", "run_session", "new_session_folder",
           "write_report_or_warn"]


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
            cfg.pattern, has_theta=cfg.stage.limits.theta is not None)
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
        recording, timing = _run_acquisition(cfg, recording, create, pending, dset, und, view,
                                             on_point, pipeline, resumed=resume is not None,
                                             windows=windows)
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
        meta["truth_transform"] = truth_transform(cfg)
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


def _warm_imports() -> None:
    """Import now what the detection worker will need, so that no first-time import
    (hundreds of ms, holding the GIL) stalls the stage loop in the middle of a move."""
    import scipy.special  # noqa: F401  (calib.fit's handedness test)

    import calib.detect  # noqa: F401


def _run_acquisition(cfg: Config, recording: Recording | None,
                     create: Callable[[], Recording], pending: list[PlannedPoint],
                     dset: DetectSettings, und: Any, view: View,
                     on_point: Callable[[PointEvent], None] | None, pipeline: bool, *,
                     resumed: bool, windows: dict[str, Any] | None = None,
                     ) -> tuple[Recording, dict[str, float]]:
    """Open the cell, then (a new session) create the folder, acquire the pending points.

    Returns the recording and the timing account. Whatever stops the run (a stage error,
    Ctrl-C, a full disk) leaves the folder marked ``interrupted`` and the exception
    carries a note with the points kept and the ``--resume`` command; a write that fails
    (disk full, file size limit, permissions) becomes a :class:`RecordingError`.
    """
    from drivers.errors import StageError

    done = False
    try:
        with open_cell(cfg) as cell:
            if cfg.stage.home:
                cell.stage.home()
            if recording is None:
                recording = create()
            t0 = time.perf_counter()
            field_s = 0.0
            if not recording.plan:  # the whole field: find it, plan, store the plan
                _plan_whole_field(cfg, cell, recording, dset, view)
                field_s = time.perf_counter() - t0
                pending = recording.pending()
                view.total = len(recording.plan)
            view.start(len(recording.records), resumed=resumed, folder=recording.folder)
            _warm_imports()
            _acquire(cfg, cell, recording, pending, dset, und, view, on_point, pipeline,
                     windows)
            wall = time.perf_counter() - t0
            acc = cell.accounted_s()
        done = True
    except OSError as exc:
        if isinstance(exc, CalibError | StageError) or recording is None:
            raise
        raise RecordingError(_write_failure(exc, recording)) from None
    except BaseException as exc:
        if recording is not None:
            exc.add_note(kept_message(recording))
        raise
    finally:
        view.stop()
        if not done and recording is not None:
            with contextlib.suppress(Exception):
                recording.set_status("interrupted")
    total = acc["motion_s"] + acc["settle_s"] + acc["exposure_s"]
    return recording, {"wall_s": wall, **acc, "accounted_s": total,
                       "ratio": wall / total if total > 0 else math.nan,
                       "render_s": float(getattr(cell.camera, "render_s", 0.0)),
                       "points": float(len(pending)), "field_s": field_s}


def _plan_whole_field(cfg: Config, cell: Cell, recording: Recording, dset: DetectSettings,
                      view: View) -> None:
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
        cell.stage.move_to(x, y, th0, feed=feed)
        cell.moves += 1

    def look() -> tuple[Any, Any] | None:
        img = cell.camera.capture(1)[0]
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
        pos = cell.stage.position()
        start = (pos.x, pos.y)
    move(float(start[0]), float(start[1]))
    frame = cell.camera.capture(1)[0]
    size = (int(frame.shape[1]), int(frame.shape[0]))
    try:
        field = probe_field(move, look, start_xy=start, size_wh=size,
                            mark_size_mm=cfg.mark.size_mm, limits=(lim.x, lim.y),
                            fill=cfg.pattern.fill)
    except FieldError as exc:
        raise ConfigError(f"{cfg.path}: `pattern`: {exc}") from None
    notes = list(field.notes)
    plan = plan_field_points(cfg.pattern, field, has_theta=lim.theta is not None,
                             limits=(lim.x, lim.y), notes=notes)
    recording.set_plan(plan, field={**field.to_dict(), "notes": notes})
    if view.console is not None:
        u0, u1, v0, v1 = field.rect
        view.console.print(
            f"field of view: {len(field.probes)} probe moves, {field.mm_per_px * 1000:.3f} µm/px; "
            f"grid {cfg.pattern.nx}×{cfg.pattern.ny} over pixels u {u0:.0f}..{u1:.0f}, "
            f"v {v0:.0f}..{v1:.0f} (marks span {cfg.pattern.fill:g} of the image)")
        for n in notes:
            view.console.print(f"[yellow]note:[/] {n}")


def _planned(cfg: Config) -> int:
    """Points a whole-field session will plan once it has found the field."""
    return cfg.pattern.nx * cfg.pattern.ny + len(cfg.pattern.theta_deg)


def kept_message(recording: Recording, *, hint: str = "") -> str:
    """What a stopped run kept, and the command that continues it (after ``hint``)."""
    n, total = len(recording.records), len(recording.plan)
    cmd = f"calib session --resume {shlex.quote(str(recording.folder))}"
    kept = (f"no point was recorded yet in {recording.folder}" if n == 0 else
            f"{n} of {total} points are kept in {recording.folder}")
    return f"{kept}; {hint}continue with: {cmd}"


def _write_failure(exc: OSError, recording: Recording) -> str:
    """The message for a write that failed mid-session (disk full, file too large, ...)."""
    import errno

    name = ""
    if exc.filename:
        f = Path(exc.filename)
        m = re.fullmatch(r"\.(.+)\.[0-9a-f]{16}\.tmp", f.name)  # an atomic write's temporary
        f = f.with_name(m.group(1)) if m else f
        try:
            name = str(f.relative_to(recording.folder))
        except ValueError:
            name = str(f)
    why = {errno.ENOSPC: "the disk is full", errno.EFBIG: "the file is larger than the file "
           "size limit (ulimit -f)", getattr(errno, "EDQUOT", -1): "the disk quota is exceeded",
           errno.EROFS: "the file system is read-only", errno.EACCES: "permission denied"
           }.get(exc.errno or 0, exc.strerror or str(exc))
    what = f" {name}" if name else ""
    hint = {errno.ENOSPC: "free some space, then ", getattr(errno, "EDQUOT", -1):
            "free some space, then ", errno.EFBIG: "raise the limit, then "
            }.get(exc.errno or 0, "fix that, then ")
    return (f"{recording.folder}: cannot write{what}: {why} ({exc.strerror or exc}); "
            f"nothing recorded is lost: {kept_message(recording, hint=hint)}")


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


def _acquire(cfg: Config, cell: Cell, recording: Recording, pending: list[PlannedPoint],
             dset: DetectSettings, und: Any, view: View,
             on_point: Callable[[PointEvent], None] | None, pipeline: bool = True,
             windows: dict[str, Any] | None = None) -> None:
    """The pipelined loop: move i+1 while point i is written and detected."""
    k = cfg.pattern.frames_per_point
    feed = cfg.stage.feed_mm_min
    running = RunningFit(cfg)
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
                                  dset, und, running, windows)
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


def _process_point(recording: Recording, p: PlannedPoint, images: list[NDArray], readback: Any,
                   true: Any, stamp: str, dset: DetectSettings, und: Any,
                   running: RunningFit, windows: dict[str, Any] | None = None,
                   ) -> tuple[PointRecord, float | None, float | None]:
    names = recording.write_images(p.index, images)
    frames, avg = detect_frames(images, names, dset, und)
    if windows is not None:
        for img, fr in zip(images, frames, strict=True):
            if fr.ok and fr.corners is not None:
                windows[fr.image] = frame_window(img, fr.corners)
    record = PointRecord(
        index=p.index, kind=p.kind, commanded={"x": p.x, "y": p.y, "theta": p.theta},
        readback=pose_dict(readback), frames=frames, true=None if true is None else pose_dict(true),
        center=None if avg is None else [float(v) for v in avg.center],
        scatter_px=None if avg is None or not np.all(np.isfinite(avg.scatter_xy_px))
        else [float(v) for v in avg.scatter_xy_px],
        n_ok=0 if avg is None else int(avg.n), time=stamp,
    )
    recording.commit_point(record)
    rms, outlier = running.add(record)
    return record, rms, outlier
