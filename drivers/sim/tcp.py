"""Serve a :class:`SimController` on TCP, for ``socket://host:port`` clients.

One client at a time, like a serial-to-network bridge: connecting does not reset the
controller, so there is no banner (pyserial's ``socket://`` handler would discard one sent
at once anyway); GrblStage then checks the controller with ``?``. The disconnect fault
closes the client socket.
"""

from __future__ import annotations

import os
import select
import socket

from drivers.sim.controller import SimController, SimDisconnected
from drivers.sim.serving import _ThreadedServer

__all__ = ["TcpServer"]


class TcpServer(_ThreadedServer):
    """A TCP port whose other end is ``controller``; ``url`` is ``socket://host:port``."""

    _thread_name = "sim-tcp"

    def __init__(self, controller: SimController, host: str = "127.0.0.1", port: int = 0) -> None:
        super().__init__(controller)
        self._sock = socket.create_server((host, port))
        self.host, self.port = self._sock.getsockname()[:2]

    @property
    def url(self) -> str:
        """``socket://host:port`` for :func:`serial.serial_for_url`."""
        return f"socket://{self.host}:{self.port}"

    def start(self) -> str:
        """Start serving; return :attr:`url`."""
        self._start_thread()
        return self.url

    def _close_resources(self) -> None:
        self._sock.close()

    def _serve(self) -> None:
        ctrl = self.controller
        client: socket.socket | None = None
        while not self._stop.is_set():
            fds: list = [self._sock, self._wake_r] + ([client] if client else [])
            try:
                readable, _, _ = select.select(fds, [], [], self._wait_s())
            except (OSError, ValueError):
                return
            if self._wake_r in readable:
                os.read(self._wake_r, 4096)
            if self._sock in readable:
                new, _ = self._sock.accept()
                if client is not None:
                    client.close()
                client = new
                client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                ctrl.host_flush_input()  # nothing from before this client
                if not ctrl.link_up:
                    ctrl.connect()  # the link was down (disconnect fault): it comes back
            if client is None:
                continue
            try:
                if client in readable:
                    data = client.recv(4096)
                    if not data:  # the client hung up
                        client.close()
                        client = None
                        continue
                    ctrl.host_write(data)
                if ctrl.host_in_waiting():
                    client.sendall(ctrl.host_read(65536, 0.0))
            except SimDisconnected:
                client.close()
                client = None
            except OSError:
                client.close()
                client = None
        if client is not None:
            client.close()
