"""Helpers for the tests of ``calib cell`` on a machine with Z: a small fast cell, and an
auditor of the Safe Z rule over what the controller received."""

from __future__ import annotations

import re
from pathlib import Path

from calib.pnp.config import default_pnp_config_path, parse_pnp_config

BASE = default_pnp_config_path().read_text(encoding="utf-8")


def cell_text(**replace: str) -> str:
    """The default simulated cell, faster (time scale 0.002, 3 × 3 grids), edited."""
    text = BASE.replace("time_scale = 0.02", "time_scale = 0.002")
    text = text.replace("down_n = 4", "down_n = 3").replace("up_n = 4", "up_n = 3")
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    return text


def cell_config(tmp_path: Path, name: str = "pnp.toml", **replace: str):
    text = cell_text(**replace)
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return parse_pnp_config(text, path=p)


#: Edits that make a run on a real-time controller short (no settle or exposure wait, fewer
#: θ and tip angles).
REAL_TIME_EDITS = {
    "settle_s = 0.15": "settle_s = 0.0",
    "z_settle_s = 0.02": "z_settle_s = 0.0",
    "exposure_ms = 5.0": "exposure_ms = 0.0",
    "tip_theta_deg = [0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0]":
        "tip_theta_deg = [0.0, 90.0, 180.0, 270.0]",
    "theta_deg = [-150.0, -90.0, -30.0, 30.0, 90.0, 150.0]": "theta_deg = [-120.0, 0.0, 120.0]",
}


def real_controller():
    """A simulated controller to serve on a pty as a real one: the cell's axes, no homing,
    moving 20x faster than its wall clock."""
    import drivers.sim as dsim

    return dsim.SimController(time_scale=0.05, homing=False, axes="XYZA",
                              travel={"X": (0, 250), "Y": (0, 200), "Z": (0, 50),
                                      "A": (-370, 370)})


_WORD = re.compile(r"([A-Z])(-?\d+(?:\.\d*)?)")


def moves(lines: list[str]) -> list[dict[str, float]]:
    """The axis targets of every G0/G1 line, in order (absolute coordinates)."""
    out = []
    for line in lines:
        words = dict(_WORD.findall(line.split(";")[0]))
        if words.get("G") in ("0", "1") or line.startswith(("G1 ", "G0 ", "G53 G1")):
            out.append({k: float(v) for k, v in words.items() if k in "XYZABC"})
    return out


def audit_safe_z(lines: list[str], safe_z: float, zone, *, z_axis: str = "Z",
                 start: dict[str, float] | None = None, tol: float = 1e-3) -> list[str]:
    """Every sideways move (X or Y changes) made while Z was below ``safe_z`` or ending
    below it, outside the low zone ``zone`` (an object with ``x``, ``y`` ranges): the
    violations, as text (empty: the rule held)."""
    here = dict(start or {})
    bad = []

    def inside(p: dict[str, float]) -> bool:
        return zone is not None and zone.x[0] <= p["X"] <= zone.x[1] \
            and zone.y[0] <= p["Y"] <= zone.y[1]

    for m in moves(lines):
        nxt = {**here, **m}
        sideways = any(a in m and abs(m[a] - here.get(a, m[a])) > 5e-5 for a in "XY")
        if sideways and "X" in here and "Y" in here:
            low = [p for p in (here, nxt) if p.get(z_axis, safe_z) < safe_z - tol]
            if low and not (inside(here) and inside(nxt)):
                bad.append(f"sideways to X{nxt['X']:.4f} Y{nxt['Y']:.4f} with Z "
                           f"{here.get(z_axis)} -> {nxt.get(z_axis)}")
        here = nxt
    return bad


def sent_after(lines: list[str], n: int) -> list[str]:
    """The motion and M-code lines sent after the first ``n`` lines (status polls and
    settings queries left out)."""
    return [ln for ln in lines[n:] if not ln.startswith(("?", "$"))]
