"""The cell solver and operations against synthetic observations with known links."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pnp_synth import observe, truth_links

from calib.errors import FrameMismatchError, InsufficientDataError
from calib.pnp.geometry import LINK_NAMES, CellLinks, rot
from calib.pnp.ops import CellCalibration, angle_from_corners
from calib.pnp.solve import solve_cell
from calib.transform import Points


def test_every_link_is_recovered_within_its_predicted_sigma():
    # 400 synthetic cells (~0.05 s each). Normalised errors have unit spread, a little
    # more where σ is estimated from few residuals (t-distributed: the tip circle's 8
    # points, ~1.09): every link within 0.85-1.2 (1σ of a spread over 400 draws: 3.5 %);
    # the nozzle offset's x and y pooled (1σ 2.5 %) within 0.94-1.10: a 10 % error in
    # its σ fails
    truth = truth_links()
    z = []
    for seed in range(400):
        obs, _ = observe(truth, seed=seed)
        sol = solve_cell(obs)
        # (the 12 links: a cell whose camera fit chose a keystone has its terms after them)
        z.append((sol.links.values[:12] - truth.values) / np.sqrt(np.diag(sol.links.cov))[:12])
    z = np.array(z)
    assert np.all(np.abs(z) < 5.5), dict(zip(LINK_NAMES, np.abs(z).max(0), strict=True))
    spread = np.sqrt((z**2).mean(0))
    assert np.all((spread > 0.85) & (spread < 1.2)), dict(zip(LINK_NAMES, spread, strict=True))
    nozzle = float(np.sqrt(np.mean(z[:, [LINK_NAMES.index("nozzle.x"),
                                          LINK_NAMES.index("nozzle.y")]] ** 2)))
    assert 0.94 < nozzle < 1.10, nozzle


def test_noise_free_observations_give_the_exact_links_and_closed_loops():
    truth = truth_links()
    obs, info = observe(truth, seed=1, stage_sigma=0.0, px_sigma=0.0)
    sol = solve_cell(obs, ransac_mm=None, )
    np.testing.assert_allclose(sol.links.values, truth.values, atol=1e-7)
    np.testing.assert_allclose(sol.arm_mm, info["q"], atol=1e-7)
    assert all(lp.norm_mm < 1e-7 for lp in sol.loops)
    assert sol.theta_gain == pytest.approx(1.0, abs=1e-9)
    assert sol.slip_mm == pytest.approx(0.0, abs=1e-7)


def test_a_slide_that_slipped_is_named_in_a_warning_and_breaks_the_loop_closure():
    truth = truth_links()
    obs, _ = observe(truth, seed=2, slip=(0.02, 0.0))
    sol = solve_cell(obs)
    assert sol.slip_mm == pytest.approx(0.02, abs=0.004)
    assert any("step 'slip'" in w and "vacuum" in w for w in sol.warnings)
    assert not sol.loops[0].ok and "nozzle_offset" in " ".join(sol.warnings)


def test_a_step_without_points_is_an_error_naming_the_step():
    truth = truth_links()
    obs, _ = observe(truth, seed=3)
    obs.look_uv, obs.look_s = obs.look_uv[:0], obs.look_s[:0]
    with pytest.raises(InsufficientDataError, match="step 'look'"):
        solve_cell(obs)


def test_links_round_trip_through_json_and_build_the_frame_graph():
    truth = truth_links()
    sol = solve_cell(observe(truth, seed=4)[0])
    back = CellLinks.from_dict(sol.links.to_dict())
    np.testing.assert_array_equal(back.values, sol.links.values)
    g = back.frame_graph(head_xy=(10.0, 20.0), theta_deg=30.0)
    # a tip point seen from the stage: s + a + R(θ) r
    p = g.get("stage", "tip").apply([0.0, 0.0])
    want = np.array([10.0, 20.0]) + back.nozzle_xy + rot(math.radians(30)) @ back.runout_xy
    np.testing.assert_allclose(p, want, atol=1e-12)
    assert g.path("downpixel", "uppixel") == ["downpixel", "head", "stage", "uppixel"]


def _cal(seed=5):
    truth = truth_links()
    sol = solve_cell(observe(truth, seed=seed)[0])
    return truth, CellCalibration(sol.links, stage_sigma_mm=sol.stage_sigma_mm)


def test_nozzle_over_puts_the_true_tip_on_the_point_the_head_camera_saw():
    truth, cal = _cal()
    s1 = np.array([50.0, 40.0])
    uv = np.array([100.0, 400.0])
    point = s1 + truth.head_T_downpixel.apply(uv)
    mv = cal.nozzle_over(Points(uv, "downpixel"), head_xy=s1, theta_deg=45.0)
    tip = mv.xy + truth.nozzle_xy + rot(math.radians(45)) @ truth.runout_xy
    err = np.linalg.norm(tip - point)
    assert err < 4 * np.hypot(*mv.sigma[:2])
    with pytest.raises(FrameMismatchError, match="downpixel"):
        cal.nozzle_over(Points(uv, "uppixel"), head_xy=s1)


def test_placement_loop_lands_parts_within_microns_and_as_predicted():
    truth, cal = _cal(seed=6)
    rng = np.random.default_rng(0)
    u, a, r = truth.stage_T_uppixel, truth.nozzle_xy, truth.runout_xy
    errs, preds = [], []
    for _ in range(40):
        off, prot = rng.uniform(-0.3, 0.3, 2), rng.uniform(-5, 5)
        s_m = np.array([150.0, 40.0]) - cal.links.nozzle_xy
        world = s_m + rng.normal(0, 0.001, 2) + a + r + off
        d = np.linalg.solve(u.linear, [math.cos(math.radians(prot)), math.sin(math.radians(prot))])
        uv = u.inverse().apply(world) + rng.normal(0, 0.01, 2)
        part = cal.part_on_nozzle(Points(uv, "uppixel"), head_xy=s_m, theta_deg=0.0,
                                  angle_px_deg=math.degrees(math.atan2(d[1], d[0])),
                                  uv_sigma_px=0.01)
        tgt, tdeg = rng.uniform(60, 100, 2), rng.uniform(-180, 180)
        mv = cal.place(part, target_xy=tgt, target_deg=tdeg)
        placed = mv.xy + rng.normal(0, 0.001, 2) + a + rot(math.radians(mv.theta_deg)) @ (r + off)
        errs.append(placed - tgt)
        preds.append(mv.sigma[:2])
        assert (prot + mv.theta_deg - tdeg + 180) % 360 - 180 == pytest.approx(0, abs=0.05)
    e = np.array(errs)
    rms = math.sqrt((e**2).sum(1).mean())
    assert rms < 0.005
    pred = math.sqrt((np.array(preds) ** 2).sum(1).mean())
    assert 0.4 < rms / pred < 2.5


def test_angle_from_corners_reads_the_printed_x_axis():
    c = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    assert angle_from_corners(c) == pytest.approx(0.0)
    r = rot(math.radians(30))
    assert angle_from_corners(c @ r.T) == pytest.approx(30.0)


@pytest.mark.parametrize(("gain", "warned"), [(1.03, True), (0.97, True), (1.012, True),
                                              (1.008, False), (0.992, False)])
def test_a_theta_axis_that_turns_more_or_less_than_commanded_is_warned_about(gain, warned):
    # the θ axis turning 3 % more (less) than commanded: wrong steps/degree; the warning
    # is given beyond 1 % (the gain is measured to ~1e-4 here)
    obs, _ = observe(truth_links(), seed=4, theta_gain=gain)
    sol = solve_cell(obs)
    assert sol.theta_gain == pytest.approx(gain, abs=0.001)
    said = [w for w in sol.warnings if w.startswith("step 'theta'")]
    if warned:
        assert said == [f"step 'theta': the mark turned {sol.theta_gain:.4f}° per commanded "
                        "degree (expected 1): check the θ axis steps/degree and its direction"]
    else:
        assert said == []


# ------------------------------------------------------------------ cameras with lenses
def _lenses():
    from calib.lens import Lens

    return {"down_lens": Lens.nominal((640, 480), k1=-0.05, p1=2e-4),
            "up_lens": Lens.nominal((640, 480), k1=0.03), "grid_n": 5,
            "down_span": (9.6, 6.6), "up_span": (8.8, 12.4)}


def test_a_lens_on_each_camera_is_fitted_and_every_link_is_exact_without_noise():
    truth = truth_links()
    lenses = _lenses()
    obs, _ = observe(truth, seed=1, stage_sigma=0.0, px_sigma=0.0, **lenses)
    sol = solve_cell(obs, ransac_mm=None)
    assert sol.steps["down"]["model"] == sol.steps["up"]["model"] == "lens_similarity"
    np.testing.assert_allclose(sol.links.values[:12], truth.values, atol=1e-9)
    assert sol.links.lens("down").k1 == pytest.approx(-0.05, abs=1e-9)
    assert sol.links.lens("down").p1 == pytest.approx(2e-4, abs=1e-9)
    assert sol.links.lens("up").k1 == pytest.approx(0.03, abs=1e-9)
    assert all(lp.norm_mm < 1e-7 for lp in sol.loops)
    # the same observations fitted without a lens: the plane fit is off by µm
    plain = solve_cell(obs, ransac_mm=None, model="similarity")
    assert plain.steps["down"]["rms_mm"] > 0.005 and not plain.links.lenses


def test_with_lenses_the_links_and_the_lens_coefficients_have_honest_sigma():
    # 16 synthetic cells with a lens on both cameras (~0.5 s each): the 12 links' errors
    # in σ pooled (192 values: 1σ of their RMS 5 %) within 0.85-1.2, none beyond 4.5
    truth = truth_links()
    lenses = _lenses()
    z, zk = [], []
    for seed in range(16):
        obs, _ = observe(truth, seed=100 + seed, **lenses)
        sol = solve_cell(obs, ransac_mm=None)
        sig = np.sqrt(np.diag(sol.links.cov))
        z.append((sol.links.values[:12] - truth.values) / sig[:12])
        k = sol.links.names.index("down.k1")
        zk.append((sol.links.values[k] + 0.05) / sig[k])
    z = np.array(z)
    assert np.all(np.abs(z) < 4.5), np.abs(z).max(0)
    pooled = float(np.sqrt(np.mean(z**2)))
    assert 0.85 < pooled < 1.2, (pooled, np.sqrt((z**2).mean(0)))
    assert 0.5 < float(np.sqrt(np.mean(np.square(zk)))) < 1.6


def test_operations_take_raw_pixels_through_the_lens_and_the_file_keeps_it():
    truth = truth_links()
    lenses = _lenses()
    obs, _ = observe(truth, seed=7, stage_sigma=0.0, px_sigma=0.0, **lenses)
    sol = solve_cell(obs, ransac_mm=None)
    back = CellLinks.from_dict(sol.links.to_dict())
    assert back.names == sol.links.names and [ln.camera for ln in back.lenses] == ["down", "up"]
    np.testing.assert_array_equal(back.values, sol.links.values)
    cal = CellCalibration(back, stage_sigma_mm=0.001)
    raw = np.array([600.0, 450.0])  # an image corner: 8 px of distortion
    ideal = lenses["down_lens"].undistort(raw)
    want = np.array([10.0, 20.0]) + truth.head_T_downpixel.apply(ideal)
    got = cal.downpixel_to_stage(Points(raw, "downpixel"), head_xy=(10.0, 20.0))
    np.testing.assert_allclose(got, want, atol=1e-8)
    got_up = cal.uppixel_to_stage(Points(raw, "uppixel"))
    np.testing.assert_allclose(
        got_up, truth.stage_T_uppixel.apply(lenses["up_lens"].undistort(raw)), atol=1e-8)
    # the nozzle over that corner: its 1σ includes the lens's
    mv = cal.nozzle_over(raw, head_xy=(10.0, 20.0))
    assert np.all(mv.sigma[:2] > 0)
