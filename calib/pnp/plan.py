"""The points of a cell calibration, from the configuration's nominal geometry.

Every step is a run of :class:`~calib.plan.PlannedPoint` with the step's name as its
``kind``; the plan is saved in the recording so a resumed run takes the same points.
Head positions follow from nominal values only (the park place, the grip point, the
nominal nozzle offset, the bottom camera's nominal position): the steps measure the
rest. Pure functions.

**The whole field.** The camera steps ``down`` and ``up`` cover the whole image, as
``calib session`` does (its lens needs the corners: :mod:`calib.field`), unless
``steps.down_span_mm`` / ``up_span_mm`` fix a grid in mm. No scale is known before
the step, so its first points find it (:data:`SEEDS`): the mark at the nominal centre
(its side in pixels and ``slide.size_mm`` give a first mm/px), then a step of a
quarter of the image along x and along y. The ``n × n`` grid follows, over the pixel
rectangle :func:`calib.field.fill_rectangle` gives (the marks' outlines spanning
``steps.fill`` of each side with a quiet zone), visited from the centre outwards: each
point's head position is predicted by the affine map of every point the step has seen
so far (:func:`field_target`), so it extrapolates only one ring further than it has
measured. The plan holds nominal positions (the dry run's and the load checks'); the
run moves each point to its target (:class:`calib.pnp.targets.CellTargets`), inside
the stage limits and, below Safe Z, inside the bottom camera's low zone.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from calib.plan import PlannedPoint, grid_xy

__all__ = ["STEPS", "BOTTOM_STEPS", "FIELD_STEPS", "GRID_OF", "SEEDS", "plan_cell",
           "nominal_arm", "step_height", "heights", "whole_field", "field_grid_px",
           "field_target", "backlash_offsets", "spacer_z", "look_centre", "shift_mm",
           "plan_spacer"]

#: The steps in the order they run, and the camera each uses (None: an action).
STEPS: dict[str, str | None] = {
    "down": "head", "backlash": "head", "pick": None, "up": "bottom", "upz": "bottom",
    "theta": "bottom", "backlash_theta": "bottom", "slip": "bottom",
    "place": None, "look": "head", "tip": "bottom",
    "zpick": None, "zplace": None, "downz": "head",  # the head camera on a spacer
}

#: The steps that measure over the bottom camera (below safe Z, inside its low zone).
BOTTOM_STEPS = ("up", "upz", "theta", "backlash_theta", "slip", "tip")

#: The camera steps whose grid may cover the whole field, and their nominal extent (mm).
FIELD_STEPS: dict[str, tuple[float, float]] = {"down": (6.0, 4.0), "up": (5.0, 4.0),
                                              "downz": (6.0, 4.0)}
#: Steps that take another step's grid settings (``steps.down_n``, ``down_span_mm``).
GRID_OF = {"downz": "down"}
#: Points a whole-field step takes before its grid: the centre, a step along x, along y.
SEEDS = 3

#: The height each step works at (a key of :func:`heights`); steps not
#: named here work at the travel height (safe Z): the head camera's.
_STEP_Z = {"pick": "pick_z", "up": "bottom_focus_z", "theta": "bottom_focus_z",
           "backlash_theta": "bottom_focus_z", "slip": "bottom_focus_z", "place": "place_z",
           "tip": "tip_focus_z"}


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


def whole_field(cfg: Any, kind: str) -> bool:
    """Whether step ``kind`` plans its grid over the whole field (no span configured)."""
    return (kind in FIELD_STEPS
            and getattr(cfg.steps, f"{GRID_OF.get(kind, kind)}_span_mm") is None)


def field_grid_px(size_wh: tuple[int, int], half_extent_px: Any, side_px: float, n: int,
                  fill: float) -> np.ndarray:
    """The ``n × n`` pixel targets of a whole-field grid, nearest the centre first.

    Over the rectangle of :func:`calib.field.fill_rectangle` (the marks' outlines span
    ``fill`` of each side, with a quiet zone); a stable sort by distance from the image
    centre.

    Raises
    ------
    calib.field.FieldError
        The mark does not fit in the image.
    """
    from calib.field import fill_rectangle

    u0, u1, v0, v1 = fill_rectangle(size_wh, half_extent_px, side_px, fill)
    uu, vv = np.meshgrid(np.linspace(u0, u1, n), np.linspace(v0, v1, n))
    uv = np.column_stack([uu.ravel(), vv.ravel()])
    c = np.array([(size_wh[0] - 1) / 2.0, (size_wh[1] - 1) / 2.0])
    order = np.argsort(np.hypot(*(uv - c).T), kind="stable")
    return uv[order]


def field_target(k: int, seen_uv: np.ndarray, seen_xy: np.ndarray, first_xy: Any,
                 size_wh: tuple[int, int], corners: np.ndarray | None, mark_mm: float,
                 n: int, fill: float) -> np.ndarray | None:
    """Head position of point ``k`` of a whole-field step, from what the step saw so far.

    Parameters
    ----------
    k : int
        The point's place in its step (0: the centre, 1 and 2: the steps, then the grid).
    seen_uv, seen_xy : (M, 2)
        The mark's pixel centres and the head positions of the step's points so far.
    first_xy : (2,)
        Where the step's first point was (the nominal centre).
    size_wh : (int, int)
    corners : (4, 2) or None
        The mark's corners at the first point (its size in pixels).
    mark_mm : float
        The mark's side, mm.
    n : int
    fill : float

    Returns
    -------
    (2,) or None
        None: no target can be predicted (the first point did not see the mark, or the
        points so far do not span two directions): the planned position stands.
    """
    from calib.errors import CalibError

    if k == 0 or corners is None:
        return None
    c = np.asarray(corners, float).reshape(4, 2)
    side = float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
    if k < SEEDS:
        step = 0.25 * min(size_wh) * mark_mm / max(side, 1e-9)
        out = np.asarray(first_xy, float).copy()
        out[k - 1] += step
        return out
    if len(seen_uv) < 3:
        return None
    a = np.column_stack([seen_uv, np.ones(len(seen_uv))])
    sol, _, rank, _ = np.linalg.lstsq(a, seen_xy, rcond=None)
    if rank < 3:
        return None
    half = 0.5 * (c.max(axis=0) - c.min(axis=0))
    try:
        uv = field_grid_px(size_wh, half, side, n, fill)[k - SEEDS]
    except (CalibError, IndexError):
        return None
    return np.array([uv[0], uv[1], 1.0]) @ sol


def _rot(deg: float) -> np.ndarray:
    t = math.radians(deg)
    return np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])


def _grid(n: int, span: Any) -> np.ndarray:
    """An n × n serpentine grid of extent ``span`` centred on 0 (:func:`calib.plan.grid_xy`)."""
    return grid_xy((-span[0] / 2, span[0] / 2), (-span[1] / 2, span[1] / 2), n, n)


def _step_grid(cfg: Any, kind: str) -> np.ndarray:
    """A camera step's planned offsets: its configured grid, or for the whole field the
    seeds and the grid at the nominal extent (the run moves them: :func:`field_target`)."""
    n = getattr(cfg.steps, f"{kind}_n")
    span = getattr(cfg.steps, f"{kind}_span_mm")
    if span is not None:
        return _grid(n, span)
    sx, sy = FIELD_STEPS[kind]
    g = _grid(n, (sx, sy))
    g = g[np.argsort(np.hypot(g[:, 0], g[:, 1]), kind="stable")]
    seeds = np.array([[0.0, 0.0], [sx / 4, 0.0], [0.0, sy / 4]])
    return np.vstack([seeds, g])


def backlash_offsets(cfg: Any) -> np.ndarray:
    """Offsets from the slide's park place of the ``backlash`` points (K, 2): the centre,
    then ±1/8 of the head camera step's extent (well inside its field), in turn (more than
    five points visit them again)."""
    n = int(cfg.motion.backlash_points)
    span = cfg.steps.down_span_mm
    ext = np.asarray(span if span is not None else FIELD_STEPS["down"], float) / 8.0
    base = [np.zeros(2), ext, -ext, np.array([ext[0], -ext[1]]), np.array([-ext[0], ext[1]])]
    return np.array([base[k % len(base)] for k in range(n)], float).reshape(-1, 2)


def _theta_room(cfg: Any) -> Any:
    """θ of a planned point kept ``motion.overshoot_deg`` inside the θ limits on the side
    the one-sided approach comes from (an angle at the limit, as OpenPnP's ±180° gives the
    tip's angles, is measured 0.5° inside it: the angles are recorded, any will do)."""
    lim, m = cfg.stage.limits.theta, cfg.motion
    if lim is None or m.approach != "one_sided":
        return lambda t: t
    lo, hi, o = float(lim[0]), float(lim[1]), float(m.overshoot_deg)
    if m.direction_theta == "+":
        return lambda t: min(max(t, lo + o), hi) if hi - lo > o else t
    return lambda t: max(min(t, hi - o), lo) if hi - lo > o else t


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

    th_room = _theta_room(cfg)

    def add(kind: str, xy: Any, theta: float = 0.0, approach: str | None = None, *,
            z: Any = "step") -> None:
        out.append(PlannedPoint(len(out), kind, float(xy[0]), float(xy[1]),
                                th_room(float(theta)), zs[kind] if z == "step" else z,
                                approach))

    for g in _step_grid(cfg, "down"):
        add("down", park + g)
    back = backlash_offsets(cfg)  # approached the other way on x, y (calib.pnp.motion)
    for g in back:
        add("backlash", park + g, 0.0, "reverse_xy")
    pick = park + grip - a
    add("pick", pick, th_k)
    q = nominal_arm(cfg)
    up = [bottom - q + g for g in _step_grid(cfg, "up")]
    for p in up:
        add("up", p)
    if cfg.steps.up_second_z is not None:
        for p in up:
            add("upz", p)
    for t in st.theta_deg:
        add("theta", bottom, t)
    for _ in back:  # θ = 0 the usual way, then the other way (the mark turns by b_θ)
        add("backlash_theta", up[0])
        add("backlash_theta", up[0], 0.0, "reverse_theta")
    add("slip", up[0])
    add("place", pick, th_p)
    w = pick + a + _rot(th_p) @ q
    d = st.look_span_mm
    cross = [(0, 0), (d, 0), (-d, 0), (0, d), (0, -d), (d, d), (-d, -d), (d, -d), (-d, d)]
    for off in cross[: st.look_n]:
        add("look", w + np.asarray(off, float))
    for t in st.tip_theta_deg:
        add("tip", bottom, t)
    if cfg.spacer is not None:  # the head camera at a second height (calib.pnp.spacer)
        plan_spacer(cfg, add, pick, _step_grid(cfg, "down"))
    return out


# ---------------------------------------------------------------- the spacer (calib.pnp.spacer)
def spacer_z(cfg: Any) -> dict[str, float]:
    """The heights of the spacer's visit: ``bed`` (the slide's top at its park place:
    ``heights.pick_z``, where the head camera is calibrated), ``top`` (the slide's top on
    the spacer), ``pick`` and ``place`` (the nozzle's, on the spacer)."""
    h, t = cfg.heights, float(cfg.spacer.thickness_mm)
    place = h.pick_z if h.place_z is None else h.place_z
    return {"bed": float(h.pick_z), "top": float(h.pick_z) + t, "pick": float(h.pick_z) + t,
            "place": float(place) + t}


def look_centre(cfg: Any) -> np.ndarray:
    """Where the head camera sees the mark after ``place`` (the first ``look`` point)."""
    park = np.asarray(cfg.slide.park_xy, float)
    a = np.asarray(cfg.nozzle.nominal_offset_mm, float)
    pick = park + np.asarray(cfg.slide.grip_mm, float) - a
    return pick + a + _rot(cfg.nozzle.place_theta_deg) @ nominal_arm(cfg)


def shift_mm(cfg: Any) -> np.ndarray:
    """The nominal move of the slide onto the spacer (mm): ``spacer.xy`` − where the head
    camera sees the mark after ``place``."""
    return np.asarray(cfg.spacer.xy, float) - look_centre(cfg)


def plan_spacer(cfg: Any, add: Any, pick: np.ndarray, down_grid: np.ndarray) -> None:
    """Append the spacer's visit to a plan: ``add(kind, xy, theta, z=)``."""
    th = float(cfg.nozzle.place_theta_deg)
    d = shift_mm(cfg)
    z = spacer_z(cfg)
    h = cfg.heights
    add("zpick", pick, th, z=float(h.pick_z))
    add("zplace", pick + d, th, z=z["place"])
    for g in down_grid:
        add("downz", np.asarray(cfg.spacer.xy, float) + g, 0.0, z=None)
    add("zpick", pick + d, th, z=z["pick"])
    add("zplace", pick, th, z=float(h.pick_z if h.place_z is None else h.place_z))
