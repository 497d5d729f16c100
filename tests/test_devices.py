"""`calib devices`: serial ports, cameras with the sizes they give, controllers asked what
they are (read-only) on the simulators of each dialect."""

from __future__ import annotations

import json

import numpy as np
import pytest

import drivers.sim as dsim
from calib import devices
from calib.cli import main


def _probe(name, controller):
    dsim.register(name, controller)
    try:
        return devices.probe_controller(f"sim://{name}", boot_s=0.2, timeout_s=2.0)
    finally:
        dsim.unregister(name)


def test_a_grbl_controller_says_its_version_axes_and_steps_per_mm():
    got = _probe("dev-grbl", dsim.SimController(homing=False, axes="XYZ"))
    assert got["firmware"] == "GRBL" and got["version"].startswith("1.1")
    assert got["axes"] == "XYZ"
    assert set(got["steps_per_mm"]) == {"X", "Y", "Z"} and got["steps_per_mm"]["X"] > 0


def test_a_grblhal_controller_with_a_fourth_axis():
    got = _probe("dev-hal", dsim.SimController(homing=False, axes="XYZA", firmware="grblhal"))
    assert got["firmware"] == "grblHAL" and got["axes"] == "XYZA"


def test_marlin_and_smoothieware_say_what_they_are_and_their_axes():
    from drivers.sim.marlin import MarlinSim
    from drivers.sim.smoothie import SmoothieSim

    m = _probe("dev-marlin", MarlinSim(homing=False, axes="XYZAB"))
    assert m["firmware"] == "Marlin" and m["axes"] == "XYZAB", m
    s = _probe("dev-smoothie", SmoothieSim(homing=False, axes="XYZA"))
    assert s["firmware"] == "Smoothieware" and s["version"] == "edge-sim", s


def test_the_probe_sends_only_queries():
    sim = dsim.SimController(homing=False, axes="XYZ")
    _probe("dev-ro", sim)
    sent = [ln for ln in sim.received_lines if ln.strip()]
    assert sent and all(ln in ("M115", "$I", "$$", "?") for ln in sent), sent


def test_a_port_that_answers_as_no_controller_says_so():
    got = devices.probe_controller("loop://", boot_s=0.1, timeout_s=0.2)
    assert got["firmware"] is None and "no answer as GRBL" in got["error"]
    got = devices.probe_controller("/dev/does-not-exist", boot_s=0.1)
    assert got["firmware"] is None and got["error"].startswith("cannot open")


def test_gcode_replies_give_steps_per_mm():
    got = devices.parse_gcode_firmware(
        ["FIRMWARE_NAME:Marlin 2.1.2 (Jan 1 2024) SOURCE_CODE_URL:x AXIS_COUNT:5", "ok"],
        ["X:1.00 Y:2.00 Z:3.00 A:0.00 B:0.00 E:0.00 Count X:80 Y:160", "ok"],
        ["echo:; Steps per unit:", "echo:  M92 X80.00 Y80.00 Z400.00 A8.89 E93.00", "ok"])
    assert got["firmware"] == "Marlin" and got["version"] == "2.1.2"
    assert got["axes"] == "XYZAB"
    assert got["steps_per_mm"] == {"X": 80.0, "Y": 80.0, "Z": 400.0, "A": 8.89}


class FakeCapture:
    """A USB camera: 640×480 YUYV by default, 1920×1080 only in MJPG."""

    def __init__(self, device):
        self.opened = device in (0, 2)
        self.size, self.fourcc = (640, 480), "YUYV"
        self.want = self.size

    def isOpened(self):  # noqa: N802 - OpenCV's name
        return self.opened

    def set(self, prop, value):
        import cv2

        if prop == cv2.CAP_PROP_FOURCC:
            self.fourcc = "".join(chr((int(value) >> (8 * i)) & 0xFF) for i in range(4))
        elif prop == cv2.CAP_PROP_FRAME_WIDTH:
            self.want = (int(value), self.want[1])
        elif prop == cv2.CAP_PROP_FRAME_HEIGHT:
            self.want = (self.want[0], int(value))
        modes = {(640, 480), (1280, 720)} | ({(1920, 1080)} if self.fourcc == "MJPG" else set())
        if self.want in modes:
            self.size = self.want
        return True

    def get(self, prop):
        import cv2

        if prop == cv2.CAP_PROP_FOURCC:
            return float(cv2.VideoWriter_fourcc(*self.fourcc))
        return 0.0

    def read(self):
        w, h = self.size
        img = np.full((h, w, 3), 150, np.uint8)
        img[h // 4: h // 2, w // 4: w // 2] = 20
        return True, img

    def release(self):
        pass


def test_cameras_are_listed_with_the_resolutions_they_give_and_a_still(tmp_path):
    got = devices.cameras([0, 1, 2], stills=tmp_path, open_capture=FakeCapture,
                          sizes=((640, 480), (1280, 720), (1920, 1080)))
    assert [c["device"] for c in got] == [0, 2]
    c = got[0]
    assert c["default"] == {"width": 640, "height": 480, "fourcc": "YUYV"}
    sizes = {(r["width"], r["height"], r["fourcc"]) for r in c["resolutions"]}
    assert (1920, 1080, "MJPG") in sizes and (1920, 1080, "YUYV") not in sizes
    assert (640, 480, "YUYV") in sizes
    s = c["still"]
    assert (s["width"], s["height"]) == (1920, 1080) and s["saturated"] == 0
    assert (tmp_path / "camera0.png").is_file() and s["file"].endswith("camera0.png")
    kept = json.loads((tmp_path / "camera0.json").read_text())
    assert kept["device"] == 0 and kept["focus"] == pytest.approx(s["focus"]) and s["focus"] > 0


def test_cli_devices_json_lists_ports_cameras_and_probed_controllers(capsys, monkeypatch):
    monkeypatch.setattr(devices, "_open_capture", FakeCapture)
    monkeypatch.setattr(devices, "camera_indices", lambda n: [0])
    dsim.register("dev-cli", dsim.SimController(homing=False, axes="XYZA",
                                                firmware="grblhal"))
    try:
        assert main(["devices", "--json", "--probe-controllers", "--port",
                     "sim://dev-cli"]) == 0
    finally:
        dsim.unregister("dev-cli")
    out = json.loads(capsys.readouterr().out)
    assert out["schema"] == "calib.devices" and isinstance(out["serial_ports"], list)
    assert out["cameras"][0]["device"] == 0
    assert out["controllers"][0]["firmware"] == "grblHAL"
    assert main(["devices", "--no-cameras"]) == 0
    assert "serial ports" in capsys.readouterr().out


def test_cli_devices_refuses_a_port_without_the_probe_flag(capsys):
    assert main(["devices", "--port", "/dev/ttyACM0"]) == 2
    assert "add --probe-controllers" in capsys.readouterr().err


def test_serial_ports_show_usb_ids_and_serial_numbers(monkeypatch):
    from types import SimpleNamespace

    from serial.tools import list_ports

    fake = [SimpleNamespace(device="/dev/ttyACM0", description="Arduino Mega 2560",
                            hwid="USB VID:PID=2341:0042 SER=75833353035351A01221",
                            vid=0x2341, pid=0x42, serial_number="75833353035351A01221",
                            manufacturer="Arduino (www.arduino.cc)", product=None),
            SimpleNamespace(device="/dev/ttyS0", description="n/a", hwid="n/a", vid=None,
                            pid=None, serial_number=None, manufacturer=None, product=None)]
    monkeypatch.setattr(list_ports, "comports", lambda: fake)
    got = devices.serial_ports()
    assert got[0]["device"] == "/dev/ttyACM0" and (got[0]["vid"], got[0]["pid"]) == (
        "2341", "0042")
    assert got[0]["serial_number"] == "75833353035351A01221" and got[1]["vid"] is None


def test_a_controller_on_a_pseudo_terminal_is_probed_like_a_usb_one():
    sim = dsim.SimController(homing=False, axes="XYZA", firmware="grblhal")
    with dsim.PtyServer(sim) as server:
        got = devices.probe_controller(server.path, boot_s=0.2, timeout_s=2.0)
    assert got["firmware"] == "grblHAL" and got["axes"] == "XYZA"
    assert got["steps_per_mm"]["A"] > 0
