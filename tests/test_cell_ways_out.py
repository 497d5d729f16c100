"""Every way out of `calib cell` (error, Ctrl-C, SIGTERM, timeout, camera failure, disk full),
a fault at every step: the nozzle rises to safe Z, nothing moves sideways, the message says
where the slide is, and --resume finishes the run from there. And the pick: a typed nozzle
offset 1-3 mm off is enough; a slide that is not held stops the run before it is carried."""

from __future__ import annotations

import errno
import json
import signal

import numpy as np
import pytest

import calib.pnp.head as head_module
from calib.errors import CameraError, RecordingError, Terminated
from calib.pnp.head import PickError
from calib.pnp.procedure import run_cell
from calib.pnp.simcell import truth_links
from calib.recording import Recording
from drivers.errors import StageTimeoutError
from tests.cellkit import cell_config, moves, sent_after

FAST = {"tip_theta_deg = [0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0]":
        "tip_theta_deg = [0.0, 90.0, 180.0, 270.0]",
        "theta_deg = [-150.0, -90.0, -30.0, 30.0, 90.0, 150.0]":
        "theta_deg = [-120.0, 0.0, 120.0]", "look_n = 5": "look_n = 3"}


def _kind_index(cfg, kind, k=0):
    from calib.pnp.plan import plan_cell

    return [p.index for p in plan_cell(cfg) if p.kind == kind][k]


class Fault:
    """Where and how the fault strikes; ``lines_at`` = what the controller had received."""

    def __init__(self, cfg, how, kind, monkeypatch, k=0):
        self.how, self.kind, self.mp = how, kind, monkeypatch
        self.index = _kind_index(cfg, kind, k) if kind not in ("pick", "place") else None
        self.controller = None
        self.lines_at = None

    def hook(self, ev):
        self.controller = self.controller or ev.rig.controller
        if ev.record.index == self.index and self.lines_at is None:
            self.strike(ev.rig)

    def strike(self, rig):
        self.lines_at = len(self.controller.received_lines)
        if self.how == "ctrl-c":
            raise KeyboardInterrupt
        if self.how == "sigterm":
            raise Terminated(signal.SIGTERM)
        if self.how == "error":
            raise RuntimeError("an error nobody foresaw")
        if self.how == "camera":
            def broken(*a, **k):
                self.lines_at = len(self.controller.received_lines)  # (when it strikes)
                raise CameraError("bottom camera: no frame (USB disconnected)")
            self.mp.setattr(rig.cameras["bottom"], "capture", broken)
            return
        if self.how == "disk":
            def full(*a, **k):
                self.lines_at = len(self.controller.received_lines)
                raise OSError(errno.ENOSPC, "No space left on device")
            self.mp.setattr(Recording, "write_images", full)
            return
        if self.how == "timeout":
            rig.controller.faults.set(missing_ok_rate=1.0)
            return
        raise AssertionError(self.how)


#: (how, the step it strikes after (k-th point of it), what the message must say). A fault
#: raised from the hook stops the run there; a broken camera, a full disk or a silent
#: controller strikes the next point (the 2nd θ point, the slip point, the 2nd tip angle).
SCENARIOS = [
    ("ctrl-c", "down", 2, "the slide lies on the bed at its place"),
    ("ctrl-c", "pick", 0, "a pick was in progress"),
    ("sigterm", "up", 4, "the slide is on the nozzle, vacuum on"),
    ("camera", "theta", 0, "the slide is on the nozzle, vacuum on"),
    ("disk", "theta", -1, "the slide is on the nozzle, vacuum on"),
    ("timeout", "place", 0, "a place was in progress"),
    ("error", "look", 1, "the slide lies on the bed (put down at head"),
    ("timeout", "tip", 0, "the slide lies on the bed (put down at head"),
]


@pytest.mark.slow
@pytest.mark.parametrize("how,kind,k,where", SCENARIOS,
                         ids=[f"{h}-after-{k}" for h, k, _, _ in SCENARIOS])
def test_a_fault_at_every_step_leaves_the_nozzle_up_the_slide_known_and_resumable(
        tmp_path, monkeypatch, how, kind, k, where):
    quick = {"timeout_s = 5.0": "timeout_s = 1.0"} if how == "timeout" else {}
    cfg = cell_config(tmp_path, **FAST, **quick)
    fault = Fault(cfg, how, kind, monkeypatch, k)
    folder = tmp_path / "run"
    if kind in ("pick", "place"):  # inside the action: after the nozzle went down
        real = head_module.CellHead._vacuum

        def vacuum(self, on):
            if (on if kind == "pick" else not on) and fault.lines_at is None:
                if kind == "pick":
                    real(self, on)  # the vacuum on at the slide, then the fault
                fault.strike(_Rig(self, fault))
                if how == "timeout":
                    raise StageTimeoutError("sim: no reply to 'M9' within 5.00 s")
            return real(self, on)

        monkeypatch.setattr(head_module.CellHead, "_vacuum", vacuum)
    expect = {"ctrl-c": KeyboardInterrupt, "sigterm": Terminated, "error": RuntimeError,
              "camera": CameraError, "disk": RecordingError, "timeout": StageTimeoutError}[how]
    with pytest.raises(expect) as info:
        run_cell(cfg, out=folder, quiet=True, on_point=fault.hook)
    text = str(info.value) + "\n".join(getattr(info.value, "__notes__", []))
    assert where in text, text
    assert f"calib cell --resume {folder}" in text
    after = sent_after(fault.controller.received_lines, fault.lines_at)
    assert not [ln for ln in after if " X" in ln or " Y" in ln], after  # nothing sideways
    if how == "timeout":  # the link is gone: the message says the nozzle may be low
        assert "could not be raised to safe Z" in text or "rose to safe Z" in text
    else:
        assert "the nozzle rose to safe Z: z = 40.000" in text, text
        zs = [m["Z"] for m in moves(fault.controller.received_lines) if "Z" in m]
        assert zs[-1] == pytest.approx(40.0)
    meta = json.loads((folder / "session.json").read_text())
    assert meta["status"] == "interrupted"
    state = json.loads((folder / "cell_state.json").read_text())
    assert (state["where"] == "nozzle") == ("on the nozzle" in where)
    monkeypatch.undo()
    res = run_cell(resume=folder, quiet=True)
    assert res.data["accepted"], res.data["failed_checks"]
    assert json.loads((folder / "cell_state.json").read_text())["where"] == "bed"


class _Rig:
    """What Fault.strike needs of the rig inside an action (the head knows the stage)."""

    def __init__(self, head, fault):
        self.controller = fault.controller
        self.cameras = {}


@pytest.mark.slow
@pytest.mark.parametrize("off", [(1.2, 0.0), (-1.5, 1.5), (2.1, -2.1)],
                         ids=["1.2mm", "2.1mm", "3mm"])
def test_a_typed_nozzle_offset_a_few_mm_off_is_found_by_the_pick(tmp_path, off):
    true = (29.9, -3.8)  # sim.nozzle.offset_mm - sim.head_camera.center_xy
    typed = (round(true[0] + off[0], 3), round(true[1] + off[1], 3))
    cfg = cell_config(tmp_path, **FAST, **{
        "nominal_offset_mm = [30.0, -4.0]": f"nominal_offset_mm = [{typed[0]}, {typed[1]}]"})
    res = run_cell(cfg, out=tmp_path / "run", quiet=True)
    assert res.data["accepted"], res.data["failed_checks"]
    pick = next(json.loads(p.read_text()) for p in (tmp_path / "run" / "points").glob("p*.json")
                if json.loads(p.read_text())["kind"] == "pick")
    found = np.array(pick["extra"]["offset_mm"])
    assert np.linalg.norm(found - np.array(true)) <= cfg.slide.grip_radius_mm
    assert len(pick["extra"]["attempts"]) > 1
    t = truth_links(cfg).params()
    assert abs(res.data["links"]["params"]["nozzle.x"] - t["nozzle.x"]) < 0.005


def test_a_slide_the_pick_did_not_hold_stops_the_run_before_it_is_carried(tmp_path):
    cfg = cell_config(tmp_path, **FAST, **{
        "nominal_offset_mm = [30.0, -4.0]": "nominal_offset_mm = [32.0, -4.0]",
        "offset_search_mm = 3.0": "offset_search_mm = 0.0"})
    seen = {}
    with pytest.raises(PickError, match=r"step 'pick' \(point \d+\): the slide was not held "
                                        r"after 1 pick .*head camera.*the vacuum is off") as info:
        run_cell(cfg, out=tmp_path / "run", quiet=True,
                 on_point=lambda ev: seen.setdefault("c", ev.rig.controller))
    assert "the slide lies on the bed at its place" in "\n".join(info.value.__notes__)
    lines = seen["c"].received_lines
    assert lines[-1] != "M8" and "M9" in lines  # the vacuum off again where it was tried
    up = _kind_index(cfg, "up")
    assert not (tmp_path / "run" / "points" / f"p{up:04d}.json").exists()  # never carried


@pytest.mark.slow
def test_an_alarm_mid_carry_is_told_as_it_is_and_a_dropped_slide_stops_the_resumed_run(
        tmp_path):
    # the controller alarms in the middle of a move over the bottom camera: the driver's
    # stop resets it, GRBL's reset switches the coolant (the vacuum) off and the slide falls;
    # the controller refuses even a Z move until homed: the message says all of that
    from drivers.errors import StageAlarmError

    cfg = cell_config(tmp_path, **FAST)
    up = _kind_index(cfg, "up", 1)

    def alarm(ev):
        if ev.record.index == up:
            ev.rig.controller.faults.set(alarm_mid_move=1)

    folder = tmp_path / "run"
    with pytest.raises(StageAlarmError) as info:
        run_cell(cfg, out=folder, quiet=True, on_point=alarm)
    notes = "\n".join(info.value.__notes__)
    assert "stopped the controller in the middle of a move" in notes
    assert "could not be raised to safe Z" in notes and "raise it by hand (Z only)" in notes
    world = json.loads((folder / "sim_world.json").read_text())
    assert not world["vacuum"]  # (the simulator: the reset switched the coolant off)
    with pytest.raises(PickError, match=r"the bottom camera does not see the slide on the "
                                        r"nozzle.*start a new run"):
        run_cell(resume=folder, quiet=True)
