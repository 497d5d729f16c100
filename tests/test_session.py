"""End-to-end sessions on the simulated cell: truth recovered, crash-safe, resumable, faults.

Tolerance: a fit is accepted when every parameter error against the configured
ground truth is below 4 of the estimator's own 1σ (a false alarm has a chance of
about 6e-5 per parameter for a well-calibrated σ), and the error at each field
corner is below 4 times the predicted 1σ there.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from calib.calibration import load, schema_path
from calib.cli import main
from calib.config import load_config
from calib.recording import Recording, read_poses
from calib.rig import truth_transform
from calib.session import PointEvent, run_session
from tests.simcfg import ideal_sim_text

ROOT = Path(__file__).resolve().parent.parent
# configs/sim.toml's cell through an ideal lens on the explicit 5×5 area: the session's
# machinery; the default (lens, whole field) is tested in test_whole_field, test_sim_lens
SIM = ideal_sim_text()
# Fast, and deterministic: with the stage's repeatability off, the only noise is the
# camera's (seeded per frame), so a resumed session must give the very same numbers.
# The truth-recovery test below turns the default 1 µm repeatability back on.
FAST = {
    "sim.time_scale": "0.01", "pattern.nx": "4", "pattern.ny": "4",
    "pattern.frames_per_point": "2", "sim.faults.repeatability_mm": "0.0",
    "motion.backlash_points": "0",  # (the machinery's tests: no backlash points in the plan)
}
REALISTIC_STAGE = {"sim.faults.repeatability_mm": "0.001"}


def config_text(base: str = SIM, **edits: str) -> str:
    """``base`` with ``section.key = value`` lines replaced (or added to their section)."""
    lines = base.splitlines()
    for dotted, value in edits.items():
        section, key = dotted.rsplit(".", 1)
        current, done, insert_at = "", False, None
        for i, line in enumerate(lines):
            m = re.match(r"^\[([^\]]+)\]", line)
            if m:
                if current == section and insert_at is None:
                    insert_at = i
                current = m.group(1)
                continue
            if current == section and re.match(rf"^{re.escape(key)}\s*=", line):
                lines[i] = f"{key} = {value}"
                done = True
                break
        if not done:
            if current == section and insert_at is None:
                insert_at = len(lines)
            if insert_at is None:
                lines += [f"[{section}]", f"{key} = {value}"]
            else:
                lines.insert(insert_at, f"{key} = {value}")
    return "\n".join(lines) + "\n"


def write_config(tmp_path: Path, name: str = "cell.toml", base: str = SIM, **edits: str) -> Path:
    p = tmp_path / name
    p.write_text(config_text(base, **{**FAST, **edits}))
    return p


def assert_truth_recovered(data: dict) -> None:
    tr = data["truth"]
    z = tr["param_error_sigma"]
    assert all(abs(z[k]) < 4.0 for k in ("x", "y", "theta_deg", "scale")), z
    for e, s in zip(tr["corner_error_um"], tr["corner_sigma_um"], strict=True):
        assert e < 4.0 * s, (tr["corner_error_um"], tr["corner_sigma_um"])


def params(path: Path) -> np.ndarray:
    d = json.loads(path.read_text())
    return np.array([d["params"][k] for k in ("x", "y", "theta_deg", "scale")])


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory):
    """An uninterrupted in-process session on the fast configuration."""
    tmp = tmp_path_factory.mktemp("ref")
    return run_session(write_config(tmp), out=tmp / "session", quiet=True)


def test_full_session_over_a_pseudo_terminal_recovers_the_truth(tmp_path: Path) -> None:
    import jsonschema

    cfg = write_config(tmp_path, **{"sim.transport": '"pty"', **REALISTIC_STAGE})
    res = run_session(cfg, out=tmp_path / "s", quiet=True)
    data = json.loads(res.calibration_path.read_text())
    jsonschema.validate(data, json.loads(schema_path().read_text()))
    assert_truth_recovered(data)
    assert data["mirrored"] and data["residuals"]["n_rejected"] == 0
    assert data["cell"]["config_sha256"] == load_config(cfg).sha256
    assert data["scale_check"]["ok"]
    # θ points: the rotation centre is the θ position minus the mark's offset from the axis
    rc = data["rotation_centre"]
    expected = np.array([106.4, 104.9]) - np.array([0.8, 0.5])
    err = np.abs(np.array(rc["stage"]) - expected)
    assert np.all(err < 4 * np.array(rc["stage_sigma"]) + 1e-6), (rc, expected)
    cal = load(res.calibration_path)
    assert cal.rotation_centre is not None and cal.model == data["model"]


def test_session_folder_holds_every_point_for_a_report(reference) -> None:
    folder = reference.folder
    rec = Recording.open(folder)
    n = len(rec.plan)
    assert sorted(rec.records) == list(range(n)) and rec.meta["status"] == "complete"
    rows = read_poses(folder / "poses.csv")
    assert len(rows) == 2 * n and all((folder / r.image).is_file() for r in rows)
    r = rec.records[3]
    assert r.true is not None and r.readback["x"] == pytest.approx(r.commanded["x"], abs=1e-3)
    assert all(f.ok and len(f.corners) == 4 and f.side_px > 100 for f in r.frames)
    assert r.scatter_px is not None and r.time
    cal = json.loads(reference.calibration_path.read_text())
    pts = {p["index"]: p for p in cal["points"]}
    assert set(pts) == set(range(n))
    assert all(p["residual_mm"] is not None for p in pts.values() if p["used"])
    assert (folder / "config.toml").read_text() == config_text(SIM, **FAST)


def test_interrupted_session_resumes_from_the_next_point_with_the_same_result(
    tmp_path: Path, reference
) -> None:
    class Killed(Exception):
        pass

    def kill_after_5(ev: PointEvent) -> None:
        if ev.record.index == 5:
            raise Killed

    cfg = write_config(tmp_path)
    with pytest.raises(Killed):
        run_session(cfg, out=tmp_path / "s", quiet=True, on_point=kill_after_5)
    rec = Recording.open(tmp_path / "s")
    assert sorted(rec.records) == list(range(6)) and rec.meta["status"] == "interrupted"
    assert not (tmp_path / "s" / "calibration.json").exists()
    seen: list[int] = []
    res = run_session(resume=tmp_path / "s", quiet=True,
                      on_point=lambda ev: seen.append(ev.record.index))
    assert seen == list(range(6, len(rec.plan)))
    np.testing.assert_allclose(params(res.calibration_path), params(reference.calibration_path),
                               rtol=1e-12, atol=1e-12)
    assert len(read_poses(tmp_path / "s" / "poses.csv")) == 2 * len(rec.plan)


def test_sigkill_mid_session_loses_at_most_the_point_in_progress(
    tmp_path: Path, reference
) -> None:
    cfg = write_config(tmp_path, **{"sim.time_scale": "0.5"})
    out = tmp_path / "s"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "calib", "session", "--config", str(cfg),
                             "--out", str(out), "-q"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while len(list((out / "points").glob("p*.json"))) < 4:
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            assert time.monotonic() < deadline, "session did not record 4 points in 60 s"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    rec = Recording.open(out)  # every record left behind parses
    done = sorted(rec.records)
    assert done == list(range(len(done))) and 4 <= len(done) < len(rec.plan)
    images = sorted(p.name for p in (out / "images").glob("*.png"))
    recorded = {Path(f.image).name for r in rec.records.values() for f in r.frames}
    assert recorded <= set(images)
    assert len(set(images) - recorded) <= 2  # at most the frames of the point in progress
    res = run_session(resume=out, quiet=True)
    np.testing.assert_allclose(params(res.calibration_path), params(reference.calibration_path),
                               rtol=1e-12, atol=1e-12)


def test_lost_steps_become_rejected_outliers(tmp_path: Path) -> None:
    cfg = write_config(tmp_path, **{"pattern.theta_deg": "[]", "pattern.nx": "5",
                                    "pattern.ny": "4", "motion.approach": '"direct"',
                                    "sim.faults.backlash_x_mm": "0.0",
                                    "sim.faults.backlash_y_mm": "0.0"})
    events: list[PointEvent] = []

    def lose_steps_before_the_last_point(ev: PointEvent) -> None:
        # called once point i is committed, with the stage already at point i+1
        events.append(ev)
        if ev.done == ev.total - 2:
            ev.cell.controller.faults.set(lost_steps_mm=0.3)

    buf = io.StringIO()
    res = run_session(cfg, out=tmp_path / "s", console=Console(file=buf, width=200),
                      on_point=lose_steps_before_the_last_point)
    last = events[-1].record
    assert last.true is not None
    assert np.hypot(last.true["x"] - last.commanded["x"],
                    last.true["y"] - last.commanded["y"]) == pytest.approx(0.3, abs=1e-6)
    assert res.solution.result.rejected.tolist() == [last.index]
    assert events[-1].outlier_mm == pytest.approx(0.3, abs=0.01)
    warning = rf"point {last.index} .* is an outlier: (29\d|30\d)\.\d µm off"
    assert re.search(warning, buf.getvalue())
    assert_truth_recovered(res.solution.data)


def test_disconnect_stops_cleanly_and_the_recording_survives(tmp_path: Path) -> None:
    from drivers.errors import StageDisconnectedError

    cfg = write_config(tmp_path, **{"pattern.theta_deg": "[]"})

    def pull_the_cable_after_3(ev: PointEvent) -> None:
        # point 3 is committed, the stage is at point 4: the move to point 5 breaks
        if ev.record.index == 3:
            ev.cell.controller.faults.set(disconnect_mid_move=True)

    with pytest.raises(StageDisconnectedError, match=r"port 'sim://.*(read|write) failed"):
        run_session(cfg, out=tmp_path / "s", quiet=True, on_point=pull_the_cable_after_3)
    rec = Recording.open(tmp_path / "s")
    # point 4 was captured before the cable went: it is committed too
    assert sorted(rec.records) == [0, 1, 2, 3, 4] and rec.meta["status"] == "interrupted"
    assert len(read_poses(tmp_path / "s" / "poses.csv")) == 5 * 2
    res = run_session(resume=tmp_path / "s", quiet=True)  # a new controller: link is back
    assert len(Recording.open(tmp_path / "s").records) == len(rec.plan)
    assert_truth_recovered(res.solution.data)


def test_camera_on_stage_session_recovers_head_T_pixel(tmp_path: Path) -> None:
    base = (ROOT / "configs" / "camera_on_stage.toml").read_text()
    cfg = write_config(tmp_path, base=base)
    res = run_session(cfg, out=tmp_path / "s", quiet=True)
    data = res.solution.data
    assert data["mount"]["mode"] == "camera_on_stage" and "head_T_pixel" in data["transforms"]
    assert_truth_recovered(data)
    cal = load(res.calibration_path)
    p = data["points"][0]
    np.testing.assert_allclose(cal.pixel_to_stage(p["pixel"], stage_xy=p["stage"]),
                               [150.0, 100.0], atol=1e-3)


def test_resuming_a_finished_session_refits_without_the_cell_and_keeps_the_old_file(
    tmp_path: Path, reference, monkeypatch
) -> None:
    import shutil

    import calib.session

    def no_cell(cfg: object, *args: object, **kw: object) -> None:
        raise AssertionError("a finished session must not open the cell")

    monkeypatch.setattr(calib.session, "open_rig", no_cell)
    folder = tmp_path / "done"
    shutil.copytree(reference.folder, folder)
    res = run_session(resume=folder, quiet=True)
    assert res.backup is not None and res.backup.name.startswith("calibration.")
    assert res.backup.read_text() == reference.calibration_path.read_text()
    np.testing.assert_allclose(params(res.calibration_path), params(reference.calibration_path),
                               rtol=1e-12)


def test_cli_session_runs_and_prints_the_calibration_path(tmp_path: Path, capsys) -> None:
    cfg = write_config(tmp_path, **{"pattern.theta_deg": "[]", "pattern.nx": "3",
                                    "pattern.ny": "3"})
    assert main(["session", "--config", str(cfg), "--out", str(tmp_path / "s"), "-q"]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "s" / "calibration.json")
    # the same folder again: refused, nothing overwritten
    assert main(["session", "--config", str(cfg), "--out", str(tmp_path / "s"), "-q"]) == 2
    assert "never overwritten" in capsys.readouterr().err


def test_cli_session_outside_tolerance_exits_one(tmp_path: Path, capsys) -> None:
    cfg = write_config(tmp_path, **{"pattern.theta_deg": "[]", "pattern.nx": "3",
                                    "pattern.ny": "3", "tolerances.max_rms_mm": "1e-9"})
    assert main(["session", "--config", str(cfg), "--out", str(tmp_path / "s"), "-q"]) == 1
    data = json.loads((tmp_path / "s" / "calibration.json").read_text())
    assert any("exceeds tolerances.max_rms_mm" in w for w in data["warnings"])


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        ({"sim.faults.repeatabilty_mm": "0.001"}, "sim.faults.repeatabilty_mm"),
        ({"pattern.x": "[95.0, 110.8]"}, "pattern"),  # the mark leaves the field of view
        ({"mark.family": '"tag99"'}, "mark.family"),
    ],
)
def test_configuration_errors_found_at_load_create_no_folder(tmp_path: Path, capsys,
                                                             edit: dict, key: str) -> None:
    cfg = write_config(tmp_path, **edit)
    assert main(["session", "--config", str(cfg), "--out", str(tmp_path / "s"), "-q"]) == 2
    err = capsys.readouterr().err
    assert f"{cfg}: `{key}`: " in err and "Traceback" not in err
    assert not (tmp_path / "s").exists()


def test_bad_configuration_moves_nothing(tmp_path: Path, capsys) -> None:
    cfg = write_config(tmp_path, **{"pattern.x": "[102.0, 400.0]"})
    assert main(["session", "--config", str(cfg), "--out", str(tmp_path / "s"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "`pattern.x`" in err and str(cfg) in err
    assert not (tmp_path / "s").exists()


def test_resume_with_another_configuration_is_refused(tmp_path: Path, reference, capsys) -> None:
    other = write_config(tmp_path, **{"pattern.seed": "9"})
    code = main(["session", "--resume", str(reference.folder), "--config", str(other), "-q"])
    assert code == 2 and "--resume always uses the recorded configuration" in (
        capsys.readouterr().err)


def test_resume_of_a_folder_that_is_not_a_session_and_out_with_resume_are_errors(
    tmp_path: Path, capsys
) -> None:
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "poses.csv").write_text("image,x,y\na.png,1,2\n")
    assert main(["session", "--resume", str(tmp_path / "photos"), "-q"]) == 2
    assert "photos: not a session folder (no session.json)" in capsys.readouterr().err
    assert main(["session", "--resume", str(tmp_path / "photos"), "--out",
                 str(tmp_path / "x"), "-q"]) == 2
    assert "do not pass --out with it" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "photos").iterdir()) == ["poses.csv"]


def test_resume_of_a_folder_whose_config_toml_was_edited_is_refused(
    tmp_path: Path, reference, capsys
) -> None:
    import shutil

    folder = tmp_path / "s"
    shutil.copytree(reference.folder, folder)
    for p in sorted((folder / "points").glob("p*.json"))[-3:]:
        p.unlink()
    (folder / "calibration.json").unlink()
    cfg = folder / "config.toml"
    cfg.write_text(cfg.read_text().replace("id = 3", "id = 4", 1))
    assert main(["session", "--resume", str(folder), "-q"]) == 2
    err = capsys.readouterr().err
    assert f"{cfg}: edited since the session started" in err
    assert not (folder / "calibration.json").exists()


def test_the_api_guide_script_example_maps_the_reference_session(reference) -> None:
    guide = (ROOT / "docs" / "api.md").read_text(encoding="utf-8")
    code = guide.split("## Script API")[1].split("```python")[1].split("```")[0]
    assert len(code.strip().splitlines()) == 3
    code = re.sub(r'calib\.load\("[^"]+"\)', f'calib.load({str(reference.calibration_path)!r})',
                  code)
    scope: dict = {}
    exec(code, scope)  # noqa: S102 - the guide's own example
    assert scope["xy"].shape == (2, 2)
    # pixel (0, 0) is where the perspective camera's truth puts it ([sim.truth] holds at the
    # image centre; the tilt's keystone moves the corner), commanded from the one-sided
    # approach's side b/2 further (30 µm x, 50 µm y of backlash)
    cfg = load_config(reference.folder / "config.toml")
    true = truth_transform(cfg, commanded=True).apply([[0.0, 0.0]])[0]
    np.testing.assert_allclose(scope["xy"][1], true, atol=2e-3)


def test_lens_distortion_is_removed_with_the_configured_intrinsics(tmp_path: Path) -> None:
    from calib.recalibrate import recalibrate
    from calib.render import camera_model

    k, d = camera_model((1280, 1024), 0.02)
    (tmp_path / "intrinsics.json").write_text(json.dumps(
        {"camera_matrix": k.tolist(), "distortion_coefficients": d.tolist()}))
    cfg = write_config(tmp_path, **{"pattern.theta_deg": "[]", "sim.radial_k1": "0.02",
                                    "camera.intrinsics": '"intrinsics.json"',
                                    "pattern.frames_per_point": "1",
                                    # the lens removed, the tilted camera's map is a homography
                                    "fit.model": '"projective"'})
    res = run_session(cfg, out=tmp_path / "s", quiet=True)
    data = res.solution.data
    assert data["camera"]["intrinsics"].endswith("intrinsics.json")
    assert_truth_recovered(data)
    # the same images without undistortion: the distortion shows up in the residuals
    c = load_config(cfg)
    raw = recalibrate(tmp_path / "s", dataclasses.replace(
        c, camera=dataclasses.replace(c.camera, intrinsics="")))
    assert raw.solution.result.rms > 20 * res.solution.result.rms


def test_the_fit_sigma_is_honest_on_the_simulated_camera() -> None:
    """The 4σ tolerance above relies on σ: over independent seeds the normalised
    errors must scatter like N(0, 1): their RMS well below 2 (σ not too small) and
    above 0.67, the 1 % quantile of the RMS of 24 N(0, 1) values (σ not inflated)."""
    from calib.camera import SimCamera
    from calib.detect import detect_one
    from calib.fit import fit
    from calib.transform import Transform2D

    z = []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        truth = Transform2D.from_xytheta(100.0, 110.0, rng.uniform(-2, 2), target="stage",
                                         source="pixel", scale=0.01, mirrored=True)
        pose = [(0.0, 0.0, None)]
        cam = SimCamera(lambda pose=pose: pose[0], truth=truth, mode="fixed_camera",
                        family="tag36h11", tag_id=3, size_mm=2.0, seed=seed,
                        mark_theta_deg=rng.uniform(-10, 10),
                        render_options={"blur_sigma": 1.2, "noise_sigma": 2.0, "supersample": 2})
        cam.open()
        stage = np.column_stack([rng.uniform(102, 110.8, 9), rng.uniform(101.6, 108.2, 9)])
        pix = []
        for k, (x, y) in enumerate(stage):
            pose[0] = (x, y, None)
            pix.append(detect_one(cam.capture(1, tag=k)[0], family="tag36h11", tag_id=3).center)
        r = fit(np.array(pix), stage, "similarity")
        tp = truth.params()
        z += [(r.params[k] - tp[k]) / r.sigma[k] for k in ("x", "y", "theta_deg", "scale")]
    assert 0.67 < float(np.sqrt(np.mean(np.square(z)))) < 2.0, np.round(z, 2)
