"""Stage drivers: the :class:`Stage` interface, GRBL and generic G-code drivers, a simulator.

>>> from drivers import open_stage
>>> with open_stage("grbl", "/dev/ttyUSB0", limits={"x": (0, 300), "y": (0, 200)}) as stage:
...     stage.home()
...     stage.move_to(10.0, 20.0, feed=3000)

With a nozzle Z axis (a head, :mod:`drivers.head`), every move obeys the Safe Z rule
(:mod:`drivers.safez`), and actuators are G-code templates (:mod:`drivers.actuators`)::

    open_stage("gcode", "/dev/ttyACM0", limits={..., "z": (0, 50)},
               head={"safe_z": 45, "low_zones": [{"name": "bottom_camera", ...}]},
               actuators={"vacuum": {"on": "M42 P{pin} S255", "off": "M42 P{pin} S0",
                                     "pin": 8, "dwell_s": 0.25}})
"""

from __future__ import annotations

from typing import Any

from drivers.actuators import Actuator, Reading, Sense
from drivers.base import Limits, Position, Stage
from drivers.errors import (
    CommandError,
    InvalidCommandError,
    LimitError,
    PortBusyError,
    ProtocolError,
    StageAlarmError,
    StageConfigError,
    StageDisconnectedError,
    StageError,
    StageResetError,
    StageTimeoutError,
    StageWarning,
)
from drivers.head import Head, LowZone, Nozzle

__all__ = [
    "open_stage",
    "DRIVERS",
    "Stage",
    "Limits",
    "Position",
    "Head",
    "Nozzle",
    "LowZone",
    "Actuator",
    "Sense",
    "Reading",
    "StageError",
    "StageTimeoutError",
    "StageAlarmError",
    "LimitError",
    "StageDisconnectedError",
    "ProtocolError",
    "CommandError",
    "StageResetError",
    "StageConfigError",
    "InvalidCommandError",
    "PortBusyError",
    "StageWarning",
]

#: Driver names accepted by :func:`open_stage`.
DRIVERS = ("grbl", "gcode")


def open_stage(driver: str, url: str, **options: Any) -> Stage:
    """Create and open a stage.

    Parameters
    ----------
    driver : {"grbl", "gcode"}
        Controller family.
    url : str
        Device path or pyserial URL (``sim://NAME`` for the in-process simulator).
    **options
        Keyword arguments of :class:`drivers.grbl.GrblStage` or
        :class:`drivers.gcode.GcodeStage` (``limits`` is required).

    Returns
    -------
    Stage
        Already opened; use it as a context manager to close it.
    """
    if driver == "grbl":
        from drivers.grbl import GrblStage

        stage: Stage = GrblStage(url, **options)
    elif driver == "gcode":
        from drivers.gcode import GcodeStage

        stage = GcodeStage(url, **options)
    else:
        raise StageConfigError(f"unknown stage driver {driver!r}; expected one of {DRIVERS}")
    stage.open()
    return stage
