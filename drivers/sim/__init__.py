"""Simulated GRBL controller: in-process (``sim://NAME``) or on a pseudo-terminal.

>>> from drivers.sim import SimController, register
>>> sim = SimController(time_scale=0.01)
>>> register("bench", sim)          # now serial.serial_for_url("sim://bench") talks to it

``sim://NAME`` with a name that is not registered creates a default controller under
that name (query options: ``sim://cell?time_scale=0.1&seed=3&homing=0&axes=XYZ``); get it
back with :func:`get`. ``python -m drivers.sim --pty`` serves one on a pseudo-terminal and
prints the device path; ``--tcp PORT`` serves it for ``socket://localhost:PORT``.
"""

from __future__ import annotations

import threading

import serial

from drivers.errors import StageConfigError
from drivers.sim.controller import SimController, SimDisconnected
from drivers.sim.faults import Faults

__all__ = ["SimController", "SimDisconnected", "Faults", "register", "unregister", "get",
           "PtyServer", "TcpServer"]

_registry: dict[str, SimController] = {}
_lock = threading.Lock()

if "drivers.sim" not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append("drivers.sim")


def register(name: str, controller: SimController) -> None:
    """Make ``serial_for_url(f"sim://{name}")`` talk to ``controller`` (replaces any previous)."""
    if not name or "/" in name or "?" in name:
        raise StageConfigError(f"sim name must be non-empty without '/' or '?', got {name!r}")
    if not isinstance(controller, SimController):
        raise StageConfigError(f"register() needs a SimController, got {type(controller)!r}")
    with _lock:
        _registry[name.lower()] = controller


def unregister(name: str) -> None:
    """Forget ``sim://name`` (no error if unknown)."""
    with _lock:
        _registry.pop(name.lower(), None)


def get(name: str, **options: object) -> SimController:
    """The controller behind ``sim://name``, created with ``options`` if not registered."""
    key = name.lower()
    with _lock:
        c = _registry.get(key)
        if c is None:
            c = SimController(**options)  # type: ignore[arg-type]
            _registry[key] = c
        return c


def __getattr__(name: str) -> object:  # lazy: the pty server is POSIX-only
    if name == "PtyServer":
        from drivers.sim.pty import PtyServer

        return PtyServer
    if name == "TcpServer":
        from drivers.sim.tcp import TcpServer

        return TcpServer
    raise AttributeError(name)
