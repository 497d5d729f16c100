"""The points of a cell calibration, from the configuration's nominal geometry.

Every step is a run of :class:`~calib.plan.PlannedPoint` with the step's name as its
``kind``; the plan is saved in the recording so a resumed run takes the same points.
Head positions follow from nominal values only (the park place, the grip point, the
nominal nozzle offset, the bottom camera's nominal position): the steps measure the
rest. Pure functions.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from calib.plan import PlannedPoint, grid_xy

__all__ = ["STEPS", "BOTTOM_STEPS", "plan_cell", "nominal_arm", "step_height", "heights"]

#: The steps in the order they run, and the camera each uses (None: an action).
STEPS: dict[str, str | None] = {
    "down": "head", "pick": None, "up": "bottom", "upz": "bottom", "theta": "bottom",
    "slip": "bottom",
    "place": None, "look": "head", "tip": "bottom",
}

#: The steps that measure over the bottom camera (below safe Z, inside its low zone).
BOTTOM_STEPS = ("up", "upz", "theta", "slip", "tip")

#: The height each step works at (a key of :func:`heights`); steps not
#: named here work at the travel height (safe Z): the head camera's.
_STEP_Z = {"pick": "pick_z", "up": "bottom_focus_z", "theta": "bottom_focus_z",
           "slip": "bottom_focus_z", "place": "place_z", "tip": "tip_focus_z"}


def heights(cfg: Any) -> dict[str, float]:
    """Every working height of the steps (defaults filled in), or {} without a Z axis."""
    h = cfg.heights
    if h is None:
        return {}
    return {"safe_z": h.safe_z, "pick_z": h.pick_z,
            "place_z": h.pick_z if h.place_z is None else h.place_z,
            "bottom_focus_z": h.bottom_focus_z,
            "tip_focus_z": h.bottom_focus_z if h.tip_focus_z is None else h.tip_focus_z}


def step_height(cfg: Any, kind: str) -> float | None:
    """The nozzle height step ``kind`` works at (None: the travel height, or no Z axis)."""
    key = _STEP_Z.get(kind)
    return None if key is None else heights(cfg).get(key)


def _rot(deg: float) -> np.ndarray:
    t = math.radians(deg)
    return np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])


def _grid(n: int, span: Any) -> np.ndarray:
    """An n × n serpentine grid of extent ``span`` centred on 0 (:func:`calib.plan.grid_xy`)."""
    return grid_xy((-span[0] / 2, span[0] / 2), (-span[1] / 2, span[1] / 2), n, n)


def nominal_arm(cfg: Any) -> np.ndarray:
    """The slide mark's nominal arm from the θ axis at θ = 0 (minus the grip offset)."""
    return _rot(-cfg.nozzle.pick_theta_deg) @ -np.asarray(cfg.slide.grip_mm, float)


def plan_cell(cfg: Any) -> list[PlannedPoint]:
    """Every point of a cell calibration, in order (see :data:`STEPS`).

    Parameters
    ----------
    cfg : calib.pnp.config.PnpConfig
    """
    st = cfg.steps
    park = np.asarray(cfg.slide.park_xy, float)
    grip = np.asarray(cfg.slide.grip_mm, float)
    a = np.asarray(cfg.nozzle.nominal_offset_mm, float)
    bottom = np.asarray(cfg.bottom_camera.head_xy, float)
    th_k, th_p = float(cfg.nozzle.pick_theta_deg), float(cfg.nozzle.place_theta_deg)
    out: list[PlannedPoint] = []

    zs = {k: step_height(cfg, k) for k in STEPS}
    zs["upz"] = cfg.steps.up_second_z  # the up grid again at a second height (optional)

    def add(kind: str, xy: Any, theta: float = 0.0) -> None:
        out.append(PlannedPoint(len(out), kind, float(xy[0]), float(xy[1]), float(theta),
                                zs[kind]))

    for g in _grid(st.down_n, st.down_span_mm):
        add("down", park + g)
    pick = park + grip - a
    add("pick", pick, th_k)
    q = nominal_arm(cfg)
    up = [bottom - q + g for g in _grid(st.up_n, st.up_span_mm)]
    for p in up:
        add("up", p)
    if cfg.steps.up_second_z is not None:
        for p in up:
            add("upz", p)
    for t in st.theta_deg:
        add("theta", bottom, t)
    add("slip", up[0])
    add("place", pick, th_p)
    w = pick + a + _rot(th_p) @ q
    d = st.look_span_mm
    cross = [(0, 0), (d, 0), (-d, 0), (0, d), (0, -d), (d, d), (-d, -d), (d, -d), (-d, d)]
    for off in cross[: st.look_n]:
        add("look", w + np.asarray(off, float))
    for t in st.tip_theta_deg:
        add("tip", bottom, t)
    return out
