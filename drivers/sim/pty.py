"""Serve a :class:`SimController` on a pseudo-terminal (POSIX).

Any serial client (pyserial, a terminal program, another language) can open the slave
device path like a real port. The server thread copies bytes both ways and wakes up at
the controller's next timed event, so replies are not delayed by a poll interval.
"""

from __future__ import annotations

import fcntl
import os
import select
import struct
import termios
import time
import tty

from drivers.sim.controller import SimController, SimDisconnected
from drivers.sim.serving import _ThreadedServer

__all__ = ["PtyServer"]


class PtyServer(_ThreadedServer):
    """A pseudo-terminal whose other end is ``controller``.

    Use as a context manager, or :meth:`start` (returns the device path) and :meth:`stop`.
    When the controller's link goes down (the disconnect fault) the pty is closed, so the
    client's port raises, as with a pulled USB cable.

    With ``reset_on_open`` (default) the controller soft-resets and sends its banner when
    a client opens the port, as an Arduino-based GRBL does: the pty runs in packet mode
    and a client flushing its input buffer (pyserial does on open) counts as opening it.

    With ``baudrate`` the controller's output is paced like a UART's (10 bits a byte, 8N1):
    a 45-character status report takes 3.9 ms to arrive at 115200 baud, and replies queue
    behind each other on the wire. (The host's bytes, mostly one-byte ``?``, are not paced.)
    Without it, bytes pass as fast as the pty takes them.
    """

    _thread_name = "sim-pty"

    def __init__(self, controller: SimController, *, reset_on_open: bool = True,
                 baudrate: int | None = None) -> None:
        super().__init__(controller)
        self.reset_on_open = reset_on_open
        if baudrate is not None and not (isinstance(baudrate, int) and baudrate > 0):
            raise ValueError(f"PtyServer baudrate must be a positive integer, got {baudrate!r}")
        self.baudrate = baudrate
        self._wire = bytearray()  # output waiting for the (modelled) UART
        self._wire_t = 0.0  # when the byte on the wire has been sent
        self.path: str | None = None
        self._master: int | None = None
        self._slave: int | None = None

    def start(self) -> str:
        """Open the pty, start serving, return the device path (e.g. ``/dev/pts/3``)."""
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: bytes pass unchanged
        if self.reset_on_open:
            fcntl.ioctl(master, termios.TIOCPKT, struct.pack("i", 1))
        self._master, self._slave = master, slave
        self.path = os.ttyname(slave)
        # with reset_on_open the banner comes when a client opens the port
        self._start_thread(self.controller.host_flush_input if self.reset_on_open
                           else self.controller.connect)
        return self.path

    def _close_resources(self) -> None:
        self._close_pty()

    def _byte_s(self) -> float:
        return 10.0 / self.baudrate if self.baudrate else 0.0

    def _uart(self, new: bytes) -> bytes:
        """The bytes whose time on the (modelled) wire has passed; the rest wait."""
        now = time.monotonic()
        if not self._wire:
            self._wire_t = max(self._wire_t, now)  # an idle line starts now
        self._wire += new
        n = min(len(self._wire), int((now - self._wire_t) / self._byte_s()))
        out = bytes(self._wire[:n])
        del self._wire[:n]
        self._wire_t += n * self._byte_s()
        return out

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def _serve(self) -> None:
        ctrl = self.controller
        master = self._master
        assert master is not None
        while not self._stop.is_set():
            wait = self._wait_s()
            if self._wire:  # (UART model) the next byte is due then
                wait = min(wait, max(0.0, self._wire_t + self._byte_s() - time.monotonic()))
            try:
                readable, _, _ = select.select([master, self._wake_r], [], [], wait)
            except (OSError, ValueError):
                return
            try:
                if self._wake_r in readable:
                    os.read(self._wake_r, 4096)
                if master in readable:
                    data = os.read(master, 4096)
                    if self.reset_on_open and data:  # packet mode: a control byte first
                        if data[0] & termios.TIOCPKT_FLUSHREAD:
                            ctrl.connect()  # the client opened the port: reset, banner
                        data = data[1:] if data[0] == termios.TIOCPKT_DATA else b""
                    if data:
                        ctrl.host_write(data)
                out = ctrl.host_read(65536, 0.0) if ctrl.host_in_waiting() else b""
                if self.baudrate is not None:
                    out = self._uart(out)
                while out:
                    n = os.write(master, out)
                    out = out[n:]
            except SimDisconnected:
                self._close_pty()  # the client sees the port vanish
                return
            except OSError:
                return
