"""Image sources: the simulated camera renders where the stage really is; folder and OpenCV."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.camera import CameraError, FolderCamera, OpenCVCamera, SimCamera
from calib.detect import detect_one
from calib.transform import Transform2D

TRUTH = Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="pixel",
                                 scale=0.01, mirrored=True)
RENDER = {"blur_sigma": 1.2, "noise_sigma": 2.0, "supersample": 2}


def sim(pose: list, **kw: object) -> SimCamera:
    opts = {"truth": TRUTH, "mode": "fixed_camera", "family": "tag36h11", "tag_id": 3,
            "size_mm": 2.0, "render_options": RENDER, **kw}
    cam = SimCamera(lambda: pose[0], **opts)  # type: ignore[arg-type]
    cam.open()
    return cam


def centre(img: np.ndarray, tag_id: int = 3) -> np.ndarray:
    return detect_one(img, family="tag36h11", tag_id=tag_id).center


def test_mark_appears_where_the_truth_maps_the_true_stage_position() -> None:
    pose = [(106.0, 105.0, None)]
    cam = sim(pose)
    for s in [(106.0, 105.0), (102.5, 108.0), (110.5, 101.5)]:
        pose[0] = (*s, None)
        img = cam.capture(1, tag=0)[0]
        assert img.shape == (1024, 1280) and img.dtype == np.uint8
        expected = TRUTH.inverse().apply(np.array(s))
        np.testing.assert_allclose(cam.last_truth[0].center, expected, atol=1e-9)
        np.testing.assert_allclose(centre(img), expected, atol=0.05)


def test_the_mark_turns_about_the_theta_axis_at_its_offset() -> None:
    offset = np.array([0.8, 0.5])
    s = np.array([106.4, 104.9])
    pose = [(*s, 0.0)]
    cam = sim(pose, mark_offset=offset)
    for th in (0.0, 45.0, -90.0):
        pose[0] = (*s, th)
        cam.capture(1, tag=1)
        r = np.radians(th)
        rot = np.array([[np.cos(r), -np.sin(r)], [np.sin(r), np.cos(r)]])
        # in the fitted stage frame the mark sits at s at θ = 0 and circles s - offset
        expected = TRUTH.inverse().apply(s - offset + rot @ offset)
        np.testing.assert_allclose(cam.last_truth[0].center, expected, atol=1e-9)


def test_camera_on_stage_sees_the_fixed_mark_move_against_the_stage() -> None:
    head = Transform2D.from_xytheta(-6.4, 5.12, 0.0, target="head", source="pixel",
                                    scale=0.01, mirrored=True)
    pose = [(150.0, 100.0, None)]
    cam = sim(pose, truth=head, mode="camera_on_stage", fixed_mark_xy=(150.0, 100.0))
    a = centre(cam.capture(1, tag=0)[0])
    pose[0] = (151.0, 100.0, None)
    b = centre(cam.capture(1, tag=1)[0])
    # the stage (and camera) moves +1 mm in x: the mark moves -100 px in u
    np.testing.assert_allclose(b - a, [-100.0, 0.0], atol=0.05)


def test_the_printed_side_faces_the_camera_so_the_tag_decodes() -> None:
    for mirrored in (True, False):
        truth = Transform2D.from_xytheta(100.0, 110.0, 0.0, target="stage", source="pixel",
                                         scale=0.01, mirrored=mirrored)
        # the image covers y 110..120 mm (not mirrored, v grows with y) or 100..110 mm
        pose = [(106.0, 105.0 if mirrored else 115.0, None)]
        cam = sim(pose, truth=truth)
        img = cam.capture(1, tag=0)[0]
        assert detect_one(img, family="tag36h11", tag_id=3).id == 3


def test_frames_are_reproducible_per_point_and_independent_between_frames() -> None:
    pose = [(106.0, 105.0, None)]
    a = sim(pose, seed=5).capture(2, tag=7)
    b = sim(pose, seed=5).capture(2, tag=7)
    c = sim(pose, seed=5).capture(1, tag=8)
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], a[1])
    assert not np.array_equal(a[0], c[0])


def test_windowed_frames_have_the_noise_of_the_full_renderer() -> None:
    pose = [(106.0, 105.0, None)]
    fast = sim(pose).capture(6, tag=0)
    # vignetting forces the full-frame renderer; 1e-9 leaves the image unchanged
    full = sim(pose, render_options={**RENDER, "vignetting": 1e-9}).capture(6, tag=0)
    cf = np.array([centre(i) for i in fast])
    cu = np.array([centre(i) for i in full])
    np.testing.assert_allclose(cf.mean(0), cu.mean(0), atol=0.01)
    # paper and ink noise: same mean and spread in a patch of paper next to the mark
    u, v = np.round(TRUTH.inverse().apply([106.0, 105.0])).astype(int)
    pf = np.array([i[v - 140:v - 120, u - 10:u + 10] for i in fast], dtype=float)
    pu = np.array([i[v - 140:v - 120, u - 10:u + 10] for i in full], dtype=float)
    assert abs(pf.mean() - pu.mean()) < 0.5
    assert pf.std() == pytest.approx(pu.std(), rel=0.15)


def test_exposure_is_accounted_per_frame() -> None:
    pose = [(106.0, 105.0, None)]
    cam = sim(pose, exposure_s=0.001)
    cam.capture(3, tag=0)
    assert cam.exposure_accounted_s == pytest.approx(0.003)


def test_mark_out_of_view_gives_a_frame_without_it() -> None:
    pose = [(50.0, 50.0, None)]
    img = sim(pose).capture(1, tag=0)[0]
    assert img.shape == (1024, 1280)
    from calib.errors import NoMarkError

    with pytest.raises(NoMarkError):
        centre(img)


def write_images(folder: Path, n: int) -> list[np.ndarray]:
    folder.mkdir(parents=True, exist_ok=True)
    imgs = [np.full((8, 10), 10 * i, np.uint8) for i in range(n)]
    for i, img in enumerate(imgs):
        cv2.imwrite(str(folder / f"img_{i:02d}.png"), img)
    (folder / "notes.txt").write_text("not an image")
    return imgs


def test_folder_camera_replays_images_in_name_order(tmp_path: Path) -> None:
    imgs = write_images(tmp_path / "f", 3)
    cam = FolderCamera(tmp_path / "f")
    got = cam.capture(2) + cam.capture(1)
    for a, b in zip(got, imgs, strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(CameraError, match="out of images after 3"):
        cam.capture(1)


def test_folder_camera_without_images_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(CameraError, match="no images"):
        FolderCamera(tmp_path).open()
    with pytest.raises(CameraError, match="not a folder"):
        FolderCamera(tmp_path / "nope").open()


def test_opencv_camera_reads_an_image_sequence_url(tmp_path: Path) -> None:
    imgs = write_images(tmp_path / "seq", 4)
    cam = OpenCVCamera(str(tmp_path / "seq" / "img_%02d.png"), flush_frames=1)
    with cam:
        got = cam.capture(2)
    assert len(got) == 2 and got[0].ndim == 2
    np.testing.assert_array_equal(got[0], imgs[1])  # the first frame was flushed
    assert cam.id.startswith("opencv:")


def test_opencv_camera_that_cannot_open_names_the_device(tmp_path: Path) -> None:
    cam = OpenCVCamera(str(tmp_path / "missing_%02d.png"))
    with pytest.raises(CameraError, match="missing_%02d.png.*cannot open"):
        cam.open()


def test_a_lens_moves_the_mark_where_the_lens_maps_the_ideal_pixel() -> None:
    from calib.lens import Lens

    lens = Lens.nominal((1280, 1024), k1=-0.08, k2=0.02, p1=4e-4, p2=-3e-4, cx=650.0)
    pose = [(102.0, 108.5, None)]  # near the field corner: ~10 px of distortion
    cam = sim(pose, lens=lens)
    img = cam.capture(1, tag=0)[0]
    ideal = TRUTH.inverse().apply(np.array(pose[0][:2]))
    t = cam.last_truth[0]
    np.testing.assert_allclose(t.center_ideal, ideal, atol=1e-9)
    np.testing.assert_allclose(t.center, lens.distort(ideal), atol=1e-9)
    assert np.linalg.norm(t.center - ideal) > 5.0
    d = detect_one(img, family="tag36h11", tag_id=3, lens=lens)
    np.testing.assert_allclose(d.center, t.center, atol=0.05)
    np.testing.assert_allclose(d.corners, t.corners, atol=0.1)
    # the windowed render (principal point shifted into the window) and the full frame agree
    full = sim(pose, lens=lens, render_options={**RENDER, "vignetting": 1e-9})
    full_img = full.capture(1, tag=0)[0]
    np.testing.assert_allclose(full.last_truth[0].corners, t.corners, atol=1e-9)
    df = detect_one(full_img, family="tag36h11", tag_id=3, lens=lens)
    np.testing.assert_allclose(df.center, d.center, atol=0.05)
