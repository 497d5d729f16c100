"""Detection and the lens fit iterated: the marks re-measured through the fitted lens, refit.

A rendered whole-field session through a board-camera lens (k1 = -0.08, 24 px at the
corners): the straight-edge centres are biased by up to 0.3 px at the corners, the
lens fit on them is ~5σ off the truth at the field corners; re-measured through the
fitted lens (calib.iterate) the session is within ~1σ there.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from calib.calibration import load
from calib.config import load_config
from calib.errors import InsufficientDataError
from calib.fit import fit
from calib.fit.models.lens import lens_model, lens_parts
from calib.iterate import MAX_ROUNDS, iterate_lens
from calib.observe import (
    DetectSettings,
    LensRemeasure,
    detect_folder,
    detect_settings,
    lazy_remeasure,
    observations_from_records,
)
from calib.recalibrate import recalibrate
from calib.recording import Recording
from calib.rig import cell_meta, truth_lens, truth_transform
from calib.session import run_session
from calib.solve import SolveSettings, solve, solve_settings
from tests.test_session import config_text, params
from tests.test_solve_lens import LENS as LENS_OBS_LENS
from tests.test_solve_lens import PLANE, SIZE, lens_obs

LENS = {"sim.lens.k1": "-0.08", "sim.lens.k2": "0.02", "sim.lens.p1": "0.0004",
        "sim.lens.p2": "-0.0003"}
# whole field (no pattern.x/y), a 5×5 grid, 2 frames: ~10 s, most of it rendering
FAST = {"sim.time_scale": "0.01", "pattern.frames_per_point": "2", "pattern.nx": "5",
        "pattern.ny": "5", "pattern.theta_deg": "[]", "pattern.start_xy": "[106.4, 104.9]",
        "sim.faults.repeatability_mm": "0.0", "fit.model": '"auto"'}


def whole_field(text: str) -> str:
    """``text`` without ``x`` and ``y`` in ``[pattern]`` (the grid covers the field)."""
    out, section = [], ""
    for line in text.splitlines():
        m = re.match(r"^\[([^\]]+)\]", line)
        if m:
            section = m.group(1)
        if section == "pattern" and re.match(r"^[xy]\s*=", line):
            continue
        out.append(line)
    return "\n".join(out) + "\n"


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("iterate")
    cfg_path = tmp / "cell.toml"
    cfg_path.write_text(whole_field(config_text(**{**FAST, **LENS})))
    return cfg_path, run_session(cfg_path, out=tmp / "s", quiet=True)


def _solve_once(cfg_path: Path, folder: Path, **kw):
    """The same recording solved without re-measurement (what the session did before)."""
    cfg = load_config(cfg_path)
    records = list(Recording.open(folder, lock=False).records.values())
    obs, skipped = observations_from_records(records)
    meta = {**cell_meta(cfg), "truth_transform": truth_transform(cfg, commanded=True),
            "truth_lens": truth_lens(cfg)}
    if kw.get("remeasure") is True:
        kw["remeasure"] = LensRemeasure(folder, records, detect_settings(cfg))
    return solve(obs, solve_settings(cfg), skipped=skipped, image_size=(1280, 1024), meta=meta,
                 **kw)


def _corner_ratio(data: dict) -> float:
    tr = data["truth"]
    return max(e / s for e, s in zip(tr["corner_error_um"], tr["corner_sigma_um"], strict=True))


def test_a_lens_session_re_measures_the_marks_until_the_centres_stop_moving(session) -> None:
    _, res = session
    data = json.loads((res.folder / "calibration.json").read_text())
    assert data["model"] in ("lens", "lens_similarity") and data["accepted"]
    rem = data["lens"]["remeasure"]
    assert rem["remeasured"] and rem["converged"] and rem["note"] is None
    assert 2 <= rem["iterations"] <= MAX_ROUNDS and rem["kept"] == rem["iterations"]
    shifts = rem["centre_shift_rms_px"]
    assert shifts[0] > 0.1  # the straight-edge bias at the corners of the image
    # each round moves them less, down to the detection's floor (~1e-3 px: there a round
    # may move them a little more than the one before)
    assert all(b < a or b < 1e-3 for a, b in zip(shifts, shifts[1:], strict=False)), shifts
    assert shifts[-1] < 1e-4 or rem["coefficient_change_sigma"][-1] < 0.01
    assert rem["skipped_frames"] == 0 and data["skipped"] == []
    assert load(res.folder).lens is not None  # the file passes the schema and loads
    # the fit is of the re-measured centres: the points table has them
    final = {o.index: o.pixel for o in res.solution.observations}
    for row in data["points"]:
        np.testing.assert_allclose(row["pixel"], final[row["index"]], atol=1e-12)


def test_the_iterated_session_is_right_at_the_field_corners_within_its_own_sigma(
        session) -> None:
    cfg_path, res = session
    data = res.solution.data
    assert _corner_ratio(data) < 2.0, (data["truth"]["corner_error_um"],
                                       data["truth"]["corner_sigma_um"])
    assert data["truth"]["map_error_um"]["max"] < 1.5
    z = data["truth"]["param_error_sigma"]
    assert all(abs(z[k]) < 3.0 for k in ("x", "y", "theta_deg", "scale")), z
    # once, on the straight-edge centres, the same frames are ~5σ of the covariance off at
    # the corners (their bias); the σ there, with the model term of the extrapolated
    # corners, says that it does not know them
    once = _solve_once(cfg_path, res.folder)
    assert once.iteration is None and "remeasure" not in once.data["lens"]
    assert "shape" not in once.data["lens"] and once.result.shape is None
    tr = once.data["truth"]
    assert max(e / s for e, s in zip(tr["corner_error_um"], tr["corner_data_sigma_um"],
                                     strict=True)) > 3.0
    assert all(tr["corner_extrapolated"]) and _corner_ratio(once.data) < 1.0
    assert once.data["truth"]["map_error_um"]["rms"] > 5 * data["truth"]["map_error_um"]["rms"]


def test_the_converged_fit_is_refined_with_the_marks_corners_and_stays_honest(
        session) -> None:
    cfg_path, res = session
    data = res.solution.data
    shape = data["lens"]["shape"]
    n_used = sum(p["used"] for p in data["points"])
    assert shape["n_corner_points"] == shape["n_points"] == n_used
    assert shape["corner_outliers"] == [] and shape["n_groups"] == 1
    assert shape["corner_sigma_px"] < 0.05  # a detector's corner noise: the template fits
    assert res.solution.result.shape is not None
    lens = data["lens"]
    if shape.get("principal_point_fitted"):  # the corners determined it: said so, with σ
        assert {"cx", "cy"} <= set(lens["fitted"]) and lens["sigma"]["cx"] > 0
        true = truth_lens(load_config(cfg_path))
        assert abs(lens["cx"] - true.cx) < 3 * lens["sigma"]["cx"] + 0.1
        assert abs(lens["cy"] - true.cy) < 3 * lens["sigma"]["cy"] + 0.1
    assert not any("shape term" in w for w in data["warnings"])
    # against the centres-only fit of the same re-measured frames
    centres = _solve_once(cfg_path, res.folder, remeasure=True, shape=False)
    assert centres.data["lens"]["shape"] is None and centres.data["lens"]["remeasure"]["kept"]
    a, b = data["truth"], centres.data["truth"]
    assert a["map_error_um"]["rms"] <= 1.05 * b["map_error_um"]["rms"], (a["map_error_um"],
                                                                         b["map_error_um"])
    assert max(a["corner_sigma_um"]) < max(b["corner_sigma_um"])  # the corners add information
    assert _corner_ratio(data) < 2.0  # and the tighter 1σ is still honest


def test_recalibrating_the_folder_gives_the_session_result(session) -> None:
    _, res = session
    again = recalibrate(res.folder)
    a, b = again.solution.data, res.solution.data
    assert a["model"] == b["model"]
    assert a["lens"]["remeasure"]["iterations"] == b["lens"]["remeasure"]["iterations"]
    np.testing.assert_allclose(a["lens"]["remeasure"]["centre_shift_px"],
                               b["lens"]["remeasure"]["centre_shift_px"], rtol=1e-9, atol=1e-12)
    for k in ("k1", "k2", "p1", "p2"):
        assert a["lens"][k] == pytest.approx(b["lens"][k], rel=1e-9, abs=1e-15)
    np.testing.assert_allclose(again.solution.result.predict(np.array([[0.0, 0.0]])),
                               res.solution.result.predict(np.array([[0.0, 0.0]])),
                               rtol=0, atol=1e-12)
    assert again.skipped == [] and len(again.observations) == len(res.solution.observations)


def test_observations_carry_the_mean_corners_of_their_frames(session) -> None:
    cfg_path, res = session
    records = list(Recording.open(res.folder, lock=False).records.values())
    obs, _ = observations_from_records(records)
    by_index = {r.index: r for r in records}
    for o in obs:
        frames = [f.corners for f in by_index[o.index].frames if f.ok]
        assert o.corners.shape == (4, 2)
        np.testing.assert_allclose(o.corners, np.mean(frames, axis=0), atol=1e-12)
    det = detect_folder(res.folder, detect_settings(load_config(cfg_path)))
    assert [o.index for o in det.observations] == [o.index for o in obs]
    assert set(det.windows) == {f.image for r in records for f in r.frames if f.ok}
    np.testing.assert_allclose([o.corners for o in det.observations],
                               [o.corners for o in obs], atol=1e-9)
    # through the lens: the corners of the lens-refined border, raw pixels, same order
    for o, o0 in zip(res.solution.observations, obs, strict=True):
        assert o.corners.shape == (4, 2)
        assert np.max(np.linalg.norm(o.corners - o0.corners, axis=1)) < 2.0
        assert np.linalg.norm(o.corners.mean(axis=0) - o.pixel) < 0.1 * o.side_px


def test_frames_that_cannot_be_re_measured_are_reported_as_skipped(session, tmp_path) -> None:
    cfg_path, res = session
    folder = tmp_path / "s"
    shutil.copytree(res.folder, folder)
    records = sorted(Recording.open(folder, lock=False).records.values(), key=lambda r: r.index)
    gone = records[0].frames[0].image
    (folder / gone).unlink()  # an image lost since the session
    dset = detect_settings(load_config(cfg_path))
    remeasure = LensRemeasure(folder, records, dset)
    assert [s["image"] for s in remeasure.lost] == [gone]
    assert remeasure.lost[0]["kind"] == "file not found"
    # a point whose both frames no longer refine (blank windows)
    victim = records[1].index
    for f in remeasure.frames:
        if remeasure.points[f.point].index == victim:
            f.window[:] = 128
    lens = truth_lens(load_config(cfg_path))
    obs, skipped = remeasure(lens)
    assert victim not in [o.index for o in obs] and len(obs) == len(records) - 1
    kinds = {s["image"]: s["kind"] for s in skipped}
    assert kinds[gone] == "file not found"
    assert [kinds[f.image] for f in records[1].frames] == ["not refined", "not refined"]
    assert all("could not be refined again" in s["reason"] for s in skipped
               if s["kind"] == "not refined")
    # through solve: among the file's skips, counted in the lens block
    obs0, skipped0 = observations_from_records(records)
    cfg = load_config(cfg_path)
    sol = solve(obs0, solve_settings(cfg), skipped=skipped0, image_size=(1280, 1024),
                remeasure=remeasure)
    assert {s["image"] for s in sol.data["skipped"]} == set(kinds)
    assert sol.data["lens"]["remeasure"]["skipped_frames"] == 3
    assert victim not in [p["index"] for p in sol.data["points"]]


# ------------------------------------------------------------------ solve without frames
def _settings() -> SolveSettings:
    return SolveSettings(mark_size_mm=1.0, max_rms_mm=0.02, max_rejected_fraction=0.2,
                         repeatability_mm=0.001)


def _strip(data: dict) -> dict:
    return {k: v for k, v in data.items() if k != "created"}


def test_without_a_remeasure_solve_fits_once_as_before() -> None:
    obs = lens_obs(LENS_OBS_LENS)
    meta = {"truth_transform": PLANE, "truth_lens": LENS_OBS_LENS}
    sol = solve(obs, _settings(), image_size=SIZE, meta=meta)
    assert sol.iteration is None and sol.data["model"] == "lens_similarity"
    assert set(sol.data["lens"]) == {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3",
                                     "fitted", "sigma", "base", "displacement_px"}
    assert not any("re-measure" in w for w in sol.warnings)
    # the fit is the model comparison's fit of the given centres, nothing else
    pix = np.array([o.pixel for o in obs])
    tgt = np.array([o.stage for o in obs])
    direct = fit(pix, tgt, lens_model(SIZE, base="similarity"), mirror="auto", ransac=0.05,
                 source="pixel", target="stage", unit="mm")
    np.testing.assert_allclose(sol.result.predict(pix), direct.predict(pix), atol=1e-9)
    again = solve(lens_obs(LENS_OBS_LENS), _settings(), image_size=SIZE, meta=meta,
                  remeasure=None)
    assert _strip(json.loads(json.dumps(again.data, default=float))) == _strip(
        json.loads(json.dumps(sol.data, default=float)))


def test_a_plane_model_never_calls_the_remeasure() -> None:
    def boom(lens):
        raise AssertionError("re-measured a fit without a lens")

    obs = lens_obs(None)
    plain = solve(obs, _settings(), image_size=SIZE)
    with_cb = solve(lens_obs(None), _settings(), image_size=SIZE, remeasure=boom)
    assert plain.data["lens"] is None and with_cb.iteration is None
    assert _strip(json.loads(json.dumps(with_cb.data, default=float))) == _strip(
        json.loads(json.dumps(plain.data, default=float)))


def test_with_intrinsics_nothing_is_re_measured_and_a_lens_fit_says_why() -> None:
    remeasure, why = lazy_remeasure(lambda: None, DetectSettings(intrinsics="cam.yaml"))
    assert remeasure is None and "camera.intrinsics" in why and "cam.yaml" in why
    sol = solve(lens_obs(LENS_OBS_LENS), _settings(), image_size=SIZE, no_remeasure=why)
    assert any("not re-measured" in w and "camera.intrinsics" in w for w in sol.warnings)
    plane = solve(lens_obs(None), _settings(), image_size=SIZE, no_remeasure=why)
    assert not any("re-measured" in w for w in plane.warnings)


def test_the_lazy_remeasure_builds_once_on_first_use() -> None:
    built = []

    def build():
        built.append(1)
        return lambda lens: ([], [])

    remeasure, why = lazy_remeasure(build, DetectSettings())
    assert why is None and not built
    remeasure(None)
    remeasure(None)
    assert built == [1]


# ------------------------------------------------------------------ the loop itself
def _lens_fit(obs):
    pix = np.array([o.pixel for o in obs])
    tgt = np.array([o.stage for o in obs])
    r = fit(pix, tgt, lens_model(SIZE, base="similarity"), mirror=True, ransac=None,
            source="pixel", target="stage", unit="mm")
    return SimpleNamespace(model="lens_similarity", result=r)


def _shifted(obs, d):
    import dataclasses

    return [dataclasses.replace(o, pixel=o.pixel + d) for o in obs]


def test_a_round_whose_refit_drops_the_lens_is_not_kept() -> None:
    obs = lens_obs(LENS_OBS_LENS)
    first = _lens_fit(obs)
    it = iterate_lens(obs, first, lambda o: SimpleNamespace(model="similarity", result=None),
                      lambda lens: (_shifted(obs, 0.01), []))
    assert it.iterations == 1 and it.kept == 0 and not it.converged
    assert it.fit is first and it.observations == obs and "similarity" in it.note
    assert it.to_dict()["remeasured"] is False


def test_a_round_whose_refit_fails_is_not_kept() -> None:
    obs = lens_obs(LENS_OBS_LENS)
    first = _lens_fit(obs)

    def fails(o):
        raise InsufficientDataError("only 3 usable point(s)")

    it = iterate_lens(obs, first, fails, lambda lens: (obs[:3], []))
    assert it.kept == 0 and it.fit is first and "only 3 usable" in it.note


def test_an_iteration_that_does_not_settle_stops_after_max_rounds_and_says_so() -> None:
    obs = lens_obs(LENS_OBS_LENS)
    calls = []

    def remeasure(lens):
        calls.append(lens_parts(_lens_fit(obs).result) is not None)
        return _shifted(obs, 0.05 * (-1) ** len(calls)), [{"image": "a", "reason": "r"}]

    it = iterate_lens(obs, _lens_fit(obs), _lens_fit, remeasure)
    assert it.iterations == MAX_ROUNDS == len(calls) and not it.converged
    assert "not converged" in it.note and it.kept == MAX_ROUNDS
    assert it.skipped == [{"image": "a", "reason": "r"}]
    assert all(s > 0.05 for s in it.centre_shift_px[1:])


def test_windows_cut_in_memory_are_the_windows_read_back(session, monkeypatch) -> None:
    import calib.observe as observe
    from calib.detect import load_image

    cfg_path, res = session
    records = list(Recording.open(res.folder, lock=False).records.values())
    dset = detect_settings(load_config(cfg_path))
    read = LensRemeasure(res.folder, records, dset)
    windows = {f.image: observe.frame_window(load_image(res.folder / f.image), f.corners)
               for r in records for f in r.frames if f.ok}

    def no_reading(*a, **k):
        raise AssertionError("a frame was read back from disk")

    monkeypatch.setattr(observe, "_window", no_reading)
    cached = LensRemeasure(res.folder, records, dset, windows=windows)
    assert [f.image for f in cached.frames] == [f.image for f in read.frames]
    for a, b in zip(cached.frames, read.frames, strict=True):
        assert np.array_equal(a.window, b.window) and np.array_equal(a.offset, b.offset)
    lens = truth_lens(load_config(cfg_path))
    np.testing.assert_array_equal([o.pixel for o in cached(lens)[0]],
                                  [o.pixel for o in read(lens)[0]])


def test_the_scale_check_of_a_lens_fit_measures_the_mark_in_undistorted_pixels(
        session) -> None:
    """The fitted λ of a lens model is that of undistorted pixels: the mark's side is
    measured there too (in raw pixels the barrel lens shrinks it, +1.8 % here)."""
    _, res = session
    sc = res.solution.data["scale_check"]
    assert sc["ok"] and abs(sc["relative_difference"]) < 0.003, sc
    raw = np.median([o.side_px for o in res.solution.observations])
    assert abs(2.0 / raw / sc["scale_fit"] - 1.0) > 0.01  # what the raw sides would say


def test_the_report_says_how_the_lens_was_measured(session, tmp_path) -> None:
    from calib.report import write_report

    _, res = session
    html = write_report(res.folder / "calibration.json", out=tmp_path / "r.html").read_text()
    data = res.solution.data
    rem, shape = data["lens"]["remeasure"], data["lens"]["shape"]
    assert f"re-measured through the fitted lens {rem['kept']} time(s)" in html
    assert f"refined with the corners of {shape['n_corner_points']} marks" in html
    if "cx" in data["lens"]["fitted"]:
        assert re.search(r"fitted with the marks(&#x27;|')? corners", html)
        assert "(fixed)" not in html


def test_calib_check_measures_a_lens_calibration_through_its_lens(session, monkeypatch) -> None:
    """The check measures the marks as the converged calibration did (through the fitted
    lens): straight-edge centres would carry the distortion's edge bias into the drift."""
    import calib.observe as observe
    from calib.drift import run_check

    cfg_path, res = session
    cfg, cal = load_config(cfg_path), load(res.folder)
    lenses = []
    real = observe.detect_frames

    def spy(images, names, settings, undistorter=None, lens=None):
        lenses.append(lens)
        return real(images, names, settings, undistorter, lens=lens)

    monkeypatch.setattr(observe, "detect_frames", spy)
    out = run_check(cal, cfg, n_points=5, history=False)
    assert lenses and all(ln is cal.lens for ln in lenses)
    through = out.result.norms_mm * 1000
    monkeypatch.setattr(observe, "detect_frames",
                        lambda i, n, s, u=None, lens=None: real(i, n, s, u))
    straight = run_check(cal, cfg, n_points=5, history=False).result.norms_mm * 1000
    assert out.passed and through.max() < 0.5, through  # no stage noise in this cell
    assert straight.max() > 2 * through.max(), (straight, through)


def test_an_interrupted_lens_session_resumes_with_the_same_result(session, tmp_path) -> None:
    """Crash and resume stay exact with the lens iteration: the frames of the first run are
    re-measured from the files on disk, those of the second from memory."""

    class Killed(Exception):
        pass

    def kill_after_7(ev) -> None:
        if ev.record.index == 7:
            raise Killed

    cfg_path, ref = session
    with pytest.raises(Killed):
        run_session(cfg_path, out=tmp_path / "s", quiet=True, on_point=kill_after_7)
    res = run_session(resume=tmp_path / "s", quiet=True)
    a = json.loads((res.folder / "calibration.json").read_text())
    b = json.loads((ref.folder / "calibration.json").read_text())
    assert a["model"] == b["model"] and a["lens"]["remeasure"]["remeasured"]
    assert a["lens"]["remeasure"]["iterations"] == b["lens"]["remeasure"]["iterations"]
    np.testing.assert_allclose(params(res.folder / "calibration.json"),
                               params(ref.folder / "calibration.json"), rtol=1e-12, atol=1e-12)
    for k in ("k1", "k2", "p1", "p2", "cx", "cy"):
        assert a["lens"][k] == pytest.approx(b["lens"][k], rel=1e-12, abs=1e-15), k


# ------------------------------------------------------------------ each criterion alone
class _Rounds:
    """A scripted iteration: each re-measurement moves the centres by ``moves[i]`` (px,
    from the round before) and each refit changes k1 by ``dk1_sigma[i]`` of its 1σ."""

    def __init__(self, moves, dk1_sigma):
        self.obs = lens_obs(LENS_OBS_LENS)
        self.first = _lens_fit(self.obs)
        r = self.first.result
        self.sigma_k1 = r.sigma["k1"]
        self.i_k1 = list(r._model.param_names).index("k1")
        self.moves, self.dk1 = list(moves), list(dk1_sigma)
        self.cur, self.p, self.calls = self.obs, np.asarray(r._p, dtype=float), 0

    def remeasure(self, lens):
        move = np.asarray(self.moves[min(self.calls, len(self.moves) - 1)], dtype=float)
        self.cur = _shifted(self.cur, move)
        return self.cur, []

    def fit_round(self, obs):
        self.p = self.p.copy()
        self.p[self.i_k1] += self.dk1[min(self.calls, len(self.dk1) - 1)] * self.sigma_k1
        self.calls += 1
        return SimpleNamespace(model="lens_similarity",
                               result=dataclasses.replace(self.first.result, _p=self.p))

    def run(self):
        return iterate_lens(self.obs, self.first, self.fit_round, self.remeasure)


def test_centres_that_stopped_moving_converge_after_one_round_while_coefficients_still_change():
    it = _Rounds(moves=[(0.0, 0.0)], dk1_sigma=[5.0]).run()
    assert it.converged and it.iterations == it.kept == 1 and it.note is None
    assert it.centre_shift_rms_px == [0.0] and it.coefficient_change_sigma[0] == pytest.approx(5.0)


def test_coefficients_that_stopped_changing_converge_after_one_round_while_centres_still_move():
    it = _Rounds(moves=[(0.03, 0.04)], dk1_sigma=[0.002]).run()
    assert it.converged and it.iterations == it.kept == 1 and it.note is None
    assert it.coefficient_change_sigma[0] == pytest.approx(0.002, rel=1e-6)


@pytest.mark.parametrize(("move_px", "dk1_sigma", "rounds"), [
    (0.9e-4, 5.0, 1), (1.1e-4, 5.0, MAX_ROUNDS),  # the centre criterion, on both sides
    (0.05, 0.009, 1), (0.05, 0.011, MAX_ROUNDS),  # the coefficient criterion
])
def test_each_convergence_criterion_is_a_threshold(move_px, dk1_sigma, rounds):
    it = _Rounds(moves=[(move_px, 0.0)], dk1_sigma=[dk1_sigma]).run()
    assert it.iterations == rounds and it.converged == (rounds == 1)
    assert (it.note is None) == (rounds == 1)


def test_the_recorded_centre_shift_is_each_rounds_move_from_the_round_before():
    moves = [(0.3, 0.4), (-0.06, 0.08), (0.0, 0.0)]
    it = _Rounds(moves=moves, dk1_sigma=[1.0]).run()
    assert it.iterations == 3 and it.converged
    want = [0.5, 0.1, 0.0]  # |move| of every centre: max = RMS
    np.testing.assert_allclose(it.centre_shift_px, want, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(it.centre_shift_rms_px, want, rtol=1e-9, atol=1e-12)
    assert it.to_dict()["centre_shift_px"] == pytest.approx(want, abs=1e-12)


def test_the_centre_shift_is_the_largest_move_and_the_rms_over_the_points():
    obs = lens_obs(LENS_OBS_LENS)
    moved = list(obs)
    moved[5] = dataclasses.replace(obs[5], pixel=obs[5].pixel + [0.6, -0.8])  # one mark, 1 px
    it = iterate_lens(obs, _lens_fit(obs), _lens_fit, lambda lens: (moved, []), max_rounds=1)
    assert it.centre_shift_px[0] == pytest.approx(1.0, rel=1e-9)
    assert it.centre_shift_rms_px[0] == pytest.approx(1.0 / np.sqrt(len(obs)), rel=1e-9)
