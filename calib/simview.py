"""What the simulated camera sees, from the configuration alone: checks made at load time.

The simulated cell's truth is known (``[sim.truth]``, ``[sim.lens]``), so a
pattern that walks the mark out of the image, a lens that folds inside it, or a
field search that cannot start is a configuration error, found before anything
moves. :func:`check_sim_view` and :func:`check_sim_lens` are called by
:func:`calib.config.parse_config`; they take the configuration object and the
``fail(key, message) -> Exception`` of its validation (this module does not
import :mod:`calib.config`).

:class:`SimView` is the geometry: where the mark's outline lands in the raw
image for a stage pose (through the lens: the outline bends), and whether it is
wholly inside with the quiet zone of 1/8 of its side (one module of a tag36h11).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["SimView", "check_sim_view", "check_sim_lens", "check_sim_camera", "sim_pinhole",
           "sim_truth"]

FloatArray = NDArray[np.float64]
Fail = Callable[[str, str], Exception]


def _truth_2d(cfg: Any) -> Any:
    """``[sim.truth]`` as a Transform2D (ideal px → target frame at z = 0)."""
    from calib.mount import target_frame
    from calib.transform import Transform2D

    tr = cfg.sim.truth
    return Transform2D.from_xytheta(
        tr.x, tr.y, tr.theta_deg, target=target_frame(cfg.mount.mode), source="pixel",
        scale=(tr.scale, tr.scale_y if tr.scale_y is not None else tr.scale),
        mirrored=tr.mirrored,
    )


def sim_pinhole(cfg: Any) -> Any:
    """The simulated camera as a perspective camera (:class:`calib.pinhole.Pinhole`, ideal
    px, the target frame, z up), or None for an orthographic one (no
    ``sim.camera.working_distance_mm``).

    It sees the plane z = 0 as ``[sim.truth]`` does at its principal point, the image
    centre, from ``working_distance_mm`` along its axis, tilted by ``tilt_deg`` about that
    point (:func:`calib.pinhole.camera_from_map`).
    """
    cam = cfg.sim.camera
    if cam is None or cam.working_distance_mm is None:
        return None
    from calib.pinhole import camera_from_map

    w, h = cfg.sim.width, cfg.sim.height
    return camera_from_map(_truth_2d(cfg).matrix, ((w - 1) / 2.0, (h - 1) / 2.0), z_ref=0.0,
                           working_distance_mm=float(cam.working_distance_mm),
                           looking=cam.looking, tilt_deg=tuple(float(v) for v in cam.tilt_deg))


def sim_truth(cfg: Any, z: float | None = None) -> Any:
    """The simulated camera's true map ``stage_T_pixel`` (ideal px → target frame) of the
    plane at height ``z`` (default: the mark's, ``mark.height_mm``).

    Orthographic: ``[sim.truth]`` at every height. Perspective (``[sim.camera]``): the
    pinhole's homography of that plane (:func:`sim_pinhole`), a projective Transform2D —
    the keystone of a tilt and the scale of the height are in it.
    """
    from calib.transform import Transform2D

    truth = _truth_2d(cfg)
    cam = sim_pinhole(cfg)
    if cam is None:
        return truth
    zz = float(cfg.mark.height_mm if z is None else z)
    m = np.linalg.inv(cam.pixel_H_plane(zz))
    return Transform2D(m / m[2, 2], target=truth.target, source="pixel")


class SimView:
    """The simulated camera's view of the mark, noise-free, from a configuration.

    Parameters
    ----------
    cfg : calib.config.Config
        A simulated cell (``[sim]`` present).
    """

    def __init__(self, cfg: Any) -> None:
        sim = cfg.sim
        self.cfg = cfg
        self.truth = sim_truth(cfg)  # the mark's plane (perspective: its homography)
        self.pixel_T = self.truth.inverse()
        self.lens = sim.lens_model()  # the image is the ideal one seen through it
        self.size_wh = (int(sim.width), int(sim.height))
        h = cfg.mark.size_mm / 2
        t = np.linspace(-h, h, 9)[:-1]
        self._outline = np.concatenate([  # 8 points per side, corners first of each
            np.column_stack([t, np.full_like(t, -h)]), np.column_stack([np.full_like(t, h), t]),
            np.column_stack([-t, np.full_like(t, h)]), np.column_stack([np.full_like(t, -h), -t]),
        ])

    def outline(self, x: float, y: float, theta: float | None) -> tuple[FloatArray, FloatArray,
                                                                       float, bool]:
        """Raw-pixel outline (32, 2) and centre (2,) of the mark at stage pose (x, y, θ).

        Returns
        -------
        outline, centre, side_px, seen
            ``seen``: the whole outline lies inside the image with the quiet zone
            (and where the lens is one-to-one).
        """
        from calib.mount import mark_in_target

        cfg, sim = self.cfg, self.cfg.sim
        t_mark = mark_in_target(
            cfg.mount.mode, (x, y), 0.0 if theta is None else theta,
            mark_offset=sim.mark_offset_mm, fixed_mark_xy=cfg.mount.fixed_mark_xy,
            mark_theta_deg=sim.mark_theta_deg, mirrored=sim.truth.mirrored,
        )
        ideal = self.pixel_T.apply(t_mark.apply(np.vstack([self._outline, np.zeros((1, 2))])))
        c = ideal[::8][:4]
        side = float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
        folded = False
        raw = ideal
        if self.lens is not None:
            raw = self.lens.distort(ideal)
            # far outside the field a lens model folds back: such a point is not seen
            back = self.lens.undistort(raw, strict=False)
            folded = not np.all(np.abs(back - ideal) < 0.01)
        pts, centre = raw[:-1], raw[-1]
        w, h = self.size_wh
        q = side / 8
        seen = not (folded or pts[:, 0].min() < q or pts[:, 1].min() < q
                    or pts[:, 0].max() > w - 1 - q or pts[:, 1].max() > h - 1 - q)
        return pts, centre, side, seen

    def field_text(self) -> str:
        """``stage x a..b, y c..d mm``: what the camera sees (for messages)."""
        from calib.mount import target_frame

        w, h = self.size_wh
        corners_px = np.array([[0.0, 0.0], [w - 1.0, 0.0], [w - 1.0, h - 1.0], [0.0, h - 1.0]])
        fov = self.truth.apply(corners_px if self.lens is None
                               else self.lens.undistort(corners_px))
        (x0, y0), (x1, y1) = fov.min(axis=0), fov.max(axis=0)
        return (f"{target_frame(self.cfg.mount.mode)} x {x0:.2f}..{x1:.2f}, "
                f"y {y0:.2f}..{y1:.2f} mm")

    def probe(self, start_xy: Any) -> Any:
        """The field search of a session, run on this noise-free view (:func:`probe_field`)."""
        from calib.field import probe_field

        cfg = self.cfg
        theta0 = 0.0 if cfg.stage.limits.theta is not None else None
        pos = [0.0, 0.0]

        def move(x: float, y: float) -> None:
            pos[:] = [x, y]

        def look() -> tuple[FloatArray, FloatArray] | None:
            pts, centre, _, seen = self.outline(pos[0], pos[1], theta0)
            return (centre, pts[::8][:4]) if seen else None

        lim = cfg.stage.limits
        return probe_field(move, look, start_xy=start_xy, size_wh=self.size_wh,
                           mark_size_mm=cfg.mark.size_mm, limits=(lim.x, lim.y),
                           fill=cfg.pattern.fill)


def sim_start_xy(cfg: Any) -> tuple[float, float]:
    """Where a simulated session's field search starts: ``pattern.start_xy``, else the
    simulated stage's power-on position (the origin)."""
    return tuple(cfg.pattern.start_xy) if cfg.pattern.start_xy is not None else (0.0, 0.0)


def check_sim_view(cfg: Any, fail: Fail) -> None:
    """Every planned point of a simulated cell keeps the whole mark in the image.

    With ``pattern.x``/``y`` the configured grid is checked; without them the field
    search is run on the noise-free view (as the session will run it on the images)
    and its plan is checked, so that a start position without the mark in view is
    reported here, naming ``pattern.start_xy``.
    """
    from calib.errors import CalibError
    from calib.plan import plan_field_points, plan_points

    view = SimView(cfg)
    has_theta = cfg.stage.limits.theta is not None
    if cfg.pattern.x is None:
        try:
            field = view.probe(sim_start_xy(cfg))
        except CalibError as exc:
            raise fail("pattern.start_xy", f"{exc} (the simulated camera sees "
                       f"{view.field_text()})") from None
        lim = cfg.stage.limits
        plan = plan_field_points(cfg.pattern, field, has_theta=has_theta, limits=(lim.x, lim.y))
    else:
        plan = plan_points(cfg.pattern, has_theta=has_theta)
    w, h = view.size_wh
    for p in plan:
        c, _, side, seen = view.outline(p.x, p.y, p.theta)
        if not seen:
            key = "pattern.theta_deg" if p.kind == "theta" else "pattern"
            th = "" if p.theta is None else f" θ {p.theta:g}°"
            raise fail(
                key, f"at stage ({p.x:g}, {p.y:g}){th} the {cfg.mark.size_mm:g} mm mark "
                f"({side:.0f} px) spans pixels u {c[:, 0].min():.0f}..{c[:, 0].max():.0f}, "
                f"v {c[:, 1].min():.0f}..{c[:, 1].max():.0f}: not inside the simulated "
                f"{w}×{h} image with a {side / 8:.0f} px margin; the camera sees "
                f"{view.field_text()} (see [sim.truth])"
            )


def check_sim_lens(sim: Any, fail: Fail) -> None:
    """``[sim.lens]`` and ``sim.radial_k1`` exclusive; the lens one-to-one over the image."""
    if sim.lens is None and sim.radial_k1 == 0.0:
        return
    if sim.lens is not None and sim.radial_k1 != 0.0:
        raise fail("sim.radial_k1", "give the lens either as [sim.lens] (OpenCV's model) "
                   "or as sim.radial_k1 (the older one-coefficient model), not both; "
                   "sim.radial_k1 = k equals [sim.lens] k1 = k · (focal_px / (half "
                   "diagonal))² with that focal_px")
    lens = sim.lens_model()
    margin = lens.fold_margin((sim.width, sim.height))
    if not margin > 0.05:
        key = "sim.lens" if sim.lens is not None else "sim.radial_k1"
        raise fail(key, f"the lens ({lens.describe()}) folds back on itself or nearly so "
                   f"inside the {sim.width}×{sim.height} image (smallest Jacobian determinant "
                   f"{margin:.3g}): coefficients too large for this field")


def check_sim_camera(cfg: Any, fail: Fail) -> None:
    """``[sim.camera]``: a tilt needs a working distance, tilts stay small, the mark's plane
    lies in front of the camera, a perspective camera has square pixels."""
    cam = cfg.sim.camera
    if cam is None:
        return
    tilt = [float(v) for v in cam.tilt_deg]
    if any(abs(v) > 10.0 for v in tilt):
        raise fail("sim.camera.tilt_deg", f"{tilt} deg: a mounting tilt is a few tenths of a "
                   "degree (at most 10)")
    if cam.working_distance_mm is None:
        if any(tilt):
            raise fail("sim.camera.tilt_deg", "a tilt needs a perspective camera: set "
                       "sim.camera.working_distance_mm")
        return
    if cfg.sim.truth.scale_y is not None and cfg.sim.truth.scale_y != cfg.sim.truth.scale:
        raise fail("sim.truth.scale_y", "a perspective camera (sim.camera.working_distance_mm) "
                   "has square pixels: remove sim.truth.scale_y, or the working distance")
    d, z = float(cam.working_distance_mm), float(cfg.mark.height_mm)
    toward = z if cam.looking == "down" else -z
    if toward > 0.8 * d:
        raise fail("mark.height_mm", f"{z:g} mm: the mark's plane is {toward:g} mm closer to "
                   f"the simulated camera than z = 0, which is {d:g} mm from it "
                   "(sim.camera.working_distance_mm): it would be out of focus or behind it")
