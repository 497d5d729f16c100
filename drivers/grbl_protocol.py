"""GRBL 1.1 protocol as data: reply classification, status reports, error and alarm codes.

Pure functions, no I/O; shared by :mod:`drivers.grbl` (the driver) and :mod:`drivers.sim`
(the emulated controller). Message texts follow the GRBL 1.1 interface documentation
(``doc/csv/error_codes_en_US.csv``, ``alarm_codes_en_US.csv``); codes 10 and 11 of the
alarm table are grblHAL's.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

__all__ = [
    "ERROR_CODES",
    "ALARM_CODES",
    "AXIS_ORDER",
    "REALTIME_STATUS",
    "REALTIME_HOLD",
    "REALTIME_RESUME",
    "REALTIME_RESET",
    "StatusReport",
    "Reply",
    "classify",
    "parse_status",
    "error_text",
    "alarm_text",
]

REALTIME_STATUS = b"?"
REALTIME_HOLD = b"!"
REALTIME_RESUME = b"~"
REALTIME_RESET = b"\x18"

#: Order of the coordinates in a status report (grblHAL extends GRBL's XYZ with ABC).
AXIS_ORDER = "XYZABC"

ERROR_CODES: dict[int, str] = {
    1: "G-code words consist of a letter and a value. Letter was not found.",
    2: "Numeric value format is not valid or missing an expected value.",
    3: "Grbl '$' system command was not recognized or supported.",
    4: "Negative value received for an expected positive value.",
    5: "Homing cycle is not enabled via settings.",
    6: "Minimum step pulse time must be greater than 3usec.",
    7: "EEPROM read failed. Reset and restored to default values.",
    8: "Grbl '$' command cannot be used unless Grbl is IDLE. Ensures smooth operation "
    "during a job.",
    9: "G-code locked out during alarm or jog state.",
    10: "Soft limits cannot be enabled without homing also enabled.",
    11: "Max characters per line exceeded. Line was not processed and executed.",
    12: "Grbl '$' setting value exceeds the maximum step rate supported.",
    13: "Safety door detected as opened and door state initiated.",
    14: "Build info or startup line exceeded EEPROM line length limit.",
    15: "Jog target exceeds machine travel. Command ignored.",
    16: "Jog command with no '=' or contains prohibited g-code.",
    17: "Laser mode requires PWM output.",
    20: "Unsupported or invalid g-code command found in block.",
    21: "More than one g-code command from same modal group found in block.",
    22: "Feed rate has not yet been set or is undefined.",
    23: "G-code command in block requires an integer value.",
    24: "Two G-code commands that both require the use of the XYZ axis words were "
    "detected in the block.",
    25: "A G-code word was repeated in the block.",
    26: "A G-code command implicitly or explicitly requires XYZ axis words in the block, "
    "but none were detected.",
    27: "N line number value is not within the valid range of 1 - 9,999,999.",
    28: "A G-code command was sent, but is missing some required P or L value words in "
    "the line.",
    29: "Grbl supports six work coordinate systems G54-G59. G59.1, G59.2, and G59.3 are "
    "not supported.",
    30: "The G53 G-code command requires either a G0 seek or G1 feed motion mode to be "
    "active. A different motion was active.",
    31: "There are unused axis words in the block and G80 motion mode cancel is active.",
    32: "A G2 or G3 arc was commanded but there are no XYZ axis words in the selected "
    "plane to trace the arc.",
    33: "The motion command has an invalid target. G2, G3, and G38.2 generates this error, "
    "if the arc is impossible to generate or if the probe target is the current position.",
    34: "A G2 or G3 arc, traced with the radius definition, had a mathematical error when "
    "computing the arc geometry.",
    35: "A G2 or G3 arc, traced with the offset definition, is missing the IJK offset word "
    "in the selected plane to trace the arc.",
    36: "There are unused, leftover G-code words that aren't used by any command in the block.",
    37: "The G43.1 dynamic tool length offset command cannot apply an offset to an axis "
    "other than its configured axis.",
    38: "Tool number greater than max supported value.",
}

ALARM_CODES: dict[int, str] = {
    1: "Hard limit triggered. Machine position is likely lost due to sudden and immediate "
    "halt. Re-homing is highly recommended.",
    2: "G-code motion target exceeds machine travel. Machine position safely retained. "
    "Alarm may be unlocked.",
    3: "Reset while in motion. Grbl cannot guarantee position. Lost steps are likely. "
    "Re-homing is highly recommended.",
    4: "Probe fail. The probe is not in the expected initial state before starting probe "
    "cycle.",
    5: "Probe fail. Probe did not contact the workpiece within the programmed travel.",
    6: "Homing fail. Reset during active homing cycle.",
    7: "Homing fail. Safety door was opened during active homing cycle.",
    8: "Homing fail. Cycle failed to clear limit switch when pulling off.",
    9: "Homing fail. Could not find limit switch within search distance.",
    10: "EStop asserted (grblHAL). Clear and reset.",
    11: "Homing required (grblHAL). Execute homing command ($H) to continue.",
}


def error_text(code: int) -> str:
    """Readable message for ``error:code``."""
    return ERROR_CODES.get(code, f"unknown GRBL error code {code}")


def alarm_text(code: int) -> str:
    """Readable message for ``ALARM:code``."""
    return ALARM_CODES.get(code, f"unknown GRBL alarm code {code}")


@dataclass(frozen=True)
class StatusReport:
    """A parsed GRBL 1.1 status report ``<State|MPos:...|FS:...|WCO:...>``.

    Attributes
    ----------
    state : str
        Machine state: Idle, Run, Hold, Jog, Alarm, Door, Check, Home, Sleep.
    substate : int or None
        The number after the colon (``Hold:0`` = hold complete, ``Hold:1`` = decelerating).
    mpos, wpos : tuple of float or None
        Machine / work position, in the controller's axis order (X, Y, Z[, A, ...]); one
        of them is reported depending on ``$10``.
    wco : tuple of float or None
        Work coordinate offset (``WPos = MPos - WCO``), sent every 10-30 reports.
    feed : float or None
        Current feed (mm/min), from ``FS:`` or ``F:``.
    fields : dict
        Every field as raw text, by key.
    """

    state: str
    substate: int | None = None
    mpos: tuple[float, ...] | None = None
    wpos: tuple[float, ...] | None = None
    wco: tuple[float, ...] | None = None
    feed: float | None = None
    fields: dict[str, str] = field(default_factory=dict)

    def machine(self, wco: tuple[float, ...] | None) -> tuple[float, ...] | None:
        """Machine position, from MPos or WPos + WCO (``None`` if neither can be had)."""
        if self.mpos is not None:
            return self.mpos
        w = self.wco or wco
        if self.wpos is None or w is None:
            return None
        return tuple(a + b for a, b in zip(self.wpos, w, strict=False))

    def work(self, wco: tuple[float, ...] | None) -> tuple[float, ...] | None:
        """Work position, from WPos or MPos - WCO (``None`` if neither can be had)."""
        if self.wpos is not None:
            return self.wpos
        w = self.wco or wco
        if self.mpos is None or w is None:
            return None
        return tuple(a - b for a, b in zip(self.mpos, w, strict=False))


_STATES = {"Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep", "Tool"}
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)"
_CSV_RE = re.compile(rf"^{_NUM}(?:,{_NUM})*$")


#: Largest magnitude a reported coordinate or feed may have (mm): a km. A 300-digit number
#: (1e300) or one that overflows to inf is a garbled report, not a position.
MAX_ABS = 1e6


def _floats(text: str) -> tuple[float, ...] | None:
    """The numbers of a field, ``None`` unless it is a clean list of plausible numbers
    (finite, below :data:`MAX_ABS` in magnitude)."""
    if not _CSV_RE.match(text):
        return None
    values = tuple(float(v) for v in text.split(","))
    return values if all(abs(v) < MAX_ABS for v in values) else None


def parse_status(line: str) -> StatusReport | None:
    """Parse a status report line; ``None`` if it is not a well-formed one.

    A garbled report (a flipped or dropped byte) is rejected rather than misread: the
    state must be known and every position field must be a clean list of numbers.
    """
    if not (line.startswith("<") and line.endswith(">")):
        return None
    parts = line[1:-1].split("|")
    head = parts[0].split(":")
    if head[0] not in _STATES or len(head) > 2:
        return None
    sub = None
    if len(head) == 2:
        if not head[1].isdigit():
            return None
        sub = int(head[1])
    fields: dict[str, str] = {}
    for p in parts[1:]:
        k, sep, v = p.partition(":")
        if not sep or not k.isalpha() or k in fields:
            return None
        fields[k] = v
    vals: dict[str, tuple[float, ...] | None] = {}
    for key in ("MPos", "WPos", "WCO"):
        if key in fields:
            vals[key] = _floats(fields[key])
            if vals[key] is None:
                return None
    if "MPos" not in fields and "WPos" not in fields:
        return None
    feed = None
    fs = fields.get("FS") or fields.get("F")
    if fs is not None:
        f = _floats(fs)
        if f is None:
            return None
        feed = f[0]
    return StatusReport(
        state=head[0],
        substate=sub,
        mpos=vals.get("MPos"),
        wpos=vals.get("WPos"),
        wco=vals.get("WCO"),
        feed=feed,
        fields=fields,
    )


_BANNER_RE = re.compile(r"^Grbl(?:HAL)?\s+(\d+\.\d+\w*)\s+\[.*help\]")
_ERROR_RE = re.compile(r"^error:(\d+)$")
_ALARM_RE = re.compile(r"^ALARM:(\d+)$")
_SETTING_RE = re.compile(rf"^\$(\d+)=({_NUM})$")
_STARTUP_RE = re.compile(r"^>(.*):(?:ok|error:(\d+))$")


@dataclass(frozen=True)
class Reply:
    """One classified line from a GRBL controller.

    ``kind`` is one of ``ok``, ``error``, ``alarm``, ``status``, ``banner``, ``msg``,
    ``feedback`` (other ``[...]`` lines: ``[GC:...]``, ``[VER:...]``, ``[G54:...]``),
    ``setting`` (``$N=V``), ``startup`` (``>G20G54:ok``: a ``$N0``/``$N1`` startup block the
    controller ran after a reset or homing; ``text`` is the block, ``code`` its error code or
    ``None`` for ok), ``unknown`` (not valid GRBL: garbled or foreign).
    """

    kind: str
    line: str
    code: int | None = None
    text: str = ""
    status: StatusReport | None = None
    value: float | None = None


def classify(line: str) -> Reply:
    """Classify a line received from a GRBL 1.1 controller."""
    if line == "ok":
        return Reply("ok", line)
    if m := _ERROR_RE.match(line):
        code = int(m.group(1))
        return Reply("error", line, code=code, text=error_text(code))
    if m := _ALARM_RE.match(line):
        code = int(m.group(1))
        return Reply("alarm", line, code=code, text=alarm_text(code))
    if line.startswith("<"):
        st = parse_status(line)
        return Reply("status", line, status=st) if st else Reply("unknown", line)
    if m := _BANNER_RE.match(line):
        return Reply("banner", line, text=m.group(1))
    if line.startswith("[MSG:") and line.endswith("]"):
        return Reply("msg", line, text=line[5:-1])
    if line.startswith("[") and line.endswith("]") and line[1:2].isalpha():
        return Reply("feedback", line, text=line[1:-1])
    if m := _SETTING_RE.match(line):
        value = float(m.group(2))
        if not math.isfinite(value):  # 400 digits overflow to inf: not a usable setting
            return Reply("unknown", line)
        return Reply("setting", line, code=int(m.group(1)), value=value)
    if m := _STARTUP_RE.match(line):
        code = None if m.group(2) is None else int(m.group(2))
        return Reply("startup", line, code=code, text=m.group(1))
    return Reply("unknown", line)
