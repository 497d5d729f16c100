"""A camera measured at two heights means in OpenPnP what it means in the calibration.

OpenPnP's 3D units per pixel (``AbstractCamera.getUnitsPerPixel(z)``) is transcribed in
``tests/openpnp_ref.py`` independently of ``calib.openpnp``; the exported machine.xml is
read back as OpenPnP reads it and its pixel → machine map at an object's Z must be the
calibration's at that height (the height model through the camera link, as
``CellCalibration.part_on_nozzle(part_mm=)`` does) at the measured heights, between and a
little beyond them. Where OpenPnP's model cannot follow (a tilted camera: the point under
its centre moves with height; a principal point off OpenPnP's centre pixel) the residual
is the loss the export states, and it is refused above ``--max-loss-um``.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from openpnp_cells import FIXTURE, edit_file, height_model, links, refused, write_cell
from openpnp_ref import camera

from calib.errors import MachineFileError
from calib.height import HeightModel
from calib.openpnp import ExportOptions, patch_machine, read_calibration, read_machine
from calib.openpnp.export import template_machine
from calib.pnp.heights import to_calibrated_height
from calib.pnp.ops import CellCalibration

EXACT_MM = 1e-5
# The fixture's Z: the nozzle reaches [-42, -12] (axis [-30, 0], head-offsets z -12), the
# bottom camera's focal plane is at -22, the head camera has a virtual Z axis at 0.
BOTTOM_Z = (-21.0, -18.0)   # the slide (its mark 1 mm below the tip) in focus, then 3 mm up
HEAD_Z = (-40.0, -38.4)     # the bed's surface, a 1.6 mm spacer on it
CAM_BOT_Z = -22.0


def _openpnp_centre_px(root, cam_id, size):
    """The ideal pixel OpenPnP's centre pixel (W/2, H/2 of the transformed image) sees:
    the ref's image steps (affine without a lens) inverted."""
    cam = camera(root, cam_id, size)
    base = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    q, (w, h) = cam.transform_points(base)
    a = np.column_stack([q[1] - q[0], q[2] - q[0]])
    return np.linalg.solve(a, np.array([w / 2, h / 2]) - q[0])


def _cell(tmp_path, *, tilt_up=(0.0, 0.0), tilt_down=(0.0, 0.0), pp=None, heads=True,
          bottoms=True):
    lk = links()
    hm = {}
    if bottoms:
        hm["up"] = height_model(lk.stage_T_uppixel.matrix, (640, 480), *BOTTOM_Z, distance=45.0,
                                tilt=tilt_up, looking="up",
                                principal_point=None if pp is None else pp["up"])
    if heads:
        hm["down"] = height_model(lk.head_T_downpixel.matrix, (640, 480), *HEAD_Z,
                                  distance=60.0, tilt=tilt_down, looking="down",
                                  principal_point=None if pp is None else pp["down"])
    return lk, write_cell(tmp_path, lk, height_models=hm)


def _export(tmp_path, cell, machine=FIXTURE, **opts):
    m = None
    if machine is not None:
        m = tmp_path / "machine.xml"
        m.write_bytes(Path(machine).read_bytes())
    mx = template_machine() if m is None else read_machine(m)
    res = patch_machine(mx, read_calibration(cell), ExportOptions(**opts))
    return res, ET.fromstring(res.data)


def _ours(lk, meta, which, raw, z):
    """The calibration's map at height z (the cell's own functions)."""
    hm = HeightModel.from_dict(meta["model"])
    q = to_calibrated_height(hm, meta["z_cal"], raw, z)
    cal = CellCalibration(lk)
    if which == "up":
        return np.array([cal.uppixel_to_stage(p) for p in q])
    return np.array([cal.downpixel_to_stage(p, head_xy=(0.0, 0.0)) for p in q])


def _grid(n=9):
    gx, gy = np.meshgrid(np.linspace(0, 639, n), np.linspace(0, 479, n))
    return np.column_stack([gx.ravel(), gy.ravel()])


def _residual(lk, cell, root, zs_up, zs_down):
    import json

    meta = json.loads(Path(cell).read_text())["height_models"]
    raw = _grid()
    out = {}
    if zs_up is not None:
        up = camera(root, "CAM_BOT", (640, 480))
        z_cal = meta["up"]["z_cal"]
        out["up"] = max(float(np.max(np.linalg.norm(
            _ours(lk, meta["up"], "up", raw, z)
            - up.pixel_location(raw, None, CAM_BOT_Z + (z - z_cal)), axis=1))) for z in zs_up)
    if zs_down is not None:
        down = camera(root, "CAM_TOP", (640, 480))
        out["down"] = max(float(np.max(np.linalg.norm(
            _ours(lk, meta["down"], "down", raw, z)
            - down.pixel_location(raw, np.zeros(2), z), axis=1))) for z in zs_down)
    return out


UP_ZS = np.linspace(BOTTOM_Z[0] - 1.0, BOTTOM_Z[1] + 1.0, 6)
DOWN_ZS = np.linspace(HEAD_Z[0] - 0.5, HEAD_Z[1] + 0.5, 5)


def test_openpnp_maps_pixels_at_every_height_as_the_calibration_does(tmp_path):
    """Untilted cameras whose principal point is OpenPnP's centre pixel: OpenPnP's linear
    units per pixel is the pinhole's, to rounding, at the measured heights and beyond."""
    lk, cell = _cell(tmp_path / "a")
    _, root = _export(tmp_path / "a", cell, max_loss_um=10.0)  # OpenPnP's centre pixels
    pp = {"up": _openpnp_centre_px(root, "CAM_BOT", (640, 480)),
          "down": _openpnp_centre_px(root, "CAM_TOP", (640, 480))}
    lk, cell = _cell(tmp_path / "b", pp=pp)
    res, root = _export(tmp_path / "b", cell)
    got = _residual(lk, cell, root, UP_ZS, DOWN_ZS)
    assert got["up"] < EXACT_MM and got["down"] < EXACT_MM, got
    assert res.heights["bottom"].loss_mm < EXACT_MM and res.heights["head"].loss_mm < EXACT_MM
    top = next(c for c in root.iter("camera") if c.get("id") == "CAM_TOP")
    assert top.get("enable-units-per-pixel-3-d") == "true"
    assert float(top.find("units-per-pixel").get("z")) == HEAD_Z[0]
    assert float(top.find("units-per-pixel-secondary").get("z")) == HEAD_Z[1]
    assert float(top.find("camera-primary-z").get("value")) == 0.0  # its head-offsets z
    assert float(top.find("default-z").get("value")) == HEAD_Z[0]
    bot = next(c for c in root.iter("camera") if c.get("id") == "CAM_BOT")
    assert float(bot.find("units-per-pixel").get("z")) == CAM_BOT_Z  # the focal plane
    assert float(bot.find("units-per-pixel-secondary").get("z")) == pytest.approx(
        CAM_BOT_Z + BOTTOM_Z[1] - BOTTOM_Z[0])
    assert float(bot.find("default-z").get("value")) == CAM_BOT_Z
    # the check can fail: OpenPnP at one height (3D off) is off by tens of µm at the others
    bot.set("enable-units-per-pixel-3-d", "false")
    top.set("enable-units-per-pixel-3-d", "false")
    off = _residual(lk, cell, root, UP_ZS, DOWN_ZS)
    assert off["up"] > 0.02 and off["down"] > 0.01, off


def test_the_principal_point_off_openpnps_centre_is_a_small_stated_loss(tmp_path):
    """Our image centre ((W−1)/2) is half a pixel from OpenPnP's (and a 92° rotation's
    enlarged frame moves OpenPnP's further): OpenPnP scales about its own, so the point it
    keeps moves a little with height: about 1 µm over 3 mm, stated (and refused at the
    default --max-loss-um 1 when above it)."""
    lk, cell = _cell(tmp_path)
    res, root = _export(tmp_path, cell, max_loss_um=10.0)
    got = _residual(lk, cell, root, np.linspace(*BOTTOM_Z, 5), np.linspace(*HEAD_Z, 5))
    for role, key in (("bottom", "up"), ("head", "down")):
        stated = res.heights[role].loss_mm
        assert 1e-5 < stated < 2e-3
        assert got[key] == pytest.approx(stated, rel=0.05, abs=2e-6)


def test_a_tilted_camera_is_refused_with_its_drift_and_accepted_with_the_loss(tmp_path):
    """0.5° of tilt moves the point under the bottom camera's centre 26 µm over 3 mm of
    height: OpenPnP keeps it fixed. Refused at 1 µm, naming the loss and the drift; with
    a larger --max-loss-um the residual OpenPnP shows is the loss stated."""
    lk, cell = _cell(tmp_path, tilt_up=(0.5, 0.0), heads=False)
    with pytest.raises(MachineFileError, match=r"CAM_BOT.*off by up to (\d+\.\d+) µm.*"
                       r"moves (2[0-9]\.\d) µm between -21 and -18 mm.*--no-heights "
                       r"\(OpenPnP is then off by up to \d{3}\.\d µm"):
        _export(tmp_path, cell)
    res, root = _export(tmp_path, cell, max_loss_um=100.0)
    stated = res.heights["bottom"].loss_mm
    got = _residual(lk, cell, root, np.linspace(*BOTTOM_Z, 5), None)["up"]
    assert 0.01 < stated < 0.05 and got == pytest.approx(stated, rel=0.05)
    assert res.heights["bottom"].one_height_mm > 5 * stated  # one height: far worse
    assert any("two heights" in n and "centre moves" in n for n in res.notes)
    # written at one height instead (--no-heights): no 3D setting, the primary kept
    res, root = _export(tmp_path, cell, heights=False)
    bot = next(c for c in root.iter("camera") if c.get("id") == "CAM_BOT")
    assert bot.get("enable-units-per-pixel-3-d") is None and bot.find(
        "units-per-pixel-secondary") is None
    assert any("--no-heights" in n for n in res.notes)


def test_a_one_height_camera_switches_a_left_over_3d_setting_off(tmp_path):
    """A secondary measurement from OpenPnP's own calibration belongs to the old units per
    pixel: with the new primary it would interpolate to a wrong scale."""
    m = tmp_path / "m.xml"
    m.write_bytes(FIXTURE.read_bytes())
    edit_file(m, b'<units-per-pixel units="Millimeters" x="0.0198" y="0.0201" z="-10.0" '
                 b'rotation="0.0"/>',
              b'<units-per-pixel units="Millimeters" x="0.0198" y="0.0201" z="-10.0" '
              b'rotation="0.0"/>\n<units-per-pixel-secondary units="Millimeters" x="0.0210" '
              b'y="0.0211" z="10.0" rotation="0.0"/>\n<camera-primary-z value="0.0" '
              b'units="Millimeters"/>\n<camera-secondary-z value="0.0" units="Millimeters"/>'
              b'\n<default-z value="0.0" units="Millimeters"/>')
    edit_file(m, b'id="CAM_TOP" name="Top"', b'id="CAM_TOP" name="Top" '
                                              b'enable-units-per-pixel-3-d="true"')
    cell = write_cell(tmp_path / "c", links())
    res, root = _export(tmp_path / "c", cell, machine=m)
    top = camera(root, "CAM_TOP", (640, 480))
    assert not top.calibrated_3d()
    np.testing.assert_array_equal(top.units_per_pixel(5.0), top.upp)
    assert any("3D units per pixel switched off" in n for n in res.notes)


def test_heights_outside_openpnps_z_range_are_refused_and_an_offset_fixes_them(tmp_path):
    """Heights in another Z frame than OpenPnP's nozzle Z: refused naming the range and the
    offset option; --z-offset moves them into OpenPnP's frame."""
    lk = links()
    hm = {"down": height_model(lk.head_T_downpixel.matrix, (640, 480), 10.0, 11.6,
                               distance=60.0, looking="down")}
    cell = write_cell(tmp_path, lk, height_models=hm)
    with pytest.raises(MachineFileError, match=r"nozzle Z 10 mm.*outside OpenPnP's nozzle Z "
                       r"range \[-42, -12\].*--z-offset"):
        _export(tmp_path, cell)
    res, root = _export(tmp_path, cell, z_offset_mm=-50.0)
    top = next(c for c in root.iter("camera") if c.get("id") == "CAM_TOP")
    assert float(top.find("units-per-pixel").get("z")) == -40.0
    assert float(top.find("units-per-pixel-secondary").get("z")) == pytest.approx(-38.4)


def test_a_camera_moving_on_a_real_z_axis_is_refused(tmp_path):
    lk, cell = _cell(tmp_path, bottoms=False)
    m = tmp_path / "m.xml"
    m.write_bytes(FIXTURE.read_bytes())
    edit_file(m, b'axis-Z-id="AXS_ZCAM"', b'axis-Z-id="AXS_Z"')
    with pytest.raises(MachineFileError, match="CAM_TOP.*moves in Z on axis 'Z'"):
        _export(tmp_path, cell, machine=m)


def test_the_template_gets_both_heights_and_the_cli_prints_them(tmp_path, capsys):
    from calib.cli import main

    lk, cell = _cell(tmp_path)
    out = tmp_path / "machine.xml"
    assert main(["export", str(cell), "--format", "openpnp", "--out", str(out),
                 "--max-loss-um", "5"]) == 0
    text = capsys.readouterr().out
    assert re.search(r"CAM_TOP|C1", text) and "units-per-pixel-secondary" in text
    assert "enable-units-per-pixel-3-d: (absent) → true" in text
    root = ET.fromstring(out.read_bytes())
    assert camera(root, "C1", (640, 480)).calibrated_3d()
    assert camera(root, "C2", (640, 480)).calibrated_3d()
    code = main(["export", str(cell), "--format", "openpnp", "--out", str(tmp_path / "b.xml"),
                 "--z-offset", "nan"])
    refused(capsys, code, "--z-offset")


def _hyphen(name: str) -> str:
    """SimpleXML's HyphenStyle (stream/Splitter.java + HyphenBuilder.java), transcribed:
    acronyms (2+ capitals) kept, a word's first letter lower-cased, numbers their own."""
    out, i, n = [], 0, len(name)
    while i < n:
        j = i
        while j < n and name[j].isupper():
            j += 1
        if j - i > 1:  # acronym(): the last capital starts the next word
            if j < n:
                j -= 1
            out.append(name[i:j])
            i = j
            continue
        j = i
        while j < n and name[j].isalpha() and (j == i or not name[j].isupper()):
            j += 1
        if j > i:
            out.append(name[i].lower() + name[i + 1:j])
            i = j
        j = i
        while j < n and name[j].isdigit():
            j += 1
        if j > i:
            out.append(name[i:j])
            i = j
    return "-".join(out)


def test_the_names_written_are_openpnps_serializer_names():
    """The Java fields, through SimpleXML's HyphenStyle, give the names the export
    writes: the rule also gives names of OpenPnP's own files (axis-X-id, ...)."""
    from calib.openpnp.heights import ENABLE_3D

    for field, name in (("axisXId", "axis-X-id"), ("flipX", "flip-x"),
                        ("accelerationPerSecond2", "acceleration-per-second-2"),
                        ("enableUnitsPerPixel3D", ENABLE_3D),
                        ("unitsPerPixelSecondary", "units-per-pixel-secondary"),
                        ("cameraPrimaryZ", "camera-primary-z"),
                        ("cameraSecondaryZ", "camera-secondary-z"), ("defaultZ", "default-z"),
                        ("backlashOffset", "backlash-offset"),
                        ("backlashCompensationMethod", "backlash-compensation-method")):
        assert _hyphen(field) == name
    assert ENABLE_3D == "enable-units-per-pixel-3-d"


def test_a_session_calibration_at_two_heights_is_written_at_its_heights_plus_the_offset():
    """`calib heights` (a camera on the head at z 0 and 1.6): OpenPnP's Z = its heights +
    --z-offset; OpenPnP's map at each height follows the model (up to the translation a
    session does not know) as closely as the loss stated."""
    from calib.openpnp import Calibrated, CameraMap
    from calib.openpnp.source import Heights
    from calib.transform import Transform2D

    m = Transform2D.from_xytheta(-6.4, 4.8, 0.0, scale=0.02, mirrored=True, target="head",
                                 source="pixel").matrix
    entry = height_model(m, (640, 480), 0.0, 1.6, distance=60.0, looking="down")
    hm = HeightModel.from_dict(entry["model"])
    cal = Calibrated(Path("calibration.json"), "session",
                     CameraMap((640, 480), None, np.asarray(m), False), None, None, None, True,
                     (), False, {"head": Heights(hm, 0.0, "height_model")})
    res = patch_machine(template_machine(), cal, ExportOptions(z_offset_mm=-40.0,
                                                               max_loss_um=5.0))
    root = ET.fromstring(res.data)
    cam = camera(root, "C1", (640, 480))
    assert cam.calibrated_3d() and cam.upp_z == -40.0 and cam.upp_secondary[2] == -38.4
    raw = _grid()
    worst = 0.0
    for z in np.linspace(0.0, 1.6, 5):
        q = to_calibrated_height(hm, 0.0, raw, z)
        ours = q @ m[:2, :2].T + m[:2, 2]
        d = cam.pixel_location(raw, np.zeros(2), z - 40.0) - ours
        c = cam.pixel_location(np.array([[320.0, 240.0]]), np.zeros(2), -40.0)[0] - (
            np.array([320.0, 240.0]) @ m[:2, :2].T + m[:2, 2])
        worst = max(worst, float(np.max(np.linalg.norm(d - c, axis=1))))
    assert worst == pytest.approx(res.heights["head"].loss_mm, rel=0.05, abs=2e-6)
    assert any("calib heights --z" in n for n in res.notes)
