"""`calib cell` moves as the session does (issue 20 items 1, 3, 4 in the cell).

Every point approached from one side (pre-moves inside the limits, Safe Z and the low
zone), the backlash measured with 1σ and written into cell_calibration.json, settling
recorded; on the simulated cell with its realistic defaults (30 / 50 µm, 0.02° of
backlash, ringing). The rendered runs: the default one (links within σ of what a
calibration should find, the backlash within its σ of the simulator's) and a direct one
(refused, naming backlash).
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from calib.errors import ConfigError
from calib.plan import PlannedPoint
from calib.pnp.config import default_pnp_config_path, parse_pnp_config
from calib.pnp.geometry import LINK_NAMES

TEXT = default_pnp_config_path().read_text(encoding="utf-8")


def _cfg(text: str = TEXT, tmp_path=None):
    path = None if tmp_path is None else tmp_path / "cell.toml"
    if path is not None:
        path.write_text(text, encoding="utf-8")
    return parse_pnp_config(text, path=path)


class _Stage:
    """What CellHead asks of a stage, recording every move."""

    def __init__(self) -> None:
        self.head = object()
        self.nozzle = None
        self.settle_s = 0.1
        self.moves: list[tuple] = []

    def move_to(self, x, y, theta=None, *, z=None, feed=None, low=False):
        self.moves.append((round(x, 6), round(y, 6), theta, z, low, self.settle_s))
        return SimpleNamespace(x=x, y=y, theta=theta, z=z)


def _head(cfg):
    from calib.pnp.head import CellHead

    st = _Stage()
    return CellHead(cfg, st), st


def test_every_point_is_reached_by_a_last_move_in_the_approach_direction():
    cfg = _cfg()
    head, st = _head(cfg)
    got = head.move(PlannedPoint(0, "down", 60.0, 50.0, 0.0))  # from nowhere: a pre-move
    assert st.moves == [(59.8, 49.8, -0.5, None, False, 0.0), (60.0, 50.0, 0.0, None, False, 0.1)]
    assert got.approach == {"x": 1, "y": 1, "theta": 1}
    st.moves.clear()
    head.move(PlannedPoint(1, "down", 61.0, 50.5, 0.0))  # + by more than the overshoot
    assert st.moves == [(61.0, 50.5, 0.0, None, False, 0.1)]
    st.moves.clear()
    head.move(PlannedPoint(1, "down", 62.0, 50.5, 0.0))  # along x: y approached afresh
    assert st.moves == [(62.0, 50.3, 0.0, None, False, 0.0), (62.0, 50.5, 0.0, None, False, 0.1)]
    st.moves.clear()
    # x back, y on by less than the overshoot: both from before the point, no settle
    head.move(PlannedPoint(2, "down", 60.5, 50.6, 0.0), settle=False)
    assert st.moves == [(60.3, 50.4, 0.0, None, False, 0.0), (60.5, 50.6, 0.0, None, False, 0.0)]
    assert st.settle_s == 0.1  # (restored)
    st.moves.clear()
    back = head.move(PlannedPoint(3, "backlash", 60.0, 50.0, 0.0, None, "reverse_xy"))
    assert back.approach == {"x": -1, "y": -1, "theta": 1}
    assert st.moves == [(60.0, 50.0, 0.0, None, False, 0.1)]  # (- by more than 0.2 already)
    st.moves.clear()
    head.move(PlannedPoint(4, "backlash", 60.1, 50.1, 0.0, None, "reverse_xy"))
    assert [m[:2] for m in st.moves] == [(60.3, 50.3), (60.1, 50.1)]  # (from above)


def test_a_bottom_camera_point_and_its_pre_move_stay_low_inside_the_zone():
    cfg = _cfg()
    head, st = _head(cfg)
    z = cfg.heights.bottom_focus_z
    head.move(PlannedPoint(0, "up", 118.0, 45.0, 0.0, z))  # from the travel height
    assert [m[4] for m in st.moves] == [False, True] and {m[3] for m in st.moves} == {z}
    st.moves.clear()
    head.move(PlannedPoint(1, "theta", 118.0, 45.0, -30.0, z))  # θ back: turned from before
    assert st.moves == [(118.0, 45.0, -30.5, z, True, 0.0), (118.0, 45.0, -30.0, z, True, 0.1)]
    st.moves.clear()
    head.move(PlannedPoint(2, "up", 110.1, 45.0, 0.0, z))  # its pre-move would leave the zone
    assert st.moves[0][4] is False and st.moves[1][4] is False  # (up, over and down again)


def test_the_plan_measures_the_backlash_with_points_approached_the_other_way():
    from calib.pnp.plan import plan_cell

    plan = plan_cell(_cfg())
    kinds = [p.kind for p in plan]
    back = [p for p in plan if p.kind == "backlash"]
    pairs = [p for p in plan if p.kind == "backlash_theta"]
    assert len(back) == 3 and {p.approach for p in back} == {"reverse_xy"}
    assert [p.approach for p in pairs] == [None, "reverse_theta"] * 3
    assert kinds.index("backlash") > max(i for i, k in enumerate(kinds) if k == "down")
    assert kinds.index("backlash") < kinds.index("pick") < kinds.index("backlash_theta")
    assert kinds.index("backlash_theta") > kinds.index("theta")
    assert "backlash" not in kinds[kinds.index("pick"):]
    none = plan_cell(_cfg(TEXT.replace("backlash_points = 3", "backlash_points = 0")))
    assert not any(p.kind.startswith("backlash") for p in none)
    # an angle at the θ limit (OpenPnP's ±180°) is measured the overshoot inside it
    tight = plan_cell(_cfg(TEXT.replace("theta = [-370.0, 370.0]", "theta = [-150.0, 315.0]")))
    assert [p.theta for p in tight if p.kind == "theta"][0] == -149.5
    assert [p.theta for p in tight if p.kind == "tip"][-1] == 315.0  # (approached from below)


@pytest.mark.parametrize("edit, key, words", [
    ("overshoot_mm = 0.2 ", "motion.overshoot_mm", "outside bottom_camera.low_zone"),
    ("x = [110.0, 126.0]", "motion.overshoot_mm", "widen the low zone"),
    ("x = [0.0, 250.0]", "motion.overshoot_mm", "of the stage limit x [26.9, 250]"),
])
def test_pre_moves_outside_the_low_zone_or_the_limits_are_refused_naming_the_key(
        edit, key, words, tmp_path):
    new = {"overshoot_mm = 0.2 ": "overshoot_mm = 5.0 ",
           "x = [110.0, 126.0]": "x = [114.4, 126.0]",
           "x = [0.0, 250.0]": "x = [26.9, 250.0]"}[edit]  # (the pick at x = 27)
    text = TEXT.replace(edit, new, 1)
    assert text != TEXT
    with pytest.raises(ConfigError) as e:
        _cfg(text, tmp_path)
    assert f"`{key}`" in str(e.value) and words in str(e.value), str(e.value)


def test_a_mirrored_camera_settles_by_sight_on_its_flipped_image():
    from calib.pnp.motion import flipped

    seen = []

    def locate(img, near):  # (a locator finding the bright pixel of the flipped image)
        seen.append(near)
        v, u = np.unravel_index(np.argmax(img), img.shape)
        return np.array([u, v], float), np.array([[u, v]] * 4, float)

    img = np.zeros((4, 10))
    img[1, 2] = 1.0
    c, k = flipped(locate)(img, np.array([2.0, 1.0]))
    assert c.tolist() == [2.0, 1.0] and k[:, 0].tolist() == [2.0] * 4
    assert seen[0].tolist() == [7.0, 1.0]  # (asked near the flipped place)
    cfg = _cfg(TEXT.replace('settle = "fixed"', 'settle = "sight"'))
    from calib.pnp.motion import sight_settle

    assert sight_settle(cfg, "bottom") is not None and sight_settle(_cfg(), "head") is None


# ------------------------------------------------------------------ rendered runs
@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    from calib.pnp.procedure import run_cell

    tmp = tmp_path_factory.mktemp("motion")
    # settled by sight (the other cells' tests settle fixed): the bottom camera's frames
    # flipped as its detection's
    cfg = _cfg(TEXT.replace("time_scale = 0.02", "time_scale = 0.005").replace(
        'settle = "fixed"', 'settle = "sight"'), tmp)
    res = run_cell(cfg, out=tmp / "run", quiet=True)
    return cfg, res


@pytest.mark.slow
def test_the_one_sided_cell_recovers_its_links_and_measures_its_backlash(default_run):
    from calib.pnp.ops import CellCalibration
    from calib.transform import Points

    cfg, res = default_run
    d = res.data
    assert d["accepted"], d["failed_checks"]
    z = np.array([d["truth"]["error_sigma"][n] for n in LINK_NAMES])
    assert np.all(np.abs(z) < 3.5), dict(zip(LINK_NAMES, z.round(2), strict=True))
    assert float(np.sqrt(np.mean(z**2))) < 2.0
    b = d["motion"]["backlash"]
    for axis, true in (("x", 0.03), ("y", 0.05), ("theta", 0.02)):
        assert abs(b[axis]["value"] - true) < 3.5 * b[axis]["sigma"], (axis, b[axis])
        assert b[axis]["n"] == 3
    assert b["x"]["sigma"] < 0.002
    # the links hold for moves made the same way, and say so
    assert d["motion"]["approach"]["mode"] == "one_sided"
    cal = CellCalibration.load(res.calibration_path)
    assert cal.backlash == b and cal.approach == d["motion"]["approach"]
    move = cal.nozzle_over(Points((320.0, 240.0), "downpixel"), head_xy=(60.0, 50.0))
    assert move.approach["direction"] == {"x": "+", "y": "+", "theta": "+"}
    # every record keeps its approach and its settle
    recs = [json.loads(p.read_text()) for p in (res.folder / "points").glob("p*.json")]
    cams = [r for r in recs if r["frames"]]
    assert all(r["approach"] for r in recs)
    assert {r["settle"]["how"] for r in cams} == {"sight", "fixed"}  # (the tip's: fixed)
    assert {r["settle"]["how"] for r in cams if r["kind"] != "tip"} == {"sight"}
    assert {tuple(r["approach"].values()) for r in recs if r["kind"] in ("down", "up", "pick")
            } == {(1, 1, 1)}
    assert d["motion"]["settle"]["points"] == len(cams)


@pytest.mark.slow
def test_the_summary_shows_the_moves_the_backlash_and_the_settle(default_run):
    from rich.console import Console

    from calib.pnp.result import print_summary

    cfg, res = default_run
    con = Console(record=True, width=200)
    print_summary(con, res.data, res.calibration_path)
    out = con.export_text()
    assert "moves: valid for moves that end in the +x +y +θ direction" in out
    assert "backlash (1σ): x 3" in out and "settle (by sight): " in out


@pytest.mark.slow
def test_a_backlash_larger_than_the_overshoot_is_refused_naming_the_key(default_run,
                                                                         tmp_path):
    from calib.pnp.result import solve_recording
    from calib.recording import Recording

    cfg, res = default_run
    small = _cfg(cfg.text.replace("overshoot_mm = 0.2 ", "overshoot_mm = 0.04 "), tmp_path)
    _, data = solve_recording(small, Recording.open(res.folder))
    assert not data["accepted"]
    msg = "; ".join(data["failed_checks"])
    assert "backlash in y" in msg and "motion.overshoot_mm = 0.04" in msg, msg


@pytest.mark.slow
def test_a_direct_cell_is_refused_and_the_checks_name_backlash(tmp_path):
    """Straight moves: the camera steps' residuals split by the approach direction and the
    checks name backlash; the slip point (the first ``up`` point again, reached from
    another side) stops such a run, naming backlash too."""
    from calib.pnp.procedure import _check_point, run_cell
    from calib.pnp.records import CellStepError

    text = TEXT.replace('approach = "one_sided"', 'approach = "direct"').replace(
        "time_scale = 0.02", "time_scale = 0.005").replace("down_n = 4", "down_n = 3").replace(
        "up_n = 4", "up_n = 3")
    loose = text.replace("slip_mm = 0.005", "slip_mm = 0.5")  # (to see the whole run)
    res = run_cell(_cfg(loose, tmp_path), out=tmp_path / "run", quiet=True)
    d = res.data
    assert not d["accepted"] and d["motion"]["approach"]["mode"] == "direct"
    msg = "; ".join(d["failed_checks"])
    assert "residuals split by the direction each point was approached from" in msg
    assert d["motion"]["backlash"] is None  # (no reference: every point carries ±b/2)
    assert '): backlash (' in msg and 'motion.approach = "one_sided"' in msg, msg
    from calib.recording import Recording

    rec = Recording.open(res.folder)
    r = next(r for r in rec.records.values() if r.kind == "slip")
    with pytest.raises(CellStepError) as e:
        _check_point(_cfg(text), rec, r)
    assert "backlash" in str(e.value) and 'motion.approach = "one_sided"' in str(e.value)
