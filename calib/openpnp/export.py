"""The calibration written into an OpenPnP ``machine.xml``: which settings, and how.

:func:`patch_machine` edits a user's machine.xml in place (:mod:`calib.openpnp.xmldoc`:
every element it does not set stays byte for byte) and returns the new file with the list
of what changed, old → new. Each group of settings is one *section* (:data:`SECTIONS`), a
function of the export's context (:class:`calib.openpnp.context.Context`); a camera's
two heights (:mod:`calib.openpnp.heights`) and the measured backlash
(:mod:`calib.openpnp.backlash`) are the last two.

What is written (element and attribute names as OpenPnP serializes them):

- head camera (``looking="Down"``, on the head): ``rotation``, ``flip-x``, ``flip-y``,
  ``units-per-pixel`` x/y, ``head-offsets`` x/y (what OpenPnP's centre pixel sees,
  relative to the head), ``calibration`` (the lens: ``enabled``, ``camera-matrix``,
  ``distortion-coefficients``);
- bottom camera (``looking="Up"``): the same, its ``head-offsets`` x/y being its absolute
  location (``AbstractHeadMountable.getLocation()``: no axes, so just the offsets);
- the nozzle's ``head-offsets`` x/y: the θ axis (``ReferenceNozzle.toHeadLocation()``
  subtracts the runout and then the head offsets);
- the runout, in the nozzle tip's ``calibration``: ``enabled="true"``,
  ``recalibration-trigger="Manual"`` (``ReferenceNozzleTipCalibration``: ``NozzleTipChange``
  and ``MachineHome`` re-measure it at homing, ``NozzleTipChangeInJob`` drops it at a tip
  change — ``isRecalibrateOn…Needed()`` and ``ReferenceNozzle.home()/loadNozzleTip()``),
  and the nozzle's entry of ``runout-compensation-lookup``: a
  ``ModelBasedRunoutCameraOffsetCompensation`` (the default algorithm's model) with the
  radius, ``phase-shift`` and a zero camera offset (``center-x/y``: its
  ``getCameraOffset()`` would move the bottom camera's location for this nozzle).

Z values (``head-offsets`` z; ``units-per-pixel`` z unless the camera is written at two
heights), the cameras' other settings, the axes (but their backlash), the drivers and
every other element are left as they are.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from importlib import resources
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.openpnp.backlash import backlash_section
from calib.openpnp.context import Change, Context, ExportOptions, ExportResult, num, same
from calib.openpnp.heights import heights_section
from calib.openpnp.machine import MachineXml, Mountable
from calib.openpnp.model import CameraFit, fit_camera, keystone_loss, runout_model
from calib.openpnp.source import Calibrated, CameraMap
from calib.openpnp.xmldoc import Node, escape_attr

__all__ = ["ExportOptions", "Change", "ExportResult", "patch_machine", "template_machine",
           "SECTIONS", "RUNOUT_CLASS", "FRAME_TOLERANCE_MM"]

FloatArray = NDArray[np.float64]

#: The runout model written (``ReferenceNozzleTipCalibration.java``; its default algorithm
#: ``ModelCameraOffsetAffine`` creates this class).
RUNOUT_CLASS = ("org.openpnp.machine.reference.ReferenceNozzleTipCalibration"
                "$ModelBasedRunoutCameraOffsetCompensation")
#: How far the head camera's head offsets may move before the export asks which machine
#: frame to keep (OpenPnP's centre pixel is half a pixel from ours: tens of µm).
FRAME_TOLERANCE_MM = 0.05
#: The keystone's loss refused above --max-loss-um within this fraction of the image's
#: smaller side from its centre (OpenPnP's vision measures what it has centred there).
KEYSTONE_RADIUS = 0.1
#: Geometry a camera element may hold that the export cannot reproduce (must be 0 / false).
_IMAGE_STEPS = ("crop-width", "crop-height", "scale-width", "scale-height", "offset-x",
                "offset-y")
_ADVANCED = "overriding-old-transforms-and-distortion-correction-settings"


# ---------------------------------------------------------------------- cameras
def _check_camera(ctx: Context, cam: Mountable, cmap: CameraMap) -> None:
    n = cam.node
    for a in _IMAGE_STEPS:
        v = n.attrs.get(a, "0")
        try:
            nonzero = float(v) != 0.0
        except ValueError:
            nonzero = True
        if nonzero:
            raise ctx.fail(f"{cam.label()} has {a}=\"{v}\": OpenPnP then crops, scales or "
                           "shifts the image the calibration saw whole; set it to 0 (and "
                           "calibrate with the camera as OpenPnP delivers it) before exporting")
    if n.attrs.get("deinterlace", "false") == "true":
        raise ctx.fail(f"{cam.label()} has deinterlace=\"true\": the rows OpenPnP sees are "
                       "not the image's; turn it off before exporting")
    adv = n.child("advanced-calibration")
    if adv is not None and adv.attrs.get(_ADVANCED) == "true":
        if not ctx.opts.replace_advanced_calibration:
            raise ctx.fail(
                f"{cam.label()} uses OpenPnP's advanced camera calibration ({_ADVANCED}="
                f"\"true\", line {adv.line}): it replaces the rotation, flips, lens and units "
                "per pixel this export writes; pass --replace-advanced-calibration to turn it "
                "off in the file (it is kept, only no longer applied), or turn it off in "
                "OpenPnP")
        ctx.set(adv, _ADVANCED, "false", f"{cam.label()} advanced-calibration")
    w, h = cmap.size
    pw, ph = n.attrs.get("preferred-width"), n.attrs.get("preferred-height")
    if pw and ph and pw.isdigit() and ph.isdigit() and int(pw) and int(ph) and (
            (int(pw), int(ph)) != (w, h)):
        raise ctx.fail(f"{cam.label()} captures {pw}×{ph} (preferred-width/height) but the "
                       f"calibration saw {w}×{h} images: calibrate at the resolution OpenPnP "
                       "uses, or set it to the calibration's")


def _lens_xml(lens: Any) -> tuple[str, str]:
    k = lens.camera_matrix.reshape(-1)  # row-major, as LensCalibrationParams.commit() puts it
    d = np.asarray(lens.dist_coeffs, float).reshape(-1)[:5]
    return ", ".join(num(v) for v in k), ", ".join(num(v) for v in d)


def _lens_beyond_k3(lens: Any, cmap: CameraMap) -> float:
    """mm lost at worst over the image by dropping coefficients OpenPnP has no place for."""
    extra = {k: getattr(lens, k, 0.0) for k in ("k4", "k5", "k6")}
    if not any(extra.values()):
        return 0.0
    import dataclasses

    from calib.openpnp.model import _grid

    five = dataclasses.replace(lens, **{k: 0.0 for k in extra})
    g = _grid(*cmap.size, 21)
    a = lens.undistort(g)
    b = five.undistort(g)
    lin = cmap.matrix[:2, :2]
    return float(np.max(np.linalg.norm((a - b) @ lin.T, axis=1)))


def _write_lens(ctx: Context, cam: Mountable, cmap: CameraMap) -> None:
    node, label = cam.node, cam.label()
    cal = node.child("calibration")
    lens = cmap.lens
    if lens is None:
        # LensCalibrationParams: enabled="false" (an enabled all-zero matrix breaks OpenPnP)
        if cal is not None:
            ctx.set(cal, "enabled", "false", f"{label} calibration (lens)")
        return
    loss = _lens_beyond_k3(lens, cmap)
    if loss * 1000 > ctx.opts.max_loss_um:
        raise ctx.fail(f"{label}: the lens has coefficients beyond k1 k2 p1 p2 k3 (rational "
                       f"k4..k6) and OpenPnP keeps five (LensCalibrationParams): dropping them "
                       f"moves points up to {loss * 1000:.2f} µm (limit --max-loss-um "
                       f"{ctx.opts.max_loss_um:g})")
    km, dc = _lens_xml(lens)
    if cal is None:
        xml = ('<calibration enabled="true">\n'
               f'   <camera-matrix length="9">{km}</camera-matrix>\n'
               f'   <distortion-coefficients length="5">{dc}</distortion-coefficients>\n'
               '</calibration>')
        ctx.doc.insert_child(node, xml)
        ctx.added(f"{label} calibration (lens)", f"enabled, camera-matrix [{km}], "
                                                 f"distortion-coefficients [{dc}]")
        return
    ctx.set(cal, "enabled", "true", f"{label} calibration (lens)")
    for tag, text, length in (("camera-matrix", km, "9"), ("distortion-coefficients", dc, "5")):
        el = cal.child(tag)
        if el is None:
            ctx.doc.insert_child(cal, f'<{tag} length="{length}">{text}</{tag}>')
            ctx.added(f"{label} calibration {tag}", text)
            continue
        if el.attrs.get("length") != length:
            ctx.set(el, "length", length, f"{label} calibration {tag}")
        if not _same_list(el.text, text):
            ctx.changes.append(Change(f"{label} calibration {tag}", el.text.strip(), text))
            ctx.doc.set_text(el, text)


def _same_list(old: str, new: str) -> bool:
    try:
        a = [float(v) for v in old.split(",") if v.strip()]
        b = [float(v) for v in new.split(",")]
    except ValueError:
        return False
    return a == b


def _camera(ctx: Context, role: str, cam: Mountable, cmap: CameraMap) -> CameraFit:
    """Check and write a camera's image steps, units per pixel and lens; return the fit."""
    _check_camera(ctx, cam, cmap)
    n = cam.node
    flips = (n.attrs.get("flip-x", "false") == "true", n.attrs.get("flip-y", "false") == "true")
    fit = fit_camera(cmap.matrix, cmap.size, flips=flips)
    if fit.loss_mm * 1000 > ctx.opts.max_loss_um:
        u, v = fit.loss_at_px
        raise ctx.fail(
            f"{cam.label()}: OpenPnP's camera model (rotation, flips, x/y units per pixel: "
            "a similarity, or a scale along the transformed image's axes) cannot represent "
            f"this {role} camera's calibration: the nearest settings are off by up to "
            f"{fit.loss_mm * 1000:.2f} µm (at pixel ({u:.0f}, {v:.0f})), more than --max-loss-um "
            f"{ctx.opts.max_loss_um:g}. Calibrate with a similarity model, or accept the loss "
            "with a larger --max-loss-um")
    if cmap.keystone is not None:
        _keystone(ctx, role, cam, cmap)
    upp = n.child("units-per-pixel")
    if upp is None:
        raise ctx.fail(f"{cam.label()} has no <units-per-pixel> (OpenPnP requires one)")
    ctx.mx.millimetres(upp, cam.label())
    label = cam.label()
    ctx.set(n, "rotation", num(fit.steps.rotation_deg), label, "°")
    ctx.set(n, "flip-x", "true" if fit.steps.flip_x else "false", label)
    ctx.set(n, "flip-y", "true" if fit.steps.flip_y else "false", label)
    ctx.set(upp, "x", num(fit.upp[0]), f"{label} units-per-pixel", "mm/px")
    ctx.set(upp, "y", num(fit.upp[1]), f"{label} units-per-pixel", "mm/px")
    _write_lens(ctx, cam, cmap)
    ctx.fits[role] = fit
    if fit.loss_mm > 1e-6:
        ctx.notes.append(f"{label}: OpenPnP's model represents the calibration to "
                         f"{fit.loss_mm * 1000:.3f} µm at worst over the image")
    return fit


def _keystone(ctx: Context, role: str, cam: Mountable, cmap: CameraMap) -> None:
    """A tilted camera's keystone: OpenPnP gets the map at the image centre; the loss is
    stated over the image, and refused above --max-loss-um within
    :data:`KEYSTONE_RADIUS` of the centre (where OpenPnP's vision measures: its fiducial
    locator and bottom vision centre what they measure and look again)."""
    assert cmap.keystone is not None
    c, g = cmap.keystone
    whole, at = keystone_loss(cmap.matrix, cmap.size, c, g)
    radius = KEYSTONE_RADIUS * min(cmap.size)
    near, near_at = keystone_loss(cmap.matrix, cmap.size, c, g, radius_px=radius)
    tilt = f"keystone g = ({g[0]:.3g}, {g[1]:.3g}) /px"
    if near * 1000 > ctx.opts.max_loss_um:
        raise ctx.fail(
            f"{cam.label()}: the {role} camera's keystone ({tilt}: a tilted camera) is not in "
            "OpenPnP's camera model: its map is off by up to "
            f"{near * 1000:.2f} µm within {radius:.0f} px of the image centre (at pixel "
            f"({near_at[0]:.0f}, {near_at[1]:.0f})), more than --max-loss-um "
            f"{ctx.opts.max_loss_um:g}, and {whole * 1000:.2f} µm at worst over the image. "
            "Mount the camera square to the stage, or accept the loss with a larger "
            "--max-loss-um")
    ctx.keystone[role] = (whole, near)
    ctx.notes.append(
        f"{cam.label()}: the camera is tilted ({tilt}); OpenPnP gets its map at the image "
        f"centre: off by {near * 1000:.2f} µm at most within {radius:.0f} px of the centre "
        f"(where OpenPnP's vision measures what it has centred) and by {whole * 1000:.2f} µm "
        "at the image's edge")


def _head_offsets(ctx: Context, hm: Mountable) -> Node:
    ho = hm.node.child("head-offsets")
    if ho is None:
        raise ctx.fail(f"{hm.label()} has no <head-offsets> (OpenPnP writes one for every "
                       f"{hm.kind})")
    ctx.mx.millimetres(ho, f"{hm.label()} head-offsets")
    return ho


def _offsets_xy(node: Node) -> FloatArray:
    try:
        return np.array([float(node.attrs.get("x", "0")), float(node.attrs.get("y", "0"))])
    except ValueError:
        return np.full(2, math.nan)


def _write_offsets(ctx: Context, hm: Mountable, xy: FloatArray) -> None:
    ho = _head_offsets(ctx, hm)
    ctx.set(ho, "x", num(xy[0]), f"{hm.label()} head-offsets", "mm")
    ctx.set(ho, "y", num(xy[1]), f"{hm.label()} head-offsets", "mm")


def head_camera_section(ctx: Context) -> None:
    """The head camera: image steps, units per pixel, lens, and (cell) its head offsets."""
    cmap = ctx.cal.head
    if cmap is None:
        return
    cam = ctx.mx.pick_camera("Down", ctx.opts.head_camera, "--head-camera")
    ctx.head_cam = cam
    if ctx.cal.nozzle_xy is not None:
        ctx.nozzle = ctx.mx.pick_nozzle(cam.head, ctx.opts.nozzle)
    ctx.mx.machine_axes_are_raw(cam)
    fit = _camera(ctx, "head", cam, cmap)
    if not cmap.located:
        ctx.notes.append(f"{cam.label()}: head-offsets left as they are (a camera-on-head "
                         "session calibration does not know the camera's place on the head; "
                         "`calib cell` measures it)")
        return
    old = _offsets_xy(_head_offsets(ctx, cam))
    delta = fit.location - old
    frame = ctx.opts.frame
    moved = float(np.hypot(*delta)) if np.all(np.isfinite(delta)) else math.inf
    if frame is None:
        if moved > FRAME_TOLERANCE_MM:
            others = _other_offsets(ctx, cam)
            raise ctx.fail(
                f"{cam.label()}: its head-offsets would move by ({delta[0]:+.4f}, "
                f"{delta[1]:+.4f}) mm, from ({old[0]:.4f}, {old[1]:.4f}) to the calibration's "
                f"({fit.location[0]:.4f}, {fit.location[1]:.4f}). OpenPnP's machine frame is "
                "anchored there: every location taught in it (feeders, boards, nozzle tip "
                "changer, park, fiducials" + (f"; and {others}" if others else "")
                + ") would move with it. Choose: --frame head-camera keeps the camera's "
                "offsets and writes the nozzle and the bottom camera in that frame (OpenPnP's "
                "coordinates = the calibration's stage coordinates + that shift), or --frame "
                "calibration writes the calibration's frame (re-teach what was taught)")
        frame = "calibration"
    if frame == "head-camera":
        ctx.shift = -delta if np.all(np.isfinite(delta)) else np.zeros(2)
        ctx.notes.append(f"{cam.label()}: head-offsets kept; the nozzle and the bottom camera "
                         f"are written in that frame: OpenPnP's x, y = the calibration's stage "
                         f"x, y + ({ctx.shift[0]:+.4f}, {ctx.shift[1]:+.4f}) mm")
        return
    if frame != "calibration":
        raise ctx.fail(f"--frame {frame!r}: expected 'calibration' or 'head-camera'")
    _write_offsets(ctx, cam, fit.location)
    if moved > 1e-3:
        others = _other_offsets(ctx, cam)
        ctx.notes.append(
            f"{cam.label()}: OpenPnP's machine frame moves by ({delta[0] * 1000:+.1f}, "
            f"{delta[1] * 1000:+.1f}) µm with its head-offsets: locations taught before "
            "move with it" + (f"; not written by the export: {others}" if others else ""))


def _other_offsets(ctx: Context, cam: Mountable) -> str:
    """Other head-mountables of the head with x/y offsets (they share the head frame)."""
    out = []
    for n in ctx.mx.nozzles():
        if n.head is cam.head and (ctx.nozzle is None or n.node is not ctx.nozzle.node):
            out.append(n.label())
    for c in ctx.mx.cameras():
        if c.head is cam.head and c.node is not cam.node:
            out.append(c.label())
    for h, a in ctx.mx.actuators():
        ho = a.child("head-offsets")
        if h is cam.head and ho is not None and np.any(_offsets_xy(ho) != 0):
            out.append(f"actuator {a.attrs.get('id', '?')} (line {a.line})")
    return ", ".join(out)


def bottom_camera_section(ctx: Context) -> None:
    """The bottom camera: image steps, units per pixel, lens, its absolute location."""
    cmap = ctx.cal.bottom
    if cmap is None:
        return
    cam = ctx.mx.pick_camera("Up", ctx.opts.bottom_camera, "--bottom-camera")
    if cam.head is not None:
        raise ctx.fail(f"{cam.label()} looks up but rides on a head: the export needs the "
                       "machine's fixed up-looking camera")
    ctx.bottom_cam = cam
    fit = _camera(ctx, "bottom", cam, cmap)
    _write_offsets(ctx, cam, fit.location + ctx.shift)


def nozzle_section(ctx: Context) -> None:
    """The nozzle's head offsets: its θ axis in the head frame."""
    if ctx.cal.nozzle_xy is None:
        return
    noz = ctx.nozzle
    if noz is None:
        head = ctx.head_cam.head if ctx.head_cam is not None else None
        noz = ctx.nozzle = ctx.mx.pick_nozzle(head, ctx.opts.nozzle)
    ctx.mx.machine_axes_are_raw(noz)
    before = _offsets_xy(_head_offsets(ctx, noz))
    new = np.asarray(ctx.cal.nozzle_xy, float) + ctx.shift
    _write_offsets(ctx, noz, new)
    if np.any(before != 0) and float(np.hypot(*(new - before))) > 0.01:
        # ReferenceNozzle.adjustHeadOffsetsDependencies(): a GUI edit would move these too
        for h, a in ctx.mx.actuators():
            ho = a.child("head-offsets")
            if h is noz.head and ho is not None and float(
                    np.hypot(*(_offsets_xy(ho) - before))) <= 0.01:
                ctx.notes.append(
                    f"actuator {a.attrs.get('id', '?')} (line {a.line}) has the nozzle's old "
                    f"head-offsets ({before[0]:g}, {before[1]:g}): if it rides on the nozzle, "
                    f"set it to ({new[0]:.4f}, {new[1]:.4f}) (OpenPnP does that when the "
                    "nozzle is edited in its GUI; the export changes only what it measured)")


def runout_section(ctx: Context) -> None:
    """The runout in the nozzle tip's runout model (``runout-compensation-lookup``)."""
    noz = ctx.nozzle
    if noz is None:
        return
    if ctx.cal.runout_xy is None:
        ctx.notes.append(f"{noz.label()}: the runout was not measured (no tip step): the "
                         "nozzle tip's runout calibration is left as it is")
        return
    tip = ctx.mx.nozzle_tip(noz, ctx.opts.nozzle_tip)
    tlabel = f"nozzle tip {tip.attrs.get('id', '?')} (line {tip.line})"
    radius, phase = runout_model(ctx.cal.runout_xy)
    model = (f'<runout-compensation class="{RUNOUT_CLASS}" center-x="0.0" center-y="0.0" '
             f'radius="{num(radius)}" phase-shift="{num(phase)}" units="Millimeters"/>')
    entry = f"<entry>\n   <string>{escape_attr(noz.id)}</string>\n   {model}\n</entry>"
    said = f"radius {num(radius)} mm, phase-shift {num(phase)}° (nozzle {noz.id})"
    cal = tip.child("calibration")
    if cal is None:
        ctx.doc.insert_child(tip, '<calibration enabled="true" recalibration-trigger="Manual">\n'
                             '   <runout-compensation-lookup class="java.util.HashMap">\n'
                             + "\n".join("      " + ln for ln in entry.split("\n")) + "\n"
                             '   </runout-compensation-lookup>\n</calibration>')
        ctx.added(f"{tlabel} calibration", f'enabled, recalibration-trigger Manual, {said}')
        return
    what = f"{tlabel} calibration"
    ctx.set(cal, "enabled", "true", what)
    ctx.set(cal, "recalibration-trigger", "Manual", what)
    lookup = cal.child("runout-compensation-lookup")
    if lookup is None:
        ctx.doc.insert_child(cal, '<runout-compensation-lookup class="java.util.HashMap">\n'
                             + "\n".join("   " + ln for ln in entry.split("\n"))
                             + "\n</runout-compensation-lookup>")
        ctx.added(f"{what} runout-compensation-lookup", said)
        return
    for e in lookup.all("entry"):
        key = e.child("string")
        if key is not None and key.text.strip() == noz.id:
            old = e.child("runout-compensation")
            if old is None:
                ctx.doc.replace(e, entry)
                ctx.added(f"{what} runout-compensation for {noz.id}", said)
                return
            unchanged = old.attrs.get("class") == RUNOUT_CLASS and old.attrs.get(
                "units", "Millimeters") == "Millimeters" and all(
                same(old.attrs.get(k, "0.0"), v) for k, v in (
                    ("center-x", "0.0"), ("center-y", "0.0"), ("radius", num(radius)),
                    ("phase-shift", num(phase))))
            if unchanged:
                return
            a = old.attrs
            was = (f"{a.get('class', '?').rsplit('$', 1)[-1]} radius {a.get('radius', '?')}, "
                   f"phase-shift {a.get('phase-shift', '?')}, center ({a.get('center-x', '0')}, "
                   f"{a.get('center-y', '0')})")
            ctx.doc.replace(old, model)
            ctx.changes.append(Change(f"{what} runout-compensation for {noz.id}", was,
                                      f"{RUNOUT_CLASS.rsplit('$', 1)[-1]} {said}, center (0, 0)"))
            return
    ctx.doc.insert_child(lookup, entry)
    ctx.added(f"{what} runout-compensation for {noz.id}", said)


#: The sections, in order (the heights and the backlash need the cameras and the nozzle).
SECTIONS: tuple[Callable[[Context], None], ...] = (
    head_camera_section, bottom_camera_section, nozzle_section, runout_section,
    heights_section, backlash_section)


def patch_machine(mx: MachineXml, cal: Calibrated, opts: ExportOptions | None = None
                  ) -> ExportResult:
    """The machine.xml with the calibration written into it (nothing is written to disk).

    Raises
    ------
    MachineFileError
        What the file or the calibration does not allow (the message names the element
        and says what to do); nothing of the file is changed.
    """
    ctx = Context(mx, cal, opts or ExportOptions())
    for section in SECTIONS:
        section(ctx)
    data = ctx.doc.result()
    MachineXml(data, f"{mx.where} (as patched)")  # still well-formed and OpenPnP's
    return ExportResult(data, ctx.changes, ctx.notes, ctx.fits, ctx.heights, ctx.keystone)


def template_machine() -> MachineXml:
    """The machine.xml written when no ``--machine`` is given: OpenPnP's default shape."""
    data = resources.files("calib.openpnp").joinpath("machine_template.xml").read_bytes()
    return MachineXml(data, "machine.xml (template)")
