"""How long a GRBL controller may take to home or to complete a feed hold, from its ``$$``.

Pure functions on the controller's settings (``{number: value}`` as ``$$`` reports them),
used by :class:`drivers.grbl.GrblStage` to bound its waits: a wait that is too short cuts
a slow machine off (a soft reset mid-motion loses the position), one that is fixed is
wrong for every machine but one. Times are controller seconds (multiply by the driver's
``time_scale`` for wall seconds).

Homing (GRBL 1.1 ``limits_go_home``, grblHAL ``machine_limits.c``): per homing cycle, a
seek towards the switches at ``$25`` over at most 1.5 x the travel ``$13x`` (else
ALARM:9), a pull-off of ``$27`` at ``$25``, then ``$43`` (grblHAL; GRBL: 1) locate passes,
each an approach at ``$24`` over at most 10 x ``$27`` (grblHAL's scalar; GRBL's is 5) and a
pull-off at ``$25``; a debounce delay ``$26`` (ms) after every phase. GRBL homes Z, then X
and Y together; grblHAL's cycles are ``$44``..``$49`` (axis masks). Without those masks each
axis is counted as its own cycle, which bounds every grouping.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

__all__ = ["HomingBound", "homing_bound", "hold_bound_s"]

#: The search distance as a multiple of the travel (GRBL and grblHAL: 1.5).
SEARCH_SCALAR = 1.5
#: The locate distance as a multiple of the pull-off (GRBL 5, grblHAL 10: the larger).
LOCATE_SCALAR = 10.0
_AXES = "XYZABC"


@dataclass(frozen=True)
class HomingBound:
    """The longest a homing cycle takes on a controller that does not fail.

    Attributes
    ----------
    seconds : float
        Controller seconds.
    explanation : str
        The settings it comes from, for a message (``$25=500 mm/min seek over ...``).
    """

    seconds: float
    explanation: str


def _num(settings: Mapping[int, float], key: int) -> float | None:
    v = settings.get(key)
    return float(v) if v is not None and math.isfinite(v) else None


def homing_bound(settings: Mapping[int, float]) -> HomingBound | None:
    """Upper bound of the duration of ``$H`` from ``$24``-``$27``, ``$43``-``$49``,
    ``$11x``, ``$12x`` and ``$13x``; ``None`` when the settings needed are missing.

    Parameters
    ----------
    settings : mapping int -> float
        The controller's ``$$`` (e.g. ``{25: 500.0, 24: 25.0, 130: 200.0, ...}``).

    Returns
    -------
    HomingBound or None
    """
    seek, feed = _num(settings, 25), _num(settings, 24)
    pulloff = max(0.0, _num(settings, 27) or 0.0)
    debounce = max(0.0, _num(settings, 26) or 0.0) / 1000.0
    passes = int(_num(settings, 43) or 1)  # grblHAL's locate cycles; GRBL: 1
    travel = {i: v for i in range(len(_AXES))
              if (v := _num(settings, 130 + i)) is not None and v > 0}
    if not (seek and seek > 0 and feed and feed > 0 and travel):
        return None
    masks = [int(m) for k in range(44, 50) if (m := _num(settings, k))]
    homed = {i for m in masks for i in travel if m & (1 << i)}
    cycles = ([[i for i in travel if m & (1 << i)] for m in masks] if homed
              else [[i] for i in travel])

    def axis_time(i: int) -> float:
        rate = _num(settings, 110 + i)
        accel = _num(settings, 120 + i)
        v_seek = min(seek, rate if rate and rate > 0 else seek) / 60.0
        v_feed = min(feed, rate if rate and rate > 0 else feed) / 60.0
        ramp = 2.0 * v_seek / accel if accel and accel > 0 else 0.0  # speed up, slow down
        phases = 2 + 2 * passes
        return (SEARCH_SCALAR * travel[i] / v_seek + (1 + passes) * pulloff / v_seek
                + passes * LOCATE_SCALAR * pulloff / v_feed + phases * (debounce + ramp))

    total = sum(max(axis_time(i) for i in c) for c in cycles if c)
    axes = ", ".join(f"${130 + i}={travel[i]:g}" for c in cycles for i in c)
    how = (f"seek $25={seek:g} mm/min over {SEARCH_SCALAR:g} x travel ({axes} mm), "
           f"locate $24={feed:g} mm/min, pull-off $27={pulloff:g} mm, debounce "
           f"$26={debounce * 1000:g} ms, {len([c for c in cycles if c])} cycle(s)")
    return HomingBound(total, how)


def hold_bound_s(speed_mm_min: float, accel_mm_s2: float) -> float:
    """Longest time (controller seconds) a feed hold takes to stop from ``speed_mm_min``.

    A multi-axis move accelerates along its path at ``min_i(a_i / u_i)`` (``u`` the unit
    direction), never less than the smallest axis acceleration; so ``speed / min(a_i)``
    bounds the deceleration whatever the direction.

    Parameters
    ----------
    speed_mm_min : float
        The speed when the hold began (mm/min; the status report's ``FS`` feed).
    accel_mm_s2 : float
        The smallest acceleration of the axes (``$12x``, mm/s²).
    """
    if not (accel_mm_s2 > 0 and math.isfinite(accel_mm_s2)):
        return math.inf
    return max(0.0, speed_mm_min) / 60.0 / accel_mm_s2
