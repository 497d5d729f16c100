"""Proof by placement, small: calibrate the simulated cell, place parts, compare with truth."""

from __future__ import annotations

import math

import pytest

from calib.pnp.config import default_pnp_config_path, parse_pnp_config
from calib.pnp.ops import CellCalibration
from calib.pnp.procedure import run_cell
from calib.pnp.simplace import nominal_calibration, run_placements


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pnp")
    text = default_pnp_config_path().read_text(encoding="utf-8")
    text = text.replace("time_scale = 0.02", "time_scale = 0.002")
    p = tmp / "pnp.toml"
    p.write_text(text, encoding="utf-8")
    cfg = parse_pnp_config(text, path=p)
    res = run_cell(cfg, out=tmp / "run", quiet=True)
    return cfg, CellCalibration.load(res.calibration_path)


def test_parts_land_within_microns_of_their_targets_as_the_covariance_predicts(calibrated):
    cfg, cal = calibrated
    r = run_placements(cfg, cal, n_parts=12, seed=3)
    s = r.summary()
    assert s["placed"] == 12 and not r.failed
    assert s["rms_um"] < 6.0 and s["max_um"] < 18.0, s
    assert s["rms_deg"] < 0.1
    assert 0.4 < s["rms_um"] / s["pred_um"] < 2.5, s
    assert s["pick_um"] < 10.0  # nozzle_over puts the tip where it meant to


def test_the_nozzle_offset_left_nominal_misplaces_parts_by_hundreds_of_microns(calibrated):
    cfg, cal = calibrated
    s = run_placements(cfg, nominal_calibration(cal, cfg, "head_T_nozzle"), n_parts=4,
                       seed=4).summary()
    assert s["rms_um"] > 50.0 and not math.isnan(s["pick_um"])
