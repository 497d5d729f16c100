"""The result of ``calib cell``: ``cell_calibration.json`` and the summary printed at the end.

``cell_calibration.json`` (schema ``calib.cell_calibration`` version 1): ``links``
(values, 1σ, the joint covariance in :data:`calib.pnp.geometry.LINK_NAMES` order, the
four transforms), ``frame_graph`` (frames and edges with provenance),
``loop_closures``, ``slip_mm``, ``arm_mm`` (the slide mark's arm), ``theta_gain``,
``steps`` (per step: points, RMS, ...), ``stage_sigma_mm``, ``warnings``,
``accepted`` / ``failed_checks`` and, for a simulated cell, ``truth`` (every link's
true value in the calibration's frames, and the error in units of its 1σ).
:meth:`calib.pnp.ops.CellCalibration.load` reads it.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from calib.pnp.geometry import LINK_NAMES
from calib.pnp.ops import CELL_SCHEMA, CELL_VERSION
from calib.recording import Recording, finite_json, now_iso

__all__ = ["solve_recording", "write_result", "print_summary", "RESULT_NAME"]

RESULT_NAME = "cell_calibration.json"


def _provenance(sol_steps: dict[str, Any], stamp: str) -> dict[str, str]:
    d, u = sol_steps["down"], sol_steps["up"]
    tip = sol_steps.get("tip")
    return {
        "head_T_downpixel": f"calib cell {stamp}: step 'down' ({d['points']} points, rms "
                            f"{d['rms_mm'] * 1000:.2f} µm)",
        "stage_T_uppixel": f"calib cell {stamp}: steps 'up' ({u['points']} points, rms "
                           f"{u['rms_mm'] * 1000:.2f} µm), 'theta', 'pick'/'place'+'look'",
        "head_T_nozzle": f"calib cell {stamp}: steps 'pick', 'place'+'look', 'theta'",
        "nozzle_T_tip": (f"calib cell {stamp}: step 'tip' ({tip['points']} angles)" if tip
                         else "not measured (runout taken as 0)"),
    }


def solve_recording(cfg: Any, recording: Recording) -> tuple[Any, dict[str, Any]]:
    """Solve a finished recording; returns the solution and the calibration file's content."""
    from calib.pnp.records import observations_from
    from calib.pnp.solve import solve_cell

    obs = observations_from(recording, cfg)
    stamp = now_iso()
    sol = solve_cell(obs, ransac_mm=cfg.fit.ransac_mm, loop_tolerance_mm=cfg.tolerances.loop_mm,
                     slip_tolerance_mm=cfg.tolerances.slip_mm)
    links = sol.links.__class__(sol.links.values, sol.links.cov, sol.links.down_mirrored,
                                sol.links.up_mirrored, _provenance(sol.steps, stamp))
    sol.links = links
    failed = [f"loop closure {lp.name}: {lp.norm_mm * 1000:.1f} µm > "
              f"{lp.tolerance_mm * 1000:.1f} µm" for lp in sol.loops if not lp.ok]
    for step in ("down", "up"):
        rms = sol.steps[step]["rms_mm"]
        if rms > cfg.tolerances.max_rms_mm:
            failed.append(f"step {step!r}: rms {rms * 1000:.2f} µm > "
                          f"{cfg.tolerances.max_rms_mm * 1000:.2f} µm")
    if sol.slip_mm is not None and sol.slip_mm > cfg.tolerances.slip_mm:
        failed.append(f"step 'slip': the slide moved {sol.slip_mm * 1000:.1f} µm")
    g = links.frame_graph()
    data: dict[str, Any] = {
        "schema": CELL_SCHEMA, "schema_version": CELL_VERSION, "created": stamp,
        "procedure": "calib cell",
        # a real controller with the cameras rendered
        "rehearsal": not cfg.is_simulated and cfg.head_camera.source == "sim",
        "cell": {"name": cfg.cell.name, "config_sha256": cfg.sha256},
        "folder": str(recording.folder),
        **sol.to_dict(),
        "links": links.to_dict(),
        "frame_graph": {"frames": g.frames, "edges": [
            {"target": e.transform.target, "source": e.transform.source,
             "matrix": e.transform.matrix.tolist(), "provenance": e.provenance}
            for e in g.edges]},
        "accepted": not failed, "failed_checks": failed,
    }
    if cfg.steps.up_second_z is not None:  # the bottom camera at two heights
        from calib.pnp.heights import fit_up_heights

        up = fit_up_heights(cfg, recording)
        if up is not None:
            data["height_models"] = {"up": up}
    if cfg.is_simulated:
        from calib.pnp.simcell import truth_links

        t = truth_links(cfg)
        err = links.values - t.values
        sig = np.sqrt(np.maximum(np.diag(links.cov), 0.0))
        data["truth"] = {
            "values": t.values.tolist(), "params": t.params(),
            "error": {n: (math.degrees(e) if n.endswith("theta") else e)
                      for n, e in zip(LINK_NAMES, err.tolist(), strict=True)},
            "error_sigma": {n: (e / s if s > 0 else None)
                            for n, e, s in zip(LINK_NAMES, err.tolist(), sig.tolist(),
                                               strict=True)},
        }
    return sol, data


def write_result(folder: Path, data: dict[str, Any]) -> Path:
    """Write ``cell_calibration.json`` by the rule of every output (:mod:`calib.output`):
    atomically, an earlier one kept as ``cell_calibration.<its time>.json`` first."""
    from calib.errors import RecordingError
    from calib.output import check_output, write_output
    from calib.recording import json_text

    path = Path(folder) / RESULT_NAME
    write_output(check_output(path, stdout=False, error=RecordingError),
                 json_text(finite_json(data)), error=RecordingError)
    return path


def print_summary(console: Any, data: dict[str, Any], path: Path | None = None) -> None:
    """The end-of-run summary: every link ± 1σ, the checks, and (simulated) the truth."""
    links = data["links"]
    p, s = links["params"], links["sigma"]
    truth = data.get("truth")
    console.print("[bold]cell calibration[/]: every link ± 1σ"
                  + ("  (error vs simulator truth in σ)" if truth else ""))
    groups = (("head_T_downpixel", "down"), ("stage_T_uppixel", "up"),
              ("head_T_nozzle", "nozzle"), ("nozzle_T_tip", "runout"))
    console.print(f"  {'link':18s}{'':9s}{'value':>14s}{'1σ':>12s}"
                  + (f"{'error':>10s}" if truth else ""))
    for title, key in groups:
        for n in LINK_NAMES:
            if not n.startswith(key + "."):
                continue
            k = n.split(".")[1]
            v, sg = p[n], s[n]
            if k == "scale":
                v, label, sd = v * 1000, "scale µm/px", f"{sg * 1e6:.3g} nm/px"
            elif k == "theta":
                label, sd = "theta °", f"{sg:.2g}°"
            else:
                label, sd = f"{k} mm", f"{sg * 1000:.2f} µm"
            tail = ""
            if truth and truth["error_sigma"].get(n) is not None:
                tail = f"{truth['error_sigma'][n]:+9.1f}σ"
            console.print(f"  {title:18s}{label:12s}{v:12.6f}{sd:>12s}{tail}")
            title = ""
    mirror = f"head camera {'mirrored' if links['down_mirrored'] else 'not mirrored'}, " \
             f"bottom camera {'mirrored' if links['up_mirrored'] else 'not mirrored'}"
    console.print(f"  {mirror}; θ gain {data['theta_gain']:.5f}")
    console.print(f"  the slide's mark {np.hypot(*data['arm_mm']):.4f} mm from the θ axis")
    for lp in data["loop_closures"]:
        ok = "[green]ok[/]" if lp["ok"] else "[bold red]FAILED[/]"
        console.print(f"  loop closure {lp['name']}: {lp['norm_mm'] * 1000:.2f} µm "
                      f"({lp['mahalanobis']:.1f}σ, tolerance {lp['tolerance_mm'] * 1000:.1f} µm)"
                      f" {ok}")
    if data.get("slip_mm") is not None:
        console.print(f"  slide on the nozzle moved {data['slip_mm'] * 1000:.2f} µm during the "
                      "carry")
    for step in ("down", "up"):
        st = data["steps"][step]
        console.print(f"  step {step}: {st['points']} points, rms {st['rms_mm'] * 1000:.2f} µm, "
                      f"{st['rejected']} rejected")
    for w in data.get("warnings", []):
        console.print(f"[yellow]warning:[/] {w}")
    if data.get("rehearsal"):
        console.print("[bold yellow]REHEARSAL[/]: a real controller with simulated cameras: "
                      "the motion was tried, the links come from rendered images")
    if data["accepted"]:
        console.print(f"[bold green]OK[/]: wrote {path}")
    else:
        console.print(f"[bold red]NOT ACCEPTED[/] ({'; '.join(data['failed_checks'])}): "
                      f"wrote {path}")
