"""Lens distortion from the stage's own motion: map error of pixel_to_stage against the truth.

Run: ``python bench/bench_lens.py [--seeds 5] [--grid 10] [--quick] [--k3]``

For each lens (barrel and pincushion, |k1| up to 0.1 at f ≈ the image width, with
tangential terms, mirrored and not; one without distortion) and each seed, a
recording is rendered through the lens: a ``grid × grid`` pattern of mark positions
over 85 % of the 1280×1024 image, one frame per point (blur 1.2 px, read noise
2 DN), stage positions with 1 µm (1σ per axis) repeatability as the simulated
cell's. Then, on the same detections:

``ours``
    the pipeline: plain detection, the model comparison with the lens models
    (``auto``), then — when a lens model was chosen — the marks re-measured
    through the fitted lens (``calib.detect.refine_detection``) and refitted, then
    the shape term (``calib.fit.shape.refine_with_shape``: the lens fit refined
    jointly with the re-measured marks' four corners).
``centres``
    the same pipeline without the shape term (the fit of the mark centres only).
``reference``
    given the true lens: the mark measured through it (``detect(..., lens=true)``),
    its centre undistorted with it, then the closed-form similarity.
``today``
    what the project did before the lens model: ``auto`` over the six plane models.

Columns: the map error of ``pixel_to_stage`` over the whole image (a 33×27 grid
to the image edges) against the true map, RMS and max in µm, medians over the
seeds; ``ratio`` = ours / reference (RMS), median over the seeds (``c.ratio``: the
same for ``centres``); ``pp``: in how many seeds the shape term fitted the principal
point (it does when the corners determine it). Then the fit time of the lens model
for 100 points (median of 30), of the shape term, and of the whole comparison, and
the session time with the denser pattern (``bench/bench_session.py`` measures the session itself).

The second table: lenses with a ``k3`` term (the issue's k1 = -0.12, k2 = 0.03, |k3|
0.01–0.05), principal points 20 px off the image centre, mirrored and not, a
tangential-dominant lens and sparse patterns. ``ours`` is the pipeline as the session
runs it (the ``k2`` and ``k3`` lens models in the comparison; in every re-measurement
round the shape term in the order the joint BIC picks); ``k2`` the same with the ``k2``
order only (the project before the ``k3`` models). ``corner max``: the largest error
beyond 90 % of the half diagonal (the far corners, where no mark is); ``σ/err``: the
RMS over the seeds of the predicted 1σ there over the RMS of the true error there
(``ours``: ``predict_sigma``, the model term beyond the marks' reach included; ``k2``:
its covariance alone, what it predicted before); ≥ 0.7 is the issue's target.
Run only it with ``--k3`` (``--quick``: 3 seeds).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from calib.fit import compare_models, fit  # noqa: E402
from calib.fit.compare import default_models  # noqa: E402
from calib.fit.models.lens import (  # noqa: E402
    AUTO_ORDERS,
    COMPARED_ORDERS,
    lens_candidates,
    lens_model,
    lens_parts,
)
from calib.fit.shape import TEMPLATE, refine_with_shape  # noqa: E402
from calib.lens import Lens  # noqa: E402
from calib.transform import Transform2D  # noqa: E402

SIZE = (1280, 1024)
MARK_PX = 100.0  # side of the mark in the image (1 mm at 10 µm/px)
SCALE = 0.01  # mm/px
REPEATABILITY = 0.001  # mm, 1σ per axis


@dataclass(frozen=True)
class Case:
    name: str
    lens: Lens
    mirrored: bool


CASES = [
    Case("none", Lens.nominal(SIZE), True),
    Case("barrel mild", Lens.nominal(SIZE, k1=-0.03, p1=2e-4, p2=-1e-4), True),
    Case("barrel (issue)", Lens.nominal(SIZE, f=1200.0, k1=-0.08, k2=0.02, p1=4e-4,
                                        p2=-3e-4), True),
    Case("barrel strong", Lens.nominal(SIZE, k1=-0.1, k2=0.01, p1=-5e-4, p2=5e-4), False),
    Case("pincushion", Lens.nominal(SIZE, k1=0.1, k2=-0.02, p1=3e-4, p2=4e-4), True),
    Case("pincushion mild", Lens.nominal(SIZE, f=1300.0, k1=0.05, p2=-3e-4), False),
    Case("barrel, pp off 15 px", Lens.nominal(SIZE, k1=-0.08, k2=0.02, p1=4e-4, p2=-3e-4,
                                              cx=654.5, cy=501.5), True),
]


def plane(mirrored: bool) -> Transform2D:
    return Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="undistorted",
                                    scale=SCALE, mirrored=mirrored)


def grid_centres(n: int, fill: float = 0.85) -> np.ndarray:
    w, h = SIZE
    cu, cv = (w - 1) / 2, (h - 1) / 2
    u, v = np.meshgrid(np.linspace(cu - fill * w / 2, cu + fill * w / 2, n),
                       np.linspace(cv - fill * h / 2, cv + fill * h / 2, n))
    return np.column_stack([u.ravel(), v.ravel()])


def render(case: Case, ideal_centre: np.ndarray, seed: int) -> np.ndarray:
    """One frame with the mark centred at an ideal pixel, rendered through the lens."""
    from calib.render import MarkSpec, homography_from_pose, render_marks

    h = homography_from_pose(ideal_centre, MARK_PX / 10.0, 0.7, mirrored=False)
    spec = MarkSpec("tag36h11", 0, 10.0, h)
    kw = dict(blur_sigma=1.2, noise_sigma=2.0, supersample=2, seed=seed)
    if case.lens.is_identity:
        return render_marks(SIZE, [spec], **kw).image
    return render_marks(SIZE, [spec], lens=case.lens, **kw).image


def pipeline(images: list[np.ndarray], dets: list, xy: np.ndarray,
             orders: tuple[str, ...] = AUTO_ORDERS) -> tuple[object, object, object, float]:
    """The session's fit of a recording: the model comparison (the lens models of
    ``orders`` that it compares among the candidates), then while a lens model is chosen the marks
    re-measured through the fitted lens (twice) and fitted again, the shape term in every
    re-measurement round (in the order the joint BIC picks among ``orders``).

    Returns (the comparison's recommendation of the last round without the shape term,
    the final result, the last comparison, the first comparison's time in s).
    """
    from calib.detect import refine_detection

    uv = np.array([d.center for d in dets])
    compared = tuple(o for o in orders if o in COMPARED_ORDERS)
    models = [*default_models(len(uv), False, None), *lens_candidates(SIZE, orders=compared)]
    t0 = time.perf_counter()
    cmp = compare_models(uv, xy, models, same_units=False, ransac=0.05)
    t_cmp = time.perf_counter() - t0
    res = shaped = cmp.results[cmp.recommended]
    for _ in range(2):
        parts = lens_parts(shaped)
        if parts is None:
            break
        again = [refine_detection(img, d, lens=parts[0])
                 for img, d in zip(images, dets, strict=True)]
        uv = np.array([d.center for d in again])
        corners = np.array([d.corners for d in again])
        cmp = compare_models(uv, xy, models, same_units=False, ransac=0.05)
        res = cmp.results[cmp.recommended]
        shaped = refine_with_shape(res, corners, orders=orders if len(orders) > 1 else None)
    return res, shaped, cmp, t_cmp


def record(case: Case, seed: int, n: int, fill: float = 0.85
           ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], list]:
    """(ideal mark centres, reported stage xy, rendered frames, plain detections)."""
    from calib.detect import detect_one

    rng = np.random.default_rng(seed)
    truth_plane = plane(case.mirrored)
    # the mark positions are ideal pixels of the grid (where the stage puts them)
    ideal = grid_centres(n, fill) + rng.uniform(-3, 3, (n * n, 2))
    xy_true = truth_plane.apply(ideal)
    xy = xy_true + rng.normal(0, REPEATABILITY, xy_true.shape)  # what the stage reports
    images = [render(case, c, seed * 10_000 + i) for i, c in enumerate(ideal)]
    dets = [detect_one(img, family="tag36h11", tag_id=0) for img in images]
    return ideal, xy, images, dets


def reference(case: Case, images: list[np.ndarray], xy: np.ndarray) -> object:
    """Given the true lens: the mark measured through it, undistorted, a similarity."""
    from calib.detect import detect_one

    ref_dets = [detect_one(img, family="tag36h11", tag_id=0,
                           lens=None if case.lens.is_identity else case.lens)
                for img in images]
    return fit(case.lens.undistort(np.array([d.center for d in ref_dets])), xy, "similarity")


def whole_image() -> np.ndarray:
    wu, wv = np.meshgrid(np.linspace(0, SIZE[0] - 1, 33), np.linspace(0, SIZE[1] - 1, 27))
    return np.column_stack([wu.ravel(), wv.ravel()])


WHOLE = whole_image()
#: The far corners: beyond 90 % of the half diagonal from the image centre.
FAR = np.hypot(WHOLE[:, 0] - (SIZE[0] - 1) / 2,
               WHOLE[:, 1] - (SIZE[1] - 1) / 2) > 0.9 * 0.5 * math.hypot(*SIZE)


def measure(case: Case, seed: int, n: int) -> dict[str, object]:
    _, xy, images, dets = record(case, seed, n)
    whole = WHOLE
    truth_whole = plane(case.mirrored).apply(case.lens.undistort(whole))

    def err(pred: np.ndarray) -> tuple[float, float]:
        e = np.hypot(*(pred - truth_whole).T) * 1000.0
        return float(np.sqrt(np.mean(e * e))), float(e.max())

    uv = np.array([d.center for d in dets])
    # today: auto over the plane models
    today = compare_models(uv, xy, same_units=False, ransac=0.05)
    t_res = today.results[today.recommended]
    # ours: auto with the lens models, then the marks re-measured through the fitted lens
    res, shaped, ours, t_cmp = pipeline(images, dets, xy)
    t_shape = 0.0
    if lens_parts(res) is not None:  # the shape term alone, timed
        from calib.detect import refine_detection

        again = [refine_detection(img, d, lens=lens_parts(res)[0])
                 for img, d in zip(images, dets, strict=True)]
        t0 = time.perf_counter()
        refine_with_shape(res, np.array([d.corners for d in again]), orders=AUTO_ORDERS)
        t_shape = time.perf_counter() - t0
    ref = reference(case, images, xy)
    return {
        "ours": err(shaped.predict(whole)), "centres": err(res.predict(whole)),
        "model": shaped.model, "shape_s": t_shape if shaped.shape else None,
        "corner_px": shaped.shape["corner_sigma_px"] if shaped.shape else None,
        "pp_fitted": bool(shaped.shape and shaped.shape["principal_point_fitted"]),
        "ref": err(ref.predict(case.lens.undistort(whole))),
        "today": err(t_res.predict(whole)), "today_model": today.recommended,
        "compare_s": t_cmp, "rejected": int(res.n_rejected),
    }


@dataclass(frozen=True)
class K3Case:
    name: str
    lens: Lens
    mirrored: bool
    n: int = 10  # marks per side
    fill: float = 0.85  # of the image they span


def _k3(k3: float, **kw: float) -> Lens:
    return Lens.nominal(SIZE, k1=-0.12, k2=0.03, k3=k3, p1=2e-4, p2=-1e-4, **kw)


K3_CASES = [
    K3Case("k3 +0.05", _k3(0.05), True),
    K3Case("k3 -0.05, pp +20 x", _k3(-0.05, cx=659.5), False),
    K3Case("k3 +0.03, pp +20 y", _k3(0.03, cy=531.5), True),
    K3Case("k3 -0.03, pp -20 xy", _k3(-0.03, cx=619.5, cy=491.5), False),
    K3Case("k3 +0.01, pp +20 xy", _k3(0.01, cx=659.5, cy=531.5), True),
    K3Case("k3 0, pp +20 x", _k3(0.0, cx=659.5), False),
    K3Case("tangential-dominant", Lens.nominal(SIZE, k1=-0.02, k2=0.005, k3=0.02, p1=2e-3,
                                               p2=-1.5e-3), True),
    K3Case("k3 +0.05 sparse 6x6/60%", _k3(0.05, cx=659.5), True, 6, 0.6),
    K3Case("k3 -0.03 sparse 5x5/70%", _k3(-0.03), False, 5, 0.7),
]


def measure_k3(case: K3Case, seed: int) -> dict[str, object]:
    """Ours and the k2 order alone on one recording, against the truth and the reference."""
    _, xy, images, dets = record(case, seed, case.n, case.fill)  # type: ignore[arg-type]
    truth = plane(case.mirrored).apply(case.lens.undistort(WHOLE))

    def scores(pred: np.ndarray, sigma: np.ndarray | None = None) -> dict[str, float]:
        e = np.hypot(*(pred - truth).T) * 1000.0
        out = {"rms": float(np.sqrt(np.mean(e * e))), "corner_max": float(e[FAR].max()),
               "far_e2": float(np.mean(e[FAR] ** 2))}
        if sigma is not None:
            out["far_s2"] = float(np.mean((sigma[FAR] * 1000.0) ** 2))
        return out

    _, ours, _, _ = pipeline(images, dets, xy)
    _, k2, _, _ = pipeline(images, dets, xy, orders=("k2",))
    ref = reference(case, images, xy)  # type: ignore[arg-type]
    return {"ours": scores(ours.predict(WHOLE), ours.predict_sigma(WHOLE)),
            "k2": scores(k2.predict(WHOLE), k2.predict_sigma_parts(WHOLE)[0]),
            "ref": scores(ref.predict(case.lens.undistort(WHOLE))),
            "model": ours.model, "k2_model": k2.model,
            "extrapolated": bool(ours.extrapolated(WHOLE)[FAR].all())}


def k3_table(seeds: int) -> None:
    print()
    print("lenses with k3 and off-centre principal points: medians over "
          f"{seeds} seeds [spread: min-max of ours' RMS]; corner = beyond 90 % of the half "
          "diagonal; σ/err = RMS predicted 1σ / RMS true error there (pooled over the seeds)")
    head = (f"{'lens':<26}{'mir':>4}{'marks':>10}{'disp px':>8} | {'ours rms':>8}{'corner':>8} "
            f"{'σ/err':>6} {'model':<23}| {'k2 rms':>7}{'corner':>8}{'σ/err':>6} | "
            f"{'ref rms':>8}{'corner':>8}")
    print(head)
    print("-" * len(head))
    for case in K3_CASES:
        rows = [measure_k3(case, s) for s in range(seeds)]

        def med(who: str, key: str, rows: list = rows) -> float:
            return statistics.median(r[who][key] for r in rows)

        def ratio(who: str, rows: list = rows) -> float:
            return math.sqrt(sum(r[who]["far_s2"] for r in rows)
                             / sum(r[who]["far_e2"] for r in rows))

        models = Counter(str(r["model"]) for r in rows).most_common(1)[0]
        rms = [r["ours"]["rms"] for r in rows]
        print(f"{case.name:<26}{'y' if case.mirrored else 'n':>4}"
              f"{f'{case.n}x{case.n}/{case.fill:.0%}':>10}"
              f"{case.lens.displacement_px(SIZE):>8.1f} | {med('ours', 'rms'):>8.2f}"
              f"{med('ours', 'corner_max'):>8.2f} {ratio('ours'):>6.2f} "
              f"{models[0]:<19}{models[1]:>2}/{seeds} | {med('k2', 'rms'):>7.2f}"
              f"{med('k2', 'corner_max'):>8.2f}{ratio('k2'):>6.2f} | {med('ref', 'rms'):>8.2f}"
              f"{med('ref', 'corner_max'):>8.2f}  [{min(rms):.2f}-{max(rms):.2f}]"
              + ("" if all(r["extrapolated"] for r in rows) else "  (corners not all "
                 "flagged extrapolated)"), flush=True)


def fit_timing(repeats: int = 30) -> list[float]:
    """Median seconds: lens_similarity and lens fits of 100 points, the shape term of
    each, the comparison (with the k2 and k3 lens models), the shape term choosing the
    order of lens_similarity (k2, k3), and the comparison with the k2 lens models only."""
    case = CASES[2]
    rng = np.random.default_rng(0)
    uv = grid_centres(10) + rng.normal(0, 0.01, (100, 2))
    ideal = case.lens.undistort(uv)
    xy = plane(True).apply(ideal) + rng.normal(0, REPEATABILITY, (100, 2))
    corners = case.lens.distort((ideal[:, None, :] + MARK_PX * TEMPLATE[None]).reshape(-1, 2))
    corners = corners.reshape(100, 4, 2) + rng.normal(0, 0.015, (100, 4, 2))
    out, fits = [], []
    for spec in (lens_model(SIZE, base="similarity"), lens_model(SIZE)):
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            r = fit(uv, xy, spec)
            ts.append(time.perf_counter() - t0)
        out.append(statistics.median(ts))
        fits.append(r)
    for r in fits:
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            refine_with_shape(r, corners)
            ts.append(time.perf_counter() - t0)
        out.append(statistics.median(ts))
    cmp_t = []
    for orders in (COMPARED_ORDERS, ("k2",)):
        models = [*default_models(100, False, None), *lens_candidates(SIZE, orders=orders)]
        ts = []
        for _ in range(max(5, repeats // 5)):
            t0 = time.perf_counter()
            compare_models(uv, xy, models, same_units=False)
            ts.append(time.perf_counter() - t0)
        cmp_t.append(statistics.median(ts))
    ts = []
    for _ in range(max(5, repeats // 5)):
        t0 = time.perf_counter()
        refine_with_shape(fits[0], corners, orders=AUTO_ORDERS)
        ts.append(time.perf_counter() - t0)
    return [*out, cmp_t[0], statistics.median(ts), cmp_t[1]]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--grid", type=int, default=10)
    ap.add_argument("--quick", action="store_true", help="3 seeds, 7x7 grid, 3 lenses")
    ap.add_argument("--k3", action="store_true", help="only the k3 / principal point table")
    args = ap.parse_args()
    seeds, n, cases = args.seeds, args.grid, CASES
    if args.quick:
        seeds, n, cases = 3, 7, CASES[:3]
    if args.k3:
        k3_table(seeds)
        return 0
    print(f"{SIZE[0]}x{SIZE[1]}, {n}x{n} points over 85 % of the image, 1 frame/point, "
          f"stage repeatability {REPEATABILITY * 1000:g} µm; medians over {seeds} seeds "
          "[spread: min-max of the RMS]")
    print("map error of pixel_to_stage over the whole image against the truth, µm")
    head = (f"{'lens':<22}{'mir':>4}{'dist px':>8} | {'ours rms':>9}{'max':>7} {'model':<23}"
            f"| {'centres':>8}{'max':>7} | {'ref rms':>8}{'max':>7} | {'ratio':>5} "
            f"{'c.ratio':>7} {'pp':>4} | {'today rms':>9}{'max':>7} {'model':<11}")
    print(head)
    print("-" * len(head))
    shape_t: list[float] = []
    corner_px: list[float] = []
    for case in cases:
        rows = [measure(case, s, n) for s in range(seeds)]

        def med(key: str, i: int, rows: list = rows) -> float:
            return statistics.median(r[key][i] for r in rows)  # type: ignore[index]

        ours_rms = [r["ours"][0] for r in rows]  # type: ignore[index]
        models = Counter(str(r["model"]) for r in rows).most_common(1)[0]
        tmodels = Counter(str(r["today_model"]) for r in rows).most_common(1)[0]
        ratio = statistics.median(r["ours"][0] / r["ref"][0] for r in rows)  # type: ignore[index]
        cratio = statistics.median(r["centres"][0] / r["ref"][0]  # type: ignore[index]
                                   for r in rows)
        shape_t += [r["shape_s"] for r in rows if r["shape_s"] is not None]
        corner_px += [r["corner_px"] for r in rows if r["corner_px"] is not None]
        print(f"{case.name:<22}{'y' if case.mirrored else 'n':>4}"
              f"{case.lens.displacement_px(SIZE):>8.1f} | {med('ours', 0):>9.3f}"
              f"{med('ours', 1):>7.2f} {models[0]:<19}{models[1]:>2}/{seeds} "
              f"| {med('centres', 0):>8.3f}{med('centres', 1):>7.2f} "
              f"| {med('ref', 0):>8.3f}{med('ref', 1):>7.2f} | {ratio:>5.2f} {cratio:>7.2f} "
              f"{sum(bool(r['pp_fitted']) for r in rows):>2}/{seeds} | "
              f"{med('today', 0):>9.2f}{med('today', 1):>7.1f} {tmodels[0]:<11}"
              f"  [{min(ours_rms):.3f}-{max(ours_rms):.3f}]")
    t_sim, t_proj, t_sh_sim, t_sh_proj, t_cmp, t_orders, t_cmp_k2 = fit_timing()
    print()
    if shape_t:
        print(f"shape term on the recordings: corner σ {statistics.median(corner_px):.4f} px "
              f"(median; {min(corner_px):.4f}-{max(corner_px):.4f}), time "
              f"{statistics.median(shape_t) * 1000:.1f} ms median")
    print(f"fit time, 100 points (median of 30): lens_similarity {t_sim * 1000:.1f} ms, "
          f"lens {t_proj * 1000:.1f} ms; refine_with_shape of them {t_sh_sim * 1000:.1f} ms, "
          f"{t_sh_proj * 1000:.1f} ms; the whole comparison (6 models + 4 lens: k2, k3) "
          f"{t_cmp * 1000:.1f} ms (with the 2 k2 lens models only {t_cmp_k2 * 1000:.1f} ms); "
          f"the shape term choosing the order (k2, k3) {t_orders * 1000:.1f} ms")
    k3_table(seeds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
