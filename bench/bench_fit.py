"""Benchmark calib.fit against OpenCV, and against the Cramér–Rao bound.

Run ``python bench/bench_fit.py`` (about half a minute). Prints three tables.

1. Speed and accuracy, side by side, for N = 9, 100, 10⁴, 10⁶ noisy pairs with a
   known truth (a 1280×1024 px camera at 0.02 mm/px, mirrored, rotated 1.3°):

   * similarity: ``calib.fit(model="similarity", mirror="auto")`` vs
     ``cv2.estimateAffinePartial2D``;
   * affine: ``calib.fit(model="affine")`` vs ``cv2.estimateAffine2D``;
   * projective: ``calib.fit(model="projective")`` vs ``cv2.findHomography(method=0)``.

   OpenCV's two affine estimators have only robust methods (RANSAC, LMEDS); to get
   their plain least-squares fit we call them with ``method=cv2.RANSAC`` and
   ``ransacReprojThreshold=1e9``: every pair is then an inlier of the first sample
   and the result is OpenCV's Levenberg–Marquardt least-squares refinement on all
   pairs. ``findHomography`` with ``method=0`` is least squares (DLT + LM).
   ``estimateAffinePartial2D`` cannot mirror, so it gets the pixels with v negated
   (told the handedness); ours finds the handedness itself (``mirror="auto"``).
   Time is the best of several runs of the whole call (validation, fit, residuals
   and covariance for ours). Error is the largest distance, over a 9×9 grid
   covering the image, between the fitted and the true map, in µm.

2. RANSAC latency: N = 100 pairs of which 50 % are gross outliers (uniform over the
   stage extent), over 100 seeds: median and worst time of
   ``calib.fit(ransac=0.05)`` (similarity, mirror="auto", with its second-consensus
   check) and of ``cv2.estimateAffinePartial2D(method=cv2.RANSAC,
   ransacReprojThreshold=0.05)`` (told the handedness, its defaults otherwise), with
   the share of seeds where each rejected exactly the outliers and the median
   field-of-view error. One warm-up call each first (imports).

3. Monte-Carlo check of the similarity estimator against the Cramér–Rao bound.
   The noise is put where the bound's derivation assumes it: isotropic Gaussian
   on the *stage* side, σ_stage = λ·σ_px, with the pixel positions exact (a fixed
   design, the same points in every trial). Then
   ``σθ = σλ/λ = σ_px / (r √N)`` with r the RMS distance of the pixels from their
   centroid, and the translation at the centroid has ``λ σ_px / √N`` per axis.
   The table gives the observed standard deviation over the trials divided by
   the bound (1.00 is efficient; the target is ≤ 1.05) for ours and OpenCV's.
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402

from calib.fit import fit  # noqa: E402
from calib.transform import Transform2D  # noqa: E402

FOV = (1280.0, 1024.0)
LAM = 0.02
SIGMA_PX = 0.1  # noise, in pixels, put on the stage side as LAM * SIGMA_PX mm
SIZES = (9, 100, 10_000, 1_000_000)


def truth(model: str) -> Transform2D:
    t = Transform2D.from_xytheta(
        152.4, 87.9, 1.3, target="stage", source="pixel", scale=LAM, mirrored=True
    )
    m = t.matrix.copy()
    if model in ("affine", "projective"):
        m[:2, :2] = m[:2, :2] @ np.array([[1.0, 0.003], [0.0, 1.002]])
    if model == "projective":
        m[2, :2] = [4e-6, -3e-6]
    return Transform2D(m, "stage", "pixel")


def field_grid() -> np.ndarray:
    u, v = np.meshgrid(np.linspace(0, FOV[0] - 1, 9), np.linspace(0, FOV[1] - 1, 9))
    return np.column_stack([u.ravel(), v.ravel()])


GRID = field_grid()
FLIP = np.diag([1.0, -1.0, 1.0])


def fov_err_um(m: np.ndarray, t: Transform2D) -> float:
    est = Transform2D(m, "stage", "pixel").apply(GRID)
    return 1e3 * float(np.max(np.linalg.norm(est - t.apply(GRID), axis=1)))


def pairs(model: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    src = rng.uniform((0.0, 0.0), FOV, (n, 2))
    dst = truth(model).apply(src) + rng.normal(0.0, LAM * SIGMA_PX, (n, 2))
    return src, dst


def best_time(fn, n: int) -> tuple[float, object]:
    reps = 20 if n <= 100 else (5 if n <= 10_000 else 3)
    out = fn()  # warm-up (and the value we keep)
    best = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def ours(model: str):
    def run(src, dst):
        return fit(src, dst, model).transform.matrix

    return run


def cv_partial(src, dst):
    s = np.ascontiguousarray(src * [1.0, -1.0])  # told the handedness: v negated
    m, _ = cv2.estimateAffinePartial2D(
        s, dst, method=cv2.RANSAC, ransacReprojThreshold=1e9, refineIters=10
    )
    return np.vstack([m, [0.0, 0.0, 1.0]]) @ FLIP


def cv_affine(src, dst):
    m, _ = cv2.estimateAffine2D(
        src, dst, method=cv2.RANSAC, ransacReprojThreshold=1e9, refineIters=10
    )
    return np.vstack([m, [0.0, 0.0, 1.0]])


def cv_homography(src, dst):
    h, _ = cv2.findHomography(src, dst, 0)
    return h


CASES = (
    ("similarity", ours("similarity"), cv_partial, "cv2.estimateAffinePartial2D*"),
    ("affine", ours("affine"), cv_affine, "cv2.estimateAffine2D*"),
    ("projective", ours("projective"), cv_homography, "cv2.findHomography(0)"),
)


def speed_table() -> list[str]:
    rng = np.random.default_rng(0)
    failures: list[str] = []
    print(
        f"{'model':<11} {'N':>9} | {'calib.fit ms':>12} {'err µm':>9} | "
        f"{'OpenCV ms':>10} {'err µm':>9} | {'speed-up':>8}  OpenCV function"
    )
    print("-" * 100)
    for model, mine, theirs, name in CASES:
        t = truth(model)
        for n in SIZES:
            src, dst = pairs(model, n, rng)
            t_ours, m_ours = best_time(lambda: mine(src, dst), n)  # noqa: B023
            t_cv, m_cv = best_time(lambda: theirs(src, dst), n)  # noqa: B023
            e_ours, e_cv = fov_err_um(m_ours, t), fov_err_um(m_cv, t)
            print(
                f"{model:<11} {n:>9} | {1e3 * t_ours:>12.3f} {e_ours:>9.3f} | "
                f"{1e3 * t_cv:>10.3f} {e_cv:>9.3f} | {t_cv / t_ours:>7.1f}x  {name}"
            )
            if n >= 10_000 and t_ours > t_cv:
                failures.append(f"{model} N={n}: slower than OpenCV")
            if model == "similarity" and n == 1_000_000 and t_ours > 0.2:
                failures.append(f"similarity N=10^6 took {t_ours:.3f} s > 0.2 s")
        print("-" * 100)
    print("* least squares: method=cv2.RANSAC with ransacReprojThreshold=1e9 (all inliers, LM)")
    return failures


def ransac_pairs(seed: int, n: int = 100, outliers: float = 0.5):
    """Similarity pairs with 2 µm noise and a share of gross outliers; their indices."""
    rng = np.random.default_rng(seed)
    t = truth("similarity")
    src = rng.uniform((0.0, 0.0), FOV, (n, 2))
    dst = t.apply(src) + rng.normal(0.0, 0.002, (n, 2))
    bad = np.sort(rng.permutation(n)[: int(round(outliers * n))])
    dst[bad] = rng.uniform(dst.min(axis=0), dst.max(axis=0), (bad.size, 2))
    return src, dst, bad


def ransac_table(seeds: int = 100, threshold: float = 0.05) -> list[str]:
    failures: list[str] = []
    t = truth("similarity")

    def ours_ransac(src, dst):
        r = fit(src, dst, ransac=threshold)
        return r.transform.matrix, np.flatnonzero(~r.inliers)

    def cv_ransac(src, dst):
        s = np.ascontiguousarray(src * [1.0, -1.0])
        m, mask = cv2.estimateAffinePartial2D(
            s, dst, method=cv2.RANSAC, ransacReprojThreshold=threshold
        )
        return np.vstack([m, [0.0, 0.0, 1.0]]) @ FLIP, np.flatnonzero(mask.ravel() == 0)

    print()
    print(
        f"RANSAC latency: N = 100 pairs, 50 % outliers, threshold {threshold} mm, "
        f"{seeds} seeds (median and worst over the seeds)"
    )
    print(
        f"{'estimator':<34} | {'median ms':>9} {'worst ms':>9} | {'exact set':>9} "
        f"{'median err µm':>13}"
    )
    data = [ransac_pairs(seed) for seed in range(seeds)]
    for name, fn in (
        ("calib.fit(ransac=0.05)", ours_ransac),
        ("cv2.estimateAffinePartial2D RANSAC", cv_ransac),
    ):
        fn(*data[0][:2])  # warm-up
        times, exact, errs = [], 0, []
        for src, dst, bad in data:
            t0 = time.perf_counter()
            m, rejected = fn(src, dst)
            times.append(time.perf_counter() - t0)
            exact += int(np.array_equal(rejected, bad))
            errs.append(fov_err_um(m, t))
        ms = 1e3 * np.array(times)
        print(
            f"{name:<34} | {np.median(ms):>9.2f} {ms.max():>9.2f} | "
            f"{exact:>5}/{seeds:<3} {np.median(errs):>13.2f}"
        )
        if fn is ours_ransac and (np.median(ms) > 20.0 or ms.max() > 100.0):
            failures.append(
                f"RANSAC N=100 50 % outliers: median {np.median(ms):.1f} ms (<= 20), "
                f"worst {ms.max():.1f} ms (<= 100)"
            )
    return failures


def crb_table() -> list[str]:
    failures: list[str] = []
    t = truth("similarity")
    print()
    print(
        f"Cramér–Rao check, similarity, noise {SIGMA_PX} px on the stage side "
        f"({LAM * SIGMA_PX * 1e3:.1f} µm), fixed design; observed std / bound"
    )
    print(
        f"{'N':>6} {'trials':>7} | {'bound σθ µrad':>13} {'bound σt µm':>11} | "
        f"{'ours θ':>7} {'λ':>6} {'t':>6} | {'cv2 θ':>7} {'λ':>6} {'t':>6}"
    )
    for n, trials in ((100, 2000), (10_000, 1000)):
        rng = np.random.default_rng(n)
        src = rng.uniform((0.0, 0.0), FOV, (n, 2))
        c = src.mean(axis=0)
        r = math.sqrt(np.mean(np.sum((src - c) ** 2, axis=1)))
        b_th = SIGMA_PX / (r * math.sqrt(n))
        b_t = LAM * SIGMA_PX / math.sqrt(n)
        clean = t.apply(src)
        errs = {"ours": [], "cv2": []}
        for _ in range(trials):
            dst = clean + rng.normal(0.0, LAM * SIGMA_PX, clean.shape)
            for key, m in (("ours", fit(src, dst).transform.matrix), ("cv2", cv_partial(src, dst))):
                est = Transform2D(m, "stage", "pixel")
                errs[key].append(
                    [
                        (est.theta - t.theta + math.pi) % (2 * math.pi) - math.pi,
                        est.scale / LAM - 1.0,
                        *(est.apply(c) - t.apply(c)),
                    ]
                )
        row = f"{n:>6} {trials:>7} | {1e6 * b_th:>13.3f} {1e3 * b_t:>11.4f} |"
        for key in ("ours", "cv2"):
            e = np.array(errs[key])
            ratios = (
                np.std(e[:, 0], ddof=1) / b_th,
                np.std(e[:, 1], ddof=1) / b_th,
                math.sqrt(np.mean(np.var(e[:, 2:], axis=0, ddof=1))) / b_t,
            )
            row += f" {ratios[0]:>7.3f} {ratios[1]:>6.3f} {ratios[2]:>6.3f} |"
            if key == "ours" and max(ratios) > 1.05:
                failures.append(f"N={n}: error/bound {max(ratios):.3f} > 1.05")
        print(row.rstrip("|"))
    return failures


def main() -> int:
    print(
        f"numpy {np.__version__}, OpenCV {cv2.__version__}, {os.cpu_count()} CPU(s), "
        f"OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', '(unset)')}"
    )
    print(
        f"truth: 1280x1024 px camera, {LAM} mm/px, theta 1.3 deg, mirrored; noise "
        f"{SIGMA_PX} px ({LAM * SIGMA_PX * 1e3:.0f} µm) on the stage coordinates"
    )
    print()
    t0 = time.perf_counter()
    failures = speed_table() + ransac_table() + crb_table()
    print()
    print(f"total {time.perf_counter() - t0:.1f} s")
    if failures:
        print("TARGETS MISSED: " + "; ".join(failures))
        return 1
    print(
        "targets met: 10^6-pair similarity <= 0.2 s, not slower than OpenCV at N >= 10^4, "
        "RANSAC at N = 100 with 50 % outliers median <= 20 ms and worst <= 100 ms, "
        "errors within 1.05x of the Cramér–Rao bound"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
