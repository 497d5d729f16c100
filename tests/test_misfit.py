"""calib.misfit: residuals far above the noise, or with a spatial shape, are named."""

from __future__ import annotations

import numpy as np
import pytest

from calib import fit
from calib.lens import Lens
from calib.misfit import (
    ASSUMED_REPEATABILITY_MM,
    CENTRE_PER_CORNER,
    DETECTOR_FLOOR_PX,
    check_misfit,
    corner_frame_sigma_px,
    expected_noise,
    point_sigma,
)
from calib.transform import Transform2D

SIZE = (1280, 1024)
TRUTH = Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="pixel",
                                 scale=0.01, mirrored=True)


def _grid(n=9, fill=0.9):
    w, h = SIZE
    u, v = np.meshgrid(np.linspace((w - 1) / 2 - fill * w / 2, (w - 1) / 2 + fill * w / 2, n),
                       np.linspace((h - 1) / 2 - fill * h / 2, (h - 1) / 2 + fill * h / 2, n))
    return np.column_stack([u.ravel(), v.ravel()])


def _pairs(seed, *, lens=None, tilt=0.0, stage_sigma=0.001, px_sigma=0.01):
    rng = np.random.default_rng(seed)
    uv = _grid()
    ideal = uv if lens is None else lens.undistort(uv)
    m = TRUTH.matrix.copy()
    m[2, 0] = tilt
    t = Transform2D(m, target="stage", source="pixel")
    xy = t.apply(ideal) + rng.normal(0, stage_sigma, uv.shape)
    return uv + rng.normal(0, px_sigma, uv.shape), xy


def _check(uv, xy, model="similarity", sigma=0.001):
    r = fit(uv, xy, model)
    s = point_sigma(np.full((len(uv), 2), 0.02), np.full(len(uv), 3), 0.01, sigma)
    return check_misfit(uv, r.residuals, r.transform.matrix[:2, :2], model=model,
                        n_params=len(r.param_names), sigma_mm=s, image_size=SIZE)


def test_a_lens_misfit_is_named_with_its_remedy():
    lens = Lens.nominal(SIZE, k1=0.01 * (1280 / 819.6) ** 2)  # the sim.radial_k1 = 0.01
    rep = _check(*_pairs(0, lens=lens))
    assert not rep.ok and rep.too_large and rep.ratio > 3
    assert rep.suggested_model == "lens"
    assert "residuals grow with radius: lens distortion" in rep.message()
    assert "use model lens" in rep.message()


def test_a_tilt_is_named_projective_and_a_projective_fit_is_then_ok():
    uv, xy = _pairs(1, tilt=2e-6)
    assert "projective" in {s.model for s in _check(uv, xy).structures}
    rep = _check(uv, xy, "affine")
    assert rep.suggested_model == "projective" and "tilted" in rep.message()
    assert _check(uv, xy, "projective").ok


def test_residuals_far_above_the_noise_fail_even_without_a_shape():
    rep = _check(*_pairs(2, stage_sigma=0.005), sigma=0.001)
    assert rep.too_large and not rep.structures and rep.ratio == pytest.approx(5, rel=0.25)
    assert "x what the noise explains" in rep.message()
    assert "no simple spatial pattern" in rep.message()


def test_check_misfit_skips_the_size_test_when_given_no_sigma():
    uv, xy = _pairs(3, stage_sigma=0.005)
    r = fit(uv, xy, "similarity")
    rep = check_misfit(uv, r.residuals, r.transform.matrix[:2, :2], model="similarity",
                       n_params=4, sigma_mm=None)
    assert rep.ratio is None and rep.ok


def test_correct_models_pass_nearly_always():
    bad = sum(not _check(*_pairs(seed)).ok for seed in range(100))
    assert bad <= 2
    ratios = [_check(*_pairs(seed)).ratio for seed in range(20)]
    assert 0.85 < float(np.median(ratios)) < 1.15


def test_point_sigma_combines_stage_and_frames():
    s = point_sigma([[0.1, 0.1]], [4], 0.01, 0.001, floor_px=0.0)
    assert s[0] == pytest.approx(np.hypot(0.001, 0.01 * 0.1 / 2))
    s = point_sigma([[0.1, 0.1]], [4], 0.01, 0.0)
    assert s[0] == pytest.approx(0.01 * np.hypot(0.1 / 2, 0.02))
    assert point_sigma([[0.1, 0.1]], [4], 0.01, None) is None


# ------------------------------------------------------------------ thresholds on both sides
def _fit_check(uv, xy, model="similarity", sigma=0.001):
    """The check of a ``model`` fit with a known 1σ per point (no frame scatter term)."""
    r = fit(uv, xy, model)
    return check_misfit(uv, r.residuals, r.transform.matrix[:2, :2], model=model,
                        n_params=len(r.param_names), sigma_mm=np.full(len(uv), sigma),
                        image_size=SIZE)


@pytest.mark.parametrize(("model", "k"), [("similarity", 4), ("affine", 6), ("projective", 8)])
def test_the_residual_degrees_of_freedom_are_2n_minus_the_models_parameters(model, k):
    rng = np.random.default_rng(7)
    uv = _grid(3)  # 9 points: the parameters taken out are a large share of 2n = 18
    xy = TRUTH.apply(uv) + rng.normal(0, 0.001, uv.shape)
    rep = _fit_check(uv, xy, model)
    assert rep.dof == 18 - k and rep.to_dict()["dof"] == 18 - k
    # s0 is normalised by them: s0² · dof is the χ² of the residuals
    r = fit(uv, xy, model).residuals
    assert rep.ratio**2 * rep.dof == pytest.approx(float(np.sum(r * r)) / 0.001**2, rel=1e-9)


def test_s0_is_1_on_average_for_few_points_when_the_noise_is_as_configured():
    # 6 points, similarity: 12 residual components, 8 degrees of freedom; with 2n (or
    # 2n - k ± 1) in the denominator the mean s0² would be 0.67 (0.89, 1.14)
    uv = _grid(3)[[0, 2, 4, 6, 7, 8]]
    s2 = []
    for seed in range(400):
        rng = np.random.default_rng(seed)
        xy = TRUTH.apply(uv) + rng.normal(0, 0.001, uv.shape)
        s2.append(_fit_check(uv, xy).ratio ** 2)
    assert float(np.mean(s2)) == pytest.approx(1.0, abs=0.06)  # 1σ of the mean: 0.025


def test_unequal_pixel_scales_under_a_similarity_are_named_affine_with_the_remedy():
    # a cell whose pixels are 0.3 % taller than wide, fitted as a similarity
    t = Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="pixel",
                                 scale=(0.01, 0.01 * 1.003), mirrored=True)
    rng = np.random.default_rng(3)
    uv = _grid()
    xy = t.apply(uv) + rng.normal(0, 0.001, uv.shape)
    uv = uv + rng.normal(0, 0.01, uv.shape)
    rep = _check(uv, xy)
    assert not rep.ok and rep.suggested_model == "affine"
    assert rep.structures[0].group == "affine" and rep.structures[0].explained > 0.8
    assert "unequal pixel scales or shear" in rep.message() and "use model affine" in rep.message()
    assert _check(uv, xy, "affine").ok and _check(uv, xy, "anisotropic").ok


def _weak_lens_pairs(k1, seed=0, n=15):
    rng = np.random.default_rng(seed)
    uv = _grid(n)
    xy = TRUTH.apply(Lens.nominal(SIZE, k1=k1).undistort(uv)) + rng.normal(0, 0.001, uv.shape)
    return uv, xy


def test_a_significant_structure_that_explains_too_small_a_share_leaves_the_check_ok():
    # 225 points: a radial term explaining ~13 % of the residuals is significant (F-test
    # p ~ 1e-12) but not material (< 25 %); at ~50 % it is named
    small = _fit_check(*_weak_lens_pairs(1.4e-3))
    assert small.ok and small.structures == [] and small.message() == ""
    large = _fit_check(*_weak_lens_pairs(4e-3))
    assert not large.ok and large.suggested_model == "lens" and not large.too_large
    assert 0.3 < large.structures[0].explained < 0.8
    assert "have a spatial structure" in large.message()


def test_stage_noise_1_5x_the_configured_value_is_accepted_2_5x_is_not():
    # between 1 and 2 the χ² test alone would fail the check (p ~ 1e-12 with 81 points):
    # the ratio limit decides
    for seed in range(5):
        rep = _check(*_pairs(seed, stage_sigma=0.0015))
        assert 1.25 < rep.ratio < 1.7 and rep.p_value < 1e-4
        assert rep.ok and not rep.too_large and rep.message() == ""
        rep = _check(*_pairs(seed, stage_sigma=0.0025))
        assert 2.1 < rep.ratio < 2.7 and rep.too_large and not rep.ok


# ------------------------------------------------------------------ the size test's noise
# A recording whose stage repeatability is not configured (a recorded folder, a real stage
# without tolerances.repeatability_mm): the size test assumes a healthy stage's and says so.

def _approach_signs(stage):
    """Per axis, the direction of the last move along that axis (backlash's sign)."""
    d = np.sign(np.diff(stage, axis=0, prepend=stage[:1] - 1.0))
    for i in range(1, len(d)):
        d[i] = np.where(d[i] == 0, d[i - 1], d[i])
    return d


def _recorded(seed, *, repeatability=0.0, backlash=0.0, px_sigma=0.008):
    """A shuffled 9×9 recording: pixels of where the mark truly was, and the stage
    positions a stage with that repeatability and backlash (1σ, total play; mm)
    reported."""
    rng = np.random.default_rng(seed)
    uv = _grid()[rng.permutation(81)]
    true = TRUTH.apply(uv)
    recorded = (true + rng.normal(0, repeatability, true.shape)
                + backlash / 2 * _approach_signs(true))
    return uv + rng.normal(0, px_sigma, uv.shape), recorded


def _unconfigured(uv, xy, corners=None):
    """The misfit check as a recorded folder gets it: one frame a point, no repeatability."""
    r = fit(uv, xy, "similarity")
    sigma, noise = expected_noise(None, np.ones(len(uv)), 0.01, None, corners=corners)
    return check_misfit(uv, r.residuals, r.transform.matrix[:2, :2], model="similarity",
                        n_params=4, sigma_mm=sigma, image_size=SIZE, noise=noise)


def test_without_a_configured_repeatability_a_healthy_stage_is_assumed_and_said():
    rep = _unconfigured(*_recorded(0, repeatability=0.001))
    assert rep.ratio is not None and rep.ok
    assert rep.noise.assumed and rep.noise.repeatability_mm == ASSUMED_REPEATABILITY_MM
    d = rep.to_dict()
    assert d["noise"]["assumed"] and d["noise"]["repeatability_source"] == "assumed"
    assert "2.5 µm assumed (a healthy stage's" in d["noise"]["text"]
    assert d["expected_rms_mm"] == pytest.approx(np.sqrt(2) * 0.0025, rel=0.01)


@pytest.mark.parametrize("repeatability", [0.001, 0.002])
def test_a_healthy_stage_passes_the_size_test_without_a_configured_repeatability(
        repeatability):
    reps = [_unconfigured(*_recorded(seed, repeatability=repeatability)) for seed in range(30)]
    assert all(r.ok for r in reps), [round(r.ratio, 2) for r in reps]


def test_thirty_microns_of_backlash_in_shuffled_order_fail_the_size_test():
    uv, xy = _recorded(1, backlash=0.030)
    ok = _unconfigured(uv, TRUTH.apply(uv))  # the same marks without backlash: 0.1 µm
    assert ok.ok and ok.rms_mm < 0.0002
    rep = _unconfigured(uv, xy)
    assert rep.rms_mm > 0.015 and rep.too_large and rep.ratio > 4 and not rep.structures
    msg = rep.message()
    assert "x what the noise explains" in msg and "2.5 µm assumed" in msg
    assert "set tolerances.repeatability_mm" in msg and "backlash" in msg


@pytest.mark.parametrize(("repeatability", "backlash", "accepted"), [
    # backlash either side of ~12 µm (the fit absorbs a third of it: in shuffled order the
    # approach direction still correlates with the position), a stage either side of 5 µm
    (0.001, 0.008, True), (0.001, 0.016, False), (0.004, 0.0, True), (0.0065, 0.0, False),
])
def test_the_assumed_stage_is_refused_above_twice_its_repeatability(repeatability, backlash,
                                                                    accepted):
    reps = [_unconfigured(*_recorded(seed, repeatability=repeatability, backlash=backlash))
            for seed in range(10)]
    assert all(r.ok == accepted for r in reps), [round(r.ratio, 2) for r in reps]
    assert all((1.3 < r.ratio < 1.7) if accepted else (2.3 < r.ratio < 2.9) for r in reps)


def _squares(n, rng, side=(60.0, 200.0)):
    """n affine images of a square (detector corner order), shape (n, 4, 2), px."""
    sq = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) / 2
    out = []
    for _ in range(n):
        a = rng.uniform(*side) * np.array([[1.0, rng.uniform(-0.1, 0.1)],
                                           [rng.uniform(-0.1, 0.1), rng.uniform(0.9, 1.1)]])
        th = rng.uniform(-np.pi, np.pi)
        r = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        out.append(sq @ (r @ a).T + rng.uniform([100, 100], [1180, 924]))
    return np.array(out)


def test_the_corners_measure_the_detection_noise_of_single_frames():
    rng = np.random.default_rng(4)
    c = _squares(600, rng)
    noisy = c + rng.normal(0, 0.02, c.shape)
    got = corner_frame_sigma_px(noisy, np.ones(600))
    assert got == pytest.approx(CENTRE_PER_CORNER * 0.02, rel=0.05)
    # the mean corners of 4 frames are 2x less noisy: per frame the same
    mean4 = c + rng.normal(0, 0.01, c.shape)
    assert corner_frame_sigma_px(mean4, np.full(600, 4)) == pytest.approx(got, rel=0.08)
    assert corner_frame_sigma_px(np.full((3, 4, 2), np.nan), np.ones(3)) is None


def test_a_lens_curving_the_marks_is_not_taken_for_detection_noise():
    lens = Lens.nominal(SIZE, k1=-0.15)
    rng = np.random.default_rng(5)
    ideal = _squares(200, rng)
    raw = np.asarray(lens.distort(ideal.reshape(-1, 2))).reshape(ideal.shape)
    raw = raw + rng.normal(0, 0.01, raw.shape)
    bent = corner_frame_sigma_px(raw, np.ones(200))
    straight = corner_frame_sigma_px(raw, np.ones(200), undistort=lens.undistort)
    assert straight == pytest.approx(CENTRE_PER_CORNER * 0.01, rel=0.1)
    assert bent > 2 * straight


def test_single_frame_points_take_the_pooled_frame_scatter_of_the_others():
    scatter = np.array([[0.05, 0.05], [0.03, 0.07], [np.nan, np.nan], [np.nan, np.nan]])
    sigma, noise = expected_noise(scatter, [3, 3, 1, 2], 0.01, 0.001)
    assert noise.frame_source == "frame scatter" and (noise.n_scatter, noise.n_other) == (2, 2)
    assert noise.frame_px == pytest.approx(0.05 * np.sqrt(np.mean([1, 1, 0.36, 1.96])))
    frame2 = noise.frame_px ** 2
    want = [np.hypot(0.001, 0.01 * np.sqrt(0.05**2 / 3 + DETECTOR_FLOOR_PX**2)),
            np.hypot(0.001, 0.01 * np.sqrt((0.03**2 + 0.07**2) / 2 / 3 + DETECTOR_FLOOR_PX**2)),
            np.hypot(0.001, 0.01 * np.sqrt(frame2 + DETECTOR_FLOOR_PX**2)),
            np.hypot(0.001, 0.01 * np.sqrt(frame2 / 2 + DETECTOR_FLOOR_PX**2))]
    np.testing.assert_allclose(sigma, want, rtol=1e-12)
    assert not noise.assumed and "(tolerances.repeatability_mm)" in noise.describe()
    # without scatter anywhere, the corners; without corners, the documented default
    _, by_corners = expected_noise(None, [1, 1], 0.01, 0.001,
                                   corners=_squares(2, np.random.default_rng(6)))
    assert by_corners.frame_source == "mark corners" and by_corners.frame_px < 1e-9
    _, nothing = expected_noise(None, [1, 1], 0.01, 0.001)
    assert nothing.frame_source == "default" and nothing.frame_px == 0.01


def test_the_settings_say_where_the_repeatability_came_from():
    from calib.config import parse_config
    from calib.solve import solve_settings
    from tests.simcfg import ideal_sim_text

    sim = solve_settings(parse_config(ideal_sim_text()))
    assert (sim.repeatability_mm, sim.repeatability_source) == (0.001,
                                                                "sim.faults.repeatability_mm")
    real = ('[stage]\nport = "/dev/ttyUSB0"\n[stage.limits]\nx = [0, 300]\ny = [0, 200]\n'
            '[camera]\nsource = "opencv"\n[mark]\nsize_mm = 5.0\n[pattern]\nx = [10, 20]\n'
            'y = [10, 20]\n')
    unknown = solve_settings(parse_config(real))
    assert unknown.repeatability_mm is None  # the misfit check assumes one and says so
    configured = solve_settings(parse_config(real + "[tolerances]\nrepeatability_mm = 0.004\n"))
    assert (configured.repeatability_mm, configured.repeatability_source) == (
        0.004, "tolerances.repeatability_mm")
    _, noise = expected_noise(None, [1], 0.01, configured.repeatability_mm,
                              repeatability_source=configured.repeatability_source)
    assert not noise.assumed and "4 µm (tolerances.repeatability_mm)" in noise.describe()
