"""Parameters section (values with 1σ) and the model comparison table."""

from __future__ import annotations

from calib.calibration import Calibration
from calib.report.inputs import ReportInput
from calib.report.markup import esc, fmt

__all__ = ["parameters", "model_comparison"]


def parameters(inp: ReportInput, notes: list[str]) -> str:
    """The fitted parameters with their 1σ."""
    return "<h2>Parameters (1σ)</h2>" + _params_table(inp.cal)


def model_comparison(inp: ReportInput, notes: list[str]) -> str:
    """The models compared (RMS, max, AIC, BIC) and which was recommended and used."""
    return "<h2>Model comparison</h2>" + _comparison_table(inp.cal)


_PARAM_UNITS = {"x": ("mm", 1.0), "y": ("mm", 1.0), "theta_deg": ("°", 1.0),
                "scale": ("µm/px", 1000.0), "scale_x": ("µm/px", 1000.0),
                "scale_y": ("µm/px", 1000.0)}


def _params_table(cal: Calibration) -> str:
    rows = []
    keys = ["x", "y", "theta_deg", "scale"]
    if cal.model in ("anisotropic", "affine", "projective"):
        keys += ["scale_x", "scale_y"]
    keys += [k for k in cal.params if k not in _PARAM_UNITS]
    pars = cal.params
    for k in keys:
        if k not in pars:
            continue
        unit, f = _PARAM_UNITS.get(k, ("", 1.0))
        p = pars[k]
        rows.append(f"<tr><td class=l>{esc(k)}</td><td>{fmt(p.value, f, 10)}</td>"
                    f"<td>{fmt(p.sigma, f, 2)}</td><td class=l>{esc(unit)}</td></tr>")
    return ("<table id=params><tr><th class=l>parameter</th><th>value</th><th>1σ</th>"
            "<th class=l>unit</th></tr>" + "".join(rows) + "</table>")


def _comparison_table(cal: Calibration) -> str:
    mc = cal.data.get("model_comparison")
    if not mc:
        return "<p class=muted>No model comparison recorded.</p>"
    rows = []
    for r in mc.get("rows", []):
        best = r.get("model") == mc.get("recommended")
        chosen = r.get("model") == cal.model
        mark = ("recommended" if best else "") + (", used" if chosen and best else
                                                   "used" if chosen else "")
        rows.append(f"<tr class='{'best' if chosen else ''}'><td class=l>{esc(r.get('model'))}</td>"
                    f"<td>{esc(r.get('k'))}</td><td>{fmt(r.get('rms'), 1000, 4)}</td>"
                    f"<td>{fmt(r.get('max'), 1000, 4)}</td><td>{fmt(r.get('aic'), 1, 6)}</td>"
                    f"<td>{fmt(r.get('bic'), 1, 6)}</td><td class=l>{esc(mark)}</td></tr>")
    return ("<table id=models><tr><th class=l>model</th><th>k</th><th>RMS [µm]</th>"
            "<th>max [µm]</th><th>AIC</th><th>BIC</th><th class=l></th></tr>" + "".join(rows)
            + "</table><p class=muted style='max-width:520px'>"
            f"{esc(mc.get('reason', ''))} (requested: {esc(mc.get('requested', '?'))})</p>")
