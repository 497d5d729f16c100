"""`calib cell` with a Z axis: heights from the configuration, the Safe Z rule over a whole
run, Z recorded, the vacuum off at the end, the dry run, the rehearsal on a real controller."""

from __future__ import annotations

import json
import re

import pytest

import drivers.sim as dsim
from calib.cli import main
from calib.errors import ConfigError
from calib.pnp.dryrun import DryRunViolation, dry_run
from calib.pnp.plan import plan_cell
from calib.pnp.procedure import run_cell
from tests.cellkit import (
    REAL_TIME_EDITS,
    audit_safe_z,
    cell_config,
    cell_text,
    moves,
    real_controller,
)


@pytest.mark.slow
def test_a_whole_run_keeps_the_safe_z_rule_records_z_and_ends_up_with_the_vacuum_off(
        tmp_path):
    cfg = cell_config(tmp_path)
    seen = {}

    def keep(ev):
        seen["controller"] = ev.rig.controller

    res = run_cell(cfg, out=tmp_path / "run", quiet=True, on_point=keep)
    assert res.data["accepted"], res.data["failed_checks"]
    lines = list(seen["controller"].received_lines)
    h = cfg.heights
    assert audit_safe_z(lines, h.safe_z, cfg.bottom_camera.low_zone) == []
    zs = [m["Z"] for m in moves(lines) if "Z" in m]
    assert min(zs) == pytest.approx(h.pick_z) and zs[-1] == pytest.approx(h.safe_z)
    assert lines[-1] == "M9"  # the normal end: the nozzle up, then the vacuum off
    recs = {int(p.stem[1:]): json.loads(p.read_text())
            for p in (tmp_path / "run" / "points").glob("p*.json")}
    kinds = {r["kind"]: r for r in recs.values()}
    assert kinds["pick"]["commanded"]["z"] == h.pick_z
    assert kinds["pick"]["readback"]["z"] == pytest.approx(h.pick_z, abs=1e-3)
    assert kinds["up"]["commanded"]["z"] == h.bottom_focus_z
    assert kinds["up"]["readback"]["z"] == pytest.approx(h.bottom_focus_z, abs=1e-3)
    assert kinds["down"]["readback"]["z"] == pytest.approx(h.safe_z, abs=1e-3)
    assert kinds["pick"]["extra"]["proof"] == "head camera"
    state = json.loads((tmp_path / "run" / "cell_state.json").read_text())
    assert state["where"] == "bed" and not state["vacuum"]
    # the nozzle went down only in the steps that need it
    down_lines = [ln for ln in lines if ln.startswith("G1 Z") and f"Z{h.safe_z:.4f}" not in ln]
    assert len(down_lines) == 4  # pick, up (bottom focus), place, tip


@pytest.mark.parametrize("edit,message", [
    ({"pick_z = 10.0": "pick_z = -2.0"}, r"`heights.pick_z`: -2 mm is below the Z limit"),
    ({"safe_z = 40.0": "safe_z = 8.0"}, r"`heights.safe_z`: 8 mm is below heights.pick_z"),
    ({"bottom_focus_z = 25.0": "bottom_focus_z = 55.0"},
     r"`heights.bottom_focus_z`: 55 mm is above the Z limit"),
    ({"z = [0.0, 50.0]              # nozzle height, mm: larger is higher\n": ""},
     r"`stage.limits.z`: missing: \[heights\] needs"),
    ({"x = [110.0, 126.0]": "x = [116.0, 126.0]"},
     r"`bottom_camera.low_zone`: step 'up' \(point \d+\) measures at head \(114\.500"),
    ({"[nozzle]\n": "[nozzle]\nname = 'N2'\n"},
     r"`nozzle.name`: 'N2' is not a nozzle of the head \(stage.nozzles: N1\)"),
    ({"[bottom_camera]\n": "[actuators.vacuum]\non = 'M42 P{pin} S255'\noff = 'M42 P{pin} S0'"
                          "\n\n[bottom_camera]\n"},
     r"`actuators.vacuum.on`: the template 'M42 P\{pin\} S255' needs the value 'pin'"),
])
def test_bad_heights_zones_and_actuators_are_errors_naming_the_key(tmp_path, edit, message):
    with pytest.raises(ConfigError, match=message):
        cell_config(tmp_path, **edit)


@pytest.mark.slow
def test_the_dry_run_sends_the_run_s_commands_in_order_without_a_port(tmp_path, capsys):
    cfg = cell_config(tmp_path)
    dry = dry_run(cfg)
    seen = {}
    run_cell(cfg, out=tmp_path / "run", quiet=True,
             on_point=lambda ev: seen.setdefault("c", ev.rig.controller))
    sent = [ln for ln in seen["c"].received_lines if ln.startswith(("G1", "M"))]
    # the same commands (the run moves pick, place and look to the slide it measured:
    # the same axes, other coordinates; so the one-sided approach's pre-moves, sideways
    # moves like the point's own, are where the run's points need them: a run of
    # sideways moves is one)
    def shape(lines):
        out = [re.sub(r"-?\d+\.\d+", "#", ln) for ln in lines]
        return [s for k, s in enumerate(out) if k == 0 or s != out[k - 1]]

    assert shape(dry.commands) == shape(sent)
    # the first rise and move: the plan's own (the next points of the whole-field step go
    # where its first points put them: the same axes, other coordinates)
    assert dry.commands[:2] == sent[:2]
    assert main(["cell", "--config", str(cfg.path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "G1 Z10.0000 F3000.000" in out and "capture bottom ×2" in out
    assert re.search(r"\n\d+ commands, every one inside the limits and the Safe Z rule\n", out)


def test_the_dry_run_exits_2_naming_the_first_command_that_breaks_a_limit(tmp_path, capsys):
    # the slide near the x limit: the nominal pick is inside, an offset search's is not
    cfg = cell_config(tmp_path, **{"park_xy = [60.0, 50.0]": "park_xy = [35.5, 50.0]",
                                   "x = [0.0, 250.0]": "x = [2.0, 250.0]"})
    with pytest.raises(DryRunViolation, match=r"p\d+ pick: the offset search's pick at nozzle "
                                              r"offset \[\d.*x=-?[\d.]+ mm is outside the limit"):
        dry_run(cfg)
    assert main(["cell", "--config", str(cfg.path), "--dry-run"]) == 2
    assert "error: dry run: p" in capsys.readouterr().err


@pytest.mark.slow
def test_a_cell_rehearses_on_a_real_controller_with_simulated_cameras(tmp_path):
    # (a real controller to calib: no simulator object, real time; it moves 20x faster
    # than its wall clock so that the test is short)
    sim = real_controller()
    with dsim.PtyServer(sim) as server:
        text = cell_text(**{'port = "sim://pnp"': f'port = "{server.path}"', **REAL_TIME_EDITS})
        p = tmp_path / "rehearsal.toml"
        p.write_text(text)
        from calib.pnp.config import load_pnp_config

        cfg = load_pnp_config(p)
        assert not cfg.is_simulated
        res = run_cell(cfg, out=tmp_path / "run", quiet=True)
        lines = list(sim.received_lines)
    assert res.data["accepted"], res.data["failed_checks"]
    assert audit_safe_z(lines, 40.0, cfg.bottom_camera.low_zone) == []
    assert "M8" in lines and lines[-1] == "M9"
    # marked: its links come from rendered images; refused for use unless asked
    from calib.errors import CalibrationFileError
    from calib.pnp.ops import CellCalibration

    assert res.data["rehearsal"] is True
    with pytest.raises(CalibrationFileError, match="REHEARSAL cell calibration"):
        CellCalibration.load(res.calibration_path)
    assert CellCalibration.load(res.calibration_path, allow_rehearsal=True).links
    n = len(plan_cell(cfg))
    assert len(list((tmp_path / "run" / "points").glob("p*.json"))) == n
