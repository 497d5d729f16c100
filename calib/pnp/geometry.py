"""Frames and links of a pick-and-place cell, as one parameter vector with a covariance.

Frames (names used in :class:`~calib.transform.Transform2D` and
:class:`~calib.frames.FrameGraph`):

``stage``
    The controller's coordinates, mm. The head is at stage position ``s``.
``head``
    Moves with the carriage, axes parallel to the stage's: a head point ``h`` is at
    stage ``s + h`` (``stage_T_head`` is a translation by ``s``). Its origin is, by
    convention, the point the head camera's image centre sees: no mark fixes an
    absolute origin on the head, and OpenPnP uses the same convention (the top
    camera is the head's reference).
``downpixel``
    The head camera's image (OpenCV pixels). ``head_T_downpixel``: similarity (of the
    ideal pixels when the camera has a lens, below).
``uppixel``
    The bottom (up-looking) camera's image. ``stage_T_uppixel``: similarity (likewise).
``nozzle``
    Turns with θ about the θ axis; at θ = 0 its axes are the head's and its origin is
    the θ axis: ``head_T_nozzle(θ) = Trans(a) · Rot(θ)``; the link stored is θ = 0.
``tip``
    The nozzle tip, ``nozzle_T_tip = Trans(r)``: r is the runout (tip off the axis).

The link vector (:data:`LINK_NAMES`) is what the solver estimates with a joint
covariance and what the operations (:mod:`calib.pnp.ops`) differentiate through.
Angles inside are radians; scales mm/px.

**Lenses.** A camera whose fit chose a lens model (:mod:`calib.fit.models.lens`,
``lens_similarity`` and its orders: the session's model selection) has a
:class:`CameraLens`: OpenCV's model with the focal length and principal point fixed
(the gauge of one plane) and the fitted distortion coefficients. Those coefficients
are appended to the link vector (``down.k1``, ``down.k2``, ..., ``up.k1``, ...) with
their covariance and their correlation with every link, so an operation on a raw
pixel (undistort, then the similarity) carries the lens's uncertainty too. A raw
pixel ``p`` of the head camera is at head ``head_T_downpixel(lens.undistort(p))``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.errors import InvalidInputError
from calib.frames import FrameGraph
from calib.lens import Lens
from calib.transform import Transform2D

__all__ = [
    "LINK_NAMES",
    "CAMERAS",
    "CameraLens",
    "CellLinks",
    "rot",
    "link_values",
    "numeric_jacobian",
]

FloatArray = NDArray[np.float64]

#: Order of the link vector (theta in radians, scale in mm/px, the rest mm).
LINK_NAMES: tuple[str, ...] = (
    "down.x", "down.y", "down.theta", "down.scale",
    "up.x", "up.y", "up.theta", "up.scale",
    "nozzle.x", "nozzle.y",
    "runout.x", "runout.y",
)
_IDX = {n: i for i, n in enumerate(LINK_NAMES)}
#: The cameras' prefixes in the link vector, and the pixel frame each maps.
CAMERAS: dict[str, str] = {"down": "downpixel", "up": "uppixel"}


@dataclass(frozen=True)
class CameraLens:
    """A camera's lens as the link vector holds it: fixed part and fitted coefficients.

    Attributes
    ----------
    camera : {"down", "up"}
        The head camera (``downpixel``) or the bottom camera (``uppixel``).
    nominal : calib.lens.Lens
        Focal length and principal point (fixed: the gauge of one plane), the
        coefficients not fitted (zero).
    coeffs : tuple of str
        The fitted coefficients, in the link vector's order (OpenCV's names).
    """

    camera: str
    nominal: Lens
    coeffs: tuple[str, ...]

    def __post_init__(self) -> None:
        if self.camera not in CAMERAS:
            raise InvalidInputError(f"a lens belongs to camera 'down' or 'up', not "
                                    f"{self.camera!r}")

    @property
    def names(self) -> tuple[str, ...]:
        """Its entries of the link vector (``down.k1``, ...)."""
        return tuple(f"{self.camera}.{c}" for c in self.coeffs)

    def lens(self, coeffs: ArrayLike) -> Lens:
        """The lens with these values of the fitted coefficients."""
        c = np.asarray(coeffs, float).reshape(-1)
        return self.nominal.with_coeffs(**dict(zip(self.coeffs, map(float, c), strict=True)))

    def to_dict(self, coeffs: ArrayLike, sigma: ArrayLike) -> dict[str, Any]:
        """JSON form: OpenCV's camera matrix and coefficients, the fitted ones and their 1σ."""
        return {**self.lens(coeffs).to_dict(), "fitted": list(self.coeffs),
                "sigma": {c: float(s) for c, s in zip(self.coeffs, np.asarray(sigma, float),
                                                      strict=True)}}

    @classmethod
    def from_dict(cls, camera: str, d: Mapping[str, Any]) -> tuple[CameraLens, FloatArray]:
        """Inverse of :meth:`to_dict`: (the lens, the fitted coefficients' values)."""
        fitted = tuple(str(c) for c in d["fitted"])
        full = Lens.from_dict({k: v for k, v in d.items() if k not in ("fitted", "sigma")})
        nominal = full.with_coeffs(**{c: 0.0 for c in fitted})
        return cls(camera, nominal, fitted), np.array([float(getattr(full, c)) for c in fitted])


def rot(theta: float) -> FloatArray:
    """2×2 rotation matrix of ``theta`` radians."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _similarity(v: FloatArray, i: int, mirrored: bool, target: str, source: str) -> Transform2D:
    return Transform2D.from_xytheta(float(v[i]), float(v[i + 1]), float(v[i + 2]),
                                    unit="rad", scale=float(v[i + 3]), mirrored=mirrored,
                                    target=target, source=source)


def link_values(head_T_downpixel: Transform2D, stage_T_uppixel: Transform2D,
                nozzle_xy: ArrayLike, runout_xy: ArrayLike = (0.0, 0.0)) -> FloatArray:
    """The link vector of given transforms (e.g. a simulated cell's truth).

    Raises
    ------
    InvalidInputError
        A transform that is not a similarity between the expected frames.
    """
    for t, (tg, sc) in ((head_T_downpixel, ("head", "downpixel")),
                        (stage_T_uppixel, ("stage", "uppixel"))):
        if (t.target, t.source) != (tg, sc):
            raise InvalidInputError(f"expected {tg}_T_{sc}, got {t.target}_T_{t.source}")
        lx, ly = t.scale_xy
        if t.is_projective or abs(lx - ly) > 1e-9 * max(lx, ly):
            raise InvalidInputError(f"{tg}_T_{sc} must be a similarity")
    d, u = head_T_downpixel, stage_T_uppixel
    n = np.asarray(nozzle_xy, float).reshape(2)
    r = np.asarray(runout_xy, float).reshape(2)
    return np.array([d.x, d.y, d.theta, d.scale, u.x, u.y, u.theta, u.scale,
                     n[0], n[1], r[0], r[1]], dtype=float)


def numeric_jacobian(fn: Any, x: FloatArray, steps: FloatArray) -> FloatArray:
    """Central-difference Jacobian of ``fn`` (vector -> vector) at ``x``."""
    x = np.asarray(x, dtype=float)
    f0 = np.atleast_1d(np.asarray(fn(x), dtype=float))
    jac = np.zeros((f0.size, x.size))
    for i in range(x.size):
        h = float(steps[i])
        if h == 0.0:
            continue
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        jac[:, i] = (np.atleast_1d(fn(xp)) - np.atleast_1d(fn(xm))) / (2 * h)
    return jac


def jacobian_steps(values: FloatArray) -> FloatArray:
    """Finite-difference steps suited to each link (mm, rad, mm/px; a lens coefficient
    after the links: 1e-6)."""
    steps = np.full(len(values), 1e-4)
    steps[len(LINK_NAMES):] = 1e-6
    steps[[_IDX["down.theta"], _IDX["up.theta"]]] = 1e-5
    steps[[_IDX["down.scale"], _IDX["up.scale"]]] = 1e-5 * max(abs(values[3]), abs(values[7]))
    return steps


@dataclass(frozen=True)
class CellLinks:
    """Every link of the cell with its joint covariance.

    Attributes
    ----------
    values : ndarray, shape (12,)
        The link vector, :data:`LINK_NAMES` order.
    cov : ndarray, shape (12, 12)
        Its covariance (zeros when unknown, e.g. nominal values).
    down_mirrored, up_mirrored : bool
        Handedness of ``head_T_downpixel`` and ``stage_T_uppixel``.
    provenance : dict
        Link name (``head_T_downpixel``, ...) -> where it came from.
    lenses : tuple of CameraLens
        The cameras' lenses (none: both map raw pixels); their fitted coefficients
        follow the links in ``values`` and ``cov`` (:attr:`names`).
    """

    values: FloatArray
    cov: FloatArray
    down_mirrored: bool = True
    up_mirrored: bool = False
    provenance: Mapping[str, str] = field(default_factory=dict)
    lenses: tuple[CameraLens, ...] = ()

    def __post_init__(self) -> None:
        v = np.asarray(self.values, dtype=float).reshape(-1)
        c = np.asarray(self.cov, dtype=float)
        cams = [ln.camera for ln in self.lenses]
        if len(set(cams)) != len(cams):
            raise InvalidInputError(f"one lens per camera, got {cams}")
        n = len(self.names)
        if v.shape != (n,) or c.shape != (n, n):
            raise InvalidInputError(f"a link vector has {n} values ({len(LINK_NAMES)} links"
                                    f"{' and the lenses' if self.lenses else ''}) and a "
                                    f"{n}x{n} covariance")
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "cov", c)
        object.__setattr__(self, "lenses", tuple(self.lenses))

    # -------------------------------------------------------------- constructors
    def with_values(self, values: ArrayLike, *, cov: ArrayLike | None = None) -> CellLinks:
        """The same links with other values (and covariance)."""
        return CellLinks(np.asarray(values, float), self.cov if cov is None else
                         np.asarray(cov, float), self.down_mirrored, self.up_mirrored,
                         dict(self.provenance), self.lenses)

    # -------------------------------------------------------------- the links
    @property
    def names(self) -> tuple[str, ...]:
        """Every entry of ``values``: :data:`LINK_NAMES`, then each lens's coefficients."""
        return LINK_NAMES + tuple(n for ln in self.lenses for n in ln.names)

    def _index(self, name: str) -> int:
        if name in _IDX:
            return _IDX[name]
        try:
            return self.names.index(name)
        except ValueError:
            raise InvalidInputError(f"no link {name!r}; one of {', '.join(self.names)}") from None

    def value(self, name: str) -> float:
        return float(self.values[self._index(name)])

    def sigma(self, name: str) -> float:
        i = self._index(name)
        return float(math.sqrt(max(self.cov[i, i], 0.0)))

    # -------------------------------------------------------------- the lenses
    def camera_lens(self, camera: str) -> CameraLens | None:
        """The lens of camera ``"down"`` or ``"up"`` (None: its links map raw pixels)."""
        return next((ln for ln in self.lenses if ln.camera == camera), None)

    def lens(self, camera: str, v: FloatArray | None = None) -> Lens | None:
        """The camera's fitted lens (at link vector ``v``; default the values)."""
        ln = self.camera_lens(camera)
        if ln is None:
            return None
        v = self.values if v is None else v
        i = self.names.index(ln.names[0])
        return ln.lens(v[i:i + len(ln.coeffs)])

    def ideal(self, camera: str, uv: ArrayLike, v: FloatArray | None = None) -> FloatArray:
        """Raw pixels of a camera as the ideal pixels its similarity maps ((N, 2) or (2,))."""
        a = np.asarray(uv, float)
        lens = self.lens(camera, v)
        if lens is None:
            return a
        return np.asarray(lens.undistort(a), float).reshape(a.shape)

    def downpixel_to_head(self, uv: ArrayLike, v: FloatArray | None = None) -> FloatArray:
        """Raw head camera pixels -> head frame (mm), through the lens (at ``v``)."""
        v = self.values if v is None else v
        return self.head_T_downpixel_of(v).apply(self.ideal("down", uv, v))

    def uppixel_to_stage(self, uv: ArrayLike, v: FloatArray | None = None) -> FloatArray:
        """Raw bottom camera pixels -> stage (mm), through the lens (at ``v``)."""
        v = self.values if v is None else v
        return self.stage_T_uppixel_of(v).apply(self.ideal("up", uv, v))

    def head_T_downpixel_of(self, v: FloatArray) -> Transform2D:
        return _similarity(v, 0, self.down_mirrored, "head", "downpixel")

    def stage_T_uppixel_of(self, v: FloatArray) -> Transform2D:
        return _similarity(v, 4, self.up_mirrored, "stage", "uppixel")

    @property
    def head_T_downpixel(self) -> Transform2D:
        """Head camera pixels -> head frame (mm)."""
        return self.head_T_downpixel_of(self.values)

    @property
    def stage_T_uppixel(self) -> Transform2D:
        """Bottom camera pixels -> stage (mm)."""
        return self.stage_T_uppixel_of(self.values)

    @property
    def nozzle_xy(self) -> FloatArray:
        """The θ axis in the head frame, mm."""
        return self.values[8:10].copy()

    @property
    def runout_xy(self) -> FloatArray:
        """The nozzle tip relative to the θ axis at θ = 0, mm."""
        return self.values[10:12].copy()

    def head_T_nozzle(self, theta_deg: float = 0.0) -> Transform2D:
        """The nozzle frame at θ (its origin the θ axis) in the head frame."""
        a = self.nozzle_xy
        return Transform2D.from_xytheta(float(a[0]), float(a[1]), theta_deg,
                                        target="head", source="nozzle")

    @property
    def nozzle_T_tip(self) -> Transform2D:
        """The nozzle tip in the nozzle frame (the runout)."""
        r = self.runout_xy
        return Transform2D.from_xytheta(float(r[0]), float(r[1]), 0.0, target="nozzle",
                                        source="tip")

    @staticmethod
    def stage_T_head(head_xy: ArrayLike) -> Transform2D:
        """The head frame when the head is at stage position ``head_xy``."""
        s = np.asarray(head_xy, float).reshape(2)
        return Transform2D.from_xytheta(float(s[0]), float(s[1]), 0.0, target="stage",
                                        source="head")

    def frame_graph(self, head_xy: ArrayLike | None = None, theta_deg: float = 0.0) -> FrameGraph:
        """The frame graph: the fixed links, and ``stage_T_head`` when a head position is given.

        The nozzle edge is the one at ``theta_deg``.
        """
        g = FrameGraph()
        p = self.provenance
        g.add(self.head_T_downpixel, provenance=p.get("head_T_downpixel", "calib cell"))
        g.add(self.stage_T_uppixel, provenance=p.get("stage_T_uppixel", "calib cell"))
        g.add(self.head_T_nozzle(theta_deg), provenance=p.get("head_T_nozzle", "calib cell"))
        g.add(self.nozzle_T_tip, provenance=p.get("nozzle_T_tip", "calib cell"))
        if head_xy is not None:
            g.add(self.stage_T_head(head_xy), provenance="head position (controller)")
        return g

    # -------------------------------------------------------------- summaries
    def sigmas(self) -> dict[str, float]:
        """1σ of every link value (theta in degrees; the lenses' coefficients too)."""
        out = {}
        for n in self.names:
            s = self.sigma(n)
            out[n] = math.degrees(s) if n.endswith("theta") else s
        return out

    def params(self) -> dict[str, float]:
        """Every link value (theta in degrees; the lenses' coefficients too), for people."""
        out = {}
        for n in self.names:
            v = self.value(n)
            out[n] = math.degrees(v) if n.endswith("theta") else v
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON form: values, 1σ, covariance, handedness, transforms, provenance, lenses."""
        sig = np.sqrt(np.maximum(np.diag(self.cov), 0.0))
        lenses = {}
        for ln in self.lenses:
            i = self.names.index(ln.names[0])
            sl = slice(i, i + len(ln.coeffs))
            lenses[ln.camera] = ln.to_dict(self.values[sl], sig[sl])
        return {
            "names": list(self.names),
            "values": self.values.tolist(),
            "cov": self.cov.tolist(),
            "params": self.params(),
            "sigma": self.sigmas(),
            "down_mirrored": self.down_mirrored,
            "up_mirrored": self.up_mirrored,
            "provenance": dict(self.provenance),
            "transforms": {
                "head_T_downpixel": self.head_T_downpixel.to_dict(),
                "stage_T_uppixel": self.stage_T_uppixel.to_dict(),
                "head_T_nozzle": self.head_T_nozzle().to_dict(),
                "nozzle_T_tip": self.nozzle_T_tip.to_dict(),
            },
            "lenses": lenses,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, where: str = "links") -> CellLinks:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        InvalidInputError
            Missing keys or names in another order (the message names ``where``).
        """
        try:
            lenses = []
            for cam, ld in (d.get("lenses") or {}).items():
                lenses.append(CameraLens.from_dict(cam, ld)[0])
            lenses.sort(key=lambda ln: list(CAMERAS).index(ln.camera))
            want = list(LINK_NAMES) + [n for ln in lenses for n in ln.names]
            if list(d["names"]) != want:
                raise InvalidInputError(f"{where}: link names {d['names']} are not {want}")
            return cls(np.asarray(d["values"], float), np.asarray(d["cov"], float),
                       bool(d["down_mirrored"]), bool(d["up_mirrored"]),
                       dict(d.get("provenance", {})), tuple(lenses))
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidInputError(f"{where}: malformed links ({exc!r})") from None
