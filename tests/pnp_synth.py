"""Synthetic observations of a pick-and-place cell with known links (for the pnp tests)."""

from __future__ import annotations

import math

import numpy as np

from calib.pnp.geometry import CellLinks, link_values, rot
from calib.pnp.solve import CellObservations, image_centre
from calib.transform import Transform2D

DOWN_SIZE, UP_SIZE = (640, 480), (640, 480)


def truth_links(*, runout=(0.03, -0.02), nozzle=(30.2, -5.1)) -> CellLinks:
    lin = Transform2D.from_xytheta(0, 0, 1.5, scale=0.02, mirrored=True, target="head",
                                   source="downpixel")
    t = -lin.apply(image_centre(DOWN_SIZE))
    d = Transform2D.from_xytheta(t[0], t[1], 1.5, scale=0.02, mirrored=True, target="head",
                                 source="downpixel")
    ulin = Transform2D.from_xytheta(0, 0, 92.0, scale=0.025, target="stage", source="uppixel")
    tu = np.array([150.0, 40.0]) - ulin.apply(image_centre(UP_SIZE))
    u = Transform2D.from_xytheta(tu[0], tu[1], 92.0, scale=0.025, target="stage",
                                 source="uppixel")
    return CellLinks(link_values(d, u, nozzle, runout), np.zeros((12, 12)), True, False)


def observe(links: CellLinks, *, seed=0, stage_sigma=0.001, px_sigma=0.01,
            mark=(40.0, 30.0), pick_theta=0.0, place_theta=90.0, slip=(0.0, 0.0),
            theta_gain=1.0, rng=None, pick_offset=None,
            theta_deg=(-150.0, -90.0, -30.0, 30.0, 90.0, 150.0),
            tip_deg=tuple(range(0, 360, 45)), down_lens=None, up_lens=None, grid_n=4,
            down_span=(6.0, 4.0), up_span=(4.8, 3.2)):
    """Observations of every step; returns (obs, truth dict).

    ``theta_gain``: the θ axis turns that many degrees per commanded degree.
    ``rng`` (default ``np.random.default_rng(seed)``) draws every noise term through
    ``rng.normal(0, scale, shape)`` (see :class:`Replay`); ``pick_offset`` (default: a draw
    of 0.3 mm 1σ, before the noise) is where the nozzle grips the slide off its nominal
    place (not noise: the plan's own error). ``theta_deg``, ``tip_deg``: the angles of the
    steps ``theta`` and ``tip``. ``down_lens``, ``up_lens`` (calib.lens.Lens): the
    cameras' lenses (every pixel is their raw image of the ideal one, the noise added
    to the raw pixel); ``grid_n``, ``down_span``, ``up_span``: the grids of the two camera
    steps (head positions, mm; the up grid turned by the camera's 92°: its x span covers
    the image's v).
    """
    rng = np.random.default_rng(seed) if rng is None else rng
    d, u = links.head_T_downpixel, links.stage_T_uppixel
    a, r = links.nozzle_xy, links.runout_xy
    m = np.asarray(mark, float)

    def eps(n):
        return rng.normal(0, stage_sigma, (n, 2))

    def px(n):
        return rng.normal(0, px_sigma, (n, 2))

    def raw(lens, uv):
        return uv if lens is None else np.asarray(lens.distort(uv), float).reshape(uv.shape)

    def dpx(ideal):
        return raw(down_lens, ideal) + px(len(ideal))

    def upx(ideal):
        return raw(up_lens, ideal) + px(len(ideal))

    def grid_of(span):
        gx, gy = np.meshgrid(np.linspace(-span[0] / 2, span[0] / 2, grid_n),
                             np.linspace(-span[1] / 2, span[1] / 2, grid_n))
        return np.column_stack([gx.ravel(), gy.ravel()])

    grid = grid_of(down_span)
    down_s = m + grid
    down_uv = dpx(d.inverse().apply(m - (down_s + eps(len(grid)))))
    grip = np.array([-3.0, 0.5])
    off = rng.normal(0, 0.3, 2) if pick_offset is None else np.asarray(pick_offset, float)
    pick_s = m + grip - a + off
    q = rot(-math.radians(pick_theta)) @ (m - (pick_s + eps(1)[0]) - a)
    c_up = np.array([150.0, 40.0]) - a
    ugrid = grid_of(up_span)
    up_s = c_up - q + ugrid
    up_uv = upx(u.inverse().apply(up_s + eps(len(ugrid)) + a + q))
    th = np.asarray(theta_deg, float)
    theta_s = np.tile(c_up, (len(th), 1))
    # only θ turns between the θ points (and the tip's): the x, y positioning's error is
    # one, shared by them all (a stage keeps its x, y error while only A turns)
    world = theta_s + eps(1) + a + (rot_all(th * theta_gain) @ q)
    theta_uv = upx(u.inverse().apply(world))
    q2 = q + np.asarray(slip, float)
    slip_s = up_s[0]
    slip_uv = upx(u.inverse().apply(slip_s + eps(1)[0] + a + q2)[None])[0]
    place_s = pick_s.copy()
    w = place_s + eps(1)[0] + a + rot(math.radians(place_theta * theta_gain)) @ q2
    look_s = w + np.array([[0, 0], [1.5, 0], [-1.5, 0], [0, 1.2], [0, -1.2]])
    look_uv = dpx(d.inverse().apply(w - (look_s + eps(5))))
    tth = np.asarray(tip_deg, float)
    tip_s = np.tile(c_up, (len(tth), 1))
    tip_world = tip_s + eps(1) + a + rot_all(tth * theta_gain) @ r
    tip_uv = upx(u.inverse().apply(tip_world))
    obs = CellObservations(
        DOWN_SIZE, UP_SIZE, down_uv, down_s, pick_s, pick_theta, up_uv, up_s, theta_uv,
        theta_s, th, place_s, place_theta, look_uv, look_s, tip_uv, tip_s, tth,
        slip_uv=slip_uv, slip_s=slip_s, slip_ref=0)
    return obs, {"q": q, "mark": m}


def rot_all(theta_deg):
    """(K,) angles -> function applying each rotation to one vector: (K, 2)."""
    class _R:
        def __matmul__(self, vec):
            t = np.radians(np.asarray(theta_deg, float))
            c, s = np.cos(t), np.sin(t)
            return np.column_stack([c * vec[0] - s * vec[1], s * vec[0] + c * vec[1]])
    return _R()


class Replay:
    """An ``rng`` for :func:`observe` whose draws are given: ``normal(loc, scale, size)``
    returns ``loc + scale * z[i:i+n]`` from a vector ``z`` of standard normals, in order.

    With it the observations are a function of ``z``: the estimator's exact sensitivity to
    every noise term (finite differences in ``z``) gives the true covariance of its errors.
    """

    def __init__(self, z):
        self.z = np.asarray(z, float)
        self.used = 0

    def normal(self, loc=0.0, scale=1.0, size=None):
        n = int(np.prod(size)) if size is not None else 1
        v = self.z[self.used:self.used + n]
        if v.size != n:
            raise IndexError(f"Replay: {n} more draws asked, {v.size} left")
        self.used += n
        out = loc + scale * v
        return out.reshape(size) if size is not None else float(out[0])
