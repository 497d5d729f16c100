"""The G-code driver against a Marlin simulator that answers as Marlin 2.1 does (issue 24).

A stop's late reply, the emergency parser on and off, line numbers and checksums with
lines corrupted or lost on the way, what the firmware says at open, and its own words when
it refuses to move before homing.
"""

from __future__ import annotations

import contextlib
import itertools
import re
import time
import warnings
from collections.abc import Iterator

import pytest

import drivers.sim as dsim
from drivers.base import Position
from drivers.errors import (
    CommandError,
    ProtocolError,
    StageResetError,
    StageTimeoutError,
    StageWarning,
)
from drivers.gcode import GcodeStage
from drivers.gcode_link import checksum
from drivers.sim import Faults
from drivers.sim.marlin import MarlinSim

LIMITS = {"x": (0.0, 20.0), "y": (0.0, 20.0), "theta": (-90.0, 90.0), "max_feed": 4000.0}
_names = itertools.count()


@contextlib.contextmanager
def served(sim: MarlinSim, kind: str = "inproc") -> Iterator[str]:
    if kind == "inproc":
        name = f"marlin-24-{next(_names)}"
        dsim.register(name, sim)
        try:
            yield f"sim://{name}"
        finally:
            dsim.unregister(name)
    else:
        with dsim.PtyServer(sim) as server:
            assert server.path is not None
            yield server.path


def stage_for(url: str, time_scale: float, **kw: object) -> GcodeStage:
    opts: dict[str, object] = dict(banner_timeout_s=0.5, command_timeout_s=0.3,
                                   home_timeout_s=3.0, move_timeout_margin_s=0.5,
                                   time_scale=time_scale)
    opts.update(kw)
    limits = opts.pop("limits", LIMITS)
    return GcodeStage(url, limits=limits, **opts)  # type: ignore[arg-type]


def interrupt_after_g1(stage: GcodeStage, calls: tuple[int, ...]) -> bytearray:
    """Raise KeyboardInterrupt at the given reads after a G1 went out; returns what was
    sent."""
    sent = bytearray()
    stage.transport.listeners.append(sent.extend)
    real = stage.transport.read_line
    n = itertools.count()

    def read_line(timeout: float) -> str | None:
        if b"G1" in sent and next(n) in calls:
            raise KeyboardInterrupt
        return real(timeout)

    stage.transport.read_line = read_line  # type: ignore[method-assign]
    return sent


# ------------------------------------------------------------ 1: the late M410 reply
# time_scale 0.25: Marlin's quick_stop() second is 0.25 s on the wall, twice that without
# the emergency parser: later than the driver's 0.3 s command timeout, and homing takes
# longer than that too. The race of the issue: a driver that gives up on M410's reply takes
# it for G28's, and its G21 then waits behind the homing ("no reply to 'G21' within 0.30 s")
@pytest.mark.parametrize("ep", [False, True], ids=["no-parser", "parser"])
@pytest.mark.parametrize("kind", ["inproc", "pty"])
def test_stop_then_home_works_every_time(kind: str, ep: bool) -> None:
    sim = MarlinSim(time_scale=0.25, emergency_parser=ep, homing_rate_mm_min=600)
    with served(sim, kind) as url, stage_for(url, 0.25) as stage:
        stage.home()
        for i in range(3):
            stage.move_to(20.0 - 10 * (i % 2), 20.0, feed=4000, wait=False)
            time.sleep(0.05)
            stage.stop()
            assert stage.link.outstanding == 0  # M410's own reply was waited for
            assert stage.home() == Position(0.0, 0.0, 0.0)
            assert sim.homed and sim.state == "Idle"  # home() returned after homing
            assert stage.move_to(2.0, 3.0) == Position(2.0, 3.0, 0.0)
        assert stage.link.stats["late_replies"] == 0
        assert stage.link.stats["lost_ok"] == 0


def test_a_failing_home_is_stopped_and_the_next_command_gets_its_own_reply() -> None:
    sim = MarlinSim(time_scale=0.25)
    with served(sim) as url, stage_for(url, 0.25, dialect={"base": "marlin",
                                                           "home_command": "G29"}) as stage:
        with pytest.raises(CommandError, match=r"'G29' rejected: G29"):
            stage.home()  # the abort's M410 answers ~0.5 s later
        assert stage.position() == Position(0.0, 0.0, 0.0)


@pytest.mark.parametrize("ep", [False, True], ids=["no-parser", "parser"])
def test_ctrl_c_during_a_move_stops_the_machine_short_of_its_target(ep: bool) -> None:
    sim = MarlinSim(time_scale=0.05, emergency_parser=ep)
    with served(sim) as url, stage_for(url, 0.05) as stage:
        stage.home()
        interrupt_after_g1(stage, (2,))
        with pytest.raises(KeyboardInterrupt):
            stage.move_to(20.0, 20.0, feed=300)  # 4 s simulated
        stopped = sim.true_position
        assert 0.0 < stopped[0] < 19.0
        time.sleep(0.3)  # past the end the move would have had
        assert sim.true_position == pytest.approx(stopped)
        assert stage.link.outstanding == 0
        with pytest.raises(StageResetError, match=r"call home\(\) first"):
            stage.move_to(2.0, 3.0)
        stage.home()
        assert stage.move_to(2.0, 3.0) == Position(2.0, 3.0, 0.0)


def test_a_stop_cut_short_by_a_second_ctrl_c_is_finished_by_home() -> None:
    sim = MarlinSim(time_scale=0.25)
    with served(sim) as url, stage_for(url, 0.25) as stage:
        stage.home()
        sent = interrupt_after_g1(stage, (1, 2))  # in the move, then in the stop
        with pytest.raises(KeyboardInterrupt):
            stage.move_to(20.0, 20.0, feed=2000)
        assert b"M410\n" in sent
        assert stage.link.outstanding >= 1  # the stop's reply had not come
        stage.home()  # waits for it, then homes
        assert sim.homed and stage.link.outstanding == 0
        assert stage.move_to(2.0, 3.0) == Position(2.0, 3.0, 0.0)
        assert "late reply to 'M410': ok" in "\n".join(stage.messages)


# ------------------------------------------------------ 2: no emergency parser, M115
def test_a_stop_is_sent_without_a_line_number_and_everything_else_with_one() -> None:
    sim = MarlinSim(time_scale=0.05)
    with served(sim) as url, stage_for(url, 0.05) as stage:
        stage.home()
        stage.move_to(5.0, 5.0)
        stage.stop()
    assert "M410" in sim.wire_lines
    numbered = [ln for ln in sim.wire_lines if ln != "M410"]
    assert numbered[0].startswith("N0 M110 N0*")
    for line in numbered:
        m = re.fullmatch(r"(N(\d+) .*)\*(\d+)", line)
        assert m is not None, line
        assert int(m.group(3)) == checksum(m.group(1))


def test_firmware_that_acts_on_a_stop_only_after_the_wait_is_waited_for_honestly() -> None:
    sim = MarlinSim(time_scale=0.05, reads_while_busy=False)
    with served(sim) as url, stage_for(url, 0.05) as stage:
        stage.home()
        interrupt_after_g1(stage, (2,))
        with pytest.raises(KeyboardInterrupt):
            stage.move_to(20.0, 0.0, feed=600)  # 2 s simulated
        # the stop was confirmed only once the move was over: it went to its target
        assert sim.true_position[0] == pytest.approx(20.0)
        assert stage.link.outstanding == 0
        assert any("'M410' confirmed after" in m for m in stage.messages)


def test_a_stop_that_is_not_confirmed_is_not_reported_as_a_stop() -> None:
    sim = MarlinSim(time_scale=0.05)
    with served(sim) as url, stage_for(url, 0.05) as stage:
        stage.home()
        stage.move_to(20.0, 0.0, feed=600, wait=False)
        sim.faults.set(missing_ok_rate=1.0)
        with pytest.raises(StageTimeoutError, match=r"has not confirmed 'M410'.*may still be "
                                                    r"moving"):
            stage.stop()
        sim.faults.clear()
        with pytest.raises(StageResetError, match=r"not confirmed the stop"):
            stage.move_to(1.0, 1.0)
        stage.home()
        assert stage.move_to(1.0, 1.0) == Position(1.0, 1.0, 0.0)


@pytest.mark.parametrize(
    "sim_kw, expected",
    [({"emergency_parser": True}, "immediate"), ({"emergency_parser": False}, "when read")],
    ids=["parser", "no-parser"],
)
def test_open_asks_the_firmware_what_it_is_and_says_how_a_stop_acts(
    sim_kw: dict[str, bool], expected: str,
) -> None:
    sim = MarlinSim(time_scale=0.05, **sim_kw)
    with served(sim) as url:
        with warnings.catch_warnings():
            warnings.simplefilter("error", StageWarning)
            stage = stage_for(url, 0.05)
            stage.open()
        with stage:
            assert stage.emergency_stop == expected
            assert stage.firmware.is_marlin and stage.firmware.axis_count == 4
            said = "\n".join(stage.messages)
            assert ("emergency parser on" in said) == (expected == "immediate")
            assert ("without EMERGENCY_PARSER" in said) == (expected == "when read")


def test_firmware_that_does_not_report_an_emergency_parser_is_warned_about() -> None:
    sim = MarlinSim(time_scale=0.05, extended_capabilities=False)
    with served(sim) as url:
        with pytest.warns(StageWarning, match=r"does not report an emergency parser: M410 may "
                                              r"wait .* not stop the machine at once"):
            stage = stage_for(url, 0.05)
            stage.open()
        with stage:
            assert stage.emergency_stop == "unknown"


def test_autoreported_positions_are_switched_off_at_open() -> None:
    sim = MarlinSim(time_scale=0.05, capabilities={"AUTOREPORT_POS": True})
    with served(sim) as url, stage_for(url, 0.05):
        pass
    assert "M154 S0" in sim.received_lines


def test_limits_beyond_the_firmwares_soft_endstops_are_warned_about_and_named() -> None:
    sim = MarlinSim(time_scale=0.05, travel={"X": (0.0, 10.0)})
    with served(sim) as url:
        with pytest.warns(StageWarning, match=r"beyond the firmware's soft endstops \(M211: "
                                              r"x \[0, 20\] vs X 0\.\.10\)"):
            stage = stage_for(url, 0.05)
            stage.open()
        with stage:
            with pytest.raises(CommandError, match=r"not the target .*clamped by the "
                                                   r"firmware's soft endstops, M211: X 0\.\.10"):
                stage.move_to(15.0, 1.0)


# --------------------------------------------- 3: Marlin's own words, not a guess
def test_a_move_before_homing_is_refused_in_the_firmwares_words() -> None:
    sim = MarlinSim(time_scale=0.05, home_first=True)
    with served(sim) as url, stage_for(url, 0.05) as stage:
        with pytest.raises(CommandError, match=r"refused by the controller: Home XYZA First; "
                                               r"call home\(\) first"):
            stage.move_to(5.0, 5.0)
        assert "M410" not in sim.wire_lines  # nothing moved: nothing to stop
        n = len(sim.wire_lines)
        with pytest.raises(StageResetError, match=r"refuses to move before homing \(Home XYZA "
                                                  r"First\); call home\(\) first"):
            stage.move_to(5.0, 5.0)
        assert len(sim.wire_lines) == n  # refused before sending
        stage.home()
        assert stage.move_to(5.0, 5.0) == Position(5.0, 5.0, 0.0)


# ---------------------------------------------------- replies that stay aligned
def test_a_late_ok_is_never_taken_for_the_next_commands_reply() -> None:
    sim = MarlinSim(time_scale=0.05)
    with served(sim) as url, stage_for(url, 0.05) as stage:
        stage.home()
        stage.move_to(4.0, 6.0)
        sim.faults.set(ok_delay_s=15.0)  # 0.75 s on the wall: past the timeout and the probe
        with pytest.raises(StageTimeoutError, match=r"no reply to 'M114'"):
            stage.position()
        sim.faults.clear()
        for _ in range(3):
            assert stage.position() == Position(4.0, 6.0, 0.0)
        assert stage.move_to(7.0, 8.0) == Position(7.0, 8.0, 0.0)
        assert stage.link.stats["late_replies"] == 1 and stage.link.stats["lost_ok"] == 0


def test_a_lost_ok_is_found_and_never_shifts_the_replies() -> None:
    sim = MarlinSim(time_scale=0.05)
    with served(sim) as url, stage_for(url, 0.05) as stage:
        stage.home()
        stage.move_to(4.0, 6.0)
        sim.faults.set(missing_ok_rate=1.0)
        with pytest.raises(StageTimeoutError, match=r"processed it: its ok was lost"):
            stage.position()
        sim.faults.clear()
        for _ in range(3):
            assert stage.position() == Position(4.0, 6.0, 0.0)
        assert stage.move_to(7.0, 8.0) == Position(7.0, 8.0, 0.0)
        assert stage.link.stats["lost_ok"] >= 1


def corrupt_the_next(sim: MarlinSim, stage: GcodeStage, marker: bytes, fault: str) -> None:
    """The line holding ``marker`` meets ``fault`` on its way; its resend does not."""
    armed = [True]

    def listener(data: bytes) -> None:
        if armed[0] and marker in data:
            sim.faults.set(**{fault: 1.0})
            armed[0] = False
        else:
            sim.faults.set(**{fault: 0.0})

    stage.transport.listeners.append(listener)


@pytest.mark.parametrize("kind", ["inproc", "pty"])
def test_a_corrupted_line_is_refused_by_its_checksum_and_sent_again(kind: str) -> None:
    sim = MarlinSim(time_scale=0.05, faults=Faults(seed=3))
    with served(sim, kind) as url, stage_for(url, 0.05) as stage:
        stage.home()
        n = len(sim.wire_lines)
        corrupt_the_next(sim, stage, b"G1 X12", "input_garble_rate")
        assert stage.move_to(12.0, 7.5) == Position(12.0, 7.5, 0.0)
    garbled, resent = sim.wire_lines[n:n + 2]
    assert re.fullmatch(r"N\d+ G1 X12\.0000 Y7\.5000 F4000\.000\*\d+", resent)
    assert garbled != resent and len(garbled) == len(resent)
    g1 = [ln for ln in sim.received_lines if ln.startswith("G1")]
    assert g1 == ["G1 X12.0000 Y7.5000 F4000.000"]  # the corrupted copy never ran
    assert stage.link.stats["resends"] == 1


def test_a_line_lost_on_the_way_is_asked_for_again_and_sent_again() -> None:
    sim = MarlinSim(time_scale=0.05)
    with served(sim) as url, stage_for(url, 0.05) as stage:
        stage.home()
        corrupt_the_next(sim, stage, b"G1 X12", "input_drop_rate")
        assert stage.move_to(12.0, 7.5) == Position(12.0, 7.5, 0.0)
        assert stage.link.stats["probes"] == 1 and stage.link.stats["resends"] == 1
    assert [ln for ln in sim.received_lines if ln.startswith("G1")] == [
        "G1 X12.0000 Y7.5000 F4000.000"]


def test_a_link_that_corrupts_every_line_is_an_error_naming_it() -> None:
    sim = MarlinSim(time_scale=0.05, faults=Faults(seed=0))
    with served(sim) as url, stage_for(url, 0.05) as stage:
        stage.home()
        sim.faults.set(input_garble_rate=1.0)
        with pytest.raises(ProtocolError, match=r"refused 4 times .*corrupts lines"):
            stage.move_to(12.0, 7.5)
        assert not any(ln.startswith("G1") for ln in sim.received_lines)


def test_line_noise_never_moves_the_stage_anywhere_but_where_it_was_sent() -> None:
    sim = MarlinSim(time_scale=0.02, faults=Faults(seed=11))
    targets = [(float(x), float(y)) for x, y in zip(range(1, 19, 2), range(18, 0, -2),
                                                    strict=True)]
    with served(sim) as url, stage_for(url, 0.02) as stage:
        stage.home()
        sim.faults.set(input_garble_rate=0.15)
        landed = 0
        for x, y in targets:
            try:
                assert stage.move_to(x, y).as_tuple()[:2] == (x, y)
                landed += 1
            except (CommandError, StageTimeoutError, StageResetError, ProtocolError):
                # (a garbled leading N makes an unchecked line Marlin cannot read: refused)
                sim.faults.set(input_garble_rate=0.0)
                stage.home()
                sim.faults.set(input_garble_rate=0.15)
        assert landed >= len(targets) - 2
        assert stage.link.stats["resends"] >= 3
    sent = {f"G1 X{x:.4f} Y{y:.4f}" for x, y in targets}
    for line in sim.received_lines:
        if line.startswith("G1"):
            assert line.split(" F")[0] in sent, line


def test_busy_lines_during_a_long_wait_are_not_replies() -> None:
    sim = MarlinSim(time_scale=0.02)
    with served(sim) as url, stage_for(url, 0.02, limits={**LIMITS, "x": (0.0, 300.0)}) as st:
        st.home()
        assert st.move_to(150.0, 0.0, feed=1200) == Position(150.0, 0.0, 0.0)  # 7.5 s
    assert sim.sent_lines.count("echo:busy: processing") >= 3
