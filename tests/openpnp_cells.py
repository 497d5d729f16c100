"""Synthetic cell calibrations for the OpenPnP tests (links, lenses, image sizes chosen)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from calib.lens import Lens
from calib.pnp.geometry import CellLinks, link_values
from calib.transform import Transform2D

DATA = Path(__file__).parent / "data" / "openpnp"
FIXTURE = DATA / "machine.xml"


def links(*, down_deg=1.5, down_mirrored=True, down_scale=0.02, up_deg=92.0,
          up_mirrored=False, up_scale=0.025, nozzle=(30.2, -5.1), runout=(0.03, -0.02),
          down_size=(640, 480), up_at=(150.0, 40.0)) -> CellLinks:
    """Links in the calibration's conventions: the head frame's origin at the head
    camera's image centre ((W-1)/2, (H-1)/2), the bottom camera's centre at ``up_at``."""
    lin = Transform2D.from_xytheta(0, 0, down_deg, scale=down_scale, mirrored=down_mirrored,
                                   target="head", source="downpixel")
    c = np.array([(down_size[0] - 1) / 2.0, (down_size[1] - 1) / 2.0])
    t = -lin.apply(c)
    d = Transform2D.from_xytheta(t[0], t[1], down_deg, scale=down_scale,
                                 mirrored=down_mirrored, target="head", source="downpixel")
    ulin = Transform2D.from_xytheta(0, 0, up_deg, scale=up_scale, mirrored=up_mirrored,
                                    target="stage", source="uppixel")
    tu = np.asarray(up_at) - ulin.apply(np.array([319.5, 239.5]))
    u = Transform2D.from_xytheta(tu[0], tu[1], up_deg, scale=up_scale, mirrored=up_mirrored,
                                 target="stage", source="uppixel")
    return CellLinks(link_values(d, u, nozzle, runout), np.zeros((12, 12)), down_mirrored,
                     up_mirrored)


def lens_for(size, **coeffs) -> Lens:
    return Lens.nominal(size, **coeffs)


def write_cell(folder: Path, cell_links: CellLinks, *, head_size=(640, 480),
               bottom_size=(640, 480), head_lens=None, bottom_lens=None, tip=True,
               accepted=True, cameras=True, **extra) -> Path:
    """A cell_calibration.json as `calib cell` writes it (the parts the export reads)."""
    folder.mkdir(parents=True, exist_ok=True)
    d = {"schema": "calib.cell_calibration", "schema_version": 1, "created": "2026-12-19T00:00:00Z",
         "procedure": "calib cell", "links": cell_links.to_dict(),
         "steps": {"tip": {"points": 8, "runout_um": 36.0} if tip else None},
         "accepted": accepted, "failed_checks": [] if accepted else ["loop closure x: 12 µm"],
         **extra}
    if cameras:
        d["cameras"] = {
            "head": {"image_size": list(head_size),
                     "lens": None if head_lens is None else head_lens.to_dict()},
            "bottom": {"image_size": list(bottom_size),
                       "lens": None if bottom_lens is None else bottom_lens.to_dict()}}
    p = folder / "cell_calibration.json"
    p.write_text(json.dumps(d), encoding="utf-8")
    return p


def edit_file(p: Path, old: bytes, new: bytes, count: int = 1) -> None:
    """Replace ``old`` by ``new`` in the file (``old`` must be there ``count`` times)."""
    data = p.read_bytes()
    assert data.count(old) >= count, old
    p.write_bytes(data.replace(old, new, count))


def refused(capsys, code: int, *words: str) -> str:
    """Assert a command refused (exit 2) with every regex of ``words`` in its stderr."""
    err = capsys.readouterr().err
    assert code == 2, err
    for w in words:
        assert re.search(w, err), (w, err)
    return err


def height_model(matrix, size, z_cal, z2, *, distance, tilt=(0.0, 0.0), looking="up",
                 principal_point=None):
    """``height_models.up/down`` entry of a pinhole camera that sees the plane at ``z_cal``
    as ``matrix`` does at its principal point (default: the image centre), fitted (noise
    free) from its own points at ``z_cal`` and ``z2``."""
    from calib.height import HeightModel
    from calib.pinhole import HeightSet, camera_from_map, fit_pinhole

    w, h = size
    pp = ((w - 1) / 2.0, (h - 1) / 2.0) if principal_point is None else principal_point
    cam = camera_from_map(matrix, pp, z_ref=z_cal, working_distance_mm=distance,
                          looking=looking, tilt_deg=tilt)
    gx, gy = np.meshgrid(np.linspace(20, w - 21, 7), np.linspace(20, h - 21, 7))
    uv = np.column_stack([gx.ravel(), gy.ravel()])
    sets = [HeightSet(uv, cam.pixel_to_plane(uv, z), z, 0.01) for z in (z_cal, z2)]
    fit = fit_pinhole(sets, principal_point=pp, looking=looking, scale_by_residuals=False)
    return {"model": HeightModel.from_fit(fit).to_dict(), "z_cal": float(z_cal)}
