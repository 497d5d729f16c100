"""Heights section: a calibration with a height model (``calibration.json`` ``height_model``;
a cell's ``height_models.down`` / ``.up``: :func:`cell_heights`).

Which heights were measured, the camera they give (focal length, working distance, tilt),
and the scale and the image centre's stage position against height with their 1σ band,
the measured heights marked and the heights beyond the model's reach shaded.
"""

from __future__ import annotations

import numpy as np

from calib.report.inputs import ReportInput
from calib.report.markup import esc, img
from calib.report.plots import _figure, _png

__all__ = ["heights"]  # (fig_heights, cell_heights: also the cell report's)


def fig_heights(hm: object) -> str:
    """Scale (µm/px) and the image centre's shift (µm) against height, ±1σ."""
    from calib.height import HeightModel

    assert isinstance(hm, HeightModel)
    lo = min(hm.heights)
    r_lo, r_hi = hm.reach_z
    span = r_hi - r_lo
    z = np.linspace(r_lo - 0.5 * span, r_hi + 0.5 * span, 61)
    c = np.array([[hm.camera.cx, hm.camera.cy]])
    scale = hm.scale_at(z) * 1000.0
    centre = hm.centre_at(z)
    shift = (centre - centre[np.argmin(np.abs(z - lo))]) * 1000.0
    sig = np.array([hm.sigma(c, zz)[0] for zz in z]) * 1000.0
    fig = _figure(9.6, 3.6)
    a1, a2 = fig.subplots(1, 2)
    a1.plot(z, scale, color="C0")
    a1.set_ylabel("scale at the image centre [µm/px]")
    a2.plot(z, shift[:, 0], color="C1", label="x")
    a2.plot(z, shift[:, 1], color="C2", label="y")
    a2.fill_between(z, shift[:, 0] - sig, shift[:, 0] + sig, color="C1", alpha=0.2,
                    label="±1σ (radial)")
    a2.fill_between(z, shift[:, 1] - sig, shift[:, 1] + sig, color="C2", alpha=0.2)
    a2.set_ylabel(f"image centre's stage position − at {lo:g} mm [µm]")
    a2.legend(loc="best", fontsize=8)
    for ax in (a1, a2):
        ax.set_xlabel("height z [mm]")
        for h in hm.heights:
            ax.axvline(h, color="k", lw=0.8, ls="--")
        ax.axvspan(z[0], r_lo, color="0.85", zorder=0)
        ax.axvspan(r_hi, z[-1], color="0.85", zorder=0)
        ax.grid(alpha=0.3)
    return _png(fig)


def heights(inp: ReportInput, notes: list[str]) -> str:
    """The height model, when the calibration has one."""
    hm = inp.cal.height_model
    if hm is None:
        return ""
    s = hm.summary()
    sig = {n: float(np.sqrt(hm.cov[i, i])) for i, n in enumerate(hm.param_names)}
    hs = ", ".join(f"{h:g}" for h in hm.heights)
    rows = [("measured at", f"{hs} mm"),
            ("focal length", f"{s['focal_px']:.1f} px ± {sig.get('f', float('nan')):.1f}"),
            ("working distance", f"{s['working_distance_mm']:.3f} mm (at {min(hm.heights):g} mm)"),
            ("tilt about X, Y", f"{s['tilt_x_deg']:+.3f}°, {s['tilt_y_deg']:+.3f}°"),
            ("camera looks", s["looking"]),
            ("not extrapolated within", f"[{hm.reach_z[0]:g}, {hm.reach_z[1]:g}] mm"),
            ("reprojection rms", f"{hm.rms_px:.3f} px over {hm.n_points} points")]
    table = "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in rows)
    return ("<h2 id='heights'>Heights</h2><table class=params>" + table + "</table>"
            "<figure style='max-width:980px'>"
            + img(fig_heights(hm), "scale and position against height", "fig-heights")
            + "<figcaption>The pinhole camera fitted at the measured heights (dashed): the "
            "scale at the image centre and where the image centre looks, against height; "
            "the band is the 1σ of the map there. Shaded: heights far outside the measured "
            "ones, where <code>pixel_to_stage(uv, z=...)</code> flags the result as "
            "extrapolated.</figcaption></figure>")


#: A cell's cameras with a height model: (key of height_models, title, how it was measured,
#: the operation that takes the height).
_CELL = (("down", "the head camera", "with the slide at its park place (steps <code>down</code>, "
          "<code>look</code>) and on the spacer (<code>downz</code>), put there by the nozzle",
          "<code>nozzle_over(board_mm=)</code> and <code>downpixel_to_stage(board_mm=)</code> "
          "map a point that far above {z:g} mm"),
         ("up", "the bottom camera", "with the slide on the nozzle (steps <code>up</code>, "
          "<code>upz</code>)", "<code>part_on_nozzle(part_mm=)</code> maps a part's mark seen "
          "that far below {z:g} mm"))


def cell_heights(d: dict) -> str:
    """The cell report's heights: each camera of ``height_models`` (its heights, focal length,
    working distance and tilt ± 1σ, reach, and the plot of :func:`fig_heights`)."""
    from calib.height import HeightModel
    from calib.pnp.heights import summary_sigma

    models = d.get("height_models") or {}
    out = []
    for key, title, how, op in _CELL:
        m = models.get(key)
        if m is None:
            continue
        hm = HeightModel.from_dict(m["model"], f"height_models.{key}")
        sm, sg = hm.summary(), summary_sigma(hm)
        fig_id = "fig-heights" if key == "up" else f"fig-heights-{key}"
        out.append(
            f"<h2 id='heights-{key}'>Heights: {esc(title)}</h2><p>Measured {how} at "
            f"{esc(', '.join(f'{h:g}' for h in hm.heights))} mm: focal length "
            f"{sm['focal_px']:.1f} px, working distance {sm['working_distance_mm']:.3f} ± "
            f"{sg['working_distance_mm']:.3f} mm, tilt {sm['tilt_x_deg']:+.3f}° ± "
            f"{sg['tilt_x_deg']:.3f}° about X, {sm['tilt_y_deg']:+.3f}° ± {sg['tilt_y_deg']:.3f}°"
            f" about Y, reprojection rms {hm.rms_px:.3f} px over {hm.n_points} points; flagged "
            f"as extrapolated outside [{hm.reach_z[0]:g}, {hm.reach_z[1]:g}] mm. "
            f"{op.format(z=float(m['z_cal']))} through it.</p><figure style='max-width:980px'>"
            + img(fig_heights(hm), f"{title}: scale and position against height", fig_id)
            + "</figure>")
    return "<div id='heights'>" + "".join(out) + "</div>" if out else ""
