"""Drift checks: does a stored calibration still hold?

``calib check`` visits a few stage positions spread over the field of view,
measures where the mark is seen, and compares with what the stored calibration
predicts. The core is pure functions on arrays (:func:`check_positions`,
:func:`drift_vectors`, :func:`evaluate_drift`); the history of checks is an
append-only JSON Lines file beside the calibration (:func:`append_history`,
:func:`read_history`) so the report can plot drift over time.

Drift of a point, in stage mm::

    d = T(uv) - t(s)

with ``T`` the stored ``stage_T_pixel`` (or ``head_T_pixel``), ``uv`` the mark's
measured pixel position and ``t(s)`` the fit target of the stage position ``s``
read back after the move (``s`` for a fixed camera, ``M - s`` for a camera on the
stage, see :func:`calib.mount.fit_targets`). For a fixed camera ``d`` is where the
calibration says the mark is minus where the stage says it is; for a camera on
the stage it is where the calibration puts the fixed mark minus where it is.
A bumped camera shows up as a common offset of every ``d`` (``mean_mm``); lost
steps or a changed scale as differences between points.

History file (``drift_history.jsonl``, one JSON object per line, schema
``calib.drift`` version 1): ``time``, ``calibration`` (file), ``calibration_created``,
``config_file``, ``config_sha256``, ``tolerance_mm``, ``n_points``, ``points``
(``stage``, ``pixel``, ``predicted``, ``drift_mm`` [dx, dy], ``drift_norm_mm``,
``sigma_mm``), ``mean_mm`` [dx, dy], ``rms_mm``, ``max_mm``, ``passed``. Each
check is appended with one ``write`` of one whole line (``O_APPEND``, then fsync):
a crash can at worst leave a partial *last* line, which :func:`read_history`
skips; earlier lines are never rewritten.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import mount as _mount
from calib.errors import InvalidInputError, RecordingError
from calib.transform import Transform2D, as_xy

__all__ = [
    "HISTORY_NAME",
    "HISTORY_SCHEMA",
    "HISTORY_VERSION",
    "DriftResult",
    "spread_points",
    "check_positions",
    "drift_vectors",
    "evaluate_drift",
    "history_path",
    "append_history",
    "check_history_writable",
    "read_history",
    "history_arrays",
    "CheckOutcome",
    "resolve_check_config",
    "run_check",
]

HISTORY_NAME = "drift_history.jsonl"
HISTORY_SCHEMA = "calib.drift"
HISTORY_VERSION = 1
FloatArray = NDArray[np.float64]


# ------------------------------------------------------------------ planning
def spread_points(candidates: ArrayLike, n: int) -> NDArray[np.intp]:
    """Pick ``n`` of the candidates spread out: the most central, then farthest-first.

    Parameters
    ----------
    candidates : array_like, shape (M, 2)
    n : int
        How many (at most M are returned).

    Returns
    -------
    ndarray of int, shape (min(n, M),)
        Indices into ``candidates``, in visiting order. Deterministic: ties go to
        the lower index.
    """
    c, _ = as_xy(candidates, "candidate positions")
    if n < 1:
        raise InvalidInputError(f"number of check points must be ≥ 1, got {n}")
    centre = c.mean(axis=0)
    first = int(np.argmin(np.linalg.norm(c - centre, axis=1)))
    chosen = [first]
    dmin = np.linalg.norm(c - c[first], axis=1)
    dsum = dmin.copy()
    tie = 1e-9 * max(float(np.ptp(c, axis=0).max()), 1e-12)
    while len(chosen) < min(n, len(c)):
        best = float(dmin.max())
        if best <= 0:
            break  # only duplicates left
        # farthest from the chosen ones; among ties, farthest from all of them together
        # (so the third point of three is the opposite corner, not a neighbour)
        nxt = int(np.argmax(np.where(dmin >= best - tie, dsum, -np.inf)))
        chosen.append(nxt)
        d = np.linalg.norm(c - c[nxt], axis=1)
        dmin = np.minimum(dmin, d)
        dsum = dsum + d
    return np.asarray(chosen, dtype=np.intp)


def check_positions(
    transform: Transform2D,
    mode: str,
    n: int,
    *,
    recorded_stage: ArrayLike | None = None,
    image_size: tuple[int, int] | None = None,
    fixed_mark_xy: ArrayLike = (0.0, 0.0),
    margin: float = 0.25,
) -> FloatArray:
    """Stage positions (mm) for a drift check, spread over the field of view.

    When the calibration recorded its grid points (``recorded_stage``), the check
    revisits ``n`` of them chosen by :func:`spread_points`: positions known to be
    inside the limits with the whole mark in view. Otherwise it plans a 3×3 grid
    of pixel positions inside ``margin`` of the image border and maps them to
    the stage position that puts the mark there.

    Parameters
    ----------
    transform : Transform2D
        The stored ``stage_T_pixel`` / ``head_T_pixel``.
    mode : {"fixed_camera", "camera_on_stage"}
    n : int
        Number of positions (≥ 1).
    recorded_stage : array_like, shape (M, 2), optional
        Stage positions of the calibration's grid points.
    image_size : (int, int), optional
        (width, height); needed without ``recorded_stage``.
    fixed_mark_xy : array_like, shape (2,)
        camera_on_stage: where the mark is fixed.
    margin : float
        Fraction of the image kept free at each border (planned positions only).

    Returns
    -------
    ndarray, shape (min(n, available), 2)

    Raises
    ------
    InvalidInputError
        ``n`` < 1, or neither recorded positions nor the image size are known.
    """
    if n < 1:
        raise InvalidInputError(f"--points: expected at least 1 check point, got {n}")
    if recorded_stage is not None and len(np.atleast_2d(recorded_stage)) > 0:
        rec, _ = as_xy(recorded_stage, "recorded stage positions")
        return rec[spread_points(rec, n)]
    if image_size is None:
        raise InvalidInputError("cannot plan check positions: the calibration has neither "
                                "recorded points nor camera.image_size")
    w, h = image_size
    f = np.array([margin, 0.5, 1.0 - margin])
    uu, vv = np.meshgrid(f * (w - 1), f * (h - 1))
    uv = np.column_stack([uu.ravel(), vv.ravel()])
    target = transform.apply(uv[spread_points(uv, n)])
    if mode == "fixed_camera":
        return target
    return np.asarray(fixed_mark_xy, dtype=float).reshape(2) - target


# ------------------------------------------------------------------ evaluation
def drift_vectors(
    transform: Transform2D, mode: str, pixel: ArrayLike, stage: ArrayLike,
    fixed_mark_xy: ArrayLike = (0.0, 0.0),
) -> FloatArray:
    """Drift of each point: predicted minus actual fit target, mm (see module doc).

    Parameters
    ----------
    transform : Transform2D
        Stored ``stage_T_pixel`` / ``head_T_pixel``.
    mode : {"fixed_camera", "camera_on_stage"}
    pixel : array_like, shape (N, 2)
        Measured mark centres, px.
    stage : array_like, shape (N, 2)
        Stage positions read back at capture, mm.
    fixed_mark_xy : array_like, shape (2,)

    Returns
    -------
    ndarray, shape (N, 2)
    """
    uv, _ = as_xy(pixel, "measured pixel positions")
    s, _ = as_xy(stage, "stage positions")
    if len(uv) != len(s):
        raise InvalidInputError(f"{len(uv)} pixel positions but {len(s)} stage positions")
    return transform.apply(uv) - _mount.fit_targets(mode, s, fixed_mark_xy)


@dataclass(frozen=True)
class DriftResult:
    """The outcome of one drift check.

    Attributes
    ----------
    drift_mm : ndarray, shape (N, 2)
        Per-point drift vectors (predicted - actual), mm.
    norms_mm : ndarray, shape (N,)
    mean_mm : ndarray, shape (2,)
        Common offset (a moved camera shows up here).
    rms_mm, max_mm : float
    tolerance_mm : float
    sigma_mm : ndarray, shape (N,)
        The calibration's own predicted 1σ at each point (NaN if unknown): drift
        well inside a few σ is noise, not drift.
    passed : bool
        ``max_mm <= tolerance_mm``.
    """

    drift_mm: FloatArray
    norms_mm: FloatArray
    mean_mm: FloatArray
    rms_mm: float
    max_mm: float
    tolerance_mm: float
    sigma_mm: FloatArray
    passed: bool


def evaluate_drift(drift_mm: ArrayLike, tolerance_mm: float,
                   sigma_mm: ArrayLike | None = None) -> DriftResult:
    """Summarise drift vectors against a tolerance.

    The check fails when any point drifts more than ``tolerance_mm`` (the worst
    point counts: one bad corner of the field is a bad calibration there).

    Parameters
    ----------
    drift_mm : array_like, shape (N, 2)
    tolerance_mm : float
        ``tolerances.drift_mm`` (> 0).
    sigma_mm : array_like, shape (N,), optional

    Raises
    ------
    InvalidInputError
        No points, non-finite drift, or a tolerance ≤ 0.
    """
    d, _ = as_xy(drift_mm, "drift vectors")
    if len(d) == 0:
        raise InvalidInputError("no drift measurements (every check point failed)")
    if not (math.isfinite(tolerance_mm) and tolerance_mm > 0):
        raise InvalidInputError(f"drift tolerance must be > 0 mm, got {tolerance_mm!r}")
    norms = np.linalg.norm(d, axis=1)
    sig = (np.full(len(d), np.nan) if sigma_mm is None
           else np.asarray(sigma_mm, dtype=float).reshape(len(d)))
    mx = float(norms.max())
    return DriftResult(d, norms, d.mean(axis=0), float(np.sqrt(np.mean(norms**2))), mx,
                       float(tolerance_mm), sig, bool(mx <= tolerance_mm))


# ------------------------------------------------------------------ history
def history_path(calibration_file: str | Path) -> Path:
    """The history file beside a calibration (``drift_history.jsonl``)."""
    p = Path(calibration_file)
    folder = p if p.is_dir() else p.parent
    return folder / HISTORY_NAME


def _clean(o: Any) -> Any:
    if isinstance(o, float | np.floating):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, np.ndarray):
        return _clean(o.tolist())
    if isinstance(o, np.integer | np.bool_):
        return o.item()
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    if isinstance(o, Path):
        return str(o)
    return o


def append_history(path: str | Path, entry: dict[str, Any], *, fsync: bool = True) -> None:
    """Append one check to the history file (created if absent).

    The entry becomes one line, written with a single ``os.write`` on a file
    opened with ``O_APPEND``, then fsync'd: concurrent appends do not interleave
    and a crash never touches earlier lines. If the file ends in a partial line
    (a previous crash), a newline is written first so the new entry stays whole.

    Raises
    ------
    RecordingError
        The file cannot be written (names it).
    """
    p = Path(path)
    line = json.dumps({"schema": HISTORY_SCHEMA, "schema_version": HISTORY_VERSION,
                       **_clean(entry)},
                      allow_nan=False, ensure_ascii=False, separators=(",", ":"))
    data = (line + "\n").encode("utf-8")
    try:
        fd = os.open(p, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    except OSError as exc:
        raise RecordingError(f"{p}: cannot open the drift history for appending: {exc}") from None
    try:
        size = os.fstat(fd).st_size
        if size:
            with open(p, "rb") as fh:
                fh.seek(size - 1)
                if fh.read(1) != b"\n":
                    data = b"\n" + data
        n = os.write(fd, data)
        if n != len(data):
            raise RecordingError(f"{p}: short write to the drift history ({n} of "
                                 f"{len(data)} bytes)")
        if fsync:
            os.fsync(fd)
    except OSError as exc:
        raise RecordingError(f"{p}: cannot append to the drift history: {exc}") from None
    finally:
        os.close(fd)


def check_history_writable(path: str | Path) -> None:
    """Raise unless a check can be appended to the history file (run before moving).

    Opens it for appending, as :func:`append_history` will, and closes it without
    writing; a file this created is removed again.

    Raises
    ------
    RecordingError
        Naming the file and why (read-only folder or file system, a folder in its place),
        and ``--no-history``.
    """
    p = Path(path)
    existed = p.exists()
    try:
        fd = os.open(p, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    except OSError as exc:
        raise RecordingError(
            f"{p}: the check could not be recorded in the drift history ({exc.strerror or exc});"
            " nothing has moved. Make the folder writable, or pass --no-history to check "
            "without recording it") from None
    os.close(fd)
    if not existed:
        with contextlib.suppress(OSError):
            p.unlink()


def read_history(path: str | Path) -> tuple[list[dict[str, Any]], list[int]]:
    """Read a drift history file.

    Returns
    -------
    entries : list of dict
        The checks in file order (lines of another schema are skipped).
    bad_lines : list of int
        Line numbers (1-based) that are not valid JSON objects (e.g. a last line
        cut short by a crash), or checks whose ``time`` is not an ISO 8601 time,
        whose ``max_mm``, ``rms_mm``, ``tolerance_mm`` are not numbers (or null),
        ``mean_mm`` not two of them, or ``passed`` not a boolean. They are
        skipped, never fatal.

    Raises
    ------
    RecordingError
        The file exists but cannot be read.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        return [], []
    except OSError as exc:
        raise RecordingError(f"{p}: cannot read the drift history: {exc}") from None
    entries: list[dict[str, Any]] = []
    bad: list[int] = []
    for i, line in enumerate(raw.split(b"\n"), start=1):
        if not line.strip():
            continue
        try:
            d = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
            bad.append(i)
            continue
        if not isinstance(d, dict):
            bad.append(i)
            continue
        if d.get("schema") != HISTORY_SCHEMA:
            continue
        if not _entry_ok(d):
            bad.append(i)
            continue
        entries.append(d)
    return entries, bad


def _is_num(v: Any) -> bool:
    return v is None or (isinstance(v, int | float) and not isinstance(v, bool))


def _entry_ok(d: dict[str, Any]) -> bool:
    """A history entry with the fields the report plots of the right types."""
    from datetime import datetime

    try:
        datetime.fromisoformat(d["time"])
    except (KeyError, TypeError, ValueError):
        return False
    m = d.get("mean_mm")
    if m is not None and not (isinstance(m, list) and len(m) == 2 and all(map(_is_num, m))):
        return False
    return (all(_is_num(d.get(k)) for k in ("max_mm", "rms_mm", "tolerance_mm"))
            and isinstance(d.get("passed"), bool))


def history_arrays(entries: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Columns of a history for plotting: ``time`` (datetime), ``max_mm``, ``rms_mm``,
    ``mean_mm`` (N, 2), ``tolerance_mm``, ``passed``. Entries without a readable time
    are left out."""
    from datetime import UTC, datetime

    rows = []
    for e in entries:
        try:
            t = datetime.fromisoformat(str(e["time"]))
        except (KeyError, ValueError):
            continue
        if t.tzinfo is None:  # a hand-written time without an offset: UTC, like ours
            t = t.replace(tzinfo=UTC)
        m = e.get("mean_mm")
        if not isinstance(m, list | tuple) or len(m) != 2:
            m = [math.nan, math.nan]
        rows.append((t, _f(e.get("max_mm")), _f(e.get("rms_mm")), _f(m[0]), _f(m[1]),
                     _f(e.get("tolerance_mm")), bool(e.get("passed"))))
    return {
        "time": [r[0] for r in rows],
        "max_mm": np.array([r[1] for r in rows]),
        "rms_mm": np.array([r[2] for r in rows]),
        "mean_mm": np.array([[r[3], r[4]] for r in rows]).reshape(-1, 2),
        "tolerance_mm": np.array([r[5] for r in rows]),
        "passed": np.array([r[6] for r in rows], dtype=bool),
    }


def _f(v: Any) -> float:
    try:
        return float(v) if v is not None else math.nan
    except (TypeError, ValueError):
        return math.nan


# ------------------------------------------------------------------ the check on a cell
@dataclass
class CheckOutcome:
    """What :func:`run_check` measured.

    Attributes
    ----------
    result : DriftResult or None
        None when the mark was found at no check position.
    entry : dict
        The history line (see the module docstring).
    missing : list of dict
        Positions where no usable mark was found (``stage``, ``reason``): they fail
        the check.
    history_file : Path or None
        Where the entry was appended.
    history_error : str or None
        Why the entry could not be appended after all (the file became unwritable
        during the check: a full disk): the measurement stands, the record is missing.
    """

    result: DriftResult | None
    entry: dict[str, Any]
    missing: list[dict[str, Any]]
    history_file: Path | None
    history_error: str | None = None

    @property
    def passed(self) -> bool:
        """Every position measured and within tolerance."""
        return self.result is not None and self.result.passed and not self.missing


def resolve_check_config(calibration: Any, config: str | Path | None = None) -> Any:
    """The cell configuration for a check of ``calibration``.

    ``config`` if given; else the file the calibration was made with
    (``cell.config_file``) when it still exists; else ``config.toml`` beside the
    calibration (a session folder); else the packaged default.

    Raises
    ------
    ConfigError
        The chosen file is invalid, or its mount mode differs from the calibration's.
    """
    from calib.config import default_config_path, load_config, parse_config
    from calib.errors import ConfigError

    if config is not None:
        cfg = load_config(config)
    else:
        recorded = (calibration.data.get("cell") or {}).get("config_file")
        beside = calibration.path.parent / "config.toml" if calibration.path else None
        if recorded and Path(recorded).is_file():
            cfg = load_config(recorded)
        elif beside is not None and beside.is_file():
            cfg = parse_config(beside.read_text(encoding="utf-8"), path=beside)
        else:
            cfg = load_config(default_config_path())
    if cfg.mount.mode != calibration.mount_mode:
        raise ConfigError(f"{cfg.path}: `mount.mode` is {cfg.mount.mode!r} but "
                          f"{calibration.path} is a {calibration.mount_mode!r} calibration")
    return cfg


def run_check(
    calibration: Any,
    cfg: Any,
    *,
    n_points: int = 3,
    frames: int | None = None,
    history: bool = True,
    tolerance_mm: float | None = None,
    on_point: Any = None,
) -> CheckOutcome:
    """Visit check positions on the cell, measure, compare with the calibration.

    Uses the session's own cell, capture and detection code
    (:func:`calib.rig.open_rig`, :func:`calib.observe.detect_frames`).

    Parameters
    ----------
    calibration : calib.calibration.Calibration
    cfg : calib.config.Config
        The cell (``tolerances.drift_mm`` unless ``tolerance_mm`` is given).
    n_points : int
        Positions to visit (1..N, spread over the field of view).
    frames : int, optional
        Frames averaged per position (default ``pattern.frames_per_point``).
    history : bool
        Append the result to the history file beside the calibration.
    on_point : callable, optional
        Called with a dict per measured position (for progress display).

    Raises
    ------
    InvalidInputError
        ``n_points`` < 1.
    drivers.errors.StageError
        The stage fails (nothing is appended then).
    """
    from calib.observe import detect_frames, detect_settings, reason_text
    from calib.recording import now_iso
    from calib.rig import open_rig

    cal = calibration
    if history and cal.path is not None:
        check_history_writable(history_path(cal.path))  # before anything moves
    mode = cal.mount_mode
    mark = np.asarray(cal.fixed_mark_xy, dtype=float)
    recorded = [p.get("commanded") or p.get("stage") for p in cal.points
                if p.get("used") and p.get("kind", "grid") == "grid"
                and (p.get("commanded") or p.get("stage"))]
    try:
        positions = check_positions(
            cal.transform, mode, n_points,
            recorded_stage=np.array(recorded) if recorded else None,
            image_size=cal.image_size, fixed_mark_xy=mark,
        )
    except InvalidInputError as exc:
        raise InvalidInputError(f"{cal.path or 'calibration'}: {exc}") from None
    tol = float(cfg.tolerances.drift_mm if tolerance_mm is None else tolerance_mm)
    k = int(frames or cfg.pattern.frames_per_point)
    theta = 0.0 if cfg.stage.limits.theta is not None else None
    dset = detect_settings(cfg)
    und = dset.undistorter()
    # a lens calibration's marks were re-measured through its lens: measure them so here
    # too (straight-edge centres are biased under distortion, 0.05-0.2 px at the corners)
    lens = cal.lens if und is None else None
    pix: list[FloatArray] = []
    stage: list[FloatArray] = []
    missing: list[dict[str, Any]] = []
    # the moves the calibration was made with: its map holds for targets approached so
    from calib.acquire import move_approach
    from calib.approach import Approach
    from calib.plan import PlannedPoint

    move = move_approach(cfg.stage.feed_mm_min, Approach.from_dict(
        cal.approach, Approach.from_config(cfg.motion)))
    with open_rig(cfg) as cell:
        if cfg.stage.home:
            cell.stage.home()
        for i, (x, y) in enumerate(positions):
            rb = move(cell, PlannedPoint(i, "grid", float(x), float(y), theta)).readback
            images = cell.camera.capture(k, tag=100_000 + i)
            names = [f"check{i}_f{j}" for j in range(k)]
            obs, avg = detect_frames(images, names, dset, und, lens=lens)
            s = np.array([rb.x, rb.y], dtype=float)
            if avg is None:
                reason = "; ".join(reason_text(o.error or "no mark") for o in obs)
                missing.append({"stage": s.tolist(), "reason": reason})
                if on_point is not None:
                    on_point({"index": i, "stage": s, "pixel": None, "reason": reason})
                continue
            pix.append(np.asarray(avg.center, dtype=float))
            stage.append(s)
            if on_point is not None:
                d = drift_vectors(cal.transform, mode, cal.undistort(pix[-1:]), stage[-1:],
                                  mark)[0]
                on_point({"index": i, "stage": s, "pixel": pix[-1], "drift_mm": d})
    result = None
    points: list[dict[str, Any]] = []
    if pix:
        uv, st = np.array(pix), np.array(stage)
        ideal = cal.undistort(uv)  # a lens model's plane map takes undistorted pixels
        d = drift_vectors(cal.transform, mode, ideal, st, mark)
        try:
            sig = cal.predict_sigma(uv)
        except Exception:  # noqa: BLE001 - no σ map: the σ column stays empty
            sig = np.full(len(uv), np.nan)
        result = evaluate_drift(d, tol, sig)
        predicted = _mount.pixel_to_stage(mode, cal.transform, ideal,
                                          None if mode == "fixed_camera" else st)
        points = [{"stage": st[j], "pixel": uv[j], "predicted": predicted[j],
                   "drift_mm": d[j], "drift_norm_mm": result.norms_mm[j],
                   "sigma_mm": result.sigma_mm[j]} for j in range(len(uv))]
    entry: dict[str, Any] = {
        "time": now_iso(),
        "calibration": str(cal.path.resolve()) if cal.path else None,
        "calibration_created": cal.created,
        "config_file": str(cfg.path) if cfg.path else None,
        "config_sha256": cfg.sha256,
        "tolerance_mm": tol,
        "n_points": len(positions),
        "frames_per_point": k,
        "points": points,
        "missing": missing,
        "mean_mm": None if result is None else result.mean_mm,
        "rms_mm": None if result is None else result.rms_mm,
        "max_mm": None if result is None else result.max_mm,
        "passed": bool(result is not None and result.passed and not missing),
    }
    hist = None
    error = None
    if history and cal.path is not None:
        hist = history_path(cal.path)
        try:
            append_history(hist, entry)
        except RecordingError as exc:
            hist, error = None, str(exc)
    return CheckOutcome(result, _clean(entry), missing, hist, error)
