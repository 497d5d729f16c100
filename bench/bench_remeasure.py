"""Benchmark: the lens fit with the marks re-measured through it (calib.iterate) against once.

Rendered whole-field sessions (configs/sim.toml without pattern.x/y: the 7×7 grid
over ~0.9 of the image, the θ points; time_scale small) through a board-camera lens
(k1 = -0.08, k2 = 0.02, p1 = 4e-4, p2 = -3e-4 at the nominal focal length, 24 px at
the corners), one per seed (camera noise and stage repeatability seeded). Each
recording is solved three times from the same frames: "once" fits the straight-edge
centres (what the session did before), "iterated" re-measures every frame through the
fitted lens and refits until the centres stop moving, "iterated + shape" then refines
the lens fit jointly with the re-measured corners of the marks
(:func:`calib.fit.shape.refine_with_shape`): what ``calib session`` and ``calib
recalibrate`` do now. Against the hidden
truth: the map error over the whole image (17×13 grid), the worst field corner in units
of the fit's own predicted 1σ there, and the parameter errors in σ (x, y, θ, λ of the
plane map; k1, k2, p1, p2 of the lens). And the time the iteration adds to a solve
(reading the frames' windows once, then 2-4 re-measurements and refits).

Usage: python bench/bench_remeasure.py [--seeds N] [--frames K] [--repeatability MM]
"""

from __future__ import annotations

import argparse
import re
import statistics
import tempfile
import time
from pathlib import Path

from calib.config import parse_config
from calib.fit.models.lens import COEFFS, lens_parts
from calib.observe import LensRemeasure, detect_settings, observations_from_records
from calib.recording import Recording
from calib.rig import cell_meta, truth_lens, truth_transform
from calib.session import run_session
from calib.solve import solve, solve_settings

ROOT = Path(__file__).resolve().parent.parent
#: (column, re-measure through the lens, shape term)
VARIANTS = (("once", False, False), ("iterated", True, False), ("iterated+shape", True, True))
LENS = {"k1": -0.08, "k2": 0.02, "p1": 4e-4, "p2": -3e-4}


def set_key(text: str, section: str, key: str, value: str) -> str:
    """``text`` with ``key = value`` in ``[section]`` (replaced, or added to the section)."""
    lines = text.splitlines()
    cur, start = "", None
    for i, line in enumerate(lines):
        m = re.match(r"^\[([^\]]+)\]", line)
        if m:
            if cur == section:
                break
            cur = m.group(1)
            if cur == section:
                start = i
            continue
        if cur == section and re.match(rf"^{re.escape(key)}\s*=", line):
            lines[i] = f"{key} = {value}"
            return "\n".join(lines) + "\n"
    if start is None:
        lines += [f"[{section}]", f"{key} = {value}"]
    else:
        lines.insert(start + 1, f"{key} = {value}")
    return "\n".join(lines) + "\n"


def config(seed: int, frames: int, repeatability: float | None = None) -> str:
    text = (ROOT / "configs" / "sim.toml").read_text(encoding="utf-8")
    out, section = [], ""
    for line in text.splitlines():  # the whole field: no x, y in [pattern]
        m = re.match(r"^\[([^\]]+)\]", line)
        section = m.group(1) if m else section
        if not (section == "pattern" and re.match(r"^[xy]\s*=", line)):
            out.append(line)
    text = "\n".join(out) + "\n"
    edits = {("pattern", "nx"): "7", ("pattern", "ny"): "7",
             ("pattern", "start_xy"): "[106.4, 104.9]",
             ("sim", "time_scale"): "0.01", ("sim", "seed"): str(seed),
             ("sim.faults", "seed"): str(seed),
             ("pattern", "frames_per_point"): str(frames)}
    if repeatability is not None:
        edits[("sim.faults", "repeatability_mm")] = repr(repeatability)
    edits |= {("sim.lens", k): repr(v) for k, v in LENS.items()}
    for (sec, key), val in edits.items():
        text = set_key(text, sec, key, val)
    return text


def z_scores(sol, lens) -> dict[str, float]:
    """Parameter errors against the truth in units of the fit's 1σ."""
    z = {k: v for k, v in sol.data["truth"]["param_error_sigma"].items()
         if k in ("x", "y", "theta_deg", "scale") and v is not None}
    parts = lens_parts(sol.result)
    if parts is not None:
        fitted = parts[0].to_dict()
        true = lens.to_dict()
        for k in COEFFS:
            z[k] = (fitted[k] - true[k]) / sol.result.sigma[k]
        sh = sol.result.shape or {}
        if sh.get("principal_point_fitted"):  # (then p1, p2 are given that principal point)
            for k, s in zip(("cx", "cy"), sh["principal_point_sigma"], strict=True):
                z[k] = (fitted[k] - true[k]) / s
    return z


def run(seed: int, frames: int, tmp: Path, repeatability: float | None = None
        ) -> dict[str, dict]:
    text = config(seed, frames, repeatability)
    cfg_path = tmp / f"cell{seed}.toml"
    cfg_path.write_text(text)
    cfg = parse_config(text, path=cfg_path)
    folder = tmp / f"s{seed}"
    ses = run_session(cfg, out=folder, quiet=True).solution.data["lens"] or {}
    session_s = (ses.get("remeasure") or {}).get("time_s", float("nan"))
    rec = Recording.open(folder, lock=False)
    records = list(rec.records.values())
    obs, skipped = observations_from_records(records)
    sset, dset = solve_settings(cfg), detect_settings(cfg)
    meta = {**cell_meta(cfg), "truth_transform": truth_transform(cfg),
            "truth_lens": truth_lens(cfg)}
    size = (cfg.sim.width, cfg.sim.height)
    out = {}
    for name, iterate, shape in VARIANTS:
        obs, skipped = observations_from_records(records)
        build: dict = {}

        def remeasure(lens, build=build):
            if "r" not in build:
                tb = time.perf_counter()
                build["r"] = LensRemeasure(folder, records, dset)
                build["t"] = time.perf_counter() - tb
            return build["r"](lens)

        t0 = time.perf_counter()
        sol = solve(obs, sset, skipped=skipped, image_size=size, meta=meta,
                    remeasure=remeasure if iterate else None, shape=shape)
        t = time.perf_counter() - t0
        tr = sol.data["truth"]
        ratio = max(e / s for e, s in zip(tr["corner_error_um"], tr["corner_sigma_um"],
                                          strict=True))
        out[name] = {"model": sol.data["model"], "rms": tr["map_error_um"]["rms"],
                     "max": tr["map_error_um"]["max"], "corner_ratio": ratio,
                     "corner_sigma": max(tr["corner_sigma_um"]),
                     "z": z_scores(sol, truth_lens(cfg)), "time": t,
                     "lens": sol.data["lens"], "build": build.get("t", 0.0),
                     "n_frames": len(build["r"].frames) if "r" in build else 0,
                     "rounds": ((sol.data["lens"] or {}).get("remeasure") or {}).get(
                         "iterations", 0)}
    out["session_s"] = session_s
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--frames", type=int, default=2, help="frames per point")
    ap.add_argument("--repeatability", type=float, default=None,
                    help="stage repeatability, mm (default: configs/sim.toml's, 1 µm)")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.seeds):
            rows.append(run(seed, args.frames, Path(tmp), args.repeatability))
            r = rows[-1]
            rem = (r["iterated+shape"]["lens"] or {}).get("remeasure") or {}
            print(f"seed {seed}: " + "; ".join(
                f"{n} {r[n]['model']} map rms/max {r[n]['rms']:.3f}/{r[n]['max']:.3f} µm, "
                f"corner err/σ {r[n]['corner_ratio']:.2f}" for n, _, _ in VARIANTS)
                + f"; rounds {rem.get('iterations')}, shift px RMS "
                f"{[f'{v:.1e}' for v in rem.get('centre_shift_rms_px', [])]}", flush=True)
    keys = ["x", "y", "theta_deg", "scale", *COEFFS, "cx", "cy"]
    rep = "configs/sim.toml's" if args.repeatability is None else f"{args.repeatability:g} mm"
    print(f"\n{args.seeds} seeds, whole-field 7×7 + θ points, {args.frames} frames/point, "
          f"stage repeatability {rep}, lens k1 -0.08 k2 0.02 p1 4e-4 p2 -3e-4; "
          "medians (min..max)")

    def med(vals: list[float]) -> str:
        return f"{statistics.median(vals):.3f} ({min(vals):.3f}..{max(vals):.3f})"

    names = [n for n, _, _ in VARIANTS]
    heads = {"once": "once (straight edges)", "iterated": "iterated, centres",
             "iterated+shape": "iterated + shape (calib)"}
    print(f"{'':28s} " + " ".join(f"{heads[n]:>30s}" for n in names))
    for label, get in (("map error rms, µm", lambda r: r["rms"]),
                       ("map error max, µm", lambda r: r["max"]),
                       ("predicted 1σ at corners, µm", lambda r: r["corner_sigma"]),
                       ("worst corner err / own 1σ", lambda r: r["corner_ratio"]),
                       ("re-measurement rounds", lambda r: r["rounds"]),
                       ("solve time, s", lambda r: r["time"])):
        print(f"{label:28s} " + " ".join(f"{med([get(r[n]) for r in rows]):>30s}"
                                          for n in names))
    for k in keys:
        cells = []
        for n in names:
            vals = [r[n]["z"].get(k) for r in rows]
            cells.append(" ".join(f"{v:+.1f}" if v is not None else "  - " for v in vals))
        print(f"{'z ' + k + ' per seed':28s} " + " ".join(f"{c:>30s}" for c in cells))
    print("(with the principal point fitted by the shape term, p1 and p2 are the decentring "
          "at that point, not at the true one:\n their z against the truth is not a test; "
          "cx, cy are)")
    extra = [r["iterated+shape"]["time"] - r["once"]["time"] for r in rows]
    build = [r["iterated"]["build"] for r in rows]
    n = [r["iterated"]["n_frames"] for r in rows]
    print(f"\niteration cost: +{med(extra)} s per solve (iterated + shape against once), of "
          f"which reading the windows {med(build)} s ({statistics.median(n):.0f} frames);\n"
          f"in the session (windows cut from the frames in memory, nothing read back): "
          f"{med([r['session_s'] for r in rows])} s (lens.remeasure.time_s)")

if __name__ == "__main__":
    main()
