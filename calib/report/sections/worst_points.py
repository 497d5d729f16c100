"""Worst points section: thumbnails of the points with the largest residuals."""

from __future__ import annotations

from calib.report.analysis import worst_points as _worst
from calib.report.inputs import ReportInput
from calib.report.markup import esc, fmt, img
from calib.report.thumbnails import thumbnail

__all__ = ["worst_points"]


def worst_points(inp: ReportInput, notes: list[str]) -> str:
    """Thumbnails of the worst points; a note when their images are gone."""
    worst = _worst(inp.cal.points)
    thumbs = [thumbnail(inp, p) for p in worst]
    gone = [p for p, (_, cap) in zip(worst, thumbs, strict=True)
            if cap.startswith("image not available")]
    if gone:
        src = (inp.cal.data.get("source") or {}).get("folder")
        where = ", ".join(dict.fromkeys([str(inp.folder.resolve())] + ([str(src)] if src else [])))
        notes.append(f"images of {len(gone)} of the {len(worst)} worst points not found "
                     f"(looked in {where}): moved or deleted? Their thumbnails are left out; "
                     "everything else comes from calibration.json.")
    parts = ["<h2>Worst points</h2><div class='grid thumbs' id=thumbs>"]
    for p, (b64, cap) in zip(worst, thumbs, strict=True):
        flag = "" if p.get("inlier") else " <span class=bad>outlier</span>"
        text = (f"point {esc(p['index'])}: |r| {fmt(p['residual_norm_mm'], 1000, 3)} µm{flag}"
                f"<br><span class=muted>{esc(cap)}</span>")
        if b64:
            parts.append("<figure>" + img(b64, f"point {p['index']}", f"thumb-{p['index']}",
                                          "thumb") + f"<figcaption>{text}</figcaption></figure>")
        else:
            parts.append(f"<figure><figcaption>{text}</figcaption></figure>")
    if not worst:
        parts.append("<p class=muted>No points.</p>")
    parts.append("</div><p class=muted>Green: detected border, circle on corner 0; orange "
                 "cross: detected centre; magenta circle: where the calibration puts the mark "
                 "for the recorded stage position.</p>")
    return "".join(parts)
