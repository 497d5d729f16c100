"""The simulated controllers' dialects (grblHAL, Marlin LumenPnP-style, Smoothieware) and the
world they move: outputs, inputs, extra axes in their replies, pick height, collisions."""

from __future__ import annotations

from drivers.sim import SimController
from drivers.sim.marlin import MarlinSim
from drivers.sim.smoothie import SmoothieSim
from drivers.sim.world import Obstacle, World, WorldObject


class ManualClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def talk(sim: SimController, line: str) -> list[str]:
    """Send one line, return the lines the controller answered so far."""
    sim.host_write(line.encode("ascii") + b"\n")
    out = sim.host_read(1 << 16, 0.0)
    return [ln for ln in out.decode("ascii", "replace").split("\r\n") if ln]


def status(sim: SimController) -> str:
    sim.host_write(b"?")
    return sim.host_read(1 << 16, 0.0).decode("ascii").strip()


def started(sim: SimController) -> SimController:
    sim.connect()
    sim.host_read(1 << 16, 0.0)  # banner
    return sim


# ---------------------------------------------------------------------------- grblHAL
def test_grblhal_reports_four_axes_and_drives_its_aux_outputs_and_inputs() -> None:
    sim = started(SimController(clock=ManualClock(), homing=False, axes="XYZA",
                                firmware="grblhal"))
    assert any("[AXS:4:XYZA]" in ln for ln in talk(sim, "$I"))
    assert status(sim).startswith("<Idle|MPos:0.000,0.000,0.000,0.000|")
    assert talk(sim, "M8") == ["ok"] and "|A:F" in status(sim)
    assert talk(sim, "M64 P2") == ["ok"] and sim.io.get("aux2") == 1.0
    assert talk(sim, "M65 P2") == ["ok"] and sim.io.get("aux2") == 0.0
    sim.io.inputs["in0"] = lambda: 1.0
    assert talk(sim, "M66 P0 L0") == ["ok"]
    assert talk(sim, "$#=5399") == ["[PARAM:5399=1]", "ok"]
    assert "|In:1" in status(sim)
    assert talk(sim, "M64") == ["error:28"]  # no port


def test_grbl_1_1_has_no_aux_outputs() -> None:
    sim = started(SimController(clock=ManualClock(), homing=False))
    assert talk(sim, "M64 P0") == ["error:20"]
    assert talk(sim, "$#=5399") == ["error:3"]


# ----------------------------------------------------------------------------- Marlin
def test_marlin_m114_lists_the_extra_axes_by_name_and_m3426_answers_twice() -> None:
    clock = ManualClock()
    sim = started(MarlinSim(clock=clock, axes="XYZAB", homing=False))
    talk(sim, "G1 X1 Y2 Z3 A45 B-90 F6000")
    clock.t += 10.0
    reply = talk(sim, "M114")
    assert reply[0].startswith("X:1.00 Y:2.00 Z:3.00 A:45.00 B:-90.00") and "Count" in reply[0]
    sim.io.inputs["adc1"] = lambda: 16000.0
    assert talk(sim, "M3426 G4 C1 I1 A110") == ["ok V:16767 C:1 G:4 I:1", "ok"]
    assert talk(sim, "M3426 C1") == ["ok V:16000 C:1 G:1 I:0", "ok"]
    assert talk(sim, "M106 P1 S255") == ["ok"] and sim.io.get("fan1") == 255.0
    assert talk(sim, "M107 P1") == ["ok"] and sim.io.get("fan1") == 0.0
    assert talk(sim, "M42 P8 S255") == ["ok"] and sim.io.get("pin8") == 255.0


# ------------------------------------------------------------------------ Smoothieware
def test_smoothieware_m114_has_no_a_axis_but_m114_2_does() -> None:
    clock = ManualClock()
    sim = started(SmoothieSim(clock=clock, axes="XYZA", switches={"vacuum": ("M800", "M801")}))
    talk(sim, "G1 X1 Y2 Z3 A45 F6000")
    clock.t += 10.0
    assert talk(sim, "M114") == ["ok C: X:1.0000 Y:2.0000 Z:3.0000"]
    assert talk(sim, "M114.2") == ["ok MCS: X:1.0000 Y:2.0000 Z:3.0000 A:45.0000"]
    assert talk(sim, "M800") == ["ok"] and sim.io.get("vacuum") == 1.0
    assert talk(sim, "$S vacuum") == ["switch vacuum is 1"]  # (no ok)
    assert talk(sim, "M801") == ["ok"] and talk(sim, "$S vacuum") == ["switch vacuum is 0"]


def test_smoothieware_halts_after_an_error_until_m999() -> None:
    sim = started(SmoothieSim(clock=ManualClock(), axes="XYZA"))
    assert talk(sim, "G1 X1 F") == ["Error: Numeric value format is not valid or missing an "
                                    "expected value.", "Entering Alarm/Halt state"]
    assert talk(sim, "G1 X2 F100") == ["!!"]
    assert talk(sim, "M999")[-1] == "ok" and talk(sim, "M114")[0].startswith("ok C:")


# ----------------------------------------------------------------------------- the world
def _world_on(sim: SimController) -> World:
    w = World(axis=(0.0, 0.0), grip_radius_mm=1.0, vacuum_outputs=("flood",),
              sensor_input="in0", sensor_levels=(1.0, 0.0))
    w.add(WorldObject("slide", "tag36h11", 0, 2.0, 40.0, 30.0, top_z=10.0,
                      footprint_mm=(25.0, 10.0), thickness_mm=1.0))
    w.obstacles.append(Obstacle("feeder", (60.0, 80.0), (0.0, 100.0), 30.0))
    w.attach(sim)
    return w


def _go(sim: SimController, clock: ManualClock, line: str) -> None:
    assert talk(sim, line) == ["ok"], line
    clock.t += 20.0
    sim.host_read(1 << 16, 0.0)


def test_the_slide_is_picked_only_at_its_pick_height() -> None:
    clock = ManualClock()
    sim = started(SimController(clock=clock, homing=False, axes="XYZA", firmware="grblhal",
                                home={"Z": 50.0}))
    w = _world_on(sim)
    _go(sim, clock, "G0 X40 Y30 Z12")  # 2 mm above the slide
    _go(sim, clock, "M8")
    assert not w.carrying() and w.sensor_value() == 0.0
    _go(sim, clock, "M9")
    _go(sim, clock, "G0 Z9.8")  # on it (the nozzle's spring)
    _go(sim, clock, "M8")
    assert w.carrying() and w.sensor_value() == 1.0
    talk(sim, "M66 P0 L0")
    assert talk(sim, "$#=5399") == ["[PARAM:5399=1]", "ok"]  # the sensor, through grblHAL
    _go(sim, clock, "M9")
    assert not w.carrying() and w.sensor_value() == 0.0
    assert w.collisions == []


def test_carrying_the_slide_below_an_obstacle_s_top_is_a_collision_the_sim_reports() -> None:
    clock = ManualClock()
    sim = started(SimController(clock=clock, homing=False, axes="XYZA", home={"Z": 50.0}))
    w = _world_on(sim)
    _go(sim, clock, "G0 X40 Y30")
    _go(sim, clock, "G0 Z9.8")
    _go(sim, clock, "M8")
    _go(sim, clock, "G0 Z20")  # up, but below the feeder's 30 mm
    _go(sim, clock, "G0 X100")  # dragged through the feeder
    assert [(c.what, c.obstacle) for c in w.collisions] == [("slide on the nozzle", "feeder")]
    _go(sim, clock, "G0 Z45")
    _go(sim, clock, "G0 X40 Y60")  # over everything
    _go(sim, clock, "G0 Z2")  # straight down on the bed next to the slide: nothing there
    _go(sim, clock, "G0 Y45")  # sideways at 2 mm into the slide's place? it is carried
    assert len(w.collisions) == 1
    _go(sim, clock, "M9")  # put down at (40, 45)
    _go(sim, clock, "G0 X55")  # sideways out of it at the slide's height: the nozzle hits it
    assert [c.obstacle for c in w.collisions] == ["feeder", "slide"]


def test_a_grbl_reset_stops_the_coolant_and_drops_the_slide_grblhal_keeps_aux() -> None:
    clock = ManualClock()
    sim = started(SimController(clock=clock, homing=False, axes="XYZA", firmware="grblhal",
                                home={"Z": 50.0}))
    w = _world_on(sim)
    _go(sim, clock, "G0 X40 Y30")
    _go(sim, clock, "G0 Z9.8")
    _go(sim, clock, "M8")
    _go(sim, clock, "M64 P3")
    assert w.carrying()
    sim.host_write(b"\x18")  # soft reset (the driver's stop())
    assert not w.carrying() and sim.io.get("flood") == 0.0 and sim.io.get("aux3") == 1.0


def test_a_smoothieware_halt_switches_its_switches_off() -> None:
    sim = started(SmoothieSim(clock=ManualClock(), axes="XYZA",
                              switches={"vacuum": ("M800", "M801")}))
    talk(sim, "M800")
    assert sim.io.get("vacuum") == 1.0
    talk(sim, "M112")
    assert sim.io.get("vacuum") == 0.0 and talk(sim, "M800") == ["!!"]
