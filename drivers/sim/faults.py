"""Fault-injection settings of the simulated controller."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from drivers.errors import StageConfigError

__all__ = ["Faults"]


@dataclass
class Faults:
    """What goes wrong in the simulated controller; every field can be changed at run time.

    All durations are simulated seconds (wall seconds = simulated x ``time_scale``).

    Attributes
    ----------
    seed : int
        Seed of the random generator behind the rate-based faults.
    drop_byte_rate, garble_byte_rate : float
        Probability that an output byte is lost / replaced by a random byte.
    corrupt : str
        Which output the two rates above apply to: ``"all"``, ``"status"`` (status
        reports only) or ``"replies"`` (``ok`` / ``error:N`` only).
    input_drop_rate, input_garble_rate : float
        Probability that a line from the host is lost on its way to the controller (it never
        arrives) / arrives with one character replaced by another printable one (line noise,
        a flaky USB cable): the controller acts on what it received, as firmware without
        checksums would.
    ok_delay_s : float
        Extra delay before every ``ok``.
    missing_ok_rate : float
        Probability that an ``ok`` is never sent (the command is executed anyway).
    mid_move_fraction : float
        Where in a G0/G1 move (fraction of its duration, 0..1) the mid-move faults strike.
    alarm_mid_move : int or None
        Raise ``ALARM:<code>`` mid-move (1 = hard limit); motion halts, position is lost.
    disconnect_mid_move : bool
        The link goes down mid-move (the port raises on read/write; a pty is closed).
    reset_mid_move : bool
        Spontaneous reset mid-move (brown-out): a new banner, position lost.
    lost_steps_mm : float
        Each G0/G1 move falls this much short of its target along its direction, while
        status reports show the commanded position (only vision can see it).
    repeatability_mm : float
        Positioning repeatability of a healthy stage: each G0/G1 move ends a Gaussian
        error of this 1σ (per linear axis, mm) away from its target, fresh for every
        move of that axis and not accumulating (an axis that does not move, as X and Y
        while only θ or Z moves, keeps its error: its motor holds), while reports show the
        commanded position. Not a fault: the noise floor that makes a simulated
        calibration realistic.
    backlash_x_mm, backlash_y_mm, backlash_theta_deg : float
        Backlash (the total play) of the X and Y axes (mm) and of every rotary axis
        (A, B, C; degrees): the true position lags the commanded one by up to the play,
        taken up when the axis reverses (a belt-driven gantry: 0.02-0.05 mm): after a
        move that ends in the + direction the stage sits ``b / 2`` short of its target,
        after a - move ``b / 2`` beyond it, and a move shorter than ``b`` against the last
        direction moves it less than commanded; reports show the commanded position (as
        real firmware does: only vision can see it). On top of the repeatability.
    settle_tau_s, settle_amplitude_mm, settle_frequency_hz : float
        Slow settling: after each move the stage rings as
        ``A exp(-t/tau) cos(2 pi f t)`` along the move direction.
    settle_reported : bool
        Whether status reports show the ringing (a servo with encoders) or only the
        true position has it (open-loop steppers: reports show the target).
    report_target_early : bool
        During a G0/G1 move, status reports show its target while the state is still
        ``Run`` (firmware reporting the planned position): only the state tells that the
        move is not complete.
    homing_stalls : bool
        A homing cycle (``$H``) never ends: no ``ok``, no alarm, the state stays ``Home``
        (firmware hung in the cycle); only a reset ends it (``ALARM:6``).
    """

    seed: int = 0
    drop_byte_rate: float = 0.0
    garble_byte_rate: float = 0.0
    corrupt: str = "all"
    input_drop_rate: float = 0.0
    input_garble_rate: float = 0.0
    ok_delay_s: float = 0.0
    missing_ok_rate: float = 0.0
    mid_move_fraction: float = 0.5
    alarm_mid_move: int | None = None
    disconnect_mid_move: bool = False
    reset_mid_move: bool = False
    lost_steps_mm: float = 0.0
    repeatability_mm: float = 0.0
    backlash_x_mm: float = 0.0
    backlash_y_mm: float = 0.0
    backlash_theta_deg: float = 0.0
    settle_tau_s: float = 0.0
    settle_amplitude_mm: float = 0.0
    settle_frequency_hz: float = 8.0
    settle_reported: bool = True
    report_target_early: bool = False
    homing_stalls: bool = False

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`StageConfigError` naming the first invalid field."""
        for name in ("drop_byte_rate", "garble_byte_rate", "missing_ok_rate",
                     "mid_move_fraction", "input_drop_rate", "input_garble_rate"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v <= 1.0):
                raise StageConfigError(f"faults.{name} must be in [0, 1], got {v!r}")
        for name in ("ok_delay_s", "lost_steps_mm", "repeatability_mm", "backlash_x_mm",
                     "backlash_y_mm", "backlash_theta_deg", "settle_tau_s",
                     "settle_amplitude_mm", "settle_frequency_hz"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise StageConfigError(f"faults.{name} must be a finite number >= 0, got {v!r}")
        if self.corrupt not in ("all", "status", "replies"):
            raise StageConfigError(
                f"faults.corrupt must be 'all', 'status' or 'replies', got {self.corrupt!r}"
            )
        if self.alarm_mid_move is not None and not (
            isinstance(self.alarm_mid_move, int) and self.alarm_mid_move > 0
        ):
            raise StageConfigError(
                f"faults.alarm_mid_move must be None or a positive alarm code, "
                f"got {self.alarm_mid_move!r}"
            )

    def set(self, **changes: Any) -> Faults:
        """Change fields in place (validated); returns ``self``."""
        names = {f.name for f in dataclasses.fields(self)}
        for k in changes:
            if k not in names:
                raise StageConfigError(f"faults: unknown field {k!r}; known: {sorted(names)}")
        old = dataclasses.asdict(self)
        for k, v in changes.items():
            setattr(self, k, v)
        try:
            self.validate()
        except StageConfigError:
            for k, v in old.items():
                setattr(self, k, v)
            raise
        return self

    def clear(self) -> Faults:
        """Switch every fault off (keeps the seed); returns ``self``."""
        seed = self.seed
        for f in dataclasses.fields(self):
            setattr(self, f.name, f.default)
        self.seed = seed
        return self
