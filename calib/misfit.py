"""No silent misfit: are a fit's residuals explained by the noise, and do they have a shape?

Two questions about the inlier residuals of a fitted map, asked after every solve:

1. **Size.** Each point's expected residual scatter is known independently of the
   fit: the stage's positioning repeatability (σ per axis) and the detection noise of
   the k frames averaged at that point (``scatter_px / √k`` times λ), plus the
   detector's static floor. ``s0 = √(Σ |rᵢ|²/σᵢ² / dof)`` is ~1 when the model is
   right; a value far above 1 (and significant for the χ² distribution) means the
   model does not describe the cell. :func:`expected_noise` builds the σᵢ from what
   the recording holds and says which assumption it made (:class:`NoiseModel`): the
   frames' scatter where a point has several frames, else the detection precision the
   marks' corners show; and the stage's repeatability as configured, or, when none is
   (a recorded folder, a real stage without ``tolerances.repeatability_mm``), that of a
   healthy stage (:data:`ASSUMED_REPEATABILITY_MM`). The stage part cannot come from
   the frames: the stage does not move between the frames of a point.
2. **Shape.** The residuals (in the image's axes) are regressed on smooth fields
   a model *beyond* the fitted one would add — radial and decentring distortion
   (what model ``lens`` adds), projective tilt (``projective``), aspect ratio and
   shear (``affine``) — each on top of an affine field; an F-test (which needs no
   noise level) says whether a group explains a significant, material part of the
   residuals. The message names the group and the model to use ("residuals grow
   with radius: lens distortion; use model lens").

Pure functions on numpy arrays; the solve step (:mod:`calib.solve`) turns a
finding into a failed acceptance check.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Structure", "MisfitReport", "NoiseModel", "check_misfit", "point_sigma",
           "backlash_split", "BACKLASH",
           "expected_noise", "corner_frame_sigma_px", "GROUPS", "DETECTOR_FLOOR_PX",
           "ASSUMED_REPEATABILITY_MM", "suggestion"]

FloatArray = NDArray[np.float64]

_LENS = ("lens_similarity", "lens", "lens_similarity_k3", "lens_k3",
         "lens_similarity_rational", "lens_rational")
_LENS_K3 = ("lens_similarity_k3", "lens_k3", "lens_similarity_rational", "lens_rational")
_LENS_TILT = ("lens", "lens_k3", "lens_rational")
#: Structure groups: name -> (what it suggests, the model that contains it, models that
#: already contain it (its test is skipped for them)). For a lens fit the suggestion is
#: the lens model that adds it (:func:`suggestion`).
GROUPS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "radial": ("residuals grow with radius: lens distortion", "lens", _LENS),
    "radial_k3": ("residuals grow with the sixth power of the radius: a lens beyond k1, k2 "
                  "(k3)", "lens_k3", _LENS_K3),
    "projective": ("residuals grow linearly across the image: a tilted camera",
                   "projective", ("projective", *_LENS_TILT)),
    "affine": ("residuals are linear in position: unequal pixel scales or shear",
               "affine", ("anisotropic", "affine", "projective", *_LENS_TILT)),
}

#: The structure no model explains: residuals that split by the direction each point was
#: approached from (the stage's backlash; :mod:`calib.approach`).
BACKLASH = "backlash"


def suggestion(better: str, fitted: str) -> str:
    """The model to suggest for a structure whose model is ``better`` in a fit of model
    ``fitted``: ``better`` itself, or for a lens fit the lens model that adds it (a plane
    model would lose the lens): tilt or shear -> the projective-base lens of the same
    order, ``k3`` -> the ``k3`` order on the same base."""
    if fitted not in _LENS or better not in ("projective", "affine", "lens_k3"):
        return better
    from calib.fit import get_model
    from calib.fit.models.lens import with_order

    model = get_model(fitted)
    if better == "lens_k3":
        return with_order(model, "k3").name  # type: ignore[arg-type]
    return with_order(get_model("lens"), model.order).name  # type: ignore[arg-type,attr-defined]

#: Significance of the χ² (size) and F (shape) tests, and the smallest share of the
#: residual sum of squares left by the reference fields (translation, rotation, scale
#: and, except for the affine group itself, the affine ones) that a shape must explain
#: to count (pure noise: ~m/2n).
P_LIMIT = 1e-4
MIN_EXPLAINED = 0.25
#: s0 above this is "far above what the noise explains".
RATIO_LIMIT = 2.0


@dataclass(frozen=True)
class Structure:
    """A spatial pattern found in the residuals."""

    group: str
    suggestion: str
    model: str
    f_stat: float
    p_value: float
    explained: float  # share of the residual sum of squares this group explains
    rms_mm: float  # RMS of the explained part

    def describe(self) -> str:
        what = (f"{self.suggestion} (explains {self.explained:.0%} of the residuals, "
                f"{self.rms_mm * 1000:.2f} µm rms; F-test p = {self.p_value:.1g})")
        if self.group == BACKLASH:
            return (f"{what}; approach every point from one side: motion.approach = "
                    "\"one_sided\" (calib session's default)")
        return f"{what}; use model {self.model}"


@dataclass(frozen=True)
class MisfitReport:
    """Outcome of :func:`check_misfit`.

    Attributes
    ----------
    ratio : float or None
        ``s0``: residual scatter over the scatter the noise explains (None when the
        noise is unknown).
    expected_rms_mm : float or None
        RMS residual the noise alone would give (per point, both axes).
    p_value : float or None
        Probability of a χ² this large under the noise model.
    structures : list of Structure
        Significant patterns, the most significant first.
    noise : NoiseModel or None
        What the expected residual is made of (which assumption the size test used);
        None when the caller passed bare σ.
    """

    ratio: float | None
    expected_rms_mm: float | None
    p_value: float | None
    dof: int
    rms_mm: float
    structures: list[Structure] = field(default_factory=list)
    noise: NoiseModel | None = None

    @property
    def too_large(self) -> bool:
        return (self.ratio is not None and self.ratio > RATIO_LIMIT
                and self.p_value is not None and self.p_value < P_LIMIT)

    @property
    def ok(self) -> bool:
        return not self.too_large and not self.structures

    @property
    def suggested_model(self) -> str | None:
        """The model the first structure a model explains asks for (backlash is no model's)."""
        return next((s.model for s in self.structures if s.model), None)

    def message(self) -> str:
        """One sentence for the acceptance check ('' when ok)."""
        if self.ok:
            return ""
        parts = []
        if self.too_large:
            basis = (self.noise.describe() if self.noise is not None
                     else "the stage repeatability and the scatter of the frames")
            parts.append(
                f"misfit: residual RMS {self.rms_mm * 1000:.2f} µm is {self.ratio:.1f}x what "
                f"the noise explains ({self.expected_rms_mm * 1000:.2f} µm from {basis})"
            )
        else:
            parts.append(f"misfit: the residuals (RMS {self.rms_mm * 1000:.2f} µm) have a "
                         "spatial structure")
        if self.structures:
            parts.append(self.structures[0].describe())
        elif self.too_large:
            setting = ("set tolerances.repeatability_mm to the stage's measured "
                       "repeatability if it is a larger one" if self.noise is not None
                       and self.noise.repeatability_source == "assumed"
                       else "check the stage repeatability setting")
            parts.append(f"no simple spatial pattern: {setting}; check mark detection and the "
                         "stage (lost steps, backlash)")
        return ": ".join(parts[:1]) + ("; " + "; ".join(parts[1:]) if parts[1:] else "")

    def to_dict(self) -> dict[str, object]:
        return {
            "ok": self.ok, "ratio": self.ratio, "expected_rms_mm": self.expected_rms_mm,
            "p_value": self.p_value, "dof": self.dof, "rms_mm": self.rms_mm,
            "structures": [
                {"group": s.group, "suggestion": s.suggestion, "model": s.model,
                 "f_stat": s.f_stat, "p_value": s.p_value, "explained": s.explained,
                 "rms_mm": s.rms_mm} for s in self.structures
            ],
            "noise": None if self.noise is None else self.noise.to_dict(),
            "message": self.message(),
        }


#: The detector's position-dependent error (px, 1σ per axis) that averaging frames does
#: not remove (sub-pixel phase, the mark's pose): 0.016 px measured on the simulated
#: camera with a perfect stage (camera_on_stage session: 0.22 µm rms at 10 µm/px).
DETECTOR_FLOOR_PX = 0.02


#: The stage repeatability (1σ per axis, mm) the size test assumes when none is configured:
#: a healthy stage's (1-2 µm) with a margin. The residuals are refused above ~2x the noise
#: (:data:`RATIO_LIMIT`), so a stage of up to ~4 µm passes and one whose points are off by
#: more than ~5 µm RMS per axis does not (~12 µm of backlash in shuffled order: the fit
#: absorbs a third of it; 30 µm give ~15 µm RMS); a stage known to be worse says so in
#: ``tolerances.repeatability_mm``.
ASSUMED_REPEATABILITY_MM = 0.0025

#: One frame's centre 1σ over the 1σ per coordinate of its corners about their best affine
#: square (2 degrees of freedom per mark): 0.47-0.53 measured on rendered marks (60-200 px,
#: read noise 2-8 DN), 0.61-0.75 on very noisy or blurred ones; the larger side is taken.
CENTRE_PER_CORNER = 0.6

#: One frame's centre 1σ (px) assumed when neither several frames nor corners are known.
DEFAULT_FRAME_PX = 0.01

#: Where the size test's stage repeatability came from (``NoiseModel.repeatability_source``)
#: -> how the message says it.
_REP_SOURCES = {
    "tolerances.repeatability_mm": "(tolerances.repeatability_mm)",
    "sim.faults.repeatability_mm": "(the simulator's, sim.faults.repeatability_mm)",
    "--repeatability-mm": "(--repeatability-mm)",
    "assumed": "assumed (a healthy stage's; none configured in tolerances.repeatability_mm)",
}


@dataclass(frozen=True)
class NoiseModel:
    """What the size test's expected residual is made of: the assumptions it used.

    Attributes
    ----------
    repeatability_mm : float
        Stage positioning repeatability, 1σ per axis.
    repeatability_source : str
        Where it came from: ``tolerances.repeatability_mm``, ``sim.faults.repeatability_mm``,
        ``--repeatability-mm`` or ``assumed`` (:data:`ASSUMED_REPEATABILITY_MM`).
    frame_px : float
        One frame's detection 1σ (px per axis), used at points without their own scatter.
    frame_source : str
        ``frame scatter`` (pooled over the points with several frames), ``mark corners``
        (:func:`corner_frame_sigma_px`) or ``default`` (:data:`DEFAULT_FRAME_PX`).
    floor_px : float
        The detector's static floor (:data:`DETECTOR_FLOOR_PX`).
    n_scatter, n_other : int
        Points with their own frame scatter (≥ 2 frames); the others.
    detection_rms_mm : float
        RMS over the points of the detection part alone (per axis, mm).
    """

    repeatability_mm: float
    repeatability_source: str
    frame_px: float
    frame_source: str
    floor_px: float
    n_scatter: int
    n_other: int
    detection_rms_mm: float

    @property
    def assumed(self) -> bool:
        """The stage's repeatability was assumed (none configured)."""
        return self.repeatability_source == "assumed"

    def describe(self) -> str:
        """The assumption in words (for the misfit message, the summary and the report)."""
        rep = _REP_SOURCES.get(self.repeatability_source, self.repeatability_source)
        det = []
        if self.n_scatter:
            det.append(f"the frames' own scatter at {self.n_scatter} point(s)")
        if self.n_other:
            how = {"frame scatter": "the frames' scatter, pooled",
                   "mark corners": "from the marks' corners"}.get(self.frame_source, "assumed")
            det.append(f"{self.frame_px:.2g} px per frame ({how}) at {self.n_other} point(s)")
        return (f"stage repeatability {self.repeatability_mm * 1000:.3g} µm {rep}, detection "
                f"{self.detection_rms_mm * 1000:.2g} µm: {'; '.join(det)}; plus the detector's "
                f"{self.floor_px:g} px floor")

    def to_dict(self) -> dict[str, object]:
        return {"repeatability_mm": self.repeatability_mm,
                "repeatability_source": self.repeatability_source, "assumed": self.assumed,
                "frame_px": self.frame_px, "frame_source": self.frame_source,
                "floor_px": self.floor_px, "n_scatter": self.n_scatter,
                "n_other": self.n_other, "detection_rms_mm": self.detection_rms_mm,
                "text": self.describe()}


def corner_frame_sigma_px(corners: ArrayLike, n_frames: ArrayLike,
                          undistort: Callable[[FloatArray], FloatArray] | None = None,
                          ) -> float | None:
    """One frame's centre 1σ (px per axis) from how square the marks' corners are.

    Each point's corners (the mean over its k frames) are fitted with the best affine
    image of a square; the residual (2 degrees of freedom per mark, pooled and scaled by
    k) is the corners' own noise, and :data:`CENTRE_PER_CORNER` of it that of the centre.
    Through a lens (``undistort``: raw px -> undistorted px) the corners are straightened
    first, so the lens's curvature over a mark is not taken for noise.

    Parameters
    ----------
    corners : array_like, shape (N, 4, 2)
        Corners in the detector's (cyclic) order, px; rows with NaN are left out.
    n_frames : array_like, shape (N,)
        Frames averaged into each row.
    undistort : callable, optional

    Returns
    -------
    float or None
        None when no row has four finite corners.
    """
    c = np.asarray(corners, dtype=float).reshape(-1, 4, 2)
    k = np.maximum(np.asarray(n_frames, dtype=float).reshape(-1), 1.0)
    ok = np.all(np.isfinite(c), axis=(1, 2))
    if not np.any(ok):
        return None
    c, k = c[ok], k[ok]
    if undistort is not None:
        c = np.asarray(undistort(c.reshape(-1, 2)), dtype=float).reshape(-1, 4, 2)
    sq = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    a = np.column_stack([sq, np.ones(4)])
    resid = np.eye(4) - a @ np.linalg.solve(a.T @ a, a.T)  # (I - hat), rank 1
    r = np.einsum("ij,njk->nik", resid, c)
    ssr = np.sum(r * r, axis=(1, 2))  # 2 degrees of freedom (8 coordinates, 6 parameters)
    corner_var = float(np.sum(k * ssr) / (2.0 * len(ssr)))
    return CENTRE_PER_CORNER * math.sqrt(corner_var)


def expected_noise(
    scatter_px: ArrayLike | None,
    n_frames: ArrayLike,
    scale_mm_per_px: float,
    repeatability_mm: float | None,
    *,
    repeatability_source: str = "tolerances.repeatability_mm",
    corners: ArrayLike | None = None,
    undistort: Callable[[FloatArray], FloatArray] | None = None,
    floor_px: float = DETECTOR_FLOOR_PX,
) -> tuple[FloatArray, NoiseModel]:
    """Expected 1σ residual per axis of each point (mm), from what the recording holds.

    ``σᵢ² = R² + λ² (detᵢ² + floor_px²)``. The detection part ``detᵢ`` is the point's own
    frame scatter over √kᵢ where it has several frames; elsewhere one frame's noise
    (over √kᵢ): the scatter pooled over the points that have several frames, else the
    marks' corners (:func:`corner_frame_sigma_px`), else :data:`DEFAULT_FRAME_PX`. The
    stage part ``R`` is ``repeatability_mm``; None (not configured) assumes a healthy
    stage, :data:`ASSUMED_REPEATABILITY_MM`: frame scatter does not contain the stage's
    repeatability (the stage did not move between the frames), and a test of the
    detection noise alone would refuse every real stage.

    Parameters
    ----------
    scatter_px : array_like, shape (N, 2), optional
        Per-axis frame-to-frame scatter of each point (NaN: unknown).
    n_frames : array_like, shape (N,)
    scale_mm_per_px : float
    repeatability_mm : float or None
    repeatability_source : str
        Where ``repeatability_mm`` came from (see :class:`NoiseModel`).
    corners : array_like, shape (N, 4, 2), optional
        Each point's mark corners (mean over its frames), raw px.
    undistort : callable, optional
        Raw px -> undistorted px (a lens fit's), applied to the corners.
    floor_px : float

    Returns
    -------
    sigma_mm : ndarray, shape (N,)
    noise : NoiseModel
    """
    k = np.maximum(np.asarray(n_frames, dtype=float).reshape(-1), 1.0)
    n = k.size
    if scatter_px is None:
        var = np.full(n, np.nan)
    else:
        s = np.asarray(scatter_px, dtype=float).reshape(n, -1)
        var = np.mean(s * s, axis=1)
    own = (k > 1) & np.isfinite(var)
    frame_px, frame_source = None, "default"
    if np.any(own):
        frame_px = math.sqrt(float(np.sum((k[own] - 1) * var[own]) / np.sum(k[own] - 1)))
        frame_source = "frame scatter"
    elif corners is not None:
        frame_px = corner_frame_sigma_px(corners, k, undistort)
        frame_source = "mark corners" if frame_px is not None else "default"
    if frame_px is None:
        frame_px = DEFAULT_FRAME_PX
    det = np.where(own, np.nan_to_num(var), frame_px**2) / k
    if repeatability_mm is None:
        rep, source = ASSUMED_REPEATABILITY_MM, "assumed"
    else:
        rep, source = float(repeatability_mm), repeatability_source
    lam2 = float(scale_mm_per_px) ** 2
    sigma = np.sqrt(rep**2 + lam2 * (det + floor_px**2))
    noise = NoiseModel(rep, source, float(frame_px), frame_source, float(floor_px),
                       int(np.sum(own)), int(n - np.sum(own)),
                       float(math.sqrt(lam2 * float(np.mean(det + floor_px**2))))
                       if n else math.nan)
    return sigma, noise


def point_sigma(
    scatter_px: ArrayLike | None,
    n_frames: ArrayLike,
    scale_mm_per_px: float,
    repeatability_mm: float | None,
    floor_px: float = DETECTOR_FLOOR_PX,
) -> FloatArray | None:
    """Expected 1σ residual per axis of each point (mm), or None when unknown.

    ``σᵢ² = repeatability² + λ² (mean(scatter_pxᵢ²) / kᵢ + floor_px²)``: the stage, the
    averaged centre of kᵢ frames, and the detector's static floor. Without a
    repeatability the stage part is unknown: None.
    """
    if repeatability_mm is None:
        return None
    k = np.maximum(np.asarray(n_frames, dtype=float).reshape(-1), 1.0)
    if scatter_px is None:
        det = np.zeros_like(k)
    else:
        s = np.asarray(scatter_px, dtype=float).reshape(k.size, -1)
        det = np.nan_to_num(np.mean(s * s, axis=1), nan=0.0) / k
    # k = 1: a single frame has no scatter; the detector's frame noise (~0.01 px) stands in
    det = np.where(k > 1, det, (0.01**2)) + floor_px**2
    return np.sqrt(repeatability_mm**2 + scale_mm_per_px**2 * det)


def _fields(uv: FloatArray, centre: FloatArray, half: float, group: str) -> FloatArray:
    """Displacement fields of a group in pixel axes, shape (2N, m)."""
    x = (uv[:, 0] - centre[0]) / half
    y = (uv[:, 1] - centre[1]) / half
    r2 = x * x + y * y
    z = np.zeros_like(x)
    if group == "radial":
        cols = [(x * r2, y * r2), (x * r2 * r2, y * r2 * r2),
                (2 * x * y, r2 + 2 * y * y), (r2 + 2 * x * x, 2 * x * y)]
    elif group == "radial_k3":
        cols = [(x * r2**3, y * r2**3)]
    elif group == "projective":
        cols = [(x * x, x * y), (x * y, y * y)]
    elif group == "affine":
        cols = [(x, z), (y, z), (z, x), (z, y)]
    else:  # base: translation, rotation, scale (what every model already has)
        cols = [(np.ones_like(x), z), (z, np.ones_like(x)), (x, y), (-y, x)]
    return np.column_stack([np.concatenate(c) for c in cols])


def _rss(a: FloatArray, r: FloatArray) -> float:
    coef, *_ = np.linalg.lstsq(a, r, rcond=None)
    e = r - a @ coef
    return float(e @ e)


def _f_test(ref: FloatArray, full: FloatArray, rv: FloatArray, m: int,
            dof1: int) -> tuple[float, float, float, float]:
    """``(rss0, rss1, F, p)``: do the ``m`` columns ``full`` adds to ``ref`` explain the
    residual vector ``rv`` (``dof1`` residual degrees of freedom of ``full``)?"""
    from scipy.special import fdtrc

    rss0, rss1 = _rss(ref, rv), _rss(full, rv)
    if rss1 <= 0:
        return rss0, rss1, math.inf, 0.0
    f_stat = ((rss0 - rss1) / m) / (rss1 / dof1)
    return rss0, rss1, f_stat, float(fdtrc(m, dof1, max(f_stat, 0.0)))


def check_misfit(
    uv: ArrayLike,
    residuals_mm: ArrayLike,
    linear_part: ArrayLike,
    *,
    model: str,
    n_params: int,
    sigma_mm: ArrayLike | None = None,
    image_size: tuple[int, int] | None = None,
    noise: NoiseModel | None = None,
    approach: ArrayLike | None = None,
) -> MisfitReport:
    """Test the inlier residuals of a fit for size and spatial structure.

    Parameters
    ----------
    uv : array_like, shape (N, 2)
        Pixel positions of the inliers.
    residuals_mm : array_like, shape (N, 2)
        Their residuals (target units, mm).
    linear_part : array_like, shape (2, 2)
        The map's linear part (mm/px), to express residuals in the image's axes.
    model : str
        The fitted model (structure groups it already contains are not tested).
    n_params : int
        Its number of parameters (for the degrees of freedom).
    sigma_mm : array_like, shape (N,), optional
        Expected 1σ per axis of each residual (:func:`expected_noise`,
        :func:`point_sigma`); None: the size test is skipped.
    image_size : (int, int), optional
        For the centre of the radial fields (default: the points' bounding box).
    noise : NoiseModel, optional
        What ``sigma_mm`` is made of (:func:`expected_noise`): kept in the report and
        said in its message.
    approach : array_like, shape (N, 2), optional
        The direction (+1, -1; 0 unknown) each point was approached from along the stage's
        x and y: residuals that split by it are named backlash (:func:`backlash_split`).
    """
    from scipy.special import gammaincc

    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    r = np.asarray(residuals_mm, dtype=float).reshape(-1, 2)
    n = uv.shape[0]
    dof = 2 * n - int(n_params)
    rms = float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) if n else math.nan
    ratio = expected = p_chi = None
    if sigma_mm is not None and dof > 0:
        s = np.asarray(sigma_mm, dtype=float).reshape(-1)
        chi2 = float(np.sum(np.sum(r * r, axis=1) / (s * s)))
        ratio = math.sqrt(chi2 / dof)
        expected = float(np.sqrt(np.mean(2 * s * s)))
        p_chi = float(gammaincc(dof / 2.0, chi2 / 2.0))
    structures: list[Structure] = []
    a = np.asarray(linear_part, dtype=float).reshape(2, 2)
    if n >= 8 and abs(np.linalg.det(a)) > 0:
        rp = np.linalg.solve(a, r.T).T  # residuals as pixel displacements
        rv = np.concatenate([rp[:, 0], rp[:, 1]])
        if image_size is not None:
            centre = np.array([(image_size[0] - 1) / 2.0, (image_size[1] - 1) / 2.0])
            half = max(image_size) / 2.0
        else:
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            centre, half = (lo + hi) / 2.0, max(float(np.max(hi - lo)) / 2.0, 1.0)
        base = _fields(uv, centre, half, "base")
        aff = np.column_stack([base, _fields(uv, centre, half, "affine")])
        total = float(rv @ rv)
        radial = np.column_stack([aff, _fields(uv, centre, half, "radial")])
        for group, (words, better, contained) in GROUPS.items():
            if model in contained:
                continue
            # the fields of the models below it: the k3 term on top of k1, k2, p1, p2
            ref = base if group == "affine" else radial if group == "radial_k3" else aff
            g = _fields(uv, centre, half, group)
            full = np.column_stack([ref, g])
            m = g.shape[1]
            dof1 = 2 * n - max(int(n_params), 0) - m
            if dof1 <= 0 or total <= 0:
                continue
            rss0, rss1, f_stat, p = _f_test(ref, full, rv, m, dof1)
            explained = (rss0 - rss1) / total
            # material: a large share of what the reference fields leave unexplained
            if p < P_LIMIT and (rss0 - rss1) >= MIN_EXPLAINED * rss0:
                lam = math.sqrt(abs(np.linalg.det(a)))
                structures.append(Structure(
                    group, words, suggestion(better, model), float(f_stat), p, float(explained),
                    float(math.sqrt(max(rss0 - rss1, 0.0) / n)) * lam,
                ))
    if approach is not None:
        split = backlash_split(r, approach, n_params=int(n_params))
        if split is not None:
            structures.append(split)
    structures.sort(key=lambda s: (s.p_value, -s.explained))
    return MisfitReport(ratio, expected, p_chi, dof, rms, structures,
                        noise if sigma_mm is not None else None)


def backlash_split(residuals_mm: ArrayLike, approach: ArrayLike, *, uv: ArrayLike | None = None,
                   n_params: int = 0) -> Structure | None:
    """Residuals that split by the direction each point was approached from: backlash.

    Each axis's residuals (stage frame, mm) are regressed on its approach sign (+1 / -1,
    0 = unknown) beside a constant, and with ``uv`` (the points' pixels) beside an affine
    field of them too, refitted jointly (a robust fit's residuals are not orthogonal to its
    map: in shuffled order the signs correlate with position and the fit absorbed part of
    the split); an F-test (no noise level needed) says whether the split is significant
    and material, as for the spatial groups. A stage with backlash
    ``b`` visited in shuffled order records each position ``±b/2`` off; the fit absorbs part
    of that, so the split seen in the residuals (the structure's ``rms_mm``, and the
    per-axis difference between the two directions in its text) is a lower bound of ``b``.

    Returns
    -------
    Structure or None
        ``group = "backlash"`` (no model: the advice is the one-sided approach).
    """

    r = np.asarray(residuals_mm, dtype=float).reshape(-1, 2)
    s = np.asarray(approach, dtype=float).reshape(-1, 2)
    n = r.shape[0]
    if n < 8 or s.shape[0] != n:
        return None
    rv = np.concatenate([r[:, 0], r[:, 1]])
    z, one = np.zeros(n), np.ones(n)
    cols = [one]
    if uv is not None:
        q = np.asarray(uv, dtype=float).reshape(-1, 2)
        q = (q - q.mean(axis=0)) / max(float(np.ptp(q)), 1.0)
        cols += [q[:, 0], q[:, 1]]
    ref = np.column_stack([np.concatenate([c, z]) for c in cols]
                          + [np.concatenate([z, c]) for c in cols])
    g = np.column_stack([np.concatenate([s[:, 0], z]), np.concatenate([z, s[:, 1]])])
    full = np.column_stack([ref, g])
    m = int(np.linalg.matrix_rank(full)) - int(np.linalg.matrix_rank(ref))
    total = float(rv @ rv)
    dof1 = 2 * n - max(int(n_params), 0) - m
    if m <= 0 or dof1 <= 0 or total <= 0:
        return None  # every point approached the same way (or nothing to split)
    rss0, rss1, f_stat, p = _f_test(ref, full, rv, m, dof1)
    if not (p < P_LIMIT and (rss0 - rss1) >= MIN_EXPLAINED * rss0):
        return None
    coef, *_ = np.linalg.lstsq(full, rv, rcond=None)
    split = [f"{abs(float(coef[-2 + k])) * 2000:.0f} µm in {axis}" for k, axis in enumerate("xy")
             if np.any(s[:, k] > 0) and np.any(s[:, k] < 0)]
    words = ("residuals split by the direction each point was approached from ("
             f"{', '.join(split) or 'the two directions'} apart): backlash")
    return Structure(BACKLASH, words, "", float(f_stat), p, float((rss0 - rss1) / total),
                     float(math.sqrt(max(rss0 - rss1, 0.0) / n)))
