"""Heights in `calib session`: two rendered sessions (the mark on the plate, then on a spacer)
and `calib heights` give the perspective camera; its map at a third height is right within
its σ, and a height far from the measured ones is flagged, through calib.load too.

The simulated camera of configs/sim.toml is a perspective camera ([sim.camera]: 60 mm,
tilted 0.5° about X and 0.3° about Y); `mark.height_mm` is the mark's plane (a spacer's
thickness), recorded in calibration.json where `calib heights` reads it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import calib
from calib.cli import main
from calib.config import load_config
from calib.errors import ConfigError
from calib.rig import truth_pinhole, truth_transform
from calib.session import run_session
from tests.test_session import config_text

# the session's machinery on the explicit area (no lens: the heights are the point), no θ
# points and no backlash points, 4×4: two sessions of a few seconds each
EDITS = {"sim.time_scale": "0.01", "pattern.nx": "4", "pattern.ny": "4",
         "pattern.frames_per_point": "2", "pattern.theta_deg": "[]",
         "motion.backlash_points": "0"}


def _session(tmp: Path, name: str, height: float) -> tuple[Path, Path]:
    from tests.simcfg import ideal_sim_text

    cfg = tmp / f"{name}.toml"
    cfg.write_text(config_text(ideal_sim_text(), **EDITS, **{"mark.height_mm": f"{height}"}))
    res = run_session(cfg, out=tmp / name, quiet=True)
    return cfg, res.calibration_path


@pytest.fixture(scope="module")
def two_heights(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("heights")
    bed_cfg, bed = _session(tmp, "bed", 0.0)
    _, spacer = _session(tmp, "spacer", 1.6)
    out = tmp / "cal.json"
    # the heights come from the files (mark.height_mm): no --z needed
    assert main(["heights", str(bed), str(spacer), "--out", str(out)]) == 0
    return {"bed": bed, "spacer": spacer, "cal": out, "cfg": bed_cfg, "tmp": tmp}


@pytest.mark.slow
def test_two_rendered_sessions_give_the_map_at_a_third_height_within_its_sigma(
        two_heights: dict[str, Path]) -> None:
    cfg = load_config(two_heights["cfg"])
    cal = calib.load(two_heights["cal"])
    hm = cal.height_model
    assert hm is not None and hm.heights == [0.0, 1.6]
    true_cam = truth_pinhole(cfg)
    s = hm.summary()
    assert s["working_distance_mm"] == pytest.approx(60.0, rel=0.05)
    # the tilt is measured: the stage carried the mark to both heights (the same frame)
    assert s["tilt_x_deg"] == pytest.approx(true_cam.tilt_deg()[0], abs=0.15)
    assert s["tilt_y_deg"] == pytest.approx(true_cam.tilt_deg()[1], abs=0.15)
    u, v = np.meshgrid(np.linspace(100, 1180, 7), np.linspace(100, 920, 5))
    uv = np.column_stack([u.ravel(), v.ravel()])
    for z in (3.2, 0.8):
        loc = cal.pixel_to_stage(uv, z=z, with_sigma=True)
        true = truth_transform(cfg, commanded=True, z=z).apply(uv)
        err = np.linalg.norm(loc.xy - true, axis=1)
        assert np.all(err < 4.0 * loc.sigma_mm), (z, err.max(), loc.sigma_mm.max())
        assert not loc.extrapolated[17]  # the image centre, inside the heights' reach
    # the bed's 2D map at 3.2 mm is ~5 % of a field off in scale: far beyond the model's error
    flat = np.linalg.norm(calib.load(two_heights["bed"]).pixel_to_stage(uv)
                          - truth_transform(cfg, commanded=True, z=3.2).apply(uv), axis=1)
    assert flat.max() > 0.1 and flat.max() > 20 * err.max()


@pytest.mark.slow
def test_a_height_far_from_the_measured_ones_is_flagged_through_load_and_the_report(
        two_heights: dict[str, Path]) -> None:
    cal = calib.load(two_heights["cal"])  # the script API (docs/api.md)
    uv = [[640.0, 512.0]]
    near = cal.pixel_to_stage(uv, z=2.0, with_sigma=True)
    far = cal.pixel_to_stage(uv, z=20.0, with_sigma=True)
    assert not near.extrapolated[0] and far.extrapolated[0]  # flagged, not refused
    assert far.sigma_mm[0] > 3 * near.sigma_mm[0]
    one = cal.pixel_to_stage([640.0, 512.0], z=20.0, with_sigma=True)
    assert bool(one.extrapolated) and np.shape(one.xy) == (2,)
    html = two_heights["tmp"] / "r.html"
    assert main(["report", str(two_heights["cal"]), "--out", str(html)]) == 0
    text = html.read_text()
    assert "id='heights'" in text and 'id="fig-heights"' in text and "0, 1.6 mm" in text


@pytest.mark.slow
def test_calib_heights_names_missing_or_contradicting_heights(
        two_heights: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    bed, spacer, tmp = two_heights["bed"], two_heights["spacer"], two_heights["tmp"]
    # two bed-height files record no height: the planes would coincide
    assert main(["heights", str(bed), str(bed), "--out", str(tmp / "x.json")]) == 2
    assert "--z: give the mark's height in each calibration" in capsys.readouterr().err
    assert main(["heights", str(bed), str(spacer), "--z", "0", "2", "--out",
                 str(tmp / "y.json")]) == 0
    assert "records mark.height_mm = 1.6 mm: using 2" in capsys.readouterr().err
    assert not (tmp / "x.json").exists()


def test_the_perspective_session_camera_is_checked_at_load(tmp_path: Path) -> None:
    from calib.config import parse_config
    from tests.simcfg import ideal_sim_text

    base = ideal_sim_text()
    assert "[sim.camera]" in base
    for edit, key in ((("sim.camera.tilt_deg", "[12.0, 0.0]"),), "sim.camera.tilt_deg"), \
                     ((("mark.height_mm", "55.0"),), "mark.height_mm"), \
                     ((("sim.truth.scale_y", "0.0101"),), "sim.truth.scale_y"):
        with pytest.raises(ConfigError, match=rf"`{key}`"):
            parse_config(config_text(base, **dict(edit)), path="c.toml")
    no_distance = base.replace("working_distance_mm = 60.0\n", "")
    with pytest.raises(ConfigError, match=r"`sim.camera.tilt_deg`: a tilt needs a perspective"):
        parse_config(no_distance, path="c.toml")
    # the perspective camera sees a plane 1.6 mm higher 1.6/60 larger
    cfg = parse_config(base)
    s0 = truth_transform(cfg, z=0.0).apply([[639.5, 511.5], [739.5, 511.5]])
    s1 = truth_transform(cfg, z=1.6).apply([[639.5, 511.5], [739.5, 511.5]])
    ratio = np.linalg.norm(s0[1] - s0[0]) / np.linalg.norm(s1[1] - s1[0])
    assert ratio == pytest.approx(60.0 / 58.4, rel=1e-3)
