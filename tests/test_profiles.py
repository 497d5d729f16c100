"""Each controller profile against the simulated controller that speaks its dialect."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from typing import Any

import pytest

import drivers.sim as dsim
from drivers.errors import StageConfigError
from drivers.profiles import PROFILES, get_profile
from drivers.sim.world import Obstacle, World, WorldObject

TIME_SCALE = 0.02
FAST = {"banner_timeout_s": 0.3, "command_timeout_s": 1.0, "home_timeout_s": 3.0,
        "time_scale": TIME_SCALE}
_names = itertools.count()
SLIDE_TOP = 10.0  # the slide's surface: its pick height


def _limits(name: str) -> dict[str, Any]:
    if name == "lumenpnp":
        return {}  # the profile brings the stock machine's travel
    return {"x": (0.0, 200.0), "y": (0.0, 200.0), "z": (0.0, 50.0), "max_feed": 6000.0}


def _head(name: str) -> dict[str, Any]:
    zone = [{"name": "bottom_camera", "x": [100.0, 140.0], "y": [30.0, 60.0]}]
    if name == "lumenpnp":
        return {"low_zones": zone}  # safe_z from the profile (the balance point)
    return {"safe_z": 45.0, "low_zones": zone}


@pytest.fixture(params=sorted(PROFILES))
def machine(request: pytest.FixtureRequest) -> Iterator[tuple[Any, Any, World, Any]]:
    """(profile, stage, world, simulator) with a slide lying on the bed."""
    profile = get_profile(request.param)
    kw: dict[str, Any] = {"time_scale": TIME_SCALE}
    if profile.name != "lumenpnp":
        kw["home"] = {"Z": 50.0}
        kw["travel"] = {"X": (0.0, 200.0), "Y": (0.0, 200.0), "Z": (0.0, 50.0)}
    sim = profile.simulator(**kw)
    world = World(axis=(0.0, 0.0), grip_radius_mm=1.0, **profile.world_options())
    world.add(WorldObject("slide", "tag36h11", 0, 2.0, 40.0, 30.0, 0.0, top_z=SLIDE_TOP,
                          footprint_mm=(25.0, 10.0)))
    world.obstacles.append(Obstacle("feeder", (60.0, 80.0), (0.0, 100.0), 25.0))
    world.attach(sim)
    name = f"profile{next(_names)}"
    dsim.register(name, sim)
    stage = profile.open_stage(f"sim://{name}", limits=_limits(profile.name),
                               head=_head(profile.name), **FAST)
    try:
        stage.home()
        yield profile, stage, world, sim
    finally:
        stage.close()
        dsim.unregister(name)


def _vacuum(stage: Any, on: bool) -> None:
    for name in ("pump", "vacuum"):
        if name in stage.actuators:
            stage.actuate(name, on)


def test_each_profile_picks_carries_and_places_the_slide_in_its_dialect(
    machine: tuple[Any, Any, World, Any],
) -> None:
    profile, stage, world, sim = machine
    pos = stage.position()
    assert pos.z is not None and pos.theta is not None
    assert [a for a, _ in pos.axes] == list(stage.axis_letters)
    stage.move_to(40.0, 30.0, 0.0, z=SLIDE_TOP + 5.0)  # above the slide: nothing to grip
    _vacuum(stage, True)
    assert not world.carrying()
    if stage.actuators["vacuum"].sense is not None:
        assert not stage.read_sensor("vacuum").holding  # vacuum on, nothing on the nozzle
    _vacuum(stage, False)
    stage.move_z(SLIDE_TOP - 0.2)  # down onto it (the nozzle's spring takes 0.2 mm)
    _vacuum(stage, True)
    assert world.carrying()
    if stage.actuators["vacuum"].sense is not None:
        reading = stage.read_sensor("vacuum")
        assert reading.holding, reading
    pos = stage.move_to(120.0, 45.0, 90.0, z=12.0)  # over the bottom camera, at focus
    assert (pos.x, pos.y, pos.theta, pos.z) == pytest.approx((120.0, 45.0, 90.0, 12.0))
    assert stage.move_to(125.0, 40.0, low=True).z == pytest.approx(12.0)
    assert world.pose_of("slide", sim.true_position)[:2] == pytest.approx((125.0, 40.0))
    assert world.collisions == []  # carried over the feeder at safe Z
    stage.move_to(40.0, 60.0, z=SLIDE_TOP)
    _vacuum(stage, False)
    assert not world.carrying()
    if stage.actuators["vacuum"].sense is not None:
        assert not stage.read_sensor("vacuum").holding
    assert stage.rise_to_safe_z().z >= stage.head.safe_z - 1e-6
    assert world.collisions == []
    assert stage.position().z == pytest.approx(stage.head.safe_z, abs=0.6)


def test_the_dialects_report_every_axis_as_their_firmware_does(
    machine: tuple[Any, Any, World, Any],
) -> None:
    profile, stage, _, sim = machine
    stage.move_to(12.0, 8.0, 30.0, z=20.0)
    replies = [ln for ln in sim.sent_lines if "X:" in ln or ln.startswith("<")]
    last = replies[-1]
    if profile.driver == "grbl":  # grblHAL: four coordinates in the status report
        assert last.startswith("<Idle|MPos:12.000,8.000,") and last.count(",") >= 3
        assert any(ln.startswith("GrblHAL ") for ln in sim.sent_lines)
    elif profile.name == "smoothieware-a":
        assert last.startswith("ok MCS: X:12.0000 Y:8.0000 Z:") and " A:30.0000" in last
    else:  # Marlin: the extra axes by their AXISn_NAME, then the step counts
        assert last.startswith("X:12.00 Y:8.00 Z:") and " A:30.00" in last and "Count" in last


def test_profile_defaults_come_with_their_reasons() -> None:
    for p in PROFILES.values():
        for key, _, reason in p.reasons():
            assert isinstance(reason, str), key
        assert all(r for k, _, r in p.reasons() if not k.endswith(".off")), p.name


def test_configuration_overrides_one_key_of_a_profile_actuator() -> None:
    p = get_profile("lumenpnp")
    opts = p.stage_options(limits={}, actuators={"vacuum": {"pump_fan": 2, "sense_channel": 2},
                                                 "blow_off": None})
    assert opts["actuators"]["vacuum"]["pump_fan"] == 2
    assert "blow_off" not in opts["actuators"]
    from drivers.actuators import actuators_from_mapping

    acts = actuators_from_mapping(opts["actuators"])
    assert acts["vacuum"].lines(True) == ("M106 P2 S255",)
    assert acts["vacuum"].sense is not None and acts["vacuum"].sense.read == (
        "M3426 G4 C2 I1 A110",)
    with pytest.raises(StageConfigError, match="head.safe_z is machine-specific"):
        get_profile("grblhal-xyza").stage_options(limits={}, head={"z_feed": 100.0})
    with pytest.raises(StageConfigError, match="unknown controller profile 'marlin'; "
                                               "profiles: grblhal-xyza, lumenpnp"):
        get_profile("marlin")
