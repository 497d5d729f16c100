"""`calib import-openpnp`: a cell configuration from OpenPnP's machine.xml, TODOs refused."""

from __future__ import annotations

import re
import shutil
import tomllib
from pathlib import Path

import pytest
from openpnp_cells import FIXTURE, edit_file, refused

from calib.cli import main
from calib.errors import ConfigError
from calib.openpnp import read_machine
from calib.openpnp.gcode import (
    command_lines,
    java_regex_to_python,
    render_template,
    strip_comments,
)
from calib.openpnp.importer import import_machine
from calib.pnp.config import actuators, load_pnp_config, parse_pnp_config

#: Values for the TODOs of the fixture's import (inside its limits: Z [-42, -12]).
#: (width/height: the bottom camera's size once the cell takes real cameras.)
FILL = {"pick_z": "-40.0", "bottom_focus_z": "-21.0", "id": "0", "size_mm": "2.0",
        "park_xy": "[60.0, 50.0]", "grip_mm": "[-3.0, 0.0]", "xy": "[60.0, 50.0]",
        "width": "640", "height": "480"}


@pytest.fixture
def machine(tmp_path: Path) -> Path:
    p = tmp_path / "openpnp" / "machine.xml"
    p.parent.mkdir()
    shutil.copyfile(FIXTURE, p)
    return p


def _edit(p: Path, old: str, new: str) -> None:
    edit_file(p, old.encode(), new.encode())


def _import(machine: Path, out: Path, *extra: str) -> int:
    return main(["import-openpnp", str(machine), "--out", str(out), *extra])


def _fill(text: str, fill: dict[str, str] = FILL) -> str:
    return re.sub(r'^(\w+) = "TODO:[^\n]*"', lambda m: f"{m.group(1)} = {fill[m.group(1)]}",
                  text, flags=re.M)


_refused = refused


# ---------------------------------------------------------------------- what is imported
def test_import_takes_the_controller_axes_limits_and_heights_from_the_machine(
        machine, tmp_path, capsys):
    out = tmp_path / "cell.toml"
    assert _import(machine, out) == 0
    cfg = tomllib.loads(out.read_text())
    st = cfg["stage"]
    assert (st["port"], st["baud"], st["driver"]) == ("/dev/ttyUSB0", 115200, "grbl")
    assert (st["theta_axis"], st["z_axis"], st["home"]) == ("A", "Z", True)
    assert st["feed_mm_min"] == st["limits"]["max_feed_mm_min"] == 250.0 * 60
    assert st["limits"]["x"] == [0.0, 300.0] and st["limits"]["y"] == [0.0, 250.0]
    assert st["limits"]["theta"] == [-180.0, 180.0]  # limit-rotation="true"
    # nozzle heights = Z + head-offsets z (-12): soft limits [-30, 0], safe zone low -2
    assert st["nozzles"]["N1"] == {"z_axis": "Z", "z_sign": 1, "z_offset": -12.0,
                                   "rotation_axis": "A"}
    assert st["limits"]["z"] == [-42.0, -12.0]
    h = cfg["heights"]
    assert h["safe_z"] == -14.0 and h["tip_focus_z"] == -22.0 and h["z_feed_mm_min"] == 3000.0
    # head-offsets: nozzle (31, -4.5), head camera (0, 0), bottom camera (150, 40)
    assert cfg["nozzle"] == {"name": "N1", "nominal_offset_mm": [31.0, -4.5]}
    assert cfg["bottom_camera"]["head_xy"] == [119.0, 44.5]
    assert cfg["steps"]["tip_theta_deg"] == [-180.0, -135.0, -90.0, -45.0, 0.0, 45.0, 90.0,
                                             135.0]
    err = capsys.readouterr().err
    todos = re.findall(r'^\w+ = "TODO:', out.read_text(), flags=re.M)
    assert f"{len(todos)} value(s) to fill in" in err
    assert "heights.pick_z" in err and "slide.park_xy" in err


def test_actuators_are_the_driver_templates_rendered_for_on_and_off(machine, tmp_path):
    out = tmp_path / "cell.toml"
    assert _import(machine, out) == 0
    acts = tomllib.loads(out.read_text())["actuators"]
    # {True:M8}{False:M9} ; vacuum valve  -> M8 / M9, the comment removed
    assert (acts["vacuum"]["on"], acts["vacuum"]["off"]) == ("M8", "M9")
    assert acts["vacuum"]["dwell_s"] == pytest.approx(0.05)  # nozzle 50 ms + tip 0 ms
    assert (acts["blow_off"]["on"], acts["blow_off"]["off"]) == ("M7", "M9")
    sense = acts["vacuum"]["sense"]
    assert sense["read"] == ["M66 P0 L0", "$#=5399"]
    # part on [0.5, 1.5], part off [-0.5, 0.4]: holding above the gap's middle
    assert sense["holding_above"] == pytest.approx(0.45)


def test_the_filled_in_configuration_loads_reads_the_sense_and_dry_runs(machine, tmp_path,
                                                                         capsys):
    out = tmp_path / "cell.toml"
    assert _import(machine, out) == 0
    filled = tmp_path / "filled.toml"
    filled.write_text(_fill(out.read_text()))
    cfg = load_pnp_config(filled)
    vac = actuators(cfg)["vacuum"]
    assert vac.lines(True) == ("M8",) and vac.lines(False) == ("M9",)
    assert vac.sense.reading(["[PARAM:5399=1]", "ok"], "vacuum").holding
    assert not vac.sense.reading(["[PARAM:5399=0]", "ok"], "vacuum").holding
    capsys.readouterr()
    assert main(["cell", "--config", str(filled), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "inside the limits and the Safe Z rule" in text
    assert "M8" in text and "G1 Z-2.0000" in text  # Safe Z -14 = raw Z -2 (offset -12)


def test_an_unfilled_todo_is_refused_naming_its_key(machine, tmp_path, capsys):
    out = tmp_path / "cell.toml"
    assert _import(machine, out) == 0
    with pytest.raises(ConfigError, match=r"`heights\.pick_z`: not filled in yet"):
        load_pnp_config(out)
    one_left = _fill(out.read_text(), {**FILL, "grip_mm": '"TODO: later"'})
    with pytest.raises(ConfigError, match=r"`slide\.grip_mm`: not filled in yet: 'TODO: later'"):
        parse_pnp_config(one_left, path=tmp_path / "x.toml")
    capsys.readouterr()
    _refused(capsys, main(["cell", "--config", str(out), "--dry-run"]), "heights.pick_z",
             "not filled in")


def test_an_existing_configuration_is_kept_and_the_machine_file_never_written(
        machine, tmp_path, capsys):
    before = machine.read_bytes()
    out = tmp_path / "cell.toml"
    out.write_text("# my old cell\n")
    assert _import(machine, out) == 0
    kept = [p for p in tmp_path.glob("cell.*.toml")]
    assert len(kept) == 1 and kept[0].read_text() == "# my old cell\n"
    assert "kept the previous cell.toml" in capsys.readouterr().err
    _refused(capsys, _import(machine, machine), "one of this command's inputs")
    assert machine.read_bytes() == before


def test_without_out_the_configuration_goes_to_stdout(machine, capsys):
    assert main(["import-openpnp", str(machine)]) == 0
    cap = capsys.readouterr()
    assert tomllib.loads(cap.out)["stage"]["port"] == "/dev/ttyUSB0"
    assert "to fill in" in cap.err


# ---------------------------------------------------------------------- other machines
def test_marlin_firmware_tcp_and_a_double_valued_pump(machine, tmp_path):
    _edit(machine, 'communications="serial"', 'communications="tcp"')
    _edit(machine, '<homing-fiducial-location', '<detected-firmware><![CDATA[FIRMWARE_NAME:'
          'Marlin 2.1.2 (Jul 2023)]]></detected-firmware>\n<homing-fiducial-location')
    _edit(machine, 'id="VAC1" name="VAC1" value-type="Boolean"',
          'id="VAC1" name="VAC1" value-type="Double" default-on-double="255.0" '
          'default-off-double="0.0"')
    _edit(machine, '<command head-mountable-id="VAC1" type="ACTUATE_BOOLEAN_COMMAND">',
          '<command head-mountable-id="VAC1" type="ACTUATE_DOUBLE_COMMAND">\n'
          '<text><![CDATA[M106 P{Index} S{IntegerValue} (fan pin as the pump)]]></text>\n'
          '</command>\n<command head-mountable-id="VACX" type="ACTUATE_BOOLEAN_COMMAND">')
    res = import_machine(read_machine(machine))
    cfg = tomllib.loads(res.text)
    assert cfg["stage"]["port"] == "socket://localhost:23" and "baud" not in cfg["stage"]
    assert (cfg["stage"]["driver"], cfg["stage"]["dialect"]) == ("gcode", "marlin")
    assert (cfg["actuators"]["vacuum"]["on"], cfg["actuators"]["vacuum"]["off"]) == (
        "M106 P0 S255", "M106 P0 S0")


def test_a_mapped_z_and_inches_in_an_axis_are_converted(machine, tmp_path, capsys):
    # N1's Z through a ReferenceMappedAxis that negates it (a shared Z): height = -Z + 5
    _edit(machine, '<axis class="org.openpnp.machine.reference.axis.ReferenceVirtualAxis" '
          'id="AXS_ZCAM"',
          '<axis class="org.openpnp.machine.reference.axis.ReferenceMappedAxis" id="AXS_ZN" '
          'name="ZN" type="Z" input-axis-id="AXS_Z">\n'
          '<map-input0 value="0.0" units="Millimeters"/>'
          '<map-output0 value="5.0" units="Millimeters"/>\n'
          '<map-input1 value="1.0" units="Millimeters"/>'
          '<map-output1 value="4.0" units="Millimeters"/>\n</axis>\n'
          '<axis class="org.openpnp.machine.reference.axis.ReferenceVirtualAxis" id="AXS_ZCAM"')
    _edit(machine, 'axis-Z-id="AXS_Z" axis-rotation-id="AXS_C" id="N1"',
          'axis-Z-id="AXS_ZN" axis-rotation-id="AXS_C" id="N1"')
    _edit(machine, '<soft-limit-high value="300.0" units="Millimeters"/>',
          '<soft-limit-high value="10.0" units="Inches"/>')
    out = tmp_path / "cell.toml"
    assert _import(machine, out) == 0
    cfg = tomllib.loads(out.read_text())
    assert cfg["stage"]["limits"]["x"] == [0.0, 254.0]
    assert "10 inches (line" in capsys.readouterr().err
    n1 = cfg["stage"]["nozzles"]["N1"]
    assert (n1["z_sign"], n1["z_offset"]) == (-1, 5.0 - 12.0)
    # raw Z in [-30, 0] -> heights -Z - 7 in [-7, 23]; safe zone raw [-2, 0] -> [-7, -5]
    assert cfg["stage"]["limits"]["z"] == [-7.0, 23.0]
    assert cfg["heights"]["safe_z"] == -7.0


def test_what_openpnp_does_not_say_becomes_a_todo(machine, tmp_path):
    _edit(machine, '<text><![CDATA[$H ; home all axes]]></text>', '<text>G28</text>')
    _edit(machine, 'soft-limit-low-enabled="true" soft-limit-high-enabled="true" '
          'safe-zone-low-enabled="true"', 'soft-limit-low-enabled="false" '
          'soft-limit-high-enabled="true" safe-zone-low-enabled="false"')
    _edit(machine, 'unique-id="/dev/video2"', 'unique-id="USB Camera 046d:0825"')
    res = import_machine(read_machine(machine))
    todo = dict(res.todos)
    for key in ("stage.driver", "stage.limits.z", "heights.safe_z", "heights.pick_z"):
        assert key in todo, (key, sorted(todo))
    assert "firmware" in todo["stage.driver"]
    assert "USB Camera 046d:0825" in res.text  # the device, named for the user


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize("old, new, words", [
    ("<openpnp-machine>", "<machine-config>", ("not an OpenPnP machine.xml",)),
    ('units="Millimeters" max-feed-rate', 'units="Inches" max-feed-rate',
     ("speaks Inches", "millimetres", "nothing was written")),
    ('class="org.openpnp.machine.reference.driver.GcodeAsyncDriver"',
     'class="org.openpnp.machine.reference.driver.NullDriver"', ("no G-code driver",)),
    ('<nozzle class="org.openpnp.machine.reference.ReferenceNozzle" axis-X-id="AXS_X"',
     '<nozzle class="org.openpnp.machine.reference.ReferenceNozzle" id="N2" name="N2"/>\n'
     '<nozzle class="org.openpnp.machine.reference.ReferenceNozzle" axis-X-id="AXS_X"',
     ("2 nozzles", "--nozzle")),
])
def test_bad_machine_files_are_refused_with_exit_2_and_nothing_written(
        machine, tmp_path, capsys, old, new, words):
    if old == "<openpnp-machine>":
        _edit(machine, "</openpnp-machine>", "</machine-config>")
    _edit(machine, old, new)
    out = tmp_path / "cell.toml"
    _refused(capsys, _import(machine, out), *words)
    assert not out.exists()


def test_missing_machine_file_is_refused(tmp_path, capsys):
    _refused(capsys, _import(tmp_path / "nope.xml", tmp_path / "c.toml"), "no such file")


# ---------------------------------------------------------------------- OpenPnP's templates
def test_templates_render_as_openpnp_substitutes_them():
    on = {"True": True, "False": None, "Id": "A1", "Name": "Vac", "Index": 3,
          "BooleanValue": True}
    off = {**on, "True": None, "False": False, "BooleanValue": False}
    t = "{True:M42 P8 S255}{False:M42 P8 S0}"
    assert (render_template(t, on), render_template(t, off)) == ("M42 P8 S255", "M42 P8 S0")
    assert render_template("M800 ; {Name} {BooleanValue} {Index:%02d}", on) == \
        "M800 ; Vac true 03"
    # Java's %.1f rounds half up (2.25 -> 2.3, 0.15 -> 0.2); an unknown variable stays
    assert render_template("M3 S{DoubleValue:%.1f} {Unknown}", {"DoubleValue": 2.25}) == \
        "M3 S2.3 {Unknown}"
    assert render_template("S{DoubleValue:%.1f}", {"DoubleValue": 0.15}) == "S0.2"
    assert strip_comments("G4 P0 (wait for it) ; done") == "G4 P0"
    assert command_lines("M8 ; on\n\n  (only a comment)\nG4 P100") == ["M8", "G4 P100"]
    rx = re.compile(java_regex_to_python(r"^ok V:(?<Value>-?\d+).*"))
    assert rx.search("ok V:16402 C:1").group("value") == "16402"
    assert rx.search("echo ok V:1") is None  # OpenPnP matches the whole line


def test_real_cameras_are_written_with_their_devices_and_sizes(machine):
    # (what the importer writes once the cell takes real cameras: [head_camera] device = ...)
    res = import_machine(read_machine(machine), real_cameras=True)
    cfg = tomllib.loads(res.text)
    head, bottom = cfg["head_camera"], cfg["bottom_camera"]
    assert (head["source"], head["device"], head["width"], head["height"]) == (
        "opencv", 0, 640, 480)  # OpenCvCamera device-index, preferred-width/height
    assert (bottom["source"], bottom["device"]) == ("opencv", "/dev/video2")  # unique-id
    todo = dict(res.todos)
    assert "format id" in todo["bottom_camera.width"] and "bottom_camera.height" in todo
    assert "sim" not in cfg and "sim.slide.xy" not in todo


def test_rendered_cameras_make_a_rehearsal_that_loads_once_filled_in(machine, tmp_path):
    # (the form for a cell whose cameras are rendered: the [sim] table from OpenPnP's values)
    res = import_machine(read_machine(machine), real_cameras=False)
    cfg = tomllib.loads(res.text)
    assert cfg["head_camera"]["source"] == cfg["bottom_camera"]["source"] == "sim"
    assert cfg["sim"]["head_camera"]["scale"] == pytest.approx((0.0198 + 0.0201) / 2)
    assert cfg["sim"]["bottom_camera"]["center_xy"] == [150.0, 40.0]
    assert cfg["sim"]["nozzle"]["offset_mm"] == [31.0, -4.5]
    assert "sim.slide.xy" in dict(res.todos)
    loaded = parse_pnp_config(_fill(res.text), path=tmp_path / "rehearsal.toml")
    assert loaded.sim is not None and loaded.head_camera.source == "sim"
    out = tmp_path / "cell.toml"
    assert _import(machine, out, "--rehearsal") == 0
    assert tomllib.loads(out.read_text())["bottom_camera"]["source"] == "sim"


def test_a_template_with_escaped_braces_renders_its_inner_variable(machine):
    # OpenPnP substitutes True/False first, unescaping <(( ))> into braces, then Index
    _edit(machine, '<text><![CDATA[{True:M8}{False:M9} ; vacuum valve]]></text>',
          '<text><![CDATA[{True:M42 P<((Index))> S255}{False:M42 P<((Index))> S0}]]></text>')
    _edit(machine, 'id="VAC1" name="VAC1" value-type="Boolean" driver-id="DRV1" '
          'coordinated-before-actuate="true" coordinated-after-actuate="false" '
          'coordinated-before-read="true" index="0"',
          'id="VAC1" name="VAC1" value-type="Boolean" driver-id="DRV1" '
          'coordinated-before-actuate="true" coordinated-after-actuate="false" '
          'coordinated-before-read="true" index="8"')
    acts = tomllib.loads(import_machine(read_machine(machine)).text)["actuators"]
    assert (acts["vacuum"]["on"], acts["vacuum"]["off"]) == ("M42 P8 S255", "M42 P8 S0")


def test_a_template_openpnp_could_not_render_is_a_todo(machine):
    # Java's String.format("%d", true) throws: OpenPnP could not send it either
    _edit(machine, '<text><![CDATA[{True:M7}{False:M9}]]></text>',
          '<text><![CDATA[{BooleanValue:M7 S%d}]]></text>')
    res = import_machine(read_machine(machine))
    todo = dict(res.todos)
    assert "does not render" in todo["actuators.blow_off.on"]
    with pytest.raises(ConfigError, match="actuators.blow_off.on"):
        parse_pnp_config(_fill(res.text, {**FILL, "on": '"TODO: still"', "off": '"TODO"'}),
                         path="x.toml")
