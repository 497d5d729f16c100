"""The report of a cell calibration (``calib cell``): one section per link and the loop closures.

:func:`write_cell_report` turns a ``calib cell`` folder (or its
``cell_calibration.json``) into ``cell_report.html``, self-contained like the session
report (same style sheet, plots embedded as PNG). Sections: acceptance and warnings;
``head_T_downpixel`` and ``stage_T_uppixel`` (values ± 1σ, the simulator's truth when
there is one, provenance, the step's residuals over the field of view); the θ axis and
``head_T_nozzle`` (from the pick and the place); ``nozzle_T_tip`` (the runout and the
tip's circle); the loop closures; the links' correlation matrix.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

import calib
from calib.errors import CalibrationFileError, RecordingError
from calib.pnp.geometry import LINK_NAMES
from calib.report.markup import CSS, esc, fmt, img
from calib.report.plots import _figure, _nice, _png

__all__ = ["write_cell_report", "build_cell_report", "REPORT_NAME"]

REPORT_NAME = "cell_report.html"

_LINKS = (
    ("head_T_downpixel", "down", "Head camera: head_T_downpixel",
     "Step <code>down</code>: the slide lies at its park place; the head camera visits a "
     "grid over it (camera on the stage). Origin of the head frame: the point the image "
     "centre sees."),
    ("stage_T_uppixel", "up", "Bottom camera: stage_T_uppixel",
     "Step <code>up</code>: the slide on the nozzle, θ = 0, over a grid; its translation "
     "follows from the θ axis (<code>theta</code>) and the nozzle offset."),
    ("head_T_nozzle", "nozzle", "Nozzle θ axis: head_T_nozzle",
     "Steps <code>pick</code> and <code>place</code> + <code>look</code>: where the head "
     "camera saw the slide before the pick and after the place, less the mark's arm from "
     "the θ axis (<code>theta</code>); the mean of the two, their difference is the loop "
     "closure <code>nozzle_offset</code>."),
    ("nozzle_T_tip", "runout", "Nozzle tip: nozzle_T_tip (runout)",
     "Step <code>tip</code>: the bare tip over the bottom camera at several θ; linear least "
     "squares with the known angles gives the axis and the tip's offset from it."),
)


def _load(where: str | Path) -> tuple[dict[str, Any], Path]:
    """(the file's contents, its folder), read and checked by ``CellCalibration.load``."""
    from calib.pnp.ops import CellCalibration

    p = Path(where)
    f = p / "cell_calibration.json" if p.is_dir() else p
    if not f.is_file():
        raise CalibrationFileError(f"{f}: no cell calibration here (run `calib cell`)")
    return CellCalibration.load(f, allow_rehearsal=True).meta, f.parent


def _points(folder: Path, kind: str) -> tuple[np.ndarray, np.ndarray]:
    uv, s = [], []
    for f in sorted((folder / "points").glob("p*.json")):
        r = json.loads(f.read_text(encoding="utf-8"))
        if r.get("kind") == kind and r.get("center") is not None:
            uv.append(r["center"])
            s.append([r["readback"]["x"], r["readback"]["y"]])
    return np.array(uv, float).reshape(-1, 2), np.array(s, float).reshape(-1, 2)


def _residual_plot(folder: Path, kind: str, title: str) -> str | None:
    """Residual arrows of a camera step over the image (µm, in the image's axes)."""
    from calib.fit import fit

    uv, s = _points(folder, kind)
    if len(uv) < 4:
        return None
    res = fit(uv, -s if kind == "down" else s, "similarity", ransac=0.05)
    r = res.residuals * 1000.0
    # stage residuals into the image's axes: rotate back by the map's rotation
    lin = res.transform.linear / res.transform.scale
    r_img = r @ np.linalg.inv(lin).T
    fig = _figure(5.4, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    span = max(float(np.ptp(uv[:, 0])), float(np.ptp(uv[:, 1])), 1.0)
    key = _nice(float(np.max(np.linalg.norm(r, axis=1))) or 1.0)
    k = 0.15 * span / key
    ax.quiver(uv[:, 0], uv[:, 1], r_img[:, 0] * k, r_img[:, 1] * k, angles="xy",
              scale_units="xy", scale=1.0, color="#1f5fa8", width=0.004)
    ax.scatter(uv[:, 0], uv[:, 1], s=9, c="k")
    ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")
    ax.set_title(f"{title}: residuals (arrow {key:g} µm = {0.15 * span:.0f} px)", fontsize=9)
    return _png(fig)


def _tip_plot(folder: Path, d: dict[str, Any]) -> str | None:
    uv, _ = _points(folder, "tip")
    if len(uv) < 3:
        return None
    lam = float(d["links"]["params"]["up.scale"])
    c = uv.mean(axis=0)
    p = (uv - c) * lam * 1000.0
    fig = _figure(3.6, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(p[:, 0], p[:, 1], "o-", color="#6b4e9b")
    ax.plot([0], [0], "k+")
    ax.set_aspect("equal")
    ax.set_xlabel("u offset [µm]")
    ax.set_ylabel("v offset [µm]")
    ax.invert_yaxis()
    ax.set_title("nozzle tip in the bottom image, per θ", fontsize=9)
    return _png(fig)


def _link_table(d: dict[str, Any], key: str) -> str:
    links = d["links"]
    truth = d.get("truth")
    rows = []
    for n in LINK_NAMES:
        if not n.startswith(key + "."):
            continue
        name = n.split(".")[1]
        v, s = links["params"][n], links["sigma"][n]
        unit, k = ("µm/px", 1000.0) if name == "scale" else ("°", 1.0) if name == "theta" \
            else ("mm", 1.0)
        sig = f"{fmt(s, 1000, 3)} µm" if unit == "mm" else f"{fmt(s, k, 3)} {unit}"
        cells = [f"<td class=l>{esc(name)}</td><td>{v * k:.6f} {unit}</td><td>{sig}</td>"]
        if truth:
            tv = truth["params"][n] * k
            es = truth["error_sigma"].get(n)
            cells.append(f"<td>{tv:.6f}</td><td>{fmt(es, 1, 2, signed=True)}σ</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    head = "<tr><th class=l>parameter</th><th>value</th><th>1σ</th>"
    if truth:
        head += "<th>simulator truth</th><th>error</th>"
    return f"<table>{head}</tr>{''.join(rows)}</table>"


def build_cell_report(d: dict[str, Any], folder: Path) -> str:
    """The HTML text of a cell calibration's report."""
    title = f"Cell calibration report — {(d.get('cell') or {}).get('name', '')} " \
            f"{d.get('created', '')}"
    if not d.get("accepted", False):
        title = "NOT ACCEPTED — " + title
    parts = [f"<!DOCTYPE html><html lang=en><head><meta charset='utf-8'><title>{esc(title)}"
             f"</title><style>{CSS}</style></head><body><h1>{esc(title)}</h1>"]
    if not d.get("accepted", False):
        parts.append("<div class=failed id=not-accepted><b>NOT ACCEPTED</b>:<ul>"
                     + "".join(f"<li>{esc(w)}</li>" for w in d.get("failed_checks", []))
                     + "</ul></div>")
    parts += [f"<div class=warn>{esc(w)}</div>" for w in d.get("warnings", [])]
    prov = d["links"].get("provenance", {})
    for link, key, heading, how in _LINKS:
        parts.append(f"<h2 id='{link}'>{esc(heading)}</h2><p>{how}</p>")
        parts.append(_link_table(d, key))
        parts.append(f"<p class=muted>provenance: {esc(prov.get(link, '—'))}</p>")
        figs = []
        if key in ("down", "up"):
            st = d["steps"][key]
            parts.append(f"<p>{st['points']} points, rms {fmt(st['rms_mm'], 1000, 3)} µm, max "
                         f"{fmt(st['max_mm'], 1000, 3)} µm, {st['rejected']} rejected, "
                         f"{'mirrored' if st['mirrored'] else 'not mirrored'}; camera model "
                         f"{esc(st.get('model', 'similarity'))}.</p>")
            ks = (d["links"].get("keystones") or {}).get(key)
            if ks:
                parts.append(
                    f"<p>keystone (the camera is tilted off square to the plane): "
                    f"keystone_u {ks['keystone_u']:+.3g} ± {ks['sigma']['keystone_u']:.2g}, "
                    f"keystone_v {ks['keystone_v']:+.3g} ± {ks['sigma']['keystone_v']:.2g} "
                    f"/px about ({ks['centre_px'][0]:g}, {ks['centre_px'][1]:g}) px; the "
                    "similarity above is the map at the image centre, off by up to "
                    f"{fmt(st.get('keystone_max_mm', 0.0), 1000, 2)} µm at the corners "
                    "without the keystone.</p>")
            f = _residual_plot(folder, key, heading.split(":")[0])
            if f:
                figs.append(img(f, f"{key} residuals", f"fig-{key}"))
        if key == "nozzle":
            th = d["steps"]["theta"]
            parts.append(f"<p>θ axis in the bottom image at ({th['center_px'][0]:.2f}, "
                         f"{th['center_px'][1]:.2f}) px; the slide's mark turns on a circle of "
                         f"{th['radius_px']:.1f} px (rms {fmt(th['rms_px'], 1, 3)} px) by "
                         f"{d['theta_gain']:.5f}° per commanded degree; its arm from the axis "
                         f"at θ = 0: ({d['arm_mm'][0]:.4f}, {d['arm_mm'][1]:.4f}) mm.</p>")
        if key == "runout":
            tip = d["steps"].get("tip")
            if tip:
                parts.append(f"<p>runout {tip['runout_um']:.1f} µm over {tip['points']} "
                             "angles.</p>")
                f = _tip_plot(folder, d)
                if f:
                    figs.append(img(f, "tip circle", "fig-tip"))
            else:
                parts.append("<p class=bad>not measured (runout taken as 0)</p>")
        if figs:
            parts.append("<div class=grid>" + "".join(f"<figure>{x}</figure>" for x in figs)
                         + "</div>")
    parts.append("<h2 id='loop-closures'>Loop closures</h2><p>A link measured twice: the "
                 "difference, and how many σ of its predicted uncertainty it is.</p><table>"
                 "<tr><th class=l>loop</th><th>Δx µm</th><th>Δy µm</th><th>|Δ| µm</th>"
                 "<th>σ</th><th>tolerance µm</th><th></th><th class=l>what</th></tr>")
    for lp in d.get("loop_closures", []):
        ok = "<span class=ok>ok</span>" if lp["ok"] else "<span class=bad>FAILED</span>"
        parts.append(f"<tr><td class=l>{esc(lp['name'])}</td>"
                     f"<td>{fmt(lp['delta_mm'][0], 1000, 3)}</td>"
                     f"<td>{fmt(lp['delta_mm'][1], 1000, 3)}</td>"
                     f"<td>{fmt(lp['norm_mm'], 1000, 3)}</td><td>{fmt(lp['mahalanobis'], 1, 2)}"
                     f"</td><td>{fmt(lp['tolerance_mm'], 1000, 3)}</td><td>{ok}</td>"
                     f"<td class=l>{esc(lp['what'])}</td></tr>")
    parts.append("</table>")
    if d.get("slip_mm") is not None:
        parts.append(f"<p>The slide moved {fmt(d['slip_mm'], 1000, 3)} µm on the nozzle during "
                     "the carry (step <code>slip</code>).</p>")
    from calib.report.sections.heights import cell_heights

    parts.append(cell_heights(d))  # each camera measured at two heights
    cov = np.asarray(d["links"]["cov"], float)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    names = list(d["links"].get("names", LINK_NAMES))  # (the lenses' coefficients too)
    parts.append("<h2 id='correlation'>Correlation of the links</h2><table><tr><th></th>"
                 + "".join(f"<th>{esc(n)}</th>" for n in names) + "</tr>")
    for i, n in enumerate(names):
        cells = "".join(f"<td>{'—' if not math.isfinite(c) else f'{c:+.2f}'}</td>"
                        for c in corr[i])
        parts.append(f"<tr><th class=l>{esc(n)}</th>{cells}</tr>")
    parts.append(f"</table><p class=muted>calib {esc(calib.__version__)}; pixels follow "
                 "OpenCV (centre of the top-left pixel = (0, 0)); stage in mm.</p>"
                 "</body></html>\n")
    return "".join(parts)


def write_cell_report(where: str | Path, out: str | Path | None = None) -> Path | None:
    """Write ``cell_report.html`` for a ``calib cell`` folder (or its calibration file).

    The rule of every output (:mod:`calib.output`, see :func:`calib.report.write_report`);
    None is returned for standard output (``-``).

    Raises
    ------
    CalibrationFileError
        No readable cell calibration there.
    RecordingError
        The report cannot be written there.
    """
    from calib.output import check_output, write_output

    d, folder = _load(where)
    src = Path(where) / "cell_calibration.json" if Path(where).is_dir() else Path(where)
    target = check_output(out if out is not None else folder / REPORT_NAME, reads=[src],
                          recordings=[folder], example=REPORT_NAME, error=RecordingError)
    write_output(target, build_cell_report(d, folder), error=RecordingError)
    return target.path
