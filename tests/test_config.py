"""Cell configuration: loading, validation errors that name file and key, the shipped configs."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from calib.config import (
    Config,
    default_config_path,
    load_config,
    parse_config,
    reference_table,
)
from calib.errors import ConfigError
from tests.simcfg import ideal_sim_text

ROOT = Path(__file__).resolve().parent.parent
SIM = ROOT / "configs" / "sim.toml"

MINIMAL = """
[stage]
port = "/dev/ttyUSB0"
[stage.limits]
x = [0, 300]
y = [0, 200]
[camera]
source = "opencv"
[mark]
size_mm = 5.0
[pattern]
x = [10, 20]
y = [10, 20]
"""


def write(tmp_path: Path, text: str, name: str = "cell.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_default_config_is_the_simulated_cell() -> None:
    cfg = load_config(default_config_path())
    assert isinstance(cfg, Config)
    assert cfg.is_simulated and cfg.camera.source == "sim" and cfg.sim is not None
    # a mild lens, and the grid over the whole field of view (enough points for a lens model)
    lens = cfg.sim.lens_model()
    assert (lens.k1, lens.k2, lens.p1, lens.p2) == (-0.02, 0.004, 1e-4, -1e-4)
    assert 4.0 < lens.displacement_px((cfg.sim.width, cfg.sim.height)) < 8.0
    assert cfg.pattern.x is None and cfg.pattern.y is None and cfg.pattern.start_xy is not None
    assert (cfg.pattern.nx, cfg.pattern.ny) == (7, 7)


def test_packaged_default_config_is_identical_to_configs_sim_toml() -> None:
    packaged = ROOT / "calib" / "configs" / "sim.toml"
    assert packaged.read_bytes() == SIM.read_bytes()


@pytest.mark.parametrize("path", sorted((ROOT / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_is_valid(path: Path) -> None:
    if path.name.startswith("pnp_"):  # a pick-and-place cell (calib cell)
        from calib.pnp.config import load_pnp_config

        cfg = load_pnp_config(path)
    else:
        cfg = load_config(path)
    assert cfg.sha256 and cfg.path == path.resolve()


def test_minimal_config_fills_defaults() -> None:
    cfg = parse_config(MINIMAL, path="cell.toml")
    assert cfg.stage.driver == "grbl" and cfg.stage.baud == 115200
    assert cfg.pattern.nx == 7 and cfg.pattern.frames_per_point == 3
    assert cfg.fit.model == "auto" and cfg.fit.mirror == "auto"
    assert cfg.mount.mode == "fixed_camera"
    assert cfg.stage.limits.x == (0.0, 300.0) and cfg.stage.limits.theta is None
    assert cfg.sim is None


def test_config_hash_changes_with_the_text() -> None:
    a = parse_config(MINIMAL)
    b = parse_config(MINIMAL + "\n[cell]\nname = 'other'\n")
    assert a.sha256 != b.sha256 and len(a.sha256) == 64


@pytest.mark.parametrize(
    ("edit", "key", "expected"),
    [
        (("x = [0, 300]", "x = [0, 300]\nz = [0, 10]"), "stage.limits.z", "unknown key"),
        (('port = "/dev/ttyUSB0"', 'port = "/dev/ttyUSB0"\nbaud = "fast"'), "stage.baud",
         "expected an integer"),
        (("size_mm = 5.0", "size_mm = -1.0"), "mark.size_mm", "> 0"),
        (("[pattern]", "[pattern]\nnx = 1"), "pattern.nx", "≥ 2"),
        (("x = [10, 20]", "x = [20, 10]"), "pattern.x", "lo < hi"),
        (("x = [10, 20]", "x = [10, 400]"), "pattern.x", "inside `stage.limits.x`"),
        (('source = "opencv"', 'source = "webcam"'), "camera.source",
         'one of "sim", "opencv", "folder"'),
        (("[pattern]", "[pattern]\nshuffle = 1"), "pattern.shuffle", "boolean"),
        (("[pattern]", "[pattern]\ntheta_deg = [-30, 0, 30]"), "pattern.theta_deg",
         "stage.limits.theta"),
        (("[mark]", "[fit]\nmodel = 'quadratic'\n[mark]"), "fit.model", "one of"),
        (("[mark]", "[fit]\nmirror = 'yes'\n[mark]"), "fit.mirror", 'one of "auto", true, false'),
        (("[mark]", "[fit]\nmodel = 'rigid_scale'\n[mark]"), "fit.scale", "known λ"),
        (("[mark]", "[stage.x]\n[mark]"), "stage.x", "unknown key"),
        (("size_mm = 5.0\n", ""), "mark.size_mm", "missing required key"),
        (('port = "/dev/ttyUSB0"', 'port = "/dev/ttyUSB0"\nfeed_mm_min = 9000.0'),
         "stage.feed_mm_min", "max_feed_mm_min"),
        # (the simulated camera on a real stage is a rehearsal: it needs the [sim] table)
        (('source = "opencv"', 'source = "sim"'), "sim", "renders the mark from a [sim] table"),
        (('port = "/dev/ttyUSB0"', 'port = "sim://x"'), "camera.source",
         'a simulated stage (stage.port sim://NAME) moves no real mark'),
    ],
)
def test_invalid_value_names_file_key_and_expectation(
    tmp_path: Path, edit: tuple[str, str], key: str, expected: str
) -> None:
    old, new = edit
    assert old in MINIMAL
    path = write(tmp_path, MINIMAL.replace(old, new, 1))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert str(path) in msg
    assert f"`{key}`" in msg
    assert expected in msg


def test_simulated_port_without_sim_table_is_an_error() -> None:
    text = MINIMAL.replace('port = "/dev/ttyUSB0"', 'port = "sim://a"').replace(
        'source = "opencv"', 'source = "sim"'
    )
    with pytest.raises(ConfigError, match=r"`sim`: .*\[sim\] table"):
        parse_config(text, path="c.toml")


def test_toml_syntax_error_names_file_and_line(tmp_path: Path) -> None:
    path = write(tmp_path, MINIMAL + "\n[pattern\n")
    with pytest.raises(ConfigError, match=rf"{re.escape(str(path))}: TOML syntax error: .*line"):
        load_config(path)


@pytest.mark.parametrize("value", ["[" * 100_000 + "]" * 100_000,
                                   "{a = " * 5_000 + "1" + "}" * 5_000])
def test_deeply_nested_toml_is_a_config_error(tmp_path: Path, value: str) -> None:
    path = write(tmp_path, MINIMAL + f"\n[sim.controller]\nx = {value}\n")
    with pytest.raises(ConfigError, match=rf"{re.escape(str(path))}: .*nested too deeply"):
        load_config(path)


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="configuration file not found"):
        load_config(tmp_path / "nope.toml")


def test_missing_required_table_is_named() -> None:
    text = MINIMAL.replace("[mark]\nsize_mm = 5.0\n", "")
    with pytest.raises(ConfigError, match=r"`mark`: missing required table \[mark\]"):
        parse_config(text, path="c.toml")


def test_theta_points_need_three_angles_inside_the_limits() -> None:
    base = MINIMAL.replace("y = [0, 200]", "y = [0, 200]\ntheta = [-90, 90]")
    parse_config(base + "", path="c.toml")
    with pytest.raises(ConfigError, match=r"`pattern.theta_deg`: angles \[120.0\] lie outside"):
        parse_config(base.replace("[pattern]", "[pattern]\ntheta_deg = [0, 30, 120]"))
    with pytest.raises(ConfigError, match="at least 3 different angles"):
        parse_config(base.replace("[pattern]", "[pattern]\ntheta_deg = [0, 30, 30]"))


def test_relative_paths_resolve_against_the_config_file(tmp_path: Path) -> None:
    (tmp_path / "imgs").mkdir()
    text = MINIMAL.replace('source = "opencv"', 'source = "folder"\nfolder = "imgs"')
    cfg = load_config(write(tmp_path, text))
    assert cfg.resolve(cfg.camera.folder) == (tmp_path / "imgs").resolve()
    text = MINIMAL.replace('source = "opencv"', 'source = "folder"\nfolder = "missing"')
    with pytest.raises(ConfigError, match=r"`camera.folder`: folder .*missing does not exist"):
        load_config(write(tmp_path, text, "b.toml"))


def test_reference_table_has_one_row_per_key_and_is_in_the_reference_page() -> None:
    table = reference_table()
    keys = re.findall(r"^\| `([a-z_.]+)` \|", table, flags=re.M)
    assert "stage.limits.x" in keys and "sim.truth.scale" in keys and "pattern.theta_deg" in keys
    assert len(keys) == len(set(keys))
    page = (ROOT / "docs" / "reference" / "config.md").read_text(encoding="utf-8")
    missing = [k for k in keys if f"`{k}`" not in page]
    assert not missing, f"docs/reference/config.md lacks {missing}"


def test_every_key_of_the_sim_config_is_documented() -> None:
    import tomllib

    def walk(d: dict, prefix: str = "") -> list[str]:
        out = []
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict) and key not in ("sim.controller", "sim.faults"):
                out += walk(v, key + ".")
            else:
                out.append(key)
        return out

    keys = set(re.findall(r"^\| `([a-z0-9_.]+)` \|", reference_table(), flags=re.M))
    used = walk(tomllib.loads(SIM.read_text()))
    assert set(used) <= keys


def _sim_with(old: str, new: str) -> str:
    text = ideal_sim_text()  # the explicit area, no lens: the lens tests add their own
    assert old in text
    return text.replace(old, new, 1)


def test_misspelt_sim_fault_is_a_config_error_listing_the_known_fields() -> None:
    text = _sim_with("repeatability_mm = 0.001", "repeatabilty_mm = 0.001")
    with pytest.raises(ConfigError) as info:
        parse_config(text, path="sim.toml")
    msg = str(info.value)
    assert "sim.toml: `sim.faults.repeatabilty_mm`: unknown key in [sim.faults]" in msg
    assert "repeatability_mm" in msg.split("known keys:")[1]


@pytest.mark.parametrize(
    ("value", "key", "expected"),
    [
        ("repeatability_mm = 'x'", "sim.faults.repeatability_mm", "expected a number"),
        ("repeatability_mm = -1.0", "sim.faults.repeatability_mm", ">= 0"),
        ("disconnect_mid_move = 'yes'", "sim.faults.disconnect_mid_move", "boolean"),
        ("drop_byte_rate = 2", "sim.faults.drop_byte_rate", "[0, 1]"),
    ],
)
def test_bad_sim_fault_value_names_the_key(value: str, key: str, expected: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(_sim_with("repeatability_mm = 0.001", value), path="sim.toml")
    assert f"`{key}`" in str(info.value) and expected in str(info.value)


def test_unknown_sim_controller_option_is_a_config_error() -> None:
    text = _sim_with("[sim.controller]", "[sim.controller]\naccel = 500.0")
    with pytest.raises(ConfigError, match=r"`sim.controller.accel`: unknown key .*accel_mm_s2"):
        parse_config(text, path="sim.toml")


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ("x = [102.0, 110.8]", "x = [95.0, 110.8]", "pattern"),  # walks off the left edge
        ("size_mm = 2.0", "size_mm = 20.0", "pattern"),  # larger than the field of view
        ("theta_deg = [-60.0", "theta_xy = [102.0, 101.6]\ntheta_deg = [-60.0",
         "pattern.theta_deg"),  # the mark, off the θ axis, swings out at the field corner
    ],
)
def test_simulated_mark_that_leaves_the_field_of_view_is_refused(old: str, new: str,
                                                                 key: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(_sim_with(old, new), path="sim.toml")
    msg = str(info.value)
    assert f"sim.toml: `{key}`: at stage" in msg and "not inside the simulated 1280×1024" in msg
    assert "the camera sees stage x 99.99..112.91, y 99.77..110.16 mm" in msg


def test_simulated_head_camera_pattern_is_checked_against_the_fixed_mark() -> None:
    text = (ROOT / "configs" / "camera_on_stage.toml").read_text(encoding="utf-8")
    parse_config(text, path="c.toml")
    bad = text.replace("fixed_mark_xy = [150.0, 100.0]", "fixed_mark_xy = [160.0, 100.0]")
    with pytest.raises(ConfigError, match=r"`pattern`: at stage .*the camera sees head x"):
        parse_config(bad, path="c.toml")


@pytest.mark.parametrize(
    ("old", "new", "key", "expected"),
    [
        ('family = "tag36h11"', 'family = "tag99"', "mark.family", "unknown marker family"),
        ('family = "tag36h11"', 'family = "tag36h11"\nbackend = "halcon"', "mark.backend",
         'one of "opencv", "apriltag"'),
        ("id = 3\n", "id = 600\n", "mark.id", "out of range for family tag36h11 (0..586)"),
        ("id = 3\n", "", "mark.id", "simulated camera needs the id"),
    ],
)
def test_mark_the_detector_cannot_find_is_refused_before_anything_moves(
    old: str, new: str, key: str, expected: str
) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(_sim_with(old, new), path="sim.toml")
    assert f"sim.toml: `{key}`: " in str(info.value) and expected in str(info.value)


def test_toml_syntax_error_names_line_and_column(tmp_path: Path) -> None:
    text = MINIMAL.replace("size_mm = 5.0", "size_mm = = 5.0")
    line = text.splitlines().index("size_mm = = 5.0") + 1
    path = write(tmp_path, text)
    with pytest.raises(ConfigError, match=rf"{re.escape(str(path))}: TOML syntax error: "
                                          rf".*\(at line {line}, column 11\)"):
        load_config(path)


@pytest.mark.parametrize(
    ("old", "new", "key", "where"),
    [
        ("[cell]", "colour = 1\n[cell]", "colour", "the top level"),
        ('name = "sim"', 'name = "sim"\nnmae = 1', "cell.nmae", "[cell]"),
        ("home = false", "home = false\nhoming = true", "stage.homing", "[stage]"),
        ("max_feed_mm_min = 6000.0", "max_feed_mm_min = 6000.0\nz = [0, 1]",
         "stage.limits.z", "[stage.limits]"),
        ('id = "sim-1280x1024"', 'id = "sim-1280x1024"\nfps = 30', "camera.fps", "[camera]"),
        ("size_mm = 2.0", "size_mm = 2.0\nsize = 2.0", "mark.size", "[mark]"),
        ('mode = "fixed_camera"', 'mode = "fixed_camera"\nflip = true', "mount.flip", "[mount]"),
        ("nx = 5", "nx = 5\nn = 5", "pattern.n", "[pattern]"),
        ('model = "auto"', 'model = "auto"\nloss = "huber"', "fit.loss", "[fit]"),
        ("max_rms_mm = 0.005", "max_rms_mm = 0.005\nrms = 1", "tolerances.rms",
         "[tolerances]"),
        ('folder = "runs"', 'folder = "runs"\nformat = "json"', "output.format", "[output]"),
        ("seed = 0\nwidth", "seed = 0\nnoise = 1\nwidth", "sim.noise", "[sim]"),
        ("mirrored = true", "mirrored = true\nskew = 0", "sim.truth.skew", "[sim.truth]"),
    ],
)
def test_unknown_key_at_every_level_is_named_with_its_table(old: str, new: str, key: str,
                                                            where: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(_sim_with(old, new), path="sim.toml")
    assert f"sim.toml: `{key}`: unknown key in {where} (known keys: " in str(info.value)


@pytest.mark.parametrize("name", ["a/b", "", "..", "c:1"])
def test_cell_name_that_cannot_name_a_session_folder_is_refused(name: str) -> None:
    with pytest.raises(ConfigError, match=r"sim.toml: `cell.name`: expected a non-empty name"):
        parse_config(_sim_with('name = "sim"', f'name = "{name}"'), path="sim.toml")


# --- the simulated lens ----------------------------------------------------------
LENS = "[sim.lens]\nk1 = -0.08\nk2 = 0.02\np1 = 0.0004\np2 = -0.0003\n"


def _with_lens(lens: str = LENS, *edits: tuple[str, str]) -> str:
    text = _sim_with("[sim.controller]", lens + "\n[sim.controller]")
    for old, new in edits:
        assert old in text
        text = text.replace(old, new, 1)
    return text


def test_sim_lens_block_gives_opencvs_model_with_nominal_defaults() -> None:
    cfg = parse_config(_with_lens(), path="sim.toml")
    lens = cfg.sim.lens_model()
    assert (lens.fx, lens.fy, lens.cx, lens.cy) == (1280.0, 1280.0, 639.5, 511.5)
    assert (lens.k1, lens.k2, lens.p1, lens.p2, lens.k3) == (-0.08, 0.02, 4e-4, -3e-4, 0.0)
    cfg = parse_config(_with_lens(LENS + "focal_px = 1500.0\ncx = 650.0\ncy = 500.0\n"),
                       path="sim.toml")
    lens = cfg.sim.lens_model()
    assert (lens.fx, lens.cx, lens.cy) == (1500.0, 650.0, 500.0)
    assert parse_config(ideal_sim_text(), path="sim.toml").sim.lens_model() is None


def test_radial_k1_still_works_as_the_one_coefficient_lens() -> None:
    import math

    cfg = parse_config(_sim_with("supersample = 2", "supersample = 2\nradial_k1 = 0.02"),
                       path="sim.toml")
    lens = cfg.sim.lens_model()
    assert lens.k1 == 0.02 and lens.fx == pytest.approx(math.hypot(1280, 1024) / 2)


def test_sim_lens_and_radial_k1_together_are_refused() -> None:
    text = _with_lens(LENS, ("supersample = 2", "supersample = 2\nradial_k1 = 0.02"))
    with pytest.raises(ConfigError, match=r"`sim.radial_k1`: give the lens either as "
                                          r"\[sim.lens\].*not both"):
        parse_config(text, path="sim.toml")


@pytest.mark.parametrize(
    ("lens", "key", "expected"),
    [
        ("[sim.lens]\nk1 = 'a'\n", "sim.lens.k1", "expected a number"),
        ("[sim.lens]\np1 = 0.5\n", "sim.lens.p1", "≤ 0.05"),
        ("[sim.lens]\nfocal_px = 0.0\n", "sim.lens.focal_px", "> 0 px"),
        ("[sim.lens]\nk4 = 0.1\n", "sim.lens.k4", "unknown key in [sim.lens]"),
        ("[sim.lens]\nk1 = -0.9\n", "sim.lens", "folds back on itself"),
    ],
)
def test_bad_sim_lens_names_the_key(lens: str, key: str, expected: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(_with_lens(lens), path="sim.toml")
    assert f"sim.toml: `{key}`" in str(info.value) and expected in str(info.value)


def test_field_of_view_check_sees_the_mark_through_the_lens() -> None:
    # pincushion pushes the field corners outward: a pattern that fits the ideal image
    # takes the mark out of the raw one
    edge = ("x = [102.0, 110.8]", "x = [101.55, 110.8]")
    parse_config(_sim_with(*edge), path="sim.toml")
    with pytest.raises(ConfigError, match="not inside the simulated 1280×1024"):
        parse_config(_with_lens("[sim.lens]\nk1 = 0.1\n", edge), path="sim.toml")
    # barrel pulls them in: the same mark fits
    parse_config(_with_lens("[sim.lens]\nk1 = -0.1\n", edge), path="sim.toml")
