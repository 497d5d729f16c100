"""What the pty and TCP servers of the simulator share: a serving thread woken by a pipe.

The controller calls :meth:`_ThreadedServer._wake` whenever it has output, so the thread
answers at once instead of at a poll interval; otherwise it sleeps until the controller's
next timed event (at most 50 ms).
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable

from drivers.sim.controller import SimController


class _ThreadedServer:
    """Base of :class:`PtyServer` and :class:`TcpServer` (subclasses define ``_serve``)."""

    _thread_name = "sim-server"

    def __init__(self, controller: SimController) -> None:
        self.controller = controller
        self._wake_r, self._wake_w = os.pipe()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _start_thread(self, before: Callable[[], None] | None = None) -> None:
        """Listen to the controller's output, run ``before`` (which may already produce
        output, e.g. a banner), then start the serving thread."""
        self.controller.output_listeners.append(self._wake)
        if before is not None:
            before()
        self._thread = threading.Thread(target=self._serve, name=self._thread_name,
                                        daemon=True)
        self._thread.start()

    def _serve(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _wait_s(self) -> float:
        """How long the serving thread may sleep: until the next timed event, ≤ 50 ms."""
        wait = self.controller.wall_until_next_event()
        return 0.05 if wait is None else min(max(wait, 0.0), 0.05)

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def _close_resources(self) -> None:
        """Close what the subclass opened (after the thread has stopped)."""

    def stop(self) -> None:
        """Stop serving and close everything (idempotent)."""
        self._stop.set()
        self._wake()
        with contextlib.suppress(ValueError):
            self.controller.output_listeners.remove(self._wake)
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_resources()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._wake_r = self._wake_w = -1

    def __enter__(self):  # noqa: ANN204 - returns the subclass
        self.start()  # type: ignore[attr-defined]
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
