"""The inputs and outputs of a simulated controller, and the commands of each dialect for them.

A :class:`SimIO` holds named outputs (what valves, pumps and lights are wired to) and
named inputs (sensors, read through callables). The simulated dialects switch and read them
with their firmware's own commands:

=============  =====================================  ===========================================
dialect        outputs                                inputs
=============  =====================================  ===========================================
GRBL           ``M7``/``M8``/``M9``: ``mist``,        --
               ``flood``
grblHAL        as GRBL, and ``M62``-``M65 P<n>``:     ``M66 P<n> L0`` (digital ``in<n>``) or
               ``aux<n>``                             ``M66 E<n> L0`` (analog ``adc<n>``) sets
                                                      parameter 5399, read with ``$#=5399``
                                                      (``[PARAM:5399=1]``), and ``|In:`` in the
                                                      status report
Marlin         ``M42 P<pin> S<0-255>``: ``pin<pin>``; ``M3426 C<ch> [G<gain>] [I1]`` reads
               ``M106 P<i> [S<0-255>]`` / ``M107      ``adc<ch>`` (MCP3426, as LumenPnP's vacuum
               P<i>``: ``fan<i>``                     sensors): ``ok V:<n> C:.. G:.. I:..`` then
                                                      ``ok`` (I1: ``32767 - n``)
Smoothieware   switch modules: their ``input_on`` /   ``$S <name>``: ``switch <name> is <0|1>``
               ``input_off`` M-codes: ``<name>``      (no ``ok``)
=============  =====================================  ===========================================

:class:`drivers.sim.world.World` listens to the outputs (vacuum) and provides the inputs
(the vacuum sensor), so the same world serves every dialect.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["SimIO", "grbl_io", "marlin_io", "true_axes"]


class SimIO:
    """Named outputs and inputs of a simulated controller.

    Attributes
    ----------
    outputs : dict name -> float
        Current output values (0 = off; digital on = 1, PWM 0-255).
    inputs : dict name -> callable() -> float
        Sensors; a missing one reads :attr:`default_input`.
    listeners : list of callable(name, value, axes)
        Called when an output changes, with the controller's true axis positions then.
    log : list of (name, value)
        Every output change, in order.
    """

    def __init__(self) -> None:
        self.outputs: dict[str, float] = {}
        self.inputs: dict[str, Callable[[], float]] = {}
        self.listeners: list[Callable[[str, float, Mapping[str, float]], None]] = []
        self.log: list[tuple[str, float]] = []
        self.default_input = 0.0

    def set(self, name: str, value: float, axes: Mapping[str, float]) -> None:
        """Set output ``name``; listeners hear of a change."""
        value = float(value)
        if self.outputs.get(name, 0.0) == value and name in self.outputs:
            return
        self.outputs[name] = value
        self.log.append((name, value))
        for fn in list(self.listeners):
            fn(name, value, axes)

    def get(self, name: str) -> float:
        """The value of output ``name`` (0 when never set)."""
        return self.outputs.get(name, 0.0)

    def read(self, name: str) -> float:
        """The value of input ``name`` (an output of that name reads back its value)."""
        fn = self.inputs.get(name)
        if fn is not None:
            return float(fn())
        return self.outputs.get(name, self.default_input)


# ---------------------------------------------------------------------------- dialects
def true_axes(sim: Any, t: float) -> dict[str, float]:
    """The controller's true axis positions at simulated time ``t``, by letter."""
    return {a: float(v) for a, v in zip(sim.axes, sim._true(t), strict=True)}


#: M-codes of GRBL / grblHAL that act on outputs or inputs.
GRBL_IO_MCODES = (7, 8, 9)
GRBLHAL_IO_MCODES = (62, 63, 64, 65, 66)


def grbl_io(sim: Any, t: float, mcodes: list[float], words: Mapping[str, float]) -> int | None:
    """Apply the I/O M-codes of a GRBL block (after its other checks passed); return a GRBL
    error code or ``None``. ``sim.firmware == "grblhal"`` adds M62-M66."""
    axes = true_axes(sim, t)
    for m in mcodes:
        code = int(m)
        if code == 7:
            sim.io.set("mist", 1.0, axes)
        elif code == 8:
            sim.io.set("flood", 1.0, axes)
        elif code == 9:
            sim.io.set("mist", 0.0, axes)
            sim.io.set("flood", 0.0, axes)
        elif code in (62, 63, 64, 65):
            if "P" not in words:
                return 28  # a required P word is missing
            sim.io.set(f"aux{int(words['P'])}", 1.0 if code in (62, 64) else 0.0, axes)
        elif code == 66:
            if ("P" in words) == ("E" in words):
                return 28
            name = f"in{int(words['P'])}" if "P" in words else f"adc{int(words['E'])}"
            sim.var5399 = sim.io.read(name)
    return None


def marlin_io(sim: Any, t: float, word: str, line: str) -> bool:
    """Handle a Marlin I/O command (``M42``, ``M106``, ``M107``, ``M3426``); True when it was
    one (and has been answered)."""
    if word not in ("M42", "M106", "M107", "M3426"):
        return False
    args = _words(line)
    axes = true_axes(sim, t)
    if word == "M42":
        pin = f"pin{int(args['P'])}" if "P" in args else "led"  # (no P: Marlin's LED_PIN)
        sim.io.set(pin, max(0.0, min(255.0, args.get("S", 0.0))), axes)
    elif word == "M106":
        sim.io.set(f"fan{int(args.get('P', 0))}", max(0.0, min(255.0, args.get("S", 255.0))),
                   axes)
    elif word == "M107":
        sim.io.set(f"fan{int(args.get('P', 0))}", 0.0, axes)
    else:  # M3426: MCP3426 ADC over I2C (LumenPnP's vacuum sensors)
        ch, gain, inv = int(args.get("C", 1)), int(args.get("G", 1)), int(args.get("I", 0))
        if ch not in (1, 2) or gain not in (1, 2, 4, 8):
            sim._emit("Error:MCP342X Bad request", "reply")
        else:
            v = int(round(sim.io.read(f"adc{ch}")))
            v = max(-32768, min(32767, v))
            if inv == 1:
                v = 32767 - v
            sim._emit(f"ok V:{v} C:{ch} G:{gain} I:{1 if inv == 1 else 0}", "reply")
    sim._ok(t)
    return True


def _words(line: str) -> dict[str, float]:
    """The letter words of a G-code line after its command (``M42 P8 S255`` -> P, S)."""
    out: dict[str, float] = {}
    for tok in line.replace("\t", " ").split()[1:]:
        if len(tok) >= 2 and tok[0].isalpha():
            try:
                out[tok[0].upper()] = float(tok[1:])
            except ValueError:
                continue
    return out
