"""Skipped frames and the point table (outliers marked)."""

from __future__ import annotations

import math

from calib.calibration import Calibration
from calib.report.inputs import ReportInput
from calib.report.markup import esc, fmt

__all__ = ["skipped_frames", "points"]


def skipped_frames(inp: ReportInput, notes: list[str]) -> str:
    """The frames without a usable mark (nothing when there are none)."""
    skipped = inp.cal.data.get("skipped") or []
    if not skipped:
        return ""
    return (f"<h2>Skipped frames ({len(skipped)})</h2><table id=skipped>"
            + "".join(f"<tr><td class=l>{esc(s.get('image'))}</td><td class=l>"
                      f"{esc(s.get('reason'))}</td></tr>" for s in skipped)
            + "</table>")


def points(inp: ReportInput, notes: list[str]) -> str:
    """Every point: stage, pixel, residual, leave-one-out error, scatter, status."""
    return f"<h2>Points ({len(inp.cal.points)})</h2>" + _points_table(inp.cal)


def _points_table(cal: Calibration) -> str:
    rows = []
    for p in cal.points:
        used = bool(p.get("used"))
        inl = bool(p.get("inlier"))
        kind = p.get("kind", "")
        if used:
            status, cls = ("inlier", "") if inl else ("OUTLIER", "outlier")
        else:
            status, cls = (f"θ point ({'on circle' if inl else 'off circle'})", "theta")
        r = p.get("residual_mm") or [None, None]
        st = p.get("stage") or [None, None]
        uv = p.get("pixel") or [None, None]
        sc = p.get("scatter_px")
        scat = "—" if not sc else fmt(math.hypot(*[float(s) for s in sc]), 1, 2)
        rows.append(
            f"<tr class='{cls}'><td>{esc(p.get('index'))}</td><td class=l>{esc(kind)}</td>"
            f"<td>{fmt(st[0], 1, 7)}</td><td>{fmt(st[1], 1, 7)}</td>"
            f"<td>{fmt(p.get('theta'), 1, 4)}</td>"
            f"<td>{fmt(uv[0], 1, 7)}</td><td>{fmt(uv[1], 1, 7)}</td>"
            f"<td>{fmt(r[0], 1000, 3, True)}</td><td>{fmt(r[1], 1000, 3, True)}</td>"
            f"<td>{fmt(p.get('residual_norm_mm'), 1000, 3)}</td>"
            f"<td>{fmt(p.get('loo_error_mm'), 1000, 3)}</td><td>{scat}</td>"
            f"<td class=l>{esc(status)}</td></tr>")
    return ("<table id=points><tr><th>#</th><th class=l>kind</th><th>stage x [mm]</th>"
            "<th>stage y [mm]</th><th>θ [°]</th><th>u [px]</th><th>v [px]</th>"
            "<th>dx [µm]</th><th>dy [µm]</th><th>|r| [µm]</th><th>LOO [µm]</th>"
            "<th>scatter [px]</th><th class=l>status</th></tr>" + "".join(rows) + "</table>")
