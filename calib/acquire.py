"""The acquisition engine: plan → move → settle → capture → detect → record, written once.

Both procedures run on it: ``calib session`` (:mod:`calib.session`) and ``calib cell``
(:mod:`calib.pnp.procedure`). A procedure is a :class:`Procedure`: for each kind of
planned point it names the step to run — :class:`Measure` (which camera of the
:class:`~calib.rig.Rig`, how many frames, which detector) or :class:`Action` (a machine
action such as switching the vacuum) — and how the rig moves to a point (``move``: the
axes a point commands; the driver waits for the move and its settle time), what is checked
after each point (``check``), what is prepared once the rig is open (``prepare``: the
session's field of view), and what is done on the way out when anything stops the run
(``way_out``: the machine made safe, and a note saying in what state it was left).

:func:`acquire` runs a procedure: it opens the rig, homes it when asked, creates the
recording (a new run) once the rig is open, and visits the pending points. For each
point it moves, captures the step's frames, and hands them to a worker thread that
writes them, detects, commits the point's record (:class:`~calib.recording.Recording`)
and updates the running fit — while the main thread already moves to the next point.
Before capturing point i+1 it waits for point i to be committed, so at most one point is
ever in flight; a step marked ``gate`` (and every step without ``pipeline``) is committed
and checked before the rig moves on, so a procedure can stop at a point that failed.

Whatever stops the run (an error, Ctrl-C, a stage or camera failure, a full disk) leaves
the folder marked ``interrupted``, the procedure's ``way_out`` runs while the rig is
still open, and the exception carries notes with the machine's state and the command that
continues (``--resume``); a write that fails becomes a :class:`RecordingError`.
"""

from __future__ import annotations

import contextlib
import math
import re
import shlex
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from calib.errors import CalibError, RecordingError
from calib.plan import PlannedPoint
from calib.recording import FrameObs, PointRecord, Recording, now_iso, pose_dict

__all__ = ["Detected", "Detector", "Measure", "Action", "ActionDone", "Procedure", "PointEvent",
           "MarkDetector", "Moved", "acquire", "run_points", "move_xy", "move_approach",
           "make_record",
           "kept_message", "write_failure"]


# =============================================================================== steps
@dataclass(frozen=True)
class Detected:
    """What the detect step found in the frames of one point.

    Attributes
    ----------
    frames : list of FrameObs
        One per image (``ok`` false with the reason where nothing usable was found).
    center : list of float or None
        The point's centre, px (None when no frame was usable).
    scatter_px : list of float or None
        Per-axis frame-to-frame scatter, px.
    n_ok : int
        Frames that contributed.
    """

    frames: list[FrameObs]
    center: list[float] | None
    scatter_px: list[float] | None
    n_ok: int


class Detector(Protocol):
    """The detect step of a measuring point: ``detector(images, names) -> Detected``."""

    def __call__(self, images: Sequence[NDArray], names: Sequence[str]) -> Detected: ...


@dataclass(frozen=True)
class Measure:
    """A measuring step: capture ``frames`` with ``camera``, detect, record.

    Attributes
    ----------
    camera : str
        The rig's camera (``"camera"`` for a session; ``"head"``, ``"bottom"`` for a cell).
    detect : Detector
    frames : int
        Frames captured and averaged per point.
    gate : bool
        The point is committed and checked before the rig moves on (a failed point stops
        the run where it failed); otherwise the next move overlaps its detection.
    settle : calib.settle.SettleBySight, optional
        Settle by sight: capture until the mark is stable (the move step then skips the
        driver's fixed settle); None: the driver's fixed settle.
    """

    camera: str
    detect: Detector
    frames: int
    gate: bool = False
    settle: Any = None


@dataclass(frozen=True)
class ActionDone:
    """What an action reports for its point's record (each field optional).

    Attributes
    ----------
    commanded : PlannedPoint or None
        Where the action really worked (a pick that searched for the slide: the attempt
        that held it), replacing the planned point in the record.
    readback : position or None
        The position read back where the action worked (a pick: at the bottom, z too).
    extra : dict or None
        Stored as the record's ``extra`` (attempts, a vacuum reading, ...).
    """

    commanded: PlannedPoint | None = None
    readback: Any = None
    extra: dict[str, Any] | None = None


@dataclass(frozen=True)
class Action:
    """A machine action at a point (after the move): ``do(rig, point) -> ActionDone or
    None``; recorded as a point without frames. Always gated: the next move waits for it."""

    do: Callable[[Any, PlannedPoint], ActionDone | None]


class _Running(Protocol):
    def add(self, r: PointRecord) -> tuple[float | None, float | None]: ...


@dataclass
class Procedure:
    """Which steps a run takes, in which order, with which camera and axes.

    Attributes
    ----------
    name : str
        The command (``"calib session"``, ``"calib cell"``): in messages and the
        ``--resume`` command.
    steps : mapping of str to Measure or Action
        The step of each kind of planned point.
    move : callable
        ``move(rig, point) -> readback position`` or :class:`Moved` (the read-back and the
        approach directions, recorded): the move step (commanded axes; the driver waits
        for the motion and the settle time); :func:`move_xy`, :func:`move_approach`.
    home : bool
        Home the stage once the rig is open.
    running : object, optional
        ``add(record) -> (rms, outlier)`` (the live view's running fit); called in the
        worker thread after each commit.
    check : callable, optional
        ``check(record)`` after each committed point, in the main thread; raises to stop
        the run (the point stays recorded).
    prepare : callable, optional
        ``prepare(rig, recording) -> dict`` once the rig is open and the recording
        exists, before the first point (the session's whole-field search plans there);
        returns timing entries (seconds).
    way_out : callable, optional
        ``way_out(rig, exc) -> note or None`` when anything stops the run, the rig still
        open: make the machine safe and say in what state it is.
    target : callable, optional
        ``target(point) -> point``: where a planned point really goes, from what the run
        has measured so far (the cell's pick and place from the slide it located); the
        record has the returned point as ``commanded``.
    finish : callable, optional
        ``finish(rig)`` after the last point, the rig still open (the cell: nozzle up,
        vacuum off).
    """

    name: str
    steps: Mapping[str, Measure | Action]
    move: Callable[[Any, PlannedPoint], Any]
    home: bool = False
    running: _Running | None = None
    check: Callable[[PointRecord], None] | None = None
    prepare: Callable[[Any, Recording], dict[str, float]] | None = None
    way_out: Callable[[Any, BaseException], str | None] | None = None
    target: Callable[[PlannedPoint], PlannedPoint] | None = None
    finish: Callable[[Any], None] | None = None

    def step(self, kind: str) -> Measure | Action:
        try:
            return self.steps[kind]
        except KeyError:
            raise RecordingError(f"{self.name}: the plan has a point of kind {kind!r}, which "
                                 f"this procedure has no step for (known: "
                                 f"{', '.join(self.steps)})") from None


@dataclass
class PointEvent:
    """What the progress display (and test hooks) see after each committed point.

    With pipelining, the event for point i arrives when the stage has already moved to
    point i+1 (and before that point is captured): a change made by a hook (e.g. a
    simulated fault) takes effect from the move to point i+2. A gated step's event
    arrives before the next move.
    """

    record: PointRecord
    done: int
    total: int
    running_rms_mm: float | None
    outlier_mm: float | None
    rig: Any
    recording: Recording

    @property
    def cell(self) -> Any:
        """The rig (the name these events had before the engine)."""
        return self.rig


# =============================================================================== the steps
def move_xy(feed: float | None) -> Callable[[Any, PlannedPoint], Any]:
    """The move step of a point's x, y (and θ): ``stage.move_to`` at ``feed``."""

    def move(rig: Any, p: PlannedPoint) -> Any:
        return rig.stage.move_to(p.x, p.y, p.theta, feed=feed)

    return move


@dataclass(frozen=True)
class Moved:
    """What a move step may return instead of the bare read-back position.

    Attributes
    ----------
    readback : position
    approach : dict or None
        The direction of the last move along each axis onto the point (``x``, ``y``,
        ``theta``: +1, -1, 0), recorded in the point's record.
    """

    readback: Any
    approach: dict[str, int] | None = None


def move_approach(feed: float | None, approach: Any, *,
                  settle_by_sight: bool = False) -> Callable[[Any, PlannedPoint], Moved]:
    """The move step with a controlled approach (:mod:`calib.approach`): one-sided, every
    point is reached by a last move in the configured direction, from the overshoot before
    it when the straight move would not (a point's own ``approach`` reverses it: the
    backlash points); the pre-position move does not settle (the driver's settle time is
    for the point). Direct: the straight move, its directions recorded.
    The stage's own rules (limits, Safe Z) apply to both moves. ``settle_by_sight``: the
    point's move skips the driver's settle too (the camera waits: :mod:`calib.settle`)."""
    from calib.approach import AXES, ApproachState, for_point, moved, pre_position

    state = ApproachState()

    def move(rig: Any, p: PlannedPoint) -> Moved:
        nonlocal state
        target = (p.x, p.y, p.theta)
        pre = pre_position(for_point(approach, p), state, target)
        if pre is not None:
            stage = rig.stage
            saved = getattr(stage, "settle_s", None)
            try:
                if saved is not None:
                    stage.settle_s = 0.0
                stage.move_to(pre[0], pre[1], pre[2], feed=feed)
            finally:
                if saved is not None:
                    stage.settle_s = saved
            state = moved(state, state.last, pre)
        stage = rig.stage
        saved = getattr(stage, "settle_s", None) if settle_by_sight else None
        try:
            if saved is not None:
                stage.settle_s = 0.0
            readback = stage.move_to(p.x, p.y, p.theta, feed=feed)
        finally:
            if saved is not None:
                stage.settle_s = saved
        state = moved(state, state.last, target)
        return Moved(readback, {a: d for a, d in zip(AXES, state.direction, strict=True)
                                if a != "theta" or p.theta is not None})

    return move


def make_record(p: PlannedPoint, readback: Any, true: Any, det: Detected | None,
                stamp: str) -> PointRecord:
    """The record step's content: a point as commanded, read back and detected (``z`` in
    ``commanded`` only for a point that has one)."""
    commanded = {"x": p.x, "y": p.y, "theta": p.theta}
    if p.z is not None:
        commanded["z"] = p.z
    return PointRecord(
        index=p.index, kind=p.kind, commanded=commanded,
        readback=pose_dict(readback), frames=[] if det is None else det.frames,
        true=None if true is None else pose_dict(true),
        center=None if det is None else det.center,
        scatter_px=None if det is None else det.scatter_px,
        n_ok=0 if det is None else det.n_ok, time=stamp,
    )


class MarkDetector:
    """The detect step for the printed mark (:func:`calib.observe.detect_frames`).

    The point's centre is the average detection's (the centre of the frames' mean
    corners; its scatter only when finite). With ``windows`` the window around each
    frame's mark is kept (:func:`calib.observe.frame_window`) for a re-measurement
    through a lens, cut while the image is in memory.
    """

    def __init__(self, settings: Any, undistorter: Any = None, *,
                 windows: dict[str, Any] | None = None) -> None:
        self.settings = settings
        self.undistorter = undistorter
        self.windows = windows

    def __call__(self, images: Sequence[NDArray], names: Sequence[str]) -> Detected:
        from calib.observe import detect_frames, frame_window

        frames, avg = detect_frames(images, names, self.settings, self.undistorter)
        if self.windows is not None:
            for img, fr in zip(images, frames, strict=True):
                if fr.ok and fr.corners is not None:
                    self.windows[fr.image] = frame_window(img, fr.corners)
        if avg is None:
            return Detected(frames, None, None, 0)
        sc = avg.scatter_xy_px
        return Detected(frames, [float(v) for v in avg.center],
                        None if not np.all(np.isfinite(sc)) else [float(v) for v in sc],
                        int(avg.n))


# =============================================================================== the loop
def _process(recording: Recording, p: PlannedPoint, step: Measure, images: list[NDArray],
             readback: Any, true: Any, stamp: str, running: _Running | None,
             approach: dict[str, int] | None = None, settle: dict[str, Any] | None = None,
             ) -> tuple[PointRecord, float | None, float | None]:
    """Write the frames, detect, commit the record, update the running fit (worker)."""
    names = recording.write_images(p.index, images)
    record = make_record(p, readback, true, step.detect(images, names), stamp)
    record.approach = approach
    record.settle = settle
    recording.commit_point(record)
    rms, outlier = running.add(record) if running is not None else (None, None)
    return record, rms, outlier


def _capture(rig: Any, step: Measure, p: PlannedPoint) -> tuple[list[NDArray], dict[str, Any]]:
    """The step's frames: after the driver's fixed settle, or by sight (the point's record
    says which, how long it waited and how many frames it looked at)."""
    camera = rig.cameras[step.camera]
    if step.settle is None:
        images = camera.capture(step.frames, tag=p.index)
        return images, {"how": "fixed", "s": float(getattr(rig, "settle_wall_s", 0.0)),
                        "frames": len(images)}
    e0 = float(getattr(camera, "exposure_accounted_s", 0.0))
    t0 = time.perf_counter()
    images, settle = step.settle.capture(camera, step.frames, tag=p.index)
    elapsed = time.perf_counter() - t0
    spent = float(getattr(camera, "exposure_accounted_s", 0.0)) - e0
    own = spent * len(images) / max(int(settle["frames"]), 1)  # the point's frames' exposure
    # the wait is everything but the point's own exposure: the frames watched before them
    # and locating the mark in each
    settle["s"] = max(elapsed - own, 0.0)
    if hasattr(rig, "sight_moves"):
        rig.sight_moves += 1
        rig.sight_settle_s += settle["s"]
        rig.sight_exposure_s += spent - own
    return images, settle


def run_points(rig: Any, recording: Recording, pending: Sequence[PlannedPoint],
               procedure: Procedure, view: Any,
               on_point: Callable[[PointEvent], None] | None = None, *,
               pipeline: bool = True) -> None:
    """Visit ``pending`` in order: move, then the point's step, recorded (see the module).

    Parameters
    ----------
    pipeline : bool
        Detect and record point i while the rig moves to i+1 (steps not marked ``gate``);
        False does everything in turn.
    """
    total = len(recording.plan)
    fut: Future | None = None

    def finish(f: Future) -> None:
        record, rms, outlier = f.result()
        if isinstance(procedure.step(record.kind), Measure):
            view.point_done(record, rms, outlier, len(recording.records))
        if procedure.check is not None:
            procedure.check(record)
        if on_point is not None:
            on_point(PointEvent(record, len(recording.records), total, rms, outlier, rig,
                                recording))

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="calib-detect") as pool:
        try:
            for planned in pending:
                p = procedure.target(planned) if procedure.target is not None else planned
                step = procedure.step(p.kind)
                view.moving(p)
                readback = procedure.move(rig, p)
                approach = None
                if isinstance(readback, Moved):
                    readback, approach = readback.readback, readback.approach
                rig.moves += 1
                true = rig.true_position()
                if fut is not None:
                    f, fut = fut, None
                    finish(f)
                if isinstance(step, Action):
                    stamp = now_iso()
                    got = step.do(rig, p) or ActionDone()
                    true = rig.true_position()  # (where the action left the head)
                    record = make_record(got.commanded or p, readback if got.readback is None
                                         else got.readback, true, None, stamp)
                    record.extra = got.extra
                    record.approach = approach
                    recording.commit_point(record)
                    done: Future = Future()
                    done.set_result((record, None, None))
                    finish(done)
                    continue
                images, settle = _capture(rig, step, p)
                stamp = now_iso()
                fut = pool.submit(_process, recording, p, step, images, readback, true, stamp,
                                  procedure.running, approach, settle)
                if not pipeline or step.gate:
                    f, fut = fut, None
                    finish(f)
            if fut is not None:
                f, fut = fut, None
                finish(f)
        finally:
            if fut is not None:  # commit the point already captured, whatever happened
                with contextlib.suppress(Exception):
                    fut.result()


def _warm_imports() -> None:
    """Import now what the detection worker will need, so that no first-time import
    (hundreds of ms, holding the GIL) stalls the stage loop in the middle of a move."""
    import scipy.special  # noqa: F401  (calib.fit's handedness test)

    import calib.detect  # noqa: F401


def acquire(procedure: Procedure, open_rig: Callable[[], AbstractContextManager[Any]],
            recording: Recording | None, create: Callable[[], Recording],
            view: Any, on_point: Callable[[PointEvent], None] | None = None, *,
            resumed: bool, pipeline: bool = True,
            ) -> tuple[Recording, dict[str, float]]:
    """Open the rig, then (a new run) create the recording, and acquire its pending points.

    Parameters
    ----------
    procedure : Procedure
    open_rig : callable
        A context manager factory that opens the rig (:func:`calib.rig.open_rig`).
    recording : Recording or None
        The recording to continue; None: ``create()`` makes it once the rig is open (a
        run that fails to start leaves no folder).
    view : calib.live.View
    resumed : bool
        For the view's first line.

    Returns
    -------
    recording : Recording
    timing : dict
        ``wall_s`` (the acquisition, from the recording's creation), ``motion_s``,
        ``settle_s``, ``exposure_s``, ``motion_predicted``, ``accounted_s``, ``ratio`` =
        wall / accounted, ``render_s``, ``points`` (visited) and what ``prepare`` timed.

    Raises
    ------
    RecordingError
        A write failed (disk full, file size limit, permissions): the message says which
        file, why, and that nothing recorded is lost.
    BaseException
        Whatever else stopped the run, with notes: the machine's state (``way_out``) and
        the points kept with the command that continues.
    """
    from drivers.errors import StageError

    done = False
    try:
        with open_rig() as rig:
            try:
                if procedure.home:
                    rig.stage.home()
                if recording is None:
                    recording = create()
                t0 = time.perf_counter()
                extra = procedure.prepare(rig, recording) if procedure.prepare else {}
                pending = recording.pending()
                view.total = len(recording.plan)
                view.start(len(recording.records), resumed=resumed, folder=recording.folder)
                _warm_imports()
                run_points(rig, recording, pending, procedure, view, on_point,
                           pipeline=pipeline)
                if procedure.finish is not None:
                    procedure.finish(rig)
                wall = time.perf_counter() - t0
                acc = rig.accounted_s()
                render = rig.render_s()
            except BaseException as exc:
                if procedure.way_out is not None:
                    note = None
                    try:
                        note = procedure.way_out(rig, exc)
                    except Exception as again:  # noqa: BLE001 - the first error is the news
                        note = (f"the machine could not be made safe on the way out: "
                                f"{type(again).__name__}: {again}")
                    if note:
                        exc.add_note(note)
                raise
        done = True
    except OSError as exc:
        if recording is None:
            raise
        if isinstance(exc, CalibError | StageError):  # (a camera's or the port's: not a write)
            exc.add_note(kept_message(recording, procedure.name))
            raise
        new = RecordingError(write_failure(exc, recording, procedure.name))
        for note in getattr(exc, "__notes__", ()):  # (the way out's: the machine's state)
            new.add_note(note)
        raise new from None
    except BaseException as exc:
        if recording is not None:
            exc.add_note(kept_message(recording, procedure.name))
        raise
    finally:
        view.stop()
        if not done and recording is not None:
            with contextlib.suppress(Exception):
                recording.set_status("interrupted")
    total = acc["motion_s"] + acc["settle_s"] + acc["exposure_s"]
    return recording, {"wall_s": wall, **acc, "accounted_s": total,
                       "ratio": wall / total if total > 0 else math.nan,
                       "render_s": render, "points": float(len(pending)), **extra}


# =============================================================================== messages
def kept_message(recording: Recording, command: str = "calib session", *,
                 hint: str = "") -> str:
    """What a stopped run kept, and the command that continues it (after ``hint``)."""
    n, total = len(recording.records), len(recording.plan)
    cmd = f"{command} --resume {shlex.quote(str(recording.folder))}"
    kept = (f"no point was recorded yet in {recording.folder}" if n == 0 else
            f"{n} of {total} points are kept in {recording.folder}")
    return f"{kept}; {hint}continue with: {cmd}"


def write_failure(exc: OSError, recording: Recording, command: str = "calib session") -> str:
    """The message for a write that failed mid-run (disk full, file too large, ...)."""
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
            f"nothing recorded is lost: {kept_message(recording, command, hint=hint)}")

