"""Every registered model can be saved: fit -> calibration.json -> calib.load -> pixel_to_stage
-> every export format, and each export maps pixels as the fit does."""

from __future__ import annotations

import json
import tomllib

import cv2
import numpy as np
import pytest

import calib
from calib.calibration import schema_path, write_calibration
from calib.export import FORMATS, export_text
from calib.fit import get_model, model_names
from calib.fit.models.lens import LensModel
from calib.lens import Lens
from calib.observe import Observation
from calib.solve import SolveSettings, solve
from calib.transform import Transform2D

SIZE = (1280, 1024)
LENS = Lens.nominal(SIZE, k1=-0.1, k2=0.02, p1=3e-4, p2=-2e-4, cx=651.5, cy=498.5)


def _truth(name: str, frame: str) -> tuple[Transform2D, Lens | None]:
    """A map the model can represent: the tilt of a projective plane map, a lens for a
    lens model, λ = 1 for rigid."""
    model = get_model(name)
    scale = 1.0 if name == "rigid" else 0.01
    t = Transform2D.from_xytheta(100.0, 110.0, 0.7, target=frame, source="pixel",
                                 scale=scale, mirrored=True)
    if model.plane_projective:
        m = t.matrix.copy()
        m[2, :2] = [4e-6, -3e-6]
        t = Transform2D(m, target=frame, source="pixel")
    return t, (LENS if isinstance(model, LensModel) else None)


def _observations(truth: Transform2D, lens: Lens | None, mode: str) -> list[Observation]:
    rng = np.random.default_rng(1)
    w, h = SIZE
    u, v = np.meshgrid(np.linspace(0.05 * w, 0.95 * w, 9), np.linspace(0.05 * h, 0.95 * h, 9))
    raw = np.column_stack([u.ravel(), v.ravel()])
    tgt = truth.apply(raw if lens is None else lens.undistort(raw))
    tgt = tgt + rng.normal(0, 0.001 * truth.scale / 0.01, tgt.shape)
    mark = np.array([5.0, 7.0])
    stage = tgt if mode == "fixed_camera" else mark - tgt
    return [Observation(i, [f"images/p{i:04d}_f0.png"], raw[i], None, stage[i], stage[i],
                        None, 100.0) for i in range(len(raw))]


@pytest.mark.parametrize("mode", ["fixed_camera", "camera_on_stage"])
@pytest.mark.parametrize("name", model_names())
def test_every_model_is_written_loaded_mapped_and_exported(name, mode, tmp_path):
    frame = "stage" if mode == "fixed_camera" else "head"
    truth, lens = _truth(name, frame)
    obs = _observations(truth, lens, mode)
    settings = SolveSettings(model=name, mode=mode, fixed_mark_xy=(5.0, 7.0),
                             scale=truth.scale if name == "rigid_scale" else None,
                             ransac_mm=None)
    sol = solve(obs, settings, image_size=SIZE)
    assert sol.data["model"] == name
    path = tmp_path / "calibration.json"
    write_calibration(path, sol.data)
    cal = calib.load(path, allow_failed=True)
    assert cal.model == name and (cal.lens is not None) == (lens is not None)

    u, v = np.meshgrid(np.linspace(0, SIZE[0] - 1, 9), np.linspace(0, SIZE[1] - 1, 7))
    whole = np.column_stack([u.ravel(), v.ravel()])
    fitted = sol.result.predict(whole)  # the fitted map, in the fit's target frame
    kw = {} if mode == "fixed_camera" else {"stage_xy": [0.0, 0.0]}
    got = cal.pixel_to_stage(whole, **kw)
    np.testing.assert_allclose(got, fitted, rtol=0, atol=1e-9)  # head + s, s = 0

    # every export: readable by its own reader, and it maps pixels as calibration.json does
    plane = cal.transform.matrix
    ideal = cal.undistort(whole)
    for fmt in FORMATS:
        text = export_text(cal, fmt, allow_failed=True)
        if fmt == "json":
            back = calib.calibration.Calibration(json.loads(text))
            np.testing.assert_allclose(back.pixel_to_stage(whole, **kw), got, atol=1e-12)
        elif fmt == "toml":
            t = tomllib.loads(text)
            np.testing.assert_allclose(t["transform"]["matrix"], plane, rtol=1e-15)
            if lens is not None:
                assert t["lens"]["distortion_coefficients"] == cal.lens.dist_coeffs.tolist()
        else:
            fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
            m = fs.getNode(f"{frame}_T_{cal.transform.source}").mat()
            np.testing.assert_allclose(m, plane, rtol=1e-15)
            if lens is not None:
                k = fs.getNode("camera_matrix").mat()
                d = fs.getNode("distortion_coefficients").mat()
                und = cv2.undistortPoints(whole.reshape(-1, 1, 2), k, d, P=k, criteria=(
                    cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-12)).reshape(-1, 2)
                np.testing.assert_allclose(und, ideal, atol=1e-6)
            fs.release()


def test_the_schema_lists_every_registered_model():
    schema = json.loads(schema_path().read_text(encoding="utf-8"))
    assert set(schema["$defs"]["model"]["enum"]) == set(model_names())
