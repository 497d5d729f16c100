"""The simulated GRBL controller on its own: protocol, motion timing, faults, transports."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import serial
from hypothesis import given
from hypothesis import strategies as st

import drivers.sim as dsim
from drivers.errors import StageConfigError
from drivers.grbl_protocol import classify, parse_status
from drivers.motion import move_profile, trapezoid
from drivers.sim import Faults, SimController


class ManualClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def talk(sim: SimController, data: bytes) -> list[str]:
    """Send bytes, return the lines the controller answered so far."""
    sim.host_write(data)
    out = sim.host_read(1 << 16, 0.0)
    return [ln for ln in out.decode("ascii", "replace").split("\r\n") if ln]


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


@pytest.fixture
def sim(clock: ManualClock) -> SimController:
    s = SimController(clock=clock, homing=False)
    s.connect()
    s.host_read(1 << 16, 0.0)  # banner
    return s


# ---------------------------------------------------------------------- motion model
@given(
    length=st.just(0.0) | st.floats(min_value=1e-6, max_value=1e3),
    v=st.floats(min_value=0.1, max_value=1e3),
    a=st.floats(min_value=0.1, max_value=1e4),
)
def test_trapezoid_covers_the_length_monotonically_and_inverts(
    length: float, v: float, a: float
) -> None:
    p = trapezoid(length, v, a)
    ts = np.linspace(0.0, p.duration, 50)
    d = np.array([p.distance_at(t) for t in ts])
    assert np.all(np.diff(d) >= -1e-9 * max(1.0, length))
    assert d[-1] == pytest.approx(length)
    assert p.v_peak <= v * (1 + 1e-12)
    for t in ts[1:-1:7]:
        back = p.time_at_distance(p.distance_at(t))
        assert back == pytest.approx(t, abs=1e-12 + 1e-6 * p.duration)


def test_short_move_is_a_triangle_and_long_move_cruises() -> None:
    short = trapezoid(1.0, 100.0, 100.0)  # cannot reach 100 mm/s within 1 mm
    assert short.t_cruise == 0.0 and short.v_peak == pytest.approx(10.0)
    assert short.duration == pytest.approx(0.2)
    long = trapezoid(100.0, 10.0, 100.0)
    assert long.v_peak == 10.0 and long.duration == pytest.approx(100 / 10 + 10 / 100)


def test_per_axis_rate_limits_the_path_speed() -> None:
    # 45° move, X limited to 60 mm/min = 1 mm/s: path speed <= 1/cos45 = 1.414 mm/s
    p = move_profile([10.0, 10.0], 6000.0, [60.0, 6000.0], [1e6, 1e6])
    assert p.v_peak == pytest.approx(np.sqrt(2.0))


# ------------------------------------------------------------------------- protocol
def test_status_report_shows_state_mpos_feed_and_wco(sim: SimController) -> None:
    (line,) = talk(sim, b"?")
    st_ = parse_status(line)
    assert st_ is not None and st_.state == "Idle"
    assert st_.mpos == (0.0, 0.0, 0.0, 0.0) and st_.wco == (0.0, 0.0, 0.0, 0.0)


def test_ok_comes_at_once_while_the_move_runs(sim: SimController, clock: ManualClock) -> None:
    assert talk(sim, b"G1 X10 F600\n") == ["ok"]
    assert sim.state == "Run"
    clock.t += 0.5
    st_ = parse_status(talk(sim, b"?")[0])
    assert st_ is not None and st_.state == "Run" and 0 < st_.mpos[0] < 10
    clock.t += 5.0
    st_ = parse_status(talk(sim, b"?")[0])
    assert st_ is not None and st_.state == "Idle" and st_.mpos[0] == 10.0


@pytest.mark.parametrize(
    ("line", "code"),
    [
        (b"G5 X1\n", 20),  # unsupported G-code
        (b"G1 X1\n", 22),  # no feed yet
        (b"G0 X\n", 2),  # missing number
        (b"10\n", 1),  # number without letter
        (b"G0 X1 X2\n", 25),  # repeated word
        (b"G0 G1 X1\n", 21),  # two motion commands
        (b"G0 B1\n", 20),  # no B axis
        (b"$Q\n", 3),  # unknown $ command
    ],
)
def test_bad_lines_get_grbl_error_codes(sim: SimController, line: bytes, code: int) -> None:
    reply = talk(sim, line)
    assert reply == [f"error:{code}"]
    assert classify(reply[0]).text  # readable message


def test_alarm_lock_refuses_gcode_until_unlocked(clock: ManualClock) -> None:
    sim = SimController(clock=clock)  # homing enabled: powers up locked
    sim.connect()
    assert "[MSG:'$H'|'$X' to unlock]" in talk(sim, b"")
    assert talk(sim, b"G0 X1\n") == ["error:9"]
    assert talk(sim, b"$X\n") == ["[MSG:Caution: Unlocked]", "ok"]
    assert talk(sim, b"G0 X1\n") == ["ok"]


def test_homing_ok_arrives_when_the_cycle_is_done(clock: ManualClock) -> None:
    sim = SimController(clock=clock, homing_rate_mm_min=600.0, homing_pulloff_mm=0.0,
                        homing_debounce_ms=0.0, homing_overhead_s=0.5)
    sim.connect()
    talk(sim, b"")
    assert talk(sim, b"$H\n") == []
    assert sim.state == "Home"
    clock.t += 0.6
    assert talk(sim, b"") == ["ok"] and sim.state == "Idle"


def test_feed_hold_decelerates_then_holds_and_resume_finishes(
    sim: SimController, clock: ManualClock
) -> None:
    talk(sim, b"G1 X100 F3000\n")
    clock.t += 1.0
    talk(sim, b"!")
    assert sim.state == "Hold:1"
    x_hold = sim.reported_position[0]
    clock.t += 1.0
    assert sim.state == "Hold:0"
    x_stopped = sim.reported_position[0]
    assert x_hold < x_stopped < 100.0  # v^2 / 2a of ramp-down travel
    assert x_stopped - x_hold == pytest.approx((50.0**2) / (2 * 1000.0), rel=1e-6)
    talk(sim, b"~")
    clock.t += 10.0
    assert sim.state == "Idle" and sim.reported_position[0] == pytest.approx(100.0)


def test_reset_in_motion_alarms_3_and_reset_when_held_keeps_position(
    sim: SimController, clock: ManualClock
) -> None:
    talk(sim, b"G1 X100 F3000\n")
    clock.t += 0.5
    lines = talk(sim, b"\x18")
    assert lines[0] == "ALARM:3" and lines[1].startswith("Grbl 1.1h")
    talk(sim, b"$X\n")
    talk(sim, b"G1 X50 F3000\n")
    clock.t += 0.5
    talk(sim, b"!")
    clock.t += 1.0
    lines = talk(sim, b"\x18")
    assert lines[0].startswith("Grbl") and "ALARM:3" not in lines
    assert sim.state == "Idle"


def test_motion_time_accumulates_the_profile_durations(
    sim: SimController, clock: ManualClock
) -> None:
    talk(sim, b"G1 X30 Y40 F6000\n")
    talk(sim, b"G0 X0 Y0\n")  # queued behind the first
    clock.t += 100.0
    p1 = move_profile([30, 40, 0, 0], 6000, sim._rate, sim._accel).duration
    p2 = move_profile([-30, -40, 0, 0], np.inf, sim._rate, sim._accel).duration
    assert sim.motion_time_s == pytest.approx(p1 + p2)


def test_time_scale_runs_moves_faster_but_reports_simulated_seconds(
    clock: ManualClock,
) -> None:
    sim = SimController(clock=clock, homing=False, time_scale=0.01)
    sim.connect()
    talk(sim, b"G1 X10 F600\n")  # 1 s of simulated motion plus ramps
    clock.t += 0.0105  # ~1.05 simulated s
    assert sim.state == "Idle"
    assert sim.motion_time_s == pytest.approx(1.0 + 10.0 / 1000.0)


def test_wpos_reports_subtract_the_work_offset(clock: ManualClock) -> None:
    sim = SimController(clock=clock, homing=False, status_mask=0, wco={"X": 10.0})
    sim.connect()
    talk(sim, b"")
    talk(sim, b"G0 X5\n")  # work X5 = machine X15
    clock.t += 10.0
    st_ = parse_status(talk(sim, b"?")[0])
    assert st_ is not None and st_.wpos[0] == 5.0 and sim.reported_position[0] == 15.0


def test_g10_l20_sets_the_work_offset(sim: SimController, clock: ManualClock) -> None:
    talk(sim, b"G0 X20\n")
    clock.t += 10.0
    talk(sim, b"G10 L20 P1 X0\n")
    st_ = parse_status(talk(sim, b"?")[0])
    assert st_ is not None and st_.wco[0] == 20.0


def test_planner_full_holds_the_ok_back(clock: ManualClock) -> None:
    sim = SimController(clock=clock, homing=False, planner_blocks=2)
    sim.connect()
    talk(sim, b"")
    oks = talk(sim, b"G1 X1 F60\nG1 X2\nG1 X3\nG1 X4\n")
    assert oks == ["ok", "ok", "ok"]  # one executing, two queued, the 4th waits
    clock.t += 1.2
    assert talk(sim, b"") == ["ok"]


# --------------------------------------------------------------------------- faults
def test_lost_steps_move_the_true_position_but_not_the_report(
    sim: SimController, clock: ManualClock
) -> None:
    sim.faults.set(lost_steps_mm=0.1)
    talk(sim, b"G1 X10 Y0 F3000\n")
    talk(sim, b"G1 X10 Y10\n")
    clock.t += 10.0
    assert sim.reported_position[:2] == (10.0, 10.0)
    assert sim.true_position[:2] == pytest.approx((9.9, 9.9))


def test_repeatability_scatters_each_move_without_accumulating(
    sim: SimController, clock: ManualClock
) -> None:
    sim.faults.set(repeatability_mm=0.002, seed=3)
    ends = []
    for i in range(200):
        talk(sim, b"G1 X10 Y5 F3000\n" if i % 2 == 0 else b"G1 X12 Y6\n")
        clock.t += 10.0
        if i % 2 == 0:
            assert sim.reported_position[:2] == (10.0, 5.0)
            ends.append(sim.true_position[:2])
    err = np.array(ends) - [10.0, 5.0]
    assert np.all(np.abs(err.mean(axis=0)) < 0.0006)  # ~4σ/√100: no drift
    assert np.all((0.0016 < err.std(axis=0)) & (err.std(axis=0) < 0.0024))


def test_homing_clears_lost_steps(sim: SimController, clock: ManualClock) -> None:
    sim.homing_enabled = True
    sim.faults.set(lost_steps_mm=0.5)
    talk(sim, b"G1 X10 F3000\n")
    clock.t += 10.0
    talk(sim, b"$H\n")
    clock.t += 10.0
    assert sim.true_position == sim.reported_position == (0.0, 0.0, 0.0)


def test_garbling_status_only_leaves_replies_intact(sim: SimController) -> None:
    sim.faults.set(garble_byte_rate=0.5, corrupt="status", seed=1)
    assert talk(sim, b"G0 X1\n") == ["ok"]
    assert parse_status(talk(sim, b"?")[0]) is None


def test_dropped_bytes_shorten_the_output(sim: SimController) -> None:
    sim.faults.set(drop_byte_rate=0.5, seed=2)
    sim.host_write(b"$$\n")
    out = sim.host_read(1 << 16, 0.0)
    assert 0 < len(out) < 0.75 * sum(len(s) + 2 for s in sim.sent_lines)


def test_missing_and_delayed_ok(sim: SimController, clock: ManualClock) -> None:
    sim.faults.set(missing_ok_rate=1.0)
    assert talk(sim, b"G0 X1\n") == []
    sim.faults.set(missing_ok_rate=0.0, ok_delay_s=2.0)
    assert talk(sim, b"G0 X2\n") == []
    clock.t += 2.0
    assert talk(sim, b"") == ["ok"]


def test_alarm_mid_move_halts_at_the_configured_fraction(
    sim: SimController, clock: ManualClock
) -> None:
    sim.faults.set(alarm_mid_move=1, mid_move_fraction=0.5)
    talk(sim, b"G1 X100 F6000\n")
    clock.t += 100.0
    lines = talk(sim, b"")
    assert lines == ["ALARM:1", "[MSG:Reset to continue]"]
    assert sim.state == "Alarm" and 0.0 < sim.reported_position[0] < 100.0
    assert talk(sim, b"G0 X0\n") == []  # critical alarm: nothing but a reset is answered


def test_disconnect_mid_move_takes_the_link_down(sim: SimController, clock: ManualClock) -> None:
    sim.faults.set(disconnect_mid_move=True)
    talk(sim, b"G1 X100 F6000\n")
    clock.t += 100.0
    with pytest.raises(dsim.SimDisconnected):
        sim.host_read(1, 0.0)
    sim.connect()
    assert sim.link_up


def test_spontaneous_reset_loses_position(sim: SimController, clock: ManualClock) -> None:
    talk(sim, b"G0 X30\n")
    clock.t += 10.0
    sim.trigger_reset()
    lines = talk(sim, b"")
    assert lines[0].startswith("Grbl 1.1h")
    assert sim.reported_position[0] == 0.0 and sim.true_position[0] == pytest.approx(30.0)


def test_slow_settling_rings_and_decays(sim: SimController, clock: ManualClock) -> None:
    sim.faults.set(settle_tau_s=0.1, settle_amplitude_mm=0.2, settle_reported=False)
    talk(sim, b"G1 X10 F3000\n")
    clock.t += trapezoid(10.0, 50.0, 1000.0).duration + 1e-6  # just after the end
    assert abs(sim.true_position[0] - 10.0) > 0.1
    assert sim.reported_position[0] == 10.0
    clock.t += 2.0
    assert sim.true_position[0] == pytest.approx(10.0, abs=1e-6)


def test_faults_can_be_replaced_at_run_time(sim: SimController) -> None:
    sim.faults = Faults(missing_ok_rate=1.0)
    assert talk(sim, b"G0 X1\n") == []
    with pytest.raises(StageConfigError, match="Faults instance"):
        sim.faults = {"missing_ok_rate": 1.0}  # type: ignore[assignment]


def test_bad_simulator_options_name_the_option() -> None:
    with pytest.raises(StageConfigError, match="time_scale must be > 0"):
        SimController(time_scale=0)
    with pytest.raises(StageConfigError, match="axes must be distinct letters"):
        SimController(axes="XXY")
    with pytest.raises(StageConfigError, match=r"travel: unknown axis \['B'\]"):
        SimController(travel={"B": (0, 1)})


# ------------------------------------------------------------------------ transports
def test_sim_url_talks_to_the_registered_controller() -> None:
    sim = SimController(homing=False)
    dsim.register("urltest", sim)
    try:
        port = serial.serial_for_url("sim://urltest", timeout=0.5)
        assert b"Grbl 1.1h" in port.read_until(b"help]\r\n")
        port.write(b"G0 X3\n")
        assert port.readline() == b"ok\r\n"
        assert sim.received_lines[-1] == "G0 X3"
        port.close()
    finally:
        dsim.unregister("urltest")


def test_unregistered_sim_url_creates_a_controller_with_query_options() -> None:
    port = serial.serial_for_url("sim://autocreated?time_scale=0.5&homing=0", timeout=0.5)
    try:
        sim = dsim.get("autocreated")
        assert sim.time_scale == 0.5 and not sim.homing_enabled
    finally:
        port.close()
        dsim.unregister("autocreated")
    with pytest.raises(serial.SerialException, match="unknown option 'speed'"):
        serial.serial_for_url("sim://x?speed=2")


def test_pty_server_serves_any_serial_client() -> None:
    sim = SimController(homing=False, time_scale=0.01)
    with dsim.PtyServer(sim) as server:
        port = serial.Serial(server.path, timeout=1.0)
        assert b"Grbl 1.1h" in port.read_until(b"help]\r\n")  # reset when opened
        port.write(b"G0 X1\n?")
        lines = [port.readline(), port.readline()]
        assert b"ok\r\n" in lines and any(ln.startswith(b"<") for ln in lines)
        port.close()


def test_module_main_prints_the_pty_path_and_serves() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "drivers.sim", "--pty", "--no-homing",
         "--fault", "lost_steps_mm=0.01"],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        path = proc.stdout.readline().strip()  # type: ignore[union-attr]
        assert path.startswith("/dev/")
        port = serial.Serial(path, timeout=2.0)
        port.read_until(b"help]\r\n")
        port.write(b"?")
        assert port.readline().startswith(b"<Idle|MPos:")
        port.close()
    finally:
        proc.terminate()
        assert proc.wait(timeout=5) == 0


def test_module_main_serves_tcp_for_socket_urls() -> None:
    proc = subprocess.Popen([sys.executable, "-m", "drivers.sim", "--tcp", "0", "--no-homing"],
                            stdout=subprocess.PIPE, text=True)
    try:
        url = proc.stdout.readline().strip()  # type: ignore[union-attr]
        assert url.startswith("socket://127.0.0.1:")
        port = serial.serial_for_url(url, timeout=2.0)
        port.write(b"?G0 X1\n")
        assert port.readline().startswith(b"<Idle|MPos:")
        assert port.readline() == b"ok\r\n"
        port.close()
    finally:
        proc.terminate()
        assert proc.wait(timeout=5) == 0


def test_module_main_rejects_an_unknown_fault() -> None:
    r = subprocess.run([sys.executable, "-m", "drivers.sim", "--pty", "--fault", "bogus=1"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "NAME one of" in r.stderr
