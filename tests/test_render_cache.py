"""The renderer's lens-field cache: the same images as undistorting every mark's box anew."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from calib import render as R
from calib.errors import InvalidInputError
from calib.lens import Lens, LensError
from calib.render import LensFieldCache, MarkSpec, homography_from_pose, render_marks

SIZE = (640, 512)
CLEAN16 = dict(blur_sigma=1.2, noise_sigma=0.0, shot_noise=False, bit_depth=16)
LENS = Lens.nominal(SIZE, k1=-0.08, k2=0.02, p1=4e-4, p2=-3e-4)


def _spec(center, angle=7.0, px_per_mm=12.0, tag=3):
    return MarkSpec("tag36h11", tag, 8.0, homography_from_pose(center, px_per_mm, angle,
                                                               mirrored=True))


def _reference_upsample(g, ss):
    """The renderer's former broadcast upsampling of a (h+1, w+1, 2) corner field."""
    if ss == 1:
        return g
    f = (np.arange(ss) / ss)[None, None, :, None]
    rows = g[:, :-1, None, :] * (1 - f) + g[:, 1:, None, :] * f
    rows = np.concatenate([rows.reshape(g.shape[0], -1, 2), g[:, -1:, :]], axis=1)
    fy = (np.arange(ss) / ss)[None, :, None, None]
    out = rows[:-1, None, :, :] * (1 - fy) + rows[1:, None, :, :] * fy
    return np.concatenate([out.reshape(-1, rows.shape[1], 2), rows[-1:]], axis=0)


@pytest.fixture(autouse=True)
def _fresh_cache():
    R.LENS_FIELD_CACHE.clear()
    yield
    R.LENS_FIELD_CACHE.clear()


@pytest.mark.parametrize("ss", [1, 2, 3])
def test_upsample32_is_the_broadcast_upsampling_rounded_to_float32(ss):
    rng = np.random.default_rng(ss)
    g = np.cumsum(rng.uniform(0.9, 1.1, size=(41, 37, 2)), axis=0) * 3.1 + 600.0
    ref = _reference_upsample(g, ss).astype(np.float32)
    x, y = R._upsample32(g, ss)
    assert x.shape == y.shape == ((41 - 1) * ss + 1, (37 - 1) * ss + 1)
    np.testing.assert_array_equal(x, ref[..., 0])
    np.testing.assert_array_equal(y, ref[..., 1])


@pytest.mark.parametrize("ss", [1, 2, 4])
def test_cached_render_is_identical_to_undistorting_every_box(ss):
    # marks across tile borders (128 px) and near the image edges, several frames
    rng = np.random.default_rng(ss)
    for _ in range(4):
        c = (rng.uniform(60, SIZE[0] - 60), rng.uniform(60, SIZE[1] - 60))
        specs = [_spec(c, angle=rng.uniform(-60, 60)), _spec((128.3, 255.9), tag=5)]
        a = render_marks(SIZE, specs, lens=LENS, supersample=ss, **CLEAN16)
        b = render_marks(SIZE, specs, lens=LENS, supersample=ss, lens_cache=False, **CLEAN16)
        np.testing.assert_array_equal(a.image, b.image)
    assert R.LENS_FIELD_CACHE.hits > 0


def test_a_window_with_the_lens_shifted_by_whole_pixels_shares_the_tiles():
    # SimCamera renders a window around the mark with the lens's principal point shifted
    h = homography_from_pose((300.0, 200.0), 12.0, 20.0, mirrored=True)
    render_marks(SIZE, [MarkSpec("tag36h11", 3, 8.0, h)], lens=LENS, supersample=2, **CLEAN16)
    misses = R.LENS_FIELD_CACHE.misses
    for x0, y0 in ((200, 100), (201, 97)):
        shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
        lens = replace(LENS, cx=LENS.cx - x0, cy=LENS.cy - y0)
        spec = [MarkSpec("tag36h11", 3, 8.0, shift @ h)]
        a = render_marks((200, 200), spec, lens=lens, supersample=2, **CLEAN16)
        b = render_marks((200, 200), spec, lens=lens, supersample=2, lens_cache=False,
                         **CLEAN16)
        np.testing.assert_array_equal(a.image, b.image)
    assert R.LENS_FIELD_CACHE.misses == misses  # no new tiles: the same lens, shifted


def test_field_and_lattice_match_the_lens_over_tile_borders():
    cache = LensFieldCache(tile=16)
    lens = replace(LENS, cx=LENS.cx + 0.37, cy=LENS.cy - 0.81)  # a fractional principal point
    x0, y0, w, h = 27, 5, 40, 23
    xs = x0 - 0.5 + np.arange(w + 1.0)
    ys = y0 - 0.5 + np.arange(h + 1.0)
    exact = lens.undistort(np.stack(np.meshgrid(xs, ys), axis=-1))
    field = cache.field(lens, x0, y0, w, h)
    assert field.shape == (h + 1, w + 1, 2)
    np.testing.assert_allclose(field, exact, atol=1e-9)
    px, py = cache.lattice(lens, x0, y0, w, h, 3)
    ref = _reference_upsample(exact, 3)
    np.testing.assert_allclose(px, ref[..., 0], atol=1e-3)  # float32 at ~600 px
    np.testing.assert_allclose(py, ref[..., 1], atol=1e-3)


def test_the_cache_stays_within_its_bound():
    cache = LensFieldCache(max_bytes=2**20, tile=32)
    for k in range(6):
        lens = LENS.with_coeffs(k1=-0.08 + 0.01 * k)
        cache.lattice(lens, 0, 0, 200, 150, 2)
        cache.field(lens, 0, 0, 200, 150)
        assert cache.nbytes <= 2**20
    assert cache.misses > 0
    cache.clear()
    assert cache.nbytes == 0 and cache.hits == cache.misses == 0
    with pytest.raises(InvalidInputError, match="tile"):
        LensFieldCache(tile=0)


def test_a_lens_that_folds_inside_the_image_raises_as_without_the_cache():
    lens = Lens.nominal((1280, 1024), f=800.0, cx=600.0, cy=470.0, k1=-0.09375, k2=-0.015625)
    # its distorted radius peaks at 1.06 f = 848 px: a mark imaged at 800 px from the centre
    # has raw pixels of its box beyond, which have no ideal point
    d = np.array([675.9, 533.9]) / np.hypot(675.9, 533.9)
    c = lens.undistort([600.0 + 800.0 * d[0], 470.0 + 800.0 * d[1]])
    spec = [MarkSpec("tag36h11", 3, 8.0, homography_from_pose(c, 12.0))]
    for cached in (True, False):
        with pytest.raises(LensError, match="one-to-one"):
            render_marks((1280, 1024), spec, lens=lens, lens_cache=cached, **CLEAN16)


def test_other_lens_objects_are_rendered_uncached():
    class Shift:  # any object with distort/undistort
        def distort(self, xy):
            return np.asarray(xy, dtype=float) + 0.25

        def undistort(self, xy):
            return np.asarray(xy, dtype=float) - 0.25

    r = render_marks(SIZE, [_spec((320.0, 256.0))], lens=Shift(), **CLEAN16)
    assert R.LENS_FIELD_CACHE.nbytes == 0
    np.testing.assert_allclose(r.marks[0].center, [320.25, 256.25], atol=1e-9)


def test_renders_in_several_threads_share_the_cache_safely():
    from concurrent.futures import ThreadPoolExecutor

    cache = R.LENS_FIELD_CACHE
    centres = [(100.0 + 55.0 * k, 90.0 + 41.0 * k) for k in range(8)]

    def render(c, cached=True):
        return render_marks(SIZE, [_spec(c)], lens=LENS, supersample=2, lens_cache=cached,
                            **CLEAN16).image

    bound, cache.max_bytes = cache.max_bytes, 3 * 2**20  # evictions while the threads run
    try:
        with ThreadPoolExecutor(4) as pool:
            images = list(pool.map(render, centres * 2))
    finally:
        cache.max_bytes = bound
    for c, img in zip(centres * 2, images, strict=True):
        np.testing.assert_array_equal(img, render(c, cached=False))
    assert cache.nbytes <= 3 * 2**20 + 2**20
