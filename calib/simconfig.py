"""``[sim]``: the simulated cell of a session (the controller, the rendered camera, its truth).

A table of its own (beside :mod:`calib.config`'s, which re-exports it) with the same schema
helpers (:mod:`calib.configschema`, :mod:`calib.configcheck`). The camera's ground truth is
``[sim.truth]`` (the 2D map at the plate's height), ``[sim.lens]`` (its distortion) and
``[sim.camera]`` (a perspective camera: working distance, mounting tilt, the plate's
height); :func:`calib.rig.truth_transform` and :func:`calib.rig.truth_pinhole` turn them into
the maps the renderer and the solve's truth comparison use.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import Any

from calib.configcheck import _check_value, _Ctx
from calib.configschema import Pair, _f

__all__ = ["SimConfig", "SimTruthConfig", "SimLensConfig", "SimCameraConfig",
           "check_sim_options"]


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
class SimCameraConfig:
    """``[sim.camera]``: the simulated camera as a perspective camera (heights matter)."""

    working_distance_mm: float | None = _f(
        "a perspective camera: distance from its lens to the plane z = 0 along the optical "
        "axis (what it sees on a plane dz closer is dz / D larger); absent = orthographic "
        "(the same scale at every height, no keystone)", None, unit="mm", lo=1.0, hi=10_000.0)
    tilt_deg: Pair = _f("mounting tilt of the optical axis about the stage's X and Y axes "
                        "(needs working_distance_mm; at most 10): the image of a plane is "
                        "then a homography (keystone), and the stage point under the image "
                        "centre moves with the plane's height", (0.0, 0.0), unit="deg")
    looking: str = _f("the camera's side: down (over the stage) or up (under it: a bottom "
                      "camera; sim.truth.mirrored = false)", "down", choices=("down", "up"))


@dataclass(frozen=True)
class SimConfig:
    """``[sim]``: the simulated cell (stage controller + rendered camera)."""

    truth: SimTruthConfig = _f("ground truth: the 2D map at the plane z = 0 (at the image "
                               "centre, for a perspective camera: [sim.camera])")
    camera: SimCameraConfig | None = _f("the camera's perspective (working distance, tilt); "
                                        "absent = an orthographic camera", None)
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


#: SimController options the session sets itself from [stage] (still overridable).
_SIM_CONTROLLER_INTERNAL = ("faults", "clock")


def check_sim_options(ctx: _Ctx, sim: SimConfig) -> None:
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
