"""The simulated cell through a real lens: truth through the lens, detection, resumable plans."""

from __future__ import annotations

from pathlib import Path

import numpy as np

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


def test_truth_of_a_lens_cell_is_the_ideal_map_through_the_lens(tmp_path: Path) -> None:
    from calib.cell import truth_lens, truth_transform

    cfg_path = write(tmp_path, **LENS)
    res = run_session(cfg_path, out=tmp_path / "s", quiet=True)
    data = res.solution.data
    cfg = load_config(cfg_path)
    lens, truth = truth_lens(cfg), truth_transform(cfg)
    c = np.array(data["truth"]["corners_px"])
    expected = np.linalg.norm(res.solution.result.transform.apply(c)
                              - truth.apply(lens.undistort(c)), axis=1) * 1000
    np.testing.assert_allclose(data["truth"]["corner_error_um"], expected, rtol=1e-9)
    # a similarity cannot follow the lens: tens of µm off at the corners
    assert max(data["truth"]["corner_error_um"]) > 20.0
    # the recorded centres are where the lens puts the mark (raw pixels)
    from calib.mount import mark_in_target
    from calib.recording import Recording

    for r in Recording.open(res.folder).records.values():
        t_mark = mark_in_target("fixed_camera", (r.true["x"], r.true["y"]), r.true["theta"] or 0,
                                mark_offset=cfg.sim.mark_offset_mm,
                                mark_theta_deg=cfg.sim.mark_theta_deg, mirrored=True)
        raw = lens.distort(truth.inverse().apply(t_mark.apply(np.zeros(2))))
        assert np.linalg.norm(np.array(r.center) - raw) < 0.5
