"""Actuators as data: a name, G-code templates per state, a dwell, an optional sensor.

As in OpenPnP, a machine's valves, pumps and blow-off are configuration, not code::

    [stage.actuators.vacuum]            # LumenPnP-style Marlin: valve on a pin
    on = "M42 P{pin} S255"
    off = "M42 P{pin} S0"
    pin = 8                             # a value the templates name
    dwell_s = 0.25                      # wait after switching (vacuum builds up)
    [stage.actuators.vacuum.sense]      # optional: is the part on the nozzle?
    read = "M3426 C1 G4 I1"             # one line or a list of lines
    pattern = "^ok V:(?P<value>-?\\d+)"  # a regex with a group named value
    holding_above = 20000               # or holding_below: what means "holding"

A template names its values as ``{key}``; a template whose value is not given is refused
when the configuration is read, naming the key. Rendered lines are checked as command
lines (no ``;`` comments, no realtime characters). Pure data and parsing: the stage
(:meth:`drivers.base.SerialStage.actuate`, :meth:`~drivers.base.SerialStage.read_sensor`)
sends the lines.
"""

from __future__ import annotations

import math
import re
import string
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from drivers.errors import ProtocolError, StageConfigError
from drivers.transport import _bad_character

__all__ = ["Actuator", "Sense", "Reading", "actuators_from_mapping"]

_RESERVED = ("on", "off", "states", "dwell_s", "sense")


def _lines(where: str, value: Any) -> tuple[str, ...]:
    """One template or a list of them, each a str."""
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, Sequence) or isinstance(items, Mapping) or not items \
            or not all(isinstance(v, str) for v in items):
        raise StageConfigError(f"{where} must be a G-code line or a list of lines, "
                               f"got {value!r}")
    return tuple(items)


def _render(where: str, templates: tuple[str, ...], values: Mapping[str, Any]) -> tuple[str, ...]:
    out = []
    for i, t in enumerate(templates):
        w = where if len(templates) == 1 else f"{where}[{i}]"
        try:
            fields = [f for _, f, _, _ in string.Formatter().parse(t) if f is not None]
        except ValueError as exc:
            raise StageConfigError(f"{w}: {t!r} is not a valid template ({exc}); write "
                                   "values as {name} and a literal brace as {{ or }}") from None
        for f in fields:
            if not f.isidentifier():
                raise StageConfigError(f"{w}: {t!r}: {{{f}}} is not a value name")
            if f not in values:
                table = where.rsplit(".", 1)[0]
                raise StageConfigError(
                    f"{w}: the template {t!r} needs the value {f!r}: set {table}.{f} "
                    f"(known values: {', '.join(sorted(values)) or 'none'})")
        line = t.format(**values).strip()
        bad = _bad_character(line)
        if bad is not None or not line:
            raise StageConfigError(f"{w}: {line!r} cannot be sent as a command line: "
                                   f"{bad or 'it is empty'}")
        out.append(line)
    return tuple(out)


def _number(where: str, value: Any, *, nonneg: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if isinstance(value, bool) or not math.isfinite(v) or (nonneg and v < 0):
        raise StageConfigError(f"{where} must be a finite number{' >= 0' if nonneg else ''}, "
                               f"got {value!r}")
    return v


@dataclass(frozen=True)
class Reading:
    """One sensor reading: the value, whether it means holding, the line it came from."""

    value: float
    holding: bool
    line: str


@dataclass(frozen=True)
class Sense:
    """How to read a sensor and what its value means.

    Attributes
    ----------
    read : tuple of str
        The command lines sent to read it (the value is searched in all their replies).
    pattern : str
        Regular expression (``re.search``) with a group named ``value`` (a number).
    holding_below, holding_above : float or None
        Exactly one is set: the value means "holding" below (vacuum pulls the pressure
        down) or above (an inverted reading, a switch that reads 1) that level.
    ends_with_ok : bool
        The reply ends with the controller's ``ok`` (False for a console command that
        prints only its value, as Smoothieware's ``$S``: the value line ends the reply).
    """

    read: tuple[str, ...]
    pattern: str
    holding_below: float | None = None
    holding_above: float | None = None
    ends_with_ok: bool = True

    def __post_init__(self) -> None:
        try:
            rx = re.compile(self.pattern)
        except (re.error, TypeError) as exc:
            raise StageConfigError(f"sense.pattern {self.pattern!r} is not a valid regular "
                                   f"expression: {exc}") from None
        if "value" not in rx.groupindex:
            raise StageConfigError(f"sense.pattern {self.pattern!r} needs a group named value, "
                                   "e.g. (?P<value>-?\\d+)")
        if (self.holding_below is None) == (self.holding_above is None):
            raise StageConfigError("sense: set exactly one of holding_below and holding_above "
                                   "(the level that means the part is held)")

    @property
    def regex(self) -> re.Pattern[str]:
        return re.compile(self.pattern)

    def level(self) -> str:
        """``"below 12000"`` / ``"above 0.5"``: what holding means, in words."""
        if self.holding_below is not None:
            return f"below {self.holding_below:g}"
        return f"above {self.holding_above:g}"

    def find(self, lines: Sequence[str]) -> tuple[float, str] | None:
        """The value and its line in ``lines``, or ``None`` when no line matches."""
        rx = self.regex
        for line in lines:
            m = rx.search(line)
            if m is not None:
                try:
                    v = float(m.group("value"))
                except (TypeError, ValueError):
                    continue
                if math.isfinite(v):
                    return v, line
        return None

    def reading(self, lines: Sequence[str], where: str) -> Reading:
        """Parse the reply ``lines`` of :attr:`read`; raise :class:`ProtocolError` naming
        ``where`` (the actuator) and the pattern when no line holds a value."""
        found = self.find(lines)
        if found is None:
            raise ProtocolError(f"{where}: no value matching {self.pattern!r} in the reply to "
                                f"{' / '.join(self.read)!r}: {list(lines)!r}")
        v, line = found
        return Reading(v, self.is_holding(v), line)

    def is_holding(self, value: float) -> bool:
        """True when ``value`` means the part is held."""
        if self.holding_below is not None:
            return value < self.holding_below
        assert self.holding_above is not None
        return value > self.holding_above


@dataclass(frozen=True)
class Actuator:
    """A named actuator: the command lines of each state, a dwell, an optional sensor.

    Attributes
    ----------
    name : str
    states : mapping state -> tuple of str
        Rendered command lines (``{"on": ("M42 P8 S255",), "off": ("M42 P8 S0",)}``).
    dwell_s : float
        Wall seconds to wait after switching (a valve opens, vacuum builds up).
    sense : Sense or None
    """

    name: str
    states: Mapping[str, tuple[str, ...]]
    dwell_s: float = 0.0
    sense: Sense | None = None
    values: Mapping[str, Any] = field(default_factory=dict)

    def lines(self, state: str | bool) -> tuple[str, ...]:
        """The command lines of ``state`` (``True``/``False`` mean ``"on"``/``"off"``)."""
        key = ("on" if state else "off") if isinstance(state, bool) else str(state)
        if key not in self.states:
            raise StageConfigError(f"actuator {self.name!r} has no state {key!r}; states: "
                                   f"{', '.join(self.states)}")
        return self.states[key]

    @classmethod
    def from_mapping(cls, name: str, m: Mapping[str, Any] | Actuator, *,
                     where: str = "actuators") -> Actuator:
        """From a TOML-style table (see the module docstring); ``where`` prefixes the key
        names in error messages (``stage.actuators``)."""
        if isinstance(m, Actuator):
            return m
        base = f"{where}.{name}"
        if not isinstance(m, Mapping):
            raise StageConfigError(f"{base} must be a table, got {m!r}")
        values = {k: v for k, v in m.items() if k not in _RESERVED}
        for k, v in values.items():
            if isinstance(v, bool) or not isinstance(v, int | float | str) or \
                    (isinstance(v, str) and ("\n" in v or "\r" in v)):
                raise StageConfigError(f"{base}.{k} must be a number or a one-line string "
                                       f"(a value the templates use), got {v!r}")
        templates: dict[str, tuple[str, ...]] = {}
        for key in ("on", "off"):
            if key in m:
                templates[key] = _lines(f"{base}.{key}", m[key])
        extra = m.get("states", {})
        if not isinstance(extra, Mapping):
            raise StageConfigError(f"{base}.states must be a table state = line(s), got "
                                   f"{extra!r}")
        for key, v in extra.items():
            if key in templates:
                raise StageConfigError(f"{base}.states.{key}: state {key!r} is set twice")
            templates[str(key)] = _lines(f"{base}.states.{key}", v)
        if not templates:
            raise StageConfigError(f"{base}: no states; give on = ... and off = ... (G-code "
                                   "lines)")
        states = {k: _render(f"{base}.{'states.' if k in extra else ''}{k}", t, values)
                  for k, t in templates.items()}
        dwell = _number(f"{base}.dwell_s", m.get("dwell_s", 0.0), nonneg=True)
        sense = None
        if m.get("sense") is not None:
            sense = _sense(f"{base}.sense", m["sense"], values)
        return cls(name, states, dwell, sense, dict(values))


def _sense(where: str, m: Any, values: Mapping[str, Any]) -> Sense:
    if isinstance(m, Sense):
        return m
    if not isinstance(m, Mapping):
        raise StageConfigError(f"{where} must be a table, got {m!r}")
    known = ("read", "pattern", "holding_below", "holding_above", "ends_with_ok")
    bad = sorted(set(m) - set(known))
    if bad:
        raise StageConfigError(f"{where}: unknown key(s) {bad}; expected {', '.join(known)}")
    for key in ("read", "pattern"):
        if key not in m:
            raise StageConfigError(f"{where}: missing key {key!r}")
    read = _render(f"{where}.read", _lines(f"{where}.read", m["read"]), values)
    if not isinstance(m["pattern"], str):
        raise StageConfigError(f"{where}.pattern must be a regular expression (a str), got "
                               f"{m['pattern']!r}")
    below = m.get("holding_below")
    above = m.get("holding_above")
    try:
        return Sense(read, m["pattern"],
                     None if below is None else _number(f"{where}.holding_below", below),
                     None if above is None else _number(f"{where}.holding_above", above),
                     bool(m.get("ends_with_ok", True)))
    except StageConfigError as exc:
        raise StageConfigError(where + str(exc).removeprefix("sense")) from None


def actuators_from_mapping(m: Mapping[str, Any] | None, *,
                           where: str = "actuators") -> dict[str, Actuator]:
    """Every actuator of a table ``{name: {on = ..., off = ...}, ...}``."""
    if not m:
        return {}
    if not isinstance(m, Mapping):
        raise StageConfigError(f"{where} must be a table of actuators, got {m!r}")
    return {str(k): Actuator.from_mapping(str(k), v, where=where) for k, v in m.items()}
