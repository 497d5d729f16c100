"""Shared pytest options and fixtures."""

from __future__ import annotations

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--stage-port",
        default=None,
        metavar="URL",
        help="run the stage driver tests against a real GRBL controller at this device "
        "path or pyserial URL instead of the simulator (it will home and move within "
        "x, y in [0, 20] mm)",
    )


@pytest.fixture(scope="session")
def stage_port(request: pytest.FixtureRequest) -> str | None:
    """The ``--stage-port`` URL, or ``None`` to use the simulator."""
    return request.config.getoption("--stage-port")
