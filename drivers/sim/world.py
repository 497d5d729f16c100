"""What the simulated nozzle carries: objects on the bed, picked and placed by vacuum.

A :class:`World` holds the objects of a simulated pick-and-place cell (the
calibration slide, parts), the obstacles on the bed and the true nozzle geometry.
Attached to a simulated controller it listens to the board's outputs
(:mod:`drivers.sim.io`): when every output of :attr:`World.vacuum_outputs` is on (GRBL's
flood coolant ``M8`` by default; a LumenPnP valve ``pin8`` and pump ``fan0``...) the
vacuum is on and picks the object whose grip point is under the nozzle tip; when one goes
off the object is put down where it is. A picked object moves with the head and turns with
θ about the nozzle's θ axis; a placed one stays. The controller switches an output when it
executes the line, so a host sends it after the move has completed (the drivers do).

Z (when the objects have a ``top_z`` and the controller a Z axis): the object is picked
only with the tip at its top surface (within ``gap_mm`` above, ``compliance_mm`` below: the
nozzle's spring); moving sideways with the tip, or the bottom of what it carries, below the
top of an obstacle (or of an object lying on the bed) is a collision, recorded in
:attr:`World.collisions`. The vacuum sensor input (:attr:`World.sensor_input`) reads
"holding" only while the vacuum is on and an object is on the nozzle.

Geometry (all true values, world = the controller's machine coordinates, mm):
the head reference is at the stage position ``s``; the θ axis is at ``s + axis``;
the nozzle tip at ``s + axis + R(θ) runout``, at height ``z_sign * Z + z_offset``. An
object's pose is ``(x, y, φ)``: the position of its mark and the angle of the mark's
printed x axis, degrees.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["WorldObject", "World", "Obstacle", "Collision", "VACUUM_ON", "VACUUM_OFF"]

#: The M-codes the world listens to (GRBL's flood-coolant output drives the vacuum valve).
VACUUM_ON, VACUUM_OFF = 8, 9


def _rot(theta_deg: float) -> np.ndarray:
    t = math.radians(theta_deg)
    return np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])


@dataclass
class WorldObject:
    """One object: a printed mark (seen from above, and mirrored from below).

    Attributes
    ----------
    name : str
    family, tag_id, size_mm : str, int, float
        The mark printed on it.
    x, y, phi_deg : float
        Pose of the mark on the bed (while not carried), mm and degrees.
    grip : (float, float)
        Where the nozzle grips it, in the object's frame (mm, mark frame with y up:
        the stage's axes at φ = 0).
    carried : bool
        On the nozzle.
    rel : (float, float, float)
        While carried: pose of the mark in the nozzle-tip frame (which turns with θ).
    top_z : float or None
        Height of its top surface where it lies (mm, the nozzle's z); ``None``: heights are
        not modelled (picked at any height).
    thickness_mm : float
        How far it hangs below the tip while carried.
    footprint_mm : (float, float) or None
        Its extent (w, h) centred on the mark, as an obstacle while it lies on the bed
        (``None``: not an obstacle).
    mark_below_mm : float
        While carried: how far below the tip a camera looking up sees its mark (a part's
        underside: its thickness; the slide's mark, seen through the glass on its top
        face: 0).
    """

    name: str
    family: str
    tag_id: int
    size_mm: float
    x: float
    y: float
    phi_deg: float = 0.0
    grip: tuple[float, float] = (0.0, 0.0)
    carried: bool = False
    rel: tuple[float, float, float] = (0.0, 0.0, 0.0)
    top_z: float | None = None
    thickness_mm: float = 1.0
    footprint_mm: tuple[float, float] | None = None
    mark_below_mm: float = 0.0

    def grip_point(self) -> np.ndarray:
        """Where the grip point lies on the bed (mm)."""
        return np.array([self.x, self.y]) + _rot(self.phi_deg) @ np.asarray(self.grip, float)


@dataclass(frozen=True)
class Obstacle:
    """Something standing on the bed: a box ``x`` × ``y`` (mm) up to height ``top_z``."""

    name: str
    x: tuple[float, float]
    y: tuple[float, float]
    top_z: float


@dataclass(frozen=True)
class Collision:
    """The tip (``what = "nozzle"``) or a carried object hit ``obstacle`` on the move from
    ``start`` to ``end`` (true tip positions ``(x, y, z)``)."""

    what: str
    obstacle: str
    start: tuple[float, float, float]
    end: tuple[float, float, float]


def _hits_box(p0: np.ndarray, p1: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """True when the segment p0 -> p1 (3-D) meets the box [lo, hi] (slab method)."""
    t0, t1 = 0.0, 1.0
    d = p1 - p0
    for i in range(3):
        if abs(d[i]) < 1e-12:
            if p0[i] < lo[i] or p0[i] > hi[i]:
                return False
            continue
        a, b = (lo[i] - p0[i]) / d[i], (hi[i] - p0[i]) / d[i]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
        if t0 > t1:
            return False
    return True


class World:
    """The simulated bed and nozzle.

    Parameters
    ----------
    axis : (float, float)
        True θ-axis position relative to the head reference, mm.
    runout : (float, float)
        True offset of the nozzle tip from the θ axis at θ = 0, mm.
    grip_radius_mm : float
        An object is picked when its grip point is within this distance of the tip.
    vacuum_outputs : sequence of str
        The board outputs that must all be on for the nozzle to have vacuum (the valve and
        the pump): ``("flood",)`` = GRBL's ``M8``/``M9``; see :mod:`drivers.sim.io`.
    sensor_input : str
        The input the vacuum sensor is read on (``adc1`` for Marlin's ``M3426 C1``, ``in0``
        for grblHAL's ``M66 P0``, a switch name for Smoothieware's ``$S``).
    sensor_levels : (float, float)
        What the sensor reads holding a part, and open.
    z_axis, z_sign, z_offset : str, int, float
        The nozzle's true height: ``z_sign * axis + z_offset`` of controller axis ``z_axis``.
    rotation_axis : str
        The controller axis that turns the nozzle (θ).
    gap_mm, compliance_mm : float
        The tip picks an object from ``gap_mm`` above its top to ``compliance_mm`` below
        (the nozzle's spring); deeper while moving sideways is a collision.
    obstacles : sequence of Obstacle
    bed_z : float, optional
        The bed's height (mm, the nozzle's z). With it an object put down comes to rest on
        what is under its mark: an obstacle's top (a spacer) or the bed, its ``top_z`` that
        plus its thickness. None: an object keeps its ``top_z`` wherever it is put.
    """

    def __init__(self, axis: Sequence[float], runout: Sequence[float] = (0.0, 0.0), *,
                 grip_radius_mm: float = 1.0, vacuum_outputs: Sequence[str] = ("flood",),
                 sensor_input: str = "vacuum_sense",
                 sensor_levels: tuple[float, float] = (1.0, 0.0), z_axis: str = "Z",
                 z_sign: int = 1, z_offset: float = 0.0, rotation_axis: str = "A",
                 gap_mm: float = 0.3, compliance_mm: float = 1.0,
                 obstacles: Sequence[Obstacle] = (), bed_z: float | None = None) -> None:
        self.axis = np.asarray(axis, dtype=float).reshape(2)
        self.runout = np.asarray(runout, dtype=float).reshape(2)
        self.grip_radius_mm = float(grip_radius_mm)
        self.objects: dict[str, WorldObject] = {}
        self.vacuum = False
        self.vacuum_outputs = tuple(vacuum_outputs)
        self.sensor_input = sensor_input
        self.sensor_levels = (float(sensor_levels[0]), float(sensor_levels[1]))
        self.z_axis, self.z_sign, self.z_offset = z_axis, int(z_sign), float(z_offset)
        self.rotation_axis = rotation_axis
        self.gap_mm, self.compliance_mm = float(gap_mm), float(compliance_mm)
        self.obstacles: list[Obstacle] = list(obstacles)
        self.bed_z = None if bed_z is None else float(bed_z)
        #: Every collision seen, in order.
        self.collisions: list[Collision] = []
        self._outputs: dict[str, float] = {}
        #: (event, object name or None, true head pose) for every vacuum change.
        self.events: list[tuple[str, str | None, tuple[float, float, float]]] = []
        self._pose: Callable[[], Sequence[float | None]] | None = None
        #: Called after every pick or place (e.g. to persist the world).
        self.listeners: list[Callable[[World], None]] = []

    # ------------------------------------------------------------------ geometry
    def tip(self, head: Sequence[float | None]) -> np.ndarray:
        """Nozzle-tip position for a true head pose ``(x, y, θ)``."""
        th = float(head[2] or 0.0)
        return np.array([head[0], head[1]], dtype=float) + self.axis + _rot(th) @ self.runout

    def add(self, obj: WorldObject) -> None:
        """Put an object on the bed (replaces one of the same name)."""
        self.objects[obj.name] = obj

    def pose_of(self, name: str, head: Sequence[float | None]) -> tuple[float, float, float]:
        """Where an object's mark is now, ``(x, y, φ)`` (carried: follows ``head``)."""
        o = self.objects[name]
        if not o.carried:
            return (o.x, o.y, o.phi_deg)
        th = float(head[2] or 0.0)
        p = self.tip(head) + _rot(th) @ np.array(o.rel[:2])
        return (float(p[0]), float(p[1]), o.rel[2] + th)

    def visible(self, head: Sequence[float | None], *, carried: bool) -> list[
            tuple[WorldObject, tuple[float, float, float]]]:
        """Objects on the bed (``carried=False``) or on the nozzle, with their poses."""
        return [(o, self.pose_of(o.name, head)) for o in self.objects.values()
                if o.carried == carried]

    def carrying(self) -> bool:
        """Something is on the nozzle."""
        return any(o.carried for o in self.objects.values())

    # ------------------------------------------------------------------ vacuum
    def pick(self, head: Sequence[float | None], z: float | None = None) -> str | None:
        """Vacuum on: grip the object whose grip point is nearest the tip (within reach and,
        when heights are modelled, with the tip ``z`` at its top surface). ``head`` is the
        true head pose ``(x, y, θ)`` or ``(x, y, θ, z)`` (tip height)."""
        if z is None and len(head) > 3 and head[3] is not None:
            z = float(head[3])  # type: ignore[arg-type]
        self.vacuum = True
        tip = self.tip(head)
        best, dist = None, self.grip_radius_mm
        for o in self.objects.values():
            if o.carried:
                continue
            if z is not None and o.top_z is not None and \
                    not o.top_z - self.compliance_mm <= z <= o.top_z + self.gap_mm:
                continue  # the tip is not on it: vacuum sucks air
            d = float(np.linalg.norm(o.grip_point() - tip))
            if d <= dist:
                best, dist = o, d
        if best is not None:
            th = float(head[2] or 0.0)
            rel = _rot(-th) @ (np.array([best.x, best.y]) - tip)
            best.rel = (float(rel[0]), float(rel[1]), best.phi_deg - th)
            best.carried = True
        self._event("pick", best.name if best else None, head)
        return best.name if best else None

    def place(self, head: Sequence[float | None]) -> list[str]:
        """Vacuum off: whatever is carried stays where it is now."""
        self.vacuum = False
        names = []
        for o in self.objects.values():
            if o.carried:
                o.x, o.y, o.phi_deg = self.pose_of(o.name, head)
                o.carried = False
                if o.top_z is not None and self.bed_z is not None:
                    o.top_z = self.rest_z(o.x, o.y) + o.thickness_mm
                names.append(o.name)
        self._event("place", names[0] if names else None, head)
        return names

    def rest_z(self, x: float, y: float) -> float:
        """The height of what lies under ``(x, y)``: the highest obstacle there, else the bed
        (needs ``bed_z``)."""
        tops = [o.top_z for o in self.obstacles
                if o.x[0] <= x <= o.x[1] and o.y[0] <= y <= o.y[1]]
        return max([float(self.bed_z or 0.0), *tops])

    def slip(self, name: str, dx: float, dy: float, dphi_deg: float = 0.0) -> None:
        """Fault injection: a carried object slides on the nozzle (tip frame, mm)."""
        o = self.objects[name]
        o.rel = (o.rel[0] + dx, o.rel[1] + dy, o.rel[2] + dphi_deg)

    def _event(self, what: str, name: str | None, head: Sequence[float | None]) -> None:
        pose = (float(head[0] or 0.0), float(head[1] or 0.0), float(head[2] or 0.0))
        self.events.append((what, name, pose))
        for fn in list(self.listeners):
            fn(self)

    def holding(self) -> bool:
        """The vacuum is on and something is on the nozzle."""
        return self.vacuum and self.carrying()

    def sensor_value(self) -> float:
        """What the vacuum sensor reads now (``sensor_levels``: holding, or open)."""
        return self.sensor_levels[0] if self.holding() else self.sensor_levels[1]

    # ------------------------------------------------------------------ Z
    def tip_z(self, axes: Mapping[str, float]) -> float | None:
        """The true tip height at controller axes ``axes`` (``None`` without the Z axis)."""
        v = axes.get(self.z_axis)
        return None if v is None else self.z_sign * float(v) + self.z_offset

    def _head(self, axes: Mapping[str, float]) -> tuple[float, float, float]:
        return (float(axes.get("X", 0.0)), float(axes.get("Y", 0.0)),
                float(axes.get(self.rotation_axis, 0.0)))

    def check_motion(self, start: Mapping[str, float], end: Mapping[str, float]) -> None:
        """Record a :class:`Collision` for every obstacle the move from ``start`` to ``end``
        (true controller axes) takes the tip, or what it carries, into."""
        z0, z1 = self.tip_z(start), self.tip_z(end)
        if z0 is None or z1 is None:
            return
        t0, t1 = self.tip(self._head(start)), self.tip(self._head(end))
        sideways = float(np.linalg.norm(t1 - t0)) > 1e-6
        carried = [o for o in self.objects.values() if o.carried]
        hang = max((o.thickness_mm for o in carried), default=0.0)
        what = f"{carried[0].name} on the nozzle" if carried else "nozzle"
        for name, lo, hi in self._boxes():
            top = hi[2]
            if not sideways:  # straight down onto it: the spring takes compliance_mm
                hi = hi.copy()
                hi[2] = top - self.compliance_mm - hang
            for p0, p1 in ((np.array([*t0, z0 - hang]), np.array([*t1, z1 - hang])),):
                if _hits_box(p0, p1, lo, hi):
                    c = Collision(what, name, (float(t0[0]), float(t0[1]), z0),
                                  (float(t1[0]), float(t1[1]), z1))
                    self.collisions.append(c)
                    for fn in list(self.listeners):
                        fn(self)

    def _boxes(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        out = [(o.name, np.array([o.x[0], o.y[0], -np.inf]), np.array([o.x[1], o.y[1], o.top_z]))
               for o in self.obstacles]
        for o in self.objects.values():
            if o.carried or o.top_z is None or o.footprint_mm is None:
                continue
            w, h = o.footprint_mm
            out.append((o.name, np.array([o.x - w / 2, o.y - h / 2, -np.inf]),
                        np.array([o.x + w / 2, o.y + h / 2, o.top_z])))
        return out

    # ------------------------------------------------------------------ controller hook
    def attach(self, controller: Any) -> None:
        """Listen to a simulated controller's outputs and moves; be its vacuum sensor."""
        controller.io.listeners.append(self.on_output)
        controller.io.inputs[self.sensor_input] = self.sensor_value
        controller.motion_listeners.append(self.check_motion)

    def on_output(self, name: str, value: float, axes: Mapping[str, float]) -> None:
        """The controller's hook: the vacuum is on while every vacuum output is on; switching
        it on picks, off places (with the true head pose and tip height of ``axes``)."""
        if name not in self.vacuum_outputs:
            return
        self._outputs[name] = value
        on = all(self._outputs.get(n, 0.0) > 0 for n in self.vacuum_outputs)
        if on and not self.vacuum:
            self.pick(self._head(axes), self.tip_z(axes))
        elif not on and self.vacuum:
            self.place(self._head(axes))

    def on_mcode(self, code: int, head: Sequence[float | None]) -> None:
        """``M8`` picks, ``M9`` places (other codes are ignored): for a caller driving the
        world by hand; :meth:`attach` listens to the outputs instead."""
        if code == VACUUM_ON:
            self.pick(head)
        elif code == VACUUM_OFF:
            self.place(head)

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict[str, Any]:
        """JSON form (objects and their state), for a simulated cell that is resumed."""
        return {"vacuum": self.vacuum, "objects": [asdict(o) for o in self.objects.values()]}

    def load_state(self, d: dict[str, Any]) -> None:
        """Restore :meth:`to_dict` (objects replace those of the same name)."""
        self.vacuum = bool(d.get("vacuum", False))
        if self.vacuum:
            self._outputs = dict.fromkeys(self.vacuum_outputs, 1.0)
        for od in d.get("objects", []):
            od = dict(od)
            od["grip"] = tuple(od.get("grip", (0.0, 0.0)))
            od["rel"] = tuple(od.get("rel", (0.0, 0.0, 0.0)))
            if od.get("footprint_mm") is not None:
                od["footprint_mm"] = tuple(od["footprint_mm"])
            self.add(WorldObject(**od))
