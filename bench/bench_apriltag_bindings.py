"""Which AprilTag binding backs ``backend="apriltag"``: pupil-apriltags vs apriltag-python.

Both wrap the AprilTag 3 C library. Each runs in its own subprocess (loading both
in one process is asking for symbol clashes, and a pupil-apriltags process was
seen crashing at exit), at full resolution (decimate 1), with the library's
edge refinement off and on:

* rendered truth: 24 frames 1280x1024, tag36h11 200 px and 60 px, noise 2 DN,
  blur 1 px, random angle and tilt: centre error of the library's corners
  (shifted -0.5 px to OpenCV's convention), px;
* real photos (../shared/real-images/apriltag-photos, 47 reference tags): how
  far the corners are from the AprilTag 3 reference corners (same convention),
  as a set; tags found.

Run: python bench/bench_apriltag_bindings.py
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "real-images" / "apriltag-photos"

CHILD = r'''
import glob, json, re, sys, time
import numpy as np
from calib.render import MarkSpec, homography_from_pose, render_marks
from calib.detect.refine import center_from_corners
which, refine, shared = sys.argv[1], bool(int(sys.argv[2])), sys.argv[3]
if which == "pupil-apriltags":
    import pupil_apriltags
    det = pupil_apriltags.Detector(families="tag36h11", quad_decimate=1.0,
                                   refine_edges=int(refine))
    run = lambda im: [np.asarray(d.corners, float) for d in det.detect(im)]
    order = [3, 2, 1, 0]
else:
    import apriltag
    det = apriltag.apriltag("tag36h11", decimate=1.0, refine_edges=refine)
    run = lambda im: [np.asarray(d["lb-rb-rt-lt"], float) for d in det.detect(im)]
    order = [3, 2, 1, 0]
rng = np.random.default_rng(0)
out = {}
for size in (200, 60):
    errs, times = [], []
    for k in range(12):
        c = rng.uniform([540, 412], [740, 612])
        h = homography_from_pose(c, size / 10, rng.uniform(0, 360),
                                 tilt_x_deg=rng.uniform(-10, 10), tilt_y_deg=rng.uniform(-10, 10))
        r = render_marks((1280, 1024), [MarkSpec("tag36h11", 0, 10.0, h)], seed=k)
        t0 = time.perf_counter(); found = run(r.image); times.append(time.perf_counter() - t0)
        if len(found) == 1:
            corners = found[0][order] - 0.5
            errs.append(center_from_corners(corners) - r.marks[0].center)
            # corner order check: ours is TL, TR, BR, BL as printed
            assert np.abs(corners - r.marks[0].corners).max() < 0.5
    e = np.array(errs)
    out[f"rendered_{size}px"] = {
        "found": len(errs), "of": 12, "bias": np.abs(e.mean(axis=0)).max().item(),
        "rms": float(np.sqrt(np.mean(np.sum(e**2, axis=1)))), "ms": 1000 * float(np.median(times))}
diffs, n_ref, n_found = [], 0, 0
for jpg in sorted(glob.glob(shared + "/*.jpg")):
    import cv2
    im = cv2.imread(jpg, cv2.IMREAD_GRAYSCALE)
    refs = [np.array([float(x) for x in re.findall(r"-?\d+(?:\.\d+)?", l)][1:]).reshape(4, 2)
            for l in open(jpg[:-4] + ".txt") if l.strip()]
    found = run(im)
    n_ref += len(refs)
    for ref in refs:
        best = min((min(np.abs(np.roll(d[::s], k, 0) - ref).max() for k in range(4)
                        for s in (1, -1)) for d in found), default=np.inf)
        if best < 3:
            n_found += 1
            diffs.append(best)
if n_ref:
    out["real"] = {"found": n_found, "of": n_ref, "median": float(np.median(diffs)),
                   "max": float(np.max(diffs))}
print(json.dumps(out))
'''


def main() -> None:
    print("AprilTag 3 bindings at decimate 1; centre errors against rendered truth, corner")
    print("distances against the AprilTag 3 reference corners of real photos (px)")
    head = (f"{'binding':<17} {'lib refine':>10} {'200px rms':>9} {'bias':>6} {'60px rms':>8} "
            f"{'bias':>6} {'ms':>6} {'real found':>10} {'real med':>8} {'real max':>8} {'exit':>4}")
    print(head)
    print("-" * len(head))
    for which in ("pupil-apriltags", "apriltag-python"):
        for refine in (0, 1):
            p = subprocess.run([sys.executable, "-c", CHILD, which, str(refine), str(SHARED)],
                               capture_output=True, text=True, timeout=600)
            if p.returncode != 0 and not p.stdout.strip():
                print(f"{which:<17} {'on' if refine else 'off':>10} failed: {p.stderr[-200:]}")
                continue
            r = json.loads(p.stdout.strip().splitlines()[-1])
            a, b = r["rendered_200px"], r["rendered_60px"]
            real = r.get("real", {"found": 0, "of": 0, "median": float("nan"),
                                  "max": float("nan")})
            print(f"{which:<17} {'on' if refine else 'off':>10} {a['rms']:>9.4f} {a['bias']:>6.3f} "
                  f"{b['rms']:>8.4f} {b['bias']:>6.3f} {a['ms']:>6.1f} "
                  f"{real['found']:>5d}/{real['of']:<4d} {real['median']:>8.4f} "
                  f"{real['max']:>8.3f} {p.returncode:>4d}")


if __name__ == "__main__":
    main()
