"""Frame-checked homogeneous 2D transforms and frame-tagged points.

Convention (the article's): a point M seen in frame b is ``ᵇq_m = (x, y, 1)ᵀ``.
The transform ``ᵃT_b`` maps points expressed in frame *b* (its **source**) to
points expressed in frame *a* (its **target**)::

    ᵃq_m = ᵃT_b ᵇq_m,    ᵃT_b = [[cos θ, -sin θ, x],
                                 [sin θ,  cos θ, y],
                                 [0,      0,     1]]

where (x, y, θ) is the pose of Σb seen from Σa. In code the transform is named
target first, ``a_T_b``; composition reads like the maths, ``a_T_b @ b_T_c ->
a_T_c``, and the rule that the subscript of T must equal the superscript of what
it multiplies is enforced: violating it raises :class:`FrameMismatchError`.

Parameterisation of the linear part, used by every property here and by the
estimators: ``A = R(θ) · diag(λx, λy) · M`` where ``M = diag(1, -1)`` when the
transform mirrors (determinant < 0) and the identity otherwise. A mirrored
transform therefore flips the source's y axis first — the usual case for an
image (v axis pointing down) seen against a stage seen from above.

Angles are degrees at the interface (``theta_deg``, ``unit="deg"``) and radians
inside (``theta``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Literal, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import FrameMismatchError, InvalidInputError

__all__ = ["Transform2D", "Points", "as_xy"]

FloatArray = NDArray[np.float64]
_AngleUnit = Literal["deg", "rad"]


def _check_frame_name(name: object, what: str) -> str:
    if not isinstance(name, str) or not name:
        raise InvalidInputError(f"{what} frame name must be a non-empty string, got {name!r}")
    return name


def as_xy(points: ArrayLike, what: str = "points") -> tuple[FloatArray, bool]:
    """Convert to a float (N, 2) array.

    Parameters
    ----------
    points : array_like, shape (2,) or (N, 2)
        One point or N points.
    what : str
        Name used in error messages.

    Returns
    -------
    xy : ndarray, shape (N, 2)
        The points as float64.
    single : bool
        True when the input was a single point of shape (2,).

    Raises
    ------
    InvalidInputError
        Wrong shape, or NaN/inf values.
    """
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (ValueError, TypeError) as exc:  # ragged lists, strings, None
        raise InvalidInputError(
            f"{what} must be numbers of shape (2,) or (N, 2): {exc}"
        ) from None
    single = arr.shape == (2,)
    if single:
        arr = arr.reshape(1, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InvalidInputError(
            f"{what} must have shape (2,) or (N, 2), got shape {np.shape(points)}"
        )
    if not np.all(np.isfinite(arr)):
        bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
        raise InvalidInputError(
            f"{what} contain NaN or inf at row(s) {bad[:10].tolist()}"
            + (" ..." if bad.size > 10 else "")
        )
    return arr, single


def _is_singular(m: FloatArray) -> bool:
    """True when ``m`` cannot be inverted reliably (judged on its scale-free part)."""
    if m[2, 0] == 0.0 and m[2, 1] == 0.0 and m[2, 2] != 0.0:
        a = m[:2, :2]  # affine: only the linear part matters, whatever the translation
        return bool(a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0] == 0.0 or np.linalg.cond(a) > 1e12)
    # projective: conditioning depends on units, so only refuse an exact singularity
    with np.errstate(all="ignore"):
        return bool(np.linalg.det(m) == 0.0 or not np.all(np.isfinite(np.linalg.inv(m))))


class Points:
    """Points that know the frame they are expressed in.

    Parameters
    ----------
    xy : array_like, shape (2,) or (N, 2)
        Coordinates.
    frame : str
        Name of the frame the coordinates are expressed in.

    Examples
    --------
    >>> p = Points([[10.0, 20.0]], "pixel")
    >>> stage_T_pixel = Transform2D.from_scale(0.01, target="stage", source="pixel")
    >>> (stage_T_pixel @ p).frame
    'stage'
    """

    __slots__ = ("_xy", "frame")

    def __init__(self, xy: ArrayLike, frame: str) -> None:
        arr, _ = as_xy(xy, "points")
        arr.setflags(write=False)
        self._xy = arr
        self.frame = _check_frame_name(frame, "points")

    @property
    def xy(self) -> FloatArray:
        """The coordinates, shape (N, 2), read-only."""
        return self._xy

    def __len__(self) -> int:
        return self._xy.shape[0]

    def __array__(self, dtype=None, copy=None):  # noqa: D105 - numpy protocol
        return np.array(self._xy, dtype=dtype, copy=True)

    def __repr__(self) -> str:
        return f"Points(n={len(self)}, frame={self.frame!r})"


class Transform2D:
    """A homogeneous 2D transform ``ᵗᵃʳᵍᵉᵗT_ₛₒᵤᵣ꜀ₑ`` with its frame names.

    Parameters
    ----------
    matrix : array_like, shape (3, 3)
        The homogeneous matrix. A projective matrix is normalised so that
        ``matrix[2, 2] == 1`` when that entry is not zero.
    target : str
        Frame the transform maps *to* (the ``a`` of ``ᵃT_b``).
    source : str
        Frame the transform maps *from* (the ``b`` of ``ᵃT_b``).

    Raises
    ------
    InvalidInputError
        Not 3×3, not finite, or singular.

    See Also
    --------
    Transform2D.from_xytheta, Transform2D.from_scale, Transform2D.from_matrix
    """

    __slots__ = ("_m", "target", "source")

    def __init__(self, matrix: ArrayLike, target: str, source: str) -> None:
        m = np.array(matrix, dtype=np.float64)
        if m.shape != (3, 3):
            raise InvalidInputError(f"transform matrix must be 3x3, got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise InvalidInputError("transform matrix contains NaN or inf")
        if m[2, 2] != 0.0 and m[2, 2] != 1.0:
            m /= m[2, 2]
        if _is_singular(m):
            raise InvalidInputError("transform matrix is singular (cannot be inverted)")
        m.setflags(write=False)
        self._m = m
        self.target = _check_frame_name(target, "target")
        self.source = _check_frame_name(source, "source")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_matrix(cls, matrix: ArrayLike, *, target: str, source: str) -> Transform2D:
        """Build from a 3×3 homogeneous matrix (or a 2×3 affine matrix as OpenCV gives)."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape == (2, 3):
            m = np.vstack([m, [0.0, 0.0, 1.0]])
        return cls(m, target, source)

    @classmethod
    def from_xytheta(
        cls,
        x: float,
        y: float,
        theta: float,
        *,
        target: str,
        source: str,
        unit: _AngleUnit = "deg",
        scale: float | tuple[float, float] = 1.0,
        mirrored: bool = False,
    ) -> Transform2D:
        """Build ``ᵃT_b`` from the pose (x, y, θ) of Σb seen from Σa.

        Parameters
        ----------
        x, y : float
            Position of the origin of the source frame in the target frame.
        theta : float
            Rotation of the source frame's axes, in ``unit``.
        target, source : str
            Frame names (``a`` and ``b``).
        unit : {"deg", "rad"}
            Unit of ``theta``; degrees by default.
        scale : float or (float, float)
            λ, or (λx, λy); target units per source unit.
        mirrored : bool
            Flip the source's y axis before scaling and rotating.
        """
        if unit == "deg":
            th = math.radians(theta)
        elif unit == "rad":
            th = float(theta)
        else:
            raise InvalidInputError(f"unit must be 'deg' or 'rad', got {unit!r}")
        lx, ly = (scale, scale) if np.isscalar(scale) else scale  # type: ignore[misc]
        if not (lx > 0 and ly > 0):
            raise InvalidInputError(f"scale must be positive, got {scale!r}")
        c, s = math.cos(th), math.sin(th)
        my = -1.0 if mirrored else 1.0
        m = np.array(
            [
                [c * lx, -s * ly * my, x],
                [s * lx, c * ly * my, y],
                [0.0, 0.0, 1.0],
            ]
        )
        return cls(m, target, source)

    @classmethod
    def from_scale(
        cls, lam: float, lam_y: float | None = None, *, target: str, source: str
    ) -> Transform2D:
        """The scale matrix ``diag(λ, λ, 1)`` (or ``diag(λx, λy, 1)``)."""
        ly = lam if lam_y is None else lam_y
        if not (lam > 0 and ly > 0):
            raise InvalidInputError(f"scale must be positive, got {lam!r}, {ly!r}")
        return cls(np.diag([lam, ly, 1.0]), target, source)

    @classmethod
    def identity(cls, frame: str, source: str | None = None) -> Transform2D:
        """The identity ``ᶠT_f`` (or between two names for the same frame)."""
        return cls(np.eye(3), frame, frame if source is None else source)

    # ------------------------------------------------------------------ accessors
    @property
    def matrix(self) -> FloatArray:
        """The 3×3 homogeneous matrix (read-only view)."""
        return self._m

    A = matrix

    @property
    def linear(self) -> FloatArray:
        """The upper-left 2×2 block."""
        return self._m[:2, :2]

    @property
    def translation(self) -> FloatArray:
        """(x, y): where the source origin lands in the target frame."""
        return self.apply(np.zeros(2))

    @property
    def x(self) -> float:
        """x of the source origin in the target frame."""
        return float(self.translation[0])

    @property
    def y(self) -> float:
        """y of the source origin in the target frame."""
        return float(self.translation[1])

    @property
    def is_projective(self) -> bool:
        """True when the last row is not (0, 0, 1)."""
        return bool(self._m[2, 0] != 0.0 or self._m[2, 1] != 0.0 or self._m[2, 2] != 1.0)

    @property
    def mirrored(self) -> bool:
        """True when the transform flips handedness (determinant < 0).

        For a homography the local Jacobian at a point with ``w > 0`` has the sign of
        ``det(H)`` (``w`` = 1 at the source origin), not of the linear block, which a
        large translation times the tilt row can flip: use the whole matrix.
        """
        return bool(np.linalg.det(self._m) < 0)

    def _unmirrored_linear(self) -> FloatArray:
        a = self.linear
        return a * np.array([1.0, -1.0]) if self.mirrored else a

    @property
    def theta(self) -> float:
        """Rotation θ in radians, in (-π, π]."""
        a = self._unmirrored_linear()
        return math.atan2(a[1, 0], a[0, 0])

    @property
    def theta_deg(self) -> float:
        """Rotation θ in degrees, in (-180, 180]."""
        return math.degrees(self.theta)

    @property
    def scale_xy(self) -> tuple[float, float]:
        """(λx, λy): lengths of the images of the source's unit axes."""
        a = self.linear
        return float(np.hypot(a[0, 0], a[1, 0])), float(np.hypot(a[0, 1], a[1, 1]))

    @property
    def scale(self) -> float:
        """λ: the mean scale, ``sqrt(|det A|)`` (target units per source unit)."""
        return float(math.sqrt(abs(np.linalg.det(self.linear))))

    @property
    def is_rigid(self) -> bool:
        """True for a rotation + translation (no scale, no mirror), to 1e-9."""
        a = self.linear
        return not self.is_projective and bool(np.allclose(a.T @ a, np.eye(2), atol=1e-9)) and (
            not self.mirrored
        )

    # ------------------------------------------------------------------ algebra
    def inverse(self) -> Transform2D:
        """The inverse ``ᵇT_a`` with the frame names swapped.

        Closed form: ``(Rᵀ, -Rᵀ t)`` for a rotation, ``(A⁻¹, -A⁻¹ t)`` for an
        affine transform, the general 3×3 inverse for a projective one.
        """
        m = self._m
        if self.is_projective:
            inv = np.linalg.inv(m)
        else:
            a = m[:2, :2]
            t = m[:2, 2]
            if np.allclose(a.T @ a, np.eye(2), atol=1e-12):
                a_inv = a.T
            else:
                det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
                a_inv = np.array([[a[1, 1], -a[0, 1]], [-a[1, 0], a[0, 0]]]) / det
            inv = np.eye(3)
            inv[:2, :2] = a_inv
            inv[:2, 2] = -a_inv @ t
        return Transform2D(inv, self.source, self.target)

    @overload
    def __matmul__(self, other: Transform2D) -> Transform2D: ...
    @overload
    def __matmul__(self, other: Points) -> Points: ...

    def __matmul__(self, other: Transform2D | Points) -> Transform2D | Points:
        """Compose (``a_T_b @ b_T_c``) or apply (``a_T_b @ points_in_b``), frame-checked."""
        if isinstance(other, Transform2D):
            if other.target != self.source:
                raise FrameMismatchError(
                    f"cannot compose {self.target}_T_{self.source} @ "
                    f"{other.target}_T_{other.source}: the source frame {self.source!r} "
                    f"of the left transform must equal the target frame {other.target!r} "
                    "of the right one"
                )
            return Transform2D(self._m @ other._m, self.target, other.source)
        if isinstance(other, Points):
            if other.frame != self.source:
                raise FrameMismatchError(
                    f"cannot apply {self.target}_T_{self.source} to points in frame "
                    f"{other.frame!r}: it takes points in frame {self.source!r}"
                )
            return Points(self.apply(other.xy), self.target)
        if isinstance(other, np.ndarray | list | tuple):
            raise TypeError(
                "a Transform2D multiplies a Transform2D or Points (which carry their frame); "
                "use .apply(array) for raw coordinates"
            )
        return NotImplemented

    def apply(self, points: ArrayLike) -> FloatArray:
        """Map raw coordinates from the source frame to the target frame.

        Parameters
        ----------
        points : array_like, shape (2,) or (N, 2)
            Points in the source frame.

        Returns
        -------
        ndarray, shape (2,) or (N, 2)
            The mapped points, same shape as the input.
        """
        xy, single = as_xy(points)
        m = self._m
        out = xy @ m[:2, :2].T + m[:2, 2]
        if self.is_projective:
            w = xy @ m[2, :2] + m[2, 2]
            out = out / w[:, None]
        return out[0] if single else out

    def allclose(self, other: Transform2D, *, atol: float = 1e-9, rtol: float = 1e-9) -> bool:
        """Same frames and matrices equal within tolerance."""
        return (
            self.target == other.target
            and self.source == other.source
            and bool(np.allclose(self._m, other._m, atol=atol, rtol=rtol))
        )

    def renamed(self, *, target: str | None = None, source: str | None = None) -> Transform2D:
        """The same matrix with other frame names (use with care)."""
        return Transform2D(self._m, target or self.target, source or self.source)

    def params(self) -> dict[str, float | bool]:
        """x, y (mm or target units), θ in degrees, λ, λx, λy and mirror, as a dict."""
        lx, ly = self.scale_xy
        return {
            "x": self.x,
            "y": self.y,
            "theta_deg": self.theta_deg,
            "scale": self.scale,
            "scale_x": lx,
            "scale_y": ly,
            "mirrored": self.mirrored,
        }

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly form: frames and the matrix as nested lists."""
        return {"target": self.target, "source": self.source, "matrix": self._m.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> Transform2D:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(d["matrix"], str(d["target"]), str(d["source"]))  # type: ignore[arg-type]
        except KeyError as exc:
            raise InvalidInputError(f"transform dict lacks key {exc.args[0]!r}") from None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Transform2D):
            return NotImplemented
        return self.allclose(other, atol=0.0, rtol=0.0)

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        p = self.params()
        kind = "projective" if self.is_projective else "affine"
        return (
            f"Transform2D({self.target}_T_{self.source}, {kind}, x={p['x']:.6g}, "
            f"y={p['y']:.6g}, theta_deg={p['theta_deg']:.6g}, scale={p['scale']:.6g}"
            f"{', mirrored' if p['mirrored'] else ''})"
        )


def compose(transforms: Iterable[Transform2D]) -> Transform2D:
    """Compose a chain left to right: ``compose([a_T_b, b_T_c, c_T_d]) -> a_T_d``."""
    it = iter(transforms)
    try:
        out = next(it)
    except StopIteration:
        raise InvalidInputError("compose() needs at least one transform") from None
    for t in it:
        out = out @ t
    return out


__all__ += ["compose"]
