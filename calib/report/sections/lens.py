"""Lens section: the fitted distortion field over the image, and the residuals before/after.

Shown for a calibration with a lens model (``calibration.json`` ``lens``), and for one
whose misfit check found the residuals' shape of a lens (then only the residuals of
the plane model, with what the check said).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.calibration import Calibration
from calib.report.inputs import ReportInput
from calib.report.markup import esc, img
from calib.report.plots import _figure, _fov, _nice, _png

__all__ = ["distortion", "before_after"]

FloatArray = NDArray[np.float64]


def _pairs(cal: Calibration) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]] | None:
    pts = [p for p in cal.points if p.get("used") and p.get("pixel") is not None]
    if len(pts) < 3:
        return None
    uv = np.array([p["pixel"] for p in pts], dtype=float)
    stage = np.array([p["stage"] for p in pts], dtype=float)
    inl = np.array([bool(p.get("inlier")) for p in pts])
    from calib import mount as _mount

    return uv, _mount.fit_targets(cal.mount_mode, stage, cal.fixed_mark_xy), inl


def fig_distortion(cal: Calibration) -> str | None:
    """The lens's displacement raw − undistorted (px) over the image, with the points."""
    lens, size = cal.lens, cal.image_size
    if lens is None or size is None:
        return None
    w, h = size
    nu, nv = 17, max(2, round(17 * h / w))
    gu, gv = np.meshgrid(np.linspace(0, w - 1, nu), np.linspace(0, h - 1, nv))
    g = np.column_stack([gu.ravel(), gv.ravel()])
    d = g - lens.undistort(g, strict=False)
    mag = np.hypot(d[:, 0], d[:, 1])
    fig = _figure(5.7, 4.9)
    ax = fig.add_subplot()
    _fov(ax, size, g)
    fu, fv = np.meshgrid(np.linspace(0, w - 1, 65),
                         np.linspace(0, h - 1, max(2, round(65 * h / w))))
    f = np.column_stack([fu.ravel(), fv.ravel()])
    fm = np.hypot(*(f - lens.undistort(f, strict=False)).T).reshape(fu.shape)
    im = ax.imshow(fm, extent=(-0.5, w - 0.5, h - 0.5, -0.5), origin="upper", cmap="magma_r",
                   interpolation="bilinear", alpha=0.8)
    fig.colorbar(im, ax=ax, label="distortion |raw − undistorted| [px]", shrink=0.85)
    ref = float(np.nanmax(mag)) if np.isfinite(mag).any() else 1.0
    key = _nice(ref / 2)
    scale = 0.08 * w / max(ref, 1e-12)  # the longest arrow ≈ 8 % of the width
    q = ax.quiver(g[:, 0], g[:, 1], d[:, 0] * scale, d[:, 1] * scale, angles="xy",
                  scale_units="xy", scale=1.0, color="0.15", width=0.003)
    ax.quiverkey(q, 0.80, 1.025, key * scale, f"{key:g} px", labelpos="E", coordinates="axes")
    pr = _pairs(cal)
    if pr is not None:
        uv, _, inl = pr
        ax.plot(uv[inl, 0], uv[inl, 1], "o", mfc="white", mec="tab:blue", ms=5,
                label="measured points")
        if (~inl).any():
            ax.plot(uv[~inl, 0], uv[~inl, 1], "x", color="tab:red", ms=8, mew=2,
                    label="rejected")
        fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncols=2,
                   fontsize=8, frameon=False)
    ax.set_title(f"lens distortion (arrows ×{scale:.2g})", loc="left", fontsize=10)
    return _png(fig)


def _plane_fit(cal: Calibration, uv: FloatArray, tgt: FloatArray, inl: NDArray[np.bool_]
               ) -> Any:
    """The best plane model (no lens) on the same inliers: the 'before'."""
    from calib.errors import CalibError
    from calib.fit import compare_models

    try:
        c = compare_models(uv[inl], tgt[inl], ["similarity", "affine", "projective"],
                           same_units=False)
    except CalibError:
        return None
    return c.results[c.recommended]


def _quiver(ax: Any, cal: Calibration, uv: FloatArray, r_mm: FloatArray,
            apply: Any, px_per_um: float, colour: str, title: str) -> Any:
    """Residual arrows (µm, in the image's axes) at the points."""
    from calib.report.analysis import residuals_in_image_axes

    class _Map:  # residuals_in_image_axes differentiates .apply
        def __init__(self, f: Any) -> None:
            self.apply = f

    d_um = residuals_in_image_axes(_Map(apply), uv, r_mm)
    _fov(ax, cal.image_size, uv)
    q = ax.quiver(uv[:, 0], uv[:, 1], d_um[:, 0], d_um[:, 1], angles="xy", scale_units="xy",
                  scale=1.0 / px_per_um, color=colour, width=0.005)
    ax.plot(uv[:, 0], uv[:, 1], ".", color="0.2", ms=3)
    rms = float(np.sqrt(np.mean(np.sum(r_mm * r_mm, axis=1)))) * 1000
    ax.set_title(f"{title}: rms {rms:.3g} µm", loc="left", fontsize=9)
    return q


def fig_residuals_before_after(cal: Calibration) -> tuple[str, str, float, float] | None:
    """Residual quivers of the best plane model (before) and of the lens model (after).

    Returns (png, plane model name, rms before µm, rms after µm), on one arrow scale.
    """
    pr = _pairs(cal)
    if pr is None or cal.lens is None:
        return None
    uv, tgt, inl = pr
    before = _plane_fit(cal, uv, tgt, inl)
    if before is None:
        return None
    u_in, t_in = uv[inl], tgt[inl]
    r_before = t_in - before.predict(u_in)
    if cal.mount_mode == "camera_on_stage":
        r_after = t_in - cal.transform.apply(cal.undistort(u_in))
    else:
        r_after = t_in - cal.pixel_to_stage(u_in)
    w = (cal.image_size or (float(uv[:, 0].max()) + 50, 0))[0]
    ref = float(np.max(np.hypot(*r_before.T))) * 1000
    px_per_um = 0.10 * w / max(ref, 1e-12)
    fig = _figure(9.6, 4.3)
    a1, a2 = fig.subplots(1, 2)
    q = _quiver(a1, cal, u_in, r_before, before.predict, px_per_um, "tab:red",
                f"before: {before.model}")
    _quiver(a2, cal, u_in, r_after,
            (lambda p: cal.transform.apply(cal.undistort(p))), px_per_um, "tab:blue",
            f"after: {cal.model}")
    key = _nice(ref / 2)
    a1.quiverkey(q, 0.75, 1.07, key, f"{key:g} µm", labelpos="E", coordinates="axes")
    rb = float(np.sqrt(np.mean(np.sum(r_before**2, axis=1)))) * 1000
    ra = float(np.sqrt(np.mean(np.sum(r_after**2, axis=1)))) * 1000
    return _png(fig), before.model, rb, ra


def how_measured(block: dict) -> str:
    """A sentence on the lens iteration and the shape term of a lens block ('' if neither)."""
    out = ""
    rem = block.get("remeasure") or {}
    if rem.get("remeasured"):
        sh = [v for v in rem.get("centre_shift_rms_px") or [] if v is not None]
        moved = (f" (the centres moved {sh[0]:.3g} px RMS, in the last {sh[-1]:.1g} px)"
                 if sh else "")
        out += (f" The marks were re-measured through the fitted lens {rem.get('kept', 0)} "
                f"time(s){moved}" + ("" if rem.get("converged") else ", not converged") + ".")
    shape = block.get("shape") or {}
    if shape.get("n_corner_points"):
        cs = shape.get("corner_sigma_px")
        out += (f" The fit was refined with the corners of {shape['n_corner_points']} marks"
                + (f" (corner scatter {cs:.3g} px, 1σ per axis)" if cs is not None else "")
                + ".")
    return out


def distortion(inp: ReportInput, notes: list[str]) -> str:
    """The fitted lens: coefficients with 1σ and the distortion field plot."""
    cal = inp.cal
    lens = cal.lens
    if lens is None:
        return ""
    block = cal.data.get("lens") or {}
    sig = block.get("sigma") or {}
    coeffs = ", ".join(
        f"{k} = {getattr(lens, k):.4g}" + (f" ± {sig[k]:.2g}" if sig.get(k) is not None else "")
        for k in ("k1", "k2", "p1", "p2", "k3") if k in (block.get("fitted") or []) or
        getattr(lens, k) != 0.0)
    fitted = block.get("fitted") or []
    if "cx" in fitted:
        pp = (f"principal point ({lens.cx:.2f} ± {sig.get('cx') or float('nan'):.2g}, "
              f"{lens.cy:.2f} ± {sig.get('cy') or float('nan'):.2g}) px (fitted with the "
              "marks' corners)")
    else:
        pp = f"principal point ({lens.cx:g}, {lens.cy:g}) px (fixed)"
    head = (f"<h2>Lens distortion</h2><p>OpenCV's model: f = {lens.fx:g} px (nominal, a "
            f"gauge), {esc(pp)}, {esc(coeffs)}; "
            f"plane map {esc(block.get('base', ''))}. Largest distortion in the image "
            f"{lens.displacement_px(cal.image_size) if cal.image_size else float('nan'):.2f} "
            f"px.{esc(how_measured(block))}</p>")
    png = fig_distortion(cal)
    if png is None:
        return head + "<p class=muted>No image size: no distortion plot.</p>"
    return (head + "<figure>" + img(png, "lens distortion field", "fig-distortion")
            + "<figcaption>Where the fitted lens moves an ideal image point (raw − "
            "undistorted, px; colour: its length), with the measured points: the field "
            "is measured where the points are and extrapolated beyond them."
            "</figcaption></figure>")


def before_after(inp: ReportInput, notes: list[str]) -> str:
    """Residuals of the best plane model next to those of the lens model."""
    out = fig_residuals_before_after(inp.cal)
    if out is None:
        return ""
    png, plane, rb, ra = out
    return ("<h2>Residuals without and with the lens</h2><figure style='max-width:980px'>"
            + img(png, "residuals before and after the lens model", "fig-before-after")
            + f"<figcaption>The same inlier points fitted by the best plane model "
            f"({esc(plane)}, rms {rb:.3g} µm: the arrows grow with the radius, the lens's "
            f"signature) and by the lens model (rms {ra:.3g} µm), on one arrow scale, in "
            "the image's axes.</figcaption></figure>")
