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
    LimitsConfig,
    OutputConfig,
    Pair,
    Range,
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
from calib.motionconfig import MotionConfig
from calib.pnp.spacer import SimSpacerTruth, SpacerConfig, check_spacer

__all__ = ["PnpConfig", "load_pnp_config", "refuse_todo", "parse_pnp_config",
           "default_pnp_config_path", "pnp_reference_table", "actuators", "actuator_tables"]


@dataclass(frozen=True)
class PnpLimitsConfig(LimitsConfig):
    """``[stage.limits]`` of a cell: the session's, and the nozzle's height range."""

    z: Range | None = _f("the nozzle's height range (larger is higher, as in OpenPnP); "
                         "absent = no Z axis (the nozzle never goes down)", None, unit="mm")


def _profile_names() -> tuple[str, ...]:
    from drivers.profiles import PROFILES

    return ("", *sorted(PROFILES))


@dataclass(frozen=True)
class PnpStageConfig(StageConfig):
    """``[stage]`` of a cell: the session's, with a controller profile and the head's axes.

    A profile (:mod:`drivers.profiles`) brings the firmware's defaults: the driver and its
    dialect, the rotation axis, the nozzles with their axis letters, Z's feed and settle,
    and the actuator templates; every key here, ``[heights]`` and ``[actuators.NAME]``
    (key by key) override them."""

    limits: PnpLimitsConfig = _f("soft limits")
    driver: str = _f("protocol of the controller; empty = the profile's (else grbl)", "",
                     choices=("", "grbl", "gcode"))
    profile: str = _f("controller profile (drivers.profiles): the firmware's driver, "
                      "dialect, axes, nozzles and actuator lines as defaults; empty = none "
                      "(GRBL, the vacuum on M8/M9)", "", choices=_profile_names())
    theta_axis: str = _f("controller letter of the nozzle's rotation axis; empty = the "
                         "profile's (else A)", "", choices=("", "A", "B", "C", "Z", "U", "V",
                                                            "W"))
    z_axis: str = _f("controller letter of the axis that lifts the nozzle (without "
                     "stage.nozzles or a profile)", "Z",
                     choices=("Z", "A", "B", "C", "U", "V", "W"))
    dialect: str = _f("gcode driver: the firmware's dialect; empty = the profile's (else "
                      "marlin)", "", choices=("", "marlin", "smoothieware"))
    nozzles: dict[str, Any] = _f("every nozzle of the head, a table by name ([stage.nozzles"
                                 ".N1] z_axis, z_sign, z_offset, rotation_axis; drivers.head), "
                                 "the first one active: two nozzles on one Z are "
                                 "configuration; empty = the profile's, else one nozzle N1 on "
                                 "stage.z_axis and stage.theta_axis", {})


@dataclass(frozen=True)
class HeightsConfig:
    """``[heights]``: the nozzle heights the steps go to (mm, larger is higher, inside
    ``stage.limits.z``). The nozzle moves sideways only at ``safe_z`` or above, except
    over the bottom camera inside ``bottom_camera.low_zone``."""

    safe_z: float = _f("the nozzle moves sideways only at or above this height (OpenPnP's "
                       "Safe Z): above everything on the bed", unit="mm")
    pick_z: float = _f("the nozzle tip touches the slide lying on the bed: the vacuum picks "
                       "it here", unit="mm")
    bottom_focus_z: float = _f("the slide on the nozzle is in focus over the bottom camera",
                               unit="mm")
    place_z: float | None = _f("where the slide is put back on the bed; absent = pick_z",
                               None, unit="mm")
    tip_focus_z: float | None = _f("the bare nozzle tip is in focus over the bottom camera; "
                                   "absent = bottom_focus_z", None, unit="mm")
    z_feed_mm_min: float | None = _f("feed of the Z moves; absent = stage.feed_mm_min", None,
                                     unit="mm/min", lo=0.0, lo_open=True)
    z_settle_s: float = _f("wait after a move that ends with Z (instead of stage.settle_s)",
                           0.0, unit="s", lo=0.0, hi=60.0)


@dataclass(frozen=True)
class LowZoneConfig:
    """``[bottom_camera.low_zone]``: where the nozzle may move sideways below safe Z (the
    bottom camera's view, where nothing stands): the head positions of the bottom camera's
    steps."""

    x: Range = _f("head x range", unit="mm")
    y: Range = _f("head y range", unit="mm")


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
    grip_radius_mm: float = _f("the nozzle holds the slide when its tip lands within this "
                               "distance of the grip point (the clear, flat grip area)", 1.0,
                               unit="mm", lo=0.0, lo_open=True, hi=20.0)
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
    name: str = _f("the nozzle calibrated (one of stage.nozzles)", "N1")
    offset_search_mm: float = _f("when the slide is not held at the nominal offset, pick "
                                 "again at offsets up to this far from it (a spiral, steps of "
                                 "slide.grip_radius_mm) until it is: the typed offset need "
                                 "only be good to this; 0 = no search", 3.0, unit="mm",
                                 lo=0.0, hi=20.0)


@dataclass(frozen=True)
class PnpCameraConfig:
    """``[head_camera]`` / ``[bottom_camera]``."""

    source: str = _f("image source: sim (rendered by the simulated cell, or a rehearsal's "
                     "from where the controller reports the head) or opencv (a real camera "
                     "through OpenCV; both cameras real, with a real stage.port)", "sim",
                     choices=("sim", "opencv"))
    device: int | str = _f("opencv: camera index (0, 1, ...), device path (/dev/video2) or "
                           "stream URL; `calib devices` lists them", 0)
    width: int = _f("opencv: frame width asked of the camera (required: the frames must "
                    "come at this size)", 0, unit="px", lo=0, hi=100_000)
    height: int = _f("opencv: frame height asked of the camera (required)", 0, unit="px",
                     lo=0, hi=100_000)
    fourcc: str = _f("opencv: pixel format asked of the camera, four characters such as "
                     "MJPG (most USB cameras give full resolution only in MJPG); empty = "
                     "the driver's", "")
    exposure: float | None = _f("opencv: CAP_PROP_EXPOSURE in the backend's units (V4L2: "
                                "100 µs steps), auto-exposure off; absent = automatic", None)
    flush_frames: int = _f("opencv: frames discarded before each capture (drivers buffer "
                           "frames exposed while the head was moving)", 2, lo=0, hi=100)
    id: str = _f("camera identifier recorded; empty = derived from the source", "")
    frames_per_point: int = _f("frames captured and averaged per point", 2, lo=1, hi=100)
    head_xy: Pair | None = _f("bottom camera: head position that puts the nozzle's θ axis "
                              "over its image centre (nominal)", None, unit="mm")
    flip: bool = _f("the printed mark reads only mirrored in this camera's image (a camera "
                    "looking up, or a driver or mirror that flips it): each frame is "
                    "flipped left-right for detection; positions stay in the camera's own "
                    "pixels. A view whose tags decode only the other way says \"set flip\"",
                    False)
    lens: SimLensConfig | None = _f("the camera's lens as calibrated (OpenCV's model, like "
                                    "[sim.lens]): detections are corrected to ideal pixels; "
                                    "absent = none", None)
    low_zone: LowZoneConfig | None = _f("bottom camera: where the nozzle may move sideways "
                                        "below safe Z while measuring there; absent = it "
                                        "rises to safe Z between the points", None)


@dataclass(frozen=True)
class StepsConfig:
    """``[steps]``: how many points each step takes and where."""

    down_n: int = _f("head camera grid: n × n points", 4, lo=2, hi=50)
    down_span_mm: Pair | None = _f("head camera grid extent (x, y) around the park place; "
                                   "absent = the whole field of view (the grid planned from "
                                   "the step's first points, calib.pnp.plan)", None, unit="mm")
    up_n: int = _f("bottom camera grid: n × n points", 4, lo=2, hi=50)
    up_span_mm: Pair | None = _f("bottom camera grid extent (x, y); absent = the whole field "
                                 "of view (inside bottom_camera.low_zone)", None, unit="mm")
    fill: float = _f("whole-field grids: fraction of each image side the marks' outlines "
                     "span (as calib session's pattern.fill)", 0.9, lo=0.2, hi=1.0)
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
    up_second_z: float | None = _f(
        "a second nozzle height of the up grid (step upz, the same head positions): the "
        "bottom camera measured at two heights knows parts of any thickness "
        "(CellCalibration.part_on_nozzle(part_mm=)); absent = one height", None, unit="mm")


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
    model: str = _f("camera model of the head and bottom camera steps: auto (a lens, a "
                    "tilted camera's keystone, per camera when its data need them: the "
                    "session's model selection), similarity (neither), keystone, "
                    "lens_similarity, lens_keystone, lens_similarity_k3, lens_keystone_k3",
                    "auto", choices=("auto", "similarity", "keystone", "lens_similarity",
                                     "lens_keystone", "lens_similarity_k3",
                                     "lens_keystone_k3"))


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
    working_distance_mm: float | None = _f(
        "a perspective camera: distance from its lens to the plane at z_mm along the optical "
        "axis (what it sees closer is larger); absent = orthographic (the same scale at "
        "every height)", None, unit="mm", lo=1.0, hi=10_000.0)
    tilt_deg: Pair = _f("mounting tilt of the optical axis about the stage's X and Y axes "
                        "(needs working_distance_mm)", (0.0, 0.0), unit="deg")
    z_mm: float | None = _f("height (the nozzle's z) at which scale, theta_deg and center_xy "
                            "hold at the image centre; absent = the slide's top (sim.slide.top_z, "
                            "else heights.pick_z) for the head camera, heights.bottom_focus_z "
                            "for the bottom camera, 0 without [heights]", None, unit="mm")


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
    top_z: float | None = _f("height of the slide's top surface: the nozzle picks it only with "
                             "the tip at it (within 1 mm below, 0.3 mm above); absent = at any "
                             "height", None, unit="mm")


@dataclass(frozen=True)
class PnpSimConfig:
    """``[sim]``: the simulated pick-and-place cell."""

    head_camera: SimCameraTruth = _f("head camera truth")
    bottom_camera: SimCameraTruth = _f("bottom camera truth")
    nozzle: SimNozzleTruth = _f("nozzle truth")
    slide: SimSlideTruth = _f("slide truth")
    spacer: SimSpacerTruth | None = _f("the spacer's truth (calib.pnp.spacer)", None)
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

    stage: PnpStageConfig = _f("the motion controller")
    slide: SlideConfig = _f("the calibration slide")
    nozzle: NozzleConfig = _f("the nozzle")
    head_camera: PnpCameraConfig = _f("the head camera")
    bottom_camera: PnpCameraConfig = _f("the bottom camera")
    steps: StepsConfig | None = _f("the steps", None)
    cell: CellConfig = _f("cell identity", None)
    fit: PnpFitConfig = _f("estimator", None)
    tolerances: PnpTolerancesConfig = _f("acceptance", None)
    output: OutputConfig = _f("output", None)
    heights: HeightsConfig | None = _f("the nozzle heights (needs stage.limits.z)", None)
    motion: MotionConfig = _f("moves onto the measuring points (one-sided approach, "
                              "backlash, settling: calib.pnp.motion)", None)
    actuators: dict[str, Any] = _f("the head's actuators: vacuum (on/off templates, dwell, "
                                   "optional sense), optional blow_off (drivers.actuators)",
                                   {})
    spacer: SpacerConfig | None = _f("a spacer beside the park place: the head camera "
                                     "measured at a second height (calib.pnp.spacer)", None)
    sim: PnpSimConfig | None = _f("the simulated cell", None)
    path: Path | None = field(default=None, compare=False, repr=False)
    text: str = field(default="", compare=False, repr=False)
    sha256: str = field(default="", compare=False, repr=False)

    # the core Config's, which use only ``stage`` and ``path``
    is_simulated = Config.is_simulated
    resolve = Config.resolve

    def profile_obj(self) -> Any:
        """The controller profile (:class:`drivers.profiles.Profile`), or None."""
        if not self.stage.profile:
            return None
        from drivers.profiles import get_profile

        return get_profile(self.stage.profile)

    def sim_axes(self) -> tuple[str, dict[str, Any]]:
        """The simulated controller's axis letters and travel: X, Y, every nozzle's Z and
        rotation axis (the profile's simulator's own, then these ranges on top)."""
        lim = self.stage.limits
        opts = self.driver_options()
        travel: dict[str, Any] = {"X": lim.x, "Y": lim.y}
        nozzles = opts.get("head", {}).get("nozzles", [])
        rots = {n.get("rotation_axis") or opts.get("theta_axis", "A") for n in nozzles} or \
            {opts.get("theta_axis", "A")}
        if lim.theta is not None:
            travel.update(dict.fromkeys(sorted(rots), lim.theta))
        if lim.z is not None:
            for n in nozzles:
                sign, off = int(n.get("z_sign", 1)), float(n.get("z_offset", 0.0))
                a, b = sorted(((lim.z[0] - off) * sign, (lim.z[1] - off) * sign))
                lo, hi = travel.get(n["z_axis"], (a, b))
                travel[n["z_axis"]] = (max(lo, a), min(hi, b))
        order = "XYZABCUVW"
        prof = self.profile_obj()
        letters = set(travel) | {"Z"} | (set(prof.axes) if prof is not None else set())
        if prof is not None:
            travel = {**dict(prof.sim.get("travel", {})), **travel}
        return "".join(a for a in order if a in letters), travel

    def driver_options(self, time_scale: float = 1.0) -> dict[str, Any]:
        """The stage driver's options beyond the session's: the profile's defaults, the
        rotation axis letter, the dialect, the head (Safe Z, the nozzles' axes, the low
        zone) and the actuators (the profile's, overridden key by key)."""
        head: dict[str, Any] | None = None
        h = self.heights
        if h is not None and self.stage.limits.z is not None:
            zone = self.bottom_camera.low_zone
            head = {"safe_z": h.safe_z, "z_settle_s": h.z_settle_s * time_scale,
                    "low_zones": [] if zone is None else [
                        {"name": "bottom_camera", "x": list(zone.x), "y": list(zone.y)}]}
            if h.z_feed_mm_min is not None:
                head["z_feed"] = h.z_feed_mm_min
            if self.stage.nozzles:
                head["nozzles"] = nozzle_list(self.stage.nozzles)
        more: dict[str, Any] = {}
        if self.stage.theta_axis:
            more["theta_axis"] = self.stage.theta_axis
        if self.stage.driver == "gcode" and self.stage.dialect:
            more["dialect"] = self.stage.dialect
        prof = self.profile_obj()
        if prof is None:
            opts = {"theta_axis": "A", **more, "actuators": actuator_tables(self)}
            if head is not None:
                head.setdefault("z_settle_s", 0.0)
                head.setdefault("nozzles", [{"name": "N1", "z_axis": self.stage.z_axis,
                                             "rotation_axis": opts["theta_axis"]}])
                opts["head"] = head
            if self.stage.driver == "gcode":
                opts.setdefault("dialect", "marlin")
            return opts
        lim = self.stage.limits
        limits = {"x": list(lim.x), "y": list(lim.y), "max_feed": lim.max_feed_mm_min,
                  **({"theta": list(lim.theta)} if lim.theta is not None else {}),
                  **({"z": list(lim.z)} if lim.z is not None else {})}
        opts = prof.stage_options(limits=limits, head=head, actuators=self.actuators, **more)
        if head is None:
            opts.pop("head", None)
        elif "z_settle_s" in prof.head and h is not None and not h.z_settle_s:
            opts["head"]["z_settle_s"] = prof.head["z_settle_s"].value * time_scale
        for key in ("baudrate", "settle_s", "feed", "command_timeout_s"):
            opts.pop(key, None)  # (the configuration's own, set by calib.rig)
        return opts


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
    _check_heights(ctx, cfg)
    _check_head(ctx, cfg)
    actuators(cfg, ctx)  # (templates and sense checked now, named by key)
    if cfg.is_simulated:
        if cfg.sim is None:
            raise ctx.fail("sim", "a sim:// stage needs the [sim] table")
        _check_sim_options(ctx, cfg.sim)  # type: ignore[arg-type]
    from calib.pnp.cameras import check_cameras

    check_cameras(ctx, cfg)
    if cfg.sim is not None:
        _check_perspective(ctx, cfg.sim)
    _check_second_height(ctx, cfg)
    from calib.pnp.motion import check_cell_plan
    check_spacer(ctx, cfg)
    from calib.pnp.plan import BOTTOM_STEPS, plan_cell

    lim = cfg.stage.limits
    zone = cfg.bottom_camera.low_zone
    plan = plan_cell(cfg)
    if zone is not None:
        for axis, rng, lrng in (("x", zone.x, lim.x), ("y", zone.y, lim.y)):
            if rng[0] < lrng[0] or rng[1] > lrng[1]:
                raise ctx.fail(f"bottom_camera.low_zone.{axis}", f"{list(rng)} must lie inside "
                               f"`stage.limits.{axis}` = {list(lrng)}")
        for p in plan:
            if p.kind in BOTTOM_STEPS and not (zone.x[0] <= p.x <= zone.x[1]
                                               and zone.y[0] <= p.y <= zone.y[1]):
                raise ctx.fail("bottom_camera.low_zone", f"step {p.kind!r} (point {p.index}) "
                               f"measures at head ({p.x:.3f}, {p.y:.3f}), outside the low zone "
                               f"x {list(zone.x)}, y {list(zone.y)}: the zone must hold every "
                               "head position over the bottom camera (check "
                               "bottom_camera.head_xy and [steps])")
    for p in plan:
        for axis, v, rng in (("x", p.x, lim.x), ("y", p.y, lim.y), ("theta", p.theta, lim.theta)):
            if v is not None and not rng[0] <= v <= rng[1]:
                raise ctx.fail(f"stage.limits.{axis}", f"step {p.kind!r} (point {p.index}) "
                               f"needs {axis} = {v:.3f}, outside [{rng[0]:g}, {rng[1]:g}]: "
                               "check slide.park_xy, bottom_camera.head_xy, "
                               "nozzle.nominal_offset_mm and [steps]")
    check_cell_plan(ctx, cfg, plan)


def _check_heights(ctx: _Ctx, cfg: "PnpConfig") -> None:
    """The heights against the Z limits and Safe Z (each error names its key)."""
    zlim, h = cfg.stage.limits.z, cfg.heights
    if zlim is None:
        if h is not None:
            raise ctx.fail("stage.limits.z", "missing: [heights] needs the nozzle's height "
                           "range (expected [lo, hi] in mm)")
        if cfg.bottom_camera.low_zone is not None:
            raise ctx.fail("bottom_camera.low_zone", "a low zone needs a Z axis "
                           "(stage.limits.z and [heights])")
        return
    if h is None:
        raise ctx.fail("heights", "missing required table [heights]: a stage with a Z axis "
                       "(stage.limits.z) needs safe_z, pick_z and bottom_focus_z")
    lo, hi = zlim
    for key in ("safe_z", "pick_z", "place_z", "bottom_focus_z", "tip_focus_z"):
        v = getattr(h, key)
        if v is None:
            continue
        if v < lo:
            raise ctx.fail(f"heights.{key}", f"{v:g} mm is below the Z limit (stage.limits.z "
                           f"= [{lo:g}, {hi:g}]): the nozzle cannot go that low")
        if v > hi:
            raise ctx.fail(f"heights.{key}", f"{v:g} mm is above the Z limit (stage.limits.z "
                           f"= [{lo:g}, {hi:g}])")
    for key in ("pick_z", "place_z"):
        v = getattr(h, key)
        if v is not None and h.safe_z < v:
            raise ctx.fail("heights.safe_z", f"{h.safe_z:g} mm is below heights.{key} = {v:g} "
                           "mm: Safe Z must clear the slide the nozzle works on (it moves "
                           "sideways only at or above it)")


def _check_second_height(ctx: _Ctx, cfg: PnpConfig) -> None:
    """``steps.up_second_z``: a Z axis, inside its limits, apart from bottom_focus_z."""
    z2 = cfg.steps.up_second_z
    if z2 is None:
        return
    if cfg.heights is None or cfg.stage.limits.z is None:
        raise ctx.fail("steps.up_second_z", "a second height needs a Z axis (stage.limits.z "
                       "and [heights])")
    from calib.height import check_heights

    try:
        check_heights([cfg.heights.bottom_focus_z, z2], key="steps.up_second_z",
                      z_limits=cfg.stage.limits.z)
    except ConfigError as exc:
        raise ctx.fail("steps.up_second_z", str(exc).split(": ", 1)[1]) from None
    if z2 > cfg.heights.safe_z:
        raise ctx.fail("steps.up_second_z", f"{z2:g} mm is above heights.safe_z = "
                       f"{cfg.heights.safe_z:g} mm")


def _check_perspective(ctx: _Ctx, sim: PnpSimConfig) -> None:
    """A simulated camera's tilt needs a working distance; tilts stay small."""
    for which in ("head_camera", "bottom_camera"):
        t = getattr(sim, which)
        tilt = [float(v) for v in t.tilt_deg]
        if any(abs(v) > 10.0 for v in tilt):
            raise ctx.fail(f"sim.{which}.tilt_deg", f"{tilt} deg: a mounting tilt is a few "
                           "tenths of a degree (at most 10)")
        if any(tilt) and t.working_distance_mm is None:
            raise ctx.fail(f"sim.{which}.tilt_deg", "a tilt needs a perspective camera: set "
                           f"sim.{which}.working_distance_mm")


def nozzle_list(table: dict[str, Any]) -> list[dict[str, Any]]:
    """``[stage.nozzles]`` (a table per nozzle, by name) as drivers.head's list."""
    return [{"name": str(k), **(v if isinstance(v, dict) else {})} for k, v in table.items()]


def _check_head(ctx: _Ctx, cfg: "PnpConfig") -> None:
    """The head as the driver will take it (drivers.head: nozzles, Safe Z, the low zone)."""
    from drivers.errors import StageConfigError
    from drivers.head import Head

    opts = cfg.driver_options()
    if any(not isinstance(n, dict) for n in cfg.stage.nozzles.values()):
        raise ctx.fail("stage.nozzles", "expected a table per nozzle ([stage.nozzles.N1] "
                       "z_axis = ..., rotation_axis = ...)")
    names = [n["name"] for n in opts.get("head", {}).get("nozzles", [])] or ["N1"]
    if cfg.nozzle.name not in names:
        raise ctx.fail("nozzle.name", f"{cfg.nozzle.name!r} is not a nozzle of the head "
                       f"(stage.nozzles: {', '.join(names)})")
    if "head" not in opts:
        if cfg.stage.nozzles:
            raise ctx.fail("stage.nozzles", "nozzles need a Z axis (stage.limits.z and "
                           "[heights])")
        return
    try:
        Head.from_mapping(opts["head"])
    except StageConfigError as exc:
        key = "stage.nozzles" if "nozzle" in str(exc) else "heights.safe_z"
        raise ctx.fail(key, str(exc)) from None


#: The actuators of a cell without a profile: the vacuum valve on GRBL's flood-coolant
#: output (``M8`` / ``M9``), what the simulated world listens to.
DEFAULT_ACTUATORS: dict[str, dict[str, Any]] = {"vacuum": {"on": "M8", "off": "M9"}}


def actuator_tables(cfg: "PnpConfig") -> dict[str, dict[str, Any]]:
    """The actuator tables: the profile's (else :data:`DEFAULT_ACTUATORS`), each
    overridden key by key by ``[actuators]`` (a profile's ``sense`` table too)."""
    prof = cfg.profile_obj()
    if prof is not None:
        lim = cfg.stage.limits
        safe = {"safe_z": cfg.heights.safe_z if cfg.heights is not None else 0.0}
        return dict(prof.stage_options(limits={"x": list(lim.x), "y": list(lim.y)},
                                       head=safe, actuators=cfg.actuators)
                    .get("actuators", {}))
    out = {k: dict(v) for k, v in DEFAULT_ACTUATORS.items()}
    for name, table in cfg.actuators.items():
        if not isinstance(table, dict):
            out[name] = table  # (refused with its key by actuators())
            continue
        out[name] = {**out.get(name, {}), **table}
    return out


def actuators(cfg: "PnpConfig", ctx: "_Ctx | None" = None) -> dict[str, Any]:
    """The cell's actuators (:class:`drivers.actuators.Actuator` by name), checked.

    Raises
    ------
    ConfigError
        A template without its value, a bad sense, no ``vacuum`` (the key named).
    """
    from drivers.actuators import actuators_from_mapping
    from drivers.errors import StageConfigError

    ctx = ctx or _Ctx(str(cfg.path) if cfg.path else "<config>")
    try:
        acts = actuators_from_mapping(actuator_tables(cfg), where="actuators")
    except StageConfigError as exc:
        key, _, msg = str(exc).partition(": ")
        raise ctx.fail(key if key.startswith("actuators") else "actuators",
                       msg if key.startswith("actuators") else str(exc)) from None
    if "vacuum" not in acts:
        raise ctx.fail("actuators.vacuum", "missing: the nozzle's vacuum (on = ..., off = ...)")
    return acts


def _resolved_stage(ctx: _Ctx, st: PnpStageConfig) -> PnpStageConfig:
    """``stage`` with the driver taken from the profile (or GRBL) when not given."""
    if not st.profile:
        return dataclasses.replace(st, driver=st.driver or "grbl")
    from drivers.profiles import get_profile

    prof = get_profile(st.profile)
    if st.driver and st.driver != prof.driver:
        raise ctx.fail("stage.driver", f"{st.driver!r}, but profile {st.profile!r} speaks "
                       f"{prof.driver!r}: leave stage.driver out (the profile's) or choose "
                       "another profile")
    return dataclasses.replace(st, driver=prof.driver)


def lens_model(lens: SimLensConfig | None, size_wh: tuple[int, int]) -> Any:
    """A ``[... .lens]`` table as a :class:`calib.lens.Lens` (None when absent)."""
    if lens is None:
        return None
    from calib.lens import Lens

    return Lens.nominal(size_wh, f=lens.focal_px, cx=lens.cx, cy=lens.cy, k1=lens.k1,
                        k2=lens.k2, p1=lens.p1, p2=lens.p2, k3=lens.k3)


def true_pinhole(cfg: "PnpConfig", which: str, matrix: Any) -> Any:
    """The simulated camera's perspective truth (:class:`calib.pinhole.Pinhole`) from its
    2D truth ``matrix`` (ideal px → head frame / stage at ``z_mm``), or None for an
    orthographic one (no ``working_distance_mm``)."""
    if cfg.sim is None:
        return None
    t = cfg.sim.head_camera if which == "head" else cfg.sim.bottom_camera
    if t.working_distance_mm is None:
        return None
    from calib.pinhole import camera_from_map

    return camera_from_map(matrix, ((t.width - 1) / 2.0, (t.height - 1) / 2.0),
                           z_ref=sim_camera_z(cfg, which),
                           working_distance_mm=float(t.working_distance_mm),
                           looking="down" if which == "head" else "up",
                           tilt_deg=tuple(float(v) for v in t.tilt_deg))


def sim_camera_z(cfg: "PnpConfig", which: str) -> float:
    """The height at which a simulated camera's 2D truth holds (``sim.*_camera.z_mm``)."""
    t = cfg.sim.head_camera if which == "head" else cfg.sim.bottom_camera  # type: ignore[union-attr]
    if t.z_mm is not None:
        return float(t.z_mm)
    if which == "head" and cfg.sim.slide.top_z is not None:  # type: ignore[union-attr]
        return float(cfg.sim.slide.top_z)  # type: ignore[union-attr]
    h = cfg.heights
    if h is None:
        return 0.0
    return float(h.pick_z if which == "head" else h.bottom_focus_z)


def camera_lens(cfg: "PnpConfig", which: str) -> Any:
    """The calibrated lens of the head (``"head"``) or bottom camera, or None."""
    from calib.pnp.cameras import camera_size

    cam = cfg.head_camera if which == "head" else cfg.bottom_camera
    if cam.lens is None:
        return None
    size = camera_size(cfg, which)
    return None if size is None else lens_model(cam.lens, size)


#: A value left to fill in (``calib import-openpnp`` writes ``"TODO: what it is"``).
TODO_MARK = "TODO"


def refuse_todo(ctx: _Ctx, table: dict[str, Any], prefix: str = "") -> None:
    """Refuse a configuration with a value still marked ``"TODO..."``, naming its key.

    ``calib import-openpnp`` writes what the machine.xml does not say as ``"TODO: ..."``:
    such a file must not run until every one is filled in.
    """
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            refuse_todo(ctx, v, key + ".")
        elif isinstance(v, str) and v.strip().startswith(TODO_MARK):
            raise ctx.fail(key, f"not filled in yet: {v.strip()!r}; replace it with the "
                           "value (calib import-openpnp could not find it in the machine.xml)")
        elif isinstance(v, list) and any(isinstance(x, str) and x.strip().startswith(TODO_MARK)
                                         for x in v):
            raise ctx.fail(key, f"not filled in yet: {v!r}; replace the TODO with the value")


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
    session = [k for k in ("camera", "mark", "pattern", "mount") if k in table]
    if session and "slide" not in table:  # a camera-to-stage session's configuration
        raise ConfigError(f"{file}: this is a session configuration (it has [{session[0]}] "
                          f"and no [slide]): use `calib session {file}`")
    refuse_todo(ctx, table)
    cfg = _build(ctx, PnpConfig, table, "")
    cfg = dataclasses.replace(cfg, stage=_resolved_stage(ctx, cfg.stage))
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
    for name, cls in (("stage", PnpStageConfig), ("heights", HeightsConfig),
                      ("slide", SlideConfig), ("nozzle", NozzleConfig),
                      ("head_camera", PnpCameraConfig), ("bottom_camera", PnpCameraConfig),
                      ("steps", StepsConfig), ("spacer", SpacerConfig),
                      ("tolerances", PnpTolerancesConfig), ("fit", PnpFitConfig),
                      ("motion", MotionConfig), ("sim", PnpSimConfig)):
        rows.extend(_rows(cls, name))
    rows.append(("`actuators.NAME`", "table", "", str(DEFAULT_ACTUATORS),
                 "an actuator: on/off (or states) G-code templates, their values, dwell_s, "
                 "optional sense (read, pattern, holding_below/above); vacuum required, "
                 "blow_off optional (drivers.actuators)"))
    out = ["| key | type | unit | default | meaning |", "|---|---|---|---|---|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)
