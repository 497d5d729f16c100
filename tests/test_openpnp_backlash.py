"""The measured backlash, written into OpenPnP's axes, moves them as the calibration did.

``tests/openpnp_ref.py`` transcribes OpenPnP's backlash-compensated moves
(``AbstractMotionPlanner.createBacklashCompensatedMotion``); an axis with play, driven
through random targets with the exported method and offset, must end where the
calibration's map expects it: where the calibration's own one-sided approach put it.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from openpnp_cells import FIXTURE, edit_file, links, refused, write_cell
from openpnp_ref import backlash_final_position

from calib.errors import MachineFileError
from calib.openpnp import ExportOptions, patch_machine, read_calibration, read_machine
from calib.openpnp.export import template_machine

BACKLASH = {"x": {"value": 0.030, "sigma": 0.001, "n": 3},
            "y": {"value": 0.050, "sigma": 0.002, "n": 3},
            "theta": {"value": 0.020, "sigma": 0.003, "n": 1}}


def _motion(direction=("+", "-", "+"), backlash=None, mode="one_sided"):
    dirs = dict(zip(("x", "y", "theta"), direction, strict=True))
    return {"approach": {"mode": mode, "direction": dirs, "overshoot_mm": 0.2,
                         "overshoot_deg": 0.5},
            "backlash": BACKLASH if backlash is None else backlash}


def _export(tmp_path, motion, machine=FIXTURE, edits=(), **opts):
    cell = write_cell(tmp_path / "cell", links(), motion=motion)
    mx = template_machine()
    if machine is not None:
        m = tmp_path / "machine.xml"
        m.write_bytes(Path(machine).read_bytes())
        for old, new in edits:
            edit_file(m, old, new)
        mx = read_machine(m)
    res = patch_machine(mx, read_calibration(cell), ExportOptions(**opts))
    return res, ET.fromstring(res.data)


def _axis(root, aid):
    ax = next(a for a in root.iter("axis") if a.get("id") == aid)
    return ax.get("backlash-compensation-method"), float(ax.find("backlash-offset").get("value"))


def _calibration_position(target, play, direction):
    """Where the calibration's one-sided approach (last move in ``direction``) put the axis
    for ``target``: the map it fitted holds there."""
    return target - (play if direction > 0 else 0.0)


@pytest.mark.parametrize("direction", [("+", "-", "+"), ("-", "+", "-")])
def test_openpnp_lands_every_target_where_the_calibration_approached_it(tmp_path, direction):
    res, root = _export(tmp_path, _motion(direction))
    rng = np.random.default_rng(3)
    for aid, axis in (("AXS_X", "x"), ("AXS_Y", "y"), ("AXS_C", "theta")):
        method, offset = _axis(root, aid)
        assert method == "OneSidedOptimizedPositioning"
        d = 1 if direction[("x", "y", "theta").index(axis)] == "+" else -1
        b = BACKLASH[axis]["value"]
        assert offset == pytest.approx(-d * (b + 3 * BACKLASH[axis]["sigma"]))
        for play in (b, b + 2 * BACKLASH[axis]["sigma"]):  # the true play within 3σ
            pos, last = 0.0, 1
            for target in rng.uniform(-50, 50, 40):
                true, last = backlash_final_position(method, offset, pos, target, play, last)
                assert true == pytest.approx(_calibration_position(target, play, d), abs=1e-12)
                assert last == d
                pos = target
        # the check can fail: without compensation half the targets are off by the play
        pos, last, worst = 0.0, 1, 0.0
        for target in rng.uniform(-50, 50, 40):
            true, last = backlash_final_position("None", offset, pos, target, b, last)
            worst = max(worst, abs(true - _calibration_position(target, b, d)))
            pos = target
        assert worst == pytest.approx(b)
    text = [str(c) for c in res.changes]
    assert any("axis X (AXS_X, line 7) backlash-compensation-method: None → "
               "OneSidedOptimizedPositioning" in t for t in text), text
    assert any("backlash-offset value: 0.0 → " in t for t in text)


def test_a_directional_method_is_kept_and_given_the_backlash_itself(tmp_path):
    """DirectionalCompensation needs the backlash exactly (it moves that much farther when
    going the offset's way): what it leaves is the measurement's 1σ."""
    res, root = _export(tmp_path, _motion(), edits=[(
        b'id="AXS_X" name="X" type="X" driver-id="DRV1" letter="X" '
        b'backlash-compensation-method="None"',
        b'id="AXS_X" name="X" type="X" driver-id="DRV1" letter="X" '
        b'backlash-compensation-method="DirectionalCompensation"')])
    method, offset = _axis(root, "AXS_X")
    assert method == "DirectionalCompensation" and offset == pytest.approx(-0.030)
    rng = np.random.default_rng(5)
    for play in (0.029, 0.031):  # the true play 1σ either side
        pos, last = 0.0, 1
        for target in rng.uniform(-50, 50, 40):
            true, last = backlash_final_position(method, offset, pos, target, play, last)
            assert abs(true - _calibration_position(target, play, 1)) <= 0.001 + 1e-12
            pos = target
    assert any("leaves the 1σ" in n for n in res.notes)


def test_what_was_not_measured_or_is_not_significant_is_left_alone(tmp_path):
    bl = {"x": {"value": 0.030, "sigma": 0.001, "n": 3}, "y": None,
          "theta": {"value": 0.001, "sigma": 0.003, "n": 1}}
    res, root = _export(tmp_path, _motion(backlash=bl))
    assert _axis(root, "AXS_X")[0] == "OneSidedOptimizedPositioning"
    assert _axis(root, "AXS_Y") == ("None", 0.0) and _axis(root, "AXS_C") == ("None", 0.0)
    assert any("theta backlash" in n and "not significant" in n for n in res.notes)
    # a calibration without a backlash measurement, or --no-backlash: no axis touched
    base, _ = _export(tmp_path / "a", {"approach": _motion()["approach"]})
    off, _ = _export(tmp_path / "b", _motion(), backlash=False)
    assert base.data == off.data
    assert not any("axis" in c.what for c in off.changes)
    direct, _ = _export(tmp_path / "c", _motion(mode="direct"))
    assert direct.data == base.data and any("straight from" in n for n in direct.notes)


def test_bad_backlash_and_missing_axes_are_refused_clearly(tmp_path):
    big = dict(BACKLASH, x={"value": 1.5, "sigma": 0.01, "n": 3})
    with pytest.raises(MachineFileError, match=r"motion.backlash.x: a backlash of 1.5 mm is "
                       r"larger than plausible.*--no-backlash"):
        _export(tmp_path / "a", _motion(backlash=big))
    for old, new, msg in (
            (b'axis-X-id="AXS_X" axis-Y-id', b'axis-X-id="AXS_NONE" axis-Y-id',
             r'axis-X-id="AXS_NONE" names no <axis>'),
            (b'axis-rotation-id="AXS_C" id="N1"', b'axis-rotation-id="AXS_NONE" id="N1"',
             r"the theta axis 'AXS_NONE'.*names no <axis>")):
        with pytest.raises(MachineFileError, match=msg):
            _export(tmp_path / "b", _motion(), edits=[(old, new)])
    with pytest.raises(MachineFileError,
                       match=r"axis RotationCam.*ReferenceVirtualAxis.*controller"):
        _export(tmp_path / "e", _motion(), edits=[(b'axis-rotation-id="AXS_C" id="N1"',
                                                   b'axis-rotation-id="AXS_RCAM" id="N1"')])
    with pytest.raises(MachineFileError, match=r"motion.backlash.y: expected"):
        _export(tmp_path / "c", _motion(backlash=dict(BACKLASH, y={"sigma": 0.1})))
    # the template has no axes: what to set is said
    res, _ = _export(tmp_path / "d", _motion(), machine=None)
    assert any("no axes to write it into" in n and "OneSidedOptimizedPositioning" in n
               for n in res.notes)


def test_the_cli_prints_the_axes_changed_and_leaves_them_with_no_backlash(tmp_path, capsys):
    from calib.cli import main

    cell = write_cell(tmp_path / "cell", links(), motion=_motion())
    m = tmp_path / "machine.xml"
    m.write_bytes(FIXTURE.read_bytes())
    before = m.read_bytes()
    assert main(["export", str(cell), "--format", "openpnp", "--machine", str(m), "--out",
                 str(tmp_path / "a.xml")]) == 0
    out = capsys.readouterr().out
    assert "axis Y (AXS_Y, line 19) backlash-offset value: 0.0 → 0.056 mm" in out
    assert "backlash 50 ± 2 µm measured" in out
    assert main(["export", str(cell), "--format", "openpnp", "--machine", str(m), "--out",
                 str(tmp_path / "b.xml"), "--no-backlash"]) == 0
    assert "backlash-offset" not in capsys.readouterr().out
    assert m.read_bytes() == before
    big = write_cell(tmp_path / "big", links(),
                     motion=_motion(backlash=dict(BACKLASH, y={"value": -3.0, "sigma": 0.1})))
    code = main(["export", str(big), "--format", "openpnp", "--machine", str(m), "--out",
                 str(tmp_path / "c.xml")])
    refused(capsys, code, "larger than plausible")
    assert not (tmp_path / "c.xml").exists()


def test_a_session_calibration_writes_the_head_cameras_axes_and_not_the_rotation(tmp_path):
    """A camera-on-head session knows no nozzle: its X/Y backlash goes to the head camera's
    axes, its θ backlash is left with a note."""
    from calib.openpnp import Calibrated, CameraMap
    from calib.transform import Transform2D

    m = Transform2D.from_xytheta(0, 0, 1.0, scale=0.02, mirrored=True, target="head",
                                 source="pixel").matrix
    cal = Calibrated(Path("calibration.json"), "session",
                     CameraMap((640, 480), None, np.asarray(m), False), None, None, None, True,
                     (), False, motion=_motion())
    res = patch_machine(read_machine(FIXTURE), cal)
    root = ET.fromstring(res.data)
    assert _axis(root, "AXS_X") == ("OneSidedOptimizedPositioning", pytest.approx(-0.033))
    assert _axis(root, "AXS_Y") == ("OneSidedOptimizedPositioning", pytest.approx(0.056))
    assert _axis(root, "AXS_C") == ("None", 0.0)
    assert any("no nozzle in this export" in n for n in res.notes)
