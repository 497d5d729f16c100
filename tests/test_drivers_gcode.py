"""GcodeStage (Marlin dialect) against the Marlin-flavoured simulator, in-process and on a pty."""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator

import pytest
from conftest import HeldBack

import drivers.sim as dsim
from drivers import open_stage
from drivers.base import Position
from drivers.errors import (
    CommandError,
    LimitError,
    StageAlarmError,
    StageConfigError,
    StageResetError,
    StageTimeoutError,
    StageWarning,
)
from drivers.gcode import DIALECTS, GcodeDialect, GcodeStage
from drivers.sim.marlin import MarlinSim

TIME_SCALE = 0.02
LIMITS = {"x": (0.0, 20.0), "y": (0.0, 20.0), "theta": (-90.0, 90.0), "max_feed": 4000.0}
FAST = dict(banner_timeout_s=0.5, command_timeout_s=0.5, home_timeout_s=2.0,
            move_timeout_margin_s=0.5, time_scale=TIME_SCALE)
_names = itertools.count()


@pytest.fixture(params=["inproc", "pty"])
def marlin(request: pytest.FixtureRequest) -> Iterator[tuple[str, MarlinSim]]:
    sim = MarlinSim(time_scale=TIME_SCALE)
    if request.param == "inproc":
        name = f"marlin{next(_names)}"
        dsim.register(name, sim)
        yield f"sim://{name}", sim
        dsim.unregister(name)
    else:
        with dsim.PtyServer(sim) as server:
            assert server.path is not None
            yield server.path, sim


def stage_for(url: str, **kw: object) -> GcodeStage:
    opts = {**FAST, **kw}
    limits = opts.pop("limits", LIMITS)
    return GcodeStage(url, limits=limits, **opts)  # type: ignore[arg-type]


def test_move_waits_with_m400_and_reads_back_with_m114(
    marlin: tuple[str, MarlinSim],
) -> None:
    url, sim = marlin
    with stage_for(url) as stage:
        stage.home()
        pos = stage.move_to(12.0, 8.5, 20.0)
        assert pos == Position(12.0, 8.5, 20.0)
        assert sim.true_position == pytest.approx((12.0, 8.5, 20.0))
        cmds = [c.split(" ")[0] for c in sim.received_lines]
        i = cmds.index("G1")
        assert cmds[i:i + 3] == ["G1", "M400", "M114"]


def test_out_of_limit_move_is_refused_before_sending(marlin: tuple[str, MarlinSim]) -> None:
    url, _ = marlin
    with stage_for(url) as stage:
        sent = bytearray()
        stage.transport.listeners.append(sent.extend)
        with pytest.raises(LimitError, match=r"y=25\.0 mm is outside the limit y"):
            stage.move_to(1.0, 25.0)
        assert sent == b""


def test_unknown_command_reply_becomes_a_command_error(marlin: tuple[str, MarlinSim]) -> None:
    url, _ = marlin
    dialect = {"base": "marlin", "home_command": "G29"}  # G29 unsupported by the sim
    with stage_for(url, dialect=dialect) as stage:
        with pytest.raises(CommandError, match=r"'G29' rejected: G29"):
            stage.home()


def test_clamped_move_is_caught_by_the_position_check() -> None:
    sim = MarlinSim(time_scale=TIME_SCALE, travel={"X": (0.0, 10.0)})
    dsim.register("marlin-clamp", sim)
    try:
        with pytest.warns(StageWarning, match=r"beyond the firmware's soft endstops"):
            stage = stage_for("sim://marlin-clamp")
            stage.open()
        with stage:
            with pytest.raises(CommandError, match=r"not the target .*endstops"):
                stage.move_to(15.0, 1.0)
    finally:
        dsim.unregister("marlin-clamp")


def test_kill_mid_move_raises_alarm_and_reconnect_recovers(
    marlin: tuple[str, MarlinSim],
) -> None:
    url, sim = marlin
    with stage_for(url) as stage:
        stage.home()
        sim.faults.set(alarm_mid_move=1)
        with pytest.raises(StageAlarmError, match="halted"):
            stage.move_to(20.0, 20.0, feed=1000)
        sim.faults.clear()
        stage.close()
        stage.open()  # reconnecting resets the board
        stage.home()
        assert stage.move_to(2.0, 2.0) == Position(2.0, 2.0, 0.0)


def test_missing_ok_times_out_naming_the_command(marlin: tuple[str, MarlinSim]) -> None:
    url, sim = marlin
    with stage_for(url) as stage:
        sim.faults.set(missing_ok_rate=1.0)
        with pytest.raises(StageTimeoutError, match=r"no reply to 'G1 X3\.0000"):
            stage.move_to(3.0, 3.0)
        sim.faults.clear()
        with pytest.raises(StageResetError, match=r"stopped without deceleration.*home\(\)"):
            stage.move_to(3.0, 3.0)
        stage.home()
        assert stage.move_to(3.0, 3.0).x == 3.0


def test_lost_steps_are_invisible_to_m114(marlin: tuple[str, MarlinSim]) -> None:
    url, sim = marlin
    with stage_for(url) as stage:
        stage.home()
        sim.faults.set(lost_steps_mm=0.2)
        assert stage.move_to(10.0, 0.0).x == 10.0
        assert sim.true_position[0] == pytest.approx(9.8)


def test_open_stage_builds_a_gcode_stage(marlin: tuple[str, MarlinSim]) -> None:
    url, _ = marlin
    with open_stage("gcode", url, limits=LIMITS, dialect="marlin", **FAST) as stage:
        assert isinstance(stage, GcodeStage)
        assert stage.position() == Position(0.0, 0.0, 0.0)


def test_smoothieware_position_on_the_ok_line_is_parsed() -> None:
    stage = GcodeStage("sim://unused", limits={"x": (0, 10), "y": (0, 10)},
                       dialect="smoothieware")
    pos = stage._parse_position(["ok C: X:1.5000 Y:-2.2500 Z:0.0000"], "M114")
    assert pos == Position(1.5, -2.25, None)


def test_a_new_firmware_is_a_dialect_mapping() -> None:
    d = GcodeDialect.from_config({"base": "marlin", "position_query": "M114.2",
                                  "position_pattern": r"MPos:(?P<x>[-\d.]+),(?P<y>[-\d.]+)"})
    assert d.position_query == "M114.2" and d.wait_command == "M400"
    stage = GcodeStage("sim://unused", limits={"x": (0, 10), "y": (0, 10)}, dialect=d)
    assert stage._parse_position(["MPos:1.0,2.0"], "M114.2") == Position(1.0, 2.0)
    with pytest.raises(StageConfigError, match="named groups x and y"):
        GcodeStage("sim://unused", limits=LIMITS, dialect={"position_pattern": "X:(.*)"})
    with pytest.raises(StageConfigError, match="unknown key"):
        GcodeDialect.from_config({"wait": "M400"})
    with pytest.raises(StageConfigError, match="unknown G-code dialect 'repetier'"):
        GcodeDialect.from_config("repetier")
    assert set(DIALECTS) == {"marlin", "smoothieware"}


def test_a_flood_of_unrelated_lines_does_not_hide_a_missing_ok(
    marlin: tuple[str, MarlinSim],
) -> None:
    url, _ = marlin
    with stage_for(url, command_timeout_s=0.2) as stage:
        calls = itertools.count()
        lines = itertools.cycle(["echo:chatter", "echo:busy: processing"])

        def read_line(timeout: float) -> str | None:
            if next(calls) >= 3000:
                raise AssertionError("the driver kept reading a flood of lines past its timeout")
            time.sleep(0.001)
            return next(lines)

        stage.transport.read_line = read_line  # type: ignore[method-assign]
        with pytest.raises(StageTimeoutError, match=r"no reply to 'M114' within 0\.20 s"):
            stage.position()


def test_a_banner_still_arriving_when_a_command_is_sent_is_not_discarded() -> None:
    sim = MarlinSim(time_scale=TIME_SCALE)
    dsim.register("marlin-partial", sim)
    try:
        with stage_for("sim://marlin-partial") as stage:
            stage.move_to(5.0, 5.0)
            sim.trigger_reset()
            port = stage.transport._port
            assert port is not None
            banner = port.read(port.in_waiting)  # (the in-process sim answers at once)
            assert b"start" in banner
            cut = banner.index(b"start") + 2
            stage.transport._port = HeldBack(port, banner[:cut], banner[cut:])
            n_lines = len(sim.received_lines)
            with pytest.raises(StageResetError, match="reset unexpectedly"):
                stage.move_to(6.0, 6.0)
            assert not any(line.startswith("G1") for line in sim.received_lines[n_lines:])
    finally:
        dsim.unregister("marlin-partial")


@pytest.mark.parametrize("interrupts", [(2,), (2, 3)], ids=["ctrl-c", "ctrl-c-twice"])
def test_ctrl_c_during_a_move_stops_and_the_stage_is_usable_after_homing(
    marlin: tuple[str, MarlinSim], interrupts: tuple[int, ...]
) -> None:
    url, sim = marlin
    with stage_for(url) as stage:
        stage.home()
        sent = bytearray()
        stage.transport.listeners.append(sent.extend)
        real_read = stage.transport.read_line
        calls = itertools.count()

        def interrupted(timeout: float) -> str | None:
            if b"G1" in sent and next(calls) in interrupts:  # in the move (then in the stop)
                raise KeyboardInterrupt
            return real_read(timeout)

        stage.transport.read_line = interrupted  # type: ignore[method-assign]
        with pytest.raises(KeyboardInterrupt):
            stage.move_to(20.0, 20.0, feed=500)
        stage.transport.read_line = real_read  # type: ignore[method-assign]
        assert b"M410" in sent[sent.index(b"G1"):]
        with pytest.raises(StageResetError, match=r"call home\(\) first"):
            stage.move_to(2.0, 3.0)
        stage.home()
        assert stage.move_to(2.0, 3.0) == Position(2.0, 3.0, 0.0)
