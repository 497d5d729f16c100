"""Shared pytest options and fixtures."""

from __future__ import annotations

import os
from typing import Any

import pytest
from hypothesis import settings

# No per-example deadline: a 2-core machine running the suite has timing noise, and
# timings belong in bench/, not in tests. In CI the examples are derandomised (the same
# every run, so a landing never depends on luck); locally hypothesis keeps exploring.
settings.register_profile("dev", deadline=None, print_blob=True)
settings.register_profile("ci", deadline=None, derandomize=True, print_blob=True)
settings.load_profile("ci" if os.environ.get("CI") else "dev")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--stage-port",
        default=None,
        metavar="URL",
        help="run the stage driver tests against a real GRBL controller at this device "
        "path or pyserial URL instead of the simulator (it moves within the 20 x 20 mm "
        "square of --stage-workspace and homes as --stage-home says)",
    )
    parser.addoption(
        "--stage-workspace",
        default=(0.0, 0.0),
        type=_corner,
        metavar="X0,Y0",
        help="with --stage-port: lower-left corner (work coordinates, mm) of the 20 x 20 mm "
        "square the tests move in (default 0,0; a stock GRBL homed to its switches has "
        "machine coordinates <= 0: e.g. -30,-30)",
    )
    parser.addoption(
        "--stage-z",
        default=None,
        type=_corner,
        metavar="Z0,Z1",
        help="with --stage-port: the nozzle Z range (work coordinates, mm) the Z tests may "
        "move in, above everything on the bed over the --stage-workspace square; Z1 is "
        "their safe Z (without it the Z tests are skipped on a real port)",
    )
    parser.addoption(
        "--stage-theta",
        default=None,
        type=_corner,
        metavar="A0,A1",
        help="with --stage-port: the range (degrees) the 4th axis (A) may turn in the "
        "4th-axis tests (without it they are skipped on a real port)",
    )
    parser.addoption(
        "--stage-home",
        default="auto",
        choices=("auto", "yes", "no"),
        help="with --stage-port: home before the tests (auto: when the controller reports "
        "$22=1, homing enabled; otherwise an alarm lock is cleared with $X)",
    )


def _corner(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise pytest.UsageError(f"expected two numbers A,B (X0,Y0 / Z0,Z1 / A0,A1), got "
                                f"{text!r}") from None
    return x, y


@pytest.fixture(scope="session")
def stage_port(request: pytest.FixtureRequest) -> str | None:
    """The ``--stage-port`` URL, or ``None`` to use the simulator."""
    return request.config.getoption("--stage-port")


class HeldBack:
    """A port whose next bytes are on the wire: ``head`` has arrived, ``tail`` arrives at
    the next blocking read (as a line does at 115200 baud, a character every 87 µs)."""

    def __init__(self, port: Any, head: bytes, tail: bytes) -> None:
        self.__dict__.update(_port=port, _head=bytearray(head), _tail=bytearray(tail))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._port, name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self._port, name, value)

    @property
    def in_waiting(self) -> int:
        return len(self._head) if self._head else self._port.in_waiting

    def read(self, size: int = 1) -> bytes:
        if self._head:
            out = bytes(self._head[:size])
            del self._head[:size]
            return out
        if self._tail:
            out = bytes(self._tail)
            self._tail.clear()
            return out
        return self._port.read(size)
