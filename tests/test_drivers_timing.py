"""GrblStage on slow machines and real controllers' timing (issue 18, items 7-10).

The slow machine of the issue: ``$120=10`` mm/s² at F4000, where a feed hold takes seconds
to decelerate; homing at a slow seek rate over a long travel; status polling at the rate
GRBL asks for; a port another program cannot open behind our back.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import re
import sys
import time
from collections.abc import Iterator

import pytest
from stagekit import FAST, ManualClock, Rig, attach, sent_bytes

import drivers.sim as dsim
from drivers.base import Position
from drivers.errors import PortBusyError, StageAlarmError, StageTimeoutError
from drivers.grbl import GrblStage
from drivers.grbl_timing import hold_bound_s, homing_bound
from drivers.sim import SimController

#: The slow machine of the issue: $120=10 mm/s² (GRBL's default) on X and Y.
SLOW = dict(accel_mm_s2={"X": 10.0, "Y": 10.0}, homing=False)
WIDE = {"x": (0.0, 300.0), "y": (0.0, 300.0), "max_feed": 5000.0}


@contextlib.contextmanager
def slow_rig(kind: str, time_scale: float, **sim_options: object) -> Iterator[Rig]:
    with contextlib.ExitStack() as stack:
        sim = SimController(time_scale=time_scale, **{**SLOW, **sim_options})
        rig = attach(kind, sim, stack)
        rig.options["limits"] = WIDE
        yield rig


def wait_until(predicate, timeout: float = 10.0) -> None:
    """Test synchronisation (not a timing assertion): wait until ``predicate()``."""
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, "the simulated machine never got there"
        time.sleep(0.002)


# ------------------------------------------------------------ 7: stop waits for the hold
@pytest.mark.parametrize("kind", ["inproc", "pty"])
def test_stop_on_a_slow_machine_waits_for_the_hold_and_keeps_the_position(kind: str) -> None:
    # 100 mm at F4000 with 10 mm/s²: at mid-move the stage runs at ~30 mm/s and the hold
    # needs ~3 s (simulated) to stop, longer than the reset timeout (0.5 s wall here, the
    # fixed wait of before): a reset then would come mid-motion, ALARM:3, position lost
    with slow_rig(kind, time_scale=0.25) as rig:
        sim = rig.sim
        with rig.stage() as stage:
            stage.move_to(100.0, 0.0, feed=4000, wait=False)
            wait_until(lambda: sim.reported_position[0] >= 45.0)
            speed = stage.status().feed
            decel_wall = hold_bound_s(speed, 10.0) * stage.time_scale
            assert decel_wall > stage.reset_timeout_s  # (why this machine is slow)
            stage.stop()
            assert sim.state == "Idle"  # the hold completed before the reset: no ALARM:3
            assert not any(m.startswith("ALARM") for m in stage.messages)
            x = stage.position().x
            assert x == pytest.approx(sim.true_position[0], abs=1e-3)  # position kept
            assert 45.0 < x < 100.0
            assert stage.move_to(50.0, 1.0, feed=4000).y == pytest.approx(1.0, abs=0.005)


def test_ctrl_c_on_a_slow_machine_keeps_the_position_no_homing_needed() -> None:
    with slow_rig("inproc", time_scale=0.25) as rig:
        sim = rig.sim
        with rig.stage() as stage:
            real_read = stage.transport.read_line

            def interrupted(timeout: float) -> str | None:
                if sim.reported_position[0] >= 45.0:
                    stage.transport.read_line = real_read  # type: ignore[method-assign]
                    raise KeyboardInterrupt
                return real_read(timeout)

            stage.transport.read_line = interrupted  # type: ignore[method-assign]
            with pytest.raises(KeyboardInterrupt):
                stage.move_to(100.0, 0.0, feed=4000)
            assert sim.state == "Idle"
            assert stage.position().x == pytest.approx(sim.true_position[0], abs=1e-3)
            # no alarm, no homing: the stage moves on from where the hold stopped it
            assert stage.move_to(40.0, 0.0, feed=4000).x == pytest.approx(40.0, abs=0.005)


def test_a_hold_that_never_completes_is_given_up_after_its_deceleration_bound() -> None:
    clock = ManualClock()  # frozen after the hold: the stage never stops decelerating
    sim = SimController(time_scale=0.02, clock=clock, **SLOW)
    with contextlib.ExitStack() as stack:
        rig = attach("inproc", sim, stack)
        with rig.stage(limits=WIDE) as stage:
            stage.move_to(100.0, 0.0, feed=4000, wait=False)
            clock.t += 1.0 * sim.time_scale  # 1 s (simulated) of acceleration: 10 mm/s
            sent = sent_bytes(stage)
            stage.stop()
            assert sent.index(b"!") < sent.index(b"\x18")  # it did reset, in the end
            assert sim.state == "Alarm"  # a reset mid-hold: ALARM:3, as on GRBL
            bound = 1.5 * hold_bound_s(600.0, 10.0) * 0.02 + 0.5 + stage._poll_gap()
            assert any(re.search(rf"feed hold did not complete within {bound:.2f} s "
                                 r"\(last Hold:1 at F600", m) for m in stage.messages)
            with pytest.raises(StageAlarmError, match="ALARM:3"):
                stage.move_to(1.0, 1.0)


def test_the_hold_bound_is_the_speed_over_the_slowest_acceleration() -> None:
    assert hold_bound_s(4000.0, 10.0) == pytest.approx(4000 / 60 / 10)
    assert hold_bound_s(1254.0, 10.0) == pytest.approx(2.09)  # the machine
    assert hold_bound_s(0.0, 10.0) == 0.0
    assert hold_bound_s(100.0, 0.0) == float("inf")


# ---------------------------------------------------- 8: homing timeout from the settings
def test_homing_bound_from_grbl_settings_covers_seek_locate_and_pull_off() -> None:
    # GRBL 1.1h's defaults: $25=500 seek, $24=25 feed, $27=1 pull-off, $26=250 ms, 200 mm
    s = {24: 25.0, 25: 500.0, 26: 250.0, 27: 1.0, 110: 500.0, 120: 10.0, 130: 200.0}
    b = homing_bound(s)
    assert b is not None
    v_seek, v_feed = 500 / 60, 25 / 60
    per_axis = (1.5 * 200 / v_seek + 2 * 1 / v_seek + 10 * 1 / v_feed
                + 4 * (0.25 + 2 * v_seek / 10))
    assert b.seconds == pytest.approx(per_axis)
    assert "$25=500" in b.explanation and "$130=200" in b.explanation
    # grblHAL's cycles ($44 = Z, $45 = X|Y): the slowest axis of each cycle counts once
    s3 = {**s, 111: 500.0, 112: 500.0, 121: 10.0, 122: 10.0, 131: 200.0, 132: 50.0,
          44: 4.0, 45: 3.0, 46: 0.0}
    z = 1.5 * 50 / v_seek + 2 / v_seek + 10 / v_feed + 4 * (0.25 + 2 * v_seek / 10)
    assert homing_bound(s3).seconds == pytest.approx(per_axis + z)
    # GRBL (no $44..): every axis its own cycle, which bounds Z-then-XY and any grouping
    s3.pop(44), s3.pop(45), s3.pop(46)
    assert homing_bound(s3).seconds == pytest.approx(2 * per_axis + z)
    assert homing_bound({130: 200.0}) is None  # no $24/$25: nothing to derive it from


def test_a_slow_homing_that_needs_more_than_60_s_is_not_cut_off() -> None:
    # seek 100 mm/min from 200 mm away: more than two minutes of homing on the machine
    ts = 0.004
    sim = SimController(time_scale=ts, homing_rate_mm_min=100.0, homing_feed_mm_min=25.0,
                        homing_pulloff_mm=1.0, homing_debounce_ms=250.0, homing=True)
    with contextlib.ExitStack() as stack:
        rig = attach("inproc", sim, stack)
        opts = {k: v for k, v in rig.options.items() if k != "home_timeout_s"}
        with GrblStage(rig.url, limits=WIDE, unlock_on_open=True, **opts) as stage:
            stage.move_to(200.0, 150.0, feed=5000)
            before = sim.motion_time_s
            assert stage.home().x == pytest.approx(0.0, abs=0.005)
            needed = sim.motion_time_s - before  # simulated seconds the cycle took
            assert needed > 60.0
            assert stage.home_timeout() > needed * ts  # the derived bound covers it


def test_a_homing_that_hangs_times_out_in_bounded_time_naming_the_command() -> None:
    sim = SimController(time_scale=0.004, homing=True)
    with contextlib.ExitStack() as stack:
        rig = attach("inproc", sim, stack)
        opts = {k: v for k, v in rig.options.items() if k != "home_timeout_s"}
        with GrblStage(rig.url, limits=WIDE, **opts) as stage:
            sim.faults.set(homing_stalls=True)
            timeout = stage.home_timeout()
            assert timeout < 60.0  # derived from the settings, at this time scale
            with pytest.raises(StageTimeoutError, match=(
                    rf"no reply to '\$H' within {timeout:.2f} s \(1\.5 x the .* s the cycle "
                    r"can take x time_scale 0\.004 .*seek \$25=3000 mm/min.*hangs")):
                stage.home()
            sim.faults.clear()
            assert sim.state == "Alarm"  # (the reset ended the cycle: ALARM:6)
            assert stage.home().x == pytest.approx(0.0, abs=0.005)


def test_homing_timeout_is_60_s_without_settings_and_as_given_when_given() -> None:
    sim = SimController(time_scale=0.02, homing=False)
    with contextlib.ExitStack() as stack:
        rig = attach("inproc", sim, stack)
        opts = {k: v for k, v in rig.options.items() if k != "home_timeout_s"}
        with GrblStage(rig.url, limits=WIDE, read_settings=False, **opts) as stage:
            assert stage.home_timeout() == 60.0
        with GrblStage(rig.url, limits=WIDE, **{**opts, "home_timeout_s": 7.0}) as stage:
            assert stage.home_timeout() == 7.0


# ----------------------------------------------------- 9: poll rate and arrival by sync
def poll_times(stage: GrblStage) -> list[float]:
    """Monotonic times at which the stage sends a status query from now on."""
    times: list[float] = []
    stage.transport.listeners.append(lambda b: times.append(time.monotonic())
                                     if b == b"?" else None)
    return times


@pytest.mark.parametrize("sync", ["G4 P0", None])
def test_status_polls_past_the_predicted_end_never_exceed_the_poll_rate(sync) -> None:
    # the driver believes 10x the real acceleration: it predicts the end far too early and
    # waits (sync) or polls (no sync) through the rest of the 2 s (simulated) move
    with slow_rig("inproc", time_scale=0.25, accel_mm_s2={"X": 20.0, "Y": 20.0}) as rig:
        with rig.stage(accel_mm_s2=1000.0, sync_command=sync, adapt_prediction=False) as st:
            times = poll_times(st)
            t0 = time.monotonic()
            assert st.move_to(100.0, 0.0, feed=5000).x == pytest.approx(100.0,
                                                                abs=0.005)
            elapsed = time.monotonic() - t0
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert min(gaps) >= 1 / st.poll_rate_hz - 1e-3  # 5 Hz by default: GRBL's advice
    assert len(times) <= elapsed * st.poll_rate_hz + 2


def test_arrival_is_the_sync_reply_not_a_poll(inproc: Rig) -> None:
    # a short move: the driver sends G4 P0 after it and takes its ok as the arrival;
    # the one status poll is the read-back, however late the prediction
    with inproc.stage() as stage:
        n = len(inproc.sim.received_lines)
        polls = stage.stats["status_polls"]
        pos = stage.move_to(3.0, 4.0)
        assert pos.distance_to(Position(3.0, 4.0, 0.0)) <= 0.005
        assert inproc.sim.received_lines[n:] == ["G1 X3.0000 Y4.0000 F4000.000", "G4 P0"]
        assert stage.stats["status_polls"] - polls == 1
        assert stage.stats["syncs"] == 1


def test_a_long_move_with_sync_is_not_polled_before_its_predicted_end() -> None:
    # 60 mm on the slow machine: ~5 s (simulated); before, a heartbeat every 0.25 s
    with slow_rig("inproc", time_scale=0.25) as rig, rig.stage() as stage:
        times = poll_times(stage)
        t0 = time.monotonic()
        predicted = stage.predict_move_s(stage.position(), Position(60.0, 0.0), 4000)
        times.clear()
        assert stage.move_to(60.0, 0.0, feed=4000).x == pytest.approx(60.0, abs=0.005)
        assert len(times) == 1 and times[0] >= t0 + predicted * stage.time_scale * 0.99


@pytest.fixture
def inproc() -> Iterator[Rig]:
    with contextlib.ExitStack() as stack:
        sim = SimController(time_scale=0.02, homing=False)
        yield attach("inproc", sim, stack)


def test_the_sim_answers_g4_when_the_motion_before_it_is_complete() -> None:
    clock = ManualClock()
    sim = SimController(time_scale=1.0, clock=clock, homing=False)
    sim.connect()
    sim.host_read(4096, 0.0)
    sim.host_write(b"G1 X10 F600\nG4 P0.5\nG1 X0\n")  # 1 s of motion, a 0.5 s dwell
    assert sim.host_read(4096, 0.0) == b"ok\r\n"  # the G1 only: G4 holds up the parser
    clock.t += 1.2
    assert sim.host_read(4096, 0.0) == b"" and sim.received_lines[-1] == "G4 P0.5"
    clock.t += 0.4  # the dwell has ended: its ok, then the next line is parsed
    assert sim.host_read(4096, 0.0) == b"ok\r\nok\r\n"
    assert sim.received_lines[-1] == "G1 X0"


def test_the_sim_homes_in_seek_pull_off_locate_pull_off_with_debounces() -> None:
    clock = ManualClock()
    sim = SimController(time_scale=1.0, clock=clock, homing_rate_mm_min=600.0,
                        homing_feed_mm_min=30.0, homing_pulloff_mm=2.0,
                        homing_debounce_ms=100.0)
    sim.connect()
    sim.host_write(b"$X\nG1 X50 F6000\n")
    clock.t += 5.0
    sim.host_read(4096, 0.0)
    sim.host_write(b"$H\n")
    # 50 mm at 10 mm/s, two 2 mm pull-offs at 10 mm/s, 2 mm at 0.5 mm/s, 4 x 0.1 s
    needed = 50 / 10 + 2 * 2 / 10 + 2 / 0.5 + 4 * 0.1
    clock.t += needed - 0.01
    assert sim.state == "Home" and b"ok" not in sim.host_read(4096, 0.0)
    clock.t += 0.02
    assert sim.host_read(4096, 0.0) == b"ok\r\n" and sim.state == "Idle"
    assert {k: sim.settings()[k] for k in (24, 25, 26, 27)} == {
        24: 30.0, 25: 600.0, 26: 100, 27: 2.0}
    sim.host_write(b"$25=1200\n$24=-1\n")
    assert sim.host_read(4096, 0.0) == b"ok\r\nerror:4\r\n"
    assert sim.homing_rate_mm_min == 1200.0


def test_a_sync_command_the_controller_refuses_is_reported_naming_it(inproc: Rig) -> None:
    with inproc.stage(sync_command="G4 P-1") as stage:
        with pytest.raises(Exception, match=r"'G4 P-1' \(the wait for 'G1 X1\.0000.*"
                                            r"rejected: error:4.*sync_command=None"):
            stage.move_to(1.0, 1.0)


# ---------------------------------------------- 10: the lock holds against plain openers
def _open_as_another_user(path: str) -> int:
    """errno of a plain (non-exclusive) open of ``path`` by an unprivileged process, 0 if
    it opened. Root ignores TIOCEXCL, so as root the opener runs as nobody."""
    pid = os.fork()
    if pid == 0:  # the child: only system calls, then _exit
        code = 0
        try:
            if os.geteuid() == 0:
                os.setgid(65534)
                os.setuid(65534)
            os.close(os.open(path, os.O_RDWR | os.O_NOCTTY))
        except OSError as exc:
            code = exc.errno or 1
        os._exit(code)
    return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="TIOCEXCL is Linux's")
def test_the_exclusive_open_also_refuses_a_plain_opener_of_the_pty() -> None:
    sim = SimController(time_scale=0.02, homing=False)
    with dsim.PtyServer(sim) as server:
        path = server.path
        assert path is not None
        os.chmod(path, 0o666)  # (so that the unprivileged opener may open it at all)
        assert _open_as_another_user(path) == 0  # not held: anyone may open it
        with GrblStage(path, limits=WIDE, **FAST, time_scale=0.02) as stage:
            assert _open_as_another_user(path) == 16  # EBUSY: a terminal cannot steal replies
            assert stage.move_to(2.0, 2.0).x == pytest.approx(2.0, abs=0.005)
            with pytest.raises(PortBusyError, match="already open elsewhere"):
                GrblStage(path, limits=WIDE, **FAST).open()  # (flock: exclusive openers)
        assert _open_as_another_user(path) == 0  # closed: the lock is gone with it
