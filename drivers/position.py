"""Positions and soft limits of a stage (pure data, no I/O).

Units: mm for x, y and z, degrees for θ (a person configures and reads them), mm/min for
feeds. Every move is checked against :class:`Limits` before a single byte is sent.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from drivers.errors import LimitError, StageConfigError

__all__ = ["Limits", "Position", "format_coordinate"]


def _range(name: str, value: Any) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise StageConfigError(
            f"limits.{name} must be a pair (lo, hi) of numbers, got {value!r}"
        ) from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise StageConfigError(
            f"limits.{name} must be finite with lo < hi, got ({lo!r}, {hi!r})"
        )
    return lo, hi


@dataclass(frozen=True)
class Position:
    """A stage position: x, y in mm, θ in degrees, z in mm (``None`` without the axis).

    ``theta`` and ``z`` are those of the active nozzle (:attr:`SerialStage.nozzle`).
    ``axes`` holds every controller axis read back or commanded, ``(("X", ..), ("Y", ..),
    ("Z", ..), ("A", ..), ...)``: what a second nozzle on the same head is doing; it takes
    no part in equality.
    """

    x: float
    y: float
    theta: float | None = None
    z: float | None = None
    axes: tuple[tuple[str, float], ...] = field(default=(), compare=False, repr=False)

    def as_tuple(self) -> tuple[float, float, float | None]:
        """``(x, y, theta)``."""
        return (self.x, self.y, self.theta)

    def axis(self, letter: str) -> float | None:
        """The controller axis ``letter`` (``None`` when not in :attr:`axes`)."""
        return dict(self.axes).get(letter)

    def distance_to(self, other: Position) -> float:
        """Largest per-axis difference (mm or degrees) to ``other``: over the controller
        axes both carry, else over x, y and the θ and z both have."""
        if self.axes and other.axes:
            a, b = dict(self.axes), dict(other.axes)
            common = a.keys() & b.keys()
            if common:
                return max(abs(a[k] - b[k]) for k in common)
        d = max(abs(self.x - other.x), abs(self.y - other.y))
        if self.theta is not None and other.theta is not None:
            d = max(d, abs(self.theta - other.theta))
        if self.z is not None and other.z is not None:
            d = max(d, abs(self.z - other.z))
        return d

    def __str__(self) -> str:
        t = "" if self.theta is None else f", θ={self.theta:.4f}°"
        z = "" if self.z is None else f", z={self.z:.4f}"
        return f"(x={self.x:.4f}, y={self.y:.4f}{z}{t})"


@dataclass(frozen=True)
class Limits:
    """Soft limits and maximum feed of a stage, from configuration.

    Parameters
    ----------
    x, y : (float, float)
        Allowed ranges (mm), inclusive.
    theta : (float, float) or None
        Allowed θ range (degrees); ``None`` means the stage has no θ axis (or it must
        not be moved), and any move asking for θ is refused.
    z : (float, float) or None
        Allowed nozzle height range (mm, every nozzle of the head); ``None``: no Z axis,
        and any move asking for z is refused.
    max_feed : float
        Highest feed (mm/min) a move may request.
    """

    x: tuple[float, float]
    y: tuple[float, float]
    theta: tuple[float, float] | None = None
    max_feed: float = 3000.0
    z: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "x", _range("x", self.x))
        object.__setattr__(self, "y", _range("y", self.y))
        if self.theta is not None:
            object.__setattr__(self, "theta", _range("theta", self.theta))
        if self.z is not None:
            object.__setattr__(self, "z", _range("z", self.z))
        try:
            mf = float(self.max_feed)
        except (TypeError, ValueError):
            mf = math.nan
        if not (math.isfinite(mf) and mf > 0):
            raise StageConfigError(
                f"limits.max_feed must be a positive number of mm/min, got {self.max_feed!r}"
            )
        object.__setattr__(self, "max_feed", mf)

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any] | Limits) -> Limits:
        """Build from a mapping such as a TOML table ``{x = [0, 300], y = [...], ...}``."""
        if isinstance(m, Limits):
            return m
        unknown = set(m) - {"x", "y", "theta", "z", "max_feed"}
        if unknown:
            raise StageConfigError(
                f"limits: unknown key(s) {sorted(unknown)}; expected x, y, theta, z, max_feed"
            )
        for key in ("x", "y"):
            if key not in m:
                raise StageConfigError(f"limits: missing key {key!r} (a [lo, hi] range in mm)")
        return cls(**dict(m))

    def check_move(
        self, x: float, y: float, theta: float | None = None, feed: float | None = None,
        z: float | None = None,
    ) -> None:
        """Raise :class:`LimitError` naming the axis and limit if the move is not allowed.

        Non-finite values are refused too. Nothing is sent by this check.
        """
        for axis, value, rng, unit in (("x", x, self.x, "mm"), ("y", y, self.y, "mm")):
            _check_axis(axis, value, rng, unit)
        if theta is not None:
            if self.theta is None:
                raise LimitError(
                    f"theta={theta!r}°: this stage has no θ axis configured (limits.theta unset)"
                )
            _check_axis("theta", theta, self.theta, "°")
        if z is not None:
            if self.z is None:
                raise LimitError(f"z={z!r} mm: this stage has no Z axis configured "
                                 "(limits.z unset)")
            _check_axis("z", z, self.z, "mm")
        if feed is not None:
            try:
                f = float(feed)
            except (TypeError, ValueError):
                f = math.nan
            if not (math.isfinite(f) and 0.0 < f <= self.max_feed):
                raise LimitError(
                    f"feed={feed!r} mm/min is outside the limit 0 < feed <= "
                    f"max_feed={self.max_feed:g} mm/min"
                )

    def contains(self, x: float, y: float, theta: float | None = None,
                 z: float | None = None) -> bool:
        """True when the position lies inside the limits."""
        try:
            self.check_move(x, y, theta, z=z)
        except LimitError:
            return False
        return True


def _check_axis(axis: str, value: Any, rng: tuple[float, float], unit: str) -> None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise LimitError(f"{axis}={value!r} is not a number") from None
    lo, hi = rng
    if not (math.isfinite(v) and lo <= v <= hi):
        raise LimitError(
            f"{axis}={v!r} {unit} is outside the limit {axis} in [{lo:g}, {hi:g}] {unit}"
        )


def format_coordinate(value: float, lo: float, hi: float, decimals: int = 4) -> str:
    """Format ``value`` with ``decimals`` decimals without rounding it outside [lo, hi].

    A value inside the limits can round across a limit that has more decimals than we
    send (e.g. hi = 100.00005); this nudges the printed value back inside.
    """
    step = 10.0**-decimals
    q = round(value, decimals)
    if q > hi:
        q = math.floor(hi / step) * step
    if q < lo:
        q = math.ceil(lo / step) * step
    s = f"{q:.{decimals}f}"
    return "0." + "0" * decimals if s.startswith("-") and float(s) == 0.0 else s
