"""Pattern planning: the points a session visits, in the order it visits them.

A plan is a grid of ``nx × ny`` stage positions over the configured area, or
over the whole field of view found by :mod:`calib.field` when no area is
configured (visited in serpentine order, or shuffled with a seed), followed by the θ points
at one position when the configuration asks for them. Pure functions; the plan
is saved in the session folder so an interrupted session resumes the same plan.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from calib.errors import RecordingError

__all__ = ["Pattern", "PlannedPoint", "grid_xy", "plan_points", "plan_field_points",
           "plan_to_list", "plan_from_list", "backlash_xy"]


class Pattern(Protocol):
    """What the plan reads of a pattern: ``calib.config.PatternConfig`` (``[pattern]``) or
    any object with these attributes (the plan does not depend on the configuration)."""

    @property
    def x(self) -> Sequence[float]: ...  # (min, max), mm
    @property
    def y(self) -> Sequence[float]: ...
    @property
    def nx(self) -> int: ...
    @property
    def ny(self) -> int: ...
    @property
    def shuffle(self) -> bool: ...
    @property
    def seed(self) -> int: ...
    @property
    def theta_deg(self) -> Sequence[float]: ...
    @property
    def theta_xy(self) -> Sequence[float] | None: ...


@dataclass(frozen=True)
class PlannedPoint:
    """One point of the plan.

    Attributes
    ----------
    index : int
        Position in the visiting order (0-based); names the point's files.
    kind : {"grid", "theta", "backlash"}
        A grid point (used for the xy fit), a θ point (for the rotation centre) or a backlash
        point (approached the other way: :mod:`calib.backlash`).
    x, y : float
        Commanded stage position, mm.
    theta : float or None
        Commanded θ in degrees (None when the stage has no θ axis).
    z : float or None
        The nozzle height the point's step works at, mm (a pick-and-place cell; None: no
        Z axis, or the travel height).
    approach : str or None
        ``"reverse_xy"`` / ``"reverse_theta"``: the point is approached against the
        configured direction on x and y / on θ (a ``backlash`` point,
        :mod:`calib.backlash`); None: the configured approach.
    """

    index: int
    kind: str
    x: float
    y: float
    theta: float | None = None
    z: float | None = None
    approach: str | None = None


def grid_xy(x: Sequence[float], y: Sequence[float], nx: int, ny: int) -> np.ndarray:
    """Grid positions (nx*ny, 2) over ``x`` = (min, max) and ``y`` in serpentine order
    (rows alternate direction): the plan step of every grid, the session's and the cell's."""
    xs = np.linspace(x[0], x[1], nx)
    ys = np.linspace(y[0], y[1], ny)
    gx, gy = np.meshgrid(xs, ys)  # (ny, nx)
    gx[1::2] = gx[1::2, ::-1]
    return np.column_stack([gx.ravel(), gy.ravel()])


def _grid(p: Pattern) -> np.ndarray:
    """Grid positions (nx*ny, 2) of a pattern's area in serpentine order."""
    return grid_xy(p.x, p.y, p.nx, p.ny)


def plan_points(pattern: Pattern, *, has_theta: bool = False,
                backlash_points: int = 0) -> list[PlannedPoint]:
    """Plan the session's points over the configured area.

    Parameters
    ----------
    pattern : Pattern
        ``calib.config.PatternConfig`` or alike: grid size and area, shuffle and seed,
        θ angles and where to take them.
    has_theta : bool
        The stage has a θ axis: grid points are commanded at θ = 0.
    backlash_points : int
        Points approached from the other side on x and y, for the backlash
        (:func:`backlash_xy`), at the end; with θ points (θ = 0 among them) one more at
        θ = 0 approached from the other side on θ.

    Returns
    -------
    list of PlannedPoint
        Grid points first (serpentine, or a seeded permutation when
        ``pattern.shuffle``), then one θ point per angle at ``pattern.theta_xy``
        (default: the centre of the area), in increasing angle, then the backlash points.
    """
    centre = (0.5 * (pattern.x[0] + pattern.x[1]), 0.5 * (pattern.y[0] + pattern.y[1]))
    return _with_order(_grid(pattern), pattern, has_theta, centre, backlash_points)


def plan_field_points(pattern: Pattern, field: Any, *, has_theta: bool = False,
                      limits: Sequence[Sequence[float]] | None = None,
                      notes: list[str] | None = None,
                      resolution_mm: float = 0.001,
                      backlash_points: int = 0) -> list[PlannedPoint]:
    """Plan the session's points over the whole field of view (no ``pattern.x/y``).

    Parameters
    ----------
    pattern : Pattern
        Grid size (``nx``, ``ny``), shuffle and seed, θ angles and ``theta_xy``
        (``x`` and ``y`` are not read).
    field : calib.field.Field
        The field of view found by :func:`calib.field.probe_field`: the grid is laid
        out between its four corners (in the image: a grid of the image).
    has_theta : bool
        The stage has a θ axis: grid points are commanded at θ = 0.
    limits : ((x0, x1), (y0, y1)), optional
        Stage limits: points outside are clipped to them, with a note.
    notes : list of str, optional
        Receives the notes (clipping).
    resolution_mm : float
        Positions are rounded to this (default 1 µm, what GRBL reports): a position the
        controller cannot report exactly would put its rounding error into the pairs.
    backlash_points : int
        As :func:`plan_points`.

    Returns
    -------
    list of PlannedPoint
        As :func:`plan_points`; θ points at ``pattern.theta_xy``, default the stage
        position putting the mark at the image centre.
    """
    _, xy = field.grid(pattern.nx, pattern.ny)
    xy = xy.reshape(pattern.ny, pattern.nx, 2)
    xy[1::2] = xy[1::2, ::-1]
    xy = xy.reshape(-1, 2)
    centre = np.asarray(field.centre_xy, dtype=np.float64)
    r = float(resolution_mm)
    xy, centre = np.round(xy / r) * r, np.round(centre / r) * r
    if limits is not None:
        # the limits rounded inwards to the resolution: a rounded point never leaves them
        lo = np.ceil(np.array([limits[0][0], limits[1][0]], dtype=np.float64) / r - 1e-9) * r
        hi = np.floor(np.array([limits[0][1], limits[1][1]], dtype=np.float64) / r + 1e-9) * r
        clipped = np.clip(xy, lo, hi)
        n = int(np.sum(np.any(clipped != xy, axis=1)))
        if n and notes is not None:
            notes.append(f"{n} of {len(xy)} grid points clipped to the stage limits "
                         f"x {list(limits[0])}, y {list(limits[1])}: the pattern covers less "
                         "of the image there")
        xy = clipped
        centre = np.clip(centre, lo, hi)
    xy = np.round(xy, 9)  # r * integer, without the binary fuzz (101.765000000001)
    return _with_order(xy, pattern, has_theta,
                       (round(float(centre[0]), 9), round(float(centre[1]), 9)),
                       backlash_points)


def backlash_xy(xy: np.ndarray, n: int) -> np.ndarray:
    """``n`` grid positions for the backlash points: spread along the grid's diagonal
    (the centre-most point for one), each a position of the grid (inside the field)."""
    if n <= 0:
        return np.zeros((0, 2))
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    ts = np.linspace(0.25, 0.75, n) if n > 1 else np.array([0.5])
    want = lo + ts[:, None] * (hi - lo)
    pick = [int(np.argmin(np.sum((xy - w) ** 2, axis=1))) for w in want]
    return xy[pick]


def _with_order(xy: np.ndarray, pattern: Pattern, has_theta: bool,
                centre: tuple[float, float], backlash_points: int = 0) -> list[PlannedPoint]:
    """Grid points (shuffled when asked), the θ points, then the backlash points (last: the
    points before them, and so their images' noise, are those of a plan without them)."""
    back = backlash_xy(xy, backlash_points)
    if pattern.shuffle:
        xy = xy[np.random.default_rng(pattern.seed).permutation(len(xy))]
    th0 = 0.0 if has_theta else None
    out = [
        PlannedPoint(i, "grid", float(x), float(y), th0) for i, (x, y) in enumerate(xy)
    ]
    if pattern.theta_deg:
        cx, cy = pattern.theta_xy if pattern.theta_xy is not None else centre
        for t in sorted(set(pattern.theta_deg)):
            out.append(PlannedPoint(len(out), "theta", float(cx), float(cy), float(t)))
    for x, y in back:
        out.append(PlannedPoint(len(out), "backlash", float(x), float(y), th0, None,
                                "reverse_xy"))
    if backlash_points > 0 and has_theta and 0.0 in {float(t) for t in pattern.theta_deg}:
        out.append(PlannedPoint(len(out), "backlash", float(cx), float(cy), 0.0, None,
                                "reverse_theta"))
    return out


def plan_to_list(plan: list[PlannedPoint]) -> list[dict[str, Any]]:
    """JSON-friendly form of a plan (``z`` and ``approach`` only where a point has one)."""
    return [{k: v for k, v in asdict(p).items() if k not in ("z", "approach") or v is not None}
            for p in plan]


def plan_from_list(items: list[dict[str, Any]], *, where: str = "plan") -> list[PlannedPoint]:
    """Inverse of :func:`plan_to_list`; checks indices run 0, 1, 2, ...

    Raises
    ------
    RecordingError
        Missing keys or indices out of order (the message names ``where``).
    """
    out = []
    for i, d in enumerate(items):
        try:
            p = PlannedPoint(
                int(d["index"]), str(d["kind"]), float(d["x"]), float(d["y"]),
                None if d.get("theta") is None else float(d["theta"]),
                None if d.get("z") is None else float(d["z"]),
                None if d.get("approach") is None else str(d["approach"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordingError(f"{where}: point {i} is malformed ({exc!r})") from None
        if p.index != i:
            raise RecordingError(f"{where}: point {i} has index {p.index}, expected {i}")
        out.append(p)
    return out
