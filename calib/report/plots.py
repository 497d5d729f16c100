"""The report's figures: matplotlib (Agg) plots as base64 PNG text."""

from __future__ import annotations

import base64
import io
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.calibration import Calibration
from calib.report.analysis import residuals_in_image_axes, sigma_grid

__all__ = ["fig_quiver", "fig_histogram", "fig_sigma", "fig_history", "history_time_span"]

FloatArray = NDArray[np.float64]


def _figure(w_in: float, h_in: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _nice(x: float) -> float:
    """A round number (1, 2, 5 × 10^k) close to x."""
    if not x > 0 or not math.isfinite(x):
        return 1.0
    e = math.floor(math.log10(x))
    m = x / 10**e
    return (1.0 if m < 1.5 else 2.0 if m < 3.5 else 5.0 if m < 7.5 else 10.0) * 10**e


def _fov(ax: Any, size: tuple[int, int] | None, pix: FloatArray) -> tuple[float, float]:
    if size is not None:
        w, h = float(size[0]), float(size[1])
    else:
        w, h = float(pix[:, 0].max() + 50), float(pix[:, 1].max() + 50)
    ax.add_patch(_rect(w, h))
    ax.set_xlim(-0.5 - 0.02 * w, w - 0.5 + 0.02 * w)
    ax.set_ylim(h - 0.5 + 0.02 * h, -0.5 - 0.02 * h)  # image v grows down
    ax.set_aspect("equal")
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")
    return w, h


def _rect(w: float, h: float) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle((-0.5, -0.5), w, h, fill=False, ec="0.3", lw=1.0, ls="--")


def fig_quiver(cal: Calibration) -> str | None:
    """Residual arrows over the field of view (base64 PNG)."""
    pts = [p for p in cal.points if p.get("used") and p.get("residual_mm") is not None]
    if not pts:
        return None
    uv = np.array([p["pixel"] for p in pts], dtype=float)
    r = np.array([p["residual_mm"] for p in pts], dtype=float)
    inl = np.array([bool(p.get("inlier")) for p in pts])
    d_um = residuals_in_image_axes(cal.transform, uv, r)
    lengths = np.linalg.norm(d_um, axis=1)
    fig = _figure(5.7, 4.9)
    ax = fig.add_subplot()
    w, h = _fov(ax, cal.image_size, uv)
    ref = float(np.max(lengths[inl])) if inl.any() else float(lengths.max())
    key = _nice(ref)
    px_per_um = 0.12 * w / max(ref, 1e-12)  # the longest inlier arrow ≈ 12 % of the width
    cap = 3.0 * ref
    shown = d_um * np.minimum(1.0, cap / np.maximum(lengths, 1e-300))[:, None]
    q = ax.quiver(uv[inl, 0], uv[inl, 1], shown[inl, 0], shown[inl, 1], angles="xy",
                  scale_units="xy", scale=1.0 / px_per_um, color="tab:blue", width=0.004,
                  label="inlier")
    if (~inl).any():
        ax.quiver(uv[~inl, 0], uv[~inl, 1], shown[~inl, 0], shown[~inl, 1], angles="xy",
                  scale_units="xy", scale=1.0 / px_per_um, color="tab:red", width=0.005,
                  label="outlier (rejected)")
        for (u, v), L in zip(uv[~inl], lengths[~inl], strict=True):
            ax.annotate(f"{L:.1f} µm", (u, v), xytext=(4, -6), textcoords="offset points",
                        color="tab:red", fontsize=8)
    ax.plot(uv[:, 0], uv[:, 1], ".", color="0.2", ms=3)
    th = [p for p in cal.points if p.get("kind") == "theta" and not p.get("used")]
    if th:
        tuv = np.array([p["pixel"] for p in th], dtype=float)
        ax.plot(tuv[:, 0], tuv[:, 1], "^", mfc="none", color="tab:purple", ms=6,
                label="θ points (not in the xy fit)")
    rc = cal.rotation_centre
    if rc is not None:
        ax.plot(*rc.pixel, "+", color="tab:purple", ms=14, mew=2, label="rotation centre")
    ax.quiverkey(q, 0.80, 1.025, key, f"{key:g} µm", labelpos="E", coordinates="axes")
    ax.set_title("residuals (measured − fitted)", loc="left", fontsize=10)
    # below the plot, not over the arrows (constrained layout makes room)
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncols=4,
               fontsize=8, frameon=False)
    return _png(fig)


def fig_histogram(cal: Calibration) -> str | None:
    """Histogram of residual lengths, µm (base64 PNG)."""
    pts = [p for p in cal.points if p.get("used") and p.get("residual_norm_mm") is not None]
    if not pts:
        return None
    n = np.array([p["residual_norm_mm"] for p in pts], dtype=float) * 1000
    inl = np.array([bool(p.get("inlier")) for p in pts])
    fig = _figure(5.7, 3.0)
    ax = fig.add_subplot()
    top = float(n[inl].max()) if inl.any() else float(n.max())
    bins = np.linspace(0.0, top * 1.05 + 1e-12, 21)
    ax.hist(n[inl], bins=bins, color="tab:blue", alpha=0.8, label=f"inliers ({inl.sum()})")
    if (~inl).any():
        over = np.minimum(n[~inl], bins[-1] * 0.999)
        ax.hist(over, bins=bins, color="tab:red", alpha=0.8,
                label=f"outliers ({(~inl).sum()}, clipped at the right edge)")
    rms = cal.rms * 1000
    if math.isfinite(rms):
        ax.axvline(rms, color="k", ls="--", lw=1, label=f"RMS {rms:.3g} µm")
    ax.set_xlabel("residual length [µm]")
    ax.set_ylabel("points")
    from matplotlib.ticker import MaxNLocator

    ax.yaxis.set_major_locator(MaxNLocator(integer=True))  # counts: no "2.5 points"
    ax.legend(fontsize=8)
    return _png(fig)


def fig_sigma(cal: Calibration) -> tuple[str, str] | None:
    """The predicted 1σ map with the points (base64 PNG, how it was computed)."""
    g = sigma_grid(cal)
    if g is None:
        return None
    u, v, s, how = g
    s_um = s * 1000
    fig = _figure(5.7, 4.6)
    ax = fig.add_subplot()
    pix = np.array([p["pixel"] for p in cal.points], dtype=float).reshape(-1, 2)
    _fov(ax, cal.image_size, pix if len(pix) else np.array([[u[-1], v[-1]]]))
    du, dv = (u[1] - u[0]) / 2, (v[1] - v[0]) / 2
    im = ax.imshow(s_um, extent=(u[0] - du, u[-1] + du, v[-1] + dv, v[0] - dv),
                   origin="upper", cmap="viridis", interpolation="bilinear")
    lo, hi = float(np.nanmin(s_um)), float(np.nanmax(s_um))
    if hi > lo * 1.001:
        cs = ax.contour(u, v, s_um, levels=6, colors="white", linewidths=0.7)
        ax.clabel(cs, fmt=lambda x: f"{x:.3g}", fontsize=7)
    fig.colorbar(im, ax=ax, label="predicted 1σ position error [µm]", shrink=0.85)
    _extrapolated_zone(ax, cal, u, v)
    used = [p for p in cal.points if p.get("used")]
    if used:
        a = np.array([p["pixel"] for p in used], dtype=float)
        ok = np.array([bool(p.get("inlier")) for p in used])
        ax.plot(a[ok, 0], a[ok, 1], "o", mfc="white", mec="k", ms=5, label="measured (inlier)")
        if (~ok).any():
            ax.plot(a[~ok, 0], a[~ok, 1], "x", color="tab:red", ms=8, mew=2,
                    label="rejected")
        fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncols=2,
                   fontsize=8, frameon=False)
    ax.set_title("predicted 1σ error of the map over the field of view", loc="left",
                 fontsize=10)
    return _png(fig), how


def _extrapolated_zone(ax: Any, cal: Calibration, u: Any, v: Any) -> None:
    """Hatch the image beyond the marks' reach (their convex hull): extrapolated."""
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path

    from calib.sigmamap import SigmaMap

    reach = SigmaMap(cal.data.get("sigma_map"), cal.points).reach
    x0, x1, y0, y1 = u[0], u[-1], v[0], v[-1]
    outer = [(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)]
    inner = [] if reach is None else [tuple(p) for p in np.asarray(reach)[::-1]]
    if inner:  # the hull as a hole, wound the other way round
        area = sum(a[0] * b[1] - b[0] * a[1] for a, b in zip(inner, inner[1:] + inner[:1],
                                                             strict=True))
        if area > 0:
            inner = inner[::-1]
        inner.append(inner[0])
    codes = ([Path.MOVETO] + [Path.LINETO] * 3 + [Path.CLOSEPOLY]
             + ([Path.MOVETO] + [Path.LINETO] * (len(inner) - 2) + [Path.CLOSEPOLY]
                if inner else []))
    ax.add_patch(PathPatch(Path(outer + inner, codes), facecolor="none", edgecolor="white",
                           hatch="///", lw=0.0, alpha=0.6,
                           label="extrapolated: beyond the marks (σ with the model's "
                                 "uncertainty)"))


def fig_history(entries: Sequence[dict[str, Any]],
                older: Sequence[dict[str, Any]] = ()) -> str | None:
    """Drift over time from the check history (base64 PNG).

    ``older``: checks made against an earlier calibration (before a re-fit), drawn in
    grey and labelled so. The time axis spans the checks with a margin (at least a
    minute either side), never a fixed hour.
    """
    import matplotlib.dates as mdates

    from calib.drift import history_arrays

    a = history_arrays(entries)
    b = history_arrays(older)
    if not a["time"] and not b["time"]:
        return None
    t = a["time"]
    fig = _figure(5.7, 3.0)
    ax = fig.add_subplot()
    if b["time"]:
        ax.plot(b["time"], b["max_mm"] * 1000, "x", color="0.6", ms=7,
                label="against an earlier calibration")
    if t:
        ax.plot(t, a["max_mm"] * 1000, "o-", color="tab:blue", label="max over points")
        ax.plot(t, a["rms_mm"] * 1000, "s--", color="tab:green", ms=4, label="RMS")
        bad = ~a["passed"]
        if bad.any():
            ax.plot([t[i] for i in np.flatnonzero(bad)], a["max_mm"][bad] * 1000, "o", ms=10,
                    mfc="none", mec="tab:red", mew=2, label="failed")
    tol = np.concatenate([a["tolerance_mm"], b["tolerance_mm"]]) * 1000
    fin = tol[np.isfinite(tol)]
    if fin.size and np.allclose(fin, fin[0]):
        ax.axhline(fin[0], color="tab:red", ls=":", label=f"tolerance {fin[0]:g} µm")
    elif t and np.isfinite(a["tolerance_mm"]).any():
        ax.step(t, a["tolerance_mm"] * 1000, where="post", color="tab:red", ls=":",
                label="tolerance")
    ax.set_xlim(*history_time_span([*t, *b["time"]]))
    loc = mdates.AutoDateLocator(minticks=3, maxticks=7)
    ax.xaxis.set_major_locator(loc)
    ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(loc))
    ax.set_ylabel("drift [µm]")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    ax.set_title("drift checks over time (UTC)", loc="left", fontsize=10)
    return _png(fig)


def history_time_span(times: Sequence[Any]) -> tuple[Any, Any]:
    """The time axis of the drift plot: the checks plus 8 % of their span either side,
    at least one minute (a single check: ±1 min; checks 7 s apart: ~2 min, not 2 h)."""
    from datetime import timedelta

    lo, hi = min(times), max(times)
    pad = max((hi - lo) * 0.08, timedelta(minutes=1))
    return lo - pad, hi + pad
