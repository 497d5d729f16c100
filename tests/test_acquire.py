"""The acquisition engine (calib.acquire) on a fake rig: the order of the steps, gating,
actions, and what every way out leaves behind."""

from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from calib.acquire import Action, Detected, Measure, Procedure, acquire, move_xy
from calib.errors import CalibError, RecordingError
from calib.plan import PlannedPoint
from calib.recording import FrameObs, Recording


@dataclass
class FakeStage:
    log: list[str]

    def move_to(self, x, y, theta=None, *, feed=None):
        self.log.append(f"move {x:g} {y:g}")
        return (x, y, theta)

    def home(self):
        self.log.append("home")


@dataclass
class FakeCamera:
    name: str
    log: list[str]
    exposure_accounted_s: float = 0.0

    def capture(self, k=1, *, tag=None):
        self.log.append(f"capture {self.name} {tag}")
        return [np.full((8, 8), tag or 0, np.uint8) for _ in range(k)]


@dataclass
class FakeRig:
    log: list[str] = field(default_factory=list)
    moves: int = 0
    controller: object = None

    def __post_init__(self):
        self.stage = FakeStage(self.log)
        self.cameras = {"a": FakeCamera("a", self.log), "b": FakeCamera("b", self.log)}

    def true_position(self):
        return None

    def accounted_s(self):
        return {"motion_s": 0.0, "settle_s": 0.0, "exposure_s": 0.0, "motion_predicted": 0.0}

    def render_s(self):
        return 0.0


class View:
    total = 0

    def start(self, *a, **k): ...
    def moving(self, p): ...
    def point_done(self, *a): ...
    def stop(self): ...


def detector(log):
    def detect(images, names):
        log.append(f"detect {names[0]}")
        return Detected([FrameObs(n, True, None, [1.0, 2.0]) for n in names], [1.0, 2.0],
                        None, len(names))
    return detect


def _plan():
    return [PlannedPoint(0, "look", 0, 0), PlannedPoint(1, "grab", 1, 0),
            PlannedPoint(2, "look", 2, 0), PlannedPoint(3, "other", 3, 0)]


def _run(tmp_path: Path, rig: FakeRig, procedure: Procedure, **kw):
    rec = Recording.create(tmp_path / "run", config_text="", plan=_plan(), meta={})

    @contextlib.contextmanager
    def open_rig():
        yield rig

    return rec, acquire(procedure, open_rig, rec, lambda: rec, View(), resumed=False, **kw)


def test_each_point_runs_its_step_with_its_camera_and_actions_are_recorded_without_frames(
        tmp_path):
    rig = FakeRig()
    steps = {"look": Measure("a", detector(rig.log), 2, gate=True),
             "grab": Action(lambda r, p: r.log.append(f"grab {p.index}")),
             "other": Measure("b", detector(rig.log), 1, gate=True)}
    rec, (_, timing) = _run(tmp_path, rig, Procedure("calib test", steps, move_xy(None),
                                                      home=True))
    assert rig.log == ["home", "move 0 0", "capture a 0", "detect images/p0000_f0.png",
                       "move 1 0", "grab 1", "move 2 0", "capture a 2",
                       "detect images/p0002_f0.png", "move 3 0", "capture b 3",
                       "detect images/p0003_f0.png"]
    assert rig.moves == 4 and timing["points"] == 4
    grab = json.loads((tmp_path / "run" / "points" / "p0001.json").read_text())
    assert grab["frames"] == [] and grab["center"] is None and grab["kind"] == "grab"
    assert len(rec.records[0].frames) == 2 and rec.records[3].n_ok == 1


def test_a_gated_check_stops_before_the_next_move_and_every_way_out_is_noted(tmp_path):
    rig = FakeRig()

    def check(r):
        if r.index == 2:
            raise CalibError("point 2 failed")

    def way_out(r, exc):
        r.log.append(f"way out after {type(exc).__name__}")
        return "the nozzle is at safe Z"

    steps = {"look": Measure("a", detector(rig.log), 1, gate=True),
             "grab": Action(lambda r, p: None), "other": Measure("b", detector(rig.log), 1)}
    with pytest.raises(CalibError, match="point 2 failed") as info:
        _run(tmp_path, rig, Procedure("calib test", steps, move_xy(None), check=check,
                                      way_out=way_out))
    assert "move 3 0" not in rig.log and rig.log[-1] == "way out after CalibError"
    notes = info.value.__notes__
    assert notes[0] == "the nozzle is at safe Z"
    assert notes[1].startswith("3 of 4 points are kept in ") and \
        notes[1].endswith(f"continue with: calib test --resume {tmp_path / 'run'}")
    meta = json.loads((tmp_path / "run" / "session.json").read_text())
    assert meta["status"] == "interrupted"


def test_a_point_of_a_kind_the_procedure_has_no_step_for_is_refused_naming_it(tmp_path):
    rig = FakeRig()
    steps = {"look": Measure("a", detector(rig.log), 1)}
    with pytest.raises(RecordingError, match=r"calib test: .* kind 'grab'.*known: look"):
        _run(tmp_path, rig, Procedure("calib test", steps, move_xy(None)))


def test_a_pipelined_step_detects_point_i_after_the_move_to_i_plus_1(tmp_path):
    rig = FakeRig()
    steps = {k: Measure("a", detector(rig.log), 1) for k in ("look", "other")}
    steps["grab"] = Action(lambda r, p: r.log.append("grab"))
    _run(tmp_path, rig, Procedure("calib test", steps, move_xy(None)))
    # point 0 is detected in the worker while the stage moves to 1; the action at 1 waits
    # for point 0's commit (finish) before acting; the last point is finished at the end
    assert rig.log.index("move 1 0") < rig.log.index("grab")
    assert rig.log.index("detect images/p0000_f0.png") < rig.log.index("grab")
    assert rig.log[-1] == "detect images/p0003_f0.png"
