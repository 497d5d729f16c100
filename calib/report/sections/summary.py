"""Summary section: status, cell, camera, mark, transform, residuals, λ, rotation centre, truth."""

from __future__ import annotations

from typing import Any

from calib.calibration import Calibration
from calib.report.inputs import ReportInput
from calib.report.markup import esc, fmt

__all__ = ["summary"]


def summary(inp: ReportInput, notes: list[str]) -> str:
    """The summary table."""
    return "<h2>Summary</h2>" + _table(inp.cal)


def _misfit(mf: dict[str, Any] | None) -> str:
    """The misfit check: the residuals' size against the noise and what it assumed."""
    if not mf:
        return "not run"
    noise = mf.get("noise") or {}
    size = ("size not tested" if mf.get("ratio") is None else
            f"residuals {fmt(mf.get('ratio'), 1, 3)}x the noise (expected "
            f"{fmt(mf.get('expected_rms_mm'), 1000, 3)} µm RMS from "
            f"{noise.get('text', 'the configured noise')})")
    return f"{size}: " + ("ok" if mf.get("ok") else (mf.get("message") or "FAILED"))


def _motion(motion: dict[str, Any] | None) -> list[tuple[str, str]]:
    """The approach the points were taken with and the backlash measured (1σ)."""
    from calib.backlash import backlash_line

    if not motion or not motion.get("approach"):
        return []
    rows = [("approach", str(motion["approach"].get("text", "")))]
    line = backlash_line(motion.get("backlash"))
    if line:
        rows.append(("backlash", line.split(": ", 1)[1]))
    return rows


def _table(cal: Calibration) -> str:
    d = cal.data
    res = d.get("residuals") or {}
    cell = d.get("cell") or {}
    cam = d.get("camera") or {}
    mark = d.get("mark") or {}
    mount = d.get("mount") or {}
    name = f"{cal.transform.target}_T_pixel"
    mode = cal.mount_mode
    if mode == "camera_on_stage":
        mode += f" (fixed mark at {fmt(mount.get('fixed_mark_xy', [0, 0])[0])}, " \
                f"{fmt(mount.get('fixed_mark_xy', [0, 0])[1])} mm)"
    kv = [
        ("status", "accepted" if cal.accepted else
         "NOT ACCEPTED: " + "; ".join(cal.failed_checks or ["no reason recorded"])),
        ("cell", cell.get("name", "")), ("created", d.get("created", "")),
        ("camera", f"{cam.get('id', '')}  {cal.image_size[0]}×{cal.image_size[1]} px"
         if cal.image_size else cam.get("id", "")),
        ("mark", f"{mark.get('family', '')} id {mark.get('id')}, {mark.get('size_mm')} mm"),
        ("mount mode", mode), ("transform", f"{name} ({cal.model})"),
        ("mirrored", "yes (image handedness flipped against the stage)" if cal.mirrored
         else "no"),
        ("residuals", f"RMS {fmt(res.get('rms_mm'), 1000, 3)} µm, max "
         f"{fmt(res.get('max_mm'), 1000, 3)} µm over {res.get('n_inliers', '?')} inliers; "
         f"{res.get('n_rejected', 0)} rejected of {res.get('n_points', '?')}"),
        ("leave-one-out", f"RMS {fmt(res.get('loo_rms_mm'), 1000, 3)} µm, max "
         f"{fmt(res.get('loo_max_mm'), 1000, 3)} µm"),
        ("misfit check", _misfit(d.get("misfit"))),
        *_motion(d.get("motion")),
        ("config", f"{cell.get('config_file') or '—'} (sha256 "
         f"{str(cell.get('config_sha256') or '—')[:12]}…)"),
        ("calibration file", str(cal.path.resolve()) if cal.path else "—"),
    ]
    sc = d.get("scale_check")
    if sc:
        verdict = "ok" if sc.get("ok") else "CHECK"
        kv.append(("λ check", f"mark {fmt(sc.get('mark_side_px'), 1, 5)} px → "
                   f"{fmt(sc.get('scale_from_mark'), 1000, 6)} µm/px vs fit "
                   f"{fmt(sc.get('scale_fit'), 1000, 6)} µm/px "
                   f"({fmt(sc.get('relative_difference'), 100, 3, True)} %): {verdict}"))
    rc = cal.rotation_centre
    if rc is not None:
        kv.append(("rotation centre",
                   f"pixel ({rc.pixel[0]:.3f}, {rc.pixel[1]:.3f}) ± ({rc.pixel_sigma[0]:.2g}, "
                   f"{rc.pixel_sigma[1]:.2g}) px = stage ({rc.stage[0]:.5f}, "
                   f"{rc.stage[1]:.5f}) mm ± ({rc.stage_sigma[0] * 1000:.2g}, "
                   f"{rc.stage_sigma[1] * 1000:.2g}) µm; measured at stage "
                   f"({rc.measured_at[0]:.3f}, {rc.measured_at[1]:.3f}), radius "
                   f"{rc.radius_px:.1f} px, arc {rc.arc_deg:.0f}°"))
    else:
        kv.append(("rotation centre", "not measured (no θ points)"))
    tr = d.get("truth")
    if tr:
        if tr.get("corner_error_um"):
            kv.append(("vs simulated truth",
                       "error at the field corners " + ", ".join(
                           fmt(e, 1, 3) for e in tr["corner_error_um"]) + " µm"
                       + (" (predicted 1σ " + ", ".join(fmt(s, 1, 3) for s in sig) + " µm)"
                          if (sig := tr.get("corner_sigma_um")) else "")))
        z = ", ".join(f"{k} {v:+.2f}σ" for k, v in (tr.get("param_error_sigma") or {}).items()
                      if v is not None)
        if z:
            kv.append(("parameter errors", z))
    rows = "".join(f"<tr><td>{esc(k)}</td><td{' class=bad' if bad else ''}>{esc(v)}</td></tr>"
                   for k, v, bad in ((k, v, k == "status" and not cal.accepted)
                                     for k, v in kv))
    return f"<table class=kv id=summary>{rows}</table>"
