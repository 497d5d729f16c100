"""The cell's lens iteration: the marks measured again through each camera's fitted lens.

Through a lens the border of a mark is curved, so the straight-edge refinement of the
first detection puts its centre off by up to a tenth of a pixel at the image corners,
and a lens fit on those centres keeps the bias (in the links: a few µm, several σ).
As ``calib session`` does (:mod:`calib.iterate`), once a camera's lens is fitted every
mark it saw (``down`` and ``look`` for the head camera; ``up``, ``theta`` and ``slip``
for the bottom camera) is measured again through it
(:class:`calib.observe.LensRemeasure`: the recorded corners refined as the curved image
of a straight square, the frames read once), the cell solved again, and so on until
the centres stop moving (:data:`TOL_PX`) or :data:`MAX_ROUNDS`; every round's camera
fits are refined with the re-measured corners of their marks (the shape term,
:func:`calib.pnp.solve.fit_camera`), which hold the lens where the centres alone let it
drift along its k1-k2 valley. The nozzle tip (a disc's centroid, undistorted as a
point) is not re-measured.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from calib.errors import CalibError
from calib.recording import Recording

__all__ = ["CAMERA_STEPS", "MAX_ROUNDS", "TOL_PX", "solve_through_lenses"]

#: The mark-measuring steps of each camera (``down``: the head camera, ``up``: the bottom one).
CAMERA_STEPS: dict[str, tuple[str, ...]] = {"down": ("down", "look"),
                                            "up": ("up", "theta", "slip")}
#: Re-measurements at most.
MAX_ROUNDS = 4
#: Converged when no camera's centres moved more than this (RMS over its points, px).
TOL_PX = 2e-3


def solve_through_lenses(cfg: Any, recording: Recording, solve: Any) -> tuple[Any, dict]:
    """Solve, and while a camera has a lens, re-measure its marks through it and solve again.

    Parameters
    ----------
    cfg : PnpConfig
    recording : Recording
    solve : callable
        ``solve(observations) -> CellSolution``.

    Returns
    -------
    (CellSolution, dict)
        The last solution and what the iteration did: ``rounds``, per round and camera
        the RMS and largest centre shift (px), ``converged``, ``note``, ``time_s``.
    """
    from calib.observe import LensRemeasure
    from calib.pnp.observe import settings_for
    from calib.pnp.records import observations_from

    t0 = time.perf_counter()
    sol = solve(observations_from(recording, cfg))
    info: dict[str, Any] = {"rounds": 0, "shift_rms_px": [], "shift_max_px": [],
                            "converged": False, "note": None}
    cams = [c for c in CAMERA_STEPS if sol.links.lens(c) is not None]
    if not cams:
        info["note"] = "no camera has a lens: nothing to re-measure"
        info["converged"] = True
        return sol, _done(info, t0)
    settings = settings_for(cfg)
    remeasurers = {}
    for cam in CAMERA_STEPS:
        recs = [r for r in recording.records.values() if r.kind in CAMERA_STEPS[cam] and r.ok]
        remeasurers[cam] = LensRemeasure(recording.folder, recs, settings)
    last: dict[str, dict[int, np.ndarray]] = {
        cam: {r.index: np.asarray(r.center, float) for r in rm.records}
        for cam, rm in remeasurers.items()}
    corners: dict[int, np.ndarray] = {}
    for _ in range(MAX_ROUNDS):
        centres: dict[int, np.ndarray] = {}
        rms_r, max_r = {}, {}
        for cam, rm in remeasurers.items():
            lens = sol.links.lens(cam)
            if lens is None:  # (no lens: its recorded centres stand)
                centres.update(last[cam])
                continue
            obs, _ = rm(lens)
            new = {o.index: np.asarray(o.pixel, float) for o in obs}
            corners.update({o.index: o.corners for o in obs if o.corners is not None})
            d = np.array([np.hypot(*(new[i] - last[cam][i])) for i in new if i in last[cam]])
            rms_r[cam] = float(np.sqrt(np.mean(d**2))) if d.size else math.inf
            max_r[cam] = float(d.max()) if d.size else math.inf
            last[cam] = new
            centres.update(new)
        info["rounds"] += 1
        info["shift_rms_px"].append(rms_r)
        info["shift_max_px"].append(max_r)
        try:
            sol = solve(observations_from(recording, cfg, centres=centres, corners=corners))
        except CalibError as exc:
            info["note"] = f"re-measurement {info['rounds']}: the solve failed ({exc}); kept " \
                           "the solution before it"
            break
        if all(v < TOL_PX for v in rms_r.values()):
            info["converged"] = True
            break
    else:
        info["note"] = f"not converged after {MAX_ROUNDS} re-measurements"
    return sol, _done(info, t0)


def _done(info: dict[str, Any], t0: float) -> dict[str, Any]:
    info["time_s"] = time.perf_counter() - t0
    return info
