"""The `calib fit` command."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calib.cli import main
from calib.errors import InvalidInputError
from calib.fit import read_pairs_csv

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data" / "pairs.csv"
KEYS = {
    "model", "matrix", "scale", "theta_deg", "x", "y", "mirrored", "rms", "max",
    "n_points", "n_rejected", "sigma",
}  # fmt: skip


def run_json(capsys, *argv: str) -> dict:
    assert main(["fit", *argv, "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # exactly one JSON object
    return json.loads(out)


def test_json_has_the_documented_keys_and_maps_pixels_to_stage(capsys):
    d = run_json(capsys, str(SAMPLE), "--ransac", "0.05")
    assert KEYS <= set(d)
    uv, xy = read_pairs_csv(SAMPLE)
    m = np.asarray(d["matrix"])
    mapped = (np.column_stack([uv, np.ones(len(uv))]) @ m.T)[:, :2]
    keep = np.ones(len(uv), bool)
    keep[d["rejected"]] = False
    assert np.max(np.linalg.norm(mapped[keep] - xy[keep], axis=1)) == pytest.approx(d["max"])
    # the sample camera: 0.02 mm/px, 1.3 deg, mirrored, one gross outlier (data row 17)
    assert d["mirrored"] is True and d["model"] == "similarity"
    assert d["scale"] == pytest.approx(0.02, rel=1e-3)
    assert d["theta_deg"] == pytest.approx(1.3, abs=0.02)
    assert d["n_points"] == 25 and d["n_rejected"] == 1 and d["rejected_lines"] == [19]
    assert {"x", "y", "theta_deg", "scale"} <= set(d["sigma"])
    assert d["recommendation"]["model"] == "similarity"


def test_json_for_each_explicit_model(capsys):
    for model in ("similarity", "anisotropic", "affine", "projective"):
        d = run_json(capsys, str(SAMPLE), "--model", model, "--ransac", "0.05")
        assert d["model"] == model and KEYS <= set(d) and d["n_rejected"] == 1


def test_rigid_model_on_pixel_data_reports_that_nothing_fits(capsys):
    # a rigid map (scale 1) cannot take pixels to mm: RANSAC finds no consensus
    assert main(["fit", str(SAMPLE), "--model", "rigid", "--ransac", "0.05"]) == 2
    assert "RANSAC kept" in capsys.readouterr().err


def test_scale_option_fits_rigid_scale(capsys):
    d = run_json(capsys, str(SAMPLE), "--scale", "0.02")
    assert d["model"] == "rigid_scale" and d["scale"] == pytest.approx(0.02)
    assert d["sigma"]["scale"] == 0.0


def test_scale_with_a_model_that_fits_scale_is_refused(capsys):
    assert main(["fit", str(SAMPLE), "--model", "affine", "--scale", "0.02"]) == 2
    assert "--scale" in capsys.readouterr().err


def test_forcing_the_wrong_handedness_gives_a_bad_fit(capsys):
    right = run_json(capsys, str(SAMPLE), "--model", "similarity", "--mirror", "yes")
    wrong = run_json(capsys, str(SAMPLE), "--model", "similarity", "--mirror", "no")
    assert right["mirrored"] is True and wrong["mirrored"] is False
    assert wrong["rms"] > 10 * right["rms"]


def test_text_summary_shows_sigma_outliers_and_recommendation(capsys):
    assert main(["fit", str(SAMPLE)]) == 0
    out = capsys.readouterr().out
    assert "±" in out and "rms" in out and "recommended: similarity" in out
    assert "suspect pairs" in out and "[19]" in out
    assert main(["fit", str(SAMPLE), "--ransac", "0.05"]) == 0
    out = capsys.readouterr().out
    assert "rejected pairs are on CSV line(s) [19]" in out


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("u,v,x,y\n1,2,3,4\n5,abc,7,8\n", r"line 3, column 2 \('v'\): expected a finite number"),
        ("u,v,x,y\n1,2,3,4\n5,6,7\n", "line 3: expected 4 fields"),
        ("u,v,x\n1,2,3\n", "line 1: header lacks column 'y'"),
        ("u,v,x,y\n1,2,3,nan\n", r"line 2, column 4 \('y'\)"),
        ("", "empty file"),
        ("u,v,x,y\n", "no data rows"),
    ],
)
def test_malformed_csv_names_line_and_column(tmp_path, capsys, content, match):
    f = tmp_path / "bad.csv"
    f.write_text(content)
    with pytest.raises(InvalidInputError, match=match):
        read_pairs_csv(f)
    assert main(["fit", str(f)]) == 2
    err = capsys.readouterr().err
    assert "calib fit: error:" in err and "bad.csv" in err


def test_missing_file_is_an_error_not_a_traceback(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "nope.csv")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_csv_with_extra_columns_comments_and_any_column_order(tmp_path):
    f = tmp_path / "pairs.csv"
    f.write_text("# from session 3\nid,x,y,u,v\n\na,10,20,1,2\nb,30,40,3,4\n")
    uv, xy, lines = read_pairs_csv(f, return_lines=True)
    np.testing.assert_array_equal(uv, [[1, 2], [3, 4]])
    np.testing.assert_array_equal(xy, [[10, 20], [30, 40]])
    assert lines.tolist() == [4, 5]


def test_console_script_runs_in_a_subprocess():
    proc = subprocess.run(
        [sys.executable, "-m", "calib", "fit", str(SAMPLE), "--json", "--ransac", "0.05"],
        capture_output=True,
        text=True,
        check=False,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["n_rejected"] == 1


def test_text_summary_gives_every_number_its_unit(capsys):
    assert main(["fit", str(SAMPLE), "--model", "projective", "--ransac", "0.05"]) == 0
    out = capsys.readouterr().out
    assert "target units" not in out
    assert re.search(r"rms += [\d.e+-]+ mm, max = [\d.e+-]+ mm", out)
    assert re.search(r"\bx += [\d.e+-]+ ± [\d.e+-]+ mm\n", out)
    assert re.search(r"theta += [\d.e+-]+ ± [\d.e+-]+ deg\n", out)
    assert re.search(r"scale += [\d.e+-]+ ± [\d.e+-]+ mm/px\n", out)
    assert re.search(r"h31=[\d.e+-]+±[\d.e+-]+ 1/px", out) and "h13=" in out
    assert re.search(r"rms mm +max mm", out)
