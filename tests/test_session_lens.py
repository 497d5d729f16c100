"""The default simulated cell (configs/sim.toml: a mild lens, the grid over the whole field)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from calib.calibration import load
from calib.config import load_config
from calib.rig import truth_lens, truth_transform
from calib.session import run_session
from tests.simcfg import sim_text


def test_the_default_cell_has_a_mild_lens_and_is_calibrated_with_it(tmp_path: Path) -> None:
    text = re.sub(r"(?m)^time_scale = .*$", "time_scale = 0.01", sim_text())
    text = re.sub(r"(?m)^frames_per_point = \d+", "frames_per_point = 2", text)
    cfg_path = tmp_path / "sim.toml"
    cfg_path.write_text(text)
    res = run_session(cfg_path, out=tmp_path / "s", quiet=True)
    data = res.solution.data
    # the true lens has k1, k2 only: k3's BIC is within a few points of it on this cell
    # (which order wins depends on the stage's draws); the camera is tilted (configs/sim.toml
    # [sim.camera]), so the map of undistorted pixels is a homography: the projective base
    assert data["model"] in ("lens", "lens_k3"), data["model"]
    assert data["accepted"], data["failed_checks"]
    assert data["misfit"]["ok"] and 4.0 < data["lens"]["displacement_px"] < 8.0
    cal = load(tmp_path / "s")
    cfg = load_config(cfg_path)
    u, v = np.meshgrid(np.linspace(0, 1279, 17), np.linspace(0, 1023, 13))
    whole = np.column_stack([u.ravel(), v.ravel()])
    true = truth_transform(cfg, commanded=True).apply(truth_lens(cfg).undistort(whole))
    err = np.hypot(*(cal.pixel_to_stage(whole) - true).T)
    sigma = cal.predict_sigma(whole)
    # right over the whole image within its own 1σ map (the corners are extrapolated)
    assert np.all(err < 4.0 * sigma + 0.001), (err.max(), sigma.max())
    # a plane map of the same points is ~50 µm off at the corners, and not accepted
    plane = res.solution.comparison.results["similarity"]
    assert np.hypot(*(plane.predict(whole) - true).T).max() > 0.02
