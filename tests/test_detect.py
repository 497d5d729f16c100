"""Detection against rendered ground truth, conventions, inputs and error cases."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.detect import (
    Detection,
    Undistorter,
    average_detections,
    detect,
    detect_one,
    load_image,
    resolve_family,
    to_gray8,
)
from calib.detect.families import known_families, marker_bitmap
from calib.errors import (
    AmbiguousMarkError,
    ConfigError,
    ImageReadError,
    InsufficientDataError,
    InvalidInputError,
    NoMarkError,
    WrongIdError,
)
from calib.render import MarkSpec, homography_from_pose, render_marks

BACKENDS = ["opencv", "apriltag"]
SIZE = (640, 512)


def _render(center=(320.4, 255.7), px=12.0, angle=23.0, *, family="tag36h11", tag_id=0,
            tilt=(0.0, 0.0), seed=0, **kw):
    h = homography_from_pose(center, px, angle, tilt_x_deg=tilt[0], tilt_y_deg=tilt[1])
    kw.setdefault("blur_sigma", 1.0)
    kw.setdefault("noise_sigma", 2.0)
    return render_marks(SIZE, [MarkSpec(family, tag_id, 10.0, h)], seed=seed, **kw)


# --- families ---------------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "canonical"),
    [
        ("tag36h11", "tag36h11"),
        ("DICT_APRILTAG_36h11", "tag36h11"),
        ("DICT_APRILTAG_36H11", "tag36h11"),
        ("apriltag_25h9", "tag25h9"),
        ("36h11", "tag36h11"),
        ("DICT_4X4_50", "DICT_4X4_50"),
        ("4x4_50", "DICT_4X4_50"),
        ("dict_aruco_original", "DICT_ARUCO_ORIGINAL"),
        ("tagStandard41h12", "tagStandard41h12"),
    ],
)
def test_family_names_accepted_in_either_librarys_spelling(name, canonical):
    assert resolve_family(name).name == canonical


def test_unknown_family_error_lists_the_known_ones():
    with pytest.raises(InvalidInputError, match="unknown marker family 'tag37h11'.*DICT_4X4_50.*"
                       "tag36h11"):
        resolve_family("tag37h11")
    assert "tag36h11" in known_families() and "DICT_6X6_250" in known_families()


def test_marker_bitmap_is_the_official_apriltag_image():
    # tag36h11 id 0 from the AprilTag C library: code and bit layout (tag36h11.c)
    bit_x = [1, 2, 3, 4, 5, 2, 3, 4, 3, 6, 6, 6, 6, 6, 5, 5, 5, 4, 6, 5, 4, 3, 2, 5, 4, 3, 4, 1,
             1, 1, 1, 1, 2, 2, 2, 3]
    bit_y = [1, 1, 1, 1, 1, 2, 2, 2, 3, 1, 2, 3, 4, 5, 2, 3, 4, 3, 6, 6, 6, 6, 6, 5, 5, 5, 4, 6,
             5, 4, 3, 2, 5, 4, 3, 4]
    code = 0x0000000D7E00984B
    official = np.zeros((6, 6), dtype=np.uint8)
    for i in range(36):
        official[bit_y[i] - 1, bit_x[i] - 1] = (code >> (35 - i)) & 1
    bits = marker_bitmap("tag36h11", 0)
    assert bits.shape == (8, 8)
    assert not bits[0].any() and not bits[-1].any() and not bits[:, 0].any()
    np.testing.assert_array_equal(bits[1:-1, 1:-1], official)
    # and OpenCV's own image is that one rotated by 180 degrees
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    cv_img = (d.generateImageMarker(0, 8, borderBits=1) > 127).astype(np.uint8)
    np.testing.assert_array_equal(cv_img[::-1, ::-1], bits)


# --- accuracy against truth ----------------------------------------------------------
SWEEP = [
    # px_per_mm (mark = 10 mm), angle, blur, noise, tilt
    (4.0, 0.0, 0.7, 1.0, (0.0, 0.0)),
    (6.0, 37.0, 1.5, 3.0, (0.0, 0.0)),
    (12.0, 90.0, 1.0, 2.0, (25.0, 0.0)),
    (12.0, 211.0, 2.5, 2.0, (10.0, -20.0)),
    (20.0, 0.0, 1.0, 2.0, (0.0, 0.0)),
    (20.0, 133.0, 0.5, 6.0, (-15.0, 15.0)),
    (30.0, 300.0, 1.0, 2.0, (20.0, 20.0)),
]


@pytest.mark.parametrize("backend", BACKENDS)
def test_centres_match_rendered_truth_over_size_angle_blur_noise_perspective(backend):
    rng = np.random.default_rng(0)
    errors = []
    for px, angle, blur, noise, tilt in SWEEP:
        center = rng.uniform([300, 230], [340, 280])
        r = _render(center, px, angle, tilt=tilt, blur_sigma=blur, noise_sigma=noise,
                    seed=len(errors))
        det = detect_one(r.image, backend=backend, tag_id=0)
        truth = r.marks[0]
        err = det.center - truth.center
        # small marks get a looser bound: the edge carries fewer pixels
        assert np.hypot(*err) < (0.06 if px >= 12 else 0.12), (px, angle, blur, noise, err)
        np.testing.assert_allclose(det.corners, truth.corners, atol=0.25)
        errors.append(err)
    assert np.sqrt(np.mean(np.sum(np.square(errors), axis=1))) < 0.05


@pytest.mark.parametrize("backend", BACKENDS)
def test_mean_of_corners_would_be_biased_under_perspective_but_centre_is_not(backend):
    r = _render((320.0, 256.0), 14.0, 10.0, tilt=(40.0, 25.0), noise_sigma=1.0)
    det = detect_one(r.image, backend=backend)
    t = r.marks[0]
    assert np.linalg.norm(t.corners.mean(axis=0) - t.center) > 0.5
    assert np.linalg.norm(det.center - t.center) < 0.05


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("angle", [0.0, 90.0, 180.0, 270.0, 145.0])
def test_corner_order_is_fixed_for_every_rotation(backend, angle):
    r = _render(angle=angle, noise_sigma=1.0)
    det = detect_one(r.image, backend=backend)
    np.testing.assert_allclose(det.corners, r.marks[0].corners, atol=0.1)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("refine", ["edges", "library"])
def test_half_pixel_convention_matches_opencv(backend, refine):
    # noise-free, sharp, integer centre: a half-pixel slip would be 0.5 px in x and y
    errs = []
    for k, c in enumerate([(300.0, 250.0), (321.0, 262.0), (310.5, 240.5)]):
        r = _render(c, 15.0, 0.0 if k < 2 else 30.0, blur_sigma=0.8, noise_sigma=0.0,
                    shot_noise=False)
        errs.append(detect_one(r.image, backend=backend, refine=refine).center - c)
    mean = np.mean(errs, axis=0)
    assert np.all(np.abs(mean) < (0.02 if refine == "edges" else 0.15)), mean


@pytest.mark.parametrize("family", ["DICT_4X4_50", "DICT_6X6_250", "DICT_ARUCO_ORIGINAL",
                                    "tag25h9"])
def test_opencv_backend_reads_aruco_and_apriltag_dictionaries(family):
    r = _render(family=family, tag_id=7, px=10.0)
    det = detect_one(r.image, family=family, tag_id=7)
    assert det.family == resolve_family(family).name and det.id == 7
    assert det.hamming == 0
    assert np.linalg.norm(det.center - r.marks[0].center) < 0.05


def test_apriltag_backend_refuses_aruco_dictionaries():
    r = _render(family="DICT_4X4_50")
    with pytest.raises(InvalidInputError, match="ArUco dictionary.*backend='opencv'"):
        detect(r.image, family="DICT_4X4_50", backend="apriltag")


def test_quality_figures_are_reported():
    sharp = detect_one(_render(blur_sigma=0.8).image)
    blurred = detect_one(_render(blur_sigma=2.0).image)
    assert sharp.sharpness > blurred.sharpness > 0
    # a Gaussian edge of sigma s has peak slope 1/(s sqrt(2 pi)) (plus pixel averaging)
    assert blurred.sharpness == pytest.approx(1 / np.sqrt(2 * np.pi * (4.0 + 1 / 12)), rel=0.1)
    assert sharp.contrast == pytest.approx(170.0, rel=0.05)
    assert sharp.decision_margin > 20 and sharp.hamming == 0
    at = detect_one(_render().image, backend="apriltag")
    assert at.decision_margin > 20 and at.hamming == 0


# --- filtering and errors ------------------------------------------------------------
def _two_marks(id_a=0, id_b=5):
    ha = homography_from_pose((180.0, 256.0), 10.0, 10.0)
    hb = homography_from_pose((460.0, 256.0), 10.0, -20.0)
    return render_marks(SIZE, [MarkSpec("tag36h11", id_a, 10.0, ha),
                               MarkSpec("tag36h11", id_b, 10.0, hb)], seed=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_filter_by_expected_id(backend):
    r = _two_marks()
    assert [d.id for d in detect(r.image, backend=backend)] == [0, 5]
    det = detect_one(r.image, backend=backend, tag_id=5)
    assert np.linalg.norm(det.center - r.marks[1].center) < 0.05


@pytest.mark.parametrize("backend", BACKENDS)
def test_filtering_by_id_finds_every_copy_a_full_search_finds(backend):
    # a small second copy of the id (14 px) is lost at half resolution: the filter must
    # not change what is found
    big = homography_from_pose((300.0, 256.0), 20.0, 10.0)
    small = homography_from_pose((560.0, 100.0), 1.4, -20.0)
    r = render_marks(SIZE, [MarkSpec("tag36h11", 4, 10.0, big),
                            MarkSpec("tag36h11", 4, 10.0, small)],
                     seed=0, blur_sigma=0.6, noise_sigma=1.0)
    every = detect(r.image, backend=backend)
    assert len(every) == 2
    by_id = detect(r.image, backend=backend, tag_id=4)
    np.testing.assert_array_equal([d.center for d in by_id], [d.center for d in every])


def test_no_mark_error():
    blank = np.full((100, 120), 200, np.uint8)
    with pytest.raises(NoMarkError, match="no tag36h11 mark found in the image array of shape"):
        detect_one(blank)


def test_wrong_id_error_lists_ids_seen():
    with pytest.raises(WrongIdError, match=r"id 3 not found.*ids seen: \[0, 5\]"):
        detect_one(_two_marks().image, tag_id=3)


def test_ambiguous_error_for_two_candidates():
    with pytest.raises(AmbiguousMarkError, match="2 candidate tag36h11 marks"):
        detect_one(_two_marks().image)
    with pytest.raises(AmbiguousMarkError, match="id 4 at"):
        detect_one(_two_marks(4, 4).image, tag_id=4)


@pytest.mark.parametrize("backend", BACKENDS)
def test_ambiguous_error_says_what_to_do_for_both_backends(backend):
    with pytest.raises(AmbiguousMarkError, match=r"id 0 at \(180\.0, 256\.0\), id 5 at "
                       r"\(460\.0, 256\.0\); pass tag_id"):
        detect_one(_two_marks().image, backend=backend)
    with pytest.raises(AmbiguousMarkError, match="the id 4 appears more than once: mask the image"):
        detect_one(_two_marks(4, 4).image, backend=backend, tag_id=4)


@pytest.mark.parametrize("backend", BACKENDS)
def test_no_mark_and_wrong_id_errors_for_both_backends(backend, tmp_path):
    path = tmp_path / "blank.png"
    cv2.imwrite(str(path), np.full((100, 120), 200, np.uint8))
    with pytest.raises(NoMarkError,
                       match=f"no tag36h11 mark found in '.*blank.png' .backend {backend}"):
        detect_one(path, backend=backend, tag_id=0)
    with pytest.raises(WrongIdError, match=r"tag36h11 mark id 3 not found in the image array.*"
                       r"ids seen: \[0, 5\]"):
        detect_one(_two_marks().image, backend=backend, tag_id=3)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(
    ("tag_id", "match"),
    [(587, r"tag id 587 out of range for family tag36h11 \(0\.\.586\)"),
     (-1, r"tag id -1 out of range for family tag36h11 \(0\.\.586\)"),
     ("3", r"tag id must be an integer \(0\.\.586 for family tag36h11\), got '3'"),
     (True, "tag id must be an integer")],
)
def test_tag_id_out_of_the_familys_range_is_an_error_not_no_mark(backend, tag_id, match):
    img = _render().image
    with pytest.raises(InvalidInputError, match=match):
        detect(img, backend=backend, tag_id=tag_id)
    with pytest.raises(InvalidInputError, match=match):
        detect_one(img, backend=backend, tag_id=tag_id)
    assert detect_one(img, backend=backend, tag_id=np.int64(0)).id == 0


def test_bad_backend_and_refinement_options():
    img = np.zeros((10, 10), np.uint8)
    with pytest.raises(InvalidInputError, match="unknown backend 'zbar'"):
        detect(img, backend="zbar")
    with pytest.raises(InvalidInputError, match="unknown refinement 'magic'"):
        detect(img, refine="magic")


def test_missing_empty_and_corrupt_files_name_the_file(tmp_path):
    with pytest.raises(ImageReadError, match="nope.png.*does not exist"):
        load_image(tmp_path / "nope.png")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(ImageReadError, match="empty.png.*empty"):
        detect(tmp_path / "empty.png")
    (tmp_path / "junk.jpg").write_bytes(b"not a jpeg at all")
    with pytest.raises(ImageReadError, match="junk.jpg.*not a readable image"):
        detect_one(str(tmp_path / "junk.jpg"))
    (tmp_path / "frames.png").mkdir()
    with pytest.raises(ImageReadError, match="frames.png.*is a directory"):
        detect(tmp_path / "frames.png")
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), _render().image)
    with open(good, "rb") as fh:
        truncated = fh.read()[:300]
    (tmp_path / "cut.png").write_bytes(truncated)
    with pytest.raises(ImageReadError, match="cut.png.*not a readable image"):
        detect_one(tmp_path / "cut.png")


def test_file_with_unusable_pixels_is_an_image_read_error_naming_it(tmp_path):
    bad = _render().image.astype(np.float32)
    bad[10, 10] = np.nan
    path = tmp_path / "nan.tif"
    assert cv2.imwrite(str(path), bad)
    for call in (detect, detect_one):
        with pytest.raises(ImageReadError, match="nan.tif' cannot be used: image contains NaN"):
            call(path)


def test_unreadable_file_is_an_image_read_error_naming_it(tmp_path, monkeypatch):
    # (the tests may run as root, for whom chmod 000 does not stop reading)
    path = tmp_path / "locked.png"
    cv2.imwrite(str(path), _render().image)

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(np, "fromfile", denied)
    with pytest.raises(ImageReadError, match="locked.png.*cannot be read: Permission denied"):
        load_image(path)


# --- inputs --------------------------------------------------------------------------
@pytest.mark.parametrize("ext", [".png", ".tif", ".bmp", ".jpg"])
def test_file_formats(tmp_path, ext):
    r = _render()
    path = tmp_path / f"frame{ext}"
    cv2.imwrite(str(path), r.image, [cv2.IMWRITE_JPEG_QUALITY, 95] if ext == ".jpg" else [])
    det = detect_one(path)
    assert np.linalg.norm(det.center - r.marks[0].center) < (0.1 if ext == ".jpg" else 0.05)


def test_sixteen_bit_and_colour_inputs(tmp_path):
    r16 = _render(bit_depth=16)
    assert r16.image.dtype == np.uint16
    path = tmp_path / "frame16.png"
    cv2.imwrite(str(path), r16.image)
    assert load_image(path).dtype == np.uint16
    truth = r16.marks[0].center
    assert np.linalg.norm(detect_one(path).center - truth) < 0.05
    twelve_bit = (r16.image >> 4).astype(np.uint16)  # a 12-bit camera stored in 16 bits
    assert np.linalg.norm(detect_one(twelve_bit).center - truth) < 0.05
    colour = cv2.cvtColor(_render().image, cv2.COLOR_GRAY2BGR)
    assert np.linalg.norm(detect_one(colour).center - truth) < 0.05
    assert np.linalg.norm(detect_one(colour[..., :1]).center - truth) < 0.05
    assert np.linalg.norm(detect_one(_render().image.astype(float)).center - truth) < 0.05


_VARIANTS = {
    "fortran-order": lambda g: np.asfortranarray(g),
    "strided-view": lambda g: np.repeat(np.repeat(g, 2, axis=0), 2, axis=1)[::2, ::2],
    "float-0-1": lambda g: g / 255.0,
    "float32-3d-one-channel": lambda g: g[:, :, None].astype(np.float32),
    "int64": lambda g: g.astype(np.int64),
    "big-endian-16-bit": lambda g: (g.astype(np.uint16) * 257).astype(">u2"),
    "bgr": lambda g: cv2.cvtColor(g, cv2.COLOR_GRAY2BGR),
    "bgra": lambda g: cv2.cvtColor(g, cv2.COLOR_GRAY2BGRA),
    "rgb-reversed-view": lambda g: cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)[..., ::-1],
    "bgr-16-bit": lambda g: cv2.cvtColor(g, cv2.COLOR_GRAY2BGR).astype(np.uint16) * 257,
}


@pytest.mark.parametrize("variant", sorted(_VARIANTS))
def test_array_layouts_and_dtypes_give_the_same_centre(variant):
    r = _render()
    ref = detect_one(r.image).center
    arr = _VARIANTS[variant](r.image)
    np.testing.assert_allclose(detect_one(arr).center, ref, atol=0.003)


@pytest.mark.parametrize(("ext", "kind"), [(".png", "bgra"), (".tif", "bgr16"),
                                           (".tif", "float32"), (".bmp", "bgr")])
def test_colour_and_deep_files(tmp_path, ext, kind):
    r = _render()
    g = r.image
    img = {"bgra": cv2.cvtColor(g, cv2.COLOR_GRAY2BGRA),
           "bgr16": cv2.cvtColor(g, cv2.COLOR_GRAY2BGR).astype(np.uint16) * 257,
           "float32": g.astype(np.float32) / 255.0,
           "bgr": cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)}[kind]
    path = tmp_path / f"frame_{kind}{ext}"
    assert cv2.imwrite(str(path), img)
    assert load_image(path).shape == img.shape
    assert np.linalg.norm(detect_one(path).center - r.marks[0].center) < 0.05


def test_to_gray8_rejects_bad_arrays():
    with pytest.raises(InvalidInputError, match="empty"):
        to_gray8(np.zeros((0, 5)))
    with pytest.raises(InvalidInputError, match="shape"):
        to_gray8(np.zeros((4, 4, 2)))
    with pytest.raises(InvalidInputError, match="dtype"):
        to_gray8(np.zeros((4, 4), dtype=bool))


# --- undistortion --------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_undistortion_recovers_ideal_centre(backend):
    r = _render((520.0, 410.0), 10.0, 15.0, radial_k1=-0.12)
    und = Undistorter(r.camera_matrix, r.dist_coeffs)
    t = r.marks[0]
    raw = detect_one(r.image, backend=backend)
    ideal = detect_one(r.image, backend=backend, undistorter=und)
    assert ideal.undistorted and not raw.undistorted
    assert np.linalg.norm(raw.center - t.center_ideal) > 1.0
    assert np.linalg.norm(ideal.center - t.center_ideal) < 0.05
    np.testing.assert_allclose(ideal.corners, t.corners_ideal, atol=0.2)


def test_undistorter_reads_opencv_filestorage_yaml_and_json(tmp_path):
    k = np.array([[800.0, 0, 320], [0, 810.0, 250], [0, 0, 1]])
    d = np.array([[-0.2, 0.05, 0.001, -0.002, 0.0]])
    for name in ("cam.yaml", "cam.json", "cam.xml"):
        fs = cv2.FileStorage(str(tmp_path / name), cv2.FILE_STORAGE_WRITE)
        fs.write("camera_matrix", k)
        fs.write("distortion_coefficients", d)
        fs.release()
        u = Undistorter.from_file(tmp_path / name)
        np.testing.assert_allclose(u.camera_matrix, k)
        np.testing.assert_allclose(u.dist_coeffs, d.ravel())
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps({"camera_matrix": k.tolist(), "dist_coeffs": d.ravel().tolist()}))
    u = Undistorter.from_file(plain)
    pts = np.array([[100.0, 80.0], [600.0, 400.0]])
    distorted = cv2.projectPoints(
        np.column_stack([(pts - k[:2, 2]) / np.diag(k)[:2], np.ones(2)]), np.zeros(3),
        np.zeros(3), k, d)[0].reshape(-1, 2)
    np.testing.assert_allclose(u.undistort_points(distorted), pts, atol=1e-6)
    np.testing.assert_allclose(u.undistort_points(distorted[0]), pts[0], atol=1e-6)


# as written by OpenCV 4's calibration sample (OpenCV 5 writes "%YAML 1.2" instead)
OPENCV4_YAML = """%YAML:1.0
---
calibration_time: "Mon 01 Jan 2024 10:00:00"
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 8.0000000000000000e+02, 0., 320., 0., 8.1e+02, 250., 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -2.0e-01, 5.0e-02, 1.0e-03, -2.0e-03, 0. ]
avg_reprojection_error: 3.1e-01
"""

ROS_YAML = """image_width: 640
image_height: 480
camera_name: cam
camera_matrix:
  rows: 3
  cols: 3
  data: [800.0, 0, 320, 0, 810.0, 250, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.2, 0.05, 0.001, -0.002, 0.0]
"""


@pytest.mark.parametrize("text", [OPENCV4_YAML, ROS_YAML], ids=["opencv4-yaml-1.0", "ros"])
def test_undistorter_reads_hand_kept_yaml_files(tmp_path, text):
    path = tmp_path / "camera.yaml"
    path.write_text(text)
    u = Undistorter.from_file(path)
    np.testing.assert_allclose(u.camera_matrix, [[800.0, 0, 320], [0, 810.0, 250], [0, 0, 1]])
    np.testing.assert_allclose(u.dist_coeffs, [-0.2, 0.05, 0.001, -0.002, 0.0])


@pytest.mark.parametrize(
    ("name", "text", "match"),
    [
        ("empty.yaml", "", "empty.yaml' is empty"),
        ("junk.yaml", "::: garbage [[[\n", "junk.yaml' is not readable as OpenCV FileStorage"),
        ("bad.json", "{not json", "bad.json' is not valid JSON"),
        ("list.json", "[1, 2, 3]", "list.json': expected a JSON object"),
        ("ragged.json", '{"camera_matrix": [[1, 2, 3], [4, 5]], "D": [0, 0, 0, 0]}',
         "ragged.json': key 'camera_matrix'"),
        ("text.json", '{"camera_matrix": "abc", "D": [0, 0, 0, 0]}',
         "text.json': key 'camera_matrix'"),
        ("short.yaml", "%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n"
         "  dt: d\n  data: [1, 2, 3]\ndistortion_coefficients: [0, 0, 0, 0]\n",
         "short.yaml': key 'camera_matrix' .camera matrix. is not a valid matrix"),
        ("nokeys.yaml", "%YAML:1.0\n---\nfoo: 1\n",
         "nokeys.yaml': no camera matrix .expected key 'camera_matrix'; also accepted: "
         "cameraMatrix"),
    ],
)
def test_undistorter_malformed_files_are_config_errors_naming_file_and_key(tmp_path, name, text,
                                                                          match):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        Undistorter.from_file(path)


def test_undistorter_file_errors_name_file_and_key(tmp_path):
    with pytest.raises(ConfigError, match="missing.yaml.*does not exist"):
        Undistorter.from_file(tmp_path / "missing.yaml")
    bad = tmp_path / "nodist.json"
    bad.write_text(json.dumps({"camera_matrix": np.eye(3).tolist()}))
    with pytest.raises(ConfigError, match="nodist.json.*distortion_coefficients"):
        Undistorter.from_file(bad)
    bad.write_text(json.dumps({"camera_matrix": [[1, 2], [3, 4]], "D": [0, 0, 0, 0]}))
    with pytest.raises(ConfigError, match="camera_matrix in .*nodist.json must be"):
        Undistorter.from_file(bad)


# --- averaging -----------------------------------------------------------------------
def test_average_over_frames_reports_scatter():
    frames = [_render(noise_sigma=6.0, seed=s) for s in range(8)]
    dets = [detect_one(f.image) for f in frames]
    avg = average_detections(dets)
    centers = np.array([d.center for d in dets])
    assert avg.n == 8
    np.testing.assert_allclose(avg.center, centers.mean(axis=0), atol=1e-6)
    np.testing.assert_allclose(avg.scatter_xy_px, centers.std(axis=0, ddof=1))
    assert avg.scatter_px == pytest.approx(np.hypot(*centers.std(axis=0, ddof=1)))
    assert 0 < avg.scatter_px < 0.1
    assert np.linalg.norm(avg.center - frames[0].marks[0].center) < 0.03
    assert isinstance(avg.detection, Detection)
    json.dumps(avg.to_dict())


def test_average_of_one_frame_has_undefined_scatter_and_errors():
    det = detect_one(_render().image)
    assert np.isnan(average_detections([det]).scatter_px)
    with pytest.raises(InsufficientDataError, match="at least one"):
        average_detections([])
    other = detect_one(_render(tag_id=3).image)
    with pytest.raises(InvalidInputError, match="one mark"):
        average_detections([det, other])


def test_average_quality_is_the_worst_measured_frame_whatever_the_order():
    from dataclasses import replace

    a = detect_one(_render(blur_sigma=1.0).image)
    b = detect_one(_render(blur_sigma=1.6, seed=1).image)
    failed = replace(a, sharpness=float("nan"), decision_margin=float("nan"), refined=False)
    for order in ([a, b, failed], [failed, a, b], [b, failed, a]):
        avg = average_detections(order).detection
        assert avg.sharpness == pytest.approx(min(a.sharpness, b.sharpness))
        assert avg.decision_margin == pytest.approx(min(a.decision_margin, b.decision_margin))
        assert not avg.refined
    assert np.isnan(average_detections([failed, failed]).detection.sharpness)
    assert average_detections([a, b]).detection.refined


def test_average_refuses_mixed_raw_and_undistorted_or_non_detections():
    r = _render(radial_k1=-0.1)
    raw = detect_one(r.image)
    ideal = detect_one(r.image, undistorter=Undistorter(r.camera_matrix, r.dist_coeffs))
    with pytest.raises(InvalidInputError, match="1 of 2 detections are undistorted"):
        average_detections([raw, ideal])
    with pytest.raises(InvalidInputError, match="item 1 is NoneType"):
        average_detections([raw, None])


def test_detection_to_dict_is_json():
    d = detect_one(_render().image).to_dict()
    assert set(d) >= {"family", "id", "center", "corners", "decision_margin", "hamming",
                      "sharpness", "backend"}
    json.dumps(d)


# --- process hygiene -----------------------------------------------------------------
def test_apriltag_backend_process_exits_cleanly():
    code = (
        "import numpy as np\n"
        "from calib.render import MarkSpec, homography_from_pose, render_marks\n"
        "from calib.detect import detect\n"
        "for s in range(6):\n"
        "    r = render_marks((320, 240), [MarkSpec('tag36h11', s, 10, "
        "homography_from_pose((160, 120), 8.0, 10 * s))], seed=s)\n"
        "    assert len(detect(r.image, backend='apriltag')) == 1\n"
        "    assert len(detect(r.image, backend='opencv')) == 1\n"
        "print('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ok"


@pytest.mark.parametrize("backend", BACKENDS)
def test_half_resolution_search_for_one_id_gives_the_same_centre(backend):
    r = _render(px=15.0)
    by_id = detect_one(r.image, backend=backend, tag_id=0)  # half-resolution quads
    every = detect(r.image, backend=backend)  # full-resolution quads
    assert len(every) == 1
    np.testing.assert_allclose(by_id.center, every[0].center, atol=0.01)
    np.testing.assert_allclose(by_id.center, r.marks[0].center, atol=0.05)


@pytest.mark.parametrize("backend", BACKENDS)
def test_small_mark_missed_at_half_resolution_is_found_at_full(backend):
    from calib.detect import apriltag_backend, opencv_backend

    r = _render(px=1.4, blur_sigma=0.6, noise_sigma=1.0)  # 14 px: lost at half resolution
    fam = resolve_family("tag36h11")
    half = (opencv_backend.detect_raw(r.image, fam, decimate=2) if backend == "opencv"
            else apriltag_backend.detect_raw(r.image, fam, decimate=2.0))
    assert half == []
    det = detect_one(r.image, backend=backend, tag_id=0)
    assert np.linalg.norm(det.center - r.marks[0].center) < 0.1


@pytest.mark.parametrize("backend", BACKENDS)
def test_detection_from_several_threads_matches_sequential(backend):
    from concurrent.futures import ThreadPoolExecutor

    frames = [_render(angle=20.0 * k, seed=k).image for k in range(8)]
    sequential = [detect_one(f, backend=backend).center for f in frames]
    with ThreadPoolExecutor(4) as pool:
        threaded = list(pool.map(lambda f: detect_one(f, backend=backend).center, frames))
    np.testing.assert_array_equal(np.array(threaded), np.array(sequential))


@given(
    angle=st.floats(0, 360), px=st.floats(2, 40), tx=st.floats(-60, 60), ty=st.floats(-60, 60),
    cx=st.floats(-500, 500), cy=st.floats(-500, 500),
)
@settings(max_examples=200, deadline=None)
def test_diagonal_intersection_is_the_homography_image_of_the_centre(angle, px, tx, ty, cx, cy):
    from calib.detect.refine import center_from_corners

    h = homography_from_pose((cx, cy), px, angle, tilt_x_deg=tx, tilt_y_deg=ty, focal_px=800)
    sq = np.array([[-5, -5, 1], [5, -5, 1], [5, 5, 1], [-5, 5, 1.0]]) @ h.T
    corners = sq[:, :2] / sq[:, 2:]
    np.testing.assert_allclose(center_from_corners(corners), [cx, cy], atol=1e-6 * (1 + px))


@pytest.mark.parametrize("backend", BACKENDS)
def test_illumination_gradient_does_not_bias_centre_or_corners(backend):
    # strong vignetting, mark off-centre: about 10 % brighter on one side than the other
    r = _render((520.0, 380.0), 12.0, 30.0, vignetting=0.6, noise_sigma=0.5)
    det = detect_one(r.image, backend=backend)
    assert np.linalg.norm(det.center - r.marks[0].center) < 0.02
    np.testing.assert_allclose(det.corners, r.marks[0].corners, atol=0.05)
