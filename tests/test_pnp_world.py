"""The simulated world: what the nozzle picks moves and turns with it; what it places stays."""

from __future__ import annotations

import math

import numpy as np
import pytest

import drivers.sim as dsim
from drivers import open_stage
from drivers.base import Limits
from drivers.sim.world import World, WorldObject


def _world():
    w = World(axis=(30.0, -5.0), runout=(0.03, 0.0), grip_radius_mm=0.5)
    w.add(WorldObject("slide", "tag36h11", 0, 2.0, 40.0, 30.0, 0.0, grip=(-3.0, 0.0)))
    return w


def test_a_picked_object_follows_the_head_and_turns_about_the_theta_axis():
    w = _world()
    head = np.array([37.0, 30.0]) - w.axis - w.runout  # tip over the grip point
    assert w.pick((head[0], head[1], 0.0)) == "slide"
    x, y, phi = w.pose_of("slide", (head[0] + 10, head[1], 0.0))
    assert (x, y, phi) == pytest.approx((50.0, 30.0, 0.0))
    # at θ = 90° the mark (3 mm from the grip) turns about the axis, runout included
    x, y, phi = w.pose_of("slide", (head[0], head[1], 90.0))
    axis = head + w.axis
    arm = np.array([40.0, 30.0]) - axis
    want = axis + np.array([-arm[1], arm[0]])
    assert (x, y) == pytest.approx(tuple(want)) and phi == pytest.approx(90.0)


def test_a_placed_object_stays_and_nothing_is_picked_out_of_reach():
    w = _world()
    head = np.array([37.0, 30.0]) - w.axis - w.runout
    w.pick((head[0], head[1], 0.0))
    w.place((head[0] + 5, head[1] + 1, 30.0))
    pose = w.pose_of("slide", (0.0, 0.0, 0.0))
    assert pose == w.pose_of("slide", (100.0, 50.0, 10.0))
    assert not w.carrying()
    assert w.pick((0.0, 0.0, 0.0)) is None and w.events[-1] == ("pick", None, (0.0, 0.0, 0.0))


def test_vacuum_m_codes_sent_through_the_driver_pick_and_place():
    sim = dsim.SimController(axes="XYZA", homing=False, time_scale=0.001)
    w = _world()
    w.attach(sim)
    dsim.register("pnp-world-test", sim)
    try:
        lim = Limits(x=(0, 100), y=(0, 100), theta=(-360, 360), max_feed=6000)
        with open_stage("grbl", "sim://pnp-world-test", limits=lim, time_scale=0.001) as st:
            head = np.array([37.0, 30.0]) - w.axis - w.runout
            st.move_to(float(head[0]), float(head[1]), 0.0)
            st._command("M8")
            assert w.objects["slide"].carried
            st.move_to(float(head[0]) + 10, float(head[1]), 90.0)
            st._command("M9")
        o = w.objects["slide"]
        assert not o.carried and o.phi_deg == pytest.approx(90.0, abs=0.01)
        assert math.hypot(o.x - (40.0 + 10), o.y - 30.0) > 1.0  # turned about the axis
    finally:
        dsim.unregister("pnp-world-test")


def test_world_state_round_trips():
    w = _world()
    w.pick((7.0 - 0.03, 35.0, 0.0))
    w2 = World(axis=w.axis, runout=w.runout)
    w2.load_state(w.to_dict())
    assert w2.objects["slide"] == w.objects["slide"] and w2.vacuum


def test_the_mirrored_lens_distorts_the_flipped_image_as_the_lens_does_the_image():
    from calib.lens import Lens
    from calib.observe import mirrored_lens

    lens = Lens.nominal((640, 480), cx=300.0, cy=250.0, k1=-0.05, k2=0.01, p1=0.0004,
                        p2=-0.0006)
    m = mirrored_lens(lens, 640)
    rng = np.random.default_rng(0)
    ideal = rng.uniform([0, 0], [639, 479], (20, 2))
    flip = np.column_stack([639 - ideal[:, 0], ideal[:, 1]])
    want = lens.distort(ideal)
    got = m.distort(flip)
    np.testing.assert_allclose(np.column_stack([639 - got[:, 0], got[:, 1]]), want, atol=1e-9)
