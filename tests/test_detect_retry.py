"""detect_one when the edge fit from the half-resolution quad fails: the full-resolution
retry, and an unrefined detection that is never used silently as a measurement."""

from __future__ import annotations

import numpy as np
import pytest

import calib.detect as det
from calib.detect import detect_one
from calib.observe import DetectSettings, detect_frames, skip_kind
from calib.pnp.observe import detect_mark_frames
from calib.render import MarkSpec, homography_from_pose, render_marks

SIZE = (640, 512)  # large enough for the half-resolution search (>= 400 px)


def _render(center=(320.4, 255.7), px=6.0, angle=23.0):
    h = homography_from_pose(center, px, angle)
    return render_marks(SIZE, [MarkSpec("tag36h11", 0, 10.0, h)], seed=3,
                        blur_sigma=1.0, noise_sigma=2.0)


def _failing_refine(monkeypatch, n_fail):
    """refine_edges that fails its first ``n_fail`` calls (as it does from a half-resolution
    quad that is too far off); returns the list of the corners it was called with."""
    real = det.refine_edges
    calls = []

    def fake(gray8, corners, n_cells, **kw):
        calls.append(np.array(corners, dtype=float))
        fit = real(gray8, corners, n_cells, **kw)
        if len(calls) <= n_fail:
            return det.refine.EdgeFit(np.asarray(corners, float), False, np.nan, np.nan, np.nan)
        return fit

    monkeypatch.setattr(det, "refine_edges", fake)
    return calls


def test_failed_refinement_at_half_resolution_is_retried_at_full(monkeypatch):
    r = _render()
    truth = r.marks[0].center
    calls = _failing_refine(monkeypatch, 1)
    d = detect_one(r.image, tag_id=0)
    assert d.refined  # it was returned unrefined (the half-resolution quad) before the fix
    assert np.linalg.norm(d.center - truth) < 0.05
    assert np.isfinite(d.sharpness) and np.isfinite(d.edge_rms)
    assert len(calls) == 2  # the half-resolution quad, then the full-resolution one
    # the retry started from a different (full-resolution) quad
    assert not np.allclose(calls[0], calls[1], atol=1e-9)


def test_unrefinable_mark_is_flagged_and_not_used_as_a_measurement(monkeypatch):
    r = _render()
    _failing_refine(monkeypatch, 10**6)
    d = detect_one(r.image, tag_id=0)
    assert not d.refined and np.isnan(d.sharpness) and np.isnan(d.edge_rms)
    frames, avg = detect_frames([r.image], ["f0.png"], DetectSettings(tag_id=0))
    assert avg is None
    assert not frames[0].ok and frames[0].center is None
    assert "f0.png" in frames[0].error and "refined" in frames[0].error
    assert skip_kind(frames[0].error) == "not refined"


def test_unrefined_frames_are_skipped_among_good_ones(monkeypatch):
    r = _render()
    real = det.refine_edges
    n = {"calls": 0}

    def fail_second_image(gray8, corners, n_cells, **kw):  # every call of the 2nd image
        n["calls"] += 1
        fit = real(gray8, corners, n_cells, **kw)
        if int(gray8[0, 0]) == 255:
            return det.refine.EdgeFit(np.asarray(corners, float), False, np.nan, np.nan, np.nan)
        return fit

    monkeypatch.setattr(det, "refine_edges", fail_second_image)
    bad = r.image.copy()
    bad[0, 0] = 255
    good = r.image.copy()
    good[0, 0] = min(int(good[0, 0]), 254)
    frames, avg = detect_frames([good, bad], ["a.png", "b.png"], DetectSettings(tag_id=0))
    assert [f.ok for f in frames] == [True, False]
    assert avg.n == 1
    assert np.linalg.norm(avg.center - r.marks[0].center) < 0.05


@pytest.mark.parametrize("flip", [False, True])
def test_pick_and_place_mark_frames_retry_and_skip(monkeypatch, flip):
    r = _render()
    img = np.ascontiguousarray(r.image[:, ::-1]) if flip else r.image
    truth = np.array([SIZE[0] - 1 - r.marks[0].center[0], r.marks[0].center[1]]) if flip \
        else r.marks[0].center
    _failing_refine(monkeypatch, 1)
    frames, c, _ = detect_mark_frames([img], ["f"], DetectSettings(tag_id=0), flip=flip)
    assert frames[0].ok and np.linalg.norm(np.asarray(c) - truth) < 0.05
    monkeypatch.undo()
    _failing_refine(monkeypatch, 10**6)
    frames, c, _ = detect_mark_frames([img], ["f"], DetectSettings(tag_id=0), flip=flip)
    assert c is None and not frames[0].ok and skip_kind(frames[0].error) == "not refined"


def test_rendered_frame_whose_half_resolution_quad_cannot_be_refined():
    # found by a search over rendered poses: the edge fit from the half-resolution quad
    # fails (that quad's centre is 1.5 px off); the full-resolution quad refines
    h = homography_from_pose((277.46998630248754, 288.9347633212078), 5.34445328054546,
                             44.90878070763134)
    r = render_marks(SIZE, [MarkSpec("tag36h11", 0, 10.0, h)], seed=67, blur_sigma=1.0,
                     noise_sigma=2.0)
    truth = r.marks[0].center
    kw = dict(family="tag36h11", backend="opencv", tag_id=0, undistorter=None,
              refine="edges")
    half = det._detect(r.image, fast=True, **kw)  # what detect_one returned before the fix
    assert len(half) == 1 and not half[0].refined
    assert np.linalg.norm(half[0].center - truth) > 1.0
    d = detect_one(r.image, tag_id=0)
    assert d.refined
    assert np.linalg.norm(d.center - truth) < 0.05
