"""A Marlin-flavoured variant of the simulated controller, for the generic G-code driver.

Same motion model and faults as :class:`~drivers.sim.controller.SimController`; the dialect
and the command queue are Marlin 2.1's, written from its source (``gcode/queue.cpp``,
``module/planner.cpp``, ``feature/e_parser.h``, ``gcode/host/M115.cpp``):

* ``start`` banner; one ``ok`` per processed line; ``ok`` on queueing a move; ``M400``
  holds every later line until motion has ended; ``M114`` reports the planned position
  (2 decimals, then ``Count`` step counts); soft endstops clamp silently (``M211`` reports
  them); ``echo:Unknown command`` + ``ok`` for unsupported commands; an empty line gets no
  reply; no realtime bytes.
* **The command queue**: lines wait in the serial buffer until Marlin *reads* them into its
  ``bufsize``-line queue (4), which it does between commands and, from ``idle()``, while a
  command such as ``M400`` or ``G28`` waits (``reads_while_busy``); the queue runs in order.
* **Line numbers and checksums**: a line ``N<n> ... *<cs>`` must carry ``n = last + 1``
  (``M110`` sets it) and the XOR checksum of the bytes before ``*``; otherwise Marlin
  answers ``Error:<why>, Last Line: <last>``, ``Resend: <last + 1>``, ``ok`` and drops what
  else is in its serial buffer. Lines without ``N`` are not checked.
* **Stops**: ``M410`` runs ``quickstop_stepper()``: the steppers stop dead, the planner is
  flushed and, for ``quickstop_s`` (1 s: ``cleaning_buffer_counter``), nothing runs, so the
  reply comes that late. Without the emergency parser (``emergency_parser=False``, Marlin's
  default) a line that *starts* with ``M410`` / ``M112`` / ``M108`` acts when it is read
  (then runs again from the queue); a line-numbered one waits its turn. With it, the bytes
  act as they arrive, numbered or not. ``M112`` kills (a reset is needed).
* ``echo:busy: processing`` every ``busy_interval_s`` (2 s) while a command blocks;
  ``home_first`` (``NO_MOTION_BEFORE_HOMING``): a move before ``G28`` gets
  ``echo:Home XYZ First`` and ``ok`` and is skipped; ``M115`` prints ``FIRMWARE_NAME`` and
  the ``Cap:`` lines (``capabilities`` overrides them; ``EMERGENCY_PARSER`` follows
  ``emergency_parser``).
* The I/O commands of a LumenPnP-style machine (``M42`` pins, ``M106``/``M107`` fans,
  ``M3426`` ADC reads, :mod:`drivers.sim.io`); extra axes (``axes="XYZAB"``) in ``M114``
  as Marlin names them with ``AXIS4_NAME`` ...
"""

from __future__ import annotations

import math
import re
from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

from drivers.errors import StageConfigError
from drivers.sim.controller import SimController
from drivers.sim.io import marlin_io

__all__ = ["MarlinSim", "MARLIN_CAPABILITIES"]

#: ``Cap:`` lines of a default Marlin 2.1.2 build (``EXTENDED_CAPABILITIES_REPORT`` is on).
MARLIN_CAPABILITIES: dict[str, bool] = {
    "SERIAL_XON_XOFF": False, "BINARY_FILE_TRANSFER": False, "EEPROM": False,
    "VOLUMETRIC": True, "AUTOREPORT_POS": False, "AUTOREPORT_TEMP": True, "PROGRESS": False,
    "PRINT_JOB": True, "AUTOLEVEL": False, "RUNOUT": False, "Z_PROBE": False,
    "LEVELING_DATA": False, "BUILD_PERCENT": False, "SOFTWARE_POWER": False,
    "TOGGLE_LIGHTS": False, "CASE_LIGHT_BRIGHTNESS": False, "EMERGENCY_PARSER": False,
    "HOST_ACTION_COMMANDS": False, "PROMPT_SUPPORT": False, "SDCARD": False, "REPEAT": False,
    "SD_WRITE": False, "AUTOREPORT_SD_STATUS": False, "LONG_FILENAME": False,
    "LFN_WRITE": False, "CUSTOM_FIRMWARE_UPLOAD": False, "EXTENDED_M20": False,
    "THERMAL_PROTECTION": True, "MOTION_MODES": False, "ARCS": True, "BABYSTEPPING": False,
    "CHAMBER_TEMPERATURE": False, "COOLER_TEMPERATURE": False, "MEATPACK": False,
    "CONFIG_EXPORT": False,
}

# the emergency parser's view of a line: N[-0-9 ]* then M, spaces, 108 / 112 / 410
_EMERGENCY = re.compile(r"^ *(?:N[-0-9 ]*)?M *(108|112|410)")
_LEADING_INT = re.compile(r"^\s*[-+]?\d+")


def _strtol(text: str) -> int:
    """C's ``strtol(text, nullptr, 10)``: the leading integer, 0 if there is none."""
    m = _LEADING_INT.match(text)
    return int(m.group(0)) if m else 0


def _command_of(line: str) -> str:
    """What Marlin's parser executes of a received line: without ``N<n>`` and ``*<cs>``."""
    line = line.strip()
    if line[:1] == "N" and len(line) > 1 and (line[1].isdigit() or line[1] == "-"):
        line = re.sub(r"^N-?\d*\s*", "", line)
    star = line.find("*")
    return (line[:star] if star >= 0 else line).rstrip()


class MarlinSim(SimController):
    """Marlin 2.1 style controller emulation (see the module docstring).

    Parameters
    ----------
    emergency_parser : bool
        ``EMERGENCY_PARSER`` (off in Marlin's default configuration).
    quickstop_s : float
        How long ``quick_stop()`` blocks the planner (simulated s; Marlin: 1 s).
    busy_interval_s : float or None
        ``echo:busy: processing`` interval while a command blocks (``None``/0: off).
    home_first : bool
        ``NO_MOTION_BEFORE_HOMING``: moves are refused until ``G28``.
    bufsize : int
        ``BUFSIZE``: lines Marlin reads ahead into its queue (the running one included).
    reads_while_busy : bool
        Marlin ≥ 1.1 reads serial input while a command waits; ``False`` models firmware
        that reads only between commands (a stop then waits for the command running).
    capabilities : mapping, optional
        ``Cap:`` values to change from :data:`MARLIN_CAPABILITIES`.
    extended_capabilities : bool
        Print the ``Cap:`` lines at all (``EXTENDED_CAPABILITIES_REPORT``).
    marlin_version : str
        Version in the banner and ``FIRMWARE_NAME``.
    **kw
        :class:`SimController` options; ``startup_blocks`` play Marlin's
        ``STARTUP_COMMANDS`` (run silently after each reset).
    """

    _startup_after_homing = False
    _reset_clears = None  # a reset is a reboot: every output (fans, pins) off

    def __init__(
        self,
        *,
        emergency_parser: bool = False,
        quickstop_s: float = 1.0,
        busy_interval_s: float | None = 2.0,
        home_first: bool = False,
        bufsize: int = 4,
        reads_while_busy: bool = True,
        capabilities: Mapping[str, bool] | None = None,
        extended_capabilities: bool = True,
        marlin_version: str = "2.1.2.1",
        **kw: Any,
    ) -> None:
        kw.setdefault("homing", True)
        super().__init__(**kw)
        if not (isinstance(quickstop_s, int | float) and math.isfinite(quickstop_s)
                and quickstop_s >= 0):
            raise StageConfigError(f"MarlinSim quickstop_s must be >= 0, got {quickstop_s!r}")
        if busy_interval_s is not None and not (
            isinstance(busy_interval_s, int | float) and math.isfinite(busy_interval_s)
            and busy_interval_s >= 0
        ):
            raise StageConfigError(
                f"MarlinSim busy_interval_s must be None or >= 0, got {busy_interval_s!r}")
        if not (isinstance(bufsize, int) and bufsize >= 2):
            raise StageConfigError(f"MarlinSim bufsize must be an integer >= 2, got {bufsize!r}")
        caps = dict(MARLIN_CAPABILITIES)
        for k, v in dict(capabilities or {}).items():
            if not (isinstance(k, str) and re.fullmatch(r"[A-Z0-9_]+", k)):
                raise StageConfigError(f"MarlinSim capabilities: bad name {k!r}")
            caps[k] = bool(v)
        caps["EMERGENCY_PARSER"] = bool(emergency_parser)
        self.emergency_parser = bool(emergency_parser)
        self.quickstop_s = float(quickstop_s)
        self.busy_interval_s = float(busy_interval_s or 0.0)
        self.home_first = bool(home_first)
        self.bufsize = bufsize
        self.reads_while_busy = bool(reads_while_busy)
        self.capabilities = caps
        self.extended_capabilities = bool(extended_capabilities)
        self.marlin_version = str(marlin_version)
        #: Every line as it arrived (after the input faults), checked or not.
        self.wire_lines: list[str] = []
        self._state = "Idle"  # Marlin does not lock up unhomed
        self._line = ""
        self._ring: deque[str] = deque()  # read and queued, not started
        self._running: str | None = None  # the command in its handler (M400, G28, M410)
        self._last_n = 0
        self._cleaning_until = -math.inf
        self._hold_until = -math.inf  # a late ok (faults.ok_delay_s) holds the queue
        self._busy_gen = 0
        self._homed = False

    # ------------------------------------------------------------------ public API
    @property
    def homed(self) -> bool:
        """True once ``G28`` has completed since the last reset."""
        with self._cond:
            self._advance()
            return self._homed

    @property
    def last_line_number(self) -> int:
        """Marlin's ``last_N``: the line number it expects next, minus one."""
        with self._cond:
            self._advance()
            return self._last_n

    # ------------------------------------------------------------------ output
    def _realtime(self, b: int, now: float) -> bool:
        return False

    def _emit_banner(self) -> None:
        self._emit("start")
        self._emit(f"echo:Marlin {self.marlin_version} (simulated)")
        self._emit("echo: Last Updated: 2023-07-22 | Author: (sim)")

    def _error(self, code: int) -> None:
        if self._capture is not None:
            self._capture.append(code)
            return
        if code == 20:
            self._emit(f'echo:Unknown command: "{self._line}"')
        else:
            from drivers.grbl_protocol import error_text

            self._emit(f"Error:{error_text(code)}", "reply")
        self._emit("ok", "reply")

    def _ok(self, t: float) -> None:
        """``ok``; under ``faults.ok_delay_s`` the command takes that much longer: the ok
        and everything after it come later (a serial stream is never reordered)."""
        f = self._faults
        if f.ok_delay_s > 0 and self._capture is None:
            self._last_ok = True
            if f.missing_ok_rate and self._rng.random() < f.missing_ok_rate:
                return
            self._hold_until = max(self._hold_until, t) + f.ok_delay_s
            due = self._hold_until
            self._at(due, lambda _t: self._emit("ok", "reply"))
            self._at(due, self._process_pending)
            return
        super()._ok(t)

    # ------------------------------------------------------------------ resets
    def _marlin_reset(self) -> None:
        self._ring.clear()
        self._running = None
        self._last_n = 0
        self._cleaning_until = -math.inf
        self._hold_until = -math.inf
        self._busy_gen += 1
        self._homed = False

    def _alarm(self, t: float, code: int) -> None:
        self._freeze(t)
        self._ring.clear()
        self._running = None
        self._busy_gen += 1
        self._state = "Alarm"
        self._alarm_code = code
        self._need_reset = True
        self._emit("Error:Printer halted. kill() called!")

    def _reset_motion(self, t: float) -> None:
        """A reboot (the host opening the port resets the board): no alarm, unhomed."""
        self._freeze(t)
        self._marlin_reset()
        self._state = "Idle"
        self._alarm_code = None

    def _power_glitch(self, t: float) -> None:
        self._marlin_reset()
        super()._power_glitch(t)
        self._state = "Idle"  # a reset Marlin is not locked

    def _soft_limit(self, t: float, target: np.ndarray) -> np.ndarray | None:
        return np.clip(target, self._lo, self._hi)  # soft endstops clamp silently

    def _run_startup_blocks(self, t: float) -> None:
        """Marlin's STARTUP_COMMANDS: run after a reset, silently."""
        for block in self.startup_blocks:
            if block:
                self._capture = []
                try:
                    self._exec_line(t, block, startup=True)
                finally:
                    self._capture = None

    # ------------------------------------------------------------------ input
    def _line_received(self, t: float, text: str) -> None:
        text = self._corrupt_input(text)  # type: ignore[assignment]
        if text is None:
            return
        self.wire_lines.append(text)
        if self.emergency_parser and not self._need_reset:
            m = _EMERGENCY.match(text)  # (in the serial interrupt: numbered lines too)
            if m is not None:
                self._critical(t, m.group(1))
        self._pending.append(text)

    def _critical(self, t: float, code: str) -> None:
        """M108 / M112 / M410 acted on out of turn (emergency parser or early check)."""
        if code == "112":
            self._alarm(t, 10)
        elif code == "410":
            self._quickstop(t)

    def _quickstop(self, t: float) -> None:
        """``quickstop_stepper()``: steppers stop dead, planner flushed, then blocked."""
        homing = self._state == "Home"
        self._freeze(t)
        self._clear_events()
        if homing:  # the homing move is cut short: G28 fails its endstop check and kills
            self._alarm(t, 6)
            return
        if self._state != "Alarm":
            self._state = "Idle"
        self._cleaning_until = t + self.quickstop_s
        self._at(self._cleaning_until, self._process_pending)  # the queue runs on then
        self._arm_busy(t, restart=False)

    def _read_serial(self, t: float) -> None:
        """Move lines from the serial buffer into the command queue while it has room."""
        while self._pending and not self._need_reset:
            if len(self._ring) + (self._running is not None) >= self.bufsize:
                return
            if not self.reads_while_busy and (self._running is not None
                                              or t < self._cleaning_until):
                return
            self._read_line(t, self._pending.popleft())

    def _read_line(self, t: float, raw: str) -> None:
        line = raw.lstrip(" ")
        if not line.strip():
            return  # an empty line: no reply
        if line[0] == "N":
            m110 = "M110" in line
            npos = line
            if m110:
                j = line.find("N", 4)
                if j >= 0:
                    npos = line[j:]
            n = _strtol(npos[1:])
            if n != self._last_n + 1 and not m110:
                return self._line_error(t, "Line Number is not Last Line Number+1")
            star = line.rfind("*")
            if star < 0:
                return self._line_error(t, "No Checksum with line number")
            cs = 0
            for c in line[:star]:
                cs ^= ord(c)
            if _strtol(line[star + 1:]) != cs:
                return self._line_error(t, "checksum mismatch")
            self._last_n = n
        elif not self.emergency_parser and line[0] == "M" and line[1:4] in ("108", "112",
                                                                              "410"):
            self._critical(t, line[1:4])  # queue.cpp: "Process critical commands early"
            if self._need_reset:
                return
        self._ring.append(_command_of(line))

    def _line_error(self, t: float, why: str) -> None:
        """``gcode_line_error()``: the error, the serial buffer emptied, Resend, ok."""
        self._emit(f"Error:{why}, Last Line: {self._last_n}", "reply")
        self._pending.clear()
        self._emit(f"Resend: {self._last_n + 1}", "reply")
        self._ok(t)

    # ------------------------------------------------------------------ the queue
    def _process_pending(self, t: float) -> None:
        while not self._need_reset:
            self._read_serial(t)
            if self._running is not None:
                if not self._finished(t):
                    return
                self._running = None
                self._arm_busy(t)
                continue
            if t < max(self._cleaning_until, self._hold_until) or not self._ring:
                return
            head = self._ring[0]
            if (head[:2] in ("G0", "G1") and len(self._planner) >= self.planner_blocks
                    and not head[2:3].isdigit()):
                return  # the move waits for a free planner block
            self._ring.popleft()
            self._exec_line(t, head)
            if self._running is not None:
                self._arm_busy(t)

    def _finished(self, t: float) -> bool:
        """Whether the running command has finished (and said ``ok`` if it is its turn)."""
        cmd = self._running
        if cmd == "G28":
            if self._state == "Home":
                return False
            self._homed = self._state != "Alarm"
            return True  # (the ok came at the end of the homing segment)
        if t < self._cleaning_until:
            return False
        if cmd == "M400" and (self._seg is not None or self._planner):
            return False
        self._ok(t)
        return True

    def _arm_busy(self, t: float, *, restart: bool = True) -> None:
        """``echo:busy: processing`` every ``busy_interval_s`` while a command runs."""
        if restart:
            self._busy_gen += 1
        if not self.busy_interval_s or self._running is None:
            return
        gen = self._busy_gen

        def tick(tt: float) -> None:
            if gen == self._busy_gen and self._running is not None and not self._need_reset:
                self._emit("echo:busy: processing")
                self._at(tt + self.busy_interval_s, tick)

        self._at(t + self.busy_interval_s, tick)

    def _exec_line(self, t: float, raw: str, *, startup: bool = False) -> None:
        if not startup:
            self.received_lines.append(raw)
        if self._need_reset:
            return  # killed: only a reset (reconnect) helps
        line = raw.split(";", 1)[0].strip().upper()
        self._line = line
        word = line.split(" ", 1)[0] if line else ""
        if not line:
            return self._ok(t)
        if word == "M400":
            self._running = "M400"  # answered when the planner is empty and motion has stopped
            return None
        if word == "M114":
            p = self._plan_pos - self._wco
            parts = [f"{a}:{v:.2f}" for a, v in zip(self.axes, p, strict=True)]
            counts = " ".join(f"{a}:{round(v * 80)}" for a, v in zip(self.axes, p, strict=True))
            self._emit(" ".join(parts) + " E:0.00 Count " + counts)
            return self._ok(t)
        if word == "G28":
            if startup:
                return None
            self._running = "G28"
            return self._start_homing(t)
        if word == "M410":
            if not self.emergency_parser:  # (with it, the quickstop ran when the bytes came)
                self._quickstop(t)
            self._running = "M410"
            return None
        if word == "M112":
            self._alarm(t, 10)
            return None
        if word == "M110":
            m = re.search(r"N\s*(-?\d+)", line[4:])
            if m is not None:
                self._last_n = int(m.group(1))
            return self._ok(t)
        if word == "M115":
            return self._m115(t)
        if word == "M211":
            return self._m211(t, line)
        if word in ("M17", "M18", "M84", "M105", "M108", "M111", "M154"):
            return self._ok(t)
        if (self.home_first and not self._homed and re.match(r"G0*[01](?!\d)", word)
                and not startup):
            self._emit(f"echo:Home {self.axes} First")  # homing_needed_error()
            return self._ok(t)
        if marlin_io(self, t, word, line):  # M42, M106/M107, M3426 (drivers.sim.io)
            return None
        self._gcode(t, line.replace(" ", ""))

    def _m115(self, t: float) -> None:
        n_axes = len(self.axes)
        self._emit(f"FIRMWARE_NAME:Marlin {self.marlin_version} (simulated) "
                   "SOURCE_CODE_URL:github.com/MarlinFirmware/Marlin PROTOCOL_VERSION:1.0 "
                   "MACHINE_TYPE:3D Printer EXTRUDER_COUNT:0"
                   + (f" AXIS_COUNT:{n_axes}" if n_axes != 3 else ""))
        if self.extended_capabilities:
            for name, on in self.capabilities.items():
                self._emit(f"Cap:{name}:{int(on)}")
        self._ok(t)

    def _m211(self, t: float, line: str) -> None:
        m = re.search(r"S\s*([01])", line[4:])
        if m is not None:
            self.soft_limits = m.group(1) == "1"
            return self._ok(t)
        lo, hi = self._lo - self._wco, self._hi - self._wco
        self._emit("echo:; Soft Endstops:")
        self._emit(f"echo:  M211 S{int(self.soft_limits)} ; {'ON' if self.soft_limits else 'OFF'}")
        self._emit("echo:  Min: " + "".join(f" {a}{v:.2f}" for a, v in zip(self.axes, lo,
                                                                            strict=True))
                   + "   Max: " + "".join(f" {a}{v:.2f}" for a, v in zip(self.axes, hi,
                                                                          strict=True)))
        self._ok(t)
