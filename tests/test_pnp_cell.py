"""`calib cell` on the simulated pick-and-place cell: every link against the truth, bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from calib.cli import main
from calib.errors import ConfigError
from calib.pnp.config import default_pnp_config_path, parse_pnp_config
from calib.pnp.ops import CellCalibration
from calib.pnp.plan import plan_cell
from calib.pnp.procedure import CellStepError, run_cell

BASE = default_pnp_config_path().read_text(encoding="utf-8")


def _cfg(tmp_path: Path, **replace: str):
    text = BASE.replace("time_scale = 0.02", "time_scale = 0.002")
    text = text.replace("down_n = 4", "down_n = 3").replace("up_n = 4", "up_n = 3")
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    p = tmp_path / "pnp.toml"
    p.write_text(text, encoding="utf-8")
    return parse_pnp_config(text, path=p)


def test_cell_calibration_recovers_every_link_and_closes_its_loops(tmp_path):
    res_cfg = _cfg(tmp_path)
    res = run_cell(res_cfg, out=tmp_path / "run", quiet=True)
    d = res.data
    assert d["accepted"], d["failed_checks"]
    z = {k: v for k, v in d["truth"]["error_sigma"].items() if v is not None}
    assert len(z) == 12 and max(abs(v) for v in z.values()) < 5, z
    err = d["truth"]["error"]
    assert abs(err["nozzle.x"]) < 0.005 and abs(err["nozzle.y"]) < 0.005
    assert abs(err["runout.x"]) < 0.003 and abs(err["runout.y"]) < 0.003
    assert [lp["name"] for lp in d["loop_closures"]] == ["nozzle_offset", "theta_axis"]
    assert all(lp["ok"] for lp in d["loop_closures"])
    assert d["theta_gain"] == pytest.approx(1.0, abs=1e-3)
    cal = CellCalibration.load(res.calibration_path)
    # both simulated cameras have a lens and are tilted (head 0.7°, bottom 0.5°): a lens
    # fitted per camera, and the bottom camera's keystone (the head camera's, 0.4 px at the
    # corners, is fitted when its data tell it from the lens's decentring: not always),
    # their coefficients in the links
    assert [ln.camera for ln in cal.links.lenses] == ["down", "up"]
    assert "up" in [k.camera for k in cal.links.keystones]
    n = 12 + sum(len(ln.coeffs) for ln in cal.links.lenses) + 2 * len(cal.links.keystones)
    assert cal.links.cov.shape == (n, n) and len(cal.links.names) == n
    assert d["steps"]["down"]["model"].startswith("lens_"), d["steps"]["down"]
    assert d["steps"]["up"]["model"].startswith("lens_keystone"), d["steps"]["up"]
    for cam in ("down", "up"):  # (a keystone not fitted goes partly into the lens: 0.4 px)
        assert d["truth"]["lenses"][cam]["max_px"] < 0.6, d["truth"]["lenses"][cam]
    assert d["lens_remeasure"]["converged"] and d["lens_remeasure"]["rounds"] >= 1
    assert {e["source"] for e in d["frame_graph"]["edges"]} >= {"downpixel", "uppixel",
                                                                 "nozzle", "tip"}
    assert len(list((tmp_path / "run" / "points").glob("p*.json"))) == len(plan_cell(res_cfg))
    meta = json.loads((tmp_path / "run" / "session.json").read_text())
    assert meta["procedure"] == "calib cell" and meta["status"] == "complete"
    # the report: a section per link and the loop closures, plots embedded
    html = (tmp_path / "run" / "cell_report.html").read_text()
    for ident in ("head_T_downpixel", "stage_T_uppixel", "head_T_nozzle", "nozzle_T_tip",
                  "loop-closures", "fig-down", "fig-up", "fig-tip"):
        assert f"id='{ident}'" in html or f'id="{ident}"' in html, ident
    assert "NOT ACCEPTED" not in html
    assert main(["report", str(tmp_path / "run"), "--out", str(tmp_path / "r.html")]) == 0
    assert "id='nozzle_T_tip'" in (tmp_path / "r.html").read_text()


def test_a_nozzle_offset_too_large_for_the_head_camera_is_an_error_naming_the_look_step(
        tmp_path):
    # 3.2 mm off in x: the nozzle grips the slide 3.2 mm off too, so the bottom camera sees
    # the mark where it expects it (on a shorter arm), but put down at 180° the slide lands
    # 6.4 mm from where the nominal offset puts it: out of the head camera's view
    cfg = _cfg(tmp_path, **{"offset_mm = [31.1, -4.6]": "offset_mm = [34.3, -4.6]",
                            "grip_radius_mm = 1.0": "grip_radius_mm = 5.0",
                            "place_theta_deg = 90.0": "place_theta_deg = 180.0"})
    with pytest.raises(CellStepError, match=r"step 'look'.*nozzle.nominal_offset_mm"):
        run_cell(cfg, out=tmp_path / "run", quiet=True)
    meta = json.loads((tmp_path / "run" / "session.json").read_text())
    assert meta["status"] == "interrupted"
    first_look = next(p.index for p in plan_cell(cfg) if p.kind == "look")
    assert (tmp_path / "run" / "points" / f"p{first_look:04d}.json").exists()  # recorded


def test_a_slide_that_slips_on_the_nozzle_stops_the_run_at_the_slip_step(tmp_path):
    cfg = _cfg(tmp_path)
    third_up = [p.index for p in plan_cell(cfg) if p.kind == "up"][2]

    def slip(ev):
        if ev.record.kind == "up" and ev.record.index == third_up:
            ev.cell.world.slip("slide", 0.03, 0.0)

    with pytest.raises(CellStepError, match=r"step 'slip'.*moved (29|3\d)\.\d µm"):
        run_cell(cfg, out=tmp_path / "run", quiet=True, on_point=slip)


def test_a_lost_slide_fails_the_theta_step_and_resume_retakes_the_failed_point(tmp_path):
    cfg = _cfg(tmp_path)
    saved = {}

    def drop(ev):
        if ev.record.kind == "theta" and "rel" not in saved:
            o = ev.cell.world.objects["slide"]
            saved["rel"] = o.rel
            ev.cell.world.slip("slide", 20.0, 0.0)  # the slide hangs off the view

    folder = tmp_path / "run"
    with pytest.raises(CellStepError, match=r"step 'theta'.*mark not found.*--resume") as err:
        run_cell(cfg, out=folder, quiet=True, on_point=drop)
    # the frames' reasons in words, each once (not 'NoMarkError: ...; NoMarkError: ...')
    reasons = str(err.value).split("mark not found (", 1)[1].split("); check", 1)[0]
    assert not re.search(r"\b[A-Z]\w*Error: ", reasons), reasons
    assert len(reasons.split("; ")) == len(set(reasons.split("; ")))
    failed = json.loads((folder / "failed_points.json").read_text())
    assert len(failed) == 1
    # the operator puts the slide back as it was (here: the simulator's world state)
    state = json.loads((folder / "sim_world.json").read_text())
    for o in state["objects"]:
        if o["name"] == "slide":
            o["rel"] = list(saved["rel"])
    (folder / "sim_world.json").write_text(json.dumps(state))
    res = run_cell(resume=folder, quiet=True)
    assert res.data["accepted"], res.data["failed_checks"]
    assert list((folder / "points" / "failed").glob(f"p{failed[0]:04d}-*.json"))
    assert list((folder / "images" / "failed").glob("*.png"))


def test_a_run_killed_mid_way_resumes_at_the_next_point_with_the_same_result(tmp_path):
    cfg = _cfg(tmp_path)
    folder = tmp_path / "run"
    second_up = [p.index for p in plan_cell(cfg) if p.kind == "up"][1]

    def crash(ev):
        if ev.record.kind == "up" and ev.record.index == second_up:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_cell(cfg, out=folder, quiet=True, on_point=crash)
    assert json.loads((folder / "session.json").read_text())["status"] == "interrupted"
    assert json.loads((folder / "sim_world.json").read_text())["vacuum"]  # slide on the nozzle
    done = sorted(p.name for p in (folder / "points").glob("p*.json"))
    res = run_cell(resume=folder, quiet=True)
    assert res.data["accepted"], res.data["failed_checks"]
    assert done == sorted(p.name for p in (folder / "points").glob("p*.json"))[: len(done)]
    with pytest.raises(ConfigError, match="another configuration"):
        other = _cfg(tmp_path, **{"look_n = 5": "look_n = 4"})
        run_cell(other, resume=folder, quiet=True)


def test_cli_cell_quiet_prints_the_calibration_path(tmp_path, capsys):
    cfg = _cfg(tmp_path, **{"tip_theta_deg = [0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, "
                            "315.0]": "tip_theta_deg = []"})
    rc = main(["cell", "--config", str(cfg.path), "--out", str(tmp_path / "run"), "-q"])
    out = capsys.readouterr().out.strip()
    assert rc == 0 and out.endswith("cell_calibration.json")
    d = json.loads(Path(out).read_text())
    assert any("runout not measured" in w for w in d["warnings"])
    assert np.allclose(d["links"]["values"][10:12], 0.0)


def test_config_errors_name_the_file_and_key(tmp_path):
    with pytest.raises(ConfigError, match=r"pnp.toml: `slide.colour`: unknown key"):
        _cfg(tmp_path, **{"size_mm = 2.0": "size_mm = 2.0\ncolour = 'red'"})
    with pytest.raises(ConfigError, match=r"`stage.limits.x`: step 'pick'.*slide.park_xy"):
        _cfg(tmp_path, **{"park_xy = [60.0, 50.0]": "park_xy = [10.0, 50.0]"})
    with pytest.raises(ConfigError, match=r"`bottom_camera.head_xy`: missing"):
        _cfg(tmp_path, **{"head_xy = [120.0, 45.0]": ""})


def test_with_lens_distortion_known_the_links_are_recovered_in_ideal_pixels(tmp_path):
    head, bottom = "lens = { k1 = 0.03, p2 = 0.0003 }", "lens = { k1 = -0.05, k2 = 0.01 }"
    cfg = _cfg(tmp_path, **{
        "[head_camera]\n": f"[head_camera]\n{head}\n",
        "[bottom_camera]\n": f"[bottom_camera]\n{bottom}\n",
        "lens = { k1 = -0.05 } ": f"{head} #",
        "lens = { k1 = 0.03 } ": f"{bottom} #",
        "tip_theta_deg = [0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0]":
            "tip_theta_deg = [0.0, 90.0, 180.0, 270.0]"})
    assert cfg.sim.bottom_camera.lens.k1 == -0.05 and cfg.bottom_camera.lens.k1 == -0.05
    d = run_cell(cfg, out=tmp_path / "run", quiet=True).data
    assert d["accepted"], d["failed_checks"]
    # measured through the known lens, the bottom camera's pixels are ideal: no lens fitted,
    # only the keystone of its 0.5° tilt
    assert d["steps"]["up"]["model"] == "keystone"
    z = {k: v for k, v in d["truth"]["error_sigma"].items() if v is not None}
    assert max(abs(v) for v in z.values()) < 5, z


def test_the_packaged_config_is_the_repository_copy():
    repo = Path(__file__).resolve().parent.parent / "configs" / "pnp_sim.toml"
    assert repo.read_text(encoding="utf-8") == BASE


@pytest.mark.parametrize("content,message", [
    (None, r"no cell calibration here \(run `calib cell`\)"),
    ("{not json", "not a readable JSON file"),
    ('{"schema": "calib.calibration", "schema_version": 2}', "not a cell calibration"),
    ('{"schema": "calib.cell_calibration", "schema_version": 1}', "links"),
])
def test_the_cell_report_of_a_bad_calibration_file_names_it(tmp_path, content, message):
    """The report reads the file as CellCalibration.load does: a missing, unreadable,
    foreign or link-less file is a CalibrationFileError naming it, and no report is written."""
    from calib.errors import CalibrationFileError
    from calib.report.cell import write_cell_report

    f = tmp_path / "cell_calibration.json"
    if content is not None:
        f.write_text(content, encoding="utf-8")
    with pytest.raises(CalibrationFileError, match=message) as info:
        write_cell_report(tmp_path)
    assert str(f) in str(info.value)
    assert not (tmp_path / "cell_report.html").exists()
    if content is not None:
        assert f.read_text(encoding="utf-8") == content
