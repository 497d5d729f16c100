"""The rig a procedure drives: its stage, its cameras and, when simulated, the simulator.

Both procedures open their hardware here: ``calib session`` one camera
(:func:`session_cameras`), ``calib cell`` the head and bottom cameras of the
pick-and-place cell (:func:`calib.pnp.simcell.scene_cameras`). :func:`open_rig` starts the
simulator of a simulated configuration (``stage.port = "sim://..."``), opens the stage
with the configuration's limits, feed, settle and timeout (a driver's message that asks
for a method call comes out in the configuration's words), opens the cameras (a camera
that does not open is named with the key to check) and closes everything, in reverse
order, whatever happens. The session's simulated camera's ground truth
(:func:`truth_transform`, :func:`truth_lens`) and the metadata a configuration gives to
``session.json`` (:func:`cell_meta`) live here too.
"""

from __future__ import annotations

import contextlib
import math
import uuid
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from calib.camera import Camera, FolderCamera, OpenCVCamera, SimCamera
from calib.config import Config
from calib.errors import CameraError, ConfigError
from calib.transform import Transform2D

__all__ = ["Rig", "open_rig", "open_stage_for", "start_simulator", "stage_limits",
           "session_cameras", "truth_transform", "truth_lens", "truth_pinhole", "cell_meta",
           "is_rehearsal"]

#: ``cameras(cfg, controller, stage, time_scale) -> {name: Camera}``: the cameras of a rig,
#: made once the stage is open (a simulated camera renders where the stage is).
CameraFactory = Callable[[Any, Any, Any, float], Mapping[str, Camera]]


@dataclass
class Rig:
    """An open rig: the stage and the cameras (by name), and the simulator when simulated.

    Attributes
    ----------
    stage : drivers.base.Stage
    cameras : dict of str to Camera
        ``{"camera": ...}`` for a session; ``{"head": ..., "bottom": ...}`` for a cell.
    controller : drivers.sim.SimController or None
    world : drivers.sim.world.World or None
        A simulated pick-and-place cell's bed and nozzle.
    settle_wall_s : float
        Settle time per move, wall seconds.
    time_scale : float
        Wall seconds per simulated second (1 for a real cell).
    moves : int
        Moves made so far (the settle time's account).
    sight_moves, sight_settle_s, sight_exposure_s : int, float, float
        Moves that settled by sight (:mod:`calib.settle`, no fixed settle), the wall seconds
        they waited, and the exposure of the frames looked at while waiting (counted as
        settle, not exposure).
    """

    stage: Any
    cameras: dict[str, Camera]
    controller: Any = None
    settle_wall_s: float = 0.0
    time_scale: float = 1.0
    moves: int = 0
    world: Any = None
    _closers: list[Callable[[], None]] = field(default_factory=list)
    sight_moves: int = 0
    sight_settle_s: float = 0.0
    sight_exposure_s: float = 0.0

    @property
    def camera(self) -> Camera:
        """The camera of a one-camera rig (a session's)."""
        if len(self.cameras) != 1:
            raise AttributeError(f"this rig has {len(self.cameras)} cameras "
                                 f"({', '.join(self.cameras)}): name one (rig.cameras[...])")
        return next(iter(self.cameras.values()))

    def true_position(self) -> tuple[float, float, float | None] | None:
        """Simulated cells: where the stage really is."""
        return None if self.controller is None else tuple(self.controller.true_position)

    def accounted_s(self) -> dict[str, float]:
        """Motion, settle and exposure time accounted so far (wall seconds); with settling
        by sight its points, their waits and what the fixed settle would have taken.

        The motion time is the simulator's own on a simulated cell; on a real stage it is
        the driver's prediction from the controller's rates and accelerations
        (``motion_predicted`` = 1), NaN if the driver has none."""
        if self.controller is not None:
            motion, predicted = float(self.controller.motion_time_s) * self.time_scale, 0.0
        else:
            motion = float(getattr(self.stage, "motion_predicted_s", math.nan))
            predicted = 1.0
        exposure = sum(float(c.exposure_accounted_s) for c in self.cameras.values())
        settle = (self.moves - self.sight_moves) * self.settle_wall_s + self.sight_settle_s
        return {"motion_s": motion, "settle_s": settle,
                "exposure_s": exposure - self.sight_exposure_s, "motion_predicted": predicted,
                "sight_points": float(self.sight_moves), "sight_settle_s": self.sight_settle_s,
                "settle_fixed_s": self.sight_moves * self.settle_wall_s}

    def render_s(self) -> float:
        """Wall seconds the simulated cameras spent rendering (0 for real ones)."""
        return sum(float(getattr(c, "render_s", 0.0)) for c in self.cameras.values())

    def close(self) -> None:
        for fn in reversed(self._closers):
            with contextlib.suppress(Exception):
                fn()
        self._closers.clear()


def stage_limits(cfg: Any) -> Any:
    """The configuration's ``[stage.limits]`` as :class:`drivers.base.Limits`."""
    from drivers.base import Limits

    lim = cfg.stage.limits
    z = getattr(lim, "z", None)
    return Limits(x=lim.x, y=lim.y, theta=lim.theta, max_feed=lim.max_feed_mm_min,
                  **({"z": z} if z is not None else {}))


def open_stage_for(cfg: Any, url: str, time_scale: float) -> Any:
    """Open the configuration's stage at ``url`` (the simulator's, or ``stage.port``).

    A driver's message that asks for a method call is reworded in the configuration's
    words; a real port that does not open is noted with ``stage.port`` and how to list
    the serial ports.
    """
    from drivers import open_stage
    from drivers.errors import StageError

    opts: dict[str, Any] = {"limits": stage_limits(cfg), "baudrate": cfg.stage.baud,
                            "settle_s": cfg.stage.settle_s * time_scale,
                            "feed": cfg.stage.feed_mm_min,
                            "command_timeout_s": cfg.stage.timeout_s}
    if cfg.is_simulated:
        opts["time_scale"] = time_scale
    more = getattr(cfg, "driver_options", None)  # a cell: its head, axis letters, actuators
    if more is not None:
        opts.update(more(time_scale))
    try:
        return open_stage(cfg.stage.driver, url, **opts)
    except StageError as exc:
        new = _reworded(exc, cfg)
        if not cfg.is_simulated:
            (new or exc).add_note(f"`stage.port` = {cfg.stage.port!r} in {cfg.path}; the "
                                  "serial ports of this computer: calib devices (or python "
                                  "-m serial.tools.list_ports)")
        if new is not None:
            raise new from None
        raise


def session_cameras(cfg: Config, controller: Any, stage: Any, time_scale: float,
                    ) -> dict[str, Camera]:
    """The one camera of a ``calib session`` configuration (``[camera]``)."""
    return {"camera": _make_camera(cfg, controller, time_scale, stage)}


@contextlib.contextmanager
def open_rig(cfg: Any, cameras: CameraFactory | None = None, *,
             world: Any = None) -> Iterator[Rig]:
    """Open the stage and cameras of a configuration (the simulator too, when simulated).

    ``camera.source = "sim"`` with a real stage is a rehearsal: the mark is rendered where
    the stage reports it is, so a session's motion can be tried on the machine before a
    camera is fitted.

    Parameters
    ----------
    cfg : calib.config.Config or calib.pnp.config.PnpConfig
    cameras : callable, optional
        Makes the cameras once the stage is open (default :func:`session_cameras`).
    world : drivers.sim.world.World, optional
        A simulated pick-and-place cell's world: attached to the simulator (it listens
        to the vacuum commands) and kept as :attr:`Rig.world`.

    Raises
    ------
    ConfigError
        Simulator options the controller rejects.
    drivers.errors.StageError
        The stage cannot be opened.
    CameraError
        A camera does not open (noted with the configuration key to check).
    """
    from drivers.errors import StageError

    make = cameras if cameras is not None else session_cameras
    time_scale = 1.0
    controller = None
    closers: list[Callable[[], None]] = []
    url = cfg.stage.port
    try:
        if cfg.is_simulated:
            assert cfg.sim is not None
            controller, url, time_scale, sim_closer = start_simulator(cfg)
            closers.append(sim_closer)
            if world is not None:
                world.attach(controller)
        stage = open_stage_for(cfg, url, time_scale)  # opened
        closers.append(stage.close)
        cams = dict(make(cfg, controller, stage, time_scale))
        for name, camera in cams.items():
            try:
                camera.open()
            except CameraError as exc:
                exc.add_note(_camera_hint(cfg, name))
                raise
            closers.append(camera.close)
        rig = Rig(stage, cams, controller, cfg.stage.settle_s * time_scale, time_scale, 0,
                  world, closers)
    except BaseException:
        for fn in reversed(closers):
            with contextlib.suppress(Exception):
                fn()
        raise
    try:
        yield rig
    except StageError as exc:
        new = _reworded(exc, cfg)
        if new is None:
            raise
        raise new from None
    finally:
        rig.close()


def _reworded(exc: Exception, cfg: Config) -> Exception | None:
    """The same error in the configuration's words, or None when it needs none."""
    worded = _config_words(str(exc), cfg)
    if worded == str(exc):
        return None
    new = type(exc)(worded)
    for note in getattr(exc, "__notes__", ()):
        new.add_note(note)
    return new


def _config_words(message: str, cfg: Config) -> str:
    """A driver message that asks for a method call, in the configuration's words."""
    if cfg.stage.home:
        key = (f"the stage needs homing again: check the controller (`stage.home` = true in "
               f"{cfg.path} homes it at the start of the next run)")
    else:
        key = (f"set `stage.home = true` in {cfg.path} so that calib homes the stage before "
               "moving (or clear the alarm at the controller)")
    for lib in ("call home() (or unlock()) first", "call home() first"):
        message = message.replace(lib, key)
    return message


def _camera_hint(cfg: Any, name: str) -> str:
    key = "camera" if name == "camera" else f"{name}_camera"
    c = getattr(cfg, key)
    if c.source == "folder":
        return f"`{key}.folder` = {c.folder!r} in {cfg.path}"
    return (f"`{key}.device` = {getattr(c, 'device', None)!r} in {cfg.path} (an index, a "
            "device path such as /dev/video2, or a stream URL); the cameras of this computer "
            "and the resolutions they give: calib devices")


def start_simulator(cfg: Any) -> tuple[Any, str, float, Callable[[], None]]:
    """Start the simulated controller of a simulated configuration.

    Returns the controller, the URL to open it by (``sim://...`` or a pty), the time
    scale and the function that stops it.
    """
    import drivers.sim as dsim
    from drivers.errors import StageConfigError

    assert cfg.sim is not None
    lim = cfg.stage.limits
    sim = cfg.sim
    axes_of = getattr(cfg, "sim_axes", None)  # a cell: its head's axis letters and ranges
    axes, travel = axes_of() if axes_of is not None else (
        "XYZA" if lim.theta is not None else "XYZ",
        {"X": lim.x, "Y": lim.y, **({"A": lim.theta} if lim.theta else {})})
    opts: dict[str, Any] = {
        "axes": axes, "travel": travel,
        "homing": cfg.stage.home, "time_scale": sim.time_scale,
        "max_rate_mm_min": {"X": lim.max_feed_mm_min, "Y": lim.max_feed_mm_min},
    }
    opts.update(sim.controller)
    profile = getattr(cfg, "profile_obj", lambda: None)()  # its simulator speaks its dialect
    try:
        # one seed for the whole simulated run: the stage's repeatability and faults follow
        # sim.seed unless sim.faults sets its own (runs meant to differ drew the same stage
        # errors, and the spread of their results said nothing about the stage's share)
        faults = dsim.Faults(**{"seed": sim.seed, **sim.faults})
    except TypeError as exc:
        raise ConfigError(f"{cfg.path}: `sim.faults`: {exc}") from None
    except StageConfigError as exc:
        raise ConfigError(f"{cfg.path}: `sim.{exc}`") from None
    try:
        make = profile.simulator if profile is not None else dsim.SimController
        controller = make(faults=faults, **opts)
    except TypeError as exc:
        raise ConfigError(f"{cfg.path}: `sim.controller`: {exc}") from None
    except StageConfigError as exc:
        raise ConfigError(f"{cfg.path}: `sim.controller`: {exc}") from None
    name = f"{cfg.stage.port[len('sim://'):].split('?')[0] or 'cell'}-{uuid.uuid4().hex[:8]}"
    if sim.transport == "pty":
        server = dsim.PtyServer(controller)
        server.start()
        return controller, server.path, sim.time_scale, server.stop
    dsim.register(name, controller)
    return controller, f"sim://{name}", sim.time_scale, lambda: dsim.unregister(name)


def _make_camera(cfg: Config, controller: Any, time_scale: float, stage: Any) -> Camera:
    c = cfg.camera
    if c.source == "opencv":
        return OpenCVCamera(c.device, width=c.width, height=c.height, exposure=c.exposure,
                            flush_frames=c.flush_frames, camera_id=cfg.camera_id())
    if c.source == "folder":
        return FolderCamera(cfg.resolve(c.folder), camera_id=cfg.camera_id())
    assert cfg.sim is not None
    s = cfg.sim
    if cfg.mark.id is None:
        raise ConfigError(f"{cfg.path}: `mark.id`: the simulated camera needs the id of the "
                          "mark it renders")
    # simulated stage: render where it really is; a real stage (a rehearsal of the motion
    # before a camera is fitted): where it reports it is
    pose = ((lambda: controller.true_position) if controller is not None
            else (lambda: stage.position().as_tuple()))
    return SimCamera(
        pose, truth=truth_transform(cfg), mode=cfg.mount.mode,
        family=cfg.mark.family, tag_id=cfg.mark.id, size_mm=cfg.mark.size_mm,
        size_wh=(s.width, s.height), mark_offset=s.mark_offset_mm,
        fixed_mark_xy=cfg.mount.fixed_mark_xy, mark_theta_deg=s.mark_theta_deg,
        exposure_s=s.exposure_ms / 1000.0 * time_scale, seed=s.seed,
        camera_id=cfg.camera_id(),
        render_options={"blur_sigma": s.blur_sigma, "noise_sigma": s.noise_sigma,
                        "supersample": s.supersample, "vignetting": s.vignetting},
        lens=truth_lens(cfg),
    )


def truth_transform(cfg: Config, *, commanded: bool = False,
                    z: float | None = None) -> Transform2D:
    """The simulated cell's ground truth ``stage_T_pixel`` (or ``head_T_pixel``) of ideal
    pixels: where the stage truly is (the simulated camera renders from it).

    An orthographic camera: ``[sim.truth]``. A perspective one (``[sim.camera]``): the
    homography of the mark's plane (``mark.height_mm``, or the height ``z``), a projective
    transform (:func:`calib.simview.sim_truth`).

    ``commanded=True``: the map a calibration should find, from pixels to *commanded*
    positions. With backlash in the simulator (``sim.faults.backlash_*``) and the one-sided
    approach, a point's commanded position is ``b/2`` beyond where the stage truly is,
    along the approach direction, and θ's backlash turns the mark about the θ axis
    (:func:`approach_offset`): the truth of the solve's comparison."""
    if cfg.sim is None:
        raise ConfigError(f"{cfg.path}: no [sim] table: not a simulated cell")
    from calib.simview import sim_truth

    truth = sim_truth(cfg, z)
    if not commanded:
        return truth
    sx, sy = approach_offset(cfg)
    shift = Transform2D.from_xytheta(sx, sy, 0.0, target=truth.target, source=truth.target)
    return shift @ truth


def truth_pinhole(cfg: Config) -> Any:
    """The simulated camera's perspective truth (:class:`calib.pinhole.Pinhole`, ideal px,
    true stage positions), or None for an orthographic camera (no ``[sim.camera]``
    working distance)."""
    if cfg.sim is None:
        raise ConfigError(f"{cfg.path}: no [sim] table: not a simulated cell")
    from calib.simview import sim_pinhole

    return sim_pinhole(cfg)


def approach_offset(cfg: Config) -> tuple[float, float]:
    """Commanded minus true stage position (mm) of a point approached the configured way
    on the simulated stage: ``direction * b / 2`` per axis one-sided (and the turn of the
    mark about the θ axis by θ's ``b/2``), 0 direct (the points carry ±b/2: no one map)."""
    faults = cfg.sim.faults if cfg.sim is not None else {}
    motion = getattr(cfg, "motion", None)
    if motion is None or motion.approach != "one_sided" or cfg.sim is None:
        return 0.0, 0.0
    sign = {"+": 1.0, "-": -1.0}
    sx = sign[motion.direction_x] * float(faults.get("backlash_x_mm", 0.0)) / 2.0
    sy = sign[motion.direction_y] * float(faults.get("backlash_y_mm", 0.0)) / 2.0
    if cfg.mount.mode == "fixed_camera" and cfg.stage.limits.theta is not None:
        # θ = 0 approached from its side stops b_θ/2 short: the mark, off the θ axis,
        # turns with it (calib.mount.mark_in_target: s + (R(θ) - I) d)
        th = -math.radians(sign[motion.direction_theta]
                           * float(faults.get("backlash_theta_deg", 0.0)) / 2.0)
        d = cfg.sim.mark_offset_mm
        sx -= (math.cos(th) - 1.0) * d[0] - math.sin(th) * d[1]
        sy -= math.sin(th) * d[0] + (math.cos(th) - 1.0) * d[1]
    return sx, sy


def truth_lens(cfg: Config) -> Any:
    """The simulated cell's true lens (:class:`calib.lens.Lens`), or None without distortion.

    With a lens the true map from a raw pixel p is ``truth_transform(cfg)`` applied to
    ``lens.undistort(p)``.
    """
    if cfg.sim is None:
        raise ConfigError(f"{cfg.path}: no [sim] table: not a simulated cell")
    return cfg.sim.lens_model()


def is_rehearsal(cfg: Config) -> bool:
    """A rehearsal: a real stage (not ``sim://``) with the simulated camera, which renders
    the mark where the stage says it is. Its calibration is of no camera."""
    return cfg.camera.source == "sim" and not cfg.is_simulated


def cell_meta(cfg: Config) -> dict[str, Any]:
    """The ``cell``, ``camera``, ``mark``, ``mount`` and ``motion`` entries a configuration
    gives to ``session.json`` and ``calibration.json``, and ``rehearsal``
    (:func:`is_rehearsal`)."""
    return {
        "rehearsal": is_rehearsal(cfg),
        "cell": {"name": cfg.cell.name, "config_sha256": cfg.sha256,
                 "config_file": str(cfg.path) if cfg.path else None},
        "camera": {"id": cfg.camera_id(), "source": cfg.camera.source,
                   "intrinsics": str(cfg.resolve(cfg.camera.intrinsics))
                   if cfg.camera.intrinsics else None},
        "mark": {"family": cfg.mark.family, "id": cfg.mark.id, "size_mm": cfg.mark.size_mm,
                 **({"height_mm": float(cfg.mark.height_mm)}
                    if getattr(cfg.mark, "height_mm", 0.0) else {})},
        "mount": {"mode": cfg.mount.mode, "fixed_mark_xy": list(cfg.mount.fixed_mark_xy)},
        **_motion_meta(cfg),
    }


def _motion_meta(cfg: Config) -> dict[str, Any]:
    """``motion``: how the points were approached (:class:`calib.approach.Approach`): the
    moves the calibration's map is valid for. Absent for a configuration without
    ``[motion]`` (a pick-and-place cell's)."""
    motion = getattr(cfg, "motion", None)
    if motion is None:
        return {}
    from calib.approach import Approach

    return {"motion": {"approach": Approach.from_config(motion).to_dict()}}

