"""The printed summary of a session or recalibration, for a person."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from calib.solve import Solution

__all__ = ["print_summary", "print_skipped", "misfit_line"]


def print_summary(console: Any, sol: Solution, path: Path | str | None, backup: Path | None,
                  timing: dict[str, float] | None = None) -> None:
    """Print the result of a session or recalibration for a person."""
    from rich.markup import escape
    from rich.table import Table

    d = sol.data
    r = sol.result
    frame = next(iter(d["transforms"]))
    console.print(f"\n[bold]{frame}[/]: model [bold]{d['model']}[/]"
                  f"{' (mirrored)' if d['mirrored'] else ''}, mount {d['mount']['mode']}")
    tab = Table(show_header=True, header_style="bold", box=None)
    tab.add_column("parameter")
    tab.add_column("value", justify="right")
    tab.add_column("1σ", justify="right")
    for k in ("x", "y", "theta_deg", "scale", "scale_x", "scale_y"):
        if k in ("scale_x", "scale_y") and d["model"] not in ("anisotropic", "affine",
                                                               "projective"):
            continue
        v, s = r.params[k], r.sigma.get(k, math.nan)
        unit = {"x": "mm", "y": "mm", "theta_deg": "°"}.get(k, "µm/px")
        f = 1000.0 if unit == "µm/px" else 1.0
        tab.add_row(escape(f"{k} [{unit}]"), f"{v * f:.6f}", f"{s * f:.2g}")  # not markup
    console.print(tab)
    lens = d.get("lens")
    if lens:
        sig = lens.get("sigma") or {}
        co = ", ".join(f"{k} {lens[k]:+.5f}" + (f" ± {sig[k]:.1g}" if sig.get(k) else "")
                       for k in lens.get("fitted", ()))
        disp = lens.get("displacement_px")
        console.print(f"lens (OpenCV, f {lens['fx']:g} px, c ({lens['cx']:g}, {lens['cy']:g})): "
                      f"{co}" + (f"; up to {disp:.1f} px in the image" if disp else ""))
        rem = lens.get("remeasure")
        if rem and rem.get("remeasured"):
            sh = [v for v in rem.get("centre_shift_rms_px", []) if v is not None]
            moved = f"; centres moved {sh[0]:.3g} px RMS, last {sh[-1]:.1g} px" if sh else ""
            shape = lens.get("shape")
            corners = (f"; refined with the corners of {shape['n_corner_points']} marks"
                       if shape else "")
            console.print(f"  marks re-measured through the fitted lens: {rem['kept']} "
                          f"round(s){'' if rem['converged'] else ' (not converged)'}{moved}"
                          f"{corners}")
    res = d["residuals"]
    loo = res["loo_rms_mm"]
    console.print(f"residuals: rms {res['rms_mm'] * 1000:.2f} µm, max {res['max_mm'] * 1000:.2f} "
                  f"µm over {res['n_inliers']} points; leave-one-out rms "
                  f"{'—' if loo is None else f'{loo * 1000:.2f} µm'}; "
                  f"{res['n_rejected']} rejected")
    rej = [p for p in d["points"] if p["used"] and not p["inlier"]]
    for p in rej:
        console.print(f"  [yellow]rejected[/] point {p['index']} at stage "
                      f"({p['stage'][0]:.3f}, {p['stage'][1]:.3f}): "
                      f"{p['residual_norm_mm'] * 1000:.1f} µm off")
    mf = d.get("misfit")
    if mf:
        console.print(misfit_line(mf))
    motion = d.get("motion") or {}
    if motion.get("approach"):
        from calib.backlash import backlash_line

        console.print(f"approach: {motion['approach']['text']}")
        line = backlash_line(motion.get("backlash"))
        if line:
            console.print(line)
    if sol.comparison is not None:
        console.print(f"model comparison: {d['model_comparison']['reason']}")
    rc = d["rotation_centre"]
    if rc:
        console.print(
            f"rotation centre: pixel ({rc['pixel'][0]:.2f}, {rc['pixel'][1]:.2f}) ± "
            f"({rc['pixel_sigma'][0]:.2g}, {rc['pixel_sigma'][1]:.2g}) px = stage "
            f"({rc['stage'][0]:.4f}, {rc['stage'][1]:.4f}) mm ± "
            f"({rc['stage_sigma'][0] * 1000:.2g}, {rc['stage_sigma'][1] * 1000:.2g}) µm"
        )
    sc = d["scale_check"]
    if sc:
        colour = "green" if sc["ok"] else "yellow"
        console.print(f"λ check: mark {sc['mark_side_px']:.1f} px → "
                      f"{sc['scale_from_mark'] * 1000:.4f} µm/px vs fit "
                      f"{sc['scale_fit'] * 1000:.4f} µm/px: [{colour}]"
                      f"{sc['relative_difference'] * 100:+.2f} %[/]")
    if d["skipped"]:
        print_skipped(console, d["skipped"])
    tr = d.get("truth")
    if tr:
        console.print("[bold]against the simulated ground truth:[/]")
        if "corner_error_um" in tr:
            errs = ", ".join(f"{e:.2f}" for e in tr["corner_error_um"])
            sig = ", ".join(f"{s:.2f}" for s in tr["corner_sigma_um"])
            ext = " extrapolated: beyond the marks" if all(tr.get("corner_extrapolated") or
                                                            [False]) else ""
            console.print(f"  error at the field corners: {errs} µm (predicted 1σ {sig} µm"
                          f"{';' + ext if ext else ''})")
        z = ", ".join(f"{k} {v:+.2f}σ" for k, v in tr["param_error_sigma"].items()
                      if v is not None)
        console.print(f"  parameter errors: {z}")
    for w in d["warnings"]:
        console.print(f"[yellow]warning:[/] {escape(w)}")
    if timing:
        console.print(_timing_line(timing))
    if backup is not None:
        console.print(f"previous calibration kept as [cyan]{backup}[/]")
    verdict = "[bold red]FAILED[/]" if sol.failed else "[bold green]OK[/]"
    if d.get("rehearsal"):
        console.print("[bold yellow]REHEARSAL:[/] the real stage with the simulated camera: "
                      "not a calibration of any camera (calib.load, export and check refuse "
                      "it unless asked)")
        verdict = "[bold yellow]REHEARSAL[/] " + verdict
    if (d.get("source") or {}).get("recording"):  # (calib.recalibrate.unfinished_session)
        verdict += " [yellow](from a session that is not finished: see the warning)[/]"
    where = f"wrote [cyan]{path}[/]" if path is not None else "not written (use --out FILE)"
    console.print(f"{verdict}: {where}")


def misfit_line(mf: dict[str, Any]) -> str:
    """The misfit check in one line: the residuals' size against the expected noise (and
    what that noise assumed), and the verdict."""
    from rich.markup import escape

    noise = mf.get("noise") or {}
    if mf.get("ratio") is None:
        size = "size not tested"
    else:
        size = (f"residuals {mf['ratio']:.2f}x the noise (expected "
                f"{mf['expected_rms_mm'] * 1000:.2f} µm RMS from {noise.get('text', '?')})")
    if mf.get("ok"):
        verdict = "[green]ok[/]"
    else:
        shapes = mf.get("structures") or []
        verdict = "[bold red]" + ("too large" if not shapes else f"structure: {shapes[0]['group']}"
                                  ) + "[/]"
    return f"misfit check: {escape(size)}: {verdict}"


def _timing_line(timing: dict[str, float]) -> str:
    """``acquisition W s for motion M s + settle + exposure (ratio R)``; on a real stage the
    motion time is the driver's prediction (said so), and an unknown one is not printed."""
    motion = timing.get("motion_s", math.nan)
    parts = []
    if math.isfinite(motion):
        label = " (predicted)" if timing.get("motion_predicted") else ""
        parts.append(f"motion {motion:.2f} s{label}")
    parts += [f"settle {timing['settle_s']:.2f} s", f"exposure {timing['exposure_s']:.2f} s"]
    line = f"acquisition {timing['wall_s']:.2f} s for " + " + ".join(parts)
    ratio = timing.get("ratio", math.nan)
    if math.isfinite(motion) and math.isfinite(ratio):
        line += f" (ratio {ratio:.3f})"
    n = int(timing.get("sight_points", 0) or 0)
    if n:
        fixed = float(timing.get("settle_fixed_s", math.nan))
        line += (f"; settled by sight at {n} points in {timing['sight_settle_s']:.2f} s "
                 f"(the fixed stage.settle_s: {fixed:.2f} s, "
                 f"{fixed - timing['sight_settle_s']:+.2f} s saved)")
    return line


def print_skipped(console: Any, skipped: list[dict[str, Any]], *, limit: int = 10) -> None:
    """The skipped frames, counted by reason, then each (up to ``limit``) with its reason."""
    from collections import Counter

    from rich.markup import escape

    from calib.observe import reason_text, skip_kind

    kinds = [s.get("kind") or skip_kind(str(s.get("reason", ""))) for s in skipped]
    counts = ", ".join(f"{n} {k}" for k, n in Counter(kinds).most_common())
    console.print(f"[yellow]{len(skipped)} frame(s) skipped[/]: {escape(counts)}")
    for s, kind in list(zip(skipped, kinds, strict=True))[:limit]:
        reason = reason_text(str(s.get("reason", "")))  # (older files: a class name first)
        detail = reason if kind in ("wrong id", "ambiguous", "unreadable", "other") else ""
        console.print(f"  {escape(str(s['image']))}: {kind}"
                      + (f" ({escape(detail[:160])})" if detail else ""))
    if len(skipped) > limit:
        console.print(f"  ... and {len(skipped) - limit} more (all in calibration.json, "
                      "`skipped`)")
