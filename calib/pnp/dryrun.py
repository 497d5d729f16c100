"""``calib cell --dry-run``: every command the run would send, in order, checked, sent nowhere.

The run's own code walks the plan (:class:`calib.pnp.head.CellHead`: the moves of every
step, the picks and places, the way the nozzle goes down and up) over the configured
driver (:func:`drivers.open_stage`'s class, constructed with the configuration's limits,
head and actuators but never opened): its :meth:`move_to`, ``move_z``, ``rise_to_safe_z``
and ``actuate`` plan and check each line exactly as in a run — the limits, the Safe Z rule
(:mod:`drivers.safez`), the low zone, each move's predicted duration — and the lines they
would write to the port are collected instead (:func:`_recording`). The cameras' captures
are listed where they happen. The first line a check refuses ends the dry run
(:class:`DryRunViolation`, exit status 2, naming the point, its step and the rule).

Positions are the plan's: a run moves the pick, place and look to where it measured the
slide and the nozzle offset (:mod:`calib.pnp.targets`), by at most a few mm; a pick that
does not hold searches offsets up to ``nozzle.offset_search_mm`` away (every candidate's
position is checked against the limits here too).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.errors import CalibError

__all__ = ["DryRun", "DryRunViolation", "dry_run", "print_dry_run"]


class DryRunViolation(CalibError):
    """A command of the run breaks a limit or the Safe Z rule (the message names it)."""


@dataclass
class DryRun:
    """What a dry run found.

    Attributes
    ----------
    lines : list of (str, str)
        ``(where, text)`` in order: the point (``"p16 pick"``) and the line the controller
        would receive, or a capture (``"capture head ×2"``, not sent).
    start : str
        The assumed start (the run reads the real one).
    notes : list of str
    """

    lines: list[tuple[str, str]] = field(default_factory=list)
    start: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def commands(self) -> list[str]:
        """Only the lines sent to the controller."""
        return [t for _, t in self.lines if not t.startswith(("capture ", "read ", "home "))]


def _driver(cfg: Any) -> Any:
    """The configured stage driver, constructed (checked) but not opened."""
    from calib.rig import stage_limits

    if cfg.stage.driver == "grbl":
        from drivers.grbl import GrblStage as cls
    else:
        from drivers.gcode import GcodeStage as cls
    opts: dict[str, Any] = {"limits": stage_limits(cfg), "baudrate": cfg.stage.baud,
                            "settle_s": 0.0, "feed": cfg.stage.feed_mm_min,
                            "command_timeout_s": cfg.stage.timeout_s}
    opts.update(cfg.driver_options(1.0))
    return cls(cfg.stage.port, **opts)


def _recording(driver: Any, start: Any, log: Callable[[str], None]) -> Any:
    """``driver`` with its port replaced by ``log``: every line it would send is logged,
    every wait returns the target (the driver's planning and checks run unchanged)."""
    driver._commanded = start
    driver._require_ready = lambda: None
    driver._require_open = lambda: None
    driver._queue_move = lambda line, s, t, f: None
    driver._abort = lambda exc: None

    def command(line: str, timeout: float | None = None) -> list[Any]:
        log(line)
        return []

    driver._command = command
    driver._wait_complete = lambda timeout=None: driver._commanded
    driver.position = lambda: driver._commanded
    driver.wait_until_complete = lambda timeout=None: driver._commanded
    driver.time_scale = 0.0  # (no dwell waits)
    return driver


def dry_run(cfg: Any) -> DryRun:
    """Walk the whole run without a port (see the module).

    Raises
    ------
    DryRunViolation
        The first line a limit or the Safe Z rule refuses.
    """
    from calib.pnp.head import CellHead, offset_candidates
    from calib.pnp.plan import STEPS, plan_cell
    from drivers.errors import LimitError, StageConfigError

    out = DryRun()
    where = ["start"]

    def log(line: str) -> None:
        out.lines.append((where[0], line))

    try:
        driver = _driver(cfg)
    except StageConfigError as exc:
        raise DryRunViolation(f"dry run: the stage driver refuses the configuration: {exc}") \
            from None
    lim = cfg.stage.limits
    axes: dict[str, float] = {"X": lim.x[0], "Y": lim.y[0]}
    for letter in driver.axis_letters[2:]:
        on = driver.head.on_axis(letter) if driver.head is not None else ()
        axes[letter] = on[0].axis_of(lim.z[0]) if on else 0.0
    start = driver._axes_to_position(axes)
    out.start = (f"assumed start: x {start.x:g}, y {start.y:g}"
                 + ("" if start.z is None else f", the nozzle at its lowest (z {start.z:g})")
                 + ": the run reads where the stage is and plans the same rise from there")
    stage = _recording(driver, start, log)

    def read_sensor(name: str) -> Any:
        from drivers.actuators import Reading

        for line in stage.actuators[name].sense.read:
            log(line)
        return Reading(float("nan"), True, "(dry run: taken as holding)")

    stage.read_sensor = read_sensor
    nominal = np.asarray(cfg.nozzle.nominal_offset_mm, float)

    def seen(xy: Any) -> bool:
        from calib.plan import PlannedPoint

        head.move(PlannedPoint(-1, "look", float(xy[0]), float(xy[1]), 0.0))
        log("capture head ×1 (is the slide still where it lay?)")
        return False  # (taken as picked)

    head = CellHead(cfg, stage, slide_seen=None)
    plan = plan_cell(cfg)
    if cfg.stage.home:
        out.lines.append(("start", "home (the controller's homing cycle; the run then reads "
                                   "the position)"))
    try:
        for p in plan:
            where[0] = f"p{p.index} {p.kind}"
            head.move(p)
            cam = STEPS[p.kind]
            if p.kind == "pick":
                head.slide_seen = seen if head.stage.actuators["vacuum"].sense is None \
                    else None
                head.pick(p, nominal_offset=nominal,
                          mark_xy=np.asarray(cfg.slide.park_xy, float))
                _check_search(cfg, stage, p, nominal, offset_candidates, out)
            elif p.kind == "place":
                head.place(p)
            else:
                k = (cfg.head_camera if cam == "head" else cfg.bottom_camera).frames_per_point
                log(f"capture {cam} ×{k}")
        where[0] = "end"
        head.finish()
    except (LimitError, StageConfigError) as exc:
        raise DryRunViolation(f"dry run: {where[0]}: {exc}") from None
    return out


def _check_search(cfg: Any, stage: Any, p: Any, nominal: np.ndarray, candidates: Any,
                  out: DryRun) -> None:
    """Every head position an offset search could pick at lies inside the limits."""
    from drivers.errors import LimitError

    grip = np.array([p.x, p.y]) + nominal
    cands = candidates(nominal, cfg.nozzle.offset_search_mm, cfg.slide.grip_radius_mm)
    for a in cands[1:]:
        s = grip - a
        try:
            stage.limits.check_move(float(s[0]), float(s[1]), p.theta)
        except LimitError as exc:
            raise LimitError(f"the offset search's pick at nozzle offset "
                             f"{[round(float(v), 3) for v in a]} (head ({s[0]:.3f}, "
                             f"{s[1]:.3f})): {exc}") from None
    if len(cands) > 1:
        out.notes.append(f"if the slide is not held at the nominal offset, the pick tries up "
                         f"to {len(cands) - 1} more offsets within "
                         f"{cfg.nozzle.offset_search_mm:g} mm (every position checked)")


def print_dry_run(result: DryRun, file: Any = None) -> None:
    """The dry run as the operator reads it: the commands, numbered, by point."""
    import sys

    f = file or sys.stdout
    print(f"calib cell --dry-run: {result.start}", file=f)
    last = None
    n = 0
    for where, text in result.lines:
        sent = not text.startswith(("capture ", "read ", "home "))
        n += sent
        label = where if where != last else ""
        last = where
        print(f"{(str(n) if sent else ''):>5}  {label:<12s} {text}", file=f)
    for note in result.notes:
        print(f"note: {note}", file=f)
    print(f"{len(result.commands)} commands, every one inside the limits and the Safe Z rule",
          file=f)
