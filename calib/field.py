"""The camera's field of view, found from the first moves: where to put the pattern.

With no ``[pattern]`` x/y in the configuration the session plans the grid over
the whole image instead of a typed area. The search (:func:`probe_field`):

1. **Start**: look at the mark where the stage is (or ``pattern.start_xy``); its
   side in pixels and ``mark.size_mm`` give a first mm/px.
2. **Step out** along stage x and y by a quarter of the image (in mm from that
   scale; the other way when a step would leave the stage limits or the mark):
   three positions give the local affine map pixel -> stage. Then move so that
   the mark sits at the image centre, and refit with that point.
3. **Predict where the mark leaves the image** and go close: the grid's pixel
   rectangle is the image inset so that the marks' outlines span ``fill`` of each
   side (default 0.9) with at least a quiet zone of 1/8 of the side to the edge;
   towards each corner of that rectangle the mark is looked at 0.6 of the way
   out (affine prediction), and the error seen there (a lens bends the field)
   predicts the corner, where it is looked at again (at 0.85 when lost at the
   corner; the corner is then planned there). A last affine step from where the
   mark was seen puts the corner on its target.

The result (:class:`Field`) holds the four corners in pixels and on the stage;
:func:`calib.plan.plan_field_points` lays the ``nx × ny`` grid out between them
(bilinear: a grid of the image for a rotated or mirrored camera too, exact for an
affine camera, within the lens's curvature of the grid otherwise). Every move of
the search and every planned point is inside the stage limits: a point outside is
clipped to them and a note says so.

Hardware stays outside: the search takes two callables, ``move(x, y)`` and
``look() -> (centre (2,), corners (4, 2)) | None``, so the same code runs against
the session's stage and camera, or against a pure model (the configuration's
field-of-view check of a simulated cell, and the tests).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.errors import CalibError

__all__ = ["Field", "FieldError", "probe_field", "fill_rectangle", "DEFAULT_FILL"]

FloatArray = NDArray[np.float64]
#: Default fraction of the image width and height spanned by the marks' outlines.
DEFAULT_FILL = 0.9
Look = Callable[[], tuple[FloatArray, FloatArray] | None]


class FieldError(CalibError):
    """The field of view cannot be found (no mark at the start, the mark lost on every try)."""


@dataclass(frozen=True)
class Field:
    """The field of view as the search found it.

    Attributes
    ----------
    size_wh : (int, int)
        Image size, px.
    affine : ndarray, shape (2, 3)
        Pixel -> stage (mm) fitted to the probes near the centre.
    rect : (u0, u1, v0, v1)
        Pixel rectangle the grid's mark centres should span (from ``fill``).
    corner_uv : ndarray, shape (4, 2)
        Pixel positions the grid's corners are planned at, in the order (u0, v0),
        (u1, v0), (u1, v1), (u0, v1): the rectangle's corners, or nearer the centre
        where the mark was lost on the way out.
    corner_xy : ndarray, shape (4, 2)
        Stage positions (mm) that put the mark at ``corner_uv``: each the probe that
        saw it nearest, plus the affine step from where it was seen.
    side_px : float
        The mark's side, px.
    probes : list of dict
        Every look: ``kind``, stage ``xy``, pixel ``uv`` (None when not seen).
    notes : list of str
        What the search had to do (clipping to the stage limits, shrunk corners).
    """

    size_wh: tuple[int, int]
    affine: FloatArray
    rect: tuple[float, float, float, float]
    corner_uv: FloatArray
    corner_xy: FloatArray
    side_px: float
    probes: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def grid(self, nx: int, ny: int) -> tuple[FloatArray, FloatArray]:
        """An ``nx × ny`` grid over the field, row by row (v outer, u inner).

        Returns
        -------
        uv : ndarray, shape (ny * nx, 2)
            Where the marks are planned in the image, px (bilinear between the corners).
        xy : ndarray, shape (ny * nx, 2)
            The stage positions, mm (bilinear between the corner positions: exact for
            an affine camera, within the lens's curvature of the grid otherwise).
        """
        a, b = np.meshgrid(np.linspace(0.0, 1.0, int(nx)), np.linspace(0.0, 1.0, int(ny)))
        a, b = a.reshape(-1, 1), b.reshape(-1, 1)
        w = np.hstack([(1 - a) * (1 - b), a * (1 - b), a * b, (1 - a) * b])  # (N, 4)
        return w @ self.corner_uv, w @ self.corner_xy

    @property
    def centre_xy(self) -> FloatArray:
        """Stage position putting the mark at the image centre (affine map), mm."""
        w, h = self.size_wh
        return self.affine[:, :2] @ np.array([(w - 1) / 2.0, (h - 1) / 2.0]) + self.affine[:, 2]

    @property
    def mm_per_px(self) -> float:
        """Mean mm per px of the affine map."""
        return float(math.sqrt(abs(np.linalg.det(self.affine[:, :2]))))

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form (stored in session.json)."""
        return {
            "size_wh": list(self.size_wh), "affine": self.affine.tolist(),
            "rect_px": list(self.rect), "corner_uv": self.corner_uv.tolist(),
            "corner_xy": self.corner_xy.tolist(), "side_px": self.side_px,
            "mm_per_px": self.mm_per_px, "probes": self.probes, "notes": list(self.notes),
        }


def fill_rectangle(size_wh: tuple[int, int], half_extent_px: Sequence[float], side_px: float,
                   fill: float = DEFAULT_FILL) -> tuple[float, float, float, float]:
    """Pixel rectangle of the mark centres whose outlines span ``fill`` of the image.

    Parameters
    ----------
    size_wh : (int, int)
    half_extent_px : (float, float)
        Half the mark's extent along u and v, px (its outline's bounding box).
    side_px : float
        The mark's side; the outline keeps a quiet zone of ``side_px / 8`` to the edge.
    fill : float
        Fraction of each image side the outlines span, in (0, 1].

    Returns
    -------
    (u0, u1, v0, v1)

    Raises
    ------
    FieldError
        The mark (with its quiet zone) does not fit in the image.
    """
    w, h = size_wh
    q = side_px / 8.0
    out = []
    for n, e in ((w, half_extent_px[0]), (h, half_extent_px[1])):
        centre = (n - 1) / 2.0
        half = min(fill * n / 2.0 - e, n / 2.0 - e - q)
        if half <= 0:
            raise FieldError(f"the mark ({side_px:.0f} px, {2 * e:.0f} px across) does not fit "
                             f"{fill:g} of the {w}×{h} image with a {q:.0f} px quiet zone")
        out += [centre - half, centre + half]
    return out[0], out[1], out[2], out[3]


def _fit_affine(xy: FloatArray, uv: FloatArray) -> FloatArray:
    """Least-squares affine pixel -> stage (2, 3) from >= 3 non-collinear pairs."""
    a = np.column_stack([uv, np.ones(len(uv))])
    sol, *_ = np.linalg.lstsq(a, xy, rcond=None)
    m = sol.T
    if not np.all(np.isfinite(m)) or abs(np.linalg.det(m[:, :2])) < 1e-12:
        raise FieldError("the probe moves did not move the mark in two directions: the stage "
                         "steps and the image are degenerate")
    return m


class _Search:
    """The moves and looks of one field search, with the limits and notes."""

    def __init__(self, move: Callable[[float, float], Any], look: Look,
                 limits: tuple[Sequence[float], Sequence[float]]) -> None:
        self.move, self.look, self.limits = move, look, limits
        self.probes: list[dict[str, Any]] = []
        self.notes: list[str] = []
        self.xy: list[FloatArray] = []
        self.uv: list[FloatArray] = []
        self.extent: list[FloatArray] = []
        self.sides: list[float] = []

    def inside(self, xy: FloatArray) -> bool:
        (x0, x1), (y0, y1) = self.limits
        return bool(x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1)

    def clip(self, xy: FloatArray, what: str) -> FloatArray:
        (x0, x1), (y0, y1) = self.limits
        c = np.array([min(max(xy[0], x0), x1), min(max(xy[1], y0), y1)])
        if not np.allclose(c, xy):
            self.notes.append(f"{what}: ({xy[0]:.3f}, {xy[1]:.3f}) mm clipped to the stage "
                              f"limits x {list(self.limits[0])}, y {list(self.limits[1])}")
        return c

    def at(self, xy: FloatArray, kind: str) -> FloatArray | None:
        """Move to ``xy`` (inside the limits), look; the mark's pixel centre or None."""
        assert self.inside(xy)
        self.move(float(xy[0]), float(xy[1]))
        seen = self.look()
        self.probes.append({"kind": kind, "xy": [float(v) for v in xy],
                            "uv": None if seen is None else [float(v) for v in seen[0]]})
        if seen is None:
            return None
        uv, corners = (np.asarray(v, dtype=np.float64) for v in seen)
        self.xy.append(np.asarray(xy, dtype=np.float64))
        self.uv.append(uv)
        self.extent.append(0.5 * (corners.max(axis=0) - corners.min(axis=0)))
        self.sides.append(float(np.mean(np.linalg.norm(corners - np.roll(corners, -1, axis=0),
                                                       axis=1))))
        return uv


def probe_field(
    move: Callable[[float, float], Any],
    look: Look,
    *,
    start_xy: Sequence[float],
    size_wh: tuple[int, int],
    mark_size_mm: float,
    limits: tuple[Sequence[float], Sequence[float]],
    fill: float = DEFAULT_FILL,
) -> Field:
    """Find the field of view by moving the mark and looking (see the module docstring).

    Parameters
    ----------
    move : callable
        ``move(x, y)``: move the stage there (mm) and wait until it has settled.
    look : callable
        ``look()``: the mark's pixel centre (2,) and corners (4, 2) in one frame now,
        or None when it is not (wholly) seen.
    start_xy : (float, float)
        Where the search starts; the mark must be in view there.
    size_wh : (int, int)
        Image size, px.
    mark_size_mm : float
        The mark's side, mm (the first scale estimate).
    limits : ((x0, x1), (y0, y1))
        Stage limits, mm: no move outside them.
    fill : float
        Fraction of each image side the grid's mark outlines span.

    Returns
    -------
    Field

    Raises
    ------
    FieldError
        The mark is not seen at the start, or the probe moves find no usable map.
    """
    if not 0 < fill <= 1:
        raise FieldError(f"fill must be in (0, 1], got {fill!r}")
    s = _Search(move, look, limits)
    s0 = np.asarray(start_xy, dtype=np.float64)
    if not s.inside(s0):
        raise FieldError(f"the search start ({s0[0]:g}, {s0[1]:g}) mm lies outside the stage "
                         f"limits x {list(limits[0])}, y {list(limits[1])}")
    if s.at(s0, "start") is None:
        raise FieldError(
            f"the field of view is searched from the start position ({s0[0]:g}, {s0[1]:g}) mm, "
            "but the mark is not in view there: set pattern.start_xy to a stage position "
            "where the camera sees the whole mark, or give the pattern area (pattern.x, "
            "pattern.y)"
        )
    w, h = size_wh
    step = 0.25 * min(w, h) * mark_size_mm / s.sides[0]
    for axis in (0, 1):
        for sign, scale in ((1, 1.0), (-1, 1.0), (1, 0.5), (-1, 0.5)):
            target = s0.copy()
            target[axis] += sign * scale * step
            if s.inside(target) and s.at(target, "step") is not None:
                break
        else:
            raise FieldError(
                f"stepping {'xy'[axis]} by ±{step:.3f} mm from ({s0[0]:g}, {s0[1]:g}) mm lost the "
                "mark every time (or left the stage limits): start nearer the image centre "
                "(pattern.start_xy) or give pattern.x and pattern.y"
            )
    aff = _fit_affine(np.array(s.xy), np.array(s.uv))
    centre_px = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    c_xy = s.clip(aff[:, :2] @ centre_px + aff[:, 2], "the image centre")
    if s.at(c_xy, "centre") is not None:
        aff = _fit_affine(np.array(s.xy), np.array(s.uv))
    extent = np.max(np.array(s.extent), axis=0)
    side = float(np.median(s.sides))
    rect = fill_rectangle(size_wh, extent, side, fill)
    u0, u1, v0, v1 = rect
    targets = np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]])
    lin = aff[:, :2]
    corner_uv = targets.copy()
    corner_xy = np.zeros((4, 2))
    for i, t in enumerate(targets):
        # step out to 0.6 of the way, then predict the corner from the error seen there
        # (a lens's error grows about with the square of the radius), closer if lost
        best = None  # (frac, probe xy, seen uv)
        guess = np.zeros(2)  # the affine map's error per (fraction of the way)²
        for frac in (0.6, 1.0, 0.85):
            if best is not None and frac < best[0]:
                break
            uv_t = centre_px + frac * (t - centre_px)
            xy = s.clip(lin @ uv_t + aff[:, 2] + guess * frac**2, f"field corner {i + 1}")
            seen = s.at(xy, "corner")
            if seen is None:
                continue
            best = (frac, xy, seen)
            resid = xy - (lin @ seen + aff[:, 2])  # what the affine map misses there
            guess = resid / (frac * frac)
            if frac == 1.0:
                break
        if best is None:
            raise FieldError(
                f"the mark was lost on the way to field corner {i + 1} (pixel "
                f"({t[0]:.0f}, {t[1]:.0f})) even at 0.6 of the way from the centre: give "
                "pattern.x and pattern.y, or a smaller pattern.fill"
            )
        frac, xy, seen = best
        if frac < 1.0:
            corner_uv[i] = centre_px + frac * (t - centre_px)
            s.notes.append(f"field corner {i + 1}: the mark was lost at the predicted corner; "
                           f"planned at {frac:g} of the way from the centre")
        corner_xy[i] = xy + lin @ (corner_uv[i] - seen)  # Newton step onto the target
    for i in range(4):
        if not s.inside(corner_xy[i]):
            corner_xy[i] = s.clip(corner_xy[i], f"grid corner {i + 1}")
    return Field(size_wh=(int(w), int(h)), affine=aff, rect=rect, corner_uv=corner_uv,
                 corner_xy=corner_xy, side_px=side, probes=s.probes, notes=s.notes)
