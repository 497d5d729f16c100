"""The simulated cell's perspective cameras: working distance, mounting tilt, heights."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calib.detect import detect_one
from calib.errors import ConfigError
from calib.pnp.config import default_pnp_config_path, parse_pnp_config, true_pinhole
from calib.pnp.simcell import SceneCamera, make_world, true_stage_T_uppixel

BASE = default_pnp_config_path().read_text(encoding="utf-8")


def _cfg(tmp_path: Path, head: str = "", bottom: str = ""):
    """The packaged cell with the test's own perspective keys (the packaged ones dropped)."""
    lines = [ln for ln in BASE.splitlines()
             if not ln.startswith(("working_distance_mm", "tilt_deg", "z_mm"))]
    text = "\n".join(lines) + "\n"
    text = text.replace("[sim.head_camera]", f"[sim.head_camera]\n{head}\n", 1)
    text = text.replace("[sim.bottom_camera]", f"[sim.bottom_camera]\n{bottom}\n", 1)
    p = tmp_path / "pnp.toml"
    p.write_text(text, encoding="utf-8")
    return parse_pnp_config(text, path=p)


def test_a_tilt_without_a_working_distance_is_named(tmp_path):
    with pytest.raises(ConfigError, match=r"sim.head_camera.tilt_deg.*working_distance_mm"):
        _cfg(tmp_path, head="tilt_deg = [0.7, 0.0]")
    with pytest.raises(ConfigError, match=r"sim.bottom_camera.tilt_deg.*at most 10"):
        _cfg(tmp_path, bottom="working_distance_mm = 45.0\ntilt_deg = [0.0, 12.0]")
    with pytest.raises(ConfigError, match=r"sim.head_camera.working_distance_mm"):
        _cfg(tmp_path, head="working_distance_mm = 0.0")


def test_the_perspective_truth_keeps_the_configured_map_at_its_height(tmp_path):
    cfg = _cfg(tmp_path, bottom="working_distance_mm = 45.0\ntilt_deg = [0.0, 0.5]")
    truth = true_stage_T_uppixel(cfg)
    cam = true_pinhole(cfg, "bottom", truth.matrix)
    t = cfg.sim.bottom_camera
    c = ((t.width - 1) / 2, (t.height - 1) / 2)
    z0 = cfg.heights.bottom_focus_z
    assert np.allclose(cam.pixel_to_plane([c], z0)[0], truth.apply(c), atol=1e-9)
    assert cam.looking == "up" and cam.tilt_deg()[1] == pytest.approx(0.5, abs=1e-6)
    assert float(cam.scale_at(z0)) == pytest.approx(t.scale, rel=1e-12)


def test_the_bottom_camera_sees_the_carried_slide_larger_when_the_nozzle_is_lower(tmp_path):
    """The slide on the nozzle seen at two Z: its image follows the pinhole at the tip's
    height — 2 mm closer to a camera 45 mm away is 4.6 % larger — and its centre moves
    with the 0.5° tilt; a mark under a part (``mark_below_mm``) is seen that far lower."""
    cfg = _cfg(tmp_path, bottom="working_distance_mm = 45.0\ntilt_deg = [0.0, 0.5]")
    world = make_world(cfg)
    truth = true_stage_T_uppixel(cfg)
    cam = true_pinhole(cfg, "bottom", truth.matrix)
    z0 = cfg.heights.bottom_focus_z
    tip = {"z": z0}
    slide = world.objects["slide"]
    grip = slide.grip_point() - world.axis - world.runout  # head pose, θ = 0
    assert world.pick((float(grip[0]), float(grip[1]), 0.0)) == "slide"
    bottom = cfg.bottom_camera.head_xy
    head = (float(bottom[0]), float(bottom[1]), 0.0)
    sc = SceneCamera("bottom", lambda: head, world, truth,
                     size_wh=(cfg.sim.bottom_camera.width, cfg.sim.bottom_camera.height),
                     pinhole=cam, z_ref=z0, tip_z=lambda: tip["z"], render_options={
                         "blur_sigma": 1.0, "noise_sigma": 1.0, "supersample": 2})
    seen = {}
    for z in (z0, z0 - 2.0):
        tip["z"] = z
        img = sc.capture(1, tag=0)[0]
        w = img.shape[1]
        det = detect_one(img[:, ::-1].copy(), family=cfg.slide.family, tag_id=cfg.slide.id)
        centre = np.array([w - 1 - det.center[0], det.center[1]])
        x, y, _ = world.pose_of("slide", head)
        want = cam.project([[x, y, z]])[0]
        assert np.linalg.norm(centre - want) < 0.1  # px
        side = float(np.mean(np.linalg.norm(det.corners - np.roll(det.corners, 1, 0), axis=1)))
        seen[z] = side
    # a part's mark on its underside, 2 mm below the tip at z0: seen as at z0 - 2
    slide.mark_below_mm = 2.0
    tip["z"] = z0
    img = sc.capture(1, tag=0)[0]
    det = detect_one(img[:, ::-1].copy(), family=cfg.slide.family, tag_id=cfg.slide.id)
    side = float(np.mean(np.linalg.norm(det.corners - np.roll(det.corners, 1, 0), axis=1)))
    assert side == pytest.approx(seen[z0 - 2.0], rel=1e-3)
    ratio = seen[z0 - 2.0] / seen[z0]
    assert ratio == pytest.approx(float(cam.scale_at(z0) / cam.scale_at(z0 - 2.0)), rel=3e-3)
    assert ratio == pytest.approx(45.0 / 43.0, rel=3e-3)


def _fast(tmp_path: Path, extra_steps: str = "", bottom: str = ""):
    cfg_text = BASE.replace("time_scale = 0.02", "time_scale = 0.002")
    cfg_text = cfg_text.replace("down_n = 4", "down_n = 3")
    cfg_text = cfg_text.replace("tip_diameter_mm = 0.5", f"tip_diameter_mm = 0.5\n{extra_steps}")
    if bottom:
        cfg_text = cfg_text.replace("tilt_deg = [0.0, 0.0]", bottom)
    tmp_path.mkdir(parents=True, exist_ok=True)
    p = tmp_path / "pnp.toml"
    p.write_text(cfg_text, encoding="utf-8")
    return parse_pnp_config(cfg_text, path=p)


def test_a_second_height_of_the_up_grid_is_checked_by_key(tmp_path):
    with pytest.raises(ConfigError, match=r"steps.up_second_z.*coincide"):
        _fast(tmp_path, "up_second_z = 25.0")
    with pytest.raises(ConfigError, match=r"steps.up_second_z.*outside the Z limits \[0, 50\]"):
        _fast(tmp_path, "up_second_z = 55.0")
    with pytest.raises(ConfigError, match=r"steps.up_second_z.*above heights.safe_z"):
        _fast(tmp_path, "up_second_z = 45.0")


def test_the_cell_measures_the_bottom_camera_at_two_heights_and_places_thick_parts(tmp_path):
    """``steps.up_second_z``: the up grid again 3 mm higher; one pinhole camera gives the
    bottom camera's working distance and tilt, and parts 3 mm thick are placed as well as
    thin ones — ignoring their height costs tens of µm."""
    from calib.errors import InvalidInputError
    from calib.pnp.ops import CellCalibration
    from calib.pnp.procedure import run_cell
    from calib.pnp.simplace import run_placements

    cfg = _fast(tmp_path, "up_second_z = 28.0", bottom="tilt_deg = [0.0, 0.5]")
    res = run_cell(cfg, out=tmp_path / "run", quiet=True)
    assert res.data["accepted"], res.data["failed_checks"]
    m = res.data["height_models"]["up"]["model"]
    s = m["summary"]
    sig = dict(zip(m["param_names"], np.sqrt(np.diag(np.asarray(m["cov"]))), strict=True))
    assert s["heights_mm"] == [25.0, 28.0] and s["looking"] == "up"
    assert sig["Cz"] < 0.2  # mm: 3 mm apart, 16 points each
    assert abs(s["working_distance_mm"] - 45.0) < 4 * sig["Cz"]
    assert abs(s["tilt_y_deg"] - 0.5) < 4 * np.degrees(sig["wy"]) + 1e-3
    assert abs(s["tilt_x_deg"]) < 4 * np.degrees(sig["wx"]) + 1e-3
    html = (tmp_path / "run" / "cell_report.html").read_text(encoding="utf-8")
    assert "id='heights'" in html and 'id="fig-heights"' in html
    # the bottom camera's 0.5° tilt: its keystone in the file, the report and the summary
    ks = res.data["links"]["keystones"]["up"]
    assert abs(ks["keystone_v"]) > 3 * ks["sigma"]["keystone_v"]
    assert "keystone (the camera is tilted off square to the plane)" in html
    import io

    from rich.console import Console

    from calib.pnp.result import print_summary

    out = io.StringIO()
    print_summary(Console(file=out, width=200), res.data)
    assert "keystone (a tilted camera)" in out.getvalue()
    cal = CellCalibration.load(res.calibration_path)
    known = run_placements(cfg, cal, n_parts=6, seed=3, part_mm=3.0, use_heights=True)
    flat = run_placements(cfg, cal, n_parts=6, seed=3, part_mm=3.0)
    assert not known.failed and not flat.failed
    assert known.summary()["rms_um"] < 6.0  # (5.5 µm on seed 0 with the cell's backlash defaults)
    assert flat.summary()["rms_um"] > 3 * known.summary()["rms_um"]
    kw = {"head_xy": (120.0, 45.0), "theta_deg": 0.0, "angle_px_deg": 0.0}
    near = cal.part_on_nozzle([320.0, 240.0], part_mm=2.0, **kw)
    far = cal.part_on_nozzle([320.0, 240.0], part_mm=12.0, **kw)
    assert not near.extrapolated and far.extrapolated  # measured at 25 and 28 mm
    assert far.sigma[0] > near.sigma[0]
    with pytest.raises(InvalidInputError, match="part_mm must be a finite"):
        cal.part_on_nozzle([320.0, 240.0], part_mm=float("nan"), **kw)
    one = CellCalibration.load(run_cell(_fast(tmp_path / "one"), out=tmp_path / "run1",
                                        quiet=True).calibration_path)
    with pytest.raises(InvalidInputError, match="steps.up_second_z"):
        one.part_on_nozzle([320.0, 240.0], head_xy=(120.0, 45.0), theta_deg=0.0,
                           angle_px_deg=0.0, part_mm=1.0)


# ------------------------------------------------------------------ the keystone
class _Tilted:
    """A camera's raw pixels as a tilted camera sees them (for ``pnp_synth.observe``, in
    place of a lens): the keystone's inverse of the ideal pixels (``distort``)."""

    def __init__(self, g):
        self.g, self.c = np.asarray(g, float), np.array([319.5, 239.5])

    def distort(self, uv):
        from calib.fit.models.lens import keystone_apply

        return keystone_apply(-self.g, self.c, np.atleast_2d(np.asarray(uv, float)))


#: 0.5° at f = 1800 px (45 mm, 25 µm/px) about the image's v, 0.7° at 3000 px about its u.
UP_G, DOWN_G = (4.85e-6, 0.0), (0.0, 4.07e-6)
WHOLE = {"grid_n": 5, "down_span": (9.6, 6.6), "up_span": (8.8, 12.4)}


def test_a_tilted_camera_is_a_similarity_after_its_keystone(tmp_path):
    """The bottom camera 0.5° off square: its map over the whole field is a similarity
    after the keystone's two terms to 0.2 µm (a similarity alone: 10 µm off), and that
    similarity is the camera's map at the image centre."""
    from calib.fit import compare_models, fit
    from calib.fit.models.lens import keystone_model

    cfg = _cfg(tmp_path, bottom="working_distance_mm = 45.0\ntilt_deg = [0.0, 0.5]")
    truth = true_stage_T_uppixel(cfg)
    cam = true_pinhole(cfg, "bottom", truth.matrix)
    u, v = np.meshgrid(np.linspace(20, 620, 7), np.linspace(20, 460, 6))
    q = np.column_stack([u.ravel(), v.ravel()])
    xy = cam.pixel_to_plane(q, cfg.heights.bottom_focus_z)
    ks = fit(q, xy, keystone_model((640, 480)), mirror="auto")
    assert ks.max < 0.0002 < 0.008 < fit(q, xy, "similarity", mirror="auto").max
    x, y, th, lam, gu, gv = ks._p
    centre = truth.apply((319.5, 239.5))
    assert np.hypot(*(ks.predict([[319.5, 239.5]])[0] - centre)) < 0.0002
    assert lam == pytest.approx(truth.scale, rel=3e-5) and th == pytest.approx(truth.theta,
                                                                              abs=2e-5)
    f = 45.0 / truth.scale  # px
    assert np.hypot(gu, gv) == pytest.approx(np.tan(np.radians(0.5)) / f, rel=0.02)
    rng = np.random.default_rng(3)
    noisy = xy + rng.normal(0, 0.001, xy.shape)
    cmp = compare_models(q, noisy, ["similarity", keystone_model((640, 480))],
                         same_units=False, mirror="auto")
    assert cmp.recommended == "keystone", cmp.reason


def test_the_cell_fits_each_tilted_cameras_keystone_and_its_links_stay_exact():
    """Synthetic cell, both cameras tilted, no noise: ``auto`` chooses the keystone for
    each, every link is exact, and the file and the operations carry it."""
    from pnp_synth import observe, truth_links

    from calib.fit.models.lens import keystone_apply
    from calib.pnp.geometry import CellLinks
    from calib.pnp.ops import CellCalibration
    from calib.pnp.solve import solve_cell

    truth = truth_links()
    obs, _ = observe(truth, seed=1, stage_sigma=0.0, px_sigma=0.0, down_lens=_Tilted(DOWN_G),
                     up_lens=_Tilted(UP_G), **WHOLE)
    sol = solve_cell(obs, ransac_mm=None)
    assert sol.steps["down"]["model"] == sol.steps["up"]["model"] == "keystone"
    np.testing.assert_allclose(sol.links.values[:12], truth.values, atol=1e-9)
    names = sol.links.names
    assert names[12:] == ("down.keystone_u", "down.keystone_v", "up.keystone_u",
                          "up.keystone_v")
    np.testing.assert_allclose(sol.links.values[12:], DOWN_G + UP_G, atol=1e-12)
    assert sol.steps["up"]["keystone_max_mm"] == pytest.approx(
        sol.links.keystone_loss_mm("up", (640, 480)))
    assert 0.008 < sol.steps["up"]["keystone_max_mm"] < 0.016  # mm, at the corners
    assert sol.links.keystone_loss_mm("up", (640, 480), radius_px=40) < 2e-4
    back = CellLinks.from_dict(sol.links.to_dict())
    assert back.names == names and [k.camera for k in back.keystones] == ["down", "up"]
    np.testing.assert_array_equal(back.values, sol.links.values)
    cal = CellCalibration(back, stage_sigma_mm=0.001)
    corner = np.array([5.0, 470.0])  # a raw pixel near the image's corner
    want = truth.stage_T_uppixel.apply(keystone_apply(np.array(UP_G), np.array([319.5, 239.5]),
                                                      corner[None])[0])
    assert np.hypot(*(cal.uppixel_to_stage(corner) - want)) < 1e-9
    plain = CellLinks(back.values[:12], back.cov[:12, :12], back.down_mirrored,
                      back.up_mirrored)
    assert np.hypot(*(plain.uppixel_to_stage(corner) - want)) > 0.005
    # an old file (no keystones) still loads, and a keystone without its names is refused
    d = sol.links.to_dict()
    d.pop("keystones")
    from calib.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="link names"):
        CellLinks.from_dict(d)


def test_with_tilted_cameras_every_link_has_an_honest_sigma_and_a_similarity_is_biased():
    """16 noisy synthetic cells with both cameras tilted, grids over the whole field: the
    keystone fit's links are off by 1σ RMS (pooled); a similarity's residuals are several
    times the noise, its links several times further off."""
    from pnp_synth import observe, truth_links

    from calib.pnp.solve import solve_cell

    truth = truth_links()
    z, err, rms = {"keystone": [], "similarity": []}, {"keystone": [], "similarity": []}, {}
    for seed in range(16):
        obs, _ = observe(truth, seed=200 + seed, down_lens=_Tilted(DOWN_G),
                         up_lens=_Tilted(UP_G), **WHOLE)
        for model in z:
            sol = solve_cell(obs, ransac_mm=None, model=model)
            sig = np.sqrt(np.diag(sol.links.cov))[:12]
            z[model].append((sol.links.values[:12] - truth.values) / sig)
            err[model].append(sol.links.values[[4, 5]] - truth.values[[4, 5]])
            rms.setdefault(model, []).append(sol.steps["up"]["rms_mm"])
    za = np.array(z["keystone"])
    pooled = float(np.sqrt(np.mean(za**2)))
    assert 0.85 < pooled < 1.2 and np.all(np.abs(za) < 4.5), np.sqrt((za**2).mean(0))
    assert np.median(rms["similarity"]) > 3 * np.median(rms["keystone"])
    far = [float(np.sqrt(np.mean(np.square(err[m])))) for m in ("similarity", "keystone")]
    assert far[0] > 2 * far[1], far  # up.x, up.y RMS error, mm


def test_a_keystone_far_beyond_a_mounting_tilt_is_refused_with_its_size():
    from calib.errors import DegenerateGeometryError
    from calib.fit import fit
    from calib.fit.models.lens import keystone_apply, keystone_model

    u, v = np.meshgrid(np.linspace(20, 620, 6), np.linspace(20, 460, 5))
    q = np.column_stack([u.ravel(), v.ravel()])
    xy = 0.025 * keystone_apply(np.array([2.0e-3, 0.0]), np.array([319.5, 239.5]), q)
    with pytest.raises(DegenerateGeometryError, match=r"keystone.*far beyond a mounting tilt"):
        fit(q, xy, keystone_model((640, 480)))
