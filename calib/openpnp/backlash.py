"""The measured backlash, written into OpenPnP's axes.

OpenPnP compensates backlash per controller axis
(``machine/reference/axis/ReferenceControllerAxis.java``): ``backlash-compensation-method``,
``<backlash-offset value units>`` and ``backlash-speed-factor``. How the motion planner
applies them (``machine/reference/driver/AbstractMotionPlanner.java``,
``createBacklashCompensatedMotion()``):

- ``OneSidedPositioning``: every move first goes to ``target + offset``, then to the
  target at the speed factor; ``OneSidedOptimizedPositioning`` does that only when the
  move runs in the offset's direction (it would otherwise arrive from the wrong side).
  The last move onto a target therefore runs *against* the offset's sign; the offset
  need only be at least the backlash.
- ``DirectionalCompensation`` (and ``DirectionalSneakUp``): a move in the offset's
  direction goes ``offset`` farther; positions are then those of the moves that run
  against it. The offset must be the backlash itself.

The calibration's map holds for moves that end in its approach direction ``d`` (+1: the
last move increases the axis; calibration.json ``motion.approach.direction``), and the
backlash ``b`` (``motion.backlash``, with 1σ) is signed along it (b > 0: the usual play).
So OpenPnP's offset is ``−d·|offset|``: one-sided methods take ``b + 3σ`` (the play taken
up but for one time in a thousand), the directional ones ``b`` (what they leave is σ). An
axis whose method is ``None`` gets ``OneSidedOptimizedPositioning`` — what the calibration
did: a pre-move only when a move would arrive from the wrong side. The speed factor is left
as it is (the play taken up does not depend on the speed).

The axes are the nozzle's (else the head camera's) ``axis-X-id`` / ``axis-Y-id`` and the
nozzle's ``axis-rotation-id``; an axis the calibration did not measure (``null``), or
whose backlash is not significant (≤ 2σ), is not touched.
"""

from __future__ import annotations

import math
from typing import Any

from calib.openpnp.context import Context, length_of, num
from calib.openpnp.machine import CONTROLLER_AXIS, Mountable

__all__ = ["backlash_section", "offset_for", "METHODS", "MAX_BACKLASH"]

#: ``ReferenceControllerAxis.BacklashCompensationMethod``.
METHODS = ("None", "OneSidedPositioning", "OneSidedOptimizedPositioning",
           "DirectionalCompensation", "DirectionalSneakUp")
_ONE_SIDED = ("OneSidedPositioning", "OneSidedOptimizedPositioning")
_DIRECTIONAL = ("DirectionalCompensation", "DirectionalSneakUp")
#: Larger than this is not a belt's or a screw's play: a calibration to look at.
MAX_BACKLASH = {"x": 1.0, "y": 1.0, "theta": 2.0}
_UNIT = {"x": "mm", "y": "mm", "theta": "°"}


def offset_for(method: str, value: float, sigma: float, direction: int) -> float:
    """OpenPnP's ``backlash-offset`` for a measured backlash (``value`` ± ``sigma``, signed
    along the approach ``direction``) under ``method``."""
    size = value if method in _DIRECTIONAL else value + 3.0 * sigma
    return -float(direction) * size


def _axes(ctx: Context) -> tuple[Mountable | None, dict[str, str | None]]:
    hm = ctx.nozzle if ctx.nozzle is not None else ctx.head_cam
    if hm is None:
        return None, {}
    ids = {"x": hm.node.attrs.get("axis-X-id"), "y": hm.node.attrs.get("axis-Y-id"),
           "theta": (ctx.nozzle.node.attrs.get("axis-rotation-id")
                     if ctx.nozzle is not None else None)}
    return hm, ids


def _measured(ctx: Context, axis: str, entry: Any) -> tuple[float, float] | None:
    if entry is None:
        return None
    where = f"{ctx.cal.path}: motion.backlash.{axis}"
    try:
        value, sigma = float(entry["value"]), float(entry.get("sigma") or 0.0)
    except (KeyError, TypeError, ValueError, AttributeError):
        raise ctx.fail(f"{where}: expected {{value, sigma, n}}, got {entry!r}") from None
    if not (math.isfinite(value) and math.isfinite(sigma) and sigma >= 0):
        raise ctx.fail(f"{where}: value {value!r} ± {sigma!r} is not a measurement")
    if abs(value) > MAX_BACKLASH[axis]:
        raise ctx.fail(f"{where}: a backlash of {value:g} {_UNIT[axis]} is larger than "
                       f"plausible ({MAX_BACKLASH[axis]:g} {_UNIT[axis]}): look at the "
                       "calibration (a lost step or a slipping belt?) before writing it into "
                       "OpenPnP, or leave the axes as they are with --no-backlash")
    return value, sigma


def backlash_section(ctx: Context) -> None:
    """The axes' backlash compensation from the calibration's ``motion.backlash``."""
    motion = ctx.cal.motion or {}
    measured = motion.get("backlash")
    if not measured:
        return
    if not ctx.opts.backlash:
        ctx.notes.append("the measured backlash is not written (--no-backlash)")
        return
    approach = motion.get("approach") or {}
    if approach.get("mode") != "one_sided":
        ctx.notes.append("the backlash is not written: the calibration approached its points "
                         f"straight from the previous one (motion.approach mode "
                         f"{approach.get('mode')!r}), so its map holds for no one direction")
        return
    dirs = approach.get("direction") or {}
    hm, ids = _axes(ctx)
    axes = ctx.mx.axes()
    for axis in ("x", "y", "theta"):
        got = _measured(ctx, axis, measured.get(axis))
        if got is None:
            continue
        value, sigma = got
        unit = _UNIT[axis]
        if value < -2.0 * sigma:
            ctx.notes.append(
                f"{axis}: the calibration measured {value:.4g} ± {sigma:.2g} {unit}: the axis "
                "stops short when approached from the other side (overshoot, not play), which "
                "OpenPnP's backlash compensation cannot take; the axis is left as it is")
            continue
        if value <= 2.0 * sigma:
            ctx.notes.append(f"{axis} backlash {value:.4g} ± {sigma:.2g} {unit}: not "
                             "significant (≤ 2σ); the axis is left as it is")
            continue
        sign = dirs.get(axis, "+")
        if sign not in ("+", "-"):
            raise ctx.fail(f"{ctx.cal.path}: motion.approach.direction.{axis}: expected "
                           f"'+' or '-', got {sign!r}")
        direction = 1 if sign == "+" else -1
        aid = ids.get(axis)
        if not aid:
            what = ("the head camera" if hm is None or hm.kind == "camera" else hm.label())
            if axis == "theta" and ctx.nozzle is None:
                ctx.notes.append(f"θ backlash {value:.4g} ± {sigma:.2g}°: no nozzle in this "
                                 "export, its rotation axis is left as it is")
                continue
            if not axes:
                ctx.notes.append(
                    f"{axis} backlash {value:.4g} ± {sigma:.2g} {unit}: the file has no axes "
                    f"to write it into; in OpenPnP set the {axis.upper()} axis's backlash "
                    "compensation OneSidedOptimizedPositioning, offset "
                    f"{num(offset_for('OneSidedOptimizedPositioning', value, sigma, direction))}")
                continue
            letter = {"x": "X", "y": "Y", "theta": "rotation"}[axis]
            raise ctx.fail(f"{what} has no axis-{letter}-id: the {axis} backlash "
                           f"({value:.4g} {unit}) has no axis to go to; give it its axes in "
                           "OpenPnP, or leave the axes as they are with --no-backlash")
        _write_axis(ctx, axis, axes.get(aid), aid, value, sigma, direction)


def _write_axis(ctx: Context, axis: str, node: Any, aid: str, value: float, sigma: float,
                direction: int) -> None:
    if node is None:
        raise ctx.fail(f"the {axis} axis {aid!r} (the nozzle's/head camera's axis id) names no "
                       "<axis> of the machine; nothing was written")
    label = f"axis {node.attrs.get('name', aid)} ({aid}, line {node.line})"
    if node.attrs.get("class") != CONTROLLER_AXIS:
        raise ctx.fail(f"{label} is a {node.attrs.get('class', '?').rsplit('.', 1)[-1]}: "
                       "OpenPnP compensates backlash on controller axes only; write the "
                       f"{axis} backlash on the controller axis behind it, or pass --no-backlash")
    old = node.attrs.get("backlash-compensation-method", "None")
    if old not in METHODS:
        raise ctx.fail(f"{label}: backlash-compensation-method=\"{old}\" is not one of "
                       f"OpenPnP's ({', '.join(METHODS)})")
    method = old if old in _ONE_SIDED + _DIRECTIONAL else "OneSidedOptimizedPositioning"
    offset = offset_for(method, value, sigma, direction)
    el = node.child("backlash-offset")
    unit = _UNIT[axis]
    if el is None:
        ctx.doc.insert_child(node, f'<backlash-offset value="{num(offset)}" '
                             'units="Millimeters"/>')
        ctx.added(f"{label} backlash-offset", f"{num(offset)} {unit}")
    else:
        length_of(el, f"{label} backlash-offset", ctx.mx)
        ctx.set(el, "value", num(offset), f"{label} backlash-offset", unit)
    ctx.set(node, "backlash-compensation-method", method, label)
    how = ("the last move onto a target " + ("increases" if direction > 0 else "decreases")
           + f" {axis}, as in the calibration")
    ctx.notes.append(f"{label}: backlash {value * (1000 if unit == 'mm' else 1):.4g} ± "
                     f"{sigma * (1000 if unit == 'mm' else 1):.2g} "
                     f"{'µm' if unit == 'mm' else '°'} measured; {method} with offset "
                     f"{num(offset)} {unit}: {how}"
                     + (f" (a directional method leaves the 1σ, {sigma:.2g} {unit})"
                        if method in _DIRECTIONAL else ""))
