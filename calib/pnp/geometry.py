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

**Keystones.** A camera mounted a few tenths of a degree off square to the plane sees
it through a homography, not a similarity: over the whole field its two perspective
terms (the keystone) move points by up to half a pixel, more than the noise. A camera
whose fit chose a keystone model (``keystone``, ``lens_keystone``: see
:func:`calib.pnp.solve.fit_camera`) has a :class:`CameraKeystone`: its ideal pixel ``q``
is rectified to ``k(q) = c + (q - c) / (1 + g·(q - c))`` (``c`` the image centre, ``g`` =
``keystone_u, keystone_v`` in 1/px) before the similarity. ``k`` keeps the centre and the
map's derivative there, so the link's similarity is the camera's map at the image
centre, tilted or not (what a similarity-only consumer, OpenPnP, should take:
:meth:`CellLinks.keystone_loss_mm` is what it loses). The two terms follow the link
vector's 12 links with the camera's lens coefficients (per camera: keystone first), with
their covariance: ``down.keystone_u``, ``down.keystone_v``, ``down.k1``, ..., ``up....``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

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
    "CameraKeystone",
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


@dataclass(frozen=True)
class CameraKeystone:
    """A camera's keystone as the link vector holds it (its two terms follow it there).

    Attributes
    ----------
    camera : {"down", "up"}
    centre_px : (float, float)
        The keystone's centre, the image centre ``((W-1)/2, (H-1)/2)`` (ideal px).
    """

    camera: str
    centre_px: tuple[float, float]

    def __post_init__(self) -> None:
        if self.camera not in CAMERAS:
            raise InvalidInputError(f"a keystone belongs to camera 'down' or 'up', not "
                                    f"{self.camera!r}")
        c = tuple(float(v) for v in np.asarray(self.centre_px, float).reshape(2))
        object.__setattr__(self, "centre_px", c)

    #: The terms' names (1/px), as the fit models name them.
    TERMS: ClassVar[tuple[str, str]] = ("keystone_u", "keystone_v")

    @property
    def names(self) -> tuple[str, ...]:
        """Its entries of the link vector (``up.keystone_u``, ``up.keystone_v``)."""
        return tuple(f"{self.camera}.{t}" for t in self.TERMS)

    def rectify(self, g: ArrayLike, uv: ArrayLike) -> FloatArray:
        """Ideal pixels (N, 2) -> the rectified pixels the similarity maps."""
        from calib.fit.models.lens import keystone_apply

        return keystone_apply(np.asarray(g, float).reshape(2), np.array(self.centre_px),
                              np.atleast_2d(np.asarray(uv, float)))

    def to_dict(self, g: ArrayLike, sigma: ArrayLike) -> dict[str, Any]:
        """JSON form: the centre, the two terms (1/px) and their 1σ."""
        g, sg = np.asarray(g, float), np.asarray(sigma, float)
        return {"centre_px": list(self.centre_px),
                **{t: float(v) for t, v in zip(self.TERMS, g, strict=True)},
                "sigma": {t: float(v) for t, v in zip(self.TERMS, sg, strict=True)}}

    @classmethod
    def from_dict(cls, camera: str, d: Mapping[str, Any]) -> tuple[CameraKeystone, FloatArray]:
        """Inverse of :meth:`to_dict`: (the keystone, its terms' values)."""
        return (cls(camera, tuple(float(v) for v in d["centre_px"])),  # type: ignore[arg-type]
                np.array([float(d[t]) for t in cls.TERMS]))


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


def jacobian_steps(values: FloatArray, names: tuple[str, ...] | None = None) -> FloatArray:
    """Finite-difference steps suited to each link (mm, rad, mm/px; a lens coefficient
    after the links: 1e-6; a keystone term, named in ``names``: 1e-8 /px)."""
    steps = np.full(len(values), 1e-4)
    steps[len(LINK_NAMES):] = 1e-6
    for i, n in enumerate(names or ()):
        if ".keystone_" in n:
            steps[i] = 1e-8
    steps[[_IDX["down.theta"], _IDX["up.theta"]]] = 1e-5
    steps[[_IDX["down.scale"], _IDX["up.scale"]]] = 1e-5 * max(abs(values[3]), abs(values[7]))
    return steps


def _names_of(lenses: Any, keystones: Any) -> tuple[str, ...]:
    """The link vector's names with these lenses and keystones (per camera: keystone, lens)."""
    out = LINK_NAMES
    for cam in CAMERAS:
        ks = next((k for k in keystones if k.camera == cam), None)
        ln = next((x for x in lenses if x.camera == cam), None)
        out += (ks.names if ks else ()) + (ln.names if ln else ())
    return out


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
    keystones : tuple of CameraKeystone
        The cameras whose map has a keystone (a tilted camera); its two terms follow
        the links, before the camera's lens coefficients.
    """

    values: FloatArray
    cov: FloatArray
    down_mirrored: bool = True
    up_mirrored: bool = False
    provenance: Mapping[str, str] = field(default_factory=dict)
    lenses: tuple[CameraLens, ...] = ()
    keystones: tuple[CameraKeystone, ...] = ()

    def __post_init__(self) -> None:
        v = np.asarray(self.values, dtype=float).reshape(-1)
        c = np.asarray(self.cov, dtype=float)
        for what, parts in (("lens", self.lenses), ("keystone", self.keystones)):
            cams = [x.camera for x in parts]
            if len(set(cams)) != len(cams):
                raise InvalidInputError(f"one {what} per camera, got {cams}")
        n = len(self.names)
        if v.shape != (n,) or c.shape != (n, n):
            extra = " and the cameras' keystones and lenses" if (
                self.lenses or self.keystones) else ""
            raise InvalidInputError(f"a link vector has {n} values ({len(LINK_NAMES)} links"
                                    f"{extra}) and a {n}x{n} covariance")
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "cov", c)
        object.__setattr__(self, "lenses", tuple(self.lenses))
        object.__setattr__(self, "keystones", tuple(self.keystones))

    # -------------------------------------------------------------- constructors
    def with_values(self, values: ArrayLike, *, cov: ArrayLike | None = None) -> CellLinks:
        """The same links with other values (and covariance)."""
        return CellLinks(np.asarray(values, float), self.cov if cov is None else
                         np.asarray(cov, float), self.down_mirrored, self.up_mirrored,
                         dict(self.provenance), self.lenses, self.keystones)

    # -------------------------------------------------------------- the links
    @property
    def names(self) -> tuple[str, ...]:
        """Every entry of ``values``: :data:`LINK_NAMES`, then per camera (``down``, then
        ``up``) its keystone's two terms and its lens's coefficients."""
        return _names_of(self.lenses, self.keystones)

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

    def camera_keystone(self, camera: str) -> CameraKeystone | None:
        """The keystone of camera ``"down"`` or ``"up"`` (None: its map has none)."""
        return next((k for k in self.keystones if k.camera == camera), None)

    def keystone(self, camera: str, v: FloatArray | None = None
                 ) -> tuple[FloatArray, FloatArray] | None:
        """(centre px (2,), terms g (2,) in 1/px) of the camera's keystone (at ``v``), or None."""
        ks = self.camera_keystone(camera)
        if ks is None:
            return None
        v = self.values if v is None else v
        i = self.names.index(ks.names[0])
        return np.array(ks.centre_px), np.asarray(v[i:i + 2], float).copy()

    def maps_raw(self, camera: str) -> bool:
        """True when the camera's similarity maps its raw pixels (no lens, no keystone)."""
        return self.camera_lens(camera) is None and self.camera_keystone(camera) is None

    def ideal(self, camera: str, uv: ArrayLike, v: FloatArray | None = None) -> FloatArray:
        """Raw pixels of a camera as the pixels its similarity maps ((N, 2) or (2,)):
        undistorted through its lens, then rectified by its keystone."""
        a = np.asarray(uv, float)
        lens = self.lens(camera, v)
        out = a if lens is None else np.asarray(lens.undistort(a), float).reshape(a.shape)
        ks = self.camera_keystone(camera)
        if ks is None:
            return out
        g = self.keystone(camera, v)[1]  # type: ignore[index]
        return ks.rectify(g, out.reshape(-1, 2)).reshape(a.shape)

    def keystone_loss_mm(self, camera: str, size_wh: tuple[int, int], *,
                         radius_px: float | None = None) -> float:
        """What the camera's similarity alone (its map at the image centre) is off by
        against its whole map, at worst over the image (or within ``radius_px`` of its
        centre), mm: the loss of a consumer that takes similarities only (OpenPnP).
        0 without a keystone."""
        got = self.keystone(camera)
        if got is None:
            return 0.0
        c, g = got
        w, h = (int(x) for x in size_wh)
        u, vv = np.meshgrid(np.linspace(-0.5, w - 0.5, 41), np.linspace(-0.5, h - 0.5, 31))
        q = np.column_stack([u.ravel(), vv.ravel()])
        if radius_px is not None:
            q = q[np.hypot(*(q - c).T) <= radius_px]
            if not len(q):
                return 0.0
        ks = self.camera_keystone(camera)
        scale = self.values[3] if camera == "down" else self.values[7]
        d = np.linalg.norm(ks.rectify(g, q) - q, axis=1)  # type: ignore[union-attr]
        return float(d.max() * abs(scale))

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
        keystones = {}
        for ks in self.keystones:
            i = self.names.index(ks.names[0])
            keystones[ks.camera] = ks.to_dict(self.values[i:i + 2], sig[i:i + 2])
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
            "keystones": keystones,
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
            keystones = [CameraKeystone.from_dict(cam, kd)[0]
                         for cam, kd in (d.get("keystones") or {}).items()]
            keystones.sort(key=lambda k: list(CAMERAS).index(k.camera))
            want = list(_names_of(lenses, keystones))
            if list(d["names"]) != want:
                raise InvalidInputError(f"{where}: link names {d['names']} are not {want}")
            return cls(np.asarray(d["values"], float), np.asarray(d["cov"], float),
                       bool(d["down_mirrored"]), bool(d["up_mirrored"]),
                       dict(d.get("provenance", {})), tuple(lenses), tuple(keystones))
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidInputError(f"{where}: malformed links ({exc!r})") from None
