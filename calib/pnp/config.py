"""Configuration of a pick-and-place cell calibration (``configs/pnp_sim.toml``).

The same rules as :mod:`calib.config` (and its validation helpers): every key is
checked for type and range, an unknown key or a bad value is a
:class:`~calib.errors.ConfigError` naming the file and the dotted key; then every
planned head position is checked against the stage limits before anything moves.
``[stage]``, ``[cell]`` and ``[output]`` are those of :mod:`calib.config`.

Annotations here are real types (no ``from __future__ import annotations``): the
shared validator resolves them in :mod:`calib.config`'s namespace.
"""

import dataclasses
import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calib.config import (
    CellConfig,
    Config,
    OutputConfig,
    Pair,
    SimLensConfig,
    StageConfig,
    _build,
    _check_sim_options,
    _Ctx,
    _f,
    parse_toml,
    read_config_text,
)
from calib.errors import ConfigError

__all__ = ["PnpConfig", "load_pnp_config", "parse_pnp_config", "default_pnp_config_path",
           "pnp_reference_table"]


@dataclass(frozen=True)
class SlideConfig:
    """``[slide]``: the calibration slide, one printed mark."""

    size_mm: float = _f("printed side of the mark's black square", unit="mm", lo=0.0,
                        lo_open=True, hi=100.0)
    id: int = _f("the mark's id", lo=0, hi=100_000)
    park_xy: Pair = _f("head position at which the head camera sees the slide's mark near "
                       "its image centre (nominal, within a few mm)", unit="mm")
    grip_mm: Pair = _f("where the nozzle grips the slide, relative to the mark (stage axes "
                       "as the slide lies)", unit="mm")
    family: str = _f("marker family", "tag36h11")
    backend: str = _f("detector backend", "opencv")


@dataclass(frozen=True)
class NozzleConfig:
    """``[nozzle]``: what is known of the nozzle before calibrating."""

    nominal_offset_mm: Pair = _f("θ axis relative to the head camera's image centre, from "
                                 "the drawings (must be within about half the head "
                                 "camera's field)", unit="mm")
    pick_theta_deg: float = _f("θ at which the slide is picked", 0.0, unit="deg",
                               lo=-360.0, hi=360.0)
    place_theta_deg: float = _f("θ at which it is put back (another angle makes the loop "
                                "closure sensitive to the θ axis)", 90.0, unit="deg",
                                lo=-360.0, hi=360.0)


@dataclass(frozen=True)
class PnpCameraConfig:
    """``[head_camera]`` / ``[bottom_camera]``."""

    source: str = _f("image source (the simulated cell renders it)", "sim", choices=("sim",))
    frames_per_point: int = _f("frames captured and averaged per point", 2, lo=1, hi=100)
    head_xy: Pair | None = _f("bottom camera: head position that puts the nozzle's θ axis "
                              "over its image centre (nominal)", None, unit="mm")
    flip: bool = _f("the image is mirrored (a camera looking up): flipped left-right "
                    "before detection", False)
    lens: SimLensConfig | None = _f("the camera's lens as calibrated (OpenCV's model, like "
                                    "[sim.lens]): detections are corrected to ideal pixels; "
                                    "absent = none", None)


@dataclass(frozen=True)
class StepsConfig:
    """``[steps]``: how many points each step takes and where."""

    down_n: int = _f("head camera grid: n × n points", 4, lo=2, hi=50)
    down_span_mm: Pair = _f("head camera grid extent (x, y) around the park place",
                            (6.0, 4.0), unit="mm")
    up_n: int = _f("bottom camera grid: n × n points", 4, lo=2, hi=50)
    up_span_mm: Pair = _f("bottom camera grid extent (x, y)", (5.0, 4.0), unit="mm")
    theta_deg: list[float] = _f("θ angles of the slide's circle",
                                [-150.0, -90.0, -30.0, 30.0, 90.0, 150.0], unit="deg")
    look_n: int = _f("head camera views of the placed slide (centre + a cross)", 5, lo=1,
                     hi=9)
    look_span_mm: float = _f("offset of the cross views", 1.5, unit="mm", lo=0.0, hi=50.0)
    tip_theta_deg: list[float] = _f("θ angles of the bare tip (empty = runout not measured)",
                                    [0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0],
                                    unit="deg")
    tip_diameter_mm: float = _f("nozzle tip diameter as the bottom camera sees it", 0.5,
                                unit="mm", lo=0.0, lo_open=True, hi=20.0)


@dataclass(frozen=True)
class PnpTolerancesConfig:
    """``[tolerances]``."""

    loop_mm: float = _f("largest loop-closure difference", 0.010, unit="mm", lo=0.0,
                        lo_open=True)
    slip_mm: float = _f("largest shift of the slide on the nozzle (the slip step)", 0.005,
                        unit="mm", lo=0.0, lo_open=True)
    max_rms_mm: float = _f("largest camera-fit RMS residual", 0.010, unit="mm", lo=0.0,
                           lo_open=True)


@dataclass(frozen=True)
class PnpFitConfig:
    """``[fit]``."""

    ransac_mm: float | None = _f("MSAC inlier threshold of the camera fits", 0.05, unit="mm",
                                 lo=0.0, lo_open=True)


@dataclass(frozen=True)
class SimCameraTruth:
    """``[sim.head_camera]`` / ``[sim.bottom_camera]``: a simulated camera's truth."""

    scale: float = _f("mm per pixel", unit="mm/px", lo=0.0, lo_open=True)
    width: int = _f("image width", 640, unit="px", lo=16, hi=20_000)
    height: int = _f("image height", 480, unit="px", lo=16, hi=20_000)
    theta_deg: float = _f("rotation of the image against the stage", 0.0, unit="deg",
                          lo=-360.0, hi=360.0)
    mirrored: bool = _f("handedness (a camera looking down: true; looking up: false)", True)
    center_xy: Pair = _f("head camera: where its image centre looks, relative to the head "
                         "reference; bottom camera: stage position its image centre sees",
                         (0.0, 0.0), unit="mm")
    lens: SimLensConfig | None = _f("the camera's true lens (OpenCV's model, like "
                                    "[sim.lens]); absent = none", None)


@dataclass(frozen=True)
class SimNozzleTruth:
    """``[sim.nozzle]``."""

    offset_mm: Pair = _f("true θ axis relative to the head reference", unit="mm")
    runout_mm: Pair = _f("true tip offset from the θ axis at θ = 0", (0.0, 0.0), unit="mm")
    grip_radius_mm: float = _f("the nozzle picks what lies within this distance", 1.0,
                               unit="mm", lo=0.0, lo_open=True)


@dataclass(frozen=True)
class SimSlideTruth:
    """``[sim.slide]``."""

    xy: Pair = _f("true position of the slide's mark on the bed", unit="mm")
    theta_deg: float = _f("true rotation of the slide", 0.0, unit="deg", lo=-180.0, hi=180.0)


@dataclass(frozen=True)
class PnpSimConfig:
    """``[sim]``: the simulated pick-and-place cell."""

    head_camera: SimCameraTruth = _f("head camera truth")
    bottom_camera: SimCameraTruth = _f("bottom camera truth")
    nozzle: SimNozzleTruth = _f("nozzle truth")
    slide: SimSlideTruth = _f("slide truth")
    transport: str = _f("inprocess or pty", "inprocess", choices=("inprocess", "pty"))
    time_scale: float = _f("wall seconds per simulated second", 1.0, lo=0.0, lo_open=True,
                           hi=100.0)
    seed: int = _f("seed of the image noise and of the stage's repeatability and faults "
                   "(unless sim.faults.seed is given)", 0, lo=0)
    exposure_ms: float = _f("exposure per frame", 5.0, unit="ms", lo=0.0, hi=10_000.0)
    blur_sigma: float = _f("optical blur σ", 1.0, unit="px", lo=0.0, hi=50.0)
    noise_sigma: float = _f("read noise σ", 2.0, unit="DN", lo=0.0, hi=1000.0)
    supersample: int = _f("render supersampling", 2, lo=1, hi=16)
    controller: dict[str, Any] = _f("keyword options of drivers.sim.SimController", {})
    faults: dict[str, Any] = _f("drivers.sim.Faults settings (repeatability_mm, ...)", {})


@dataclass(frozen=True)
class PnpConfig:
    """A whole, validated pick-and-place cell configuration."""

    stage: StageConfig = _f("the motion controller")
    slide: SlideConfig = _f("the calibration slide")
    nozzle: NozzleConfig = _f("the nozzle")
    head_camera: PnpCameraConfig = _f("the head camera")
    bottom_camera: PnpCameraConfig = _f("the bottom camera")
    steps: StepsConfig | None = _f("the steps", None)
    cell: CellConfig = _f("cell identity", None)
    fit: PnpFitConfig = _f("estimator", None)
    tolerances: PnpTolerancesConfig = _f("acceptance", None)
    output: OutputConfig = _f("output", None)
    sim: PnpSimConfig | None = _f("the simulated cell", None)
    path: Path | None = field(default=None, compare=False, repr=False)
    text: str = field(default="", compare=False, repr=False)
    sha256: str = field(default="", compare=False, repr=False)

    # the core Config's, which use only ``stage`` and ``path``
    is_simulated = Config.is_simulated
    resolve = Config.resolve


def _cross_check(ctx: _Ctx, cfg: PnpConfig) -> None:
    from calib.detect import BACKENDS
    from calib.detect.families import check_tag_id, cv_dictionary, resolve_family
    from calib.errors import InvalidInputError

    s = cfg.slide
    if s.backend not in BACKENDS:
        raise ctx.fail("slide.backend", f"expected one of {', '.join(BACKENDS)}, got "
                       f"{s.backend!r}")
    try:
        fam = resolve_family(s.family)
        if s.backend == "opencv":
            cv_dictionary(fam.name)
        check_tag_id(fam, s.id)
    except InvalidInputError as exc:
        raise ctx.fail("slide.family" if "famil" in str(exc) else "slide.id", str(exc)) from None
    if cfg.bottom_camera.head_xy is None:
        raise ctx.fail("bottom_camera.head_xy", "missing required key (expected [a, b]: head "
                       "position that puts the nozzle's θ axis over the bottom camera)")
    if cfg.stage.limits.theta is None:
        raise ctx.fail("stage.limits.theta", "the nozzle's θ axis is required (a range)")
    if cfg.is_simulated:
        if cfg.sim is None:
            raise ctx.fail("sim", "a sim:// stage needs the [sim] table")
        _check_sim_options(ctx, cfg.sim)  # type: ignore[arg-type]
    elif cfg.head_camera.source == "sim" or cfg.bottom_camera.source == "sim":
        raise ctx.fail("head_camera.source", "simulated cameras need the simulated stage "
                       "(stage.port = sim://...); real cameras are not supported yet")
    from calib.pnp.plan import plan_cell

    lim = cfg.stage.limits
    for p in plan_cell(cfg):
        for axis, v, rng in (("x", p.x, lim.x), ("y", p.y, lim.y), ("theta", p.theta, lim.theta)):
            if v is not None and not rng[0] <= v <= rng[1]:
                raise ctx.fail(f"stage.limits.{axis}", f"step {p.kind!r} (point {p.index}) "
                               f"needs {axis} = {v:.3f}, outside [{rng[0]:g}, {rng[1]:g}]: "
                               "check slide.park_xy, bottom_camera.head_xy, "
                               "nozzle.nominal_offset_mm and [steps]")


def lens_model(lens: SimLensConfig | None, size_wh: tuple[int, int]) -> Any:
    """A ``[... .lens]`` table as a :class:`calib.lens.Lens` (None when absent)."""
    if lens is None:
        return None
    from calib.lens import Lens

    return Lens.nominal(size_wh, f=lens.focal_px, cx=lens.cx, cy=lens.cy, k1=lens.k1,
                        k2=lens.k2, p1=lens.p1, p2=lens.p2, k3=lens.k3)


def camera_lens(cfg: "PnpConfig", which: str) -> Any:
    """The calibrated lens of the head (``"head"``) or bottom camera, or None."""
    cam = cfg.head_camera if which == "head" else cfg.bottom_camera
    if cam.lens is None or cfg.sim is None:
        return None
    t = cfg.sim.head_camera if which == "head" else cfg.sim.bottom_camera
    return lens_model(cam.lens, (t.width, t.height))


def parse_pnp_config(text: str, *, path: str | Path | None = None) -> PnpConfig:
    """Parse and validate a pick-and-place cell configuration.

    Raises
    ------
    ConfigError
        Syntax error, unknown key, wrong type, out-of-range value, or a planned head
        position outside the stage limits (the message names the file and key).
    """
    file = str(path) if path is not None else "<config>"
    ctx = _Ctx(file)
    table = parse_toml(text, file)
    cfg = _build(ctx, PnpConfig, table, "")
    cfg = dataclasses.replace(
        cfg, steps=cfg.steps if cfg.steps is not None else StepsConfig(),
        path=Path(path).resolve() if path is not None else None, text=text,
        sha256=hashlib.sha256(text.encode()).hexdigest(),
    )
    _cross_check(ctx, cfg)
    return cfg


def load_pnp_config(path: str | Path) -> PnpConfig:
    """Read and validate a pick-and-place cell configuration file."""
    p = Path(path)
    return parse_pnp_config(read_config_text(p), path=p)


def default_pnp_config_path() -> Path:
    """``configs/pnp_sim.toml`` (packaged copy first, then the repository's)."""
    here = Path(__file__).resolve().parent.parent
    for p in (here / "configs" / "pnp_sim.toml", here.parent / "configs" / "pnp_sim.toml"):
        if p.is_file():
            return p
    raise ConfigError("default pick-and-place configuration pnp_sim.toml not found")


def pnp_reference_table() -> str:
    """The configuration keys as a Markdown table (like ``python -m calib.config``)."""
    from calib.config import _rows

    rows = []
    for name, cls in (("slide", SlideConfig), ("nozzle", NozzleConfig),
                      ("head_camera", PnpCameraConfig), ("bottom_camera", PnpCameraConfig),
                      ("steps", StepsConfig), ("tolerances", PnpTolerancesConfig),
                      ("fit", PnpFitConfig), ("sim", PnpSimConfig)):
        rows.extend(_rows(cls, name))
    out = ["| key | type | unit | default | meaning |", "|---|---|---|---|---|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)
