"""The stage interface, its limits and positions.

Units: mm for x and y, degrees for θ (a person configures and reads them), mm/min for
feeds. Every move is checked against :class:`Limits` before a single byte is sent.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from drivers.errors import LimitError, StageConfigError

__all__ = ["Limits", "Position", "Stage", "format_coordinate"]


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
    """A stage position: x, y in mm, θ in degrees (``None`` without a θ axis)."""

    x: float
    y: float
    theta: float | None = None

    def as_tuple(self) -> tuple[float, float, float | None]:
        """``(x, y, theta)``."""
        return (self.x, self.y, self.theta)

    def distance_to(self, other: Position) -> float:
        """Largest per-axis difference (mm or degrees) to ``other``; θ counts when both have it."""
        d = max(abs(self.x - other.x), abs(self.y - other.y))
        if self.theta is not None and other.theta is not None:
            d = max(d, abs(self.theta - other.theta))
        return d

    def __str__(self) -> str:
        t = "" if self.theta is None else f", θ={self.theta:.4f}°"
        return f"(x={self.x:.4f}, y={self.y:.4f}{t})"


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
    max_feed : float
        Highest feed (mm/min) a move may request.
    """

    x: tuple[float, float]
    y: tuple[float, float]
    theta: tuple[float, float] | None = None
    max_feed: float = 3000.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "x", _range("x", self.x))
        object.__setattr__(self, "y", _range("y", self.y))
        if self.theta is not None:
            object.__setattr__(self, "theta", _range("theta", self.theta))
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
        unknown = set(m) - {"x", "y", "theta", "max_feed"}
        if unknown:
            raise StageConfigError(
                f"limits: unknown key(s) {sorted(unknown)}; expected x, y, theta, max_feed"
            )
        for key in ("x", "y"):
            if key not in m:
                raise StageConfigError(f"limits: missing key {key!r} (a [lo, hi] range in mm)")
        return cls(**dict(m))

    def check_move(
        self, x: float, y: float, theta: float | None = None, feed: float | None = None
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

    def contains(self, x: float, y: float, theta: float | None = None) -> bool:
        """True when the position lies inside the limits."""
        try:
            self.check_move(x, y, theta)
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


class Stage(abc.ABC):
    """A motion stage: x, y (mm) and an optional θ axis (degrees).

    Use as a context manager (``with open_stage(...) as stage:``). ``move_to`` refuses a
    move outside :attr:`limits` with :class:`~drivers.errors.LimitError` before anything
    is sent; on Ctrl-C or an error during a move the stage is stopped (feed hold, then
    reset) and the exception propagates; re-home if the controller asks for it.
    """

    limits: Limits

    @abc.abstractmethod
    def open(self) -> None:
        """Open the port and bring the controller to a known state."""

    @abc.abstractmethod
    def close(self) -> None:
        """Close the port (idempotent)."""

    @abc.abstractmethod
    def home(self) -> Position:
        """Run the homing cycle; return the position afterwards."""

    @abc.abstractmethod
    def move_to(
        self,
        x: float,
        y: float,
        theta: float | None = None,
        *,
        feed: float | None = None,
        wait: bool = True,
    ) -> Position:
        """Move to (x, y[, θ]) at ``feed`` mm/min.

        With ``wait=True`` (default) return the position read back after the motion is
        complete and the settle time has passed; with ``wait=False`` return the commanded
        target at once (call :meth:`wait_until_complete` later).
        """

    @abc.abstractmethod
    def wait_until_complete(self, timeout: float | None = None) -> Position:
        """Block until the last move is complete and settled; return the read-back position."""

    @abc.abstractmethod
    def position(self) -> Position:
        """Read the current position from the controller."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Feed hold, then reset the controller (motion stops; re-home if it alarms)."""

    def __enter__(self) -> Stage:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
