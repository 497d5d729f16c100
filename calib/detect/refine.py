"""Sub-pixel geometry shared by the backends: edge refinement, centre, bit reading.

Edge refinement (``refine="edges"``, the default): the libraries' corners come
from a few pixels around each corner; the outer edges of the black border carry
far more information. For each edge, intensity profiles are sampled along the
outward normal at about one profile per pixel over the middle 76 % of the edge
(bilinear interpolation, OpenCV pixel convention). The edge offset of each
profile is found by the area (first-moment) method: for a step from the black
level ``B`` to the white level ``W`` blurred by any symmetric PSF,
``∫_{-R}^{R} (I(s) - B) / (W - B) ds = R - e`` where ``e`` is the edge position.
Levels come from the profile ends of that edge (medians). A total-least-squares
line is fitted to the edge points (outliers beyond 3.5 MAD rejected) and
adjacent lines are intersected. Two passes, the second re-centred on the first
lines. A level error moves all four edges alike, so it scales the square but
leaves the centre where it is.
"""

from __future__ import annotations

from dataclasses import dataclass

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
    flat = pts.reshape(1, -1, 2).astype(np.float32)
    out = cv2.remap(
        img, flat[..., 0], flat[..., 1], cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"),
    )
    return out.reshape(shape)


@dataclass(frozen=True)
class EdgeFit:
    """Result of :func:`refine_edges`.

    Attributes
    ----------
    corners : ndarray, shape (4, 2)
        Refined corners (ideal pixels when an undistorter was given).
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


def _fit_line(pts: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """TLS line through ``pts`` (M, 2) with MAD outlier rejection: (point, direction, residuals)."""
    keep = np.ones(len(pts), dtype=bool)
    for _ in range(2):
        c = pts[keep].mean(axis=0)
        _, _, vt = np.linalg.svd(pts[keep] - c, full_matrices=False)
        d = vt[0]
        nrm = np.array([-d[1], d[0]])
        res = (pts - c) @ nrm
        mad = 1.4826 * np.median(np.abs(res[keep] - np.median(res[keep])))
        new_keep = np.abs(res) <= max(3.5 * mad, 0.02)
        if new_keep.sum() < max(3, len(pts) // 3) or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return c, d, res[keep]


def _intersect(c1: FloatArray, d1: FloatArray, c2: FloatArray, d2: FloatArray) -> FloatArray:
    den = d1[0] * d2[1] - d1[1] * d2[0]
    r = c2 - c1
    t = (r[0] * d2[1] - r[1] * d2[0]) / den
    return c1 + t * d1


def refine_edges(
    gray: NDArray,
    corners: FloatArray,
    n_cells: int,
    *,
    undistort=None,  # noqa: ANN001 - callable (N,2)->(N,2) or None
    passes: int = 2,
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
        profile half-length (at most 0.45 of a cell).
    undistort : callable or None
        Maps distorted pixel points (N, 2) to ideal ones; the final lines are then
        fitted to the undistorted edge points and the corners are ideal pixels.
    passes : int

    Returns
    -------
    EdgeFit
    """
    c0 = np.asarray(corners, dtype=np.float64)
    lens = np.linalg.norm(np.roll(c0, -1, axis=0) - c0, axis=1)
    if not np.all(np.isfinite(c0)) or lens.min() < 8:
        return EdgeFit(c0, False, float("nan"), float("nan"), float("nan"))
    cell = lens.min() / n_cells
    half = float(np.clip(0.45 * cell, 1.0, 5.0))
    n_s = 2 * int(np.ceil(half / 0.25)) + 1
    s = np.linspace(-half, half, n_s)  # (S,) symmetric, ends exactly at +-half
    step = float(s[1] - s[0])
    h, w = gray.shape[:2]
    pad = int(np.ceil(half)) + 4
    x0 = max(int(np.floor(c0[:, 0].min())) - pad, 0)
    y0 = max(int(np.floor(c0[:, 1].min())) - pad, 0)
    x1 = min(int(np.ceil(c0[:, 0].max())) + pad + 1, w)
    y1 = min(int(np.ceil(c0[:, 1].max())) + pad + 1, h)
    roi = np.ascontiguousarray(gray[y0:y1, x0:x1], dtype=np.float32)
    off = np.array([x0, y0], dtype=np.float64)

    lines: list[tuple[FloatArray, FloatArray]] = [
        (c0[k], (c0[(k + 1) % 4] - c0[k]) / lens[k]) for k in range(4)
    ]
    seg = [(c0[k], c0[(k + 1) % 4]) for k in range(4)]
    centroid = c0.mean(axis=0)
    edge_pts: list[FloatArray] = []
    profiles: list[NDArray[np.float32]] = []
    contrast = float("nan")
    for _ in range(passes):
        edge_pts, profiles, normals = [], [], []
        for k in range(4):
            a, b = seg[k]
            length = float(np.linalg.norm(b - a))
            m = int(np.clip(round(0.76 * length), 6, 400))
            t = np.linspace(0.12, 0.88, m)
            c, d = lines[k]
            base = a + t[:, None] * (b - a)
            base = c + ((base - c) @ d)[:, None] * d  # project onto the current line
            nrm = np.array([-d[1], d[0]])
            if (base.mean(axis=0) - centroid) @ nrm < 0:
                nrm = -nrm  # outward
            pts = base[:, None, :] + s[None, :, None] * nrm  # (m, S, 2)
            prof = _sample(roi, pts - off)  # (m, S)
            good = np.all(np.isfinite(prof), axis=1)
            if good.sum() < 4:
                return EdgeFit(c0, False, float("nan"), float("nan"), float("nan"))
            prof, base = prof[good], base[good]
            edge_pts.append(base)
            profiles.append(prof)
            normals.append(nrm)
        # one black and one white level for all four edges: a level error then
        # moves every edge alike (the square scales, the centre stays)
        nend = max(2, int(round(0.6 / step)))
        blk = float(np.median(np.concatenate([p[:, :nend].ravel() for p in profiles])))
        wht = float(np.median(np.concatenate([p[:, -nend:].ravel() for p in profiles])))
        if wht - blk < 5.0:
            return EdgeFit(c0, False, wht - blk, float("nan"), float("nan"))
        for k in range(4):
            q = (profiles[k] - blk) / (wht - blk)
            # area method with the trapezoid rule over [-half, half]
            area = step * (q.sum(axis=1) - 0.5 * (q[:, 0] + q[:, -1]))
            e = half - area
            edge_pts[k] = edge_pts[k] + e[:, None] * normals[k]
            profiles[k] = q
        contrast = wht - blk
        lines = []
        for pts in edge_pts:
            c, d, _ = _fit_line(pts)
            lines.append((c, d))
        new = np.array([_intersect(*lines[k - 1], *lines[k]) for k in range(4)])
        if not np.all(np.isfinite(new)) or np.abs(new - c0).max() > 3.0:
            return EdgeFit(c0, False, float("nan"), float("nan"), float("nan"))
        seg = [(new[k], new[(k + 1) % 4]) for k in range(4)]
    resid: list[FloatArray] = []
    if undistort is not None:
        lines = []
        for pts in edge_pts:
            c, d, r = _fit_line(np.asarray(undistort(pts), dtype=np.float64))
            lines.append((c, d))
            resid.append(r)
        new = np.array([_intersect(*lines[k - 1], *lines[k]) for k in range(4)])
    else:
        for pts, (c, d) in zip(edge_pts, lines, strict=True):
            resid.append((pts - c) @ np.array([-d[1], d[0]]))
    mean_prof = np.concatenate(profiles).mean(axis=0)
    sharp = float(np.max(np.diff(mean_prof)) / step)
    edge_rms = float(np.sqrt(np.mean(np.concatenate(resid) ** 2)))
    return EdgeFit(new, True, contrast, sharp, edge_rms)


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
    vals = _sample(np.ascontiguousarray(gray, dtype=np.float32), pts)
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
