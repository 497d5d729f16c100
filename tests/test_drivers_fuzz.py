"""Property test: whatever moves are requested, no command sent leaves the limits."""

from __future__ import annotations

import math
import re

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import drivers.sim as dsim
from drivers.base import Limits, format_coordinate
from drivers.errors import LimitError
from drivers.grbl import GrblStage
from drivers.sim import SimController

_WORD = re.compile(rb"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")
_SIM = SimController(
    time_scale=1e-4,
    homing=False,
    travel={"X": (-1000.0, 1000.0), "Y": (-1000.0, 1000.0), "A": (-1000.0, 1000.0)},
    max_rate_mm_min={"X": 1e5, "Y": 1e5},
)
dsim.register("fuzz", _SIM)

coord = st.floats(min_value=-600, max_value=600, allow_nan=False) | st.sampled_from(
    [math.nan, math.inf, -math.inf]
)


@st.composite
def limits(draw: st.DrawFn) -> Limits:
    def rng() -> tuple[float, float]:
        lo = draw(st.floats(min_value=-500, max_value=400))
        width = draw(st.floats(min_value=0.001, max_value=400))
        return lo, lo + width

    theta = draw(st.none() | st.just(None).map(lambda _: rng()))
    return Limits(x=rng(), y=rng(), theta=theta,
                  max_feed=draw(st.floats(min_value=1.0, max_value=20000)))


move = st.tuples(
    coord,
    coord,
    st.none() | coord,
    st.none() | st.floats(min_value=-100, max_value=30000, allow_nan=False),
)


def _check_line(line: bytes, lim: Limits) -> None:
    for letter, num in _WORD.findall(line):
        v = float(num)
        if letter == b"X":
            assert lim.x[0] <= v <= lim.x[1], line
        elif letter == b"Y":
            assert lim.y[0] <= v <= lim.y[1], line
        elif letter == b"A":
            assert lim.theta is not None and lim.theta[0] <= v <= lim.theta[1], line
        elif letter == b"F":
            assert 0 < v <= lim.max_feed, line
        elif letter in b"ZBC":
            pytest.fail(f"unexpected axis word in {line!r}")


@pytest.mark.filterwarnings("ignore::drivers.errors.StageWarning")  # (MPos 0 outside lim)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lim=limits(), moves=st.lists(move, min_size=1, max_size=8))
def test_no_command_ever_sent_carries_a_coordinate_outside_the_limits(
    lim: Limits, moves: list[tuple[float, float, float | None, float | None]]
) -> None:
    sent: list[bytes] = []
    stage = GrblStage("sim://fuzz", limits=lim, time_scale=1e-4, banner_timeout_s=0.05,
                      command_timeout_s=0.5, move_timeout_margin_s=0.5)
    stage.transport.listeners.append(sent.append)
    with stage:
        for x, y, theta, feed in moves:
            n_before = len(sent)
            try:
                stage.move_to(x, y, theta, feed=feed)
            except LimitError:
                assert len(sent) == n_before  # refused before any byte
    for chunk in sent:
        if chunk.endswith(b"\n"):
            _check_line(chunk, lim)


@given(
    value=st.floats(min_value=-1e4, max_value=1e4),
    lo=st.floats(min_value=-1e4, max_value=1e4),
    width=st.floats(min_value=1e-3, max_value=1e4),
)
def test_formatted_coordinates_never_round_outside_the_limits(
    value: float, lo: float, width: float
) -> None:
    hi = lo + width
    v = min(max(value, lo), hi)
    s = format_coordinate(v, lo, hi)
    assert lo <= float(s) <= hi
    assert abs(float(s) - v) <= 1e-4 + 1e-9 * abs(v)
