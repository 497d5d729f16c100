"""Mark-centre accuracy and speed: our detector vs the raw library calls.

Rendered 1280 x 1024 frames (calib.render: exact area sampling, Gaussian PSF,
read + shot noise) of a tag36h11 mark at a random sub-pixel position, random
in-plane angle and up to 10 deg of tilt; errors against the exact centre.

Methods (all find the quad with the same library call as the "raw" line below them)
  ours/opencv    calib.detect.detect_one(img, backend="opencv", tag_id=0): edge-refined corners,
                 centre = intersection of the diagonals
  raw cv2 mean   cv2.aruco.ArucoDetector(CORNER_REFINE_SUBPIX).detectMarkers, centre = mean
                 of the 4 corners (what most code does)
  raw cv2 diag   the same corners, centre = intersection of the diagonals
  ours/apriltag  calib.detect.detect_one(img, backend="apriltag", tag_id=0)
  raw apriltag   apriltag-python (AprilTag 3) detect() centre at our first-stage settings
                 (decimate 2, refine_edges on), shifted -0.5 px to OpenCV's convention

Times are medians per frame; each frame is run by every method in turn, so load
from other processes hits all methods alike.

Distortion group (``--group distortion``): the same 200 px mark seen through lenses
of OpenCV's model (f = 1280 px = the image width, |k1| up to 0.1, tangential terms,
barrel and pincushion, principal point off centre), anywhere in the field (centre
10..160 px from the corners inward, random angle, tilt <= 5 deg), blur 1.2 px; each
frame rendered once noise-free and then given read + shot noise (2 DN) as the
simulated camera does. Errors against the exact truth, px:
  no distortion          the same ideal marks rendered without a lens, ours (the floor)
  ours, no lens          detect_one(img): centre vs the raw truth centre
  ours, no lens -> und   its corners undistorted with the true lens, diagonal centre vs
                         the ideal truth (undistorting afterwards: the straight-edge bias)
  ours, true lens        detect_one(img, lens=true lens): raw centre vs the raw truth
  cv2 SUBPIX -> und      cv2.aruco CORNER_REFINE_SUBPIX corners undistorted with the
                         true lens, diagonal centre vs the ideal truth
RMS per run (one seed, --frames-lens frames per lens); median over --runs seeds with
the spread (min..max).

Run: python bench/bench_detect.py [--frames N] [--group all|plain|distortion] [--runs R]
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from calib.detect import apriltag_backend, detect_one, opencv_backend
from calib.detect.refine import center_from_corners
from calib.errors import DetectionError
from calib.render import MarkSpec, homography_from_pose, render_marks

SIZE = (1280, 1024)
#: (noise sigma DN, blur sigma px, mark size px); the first row is the target condition
CONDITIONS = [
    (2.0, 1.0, 200),
    (2.0, 1.0, 100),
    (2.0, 1.0, 50),
    (5.0, 1.0, 200),
    (2.0, 2.5, 200),
    (0.5, 0.5, 200),
]


def _frames(noise, blur, size_px, n, seed):
    rng = np.random.default_rng(seed)
    for k in range(n):
        c = rng.uniform([540, 412], [740, 612])
        h = homography_from_pose(c, size_px / 10.0, rng.uniform(0, 360),
                                 tilt_x_deg=rng.uniform(-10, 10), tilt_y_deg=rng.uniform(-10, 10))
        r = render_marks(SIZE, [MarkSpec("tag36h11", 0, 10.0, h)], blur_sigma=blur,
                         noise_sigma=noise, seed=seed * 1000 + k)
        yield r.image, r.marks[0].center


def _methods():
    """name -> (callable(img) -> centre or None, timing reference name or None)."""
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    raw_cv = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(
        cv2.aruco.DICT_APRILTAG_36h11), p)
    raw_at = apriltag_backend.make_detector("tag36h11", 2.0, True)

    def cv_raw(centre):
        def run(img):
            corners, ids, _ = raw_cv.detectMarkers(img)
            if ids is None or len(corners) != 1:
                return None
            c = np.asarray(corners[0], float).reshape(4, 2)
            return c.mean(axis=0) if centre == "mean" else center_from_corners(c)
        return run

    def at_raw(img):
        d = raw_at.detect(img)
        return None if len(d) != 1 else np.asarray(d[0]["center"], float) - 0.5

    def ours(backend):
        def run(img):
            try:
                return detect_one(img, backend=backend, tag_id=0).center
            except DetectionError:
                return None
        return run

    return {
        "ours/opencv": ours("opencv"),
        "raw cv2 mean": cv_raw("mean"),
        "raw cv2 diag": cv_raw("diag"),
        "ours/apriltag": ours("apriltag"),
        "raw apriltag": at_raw,
    }


#: name -> (k1, k2, p1, p2, cx, cy) at f = 1280 px on 1280 x 1024
LENSES = {
    "barrel k1 -0.08": (-0.08, 0.02, 4e-4, -3e-4, 639.5, 511.5),
    "barrel k1 -0.10": (-0.10, 0.01, -6e-4, 5e-4, 630.0, 520.0),
    "pincushion k1 +0.08": (0.08, -0.01, 3e-4, 4e-4, 645.0, 505.0),
    "pincushion k1 +0.10": (0.10, -0.02, -5e-4, 6e-4, 652.0, 498.0),
}
DIST_METHODS = ("no distortion", "ours, no lens", "ours, no lens -> und", "ours, true lens",
                "cv2 SUBPIX -> und")


def _add_noise(clean16, rng, noise=2.0):
    """8-bit frame from a noise-free 16-bit render: read + shot noise (40 e-/DN)."""
    c = clean16.astype(np.float32) / np.float32(257.0)
    sd = np.sqrt(np.float32(noise**2) + np.maximum(c, 0) / np.float32(40.0))
    return np.clip(np.rint(c + rng.standard_normal(c.shape, dtype=np.float32) * sd), 0,
                   255).astype(np.uint8)


def _distortion_frames(lens, n, seed):
    """(noisy, noise-free, noisy undistorted-scene, noise-free undistorted-scene, truth)."""
    rng = np.random.default_rng(seed)
    opts = dict(blur_sigma=1.2, noise_sigma=0.0, shot_noise=False, bit_depth=16,
                supersample=2)
    for _ in range(n):
        raw_c = rng.uniform([170, 170], [SIZE[0] - 170, SIZE[1] - 170])
        c = lens.undistort(raw_c)
        h = homography_from_pose(c, 20.0, rng.uniform(0, 360), tilt_x_deg=rng.uniform(-5, 5),
                                 tilt_y_deg=rng.uniform(-5, 5))
        spec = [MarkSpec("tag36h11", 0, 10.0, h)]
        bent = render_marks(SIZE, spec, lens=lens, **opts)
        flat = render_marks(SIZE, spec, **opts)
        out = {}
        for key, r in (("bent", bent), ("flat", flat)):
            out[key, "noisy"] = _add_noise(r.image, rng)
            out[key, "clean"] = np.rint(r.image / 257.0).astype(np.uint8)
        yield out, bent.marks[0], flat.marks[0]


def _distortion_errors(lens, frames, raw_cv):
    """Per method and noise level: list of (error (2,), seconds)."""
    from calib.detect import detect_one as det1

    out = {(m, k): [] for m in DIST_METHODS for k in ("noisy", "clean")}
    for imgs, t, t_flat in frames:
        for k in ("noisy", "clean"):
            img = imgs["bent", k]
            t0 = time.perf_counter()
            d = det1(img, tag_id=0)
            t_plain = time.perf_counter() - t0
            t0 = time.perf_counter()
            dl = det1(img, tag_id=0, lens=lens)
            t_lens = time.perf_counter() - t0
            out["ours, no lens", k].append((d.center - t.center, t_plain))
            out["ours, no lens -> und", k].append(
                (center_from_corners(lens.undistort(d.corners)) - t.center_ideal, t_plain))
            out["ours, true lens", k].append((dl.center - t.center, t_lens))
            t0 = time.perf_counter()
            corners, ids, _ = raw_cv.detectMarkers(img)
            t_cv = time.perf_counter() - t0
            if ids is not None and len(corners) == 1:
                c = lens.undistort(np.asarray(corners[0], float).reshape(4, 2))
                out["cv2 SUBPIX -> und", k].append((center_from_corners(c) - t.center_ideal,
                                                     t_cv))
            f = det1(imgs["flat", k], tag_id=0)
            out["no distortion", k].append((f.center - t_flat.center, t_plain))
    return out


def run_distortion(runs: int, frames: int) -> None:
    from calib.lens import Lens

    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    raw_cv = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(
        cv2.aruco.DICT_APRILTAG_36h11), p)
    print(f"detection under distortion: {SIZE[0]}x{SIZE[1]}, f 1280 px, tag36h11 200 px, blur "
          f"1.2 px, {frames} frames per lens and run, median of {runs} runs (seeds) [min..max]")
    head = (f"{'lens':<20} {'noise':>5}  {'method':<21} {'rms px':>7} {'spread':>15} "
            f"{'max px':>7} {'ms/frame':>8}")
    print(head)
    print("-" * len(head))
    for li, (name, (k1, k2, p1, p2, cx, cy)) in enumerate(LENSES.items()):
        lens = Lens(1280.0, 1280.0, cx, cy, k1=k1, k2=k2, p1=p1, p2=p2)
        per_run = []
        for run in range(runs):
            fr = list(_distortion_frames(lens, frames, seed=1000 * (li + 1) + run))
            per_run.append(_distortion_errors(lens, fr, raw_cv))
        for k, noise in (("noisy", 2.0), ("clean", 0.0)):
            for m in DIST_METHODS:
                rms, mx, ms = [], [], []
                for res in per_run:
                    e = np.array([v[0] for v in res[m, k]])
                    rms.append(np.sqrt(np.mean(np.sum(e**2, axis=1))))
                    mx.append(np.max(np.linalg.norm(e, axis=1)))
                    ms.append(1000 * np.median([v[1] for v in res[m, k]]))
                spread = f"[{min(rms):.4f}..{max(rms):.4f}]"
                print(f"{name:<20} {noise:>5.1f}  {m:<21} {np.median(rms):>7.4f} {spread:>15} "
                      f"{np.median(mx):>7.4f} {np.median(ms):>8.2f}")
        print()
    print("target: ours, true lens <= 0.01 px rms (as without distortion)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=30, help="frames per condition (default 30)")
    ap.add_argument("--group", choices=("all", "plain", "distortion"), default="all",
                    help="which row groups to run (default all)")
    ap.add_argument("--runs", type=int, default=5,
                    help="distortion group: runs (seeds) per lens (default 5)")
    ap.add_argument("--frames-lens", type=int, default=12,
                    help="distortion group: frames per lens and run (default 12)")
    args = ap.parse_args()
    if args.group in ("all", "plain"):
        run_plain(args)
    if args.group in ("all", "distortion"):
        run_distortion(args.runs, args.frames_lens)


def run_plain(args: argparse.Namespace) -> None:
    methods = _methods()
    print(f"{SIZE[0]}x{SIZE[1]} frames, tag36h11, {args.frames} frames per condition; "
          "errors in px against the rendered truth")
    head = (f"{'noise':>5} {'blur':>4} {'size':>4}  {'method':<15} {'bias x':>7} {'bias y':>7} "
            f"{'|bias|':>6} {'std':>6} {'rms':>6} {'max':>6} {'ms/frame':>8} {'miss':>4}")
    print(head)
    print("-" * len(head))
    overhead = {}
    for ci, (noise, blur, size_px) in enumerate(CONDITIONS):
        frames = list(_frames(noise, blur, size_px, args.frames, seed=ci + 1))
        for fn in methods.values():
            fn(frames[0][0])  # warm up (detector creation, caches)
        errs = {name: [] for name in methods}
        times = {name: [] for name in methods}
        miss = dict.fromkeys(methods, 0)
        for img, truth in frames:
            for name, fn in methods.items():
                t0 = time.perf_counter()
                c = fn(img)
                times[name].append(time.perf_counter() - t0)
                if c is None:
                    miss[name] += 1
                else:
                    errs[name].append(c - truth)
        for name in methods:
            e = np.array(errs[name]) if errs[name] else np.full((1, 2), np.nan)
            bias = e.mean(axis=0)
            std = np.sqrt(np.sum(e.var(axis=0, ddof=1))) if len(e) > 1 else np.nan
            rms = np.sqrt(np.mean(np.sum(e**2, axis=1)))
            mx = np.max(np.linalg.norm(e, axis=1))
            ms = 1000 * float(np.median(times[name]))
            if ci == 0:
                overhead[name] = ms
            print(f"{noise:>5.1f} {blur:>4.1f} {size_px:>4d}  {name:<15} {bias[0]:>7.4f} "
                  f"{bias[1]:>7.4f} {np.hypot(*bias):>6.4f} {std:>6.4f} {rms:>6.4f} "
                  f"{mx:>6.3f} {ms:>8.2f} {miss[name]:>4d}")
        print()
    print("OpenCV's own corner refinements at the target condition (raw corners, diagonal "
          "centre; 9 px window where it applies):")
    frames = list(_frames(*CONDITIONS[0], args.frames, seed=1))
    for method in ("none", "subpix", "contour", "apriltag"):
        det = opencv_backend.make_detector("tag36h11", method)
        e = []
        for img, truth in frames:
            corners, ids, _ = det.detectMarkers(img)
            if ids is not None and len(corners) == 1:
                e.append(center_from_corners(np.asarray(corners[0], float).reshape(4, 2)) - truth)
        e = np.array(e)
        rms = np.sqrt(np.mean(np.sum(e**2, axis=1)))
        print(f"  CORNER_REFINE_{method.upper():<9} rms {rms:.4f}"
              f"  |bias| {np.hypot(*e.mean(axis=0)):.4f}  found {len(e)}/{len(frames)}")
    print()
    print("overhead at the target condition (median time per frame):")
    for ours, raw in (("ours/opencv", "raw cv2 mean"), ("ours/apriltag", "raw apriltag")):
        print(f"  {ours:<14} {overhead[ours]:7.2f} ms vs {raw:<15} {overhead[raw]:7.2f} ms: "
              f"{100 * (overhead[ours] / overhead[raw] - 1):+.1f} %")
    t0 = time.perf_counter()
    n = 20
    for k in range(n):
        render_marks(SIZE, [MarkSpec("tag36h11", 0, 10.0, homography_from_pose(
            (640.3, 512.6), 20.0, 17.0 + k))], seed=k)
    print(f"render time: {1000 * (time.perf_counter() - t0) / n:.1f} ms per 1280x1024 frame "
          "with one 200 px mark (blur, read + shot noise)")
    print("targets at noise 2 DN, blur 1 px, 200 px: rms <= 0.05 px, |bias| <= 0.01 px, "
          "overhead <= 10 %")


if __name__ == "__main__":
    main()
