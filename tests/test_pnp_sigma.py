"""Every link of the pick-and-place cell has an honest 1σ, its correlations included.

(The error / 1σ of every link over 400 synthetic cells: tests/test_pnp_solve.py.) Here:

* synthetic observations (``pnp_synth``, with more θ and tip angles) as a function of
  their 300 noise terms: the covariance the solver predicts (its mean over seeds, since
  each solve estimates the noise from its residuals) against the covariance its errors
  truly have, from the solver's exact sensitivity to every noise term. No Monte Carlo
  scatter in the reference: a σ off by 10 %, or a lost correlation, is seen;
* (slow) the rendered simulated cell, ``calib cell`` end to end over 60 seeds: error / 1σ
  RMS within 0.75-1.33 for every link.

The bottom camera's scale looked 1.6σ off over 9 simulated cells because every cell drew the
same stage errors (``sim.faults.seed`` did not follow ``sim.seed``): one draw, +2.7σ. With
each cell's own stage errors it is 1.06σ RMS over 60 (and every link 0.92-1.27).
"""

from __future__ import annotations

import numpy as np
import pytest
from pnp_synth import Replay, observe, truth_links

from calib.pnp.geometry import LINK_NAMES
from calib.pnp.solve import solve_cell

PICK_OFFSET = (0.12, -0.2)
#: The tight check's cell: more θ and tip angles than the default (21 and 44 degrees of
#: freedom in the circle and tip fits), so that the σ each solve estimates from its residuals
#: averages to within ~1.5 % over 100 seeds.
DENSE = {"theta_deg": tuple(range(-165, 180, 30)), "tip_deg": tuple(range(0, 360, 15))}


def _rms_table(z: np.ndarray) -> dict[str, float]:
    return {n: round(float(v), 3) for n, v in zip(LINK_NAMES, np.sqrt(np.mean(z**2, axis=0)),
                                                  strict=True)}


def _n_draws(truth) -> int:
    r = Replay(np.zeros(10_000))
    observe(truth, rng=r, pick_offset=PICK_OFFSET, **DENSE)
    return r.used


def _solve(truth, z):
    obs = observe(truth, rng=Replay(z), pick_offset=PICK_OFFSET, **DENSE)[0]
    # the similarity the synthetic cell is (auto would add a keystone where a noise draw
    # suggests one, and change the link vector under the finite differences)
    return solve_cell(obs, ransac_mm=None, model="similarity")


def test_the_predicted_covariance_of_every_link_is_the_true_one():
    truth = truth_links()
    n = _n_draws(truth)
    # the true covariance: the estimator's sensitivity to each standard-normal noise term,
    # about a noisy point (about the noise-free one a perturbed θ point is an outlier)
    z0 = np.random.default_rng(7).normal(size=n)
    f0 = _solve(truth, z0).links.values
    h = 0.05
    sens = np.empty((len(LINK_NAMES), n))
    for i in range(n):
        z = z0.copy()
        z[i] += h
        sens[:, i] = (_solve(truth, z).links.values - f0) / h
    true_cov = sens @ sens.T
    # the predicted covariance, averaged over seeds (each solve's σ comes from its residuals)
    pred = np.mean([_solve(truth, np.random.default_rng(1000 + s).normal(size=n)).links.cov
                    for s in range(100)], axis=0)
    ratio = np.sqrt(np.diag(pred) / np.diag(true_cov))
    assert np.all(np.abs(ratio - 1) < 0.05), dict(zip(LINK_NAMES, ratio.round(3), strict=True))

    def corr(c):
        d = np.sqrt(np.diag(c))
        return c / np.outer(d, d)

    gap = np.abs(corr(pred) - corr(true_cov))
    worst = np.unravel_index(np.argmax(gap), gap.shape)
    assert gap.max() < 0.05, (LINK_NAMES[worst[0]], LINK_NAMES[worst[1]], gap.max())
    # the check sees what it is for: the same with one noise term's share 10 % off
    wrong = sens.copy()
    wrong[:, :32] *= 1.1  # the head camera's stage positions
    assert np.any(np.abs(np.sqrt(np.diag(pred) / np.diag(wrong @ wrong.T)) - 1) > 0.05)


def _cfg_text(seed: int, *, frames: int = 1, slide: bool = True) -> str:
    """configs/pnp_sim.toml fast (time_scale 0.002), without its lenses, seeded, one frame a
    point, the slide placed anew within ±0.3 mm (so that the detector's position-dependent
    error is not one pattern shared by every cell, as it is not over real calibrations).
    Its cameras are tilted as shipped (head 0.7°, bottom 0.5°) and its grids cover the
    whole field, as shipped: there the fit sees each camera's keystone (a 6 × 4 / 5 × 4 mm
    grid does not, and a 0.5° tilt biases the bottom camera's scale by 2σ RMS)."""
    from calib.pnp.config import default_pnp_config_path

    text = default_pnp_config_path().read_text(encoding="utf-8")
    dx, dy = np.random.default_rng(seed).uniform(-0.3, 0.3, 2) if slide else (0.0, 0.0)
    for old, new in (("time_scale = 0.02", "time_scale = 0.002"),
                     # the cell without lenses (the lenses' σ: test_pnp_solve)
                     ("lens = { k1 = -0.05 } ", "#"), ("lens = { k1 = 0.03 } ", "#"),
                     ("\nseed = 0\n", f"\nseed = {seed}\n"),
                     ("frames_per_point = 2", f"frames_per_point = {frames}"),
                     ("xy = [61.0, 49.3]", f"xy = [{61.0 + dx:.4f}, {49.3 + dy:.4f}]")):
        assert old in text, old
        text = text.replace(old, new)
    return text


def test_sim_seed_seeds_the_stage_repeatability_too(tmp_path):
    """Cells with other ``sim.seed`` draw other stage errors (they drew the same ones, and
    9 cells looked like one: the bottom camera's scale off by +2.4..+3.4σ in each); an
    explicit ``sim.faults.seed`` still wins."""
    from calib.pnp.config import parse_pnp_config
    from calib.pnp.simcell import open_sim_cell

    def errors(text: str) -> np.ndarray:
        path = tmp_path / "cell.toml"
        for fault in ("\nbacklash_", "\nsettle_amplitude_mm"):  # (the repeatability alone)
            text = text.replace(fault, "\n# " + fault[1:])
        path.write_text(text, encoding="utf-8")
        out = []
        with open_sim_cell(parse_pnp_config(text, path=path)) as cell:
            for x in (60.0, 62.0, 64.0):  # (both axes move: each draws a new error)
                cell.stage.move_to(x, x - 10.0, 0.0)
                out.append(np.subtract(cell.true_position()[:2], (x, x - 10.0)))
        return np.array(out)

    one, two = _cfg_text(1, slide=False), _cfg_text(2, slide=False)
    e1, e2 = errors(one), errors(two)
    assert np.all(np.abs(e1) < 0.01) and np.max(np.abs(e1 - e2)) > 1e-4
    np.testing.assert_array_equal(errors(one), e1)
    base = "\n[sim.faults]"
    fixed = base + "\nseed = 5"
    np.testing.assert_array_equal(errors(one.replace(base, fixed)),
                                  errors(two.replace(base, fixed)))


@pytest.mark.slow
def test_every_link_of_the_rendered_cell_has_an_honest_sigma_over_60_cells(tmp_path,
                                                                          monkeypatch):
    """``calib cell`` end to end on 60 simulated cells (seeds 0-59: image noise and stage
    repeatability; the slide placed anew), both cameras tilted (head 0.7°, bottom 0.5°:
    each camera's keystone fitted where its data need it): error / 1σ RMS within
    0.75-1.33 for every link. 60 cells, not 20: over 24 the RMS of an honest σ scatters by
    ±0.15, and seeds 0-23 of the stage's generator happen to turn the head camera by 1.4σ
    RMS."""
    import json

    import calib.report.cell
    from calib.cli import main

    # the report is not what this test is about, and a third of each run's time
    monkeypatch.setattr(calib.report.cell, "write_cell_report", lambda *a, **k: None)
    z, models = [], []
    for seed in range(60):
        path = tmp_path / f"cell{seed}.toml"
        path.write_text(_cfg_text(seed), encoding="utf-8")
        run = tmp_path / f"run{seed}"
        assert main(["cell", "--config", str(path), "--out", str(run), "--quiet"]) == 0
        d = json.loads((run / "cell_calibration.json").read_text())
        z.append([d["truth"]["error_sigma"][n] for n in LINK_NAMES])
        models.append(d["steps"]["up"]["model"])
    rms = _rms_table(np.array(z))
    assert all(0.75 <= v <= 1.33 for v in rms.values()), rms
    assert models.count("keystone") >= 55, models  # the bottom camera's 0.5° tilt is seen
