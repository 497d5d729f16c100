"""Proof by placement on the simulated cell: locate, pick, measure on the nozzle, place.

For each part (a small slide with its own printed mark, lying at a random pose on the
bed): the head camera locates it (``calib.pnp.ops`` maps the detection to the stage),
the nozzle picks it with a deliberate random error (up to ``pick_error_mm`` and
``pick_error_deg``), the bottom camera measures it on the nozzle
(:meth:`~calib.pnp.ops.CellCalibration.part_on_nozzle`), and the head puts it at a
random target pose (:meth:`~calib.pnp.ops.CellCalibration.place`). The placed pose is
then read from the simulator's truth and compared with the target; the covariance
``place`` returns is the error it predicts. :func:`nominal_calibration` builds the
calibration with one link left at its nominal value, to show what each link is worth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.errors import CalibError
from calib.pnp.geometry import CellLinks
from calib.pnp.ops import CellCalibration, angle_from_corners
from calib.pnp.solve import image_centre
from calib.transform import Points, Transform2D

__all__ = ["PlacementResult", "run_placements", "nominal_calibration", "NOMINAL_LINKS"]

FloatArray = NDArray[np.float64]

#: The links :func:`nominal_calibration` can leave at their nominal value.
NOMINAL_LINKS = ("head_T_downpixel", "stage_T_uppixel", "head_T_nozzle", "nozzle_T_tip")


@dataclass
class PlacementResult:
    """Placement errors against the simulator's truth.

    Attributes
    ----------
    errors : ndarray, shape (N, 3)
        Placed minus target: x, y (mm), angle (degrees), one row per placed part.
    predicted : ndarray, shape (N, 3)
        The 1σ :meth:`CellCalibration.place` predicted for each (mm, mm, degrees).
    failed : list of str
        Parts that could not be placed, and why (not found, not picked, ...).
    pick_errors : ndarray, shape (M, 2)
        Where the nozzle tip really landed at each pick, minus where
        :meth:`CellCalibration.nozzle_over` (plus the deliberate pick error) meant it to
        land (mm): the error of the pick operation itself.
    """

    errors: FloatArray
    predicted: FloatArray
    failed: list[str] = field(default_factory=list)
    pick_errors: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))

    @property
    def radial_um(self) -> FloatArray:
        return np.hypot(self.errors[:, 0], self.errors[:, 1]) * 1000.0

    def summary(self) -> dict[str, float]:
        """RMS and max position error (µm), angle error (deg), predicted RMS (µm, deg)."""
        if len(self.errors) == 0:
            nan = math.nan
            return {"rms_um": nan, "max_um": nan, "rms_deg": nan, "max_deg": nan,
                    "pred_um": nan, "pred_deg": nan, "placed": 0, "failed": len(self.failed)}
        r = self.radial_um
        a = np.abs(self.errors[:, 2])
        return {
            "rms_um": float(np.sqrt(np.mean(r**2))), "max_um": float(r.max()),
            "rms_deg": float(np.sqrt(np.mean(a**2))), "max_deg": float(a.max()),
            "pred_um": float(np.sqrt(np.mean(self.predicted[:, 0] ** 2
                                             + self.predicted[:, 1] ** 2)) * 1000.0),
            "pred_deg": float(np.sqrt(np.mean(self.predicted[:, 2] ** 2))),
            "placed": int(len(self.errors)), "failed": len(self.failed),
            "pick_um": float(np.sqrt(np.mean(np.sum(self.pick_errors**2, axis=1))) * 1000.0)
            if len(self.pick_errors) else math.nan,
        }


def nominal_calibration(cal: CellCalibration, cfg: Any, link: str) -> CellCalibration:
    """``cal`` with one link replaced by the value known before calibrating.

    Nominal values: the cameras at their datasheet scale (the simulator's, exactly),
    unrotated (the bottom camera at the 90° it is mounted at), centred where the
    configuration's nominal positions put them; the nozzle at
    ``nozzle.nominal_offset_mm``; no runout.
    """
    v = cal.links.values.copy()
    s = cfg.sim
    if link == "head_T_downpixel":
        lam = s.head_camera.scale
        c = image_centre((s.head_camera.width, s.head_camera.height))
        lin = Transform2D.from_xytheta(0, 0, 0.0, scale=lam, mirrored=cal.links.down_mirrored,
                                       target="head", source="downpixel")
        t = -lin.apply(c)
        v[0:4] = [t[0], t[1], 0.0, lam]
    elif link == "stage_T_uppixel":
        lam = s.bottom_camera.scale
        c = image_centre((s.bottom_camera.width, s.bottom_camera.height))
        lin = Transform2D.from_xytheta(0, 0, 90.0, scale=lam, mirrored=cal.links.up_mirrored,
                                       target="stage", source="uppixel")
        centre = np.asarray(cfg.bottom_camera.head_xy) + np.asarray(cfg.nozzle.nominal_offset_mm)
        t = centre - lin.apply(c)
        v[4:8] = [t[0], t[1], math.pi / 2, lam]
    elif link == "head_T_nozzle":
        v[8:10] = cfg.nozzle.nominal_offset_mm
    elif link == "nozzle_T_tip":
        v[10:12] = 0.0
    else:
        raise ValueError(f"unknown link {link!r}; one of {', '.join(NOMINAL_LINKS)}")
    links = CellLinks(v, cal.links.cov, cal.links.down_mirrored, cal.links.up_mirrored,
                      {**cal.links.provenance, link: "nominal"}, cal.links.lenses,
                      cal.links.keystones)
    return CellCalibration(links, stage_sigma_mm=cal.stage_sigma_mm, meta=cal.meta)


def _parts(rng: np.random.Generator, n: int, cfg: Any,
           part_mm: float = 0.0) -> tuple[list[Any], FloatArray]:
    """Parts on a feeder area (true coordinates) and their target poses (calibration's);
    ``part_mm`` thick: a camera looking up sees a part's mark that far below the tip (0:
    where the slide's mark was, the height the bottom camera was calibrated at)."""
    from drivers.sim.world import WorldObject

    cols = 10
    rows = math.ceil(n / cols)
    gx, gy = np.meshgrid(np.arange(cols) * 5.0 + 80.0, np.arange(rows) * 5.0 + 100.0)
    spots = np.column_stack([gx.ravel(), gy.ravel()])[:n]
    parts = []
    for k, (x, y) in enumerate(spots):
        j = rng.uniform(-0.5, 0.5, 2)
        parts.append(WorldObject(f"part{k}", "tag36h11", 1 + k, 1.5, float(x + j[0]),
                                 float(y + j[1]), float(rng.uniform(-180, 180)),
                                 thickness_mm=max(part_mm, 1.0), mark_below_mm=part_mm))
    tx, ty = np.meshgrid(np.arange(cols) * 5.0 + 80.0, np.arange(rows) * 5.0 + 140.0)
    tgt = np.column_stack([tx.ravel(), ty.ravel()])[:n] + rng.uniform(-0.5, 0.5, (n, 2))
    targets = np.column_stack([tgt, rng.uniform(-180, 180, n)])
    return parts, targets


def _detect(cell: Any, which: str, tag_id: int, tag: int, flip: bool, cfg: Any) -> Any:
    from calib.observe import DetectSettings
    from calib.pnp.config import camera_lens
    from calib.pnp.observe import detect_mark_frames

    images = cell.cameras[which].capture(1, tag=tag)
    frames, c, _ = detect_mark_frames(images, ["frame"], DetectSettings("tag36h11", tag_id),
                                      flip=flip, lens=camera_lens(cfg, which))
    if c is None:
        raise CalibError(frames[0].error or "not found")
    return np.asarray(c), np.asarray(frames[0].corners)


#: Where a part goes from its board's fiducial (design data: the part at the fiducial
#: minus this), mm; and how far off the head first looks for the fiducial, mm per axis.
FIDUCIAL_OFFSET_MM = np.array([2.5, 2.5])
FIDUCIAL_ROUGH_MM = 1.0


def _fiducials(cfg: Any, targets: FloatArray, board_mm: float) -> list[Any]:
    """A fiducial (a 1 mm mark on a board's top, ``board_mm`` above the head camera's
    calibrated height) beside each target, in true coordinates."""
    from calib.pnp.config import sim_camera_z
    from calib.pnp.simcell import head_offset
    from drivers.sim.world import WorldObject

    d0 = head_offset(cfg)
    top = sim_camera_z(cfg, "head") + float(board_mm)
    return [WorldObject(f"fiducial{k}", "tag36h11", 200 + k, 1.0,
                        float(t[0] + FIDUCIAL_OFFSET_MM[0] + d0[0]),
                        float(t[1] + FIDUCIAL_OFFSET_MM[1] + d0[1]), 0.0, grip=(0.0, 50.0),
                        top_z=top) for k, t in enumerate(targets)]


def _locate_fiducial(cell: Any, head: Any, cal: CellCalibration, cfg: Any, fid: Any, k: int,
                     rng: np.random.Generator, d0: FloatArray, board_mm: float) -> Any:
    """The head camera over a fiducial (roughly, moved as the calibration's moves were), its
    stage position with 1σ."""
    s0 = np.array([fid.x, fid.y]) - d0 + rng.uniform(-FIDUCIAL_ROUGH_MM, FIDUCIAL_ROUGH_MM, 2)
    rb = head.goto(float(s0[0]), float(s0[1]), None)
    uv, _ = _detect(cell, "head", fid.tag_id, 10 * k + 2, cfg.head_camera.flip, cfg)
    return cal.downpixel_to_stage(Points(uv, "downpixel"), head_xy=(rb.x, rb.y),
                                  board_mm=board_mm, with_sigma=True)


def run_placements(cfg: Any, cal: CellCalibration, *, n_parts: int = 50, seed: int = 0,
                   pick_error_mm: float = 0.3, pick_error_deg: float = 5.0,
                   uv_sigma_px: float = 0.02, part_mm: float = 0.0,
                   use_heights: bool = False, board_mm: float | None = None) -> PlacementResult:
    """Place ``n_parts`` parts on the simulated cell of ``cfg`` with ``cal``; errors vs truth.

    ``part_mm``: the parts' thickness: the bottom camera sees their marks that far below
    the height it was calibrated at (a 2D calibration does not know it: what heights cost).
    ``board_mm``: each target is given by a fiducial on a board whose top lies that far
    above the head camera's calibrated height: the head camera locates the fiducial
    (:meth:`CellCalibration.downpixel_to_stage`, from a rough position up to
    :data:`FIDUCIAL_ROUGH_MM` off), the part goes at :data:`FIDUCIAL_OFFSET_MM` from it, and
    the error and its prediction include the fiducial's. None: targets in stage coordinates.
    ``use_heights``: tell the calibration the heights (``part_on_nozzle(part_mm=)``,
    ``downpixel_to_stage(board_mm=)``; needs its height models).
    """
    from calib.pnp.head import CellHead
    from calib.pnp.plan import heights
    from calib.pnp.simcell import approach_shift, head_offset, make_world, open_sim_cell

    rng = np.random.default_rng(seed)
    world = make_world(cfg)
    parts, targets = _parts(rng, n_parts, cfg, part_mm)
    for p in parts:
        world.add(p)
    fids = [] if board_mm is None else _fiducials(cfg, targets, board_mm)
    for f in fids:
        world.add(f)
    d0 = head_offset(cfg)
    # a target is a commanded position (as the head camera locates a board's fiducials,
    # through moves approached as the calibration's): the part lies the backlash's b/2
    # short of it in the simulator's truth (calib.pnp.simcell.approach_shift)
    d0 = d0 - approach_shift(cfg)[0]
    errors, predicted, failed, picks = [], [], [], []
    bottom_uv = image_centre((cfg.sim.bottom_camera.width, cfg.sim.bottom_camera.height))
    z = heights(cfg)
    with open_sim_cell(cfg, world=world) as cell:
        head = CellHead(cfg, cell.stage)  # (every move as the calibration's: motion.approach)

        def pick_here() -> None:  # the nozzle down onto the part, vacuum, up
            if z:
                head.down(z["pick_z"])
            head.vacuum(True)
            head.up()

        def place_here(dz: float = 0.0) -> None:
            if z:
                head.down(z["place_z"] + dz)
            head.vacuum(False)
            head.up()

        for k, part in enumerate(parts):
            try:
                # 1. locate with the head camera (from a rough feeder position)
                s0 = np.array([part.x, part.y]) - d0 + rng.uniform(-0.5, 0.5, 2)
                rb = head.goto(float(s0[0]), float(s0[1]), 0.0)  # (as the calibration moved)
                uv, corners = _detect(cell, "head", part.tag_id, 10 * k,
                                      cfg.head_camera.flip, cfg)
                s_loc = np.array([rb.x, rb.y])
                phi = cal.head_angle_deg(uv, angle_from_corners(corners))
                # 2. pick, deliberately off by up to pick_error_mm / pick_error_deg
                th_pick = phi + rng.uniform(-pick_error_deg, pick_error_deg)
                mv = cal.nozzle_over(Points(uv, "downpixel"), head_xy=s_loc,
                                     theta_deg=th_pick)
                r, ang = pick_error_mm * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
                sp = mv.xy + r * np.array([math.cos(ang), math.sin(ang)])
                head.goto(float(sp[0]), float(sp[1]), float(th_pick))
                want = np.array([part.x, part.y]) + (sp - mv.xy)  # true part + deliberate
                picks.append(world.tip(cell.true_position()) - want)
                pick_here()
                if not part.carried:
                    failed.append(f"part {k}: not picked")
                    place_here()
                    continue
                # 3. measure it on the nozzle with the bottom camera
                s_m = cal.links.stage_T_uppixel.apply(bottom_uv) - cal.links.nozzle_xy
                rb = head.goto(float(s_m[0]), float(s_m[1]), 0.0,
                               z=z["bottom_focus_z"] if z else None)
                uv_b, corners_b = _detect(cell, "bottom", part.tag_id, 10 * k + 1,
                                          cfg.bottom_camera.flip, cfg)
                on = cal.part_on_nozzle(Points(uv_b, "uppixel"), head_xy=(rb.x, rb.y),
                                        theta_deg=float(rb.theta or 0.0), corners=corners_b,
                                        uv_sigma_px=uv_sigma_px,
                                        angle_sigma_deg=math.degrees(
                                            uv_sigma_px / max(np.linalg.norm(
                                                corners_b[1] - corners_b[0]), 1.0)),
                                        part_mm=part_mm if use_heights else 0.0)
                # 4. place it at the target pose (on a board: from its fiducial)
                tgt = targets[k]
                fid_sigma = 0.0
                if fids:
                    loc = _locate_fiducial(cell, head, cal, cfg, fids[k], k, rng, d0,
                                           board_mm if use_heights else 0.0)
                    tgt = np.array([*(loc.xy - FIDUCIAL_OFFSET_MM), tgt[2]])
                    fid_sigma = float(loc.sigma_mm)
                place = cal.place(on, target_xy=tgt[:2], target_deg=float(tgt[2]))
                head.goto(float(place.xy[0]), float(place.xy[1]), float(place.theta_deg))
                place_here(board_mm or 0.0)
            except CalibError as exc:
                failed.append(f"part {k}: {exc}")
                if part.carried:
                    place_here()
                continue
            got = np.array([part.x, part.y]) - d0
            if fids:  # the true target: the fiducial's true place, the design offset
                tgt = np.array([*(np.array([fids[k].x, fids[k].y]) - d0 - FIDUCIAL_OFFSET_MM),
                                tgt[2]])
            da = (part.phi_deg - tgt[2] + 180.0) % 360.0 - 180.0
            errors.append([got[0] - tgt[0], got[1] - tgt[1], da])
            sig = np.asarray(place.sigma, float).copy()
            sig[:2] = np.sqrt(sig[:2] ** 2 + fid_sigma**2 / 2)
            predicted.append(sig)
    return PlacementResult(np.array(errors, float).reshape(-1, 3),
                           np.array(predicted, float).reshape(-1, 3), failed,
                           np.array(picks, float).reshape(-1, 2))

