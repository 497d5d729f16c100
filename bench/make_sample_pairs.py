"""Generate sample_data/pairs.csv: a realistic mirrored camera with one gross outlier.

``python bench/make_sample_pairs.py`` rewrites the file (seeded, so the same bytes).

Camera: 1280×1024 px, 0.02 mm/px, rotated 1.3° and mirrored (image v axis down
against a stage seen from above), pixel (0, 0) at stage (152.4, 87.9) mm. A 5×5
grid of marks with 0.15 px detection noise; the pair in row 17 has a stage
position off by (0.35, -0.25) mm (a mark that was misdetected).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calib.transform import Transform2D

TRUTH = Transform2D.from_xytheta(
    152.4, 87.9, 1.3, target="stage", source="pixel", scale=0.02, mirrored=True
)
OUTLIER_ROW = 17


def make(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(80, 1200, 5), np.linspace(70, 954, 5))
    uv_true = np.column_stack([u.ravel(), v.ravel()]) + rng.uniform(-20, 20, (25, 2))
    xy = TRUTH.apply(uv_true)
    uv = uv_true + rng.normal(0.0, 0.15, uv_true.shape)  # detection noise in pixels
    xy[OUTLIER_ROW] += [0.35, -0.25]
    return uv, xy


def main() -> None:
    uv, xy = make()
    out = Path(__file__).resolve().parents[1] / "sample_data" / "pairs.csv"
    lines = ["u,v,x,y"] + [
        f"{a:.3f},{b:.3f},{c:.4f},{d:.4f}" for (a, b), (c, d) in zip(uv, xy, strict=True)
    ]
    out.write_text("\n".join(lines) + "\n")
    print(f"wrote {out} ({len(uv)} pairs, outlier at data row {OUTLIER_ROW})")


if __name__ == "__main__":
    main()
