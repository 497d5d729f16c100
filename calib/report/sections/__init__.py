"""The report's sections in page order: the one place a section is registered.

A section is a function ``(inp, notes) -> str``: it returns its HTML (headed by its
own ``<h2>``; an empty string leaves it out) and may append to ``notes`` what the
reader should know (shown with the warnings at the top of the page). A new
section is one new module in this package plus its line in :data:`SECTIONS`;
:class:`SideBySide` puts two sections in one row.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from calib.report.inputs import ReportInput
from calib.report.sections import (
    drift,
    heights,
    lens,
    parameters,
    points,
    residuals,
    summary,
    worst_points,
)

__all__ = ["Section", "SECTIONS", "SideBySide"]

Section = Callable[[ReportInput, list[str]], str]


@dataclass(frozen=True)
class SideBySide:
    """A section showing two sections next to each other (one row, wrapping if narrow)."""

    left: Section
    right: Section

    def __call__(self, inp: ReportInput, notes: list[str]) -> str:
        return (f"<div class=grid><div>{self.left(inp, notes)}</div>"
                f"<div>{self.right(inp, notes)}</div></div>")


#: The sections, top to bottom.
SECTIONS: tuple[Section, ...] = (
    summary.summary,
    SideBySide(parameters.parameters, parameters.model_comparison),
    SideBySide(residuals.quiver, residuals.sigma_map),
    lens.distortion,
    lens.before_after,
    heights.heights,
    SideBySide(residuals.histogram, drift.drift_history),
    worst_points.worst_points,
    points.skipped_frames,
    points.points,
)
