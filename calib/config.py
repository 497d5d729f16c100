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
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# the validator and the [sim] tables live in their own modules; their names are
# re-exported here, where the other configuration formats (calib.pnp.config) import them
from calib.configcheck import (  # noqa: F401
    _INTERNAL,
    _OPTIONAL_SECTIONS,
    MAX_MAGNITUDE,
    _build,
    _check_value,
    _choices_text,
    _Ctx,
    _describe,
    _join,
    _rows,
    _show,
    _unwrap,
)
from calib.configschema import MAX_FEED_MM_MIN, Pair, Range, _f
from calib.errors import ConfigError
from calib.motionconfig import MotionConfig
from calib.simconfig import SimConfig, SimLensConfig, SimTruthConfig
from calib.simconfig import check_sim_options as _check_sim_options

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
    height_mm: float = _f("height of the mark's plane above the stage's reference plane z = 0 "
                          "(the mark on a spacer: the spacer's thickness); recorded in "
                          "calibration.json (mark.height_mm), where `calib heights` reads it; "
                          "a simulated camera sees the mark there", 0.0, unit="mm",
                          lo=-1000.0, hi=1000.0)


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


# ------------------------------------------------------------------ validation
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
        from calib.simview import check_sim_camera, check_sim_lens, check_sim_view

        _check_sim_options(ctx, cfg.sim)
        check_sim_lens(cfg.sim, ctx.fail)
        check_sim_camera(cfg, ctx.fail)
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
