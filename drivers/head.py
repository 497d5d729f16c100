"""The head: its nozzles, their Z and rotation axes, Safe Z and the low zones.

A nozzle's height ``z`` (mm, larger is higher, as in OpenPnP) comes from one controller
axis: ``z = z_sign * axis + z_offset``. Two nozzles on one head are two entries:

* separate Z motors: ``N1`` on ``Z``, ``N2`` on ``C`` (``z_sign = 1`` each);
* one shared motor (LumenPnP's rack between two nozzles): both on ``Z``, ``N2`` with
  ``z_sign = -1``, so that moving ``Z`` one way lowers ``N1`` and the other way ``N2``.

Each nozzle turns on its own rotation axis (LumenPnP: ``A`` and ``B``). Safe Z is a
nozzle height: a head is *safe* when every nozzle is at or above ``safe_z``; on a shared
axis that leaves an interval of the controller axis (:meth:`Head.safe_range`, a single
point for LumenPnP's balance position). Sideways motion below safe Z is allowed only in
a *low zone* (the bottom camera's view) and only for a move declared low; the rule itself
lives in :mod:`drivers.safez`.

>>> head = Head.from_mapping({"safe_z": 45.0, "z_feed": 1500,
...                           "low_zones": [{"name": "bottom_camera",
...                                          "x": [110, 130], "y": [35, 55]}]})
>>> head.nozzle().name, head.nozzle().z_axis
('N1', 'Z')
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from drivers.errors import StageConfigError

__all__ = ["Nozzle", "LowZone", "Head"]


def _letter(where: str, value: Any) -> str:
    if not (isinstance(value, str) and len(value) == 1 and value.isalpha()):
        raise StageConfigError(f"{where} must be one axis letter, got {value!r}")
    letter = value.upper()
    if letter in ("X", "Y", "E"):
        what = "the extruder of a 3D printer" if letter == "E" else "a head axis"
        raise StageConfigError(f"{where} = {value!r}: {letter} is {what}, not a nozzle axis")
    return letter


def _number(where: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if isinstance(value, bool) or not math.isfinite(v) or (positive and v <= 0) \
            or (nonneg and v < 0):
        rel = " > 0" if positive else " >= 0" if nonneg else ""
        raise StageConfigError(f"{where} must be a finite number{rel}, got {value!r}")
    return v


def _pair(where: str, value: Any) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise StageConfigError(f"{where} must be a pair [lo, hi] of numbers, got {value!r}") \
            from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise StageConfigError(f"{where} must be finite with lo < hi, got [{lo!r}, {hi!r}]")
    return lo, hi


def _unknown(where: str, m: Mapping[str, Any], known: Sequence[str]) -> None:
    bad = sorted(set(m) - set(known))
    if bad:
        raise StageConfigError(f"{where}: unknown key(s) {bad}; expected {', '.join(known)}")


@dataclass(frozen=True)
class Nozzle:
    """One nozzle: its name and the controller axes that lift and turn it.

    Attributes
    ----------
    name : str
    z_axis : str
        Controller letter of the axis that lifts it (``Z``).
    z_sign, z_offset : int, float
        ``z = z_sign * axis + z_offset`` (mm; ``z_sign`` is +1 or -1).
    rotation_axis : str or None
        Controller letter of its rotation axis; ``None``: the stage's ``theta_axis``.
    """

    name: str = "N1"
    z_axis: str = "Z"
    z_sign: int = 1
    z_offset: float = 0.0
    rotation_axis: str | None = None

    def __post_init__(self) -> None:
        where = f"head.nozzles[{self.name!r}]"
        if not (isinstance(self.name, str) and self.name.strip()):
            raise StageConfigError(f"head.nozzles: a nozzle needs a name, got {self.name!r}")
        object.__setattr__(self, "z_axis", _letter(f"{where}.z_axis", self.z_axis))
        if self.z_sign not in (1, -1) or isinstance(self.z_sign, bool):
            raise StageConfigError(f"{where}.z_sign must be 1 or -1, got {self.z_sign!r}")
        object.__setattr__(self, "z_offset", _number(f"{where}.z_offset", self.z_offset))
        if self.rotation_axis is not None:
            r = _letter(f"{where}.rotation_axis", self.rotation_axis)
            if r == self.z_axis:
                raise StageConfigError(f"{where}: rotation_axis and z_axis are both {r}")
            object.__setattr__(self, "rotation_axis", r)

    def z_of(self, axis_value: float) -> float:
        """The nozzle's height (mm) at controller axis value ``axis_value``."""
        return self.z_sign * axis_value + self.z_offset

    def axis_of(self, z: float) -> float:
        """The controller axis value that puts the nozzle at height ``z``."""
        return (z - self.z_offset) * self.z_sign

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any], index: int = 0) -> Nozzle:
        """From a TOML-style table (``name``, ``z_axis``, ``z_sign``, ``z_offset``,
        ``rotation_axis``)."""
        if isinstance(m, Nozzle):
            return m
        if not isinstance(m, Mapping):
            raise StageConfigError(f"head.nozzles[{index}] must be a table, got {m!r}")
        _unknown(f"head.nozzles[{index}]", m,
                 ("name", "z_axis", "z_sign", "z_offset", "rotation_axis"))
        return cls(**{"name": f"N{index + 1}", **dict(m)})


@dataclass(frozen=True)
class LowZone:
    """A box in x, y (stage mm) where a nozzle may move sideways below safe Z when the move
    is declared low (the bottom camera's view, where nothing stands)."""

    name: str
    x: tuple[float, float]
    y: tuple[float, float]

    def __post_init__(self) -> None:
        where = f"head.low_zones[{self.name!r}]"
        object.__setattr__(self, "x", _pair(f"{where}.x", self.x))
        object.__setattr__(self, "y", _pair(f"{where}.y", self.y))

    def contains(self, x: float, y: float) -> bool:
        """True when (x, y) lies inside the zone (edges included)."""
        return self.x[0] <= x <= self.x[1] and self.y[0] <= y <= self.y[1]

    def __str__(self) -> str:
        return (f"{self.name} (x [{self.x[0]:g}, {self.x[1]:g}], "
                f"y [{self.y[0]:g}, {self.y[1]:g}])")


@dataclass(frozen=True)
class Head:
    """The nozzles of a head, Safe Z, the low zones and how Z moves.

    Attributes
    ----------
    safe_z : float
        Nozzle height (mm) at or above which the head may move sideways anywhere.
    nozzles : tuple of Nozzle
        The first is the active one until :meth:`drivers.base.SerialStage.select_nozzle`.
    low_zones : tuple of LowZone
        Where a move declared low may go sideways below safe Z.
    z_feed : float or None
        Feed (mm/min) of Z moves; ``None``: the stage's default feed.
    z_settle_s : float
        Settle time after a move that ends with Z (wall seconds), instead of the stage's
        ``settle_s``.
    """

    safe_z: float
    nozzles: tuple[Nozzle, ...] = (Nozzle(),)
    low_zones: tuple[LowZone, ...] = field(default=())
    z_feed: float | None = None
    z_settle_s: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "safe_z", _number("head.safe_z", self.safe_z))
        nozzles = tuple(self.nozzles)
        if not nozzles:
            raise StageConfigError("head.nozzles: a head needs at least one nozzle")
        names = [n.name for n in nozzles]
        if len(set(names)) != len(names):
            raise StageConfigError(f"head.nozzles: two nozzles share a name in {names}")
        zs = {n.z_axis for n in nozzles}
        rots = {n.rotation_axis for n in nozzles} - {None}
        if zs & rots:
            raise StageConfigError(
                f"head.nozzles: axis {sorted(zs & rots)} is both a Z and a rotation axis")
        object.__setattr__(self, "nozzles", nozzles)
        zones = tuple(self.low_zones)
        if len({z.name for z in zones}) != len(zones):
            raise StageConfigError("head.low_zones: two zones share a name")
        object.__setattr__(self, "low_zones", zones)
        if self.z_feed is not None:
            object.__setattr__(self, "z_feed", _number("head.z_feed", self.z_feed,
                                                       positive=True))
        object.__setattr__(self, "z_settle_s",
                           _number("head.z_settle_s", self.z_settle_s, nonneg=True))
        for letter in zs:
            self.safe_range(letter)  # (raises when no height is safe for every nozzle)

    # ------------------------------------------------------------------ queries
    def nozzle(self, name: str | None = None) -> Nozzle:
        """The nozzle called ``name`` (``None``: the first)."""
        if name is None:
            return self.nozzles[0]
        for n in self.nozzles:
            if n.name == name:
                return n
        raise StageConfigError(f"no nozzle {name!r} on this head; nozzles: "
                               f"{', '.join(n.name for n in self.nozzles)}")

    @property
    def z_axes(self) -> tuple[str, ...]:
        """The controller letters that lift nozzles, in nozzle order, each once."""
        return tuple(dict.fromkeys(n.z_axis for n in self.nozzles))

    def on_axis(self, letter: str) -> tuple[Nozzle, ...]:
        """The nozzles lifted by controller axis ``letter``."""
        return tuple(n for n in self.nozzles if n.z_axis == letter)

    def safe_range(self, letter: str) -> tuple[float, float]:
        """The values of controller axis ``letter`` that keep every nozzle on it at or above
        ``safe_z`` (``-inf`` / ``inf`` where unbounded).

        Raises
        ------
        StageConfigError
            No value does (the nozzles' offsets leave no common safe height).
        """
        lo, hi = -math.inf, math.inf
        for n in self.on_axis(letter):
            bound = n.axis_of(self.safe_z)
            if n.z_sign > 0:
                lo = max(lo, bound)
            else:
                hi = min(hi, bound)
        if lo > hi + 1e-9:
            raise StageConfigError(
                f"head: no position of axis {letter} keeps every nozzle on it "
                f"({', '.join(n.name for n in self.on_axis(letter))}) at or above "
                f"safe_z = {self.safe_z:g}: check z_sign and z_offset")
        return lo, hi

    def zone_of(self, x: float, y: float) -> LowZone | None:
        """The first low zone containing (x, y), or ``None``."""
        return next((z for z in self.low_zones if z.contains(x, y)), None)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_mapping(cls, m: Mapping[str, Any] | Head) -> Head:
        """From a TOML-style table::

            safe_z = 45.0            # mm, nozzle height
            z_feed = 1500.0          # mm/min
            z_settle_s = 0.05
            [[nozzles]]              # default: one nozzle N1 on Z
            name = "N1"
            z_axis = "Z"
            rotation_axis = "A"
            [[low_zones]]
            name = "bottom_camera"
            x = [110, 130]
            y = [35, 55]
        """
        if isinstance(m, Head):
            return m
        if not isinstance(m, Mapping):
            raise StageConfigError(f"head must be a table, got {m!r}")
        _unknown("head", m, ("safe_z", "nozzles", "low_zones", "z_feed", "z_settle_s"))
        if "safe_z" not in m:
            raise StageConfigError("head: missing key 'safe_z' (the nozzle height in mm at "
                                   "or above which the head may move sideways)")
        kw = dict(m)
        raw_nozzles = kw.pop("nozzles", None)
        if raw_nozzles is not None:
            if isinstance(raw_nozzles, Mapping | str) or not isinstance(raw_nozzles, Sequence):
                raise StageConfigError(f"head.nozzles must be a list of tables, got "
                                       f"{raw_nozzles!r}")
            kw["nozzles"] = tuple(Nozzle.from_mapping(n, i) for i, n in enumerate(raw_nozzles))
        zones = []
        for i, z in enumerate(kw.pop("low_zones", ()) or ()):
            if isinstance(z, LowZone):
                zones.append(z)
                continue
            if not isinstance(z, Mapping):
                raise StageConfigError(f"head.low_zones[{i}] must be a table, got {z!r}")
            _unknown(f"head.low_zones[{i}]", z, ("name", "x", "y"))
            for key in ("x", "y"):
                if key not in z:
                    raise StageConfigError(f"head.low_zones[{i}]: missing key {key!r}")
            zones.append(LowZone(str(z.get("name", f"zone{i + 1}")), z["x"], z["y"]))
        kw["low_zones"] = tuple(zones)
        return cls(**kw)
