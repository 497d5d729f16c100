"""``calib check`` on the simulated cell: a fresh calibration passes, a moved camera or
lost steps fail with exit status 1, and every check lands in the history file."""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest

import calib
from calib.cli import main
from calib.config import parse_config
from calib.drift import HISTORY_NAME, read_history, resolve_check_config, run_check
from calib.errors import ConfigError
from tests.simcfg import ideal_sim_text

REPO = Path(__file__).resolve().parent.parent


def fast_config_text(**replace: str) -> str:
    """configs/sim.toml's cell through an ideal lens on the explicit area (tests/simcfg.py),
    100× faster, a 3×3 grid, 2 frames per point, no θ points."""
    text = ideal_sim_text()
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
    # (plus the stage's 1 µm and what the stored plane map leaves of the tilted camera's
    # keystone at the check's points)
    assert e["max_mm"] == pytest.approx(0.03, abs=0.002)


def test_lost_steps_fail(session, capsys):
    folder, _ = session
    lost = _variant(session, "lost.toml", **{r"^\[sim\.faults\]$": "[sim.faults]\n"
                                                                  "lost_steps_mm = 0.05"})
    rc = main(["check", "--config", str(lost), "--calibration", str(folder), "--no-history",
               "--json"])
    captured = capsys.readouterr()
    assert rc == 1, captured.err
    assert "DRIFT: exceeds the tolerance of 10 µm" in captured.err
    e = json.loads(captured.out.strip().splitlines()[-1])
    assert e["passed"] is False and e["n_points"] == 3 and len(e["points"]) == 3
    # every move falls 50 µm short of its target while the stage reports the target: the
    # check approaches each point as the calibration did (from 0.2 mm before it, a second
    # short move that loses its 50 µm too, and the play is not all taken up), so the stored
    # map puts the mark 50-150 µm from where the stage says it is (1 µm stage noise)
    d = [p["drift_norm_mm"] for p in e["points"]]
    assert all(0.045 < v < 0.15 for v in d), d
    assert e["max_mm"] > e["tolerance_mm"] and e["max_mm"] >= 0.045


def test_the_check_compares_with_the_read_back_position_not_the_commanded_one(
        session, capsys, monkeypatch):
    """A stage that lands 15 µm from where it was asked and says so truthfully (coarse
    steps, a work offset): the drift is measured against where it says it is."""
    from drivers.base import SerialStage

    folder, cfg_path = session
    delta = np.array([0.012, -0.009])
    real = SerialStage.move_to

    def off_target(self, x, y, theta=None, **kw):
        return real(self, x + delta[0], y + delta[1], theta, **kw)

    monkeypatch.setattr(SerialStage, "move_to", off_target)
    rc = main(["check", "--config", str(cfg_path), "--calibration", str(folder), "--points", "3",
               "--no-history", "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    e = json.loads(captured.out.strip().splitlines()[-1])
    grid = np.array([p["commanded"] for p in calib.load(folder).points if p["kind"] == "grid"])
    for p in e["points"]:  # the read-back, not the position asked for, is what counts
        asked = grid[np.argmin(np.linalg.norm(grid - p["stage"], axis=1))]
        np.testing.assert_allclose(np.asarray(p["stage"]) - asked, delta, atol=0.002)
    assert e["max_mm"] < 0.006  # noise; the commanded position would show the 15 µm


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
    # the shipped camera-on-stage cell (the fixed-camera pattern with only the mode changed
    # is now refused by the config's own field-of-view check)
    other = REPO / "configs" / "camera_on_stage.toml"
    with pytest.raises(ConfigError, match="`mount.mode` is 'camera_on_stage' but .* is a "
                                          "'fixed_camera' calibration"):
        resolve_check_config(calib.load(folder), other)


def test_run_check_reports_each_point(session):
    folder, cfg_path = session
    cfg = parse_config(cfg_path.read_text(), path=cfg_path)
    seen = []
    out = run_check(calib.load(folder), cfg, n_points=2, history=False, on_point=seen.append)
    assert [p["index"] for p in seen] == [0, 1]
    assert out.passed and out.history_file is None
    assert out.result is not None and out.result.drift_mm.shape == (2, 2)


def _edited(session, tmp_path, **change) -> Path:
    """A copy of the session's calibration.json with top-level keys changed."""
    folder, _ = session
    d = json.loads((folder / "calibration.json").read_text(encoding="utf-8"))
    for k, v in change.items():
        if v is None:
            d.pop(k, None)
        else:
            d[k] = v
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps(d), encoding="utf-8")
    return p


def test_a_failed_calibration_is_refused_with_its_reasons(session, tmp_path, capsys):
    _, cfg_path = session
    p = _edited(session, tmp_path, accepted=False,
                failed_checks=["fit RMS 6.93 µm exceeds tolerances.max_rms_mm = 5 µm"])
    rc = main(["check", "--config", str(cfg_path), "--calibration", str(p)])
    err = capsys.readouterr().err
    assert rc == 2
    assert str(p) in err and "NOT accepted" in err and "fit RMS 6.93 µm" in err
    assert "allow_failed" not in err  # a script-API hint means nothing on the command line
    assert "calib session" in err
    assert not (tmp_path / HISTORY_NAME).exists()


def test_more_points_than_recorded_visits_each_once_and_says_so(session, capsys):
    folder, cfg_path = session
    n_grid = sum(1 for p in calib.load(folder).points if p["used"] and p["kind"] == "grid")
    rc = main(["check", "--config", str(cfg_path), "--calibration", str(folder),
               "--points", str(n_grid + 5), "--no-history", "--json"])
    captured = capsys.readouterr()
    assert rc == 0
    e = json.loads(captured.out.strip().splitlines()[-1])
    assert e["n_points"] == n_grid and len(e["points"]) == n_grid
    stages = {tuple(np.round(p["stage"], 3)) for p in e["points"]}
    assert len(stages) == n_grid
    assert f"--points {n_grid + 5} asked, but only {n_grid}" in captured.err


def test_a_calibration_without_points_plans_a_grid_in_the_field(session, tmp_path, capsys):
    _, cfg_path = session
    p = _edited(session, tmp_path, points=[])
    rc = main(["check", "--config", str(cfg_path), "--calibration", str(p), "--points", "4",
               "--no-history", "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    e = json.loads(captured.out.strip().splitlines()[-1])
    assert len(e["points"]) == 4 and e["passed"]
    uv = np.array([q["pixel"] for q in e["points"]])
    assert (uv[:, 0] > 0.2 * 1280).all() and (uv[:, 0] < 0.8 * 1280).all()
    assert (uv[:, 1] > 0.2 * 1024).all() and (uv[:, 1] < 0.8 * 1024).all()


def test_no_points_and_no_image_size_is_an_error_naming_the_file(session, tmp_path, capsys):
    _, cfg_path = session
    folder, _ = session
    cam = json.loads((folder / "calibration.json").read_text())["camera"]
    cam.pop("image_size", None)
    p = _edited(session, tmp_path, points=[], camera=cam)
    rc = main(["check", "--config", str(cfg_path), "--calibration", str(p), "--no-history"])
    err = capsys.readouterr().err
    assert rc == 2
    assert str(p) in err and "image_size" in err


def test_history_names_the_calibration_by_absolute_path(session, monkeypatch, capsys):
    folder, cfg_path = session
    monkeypatch.chdir(folder.parent)
    rc = main(["check", "--config", str(cfg_path), "--calibration",
               f"{folder.name}/calibration.json", "--points", "1"])
    assert rc == 0, capsys.readouterr().out
    assert _history(folder)[-1]["calibration"] == str((folder / "calibration.json").resolve())


def test_points_without_commanded_positions_revisit_their_read_back(session, tmp_path, capsys):
    folder, cfg_path = session
    d = json.loads((folder / "calibration.json").read_text(encoding="utf-8"))
    for p in d["points"]:
        p["commanded"] = None  # as recalibrate writes for a poses.csv without cmd_x, cmd_y
    pts = tmp_path / "calibration.json"
    pts.write_text(json.dumps(d), encoding="utf-8")
    rc = main(["check", "--config", str(cfg_path), "--calibration", str(pts), "--points", "1",
               "--no-history", "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    e = json.loads(captured.out.strip().splitlines()[-1])
    stages = np.array([p["stage"] for p in d["points"] if p["kind"] == "grid"])
    assert np.min(np.linalg.norm(stages - e["points"][0]["stage"], axis=1)) < 0.01


def test_piped_output_is_not_wrapped_mid_phrase(session, capsys):
    folder, cfg_path = session
    rc = main(["check", "--config", str(cfg_path), "--calibration", str(folder), "--points", "1",
               "--no-history"])
    out = capsys.readouterr().out
    assert rc == 0, out
    lines = out.splitlines()
    assert any(ln.startswith("calib check ") and ln.endswith(f"({cfg_path.resolve()})")
               for ln in lines), lines[:2]
    assert any("1σ cal [µm]" in ln and ln.lstrip().startswith("point") for ln in lines)
    header = next(ln for ln in lines if "1σ cal" in ln)
    assert "stage x [mm]" in header and "stage y [mm]" in header  # not eaten as markup
    assert any(ln.startswith("drift: max ") and ln.endswith(" µm") and "tolerance" in ln
               for ln in lines)


def test_check_json_is_the_history_line_with_its_schema(session, capsys):
    folder, cfg_path = session
    rc = main(["check", "--config", str(cfg_path), "--calibration", str(folder), "--points", "1",
               "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    e = json.loads(captured.out.strip().splitlines()[-1])
    assert (e["schema"], e["schema_version"]) == ("calib.drift", 1)
    assert list(e)[:2] == ["schema", "schema_version"]
    assert e == _history(folder)[-1]


def _nothing_may_move(monkeypatch):
    import calib.rig

    def refuse(cfg, *args, **kw):
        raise AssertionError("the stage was opened")

    monkeypatch.setattr(calib.rig, "open_rig", refuse)


def test_an_unwritable_history_is_refused_before_anything_moves(session, tmp_path, capsys,
                                                                monkeypatch):
    _, cfg_path = session
    p = _edited(session, tmp_path)
    (tmp_path / HISTORY_NAME).mkdir()  # unwritable for anyone, root included
    _nothing_may_move(monkeypatch)
    rc = main(["check", "--config", str(cfg_path), "--calibration", str(p)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert f"{tmp_path / HISTORY_NAME}: the check could not be recorded" in err
    assert "nothing has moved" in err and "--no-history" in err
    monkeypatch.undo()
    assert main(["check", "--config", str(cfg_path), "--calibration", str(p), "--points", "1",
                 "--no-history"]) == 0


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0,
                    reason="root writes into read-only folders: chmod proves nothing")
def test_a_read_only_folder_is_refused_before_anything_moves(session, tmp_path, capsys,
                                                             monkeypatch):
    _, cfg_path = session
    p = _edited(session, tmp_path)
    tmp_path.chmod(0o555)
    try:
        _nothing_may_move(monkeypatch)
        assert main(["check", "--config", str(cfg_path), "--calibration", str(p)]) == 2
        assert "--no-history" in capsys.readouterr().err
    finally:
        tmp_path.chmod(0o755)


def test_a_history_that_fails_after_measuring_still_prints_the_verdict(session, tmp_path,
                                                                        capsys, monkeypatch):
    import calib.drift
    from calib.errors import RecordingError

    _, cfg_path = session
    p = _edited(session, tmp_path)

    def disk_full(path, entry, **kw):
        raise RecordingError(f"{path}: cannot append to the drift history: [Errno 28] No "
                             "space left on device")

    monkeypatch.setattr(calib.drift, "append_history", disk_full)
    rc = main(["check", "--config", str(cfg_path), "--calibration", str(p), "--points", "1"])
    captured = capsys.readouterr()
    assert rc == 2
    assert "OK: the calibration holds" in captured.out  # the verdict, measured, is printed
    assert "No space left on device (the verdict above was not recorded)" in captured.err
    assert not (tmp_path / HISTORY_NAME).exists()
