"""The camera model that knows heights: a pinhole camera fitted at two or more heights
(calib.pinhole, calib.height) against cameras the estimator cannot see."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.calibration import Calibration
from calib.errors import (
    CalibrationFileError,
    ConfigError,
    DegenerateGeometryError,
    InsufficientDataError,
    InvalidInputError,
)
from calib.height import HeightModel, add_height_model, check_heights, fit_height_model
from calib.observe import Observation
from calib.pinhole import HeightSet, camera_from_map
from calib.solve import SolveSettings, solve
from calib.transform import Transform2D

SIZE = (1280, 1024)
CENTRE = ((SIZE[0] - 1) / 2, (SIZE[1] - 1) / 2)
#: a head camera: 8 µm/px at the bed, 60 mm working distance, 0.7° / -0.4° tilt
HEAD_2D = Transform2D.from_xytheta(12.0, -3.0, 1.5, scale=0.008, mirrored=True,
                                   target="stage", source="pixel")
HEAD = camera_from_map(HEAD_2D.matrix, CENTRE, working_distance_mm=60.0, tilt_deg=(0.7, -0.4))
#: a bottom camera looking up, 0.5° tilt, image not mirrored
BOTTOM = camera_from_map(Transform2D.from_xytheta(120.0, 45.0, -0.3, scale=0.01,
                                                  target="stage", source="pixel").matrix,
                         CENTRE, z_ref=10.0, working_distance_mm=45.0, looking="up",
                         tilt_deg=(0.0, 0.5))


def noisy_sets(cam, heights, *, n=36, noise_px=0.03, seed=0, known_offset=True):
    rng = np.random.default_rng(seed)
    out = []
    for z in heights:
        u, v = np.meshgrid(np.linspace(100, SIZE[0] - 100, 6), np.linspace(100, SIZE[1] - 100, 6))
        uv = np.column_stack([u.ravel(), v.ravel()])[:n]
        xy = cam.pixel_to_plane(uv, z)
        out.append(HeightSet(uv + rng.normal(0, noise_px, uv.shape), xy, z, noise_px,
                             known_offset))
    return out


def test_the_simulator_camera_keeps_the_2d_map_at_its_principal_point() -> None:
    xy = HEAD.pixel_to_plane([CENTRE], 0.0)[0]
    assert np.allclose(xy, HEAD_2D.apply(CENTRE), atol=1e-9)
    assert HEAD.scale_at(0.0) == pytest.approx(0.008, rel=1e-12)
    assert HEAD.looking == "down" and BOTTOM.looking == "up"
    assert HEAD.tilt_deg() == pytest.approx((0.7, -0.4), abs=1e-3)
    # 1.6 mm closer: 1.6/60 larger, the centre moved by 1.6 mm · tan(tilt)
    assert HEAD.scale_at(1.6) == pytest.approx(0.008 * (60 - 1.6) / 60, rel=1e-4)
    shift = HEAD.pixel_to_plane([CENTRE], 1.6)[0] - xy
    assert np.linalg.norm(shift) == pytest.approx(1.6 * math.tan(math.radians(
        math.hypot(0.7, 0.4))), rel=0.01)


def test_the_plane_homography_is_the_projection() -> None:
    uv = np.array([[10.0, 20.0], [1200.0, 900.0], [640.0, 512.0]])
    for z in (0.0, 1.6, -3.0):
        xy = HEAD.pixel_to_plane(uv, z)
        h = HEAD.pixel_H_plane(z)
        p = np.column_stack([xy, np.ones(3)]) @ h.T
        assert np.allclose(p[:, :2] / p[:, 2:], uv, atol=1e-7)


@settings(max_examples=40, deadline=None)
@given(u=st.floats(0, SIZE[0] - 1), v=st.floats(0, SIZE[1] - 1), z=st.floats(-10, 30),
       bottom=st.booleans())
def test_pixel_to_stage_to_pixel_round_trips_at_any_height(u, v, z, bottom) -> None:
    cam = BOTTOM if bottom else HEAD
    xy = cam.pixel_to_plane([[u, v]], z)
    back = cam.project(np.column_stack([xy, [z]]))
    assert np.allclose(back, [[u, v]], atol=1e-6)


@pytest.mark.parametrize("cam,heights", [(HEAD, (0.0, 1.6)), (HEAD, (0.0, 3.0, 6.0)),
                                         (BOTTOM, (10.0, 14.0))])
def test_two_heights_recover_focal_length_distance_and_tilt(cam, heights) -> None:
    fit = fit_height_model(noisy_sets(cam, heights), image_size=SIZE)
    s = fit.summary()
    sig = np.sqrt(np.diag(fit.cov))
    assert s["looking"] == cam.looking
    assert abs(fit.camera.f - cam.f) < 4 * sig[0]
    assert np.all(np.abs(fit.camera.C - cam.C) < 4 * sig[4:7] + 1e-9)
    assert s["tilt_x_deg"] == pytest.approx(cam.tilt_deg()[0], abs=0.05)
    assert s["tilt_y_deg"] == pytest.approx(cam.tilt_deg()[1], abs=0.05)


def test_the_map_at_an_unmeasured_height_is_right_within_its_sigma() -> None:
    errs, sigs = [], []
    uv = np.array([[100.0, 100.0], [640.0, 512.0], [1180.0, 900.0]])
    for seed in range(30):
        m = fit_height_model(noisy_sets(HEAD, (0.0, 3.2), seed=seed), image_size=SIZE)
        for z in (1.6, 6.0):
            errs.append(np.linalg.norm(m.pixel_to_stage(uv, z) - HEAD.pixel_to_plane(uv, z),
                                       axis=1))
            sigs.append(m.sigma(uv, z))
    e, s = np.concatenate(errs), np.concatenate(sigs)
    assert e.max() < 2e-3  # a few µm
    ratio = math.sqrt(np.mean(e**2) / np.mean(s**2))  # radial σ: E|e|² = σ²
    assert 0.7 < ratio < 1.4


def test_a_height_far_outside_the_measured_ones_is_flagged_not_refused() -> None:
    m = fit_height_model(noisy_sets(HEAD, (0.0, 1.6)), image_size=SIZE)
    assert m.reach_z == pytest.approx((-1.6, 3.2))
    assert not m.extrapolated_z(3.0) and m.extrapolated_z(10.0) and m.extrapolated_z(-5.0)
    near, far = m.sigma([CENTRE], 0.8)[0], m.sigma([CENTRE], 20.0)[0]
    assert far > 3 * near
    assert np.all(np.isfinite(m.pixel_to_stage([CENTRE], 20.0)))


def test_coinciding_heights_are_refused_with_a_clear_message() -> None:
    with pytest.raises(DegenerateGeometryError, match="coincide"):
        fit_height_model(noisy_sets(HEAD, (1.0, 1.01)), image_size=SIZE)
    with pytest.raises(InsufficientDataError, match="two or more"):
        fit_height_model(noisy_sets(HEAD, (0.0,)), image_size=SIZE)
    with pytest.raises(ConfigError, match=r"heights\.spacer_mm.*coincide"):
        check_heights([0.0, 0.0], key="heights.spacer_mm")
    with pytest.raises(ConfigError, match=r"outside the Z limits \[0, 50\]"):
        check_heights([30.0, 60.0], key="heights.bottom_z", z_limits=(0, 50))


def test_the_wrong_camera_side_is_named() -> None:
    with pytest.raises(DegenerateGeometryError, match="camera looking up"):
        fit_height_model(noisy_sets(HEAD, (0.0, 3.0)), image_size=SIZE, looking="up")


def test_a_mark_placed_anew_at_each_height_leaves_the_tilt_to_the_sigma() -> None:
    """The mark on a spacer at an unknown xy: the tilt's shift is not seen, and the σ at
    another height says so instead of a confident wrong answer."""
    sets = noisy_sets(HEAD, (0.0, 3.0), known_offset=False)
    sets = [sets[0], HeightSet(sets[1].uv, sets[1].xy + [0.3, -0.2], 3.0, 0.03, False)]
    m = fit_height_model(sets, image_size=SIZE)
    err = np.linalg.norm(m.pixel_to_stage([CENTRE], 6.0) - HEAD.pixel_to_plane([CENTRE], 6.0))
    known = fit_height_model(noisy_sets(HEAD, (0.0, 3.0)), image_size=SIZE)
    assert m.sigma([CENTRE], 6.0)[0] > 5 * known.sigma([CENTRE], 6.0)[0]
    assert err < 4 * m.sigma([CENTRE], 6.0)[0]
    # the scale is still known: the offset does not hide it
    assert m.scale_at(6.0) == pytest.approx(HEAD.scale_at(6.0), rel=2e-4)


def test_the_model_round_trips_through_its_dict() -> None:
    m = fit_height_model(noisy_sets(HEAD, (0.0, 1.6)), image_size=SIZE)
    back = HeightModel.from_dict(m.to_dict())
    uv = np.array([[5.0, 7.0], [900.0, 300.0]])
    assert np.allclose(back.pixel_to_stage(uv, 2.0), m.pixel_to_stage(uv, 2.0), atol=1e-12)
    assert np.allclose(back.sigma(uv, 2.0), m.sigma(uv, 2.0), rtol=1e-6)
    with pytest.raises(InvalidInputError, match="heights_mm"):
        HeightModel.from_dict({k: v for k, v in m.to_dict().items() if k != "heights_mm"})


# ------------------------------------------------------------ through calibration.json
def _session(cam, z, *, mode, seed, mark_xy=(0.0, 0.0)):
    """A calibration at height z from the 2D solver, as `calib session` makes it."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(150, 1130, 5), np.linspace(150, 870, 5))
    pix = np.column_stack([u.ravel(), v.ravel()])
    tgt = cam.pixel_to_plane(pix, z)
    stage = tgt if mode == "fixed_camera" else np.asarray(mark_xy) - tgt
    seen = pix + rng.normal(0, 0.03, pix.shape)
    obs = [Observation(i, [f"images/p{i:04d}_f0.png"], seen[i], np.array([0.03, 0.03]),
                       stage[i], stage[i].copy(), None, 200.0) for i in range(len(pix))]
    sol = solve(obs, SolveSettings(mark_size_mm=1.6, model="projective", mode=mode,
                                   fixed_mark_xy=mark_xy), image_size=SIZE)
    return Calibration(sol.data)


def test_calibration_pixel_to_stage_takes_the_height() -> None:
    lo, hi = _session(BOTTOM, 10.0, mode="fixed_camera", seed=1), _session(
        BOTTOM, 14.0, mode="fixed_camera", seed=2)
    with pytest.raises(InvalidInputError, match="measured at one height"):
        lo.pixel_to_stage([CENTRE], z=12.0)
    cal = Calibration(add_height_model(lo, [hi], [10.0, 14.0]))
    uv = np.array([[200.0, 200.0], [640.0, 512.0], [1100.0, 850.0]])
    # without z: the 2D map of the first height, unchanged
    assert np.allclose(cal.pixel_to_stage(uv), lo.pixel_to_stage(uv))
    for z in (10.0, 12.0, 16.0):
        got = cal.pixel_to_stage(uv, z=z, with_sigma=True)
        assert np.max(np.linalg.norm(got.xy - BOTTOM.pixel_to_plane(uv, z), axis=1)) < 2e-3
        assert np.all(got.sigma_mm > 0) and not np.any(got.extrapolated)
        assert np.allclose(cal.stage_to_pixel(got.xy, z=z), uv, atol=1e-6)
    assert np.all(cal.pixel_to_stage(uv, z=40.0, with_sigma=True).extrapolated)
    assert "measured at 10, 14 mm" in " ".join(cal.data["warnings"])


def test_a_camera_on_the_stage_needs_where_the_stage_was() -> None:
    a = _session(HEAD, 0.0, mode="camera_on_stage", seed=3, mark_xy=(50.0, 60.0))
    b = _session(HEAD, 3.0, mode="camera_on_stage", seed=4, mark_xy=(50.0, 60.0))
    cal = Calibration(add_height_model(a, [b], [0.0, 3.0], same_frame=True))
    with pytest.raises(InvalidInputError, match="stage_xy"):
        cal.pixel_to_stage([CENTRE], z=1.0)
    got = cal.pixel_to_stage([CENTRE], z=1.6, stage_xy=(5.0, 5.0))
    assert np.allclose(got, np.array([[5.0, 5.0]]) + HEAD.pixel_to_plane([CENTRE], 1.6),
                       atol=2e-3)


def test_a_broken_height_model_in_the_file_is_named() -> None:
    lo, hi = _session(BOTTOM, 10.0, mode="fixed_camera", seed=1), _session(
        BOTTOM, 14.0, mode="fixed_camera", seed=2)
    d = add_height_model(lo, [hi], [10.0, 14.0])
    d["height_model"]["params"] = d["height_model"]["params"][:3]
    with pytest.raises(CalibrationFileError, match="height_model"):
        Calibration(d)


# ------------------------------------------------------------ rendered images
def test_rendered_perspective_images_at_two_heights_give_the_camera() -> None:
    """Marks rendered through a tilted perspective camera at the bed and on a 3 mm spacer,
    detected, fitted: the map at 1.6 mm (never seen) against the camera's truth."""
    from calib.detect import detect_one
    from calib.render import MarkSpec, render_marks

    sets = []
    for z in (0.0, 3.0):
        uv, xy = [], []
        for k, (dx, dy) in enumerate([(a, b) for a in (-3.5, 0.0, 3.5) for b in (-2.5, 0.0, 2.5)]):
            mark = np.asarray(HEAD_2D.apply(CENTRE)) + [dx, dy]
            stage_t_mark = Transform2D.from_xytheta(mark[0], mark[1], 0.0, mirrored=True,
                                                    target="stage", source="mark").matrix
            h = HEAD.pixel_H_plane(z) @ stage_t_mark
            r = render_marks(SIZE, [MarkSpec("tag36h11", 3, 1.2, h)], seed=100 * k + int(z),
                             noise_sigma=1.0)
            d = detect_one(r.image, family="tag36h11", tag_id=3)
            uv.append(d.center)
            xy.append(mark)
        sets.append(HeightSet(np.array(uv), np.array(xy), z, 0.02))
    m = fit_height_model(sets, image_size=SIZE)
    probe = np.array([[200.0, 200.0], [640.0, 512.0], [1080.0, 820.0]])
    err = np.linalg.norm(m.pixel_to_stage(probe, 1.6) - HEAD.pixel_to_plane(probe, 1.6), axis=1)
    assert err.max() < 2.5e-3
    assert m.scale_at(1.6) == pytest.approx(HEAD.scale_at(1.6), rel=5e-4)
    # a bed-height 2D map would be off by ~(1.6/60)·5 mm = 130 µm at the field's edge
    flat = np.linalg.norm(HEAD.pixel_to_plane(probe, 0.0) - HEAD.pixel_to_plane(probe, 1.6),
                          axis=1)
    assert flat.max() > 50 * err.max()


def test_the_report_shows_the_measured_heights_and_plots_scale_against_height(tmp_path) -> None:
    from calib.calibration import write_calibration
    from calib.cli import main

    lo, hi = _session(BOTTOM, 10.0, mode="fixed_camera", seed=1), _session(
        BOTTOM, 14.0, mode="fixed_camera", seed=2)
    write_calibration(tmp_path / "calibration.json", add_height_model(lo, [hi], [10.0, 14.0]))
    assert main(["report", str(tmp_path / "calibration.json"), "--out",
                 str(tmp_path / "r.html")]) == 0
    html = (tmp_path / "r.html").read_text()
    assert "id='heights'" in html and 'id="fig-heights"' in html
    assert "10, 14 mm" in html


def test_calib_heights_writes_the_model_and_names_bad_heights(tmp_path, capsys) -> None:
    from calib.calibration import load, write_calibration
    from calib.cli import main

    for name, z, seed in (("bed.json", 10.0, 1), ("up.json", 14.0, 2)):
        write_calibration(tmp_path / name, _session(BOTTOM, z, mode="fixed_camera",
                                                    seed=seed).data)
    a, b, out = tmp_path / "bed.json", tmp_path / "up.json", tmp_path / "out.json"
    assert main(["heights", str(a), str(b), "--z", "10", "14", "--out", str(out)]) == 0
    assert "measured at 10, 14 mm" in capsys.readouterr().out
    cal = load(out)
    assert cal.height_model is not None and cal.height_model.heights == [10.0, 14.0]
    assert main(["heights", str(a), str(b), "--z", "10", "10", "--out",
                 str(tmp_path / "x.json")]) == 2
    assert "--z: the heights 10, 10 mm make the two planes coincide" in capsys.readouterr().err
    assert main(["heights", str(a), str(b), "--z", "10", "--out", str(tmp_path / "x.json")]) == 2
    assert not (tmp_path / "x.json").exists()
