"""Detection on real photographs with reference corners (../shared/real-images)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from calib.detect import detect
from calib.detect.refine import center_from_corners

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "real-images"
APRILTAG_DIR = SHARED / "apriltag-photos"
ARUCO_DIR = SHARED / "opencv-aruco-tutorial"

pytestmark = pytest.mark.skipif(
    not SHARED.is_dir(), reason=f"real reference photos not present at {SHARED}"
)

#: AprilTag's reference corners measure from the pixel corner: +0.5 px from OpenCV's.
APRILTAG_TO_OPENCV = -0.5


def _references(jpg: Path) -> list[np.ndarray]:
    refs = []
    for line in jpg.with_suffix(".txt").read_text().splitlines():
        nums = [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?", line)]
        if len(nums) == 9:
            refs.append(np.array(nums[1:]).reshape(4, 2) + APRILTAG_TO_OPENCV)
    return refs


def _photos() -> list[Path]:
    return sorted(APRILTAG_DIR.glob("*.jpg")) if APRILTAG_DIR.is_dir() else []


def _match(dets, refs, radius=3.0):
    """Pairs (detection, reference corners) whose centres are within ``radius`` px."""
    pairs = []
    for ref in refs:
        rc = center_from_corners(ref)
        best = min(dets, key=lambda d: np.linalg.norm(d.center - rc), default=None)
        if best is not None and np.linalg.norm(best.center - rc) < radius:
            pairs.append((best, ref))
    return pairs


def _set_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Max corner distance under the best cyclic order (either direction)."""
    return min(
        float(np.abs(np.roll(a[::step], k, axis=0) - b).max())
        for k in range(4) for step in (1, -1)
    )


def test_reference_photos_present():
    assert len(_photos()) == 3


def test_apriltag_library_corners_reproduce_the_reference_after_half_pixel_shift():
    # the reference was made with quad_decimate 1 and refine_edges off: same settings here
    from calib.detect import apriltag_backend, load_image, resolve_family, to_gray8

    diffs, n_ref, n_match = [], 0, 0
    for jpg in _photos():
        refs = _references(jpg)
        raw = apriltag_backend.detect_raw(to_gray8(load_image(jpg)), resolve_family("tag36h11"),
                                          decimate=1.0, refine_edges=False)
        dets = [SimpleNamespace(corners=c, center=center_from_corners(c)) for _, c, _, _ in raw]
        pairs = _match(dets, refs)
        n_ref += len(refs)
        n_match += len(pairs)
        diffs += [_set_distance(d.corners, ref) for d, ref in pairs]
    assert n_match >= 0.95 * n_ref
    assert np.median(diffs) < 0.01  # a half-pixel slip would show as 0.5
    assert max(diffs) < 0.3


@pytest.mark.parametrize("backend", ["opencv", "apriltag"])
def test_refined_centres_agree_with_reference_without_half_pixel_offset(backend):
    offsets = []
    for jpg in _photos():
        pairs = _match(detect(jpg, backend=backend), _references(jpg))
        offsets += [d.center - center_from_corners(ref) for d, ref in pairs]
    offsets = np.array(offsets)
    assert len(offsets) >= 30
    assert np.all(np.abs(offsets.mean(axis=0)) < 0.15), offsets.mean(axis=0)
    assert np.median(np.linalg.norm(offsets, axis=1)) < 0.4


@pytest.mark.parametrize("refine", ["library", "edges"])
def test_opencv_tutorial_photo_ids_and_gold_corners(refine):
    gold = json.loads((ARUCO_DIR / "singlemarkersoriginal.gold.json").read_text())
    dets = detect(ARUCO_DIR / gold["image"], family=gold["dictionary"], refine=refine)
    assert sorted(d.id for d in dets) == sorted(m["id"] for m in gold["markers"])
    by_id = {d.id: d for d in dets}
    tol = gold["tolerance_px"] if refine == "library" else 1.5
    for m in gold["markers"]:
        assert _set_distance(by_id[m["id"]].corners, np.array(m["corners"], float)) < tol
