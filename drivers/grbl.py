"""GRBL 1.1 stage driver (also grblHAL with a 4th axis for θ).

The protocol (what the replies look like, error and alarm texts) is data in
:mod:`drivers.grbl_protocol`; the line transport is :class:`drivers.transport.LineTransport`.
This module holds the little logic in between:

* startup: wait for the banner (or, if the port did not reset the board, check that it
  answers ``?``; else soft-reset it), read ``$$``, clear the alarm lock (``$X``) or home
  (``$H``) when configured to, send ``G21 G90``;
* one command at a time, each answered by ``ok`` or ``error:N`` (a :class:`CommandError`
  with GRBL's message); ``ALARM:N`` and a new banner are recognised whenever a line is
  read and raise :class:`StageAlarmError` / :class:`StageResetError`;
* ``ok`` only means queued. To wait for a move the driver sends ``G4 P0``
  (``sync_command``): GRBL parses it only when the motion before it is complete, so its
  ``ok`` says so, without a poll. Then a status report must say ``Idle`` at the commanded
  position within ``tolerance_mm``; ``settle_s`` passes and the position is read back.
  Until the predicted end of the move the driver only listens; past it, watchdog status
  queries come at most ``poll_rate_hz`` a second: GRBL's interface documentation asks for
  about 5 Hz, 10 Hz at most. Without a sync command status polls detect the arrival
  (with a heartbeat on long moves);
* any error or Ctrl-C during a move: feed hold (``!``), wait for the hold to complete
  (``Hold:0``; bounded by the deceleration from the reported speed at the slowest
  ``$12x``), soft reset (0x18). A hold completed before the reset keeps the position;
  otherwise GRBL alarms (ALARM:3) and :meth:`GrblStage.home` makes the stage usable again;
* homing waits as long as the controller's ``$24``/``$25``/``$27``/``$13x`` say the cycle
  can take (:func:`drivers.grbl_timing.homing_bound`).
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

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
from drivers.grbl_protocol import (
    AXIS_ORDER,
    REALTIME_HOLD,
    REALTIME_RESET,
    REALTIME_RESUME,
    REALTIME_STATUS,
    Reply,
    StatusReport,
    alarm_text,
    classify,
)
from drivers.grbl_timing import homing_bound
from drivers.grbl_wait import GrblWaits
from drivers.head import Head
from drivers.motion import move_profile
from drivers.transport import LineTransport, _bad_character

__all__ = ["GrblStage"]


def _override(name: str, value: Any) -> float | dict[str, float] | None:
    """A ``max_rate_mm_min`` / ``accel_mm_s2`` option: None, a number or axis -> number."""
    if value is None:
        return None
    if isinstance(value, Mapping):
        return {str(k).upper(): _positive(f"{name}[{k!r}]", v) for k, v in value.items()}
    return _positive(name, value)


#: Controller settings the driver relies on: base number, what, unit.
_AXIS_SETTINGS = ((100, "steps per unit", "steps/mm"), (110, "max rate", "mm/min"),
                  (120, "acceleration", "mm/s²"))


#: The homing timeout: this many times the longest the cycle can take, or this (s) when
#: the controller reports no homing settings.
_HOME_FACTOR, _HOME_FALLBACK_S = 1.5, 60.0


def _positive(name: str, value: Any, *, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if not (math.isfinite(v) and (v >= 0 if allow_zero else v > 0)):
        rel = ">= 0" if allow_zero else "> 0"
        raise StageConfigError(f"GrblStage option {name} must be a number {rel}, got {value!r}")
    return v


class GrblStage(GrblWaits, SerialStage):
    """A stage driven by a GRBL 1.1 controller over a serial port (or any pyserial URL).

    Parameters
    ----------
    url : str
        Device path or pyserial URL (``/dev/ttyUSB0``, ``socket://host:23``, ``spy://...``,
        ``sim://NAME`` for the in-process simulator).
    limits : Limits or mapping
        Soft limits and max feed (mm, degrees, mm/min); ``limits.theta`` set means the
        stage has a θ axis on ``theta_axis``.
    baudrate : int
        Serial baud rate.
    settle_s : float
        Wall seconds to wait after the motion is complete, before reading the position.
    feed : float, optional
        Default feed (mm/min) of :meth:`move_to`; defaults to ``limits.max_feed``.
    tolerance_mm : float
        Largest difference (mm or degrees) between the reported and commanded position for
        a move to count as arrived. GRBL reports 3 decimals and moves in whole steps, so
        the tolerance used (:attr:`arrival_tolerance_mm`) is at least half a step of the
        coarsest axis (``$100``..) plus the report's rounding: with ``$100=80`` a target of
        1.006 mm ends at 1.000 mm (80 steps) and still counts as arrived.
    theta_axis : str
        Axis letter of θ (default ``"A"``, grblHAL's 4th axis); used when ``limits.theta``.
    coordinates : {"work", "machine"}
        Coordinates of moves, limits and reported positions: work (G54, ``WPos``) or
        machine (moves sent with ``G53``, ``MPos``). Converted with the controller's WCO.
    home_on_open, unlock_on_open : bool
        At :meth:`open`, run ``$H``, or clear an alarm lock with ``$X`` (home wins).
    banner_timeout_s : float
        How long :meth:`open` waits for the startup banner (an Arduino resets on open and
        needs about 2 s); without one it sends ``?`` and, if unanswered, a soft reset.
    command_timeout_s, status_timeout_s, reset_timeout_s : float
        Wall-clock limits for an ``ok``, a status report and the banner after a soft reset.
        Every timeout raises :class:`StageTimeoutError` naming the command.
    home_timeout_s : float, optional
        Wall-clock limit of the homing cycle. By default (``None``) it is derived from the
        controller's ``$$`` (:meth:`home_timeout`): 1.5 x the longest the cycle can take
        at ``$25``/``$24`` over ``$13x`` with the pull-off ``$27`` (x ``time_scale``), plus
        ``command_timeout_s``; 60 s when the controller does not report them.
    move_timeout_factor, move_timeout_margin_s : float
        A move times out after ``factor * predicted + margin`` seconds.
    sync_command : str or None
        Sent after a move to learn when it is complete: GRBL and grblHAL answer ``G4 P0``
        only when the motion before it has finished (the arrival costs no status poll).
        ``None``: status polls past the predicted end detect the arrival instead.
    poll_rate_hz : float
        Most status queries (``?``) a second while waiting for a move or a feed hold.
        GRBL's interface documentation recommends about 5 Hz, 10 Hz at most (an 8-bit
        controller spends its CPU on every report). On a serial line the pause after a
        report is also at least the report's own time on the wire at ``baudrate`` (status
        traffic fills at most half the line).
    max_move_s : float
        Longest wall time a single move may take. A move whose predicted duration (from the
        controller's ``$11x``/``$12x``) exceeds it is refused before anything is sent
        (:class:`LimitError`), and no wait for a move lasts longer, whatever the controller
        reports.
    stable_polls : int
        Consecutive ``Idle``-at-target reports needed for a move to count as complete
        (1 for steppers; 2 or more for servo controllers whose reported position rings).
    heartbeat_s : float
        Without a sync command: during long moves, poll the status this often before the
        predicted end (at most ``poll_rate_hz``).
    adapt_prediction : bool
        Learn how the real move times compare with the prediction: a move found complete
        at the first poll shortens the next sleep by 3 %; a move that needed polling sets
        the ratio to just below what was measured. Keeps the host overhead at a few ms when
        ``$12x`` or the motion model is off.
    max_rate_mm_min, accel_mm_s2 : float or mapping axis letter -> float, optional
        Override the ``$11x`` / ``$12x`` values used to predict move durations (read from
        ``$$`` by default; 1000 mm/s² and no rate limit if unavailable).
    read_settings : bool
        Read ``$$`` at open.
    time_scale : float
        For a simulator running faster than real time (its ``time_scale``): predicted
        durations are multiplied by it. 1.0 for real machines.
    startup_commands : sequence of str
        The modal state moves rely on (``G21 G90``: mm, absolute). Sent after open, after
        homing or unlocking and after every reset, then checked with ``$G``: a controller's
        own ``$N0``/``$N1`` startup blocks run after each reset and could leave ``G91`` or
        ``G20`` active. The position is read again afterwards.
    head : Head or mapping, optional
        The nozzles and their Z (and rotation) axes, Safe Z and the low zones
        (:class:`drivers.head.Head`); needs ``limits.z``. Every move then obeys the Safe Z
        rule (:mod:`drivers.safez`) and positions carry z.
    actuators : mapping name -> Actuator or table, optional
        Valves, pumps, blow-off, sensors (:mod:`drivers.actuators`), for
        :meth:`~drivers.headstage.HeadMixin.actuate` and ``read_sensor``.
    """

    def __init__(
        self,
        url: str,
        *,
        limits: Limits | Mapping[str, Any],
        baudrate: int = 115200,
        settle_s: float = 0.0,
        feed: float | None = None,
        tolerance_mm: float = 0.005,
        theta_axis: str = "A",
        coordinates: str = "work",
        home_on_open: bool = False,
        unlock_on_open: bool = False,
        banner_timeout_s: float = 2.5,
        command_timeout_s: float = 2.0,
        status_timeout_s: float = 0.5,
        home_timeout_s: float | None = None,
        reset_timeout_s: float = 2.0,
        move_timeout_factor: float = 2.0,
        move_timeout_margin_s: float = 1.0,
        sync_command: str | None = "G4 P0",
        poll_rate_hz: float = 5.0,
        max_move_s: float = 120.0,
        stable_polls: int = 1,
        heartbeat_s: float = 0.25,
        adapt_prediction: bool = True,
        max_rate_mm_min: float | Mapping[str, float] | None = None,
        accel_mm_s2: float | Mapping[str, float] | None = None,
        read_settings: bool = True,
        time_scale: float = 1.0,
        startup_commands: Sequence[str] = ("G21", "G90"),
        head: Head | Mapping[str, Any] | None = None,
        actuators: Mapping[str, Any] | None = None,
    ) -> None:
        self.limits = Limits.from_mapping(limits)
        self.url = url
        self.settle_s = _positive("settle_s", settle_s, allow_zero=True)
        self.feed = self._default_feed(feed)
        self.tolerance_mm = _positive("tolerance_mm", tolerance_mm)
        if not (isinstance(theta_axis, str) and len(theta_axis) == 1
                and theta_axis.upper() in AXIS_ORDER[2:]):
            raise StageConfigError(
                f"GrblStage option theta_axis must be one of Z, A, B, C, got {theta_axis!r}"
            )
        self.theta_axis = theta_axis.upper()
        self._setup_head(head, actuators)
        bad = [a for a in self.axis_letters if a not in AXIS_ORDER]
        if bad:
            raise StageConfigError(f"GrblStage: axis {', '.join(bad)} is not a GRBL axis "
                                   f"(GRBL and grblHAL report {', '.join(AXIS_ORDER)})")
        if coordinates not in ("work", "machine"):
            raise StageConfigError(
                f"GrblStage option coordinates must be 'work' or 'machine', got {coordinates!r}"
            )
        self.coordinates = coordinates
        self.home_on_open = bool(home_on_open)
        self.unlock_on_open = bool(unlock_on_open)
        self.banner_timeout_s = _positive("banner_timeout_s", banner_timeout_s, allow_zero=True)
        self.command_timeout_s = _positive("command_timeout_s", command_timeout_s)
        self.status_timeout_s = _positive("status_timeout_s", status_timeout_s)
        self.home_timeout_s = (None if home_timeout_s is None
                               else _positive("home_timeout_s", home_timeout_s))
        self.reset_timeout_s = _positive("reset_timeout_s", reset_timeout_s)
        self.move_timeout_factor = _positive("move_timeout_factor", move_timeout_factor)
        self.move_timeout_margin_s = _positive("move_timeout_margin_s", move_timeout_margin_s,
                                               allow_zero=True)
        if sync_command is not None and (not isinstance(sync_command, str)
                                         or not sync_command.strip()
                                         or _bad_character(sync_command)):
            why = _bad_character(sync_command) if isinstance(sync_command, str) else None
            raise StageConfigError(
                f"GrblStage option sync_command must be a G-code line or None, got "
                f"{sync_command!r}" + (f": {why}" if why else "")
            )
        self.sync_command = sync_command
        self.poll_rate_hz = _positive("poll_rate_hz", poll_rate_hz)
        self.max_move_s = _positive("max_move_s", max_move_s)
        self.heartbeat_s = _positive("heartbeat_s", heartbeat_s)
        if not (isinstance(stable_polls, int) and stable_polls >= 1):
            raise StageConfigError(
                f"GrblStage option stable_polls must be an integer >= 1, got {stable_polls!r}"
            )
        self.stable_polls = stable_polls
        self.adapt_prediction = bool(adapt_prediction)
        self._ratio = 1.0  # learned (actual / predicted) motion time
        self.time_scale = _positive("time_scale", time_scale)
        self.read_settings = bool(read_settings)
        self.startup_commands = tuple(startup_commands)
        self._rate_override = _override("max_rate_mm_min", max_rate_mm_min)
        self._accel_override = _override("accel_mm_s2", accel_mm_s2)
        self.transport = LineTransport(url, baudrate=baudrate)

        self._axes = list(self.axis_letters)  # X, Y, rotation and Z axes in use
        self._idx = [AXIS_ORDER.index(a) for a in self._axes]
        self.settings: dict[int, float] = {}
        self.messages: collections.deque[str] = collections.deque(maxlen=50)
        self.stats: dict[str, int] = collections.Counter()
        self.last_status: StatusReport | None = None
        self._last_status_line = ""
        self.version: str | None = None
        self._wco: tuple[float, ...] | None = None
        self._alarm: int | None = None  # active alarm (0 = alarm state, code unknown)
        self._last_alarm_code: int | None = None
        self._needs_home: str | bool = False  # the reason, when set
        self._commanded: Position | None = None
        self._motion: tuple[str, float, float, Position] | None = None
        self._unanswered: str | None = None  # a line sent whose ok/error has not come yet
        self._sync_pending = False  # the sync command's ok/error has not come yet
        self._last_poll_t = -math.inf  # when the last status query was sent
        self._sync_reply: Reply | None = None
        #: Sum of the predicted durations of the moves sent (wall seconds).
        self.motion_predicted_s = 0.0
        self.arrival_tolerance_mm = self.tolerance_mm

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Close the port (motion already queued in the controller continues)."""
        self._motion = None
        self._sync_pending = False
        self.transport.close()

    def _startup(self) -> None:
        """Wait for the controller, read settings, unlock or home (see :meth:`open`)."""
        self._wco = None
        self._alarm = None
        self._commanded = None
        self._sync_pending = False  # (a reply that the port's closing lost)
        if not self._await_banner(self.banner_timeout_s):
            try:
                self._status()
            except StageTimeoutError:
                self.transport.write_realtime(REALTIME_RESET)
                if not self._await_banner(self.reset_timeout_s):
                    raise StageTimeoutError(
                        f"{self.url}: no GRBL banner, status report or reply to a soft reset "
                        f"within {self.banner_timeout_s + self.reset_timeout_s:.1f} s; is it a "
                        "GRBL controller at the configured baud rate?"
                    ) from None
        if self.read_settings:
            for r in self._command("$$"):
                if r.kind == "setting" and r.code is not None and r.value is not None:
                    self.settings[r.code] = r.value
            self._check_settings()
        self._read_offsets()
        st = self._status()
        pos = st.mpos or st.wpos or ()
        if max(self._idx) >= len(pos):
            raise StageConfigError(
                f"{self.url}: the controller reports {len(pos)} axes but the stage needs "
                f"{', '.join(self._axes)} (theta_axis={self.theta_axis!r}"
                + (f", head axes {', '.join(self.head.z_axes)}" if self.head else "")
                + "); check limits.theta and the head's axes"
            )
        self._warn_outside_limits(self._to_position(st), f"{self.coordinates} coordinates")
        if self.home_on_open:
            self.home()
            return
        if self._alarm is not None and self.unlock_on_open:
            self.unlock()
            return
        if self._alarm is None:
            self._establish_modal_state()
            self._commanded = self.position()

    def _check_settings(self) -> None:
        """The ``$100``/``$110``/``$120`` of the axes in use must be finite and > 0 (unless
        overridden), and give the arrival tolerance; else a :class:`ProtocolError`."""
        half_step = 0.0
        for base, what, unit in _AXIS_SETTINGS:
            override = {110: self._rate_override, 120: self._accel_override}.get(base)
            for a, i in zip(self._axes, self._idx, strict=True):
                if override is not None and (not isinstance(override, Mapping) or a in override):
                    continue
                v = self.settings.get(base + i)
                if v is None:
                    continue
                if not (math.isfinite(v) and v > 0):
                    raise ProtocolError(
                        f"{self.url}: the controller's ${base + i}={v:g} ({a} {what}, {unit}) "
                        f"must be > 0: correct it on the controller (${base + i}=...)"
                        + ("" if base == 100 else
                           f" or pass {'max_rate_mm_min' if base == 110 else 'accel_mm_s2'}=")
                    )
                if base == 100:
                    half_step = max(half_step, 0.5 / v)
        # reports have 3 decimals in mm, 4 in inches ($13=1)
        rounding = 0.5e-4 * 25.4 if self.settings.get(13) == 1 else 0.5e-3
        self.arrival_tolerance_mm = max(self.tolerance_mm,
                                        half_step + rounding + 1e-9 if half_step else 0.0)

    def _establish_modal_state(self) -> None:
        """Send the startup commands (``G21 G90``) and check with ``$G`` that they hold."""
        for c in self.startup_commands:
            self._command(c)
        want = {"G21", "G90"}  # (every move line is absolute mm)
        state = next((r.text for r in self._command("$G")
                      if r.kind == "feedback" and r.text.startswith("GC:")), None)
        if state is None:
            raise ProtocolError(f"{self.url}: no [GC:...] parser state in the reply to '$G'")
        missing = want - set(state[3:].split())
        if missing:
            raise ProtocolError(
                f"{self.url}: after {' '.join(self.startup_commands)!r} the controller's "
                f"parser state is [{state}], without {' '.join(sorted(missing))}: moves "
                "would be scaled or relative; refusing to move"
            )

    # -------------------------------------------------------------- line handling
    def _handle(self, line: str, expect: Iterable[str] = ()) -> Reply:
        r = classify(line)
        if r.kind in ("ok", "error") and self._sync_pending:
            # the reply to the sync command (``G4 P0``): its own kind, so that no other
            # wait takes it for its reply
            self._sync_pending = False
            self._sync_reply = r
            return Reply("sync", r.line, code=r.code, text=r.text)
        if r.kind == "status" and r.status is not None:
            st = r.status
            self.last_status = st
            self._last_status_line = line
            if st.wco is not None:
                self._wco = st.wco
            if st.state == "Alarm":
                if self._alarm is None:
                    self._alarm = self._last_alarm_code or 0
            else:
                self._alarm = None
                self._last_alarm_code = None
        elif r.kind == "alarm":
            self._alarm = self._last_alarm_code = r.code
            self.messages.append(line)
            if "alarm" not in expect:
                raise StageAlarmError(f"{self.url}: {line}: {r.text}{self._during()}")
        elif r.kind == "banner":
            self.version = r.text
            self._wco = None
            self.messages.append(line)
            if "banner" not in expect:
                self._needs_home = "the controller reset unexpectedly since it was homed"
                self._commanded = None
                raise StageResetError(
                    f"{self.url}: the controller reset unexpectedly{self._during()} "
                    f"({line!r}); position is lost: home() before moving"
                )
        elif r.kind == "msg":
            self.messages.append(line)
        elif r.kind == "startup":  # a $N0/$N1 block ran (after a reset or homing)
            self.messages.append(line)
            self.stats["startup_blocks"] += 1
        elif r.kind == "unknown":
            self.stats["unrecognised_lines"] += 1
        return r

    def _during(self) -> str:
        return f" during {self._motion[0]!r}" if self._motion else ""

    def _read(self, timeout: float, expect: Iterable[str] = ()) -> Reply | None:
        line = self.transport.read_line(max(0.0, timeout))
        return None if line is None else self._handle(line, expect)

    def _drain(self) -> None:
        for line in self.transport.pending_lines():
            self._handle(line)

    def _await_banner(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while (remaining := deadline - time.monotonic()) > 0:
            r = self._read(remaining, expect=("banner", "alarm"))
            if r is not None and r.kind == "banner":
                self._alarm = None  # the status report tells whether it is still in alarm
                return True
        return False

    def _send(self, line: str) -> None:
        """Send one line after hearing what came before it (its reply is what follows)."""
        self._drain()
        if self.transport.partial:  # a line still arriving (a reset banner?): hear it first
            if self._read(self.transport.line_time_s) is not None:
                self._drain()
        self.transport.discard_partial()  # junk (a line without its end) is not our reply
        self.transport.write_line(line)
        self.stats["commands"] += 1

    def _command(self, line: str, timeout: float | None = None) -> list[Reply]:
        """Send one line and wait for its ``ok``; return the lines that came before it."""
        limit = self.command_timeout_s if timeout is None else timeout
        self._send(line)
        self._unanswered = line
        deadline = time.monotonic() + limit
        got: list[Reply] = []
        while True:
            r = self._read(deadline - time.monotonic())
            if r is None:
                self._unanswered = None  # (we waited for it long enough)
                raise StageTimeoutError(f"{self.url}: no reply to {line!r} within {limit:.2f} s")
            if r.kind == "ok":
                self._unanswered = None
                return got
            if r.kind == "error":
                self._unanswered = None
                self._clear_error()
                raise CommandError(f"{self.url}: {line!r} rejected: error:{r.code}: {r.text}")
            if r.kind == "unknown":
                if any(c in r.line for c in "<>|"):
                    continue  # a garbled status report, not our reply
                raise ProtocolError(
                    f"{self.url}: unrecognised reply {r.line!r} to {line!r}; the command may "
                    "or may not have been executed"
                )
            if r.kind != "status":
                got.append(r)
            if time.monotonic() > deadline:  # lines keep coming, but not our reply
                raise StageTimeoutError(
                    f"{self.url}: no reply to {line!r} within {limit:.2f} s "
                    f"(only other output, last {r.line!r})"
                )

    def _clear_error(self) -> None:
        """After an ``error:N``: send an empty line and take its ``ok``. grblHAL (at its
        default compatibility level) answers every G-code line after an error with the same
        error until an empty line, a successful ``$`` command or a reset; GRBL just answers
        ``ok``. The original error is reported once, by the caller."""
        self.transport.write_line("")
        self.stats["error_clears"] += 1
        deadline = time.monotonic() + self.command_timeout_s
        while (r := self._read(deadline - time.monotonic())) is not None:
            if r.kind in ("ok", "error"):
                return
        self.messages.append("no reply to the empty line sent to clear an error")

    def _await_reply(self) -> None:
        """Wait briefly for the ok/error of a line sent whose reply has not come: until the
        controller has parsed it, a feed hold does not hold it (the hold acts at once, the
        line is still in the receive buffer and starts moving afterwards). The wait is the
        time a line takes to arrive and be parsed (``line_time_s``, at least 0.1 s, at most
        ``command_timeout_s``): a stop is never held up longer. A line whose ok is late
        because the planner is full has been parsed already, and the hold holds it."""
        line, self._unanswered = self._unanswered, None
        if line is None or not self.is_open:
            return
        wait = min(self.command_timeout_s, max(0.1, self.transport.line_time_s))
        deadline = time.monotonic() + wait
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                r = self._read(remaining, expect=("alarm",))
            except StageResetError:
                continue  # (marked for homing; a line that came after it is still answered)
            if r is None:
                break
            if r.kind in ("ok", "error"):
                return
        self.messages.append(f"no reply to {line!r} before stopping")

    def _status(self, expect: Iterable[str] = ()) -> StatusReport:
        """Ask ``?`` and return the next well-formed status report.

        A garbled report is answered by asking again at once; a lost one after
        ``status_timeout_s``. Gives up after three times ``status_timeout_s`` in all.
        """
        give_up = time.monotonic() + 3 * self.status_timeout_s
        while time.monotonic() < give_up:
            self.transport.write_realtime(REALTIME_STATUS)
            self._last_poll_t = time.monotonic()
            self.stats["status_polls"] += 1
            deadline = min(give_up, time.monotonic() + self.status_timeout_s)
            while (remaining := deadline - time.monotonic()) > 0:
                r = self._read(remaining, expect)
                if r is None:
                    break
                if r.kind == "status" and r.status is not None:
                    return r.status
                if r.kind == "unknown":
                    break  # garbled report: ask again
                if r.kind == "ok":
                    self.stats["stray_oks"] += 1
        raise StageTimeoutError(
            f"{self.url}: no valid status report in reply to '?' within "
            f"{3 * self.status_timeout_s:.2f} s{self._during()}"
        )

    def _read_offsets(self) -> None:
        """Work offset from ``$#`` (G54 + G92), until a status report brings a WCO."""
        try:
            replies = self._command("$#")
        except CommandError:
            return  # not idle: the status reports' WCO will do
        found: dict[str, tuple[float, ...]] = {}
        for r in replies:
            name, sep, values = r.text.partition(":")
            if r.kind == "feedback" and sep and name in ("G54", "G92"):
                try:
                    found[name] = tuple(float(v) for v in values.split(","))
                except ValueError:
                    continue
        if "G54" in found:
            g92 = found.get("G92", (0.0,) * len(found["G54"]))
            self._wco = tuple(a + b for a, b in zip(found["G54"], g92, strict=False))

    def status(self) -> StatusReport:
        """The current status report (state, positions, feed)."""
        self._require_open()
        return self._status()

    def _coords(self, st: StatusReport) -> tuple[float, ...]:
        for _ in range(31):  # GRBL sends WCO at least every 30 reports
            c = st.work(self._wco) if self.coordinates == "work" else st.machine(self._wco)
            if c is not None:
                return c
            st = self._status()
        raise ProtocolError(f"{self.url}: no WCO in 31 status reports; cannot convert positions")

    def _to_position(self, st: StatusReport) -> Position:
        c = self._coords(st)
        if self.settings.get(13) == 1:  # $13=1: the controller reports inches
            c = tuple(v * 25.4 for v in c)
        return self._axes_to_position({a: c[i] for a, i in zip(self._axes, self._idx,
                                                               strict=True)})

    def position(self) -> Position:
        """Read the position (in ``coordinates``) from a status report."""
        self._require_open()
        return self._to_position(self._status())

    # ------------------------------------------------------------------ commands
    def _require_ready(self) -> None:
        self._require_open()
        self._drain()
        if self._alarm is not None:
            what = f"ALARM:{self._alarm}: {alarm_text(self._alarm)}" if self._alarm else "alarm"
            raise StageAlarmError(
                f"{self.url}: controller is in {what}; call home() (or unlock()) first"
            )
        if self._needs_home:
            raise StageResetError(f"{self.url}: {self._needs_home}; call home() first")

    def home(self) -> Position:
        """Run the homing cycle (``$H``), send the startup commands, return the position."""
        self._require_open()
        held = ("Run", "Hold", "Jog", "Door")
        if self._needs_home and self._status(expect=("alarm", "banner")).state in held:
            self.stop()  # a stop was cut short: clear the held motion first ($H needs Idle)
        self._motion = ("$H", time.monotonic(), 0.0, Position(0.0, 0.0))
        timeout, why = self._home_timeout()
        try:
            self._drain()
            try:
                self._command("$H", timeout=timeout)
            except StageTimeoutError as exc:
                raise StageTimeoutError(
                    f"{exc} ({why}): the homing cycle hangs or the settings are wrong; the "
                    "controller is reset"
                ) from None
            self._motion = None
            return self._ready_after_unlock()
        except CommandError:
            raise  # $H refused (error:5 homing disabled, error:8 not idle): nothing moved
        except BaseException as exc:
            self._abort(exc)
            raise
        finally:
            self._motion = None

    def home_timeout(self) -> float:
        """Wall seconds :meth:`home` waits for ``$H`` (see ``home_timeout_s``)."""
        return self._home_timeout()[0]

    def _home_timeout(self) -> tuple[float, str]:
        """The homing timeout and where it comes from (for the timeout's message)."""
        if self.home_timeout_s is not None:
            return self.home_timeout_s, "home_timeout_s"
        bound = homing_bound(self.settings)
        if bound is None:
            return _HOME_FALLBACK_S, (f"{_HOME_FALLBACK_S:g} s: the controller reported no "
                                      "$24, $25 and $13x to derive it from")
        t = _HOME_FACTOR * bound.seconds * self.time_scale + self.command_timeout_s
        scale = f" x time_scale {self.time_scale:g}" if self.time_scale != 1 else ""
        return t, (f"{_HOME_FACTOR:g} x the {bound.seconds:.1f} s the cycle can take{scale}"
                   f" + {self.command_timeout_s:g} s; {bound.explanation}")

    def unlock(self) -> Position:
        """Clear the alarm lock (``$X``) without homing; the position may be wrong."""
        self._require_open()
        self._drain()
        self._command("$X")
        return self._ready_after_unlock()

    def _ready_after_unlock(self) -> Position:
        """After ``$H`` or ``$X``: no alarm, startup commands, offsets, position."""
        self._alarm = None
        self._needs_home = False
        self._establish_modal_state()
        self._read_offsets()
        self._commanded = self.position()
        return self._commanded

    def _move_command(self) -> str:
        return "G53 G1" if self.coordinates == "machine" else "G1"

    def _rates(self) -> tuple[np.ndarray, np.ndarray]:
        def pick(override: Any, base: int, default: float) -> np.ndarray:
            out = []
            for a, i in zip(self._axes, self._idx, strict=True):
                if isinstance(override, Mapping) and a in override:
                    out.append(float(override[a]))
                elif override is not None and not isinstance(override, Mapping):
                    out.append(float(override))
                else:
                    out.append(float(self.settings.get(base + i, default)))
            return np.array(out)

        return pick(self._rate_override, 110, math.inf), pick(self._accel_override, 120, 1000.0)

    def predict_move_s(self, start: Position, target: Position, feed: float) -> float:
        """Predicted pure motion time (controller seconds) from ``start`` to ``target``.

        Raises
        ------
        ProtocolError
            The controller's numbers (settings, the start position it reported) give no
            finite prediction.
        """
        rate, acc = self._rates()
        try:
            t = move_profile(self._deltas(start, target), feed, rate, acc).duration
        except (ValueError, ZeroDivisionError, OverflowError, FloatingPointError) as exc:
            t, why = math.nan, f" ({exc})"
        else:
            why = ""
        if not math.isfinite(t):
            raise ProtocolError(
                f"{self.url}: no finite duration for the move from {start} to {target} at "
                f"F{feed:g} with the controller's max rates {rate.tolist()} mm/min and "
                f"accelerations {acc.tolist()} mm/s²{why}"
            )
        return t

    def _queue_move(self, line: str, start: Position, target: Position, feed: float) -> None:
        predicted = self.predict_move_s(start, target, feed)
        if predicted * self.time_scale > self.max_move_s:
            rate, acc = self._rates()
            raise LimitError(
                f"{self.url}: move {line!r} is predicted to take {predicted:.4g} s (the "
                f"controller's max rates {rate.tolist()} mm/min, accelerations "
                f"{acc.tolist()} mm/s²: check $110.. and $120..), more than max_move_s="
                f"{self.max_move_s:g} s; nothing was sent"
            )
        t_start = time.monotonic()
        if self._motion is not None:  # queued behind a move not waited for
            _, t_prev, p_prev, _ = self._motion
            t_start = max(t_start, t_prev + p_prev * self.time_scale)
        self._motion = (line, t_start, predicted, target)
        self.motion_predicted_s += predicted * self.time_scale

    def feed_hold(self) -> None:
        """Pause motion (realtime ``!``): the stage decelerates and holds; see :meth:`resume`."""
        self._require_open()
        self.transport.write_realtime(REALTIME_HOLD)

    def resume(self) -> None:
        """Resume after :meth:`feed_hold` (realtime ``~``)."""
        self._require_open()
        self.transport.write_realtime(REALTIME_RESUME)
        if self._motion is not None:  # the remaining motion starts now
            line, _, predicted, target = self._motion
            self._motion = (line, time.monotonic(), predicted, target)

    def stop(self) -> None:
        """Feed hold, wait for the hold to complete, then soft reset.

        The wait ends when a status report says the machine stands (``Hold:0``, ``Idle``,
        ``Alarm``, ``Door:0``/``Door:1``); however slow the machine, it lasts as long as
        the deceleration takes: at most 1.5 x the reported speed over the slowest ``$12x``
        (x ``time_scale``) + 0.5 s. A hold that completed before the reset keeps the
        machine position; a reset in motion makes GRBL alarm (ALARM:3), and :meth:`home`
        is needed before moving again.
        """
        self._require_open()
        self._motion = None
        self._commanded = None
        try:  # a move line still unparsed would start after the hold: let it be parsed
            self._await_reply()
        except (StageTimeoutError, ProtocolError, StageResetError, StageAlarmError):
            pass
        self.transport.write_realtime(REALTIME_HOLD)
        try:  # (a banner before our own reset is a real one: it marks the stage for homing)
            self._await_hold(time.monotonic())
        except (StageTimeoutError, ProtocolError, StageResetError):
            pass  # reset anyway
        self.transport.write_realtime(REALTIME_RESET)
        self._sync_pending = False  # (the reset ends a pending sync command: no reply)
        if not self._await_banner(self.reset_timeout_s):
            raise StageTimeoutError(
                f"{self.url}: no banner within {self.reset_timeout_s:.2f} s after soft reset"
            )
        st = self._status(expect=("alarm",))  # (work offsets survive a soft reset)
        if st.state != "Alarm":
            self._alarm = None
            # the reset restored the controller's defaults and ran its startup blocks
            self._establish_modal_state()
            self._commanded = self.position()

    def _abort(self, exc: BaseException) -> None:
        """After an error or Ctrl-C in a move: stop the machine if the link still works."""
        self._motion = None
        self._commanded = None
        self.stats["aborts"] += 1
        if isinstance(exc, LimitError | StageDisconnectedError) or not self.is_open:
            return
        # until the stop has completed (a second Ctrl-C may cut it short), refuse moves:
        # the controller may still hold queued motion
        marker = f"the stop after {type(exc).__name__} was interrupted (motion may be queued)"
        if not self._needs_home:
            self._needs_home = marker
        try:
            self.stop()
        except StageError as err:
            self.messages.append(f"stop after {type(exc).__name__} failed: {err}")
            self._needs_home = f"stopping after {type(exc).__name__} failed ({err})"
        else:
            if self._needs_home == marker:
                self._needs_home = False
