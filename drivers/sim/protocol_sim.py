"""pyserial URL handler for ``sim://NAME``: a port wired to an in-process SimController.

Found by :func:`serial.serial_for_url` because :mod:`drivers.sim` appends itself to
``serial.protocol_handler_packages``. Query options (used only when the name is not
registered yet): ``time_scale`` (float), ``seed`` (int), ``homing`` (0/1), ``axes`` (str).
"""

from __future__ import annotations

import urllib.parse

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from drivers.sim.controller import SimController, SimDisconnected

__all__ = ["Serial"]

_OPTIONS = {"time_scale": float, "seed": int, "homing": lambda v: bool(int(v)), "axes": str}


def _parse(url: str) -> tuple[str, dict[str, object]]:
    parts = urllib.parse.urlsplit(url)
    if parts.scheme.lower() != "sim":
        raise SerialException(f"expected a URL of the form sim://NAME[?options], got {url!r}")
    name = (parts.netloc + parts.path).strip("/")
    if not name:
        raise SerialException(f"{url!r}: missing simulator name (sim://NAME)")
    opts: dict[str, object] = {}
    for key, values in urllib.parse.parse_qs(parts.query, keep_blank_values=True).items():
        if key not in _OPTIONS:
            raise SerialException(f"{url!r}: unknown option {key!r}; known: {sorted(_OPTIONS)}")
        try:
            opts[key] = _OPTIONS[key](values[-1])
        except ValueError as exc:
            raise SerialException(f"{url!r}: bad value for {key!r}: {values[-1]!r}") from exc
    return name, opts


class Serial(SerialBase):
    """A serial port whose other end is a :class:`SimController`."""

    controller: SimController | None = None

    def open(self) -> None:
        from drivers.sim import get

        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        name, opts = _parse(self._port)
        seed = opts.pop("seed", None)
        ctrl = get(name, **opts)
        if seed is not None:
            from drivers.sim.faults import Faults

            ctrl.faults = Faults(seed=int(seed))  # type: ignore[arg-type]
        self.controller = ctrl
        ctrl.connect()
        self.is_open = True

    def close(self) -> None:
        self.is_open = False
        self.controller = None

    def _reconfigure_port(self) -> None:
        pass

    def _ctrl(self) -> SimController:
        if not self.is_open or self.controller is None:
            raise PortNotOpenError()
        return self.controller

    @property
    def in_waiting(self) -> int:
        try:
            return self._ctrl().host_in_waiting()
        except SimDisconnected as exc:
            raise SerialException(f"{self._port}: {exc}") from exc

    def read(self, size: int = 1) -> bytes:
        try:
            return self._ctrl().host_read(size, self._timeout)
        except SimDisconnected as exc:
            raise SerialException(f"{self._port}: {exc}") from exc

    def write(self, data: bytes) -> int:
        try:
            return self._ctrl().host_write(bytes(data))
        except SimDisconnected as exc:
            raise SerialException(f"{self._port}: {exc}") from exc

    def reset_input_buffer(self) -> None:
        self._ctrl().host_flush_input()

    def reset_output_buffer(self) -> None:
        self._ctrl()

    def cancel_read(self) -> None:
        pass

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    def _update_break_state(self) -> None:
        pass

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True
