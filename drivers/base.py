"""The stage interface, its limits and positions.

Units: mm for x and y, degrees for θ (a person configures and reads them), mm/min for
feeds. Every move is checked against :class:`Limits` before a single byte is sent.
"""

from __future__ import annotations

import abc
import collections
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.errors import LimitError, StageConfigError, StageDisconnectedError, StageWarning
from drivers.transport import LineTransport

__all__ = ["Limits", "Position", "Stage", "SerialStage", "format_coordinate"]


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


class SerialStage(Stage):
    """What :class:`~drivers.grbl.GrblStage` and :class:`~drivers.gcode.GcodeStage` share.

    A stage whose controller speaks G-code lines over a :class:`LineTransport`: the default
    feed, the limit-checked move line, the per-axis move vector of the time prediction,
    and the stop-on-error wrapper of :meth:`wait_until_complete`. Subclasses set ``url``,
    ``limits``, ``theta_axis`` and ``transport`` and implement the protocol.
    """

    url: str
    theta_axis: str
    transport: LineTransport
    feed: float
    messages: collections.deque[str]
    _commanded: Position | None  # target of the last move sent (None: unknown)

    def _default_feed(self, feed: float | None) -> float:
        """``feed`` (``None``: ``limits.max_feed``), checked; a bad one is a config error."""
        value = self.limits.max_feed if feed is None else feed
        try:
            self.limits.check_move(self.limits.x[0], self.limits.y[0], feed=value)
        except LimitError as exc:
            raise StageConfigError(f"{type(self).__name__} option feed: {exc}") from None
        return float(value)

    @property
    def is_open(self) -> bool:
        """True while the port is open."""
        return self.transport.is_open

    def open(self) -> None:
        """Open the port and bring the controller to a known state (idempotent)."""
        if self.is_open:
            return
        self.transport.open()
        try:
            self._startup()
        except BaseException:
            self.transport.close()
            raise

    @abc.abstractmethod
    def _startup(self) -> None:
        """Bring the controller, just connected, to a known state."""

    def _warn_outside_limits(self, pos: Position, where: str) -> None:
        """A :class:`StageWarning` (and a message) when ``pos`` lies outside the limits."""
        lim = self.limits
        if lim.contains(pos.x, pos.y, pos.theta if lim.theta else None):
            return
        msg = (f"{self.url}: the controller reports {pos} ({where}), outside the "
               f"configured limits x [{lim.x[0]:g}, {lim.x[1]:g}], y [{lim.y[0]:g}, "
               f"{lim.y[1]:g}]" + (f", theta [{lim.theta[0]:g}, {lim.theta[1]:g}]"
                                   if lim.theta else "")
               + ": check the limits, the coordinates and the work offset before moving")
        self.messages.append(msg)
        warnings.warn(msg, StageWarning, stacklevel=4)

    def _require_open(self) -> None:
        if not self.is_open:
            raise StageDisconnectedError(f"{self.url}: stage is not open (call open())")

    @abc.abstractmethod
    def _move_command(self) -> str:
        """The words that start a move line (``G1``, ``G53 G1``)."""

    def move_line(self, x: float, y: float, theta: float | None, feed: float) -> str:
        """The G-code line of a move (after the limit check); never outside the limits."""
        parts = [self._move_command()]
        parts.append("X" + format_coordinate(x, *self.limits.x))
        parts.append("Y" + format_coordinate(y, *self.limits.y))
        if theta is not None and self.limits.theta is not None:
            parts.append(self.theta_axis + format_coordinate(theta, *self.limits.theta))
        parts.append("F" + format_coordinate(feed, 1e-3, self.limits.max_feed, decimals=3))
        return " ".join(parts)

    def _deltas(self, start: Position, target: Position) -> np.ndarray:
        """Per-axis move (x, y[, θ]) from ``start`` to ``target``; θ only with a θ axis."""
        d = [target.x - start.x, target.y - start.y]
        if self.limits.theta is not None:
            t0 = start.theta if start.theta is not None else 0.0
            d.append((target.theta if target.theta is not None else t0) - t0)
        return np.array(d)

    @abc.abstractmethod
    def _require_ready(self) -> None:
        """Raise unless a move may be sent now (port open, no alarm, homed if needed)."""

    @abc.abstractmethod
    def _command(self, line: str, timeout: float | None = None) -> list[Any]:
        """Send one line and wait for its confirmation; return the lines before it."""

    @abc.abstractmethod
    def _queue_move(self, line: str, start: Position, target: Position, feed: float) -> None:
        """Record the move about to be sent (for waiting on it and its timeout)."""

    def move_to(
        self,
        x: float,
        y: float,
        theta: float | None = None,
        *,
        feed: float | None = None,
        wait: bool = True,
    ) -> Position:
        """Move to (x, y[, θ]); see :meth:`Stage.move_to`. Refused before sending if outside."""
        self.limits.check_move(x, y, theta, feed)
        f = self.feed if feed is None else float(feed)
        self._require_ready()
        x, y = float(x), float(y)
        th = None if theta is None else float(theta)
        line = self.move_line(x, y, th, f)
        try:
            start = self._commanded or self.position()
        except BaseException as exc:
            self._abort(exc)
            raise
        target = Position(x, y, th if th is not None else start.theta)
        self._queue_move(line, start, target, f)  # (its errors come before anything is sent)
        try:
            self._command(line)
            self._commanded = target
            if not wait:
                return target
            return self._wait_complete(None)
        except BaseException as exc:
            self._abort(exc)
            raise

    @abc.abstractmethod
    def _wait_complete(self, timeout: float | None) -> Position:
        """Wait for the pending move (no stop on error)."""

    @abc.abstractmethod
    def _abort(self, exc: BaseException) -> None:
        """After an error or Ctrl-C in a move: stop the machine if the link still works."""

    def wait_until_complete(self, timeout: float | None = None) -> Position:
        """Block until the last move is complete and settled; return the read-back position."""
        self._require_open()
        try:
            return self._wait_complete(timeout)
        except BaseException as exc:
            self._abort(exc)
            raise
