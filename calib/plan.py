"""Pattern planning: the points a session visits, in the order it visits them.

A plan is a grid of ``nx × ny`` stage positions over the configured area
(visited in serpentine order, or shuffled with a seed), followed by the θ points
at one position when the configuration asks for them. Pure functions; the plan
is saved in the session folder so an interrupted session resumes the same plan.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from calib.errors import RecordingError

__all__ = ["Pattern", "PlannedPoint", "plan_points", "plan_to_list", "plan_from_list"]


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
    kind : {"grid", "theta"}
        A grid point (used for the xy fit) or a θ point (for the rotation centre).
    x, y : float
        Commanded stage position, mm.
    theta : float or None
        Commanded θ in degrees (None when the stage has no θ axis).
    """

    index: int
    kind: str
    x: float
    y: float
    theta: float | None = None


def _grid(p: Pattern) -> np.ndarray:
    """Grid positions (nx*ny, 2) in serpentine order (rows alternate direction)."""
    xs = np.linspace(p.x[0], p.x[1], p.nx)
    ys = np.linspace(p.y[0], p.y[1], p.ny)
    gx, gy = np.meshgrid(xs, ys)  # (ny, nx)
    gx[1::2] = gx[1::2, ::-1]
    return np.column_stack([gx.ravel(), gy.ravel()])


def plan_points(pattern: Pattern, *, has_theta: bool = False) -> list[PlannedPoint]:
    """Plan the session's points.

    Parameters
    ----------
    pattern : Pattern
        ``calib.config.PatternConfig`` or alike: grid size and area, shuffle and seed,
        θ angles and where to take them.
    has_theta : bool
        The stage has a θ axis: grid points are commanded at θ = 0.

    Returns
    -------
    list of PlannedPoint
        Grid points first (serpentine, or a seeded permutation when
        ``pattern.shuffle``), then one θ point per angle at ``pattern.theta_xy``
        (default: the centre of the area), in increasing angle.
    """
    xy = _grid(pattern)
    if pattern.shuffle:
        xy = xy[np.random.default_rng(pattern.seed).permutation(len(xy))]
    th0 = 0.0 if has_theta else None
    out = [
        PlannedPoint(i, "grid", float(x), float(y), th0) for i, (x, y) in enumerate(xy)
    ]
    if pattern.theta_deg:
        cx, cy = pattern.theta_xy if pattern.theta_xy is not None else (
            0.5 * (pattern.x[0] + pattern.x[1]),
            0.5 * (pattern.y[0] + pattern.y[1]),
        )
        for t in sorted(set(pattern.theta_deg)):
            out.append(PlannedPoint(len(out), "theta", float(cx), float(cy), float(t)))
    return out


def plan_to_list(plan: list[PlannedPoint]) -> list[dict[str, Any]]:
    """JSON-friendly form of a plan."""
    return [asdict(p) for p in plan]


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
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordingError(f"{where}: point {i} is malformed ({exc!r})") from None
        if p.index != i:
            raise RecordingError(f"{where}: point {i} has index {p.index}, expected {i}")
        out.append(p)
    return out
