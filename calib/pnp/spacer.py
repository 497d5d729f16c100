"""The head camera at a second height: the nozzle puts the slide on a spacer.

``[spacer]`` names a flat block of known thickness standing on the bed beside the slide's
park place. After the last step of the cell (``tip``) the nozzle picks the slide where
``place`` put it (step ``zpick``, at the place pose), puts it on the spacer at the same θ
(``zplace``), the head camera measures it there over its whole field (``downz``, the
``down`` grid again), and the nozzle takes it back to where it lay (``zpick``, ``zplace``
again): the slide ends where the next run expects it.

Why the nozzle and not a second mark on a block: picked and put down at the **same θ**,
the slide's mark moves by exactly the head's move between the pick and the place —
neither the nozzle offset, the slide's arm from the θ axis nor the runout enters — so its
position on the spacer is known in the frame of the ``look`` step (which saw it at the
bed's height just before). Both heights are then in one frame and the fit learns where the
image centre looks at each height (a tilted camera's drift, 12 µm per mm of height at
0.7°), not only the scale. A mark the operator puts on a block once has an xy nobody
knows: only the change of scale could be learnt.

This module holds the configuration tables (``[spacer]``, ``[sim.spacer]``), their checks
(each error names its key), the spacer steps' heights and targets, and the simulated
spacer (a :class:`drivers.sim.world.Obstacle`: a nozzle below its top beside it is a
collision). The fit is :func:`calib.pnp.heights.fit_down_heights`.

Annotations are real types (no ``from __future__ import annotations``): the shared
validator resolves them.
"""

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from calib.configschema import Pair, _f
from calib.errors import ConfigError

__all__ = ["SpacerConfig", "SimSpacerTruth", "SPACER_STEPS", "check_spacer", "spacer_target",
           "sim_spacer", "spacer_mark_xy"]

#: The steps of the spacer's visit (after ``tip``), in the order the plan has them.
SPACER_STEPS = ("zpick", "zplace", "downz")


@dataclass(frozen=True)
class SpacerConfig:
    """``[spacer]``: a flat block on the bed beside the slide's park place; the nozzle puts
    the slide on it so that the head camera is measured at a second height
    (``height_models.down``: ``CellCalibration`` operations then take ``board_mm=``)."""

    thickness_mm: float = _f("how much higher the slide lies on the spacer than at its park "
                             "place (the spacer's thickness: both on the same flat bed); at "
                             "least 0.05 mm, a few mm is best", unit="mm", lo=0.0, hi=100.0)
    xy: Pair = _f("head position at which the head camera sees the slide's mark once the "
                  "slide lies on the spacer (nominal, like slide.park_xy)", unit="mm")
    size_mm: Pair = _f("the spacer's top (x, y extent) around the slide's mark there: the "
                       "mark and the grip area must lie on it, and it must stand clear of "
                       "the slide at its park place", (15.0, 15.0), unit="mm")


@dataclass(frozen=True)
class SimSpacerTruth:
    """``[sim.spacer]``: the simulated spacer's truth (absent: as ``[spacer]`` says)."""

    xy: Pair | None = _f("true centre of its top on the bed (the frame of sim.slide.xy); "
                         "absent = sim.slide.xy moved as spacer.xy is from slide.park_xy",
                         None, unit="mm")
    thickness_mm: float | None = _f("true thickness; absent = spacer.thickness_mm", None,
                                    unit="mm", lo=0.0, hi=100.0)


def _rot(deg: float) -> np.ndarray:
    t = math.radians(deg)
    return np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])


# ------------------------------------------------------------------ checks
def check_spacer(ctx: Any, cfg: Any) -> None:
    """``[spacer]``: a Z axis, two distinct heights inside the Z limits and below Safe Z,
    its place inside the stage limits and clear of the slide's park place (each error a
    :class:`ConfigError` naming the key)."""
    sp = cfg.spacer
    if cfg.sim is not None and cfg.sim.spacer is not None and sp is None:
        raise ctx.fail("sim.spacer", "a simulated spacer needs the [spacer] table")
    if sp is None:
        return
    h = cfg.heights
    if h is None or cfg.stage.limits.z is None:
        raise ctx.fail("spacer", "the head camera's second height needs a Z axis "
                       "(stage.limits.z and [heights]): the nozzle puts the slide on the "
                       "spacer")
    from calib.height import check_heights
    from calib.pnp.plan import spacer_z

    z = spacer_z(cfg)
    try:
        check_heights([z["bed"], z["top"]], key="spacer.thickness_mm")
        check_heights([z["bed"], max(z["pick"], z["place"])], key="spacer.thickness_mm",
                      z_limits=cfg.stage.limits.z)
    except ConfigError as exc:
        raise ctx.fail("spacer.thickness_mm", str(exc).split(": ", 1)[1]) from None
    high = max(z["pick"], z["place"])
    if high >= h.safe_z:
        raise ctx.fail("spacer.thickness_mm", f"the nozzle puts the slide on the spacer at "
                       f"{high:g} mm, not below heights.safe_z = {h.safe_z:g} mm: it moves "
                       "sideways at Safe Z with the slide under it and must clear the spacer "
                       "(a thinner spacer, or a higher heights.safe_z)")
    if cfg.sim is not None and cfg.sim.slide.top_z is None:
        raise ctx.fail("sim.slide.top_z", "a simulated spacer needs the slide's height (the "
                       "slide lies higher on it)")
    _check_place(ctx, cfg)


def _footprint(cfg: Any, mark: np.ndarray, turn_deg: float) -> list[tuple[np.ndarray, float]]:
    """The slide as discs (centre, radius): its mark's square and its grip area, the slide
    turned by ``turn_deg`` from how it lay at first, its mark at ``mark``."""
    s = cfg.slide
    grip = mark + _rot(turn_deg) @ np.asarray(s.grip_mm, float)
    return [(mark, float(s.size_mm) / math.sqrt(2.0)), (grip, float(s.grip_radius_mm))]


def _check_place(ctx: Any, cfg: Any) -> None:
    sp = cfg.spacer
    c = np.asarray(sp.xy, float)
    half = np.asarray(sp.size_mm, float) / 2.0
    if np.any(half <= 0):
        raise ctx.fail("spacer.size_mm", f"{list(sp.size_mm)}: expected a positive extent")
    turn = float(cfg.nozzle.place_theta_deg - cfg.nozzle.pick_theta_deg)
    for centre, r in _footprint(cfg, c, turn):  # on the spacer: every part on its top
        if np.any(np.abs(centre - c) + r > half + 1e-9):
            raise ctx.fail("spacer.size_mm", f"{list(sp.size_mm)} mm: the slide's mark and its "
                           f"grip area (slide.grip_mm, slide.grip_radius_mm) do not fit on the "
                           f"spacer's top around spacer.xy = {list(sp.xy)}")
    park = np.asarray(cfg.slide.park_xy, float)
    from calib.pnp.plan import look_centre, plan_cell

    for mark, turned in ((park, 0.0), (look_centre(cfg), turn)):  # before and after place
        for centre, r in _footprint(cfg, mark, turned):
            gap = np.maximum(np.abs(centre - c) - half, 0.0)
            if float(np.hypot(*gap)) < r:
                raise ctx.fail("spacer.xy", f"{list(sp.xy)}: the spacer's top "
                               f"({sp.size_mm[0]:g} × {sp.size_mm[1]:g} mm) is not clear of the "
                               f"slide at its park place (slide.park_xy = {list(cfg.slide.park_xy)}"
                               "): stand it beside the park place, with room for the slide's "
                               "mark and grip area")
    lim = cfg.stage.limits
    for p in plan_cell(cfg):
        if p.kind not in SPACER_STEPS:
            continue
        for axis, v, rng in (("x", p.x, lim.x), ("y", p.y, lim.y)):
            if not rng[0] <= v <= rng[1]:
                raise ctx.fail("spacer.xy", f"{list(sp.xy)}: step {p.kind!r} (point {p.index}) "
                               f"needs head {axis} = {v:.3f}, outside stage.limits.{axis} = "
                               f"[{rng[0]:g}, {rng[1]:g}]")


# ------------------------------------------------------------------ the run's targets
def spacer_target(targets: Any, p: Any) -> Any:
    """Where a spacer step's point really goes (:class:`calib.pnp.targets.CellTargets`):
    the first ``zpick`` where ``place`` really put the slide, ``zplace`` onto the spacer that
    moved by the nominal shift, the second ``zpick`` where it was put on the spacer, the
    last ``zplace`` back where the first ``zpick`` took it; ``downz`` where the slide on the
    spacer is (the ``look`` step's first point moved as the slide was), then over the whole
    field as ``down``'s."""
    rec = {r.index: r for r in targets.recording.records.values()}
    plan = targets.recording.plan

    def cmd(q: Any) -> np.ndarray | None:
        r = rec.get(q.index) if q is not None else None
        return None if r is None else np.array([r.commanded["x"], r.commanded["y"]], float)

    def at(xy: np.ndarray) -> Any:
        return dataclasses.replace(p, x=float(xy[0]), y=float(xy[1]))

    acts = [q for q in plan if q.kind in ("zpick", "zplace")]
    place = next((q for q in plan if q.kind == "place"), None)
    look = next((q for q in plan if q.kind == "look"), None)
    place_xy, first = cmd(place), cmd(acts[0]) if acts else None
    if place_xy is None:
        return p
    planned = np.array([p.x, p.y])
    if p.kind == "downz":
        look_xy, put = cmd(look), cmd(acts[1]) if len(acts) > 1 else None
        if look_xy is not None and put is not None and first is not None:
            d_plan = np.array([acts[1].x - acts[0].x, acts[1].y - acts[0].y])
            planned = planned + (look_xy - np.array([look.x, look.y])) + (put - first - d_plan)
        from calib.pnp.plan import whole_field

        q = at(planned)
        return targets.field(q) if whole_field(targets.cfg, "downz") else q
    i = next(k for k, q in enumerate(acts) if q.index == p.index)
    if i == 0:
        return at(planned + place_xy - np.array([place.x, place.y]))
    if first is None:
        return p
    if i == 2 and cmd(acts[1]) is not None:  # where the slide was put on the spacer
        return at(cmd(acts[1]))  # type: ignore[arg-type]
    return at(planned + first - np.array([acts[0].x, acts[0].y]))


def spacer_mark_xy(recording: Any, p: Any) -> np.ndarray | None:
    """Where the head camera saw the slide's mark before the pick at ``p`` (where to look
    to prove the pick without a vacuum sense): the first ``look`` point before the spacer,
    the first ``downz`` point on it."""
    kind = "downz" if any(r.kind == "downz" for r in recording.records.values()
                          if r.index < p.index) else "look"
    r = next((r for r in sorted(recording.records.values(), key=lambda r: r.index)
              if r.kind == kind), None)
    return None if r is None else np.array([r.commanded["x"], r.commanded["y"]], float)


# ------------------------------------------------------------------ the simulated spacer
def sim_spacer(cfg: Any) -> Any:
    """The simulated spacer (:class:`drivers.sim.world.Obstacle`) and the bed's height, or
    None without ``[spacer]``."""
    if cfg.spacer is None or cfg.sim is None:
        return None
    from drivers.sim.world import Obstacle

    truth = cfg.sim.spacer
    d = np.asarray(cfg.spacer.xy, float) - np.asarray(cfg.slide.park_xy, float)
    c = (np.asarray(cfg.sim.slide.xy, float) + d if truth is None or truth.xy is None
         else np.asarray(truth.xy, float))
    t = (cfg.spacer.thickness_mm if truth is None or truth.thickness_mm is None
         else truth.thickness_mm)
    half = np.asarray(cfg.spacer.size_mm, float) / 2.0
    bed = float(cfg.sim.slide.top_z) - SLIDE_THICKNESS_MM
    return Obstacle("spacer", (float(c[0] - half[0]), float(c[0] + half[0])),
                    (float(c[1] - half[1]), float(c[1] + half[1])), bed + float(t)), bed


#: The simulated slide's thickness (drivers.sim.world.WorldObject's default), mm.
SLIDE_THICKNESS_MM = 1.0
