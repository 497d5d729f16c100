"""Estimators: fit a transform ``target_T_source`` from point pairs.

Models (parameters in brackets; the linear part follows :mod:`calib.transform`,
``A = R(θ) · diag(λx, λy) · M`` with ``M = diag(1, -1)`` when mirrored), one
module each in :mod:`calib.fit.models`:

``rigid`` [x, y, θ]
    rotation and translation, λ = 1.
``rigid_scale`` [x, y, θ]
    rigid with a known λ (``scale=``).
``similarity`` [x, y, θ, λ]
    rigid plus one scale.
``anisotropic`` [x, y, θ, λx, λy]
    one scale per source axis (pixel aspect ratio).
``affine`` [x, y, a11, a12, a21, a22]
    any linear part (adds shear).
``projective`` [h11 … h32], h33 = 1
    homography (a tilted camera).

How each is solved (all vectorised over points):

* rigid, rigid_scale, similarity: weighted Umeyama/Procrustes closed form, which
  *is* the least-squares optimum (weights included), so there is no refinement
  unless a robust ``loss`` is asked for. Both handednesses come out of the same
  2×2 cross-covariance, so ``mirror="auto"`` costs nothing.
* affine: weighted linear least squares (2×2 normal equations), exact.
* anisotropic: affine closed form decomposed into (θ, λx, λy), then
  :func:`scipy.optimize.least_squares` (Levenberg–Marquardt on the k×k normal
  equations above 20 000 pairs, where MINPACK's 2N×k factorisation gets slow).
* projective: Hartley-normalised DLT, then geometric refinement in normalised
  coordinates (see :mod:`calib.fit.models.projective`).
* robust losses (any model): :func:`scipy.optimize.least_squares` with that loss,
  from the closed form (through a soft_l1 fit first for huber, cauchy and arctan,
  where trf otherwise stalls or finds a local minimum).
* RANSAC (``ransac=``): MSAC over minimal samples (unweighted), then the model is
  refitted (with the weights) on the inliers until the inlier set is stable.

The least-squares criterion is the squared residual in *target* units:
``Σ wᵢ |qᵢ - T(pᵢ)|²``. This is the maximum-likelihood fit when the noise is
isotropic Gaussian on the target side; with the noise on the source side it is so
to first order for rigid and similarity maps (which keep it isotropic).

Uncertainty: ``cov = s² (Jᵀ W J)⁻¹`` with ``s² = Σ wᵢ|rᵢ|² / (2n - k)``, J the
analytic Jacobian of the mapped points with respect to the model parameters at
the solution (``JᵀWJ`` from moment sums for the closed forms and the homography,
so no 2N×k matrix is formed). With a robust loss it is the M-estimator's sandwich
``A⁻¹BA⁻¹·2n/dof`` (A from the loss curvature ψ', B from ψ²), so an outlier the loss
discounts does not inflate the σ (checked by Monte Carlo in the tests). Derived
parameters (x, y, θ, λ of an affine or projective fit) get their 1σ by the delta
method.

Leave-one-out prediction errors are computed on first access (lazily), so a
10⁶-pair fit does not pay for them: exactly by down-dating the closed-form sums
(rigid, rigid_scale, similarity with the linear loss), exactly by the hat matrix
(affine), by refits for other models up to 60 inliers (where the linearised hat
matrix is poor: high leverage), and to first order by the linearised hat matrix
beyond.

Package layout
--------------
``model``     the protocol (:class:`Model`, :class:`Solution`)
``models/``   one module per model; ``models/__init__.py`` registers the built-ins
``registry``  name -> model (:func:`register_model`, :func:`get_model`)
``api``       :func:`fit`: validation, the RANSAC refit loop
``solve``     one model on one set of pairs (handednesses, solve, refine)
``lsq``       refinement (scipy.optimize.least_squares), losses, covariances
``msac``      sampler, MSAC scorer, adaptive termination, the RANSAC warnings
``loo``       leave-one-out errors
``result``    :class:`FitResult` and its assembly (covariance, delta method)
``compare``   :func:`compare_models` (each result's rivals: the models that fit as well)
``shape``     :func:`refine_with_shape` (a lens fit refined with the marks' corners; the
              lens order chosen by the joint fit)
``extrapolate``  σ beyond the marks' reach: the reach, the rivals' model term
``csvio``     :func:`read_pairs_csv`

Writing a model (the protocol)
------------------------------
A model is a frozen dataclass deriving from :class:`calib.fit.model.Model`;
registering an instance makes it available by name::

    from calib.fit import Model, Solution, register_model

    @dataclass(frozen=True)
    class Translation(Model):
        name = "translation"
        param_names = ("x", "y")
        param_units = ("{t}", "{t}")       # {t} target unit, {s} source unit
        min_pairs = 1
        needs_area = False
        linear_in_params = True

        def matrix(self, p): ...           # 3×3, or leave out and define predict
        def jacobian(self, p, src): ...    # (N, 2, k)
        def solve(self, src, dst, w, mo): ...   # -> Solution(p, self, cost, closed=...)
        def minimal(self, src, dst): ...   # -> callable(points) -> mapped, or None

    register_model(Translation())
    fit(src, dst, "translation", ransac=0.05)

Class attributes (descriptions; all but the first four have defaults):
``name``, ``param_names``, ``param_units`` (templates "{t}", "{t}/{s}", "1/{s}",
"rad", "1"), ``min_pairs`` (fewest pairs, and the minimal RANSAC sample);
``handed`` (a ``mirrored`` field and mirror="auto" tries both), ``sample_handed``
(minimal samples are solved per handedness), ``needs_area`` (non-collinear
points), ``plane_projective`` (the matrix a calibration file stores, the plane map,
is a general homography; False: its last row is [0, 0, 1], which
:mod:`calib.calibration` then checks), ``linear_in_params`` (hat-matrix leave-one-out is exact),
``scale_fixed``, ``summary_scales`` ("one" or "xy"), ``summary_native`` (list the
native parameters in the summary), ``compare_by_default``, ``needs_same_units``,
``comparison_baseline``, ``reason`` (compare_models' text,
``{aspect}`` = λy/λx).

Dataclass fields are the options of one fit (the handedness ``mirrored``, a
known ``scale``, a lens model's principal point and nominal focal length, ...):
fixed parameters are fields, not entries of ``p``. ``fit(model=...)`` takes a
name (the registered instance, ``configure(scale=)`` applied) or a configured
instance.

Methods, all with ``p`` the native parameter vector (``param_names`` order):

``predict(p, src) -> (N, 2)``
    the map. Defaults to applying ``matrix(p)``; a model that is not a
    homography (a lens model) overrides it and lets ``matrix`` return None, and
    :class:`FitResult` then has ``transform = None`` and maps with
    :meth:`FitResult.predict`.
``matrix(p) -> (3, 3) or None``
    the homogeneous matrix, for :attr:`FitResult.transform`.
``jacobian(p, src) -> (N, 2, k)``
    ∂predict/∂p at any points: the refinement, the covariance, the hat-matrix
    leave-one-out and :meth:`FitResult.predict_sigma` (at the query points) use it.
``derived(p) -> (6,)``
    x, y, θ (deg), λ, λx, λy; defaults to those of ``matrix(p)``. Their 1σ come
    from ``cov`` by the delta method (numeric derivatives of ``derived``).
``solve(src, dst, w, mo) -> Solution``
    closed form (``closed=True``: the weighted least-squares optimum, no
    refinement with the linear loss) or a starting point. ``mo`` holds the
    weighted moments (:class:`calib.fit.moments.Moments`). A model that starts
    from another model's fit calls ``calib.fit.fit(src, dst, "projective",
    weights=w)`` here and converts its ``params``.
``refine(sol, src, dst, w, loss, f_scale) -> Solution``
    defaults to :func:`calib.fit.lsq.refine`: scipy.optimize.least_squares with
    ``predict``/``jacobian`` and the robust ``loss``; called unless ``solve``
    returned ``closed=True`` and the loss is linear.
``minimal(src, dst) -> callable or None``
    a RANSAC hypothesis from ``min_pairs`` pairs (a function mapping points).
``check_geometry(mo, mirror)``
    raise DegenerateGeometryError when the points cannot determine the model
    (default: coincident points; collinear ones if ``needs_area``).
``normal_matrix(sol, src, w)``, ``loo_closed(src, dst, w)``
    optional shortcuts (``JᵀWJ`` from moments; exact leave-one-out); None by
    default, and the generic route is taken.
``prior(p) -> (r (m,), ∂r/∂p (m, k)) or None``
    optional pseudo-observations in target units, appended to the residuals in
    the generic refinement and to ``JᵀWJ`` in the covariance (not counted in the
    degrees of freedom).
``configure(*, scale=None)``
    validate fit's options and return the model to fit with them.
"""

from __future__ import annotations

from calib.fit import models as _models
from calib.fit.api import fit
from calib.fit.compare import ModelComparison, compare_models, default_models
from calib.fit.csvio import read_pairs_csv
from calib.fit.model import Model, Solution
from calib.fit.registry import (
    MIN_PAIRS,
    get_model,
    model_names,
    register_model,
    unregister_model,
)
from calib.fit.result import FitResult
from calib.fit.shape import refine_with_shape

for _m in (*_models.BUILTIN, *_models.CAMERA):
    register_model(_m)

#: The built-in models, simplest first (:func:`model_names` adds registered ones).
MODELS: tuple[str, ...] = tuple(m.name for m in _models.BUILTIN)

__all__ = [
    "MODELS",
    "MIN_PAIRS",
    "fit",
    "FitResult",
    "compare_models",
    "default_models",
    "ModelComparison",
    "refine_with_shape",
    "read_pairs_csv",
    "Model",
    "Solution",
    "register_model",
    "unregister_model",
    "get_model",
    "model_names",
]
