"""Sub-pixel geometry shared by the backends: edge refinement, centre, bit reading.

Edge refinement (``refine="edges"``, the default): the libraries' corners come
from a few pixels around each corner; the outer edges of the black border carry
far more information. For each edge, intensity profiles are sampled along the
outward normal at about one profile per pixel over the middle 76 % of the edge
(bilinear interpolation every 0.5 px, OpenCV pixel convention; the window is
±0.45 cell, at most ±5 px). The edge offset of each profile is found by the
area (first-moment) method: for a step from the black
level ``B`` to the white level ``W`` blurred by any symmetric PSF,
``∫_{-R}^{R} (I(s) - B) / (W - B) ds = R - e`` where ``e`` is the edge position.
The black and white levels are planes over the mark, fitted to the profile
ends of all four edges and evaluated at every sample (an illumination gradient
such as vignetting is followed; common level noise only scales the square and
leaves the centre where it is). A total-least-squares line is fitted to each
edge's points (outliers beyond 3.5 MAD rejected) and adjacent lines are
intersected. A further pass, re-centred on the new lines, runs only when the
blurred transition came near the end of the window (at most three passes).

Under lens distortion the border is straight only in undistorted (ideal)
pixels. Given the lens, the same steps run with the lines kept in ideal pixels:
each profile is placed on the image of the current ideal line, across the image
of the edge (the window follows the curved edge), sampled in the raw image, and
its edge point is undistorted before the line fit; corners are intersected in
ideal pixels. The centre is then the intersection of the ideal diagonals, which
the caller maps back through the lens (:func:`calib.detect.detect`, ``lens=``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = ["center_from_corners", "refine_edges", "EdgeFit", "read_bits", "homography_unit"]

_UNIT = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]], dtype=np.float64)


def center_from_corners(corners: FloatArray) -> FloatArray:
    """Intersection of the diagonals: the exact image of a square's centre under any homography.

    Parameters
    ----------
    corners : ndarray, shape (4, 2)
        In cyclic order.

    Returns
    -------
    ndarray, shape (2,)
    """
    c = np.asarray(corners, dtype=np.float64)
    p0, p1, p2, p3 = c
    d1, d2 = p2 - p0, p3 - p1
    den = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(den) < 1e-12:
        return c.mean(axis=0)
    r = p1 - p0
    t = (r[0] * d2[1] - r[1] * d2[0]) / den
    return p0 + t * d1


def homography_unit(corners: FloatArray) -> FloatArray:
    """Homography from the unit square (centre 0, corners ±0.5, fixed order) to ``corners``."""
    import cv2

    return cv2.getPerspectiveTransform(
        _UNIT.astype(np.float32), np.asarray(corners, dtype=np.float32)
    ).astype(np.float64)


def _apply_h(h: FloatArray, xy: FloatArray) -> FloatArray:
    p = xy @ h[:2, :2].T + h[:2, 2]
    return p / (xy @ h[2, :2] + h[2, 2])[..., None]


def _sample(img: NDArray[np.float32], pts: FloatArray) -> NDArray[np.float32]:
    """Bilinear samples of ``img`` at ``pts`` (..., 2) (OpenCV convention; NaN outside)."""
    import cv2

    shape = pts.shape[:-1]
    cols = shape[-1] if len(shape) >= 2 else max(len(pts), 1)
    flat = pts.reshape(-1, cols, 2).astype(np.float32)  # 2-D maps: remap needs sides < 32767
    out = cv2.remap(
        img, np.ascontiguousarray(flat[..., 0]), np.ascontiguousarray(flat[..., 1]),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"),
    )
    return out.reshape(shape)


def _remap(img: NDArray[np.float32], mapx: NDArray[np.float32],
           mapy: NDArray[np.float32]) -> NDArray[np.float32]:
    """Bilinear samples at (mapx, mapy) of any shape (..., S); NaN outside ``img``."""
    import cv2

    shape = mapx.shape
    out = cv2.remap(img, mapx.reshape(-1, shape[-1]), mapy.reshape(-1, shape[-1]),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
    return out.reshape(shape)


@dataclass(frozen=True)
class EdgeFit:
    """Result of :func:`refine_edges`.

    Attributes
    ----------
    corners : ndarray, shape (4, 2)
        Refined corners (ideal pixels when a lens was given).
    ok : bool
        False when refinement failed and ``corners`` are the input corners.
    contrast : float
        White minus black level, DN of the 8-bit image.
    sharpness : float
        Peak slope of the mean normalised edge profile, 1/px
        (``1 / (σ √(2π))`` for a Gaussian blur of σ px).
    edge_rms : float
        RMS distance of the edge points from their fitted lines, px.
    """

    corners: FloatArray
    ok: bool
    contrast: float
    sharpness: float
    edge_rms: float


def _fit_lines(pts: FloatArray, valid: NDArray[np.bool_]) -> tuple[FloatArray, FloatArray,
                                                                    FloatArray, NDArray]:
    """TLS lines through the points of each edge, with one MAD outlier-rejection pass.

    Parameters
    ----------
    pts : ndarray, shape (E, M, 2)
    valid : ndarray of bool, shape (E, M)

    Returns
    -------
    centre : (E, 2), direction : (E, 2) unit, residuals : (E, M), keep : (E, M) bool
    """
    keep = valid.copy()
    for it in range(2):
        w = keep.astype(np.float64)
        n = w.sum(axis=1, keepdims=True)
        c = (pts * w[..., None]).sum(axis=1) / n
        d = (pts - c[:, None, :]) * w[..., None]
        sxx = (d[..., 0] ** 2).sum(axis=1)
        syy = (d[..., 1] ** 2).sum(axis=1)
        sxy = (d[..., 0] * d[..., 1]).sum(axis=1)
        ang = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # direction of largest spread
        u = np.column_stack([np.cos(ang), np.sin(ang)])
        res = (pts[..., 1] - c[:, 1:2]) * u[:, 0:1] - (pts[..., 0] - c[:, 0:1]) * u[:, 1:2]
        if it == 1:
            break
        a = np.abs(res) * w
        rms = np.sqrt((a * a).sum(axis=1) / n[:, 0])
        if np.all(a.max(axis=1) <= 3.5 * rms):
            break  # no outlier: one fit is enough
        r = np.sort(np.where(keep, np.abs(res), np.inf), axis=1)
        n_keep = keep.sum(axis=1)
        mad = 1.4826 * r[np.arange(len(r)), n_keep // 2][:, None]  # residuals are centred
        new_keep = valid & (np.abs(res) <= np.maximum(3.5 * mad, 0.02))
        if np.any(new_keep.sum(axis=1) < np.maximum(3, valid.sum(axis=1) // 3)):
            break
        keep = new_keep
    return c, u, res, keep


def _level_plane(mapx: NDArray, mapy: NDArray, prof: NDArray, valid: NDArray,
                 ends: slice) -> NDArray | None:
    """Grey level as a plane a + b x + c y fitted to the samples ``prof[..., ends]``.

    Least squares (normal equations), refitted once without samples beyond 3.5 MAD
    (clutter near the mark). Returns the plane evaluated at every sample, shape of
    ``prof``, or None when there are too few samples.
    """
    x = mapx[..., ends][valid].ravel().astype(np.float64)
    y = mapy[..., ends][valid].ravel().astype(np.float64)
    v = prof[..., ends][valid].ravel().astype(np.float64)
    if v.size < 6:
        return None
    xc, yc = x.mean(), y.mean()
    a = np.column_stack([np.ones_like(x), x - xc, y - yc])
    ata = a.T @ a
    try:
        coef = np.linalg.solve(ata, a.T @ v)
        r = v - a @ coef
        mad = 1.4826 * np.median(np.abs(r))
        bad = np.abs(r) > max(3.5 * mad, 1e-6)
        if 0 < bad.sum() <= v.size - 6:  # refit without the outliers
            ab = a[bad]
            coef = np.linalg.solve(ata - ab.T @ ab, a.T @ v - ab.T @ v[bad])
    except np.linalg.LinAlgError:  # all samples on a line: a constant level
        coef = np.array([np.median(v), 0.0, 0.0])
    return (coef[0] + coef[1] * (mapx - np.float32(xc)) + coef[2] * (mapy - np.float32(yc))
            ).astype(np.float32)


def _intersect(c1: FloatArray, d1: FloatArray, c2: FloatArray, d2: FloatArray) -> FloatArray:
    """Intersections of lines (c1 + t d1) and (c2 + s d2), row-wise: (E, 2)."""
    den = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    r = c2 - c1
    t = (r[:, 0] * d2[:, 1] - r[:, 1] * d2[:, 0]) / den
    return c1 + t[:, None] * d1


def _corners_from_lines(c: FloatArray, u: FloatArray) -> FloatArray:
    """Corner k is where edge k-1 meets edge k."""
    return _intersect(np.roll(c, 1, axis=0), np.roll(u, 1, axis=0), c, u)


_FAIL = float("nan")
#: Spacing of the samples along a profile, px.
SAMPLE_STEP = 0.5
#: Spacing of the profiles along an edge, px.
PROFILE_SPACING = 1.0


def refine_edges(
    gray: NDArray,
    corners: FloatArray,
    n_cells: int,
    *,
    lens: Any = None,
    passes: int = 3,
) -> EdgeFit:
    """Refine the outer corners of a square mark from its four edges.

    Parameters
    ----------
    gray : ndarray, shape (H, W)
        The image (any real dtype).
    corners : ndarray, shape (4, 2)
        Initial corners in cyclic order, within about 1.5 px.
    n_cells : int
        Cells across the black square (marker bits + 2 border cells); sets the
        profile half-length (at most 0.45 of a cell, at most 5 px).
    lens : calib.lens.Lens, calib.detect.Undistorter or None
        The camera's lens (any object with vectorised ``distort(xy)`` and
        ``undistort(xy)`` on pixel arrays (..., 2)). The border is then a straight
        square in undistorted (ideal) pixels and curved in the image: the profiles
        are placed along the image of the current ideal lines, across the image of
        the edge (so the window stays centred on the curved edge), sampled in the
        raw image, and the edge points found there are undistorted; the lines are
        fitted and intersected in ideal pixels, and ``corners`` are ideal pixels.
    passes : int
        Most passes; another pass, centred on the new lines, runs only while an
        edge's blur (3σ, from the measured profile slope) plus its offset from the
        window centre comes within 10 % of the window's end.

    Returns
    -------
    EdgeFit
    """
    c0 = np.asarray(corners, dtype=np.float64)
    fail = EdgeFit(c0, False, _FAIL, _FAIL, _FAIL)
    lens_px = np.linalg.norm(np.roll(c0, -1, axis=0) - c0, axis=1)  # side lengths
    if not np.all(np.isfinite(c0)) or lens_px.min() < 8:
        return fail
    cell = lens_px.min() / n_cells
    half = float(np.clip(0.45 * cell, 1.0, 5.0))
    n_s = 2 * int(np.ceil(half / SAMPLE_STEP)) + 1
    s = np.linspace(-half, half, n_s)  # (S,) symmetric, ends exactly at +-half
    step = float(s[1] - s[0])
    nend = max(2, int(round(0.6 / step)))
    h, w = gray.shape[:2]
    pad = int(np.ceil(half)) + 4
    x0 = max(int(np.floor(c0[:, 0].min())) - pad, 0)
    y0 = max(int(np.floor(c0[:, 1].min())) - pad, 0)
    x1 = min(int(np.ceil(c0[:, 0].max())) + pad + 1, w)
    y1 = min(int(np.ceil(c0[:, 1].max())) + pad + 1, h)
    roi = np.ascontiguousarray(gray[y0:y1, x0:x1], dtype=np.float32)
    off = np.array([x0, y0], dtype=np.float64)

    m = int(np.clip(round(0.76 * lens_px.min() / PROFILE_SPACING), 6, 400))
    t = np.linspace(0.12, 0.88, m)[None, :, None]  # (1, m, 1)
    nxt = [1, 2, 3, 0]
    start = c0 if lens is None else np.asarray(lens.undistort(c0), dtype=np.float64)
    if not np.all(np.isfinite(start)):
        return fail
    cur = start  # ideal pixels with a lens
    s32 = s.astype(np.float32)
    for _ in range(max(1, passes)):
        d = cur[nxt] - cur  # edge vectors (4, 2)
        u = d / np.sqrt((d * d).sum(axis=1))[:, None]
        nrm = np.column_stack([-u[:, 1], u[:, 0]])
        mid = 0.5 * (cur + cur[nxt]) - cur.mean(axis=0)
        nrm *= np.where((mid * nrm).sum(axis=1) < 0, -1.0, 1.0)[:, None]  # outward
        base = cur[:, None, :] + t * d[:, None, :]  # profile bases on the current lines (4, m, 2)
        if lens is None:
            normal = np.broadcast_to(nrm[:, None, :], base.shape)
        else:
            # the image of the ideal line through the lens, and its normal there
            tan = (np.asarray(lens.distort(base + 0.5 * u[:, None, :]), dtype=np.float64)
                   - np.asarray(lens.distort(base - 0.5 * u[:, None, :]), dtype=np.float64))
            base = np.asarray(lens.distort(base), dtype=np.float64)
            tan /= np.linalg.norm(tan, axis=-1, keepdims=True)
            normal = np.stack([-tan[..., 1], tan[..., 0]], axis=-1)
            normal *= np.where((normal * nrm[:, None, :]).sum(axis=-1) < 0, -1.0, 1.0)[..., None]
        bx, by = base[..., 0] - off[0], base[..., 1] - off[1]
        nx32, ny32 = normal[..., 0:1].astype(np.float32), normal[..., 1:2].astype(np.float32)
        mapx = bx.astype(np.float32)[..., None] + s32 * nx32
        mapy = by.astype(np.float32)[..., None] + s32 * ny32
        prof = _remap(roi, mapx, mapy)  # (4, m, S)
        valid = np.isfinite(prof).all(axis=2)
        all_valid = bool(valid.all())
        if not all_valid and np.any(valid.sum(axis=1) < 4):
            return fail
        # black and white levels as planes over the mark, fitted to the profile ends of
        # all four edges: common noise moves every edge alike (the square scales, the
        # centre stays) and an illumination gradient (vignetting) is followed
        blk_s = _level_plane(mapx, mapy, prof, valid, slice(0, nend))
        wht_s = _level_plane(mapx, mapy, prof, valid, slice(n_s - nend, n_s))
        if blk_s is None or wht_s is None:
            return fail
        span = wht_s - blk_s
        contrast = float(np.median(span))
        if not contrast >= 5.0 or not np.all(span > 0.25 * contrast):
            return EdgeFit(c0, False, contrast, _FAIL, _FAIL)
        q = (prof - blk_s) / span
        # area method, trapezoid rule over [-half, half]: edge offset along the normal
        e = half - step * (q.sum(axis=2) - 0.5 * (q[..., 0] + q[..., -1]))
        if not all_valid:
            e = np.where(valid, e, 0.0)
        edge_pts = base + e[..., None] * normal  # in the image
        if lens is not None:
            edge_pts = np.asarray(lens.undistort(edge_pts), dtype=np.float64)
        c, u, res, keep = _fit_lines(edge_pts, valid)
        new = _corners_from_lines(c, u)
        if not np.all(np.isfinite(new)) or np.abs(new - start).max() > 3.0:
            return fail
        cur = new
        mean_prof = (q if all_valid else q[valid][None]).reshape(-1, n_s).mean(axis=0)
        sharp = float(np.max(np.diff(mean_prof)) / step)
        spread = 3.0 / (max(sharp, 1e-3) * np.sqrt(2 * np.pi))  # 3 sigma of the edge blur
        shift = float(np.abs(np.median(e, axis=1)).max())
        if shift + spread < 0.9 * half:
            break  # the transition lay inside the window: re-centring changes nothing
    edge_rms = float(np.sqrt(np.mean(res[keep] ** 2)))
    return EdgeFit(cur, True, contrast, sharp, edge_rms)


def read_bits(
    gray: NDArray, corners: FloatArray, n_cells: int
) -> tuple[NDArray[np.uint8], float, float]:
    """Sample the cell centres of a mark through the homography of its corners.

    Parameters
    ----------
    gray : ndarray, shape (H, W)
    corners : ndarray, shape (4, 2)
        Fixed order (TL, TR, BR, BL as printed).
    n_cells : int
        Cells across the black square, border included.

    Returns
    -------
    bits : ndarray of uint8, shape (n_cells - 2, n_cells - 2)
        1 = white, in the printed orientation.
    margin : float
        Smallest distance of a data cell from the black/white threshold, DN.
    border_ok : float
        Fraction of border cells read as black.
    """
    hmat = homography_unit(corners)
    g = (np.arange(n_cells) + 0.5) / n_cells - 0.5
    gx, gy = np.meshgrid(g, g)
    pts = _apply_h(hmat, np.stack([gx, gy], axis=-1))
    vals = _sample(gray, pts).astype(np.float32)
    border = np.ones((n_cells, n_cells), dtype=bool)
    border[1:-1, 1:-1] = False
    inner = vals[1:-1, 1:-1]
    blk = float(np.nanmedian(vals[border]))
    wht = float(np.nanmax(inner)) if np.isfinite(inner).any() else blk
    thr = 0.5 * (blk + wht)
    bits = (inner > thr).astype(np.uint8)
    margin = float(np.nanmin(np.abs(inner - thr)))
    border_ok = float(np.mean(vals[border] < thr))
    return bits, margin, border_ok
