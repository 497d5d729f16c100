"""GrblStage against the simulated controller (in-process and over a pty) or a real port.

``pytest --stage-port /dev/ttyUSB0`` runs the behaviour tests against a real GRBL
controller (it moves within a 20 x 20 mm square, ``--stage-workspace X0,Y0``, and homes
when ``--stage-home`` says so: by default when the controller has ``$22=1``); the
fault-injection tests always use the simulator.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import re
import time
from collections.abc import Iterator
from typing import Any

import pytest
from conftest import HeldBack
from stagekit import (
    FAST,
    LIMITS,
    TIME_SCALE,
    ManualClock,
    Rig,
    any_rig,
    attach,
    homed,
    sent_bytes,
    wait_for_input,
)

import drivers.sim as dsim
from drivers import open_stage
from drivers.base import Limits, Position
from drivers.errors import (
    CommandError,
    LimitError,
    ProtocolError,
    StageAlarmError,
    StageConfigError,
    StageDisconnectedError,
    StageResetError,
    StageTimeoutError,
)
from drivers.grbl import GrblStage
from drivers.motion import trapezoid
from drivers.sim import Faults, SimController


@pytest.fixture(params=["inproc", "pty"])
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    """The simulator (both transports), or the real port given with --stage-port."""
    with any_rig(request, request.param) as r:
        yield r


@pytest.fixture(params=["inproc", "pty"])
def sim_rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    """Always the simulator (fault injection, true position), on both transports."""
    with contextlib.ExitStack() as stack:
        yield attach(request.param, SimController(time_scale=TIME_SCALE), stack)


@pytest.fixture
def inproc() -> Iterator[Rig]:
    with contextlib.ExitStack() as stack:
        yield attach("inproc", SimController(time_scale=TIME_SCALE), stack)


# --------------------------------------------------------------------------- behaviour
def test_move_reads_back_the_commanded_position(rig: Rig) -> None:
    x, y = rig.p(12.5, 7.25)
    with homed(rig) as stage:
        pos = stage.move_to(x, y, feed=3000)
        assert pos.x == pytest.approx(x, abs=stage.arrival_tolerance_mm)
        assert pos.y == pytest.approx(y, abs=stage.arrival_tolerance_mm)
        again = stage.position()
        assert again.distance_to(pos) <= stage.tolerance_mm


def test_theta_axis_moves_and_reads_back_in_degrees(rig: Rig) -> None:
    if rig.kind == "real":
        pytest.skip("a real port is tested without assuming a θ axis")
    with homed(rig) as stage:
        pos = stage.move_to(5.0, 5.0, 30.0)
        assert pos.theta == pytest.approx(30.0, abs=stage.tolerance_mm)
        pos = stage.move_to(6.0, 5.0)  # θ omitted: stays where it is
        assert pos.theta == pytest.approx(30.0, abs=stage.tolerance_mm)


def test_move_outside_limits_is_refused_before_any_byte_is_sent(rig: Rig) -> None:
    (x0, y0), (x1, y1) = rig.p(0, 0), rig.p(20, 20)
    inside = rig.p(1.0, 1.0)
    with homed(rig) as stage:
        sent = sent_bytes(stage)
        beyond, below = rig.p(20.5, -0.1)
        with pytest.raises(LimitError, match=re.escape(
                f"x={beyond!r} mm is outside the limit x in [{x0:g}, {x1:g}]")):
            stage.move_to(beyond, inside[1])
        with pytest.raises(LimitError, match=re.escape(
                f"y={below!r} mm is outside the limit y in [{y0:g}, {y1:g}]")):
            stage.move_to(inside[0], below)
        if stage.limits.theta is not None:
            with pytest.raises(LimitError, match=r"theta=91.0 ° is outside the limit theta"):
                stage.move_to(*inside, 91.0)
        with pytest.raises(LimitError, match=r"feed=5000 mm/min is outside .*max_feed=4000"):
            stage.move_to(*inside, feed=5000)
        with pytest.raises(LimitError, match=r"x=nan"):
            stage.move_to(math.nan, inside[1])
        assert sent == b""


def test_theta_move_is_refused_when_no_theta_axis_is_configured(rig: Rig) -> None:
    limits = {k: v for k, v in rig.options.get("limits", LIMITS).items() if k != "theta"}
    with homed(rig, limits=limits) as stage:
        sent = sent_bytes(stage)
        with pytest.raises(LimitError, match="no θ axis configured"):
            stage.move_to(*rig.p(1.0, 1.0), 10.0)
        assert sent == b""
        assert stage.move_to(*rig.p(1.0, 2.0)).theta is None


def test_moves_are_refused_while_the_controller_is_in_alarm(rig: Rig) -> None:
    if rig.kind == "real":
        pytest.skip("needs a controller that powers up locked (the simulator does)")
    with rig.stage() as stage:
        sent = sent_bytes(stage)
        with pytest.raises(StageAlarmError, match=r"in alarm.*call home\(\)"):
            stage.move_to(1.0, 1.0)
        assert b"G1" not in sent
        stage.home()
        assert stage.move_to(1.0, 1.0).x == pytest.approx(1.0, abs=0.005)


def test_unlock_on_open_clears_the_alarm_lock_without_homing(sim_rig: Rig) -> None:
    with sim_rig.stage(unlock_on_open=True) as stage:
        assert "$X" in sim_rig.sim.received_lines and "$H" not in sim_rig.sim.received_lines
        assert stage.move_to(3.0, 4.0).y == pytest.approx(4.0, abs=0.005)


def test_rejected_command_raises_command_error_with_grbl_message(sim_rig: Rig) -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False)
    with contextlib.ExitStack() as stack:
        rig = attach(sim_rig.kind, sim, stack)
        with rig.stage() as stage:
            with pytest.raises(CommandError, match=r"'\$H' rejected: error:5: Homing cycle"):
                stage.home()


def test_ok_means_queued_not_arrived(inproc: Rig) -> None:
    clock = ManualClock()
    sim = SimController(time_scale=1.0, clock=clock, homing=False)
    with contextlib.ExitStack() as stack:
        rig = attach("inproc", sim, stack)
        with rig.stage(time_scale=1.0) as stage:
            target = stage.move_to(10.0, 0.0, wait=False)
            assert target == Position(10.0, 0.0, 0.0)
            assert sim.state == "Run" and sim.true_position[0] == 0.0
            clock.t += 10.0
            assert stage.wait_until_complete().x == pytest.approx(10.0, abs=0.005)


def test_move_that_never_completes_times_out_naming_the_command(inproc: Rig) -> None:
    clock = ManualClock()  # frozen: the stage never gets there
    sim = SimController(time_scale=1.0, clock=clock, homing=False)
    with contextlib.ExitStack() as stack:
        rig = attach("inproc", sim, stack)
        with rig.stage(time_scale=1.0, move_timeout_margin_s=0.05, move_timeout_factor=0.01,
                       reset_timeout_s=0.2) as stage:
            with pytest.raises(StageTimeoutError, match=r"move 'G1 X10\.0000 Y5\.0000"):
                stage.move_to(10.0, 5.0)


def test_wait_false_then_wait_until_complete(rig: Rig) -> None:
    x, y = rig.p(15.0, 2.0)
    with homed(rig) as stage:
        assert stage.move_to(x, y, wait=False).distance_to(Position(x, y)) == 0.0
        pos = stage.wait_until_complete()
        assert pos.distance_to(Position(x, y)) <= stage.arrival_tolerance_mm


def test_moves_queued_without_waiting_complete_in_order(rig: Rig) -> None:
    with homed(rig) as stage:
        stage.move_to(*rig.p(18.0, 0.0), wait=False)
        stage.move_to(*rig.p(18.0, 18.0), wait=False)
        pos = stage.wait_until_complete()
        assert pos.distance_to(Position(*rig.p(18.0, 18.0))) <= stage.arrival_tolerance_mm


def test_feed_hold_pauses_and_resume_finishes_the_move(sim_rig: Rig) -> None:
    sim = SimController(time_scale=1.0, max_rate_mm_min={"X": 600.0}, homing=False)
    with contextlib.ExitStack() as stack:
        rig = attach(sim_rig.kind, sim, stack)
        with rig.stage(time_scale=1.0) as stage:
            stage.move_to(10.0, 0.0, wait=False)  # 1 s
            time.sleep(0.1)  # under way (not a timing assertion)
            stage.feed_hold()
            while sim.state != "Hold:0":
                time.sleep(0.005)
            held = sim.true_position[0]
            assert 0.0 < held < 10.0
            stage.resume()
            assert stage.wait_until_complete().x == pytest.approx(10.0, abs=0.005)


def test_predicted_duration_equals_the_simulated_motion_time(sim_rig: Rig) -> None:
    with homed(sim_rig) as stage:
        start = stage.position()
        before = sim_rig.sim.motion_time_s
        stage.move_to(18.0, 11.0, 45.0, feed=2500)
        spent = sim_rig.sim.motion_time_s - before
        predicted = stage.predict_move_s(start, Position(18.0, 11.0, 45.0), 2500)
        assert spent == pytest.approx(predicted, rel=1e-9)


def test_work_coordinates_apply_the_controllers_offset(sim_rig: Rig) -> None:
    sim = SimController(time_scale=TIME_SCALE, wco={"X": 100.0, "Y": 50.0})
    with contextlib.ExitStack() as stack:
        rig = attach(sim_rig.kind, sim, stack)
        with homed(rig, limits={"x": (-100, 100), "y": (-50, 50)}) as stage:
            pos = stage.move_to(5.0, 6.0)
            assert (pos.x, pos.y) == pytest.approx((5.0, 6.0), abs=0.005)
            assert sim.reported_position[:2] == pytest.approx((105.0, 56.0), abs=1e-9)


def test_machine_coordinates_from_wpos_reports(sim_rig: Rig) -> None:
    sim = SimController(time_scale=TIME_SCALE, wco={"X": 100.0, "Y": 50.0}, status_mask=0)
    with contextlib.ExitStack() as stack:
        rig = attach(sim_rig.kind, sim, stack)
        with homed(rig, coordinates="machine", limits={"x": (0, 200), "y": (0, 200)}) as stage:
            pos = stage.move_to(120.0, 70.0)
            assert (pos.x, pos.y) == pytest.approx((120.0, 70.0), abs=0.005)
            assert sim.true_position[:2] == pytest.approx((120.0, 70.0), abs=1e-9)
            assert any(line.startswith("G53 G1") for line in sim.received_lines)


def test_stop_mid_move_holds_then_resets_and_keeps_position(sim_rig: Rig) -> None:
    sim = SimController(time_scale=1.0, max_rate_mm_min={"X": 600.0})
    with contextlib.ExitStack() as stack:
        rig = attach(sim_rig.kind, sim, stack)
        with homed(rig, time_scale=1.0) as stage:
            sent = sent_bytes(stage)
            stage.move_to(20.0, 0.0, wait=False)  # 2 s at 600 mm/min
            time.sleep(0.3)  # let it get going (not a timing assertion)
            stage.stop()
            assert sent.index(b"!") < sent.index(b"\x18")
            x = stage.position().x
            assert 0.0 < x < 20.0
            assert sim.state == "Idle"  # a completed hold keeps the position: no alarm
            assert stage.move_to(1.0, 1.0).x == pytest.approx(1.0, abs=0.005)


def test_ctrl_c_during_a_move_holds_resets_and_stage_is_usable_after_homing(
    sim_rig: Rig,
) -> None:
    with homed(sim_rig) as stage:
        sent = sent_bytes(stage)
        real_read = stage.transport.read_line
        calls = itertools.count()

        def interrupted(timeout: float) -> str | None:
            if b"G1" in sent and next(calls) == 2:
                raise KeyboardInterrupt
            return real_read(timeout)

        stage.transport.read_line = interrupted  # type: ignore[method-assign]
        with pytest.raises(KeyboardInterrupt):
            stage.move_to(20.0, 20.0, feed=500)
        stage.transport.read_line = real_read  # type: ignore[method-assign]
        tail = bytes(sent[sent.index(b"G1"):])
        assert b"!" in tail and tail.index(b"!") < tail.index(b"\x18")
        stage.home()
        assert stage.move_to(2.0, 3.0).distance_to(Position(2.0, 3.0, 0.0)) <= 0.005


def test_spy_url_logs_the_traffic_of_a_device(tmp_path: Any) -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False)
    log = tmp_path / "spy.txt"
    with contextlib.ExitStack() as stack:
        rig = attach("pty", sim, stack)
        url = f"spy://{rig.url}?file={log}"
        with GrblStage(url, limits=LIMITS, **rig.options) as stage:
            stage.move_to(2.0, 3.0)
    traffic: dict[str, bytearray] = {"TX": bytearray(), "RX": bytearray()}
    for line in log.read_text().splitlines():  # spy's hex dump: "time TX offset hex ascii"
        m = re.match(r"^\S+ (TX|RX)\s+[0-9A-F]{4}  (.{1,49})", line)  # 16 hex bytes
        if m:
            traffic[m.group(1)] += bytes.fromhex("".join(re.findall("[0-9A-F]{2}", m[2])))
    assert b"G1 X2.0000 Y3.0000" in traffic["TX"] and b"Grbl 1.1h" in traffic["RX"]


def test_socket_url_reaches_the_simulator_over_tcp() -> None:
    sim = SimController(time_scale=TIME_SCALE)
    with dsim.TcpServer(sim) as server:
        with GrblStage(server.url, limits=LIMITS, **dict(FAST, time_scale=TIME_SCALE)) as stage:
            stage.home()
            assert stage.move_to(4.0, 5.0, 6.0).distance_to(Position(4.0, 5.0, 6.0)) <= 0.005
            sim.faults.set(alarm_mid_move=1)
            with pytest.raises(StageAlarmError, match="ALARM:1"):
                stage.move_to(10.0, 10.0)


def test_open_stage_factory_opens_a_grbl_stage(inproc: Rig) -> None:
    with open_stage("grbl", inproc.url, limits=LIMITS, **inproc.options) as stage:
        assert isinstance(stage, GrblStage) and stage.is_open
        assert stage.version == "1.1h"
    assert not stage.is_open
    with pytest.raises(StageConfigError, match="unknown stage driver 'marlin2'"):
        open_stage("marlin2", inproc.url, limits=LIMITS)


def test_bad_options_raise_config_errors_naming_the_option() -> None:
    with pytest.raises(StageConfigError, match="limits.x must be finite with lo < hi"):
        GrblStage("sim://x", limits={"x": (5, 1), "y": (0, 1)})
    with pytest.raises(StageConfigError, match="unknown key"):
        GrblStage("sim://x", limits={"x": (0, 1), "y": (0, 1), "w": (0, 1)})
    with pytest.raises(StageConfigError, match="limits.z is set but there is no head"):
        GrblStage("sim://x", limits={"x": (0, 1), "y": (0, 1), "z": (0, 1)})
    with pytest.raises(StageConfigError, match="option settle_s must be a number >= 0"):
        GrblStage("sim://x", limits=LIMITS, settle_s=-1)
    with pytest.raises(StageConfigError, match="option coordinates"):
        GrblStage("sim://x", limits=LIMITS, coordinates="tool")
    with pytest.raises(StageConfigError, match="option feed"):
        GrblStage("sim://x", limits=LIMITS, feed=9000)


def test_missing_port_raises_disconnected_naming_it() -> None:
    with pytest.raises(StageDisconnectedError, match="cannot open port '/dev/nonexistent-tty'"):
        GrblStage("/dev/nonexistent-tty", limits=LIMITS).open()


def test_no_controller_behind_the_port_times_out_at_open() -> None:
    stage = GrblStage("loop://", limits=LIMITS, **FAST)  # loop:// echoes, never answers
    with pytest.raises(StageTimeoutError, match="no GRBL banner, status report"):
        stage.open()
    assert not stage.is_open


def test_limits_accept_a_toml_style_mapping() -> None:
    lim = Limits.from_mapping({"x": [0, 300], "y": [-5, 5], "max_feed": 1200})
    assert lim.x == (0.0, 300.0) and lim.theta is None and lim.max_feed == 1200.0
    assert lim.contains(10, 0) and not lim.contains(10, 6)


# ---------------------------------------------------------------------------- faults
def test_garbled_status_reports_are_ignored_and_polled_again(sim_rig: Rig) -> None:
    sim_rig.sim.faults.set(garble_byte_rate=0.05, corrupt="status", seed=3)
    with homed(sim_rig) as stage:
        for x in (3.0, 9.0, 15.0):
            assert stage.move_to(x, 4.0).x == pytest.approx(x, abs=0.005)
        assert stage.stats["unrecognised_lines"] > 0


def test_dropped_bytes_in_status_reports_are_survived(sim_rig: Rig) -> None:
    sim_rig.sim.faults.set(drop_byte_rate=0.03, corrupt="status", seed=5)
    with homed(sim_rig) as stage:
        for y in (2.0, 12.0):
            assert stage.move_to(4.0, y).y == pytest.approx(y, abs=0.005)


def test_corrupted_reply_to_a_move_raises_naming_the_command(sim_rig: Rig) -> None:
    with homed(sim_rig) as stage:
        sim_rig.sim.faults.set(garble_byte_rate=1.0, corrupt="replies")
        with pytest.raises((ProtocolError, StageTimeoutError), match=r"G1 X6\.0000 Y6\.0000"):
            stage.move_to(6.0, 6.0)
        sim_rig.sim.faults.clear()
        stage.home()
        assert stage.move_to(6.0, 6.0).x == pytest.approx(6.0, abs=0.005)


def test_delayed_ok_within_the_timeout_is_fine(sim_rig: Rig) -> None:
    sim_rig.sim.faults.set(ok_delay_s=5.0)  # 5 simulated s = 0.1 s wall < 0.5 s timeout
    with homed(sim_rig) as stage:
        assert stage.move_to(7.0, 1.0).x == pytest.approx(7.0, abs=0.005)


def test_missing_ok_times_out_naming_the_command_and_stops(sim_rig: Rig) -> None:
    with homed(sim_rig) as stage:
        sent = sent_bytes(stage)
        sim_rig.sim.faults.set(missing_ok_rate=1.0)
        with pytest.raises(StageTimeoutError, match=r"no reply to 'G1 X8\.0000 Y2\.0000"):
            stage.move_to(8.0, 2.0)
        assert sent.index(b"!") < sent.index(b"\x18")
        sim_rig.sim.faults.clear()
        # without oks the stop could not re-establish G21 G90 after its reset: the stage
        # refuses moves until homed
        with pytest.raises(StageResetError, match=r"no reply to 'G21'.*call home\(\) first"):
            stage.move_to(1.0, 2.0)
        stage.home()
        assert stage.move_to(1.0, 2.0).x == pytest.approx(1.0, abs=0.005)


def test_disconnect_mid_move_raises_disconnected(sim_rig: Rig) -> None:
    with homed(sim_rig) as stage:
        sim_rig.sim.faults.set(disconnect_mid_move=True)
        with pytest.raises(StageDisconnectedError, match=sim_rig.url):
            stage.move_to(20.0, 20.0, feed=1000)
        assert not stage.is_open
        if sim_rig.kind == "inproc":  # the in-process link can come back: reopen and re-home
            sim_rig.sim.faults.clear()
            stage.open()
            stage.home()
            assert stage.move_to(1.0, 1.0).y == pytest.approx(1.0, abs=0.005)


def test_alarm_mid_move_raises_readably_and_stage_recovers_after_homing(sim_rig: Rig) -> None:
    with homed(sim_rig) as stage:
        sim_rig.sim.faults.set(alarm_mid_move=1)
        with pytest.raises(StageAlarmError, match=r"ALARM:1: Hard limit triggered"):
            stage.move_to(20.0, 10.0)
        sim_rig.sim.faults.clear()
        with pytest.raises(StageAlarmError, match=r"call home\(\)"):
            stage.move_to(1.0, 1.0)
        stage.home()
        assert stage.move_to(1.0, 1.0).x == pytest.approx(1.0, abs=0.005)


def test_spontaneous_reset_mid_move_raises_reset_error(sim_rig: Rig) -> None:
    with homed(sim_rig) as stage:
        sim_rig.sim.faults.set(reset_mid_move=True)
        with pytest.raises(StageResetError, match="reset unexpectedly during 'G1 X20"):
            stage.move_to(20.0, 5.0)
        sim_rig.sim.faults.clear()
        with pytest.raises((StageResetError, StageAlarmError), match=r"home\(\)"):
            stage.move_to(1.0, 1.0)
        stage.home()
        assert stage.move_to(1.0, 1.0).x == pytest.approx(1.0, abs=0.005)


def test_spontaneous_reset_while_idle_is_caught_before_the_next_move(sim_rig: Rig) -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False)
    with contextlib.ExitStack() as stack:
        rig = attach(sim_rig.kind, sim, stack)
        with rig.stage() as stage:
            stage.move_to(5.0, 5.0)
            sim.trigger_reset()
            n_lines = len(sim.received_lines)
            wait_for_input(stage)
            with pytest.raises(StageResetError, match="reset unexpectedly"):
                stage.move_to(6.0, 6.0)
            assert not any(line.startswith("G1") for line in sim.received_lines[n_lines:])


def test_lost_steps_are_invisible_to_the_reports(sim_rig: Rig) -> None:
    with homed(sim_rig) as stage:
        sim_rig.sim.faults.set(lost_steps_mm=0.05)
        pos = stage.move_to(10.0, 0.0)
        assert pos.x == pytest.approx(10.0, abs=0.005)  # the controller believes it arrived
        true_x, true_y, _ = sim_rig.sim.true_position
        assert true_x == pytest.approx(9.95, abs=1e-9) and true_y == pytest.approx(0.0)


def test_settle_time_lets_unreported_ringing_decay(sim_rig: Rig) -> None:
    tau = 0.5  # simulated s: 10 ms wall
    sim_rig.sim.faults.set(settle_tau_s=tau, settle_amplitude_mm=0.5, settle_reported=False)
    settle_wall = 6 * tau * TIME_SCALE
    with homed(sim_rig, settle_s=settle_wall) as stage:
        stage.move_to(10.0, 10.0)
        x, y, _ = sim_rig.sim.true_position
        bound = 0.5 * math.exp(-6)  # the ringing envelope after the settle time
        assert math.hypot(x - 10.0, y - 10.0) <= bound


def test_reported_ringing_delays_completion_until_within_tolerance(sim_rig: Rig) -> None:
    sim_rig.sim.faults.set(settle_tau_s=1.0, settle_amplitude_mm=0.5, settle_reported=True)
    with homed(sim_rig, stable_polls=2) as stage:
        pos = stage.move_to(10.0, 10.0)
        assert pos.distance_to(Position(10.0, 10.0, 0.0)) <= stage.tolerance_mm


def test_controller_soft_limit_alarm_is_reported(sim_rig: Rig) -> None:
    sim = SimController(time_scale=TIME_SCALE, travel={"X": (0.0, 10.0)})
    with contextlib.ExitStack() as stack:
        rig = attach(sim_rig.kind, sim, stack)
        with homed(rig) as stage:  # our limits (0..20) are wider than the machine (0..10)
            with pytest.raises(StageAlarmError, match="ALARM:2: G-code motion target exceeds"):
                stage.move_to(15.0, 1.0)
            stage.home()
            assert stage.move_to(5.0, 1.0).x == pytest.approx(5.0, abs=0.005)


def test_hard_limit_switch_halts_a_move_beyond_travel(sim_rig: Rig) -> None:
    sim = SimController(time_scale=TIME_SCALE, travel={"X": (0.0, 10.0)}, soft_limits=False)
    with contextlib.ExitStack() as stack:
        rig = attach(sim_rig.kind, sim, stack)
        with homed(rig) as stage:
            with pytest.raises(StageAlarmError, match="ALARM:1: Hard limit"):
                stage.move_to(15.0, 0.0)
            assert sim.true_position[0] == pytest.approx(12.0, abs=1e-6)  # switch at 10 + 2


def test_faults_reject_invalid_values_naming_the_field() -> None:
    with pytest.raises(StageConfigError, match=r"faults.drop_byte_rate must be in \[0, 1\]"):
        Faults(drop_byte_rate=2.0)
    f = Faults()
    with pytest.raises(StageConfigError, match="unknown field 'drop'"):
        f.set(drop=0.1)
    with pytest.raises(StageConfigError, match="faults.corrupt"):
        f.set(corrupt="some")
    assert f.corrupt == "all"


def test_inch_reports_are_converted_to_mm(sim_rig: Rig) -> None:
    sim_rig.sim.report_inches = True  # $13=1
    with homed(sim_rig) as stage:
        pos = stage.move_to(12.7, 2.54)
        assert (pos.x, pos.y) == pytest.approx((12.7, 2.54), abs=0.005)
        assert stage.last_status is not None and stage.last_status.mpos is not None
        assert stage.last_status.mpos[:2] == pytest.approx((0.5, 0.1))  # inches


def test_prediction_ratio_adapts_when_the_acceleration_guess_is_too_low() -> None:
    # the driver believes 100 mm/s² (predicts long moves); the controller does 1000; the
    # prediction matters when status polls (no sync command) detect the arrival
    sim = SimController(time_scale=0.2, homing=False)  # 0.25 s moves: host lag is small
    with contextlib.ExitStack() as stack:
        rig = attach("inproc", sim, stack)
        stage = stack.enter_context(rig.stage(accel_mm_s2=100.0, sync_command=None,
                                              poll_rate_hz=500.0))
        for x in (20.0, 0.0, 20.0, 0.0):
            stage.move_to(x, 0.0, feed=1000)
        guessed = stage.predict_move_s(Position(0, 0, 0), Position(20, 0, 0), 1000)
        true = trapezoid(20.0, 1000 / 60, 1000.0).duration
        # it learned to wake up before the real end of the move (and not far before it)
        assert 0.8 * true / guessed <= stage._ratio <= true / guessed


def flood(stage: Any, line: str, max_calls: int = 3000) -> None:
    """Replace the transport's reads by an endless stream of ``line`` (1 ms apart)."""
    calls = itertools.count()

    def read_line(timeout: float) -> str | None:
        if next(calls) >= max_calls:
            raise AssertionError("the driver kept reading a flood of lines past its timeout")
        time.sleep(0.001)
        return line

    stage.transport.read_line = read_line


def test_a_flood_of_unrelated_lines_does_not_hide_a_missing_ok(inproc: Rig) -> None:
    with inproc.stage(home_timeout_s=0.2, reset_timeout_s=0.1, status_timeout_s=0.05) as stage:
        flood(stage, "[MSG:chatter]")
        with pytest.raises(StageTimeoutError, match=r"no reply to '\$H' within 0\.20 s"):
            stage.home()


def test_wait_until_complete_honours_a_timeout_shorter_than_the_move(inproc: Rig) -> None:
    clock = ManualClock()  # frozen: the 5 s move never ends
    sim = SimController(time_scale=1.0, clock=clock, homing=False,
                        max_rate_mm_min={"X": 120.0})
    with contextlib.ExitStack() as stack:
        rig = attach("inproc", sim, stack)
        with rig.stage(time_scale=1.0, heartbeat_s=0.05, adapt_prediction=False) as stage:
            stage.move_to(10.0, 0.0, wait=False)
            polls = stage.stats["status_polls"]
            with pytest.raises(StageTimeoutError, match=r"move 'G1 X10\.0000.* after 0\.10 s"):
                stage.wait_until_complete(timeout=0.1)
            # it gave up at the timeout instead of listening until the predicted end
            # (a heartbeat poll every 0.05 s for 5 s would be 100 polls)
            assert stage.stats["status_polls"] - polls < 20


def test_reset_between_the_last_read_and_the_send_is_caught_in_the_reply(
    sim_rig: Rig,
) -> None:
    # the controller resets just before the move's bytes reach it: the banner comes back
    # ahead of the move's ok, so the move is stopped and refused until homed. (It was flaky
    # over the pty, ALARM:3 instead of the reset error for the second move: the stop sent
    # its feed hold before the controller had parsed the move line, the hold acted at once
    # on an idle machine, the line then started moving and the stop's soft reset landed in
    # motion. The stop now takes the line's reply first, so the hold holds it: the reset
    # the controller did on its own is what the operator must hear about, and it is.)
    sim = SimController(time_scale=TIME_SCALE, homing=False)  # no alarm lock after reset
    with contextlib.ExitStack() as stack:
        rig = attach(sim_rig.kind, sim, stack)
        with rig.stage() as stage:
            stage.move_to(5.0, 5.0)
            sent = sent_bytes(stage)
            armed = [True]

            def reset_before_the_move(data: bytes) -> None:
                if armed[0] and data.startswith(b"G1"):
                    armed[0] = False
                    sim.trigger_reset()

            stage.transport.listeners.append(reset_before_the_move)
            with pytest.raises(StageResetError, match=r"reset unexpectedly during 'G1 X6"):
                stage.move_to(6.0, 6.0)
            tail = bytes(sent[sent.index(b"G1"):])
            assert b"!" in tail and tail.index(b"!") < tail.index(b"\x18")
            with pytest.raises(StageResetError, match=r"call home\(\) first"):
                stage.move_to(7.0, 7.0)
            stage.unlock()  # (this controller has no homing cycle)
            assert stage.move_to(7.0, 7.0).x == pytest.approx(7.0, abs=0.005)


def test_a_banner_still_arriving_when_a_command_is_sent_is_not_discarded(
    inproc: Rig,
) -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False)
    with contextlib.ExitStack() as stack:
        rig = attach("inproc", sim, stack)
        with rig.stage() as stage:
            stage.move_to(5.0, 5.0)
            sim.trigger_reset()
            wait_for_input(stage)
            port = stage.transport._port
            assert port is not None
            banner = port.read(port.in_waiting)
            assert b"Grbl 1.1h" in banner
            cut = banner.index(b"['$'")
            stage.transport._port = HeldBack(port, banner[:cut], banner[cut:])
            n_lines = len(sim.received_lines)
            with pytest.raises(StageResetError, match="reset unexpectedly"):
                stage.move_to(6.0, 6.0)
            assert not any(line.startswith("G1") for line in sim.received_lines[n_lines:])


def test_a_reset_while_stopping_still_requires_homing(sim_rig: Rig) -> None:
    sim = SimController(time_scale=TIME_SCALE, homing=False)
    with contextlib.ExitStack() as stack:
        rig = attach(sim_rig.kind, sim, stack)
        with rig.stage() as stage:
            stage.move_to(5.0, 5.0)
            armed = [True]

            def brown_out_at_the_hold(data: bytes) -> None:
                if armed[0] and data == b"!":
                    armed[0] = False
                    sim.trigger_reset()  # position lost before our own soft reset

            stage.transport.listeners.append(brown_out_at_the_hold)
            stage.stop()
            with pytest.raises(StageResetError, match=r"call home\(\) first"):
                stage.move_to(6.0, 6.0)
            stage.unlock()  # (this controller has no homing cycle)
            assert stage.move_to(6.0, 6.0).x == pytest.approx(6.0, abs=0.005)


@pytest.mark.parametrize(
    ("move", "match"),
    [
        ((math.inf, 1.0, None, None), r"x=inf mm is outside the limit x in \[0, 20\] mm"),
        ((1.0, -math.inf, None, None), r"y=-inf mm is outside the limit y in \[0, 20\] mm"),
        ((1.0, 1.0, math.nan, None), r"theta=nan ° is outside the limit theta in \[-90, 90\]"),
        ((1.0, 1.0, None, math.nan), r"feed=nan mm/min is outside .*max_feed=4000"),
        ((1.0, 1.0, None, math.inf), r"feed=inf mm/min is outside .*max_feed=4000"),
        ((1.0, 1.0, None, 4000.001), r"feed=4000\.001 mm/min is outside .*max_feed=4000"),
        ((1.0, 1.0, None, 0.0), r"feed=0\.0 mm/min is outside the limit 0 < feed"),
        (("1", None, None, None), r"y=None is not a number"),
    ],
)
def test_non_finite_or_excessive_requests_are_refused_before_sending(
    inproc: Rig, move: tuple[Any, Any, Any, Any], match: str
) -> None:
    with homed(inproc) as stage:
        sent = sent_bytes(stage)
        x, y, theta, feed = move
        with pytest.raises(LimitError, match=match):
            stage.move_to(x, y, theta, feed=feed)
        assert sent == b""


def test_spy_around_a_non_device_url_is_refused_with_what_to_do_instead() -> None:
    # pyserial's spy:// opens what it wraps as a native serial device, so it cannot wrap
    # sim:// (or socket://, loop://); say so instead of "No such file or directory"
    with pytest.raises(StageConfigError, match=r"spy:// wraps a device path.*'sim://x'.*--pty"):
        GrblStage("spy://sim://x", limits=LIMITS, **FAST).open()


def test_a_write_that_times_out_raises_a_timeout_naming_the_command(inproc: Rig) -> None:
    import serial

    with homed(inproc) as stage:
        port = stage.transport._port
        assert port is not None
        real_write = port.write

        def stalled(data: bytes) -> int:  # e.g. flow control holding CTS low
            if data.startswith(b"G1"):
                raise serial.SerialTimeoutException("Write timeout")
            return real_write(data)

        port.write = stalled
        with pytest.raises(StageTimeoutError, match=r"writing 'G1 X3\.0000 Y4\.0000.*timed out"):
            stage.move_to(3.0, 4.0)
        port.write = real_write
        stage.home()
        assert stage.move_to(3.0, 4.0).y == pytest.approx(4.0, abs=0.005)


def test_lost_status_reports_during_a_move_time_out_naming_the_move(inproc: Rig) -> None:
    with homed(inproc) as stage:
        inproc.sim.faults.set(drop_byte_rate=1.0, corrupt="status")
        with pytest.raises(StageTimeoutError, match=r"reply to '\?' .* during 'G1 X9\.0000"):
            stage.move_to(9.0, 9.0)
        inproc.sim.faults.clear()
        stage.home()
        assert stage.move_to(9.0, 9.0).x == pytest.approx(9.0, abs=0.005)


def test_a_second_ctrl_c_while_stopping_leaves_the_stage_refusing_moves_until_homed(
    inproc: Rig,
) -> None:
    sim = SimController(time_scale=1.0, max_rate_mm_min={"X": 600.0, "Y": 600.0})
    with contextlib.ExitStack() as stack:
        rig = attach("inproc", sim, stack)
        with homed(rig, time_scale=1.0, home_timeout_s=5.0) as stage:
            sent = sent_bytes(stage)
            real_read = stage.transport.read_line
            calls = itertools.count()

            def interrupted(timeout: float) -> str | None:
                if b"G1" in sent and next(calls) in (2, 3):  # in the move, then in stop()
                    raise KeyboardInterrupt
                return real_read(timeout)

            stage.transport.read_line = interrupted  # type: ignore[method-assign]
            with pytest.raises(KeyboardInterrupt):
                stage.move_to(20.0, 20.0, feed=500)  # 3.4 s
            stage.transport.read_line = real_read  # type: ignore[method-assign]
            assert b"\x18" not in sent  # the stop never got to its reset
            n_lines = len(sim.received_lines)
            with pytest.raises(StageResetError, match=r"interrupted.*call home\(\) first"):
                stage.move_to(2.0, 3.0)
            assert not any(line.startswith("G1") for line in sim.received_lines[n_lines:])
            stage.home()  # stops what the controller still holds, then homes
            assert stage.move_to(2.0, 3.0).distance_to(Position(2.0, 3.0, 0.0)) <= 0.005


def test_a_feed_option_that_is_not_a_number_is_a_config_error() -> None:
    with pytest.raises(StageConfigError, match=r"GrblStage option feed: feed='fast'"):
        GrblStage("sim://x", limits=LIMITS, feed="fast")  # type: ignore[arg-type]
