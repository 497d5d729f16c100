"""The cell's cameras: real ones (OpenCV) in the configuration, flip for both cameras and
"set flip" when the mark reads only mirrored, a camera that does not open or gives frames
of another size."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from calib.camera import OpenCVCamera
from calib.errors import CameraError, ConfigError
from calib.pnp.cameras import camera_size, device_key, is_real, real_cameras
from calib.pnp.config import parse_pnp_config
from calib.pnp.procedure import CellStepError, run_cell
from calib.pnp.viewcheck import VIEW_CHECK_NAME, ViewError
from tests.cellkit import REAL_TIME_EDITS, cell_config, cell_text, real_controller

REAL = {'port = "sim://pnp"': 'port = "/dev/ttyACM0"',
        '[head_camera]\nsource = "sim"': '[head_camera]\nsource = "opencv"\ndevice = 0\n'
                                          'width = 1280\nheight = 720\nfourcc = "MJPG"',
        '[bottom_camera]\nsource = "sim"': '[bottom_camera]\nsource = "opencv"\n'
                                           'device = "/dev/video2"\nwidth = 640\nheight = 480'}


def _real(**more: str) -> str:
    return cell_text(**{**REAL, **more})


def test_a_cell_with_real_cameras_loads_with_their_resolution_and_device():
    cfg = parse_pnp_config(_real(), path="real.toml")
    assert is_real(cfg) and not cfg.is_simulated
    assert camera_size(cfg, "head") == (1280, 720) and camera_size(cfg, "bottom") == (640, 480)
    cams = real_cameras(cfg, None, None, 1.0)
    head, bottom = cams["head"], cams["bottom"]
    assert isinstance(head, OpenCVCamera) and head.fourcc == "MJPG"
    assert (head.device, head.width, head.height) == (0, 1280, 720)
    assert bottom.device == "/dev/video2" and bottom.where == "bottom_camera"
    assert device_key(2) == device_key("/dev/video2") == device_key(" 2")


@pytest.mark.parametrize(("edit", "key", "words"), [
    ({"width = 1280\n": ""}, "head_camera.width", "needs its resolution"),
    ({'device = "/dev/video2"': 'device = "/dev/video0"'}, "bottom_camera.device",
     "is the head camera's device too"),
    ({'device = "/dev/video2"': "device = 0"}, "bottom_camera.device", "its own"),
    ({'fourcc = "MJPG"': 'fourcc = "MJPEG"'}, "head_camera.fourcc", "four characters"),
])
def test_bad_real_camera_settings_are_errors_naming_the_key(edit, key, words):
    with pytest.raises(ConfigError, match=rf"`{key}`: .*{words}"):
        parse_pnp_config(_real(**edit), path="real.toml")


def test_one_real_and_one_simulated_camera_or_real_cameras_on_the_simulator_are_refused():
    text = cell_text(**{'port = "sim://pnp"': 'port = "/dev/ttyACM0"',
                        '[bottom_camera]\nsource = "sim"': '[bottom_camera]\nsource = '
                        '"opencv"\nwidth = 640\nheight = 480'})
    with pytest.raises(ConfigError, match=r"`head_camera.source`: 'sim' while "
                                          r"bottom_camera.source is \"opencv\""):
        parse_pnp_config(text, path="mixed.toml")
    text = cell_text(**{'[head_camera]\nsource = "sim"':
                        '[head_camera]\nsource = "opencv"\nwidth = 64\nheight = 48'})
    with pytest.raises(ConfigError, match=r"`head_camera.source`: .*simulated stage"):
        parse_pnp_config(text, path="simreal.toml")


def _video(path, size=(64, 48), n=6) -> str:
    import cv2

    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, size)
    if not w.isOpened():
        pytest.skip("this OpenCV cannot write MJPG video (no video I/O backend)")
    for i in range(n):
        w.write(np.full((size[1], size[0], 3), 20 * i, np.uint8))
    w.release()
    return str(path)


def test_an_opencv_camera_gives_grey_frames_after_flushing_and_checks_their_size(tmp_path):
    clip = _video(tmp_path / "clip.avi")
    with OpenCVCamera(clip, width=64, height=48, flush_frames=1) as cam:
        assert cam.size_wh == (64, 48)
        frames = cam.capture(2)
    assert [f.shape for f in frames] == [(48, 64), (48, 64)]
    # a camera (here a file) that does not give the resolution asked: named, with the fix
    cam = OpenCVCamera(clip, width=1920, height=1080, where="head_camera")
    with pytest.raises(CameraError, match=r"asked for 1920×1080, it gives 64×48.*set "
                                          r"`head_camera.fourcc = \"MJPG\"`"):
        cam.open()


def test_a_camera_that_does_not_open_stops_the_cell_naming_its_key(tmp_path):
    import drivers.sim as dsim

    sim = dsim.SimController(time_scale=0.01, homing=False, axes="XYZA",
                             travel={"X": (0, 250), "Y": (0, 200), "Z": (0, 50),
                                     "A": (-370, 370)})
    with dsim.PtyServer(sim) as server:
        p = tmp_path / "real.toml"
        p.write_text(_real(**{'port = "/dev/ttyACM0"': f'port = "{server.path}"',
                              "device = 0\n": f'device = "{tmp_path / "no-camera"}"\n'}))
        with pytest.raises(CameraError) as err:
            run_cell(p, out=tmp_path / "run", quiet=True)
    text = str(err.value) + "\n".join(getattr(err.value, "__notes__", []))
    assert "cannot open" in text and "`head_camera.device`" in text, text
    assert "calib devices" in text
    assert not (tmp_path / "run" / "cell_calibration.json").exists()


@pytest.mark.slow
def test_a_head_camera_whose_image_is_mirrored_says_set_flip_and_calibrates_with_it(
        tmp_path):
    mirrored = {"theta_deg = 1.5\nmirrored = true": "theta_deg = 1.5\nmirrored = false"}
    cfg = cell_config(tmp_path, **mirrored)
    # stopped by the view check at the start, before the head visits the grid
    with pytest.raises(ViewError, match=r"the head camera's view over slide.park_xy \(60, "
                                        r"50\): the slide's mark \(id 0\) was not found; the "
                                        r"mark reads only in the mirrored image: set "
                                        r"`head_camera.flip = true`"):
        run_cell(cfg, out=tmp_path / "run", quiet=True)
    assert not list((tmp_path / "run" / "points").glob("p*.json"))
    cfg = cell_config(tmp_path, "flip.toml", **mirrored, **{
        '[head_camera]\nsource = "sim"': '[head_camera]\nsource = "sim"\nflip = true'})
    res = run_cell(cfg, out=tmp_path / "run2", quiet=True)
    assert res.data["accepted"], res.data["failed_checks"]
    assert res.data["steps"]["down"]["mirrored"] is False
    err = res.data["truth"]["error"]
    assert abs(err["nozzle.x"]) < 0.005 and abs(err["nozzle.y"]) < 0.005


def test_a_bottom_camera_without_its_flip_says_set_flip_at_the_first_look_up(tmp_path):
    cfg = cell_config(tmp_path, **{"flip = true  ": "flip = false  "})
    with pytest.raises(CellStepError, match=r"the bottom camera sees the slide, but the "
                                            r"mark reads only in the mirrored image: set "
                                            r"`bottom_camera.flip = true`"):
        run_cell(cfg, out=tmp_path / "run", quiet=True)


def test_the_down_step_says_set_flip_when_its_marks_read_only_mirrored():
    from calib.observe import DetectSettings
    from calib.pnp.observe import MarkFrames
    from calib.render import MarkSpec, render_marks

    h = np.array([[-40.0, 0, 320], [0, 40.0, 240], [0, 0, 1]])  # a mirrored view, 40 px/mm
    img = render_marks((640, 480), [MarkSpec("tag36h11", 0, 2.0, h)], seed=1).image
    det = MarkFrames(DetectSettings("tag36h11", 0), flip_key="head_camera.flip")([img], ["a"])
    assert det.center is None
    assert det.frames[0].error.endswith("the mark reads only in the mirrored image: set "
                                        "`head_camera.flip = true`")
    ok = MarkFrames(DetectSettings("tag36h11", 0), flip=True,
                    flip_key="head_camera.flip")([img], ["a"])
    assert ok.center is not None and abs(ok.center[0] - 320) < 0.5


def test_a_new_run_checks_both_views_first_and_keeps_their_figures(tmp_path):
    import json

    class Stop(Exception):
        pass

    def stop(ev):
        raise Stop

    with pytest.raises(Stop):  # (stopped after the first point: the views were checked)
        run_cell(cell_config(tmp_path), out=tmp_path / "run", quiet=True, on_point=stop)
    fig = json.loads((tmp_path / "run" / VIEW_CHECK_NAME).read_text())
    assert 0.5 < fig["head"]["edge_blur_px"] < 2.0 and fig["head"]["saturated"] < 0.01
    assert fig["bottom"]["p99"] > 100


@pytest.mark.parametrize(("edit", "words"), [
    ({"xy = [61.0, 49.3]": "xy = [75.0, 49.3]"},
     r"the slide's mark \(id 0\) was not found; check the slide lies at slide.park_xy"),
    # (3.5 px: blurred, still decoded; at 4 px whether the decoder reads it depends on
    # where the mark falls on the pixels: the backlash's b/2 turns it either way)
    ({"blur_sigma = 1.0": "blur_sigma = 3.5"}, r"out of focus: the mark's edges are blurred "
                                               r"over σ = [23]\.\d px"),
])
def test_a_view_that_cannot_serve_stops_the_run_before_the_first_point(tmp_path, edit, words):
    with pytest.raises(ViewError, match=words):
        run_cell(cell_config(tmp_path, **edit), out=tmp_path / "run", quiet=True)
    assert not list((tmp_path / "run" / "points").glob("p*.json"))


def test_exposure_and_focus_figures_say_what_is_wrong():
    from calib.viewcheck import edge_blur_px, exposure_problem, focus_problem, view_figures

    rng = np.random.default_rng(0)
    grey = rng.normal(180, 3, (48, 64)).clip(0, 255).astype(np.uint8)
    assert exposure_problem(view_figures(grey)) is None
    white = grey.copy()
    white[:20] = 255
    assert exposure_problem(view_figures(white)).startswith("over-exposed: 42% of the image")
    assert "under-exposed" in exposure_problem(view_figures((grey // 8).astype(np.uint8)))
    assert exposure_problem(view_figures(grey.astype(np.uint16) * 257)) is None
    assert edge_blur_px(1 / np.sqrt(2 * np.pi)) == pytest.approx(1.0)
    assert focus_problem(0.4) is None and "out of focus" in focus_problem(0.1)


def test_a_real_bottom_camera_finds_the_tip_at_the_scale_its_up_step_measured():
    from calib.pnp.procedure import _tip_px

    cfg = parse_pnp_config(_real(), path="real.toml")
    rec = SimpleNamespace(records={})
    size = _tip_px(cfg, rec)
    with pytest.raises(CellStepError, match="scale is not measured yet"):
        size()
    uv = np.array([[100.0, 100.0], [300.0, 100.0], [100.0, 300.0], [300.0, 300.0]])
    for i, (u, v) in enumerate(uv):  # 25 µm/px, the image rotated 90°
        rec.records[i] = SimpleNamespace(kind="up", ok=True, center=[u, v], readback={
            "x": 120.0 + 0.025 * v, "y": 45.0 - 0.025 * u, "theta": 0.0})
    assert size() == pytest.approx(cfg.steps.tip_diameter_mm / 0.025)


class RenderedCapture:
    """``cv2.VideoCapture`` of a camera that shows what the simulated cell renders
    (a BGR frame, as a USB camera's), at the one size it has."""

    scene: dict = {}

    def __init__(self, device):
        self.camera = self.scene.get(device)
        self.props: dict = {}

    def isOpened(self):  # noqa: N802 - OpenCV's name
        return self.camera is not None

    def set(self, prop, value):
        self.props[prop] = value
        return True

    def get(self, prop):
        return float(self.props.get(prop, 0.0))

    def grab(self):
        return True

    def read(self):
        import cv2

        return True, cv2.cvtColor(self.camera.capture(1)[0], cv2.COLOR_GRAY2BGR)

    def release(self):
        pass


@pytest.mark.slow
def test_a_cell_with_real_cameras_calibrates_through_opencv_on_a_real_controller(
        tmp_path, monkeypatch):
    import calib.camera
    import drivers.sim as dsim
    from calib.pnp.config import load_pnp_config
    from calib.pnp.geometry import LINK_NAMES
    from calib.pnp.ops import CellCalibration
    from calib.pnp.simcell import make_world, scene_cameras, truth_links

    sim = real_controller()
    with dsim.PtyServer(sim) as server:
        text = _real(**{'port = "/dev/ttyACM0"': f'port = "{server.path}"',
                        "width = 1280\nheight = 720": "width = 640\nheight = 480",
                        **REAL_TIME_EDITS})
        p = tmp_path / "real.toml"
        p.write_text(text)
        cfg = load_pnp_config(p)
        world = make_world(cfg)
        world.attach(sim)  # the slide follows the vacuum the controller switches
        cams = scene_cameras(cfg, world)(cfg, sim, None, 1.0)
        monkeypatch.setattr(RenderedCapture, "scene", {0: cams["head"],
                                                       "/dev/video2": cams["bottom"]})
        monkeypatch.setattr(calib.camera, "_quiet_capture", RenderedCapture)
        res = run_cell(cfg, out=tmp_path / "run", quiet=True)
    d = res.data
    assert d["accepted"], d["failed_checks"]
    assert d["rehearsal"] is False and "truth" not in d  # a real cell: no truth to show
    cal = CellCalibration.load(res.calibration_path)  # (not refused as a rehearsal)
    fitted = cal.links.values[:len(LINK_NAMES)]  # (the lenses' coefficients follow)
    err = dict(zip(LINK_NAMES, fitted - truth_links(cfg).values, strict=True))
    assert abs(err["nozzle.x"]) < 0.005 and abs(err["nozzle.y"]) < 0.005, err
    assert not (tmp_path / "run" / "sim_world.json").exists()


def test_manual_exposure_is_asked_in_the_backend_s_own_value(monkeypatch):
    import cv2

    import calib.camera

    class Cap(RenderedCapture):
        backend = "V4L2"

        def getBackendName(self):  # noqa: N802 - OpenCV's name
            return self.backend

    cam = SimpleNamespace(capture=lambda k: [np.full((48, 64), 120, np.uint8)])
    monkeypatch.setattr(RenderedCapture, "scene", {0: cam})
    made = []
    monkeypatch.setattr(calib.camera, "_quiet_capture", lambda d: made.append(Cap(d)) or made[-1])
    with OpenCVCamera(0, width=64, height=48, exposure=50.0):
        pass
    assert made[-1].props[cv2.CAP_PROP_AUTO_EXPOSURE] == 1.0  # V4L2_EXPOSURE_MANUAL
    assert made[-1].props[cv2.CAP_PROP_EXPOSURE] == 50.0
    Cap.backend = "DSHOW"
    with OpenCVCamera(0, exposure=-6.0):
        pass
    assert made[-1].props[cv2.CAP_PROP_AUTO_EXPOSURE] == 0.25
