"""A Marlin-flavoured variant of the simulated controller, for the generic G-code driver.

Same motion model and faults as :class:`~drivers.sim.controller.SimController`; the dialect
differs: ``start`` banner, ``M400`` answered when motion has finished, ``M114`` position
reports (planned position, 2 decimals, then ``Count`` step counts), ``G28`` homing,
``M410`` quickstop (no deceleration), ``M112`` kill, soft endstops that clamp silently,
``echo:Unknown command`` + ``ok`` for unsupported commands, no realtime bytes; the I/O
commands of a LumenPnP-style machine (``M42`` pins, ``M106``/``M107`` fans, ``M3426`` ADC
reads, :mod:`drivers.sim.io`); extra axes (``axes="XYZAB"``) in ``M114`` as Marlin names
them with ``AXIS4_NAME`` ...
"""

from __future__ import annotations

from typing import Any

import numpy as np

from drivers.sim.controller import SimController
from drivers.sim.io import marlin_io

__all__ = ["MarlinSim"]


class MarlinSim(SimController):
    """Marlin 2.x style controller emulation (see the module docstring).

    ``startup_blocks`` play Marlin's ``STARTUP_COMMANDS``: run silently after each reset."""

    _startup_after_homing = False
    _reset_clears = None  # a reset is a reboot: every output (fans, pins) off

    def __init__(self, **kw: Any) -> None:
        kw.setdefault("homing", True)
        super().__init__(**kw)
        self._state = "Idle"  # Marlin does not lock up unhomed
        self._line = ""

    def _realtime(self, b: int, now: float) -> bool:
        return False

    def _emit_banner(self) -> None:
        self._emit("start")
        self._emit("echo:Marlin 2.1.2.1 (simulated)")
        self._emit("echo: Last Updated: 2023-07-22 | Author: (sim)")

    def _alarm(self, t: float, code: int) -> None:
        self._freeze(t)
        self._state = "Alarm"
        self._alarm_code = code
        self._need_reset = True
        self._emit("Error:Printer halted. kill() called!")

    def _soft_reset(self, t: float) -> None:
        super()._soft_reset(t)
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

    def _process_pending(self, t: float) -> None:
        while self._pending:
            if self._state == "Home":
                return
            head = self._pending[0].strip().upper()
            if head.startswith("M400") and (self._seg is not None or self._planner):
                return  # M400 is answered when the planner is empty and motion has stopped
            if len(self._planner) >= self.planner_blocks:
                return
            self._exec_line(t, self._pending.popleft())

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
            return self._ok(t)
        if word == "M114":
            p = self._plan_pos - self._wco
            parts = [f"{a}:{v:.2f}" for a, v in zip(self.axes, p, strict=True)]
            counts = " ".join(f"{a}:{round(v * 80)}" for a, v in zip(self.axes, p, strict=True))
            self._emit(" ".join(parts) + " E:0.00 Count " + counts)
            return self._ok(t)
        if word == "G28":
            return self._start_homing(t)
        if word == "M410":  # quickstop: steppers stop dead, the planner is flushed
            self._freeze(t)
            self._clear_events()
            self._state = "Idle"
            return self._ok(t)
        if word == "M112":
            self._alarm(t, 10)
            return None
        if word in ("M17", "M18", "M84", "M105", "M110", "M111"):
            return self._ok(t)
        if word == "M115":
            self._emit("FIRMWARE_NAME:Marlin 2.1.2.1 (simulated) EXTRUDER_COUNT:0")
            return self._ok(t)
        if marlin_io(self, t, word, line):  # M42, M106/M107, M3426 (drivers.sim.io)
            return None
        self._gcode(t, line.replace(" ", ""))
