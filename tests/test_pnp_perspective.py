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
    cal = CellCalibration.load(res.calibration_path)
    known = run_placements(cfg, cal, n_parts=6, seed=3, part_mm=3.0, use_heights=True)
    flat = run_placements(cfg, cal, n_parts=6, seed=3, part_mm=3.0)
    assert not known.failed and not flat.failed
    assert known.summary()["rms_um"] < 5.0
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
