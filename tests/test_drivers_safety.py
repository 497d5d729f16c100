"""Motion safety against real-controller behaviour (issue 10): modal state after resets,
one owner per port, bounded waits on controller numbers, step-aware arrival, grblHAL's
sticky errors, paced polls, command hygiene. In-process and over a pty."""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial
from stagekit import LIMITS, TIME_SCALE, Rig, attach, sent_bytes

import drivers.sim as dsim
from drivers.errors import (
    CommandError,
    InvalidCommandError,
    LimitError,
    PortBusyError,
    ProtocolError,
    StageResetError,
    StageWarning,
)
from drivers.gcode import GcodeStage
from drivers.grbl import GrblStage
from drivers.grbl_protocol import classify, parse_status
from drivers.sim import SimController
from drivers.sim.marlin import MarlinSim
from drivers.transport import LineTransport

WIDE = {"x": (0.0, 100.0), "y": (0.0, 100.0), "max_feed": 4000.0}


@pytest.fixture(params=["inproc", "pty"])
def kind(request: pytest.FixtureRequest) -> str:
    return request.param


@contextlib.contextmanager
def serve(kind: str, sim: SimController) -> Iterator[Rig]:
    with contextlib.ExitStack() as stack:
        yield attach(kind, sim, stack)


# ------------------------------------------------------------------ 9: command hygiene
@pytest.mark.parametrize(
    ("line", "why"),
    [
        ("G1 X1?", "realtime status request"),
        ("G1 X1 !", "realtime feed hold"),
        ("~G1 X1", "realtime cycle start"),
        ("G1 X1\x18", "0x18 is a soft reset"),
        ("G1 X1 ; then X2", "starts a comment"),
        ("G1 X1 Y2µ", "non-ASCII character 'µ'"),
        ("G1 X1\x07", "0x07 is a control character"),
        ("G1 X1\nG1 X2", "line break"),
    ],
)
def test_a_command_line_with_a_byte_the_controller_would_act_on_is_refused(
    line: str, why: str
) -> None:
    t = LineTransport("loop://")
    t.open()
    sent = bytearray()
    t.listeners.append(sent.extend)
    with pytest.raises(InvalidCommandError, match=re.escape(why)):
        t.write_line(line)
    assert sent == b""
    t.write_line("G1 X1 (a comment in brackets is fine)")
    assert sent.endswith(b")\n")
    t.close()


# ------------------------------------------------------- 1: modal state after a reset
@pytest.mark.parametrize("block", ["G91", "G20"])
def test_a_startup_block_cannot_turn_a_move_after_stop_into_an_escape(kind: str,
                                                                      block: str) -> None:
    # GRBL runs $N0 after every reset, including the one of our own stop(): with G91 the
    # next move would be relative (60 + 90 = 150), with G20 in inches (x 25.4)
    sim = SimController(time_scale=TIME_SCALE, homing=False, startup_blocks=[block],
                        travel={"X": (0, 3000), "Y": (0, 3000)}, soft_limits=False,
                        hard_limits=False)
    with serve(kind, sim) as rig, rig.stage(limits=WIDE) as stage:
        assert any(m == f">{block}:ok" for m in stage.messages)  # it ran at open
        stage.move_to(60.0, 60.0)
        stage.stop()
        pos = stage.move_to(90.0, 90.0)
        assert (pos.x, pos.y) == pytest.approx((90.0, 90.0), abs=0.005)
        assert sim.true_position[:2] == pytest.approx((90.0, 90.0), abs=1e-9)
        assert sim.received_lines.count("$G") >= 2  # checked at open and after the stop


def test_modal_state_is_re_established_after_an_unexpected_reset_and_unlock(kind: str) -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False, startup_blocks=["G91"],
                        travel={"X": (0, 3000), "Y": (0, 3000)}, soft_limits=False)
    with serve(kind, sim) as rig, rig.stage(limits=WIDE) as stage:
        stage.move_to(60.0, 60.0)
        sim.trigger_reset()  # brown-out: banner, then >G91:ok
        with pytest.raises(StageResetError):
            stage.move_to(70.0, 70.0)
        stage.unlock()  # (the position is lost: MPos restarts at 0 after a brown-out)
        stage.move_to(30.0, 30.0)
        assert stage.move_to(80.0, 80.0).x == pytest.approx(80.0, abs=0.005)
        assert sim.reported_position[:2] == pytest.approx((80.0, 80.0), abs=1e-9)


def test_without_g21_g90_in_effect_the_stage_refuses_to_move(kind: str) -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False, startup_blocks=["G91"])
    with serve(kind, sim) as rig:
        stage = rig.stage(limits=WIDE, startup_commands=("G21",))  # G90 forgotten
        with pytest.raises(ProtocolError, match=r"parser state .*G91.*without G90"):
            stage.open()
        assert not any(line.startswith("G1") for line in sim.received_lines)


def test_the_gcode_driver_re_establishes_modal_state_after_a_reset(kind: str) -> None:
    sim = MarlinSim(time_scale=TIME_SCALE, startup_blocks=["G91"],
                    travel={"X": (0, 3000), "Y": (0, 3000)})
    with serve(kind, sim) as rig:
        with GcodeStage(rig.url, limits=WIDE, time_scale=TIME_SCALE, banner_timeout_s=0.3,
                        command_timeout_s=0.5) as stage:
            stage.move_to(60.0, 60.0)
            sim.trigger_reset()
            time.sleep(0.05)
            with pytest.raises(StageResetError):
                stage.move_to(70.0, 70.0)
            stage.home()
            assert stage.move_to(90.0, 90.0).x == pytest.approx(90.0, abs=0.01)
            assert sim.true_position[:2] == pytest.approx((90.0, 90.0), abs=1e-9)


# ------------------------------------------- issue 13: the flaky reset-in-reply test
def test_the_stop_holds_only_after_the_controller_has_parsed_the_move(kind: str) -> None:
    # A reset banner in the reply to a move makes the driver stop at once. Until the
    # controller has parsed the move line (its ok), a feed hold does not hold it: GRBL acts
    # on '!' when it arrives, the line then starts moving, and the reset at the end of the
    # stop lands in motion (ALARM:3, the flaky failure). The stop waits for the reply first.
    sim = SimController(time_scale=TIME_SCALE, homing=False)
    with serve(kind, sim) as rig, rig.stage() as stage:
        stage.move_to(5.0, 5.0)
        seen: list[list[str]] = []

        def on_write(data: bytes) -> None:
            if data.startswith(b"G1") and not seen:
                sim.trigger_reset()
                seen.append([])
            elif data == b"!" and seen and not seen[0]:
                seen[0] = [text for _, d, text in stage.transport.history if d == "<"]

        stage.transport.listeners.append(on_write)
        with pytest.raises(StageResetError, match=r"reset unexpectedly during 'G1 X6"):
            stage.move_to(6.0, 6.0)
        assert seen[0][-1] == "ok"  # the move's ok was read before the hold went out
        assert sim.state == "Idle"  # the hold completed: no ALARM:3 from our own reset
        with pytest.raises(StageResetError, match=r"call home\(\) first"):
            stage.move_to(7.0, 7.0)


def test_a_line_and_a_hold_arriving_together_the_hold_is_lost_as_in_grbl() -> None:
    # (the controller side of the race above: realtime bytes act before the line is parsed)
    sim = SimController(time_scale=1.0, homing=False)
    sim.connect()
    sim.host_write(b"G1 X10 F600\n!?")
    out = sim.host_read(4096, 0.5).decode()
    assert "<Idle|" in out and sim.state == "Run"
    sim.host_write(b"\x18")


# --------------------------------------------- issue 13: complete only when Idle
def test_a_report_at_the_target_while_still_running_is_not_completion(kind: str) -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False)
    sim.faults.set(report_target_early=True)
    with serve(kind, sim) as rig, rig.stage() as stage:
        for x, y in ((15.0, 3.0), (2.0, 18.0)):
            pos = stage.move_to(x, y, feed=1500)
            assert sim.state == "Idle"
            assert sim.true_position[:2] == pytest.approx((x, y), abs=1e-9)
            assert (pos.x, pos.y) == pytest.approx((x, y), abs=0.005)


# -------------------------------------------- 3: controller numbers are not trusted
@pytest.mark.parametrize("setting", [{"max_rate_mm_min": {"X": 0.001}},
                                     {"accel_mm_s2": {"X": 0.01}}])
def test_a_tiny_max_rate_or_acceleration_cannot_make_a_move_wait_for_hours(
    kind: str, setting: dict
) -> None:
    sim = SimController(time_scale=1.0, homing=False, **setting)
    with serve(kind, sim) as rig, rig.stage(time_scale=1.0, max_move_s=30.0) as stage:
        sent = sent_bytes(stage)
        with pytest.raises(LimitError, match=r"predicted to take .* s .*\$110.*\$120.*"
                                              r"max_move_s=30 s; nothing was sent"):
            stage.move_to(14.0, 0.0)
        assert b"G1" not in sent and b"!" not in sent  # refused before anything was sent
        assert stage.move_to(0.0, 3.0).y == pytest.approx(3.0, abs=0.005)  # Y is fine


@pytest.mark.parametrize("setting", [110, 120, 100])
def test_a_zero_rate_acceleration_or_steps_setting_is_a_stage_error_at_open(setting: int) -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False)
    real = sim.settings
    sim.settings = lambda: {**real(), setting: 0.0}  # type: ignore[method-assign]
    with serve("inproc", sim) as rig:
        with pytest.raises(ProtocolError, match=rf"\${setting}=0 \(X .*must be > 0"):
            rig.stage().open()


def test_rate_and_acceleration_options_are_checked_where_they_are_set() -> None:
    from drivers.errors import StageConfigError

    with pytest.raises(StageConfigError, match=r"option max_rate_mm_min must be a number > 0"):
        GrblStage("sim://x", limits=LIMITS, max_rate_mm_min="fast")
    with pytest.raises(StageConfigError, match=r"option accel_mm_s2\['Y'\] must be .*got 0"):
        GrblStage("sim://x", limits=LIMITS, accel_mm_s2={"X": 500, "Y": 0})


def test_controller_numbers_that_overflow_are_not_positions_or_settings() -> None:
    huge = "9" * 400  # float() gives inf
    assert parse_status(f"<Idle|MPos:{huge},0.000,0.000|FS:0,0>") is None
    assert parse_status("<Idle|MPos:1.000,2.000,0.000|FS:0,0>") is not None
    assert classify(f"$110={huge}").kind == "unknown"
    assert classify(f"<Idle|MPos:{huge},0,0>").kind == "unknown"


def test_an_overflowing_position_report_is_polled_again_not_a_value_error(kind: str) -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False)
    real_emit = sim._emit
    glitches = [3]

    def glitch(text: str, k: str = "other") -> None:
        if k == "status" and glitches[0] > 0:
            glitches[0] -= 1
            text = re.sub(r"MPos:[^,]*", "MPos:" + "9" * 300, text)
        real_emit(text, k)

    sim._emit = glitch  # type: ignore[method-assign]
    with serve(kind, sim) as rig, rig.stage() as stage:
        glitches[0] = 3
        assert stage.move_to(4.0, 4.0).x == pytest.approx(4.0, abs=0.005)
        assert stage.stats["unrecognised_lines"] >= 3


def test_the_position_read_after_settling_is_checked(kind: str) -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False)
    with serve(kind, sim) as rig, rig.stage(settle_s=0.3) as stage:
        stage.move_to(2.0, 2.0)
        # something moves the stage while the driver waits for it to settle
        timer = threading.Timer(0.12, sim.host_write, args=(b"G1 X15 F30\n",))
        timer.start()
        with pytest.raises(ProtocolError, match=r"after 'G1 X3.* settled the controller "
                                                r"reports Run .*not Idle at the target"):
            stage.move_to(3.0, 2.0)
        timer.join()


# ------------------------------------------------------------ 4: step quantisation
def test_a_move_to_a_target_between_steps_arrives(kind: str) -> None:
    # $100=80: 0.0125 mm per step; 1.006 mm is 80.48 steps, GRBL goes to 80 = 1.000 mm
    sim = SimController(time_scale=TIME_SCALE, homing=False, quantise_steps=True,
                        steps_per_mm={"X": 80.0, "Y": 80.0, "Z": 80.0, "A": 80.0})
    with serve(kind, sim) as rig, rig.stage(settle_s=0.01) as stage:
        assert stage.arrival_tolerance_mm == pytest.approx(0.5 / 80 + 0.0005, abs=1e-8)
        pos = stage.move_to(1.006, 0.0)
        assert pos.x == pytest.approx(1.0, abs=1e-9) and sim.state == "Idle"
        assert stage.stats["aborts"] == 0
        pos = stage.move_to(7.3937, 2.0)  # 591.5 steps
        assert abs(pos.x - 7.3937) <= 0.5 / 80 + 0.0005


def test_the_default_step_grid_keeps_the_configured_tolerance() -> None:
    with serve("inproc", SimController(time_scale=TIME_SCALE, homing=False)) as rig:
        with rig.stage() as stage:  # $100=250: half a step is 0.002 mm < 0.005
            assert stage.arrival_tolerance_mm == stage.tolerance_mm == 0.005


# ------------------------------------------------------- 5: grblHAL's sticky errors
def test_a_sticky_error_is_cleared_and_reported_once(kind: str) -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False, sticky_errors=True)
    with serve(kind, sim) as rig, rig.stage() as stage:
        with pytest.raises(CommandError, match=r"'\$H' rejected: error:5: Homing cycle"):
            stage.home()
        # without the clear, grblHAL answers the move with the same error:5
        assert stage.move_to(3.0, 4.0).y == pytest.approx(4.0, abs=0.005)
        i = sim.received_lines.index("$H")
        assert sim.received_lines[i + 1] == ""  # the empty line that clears it
        assert stage.stats["error_clears"] == 1


def test_the_sticky_simulator_repeats_the_error_until_cleared() -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False, sticky_errors=True)
    sim.connect()
    sim.host_read(4096, 0.1)
    replies = []
    for line in (b"$H\n", b"G1 X1 F100\n", b"G1 X1 F100\n", b"\n", b"G1 X1 F100\n"):
        sim.host_write(line)
        replies.append(sim.host_read(4096, 0.2).decode().strip())
    assert replies == ["error:5", "error:5", "error:5", "ok", "ok"]


# ------------------------------------------------------------ 2: one owner per port
def test_a_second_open_of_a_device_port_is_refused_naming_the_holder() -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False)
    with serve("pty", sim) as rig, rig.stage() as first:
        first.move_to(5.0, 5.0)
        n_lines = len(sim.received_lines)
        with pytest.raises(PortBusyError, match=rf"{re.escape(rig.url)}.*already open elsewhere"
                                                r" \(held by pid \d+"):
            rig.stage().open()
        assert len(sim.received_lines) == n_lines  # the second sent nothing (no reset)
        assert first.move_to(6.0, 6.0).x == pytest.approx(6.0, abs=0.005)
    with serve("pty", SimController(time_scale=TIME_SCALE, homing=False)) as rig:
        for _ in range(2):  # closed, it opens again
            with rig.stage() as stage:
                stage.position()


# ------------------------------------------------------------- 7: open on stock firmware
def test_a_position_outside_the_limits_at_open_is_warned_about(kind: str) -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False)  # MPos 0, 0 at power-up
    limits = {"x": (10.0, 30.0), "y": (10.0, 30.0), "max_feed": 4000.0}
    with serve(kind, sim) as rig:
        with pytest.warns(StageWarning, match=r"reports \(x=0.0000, y=0.0000\) .*outside the "
                                              r"configured limits x \[10, 30\]"):
            stage = rig.stage(limits=limits)
            stage.open()
        stage.close()
    with serve(kind, MarlinSim(time_scale=TIME_SCALE)) as rig:
        with pytest.warns(StageWarning, match=r"reports \(x=0.0000, y=0.0000\) \(in reply to "
                                              r"M114\), outside the configured limits"):
            stage = GcodeStage(rig.url, limits=limits, banner_timeout_s=0.3,
                               command_timeout_s=0.5)
            stage.open()
        stage.close()


# ---------------------------------------------------------------- 6: polls and the wire
def test_the_simulated_uart_takes_a_report_s_time_on_the_wire() -> None:
    sim = SimController(time_scale=1.0, homing=False)
    with dsim.PtyServer(sim, baudrate=9600, reset_on_open=False) as server:
        port = serial.Serial(server.path, timeout=1.0)
        time.sleep(0.1)  # (the banner of connect() has gone through)
        port.reset_input_buffer()
        t0 = time.monotonic()
        port.write(b"?")
        line = port.read_until(b"\n")
        elapsed = time.monotonic() - t0
        port.close()
    assert line.startswith(b"<Idle|")
    assert elapsed >= 0.95 * len(line) * 10 / 9600  # 8N1: 10 bits a byte


def test_status_polls_are_paced_to_the_link() -> None:
    # the prediction says 'already there' (huge rate and acceleration), so the driver (no
    # sync command, a poll rate far above the link's) polls through the whole 0.5 s move;
    # at 9600 baud a report takes ~50 ms on the wire and a paced poll waits as long again:
    # at most one poll per two report times
    sim = SimController(time_scale=1.0, homing=False)
    with dsim.PtyServer(sim, baudrate=9600) as server:
        with GrblStage(server.path, limits=LIMITS, baudrate=9600, banner_timeout_s=1.0,
                       max_rate_mm_min=1e9, accel_mm_s2=1e9, adapt_prediction=False,
                       status_timeout_s=0.5, sync_command=None,
                       poll_rate_hz=1000.0) as stage:
            stage.move_to(5.0, 0.0, feed=600, wait=False)
            polls = stage.stats["status_polls"]
            t0 = time.monotonic()
            stage.wait_until_complete()
            elapsed = time.monotonic() - t0
            polls = stage.stats["status_polls"] - polls
            wire = (len(stage._last_status_line) + 2) * 10 / 9600
            assert stage._poll_gap() == pytest.approx(wire)
    assert polls <= elapsed / (2 * wire) + 2, (polls, elapsed, wire)


# -------------------------------------------- 7: the hardware suite on stock firmware
def test_the_real_port_suite_runs_on_a_stock_controller() -> None:
    # stock GRBL: $22=0 (no homing), no θ axis, machine coordinates <= 0; the suite is
    # pointed at a 20 mm square below the origin and reads $22 to skip homing
    root = Path(__file__).resolve().parent.parent
    sim = SimController(time_scale=0.1, homing=False, axes="XYZ",
                        travel={"X": (-300.0, 0.0), "Y": (-300.0, 0.0)})
    with dsim.PtyServer(sim) as server:
        proc = subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
             str(root / "tests" / "test_drivers.py"), "--stage-port", server.path,
             "--stage-workspace=-20,-20", "-k",
             "move_reads_back or outside_limits_is_refused or theta_move_is_refused "
             "or wait_false or queued_without_waiting",
             "-W", "error::drivers.errors.StageWarning"],
            capture_output=True, text=True, timeout=120, cwd=root,
            env={**os.environ, "PYTHONPATH": str(root / "tests")},
        )
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert re.search(r"\b5 passed\b", out), out
    assert "$H" not in sim.received_lines
    assert any(line.startswith("G1 X-") for line in sim.received_lines)


def test_the_gcode_driver_refuses_an_overflowing_position() -> None:
    sim = MarlinSim(time_scale=TIME_SCALE)
    real_emit = sim._emit
    glitch = [False]

    def emit(text: str, k: str = "other") -> None:
        if glitch[0] and text.startswith("X:"):
            text = re.sub(r"^X:\S+", "X:" + "9" * 400, text)  # float(): inf
        real_emit(text, k)

    sim._emit = emit  # type: ignore[method-assign]
    with serve("inproc", sim) as rig:
        with GcodeStage(rig.url, limits=WIDE, time_scale=TIME_SCALE, banner_timeout_s=0.3,
                        command_timeout_s=0.5, settle_s=0.01) as stage:
            assert stage.move_to(5.0, 5.0).x == pytest.approx(5.0, abs=0.01)
            glitch[0] = True
            with pytest.raises(ProtocolError, match=r"implausible position in the reply to "
                                                    r"'M114': 'X:9999"):
                stage.position()
