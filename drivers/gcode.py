"""Generic G-code stage driver (Marlin, Smoothieware, and whatever else a dialect describes).

The firmware is a :class:`GcodeDialect`: the commands to send and the patterns that
recognise replies. A new firmware is a new dialect (a mapping in the configuration, based
on a preset), not new code::

    GcodeStage(url, limits=..., dialect={"base": "marlin", "position_pattern": r"..."})

The link (:mod:`drivers.gcode_link`): every line goes out numbered and checksummed
(``N<n> ... *<cs>``, with ``line_numbers``) and every reply is given to the line it answers,
so a late or lost ``ok`` is never taken for another command's, and a line the firmware
refuses or never got is sent again. At open the driver asks the firmware what it is
(``M115``: name, axes, ``Cap:`` lines; ``M211``: soft endstops; :mod:`drivers.firmware`),
says whether a stop acts at once (Marlin's ``EMERGENCY_PARSER``) and warns when the
configured limits reach beyond the firmware's soft endstops.

Motion completion: ``G1 ...`` (``ok`` = queued), then the wait command (``M400``: its
``ok`` comes when the planner is empty and motion has stopped; its timeout scales with
the predicted move time), then the position query (``M114``) whose reply must equal the
target within ``tolerance_mm`` (a controller that clamps a move to its own endstops is
caught here), then ``settle_s`` and a final read-back. A move the firmware refuses in
words (Marlin's ``NO_MOTION_BEFORE_HOMING``: ``echo:Home XYZ First``) is a
:class:`~drivers.errors.CommandError` quoting them. There are no realtime bytes: the
stop commands (``M410`` quickstop for Marlin) go out without a line number (Marlin acts on
them when it reads them only then), the driver waits for their own reply (Marlin's
``quick_stop()`` blocks for a second before it answers) and a stop that is not confirmed
raises; the position is lost, so :meth:`home` is needed after a stop.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import re
import time
import warnings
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
    StageWarning,
)
from drivers.firmware import FirmwareInfo, parse_m115, parse_m211
from drivers.gcode_link import GcodeLink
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
    line_numbers : bool
        Send ``N<n> <command>*<checksum>`` lines (``N0 M110 N0`` first); stop commands go
        without a number.
    resend_pattern : str or None
        The firmware asks for a line again (group ``line``): Marlin ``Resend: 12``,
        Smoothieware ``rs N12``.
    line_error_pattern : str or None
        The error line that comes before a resend request (group ``line``: the last line
        taken); not a rejection of the command.
    ok_after_resend : bool
        Whether an ``ok`` follows the resend request (Marlin: yes; Smoothieware: no).
    quickstop_s : float
        How long the firmware may take to answer each stop it runs (Marlin's
        ``quick_stop()`` blocks the planner for 1 s; without the emergency parser it runs
        twice when the stop comes during a wait).
    refusal_pattern : str or None
        A command refused in words, then ``ok`` (group ``message``): Marlin's
        ``echo:Home XYZ First`` (``NO_MOTION_BEFORE_HOMING``), ``Printer stopped ...``.
    info_command, soft_endstops_query : str or None
        Asked at open: ``M115`` (firmware name and capabilities), ``M211`` (soft endstops).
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
    line_numbers: bool = True
    resend_pattern: str | None = r"^(?:Resend:|rs)\s*N?\s*(?P<line>\d+)"
    line_error_pattern: str | None = (
        r"^Error:\s*(?:checksum mismatch|Line Number is not Last Line Number\+1|"
        r"No Checksum with line number), Last Line: (?P<line>-?\d+)"
    )
    ok_after_resend: bool = True
    quickstop_s: float = 1.0
    refusal_pattern: str | None = (
        r"^(?:echo:\s*)?(?P<message>Home [A-Z]+ First|Printer stopped due to errors.*)$"
    )
    info_command: str | None = "M115"
    soft_endstops_query: str | None = "M211"

    def compiled(self, theta_axis: str) -> dict[str, re.Pattern[str] | None]:
        """The patterns compiled; raises :class:`StageConfigError` naming a bad one."""
        out: dict[str, re.Pattern[str] | None] = {}
        for f in ("banner_pattern", "ok_pattern", "error_pattern", "unknown_command_pattern",
                  "halt_pattern", "busy_pattern", "position_pattern", "position_end",
                  "resend_pattern", "line_error_pattern", "refusal_pattern"):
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
        for f in ("resend_pattern", "line_error_pattern"):
            pat = out[f]
            if pat is not None and "line" not in pat.groupindex:
                raise StageConfigError(f"dialect {self.name!r}: {f} needs a named group line")
        if not (isinstance(self.quickstop_s, int | float) and math.isfinite(self.quickstop_s)
                and self.quickstop_s >= 0):
            raise StageConfigError(
                f"dialect {self.name!r}: quickstop_s must be >= 0, got {self.quickstop_s!r}")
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
        ok_after_resend=False,  # GcodeDispatch.cpp: "rs N<n>", no ok
        line_error_pattern=None,
        quickstop_s=0.0,
        refusal_pattern=None,
        soft_endstops_query=None,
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
        Multiplies predicted move times and the firmware's own delays (``quickstop_s``),
        for a simulator running faster than real time.
    head, actuators :
        As for :class:`drivers.grbl.GrblStage`: nozzles with their Z and rotation axes
        (read back from the position query), Safe Z, the low zones; valves and sensors.

    Attributes
    ----------
    firmware : FirmwareInfo
        What the firmware said at open (``M115``, ``M211``).
    emergency_stop : str
        ``"immediate"`` (Marlin with ``EMERGENCY_PARSER``), ``"when read"`` (Marlin
        without: it acts on ``M410`` when it reads the line, which it does at once while it
        waits on a move, not while its command buffer is full) or ``"unknown"``.
    link : GcodeLink
        The line protocol (``link.stats``: lines, resends, probes, late replies, lost oks).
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
        self._move_notes: list[str] = []  # what the controller said about the pending move
        #: Sum of the predicted durations of the moves sent (wall seconds).
        self.motion_predicted_s = 0.0
        self.firmware = FirmwareInfo()
        self.emergency_stop = "unknown"
        pp = self._re["position_pattern"]
        assert pp is not None
        self.link = GcodeLink(
            self.transport, self._re, url=url, line_numbers=self.dialect.line_numbers,
            ok_after_error=self.dialect.ok_after_error,
            ok_after_resend=self.dialect.ok_after_resend,
            probe=(self.dialect.position_query, pp), probe_timeout_s=self.command_timeout_s,
            on_reset=self._on_reset, messages=self.messages,
        )

    # ------------------------------------------------------------------ lifecycle
    def _startup(self) -> None:
        """Wait for the banner (if the dialect has one), ask the firmware what it is, send
        the startup commands."""
        banner = self._re["banner_pattern"]
        if banner is not None:
            deadline = time.monotonic() + self.banner_timeout_s
            while (remaining := deadline - time.monotonic()) > 0:
                line = self.transport.read_line(remaining)
                if line is not None and banner.search(line):
                    break
        self.transport.pending_lines()  # configuration echo after the banner
        self.link.restart()
        self.firmware = self._ask_firmware()
        for c in self.dialect.startup_commands:
            self._command(c)
        self._needs_home = None
        self._commanded = self.position()
        self._warn_outside_limits(self._commanded, f"in reply to {self.dialect.position_query}")

    def _ask_firmware(self) -> FirmwareInfo:
        """``M115`` and ``M211`` (as the dialect says); what they tell, said once."""
        fields: dict[str, str] = {}
        caps: dict[str, bool] = {}
        if self.dialect.info_command:
            try:
                fields, caps = parse_m115(self._command(self.dialect.info_command))
            except CommandError as exc:
                self.messages.append(f"{exc} (the firmware does not say what it is)")
        soft = None
        query = self.dialect.soft_endstops_query
        if query and fields.get("FIRMWARE_NAME", "").startswith("Marlin"):
            try:
                soft = parse_m211(self._command(query))
            except CommandError:
                soft = None  # (a build without soft endstops)
        info = FirmwareInfo(fields, caps, soft)
        if info.capability("AUTOREPORT_POS"):
            self._command("M154 S0")  # no unsolicited position reports mistaken for M114's
        self._say_how_a_stop_acts(info)
        self._warn_beyond_soft_endstops(info)
        return info

    def _say_how_a_stop_acts(self, info: FirmwareInfo) -> None:
        stop = " / ".join(self.dialect.stop_commands)
        ep = info.capability("EMERGENCY_PARSER")
        if ep:
            self.emergency_stop = "immediate"
            self.messages.append(f"{self.url}: {info.name}: emergency parser on: {stop} acts "
                                 "the moment it arrives")
            return
        if ep is False and info.is_marlin:
            self.emergency_stop = "when read"
            self.messages.append(
                f"{self.url}: {info.name} without EMERGENCY_PARSER (M115 "
                f"Cap:EMERGENCY_PARSER:0): {stop} acts when Marlin reads the line, which it "
                "does at once while it waits on a move (the driver sends the stop without a "
                "line number, the only form Marlin's early check knows), but not while its "
                "command buffer is full; a stop is confirmed only by its own reply")
            return
        self.emergency_stop = "unknown"
        msg = (f"{self.url}: the firmware ({info.name or 'no M115 name'}) does not report an "
               f"emergency parser: {stop} may wait until the command it is executing (a wait "
               "for a move) has finished, so a stop may not stop the machine at once; the "
               "driver reports a stop only when the controller confirms it")
        self.messages.append(msg)
        warnings.warn(msg, StageWarning, stacklevel=5)

    def _warn_beyond_soft_endstops(self, info: FirmwareInfo) -> None:
        soft = info.soft_endstops
        if soft is None or not soft.enabled:
            return
        lim = self.limits
        out = [f"{a.lower()} [{lo:g}, {hi:g}] vs {a} {soft.min[a]:g}..{soft.max[a]:g}"
               for a, (lo, hi) in (("X", lim.x), ("Y", lim.y))
               if a in soft.min and a in soft.max
               and (lo < soft.min[a] - 1e-9 or hi > soft.max[a] + 1e-9)]
        if out:
            msg = (f"{self.url}: the configured limits reach beyond the firmware's soft "
                   f"endstops (M211: {'; '.join(out)}): Marlin clamps a move there silently, "
                   "and the driver then fails it; fix the limits or the firmware's")
            self.messages.append(msg)
            warnings.warn(msg, StageWarning, stacklevel=5)

    def close(self) -> None:
        """Close the port."""
        self._pending = None
        self.transport.close()

    # ---------------------------------------------------------------- commands
    def _command(self, line: str, timeout: float | None = None, *, numbered: bool = True,
                 urgent: bool = False, expects: re.Pattern[str] | None = None) -> list[str]:
        """Send ``line``; return every line of its reply, the confirming one last.

        A reply line matching the dialect's ``refusal_pattern`` (``echo:Home XYZ First``)
        makes it a :class:`CommandError` quoting the firmware's words.
        """
        limit = self.command_timeout_s if timeout is None else timeout
        self.stats["commands"] += 1
        got = self.link.command(line, limit, numbered=numbered, urgent=urgent, expects=expects)
        refusal = self._re["refusal_pattern"]
        if refusal is not None:
            for text in got:
                m = refusal.search(text)
                if m is not None:
                    words = (m.groupdict().get("message") or text).strip()
                    if "Home" in words:
                        self._needs_home = f"the controller refuses to move before homing ({words})"
                    raise _Refused(f"{self.url}: {line!r} refused by the controller: {words}"
                                   + ("; call home() first" if "Home" in words else ""))
        return got

    def _on_reset(self, line: str) -> None:
        self._needs_home = "the controller reset unexpectedly"
        self._commanded = None
        self._pending = None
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
                    n = self.firmware.axis_count
                    said = f" (M115: {n} axes)" if n is not None else ""
                    raise StageConfigError(
                        f"{self.url}: no {letter} axis in the reply to {query!r} ({text!r}) "
                        f"but {why}; check the firmware's axes{said} or the dialect's "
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
        return self._parse_position(self._command(q, expects=self._re["position_pattern"]), q)

    def home(self) -> Position:
        """Home (``G28``), send the startup commands, return the position.

        Replies still due to earlier commands (a stop cut short) are waited for first, so
        ``stop()`` then ``home()`` never takes a stale ``ok`` for the end of homing."""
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
        self._move_notes = []
        self.motion_predicted_s += predicted

    def _noted(self, lines: Sequence[str]) -> None:
        """Keep what the controller said besides ``ok`` about the pending move."""
        ok = self._re["ok_pattern"]
        self._move_notes += [t for t in lines if ok is None or not ok.search(t)]

    def _wait_complete(self, timeout: float | None = None) -> Position:
        if self._pending is None:
            return self.position()
        line, predicted, target = self._pending
        limit = (timeout if timeout is not None
                 else min(predicted * self.move_timeout_factor,
                          self.max_move_s) + self.move_timeout_margin_s)
        try:
            self._noted(self._command(self.dialect.wait_command, timeout=limit))
        except StageTimeoutError as exc:
            raise StageTimeoutError(f"{exc} (waiting for {line!r}, predicted "
                                    f"{predicted:.3f} s)") from None
        pos = self.position()
        if pos.distance_to(target) > self.tolerance_mm:
            raise CommandError(
                f"{self.url}: after {line!r} the controller reports {pos}, not the target "
                f"{target} ({self._why_not_there(target)})"
            )
        if self.settle_s > 0:
            time.sleep(self.settle_s)
            pos = self.position()
            if pos.distance_to(target) > self.tolerance_mm:
                raise ProtocolError(f"{self.url}: after {line!r} had arrived and settled the "
                                    f"controller reports {pos}, not the target {target}")
        self._pending = None
        return pos

    def _why_not_there(self, target: Position) -> str:
        said = "; ".join(repr(t) for t in self._move_notes)
        soft = self.firmware.soft_endstops
        if soft is not None and soft.enabled and any(
            a in soft.min and a in soft.max and not soft.min[a] <= v <= soft.max[a]
            for a, v in (("X", target.x), ("Y", target.y))
        ):
            why = f"clamped by the firmware's soft endstops, M211: {soft.describe()}"
        else:
            why = "clamped by its own endstops?"
        return f"{why}; the controller said: {said}" if said else why

    def stop(self) -> None:
        """Stop: the dialect's stop commands (Marlin ``M410``), each confirmed by its reply.

        Nothing else is sent until the controller confirms the stop. Marlin answers
        ``M410`` only after ``quick_stop()`` has blocked for a second (twice that when it
        comes during a wait, without the emergency parser); if the firmware acts on it only
        after the command it is executing, the confirmation waits for the end of the move.
        A stop not confirmed in that time raises :class:`StageTimeoutError`: the machine
        may still be moving. The position is lost either way: :meth:`home` afterwards.
        """
        self._require_open()
        self._pending = None
        self._commanded = None
        # first: a second Ctrl-C during the stop commands must not leave the stage usable
        self._needs_home = "the stage was stopped without deceleration (position lost)"
        bound = (self.command_timeout_s + 2 * self.dialect.quickstop_s * self.time_scale
                 + self.link.outstanding_s())
        for c in self.dialect.stop_commands:
            t0 = time.monotonic()
            for attempt in range(1, 4):
                try:
                    self._command(c, timeout=bound, numbered=False, urgent=True)
                except CommandError as exc:  # (a stop garbled on the way, unchecked)
                    if attempt < 3:
                        continue
                    raise CommandError(f"{exc}: refused {attempt} times, the machine was not "
                                       "stopped") from None
                except StageAlarmError:
                    break  # (M112 halts the controller: stopped)
                except StageTimeoutError:
                    self._needs_home = ("the stage was stopped without deceleration, but the "
                                        "controller has not confirmed the stop (position lost; "
                                        "it may still be moving)")
                    raise StageTimeoutError(
                        f"{self.url}: the controller has not confirmed {c!r} within "
                        f"{bound:.2f} s: the machine may still be moving, and where it stops "
                        "is not known") from None
                self.messages.append(f"{self.url}: {c!r} confirmed after "
                                     f"{time.monotonic() - t0:.2f} s")
                break

    def _abort(self, exc: BaseException) -> None:
        self._pending = None
        self._commanded = None
        if isinstance(exc, LimitError | StageDisconnectedError | _Refused) or not self.is_open:
            return
        try:
            self.stop()
        except StageError as err:
            self.messages.append(f"stop after {type(exc).__name__} failed: {err}")
            if not self._needs_home:
                self._needs_home = f"stopping after {type(exc).__name__} failed"


class _Refused(CommandError):
    """The controller refused a command in words (nothing moved: no stop needed)."""
