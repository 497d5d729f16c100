"""Lens distortion from the stage's own motion: map error of pixel_to_stage against the truth.

Run: ``python bench/bench_lens.py [--seeds 5] [--grid 10] [--quick]``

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
"""

from __future__ import annotations

import argparse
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
from calib.fit.models.lens import lens_candidates, lens_model, lens_parts  # noqa: E402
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


def measure(case: Case, seed: int, n: int) -> dict[str, object]:
    from calib.detect import detect_one

    rng = np.random.default_rng(seed)
    truth_plane = plane(case.mirrored)
    # the mark positions are ideal pixels of the grid (where the stage puts them)
    ideal = grid_centres(n) + rng.uniform(-3, 3, (n * n, 2))
    xy_true = truth_plane.apply(ideal)
    xy = xy_true + rng.normal(0, REPEATABILITY, xy_true.shape)  # what the stage reports
    images = [render(case, c, seed * 10_000 + i) for i, c in enumerate(ideal)]
    dets = [detect_one(img, family="tag36h11", tag_id=0) for img in images]
    uv = np.array([d.center for d in dets])

    wu, wv = np.meshgrid(np.linspace(0, SIZE[0] - 1, 33), np.linspace(0, SIZE[1] - 1, 27))
    whole = np.column_stack([wu.ravel(), wv.ravel()])
    truth_whole = truth_plane.apply(case.lens.undistort(whole))

    def err(pred: np.ndarray) -> tuple[float, float]:
        e = np.hypot(*(pred - truth_whole).T) * 1000.0
        return float(np.sqrt(np.mean(e * e))), float(e.max())

    # today: auto over the plane models
    today = compare_models(uv, xy, same_units=False, ransac=0.05)
    t_res = today.results[today.recommended]
    # ours: auto with the lens models, then the marks re-measured through the fitted lens
    models = [*default_models(len(uv), False, None), *lens_candidates(SIZE)]
    t0 = time.perf_counter()
    ours = compare_models(uv, xy, models, same_units=False, ransac=0.05)
    t_cmp = time.perf_counter() - t0
    res = ours.results[ours.recommended]
    parts = lens_parts(res)
    iterations = 0
    corners = np.array([d.corners for d in dets])
    if parts is not None:
        from calib.detect import refine_detection

        for _ in range(2):
            fitted = parts[0]
            again = [refine_detection(img, d, lens=fitted)
                     for img, d in zip(images, dets, strict=True)]
            uv = np.array([d.center for d in again])
            corners = np.array([d.corners for d in again])
            ours = compare_models(uv, xy, models, same_units=False, ransac=0.05)
            res = ours.results[ours.recommended]
            iterations += 1
            parts = lens_parts(res)
            if parts is None:
                break
    t0 = time.perf_counter()
    shaped = refine_with_shape(res, corners)
    t_shape = time.perf_counter() - t0
    # reference: the true lens, the mark measured through it, a closed-form similarity
    ref_dets = [detect_one(img, family="tag36h11", tag_id=0,
                           lens=None if case.lens.is_identity else case.lens)
                for img in images]
    ref_ideal = case.lens.undistort(np.array([d.center for d in ref_dets]))
    ref = fit(ref_ideal, xy, "similarity")
    return {
        "ours": err(shaped.predict(whole)), "centres": err(res.predict(whole)),
        "model": ours.recommended, "shape_s": t_shape if shaped.shape else None,
        "corner_px": shaped.shape["corner_sigma_px"] if shaped.shape else None,
        "pp_fitted": bool(shaped.shape and shaped.shape["principal_point_fitted"]),
        "ref": err(ref.predict(case.lens.undistort(whole))),
        "today": err(t_res.predict(whole)), "today_model": today.recommended,
        "compare_s": t_cmp, "rejected": int(res.n_rejected), "iterations": iterations,
    }


def fit_timing(repeats: int = 30) -> list[float]:
    """Median seconds: lens_similarity and lens fits of 100 points, the shape term of
    each, and the comparison."""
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
    models = [*default_models(100, False, None), *lens_candidates(SIZE)]
    ts = []
    for _ in range(max(5, repeats // 5)):
        t0 = time.perf_counter()
        compare_models(uv, xy, models, same_units=False)
        ts.append(time.perf_counter() - t0)
    out.append(statistics.median(ts))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--grid", type=int, default=10)
    ap.add_argument("--quick", action="store_true", help="3 seeds, 7x7 grid, 3 lenses")
    args = ap.parse_args()
    seeds, n, cases = args.seeds, args.grid, CASES
    if args.quick:
        seeds, n, cases = 3, 7, CASES[:3]
    print(f"{SIZE[0]}x{SIZE[1]}, {n}x{n} points over 85 % of the image, 1 frame/point, "
          f"stage repeatability {REPEATABILITY * 1000:g} µm; medians over {seeds} seeds "
          "[spread: min-max of the RMS]")
    print("map error of pixel_to_stage over the whole image against the truth, µm")
    head = (f"{'lens':<22}{'mir':>4}{'dist px':>8} | {'ours rms':>9}{'max':>7} {'model':<16}"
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
              f"{med('ours', 1):>7.2f} {models[0]:<12}{models[1]:>2}/{seeds} "
              f"| {med('centres', 0):>8.3f}{med('centres', 1):>7.2f} "
              f"| {med('ref', 0):>8.3f}{med('ref', 1):>7.2f} | {ratio:>5.2f} {cratio:>7.2f} "
              f"{sum(bool(r['pp_fitted']) for r in rows):>2}/{seeds} | "
              f"{med('today', 0):>9.2f}{med('today', 1):>7.1f} {tmodels[0]:<11}"
              f"  [{min(ours_rms):.3f}-{max(ours_rms):.3f}]")
    t_sim, t_proj, t_sh_sim, t_sh_proj, t_cmp = fit_timing()
    print()
    if shape_t:
        print(f"shape term on the recordings: corner σ {statistics.median(corner_px):.4f} px "
              f"(median; {min(corner_px):.4f}-{max(corner_px):.4f}), time "
              f"{statistics.median(shape_t) * 1000:.1f} ms median")
    print(f"fit time, 100 points (median of 30): lens_similarity {t_sim * 1000:.1f} ms, "
          f"lens {t_proj * 1000:.1f} ms; refine_with_shape of them {t_sh_sim * 1000:.1f} ms, "
          f"{t_sh_proj * 1000:.1f} ms; the whole comparison (6 models + 2 lens) "
          f"{t_cmp * 1000:.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
