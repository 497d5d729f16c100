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
