"""calibration.json: schema, load(), the script API, mount modes, θ mapping, never overwritten."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import calib
from calib.calibration import Calibration, load, schema_path, write_calibration
from calib.errors import CalibrationFileError, FrameMismatchError, InvalidInputError
from calib.mount import fit_targets, mark_in_target
from calib.observe import Observation
from calib.solve import SolveSettings, solve
from calib.transform import Points, Transform2D

TRUTH = Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="pixel",
                                 scale=0.01, mirrored=True)
SIZE = (1280, 1024)


def grid_obs(truth: Transform2D = TRUTH, *, mode: str = "fixed_camera", noise_px: float = 0.02,
             mark_xy: tuple[float, float] = (0.0, 0.0), seed: int = 0,
             side_px: float = 200.0) -> list[Observation]:
    """Observations of a 5×5 grid of pixel positions with Gaussian pixel noise."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(150, 1130, 5), np.linspace(150, 870, 5))
    pix = np.column_stack([u.ravel(), v.ravel()])
    tgt = truth.apply(pix)
    stage = tgt if mode == "fixed_camera" else np.asarray(mark_xy) - tgt
    seen = pix + rng.normal(0, noise_px, pix.shape)
    return [Observation(i, [f"images/p{i:04d}_f0.png"], seen[i], np.array([0.01, 0.01]),
                        stage[i], stage[i].copy(), None, side_px)
            for i in range(len(pix))]


@pytest.fixture(scope="module")
def solution():
    return solve(grid_obs(), SolveSettings(mark_size_mm=2.0), image_size=SIZE,
                 meta={"truth_transform": TRUTH})


@pytest.fixture(scope="module")
def schema() -> dict:
    return json.loads(schema_path().read_text())


def test_calibration_json_validates_against_its_schema(solution, schema) -> None:
    import jsonschema

    jsonschema.Draft202012Validator(schema).validate(solution.data)


def test_schema_rejects_a_calibration_without_transforms(solution, schema) -> None:
    import jsonschema

    bad = {k: v for k, v in solution.data.items() if k != "transforms"}
    with pytest.raises(jsonschema.ValidationError, match="transforms"):
        jsonschema.validate(bad, schema)


def test_schema_ships_in_the_package() -> None:
    assert schema_path().parent.name == "schemas" and schema_path().parent.parent.name == "calib"


def test_load_round_trips_and_maps_pixels_like_the_fit(tmp_path: Path, solution) -> None:
    p = tmp_path / "calibration.json"
    assert write_calibration(p, solution.data) is None
    cal = calib.load(p)
    assert isinstance(cal, calib.Calibration)
    uv = np.array([[0.0, 0.0], [640.0, 512.0], [1279.0, 1023.0]])
    np.testing.assert_allclose(cal.pixel_to_stage(uv), solution.result.transform.apply(uv),
                               rtol=0, atol=1e-12)
    assert cal.model == solution.result.model and cal.mirrored
    assert cal.rms == pytest.approx(solution.result.rms)
    assert calib.load(tmp_path).path == p  # a session folder works too


def test_pixel_to_stage_keeps_the_input_shape(solution) -> None:
    cal = solution.calibration
    assert cal.pixel_to_stage([640.0, 512.0]).shape == (2,)
    assert cal.pixel_to_stage(np.zeros((7, 2))).shape == (7, 2)
    with pytest.raises(InvalidInputError, match=r"shape \(2,\) or \(N, 2\)"):
        cal.pixel_to_stage(np.zeros((3, 3)))


def test_frame_checked_points_are_accepted_and_checked(solution) -> None:
    cal = solution.calibration
    out = cal.pixel_to_stage(Points([[640.0, 512.0]], "pixel"))
    assert isinstance(out, Points) and out.frame == "stage"
    back = cal.stage_to_pixel(out)
    assert isinstance(back, Points) and back.frame == "pixel"
    np.testing.assert_allclose(back.xy, [[640.0, 512.0]], atol=1e-9)
    with pytest.raises(FrameMismatchError, match="expected points in frame 'pixel'.*'stage'"):
        cal.pixel_to_stage(out)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(-2000, 3000), st.floats(-2000, 3000)), min_size=1,
                max_size=20))
def test_stage_to_pixel_inverts_pixel_to_stage(uv: list[tuple[float, float]]) -> None:
    cal = _SOLUTION.calibration
    pts = np.array(uv)
    np.testing.assert_allclose(cal.stage_to_pixel(cal.pixel_to_stage(pts)), pts, atol=1e-7)


_SOLUTION = solve(grid_obs(seed=3), SolveSettings(), image_size=SIZE)


def test_parameters_come_with_their_uncertainty(solution) -> None:
    p = solution.calibration.params
    assert set(p) >= {"x", "y", "theta_deg", "scale"}
    assert p["x"].value == pytest.approx(solution.result.params["x"])
    assert p["scale"].sigma == pytest.approx(solution.result.sigma["scale"])
    assert p["scale"].sigma > 0
    assert p["x"].unit == "mm" and "±" in str(p["theta_deg"])


def test_fit_recovers_the_truth_within_its_own_uncertainty(solution) -> None:
    z = solution.data["truth"]["param_error_sigma"]
    assert all(abs(z[k]) < 4 for k in ("x", "y", "theta_deg", "scale")), z
    tr = solution.data["truth"]
    assert all(e < 4 * s for e, s in zip(tr["corner_error_um"], tr["corner_sigma_um"],
                                          strict=True))


def test_user_frames_join_the_frame_graph(solution) -> None:
    cal = solution.calibration
    stage_T_nozzle = Transform2D.from_xytheta(1.5, -2.0, 0.0, target="stage", source="nozzle")
    cal.frames.add(stage_T_nozzle, provenance="nozzle offset")
    nozzle_T_pixel = cal.transform_between("nozzle", "pixel")
    assert (nozzle_T_pixel.target, nozzle_T_pixel.source) == ("nozzle", "pixel")
    uv = np.array([[10.0, 20.0], [600.0, 700.0]])
    np.testing.assert_allclose(nozzle_T_pixel.apply(uv),
                               stage_T_nozzle.inverse().apply(cal.pixel_to_stage(uv)), atol=1e-9)
    assert set(cal.frames.frames) == {"nozzle", "pixel", "stage"}


def test_predicted_sigma_interpolates_the_fit_covariance(solution) -> None:
    cal = solution.calibration
    u = np.array(solution.data["sigma_map"]["u"])
    v = np.array(solution.data["sigma_map"]["v"])
    nodes = np.array([[u[0], v[0]], [u[3], v[5]], [u[-1], v[-1]]])
    np.testing.assert_allclose(cal.predict_sigma(nodes), solution.result.predict_sigma(nodes),
                               rtol=1e-9)
    mid = np.array([[333.0, 444.0]])
    assert cal.predict_sigma(mid)[0] == pytest.approx(solution.result.predict_sigma(mid)[0],
                                                      rel=0.05)


def test_points_table_has_residuals_inlier_flags_and_loo(solution) -> None:
    pts = solution.data["points"]
    assert len(pts) == 25 and all(p["used"] and p["inlier"] for p in pts)
    res = np.array([p["residual_mm"] for p in pts])
    np.testing.assert_allclose(res, solution.result.residuals)
    assert all(p["loo_error_mm"] >= p["residual_norm_mm"] for p in pts)


def test_outlier_is_rejected_and_flagged() -> None:
    obs = grid_obs(seed=1)
    obs[7].stage = obs[7].stage + 0.2  # 200 µm off: a lost step
    sol = solve(obs, SolveSettings(ransac_mm=0.02), image_size=SIZE)
    assert sol.result.rejected.tolist() == [7]
    assert [p["inlier"] for p in sol.data["points"]].count(False) == 1
    assert not sol.data["points"][7]["inlier"]


def test_rejected_fraction_above_tolerance_fails() -> None:
    obs = grid_obs(seed=1)
    for i in (1, 5, 9, 13, 17, 21):
        obs[i].stage = obs[i].stage + np.array([0.3, -0.1]) * (1 + i / 10)
    sol = solve(obs, SolveSettings(ransac_mm=0.02, max_rejected_fraction=0.2))
    assert sol.failed and "rejected as outliers" in sol.failed[0]


def test_scale_check_compares_mark_size_with_fitted_scale() -> None:
    good = solve(grid_obs(side_px=200.0), SolveSettings(mark_size_mm=2.0))
    assert good.data["scale_check"]["ok"]
    assert abs(good.data["scale_check"]["relative_difference"]) < 1e-3
    bad = solve(grid_obs(side_px=180.0), SolveSettings(mark_size_mm=2.0, scale_check_rel=0.05))
    sc = bad.data["scale_check"]
    assert not sc["ok"] and sc["relative_difference"] == pytest.approx(200 / 180 - 1, rel=1e-3)
    assert any("λ check" in w for w in bad.warnings)


def test_camera_on_stage_fits_head_T_pixel_with_the_sign_flipped() -> None:
    head_T_pixel = Transform2D.from_xytheta(-6.4, 5.12, 0.3, target="head", source="pixel",
                                            scale=0.01, mirrored=True)
    mark = (150.0, 100.0)
    obs = grid_obs(head_T_pixel, mode="camera_on_stage", mark_xy=mark, noise_px=0.0)
    sol = solve(obs, SolveSettings(mode="camera_on_stage", fixed_mark_xy=mark, model="similarity"))
    cal = sol.calibration
    assert cal.transform.target == "head" and "head_T_pixel" in sol.data["transforms"]
    assert cal.head_T_pixel.allclose(head_T_pixel, atol=1e-9)
    # the mark seen at pixel uv from stage position s is at the fixed mark position
    for o in obs[:3]:
        np.testing.assert_allclose(cal.pixel_to_stage(o.pixel, stage_xy=o.stage), mark, atol=1e-9)
        np.testing.assert_allclose(cal.stage_to_pixel(mark, stage_xy=o.stage), o.pixel, atol=1e-7)
    with pytest.raises(InvalidInputError, match="pass stage_xy"):
        cal.pixel_to_stage([1.0, 2.0])
    with pytest.raises(InvalidInputError, match="head_T_pixel"):
        _ = cal.stage_T_pixel


def test_fixed_camera_refuses_a_stage_position() -> None:
    with pytest.raises(InvalidInputError, match="only applies to mount mode camera_on_stage"):
        _SOLUTION.calibration.pixel_to_stage([1.0, 2.0], stage_xy=[0.0, 0.0])


def test_mount_targets_flip_sign_for_a_camera_on_the_stage() -> None:
    s = np.array([[10.0, 20.0], [11.0, 20.0]])
    np.testing.assert_array_equal(fit_targets("fixed_camera", s), s)
    np.testing.assert_array_equal(fit_targets("camera_on_stage", s, (5.0, 5.0)),
                                  [[-5.0, -15.0], [-6.0, -15.0]])
    with pytest.raises(InvalidInputError, match="mount mode must be one of"):
        fit_targets("upside_down", s)


def theta_obs(truth: Transform2D, offset: np.ndarray, at: np.ndarray,
              angles: list[float]) -> list[Observation]:
    """θ points: the mark, offset from the θ axis, seen at several stage angles."""
    out = []
    for k, th in enumerate(angles):
        t_mark = mark_in_target("fixed_camera", at, th, mark_offset=offset)
        uv = truth.inverse().apply(t_mark.apply([0.0, 0.0]))
        out.append(Observation(100 + k, [f"t{k}.png"], uv, None, at.copy(), at.copy(), th,
                               200.0))
    return out


def test_rotation_centre_and_theta_mapping_from_theta_points() -> None:
    offset, at = np.array([0.8, 0.5]), np.array([106.4, 104.9])
    obs = grid_obs(noise_px=0.0) + theta_obs(TRUTH, offset, at, [-60, -30, 0, 30, 60])
    sol = solve(obs, SolveSettings(), image_size=SIZE)
    rc = sol.calibration.rotation_centre
    assert rc is not None and sol.data["rotation_centre"]["n_points"] == 5
    # the θ axis, in the fitted stage frame, is where the mark would be at θ = 0 minus its offset
    np.testing.assert_allclose(rc.stage, at - offset, atol=1e-6)
    np.testing.assert_allclose(rc.pixel, TRUTH.inverse().apply(at - offset), atol=1e-4)
    assert rc.arc_deg == pytest.approx(120.0, abs=1.0)
    # θ points do not enter the xy fit except the one at θ = 0
    used = [p["used"] for p in sol.data["points"] if p["kind"] == "theta"]
    assert used == [False, False, True, False, False]
    # a mark seen at angle θ maps back to where it is at θ = 0: the commanded position
    cal = sol.calibration
    for o in obs[25:]:
        np.testing.assert_allclose(cal.pixel_to_stage(o.pixel, theta_deg=o.theta), at, atol=1e-6)
        moved = cal.pixel_to_stage(o.pixel + 0.0, theta_deg=o.theta, stage_xy=at + [1.0, 0.0])
        assert np.all(np.isfinite(moved))


def test_theta_mapping_needs_a_rotation_centre() -> None:
    with pytest.raises(InvalidInputError, match="needs a rotation centre"):
        _SOLUTION.calibration.pixel_to_stage([1.0, 2.0], theta_deg=10.0)


def test_existing_calibration_is_kept_under_its_time(tmp_path: Path, solution) -> None:
    p = tmp_path / "calibration.json"
    write_calibration(p, solution.data)
    first = p.read_text()
    newer = {**solution.data, "created": "2030-01-01T00:00:00+00:00"}
    backup = write_calibration(p, newer)
    stamp = solution.data["created"].replace("-", "").replace(":", "")[:15]
    assert backup is not None and backup.name == f"calibration.{stamp}.json"
    assert backup.read_text() == first
    assert json.loads(p.read_text())["created"] == "2030-01-01T00:00:00+00:00"
    assert write_calibration(p, newer) is None  # the same content: left as it is, no backup
    again = write_calibration(p, {**newer, "created": "2031-01-01T00:00:00+00:00"})
    assert again is not None and again != backup
    assert again.name == "calibration.20300101T000000.json"
    assert json.loads(again.read_text())["created"].startswith("2030")


def test_invalid_calibration_files_are_named(tmp_path: Path, solution) -> None:
    p = tmp_path / "c.json"
    p.write_text('{"schema": "calib.calibration",\n "x": }')
    with pytest.raises(CalibrationFileError, match=r"c.json:2:\d+: invalid JSON"):
        load(p)
    p.write_text(json.dumps({**solution.data, "schema_version": 99}))
    with pytest.raises(CalibrationFileError, match="unsupported schema_version 99"):
        load(p)
    p.write_text(json.dumps({"schema": "other"}))
    with pytest.raises(CalibrationFileError, match="not a calibration file"):
        load(p)
    with pytest.raises(CalibrationFileError, match="no such calibration file"):
        load(tmp_path / "missing.json")
    d = {k: v for k, v in solution.data.items() if k != "sigma"}
    with pytest.raises(CalibrationFileError, match="missing key"):
        Calibration(d)


def test_summary_mentions_model_and_rms(solution) -> None:
    s = solution.calibration.summary()
    assert "stage_T_pixel" in s and "similarity" in s and "µm" in s
    assert math.isfinite(solution.calibration.rms)



def test_load_refuses_a_calibration_that_failed_its_checks_unless_allowed(tmp_path: Path,
                                                                           schema) -> None:
    import jsonschema

    strict = SolveSettings(mark_size_mm=2.0, max_rms_mm=1e-6)  # far below the noise
    sol = solve(grid_obs(), strict, image_size=SIZE)
    assert sol.data["accepted"] is False
    assert "max_rms_mm" in sol.data["failed_checks"][0]
    jsonschema.Draft202012Validator(schema).validate(sol.data)
    p = tmp_path / "calibration.json"
    write_calibration(p, sol.data)
    with pytest.raises(CalibrationFileError, match=r"failed its acceptance checks.*max_rms_mm"):
        calib.load(p)
    cal = calib.load(p, allow_failed=True)
    assert not cal.accepted and cal.failed_checks


def test_an_accepted_calibration_says_so(solution) -> None:
    assert solution.data["accepted"] is True and solution.data["failed_checks"] == []
    assert Calibration(solution.data).accepted


def _head_calibration() -> Calibration:
    head_T_pixel = Transform2D.from_xytheta(-6.4, 5.12, 0.3, target="head", source="pixel",
                                            scale=0.01, mirrored=True)
    obs = grid_obs(head_T_pixel, mode="camera_on_stage", mark_xy=(150.0, 100.0), noise_px=0.0)
    return solve(obs, SolveSettings(mode="camera_on_stage", fixed_mark_xy=(150.0, 100.0),
                                    model="similarity")).calibration


def test_camera_on_stage_maps_n_points_with_one_stage_position_each_or_one_for_all() -> None:
    cal = _head_calibration()
    uv = np.array([[100.0, 200.0], [640.0, 512.0], [1000.0, 900.0]])
    s = np.array([[150.0, 100.0], [151.0, 99.0], [149.0, 101.0]])
    each = cal.pixel_to_stage(uv, stage_xy=s)
    np.testing.assert_allclose(each, cal.head_T_pixel.apply(uv) + s, atol=1e-12)
    np.testing.assert_allclose(cal.pixel_to_stage(uv, stage_xy=s[0]),
                               cal.head_T_pixel.apply(uv) + s[0], atol=1e-12)
    np.testing.assert_allclose(cal.stage_to_pixel(each, stage_xy=s), uv, atol=1e-9)


@pytest.mark.parametrize(
    ("stage_xy", "match"),
    [
        ([[150.0, 100.0], [151.0, 100.0]], r"stage_xy has 2 rows for 1 point"),
        ([150.0, 100.0, 0.0], r"stage_xy must have shape"),
        ([math.nan, 100.0], r"stage_xy contain NaN"),
        ("here", r"stage_xy must be numbers"),
    ],
)
def test_camera_on_stage_rejects_a_bad_stage_position(stage_xy, match: str) -> None:
    cal = _head_calibration()
    with pytest.raises(InvalidInputError, match=match):
        cal.pixel_to_stage([640.0, 512.0], stage_xy=stage_xy)
    with pytest.raises(InvalidInputError, match=match):
        cal.stage_to_pixel([150.0, 100.0], stage_xy=stage_xy)


@pytest.mark.parametrize("bad", ["ab", [[1.0, 2.0], [3.0]], None])
def test_non_numeric_points_are_an_invalid_input_error(solution, bad) -> None:
    with pytest.raises(InvalidInputError, match="pixel positions"):
        solution.calibration.pixel_to_stage(bad)
    with pytest.raises(InvalidInputError, match="stage positions"):
        solution.calibration.stage_to_pixel(bad)


def test_theta_mapping_follows_the_rotation_centre_when_the_stage_has_moved() -> None:
    offset, at = np.array([0.8, 0.5]), np.array([106.4, 104.9])
    obs = grid_obs(noise_px=0.0) + theta_obs(TRUTH, offset, at, [-60, -30, 0, 30, 60])
    cal = solve(obs, SolveSettings(), image_size=SIZE).calibration
    moved = at + np.array([1.0, -0.5])
    for th in (-45.0, 20.0):  # the mark carried to `moved`, then turned by θ about the axis
        t_mark = mark_in_target("fixed_camera", moved, th, mark_offset=offset)
        uv = TRUTH.inverse().apply(t_mark.apply([0.0, 0.0]))
        np.testing.assert_allclose(cal.pixel_to_stage(uv, theta_deg=th, stage_xy=moved), moved,
                                   atol=1e-6)


def test_writing_a_calibration_to_a_folder_or_a_missing_folder_is_a_typed_error(
    tmp_path: Path, solution
) -> None:
    with pytest.raises(CalibrationFileError,
                       match="is a folder; the calibration needs a file name"):
        write_calibration(tmp_path, solution.data)
    with pytest.raises(CalibrationFileError, match=r"folder .*nodir does not exist"):
        write_calibration(tmp_path / "nodir" / "calibration.json", solution.data)
    assert list(tmp_path.iterdir()) == []


def test_a_backup_that_appears_meanwhile_is_never_overwritten(tmp_path: Path, solution,
                                                               monkeypatch) -> None:
    import calib.output as co

    p = tmp_path / "calibration.json"
    write_calibration(p, solution.data)
    first = p.read_bytes()
    real_link = co.os.link
    stolen: list[Path] = []

    def racing_link(src, dst):  # another writer takes the name between check and link
        if not stolen:
            Path(dst).write_text("the other writer's backup")
            stolen.append(Path(dst))
        return real_link(src, dst)

    monkeypatch.setattr(co.os, "link", racing_link)
    backup = write_calibration(p, {**solution.data, "created": "2030-01-01T00:00:00+00:00"})
    assert stolen[0].read_text() == "the other writer's backup"
    assert backup is not None and backup != stolen[0] and backup.read_bytes() == first


def test_without_hard_links_the_previous_calibration_is_copied(tmp_path: Path, solution,
                                                               monkeypatch) -> None:
    import calib.output as co

    p = tmp_path / "calibration.json"
    write_calibration(p, solution.data)
    first = p.read_bytes()

    def no_link(src, dst):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(co.os, "link", no_link)
    backup = write_calibration(p, {**solution.data, "created": "2030-01-01T00:00:00+00:00"})
    assert backup is not None and backup.read_bytes() == first
    assert json.loads(p.read_text())["created"].startswith("2030")


def test_camera_on_stage_graph_reaches_stage_once_stage_T_head_is_added() -> None:
    from calib.errors import UnknownFrameError

    cal = _head_calibration()
    with pytest.raises(UnknownFrameError, match=r"unknown frame 'stage'.*add stage_T_head"):
        cal.transform_between("stage", "pixel")
    s = np.array([148.0, 101.0])
    cal.frames.add(Transform2D.from_xytheta(*s, 0.0, target="stage", source="head"))
    uv = np.array([[640.0, 512.0], [10.0, 20.0]])
    np.testing.assert_allclose(cal.transform_between("stage", "pixel").apply(uv),
                               cal.pixel_to_stage(uv, stage_xy=s), atol=1e-12)


def _set(d: dict, path: tuple, value) -> dict:
    """A deep copy of ``d`` with the field at ``path`` replaced (a hand edit)."""
    out = json.loads(json.dumps(d, allow_nan=True))
    t = out
    for k in path[:-1]:
        t = t[k]
    t[path[-1]] = value
    return out


_HAND_EDITS = [
    (("transforms", "stage_T_pixel", "matrix", 0, 1), "0.0x", r"transforms\.stage_T_pixel"
     r"\.matrix\[0\]\[1\]: expected a number, got \"0\.0x\""),
    (("params", "scale"), "big", r"params\.scale: expected a number, got \"big\""),
    (("params", "scale"), 1.0, r"params\.scale: 1\.0 disagrees with the matrix"),
    (("params", "x"), math.nan, r"params\.x: expected a finite number, got NaN"),
    (("mirrored",), "yes", r"mirrored: expected true or false, got \"yes\""),
    (("mirrored",), False, r"mirrored: is false but the matrix flips handedness"),
    (("cov",), "oops", r"cov: expected an array or null, got \"oops\""),
    (("cov",), [[1.0, 0.0], [0.0, 1.0]], r"cov: expected 4×4 \(param_names has 4 names\)"),
    (("transforms", "stage_T_pixel", "matrix", 1, 1), math.inf,
     r"transforms\.stage_T_pixel\.matrix: expected finite numbers"),
    (("transforms", "stage_T_pixel", "matrix"), [[0, 0, 1], [0, 0, 2], [0, 0, 1]],
     r"transforms\.stage_T_pixel\.matrix: is singular"),
    (("sigma_map", "sigma_mm"), [[0.001]], r"sigma_map\.sigma_mm: expected \d+×\d+"),
    (("created",), "yesterday", r"created: expected an ISO 8601 time"),
    (("points", 3, "pixel"), [1.0], r"points\[3\]\.pixel: .*1\.0"),
    (("mount", "mode"), "hanging", r"mount\.mode must be one of"),
    (("rotation_centre",), {"pixel": [1, 2]}, r"rotation_centre: missing key 'pixel_sigma'"),
]


@pytest.mark.parametrize(("path", "value", "message"), _HAND_EDITS,
                         ids=[".".join(map(str, e[0])) + f"={e[1]!r:.12}" for e in _HAND_EDITS])
def test_a_hand_edited_calibration_is_refused_naming_file_and_field(tmp_path: Path, solution,
                                                                    path, value, message) -> None:
    good = tmp_path / "calibration.json"
    write_calibration(good, solution.data)
    data = json.loads(good.read_text())
    if path[0] == "rotation_centre":
        assert data["rotation_centre"] is None  # the fixture has no θ points: add a bad one
    p = tmp_path / "edited.json"
    p.write_text(json.dumps(_set(data, path, value)))
    with pytest.raises(CalibrationFileError, match=rf"edited\.json: {message}"):
        load(p)


def test_a_file_nested_too_deeply_is_a_calibration_file_error(tmp_path: Path) -> None:
    p = tmp_path / "deep.json"
    p.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(CalibrationFileError, match="deep.json: .*nested too deeply"):
        load(p)


def test_what_the_session_writes_passes_the_numeric_checks(solution) -> None:
    head = _head_calibration()
    for data in (solution.data, head.data):
        Calibration(json.loads(json.dumps(data, default=float)))


@pytest.mark.parametrize("command", ["export", "report", "check"])
def test_every_command_reading_a_hand_edited_calibration_exits_2_naming_the_field(
        tmp_path: Path, solution, command, capsys) -> None:
    from calib.cli import main

    good = tmp_path / "calibration.json"
    write_calibration(good, solution.data)
    data = _set(json.loads(good.read_text()), ("params", "scale"), "big")
    good.write_text(json.dumps(data))
    argv = {"export": ["export", str(good), "--format", "yaml-opencv"],
            "report": ["report", str(good)],
            "check": ["check", "--calibration", str(good)]}[command]
    assert main(argv) == 2
    out = capsys.readouterr()
    assert f"calib {command}: error: {good}: params.scale: expected a number" in out.err
    assert "Traceback" not in out.err and out.out == ""


@functools.cache
def _turned(theta: float) -> tuple[Transform2D, str]:
    """(truth, calibration.json text) of a camera turned ``theta`` degrees (noise-free)."""
    truth = Transform2D.from_xytheta(100.0, 110.0, theta, target="stage", source="pixel",
                                     scale=0.01, mirrored=True)
    sol = solve(grid_obs(truth, noise_px=0.0), SolveSettings(mark_size_mm=2.0),
                image_size=SIZE)
    return truth, json.dumps(sol.data, default=float)


@pytest.mark.parametrize("theta", [179.9996, -179.9996, 180.0, -180.0004])
def test_a_camera_turned_half_a_turn_writes_a_calibration_that_loads(tmp_path: Path,
                                                                     theta) -> None:
    truth, text = _turned(theta)
    p = tmp_path / "calibration.json"
    write_calibration(p, json.loads(text))
    cal = load(p)
    uv = np.array([[0.0, 0.0], [1279.0, 1023.0]])
    np.testing.assert_allclose(cal.pixel_to_stage(uv), truth.apply(uv), atol=0.002)


@pytest.mark.parametrize(("matrix_deg", "stored_deg", "ok"), [
    (179.9996, -180.0004, True),  # the same angle across the ±180° seam
    (-179.9996, 180.0004, True),
    (179.9996, -180.0004 - 1e-5, True),  # ... and 1e-5° apart (either way): within the
    (-179.9996, 180.0004 + 1e-5, True),  # tolerance
    (179.9996, -180.0004 + 1e-5, True),
    (-179.9996, 180.0004 - 1e-5, True),
    (179.9996, 179.9996 - 360.0 + 0.01, False),  # 0.01° apart across the seam
    (-179.9996, -179.9996 + 360.0 - 0.01, False),
])
def test_the_stored_camera_angle_is_checked_against_the_matrix_across_the_seam(
        tmp_path: Path, matrix_deg, stored_deg, ok) -> None:
    good = tmp_path / "calibration.json"
    write_calibration(good, json.loads(_turned(matrix_deg)[1]))
    data = json.loads(good.read_text())
    assert data["params"]["theta_deg"] == pytest.approx(matrix_deg, abs=1e-7)
    p = tmp_path / "edited.json"
    p.write_text(json.dumps(_set(data, ("params", "theta_deg"), stored_deg)))
    if ok:
        assert load(p).params["theta_deg"].value == stored_deg
    else:
        with pytest.raises(CalibrationFileError,
                           match=r"edited\.json: params\.theta_deg: .* disagrees with the matrix"):
            load(p)
