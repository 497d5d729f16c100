"""Lens distortion in OpenCV's convention: pure, vectorised maths on pixel points.

A :class:`Lens` is OpenCV's pinhole camera matrix plus the five "plumb bob"
coefficients ``(k1, k2, p1, p2, k3)`` and the three of its rational model ``(k4, k5,
k6)`` (``cv2.CALIB_RATIONAL_MODEL``; zero for the plumb bob). With normalised
coordinates ``x = (u - cx) / fx``, ``y = (v - cy) / fy`` and ``r² = x² + y²``::

    R   = (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)
    x_d = x R + 2 p1 x y + p2 (r² + 2 x²)
    y_d = y R + p1 (r² + 2 y²) + 2 p2 x y
    u_raw = cx + fx x_d,  v_raw = cy + fy y_d

:meth:`Lens.distort` maps *ideal* pixels (those of a distortion-free camera with
the same camera matrix) to the *raw* pixels an image shows, exactly as
``cv2.projectPoints``; :meth:`Lens.undistort` inverts it by Newton's method to
~1e-12 px (what ``cv2.undistortPoints(..., P=camera_matrix)`` approximates) and
raises :class:`LensError` rather than return a point it did not converge on.

Pixels follow OpenCV's convention (centre of the top-left pixel = (0, 0)).

On a single plane the focal length is a gauge, not a measurement: scaling ``f`` by
``s`` while scaling ``k1, k4`` by ``s²``, ``k2, k5`` by ``s⁴``, ``k3, k6`` by ``s⁶`` and
``p1, p2`` by ``s`` leaves every ideal pixel unchanged. A fit therefore fixes ``f``
to :func:`nominal_focal_px` of the image size and fits the coefficients.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import CalibError, InvalidInputError

__all__ = [
    "Lens",
    "LensError",
    "COEFFS",
    "RATIONAL",
    "PARAMS",
    "nominal_focal_px",
]

FloatArray = NDArray[np.float64]

#: Distortion coefficients in OpenCV's order (``dist_coeffs`` of length 5, or 8 with the
#: rational model's k4, k5, k6).
COEFFS: tuple[str, ...] = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
#: The rational model's coefficients (the denominator of the radial factor).
RATIONAL: tuple[str, ...] = ("k4", "k5", "k6")
#: Every parameter :meth:`Lens.distort_jacobian` can differentiate by.
PARAMS: tuple[str, ...] = COEFFS + ("cx", "cy", "fx", "fy", "f")


class LensError(CalibError, ValueError):
    """A lens cannot be inverted where it was asked to be (no convergence, or a fold).

    Raised by :meth:`Lens.undistort` when Newton's method does not reach the
    tolerance, or lands where the distortion folds back on itself (Jacobian
    determinant ≤ 0: the coefficients are outside the region where the lens is
    one-to-one at that radius); the message names how many points and the worst one.
    """


def nominal_focal_px(size_wh: tuple[int, int]) -> float:
    """Nominal focal length in pixels for an image of ``size_wh = (W, H)``: ``max(W, H)``.

    A typical board-camera lens (≈ 53° across the long side). On one plane the focal
    length is a gauge (see the module docstring), so this only fixes the scale of
    the coefficients: ``k1`` is then the relative radial distortion at normalised
    radius 1, i.e. one long-side width from the principal point.

    Raises
    ------
    InvalidInputError
        A non-positive width or height.
    """
    w, h = (int(v) for v in size_wh)
    if w <= 0 or h <= 0:
        raise InvalidInputError(f"image size must be positive (width, height), got {size_wh!r}")
    return float(max(w, h))


def _as_points(pts: ArrayLike, what: str) -> tuple[FloatArray, tuple[int, ...]]:
    a = np.asarray(pts, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != 2:
        raise InvalidInputError(f"{what} must have shape (..., 2), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{what} contain NaN or inf")
    return a.reshape(-1, 2), a.shape


@dataclass(frozen=True)
class Lens:
    """OpenCV's camera matrix and its distortion coefficients (5, or 8: rational), in pixels.

    Parameters
    ----------
    fx, fy : float
        Focal lengths (px), > 0.
    cx, cy : float
        Principal point (px, OpenCV's pixel convention).
    k1, k2, k3 : float
        Radial coefficients (the numerator of the radial factor).
    p1, p2 : float
        Tangential (decentring) coefficients.
    k4, k5, k6 : float
        The rational model's radial coefficients (its denominator); 0: OpenCV's
        5-coefficient model.

    Examples
    --------
    >>> lens = Lens.nominal((1280, 1024), k1=-0.08, k2=0.02, p1=4e-4, p2=-3e-4)
    >>> raw = lens.distort([[0.0, 0.0]])
    >>> bool(np.allclose(lens.undistort(raw), [[0.0, 0.0]], atol=1e-9))
    True
    """

    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0
    k5: float = 0.0
    k6: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise InvalidInputError(f"Lens.{f.name} must be a finite number, got {v!r}")
            object.__setattr__(self, f.name, float(v))
        if self.fx <= 0 or self.fy <= 0:
            raise InvalidInputError(
                f"Lens focal lengths must be > 0 px, got fx={self.fx}, fy={self.fy}"
            )

    # --- constructors ------------------------------------------------------
    @classmethod
    def nominal(
        cls,
        size_wh: tuple[int, int],
        *,
        f: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        **coeffs: float,
    ) -> Lens:
        """A lens with square pixels, focal length ``f`` (default :func:`nominal_focal_px`)
        and principal point (default the image centre ``((W-1)/2, (H-1)/2)``).

        ``coeffs`` are any of ``k1, k2, p1, p2, k3, k4, k5, k6``.
        """
        w, h = size_wh
        f = nominal_focal_px(size_wh) if f is None else float(f)
        unknown = set(coeffs) - set(COEFFS)
        if unknown:
            raise InvalidInputError(
                f"unknown lens coefficient(s) {sorted(unknown)}; expected some of {list(COEFFS)}"
            )
        return cls(
            fx=f, fy=f,
            cx=(w - 1) / 2.0 if cx is None else float(cx),
            cy=(h - 1) / 2.0 if cy is None else float(cy),
            **{k: float(v) for k, v in coeffs.items()},
        )

    @classmethod
    def from_opencv(cls, camera_matrix: ArrayLike, dist_coeffs: ArrayLike) -> Lens:
        """From OpenCV's ``camera_matrix`` (3×3) and ``dist_coeffs`` (4, 5, 8, 12 or 14).

        Raises
        ------
        InvalidInputError
            Wrong shapes, non-finite values, a skewed camera matrix, or non-zero
            coefficients beyond ``k6`` (the thin-prism and tilted models are not
            supported); the message names the offending entry.
        """
        k = np.asarray(camera_matrix, dtype=np.float64)
        d = np.asarray(dist_coeffs, dtype=np.float64).reshape(-1)
        if k.shape != (3, 3) or not np.all(np.isfinite(k)):
            raise InvalidInputError(
                f"camera_matrix must be a finite 3x3 matrix, got shape {k.shape}"
            )
        if k[0, 1] != 0.0 or k[1, 0] != 0.0 or not np.allclose(k[2], [0.0, 0.0, 1.0]):
            raise InvalidInputError(
                f"camera_matrix must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), "
                f"got {k.tolist()}"
            )
        if d.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
            raise InvalidInputError(
                f"dist_coeffs must have 4, 5, 8, 12 or 14 finite values, got {d.size}"
            )
        if d.size > 8 and np.any(d[8:] != 0.0):
            raise InvalidInputError(
                "dist_coeffs beyond (k1, k2, p1, p2, k3, k4, k5, k6) are not supported "
                f"(thin-prism/tilt terms s1..s4, tx, ty), got {d[8:].tolist()}"
            )
        c = np.zeros(8)
        c[: min(8, d.size)] = d[:8]
        return cls(fx=k[0, 0], fy=k[1, 1], cx=k[0, 2], cy=k[1, 2],
                   **dict(zip(COEFFS, c.tolist(), strict=True)))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Lens:
        """Inverse of :meth:`to_dict` (unknown keys are an error naming them)."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise InvalidInputError(
                f"unknown lens key(s) {sorted(unknown)}; expected {sorted(names)}"
            )
        missing = {"fx", "fy", "cx", "cy"} - set(d)
        if missing:
            raise InvalidInputError(f"lens is missing key(s) {sorted(missing)}")
        return cls(**{k: float(v) for k, v in d.items()})

    # --- conversions ---------------------------------------------------------
    @property
    def camera_matrix(self) -> FloatArray:
        """OpenCV's 3×3 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def is_rational(self) -> bool:
        """True when a rational coefficient (k4, k5, k6) is non-zero."""
        return bool(self.k4 or self.k5 or self.k6)

    @property
    def dist_coeffs(self) -> FloatArray:
        """OpenCV's distortion coefficients ``(k1, k2, p1, p2, k3)``, shape (5,); with the
        rational model ``(k1, k2, p1, p2, k3, k4, k5, k6)``, shape (8,)."""
        n = 8 if self.is_rational else 5
        return np.array([getattr(self, k) for k in COEFFS[:n]])

    def to_opencv(self) -> tuple[FloatArray, FloatArray]:
        """``(camera_matrix, dist_coeffs)`` for ``cv2.undistortPoints`` and friends."""
        return self.camera_matrix, self.dist_coeffs

    def to_dict(self) -> dict[str, float]:
        """JSON-friendly ``{fx, fy, cx, cy, k1, k2, p1, p2, k3}``, and ``k4, k5, k6`` when
        the lens is rational (:attr:`is_rational`)."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if self.is_rational or f.name not in RATIONAL}

    def with_coeffs(self, **changes: float) -> Lens:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return replace(self, **changes)

    @property
    def is_identity(self) -> bool:
        """True when every distortion coefficient is zero (distort is the identity)."""
        return not np.any(self.dist_coeffs)

    # --- the model -----------------------------------------------------------
    def _normalise(self, px: FloatArray) -> tuple[FloatArray, FloatArray]:
        return (px[:, 0] - self.cx) / self.fx, (px[:, 1] - self.cy) / self.fy

    def _radial(self, r2: FloatArray) -> FloatArray:
        """The radial factor R at r²."""
        num = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        if not self.is_rational:
            return num
        return num / (1.0 + r2 * (self.k4 + r2 * (self.k5 + r2 * self.k6)))

    def _radial_d(self, r2: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(R, dR/dr², 1/D) at r² (D the rational denominator; 1 without one)."""
        num = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        dnum = self.k1 + r2 * (2.0 * self.k2 + 3.0 * r2 * self.k3)
        if not self.is_rational:
            return num, dnum, np.ones_like(r2)
        inv = 1.0 / (1.0 + r2 * (self.k4 + r2 * (self.k5 + r2 * self.k6)))
        dden = self.k4 + r2 * (2.0 * self.k5 + 3.0 * r2 * self.k6)
        rad = num * inv
        return rad, (dnum - rad * dden) * inv, inv

    def _distort_norm(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        r2 = x * x + y * y
        radial = self._radial(r2)
        xy2 = 2.0 * x * y
        xd = x * radial + self.p1 * xy2 + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + self.p2 * xy2
        return xd, yd

    def _norm_jacobian(
        self, x: FloatArray, y: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """d(xd, yd)/d(x, y) in normalised coordinates: (a, b, c, d) = [[a, b], [c, d]]."""
        r2 = x * x + y * y
        radial, dr, _ = self._radial_d(r2)  # dr: d radial / d r2
        a = radial + 2.0 * dr * x * x + 2.0 * self.p1 * y + 6.0 * self.p2 * x
        b = 2.0 * dr * x * y + 2.0 * self.p1 * x + 2.0 * self.p2 * y
        c = 2.0 * dr * x * y + 2.0 * self.p1 * x + 2.0 * self.p2 * y
        d = radial + 2.0 * dr * y * y + 6.0 * self.p1 * y + 2.0 * self.p2 * x
        return a, b, c, d

    def _rises_to(self, r2: FloatArray) -> NDArray[np.bool_]:
        """True where the radial profile ``r (1 + k1 r² + k2 r⁴ + k3 r⁶)`` rises all the
        way from the centre out to ``r2`` (= r², normalised).

        Past the radius where a barrel lens folds back, a k2 (or k3) that turns the
        profile up again makes the lens one-to-one once more (Jacobian > 0): a point
        Newton converges to there lies on that outer branch, far from the image, and is
        no inverse of the lens. The profile's slope is a cubic in s = r²,
        ``1 + 3 k1 s + 5 k2 s² + 7 k3 s³``: its least value over [0, r²] is at an end or
        at a root of its derivative.
        """
        if self.is_rational:
            return self._rational_rises_to(r2)
        k1, k2, k3 = self.k1, self.k2, self.k3

        def slope(s: FloatArray | float) -> FloatArray | float:
            return 1.0 + s * (3.0 * k1 + s * (5.0 * k2 + s * 7.0 * k3))

        low = np.minimum(slope(r2), 1.0)
        # the derivative's roots; leading coefficients too small to matter over the field
        # (a k2 of 5e-324 made np.roots divide by it: inf) are dropped like zeros
        coef = np.array([21.0 * k3, 10.0 * k2, 3.0 * k1])
        big = float(np.max(np.abs(coef)))
        while coef.size and abs(coef[0]) <= 1e-12 * big:
            coef = coef[1:]
        for s in (np.roots(coef) if coef.size > 1 else ()):
            if abs(s.imag) < 1e-12 and s.real > 0.0:
                low = np.where(r2 > s.real, np.minimum(low, slope(float(s.real))), low)
        return np.asarray(low > 0.0)

    def _rational_rises_to(self, r2: FloatArray) -> NDArray[np.bool_]:
        """:meth:`_rises_to` for OpenCV's rational model: the profile's slope
        ``R(s) + 2 s R'(s)`` (and the denominator) stay positive from the centre out to
        ``r2``, checked on a fine grid of s = r² (no closed form for the roots here)."""
        r2 = np.asarray(r2, dtype=float)
        finite = np.isfinite(r2)
        top = float(np.max(r2[finite], initial=0.0))
        grid = np.linspace(0.0, top, 4097)

        def positive(s: FloatArray) -> FloatArray:
            rad, drad, inv = self._radial_d(s)
            slope = rad + 2.0 * s * drad
            return np.where(inv > 0.0, slope, -1.0)  # past a pole of R: never one-to-one

        low = np.minimum.accumulate(positive(grid))
        at = np.clip(np.searchsorted(grid, np.where(finite, r2, 0.0), side="right") - 1, 0,
                     grid.size - 1)
        ok = (low[at] > 0.0) & (positive(np.where(finite, r2, 0.0)) > 0.0)
        return np.asarray(ok & finite)

    def distort(self, ideal_px: ArrayLike) -> FloatArray:
        """Ideal pixels -> raw (distorted) pixels, as ``cv2.projectPoints``.

        Parameters
        ----------
        ideal_px : array_like, shape (..., 2)

        Returns
        -------
        ndarray, same shape
        """
        p, shape = _as_points(ideal_px, "ideal pixel points")
        x, y = self._normalise(p)
        xd, yd = self._distort_norm(x, y)
        out = np.stack([self.cx + self.fx * xd, self.cy + self.fy * yd], axis=-1)
        return out.reshape(shape)

    def distort_jacobian(
        self, ideal_px: ArrayLike, params: tuple[str, ...] = ()
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Raw pixels and their derivatives at ideal pixels.

        Parameters
        ----------
        ideal_px : array_like, shape (N, 2)
        params : tuple of str
            Names from :data:`PARAMS` (``"f"`` = ``fx`` and ``fy`` together).

        Returns
        -------
        raw : ndarray, shape (N, 2)
        d_raw_d_ideal : ndarray, shape (N, 2, 2)
        d_raw_d_params : ndarray, shape (N, 2, len(params))
        """
        p, _ = _as_points(ideal_px, "ideal pixel points")
        bad = [q for q in params if q not in PARAMS]
        if bad:
            raise InvalidInputError(f"unknown lens parameter(s) {bad}; expected some of {PARAMS}")
        fx, fy = self.fx, self.fy
        x, y = self._normalise(p)
        xd, yd = self._distort_norm(x, y)
        raw = np.stack([self.cx + fx * xd, self.cy + fy * yd], axis=-1)
        a, b, c, d = self._norm_jacobian(x, y)
        jp = np.empty((p.shape[0], 2, 2))
        jp[:, 0, 0], jp[:, 0, 1] = a, b * fx / fy
        jp[:, 1, 0], jp[:, 1, 1] = c * fy / fx, d
        r2 = x * x + y * y
        radial, _, inv_den = self._radial_d(r2)
        cols = []
        for q in params:
            if q in ("k1", "k2", "k3"):  # the numerator: d R / d k = r^2n / D
                rn = r2 ** {"k1": 1, "k2": 2, "k3": 3}[q] * inv_den
                cols.append((fx * x * rn, fy * y * rn))
            elif q in RATIONAL:  # the denominator: d R / d k = -R r^2n / D
                rn = -radial * r2 ** {"k4": 1, "k5": 2, "k6": 3}[q] * inv_den
                cols.append((fx * x * rn, fy * y * rn))
            elif q == "p1":
                cols.append((fx * 2.0 * x * y, fy * (r2 + 2.0 * y * y)))
            elif q == "p2":
                cols.append((fx * (r2 + 2.0 * x * x), fy * 2.0 * x * y))
            elif q == "cx":
                cols.append((1.0 - a, -c * fy / fx))
            elif q == "cy":
                cols.append((-b * fx / fy, 1.0 - d))
            elif q == "fx":
                cols.append((xd - x * a, -fy / fx * x * c))
            elif q == "fy":
                cols.append((-fx / fy * y * b, yd - y * d))
            else:  # "f": fx and fy moved together
                cols.append((xd - x * a - y * b * fx / fy, yd - y * d - x * c * fy / fx))
        jq = np.zeros((p.shape[0], 2, len(params)))
        for i, (cu, cv) in enumerate(cols):
            jq[:, 0, i], jq[:, 1, i] = cu, cv
        return raw, jp, jq

    def undistort(
        self,
        raw_px: ArrayLike,
        *,
        tol_px: float = 1e-10,
        max_iter: int = 30,
        strict: bool = True,
    ) -> FloatArray:
        """Raw (distorted) pixels -> ideal pixels: the exact inverse of :meth:`distort`.

        Newton's method on the 2×2 system per point (vectorised), from the
        first-order inverse; stops when every point reproduces its raw position to
        ``tol_px``.

        Parameters
        ----------
        raw_px : array_like, shape (..., 2)
        tol_px : float
            Largest accepted ``|distort(ideal) - raw|`` (px).
        max_iter : int
        strict : bool
            True: raise :class:`LensError` if any point fails. False: such points are NaN.

        Returns
        -------
        ndarray, same shape

        Raises
        ------
        LensError
            A point did not converge, or converged where the lens folds
            (det of the Jacobian ≤ 0), i.e. the lens is not invertible there.
        """
        q, shape = _as_points(raw_px, "raw pixel points")
        if self.is_identity:
            return q.reshape(shape).copy()
        fx, fy = self.fx, self.fy
        xr, yr = self._normalise(q)
        # first-order start: divide by the radial factor at the raw radius
        r2 = xr * xr + yr * yr
        s = self._radial(r2)
        s = np.where(s > 0.2, s, 1.0)
        x, y = xr / s, yr / s
        tol_x, tol_y = tol_px / fx, tol_px / fy
        ok = np.zeros(x.shape, dtype=bool)
        for _ in range(max_iter):
            xd, yd = self._distort_norm(x, y)
            ex, ey = xd - xr, yd - yr
            ok = (np.abs(ex) <= tol_x) & (np.abs(ey) <= tol_y)
            if ok.all():
                break
            a, b, c, d = self._norm_jacobian(x, y)
            det = a * d - b * c
            det = np.where(np.abs(det) > 1e-300, det, 1e-300)
            dx = (d * ex - b * ey) / det
            dy = (a * ey - c * ex) / det
            # damp steps that would jump far (outside the lens' valid radius)
            step = np.hypot(dx, dy)
            lim = 0.5 * (1.0 + np.hypot(x, y))
            damp = np.where(step > lim, lim / np.maximum(step, 1e-300), 1.0)
            x = x - dx * damp
            y = y - dy * damp
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
                x = np.where(np.isfinite(x), x, 0.0)
                y = np.where(np.isfinite(y), y, 0.0)
        else:
            xd, yd = self._distort_norm(x, y)
            ok = (np.abs(xd - xr) <= tol_x) & (np.abs(yd - yr) <= tol_y)
        a, b, c, d = self._norm_jacobian(x, y)
        ok &= ((a * d - b * c) > 0.0) & self._rises_to(x * x + y * y)
        out = np.stack([self.cx + fx * x, self.cy + fy * y], axis=-1)
        if not ok.all():
            if strict:
                bad = np.flatnonzero(~ok)
                i = bad[0]
                raise LensError(
                    f"cannot undistort {bad.size} of {ok.size} point(s) with {self.describe()}: "
                    f"e.g. raw ({q[i, 0]:.3f}, {q[i, 1]:.3f}) px has no ideal point where the "
                    "lens is one-to-one (no convergence, or the distortion folds back at that "
                    "radius: coefficients outside their valid range for this field)"
                )
            out[~ok] = np.nan
        return out.reshape(shape)

    def undistort_jacobian(
        self, raw_px: ArrayLike, params: tuple[str, ...] = (), *,
        ideal: ArrayLike | None = None,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Ideal pixels and their derivatives at raw pixels (implicit differentiation).

        With ``distort(ideal, θ) = raw``: ``d ideal / d raw = J⁻¹`` and
        ``d ideal / dθ = -J⁻¹ ∂distort/∂θ``, ``J = ∂distort/∂ideal`` at the solution.
        ``ideal``: ``undistort(raw_px)`` already computed by the caller (not inverted
        again; it must be that, the derivatives are taken there).

        Returns
        -------
        ideal : ndarray, shape (N, 2)
        d_ideal_d_raw : ndarray, shape (N, 2, 2)
        d_ideal_d_params : ndarray, shape (N, 2, len(params))

        Raises
        ------
        LensError
            As :meth:`undistort`.
        """
        if ideal is None:
            q, _ = _as_points(raw_px, "raw pixel points")
            ideal = self.undistort(q)
        ideal = np.asarray(ideal, dtype=np.float64)
        _, jp, jq = self.distort_jacobian(ideal, params)
        inv = np.linalg.inv(jp)
        return ideal, inv, -np.einsum("nij,njk->nik", inv, jq)

    def fold_margin(self, size_wh: tuple[int, int], n: int = 25) -> float:
        """Smallest Jacobian determinant of :meth:`distort` over the image (a grid of n×n).

        > 0 means the lens is one-to-one over the image; a value near 0 means it is
        about to fold (coefficients running away). 1.0 for no distortion.
        """
        w, h = size_wh
        g = np.stack(np.meshgrid(np.linspace(-0.5, w - 0.5, n), np.linspace(-0.5, h - 0.5, n)),
                     axis=-1).reshape(-1, 2)
        x, y = self._normalise(self.undistort(g, strict=False))
        good = np.isfinite(x) & np.isfinite(y)
        if not good.all():
            return 0.0
        a, b, c, d = self._norm_jacobian(x, y)
        return float(np.min(a * d - b * c))

    def displacement_px(self, size_wh: tuple[int, int], n: int = 25) -> float:
        """Largest ``|raw - ideal|`` (px) over an n×n grid of the image (a size of the effect)."""
        w, h = size_wh
        g = np.stack(np.meshgrid(np.linspace(-0.5, w - 0.5, n), np.linspace(-0.5, h - 0.5, n)),
                     axis=-1).reshape(-1, 2)
        return float(np.max(np.hypot(*(g - self.undistort(g)).T)))

    def describe(self) -> str:
        """One line: ``f=1280 c=(639.5, 511.5) k1=-0.08 k2=0.02 p1=0.0004 p2=-0.0003``."""
        f = f"f={self.fx:g}" if self.fx == self.fy else f"fx={self.fx:g} fy={self.fy:g}"
        co = " ".join(f"{k}={getattr(self, k):.4g}" for k in COEFFS if getattr(self, k) != 0.0)
        return f"lens {f} c=({self.cx:g}, {self.cy:g}) {co or 'no distortion'}"
