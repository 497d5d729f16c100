"""A cell calibration's recorded points -> the solver's observations."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from calib.errors import CalibError
from calib.recording import PointRecord, Recording

__all__ = ["CellStepError", "observations_from"]


class CellStepError(CalibError):
    """A step of ``calib cell`` failed (the message names the step and what to check)."""


def observations_from(recording: Recording, cfg: Any,
                      centres: Mapping[int, Any] | None = None,
                      corners: Mapping[int, Any] | None = None) -> Any:
    """The solver's observations from a recording's records (points without marks left out).

    ``centres``: point index -> the mark's centre measured again (through a lens,
    :mod:`calib.pnp.remeasure`) instead of the recorded one; a point of a re-measured step
    missing from it (no frame could be re-measured) is left out. ``corners``: point index
    -> its mark's corners (4, 2) so measured, for the camera steps' shape term.
    """
    from calib.pnp.solve import CellObservations

    recs = sorted(recording.records.values(), key=lambda r: r.index)
    if centres is not None:
        kinds = {recording.records[i].kind for i in centres if i in recording.records}
        recs = [r for r in recs if r.kind not in kinds or r.index in centres]

    def take(kind: str) -> list[PointRecord]:
        return [r for r in recs if r.kind == kind and r.ok]

    def uv(rs: list[PointRecord]) -> np.ndarray:
        if centres is not None:
            return np.array([centres.get(r.index, r.center) for r in rs],
                            float).reshape(-1, 2)
        return np.array([r.center for r in rs], float).reshape(-1, 2)

    def xy(rs: list[PointRecord]) -> np.ndarray:
        return np.array([[r.readback["x"], r.readback["y"]] for r in rs], float).reshape(-1, 2)

    def th(rs: list[PointRecord]) -> np.ndarray:
        return np.array([r.readback["theta"] if r.readback["theta"] is not None
                         else r.commanded["theta"] for r in rs], float)

    def one(kind: str) -> PointRecord:
        r = next((r for r in recs if r.kind == kind), None)
        if r is None:
            raise CellStepError(f"step {kind!r} was not recorded: resume the run to finish it")
        return r

    pick, place = one("pick"), one("place")
    up = take("up")
    slip = take("slip")
    ref = 0
    if slip:
        ref = next((i for i, r in enumerate(up)
                    if abs(r.commanded["x"] - slip[0].commanded["x"]) < 1e-9
                    and abs(r.commanded["y"] - slip[0].commanded["y"]) < 1e-9), 0)
    tip = take("tip")

    def corners_of(rs: list[PointRecord]) -> np.ndarray | None:
        if corners is None or not any(r.index in corners for r in rs):
            return None
        out = np.full((len(rs), 4, 2), np.nan)
        for k, r in enumerate(rs):
            if corners.get(r.index) is not None:
                out[k] = np.asarray(corners[r.index], float).reshape(4, 2)
        return out

    from calib.pnp.cameras import camera_size

    sizes = {w: camera_size(cfg, w) for w in ("head", "bottom")}  # the cameras' image sizes
    return CellObservations(
        sizes["head"], sizes["bottom"], uv(take("down")), xy(take("down")),
        xy([pick])[0], float(th([pick])[0]), uv(up), xy(up), uv(take("theta")),
        xy(take("theta")), th(take("theta")), xy([place])[0], float(th([place])[0]),
        uv(take("look")), xy(take("look")),
        uv(tip) if tip else None, xy(tip) if tip else None, th(tip) if tip else None,
        slip_uv=uv(slip)[0] if slip else None, slip_s=xy(slip)[0] if slip else None,
        slip_ref=ref, down_corners=corners_of(take("down")), up_corners=corners_of(up))

