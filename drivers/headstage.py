"""What a serial stage does with a head: nozzles, the Safe Z rule, actuators.

A mixin of :class:`drivers.base.SerialStage` (it works on the stage's protocol methods:
``_command``, ``_queue_move``, ``_wait_complete``, ``_abort``): the mapping between a
nozzle's (x, y, θ, z) and the controller's axes, the legs of :func:`drivers.safez.plan_move`
sent one after another, and the actuators of :mod:`drivers.actuators`. One place for every
driver, so GRBL, grblHAL, Marlin and Smoothieware obey the same rule.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from drivers.actuators import Actuator, Reading, actuators_from_mapping
from drivers.errors import (
    LimitError,
    ProtocolError,
    StageAlarmError,
    StageConfigError,
    StageTimeoutError,
)
from drivers.head import Head, Nozzle
from drivers.position import Limits, Position, format_coordinate
from drivers.safez import Leg, below_safe_z, check_plan_is_safe, is_sideways, plan_move
from drivers.transport import LineTransport

__all__ = ["HeadMixin"]


class HeadMixin:
    """Head, Safe Z and actuators of a :class:`~drivers.base.SerialStage`."""

    limits: Limits
    url: str
    theta_axis: str
    transport: LineTransport
    feed: float
    settle_s: float
    tolerance_mm: float
    command_timeout_s: float
    messages: Any
    head: Head | None
    _commanded: Position | None

    # ------------------------------------------------------------------ head, Safe Z
    def _setup_head(self, head: Head | Mapping[str, Any] | None,
                    actuators: Mapping[str, Any] | None) -> None:
        """Check and keep the head and actuators (subclasses call it after setting
        ``limits`` and ``theta_axis``); sets :attr:`axis_letters`."""
        self.head = None if head is None else Head.from_mapping(head)
        self.actuators: dict[str, Actuator] = actuators_from_mapping(actuators,
                                                                     where="actuators")
        #: The last state each actuator was switched to (``"on"``, ``"off"``, ...).
        self.actuator_states: dict[str, str] = {}
        lim = self.limits
        name = type(self).__name__
        rotations: list[str] = []
        if self.head is None:
            self._nozzle: str | None = None
            if lim.z is not None:
                raise StageConfigError(f"{name}: limits.z is set but there is no head: give "
                                       "head = {safe_z = ...} (the nozzle's Safe Z)")
            if lim.theta is not None:
                rotations = [self.theta_axis]
        else:
            self._nozzle = self.head.nozzles[0].name
            if lim.z is None:
                raise StageConfigError(f"{name}: a head needs limits.z (the nozzle height "
                                       "range, mm)")
            if not lim.z[0] <= self.head.safe_z <= lim.z[1]:
                raise StageConfigError(
                    f"{name}: head.safe_z = {self.head.safe_z:g} lies outside limits.z "
                    f"[{lim.z[0]:g}, {lim.z[1]:g}]")
            if self.head.z_feed is not None and self.head.z_feed > lim.max_feed:
                raise StageConfigError(
                    f"{name}: head.z_feed = {self.head.z_feed:g} mm/min is above "
                    f"limits.max_feed = {lim.max_feed:g}")
            if lim.theta is not None:
                rotations = list(dict.fromkeys(n.rotation_axis or self.theta_axis
                                               for n in self.head.nozzles))
            clash = set(rotations) & set(self.head.z_axes)
            if clash:
                raise StageConfigError(
                    f"{name}: axis {sorted(clash)} is both a nozzle's Z axis and a rotation "
                    f"axis (theta_axis = {self.theta_axis!r})")
            for letter in self.head.z_axes:
                self._axis_range(letter)  # (raises when no axis value is inside limits.z)
        self.axis_letters: tuple[str, ...] = ("X", "Y", *rotations,
                                              *(self.head.z_axes if self.head else ()))

    @property
    def nozzle(self) -> Nozzle | None:
        """The active nozzle (``None`` without a head); ``theta`` and ``z`` are its own."""
        return None if self.head is None else self.head.nozzle(self._nozzle)

    def select_nozzle(self, name: str) -> Nozzle:
        """Make nozzle ``name`` the active one (positions then report its θ and z)."""
        if self.head is None:
            raise StageConfigError(f"{self.url}: no head configured; no nozzle {name!r}")
        n = self.head.nozzle(name)
        self._nozzle = n.name
        if self._commanded is not None and self._commanded.axes:
            self._commanded = self._axes_to_position(dict(self._commanded.axes))
        return n

    def _rotation_letter(self, nozzle: Nozzle | None) -> str | None:
        if self.limits.theta is None:
            return None
        return (nozzle.rotation_axis if nozzle is not None and nozzle.rotation_axis
                else self.theta_axis)

    def _axis_range(self, letter: str) -> tuple[float, float]:
        """The allowed range of controller axis ``letter`` (a Z axis: the values that keep
        every nozzle on it inside ``limits.z``)."""
        lim = self.limits
        if letter == "X":
            return lim.x
        if letter == "Y":
            return lim.y
        if self.head is not None and letter in self.head.z_axes:
            assert lim.z is not None
            lo, hi = -math.inf, math.inf
            for n in self.head.on_axis(letter):
                a, b = sorted((n.axis_of(lim.z[0]), n.axis_of(lim.z[1])))
                lo, hi = max(lo, a), min(hi, b)
            if lo > hi:
                raise StageConfigError(
                    f"{self.url}: no position of axis {letter} keeps every nozzle on it "
                    f"inside limits.z [{lim.z[0]:g}, {lim.z[1]:g}]: check z_offset")
            return lo, hi
        assert lim.theta is not None
        return lim.theta

    def _axes_to_position(self, axes: Mapping[str, float]) -> Position:
        """The :class:`Position` of the active nozzle at controller coordinates ``axes``."""
        nz = self.nozzle
        rot = self._rotation_letter(nz)
        theta = axes.get(rot) if rot is not None else None
        z = nz.z_of(axes[nz.z_axis]) if nz is not None and nz.z_axis in axes else None
        return Position(float(axes["X"]), float(axes["Y"]),
                        None if theta is None else float(theta), z,
                        tuple((k, float(axes[k])) for k in self.axis_letters if k in axes))

    def _axes_of(self, pos: Position) -> dict[str, float]:
        """Controller coordinates of ``pos`` (read back if it carries none)."""
        if not pos.axes:
            pos = self.position()
        axes = dict(pos.axes)
        missing = [a for a in self.axis_letters if a not in axes]
        if missing:
            raise ProtocolError(f"{self.url}: the controller reported no {', '.join(missing)} "
                                "axis; cannot apply the Safe Z rule")
        return axes

    def _z_tolerance(self) -> float:
        return float(getattr(self, "arrival_tolerance_mm", 0.0) or self.tolerance_mm)

    def _check_axes(self, start: Mapping[str, float], target: Mapping[str, float]) -> None:
        """Every axis that changes stays inside its range; every nozzle inside limits.z."""
        for letter in self.axis_letters:
            if letter in ("X", "Y") or target[letter] == start[letter]:
                continue
            lo, hi = self._axis_range(letter)
            if not lo - 1e-9 <= target[letter] <= hi + 1e-9:
                who = ""
                if self.head is not None and letter in self.head.z_axes:
                    assert self.limits.z is not None
                    who = "; nozzle " + ", ".join(
                        f"{n.name} would be at z={n.z_of(target[letter]):.4f}"
                        for n in self.head.on_axis(letter)) + (
                        f", outside limits.z [{self.limits.z[0]:g}, {self.limits.z[1]:g}]")
                raise LimitError(f"{letter}={target[letter]:.4f} is outside the range "
                                 f"[{lo:g}, {hi:g}] of axis {letter}{who}: nothing was sent")

    def _start_axes(self) -> dict[str, float]:
        """Where a move starts: the last target sent, else read back (stop on failure)."""
        try:
            return self._axes_of(self._commanded or self.position())
        except BaseException as exc:
            self._abort(exc)
            raise

    def _safe_heights(self, axes: Mapping[str, float]) -> dict[str, float]:
        """``axes`` with every Z axis at its nearest value that keeps its nozzles at or
        above safe Z."""
        assert self.head is not None
        out = dict(axes)
        for a in self.head.z_axes:
            lo, hi = self.head.safe_range(a)
            out[a] = min(max(axes[a], lo), hi)
        return out

    def _head_legs(self, start: Mapping[str, float], x: float, y: float,
                   theta: float | None, z: float | None, low: bool) -> list[Leg]:
        """The legs of a move of the active nozzle from controller coordinates ``start``
        (limits and the Safe Z rule checked; nothing sent)."""
        assert self.head is not None
        nz = self.head.nozzle(self._nozzle)
        target = dict(start)
        target["X"], target["Y"] = x, y
        rot = self._rotation_letter(nz)
        if theta is not None and rot is not None:
            target[rot] = theta
        if z is not None:
            target[nz.z_axis] = nz.axis_of(z)
        if not low and not is_sideways(start, target):
            target["X"], target["Y"] = start["X"], start["Y"]  # no sideways motion at all
        elif not low and z is None:  # sideways without a height: end at the travel height
            target.update({a: v for a, v in self._safe_heights(start).items()
                           if a in self.head.z_axes})
        self._check_axes(start, target)
        tol = self._z_tolerance()
        legs = plan_move(self.head, start, target, low=low, tolerance=tol)
        check_plan_is_safe(self.head, start, legs, tol)
        return legs

    def _move_head(self, x: float, y: float, theta: float | None, z: float | None,
                   feed: float, wait: bool, low: bool) -> Position:
        if self.head is None:
            raise LimitError(f"{self.url}: a low move needs a head with low zones (no head "
                             "configured): nothing was sent")
        self._require_ready()
        start = self._start_axes()
        return self._run_legs(start, self._head_legs(start, x, y, theta, z, low), feed, wait)

    def plan_lines(self, start: Mapping[str, float], x: float, y: float,
                   theta: float | None = None, *, z: float | None = None,
                   feed: float | None = None, low: bool = False,
                   ) -> list[tuple[str, str, dict[str, float]]]:
        """The lines :meth:`move_to` would send from controller coordinates ``start``:
        ``[(leg kind, line, target axes), ...]``. Checks the limits, the durations and the
        Safe Z rule exactly as :meth:`move_to` does (raising :class:`LimitError`), sends
        nothing and needs no open port: ``calib cell --dry-run``. Chain the calls with the
        last target (see :meth:`axes_at` for a start)."""
        self.limits.check_move(x, y, theta, feed, z=z)
        f = self.feed if feed is None else float(feed)
        start = {k: float(v) for k, v in start.items()}
        missing = [a for a in self.axis_letters if a not in start]
        if missing:
            raise StageConfigError(f"plan_lines: start has no axis {', '.join(missing)} "
                                   f"(the stage uses {', '.join(self.axis_letters)})")
        if self.head is None:
            if low:
                raise LimitError(f"{self.url}: a low move needs a head with low zones")
            target = {**start, "X": float(x), "Y": float(y)}
            rot = self._rotation_letter(None)
            if theta is not None and rot is not None:
                target[rot] = float(theta)
            line = self.move_line(float(x), float(y), None if theta is None else float(theta),
                                  f)
            self._check_duration(line, self._axes_to_position(start),
                                 self._axes_to_position(target), f)
            return [("move", line, target)]
        legs = self._head_legs(start, float(x), float(y),
                               None if theta is None else float(theta),
                               None if z is None else float(z), low)
        return [(leg.kind, line, dict(leg.axes))
                for leg, (line, *_rest) in zip(legs, self._prepare_legs(start, legs, f),
                                               strict=True)]

    def axes_at(self, x: float, y: float, theta: float | None = None,
                z: float | None = None) -> dict[str, float]:
        """Controller coordinates with the active nozzle at (x, y, θ, z); another nozzle on
        its own Z axis at safe Z; θ of the other rotation axes 0 (a start for
        :meth:`plan_lines`)."""
        axes = dict.fromkeys(self.axis_letters, 0.0)
        axes["X"], axes["Y"] = float(x), float(y)
        if self.head is not None:
            axes = self._safe_heights(axes)
            nz = self.head.nozzle(self._nozzle)
            if z is not None:
                axes[nz.z_axis] = nz.axis_of(float(z))
        rot = self._rotation_letter(self.nozzle)
        if theta is not None and rot is not None:
            axes[rot] = float(theta)
        return axes

    def move_z(self, z: float, *, feed: float | None = None, wait: bool = True) -> Position:
        """Move the active nozzle to height ``z`` (mm) without moving sideways."""
        if self.head is None:
            raise LimitError(f"z={z!r} mm: this stage has no head (no Z axis configured)")
        self._require_open()
        pos = self._commanded or self.position()
        return self.move_to(pos.x, pos.y, z=z, feed=feed, wait=wait)

    def rise_to_safe_z(self, *, wait: bool = True, force: bool = False) -> Position:
        """Raise every nozzle below safe Z to safe Z, without moving sideways (nothing is
        sent when all are at or above it). The way out of any step that went down.

        ``force=True`` rises even when the stage asks to be homed first (after a stop: the
        position may be off by lost steps, but a move of Z alone, up, from where the
        controller says it is, is what an operator would jog); a controller in alarm still
        refuses it (:class:`~drivers.errors.StageAlarmError`)."""
        if self.head is None:
            raise StageConfigError(f"{self.url}: no head configured (no Safe Z)")
        if force:
            self._require_open()
            if getattr(self, "_alarm", None) is not None:
                raise StageAlarmError(f"{self.url}: the controller is in alarm; it refuses "
                                      "to move Z until homed or unlocked")
        else:
            self._require_ready()
        start = self._start_axes()
        target = self._safe_heights(start)
        tol = self._z_tolerance()
        legs = [Leg("rise", target)] if any(abs(target[a] - start[a]) > tol
                                             for a in self.head.z_axes) else []
        return self._run_legs(start, legs, self.feed, wait)

    def at_safe_z(self) -> bool:
        """True when every nozzle reads at or above safe Z (read from the controller)."""
        if self.head is None:
            raise StageConfigError(f"{self.url}: no head configured (no Safe Z)")
        return not below_safe_z(self.head, self._axes_of(self.position()), self._z_tolerance())

    def _leg_line(self, prev: Mapping[str, float], axes: Mapping[str, float],
                  feed: float) -> str:
        """The G-code line of one leg: X and Y only when it goes sideways, every other axis
        only when it changes."""
        parts = [self._move_command()]
        sideways = is_sideways(prev, axes)
        for letter in self.axis_letters:
            if (letter in ("X", "Y") and sideways) or \
                    (letter not in ("X", "Y") and axes[letter] != prev[letter]):
                parts.append(letter + format_coordinate(axes[letter], *self._axis_range(letter)))
        parts.append("F" + format_coordinate(feed, 1e-3, self.limits.max_feed, decimals=3))
        return " ".join(parts)

    def _check_duration(self, line: str, start: Position, target: Position,
                        feed: float) -> None:
        predicted = self.predict_move_s(start, target, feed) * float(
            getattr(self, "time_scale", 1.0))
        limit = float(getattr(self, "max_move_s", math.inf))
        if not predicted <= limit:  # (NaN too)
            raise LimitError(f"{self.url}: move {line!r} is predicted to take {predicted:.4g} "
                             f"s, more than max_move_s={limit:g} s; nothing was sent")

    @contextlib.contextmanager
    def _settle_for(self, seconds: float) -> Iterator[None]:
        saved = self.settle_s
        self.settle_s = seconds
        try:
            yield
        finally:
            self.settle_s = saved

    def _prepare_legs(self, start: Mapping[str, float], legs: list[Leg], feed: float,
                      ) -> list[tuple[str, Position, Position, float, float]]:
        """Each leg's line, start, target, feed and settle time, checked (limits,
        duration) before anything is sent."""
        assert self.head is not None
        z_feed = self.head.z_feed or self.feed
        plan = []
        prev = dict(start)
        for leg in legs:
            self._check_axes(prev, leg.axes)  # (a rise to safe Z too stays inside the limits)
            moves_z = any(leg.axes[a] != prev[a] for a in self.head.z_axes)
            f = z_feed if leg.z_only or (leg.kind == "move" and moves_z) else feed
            line = self._leg_line(prev, leg.axes, f)
            s_pos, t_pos = self._axes_to_position(prev), self._axes_to_position(leg.axes)
            self._check_duration(line, s_pos, t_pos, f)
            settle = (self.head.z_settle_s if leg.z_only
                      else max(self.settle_s, self.head.z_settle_s) if moves_z
                      else self.settle_s)
            plan.append((line, s_pos, t_pos, f, settle))
            prev = dict(leg.axes)
        return plan

    def _run_legs(self, start: Mapping[str, float], legs: list[Leg], feed: float,
                  wait: bool) -> Position:
        """Send the legs of a plan in order, each waited for (read back at its target) but
        the last when ``wait=False``; everything is checked before the first byte."""
        if not legs:
            return self._wait_complete(None) if wait else self._axes_to_position(start)
        plan = self._prepare_legs(start, legs, feed)
        pos = self._axes_to_position(start)
        try:
            for i, (line, s_pos, t_pos, f, settle) in enumerate(plan):
                last = i == len(plan) - 1
                self._queue_move(line, s_pos, t_pos, f)
                self._command(line)
                self._commanded = t_pos
                if last and not wait:
                    return t_pos
                with self._settle_for(settle if last else 0.0):
                    pos = self._wait_complete(None)
            return pos
        except BaseException as exc:
            self._abort(exc)
            raise

    # ------------------------------------------------------------------ actuators
    def _actuator(self, name: str) -> Actuator:
        act = self.actuators.get(name)
        if act is None:
            raise StageConfigError(f"{self.url}: no actuator {name!r}; configured: "
                                   f"{', '.join(self.actuators) or 'none'}")
        return act

    def _settle_motion(self) -> None:
        """Wait for a move sent with ``wait=False`` before switching or reading (Marlin's M42
        is not synchronised with motion); without one it reads the position once."""
        self.wait_until_complete()

    def actuate(self, name: str, state: str | bool = True) -> None:
        """Switch actuator ``name`` to ``state`` (``True``/``False``: ``"on"``/``"off"``):
        after the motion has ended, send its lines, then wait its ``dwell_s``."""
        act = self._actuator(name)
        lines = act.lines(state)
        self._require_open()
        self._settle_motion()
        for line in lines:
            self._command(line)
        self.actuator_states[name] = (("on" if state else "off") if isinstance(state, bool)
                                      else str(state))
        dwell = act.dwell_s * float(getattr(self, "time_scale", 1.0))
        if dwell > 0:
            time.sleep(dwell)

    def read_sensor(self, name: str) -> Reading:
        """Read actuator ``name``'s sensor: its value and whether it means holding.

        Raises
        ------
        StageConfigError
            The actuator has no ``sense``.
        ProtocolError, StageTimeoutError
            No value matching the pattern in the reply (the message shows the reply).
        """
        act = self._actuator(name)
        sense = act.sense
        if sense is None:
            raise StageConfigError(f"{self.url}: actuator {name!r} has no sense (set "
                                   f"actuators.{name}.sense.read and .pattern)")
        self._require_open()
        self._settle_motion()
        got: list[str] = []
        for i, line in enumerate(sense.read):
            last = i == len(sense.read) - 1
            if last and not sense.ends_with_ok:
                got += self._read_until_value(line, sense.find)
                continue
            reply = [r if isinstance(r, str) else r.line for r in self._command(line)]
            got += reply
            if last and reply and self._is_ok(reply[-1]) and sense.find(reply[-1:]) \
                    and not sense.find(reply[:-1]):
                self._await_ok(line)  # the value came on an "ok ..." line; its own ok follows
        return sense.reading(got, f"{self.url}: actuator {name!r}")

    def _is_ok(self, line: str) -> bool:
        return line == "ok" or line.startswith("ok ")

    def _await_ok(self, line: str) -> None:
        deadline = time.monotonic() + self.command_timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            text = self.transport.read_line(remaining)
            if text is None:
                break
            if self._is_ok(text):
                return
            self.messages.append(text)
        raise StageTimeoutError(f"{self.url}: no ok after the value in the reply to {line!r} "
                                f"within {self.command_timeout_s:.2f} s")

    def _read_until_value(self, line: str, find: Callable[[list[str]], Any]) -> list[str]:
        """Send ``line`` and read until a line holds the value (a reply without ``ok``)."""
        self.messages.extend(self.transport.pending_lines())
        self.transport.write_line(line)
        deadline = time.monotonic() + self.command_timeout_s
        got: list[str] = []
        while (remaining := deadline - time.monotonic()) > 0:
            text = self.transport.read_line(remaining)
            if text is None:
                break
            got.append(text)
            if find([text]):
                return got
        raise StageTimeoutError(f"{self.url}: no value in the reply to {line!r} within "
                                f"{self.command_timeout_s:.2f} s (got {got!r})")
