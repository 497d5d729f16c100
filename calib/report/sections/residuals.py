"""Residuals sections: the quiver plot, the predicted-error map, the histogram."""

from __future__ import annotations

from calib.report.inputs import ReportInput
from calib.report.markup import esc, img
from calib.report.plots import fig_histogram, fig_quiver, fig_sigma

__all__ = ["quiver", "sigma_map", "histogram"]


def _words(mount_mode: str) -> tuple[str, str]:
    """(what was measured, what the map gives) in the captions' words for a mount mode."""
    if mount_mode == "camera_on_stage":
        return ("where the fixed mark is in the head frame (its position minus the stage "
                "read-back)", "head-frame position (the fixed mark relative to the stage)")
    return "measured stage position", "stage position"


def quiver(inp: ReportInput, notes: list[str]) -> str:
    """Residual arrows over the field of view, in the image's axes."""
    q = fig_quiver(inp.cal)
    if not q:
        return "<h2>Residuals</h2><p class=muted>No residuals recorded.</p>"
    measured, _ = _words(inp.cal.mount_mode)
    return ("<h2>Residuals</h2><figure>" + img(q, "residual quiver plot", "fig-quiver")
            + f"<figcaption>Residual of each point used in the fit ({measured} "
            "minus the fitted map), drawn at the mark's pixel position and "
            "turned into the image's axes; arrow length in µm, see the key. Red: "
            "points rejected as outliers (arrows capped at 3× the longest inlier, "
            "value written beside them).</figcaption></figure>")


def sigma_map(inp: ReportInput, notes: list[str]) -> str:
    """The predicted 1σ position error over the field of view, with the points."""
    head = "<h2>Predicted error over the field of view</h2>"
    sg = fig_sigma(inp.cal)
    if not sg:
        return head + "<p class=muted>No σ map: image size or covariance unknown.</p>"
    _, mapped = _words(inp.cal.mount_mode)
    how = ("re-fitted from the recorded pairs (exact)" if sg[1] == "refit" else
           "interpolated from calibration.json's sigma_map")
    return (head + "<figure>" + img(sg[0], "predicted 1 sigma error map", "fig-sigma")
            + f"<figcaption>1σ uncertainty of the mapped {mapped} of a pixel, "
            "from the fit's parameter covariance (" + esc(how) + "), with the "
            "measured points. It grows away from them: keep the work inside. Hatched: "
            "beyond the marks' reach (their convex hull), where the map is extrapolated; "
            "there the σ also includes how much the models that fit the marks about as "
            "well (other lens orders, other plane models) disagree."
            "</figcaption></figure>")


def histogram(inp: ReportInput, notes: list[str]) -> str:
    """Histogram of the residual lengths."""
    hsto = fig_histogram(inp.cal)
    if not hsto:
        return "<h2>Residual histogram</h2>"
    return ("<h2>Residual histogram</h2><figure>"
            + img(hsto, "residual histogram", "fig-histogram")
            + "<figcaption>Lengths of the residuals of the points used in the fit."
            "</figcaption></figure>")
