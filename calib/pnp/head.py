"""The cell's head: what the steps of ``calib cell`` ask of the nozzle, in one place.

:class:`CellHead` moves the nozzle for each planned point under the Safe Z rule (the
driver enforces it, :mod:`drivers.safez`; this module only says where the nozzle must be):
the head camera's steps and every sideways move at the travel height (safe Z or above),
the bottom camera's steps at their focus height, moving sideways below safe Z only between
two points inside ``bottom_camera.low_zone`` (a move declared low). The nozzle goes down
only inside the steps that need it: :meth:`CellHead.pick` (down to ``pick_z``, vacuum on,
up, then the proof that the slide is held), :meth:`CellHead.place` (down to ``place_z``,
vacuum off, optional blow-off, up), the bottom camera's steps.

The pick does not trust the typed nozzle offset: when the slide is not held after a pick
at the nominal offset, it picks again at offsets on a spiral of steps of
``slide.grip_radius_mm`` out to ``nozzle.offset_search_mm`` until it is, putting nothing
anywhere but where it was; the offset that held is recorded and the later steps (place,
look) use it. Whether the slide is held is read from the vacuum sense when the actuator
has one, else seen: the head camera looks where the slide lay, and a slide still there was
not picked (the bottom camera's first point then proves it is on the nozzle, before any
measurement is made with it).

What the slide is doing is kept in ``cell_state.json`` (:class:`SlideState`: on the bed,
on the nozzle, or a pick / place in progress, and where), written before every change, so
that the way out of any stop (:meth:`CellHead.way_out`: vacuum kept on if the slide is
held, the nozzle up to safe Z, nothing sideways) can say where the slide is, and
``--resume`` continues from there (:meth:`CellHead.recover`: a pick or place cut short is
finished by putting the slide down where it was taken). The same class drives the dry run
(:mod:`calib.pnp.dryrun`) over a stage that only records.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calib.acquire import ActionDone, Moved
from calib.errors import CalibError
from calib.plan import PlannedPoint
from calib.pnp.plan import BOTTOM_STEPS
from calib.recording import atomic_write_json

__all__ = ["CellHead", "SlideState", "PickError", "offset_candidates", "STATE_NAME"]

STATE_NAME = "cell_state.json"


class PickError(CalibError):
    """The slide could not be picked (no attempt held it), or is not on the nozzle."""


@dataclass
class SlideState:
    """Where the slide is (``cell_state.json``).

    Attributes
    ----------
    where : {"bed", "nozzle", "picking", "placing"}
        On the bed; on the nozzle; a pick or a place in progress (the vacuum on, the slide
        perhaps held).
    vacuum : bool
        The vacuum as last switched.
    at : list of float or None
        Head ``[x, y, θ]`` of the pick or place (where the slide was taken or put down).
    point : int or None
        The plan point of that pick or place.
    """

    where: str = "bed"
    vacuum: bool = False
    at: list[float] | None = None
    point: int | None = None

    @classmethod
    def load(cls, path: Path | None) -> SlideState:
        if path is None or not path.exists():
            return cls()
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
            return cls(str(d["where"]), bool(d["vacuum"]), d.get("at"), d.get("point"))
        except (ValueError, KeyError, TypeError, OSError) as exc:
            from calib.errors import RecordingError

            raise RecordingError(f"{path}: unreadable slide state ({exc})") from None

    def words(self) -> str:
        """Where the slide is, for the operator."""
        at = "" if self.at is None else f" at head ({self.at[0]:.3f}, {self.at[1]:.3f})"
        return {"bed": f"the slide lies on the bed (put down{at})" if self.at is not None
                else "the slide lies on the bed at its place",
                "nozzle": "the slide is on the nozzle, vacuum on",
                "picking": f"a pick was in progress{at}: the vacuum is on and the slide may be "
                           "on the nozzle",
                "placing": f"a place was in progress{at}: the slide may still be on the "
                           "nozzle"}[self.where]


def offset_candidates(nominal: Any, radius_mm: float, reach_mm: float) -> np.ndarray:
    """Nozzle offsets to try, nearest the nominal first: the nominal, then a square grid
    out to ``radius_mm`` whose spacing (0.9 √2 ``reach_mm``) puts any offset within the
    radius within 0.9 ``reach_mm`` of one (the grip radius: the pick there holds), ordered
    by distance and then angle. Shape (K, 2)."""
    a = np.asarray(nominal, float).reshape(2)
    if radius_mm <= 0 or reach_mm <= 0:
        return a[None, :]
    step_mm = 0.9 * math.sqrt(2.0) * reach_mm
    n = int(math.ceil(radius_mm / step_mm))
    g = np.arange(-n, n + 1) * step_mm
    gx, gy = np.meshgrid(g, g)
    d = np.column_stack([gx.ravel(), gy.ravel()])
    r = np.hypot(d[:, 0], d[:, 1])
    keep = r <= radius_mm + step_mm / math.sqrt(2) - 1e-12
    d, r = d[keep], r[keep]
    ang = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * math.pi)
    order = np.lexsort((ang, np.round(r, 9)))
    return a + d[order]


def _z(p: PlannedPoint, h: dict[str, float], key: str) -> float:
    """The height a pick or place at ``p`` goes down to: the point's own (a spacer's), else
    the configured one (``heights.pick_z`` / ``place_z``)."""
    return h[key] if p.z is None else float(p.z)


def _at(p: PlannedPoint) -> tuple[float, ...]:
    """Where a pick or place works, for the slide's state: x, y, θ (and z when planned)."""
    return (p.x, p.y, p.theta or 0.0, *(() if p.z is None else (float(p.z),)))


class CellHead:
    """The nozzle as the cell's steps use it (see the module).

    Parameters
    ----------
    cfg : calib.pnp.config.PnpConfig
    stage : drivers.base.Stage
        With a head (``stage.limits.z`` configured) or without one (no Z: the nozzle never
        goes down; only the vacuum switches).
    state_path : Path, optional
        ``cell_state.json`` (none: not persisted).
    world : drivers.sim.world.World, optional
        A rehearsal's simulated slide (a real controller, the world on the host side): it
        is told of every vacuum change at the pose the controller reports, and says
        whether the slide is held.
    slide_seen : callable, optional
        ``slide_seen(head_xy) -> bool``: the head camera at ``head_xy`` sees the slide (the
        proof of a pick without a vacuum sense).
    """

    def __init__(self, cfg: Any, stage: Any, *, state_path: Path | None = None,
                 world: Any = None,
                 slide_seen: Callable[[Any], bool] | None = None) -> None:
        from calib.pnp.plan import heights

        self.cfg = cfg
        self.stage = stage
        self.h = heights(cfg)
        self.has_z = bool(self.h) and getattr(stage, "head", None) is not None
        if self.has_z and stage.nozzle is not None and stage.nozzle.name != cfg.nozzle.name:
            stage.select_nozzle(cfg.nozzle.name)
        self.feed = cfg.stage.feed_mm_min
        self.zone = cfg.bottom_camera.low_zone
        self.state_path = state_path
        self.state = SlideState.load(state_path)
        if state_path is not None and not state_path.exists():
            atomic_write_json(state_path, asdict(self.state))
        self.world = world
        self.slide_seen = slide_seen
        self.last: PlannedPoint | None = None  # the last point moved to (for low moves)
        from calib.approach import ApproachState
        from calib.pnp.motion import cell_approach

        self.approach = cell_approach(cfg)  # (one-sided: calib.pnp.motion)
        self.astate = ApproachState()  # (unknown at the start: the first move pre-moves)
        self._aborts = self._abort_count()  # (the driver's stops after an error so far)

    # ------------------------------------------------------------------ state
    def _set(self, where: str, vacuum: bool, at: Any = None, point: int | None = None) -> None:
        self.state = SlideState(where, vacuum, None if at is None else [float(v) for v in at],
                                point)
        if self.state_path is not None:
            atomic_write_json(self.state_path, asdict(self.state))

    # ------------------------------------------------------------------ motion
    def _in_zone(self, p: PlannedPoint | None) -> bool:
        z = self.zone
        return (p is not None and z is not None and p.kind in BOTTOM_STEPS
                and z.x[0] <= p.x <= z.x[1] and z.y[0] <= p.y <= z.y[1])

    def _in_zone_at(self, p: PlannedPoint, xy: Any) -> bool:
        """A bottom camera point's move that ends at ``xy`` (its pre-move) stays low."""
        z = self.zone
        return (z is not None and p.kind in BOTTOM_STEPS
                and z.x[0] <= xy[0] <= z.x[1] and z.y[0] <= xy[1] <= z.y[1])

    def _go(self, x: float, y: float, theta: float | None, z: float | None, low: bool,
            settle: bool) -> Any:
        """One straight move (the driver's Safe Z rule), without the driver's fixed settle
        when ``settle`` is False (a pre-move; a point the camera settles by sight)."""
        st = self.stage
        saved = None if settle else getattr(st, "settle_s", None)
        try:
            if saved is not None:
                st.settle_s = 0.0
            if not self.has_z:
                return st.move_to(x, y, theta, feed=self.feed)
            return st.move_to(x, y, theta, z=z, feed=self.feed, low=low)
        finally:
            if saved is not None:
                st.settle_s = saved

    def move(self, p: PlannedPoint, *, settle: bool = True) -> Moved:
        """The move step of a planned point: x, y, θ, and the step's height (the head
        camera's steps and the actions' approach at the travel height), reached by a last
        move in the approach's direction on every axis (``motion``; a point's own
        ``approach`` reverses it: the backlash points): a pre-move to the overshoot before
        the point when the straight move would not (at the point's height; below Safe Z
        only inside the low zone, else the driver goes up and down again). ``settle``
        False: no fixed settle after it (the camera settles by sight). Returns the
        read-back and the approach directions (the point's record keeps them)."""
        from calib.approach import AXES, ApproachState, for_point, moved, pre_position

        z = p.z if self.has_z and p.kind in BOTTOM_STEPS else None
        target = (p.x, p.y, p.theta)
        state = self.astate
        last = state.last
        if last is not None and (last[0], last[1]) != (p.x, p.y):
            # a sideways move approaches x AND y afresh (an axis left where it was keeps
            # its positioning error: a grid's rows would share one, and the fit's σ assumes
            # independent ones); θ-only moves keep x, y (the circle's one shared position)
            state = ApproachState(last, (0, 0, state.direction[2]))
        pre = pre_position(for_point(self.approach, p), state, target)
        was_low = self._in_zone(self.last)
        if pre is not None:
            low = was_low and self._in_zone_at(p, pre)
            self._go(pre[0], pre[1], pre[2], z, low, settle=False)
            self.astate = moved(self.astate, self.astate.last, pre)
            was_low = self._in_zone_at(p, pre)
        pos = self._go(p.x, p.y, p.theta, z, was_low and self._in_zone(p), settle)
        self.astate = moved(self.astate, self.astate.last, target)
        self.last = p
        return Moved(pos, {a: d for a, d in zip(AXES, self.astate.direction, strict=True)
                           if a != "theta" or p.theta is not None})

    def goto(self, x: float, y: float, theta: float | None = None, *,
             z: float | None = None) -> Any:
        """Move the head as the calibration's moves were made (the one-sided approach):
        what :meth:`calib.pnp.ops.CellCalibration.nozzle_over` and ``place`` assume. ``z``
        a height to end at (a bottom camera measurement); the read-back position."""
        kind = "up" if z is not None else "goto"
        return self.move(PlannedPoint(-1, kind, float(x), float(y), theta, z)).readback

    def down(self, z: float) -> Any:
        """Lower (or raise) the nozzle to ``z`` without moving sideways (nothing without a Z
        axis); the position read back."""
        return self.stage.move_z(z) if self.has_z else self.stage.position()

    def up(self) -> Any:
        """The nozzle back up to safe Z, without moving sideways."""
        return self.stage.rise_to_safe_z() if self.has_z else None

    def _rise_forced(self) -> Any:
        """Up to safe Z even when the stage asks to be homed after a stop (Z alone, from
        the controller's read-back): the way out."""
        try:
            return self.stage.rise_to_safe_z(force=True)
        except TypeError:  # (a stage without the option)
            return self.stage.rise_to_safe_z()


    def _pose(self) -> Any:
        pos = self.stage.position()
        return (pos.x, pos.y, pos.theta, getattr(pos, "z", None))

    def vacuum(self, on: bool) -> None:
        """Switch the vacuum (a rehearsal's simulated slide follows)."""
        self._vacuum(on)

    def _vacuum(self, on: bool) -> None:
        """The vacuum on (the pump first, where there is one, then the valve) or off (the
        valve, then the pump)."""
        acts = getattr(self.stage, "actuators", {}) or {}
        pump = "pump" in acts
        if on and pump:
            self.stage.actuate("pump", True)
        self.stage.actuate("vacuum", bool(on))
        if not on and pump:
            self.stage.actuate("pump", False)
        if self.world is not None:  # a rehearsal: the simulated slide follows the vacuum
            pose = self._pose()
            if on:
                self.world.pick(pose)
            else:
                self.world.place(pose)

    def _holding(self) -> tuple[bool | None, dict[str, Any] | None]:
        """Whether the slide is held (None: no way to tell here) and the reading."""
        if self.world is not None:
            held = bool(self.world.carrying())
            return held, {"how": "rehearsal (simulated slide)", "holding": held}
        acts = getattr(self.stage, "actuators", {}) or {}
        act = acts.get("vacuum")
        if act is not None and act.sense is not None:
            r = self.stage.read_sensor("vacuum")
            return bool(r.holding), {"how": "vacuum sense", "value": r.value,
                                     "holding": bool(r.holding), "level": act.sense.level()}
        return None, None

    # ------------------------------------------------------------------ the actions
    def pick(self, p: PlannedPoint, *, nominal_offset: Any, mark_xy: Any = None) -> ActionDone:
        """Pick the slide at ``p`` (the nominal offset's pick position), searching the
        offset when the slide is not held (see the module).

        Parameters
        ----------
        nominal_offset : (2,)
            The nozzle offset ``p`` was computed with (``p`` = grip point − offset).
        mark_xy : (2,), optional
            Where the head camera sees the slide's mark (the head position that centres
            it): where to look for the slide after an attempt without a vacuum sense.

        Raises
        ------
        PickError
            No attempt held the slide (it is left where it lay, the vacuum off).
        """
        c = self.cfg
        a0 = np.asarray(nominal_offset, float)
        grip = np.array([p.x, p.y]) + a0
        cands = offset_candidates(a0, c.nozzle.offset_search_mm, c.slide.grip_radius_mm)
        attempts: list[dict[str, Any]] = []
        for k, a in enumerate(cands):
            s = grip - a
            at = PlannedPoint(p.index, p.kind, float(s[0]), float(s[1]), p.theta, p.z)
            if k > 0:
                self.move(at)  # (sideways: at the travel height)
            self._set("picking", True, _at(at), p.index)
            bottom = self.down(_z(at, self.h, "pick_z")) if self.has_z else self.stage.position()
            self._vacuum(True)
            self.up()
            held, reading = self._holding()
            how = reading["how"] if reading else "vacuum sense"
            if held is None:
                how = "head camera"
                held = self._gone(mark_xy)
                if k == 0 and held is None:
                    held = True  # (nothing to tell by: the bottom camera's first point will)
                    how = "not checked here"
            attempts.append({"offset_mm": [float(v) for v in a], "head_xy": [at.x, at.y],
                             "held": held, "how": how, **({"reading": reading}
                                                          if reading else {})})
            if held:
                self._set("nozzle", True, _at(at), p.index)
                return ActionDone(commanded=at, readback=bottom,
                                  extra={"attempts": attempts, "offset_mm":
                                         [float(v) for v in a], "proof": how})
            self._put_back(at)
        raise PickError(
            f"step 'pick' (point {p.index}): the slide was not held after {len(attempts)} "
            f"pick{'s' if len(attempts) != 1 else ''} at nozzle offsets up to "
            f"{c.nozzle.offset_search_mm:g} mm from nozzle.nominal_offset_mm = "
            f"{[round(float(v), 3) for v in a0]} ({attempts[-1]['how']}); the slide lies "
            "where it was, the vacuum is off: check heights.pick_z (the tip must touch the "
            "slide), the vacuum (actuators.vacuum), slide.grip_mm and "
            "nozzle.nominal_offset_mm, then continue with --resume")

    def _gone(self, mark_xy: Any) -> bool | None:
        """After an attempt without a sense: the slide is not where it lay (True), is still
        there (False), or there is no way to look (None)."""
        if self.slide_seen is None or mark_xy is None:
            return None
        return not self.slide_seen(mark_xy)

    def _put_back(self, at: PlannedPoint) -> None:
        """After a pick that did not hold: at the same place, vacuum off (whatever is on the
        tip goes back where it was taken)."""
        if self.last is None or abs(self.last.x - at.x) > 1e-9 or abs(self.last.y - at.y) > 1e-9:
            self.move(at)
        if self.has_z:
            self.down(_z(at, self.h, "pick_z"))
        self._vacuum(False)
        self.up()
        self._set("bed", False, None, None)

    def place(self, p: PlannedPoint) -> ActionDone:
        """Put the slide down at ``p``: down to ``place_z``, vacuum off, optional blow-off,
        up."""
        at = _at(p)
        self._set("placing", True, at, p.index)
        bottom = self.down(_z(p, self.h, "place_z")) if self.has_z else self.stage.position()
        self._vacuum(False)
        self._blow_off()
        self.up()
        self._set("bed", False, at, p.index)
        return ActionDone(readback=bottom)

    def _blow_off(self) -> None:
        acts = getattr(self.stage, "actuators", {}) or {}
        if "blow_off" in acts:
            self.stage.actuate("blow_off", True)
            self.stage.actuate("blow_off", False)

    # ------------------------------------------------------------------ start, end, way out
    def recover(self) -> str | None:
        """At the start of a resumed run: finish what a stop cut short (see the module);
        returns what was done, for the operator."""
        st = self.state
        if st.where == "nozzle":
            self._vacuum_on_again()
            return "the slide is on the nozzle: vacuum on again, continuing the carry"
        if st.where in ("picking", "placing") and st.at is not None:
            key = "pick_z" if st.where == "picking" else "place_z"
            at = PlannedPoint(st.point or 0, "pick" if st.where == "picking" else "place",
                              float(st.at[0]), float(st.at[1]), float(st.at[2]),
                              float(st.at[3]) if len(st.at) > 3 else self.h.get(key))
            self.move(at)
            if self.has_z:
                self.down(_z(at, self.h, key))
            self._vacuum(False)
            self.up()
            what = st.where
            self._set("bed", False, None if what == "picking" else st.at, None)
            return (f"the {'pick' if what == 'picking' else 'place'} cut short at head "
                    f"({at.x:.3f}, {at.y:.3f}) finished: the slide put down there")
        return None

    def _vacuum_on_again(self) -> None:
        """The vacuum on again without a pick (a controller reset switches outputs off)."""
        acts = getattr(self.stage, "actuators", {}) or {}
        if "pump" in acts:
            self.stage.actuate("pump", True)
        self.stage.actuate("vacuum", True)

    def finish(self) -> None:
        """The normal end: the nozzle up to safe Z, the vacuum off."""
        self.up()
        acts = getattr(self.stage, "actuators", {}) or {}
        self.stage.actuate("vacuum", False)
        if "pump" in acts:
            self.stage.actuate("pump", False)

    def _abort_count(self) -> int:
        return int((getattr(self.stage, "stats", None) or {}).get("aborts", 0))

    def way_out(self, exc: BaseException) -> str:
        """When anything stops the run: keep the vacuum on if the slide may be held, raise
        the nozzle to safe Z without moving sideways; say where the nozzle and the slide
        are."""
        notes = []
        st = self.state
        stopped = self._abort_count() > self._aborts
        if stopped and st.vacuum:
            notes.append("the driver stopped the controller in the middle of a move (feed "
                         "hold, then a reset): a reset switches GRBL's coolant outputs off, so "
                         "the vacuum may have been off for a moment")
        if st.vacuum and st.where in ("nozzle", "picking", "placing"):
            try:
                self._vacuum_on_again()
            except Exception as err:  # noqa: BLE001 - the operator must hear it
                notes.append(f"the vacuum could not be switched on again ({err}): check "
                             "that the slide is still on the nozzle")
        if self.has_z:
            try:
                pos = self._rise_forced() or self.stage.position()
                notes.append(f"the nozzle rose to safe Z: z = {pos.z:.3f} at head "
                             f"({pos.x:.3f}, {pos.y:.3f}), nothing moved sideways")
            except Exception as err:  # noqa: BLE001
                where = ""
                with contextlib.suppress(Exception):
                    q = self.stage.position()
                    where = f" (last read at ({q.x:.3f}, {q.y:.3f}) z = {q.z:.3f})"
                notes.append(f"the nozzle could not be raised to safe Z ({type(err).__name__}: "
                             f"{err}){where}: it may be below safe Z; raise it by hand (Z "
                             "only) before moving the head")
        if st.where == "nozzle":
            held = None
            with contextlib.suppress(Exception):
                held, _ = self._holding()
            if held is False:  # a reset switched the vacuum off: the slide fell
                notes.append("the vacuum sense (or the simulated slide) says the nozzle no "
                             "longer holds the slide: a stop that reset the controller "
                             "switched its vacuum output off for a moment, and the slide fell "
                             "near the head's position; put it back at slide.park_xy and start "
                             "a new run")
                return "; ".join(notes)
        notes.append(st.words())
        resume = {"nozzle": "--resume continues with the slide on the nozzle (keep the "
                            "vacuum on)",
                  "picking": "--resume puts it down where it was picked and picks it again",
                  "placing": "--resume puts it down there and continues",
                  "bed": "--resume continues from there"}[st.where]
        return "; ".join(notes) + f"; {resume}"
