"""Regenerate sample_data/: a small recorded calibration session made by the renderer.

A fixed camera (512 x 416) looks down at a tag36h11 mark (id 0, 5 mm) carried by
the stage. The true camera-to-stage map is a mirrored similarity of 0.05 mm/px:
``stage_T_pixel``; the mark centre in pixels is ``pixel_T_stage @ stage position``
(the mark's offset on the stage is folded into the translation). The stage
visits a 4 x 3 grid with a little jitter; each position is rendered once with
blur 1 px, read noise 2 DN and shot noise.

Written next to this script:
``frame_XX.png``, ``poses.csv`` (``image,x,y``: stage mm at capture) and
``truth.json`` (true ``stage_T_pixel``, mark, render settings, true centres).

Usage: ``python sample_data/make_sample.py [OUT_DIR]`` (deterministic).
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from calib.render import MarkSpec, render_marks
from calib.transform import Transform2D

SIZE_WH = (512, 416)
FAMILY, TAG_ID, SIZE_MM = "tag36h11", 0, 5.0
RENDER = dict(blur_sigma=1.0, noise_sigma=2.0, shot_noise=True, background=200, foreground=30)
SEED = 20261213
MARK_ON_STAGE_DEG = 2.0  # the printed mark is glued on slightly rotated


def stage_T_pixel() -> Transform2D:
    """The true camera-to-stage map: mirrored similarity, 0.05 mm/px, 1.5 deg."""
    return Transform2D.from_xytheta(
        102.0, 57.0, 1.5, target="stage", source="pixel", unit="deg", scale=0.05,
        mirrored=True,
    )


def stage_positions(rng: np.random.Generator) -> np.ndarray:
    """A 4 x 3 grid around the camera's view, with a little jitter, mm."""
    cx, cy = stage_T_pixel().apply([(SIZE_WH[0] - 1) / 2, (SIZE_WH[1] - 1) / 2])
    gx, gy = np.meshgrid(np.linspace(-8.5, 8.5, 4), np.linspace(-6.0, 6.0, 3))
    grid = np.column_stack([gx.ravel() + cx, gy.ravel() + cy])
    return np.round(grid + rng.uniform(-0.4, 0.4, grid.shape), 3)


def pixel_H_mark(stage_xy: np.ndarray) -> np.ndarray:
    """Mark plane (mm, x right, y down as printed) -> pixels, for the stage at stage_xy."""
    a = np.radians(MARK_ON_STAGE_DEG)
    # seen from above, the printed mark's y-down frame is mirrored against the stage's
    stage_from_mark = np.array([[np.cos(a), np.sin(a), stage_xy[0]],
                                [np.sin(a), -np.cos(a), stage_xy[1]],
                                [0.0, 0.0, 1.0]])
    return stage_T_pixel().inverse().matrix @ stage_from_mark


def main(out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(SEED)
    poses = stage_positions(rng)
    rows, centres = [], {}
    for k, xy in enumerate(poses):
        name = f"frame_{k:02d}.png"
        r = render_marks(SIZE_WH, [MarkSpec(FAMILY, TAG_ID, SIZE_MM, pixel_H_mark(xy))],
                         seed=rng, **RENDER)
        cv2.imwrite(str(out_dir / name), r.image, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        rows.append((name, f"{xy[0]:.3f}", f"{xy[1]:.3f}"))
        centres[name] = [round(float(v), 6) for v in r.marks[0].center]
    with open(out_dir / "poses.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image", "x", "y"])
        w.writerows(rows)
    t = stage_T_pixel()
    truth = {
        "description": "rendered by sample_data/make_sample.py; pixel coordinates in OpenCV's "
        "convention (centre of the top-left pixel is (0, 0)), stage in mm",
        "stage_T_pixel": t.matrix.tolist(),
        "params": {"x": t.x, "y": t.y, "theta_deg": t.theta_deg, "scale": t.scale,
                   "mirrored": t.mirrored},
        "mark": {"family": FAMILY, "id": TAG_ID, "size_mm": SIZE_MM,
                 "rotation_on_stage_deg": MARK_ON_STAGE_DEG},
        "image_size": list(SIZE_WH),
        "render": RENDER,
        "seed": SEED,
        "centers_px": centres,
    }
    (out_dir / "truth.json").write_text(json.dumps(truth, indent=2) + "\n")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent)
