"""The head camera at two heights: the nozzle puts the slide on a spacer (``[spacer]``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calib.errors import ConfigError, InvalidInputError
from calib.pnp.config import default_pnp_config_path, parse_pnp_config

BASE = default_pnp_config_path().read_text(encoding="utf-8")
SPACER = "\n[spacer]\nthickness_mm = 3.0\nxy = [75.0, 50.0]\n"


def _cfg(tmp_path: Path, spacer: str = SPACER):
    text = BASE + spacer
    text = text.replace("time_scale = 0.02", "time_scale = 0.002")
    text = text.replace("down_n = 4", "down_n = 3")
    tmp_path.mkdir(parents=True, exist_ok=True)
    p = tmp_path / "pnp.toml"
    p.write_text(text, encoding="utf-8")
    return parse_pnp_config(text, path=p)


@pytest.mark.parametrize("spacer, match", [
    ("thickness_mm = 0.02\nxy = [75.0, 50.0]", r"spacer.thickness_mm.*coincide"),
    ("thickness_mm = 45.0\nxy = [75.0, 50.0]",
     r"spacer.thickness_mm.*outside the Z limits \[0, 50\]"),
    ("thickness_mm = 30.0\nxy = [75.0, 50.0]", r"spacer.thickness_mm.*not below heights.safe_z"),
    ("thickness_mm = -1.0\nxy = [75.0, 50.0]", r"spacer.thickness_mm"),
    ("thickness_mm = 3.0\nxy = [62.0, 50.0]", r"spacer.xy.*not clear of the slide at its park"),
    ("thickness_mm = 3.0\nxy = [248.0, 50.0]", r"spacer.xy.*outside stage.limits.x"),
    ("thickness_mm = 3.0\nxy = [75.0, 50.0]\nsize_mm = [4.0, 4.0]",
     r"spacer.size_mm.*do not fit on the spacer"),
])
def test_a_bad_spacer_is_refused_naming_its_key(tmp_path, spacer, match):
    with pytest.raises(ConfigError, match=match):
        _cfg(tmp_path, f"\n[spacer]\n{spacer}\n")


def test_a_simulated_spacer_needs_the_spacer_table():
    with pytest.raises(ConfigError, match=r"sim.spacer.*needs the \[spacer\] table"):
        parse_pnp_config(BASE + "\n[sim.spacer]\nthickness_mm = 3.1\n")


def test_the_spacer_is_an_obstacle_and_the_slide_rests_on_it(tmp_path):
    """A nozzle below the spacer's top beside it collides (as on a real machine); a slide put
    down over it lies on its top, and back on the bed at its own height."""
    from calib.pnp.simcell import make_world

    cfg = _cfg(tmp_path)
    w = make_world(cfg)
    (spacer,) = w.obstacles
    assert spacer.top_z == pytest.approx(12.0)  # the bed at 9, 3 mm thick
    cx, cy = (spacer.x[0] + spacer.x[1]) / 2, (spacer.y[0] + spacer.y[1]) / 2
    ax = w.axis  # the tip is at head + axis (runout aside)
    w.check_motion({"X": cx - 20 - ax[0], "Y": cy - ax[1], "Z": 11.0},
                   {"X": cx - ax[0], "Y": cy - ax[1], "Z": 11.0})
    assert [c.obstacle for c in w.collisions] == ["spacer"]
    w.check_motion({"X": cx - 20 - ax[0], "Y": cy - ax[1], "Z": 40.0},
                   {"X": cx - ax[0], "Y": cy - ax[1], "Z": 40.0})
    assert len(w.collisions) == 1  # at Safe Z it clears
    slide = w.objects["slide"]
    grip = slide.grip_point()
    head = (grip[0] - ax[0] - w.runout[0], grip[1] - ax[1] - w.runout[1], 0.0)
    assert w.pick(head, 10.0) == "slide"
    d = np.array([cx, cy]) - np.array(w.pose_of("slide", head)[:2])
    w.place((head[0] + d[0], head[1] + d[1], 0.0))
    assert slide.top_z == pytest.approx(13.0)
    assert w.pick((head[0] + d[0], head[1] + d[1], 0.0), 13.0) == "slide"
    w.place(head)
    assert slide.top_z == pytest.approx(10.0)


def test_the_dry_run_walks_the_spacer_visit(tmp_path):
    from calib.pnp.dryrun import dry_run

    out = dry_run(_cfg(tmp_path))
    where = [w for w, _ in out.lines]
    assert any(w.endswith("zplace") for w in where) and any(w.endswith("downz") for w in where)
    zs = [ln for w, ln in out.lines if w.endswith("zplace") and " Z13" in ln]
    assert zs, "the slide is put on the spacer at place_z + 3 mm"


@pytest.mark.slow
def test_the_cell_measures_the_head_camera_on_the_spacer_and_places_on_boards(tmp_path):
    """The slide on a 3 mm spacer: one pinhole camera gives the head camera's working
    distance and tilt (truth 60 mm, 0.7° about X); fiducials on boards 0, 1.6 and 3.2 mm
    thick are then located to the truth, and ignoring the board costs tens of µm. The
    slide ends at its park place, nothing collided."""
    import json

    from calib.height import HeightModel
    from calib.pnp.heights import summary_sigma
    from calib.pnp.ops import CellCalibration
    from calib.pnp.procedure import run_cell
    from calib.pnp.simplace import run_placements

    cfg = _cfg(tmp_path)
    worlds = []
    res = run_cell(cfg, out=tmp_path / "run", quiet=True,
                   on_point=lambda ev: worlds.append(ev.rig.world))
    assert res.data["accepted"], res.data["failed_checks"]
    assert worlds and worlds[-1].collisions == []  # sideways only at Safe Z: never the spacer
    m = res.data["height_models"]["down"]
    assert m["z_cal"] == 10.0
    hm = HeightModel.from_dict(m["model"])
    s, sig = hm.summary(), summary_sigma(hm)
    assert s["heights_mm"] == [10.0, 13.0] and s["looking"] == "down"
    assert sig["working_distance_mm"] < 0.5 and sig["tilt_x_deg"] < 0.05
    assert abs(s["working_distance_mm"] - 60.0) < 3 * sig["working_distance_mm"]
    assert abs(s["tilt_x_deg"] - 0.7) < 3 * sig["tilt_x_deg"]
    assert abs(s["tilt_y_deg"]) < 3 * sig["tilt_y_deg"]
    world = json.loads((tmp_path / "run" / "sim_world.json").read_text(encoding="utf-8"))
    slide = world["objects"][0]
    assert slide["top_z"] == 10.0 and not slide["carried"]
    assert abs(slide["x"] - 58.1) < 1.0 and abs(slide["y"] - 52.6) < 1.0  # where look saw it
    html = (tmp_path / "run" / "cell_report.html").read_text(encoding="utf-8")
    assert "id='heights-down'" in html and 'id="fig-heights-down"' in html
    cal = CellCalibration.load(res.calibration_path)
    for board in (0.0, 1.6, 3.2):
        got = run_placements(cfg, cal, n_parts=3, seed=7, board_mm=board, use_heights=True)
        assert not got.failed and got.summary()["rms_um"] < 6.0, (board, got.summary())
    flat = run_placements(cfg, cal, n_parts=3, seed=7, board_mm=3.2)
    assert flat.summary()["rms_um"] > 20.0
    uv = [320.0, 240.0]
    near = cal.nozzle_over(uv, head_xy=(60.0, 50.0), board_mm=1.6)
    far = cal.nozzle_over(uv, head_xy=(60.0, 50.0), board_mm=15.0)
    assert not near.extrapolated and far.extrapolated  # measured at 10 and 13 mm
    assert far.sigma[0] > near.sigma[0]
    loc = cal.downpixel_to_stage(uv, head_xy=(60.0, 50.0), board_mm=1.6, with_sigma=True)
    v = cal.links.values
    assert np.allclose(loc.xy, near.xy + v[8:10] + v[10:12], atol=1e-9)
    with pytest.raises(InvalidInputError, match="board_mm must be a finite"):
        cal.nozzle_over(uv, head_xy=(60.0, 50.0), board_mm=float("inf"))
    one = CellCalibration.from_dict({**cal.meta, "height_models": {}})
    with pytest.raises(InvalidInputError, match=r"board_mm.*\[spacer\]"):
        one.downpixel_to_stage(uv, head_xy=(60.0, 50.0), board_mm=1.6)


def test_a_place_on_the_spacer_cut_short_is_finished_at_the_spacer_s_height(tmp_path):
    """--resume after a stop in the middle of putting the slide on the spacer: the nozzle
    goes down at the spacer's height (kept in cell_state.json), not the bed's."""
    import json

    from calib.pnp.dryrun import DryStage, _driver
    from calib.pnp.head import STATE_NAME, CellHead

    cfg = _cfg(tmp_path)
    drv = _driver(cfg)
    lines: list[str] = []
    stage = DryStage(drv, drv.axes_at(45.0, 51.0, 90.0, 40.0), lines.append)
    state = tmp_path / STATE_NAME
    state.write_text(json.dumps({"where": "placing", "vacuum": True,
                                 "at": [45.0, 51.0, 90.0, 13.0], "point": 54}), "utf-8")
    done = CellHead(cfg, stage, state_path=state).recover()
    assert "place cut short at head (45.000, 51.000) finished" in done
    assert "G1 Z13.0000 F3000.000" in lines and lines.index("M9") > lines.index(
        "G1 Z13.0000 F3000.000")
    assert json.loads(state.read_text("utf-8"))["where"] == "bed"
