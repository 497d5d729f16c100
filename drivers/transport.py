"""Line transport over :func:`serial.serial_for_url`.

Writes text lines and realtime bytes, reads lines with a deadline. Every read returns
within its timeout (plus at most ``chunk_s``): a reader that never blocks forever.
``sim://NAME`` URLs reach the in-process simulator (see :mod:`drivers.sim`); device
paths, ``loop://``, ``socket://host:port``, ``rfc2217://`` and ``spy://`` work as in pyserial.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import fcntl
import os
import termios
import time
from collections.abc import Callable

import serial

from drivers.errors import (
    InvalidCommandError,
    PortBusyError,
    StageConfigError,
    StageDisconnectedError,
    StageTimeoutError,
)

__all__ = ["LineTransport"]


def _holders(url: str) -> str:
    """`` (held by pid N: command line)`` from /proc/*/fd where the OS tells, else ``""``."""
    path = url[6:].partition("?")[0] if url.lower().startswith("spy://") else url
    try:
        dev = os.path.realpath(path)
        pids = [p for p in os.listdir("/proc") if p.isdigit()]
    except OSError:
        return ""
    found = []
    for pid in pids:
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue  # gone, or not ours to look at
        for fd in fds:
            try:
                if os.readlink(f"/proc/{pid}/fd/{fd}") == dev:
                    break
            except OSError:
                continue
        else:
            continue
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            cmd = "?"
        me = " (this process)" if int(pid) == os.getpid() else ""
        found.append(f"pid {pid}{me}: {cmd[:120]}")
    return f" (held by {'; '.join(found)})" if found else ""


def _set_tty_exclusive(port: serial.SerialBase) -> int | None:
    """Mark the port's terminal exclusive (Linux ``TIOCEXCL``): any further ``open()`` of
    it fails with EBUSY, also by programs that do not lock (a terminal, a G-code sender),
    which pyserial's ``flock`` alone does not stop. Root (CAP_SYS_ADMIN) is not held back.
    Returns the fd marked, or ``None`` where there is none (network, simulator, no tty)."""
    fd = getattr(port, "fd", None)
    if not isinstance(fd, int) or not hasattr(termios, "TIOCEXCL"):
        return None
    try:
        if not os.isatty(fd):
            return None
        fcntl.ioctl(fd, termios.TIOCEXCL)
    except OSError:
        return None
    return fd


#: Characters a command line must not carry, and why.
_FORBIDDEN = {
    "?": "'?' is the realtime status request",
    "!": "'!' is the realtime feed hold",
    "~": "'~' is the realtime cycle start",
    ";": "';' starts a comment (the rest of the line would be ignored)",
}


def _bad_character(text: str) -> str | None:
    """Why ``text`` cannot be sent as a command line, or ``None`` if it can."""
    if not isinstance(text, str):
        return f"a line must be a str, got {type(text).__name__}"
    for i, c in enumerate(text):
        if c in _FORBIDDEN:
            return f"{_FORBIDDEN[c]} (at column {i + 1})"
        o = ord(c)
        if o in (0x0A, 0x0D):
            return f"a line must not contain a line break (at column {i + 1})"
        if o < 0x20 or o == 0x7F:
            what = "soft reset" if o == 0x18 else "control character"
            return f"byte 0x{o:02x} is a {what} (at column {i + 1})"
        if o > 0x7E:
            return f"non-ASCII character {c!r} (at column {i + 1})"
    return None


class LineTransport:
    """Lines in, lines out, over a pyserial port opened from a URL.

    Parameters
    ----------
    url : str
        Device path or pyserial URL.
    baudrate : int
        Baud rate (ignored by network and simulated ports).
    eol : bytes
        Line terminator appended to written lines.
    chunk_s : float
        Granularity of blocking reads (s); a read never overshoots its deadline by more.
    history : int
        Number of recent lines (both directions) kept in :attr:`history` for diagnostics.

    Attributes
    ----------
    listeners : list of callable(bytes)
        Called with every chunk of bytes written (lines with their terminator and
        realtime bytes), before it goes out: a capture point for tests and logging.
    history : collections.deque of (float, str, str)
        ``(monotonic time, ">" or "<", text)`` of recent traffic.
    """

    def __init__(
        self,
        url: str,
        *,
        baudrate: int = 115200,
        eol: bytes = b"\n",
        chunk_s: float = 0.02,
        history: int = 200,
    ) -> None:
        if not isinstance(url, str) or not url:
            raise StageConfigError(f"port url must be a non-empty string, got {url!r}")
        if not (isinstance(baudrate, int) and baudrate > 0):
            raise StageConfigError(f"baudrate must be a positive integer, got {baudrate!r}")
        if not chunk_s > 0:
            raise StageConfigError(f"chunk_s must be > 0, got {chunk_s!r}")
        self.url = url
        self.baudrate = baudrate
        self.eol = eol
        self.chunk_s = float(chunk_s)
        self.write_timeout_s = 2.0
        self.listeners: list[Callable[[bytes], None]] = []
        self.history: collections.deque[tuple[float, str, str]] = collections.deque(
            maxlen=history
        )
        self._port: serial.SerialBase | None = None
        self._excl_fd: int | None = None  # the tty fd marked TIOCEXCL
        self._buf = bytearray()

    # -- lifecycle ----------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        """True while the port is open."""
        return self._port is not None and self._port.is_open

    def open(self) -> None:
        """Open the port (idempotent)."""
        if self.is_open:
            return
        inner = self.url[6:].partition("?")[0] if self.url.lower().startswith("spy://") else ""
        if "://" in inner:
            raise StageConfigError(
                f"port url {self.url!r}: spy:// wraps a device path only (pyserial opens "
                f"{inner!r} as a native serial port); to see the traffic of a simulator, "
                "serve it on a pty (python -m drivers.sim --pty) and use spy://<that path>, "
                "or read LineTransport.history / add a LineTransport.listeners callback"
            )
        if self.url.lower().startswith("sim://"):
            import drivers.sim  # noqa: F401  (registers the sim:// handler)
        try:  # exclusive: flock on a device (another exclusive opener is refused)
            self._port = serial.serial_for_url(
                self.url, baudrate=self.baudrate, timeout=self.chunk_s,
                write_timeout=self.write_timeout_s, exclusive=True,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            if "exclusively lock" in str(exc) or getattr(exc, "errno", None) == errno.EBUSY:
                raise PortBusyError(
                    f"port {self.url!r} is already open elsewhere{_holders(self.url)}: a "
                    "stage has one owner (is another calib session or check running?)"
                ) from exc
            raise StageDisconnectedError(f"cannot open port {self.url!r}: {exc}") from exc
        self._excl_fd = _set_tty_exclusive(self._port)
        self._buf.clear()

    def close(self) -> None:
        """Close the port (idempotent, never raises)."""
        port, self._port = self._port, None
        fd, self._excl_fd = self._excl_fd, None
        if fd is not None:  # (a pty's tty outlives its opener: clear the flag for the next)
            with contextlib.suppress(OSError):
                fcntl.ioctl(fd, termios.TIOCNXCL)
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    # -- writing ------------------------------------------------------------------
    def write_line(self, text: str) -> None:
        """Send one line (the terminator is appended).

        Raises
        ------
        InvalidCommandError
            The line holds a line break or another control character, a realtime byte
            (``?`` ``!`` ``~`` 0x18: the controller would act on it at once, out of turn),
            a ``;`` (the rest would be a comment) or non-ASCII text. Nothing is sent.
        """
        bad = _bad_character(text)
        if bad is not None:
            raise InvalidCommandError(f"port {self.url!r}: refusing to send {text!r}: {bad}")
        self._write(text.encode("ascii") + self.eol)
        self.history.append((time.monotonic(), ">", text))

    def write_realtime(self, byte: bytes) -> None:
        """Send a realtime byte (e.g. ``b"?"``, ``b"!"``, ``b"~"``, ``b"\\x18"``)."""
        self._write(bytes(byte))

    def _write(self, data: bytes) -> None:
        port = self._require_port()
        for fn in self.listeners:
            fn(data)
        try:
            port.write(data)
        except serial.SerialTimeoutException as exc:  # the link is alive but not taking bytes
            text = data.decode("ascii", errors="replace").rstrip("\r\n")
            raise StageTimeoutError(
                f"port {self.url!r}: writing {text!r} timed out after {self.write_timeout_s:g} s"
                " (flow control holding the line?)"
            ) from exc
        except (serial.SerialException, OSError) as exc:
            self.close()
            raise StageDisconnectedError(f"port {self.url!r}: write failed: {exc}") from exc

    # -- reading ------------------------------------------------------------------
    def read_line(self, timeout: float) -> str | None:
        """Return the next non-empty line (without terminator), or ``None`` after ``timeout`` s.

        Bytes that are not ASCII are replaced by U+FFFD, so a garbled line is still a line.
        """
        deadline = time.monotonic() + max(0.0, timeout)
        while True:
            line = self._pop_line()
            if line is not None:
                return line
            if time.monotonic() >= deadline:
                return None
            self._fill(deadline)

    def pending_lines(self) -> list[str]:
        """All complete lines that are available now, without waiting."""
        port = self._require_port()
        try:
            n = port.in_waiting
            if n:
                self._buf += port.read(n)
        except (serial.SerialException, OSError) as exc:
            self.close()
            raise StageDisconnectedError(f"port {self.url!r}: read failed: {exc}") from exc
        out = []
        while (line := self._pop_line()) is not None:
            out.append(line)
        return out

    @property
    def partial(self) -> int:
        """Bytes received of a line whose end has not arrived yet."""
        return len(self._buf) - (self._buf.rfind(b"\n") + 1)

    @property
    def has_wire(self) -> bool:
        """False for links without a serial line behind them (``sim://``, ``loop://``)."""
        return not self.url.lower().startswith(("sim://", "loop://"))

    @property
    def line_time_s(self) -> float:
        """How long the rest of a line may take to arrive: 128 characters at the baud
        rate plus 50 ms of latency (USB, pty, network)."""
        return 0.05 + 128 * 10 / self.baudrate

    def discard_partial(self) -> int:
        """Drop a received partial line (bytes after the last line end); return its length."""
        n = self.partial
        if n:
            self.history.append((time.monotonic(), "<", f"(discarded {bytes(self._buf[-n:])!r})"))
            del self._buf[-n:]
        return n

    def _pop_line(self) -> str | None:
        while True:
            i = self._buf.find(b"\n")
            if i < 0:
                return None
            raw = bytes(self._buf[:i]).strip(b"\r")
            del self._buf[: i + 1]
            if raw:
                text = raw.decode("ascii", errors="replace")
                self.history.append((time.monotonic(), "<", text))
                return text

    def _fill(self, deadline: float) -> None:
        port = self._require_port()
        try:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            wait = min(self.chunk_s, max(remaining, 0.0005))
            if port.timeout is None or abs(port.timeout - wait) > 2e-4:
                port.timeout = wait
            data = port.read(1)  # returns at the first byte, or after `wait`
            if data:
                n = port.in_waiting
                if n:
                    data += port.read(n)
                self._buf += data
        except (serial.SerialException, OSError) as exc:
            self.close()
            raise StageDisconnectedError(f"port {self.url!r}: read failed: {exc}") from exc

    def _require_port(self) -> serial.SerialBase:
        if self._port is None or not self._port.is_open:
            raise StageDisconnectedError(f"port {self.url!r} is not open")
        return self._port
