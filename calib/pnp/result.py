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
        "head_T_downpixel": f"calib cell {stamp}: step 'down' ({d['points']} points, "
                            f"{d.get('model', 'similarity')}, rms "
                            f"{d['rms_mm'] * 1000:.2f} µm)",
        "stage_T_uppixel": f"calib cell {stamp}: steps 'up' ({u['points']} points, "
                           f"{u.get('model', 'similarity')}, rms "
                           f"{u['rms_mm'] * 1000:.2f} µm), 'theta', 'pick'/'place'+'look'",
        "head_T_nozzle": f"calib cell {stamp}: steps 'pick', 'place'+'look', 'theta'",
        "nozzle_T_tip": (f"calib cell {stamp}: step 'tip' ({tip['points']} angles)" if tip
                         else "not measured (runout taken as 0)"),
    }


def solve_recording(cfg: Any, recording: Recording) -> tuple[Any, dict[str, Any]]:
    """Solve a finished recording; returns the solution and the calibration file's content."""
    from calib.pnp.remeasure import solve_through_lenses
    from calib.pnp.solve import solve_cell

    stamp = now_iso()

    def solve(obs: Any) -> Any:
        return solve_cell(obs, ransac_mm=cfg.fit.ransac_mm,
                          loop_tolerance_mm=cfg.tolerances.loop_mm,
                          slip_tolerance_mm=cfg.tolerances.slip_mm, model=cfg.fit.model)

    sol, remeasured = solve_through_lenses(cfg, recording, solve)
    if remeasured["note"] and remeasured["rounds"]:
        sol.warnings.append(f"lens re-measurement: {remeasured['note']}")
    links = sol.links.__class__(sol.links.values, sol.links.cov, sol.links.down_mirrored,
                                sol.links.up_mirrored, _provenance(sol.steps, stamp),
                                sol.links.lenses, sol.links.keystones)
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
    from calib.pnp.motion import motion_section

    motion = motion_section(cfg, recording, sol, failed)  # (approach, backlash, settle)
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
        "motion": motion,
        "accepted": not failed, "failed_checks": failed,
        "lens_remeasure": finite_json(remeasured),
    }
    if cfg.steps.up_second_z is not None:  # the bottom camera at two heights
        from calib.pnp.heights import fit_up_heights

        up = fit_up_heights(cfg, recording, lens=links.lens("up"))
        if up is not None:
            data["height_models"] = {"up": up}
    if cfg.spacer is not None:  # the head camera at two heights (the slide on a spacer)
        from calib.pnp.heights import fit_down_heights

        down = fit_down_heights(cfg, recording, lens=links.lens("down"),
                                stage_sigma_mm=float(data.get("stage_sigma_mm") or 0.0))
        if down is not None:
            data.setdefault("height_models", {})["down"] = down
    if cfg.is_simulated:
        from calib.pnp.simcell import truth_links

        t = truth_links(cfg)
        nl = len(LINK_NAMES)
        err = links.values[:nl] - t.values
        sig = np.sqrt(np.maximum(np.diag(links.cov), 0.0))[:nl]
        data["truth"] = {
            "values": t.values.tolist(), "params": t.params(),
            "lenses": _lens_truth(cfg, links),
            "error": {n: (math.degrees(e) if n.endswith("theta") else e)
                      for n, e in zip(LINK_NAMES, err.tolist(), strict=True)},
            "error_sigma": {n: (e / s if s > 0 else None)
                            for n, e, s in zip(LINK_NAMES, err.tolist(), sig.tolist(),
                                               strict=True)},
        }
    return sol, data


def _lens_truth(cfg: Any, links: Any) -> dict[str, Any]:
    """Per camera: the true lens and how far the fitted one (or none) is from it over the
    image: the largest and RMS difference of the ideal pixels, px (a simulated cell)."""
    from calib.pnp.config import lens_model

    out: dict[str, Any] = {}
    for cam, t in (("down", cfg.sim.head_camera), ("up", cfg.sim.bottom_camera)):
        true = lens_model(t.lens, (t.width, t.height))
        fitted = links.lens(cam)
        if true is None and fitted is None:
            continue
        u, v = np.meshgrid(np.linspace(0, t.width - 1, 17), np.linspace(0, t.height - 1, 13))
        raw = np.column_stack([u.ravel(), v.ravel()])
        want = raw if true is None else np.asarray(true.undistort(raw), float)
        got = raw if fitted is None else np.asarray(fitted.undistort(raw), float)
        # the plane map absorbs a scale, rotation and shift of the ideal pixels: compare
        # after the similarity that fits one to the other best
        from calib.fit import fit

        d = fit(got, want, "similarity").residual_norms
        out[cam] = {"true": None if true is None else true.to_dict(),
                    "fitted": None if fitted is None else fitted.to_dict(),
                    "max_px": float(d.max()), "rms_px": float(np.sqrt(np.mean(d**2)))}
    return out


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
    from calib.pnp.motion import motion_lines

    for line in motion_lines(data.get("motion")):
        console.print(f"  {line}")
    for step in ("down", "up"):
        st = data["steps"][step]
        fld = st.get("field")
        cover = (f", marks over {fld['width']:.0%} × {fld['height']:.0%} of the image"
                 if fld else "")
        console.print(f"  step {step}: {st['points']} points, {st.get('model', 'similarity')}"
                      f", rms {st['rms_mm'] * 1000:.2f} µm, {st['rejected']} rejected{cover}")
        ks = (links.get("keystones") or {}).get(step)
        if ks:
            console.print(f"    keystone (a tilted camera): u {ks['keystone_u']:+.3g} ± "
                          f"{ks['sigma']['keystone_u']:.2g}, v {ks['keystone_v']:+.3g} ± "
                          f"{ks['sigma']['keystone_v']:.2g} /px: the similarity alone is off "
                          f"by up to {st.get('keystone_max_mm', 0.0) * 1000:.1f} µm at the "
                          "image corners")
        lens = links.get("lenses", {}).get(step)
        if lens:
            ks = ", ".join(f"{c} {lens[c]:+.4f} ± {lens['sigma'][c]:.4f}"
                           for c in lens["fitted"] if c.startswith("k"))
            console.print(f"    lens: {ks}")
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
