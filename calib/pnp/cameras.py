"""The cell's two cameras: simulated (rendered) or real (OpenCV), checked and opened.

``[head_camera]`` and ``[bottom_camera]`` take ``source = "sim"`` (the simulated cell
renders them; with a real ``stage.port`` a rehearsal renders them where the controller
reports the head) or ``source = "opencv"`` (a real camera: ``device`` an index, a device
path or a stream URL, ``width`` / ``height`` required, ``fourcc``, ``exposure``,
``flush_frames``). Both cameras are real or both are simulated; a simulated stage renders
its cameras. :func:`check_cameras` refuses, at load time and naming the key, what would
only fail at the machine: a resolution left out, a pixel format that is not four
characters, the two steps' cameras on one device by mistake. :func:`real_cameras` is the
real cell's camera factory for :func:`calib.rig.open_rig` (beside the simulated cell's,
:func:`calib.pnp.simcell.scene_cameras`).
"""

from __future__ import annotations

import re
from typing import Any

from calib.camera import Camera, OpenCVCamera

__all__ = ["CAMERAS", "camera_config", "is_real", "camera_size", "check_cameras",
           "device_key", "real_cameras"]

#: The cell's cameras: rig name -> configuration table.
CAMERAS = {"head": "head_camera", "bottom": "bottom_camera"}


def camera_config(cfg: Any, which: str) -> Any:
    """``[head_camera]`` (``which = "head"``) or ``[bottom_camera]``."""
    return getattr(cfg, CAMERAS[which])


def is_real(cfg: Any) -> bool:
    """The cell's cameras are real (OpenCV), not rendered."""
    return cfg.head_camera.source == "opencv"


def camera_size(cfg: Any, which: str) -> tuple[int, int] | None:
    """The image size (width, height) of a cell camera: a real camera's configured
    resolution, a simulated one's truth; None when neither is known."""
    c = camera_config(cfg, which)
    if c.source == "opencv":
        return (int(c.width), int(c.height)) if c.width and c.height else None
    if cfg.sim is None:
        return None
    t = getattr(cfg.sim, CAMERAS[which])
    return int(t.width), int(t.height)


def device_key(device: int | str) -> str:
    """A camera device as one string, so that ``2`` and ``"/dev/video2"`` compare equal."""
    text = str(device).strip()
    m = re.fullmatch(r"(?:/dev/video)?(\d+)", text)
    return f"index {int(m.group(1))}" if m else text


def check_cameras(ctx: Any, cfg: Any) -> None:
    """The cameras of a cell configuration (each error names its key).

    Raises
    ------
    ConfigError
        Real cameras with a simulated stage, one real and one simulated camera, a
        rehearsal without ``[sim]``, a real camera without its resolution or with a bad
        ``fourcc``, both cameras on one device.
    """
    heads = {w: camera_config(cfg, w) for w in CAMERAS}
    real = [w for w, c in heads.items() if c.source == "opencv"]
    if cfg.is_simulated:
        if real:
            raise ctx.fail(f"{CAMERAS[real[0]]}.source", "\"opencv\" with a simulated stage "
                           "(stage.port = sim://...): the simulated cell renders its cameras; "
                           "use source = \"sim\", or the real controller's port for real "
                           "cameras")
        return
    if len(real) == 1:
        other = next(w for w in CAMERAS if w not in real)
        raise ctx.fail(f"{CAMERAS[other]}.source", f"{heads[other].source!r} while "
                       f"{CAMERAS[real[0]]}.source is \"opencv\": both cameras real, or both "
                       "simulated (a rehearsal)")
    if not real:
        if cfg.sim is None:  # a rehearsal: a real controller, the cameras rendered
            raise ctx.fail("sim", "simulated cameras with a real controller (a rehearsal) "
                           "need the [sim] table: what they render; for the real cameras "
                           "set head_camera.source and bottom_camera.source = \"opencv\"")
        return
    for w in real:
        c, key = heads[w], CAMERAS[w]
        for dim in ("width", "height"):
            if not getattr(c, dim):
                raise ctx.fail(f"{key}.{dim}", "missing: a real camera needs its resolution "
                               "(width and height, px; `calib devices` lists what each "
                               "camera accepts)")
        if c.fourcc and (len(c.fourcc) != 4 or not c.fourcc.isascii()
                         or not c.fourcc.isprintable()):
            raise ctx.fail(f"{key}.fourcc", f"{c.fourcc!r}: expected four characters such "
                           "as \"MJPG\" or \"YUYV\"")
        if isinstance(c.device, str) and not c.device.strip():
            raise ctx.fail(f"{key}.device", "empty: expected a camera index, a device path "
                           "or a stream URL")
    if device_key(heads["head"].device) == device_key(heads["bottom"].device):
        raise ctx.fail("bottom_camera.device", f"{heads['bottom'].device!r} is the head "
                       f"camera's device too (head_camera.device = {heads['head'].device!r}): "
                       "each camera needs its own; `calib devices` lists them")


def real_cameras(cfg: Any, controller: Any, stage: Any, time_scale: float
                 ) -> dict[str, Camera]:
    """The cell's real cameras for :func:`calib.rig.open_rig` (names "head", "bottom")."""
    out: dict[str, Camera] = {}
    for which, key in CAMERAS.items():
        c = getattr(cfg, key)
        out[which] = OpenCVCamera(c.device, width=c.width, height=c.height,
                                  exposure=c.exposure, flush_frames=c.flush_frames,
                                  fourcc=c.fourcc, where=key,
                                  camera_id=c.id or f"opencv:{c.device}")
    return out

