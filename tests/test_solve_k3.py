"""The solve step with a k3 lens: the corners choose the order, the misfit check names a
model that fixes what it saw, and the calibration says where it extrapolates."""

from __future__ import annotations

import json

import numpy as np
import pytest

import calib
from calib.calibration import Calibration, write_calibration
from calib.fit.shape import TEMPLATE
from calib.lens import Lens
from calib.observe import Observation
from calib.solve import SolveSettings, solve
from tests.test_solve_lens import PLANE, SIZE, lens_obs

K3_LENS = Lens.nominal(SIZE, k1=-0.12, k2=0.03, k3=0.05, p1=2e-4, p2=-1e-4, cx=659.5,
                       cy=501.5)


def _obs(lens: Lens, *, n: int = 10, fill: float = 0.85, seed: int = 0,
         stage_sigma: float = 0.001, px_sigma: float = 0.01) -> list[Observation]:
    """test_solve_lens's grid of marks through a lens, with the marks' raw corners."""
    rng = np.random.default_rng(seed + 1000)
    obs = lens_obs(lens, n=n, fill=fill, seed=seed, stage_sigma=stage_sigma,
                   px_sigma=px_sigma)
    for o in obs:
        ideal = lens.undistort(o.pixel)
        o.corners = lens.distort(ideal + 100.0 * TEMPLATE) + rng.normal(0, 0.015, (4, 2))
    return obs


def _solve(obs, *, remeasure: bool = True, **kw):
    settings = SolveSettings(mark_size_mm=1.0, max_rms_mm=0.02, max_rejected_fraction=0.2,
                             repeatability_mm=kw.pop("repeatability_mm", 0.001), **kw)
    meta = {"truth_transform": PLANE, "truth_lens": K3_LENS}
    # the frames re-measured through the fitted lens are the same synthetic ones: one
    # round with the shape term (what a session's re-measurement gives, without images)
    again = (lambda lens: (obs, [])) if remeasure else None
    return solve(obs, settings, image_size=SIZE, meta=meta, remeasure=again)


def _whole(n: int = 33, m: int = 27) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(0, SIZE[0] - 1, n), np.linspace(0, SIZE[1] - 1, m))
    return np.column_stack([u.ravel(), v.ravel()])


def test_auto_chooses_the_k3_order_from_the_corners_and_the_corners_come_right(tmp_path):
    sol = _solve(_obs(K3_LENS))
    d = sol.data
    assert d["model"] == "lens_similarity_k3" and d["accepted"], d["failed_checks"]
    assert d["lens"]["fitted"][:5] == ["k1", "k2", "p1", "p2", "k3"]
    assert d["lens"]["k3"] == pytest.approx(0.05, abs=0.01) and "k3" in d["lens"]["sigma"]
    orders = {o["order"]: o for o in d["lens"]["shape"]["orders"]}
    assert orders["k2"]["delta_bic"] > 10.0
    assert d["truth"]["map_error_um"]["max"] < 2.0  # the k2 order: ~7 µm at the corners
    p = tmp_path / "calibration.json"
    write_calibration(p, json.loads(json.dumps(d, default=float)))
    cal = calib.load(p)
    w = _whole()
    err = np.hypot(*(cal.pixel_to_stage(w) - PLANE.apply(K3_LENS.undistort(w))).T)
    assert err.max() < 0.002


def test_a_k2_fit_of_a_k3_lens_is_refused_naming_the_k3_model():
    # low noise: the k3 the k2 order leaves is far above it inside the marks' reach (the
    # principal point centred: fixed off it, without the corners, leaves more than k3)
    centred = Lens.nominal(SIZE, k1=-0.12, k2=0.03, k3=0.05, p1=2e-4, p2=-1e-4)
    obs = _obs(centred, n=11, fill=0.95, stage_sigma=1e-4, px_sigma=0.002)
    sol = _solve(obs, model="lens_similarity", remeasure=False, repeatability_mm=1e-4)
    msg = " ".join(sol.failed)
    assert "sixth power of the radius" in msg and "use model lens_similarity_k3" in msg
    assert "use model lens;" not in msg + ";"  # never the model that cannot fix it
    ok = _solve(obs, model="lens_similarity_k3", remeasure=False, repeatability_mm=1e-4)
    assert not ok.failed and ok.data["misfit"]["ok"]


def test_the_calibration_flags_the_extrapolated_zone_and_its_sigma_says_so():
    sol = _solve(_obs(K3_LENS, n=6, fill=0.6))  # sparse: the corners far beyond the marks
    cal = Calibration(json.loads(json.dumps(sol.data, default=float)))
    sm = sol.data["sigma_map"]
    assert {"data_sigma_mm", "model_sigma_mm", "reach_px"} <= set(sm)
    marks = np.array([p["pixel"] for p in sol.data["points"]])
    corners = np.array([[0.0, 0.0], [1279.0, 0.0], [1279.0, 1023.0], [0.0, 1023.0]])
    assert not cal.extrapolated(marks).any() and cal.extrapolated(corners).all()
    located = cal.pixel_to_stage(corners, with_sigma=True)
    np.testing.assert_allclose(located.xy, cal.pixel_to_stage(corners))
    assert located.extrapolated.all()
    data = np.array(sm["data_sigma_mm"])
    # at the corner nodes the σ is the covariance's and the model term, well above it
    assert located.sigma_mm[0] == pytest.approx(np.hypot(data[0, 0], sm["model_sigma_mm"][0][0]))
    assert np.all(located.sigma_mm > 2.0 * data[[0, 0, -1, -1], [0, -1, -1, 0]])
    # inside the reach only the covariance's (nothing added where the marks are)
    centre = np.array([[639.5, 511.5]])
    one = cal.pixel_to_stage([639.5, 511.5], with_sigma=True)
    assert not one.extrapolated and one.sigma_mm == pytest.approx(
        float(sol.result.predict_sigma_parts(centre)[0][0]), rel=0.05)
    # the truth's corner errors are within the predicted σ there
    tr = sol.data["truth"]
    assert all(tr["corner_extrapolated"])
    assert all(e < 2.0 * s for e, s in zip(tr["corner_error_um"], tr["corner_sigma_um"],
                                           strict=True))


def test_an_older_sigma_map_still_loads_and_its_reach_comes_from_the_points():
    d = json.loads(json.dumps(_solve(_obs(K3_LENS), remeasure=False).data, default=float))
    sm = d["sigma_map"]
    old = {k: sm[k] for k in ("u", "v", "sigma_mm")}  # what files before the split hold
    d["sigma_map"] = old
    cal = Calibration(d)
    w = _whole(9, 7)
    np.testing.assert_allclose(cal.predict_sigma(np.column_stack([sm["u"], sm["v"][:1] * 17])),
                               np.array(sm["sigma_mm"])[0], rtol=1e-9)
    marks = np.array([p["pixel"] for p in d["points"] if p["used"] and p["inlier"]])
    assert not cal.extrapolated(marks).any() and cal.extrapolated(w).any()


def test_the_misfit_advice_for_a_lens_fit_is_a_lens_model():
    from calib.misfit import suggestion

    assert suggestion("projective", "lens_similarity") == "lens"  # a tilt: keep the lens
    assert suggestion("affine", "lens_similarity_k3") == "lens_k3"
    assert suggestion("lens_k3", "lens_similarity") == "lens_similarity_k3"
    assert suggestion("lens_k3", "lens") == "lens_k3"
    assert suggestion("lens", "similarity") == "lens"  # a plane fit: as before
    assert suggestion("projective", "affine") == "projective"


def test_the_report_field_plot_hatches_the_extrapolated_zone(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from calib.report import write_report
    from calib.report.plots import _extrapolated_zone

    sol = _solve(_obs(K3_LENS, n=6, fill=0.6))
    p = tmp_path / "calibration.json"
    write_calibration(p, json.loads(json.dumps(sol.data, default=float)))
    html = write_report(p).read_text()
    assert "Hatched: beyond the marks' reach" in html and "fig-sigma" in html
    cal = calib.load(p)
    fig, ax = plt.subplots()
    _extrapolated_zone(ax, cal, np.array([0.0, 1279.0]), np.array([0.0, 1023.0]))
    (patch,) = ax.patches
    assert patch.get_hatch() == "///" and "extrapolated" in patch.get_label()
    # the image with the marks' hull as a hole (wound the other way: not hatched)
    outer, hole = patch.get_path().to_polygons(closed_only=False)

    def area(poly: np.ndarray) -> float:
        return float(np.sum(poly[:, 0] * np.roll(poly[:, 1], -1)
                            - np.roll(poly[:, 0], -1) * poly[:, 1]))

    assert np.ptp(outer, axis=0).tolist() == [1279.0, 1023.0]
    assert area(outer) * area(hole) < 0
    assert {tuple(v) for v in hole} == {tuple(v) for v in np.asarray(cal.data["sigma_map"]
                                                                     ["reach_px"])}
    plt.close(fig)
