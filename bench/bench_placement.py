"""Benchmark: placement accuracy of the whole cell calibration, and what each link is worth.

Each run: `calib cell` on the simulated cell (configs/pnp_sim.toml, 1 µm stage
repeatability, rendered cameras), then N parts at random poses on the bed: located by
the head camera, picked with a random error (up to 0.3 mm and 5°), measured on the
nozzle by the bottom camera, placed at a random target pose; the placed pose comes from
the simulator's truth. The same loop then runs with each link left at its nominal
value (the obvious alternative: no calibration of that link), and on the cell with lens
distortion on both cameras, calibrated with the lenses known (measured through them)
and with them ignored, and with parts 0.3, 1.6 and 3 mm thick (the bottom camera sees
their marks that far below the height it was calibrated at: the cell's 2D calibration
knows one height, so these rows show what heights cost), and the same parts on the cell
calibrated with the bottom camera at two heights (``steps.up_second_z`` 3 mm above
its focus: one pinhole camera, ``part_on_nozzle(part_mm=)``); then parts placed on boards
0, 1.6 and 3.2 mm thick, each target given by a fiducial on the board's top that the head
camera locates (the head camera enters the placement): on the one-height cell (heights
ignored) and on the cell that also measured the head camera on a 3 mm spacer
(``[spacer]``, ``downpixel_to_stage(board_mm=)``); and the cell calibrated and
placing with its backlash not handled (``motion.approach = "direct"``: every move
straight from the last, the 30 / 50 µm of backlash left in every position). Runs differ
in the image noise, stage repeatability and part seeds; the table shows the median over the runs
and the spread [min, max].

Columns: position error RMS and max over the parts (µm), the RMS position error the
calibration's covariance predicts (µm) and the ratio measured/predicted, the angle
error RMS and max and its prediction (degrees), and the pick error (where the tip
landed against where nozzle_over meant it to, µm).
Targets (calibrated, default repeatability 1 µm): RMS ≤ 5 µm, max ≤ 15 µm,
measured/predicted within [1/1.5, 1.5].

Usage: python bench/bench_placement.py [--runs 5] [--parts 50]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from calib.pnp.config import parse_pnp_config
from calib.pnp.ops import CellCalibration
from calib.pnp.procedure import run_cell
from calib.pnp.simplace import NOMINAL_LINKS, nominal_calibration, run_placements

ROOT = Path(__file__).resolve().parent.parent

#: Parts of these thicknesses (mm): the bottom camera sees their marks that far below the
#: height it was calibrated at; the cell's 2D calibration does not know heights (issue 20).
PART_MM = (0.3, 1.6, 3.0)
#: Boards of these thicknesses (mm): the target's fiducial on the board's top, that far
#: above the height the head camera was calibrated at (the slide's top at its park place).
BOARD_MM = (0.0, 1.6, 3.2)
ROWS = ("calibrated", *(f"{link} nominal" for link in NOMINAL_LINKS),
        "lenses: calibrated", "lenses: ignored",
        *(f"parts {t:g} mm: heights ignored" for t in PART_MM),
        *(f"parts {t:g} mm: heights measured" for t in PART_MM),
        *(f"boards {t:g} mm: heights ignored" for t in BOARD_MM),
        *(f"boards {t:g} mm: heights measured" for t in BOARD_MM),
        "backlash handling off")

#: The second height of the bottom camera's grid for the "heights measured" rows (mm above
#: heights.bottom_focus_z): the cell calibrated with ``steps.up_second_z``.
SECOND_DZ = 3.0
#: The spacer of the "heights measured" cell (the head camera's second height, 3 mm up).
SPACER = "\n[spacer]\nthickness_mm = 3.0\nxy = [75.0, 50.0]\n"

#: Lenses for the "lenses" rows (OpenCV's model; 2-3 px of distortion at the corners):
#: the truth in [sim.*] and, for "calibrated", the same as the cameras' known lens.
HEAD_LENS = "lens = { k1 = 0.03, p2 = 0.0003 }"
BOTTOM_LENS = "lens = { k1 = -0.05, k2 = 0.01, p1 = 0.0004 }"
COLS = ("rms_um", "max_um", "pred_um", "ratio", "rms_deg", "max_deg", "pred_deg", "pick_um")


def config_text(seed: int, time_scale: float) -> str:
    text = (ROOT / "configs" / "pnp_sim.toml").read_text(encoding="utf-8")
    # the cell this table has measured from the start: no lenses, fixed centre grids (the
    # lenses and the whole field: bench_placement_lens.py)
    for lens in ("lens = { k1 = -0.05 } ", "lens = { k1 = 0.03 } "):
        text = text.replace(lens, "# ", 1)
    text = text.replace("down_n = 4 ", "down_span_mm = [6.0, 4.0]\nup_span_mm = [5.0, 4.0]\n"
                        "down_n = 4 ", 1)
    text = text.replace("time_scale = 0.02", f"time_scale = {time_scale}", 1)
    text = text.replace("\nseed = 0\n", f"\nseed = {seed}\n", 1)
    return text.replace("\n[sim.faults]", f"\n[sim.faults]\nseed = {seed}", 1)


def with_lenses(text: str, *, known: bool) -> str:
    """The configuration with lens distortion on both simulated cameras (and, when
    ``known``, the same lenses as the cameras' calibrated ones)."""
    out, section = [], ""
    for line in text.split("\n"):
        out.append(line)
        if line.startswith("["):
            section = line.strip("[] ").split("]")[0].strip()
            lens = {"sim.head_camera": HEAD_LENS, "sim.bottom_camera": BOTTOM_LENS}.get(section)
            if known:
                lens = lens or {"head_camera": HEAD_LENS, "bottom_camera": BOTTOM_LENS}.get(
                    section)
            if lens:
                out.append(lens)
    return "\n".join(out)


def one_run(seed: int, n_parts: int, time_scale: float) -> dict[str, dict[str, float]]:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "pnp_sim.toml"
        path.write_text(config_text(seed, time_scale), encoding="utf-8")
        cfg = parse_pnp_config(path.read_text(encoding="utf-8"), path=path)
        res = run_cell(cfg, out=Path(tmp) / "run", quiet=True)
        cal = CellCalibration.load(res.calibration_path)
        out = {}
        measured = None
        for row in ROWS:
            use = cfg
            if row == "calibrated":
                c = cal
            elif row.startswith("lenses"):  # the cell with lens distortion on both cameras
                text = with_lenses(path.read_text(encoding="utf-8"),
                                   known=row == "lenses: calibrated")
                p2 = Path(tmp) / f"{row.split()[1]}.toml"
                p2.write_text(text, encoding="utf-8")
                use = parse_pnp_config(text, path=p2)
                r2 = run_cell(use, out=Path(tmp) / f"run-{row.split()[1]}", quiet=True)
                c = CellCalibration.load(r2.calibration_path)
            elif row.endswith("heights measured"):
                if measured is None:  # the cell with the bottom camera at two heights
                    z2 = cfg.heights.bottom_focus_z + SECOND_DZ
                    text = path.read_text(encoding="utf-8").replace(
                        "tip_diameter_mm = 0.5", f"tip_diameter_mm = 0.5\nup_second_z = {z2}",
                        1) + SPACER
                    p2 = Path(tmp) / "heights.toml"
                    p2.write_text(text, encoding="utf-8")
                    use2 = parse_pnp_config(text, path=p2)
                    r2 = run_cell(use2, out=Path(tmp) / "run-heights", quiet=True)
                    measured = (use2, CellCalibration.load(r2.calibration_path))
                use, c = measured
            elif row.startswith(("parts", "boards")):
                c = cal
            elif row == "backlash handling off":  # calibrated and placing straight
                text = path.read_text(encoding="utf-8").replace(
                    'approach = "one_sided"', 'approach = "direct"', 1)
                # the direct cell's slip and loop checks see the backlash and stop the run:
                # let it finish to show what placing with it costs
                for key in ("loop_mm", "slip_mm", "max_rms_mm"):
                    text = text.replace(f"\n{key} = ", f"\n{key} = 1.0\n# {key} = ", 1)
                p2 = Path(tmp) / "direct.toml"
                p2.write_text(text, encoding="utf-8")
                use = parse_pnp_config(text, path=p2)
                r2 = run_cell(use, out=Path(tmp) / "run-direct", quiet=True)
                c = CellCalibration.load(r2.calibration_path)
            else:
                c = nominal_calibration(cal, cfg, row.split()[0])
            part_mm = float(row.split()[1]) if row.startswith("parts") else 0.0
            board = float(row.split()[1]) if row.startswith("boards") else None
            s = run_placements(use, c, n_parts=n_parts, seed=1000 + seed, part_mm=part_mm,
                               use_heights=row.endswith("heights measured"),
                               board_mm=board).summary()
            s["ratio"] = s["rms_um"] / s["pred_um"]
            out[row] = s
        out["_loops"] = {lp["name"]: lp["norm_mm"] * 1000 for lp in res.data["loop_closures"]}
        return out


def fmt(values: list[float], prec: int) -> str:
    med = statistics.median(values)
    return f"{med:.{prec}f} [{min(values):.{prec}f}, {max(values):.{prec}f}]"


PREC = {"rms_um": 2, "max_um": 2, "rms_deg": 4, "max_deg": 4, "pred_um": 2, "ratio": 2,
        "pred_deg": 4, "pick_um": 1}


def print_table(runs: list[dict], rows: tuple[str, ...], label: str, width: int) -> None:
    """The table of ``rows`` x :data:`COLS` over the runs (median [min, max]), then the
    parts not placed (also for bench_placement_lens.py)."""
    print(f"{label:{width}s}" + "".join(f"{c:>24s}" for c in COLS))
    for row in rows:
        # the prediction is the calibration's: it does not describe a link left nominal
        cells = [fmt([r[row][c] for r in runs], PREC[c])
                 if "nominal" not in row or c not in ("pred_um", "ratio", "pred_deg") else "—"
                 for c in COLS]
        print(f"{row:{width}s}" + "".join(f"{c:>24s}" for c in cells))
    fails = sum(r[row]["failed"] for r in runs for row in rows)
    print(f"parts not placed (not found / not picked): {fails}")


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
    print_table(runs, ROWS, "links", 32)
    loops = {k: [r["_loops"][k] for r in runs] for k in runs[0]["_loops"]}
    print("loop closures (um): " + ", ".join(f"{k} {fmt(v, 2)}" for k, v in loops.items()))
    cal = [r["calibrated"] for r in runs]
    ok = (statistics.median(c["rms_um"] for c in cal) <= 5.0
          and statistics.median(c["max_um"] for c in cal) <= 15.0
          and 1 / 1.5 <= statistics.median(c["ratio"] for c in cal) <= 1.5)
    print(f"targets (RMS <= 5 um, max <= 15 um, measured/predicted within 1.5x): "
          f"{'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
