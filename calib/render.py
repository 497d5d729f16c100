"""Synthetic camera images of fiducial marks with exact ground truth.

A mark lies on a plane; ``MarkSpec.pixel_H_mark`` maps mark-plane points (mm,
origin at the mark centre, x to the right and y down as printed) to ideal
(undistorted) pixels. The renderer

1. area-samples the mark exactly: every pixel of the mark's bounding box is
   supersampled ``supersample``² times on a symmetric grid, each sample is
   mapped back to the mark plane through the exact inverse homography (and the
   exact inverse of the lens distortion), and the samples are box-filtered;
   only the bounding box is rendered at supersampling, the rest of the frame is
   flat paper;
2. blurs with a Gaussian PSF (``blur_sigma`` px);
3. applies vignetting, gain and offset, Gaussian read noise and shot noise, and
   quantises to ``bit_depth`` bits.

Lens distortion: ``lens=`` takes OpenCV's model (a :class:`calib.lens.Lens`, or
any object with ``distort(xy)`` / ``undistort(xy)`` on pixel arrays): the image
is rendered through it, so a raw pixel p shows the mark-plane point
``pixel_H_mark⁻¹ · undistort(p)``. ``radial_k1=`` is the older one-coefficient
model about the image centre (:func:`camera_model`), kept for existing callers.

Pixel convention: OpenCV's, the centre of the top-left pixel is (0, 0) and
pixel (i, j) covers [j - 0.5, j + 0.5] × [i - 0.5, i + 0.5].

The truth returned (:class:`MarkTruth`) is exact: the four outer corners of the
black border in the fixed order of :mod:`calib.detect` (top-left, top-right,
bottom-right, bottom-left of the printed mark) and the image of the mark centre.

Grey levels (``background``, ``foreground``, ``offset``, ``noise_sigma``) are in
8-bit DN; a 16-bit image is the same image scaled by 257.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.detect.families import marker_bitmap, resolve_family
from calib.errors import InvalidInputError

__all__ = [
    "MarkSpec",
    "MarkTruth",
    "Rendered",
    "render_marks",
    "homography_from_pose",
    "camera_model",
    "distort_points",
    "undistort_points_exact",
    "LensFieldCache",
    "LENS_FIELD_CACHE",
]

FloatArray = NDArray[np.float64]

#: Corners of the unit square in the fixed order (TL, TR, BR, BL as printed).
_UNIT_CORNERS = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])


@dataclass(frozen=True)
class MarkSpec:
    """One mark to render.

    Attributes
    ----------
    family : str
        Marker family, any spelling accepted by :func:`calib.detect.families.resolve_family`
        (must be known to OpenCV, which supplies the bitmaps).
    tag_id : int
        Id within the family.
    size_mm : float
        Side of the black square (outer edge of the black border), mm.
    pixel_H_mark : array_like, shape (3, 3)
        Mark plane (mm, origin at the mark centre, x right, y down as printed)
        to ideal pixels.
    """

    family: str
    tag_id: int
    size_mm: float
    pixel_H_mark: ArrayLike


@dataclass(frozen=True)
class MarkTruth:
    """Exact image positions of a rendered mark (OpenCV pixel convention).

    Attributes
    ----------
    tag_id : int
    family : str
        Canonical family name.
    corners : ndarray, shape (4, 2)
        Outer corners of the black border as they appear in the (distorted)
        image: top-left, top-right, bottom-right, bottom-left of the printed mark.
    center : ndarray, shape (2,)
        Image of the mark centre (distorted image).
    corners_ideal, center_ideal : ndarray
        The same before radial distortion (what undistortion should recover).
    """

    tag_id: int
    family: str
    corners: FloatArray
    center: FloatArray
    corners_ideal: FloatArray
    center_ideal: FloatArray


@dataclass(frozen=True)
class Rendered:
    """A rendered frame and its truth.

    Attributes
    ----------
    image : ndarray, shape (H, W), uint8 or uint16
    marks : list of MarkTruth
        One per :class:`MarkSpec`, same order.
    camera_matrix : ndarray, shape (3, 3)
        OpenCV intrinsics whose distortion model equals the rendered one.
    dist_coeffs : ndarray, shape (5,)
        OpenCV distortion coefficients ``(k1, k2, p1, p2, k3)`` (``(radial_k1, 0, 0, 0, 0)``
        without a lens).
    """

    image: NDArray
    marks: list[MarkTruth] = field(default_factory=list)
    camera_matrix: FloatArray = field(default_factory=lambda: np.eye(3))
    dist_coeffs: FloatArray = field(default_factory=lambda: np.zeros(5))


def camera_model(size_wh: tuple[int, int], radial_k1: float = 0.0) -> tuple[FloatArray, FloatArray]:
    """Intrinsics used for the renderer's radial distortion.

    Principal point at the image centre ``((W-1)/2, (H-1)/2)``, focal length the
    half diagonal ``hypot(W, H)/2`` (so ``k1`` is the relative distortion at the corners).

    Returns
    -------
    camera_matrix : ndarray, shape (3, 3)
    dist_coeffs : ndarray, shape (5,)
    """
    w, h = size_wh
    f = math.hypot(w, h) / 2.0
    k = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    return k, np.array([float(radial_k1), 0.0, 0.0, 0.0, 0.0])


def distort_points(xy: ArrayLike, camera_matrix: FloatArray, k1: float) -> FloatArray:
    """Apply radial distortion ``x_d = x_u (1 + k1 r²)`` (normalised coordinates).

    Parameters
    ----------
    xy : array_like, shape (..., 2)
        Ideal pixel coordinates.

    Returns
    -------
    ndarray, shape (..., 2)
    """
    xy = np.asarray(xy, dtype=np.float64)
    if k1 == 0.0:
        return xy.copy()
    f, c = camera_matrix[0, 0], camera_matrix[:2, 2]
    n = (xy - c) / f
    r2 = np.sum(n * n, axis=-1, keepdims=True)
    return c + f * n * (1.0 + k1 * r2)


def undistort_points_exact(
    xy: ArrayLike, camera_matrix: FloatArray, k1: float, iterations: int = 12
) -> FloatArray:
    """Invert :func:`distort_points` by fixed-point iteration (vectorised).

    Parameters
    ----------
    xy : array_like, shape (..., 2)
        Distorted pixel coordinates.

    Returns
    -------
    ndarray, shape (..., 2)
        Ideal pixel coordinates.
    """
    xy = np.asarray(xy, dtype=np.float64)
    if k1 == 0.0:
        return xy.copy()
    f, cx, cy = camera_matrix[0, 0], camera_matrix[0, 2], camera_matrix[1, 2]
    dx, dy = (xy[..., 0] - cx) / f, (xy[..., 1] - cy) / f
    ux, uy = dx, dy
    for _ in range(iterations):
        s = 1.0 / (1.0 + k1 * (ux * ux + uy * uy))
        ux, uy = dx * s, dy * s
    return np.stack([cx + f * ux, cy + f * uy], axis=-1)


def homography_from_pose(
    center_px: ArrayLike,
    px_per_mm: float,
    angle_deg: float = 0.0,
    *,
    tilt_x_deg: float = 0.0,
    tilt_y_deg: float = 0.0,
    mirrored: bool = False,
    focal_px: float = 2000.0,
) -> FloatArray:
    """``pixel_H_mark`` of a plane seen by a pinhole camera.

    The mark centre images at ``center_px`` with ``px_per_mm`` pixels per mm
    (at the centre), rotated in the image by ``angle_deg`` (counter-clockwise as
    seen on screen is negative: positive angles turn x towards +y, i.e.
    clockwise on screen), and tilted about the mark's x and y axes for perspective.

    Parameters
    ----------
    center_px : array_like, shape (2,)
    px_per_mm : float
    angle_deg : float
    tilt_x_deg, tilt_y_deg : float
        Out-of-plane rotations (perspective); 0 gives a similarity.
    mirrored : bool
        Flip the mark's y axis (a plane seen from behind / mirrored optics).
    focal_px : float
        Focal length setting the strength of perspective.

    Returns
    -------
    ndarray, shape (3, 3)
    """
    c = np.asarray(center_px, dtype=np.float64).reshape(2)
    if not np.all(np.isfinite([*c, px_per_mm, angle_deg, tilt_x_deg, tilt_y_deg, focal_px])):
        raise InvalidInputError(
            f"homography_from_pose needs finite numbers, got center_px={c.tolist()}, "
            f"px_per_mm={px_per_mm}, angle_deg={angle_deg}, tilt=({tilt_x_deg}, {tilt_y_deg}), "
            f"focal_px={focal_px}"
        )
    if not (px_per_mm > 0 and focal_px > 0):
        raise InvalidInputError(f"px_per_mm and focal_px must be > 0, got {px_per_mm}, {focal_px}")
    a, tx, ty = np.radians([angle_deg, tilt_x_deg, tilt_y_deg])
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    rx = np.array([[1, 0, 0], [0, np.cos(tx), -np.sin(tx)], [0, np.sin(tx), np.cos(tx)]])
    ry = np.array([[np.cos(ty), 0, np.sin(ty)], [0, 1, 0], [-np.sin(ty), 0, np.cos(ty)]])
    m = np.diag([1.0, -1.0 if mirrored else 1.0, 1.0])
    r = rz @ rx @ ry @ m
    z0 = focal_px / px_per_mm  # mm: camera distance giving px_per_mm at the centre
    k = np.array([[focal_px, 0, c[0]], [0, focal_px, c[1]], [0, 0, 1.0]])
    h = k @ np.column_stack([r[:, 0], r[:, 1], [0.0, 0.0, z0]])
    return h / h[2, 2]


def _apply_h(h: FloatArray, xy: FloatArray) -> FloatArray:
    p = xy @ h[:2, :2].T + h[:2, 2]
    w = xy @ h[2, :2] + h[2, 2]
    return p / w[..., None]


def _fibonacci_lattice(n: int = 233, step: int = 144) -> FloatArray:
    """Rank-1 lattice of ``n`` points in the unit pixel, offsets from its centre.

    Fibonacci ``(n, step)`` makes it an n-rooks pattern (every x and every y
    offset distinct, spaced 1/n) with low discrepancy in every direction.
    """
    k = np.arange(n)
    return np.column_stack([(k + 0.5) / n, ((k * step) % n + 0.5) / n]) - 0.5


_EDGE_SAMPLES = _fibonacci_lattice()
#: Bilinear basis (1, tx, ty, tx·ty) of the edge samples, tx, ty in [0, 1] from the top-left corner.
_EDGE_BASIS = np.stack([np.ones(len(_EDGE_SAMPLES)), _EDGE_SAMPLES[:, 0] + 0.5,
                        _EDGE_SAMPLES[:, 1] + 0.5,
                        (_EDGE_SAMPLES[:, 0] + 0.5) * (_EDGE_SAMPLES[:, 1] + 0.5)])


def _reflectance(
    hinv: FloatArray, padded: NDArray[np.float32], scale: float, half: float,
    px: NDArray, py: NDArray, undistort: Callable[[FloatArray], FloatArray] | None,
) -> NDArray[np.float32]:
    """Reflectance at (distorted) pixel points (px, py), broadcast together."""
    if undistort is not None:
        pts = undistort(np.stack(np.broadcast_arrays(px, py), axis=-1))
        px, py = pts[..., 0], pts[..., 1]
    # float32 is ample: 6e-5 px resolution at 1000 px, far below the 1/466 px lattice step
    px = np.asarray(px, dtype=np.float32)
    py = np.asarray(py, dtype=np.float32)
    hs = (hinv * scale).astype(np.float32)  # rows 0, 1 scaled to cells per mm
    hw = hinv[2].astype(np.float32)
    wgt = hw[0] * px + hw[1] * py + hw[2]
    np.reciprocal(wgt, out=wgt)
    shift = np.float32(half + 1.0)  # cell indices shifted by one into the white-ringed bitmap
    n2 = np.float32(padded.shape[0] - 1)
    u = hs[0, 0] * px + hs[0, 1] * py + hs[0, 2]
    u *= wgt
    u += shift
    v = hs[1, 0] * px + hs[1, 1] * py + hs[1, 2]
    v *= wgt
    v += shift
    # clip first: for values >= 0 truncation is the floor
    j = np.clip(u, 0, n2, out=u).astype(np.intp)
    i = np.clip(v, 0, n2, out=v).astype(np.intp)
    return padded[i, j]


def _corner_field(undistort: Callable[[FloatArray], FloatArray], x0: int, y0: int, w: int,
                  h: int) -> FloatArray:
    """Ideal positions (h+1, w+1, 2) of the pixel corners of the box at (x0, y0), w × h px."""
    xs = x0 - 0.5 + np.arange(w + 1, dtype=np.float64)
    ys = y0 - 0.5 + np.arange(h + 1, dtype=np.float64)
    return np.asarray(undistort(np.stack(np.meshgrid(xs, ys), axis=-1)), dtype=np.float64)


class LensFieldCache:
    """Ideal positions of the pixel-corner lattice per lens, computed once and kept.

    Through a lens the renderer needs ``lens.undistort`` of every pixel corner of a
    mark's box, and their bilinear upsampling to the supersampling lattice. Both
    depend only on the lens and the supersampling, not on the frame, so they are
    computed once per tile of ``tile`` × ``tile`` pixels and kept in a bounded LRU:
    a frame only slices the tiles its box touches. Tiles are keyed on the lens's
    parameters with its principal point reduced modulo whole pixels (``cx -
    floor(cx)``): a lens shifted by whole pixels (a window cut out of a larger image,
    as :class:`calib.camera.SimCamera` renders) shares the tiles of the whole image.
    The positions are those of the uncached path to rounding (~1e-13 px; the
    rendered images are the same).

    Memory: 16 bytes per pixel corner (float64 x, y) plus 8 bytes per lattice point
    of each supersampling used (float32 x, y, the precision the renderer samples
    at): for a 1280 × 1024 image 21 MB + 42 MB at supersample 2 (84 MB at 3, 168
    MB at 4), for the parts of the image marks have been rendered in. The default
    bound ``max_bytes`` = 96 MB holds the whole field of configs/sim.toml's camera;
    the least recently used tiles are dropped first. Only :class:`calib.lens.Lens`
    is cached (frozen, hashable); other lens objects are undistorted per box.

    Parameters
    ----------
    max_bytes : int
        Upper bound of the memory kept, bytes.
    tile : int
        Tile side, pixels.
    """

    def __init__(self, max_bytes: int = 96 * 2**20, tile: int = 128) -> None:
        from collections import OrderedDict

        if tile < 1 or max_bytes < 0:
            raise InvalidInputError(f"LensFieldCache needs tile >= 1 and max_bytes >= 0, got "
                                    f"tile={tile!r}, max_bytes={max_bytes!r}")
        self.max_bytes = int(max_bytes)
        self.tile = int(tile)
        self._tiles: OrderedDict[tuple[Any, ...], Any] = OrderedDict()
        self._lock = threading.Lock()  # renders may run in several threads
        self._held = 0
        self.hits = 0
        self.misses = 0

    @property
    def nbytes(self) -> int:
        """Memory held by the tiles, bytes."""
        return self._held

    def clear(self) -> None:
        """Drop every tile (and reset the hit and miss counts)."""
        with self._lock:
            self._tiles.clear()
            self._held = 0
            self.hits = self.misses = 0

    @staticmethod
    def cacheable(lens: Any) -> bool:
        """True for the lenses this cache handles (:class:`calib.lens.Lens`)."""
        from calib.lens import Lens

        return type(lens) is Lens

    def _get(self, key: tuple[Any, ...], make: Callable[[], Any]) -> Any:
        with self._lock:
            t = self._tiles.get(key)
            if t is not None:
                self.hits += 1
                self._tiles.move_to_end(key)
                return t
            self.misses += 1
        t = make()  # outside the lock (make may get other tiles); a race computes it twice
        with self._lock:
            if key not in self._tiles:
                self._tiles[key] = t
                self._held += sum(a.nbytes for a in t)
            while self._held > self.max_bytes and len(self._tiles) > 1:
                _, old = self._tiles.popitem(last=False)
                self._held -= sum(a.nbytes for a in old)
        return t

    def _corners(self, canon: Any, ti: int, tj: int) -> FloatArray:
        """Corners a = tj·n .. tj·n + n, b = ti·n .. ti·n + n of ``canon`` (n + 1 each way)."""
        n = self.tile

        def make() -> tuple[FloatArray]:
            t = _corner_field(partial(canon.undistort, strict=False), tj * n, ti * n, n, n)
            t.setflags(write=False)
            return (t,)
        return self._get((canon, ti, tj), make)[0]

    def _planes(self, canon: Any, ti: int, tj: int, ss: int) -> tuple[NDArray, NDArray]:
        def make() -> tuple[NDArray, NDArray]:
            px, py = _upsample32(self._corners(canon, ti, tj), ss)
            px.setflags(write=False)
            py.setflags(write=False)
            return px, py
        return self._get((canon, ti, tj, ss), make)

    @staticmethod
    def _assemble(get: Callable[[int, int], NDArray], n: int, b0: int, b1: int, a0: int,
                  a1: int) -> NDArray:
        """Rows b0..b1-1, columns a0..a1-1 of a lattice stored as tiles of n × n (+1)."""
        rows = []
        for ti in range(b0 // n, (b1 - 1) // n + 1):
            r0, r1 = max(b0 - ti * n, 0), min(b1 - ti * n, n)
            cols = []
            for tj in range(a0 // n, (a1 - 1) // n + 1):
                c0, c1 = max(a0 - tj * n, 0), min(a1 - tj * n, n)
                cols.append(get(ti, tj)[r0:r1, c0:c1])
            rows.append(cols[0] if len(cols) == 1 else np.concatenate(cols, axis=1))
        return rows[0] if len(rows) == 1 else np.concatenate(rows, axis=0)

    def _canon(self, lens: Any, x0: int, y0: int) -> tuple[Any, int, int, int, int]:
        from dataclasses import replace

        ix, iy = math.floor(lens.cx), math.floor(lens.cy)
        canon = replace(lens, cx=lens.cx - ix, cy=lens.cy - iy)
        # corner (x0 - 0.5 + j) of the lens is corner (a - 0.5), a = x0 - ix + j, of canon
        return canon, ix, iy, x0 - ix, y0 - iy

    def field(self, lens: Any, x0: int, y0: int, w: int, h: int) -> FloatArray:
        """Ideal positions (h+1, w+1, 2) of the pixel corners of the box at (x0, y0), w × h px.

        ``lens.undistort`` of the corners ``(x0 - 0.5 + j, y0 - 0.5 + i)``, to rounding.
        """
        canon, ix, iy, a0, b0 = self._canon(lens, x0, y0)
        out = self._assemble(lambda ti, tj: self._corners(canon, ti, tj), self.tile,
                             b0, b0 + h + 1, a0, a0 + w + 1)
        if not np.isfinite(out).all():  # the lens is not invertible there: its own error
            return _corner_field(lens.undistort, x0, y0, w, h)
        return out + np.array([ix, iy], dtype=np.float64)

    def lattice(self, lens: Any, x0: int, y0: int, w: int, h: int,
                ss: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """The field of :meth:`field` upsampled ``ss`` times, float32 x and y planes.

        ``_upsample32(field(lens, x0, y0, w, h), ss)``, shapes (h·ss+1, w·ss+1).
        """
        canon, ix, iy, a0, b0 = self._canon(lens, x0, y0)
        n = self.tile * ss
        q0, p0 = a0 * ss, b0 * ss
        cut = (p0, p0 + h * ss + 1, q0, q0 + w * ss + 1)
        px = self._assemble(lambda ti, tj: self._planes(canon, ti, tj, ss)[0], n, *cut)
        py = self._assemble(lambda ti, tj: self._planes(canon, ti, tj, ss)[1], n, *cut)
        if not (np.isfinite(px).all() and np.isfinite(py).all()):
            return _upsample32(self.field(lens, x0, y0, w, h), ss)  # raises as uncached
        return ((px + np.float64(ix)).astype(np.float32),
                (py + np.float64(iy)).astype(np.float32))


#: The renderer's cache of lens fields (see :class:`LensFieldCache`).
LENS_FIELD_CACHE = LensFieldCache()


def _upsample32(g: FloatArray, ss: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Bilinear upsampling of a (h+1, w+1, 2) corner field to (h*ss+1, w*ss+1) x and y planes.

    Sample k of each pixel side is ``a (1 - k/ss) + b k/ss`` between its corners a, b,
    in float64 (rows first, then columns), rounded to float32 (the precision the
    renderer samples at), written into preallocated contiguous planes.
    """
    hp, wp = g.shape[0], g.shape[1]
    big_w, big_h = (wp - 1) * ss + 1, (hp - 1) * ss + 1
    planes = []
    for c in range(2):
        gc = g[..., c]
        rows = np.empty((hp, big_w), dtype=np.float64)
        rows[:, -1] = gc[:, -1]
        a, b = gc[:, :-1], gc[:, 1:]
        for k in range(ss):
            f = k / ss
            rows[:, k:big_w - 1:ss] = a * (1 - f) + b * f
        out = np.empty((big_h, big_w), dtype=np.float32)
        out[-1] = rows[-1]
        a, b = rows[:-1], rows[1:]
        for k in range(ss):
            f = k / ss
            out[k:big_h - 1:ss] = a * (1 - f) + b * f
        planes.append(out)
    return planes[0], planes[1]


def _render_coverage(
    spec_h: FloatArray,
    bits: NDArray[np.uint8],
    size_mm: float,
    box: tuple[int, int, int, int],
    ss: int,
    corner_field: Callable[[int, int, int, int], FloatArray] | None,
    lattice: Callable[..., tuple[NDArray, NDArray]] | None = None,
) -> NDArray[np.float32]:
    """Reflectance (0 black .. 1 white) of the pixels in ``box`` = (x0, y0, x1, y1).

    A lattice of ``ss + 1`` points per pixel side, pixel borders included, finds
    the pixels that an edge crosses; those are integrated with a 233-point
    Fibonacci lattice (n-rooks: an axis-aligned edge is placed to 1/466 px), the
    others are uniform and exact. Through a lens, the pixel corners are undistorted
    exactly and the points inside a pixel bilinearly between them (the lens is
    smooth: ≤ 5e-5 px from the exact inverse for |k1| = 0.1 at f = 1280 px, far
    below the lattice's 1/466 px), which is 3-5x faster than inverting the lens at
    every sample. ``corner_field(x0, y0, w, h)`` gives the undistorted corners (None:
    no lens), ``lattice(x0, y0, w, h, ss)`` (optional) their upsampling as
    :func:`_upsample32` does; :data:`LENS_FIELD_CACHE` keeps both across frames.
    """
    import cv2

    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    hinv = np.linalg.inv(spec_h)
    n = bits.shape[0]
    padded = np.pad(bits.astype(np.float32), 1, constant_values=1.0)
    args = (hinv, padded, n / size_mm, n / 2.0)
    field = None if corner_field is None else corner_field(x0, y0, w, h)
    if lattice is not None:
        ux, uy = lattice(x0, y0, w, h, ss)
        lat = _reflectance(*args, ux, uy, None)
    elif field is None:
        xs = x0 - 0.5 + np.arange(w * ss + 1) / ss
        ys = y0 - 0.5 + np.arange(h * ss + 1) / ss
        lat = _reflectance(*args, xs[None, :], ys[:, None], None)  # (h*ss+1, w*ss+1)
    else:
        ux, uy = _upsample32(field, ss)
        lat = _reflectance(*args, ux, uy, None)
    lat8 = (lat > 0.5).astype(np.uint8)
    kernel = np.ones((ss + 1, ss + 1), np.uint8)
    hi = cv2.dilate(lat8, kernel, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
    lo = cv2.erode(lat8, kernel, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
    hi, lo = hi[: h * ss : ss, : w * ss : ss], lo[: h * ss : ss, : w * ss : ss]
    out = lo.astype(np.float32)
    mixed = np.nonzero(hi != lo)
    if mixed[0].size:
        if field is None:
            cy = (mixed[0] + y0)[:, None] + _EDGE_SAMPLES[None, :, 1]
            cx = (mixed[1] + x0)[:, None] + _EDGE_SAMPLES[None, :, 0]
        else:
            # bilinear between the pixel's corners, g00 + tx·Δx + ty·Δy + tx·ty·Δxy: one
            # (2M, 4) × (4, 233) product (einsum, not BLAS: OpenBLAS's threads would spin
            # on the other core after this small product, costing more than it saves)
            i, j = mixed
            g00, g01 = field[i, j], field[i, j + 1]
            g10, g11 = field[i + 1, j], field[i + 1, j + 1]
            coef = np.stack([g00, g01 - g00, g10 - g00, g11 - g01 - g10 + g00], axis=1)
            pts = np.einsum("mk,kn->mn", np.ascontiguousarray(coef.transpose(2, 0, 1))
                            .reshape(-1, 4), _EDGE_BASIS)
            cx, cy = pts[: i.size], pts[i.size:]
        out[mixed] = _reflectance(*args, cx, cy, None).mean(axis=1)
    return out


def _merge_overlapping(rects: list[tuple[int, int, int, int]]) -> list[tuple[int, int, int, int]]:
    """Replace overlapping rectangles (x0, y0, x1, y1) by their bounding box until none overlap."""
    out = list(rects)
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i], out[j]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    out[i] = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return out


def render_marks(
    size_wh: tuple[int, int],
    marks: Sequence[MarkSpec],
    *,
    blur_sigma: float = 1.0,
    noise_sigma: float = 2.0,
    shot_noise: bool = True,
    gain: float = 1.0,
    offset: float = 0.0,
    background: float = 200,
    foreground: float = 30,
    vignetting: float = 0.0,
    radial_k1: float = 0.0,
    lens: Any = None,
    bit_depth: int = 8,
    supersample: int = 4,
    seed: int | np.random.Generator | None = None,
    electrons_per_dn: float = 40.0,
    lens_cache: bool = True,
) -> Rendered:
    """Render marks on white paper with exact truth.

    Parameters
    ----------
    size_wh : (int, int)
        Image width and height, pixels.
    marks : sequence of MarkSpec
    blur_sigma : float
        Gaussian PSF standard deviation, px (0 disables).
    noise_sigma : float
        Gaussian read noise, DN (8-bit scale).
    shot_noise : bool
        Add photon shot noise of variance ``signal / electrons_per_dn`` DN².
    gain, offset : float
        ``DN = offset + gain · vignette · radiance``.
    background, foreground : float
        Radiance (DN) of white paper and black ink.
    vignetting : float
        Relative fall-off at the image corners: ``1 - vignetting · (r / r_corner)²``.
    radial_k1 : float
        Radial distortion about the image centre, see :func:`camera_model` (the older
        one-coefficient model; use ``lens`` for OpenCV's full model).
    lens : calib.lens.Lens or None
        OpenCV's lens model (k1, k2, p1, p2, k3, focal length, principal point),
        or any object with vectorised ``distort(xy)`` and ``undistort(xy)`` on
        pixel arrays (..., 2). The marks' ``pixel_H_mark`` map to ideal pixels and
        the image is rendered through the lens; the truth holds both. Exclusive
        with ``radial_k1``.
    bit_depth : {8, 16}
    supersample : int
        Samples per pixel along each axis for the area sampling (>= 1).
    seed : int, Generator or None
        Noise seed.
    electrons_per_dn : float
        Conversion gain for the shot noise.
    lens_cache : bool
        Take the undistorted pixel corners of a :class:`calib.lens.Lens` from
        :data:`LENS_FIELD_CACHE` (computed once per lens, see :class:`LensFieldCache`);
        False undistorts them for every mark (the same image to rounding, slower).

    Returns
    -------
    Rendered

    Raises
    ------
    InvalidInputError
        Bad sizes, bit depth, supersampling, unknown family or id, or both
        ``radial_k1`` and ``lens``.
    """
    w, h = (int(v) for v in size_wh)
    if w < 1 or h < 1:
        raise InvalidInputError(f"image size must be positive, got {size_wh!r}")
    if bit_depth not in (8, 16):
        raise InvalidInputError(f"bit_depth must be 8 or 16, got {bit_depth!r}")
    if int(supersample) < 1:
        raise InvalidInputError(f"supersample must be >= 1, got {supersample!r}")
    if blur_sigma < 0 or noise_sigma < 0:
        raise InvalidInputError(
            f"blur_sigma and noise_sigma must be >= 0, got {blur_sigma}, {noise_sigma}"
        )
    numbers = dict(blur_sigma=blur_sigma, noise_sigma=noise_sigma, gain=gain, offset=offset,
                   background=background, foreground=foreground, vignetting=vignetting,
                   radial_k1=radial_k1, electrons_per_dn=electrons_per_dn)
    for name, value in numbers.items():
        if not math.isfinite(value):
            raise InvalidInputError(f"{name} must be a finite number, got {value!r}")
    if not electrons_per_dn > 0:
        raise InvalidInputError(f"electrons_per_dn must be > 0, got {electrons_per_dn!r}")
    ss = int(supersample)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    cam, dist = camera_model((w, h), radial_k1)
    if lens is not None:
        if radial_k1 != 0.0:
            raise InvalidInputError("pass either lens= (OpenCV's model) or radial_k1=, not both")
        distort, undistort = lens.distort, lens.undistort
        lens_k, lens_d = getattr(lens, "camera_matrix", None), getattr(lens, "dist_coeffs", None)
        if lens_k is not None and lens_d is not None:
            cam_out = np.asarray(lens_k, dtype=np.float64)
            dist_out = np.asarray(lens_d, dtype=np.float64).reshape(-1)
        else:
            cam_out, dist_out = cam, np.full(5, np.nan)
    elif radial_k1 != 0.0:
        def distort(xy: FloatArray) -> FloatArray:
            return distort_points(xy, cam, radial_k1)

        def undistort(xy: FloatArray) -> FloatArray:
            return undistort_points_exact(xy, cam, radial_k1)
        cam_out, dist_out = cam, dist
    else:
        distort, undistort = np.copy, None
        cam_out, dist_out = cam, dist
    corner_field: Callable[[int, int, int, int], FloatArray] | None = None
    lattice = None
    if undistort is not None:
        if lens_cache and LensFieldCache.cacheable(lens):
            corner_field = partial(LENS_FIELD_CACHE.field, lens)
            lattice = partial(LENS_FIELD_CACHE.lattice, lens)
        else:
            corner_field = partial(_corner_field, undistort)

    refl = np.ones((h, w), dtype=np.float32)
    truths: list[MarkTruth] = []
    dirty: list[tuple[int, int, int, int]] = []
    t = np.linspace(-0.5, 0.5, 65)
    border = np.concatenate(
        [np.column_stack([t, np.full_like(t, -0.5)]), np.column_stack([np.full_like(t, 0.5), t]),
         np.column_stack([t, np.full_like(t, 0.5)]), np.column_stack([np.full_like(t, -0.5), t])]
    )
    for spec in marks:
        fam = resolve_family(spec.family)
        bits = marker_bitmap(fam, spec.tag_id)
        hmat = np.asarray(spec.pixel_H_mark, dtype=np.float64)
        if hmat.shape != (3, 3) or not np.all(np.isfinite(hmat)):
            raise InvalidInputError(f"pixel_H_mark must be a finite 3x3 matrix, got {hmat!r}")
        if not 0 < spec.size_mm < math.inf:
            raise InvalidInputError(f"size_mm must be > 0 and finite, got {spec.size_mm!r}")
        s = float(spec.size_mm)
        ci = _apply_h(hmat, _UNIT_CORNERS * s)
        cc = _apply_h(hmat, np.zeros((1, 2)))[0]
        truths.append(
            MarkTruth(
                tag_id=int(spec.tag_id), family=fam.name,
                corners=np.asarray(distort(ci), dtype=np.float64),
                center=np.asarray(distort(cc), dtype=np.float64),
                corners_ideal=ci, center_ideal=cc,
            )
        )
        outline = np.asarray(distort(_apply_h(hmat, border * s)), dtype=np.float64)
        x0 = max(int(math.floor(outline[:, 0].min())) - 1, 0)
        y0 = max(int(math.floor(outline[:, 1].min())) - 1, 0)
        x1 = min(int(math.ceil(outline[:, 0].max())) + 2, w)
        y1 = min(int(math.ceil(outline[:, 1].max())) + 2, h)
        if x1 <= x0 or y1 <= y0:
            continue  # entirely outside the frame
        cov = _render_coverage(hmat, bits, s, (x0, y0, x1, y1), ss, corner_field, lattice)
        np.minimum(refl[y0:y1, x0:x1], cov, out=refl[y0:y1, x0:x1])
        dirty.append((x0, y0, x1, y1))

    img = refl  # radiance, computed in place (float32 throughout)
    img *= np.float32(background - foreground)
    img += np.float32(foreground)
    if blur_sigma > 0:
        import cv2

        pad = int(math.ceil(4 * blur_sigma)) + 1
        rects = [(max(x0 - pad, 0), max(y0 - pad, 0), min(x1 + pad, w), min(y1 + pad, h))
                 for x0, y0, x1, y1 in dirty]
        for a0, b0, a1, b1 in _merge_overlapping(rects):
            # each pixel is blurred once: overlapping windows (marks closer than 2 pads)
            # are merged, otherwise a mark's edges near another mark would be blurred twice
            # and cut at the other window's border
            sub = np.ascontiguousarray(img[b0:b1, a0:a1])
            img[b0:b1, a0:a1] = cv2.GaussianBlur(
                sub, (0, 0), blur_sigma, borderType=cv2.BORDER_REPLICATE
            )
    signal = img
    if gain != 1.0:
        signal *= np.float32(gain)
    if vignetting:
        yy, xx = np.ogrid[0:h, 0:w]
        r2 = ((xx - cam[0, 2]) ** 2 + (yy - cam[1, 2]) ** 2).astype(np.float32)
        signal *= 1.0 - np.float32(vignetting) * r2 / np.float32(cam[0, 2] ** 2 + cam[1, 2] ** 2)
    noise = None
    if shot_noise:
        sd = np.maximum(signal, 0)
        sd *= np.float32(1.0 / electrons_per_dn)
        sd += np.float32(noise_sigma**2)
        np.sqrt(sd, out=sd)
        noise = rng.standard_normal((h, w), dtype=np.float32)
        noise *= sd
    elif noise_sigma > 0:
        noise = rng.standard_normal((h, w), dtype=np.float32)
        noise *= np.float32(noise_sigma)
    out = signal
    if offset:
        out += np.float32(offset)
    if noise is not None:
        out += noise
    top = 255.0
    if bit_depth == 16:
        out *= np.float32(257.0)
        top = 65535.0
    np.rint(out, out=out)
    np.clip(out, 0, top, out=out)
    return Rendered(out.astype(np.uint16 if bit_depth == 16 else np.uint8), truths, cam_out,
                    dist_out)
