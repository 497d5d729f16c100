"""Rehearsal on the real machine (issue 10, item 8): the simulated camera with a real stage.

A real stage is represented by the simulator served on a pseudo-terminal: the session
sees a device path, not ``sim://``, so it drives it as a real controller (no simulator
object, no simulated time) and renders the mark where the stage reports it is.
"""

from __future__ import annotations

import io
import json
import re
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

import calib
import drivers.sim as dsim
from calib.config import load_config
from calib.errors import ConfigError
from calib.rig import truth_transform
from calib.session import run_session
from tests.simcfg import ideal_sim_text

ROOT = Path(__file__).resolve().parent.parent


def rehearsal_config(tmp_path: Path, port: str, **edits: str) -> Path:
    text = ideal_sim_text()  # the explicit area: a rehearsal has no field search
    edits = {"port": f'"{port}"', "settle_s": "0.0", "nx": "3", "ny": "3",
             "frames_per_point": "1", "theta_deg": "[-40.0, 0.0, 40.0]",
             "exposure_ms": "1.0", "repeatability_mm": "0.0", **edits}
    for key, value in edits.items():
        text, n = re.subn(rf"(?m)^{key}\s*=.*$", f"{key} = {value}", text, count=1)
        assert n == 1, key
    p = tmp_path / "rehearsal.toml"
    p.write_text(text)
    return p


@pytest.fixture
def real_stage() -> dsim.PtyServer:
    sim = dsim.SimController(time_scale=1.0, homing=False, axes="XYZA",
                             travel={"X": (0, 300), "Y": (0, 200), "A": (-180, 180)})
    with dsim.PtyServer(sim) as server:
        yield server


def test_a_session_rehearses_on_a_real_stage_with_the_simulated_camera(
    tmp_path: Path, real_stage: dsim.PtyServer
) -> None:
    cfg = rehearsal_config(tmp_path, real_stage.path)
    assert not load_config(cfg).is_simulated
    buf = io.StringIO()
    res = run_session(cfg, out=tmp_path / "s", console=Console(file=buf, width=200))
    out = buf.getvalue()
    assert "nan" not in out
    assert re.search(r"acquisition \d+\.\d+ s for motion \d+\.\d+ s \(predicted\) \+ settle "
                     r"0\.00 s \+ exposure \d\.\d+ s \(ratio \d\.\d+\)", out), out
    # the motion time of a real stage is the driver's prediction from the controller's
    # rates: the simulator behind the pty, which moves by the same trapezoids, agrees
    t = res.timing
    assert t["motion_predicted"] == 1.0
    assert t["motion_s"] == pytest.approx(real_stage.controller.motion_time_s, rel=0.01)
    # rendered where the stage reported it was: the fit finds the configured truth (a
    # perspective camera: [sim.truth] holds at the image centre)
    data = json.loads(res.calibration_path.read_text())
    near_centre = [[639.5, 511.5], [839.5, 511.5], [639.5, 711.5]]
    np.testing.assert_allclose(calib.load(res.calibration_path, allow_rehearsal=True)
                               .pixel_to_stage(near_centre),
                               truth_transform(load_config(cfg)).apply(near_centre), atol=0.002)
    assert data["mirrored"]
    moves = [line for line in real_stage.controller.received_lines if line.startswith("G1")]
    assert len(moves) >= 9 + 3


def test_a_simulated_stage_still_needs_the_simulated_camera(tmp_path: Path) -> None:
    cfg = rehearsal_config(tmp_path, "sim://cell", source='"opencv"')
    with pytest.raises(ConfigError, match=r"camera.source.*simulated stage .*expected "
                                          r"camera.source = \"sim\""):
        load_config(cfg)
