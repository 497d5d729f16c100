"""Whole-field coverage on the simulated cell: no pattern area typed, the grid fills the image."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calib.config import parse_config
from calib.errors import ConfigError
from calib.recording import Recording, read_poses
from calib.session import PointEvent, run_session
from tests.test_session import assert_truth_recovered, config_text

FAST = {"sim.time_scale": "0.01", "pattern.frames_per_point": "1",
        "sim.faults.repeatability_mm": "0.0", "pattern.theta_deg": "[-30.0, 0.0, 30.0]",
        "pattern.start_xy": "[106.4, 104.9]"}


def whole_field_text(**edits: str) -> str:
    text = config_text(**{**FAST, **edits})
    for line in ("x = [102.0, 110.8]\n", "y = [101.6, 108.2]\n"):
        assert line in text
        text = text.replace(line, "", 1)
    return text.replace("nx = 5\n", "").replace("ny = 5\n", "")  # the defaults


def write(tmp_path: Path, **edits: str) -> Path:
    p = tmp_path / "cell.toml"
    p.write_text(whole_field_text(**edits))
    return p


def _grid_corners(folder: Path) -> np.ndarray:
    rec = Recording.open(folder)
    return np.array([f.corners for r in rec.records.values() if r.kind == "grid"
                     for f in r.frames if f.ok])


@pytest.fixture(scope="module")
def whole(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("whole")
    return run_session(write(tmp), out=tmp / "s", quiet=True)


def test_default_grid_covers_the_whole_image_without_a_typed_area(whole) -> None:
    meta = json.loads((whole.folder / "session.json").read_text())
    plan = meta["plan"]
    assert sum(p["kind"] == "grid" for p in plan) == 49  # 7 × 7 by default
    assert meta["field"]["probes"][0]["kind"] == "start" and meta["field"]["notes"] == []
    c = _grid_corners(whole.folder)
    span_u = (c[..., 0].max() - c[..., 0].min()) / 1280
    span_v = (c[..., 1].max() - c[..., 1].min()) / 1024
    assert 0.86 < span_u < 0.92 and 0.86 < span_v < 0.92, (span_u, span_v)
    assert whole.solution.data["accepted"]
    assert whole.timing["field_s"] > 0
    # whole micrometres, as the controller reports them: no rounding error in the pairs
    xy = np.array([[p["x"], p["y"]] for p in plan])
    np.testing.assert_allclose(xy * 1000, np.round(xy * 1000), atol=1e-6)
    assert whole.solution.result.rms < 0.0002  # mm: the detector's floor, no stage noise
    assert_truth_recovered(whole.solution.data)


def test_whole_field_session_resumes_with_its_stored_plan(tmp_path: Path, whole) -> None:
    class Killed(Exception):
        pass

    def kill_after_7(ev: PointEvent) -> None:
        if ev.record.index == 7:
            raise Killed

    cfg = write(tmp_path)
    with pytest.raises(Killed):
        run_session(cfg, out=tmp_path / "s", quiet=True, on_point=kill_after_7)
    first = json.loads((tmp_path / "s" / "session.json").read_text())
    # the grid, 3 backlash points, the θ points and θ's backlash point
    assert len(first["plan"]) == 56
    assert [p["kind"] for p in first["plan"]].count("backlash") == 4
    seen: list[int] = []
    res = run_session(resume=tmp_path / "s", quiet=True,
                      on_point=lambda ev: seen.append(ev.record.index))
    assert seen == list(range(8, 56))
    again = json.loads((tmp_path / "s" / "session.json").read_text())
    assert again["plan"] == first["plan"] and again["field"] == first["field"]  # not re-probed
    ref = whole.solution.data["params"]
    for k in ("x", "y", "theta_deg", "scale"):
        assert res.solution.data["params"][k] == pytest.approx(ref[k], rel=1e-12, abs=1e-12)


def test_pattern_is_clipped_to_the_stage_limits_and_says_so(tmp_path: Path) -> None:
    res = run_session(write(tmp_path, **{"stage.limits.x": "[0.0, 110.0]",
                                         "pattern.nx": "4", "pattern.ny": "4"}),
                      out=tmp_path / "s", quiet=True)
    meta = json.loads((res.folder / "session.json").read_text())
    assert any("clipped to the stage limits" in n for n in meta["field"]["notes"])
    rows = read_poses(res.folder / "poses.csv")
    assert max(r.x for r in rows) <= 110.0
    assert all(p["xy"][0] <= 110.0 for p in meta["field"]["probes"])


def test_simulated_start_without_the_mark_in_view_is_a_config_error() -> None:
    text = whole_field_text().replace("start_xy = [106.4, 104.9]\n", "")
    with pytest.raises(ConfigError, match=r"`pattern.start_xy`: .*mark is not in view"):
        parse_config(text, path="sim.toml")
    with pytest.raises(ConfigError, match=r"`pattern.y`: pattern.x is given but pattern.y"):
        parse_config(text.replace("[pattern]\n", "[pattern]\nx = [102.0, 110.8]\n"),
                     path="sim.toml")


def test_camera_on_stage_whole_field_is_planned_around_the_fixed_mark() -> None:
    from calib.plan import plan_field_points
    from calib.simview import SimView

    root = Path(__file__).resolve().parent.parent
    text = (root / "configs" / "camera_on_stage.toml").read_text()
    text = text.replace("x = [145.5, 154.5]\n", "").replace("y = [96.5, 103.5]\n", "")
    text = text.replace("[pattern]\n", "[pattern]\nstart_xy = [150.0, 100.0]\n")
    cfg = parse_config(text, path="c.toml")  # the load-time search and view check pass
    view = SimView(cfg)
    field = view.probe(tuple(cfg.pattern.start_xy))
    plan = plan_field_points(cfg.pattern, field, limits=(cfg.stage.limits.x,
                                                         cfg.stage.limits.y))
    out = np.array([view.outline(p.x, p.y, p.theta)[0] for p in plan])
    assert all(view.outline(p.x, p.y, p.theta)[3] for p in plan)
    assert np.ptp(out[..., 0]) / 1280 > 0.86 and np.ptp(out[..., 1]) / 1024 > 0.86
