"""The stage interface, and what the serial stages share.

Units: mm for x, y and z, degrees for θ (a person configures and reads them), mm/min for
feeds. Every move is checked against :class:`Limits` (:mod:`drivers.position`) before a
single byte is sent; with a head, against the Safe Z rule too (:mod:`drivers.headstage`).
"""

from __future__ import annotations

import abc
import collections
import warnings
from typing import Any

import numpy as np

from drivers.errors import LimitError, StageConfigError, StageDisconnectedError, StageWarning
from drivers.head import Head
from drivers.headstage import HeadMixin
from drivers.position import Limits, Position, format_coordinate
from drivers.transport import LineTransport

__all__ = ["Limits", "Position", "Stage", "SerialStage", "format_coordinate"]


class Stage(abc.ABC):
    """A motion stage: x, y (mm), an optional θ axis (degrees) and an optional head with
    nozzle Z axes (mm, :class:`drivers.head.Head`).

    Use as a context manager (``with open_stage(...) as stage:``). ``move_to`` refuses a
    move outside :attr:`limits` with :class:`~drivers.errors.LimitError` before anything
    is sent; on Ctrl-C or an error during a move the stage is stopped (feed hold, then
    reset) and the exception propagates; re-home if the controller asks for it. With a
    head, every move obeys the Safe Z rule (:mod:`drivers.safez`).
    """

    limits: Limits
    head: Head | None = None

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
        z: float | None = None,
        feed: float | None = None,
        wait: bool = True,
        low: bool = False,
    ) -> Position:
        """Move to (x, y[, θ][, z]) at ``feed`` mm/min.

        With ``wait=True`` (default) return the position read back after the motion is
        complete and the settle time has passed; with ``wait=False`` return the commanded
        target at once (call :meth:`wait_until_complete` later). ``z`` is the active
        nozzle's height: ``None`` keeps it for a move that does not go sideways, and ends a
        sideways move at the travel height (at or above safe Z), never lower: the head goes
        down only where a caller asks. ``low=True`` declares a move that may go sideways
        below safe Z inside a low zone (see :mod:`drivers.safez`).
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


class SerialStage(HeadMixin, Stage):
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
        if lim.contains(pos.x, pos.y, pos.theta if lim.theta else None,
                        pos.z if lim.z else None):
            return
        msg = (f"{self.url}: the controller reports {pos} ({where}), outside the "
               f"configured limits x [{lim.x[0]:g}, {lim.x[1]:g}], y [{lim.y[0]:g}, "
               f"{lim.y[1]:g}]" + (f", theta [{lim.theta[0]:g}, {lim.theta[1]:g}]"
                                   if lim.theta else "")
               + (f", z [{lim.z[0]:g}, {lim.z[1]:g}]" if lim.z else "")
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
        """Per-axis move from ``start`` to ``target`` over :attr:`axis_letters` (x, y, then
        the rotation and Z axes in use); without controller axes: x, y[, θ]."""
        if start.axes and target.axes:
            a, b = dict(start.axes), dict(target.axes)
            return np.array([b.get(k, a.get(k, 0.0)) - a.get(k, 0.0)
                             for k in self.axis_letters])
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
        z: float | None = None,
        feed: float | None = None,
        wait: bool = True,
        low: bool = False,
    ) -> Position:
        """Move to (x, y[, θ][, z]); see :meth:`Stage.move_to`. Refused before sending if
        outside the limits or against the Safe Z rule."""
        self.limits.check_move(x, y, theta, feed, z=z)
        f = self.feed if feed is None else float(feed)
        x, y = float(x), float(y)
        th = None if theta is None else float(theta)
        if self.head is not None or low:
            return self._move_head(x, y, th, None if z is None else float(z), f, wait, low)
        self._require_ready()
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
