"""What a G-code firmware says about itself: ``M115`` (name, capabilities) and ``M211``.

Pure parsing of reply lines, no I/O. Marlin's ``M115`` prints one line of ``KEY:value``
fields (``FIRMWARE_NAME:Marlin 2.1.2 (...) ... EXTRUDER_COUNT:1 AXIS_COUNT:4``; ``AXIS_COUNT``
only when the machine does not have exactly X, Y, Z) and, with
``EXTENDED_CAPABILITIES_REPORT`` (on by default), one ``Cap:NAME:0|1`` line per capability;
"if a capability is not reported, hosts should assume the capability is not present".
Smoothieware prints ``FIRMWARE_NAME:Smoothieware, FIRMWARE_URL:..., X-AXES:5, ...``.
Soft endstops are no capability: Marlin's ``M211`` reports whether they are on and where
(``M211 S1 ; ON`` / ``Soft endstops: On``, then ``Min: X0.00 Y0.00 ... Max: X200.00 ...``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field

__all__ = ["FirmwareInfo", "SoftEndstops", "parse_m115", "parse_m211"]

_NUM = r"[-+]?\d+(?:\.\d+)?"
_FIELD = re.compile(r"(?:^|(?<=[ ,]))([A-Z][A-Z0-9_-]*):")
_CAP = re.compile(r"^Cap:([A-Z0-9_]+):([01])\s*$")


@dataclass(frozen=True)
class SoftEndstops:
    """Marlin's software endstops (``M211``): on or off, and the box (work coordinates)."""

    enabled: bool
    min: dict[str, float] = field(default_factory=dict)
    max: dict[str, float] = field(default_factory=dict)

    def describe(self, axes: str = "XY") -> str:
        """``X 0..200, Y 0..200`` for the axes given (those reported)."""
        parts = [f"{a} {self.min[a]:g}..{self.max[a]:g}" for a in axes
                 if a in self.min and a in self.max]
        return ", ".join(parts)


@dataclass(frozen=True)
class FirmwareInfo:
    """What the firmware reported at open.

    Attributes
    ----------
    fields : dict of str to str
        The ``KEY:value`` fields of the ``M115`` line (``FIRMWARE_NAME``, ``AXIS_COUNT``...).
    capabilities : dict of str to bool
        The ``Cap:`` lines; empty when the firmware printed none.
    soft_endstops : SoftEndstops or None
        From ``M211`` (``None``: not asked or not understood).
    """

    fields: dict[str, str] = field(default_factory=dict)
    capabilities: dict[str, bool] = field(default_factory=dict)
    soft_endstops: SoftEndstops | None = None

    @property
    def name(self) -> str | None:
        """``FIRMWARE_NAME`` (``Marlin 2.1.2.1 (...)``), or ``None``."""
        return self.fields.get("FIRMWARE_NAME")

    @property
    def is_marlin(self) -> bool:
        """True when ``FIRMWARE_NAME`` starts with ``Marlin``."""
        return (self.name or "").startswith("Marlin")

    @property
    def axis_count(self) -> int | None:
        """Motion axes besides extruders: Marlin's ``AXIS_COUNT`` (3 when not printed),
        Smoothieware's ``X-AXES``; ``None`` when unknown."""
        for key in ("AXIS_COUNT", "X-AXES"):
            if key in self.fields:
                try:
                    return int(self.fields[key])
                except ValueError:
                    return None
        return 3 if self.is_marlin else None

    def capability(self, name: str) -> bool | None:
        """A ``Cap:`` value; ``None`` when the firmware printed no ``Cap:`` lines at all
        (not asked, an old firmware, or ``EXTENDED_CAPABILITIES_REPORT`` off); ``False``
        when it printed some but not this one (Marlin: "assume it is not present")."""
        if not self.capabilities:
            return None
        return self.capabilities.get(name, False)


def parse_m115(lines: Sequence[str]) -> tuple[dict[str, str], dict[str, bool]]:
    """The ``KEY:value`` fields of the ``FIRMWARE_NAME`` line and the ``Cap:`` lines."""
    fields: dict[str, str] = {}
    caps: dict[str, bool] = {}
    for raw in lines:
        text = raw.strip()
        m = _CAP.match(text)
        if m is not None:
            caps[m.group(1)] = m.group(2) == "1"
            continue
        start = text.find("FIRMWARE_NAME:")
        if start < 0 or fields:
            continue
        text = text[start:]
        marks = list(_FIELD.finditer(text))
        for i, mk in enumerate(marks):
            end = marks[i + 1].start() if i + 1 < len(marks) else len(text)
            fields[mk.group(1)] = text[mk.end():end].strip().rstrip(",").strip()
    return fields, caps


def parse_m211(lines: Sequence[str]) -> SoftEndstops | None:
    """Soft endstops from an ``M211`` report, or ``None`` when the lines hold none."""
    enabled: bool | None = None
    lo: dict[str, float] = {}
    hi: dict[str, float] = {}
    for raw in lines:
        text = raw.strip()
        m = re.search(r"M211 S([01])", text) or re.search(r"Soft endstops:?\s*(On|Off)\b",
                                                        text, re.IGNORECASE)
        if m is not None and enabled is None:
            enabled = m.group(1).lower() in ("1", "on")
        for key, box in (("Min", lo), ("Max", hi)):
            mm = re.search(rf"{key}:((?:\s*[A-Z]\s*{_NUM})+)", text)
            if mm is not None:
                for a, v in re.findall(rf"([A-Z])\s*({_NUM})", mm.group(1)):
                    box[a] = float(v)
    if enabled is None:
        return None
    return SoftEndstops(enabled, lo, hi)
