"""``calib check`` on the simulated cell: a fresh calibration passes, a moved camera or
lost steps fail with exit status 1, and every check lands in the history file."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

import calib
from calib.cli import main
from calib.config import parse_config
from calib.drift import HISTORY_NAME, read_history, resolve_check_config, run_check
from calib.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent


def fast_config_text(**replace: str) -> str:
    """configs/sim.toml, 100× faster, a 3×3 grid, 2 frames per point, no θ points."""
    text = (REPO / "configs" / "sim.toml").read_text(encoding="utf-8")
    text = re.sub(r"(?m)^time_scale = .*$", "time_scale = 0.01", text)
    text = re.sub(r"(?m)^nx = \d+", "nx = 3", text)
    text = re.sub(r"(?m)^ny = \d+", "ny = 3", text)
    text = re.sub(r"(?m)^frames_per_point = \d+", "frames_per_point = 2", text)
    text = re.sub(r"(?m)^theta_deg = \[.*\]", "theta_deg = []", text)
    for pattern, new in replace.items():
        text, n = re.subn(pattern, new, text, flags=re.M)
        assert n == 1, pattern
    return text


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A fresh simulated session: (folder, config path)."""
    from calib.session import run_session

    d = tmp_path_factory.mktemp("check")
    cfg_path = d / "cell.toml"
    cfg_path.write_text(fast_config_text(), encoding="utf-8")
    res = run_session(parse_config(cfg_path.read_text(), path=cfg_path), out=d / "session",
                      quiet=True)
    return res.folder, cfg_path


def _variant(session, name: str, **replace: str) -> Path:
    folder, cfg_path = session
    p = cfg_path.with_name(name)
    p.write_text(fast_config_text(**replace), encoding="utf-8")
    return p


def _history(folder: Path) -> list[dict]:
    return read_history(folder / HISTORY_NAME)[0]


def test_fresh_calibration_passes(session, capsys):
    folder, cfg_path = session
    n0 = len(_history(folder))
    rc = main(["check", "--config", str(cfg_path), "--calibration",
               str(folder / "calibration.json")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "OK" in out and "µm" in out
    hist = _history(folder)
    assert len(hist) == n0 + 1
    e = hist[-1]
    assert e["passed"] and e["n_points"] == 3 and len(e["points"]) == 3
    # the drift of a fresh calibration is measurement noise: per-point noise (the fit's
    # residual RMS, dominated by the simulated stage's 1 µm repeatability) plus the
    # calibration's own predicted 1σ, well inside the 10 µm tolerance
    cal = calib.load(folder)
    sig = max(p["sigma_mm"] for p in e["points"])
    bound = 6.0 * math.hypot(cal.rms, sig)
    assert e["max_mm"] < bound, (e["max_mm"], bound)
    assert e["max_mm"] < 0.5 * e["tolerance_mm"]


def test_a_moved_camera_fails_with_its_offset(session, capsys):
    folder, _ = session
    moved = _variant(session, "moved.toml", **{r"^x = 100\.0 ": "x = 100.03 "})
    rc = main(["check", "--config", str(moved), "--calibration", str(folder)])
    out = capsys.readouterr().out
    assert rc == 1, out
    assert "DRIFT" in out
    e = _history(folder)[-1]
    assert not e["passed"]
    # the camera now sees pixel (0, 0) 30 µm further along +x: the stored map is 30 µm short
    np.testing.assert_allclose(e["mean_mm"], [-0.03, 0.0], atol=0.001)
    assert e["max_mm"] == pytest.approx(0.03, abs=0.001)


def test_lost_steps_fail(session, capsys):
    folder, _ = session
    lost = _variant(session, "lost.toml", **{r"^\[sim\.faults\]$": "[sim.faults]\n"
                                                                  "lost_steps_mm = 0.05"})
    rc = main(["check", "--config", str(lost), "--calibration", str(folder), "--no-history"])
    assert rc == 1, capsys.readouterr().out


def test_no_history_leaves_the_history_alone(session, capsys):
    folder, cfg_path = session
    before = (folder / HISTORY_NAME).read_bytes() if (folder / HISTORY_NAME).exists() else b""
    rc = main(["check", "--config", str(cfg_path), "--calibration", str(folder),
               "--points", "1", "--no-history", "--json"])
    captured = capsys.readouterr()
    assert rc == 0
    e = json.loads(captured.out.strip().splitlines()[-1])
    assert e["n_points"] == 1 and len(e["points"]) == 1
    after = (folder / HISTORY_NAME).read_bytes() if (folder / HISTORY_NAME).exists() else b""
    assert after == before


def test_points_below_one_is_an_error(session, capsys):
    folder, cfg_path = session
    rc = main(["check", "--config", str(cfg_path), "--calibration", str(folder),
               "--points", "0"])
    assert rc == 2
    assert "--points" in capsys.readouterr().err


def test_missing_calibration_is_an_error_naming_it(tmp_path, capsys):
    rc = main(["check", "--calibration", str(tmp_path / "nope.json")])
    assert rc == 2
    assert "nope.json" in capsys.readouterr().err


def test_tolerance_override_in_micrometres(session, capsys):
    folder, cfg_path = session
    rc = main(["check", "--config", str(cfg_path), "--calibration", str(folder),
               "--points", "1", "--no-history", "--tolerance-um", "0.000001"])
    assert rc == 1  # nothing measures closer than a picometre
    assert "1e-06 µm" in capsys.readouterr().out


def test_default_config_is_the_one_the_calibration_was_made_with(session):
    folder, cfg_path = session
    cfg = resolve_check_config(calib.load(folder))
    assert cfg.path == cfg_path.resolve()


def test_mount_mode_mismatch_is_a_config_error(session):
    folder, _ = session
    other = _variant(session, "cos.toml", **{r'^mode = "fixed_camera"': 'mode = '
                                                                       '"camera_on_stage"'})
    with pytest.raises(ConfigError, match="camera_on_stage"):
        resolve_check_config(calib.load(folder), other)


def test_run_check_reports_each_point(session):
    folder, cfg_path = session
    cfg = parse_config(cfg_path.read_text(), path=cfg_path)
    seen = []
    out = run_check(calib.load(folder), cfg, n_points=2, history=False, on_point=seen.append)
    assert [p["index"] for p in seen] == [0, 1]
    assert out.passed and out.history_file is None
    assert out.result is not None and out.result.drift_mm.shape == (2, 2)
