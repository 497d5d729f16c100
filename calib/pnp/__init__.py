"""Pick-and-place cell calibration: head camera, nozzle, θ axis and bottom camera as one.

Modules: :mod:`calib.pnp.geometry` (frames, the link vector), :mod:`calib.pnp.solve`
(observations -> links with covariance and loop closures), :mod:`calib.pnp.ops` (the
operations: nozzle over a point, part on the nozzle, placement), :mod:`calib.pnp.config`
(``configs/pnp_sim.toml``), :mod:`calib.pnp.simcell` (the simulated cell's cameras),
:mod:`calib.pnp.procedure` (``calib cell``: its steps on the acquisition engine, recorded).
"""

from __future__ import annotations

from calib.pnp.geometry import LINK_NAMES, CellLinks
from calib.pnp.ops import CellCalibration, HeadMove, PartOnNozzle, angle_from_corners
from calib.pnp.solve import CellObservations, CellSolution, LoopCheck, solve_cell

__all__ = [
    "LINK_NAMES",
    "CellLinks",
    "CellCalibration",
    "HeadMove",
    "PartOnNozzle",
    "angle_from_corners",
    "CellObservations",
    "CellSolution",
    "LoopCheck",
    "solve_cell",
]
