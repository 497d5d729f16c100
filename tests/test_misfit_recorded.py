"""The misfit check's size test on a recorded folder (no stage repeatability configured).

One rendered recording (6×6 marks in shuffled order, one frame each, 640×512 px at
20 µm/px); the stage positions
written to poses.csv are the true ones, those of a healthy stage (2 µm repeatability), or
those of a stage with 30 µm of backlash: each position off by ±15 µm per axis by the
direction the axis last moved in (the images are of where the stage truly was, the recorded
positions are what a stage with backlash would report), or the same stage with every point
approached from one side (each position off by the same +15 µm: a constant the map absorbs).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.camera import SimCamera
from calib.cli import main
from calib.transform import Transform2D

TRUTH = Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="pixel",
                                 scale=0.02, mirrored=True)


def _approach_signs(stage: np.ndarray) -> np.ndarray:
    """Per axis, the direction of the last move along that axis."""
    d = np.sign(np.diff(stage, axis=0, prepend=stage[:1] - 1.0))
    for i in range(1, len(d)):
        d[i] = np.where(d[i] == 0, d[i - 1], d[i])
    return d


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory):
    """Images of the marks where the stage truly was, and a function writing a folder."""
    root = tmp_path_factory.mktemp("misfit")
    images = root / "images"
    images.mkdir()
    pose = [(0.0, 0.0, 0.0)]
    cam = SimCamera(lambda: pose[0], truth=TRUTH, mode="fixed_camera", family="tag36h11",
                    tag_id=3, size_mm=2.0, size_wh=(640, 512), mark_offset=(0.8, 0.5),
                    mark_theta_deg=7.0,
                    render_options={"blur_sigma": 1.2, "noise_sigma": 2.0, "supersample": 2})
    cam.open()
    xs, ys = np.meshgrid(np.linspace(102.0, 110.8, 6), np.linspace(101.6, 108.2, 6))
    true = np.column_stack([xs.ravel(), ys.ravel()])[np.random.default_rng(5).permutation(36)]
    for k, (x, y) in enumerate(true):
        pose[0] = (x, y, 0.0)
        cv2.imwrite(str(images / f"img{k:03d}.png"), cam.capture(1, tag=k)[0])

    def folder(name: str, recorded: np.ndarray) -> Path:
        f = root / name
        f.mkdir()
        rows = ["image,x,y"]
        for k, (x, y) in enumerate(recorded):
            os.link(images / f"img{k:03d}.png", f / f"img{k:03d}.png")
            rows.append(f"img{k:03d}.png,{x:.4f},{y:.4f}")
        (f / "poses.csv").write_text("\n".join(rows) + "\n", encoding="utf-8")
        return f

    rng = np.random.default_rng(1)
    return {"exact": folder("exact", true),
            "healthy": folder("healthy", true + rng.normal(0, 0.002, true.shape)),
            "backlash": folder("backlash", true + 0.015 * _approach_signs(true)),
            "one_sided": folder("one_sided", true + 0.015)}


def _json(folder: Path, capsys, *extra: str) -> tuple[int, dict]:
    code = main(["recalibrate", str(folder), "--tag-id", "3", "--json", *extra])
    return code, json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def backlash(recording, tmp_path_factory: pytest.TempPathFactory):
    """``calib recalibrate --json --out cal.json`` of the backlash recording: exit status,
    the JSON printed and the calibration file written."""
    cal = tmp_path_factory.mktemp("backlash") / "cal.json"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["recalibrate", str(recording["backlash"]), "--tag-id", "3", "--json",
                     "--out", str(cal)])
    return code, json.loads(buf.getvalue()), cal


def test_a_backlash_recording_is_refused_without_a_configured_repeatability(backlash) -> None:
    code, out, _ = backlash
    mf = out["misfit"]
    assert code == 1 and not out["accepted"] and not mf["ok"]
    assert out["rms"] > 0.010 and mf["ratio"] > 3 and mf["p_value"] < 1e-4
    assert mf["noise"]["assumed"] and mf["noise"]["repeatability_mm"] == 0.0025
    assert mf["expected_rms_mm"] < 0.004
    assert any("misfit" in f and "2.5 µm assumed" in f and "backlash" in f
               for f in out["failed_checks"])


def test_a_backlash_recording_names_backlash_as_the_cause_and_the_fix(backlash) -> None:
    _, out, _ = backlash
    mf = out["misfit"]
    assert mf["structures"][0]["group"] == "backlash"
    assert mf["structures"][0]["model"] == ""
    failed = next(f for f in out["failed_checks"] if "misfit" in f)
    assert "split by the direction each point was approached from" in failed
    assert 'motion.approach = "one_sided"' in failed and "use model" not in failed


def test_the_same_stage_approached_from_one_side_is_accepted(recording, capsys) -> None:
    code, out = _json(recording["one_sided"], capsys)
    assert code == 0 and out["accepted"] and out["misfit"]["ok"]
    assert out["rms"] < 0.002


@pytest.mark.parametrize("name", ["exact", "healthy"])
def test_the_same_marks_on_a_healthy_stage_are_accepted(recording, capsys, name) -> None:
    code, out = _json(recording[name], capsys)
    mf = out["misfit"]
    assert code == 0 and out["accepted"] and mf["ok"] and mf["noise"]["assumed"]
    assert mf["ratio"] < (0.1 if name == "exact" else 1.2)
    assert mf["noise"]["frame_source"] == "mark corners" and 0 < mf["noise"]["frame_px"] < 0.03


def test_the_summary_says_the_size_test_its_assumption_and_its_verdict(recording,
                                                                      capsys) -> None:
    assert main(["recalibrate", str(recording["healthy"]), "--tag-id", "3"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "misfit check: residuals" in text and "2.5 µm assumed (a healthy stage's" in text
    line = next(ln for ln in text.split("misfit check:")[1:2])
    assert ": ok" in line.split("model comparison")[0]
    assert main(["recalibrate", str(recording["backlash"]), "--tag-id", "3"]) == 1
    text = " ".join(capsys.readouterr().out.split())
    assert "misfit check: residuals" in text and "structure: backlash" in text
    assert "FAILED" in text


def test_a_given_repeatability_replaces_the_assumption_and_is_named(recording, capsys) -> None:
    code, out = _json(recording["healthy"], capsys, "--repeatability-mm", "0.02")
    noise = out["misfit"]["noise"]
    assert code == 0 and out["misfit"]["ok"] and not noise["assumed"]
    assert noise["repeatability_source"] == "--repeatability-mm"
    assert "(--repeatability-mm)" in noise["text"]
    # a large repeatability passes the size test: the split by direction still names backlash
    code, out = _json(recording["backlash"], capsys, "--repeatability-mm", "0.02")
    assert code == 1 and out["misfit"]["ratio"] < 2.0
    assert [s["group"] for s in out["misfit"]["structures"]] == ["backlash"]
    assert main(["recalibrate", str(recording["backlash"]), "--repeatability-mm", "-1"]) == 2
    assert "--repeatability-mm: expected a stage repeatability ≥ 0 mm" in capsys.readouterr().err


def test_the_report_shows_the_misfit_check_and_its_assumption(backlash, tmp_path) -> None:
    assert main(["report", str(backlash[2]), "--out", str(tmp_path / "r.html")]) == 0
    html = (tmp_path / "r.html").read_text(encoding="utf-8")
    row = html.split("<td>misfit check</td>")[1].split("</tr>")[0]
    assert "2.5 µm assumed" in row and "x what the noise explains" in row
