"""A Smoothieware-flavoured variant of the simulated controller, for the generic G-code driver.

Same motion model and faults as :class:`~drivers.sim.controller.SimController`; the dialect
is Smoothieware's (``src/modules/robot/Robot.cpp``, ``communication/GcodeDispatch.cpp``,
``tools/switch/Switch.cpp``, ``utils/simpleshell/SimpleShell.cpp``):

* ``Smoothie Running @120MHz`` at boot; one ``ok`` per line;
* ``M114``: ``ok C: X:%1.4f Y:%1.4f Z:%1.4f`` in work coordinates — **no A axis**;
  ``M114.2``: ``ok MCS: X:.. Y:.. Z:.. A:..`` (machine coordinates, with the A/B/C axes of
  a firmware built with more than three axes); ``M400`` answered when motion has ended;
* an error (``Error: ...``, then ``Entering Alarm/Halt state``) halts the machine: every
  later command gets ``!!`` until ``M999`` (or ``$X``); ``M112`` halts it too; unknown
  M-codes are ignored with ``ok``;
* switch modules: ``switches={"vacuum": ("M800", "M801")}`` is ``switch.vacuum.input_on_command
  M800`` / ``input_off_command M801`` (an ``S`` word sets a PWM value); ``$S vacuum``
  prints ``switch vacuum is 1`` **without** ``ok`` (an input switch reads its pin: an input
  of :attr:`io`, e.g. the vacuum sensor of :class:`drivers.sim.world.World`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from drivers.sim.controller import SimController
from drivers.sim.io import true_axes

__all__ = ["SmoothieSim"]


class SmoothieSim(SimController):
    """Smoothieware-style controller emulation (see the module docstring).

    Parameters
    ----------
    switches : mapping name -> (on M-code, off M-code), optional
        The switch modules whose outputs the commands set (``io`` output ``name``).
    **kw
        As for :class:`~drivers.sim.controller.SimController`.
    """

    _startup_after_homing = False

    def __init__(self, *, switches: Mapping[str, tuple[str, str]] | None = None,
                 **kw: Any) -> None:
        kw.setdefault("homing", False)
        super().__init__(**kw)
        self._state = "Idle"
        self.switches = {str(n): (on.upper(), off.upper())
                         for n, (on, off) in (switches or {}).items()}
        self.halted = False
        self._currentline = -1  # GcodeDispatch's line count (M110 sets it)

    def _realtime(self, b: int, now: float) -> bool:
        return False  # (the host's ? ! ~ are ordinary characters here)

    def _emit_banner(self) -> None:
        self._emit("Smoothie Running @120MHz")

    _reset_clears = None  # a reset is a reboot: every switch off

    def _halt(self, t: float, message: str | None = None) -> None:
        self._freeze(t)
        self._clear_events()
        self.halted = True
        self._outputs_off(t, tuple(self.switches))  # switches go to failsafe_set_to (0)
        if message:
            self._emit(message)

    def _alarm(self, t: float, code: int) -> None:  # (a hard limit, a fault injection)
        self._halt(t, "!!")

    def _soft_limit(self, t: float, target: np.ndarray) -> np.ndarray | None:
        self._emit("Error: Soft Endstop was exceeded - reset or $X or M999 required")
        self._halt(t)
        return None

    def _soft_reset(self, t: float) -> None:
        super()._soft_reset(t)
        self._state = "Idle"
        self.halted = False
        self._currentline = -1  # a reset is a reboot

    def _run_startup_blocks(self, t: float) -> None:
        pass

    def _error(self, code: int) -> None:
        if self._capture is not None:
            self._capture.append(code)
            return
        if code == 20:  # an unsupported code: Smoothieware ignores it
            self._emit("ok", "reply")
            return
        from drivers.grbl_protocol import error_text

        self._emit(f"Error: {error_text(code)}", "reply")
        self._emit("Entering Alarm/Halt state")
        self._halt(self._now())

    def _process_pending(self, t: float) -> None:
        """Run the received lines in order; ``M400`` waits for the end of motion."""
        while self._pending:
            if self._state == "Home":
                return
            head = self._pending[0].strip().upper().lstrip("N0123456789.,- ")
            if head.startswith("M400") and (self._seg is not None or self._planner):
                return  # M400 is answered when the planner is empty and motion has stopped
            if len(self._planner) >= self.planner_blocks:
                return
            self._exec_line(t, self._pending.popleft())

    def _numbered(self, text: str) -> str | None:
        """A line ``N<n> ... *<cs>`` as ``GcodeDispatch`` takes it: the command, or ``None``.

        ``M110`` sets the line count (``ok``); a wrong number or checksum gets ``rs N<next>``
        and no ``ok``; a numbered line without ``*`` passes (Smoothieware checks only a
        checksum that is there).
        """
        m = re.match(r"[Nn]\s*(-?\d+)", text)
        ln = int(m.group(1)) if m else 0
        body, star, cs_text = text.partition("*")
        if re.search(r"\bM110\b", body.upper()):
            self._currentline = ln
            self._ok(self._now())
            return None
        ok = True
        if star:
            cs = 0
            for c in body:
                cs ^= ord(c)
            ok = cs & 0xFF == int(cs_text.strip() or 0)
        if not ok or ln != self._currentline + 1:
            self._emit(f"rs N{self._currentline + 1}", "reply")
            return None
        self._currentline = ln
        return body.lstrip("Nn0123456789.,- ")

    def _position_text(self, t: float, subcode: int) -> str:
        if subcode == 2:  # realtime, machine coordinates, with the A/B/C actuators
            p = self._reported(t)
            xyz = ("MCS", p[:3])
        else:
            p = self._plan_pos - self._wco
            xyz = ("C", p[:3])
        vals = dict(zip(self.axes, p, strict=True))
        text = f"{xyz[0]}: " + " ".join(f"{a}:{vals.get(a, 0.0):.4f}" for a in "XYZ")
        if subcode == 2:
            text += "".join(f" {a}:{vals[a]:.4f}" for a in self.axes if a not in "XYZ")
        return text

    def _exec_line(self, t: float, raw: str, *, startup: bool = False) -> None:
        text = raw.split(";", 1)[0].strip()
        if text[:1] in ("N", "n"):
            text = self._numbered(text)
            if text is None:
                return None
        if not startup:
            self.received_lines.append(text)  # as executed: without N<n> and *<cs>
        if not text:
            return self._ok(t)
        if text.startswith("$"):
            return self._dollar(t, text)
        line = text.upper()
        word = line.split(" ", 1)[0]
        code, _, sub = word[1:].partition(".")
        if self.halted:
            if word == "M999":
                self.halted = False
                self._emit("WARNING: After HALT you should HOME as position is currently unknown")
                return self._ok(t)
            self._emit("!!", "reply")
            return None
        if word == "M400":
            return self._ok(t)
        if word.startswith("M114"):
            self._emit(f"ok {self._position_text(t, int(sub or 0))}", "reply")
            return None
        if word == "G28":
            return self._start_homing(t)
        if word == "M112":
            self._halt(t)
            self._emit("ok Emergency Stop Requested - reset or M999 required to exit HALT state",
                       "reply")
            return None
        if word == "M115":
            self._emit("FIRMWARE_NAME:Smoothieware, FIRMWARE_URL:http%3A//smoothieware.org, "
                       f"FIRMWARE_VERSION:edge-sim, X-AXES:{len(self.axes)}, X-GRBL_MODE:0")
            return self._ok(t)
        for name, (on, off) in self.switches.items():
            if word in (on, off):
                value = 0.0
                if word == on:
                    s = [w for w in line.split()[1:] if w.startswith("S")]
                    value = float(s[0][1:]) if s else 1.0
                self.io.set(name, value, true_axes(self, t))
                return self._ok(t)
        if word.startswith("M") and code.isdigit() and int(code) not in (0, 1, 2, 30):
            return self._ok(t)  # other M-codes: handled by some module or ignored, ok
        self._gcode(t, line.replace(" ", ""))

    def _dollar(self, t: float, text: str) -> None:
        if text.startswith("$S"):
            for name in text.split()[1:]:
                if name in self.switches or name in self.io.inputs or name in self.io.outputs:
                    self._emit(f"switch {name} is {int(self.io.read(name) > 0)}")
            return None  # (Smoothieware's $S prints no ok)
        if text.upper() == "$X":
            if self.halted:  # (Smoothieware prints nothing when it was not halted)
                self.halted = False
                self._emit("[Caution: Unlocked]")
                return self._ok(t)
            return None
        self._emit("error:Invalid statement", "reply")
        return None
