"""The lens models: raw pixel -> undistort (OpenCV's lens) -> plane map -> target.

The map of a real camera: the raw pixel ``q`` is undistorted with OpenCV's model
(see :mod:`calib.lens`), and the ideal pixel goes through a plane map — a homography
(``lens``: a tilted camera) or a similarity (``lens_similarity``: a camera square to
the stage) — to the stage. Fitted jointly by least squares from the same point pairs,
with the covariance of every parameter. The lens has an *order* (:data:`ORDERS`), the
distortion coefficients fitted about a principal point:

============  ===================================  =======================================
order         coefficients                         models (projective, similarity base)
============  ===================================  =======================================
``k2``        radial k1, k2, decentring p1, p2     ``lens``, ``lens_similarity``
``k3``        + k3 (OpenCV's 5-coefficient model)  ``lens_k3``, ``lens_similarity_k3``
``rational``  + k4 (OpenCV's rational model with   ``lens_rational``,
              k5 = k6 = 0)                         ``lens_similarity_rational``
============  ===================================  =======================================

The rational order is fitted with the marks' corners only (the shape term; not a
candidate of the centres' comparison, nor a configurable model): from one plane ``k4``
trades against ``k1``, and a fit of the centres runs along that valley to a pole inside
the image (refused: :data:`MIN_DENOMINATOR`). In ``auto`` it is the order above ``k3``:
fitted when the corners chose ``k3``, kept when they prefer it, else the ``k3`` fit's
rival beyond the marks' reach (:mod:`calib.fit.extrapolate`). Wide-angle lenses, whose
corners move by more than :data:`MAX_DISPLACEMENT`, stay refused.

Which order a camera needs is model selection's to decide (the BIC rule of
:func:`calib.fit.compare_models`, on the centres; with the marks' corners, on the
joint fit: :func:`calib.fit.shape.refine_with_shape` with ``orders=``): a lens whose
``k3`` the centres cannot see inside the marks' reach still bends the image corners
by micrometres, and the corners of the marks see it.

What one plane can and cannot separate, and how it is fixed:

* the focal length is a gauge: with the plane map free, scaling ``f`` by ``s`` and
  ``k1, k2, p1, p2`` by ``s², s⁴, s, s`` gives the same map. It is fixed at
  :func:`calib.lens.nominal_focal_px` (``max(W, H)``) of the image size;
* a shift δ of the principal point changes the radial field, to first order,
  by exactly a decentring field (``p1, p2`` ∝ ``k1 δ``) plus a translation:
  the principal point is fixed at the image centre (or a given point), and
  ``p1, p2`` absorb a decentred lens. The second-order remainder (∝ ``k2 δ``) is
  what remains of a principal point far from the centre (0.3 µm rms for 20 px at
  10 µm/px with the benchmark's k2 = 0.02);
* ``k3`` (r⁶) and ``k4`` are strongly correlated with ``k2`` over the field of a
  board camera: from the centres alone (stage noise ~0.1 px) ``k3`` is rarely
  significant, from the corners (~0.015 px) it is when it bends the corners by a few
  tenths of a pixel;
* the tilt of a homography and the decentring terms are correlated but separable
  (their quadratic fields differ); ``lens_similarity`` drops the tilt where the
  model comparison finds none.

Starting point: the projective (or similarity) fit of the raw pixels, with zero
distortion. RANSAC's hypotheses are lens fits of samples of ``min_pairs`` pairs
(from the base model's fit of the sample; in the ``k2`` order whatever the model's: a
sample that small does not determine more), so the consensus follows the lens out to
the distorted corners instead of rejecting them.

Refused, with the reason: fewer than :data:`MIN_POINTS` points, points covering
too little of the image (the coefficients would extrapolate), and a solution whose
distortion folds over inside the image or moves its corners by more than
:data:`MAX_DISPLACEMENT` of the half diagonal (coefficients running away).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from calib.errors import DegenerateGeometryError, InsufficientDataError, InvalidInputError
from calib.fit.model import Hypothesis, Model, Solution, apply_matrix, derived_from_matrix
from calib.fit.moments import Moments
from calib.lens import Lens, LensError

FloatArray = NDArray[np.float64]

__all__ = ["LensModel", "LensSimilarity", "LensK3", "LensSimilarityK3", "LensRational",
           "LensSimilarityRational", "LensDataError", "MIN_DENOMINATOR",
           "Keystone", "LensKeystone", "LensKeystoneK3", "LensKeystoneRational",
           "keystone_model", "keystone_apply", "KEYSTONE", "MIN_KEYSTONE_W", "MIN_KEYSTONE_POINTS",
           "ORDERS", "AUTO_ORDERS", "COMPARED_ORDERS", "LENS_CLASSES", "LENS_NAMES",
           "with_order", "in_order",
           "lens_model", "lens_candidates", "lens_parts", "COEFFS", "MIN_POINTS",
           "MIN_COVERAGE", "MAX_DISPLACEMENT"]

#: The distortion coefficients a lens model fits, by its order (OpenCV's names): ``k2``
#: (models ``lens``, ``lens_similarity``), ``k3`` (``lens_k3``, ``lens_similarity_k3``:
#: OpenCV's 5-coefficient model).
ORDERS: dict[str, tuple[str, ...]] = {
    "k2": ("k1", "k2", "p1", "p2"),
    "k3": ("k1", "k2", "p1", "p2", "k3"),
    "rational": ("k1", "k2", "p1", "p2", "k3", "k4"),
}
#: The coefficients of the ``k2`` order (models ``lens`` and ``lens_similarity``).
COEFFS: tuple[str, ...] = ORDERS["k2"]
_H = ("h11", "h12", "h13", "h21", "h22", "h23", "h31", "h32")
_H_UNITS = ("{t}/{s}", "{t}/{s}", "{t}", "{t}/{s}", "{t}/{s}", "{t}", "1/{s}", "1/{s}")
_SIM = ("x", "y", "theta", "scale")
_SIM_UNITS = ("{t}", "{t}", "rad", "{t}/{s}")
#: The keystone's two perspective terms (1/px) about the image centre (:func:`keystone_apply`).
KEYSTONE: tuple[str, ...] = ("keystone_u", "keystone_v")
_KEY_UNITS = ("1/{s}", "1/{s}")
#: Smallest value of the keystone's denominator ``1 + g·(q - c)`` over the image (a
#: vanishing line in the image is 0: the camera would see the horizon).
MIN_KEYSTONE_W = 0.5
#: Fewest points for a lens fit (per base); below it the coefficients are not determined.
MIN_POINTS = {"projective": 16, "similarity": 12, "keystone": 12}
#: Smallest reach of the points, as a fraction of the image's half diagonal from the
#: principal point; below, refused (the distortion would be extrapolated).
MIN_COVERAGE = 0.5
#: Reach below which a warning says the corners are extrapolated.
WARN_COVERAGE = 0.75
#: Largest distortion over the image accepted, as a fraction of the half diagonal.
MAX_DISPLACEMENT = 0.15
#: Smallest Jacobian determinant of the distortion over the image (a fold is 0).
MIN_FOLD_MARGIN = 0.3
#: Smallest value of the rational model's denominator over the image (a pole is 0).
MIN_DENOMINATOR = 0.5


class LensDataError(InsufficientDataError, DegenerateGeometryError):
    """Too few points, or points covering too little of the image, for the lens model."""


def _homography_jac(h: FloatArray, pts: FloatArray) -> tuple[FloatArray, FloatArray]:
    """∂X/∂h (N, 2, 8) and ∂X/∂pts (N, 2, 2) of a homography (h33 = 1) at pts."""
    u, v = pts[:, 0], pts[:, 1]
    iw = 1.0 / (h[6] * u + h[7] * v + 1.0)
    xs = (h[0] * u + h[1] * v + h[2]) * iw
    ys = (h[3] * u + h[4] * v + h[5]) * iw
    n = pts.shape[0]
    jh = np.zeros((n, 2, 8))
    jh[:, 0, 0], jh[:, 0, 1], jh[:, 0, 2] = u * iw, v * iw, iw
    jh[:, 1, 3], jh[:, 1, 4], jh[:, 1, 5] = u * iw, v * iw, iw
    jh[:, 0, 6], jh[:, 0, 7] = -xs * u * iw, -xs * v * iw
    jh[:, 1, 6], jh[:, 1, 7] = -ys * u * iw, -ys * v * iw
    jp = np.empty((n, 2, 2))
    jp[:, 0, 0] = (h[0] - xs * h[6]) * iw
    jp[:, 0, 1] = (h[1] - xs * h[7]) * iw
    jp[:, 1, 0] = (h[3] - ys * h[6]) * iw
    jp[:, 1, 1] = (h[4] - ys * h[7]) * iw
    return jh, jp


@dataclass(frozen=True)
class LensModel(Model):
    """Raw pixel -> undistort -> homography -> target (``lens``).

    Parameters (dataclass fields, the options of one fit)
    -----------------------------------------------------
    size : (int, int) or None
        Image (width, height) in px: gives the nominal focal length and the
        default principal point. Required.
    principal_point : (float, float) or None
        Principal point (px); default the image centre ``((W-1)/2, (H-1)/2)``.
    focal_px : float or None
        Focal length (px) of the coefficients' convention; default
        :func:`calib.lens.nominal_focal_px`.
    """

    name = "lens"
    #: The lens order and the distortion coefficients it fits (:data:`ORDERS`).
    order: ClassVar[str] = "k2"
    coeffs: ClassVar[tuple[str, ...]] = ORDERS["k2"]
    param_names = _H + ORDERS["k2"]
    param_units = _H_UNITS + ("1",) * 4
    min_pairs = 8  # also the RANSAC sample: a lens fit of 8 pairs (16 equations, 12 unknowns)
    summary_native = True
    compare_by_default = False  # needs the image size: callers add lens_candidates(size)
    quote_gain = True
    reason = "{model}: lens distortion is significant"
    base = "projective"
    plane_projective = True  # the map of undistorted pixels is a homography

    size: tuple[int, int] | None = None
    principal_point: tuple[float, float] | None = None
    focal_px: float | None = None
    #: Handedness of the fitted plane map (set by the fit; None before).
    mirrored: bool | None = None

    # ------------------------------------------------------------------ the lens
    @property
    def nominal(self) -> Lens:
        """The lens with zero coefficients (focal length and principal point fixed)."""
        if self.size is None:
            raise InsufficientDataError(
                f"model {self.name!r} needs the image size (width, height): it fixes the "
                "nominal focal length and the principal point; use "
                "calib.fit.models.lens.lens_model(size=(W, H)) (calib fit: --image-size W H)"
            )
        pp = self.principal_point
        return Lens.nominal(tuple(self.size), f=self.focal_px,  # type: ignore[arg-type]
                            cx=None if pp is None else pp[0], cy=None if pp is None else pp[1])

    @property
    def kb(self) -> int:
        """Number of plane-map parameters."""
        return self.k - len(self.coeffs)

    def lens_of(self, p: FloatArray) -> Lens:
        """The fitted lens of parameter vector ``p``."""
        return self.nominal.with_coeffs(**dict(zip(self.coeffs, map(float, p[self.kb:]),
                                                   strict=True)))

    def plane_matrix(self, p: FloatArray) -> FloatArray:
        """3×3 map from undistorted pixels to the target."""
        return np.append(p[:8], 1.0).reshape(3, 3)

    def _plane_jac(self, p: FloatArray, ideal: FloatArray) -> tuple[FloatArray, FloatArray]:
        return _homography_jac(p[:8], ideal)

    # ------------------------------------------------------------------ the map
    def matrix(self, p: FloatArray) -> FloatArray | None:
        return None  # not a homography of raw pixels: FitResult.predict is the map

    def predict(self, p: FloatArray, src: FloatArray) -> FloatArray:
        return apply_matrix(self.plane_matrix(p), self.lens_of(p).undistort(src))

    def jacobian(self, p: FloatArray, src: FloatArray) -> FloatArray:
        ideal, _, d_ideal = self.lens_of(p).undistort_jacobian(src, self.coeffs)
        jb, jx = self._plane_jac(p, ideal)
        return np.concatenate([jb, np.einsum("nij,njk->nik", jx, d_ideal)], axis=2)

    def derived(self, p: FloatArray) -> FloatArray:
        return derived_from_matrix(self.plane_matrix(p))

    # ------------------------------------------------------------------ checks
    def _check_points(self, src: FloatArray) -> None:
        lens = self.nominal
        n = src.shape[0]
        need = MIN_POINTS[self.base]
        if n < need:
            raise LensDataError(
                f"model {self.name!r} needs at least {need} points spread over the image to "
                f"determine the lens distortion, got {n}: use a denser pattern (e.g. 7x7)"
            )
        reach, half = self.coverage(src)
        if reach < MIN_COVERAGE:
            raise LensDataError(
                f"model {self.name!r}: the points reach only {reach:.0%} of the way from the "
                f"principal point ({lens.cx:g}, {lens.cy:g}) to the image corners "
                f"({half:.0f} px); the distortion there would be extrapolated, not measured "
                f"(need at least {MIN_COVERAGE:.0%}): spread the pattern towards the corners"
            )

    def coverage(self, src: FloatArray) -> tuple[float, float]:
        """(reach, half diagonal): how far the points reach towards the image corners.

        ``reach`` is the 90th percentile of the points' distance from the principal
        point over the half diagonal (px) of the image.
        """
        lens = self.nominal
        w, h = self.size  # type: ignore[misc]
        half = 0.5 * math.hypot(w, h)
        r = np.hypot(src[:, 0] - lens.cx, src[:, 1] - lens.cy)
        return float(np.percentile(r, 90) / half), half

    def check_solution(self, p: FloatArray) -> list[str]:
        """Refuse a lens that runs away; return warnings.

        Raises
        ------
        DegenerateGeometryError
            The distortion folds over inside the image, or moves points by more than
            :data:`MAX_DISPLACEMENT` of the half diagonal.
        """
        if not np.all(np.isfinite(p)):
            raise DegenerateGeometryError(f"model {self.name!r}: the fit did not converge "
                                          "(non-finite parameters)")
        lens = self.lens_of(p)
        size = tuple(self.size)  # type: ignore[arg-type]
        half = 0.5 * math.hypot(*size)
        coeffs = ", ".join(f"{k}={getattr(lens, k):.4g}" for k in self.coeffs)
        if lens.is_rational:
            w, h = size
            r2 = max((x - lens.cx) ** 2 + (y - lens.cy) ** 2 for x in (-0.5, w - 0.5)
                     for y in (-0.5, h - 0.5)) / (lens.fx * lens.fy)
            t = np.linspace(0.0, 1.5 * r2, 400)  # the raw corners' radius, and beyond
            den = float(np.min(1.0 + t * (lens.k4 + t * (lens.k5 + t * lens.k6))))
            if den < MIN_DENOMINATOR:
                raise DegenerateGeometryError(
                    f"model {self.name!r}: the fitted rational distortion ({coeffs}) has its "
                    f"denominator down to {den:.2f} (< {MIN_DENOMINATOR}) in the image, a "
                    "pole: from one plane k4 trades against k1 (fit it with the marks' "
                    "corners, or use a lens model without k4)"
                )
        margin = lens.fold_margin(size)
        if margin < MIN_FOLD_MARGIN:
            raise DegenerateGeometryError(
                f"model {self.name!r}: the fitted distortion ({coeffs}) folds over or nearly "
                f"so inside the image (Jacobian determinant {margin:.2f} < "
                f"{MIN_FOLD_MARGIN}): the coefficients run away; the points do not determine "
                "the lens (too few near the corners, or outliers)"
            )
        disp = lens.displacement_px(size)
        if disp > MAX_DISPLACEMENT * half:
            raise DegenerateGeometryError(
                f"model {self.name!r}: the fitted distortion ({coeffs}) moves image points by "
                f"up to {disp:.0f} px (> {MAX_DISPLACEMENT:.0%} of the half diagonal, "
                f"{half:.0f} px): the coefficients run away (or the lens is beyond OpenCV's "
                "5-coefficient model, e.g. a fisheye)"
            )
        return []

    # ------------------------------------------------------------------ solvers
    def _start(self, src: FloatArray, dst: FloatArray, w: FloatArray | None) -> FloatArray:
        from calib.fit.api import fit

        r = fit(src, dst, "projective", weights=w)
        m = r.transform.matrix  # type: ignore[union-attr]
        return (m / m[2, 2]).ravel()[:8]

    def solve(self, src: FloatArray, dst: FloatArray, w: FloatArray | None,
              mo: Moments) -> Solution:
        """The base model's fit of the raw pixels, zero distortion (a start for refine)."""
        self._check_points(src)
        model, p0 = self._begin(src, dst, w)
        return Solution(p0, model, math.inf, mo=mo)

    def refine(self, sol: Solution, src: FloatArray, dst: FloatArray, w: FloatArray | None,
               loss: str, f_scale: float) -> Solution:
        """Joint least squares (scipy.optimize.least_squares), then the runaway checks."""
        if isinstance(sol.model, LensModel) and sol.model is not self:
            return sol.model._refine(sol, src, dst, w, loss, f_scale)
        return self._refine(sol, src, dst, w, loss, f_scale)

    def _refine(self, sol: Solution, src: FloatArray, dst: FloatArray, w: FloatArray | None,
                loss: str, f_scale: float) -> Solution:
        from calib.fit.lsq import robust_cost

        p = self._lsq(sol.p, src, dst, w, loss, f_scale)
        self.check_solution(p)
        r = (self.predict(p, src) - dst)
        if w is not None:
            r = r * np.sqrt(w)[:, None]
        model = self._decided(p)
        return Solution(p, model, robust_cost(loss, r, f_scale), mo=sol.mo)

    def _lsq(self, p0: FloatArray, src: FloatArray, dst: FloatArray, w: FloatArray | None,
             loss: str = "linear", f_scale: float = 1.0, max_nfev: int | None = None
             ) -> FloatArray:
        """scipy.optimize.least_squares from ``p0`` (a fold in a trial step: large residuals)."""
        from scipy.optimize import least_squares

        sw = None if w is None else np.sqrt(w)
        k = self.k
        bad = 1e3 * (1.0 + float(np.abs(dst).max()))

        def res(p: FloatArray) -> FloatArray:
            try:
                r = (self.predict(p, src) - dst).T
            except LensError:  # a trial step where the lens folds: a large residual
                return np.full(2 * src.shape[0], bad)
            return (r if sw is None else r * sw).ravel()

        def jac(p: FloatArray) -> FloatArray:
            try:
                j = np.moveaxis(self.jacobian(p, src), (0, 1, 2), (2, 1, 0))  # (k, 2, N)
            except LensError:
                return np.zeros((2 * src.shape[0], k))
            if sw is not None:
                j = j * sw
            return j.reshape(k, -1).T

        kw: dict[str, Any] = {"x_scale": "jac", "max_nfev": max_nfev}
        if loss == "linear":
            kw["method"] = "lm"
        else:
            kw.update(method="trf", loss=loss, f_scale=f_scale)
        return least_squares(res, p0, jac=jac, **kw).x

    def _decided(self, p: FloatArray) -> LensModel:
        """This model with the handedness of the fitted plane map recorded."""
        a = self.plane_matrix(p)[:2, :2]
        return dataclasses.replace(self, mirrored=bool(np.linalg.det(a) < 0))

    def _begin(self, src: FloatArray, dst: FloatArray,
               w: FloatArray | None) -> tuple[LensModel, FloatArray]:
        """(model, p0): the base model's fit of the raw pixels and zero distortion."""
        return self, np.concatenate([self._start(src, dst, w), np.zeros(len(self.coeffs))])

    def minimal(self, src: FloatArray, dst: FloatArray) -> Hypothesis | None:
        """A lens fit of the sample itself (a few Levenberg–Marquardt steps from the base
        model's fit of it): hypotheses that bend like the lens, so the consensus reaches
        the distorted corners. None when the sample does not determine one."""
        from calib.errors import CalibError

        if self.order != "k2":  # a minimal sample does not determine a higher order
            return with_order(self, "k2").minimal(src, dst)
        try:
            model, p0 = self._begin(src, dst, None)
            p = model._lsq(p0, src, dst, None, max_nfev=30)
        except (CalibError, np.linalg.LinAlgError, ValueError):
            return None
        if not np.all(np.isfinite(p)):
            return None
        lens, plane = model.lens_of(p), model.plane_matrix(p)
        if lens.fold_margin(tuple(self.size), n=7) < MIN_FOLD_MARGIN:  # type: ignore[arg-type]
            return None

        def hypothesis(pts: FloatArray) -> FloatArray:
            # points where the lens cannot be inverted map to NaN (MSAC: not inliers)
            return apply_matrix(plane, lens.undistort(pts, strict=False))

        return hypothesis


@dataclass(frozen=True)
class LensSimilarity(LensModel):
    """Raw pixel -> undistort -> similarity -> target (``lens_similarity``)."""

    name = "lens_similarity"
    param_names = _SIM + ORDERS["k2"]
    param_units = _SIM_UNITS + ("1",) * 4
    min_pairs = 6  # the RANSAC sample: a lens fit of 6 pairs (12 equations, 8 unknowns)
    base = "similarity"
    plane_projective = False
    # Not "handed" for the generic code: the handedness is decided once, from the
    # similarity fit of the raw pixels (the wrong one would send the lens coefficients
    # running after a mirror image), and recorded in ``mirrored``.

    def _sim(self, mirrored: bool | None = None) -> Model:
        from calib.fit.models.similarity import Similarity

        m = self.mirrored if mirrored is None else mirrored
        if m is None:
            raise InvalidInputError("lens_similarity: the handedness is not decided yet")
        return Similarity(mirrored=bool(m))

    def _decided(self, p: FloatArray) -> LensModel:
        return self

    def _begin(self, src: FloatArray, dst: FloatArray,
               w: FloatArray | None) -> tuple[LensModel, FloatArray]:
        """(model with the handedness decided, p0) from the similarity fit of the raw pixels."""
        from calib.fit.api import fit

        model = self
        if self.mirrored is None:
            hand = fit(src, dst, "similarity", mirror="auto", weights=w).mirrored
            model = dataclasses.replace(self, mirrored=bool(hand))
        return model, np.concatenate([model._start(src, dst, w),
                                      np.zeros(len(model.coeffs))])

    def plane_matrix(self, p: FloatArray) -> FloatArray:
        return self._sim().matrix(p[:4])  # type: ignore[return-value]

    def _plane_jac(self, p: FloatArray, ideal: FloatArray) -> tuple[FloatArray, FloatArray]:
        jb = self._sim().jacobian(p[:4], ideal)
        a = self.plane_matrix(p)[:2, :2]
        return jb, np.broadcast_to(a, (ideal.shape[0], 2, 2))

    def _start(self, src: FloatArray, dst: FloatArray, w: FloatArray | None) -> FloatArray:
        from calib.fit.api import fit

        r = fit(src, dst, self._sim(), mirror=self.mirrored, weights=w)
        return np.asarray(r._p, dtype=float)[:4]


@dataclass(frozen=True)
class LensK3(LensModel):
    """``lens`` with ``k3`` (OpenCV's 5-coefficient model): ``lens_k3``."""

    name = "lens_k3"
    order = "k3"
    coeffs = ORDERS["k3"]
    param_names = _H + ORDERS["k3"]
    param_units = _H_UNITS + ("1",) * 5


@dataclass(frozen=True)
class LensSimilarityK3(LensSimilarity):
    """``lens_similarity`` with ``k3``: ``lens_similarity_k3``."""

    name = "lens_similarity_k3"
    order = "k3"
    coeffs = ORDERS["k3"]
    param_names = _SIM + ORDERS["k3"]
    param_units = _SIM_UNITS + ("1",) * 5


@dataclass(frozen=True)
class LensRational(LensModel):
    """``lens`` with ``k3`` and OpenCV's rational ``k4``: ``lens_rational``."""

    name = "lens_rational"
    order = "rational"
    coeffs = ORDERS["rational"]
    param_names = _H + ORDERS["rational"]
    param_units = _H_UNITS + ("1",) * 6


@dataclass(frozen=True)
class LensSimilarityRational(LensSimilarity):
    """``lens_similarity`` with ``k3`` and ``k4``: ``lens_similarity_rational``."""

    name = "lens_similarity_rational"
    order = "rational"
    coeffs = ORDERS["rational"]
    param_names = _SIM + ORDERS["rational"]
    param_units = _SIM_UNITS + ("1",) * 6


def keystone_apply(g: FloatArray, centre: FloatArray, pts: FloatArray) -> FloatArray:
    """The keystone rectification ``c + (q - c) / (1 + g·(q - c))`` of (N, 2) pixels.

    The two perspective terms of a homography about the image centre ``c``: what a
    camera tilted off square to the plane adds to a similarity (``g ≈ tan(tilt) / f``,
    to first order in the tilt). It keeps the centre and the map's derivative there
    (``k(c) = c``, ``dk/dq(c) = I``); its inverse is the same map with ``-g``.
    """
    d = np.asarray(pts, float) - centre
    w = 1.0 + d @ np.asarray(g, float)
    return centre + d / w[:, None]


def _keystone_jac(g: FloatArray, centre: FloatArray,
                  pts: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(k (N, 2), ∂k/∂g (N, 2, 2), ∂k/∂q (N, 2, 2)) of :func:`keystone_apply`."""
    d = pts - centre
    w = 1.0 + d @ g
    k = centre + d / w[:, None]
    outer = d[:, :, None] * d[:, None, :] / (w * w)[:, None, None]  # d dᵀ / w²
    dk_dg = -outer
    dk_dq = np.eye(2)[None] / w[:, None, None] - d[:, :, None] * g[None, None, :] \
        / (w * w)[:, None, None]
    return k, dk_dg, dk_dq


@dataclass(frozen=True)
class LensKeystone(LensSimilarity):
    """Raw pixel -> undistort -> keystone -> similarity -> target (``lens_keystone``).

    A camera mounted slightly off square to the plane (a few tenths of a degree): its
    plane map is a similarity (the map at the image centre, exactly: value and
    derivative) after the keystone's two perspective terms about the image centre
    (:func:`keystone_apply`). The affine terms a tilt also adds are second order
    (``1 - cos(tilt)``: 4e-5 at 0.5°) and left out, so the similarity keeps its meaning.
    """

    name = "lens_keystone"
    param_names = _SIM + KEYSTONE + ORDERS["k2"]
    param_units = _SIM_UNITS + _KEY_UNITS + ("1",) * 4
    base = "keystone"
    plane_projective = True
    reason = "{model}: the camera's keystone (a tilt) and lens distortion are significant"

    @property
    def centre(self) -> FloatArray:
        """The keystone's centre: the image centre ``((W-1)/2, (H-1)/2)`` (not the
        principal point, which the corners may refit: the link keeps its point)."""
        if self.size is None:
            self.nominal  # noqa: B018  (raises the message naming the missing size)
        w, h = self.size  # type: ignore[misc]
        return np.array([(w - 1) / 2.0, (h - 1) / 2.0])

    def plane_matrix(self, p: FloatArray) -> FloatArray:
        c = self.centre
        g = np.asarray(p[4:6], float)
        to_c = np.array([[1.0, 0.0, -c[0]], [0.0, 1.0, -c[1]], [0.0, 0.0, 1.0]])
        back = np.array([[1.0, 0.0, c[0]], [0.0, 1.0, c[1]], [0.0, 0.0, 1.0]])
        persp = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [g[0], g[1], 1.0]])
        return self._sim().matrix(p[:4]) @ back @ persp @ to_c  # type: ignore[operator]

    def _plane_jac(self, p: FloatArray, ideal: FloatArray) -> tuple[FloatArray, FloatArray]:
        k, dk_dg, dk_dq = _keystone_jac(np.asarray(p[4:6], float), self.centre, ideal)
        a = self._sim().matrix(p[:4])[:2, :2]  # type: ignore[index]
        js = self._sim().jacobian(p[:4], k)
        jg = np.einsum("ij,njk->nik", a, dk_dg)
        return np.concatenate([js, jg], axis=2), np.einsum("ij,njk->nik", a, dk_dq)

    def derived(self, p: FloatArray) -> FloatArray:
        """(x, y, θ, λ, ...) of the similarity: the map at the image centre."""
        return derived_from_matrix(self._sim().matrix(p[:4]))  # type: ignore[arg-type]

    def _start(self, src: FloatArray, dst: FloatArray, w: FloatArray | None) -> FloatArray:
        return np.concatenate([super()._start(src, dst, w), np.zeros(2)])

    def check_solution(self, p: FloatArray) -> list[str]:
        """The lens's runaway checks, and a keystone whose vanishing line stays far
        outside the image (refused otherwise: the terms run away)."""
        out = super().check_solution(p) if self.coeffs else []
        if not np.all(np.isfinite(p)):
            raise DegenerateGeometryError(f"model {self.name!r}: the fit did not converge "
                                          "(non-finite parameters)")
        w, h = self.size  # type: ignore[misc]
        corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
        den = float(np.min(1.0 + (corners - self.centre) @ np.asarray(p[4:6], float)))
        if den < MIN_KEYSTONE_W:
            raise DegenerateGeometryError(
                f"model {self.name!r}: the fitted keystone (keystone_u={p[4]:.3g}, "
                f"keystone_v={p[5]:.3g} /px) scales an image corner by {1 / den:.2f}x "
                f"(denominator {den:.2f} < {MIN_KEYSTONE_W}): far beyond a mounting tilt; "
                "the points do not determine it")
        return out

    def minimal(self, src: FloatArray, dst: FloatArray) -> Hypothesis | None:
        """The similarity of the sample: cheap hypotheses (a lens fit per sample is what
        makes a lens model's MSAC slow). Their consensus misses a strongly distorted
        image's corners, but in a comparison (:func:`calib.pnp.solve.fit_camera`) the
        ``lens_similarity`` candidate's MSAC finds those, the largest consensus is the
        one every model is fitted to, and a keystone of a few tenths of a pixel does not
        change which points agree."""
        from calib.errors import CalibError
        from calib.fit.api import fit

        try:
            r = fit(src, dst, "similarity",
                    mirror="auto" if self.mirrored is None else self.mirrored)
        except (CalibError, np.linalg.LinAlgError, ValueError):
            return None
        m = r.transform.matrix  # type: ignore[union-attr]
        return lambda pts: apply_matrix(m, pts)


@dataclass(frozen=True)
class LensKeystoneK3(LensKeystone):
    """``lens_keystone`` with ``k3``: ``lens_keystone_k3``."""

    name = "lens_keystone_k3"
    order = "k3"
    coeffs = ORDERS["k3"]
    param_names = _SIM + KEYSTONE + ORDERS["k3"]
    param_units = _SIM_UNITS + _KEY_UNITS + ("1",) * 5


@dataclass(frozen=True)
class LensKeystoneRational(LensKeystone):
    """``lens_keystone`` with ``k3`` and ``k4``: ``lens_keystone_rational``."""

    name = "lens_keystone_rational"
    order = "rational"
    coeffs = ORDERS["rational"]
    param_names = _SIM + KEYSTONE + ORDERS["rational"]
    param_units = _SIM_UNITS + _KEY_UNITS + ("1",) * 6


@dataclass(frozen=True)
class Keystone(LensKeystone):
    """Raw pixel -> keystone -> similarity -> target (``keystone``: no lens).

    A similarity with the keystone of a slightly tilted camera; needs the image size
    (the keystone's centre). Fitted from any spread of points (at least
    :data:`MIN_KEYSTONE_POINTS`): a small grid gives its terms a large σ, and the model
    comparison keeps the similarity then.
    """

    name = "keystone"
    order = "none"
    coeffs = ()
    param_names = _SIM + KEYSTONE
    param_units = _SIM_UNITS + _KEY_UNITS
    min_pairs = 3  # the RANSAC sample: the similarity of 3 pairs
    reason = "{model}: the camera's keystone (a tilt) is significant"

    def lens_of(self, p: FloatArray) -> Lens:
        return self.nominal

    def predict(self, p: FloatArray, src: FloatArray) -> FloatArray:
        return apply_matrix(self.plane_matrix(p), np.asarray(src, float))

    def jacobian(self, p: FloatArray, src: FloatArray) -> FloatArray:
        return self._plane_jac(p, np.asarray(src, float))[0]

    def _check_points(self, src: FloatArray) -> None:
        if src.shape[0] < MIN_KEYSTONE_POINTS:
            raise LensDataError(f"model {self.name!r} needs at least {MIN_KEYSTONE_POINTS} "
                                f"points, got {src.shape[0]}")


#: Fewest points of a ``keystone`` fit (6 parameters; 4 degrees of freedom left).
MIN_KEYSTONE_POINTS = 5


def keystone_model(size: tuple[int, int], *, order: str | None = None, **kw: Any) -> LensModel:
    """A keystone camera model for this image size: ``keystone`` (``order=None``), or
    ``lens_keystone`` in a lens order (a key of :data:`ORDERS`)."""
    if order is None:
        base = lens_model(size, base="similarity", **kw)
        return Keystone(**{f.name: getattr(base, f.name) for f in dataclasses.fields(base)})
    return lens_model(size, base="keystone", order=order, **kw)


#: The lens model classes by (base, order).
_CLASSES: dict[tuple[str, str], type[LensModel]] = {
    ("projective", "k2"): LensModel, ("similarity", "k2"): LensSimilarity,
    ("projective", "k3"): LensK3, ("similarity", "k3"): LensSimilarityK3,
    ("projective", "rational"): LensRational, ("similarity", "rational"): LensSimilarityRational,
    ("keystone", "k2"): LensKeystone, ("keystone", "k3"): LensKeystoneK3,
    ("keystone", "rational"): LensKeystoneRational,
}
#: Every lens model, simplest first (the registry's camera models).
LENS_CLASSES: tuple[type[LensModel], ...] = (LensSimilarity, LensModel, LensSimilarityK3,
                                             LensK3, LensSimilarityRational, LensRational)
#: Their names.
LENS_NAMES: tuple[str, ...] = tuple(c.name for c in LENS_CLASSES)


def lens_model(size: tuple[int, int], *, principal_point: tuple[float, float] | None = None,
               focal_px: float | None = None, base: str = "projective",
               order: str = "k2") -> LensModel:
    """A lens model configured for an image size (``base``: "projective", "similarity" or
    "keystone" (a similarity after a tilted camera's keystone, :class:`LensKeystone`);
    ``order``: a key of :data:`ORDERS`).

    Raises
    ------
    InvalidInputError
        A non-positive size, a principal point outside the image, an unknown base or order.
    """
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise InvalidInputError(f"image size must be (width, height), got {size!r}") from None
    if w <= 0 or h <= 0:
        raise InvalidInputError(f"image size must be positive, got {size!r}")
    if principal_point is not None:
        cx, cy = (float(v) for v in principal_point)
        if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
            raise InvalidInputError(
                f"principal point ({cx:g}, {cy:g}) is outside the {w}x{h} image"
            )
        principal_point = (cx, cy)
    if base not in ("projective", "similarity", "keystone"):
        raise InvalidInputError(f"lens base must be 'projective', 'similarity' or 'keystone', "
                                f"got {base!r}")
    cls = _CLASSES.get((base, order))
    if cls is None:
        raise InvalidInputError(f"lens order must be one of {', '.join(ORDERS)}, got {order!r}")
    return cls(size=(w, h), principal_point=principal_point, focal_px=focal_px)


def with_order(model: LensModel, order: str) -> LensModel:
    """The same lens model (base, image size, principal point, handedness) in another order."""
    cls = _CLASSES.get((model.base, order))
    if cls is None:
        raise InvalidInputError(f"lens order must be one of {', '.join(ORDERS)}, got {order!r}")
    return cls(**{f.name: getattr(model, f.name) for f in dataclasses.fields(model)})


def in_order(result: Any, order: str) -> Any:
    """A lens fit's result re-expressed as the start of a fit in another order: the same
    plane map and lens, the coefficients the order adds at 0 (those it lacks dropped);
    its covariance unknown (NaN) until it is fitted."""
    model = result._model
    new = with_order(model, order)
    p = np.asarray(result._p, dtype=float)
    lens = model.lens_of(p)
    q = np.concatenate([p[:model.kb], [getattr(lens, c) for c in new.coeffs]])
    return dataclasses.replace(result, _model=new, _p=q, model=new.name,
                               param_names=list(new.param_names),
                               cov=np.full((new.k, new.k), np.nan), rivals=(), shape=None)


#: The lens orders :func:`lens_candidates` adds to a model comparison of the centres.
COMPARED_ORDERS: tuple[str, ...] = ("k2", "k3")
#: The lens orders the marks' corners choose among in ``auto`` (the solve step:
#: :func:`calib.fit.shape.refine_with_shape` with ``orders=``).
AUTO_ORDERS: tuple[str, ...] = ("k2", "k3", "rational")


def lens_candidates(size: tuple[int, int] | None, *,
                    orders: tuple[str, ...] = COMPARED_ORDERS, **kw: Any) -> list[Model]:
    """The lens models to add to a model comparison for this image size ([] without one):
    both bases in every order of ``orders``."""
    if size is None:
        return []
    return [lens_model(size, base=b, order=o, **kw) for o in orders
            for b in ("similarity", "projective")]


def lens_parts(result: Any) -> tuple[Lens, FloatArray] | None:
    """(fitted Lens, 3×3 plane matrix undistorted px -> target) of a lens fit, else None."""
    model = getattr(result, "_model", None)
    if not isinstance(model, LensModel):
        return None
    p = np.asarray(result._p, dtype=float)
    return model.lens_of(p), model.plane_matrix(p)
