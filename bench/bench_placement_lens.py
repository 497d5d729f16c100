"""Benchmark: placement accuracy of the cell with a lens on both cameras, each link's worth.

(bench_placement.py is the same loop over heights: parts of several thicknesses.)

Each run: `calib cell` on the simulated cell (configs/pnp_sim.toml: a lens on both
cameras, k1 = -0.05 on the head camera, +0.03 on the bottom one; 1 µm stage
repeatability, rendered cameras), then N parts at random poses on the bed: located by
the head camera, picked with a random error (up to 0.3 mm and 5°), measured on the
nozzle by the bottom camera, placed at a random target pose; the placed pose comes from
the simulator's truth. Rows, each a calibration of the same cell (same seeds):

``lens fitted (ours)``
    the default: whole-field grids, a lens fitted per camera (auto), re-measured;
``lens ignored``
    the same whole-field grids fitted with a similarity (``fit.model = "similarity"``);
``centre grid, no lens``
    the obvious alternative, and what ``calib cell`` did before: a similarity over
    fixed grids in the centre of the images (6 x 4 / 5 x 4 mm), the lens ignored;
``lens known``
    the lenses given (calibrated beforehand: marks measured through them), centre grids;
``no lens on the cell``
    the cell without distortion, our default run (the reference).
Then the same loop with each link of ours left at its nominal value (no calibration of
that link). Runs differ in the image noise, stage repeatability and part seeds; the
table shows the median over the runs and the spread [min, max].

Columns: position error RMS and max over the parts (µm), the RMS position error the
calibration's covariance predicts (µm) and the ratio measured/predicted, the angle
error RMS and max and its prediction (degrees), and the pick error (where the tip
landed against where nozzle_over meant it to, µm).
Targets (ours, default repeatability 1 µm): RMS ≤ 5 µm, max ≤ 15 µm,
measured/predicted within [1/1.5, 1.5].

Usage: python bench/bench_placement_lens.py [--runs 5] [--parts 50]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from bench_placement import fmt, print_table  # (run as python bench/...: bench/ on the path)

from calib.pnp.config import parse_pnp_config
from calib.pnp.ops import CellCalibration
from calib.pnp.procedure import run_cell
from calib.pnp.simplace import NOMINAL_LINKS, nominal_calibration, run_placements

ROOT = Path(__file__).resolve().parent.parent

OURS = "lens fitted (ours)"
#: Calibrated rows: name -> edits of the configuration text (old -> new).
VARIANTS: dict[str, dict[str, str]] = {
    OURS: {},
    "lens ignored": {"ransac_mm = 0.05": 'ransac_mm = 0.05\nmodel = "similarity"'},
    "centre grid, no lens": {
        "ransac_mm = 0.05": 'ransac_mm = 0.05\nmodel = "similarity"',
        "down_n = 4 ": "down_span_mm = [6.0, 4.0]\nup_span_mm = [5.0, 4.0]\ndown_n = 4 "},
    "lens known": {
        "down_n = 4 ": "down_span_mm = [6.0, 4.0]\nup_span_mm = [5.0, 4.0]\ndown_n = 4 ",
        "[head_camera]\n": "[head_camera]\nlens = { k1 = -0.05 }\n",
        "[bottom_camera]\n": "[bottom_camera]\nlens = { k1 = 0.03 }\n"},
    "no lens on the cell": {"lens = { k1 = -0.05 } ": "#", "lens = { k1 = 0.03 } ": "#"},
}
ROWS = (*VARIANTS, *(f"{link} nominal" for link in NOMINAL_LINKS))


def config_text(seed: int, time_scale: float) -> str:
    text = (ROOT / "configs" / "pnp_sim.toml").read_text(encoding="utf-8")
    text = text.replace("time_scale = 0.02", f"time_scale = {time_scale}", 1)
    text = text.replace("\nseed = 0\n", f"\nseed = {seed}\n", 1)
    return text.replace("\n[sim.faults]", f"\n[sim.faults]\nseed = {seed}", 1)


def variant(text: str, edits: dict[str, str]) -> str:
    for old, new in edits.items():
        if old not in text:
            raise SystemExit(f"bench_placement: configs/pnp_sim.toml has no {old!r} to edit")
        text = text.replace(old, new, 1)
    return text


def one_run(seed: int, n_parts: int, time_scale: float) -> dict[str, dict[str, float]]:
    with tempfile.TemporaryDirectory() as tmp:
        base = config_text(seed, time_scale)
        out: dict[str, dict[str, float]] = {}
        cals: dict[str, tuple[object, CellCalibration]] = {}
        for k, (row, edits) in enumerate(VARIANTS.items()):
            path = Path(tmp) / f"v{k}.toml"
            text = variant(base, edits)
            path.write_text(text, encoding="utf-8")
            cfg = parse_pnp_config(text, path=path)
            t0 = time.perf_counter()
            res = run_cell(cfg, out=Path(tmp) / f"run{k}", quiet=True)
            cal = CellCalibration.load(res.calibration_path)
            cals[row] = (cfg, cal)
            s = run_placements(cfg, cal, n_parts=n_parts, seed=1000 + seed).summary()
            s["ratio"] = s["rms_um"] / s["pred_um"]
            s["cell_s"] = time.perf_counter() - t0
            out[row] = s
            if row == OURS:
                out["_loops"] = {lp["name"]: lp["norm_mm"] * 1000
                                 for lp in res.data["loop_closures"]}
                out["_lens_px"] = {c: v["max_px"]
                                   for c, v in res.data["truth"]["lenses"].items()}
        cfg, cal = cals[OURS]
        for link in NOMINAL_LINKS:
            s = run_placements(cfg, nominal_calibration(cal, cfg, link), n_parts=n_parts,
                               seed=1000 + seed).summary()
            s["ratio"] = s["rms_um"] / s["pred_um"]
            out[f"{link} nominal"] = s
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--parts", type=int, default=50)
    ap.add_argument("--time-scale", type=float, default=0.002)
    args = ap.parse_args()
    t0 = time.perf_counter()
    runs = [one_run(seed, args.parts, args.time_scale) for seed in range(args.runs)]
    print(f"{args.runs} runs x {args.parts} parts, pick error <= 0.3 mm / 5 deg, stage "
          f"repeatability 1 um (median [min, max] over the runs; {time.perf_counter() - t0:.0f} s)")
    print_table(runs, ROWS, "calibration", 30)
    loops = {k: [r["_loops"][k] for r in runs] for k in runs[0]["_loops"]}
    print("loop closures, ours (um): " + ", ".join(f"{k} {fmt(v, 2)}" for k, v in loops.items()))
    lens = {k: [r["_lens_px"][k] for r in runs] for k in runs[0]["_lens_px"]}
    print("fitted lens vs the true one, largest difference over the image (px): "
          + ", ".join(f"{k} {fmt(v, 3)}" for k, v in lens.items()))
    print("calib cell + placements, s per run: " + ", ".join(
        f"{row} {fmt([r[row]['cell_s'] for r in runs], 0)}" for row in VARIANTS))
    cal = [r[OURS] for r in runs]
    ok = (statistics.median(c["rms_um"] for c in cal) <= 5.0
          and statistics.median(c["max_um"] for c in cal) <= 15.0
          and 1 / 1.5 <= statistics.median(c["ratio"] for c in cal) <= 1.5)
    print(f"targets (RMS <= 5 um, max <= 15 um, measured/predicted within 1.5x): "
          f"{'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
