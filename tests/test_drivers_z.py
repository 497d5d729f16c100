"""GrblStage with a nozzle Z axis and a 4th axis, on the simulator or a real port.

``pytest --stage-port /dev/ttyUSB0 --stage-z Z0,Z1 [--stage-theta A0,A1]`` runs these on a
real GRBL / grblHAL controller: the nozzle moves between Z0 and Z1 (work coordinates; Z1 is
safe Z) over the 20 x 20 mm square of ``--stage-workspace``; the 4th-axis test turns A
within A0..A1 and needs a controller that reports four axes. Without ``--stage-z`` (or
``--stage-theta``) those tests are skipped with the reason on a real port.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator
from typing import Any

import pytest
from stagekit import LIMITS, TIME_SCALE, Rig, attach, real_rig

from drivers.errors import LimitError
from drivers.grbl import GrblStage
from drivers.sim import SimController

SIM_Z = (0.0, 20.0)  # the simulator's nozzle range here (Z travel 0..50, homed at 20)


@pytest.fixture(params=["inproc", "pty"])
def zrig(request: pytest.FixtureRequest) -> Iterator[tuple[Rig, tuple[float, float]]]:
    """A rig with the Z range the tests may use: the simulator (XYZA, both transports) or
    the real port of --stage-port with --stage-z."""
    cfg = request.config
    if cfg.getoption("--stage-port"):
        if request.param == "pty":
            pytest.skip("--stage-port given: the Z tests run once, on the real port")
        z = cfg.getoption("--stage-z")
        if z is None:
            pytest.skip("--stage-port without --stage-z Z0,Z1: no Z range known to be safe "
                        "to move in on this machine")
        if not z[0] < z[1]:
            raise pytest.UsageError(f"--stage-z: expected Z0 < Z1, got {z}")
        yield real_rig(cfg), z
        return
    with contextlib.ExitStack() as stack:
        sim = SimController(time_scale=TIME_SCALE, axes="XYZA", home={"Z": 20.0})
        yield attach(request.param, sim, stack), SIM_Z


def _stage(rig: Rig, z: tuple[float, float], *, theta: tuple[float, float] | None = None,
           **kw: Any) -> GrblStage:
    limits = dict(rig.options.get("limits", LIMITS))
    limits.pop("theta", None)
    if theta is not None:
        limits["theta"] = theta
    limits["z"] = z
    (x0, y0), (x1, y1) = rig.p(10, 10), rig.p(20, 20)
    head = {"safe_z": z[1], "z_feed": 600.0,
            "low_zones": [{"name": "zone", "x": [x0, x1], "y": [y0, y1]}]}
    opts = {k: v for k, v in rig.options.items() if k != "limits"}
    stage = GrblStage(rig.url, limits=limits, head=head, **{**opts, **kw})
    stage.open()
    home = rig.home if rig.home is not None else stage.settings.get(22) == 1
    if home:
        stage.home()
    return stage


def _z_words(sent: bytearray) -> list[tuple[bool, float | None]]:
    """(moves x or y, Z word) of every G1 line sent."""
    out = []
    for line in sent.decode("ascii", "replace").splitlines():
        if re.search(r"\bG1\b", line):
            m = re.search(r"\bZ(-?[\d.]+)", line)
            out.append((bool(re.search(r"\b[XY]-?[\d.]", line)),
                        None if m is None else float(m.group(1))))
    return out


def test_a_z_move_reads_back_the_nozzle_height(zrig: tuple[Rig, tuple[float, float]]) -> None:
    rig, z = zrig
    with _stage(rig, z) as stage:
        stage.move_to(*rig.p(5, 5), z=z[1])
        for target in (z[0], (z[0] + z[1]) / 2, z[1]):
            pos = stage.move_z(target)
            assert pos.z == pytest.approx(target, abs=stage.arrival_tolerance_mm)
            assert pos.axis("Z") is not None
        assert stage.at_safe_z()


def test_a_sideways_move_from_low_rises_to_safe_z_first(
    zrig: tuple[Rig, tuple[float, float]],
) -> None:
    rig, z = zrig
    with _stage(rig, z) as stage:
        stage.move_to(*rig.p(5, 5), z=z[0])
        sent = bytearray()
        stage.transport.listeners.append(sent.extend)
        pos = stage.move_to(*rig.p(15, 15))
        words = _z_words(sent)
        assert words[0] == (False, pytest.approx(z[1]))  # Z alone, up to safe Z
        assert all(zw is None for sideways, zw in words if sideways)  # travel keeps it
        assert (pos.x, pos.y) == pytest.approx(rig.p(15, 15), abs=stage.arrival_tolerance_mm)
        assert pos.z == pytest.approx(z[1], abs=stage.arrival_tolerance_mm)


def test_a_low_move_leaving_its_zone_is_refused_before_sending(
    zrig: tuple[Rig, tuple[float, float]],
) -> None:
    rig, z = zrig
    with _stage(rig, z) as stage:
        stage.move_to(*rig.p(12, 12), z=z[0])
        assert stage.move_to(*rig.p(18, 18), low=True).z == pytest.approx(
            z[0], abs=stage.arrival_tolerance_mm)
        sent = bytearray()
        stage.transport.listeners.append(sent.extend)
        with pytest.raises(LimitError, match="outside every low zone"):
            stage.move_to(*rig.p(5, 18), low=True)
        assert sent == b""
        stage.rise_to_safe_z()


def test_the_4th_axis_turns_and_reads_back(zrig: tuple[Rig, tuple[float, float]],
                                           request: pytest.FixtureRequest) -> None:
    rig, z = zrig
    theta = (-90.0, 90.0)
    if rig.kind == "real":
        theta = request.config.getoption("--stage-theta")
        if theta is None:
            pytest.skip("--stage-port without --stage-theta A0,A1: the 4th axis is not known "
                        "to be free to turn on this machine")
    probe = _stage(rig, z)
    try:
        st = probe.status()
        n = len(st.mpos or st.wpos or ())
    finally:
        probe.close()
    if n < 4:
        pytest.skip(f"the controller reports {n} axes (X, Y, Z): it has no 4th axis")
    with _stage(rig, z, theta=theta) as stage:
        mid = (theta[0] + theta[1]) / 2
        for target in (mid + (theta[1] - mid) / 2, mid):
            pos = stage.move_to(*rig.p(10, 10), target, z=z[1])
            assert pos.theta == pytest.approx(target, abs=stage.arrival_tolerance_mm)
            assert pos.axis("A") == pytest.approx(target, abs=stage.arrival_tolerance_mm)


def _run_as_real_port(sim: SimController, *args: str) -> str:
    import os
    import subprocess
    import sys
    from pathlib import Path

    import drivers.sim as dsim

    root = Path(__file__).resolve().parent.parent
    with dsim.PtyServer(sim) as server:
        proc = subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
             str(root / "tests" / "test_drivers_z.py"), "--stage-port", server.path,
             "--stage-workspace=-30,-30", "-k", "not as_real_port",
             "-W", "error::drivers.errors.StageWarning", *args],
            capture_output=True, text=True, timeout=120, cwd=root,
            env={**os.environ, "PYTHONPATH": str(root / "tests")},
        )
    return proc.stdout + proc.stderr


@pytest.mark.slow
def test_the_z_tests_run_as_real_port_tests_and_skip_with_reasons() -> None:
    # a stock-like grblHAL with four axes ($22=0, machine coordinates <= 0), then a 3-axis
    # GRBL without --stage-theta, then neither range given
    travel = {"X": (-300.0, 0.0), "Y": (-300.0, 0.0), "Z": (-50.0, 0.0)}
    home = {"X": -20.0, "Y": -20.0, "Z": -5.0}
    hal = SimController(time_scale=0.1, homing=False, axes="XYZA", firmware="grblhal",
                        travel=travel, home=home)
    out = _run_as_real_port(hal, "--stage-z=-15,-5", "--stage-theta=-45,45")
    assert re.search(r"\b4 passed, 4 skipped\b", out), out  # (the pty copies: once only)
    assert any(re.match(r"G1 Z-5\.0000", ln) for ln in hal.received_lines), hal.received_lines
    grbl = SimController(time_scale=0.1, homing=False, axes="XYZ", travel=travel, home=home)
    out = _run_as_real_port(grbl, "--stage-z=-15,-5")
    assert re.search(r"\b3 passed, 5 skipped\b", out) and "without --stage-theta" in out, out
    out = _run_as_real_port(SimController(time_scale=0.1, homing=False, axes="XYZ",
                                          travel=travel, home=home))
    assert re.search(r"\b8 skipped\b", out) and "without --stage-z" in out, out
