"""A camera measured at two heights, written as OpenPnP's 3D units per pixel.

OpenPnP (``spi/base/AbstractCamera.java``, :func:`calib.openpnp.model.upp_at_z`) keeps a
camera's units per pixel at two object heights and interpolates linearly in between (and
beyond); the camera's location stays where it is at every height. The calibration's
height model (:class:`calib.height.HeightModel`, a pinhole camera) is written as:

- ``units-per-pixel`` x/y: the camera map's own (as for a one-height camera), at ``z`` =
  the object Z where that map holds (``z_cal``);
- ``units-per-pixel-secondary``: the units per pixel that best reproduce the model at the
  measured height farthest from ``z_cal`` (least squares over the image, OpenPnP's
  location kept), at that height's object Z;
- ``camera-primary-z`` = ``camera-secondary-z`` = the camera's physical Z as OpenPnP
  computes it (its ``head-offsets`` z: the camera did not move in Z between the two);
- ``default-z`` (the Z of objects of unknown height) when the file has none: ``z_cal``'s
  object Z; and ``enable-units-per-pixel-3-d="true"``.

**The Z frame.** OpenPnP's Z of an object is the nozzle Z at which the tip touches it.
The head camera's heights are the cell's nozzle Z of the surfaces it saw (the slide on
the bed, on a spacer): OpenPnP's Z = height + :attr:`ExportOptions.z_offset_mm` (0 when
the cell's configuration came from ``calib import-openpnp``, whose nozzle Z is OpenPnP's).
The bottom camera's heights are nozzle Z with the slide on the tip; OpenPnP's bottom
vision brings a part's underside to the camera's focal plane (its ``head-offsets`` z),
where the calibration had the slide in focus at ``z_cal``: the slide's underside at
nozzle Z ``z`` is at OpenPnP Z ``camera z + (z − z_cal)``, whatever the frames' offset.

What OpenPnP cannot represent — a tilted camera's point under the image centre moving
with height, a principal point off the image centre, the keystone — is the *loss*: the
largest distance, over the image and the measured heights, between OpenPnP's map and the
calibration's; refused above ``--max-loss-um``, as a camera map's loss is.

A tilted camera's keystone (a cell's link term) is stated by the camera's section
(:func:`calib.openpnp.export._keystone`), not counted again here: the model's change with
height is applied to the camera map. A camera measured at one height is written as
before, and a 3D setting left on from another calibration is switched off (its secondary
measurement belongs to the old units per pixel).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from calib.openpnp.context import Context, length_of, num
from calib.openpnp.machine import Mountable
from calib.openpnp.model import CameraFit, _grid
from calib.openpnp.source import CameraMap, Heights
from calib.openpnp.xmldoc import Node

__all__ = ["heights_section", "HeightsFit", "fit_heights", "ENABLE_3D", "VIRTUAL_AXIS"]

FloatArray = NDArray[np.float64]

#: ``AbstractCamera.enableUnitsPerPixel3D`` as SimpleXML's ``HyphenStyle`` names it (its
#: ``Splitter``: "3" and "D" are tokens of their own, a one-letter word is lower-cased).
ENABLE_3D = "enable-units-per-pixel-3-d"
VIRTUAL_AXIS = "org.openpnp.machine.reference.axis.ReferenceVirtualAxis"
#: The heights at which the loss is evaluated: this many between the measured extremes.
LOSS_HEIGHTS = 5


class HeightsFit:
    """OpenPnP's two-height settings for one camera, and what they lose.

    Attributes
    ----------
    z1, z2 : float
        The calibration's heights of the primary (``z_cal``) and secondary measurement.
    ratio : float
        Secondary units per pixel / primary.
    loss_mm : float
        Largest distance between OpenPnP's map and the calibration's over the image at
        :data:`LOSS_HEIGHTS` heights across the measured ones.
    loss_at : (float, ndarray)
        The height and ideal pixel of that largest distance.
    drift_mm : float
        How far the point under OpenPnP's centre pixel moves over the measured heights
        (OpenPnP keeps it fixed: a tilted camera's share of the loss).
    heights : (float, float)
        The lowest and highest measured height.
    one_height_mm : float
        The same distance with one units per pixel at every height (``--no-heights``).
    """

    def __init__(self, z1: float, z2: float, ratio: float, loss_mm: float,
                 loss_at: tuple[float, FloatArray], drift_mm: float,
                 heights: tuple[float, float]) -> None:
        self.z1, self.z2, self.ratio = z1, z2, ratio
        self.loss_mm, self.loss_at, self.drift_mm = loss_mm, loss_at, drift_mm
        self.heights = heights
        self.one_height_mm = 0.0

    def scale(self, z: float | FloatArray) -> FloatArray:
        """OpenPnP's units per pixel at height ``z`` over the primary's (linear)."""
        return 1.0 + (self.ratio - 1.0) * (np.asarray(z, float) - self.z1) / (self.z2 - self.z1)


def _truth(cmap: CameraMap, h: Heights, uv: FloatArray, z: float) -> FloatArray:
    """The calibration's map at height ``z``: the ideal pixels moved to where the same
    points are seen at ``z_cal`` (the height model), then the camera map."""
    if z == h.z_cal:
        q = uv
    else:
        q = h.model.stage_to_pixel(h.model.pixel_to_stage(uv, z), h.z_cal)
    m = cmap.matrix
    p = q @ m[:2, :2].T + m[:2, 2]
    w = q @ m[2, :2] + m[2, 2]
    return p / w[:, None]


def fit_heights(cmap: CameraMap, fit: CameraFit, h: Heights) -> HeightsFit:
    """The secondary units per pixel of OpenPnP's model for a camera's height model, and
    its loss (pure: no file).

    Raises
    ------
    ValueError
        The model's heights do not leave a second height apart from ``z_cal``.
    """
    zs = [float(z) for z in h.model.heights]
    z1 = float(h.z_cal)
    z2 = max(zs, key=lambda z: abs(z - z1))
    if abs(z2 - z1) < 0.05:
        raise ValueError(f"{h.where}: no measured height apart from z_cal {z1:g} mm")
    uv = _grid(*cmap.size, 21)
    loc = fit.location
    a = fit.to_mm(uv) - loc  # OpenPnP's offsets at z1 (its primary units per pixel)
    t = _truth(cmap, h, uv, z2) - loc
    ratio = float(np.sum(a * t) / np.sum(a * a))
    hf = HeightsFit(z1, z2, ratio, 0.0, (z1, uv[0]), 0.0, (min(zs + [z1]), max(zs + [z1])))
    centre = fit.steps.invert(fit.steps.centre)
    worst, at, ends = -1.0, (z1, uv[0]), []
    flat = 0.0
    for z in np.linspace(hf.heights[0], hf.heights[1], LOSS_HEIGHTS):
        truth = _truth(cmap, h, uv, float(z))
        ours = loc + float(hf.scale(z)) * a
        err = np.linalg.norm(ours - truth, axis=1)
        flat = max(flat, float(np.max(np.linalg.norm(loc + a - truth, axis=1))))
        k = int(np.argmax(err))
        if err[k] > worst:
            worst, at = float(err[k]), (float(z), uv[k])
        ends.append(_truth(cmap, h, centre, float(z))[0])
    hf.loss_mm, hf.loss_at, hf.one_height_mm = worst, at, flat
    hf.drift_mm = float(np.linalg.norm(ends[-1] - ends[0]))
    return hf


# ---------------------------------------------------------------------- the section
def heights_section(ctx: Context) -> None:
    """Each camera's two heights (OpenPnP's 3D units per pixel), or 3D switched off."""
    for role, cam in (("head", ctx.head_cam), ("bottom", ctx.bottom_cam)):
        if cam is None or role not in ctx.fits:
            continue
        h = ctx.cal.heights.get(role)
        if h is None or not ctx.opts.heights:
            _one_height(ctx, cam, h is not None)
            continue
        cmap = ctx.cal.head if role == "head" else ctx.cal.bottom
        assert cmap is not None
        _two_heights(ctx, role, cam, cmap, h)


def _one_height(ctx: Context, cam: Mountable, skipped: bool) -> None:
    if skipped:
        ctx.notes.append(f"{cam.label()}: measured at two heights, written at one "
                         "(--no-heights)")
    if cam.node.attrs.get(ENABLE_3D, "false") == "true":
        ctx.set(cam.node, ENABLE_3D, "false", cam.label())
        ctx.notes.append(f"{cam.label()}: OpenPnP's 3D units per pixel switched off: its "
                         "secondary measurement belongs to the units per pixel this export "
                         "replaced (calibrate at two heights to write both)")


def _camera_z(ctx: Context, cam: Mountable) -> float:
    """The camera's physical Z as OpenPnP computes it (``getCameraPhysicalLocation()``)."""
    aid = cam.node.attrs.get("axis-Z-id")
    if aid:
        ax = ctx.mx.axes().get(aid)
        if ax is None:
            raise ctx.fail(f"{cam.label()}: axis-Z-id=\"{aid}\" names no <axis> of the machine")
        if ax.attrs.get("class") != VIRTUAL_AXIS:
            raise ctx.fail(
                f"{cam.label()} moves in Z on axis {ax.attrs.get('name', aid)!r} (line "
                f"{ax.line}): the calibration measured the camera at one camera height, and "
                "OpenPnP would take the camera's Z from that axis; write one height "
                "(--no-heights) or give the camera a virtual Z axis")
    ho = cam.node.child("head-offsets")
    if ho is None:
        raise ctx.fail(f"{cam.label()} has no <head-offsets> (OpenPnP writes one)")
    ctx.mx.millimetres(ho, f"{cam.label()} head-offsets")
    try:
        return float(ho.attrs.get("z", "0"))
    except ValueError:
        raise ctx.fail(f"{cam.label()}: head-offsets z=\"{ho.attrs.get('z')}\" is not a "
                       "number") from None


def _nozzle_z_range(ctx: Context) -> tuple[float, float, str] | None:
    """The nozzle's Z range (its axis's enabled soft limits + its head-offsets z)."""
    noz = ctx.nozzle
    if noz is None:
        return None
    ax = ctx.mx.axes().get(noz.node.attrs.get("axis-Z-id", ""))
    if ax is None or not ax.attrs.get("class", "").endswith("ReferenceControllerAxis"):
        return None
    lo = (length_of(ax.child("soft-limit-low"), f"axis {ax.attrs.get('id')} soft-limit-low",
                    ctx.mx) if ax.attrs.get("soft-limit-low-enabled") == "true" else None)
    hi = (length_of(ax.child("soft-limit-high"), f"axis {ax.attrs.get('id')} soft-limit-high",
                    ctx.mx) if ax.attrs.get("soft-limit-high-enabled") == "true" else None)
    ho = noz.node.child("head-offsets")
    off = float(ho.attrs.get("z", "0")) if ho is not None else 0.0
    what = (f"the soft limits of axis {ax.attrs.get('name', ax.attrs.get('id'))!r} (line "
            f"{ax.line}) + {noz.label()}'s head-offsets z {off:g}")
    return (-np.inf if lo is None else lo + off, np.inf if hi is None else hi + off, what)


def _set_length(ctx: Context, cam: Mountable, tag: str, value: float, *,
                keep: bool = False) -> float:
    """Set (or add) a ``Length`` child; ``keep``: leave one that exists. Its value."""
    el = cam.node.child(tag)
    if el is None:
        ctx.doc.insert_child(cam.node, f'<{tag} value="{num(value)}" units="Millimeters"/>')
        ctx.added(f"{cam.label()} {tag}", f"{num(value)} mm")
        return value
    old = length_of(el, f"{cam.label()} {tag}", ctx.mx)
    if keep and old is not None and np.isfinite(old):
        return old
    ctx.set(el, "value", num(value), f"{cam.label()} {tag}", "mm")
    return value


def _set_location(ctx: Context, cam: Mountable, node: Node | None, tag: str,
                  xyz: tuple[float, float, float]) -> None:
    x, y, z = (num(v) for v in xyz)
    if node is None:
        ctx.doc.insert_child(cam.node, f'<{tag} units="Millimeters" x="{x}" y="{y}" z="{z}" '
                             'rotation="0.0"/>')
        ctx.added(f"{cam.label()} {tag}", f"x {x}, y {y} mm/px at z {z} mm")
        return
    ctx.mx.millimetres(node, f"{cam.label()} {tag}")
    for k, v, unit in (("x", x, "mm/px"), ("y", y, "mm/px"), ("z", z, "mm")):
        ctx.set(node, k, v, f"{cam.label()} {tag}", unit)


def _two_heights(ctx: Context, role: str, cam: Mountable, cmap: CameraMap, h: Heights) -> None:
    fit = ctx.fits[role]
    label = cam.label()
    try:
        hf = fit_heights(cmap, fit, h)
    except ValueError as exc:
        raise ctx.fail(str(exc)) from None
    ctx.heights[role] = hf
    cam_z = _camera_z(ctx, cam)
    off = ctx.opts.z_offset_mm

    def object_z(z: float) -> float:
        return z + off if role == "head" else cam_z + (z - h.z_cal)

    rng = _nozzle_z_range(ctx)
    if rng is not None:
        lo, hi, what = rng
        bad = [z for z in (*h.model.heights, h.z_cal) if not lo <= z + off <= hi]
        if bad:
            shift = f" + --z-offset {off:g}" if off else ""
            raise ctx.fail(
                f"{label}: the {role} camera was measured at nozzle Z {bad[0]:g} mm{shift} "
                f"({h.where}), outside OpenPnP's nozzle Z range [{lo:g}, {hi:g}] mm ({what}): "
                "the calibration's heights are not OpenPnP's Z. Calibrate with OpenPnP's "
                "nozzle Z (a configuration from `calib import-openpnp` has it), or give "
                "--z-offset MM (OpenPnP's Z = the calibration's + MM)")
    if hf.loss_mm * 1000 > ctx.opts.max_loss_um:
        z_at, px = hf.loss_at
        raise ctx.fail(
            f"{label}: OpenPnP's two-height model (units per pixel linear in Z, the camera's "
            f"location fixed) cannot represent this {role} camera's heights: off by up to "
            f"{hf.loss_mm * 1000:.2f} µm (at height {z_at:g} mm, pixel ({px[0]:.0f}, "
            f"{px[1]:.0f})), more than --max-loss-um {ctx.opts.max_loss_um:g}; the point "
            f"under OpenPnP's centre pixel moves {hf.drift_mm * 1000:.1f} µm between "
            f"{hf.heights[0]:g} and {hf.heights[1]:g} mm (a tilted camera, or its optical "
            f"axis off that pixel). Accept the loss with a larger --max-loss-um, or write one "
            f"height with --no-heights (OpenPnP is then off by up to "
            f"{hf.one_height_mm * 1000:.1f} µm at those heights)")
    upp_node = cam.node.child("units-per-pixel")
    assert upp_node is not None  # _camera checked it
    z1, z2 = object_z(hf.z1), object_z(hf.z2)
    ctx.set(upp_node, "z", num(z1), f"{label} units-per-pixel", "mm")
    upp2 = (fit.upp[0] * hf.ratio, fit.upp[1] * hf.ratio)
    _set_location(ctx, cam, cam.node.child("units-per-pixel-secondary"),
                  "units-per-pixel-secondary", (upp2[0], upp2[1], z2))
    _set_length(ctx, cam, "camera-primary-z", cam_z)
    _set_length(ctx, cam, "camera-secondary-z", cam_z)
    dz = _set_length(ctx, cam, "default-z", z1, keep=True)
    ctx.set(cam.node, ENABLE_3D, "true", label)
    ctx.notes.append(
        f"{label}: two heights: units per pixel {fit.upp[0]:.6g} at Z {z1:g} and "
        f"{upp2[0]:.6g} at Z {z2:g} (OpenPnP's Z; measured at {hf.heights[0]:g} … "
        f"{hf.heights[1]:g} mm); OpenPnP's map is within {hf.loss_mm * 1000:.2f} µm of the "
        f"calibration's over the image at those heights (the centre moves "
        f"{hf.drift_mm * 1000:.2f} µm; at one height it would be {hf.one_height_mm * 1000:.1f} "
        "µm)")
    if abs(dz - z1) > 1e-9:
        at = fit.upp[0] * float(hf.scale(hf.z1 + dz - z1))
        ctx.notes.append(f"{label}: default-z {dz:g} kept (the Z of objects of unknown "
                         f"height): OpenPnP uses {at:.6g} mm/px there")
    if ctx.cal.kind == "session":
        ctx.notes.append(f"{label}: the heights are those `calib heights --z` was given; "
                         f"OpenPnP's Z = them + --z-offset ({off:g}): make that OpenPnP's "
                         "nozzle Z touching the surface measured at each")
    if role == "bottom":
        ctx.notes.append(f"{label}: OpenPnP's bottom vision brings a part's underside to the "
                         f"camera's focal plane (head-offsets z {cam_z:g}), where it uses the "
                         "primary units per pixel")

