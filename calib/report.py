"""The calibration report: one self-contained HTML file a person can look at.

:func:`write_report` turns a session folder (or a ``calibration.json``) into
``report.html``: every plot is a PNG made with matplotlib's Agg canvas and
embedded as a base64 ``data:`` URI, the style sheet is inline, so the file
opens anywhere with no network and can be mailed as is. Contents:

* summary: model, mirror, mount mode, residuals (RMS, max, leave-one-out), λ check,
  rotation centre, the simulated ground truth when there is one, warnings;
* parameters with 1σ, and the model comparison table;
* residual quiver plot over the camera's field of view (arrows in the image's
  axes, lengths in µm with a labelled key) and the residual histogram;
* the predicted 1σ position-error map over the field of view, from the fit's
  covariance, with the measured points overlaid;
* thumbnails of the worst points' images, cropped around the mark, with the
  detection drawn (OpenCV drawing);
* the drift history (``drift_history.jsonl``, written by ``calib check``) when
  there is one;
* the point table, outliers marked.

The σ map is recomputed by re-fitting the recorded inlier pairs with
:func:`calib.fit.fit` (same model and handedness), which reproduces the stored
fit exactly and gives :meth:`~calib.fit.FitResult.predict_sigma` on a fine grid;
when the pairs are missing or do not reproduce the stored transform, the coarse
``sigma_map`` stored in ``calibration.json`` is interpolated instead (the caption
says which).
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.calibration import Calibration, load
from calib.errors import CalibError

__all__ = ["write_report", "build_report", "ReportInput", "gather", "worst_points",
           "residuals_in_image_axes", "sigma_grid", "draw_detection"]

FloatArray = NDArray[np.float64]
N_THUMBS = 6
THUMB_PX = 170


# ============================================================================ inputs
@dataclass
class ReportInput:
    """Everything the report shows, read from disk.

    Attributes
    ----------
    cal : Calibration
    folder : Path
        Where image paths are relative to (the calibration's folder).
    records : dict
        Point index -> the session's point record dict (``points/pNNNN.json``), when
        the folder is a session folder; they carry the detected corners.
    history : list of dict
        Drift checks (``drift_history.jsonl``), oldest first.
    history_bad_lines : list of int
    notes : list of str
        Things the report could not do (shown in it).
    """

    cal: Calibration
    folder: Path
    records: dict[int, dict[str, Any]] = field(default_factory=dict)
    history: list[dict[str, Any]] = field(default_factory=list)
    history_bad_lines: list[int] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def gather(source: str | Path) -> ReportInput:
    """Read a session folder or a ``calibration.json`` for the report.

    Raises
    ------
    CalibrationFileError
        No calibration there (missing file, not a calibration, wrong version).
    """
    from calib.drift import history_path, read_history

    cal = load(source, allow_failed=True)
    assert cal.path is not None
    folder = cal.path.parent
    records: dict[int, dict[str, Any]] = {}
    notes: list[str] = []
    pdir = folder / "points"
    if pdir.is_dir():
        for p in sorted(pdir.glob("p*.json")):
            try:
                d = json.loads(p.read_text(encoding="utf-8"))
                records[int(d["index"])] = d
            except (OSError, ValueError, KeyError, TypeError):
                notes.append(f"{p.name}: unreadable point record, skipped")
    hist, bad = read_history(history_path(cal.path))
    if bad:
        notes.append(f"{history_path(cal.path).name}: line(s) {', '.join(map(str, bad))} "
                     "unreadable, skipped")
    return ReportInput(cal, folder, records, hist, bad, notes)


# ============================================================================ pure helpers
def _linear_part(t: Any, uv: FloatArray, h: float = 0.5) -> FloatArray:
    """Jacobians of the map at pixel points, shape (N, 2, 2) (central differences)."""
    cols = []
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        cols.append((t.apply(uv + e) - t.apply(uv - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def residuals_in_image_axes(transform: Any, uv: Any, residual_mm: Any) -> FloatArray:
    """Residual vectors turned into the image's axes, keeping their length in µm.

    A residual is a stage-frame vector (mm). Drawn over the image it must point
    where that displacement goes in the image: ``J⁻¹ r`` with ``J`` the map's
    Jacobian at the point, rescaled to the length ``|r|``.

    Parameters
    ----------
    transform : Transform2D
        ``stage_T_pixel`` (or ``head_T_pixel``).
    uv : array_like, shape (N, 2)
    residual_mm : array_like, shape (N, 2)

    Returns
    -------
    ndarray, shape (N, 2)
        (du, dv) in µm along the image's u (right) and v (down) axes.
    """
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    r = np.asarray(residual_mm, dtype=float).reshape(-1, 2)
    if len(uv) == 0:
        return np.zeros((0, 2))
    j = _linear_part(transform, uv)
    d = np.linalg.solve(j, r[..., None])[..., 0]
    n = np.linalg.norm(d, axis=1, keepdims=True)
    out = np.divide(d, n, out=np.zeros_like(d), where=n > 0)
    return out * np.linalg.norm(r, axis=1, keepdims=True) * 1000.0


def worst_points(points: Sequence[dict[str, Any]], n: int = N_THUMBS) -> list[dict[str, Any]]:
    """The ``n`` used points with the largest residuals, worst first."""
    used = [p for p in points if p.get("used") and p.get("residual_norm_mm") is not None]
    return sorted(used, key=lambda p: -float(p["residual_norm_mm"]))[:n]


def sigma_grid(cal: Calibration, nu: int = 65, nv: int | None = None
               ) -> tuple[FloatArray, FloatArray, FloatArray, str] | None:
    """Predicted 1σ position error (mm) over the field of view.

    Returns
    -------
    (u, v, sigma_mm, how) or None
        Grid axes (px), ``sigma_mm`` shape (len(v), len(u)), and ``how``: ``"refit"``
        (exact, from re-fitting the recorded pairs) or ``"stored"`` (interpolated
        from calibration.json's ``sigma_map``). None without an image size.
    """
    size = cal.image_size
    if size is None:
        return None
    w, h = size
    nv = nv or max(2, round(nu * h / w))
    u = np.linspace(0.0, w - 1.0, nu)
    v = np.linspace(0.0, h - 1.0, nv)
    uu, vv = np.meshgrid(u, v)
    grid = np.column_stack([uu.ravel(), vv.ravel()])
    res = refit(cal)
    if res is not None:
        return u, v, res.predict_sigma(grid).reshape(nv, nu), "refit"
    try:
        return u, v, cal.predict_sigma(grid).reshape(nv, nu), "stored"
    except CalibError:
        return None


def refit(cal: Calibration) -> Any:
    """Re-fit the stored inlier pairs; the FitResult if it reproduces the stored map."""
    from calib import mount as _mount
    from calib.fit import fit

    pts = [p for p in cal.points if p.get("used") and p.get("inlier")]
    if len(pts) < 3:
        return None
    pix = np.array([p["pixel"] for p in pts], dtype=float)
    stage = np.array([p["stage"] for p in pts], dtype=float)
    tgt = _mount.fit_targets(cal.mount_mode, stage, cal.fixed_mark_xy)
    model = cal.model
    scale = cal.params["scale"].value if model == "rigid_scale" else None
    mirror: Any = cal.mirrored if model in ("rigid", "rigid_scale", "similarity",
                                            "anisotropic") else "auto"
    try:
        res = fit(pix, tgt, model, mirror=mirror, scale=scale, ransac=None,
                  source="pixel", target=cal.transform.target)
    except CalibError:
        return None
    size = cal.image_size or (int(pix[:, 0].max()) + 1, int(pix[:, 1].max()) + 1)
    c = np.array([[0.0, 0.0], [size[0] - 1.0, 0.0], [0.0, size[1] - 1.0],
                  [size[0] - 1.0, size[1] - 1.0]])
    if np.max(np.abs(res.transform.apply(c) - cal.transform.apply(c))) > 1e-6:
        return None  # not the stored fit (e.g. weights we do not know about)
    return res


# ============================================================================ figures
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


def fig_history(entries: Sequence[dict[str, Any]]) -> str | None:
    """Drift over time from the check history (base64 PNG)."""
    import matplotlib.dates as mdates

    from calib.drift import history_arrays

    a = history_arrays(entries)
    if not a["time"]:
        return None
    t = a["time"]
    fig = _figure(5.7, 3.0)
    ax = fig.add_subplot()
    ax.plot(t, a["max_mm"] * 1000, "o-", color="tab:blue", label="max over points")
    ax.plot(t, a["rms_mm"] * 1000, "s--", color="tab:green", ms=4, label="RMS")
    bad = ~a["passed"]
    if bad.any():
        ax.plot([t[i] for i in np.flatnonzero(bad)], a["max_mm"][bad] * 1000, "o", ms=10,
                mfc="none", mec="tab:red", mew=2, label="failed")
    tol = a["tolerance_mm"] * 1000
    fin = tol[np.isfinite(tol)]
    if fin.size and np.allclose(fin, fin[0]):
        ax.axhline(fin[0], color="tab:red", ls=":", label=f"tolerance {fin[0]:g} µm")
    elif fin.size:
        ax.step(t, tol, where="post", color="tab:red", ls=":", label="tolerance")
    span = (max(t) - min(t)).total_seconds()
    if span < 3600:  # one check, or a few in a row: an hour either side
        from datetime import timedelta

        ax.set_xlim(min(t) - timedelta(hours=1), max(t) + timedelta(hours=1))
    loc = mdates.AutoDateLocator()
    ax.xaxis.set_major_locator(loc)
    ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(loc))
    ax.set_ylabel("drift [µm]")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    ax.set_title("drift checks over time (UTC)", loc="left", fontsize=10)
    return _png(fig)


# ============================================================================ thumbnails
def draw_detection(image: NDArray, corners: Any, center: Any, predicted: Any = None, *,
                   size: int = THUMB_PX, pad: float = 0.35) -> NDArray[np.uint8]:
    """A BGR thumbnail cropped around a detected mark, with the detection drawn.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, 3)
    corners : array_like, shape (4, 2)
        Detected corners (px, OpenCV convention); corner 0 gets a circle.
    center : array_like, shape (2,)
        Detected centre (cross).
    predicted : array_like, shape (2,), optional
        Where the calibration puts the mark (magenta circle).
    size : int
        Thumbnail width and height, px.
    pad : float
        Margin around the mark, as a fraction of its size.

    Returns
    -------
    ndarray, shape (size, size, 3), uint8
    """
    import cv2

    from calib.detect.image import to_gray8

    g = to_gray8(image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
    c = np.asarray(corners, dtype=float).reshape(4, 2)
    lo, hi = c.min(axis=0), c.max(axis=0)
    half = 0.5 * float(np.max(hi - lo)) * (1 + 2 * pad)
    mid = 0.5 * (lo + hi)
    x0, y0 = int(math.floor(mid[0] - half)), int(math.floor(mid[1] - half))
    side = max(int(math.ceil(2 * half)), 8)
    # crop with a border where the window leaves the image
    crop = cv2.copyMakeBorder(g, side, side, side, side, cv2.BORDER_CONSTANT, value=128)
    crop = crop[y0 + side:y0 + 2 * side, x0 + side:x0 + 2 * side]
    f = size / side
    thumb = cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA if f < 1
                       else cv2.INTER_LINEAR)
    thumb = cv2.cvtColor(thumb, cv2.COLOR_GRAY2BGR)

    def to_thumb(p: Any) -> FloatArray:  # pixel centres map to pixel centres
        return (np.asarray(p, dtype=float) - [x0, y0] + 0.5) * f - 0.5

    sh = 4  # sub-pixel drawing: coordinates in 1/16 px
    q = np.round(to_thumb(c) * (1 << sh)).astype(np.int32)
    cv2.polylines(thumb, [q.reshape(-1, 1, 2)], True, (0, 200, 0), 1, cv2.LINE_AA, sh)
    cv2.circle(thumb, tuple(int(v) for v in q[0]), 5 << sh, (0, 200, 0), 1, cv2.LINE_AA, sh)
    ctr = to_thumb(center)
    cv2.drawMarker(thumb, (int(round(ctr[0])), int(round(ctr[1]))), (0, 140, 255),
                   cv2.MARKER_CROSS, 14, 1, cv2.LINE_AA)
    if predicted is not None:
        pp = np.round(to_thumb(predicted) * (1 << sh)).astype(np.int32)
        cv2.circle(thumb, (int(pp[0]), int(pp[1])), 7 << sh, (255, 0, 255), 1, cv2.LINE_AA, sh)
    return thumb


def _thumbnail(inp: ReportInput, p: dict[str, Any]) -> tuple[str | None, str]:
    """(base64 PNG or None, caption or the reason there is none) for a point."""
    import cv2

    from calib.detect import detect_one, load_image

    imgs = p.get("images") or []
    if not imgs:
        return None, "no image recorded"
    src = (inp.cal.data.get("source") or {}).get("folder")
    dirs = [inp.folder] + ([Path(src)] if src else [])  # recalibrate --out FILE elsewhere
    path = next((d / imgs[0] for d in dirs if (d / imgs[0]).is_file()), inp.folder / imgs[0])
    try:
        img = load_image(path)
    except CalibError as exc:
        return None, f"image not available ({exc})"
    rec = inp.records.get(int(p["index"]))
    corners = center = None
    if rec is not None:
        fr = next((f for f in rec.get("frames", []) if f.get("image") == imgs[0]), None)
        if fr and fr.get("ok") and fr.get("corners"):
            corners, center = fr["corners"], fr["center"]
    if corners is None:  # a calibration without its records: detect again
        mark = inp.cal.data.get("mark") or {}
        try:
            d = detect_one(img, family=mark.get("family") or "tag36h11", tag_id=mark.get("id"))
        except CalibError as exc:
            return None, f"mark not found again ({exc})"
        corners, center = d.corners, d.center
    predicted = None
    try:
        st = np.asarray(p["stage"], dtype=float)
        cal = inp.cal
        if p.get("theta") in (None, 0, 0.0):
            predicted = (cal.stage_to_pixel(st) if cal.mount_mode == "fixed_camera"
                         else cal.stage_to_pixel(cal.fixed_mark_xy, stage_xy=st))
    except CalibError:
        predicted = None
    thumb = draw_detection(img, corners, center, predicted)
    ok, buf = cv2.imencode(".png", thumb)
    cap = str(path.name)
    if predicted is not None:
        off = float(np.linalg.norm(np.asarray(center, float) - np.asarray(predicted, float)))
        cap += f", {off:.2f} px from the prediction"
    return base64.b64encode(buf.tobytes()).decode("ascii"), cap


# ============================================================================ HTML
_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;margin:24px auto;
max-width:1180px;color:#1d2329;line-height:1.4;padding:0 16px}
h1{font-size:1.6em;margin-bottom:.2em}h2{font-size:1.2em;margin-top:1.6em;
border-bottom:2px solid #d6dde4;padding-bottom:.2em}
table{border-collapse:collapse;font-size:.88em;margin:.4em 0}
th,td{padding:3px 9px;border-bottom:1px solid #e3e8ee;text-align:right}
th{background:#f1f4f7}td.l,th.l{text-align:left}
tr.outlier td{background:#fde8e8;color:#9b1c1c;font-weight:600}
tr.theta td{color:#6b4e9b}tr.best td{font-weight:700}
.ok{color:#17803d;font-weight:700}.bad{color:#b91c1c;font-weight:700}
.failed{background:#fde8e8;border:3px solid #b91c1c;color:#7f1010;padding:10px 14px;
margin:10px 0;font-size:1.1em}.failed ul{margin:.3em 0}
.warn{background:#fff7e0;border-left:4px solid #e0a800;padding:6px 10px;margin:6px 0}
.grid{display:flex;flex-wrap:wrap;gap:18px;align-items:flex-start}
figure{margin:0;max-width:575px}figcaption{font-size:.85em;color:#4a5560}
img.plot{max-width:100%;height:auto;border:1px solid #e3e8ee}
.thumbs figure{width:176px}.thumbs img{border:1px solid #aab4be}
.kv td:first-child{text-align:left;color:#4a5560}.kv td{text-align:left}
.muted{color:#6a7580;font-size:.85em}
"""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _fmt(v: Any, scale: float = 1.0, digits: int = 4, signed: bool = False) -> str:
    try:
        f = float(v) * scale
    except (TypeError, ValueError):
        return "—"
    if not math.isfinite(f):
        return "—"
    return f"{f:+.{digits}g}" if signed else f"{f:.{digits}g}"


def _img(b64: str, alt: str, ident: str, cls: str = "plot") -> str:
    return f'<img class="{cls}" id="{_e(ident)}" alt="{_e(alt)}" src="data:image/png;base64,{b64}">'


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
        rows.append(f"<tr><td class=l>{_e(k)}</td><td>{_fmt(p.value, f, 10)}</td>"
                    f"<td>{_fmt(p.sigma, f, 2)}</td><td class=l>{_e(unit)}</td></tr>")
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
        rows.append(f"<tr class='{'best' if chosen else ''}'><td class=l>{_e(r.get('model'))}</td>"
                    f"<td>{_e(r.get('k'))}</td><td>{_fmt(r.get('rms'), 1000, 4)}</td>"
                    f"<td>{_fmt(r.get('max'), 1000, 4)}</td><td>{_fmt(r.get('aic'), 1, 6)}</td>"
                    f"<td>{_fmt(r.get('bic'), 1, 6)}</td><td class=l>{_e(mark)}</td></tr>")
    return ("<table id=models><tr><th class=l>model</th><th>k</th><th>RMS [µm]</th>"
            "<th>max [µm]</th><th>AIC</th><th>BIC</th><th class=l></th></tr>" + "".join(rows)
            + "</table><p class=muted style='max-width:520px'>"
            f"{_e(mc.get('reason', ''))} (requested: {_e(mc.get('requested', '?'))})</p>")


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
        scat = "—" if not sc else _fmt(math.hypot(*[float(s) for s in sc]), 1, 2)
        rows.append(
            f"<tr class='{cls}'><td>{_e(p.get('index'))}</td><td class=l>{_e(kind)}</td>"
            f"<td>{_fmt(st[0], 1, 7)}</td><td>{_fmt(st[1], 1, 7)}</td>"
            f"<td>{_fmt(p.get('theta'), 1, 4)}</td>"
            f"<td>{_fmt(uv[0], 1, 7)}</td><td>{_fmt(uv[1], 1, 7)}</td>"
            f"<td>{_fmt(r[0], 1000, 3, True)}</td><td>{_fmt(r[1], 1000, 3, True)}</td>"
            f"<td>{_fmt(p.get('residual_norm_mm'), 1000, 3)}</td>"
            f"<td>{_fmt(p.get('loo_error_mm'), 1000, 3)}</td><td>{scat}</td>"
            f"<td class=l>{_e(status)}</td></tr>")
    return ("<table id=points><tr><th>#</th><th class=l>kind</th><th>stage x [mm]</th>"
            "<th>stage y [mm]</th><th>θ [°]</th><th>u [px]</th><th>v [px]</th>"
            "<th>dx [µm]</th><th>dy [µm]</th><th>|r| [µm]</th><th>LOO [µm]</th>"
            "<th>scatter [px]</th><th class=l>status</th></tr>" + "".join(rows) + "</table>")


def _summary(cal: Calibration) -> str:
    d = cal.data
    res = d.get("residuals") or {}
    cell = d.get("cell") or {}
    cam = d.get("camera") or {}
    mark = d.get("mark") or {}
    mount = d.get("mount") or {}
    name = f"{cal.transform.target}_T_pixel"
    mode = cal.mount_mode
    if mode == "camera_on_stage":
        mode += f" (fixed mark at {_fmt(mount.get('fixed_mark_xy', [0, 0])[0])}, " \
                f"{_fmt(mount.get('fixed_mark_xy', [0, 0])[1])} mm)"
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
        ("residuals", f"RMS {_fmt(res.get('rms_mm'), 1000, 3)} µm, max "
         f"{_fmt(res.get('max_mm'), 1000, 3)} µm over {res.get('n_inliers', '?')} inliers; "
         f"{res.get('n_rejected', 0)} rejected of {res.get('n_points', '?')}"),
        ("leave-one-out", f"RMS {_fmt(res.get('loo_rms_mm'), 1000, 3)} µm, max "
         f"{_fmt(res.get('loo_max_mm'), 1000, 3)} µm"),
        ("config", f"{cell.get('config_file') or '—'} (sha256 "
         f"{str(cell.get('config_sha256') or '—')[:12]}…)"),
        ("calibration file", str(cal.path.resolve()) if cal.path else "—"),
    ]
    sc = d.get("scale_check")
    if sc:
        verdict = "ok" if sc.get("ok") else "CHECK"
        kv.append(("λ check", f"mark {_fmt(sc.get('mark_side_px'), 1, 5)} px → "
                   f"{_fmt(sc.get('scale_from_mark'), 1000, 6)} µm/px vs fit "
                   f"{_fmt(sc.get('scale_fit'), 1000, 6)} µm/px "
                   f"({_fmt(sc.get('relative_difference'), 100, 3, True)} %): {verdict}"))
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
                           _fmt(e, 1, 3) for e in tr["corner_error_um"]) + " µm"
                       + (" (predicted 1σ " + ", ".join(_fmt(s, 1, 3) for s in sig) + " µm)"
                          if (sig := tr.get("corner_sigma_um")) else "")))
        z = ", ".join(f"{k} {v:+.2f}σ" for k, v in (tr.get("param_error_sigma") or {}).items()
                      if v is not None)
        if z:
            kv.append(("parameter errors", z))
    rows = "".join(f"<tr><td>{_e(k)}</td><td{' class=bad' if bad else ''}>{_e(v)}</td></tr>"
                   for k, v, bad in ((k, v, k == "status" and not cal.accepted)
                                     for k, v in kv))
    return f"<table class=kv id=summary>{rows}</table>"


def build_report(inp: ReportInput) -> str:
    """The HTML text of the report."""
    cal = inp.cal
    d = cal.data
    res = d.get("residuals") or {}
    rms_um = _fmt(res.get("rms_mm"), 1000, 3)
    title = (f"Calibration report — {(d.get('cell') or {}).get('name', '')} "
             f"{d.get('created', '')}")
    if not cal.accepted:
        title = "NOT ACCEPTED — " + title
    parts = [f"<!DOCTYPE html><html lang=en><head><meta charset='utf-8'><title>{_e(title)}"
             f"</title><meta name=viewport content='width=device-width,initial-scale=1'>"
             f"<style>{_CSS}</style></head><body>"]
    parts.append(f"<h1>{_e(title)}</h1><p class=muted>{_e(cal.transform.target)}_T_pixel, "
                 f"model <b>{_e(cal.model)}</b>, {'mirrored, ' if cal.mirrored else ''}"
                 f"{_e(cal.mount_mode)}; RMS residual <b>{rms_um} µm</b></p>")
    if not cal.accepted:
        why = cal.failed_checks or ["no reason recorded"]
        parts.append("<div class=failed id=not-accepted><b>NOT ACCEPTED: do not use this "
                     "calibration.</b> It failed its acceptance checks:<ul>"
                     + "".join(f"<li>{_e(w)}</li>" for w in why)
                     + "</ul>Scripts (<code>calib.load</code>) refuse it and "
                     "<code>calib check</code> will not check against it; fix the cause and "
                     "run the session again."
                     "</div>")
    failed = set(cal.failed_checks)
    worst = worst_points(cal.points)
    thumbs = [_thumbnail(inp, p) for p in worst]
    gone = [p for p, (_, cap) in zip(worst, thumbs, strict=True)
            if cap.startswith("image not available")]
    notes = list(inp.notes)
    if gone:
        src = (d.get("source") or {}).get("folder")
        where = ", ".join(dict.fromkeys([str(inp.folder.resolve())] + ([str(src)] if src else [])))
        notes.append(f"images of {len(gone)} of the {len(worst)} worst points not found "
                     f"(looked in {where}): moved or deleted? Their thumbnails are left out; "
                     "everything else comes from calibration.json.")
    warns = [w for w in d.get("warnings") or [] if w not in failed] + notes
    parts += [f"<div class=warn>{_e(w)}</div>" for w in warns]
    parts.append("<h2>Summary</h2>" + _summary(cal))
    parts.append("<div class=grid><div><h2>Parameters (1σ)</h2>" + _params_table(cal)
                 + "</div><div><h2>Model comparison</h2>" + _comparison_table(cal)
                 + "</div></div>")

    q = fig_quiver(cal)
    sg = fig_sigma(cal)
    if cal.mount_mode == "camera_on_stage":
        measured = ("where the fixed mark is in the head frame (its position minus the stage "
                    "read-back)")
        mapped = "head-frame position (the fixed mark relative to the stage)"
    else:
        measured = "measured stage position"
        mapped = "stage position"
    parts.append("<div class=grid><div><h2>Residuals</h2>")
    if q:
        parts.append("<figure>" + _img(q, "residual quiver plot", "fig-quiver")
                     + f"<figcaption>Residual of each point used in the fit ({measured} "
                     "minus the fitted map), drawn at the mark's pixel position and "
                     "turned into the image's axes; arrow length in µm, see the key. Red: "
                     "points rejected as outliers (arrows capped at 3× the longest inlier, "
                     "value written beside them).</figcaption></figure>")
    else:
        parts.append("<p class=muted>No residuals recorded.</p>")
    parts.append("</div><div><h2>Predicted error over the field of view</h2>")
    if sg:
        how = ("re-fitted from the recorded pairs (exact)" if sg[1] == "refit" else
               "interpolated from calibration.json's sigma_map")
        parts.append("<figure>" + _img(sg[0], "predicted 1 sigma error map", "fig-sigma")
                     + f"<figcaption>1σ uncertainty of the mapped {mapped} of a pixel, "
                     "from the fit's parameter covariance (" + _e(how) + "), with the "
                     "measured points. It grows away from them: keep the work inside."
                     "</figcaption></figure>")
    else:
        parts.append("<p class=muted>No σ map: image size or covariance unknown.</p>")
    parts.append("</div></div>")

    parts.append("<div class=grid><div><h2>Residual histogram</h2>")
    hsto = fig_histogram(cal)
    if hsto:
        parts.append("<figure>" + _img(hsto, "residual histogram", "fig-histogram")
                     + "<figcaption>Lengths of the residuals of the points used in the fit."
                     "</figcaption></figure>")
    parts.append("</div><div><h2>Drift history</h2>")
    hist = fig_history(inp.history) if inp.history else None
    if hist:
        last = inp.history[-1]
        verdict = "<span class=ok>passed</span>" if last.get("passed") else \
            "<span class=bad>FAILED</span>"
        parts.append("<figure>" + _img(hist, "drift history", "fig-history")
                     + f"<figcaption>{len(inp.history)} check(s) by <code>calib check</code>; "
                     f"last {_e(last.get('time'))}: max {_fmt(last.get('max_mm'), 1000, 3)} µm, "
                     f"{verdict}.</figcaption></figure>")
    else:
        parts.append("<p class=muted>No drift checks yet (<code>calib check --calibration "
                     "FILE</code> appends to drift_history.jsonl beside the calibration).</p>")
    parts.append("</div></div>")

    parts.append("<h2>Worst points</h2><div class='grid thumbs' id=thumbs>")
    for p, (b64, cap) in zip(worst, thumbs, strict=True):
        flag = "" if p.get("inlier") else " <span class=bad>outlier</span>"
        text = (f"point {_e(p['index'])}: |r| {_fmt(p['residual_norm_mm'], 1000, 3)} µm{flag}"
                f"<br><span class=muted>{_e(cap)}</span>")
        if b64:
            parts.append("<figure>" + _img(b64, f"point {p['index']}", f"thumb-{p['index']}",
                                           "thumb") + f"<figcaption>{text}</figcaption></figure>")
        else:
            parts.append(f"<figure><figcaption>{text}</figcaption></figure>")
    if not worst:
        parts.append("<p class=muted>No points.</p>")
    parts.append("</div><p class=muted>Green: detected border, circle on corner 0; orange "
                 "cross: detected centre; magenta circle: where the calibration puts the mark "
                 "for the recorded stage position.</p>")

    skipped = d.get("skipped") or []
    if skipped:
        parts.append(f"<h2>Skipped frames ({len(skipped)})</h2><table id=skipped>"
                     + "".join(f"<tr><td class=l>{_e(s.get('image'))}</td><td class=l>"
                               f"{_e(s.get('reason'))}</td></tr>" for s in skipped)
                     + "</table>")
    parts.append(f"<h2>Points ({len(cal.points)})</h2>" + _points_table(cal))
    import calib

    parts.append(f"<p class=muted>calib {_e(calib.__version__)}; pixel coordinates follow "
                 "OpenCV (centre of the top-left pixel = (0, 0)); stage in mm.</p>"
                 "</body></html>\n")
    return "".join(parts)


def _schema_name() -> str:
    from calib.calibration import schema_path

    return f"calib/schemas/{schema_path().name}"


def write_report(session_dir: str | Path, out: str | Path | None = None) -> Path:
    """Write the HTML report of a session folder (or of a calibration.json).

    Parameters
    ----------
    session_dir : path
        A session folder with ``calibration.json``, or the file itself.
    out : path, optional
        Output file (default ``report.html`` beside the calibration).

    Returns
    -------
    Path
        The report written (atomically).

    Raises
    ------
    CalibrationFileError
        No readable calibration at ``session_dir``.
    RecordingError
        The output cannot be written (a folder, a missing folder, no permission).
    """
    from calib.errors import CalibrationFileError, RecordingError
    from calib.recording import atomic_write_text

    inp = gather(session_dir)
    where = inp.cal.path
    try:
        text = build_report(inp)
    except CalibrationFileError:
        raise
    except CalibError as exc:  # e.g. NaN in the recorded points: say which file
        raise type(exc)(f"{where}: {exc}") from None
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        # calib.load checks what a calibration needs to map points, not every field the
        # report shows: a hand-edited file can still lack one or have the wrong type
        raise CalibrationFileError(
            f"{where}: cannot make a report: {type(exc).__name__} {exc} (a field missing or "
            f"of the wrong type; the layout is in {_schema_name()})") from None
    p = Path(out) if out is not None else inp.folder / "report.html"
    if p.is_dir():
        raise RecordingError(f"{p}: is a folder; --out needs a file name (e.g. {p}/report.html)")
    try:
        atomic_write_text(p, text)
    except OSError as exc:
        raise RecordingError(f"{p}: cannot write the report: {exc.strerror or exc}") from None
    return p
