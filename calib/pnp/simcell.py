"""The simulated pick-and-place cell: its two cameras, the world they look at, its truth.

Both cameras render with :func:`calib.render.render_marks` what is really there: the
head camera the objects lying on the bed (seen from above), the bottom camera what the
nozzle carries (seen from below: a mirror image of the printed mark) and, when the
nozzle carries nothing, its tip (a dark disc). Noise follows the renderer's model
(read noise plus shot noise at 40 e⁻/DN), seeded per point and frame.

Ground truth: ``[sim]`` gives the head camera and the nozzle relative to the
controller's head reference. The calibration's head frame has its origin at the head
camera's image centre (see :mod:`calib.pnp.geometry`), so :func:`truth_links`
returns the truth in that frame: every head and stage coordinate shifted by the head
camera's offset ``d0``. :func:`true_to_cal` converts a true bed position likewise.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.camera import Camera
from calib.pnp.geometry import CellLinks, link_values
from calib.pnp.solve import image_centre
from calib.transform import Transform2D

__all__ = ["SceneCamera", "scene_cameras", "open_sim_cell", "truth_links", "true_to_cal",
           "approach_shift",
           "make_world", "head_offset"]

FloatArray = NDArray[np.float64]


def _camera_truth(t: Any, target: str, source: str, centre_xy: Sequence[float]) -> Transform2D:
    """A similarity whose image centre maps to ``centre_xy``."""
    lin = Transform2D.from_xytheta(0.0, 0.0, t.theta_deg, scale=t.scale, mirrored=t.mirrored,
                                   target=target, source=source)
    off = np.asarray(centre_xy, float) - lin.apply(image_centre((t.width, t.height)))
    return Transform2D.from_xytheta(float(off[0]), float(off[1]), t.theta_deg, scale=t.scale,
                                    mirrored=t.mirrored, target=target, source=source)


def head_offset(cfg: Any) -> FloatArray:
    """``d0``: the head camera's image centre relative to the controller's head reference."""
    return np.asarray(cfg.sim.head_camera.center_xy, float)


def true_head_T_downpixel(cfg: Any) -> Transform2D:
    """The head camera's truth relative to the controller's head reference."""
    return _camera_truth(cfg.sim.head_camera, "head", "downpixel", head_offset(cfg))


def true_stage_T_uppixel(cfg: Any) -> Transform2D:
    """The bottom camera's truth in the controller's coordinates."""
    b = cfg.sim.bottom_camera
    return _camera_truth(b, "stage", "uppixel", b.center_xy)


def approach_shift(cfg: Any) -> tuple[FloatArray, float]:
    """Commanded minus true head position (mm) and θ (deg) of a point approached the
    configured way on the simulated stage: ``direction · b/2`` per axis one-sided (the
    simulator's backlash, ``sim.faults.backlash_*``), 0 direct (no one value: each point
    carries ±b/2 by the direction it came from)."""
    motion, faults = cfg.motion, (cfg.sim.faults if cfg.sim is not None else {})
    if motion.approach != "one_sided":
        return np.zeros(2), 0.0
    sign = {"+": 1.0, "-": -1.0}
    return (np.array([sign[motion.direction_x] * float(faults.get("backlash_x_mm", 0.0)),
                      sign[motion.direction_y] * float(faults.get("backlash_y_mm", 0.0))]) / 2,
            sign[motion.direction_theta] * float(faults.get("backlash_theta_deg", 0.0)) / 2)


def truth_links(cfg: Any, *, commanded: bool = True) -> CellLinks:
    """Every link's truth, in the calibration's frames (head origin at the camera centre).

    ``commanded`` (default): the links a calibration should find, whose stage coordinates
    are the *commanded* ones: with backlash and the one-sided approach every point is
    commanded ``b/2`` beyond where the head truly is (:func:`approach_shift`), which moves
    the bottom camera's place in stage coordinates by that much and turns the runout by θ's
    ``b/2``; False: the simulator's own truth."""
    d0 = head_offset(cfg)
    shift, turn = approach_shift(cfg) if commanded else (np.zeros(2), 0.0)
    d = _camera_truth(cfg.sim.head_camera, "head", "downpixel", (0.0, 0.0))
    u = true_stage_T_uppixel(cfg)
    u = Transform2D.from_xytheta(u.x - d0[0] + shift[0], u.y - d0[1] + shift[1], u.theta,
                                 unit="rad", scale=u.scale, mirrored=u.mirrored,
                                 target="stage", source="uppixel")
    a = np.asarray(cfg.sim.nozzle.offset_mm, float) - d0
    t = math.radians(-turn)  # (θ = 0 commanded is the axis at -b_θ/2)
    r = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]]) @ np.asarray(
        cfg.sim.nozzle.runout_mm, float)
    v = link_values(d, u, a, r)
    return CellLinks(v, np.zeros((12, 12)), bool(d.mirrored), bool(u.mirrored),
                     {k: "simulator truth" for k in ("head_T_downpixel", "stage_T_uppixel",
                                                     "head_T_nozzle", "nozzle_T_tip")})


def true_to_cal(cfg: Any, xy: Any) -> FloatArray:
    """A true bed position (controller coordinates) in the calibration's stage coordinates."""
    return np.asarray(xy, float) - head_offset(cfg)


def make_world(cfg: Any) -> Any:
    """The simulated world: the nozzle's truth and the slide at its true place."""
    from calib.pnp.spacer import sim_spacer
    from drivers.sim.world import World, WorldObject

    n = cfg.sim.nozzle
    spacer = sim_spacer(cfg)  # (the head camera's second height: an obstacle on the bed)
    w = World(axis=n.offset_mm, runout=n.runout_mm, grip_radius_mm=n.grip_radius_mm,
              **world_wiring(cfg), **({} if spacer is None else
                                      {"obstacles": [spacer[0]], "bed_z": spacer[1]}))
    s = cfg.slide
    w.add(WorldObject("slide", s.family, s.id, s.size_mm, float(cfg.sim.slide.xy[0]),
                      float(cfg.sim.slide.xy[1]), float(cfg.sim.slide.theta_deg),
                      grip=(float(s.grip_mm[0]), float(s.grip_mm[1])),
                      top_z=cfg.sim.slide.top_z))
    return w


def world_wiring(cfg: Any) -> dict[str, Any]:
    """How the simulated world hears the vacuum and knows the nozzle's height: the
    profile's outputs and sensor input, the calibrated nozzle's Z and rotation axes."""
    prof = cfg.profile_obj()
    out: dict[str, Any] = prof.world_options() if prof is not None else {}
    head = cfg.driver_options().get("head")
    if head is not None:
        n = next((x for x in head["nozzles"] if x.get("name", "N1") == cfg.nozzle.name),
                 head["nozzles"][0])
        out.update(z_axis=n["z_axis"], z_sign=int(n.get("z_sign", 1)),
                   z_offset=float(n.get("z_offset", 0.0)),
                   rotation_axis=n.get("rotation_axis")
                   or cfg.driver_options().get("theta_axis", "A"))
    return out


def _disc_coverage(shape: tuple[int, int], center: FloatArray, radius: float,
                   ss: int = 8) -> tuple[NDArray[np.float32], tuple[int, int]] | None:
    """Area coverage of a disc on the pixels of a window around it (supersampled)."""
    h, w = shape
    pad = 3
    x0 = int(math.floor(center[0] - radius)) - pad
    y0 = int(math.floor(center[1] - radius)) - pad
    x1 = int(math.ceil(center[0] + radius)) + pad + 1
    y1 = int(math.ceil(center[1] + radius)) + pad + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    off = (np.arange(ss) + 0.5) / ss - 0.5
    xs = (np.arange(x0, x1)[:, None] + off[None, :]).reshape(-1)
    ys = (np.arange(y0, y1)[:, None] + off[None, :]).reshape(-1)
    inside = ((xs[None, :] - center[0]) ** 2 + (ys[:, None] - center[1]) ** 2) <= radius**2
    cov = inside.reshape(y1 - y0, ss, x1 - x0, ss).mean(axis=(1, 3)).astype(np.float32)
    return cov, (x0, y0)


class SceneCamera(Camera):
    """A simulated camera of the pick-and-place cell.

    Parameters
    ----------
    kind : {"head", "bottom"}
    true_pose : callable
        The controller's true ``(x, y, θ)``.
    world : drivers.sim.world.World
    truth : Transform2D
        ``head_T_downpixel`` (head reference frame) or ``stage_T_uppixel``.
    size_wh : (int, int)
    tip_diameter_mm : float, optional
        Bottom camera: the nozzle tip's disc (shown when nothing is carried).
    render_options : dict
        blur_sigma, noise_sigma, supersample.
    lens : calib.lens.Lens, optional
        The camera's true lens: marks are rendered through it (the truth maps ideal
        pixels), the tip's centre is distorted.
    pinhole : calib.pinhole.Pinhole, optional
        A perspective camera (``sim.*_camera.working_distance_mm``, ``tilt_deg``): what it
        sees is rendered through the plane homography at the object's height — a lying
        object's ``top_z`` (else ``z_ref``), what the nozzle carries and its tip at the
        tip's height ``tip_z()``. None: ``truth`` at every height (orthographic).
    z_ref : float
        The height of objects without one.
    tip_z : callable, optional
        The nozzle tip's true height now (None: ``z_ref``).
    """

    def __init__(self, kind: str, true_pose: Callable[[], Sequence[float | None]], world: Any,
                 truth: Transform2D, *, size_wh: tuple[int, int], seed: int = 0,
                 exposure_s: float = 0.0, tip_diameter_mm: float | None = None,
                 render_options: dict[str, Any] | None = None, camera_id: str = "",
                 lens: Any = None, pinhole: Any = None, z_ref: float = 0.0,
                 tip_z: Callable[[], float | None] | None = None) -> None:
        super().__init__()
        self.pinhole = pinhole
        self.z_ref = float(z_ref)
        self.tip_z = tip_z
        self.kind = kind
        self.true_pose = true_pose
        self.world = world
        self.truth = truth
        self.size_wh = (int(size_wh[0]), int(size_wh[1]))
        self.seed = int(seed)
        self.exposure_s = float(exposure_s)
        self.tip_diameter_mm = tip_diameter_mm
        self.render_options = dict(render_options or {})
        self.lens = lens
        self.id = camera_id or f"sim-{kind}"
        self.render_s = 0.0
        self._cache: tuple[bytes, NDArray[np.float32]] | None = None
        self._blank: NDArray[np.float32] | None = None

    def _height(self) -> float:
        """The nozzle tip's height now (what the nozzle carries is seen there)."""
        z = self.tip_z() if self.tip_z is not None and self.pinhole is not None else None
        return self.z_ref if z is None else float(z)

    def _pixel_T(self, z: float) -> NDArray[np.float64]:
        """Ideal pixels of the plane at height ``z`` (3×3, from head / stage mm)."""
        if self.pinhole is None:
            return self.truth.inverse().matrix
        return self.pinhole.pixel_H_plane(z)

    def _marks(self, head: Sequence[float | None]) -> list[Any]:
        from calib.render import MarkSpec

        w, h = self.size_wh
        out = []
        carried_z = self._height() if self.kind == "bottom" else self.z_ref
        for obj, (x, y, phi) in self.world.visible(head, carried=self.kind == "bottom"):
            z = carried_z - float(obj.mark_below_mm) if self.kind == "bottom" else (
                self.z_ref if obj.top_z is None else float(obj.top_z))
            inv = self._pixel_T(z)
            t_mark = Transform2D.from_xytheta(x, y, phi, mirrored=True, target="stage",
                                              source="mark")
            if self.kind == "head":
                t_mark = Transform2D.from_xytheta(-float(head[0] or 0), -float(head[1] or 0), 0,
                                                  target="head", source="stage") @ t_mark
            hm = inv @ t_mark.matrix
            s = obj.size_mm
            c = np.array([[-s, -s, 1], [s, -s, 1], [s, s, 1], [-s, s, 1]]) @ hm.T
            c = c[:, :2] / c[:, 2:]
            if c[:, 0].max() < 0 or c[:, 1].max() < 0 or c[:, 0].min() > w or c[:, 1].min() > h:
                continue
            out.append(MarkSpec(obj.family, obj.tag_id, obj.size_mm, hm))
        return out

    def _clean(self, head: Sequence[float | None]) -> NDArray[np.float32]:
        """The noise-free frame (float DN, 8-bit scale), cached while nothing moves."""
        marks = self._marks(head)
        tip = None
        if self.kind == "bottom" and self.tip_diameter_mm and not self.world.carrying():
            zt = self._height()
            p = self._pixel_T(zt) @ np.array([*self.world.tip(head), 1.0])
            tip_uv = p[:2] / p[2]
            if self.lens is not None:  # the disc is small: its centre goes through the lens
                tip_uv = np.asarray(self.lens.distort(tip_uv), float).reshape(2)
            scale = self.truth.scale if self.pinhole is None else float(
                self.pinhole.scale_at(zt))
            tip = (tip_uv, self.tip_diameter_mm / 2 / scale)
        key = b"".join(m.pixel_H_mark.tobytes() + bytes([m.tag_id % 256]) for m in marks)
        if tip is not None:
            key += np.asarray([*tip[0], tip[1]]).tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        opts = {k: v for k, v in self.render_options.items() if k != "noise_sigma"}
        img = self._paper(opts).copy()
        for m in marks:  # each mark in a window around it (the paper is uniform)
            self._paste(img, m, opts)
        if tip is not None:
            cov = _disc_coverage(img.shape, tip[0], tip[1])
            if cov is not None:
                import cv2

                c, (x0, y0) = cov
                sig = float(opts.get("blur_sigma", 1.0))
                if sig > 0:
                    c = cv2.GaussianBlur(c, (0, 0), sig, borderType=cv2.BORDER_CONSTANT)
                hh, ww = c.shape
                win = img[y0:y0 + hh, x0:x0 + ww]
                img[y0:y0 + hh, x0:x0 + ww] = win - (win - np.float32(30.0)) * c
        self._cache = (key, img)
        return img

    def _paper(self, opts: dict[str, Any]) -> NDArray[np.float32]:
        from calib.render import render_marks

        if self._blank is None:
            r = render_marks(self.size_wh, [], noise_sigma=0.0, shot_noise=False, bit_depth=16,
                             **opts)
            self._blank = r.image.astype(np.float32) / np.float32(257.0)
        return self._blank

    def _paste(self, img: NDArray[np.float32], m: Any, opts: dict[str, Any]) -> None:
        """Render one mark in a window of the frame (through a lens whose principal point is
        moved with the window) and darken the frame with it."""
        import dataclasses

        from calib.render import MarkSpec, render_marks

        w, h = self.size_wh
        s = m.size_mm
        c = np.array([[-s, -s, 1], [s, -s, 1], [s, s, 1], [-s, s, 1]]) @ m.pixel_H_mark.T
        c = c[:, :2] / c[:, 2:]
        if self.lens is not None:
            c = np.asarray(self.lens.distort(c), float)
        pad = int(4 * float(opts.get("blur_sigma", 1.0))) + 8
        x0 = max(int(np.floor(c[:, 0].min())) - pad, 0)
        y0 = max(int(np.floor(c[:, 1].min())) - pad, 0)
        x1 = min(int(np.ceil(c[:, 0].max())) + pad + 1, w)
        y1 = min(int(np.ceil(c[:, 1].max())) + pad + 1, h)
        if x1 - x0 < 2 or y1 - y0 < 2:
            return
        shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
        lens = None if self.lens is None else dataclasses.replace(
            self.lens, cx=self.lens.cx - x0, cy=self.lens.cy - y0)
        r = render_marks((x1 - x0, y1 - y0), [MarkSpec(m.family, m.tag_id, m.size_mm,
                                                       shift @ m.pixel_H_mark)],
                         noise_sigma=0.0, shot_noise=False, bit_depth=16, lens=lens, **opts)
        win = r.image.astype(np.float32) / np.float32(257.0)
        np.minimum(img[y0:y1, x0:x1], win, out=img[y0:y1, x0:x1])

    def capture(self, k: int = 1, *, tag: int | None = None) -> list[NDArray]:
        out = []
        sigma = np.float32(float(self.render_options.get("noise_sigma", 2.0)) ** 2)
        for j in range(k):
            t0 = time.perf_counter()
            clean = self._clean(self.true_pose())
            rng = np.random.default_rng(np.random.SeedSequence(
                [self.seed, 1 if self.kind == "head" else 2, 0 if tag is None else tag + 1, j]))
            var = sigma + np.maximum(clean, 0) / np.float32(40.0)
            noisy = clean + rng.standard_normal(clean.shape, dtype=np.float32) * np.sqrt(var)
            out.append(np.clip(np.rint(noisy), 0, 255).astype(np.uint8))
            spent = time.perf_counter() - t0
            self.render_s += spent
            if spent < self.exposure_s:
                time.sleep(self.exposure_s - spent)
            self.exposure_accounted_s += self.exposure_s
        return out


def scene_cameras(cfg: Any, world: Any) -> Callable[[Any, Any, Any, float], dict[str, Camera]]:
    """The cameras of the simulated cell, for :func:`calib.rig.open_rig`: the head and
    bottom cameras rendering ``world`` where the simulator really has the head — or, with
    a real controller (a rehearsal), where the controller reports it."""
    from calib.pnp.config import lens_model, sim_camera_z, true_pinhole

    def make(cfg: Any, controller: Any, stage: Any, time_scale: float) -> dict[str, Camera]:
        s = cfg.sim
        if controller is not None:
            def pose() -> Any:
                return controller.true_position

            def tip_z() -> float | None:
                return world.tip_z(controller.true_axes)
        else:
            def pose() -> Any:
                return stage.position().as_tuple()

            def tip_z() -> float | None:
                return stage.position().z

        common = {"seed": s.seed, "exposure_s": s.exposure_ms / 1000.0 * time_scale}
        ro = {"blur_sigma": s.blur_sigma, "noise_sigma": s.noise_sigma,
              "supersample": s.supersample}
        hc, bc = s.head_camera, s.bottom_camera
        ht, bt = true_head_T_downpixel(cfg), true_stage_T_uppixel(cfg)
        head = SceneCamera("head", pose, world, ht, size_wh=(hc.width, hc.height),
                           render_options=ro, lens=lens_model(hc.lens, (hc.width, hc.height)),
                           pinhole=true_pinhole(cfg, "head", ht.matrix),
                           z_ref=sim_camera_z(cfg, "head"), **common)
        bottom = SceneCamera("bottom", pose, world, bt, size_wh=(bc.width, bc.height),
                             tip_diameter_mm=cfg.steps.tip_diameter_mm, render_options=ro,
                             lens=lens_model(bc.lens, (bc.width, bc.height)),
                             pinhole=true_pinhole(cfg, "bottom", bt.matrix),
                             z_ref=sim_camera_z(cfg, "bottom"), tip_z=tip_z, **common)
        return {"head": head, "bottom": bottom}

    return make


def open_sim_cell(cfg: Any, *, world: Any = None) -> contextlib.AbstractContextManager[Any]:
    """Open the simulated pick-and-place cell: a :class:`calib.rig.Rig` with the stage, the
    head and bottom cameras and ``world`` (default :func:`make_world`; a resumed run passes
    the recorded one). With the simulated stage the world listens to the vacuum commands
    the simulator receives; with a real one (a rehearsal: ``stage.port`` a real port, the
    cameras simulated) it stays on the host, told of the vacuum by
    :class:`calib.pnp.head.CellHead`, and the cameras render where the controller reports
    the head.

    Parameters
    ----------
    cfg : calib.pnp.config.PnpConfig
    world : drivers.sim.world.World, optional
    """
    from calib.rig import open_rig

    world = world if world is not None else make_world(cfg)
    return open_rig(cfg, scene_cameras(cfg, world), world=world)
