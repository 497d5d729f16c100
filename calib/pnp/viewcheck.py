"""The cell's camera views checked before the first step: refuse what would fail later.

At the start of a new run (nothing recorded yet), before the head visits the ``down``
grid, :func:`check_views` looks once with each camera:

- the head camera over ``slide.park_xy``: the slide's mark must be found (with the
  "set flip" hint of :func:`calib.pnp.observe.flip_hint` when it reads only the other way
  round), the image neither over- nor under-exposed, the mark's edges sharp
  (:func:`calib.viewcheck.focus_problem`);
- the bottom camera, where the head is (nothing on the nozzle yet): its image neither
  over- nor under-exposed (it must show a lit background to see the slide and the tip).

A view that fails raises :class:`ViewError` with what to change; the figures of both
views are kept in the recording as ``view_check.json``.
"""

from __future__ import annotations

import math
from typing import Any

from calib.plan import PlannedPoint
from calib.pnp.records import CellStepError
from calib.recording import Recording, atomic_write_json
from calib.viewcheck import edge_blur_px, exposure_problem, focus_problem, view_figures

__all__ = ["ViewError", "check_views", "view_point", "VIEW_CHECK_NAME"]

VIEW_CHECK_NAME = "view_check.json"


class ViewError(CellStepError):
    """A camera's view at the start of ``calib cell`` cannot serve the run."""


def _figures_text(fig: Any, blur: float = math.nan) -> str:
    out = (f"mean {fig.mean:.0f}/255, {fig.saturated:.1%} saturated, focus figure "
           f"{fig.focus:.0f}")
    return out + (f", edge blur σ {blur:.2f} px" if math.isfinite(blur) else "")


def view_point(cfg: Any) -> PlannedPoint:
    """Where the head goes to check the views: over ``slide.park_xy`` at the travel
    height (the dry run walks it too)."""
    x, y = (float(v) for v in cfg.slide.park_xy)
    return PlannedPoint(-1, "down", x, y, float(cfg.nozzle.pick_theta_deg))


def check_views(cfg: Any, rig: Any, head: Any, head_measure: Any,
                recording: Recording) -> dict[str, Any]:
    """Check both cameras' views (see the module); returns the figures.

    Parameters
    ----------
    head : calib.pnp.head.CellHead
        Moves the head over ``slide.park_xy`` (at the travel height, Safe Z kept).
    head_measure : calib.acquire.Measure
        The ``down`` step's measure (its detector, with the head camera's flip).

    Raises
    ------
    ViewError
    """
    p = view_point(cfg)
    x, y = p.x, p.y
    head.move(p)
    img = rig.cameras[head_measure.camera].capture(1, tag=None)[0]
    fig = view_figures(img)
    det = head_measure.detect([img], ["(view check)"])
    frame = det.frames[0]
    where = f"the head camera's view over slide.park_xy ({x:g}, {y:g})"
    exp = exposure_problem(fig)
    if det.center is None:
        reason = frame.error or "no mark"
        if "the mark reads only" in reason:
            fix = reason[reason.index("the mark reads only"):]
        else:
            fix = exp or ("check the slide lies at slide.park_xy (its mark near the image "
                          "centre), the head camera's light and focus")
        raise ViewError(f"{where}: the slide's mark (id {cfg.slide.id}) was not found; "
                        f"{fix} [{_figures_text(fig)}]")
    blur = edge_blur_px(frame.sharpness)
    for problem in (exp, focus_problem(frame.sharpness)):
        if problem is not None:
            raise ViewError(f"{where}: {problem} [{_figures_text(fig, blur)}]")
    out: dict[str, Any] = {"head": {**fig.to_dict(), "edge_blur_px": blur,
                                    "mark_px": det.center, "head_xy": [x, y]}}
    b = view_figures(rig.cameras["bottom"].capture(1, tag=None)[0])
    exp = exposure_problem(b)
    if exp is not None:
        raise ViewError(f"the bottom camera's view: {exp} (it must show a lit background "
                        f"to see the slide and the nozzle tip) [{_figures_text(b)}]")
    out["bottom"] = b.to_dict()
    atomic_write_json(recording.folder / VIEW_CHECK_NAME, out)
    return out
