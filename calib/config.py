"""Cell configuration: one TOML file describes a cell, validated before anything moves.

The schema is the set of frozen dataclasses below: each field's type annotation
is the expected TOML type, its metadata carries the unit, the allowed range and
a one-line description. :func:`load_config` reads the file with :mod:`tomllib`
and checks every key against it; any unknown key, wrong type, out-of-range
value or inconsistency between sections raises :class:`~calib.errors.ConfigError`
naming the file, the key as a dotted path (``stage.limits.x``) and what was
expected. :func:`reference_table` renders the same schema as the Markdown table
in docs/reference/config.md (``python -m calib.config`` prints it).

Examples
--------
>>> cfg = load_config(default_config_path())
>>> cfg.pattern.nx, cfg.mark.family
(5, 'tag36h11')
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calib.configschema import _REQUIRED, MAX_FEED_MM_MIN, Pair, Range, _f
from calib.errors import ConfigError
from calib.motionconfig import MotionConfig

__all__ = [
    "Config",
    "CellConfig",
    "StageConfig",
    "LimitsConfig",
    "CameraConfig",
    "MarkConfig",
    "MountConfig",
    "PatternConfig",
    "FitConfig",
    "TolerancesConfig",
    "OutputConfig",
    "MotionConfig",
    "SimConfig",
    "SimTruthConfig",
    "SimLensConfig",
    "load_config",
    "parse_config",
    "parse_toml",
    "read_config_text",
    "default_config_path",
    "reference_table",
    "FIT_MODELS",
]

#: Models the estimator offers (calib.fit.MODELS), plus "auto" in the configuration.
FIT_MODELS = ("rigid", "rigid_scale", "similarity", "anisotropic", "affine", "projective",
              "lens_similarity", "lens", "lens_similarity_k3", "lens_k3")

@dataclass(frozen=True)
class CellConfig:
    """``[cell]``: identifies the cell in calibration.json."""

    name: str = _f("cell identifier, recorded in calibration.json and the session folder name",
                   "cell")


@dataclass(frozen=True)
class LimitsConfig:
    """``[stage.limits]``: soft limits; no move outside them is ever sent."""

    x: Range = _f("travel range of x", unit="mm")
    y: Range = _f("travel range of y", unit="mm")
    theta: Range | None = _f("travel range of θ; absent = no θ axis", None, unit="deg")
    max_feed_mm_min: float = _f("highest feed the driver may command", 6000.0, unit="mm/min",
                                lo=0.0, lo_open=True, hi=MAX_FEED_MM_MIN)


@dataclass(frozen=True)
class StageConfig:
    """``[stage]``: the motion controller."""

    port: str = _f("serial URL for pyserial's serial_for_url: /dev/ttyUSB0, COM3, "
                   "socket://host:port, spy://..., or sim://NAME for the simulated cell")
    limits: LimitsConfig = _f("soft limits")
    driver: str = _f("protocol of the controller", "grbl", choices=("grbl", "gcode"))
    baud: int = _f("serial baud rate", 115200, unit="baud", lo=300, hi=4_000_000)
    feed_mm_min: float = _f("feed of the moves between points", 3000.0, unit="mm/min",
                            lo=0.0, lo_open=True, hi=MAX_FEED_MM_MIN)
    settle_s: float = _f("wait after each move completes, before exposing", 0.05, unit="s",
                         lo=0.0, hi=60.0)
    timeout_s: float = _f("longest wait for the controller's reply to a command (moves time "
                          "out from their predicted duration)", 5.0, unit="s", lo=0.0,
                          lo_open=True, hi=3600.0)
    home: bool = _f("home the stage before the session", False)


@dataclass(frozen=True)
class CameraConfig:
    """``[camera]``: where images come from."""

    source: str = _f("image source", "sim", choices=("sim", "opencv", "folder"))
    id: str = _f("camera identifier recorded in calibration.json; empty = derived from the "
                 "source", "")
    device: int | str = _f("opencv: camera index or stream URL", 0)
    folder: str = _f("folder: directory of images replayed in name order (relative to the "
                     "config file)", "")
    width: int = _f("opencv: requested frame width; 0 = camera default", 0, unit="px",
                    lo=0, hi=100_000)
    height: int = _f("opencv: requested frame height; 0 = camera default", 0, unit="px",
                     lo=0, hi=100_000)
    exposure: float | None = _f("opencv: CAP_PROP_EXPOSURE value (backend units); absent = "
                                "automatic", None)
    flush_frames: int = _f("opencv: frames discarded after each move (stale buffer)", 2,
                           lo=0, hi=100)
    intrinsics: str = _f("optional intrinsics file (camera matrix + distortion); detections "
                         "are undistorted before fitting (relative to the config file)", "")


@dataclass(frozen=True)
class MarkConfig:
    """``[mark]``: the fiducial mark."""

    size_mm: float = _f("printed side length of the mark's black square (gives the "
                        "independent λ check)", unit="mm", lo=0.0, lo_open=True, hi=1000.0)
    family: str = _f("marker family: tag36h11, tag25h9, tag16h5, DICT_4X4_50, ...",
                     "tag36h11")
    id: int | None = _f("expected marker id; absent = the only mark in view", None, lo=0,
                        hi=100_000)
    backend: str = _f("detector backend (see calib.detect)", "opencv")


@dataclass(frozen=True)
class MountConfig:
    """``[mount]``: which of camera and mark the stage carries."""

    mode: str = _f("fixed_camera: the stage carries the mark; camera_on_stage: the stage "
                   "carries the camera, the mark is fixed", "fixed_camera",
                   choices=("fixed_camera", "camera_on_stage"))
    fixed_mark_xy: Pair = _f("camera_on_stage: stage position of the fixed mark (0, 0 = "
                             "positions relative to the mark)", (0.0, 0.0), unit="mm")


@dataclass(frozen=True)
class PatternConfig:
    """``[pattern]``: the points the stage visits."""

    x: Range | None = _f("x range of the grid (inside stage.limits.x); absent (with y) = the "
                         "whole field of view, found from the first moves (see pattern.fill)",
                         None, unit="mm")
    y: Range | None = _f("y range of the grid (inside stage.limits.y); absent with x", None,
                         unit="mm")
    nx: int = _f("grid columns", 7, lo=2, hi=1000)
    ny: int = _f("grid rows", 7, lo=2, hi=1000)
    fill: float = _f("no pattern.x/y: fraction of the image width and height the marks' "
                     "outlines span (each keeps 1/8 of its side to the edge)", 0.9, lo=0.0,
                     lo_open=True, hi=1.0)
    start_xy: Pair | None = _f("no pattern.x/y: where the field-of-view search starts (the "
                               "mark must be in view there); absent = where the stage is at "
                               "the start", None, unit="mm")
    shuffle: bool = _f("visit the grid in random order (decorrelates drift from position)",
                       False)
    seed: int = _f("seed of the shuffle", 0, lo=0)
    frames_per_point: int = _f("frames captured and averaged per point (k)", 3, lo=1, hi=1000)
    theta_deg: list[float] = _f("θ angles visited at theta_xy for the rotation centre; "
                                "empty = none (needs stage.limits.theta)", [], unit="deg")
    theta_xy: Pair | None = _f("where the θ points are taken; absent = the grid centre (the "
                               "image centre without pattern.x/y)", None, unit="mm")

    @property
    def whole_field(self) -> bool:
        """No area configured: the grid covers the field of view found at the start."""
        return self.x is None


@dataclass(frozen=True)
class FitConfig:
    """``[fit]``: the estimator."""

    model: str = _f("transform model, or auto = the recommendation of the model comparison",
                    "auto", choices=("auto", *FIT_MODELS))
    mirror: bool | str = _f("mirror of the image against the stage: true, false or \"auto\"",
                            "auto", choices=("auto", True, False))
    ransac_mm: float | None = _f("RANSAC (MSAC) inlier threshold; absent = no outlier "
                                 "rejection", 0.05, unit="mm", lo=0.0, lo_open=True)
    scale: float | None = _f("known λ for the rigid_scale model", None, unit="mm/px",
                             lo=0.0, lo_open=True)


@dataclass(frozen=True)
class TolerancesConfig:
    """``[tolerances]``: what counts as good."""

    max_rms_mm: float = _f("largest acceptable fit RMS residual (session fails above)", 0.02,
                           unit="mm", lo=0.0, lo_open=True)
    drift_mm: float = _f("largest acceptable drift in `calib check`", 0.02, unit="mm",
                         lo=0.0, lo_open=True)
    scale_check_rel: float = _f("warn when λ from the mark's size differs from the fitted λ "
                                "by more than this fraction", 0.05, lo=0.0, lo_open=True)
    max_rejected_fraction: float = _f("session fails when more points than this fraction are "
                                      "rejected as outliers", 0.2, lo=0.0, hi=1.0)
    # lens/misfit (issue 12): the noise the residuals are compared with
    repeatability_mm: float | None = _f(
        "stage positioning repeatability (1σ per axis); a fit whose residuals are far above "
        "it and the frames' detection noise is not accepted; absent = sim.faults.repeatability_mm "
        "on a simulated cell, else a healthy stage's 0.0025 is assumed (the misfit check says "
        "so)", None,
        unit="mm", lo=0.0)


@dataclass(frozen=True)
class OutputConfig:
    """``[output]``: where sessions are written."""

    folder: str = _f("parent folder of the session folders (relative to the working "
                     "directory)", "runs")


@dataclass(frozen=True)
class SimTruthConfig:
    """``[sim.truth]``: the ground-truth map the simulated camera obeys."""

    scale: float = _f("λ of the true map", 0.01, unit="mm/px", lo=0.0, lo_open=True)
    x: float = _f("x of the true map's translation (stage position of pixel (0, 0))", 0.0,
                  unit="mm")
    y: float = _f("y of the true map's translation", 0.0, unit="mm")
    theta_deg: float = _f("rotation of the true map", 0.0, unit="deg", lo=-180.0, hi=180.0)
    scale_y: float | None = _f("λy when the pixels are not square; absent = scale", None,
                               unit="mm/px", lo=0.0, lo_open=True)
    mirrored: bool = _f("the image is mirrored against the stage (camera looking down at a "
                        "stage with y away from the operator)", True)


@dataclass(frozen=True)
class SimLensConfig:
    """``[sim.lens]``: the simulated camera's lens, OpenCV's model (see calib.lens.Lens)."""

    k1: float = _f("radial distortion coefficient k1 (OpenCV; negative = barrel)", 0.0,
                   lo=-1.0, hi=1.0)
    k2: float = _f("radial distortion coefficient k2", 0.0, lo=-1.0, hi=1.0)
    k3: float = _f("radial distortion coefficient k3", 0.0, lo=-1.0, hi=1.0)
    p1: float = _f("tangential (decentring) coefficient p1", 0.0, lo=-0.05, hi=0.05)
    p2: float = _f("tangential (decentring) coefficient p2", 0.0, lo=-0.05, hi=0.05)
    focal_px: float | None = _f("focal length fx = fy; absent = calib.lens.nominal_focal_px "
                                "(the larger image side)", None, unit="px", lo=0.0,
                                lo_open=True, hi=1e6)
    cx: float | None = _f("principal point u; absent = the image centre (width - 1) / 2",
                          None, unit="px")
    cy: float | None = _f("principal point v; absent = the image centre (height - 1) / 2",
                          None, unit="px")


@dataclass(frozen=True)
class SimConfig:
    """``[sim]``: the simulated cell (stage controller + rendered camera)."""

    truth: SimTruthConfig = _f("ground truth")
    lens: SimLensConfig | None = _f("the camera's lens distortion (OpenCV's model); absent = "
                                    "none (or `sim.radial_k1`)", None)
    transport: str = _f("inprocess: sim:// URL in this process; pty: the controller served "
                        "on a pseudo-terminal and opened as a serial port", "inprocess",
                        choices=("inprocess", "pty"))
    time_scale: float = _f("simulated time runs this many times slower than real time (0.01 "
                           "= 100x faster); scales motion, settle and exposure", 1.0,
                           lo=0.0, lo_open=True, hi=100.0)
    seed: int = _f("seed of the image noise (per point and frame) and of the stage's "
                   "repeatability and faults (unless sim.faults.seed is given)", 0, lo=0)
    width: int = _f("image width", 1280, unit="px", lo=16, hi=20_000)
    height: int = _f("image height", 1024, unit="px", lo=16, hi=20_000)
    exposure_ms: float = _f("exposure time per frame", 10.0, unit="ms", lo=0.0, hi=10_000.0)
    blur_sigma: float = _f("optical blur (Gaussian σ)", 1.2, unit="px", lo=0.0, hi=50.0)
    noise_sigma: float = _f("read noise σ", 2.0, unit="DN", lo=0.0, hi=1000.0)
    supersample: int = _f("render supersampling factor", 2, lo=1, hi=16)
    vignetting: float = _f("vignetting strength (0 = none)", 0.0, lo=0.0, hi=1.0)
    radial_k1: float = _f("older one-coefficient lens: k1 about the image centre with the "
                          "focal length the half diagonal (relative distortion at the "
                          "corners); exclusive with [sim.lens], which has OpenCV's full model",
                          0.0, lo=-0.5, hi=0.5)
    mark_offset_mm: Pair = _f("fixed_camera: offset of the mark from the θ axis", (0.0, 0.0),
                              unit="mm")
    mark_theta_deg: float = _f("rotation of the mark on the stage (or table)", 0.0,
                               unit="deg", lo=-180.0, hi=180.0)
    controller: dict[str, Any] = _f("keyword options of drivers.sim.SimController "
                                    "(acceleration, start position, ...)", {})
    faults: dict[str, Any] = _f("settings of `drivers.sim.Faults`: the stage's "
                                "`repeatability_mm` (sim.toml: 0.001), backlash "
                                "(`backlash_x_mm`, `backlash_y_mm`, `backlash_theta_deg`; "
                                "sim.toml: 0.03, 0.05, 0.02) and the fault "
                                "injections (`lost_steps_mm`, `alarm_mid_move`, "
                                "`disconnect_mid_move`, ...); an unknown field is an error",
                                {})

    def lens_model(self) -> Any:
        """The simulated lens as a :class:`calib.lens.Lens`, or None without distortion.

        From ``[sim.lens]`` (defaults: focal length :func:`calib.lens.nominal_focal_px`,
        principal point the image centre), or from ``radial_k1`` (focal length the
        half diagonal, principal point the image centre: :func:`calib.render.camera_model`).
        """
        from calib.lens import Lens, nominal_focal_px

        w, h = self.width, self.height
        if self.lens is not None:
            ln = self.lens
            f = ln.focal_px if ln.focal_px is not None else nominal_focal_px((w, h))
            return Lens(f, f, (w - 1) / 2.0 if ln.cx is None else ln.cx,
                        (h - 1) / 2.0 if ln.cy is None else ln.cy,
                        k1=ln.k1, k2=ln.k2, p1=ln.p1, p2=ln.p2, k3=ln.k3)
        if self.radial_k1 != 0.0:
            f = math.hypot(w, h) / 2.0
            return Lens(f, f, (w - 1) / 2.0, (h - 1) / 2.0, k1=self.radial_k1)
        return None


@dataclass(frozen=True)
class Config:
    """A whole, validated cell configuration.

    Attributes
    ----------
    path : Path or None
        The file it was read from (relative paths inside resolve against its folder).
    text : str
        The file's text (copied into the session folder).
    sha256 : str
        Hash of the text, recorded in calibration.json.
    """

    stage: StageConfig = _f("the motion controller")
    mark: MarkConfig = _f("the fiducial mark")
    pattern: PatternConfig = _f("the points visited")
    cell: CellConfig = _f("cell identity", None)
    camera: CameraConfig = _f("the image source", None)
    mount: MountConfig = _f("mount mode", None)
    fit: FitConfig = _f("estimator", None)
    tolerances: TolerancesConfig = _f("acceptance", None)
    output: OutputConfig = _f("output", None)
    motion: MotionConfig = _f("moves onto the measuring points (approach, backlash)", None)
    sim: SimConfig | None = _f("the simulated cell; required when camera.source = sim or "
                               "stage.port is sim://", None)
    path: Path | None = field(default=None, compare=False, repr=False)
    text: str = field(default="", compare=False, repr=False)
    sha256: str = field(default="", compare=False, repr=False)

    @property
    def is_simulated(self) -> bool:
        """True when the stage is the simulated controller."""
        return self.stage.port.startswith("sim://")

    def resolve(self, relative: str) -> Path:
        """A path from the configuration, relative to the config file's folder."""
        p = Path(relative).expanduser()
        if p.is_absolute() or self.path is None:
            return p
        return self.path.parent / p

    def camera_id(self) -> str:
        """The camera identifier (configured, or derived from the source)."""
        c = self.camera
        if c.id:
            return c.id
        if c.source == "opencv":
            return f"opencv:{c.device}"
        if c.source == "folder":
            return f"folder:{c.folder}"
        return "sim"


#: Tables only a ``calib cell`` configuration has (calib.pnp.config).
_CELL_TABLES = ("slide", "nozzle", "steps", "head_camera", "bottom_camera")

# Sections that default to all-defaults when absent.
_OPTIONAL_SECTIONS = ("cell", "camera", "mount", "fit", "tolerances", "output", "motion")
_INTERNAL = ("path", "text", "sha256")


# ------------------------------------------------------------------ validation
def _type_name(v: Any) -> str:
    return {
        bool: "boolean", int: "integer", float: "float", str: "string", list: "array",
        dict: "table",
    }.get(type(v), type(v).__name__)


def _describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp == Range:
        return "[lo, hi] with lo < hi"
    if tp is Pair:
        return "[a, b] (two numbers)"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(tp) if a is not type(None))
    if origin is list:
        return "array of numbers"
    if origin is dict:
        return "table"
    if dataclasses.is_dataclass(tp):
        return "table"
    return {bool: "boolean", int: "integer", float: "number", str: "string"}.get(
        tp, str(tp)
    )


def _show(v: Any, limit: int = 60) -> str:
    """``repr(v)``, shortened when long (a 200,000-value array is not echoed whole)."""
    r = repr(v)
    if len(r) <= limit + 20:
        return r
    if isinstance(v, list | tuple | dict):
        return f"{r[:max(r.rfind(', ', 0, limit), 1)]}, … ({len(v)} values)"
    return f"{r[:limit]}… ({len(r)} characters)"


class _Ctx:
    def __init__(self, file: str) -> None:
        self.file = file

    def fail(self, key: str, msg: str) -> ConfigError:
        msg = msg if len(msg) < 500 else f"{msg[:460]} … ({len(msg)} characters)"
        return ConfigError(f"{self.file}: `{key}`: {msg}")


def _choices_text(choices: tuple[Any, ...]) -> str:
    shown = ", ".join(f'"{c}"' if isinstance(c, str) else str(c).lower() for c in choices)
    return f"one of {shown}"


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _check_value(ctx: _Ctx, key: str, tp: Any, v: Any, meta: dict[str, Any]) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        errors = []
        for a in args:
            try:
                return _check_value(ctx, key, a, v, meta)
            except ConfigError as exc:
                errors.append(exc)
        if len(args) == 1:
            raise errors[0]
        specific = [e for e in errors
                    if "expected one of" in str(e) or "expected a value" in str(e)]
        if specific:  # the value had the right type for one alternative, but a bad value
            raise specific[0]
        choices = meta.get("choices")
        what = _choices_text(choices) if choices else _describe(tp)
        raise ctx.fail(key, f"expected {what}, got {_show(v)} ({_type_name(v)})")
    if dataclasses.is_dataclass(tp):
        if not isinstance(v, dict):
            raise ctx.fail(key, f"expected a table [{key}], got {_show(v)} ({_type_name(v)})")
        return _build(ctx, tp, v, key)
    if tp == Range or tp is Pair:
        if not (isinstance(v, list) and len(v) == 2 and all(_is_number(e) for e in v)):
            raise ctx.fail(key, f"expected {_describe(tp)}, got {_show(v)}")
        a, b = (float(e) for e in v)
        if not (math.isfinite(a) and math.isfinite(b)):
            raise ctx.fail(key, f"expected finite numbers, got {_show(v)}")
        _plausible(ctx, key, v, meta, a, b)
        if tp == Range and not a < b:
            raise ctx.fail(key, f"expected [lo, hi] with lo < hi, got {_show(v)}")
        return (a, b)
    if origin is list:
        if not isinstance(v, list) or not all(_is_number(e) for e in v):
            raise ctx.fail(key, f"expected an array of numbers, got {_show(v)}")
        _plausible(ctx, key, v, meta, *(float(e) for e in v))
        return [float(e) for e in v]
    if origin is dict:
        if not isinstance(v, dict):
            raise ctx.fail(key, f"expected a table, got {_show(v)} ({_type_name(v)})")
        return dict(v)
    choices = meta.get("choices")
    if tp is bool:
        if not isinstance(v, bool):
            raise ctx.fail(key, f"expected a boolean (true/false), got {_show(v)} "
                           f"({_type_name(v)})")
    elif tp is int:
        if not isinstance(v, int) or isinstance(v, bool):
            raise ctx.fail(key, f"expected an integer, got {_show(v)} ({_type_name(v)})")
    elif tp is float:
        if not _is_number(v):
            raise ctx.fail(key, f"expected a number, got {_show(v)} ({_type_name(v)})")
        v = float(v)
        if not math.isfinite(v):
            raise ctx.fail(key, f"expected a finite number, got {_show(v)}")
        if meta.get("hi") is None:
            _plausible(ctx, key, v, meta, v)
    elif tp is str:
        if not isinstance(v, str):
            raise ctx.fail(key, f"expected a string, got {_show(v)} ({_type_name(v)})")
    if choices is not None:
        matching = [c for c in choices if type(c) is type(v) and c == v]
        if not matching:
            if any(type(c) is type(v) for c in choices) or tp in (str, bool):
                raise ctx.fail(key, f"expected {_choices_text(choices)}, got {_show(v)}")
            raise ctx.fail(key, f"expected {_describe(tp)}, got {_show(v)} ({_type_name(v)})")
    lo, hi = meta.get("lo"), meta.get("hi")
    if _is_number(v):
        unit = f" {meta['unit']}" if meta.get("unit") else ""
        if lo is not None and (v < lo or (meta.get("lo_open") and v == lo)):
            rel = ">" if meta.get("lo_open") else "≥"
            raise ctx.fail(key, f"expected a value {rel} {lo:g}{unit}, got {_show(v)}")
        if hi is not None and v > hi:
            raise ctx.fail(key, f"expected a value ≤ {hi:g}{unit}, got {_show(v)}")
    return v


#: Largest magnitude of a number without a range of its own (1 km in mm, 1e6 degrees,
#: mm/px, s): beyond it a value is no measurement (1e308 passes as finite, then overflows).
MAX_MAGNITUDE = 1e6


def _plausible(ctx: _Ctx, key: str, v: Any, meta: dict[str, Any], *xs: float) -> None:
    if any(abs(x) > MAX_MAGNITUDE for x in xs):
        u = f" {meta['unit']}" if meta.get("unit") else ""
        what = "values" if isinstance(v, list | tuple) else "a value"
        raise ctx.fail(key, f"expected {what} within ±{MAX_MAGNITUDE:g}{u} (a physically "
                       f"meaningful size), got {_show(v)}")


def _build(ctx: _Ctx, cls: type, table: dict[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls, globalns=globals())
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in _INTERNAL}
    for k in table:
        if k not in fields:
            where = f"[{prefix}]" if prefix else "the top level"
            known = ", ".join(sorted(fields))
            raise ctx.fail(_join(prefix, k), f"unknown key in {where} (known keys: {known})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = _join(prefix, name)
        tp = hints[name]
        if name in table:
            kwargs[name] = _check_value(ctx, key, tp, table[name], dict(f.metadata))
            continue
        required = f.default is _REQUIRED and f.default_factory is _REQUIRED  # type: ignore[misc]
        if not prefix and name in _OPTIONAL_SECTIONS:
            kwargs[name] = _build(ctx, _unwrap(tp), {}, key)
        elif required:
            if dataclasses.is_dataclass(_unwrap(tp)):
                raise ctx.fail(key, f"missing required table [{key}]")
            raise ctx.fail(key, f"missing required key (expected {_describe(tp)}: "
                                f"{f.metadata.get('doc', '')})")
    return cls(**kwargs)


def _unwrap(tp: Any) -> Any:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return next(a for a in typing.get_args(tp) if a is not type(None))
    return tp


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _inside(ctx: _Ctx, key: str, rng: tuple[float, float], lim: tuple[float, float],
            limkey: str) -> None:
    if rng[0] < lim[0] or rng[1] > lim[1]:
        raise ctx.fail(key, f"{list(rng)} must lie inside `{limkey}` = {list(lim)}")


def _cross_check(ctx: _Ctx, cfg: Config) -> None:
    name = cfg.cell.name
    if not name.strip() or any(c in name for c in '/\\:') or name.startswith("."):
        raise ctx.fail("cell.name", "expected a non-empty name without /, \\, : or a leading "
                       f"dot (it names the session folders), got {name!r}")
    lim = cfg.stage.limits
    p = cfg.pattern
    if (p.x is None) != (p.y is None):
        given, missing = ("pattern.x", "pattern.y") if p.y is None else ("pattern.y", "pattern.x")
        raise ctx.fail(missing, f"{given} is given but {missing} is not: give both (the grid's "
                       "area), or neither (the grid covers the whole field of view)")
    if p.x is not None:
        _inside(ctx, "pattern.x", p.x, lim.x, "stage.limits.x")
        _inside(ctx, "pattern.y", p.y, lim.y, "stage.limits.y")
    if p.start_xy is not None:
        sx, sy = p.start_xy
        if not (lim.x[0] <= sx <= lim.x[1] and lim.y[0] <= sy <= lim.y[1]):
            raise ctx.fail("pattern.start_xy", f"{list(p.start_xy)} lies outside the stage "
                           "limits")
    if cfg.stage.feed_mm_min > lim.max_feed_mm_min:
        raise ctx.fail("stage.feed_mm_min", f"{cfg.stage.feed_mm_min:g} mm/min exceeds "
                       f"`stage.limits.max_feed_mm_min` = {lim.max_feed_mm_min:g}")
    if p.theta_deg:
        if lim.theta is None:
            raise ctx.fail("pattern.theta_deg", "θ points need a θ axis: set "
                           "`stage.limits.theta`")
        if cfg.mount.mode != "fixed_camera":
            raise ctx.fail("pattern.theta_deg", "θ points measure the rotation centre of a "
                           "mark carried by the stage; they need mount.mode = \"fixed_camera\"")
        bad = [t for t in p.theta_deg if not lim.theta[0] <= t <= lim.theta[1]]
        if bad:
            raise ctx.fail("pattern.theta_deg", f"angles {bad} lie outside "
                           f"`stage.limits.theta` = {list(lim.theta)}")
        if len(set(p.theta_deg)) < 3:
            raise ctx.fail("pattern.theta_deg", "expected at least 3 different angles for "
                           f"the rotation centre, got {p.theta_deg}")
        if p.theta_xy is not None:
            tx, ty = p.theta_xy
            if not (lim.x[0] <= tx <= lim.x[1] and lim.y[0] <= ty <= lim.y[1]):
                raise ctx.fail("pattern.theta_xy", f"{list(p.theta_xy)} lies outside the "
                               "stage limits")
    if cfg.fit.model == "rigid_scale" and cfg.fit.scale is None:
        raise ctx.fail("fit.scale", "model \"rigid_scale\" needs the known λ in `fit.scale`")
    if cfg.camera.source == "folder":
        if not cfg.camera.folder:
            raise ctx.fail("camera.folder", "camera.source = \"folder\" needs a folder")
        if not cfg.resolve(cfg.camera.folder).is_dir():
            raise ctx.fail("camera.folder", f"folder {cfg.resolve(cfg.camera.folder)} does "
                           "not exist")
    if cfg.camera.intrinsics and not cfg.resolve(cfg.camera.intrinsics).is_file():
        raise ctx.fail("camera.intrinsics", f"file {cfg.resolve(cfg.camera.intrinsics)} does "
                       "not exist")
    if cfg.is_simulated and cfg.camera.source != "sim":
        raise ctx.fail("camera.source", "a simulated stage (stage.port sim://NAME) moves "
                       "no real mark: expected camera.source = \"sim\" (got "
                       f"{cfg.camera.source!r})")
    if cfg.camera.source == "sim" and cfg.sim is None:  # (also a rehearsal on a real stage)
        raise ctx.fail("sim", "camera.source = \"sim\" renders the mark from a [sim] table "
                       "with [sim.truth]")
    if cfg.is_simulated:
        if cfg.sim is None:
            raise ctx.fail("sim", "a simulated cell (stage.port sim://...) needs a [sim] "
                           "table with [sim.truth]")
        if cfg.stage.driver != "grbl":
            raise ctx.fail("stage.driver", "the simulated controller speaks GRBL: expected "
                           "\"grbl\"")
    _check_mark(ctx, cfg)
    if cfg.sim is not None:
        from calib.simview import check_sim_lens, check_sim_view

        _check_sim_options(ctx, cfg.sim)
        check_sim_lens(cfg.sim, ctx.fail)
        if cfg.is_simulated:
            check_sim_view(cfg, ctx.fail)


def _check_mark(ctx: _Ctx, cfg: Config) -> None:
    """Family, id and backend the detector knows (else the session fails after moving)."""
    from calib.detect import BACKENDS
    from calib.detect.families import check_tag_id, cv_dictionary, resolve_family
    from calib.errors import InvalidInputError

    m = cfg.mark
    if m.backend not in BACKENDS:
        raise ctx.fail("mark.backend", f"expected {_choices_text(BACKENDS)}, got {m.backend!r}")
    try:
        fam = resolve_family(m.family)
        if m.backend == "opencv":
            cv_dictionary(fam.name)
    except InvalidInputError as exc:
        raise ctx.fail("mark.family", str(exc)) from None
    if m.id is not None:
        try:
            check_tag_id(fam, m.id)
        except InvalidInputError as exc:
            raise ctx.fail("mark.id", str(exc)) from None
    elif cfg.camera.source == "sim":
        raise ctx.fail("mark.id", "the simulated camera needs the id of the mark it renders")


#: SimController options the session sets itself from [stage] (still overridable).
_SIM_CONTROLLER_INTERNAL = ("faults", "clock")


def _check_sim_options(ctx: _Ctx, sim: SimConfig) -> None:
    """``[sim.faults]`` and ``[sim.controller]`` against the simulator's own fields.

    Unknown keys and wrong types are reported here, at load time, like every other
    key, instead of when the simulator starts.
    """
    import inspect

    from drivers.errors import StageConfigError
    from drivers.sim import Faults, SimController

    hints = typing.get_type_hints(Faults)
    known = sorted(f.name for f in dataclasses.fields(Faults))
    checked: dict[str, Any] = {}
    for k, v in sim.faults.items():
        key = f"sim.faults.{k}"
        if k not in hints:
            raise ctx.fail(key, f"unknown key in [sim.faults] (known keys: {', '.join(known)})")
        checked[k] = _check_value(ctx, key, hints[k], v, {})
    try:
        Faults(**checked)
    except StageConfigError as exc:
        msg = str(exc)
        name = msg.split(" ", 1)[0].removeprefix("faults.")
        raise ctx.fail(f"sim.faults.{name}" if name in hints else "sim.faults", msg) from None
    params = inspect.signature(SimController.__init__).parameters
    allowed = sorted(n for n, p in params.items()
                     if p.kind is inspect.Parameter.KEYWORD_ONLY
                     and n not in _SIM_CONTROLLER_INTERNAL)
    for k in sim.controller:
        if k not in allowed:
            raise ctx.fail(f"sim.controller.{k}", "unknown key in [sim.controller] (known "
                           f"keys: {', '.join(allowed)})")


def parse_toml(text: str, file: str) -> dict[str, Any]:
    """Parse configuration TOML text into a table, with errors that name the file.

    Shared by every configuration format (:func:`parse_config`,
    :func:`calib.pnp.config.parse_pnp_config`).

    Parameters
    ----------
    text : str
        TOML text.
    file : str
        The file the text came from (or ``"<config>"``), named in errors.

    Raises
    ------
    ConfigError
        A TOML syntax error, or arrays/tables nested too deeply to read.
    """
    try:
        return tomllib.loads(text.removeprefix("\ufeff"))  # (a UTF-8 BOM: not TOML, harmless)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{file}: TOML syntax error: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{file}: arrays or tables nested too deeply to read (a cell "
                          "configuration needs at most a few levels)") from None


def read_config_text(path: Path) -> str:
    """The text of a configuration file (UTF-8), with errors that name the file.

    Shared by every configuration format (:func:`load_config`,
    :func:`calib.pnp.config.load_pnp_config`).

    Raises
    ------
    ConfigError
        The file does not exist, cannot be read, or is not UTF-8.
    """
    try:
        return path.read_text(encoding="utf-8-sig")  # (a BOM, as some editors save, is no text)
    except FileNotFoundError:
        raise ConfigError(f"{path}: configuration file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read configuration: {exc}") from None


def parse_config(text: str, *, path: str | Path | None = None) -> Config:
    """Parse and validate configuration text.

    Parameters
    ----------
    text : str
        TOML text.
    path : str or Path, optional
        The file the text came from (named in errors; relative paths resolve against it).

    Raises
    ------
    ConfigError
        Syntax error, unknown key, wrong type, out-of-range or inconsistent value.
    """
    file = str(path) if path is not None else "<config>"
    ctx = _Ctx(file)
    table = parse_toml(text, file)
    cell = [k for k in _CELL_TABLES if k in table]
    if cell:  # (the pick-and-place cell's procedure has its own command and format)
        raise ConfigError(f"{file}: this is a cell configuration (it has [{cell[0]}]): use "
                          f"`calib cell {file}`")
    cfg = _build(ctx, Config, table, "")
    cfg = dataclasses.replace(
        cfg,
        path=Path(path).resolve() if path is not None else None,
        text=text,
        sha256=hashlib.sha256(text.encode()).hexdigest(),
    )
    _cross_check(ctx, cfg)
    return cfg


def load_config(path: str | Path) -> Config:
    """Read and validate a cell configuration file.

    Raises
    ------
    ConfigError
        The file cannot be read, or is invalid (the message names file and key).
    """
    p = Path(path)
    return parse_config(read_config_text(p), path=p)


def default_config_path() -> Path:
    """The default configuration: the simulated cell shipped in the package.

    ``calib/configs/sim.toml`` is packaged; the repository's ``configs/sim.toml`` is an
    identical copy for people browsing the source.
    """
    packaged = Path(__file__).resolve().parent / "configs" / "sim.toml"
    if packaged.is_file():
        return packaged
    repo = Path(__file__).resolve().parent.parent / "configs" / "sim.toml"
    if repo.is_file():
        return repo
    raise ConfigError(f"default configuration not found (looked for {packaged} and {repo})")


# ------------------------------------------------------------------ documentation
def _rows(cls: type, prefix: str) -> list[tuple[str, str, str, str, str]]:
    hints = typing.get_type_hints(cls, globalns=globals())
    plain: list[tuple[str, str, str, str, str]] = []
    nested: list[tuple[str, str, str, str, str]] = []
    for f in dataclasses.fields(cls):
        if f.name in _INTERNAL:
            continue
        tp = hints[f.name]
        key = _join(prefix, f.name)
        if dataclasses.is_dataclass(_unwrap(tp)):
            nested += _rows(_unwrap(tp), key)
            continue
        m = f.metadata
        if f.default is not _REQUIRED:
            d = f.default
            default = "—" if d is None else (
                str(d).lower() if isinstance(d, bool) else
                (f'"{d}"' if isinstance(d, str) else
                 (str(list(d)) if isinstance(d, tuple) else str(d)))
            )
        elif f.default_factory is not _REQUIRED:  # type: ignore[misc]
            default = str(f.default_factory())  # type: ignore[misc]
        else:
            default = "**required**"
        typ = _describe(tp)
        if m.get("choices"):
            typ = " \\| ".join(
                f'"{c}"' if isinstance(c, str) else str(c).lower() for c in m["choices"]
            )
        rng = ""
        if m.get("lo") is not None or m.get("hi") is not None:
            lo = "" if m.get("lo") is None else f"{'>' if m.get('lo_open') else '≥'} {m['lo']:g}"
            hi = "" if m.get("hi") is None else f"≤ {m['hi']:g}"
            rng = ", ".join(s for s in (lo, hi) if s)
        unit = m.get("unit", "")
        typ = f"{typ} ({rng})" if rng else typ
        plain.append((f"`{key}`", typ, unit, default, m.get("doc", "")))
    return plain + nested


_SECTION_ORDER = ("cell", "stage", "camera", "mark", "mount", "pattern", "motion", "fit",
                  "tolerances", "output", "sim")


def reference_table() -> str:
    """The configuration reference as a Markdown table (one row per key)."""
    lines = ["| key | type | unit | default | meaning |", "|---|---|---|---|---|"]
    rows = sorted(_rows(Config, ""),
                  key=lambda r: _SECTION_ORDER.index(r[0].strip("`").split(".")[0]))
    for row in rows:
        lines.append("| " + " | ".join(c.replace("|", "\\|") if i != 1 else c
                                       for i, c in enumerate(row)) + " |")
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    print(reference_table())
