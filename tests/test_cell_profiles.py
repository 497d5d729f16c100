"""The controller profiles under configs/ (grblHAL XYZA, LumenPnP-style Marlin 2,
Smoothieware): each loads, its dry run sends its own dialect's commands, every one inside
the limits and the Safe Z rule for every nozzle, and a whole calibration runs against the
simulated controller in its dialect (picks limited by Z, proved by its vacuum sensor)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from calib.pnp.config import load_pnp_config, parse_pnp_config
from calib.pnp.dryrun import dry_run
from calib.pnp.procedure import run_cell
from tests.cellkit import moves

ROOT = Path(__file__).resolve().parent.parent

PROFILES = {
    "pnp_grblhal_xyza.toml": {
        "driver": "grbl", "on": ["M8", "M64 P0"], "off": ["M65 P0", "M9"],
        "blow_off": ["M64 P1", "M65 P1"], "sense": ["M66 P0 L0", "$#=5399"]},
    "pnp_marlin_lumenpnp.toml": {
        "driver": "gcode", "on": ["M106 P0 S255"], "off": ["M107 P0"],
        "blow_off": ["M106 P1 S255", "M107 P1"], "sense": ["M3426 G4 C1 I1 A110"]},
    "pnp_smoothieware.toml": {
        "driver": "gcode", "on": ["M802", "M800"], "off": ["M801", "M803"],
        "blow_off": ["M804", "M805"], "sense": ["$S vacsense"]},
}


def _in_order(lines: list[str], want: list[str]) -> bool:
    """``want`` appears in ``lines`` as consecutive lines."""
    return any(lines[i:i + len(want)] == want for i in range(len(lines)))


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_each_profile_loads_and_dry_runs_in_its_own_dialect(name):
    want = PROFILES[name]
    cfg = load_pnp_config(ROOT / "configs" / name)
    assert cfg.stage.profile and cfg.stage.driver == want["driver"] and not cfg.is_simulated
    cmds = dry_run(cfg).commands
    for seq in ("on", "off", "blow_off", "sense"):
        assert _in_order(cmds, want[seq]), (seq, want[seq])
    assert cmds[-len(want["off"]):] == want["off"]  # the normal end: the vacuum off last
    # every sideways move with every nozzle at or above Safe Z, or inside the low zone
    nozzles = cfg.driver_options()["head"]["nozzles"]
    zone, safe = cfg.bottom_camera.low_zone, cfg.heights.safe_z
    here: dict[str, float] = {}
    for m in moves(cmds):
        nxt = {**here, **m}
        if "X" in here and any(a in m and abs(m[a] - here[a]) > 5e-5 for a in "XY"):
            for at in (here, nxt):
                heights = [n.get("z_sign", 1) * at[n["z_axis"]] + n.get("z_offset", 0.0)
                           for n in nozzles]
                inside = zone.x[0] <= at["X"] <= zone.x[1] and zone.y[0] <= at["Y"] <= zone.y[1]
                assert min(heights) >= safe - 1e-3 or inside, (name, m, heights)
        here = nxt


def _simulated(name: str, tmp_path: Path):
    """The profile's file with its port on the simulated controller of its dialect (the
    [sim] table it ships for the rehearsal), faster and with smaller steps."""
    text = (ROOT / "configs" / name).read_text()
    text = re.sub(r'(?m)^port = .*$', 'port = "sim://profile"', text, count=1)
    text = text.replace("[sim]\nseed = 0\n", "[sim]\nseed = 0\ntime_scale = 0.002\n")
    text += ("\n[steps]\ndown_n = 3\nup_n = 3\ntheta_deg = [-120.0, 0.0, 120.0]\nlook_n = 3\n"
             "tip_theta_deg = [0.0, 90.0, 180.0, 270.0]\n")
    p = tmp_path / name
    p.write_text(text)
    return parse_pnp_config(text, path=p)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(PROFILES))
def test_each_profile_calibrates_the_cell_on_the_simulator_of_its_dialect(tmp_path, name):
    want = PROFILES[name]
    cfg = _simulated(name, tmp_path)
    assert cfg.is_simulated
    seen = {}
    res = run_cell(cfg, out=tmp_path / "run", quiet=True,
                   on_point=lambda ev: seen.setdefault("c", ev.rig.controller))
    assert res.data["accepted"], res.data["failed_checks"]
    # the actuator lines in order; the driver's position queries and motion waits between
    # them (wait_until_complete before each actuator line) are not part of the sequence
    lines = [ln for ln in seen["c"].received_lines if not re.match(r"M(114|400)\b", ln)]
    for seq in ("on", "off", "sense"):
        assert _in_order(lines, want[seq]), (seq, want[seq])
    pick = next(json.loads(p.read_text()) for p in (tmp_path / "run" / "points").glob("p*.json")
                if json.loads(p.read_text())["kind"] == "pick")
    assert pick["extra"]["proof"] == "vacuum sense"
    assert pick["extra"]["attempts"][0]["reading"]["holding"] is True


def test_a_pick_height_above_the_slide_is_not_held_and_stops_before_the_carry(tmp_path):
    # the simulated slide's top is at pick_z; 2 mm higher the tip sucks air: the sensor
    # says so at every offset tried
    cfg = _simulated("pnp_smoothieware.toml", tmp_path)
    text = cfg.text.replace("pick_z = 8.0 ", "pick_z = 10.0").replace(
        "offset_search_mm = 3.0", "offset_search_mm = 0.0")
    cfg = parse_pnp_config(text, path=cfg.path)
    from calib.pnp.head import PickError

    with pytest.raises(PickError, match=r"not held after 1 pick .*\(vacuum sense\).*check "
                                        r"heights.pick_z"):
        run_cell(cfg, out=tmp_path / "run", quiet=True)
