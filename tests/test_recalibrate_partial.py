"""Recalibrating partial or odd recordings says what it got (issue 18, items 3-4).

An unfinished session (interrupted, or still being recorded) says so and what the fit
lacks; frames 5 mm apart sharing one point id, a frame of another image size and a row
repeated in poses.csv each get their reason instead of a silently wrong fit.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.cli import main
from calib.recalibrate import recalibrate
from calib.recording import FolderLock
from calib.session import PointEvent, run_session
from tests.test_session import config_text

#: A small session with θ points: a 3×3 grid and 3 angles. The camera is not tilted: on a
#: noise-free stage the tilted camera's keystone is ~2 µm RMS over 5 points, 9x the noise,
#: and the misfit check rightly refuses the similarity those 5 points allow.
EDITS = {"sim.time_scale": "0.01", "pattern.nx": "3", "pattern.ny": "3",
         "pattern.frames_per_point": "2", "pattern.theta_deg": "[-30.0, 0.0, 30.0]",
         "sim.faults.repeatability_mm": "0.0", "motion.backlash_points": "0",
         "sim.camera.tilt_deg": "[0.0, 0.0]"}


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A session stopped after 5 of its 9 grid points (no θ point recorded)."""
    tmp = tmp_path_factory.mktemp("partial")
    cfg = tmp / "cell.toml"
    cfg.write_text(config_text(**EDITS))

    def stop(ev: PointEvent) -> None:
        if ev.record.index == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_session(cfg, out=tmp / "s", quiet=True, on_point=stop)
    return tmp / "s"


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("finished")
    cfg = tmp / "cell.toml"
    cfg.write_text(config_text(**{**EDITS, "pattern.theta_deg": "[]"}))
    run_session(cfg, out=tmp / "s", quiet=True)
    return tmp / "s"


def _copy(src: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(src, tmp_path / "s"))


def test_an_interrupted_session_says_it_is_not_finished_and_what_the_fit_lacks(
    interrupted: Path, capsys
) -> None:
    n = len(list((interrupted / "points").glob("p*.json")))
    assert 5 <= n < 9
    assert main(["recalibrate", str(interrupted)]) == 0
    out = capsys.readouterr().out
    assert f"the session {interrupted} is not finished: marked 'interrupted' in session.json, " \
           f"{n} of 12 planned points recorded" in out
    assert f"the fit lacks {9 - n} of 9 grid points (the recorded ones span" in out
    assert "and 3 of 3 θ points (no rotation centre)" in out
    assert "OK (from a session that is not finished: see the warning)" in out
    assert main(["recalibrate", str(interrupted), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    rec = d["recording"]
    assert rec["status"] == "interrupted" and rec["held_by"] is None
    assert (rec["planned"], rec["recorded"]) == (12, n)
    assert (rec["missing_grid"], rec["missing_theta"]) == (9 - n, 3)
    assert 0.0 <= rec["grid_area_fraction"] < 1.0
    assert any("is not finished" in w for w in d["warnings"])


def test_a_session_still_being_recorded_says_so_and_is_left_untouched(interrupted: Path,
                                                                      tmp_path: Path) -> None:
    folder = _copy(interrupted, tmp_path)
    lock = FolderLock(folder)
    lock.acquire()  # another run, recording it now
    try:
        leftover = folder / "images" / ".p0005_f0.png.0123456789abcdef.tmp"
        leftover.write_bytes(b"being written")  # another run's write in progress
        poses = (folder / "poses.csv").read_bytes()
        res = recalibrate(folder)
        assert leftover.read_bytes() == b"being written"
        assert (folder / "poses.csv").read_bytes() == poses
        w = res.solution.warnings[0]
        import os

        assert f"still being recorded by another run (pid {os.getpid()})" in w
        assert res.to_json()["recording"]["held_by"] == str(os.getpid())
    finally:
        lock.release()


def test_a_finished_session_has_no_such_word(finished: Path) -> None:
    res = recalibrate(finished)
    assert not any("not finished" in w for w in res.solution.warnings)
    assert "recording" not in res.to_json()
    assert "recording" not in res.solution.data["source"]


def _rewrite_poses(folder: Path, edit) -> None:
    rows = list(csv.reader(io.StringIO((folder / "poses.csv").read_text())))
    rows = edit(rows)
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    (folder / "poses.csv").write_text(buf.getvalue())


def test_frames_far_apart_sharing_a_point_id_are_separate_points_with_a_warning(
    finished: Path, tmp_path: Path
) -> None:
    base = recalibrate(finished)
    folder = _copy(finished, tmp_path)
    col = None

    def relabel(rows: list[list[str]]) -> list[list[str]]:
        nonlocal col
        col = rows[0].index("point")
        for r in rows[1:]:
            if r[col] == "5":
                r[col] = "3"  # point 5's frames now claim to be point 3's
        return rows

    _rewrite_poses(folder, relabel)
    res = recalibrate(folder)
    w = [x for x in res.solution.warnings if "not frames of one point" in x]
    assert len(w) == 1
    assert "the rows of point 3 are at 2 poses up to" in w[0]
    assert "fitted as points 3, 9" in w[0]
    assert len(res.observations) == len(base.observations) == 9
    assert res.solution.result.n_rejected == 0
    for k in ("x", "y", "theta_deg", "scale"):  # the same points, the same fit
        assert res.solution.result.params[k] == pytest.approx(base.solution.result.params[k],
                                                              rel=1e-9, abs=1e-12)


def test_a_frame_of_another_image_size_is_skipped_with_its_size(finished: Path,
                                                               tmp_path: Path) -> None:
    base = recalibrate(finished)
    folder = _copy(finished, tmp_path)
    name = "images/p0004_f1.png"
    img = cv2.imread(str(folder / name), cv2.IMREAD_UNCHANGED)
    h, w = img.shape[:2]
    cv2.imwrite(str(folder / name), cv2.resize(img, (w // 2, h // 2)))
    res = recalibrate(folder)
    skipped = {s["image"]: s for s in res.skipped}
    assert skipped[name]["kind"] == "image size"
    assert skipped[name]["reason"] == (
        f"{name} is {w // 2}×{h // 2} px, the recording's images are {w}×{h} px (another "
        "camera or resolution?); frame not used")
    assert res.solution.result.n_rejected == 0  # not fitted, then rejected as "far off"
    assert len(res.observations) == 9  # point 4 still measured, from its other frame
    obs4 = next(o for o in res.observations if o.index == 4)
    assert obs4.images == ["images/p0004_f0.png"]
    assert res.solution.data["camera"]["image_size"] == [w, h]
    assert base.solution.result.n_rejected == 0


def test_a_repeated_row_of_poses_csv_is_used_once_with_a_warning(finished: Path,
                                                                tmp_path: Path) -> None:
    base = recalibrate(finished)
    folder = _copy(finished, tmp_path)
    _rewrite_poses(folder, lambda rows: [*rows, rows[3]])  # line 4 pasted at the end
    res = recalibrate(folder)
    n = len(list(csv.reader(io.StringIO((folder / "poses.csv").read_text()))))
    assert any(f"poses.csv line(s) {n} (= 4) repeat an earlier row exactly" in w
               for w in res.solution.warnings), res.solution.warnings
    np.testing.assert_allclose(res.solution.result.cov, base.solution.result.cov, rtol=1e-9)


def test_a_pairs_file_pasted_twice_is_fitted_once_with_its_own_sigma(tmp_path: Path,
                                                                    capsys) -> None:
    src = Path(__file__).resolve().parent.parent / "sample_data" / "pairs.csv"
    lines = src.read_text().splitlines()
    twice = tmp_path / "twice.csv"
    twice.write_text("\n".join([*lines, *lines[1:]]) + "\n")
    assert main(["fit", str(src), "--json", "--ransac", "0.05"]) == 0
    once = json.loads(capsys.readouterr().out)
    assert main(["fit", str(twice), "--json", "--ransac", "0.05"]) == 0
    both = json.loads(capsys.readouterr().out)
    assert both["n_points"] == once["n_points"]
    assert both["sigma"] == pytest.approx(once["sigma"], rel=1e-9)
    assert len(both["warnings"]) == 1 and "repeat an earlier row exactly" in both["warnings"][0]
    assert f"CSV line(s) {len(lines) + 1}, " in both["warnings"][0]
    assert main(["fit", str(twice)]) == 0
    assert "warning: 25 row(s) repeat an earlier row exactly" in capsys.readouterr().out
