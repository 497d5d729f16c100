"""``calib cell``: every step of a cell calibration in one crash-safe, resumable recording.

The procedure runs on the acquisition engine (:mod:`calib.acquire`), like ``calib
session``: :func:`cell_procedure` says which step each kind of point of the plan takes —
``down`` and ``look`` measure the slide's mark with the head camera, ``up``, ``theta``
and ``slip`` with the bottom camera (its image flipped), ``tip`` the bare nozzle tip with
the bottom camera; ``pick`` and ``place`` are actions — and every step is gated: a point
is committed and checked before the head moves on. Where the nozzle goes and how high is
the head's (:mod:`calib.pnp.head`: the Safe Z rule, the pick with its offset search and its
proof, the slide's state for every way out and for ``--resume``); where the pick, place
and look really go, from what was measured, is :mod:`calib.pnp.targets`'.

The folder is a :mod:`calib.recording` session folder (``session.json`` with
``procedure = "calib cell"`` and the plan of :func:`calib.pnp.plan.plan_cell`,
``config.toml``, ``images/``, ``points/``, ``poses.csv``); every point is committed as
it is taken (an action such as ``pick`` is a point without frames). A step that must
see its mark and does not (the slide was not picked, the placed slide is out of the
head camera's view, no nozzle tip) stops the run with an error naming the step and
what to check, after committing the point: nothing recorded is lost, and
``--resume`` retakes that point (the failed record and its images move to
``points/failed/`` and ``images/failed/``) and continues. A simulated cell keeps its
world (what lies where, what the nozzle holds) in ``sim_world.json``, so a resumed
simulation continues from the same physical state, as a real cell would.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from calib.acquire import Action, Measure, PointEvent, Procedure, acquire
from calib.errors import CalibError, ConfigError, RecordingError
from calib.observe import reason_text
from calib.plan import PlannedPoint
from calib.pnp.plan import STEPS, plan_cell
from calib.pnp.records import CellStepError, observations_from
from calib.recording import PointRecord, Recording, atomic_write_json

__all__ = ["CellStepError", "CellRunResult", "PointDone", "run_cell", "observations_from",
           "cell_procedure"]

#: Steps whose every point must see its mark (a miss stops the run).
_MUST_SEE = ("theta", "slip", "look", "tip")


_HINTS = {
    "down": "the slide lies at slide.park_xy, the head camera's light and focus",
    "up": "the nozzle picked the slide (slide.park_xy + slide.grip_mm against "
          "nozzle.nominal_offset_mm; the vacuum), and bottom_camera.head_xy",
    "theta": "the slide is still on the nozzle (vacuum), and that the mark's circle "
             "(slide.grip_mm from the axis) fits the bottom camera's view: the θ axis is "
             "where bottom_camera.head_xy + nozzle.nominal_offset_mm put it only if both "
             "are right to a few mm",
    "slip": "the vacuum and the nozzle tip: the slide moved on the nozzle",
    "upz": "steps.up_second_z: the slide on the nozzle at the second height is in the bottom "
           "camera's view and depth of field",
    "look": "nozzle.nominal_offset_mm: the head camera cannot see the placed slide where the "
            "nominal offset puts it (the true offset may be larger than about half the "
            "head camera's field), or the slide was not put down",
    "downz": "that the slide lies on the spacer (spacer.xy, spacer.thickness_mm: the nozzle "
             "puts it there) in the head camera's view and depth of field",
    "tip": "the nozzle tip is visible from below (lit background, nothing carried) and "
           "steps.tip_diameter_mm",
}


#: What a hook sees after each committed point (tests inject faults here).
PointDone = PointEvent


@dataclass
class CellRunResult:
    folder: Path
    solution: Any
    calibration_path: Path
    data: dict[str, Any]


def new_cell_folder(cfg: Any) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    return Path(cfg.output.folder) / f"{cfg.cell.name}-{stamp}"


def _meta(cfg: Any) -> dict[str, Any]:
    return {"procedure": "calib cell",
            "cell": {"name": cfg.cell.name, "config_sha256": cfg.sha256,
                     "config_file": str(cfg.path) if cfg.path else None},
            "mark": {"family": cfg.slide.family, "id": cfg.slide.id,
                     "size_mm": cfg.slide.size_mm}}


def _failed_points(recording: Recording) -> list[int]:
    f = recording.folder / "failed_points.json"
    if not f.exists():
        return []
    try:
        return [int(i) for i in json.loads(f.read_text(encoding="utf-8"))]
    except (ValueError, TypeError, OSError) as exc:
        raise RecordingError(f"{f}: unreadable ({exc})") from None


def _retire_failed(recording: Recording) -> list[int]:
    """Move the records (and images) of failed points aside so that they are retaken."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S")
    out = []
    for idx in _failed_points(recording):
        r = recording.records.pop(idx, None)
        if r is None:
            continue
        (recording.points_dir / "failed").mkdir(exist_ok=True)
        (recording.images_dir / "failed").mkdir(exist_ok=True)
        src = recording.points_dir / f"p{idx:04d}.json"
        if src.exists():
            src.replace(recording.points_dir / "failed" / f"p{idx:04d}-{stamp}.json")
        for f in r.frames:
            p = recording.folder / f.image
            if p.exists():
                p.replace(recording.images_dir / "failed" / f"{stamp}-{p.name}")
        out.append(idx)
    (recording.folder / "failed_points.json").unlink(missing_ok=True)
    return out


def _flag_failed(recording: Recording, idx: int) -> None:
    atomic_write_json(recording.folder / "failed_points.json",
                      sorted({*_failed_points(recording), idx}))


class _Running:
    """The running similarity fit of a camera step (for the live view)."""

    def __init__(self) -> None:
        self.pts: dict[str, tuple[list[Any], list[Any]]] = {}

    def add(self, r: PointRecord) -> tuple[float | None, float | None]:
        from calib.fit import fit

        if r.kind not in ("down", "up") or not r.ok:
            return None, None
        uv, xy = self.pts.setdefault(r.kind, ([], []))
        s = np.array([r.readback["x"], r.readback["y"]], float)
        uv.append(np.asarray(r.center, float))
        xy.append(-s if r.kind == "down" else s)
        if len(uv) < 5:
            return None, None
        try:
            res = fit(np.array(uv), np.array(xy), "similarity", ransac=0.05)
        except CalibError:
            return None, None
        out = float(res.residual_norms[-1]) if not res.inliers[-1] else None
        return float(res.rms), out


def _slip_check(recording: Recording, r: PointRecord, cfg: Any) -> float | None:
    """Shift of the slide on the nozzle: the slip point against the first ``up`` point."""
    from calib.fit import fit

    ups = [x for x in sorted(recording.records.values(), key=lambda x: x.index)
           if x.kind == "up" and x.ok]
    if len(ups) < 3 or not r.ok:
        return None
    ref = next((x for x in ups if abs(x.commanded["x"] - r.commanded["x"]) < 1e-9
                and abs(x.commanded["y"] - r.commanded["y"]) < 1e-9), None)
    if ref is None:
        return None
    res = fit(np.array([x.center for x in ups]),
              np.array([[x.readback["x"], x.readback["y"]] for x in ups]), "similarity")
    t = res.transform
    d = (t.apply(np.asarray(r.center)) - np.array([r.readback["x"], r.readback["y"]])) - (
        t.apply(np.asarray(ref.center)) - np.array([ref.readback["x"], ref.readback["y"]]))
    return float(np.linalg.norm(d))


class _CellRun:
    """The state a cell run keeps while its rig is open: the head (made once the stage is
    open), where the steps go, and whether the next bottom-camera point must prove the
    slide is on the nozzle."""

    def __init__(self, cfg: Any, recording: Recording, head_measure: Measure,
                 view: Any = None) -> None:
        from calib.pnp.targets import CellTargets

        self.cfg, self.recording, self.view = cfg, recording, view
        self.targets = CellTargets(cfg, recording)
        self.head_measure = head_measure
        self.head: Any = None
        self.rig: Any = None
        self.proof_due = False
        self.sight: set[str] = set()  # (the steps that settle by sight)

    def prepare(self, rig: Any, recording: Recording) -> dict[str, float]:
        from calib.pnp.head import STATE_NAME, CellHead

        self.rig = rig
        world = rig.world if rig.controller is None else None  # a rehearsal's world
        self.head = CellHead(self.cfg, rig.stage, state_path=recording.folder / STATE_NAME,
                             world=world, slide_seen=self.slide_seen)
        done = self.head.recover()
        self.proof_due = self.head.state.where == "nozzle"
        if not recording.records and self.head.state.where == "bed":
            from calib.pnp.viewcheck import check_views  # a new run: both views first

            check_views(self.cfg, rig, self.head, self.head_measure, recording)
        if done and self.view is not None and self.view.console is not None:
            self.view.console.print(f"[yellow]resume:[/] {done}")
        return {}

    def slide_seen(self, head_xy: Any) -> bool:
        """The head camera, over ``head_xy``, sees the slide's mark."""
        last = self.head.last
        theta = 0.0 if last is None or last.theta is None else last.theta
        self.head.move(PlannedPoint(-1, "look", float(head_xy[0]), float(head_xy[1]), theta))
        m = self.head_measure
        images = self.rig.cameras[m.camera].capture(1, tag=None)
        return m.detect(images, ["(pick check)"]).center is not None

    def move(self, rig: Any, p: PlannedPoint) -> Any:
        # (one-sided: calib.pnp.motion; a step settled by sight skips the fixed settle)
        return self.head.move(p, settle=p.kind not in self.sight)

    def pick(self, rig: Any, p: PlannedPoint) -> Any:
        got = self.head.pick(p, nominal_offset=self.targets.nominal_offset(),
                             mark_xy=self.targets.mark())
        self.proof_due = True
        return got

    def place(self, rig: Any, p: PlannedPoint) -> Any:
        return self.head.place(p)

    def zpick(self, rig: Any, p: PlannedPoint) -> Any:
        """Pick the slide for (or from) the spacer, where it was put down (calib.pnp.spacer)."""
        from calib.pnp.spacer import spacer_mark_xy

        rec = self.targets._pick()
        found = None if rec is None else (rec.extra or {}).get("offset_mm")
        offset = self.targets.nominal_offset() if found is None else np.asarray(found, float)
        return self.head.pick(p, nominal_offset=offset,
                              mark_xy=spacer_mark_xy(self.recording, p))

    def check(self, r: PointRecord) -> None:
        from calib.pnp.head import PickError

        if self.proof_due and r.kind in ("up", "theta", "slip"):
            self.proof_due = False
            if not r.ok:
                _flag_failed(self.recording, r.index)
                hint = _flip_hint([r])
                if hint is not None:  # the slide is there: the camera's image is mirrored
                    raise CellStepError(
                        f"step {r.kind!r} (point {r.index}): the bottom camera sees the "
                        f"slide, but {hint}; then continue with --resume (the slide is on "
                        "the nozzle, the vacuum on)")
                raise PickError(
                    f"step {r.kind!r} (point {r.index}): the bottom camera does not see the "
                    "slide on the nozzle: it was not picked, or fell during the carry (the "
                    "vacuum is on). If it is on the nozzle, check the bottom camera's light "
                    "and bottom_camera.head_xy, then continue with --resume; if it is not, "
                    "put it back at slide.park_xy and start a new run")
        _check_point(self.cfg, self.recording, r)

    def way_out(self, rig: Any, exc: BaseException) -> str | None:
        return None if self.head is None else self.head.way_out(exc)

    def finish(self, rig: Any) -> None:
        self.head.finish()


def cell_procedure(cfg: Any, recording: Recording, view: Any = None) -> Procedure:
    """The steps of ``calib cell`` on the acquisition engine (see the module)."""
    from calib.pnp.config import camera_lens
    from calib.pnp.motion import sight_settle
    from calib.pnp.observe import MarkFrames, TipFrames, settings_for

    hk, bk = cfg.head_camera.frames_per_point, cfg.bottom_camera.frames_per_point
    head = Measure("head", MarkFrames(settings_for(cfg), flip=cfg.head_camera.flip,
                                      lens=camera_lens(cfg, "head"),
                                      flip_key="head_camera.flip"), hk, gate=True,
                   settle=sight_settle(cfg, "head"))
    bottom = Measure("bottom", MarkFrames(settings_for(cfg), flip=cfg.bottom_camera.flip,
                                          lens=camera_lens(cfg, "bottom"),
                                          flip_key="bottom_camera.flip"), bk, gate=True,
                     settle=sight_settle(cfg, "bottom"))
    tip = Measure("bottom", TipFrames(_tip_px(cfg, recording), camera_lens(cfg, "bottom")), bk,
                  gate=True)
    run = _CellRun(cfg, recording, head, view)
    steps: dict[str, Measure | Action] = {
        "down": head, "backlash": head, "pick": Action(run.pick), "up": bottom,
        "upz": bottom, "theta": bottom, "backlash_theta": bottom, "slip": bottom,
        "place": Action(run.place), "look": head, "tip": tip,
        "zpick": Action(run.zpick), "zplace": Action(run.place), "downz": head}
    run.sight = {k for k, m in steps.items() if isinstance(m, Measure) and m.settle}
    assert set(steps) == set(STEPS)
    running = _Running()
    for r in sorted(recording.records.values(), key=lambda r: r.index):
        running.add(r)
    return Procedure("calib cell", steps, run.move, home=cfg.stage.home, running=running,
                     check=run.check, prepare=run.prepare, way_out=run.way_out,
                     target=run.targets, finish=run.finish)


def _tip_px(cfg: Any, recording: Recording) -> float | Callable[[], float]:
    """The nozzle tip's diameter in the bottom image, px: from the simulator's truth, or
    for real cameras from the bottom camera's scale the ``up`` step measured."""
    if cfg.bottom_camera.source == "sim" and cfg.sim is not None:
        return cfg.steps.tip_diameter_mm / float(cfg.sim.bottom_camera.scale)

    def measured() -> float:
        from calib.fit import fit

        ups = [r for r in recording.records.values() if r.kind == "up" and r.ok]
        if len(ups) < 3:
            raise CellStepError("step 'tip': the bottom camera's scale is not measured yet "
                                "(fewer than 3 'up' points): resume the run from 'up'")
        res = fit(np.array([r.center for r in ups], float),
                  np.array([[r.readback["x"], r.readback["y"]] for r in ups], float),
                  "similarity", mirror="auto")
        return cfg.steps.tip_diameter_mm / float(res.transform.scale)

    return measured


def _check_point(cfg: Any, recording: Recording, r: PointRecord) -> None:
    """Raise a :class:`CellStepError` when the point shows that its step failed."""
    if r.kind in _MUST_SEE and not r.ok:
        errs = "; ".join(dict.fromkeys(reason_text(f.error or "no detection")
                                       for f in r.frames if not f.ok))[:200]
        _flag_failed(recording, r.index)
        raise CellStepError(f"step {r.kind!r} (point {r.index}, head at ({r.commanded['x']:.3f}, "
                            f"{r.commanded['y']:.3f}) θ {r.commanded['theta']:+.1f}°): "
                            f"{'nozzle tip' if r.kind == 'tip' else 'mark'} not found ({errs}); "
                            f"check {_HINTS[r.kind]}. The point is recorded; fix the cause and "
                            "continue with --resume")
    if r.kind == "slip":
        shift = _slip_check(recording, r, cfg)
        if shift is not None and shift > cfg.tolerances.slip_mm:
            _flag_failed(recording, r.index)
            direct = ("" if cfg.motion.approach != "direct" else
                      " (or the stage's backlash: with motion.approach = \"direct\" the revisit "
                      "came from another side than the first 'up' point; approach every point "
                      "from one side: motion.approach = \"one_sided\")")
            raise CellStepError(
                f"step 'slip' (point {r.index}): the slide moved {shift * 1000:.1f} µm on the "
                f"nozzle since the first 'up' point (tolerance {cfg.tolerances.slip_mm * 1000:.1f}"
                f" µm): check {_HINTS['slip']}{direct}. The carry's data are inconsistent: start "
                "a new `calib cell` run (this folder keeps everything recorded)")
    plan_kinds = [p.kind for p in recording.plan]
    if r.kind == "downz" and not r.ok and r.index == plan_kinds.index("downz"):
        _flag_failed(recording, r.index)  # (the first point proves the slide is there)
        raise CellStepError(f"step 'downz' (point {r.index}): the head camera does not see the "
                            f"slide on the spacer; check {_HINTS['downz']}. The point is "
                            "recorded; put the slide on the spacer (or back at its park place "
                            "and start a new run) and continue with --resume")
    if r.kind in ("down", "up", "downz") and r.index == max(i for i, k in enumerate(plan_kinds)
                                                   if k == r.kind):
        n = [x for x in recording.records.values() if x.kind == r.kind]
        ok = sum(1 for x in n if x.ok)
        if ok < max(3, plan_kinds.count(r.kind) // 2):
            hint = _flip_hint(n)
            raise CellStepError(f"step {r.kind!r}: the mark was found at only {ok} of "
                                f"{plan_kinds.count(r.kind)} points; "
                                + (f"{hint} (then start a new run)" if hint else
                                   f"check {_HINTS[r.kind]}"))


def _flip_hint(records: list[PointRecord]) -> str | None:
    """The "set flip" words of a step's frames (:func:`calib.pnp.observe.flip_hint`)."""
    for r in records:
        for f in r.frames:
            if f.error and "the mark reads only" in f.error and "set `" in f.error:
                return f.error[f.error.index("the mark reads only"):]
    return None


def _load_cfg(folder: Path, given: Any) -> Any:
    from calib.pnp.config import parse_pnp_config

    text = (folder / "config.toml").read_text(encoding="utf-8")
    cfg = parse_pnp_config(text, path=folder / "config.toml")
    if given is not None and given.sha256 != cfg.sha256:
        raise ConfigError(f"{folder}: recorded with another configuration; resume it without "
                          "--config (or with the same file)")
    return cfg


def run_cell(cfg: Any = None, *, out: str | Path | None = None,
             resume: str | Path | None = None, console: Any = None, quiet: bool = False,
             on_point: Callable[[PointDone], None] | None = None) -> CellRunResult:
    """Run (or resume) a cell calibration and write ``cell_calibration.json``.

    Parameters
    ----------
    cfg : PnpConfig, path or None
        Default ``configs/pnp_sim.toml``; with ``resume`` the recorded one.
    out, resume : path, optional
        A new (or empty) folder; or an interrupted run to continue.
    on_point : callable, optional
        Called after each committed point (tests inject faults through it).

    Raises
    ------
    CellStepError
        A step failed (the run is marked ``interrupted``; resume it).
    ConfigError, RecordingError, drivers.errors.StageError
    """
    from calib.live import View
    from calib.pnp.config import default_pnp_config_path, load_pnp_config

    if isinstance(cfg, str | Path):
        cfg = load_pnp_config(cfg)
    if resume is not None:
        folder = Path(resume)
        recording = Recording.open(folder, lock=True)  # (held for the run)
        if recording.meta.get("procedure") != "calib cell":
            raise RecordingError(f"{folder}: not a `calib cell` recording")
        cfg = _load_cfg(folder, cfg)
        _retire_failed(recording)
    else:
        if cfg is None:
            cfg = load_pnp_config(default_pnp_config_path())
        folder = Path(out) if out is not None else new_cell_folder(cfg)
        recording = Recording.create(folder, config_text=cfg.text, plan=plan_cell(cfg),
                                     meta=_meta(cfg))
    if console is None and not quiet:
        from rich.console import Console

        console = Console(stderr=True)
    view = View(console if not quiet else None, len(recording.plan), title="calib cell")
    if recording.pending():
        _acquire(cfg, recording, view, on_point, resumed=resume is not None)
    from calib.pnp.result import solve_recording, write_result

    solution, data = solve_recording(cfg, recording)
    path = write_result(folder, data)
    recording.set_status("complete")
    report = _write_report(folder, console if not quiet else None)
    if console is not None and not quiet:
        from calib.pnp.result import print_summary

        print_summary(console, data, path)
        if report is not None:
            console.print(f"report: {report}")
    return CellRunResult(folder, solution, path, data)


def _write_report(folder: Path, console: Any) -> Path | None:
    """The HTML report; a failure here is a warning, never a lost calibration."""
    from calib.report.cell import write_cell_report
    from calib.session import write_report_or_warn

    return write_report_or_warn(folder, console, write_cell_report)


def _acquire(cfg: Any, recording: Recording, view: Any,
             on_point: Callable[[PointEvent], None] | None, *, resumed: bool) -> None:
    from calib.pnp.cameras import is_real, real_cameras
    from calib.pnp.simcell import open_sim_cell
    from calib.rig import open_rig

    if is_real(cfg):  # the real cell: its stage and cameras, no simulated world
        def opener() -> Any:
            return open_rig(cfg, real_cameras)
    else:
        world = _world(cfg, recording.folder / "sim_world.json")

        def opener() -> Any:
            return open_sim_cell(cfg, world=world)
    acquire(cell_procedure(cfg, recording, view), opener, recording, lambda: recording, view,
            on_point, resumed=resumed)


def _world(cfg: Any, state: Path) -> Any:
    """The simulated world, as the recording left it; every pick or place persisted."""
    from calib.pnp.simcell import make_world

    world = make_world(cfg)
    if state.exists():
        world.load_state(json.loads(state.read_text(encoding="utf-8")))
    world.listeners.append(lambda w: atomic_write_json(state, w.to_dict()))
    return world
