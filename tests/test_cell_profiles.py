"""The controller profiles under configs/ (grblHAL XYZA, Marlin 2 LumenPnP-style,
Smoothieware): each loads, and its dry run sends its own dialect's commands, every one
inside the limits and the Safe Z rule."""

from __future__ import annotations

from pathlib import Path

import pytest

from calib.pnp.config import load_pnp_config
from calib.pnp.dryrun import dry_run
from tests.cellkit import moves

ROOT = Path(__file__).resolve().parent.parent

PROFILES = {
    "pnp_grblhal_xyza.toml": {"driver": "grbl", "vacuum": ["M64 P0", "M65 P0"],
                               "blow_off": ["M64 P1", "M65 P1"]},
    "pnp_marlin_lumenpnp.toml": {"driver": "gcode", "vacuum": ["M106", "M106 P1 S255",
                                                               "M107 P1", "M107"],
                                  "sense": "M3426 G4 C1 I1 A110"},
    "pnp_smoothieware.toml": {"driver": "gcode", "vacuum": ["M800", "M801"],
                               "blow_off": ["M802", "M803"]},
}


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_each_profile_loads_and_dry_runs_in_its_own_dialect(name):
    want = PROFILES[name]
    cfg = load_pnp_config(ROOT / "configs" / name)
    assert cfg.stage.driver == want["driver"] and not cfg.is_simulated
    dry = dry_run(cfg)
    cmds = dry.commands
    for line in want["vacuum"] + want.get("blow_off", []):
        assert line in cmds, line
    if "sense" in want:
        assert want["sense"] in cmds  # the pick's proof: the vacuum sensor read
    # every sideways move with both nozzles at or above Safe Z, or inside the low zone
    head = cfg.driver_options()["head"]
    zone, safe = cfg.bottom_camera.low_zone, cfg.heights.safe_z
    nozzles = head["nozzles"]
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
    assert cmds[-1] in want["vacuum"]  # the normal end: the vacuum off last
