"""What the stage driver tests share: where the driver is connected (:class:`Rig`) and helpers.

A rig is the simulator in-process (``sim://``), the simulator on a pseudo-terminal, or a
real controller given with ``pytest --stage-port URL`` (see ``conftest.py``: on a real port
the behaviour tests move within a 20 x 20 mm square whose lower-left corner is
``--stage-workspace X0,Y0`` and home only if ``--stage-home`` says so, by default when the
controller has homing enabled, ``$22=1``).
"""

from __future__ import annotations

import contextlib
import itertools
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest

import drivers.sim as dsim
from drivers.grbl import GrblStage
from drivers.sim import SimController

#: Wall seconds per simulated second in these tests: moves run 50x faster than real time.
TIME_SCALE = 0.02
LIMITS = {"x": (0.0, 20.0), "y": (0.0, 20.0), "theta": (-90.0, 90.0), "max_feed": 4000.0}
LIMITS_XY = {k: v for k, v in LIMITS.items() if k != "theta"}  # a real port: no θ assumed
FAST = dict(
    banner_timeout_s=0.05,
    command_timeout_s=0.5,
    status_timeout_s=0.2,
    reset_timeout_s=0.5,
    move_timeout_margin_s=0.5,
    home_timeout_s=2.0,
)
_names = itertools.count()


@dataclass
class Rig:
    """Where the driver under test is connected.

    ``origin`` is the lower-left corner of the 20 x 20 mm square the behaviour tests use
    (0, 0 on the simulator); :meth:`p` maps a point of [0, 20]² into it. ``home`` says
    whether :func:`homed` runs the homing cycle (``None``: when the controller's ``$22=1``).
    """

    kind: str  # "inproc" | "pty" | "real"
    url: str
    controller: SimController | None
    options: dict[str, Any] = field(default_factory=dict)
    origin: tuple[float, float] = (0.0, 0.0)
    home: bool | None = True

    def stage(self, **kw: Any) -> GrblStage:
        opts = {**self.options, **kw}
        limits = opts.pop("limits", LIMITS)
        return GrblStage(self.url, limits=limits, **opts)

    def p(self, x: float, y: float) -> tuple[float, float]:
        """A point of the nominal square [0, 20]² in this rig's workspace."""
        return (self.origin[0] + x, self.origin[1] + y)

    @property
    def sim(self) -> SimController:
        assert self.controller is not None
        return self.controller


def attach(kind: str, controller: SimController, stack: contextlib.ExitStack) -> Rig:
    """Serve ``controller`` in-process (sim://) or on a pty; return the rig."""
    opts = dict(FAST, time_scale=controller.time_scale)
    if kind == "inproc":
        name = f"test{next(_names)}"
        dsim.register(name, controller)
        stack.callback(dsim.unregister, name)
        return Rig(kind, f"sim://{name}", controller, opts)
    server = dsim.PtyServer(controller)
    path = server.start()
    stack.callback(server.stop)
    return Rig(kind, path, controller, opts)


def real_rig(config: pytest.Config) -> Rig:
    """The rig of ``--stage-port`` with ``--stage-home`` and ``--stage-workspace``."""
    port = config.getoption("--stage-port")
    x0, y0 = config.getoption("--stage-workspace")
    home = {"auto": None, "yes": True, "no": False}[config.getoption("--stage-home")]
    limits = {"x": (x0, x0 + 20.0), "y": (y0, y0 + 20.0), "max_feed": LIMITS["max_feed"]}
    return Rig("real", port, None, {"limits": limits, "unlock_on_open": True},
               origin=(x0, y0), home=home)


@contextlib.contextmanager
def any_rig(request: pytest.FixtureRequest, kind: str) -> Iterator[Rig]:
    """The simulator on ``kind``, or the real port when ``--stage-port`` is given."""
    if request.config.getoption("--stage-port"):
        if kind == "pty":
            pytest.skip("--stage-port given: the behaviour tests run once, on the real port")
        yield real_rig(request.config)
        return
    with contextlib.ExitStack() as stack:
        yield attach(kind, SimController(time_scale=TIME_SCALE), stack)


class ManualClock:
    """A clock that only moves when told: the simulated stage stands still otherwise."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def sent_bytes(stage: GrblStage) -> bytearray:
    buf = bytearray()
    stage.transport.listeners.append(buf.extend)
    return buf


def wait_for_input(stage: GrblStage, timeout: float = 2.0) -> None:
    """Test synchronisation: wait until bytes from the controller reached the port."""
    end = time.monotonic() + timeout
    port = stage.transport._port
    while port is not None and not port.in_waiting and time.monotonic() < end:
        time.sleep(0.001)


def homed(rig: Rig, **kw: Any) -> GrblStage:
    """An open stage, homed unless the rig says not to (a real controller without $22)."""
    stage = rig.stage(**kw)
    stage.open()
    home = rig.home if rig.home is not None else stage.settings.get(22) == 1
    if home and not kw.get("home_on_open", rig.options.get("home_on_open")):
        stage.home()
    return stage
