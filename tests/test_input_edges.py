"""Inputs at the edges and messages in the user's words (issue 18, items 5-6).

Numbers at the edge of floating point (1e30, 1e160, 1e200, 1e308) get a reason naming
where they are, never a traceback or numpy's warnings; physically meaningless values are
refused when the configuration is loaded; a UTF-8 BOM is no error; a long bad value is not
echoed whole; messages name flags as flags, without class names.
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from calib.cli import main
from calib.config import load_config, parse_config
from calib.errors import ConfigError, InvalidInputError
from calib.fit import fit
from tests.simcfg import ideal_sim_text
from tests.test_session_errors import fast_config

ROOT = Path(__file__).resolve().parent.parent


def _pairs(tmp_path: Path, bad: float, column: int = 2) -> Path:
    rng = np.random.default_rng(0)
    uv = rng.uniform(0, 1000, (12, 2))
    xy = uv * 0.02 + [100.0, 50.0]
    rows = np.column_stack([uv, xy])
    rows[0, column] = bad
    p = tmp_path / "pairs.csv"
    p.write_text("u,v,x,y\n" + "\n".join(",".join(repr(float(v)) for v in r) for r in rows)
                 + "\n")
    return p


@pytest.mark.parametrize("bad", [1e30, 1e160, 1e200, 1e308, -1e200])
@pytest.mark.parametrize("column", [0, 2])
def test_calib_fit_names_the_line_of_a_value_at_the_edge_of_floating_point(
    tmp_path: Path, capsys, bad: float, column: int
) -> None:
    p = _pairs(tmp_path, bad, column)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert main(["fit", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"calib fit: error: {p} line 2: (")
    assert "mistyped or overflowed value" in err and "collinear" not in err
    assert "Traceback" not in err and "Warning" not in err
    assert not [w for w in seen if issubclass(w.category, RuntimeWarning)]


def test_the_fit_refuses_a_far_point_and_takes_uniformly_huge_coordinates() -> None:
    rng = np.random.default_rng(1)
    uv = rng.uniform(0, 1000, (12, 2))
    xy = uv * 0.02 + [100.0, 50.0]
    far = xy.copy()
    far[3] = [1e15, 50.0]
    with pytest.raises(InvalidInputError, match=r"target point 3 \(0-based\): \(1e\+15, 50\) "
                                                r"lies .* times farther"):
        fit(uv, far)
    huge = xy.copy()
    huge[3] = [1e200, 50.0]
    with pytest.raises(InvalidInputError, match=r"beyond ±1e\+100, where double precision"):
        fit(uv, huge)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow anywhere on the way
        r = fit(uv * 1e90, xy * 1e90, "similarity")
    assert r.params["scale"] == pytest.approx(0.02, rel=1e-9)


def test_numpy_warnings_stay_out_of_the_terminal_unless_asked(monkeypatch, capsys) -> None:
    import calib.cli.fit as cli_fit

    def overflowing(args) -> int:
        np.float64(1e308) * np.float64(10.0)  # RuntimeWarning: overflow
        return 0

    monkeypatch.setattr(cli_fit, "_run", overflowing)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert main(["fit", "x.csv"]) == 0
    assert not seen
    monkeypatch.setattr("sys.warnoptions", ["default"])  # python -W default: shown
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert main(["fit", "x.csv"]) == 0
    assert [w.category for w in seen] == [RuntimeWarning]


def _config(edits: dict[str, str]) -> str:
    text = ideal_sim_text()
    for key, value in edits.items():
        text, n = re.subn(rf"(?m)^{key} = .*$", f"{key} = {value}", text, count=1)
        assert n == 1, key
    return text


@pytest.mark.parametrize("edits, key, match", [
    ({"feed_mm_min": "1e308", "max_feed_mm_min": "1e308"}, "stage.limits.max_feed_mm_min",
     r"expected a value ≤ 300000 mm/min, got 1e\+308"),
    ({"feed_mm_min": "4e5"}, "stage.feed_mm_min", r"expected a value ≤ 300000 mm/min"),
    ({"x": "[0.0, 1e200]"}, "stage.limits.x",
     r"expected values within ±1e\+06 mm \(a physically meaningful size\), got \[0\.0, 1e\+200\]"),
    ({"theta_deg": "[-30.0, 1e300, 30.0]"}, "pattern.theta_deg",
     r"expected values within ±1e\+06 deg"),
    ({"repeatability_mm": "1e300"}, "sim.faults.repeatability_mm",
     r"expected a value within ±1e\+06 \(a physically meaningful size\), got 1e\+300"),
    ({"ransac_mm": "1e300"}, "fit.ransac_mm", r"expected a value within ±1e\+06 mm"),
])
def test_a_physically_meaningless_value_is_refused_at_load_naming_its_key(
    edits: dict[str, str], key: str, match: str
) -> None:
    with pytest.raises(ConfigError, match=rf"`{re.escape(key)}`: {match}"):
        parse_config(_config(edits), path="cell.toml")


def test_a_feed_of_1e308_creates_no_session_folder(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "cell.toml"
    cfg.write_text(_config({"feed_mm_min": "1e308", "max_feed_mm_min": "1e308"}))
    assert main(["session", "--config", str(cfg), "--out", str(tmp_path / "s"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "max_feed_mm_min`: expected a value ≤ 300000 mm/min" in err
    assert "Numerical result out of range" not in err and "--resume" not in err
    assert not (tmp_path / "s").exists()


def test_a_config_saved_with_a_utf8_bom_loads(tmp_path: Path) -> None:
    cfg = tmp_path / "bom.toml"
    cfg.write_bytes(b"\xef\xbb\xbf" + ideal_sim_text().encode("utf-8"))
    assert load_config(cfg).cell.name == parse_config(ideal_sim_text()).cell.name
    from calib.pnp.config import load_pnp_config

    pnp = tmp_path / "pnp.toml"
    pnp.write_bytes(b"\xef\xbb\xbf" + (ROOT / "configs" / "pnp_sim.toml").read_bytes())
    assert load_pnp_config(pnp) is not None


def test_a_bad_200000_value_array_is_not_echoed_whole() -> None:
    values = ", ".join(["1.0"] * 200_000)
    with pytest.raises(ConfigError) as info:
        parse_config(_config({"x": f"[{values}]"}), path="cell.toml")
    msg = str(info.value)
    assert len(msg) < 400, len(msg)
    assert "`stage.limits.x`: expected [lo, hi] with lo < hi, got [1.0, 1.0" in msg
    assert "… (200000 values)" in msg
    with pytest.raises(ConfigError) as info:
        parse_config(_config({"name": '"' + "x" * 100_000 + '/"'}), path="cell.toml")
    assert len(str(info.value)) < 600


def test_a_cell_configuration_given_to_calib_session_is_named_so(capsys) -> None:
    cfg = ROOT / "configs" / "pnp_sim.toml"
    assert main(["session", "--config", str(cfg), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == (f"calib session: error: {cfg}: this is a cell configuration (it has "
                           f"[slide]): use `calib cell {cfg}`")


@pytest.mark.parametrize("argv, words", [
    (["fit", "sample_data/pairs.csv", "--scale", "0"], "--scale must be a positive finite"),
    (["fit", "sample_data/pairs.csv", "--ransac", "-1"], "--ransac must be positive"),
    (["fit", "sample_data/pairs.csv", "--image-size", "0", "0"], "--image-size must be positive"),
    (["recalibrate", "sample_data", "--workers", "0"], "--workers: expected a number of threads"),
    (["target", "--size-mm", "-5", "--out", "t.png"], "--size-mm must be > 0"),
    (["target", "--dpi", "5", "--out", "t.png"], "--dpi must be an integer"),
])
def test_messages_name_the_flags_as_flags(argv: list[str], words: str, capsys, monkeypatch,
                                          tmp_path: Path) -> None:
    monkeypatch.chdir(ROOT)
    if argv[0] == "target":
        argv = [*argv[:-1], str(tmp_path / "t.png")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert words in err, err
    assert not (tmp_path / "t.png").exists()


def test_skip_reasons_are_words_not_class_names(tmp_path: Path, capsys) -> None:
    import shutil

    folder = Path(shutil.copytree(ROOT / "sample_data", tmp_path / "rec"))
    (folder / "frame_03.png").unlink()
    (folder / "frame_05.png").write_bytes(b"not a png")
    assert main(["recalibrate", str(folder), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    reasons = {s["image"]: s for s in d["skipped"]}
    assert reasons["frame_03.png"]["kind"] == "file not found"
    assert reasons["frame_05.png"]["kind"] == "unreadable"
    for s in d["skipped"]:
        assert not re.match(r"^\w+(Error|Folder|Mark|Size): ", s["reason"]), s["reason"]
    assert main(["recalibrate", str(folder)]) == 0
    assert "ImageReadError" not in capsys.readouterr().out


def test_recalibrate_json_always_says_whether_it_was_accepted(tmp_path: Path,
                                                              capsys) -> None:
    from calib.session import run_session

    res = run_session(fast_config(tmp_path), out=tmp_path / "s", quiet=True)
    assert main(["recalibrate", str(res.folder), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["accepted"] is True and d["failed_checks"] == []
    strict = tmp_path / "strict.toml"
    strict.write_text(re.sub(r"(?m)^max_rms_mm = .*$", "max_rms_mm = 1e-9",
                             fast_config(tmp_path).read_text()))
    assert "max_rms_mm = 1e-9" in strict.read_text()
    assert main(["recalibrate", str(res.folder), "--config", str(strict), "--json"]) == 1
    d = json.loads(capsys.readouterr().out)
    assert d["accepted"] is False and d["failed_checks"]
