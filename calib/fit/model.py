"""The model protocol: what a model of ``target_T_source`` provides to the generic estimators.

A model is a small frozen dataclass deriving from :class:`Model`. Its class
attributes describe it (name, parameter names and units, minimal sample size,
...); its fields hold the options of one fit (the handedness, a known scale, a
lens model's principal point, ...). The generic code (least squares, covariance,
MSAC, leave-one-out, comparison) calls only the methods below. See the
``calib.fit`` package docstring for the full contract.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from calib.errors import DegenerateGeometryError, InvalidInputError

if TYPE_CHECKING:
    from calib.fit.moments import Moments

FloatArray = NDArray[np.float64]
#: A minimal-sample hypothesis: maps source points (N, 2) to predicted targets (N, 2).
Hypothesis = Callable[[FloatArray], FloatArray]

__all__ = [
    "Model",
    "Solution",
    "Hypothesis",
    "apply_matrix",
    "matrix_hypothesis",
    "derived_from_matrix",
    "DERIVED",
]

#: The derived parameters every result reports, in this order.
DERIVED = ("x", "y", "theta_deg", "scale", "scale_x", "scale_y")


def apply_matrix(m: FloatArray, pts: FloatArray) -> FloatArray:
    """Map (N, 2) points through a 3×3 homogeneous matrix."""
    out = pts @ m[:2, :2].T + m[:2, 2]
    if m[2, 0] != 0.0 or m[2, 1] != 0.0:
        out /= (pts @ m[2, :2] + m[2, 2])[:, None]
    return out


def matrix_hypothesis(m: FloatArray) -> Hypothesis:
    """A :data:`Hypothesis` that maps points through the 3×3 matrix ``m``."""
    return lambda pts: apply_matrix(m, pts)


def derived_from_matrix(m: FloatArray) -> FloatArray:
    """(x, y, θ in degrees, λ, λx, λy) of a 3×3 matrix, as Transform2D defines them."""
    a = m[:2, :2] / m[2, 2]
    det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    col0 = a[:, 0]
    th = math.atan2(col0[1], col0[0])  # M flips the second column only
    return np.array(
        [
            m[0, 2] / m[2, 2],
            m[1, 2] / m[2, 2],
            math.degrees(th),
            math.sqrt(abs(det)),
            math.hypot(a[0, 0], a[1, 0]),
            math.hypot(a[0, 1], a[1, 1]),
        ]
    )


@dataclass
class Solution:
    """One model's parameters fitted to a set of pairs (what ``solve``/``refine`` return).

    Attributes
    ----------
    p : ndarray, shape (k,)
        Native parameters, in the order of ``model.param_names``.
    model : Model
        The model instance that maps with ``p`` (its handedness included).
    cost : float
        Value of the fit's objective (weighted SSE, or the robust loss); compares
        the handednesses under ``mirror="auto"``.
    other_cost : float or None
        Cost of the other handedness (set by the generic code under "auto").
    closed : bool
        ``p`` is the exact weighted least-squares optimum (no refinement needed
        with the linear loss).
    mo : Moments or None
        Moments of the pairs it was fitted to.
    cov_unscaled : ndarray or None
        ``(JᵀWJ)⁻¹`` when the solver already has it (the covariance is then
        ``s²`` times it).
    extra : dict
        Anything a model wants to keep between its own methods (work buffers).
    """

    p: FloatArray
    model: Model
    cost: float = 0.0
    other_cost: float | None = None
    closed: bool = False
    mo: Moments | None = None
    cov_unscaled: FloatArray | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def mirrored(self) -> bool:
        return bool(getattr(self.model, "mirrored", False))


def _a(name: str) -> str:
    """'a rigid' / 'an affine': the article for a model name."""
    return f"{'an' if name[0] in 'aeiou' else 'a'} {name}"


@dataclass(frozen=True)
class Model:
    """Base class of the models (the protocol, with defaults).

    Subclasses set the class attributes and implement at least :meth:`predict`
    (or :meth:`matrix`), :meth:`jacobian`, :meth:`solve` and :meth:`minimal`.
    """

    # ------------------------------------------------------------------ description
    #: Registry name (``fit(model=name)``).
    name: ClassVar[str] = ""
    #: Names of the native parameters (the vector ``p``, the rows of ``cov``).
    param_names: ClassVar[tuple[str, ...]] = ()
    #: Their units, as templates: "{t}" target unit, "{s}" source unit, "{t}/{s}",
    #: "1/{s}", "rad", "1".
    param_units: ClassVar[tuple[str, ...]] = ()
    #: Fewest pairs the model can be fitted from (also the minimal RANSAC sample).
    min_pairs: ClassVar[int] = 0
    #: Has a handedness option (``mirror="auto"`` fits both and keeps the better).
    handed: ClassVar[bool] = False
    #: Minimal samples are solved per handedness (RANSAC tries both under "auto",
    #: and needs one pair more).
    sample_handed: ClassVar[bool] = False
    #: Needs source points that are not all on one line.
    needs_area: ClassVar[bool] = True
    #: The plane map (``matrix``, or a lens model's map of undistorted pixels, the matrix
    #: a calibration file stores) is a general homography: its last row is not
    #: ``[0, 0, 1]``. False: an affine matrix (what :mod:`calib.calibration` checks).
    plane_projective: ClassVar[bool] = False
    #: The mapped points are linear in ``p`` (the hat matrix is then exact).
    linear_in_params: ClassVar[bool] = False
    #: λ is not estimated (σ of scale, scale_x, scale_y reported as 0).
    scale_fixed: ClassVar[bool] = False
    #: Scales shown in the summary: "one" (scale) or "xy" (scale_x, scale_y).
    summary_scales: ClassVar[str] = "one"
    #: List the native parameters (other than x, y) in the summary.
    summary_native: ClassVar[bool] = False
    #: compare_models: a default candidate; one only when source and target share a
    #: unit (rigid: λ = 1).
    compare_by_default: ClassVar[bool] = True
    needs_same_units: ClassVar[bool] = False
    #: compare_models: a simpler model the recommendation's BIC gain is quoted
    #: against (False for rigid_scale, whose λ comes from outside).
    comparison_baseline: ClassVar[bool] = True
    #: compare_models: why it is recommended ({aspect} = λy/λx, and the params).
    reason: ClassVar[str] = "{model}: fits best"

    # ------------------------------------------------------------------ options
    @property
    def k(self) -> int:
        """Number of native parameters."""
        return len(self.param_names)

    def configure(self, *, scale: float | None = None) -> Model:
        """Check this fit's options and return the model to fit with them.

        ``scale`` is ``fit(scale=)``, the known λ; only models that use it accept it.
        """
        if scale is not None:
            raise InvalidInputError(
                f"scale= is only used by model 'rigid_scale' (got model {self.name!r}); "
                "use model='rigid_scale' to fit with a known scale"
            )
        return self

    def with_handedness(self, mirrored: bool) -> Model:
        """This model with the given handedness (itself if it has none)."""
        if not self.handed or getattr(self, "mirrored", False) == mirrored:
            return self
        return dataclasses.replace(self, mirrored=mirrored)  # type: ignore[call-arg]

    # ------------------------------------------------------------------ the map
    def matrix(self, p: FloatArray) -> FloatArray | None:
        """3×3 homogeneous matrix of ``p``, or None if the model is not a homography."""
        return None

    def predict(self, p: FloatArray, src: FloatArray) -> FloatArray:
        """Mapped source points T_p(src), shape (N, 2)."""
        m = self.matrix(p)
        if m is None:  # pragma: no cover - a non-homogeneous model overrides predict
            raise NotImplementedError(f"model {self.name!r} defines neither predict nor matrix")
        return apply_matrix(m, src)

    def jacobian(self, p: FloatArray, src: FloatArray) -> FloatArray:
        """∂T_p(src)/∂p, shape (N, 2, k), at any points (predict_sigma uses it too)."""
        raise NotImplementedError

    def derived(self, p: FloatArray) -> FloatArray:
        """(x, y, θ deg, λ, λx, λy) of ``p`` (see :data:`DERIVED`); from the matrix."""
        m = self.matrix(p)
        if m is None:  # pragma: no cover - a non-homogeneous model overrides derived
            raise NotImplementedError(f"model {self.name!r} must define derived()")
        return derived_from_matrix(m)

    # ------------------------------------------------------------------ solvers
    def solve(
        self, src: FloatArray, dst: FloatArray, w: FloatArray | None, mo: Moments
    ) -> Solution:
        """Closed-form solution (``closed=True``) or a starting point for :meth:`refine`."""
        raise NotImplementedError

    def refine(
        self,
        sol: Solution,
        src: FloatArray,
        dst: FloatArray,
        w: FloatArray | None,
        loss: str,
        f_scale: float,
    ) -> Solution:
        """Least-squares (or robust) refinement from ``sol``; by default the generic
        :func:`calib.fit.lsq.refine` (scipy.optimize.least_squares with
        :meth:`predict` and :meth:`jacobian`)."""
        from calib.fit.lsq import refine, solution_cost

        p = refine(self, sol.p, src, dst, w, loss, f_scale)
        return Solution(p, self, solution_cost(self, p, src, dst, w, loss, f_scale), mo=sol.mo)

    def minimal(self, src: FloatArray, dst: FloatArray) -> Hypothesis | None:
        """Hypothesis from a minimal sample (``min_pairs`` pairs), None if degenerate."""
        raise NotImplementedError

    # ------------------------------------------------------------------ optional hooks
    def check_geometry(self, mo: Moments, mirror: object) -> None:
        """Raise DegenerateGeometryError when the points cannot determine the model."""
        for side, cov, c in (("source", mo.cpp, mo.pbar), ("target", mo.cqq, mo.qbar)):
            ev = np.linalg.eigvalsh(cov / mo.wsum)
            mag = float(np.max(np.abs(c))) + 1.0
            if ev[1] <= (1e-9 * mag) ** 2:
                raise DegenerateGeometryError(
                    f"{side} points are coincident (spread {math.sqrt(max(ev[1], 0.0)):.3g}): "
                    f"{_a(self.name)} fit needs points spread over the field"
                )
            collinear = ev[0] <= 1e-10 * ev[1]
            if collinear and self.needs_area:
                raise DegenerateGeometryError(
                    f"{side} points are collinear: {_a(self.name)} fit needs at least "
                    f"{self.min_pairs} points not on one line"
                )
            if collinear and mirror == "auto" and side == "source" and self.handed:
                raise DegenerateGeometryError(
                    "source points are collinear (as 2 pairs always are): mirror='auto' "
                    "cannot tell the handedness from them; pass mirror=True or False, "
                    "or add a pair off the line"
                )

    def normal_matrix(
        self, sol: Solution, src: FloatArray, w: FloatArray | None
    ) -> FloatArray | None:
        """``JᵀWJ`` at the solution by a cheaper route than the Jacobian (or None)."""
        return None

    def loo_closed(
        self, src: FloatArray, dst: FloatArray, w: FloatArray | None
    ) -> FloatArray | None:
        """Exact leave-one-out errors of a closed-form fit (or None: generic route)."""
        return None

    def prior(self, p: FloatArray) -> tuple[FloatArray, FloatArray] | None:
        """Pseudo-observations ``(r (m,), ∂r/∂p (m, k))`` in target units, or None.

        Appended to the residuals by the generic refinement and to ``JᵀWJ`` by the
        covariance (e.g. ``(k1 - 0) / σ_k1 · σ_noise`` keeps an ill-determined
        distortion near 0); not counted in the degrees of freedom.
        """
        return None

    def param_unit(self, name: str, target_unit: str, source_unit: str) -> str:
        """The unit of a native parameter, with the unit names filled in."""
        units = dict(zip(self.param_names, self.param_units, strict=False))
        return units.get(name, "").format(t=target_unit, s=source_unit)
