"""A GRBL 1.1 compatible controller emulation with motion timing and fault injection.

The controller is a byte pipe: the host writes bytes (:meth:`SimController.host_write`)
and reads bytes (:meth:`SimController.host_read`). Motion is analytic: each move follows a
trapezoidal profile (:mod:`drivers.motion`) started at a simulated time, and the state at
any instant is computed from it, so there is no ticking thread. Timed events (end of a
move, a delayed ``ok``, a mid-move fault) fire when the host next talks to the controller
or waits for its output. Simulated time runs at ``1 / time_scale`` times wall-clock time
(``time_scale=0.01``: a 1 s move takes 10 ms); :attr:`SimController.motion_time_s` is in
simulated seconds.

Emulated: ok / error:N, ALARM:N, banner on reset, ``[MSG:...]``, status reports with
MPos or WPos (``$10``) and a periodic WCO, ``$$`` settings, ``$#``, ``$G``, ``$I``, ``$X``,
``$H`` (homing), ``$N=V``; G0 G1 G4 G10 L2/L20 G17 G20 G21 G53 G54 G90 G91 G92 G94, M0-M9,
F, N; realtime ``?`` ``!`` ``~`` 0x18; feed hold with deceleration; soft limits (ALARM:2)
and hard limit switches (ALARM:1); a 15-block planner (the ``ok`` waits while it is full).
Also: ``$N0``/``$N1`` startup blocks, run after every reset and homing as GRBL does
(``>G20:ok``); optional step quantisation (targets on the ``$100``.. step grid, as GRBL
converts them to whole steps); optional grblHAL-style sticky errors.
Not emulated: arcs, probing, jogging, junction blending between queued moves (each block
starts and ends at rest).
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from drivers.errors import StageConfigError
from drivers.motion import Profile, move_profile, trapezoid
from drivers.sim.faults import Faults
from drivers.sim.interpreter import LineInterpreter
from drivers.sim.io import SimIO, true_axes
from drivers.sim.segments import Block, Segment, backlash_of, first_exit, take_up_play

__all__ = ["SimController", "SimDisconnected"]

_EPS = 1e-9


class SimDisconnected(ConnectionError):
    """The simulated link is down (the host side raises a port error on it)."""


_DEFAULTS = {
    "X": (5000.0, 1000.0, 0.0, 300.0),  # max rate mm/min, accel mm/s², travel lo, hi
    "Y": (5000.0, 1000.0, 0.0, 300.0),
    "Z": (1000.0, 500.0, 0.0, 50.0),
    "A": (36000.0, 5000.0, -360.0, 360.0),
    "B": (36000.0, 5000.0, -360.0, 360.0),
    "C": (36000.0, 5000.0, -360.0, 360.0),
}


class SimController(LineInterpreter):
    """GRBL 1.1 controller emulation.

    Parameters
    ----------
    axes : str
        Axis letters in report order, e.g. ``"XYZ"`` or ``"XYZA"`` (grblHAL 4th axis).
    max_rate_mm_min, accel_mm_s2 : mapping axis -> float, optional
        Per-axis ``$11x`` / ``$12x`` (defaults: X/Y 5000 mm/min and 1000 mm/s²).
    travel : mapping axis -> (lo, hi), optional
        Machine travel per axis in MPos (defaults X/Y 0..300 mm, A -360..360°); soft
        limits apply to it and the hard-limit switches sit ``hard_limit_margin_mm`` beyond.
    home : mapping axis -> float, optional
        Machine position after homing (default 0 on every axis).
    homing, soft_limits, hard_limits : bool
        ``$22``, ``$20``, ``$21``. With homing enabled the controller powers up in alarm.
    homing_rate_mm_min, homing_feed_mm_min, homing_pulloff_mm, homing_debounce_ms : float
        ``$25`` (seek rate), ``$24`` (locate feed), ``$27`` (pull-off) and ``$26``
        (debounce) of the homing cycle, timed as GRBL runs it (one cycle for every axis):
        seek to the switches, pull off, locate them again at the feed rate, pull off,
        each phase followed by the debounce delay. GRBL's own defaults are slow
        (``$25=500``, ``$24=25``, ``$26=250``: several seconds a homing); these are quick.
    homing_overhead_s : float
        Extra time of the homing cycle (simulated s) on top of those phases.
    status_mask : int
        ``$10``: 1 reports MPos, 0 reports WPos (WCO is sent every 10th report either way).
    wco : mapping axis -> float, optional
        Initial work offset (G54).
    time_scale : float
        Wall seconds per simulated second (1.0 = real time).
    faults : Faults, optional
        Fault injection; :attr:`faults` can be replaced or changed at run time.
    version : str
        Version letter in the banner (``Grbl 1.1h ['$' for help]``).
    clock : callable, optional
        Monotonic wall clock (seconds), for tests.
    steps_per_mm : mapping axis -> float, optional
        ``$100``.. (default 250 steps/mm, steps/degree for rotary axes).
    quantise_steps : bool
        Move targets land on the step grid (``round(target * steps_per_mm)``), as GRBL
        plans whole steps; reports show the quantised position. Off by default.
    startup_blocks : sequence of str
        The ``$N0``, ``$N1`` startup blocks (at most two), run after every reset that does
        not leave the controller in alarm and after homing, each answered by ``>BLOCK:ok``
        (or ``>BLOCK:error:N``). ``$N0=G91`` leaves relative distance mode active.
    sticky_errors : bool
        grblHAL at its default compatibility level: after an ``error:N`` every following
        G-code line is answered with the same error, without being executed, until an empty
        line, a successful ``$`` command or a reset.
    firmware : {"grbl", "grblhal"}
        ``"grblhal"``: the ``GrblHAL`` banner, ``$I`` with ``[AXS:..]``, digital outputs
        ``M62``-``M65 P<n>``, inputs through ``M66`` and ``$#=5399``, ``|In:`` in the status
        report (:mod:`drivers.sim.io`).
    """

    _startup_after_homing = True  # GRBL: startup blocks run after $H too

    def __init__(
        self,
        *,
        axes: str = "XYZA",
        max_rate_mm_min: Mapping[str, float] | None = None,
        accel_mm_s2: Mapping[str, float] | None = None,
        travel: Mapping[str, Sequence[float]] | None = None,
        home: Mapping[str, float] | None = None,
        homing: bool = True,
        soft_limits: bool = True, hard_limits: bool = True,
        hard_limit_margin_mm: float = 2.0,
        homing_rate_mm_min: float = 3000.0,
        homing_feed_mm_min: float = 250.0,
        homing_pulloff_mm: float = 1.0,
        homing_debounce_ms: float = 25.0,
        homing_overhead_s: float = 0.0,
        status_mask: int = 1,
        wco: Mapping[str, float] | None = None,
        time_scale: float = 1.0,
        faults: Faults | None = None,
        version: str | None = None,
        planner_blocks: int = 15,
        clock: Callable[[], float] = time.monotonic,
        steps_per_mm: Mapping[str, float] | None = None,
        quantise_steps: bool = False,
        startup_blocks: Sequence[str] = (),
        sticky_errors: bool = False,
        firmware: str = "grbl",
    ) -> None:
        axes = axes.upper()
        if not axes or any(a not in _DEFAULTS for a in axes) or len(set(axes)) != len(axes):
            raise StageConfigError(f"sim axes must be distinct letters of XYZABC, got {axes!r}")
        if not (isinstance(time_scale, int | float) and time_scale > 0):
            raise StageConfigError(f"sim time_scale must be > 0, got {time_scale!r}")
        if firmware not in ("grbl", "grblhal"):
            raise StageConfigError(f"sim firmware must be 'grbl' or 'grblhal', got {firmware!r}")
        self.firmware = firmware
        self.axes = axes
        n = len(axes)
        self._n = n

        def per_axis(m: Mapping[str, float] | None, idx: int, name: str) -> np.ndarray:
            m = dict(m or {})
            bad = set(m) - set(axes)
            if bad:
                raise StageConfigError(f"sim {name}: unknown axis {sorted(bad)} (axes {axes})")
            return np.array([float(m.get(a, _DEFAULTS[a][idx])) for a in axes])

        self._rate = per_axis(max_rate_mm_min, 0, "max_rate_mm_min")
        spm = dict(steps_per_mm or {})
        if set(spm) - set(axes):
            raise StageConfigError(f"sim steps_per_mm: unknown axis {sorted(set(spm) - set(axes))}")
        self._steps = np.array([float(spm.get(a, 250.0)) for a in axes])
        if not np.all(np.isfinite(self._steps) & (self._steps > 0)):
            raise StageConfigError(f"sim steps_per_mm must be > 0, got {steps_per_mm!r}")
        self.quantise_steps = bool(quantise_steps)
        if isinstance(startup_blocks, str) or len(startup_blocks) > 2:
            raise StageConfigError(
                f"sim startup_blocks must be a list of at most two lines ($N0, $N1), "
                f"got {startup_blocks!r}"
            )
        self.startup_blocks = [str(b) for b in startup_blocks] + [""] * (2 - len(startup_blocks))
        self.sticky_errors = bool(sticky_errors)
        self._sticky: int | None = None  # the error repeated (sticky_errors)
        self._capture: list[int | None] | None = None  # replies of a startup block
        self._last_ok = False
        self._last_byte = 0
        self._accel = per_axis(accel_mm_s2, 1, "accel_mm_s2")
        tr = dict(travel or {})
        if set(tr) - set(axes):
            raise StageConfigError(f"sim travel: unknown axis {sorted(set(tr) - set(axes))}")
        self._lo = np.array([float(tr[a][0]) if a in tr else _DEFAULTS[a][2] for a in axes])
        self._hi = np.array([float(tr[a][1]) if a in tr else _DEFAULTS[a][3] for a in axes])
        if np.any(self._rate <= 0) or np.any(self._accel <= 0) or np.any(self._lo >= self._hi):
            raise StageConfigError("sim rates and accelerations must be > 0 and travel lo < hi")
        hm = dict(home or {})
        if set(hm) - set(axes):
            raise StageConfigError(f"sim home: unknown axis {sorted(set(hm) - set(axes))}")
        self._home = np.array([float(hm.get(a, 0.0)) for a in axes])
        self.homing_enabled = bool(homing)
        self.soft_limits = bool(soft_limits)
        self.hard_limits = bool(hard_limits)
        self.hard_limit_margin_mm = float(hard_limit_margin_mm)
        self.homing_rate_mm_min = float(homing_rate_mm_min)
        self.homing_feed_mm_min = float(homing_feed_mm_min)
        self.homing_pulloff_mm = float(homing_pulloff_mm)
        self.homing_debounce_ms = float(homing_debounce_ms)
        self.homing_overhead_s = float(homing_overhead_s)
        if not (self.homing_rate_mm_min > 0 and self.homing_feed_mm_min > 0
                and self.homing_pulloff_mm >= 0 and self.homing_debounce_ms >= 0
                and self.homing_overhead_s >= 0):
            raise StageConfigError("sim homing rates must be > 0, pull-off, debounce and "
                                   "overhead >= 0")
        self.status_mask = int(status_mask)
        self.report_inches = False  # $13
        self.time_scale = float(time_scale)
        self.version = version or ("1.1f" if firmware == "grblhal" else "1.1h")
        self.planner_blocks = int(planner_blocks)
        self._clock = clock
        self._faults = faults if faults is not None else Faults()
        self._rng = np.random.default_rng(self._faults.seed)

        self._cond = threading.Condition(threading.RLock())
        self._t0 = clock()
        self._out = bytearray()
        self._rx = bytearray()
        self._pending: deque[str] = deque()
        self._events: list[tuple[float, int, Callable[[float], None]]] = []
        self._seq = itertools.count()
        self._seg_ids = itertools.count(1)

        self._pos = self._home.copy()  # reported machine position when not moving
        self._plan_pos = self._pos.copy()  # end of the last queued block
        self._offset = np.zeros(n)  # true - reported
        self._jitter = np.zeros(n)  # the part of _offset due to repeatability (last move)
        self._play = np.zeros(n)  # the part of _offset due to backlash (in [-b/2, b/2])
        self._wco = np.array([float((wco or {}).get(a, 0.0)) for a in axes])
        self._wco_dirty = True
        self._seg: Segment | None = None
        self._planner: deque[Block] = deque()
        self._state = "Idle"
        self._hold: int | None = None
        self._syncing = False  # a G4 waits for the motion before it: the parser is blocked
        self._resume_after_hold = False
        self._alarm_code: int | None = None
        self._need_reset = False
        self._settle: tuple[float, np.ndarray] | None = None
        self._motion_time = 0.0
        self._reports = 0
        self._link_up = True
        self._connected = False
        self._modal_reset()
        #: Called (without arguments, under the controller's lock) whenever output is queued.
        self.output_listeners: list[Callable[[], None]] = []
        #: Called with (M number, true (x, y, theta)) when an M-code line executes.
        self.mcode_listeners: list[Callable[[int, tuple], None]] = []
        #: Every line the controller received (commands, not realtime bytes).
        self.received_lines: list[str] = []
        #: The most recent lines it sent, before fault corruption.
        self.sent_lines: deque[str] = deque(maxlen=2000)
        #: Outputs (valves, pumps) and inputs (sensors) of the board (drivers.sim.io).
        self.io = SimIO()
        #: grblHAL's parameter 5399: the last M66 result (None: no M66 yet).
        self.var5399: float | None = None
        #: Called with (true start axes, true end axes) when a move starts (drivers.sim.world).
        self.motion_listeners: list[Callable[[dict[str, float], dict[str, float]], None]] = []
        if self.homing_enabled:
            self._state = "Alarm"
            self._alarm_code = None

    # ------------------------------------------------------------------ public API
    @property
    def faults(self) -> Faults:
        """Fault-injection settings (a :class:`Faults`); assign a new one to reseed."""
        return self._faults

    @faults.setter
    def faults(self, value: Faults) -> None:
        if not isinstance(value, Faults):
            raise StageConfigError(f"faults must be a Faults instance, got {type(value)!r}")
        with self._cond:
            self._faults = value
            self._rng = np.random.default_rng(value.seed)

    @property
    def true_position(self) -> tuple[float, float, float | None]:
        """Where the stage really is, ``(x, y, theta)`` in machine coordinates.

        Differs from the reported position under lost steps, repeatability, backlash,
        during slow settling (with ``settle_reported=False``) and after a spontaneous
        reset. ``theta`` is the
        A axis (``None`` without one).
        """
        with self._cond:
            self._advance()
            p = self._true(self._now())
            return self._xyt(p)

    @property
    def true_axes(self) -> dict[str, float]:
        """Where every axis really is now, by letter (machine coordinates)."""
        with self._cond:
            self._advance()
            return true_axes(self, self._now())

    @property
    def reported_position(self) -> tuple[float, float, float | None]:
        """What a status report says now (machine coordinates), ``(x, y, theta)``."""
        with self._cond:
            self._advance()
            return self._xyt(self._reported(self._now()))

    @property
    def motion_time_s(self) -> float:
        """Accumulated pure motion time (simulated s) of every move, homing and hold ramp."""
        with self._cond:
            self._advance()
            t = self._motion_time
            if self._seg is not None and self._seg.kind != "dwell":
                t += min(self._now(), self._seg.t_end) - self._seg.t_start
            return t

    @property
    def state(self) -> str:
        """Current state as a status report would show it (``Idle``, ``Run``, ``Hold:0``...)."""
        with self._cond:
            self._advance()
            return self._state_text()

    @property
    def link_up(self) -> bool:
        """False after a (simulated) disconnect until the next :meth:`connect`."""
        return self._link_up

    def connect(self) -> None:
        """The host opened the port: the link comes up and the controller soft-resets."""
        with self._cond:
            self._link_up = True
            self._connected = True
            self._out.clear()
            self._soft_reset(self._now())

    def disconnect(self) -> None:
        """Take the link down now (as if the cable were pulled)."""
        with self._cond:
            self._advance()
            self._link_down(self._now())

    def trigger_reset(self) -> None:
        """Spontaneous reset now (brown-out): banner, position lost, alarm if homing."""
        with self._cond:
            self._advance()
            self._power_glitch(self._now())

    def trigger_alarm(self, code: int = 1) -> None:
        """Raise ``ALARM:code`` now, halting any motion."""
        with self._cond:
            self._advance()
            self._alarm(self._now(), code)

    def settings(self) -> dict[int, float]:
        """The ``$$`` settings as a dict."""
        s: dict[int, float] = {
            0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: self.status_mask, 11: 0.010,
            12: 0.002, 13: int(self.report_inches), 20: int(self.soft_limits),
            21: int(self.hard_limits), 22: int(self.homing_enabled), 23: 0,
            24: self.homing_feed_mm_min, 25: self.homing_rate_mm_min,
            26: round(self.homing_debounce_ms), 27: self.homing_pulloff_mm, 30: 1000, 31: 0,
            32: 0,
        }
        for i, a in enumerate(self.axes):
            k = "XYZABC".index(a)
            s[100 + k] = float(self._steps[i])
            s[110 + k] = float(self._rate[i])
            s[120 + k] = float(self._accel[i])
            s[130 + k] = float(self._hi[i] - self._lo[i])
        return s

    # -------------------------------------------------------------- host byte pipe
    def host_write(self, data: bytes) -> int:
        """Bytes from the host. Raises :class:`SimDisconnected` when the link is down."""
        with self._cond:
            self._advance()
            if not self._link_up:
                raise SimDisconnected("simulated controller: link is down")
            now = self._now()
            for b in bytes(data):
                if self._realtime(b, now):
                    continue
                prev, self._last_byte = self._last_byte, b
                if b == 0x0A and prev == 0x0D and not self._rx:
                    continue  # the LF of a CR LF pair
                if b in (0x0A, 0x0D):
                    # an empty line is answered by ok, as GRBL does ("for syncing")
                    self._line_received(now, self._rx.decode("ascii", errors="replace"))
                    self._rx.clear()
                elif len(self._rx) < 255:
                    self._rx.append(b)
                else:  # serial rx overflow: GRBL drops the line
                    self._rx.clear()
            self._process_pending(now)
            self._cond.notify_all()
            return len(data)

    def host_read(self, size: int, timeout: float | None) -> bytes:
        """Up to ``size`` bytes for the host, waiting at most ``timeout`` s (None: forever)."""
        deadline = None if timeout is None else time.monotonic() + timeout  # port timeouts: wall
        with self._cond:
            while True:
                self._advance()
                if self._out:
                    data = bytes(self._out[:size])
                    del self._out[:size]
                    return data
                if not self._link_up:
                    raise SimDisconnected("simulated controller: link is down")
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    return b""
                wait = self._wall_until_next_event()
                if deadline is not None:
                    wait = min(wait, deadline - now) if wait is not None else deadline - now
                self._cond.wait(None if wait is None else max(wait, 0.0))

    def host_in_waiting(self) -> int:
        """Bytes ready for the host now."""
        with self._cond:
            self._advance()
            if not self._link_up and not self._out:
                raise SimDisconnected("simulated controller: link is down")
            return len(self._out)

    def host_flush_input(self) -> None:
        """Discard output not yet read by the host."""
        with self._cond:
            self._advance()
            self._out.clear()

    def wall_until_next_event(self) -> float | None:
        """Wall seconds until the next timed event (None: nothing scheduled)."""
        with self._cond:
            return self._wall_until_next_event()

    # ------------------------------------------------------------------- internals
    def _line_received(self, t: float, text: str) -> None:
        """A complete line from the host (after the input faults): queue it for parsing."""
        text = self._corrupt_input(text)
        if text is not None:
            self._pending.append(text)

    def _corrupt_input(self, text: str) -> str | None:
        """The line as it arrives under ``faults.input_drop_rate`` / ``input_garble_rate``
        (``None``: lost on the way)."""
        f = self._faults
        if f.input_drop_rate and self._rng.random() < f.input_drop_rate:
            return None
        if text and f.input_garble_rate and self._rng.random() < f.input_garble_rate:
            i = int(self._rng.integers(0, len(text)))
            c = chr(int(self._rng.integers(0x21, 0x7E)))
            if c >= text[i]:  # another printable character, never the same one
                c = chr(ord(c) + 1)
            text = text[:i] + c + text[i + 1:]
        return text

    def _realtime(self, b: int, now: float) -> bool:
        """Handle a realtime byte; False if ``b`` is an ordinary character."""
        if b == 0x3F:  # ?
            self._status_report(now)
        elif b == 0x21:  # !
            self._feed_hold(now)
        elif b == 0x7E:  # ~
            self._cycle_start(now)
        elif b == 0x18:
            self._soft_reset(now)
        elif b < 0x80:
            return False
        return True  # (extended realtime commands >= 0x80 are ignored)

    def _emit_banner(self) -> None:
        self._emit("")
        if self.firmware == "grblhal":
            self._emit(f"GrblHAL {self.version} ['$' or '$HELP' for help]")
        else:
            self._emit(f"Grbl {self.version} ['$' for help]")
        if self._state == "Alarm":
            self._emit("[MSG:'$H'|'$X' to unlock]")

    def _soft_limit(self, t: float, target: np.ndarray) -> np.ndarray | None:
        """A target outside the travel: GRBL alarms (ALARM:2) and drops the move."""
        self._alarm(t, 2)
        return None

    def _now(self) -> float:
        return (self._clock() - self._t0) / self.time_scale

    def _wall_until_next_event(self) -> float | None:
        if not self._events:
            return None
        return self._t0 + self._events[0][0] * self.time_scale - self._clock()

    def _at(self, t: float, fn: Callable[[float], None]) -> None:
        heapq.heappush(self._events, (t, next(self._seq), fn))

    def _advance(self) -> None:
        now = self._now()
        while self._events and self._events[0][0] <= now:
            t, _, fn = heapq.heappop(self._events)
            fn(t)
        self._process_pending(now)

    def _xyt(self, p: np.ndarray) -> tuple[float, float, float | None]:
        th = float(p[self.axes.index("A")]) if "A" in self.axes else None
        return (float(p[self.axes.index("X")]), float(p[self.axes.index("Y")]), th)

    def _settle_offset(self, t: float) -> np.ndarray:
        if self._settle is None:
            return np.zeros(self._n)
        t_end, u = self._settle
        f = self._faults
        if f.settle_tau_s <= 0 or f.settle_amplitude_mm <= 0:
            return np.zeros(self._n)
        dt = max(0.0, t - t_end)
        if dt > 30.0 * f.settle_tau_s:
            return np.zeros(self._n)
        amp = f.settle_amplitude_mm * math.exp(-dt / f.settle_tau_s)
        return u * amp * math.cos(2.0 * math.pi * f.settle_frequency_hz * dt)

    def _nominal(self, t: float) -> np.ndarray:
        return self._seg.pos(t) if self._seg is not None else self._pos.copy()

    def _reported(self, t: float) -> np.ndarray:
        seg = self._seg
        if self._faults.report_target_early and seg is not None and seg.kind == "move":
            return seg.start + seg.delta  # (still Run: the report says where it is going)
        p = self._nominal(t)
        if self._faults.settle_reported:
            p = p + self._settle_offset(t)
        return p

    def _true(self, t: float) -> np.ndarray:
        p = self._nominal(t) + self._offset + self._settle_offset(t)
        if self._seg is not None:
            p = p + self._seg.loss * self._seg.frac(t)
        return p

    def _state_text(self) -> str:
        if self._state == "Hold":
            return f"Hold:{self._hold}"
        return self._state

    # -- output --------------------------------------------------------------------
    def _emit(self, text: str, kind: str = "other") -> None:
        data = text.encode("ascii") + b"\r\n"
        self.sent_lines.append(text)
        f = self._faults
        if (f.drop_byte_rate or f.garble_byte_rate) and (
            f.corrupt == "all"
            or (f.corrupt == "status" and kind == "status")
            or (f.corrupt == "replies" and kind == "reply")
        ):
            r = self._rng.random(len(data))
            garble = (r >= f.drop_byte_rate) & (r < f.drop_byte_rate + f.garble_byte_rate)
            arr = np.frombuffer(data, dtype=np.uint8).copy()
            arr[garble] = self._rng.integers(0, 256, int(garble.sum()), dtype=np.uint8)
            data = arr[r >= f.drop_byte_rate].tobytes()
        if self._link_up:
            self._out += data
            self._cond.notify_all()
            for fn in self.output_listeners:
                fn()

    def _ok(self, t: float) -> None:
        self._last_ok = True
        if self._capture is not None:
            self._capture.append(None)
            return
        f = self._faults
        if f.missing_ok_rate and self._rng.random() < f.missing_ok_rate:
            return
        if f.ok_delay_s > 0:
            self._at(t + f.ok_delay_s, lambda _t: self._emit("ok", "reply"))
        else:
            self._emit("ok", "reply")

    def _error(self, code: int) -> None:
        if self._capture is not None:
            self._capture.append(code)
            return
        if self.sticky_errors:
            self._sticky = code
        self._emit(f"error:{code}", "reply")

    def _run_startup_blocks(self, t: float) -> None:
        """Run ``$N0``/``$N1`` as GRBL does after a reset or homing: ``>BLOCK:ok``."""
        if self._state == "Alarm":
            return  # GRBL does not run startup blocks in alarm
        for block in self.startup_blocks:
            if not block:
                continue
            self._capture = []
            try:
                self._exec_line(t, block, startup=True)
            finally:
                replies, self._capture = self._capture, None
            code = next((c for c in replies if c is not None), None)
            self._emit(f">{block}:ok" if code is None else f">{block}:error:{code}")

    def _status_report(self, t: float) -> None:
        p = self._reported(t)
        k, nd = (1 / 25.4, 4) if self.report_inches else (1.0, 3)  # $13
        fmt = ",".join(f"{v * k:.{nd}f}" for v in (p if self.status_mask & 1 else p - self._wco))
        key = "MPos" if self.status_mask & 1 else "WPos"
        speed = 0.0
        if self._seg is not None and self._seg.kind != "dwell":
            speed = self._seg.profile.speed_at(t - self._seg.t_start) * 60.0
        parts = [self._state_text(), f"{key}:{fmt}", f"FS:{speed:.0f},0"]
        acc = ("F" if self.io.get("flood") else "") + ("M" if self.io.get("mist") else "")
        if acc:
            parts.append(f"A:{acc}")
        if self.firmware == "grblhal" and self.var5399 is not None:
            parts.append(f"In:{int(self.var5399)}")
        if self._wco_dirty or self._reports % 10 == 0:
            parts.append("WCO:" + ",".join(f"{v * k:.{nd}f}" for v in self._wco))
            self._wco_dirty = False
        self._reports += 1
        self._emit("<" + "|".join(parts) + ">", "status")

    # -- state changes -----------------------------------------------------------
    def _modal_reset(self) -> None:
        self._absolute = True
        self._inches = False
        self._motion = 0
        self._feed: float | None = None

    def _freeze(self, t: float) -> None:
        """Stop all motion at time ``t`` where it is (no deceleration)."""
        seg = self._seg
        if seg is not None:
            te = min(t, seg.t_end)
            if seg.kind != "dwell":
                self._motion_time += max(0.0, te - seg.t_start)
            self._pos = seg.pos(te)
            self._offset = self._offset + seg.loss * seg.frac(te)
            self._seg = None
        self._planner.clear()
        self._hold = None
        self._resume_after_hold = False
        self._syncing = False  # (a pending G4 is aborted: no ok)
        self._plan_pos = self._pos.copy()

    def _clear_events(self) -> None:
        self._events.clear()

    def _alarm(self, t: float, code: int) -> None:
        self._freeze(t)
        self._state = "Alarm"
        self._alarm_code = code
        self._emit(f"ALARM:{code}")
        if code in (1, 2, 10):
            self._need_reset = True
            self._emit("[MSG:Reset to continue]")

    def _reset_motion(self, t: float) -> None:
        """What a soft reset does to motion: GRBL alarms when it cuts a move short."""
        moving = self._seg is not None and (
            self._state in ("Run", "Home") or (self._state == "Hold" and self._hold == 1)
        )
        was_home = self._state == "Home"
        if moving:
            self._alarm(t, 6 if was_home else 3)
        else:
            self._freeze(t)

    def _soft_reset(self, t: float) -> None:
        self._reset_motion(t)
        self._clear_events()
        self._need_reset = False
        self._rx.clear()
        self._pending.clear()
        self._modal_reset()
        self._settle = None
        self._sticky = None
        self._outputs_off(t, self._reset_clears)  # GRBL's reset stops coolant (M9)
        if self._state != "Alarm":
            self._state = "Idle"
        self._emit_banner()
        self._run_startup_blocks(t)

    def _power_glitch(self, t: float) -> None:
        true = self._true(t)
        self._freeze(t)
        self._clear_events()
        self._pos = np.zeros(self._n)  # GRBL powers up at MPos 0
        self._offset = true - self._pos
        self._jitter = np.zeros(self._n)
        self._plan_pos = self._pos.copy()
        self._settle = None
        self._need_reset = False
        self._rx.clear()
        self._pending.clear()
        self._modal_reset()
        self._state = "Alarm" if self.homing_enabled else "Idle"
        self._alarm_code = None
        self._sticky = None
        self._outputs_off(t, None)  # (power lost: every output)
        self._emit_banner()
        self._run_startup_blocks(t)

    #: The outputs a reset switches off (``None``: all). GRBL and grblHAL stop the coolant
    #: (flood, mist); grblHAL's aux outputs keep their state.
    _reset_clears: tuple[str, ...] | None = ("flood", "mist")

    def _outputs_off(self, t: float, names: tuple[str, ...] | None) -> None:
        axes = true_axes(self, t)
        for name in list(self.io.outputs) if names is None else names:
            if self.io.get(name):
                self.io.set(name, 0.0, axes)

    def _link_down(self, t: float) -> None:
        self._freeze(t)
        self._clear_events()
        self._pending.clear()
        self._rx.clear()
        self._link_up = False
        self._out.clear()
        self._cond.notify_all()

    def _feed_hold(self, t: float) -> None:
        seg = self._seg
        if self._state != "Run" or seg is None or seg.kind != "move":
            return
        v = seg.profile.speed_at(t - seg.t_start)
        pos = seg.pos(t)
        self._offset = self._offset + seg.loss * seg.frac(t)
        self._motion_time += t - seg.t_start
        length = seg.profile.length
        u = seg.delta / length if length > 0 else np.zeros(self._n)
        remaining = length - seg.profile.distance_at(t - seg.t_start)
        a = seg.profile.accel
        d = min(remaining, v * v / (2.0 * a)) if v > 0 else 0.0
        prof = trapezoid(d, max(v, _EPS), a, v0=v) if d > 0 else trapezoid(0.0, 1.0, a)
        block = seg.block
        hold = Segment(next(self._seg_ids), "hold", t, pos, u * d, prof, np.zeros(self._n),
                        None)
        if block is not None:
            self._planner.appendleft(block)  # resumes from where the hold stops
        self._seg = hold
        self._state = "Hold"
        self._hold = 1
        self._at(hold.t_end, lambda te, sid=hold.id: self._end_segment(te, sid))

    def _cycle_start(self, t: float) -> None:
        if self._state != "Hold":
            return
        if self._hold == 1:
            self._resume_after_hold = True
            return
        self._hold = None
        self._state = "Idle"
        self._start_next(t)

    # -- planner -----------------------------------------------------------------
    def _start_next(self, t: float) -> None:
        if self._seg is not None or self._state in ("Alarm", "Hold", "Home"):
            return
        if not self._planner:
            self._state = "Idle"
            return
        block = self._planner.popleft()
        start = self._pos.copy()
        if block.kind == "dwell":
            prof = Profile(0.0, 0.0, 0.0, 1.0, 0.0, block.dwell_s, 0.0)
            seg = Segment(next(self._seg_ids), "dwell", t, start, np.zeros(self._n), prof,
                           np.zeros(self._n), block)
        else:
            delta = block.target - start
            prof = move_profile(delta, block.feed, self._rate, self._accel)
            loss = np.zeros(self._n)
            lost = self._faults.lost_steps_mm
            if lost > 0 and prof.length > 0:
                loss = -min(lost, prof.length) * delta / prof.length
            if prof.length > 0:  # backlash: the lag is taken at the move's start (a stop keeps it)
                play = take_up_play(start, self._play, block.target,
                                    backlash_of(self._faults, self.axes))
                self._offset, self._play = self._offset + (play - self._play), play
            sigma = self._faults.repeatability_mm
            if sigma > 0 and prof.length > 0:
                jitter = self._jitter.copy()  # (linear axes; one that did not move keeps its)
                jitter[:2] = np.where(delta[:2] != 0, self._rng.normal(0.0, sigma, 2), jitter[:2])
                loss = loss + jitter - self._jitter  # replaces the last move's error
                self._jitter = jitter
            seg = Segment(next(self._seg_ids), "move", t, start, delta, prof, loss, block)
        self._seg = seg
        self._state = "Run"
        if seg.kind != "dwell":  # (a dwell, G4 P0 the driver's sync, does not stop ringing)
            self._settle = None
        self._at(seg.t_end, lambda te, sid=seg.id: self._end_segment(te, sid))
        if seg.kind == "move" and prof.duration > 0:
            self._schedule_move_faults(seg)
        if seg.kind == "move" and self.motion_listeners:
            a, b = seg.start + self._offset, seg.start + seg.delta + self._offset + seg.loss
            for fn in list(self.motion_listeners):
                fn(dict(zip(self.axes, a.tolist(), strict=True)),
                   dict(zip(self.axes, b.tolist(), strict=True)))

    def _schedule_move_faults(self, seg: Segment) -> None:
        f = self._faults
        tf = seg.t_start + f.mid_move_fraction * seg.profile.duration

        def guard(fn: Callable[[float], None]) -> Callable[[float], None]:
            def run(t: float) -> None:
                if self._seg is not None and self._seg.id == seg.id:
                    fn(t)
            return run

        if f.alarm_mid_move is not None:
            code = f.alarm_mid_move
            self._at(tf, guard(lambda t: self._alarm(t, code)))
        if f.disconnect_mid_move:
            self._at(tf, guard(self._link_down))
        if f.reset_mid_move:
            self._at(tf, guard(self._power_glitch))
        if self.hard_limits:
            true0 = seg.start + self._offset
            true1 = true0 + seg.delta + seg.loss
            lo = self._lo - self.hard_limit_margin_mm
            hi = self._hi + self.hard_limit_margin_mm
            hit = first_exit(true0, true1, lo, hi)
            if hit is not None:
                th = seg.t_start + seg.profile.time_at_distance(hit * seg.profile.length)
                self._at(th, guard(lambda t: self._alarm(t, 1)))

    def _end_segment(self, t: float, sid: int) -> None:
        seg = self._seg
        if seg is None or seg.id != sid:
            return
        if seg.kind != "dwell":
            self._motion_time += seg.profile.duration
        self._pos = seg.start + seg.delta
        self._offset = self._offset + seg.loss
        self._seg = None
        if seg.kind == "hold":
            self._hold = 0
            if self._resume_after_hold:
                self._resume_after_hold = False
                self._hold = None
                self._state = "Idle"
                self._start_next(t)
            return
        if seg.kind == "home":
            self._pos = self._home.copy()
            self._offset = np.zeros(self._n)
            self._jitter = np.zeros(self._n)
            self._play = np.zeros(self._n)  # (the switches define the position)
            self._plan_pos = self._pos.copy()
            self._state = "Idle"
            self._alarm_code = None
            if self._startup_after_homing:
                self._run_startup_blocks(t)  # GRBL runs them after homing, before the ok
            self._ok(t)
            self._process_pending(t)
            return
        if seg.kind == "move" and seg.profile.length > 0:
            self._settle = (t, seg.delta / seg.profile.length)
        if seg.kind == "dwell" and self._syncing:
            self._syncing = False
            self._ok(t)  # G4: the ok comes after the motion before it and the dwell
        self._state = "Idle"
        self._start_next(t)
        self._process_pending(t)

    def _process_pending(self, t: float) -> None:
        while self._pending:
            if self._state == "Home" or self._syncing:
                return  # $H and G4 block the parser until homing / motion and dwell end
            if len(self._planner) >= self.planner_blocks:
                return  # the ok waits for a free planner block
            line = self._pending.popleft()
            self._exec_line(t, line)


    def _start_homing(self, t: float) -> None:
        true = self._true(t)
        dist = float(np.max(np.abs(true - self._home))) if self._n else 0.0
        seek, feed = self.homing_rate_mm_min / 60.0, self.homing_feed_mm_min / 60.0
        pulloff = self.homing_pulloff_mm
        # seek, pull-off, locate at the feed rate, pull-off; a debounce delay after each
        dur = ((dist + 2.0 * pulloff) / seek + pulloff / feed
               + 4.0 * self.homing_debounce_ms / 1000.0 + self.homing_overhead_s)
        if self._faults.homing_stalls:
            dur = math.inf  # the firmware hangs in the cycle: no ok, no alarm
        prof = Profile(0.0, 0.0, 0.0, 1.0, 0.0, dur, 0.0)
        self._freeze(t)
        seg = Segment(next(self._seg_ids), "home", t, self._pos.copy(),
                       self._home - self._pos, prof, (self._home - self._pos) * 0.0, None)
        # homing moves the true stage to the switches: reported and true both end at home
        seg.loss = -self._offset
        self._seg = seg
        self._state = "Home"
        self._settle = None
        if math.isfinite(seg.t_end):
            self._at(seg.t_end, lambda te, sid=seg.id: self._end_segment(te, sid))
