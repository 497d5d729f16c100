"""Rotation-centre fit: the circle traced by a mark while a θ axis turns.

From positions of one mark observed at several angles of the axis, fit the
circle the mark travels on. Its centre is the rotation centre (in the frame of
the points: pixels or mm), its radius the mark's distance from the axis.

Steps:

1. Pratt's algebraic fit (a generalised eigenproblem; unbiased in the radius for
   short arcs, unlike Kåsa's) as the starting point.
2. With 6 or more points, a least-median-of-squares search over 3-point circles
   (all triples for up to 40 points, else 3000 seeded random ones) finds a start
   that outliers cannot drag, and a robust residual scale.
3. Geometric refinement, ``Σ (|pᵢ - c| - R)²``, with
   :func:`scipy.optimize.least_squares` on the inliers; points whose radial
   residual exceeds the outlier threshold are rejected and the fit repeated until
   the inlier set is stable.
4. Covariance ``s² (JᵀJ)⁻¹`` of (cx, cy, R) with ``s² = Σr²/(n - 3)``.

A short arc determines the centre poorly (the error grows roughly as the
inverse square of the arc): the result warns below ``min_arc_deg``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import DegenerateGeometryError, InsufficientDataError, InvalidInputError
from calib.transform import as_xy

__all__ = ["CircleFit", "fit_circle"]

FloatArray = NDArray[np.float64]

_MIN_ROBUST = 6  # fewest points for which outliers can be told from the circle
_ALPHA = 1e-3  # automatic threshold: two-sided Student-t tail probability per point


def _t_factor(dof: int) -> float:
    """Student-t quantile for the automatic outlier threshold (k·s)."""
    from scipy.stats import t

    return float(t.ppf(1.0 - _ALPHA / 2.0, max(dof, 1)))


@dataclass(eq=False)
class CircleFit:
    """A fitted circle with its uncertainty.

    Attributes
    ----------
    center : ndarray, shape (2,)
        Centre (units of the points).
    radius : float
        Radius.
    sigma_center : ndarray, shape (2,)
        1σ of the centre coordinates.
    sigma_radius : float
        1σ of the radius.
    inliers : ndarray of bool, shape (N,)
        Points used in the final fit.
    arc_deg : float
        Angle spanned by the inliers around the centre (360 minus the largest gap).
    rms : float
        RMS radial residual of the inliers.
    warnings : list of str
        Short arc, no degrees of freedom, rejected points.
    residuals : ndarray, shape (N,)
        Radial residuals ``|pᵢ - c| - R`` of every point.
    cov : ndarray, shape (3, 3)
        Covariance of (cx, cy, R).
    """

    center: FloatArray
    radius: float
    sigma_center: FloatArray
    sigma_radius: float
    inliers: NDArray[np.bool_]
    arc_deg: float
    rms: float
    warnings: list[str] = field(default_factory=list)
    residuals: FloatArray = field(default_factory=lambda: np.zeros(0))
    cov: FloatArray = field(default_factory=lambda: np.full((3, 3), np.nan))

    @property
    def rejected(self) -> NDArray[np.intp]:
        """Indices of rejected points."""
        return np.flatnonzero(~self.inliers)

    @property
    def n_points(self) -> int:
        return int(self.inliers.size)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (non-finite numbers become None)."""

        def f(v: float) -> float | None:
            return float(v) if np.isfinite(v) else None

        return {
            "center": [f(v) for v in self.center],
            "radius": f(self.radius),
            "sigma_center": [f(v) for v in self.sigma_center],
            "sigma_radius": f(self.sigma_radius),
            "arc_deg": f(self.arc_deg),
            "rms": f(self.rms),
            "n_points": self.n_points,
            "rejected": self.rejected.tolist(),
            "warnings": list(self.warnings),
        }


# ----------------------------------------------------------------------------- pieces
def _pratt(pts: FloatArray) -> tuple[FloatArray, float]:
    """Pratt's algebraic circle fit (points should be centred for conditioning)."""
    from scipy.linalg import eig

    x, y = pts[:, 0], pts[:, 1]
    z = np.column_stack([x * x + y * y, x, y, np.ones_like(x)])
    m = z.T @ z / pts.shape[0]
    b = np.array([[0, 0, 0, -2.0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [-2.0, 0, 0, 0]])
    vals, vecs = eig(m, b)
    vals = np.real(vals)
    ok = np.isfinite(vals) & (vals >= -1e-12 * max(1.0, float(np.abs(m).max())))
    if not ok.any():
        raise DegenerateGeometryError("the points do not determine a circle")
    i = np.flatnonzero(ok)[np.argmin(vals[ok])]
    a, bb, c, d = np.real(vecs[:, i])
    if abs(a) < 1e-14 * max(abs(bb), abs(c), 1e-300):
        raise DegenerateGeometryError(
            "the points are collinear: the circle through them has infinite radius"
        )
    center = np.array([-bb / (2 * a), -c / (2 * a)])
    r2 = (bb * bb + c * c - 4 * a * d) / (4 * a * a)
    return center, math.sqrt(max(r2, 0.0))


def _circumcircles(p1: FloatArray, p2: FloatArray, p3: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Centres (M, 2) and radii (M,) of circles through M triples (NaN if collinear)."""
    ax, ay = p1[:, 0], p1[:, 1]
    bx, by = p2[:, 0] - ax, p2[:, 1] - ay
    cx, cy = p3[:, 0] - ax, p3[:, 1] - ay
    d = 2.0 * (bx * cy - by * cx)
    with np.errstate(divide="ignore", invalid="ignore"):
        b2, c2 = bx * bx + by * by, cx * cx + cy * cy
        ux = (cy * b2 - by * c2) / d
        uy = (bx * c2 - cx * b2) / d
    centers = np.column_stack([ax + ux, ay + uy])
    return centers, np.hypot(ux, uy)


def _lmeds_start(pts: FloatArray) -> tuple[FloatArray, float, float]:
    """Least-median-of-squares circle over 3-point samples; returns centre, R, robust σ."""
    n = pts.shape[0]
    if n <= 40:
        tri = np.array(list(itertools.combinations(range(n), 3)))
    else:
        rng = np.random.default_rng(0)
        tri = rng.integers(0, n, (3000, 3))
        tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])]
    centers, radii = _circumcircles(pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]])
    good = np.isfinite(radii) & np.all(np.isfinite(centers), axis=1)
    if not good.any():
        raise DegenerateGeometryError(
            "the points are collinear: the circle through them has infinite radius"
        )
    centers, radii = centers[good], radii[good]
    d = np.linalg.norm(pts[None, :, :] - centers[:, None, :], axis=2) - radii[:, None]
    med = np.median(d * d, axis=1)
    best = int(np.argmin(med))
    sigma = 1.4826 * (1.0 + 5.0 / (n - 3)) * math.sqrt(med[best])
    return centers[best], float(radii[best]), sigma


def _refine(
    pts: FloatArray, c0: FloatArray, r0: float, loss: str = "linear", f_scale: float = 1.0
) -> FloatArray:
    """Geometric least squares on the radial residuals; returns (cx, cy, R)."""
    from scipy.optimize import least_squares

    def res(p: FloatArray) -> FloatArray:
        return np.hypot(pts[:, 0] - p[0], pts[:, 1] - p[1]) - p[2]

    def jac(p: FloatArray) -> FloatArray:
        dx, dy = pts[:, 0] - p[0], pts[:, 1] - p[1]
        d = np.hypot(dx, dy)
        d[d == 0] = 1.0
        return np.column_stack([-dx / d, -dy / d, -np.ones_like(d)])

    method = "lm" if pts.shape[0] > 3 and loss == "linear" else "trf"
    kw: dict[str, Any] = {} if loss == "linear" else {"loss": loss, "f_scale": f_scale}
    return least_squares(res, np.array([c0[0], c0[1], r0]), jac=jac, method=method, **kw).x


def _arc_deg(pts: FloatArray, center: FloatArray) -> float:
    ang = np.sort(np.arctan2(pts[:, 1] - center[1], pts[:, 0] - center[0]))
    if ang.size < 2:
        return 0.0
    gaps = np.diff(np.append(ang, ang[0] + 2 * math.pi))
    return math.degrees(2 * math.pi - float(gaps.max()))


# ----------------------------------------------------------------------------- public
def fit_circle(
    points: ArrayLike,
    *,
    outlier_threshold: float | None = None,
    min_arc_deg: float = 30.0,
) -> CircleFit:
    """Fit the circle a mark traces while the stage rotates.

    Parameters
    ----------
    points : array_like, shape (N, 2)
        Positions of the same mark at N rotation angles (N ≥ 3).
    outlier_threshold : float, optional
        Radial residual (units of the points) beyond which a point is rejected.
        By default, with 6 or more points, a Student-t quantile (tail 10⁻³ per
        point) times the residual scale, first robust (MAD of a soft-L1 fit from a
        least-median-of-squares start), then of the inliers' least-squares fit; with
        fewer points nothing is rejected.
    min_arc_deg : float
        Arcs shorter than this give a warning: centre and radius are then poorly
        determined.

    Returns
    -------
    CircleFit

    Raises
    ------
    InvalidInputError
        Wrong shape, NaN/inf, bad threshold.
    InsufficientDataError
        Fewer than 3 points (or inliers).
    DegenerateGeometryError
        Coincident or collinear points.
    """
    pts, _ = as_xy(points, "circle points")
    n = pts.shape[0]
    if n < 3:
        raise InsufficientDataError(f"a circle fit needs at least 3 points, got {n}")
    if outlier_threshold is not None and not (
        np.isfinite(outlier_threshold) and outlier_threshold > 0
    ):
        raise InvalidInputError(
            f"outlier_threshold must be a positive number, got {outlier_threshold!r}"
        )
    origin = pts.mean(axis=0)
    q = pts - origin  # centred for conditioning
    ev = np.linalg.eigvalsh(q.T @ q / n)
    mag = float(np.abs(origin).max()) + 1.0
    if ev[1] <= (1e-9 * mag) ** 2:
        raise DegenerateGeometryError("the circle points are coincident")
    if ev[0] <= 1e-12 * ev[1]:
        raise DegenerateGeometryError(
            "the circle points are collinear: the circle through them has infinite radius"
        )

    c0, r0 = _pratt(q)
    inliers = np.ones(n, dtype=bool)
    thr = outlier_threshold
    auto = False
    if n >= _MIN_ROBUST:
        cl, rl, sig = _lmeds_start(q)
        d = np.abs(np.hypot(q[:, 0] - cl[0], q[:, 1] - cl[1]) - rl)
        c0, r0 = cl, rl
        if thr is None:
            # a robust (soft L1) fit of all points from the LMedS start, then 4× the
            # MAD scale of its residuals: the LMedS scale alone is optimistic for
            # few points (the best triple overfits half of them)
            p = _refine(q, cl, rl, loss="soft_l1", f_scale=max(sig, 1e-12 * rl))
            c0, r0 = p[:2], float(abs(p[2]))
            d = np.abs(np.hypot(q[:, 0] - c0[0], q[:, 1] - c0[1]) - r0)
            scale = 1.4826 * float(np.median(d)) * math.sqrt(n / (n - 3))
            thr = max(_t_factor(n - 3) * scale, 1e-9 * r0)
            auto = True
        inliers = d < thr
    elif thr is not None:
        d = np.abs(np.hypot(q[:, 0] - c0[0], q[:, 1] - c0[1]) - r0)
        inliers = d < thr
    for _ in range(10):
        if inliers.sum() < 3:
            raise InsufficientDataError(
                f"only {int(inliers.sum())} of {n} points lie within {thr:.3g} of the "
                "circle; a circle fit needs at least 3"
            )
        p = _refine(q[inliers], c0, r0)
        c0, r0 = p[:2], float(abs(p[2]))
        if thr is None:
            break
        d = np.abs(np.hypot(q[:, 0] - c0[0], q[:, 1] - c0[1]) - r0)
        if auto and inliers.sum() > 3:
            # rescale from the inliers' least-squares residuals (t quantile, their dof)
            dof_in = int(inliers.sum()) - 3
            s_in = math.sqrt(float(d[inliers] @ d[inliers]) / dof_in)
            thr = max(_t_factor(dof_in) * s_in, 1e-9 * r0)
        new = d < thr
        if np.array_equal(new, inliers) or new.sum() < 3:
            break
        inliers = new

    res = np.hypot(q[:, 0] - c0[0], q[:, 1] - c0[1]) - r0
    qi = q[inliers]
    ni = qi.shape[0]
    dx, dy = qi[:, 0] - c0[0], qi[:, 1] - c0[1]
    dd = np.hypot(dx, dy)
    jac = np.column_stack([-dx / dd, -dy / dd, -np.ones(ni)])
    dof = ni - 3
    s2 = float(res[inliers] @ res[inliers]) / dof if dof > 0 else math.nan
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.nan)
    sig = (
        np.sqrt(np.clip(np.diag(cov), 0.0, None))
        if np.all(np.isfinite(cov))
        else np.full(3, np.nan)
    )
    arc = _arc_deg(qi, c0)
    warnings: list[str] = []
    if arc < min_arc_deg:
        warnings.append(
            f"the points span an arc of only {arc:.1f}° (< min_arc_deg {min_arc_deg:g}°): "
            f"the centre is poorly determined (1σ {sig[0]:.3g}, {sig[1]:.3g}); rotate further"
        )
    if dof <= 0:
        warnings.append(
            f"{ni} points determine the circle exactly: its uncertainty is unknown (σ = NaN)"
        )
    if ni < n:
        warnings.append(
            f"rejected {n - ni} of {n} points farther than {thr:.3g} from the circle: "
            f"{np.flatnonzero(~inliers).tolist()}"
        )
    return CircleFit(
        center=c0 + origin,
        radius=r0,
        sigma_center=sig[:2],
        sigma_radius=float(sig[2]),
        inliers=inliers,
        arc_deg=arc,
        rms=float(math.sqrt(np.mean(res[inliers] ** 2))),
        warnings=warnings,
        residuals=res,
        cov=cov,
    )
