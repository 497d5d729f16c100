"""Generic G-code stage driver (Marlin, Smoothieware, and whatever else a dialect describes).

The firmware is a :class:`GcodeDialect`: the commands to send and the patterns that
recognise replies. A new firmware is a new dialect (a mapping in the configuration, based
on a preset), not new code::

    GcodeStage(url, limits=..., dialect={"base": "marlin", "position_pattern": r"..."})

Motion completion: ``G1 ...`` (``ok`` = queued), then the wait command (``M400``: its
``ok`` comes when the planner is empty and motion has stopped; its timeout scales with
the predicted move time), then the position query (``M114``) whose reply must equal the
target within ``tolerance_mm`` (a controller that clamps a move to its own endstops is
caught here), then ``settle_s`` and a final read-back. There are no realtime bytes: the
stop commands (``M410`` quickstop for Marlin) lose the position, so :meth:`home` is needed
after a stop.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from drivers.base import Limits, Position, SerialStage
from drivers.errors import (
    CommandError,
    LimitError,
    ProtocolError,
    StageAlarmError,
    StageConfigError,
    StageDisconnectedError,
    StageError,
    StageResetError,
    StageTimeoutError,
)
from drivers.grbl_protocol import MAX_ABS
from drivers.head import Head
from drivers.motion import move_profile
from drivers.transport import LineTransport

__all__ = ["GcodeDialect", "DIALECTS", "GcodeStage"]

_NUM = r"[-+]?\d+(?:\.\d+)?"


@dataclass(frozen=True)
class GcodeDialect:
    """Commands and reply patterns of a G-code firmware (regular expressions, ``re.search``).

    Attributes
    ----------
    name : str
    banner_pattern : str or None
        A line the controller prints after a reset (``None``: it prints nothing we rely on).
    ok_pattern : str
        Confirms a command (may also carry data, as Smoothieware's ``ok C: X:...``).
    error_pattern : str
        A rejected command; group ``message`` if present is quoted in the error.
    ok_after_error : bool
        Whether an ``ok`` still follows an error line (Marlin: yes).
    halt_pattern : str or None
        The controller halted (kill, emergency stop): raises :class:`StageAlarmError`.
    busy_pattern : str or None
        Keep-alive lines during long commands (ignored).
    position_query, wait_command, home_command : str
        ``M114``, ``M400``, ``G28`` for Marlin.
    position_pattern : str
        Finds the position in the query's reply; named groups ``x``, ``y`` and optionally
        ``theta``. ``{theta_axis}`` is replaced by the θ axis letter. The first match wins
        (Marlin's ``Count X:...`` step counts come later on the line).
    axis_pattern : str
        Finds any other axis (Z, the rotation axes) on the position line; ``{axis}`` is
        replaced by its letter, group ``value``. Searched in the part of the line before
        ``position_end``.
    position_end : str or None
        Where the position part of the line ends (Marlin: `` Count `` step counts follow).
    move_command : str
        ``G1`` (``G0`` would ignore the feed).
    stop_commands : tuple of str
        Sent by :meth:`GcodeStage.stop`; replies are not required.
    startup_commands : tuple of str
        Sent after open and after homing.
    """

    name: str
    banner_pattern: str | None = r"^start$"
    ok_pattern: str = r"^ok\b"
    error_pattern: str = r"^(?:Error|error|!!):?\s*(?P<message>.*)$"
    ok_after_error: bool = True
    unknown_command_pattern: str | None = r'^echo:Unknown command:\s*"?(?P<message>[^"]*)"?'
    halt_pattern: str | None = r"kill\(\) called|Printer halted"
    busy_pattern: str | None = r"^echo:busy"
    position_query: str = "M114"
    position_pattern: str = (
        rf"X:\s*(?P<x>{_NUM})\s+Y:\s*(?P<y>{_NUM})"
        rf"(?:.*?\b{{theta_axis}}:\s*(?P<theta>{_NUM}))?"
    )
    axis_pattern: str = rf"(?<![A-Za-z]){{axis}}:\s*(?P<value>{_NUM})"
    position_end: str | None = r"\sCount\s"
    wait_command: str = "M400"
    home_command: str = "G28"
    move_command: str = "G1"
    stop_commands: tuple[str, ...] = ("M410",)
    startup_commands: tuple[str, ...] = ("G21", "G90")

    def compiled(self, theta_axis: str) -> dict[str, re.Pattern[str] | None]:
        """The patterns compiled; raises :class:`StageConfigError` naming a bad one."""
        out: dict[str, re.Pattern[str] | None] = {}
        for f in ("banner_pattern", "ok_pattern", "error_pattern", "unknown_command_pattern",
                  "halt_pattern", "busy_pattern", "position_pattern", "position_end"):
            text = getattr(self, f)
            if text is None:
                out[f] = None
                continue
            if f == "position_pattern":
                text = text.replace("{theta_axis}", re.escape(theta_axis))
            try:
                out[f] = re.compile(text)
            except re.error as exc:
                raise StageConfigError(
                    f"dialect {self.name!r}: {f} is not a valid regular expression: {exc}"
                ) from None
        pp = out["position_pattern"]
        assert pp is not None
        if not {"x", "y"} <= set(pp.groupindex):
            raise StageConfigError(
                f"dialect {self.name!r}: position_pattern needs named groups x and y"
            )
        try:
            ap = re.compile(self.axis_pattern.replace("{axis}", "Z"))
        except re.error as exc:
            raise StageConfigError(f"dialect {self.name!r}: axis_pattern is not a valid "
                                   f"regular expression: {exc}") from None
        if "value" not in ap.groupindex or "{axis}" not in self.axis_pattern:
            raise StageConfigError(f"dialect {self.name!r}: axis_pattern needs {{axis}} and "
                                   "a group named value")
        return out

    @classmethod
    def from_config(cls, value: str | Mapping[str, Any] | GcodeDialect) -> GcodeDialect:
        """A preset name, a dialect, or a mapping ``{"base": preset, field: value, ...}``."""
        if isinstance(value, GcodeDialect):
            return value
        if isinstance(value, str):
            if value not in DIALECTS:
                raise StageConfigError(
                    f"unknown G-code dialect {value!r}; presets: {sorted(DIALECTS)}"
                )
            return DIALECTS[value]
        m = dict(value)
        base = DIALECTS.get(m.pop("base", "marlin"))
        if base is None:
            raise StageConfigError(f"dialect base must be one of {sorted(DIALECTS)}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(m) - names
        if unknown:
            raise StageConfigError(
                f"dialect: unknown key(s) {sorted(unknown)}; known: {sorted(names)}"
            )
        for k in ("stop_commands", "startup_commands"):
            if k in m:
                m[k] = tuple(m[k])
        m.setdefault("name", f"{base.name}+custom")
        return dataclasses.replace(base, **m)


DIALECTS: dict[str, GcodeDialect] = {
    "marlin": GcodeDialect(name="marlin"),
    "smoothieware": GcodeDialect(
        name="smoothieware",
        banner_pattern=r"^Smoothie",
        error_pattern=r"^(?:error|Error):?\s*(?P<message>.*)$",
        ok_after_error=False,
        unknown_command_pattern=None,
        halt_pattern=r"^!!|^ALARM",
        busy_pattern=None,
        stop_commands=("M112", "M999"),
    ),
}


class GcodeStage(SerialStage):
    """A stage on a Marlin/Smoothieware-style controller.

    Parameters
    ----------
    url : str
        Device path or pyserial URL.
    limits : Limits or mapping
        Soft limits and max feed; ``limits.theta`` set enables θ on ``theta_axis``.
    dialect : str, GcodeDialect or mapping
        ``"marlin"`` (default), ``"smoothieware"``, or a mapping with ``base`` and overrides.
    baudrate, settle_s, feed, tolerance_mm, theta_axis :
        As for :class:`drivers.grbl.GrblStage`.
    max_rate_mm_min, accel_mm_s2 : float
        Used to predict move times for the wait timeout (the firmware's M203 / M201).
    banner_timeout_s, command_timeout_s, home_timeout_s : float
        Wall-clock limits; every timeout raises :class:`StageTimeoutError` naming the command.
    move_timeout_factor, move_timeout_margin_s : float
        The wait command times out after ``factor * predicted + margin`` seconds.
    max_move_s : float
        Longest wall time a move may take: one predicted longer is refused before sending
        (:class:`LimitError`), and no wait lasts longer.
    time_scale : float
        Multiplies predicted move times (for a simulator running faster than real time).
    head, actuators :
        As for :class:`drivers.grbl.GrblStage`: nozzles with their Z and rotation axes
        (read back from the position query), Safe Z, the low zones; valves and sensors.
    """

    def __init__(
        self,
        url: str,
        *,
        limits: Limits | Mapping[str, Any],
        dialect: str | Mapping[str, Any] | GcodeDialect = "marlin",
        baudrate: int = 115200,
        settle_s: float = 0.0,
        feed: float | None = None,
        tolerance_mm: float = 0.01,
        theta_axis: str = "A",
        max_rate_mm_min: float = 6000.0,
        accel_mm_s2: float = 1000.0,
        banner_timeout_s: float = 2.5,
        command_timeout_s: float = 2.0,
        home_timeout_s: float = 60.0,
        move_timeout_factor: float = 2.0,
        move_timeout_margin_s: float = 1.0,
        time_scale: float = 1.0,
        max_move_s: float = 120.0,
        head: Head | Mapping[str, Any] | None = None,
        actuators: Mapping[str, Any] | None = None,
    ) -> None:
        self.limits = Limits.from_mapping(limits)
        self.url = url
        self.dialect = GcodeDialect.from_config(dialect)
        if not (isinstance(theta_axis, str) and len(theta_axis) == 1 and theta_axis.isalpha()):
            raise StageConfigError(f"GcodeStage option theta_axis must be a letter, "
                                   f"got {theta_axis!r}")
        self.theta_axis = theta_axis.upper()
        self._re = self.dialect.compiled(self.theta_axis)
        self._setup_head(head, actuators)
        self._axis_re = {a: re.compile(self.dialect.axis_pattern.replace("{axis}", re.escape(a)))
                         for a in self.axis_letters[2:]}
        for name, v in (("settle_s", settle_s), ("banner_timeout_s", banner_timeout_s),
                        ("move_timeout_margin_s", move_timeout_margin_s)):
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise StageConfigError(f"GcodeStage option {name} must be >= 0, got {v!r}")
        for name, v in (("tolerance_mm", tolerance_mm), ("max_rate_mm_min", max_rate_mm_min),
                        ("accel_mm_s2", accel_mm_s2), ("command_timeout_s", command_timeout_s),
                        ("home_timeout_s", home_timeout_s),
                        ("move_timeout_factor", move_timeout_factor),
                        ("time_scale", time_scale), ("max_move_s", max_move_s)):
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise StageConfigError(f"GcodeStage option {name} must be > 0, got {v!r}")
        self.settle_s = float(settle_s)
        self.feed = self._default_feed(feed)
        self.tolerance_mm = float(tolerance_mm)
        self.max_rate_mm_min = float(max_rate_mm_min)
        self.accel_mm_s2 = float(accel_mm_s2)
        self.banner_timeout_s = float(banner_timeout_s)
        self.command_timeout_s = float(command_timeout_s)
        self.home_timeout_s = float(home_timeout_s)
        self.move_timeout_factor = float(move_timeout_factor)
        self.move_timeout_margin_s = float(move_timeout_margin_s)
        self.time_scale = float(time_scale)
        self.max_move_s = float(max_move_s)
        self.transport = LineTransport(url, baudrate=baudrate)
        self.messages: collections.deque[str] = collections.deque(maxlen=50)
        self.stats: dict[str, int] = collections.Counter()
        self._commanded: Position | None = None
        self._needs_home: str | None = None
        self._pending: tuple[str, float, Position] | None = None
        #: Sum of the predicted durations of the moves sent (wall seconds).
        self.motion_predicted_s = 0.0

    # ------------------------------------------------------------------ lifecycle
    def _startup(self) -> None:
        """Wait for the banner (if the dialect has one), send the startup commands."""
        banner = self._re["banner_pattern"]
        if banner is not None:
            deadline = time.monotonic() + self.banner_timeout_s
            while (remaining := deadline - time.monotonic()) > 0:
                line = self.transport.read_line(remaining)
                if line is not None and banner.search(line):
                    break
        self.transport.pending_lines()  # configuration echo after the banner
        for c in self.dialect.startup_commands:
            self._command(c)
        self._needs_home = None
        self._commanded = self.position()
        self._warn_outside_limits(self._commanded, f"in reply to {self.dialect.position_query}")

    def close(self) -> None:
        """Close the port."""
        self._pending = None
        self.transport.close()

    # ---------------------------------------------------------------- commands
    def _command(self, line: str, timeout: float | None = None) -> list[str]:
        """Send ``line``; return every line up to and including the confirming one."""
        for stale in self.transport.pending_lines():
            self._unsolicited(stale)
        if self.transport.partial:  # a line still arriving (a reset banner?): hear it first
            rest = self.transport.read_line(self.transport.line_time_s)
            for stale in ([rest] if rest is not None else []) + self.transport.pending_lines():
                self._unsolicited(stale)
        self.transport.discard_partial()
        limit = self.command_timeout_s if timeout is None else timeout
        self.transport.write_line(line)
        self.stats["commands"] += 1
        deadline = time.monotonic() + limit
        got: list[str] = []
        error: str | None = None
        while True:
            text = self.transport.read_line(deadline - time.monotonic())
            if text is None:
                if error is not None:
                    break
                raise StageTimeoutError(f"{self.url}: no reply to {line!r} within {limit:.2f} s")
            got.append(text)
            if self._re["halt_pattern"] is not None and self._re["halt_pattern"].search(text):
                raise StageAlarmError(f"{self.url}: controller halted on {line!r}: {text}")
            busy = self._re["busy_pattern"]
            if busy is not None and busy.search(text) and time.monotonic() <= deadline:
                continue
            uc = self._re["unknown_command_pattern"]
            m = self._re["error_pattern"].search(text) or (uc.search(text) if uc else None)
            if m is not None and error is None:
                msg = m.groupdict().get("message") or text
                error = f"{self.url}: {line!r} rejected: {msg.strip()}"
                if not self.dialect.ok_after_error:
                    break
                continue
            if self._re["ok_pattern"].search(text):
                break
            if time.monotonic() > deadline:  # lines keep coming, but not the confirmation
                if error is not None:
                    break
                raise StageTimeoutError(f"{self.url}: no reply to {line!r} within {limit:.2f} s "
                                        f"(only other output, last {text!r})")
        if error is not None:
            raise CommandError(error)
        return got

    def _unsolicited(self, line: str) -> None:
        self.messages.append(line)
        if self._re["halt_pattern"] is not None and self._re["halt_pattern"].search(line):
            raise StageAlarmError(f"{self.url}: controller halted: {line}")
        banner = self._re["banner_pattern"]
        if banner is not None and banner.search(line):
            self._needs_home = "the controller reset unexpectedly"
            self._commanded = None
            raise StageResetError(f"{self.url}: the controller reset unexpectedly ({line!r}); "
                                  "home() before moving")

    def _parse_position(self, lines: Sequence[str], query: str) -> Position:
        pat = self._re["position_pattern"]
        assert pat is not None
        end = self._re["position_end"]
        for text in lines:
            m = pat.search(text)
            if m is None:
                continue
            part = text
            if end is not None and (e := end.search(text, m.start())) is not None:
                part = text[:e.start()]
            axes = {"X": float(m.group("x")), "Y": float(m.group("y"))}
            if m.groupdict().get("theta") is not None and self.theta_axis in self._axis_re:
                axes[self.theta_axis] = float(m.group("theta"))  # (a dialect's own θ group)
            for letter, rx in self._axis_re.items():
                if letter in axes:
                    continue
                found = rx.search(part)
                if found is None:
                    why = ("the head's nozzles use it" if self.head is not None
                           and letter in self.head.z_axes else
                           f"limits.theta is set (θ on {letter})")
                    raise StageConfigError(
                        f"{self.url}: no {letter} axis in the reply to {query!r} ({text!r}) "
                        f"but {why}; check the firmware's axes or the dialect's "
                        "position_query")
                axes[letter] = float(found.group("value"))
            if not all(abs(v) < MAX_ABS for v in axes.values()):  # (inf is not < MAX_ABS)
                raise ProtocolError(f"{self.url}: implausible position in the reply to "
                                    f"{query!r}: {text!r}")
            return self._axes_to_position(axes)
        raise ProtocolError(
            f"{self.url}: no position matching the dialect's position_pattern in the reply to "
            f"{query!r}: {list(lines)!r}"
        )

    def position(self) -> Position:
        """Query the position (``M114``)."""
        self._require_open()
        q = self.dialect.position_query
        return self._parse_position(self._command(q), q)

    def home(self) -> Position:
        """Home (``G28``), send the startup commands, return the position."""
        self._require_open()
        try:
            self._command(self.dialect.home_command, timeout=self.home_timeout_s)
            for c in self.dialect.startup_commands:
                self._command(c)
            self._needs_home = None
            self._commanded = self.position()
            return self._commanded
        except BaseException as exc:
            self._abort(exc)
            raise

    def _move_command(self) -> str:
        return self.dialect.move_command

    def predict_move_s(self, start: Position, target: Position, feed: float) -> float:
        """Predicted motion time (s) with the configured rate and acceleration."""
        d = self._deltas(start, target)
        return move_profile(d, feed, [self.max_rate_mm_min] * len(d),
                            [self.accel_mm_s2] * len(d)).duration

    def _require_ready(self) -> None:
        self._require_open()
        if self._needs_home:
            raise StageResetError(f"{self.url}: {self._needs_home}; call home() first")

    def _queue_move(self, line: str, start: Position, target: Position, feed: float) -> None:
        predicted = self.predict_move_s(start, target, feed) * self.time_scale
        if not predicted <= self.max_move_s:  # (NaN too)
            raise LimitError(f"{self.url}: move {line!r} from {start} is predicted to take "
                             f"{predicted:.4g} s, more than max_move_s={self.max_move_s:g} s; "
                             "nothing was sent")
        self._pending = (line, predicted, target)
        self.motion_predicted_s += predicted

    def _wait_complete(self, timeout: float | None = None) -> Position:
        if self._pending is None:
            return self.position()
        line, predicted, target = self._pending
        limit = (timeout if timeout is not None
                 else min(predicted * self.move_timeout_factor,
                          self.max_move_s) + self.move_timeout_margin_s)
        try:
            self._command(self.dialect.wait_command, timeout=limit)
        except StageTimeoutError as exc:
            raise StageTimeoutError(f"{exc} (waiting for {line!r}, predicted "
                                    f"{predicted:.3f} s)") from None
        pos = self.position()
        if pos.distance_to(target) > self.tolerance_mm:
            raise CommandError(
                f"{self.url}: after {line!r} the controller reports {pos}, not the target "
                f"{target} (clamped by its own endstops?)"
            )
        if self.settle_s > 0:
            time.sleep(self.settle_s)
            pos = self.position()
            if pos.distance_to(target) > self.tolerance_mm:
                raise ProtocolError(f"{self.url}: after {line!r} had arrived and settled the "
                                    f"controller reports {pos}, not the target {target}")
        self._pending = None
        return pos

    def stop(self) -> None:
        """Send the dialect's stop commands (Marlin ``M410``); re-home afterwards."""
        self._require_open()
        self._pending = None
        self._commanded = None
        # first: a second Ctrl-C during the stop commands must not leave the stage usable
        self._needs_home = "the stage was stopped without deceleration (position lost)"
        for c in self.dialect.stop_commands:
            try:
                self._command(c, timeout=min(self.command_timeout_s, 1.0))
            except (StageTimeoutError, CommandError, StageAlarmError):
                pass

    def _abort(self, exc: BaseException) -> None:
        self._pending = None
        self._commanded = None
        if isinstance(exc, LimitError | StageDisconnectedError) or not self.is_open:
            return
        try:
            self.stop()
        except StageError as err:
            self.messages.append(f"stop after {type(exc).__name__} failed: {err}")
            self._needs_home = f"stopping after {type(exc).__name__} failed"
