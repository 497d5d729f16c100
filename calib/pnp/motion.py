"""How ``calib cell`` moves onto its points: the one-sided approach, the backlash, the settle.

The session's machinery (:mod:`calib.approach`, :mod:`calib.backlash`, :mod:`calib.settle`,
``[motion]``: :class:`calib.motionconfig.MotionConfig`) applied to the cell:

* **One-sided approach.** Every point of every step — the camera grids, the pick, the
  place, the look, the θ circle and the tip's angles — is reached by a last move in
  ``motion.direction_*`` (:class:`calib.pnp.head.CellHead` makes the pre-moves), so the
  stage's backlash is the same constant at every point and the links absorb it: the
  calibration holds for moves made the same way, which ``cell_calibration.json``
  (``motion.approach``) and every returned :class:`calib.pnp.ops.HeadMove` say. A
  pre-move obeys what the move obeys: the stage limits, Safe Z, and below Safe Z the
  bottom camera's low zone (:func:`check_cell_plan` refuses a plan whose pre-moves would
  leave them, before anything moves).
* **Backlash measured.** ``motion.backlash_points`` points of kind ``backlash`` after the
  ``down`` grid, the head camera over the slide approached against the usual direction on
  x and y (each shows the mark ``b`` off where the ``down`` map puts it), and as many pairs
  of kind ``backlash_theta`` over the bottom camera after the ``theta`` step, θ = 0
  approached the usual way and then the other way (the mark turns by ``b_θ`` between
  them): :func:`measure_cell_backlash`, ``cell_calibration.json`` ``motion.backlash`` in
  the session's shape (``{x, y, theta: {value, sigma, n}}``). None of them enters a fit.
* **Settling.** ``motion.settle = "sight"`` watches the mark settle at every camera point
  (:class:`calib.settle.SettleBySight`); ``fixed`` waits ``stage.settle_s``. Each record
  keeps how it settled and how long (:func:`settle_summary`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from calib.approach import Approach, for_point

__all__ = ["cell_approach", "check_cell_plan", "zone_box",
           "measure_cell_backlash", "motion_section", "settle_summary", "BACKLASH_KINDS",
           "approach_words", "backlash_splits", "sight_settle", "motion_lines"]

#: The plan's kinds that measure the backlash (left out of every fit).
BACKLASH_KINDS = ("backlash", "backlash_theta")


def cell_approach(cfg: Any) -> Approach:
    """The cell's approach (``[motion]``; one-sided by default)."""
    return Approach.from_config(cfg.motion)


def approach_words(approach: dict[str, Any] | None) -> str:
    """What a move must do to land where the calibration says (for HeadMove and docs)."""
    if not approach:
        return "not recorded (a calibration made before the one-sided approach)"
    return str(approach.get("text", approach.get("mode", "")))


def zone_box(cfg: Any, approach: Approach | None = None) -> tuple[Any, Any] | None:
    """The low zone with room for the pre-moves: a bottom camera point is kept the
    overshoot inside the zone on the side its last move comes from (x, y ranges), or
    None without a zone."""
    zone = cfg.bottom_camera.low_zone
    if zone is None:
        return None
    a = approach or cell_approach(cfg)
    if not a.one_sided:
        return tuple(zone.x), tuple(zone.y)
    out = []
    for k, rng in enumerate((zone.x, zone.y)):
        lo, hi = float(rng[0]), float(rng[1])
        if a.direction[k] > 0:
            lo = min(lo + a.overshoot[k], hi)
        else:
            hi = max(hi - a.overshoot[k], lo)
        out.append((lo, hi))
    return out[0], out[1]


def check_cell_plan(ctx: Any, cfg: Any, plan: list[Any]) -> None:
    """Refuse (naming the key) a plan whose pre-moves leave the stage limits or, for a
    bottom camera point, the low zone: before anything moves."""
    from calib.approach import check_plan
    from calib.errors import ConfigError
    from calib.pnp.plan import BOTTOM_STEPS

    a = cell_approach(cfg)
    try:
        check_plan(a, plan, cfg.stage.limits)
    except ConfigError as exc:
        raise ctx.fail("motion.overshoot_mm" if "overshoot_mm" in str(exc)
                       else "motion.overshoot_deg", str(exc)) from None
    zone = cfg.bottom_camera.low_zone
    if zone is None or cfg.heights is None:
        return
    for p in plan:
        ap = for_point(a, p)
        if p.kind not in BOTTOM_STEPS or not ap.one_sided:
            continue
        for k, (axis, v, rng) in enumerate((("x", p.x, zone.x), ("y", p.y, zone.y))):
            pre = v - ap.direction[k] * a.overshoot[k]
            if not rng[0] <= pre <= rng[1]:
                raise ctx.fail("motion.overshoot_mm", (
                    f"step {p.kind!r} (point {p.index}) at {axis} = {v:.3f} is approached from "
                    f"{axis} = {pre:.3f}, outside bottom_camera.low_zone.{axis} = "
                    f"{[float(r) for r in rng]}: widen the low zone by motion.overshoot_mm = "
                    f"{a.overshoot[k]:g} on that side (it must hold the pre-moves below Safe "
                    f"Z too), or set motion.direction_{axis}"))


def _mark_angle(r: Any) -> float | None:
    """The mark's angle in a record's frames (mean over the frames with corners), deg."""
    from calib.backlash import mark_angle_deg

    ang = [mark_angle_deg(f.corners) for f in r.frames if f.ok and f.corners]
    if not ang:
        return None
    a0 = ang[0]
    return a0 + float(np.mean([(a - a0 + 180.0) % 360.0 - 180.0 for a in ang]))


def measure_cell_backlash(cfg: Any, recording: Any, links: Any, stage_sigma_mm: float,
                          mark_xy: Any = None) -> dict[str, Any] | None:
    """Each axis's backlash (total play, 1σ) from the ``backlash`` points (see the module).

    x, y: ``b = -direction · (M_b - M)`` with ``M_b = s_b + D(uv_b)`` a reversed point's
    mark position through the fitted head camera (lens included) and ``M`` the solve's
    mark position (``mark_xy``; else the mean of the ``down`` points'); its 1σ is the
    larger of one positioning's (``stage_sigma_mm``) and the points' scatter, over √n. θ:
    the mark's angle in the bottom camera, reversed point minus its usual one, turned into
    the stage's sense (the bottom camera's handedness); 1σ from the pairs' scatter.

    Returns None when the plan has no backlash points (``motion.backlash_points = 0``).
    """
    a = cell_approach(cfg)
    recs = sorted(recording.records.values(), key=lambda r: r.index)

    def m_of(r: Any) -> np.ndarray:
        uv = np.asarray(r.center, float).reshape(1, 2)
        return (np.array([r.readback["x"], r.readback["y"]], float)
                + np.asarray(links.downpixel_to_head(uv), float).reshape(2))

    down = [r for r in recs if r.kind == "down" and r.ok]
    back = [r for r in recs if r.kind == "backlash" and r.ok and (r.approach or {}).get("x")
            == -a.direction[0]]
    out: dict[str, Any] = {"unit": {"x": "mm", "y": "mm", "theta": "deg"}, "x": None,
                           "y": None, "theta": None}
    if down and back:
        m = (np.mean([m_of(r) for r in down], axis=0) if mark_xy is None
             else np.asarray(mark_xy, float).reshape(2))
        b = -(np.array([m_of(r) for r in back]) - m) * np.asarray(a.direction[:2], float)
        n = len(back)
        for k, axis in enumerate("xy"):
            spread = float(np.std(b[:, k], ddof=1)) if n > 1 else 0.0
            out[axis] = {"value": float(np.mean(b[:, k])),
                         "sigma": max(spread, float(stage_sigma_mm)) / math.sqrt(n), "n": n,
                         "spread": spread if n > 1 else None}
    out["theta"] = _theta_backlash(recs, a, bool(links.up_mirrored))
    if out["x"] is None and out["theta"] is None:
        return None
    return out


def _theta_backlash(recs: list[Any], a: Approach, mirrored: bool) -> dict[str, Any] | None:
    pts = [r for r in recs if r.kind == "backlash_theta" and r.ok]
    diffs = []
    for prev, r in zip(pts, pts[1:], strict=False):
        rev = (r.approach or {}).get("theta") == -a.direction[2]
        usual = (prev.approach or {}).get("theta") == a.direction[2]
        if not (rev and usual):
            continue
        a1, a0 = _mark_angle(r), _mark_angle(prev)
        if a1 is None or a0 is None:
            continue
        turn = (a1 - a0 + 180.0) % 360.0 - 180.0
        # a bottom camera sees the stage's θ turn the mark the other way when it is not
        # mirrored (it looks up); approached the other way, the axis stops b beyond
        stage_turn = turn if mirrored else -turn
        diffs.append(-stage_turn * a.direction[2])
    if not diffs:
        return None
    n = len(diffs)
    spread = float(np.std(diffs, ddof=1)) if n > 1 else None
    sigma = None if spread is None else spread / math.sqrt(n)
    return {"value": float(np.mean(diffs)), "sigma": sigma, "n": n, "spread": spread}


def motion_section(cfg: Any, recording: Any, sol: Any, failed: list[str]) -> dict[str, Any]:
    """``cell_calibration.json`` ``motion``: the approach the links assume, the backlash
    measured (its checks join ``failed``: larger than the overshoot), the settle."""
    from calib.backlash import backlash_checks

    a = cell_approach(cfg)
    approach = a.to_dict()
    if a.one_sided:  # (the nozzle's θ too: the θ circle, the tip, pick and place)
        d = approach["direction"]
        approach["text"] = (f"valid for moves that end in the {d['x']}x {d['y']}y "
                            f"{d['theta']}θ direction (approach each target from "
                            f"{a.overshoot[0]:g} mm / {a.overshoot[2]:g}° before it, as the "
                            "calibration did)")
    out: dict[str, Any] = {"approach": approach, "backlash": None,
                           "settle": settle_summary(recording)}
    for step, words in backlash_splits(recording, sol.links).items():
        failed.append(f"step {step!r}: {words}")
    if not a.one_sided:  # (its points carry ±b/2: no reference to measure against)
        return out
    measured = measure_cell_backlash(cfg, recording, sol.links, float(sol.stage_sigma_mm),
                                     sol.mark_xy)
    out["backlash"] = measured
    failed += backlash_checks(measured, overshoot_mm=a.overshoot[0],
                              overshoot_deg=a.overshoot[2], step_mm=None)
    return out


def settle_summary(recording: Any) -> dict[str, Any] | None:
    """How the camera points settled: ``how`` (fixed / sight), points, the wait per
    point (mean, max, s: wall seconds), points that fell back to the fixed settle."""
    st = [r.settle for r in recording.records.values() if r.settle]
    if not st:
        return None
    s = np.array([float(x.get("s", 0.0)) for x in st])
    hows = sorted({str(x.get("how")) for x in st})
    return {"how": "sight" if "sight" in hows or "fallback" in hows else hows[0],
            "points": len(st), "mean_s": float(s.mean()), "max_s": float(s.max()),
            "total_s": float(s.sum()),
            "fallbacks": sum(1 for x in st if x.get("how") == "fallback")}


def sight_settle(cfg: Any, camera: str) -> Any:
    """The step option that settles a camera's points by sight (``motion.settle =
    "sight"``), or None: the fixed settle (``fixed``; a rehearsal, whose rendered cameras
    see where the controller reports, so there is nothing to watch settle)."""
    if cfg.motion.settle != "sight" or (not cfg.is_simulated and cfg.head_camera.source ==
                                        "sim"):
        return None
    from calib.pnp.observe import settings_for
    from calib.settle import SettleBySight, mark_locator

    ts = float(cfg.sim.time_scale) if cfg.is_simulated and cfg.sim is not None else 1.0
    locate = mark_locator(settings_for(cfg))
    flip = (cfg.head_camera if camera == "head" else cfg.bottom_camera).flip
    return SettleBySight(flipped(locate) if flip else locate,
                         cap_s=cfg.motion.settle_cap_s * ts, fallback_s=cfg.stage.settle_s * ts,
                         consecutive=cfg.motion.settle_consecutive)


def flipped(locate: Any) -> Any:
    """A locator for a camera whose image reads only mirrored (``flip``): it locates the
    mark in the left-right flipped image and gives its centre and corners back in the
    camera's own pixels."""
    def loc(img: Any, near: Any) -> Any:
        w = img.shape[1]
        back = None if near is None else np.array([w - 1 - near[0], near[1]], float)
        got = locate(np.ascontiguousarray(img[:, ::-1]), back)
        if got is None:
            return None
        c, k = np.asarray(got[0], float).copy(), np.asarray(got[1], float).copy()
        c[0], k[:, 0] = w - 1 - c[0], w - 1 - k[:, 0]
        return c, k

    return loc


def motion_lines(motion: dict[str, Any] | None) -> list[str]:
    """The summary's lines: the approach the links assume, the backlash (1σ), the settle."""
    from calib.backlash import backlash_line

    if not motion:
        return []
    out = [f"moves: {approach_words(motion.get('approach'))}"]
    line = backlash_line(motion.get("backlash"))
    if line:
        out.append(line)
    st = motion.get("settle")
    if st:
        how = "by sight" if st["how"] == "sight" else "fixed"
        fb = f", {st['fallbacks']} fell back to the fixed settle" if st.get("fallbacks") else ""
        out.append(f"settle ({how}): {st['mean_s'] * 1000:.0f} ms per camera point (max "
                   f"{st['max_s'] * 1000:.0f} ms, {st['total_s']:.2f} s over {st['points']} "
                   f"points{fb}; wall seconds)")
    return out


def backlash_splits(recording: Any, links: Any) -> dict[str, str]:
    """The camera steps whose residuals split by the direction each point was approached
    from (:func:`calib.misfit.backlash_split`): step -> what it says (the backlash the
    split shows and what to set). None with the one-sided approach (one direction)."""
    from calib.misfit import backlash_split

    out: dict[str, str] = {}
    recs = sorted(recording.records.values(), key=lambda r: r.index)
    for step in ("down", "up"):
        rs = [r for r in recs if r.kind == step and r.ok and r.approach]
        if len(rs) < 8:
            continue
        uv = np.array([r.center for r in rs], float)
        s = np.array([[r.readback["x"], r.readback["y"]] for r in rs], float)
        seen = np.asarray(links.downpixel_to_head(uv) if step == "down"
                          else links.uppixel_to_stage(uv), float).reshape(-1, 2)
        res = seen + s if step == "down" else seen - s  # (mark - constant, either way)
        signs = np.array([[r.approach.get("x", 0), r.approach.get("y", 0)] for r in rs], float)
        found = backlash_split(res, signs, uv=uv, n_params=4)
        if found is not None:
            out[step] = (f"{found.suggestion} ({found.rms_mm * 1000:.1f} µm rms); approach "
                         "every point from one side: motion.approach = \"one_sided\"")
    return out
