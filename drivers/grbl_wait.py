"""Waiting for a GRBL controller: move completion and the feed hold of a stop.

A mixin of :class:`drivers.grbl.GrblStage` (it works on the stage's state and calls its
line handling: ``_status``, ``_read``, ``_send``, ``_to_position``), kept apart so that
*when* the driver looks at the controller is read and changed in one place:

* a move is complete when the reply to the sync command (``G4 P0``, which GRBL and grblHAL
  answer only when the motion before it has finished) has come and a status report says
  ``Idle`` at the target; without a sync command, when a status poll past the predicted
  end of the move says so;
* status polls during a wait come at most ``poll_rate_hz`` a second (GRBL's interface
  documentation asks for about 5 Hz, 10 Hz at most), and on a serial line no faster than
  the reports take on the wire;
* a feed hold is complete at ``Hold:0`` (or a standing state); the wait for it is bounded
  by the deceleration from the reported speed at the slowest ``$12x``
  (:func:`drivers.grbl_timing.hold_bound_s`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable

from drivers.errors import CommandError, ProtocolError, StageAlarmError, StageTimeoutError
from drivers.grbl_protocol import StatusReport
from drivers.grbl_timing import hold_bound_s
from drivers.position import Position

__all__ = ["GrblWaits"]

#: The wait for a feed hold: this many times the deceleration time, plus a margin (s).
_HOLD_FACTOR, _HOLD_MARGIN_S = 1.5, 0.5
#: GRBL's default $12x (mm/s²): the deceleration assumed when the controller told none.
_DEFAULT_ACCEL = 10.0


class GrblWaits:
    """Move and feed-hold waits of :class:`~drivers.grbl.GrblStage` (mixed into it)."""

    def _arrived(self, st: StatusReport, pos: Position, target: Position) -> bool:
        return st.state == "Idle" and pos.distance_to(target) <= self.arrival_tolerance_mm

    def _poll_gap(self) -> float:
        """Least pause between two status polls of a wait: ``1 / poll_rate_hz``, and on a
        serial line at least the time the last report took on the wire (so status traffic
        fills at most half the link)."""
        gap = 1.0 / self.poll_rate_hz
        if self.last_status is not None and self.transport.has_wire:
            n = len(self._last_status_line) + 2  # (CR LF)
            gap = max(gap, n * 10.0 / self.transport.baudrate)
        return gap

    def _listen(self, until: float, expect: Iterable[str] = ()) -> None:
        """Read (and handle) what the controller sends until ``until`` (monotonic s)."""
        while (remaining := until - time.monotonic()) > 0:
            self._read(remaining, expect)

    def _poll(self, expect: Iterable[str] = ()) -> StatusReport:
        """A status report for a wait, asked at least a poll gap after the wait's last
        query (so a wait never queries faster than ``poll_rate_hz``); listens until then.
        Each wait starts with ``_last_poll_t = -inf``: its first query is not held up."""
        self._listen(self._last_poll_t + self._poll_gap(), expect)
        return self._status(expect)

    def _next_poll(self, t0: float, t_end: float, *, heartbeat: bool = True) -> float:
        """When to poll next while waiting for a move started at ``t0`` and predicted to
        end at ``t_end``: with ``heartbeat``, every ``heartbeat_s`` (at most the poll
        rate) until a poll gap before ``t_end`` (so a query at the end is not held up);
        past ``t_end`` every poll gap."""
        gap = self._poll_gap()
        last, hb = max(self._last_poll_t, t0), max(self.heartbeat_s, gap)
        if heartbeat and last + hb <= t_end - gap:
            return last + hb
        return max(t_end, last) + gap

    def _wait_complete(self, timeout: float | None) -> Position:
        if self._motion is None:
            return self.position()
        line, t0, predicted, target = self._motion
        predicted_wall = predicted * self.time_scale
        limit = (
            timeout
            if timeout is not None
            else min(predicted_wall * self.move_timeout_factor + self.move_timeout_margin_s,
                     self.max_move_s + self.move_timeout_margin_s)
        )
        deadline = t0 + limit
        self._last_poll_t = -math.inf  # (the queries of this wait are paced, from now)
        synced = self.sync_command is not None
        if synced:  # the sync command's ok says the motion is complete
            self._await_sync(line, t0, predicted_wall, limit, target)
            if self.settle_s > 0 and self.stable_polls == 1:  # one query, after settling
                self._listen(time.monotonic() + self.settle_s)
                st = self._poll()
                pos = self._to_position(st)
                self._check_readback(st, pos, target, line)  # (the motion had ended)
                self._motion = None
                return pos
        else:  # until the predicted end, corrected by what past moves taught: listen
            ratio = self._ratio if self.adapt_prediction else 1.0
            self._listen_until_end(line, t0, min(deadline, t0 + predicted_wall * ratio),
                                   target)
        stable = 0
        polls = 0
        while True:
            st = self._poll()
            polls += 1
            pos = self._to_position(st)
            if st.state == "Alarm":
                raise StageAlarmError(f"{self.url}: controller in alarm during {line!r}")
            if self._arrived(st, pos, target):
                stable += 1
                if stable >= self.stable_polls or time.monotonic() > deadline:
                    break  # (a move that has arrived never times out)
            else:
                stable = 0
            if time.monotonic() > deadline:
                raise StageTimeoutError(
                    f"{self.url}: move {line!r} not complete after {limit:.2f} s "
                    f"(predicted {predicted_wall:.3f} s); last status {st.state} at {pos}, "
                    f"target {target}"
                )
        if self.adapt_prediction and not synced and predicted_wall > 0.01:
            if polls == self.stable_polls:  # done at the first look: perhaps we slept too long
                self._ratio = max(0.5, self._ratio * 0.9)
            else:  # we looked too early and saw it finish: aim a little before that next time
                measured = (time.monotonic() - t0) / predicted_wall
                self._ratio = min(2.0, max(0.5, 0.9 * measured))
        if self.settle_s > 0:
            self._listen(time.monotonic() + self.settle_s)
            st = self._poll()
            pos = self._to_position(st)
            self._check_readback(st, pos, target, line)
        self._motion = None
        return pos

    def _listen_until_end(self, line: str, t0: float, t_end: float,
                          target: Position) -> None:
        """Listen (ALARM, reset) until ``t_end``, with a heartbeat poll on long moves that
        also sees a move finished early (the prediction comes from controller settings,
        which may be wrong)."""
        next_poll = self._next_poll(t0, t_end)
        while (now := time.monotonic()) < t_end:
            if now >= next_poll:
                st = self._status()
                next_poll = self._next_poll(t0, t_end)
                if st.state == "Alarm":
                    raise StageAlarmError(f"{self.url}: controller in alarm during {line!r}")
                if self._arrived(st, self._to_position(st), target):
                    return
                continue
            self._read(min(t_end, next_poll) - now)

    def _await_sync(self, line: str, t0: float, predicted_wall: float, limit: float,
                    target: Position) -> None:
        """Send the sync command (``G4 P0``) and wait for its reply, which the controller
        sends when the motion before it is complete. Until the predicted end it only
        listens (ALARM and reset lines are heard); past it a watchdog query comes every
        poll gap (an alarm state, a door, the timeout's message)."""
        sync = self.sync_command
        assert sync is not None
        t_end, deadline = t0 + predicted_wall, t0 + limit
        self._sync_reply = None
        self._send(sync)
        self._sync_pending = True
        self.stats["syncs"] += 1
        st = None
        next_poll = self._next_poll(t0, t_end, heartbeat=False)
        while self._sync_pending:
            now = time.monotonic()
            if now >= deadline:
                last = f"; last status {st.state} at {self._to_position(st)}" if st else ""
                raise StageTimeoutError(
                    f"{self.url}: move {line!r} not complete after {limit:.2f} s (predicted "
                    f"{predicted_wall:.3f} s): no reply to {sync!r}, which the "
                    f"controller sends when the motion before it has finished{last}; "
                    f"target {target}"
                )
            if now >= next_poll:
                st = self._status()
                next_poll = self._next_poll(t0, t_end, heartbeat=False)
                if st.state == "Alarm":
                    raise StageAlarmError(f"{self.url}: controller in alarm during {line!r}")
                continue
            self._read(min(next_poll, deadline) - now)
        r = self._sync_reply
        if r is not None and r.kind == "error":
            self._clear_error()
            raise CommandError(
                f"{self.url}: {sync!r} (the wait for {line!r}) rejected: error:{r.code}: "
                f"{r.text}; set sync_command=None if the controller does not take it"
            )

    def _check_readback(self, st: StatusReport, pos: Position, target: Position,
                        line: str) -> None:
        """The position read after ``settle_s`` must still be Idle, finite, at the target."""
        if st.state == "Alarm":
            raise StageAlarmError(f"{self.url}: controller in alarm after {line!r} settled")
        values = [pos.x, pos.y] + ([pos.theta] if pos.theta is not None else [])
        if st.state != "Idle" or not all(math.isfinite(v) for v in values) \
                or pos.distance_to(target) > self.arrival_tolerance_mm:
            raise ProtocolError(
                f"{self.url}: after {line!r} had arrived and settled the controller reports "
                f"{st.state} at {pos}, not Idle at the target {target} (within "
                f"{self.arrival_tolerance_mm:g} mm): the stage moved after arriving, or the "
                "report is wrong"
            )

    def _await_hold(self, t_hold: float) -> None:
        """Poll until the machine stands after the feed hold sent at ``t_hold``, or until
        the bound that the reported speed and the slowest acceleration give has passed."""
        deadline = None
        self._last_poll_t = -math.inf  # (the first query at once, then paced)
        while True:
            st = self._poll(expect=("alarm",))
            if st.state in ("Idle", "Alarm", "Check", "Sleep") or (
                    st.state == "Hold" and st.substate == 0) or (
                    st.state == "Door" and st.substate in (0, 1)):
                return
            speed = st.feed if st.feed is not None else self.limits.max_feed
            if self.settings.get(13) == 1:  # $13=1: the feed is reported in inches/min
                speed *= 25.4
            bound = t_hold + (_HOLD_FACTOR * hold_bound_s(speed, self._slowest_accel())
                              * self.time_scale + _HOLD_MARGIN_S + self._poll_gap())
            deadline = bound if deadline is None else max(deadline, bound)
            if time.monotonic() >= deadline:
                sub = "" if st.substate is None else f":{st.substate}"
                self.stats["hold_timeouts"] += 1
                self.messages.append(
                    f"the feed hold did not complete within {deadline - t_hold:.2f} s "
                    f"(last {st.state}{sub} at F{speed:g}, slowest $12x "
                    f"{self._slowest_accel():g} mm/s²): resetting anyway; a reset before "
                    "Hold:0 makes GRBL alarm (ALARM:3), home() or unlock() before moving"
                )
                return

    def _slowest_accel(self) -> float:
        """The smallest acceleration (mm/s²) of any axis: ``$120``.. and the overrides;
        GRBL's default 10 mm/s² when the controller reported none."""
        known = [v for k, v in self.settings.items() if 120 <= k <= 125 and v > 0]
        if self._accel_override is not None or known:
            known += [float(a) for a in self._rates()[1]]
        return min(known) if known else _DEFAULT_ACCEL
