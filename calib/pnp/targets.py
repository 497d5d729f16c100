"""Where the cell's pick, place and look really go, from what the run has measured so far.

The plan (:func:`calib.pnp.plan.plan_cell`) is made from nominal values before anything
moves; three of its steps are moved to where the measurements say they belong:

``pick``
    at the grip point of the slide where the head camera found it (step ``down``: the mark
    at ``M = −D_raw(c)``, :mod:`calib.pnp.solve`), not where ``slide.park_xy`` says, minus
    the nominal nozzle offset;
``place``
    where the pick held the slide (after an offset search, not the planned pick);
``look``
    where the placed slide will be: shifted by the pick's move and by the nozzle offset the
    pick found, against the plan's.
``backlash``
    around where the head camera found the mark, as the pick (:mod:`calib.pnp.motion`).

``down`` / ``up`` over the whole field (no ``steps.*_span_mm``)
    each point where the affine map of the step's points so far puts its pixel target
    (:func:`calib.pnp.plan.field_target`), inside the stage limits and, for ``up`` below
    Safe Z, inside ``bottom_camera.low_zone``.

Everything is read from the recording, so a resumed run goes to the same places. Pure
functions of the records and the configuration.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from calib.errors import CalibError
from calib.plan import PlannedPoint
from calib.recording import PointRecord, Recording

__all__ = ["CellTargets", "mark_xy"]


def mark_xy(cfg: Any, recording: Recording) -> np.ndarray | None:
    """Where the slide's mark lies (head frame: the head position that centres it in the
    head camera), from the ``down`` points recorded; None with fewer than 3 of them."""
    from calib.fit import fit
    from calib.pnp.solve import image_centre

    down = [r for r in sorted(recording.records.values(), key=lambda r: r.index)
            if r.kind == "down" and r.ok]
    if len(down) < 3:
        return None
    uv = np.array([r.center for r in down], float)
    s = np.array([[r.readback["x"], r.readback["y"]] for r in down], float)
    try:
        res = fit(uv, -s, "similarity", ransac=cfg.fit.ransac_mm)
    except CalibError:
        return None
    from calib.pnp.cameras import camera_size

    size = camera_size(cfg, "head") or _image_size(recording, down[0])
    return -np.asarray(res.transform.apply(image_centre(size)), float).reshape(2)


def _image_size(recording: Recording, r: PointRecord) -> tuple[int, int]:
    import cv2

    img = cv2.imread(str(recording.folder / r.frames[0].image), cv2.IMREAD_UNCHANGED)
    return int(img.shape[1]), int(img.shape[0])


class CellTargets:
    """``target(point) -> point`` for :class:`calib.acquire.Procedure` (see the module)."""

    def __init__(self, cfg: Any, recording: Recording) -> None:
        self.cfg = cfg
        self.recording = recording
        plan = recording.plan
        self.plan_pick = next((p for p in plan if p.kind == "pick"), None)
        self._mark: np.ndarray | None = None

    def mark(self) -> np.ndarray | None:
        """The measured mark position (cached once every ``down`` point is recorded)."""
        if self._mark is None:
            m = mark_xy(self.cfg, self.recording)
            done = all(p.index in self.recording.records for p in self.recording.plan
                       if p.kind == "down")
            if m is not None and done:
                self._mark = m
            return m
        return self._mark

    def nominal_offset(self) -> np.ndarray:
        return np.asarray(self.cfg.nozzle.nominal_offset_mm, float)

    def _pick(self) -> PointRecord | None:
        return next((r for r in self.recording.records.values() if r.kind == "pick"), None)

    def _size(self, kind: str, rec: PointRecord) -> tuple[int, int]:
        from calib.pnp.cameras import camera_size

        return (camera_size(self.cfg, "head" if kind in ("down", "downz") else "bottom")
                or _image_size(self.recording, rec))

    def field(self, p: PlannedPoint) -> PlannedPoint:
        """A whole-field step's point at its target (see the module)."""
        from calib.pnp.plan import GRID_OF, field_target, step_height

        plan = [q for q in self.recording.plan if q.kind == p.kind]
        k = next((i for i, q in enumerate(plan) if q.index == p.index), None)
        if k is None or k == 0:
            return p
        recs = [r for r in sorted(self.recording.records.values(), key=lambda r: r.index)
                if r.kind == p.kind and r.index < p.index]
        first = next((r for r in recs if r.index == plan[0].index), None)
        if first is None or not first.ok:
            return p
        corners = next((f.corners for f in first.frames if f.ok and f.corners), None)
        ok = [r for r in recs if r.ok and r.center is not None]
        uv = np.array([r.center for r in ok], float).reshape(-1, 2)
        xy = np.array([[r.commanded["x"], r.commanded["y"]] for r in ok], float).reshape(-1, 2)
        st = self.cfg.steps
        xy_t = field_target(k, uv, xy, (first.commanded["x"], first.commanded["y"]),
                            self._size(p.kind, first), corners, float(self.cfg.slide.size_mm),
                            int(getattr(st, f"{GRID_OF.get(p.kind, p.kind)}_n")),
                            float(st.fill))
        if xy_t is None:
            return p
        lim = self.cfg.stage.limits
        boxes = [(lim.x, lim.y)]
        zone = self.cfg.bottom_camera.low_zone
        if p.kind == "up" and zone is not None and step_height(self.cfg, "up") is not None:
            from calib.pnp.motion import zone_box

            boxes.append(zone_box(self.cfg))  # (with room for the pre-move: calib.pnp.motion)
        for bx, by in boxes:
            xy_t = np.array([min(max(xy_t[0], bx[0]), bx[1]), min(max(xy_t[1], by[0]), by[1])])
        return dataclasses.replace(p, x=float(xy_t[0]), y=float(xy_t[1]))

    def __call__(self, p: PlannedPoint) -> PlannedPoint:
        from calib.pnp.plan import whole_field
        from calib.pnp.spacer import SPACER_STEPS, spacer_target

        if p.kind in SPACER_STEPS:  # the head camera's second height (calib.pnp.spacer)
            return spacer_target(self, p)
        if whole_field(self.cfg, p.kind):
            return self.field(p)
        pp = self.plan_pick
        if pp is None:
            return p
        if p.kind in ("pick", "backlash"):
            m = self.mark()
            if m is None:
                return p
            park = np.asarray(self.cfg.slide.park_xy, float)
            return _shifted(p, m - park)
        rec = self._pick()
        if rec is None or p.kind not in ("place", "look"):
            return p
        moved = np.array([rec.commanded["x"] - pp.x, rec.commanded["y"] - pp.y])
        if p.kind == "place":
            return _shifted(p, moved)
        found = (rec.extra or {}).get("offset_mm")
        da = (np.zeros(2) if found is None
              else np.asarray(found, float) - self.nominal_offset())
        return _shifted(p, moved + da)


def _shifted(p: PlannedPoint, d: np.ndarray) -> PlannedPoint:
    return dataclasses.replace(p, x=float(p.x + d[0]), y=float(p.y + d[1]))
