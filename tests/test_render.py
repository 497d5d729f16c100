"""Renderer: exact geometry, pixel convention, sensor model."""

from __future__ import annotations

import numpy as np
import pytest

from calib.errors import InvalidInputError
from calib.render import (
    MarkSpec,
    camera_model,
    distort_points,
    homography_from_pose,
    render_marks,
    undistort_points_exact,
)

CLEAN = dict(blur_sigma=0.0, noise_sigma=0.0, shot_noise=False)


def _spec(center=(320.0, 256.0), px_per_mm=10.0, angle=0.0, **kw):
    return MarkSpec("tag36h11", 0, 10.0, homography_from_pose(center, px_per_mm, angle, **kw))


def test_truth_is_the_homography_image_of_the_mark_corners_in_fixed_order():
    r = render_marks((640, 512), [_spec((320.25, 250.5), 10.0)], **CLEAN)
    t = r.marks[0]
    expected = np.array([[270.25, 200.5], [370.25, 200.5], [370.25, 300.5], [270.25, 300.5]])
    np.testing.assert_allclose(t.corners, expected, atol=1e-9)
    np.testing.assert_allclose(t.center, [320.25, 250.5], atol=1e-9)


def test_pixel_centres_are_integers_opencv_convention():
    # left border edge at x = 270.25: pixel 270 spans [269.5, 270.5] and is 25 % black
    r = render_marks((640, 512), [_spec((320.25, 250.0), 10.0)], bit_depth=16, **CLEAN)
    img = r.image.astype(float) / 257.0
    row = img[250]
    white, black = 200.0, 30.0
    black_fraction = (white - row[270]) / (white - black)
    assert black_fraction == pytest.approx(0.25, abs=0.005)
    assert row[269] == pytest.approx(white, abs=0.01)
    assert row[271] == pytest.approx(black, abs=0.01)


@pytest.mark.parametrize("frac", [0.1, 0.38, 0.49, 0.62, 0.9])
def test_axis_aligned_edge_area_is_exact_at_any_sub_pixel_phase(frac):
    r = render_marks((640, 512), [_spec((320.0 + frac, 250.0), 10.0)], bit_depth=16, **CLEAN)
    row = r.image[205, 255:278].astype(float) / 257.0  # through the black border only
    q = (row - 30.0) / 170.0  # 1 white ... 0 black
    # sum of white fractions left of the edge = edge position - (255 - 0.5)
    edge = 254.5 + q.sum()
    assert edge == pytest.approx(270.0 + frac, abs=0.003)


def test_rotated_edge_area_matches_truth_along_a_row():
    r = render_marks((640, 512), [_spec((320.3, 256.2), 10.0, 30.0)], bit_depth=16, **CLEAN)
    t = r.marks[0]
    tl, bl = t.corners[0], t.corners[3]
    y = int(round(0.5 * (tl[1] + bl[1])))
    x_edge = tl[0] + (y - tl[1]) * (bl[0] - tl[0]) / (bl[1] - tl[1])
    x0 = int(x_edge) - 6
    row = r.image[y, x0 : x0 + 12].astype(float) / 257.0
    q = (row - 30.0) / 170.0
    # the row integrates a slanted edge: mean position over the pixel's height is x_edge
    assert x0 - 0.5 + q.sum() == pytest.approx(x_edge, abs=0.01)


def test_mark_plane_y_axis_points_down_as_printed():
    r = render_marks((640, 512), [_spec((320.0, 256.0), 10.0)], **CLEAN)
    corners = r.marks[0].corners
    assert corners[3, 1] > corners[0, 1]  # bottom-left below top-left
    assert corners[1, 0] > corners[0, 0]  # top-right right of top-left


def test_perspective_centre_is_not_the_corner_mean():
    spec = _spec((320.0, 256.0), 10.0, 10.0, tilt_x_deg=35.0, tilt_y_deg=20.0, focal_px=600.0)
    t = render_marks((640, 512), [spec], **CLEAN).marks[0]
    np.testing.assert_allclose(t.center, [320.0, 256.0], atol=1e-9)
    assert np.linalg.norm(t.corners.mean(axis=0) - t.center) > 0.5


def test_noise_has_the_requested_read_and_shot_noise():
    big = render_marks((400, 300), [], noise_sigma=3.0, shot_noise=False, seed=0,
                       background=120).image.astype(float)
    assert big.std() == pytest.approx(3.0, rel=0.05)
    shot = render_marks((400, 300), [], noise_sigma=0.0, shot_noise=True, seed=0,
                        background=160, electrons_per_dn=10.0).image.astype(float)
    assert shot.std() == pytest.approx(np.sqrt(16.0), rel=0.05)


def test_seed_makes_noise_reproducible():
    a = render_marks((200, 100), [_spec((100, 50), 3.0)], seed=5).image
    b = render_marks((200, 100), [_spec((100, 50), 3.0)], seed=5).image
    c = render_marks((200, 100), [_spec((100, 50), 3.0)], seed=6).image
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_gain_offset_and_vignetting():
    flat = render_marks((401, 301), [], gain=0.5, offset=10.0, vignetting=0.2, **CLEAN).image
    assert flat[150, 200] == 110  # 10 + 0.5 * 200 at the centre
    assert flat[0, 0] == round(10 + 0.5 * 200 * 0.8)


def test_sixteen_bit_output_scales_by_257():
    a = render_marks((100, 80), [_spec((50, 40), 3.0)], **CLEAN)
    b = render_marks((100, 80), [_spec((50, 40), 3.0)], bit_depth=16, **CLEAN)
    assert b.image.dtype == np.uint16
    np.testing.assert_allclose(b.image / 257.0, a.image, atol=0.51)


def test_radial_distortion_truth_and_inverse():
    r = render_marks((640, 512), [_spec((500.0, 400.0), 6.0)], radial_k1=-0.08, **CLEAN)
    k, d = camera_model((640, 512), -0.08)
    np.testing.assert_allclose(r.camera_matrix, k)
    np.testing.assert_allclose(r.dist_coeffs, d)
    t = r.marks[0]
    np.testing.assert_allclose(t.center_ideal, [500.0, 400.0], atol=1e-9)
    np.testing.assert_allclose(t.center, distort_points(t.center_ideal, k, -0.08), atol=1e-9)
    np.testing.assert_allclose(undistort_points_exact(t.corners, k, -0.08), t.corners_ideal,
                               atol=1e-6)


def test_radial_distortion_agrees_with_opencv_model():
    import cv2

    k, d = camera_model((640, 512), 0.05)
    pts = np.array([[10.0, 20.0], [600.0, 480.0], [320.0, 100.0]])
    ours = distort_points(pts, k, 0.05)
    und = cv2.undistortPoints(ours.reshape(-1, 1, 2), k, d, None, None, k,
                              (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12))
    np.testing.assert_allclose(und.reshape(-1, 2), pts, atol=1e-6)


def test_marks_close_together_render_as_the_sum_of_each_alone():
    # blur is linear: two marks 8 px apart render as each alone, minus the common paper;
    # overlapping blur windows used to blur the gap twice and cut it at a window border
    kw = dict(blur_sigma=1.5, bit_depth=16, noise_sigma=0.0, shot_noise=False)
    a = _spec((200.0, 200.0), 10.0)
    b = _spec((308.0, 200.0), 10.0)
    both = render_marks((512, 400), [a, b], **kw).image / 257.0
    alone = (render_marks((512, 400), [a], **kw).image / 257.0
             + render_marks((512, 400), [b], **kw).image / 257.0 - 200.0)
    np.testing.assert_allclose(both, alone, atol=0.01)


def test_mark_partly_outside_the_frame_renders():
    r = render_marks((200, 200), [_spec((5.0, 190.0), 5.0)], **CLEAN)
    assert r.image.min() < 100


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(bit_depth=12), "bit_depth"),
        (dict(supersample=0), "supersample"),
        (dict(noise_sigma=-1.0), "noise_sigma"),
        (dict(noise_sigma=float("nan")), "noise_sigma must be a finite number, got nan"),
        (dict(blur_sigma=float("nan")), "blur_sigma must be a finite number"),
        (dict(gain=float("nan")), "gain must be a finite number"),
        (dict(offset=float("inf")), "offset must be a finite number, got inf"),
        (dict(vignetting=float("nan")), "vignetting must be a finite number"),
        (dict(radial_k1=float("nan")), "radial_k1 must be a finite number"),
        (dict(background=float("nan")), "background must be a finite number"),
        (dict(electrons_per_dn=0.0), "electrons_per_dn must be > 0, got 0.0"),
    ],
)
def test_bad_options_raise(kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        render_marks((100, 100), [], **kwargs)


def test_non_finite_mark_size_and_pose_raise():
    h = homography_from_pose((50, 50), 3.0)
    with pytest.raises(InvalidInputError, match="size_mm must be > 0 and finite, got inf"):
        render_marks((100, 100), [MarkSpec("tag36h11", 0, float("inf"), h)])
    with pytest.raises(InvalidInputError, match=r"finite numbers, got center_px=\[nan, 0\.0\]"):
        homography_from_pose((float("nan"), 0.0), 3.0)


def test_unknown_family_and_id_raise():
    h = homography_from_pose((50, 50), 3.0)
    with pytest.raises(InvalidInputError, match="unknown marker family 'tag99h1'"):
        render_marks((100, 100), [MarkSpec("tag99h1", 0, 10.0, h)])
    with pytest.raises(InvalidInputError, match="out of range for family tag16h5"):
        render_marks((100, 100), [MarkSpec("tag16h5", 30, 10.0, h)])
    with pytest.raises(InvalidInputError, match="not available in OpenCV"):
        render_marks((100, 100), [MarkSpec("tagStandard41h12", 0, 10.0, h)])


def _cv_lens(k1=-0.08, k2=0.02, p1=4e-4, p2=-3e-4, f=700.0, cx=330.0, cy=250.0):
    from calib.lens import Lens

    return Lens(f, f, cx, cy, k1=k1, k2=k2, p1=p1, p2=p2)


def test_lens_truth_is_the_lens_image_of_the_ideal_mark():
    lens = _cv_lens()
    r = render_marks((640, 512), [_spec((520.0, 400.0), 6.0, 20.0)], lens=lens, **CLEAN)
    t = r.marks[0]
    np.testing.assert_allclose(t.center_ideal, [520.0, 400.0], atol=1e-9)
    np.testing.assert_allclose(t.corners, lens.distort(t.corners_ideal), atol=1e-9)
    np.testing.assert_allclose(t.center, lens.distort(t.center_ideal), atol=1e-9)
    # and OpenCV's own projection of the ideal corners agrees
    import cv2

    k = lens.camera_matrix
    n = np.column_stack([(t.corners_ideal - k[:2, 2]) / k[0, 0], np.ones(4)])
    cvp, _ = cv2.projectPoints(n, np.zeros(3), np.zeros(3), k, lens.dist_coeffs)
    np.testing.assert_allclose(t.corners, cvp.reshape(4, 2), atol=1e-9)
    assert np.linalg.norm(t.center - t.center_ideal) > 2.0
    np.testing.assert_allclose(r.camera_matrix, lens.camera_matrix)
    np.testing.assert_allclose(r.dist_coeffs, lens.dist_coeffs)


def test_lens_image_is_the_ideal_image_seen_through_the_lens():
    # sample the lens render at distort(p): it must equal the ideal render at p
    import cv2

    lens = _cv_lens()
    spec = _spec((500.0, 380.0), 6.0, 10.0)
    opts = dict(blur_sigma=0.0, noise_sigma=0.0, shot_noise=False, bit_depth=16, supersample=4)
    ideal = render_marks((640, 512), [spec], **opts).image.astype(np.float32)
    bent = render_marks((640, 512), [spec], lens=lens, **opts).image.astype(np.float32)
    ys, xs = np.mgrid[350:410, 470:530].astype(np.float64)
    d = lens.distort(np.stack([xs, ys], axis=-1)).astype(np.float32)
    through = cv2.remap(bent, d[..., 0], d[..., 1], cv2.INTER_LINEAR)
    # bilinear resampling of hard edges differs pixel by pixel; the means agree closely
    # and the black area is where the ideal image has it
    assert abs(float(through.mean() - ideal[350:410, 470:530].mean())) < 0.01 * 257 * 170
    black = ideal[350:410, 470:530] < 40 * 257
    assert np.mean(through[black] < 100 * 257) > 0.97


def test_identity_lens_renders_as_no_lens():
    lens = _cv_lens(0.0, 0.0, 0.0, 0.0)
    a = render_marks((320, 256), [_spec((160.3, 128.6), 5.0, 12.0)], seed=1)
    b = render_marks((320, 256), [_spec((160.3, 128.6), 5.0, 12.0)], lens=lens, seed=1)
    assert np.abs(a.image.astype(int) - b.image.astype(int)).max() <= 1


def test_lens_and_radial_k1_are_exclusive():
    with pytest.raises(InvalidInputError, match="not both"):
        render_marks((64, 64), [], lens=_cv_lens(), radial_k1=0.01)
