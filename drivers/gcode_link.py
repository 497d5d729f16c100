"""G-code commands over a :class:`~drivers.transport.LineTransport` with every reply
accounted for: line numbers, checksums, resends, late and lost ``ok``.

A firmware such as Marlin answers each line it processes with one ``ok`` and nothing says
which line an ``ok`` belongs to. A driver that waits for "the next ok" after a timeout takes
the late ``ok`` of the previous command for the reply to the next one, and every reply after
it shifts by one. :class:`GcodeLink` keeps the lines in flight in the order sent and gives
each ``ok`` to the oldest of them, so a late ``ok`` is the late command's. A lost ``ok`` is
found out by a line that only one reply carries (the position report of ``M114``): every
command sent before that query has been processed when its report arrives, answered or not.

With ``line_numbers`` each line goes out as ``N<n> <command>*<checksum>`` (the XOR of the
bytes before ``*``), after ``N0 M110 N0`` has set the count. A line the firmware refuses
(checksum mismatch, wrong number: Marlin ``Error:... Last Line: k``, ``Resend: k+1``,
``ok``; Smoothieware ``rs N<k+1>``) never ran: it is sent again, up to ``max_resends``
times, unless its caller has stopped waiting for it (then its number is given to the next
line, and it never runs). A line lost on the way is found by the same means: when a
numbered line gets no reply in time, a numbered position query follows it, and the firmware
asks for the lost line again. Lines sent without a number (Marlin acts out of turn only on a
stop command that *starts* with ``M410``) are accounted for all the same.
"""

from __future__ import annotations

import collections
import re
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from drivers.errors import (
    CommandError,
    ProtocolError,
    StageAlarmError,
    StageTimeoutError,
)
from drivers.transport import LineTransport

__all__ = ["GcodeLink", "checksum", "numbered_line"]

Pattern = re.Pattern[str]


def checksum(text: str) -> int:
    """Marlin's / RepRap's line checksum: the XOR of the ASCII bytes of ``text``."""
    cs = 0
    for b in text.encode("ascii"):
        cs ^= b
    return cs


def numbered_line(n: int, command: str) -> str:
    """``N<n> <command>*<checksum>``."""
    body = f"N{n} {command}"
    return f"{body}*{checksum(body)}"


@dataclass
class _Sent:
    """A line in flight and what came back for it."""

    command: str
    number: int | None
    timeout: float
    deadline: float
    expects: Pattern | None = None
    internal: bool = False  # a query of the link's own (a probe)
    lines: list[str] = field(default_factory=list)
    error: str | None = None
    done: bool = False
    lost_ok: bool = False  # processed (a later reply proves it) but its ok never came
    abandoned: bool = False  # its caller stopped waiting
    resends: int = 0
    expect_seen: bool = False


class GcodeLink:
    """One command at a time, every reply given to the line it answers.

    Parameters
    ----------
    transport : LineTransport
    patterns : mapping
        Compiled patterns (``None``: the firmware has no such line): ``ok_pattern``,
        ``error_pattern``, ``unknown_command_pattern``, ``halt_pattern``, ``busy_pattern``,
        ``banner_pattern``, ``resend_pattern`` (group ``line``), ``line_error_pattern``
        (group ``line``: the last line the firmware took).
    url : str
        Named in every error.
    line_numbers : bool
        Send ``N<n> ... *<cs>`` lines.
    ok_after_error, ok_after_resend : bool
        Whether an ``ok`` still follows an error line / a resend request.
    probe : (str, Pattern) or None
        A query whose reply only it carries (``M114`` and the position pattern), sent to
        find out about a line that got no reply.
    probe_timeout_s : float
        How long to wait for the probe's reply.
    on_reset : callable(str)
        Called with a banner line (the controller reset); must raise.
    messages : deque of str
        Where late replies, lost ``ok`` and resends are noted for the operator.
    max_resends : int
        A line refused this many times more is a :class:`ProtocolError`.
    """

    def __init__(
        self,
        transport: LineTransport,
        patterns: Mapping[str, Pattern | None],
        *,
        url: str,
        line_numbers: bool,
        ok_after_error: bool,
        ok_after_resend: bool,
        probe: tuple[str, Pattern] | None,
        probe_timeout_s: float,
        on_reset: Callable[[str], None],
        messages: collections.deque[str],
        max_resends: int = 3,
    ) -> None:
        self.transport = transport
        self._re = dict(patterns)
        self.url = url
        self.line_numbers = bool(line_numbers)
        self.ok_after_error = bool(ok_after_error)
        self.ok_after_resend = bool(ok_after_resend)
        self.probe = probe
        self.probe_timeout_s = float(probe_timeout_s)
        self.on_reset = on_reset
        self.messages = messages
        self.max_resends = int(max_resends)
        self.stats: collections.Counter[str] = collections.Counter()
        self._inflight: collections.deque[_Sent] = collections.deque()
        self._history: collections.OrderedDict[int, _Sent] = collections.OrderedDict()
        self._next = 0
        self._needs_m110 = True
        self._resend_ok_due = False
        self._line_error_last: int | None = None

    # ------------------------------------------------------------------ state
    @property
    def outstanding(self) -> int:
        """Lines sent whose reply has not come (late, lost, or still running)."""
        return len(self._inflight)

    def outstanding_s(self) -> float:
        """Seconds until the last reply still due is overdue (0 with nothing in flight)."""
        if not self._inflight:
            return 0.0
        return max(0.0, max(e.deadline for e in self._inflight) - time.monotonic())

    def restart(self) -> None:
        """Forget the lines in flight (the controller reset or the port was just opened);
        the next numbered line is preceded by ``N0 M110 N0``."""
        self._inflight.clear()
        self._history.clear()
        self._needs_m110 = True
        self._resend_ok_due = False
        self._line_error_last = None

    # ------------------------------------------------------------------ commands
    def command(
        self,
        command: str,
        timeout: float,
        *,
        numbered: bool = True,
        urgent: bool = False,
        expects: Pattern | None = None,
    ) -> list[str]:
        """Send ``command``; return every line of its reply, its ``ok`` last.

        Parameters
        ----------
        command : str
        timeout : float
            Seconds to wait for the reply.
        numbered : bool
            With ``line_numbers``: send it numbered (a stop command goes without).
        urgent : bool
            Send at once, without first waiting for replies still due to earlier lines.
        expects : Pattern, optional
            A line only this command's reply carries (the position report).

        Raises
        ------
        StageTimeoutError, CommandError, StageAlarmError, ProtocolError
            No reply in time (the command stays accounted for: its reply, when it comes,
            is not taken for another's), a rejection, a halt, a link that keeps
            corrupting lines.
        """
        self._catch_up()
        if self._inflight and not urgent:
            self._resolve(command)
        if numbered and self.line_numbers and self._needs_m110:
            self._sync_numbers(timeout)
        entry = self._send(command, timeout, numbered=numbered, expects=expects)
        try:
            self._wait(entry)
        except BaseException:
            if not entry.done:
                entry.abandoned = True
            raise
        if entry.error is not None:
            raise CommandError(f"{self.url}: {command!r} rejected: {entry.error}")
        if entry.lost_ok:
            raise StageTimeoutError(
                f"{self.url}: no reply to {command!r} within {entry.timeout:.2f} s (the "
                "controller has processed it: its ok was lost on the way)")
        return entry.lines

    def _sync_numbers(self, timeout: float) -> None:
        self._needs_m110 = False
        self._next = 0
        try:
            self.command("M110 N0", timeout)  # goes out as N0 M110 N0*cs
        except BaseException:
            self._needs_m110 = True
            raise

    def _send(self, command: str, timeout: float, *, numbered: bool,
              expects: Pattern | None = None, internal: bool = False) -> _Sent:
        n = None
        wire = command
        if numbered and self.line_numbers:
            n = self._next
            self._next += 1
            wire = numbered_line(n, command)
        self.transport.write_line(wire)
        self.stats["lines"] += 1
        entry = _Sent(command, n, timeout, time.monotonic() + timeout, expects, internal)
        self._inflight.append(entry)
        return entry

    def _resend(self, entry: _Sent) -> None:
        entry.number = self._next
        self._next += 1
        entry.lines.clear()
        entry.error = None
        entry.expect_seen = False
        entry.deadline = time.monotonic() + entry.timeout
        self.transport.write_line(numbered_line(entry.number, entry.command))
        self.stats["lines"] += 1
        self._inflight.append(entry)

    # ------------------------------------------------------------------ reading
    def _catch_up(self) -> None:
        """Give every line already received to its line in flight (without waiting, but a
        line still arriving, a reset banner say, is heard to its end first)."""
        for line in self.transport.pending_lines():
            self._dispatch(line)
        if self.transport.partial:
            rest = self.transport.read_line(self.transport.line_time_s)
            for line in ([rest] if rest is not None else []) + self.transport.pending_lines():
                self._dispatch(line)
        self.transport.discard_partial()

    def _wait(self, entry: _Sent) -> None:
        probed = False
        resends = entry.resends
        last: str | None = None
        while not entry.done:
            if entry.resends != resends:  # sent again: a lost copy may be probed for again
                resends, probed = entry.resends, False
            remaining = entry.deadline - time.monotonic()
            text = self.transport.read_line(remaining) if remaining > 0 else None
            if text is not None:
                last = text
                self._dispatch(text)
                if entry.done or time.monotonic() <= entry.deadline:
                    continue
            if entry.error is not None:  # an error came, its ok did not
                self._complete(entry)
                return
            if not probed and self._probe_for(entry):
                probed = True
                continue
            other = f" (only other output, last {last!r})" if last is not None else ""
            raise StageTimeoutError(f"{self.url}: no reply to {entry.command!r} within "
                                    f"{entry.timeout:.2f} s{other}")

    def _probe_for(self, entry: _Sent) -> bool:
        """After a numbered line got no reply in time: send the probe behind it, which
        finds a lost line (the firmware asks for it again) or a lost ok (the probe's report
        comes first). Returns whether a probe went out."""
        if self.probe is None or not self.line_numbers or entry.number is None:
            return False
        query, pattern = self.probe
        self.stats["probes"] += 1
        self._send(query, self.probe_timeout_s, numbered=True, expects=pattern, internal=True)
        entry.deadline = max(entry.deadline, time.monotonic() + self.probe_timeout_s)
        return True

    def _resolve(self, command: str) -> None:
        """Before sending: wait for the replies still due to earlier lines; if some do not
        come, a probe's report tells which earlier lines were processed all the same."""
        deadline = max(e.deadline for e in self._inflight) + self.probe_timeout_s
        self._read_until(lambda: not self._inflight, deadline)
        if not self._inflight:
            return
        names = ", ".join(repr(e.command) for e in self._inflight)
        if self.probe is not None:
            query, pattern = self.probe
            self.stats["probes"] += 1
            probe = self._send(query, self.probe_timeout_s, numbered=True, expects=pattern,
                               internal=True)
            self._read_until(lambda: not self._inflight,
                             time.monotonic() + self.probe_timeout_s)
            if not self._inflight:
                return
            if probe.done or probe.expect_seen:
                self.stats["lost_ok"] += 1  # (its report came; its ok may still)
        raise StageTimeoutError(
            f"{self.url}: the controller has not answered earlier line(s) ({names}); "
            f"{command!r} not sent")

    def _read_until(self, done: Callable[[], bool], deadline: float) -> None:
        while not done():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            text = self.transport.read_line(remaining)
            if text is not None:
                self._dispatch(text)

    # ------------------------------------------------------------------ one line
    def _match(self, name: str, text: str) -> re.Match[str] | None:
        pat = self._re.get(name)
        return pat.search(text) if pat is not None else None

    def _dispatch(self, text: str) -> None:
        """Give one received line to the line in flight it answers."""
        head = self._inflight[0] if self._inflight else None
        if self._match("halt_pattern", text):
            self._inflight.clear()
            on = f" on {head.command!r}" if head is not None else ""
            raise StageAlarmError(f"{self.url}: controller halted{on}: {text}")
        if self._match("banner_pattern", text):
            self.restart()
            self.on_reset(text)
            return
        if self._match("busy_pattern", text):
            return
        m = self._match("line_error_pattern", text)
        if m is not None:
            self._line_error_last = int(m.group("line"))
            self._resend_ok_due = self.ok_after_resend
            self.messages.append(f"{self.url}: {text}")
            return
        m = self._match("resend_pattern", text)
        if m is not None:
            if self._line_error_last is None:
                self._resend_ok_due = self.ok_after_resend
            self._line_error_last = None
            self._on_resend(int(m.group("line")), text)
            return
        is_ok = self._match("ok_pattern", text) is not None
        if is_ok and self._resend_ok_due:  # the ok that ends a resend request
            self._resend_ok_due = False
            if self._line_error_last is not None:  # (the Resend line itself was garbled)
                n, self._line_error_last = self._line_error_last + 1, None
                self._on_resend(n, text)
            return
        for i, e in enumerate(self._inflight):  # a reply only one line in flight carries
            if e.expects is not None and not e.expect_seen and e.expects.search(text):
                for older in list(self._inflight)[:i]:
                    self._complete(older, lost_ok=True)
                head = e
                break
        if head is None or head.done:
            self.messages.append(f"{self.url}: {text}")
            return
        if head.expects is not None and head.expects.search(text):
            head.expect_seen = True
        err = None if is_ok else (self._match("error_pattern", text)
                                  or self._match("unknown_command_pattern", text))
        head.lines.append(text)
        if err is not None:
            if head.error is None:
                head.error = (err.groupdict().get("message") or text).strip()
            if not self.ok_after_error:
                self._complete(head)
            return
        if is_ok:
            self._complete(head)

    def _complete(self, entry: _Sent, *, lost_ok: bool = False) -> None:
        entry.done = True
        entry.lost_ok = lost_ok
        try:
            self._inflight.remove(entry)
        except ValueError:
            pass
        if entry.number is not None:
            self._history[entry.number] = entry
            while len(self._history) > 64:
                self._history.popitem(last=False)
        if lost_ok:
            self.stats["lost_ok"] += 1
            self.messages.append(f"{self.url}: the ok of {entry.command!r} was lost (a later "
                                 "reply shows it was processed)")
        elif entry.abandoned and not entry.internal:
            self.stats["late_replies"] += 1
            what = f"rejected: {entry.error}" if entry.error else "ok"
            self.messages.append(f"{self.url}: late reply to {entry.command!r}: {what}")

    def _on_resend(self, n: int, text: str) -> None:
        """The firmware took every line before ``n`` and none from ``n`` on."""
        self.stats["resend_requests"] += 1
        refused = [e for e in self._inflight if e.number is not None and e.number >= n]
        if not refused:
            done = self._history.get(n)
            if done is not None and not done.internal and not done.abandoned:
                raise ProtocolError(
                    f"{self.url}: the controller asks for line {n} ({done.command!r}) again "
                    f"({text!r}), after an ok had been taken as its reply: the replies are "
                    "out of step")
            self._next = n  # (a line nobody waits for any more: its number goes to the next)
            return
        for e in refused:
            self._inflight.remove(e)
        self._next = n
        for e in refused:
            if e.abandoned or e.internal:
                continue  # never sent again: its caller has given up on it
            e.resends += 1
            if e.resends > self.max_resends:
                raise ProtocolError(
                    f"{self.url}: {e.command!r} was refused {e.resends} times ({text!r}): "
                    "the serial link corrupts lines (cable, baud rate, interference?)")
            self.stats["resends"] += 1
            self.messages.append(f"{self.url}: resending {e.command!r} ({text})")
            self._resend(e)
