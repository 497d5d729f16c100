"""``calib cell --dry-run``: every command the run would send, in order, checked, sent nowhere.

The run's own code walks the plan (:class:`calib.pnp.head.CellHead`: the moves of every
step, the picks and places, the way the nozzle goes down and up) over a :class:`DryStage`:
the configured driver (:func:`drivers.open_stage`'s class, constructed with the
configuration's limits, head and actuators but never opened) plans each move with its own
``plan_lines`` — the lines ``move_to`` would send, checked exactly as ``move_to`` checks
them: the limits, the Safe Z rule (:mod:`drivers.safez`), the low zone, each move's
predicted duration — and renders each actuator's templates; the lines are collected, and
the cameras' captures listed where they happen. The first line a check refuses ends the
dry run (:class:`DryRunViolation`, exit status 2, naming the point, its step and the
rule). The driver's waits and queries (``M400``, ``M114``, status polls) are not listed.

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


class DryStage:
    """A stage that plans and logs: every move through the driver's ``plan_lines`` (the
    lines ``move_to`` would send, checked as it checks them), every actuator through its
    templates; nothing is sent. What :class:`calib.pnp.head.CellHead` needs of a stage."""

    def __init__(self, driver: Any, start: dict[str, float], log: Callable[[str], None]) -> None:
        self.driver, self.axes, self.log = driver, dict(start), log
        self.head, self.limits = driver.head, driver.limits
        self.actuators = driver.actuators

    @property
    def nozzle(self) -> Any:
        return self.driver.nozzle

    def select_nozzle(self, name: str) -> Any:
        return self.driver.select_nozzle(name)

    def position(self) -> Any:
        from drivers.position import Position

        a, nz = self.axes, self.driver.nozzle
        rot = (nz.rotation_axis if nz is not None and nz.rotation_axis
               else self.driver.theta_axis) if self.limits.theta is not None else None
        return Position(a["X"], a["Y"], a.get(rot) if rot else None,
                        None if nz is None else nz.z_of(a[nz.z_axis]),
                        tuple(sorted(a.items())))

    def move_to(self, x: float, y: float, theta: float | None = None, *,
                z: float | None = None, feed: float | None = None, low: bool = False,
                wait: bool = True) -> Any:
        for _kind, line, target in self.driver.plan_lines(self.axes, x, y, theta, z=z,
                                                          feed=feed, low=low):
            self.log(line)
            self.axes = dict(target)
        return self.position()

    def move_z(self, z: float) -> Any:
        return self.move_to(self.axes["X"], self.axes["Y"], z=z)

    def rise_to_safe_z(self, *, force: bool = False) -> Any:
        here = self.position()
        if here.z is not None and here.z < self.head.safe_z:
            return self.move_z(self.head.safe_z)
        return here

    def actuate(self, name: str, state: Any = True) -> None:
        for line in self.actuators[name].lines(state):
            self.log(line)

    def read_sensor(self, name: str) -> Any:
        from drivers.actuators import Reading

        for line in self.actuators[name].sense.read:
            self.log(line)
        return Reading(float("nan"), True, "(dry run: taken as holding)")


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
    if driver.head is not None and driver.nozzle.name != cfg.nozzle.name:
        driver.select_nozzle(cfg.nozzle.name)
    low_z = None if lim.z is None else lim.z[0]
    stage = DryStage(driver, driver.axes_at(lim.x[0], lim.y[0], 0.0 if lim.theta else None,
                                            low_z), log)
    start = stage.position()
    out.start = (f"assumed start: x {start.x:g}, y {start.y:g}"
                 + ("" if start.z is None else f", the nozzle at its lowest (z {start.z:g})")
                 + ": the run reads where the stage is and plans the same rise from there")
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
        from calib.pnp.viewcheck import view_point

        where[0] = "view check"  # (calib.pnp.viewcheck: both views before the first point)
        head.move(view_point(cfg))
        log("capture head ×1, bottom ×1 (the views checked before the first point)")
        for p in plan:
            where[0] = f"p{p.index} {p.kind}"
            head.move(p)
            cam = STEPS[p.kind]
            if p.kind in ("pick", "zpick"):  # (zpick, zplace: the spacer's, calib.pnp.spacer)
                head.slide_seen = seen if head.stage.actuators["vacuum"].sense is None \
                    else None
                head.pick(p, nominal_offset=nominal, mark_xy=_mark_before(cfg, plan, p))
                _check_search(cfg, stage, p, nominal, offset_candidates, out)
            elif p.kind in ("place", "zplace"):
                head.place(p)
            else:
                k = (cfg.head_camera if cam == "head" else cfg.bottom_camera).frames_per_point
                log(f"capture {cam} ×{k}")
        where[0] = "end"
        head.finish()
    except (LimitError, StageConfigError) as exc:
        raise DryRunViolation(f"dry run: {where[0]}: {exc}") from None
    return out


def _mark_before(cfg: Any, plan: Any, p: Any) -> np.ndarray:
    """Where the head camera sees the slide's mark before the pick at ``p`` (nominal): its
    park place, where ``place`` put it, or on the spacer."""
    from calib.pnp.plan import look_centre

    if p.kind == "pick":
        return np.asarray(cfg.slide.park_xy, float)
    first = next(q for q in plan if q.kind == "zpick")
    return look_centre(cfg) if p.index == first.index else np.asarray(cfg.spacer.xy, float)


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
