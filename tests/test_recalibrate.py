"""Offline re-calibration: session folders, other tools' folders, sample_data."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.camera import SimCamera
from calib.cli import main
from calib.errors import InsufficientDataError
from calib.recalibrate import recalibrate
from calib.render import MarkSpec, render_marks
from calib.session import run_session
from calib.transform import Transform2D
from tests.simcfg import ideal_sim_text

ROOT = Path(__file__).resolve().parent.parent
TRUTH = Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="pixel",
                                 scale=0.01, mirrored=True)
FIT_KEYS = {"model", "matrix", "scale", "theta_deg", "x", "y", "mirrored", "rms", "max",
            "n_points", "n_rejected", "sigma"}


def within_4_sigma(result, truth: Transform2D) -> None:
    tp = truth.params()
    for k in ("x", "y", "theta_deg", "scale"):
        err = result.params[k] - tp[k]
        assert abs(err) < 4 * result.sigma[k], (k, err, result.sigma[k])


def record_folder(folder: Path, *, theta: list[float] | None = None, extras: bool = True) -> None:
    """A folder as another tool would write it: images and image,x,y[,theta]."""
    folder.mkdir(parents=True)
    pose = [(0.0, 0.0, None)]
    offset = (0.8, 0.5)
    cam = SimCamera(lambda: pose[0], truth=TRUTH, mode="fixed_camera", family="tag36h11",
                    tag_id=3, size_mm=2.0, mark_offset=offset, mark_theta_deg=7.0,
                    render_options={"blur_sigma": 1.2, "noise_sigma": 2.0, "supersample": 2})
    cam.open()
    rows = []
    xs, ys = np.linspace(102.0, 110.8, 4), np.linspace(101.6, 108.2, 3)
    k = 0
    for x in xs:
        for y in ys:
            pose[0] = (x, y, 0.0)
            cv2.imwrite(str(folder / f"img{k:03d}.png"), cam.capture(1, tag=k)[0])
            rows.append(f"img{k:03d}.png,{x:.3f},{y:.3f}" + (",0" if theta else ""))
            k += 1
    for th in theta or []:
        pose[0] = (106.4, 104.9, th)
        cv2.imwrite(str(folder / f"img{k:03d}.png"), cam.capture(1, tag=k)[0])
        rows.append(f"img{k:03d}.png,106.400,104.900,{th:g}")
        k += 1
    if extras:
        blank = np.full((1024, 1280), 200, np.uint8)
        cv2.imwrite(str(folder / "blank.png"), blank)
        h = (TRUTH.inverse() @ Transform2D.from_xytheta(
            104.0, 104.0, 0.0, target="stage", source="mark", mirrored=True)).matrix
        h2 = (TRUTH.inverse() @ Transform2D.from_xytheta(
            109.0, 106.0, 0.0, target="stage", source="mark", mirrored=True)).matrix
        two = render_marks((1280, 1024), [MarkSpec("tag36h11", 3, 2.0, h),
                                          MarkSpec("tag36h11", 3, 2.0, h2)], seed=1).image
        cv2.imwrite(str(folder / "two.png"), two)
        other = render_marks((1280, 1024), [MarkSpec("tag36h11", 9, 2.0, h)], seed=2).image
        cv2.imwrite(str(folder / "other_id.png"), other)
        rows += [f"{n},104.000,104.000" + (",0" if theta else "")
                 for n in ("blank.png", "two.png", "other_id.png", "missing.png")]
    header = "image,x,y,theta" if theta else "image,x,y"
    (folder / "poses.csv").write_text("\n".join([header, *rows]) + "\n")


@pytest.fixture(scope="module")
def foreign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    f = tmp_path_factory.mktemp("foreign") / "rec"
    record_folder(f)
    return f


def test_minimal_folder_recalibrates_to_the_truth(foreign: Path) -> None:
    import jsonschema

    from calib.calibration import schema_path

    res = recalibrate(foreign, tag_id=3)
    within_4_sigma(res.solution.result, TRUTH)
    jsonschema.validate(res.solution.data, json.loads(schema_path().read_text()))
    assert res.solution.result.n_points == 12 and res.solution.result.n_rejected == 0


def test_frames_without_a_usable_mark_are_skipped_and_listed(foreign: Path) -> None:
    res = recalibrate(foreign, tag_id=3)
    reasons = {s["image"]: s["reason"] for s in res.skipped}
    assert set(reasons) == {"blank.png", "two.png", "other_id.png", "missing.png"}
    kinds = {s["image"]: s["kind"] for s in res.skipped}
    assert (kinds["blank.png"], kinds["two.png"], kinds["other_id.png"]) == (
        "no mark", "ambiguous", "wrong id")
    assert not any(r.startswith(("NoMarkError", "AmbiguousMarkError", "WrongIdError"))
                   for r in reasons.values())  # the reasons in words, no class names
    assert kinds["missing.png"] == "file not found" and "missing.png" in reasons["missing.png"]


def test_json_output_has_the_fit_keys_and_the_skipped_images(foreign: Path, capsys) -> None:
    assert main(["recalibrate", str(foreign), "--tag-id", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert FIT_KEYS | {"skipped", "warnings"} <= set(out)
    kinds = {s["image"]: s["kind"] for s in out["skipped"]}
    assert kinds == {"blank.png": "no mark", "two.png": "ambiguous",
                     "other_id.png": "wrong id", "missing.png": "file not found"}
    reasons = {s["image"]: s["reason"] for s in out["skipped"]}
    assert "ids seen: [9]" in reasons["other_id.png"]
    m = np.array(out["matrix"])
    np.testing.assert_allclose(m @ [640.0, 512.0, 1.0], [*TRUTH.apply([640.0, 512.0]), 1.0],
                               atol=1e-3)


def test_model_override_is_used(foreign: Path) -> None:
    assert recalibrate(foreign, tag_id=3, model="affine").solution.result.model == "affine"


def test_wrong_family_leaves_too_few_points(foreign: Path, capsys) -> None:
    with pytest.raises(InsufficientDataError, match="usable point"):
        recalibrate(foreign, family="DICT_4X4_50")
    assert main(["recalibrate", str(foreign), "--family", "DICT_4X4_50"]) == 2
    assert "usable point" in capsys.readouterr().err


def test_parallel_detection_gives_the_same_result(foreign: Path) -> None:
    a = recalibrate(foreign, tag_id=3, workers=1).solution.result
    b = recalibrate(foreign, tag_id=3, workers=2).solution.result
    np.testing.assert_array_equal(a.transform.matrix, b.transform.matrix)


def test_bad_poses_csv_names_file_line_and_column(tmp_path: Path, capsys) -> None:
    (tmp_path / "poses.csv").write_text("image,x,y\na.png,1,2\nb.png,one,2\n")
    assert main(["recalibrate", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'poses.csv'}:3: column 'x': expected a number, got 'one'" in err


def test_theta_column_gives_the_rotation_centre(tmp_path: Path) -> None:
    f = tmp_path / "rec"
    record_folder(f, theta=[-60.0, -30.0, 30.0, 60.0], extras=False)
    res = recalibrate(f, tag_id=3)
    rc = res.solution.data["rotation_centre"]
    assert rc is not None and rc["n_points"] == 4
    expected = np.array([106.4, 104.9]) - np.array([0.8, 0.5])
    assert np.all(np.abs(np.array(rc["stage"]) - expected)
                  < 4 * np.array(rc["stage_sigma"]) + 1e-6), rc
    assert res.solution.result.n_points == 12  # rotated frames stay out of the xy fit


def test_out_file_is_written_and_never_overwritten_silently(foreign: Path, tmp_path: Path,
                                                            capsys) -> None:
    out = tmp_path / "calibration.json"
    assert main(["recalibrate", str(foreign), "--tag-id", "3", "--json", "--out", str(out)]) == 0
    assert out.is_file()
    capsys.readouterr()
    # an edited file (a byte-identical one is left as it is: two runs in the same second
    # write the same bytes, timestamps included, and there is nothing to keep)
    out.write_text(out.read_text() + "\n")
    assert main(["recalibrate", str(foreign), "--tag-id", "3", "--json", "--out", str(out)]) == 0
    assert "kept as" in capsys.readouterr().err
    assert len(list(tmp_path.glob("calibration.*.json"))) == 1


def test_session_folder_recalibrates_to_the_session_result(tmp_path: Path) -> None:
    text = ideal_sim_text()
    for old, new in (("time_scale = 1.0", "time_scale = 0.01"), ("nx = 5", "nx = 3"),
                     ("ny = 5", "ny = 3"), ("frames_per_point = 3", "frames_per_point = 2")):
        text = text.replace(old, new, 1)
    cfg = tmp_path / "cell.toml"
    cfg.write_text(text)
    session = run_session(cfg, out=tmp_path / "s", quiet=True)
    res = recalibrate(tmp_path / "s")  # settings from the folder's config.toml
    np.testing.assert_allclose(res.solution.result.transform.matrix,
                               session.solution.result.transform.matrix, rtol=0, atol=1e-12)
    a, b = res.solution.data["rotation_centre"], session.solution.data["rotation_centre"]
    np.testing.assert_allclose(a["pixel"], b["pixel"], atol=1e-9)
    np.testing.assert_allclose(a["stage"], b["stage"], atol=1e-9)
    assert res.solution.data["truth"] is not None  # the folder's config is a simulated cell


def test_sample_data_recalibrates_to_its_truth() -> None:
    folder = ROOT / "sample_data"
    truth_file = folder / "truth.json"
    if not (folder / "poses.csv").is_file() or not truth_file.is_file():
        pytest.skip("sample_data/ with poses.csv and truth.json is not in this checkout")
    truth = json.loads(truth_file.read_text())
    t = Transform2D.from_matrix(truth["stage_T_pixel"], target="stage", source="pixel")
    mark = truth.get("mark", {})
    res = recalibrate(folder, family=mark.get("family"), tag_id=mark.get("id"))
    within_4_sigma(res.solution.result, t)
    assert res.solution.result.mirrored == truth["params"]["mirrored"]
    assert res.skipped == []


def test_session_folder_whose_config_does_not_load_is_an_error_not_the_defaults(
    foreign: Path, tmp_path: Path, capsys
) -> None:
    import shutil

    from calib.config import load_config
    from calib.errors import ConfigError

    folder = tmp_path / "moved"
    shutil.copytree(foreign, folder)
    (folder / "session.json").write_text('{"schema": "calib.session"}')
    text = (ROOT / "configs" / "sim.toml").read_text()
    # moved from another machine: the intrinsics file the session used is not here
    (folder / "config.toml").write_text(
        text.replace('id = "sim-1280x1024"', 'id = "sim-1280x1024"\nintrinsics = "k.json"'))
    with pytest.raises(ConfigError, match=r"config.toml: `camera.intrinsics`: .*pass --config"):
        recalibrate(folder)
    assert main(["recalibrate", str(folder)]) == 2
    assert "`camera.intrinsics`" in capsys.readouterr().err
    res = recalibrate(folder, load_config(ROOT / "configs" / "sim.toml"))
    assert res.solution.result.n_points == 12


@pytest.mark.parametrize("workers", [0, -1])
def test_workers_below_one_is_an_invalid_input_error(foreign: Path, workers: int) -> None:
    from calib.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match=rf"workers: expected .* ≥ 1, got {workers}"):
        recalibrate(foreign, tag_id=3, workers=workers)


def test_read_back_jitter_does_not_split_the_theta_points(tmp_path: Path) -> None:
    f = tmp_path / "rec"
    record_folder(f, theta=[-60.0, -30.0, 30.0, 60.0], extras=False)
    lines = (f / "poses.csv").read_text().splitlines()
    jitter = iter(["106.4049,104.9001", "106.4051,104.8999"] * 2)
    lines = [ln.replace("106.400,104.900", next(jitter)) if "106.400,104.900" in ln else ln
             for ln in lines]
    (f / "poses.csv").write_text("\n".join(lines) + "\n")
    rc = recalibrate(f, tag_id=3).solution.data["rotation_centre"]
    assert rc is not None and rc["n_points"] == 4


def test_theta_read_back_in_its_last_digit_keeps_the_grid_points_in_the_fit(
    tmp_path: Path
) -> None:
    f = tmp_path / "rec"
    record_folder(f, theta=[-60.0, -30.0, 30.0, 60.0], extras=False)
    lines = (f / "poses.csv").read_text().splitlines()
    last = iter(["0.001", "-0.001"] * 10)
    lines = [ln[:-2] + "," + next(last) if ln.endswith(",0") else ln for ln in lines]
    assert sum(ln.endswith("0.001") for ln in lines) == 12
    (f / "poses.csv").write_text("\n".join(lines) + "\n")
    res = recalibrate(f, tag_id=3)
    assert res.solution.result.n_points == 12
    within_4_sigma(res.solution.result, TRUTH)


def _strict_config(tmp_path: Path) -> Path:
    """configs/sim.toml with sample_data's mark and a tolerance no fit can meet."""
    text = (ROOT / "configs" / "sim.toml").read_text(encoding="utf-8")
    text = text.replace("id = 3\n", "id = 0\n", 1).replace("max_rms_mm = 0.005",
                                                           "max_rms_mm = 1e-9", 1)
    p = tmp_path / "strict.toml"
    p.write_text(text, encoding="utf-8")
    return p


def test_quiet_prints_only_the_file_written(tmp_path, capsys):
    out = tmp_path / "cal.json"
    assert main(["recalibrate", str(ROOT / "sample_data"), "-q", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert captured.out == f"{out}\n" and captured.err == "" and out.is_file()
    assert main(["recalibrate", str(ROOT / "sample_data"), "--quiet"]) == 0
    assert capsys.readouterr().out == ""


def test_a_result_outside_the_tolerances_exits_1_and_says_why(tmp_path, capsys):
    cfg = _strict_config(tmp_path)
    for extra in ([], ["-q"], ["--json"]):
        rc = main(["recalibrate", str(ROOT / "sample_data"), "--config", str(cfg), *extra])
        captured = capsys.readouterr()
        assert rc == 1, (extra, captured.err)
        text = captured.out + captured.err
        assert "max_rms_mm" in text, extra
        if extra:
            assert "calib recalibrate: NOT ACCEPTED: fit RMS" in captured.err


def _copy(foreign: Path, dest: Path, extra_rows: list[str]) -> Path:
    import shutil

    shutil.copytree(foreign, dest)
    with open(dest / "poses.csv", "a", encoding="utf-8") as fh:
        fh.write("".join(f"{r}\n" for r in extra_rows))
    return dest


def test_each_skip_has_its_reason_in_the_text_output(foreign: Path, tmp_path, capsys) -> None:
    rec = _copy(foreign, tmp_path / "rec", ["cut.png,104,104", "empty.png,104,104"])
    (rec / "cut.png").write_bytes((rec / "img000.png").read_bytes()[:300])  # truncated
    (rec / "empty.png").write_bytes(b"")
    assert main(["recalibrate", str(rec), "--tag-id", "3"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert any(ln.startswith("6 frame(s) skipped: ") and "2 unreadable" in ln for ln in lines)
    for name, kind in [("blank.png", "no mark"), ("missing.png", "file not found"),
                       ("two.png", "ambiguous (2 candidate"), ("other_id.png", "wrong id ("),
                       ("cut.png", "unreadable ("), ("empty.png", "unreadable (")]:
        assert any(ln.startswith(f"  {name}: {kind}") for ln in lines), (name, out)
    assert "ids seen: [9]" in out


def test_names_that_leave_the_folder_are_refused_never_read(foreign: Path, tmp_path,
                                                          capsys, monkeypatch) -> None:
    import calib.detect

    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "x.png").write_bytes((foreign / "img000.png").read_bytes())  # a good image
    rec = _copy(foreign, tmp_path / "rec", ["../outside/x.png,104,104",
                                            f"{outside / 'x.png'},104,104"])
    read: list[str] = []
    real = calib.detect.load_image
    monkeypatch.setattr(calib.detect, "load_image",
                        lambda p: read.append(str(p)) or real(p))
    assert main(["recalibrate", str(rec), "--tag-id", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    refused = [s for s in out["skipped"] if s["kind"] == "outside the folder"]
    assert [s["image"] for s in refused] == ["../outside/x.png", str(outside / "x.png")]
    assert "names a file outside" in refused[0]["reason"]
    assert not any("outside" in p for p in read)
    assert out["n_points"] == 12


def test_nothing_usable_says_the_most_common_reason(tmp_path, capsys) -> None:
    rec = tmp_path / "moved"
    rec.mkdir()
    (rec / "poses.csv").write_text("image,x,y\n" + "".join(f"img{i:03d}.png,{i},1\n"
                                                            for i in range(12)))
    with pytest.raises(InsufficientDataError,
                       match=r"12 of 12 files not found: check the image column of poses.csv"):
        recalibrate(rec)
    assert main(["recalibrate", str(rec)]) == 2
    err = capsys.readouterr().err
    assert "12 of 12 files not found" in err and "Traceback" not in err


def test_nothing_usable_with_another_id_lists_the_ids_seen(foreign: Path, capsys) -> None:
    assert main(["recalibrate", str(foreign), "--tag-id", "5"]) == 2
    err = capsys.readouterr().err
    assert "frames with other ids only (ids seen: [3, 9])" in err and "--tag-id" in err


def test_a_duplicate_image_row_with_another_pose_is_a_warning(foreign: Path, tmp_path,
                                                              capsys) -> None:
    rec = _copy(foreign, tmp_path / "rec", ["img000.png,150.0,90.0"])
    res = recalibrate(rec, tag_id=3)
    dup = [w for w in res.solution.data["warnings"] if "both name img000.png" in w]
    assert len(dup) == 1 and "different poses" in dup[0] and "(150, 90)" in dup[0]
    assert main(["recalibrate", str(rec), "--tag-id", "3"]) == 0
    out = capsys.readouterr().out
    assert out.count("both name img000.png with different poses") == 1
    same = _copy(foreign, tmp_path / "same", ["img000.png,102.000,101.600"])
    assert not [w for w in recalibrate(same, tag_id=3).solution.data["warnings"]
                if "both name" in w]


#: File names in poses.csv that leave the folder, in every form (the POSIX ones escape on
#: Linux; the Windows ones would on Windows, where a recording may be moved: on POSIX
#: they are ordinary names of good images put in the folder, which must not be read)
_LEAVING = ["images/../../outside/x.png", "../outside/x.png", "..\\x.png", "C:\\x.png",
            "C:x.png", "\\x.png", "<absolute>"]


@pytest.fixture(scope="module")
def leaving(foreign: Path, tmp_path_factory: pytest.TempPathFactory):
    """(recalibration of a folder naming every form, the images it read, absolute name)."""
    import calib.detect

    tmp = tmp_path_factory.mktemp("leaving")
    good = (foreign / "img000.png").read_bytes()
    (tmp / "outside").mkdir()
    (tmp / "outside" / "x.png").write_bytes(good)
    absolute = str(tmp / "outside" / "x.png")
    names = [absolute if n == "<absolute>" else n for n in _LEAVING]
    rec = _copy(foreign, tmp / "rec", [f"{n},104,104" for n in names])
    (rec / "images").mkdir()  # images/../../outside/x.png: out through a folder that exists
    for n in ("..\\x.png", "C:\\x.png", "C:x.png", "\\x.png"):
        (rec / n).write_bytes(good)
    read: list[str] = []
    real = calib.detect.load_image
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(calib.detect, "load_image", lambda p: read.append(str(p)) or real(p))
        res = recalibrate(rec, tag_id=3)
    return res, read, absolute


@pytest.mark.parametrize("name", _LEAVING)
def test_every_form_of_a_name_that_leaves_the_folder_is_refused_never_read(leaving,
                                                                           name) -> None:
    res, read, absolute = leaving
    name = absolute if name == "<absolute>" else name
    kinds = {s["image"]: s for s in res.skipped}
    assert kinds[name]["kind"] == "outside the folder", kinds.get(name)
    assert "names a file outside" in kinds[name]["reason"]
    assert not [p for p in read if p.endswith(name)], read
    assert res.solution.result.n_points == 12  # the folder's own images, all of them
