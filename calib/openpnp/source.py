"""What the OpenPnP export takes from a calibration: camera maps, the nozzle, the runout.

Two sources:

``cell_calibration.json`` (``calib cell``)
    Both cameras, the nozzle's θ axis and the runout. The links map *ideal* pixels
    (detections corrected through each camera's lens) of the raw images; each camera's
    image size and lens come from the file's ``cameras`` table when it has one
    (``{"head": {"image_size": [W, H], "lens": {fx, fy, cx, cy, k1, ...} | null},
    "bottom": {...}}``), else from the recording's ``config.toml`` beside it.
``calibration.json`` of a camera on the head (``calib session``, mount ``camera_on_stage``)
    The head camera's scale, rotation, handedness and lens only: its offset on the head
    is not known (the session's head frame is anchored at the configured mark position),
    and it says nothing of the nozzle or the bottom camera.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.errors import CalibError, CalibrationFileError, InvalidInputError

__all__ = ["CameraMap", "Calibrated", "Heights", "read_calibration"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CameraMap:
    """One camera as the calibration knows it.

    Attributes
    ----------
    size : (int, int)
        Raw image width and height, px.
    lens : calib.lens.Lens or None
        The lens of the raw image (None: the map takes raw pixels).
    matrix : ndarray, shape (3, 3)
        Ideal pixels → mm: the head frame (head camera) or the stage (bottom camera).
    located : bool
        The map's translation is calibrated (False: only scale, rotation, handedness).
    keystone : (centre (2,), g (2,)) or None
        A tilted camera's keystone, between the lens and the map (a cell's
        ``links.keystone(camera)``): ideal pixels ``q`` are first rectified to
        ``c + (q − c) / (1 + g·(q − c))``. OpenPnP has no place for it: the export writes
        :attr:`matrix` (the camera's map at ``c``, value and derivative) and states the
        rest as a loss.
    """

    size: tuple[int, int]
    lens: Any
    matrix: FloatArray
    located: bool
    keystone: tuple[FloatArray, FloatArray] | None = None


@dataclass(frozen=True)
class Heights:
    """A camera measured at two or more heights.

    Attributes
    ----------
    model : calib.height.HeightModel
        Ideal pixels → the camera map's frame at any height (its xy may carry a constant
        offset: only its change with height is used).
    z_cal : float
        The height at which the camera map (:attr:`CameraMap.matrix`) holds, mm, in the
        calibration's heights (the cell's nozzle Z; a session's ``calib heights --z``).
    where : str
        The field it was read from (for messages).
    """

    model: Any
    z_cal: float
    where: str


@dataclass(frozen=True)
class Calibrated:
    """Everything the OpenPnP export writes, from one calibration file."""

    path: Path
    kind: str  # "cell" | "session"
    head: CameraMap | None
    bottom: CameraMap | None
    nozzle_xy: FloatArray | None
    runout_xy: FloatArray | None  # None: not measured
    accepted: bool
    failed_checks: tuple[str, ...]
    rehearsal: bool
    #: role ("head" / "bottom") → the camera measured at two or more heights
    heights: dict[str, Heights] = field(default_factory=dict)
    #: calibration.json's ``motion`` table (``approach``, ``backlash``), or None
    motion: dict[str, Any] | None = None


def _read_json(p: Path) -> Any:
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationFileError(f"{p}: no such calibration file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CalibrationFileError(f"{p}: not a readable JSON file ({exc})") from None


def _camera_table(d: Any, where: str) -> tuple[tuple[int, int], Any]:
    from calib.lens import Lens

    try:
        w, h = (int(v) for v in d["image_size"])
        if w < 1 or h < 1:
            raise ValueError("image_size must be positive")
        lens = None if d.get("lens") is None else Lens.from_dict(dict(d["lens"]))
    except (KeyError, TypeError, ValueError, InvalidInputError) as exc:
        raise CalibrationFileError(f"{where}: malformed ({exc})") from None
    return (w, h), lens


def _cell_cameras(d: dict[str, Any], p: Path) -> dict[str, tuple[tuple[int, int], Any]]:
    cams = d.get("cameras")
    if isinstance(cams, dict):
        return {w: _camera_table(cams.get(w), f"{p}: cameras.{w}") for w in ("head", "bottom")}
    folders = [p.parent]
    if isinstance(d.get("folder"), str):
        folders.append(Path(d["folder"]))
    cfg_path = next((f / "config.toml" for f in folders if (f / "config.toml").is_file()), None)
    if cfg_path is None:
        raise CalibrationFileError(
            f"{p}: the export needs each camera's image size and lens: the file has no "
            "'cameras' table and the recording's config.toml is not beside it (looked in "
            + ", ".join(str(f) for f in folders) + ")")
    from calib.pnp.config import camera_lens, load_pnp_config

    try:
        cfg = load_pnp_config(cfg_path)
    except CalibError as exc:
        raise CalibrationFileError(f"{p}: the recording's configuration: {exc}") from None
    from calib.pnp.cameras import camera_size

    out = {}
    for which in ("head", "bottom"):
        size = camera_size(cfg, which)
        if size is None:
            raise CalibrationFileError(f"{p}: {cfg_path} gives no image size of the {which} "
                                       "camera; the export needs it")
        out[which] = (size, camera_lens(cfg, which))
    return out


def _from_cell(d: dict[str, Any], p: Path) -> Calibrated:
    from calib.pnp.ops import CellCalibration

    cal = CellCalibration.from_dict(d, where=str(p))
    cams = _cell_cameras(d, p)
    links = cal.links
    steps = d.get("steps")
    if isinstance(steps, dict) and "tip" in steps:  # the tip step's summary, or null
        measured = bool(steps["tip"])
    else:
        measured = not str(links.provenance.get("nozzle_T_tip", "")).startswith("not measured")

    def lens(which: str, cam: str) -> Any:
        # the lens `calib cell` fitted (its links map the ideal pixels of it), or the one
        # the configuration gave (the recording's pixels are ideal ones of it)
        fitted, given = links.lens(cam), cams[which][1]
        if fitted is not None and given is not None:
            raise CalibrationFileError(
                f"{p}: the {which} camera has a lens given in the configuration and one "
                "fitted on top of it: OpenPnP takes one lens per camera")
        return fitted if fitted is not None else given

    def keystone(cam: str) -> tuple[FloatArray, FloatArray] | None:
        get = getattr(links, "keystone", None)  # a tilted camera's (issue 20)
        k = get(cam) if callable(get) else None
        return None if k is None else (np.asarray(k[0], float), np.asarray(k[1], float))

    head = CameraMap(cams["head"][0], lens("head", "down"),
                     np.asarray(links.head_T_downpixel.matrix, float), True, keystone("down"))
    bottom = CameraMap(cams["bottom"][0], lens("bottom", "up"),
                       np.asarray(links.stage_T_uppixel.matrix, float), True, keystone("up"))
    return Calibrated(p, "cell", head, bottom, links.nozzle_xy,
                      links.runout_xy if measured else None, bool(d.get("accepted", True)),
                      tuple(str(x) for x in d.get("failed_checks", ()) or ()),
                      d.get("rehearsal") is True, _cell_heights(d, p), _motion(d, p))


def _cell_heights(d: dict[str, Any], p: Path) -> dict[str, Heights]:
    """``height_models.down`` (the head camera) and ``.up`` (the bottom camera), each
    ``{"model": HeightModel.to_dict(), "z_cal": Z}``."""
    from calib.height import HeightModel

    models = d.get("height_models") or {}
    if not isinstance(models, dict):
        raise CalibrationFileError(f"{p}: height_models: expected a table")
    out = {}
    for role, key in (("head", "down"), ("bottom", "up")):
        e = models.get(key)
        if e is None:
            continue
        where = f"{p}: height_models.{key}"
        try:
            out[role] = Heights(HeightModel.from_dict(e["model"], where), float(e["z_cal"]),
                                where)
        except (KeyError, TypeError, ValueError, InvalidInputError) as exc:
            raise CalibrationFileError(f"{where}: malformed ({exc})") from None
    return out


def _motion(d: dict[str, Any], p: Path) -> dict[str, Any] | None:
    m = d.get("motion")
    if m is None:
        return None
    if not isinstance(m, dict):
        raise CalibrationFileError(f"{p}: motion: expected a table")
    return m


def _from_session(p: Path) -> Calibrated:
    from calib.calibration import load

    cal = load(p, allow_failed=True, allow_rehearsal=True)
    if cal.mount_mode != "camera_on_stage":
        raise CalibrationFileError(
            f"{p}: a fixed camera's calibration (mount {cal.mount_mode}: stage_T_pixel) does "
            "not say where the nozzle is relative to what it sees, so it gives OpenPnP no "
            "camera location; calibrate the cell with `calib cell` and export "
            "cell_calibration.json")
    if cal.image_size is None:
        raise CalibrationFileError(f"{p}: camera.image_size is missing; the export needs it")
    head = CameraMap(cal.image_size, cal.lens, np.asarray(cal.transform.matrix, float), False)
    hm = cal.height_model
    heights = {} if hm is None else {"head": Heights(hm, float(hm.heights[0]),
                                                     f"{p}: height_model")}
    return Calibrated(p, "session", head, None, None, None, cal.accepted,
                      tuple(cal.failed_checks), cal.rehearsal, heights,
                      _motion(cal.data, p))


def read_calibration(path: str | Path) -> Calibrated:
    """Read a ``cell_calibration.json`` or a camera-on-head ``calibration.json``.

    A folder is looked into for ``cell_calibration.json``, then ``calibration.json``.

    Raises
    ------
    CalibrationFileError
        Missing, unreadable, another schema, a fixed-camera calibration, or the cameras'
        image sizes not to be found (each message names the file).
    """
    p = Path(path)
    if p.is_dir():
        for name in ("cell_calibration.json", "calibration.json"):
            if (p / name).is_file():
                p = p / name
                break
        else:
            raise CalibrationFileError(f"{p}: a folder without cell_calibration.json or "
                                       "calibration.json")
    d = _read_json(p)
    schema = d.get("schema") if isinstance(d, dict) else None
    if schema == "calib.cell_calibration":
        return _from_cell(d, p)
    if schema == "calib.calibration":
        return _from_session(p)
    raise CalibrationFileError(f"{p}: not a calibration of this project (schema {schema!r}; "
                               "expected calib.cell_calibration or calib.calibration)")

