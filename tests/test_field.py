"""The field of view from the first moves, and the whole-field plan (pure models, no cell)."""

from __future__ import annotations

import numpy as np
import pytest

from calib.field import FieldError, fill_rectangle, probe_field
from calib.lens import Lens
from calib.plan import plan_field_points
from calib.transform import Transform2D

W, H = 1280, 1024
SIDE_MM = 2.0


class Camera:
    """A camera looking at a mark the stage carries: a true map (ideal pixels -> stage), a
    lens; the mark is seen when its outline keeps 1/8 of its side inside the image."""

    def __init__(self, theta_deg=0.7, mirrored=True, lens=None, scale=0.01, x=100.0, y=110.0):
        self.truth = Transform2D.from_xytheta(x, y, theta_deg, target="stage", source="pixel",
                                              scale=scale, mirrored=mirrored)
        self.lens = lens
        self.pos = np.zeros(2)
        self.moves: list[tuple[float, float]] = []

    def move(self, x, y):
        self.pos = np.array([x, y])
        self.moves.append((x, y))

    def outline(self, xy):
        h = SIDE_MM / 2
        sq = np.array([[-h, -h], [h, -h], [h, h], [-h, h]]) + np.asarray(xy)
        t = np.linspace(0, 1, 8, endpoint=False)[:, None, None]
        pts = (sq + t * (np.roll(sq, -1, axis=0) - sq)).reshape(-1, 2)
        ideal = self.truth.inverse().apply(np.vstack([pts, xy]))  # corners first
        return ideal if self.lens is None else self.lens.distort(ideal)

    def look(self):
        raw = self.outline(self.pos)
        pts, c = raw[:-1], raw[-1]
        q = SIDE_MM / self.truth.scale / 8
        if pts[:, 0].min() < q or pts[:, 1].min() < q or pts[:, 0].max() > W - 1 - q \
                or pts[:, 1].max() > H - 1 - q:
            return None
        return c, pts[:4]


class Pattern:
    nx, ny, shuffle, seed, theta_deg, theta_xy = 7, 7, False, 0, [], None


LIMITS = ((0.0, 300.0), (0.0, 200.0))


def _probe(cam, start=(106.4, 104.9), **kw):
    kw.setdefault("limits", LIMITS)
    return probe_field(cam.move, cam.look, start_xy=start, size_wh=(W, H), mark_size_mm=SIDE_MM,
                       **kw)


def _spans(cam, plan):
    out = np.array([cam.outline((p.x, p.y))[:-1] for p in plan if p.kind == "grid"])
    return (np.ptp(out[..., 0]) / W, np.ptp(out[..., 1]) / H,
            all(cam.look_at(p) for p in plan) if hasattr(cam, "look_at") else None)


@pytest.mark.parametrize(("theta", "mirrored", "lens"), [
    (0.7, True, None),
    (30.0, False, None),  # a rotated, unmirrored camera: the grid still fills the image
    (-2.0, True, Lens.nominal((W, H), k1=-0.1, k2=0.01, p1=-6e-4, p2=5e-4)),  # barrel
    (1.0, True, Lens.nominal((W, H), k1=0.1, k2=-0.02, p1=-5e-4, p2=6e-4)),  # pincushion
])
def test_whole_field_plan_fills_the_image_and_keeps_every_mark_in_view(theta, mirrored, lens):
    cam = Camera(theta, mirrored, lens)
    field = _probe(cam, start=cam.truth.apply(np.array([600.0, 480.0])))
    plan = plan_field_points(Pattern, field, limits=LIMITS)
    assert len(plan) == 49 and len(field.probes) <= 14
    for p in plan:  # every planned mark is wholly in view
        cam.move(p.x, p.y)
        assert cam.look() is not None, p
    su, sv, _ = _spans(cam, plan)
    assert 0.86 < su <= 0.92 and 0.86 < sv <= 0.92, (su, sv)


def test_the_search_steps_the_other_way_at_the_stage_limits_and_clips_the_plan():
    cam = Camera()
    start = cam.truth.apply(np.array([640.0, 512.0]))
    limits = ((0.0, start[0] + 1.0), (0.0, 200.0))  # the field's far side is beyond x max
    field = _probe(cam, start=start, limits=limits)
    notes: list[str] = []
    plan = plan_field_points(Pattern, field, limits=limits, notes=notes)
    assert all(x <= limits[0][1] for x, _ in cam.moves)
    assert all(p.x <= limits[0][1] for p in plan)
    assert any("clipped to the stage limits" in n for n in field.notes + notes)


def test_no_mark_at_the_start_is_an_error_naming_the_setting():
    cam = Camera()
    with pytest.raises(FieldError, match="pattern.start_xy"):
        _probe(cam, start=(0.0, 0.0))
    with pytest.raises(FieldError, match="outside the stage limits"):
        _probe(cam, start=(400.0, 0.0))


def test_fill_rectangle_keeps_the_quiet_zone_and_refuses_a_mark_too_large():
    u0, u1, v0, v1 = fill_rectangle((W, H), (110.0, 110.0), 200.0, 1.0)
    assert u0 == pytest.approx(-0.5 + 110 + 25) and u1 == pytest.approx(W - 0.5 - 110 - 25)
    u0, u1, v0, v1 = fill_rectangle((W, H), (110.0, 110.0), 200.0, 0.9)
    assert u1 - u0 == pytest.approx(0.9 * W - 220)
    with pytest.raises(FieldError, match="does not fit"):
        fill_rectangle((300, 300), (140.0, 140.0), 200.0, 0.9)


def test_field_round_trips_through_json():
    import json

    field = _probe(Camera())
    d = json.loads(json.dumps(field.to_dict()))
    assert d["side_px"] == pytest.approx(200.0, rel=1e-6)
    assert d["mm_per_px"] == pytest.approx(0.01, rel=1e-9)
    assert len(d["corner_xy"]) == 4 and d["probes"][0]["kind"] == "start"


@pytest.mark.parametrize("limits", [
    ((12.3456, 300.0), (0.0, 200.0)),  # the field's left side below x min
    ((0.0, 300.0), (108.7654, 200.0)),  # its lower side below y min
    ((0.0, 17.6543), (0.0, 200.0)),  # its right side beyond x max
    ((0.0, 300.0), (0.0, 113.2109)),  # its upper side beyond y max
])
def test_the_search_and_the_plan_never_pass_a_limit_not_even_by_a_rounding(limits):
    # limits that are no multiple of the plan's 1 µm resolution: a point clipped to
    # 12.3456 and rounded to 12.345 would be planned 0.6 µm past it
    cam = Camera(x=7.0, y=116.0)
    field = _probe(cam, start=cam.truth.apply(np.array([640.0, 512.0])), limits=limits)
    notes: list[str] = []
    plan = plan_field_points(Pattern, field, limits=limits, notes=notes)
    (x0, x1), (y0, y1) = limits
    xy = np.array([(p.x, p.y) for p in plan])
    moves = np.array(cam.moves)
    for pts in (moves, xy):
        assert np.all((pts[:, 0] >= x0) & (pts[:, 0] <= x1)), pts[:, 0].min()
        assert np.all((pts[:, 1] >= y0) & (pts[:, 1] <= y1)), pts[:, 1].min()
    assert any("clipped to the stage limits" in n for n in field.notes + notes)
    # on the controller's 1 µm grid (what GRBL reports back), clipped ones included ...
    np.testing.assert_allclose(xy * 1000.0, np.round(xy * 1000.0), rtol=0, atol=1e-6)
    # ... and onto the limit: within the resolution of it, on the inside
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    edge = {0: lo[0] - x0, 1: x1 - hi[0], 2: lo[1] - y0, 3: y1 - hi[1]}
    assert min(edge.values()) < 0.001, edge


def test_the_whole_field_is_visited_row_by_row_of_the_image_in_serpentine_order():
    # a camera turned 30° (image rows are no stage rows) with a barrel lens: each move
    # goes to the next mark along an image row, or one row down at its end
    lens = Lens.nominal((W, H), k1=-0.1, k2=0.01, p1=-6e-4, p2=5e-4)
    cam = Camera(30.0, False, lens)
    field = _probe(cam, start=cam.truth.apply(np.array([600.0, 480.0])))
    plan = plan_field_points(Pattern, field, limits=LIMITS)
    uv = cam.truth.inverse().apply(np.array([(p.x, p.y) for p in plan]))
    rows = uv.reshape(Pattern.ny, Pattern.nx, 2)
    du = np.diff(rows[..., 0], axis=1)  # along each row
    assert np.all(du[0::2] > 0) and np.all(du[1::2] < 0), du  # left to right, then back
    assert np.all(np.diff(rows[:, :, 1].mean(axis=1)) > 0)  # top row first, then down
    assert np.ptp(rows[..., 1], axis=1).max() < 0.1 * H  # a row is a row of the image
    step = np.linalg.norm(np.diff(uv, axis=0), axis=1)
    assert step.max() < 1.1 * max(np.abs(du).max(), np.diff(rows[:, 0, 1]).max())
    assert np.linalg.norm(uv[0] - field.corner_uv[0]) < 30  # from the first corner
