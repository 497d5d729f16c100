"""The line interpreter of the simulated GRBL controller: ``$`` commands and G-code blocks.

A mixin of :class:`~drivers.sim.controller.SimController` (it works on the controller's
state under the controller's lock); kept apart so that the motion model and the
language it is driven by are read and changed separately.
"""

from __future__ import annotations

import math
import re

import numpy as np

from drivers.sim.io import GRBLHAL_IO_MCODES, grbl_io
from drivers.sim.segments import Block

__all__ = ["LineInterpreter"]

_WORD_RE = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))?")


class LineInterpreter:
    """``$`` system commands and G-code blocks (mixed into SimController)."""

    # -- line execution ------------------------------------------------------------
    def _exec_line(self, t: float, raw: str, *, startup: bool = False) -> None:
        if not startup:
            self.received_lines.append(raw)
        if self._need_reset:
            return  # critical alarm: GRBL ignores everything but a reset
        if len(raw) > 80:
            return self._error(11)
        line = re.sub(r"\([^)]*\)", "", raw)
        line = line.split(";", 1)[0].replace(" ", "").replace("\t", "").upper()
        if not line:
            self._sticky = None  # grblHAL: an empty line clears a sticky error
            return self._ok(t)
        if line.startswith("$"):
            self._last_ok = False
            self._system(t, line)
            if self._last_ok:
                self._sticky = None  # a successful $ command clears it too
            return None
        if self._sticky is not None:
            return self._error(self._sticky)  # grblHAL: the previous error, not executed
        if self._state == "Alarm":
            return self._error(9)
        self._gcode(t, line)

    def _system(self, t: float, line: str) -> None:
        if line == "$$":
            for k, v in sorted(self.settings().items()):
                self._emit(f"${k}={v:.3f}" if isinstance(v, float) else f"${k}={v}")
            return self._ok(t)
        if line == "$#":
            for name in ("G54", "G55", "G56", "G57", "G58", "G59", "G28", "G30", "G92"):
                w = self._wco if name == "G54" else np.zeros(self._n)
                k, nd = (1 / 25.4, 4) if self.report_inches else (1.0, 3)
                self._emit(f"[{name}:" + ",".join(f"{v * k:.{nd}f}" for v in w) + "]")
            self._emit("[TLO:0.000]")
            self._emit("[PRB:" + ",".join("0.000" for _ in range(self._n)) + ":0]")
            return self._ok(t)
        m = re.fullmatch(r"\$#=(\d+)", line)
        if m and self.firmware == "grblhal":  # an NGC parameter (5399: the M66 result)
            v = self.var5399 if int(m.group(1)) == 5399 and self.var5399 is not None else -2
            self._emit(f"[PARAM:{m.group(1)}={v:g}]")
            return self._ok(t)
        if line == "$G":
            mode = "G1" if self._motion == 1 else "G0"
            dist = "G90" if self._absolute else "G91"
            units = "G20" if self._inches else "G21"
            feed = 0 if self._feed is None else self._feed
            self._emit(f"[GC:{mode} G54 G17 {units} {dist} G94 M5 M9 T0 F{feed:g} S0]")
            return self._ok(t)
        if line == "$N":
            for i, block in enumerate(self.startup_blocks):
                self._emit(f"$N{i}={block}")
            return self._ok(t)
        m = re.fullmatch(r"\$N([01])=(.*)", line)
        if m:
            self.startup_blocks[int(m.group(1))] = m.group(2)
            return self._ok(t)
        if line == "$I":
            self._emit(f"[VER:{self.version}.20190825:]")
            self._emit("[OPT:V,15,128]")
            if self.firmware == "grblhal":
                self._emit(f"[AXS:{len(self.axes)}:{self.axes}]")
                self._emit("[FIRMWARE:grblHAL]")
            return self._ok(t)
        if line == "$X":
            if self._state == "Alarm":
                self._state = "Idle"
                self._alarm_code = None
                self._emit("[MSG:Caution: Unlocked]")
            return self._ok(t)
        if line == "$H":
            if not self.homing_enabled:
                return self._error(5)
            if self._state not in ("Idle", "Alarm"):
                return self._error(8)
            return self._start_homing(t)
        m = re.fullmatch(r"\$(\d+)=([-+]?(?:\d+\.?\d*|\.\d+))", line)
        if m:
            return self._set_setting(t, int(m.group(1)), float(m.group(2)))
        if re.fullmatch(r"\$\d+=.*", line):
            return self._error(2)
        return self._error(3)

    def _set_setting(self, t: float, key: int, value: float) -> None:
        if key == 10:
            self.status_mask = int(value)
        elif key == 13:
            self.report_inches = bool(value)
        elif key == 20:
            self.soft_limits = bool(value)
        elif key == 21:
            self.hard_limits = bool(value)
        elif key == 22:
            self.homing_enabled = bool(value)
        elif key in (24, 25, 26, 27):  # homing feed, seek, debounce, pull-off
            if value < 0 or (key in (24, 25) and value == 0):
                return self._error(4)  # (a rate of 0 would never home)
            name = {24: "homing_feed_mm_min", 25: "homing_rate_mm_min",
                    26: "homing_debounce_ms", 27: "homing_pulloff_mm"}[key]
            setattr(self, name, value)
        elif key in (110, 111, 112, 113, 114, 115, 120, 121, 122, 123, 124, 125):
            letter = "XYZABC"[key % 10]
            if letter not in self.axes or value <= 0:
                return self._error(3 if letter not in self.axes else 4)
            arr = self._rate if key < 120 else self._accel
            arr[self.axes.index(letter)] = value
        elif key not in self.settings():
            return self._error(3)
        self._ok(t)

    def _gcode(self, t: float, line: str) -> None:
        words: dict[str, float] = {}
        gs: list[float] = []
        ms: list[float] = []
        pos = 0
        while pos < len(line):
            m = _WORD_RE.match(line, pos)
            if m is None:
                return self._error(1)
            letter, num = m.group(1), m.group(2)
            if num is None:
                return self._error(2)
            pos = m.end()
            v = float(num)
            if letter == "G":
                gs.append(v)
            elif letter == "M":
                ms.append(v)
            else:
                if letter in words:
                    return self._error(25)
                words[letter] = v
        allowed_axes = set(self.axes)
        hal = self.firmware == "grblhal"
        for k in words:
            if k in "XYZABC" and k not in allowed_axes:
                return self._error(20)
            if k not in "XYZABCFNPLS" + "T" + ("EQ" if hal else ""):
                return self._error(20)
        motion = None
        g53 = dwell = False
        g10 = g92 = False
        for g in gs:
            if g in (0, 1):
                if motion is not None:
                    return self._error(21)
                motion = int(g)
            elif g == 4:
                dwell = True
            elif g == 10:
                g10 = True
            elif g == 53:
                g53 = True
            elif g == 92:
                g92 = True
            elif g == 90:
                self._absolute = True
            elif g == 91:
                self._absolute = False
            elif g == 20:
                self._inches = True
            elif g == 21:
                self._inches = False
            elif g in (17, 54, 94, 40, 49, 80, 61):
                pass
            else:
                return self._error(20)
        for mm in ms:
            if mm not in (0, 1, 2, 3, 4, 5, 7, 8, 9, 30) + (GRBLHAL_IO_MCODES if hal else ()):
                return self._error(20)
        for mm in ms:
            for fn in list(self.mcode_listeners):
                fn(int(mm), self._xyt(self._true(t)))
        code = grbl_io(self, t, ms, words)  # outputs and inputs (drivers.sim.io)
        if code is not None:
            return self._error(code)
        if "F" in words:
            if words["F"] < 0:
                return self._error(4)
            self._feed = words["F"] * (25.4 if self._inches else 1.0)
        axis_words = {k: v for k, v in words.items() if k in allowed_axes}
        scale = 25.4 if self._inches else 1.0
        if dwell:
            p = words.get("P")
            if p is None:
                return self._error(28)
            if p < 0:
                return self._error(4)
            # GRBL's G4 waits for the motion before it (protocol_buffer_synchronize), then
            # dwells; its ok comes at the end and the parser waits meanwhile
            self._planner.append(Block("dwell", self._plan_pos.copy(), 0.0, line, dwell_s=p))
            self._syncing = True
            self._start_next(t)
            return None
        if g10 or g92:
            if g10:
                lval = words.get("L")
                if lval not in (2.0, 20.0) or words.get("P", 1.0) not in (0.0, 1.0):
                    return self._error(28 if lval is None else 20)
            for k, v in axis_words.items():
                i = self.axes.index(k)
                if g10 and words.get("L") == 2.0:
                    self._wco[i] = v * scale
                else:  # L20 / G92: the current position becomes v
                    self._wco[i] = self._plan_pos[i] - v * scale
            self._wco_dirty = True
            return self._ok(t)
        if motion is not None:
            self._motion = motion
        if not axis_words:
            if g53:
                return self._error(26)
            return self._ok(t)
        mode = self._motion if motion is None else motion
        if g53 and motion is None and self._motion not in (0, 1):
            return self._error(30)
        if mode == 1 and (self._feed is None or self._feed <= 0):
            return self._error(22)
        target = self._plan_pos.copy()
        for k, v in axis_words.items():
            i = self.axes.index(k)
            v = v * scale
            if g53:
                target[i] = v
            elif self._absolute:
                target[i] = v + self._wco[i]
            else:
                target[i] = target[i] + v
        if self.soft_limits and (
            np.any(target < self._lo - 1e-9) or np.any(target > self._hi + 1e-9)
        ):
            clipped = self._soft_limit(t, target)
            if clipped is None:
                return
            target = clipped
        if self.quantise_steps:  # GRBL plans whole steps: lround(target * steps_per_mm)
            target = np.round(target * self._steps) / self._steps
        feed = math.inf if mode == 0 else float(self._feed or 0.0)
        self._planner.append(Block("move", target, feed, line))
        self._plan_pos = target
        self._start_next(t)
        self._ok(t)
