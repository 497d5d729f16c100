"""The exported numbers mean in OpenPnP what the calibration means here.

OpenPnP's pixel-to-machine mapping is implemented from its source in
``tests/openpnp_ref.py`` (image steps, units per pixel, head offsets, the Y flip, its
centre pixel, the nozzle move with runout), independently of ``calib.openpnp``; the
machine.xml the export writes is read back as OpenPnP reads it, and its mapping must
reproduce ``CellCalibration.downpixel_to_stage``, ``uppixel_to_stage`` and
``nozzle_over`` to ≤ 1 µm (they agree to rounding: the tolerance asserted is 10 nm).
Where OpenPnP's model cannot represent a calibration (an anisotropic scale along the
pixel axes of a rotated camera, a projective map), the residual is stated and checked.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest
from openpnp_cells import FIXTURE, lens_for, links, write_cell
from openpnp_ref import RefCamera, RefNozzle, camera, java_bounding_rect

from calib.errors import MachineFileError
from calib.openpnp import ExportOptions, patch_machine, read_calibration, read_machine
from calib.openpnp.export import template_machine
from calib.openpnp.source import Calibrated, CameraMap
from calib.pnp.ops import CellCalibration
from calib.transform import Transform2D

EXACT_MM = 1e-5  # 10 nm: the export is exact to rounding (the issue asks ≤ 1 µm)

CASES = {
    # name: (links kwargs, head size, bottom size, head lens, bottom lens)
    "sim cell": (dict(), (640, 480), (640, 480), None, None),
    "lenses, HD": (dict(down_deg=-0.7, up_deg=-88.5, down_scale=0.012, up_scale=0.018,
                        runout=(-0.041, 0.063)), (1280, 720), (1280, 720),
                   dict(k1=-0.08, k2=0.02, p1=4e-4, p2=-3e-4, k3=-0.004),
                   dict(k1=0.05, k2=-0.01)),
    "odd sizes": (dict(down_deg=33.3, up_deg=171.0, up_mirrored=True, down_mirrored=False),
                  (641, 479), (799, 601), dict(k1=-0.03), None),
    "right angles": (dict(down_deg=90.0, up_deg=180.0, runout=(0.0, 0.05)), (640, 480),
                     (640, 480), None, None),
    "upright": (dict(down_deg=0.0, up_deg=0.0, up_mirrored=True, runout=(0.02, 0.0)),
                (800, 600), (640, 480), None, None),
}


def _export(tmp_path: Path, name: str, machine=None, **opts):
    kw, hsize, bsize, hl, bl = CASES[name]
    lk = links(down_size=hsize, **kw)
    hlens = None if hl is None else lens_for(hsize, **hl)
    blens = None if bl is None else lens_for(bsize, **bl)
    p = write_cell(tmp_path, lk, head_size=hsize, bottom_size=bsize, head_lens=hlens,
                   bottom_lens=blens)
    cal = read_calibration(p)
    if machine is not None:  # the fixture's head camera captures at the case's size
        data = Path(machine).read_bytes().replace(
            b'preferred-width="640" preferred-height="480"',
            f'preferred-width="{hsize[0]}" preferred-height="{hsize[1]}"'.encode())
        machine = tmp_path / "machine.xml"
        machine.write_bytes(data)
    mx = template_machine() if machine is None else read_machine(machine)
    res = patch_machine(mx, cal, ExportOptions(**opts))
    root = ET.fromstring(res.data)
    return CellCalibration(lk), hlens, blens, hsize, bsize, root, res


def _raw_grid(size, n=7):
    w, h = size
    gx, gy = np.meshgrid(np.linspace(0, w - 1, n), np.linspace(0, h - 1, n))
    return np.vstack([np.column_stack([gx.ravel(), gy.ravel()]),
                      [[(w - 1) / 2, (h - 1) / 2], [w / 2, h / 2]]])


def _ideal(lens, raw):
    return raw.copy() if lens is None else lens.undistort(raw)


def _ids(root):
    down = next(c for c in root.iter("camera") if c.get("looking") == "Down").get("id")
    up = next(c for c in root.iter("camera") if c.get("looking") == "Up").get("id")
    noz = next(root.iter("nozzle")).get("id")
    return down, up, noz


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("machine", [None, FIXTURE], ids=["template", "fixture"])
def test_openpnp_maps_pixels_and_moves_the_nozzle_as_the_calibration_does(tmp_path, name,
                                                                          machine):
    cal, hlens, blens, hsize, bsize, root, _ = _export(tmp_path, name, machine)
    down_id, up_id, noz_id = _ids(root)
    down, up = camera(root, down_id, hsize), camera(root, up_id, bsize)
    nozzle = RefNozzle.from_xml(root, noz_id)
    rng = np.random.default_rng(len(name))
    raw_d, raw_u = _raw_grid(hsize), _raw_grid(bsize)
    for _ in range(3):
        s = rng.uniform([0, 0], [300, 250])
        ours = np.array([cal.downpixel_to_stage(p, head_xy=s) for p in _ideal(hlens, raw_d)])
        theirs = down.pixel_location(raw_d, s)
        assert np.max(np.linalg.norm(ours - theirs, axis=1)) < EXACT_MM
        theta = float(rng.uniform(-180, 180))
        ours = np.array([cal.nozzle_over(p, head_xy=s, theta_deg=theta).xy
                         for p in _ideal(hlens, raw_d)])
        theirs = np.array([nozzle.head_location(q, theta) for q in theirs])
        assert np.max(np.linalg.norm(ours - theirs, axis=1)) < EXACT_MM
    ours = np.array([cal.uppixel_to_stage(p) for p in _ideal(blens, raw_u)])
    theirs = up.pixel_location(raw_u, None)
    assert np.max(np.linalg.norm(ours - theirs, axis=1)) < EXACT_MM


def test_a_mistake_of_half_a_pixel_in_the_centre_would_be_seen(tmp_path):
    """The check can fail: the geometric centre ((W−1)/2) instead of OpenPnP's (W/2) is
    half a pixel off, 14 µm at 20 µm/px."""
    cal, _, _, hsize, _, root, _ = _export(tmp_path, "sim cell")
    down = camera(root, _ids(root)[0], hsize)
    raw = _raw_grid(hsize)
    q, (w, h) = down.transform_points(raw)
    wrong = down.location(np.zeros(2)) + np.column_stack(
        [(q[:, 0] - (w - 1) / 2) * down.upp[0], -(q[:, 1] - (h - 1) / 2) * down.upp[1]])
    ours = np.array([cal.downpixel_to_stage(p, head_xy=(0, 0)) for p in raw])
    assert np.min(np.linalg.norm(ours - wrong, axis=1)) > 0.010


def test_keeping_the_head_camera_offsets_shifts_every_location_and_no_move(tmp_path):
    """--frame head-camera: OpenPnP's coordinates are the calibration's plus one shift;
    the nozzle moves it commands are the same."""
    moved = tmp_path / "machine.xml"
    moved.write_bytes(FIXTURE.read_bytes().replace(
        b'<head-offsets units="Millimeters" x="0.0" y="0.0" z="0.0" rotation="0.0"/>\n'
        b'                  <calibration enabled="false">',
        b'<head-offsets units="Millimeters" x="12.5" y="-3.25" z="0.0" rotation="0.0"/>\n'
        b'                  <calibration enabled="false">'))
    with pytest.raises(MachineFileError, match="--frame head-camera.*--frame\n?.*calibration"):
        _export(tmp_path / "a", "sim cell", moved)
    cal, _, _, hsize, bsize, root, res = _export(tmp_path / "b", "sim cell", moved,
                                                 frame="head-camera")
    down_id, up_id, noz_id = _ids(root)
    down, up = camera(root, down_id, hsize), camera(root, up_id, bsize)
    np.testing.assert_array_equal(down.head_offsets, [12.5, -3.25])
    shift = down.head_offsets - res.fits["head"].location
    nozzle = RefNozzle.from_xml(root, noz_id)
    raw = _raw_grid(hsize)
    s = np.array([100.0, 80.0])
    ours = np.array([cal.downpixel_to_stage(p, head_xy=s) for p in raw])
    theirs = down.pixel_location(raw, s)
    assert np.max(np.linalg.norm(ours + shift - theirs, axis=1)) < EXACT_MM
    ours = np.array([cal.nozzle_over(p, head_xy=s, theta_deg=30.0).xy for p in raw])
    theirs = np.array([nozzle.head_location(q, 30.0) for q in theirs])
    assert np.max(np.linalg.norm(ours - theirs, axis=1)) < EXACT_MM
    ours = np.array([cal.uppixel_to_stage(p) for p in _raw_grid(bsize)])
    assert np.max(np.linalg.norm(ours + shift - up.pixel_location(_raw_grid(bsize), None),
                                 axis=1)) < EXACT_MM


def test_the_runout_phase_is_applied_with_openpnps_sign(tmp_path):
    """At θ = 0, 90, 180° the tip is where the calibration's R(θ)·r puts it."""
    cal, *_, root, _ = _export(tmp_path, "lenses, HD")
    nozzle = RefNozzle.from_xml(root, _ids(root)[2])
    r = cal.links.runout_xy
    for th in (0.0, 90.0, 180.0, -45.0):
        c, s = math.cos(math.radians(th)), math.sin(math.radians(th))
        np.testing.assert_allclose(nozzle.correction(th), [c * r[0] - s * r[1],
                                                           s * r[0] + c * r[1]], atol=1e-12)


def _session_like(matrix, size=(1280, 1024)):
    return Calibrated(Path("calibration.json"), "session",
                      CameraMap(size, None, np.asarray(matrix, float), False),
                      None, None, None, True, (), False)


def _residual(root, cmap, size):
    cam = camera(root, _ids(root)[0], size)
    raw = _raw_grid(size, 41)
    theirs = cam.pixel_location(raw, np.zeros(2))
    h = np.column_stack([raw, np.ones(len(raw))]) @ cmap.T
    ours = h[:, :2] / h[:, 2:3]
    # a session calibration does not place the camera: compare up to the translation
    d = theirs - ours
    return float(np.max(np.linalg.norm(d - d[len(d) // 2 + 0], axis=1)))


@pytest.mark.parametrize("what, matrix, exact", [
    # anisotropic along the pixel axes, camera turned 20°: not OpenPnP's model
    ("anisotropic, turned", Transform2D.from_xytheta(0, 0, 20.0, scale=(0.0200, 0.0203),
                                                     mirrored=True, target="head",
                                                     source="pixel").matrix, False),
    # a tilted camera: projective
    ("projective", np.array([[0.02, 0.0, -12.8], [0.0, -0.02, 10.24], [2e-6, 1e-6, 1.0]]),
     False),
    # anisotropic along the image axes of an upright camera: x/y units per pixel
    ("anisotropic, upright", Transform2D.from_xytheta(0, 0, 0.0, scale=(0.0200, 0.0203),
                                                      mirrored=True, target="head",
                                                      source="pixel").matrix, True),
])
def test_what_openpnp_cannot_represent_is_refused_with_its_residual(what, matrix, exact):
    cal = _session_like(matrix)
    lenient = patch_machine(template_machine(), cal, ExportOptions(max_loss_um=1e6))
    stated = lenient.fits["head"].loss_mm
    measured = _residual(ET.fromstring(lenient.data), matrix, (1280, 1024))
    if exact:
        assert stated < 1e-9 and measured < EXACT_MM
        patch_machine(template_machine(), cal)  # accepted at the default 1 µm
        return
    assert stated > 0.001 and measured == pytest.approx(stated, rel=0.02)
    with pytest.raises(MachineFileError, match=rf"off by up to {stated * 1000:.2f} µm"):
        patch_machine(template_machine(), cal)


def test_the_rotated_frame_is_javas_bounding_rectangle():
    """At 90° the Java code's rounding gives 482 × 642 px, not 480 × 640."""
    assert java_bounding_rect(320.0, 240.0, 640, 480, 90.0)[2:] == (482, 642)
    from calib.openpnp.model import rotated_frame

    for ang in (0.5, 1.5, 33.3, 90.0, 92.0, -88.5, 179.99, 180.0):
        if ang == 0.0:
            continue
        assert rotated_frame(640, 480, ang) == java_bounding_rect(320.0, 240.0, 640, 480,
                                                                  ang)[2:]


def _blob(size, at, sigma=1.6):
    w, h = size
    y, x = np.mgrid[0:h, 0:w]
    return (200.0 * np.exp(-((x - at[0]) ** 2 + (y - at[1]) ** 2) / (2 * sigma**2))
            ).astype(np.float32)


def _centroid(img, guess, r=9):
    x0, y0 = int(round(guess[0])), int(round(guess[1]))
    win = img[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1].astype(float)
    yy, xx = np.mgrid[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1]
    return np.array([(win * xx).sum() / win.sum(), (win * yy).sum() / win.sum()])


@pytest.mark.parametrize("rotation, flip_x, flip_y, lens", [
    (0.0, False, False, None), (7.25, True, False, dict(k1=-0.06, p1=1e-3)),
    (90.000001, False, True, None), (-133.0, True, True, dict(k1=0.04, k2=-0.01))])
def test_the_point_model_follows_the_image_steps_opencv_performs(rotation, flip_x, flip_y,
                                                                 lens):
    """OpenPnP's image steps run on a rendered image with the OpenCV calls it makes
    (initUndistortRectifyMap + remap, getRotationMatrix2D + warpAffine onto the bounding
    rectangle, flip) move a dot where the test's point model says (≤ 0.03 px)."""
    size = (240, 180)
    k = None if lens is None else lens_for(size, f=220.0, **lens)
    cam = RefCamera("Down", rotation, flip_x, flip_y, np.array([0.02, 0.02]), np.zeros(2),
                    None if k is None else k.to_opencv(), size)
    for at in ([100.3, 70.6], [40.7, 150.2], [200.5, 30.25]):
        raw_at = np.asarray(at) if k is None else k.distort(np.asarray([at]))[0]
        img = _blob(size, raw_at)
        if k is not None:
            km, dc = k.to_opencv()
            m1, m2 = cv2.initUndistortRectifyMap(km, dc, np.eye(3), km, size, cv2.CV_32FC1)
            img = cv2.remap(img, m1, m2, cv2.INTER_LINEAR)
        if rotation != 0.0:
            c = (size[0] / 2.0, size[1] / 2.0)
            m = cv2.getRotationMatrix2D(c, rotation, 1.0)
            _, _, bw, bh = java_bounding_rect(c[0], c[1], size[0], size[1], rotation)
            m[0, 2] += bw / 2.0 - c[0]
            m[1, 2] += bh / 2.0 - c[1]
            img = cv2.warpAffine(img, m, (bw, bh), flags=cv2.INTER_LINEAR)
        if flip_x or flip_y:
            img = cv2.flip(img, -1 if flip_x and flip_y else (0 if flip_x else 1))
        q, (w, h) = cam.transform_points(raw_at[None])
        assert img.shape[1::-1] == (w, h)
        assert np.linalg.norm(_centroid(img, q[0]) - q[0]) < 0.03


@pytest.mark.slow
def test_a_real_cell_run_exports_what_it_measured(tmp_path):
    """`calib cell` on the simulated cell with the bottom camera at two heights
    (``steps.up_second_z``), then the export: OpenPnP's mapping of the file reproduces the
    run's cell_calibration.json (cameras read from its config.toml) at the calibration
    height to rounding with the keystones left out, within the keystone loss it states
    with them; and, its 3D units per pixel, at the bottom camera's heights within the
    loss stated."""
    import json

    from calib.cli import main
    from calib.height import HeightModel
    from calib.pnp.heights import to_calibrated_height

    text = (Path(__file__).parent.parent / "configs" / "pnp_sim.toml").read_text()
    cfg = tmp_path / "cell.toml"
    cfg.write_text(text.replace("\n[steps]\n", "\n[steps]\nup_second_z = 28.0\n", 1))
    assert main(["cell", "--config", str(cfg), "--out", str(tmp_path / "run"), "-q"]) == 0
    path = tmp_path / "run" / "cell_calibration.json"
    machine = tmp_path / "machine.xml"
    machine.write_bytes(FIXTURE.read_bytes())
    # the simulated cell's nozzle Z (focus at 25) is the fixture's - 47 (focus at -22); a
    # tilted bottom camera (0.5°: ~28 µm over the 3 mm) is accepted here, its loss checked
    opts = ["--z-offset", "-47", "--max-loss-um", "60"]
    assert main(["export", str(path), "--format", "openpnp", "--machine", str(machine),
                 "--out", str(tmp_path / "api.xml"), *opts]) == 0
    res = patch_machine(read_machine(FIXTURE), read_calibration(path),
                        ExportOptions(z_offset_mm=-47.0, max_loss_um=60.0))
    assert (tmp_path / "api.xml").read_bytes() == res.data
    meta = json.loads(path.read_text())
    tilted = CellCalibration.from_dict(meta)
    # OpenPnP's camera has no keystone: the export writes the similarity at the image
    # centre; with the keystones left out the maps agree to rounding
    flat = tilted.links.values.copy()
    flat[[i for i, n in enumerate(tilted.links.names) if ".keystone_" in n]] = 0.0
    cal = CellCalibration(tilted.links.with_values(flat), stage_sigma_mm=tilted.stage_sigma_mm,
                          meta=tilted.meta)
    root = ET.fromstring(res.data)
    down, up = camera(root, "CAM_TOP", (640, 480)), camera(root, "CAM_BOT", (640, 480))
    nozzle = RefNozzle.from_xml(root, "N1")
    raw = _raw_grid((640, 480))
    s = np.array([60.0, 50.0])
    theirs = down.pixel_location(raw, s)
    ours = np.array([cal.downpixel_to_stage(p, head_xy=s) for p in raw])
    assert np.max(np.linalg.norm(ours - theirs, axis=1)) < EXACT_MM
    ours = np.array([cal.nozzle_over(p, head_xy=s, theta_deg=90.0).xy for p in raw])
    theirs = np.array([nozzle.head_location(q, 90.0) for q in theirs])
    assert np.max(np.linalg.norm(ours - theirs, axis=1)) < EXACT_MM
    ours = np.array([cal.uppixel_to_stage(p) for p in raw])
    assert np.max(np.linalg.norm(ours - up.pixel_location(raw, None), axis=1)) < EXACT_MM
    # with the keystone: within the loss the export states (the cell's own figure)
    assert "up" in [k.camera for k in tilted.links.keystones]  # (0.5° about Y)
    real = np.array([tilted.uppixel_to_stage(p) for p in raw])
    off = float(np.max(np.linalg.norm(real - up.pixel_location(raw, None), axis=1)))
    whole = res.keystone["bottom"][0]
    assert off <= whole + EXACT_MM and off > 0.004  # mm: what OpenPnP's camera cannot take
    assert whole == pytest.approx(tilted.links.keystone_loss_mm("up", (640, 480)), rel=0.1)
    # the bottom camera's two heights, as part_on_nozzle(part_mm=) maps a part there
    hm = HeightModel.from_dict(meta["height_models"]["up"]["model"])
    z_cal = meta["height_models"]["up"]["z_cal"]
    lens = cal.links.lens("up")
    hf = res.heights["bottom"]
    assert up.calibrated_3d() and hf.loss_mm < hf.one_height_mm / 5
    for z in (25.0, 26.5, 28.0):
        q = lens.distort(to_calibrated_height(hm, z_cal, lens.undistort(raw), z))
        ours = np.array([cal.uppixel_to_stage(p) for p in q])
        theirs = up.pixel_location(raw, None, -22.0 + (z - z_cal))
        assert np.max(np.linalg.norm(ours - theirs, axis=1)) < EXACT_MM + hf.loss_mm


def _keystoned(v, c, g):
    d = v - c
    return c + d / (1.0 + d @ np.asarray(g))[:, None]


def test_a_tilted_cameras_keystone_is_stated_and_refused_near_the_centre(tmp_path):
    """A cell's tilted bottom camera (0.5° at 45 mm, 0.025 mm/px: g ≈ tan 0.5° / 1800 px)
    has a keystone OpenPnP's camera cannot hold. OpenPnP gets the camera's map at the
    image centre; the residual it then shows over the image is the loss stated, and near
    the centre (where OpenPnP's vision measures) it is small enough to accept."""
    import dataclasses

    lk = links()
    p = write_cell(tmp_path, lk)
    base = read_calibration(p)
    c = np.array([319.5, 239.5])
    g = np.array([math.tan(math.radians(0.5)) / 1800.0, 0.0])
    cal = dataclasses.replace(base, bottom=dataclasses.replace(base.bottom, keystone=(c, g)))
    res = patch_machine(template_machine(), cal)
    whole, near = res.keystone["bottom"]
    root = ET.fromstring(res.data)
    up = camera(root, _ids(root)[1], (640, 480))
    raw = _raw_grid((640, 480), 41)
    m = lk.stage_T_uppixel.matrix
    ours = _keystoned(raw, c, g) @ m[:2, :2].T + m[:2, 2]
    got = np.linalg.norm(ours - up.pixel_location(raw, None), axis=1)
    assert 0.005 < whole < 0.03 and float(got.max()) == pytest.approx(whole, rel=0.05)
    inside = np.linalg.norm(raw - c, axis=1) <= 48.0
    assert float(got[inside].max()) <= near + 1e-6 and near < 0.001
    assert any("tilted" in n and "image's edge" in n for n in res.notes)
    steep = dataclasses.replace(base, bottom=dataclasses.replace(base.bottom,
                                                                 keystone=(c, 12 * g)))
    with pytest.raises(MachineFileError, match=r"keystone.*within 48 px of the image centre"):
        patch_machine(template_machine(), steep)
