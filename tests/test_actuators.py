"""Actuators as G-code templates (drivers.actuators) and the stage sending them."""

from __future__ import annotations

import pytest

import drivers.sim as dsim
from drivers.actuators import Actuator, actuators_from_mapping
from drivers.errors import ProtocolError, StageConfigError
from drivers.grbl import GrblStage

LUMEN_VALVE = {"on": "M42 P{pin} S255", "off": "M42 P{pin} S0", "pin": 8, "dwell_s": 0.1,
               "channel": 1,
               "sense": {"read": "M3426 C{channel} G4 I1",
                         "pattern": r"^ok V:(?P<value>-?\d+)", "holding_above": 20000}}


def test_templates_render_with_their_values() -> None:
    m = {k: v for k, v in LUMEN_VALVE.items() if k not in ("sense", "channel")}
    act = Actuator.from_mapping("vacuum", m, where="stage.actuators")
    assert act.lines(True) == ("M42 P8 S255",)
    assert act.lines("off") == ("M42 P8 S0",)
    assert act.dwell_s == 0.1
    with pytest.raises(StageConfigError, match="no state 'blow'"):
        act.lines("blow")


def test_a_template_without_its_value_is_a_config_error_naming_the_key() -> None:
    with pytest.raises(StageConfigError,
                       match=r"stage.actuators.vacuum.on: the template 'M42 P\{pin\} S255' "
                             r"needs the value 'pin': set stage.actuators.vacuum.pin"):
        Actuator.from_mapping("vacuum", {"on": "M42 P{pin} S255", "off": "M42 P{pin} S0"},
                              where="stage.actuators")


def test_a_sense_without_its_value_is_a_config_error_naming_the_key() -> None:
    m = {**LUMEN_VALVE, "sense": {**LUMEN_VALVE["sense"], "read": "M3426 C{chan}"}}
    with pytest.raises(StageConfigError, match=r"actuators.vacuum.sense.read: .* needs the "
                                               r"value 'chan'"):
        actuators_from_mapping({"vacuum": m})


@pytest.mark.parametrize(("change", "message"), [
    ({"on": "M106 P0; MOS1"}, r"actuators.pump.on: 'M106 P0; MOS1' cannot be sent.*comment"),
    ({"on": ""}, r"actuators.pump.on: '' cannot be sent"),
    ({"on": 42}, r"actuators.pump.on must be a G-code line or a list of lines"),
    ({"dwell_s": -1}, r"actuators.pump.dwell_s must be a finite number >= 0"),
    ({"sense": {"read": "M105", "pattern": "T:(\\d+)", "holding_below": 1}},
     r"actuators.pump.sense.pattern .* needs a group named value"),
    ({"sense": {"read": "M105", "pattern": "T:(?P<value>\\d+)"}},
     r"actuators.pump.sense: set exactly one of holding_below and holding_above"),
    ({"sense": {"read": "M105", "pattern": "T:(?P<value>\\d+)", "holding_below": 1,
                "holding": 2}}, r"actuators.pump.sense: unknown key\(s\) \['holding'\]"),
])
def test_bad_actuator_tables_name_the_key(change: dict, message: str) -> None:
    m = {"on": "M106 P0 S255", "off": "M107 P0", **change}
    with pytest.raises(StageConfigError, match=message):
        actuators_from_mapping({"pump": m})


def test_a_sense_reading_means_holding_on_the_configured_side() -> None:
    sense = actuators_from_mapping({"v": LUMEN_VALVE})["v"].sense
    assert sense is not None
    r = sense.reading(["ok V:25000 C:1 G:4 I:1", "ok"], "vacuum")
    assert (r.value, r.holding) == (25000.0, True)
    assert not sense.reading(["ok V:16400 C:1 G:4 I:1"], "vacuum").holding
    with pytest.raises(ProtocolError, match=r"no value matching .* in the reply to "
                                            r"'M3426 C1 G4 I1'"):
        sense.reading(["ok"], "vacuum")


def test_actuate_waits_for_the_move_then_sends_the_state_lines() -> None:
    sim = dsim.SimController(time_scale=0.02, axes="XYZA", homing=False)
    dsim.register("act-grbl", sim)
    try:
        with GrblStage("sim://act-grbl", limits={"x": (0, 50), "y": (0, 50)},
                       time_scale=0.02, banner_timeout_s=0.05,
                       actuators={"vacuum": {"on": "M8", "off": "M9"}}) as stage:
            stage.move_to(30.0, 0.0, wait=False)
            stage.actuate("vacuum", True)
            assert sim.reported_position[:2] == pytest.approx((30.0, 0.0))  # arrived first
            assert sim.received_lines[-1] == "M8"
            stage.actuate("vacuum", False)
            assert sim.received_lines[-1] == "M9"
            assert stage.actuator_states == {"vacuum": "off"}
            with pytest.raises(StageConfigError, match="no actuator 'pump'; configured: "
                                                       "vacuum"):
                stage.actuate("pump")
            with pytest.raises(StageConfigError, match="has no sense"):
                stage.read_sensor("vacuum")
    finally:
        dsim.unregister("act-grbl")
