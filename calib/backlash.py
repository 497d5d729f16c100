"""The stage's backlash, measured by the session: a few points approached from the other side.

With the one-sided approach (:mod:`calib.approach`) every grid point is reached by a last
move in the configured direction, and the fitted map is the map for such moves: a point
commanded at ``C`` and approached that way shows the mark where the map puts ``C``. The
session adds a few points (kind ``backlash``) approached against that direction on x and y:
there the stage stops ``b`` beyond where the map expects it, so the map of their pixels
minus their commanded positions is each axis's backlash ``b`` (signed: along the usual
approach direction). θ: one point at θ = 0 approached against the θ direction, whose mark
is turned by ``b_θ`` against the θ = 0 point of the rotation centre's group (the angle of
the mark's corners).

:func:`measure_backlash` is pure: observations and the fitted map in, numbers with their
1σ out (calibration.json ``motion.backlash``), and :func:`backlash_checks` says when the
numbers make the session's result unsafe (the overshoot does not take the play up, or the
play is larger than the steps between the points).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["measure_backlash", "backlash_checks", "backlash_line", "mark_angle_deg",
           "MotionOfCalibration"]

FloatArray = NDArray[np.float64]


def mark_angle_deg(corners: Any) -> float:
    """The direction of a mark's first edge (corner 0 -> corner 1 and 3 -> 2 averaged), in
    image degrees."""
    c = np.asarray(corners, dtype=float).reshape(4, 2)
    e = (c[1] - c[0]) + (c[2] - c[3])
    return math.degrees(math.atan2(float(e[1]), float(e[0])))


def measure_backlash(obs: Sequence[Any], predict: Callable[[FloatArray], FloatArray], *,
                     mode: str, fixed_mark_xy: Any, direction: Sequence[int],
                     point_sigma_mm: float, mirrored: bool,
                     theta_sigma_deg: float | None = None) -> dict[str, Any] | None:
    """Each axis's backlash from the points approached from the other side.

    Parameters
    ----------
    obs : sequence of Observation
        All observations; those of kind ``backlash`` are used (θ = 0 or None: x, y; the θ
        one is the one at the θ group's position, compared with its θ = 0 point).
    predict : callable
        The fitted map, pixels (N, 2) -> fit targets (N, 2).
    mode, fixed_mark_xy
        The mount (the targets of a camera on the stage are ``mark - stage``).
    direction : (int, int, int)
        The usual approach direction of x, y, θ (+1 / -1).
    point_sigma_mm : float
        One point's 1σ per axis (stage repeatability and detection, as the misfit check's
        noise model); the σ of a mean of n points is the larger of it and the points' own
        scatter over √n.
    mirrored : bool
        The map is mirrored (image angles then turn the other way than the stage's θ, as
        they do for a camera on the stage).
    theta_sigma_deg : float, optional
        1σ of the difference of two captures' mark angles (the corners' noise over the
        mark's side).

    Returns
    -------
    dict or None
        ``{"x": {"value", "sigma", "n"}, "y": {...}, "theta": {...} or None, "unit": ...}``
        in mm (θ in degrees), or None when no point was approached from the other side.
    """
    from calib.mount import fit_targets

    xy = [o for o in obs if o.kind == "backlash" and not (o.theta or 0.0)
          and getattr(o, "approach", None) is not None and o.commanded is not None
          and o.approach[0] == -direction[0]]
    out: dict[str, Any] = {"unit": {"x": "mm", "y": "mm", "theta": "deg"}, "x": None,
                           "y": None, "theta": None}
    if xy:
        pix = np.array([o.pixel for o in xy], dtype=float)
        cmd = np.array([o.commanded for o in xy], dtype=float)
        d = np.asarray(predict(pix), dtype=float) - fit_targets(mode, cmd, fixed_mark_xy)
        sign = 1.0 if mode == "fixed_camera" else -1.0
        b = d * sign * np.asarray(direction[:2], dtype=float)
        n = len(xy)
        for k, axis in enumerate("xy"):
            spread = float(np.std(b[:, k], ddof=1)) if n > 1 else 0.0
            sigma = max(spread, float(point_sigma_mm)) / math.sqrt(n)
            out[axis] = {"value": float(np.mean(b[:, k])), "sigma": sigma, "n": n,
                         "spread": spread if n > 1 else None}
    out["theta"] = _theta_backlash(obs, direction[2], mirrored != (mode != "fixed_camera"),
                                   theta_sigma_deg)
    if out["x"] is None and out["theta"] is None:
        return None
    return out


def _theta_backlash(obs: Sequence[Any], direction: int, mirrored: bool,
                    sigma: float | None) -> dict[str, Any] | None:
    back = [o for o in obs if o.kind == "backlash" and o.theta is not None
            and o.corners is not None and getattr(o, "approach", None) is not None
            and len(o.approach) > 2 and o.approach[2] == -direction]
    if not back:
        return None
    b = back[0]
    ref = [o for o in obs if o.kind == "theta" and o.theta is not None and abs(o.theta) < 1e-6
           and o.corners is not None and o.commanded is not None
           and np.allclose(o.commanded, b.commanded, atol=1e-3)]
    if not ref:
        return None
    turn = mark_angle_deg(b.corners) - mark_angle_deg(ref[0].corners)
    turn = (turn + 180.0) % 360.0 - 180.0
    stage_turn = -turn if mirrored else turn  # (mirrored, or a camera turning with the stage)
    # approached the other way, the axis stops b beyond where it usually does
    value = stage_turn * direction
    return {"value": float(value), "sigma": sigma, "n": 1}


def backlash_checks(backlash: dict[str, Any] | None, *, overshoot_mm: float,
                    overshoot_deg: float, step_mm: float | None) -> list[str]:
    """Failed checks of a measured backlash: larger than the overshoot (the one-sided
    approach does not take the play up: the points do not all carry the same lag) or
    larger than the smallest step between the plan's points (no plan of such steps can
    position a stage that loose)."""
    if not backlash:
        return []
    failed = []
    for axis in ("x", "y", "theta"):
        b = backlash.get(axis)
        if not b:
            continue
        v = abs(float(b["value"]))
        unit = "°" if axis == "theta" else " mm"
        limit, key = ((overshoot_deg, "motion.overshoot_deg") if axis == "theta"
                      else (overshoot_mm, "motion.overshoot_mm"))
        if v > limit:
            failed.append(f"the measured backlash in {axis} ({v:.4g}{unit}) is larger than "
                          f"{key} = {limit:g}: the one-sided approach does not take the play "
                          f"up; set {key} above {v * 1.5:.3g}")
        if axis != "theta" and step_mm is not None and v > step_mm:
            failed.append(f"the measured backlash in {axis} ({v:.4g} mm) is larger than the "
                          f"step of the plan ({step_mm:.4g} mm between neighbouring points): "
                          "the stage cannot position to the plan's resolution; check the "
                          "belts and couplings, or plan fewer, wider-spaced points")
    return failed


def backlash_line(backlash: dict[str, Any] | None) -> str | None:
    """``backlash: x 29.6 ± 0.8 µm, y 50.4 ± 0.8 µm, θ 0.020 ± 0.001° (3 points ...)``."""
    if not backlash:
        return None
    parts = []
    for axis, scale, unit, fmt in (("x", 1000.0, " µm", ".1f"), ("y", 1000.0, " µm", ".1f"),
                                   ("theta", 1.0, "°", ".3f")):
        b = backlash.get(axis)
        if not b:
            continue
        s = b.get("sigma")
        pm = "" if s is None else f" ± {s * scale:{fmt}}"
        parts.append(f"{'θ' if axis == 'theta' else axis} {b['value'] * scale:{fmt}}{pm}{unit}")
    n = (backlash.get("x") or backlash.get("theta") or {}).get("n", 0)
    return (f"backlash (1σ): {', '.join(parts)} (from {n} point(s) approached from the other "
            "side)")


class MotionOfCalibration:
    """What a loaded calibration says of the moves (:class:`calib.calibration.Calibration`
    has these): the approach its map holds for and the backlash measured."""

    data: dict[str, Any]

    @property
    def approach(self) -> dict[str, Any] | None:
        """How the stage approached the measuring points (calibration.json
        ``motion.approach``: ``mode`` one_sided / direct, ``direction`` per axis,
        ``overshoot_mm``, ``text``): the map holds for moves that end the same way (with
        backlash, a target approached from the other side lands ``b`` away); None when not
        recorded."""
        return (self.data.get("motion") or {}).get("approach")

    @property
    def backlash(self) -> dict[str, Any] | None:
        """The stage's backlash the session measured (calibration.json ``motion.backlash``:
        per axis ``value`` and ``sigma``, mm or degrees), or None."""
        return (self.data.get("motion") or {}).get("backlash")
