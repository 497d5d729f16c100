"""Benchmark: session wall time against the time the cell itself needs, and offline recalibration.

1. Full simulated sessions, real time, 3 frames per point + 5 θ points. The former
   default (configs/sim.toml through an ideal lens on the area x 102..110.8, y
   101.6..108.2 mm, a 5×5 grid) pipelined (detection and recording of point i while
   the stage moves to i+1, the default) against the obvious alternative, everything
   in turn. "accounted" is the motion time the simulated controller computed + the
   settle time + the exposure time; the target is wall ≤ 1.05 × accounted. Then the
   default, configs/sim.toml as it is (a mild lens, no pattern.x/y: the field of view
   found from the first moves, a 7×7 grid whose marks span 0.9 of the image), and the
   same without its lens, and the area through the lens: the cost of the denser
   pattern, of the search ("field s",
   included in wall) and of the lens (rendering, the re-measurement through the
   fitted lens: "total s" is the whole run_session call, solve and report included).
   "truth/1σ" is the largest ratio of the map's error at the field corners against
   the ground truth to its predicted 1σ (≈ 1 or less: an honest uncertainty).
2. Offline recalibration of a generated 100-image 1280×1024 recording (images +
   image,x,y poses.csv): detection over 2 threads against 1 thread. Target ≤ 3 s.
3. Per-frame render time of the simulated camera (configs/sim.toml's camera, the mark
   at --frames poses over the whole field, each a new window, frames interleaved
   camera by camera): without a lens, through the lens with the lens-field cache
   (calib.render.LENS_FIELD_CACHE; "cold" is the first pass after clearing it, when
   the tiles are computed), and through the lens undistorting every window anew (the
   obvious alternative, render_marks(lens_cache=False)). Wall and CPU (process)
   time per frame: median of --runs runs, [min..max] of the run medians. With
   --frames-only only this table.

4. Session time, fixed settle against settling by sight ([motion] settle), over the same
   ringing of the simulated stage (sim.faults.settle_*: reports show the target, only the
   camera sees the ringing): a well-damped stage and one that rings longer than the fixed
   stage.settle_s. The area 5×5 session without a lens (+ backlash and θ points), real
   time, --runs runs each (sim.seed 0..runs-1): acquisition wall time against motion +
   settle + exposure, the wait per point and the residual and map error (a wait too
   short shows there), median [min..max] over the runs. With --settle-only only this
   table.

Usage: python bench/bench_session.py [--time-scale S] [--images N] [--frames N]
       [--runs N] [--frames-only] [--settle-only]
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calib.camera import SimCamera
from calib.config import parse_config
from calib.recalibrate import recalibrate
from calib.rig import truth_transform
from calib.session import run_session

ROOT = Path(__file__).resolve().parent.parent


#: The explicit pattern area of the former default (inside the field of view with the mark).
AREA = (102.0, 110.8), (101.6, 108.2)


def ideal_area_text(text: str) -> str:
    """configs/sim.toml's cell without its lens, on :data:`AREA`, 5×5 points."""
    text = re.sub(r"(?ms)^\[sim\.lens\]\n(?:(?!\[)[^\n]*\n)*", "", text)
    (x0, x1), (y0, y1) = AREA
    text = text.replace("[pattern]\n", f"[pattern]\nx = [{x0}, {x1}]\ny = [{y0}, {y1}]\n", 1)
    text = re.sub(r"(?m)^nx = \d+", "nx = 5", text)
    return re.sub(r"(?m)^ny = \d+", "ny = 5", text)


def session_rows(time_scale: float) -> list[tuple[str, dict[str, Any]]]:
    """(name, timing + total_s, model and truth) per session."""
    text = (ROOT / "configs" / "sim.toml").read_text()
    text = re.sub(r"(?m)^time_scale = .*$", f"time_scale = {time_scale}", text)
    lens = re.search(r"(?ms)^\[sim\.lens\]\n(?:(?!\[)[^\n]*\n)*", text)
    area_lens = ideal_area_text(text).replace("\n[sim.truth]\n",
                                              "\n" + lens.group(0) + "[sim.truth]\n", 1)
    runs = [("area 5×5, no lens, pipelined (calib)", ideal_area_text(text), True),
            ("area 5×5, no lens, sequential", ideal_area_text(text), False),
            ("area 5×5, lens", area_lens, True),
            ("default: whole field 7×7, lens", text, True),
            ("whole field 7×7, no lens", re.sub(
                r"(?ms)^\[sim\.lens\]\n(?:(?!\[)[^\n]*\n)*", "", text), True)]
    rows = []
    for name, cfg_text, pipeline in runs:
        with tempfile.TemporaryDirectory() as tmp:
            cfg_path = Path(tmp) / "sim.toml"
            cfg_path.write_text(cfg_text)
            cfg = parse_config(cfg_text, path=cfg_path)
            t0 = time.perf_counter()
            res = run_session(cfg, out=Path(tmp) / "s", quiet=True, pipeline=pipeline)
            total = time.perf_counter() - t0
            d = res.solution.data
            rows.append((name, {**res.timing, "total_s": total, "model": d["model"],
                                "truth": d["truth"]}))
    return rows


#: The ringing of the settle table: (name, settle_tau_s, settle_amplitude_mm, Hz).
RINGING = [("well damped: τ 0.02 s, 10 µm, 12 Hz", 0.02, 0.010, 12.0),
           ("rings: τ 0.08 s, 20 µm, 8 Hz", 0.08, 0.020, 8.0)]


def settle_rows(time_scale: float, runs: int) -> list[tuple[str, str, list[dict[str, Any]]]]:
    """(ringing, settle mode, per run: timing + rms + map error) of the settle table."""
    text = (ROOT / "configs" / "sim.toml").read_text()
    text = re.sub(r"(?m)^time_scale = .*$", f"time_scale = {time_scale}", text)
    base = ideal_area_text(text)
    rows = []
    for name, tau, amp, hz in RINGING:
        ring = (f"[sim.faults]\nsettle_tau_s = {tau}\nsettle_amplitude_mm = {amp}\n"
                f"settle_frequency_hz = {hz}\nsettle_reported = false\n")
        for mode in ("fixed", "sight"):
            cfg_text = base.replace("[sim.faults]\n", ring, 1) + f'\n[motion]\nsettle = "{mode}"\n'
            got = []
            for run in range(runs):
                t = re.sub(r"(?ms)(^\[sim\]\n.*?^seed = )0$", rf"\g<1>{run}", cfg_text,
                           count=1)  # sim.seed: the image noise and the stage's errors
                with tempfile.TemporaryDirectory() as tmp:
                    cfg_path = Path(tmp) / "sim.toml"
                    cfg_path.write_text(t)
                    res = run_session(parse_config(t, path=cfg_path), out=Path(tmp) / "s",
                                      quiet=True)
                    d = res.solution.data
                    got.append({**res.timing, "rms_um": d["residuals"]["rms_mm"] * 1000,
                                "map_um": d["truth"]["map_error_um"]["rms"]})
            rows.append((name, mode, got))
    return rows


def _med(values: list[float], fmt: str = ".2f") -> str:
    return (f"{np.median(values):{fmt}} [{min(values):{fmt}}..{max(values):{fmt}}]")


def print_settle_table(time_scale: float, runs: int) -> None:
    print(f"\n## Session time: fixed settle vs settle by sight, over the same ringing "
          f"(median [min..max] of {runs} runs, time_scale {time_scale})\n")
    print("| ringing | settle | points | acquisition wall s | motion s | settle s | exposure s "
          "| wait per point ms | residual RMS µm | map error RMS µm |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, mode, got in settle_rows(time_scale, runs):
        col = {k: [g[k] for g in got] for k in ("wall_s", "motion_s", "settle_s", "exposure_s",
                                                "rms_um", "map_um", "points")}
        wait = [1000 * g["settle_s"] / max(g["points"], 1) for g in got]
        print(f"| {name} | {mode} | {col['points'][0]:.0f} | {_med(col['wall_s'])} | "
              f"{_med(col['motion_s'])} | {_med(col['settle_s'])} | {_med(col['exposure_s'])} | "
              f"{_med(wait, '.0f')} | {_med(col['rms_um'])} | {_med(col['map_um'])} |")


def make_recording(folder: Path, n: int) -> None:
    cfg = parse_config((ROOT / "configs" / "sim.toml").read_text(), path="sim.toml")
    pose = [(0.0, 0.0, None)]
    s = cfg.sim
    cam = SimCamera(lambda: pose[0], truth=truth_transform(cfg), mode="fixed_camera",
                    family=cfg.mark.family, tag_id=cfg.mark.id, size_mm=cfg.mark.size_mm,
                    size_wh=(1280, 1024), mark_offset=s.mark_offset_mm,
                    mark_theta_deg=s.mark_theta_deg,
                    render_options={"blur_sigma": s.blur_sigma, "noise_sigma": s.noise_sigma,
                                    "supersample": s.supersample})
    cam.open()
    rng = np.random.default_rng(0)
    xy = np.column_stack([rng.uniform(*AREA[0], n), rng.uniform(*AREA[1], n)])
    lines = ["image,x,y"]
    for i, (x, y) in enumerate(xy):
        pose[0] = (float(x), float(y), None)
        cv2.imwrite(str(folder / f"img{i:03d}.png"), cam.capture(1, tag=i)[0])
        lines.append(f"img{i:03d}.png,{x:.3f},{y:.3f}")
    (folder / "poses.csv").write_text("\n".join(lines) + "\n")


def recal_rows(n: int) -> list[tuple[str, float, int]]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        make_recording(folder, n)
        recalibrate(folder, tag_id=3, workers=1)  # warm up imports and caches
        for name, workers in (("2 threads (calib)", 2), ("1 thread", 1)):
            best = float("inf")
            for _ in range(3):
                t0 = time.perf_counter()
                res = recalibrate(folder, tag_id=3, workers=workers)
                best = min(best, time.perf_counter() - t0)
            rows.append((name, best, res.solution.result.n_points))
    return rows


#: The mild lens of configs/sim.toml, used when the configuration has none.
MILD_LENS = {"k1": -0.02, "k2": 0.004, "p1": 1e-4, "p2": -1e-4}


def frame_rows(n_poses: int, runs: int) -> list[tuple[str, list[float], list[float]]]:
    """(name, wall medians per run, CPU medians per run), seconds per frame."""
    from calib.lens import Lens, nominal_focal_px
    from calib.render import LENS_FIELD_CACHE

    cfg = parse_config((ROOT / "configs" / "sim.toml").read_text(), path="sim.toml")
    s = cfg.sim
    lens = s.lens_model()
    if lens is None:
        f = nominal_focal_px((s.width, s.height))
        lens = Lens(f, f, (s.width - 1) / 2, (s.height - 1) / 2, **MILD_LENS)
    pose = [(0.0, 0.0, None)]
    opts = {"blur_sigma": s.blur_sigma, "noise_sigma": s.noise_sigma,
            "supersample": s.supersample}

    def camera(ln, **extra):
        cam = SimCamera(lambda: pose[0], truth=truth_transform(cfg), mode="fixed_camera",
                        family=cfg.mark.family, tag_id=cfg.mark.id, size_mm=cfg.mark.size_mm,
                        size_wh=(s.width, s.height), mark_offset=s.mark_offset_mm,
                        mark_theta_deg=s.mark_theta_deg, render_options={**opts, **extra},
                        lens=ln)
        cam.open()
        return cam

    # "cold" renders each pose first: it computes the tiles the pose needs, the next one
    # finds them (as every frame does once the field is covered)
    cams = {"no lens": camera(None), "lens, cached, cold": camera(lens),
            "lens, cached (calib)": camera(lens),
            "lens, undistorted per window": camera(lens, lens_cache=False)}
    # the mark over 0.8 of the field of view (as in the whole-field plan), a new window per pose
    rng = np.random.default_rng(0)
    field = truth_transform(cfg).apply(np.array([[0.1 * s.width, 0.1 * s.height],
                                                   [0.9 * s.width, 0.9 * s.height]]))
    lo, hi = np.min(field, axis=0), np.max(field, axis=0)
    poses = [(float(rng.uniform(lo[0], hi[0]) - s.mark_offset_mm[0]),
              float(rng.uniform(lo[1], hi[1]) - s.mark_offset_mm[1]),
              float(rng.uniform(-60.0, 60.0))) for _ in range(n_poses)]
    wall: dict[str, list[float]] = {k: [] for k in cams}
    cpu: dict[str, list[float]] = {k: [] for k in cams}
    for name in cams:  # warm up imports, backgrounds and the lens-field cache
        pose[0] = poses[0]
        cams[name].capture(1, tag=0)
    for _ in range(runs):
        w_run: dict[str, list[float]] = {k: [] for k in cams}
        c_run: dict[str, list[float]] = {k: [] for k in cams}
        for i, p in enumerate(poses):
            pose[0] = p
            for name, cam in cams.items():
                if name == "lens, cached, cold" and i == 0:
                    LENS_FIELD_CACHE.clear()
                t0, c0 = time.perf_counter(), time.process_time()
                cam.capture(1, tag=i)
                w_run[name].append(time.perf_counter() - t0)
                c_run[name].append(time.process_time() - c0)
        for name in cams:
            wall[name].append(float(np.median(w_run[name])))
            cpu[name].append(float(np.median(c_run[name])))
    return [(name, wall[name], cpu[name]) for name in cams]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--time-scale", type=float, default=1.0,
                    help="simulated time scale (1.0 = real time, as in the target)")
    ap.add_argument("--images", type=int, default=100)
    ap.add_argument("--frames", type=int, default=20, help="poses of the per-frame table")
    ap.add_argument("--runs", type=int, default=5, help="runs of the per-frame table")
    ap.add_argument("--frames-only", action="store_true", help="only the per-frame table")
    ap.add_argument("--settle-only", action="store_true",
                    help="only the fixed settle vs settle by sight table")
    args = ap.parse_args()
    print(f"# {os.cpu_count()} CPUs; configs/sim.toml")
    if args.settle_only:
        print_settle_table(args.time_scale, args.runs)
        return
    print(f"\n## Simulated camera, time per frame ({args.frames} poses, {args.runs} runs)\n")
    print("| camera | wall ms/frame | CPU ms/frame |")
    print("|---|---|---|")
    for name, w, c in frame_rows(args.frames, args.runs):
        print(f"| {name} | {1e3 * np.median(w):.1f} [{1e3 * min(w):.1f}..{1e3 * max(w):.1f}] | "
              f"{1e3 * np.median(c):.1f} [{1e3 * min(c):.1f}..{1e3 * max(c):.1f}] |")
    if args.frames_only:
        return
    print(f"\n# session at time_scale {args.time_scale}")
    print("\n## Session wall time vs what the cell needs (target: ratio ≤ 1.05)\n")
    print("| session | points | total s | wall s | field s | motion s | settle s | exposure s | "
          "accounted s | ratio | sim render s | model | corner error µm (max) | truth/1σ (max) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, t in session_rows(args.time_scale):
        tr = t["truth"]
        z = max(np.divide(tr["corner_error_um"], tr["corner_sigma_um"]))
        print(f"| {name} | {t['points']:.0f} | {t['total_s']:.1f} | {t['wall_s']:.2f} | "
              f"{t.get('field_s', 0.0):.2f} | {t['motion_s']:.2f} | {t['settle_s']:.2f} | "
              f"{t['exposure_s']:.2f} | {t['accounted_s']:.2f} | {t['ratio']:.3f} | "
              f"{t['render_s']:.2f} | {t['model']} | {max(tr['corner_error_um']):.2f} | "
              f"{z:.2f} |")
    print_settle_table(args.time_scale, args.runs)
    print(f"\n## Offline recalibration, {args.images} images 1280×1024 (target ≤ 3 s)\n")
    print("| detection | best of 3, s | points |")
    print("|---|---|---|")
    for name, secs, npts in recal_rows(args.images):
        print(f"| {name} | {secs:.2f} | {npts} |")


if __name__ == "__main__":
    main()
