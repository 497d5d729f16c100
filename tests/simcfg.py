"""The default simulated cell's configuration (configs/sim.toml), and its ideal-camera variant.

The default cell has a mild lens (``[sim.lens]``) and plans its grid over the whole
field of view (no ``pattern.x``/``pattern.y``, a 7×7 grid). Tests of the session's
machinery (recording, resume, reports, drift, errors) that do not test the lens or
the field search take :func:`ideal_sim_text`: the same cell through an ideal lens on
the explicit 5×5 area, which is what they were written for and is several times
faster; tests of the default take :func:`sim_text`.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SIM_TOML = ROOT / "configs" / "sim.toml"

#: The explicit pattern area of the ideal variant (inside the field of view with the mark).
AREA = 'x = [102.0, 110.8]\ny = [101.6, 108.2]\n'


def sim_text() -> str:
    """configs/sim.toml as it is."""
    return SIM_TOML.read_text(encoding="utf-8")


def without_lens(text: str) -> str:
    """``text`` without its ``[sim.lens]`` table (an ideal camera)."""
    out, n = re.subn(r"(?ms)^\[sim\.lens\]\n(?:(?!\[)[^\n]*\n)*", "", text)
    assert n == 1, "configs/sim.toml has no [sim.lens] table"
    return out


def with_area(text: str, nx: int = 5, ny: int = 5) -> str:
    """``text`` with the pattern on the explicit area :data:`AREA`, ``nx × ny`` points."""
    text, n = re.subn(r"(?m)^\[pattern\]\n", "[pattern]\n" + AREA, text, count=1)
    assert n == 1, "configs/sim.toml has no [pattern] table"
    for key, value in (("nx", nx), ("ny", ny)):
        text, n = re.subn(rf"(?m)^{key} = \d+", f"{key} = {value}", text, count=1)
        assert n == 1, key
    return text


def ideal_sim_text() -> str:
    """configs/sim.toml through an ideal lens, on the explicit area, 5×5 points (the
    perspective camera, [sim.camera], is kept: its map of the plane is a homography)."""
    return with_area(without_lens(sim_text()))
