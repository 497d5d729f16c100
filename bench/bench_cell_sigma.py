"""Benchmark: is every link's 1σ of the rendered cell honest, with its cameras tilted?

Runs ``calib cell`` on the simulated cell (configs/pnp_sim.toml: head camera 60 mm, 0.7°
about X; bottom camera 45 mm, 0.5° about Y) over seeds 0..N-1 and prints, per link, the
RMS of error / 1σ against the simulator's truth (honest: ≈ 1; the target of
tests/test_pnp_sigma.py: 0.75-1.33), and what each camera's fit chose. Side by side:
the cell's ``fit.model = "auto"`` (a keystone and a lens where the data need them) and
the obvious alternative, a similarity per camera (``fit.model = "similarity"``).

Variants (``--cell``): ``nolens`` (the 60-cell test's cell: lenses off, whole-field
grids), ``default`` (the cell as shipped, lenses on), ``centre`` (lenses off, the fixed
6 × 4 / 5 × 4 mm centre grids bench_placement.py uses: too small to see a 0.5° keystone).

Usage: python bench/bench_cell_sigma.py [--seeds 10] [--cell nolens|default|centre]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from calib.pnp.geometry import LINK_NAMES

ROOT = Path(__file__).resolve().parent.parent


def config_text(seed: int, cell: str, model: str) -> str:
    """configs/pnp_sim.toml, fast, seeded, in the variant ``cell`` with ``fit.model``."""
    text = (ROOT / "configs" / "pnp_sim.toml").read_text(encoding="utf-8")
    reps = [("time_scale = 0.02", "time_scale = 0.002"), ("\nseed = 0\n", f"\nseed = {seed}\n"),
            ("ransac_mm = 0.05", f'ransac_mm = 0.05\nmodel = "{model}"')]
    if cell in ("nolens", "centre"):
        reps += [("lens = { k1 = -0.05 } ", "# "), ("lens = { k1 = 0.03 } ", "# "),
                 ("frames_per_point = 2", "frames_per_point = 1")]
    if cell == "centre":
        reps.append(("down_n = 4 ", "down_span_mm = [6.0, 4.0]\nup_span_mm = [5.0, 4.0]\n"
                     "down_n = 4 "))
    for old, new in reps:
        if old not in text:
            raise SystemExit(f"configs/pnp_sim.toml has no {old!r}: update this benchmark")
        text = text.replace(old, new, 1)
    return text


def one_cell(seed: int, cell: str, model: str, tmp: Path) -> tuple[list[float], str]:
    from calib.cli import main

    path = tmp / f"{model}-{seed}.toml"
    path.write_text(config_text(seed, cell, model), encoding="utf-8")
    run = tmp / f"run-{model}-{seed}"
    if main(["cell", "--config", str(path), "--out", str(run), "--quiet"]) not in (0, 1):
        raise SystemExit(f"calib cell failed on seed {seed} ({model})")
    d = json.loads((run / "cell_calibration.json").read_text(encoding="utf-8"))
    z = d["truth"]["error_sigma"]
    return [z[n] for n in LINK_NAMES], f"{d['steps']['down']['model']}/{d['steps']['up']['model']}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--cell", choices=("nolens", "default", "centre"), default="nolens")
    args = ap.parse_args()
    import calib.report.cell

    # the report is not what this measures, and a third of each run's time
    calib.report.cell.write_cell_report = lambda *a, **k: None  # type: ignore[assignment]
    t0 = time.perf_counter()
    table, chosen = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for model in ("auto", "similarity"):
            rows = [one_cell(s, args.cell, model, Path(tmp)) for s in range(args.seeds)]
            z = np.array([r[0] for r in rows], float)
            table[model] = np.sqrt(np.mean(z**2, axis=0))
            chosen[model] = Counter(r[1] for r in rows)
    print(f"calib cell ({args.cell}), seeds 0-{args.seeds - 1}: RMS of error / 1σ per link "
          f"(honest: ~1; {time.perf_counter() - t0:.0f} s)")
    print(f"{'link':14s}{'auto (ours)':>14s}{'similarity':>14s}")
    for i, n in enumerate(LINK_NAMES):
        print(f"{n:14s}{table['auto'][i]:14.2f}{table['similarity'][i]:14.2f}")
    for model, c in chosen.items():
        print(f"{model}: down/up models chosen: "
              + ", ".join(f"{k} {v}" for k, v in c.most_common()))


if __name__ == "__main__":
    main()
