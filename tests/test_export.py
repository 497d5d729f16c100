"""``calib export``: OpenCV FileStorage YAML, TOML and normalised JSON read back."""

from __future__ import annotations

import json
import math
import tomllib

import cv2
import numpy as np
import pytest

import calib
from calib.calibration import schema_path, write_calibration
from calib.cli import main
from calib.errors import CalibrationFileError, InvalidInputError
from calib.export import FORMATS, export_file, export_text, to_toml
from calib.observe import Observation
from calib.solve import SolveSettings, solve
from calib.transform import Transform2D


def _calibration(tmp_path, mode: str = "fixed_camera", theta: bool = True):
    """A calibration.json solved from noisy synthetic observations (seeded)."""
    rng = np.random.default_rng(0)
    frame = "stage" if mode == "fixed_camera" else "head"
    truth = Transform2D.from_xytheta(100.0, 110.0, 0.7, target=frame, source="pixel",
                                     scale=0.01, mirrored=True)
    xs, ys = np.meshgrid(np.linspace(102, 110.8, 4), np.linspace(101.6, 108.2, 4))
    stage = np.column_stack([xs.ravel(), ys.ravel()])
    mark = np.array([5.0, 7.0])
    tgt = stage if mode == "fixed_camera" else mark - stage
    pix = truth.inverse().apply(tgt) + rng.normal(0, 0.02, size=stage.shape)
    obs = [Observation(i, [f"images/p{i:04d}_f0.png"], pix[i], np.array([0.01, 0.01]),
                       stage[i], stage[i], 0.0 if theta else None, 200.0)
           for i in range(len(stage))]
    if theta:  # a mark 1 mm off the θ axis seen at four angles
        c_px = np.array([640.0, 512.0])
        for k, a in enumerate((-45.0, -15.0, 15.0, 45.0)):
            r = np.radians(a)
            p = c_px + 100.0 * np.array([math.cos(r), math.sin(r)]) + rng.normal(0, 0.02, 2)
            obs.append(Observation(100 + k, [], p, None, np.array([106.4, 104.9]),
                                   np.array([106.4, 104.9]), a, 200.0))
    settings = SolveSettings(mode=mode, fixed_mark_xy=tuple(mark), mark_size_mm=2.0)
    sol = solve(obs, settings, image_size=(1280, 1024),
                meta={"cell": {"name": "test-cell", "config_sha256": None,
                               "config_file": None},
                      "camera": {"id": "cam-α", "intrinsics": None}})
    path = tmp_path / "calibration.json"
    write_calibration(path, sol.data)
    return path


@pytest.fixture
def cal_path(tmp_path):
    return _calibration(tmp_path)


def test_opencv_yaml_reads_back_with_filestorage(cal_path, tmp_path):
    cal = calib.load(cal_path)
    out = export_file(cal_path, "yaml-opencv", tmp_path / "cal.yml")
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    assert fs.isOpened()
    try:
        m = fs.getNode("stage_T_pixel").mat()
        inv = fs.getNode("pixel_T_stage").mat()
        m23 = fs.getNode("stage_T_pixel_2x3").mat()
        assert m.dtype == np.float64 and m.shape == (3, 3)
        np.testing.assert_array_equal(m, cal.transform.matrix)  # bit-exact doubles
        np.testing.assert_allclose(inv @ m, np.eye(3), atol=1e-12)
        np.testing.assert_array_equal(m23, cal.transform.matrix[:2])
        assert fs.getNode("model").string() == cal.model
        assert fs.getNode("mount_mode").string() == "fixed_camera"
        assert int(fs.getNode("mirrored").real()) == 1
        assert fs.getNode("transform_name").string() == "stage_T_pixel"
        assert fs.getNode("theta_deg").real() == cal.params["theta_deg"].value
        assert fs.getNode("sigma_x").real() == cal.params["x"].sigma
        assert int(fs.getNode("image_width").real()) == 1280
        rc = fs.getNode("rotation_centre_stage").mat().ravel()
        np.testing.assert_array_equal(rc, cal.rotation_centre.stage)
        assert fs.getNode("camera_id").string() == "cam-α"
    finally:
        fs.release()


def test_opencv_yaml_matrix_maps_like_the_calibration(cal_path, tmp_path):
    out = export_file(cal_path, "yaml-opencv", tmp_path / "cal.yml")
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    m23 = fs.getNode("stage_T_pixel_2x3").mat()
    fs.release()
    uv = np.array([[[0.0, 0.0]], [[1279.0, 1023.0]], [[640.5, 100.25]]])
    got = cv2.transform(uv, m23)[:, 0]
    np.testing.assert_allclose(got, calib.load(cal_path).pixel_to_stage(uv[:, 0]), atol=1e-12)


def test_camera_on_stage_exports_head_T_pixel(tmp_path):
    p = _calibration(tmp_path, "camera_on_stage", theta=False)
    text = export_text(p, "yaml-opencv")
    fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    np.testing.assert_array_equal(fs.getNode("head_T_pixel").mat(),
                                  calib.load(p).transform.matrix)
    np.testing.assert_array_equal(fs.getNode("fixed_mark_xy").mat().ravel(), [5.0, 7.0])
    assert fs.getNode("rotation_centre_stage").empty()
    fs.release()
    t = tomllib.loads(export_text(p, "toml"))
    assert t["transform"]["name"] == "head_T_pixel" and "rotation_centre" not in t


def test_toml_reads_back_with_tomllib(cal_path):
    cal = calib.load(cal_path)
    t = tomllib.loads(export_text(cal_path, "toml"))
    np.testing.assert_array_equal(np.array(t["transform"]["matrix"]), cal.transform.matrix)
    np.testing.assert_allclose(np.array(t["transform"]["inverse"]) @ cal.transform.matrix,
                               np.eye(3), atol=1e-12)
    assert t["model"] == cal.model and t["mirrored"] is True
    assert t["mount_mode"] == "fixed_camera" and t["image_size"] == [1280, 1024]
    for k, p in cal.params.items():
        assert t["params"][k] == p.value and t["sigma"][k] == p.sigma
    assert t["residuals"]["n_points"] == cal.data["residuals"]["n_points"]
    assert t["rotation_centre"]["stage"] == cal.rotation_centre.stage.tolist()
    assert t["camera_id"] == "cam-α"


def test_toml_writer_quotes_odd_keys_and_strings_and_drops_none():
    text = to_toml({"a b": 'say "hi"\n', "n": None, "f": float("nan"),
                    "t": {"x": [1, 2.5], "ok": False, "gone": None}})
    back = tomllib.loads(text)
    assert back["a b"] == 'say "hi"\n' and math.isnan(back["f"])
    assert back["t"] == {"x": [1, 2.5], "ok": False} and "n" not in back


def test_toml_writer_refuses_what_toml_cannot_hold():
    with pytest.raises(InvalidInputError, match="t.x"):
        to_toml({"t": {"x": {"deeper": 1}}})
    with pytest.raises(InvalidInputError, match="obj"):
        to_toml({"obj": object()})


def test_json_is_normalised_and_loads_back(cal_path):
    text = export_text(cal_path, "json")
    d = json.loads(text)
    assert list(d) == sorted(d)
    assert "NaN" not in text
    cal = calib.load(cal_path)
    again = calib.Calibration(d)
    np.testing.assert_array_equal(again.transform.matrix, cal.transform.matrix)
    assert d["points"] == json.loads(cal_path.read_text())["points"]


def test_json_export_is_idempotent(cal_path, tmp_path):
    first = export_file(cal_path, "json", tmp_path / "a.json")
    second = export_file(first, "json", tmp_path / "b.json")
    assert first.read_bytes() == second.read_bytes()


def test_exported_json_validates_against_the_shipped_schema(cal_path):
    jsonschema = pytest.importorskip("jsonschema", reason="jsonschema is a test extra")
    schema = json.loads(schema_path().read_text(encoding="utf-8"))
    jsonschema.validate(json.loads(export_text(cal_path, "json")), schema)


def test_default_output_is_beside_the_calibration_and_never_replaces_it(cal_path):
    assert export_file(cal_path, "toml") == cal_path.with_name("calibration.toml")
    assert export_file(cal_path, "json") == cal_path.with_name("calibration.normalised.json")
    with pytest.raises(CalibrationFileError,
                       match="is one of this command.s inputs; an input is never written over"):
        export_file(cal_path, "json", cal_path)


@pytest.mark.parametrize("fmt", FORMATS)
def test_cli_writes_stdout(cal_path, capsys, fmt):
    assert main(["export", str(cal_path), "--format", fmt]) == 0
    out = capsys.readouterr().out
    assert "stage_T_pixel" in out


def test_cli_out_writes_the_file(cal_path, tmp_path, capsys):
    out = tmp_path / "x.yml"
    assert main(["export", str(cal_path.parent), "--format", "yaml-opencv", "--out",
                 str(out)]) == 0
    assert out.read_text().startswith("%YAML")
    assert str(out) in capsys.readouterr().err


def test_missing_file_is_an_error_naming_it(tmp_path, capsys):
    assert main(["export", str(tmp_path / "missing.json"), "--format", "toml"]) == 2
    assert "missing.json" in capsys.readouterr().err


def test_not_a_calibration_is_an_error_naming_it(tmp_path, capsys):
    p = tmp_path / "other.json"
    p.write_text('{"schema": "calib.session", "schema_version": 1}')
    assert main(["export", str(p), "--format", "json"]) == 2
    err = capsys.readouterr().err
    assert "other.json" in err and "not a calibration" in err


def test_unsupported_schema_version_is_an_error_naming_it(cal_path, capsys):
    d = json.loads(cal_path.read_text())
    d["schema_version"] = 99
    p = cal_path.with_name("future.json")
    p.write_text(json.dumps(d))
    assert main(["export", str(p), "--format", "yaml-opencv"]) == 2
    err = capsys.readouterr().err
    assert "future.json" in err and "schema_version 99" in err


def test_unknown_format_is_an_error(cal_path):
    with pytest.raises(InvalidInputError, match="--format"):
        export_text(cal_path, "xml")


def _failed(tmp_path):
    p = _calibration(tmp_path)
    d = json.loads(p.read_text(encoding="utf-8"))
    d.update(accepted=False, failed_checks=["fit RMS 6.93 µm exceeds tolerances.max_rms_mm",
                                            'odd "quotes": and # hashes'])
    p.write_text(json.dumps(d), encoding="utf-8")
    return p, d["failed_checks"]


def test_the_yaml_of_a_failed_calibration_says_it_was_not_accepted(tmp_path):
    p, why = _failed(tmp_path)
    text = export_text(p, "yaml-opencv", allow_failed=True)
    assert "# NOT ACCEPTED: fit RMS 6.93" in text
    fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    assert int(fs.getNode("accepted").real()) == 0
    n = fs.getNode("failed_checks")
    assert n.isSeq() and [n.at(i).string() for i in range(n.size())] == why
    fs.release()


def test_the_yaml_of_an_accepted_calibration_says_so(cal_path):
    fs = cv2.FileStorage(export_text(cal_path, "yaml-opencv"), cv2.FILE_STORAGE_READ
                         | cv2.FILE_STORAGE_MEMORY)
    assert int(fs.getNode("accepted").real()) == 1 and fs.getNode("failed_checks").empty()
    fs.release()


def test_the_toml_of_a_failed_calibration_says_it_was_not_accepted(tmp_path):
    p, why = _failed(tmp_path)
    text = export_text(p, "toml", allow_failed=True)
    t = tomllib.loads(text)
    assert t["accepted"] is False and t["failed_checks"] == why
    assert "# NOT ACCEPTED: fit RMS" in text
    (tmp_path / "ok").mkdir()
    assert tomllib.loads(export_text(_calibration(tmp_path / "ok"), "toml"))["accepted"] is True


@pytest.mark.parametrize("fmt", FORMATS)
def test_export_over_an_existing_file_keeps_it(cal_path, tmp_path, capsys, fmt):
    out = tmp_path / f"mine.{fmt}"
    out.write_text("the user's own file\n", encoding="utf-8")
    assert main(["export", str(cal_path), "--format", fmt, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    kept = [q for q in tmp_path.iterdir() if q.name.startswith("mine.") and q != out]
    assert len(kept) == 1 and kept[0].read_text(encoding="utf-8") == "the user's own file\n"
    assert str(kept[0]) in err
    assert out.read_text(encoding="utf-8") == export_text(cal_path, fmt)


def test_export_of_the_same_content_keeps_no_backup(cal_path, tmp_path):
    from calib.export import write_export

    out = tmp_path / "cal.yml"
    assert write_export(cal_path, "yaml-opencv", out) == (out, None)
    assert write_export(cal_path, "yaml-opencv", out) == (out, None)
    assert sorted(q.name for q in tmp_path.iterdir() if q.name.startswith("cal.")) == [
        "cal.yml"]


def test_export_to_a_folder_is_an_error_naming_it(cal_path, tmp_path, capsys):
    d = tmp_path / "somewhere"
    d.mkdir()
    assert main(["export", str(cal_path), "--format", "toml", "--out", str(d)]) == 2
    assert str(d) in capsys.readouterr().err


def test_export_into_a_missing_folder_is_an_error_naming_it(cal_path, tmp_path, capsys):
    out = tmp_path / "no_such_dir" / "cal.toml"
    assert main(["export", str(cal_path), "--format", "toml", "--out", str(out)]) == 2
    assert str(out) in capsys.readouterr().err


@pytest.mark.parametrize("fmt", FORMATS)
def test_a_failed_calibration_is_not_exported_unless_allowed(tmp_path, fmt):
    p, _ = _failed(tmp_path)
    with pytest.raises(CalibrationFileError, match=r"c\w*\.json: .*NOT accepted.*fit RMS 6\.93"
                       r".*allow_failed=True"):
        export_text(p, fmt)
    with pytest.raises(CalibrationFileError, match="NOT accepted"):
        export_file(p, fmt, tmp_path / f"out{fmt}")
    assert not (tmp_path / f"out{fmt}").exists()


def test_calib_export_refuses_a_failed_calibration_and_names_the_option(tmp_path, capsys):
    p, _ = _failed(tmp_path)
    out = tmp_path / "cal.yml"
    assert main(["export", str(p), "--format", "yaml-opencv", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(p) in err and "NOT accepted" in err and "fit RMS 6.93" in err
    assert "--allow-failed" in err and "allow_failed" not in err
    assert not out.exists()


def test_calib_export_allow_failed_marks_the_output(tmp_path, capsys):
    p, _ = _failed(tmp_path)
    out = tmp_path / "cal.yml"
    assert main(["export", str(p), "--format", "yaml-opencv", "--out", str(out),
                 "--allow-failed"]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "NOT accepted" in err
    text = out.read_text(encoding="utf-8")
    assert any(ln.startswith("# NOT ACCEPTED: fit RMS 6.93") for ln in text.splitlines()[:4])
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    assert int(fs.getNode("accepted").real()) == 0
    fs.release()
    assert main(["export", str(p), "--format", "toml", "--allow-failed"]) == 0
    toml_text = capsys.readouterr().out
    assert tomllib.loads(toml_text)["accepted"] is False and "# NOT ACCEPTED" in toml_text
