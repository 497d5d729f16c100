"""Detection through a lens: the border is curved in the image, straight in ideal pixels."""

from __future__ import annotations

import numpy as np
import pytest

from calib.detect import (
    Undistorter,
    average_detections,
    detect,
    detect_one,
    refine_detection,
)
from calib.detect.refine import center_from_corners
from calib.errors import InvalidInputError
from calib.lens import Lens
from calib.render import MarkSpec, homography_from_pose, render_marks

SIZE = (1280, 1024)
CLEAN = dict(blur_sigma=1.0, noise_sigma=0.0, shot_noise=False, supersample=2)


def _lens(k1, k2, p1, p2, cx=639.5, cy=511.5, f=1280.0):
    return Lens(f, f, cx, cy, k1=k1, k2=k2, p1=p1, p2=p2)


LENSES = {
    "barrel": _lens(-0.08, 0.02, 4e-4, -3e-4),
    "pincushion": _lens(0.1, -0.02, -5e-4, 6e-4, cx=652.0, cy=498.0),
}
#: Raw image positions of the mark centre: the corners and edges, where the lens bends most.
WHERE = [(190.0, 180.0), (1090.0, 840.0), (1085.0, 185.0), (640.0, 850.0)]


def _render(lens, where, angle=17.0, px=20.0, tilt=(2.0, -3.0), seed=0, **kw):
    c = lens.undistort(np.asarray(where, float))
    h = homography_from_pose(c, px, angle, tilt_x_deg=tilt[0], tilt_y_deg=tilt[1])
    opts = {**CLEAN, **kw}
    return render_marks(SIZE, [MarkSpec("tag36h11", 0, 10.0, h)], lens=lens, seed=seed, **opts)


@pytest.mark.parametrize("name", sorted(LENSES))
def test_centre_through_the_true_lens_is_unbiased_where_the_edges_bend(name):
    lens = LENSES[name]
    err_lens, err_plain = [], []
    for k, where in enumerate(WHERE):
        r = _render(lens, where, angle=17.0 + 31 * k)
        t = r.marks[0]
        d = detect_one(r.image, tag_id=0, lens=lens)
        assert d.lens_refined and d.refined and not d.undistorted
        err_lens.append(np.linalg.norm(d.center - t.center))
        np.testing.assert_allclose(d.corners, t.corners, atol=0.01)
        plain = detect_one(r.image, tag_id=0)
        # the straight-edge fit, corners undistorted afterwards (the old way)
        err_plain.append(np.linalg.norm(
            center_from_corners(lens.undistort(plain.corners)) - t.center_ideal))
    assert max(err_lens) < 0.004, err_lens
    assert max(err_plain) > 0.05, err_plain  # the bias the lens removes


def test_undistorter_results_follow_the_curved_edges_too():
    lens = LENSES["barrel"]
    r = _render(lens, WHERE[0])
    und = Undistorter(lens.camera_matrix, lens.dist_coeffs)  # OpenCV's own maths
    d = detect_one(r.image, tag_id=0, undistorter=und)
    assert d.undistorted and not d.lens_refined
    assert np.linalg.norm(d.center - r.marks[0].center_ideal) < 0.004
    np.testing.assert_allclose(d.corners, r.marks[0].corners_ideal, atol=0.01)


def test_refine_detection_remeasures_recorded_corners_without_decoding():
    lens = LENSES["pincushion"]
    r = _render(lens, WHERE[1], noise_sigma=2.0, shot_noise=True, seed=3)
    t = r.marks[0]
    plain = detect_one(r.image, tag_id=0)
    again = refine_detection(r.image, plain, lens=lens)
    full = detect_one(r.image, tag_id=0, lens=lens)
    assert again.lens_refined and again.id == 0 and again.hamming == plain.hamming
    np.testing.assert_allclose(again.center, full.center, atol=2e-3)
    assert np.linalg.norm(again.center - t.center) < 0.03
    # from the corners a session's point record keeps
    rec = refine_detection(r.image, plain.corners.tolist(), lens=lens, family="tag36h11",
                           tag_id=0)
    np.testing.assert_allclose(rec.center, again.center, atol=1e-9)
    # without a lens it is the plain measurement again
    np.testing.assert_allclose(refine_detection(r.image, plain).center, plain.center, atol=2e-3)


def test_refine_detection_refuses_what_it_cannot_remeasure():
    lens = LENSES["barrel"]
    r = _render(lens, WHERE[2])
    und = Undistorter(lens.camera_matrix, lens.dist_coeffs)
    ideal = detect_one(r.image, tag_id=0, undistorter=und)
    with pytest.raises(InvalidInputError, match="raw image pixels"):
        refine_detection(r.image, ideal, lens=lens)
    with pytest.raises(InvalidInputError, match="family= and tag_id="):
        refine_detection(r.image, ideal.corners, lens=lens)
    with pytest.raises(InvalidInputError, match=r"shape \(4, 2\)"):
        refine_detection(r.image, [[0.0, 1.0]], lens=lens, family="tag36h11", tag_id=0)
    with pytest.raises(InvalidInputError, match="distort"):
        refine_detection(r.image, ideal.corners, lens=object(), family="tag36h11", tag_id=0)


def test_lens_and_undistorter_are_exclusive():
    lens = LENSES["barrel"]
    r = _render(lens, WHERE[3])
    with pytest.raises(InvalidInputError, match="not both"):
        detect(r.image, lens=lens, undistorter=Undistorter(lens.camera_matrix,
                                                           lens.dist_coeffs))


def test_average_of_lens_detections_averages_the_centres():
    lens = LENSES["barrel"]
    frames = [_render(lens, WHERE[0], noise_sigma=2.0, shot_noise=True, seed=s) for s in range(3)]
    dets = [detect_one(f.image, tag_id=0, lens=lens) for f in frames]
    avg = average_detections(dets)
    np.testing.assert_allclose(avg.center, np.mean([d.center for d in dets], axis=0), atol=1e-12)
    assert avg.detection.lens_refined
    with pytest.raises(InvalidInputError, match="through a lens"):
        average_detections([dets[0], detect_one(frames[1].image, tag_id=0)])
    assert dets[0].to_dict()["lens_refined"] is True
