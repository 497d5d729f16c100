"""Motion timing shared by the simulator and the drivers' timeout/poll prediction.

A move from rest to rest follows a trapezoidal speed profile (accelerate, cruise,
decelerate; a triangle when the move is too short to reach the cruise speed). GRBL
limits the speed and acceleration of a multi-axis move so that no axis exceeds its own
maximum rate (``$11x``, mm/min) and acceleration (``$12x``, mm/s²), and counts every axis
word in the move length (a rotary axis in degrees counts like millimetres).
Units: mm, mm/s, mm/s², seconds (simulated seconds for the simulator).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["Profile", "trapezoid", "axis_limited_rates", "move_profile"]


@dataclass(frozen=True)
class Profile:
    """A rest-to-rest (or ``v0``-to-rest) trapezoidal speed profile along one line.

    Attributes
    ----------
    length : float
        Path length (mm).
    v0 : float
        Speed at the start (mm/s); 0 for a move from rest, > 0 for a feed-hold ramp.
    v_peak : float
        Highest speed reached (mm/s).
    accel : float
        Acceleration and deceleration magnitude (mm/s²).
    t_acc, t_cruise, t_dec : float
        Durations of the three phases (s).
    """

    length: float
    v0: float
    v_peak: float
    accel: float
    t_acc: float
    t_cruise: float
    t_dec: float

    @property
    def duration(self) -> float:
        """Total time of the profile (s)."""
        return self.t_acc + self.t_cruise + self.t_dec

    def distance_at(self, t: float) -> float:
        """Distance travelled (mm) after ``t`` seconds, clamped to [0, length]."""
        if t <= 0.0:
            return 0.0
        a, v0, vp = self.accel, self.v0, self.v_peak
        if t < self.t_acc:
            return v0 * t + 0.5 * a * t * t
        d_acc = v0 * self.t_acc + 0.5 * a * self.t_acc**2
        t -= self.t_acc
        if t < self.t_cruise:
            return d_acc + vp * t
        d = d_acc + vp * self.t_cruise
        t -= self.t_cruise
        if t < self.t_dec:
            return min(self.length, d + vp * t - 0.5 * a * t * t)
        return self.length

    def speed_at(self, t: float) -> float:
        """Speed (mm/s) after ``t`` seconds."""
        if t < 0.0 or t >= self.duration:
            return 0.0 if t >= self.duration else self.v0
        if t < self.t_acc:
            return self.v0 + self.accel * t
        t -= self.t_acc
        if t < self.t_cruise:
            return self.v_peak
        t -= self.t_cruise
        return max(0.0, self.v_peak - self.accel * t)

    def time_at_distance(self, d: float) -> float:
        """Inverse of :meth:`distance_at`: the first time (s) the distance reaches ``d``."""
        if d <= 0.0:
            return 0.0
        if d >= self.length:
            return self.duration
        a, v0, vp = self.accel, self.v0, self.v_peak
        d_acc = v0 * self.t_acc + 0.5 * a * self.t_acc**2
        if d < d_acc:
            return (-v0 + math.sqrt(v0 * v0 + 2.0 * a * d)) / a
        d_cr = vp * self.t_cruise
        if d < d_acc + d_cr:
            return self.t_acc + (d - d_acc) / vp
        rem = d - d_acc - d_cr  # distance into the deceleration ramp
        disc = max(0.0, vp * vp - 2.0 * a * rem)
        return self.t_acc + self.t_cruise + (vp - math.sqrt(disc)) / a


def trapezoid(length: float, v_max: float, accel: float, v0: float = 0.0) -> Profile:
    """Trapezoidal profile for a straight move of ``length`` mm ending at rest.

    Parameters
    ----------
    length : float
        Path length (mm), >= 0.
    v_max : float
        Cruise speed limit (mm/s), > 0.
    accel : float
        Acceleration magnitude (mm/s²), > 0.
    v0 : float, optional
        Initial speed (mm/s); the profile then decelerates to rest within ``length``.

    Returns
    -------
    Profile
    """
    if not (length >= 0.0 and v_max > 0.0 and accel > 0.0 and v0 >= 0.0):
        raise ValueError(
            f"trapezoid needs length >= 0, v_max > 0, accel > 0, v0 >= 0; got "
            f"length={length!r}, v_max={v_max!r}, accel={accel!r}, v0={v0!r}"
        )
    if length == 0.0:
        return Profile(0.0, 0.0, 0.0, accel, 0.0, 0.0, 0.0)
    v0 = min(v0, v_max)
    d_acc = (v_max**2 - v0**2) / (2.0 * accel)
    d_dec = v_max**2 / (2.0 * accel)
    if d_acc + d_dec <= length:
        vp = v_max
        t_cruise = (length - d_acc - d_dec) / v_max
    else:
        vp = math.sqrt((2.0 * accel * length + v0 * v0) / 2.0)
        vp = max(vp, v0)
        t_cruise = 0.0
    t_acc = (vp - v0) / accel
    t_dec = vp / accel
    return Profile(float(length), float(v0), float(vp), float(accel), t_acc, t_cruise, t_dec)


def axis_limited_rates(
    delta: Sequence[float] | np.ndarray,
    feed_mm_min: float,
    max_rate_mm_min: Sequence[float] | np.ndarray,
    accel_mm_s2: Sequence[float] | np.ndarray,
) -> tuple[float, float, float]:
    """Path length, cruise speed and acceleration of a GRBL-style multi-axis move.

    Parameters
    ----------
    delta : array_like, shape (n_axes,)
        Move vector (mm; rotary axes in degrees).
    feed_mm_min : float
        Requested feed (mm/min); ``inf`` for a rapid (G0) move.
    max_rate_mm_min, accel_mm_s2 : array_like, shape (n_axes,)
        Per-axis maximum rate (mm/min) and acceleration (mm/s²).

    Returns
    -------
    length : float
        mm.
    v : float
        Cruise speed limit along the path (mm/s).
    a : float
        Acceleration along the path (mm/s²).
    """
    d = np.asarray(delta, dtype=float)
    length = float(np.linalg.norm(d))
    if length == 0.0:
        return 0.0, 1.0, 1.0
    u = np.abs(d) / length
    moving = u > 1e-12
    rate = np.asarray(max_rate_mm_min, dtype=float)[moving] / 60.0 / u[moving]
    acc = np.asarray(accel_mm_s2, dtype=float)[moving] / u[moving]
    v = min(feed_mm_min / 60.0, float(rate.min()))
    return length, v, float(acc.min())


def move_profile(
    delta: Sequence[float] | np.ndarray,
    feed_mm_min: float,
    max_rate_mm_min: Sequence[float] | np.ndarray,
    accel_mm_s2: Sequence[float] | np.ndarray,
) -> Profile:
    """Trapezoidal profile of a GRBL-style multi-axis move from rest to rest.

    See :func:`axis_limited_rates` for the parameters.
    """
    length, v, a = axis_limited_rates(delta, feed_mm_min, max_rate_mm_min, accel_mm_s2)
    return trapezoid(length, v, a)
