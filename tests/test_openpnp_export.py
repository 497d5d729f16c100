"""`calib export --format openpnp`: the user's machine.xml patched, and every refusal."""

from __future__ import annotations

import os
import re
import shutil
import stat
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from openpnp_cells import FIXTURE, edit_file, links, refused, write_cell

from calib.cli import main
from calib.errors import MachineFileError
from calib.openpnp import ExportOptions, patch_machine, read_calibration, read_machine


@pytest.fixture
def cell(tmp_path: Path) -> Path:
    return write_cell(tmp_path / "run", links())


@pytest.fixture
def machine(tmp_path: Path) -> Path:
    p = tmp_path / "openpnp" / "machine.xml"
    p.parent.mkdir()
    shutil.copyfile(FIXTURE, p)
    return p


_edit = edit_file


def _export(cell, machine, *extra, out=None):
    return main(["export", str(cell), "--format", "openpnp", "--machine", str(machine),
                 "--out", str(out or machine), *extra])


_refused = refused


# ---------------------------------------------------------------------- patching
def test_in_place_changes_only_the_calibrated_settings_and_keeps_a_byte_identical_backup(
        cell, machine, capsys):
    before = machine.read_bytes()
    os.chmod(machine, 0o640)
    assert _export(cell, machine) == 0
    out = capsys.readouterr().out
    after = machine.read_bytes()
    backups = [p for p in machine.parent.iterdir() if p.name != "machine.xml"]
    assert len(backups) == 1 and backups[0].read_bytes() == before
    assert re.fullmatch(r"machine\.\d{8}T\d{6}\.xml", backups[0].name)
    assert stat.S_IMODE(machine.stat().st_mode) == 0o640
    # every line that holds no calibrated setting is byte for byte the same
    old, new = before.split(b"\n"), after.split(b"\n")
    assert len(old) == len(new)
    changed = [i for i, (a, b) in enumerate(zip(old, new, strict=True)) if a != b]
    tags = [re.search(rb"<([\w-]+)", new[i]).group(1) for i in changed]
    assert sorted(set(tags)) == [b"calibration", b"camera", b"head-offsets",
                                 b"runout-compensation", b"units-per-pixel"]
    assert b"<![CDATA[{True:M8}{False:M9} ; vacuum valve]]>" in after
    assert b"<!-- A machine.xml in OpenPnP 2's structure" in after
    # the printed list: old -> new, with units
    assert "units-per-pixel x: 0.0198 → 0.0199" in out
    assert "nozzle N1 (line 65) head-offsets x: 31.0 → 30.2 mm" in out
    assert "recalibration-trigger: NozzleTipChangeInJob → Manual" in out
    assert f"kept as {backups[0]}" in out
    # Z, the other settings of the elements touched, and the rest of the machine: unchanged
    root = ET.fromstring(after)
    noz = next(root.iter("nozzle")).find("head-offsets")
    assert (noz.get("z"), noz.get("rotation")) == ("-12.0", "0.0")
    top = next(c for c in root.iter("camera") if c.get("id") == "CAM_TOP")
    assert top.find("units-per-pixel").get("z") == "-10.0"
    assert top.get("device-index") == "0" and top.get("settle-time-ms") == "250"


def test_exporting_again_changes_nothing(cell, machine, capsys):
    assert _export(cell, machine) == 0
    first = machine.read_bytes()
    n = len(list(machine.parent.iterdir()))
    capsys.readouterr()
    assert _export(cell, machine) == 0
    assert "(0 settings changed, in place)" in capsys.readouterr().out
    assert machine.read_bytes() == first and len(list(machine.parent.iterdir())) == n


def test_a_separate_output_leaves_the_machine_file_alone(cell, machine, tmp_path, capsys):
    before = machine.read_bytes()
    out = tmp_path / "patched.xml"
    assert _export(cell, machine, out=out) == 0
    assert machine.read_bytes() == before and out.read_bytes() != before
    assert "patched " + str(out) in capsys.readouterr().out


def test_without_a_machine_file_the_default_shape_is_written(cell, tmp_path, capsys):
    out = tmp_path / "machine.xml"
    assert main(["export", str(cell), "--format", "openpnp", "--out", str(out)]) == 0
    root = ET.fromstring(out.read_bytes())
    assert root.tag == "openpnp-machine"
    assert next(root.iter("runout-compensation")).get("phase-shift") == "33.69006752597979"
    assert "wrote " + str(out) in capsys.readouterr().out


def test_to_standard_output_the_list_goes_to_stderr(cell, machine, capsys):
    before = machine.read_bytes()
    assert main(["export", str(cell), "--format", "openpnp", "--machine", str(machine)]) == 0
    cap = capsys.readouterr()
    assert cap.out.startswith("<!--") or cap.out.startswith("<openpnp-machine")
    assert "head-offsets x: 31.0 → 30.2 mm" in cap.err
    assert machine.read_bytes() == before


def test_cameras_and_nozzle_are_picked_by_id_or_name(cell, machine, capsys):
    _edit(machine, b"<cameras>\n               <camera ",
          b'<cameras>\n               <camera class="org.openpnp.machine.reference.camera.'
          b'OpenPnpCaptureCamera" id="CAM_AUX" name="Aux" looking="Down">\n'
          b'                  <units-per-pixel units="Millimeters" x="0.05" y="0.05" z="0.0" '
          b'rotation="0.0"/>\n                  <head-offsets units="Millimeters" x="5.0" '
          b'y="0.0" z="0.0" rotation="0.0"/>\n               </camera>\n               <camera ')
    before = machine.read_bytes()
    _refused(capsys, _export(cell, machine), "2 camera looking Downs|2 cameras looking Down|"
             "camera CAM_AUX 'Aux'", "--head-camera ID", "nothing was written")
    assert machine.read_bytes() == before
    assert _export(cell, machine, "--head-camera", "Top") == 0
    out = capsys.readouterr().out
    assert "CAM_TOP 'Top'" in out and "CAM_AUX" not in out.split("note:")[0]


def test_two_nozzles_need_the_nozzle_named(cell, machine, capsys):
    data = machine.read_bytes()
    start = data.index(b"               <nozzle class")
    end = data.index(b"</nozzle>") + len(b"</nozzle>\n")
    second = data[start:end].replace(b'id="N1" name="N1"', b'id="N2" name="N2"')
    machine.write_bytes(data[:end] + second + data[end:])
    before = machine.read_bytes()
    _refused(capsys, _export(cell, machine), r"2 nozzles \(nozzle N1 .* nozzle N2",
             "--nozzle ID", "nothing was written")
    assert machine.read_bytes() == before
    assert _export(cell, machine, "--nozzle", "N2") == 0
    out = capsys.readouterr().out
    assert "nozzle N2" in out and "nozzle N1 (line" not in out.split("note:")[0]
    assert "runout-compensation for N2" in out


# ---------------------------------------------------------------------- bad input
def test_a_file_that_is_not_openpnps_is_refused(cell, tmp_path, capsys):
    for text, why in ((b"<config><machine/></config>", "root element is <config>"),
                      (b"<openpnp-machine><heads/></openpnp-machine>", "no <machine class"),
                      (b"machine: yaml\n", "not well-formed XML \\(line 1"),
                      (b"<openpnp-machine><machine class='org.openpnp.x'>", "line 1")):
        p = tmp_path / "m.xml"
        p.write_bytes(text)
        _refused(capsys, _export(cell, p), why)
        assert p.read_bytes() == text


def test_no_camera_looking_down_is_refused(cell, machine, capsys):
    _edit(machine, b'looking="Down"', b'looking="Up"')
    before = machine.read_bytes()
    _refused(capsys, _export(cell, machine), "no camera looking Down", "head camera")
    assert machine.read_bytes() == before


def test_a_read_only_machine_file_is_refused(cell, machine, capsys):
    before = machine.read_bytes()
    os.chmod(machine, 0o444)
    _refused(capsys, _export(cell, machine), r"read-only \(mode 0444\)", "nothing was written")
    assert machine.read_bytes() == before and len(list(machine.parent.iterdir())) == 1


def test_lengths_in_inches_are_refused(cell, machine, capsys):
    _edit(machine, b'<head-offsets units="Millimeters" x="31.0"',
          b'<head-offsets units="Inches" x="1.22"')
    before = machine.read_bytes()
    _refused(capsys, _export(cell, machine), 'nozzle N1.*units="Inches"', "Millimeters",
             "nothing was written")
    assert machine.read_bytes() == before


@pytest.mark.parametrize("edit, why", [
    ((b'crop-width="0"', b'crop-width="600"'), 'crop-width="600"'),
    ((b'deinterlace="false" light-actuator-id="LIGHT_TOP"',
      b'deinterlace="true" light-actuator-id="LIGHT_TOP"'), "deinterlace"),
    ((b'preferred-width="640"', b'preferred-width="1280"'), "captures 1280×480"),
    ((b'<axis class="org.openpnp.machine.reference.axis.ReferenceControllerAxis" id="AXS_X"',
      b'<axis class="org.openpnp.machine.reference.axis.ReferenceLinearTransformAxis" '
      b'id="AXS_X"'), "ReferenceLinearTransformAxis.*not the controller's"),
])
def test_settings_the_export_cannot_reproduce_are_refused(cell, machine, capsys, edit, why):
    _edit(machine, *edit)
    before = machine.read_bytes()
    _refused(capsys, _export(cell, machine), why)
    assert machine.read_bytes() == before


def test_an_overriding_advanced_calibration_is_refused_or_turned_off(cell, machine, capsys):
    _edit(machine, b"               </camera>\n            </cameras>",
          b'                  <advanced-calibration overriding-old-transforms-and-distortion-'
          b'correction-settings="true" enabled="true" valid="true"/>\n'
          b"               </camera>\n            </cameras>")
    before = machine.read_bytes()
    _refused(capsys, _export(cell, machine), "advanced camera calibration",
             "--replace-advanced-calibration")
    assert machine.read_bytes() == before
    assert _export(cell, machine, "--replace-advanced-calibration") == 0
    assert "settings: true → false" in capsys.readouterr().out
    adv = next(ET.fromstring(machine.read_bytes()).iter("advanced-calibration"))
    assert adv.get("overriding-old-transforms-and-distortion-correction-settings") == "false"


def test_a_nozzle_without_a_loaded_tip_needs_the_tip_named(cell, machine, capsys):
    _edit(machine, b' current-nozzle-tip-id="NT1"', b"")
    _refused(capsys, _export(cell, machine), "no nozzle tip loaded", "--nozzle-tip ID")
    assert _export(cell, machine, "--nozzle-tip", "NT1") == 0


def test_an_unmeasured_runout_leaves_the_tip_calibration_alone(tmp_path, machine, capsys):
    cell = write_cell(tmp_path / "run", links(runout=(0.0, 0.0)), tip=False)
    assert _export(cell, machine) == 0
    out = capsys.readouterr().out
    assert "runout was not measured" in out
    tip = next(ET.fromstring(machine.read_bytes()).iter("runout-compensation"))
    assert tip.get("radius") == "0.051"


def test_a_calibration_not_accepted_is_refused_unless_allowed_and_then_marked(
        tmp_path, machine, capsys):
    cell = write_cell(tmp_path / "run", links(), accepted=False)
    before = machine.read_bytes()
    _refused(capsys, _export(cell, machine), "NOT accepted", "--allow-failed")
    assert machine.read_bytes() == before
    assert _export(cell, machine, "--allow-failed") == 0
    assert machine.read_bytes().startswith(b"<!-- calib export from ")
    assert b"NOT ACCEPTED (loop closure x: 12 \xc2\xb5m) -->" in machine.read_bytes()


def test_the_cameras_come_from_the_recordings_config_when_the_file_has_none(tmp_path,
                                                                           machine):
    cell = write_cell(tmp_path / "run", links(), cameras=False)
    with pytest.raises(Exception, match="config.toml is not beside it"):
        read_calibration(cell)
    cfg = Path(__file__).parents[1] / "configs" / "pnp_sim.toml"
    shutil.copyfile(cfg, cell.parent / "config.toml")
    cal = read_calibration(cell)
    assert cal.head.size == (640, 480) and cal.head.lens is None
    patch_machine(read_machine(machine), cal)


def test_a_session_calibration_of_the_head_camera_sets_its_image_settings_only(
        tmp_path, machine, capsys):
    from calib.calibration import write_calibration
    from calib.observe import Observation
    from calib.solve import SolveSettings, solve
    from calib.transform import Transform2D

    truth = Transform2D.from_xytheta(3.0, -2.0, -1.2, scale=0.0201, mirrored=True,
                                     target="head", source="pixel")
    u, v = np.meshgrid(np.linspace(40, 600, 5), np.linspace(40, 440, 5))
    pix = np.column_stack([u.ravel(), v.ravel()])
    stage = np.array([50.0, 50.0]) - truth.apply(pix)
    obs = [Observation(i, [f"images/p{i:04d}_f0.png"], pix[i], np.array([0.01, 0.01]),
                       stage[i], stage[i].copy(), None, 100.0) for i in range(len(pix))]
    sol = solve(obs, SolveSettings(mode="camera_on_stage", fixed_mark_xy=(50.0, 50.0),
                                   model="similarity"), image_size=(640, 480))
    p = tmp_path / "session" / "calibration.json"
    p.parent.mkdir()
    write_calibration(p, sol.data)
    assert _export(p, machine) == 0
    out = capsys.readouterr().out
    assert "CAM_TOP 'Top' (line 87) rotation: 0.0 → " in out
    assert "head-offsets left as they are" in out
    assert "nozzle" not in out and "CAM_BOT" not in out
    fixed = dict(sol.data, mount={"mode": "fixed_camera", "fixed_mark_xy": [0.0, 0.0]})
    fixed["transforms"] = {"stage_T_pixel": dict(sol.data["transforms"]["head_T_pixel"],
                                                 target="stage")}
    q = tmp_path / "fixed" / "calibration.json"
    q.parent.mkdir()
    write_calibration(q, fixed)
    _refused(capsys, _export(q, machine), "fixed camera", "calib cell")


def test_the_patched_file_keeps_the_runout_of_other_nozzles(cell, machine):
    _edit(machine, b"               </runout-compensation-lookup>",
          b'                  <entry>\n                     <string>N9</string>\n'
          b'                     <runout-compensation class="x" radius="0.2"/>\n'
          b'                  </entry>\n               </runout-compensation-lookup>')
    res = patch_machine(read_machine(machine), read_calibration(cell))
    entries = list(ET.fromstring(res.data).iter("entry"))
    assert [e.find("string").text for e in entries] == ["N1", "N9"]
    assert entries[1].find("runout-compensation").get("radius") == "0.2"


def test_patch_errors_name_the_option_and_never_guess(cell, machine):
    mx = read_machine(machine)
    cal = read_calibration(cell)
    with pytest.raises(MachineFileError, match="--head-camera NOPE: no such camera"):
        patch_machine(mx, cal, ExportOptions(head_camera="NOPE"))
    with pytest.raises(MachineFileError, match="looks Up, this export needs one looking Down"):
        patch_machine(mx, cal, ExportOptions(head_camera="CAM_BOT"))


def test_a_rational_lens_is_refused_with_what_dropping_k4_would_cost(tmp_path, machine):
    from calib.lens import Lens

    lens = Lens.nominal((640, 480), k1=-0.05, k4=0.02)
    cell = write_cell(tmp_path / "run", links(), head_lens=lens)
    with pytest.raises(MachineFileError, match=r"beyond k1 k2 p1 p2 k3.* up to \d+\.\d\d µm"):
        patch_machine(read_machine(machine), read_calibration(cell))
    tiny = write_cell(tmp_path / "tiny", links(), head_lens=Lens.nominal((640, 480), k4=1e-9))
    res = patch_machine(read_machine(machine), read_calibration(tiny))
    km = next(c for c in ET.fromstring(res.data).iter("camera")).find("calibration")
    assert km.get("enabled") == "true"
    assert km.find("distortion-coefficients").get("length") == "5"
