"""Controller profiles as data: the driver family, dialect, axis letters, actuator templates
and sensible defaults — each with the reason it is what it is.

A profile is what a machine's firmware brings; a cell configuration adds the machine's own
numbers (port, limits, heights, pins) on top::

    from drivers.profiles import get_profile
    p = get_profile("lumenpnp")
    with p.open_stage("/dev/ttyACM0", limits={...}, head={"safe_z": 31.0, ...}) as stage:
        stage.actuate("vacuum", True)

:meth:`Profile.stage_options` merges the configuration over the defaults (an actuator
table given by the configuration updates the profile's one key by key, so ``{"pump_fan":
2}`` alone moves the pump to another output) and returns the keyword options of
:func:`drivers.open_stage`. :meth:`Profile.simulator` builds the simulated controller that
speaks the profile's dialect, and :meth:`Profile.world_options` tells a
:class:`drivers.sim.world.World` which outputs are its vacuum and which input its sensor.

The firmware facts behind each profile (reply formats, where they come from) are in
:attr:`Profile.notes`.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from drivers.errors import StageConfigError

__all__ = ["Default", "Profile", "PROFILES", "get_profile"]


@dataclass(frozen=True)
class Default:
    """A default value and why it is that."""

    value: Any
    reason: str


@dataclass(frozen=True)
class Profile:
    """One firmware family as a machine runs it.

    Attributes
    ----------
    name, title : str
    driver : {"grbl", "gcode"}
        The :func:`drivers.open_stage` driver.
    axes : str
        The controller's axis letters, in report order (``XYZA``, ``XYZAB``).
    options : mapping key -> Default
        Driver options (``dialect``, ``theta_axis``, ``baudrate``, timeouts, ...).
    limits : mapping key -> Default
        Limits the firmware or the machine's stock build implies (the configuration gives
        the rest).
    head : mapping key -> Default
        The head: nozzles with their axis letters, ``z_feed``, ``z_settle_s``.
    actuators : mapping name -> mapping key -> Default
        Actuator tables (:mod:`drivers.actuators`): templates and their values.
    sim : mapping
        Keyword options of the simulated controller (``kind``: ``grbl``, ``marlin`` or
        ``smoothie``) and of the world (``world``: vacuum outputs, sensor input, levels).
    notes : tuple of str
        What the profile relies on in the firmware, and where that comes from.
    """

    name: str
    title: str
    driver: str
    axes: str
    options: Mapping[str, Default]
    limits: Mapping[str, Default]
    head: Mapping[str, Default]
    actuators: Mapping[str, Mapping[str, Default]]
    sim: Mapping[str, Any] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    # ------------------------------------------------------------------ values
    @staticmethod
    def _values(table: Mapping[str, Default]) -> dict[str, Any]:
        return {k: copy.deepcopy(d.value) for k, d in table.items()}

    def defaults(self) -> dict[str, Any]:
        """Every default as plain data: ``{"options": .., "limits": .., "head": ..,
        "actuators": {name: {..}}}``."""
        return {"options": self._values(self.options), "limits": self._values(self.limits),
                "head": self._values(self.head),
                "actuators": {n: self._values(t) for n, t in self.actuators.items()}}

    def reasons(self) -> list[tuple[str, Any, str]]:
        """``(key, value, reason)`` for every default, keys dotted as in a configuration
        (``head.z_feed``, ``actuators.vacuum.on``): the comments of a profile file."""
        out = [(f"options.{k}", d.value, d.reason) for k, d in self.options.items()]
        out += [(f"limits.{k}", d.value, d.reason) for k, d in self.limits.items()]
        out += [(f"head.{k}", d.value, d.reason) for k, d in self.head.items()]
        for n, t in self.actuators.items():
            out += [(f"actuators.{n}.{k}", d.value, d.reason) for k, d in t.items()]
        return out

    def stage_options(self, *, limits: Mapping[str, Any],
                      head: Mapping[str, Any] | None = None,
                      actuators: Mapping[str, Mapping[str, Any]] | None = None,
                      **options: Any) -> dict[str, Any]:
        """The keyword options of :func:`drivers.open_stage` for this profile with the
        configuration's ``limits``, ``head``, ``actuators`` and driver ``options`` on top.

        ``limits`` and ``head`` update the profile's tables key by key; an actuator given
        updates the profile's actuator of that name key by key (its ``sense`` table too);
        ``None`` as an actuator's table removes it.
        """
        d = self.defaults()
        opts = {**d["options"], **options}
        opts["limits"] = {**d["limits"], **dict(limits)}
        h = {**d["head"], **dict(head or {})}
        if head is not None or h:
            opts["head"] = h
        acts: dict[str, Any] = d["actuators"]
        for name, table in (actuators or {}).items():
            if table is None:
                acts.pop(name, None)
                continue
            if not isinstance(table, Mapping):
                raise StageConfigError(f"actuators.{name} must be a table, got {table!r}")
            merged = {**acts.get(name, {}), **dict(table)}
            if isinstance(acts.get(name, {}).get("sense"), Mapping) and \
                    isinstance(table.get("sense"), Mapping):
                merged["sense"] = {**acts[name]["sense"], **dict(table["sense"])}
            acts[name] = merged
        if acts:
            opts["actuators"] = acts
        if "head" in opts and "safe_z" not in opts["head"]:
            raise StageConfigError(f"profile {self.name!r}: head.safe_z is machine-specific "
                                   "and has no default: set it (mm, the nozzle height at "
                                   "or above which the head may move sideways)")
        return opts

    def open_stage(self, url: str, **config: Any) -> Any:
        """Open a stage on ``url`` with :meth:`stage_options` (``limits`` required)."""
        from drivers import open_stage

        return open_stage(self.driver, url, **self.stage_options(**config))

    # ------------------------------------------------------------------ simulation
    def simulator(self, **kw: Any) -> Any:
        """A simulated controller speaking this profile's dialect (``kw`` override the
        profile's simulator options: ``time_scale``, ``travel``, ``home``, ``faults``...)."""
        opts = {k: copy.deepcopy(v) for k, v in self.sim.items() if k not in ("kind", "world")}
        opts.update(kw)
        kind = self.sim.get("kind", "grbl")
        if kind == "marlin":
            from drivers.sim.marlin import MarlinSim

            return MarlinSim(**opts)
        if kind == "smoothie":
            from drivers.sim.smoothie import SmoothieSim

            return SmoothieSim(**opts)
        from drivers.sim.controller import SimController

        return SimController(**opts)

    def world_options(self) -> dict[str, Any]:
        """Keyword options of :class:`drivers.sim.world.World` that wire it to this profile's
        outputs and sensor input (``vacuum_outputs``, ``sensor_input``, ``sensor_levels``,
        ``z_axis``, ``z_sign``, ``z_offset``, ``rotation_axis``)."""
        return copy.deepcopy(dict(self.sim.get("world", {})))


def _d(value: Any, reason: str) -> Default:
    return Default(value, reason)


_GRBLHAL = Profile(
    name="grblhal-xyza",
    title="grblHAL with a 4th axis (XYZA): nozzle on Z, rotation on A",
    driver="grbl",
    axes="XYZA",
    options={
        "theta_axis": _d("A", "grblHAL's 4th axis; status reports list X,Y,Z,A in that order"),
        "baudrate": _d(115200, "grblHAL's UART default (USB CDC boards ignore it)"),
        "settle_s": _d(0.05, "steppers stop at the end of a move; a short wait lets the "
                             "frame ring down before a camera looks"),
        "unlock_on_open": _d(False, "with homing enabled grblHAL starts in alarm; home "
                                    "(stage.home) rather than unlock blindly"),
        "status_timeout_s": _d(0.5, "grblHAL answers '?' within a few ms; 0.5 s means the "
                                    "link is gone"),
    },
    limits={
        "theta": _d([-360.0, 360.0], "A in degrees; one turn each way is enough to "
                                     "calibrate the rotation axis"),
    },
    head={
        "nozzles": _d([{"name": "N1", "z_axis": "Z", "rotation_axis": "A"}],
                      "one nozzle: Z lifts it (height = Z), A turns it"),
        "z_feed": _d(1500.0, "Z moves are short and carry the part: slower than X/Y"),
        "z_settle_s": _d(0.05, "the nozzle's spring settles after touching down"),
    },
    actuators={
        "vacuum": {
            "on": _d("M64 P{valve_port}", "M64/M65 switch an aux output at once; M62/M63 "
                                          "would wait for the next motion, and the driver "
                                          "switches after the motion has ended"),
            "off": _d("M65 P{valve_port}", "the same output off"),
            "valve_port": _d(0, "aux output 0 drives the vacuum valve (check $PINS)"),
            "dwell_s": _d(0.2, "vacuum builds up in the nozzle and hose"),
            "sense": _d({"read": ["M66 P{sense_port} L0", "$#=5399"],
                         "pattern": r"^\[PARAM:5399=(?P<value>-?[\d.]+)\]",
                         "holding_above": 0.5},
                        "a vacuum switch on aux input 0: M66 L0 reads it at once into "
                        "parameter #5399, $#=5399 prints [PARAM:5399=1] (NGC parameters are "
                        "on in grblHAL's default build)"),
            "sense_port": _d(0, "aux input 0 carries the vacuum switch"),
        },
        "pump": {
            "on": _d("M8", "the pump on the flood-coolant relay (M8/M9), as most CNC "
                           "boards wire it"),
            "off": _d("M9", "M9 switches flood and mist off"),
            "dwell_s": _d(0.5, "a diaphragm pump needs a moment to pull vacuum"),
        },
        "blow_off": {
            "on": _d("M64 P{blow_port}", "a short puff releases the part"),
            "off": _d("M65 P{blow_port}", ""),
            "blow_port": _d(1, "aux output 1 drives the blow-off valve"),
            "dwell_s": _d(0.1, "a puff of 0.1 s is enough for a slide"),
        },
    },
    sim={"kind": "grbl", "firmware": "grblhal", "axes": "XYZA", "sticky_errors": True,
         "world": {"vacuum_outputs": ["aux0", "flood"], "sensor_input": "in0",
                   "sensor_levels": [1.0, 0.0], "z_axis": "Z", "rotation_axis": "A"}},
    notes=(
        "banner 'GrblHAL 1.1f ['$' or '$HELP' for help]'; $I lists [AXS:4:XYZA]",
        "status report <Idle|MPos:x,y,z,a|Bf:..|FS:..|Pn:..|WCO:..|Ov:..|A:F> "
        "(grblHAL core report.c): four coordinates, A:F while the flood output is on",
        "M62-M65 P<n>: digital aux outputs (M62/M63 synchronized with motion, M64/M65 "
        "immediate); M66 P<n>|E<n> L0 reads a digital|analog input into #5399 and adds "
        "|In:<v> to the status report; $#=5399 prints [PARAM:5399=<v>]",
        "at its default compatibility level grblHAL repeats an error until an empty line",
    ),
)

_LUMEN_Z_BALANCE = 31.5
_LUMENPNP = Profile(
    name="lumenpnp",
    title="LumenPnP (Opulo) on Marlin 2: two nozzles on one Z, rotations on A and B",
    driver="gcode",
    axes="XYZAB",
    options={
        "dialect": _d({"base": "marlin", "position_query": "M114"},
                      "M114 answers 'X:.. Y:.. Z:.. A:.. B:.. Count X:..' (Marlin "
                      "report_logical_position: every axis by its AXISn_NAME; EXTRUDERS 0 "
                      "prints no E)"),
        "theta_axis": _d("A", "AXIS4_NAME 'A' (AXIS4_ROTATES): the left nozzle's rotation"),
        "baudrate": _d(250000, "BAUDRATE 250000 in Opulo's Lumen_REV4 Configuration.h (the "
                               "STM32 USB CDC ignores it)"),
        "settle_s": _d(0.1, "the gantry of a belt machine rings a little after a move"),
        "tolerance_mm": _d(0.011, "M114 prints 2 decimals: a read-back is within 0.005 mm "
                                  "of the target, plus a step (320 steps/mm)"),
        "max_rate_mm_min": _d(30000.0, "DEFAULT_MAX_FEEDRATE 500 mm/s X/Y: used only to "
                                       "bound the wait for M400"),
        "accel_mm_s2": _d(2000.0, "DEFAULT_MAX_ACCELERATION 2000 mm/s² X/Y/Z"),
        "home_timeout_s": _d(90.0, "sensorless homing of X, Y then Z takes up to a minute"),
    },
    limits={
        "x": _d([0.0, 433.0], "X_BED_SIZE 433 (Lumen_REV4 Configuration.h)"),
        "y": _d([0.0, 487.0], "Y_BED_SIZE 487"),
        "z": _d([0.0, 2 * _LUMEN_Z_BALANCE], "a nozzle's height above its lowest point: "
                                             "Z travels 0..63 (Z_MAX_POS 63); the nozzle "
                                             "Z lowers is down at 0 while the other is up"),
        "theta": _d([-360.0, 360.0], "A and B rotate (degrees): one turn each way"),
        "max_feed": _d(12000.0, "OpenPnP's LumenPnP machine.xml drives X and Y at 200 mm/s "
                                "(feedrate-per-second 200)"),
    },
    head={
        "nozzles": _d([{"name": "N1", "z_axis": "Z", "z_sign": -1,
                        "z_offset": 2 * _LUMEN_Z_BALANCE, "rotation_axis": "A"},
                       {"name": "N2", "z_axis": "Z", "z_sign": 1, "z_offset": 0.0,
                        "rotation_axis": "B"}],
                      "one Z motor between two nozzles: both are up at the balance point Z "
                      "31.5 (the middle of Z's 63 mm; OpenPnP's LumenPnP config puts the "
                      "safe zone there), Z up lowers N1, Z down lowers N2 (if yours is the "
                      "other way round, swap the z_sign values); A turns N1, B turns N2"),
        "safe_z": _d(_LUMEN_Z_BALANCE - 0.5, "both nozzles at least this high: Z within "
                                             "0.5 mm of the balance point"),
        "z_feed": _d(3000.0, "the nozzle carriage is light; 50 mm/s"),
        "z_settle_s": _d(0.05, "the nozzle's spring settles after touching down"),
    },
    actuators={
        "vacuum": {
            "on": _d("M106 P{pump_fan} S255", "the left nozzle's pump on MOS1, which Marlin "
                                              "drives as fan 0 (Opulo actuator check)"),
            "off": _d("M107 P{pump_fan}", ""),
            "pump_fan": _d(0, "MOS1 = fan 0: the left nozzle's pump (MOS3 = fan 2: right)"),
            "dwell_s": _d(0.3, "the pump pulls vacuum in the hose before the part holds"),
            "sense": _d({"read": "M3426 G{sense_gain} C{sense_channel} I1 A{sense_address}",
                         "pattern": r"^ok V:(?P<value>-?\d+)",
                         "holding_above": 17767},
                        "M3426 reads the MCP3426 ADC of the vacuum sensor: 'ok V:<n> C:1 "
                        "G:4 I:1', then 'ok' (Marlin M3426.cpp); I1 inverts it (32767 - n) "
                        "so that vacuum reads higher. The level is machine-specific: read "
                        "it open and covered, and set the middle"),
            "sense_gain": _d(4, "G4 without the interposer board, G2 with it (Opulo docs)"),
            "sense_channel": _d(1, "C1: the left nozzle's sensor (C2: right)"),
            "sense_address": _d(110, "A110: the sensor's I2C address on current Opulo "
                                     "firmware (try 0-7 if it does not answer)"),
        },
        "blow_off": {
            "on": _d("M106 P{blow_fan} S255", "the blow-off valve on MOS2 = fan 1"),
            "off": _d("M107 P{blow_fan}", ""),
            "blow_fan": _d(1, "MOS2 = fan 1 (MOS4 = fan 3: right nozzle)"),
            "dwell_s": _d(0.1, "a puff releases the part"),
        },
    },
    sim={"kind": "marlin", "axes": "XYZAB", "home": {"Z": _LUMEN_Z_BALANCE},
         "travel": {"X": (0.0, 433.0), "Y": (0.0, 487.0), "Z": (0.0, 63.0)},
         "world": {"vacuum_outputs": ["fan0"], "sensor_input": "adc1",
                   "sensor_levels": [13767.0, 16000.0], "z_axis": "Z", "z_sign": -1,
                   "z_offset": 2 * _LUMEN_Z_BALANCE, "rotation_axis": "A"}},
    notes=(
        "Opulo Lumen_REV4 (MarlinFirmware/Configurations): X/Y/Z plus I/J/K named A, B, C "
        "(AXISn_NAME, AXISn_ROTATES), EXTRUDERS 0, BAUDRATE 250000, EMERGENCY_PARSER off",
        "M114 prints 'X:0.00 Y:0.00 Z:31.50 A:0.00 B:0.00 C:0.00 Count X:0 Y:0 Z:..' "
        "(2 decimals, the extra axes by their names, step counts after 'Count')",
        "Opulo's actuator check: pump M106/M107 (MOS1), blow-off valve M106 P1 S255 / M107 P1 "
        "(MOS2); vacuum sensor M3426 G4 C1 I1 A110 (older machines read it with M260/M261 "
        "I2C, reply 'echo:i2c-reply: from:104 bytes:2 data:<n>')",
        "M3426 answers 'ok V:<n> C:<c> G:<g> I:<i>' and then Marlin's own 'ok' (it ends with "
        "break, not return, in gcode.cpp): the driver takes both",
    ),
)

_MARLIN_VALVE = Profile(
    name="marlin-valve",
    title="Marlin 2 pick-and-place with extra axes: pump on M106/M107, valve on an M42 pin",
    driver="gcode",
    axes="XYZA",
    options={
        "dialect": _d({"base": "marlin"}, "M114 lists the extra axes by their AXISn_NAME"),
        "theta_axis": _d("A", "AXIS4_NAME 'A' with AXIS4_ROTATES: the nozzle's rotation"),
        "baudrate": _d(250000, "Marlin's common BAUDRATE"),
        "settle_s": _d(0.1, "a belt gantry rings a little after a move"),
        "tolerance_mm": _d(0.01, "M114 prints 2 decimals"),
    },
    limits={"theta": _d([-360.0, 360.0], "one turn each way")},
    head={
        "nozzles": _d([{"name": "N1", "z_axis": "Z", "rotation_axis": "A"}],
                      "one nozzle: Z lifts it, A turns it"),
        "z_feed": _d(1200.0, "Z is often a lead screw: slower than X/Y"),
        "z_settle_s": _d(0.05, "the nozzle's spring settles after touching down"),
    },
    actuators={
        "vacuum": {
            "on": _d("M42 P{valve_pin} S255", "M42 sets a pin at once (not synchronised "
                                              "with motion: the driver waits for M400 "
                                              "first)"),
            "off": _d("M42 P{valve_pin} S0", ""),
            "valve_pin": _d(8, "a free MOSFET pin of the board: set yours (M42 refuses a "
                               "protected pin)"),
            "dwell_s": _d(0.25, "the valve opens and vacuum builds up"),
        },
        "pump": {
            "on": _d("M106 P{pump_fan} S255", "the pump on a fan output, full speed"),
            "off": _d("M107 P{pump_fan}", ""),
            "pump_fan": _d(0, "fan 0"),
            "dwell_s": _d(0.5, "a diaphragm pump needs a moment"),
        },
    },
    sim={"kind": "marlin", "axes": "XYZA",
         "world": {"vacuum_outputs": ["pin8", "fan0"], "sensor_input": "adc1",
                   "z_axis": "Z", "rotation_axis": "A"}},
    notes=("Marlin 2.1: G1, M400 (answered when motion has ended), M114, M42 P<pin> S<0-255>, "
           "M106 P<fan> S<0-255>, M107 P<fan>",),
)

_SMOOTHIE = Profile(
    name="smoothieware-a",
    title="Smoothieware with an A axis: valves and pump on switch modules",
    driver="gcode",
    axes="XYZA",
    options={
        "dialect": _d({"base": "smoothieware", "position_query": "M114.2"},
                      "plain M114 prints 'ok C: X:.. Y:.. Z:..' without A; M114.2 adds the "
                      "A axis ('ok MCS: X:.. Y:.. Z:.. A:..', Robot::print_position) in "
                      "machine coordinates: keep G54 and G92 at zero"),
        "theta_axis": _d("A", "a firmware built with 4 axes (make AXIS=4) names it A"),
        "baudrate": _d(115200, "Smoothieboard's UART default (USB ignores it)"),
        "banner_timeout_s": _d(0.5, "USB does not reset a Smoothieboard: no banner comes"),
        "settle_s": _d(0.05, "steppers stop at the end of a move"),
        "tolerance_mm": _d(0.005, "M114.2 prints 4 decimals; steps of 1/80 mm and less"),
    },
    limits={"theta": _d([-360.0, 360.0], "one turn each way")},
    head={
        "nozzles": _d([{"name": "N1", "z_axis": "Z", "rotation_axis": "A"}],
                      "one nozzle: Z lifts it, A turns it"),
        "z_feed": _d(1500.0, "Z moves are short and carry the part"),
        "z_settle_s": _d(0.05, "the nozzle's spring settles after touching down"),
    },
    actuators={
        "vacuum": {
            "on": _d("M800", "switch.vacuum.input_on_command M800 in the Smoothie config "
                             "(output_pin: the valve)"),
            "off": _d("M801", "switch.vacuum.input_off_command M801"),
            "dwell_s": _d(0.25, "the valve opens and vacuum builds up"),
            "sense": _d({"read": "$S vacsense",
                         "pattern": r"^switch vacsense is (?P<value>[01])",
                         "holding_above": 0.5, "ends_with_ok": False},
                        "switch.vacsense.input_pin on the vacuum switch (input_pin_behavior "
                        "momentary); '$S vacsense' prints 'switch vacsense is 1' and no ok "
                        "(SimpleShell::switch_command)"),
        },
        "pump": {
            "on": _d("M802", "switch.pump.input_on_command M802"),
            "off": _d("M803", "switch.pump.input_off_command M803"),
            "dwell_s": _d(0.5, "a diaphragm pump needs a moment"),
        },
        "blow_off": {
            "on": _d("M804", "switch.blowoff.input_on_command M804"),
            "off": _d("M805", "switch.blowoff.input_off_command M805"),
            "dwell_s": _d(0.1, "a puff releases the part"),
        },
    },
    sim={"kind": "smoothie", "axes": "XYZA",
         "switches": {"vacuum": ("M800", "M801"), "pump": ("M802", "M803"),
                      "blowoff": ("M804", "M805")},
         "world": {"vacuum_outputs": ["vacuum", "pump"], "sensor_input": "vacsense",
                   "sensor_levels": [1.0, 0.0], "z_axis": "Z", "rotation_axis": "A"}},
    notes=(
        "boot banner 'Smoothie Running @120MHz' (main.cpp), one 'ok' per line",
        "an error prints 'Error: ...' and 'Entering Alarm/Halt state'; then every command "
        "gets '!!' until M999 (GcodeDispatch.cpp)",
        "switch modules act on their input_on/off_command M-codes (Switch.cpp); "
        "'$S <name>' prints 'switch <name> is <0|1>' without 'ok'",
    ),
)

#: Every profile by name.
PROFILES: dict[str, Profile] = {p.name: p for p in (_GRBLHAL, _LUMENPNP, _MARLIN_VALVE,
                                                      _SMOOTHIE)}


def get_profile(name: str) -> Profile:
    """The profile called ``name``; a :class:`StageConfigError` lists the known ones."""
    try:
        return PROFILES[name]
    except KeyError:
        raise StageConfigError(f"unknown controller profile {name!r}; profiles: "
                               f"{', '.join(sorted(PROFILES))}") from None
