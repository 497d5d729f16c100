"""Settling by sight: capture until the mark is stable, with a cap and the fixed settle as
the fallback (frame counts, never timings)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib.camera import SimCamera
from calib.observe import DetectSettings
from calib.settle import SettleBySight, mark_locator
from calib.transform import Transform2D

TRUTH = Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="pixel",
                                 scale=0.02, mirrored=True)


class Stage:
    """Where the mark is at the n-th frame: ringing of amplitude ``a`` (mm) decaying by
    ``decay`` per frame (the camera's frames are the clock)."""

    def __init__(self, a: float = 0.0, decay: float = 0.5) -> None:
        self.a, self.decay, self.n = a, decay, 0

    def __call__(self) -> tuple[float, float, float]:
        off = self.a * self.decay ** self.n * math.cos(2.5 * self.n)
        self.n += 1
        return (106.4 + off, 104.9, 0.0)


def _camera(stage: Stage) -> SimCamera:
    cam = SimCamera(stage, truth=TRUTH, mode="fixed_camera", family="tag36h11", tag_id=3,
                    size_mm=2.0, size_wh=(640, 512), mark_offset=(0.8, 0.5),
                    mark_theta_deg=7.0,
                    render_options={"blur_sigma": 1.2, "noise_sigma": 2.0, "supersample": 2})
    cam.open()
    return cam


def _sight(cap_s: float = 60.0) -> SettleBySight:
    return SettleBySight(mark_locator(DetectSettings("tag36h11", 3, "opencv", None)),
                         cap_s=cap_s, fallback_s=0.0)


def test_a_well_damped_stage_is_measured_after_the_fewest_frames() -> None:
    images, info = _sight().capture(_camera(Stage()), 3, tag=0)
    assert info["how"] == "sight" and info["frames"] == 3 and len(images) == 3
    assert info["s"] >= 0.0


def test_a_ringing_stage_is_watched_until_it_stops_and_measured_after() -> None:
    stage = Stage(a=0.05, decay=0.5)  # 50 µm (2.5 px), halving every frame
    images, info = _sight().capture(_camera(stage), 3, tag=0)
    assert info["how"] == "sight" and info["frames"] > 3 and len(images) == 3
    # the measuring frames are the last ones: the ringing there is below the threshold
    # (0.02 px at least: the stage moved under 0.4 µm between them)
    last = 0.05 * 0.5 ** (stage.n - 3)
    assert last < 0.001


def test_frames_of_one_point_captured_apart_have_their_own_noise() -> None:
    cam = _camera(Stage())
    a, b = cam.capture(1, tag=5)[0], cam.capture(1, tag=5)[0]
    assert not np.array_equal(a, b)


def test_a_stage_that_never_settles_falls_back_to_the_fixed_settle_at_the_cap() -> None:
    stage = Stage(a=0.05, decay=1.0)  # rings for ever
    sight = _sight(cap_s=1e-9)  # (passed once the 3 frames stability needs are looked at)
    images, info = sight.capture(_camera(stage), 3, tag=0)
    assert info["how"] == "fallback" and len(images) == 3
    assert info["frames"] == 3 + 3  # three frames looked at, then a fresh capture


@pytest.mark.parametrize("consecutive", [1, 3])
def test_more_consecutive_steps_need_more_frames(consecutive: int) -> None:
    sight = SettleBySight(mark_locator(DetectSettings("tag36h11", 3, "opencv", None)),
                          cap_s=60.0, fallback_s=0.0, consecutive=consecutive)
    _, info = sight.capture(_camera(Stage()), 3, tag=0)
    assert info["frames"] == max(consecutive + 1, 3)


def test_a_session_settles_by_sight_and_records_each_point_s_wait(tmp_path) -> None:
    from calib.recording import Recording
    from calib.session import run_session
    from tests.test_session import write_config

    res = run_session(write_config(tmp_path), out=tmp_path / "s", quiet=True)
    assert res.solution.data["accepted"]
    settles = [r.settle for r in Recording.open(tmp_path / "s").records.values()]
    assert all(s["how"] == "sight" and s["frames"] >= 2 for s in settles), settles
    # no fixed settle in the account: the waits by sight instead
    assert res.timing["settle_s"] == pytest.approx(sum(s["s"] for s in settles))
    fixed = run_session(write_config(tmp_path, "fixed.toml", **{"motion.settle": '"fixed"'}),
                        out=tmp_path / "f", quiet=True)
    settles = [r.settle for r in Recording.open(tmp_path / "f").records.values()]
    assert {s["how"] for s in settles} == {"fixed"}
    assert all(s["frames"] == 2 for s in settles)  # (FAST: 2 frames per point)
    assert fixed.timing["sight_points"] == 0 and res.timing["sight_points"] == len(settles)


@pytest.mark.slow
def test_the_live_running_rms_of_a_lens_cell_is_the_final_residual_s(tmp_path) -> None:
    from calib.session import run_session
    from tests.simcfg import sim_text
    from tests.test_session import config_text

    cfg = tmp_path / "sim.toml"
    cfg.write_text(config_text(sim_text(), **{"sim.time_scale": "0.01"}))
    seen: list[float] = []
    res = run_session(cfg, out=tmp_path / "s", quiet=True,
                      on_point=lambda ev: seen.append(ev.running_rms_mm)
                      if ev.running_rms_mm is not None else None)
    final = res.solution.result.rms
    # a lens model (the tilted camera of configs/sim.toml: over a homography, "lens")
    assert res.solution.data["model"] in ("lens", "lens_k3", "lens_similarity",
                                          "lens_similarity_k3")
    # a plane fit of these points would say ~3x more (the lens as residual)
    assert abs(seen[-1] - final) < 0.25 * final, (seen[-1], final)
