"""The solve step with lens distortion: the lens model chosen, misfits refused and named."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib.calibration import schema_path
from calib.lens import Lens
from calib.observe import Observation
from calib.solve import SolveSettings, solve
from calib.transform import Transform2D

SIZE = (1280, 1024)
PLANE = Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="pixel",
                                 scale=0.01, mirrored=True)
LENS = Lens.nominal(SIZE, f=1200.0, k1=-0.08, k2=0.02, p1=4e-4, p2=-3e-4)


def lens_obs(lens: Lens | None, *, n: int = 9, seed: int = 0, stage_sigma: float = 0.001,
             px_sigma: float = 0.01, fill: float = 0.88) -> list[Observation]:
    """A grid of marks seen through a lens: raw pixels, reported stage positions."""
    rng = np.random.default_rng(seed)
    w, h = SIZE
    u, v = np.meshgrid(np.linspace((w - 1) / 2 - fill * w / 2, (w - 1) / 2 + fill * w / 2, n),
                       np.linspace((h - 1) / 2 - fill * h / 2, (h - 1) / 2 + fill * h / 2, n))
    raw = np.column_stack([u.ravel(), v.ravel()])
    ideal = raw if lens is None else lens.undistort(raw)
    stage = PLANE.apply(ideal) + rng.normal(0, stage_sigma, raw.shape)
    seen = raw + rng.normal(0, px_sigma, raw.shape)
    scatter = np.full(2, px_sigma * np.sqrt(3))
    return [Observation(i, [f"images/p{i:04d}_f{k}.png" for k in range(3)], seen[i], scatter,
                        stage[i], stage[i].copy(), None, 100.0) for i in range(len(raw))]


def _solve(obs, **kw):
    settings = SolveSettings(mark_size_mm=1.0, max_rms_mm=0.02, max_rejected_fraction=0.2,
                             repeatability_mm=0.001, **kw)
    meta = {"truth_transform": PLANE, "truth_lens": LENS}
    return solve(obs, settings, image_size=SIZE, meta=meta)


def test_auto_chooses_the_lens_and_the_calibration_maps_the_whole_image():
    sol = _solve(lens_obs(LENS))
    assert sol.data["model"] == "lens_similarity" and not sol.failed
    assert sol.data["misfit"]["ok"]
    cal = sol.calibration
    assert cal.lens is not None and "stage_T_undistorted" in sol.data["transforms"]
    u, v = np.meshgrid(np.linspace(0, 1279, 21), np.linspace(0, 1023, 17))
    whole = np.column_stack([u.ravel(), v.ravel()])
    err = np.hypot(*(cal.pixel_to_stage(whole) - PLANE.apply(LENS.undistort(whole))).T)
    assert err.max() < 0.004 and sol.data["truth"]["map_error_um"]["max"] < 4.0
    np.testing.assert_allclose(cal.stage_to_pixel(cal.pixel_to_stage(whole)), whole, atol=1e-7)
    import jsonschema

    schema = json.loads(schema_path().read_text())
    jsonschema.Draft202012Validator(schema).validate(json.loads(json.dumps(
        sol.data, default=float)))


def test_a_plane_model_on_a_lens_is_not_ok_and_the_check_names_the_lens():
    sol = _solve(lens_obs(LENS), model="similarity")
    assert sol.failed
    msg = " ".join(sol.failed)
    assert "misfit" in msg and "lens distortion" in msg and "use model lens" in msg
    assert sol.data["accepted"] is False


def test_corners_rejected_as_outliers_are_named_as_fitted_by_the_lens():
    sol = _solve(lens_obs(LENS), model="similarity", ransac_mm=0.012)
    assert sol.result.n_rejected > 0
    msg = " ".join(sol.failed)
    assert "they are not outliers" in msg
    assert len(sol.data["misfit"]["not_outliers"]) == sol.result.n_rejected


@pytest.mark.parametrize("seed", range(4))
def test_without_distortion_the_plane_model_is_kept_and_accepted(seed):
    sol = _solve(lens_obs(None, seed=seed))
    assert not sol.data["model"].startswith("lens") and not sol.failed
    assert sol.data["lens"] is None and "stage_T_pixel" in sol.data["transforms"]


def test_residuals_far_above_the_configured_repeatability_fail():
    sol = _solve(lens_obs(None, stage_sigma=0.006))
    assert any("x what the noise explains" in f for f in sol.failed)


def test_forced_lens_with_too_few_points_is_a_clear_error():
    from calib.errors import InsufficientDataError

    with pytest.raises(InsufficientDataError, match="at least 16 points"):
        _solve(lens_obs(LENS, n=3), model="lens")


def test_report_shows_the_distortion_field_and_the_residuals_before_and_after(tmp_path):
    from calib.calibration import write_calibration
    from calib.report import write_report

    sol = _solve(lens_obs(LENS))
    p = tmp_path / "calibration.json"
    write_calibration(p, json.loads(json.dumps(sol.data, default=float)))
    html = write_report(p).read_text()
    assert "<h2>Lens distortion</h2>" in html and "fig-distortion" in html
    assert "Residuals without and with the lens" in html and "fig-before-after" in html
    assert "re-fitted from the recorded pairs (exact)" in html  # the σ map of the lens fit


def test_check_and_export_of_a_lens_calibration(tmp_path):
    import cv2

    from calib.calibration import load, write_calibration
    from calib.drift import drift_vectors
    from calib.export import export_file

    sol = _solve(lens_obs(LENS))
    p = tmp_path / "calibration.json"
    write_calibration(p, json.loads(json.dumps(sol.data, default=float)))
    cal = load(p)
    # calib check's drift: the stored map at the re-measured (raw) centres minus the stage
    raw = np.array([[100.0, 80.0], [1200.0, 950.0]])
    st = cal.pixel_to_stage(raw)
    d = drift_vectors(cal.transform, cal.mount_mode, cal.undistort(raw), st, cal.fixed_mark_xy)
    np.testing.assert_allclose(d, 0.0, atol=1e-12)
    out = export_file(p, "yaml-opencv", tmp_path / "cal.yml")
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    k, dist = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    plane = fs.getNode("stage_T_undistorted").mat()
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    u, v = np.meshgrid(np.linspace(0, 1279, 17), np.linspace(0, 1023, 13))
    whole = np.column_stack([u.ravel(), v.ravel()])
    ideal = cv2.undistortPoints(whole.reshape(-1, 1, 2), k, dist, None, None, k, crit)
    xy = cv2.perspectiveTransform(ideal, plane).reshape(-1, 2)
    np.testing.assert_allclose(xy, cal.pixel_to_stage(whole), rtol=0, atol=1e-6)
