"""The Safe Z rule, in one place for every driver (pure: no I/O).

A move is *sideways* when x or y changes. The rule:

* a sideways move is never sent while a nozzle is below ``head.safe_z``: the head first
  rises (each Z axis to the nearest height that keeps every nozzle on it at or above safe
  Z), travels, then goes to the target height;
* unless the move is declared *low*: then it goes straight, and both its ends must lie in
  one low zone (a box, so the straight line between them stays inside it); a low move with
  an end outside every zone is refused;
* a move that is not sideways (Z alone, rotation alone, or both) goes straight: that is
  how a nozzle goes down to pick, place or focus, and comes back up.

:func:`plan_move` turns one requested move into the legs a driver sends, or raises
:class:`~drivers.errors.LimitError` before anything is sent. Positions are mappings from
controller axis letter to value (``{"X": .., "Y": .., "Z": .., "A": ..}``), so nozzles
sharing an axis are all accounted for. ``calib cell --dry-run`` can check a planned
sequence with the same function without opening a port.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from drivers.errors import LimitError
from drivers.head import Head

__all__ = ["Leg", "plan_move", "check_plan_is_safe", "is_sideways", "below_safe_z",
           "SIDEWAYS_EPS_MM"]

#: A change of x or y smaller than this (mm) is no sideways motion: it is below the
#: resolution of the coordinates we send (4 decimals).
SIDEWAYS_EPS_MM = 5e-5


@dataclass(frozen=True)
class Leg:
    """One straight move of a plan.

    ``kind`` is ``"rise"`` (Z up to safe Z before going sideways), ``"travel"`` (sideways at
    a safe height), ``"lower"`` (Z to the target after travelling), ``"low"`` (a declared
    low move inside a low zone) or ``"move"`` (Z and/or rotation without sideways motion, or
    a sideways move with every nozzle at or above safe Z throughout). ``axes`` is the
    complete target of the leg (every axis letter of the start).
    """

    kind: str
    axes: dict[str, float]

    @property
    def z_only(self) -> bool:
        """True for a leg that moves only Z axes (``rise`` / ``lower``)."""
        return self.kind in ("rise", "lower")


def is_sideways(start: Mapping[str, float], target: Mapping[str, float]) -> bool:
    """True when x or y differs between ``start`` and ``target``."""
    return any(abs(target[a] - start[a]) > SIDEWAYS_EPS_MM for a in ("X", "Y"))


def below_safe_z(head: Head, axes: Mapping[str, float],
                 tolerance: float = 1e-3) -> list[tuple[str, float]]:
    """The nozzles below safe Z at ``axes``: ``[(name, z), ...]`` (empty when safe).

    ``tolerance`` (mm) absorbs the rounding of a read-back position."""
    out = []
    for n in head.nozzles:
        z = n.z_of(axes[n.z_axis])
        if z < head.safe_z - tolerance:
            out.append((n.name, z))
    return out


def _where(axes: Mapping[str, float]) -> str:
    return f"(x={axes['X']:.4f}, y={axes['Y']:.4f})"


def plan_move(head: Head, start: Mapping[str, float], target: Mapping[str, float], *,
              low: bool = False, tolerance: float = 1e-3) -> list[Leg]:
    """The legs that take the head from ``start`` to ``target`` under the Safe Z rule.

    Parameters
    ----------
    head : Head
    start, target : mapping axis letter -> float
        Controller coordinates (mm, degrees) of every axis in use: ``X``, ``Y``, each Z
        axis of the head and the rotation axes; ``target`` has the same keys.
    low : bool
        The move is declared low: it may go sideways below safe Z, straight, if both its
        ends lie in one of ``head.low_zones``.
    tolerance : float
        How far below safe Z (mm) a nozzle may read and still count as at safe Z.

    Returns
    -------
    list of Leg
        One leg when the move goes straight; up to three (rise, travel, lower) otherwise.
        Empty when the target equals the start.

    Raises
    ------
    LimitError
        A low move with an end outside every low zone (nothing may be sent).
    """
    missing = [a for a in ("X", "Y", *head.z_axes) if a not in start or a not in target]
    if missing:
        raise LimitError(f"Safe Z: no value for axis {', '.join(missing)} in the move")
    start = {k: float(v) for k, v in start.items()}
    target = {k: float(target[k]) for k in start}
    if all(abs(target[k] - start[k]) <= 0.0 for k in start):
        return []
    if low:
        z0, z1 = head.zone_of(start["X"], start["Y"]), head.zone_of(target["X"], target["Y"])
        if not head.low_zones:
            raise LimitError("a low move needs a low zone (head.low_zones is empty): nothing "
                             "was sent")
        if z0 is None or z1 is None or z0 != z1:
            zones = "; ".join(str(z) for z in head.low_zones)
            end = "start" if z0 is None else "end" if z1 is None else "ends"
            raise LimitError(
                f"low move from {_where(start)} to {_where(target)}: its {end} "
                f"{'lie in different low zones' if end == 'ends' else 'is outside every low zone'}"
                f" ({zones}); below safe Z the head moves sideways only inside one zone: "
                "nothing was sent")
        return [Leg("low", target)]
    if not is_sideways(start, target):
        return [Leg("move", target)]
    start_ok = not below_safe_z(head, start, tolerance)
    end_ok = not below_safe_z(head, target, tolerance)
    if start_ok and end_ok and all(abs(target[a] - start[a]) <= 0.0 for a in head.z_axes):
        return [Leg("travel", target)]
    legs: list[Leg] = []
    travel_z = {}
    for a in head.z_axes:
        lo, hi = head.safe_range(a)
        # the target height when it is safe, else the safe height nearest to where we are
        t = target[a]
        travel_z[a] = t if lo - tolerance <= t <= hi + tolerance else min(max(start[a], lo), hi)
    here = dict(start)
    if any(abs(travel_z[a] - start[a]) > 0.0 for a in head.z_axes):
        here = {**start, **travel_z}
        legs.append(Leg("rise", dict(here)))
    here = {**target, **travel_z}
    legs.append(Leg("travel", dict(here)))
    if any(abs(target[a] - travel_z[a]) > 0.0 for a in head.z_axes):
        legs.append(Leg("lower", dict(target)))
    return legs


def check_plan_is_safe(head: Head, start: Mapping[str, float], legs: list[Leg],
                       tolerance: float = 1e-3) -> None:
    """Raise :class:`LimitError` if any sideways leg of ``legs`` (from ``start``) starts or
    ends with a nozzle below safe Z outside a low leg (a guard for hand-made plans)."""
    here = dict(start)
    for leg in legs:
        if is_sideways(here, leg.axes) and leg.kind != "low":
            for at in (here, leg.axes):
                low = below_safe_z(head, at, tolerance)
                if low:
                    raise LimitError(
                        f"sideways move to {_where(leg.axes)} with "
                        f"{', '.join(f'{n} at z={z:.3f}' for n, z in low)} below safe_z = "
                        f"{head.safe_z:g}: nothing was sent")
        here = dict(leg.axes)
