"""calibration.json with a lens: schema version 2, exact pixel <-> stage maps, frames."""

from __future__ import annotations

import json

import numpy as np
import pytest

import calib
from calib.calibration import Calibration, load
from calib.errors import CalibrationFileError, InvalidInputError, UnknownFrameError
from calib.lens import Lens
from calib.transform import Points, Transform2D

SIZE = (1280, 1024)
LENS = Lens.nominal(SIZE, k1=-0.09, k2=0.025, p1=4e-4, p2=-3e-4)
PLANE = Transform2D.from_xytheta(100.0, 110.0, 0.7, target="stage", source="undistorted",
                                 scale=0.01, mirrored=True)


def lens_data(lens: Lens | None = LENS, *, mode: str = "fixed_camera",
              version: int = 2) -> dict:
    frame = "stage" if mode == "fixed_camera" else "head"
    source = "pixel" if lens is None else "undistorted"
    t = Transform2D(PLANE.matrix, target=frame, source=source)
    d = {
        "schema": "calib.calibration", "schema_version": version,
        "created": "2026-12-15T11:00:00+00:00",
        "mount": {"mode": mode, "fixed_mark_xy": [5.0, 6.0]},
        "model": "lens" if lens is not None else "similarity", "mirrored": True,
        "transforms": {f"{frame}_T_{source}": t.to_dict()},
        "params": {"x": 100.0, "y": 110.0, "theta_deg": 0.7, "scale": 0.01},
        "sigma": {"x": 1e-4, "y": 1e-4, "theta_deg": 1e-3, "scale": 1e-7},
        "camera": {"id": "sim", "image_size": list(SIZE), "intrinsics": None},
    }
    if version >= 2:
        d["lens"] = None if lens is None else {**lens.to_dict(), "fitted": ["k1", "k2", "p1", "p2"]}
    return {**_REST_OF_THE_FILE, **d, "fit": {**_REST_OF_THE_FILE["fit"],
                                              "matrix": PLANE.matrix.tolist()}}


#: The keys of a complete calibration.json the tests above do not vary (calib.load checks
#: a file against the whole JSON Schema).
_REST_OF_THE_FILE: dict = {
    "calib_version": "test", "cell": {"name": "t", "config_sha256": None, "config_file": None},
    "mark": {"family": "tag36h11", "id": 0, "size_mm": 2.0},
    "param_names": ["x", "y", "theta_deg", "scale"], "cov": None,
    "fit": {"model": "similarity", "matrix": None, "scale": 0.01, "theta_deg": 0.7, "x": 100.0,
            "y": 110.0, "mirrored": True, "rms": 0.001, "max": 0.002, "n_points": 0,
            "n_rejected": 0, "sigma": {}},
    "residuals": {"rms_mm": 0.001, "max_mm": 0.002, "loo_rms_mm": None, "loo_max_mm": None,
                  "n_points": 0, "n_inliers": 0, "n_rejected": 0},
    "points": [], "model_comparison": None, "rotation_centre": None, "scale_check": None,
    "sigma_map": None, "skipped": [], "truth": None, "warnings": [],
    "source": {"kind": "session", "folder": None},
}


def whole_image(n: int = 41) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(-0.5, SIZE[0] - 0.5, n), np.linspace(-0.5, SIZE[1] - 0.5, n))
    return np.column_stack([u.ravel(), v.ravel()])


def test_pixel_to_stage_undistorts_then_applies_the_plane_map():
    cal = Calibration(lens_data())
    uv = whole_image()
    np.testing.assert_allclose(cal.pixel_to_stage(uv), PLANE.apply(LENS.undistort(uv)),
                               rtol=0, atol=1e-12)
    # the lens matters: several µm ... tens of µm at the corners
    assert np.max(np.abs(cal.pixel_to_stage(uv) - PLANE.apply(uv))) > 0.1


def test_stage_to_pixel_is_the_exact_inverse_over_the_whole_image():
    cal = Calibration(lens_data())
    uv = whole_image()
    xy = cal.pixel_to_stage(uv)
    np.testing.assert_allclose(cal.stage_to_pixel(xy), uv, rtol=0, atol=1e-8)
    np.testing.assert_allclose(cal.pixel_to_stage(cal.stage_to_pixel(xy)), xy, rtol=0,
                               atol=1e-10)
    p = cal.pixel_to_stage(Points(uv[:3], "pixel"))
    assert isinstance(p, Points) and p.frame == "stage"
    assert cal.pixel_to_stage(uv[0]).shape == (2,)


def test_camera_on_stage_with_a_lens_round_trips():
    cal = Calibration(lens_data(mode="camera_on_stage"))
    uv, s = whole_image(9), np.array([20.0, 30.0])
    xy = cal.pixel_to_stage(uv, stage_xy=s)
    np.testing.assert_allclose(xy, PLANE.apply(LENS.undistort(uv)) + s, atol=1e-12)
    np.testing.assert_allclose(cal.stage_to_pixel(xy, stage_xy=s), uv, atol=1e-8)


def test_matrices_of_raw_pixels_are_refused_with_the_reason():
    cal = Calibration(lens_data())
    with pytest.raises(InvalidInputError, match="lens model: stage_T_pixel is not a matrix"):
        cal.stage_T_pixel  # noqa: B018
    with pytest.raises(UnknownFrameError, match="undistorted"):
        cal.transform_between("stage", "pixel")
    t = cal.transform_between("stage", "undistorted")
    np.testing.assert_allclose(t.matrix, PLANE.matrix)
    np.testing.assert_allclose(cal.undistort(cal.distort(whole_image(5))), whole_image(5),
                               atol=1e-9)


def test_version_1_files_and_calibrations_without_a_lens_still_load(tmp_path):
    for d in (lens_data(None, version=1), lens_data(None, version=2)):
        p = tmp_path / "c.json"
        p.write_text(json.dumps(d))
        cal = load(p)
        assert cal.lens is None
        uv = whole_image(5)
        np.testing.assert_allclose(cal.pixel_to_stage(uv), PLANE.apply(uv), atol=1e-12)
        np.testing.assert_array_equal(cal.undistort(uv), uv)
        assert cal.stage_T_pixel.source == "pixel"
    assert isinstance(calib.load(p), calib.Calibration)


def test_invalid_lens_blocks_are_named():
    d = lens_data()
    del d["lens"]["k2"]
    with pytest.raises(CalibrationFileError, match="lens lacks key.*k2"):
        Calibration(d)
    d = lens_data()
    d["lens"]["fx"] = -1.0
    with pytest.raises(CalibrationFileError, match="lens: .*focal"):
        Calibration(d)
    d = lens_data()
    d["transforms"] = {"stage_T_pixel": d["transforms"]["stage_T_undistorted"]}
    with pytest.raises(CalibrationFileError, match="stage_T_undistorted"):
        Calibration(d)
    d = lens_data(version=1)
    d["lens"] = LENS.to_dict()
    with pytest.raises(CalibrationFileError, match="schema_version 1 has no 'lens'"):
        Calibration(d)


RATIONAL = Lens.nominal(SIZE, k1=-0.2, k2=0.01, k3=-0.003, k4=0.1, k5=-0.02, k6=0.004,
                        p1=3e-4, p2=-2e-4, cx=648.0, cy=505.0)


@pytest.mark.parametrize("lens", [LENS, RATIONAL], ids=["plumb-bob", "rational"])
def test_opencv_yaml_export_reproduces_pixel_to_stage_to_1e_6_mm(tmp_path, lens):
    import tomllib

    import cv2

    from calib.export import export_file, export_text

    p = tmp_path / "calibration.json"
    p.write_text(json.dumps(lens_data(lens)))
    assert load(p).lens == lens  # k4, k5, k6 read back (absent: 0)
    out = export_file(p, "yaml-opencv", tmp_path / "cal.yml")
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    k = fs.getNode("camera_matrix").mat()
    d = fs.getNode("distortion_coefficients").mat()
    plane = fs.getNode("stage_T_undistorted").mat()
    fs.release()
    assert d.shape == ((1, 8) if lens.is_rational else (1, 5))
    uv = whole_image()
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    ideal = cv2.undistortPoints(uv.reshape(-1, 1, 2), k, d, None, None, k, crit)
    xy = cv2.perspectiveTransform(ideal, plane).reshape(-1, 2)
    np.testing.assert_allclose(xy, load(p).pixel_to_stage(uv), rtol=0, atol=1e-6)
    # and the export is a valid intrinsics file for camera.intrinsics
    from calib.detect import Undistorter

    u = Undistorter.from_file(out)
    np.testing.assert_allclose(u.camera_matrix, lens.camera_matrix)
    np.testing.assert_allclose(u.dist_coeffs, lens.dist_coeffs)
    t = tomllib.loads(export_text(p, "toml"))
    np.testing.assert_allclose(t["lens"]["distortion_coefficients"], lens.dist_coeffs)
    assert t["transform"]["name"] == "stage_T_undistorted"
