"""The session folder: crash-safe recording of every point, and reading it back.

Layout (schema ``calib.session`` version 1)::

    <session>/
      session.json          metadata: schema, created, cell, camera, mount, config sha256,
                            status ("running" | "interrupted" | "complete"), the plan
      config.toml           the configuration used, byte for byte
      poses.csv             one row per image (see below), rewritten after every point
      images/p0007_f0.png   frame f of point 7 (8- or 16-bit grayscale PNG)
      points/p0007.json     the record of point 7 (see PointRecord), written last:
                            a point exists once its record exists
      calibration.json      the result (calib.calibration), when the session finished

``poses.csv`` has a header and the columns ``image,x,y,theta,point,frame,cmd_x,
cmd_y,cmd_theta``: image path relative to the folder, stage position read back after
the move (mm, degrees; ``theta`` empty without a θ axis), the point index and frame
number, and the commanded position. Only ``image,x,y`` (and optionally ``theta``) are
required to recalibrate a folder, so recordings from other tools import with a
three-column CSV; a ``point`` column groups frames of one point for averaging.

Every file is written atomically (a temporary file in the same folder, then
:func:`os.replace`), images first, then the point record, then ``poses.csv``:
killing the process at any instant leaves complete files only and loses at most
the point in progress. :meth:`Recording.open` reads the records back to resume.

A run holds the folder for its life (:class:`FolderLock`: ``.lock`` with the pid, under
``fcntl.flock``): a second run on the same folder (two ``--resume``) gets a
:class:`RecordingError`, while the lock of a killed run is released with its process and
never blocks ``--resume``.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import secrets
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from calib.errors import RecordingError
from calib.plan import PlannedPoint, plan_from_list, plan_to_list

__all__ = [
    "SESSION_SCHEMA",
    "SESSION_VERSION",
    "POSES_COLUMNS",
    "RECORDING_FILES",
    "RECORDING_DIRS",
    "FrameObs",
    "PointRecord",
    "PoseRow",
    "Recording",
    "FolderLock",
    "atomic_write_bytes",
    "describe_path",
    "atomic_write_text",
    "atomic_write_json",
    "json_text",
    "finite_json",
    "read_poses",
    "write_image",
    "now_iso",
    "pose_dict",
]

SESSION_SCHEMA = "calib.session"
SESSION_VERSION = 1
POINT_SCHEMA = "calib.point"
POINT_VERSION = 1
POSES_COLUMNS = ("image", "x", "y", "theta", "point", "frame", "cmd_x", "cmd_y", "cmd_theta")
#: A recording's own files and folders (a session's, a cell run's): no output is ever
#: written over them (:mod:`calib.output`); its results (calibration.json, reports) are not.
RECORDING_FILES = frozenset({"session.json", "config.toml", "poses.csv", ".lock",
                             "sim_world.json", "failed_points.json"})
RECORDING_DIRS = frozenset({"images", "points"})


def now_iso() -> str:
    """The current UTC time, ISO 8601 with seconds."""
    return datetime.now(UTC).isoformat(timespec="seconds")


# ------------------------------------------------------------------ atomic writes
def _open_temporary(p: Path) -> tuple[int, Path]:
    """Create a new temporary file beside ``p``: exclusive, unpredictable, no symlinks.

    ``O_CREAT | O_EXCL`` (never opens an existing file or follows a symlink planted at
    the name), ``O_NOFOLLOW`` where the platform has it, a random name
    (``.{name}.{16 hex}.tmp``), and mode 0o666 minus the umask like any new file.
    """
    flags = (os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
             | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0))
    for _ in range(100):
        tmp = p.with_name(f".{p.name}.{secrets.token_hex(8)}.tmp")
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"{p.parent}: cannot create a temporary file for {p.name}")


def describe_path(mode: int) -> str:
    """What a file of this ``st_mode`` is, for a message ("a named pipe (FIFO)")."""
    import stat

    for test, what in ((stat.S_ISDIR, "a folder"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a named pipe (FIFO)"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISREG, "a regular file")):
        if test(mode):
            return what
    return "not a regular file"


def atomic_write_bytes(path: str | Path, data: bytes, *, fsync: bool = False) -> None:
    """Write ``data`` to ``path`` atomically (temporary file + :func:`os.replace`).

    Readers see the old file or the new one, never a partial one, even when the
    writer is killed. The temporary file is created exclusively under an
    unpredictable name in the target's folder, never through a symlink.
    ``fsync`` also survives a power cut (slower): the data are flushed to disk
    before the rename.
    """
    p = Path(path)
    fd, tmp = _open_temporary(p)
    try:
        with open(fd, "wb", closefd=True) as fh:
            fh.write(data)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError) and exc.filename is None:
            exc.filename = str(p)  # a failed write() names no file: name the one meant
        raise


def atomic_write_text(path: str | Path, text: str, **kw: Any) -> None:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"), **kw)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def finite_json(o: Any) -> Any:
    """Replace NaN/inf by None recursively (JSON has no NaN)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: finite_json(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [finite_json(v) for v in o]
    if isinstance(o, np.ndarray):
        return finite_json(o.tolist())
    if isinstance(o, np.generic):
        return finite_json(o.item())
    return o


def json_text(obj: Any) -> str:
    """The JSON text every file of ours is written with (NaN as null, numpy converted)."""
    return json.dumps(finite_json(obj), indent=1, default=_json_default, allow_nan=False) + "\n"


def atomic_write_json(path: str | Path, obj: Any, **kw: Any) -> None:
    """Write JSON atomically (NaN written as null, numpy converted)."""
    atomic_write_text(path, json_text(obj), **kw)


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Encode an image as PNG and write it atomically."""
    import cv2

    ok, buf = cv2.imencode(".png", image)
    if not ok:  # pragma: no cover - encoding a valid array does not fail
        raise RecordingError(f"{path}: cannot encode image of shape {image.shape}")
    atomic_write_bytes(path, buf.tobytes())


# ------------------------------------------------------------------ records
@dataclass
class FrameObs:
    """The detection in one frame.

    Attributes
    ----------
    image : str
        Path relative to the session folder.
    ok : bool
        The mark was found (exactly once, with the expected id).
    error : str or None
        Why not (``NoMarkError: ...``).
    center : list of float or None
        Detected centre (u, v), px (undistorted when intrinsics are configured).
    corners : list of list of float or None
        The four corners, shape (4, 2), px, in the detector's documented order.
    side_px : float or None
        Mean side length of the detected square, px.
    decision_margin, sharpness : float or None
        Detector quality figures.
    """

    image: str
    ok: bool
    error: str | None = None
    center: list[float] | None = None
    corners: list[list[float]] | None = None
    side_px: float | None = None
    decision_margin: float | None = None
    sharpness: float | None = None


@dataclass
class PointRecord:
    """Everything recorded for one point (``points/pNNNN.json``).

    Attributes
    ----------
    index, kind : int, str
        Point index in the plan; ``grid`` or ``theta``.
    commanded : dict
        ``{"x", "y", "theta"}`` sent to the stage (mm, deg; theta may be None).
    readback : dict
        The position the controller reported after the move and settle.
    true : dict or None
        Simulated cells only: where the stage really was (differs with lost steps).
    frames : list of FrameObs
        One per image.
    center : list of float or None
        Mean detected centre over the frames where the mark was found, px.
    scatter_px : list of float or None
        Per-axis standard deviation of the centre over those frames, px.
    n_ok : int
        Frames where the mark was found.
    time : str
        ISO 8601 UTC time of the capture.
    extra : dict or None
        What an action step recorded besides its position (a pick's attempts and the nozzle
        offset it found, a vacuum reading); absent from the file when None.
    approach : dict or None
        ``{"x", "y", "theta"}``: the direction of the last move along each axis onto the
        point (+1 increasing, -1 decreasing, 0 unknown): the side its backlash was taken
        up from (:mod:`calib.approach`); absent when None (recordings before it).
    settle : dict or None
        How the point waited for the stage to settle: ``{"how": "fixed" | "sight" |
        "fallback", "s": seconds after the move beyond the point's own exposure (fixed: the
        settle time; by sight: the frames watched before and locating the mark in each),
        "frames": frames looked at}`` (:mod:`calib.settle`); absent when None.
    """

    index: int
    kind: str
    commanded: dict[str, float | None]
    readback: dict[str, float | None]
    frames: list[FrameObs] = field(default_factory=list)
    true: dict[str, float | None] | None = None
    center: list[float] | None = None
    scatter_px: list[float] | None = None
    n_ok: int = 0
    time: str = ""
    extra: dict[str, Any] | None = None
    approach: dict[str, int] | None = None
    settle: dict[str, Any] | None = None

    @property
    def images(self) -> list[str]:
        """Image paths of the frames, relative to the session folder."""
        return [f.image for f in self.frames]

    @property
    def ok(self) -> bool:
        """The mark was found in at least one frame."""
        return self.n_ok > 0 and self.center is not None

    def to_dict(self) -> dict[str, Any]:
        """JSON form, with the schema tag."""
        d = asdict(self)
        for k in ("extra", "approach", "settle"):
            if d[k] is None:
                del d[k]
        return {"schema": POINT_SCHEMA, "schema_version": POINT_VERSION, **d}

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, where: str = "record") -> PointRecord:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        RecordingError
            Wrong schema or missing fields (the message names ``where``).
        """
        if d.get("schema") != POINT_SCHEMA:
            raise RecordingError(f"{where}: not a point record (schema {d.get('schema')!r})")
        try:
            frames = [FrameObs(**f) for f in d.get("frames", [])]
            return cls(
                index=int(d["index"]), kind=str(d["kind"]), commanded=dict(d["commanded"]),
                readback=dict(d["readback"]), frames=frames, true=d.get("true"),
                center=d.get("center"), scatter_px=d.get("scatter_px"),
                n_ok=int(d.get("n_ok", 0)), time=str(d.get("time", "")),
                extra=None if d.get("extra") is None else dict(d["extra"]),
                approach=None if d.get("approach") is None else {
                    str(k): int(v) for k, v in dict(d["approach"]).items()},
                settle=None if d.get("settle") is None else dict(d["settle"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordingError(f"{where}: malformed point record ({exc!r})") from None


def _fmt(v: float | None) -> str:
    return "" if v is None else repr(float(v))


def pose_dict(p: Any) -> dict[str, float | None]:
    """A stage pose as a point record stores it: ``{"x", "y", "theta"}`` (mm, mm, deg), and
    ``"z"`` (mm, the nozzle's height) when the pose has one.

    ``p`` is a position object with ``x``, ``y`` (and optionally ``theta``, ``z``), an
    ``(x, y[, theta[, z]])`` sequence, or None (every field None).
    """
    if p is None:
        return {"x": None, "y": None, "theta": None}
    if isinstance(p, tuple | list):
        x, y, th, z = (list(p) + [None, None])[:4]
    else:
        x, y, th, z = p.x, p.y, getattr(p, "theta", None), getattr(p, "z", None)
    out = {"x": float(x), "y": float(y), "theta": None if th is None else float(th)}
    if z is not None:
        out["z"] = float(z)
    return out


def poses_csv_text(records: Sequence[PointRecord]) -> str:
    """``poses.csv`` content for the given records (one row per frame)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(POSES_COLUMNS)
    for r in sorted(records, key=lambda r: r.index):
        for j, fr in enumerate(r.frames):
            w.writerow([
                fr.image, _fmt(r.readback["x"]), _fmt(r.readback["y"]),
                _fmt(r.readback.get("theta")), r.index, j, _fmt(r.commanded["x"]),
                _fmt(r.commanded["y"]), _fmt(r.commanded.get("theta")),
            ])
    return buf.getvalue()


# ------------------------------------------------------------------ the folder
class FolderLock:
    """Exclusive hold of a session folder by one run (POSIX ``flock``; a no-op elsewhere).

    The lock is the kernel's, on ``<folder>/.lock`` (which holds the pid, for the message):
    it ends with the process, so a lock file left behind by a killed run is no obstacle.
    """

    NAME = ".lock"

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder) / self.NAME
        self._file: Any = None

    def acquire(self) -> None:
        """Take the lock, or raise :class:`RecordingError` naming the run that holds it."""
        try:
            import fcntl
        except ImportError:  # (Windows: no advisory locks here)
            return
        try:
            f = open(self.path, "a+", encoding="ascii")  # noqa: SIM115 - held while running
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot create the session lock: "
                                 f"{exc.strerror or exc}") from None
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            f.close()
            raise RecordingError(
                f"{self.path.parent}: the session folder is in use by another run "
                f"(pid {holder}); wait for it to end, or stop it, before resuming"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        self._file = f

    @classmethod
    def holder(cls, folder: str | Path) -> str | None:
        """The pid of the run that holds ``folder`` now (``"unknown"`` when it wrote none),
        or None when no run holds it. Only looks: takes nothing, writes nothing."""
        try:
            import fcntl
        except ImportError:  # (Windows: no advisory locks here)
            return None
        try:
            f = open(Path(folder) / cls.NAME, encoding="ascii")  # noqa: SIM115
        except OSError:
            return None
        with f:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
            except OSError:
                return f.read().strip() or "unknown"
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)
            return None

    def release(self) -> None:
        """Give the folder up (idempotent)."""
        f, self._file = self._file, None
        if f is not None:
            with contextlib.suppress(OSError):
                f.close()  # (closing the file drops the flock)


class Recording:
    """A session folder being written (or resumed).

    Use :meth:`create` for a new session and :meth:`open` to resume one; then
    :meth:`write_point` for each point as it is taken.
    """

    def __init__(self, folder: Path, meta: dict[str, Any], plan: list[PlannedPoint],
                 records: dict[int, PointRecord], *, fsync: bool = False) -> None:
        self.folder = folder
        self.meta = meta
        self.plan = plan
        self.records = records
        self.fsync = fsync
        self._lock: FolderLock | None = None

    def close(self) -> None:
        """End the run's hold of the folder (also done by a final :meth:`set_status`)."""
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __del__(self) -> None:
        self.close()

    # -------------------------------------------------------------- paths
    @property
    def images_dir(self) -> Path:
        return self.folder / "images"

    @property
    def points_dir(self) -> Path:
        return self.folder / "points"

    @staticmethod
    def image_name(index: int, frame: int) -> str:
        """Relative path of frame ``frame`` of point ``index``."""
        return f"images/p{index:04d}_f{frame}.png"

    # -------------------------------------------------------------- create / open
    @classmethod
    def create(cls, folder: str | Path, *, config_text: str, plan: list[PlannedPoint],
               meta: dict[str, Any], fsync: bool = False) -> Recording:
        """Start a new session folder, held by this run (see :class:`FolderLock`).

        Raises
        ------
        RecordingError
            The folder exists and is not empty (a session is never overwritten), or
            another run holds it.
        """
        f = Path(folder)
        cls.check_new(f)
        full = {
            "schema": SESSION_SCHEMA, "schema_version": SESSION_VERSION, "created": now_iso(),
            "status": "running", **meta, "plan": plan_to_list(plan),
        }
        try:
            (f / "images").mkdir(parents=True, exist_ok=True)
            (f / "points").mkdir(exist_ok=True)
        except OSError as exc:
            raise RecordingError(f"{f}: cannot create the session folder: "
                                 f"{exc.strerror or exc} ({exc.filename or f})") from None
        lock = FolderLock(f)
        lock.acquire()  # (two runs racing for one new folder: the second stops here)
        try:
            atomic_write_text(f / "config.toml", config_text)
            atomic_write_json(f / "session.json", full)
            atomic_write_text(f / "poses.csv", poses_csv_text([]))
        except OSError as exc:
            lock.release()
            raise RecordingError(f"{f}: cannot create the session folder: "
                                 f"{exc.strerror or exc} ({exc.filename or f})") from None
        rec = cls(f, full, plan, {}, fsync=fsync)
        rec._lock = lock
        return rec

    @staticmethod
    def check_new(folder: str | Path) -> None:
        """Raise unless :meth:`create` may use ``folder`` (absent, or an empty folder).

        Raises
        ------
        RecordingError
            It is a file, or a folder that is not empty (a session is never overwritten).
        """
        f = Path(folder)
        if os.fspath(folder) in ("-", "/dev/stdout"):
            raise RecordingError(f"{f}: a session is recorded into a new (or empty) folder, "
                                 "not onto standard output: choose a folder for --out")
        if f.exists() and not f.is_dir():
            what = describe_path(f.stat().st_mode)
            raise RecordingError(
                f"{f}: is {'a file' if what == 'a regular file' else what}, not a folder; a "
                "session is recorded into a new (or empty) folder: choose another --out"
            )
        if f.exists() and any(f.iterdir()):
            raise RecordingError(
                f"{f}: folder exists and is not empty; a session is never overwritten "
                "(choose another --out, or --resume it)"
            )

    @classmethod
    def open(cls, folder: str | Path, *, fsync: bool = False, lock: bool = False) -> Recording:
        """Open an existing session folder (to resume it or read it).

        With ``lock=True`` (a run that will write: ``--resume``) the folder is held for the
        run (see :class:`FolderLock`) before anything in it is touched.

        Raises
        ------
        RecordingError
            Not a session folder, unsupported version, a malformed record, or (with
            ``lock``) another run holds it.
        """
        f = Path(folder)
        sj = f / "session.json"
        if not sj.is_file():
            raise RecordingError(f"{f}: not a session folder (no session.json)")
        try:
            meta = json.loads(sj.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise RecordingError(f"{sj}: invalid JSON at line {exc.lineno}: {exc.msg}") from None
        except RecursionError:
            raise RecordingError(f"{sj}: invalid JSON: nested too deeply") from None
        if meta.get("schema") != SESSION_SCHEMA:
            raise RecordingError(f"{sj}: not a calib session (schema {meta.get('schema')!r})")
        if meta.get("schema_version") != SESSION_VERSION:
            raise RecordingError(f"{sj}: unsupported session version "
                                 f"{meta.get('schema_version')!r} (expected {SESSION_VERSION})")
        plan = plan_from_list(meta.get("plan", []), where=str(sj))
        held = FolderLock(f) if lock else None
        if held is not None:
            held.acquire()  # (before removing temporary files another run may be writing)
        for d in (f, f / "images", f / "points"):  # leftovers of writes cut short by a kill
            for tmp in d.glob(".*.tmp"):
                with contextlib.suppress(OSError):
                    tmp.unlink()
        records: dict[int, PointRecord] = {}
        for p in sorted((f / "points").glob("p*.json")):
            try:
                d = json.loads(p.read_text(encoding="utf-8"))
            except json.JSONDecodeError as exc:
                raise RecordingError(f"{p}: invalid JSON at line {exc.lineno}: "
                                     f"{exc.msg}") from None
            except RecursionError:
                raise RecordingError(f"{p}: invalid JSON: nested too deeply") from None
            r = PointRecord.from_dict(d, where=str(p))
            records[r.index] = r
        rec = cls(f, meta, plan, records, fsync=fsync)
        rec._lock = held
        # a kill between a record and poses.csv leaves poses.csv one point behind
        atomic_write_text(f / "poses.csv", poses_csv_text(list(records.values())))
        return rec

    # -------------------------------------------------------------- writing
    def pending(self) -> list[PlannedPoint]:
        """Planned points without a record, in plan order."""
        return [p for p in self.plan if p.index not in self.records]

    def write_images(self, index: int, images: Sequence[np.ndarray]) -> list[str]:
        """Write a point's frames (atomically, one by one); returns their relative paths."""
        names = []
        for j, img in enumerate(images):
            name = self.image_name(index, j)
            write_image(self.folder / name, img)
            names.append(name)
        return names

    def commit_point(self, record: PointRecord) -> None:
        """Write the point's record, then poses.csv. The point counts from here on."""
        atomic_write_json(self.points_dir / f"p{record.index:04d}.json", record.to_dict(),
                          fsync=self.fsync)
        self.records[record.index] = record
        atomic_write_text(self.folder / "poses.csv", poses_csv_text(list(self.records.values())),
                          fsync=self.fsync)

    def set_plan(self, plan: list[PlannedPoint], **extra: Any) -> None:
        """Store the plan once it is known (a whole-field session plans it from its
        first moves, after the folder exists); ``extra`` keys go to ``session.json`` too.

        Raises
        ------
        RecordingError
            Points are already recorded against another plan.
        """
        if self.records:
            raise RecordingError(f"{self.folder}: {len(self.records)} points are recorded; "
                                 "the plan cannot change under them")
        self.plan = list(plan)
        self.meta = {**self.meta, **extra, "plan": plan_to_list(self.plan), "updated": now_iso()}
        atomic_write_json(self.folder / "session.json", self.meta)

    def set_status(self, status: str, **extra: Any) -> None:
        """Update ``session.json``'s status (``running``, ``interrupted``, ``complete``).

        ``interrupted`` and ``complete`` end the run: the folder is released."""
        self.meta = {**self.meta, "status": status, "updated": now_iso(), **extra}
        try:
            atomic_write_json(self.folder / "session.json", self.meta)
        finally:
            if status in ("interrupted", "complete"):
                self.close()


# ------------------------------------------------------------------ reading poses.csv
@dataclass(frozen=True)
class PoseRow:
    """One row of ``poses.csv``.

    Attributes
    ----------
    image : str
        Path relative to the CSV's folder.
    x, y : float
        Stage position at capture, mm.
    theta : float or None
        Stage θ at capture, degrees.
    point : int or None
        Point index (frames of one point share it).
    line : int
        Line number in the file (for messages).
    """

    image: str
    x: float
    y: float
    theta: float | None
    point: int | None
    line: int


def read_poses(path: str | Path) -> list[PoseRow]:
    """Read a ``poses.csv``.

    Parameters
    ----------
    path : str or Path
        The CSV file; needs a header with at least ``image``, ``x`` and ``y``.

    Returns
    -------
    list of PoseRow

    Raises
    ------
    RecordingError
        Missing file or columns, or a value that is not a number; the message
        names the file, line and column.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise RecordingError(f"{p}: not found (a recording needs poses.csv with columns "
                             "image,x,y[,theta])") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{p}: cannot read: {exc}") from None
    reader = csv.reader(io.StringIO(text))
    try:
        header = next(reader)
    except StopIteration:
        raise RecordingError(f"{p}: empty file (expected a header image,x,y[,theta])") from None
    cols = [h.strip().lower() for h in header]
    missing = [c for c in ("image", "x", "y") if c not in cols]
    if missing:
        raise RecordingError(f"{p}:1: header lacks column(s) {', '.join(missing)} "
                             f"(got {', '.join(header)}; expected image,x,y[,theta])")
    dup = [c for c in ("image", "x", "y", "theta", "point") if cols.count(c) > 1]
    if dup:
        raise RecordingError(f"{p}:1: column(s) {', '.join(dup)} appear more than once in the "
                             f"header ({', '.join(header)}): which one is meant is ambiguous")
    idx = {c: cols.index(c) for c in ("image", "x", "y", "theta", "point") if c in cols}
    rows: list[PoseRow] = []
    for lineno, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(cols):
            raise RecordingError(f"{p}:{lineno}: expected {len(cols)} columns "
                                 f"({','.join(cols)}), got {len(row)}")

        def num(col: str, *, optional: bool = False, integer: bool = False,
                row: list[str] = row, lineno: int = lineno) -> Any:
            if col not in idx:
                return None
            s = row[idx[col]].strip()
            if s == "" and optional:
                return None
            try:
                v = int(s) if integer else float(s)
            except ValueError:
                kind = "an integer" if integer else "a number"
                raise RecordingError(f"{p}:{lineno}: column '{col}': expected {kind}, "
                                     f"got {s!r}") from None
            if not integer and not math.isfinite(v):
                raise RecordingError(f"{p}:{lineno}: column '{col}': expected a finite "
                                     f"number, got {s!r}")
            return v

        image = row[idx["image"]].strip()
        if not image:
            raise RecordingError(f"{p}:{lineno}: column 'image': empty file name")
        rows.append(PoseRow(image, num("x"), num("y"), num("theta", optional=True),
                            num("point", optional=True, integer=True), lineno))
    if not rows:
        raise RecordingError(f"{p}: no data rows")
    return rows
