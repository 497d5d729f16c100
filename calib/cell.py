"""The cell: its stage, camera and limits, the simulator of a simulated cell, its ground truth."""

from __future__ import annotations

import contextlib
import math
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from calib import mount as _mount
from calib.camera import Camera, FolderCamera, OpenCVCamera, SimCamera
from calib.config import Config
from calib.errors import CameraError, ConfigError
from calib.transform import Transform2D

__all__ = ["Cell", "open_cell", "truth_transform", "truth_lens", "cell_meta", "is_rehearsal"]


@dataclass
class Cell:
    """An open cell: stage and camera, and the simulator when simulated.

    Attributes
    ----------
    stage : drivers.base.Stage
    camera : Camera
    controller : drivers.sim.SimController or None
    settle_wall_s : float
        Settle time per move, wall seconds.
    time_scale : float
        Wall seconds per simulated second (1 for a real cell).
    """

    stage: Any
    camera: Camera
    controller: Any = None
    settle_wall_s: float = 0.0
    time_scale: float = 1.0
    moves: int = 0
    _closers: list[Callable[[], None]] = field(default_factory=list)

    def true_position(self) -> tuple[float, float, float | None] | None:
        """Simulated cells: where the stage really is."""
        return None if self.controller is None else tuple(self.controller.true_position)

    def accounted_s(self) -> dict[str, float]:
        """Motion, settle and exposure time accounted so far (wall seconds).

        The motion time is the simulator's own on a simulated cell; on a real stage it is
        the driver's prediction from the controller's rates and accelerations
        (``motion_predicted`` = 1), NaN if the driver has none."""
        if self.controller is not None:
            motion, predicted = float(self.controller.motion_time_s) * self.time_scale, 0.0
        else:
            motion = float(getattr(self.stage, "motion_predicted_s", math.nan))
            predicted = 1.0
        return {"motion_s": motion, "settle_s": self.moves * self.settle_wall_s,
                "exposure_s": float(self.camera.exposure_accounted_s),
                "motion_predicted": predicted}

    def close(self) -> None:
        for fn in reversed(self._closers):
            with contextlib.suppress(Exception):
                fn()
        self._closers.clear()


def _limits(cfg: Config) -> Any:
    from drivers.base import Limits

    lim = cfg.stage.limits
    return Limits(x=lim.x, y=lim.y, theta=lim.theta, max_feed=lim.max_feed_mm_min)


@contextlib.contextmanager
def open_cell(cfg: Config) -> Iterator[Cell]:
    """Open the stage and camera of a configuration (the simulator too, when simulated).

    ``camera.source = "sim"`` with a real stage is a rehearsal: the mark is rendered where
    the stage reports it is, so a session's motion can be tried on the machine before a
    camera is fitted.

    Raises
    ------
    ConfigError
        Simulator options the controller rejects.
    drivers.errors.StageError
        The stage cannot be opened.
    """
    from drivers import open_stage
    from drivers.errors import StageError

    time_scale = 1.0
    controller = None
    closers: list[Callable[[], None]] = []
    url = cfg.stage.port
    try:
        if cfg.is_simulated:
            assert cfg.sim is not None
            controller, url, time_scale, sim_closer = _start_simulator(cfg)
            closers.append(sim_closer)
        settle = cfg.stage.settle_s * time_scale
        opts: dict[str, Any] = {"limits": _limits(cfg), "baudrate": cfg.stage.baud,
                                "settle_s": settle, "feed": cfg.stage.feed_mm_min,
                                "command_timeout_s": cfg.stage.timeout_s}
        if cfg.is_simulated:
            opts["time_scale"] = time_scale
        try:
            stage = open_stage(cfg.stage.driver, url, **opts)  # opened
        except StageError as exc:
            new = _reworded(exc, cfg)
            if not cfg.is_simulated:
                (new or exc).add_note(f"`stage.port` = {cfg.stage.port!r} in {cfg.path}; the "
                                      "serial ports of this computer: python -m "
                                      "serial.tools.list_ports")
            if new is not None:
                raise new from None
            raise
        closers.append(stage.close)
        camera = _make_camera(cfg, controller, time_scale, stage)
        try:
            camera.open()
        except CameraError as exc:
            exc.add_note(_camera_hint(cfg))
            raise
        closers.append(camera.close)
        cell = Cell(stage, camera, controller, settle, time_scale, 0, closers)
    except BaseException:
        for fn in reversed(closers):
            with contextlib.suppress(Exception):
                fn()
        raise
    try:
        yield cell
    except StageError as exc:
        new = _reworded(exc, cfg)
        if new is None:
            raise
        raise new from None
    finally:
        cell.close()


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


def _camera_hint(cfg: Config) -> str:
    c = cfg.camera
    if c.source == "folder":
        return f"`camera.folder` = {c.folder!r} in {cfg.path}"
    return (f"`camera.device` = {c.device!r} in {cfg.path} (an index or a stream URL); the "
            "cameras of this computer: v4l2-ctl --list-devices, or ls /dev/video* (Linux)")


def _start_simulator(cfg: Config) -> tuple[Any, str, float, Callable[[], None]]:
    import drivers.sim as dsim
    from drivers.errors import StageConfigError

    assert cfg.sim is not None
    lim = cfg.stage.limits
    sim = cfg.sim
    opts: dict[str, Any] = {
        "axes": "XYZA" if lim.theta is not None else "XYZ",
        "travel": {"X": lim.x, "Y": lim.y, **({"A": lim.theta} if lim.theta else {})},
        "homing": cfg.stage.home, "time_scale": sim.time_scale,
        "max_rate_mm_min": {"X": lim.max_feed_mm_min, "Y": lim.max_feed_mm_min},
    }
    opts.update(sim.controller)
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
        controller = dsim.SimController(faults=faults, **opts)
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


def truth_transform(cfg: Config) -> Transform2D:
    """The simulated cell's ground truth ``stage_T_pixel`` (or ``head_T_pixel``)."""
    if cfg.sim is None:
        raise ConfigError(f"{cfg.path}: no [sim] table: not a simulated cell")
    tr = cfg.sim.truth
    return Transform2D.from_xytheta(
        tr.x, tr.y, tr.theta_deg, target=_mount.target_frame(cfg.mount.mode), source="pixel",
        scale=(tr.scale, tr.scale_y if tr.scale_y is not None else tr.scale),
        mirrored=tr.mirrored,
    )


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
    """The ``cell``, ``camera``, ``mark`` and ``mount`` entries a configuration gives to
    ``session.json`` and ``calibration.json``, and ``rehearsal`` (:func:`is_rehearsal`)."""
    return {
        "rehearsal": is_rehearsal(cfg),
        "cell": {"name": cfg.cell.name, "config_sha256": cfg.sha256,
                 "config_file": str(cfg.path) if cfg.path else None},
        "camera": {"id": cfg.camera_id(), "source": cfg.camera.source,
                   "intrinsics": str(cfg.resolve(cfg.camera.intrinsics))
                   if cfg.camera.intrinsics else None},
        "mark": {"family": cfg.mark.family, "id": cfg.mark.id, "size_mm": cfg.mark.size_mm},
        "mount": {"mode": cfg.mount.mode, "fixed_mark_xy": list(cfg.mount.fixed_mark_xy)},
    }

