"""Drift history section: the checks ``calib check`` appended beside the calibration."""

from __future__ import annotations

from calib.report.inputs import ReportInput
from calib.report.markup import esc, fmt, img
from calib.report.plots import fig_history

__all__ = ["drift_history"]


def drift_history(inp: ReportInput, notes: list[str]) -> str:
    """Drift over time, or how to start measuring it."""
    hist = fig_history(inp.history) if inp.history else None
    if not hist:
        return ("<h2>Drift history</h2><p class=muted>No drift checks yet (<code>calib check "
                "--calibration FILE</code> appends to drift_history.jsonl beside the "
                "calibration).</p>")
    last = inp.history[-1]
    verdict = ("<span class=ok>passed</span>" if last.get("passed") else
               "<span class=bad>FAILED</span>")
    return ("<h2>Drift history</h2><figure>" + img(hist, "drift history", "fig-history")
            + f"<figcaption>{len(inp.history)} check(s) by <code>calib check</code>; "
            f"last {esc(last.get('time'))}: max {fmt(last.get('max_mm'), 1000, 3)} µm, "
            f"{verdict}.</figcaption></figure>")
