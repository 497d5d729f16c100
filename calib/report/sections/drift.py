"""Drift history section: the checks ``calib check`` appended beside the calibration."""

from __future__ import annotations

from typing import Any

from calib.report.inputs import ReportInput
from calib.report.markup import esc, fmt, img
from calib.report.plots import fig_history

__all__ = ["drift_history"]  # (sections only: see SECTIONS)


def split_history(history: list[dict[str, Any]], created: str
                  ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(checks of this calibration, checks against an earlier one).

    Each history line records ``calibration_created``: a re-fit replaces
    ``calibration.json`` beside the same history, and the checks made before were made
    against the previous calibration. A line without the field is counted as this one's.
    """
    mine = [e for e in history if e.get("calibration_created") in (None, created)]
    older = [e for e in history if e.get("calibration_created") not in (None, created)]
    return mine, older


def drift_history(inp: ReportInput, notes: list[str]) -> str:
    """Drift over time, or how to start measuring it."""
    mine, older = split_history(inp.history, inp.cal.created)
    hist = fig_history(mine, older=older) if inp.history else None
    if not hist:
        return ("<h2>Drift history</h2><p class=muted>No drift checks yet (<code>calib check "
                "--calibration FILE</code> appends to drift_history.jsonl beside the "
                "calibration).</p>")
    prev = ""
    if older:
        made = sorted({str(e.get("calibration_created")) for e in older})
        prev = (f" {len(older)} older check(s) (grey) were made against an earlier "
                f"calibration (created {esc(', '.join(made))}), not this one.")
    if not mine:
        return ("<h2>Drift history</h2><figure>" + img(hist, "drift history", "fig-history")
                + "<figcaption>No drift checks of this calibration yet (created "
                f"{esc(inp.cal.created)}).{prev}</figcaption></figure>")
    last = mine[-1]
    verdict = ("<span class=ok>passed</span>" if last.get("passed") else
               "<span class=bad>FAILED</span>")
    return ("<h2>Drift history</h2><figure>" + img(hist, "drift history", "fig-history")
            + f"<figcaption>{len(mine)} check(s) of this calibration by <code>calib check"
            f"</code>; last {esc(last.get('time'))}: max {fmt(last.get('max_mm'), 1000, 3)} µm, "
            f"{verdict}.{prev}</figcaption></figure>")
