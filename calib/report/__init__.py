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

Layout of the package: :mod:`~calib.report.inputs` reads what the report shows,
:mod:`~calib.report.analysis` computes its numbers, :mod:`~calib.report.plots` and
:mod:`~calib.report.thumbnails` draw, :mod:`~calib.report.sections` holds one module
per section and the list that orders them (a new section is one module and one
line there), :mod:`~calib.report.page` assembles the page and writes it.
"""

from __future__ import annotations

from calib.report.analysis import (
    N_THUMBS,
    refit,
    residuals_in_image_axes,
    sigma_grid,
    worst_points,
)
from calib.report.inputs import ReportInput, gather
from calib.report.page import build_report, write_report
from calib.report.thumbnails import draw_detection

__all__ = ["write_report", "build_report", "ReportInput", "gather", "worst_points",
           "residuals_in_image_axes", "sigma_grid", "refit", "draw_detection", "N_THUMBS"]
