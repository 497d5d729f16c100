"""sample_data/: the rendered session is consistent with its truth and detects to it."""

from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from calib.detect import detect_one

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"


def _poses():
    with open(SAMPLE / "poses.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return rows


def _truth():
    return json.loads((SAMPLE / "truth.json").read_text())


def test_sample_session_layout_and_size():
    rows = _poses()
    assert list(rows[0]) == ["image", "x", "y"]
    assert len(rows) >= 12
    assert all((SAMPLE / r["image"]).is_file() for r in rows)
    total = sum(p.stat().st_size for p in SAMPLE.iterdir() if p.is_file())
    assert total <= 2_000_000


def test_true_centres_are_pixel_T_stage_of_the_stage_positions():
    truth = _truth()
    pixel_T_stage = np.linalg.inv(np.array(truth["stage_T_pixel"]))
    for r in _poses():
        p = pixel_T_stage @ [float(r["x"]), float(r["y"]), 1.0]
        np.testing.assert_allclose(p[:2] / p[2], truth["centers_px"][r["image"]], atol=1e-5)
    s = truth["params"]
    assert s["mirrored"] and s["scale"] == pytest.approx(0.05)


def test_detected_centres_match_the_truth():
    truth = _truth()
    errs = []
    for r in _poses():
        det = detect_one(SAMPLE / r["image"], family=truth["mark"]["family"],
                         tag_id=truth["mark"]["id"])
        errs.append(det.center - truth["centers_px"][r["image"]])
    errs = np.array(errs)
    assert np.abs(errs).max() < 0.06
    assert np.sqrt(np.mean(np.sum(errs**2, axis=1))) < 0.04


def test_generator_reproduces_the_recorded_session(tmp_path):
    spec = importlib.util.spec_from_file_location("make_sample", SAMPLE / "make_sample.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main(tmp_path)
    assert json.loads((tmp_path / "truth.json").read_text()) == _truth()
    assert (tmp_path / "poses.csv").read_text() == (SAMPLE / "poses.csv").read_text()
    from calib.detect import load_image

    for name in ("frame_00.png", "frame_07.png"):
        np.testing.assert_array_equal(load_image(tmp_path / name), load_image(SAMPLE / name))
