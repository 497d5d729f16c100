"""The simulated cell through a real lens: truth through the lens, detection, resumable plans."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calib.config import load_config
from calib.session import run_session
from tests.test_session import config_text

LENS = {"sim.lens.k1": "-0.08", "sim.lens.k2": "0.02", "sim.lens.p1": "0.0004",
        "sim.lens.p2": "-0.0003"}
FAST = {"sim.time_scale": "0.01", "pattern.nx": "4", "pattern.ny": "4",
        "pattern.frames_per_point": "1", "pattern.theta_deg": "[]",
        "sim.faults.repeatability_mm": "0.0", "fit.model": '"similarity"'}


def write(tmp_path: Path, **edits: str) -> Path:
    p = tmp_path / "cell.toml"
    p.write_text(config_text(**{**FAST, **edits}))
    return p


@pytest.fixture(scope="module")
def lens_session(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("lens")
    cfg_path = write(tmp, **LENS, **{"pattern.frames_per_point": "2"})
    return cfg_path, run_session(cfg_path, out=tmp / "s", quiet=True)


def _true_raw_centre(cfg, lens, truth, r) -> np.ndarray:
    from calib.mount import mark_in_target

    t_mark = mark_in_target("fixed_camera", (r.true["x"], r.true["y"]), r.true["theta"] or 0,
                            mark_offset=cfg.sim.mark_offset_mm,
                            mark_theta_deg=cfg.sim.mark_theta_deg, mirrored=True)
    return lens.distort(truth.inverse().apply(t_mark.apply(np.zeros(2))))


def test_truth_of_a_lens_cell_is_the_ideal_map_through_the_lens(lens_session) -> None:
    from calib.rig import truth_lens, truth_transform

    cfg_path, res = lens_session
    data = res.solution.data
    cfg = load_config(cfg_path)
    lens, truth = truth_lens(cfg), truth_transform(cfg)
    c = np.array(data["truth"]["corners_px"])
    # the truth of the comparison: the map for the commanded positions (backlash's b/2)
    expected = np.linalg.norm(res.solution.result.transform.apply(c)
                              - truth_transform(cfg, commanded=True).apply(lens.undistort(c)),
                              axis=1) * 1000
    np.testing.assert_allclose(data["truth"]["corner_error_um"], expected, rtol=1e-9)
    # a similarity cannot follow the lens: tens of µm off at the corners
    assert max(data["truth"]["corner_error_um"]) > 20.0
    # the recorded centres are where the lens puts the mark (raw pixels)
    from calib.recording import Recording

    for r in Recording.open(res.folder, lock=False).records.values():
        raw = _true_raw_centre(cfg, lens, truth, r)
        assert np.linalg.norm(np.array(r.center) - raw) < 0.5


def test_recorded_frames_remeasured_through_the_true_lens_lose_the_bent_edge_bias(
        lens_session) -> None:
    from calib.observe import LensRemeasure, detect_settings, observations_from_records
    from calib.recording import Recording
    from calib.rig import truth_lens, truth_transform

    cfg_path, res = lens_session
    cfg = load_config(cfg_path)
    lens, truth = truth_lens(cfg), truth_transform(cfg)
    rec = Recording.open(res.folder, lock=False)
    remeasure = LensRemeasure(res.folder, list(rec.records.values()), detect_settings(cfg))
    assert len(remeasure.frames) == 2 * len(rec.records)
    true = {r.index: _true_raw_centre(cfg, lens, truth, r) for r in rec.records.values()}

    def rms(obs) -> float:
        e = np.array([o.pixel - true[o.index] for o in obs])
        return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))

    plain, _ = observations_from_records(list(rec.records.values()))
    again, skipped = remeasure(None)  # without a lens: the recorded measurement again
    assert not skipped
    np.testing.assert_allclose([o.pixel for o in again], [o.pixel for o in plain], atol=2e-3)
    through, skipped = remeasure(lens)
    assert not skipped and [o.index for o in through] == [o.index for o in plain]
    assert rms(plain) > 0.05 and rms(through) < 0.015, (rms(plain), rms(through))
    assert all(o.scatter_px is not None for o in through)
