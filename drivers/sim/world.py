"""What the simulated nozzle carries: objects on the bed, picked and placed by vacuum.

A :class:`World` holds the objects of a simulated pick-and-place cell (the
calibration slide, parts) and the true nozzle geometry. Attached to a
:class:`~drivers.sim.SimController` it listens to the vacuum M-codes: ``M8``
(vacuum on) picks the object whose grip point is under the nozzle tip, ``M9``
(vacuum off) puts it down where it is. A picked object moves with the head and
turns with θ about the nozzle's θ axis; a placed one stays. GRBL runs ``M7``–``M9``
in step with motion; the controller calls the hook when it executes the line, so a
host sends the M-code after the move has completed (the calib drivers always do).

Geometry (all true values, world = the controller's machine coordinates, mm):
the head reference is at the stage position ``s``; the θ axis is at ``s + axis``;
the nozzle tip at ``s + axis + R(θ) runout``. An object's pose is ``(x, y, φ)``:
the position of its mark and the angle of the mark's printed x axis, degrees.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["WorldObject", "World", "VACUUM_ON", "VACUUM_OFF"]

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

    def grip_point(self) -> np.ndarray:
        """Where the grip point lies on the bed (mm)."""
        return np.array([self.x, self.y]) + _rot(self.phi_deg) @ np.asarray(self.grip, float)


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
    """

    def __init__(self, axis: Sequence[float], runout: Sequence[float] = (0.0, 0.0), *,
                 grip_radius_mm: float = 1.0) -> None:
        self.axis = np.asarray(axis, dtype=float).reshape(2)
        self.runout = np.asarray(runout, dtype=float).reshape(2)
        self.grip_radius_mm = float(grip_radius_mm)
        self.objects: dict[str, WorldObject] = {}
        self.vacuum = False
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
    def pick(self, head: Sequence[float | None]) -> str | None:
        """Vacuum on: grip the object whose grip point is nearest the tip (within reach)."""
        self.vacuum = True
        tip = self.tip(head)
        best, dist = None, self.grip_radius_mm
        for o in self.objects.values():
            if o.carried:
                continue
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
                names.append(o.name)
        self._event("place", names[0] if names else None, head)
        return names

    def slip(self, name: str, dx: float, dy: float, dphi_deg: float = 0.0) -> None:
        """Fault injection: a carried object slides on the nozzle (tip frame, mm)."""
        o = self.objects[name]
        o.rel = (o.rel[0] + dx, o.rel[1] + dy, o.rel[2] + dphi_deg)

    def _event(self, what: str, name: str | None, head: Sequence[float | None]) -> None:
        pose = (float(head[0] or 0.0), float(head[1] or 0.0), float(head[2] or 0.0))
        self.events.append((what, name, pose))
        for fn in list(self.listeners):
            fn(self)

    # ------------------------------------------------------------------ controller hook
    def attach(self, controller: Any) -> None:
        """Listen to the vacuum M-codes of a :class:`~drivers.sim.SimController`."""
        controller.mcode_listeners.append(self.on_mcode)

    def on_mcode(self, code: int, head: Sequence[float | None]) -> None:
        """The controller's hook: ``M8`` picks, ``M9`` places (other codes are ignored)."""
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
        for od in d.get("objects", []):
            od = dict(od)
            od["grip"] = tuple(od.get("grip", (0.0, 0.0)))
            od["rel"] = tuple(od.get("rel", (0.0, 0.0, 0.0)))
            self.add(WorldObject(**od))
