"""The Safe Z rule: the pure planner (drivers.safez) and every driver that sends its legs."""

from __future__ import annotations

import itertools
import re
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

import drivers.sim as dsim
from drivers.base import Position
from drivers.errors import LimitError, StageConfigError
from drivers.gcode import GcodeStage
from drivers.grbl import GrblStage
from drivers.head import Head, Nozzle
from drivers.safez import below_safe_z, check_plan_is_safe, is_sideways, plan_move
from drivers.sim.marlin import MarlinSim
from drivers.sim.smoothie import SmoothieSim

TIME_SCALE = 0.02
LIMITS = {"x": (0.0, 200.0), "y": (0.0, 200.0), "theta": (-180.0, 180.0),
          "z": (0.0, 50.0), "max_feed": 6000.0}
HEAD = {"safe_z": 45.0, "z_feed": 1500.0,
        "low_zones": [{"name": "bottom_camera", "x": [100.0, 140.0], "y": [30.0, 60.0]}]}
_names = itertools.count()


def one_head() -> Head:
    return Head.from_mapping(HEAD)


def axes(x: float, y: float, z: float, a: float = 0.0) -> dict[str, float]:
    return {"X": x, "Y": y, "Z": z, "A": a}


# ---------------------------------------------------------------------------- the planner
def test_a_sideways_move_below_safe_z_rises_travels_then_goes_down() -> None:
    legs = plan_move(one_head(), axes(10, 10, 5), axes(150, 20, 8, 90))
    assert [leg.kind for leg in legs] == ["rise", "travel", "lower"]
    assert legs[0].axes == axes(10, 10, 45)            # straight up, nothing sideways
    assert legs[1].axes == axes(150, 20, 45, 90)       # sideways at safe Z, turning on the way
    assert legs[2].axes == axes(150, 20, 8, 90)


def test_a_move_that_does_not_go_sideways_goes_straight_down_or_up() -> None:
    assert [leg.kind for leg in plan_move(one_head(), axes(10, 10, 45), axes(10, 10, 2))] \
        == ["move"]
    assert [leg.kind for leg in plan_move(one_head(), axes(10, 10, 2), axes(10, 10, 2, 30))] \
        == ["move"]  # turning the nozzle on the slide


def test_above_safe_z_a_sideways_move_is_one_line() -> None:
    legs = plan_move(one_head(), axes(10, 10, 48), axes(90, 10, 48))
    assert [leg.kind for leg in legs] == ["travel"]


def test_a_low_move_inside_the_zone_goes_straight_and_outside_is_refused() -> None:
    head = one_head()
    legs = plan_move(head, axes(110, 40, 10), axes(130, 50, 10), low=True)
    assert [leg.kind for leg in legs] == ["low"]
    with pytest.raises(LimitError, match=r"its end is outside every low zone.*bottom_camera"
                                         r".*nothing was sent"):
        plan_move(head, axes(110, 40, 10), axes(150, 50, 10), low=True)
    with pytest.raises(LimitError, match="its start is outside"):
        plan_move(head, axes(10, 40, 10), axes(120, 50, 10), low=True)
    with pytest.raises(LimitError, match="needs a low zone"):
        plan_move(Head(45.0), axes(10, 40, 10), axes(12, 40, 10), low=True)


def test_nozzles_sharing_one_z_axis_rise_to_the_balance_point() -> None:
    # LumenPnP: one Z motor, N1 goes down as Z grows, N2 as Z falls; both up at Z = 29.5
    head = Head(29.5, (Nozzle("N1", "Z", -1, 59.0, "A"), Nozzle("N2", "Z", 1, 0.0, "B")))
    assert head.safe_range("Z") == pytest.approx((29.5, 29.5))
    start = {"X": 10, "Y": 10, "Z": 50.0, "A": 0, "B": 0}  # N1 at z 9 (down), N2 at z 50
    assert below_safe_z(head, start) == [("N1", 9.0)]
    legs = plan_move(head, start, {**start, "X": 100.0, "Z": 29.5})
    assert [leg.kind for leg in legs] == ["rise", "travel"]
    assert legs[0].axes["Z"] == pytest.approx(29.5)
    assert not below_safe_z(head, legs[0].axes)


def test_a_head_whose_nozzles_can_never_all_be_safe_is_a_config_error() -> None:
    with pytest.raises(StageConfigError, match="no position of axis Z keeps every nozzle"):
        Head(40.0, (Nozzle("N1", "Z", -1, 59.0), Nozzle("N2", "Z", 1, 0.0)))


_coord = st.floats(0.0, 200.0, allow_nan=False)
_height = st.floats(0.0, 50.0, allow_nan=False)


@given(st.tuples(_coord, _coord, _height), st.tuples(_coord, _coord, _height),
       st.floats(1.0, 49.0))
def test_no_planned_sideways_leg_starts_or_ends_below_safe_z(
    a: tuple[float, float, float], b: tuple[float, float, float], safe: float,
) -> None:
    head = Head(safe)
    start, target = axes(*a), axes(*b)
    legs = plan_move(head, start, target)
    check_plan_is_safe(head, start, legs)  # (raises if a sideways leg is low)
    if legs:
        assert legs[-1].axes == pytest.approx(target)
    here = start
    for leg in legs:
        if is_sideways(here, leg.axes):
            assert not below_safe_z(head, here) and not below_safe_z(head, leg.axes)
        here = leg.axes


# ------------------------------------------------------------------------- every driver
def _grbl(url: str, **kw: Any) -> GrblStage:
    return GrblStage(url, time_scale=TIME_SCALE, banner_timeout_s=0.05, command_timeout_s=0.5,
                     status_timeout_s=0.2, reset_timeout_s=0.5, home_timeout_s=2.0, **kw)


def _marlin(url: str, **kw: Any) -> GcodeStage:
    return GcodeStage(url, time_scale=TIME_SCALE, banner_timeout_s=0.5, command_timeout_s=0.5,
                      home_timeout_s=2.0, **kw)


@pytest.fixture(params=["grbl", "marlin", "smoothieware"])
def rig(request: pytest.FixtureRequest) -> Iterator[tuple[Any, Any]]:
    """A homed stage with a head (nozzle on Z, θ on A) and its simulator (Z homes up)."""
    kind = request.param
    sim_cls = {"grbl": dsim.SimController, "marlin": MarlinSim,
               "smoothieware": SmoothieSim}[kind]
    sim = sim_cls(time_scale=TIME_SCALE, axes="XYZA", home={"Z": 50.0},
                  travel={"X": (0, 200), "Y": (0, 200)})
    name = f"safez{next(_names)}"
    dsim.register(name, sim)
    if kind == "grbl":
        stage: Any = _grbl(f"sim://{name}", limits=LIMITS, head=HEAD)
    else:
        dialect = ({"base": "smoothieware", "position_query": "M114.2"}
                   if kind == "smoothieware" else "marlin")
        stage = _marlin(f"sim://{name}", limits=LIMITS, head=HEAD, dialect=dialect)
    try:
        stage.open()
        stage.home()
        yield stage, sim
    finally:
        stage.close()
        dsim.unregister(name)


def _motion_lines(sim: Any) -> list[str]:
    return [ln for ln in sim.received_lines if re.match(r"G[01]\b", ln)]


def _z_while_sideways(lines: list[str], z0: float) -> list[float]:
    """The lowest commanded Z of every line that moves X or Y (replaying the lines)."""
    z, out = z0, []
    for ln in lines:
        m = re.search(r"\bZ(-?[\d.]+)", ln)
        z_end = float(m.group(1)) if m else z
        if re.search(r"\b[XY]-?[\d.]", ln):
            out.append(min(z, z_end))
        z = z_end
    return out


def test_at_z5_with_safe_z45_move_to_never_drags_the_nozzle_sideways(
    rig: tuple[Any, Any],
) -> None:
    # issue 24 item 4: two move_to calls moved the nozzle 128 mm sideways at Z 5
    stage, sim = rig
    stage.move_to(0.0, 0.0, z=5.0)
    before = len(_motion_lines(sim))
    stage.move_to(128.0, 0.0)
    pos = stage.move_to(0.0, 0.0)
    lines = _motion_lines(sim)[before:]
    assert lines[0].startswith("G1 Z45")
    assert min(_z_while_sideways(lines, 5.0)) >= 45.0
    assert pos.z == pytest.approx(45.0) and sim.true_position[:2] == pytest.approx((0, 0))
    assert stage.at_safe_z()


def test_a_move_with_a_height_rises_travels_and_goes_down_there(rig: tuple[Any, Any]) -> None:
    stage, sim = rig
    stage.move_to(20.0, 20.0, z=5.0)
    pos = stage.move_to(60.0, 30.0, 90.0, z=8.0)
    assert (pos.x, pos.y, pos.theta, pos.z) == pytest.approx((60.0, 30.0, 90.0, 8.0))
    assert pos.axis("Z") == pytest.approx(8.0)
    lines = _motion_lines(sim)[-3:]
    assert [ln.split()[1][0] for ln in lines] == ["Z", "X", "Z"]
    assert "A90.0000" in lines[1]  # the nozzle turns while travelling at safe Z


def test_a_low_move_outside_the_zone_is_refused_before_anything_is_sent(
    rig: tuple[Any, Any],
) -> None:
    stage, _ = rig
    stage.move_to(120.0, 40.0, z=10.0)  # over the bottom camera, at its focus height
    assert stage.move_to(125.0, 45.0, low=True).z == pytest.approx(10.0)
    sent = bytearray()
    stage.transport.listeners.append(sent.extend)
    with pytest.raises(LimitError, match="outside every low zone"):
        stage.move_to(150.0, 45.0, low=True)
    assert sent == b""
    with pytest.raises(LimitError, match=r"z=60\.0 mm is outside the limit z"):
        stage.move_to(125.0, 45.0, z=60.0)
    assert sent == b""
    assert stage.rise_to_safe_z().z == pytest.approx(45.0)


def test_a_stage_without_a_head_moves_x_y_theta_as_before() -> None:
    sim = dsim.SimController(time_scale=TIME_SCALE, axes="XYZA")
    dsim.register("safez-nohead", sim)
    try:
        limits = {k: v for k, v in LIMITS.items() if k != "z"}
        with _grbl("sim://safez-nohead", limits=limits) as stage:
            stage.home()
            assert stage.move_to(12.0, 8.0, 20.0) == Position(12.0, 8.0, 20.0)
            assert _motion_lines(sim)[-1] == "G1 X12.0000 Y8.0000 A20.0000 F6000.000"
            with pytest.raises(LimitError, match="no Z axis configured"):
                stage.move_to(1.0, 1.0, z=3.0)
            with pytest.raises(LimitError, match="needs a head"):
                stage.move_to(1.0, 1.0, low=True)
    finally:
        dsim.unregister("safez-nohead")


def test_head_configuration_errors_name_the_key() -> None:
    url = "sim://never-opened"
    with pytest.raises(StageConfigError, match="head.safe_z = 60 lies outside limits.z"):
        _grbl(url, limits=LIMITS, head={"safe_z": 60.0})
    with pytest.raises(StageConfigError, match="a head needs limits.z"):
        _grbl(url, limits={k: v for k, v in LIMITS.items() if k != "z"}, head=HEAD)
    with pytest.raises(StageConfigError, match="head: missing key 'safe_z'"):
        _grbl(url, limits=LIMITS, head={"z_feed": 100.0})
    with pytest.raises(StageConfigError, match="both a nozzle's Z axis and a rotation axis"):
        _grbl(url, limits=LIMITS, head=HEAD, theta_axis="Z")
    with pytest.raises(StageConfigError, match=r"nozzles\['N1'\].z_sign must be 1 or -1"):
        Head.from_mapping({"safe_z": 1.0, "nozzles": [{"name": "N1", "z_sign": 2}]})
    with pytest.raises(StageConfigError, match=r"low_zones\[0\]: missing key 'y'"):
        Head.from_mapping({"safe_z": 1.0, "low_zones": [{"x": [0, 1]}]})


def test_two_nozzles_on_a_shared_z_are_configuration() -> None:
    # N1 down as Z grows from the balance point 25, N2 down as it falls; A and B turn them
    head = {"safe_z": 25.0, "z_feed": 1500.0, "nozzles": [
        {"name": "N1", "z_axis": "Z", "z_sign": -1, "z_offset": 50.0, "rotation_axis": "A"},
        {"name": "N2", "z_axis": "Z", "z_sign": 1, "z_offset": 0.0, "rotation_axis": "B"}]}
    limits = {**LIMITS, "z": (0.0, 50.0)}
    sim = MarlinSim(time_scale=TIME_SCALE, axes="XYZAB", home={"Z": 25.0})
    dsim.register("safez-two", sim)
    try:
        with _marlin("sim://safez-two", limits=limits, head=head) as stage:
            stage.home()
            assert stage.nozzle is not None and stage.nozzle.name == "N1"
            assert stage.move_to(30.0, 30.0, 45.0, z=10.0).axis("Z") == pytest.approx(40.0)
            stage.select_nozzle("N2")
            pos = stage.move_to(60.0, 30.0, 90.0, z=12.0)  # rises to the balance point first
            assert (pos.z, pos.theta, pos.axis("Z"), pos.axis("A")) == \
                pytest.approx((12.0, 90.0, 12.0, 45.0))
            lines = _motion_lines(sim)
            assert lines[-3].startswith("G1 Z25") and "B90.0000" in lines[-2]
    finally:
        dsim.unregister("safez-two")


def test_after_a_stop_the_nozzle_can_still_be_raised_but_not_moved_sideways(
    rig: tuple[Any, Any],
) -> None:
    stage, sim = rig
    stage.move_to(30.0, 30.0, z=5.0)
    stage.stop()
    if not stage._needs_home:  # GRBL kept its position through hold and reset: still usable
        assert stage.rise_to_safe_z().z == pytest.approx(45.0)
        return
    with pytest.raises(Exception, match="home"):
        stage.move_to(60.0, 30.0)
    before = len(_motion_lines(sim))
    pos = stage.rise_to_safe_z(force=True)
    assert pos.z == pytest.approx(45.0) and sim.true_position[:2] == pytest.approx((30, 30))
    assert [ln.split()[1][0] for ln in _motion_lines(sim)[before:]] == ["Z"]


def test_plan_lines_gives_the_lines_move_to_sends_without_a_port() -> None:
    # a constructed, never opened stage: what `calib cell --dry-run` prints and checks
    stage = _marlin("sim://never-opened", limits=LIMITS, head=HEAD)
    start = stage.axes_at(10.0, 10.0, 0.0, z=5.0)
    plan = stage.plan_lines(start, 150.0, 20.0, 90.0, z=8.0)
    assert [(kind, line) for kind, line, _ in plan] == [
        ("rise", "G1 Z45.0000 F1500.000"),
        ("travel", "G1 X150.0000 Y20.0000 A90.0000 F6000.000"),
        ("lower", "G1 Z8.0000 F1500.000")]
    assert plan[-1][2] == {"X": 150.0, "Y": 20.0, "A": 90.0, "Z": 8.0}
    with pytest.raises(LimitError, match="outside every low zone"):
        stage.plan_lines(plan[-1][2], 10.0, 10.0, low=True)
    with pytest.raises(LimitError, match=r"x=250\.0 mm is outside"):
        stage.plan_lines(start, 250.0, 10.0)
    assert not stage.is_open


def test_a_move_sends_the_lines_plan_lines_gives(rig: tuple[Any, Any]) -> None:
    stage, sim = rig
    pos = stage.move_to(10.0, 10.0, 0.0, z=5.0)
    plan = stage.plan_lines(dict(pos.axes), 150.0, 20.0, 90.0, z=8.0)
    before = len(_motion_lines(sim))
    stage.move_to(150.0, 20.0, 90.0, z=8.0)
    assert _motion_lines(sim)[before:] == [line for _, line, _ in plan]
