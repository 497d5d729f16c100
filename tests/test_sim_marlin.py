"""The Marlin simulator on its own: its command queue, stops, line numbers, reports.

Driven byte by byte on a manual clock (simulated seconds), so every timing is exact.
"""

from __future__ import annotations

from collections.abc import Iterable

import pytest

from drivers.errors import StageConfigError
from drivers.firmware import FirmwareInfo, parse_m115, parse_m211
from drivers.gcode_link import checksum, numbered_line
from drivers.sim import Faults
from drivers.sim.marlin import MarlinSim


class ManualClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def marlin(clock: ManualClock, **kw: object) -> MarlinSim:
    sim = MarlinSim(clock=clock, **kw)  # type: ignore[arg-type]
    sim.connect()
    sim.host_read(1 << 16, 0.0)  # banner
    return sim


def talk(sim: MarlinSim, *lines: str) -> list[str]:
    """Send lines; return the lines answered so far."""
    for line in lines:
        sim.host_write(line.encode("ascii") + b"\n")
    return replies(sim)


def replies(sim: MarlinSim) -> list[str]:
    out = sim.host_read(1 << 16, 0.0).decode("ascii", "replace")
    return [ln for ln in out.split("\r\n") if ln]


def at(clock: ManualClock, sim: MarlinSim, t: float) -> list[str]:
    clock.t = t
    return replies(sim)


def oks(lines: Iterable[str]) -> int:
    return sum(1 for ln in lines if ln == "ok")


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


def moving(clock: ManualClock, sim: MarlinSim) -> None:
    """Home, then start a 100 mm move at 50 mm/s (~2 s) and wait on it with M400."""
    talk(sim, "G28")
    at(clock, sim, 10.0)  # homing done
    assert talk(sim, "G1 X100 F3000") == ["ok"]
    assert talk(sim, "M400") == []  # held until motion ends


# ---------------------------------------------------------------------------- stops
@pytest.mark.parametrize("ep, late", [(True, 1.0), (False, 2.0)], ids=["parser", "no-parser"])
def test_m410_is_answered_only_after_quick_stop_has_blocked_the_planner(
    clock: ManualClock, ep: bool, late: float,
) -> None:
    # quick_stop() blocks for a second (cleaning_buffer_counter); without the emergency
    # parser M410 runs twice: when Marlin reads it, and again from the queue
    sim = marlin(clock, emergency_parser=ep)
    assert talk(sim, "M410") == []
    assert at(clock, sim, late - 0.01) == []
    assert at(clock, sim, late) == ["ok"]


def test_without_the_emergency_parser_an_unnumbered_m410_stops_a_waited_move_at_once(
    clock: ManualClock,
) -> None:
    sim = marlin(clock, emergency_parser=False)
    moving(clock, sim)
    clock.t = 10.5
    assert talk(sim, "M410") == []
    stopped = sim.true_position[0]
    assert 0.0 < stopped < 100.0
    # the M400 ends with the quickstop's second, then M410 runs again from the queue
    assert at(clock, sim, 11.49) == []
    assert at(clock, sim, 11.5) == ["ok"]
    assert at(clock, sim, 12.49) == []
    assert at(clock, sim, 12.5) == ["ok"]
    assert sim.true_position[0] == pytest.approx(stopped)
    assert talk(sim, "M114")[0].startswith(f"X:{stopped:.2f} ")  # the stop position


def test_without_the_emergency_parser_a_numbered_m410_waits_behind_m400(
    clock: ManualClock,
) -> None:
    sim = marlin(clock, emergency_parser=False)
    talk(sim, numbered_line(0, "M110 N0"))
    moving(clock, sim)
    clock.t = 10.5
    assert talk(sim, numbered_line(1, "M410")) == []
    at(clock, sim, 11.0)
    assert sim.true_position[0] > 0.0 and sim.state == "Run"  # still moving
    lines = at(clock, sim, 20.0)
    assert sim.true_position[0] == pytest.approx(100.0)  # it went to its target
    assert oks(lines) == 2  # M400, and M410 once the move was over


@pytest.mark.parametrize("line", ["M410", numbered_line(1, "M410")], ids=["plain", "numbered"])
def test_the_emergency_parser_stops_at_once_numbered_or_not(
    clock: ManualClock, line: str,
) -> None:
    sim = marlin(clock, emergency_parser=True)
    talk(sim, numbered_line(0, "M110 N0"))
    moving(clock, sim)
    clock.t = 10.5
    talk(sim, line)
    stopped = sim.true_position[0]
    assert 0.0 < stopped < 100.0
    assert at(clock, sim, 11.49) == []
    assert at(clock, sim, 11.5) == ["ok", "ok"]  # M400, then M410 (a no-op in the queue)
    assert sim.true_position[0] == pytest.approx(stopped)


def test_firmware_that_reads_only_between_commands_stops_after_the_wait(
    clock: ManualClock,
) -> None:
    sim = marlin(clock, reads_while_busy=False)
    moving(clock, sim)
    clock.t = 10.5
    assert talk(sim, "M410") == []
    lines = at(clock, sim, 20.0)
    assert sim.true_position[0] == pytest.approx(100.0)
    assert oks(lines) == 2


def test_m112_kills_until_a_reset(clock: ManualClock) -> None:
    sim = marlin(clock)
    moving(clock, sim)
    clock.t = 10.5
    assert talk(sim, "M112") == ["Error:Printer halted. kill() called!"]
    assert talk(sim, "M114") == []
    sim.connect()
    assert "start" in replies(sim)


def test_a_stop_during_homing_kills(clock: ManualClock) -> None:
    sim = marlin(clock, emergency_parser=True)
    talk(sim, "G28")
    clock.t = 0.01
    assert talk(sim, "M410") == ["Error:Printer halted. kill() called!"]
    assert not sim.homed


# ---------------------------------------------------------------- busy, home first
def test_busy_every_two_seconds_while_a_command_blocks(clock: ManualClock) -> None:
    sim = marlin(clock)
    talk(sim, "G28")
    at(clock, sim, 10.0)
    talk(sim, "G1 X300 F1200")  # 15 s
    talk(sim, "M400")
    lines = at(clock, sim, 10.0 + 6.5)
    assert lines == ["echo:busy: processing"] * 3
    assert at(clock, sim, 30.0)[-1] == "ok"
    assert at(clock, sim, 40.0) == []  # nothing while idle


def test_busy_can_be_switched_off(clock: ManualClock) -> None:
    sim = marlin(clock, busy_interval_s=None)
    talk(sim, "G28")
    at(clock, sim, 10.0)
    talk(sim, "G1 X300 F1200", "M400")
    assert at(clock, sim, 30.0) == ["ok"]


def test_no_motion_before_homing_refuses_a_move_in_marlins_words(clock: ManualClock) -> None:
    sim = marlin(clock, home_first=True, axes="XYZ")
    assert talk(sim, "G1 X5 F3000") == ["echo:Home XYZ First", "ok"]
    at(clock, sim, 5.0)
    assert sim.true_position[0] == 0.0
    talk(sim, "G28")
    at(clock, sim, 10.0)
    assert talk(sim, "G1 X5 F3000") == ["ok"]
    sim.trigger_reset()  # a reset forgets the homing
    replies(sim)
    assert talk(sim, "G0 X6")[0] == "echo:Home XYZ First"


# ------------------------------------------------------------ line numbers, checksums
def test_a_numbered_line_with_the_right_number_and_checksum_runs(clock: ManualClock) -> None:
    sim = marlin(clock)
    assert talk(sim, numbered_line(0, "M110 N0"), numbered_line(1, "G21")) == ["ok", "ok"]
    assert sim.last_line_number == 1
    assert sim.received_lines[-1] == "G21"  # what runs: without N and checksum
    assert numbered_line(1, "G21") == "N1 G21*" + str(checksum("N1 G21"))


@pytest.mark.parametrize(
    "line, why",
    [
        (numbered_line(3, "G1 X5 F3000"), "Line Number is not Last Line Number+1"),
        ("N1 G1 X5 F3000*" + str(checksum("N1 G1 X5 F3000") ^ 1), "checksum mismatch"),
        ("N1 G1 X5 F3000", "No Checksum with line number"),
    ],
    ids=["number", "checksum", "no-checksum"],
)
def test_a_bad_line_is_refused_with_resend_and_not_run(
    clock: ManualClock, line: str, why: str,
) -> None:
    sim = marlin(clock)
    talk(sim, "G28")
    at(clock, sim, 10.0)
    talk(sim, numbered_line(0, "M110 N0"))
    n = len(sim.received_lines)
    assert talk(sim, line) == [f"Error:{why}, Last Line: 0", "Resend: 1", "ok"]
    assert sim.received_lines[n:] == []
    assert talk(sim, numbered_line(1, "G1 X5 F3000")) == ["ok"]
    assert sim.received_lines[n:] == ["G1 X5 F3000"]


def test_a_line_error_empties_the_serial_buffer(clock: ManualClock) -> None:
    sim = marlin(clock)
    talk(sim, numbered_line(0, "M110 N0"))
    sim.host_write(b"N5 G21*0\nG90\n")  # both arrive before Marlin reads
    assert replies(sim) == ["Error:Line Number is not Last Line Number+1, Last Line: 0",
                            "Resend: 1", "ok"]
    assert "G90" not in sim.received_lines


def test_m110_sets_the_line_number_and_unnumbered_lines_are_not_checked(
    clock: ManualClock,
) -> None:
    sim = marlin(clock)
    assert talk(sim, numbered_line(41, "M110 N41")) == ["ok"]
    assert talk(sim, "G21") == ["ok"]
    assert talk(sim, numbered_line(42, "G90")) == ["ok"]
    assert sim.last_line_number == 42


def test_input_faults_lose_or_change_a_line(clock: ManualClock) -> None:
    sim = marlin(clock, faults=Faults(seed=1, input_garble_rate=1.0))
    talk(sim, "G21 G90")
    assert sim.wire_lines[-1] != "G21 G90" and len(sim.wire_lines[-1]) == 7
    sim.faults = Faults(input_drop_rate=1.0)
    assert talk(sim, "M114") == []
    assert sim.wire_lines[-1] != "M114"
    with pytest.raises(StageConfigError, match="input_drop_rate must be in"):
        Faults(input_drop_rate=2.0)


# ------------------------------------------------------------------ M115, M211
def test_m115_reports_name_axes_and_capabilities(clock: ManualClock) -> None:
    sim = marlin(clock, emergency_parser=True, capabilities={"AUTOREPORT_POS": True})
    lines = talk(sim, "M115")
    assert lines[-1] == "ok"
    fields, caps = parse_m115(lines)
    info = FirmwareInfo(fields, caps)
    assert info.is_marlin and info.name.startswith("Marlin 2.1.2.1")  # type: ignore[union-attr]
    assert info.axis_count == 4  # XYZA
    assert info.capability("EMERGENCY_PARSER") is True
    assert info.capability("AUTOREPORT_POS") is True
    assert info.capability("NO_SUCH_THING") is False
    bare = marlin(ManualClock(), extended_capabilities=False, axes="XYZ")
    fields, caps = parse_m115(talk(bare, "M115"))
    info = FirmwareInfo(fields, caps)
    assert caps == {} and info.capability("EMERGENCY_PARSER") is None
    assert info.axis_count == 3


def test_m211_reports_the_soft_endstops_in_work_coordinates(clock: ManualClock) -> None:
    sim = marlin(clock, travel={"X": (0, 200), "Y": (0, 150)})
    soft = parse_m211(talk(sim, "M211"))
    assert soft is not None and soft.enabled
    assert (soft.min["X"], soft.max["X"], soft.max["Y"]) == (0.0, 200.0, 150.0)
    assert soft.describe() == "X 0..200, Y 0..150"
    talk(sim, "M211 S0")
    soft = parse_m211(talk(sim, "M211"))
    assert soft is not None and not soft.enabled


def test_the_m115_and_m211_parsers_read_other_firmwares_forms() -> None:
    fields, caps = parse_m115([
        "FIRMWARE_NAME:Smoothieware, FIRMWARE_URL:http%3A//smoothieware.org, "
        "X-SOURCE_CODE_URL:https://github.com/Smoothieware/Smoothieware, "
        "FIRMWARE_VERSION:edge-1b2c3d4, X-AXES:5, X-GRBL_MODE:0", "ok"])
    info = FirmwareInfo(fields, caps)
    assert info.name == "Smoothieware" and not info.is_marlin
    assert info.axis_count == 5 and info.capability("EMERGENCY_PARSER") is None
    soft = parse_m211(["echo:Soft endstops: On  Min:  X0.00 Y-5.00 Z0.00  "
                       "Max:  X200.00 Y200.00 Z180.00", "ok"])
    assert soft is not None and soft.enabled and soft.min["Y"] == -5.0
    assert parse_m211(['echo:Unknown command: "M211"', "ok"]) is None


def test_bad_simulator_options_are_refused() -> None:
    with pytest.raises(StageConfigError, match="quickstop_s"):
        MarlinSim(quickstop_s=-1)
    with pytest.raises(StageConfigError, match="bufsize"):
        MarlinSim(bufsize=1)
    with pytest.raises(StageConfigError, match="capabilities"):
        MarlinSim(capabilities={"lower case": True})
