"""What is plugged in: serial ports, cameras and (asked explicitly) the controllers.

``calib devices`` is the operator's first command on a new machine; this module does
the work, read-only:

- :func:`serial_ports`: pyserial's ``list_ports`` with the USB vendor / product ids,
  serial number, manufacturer and product;
- :func:`cameras`: the OpenCV camera indices that open (on Linux the ``/dev/video*``
  nodes, elsewhere indices 0 … ``max_index``), each with the resolutions it gives
  (asked size by size, plain and in MJPG: a camera that gives another size does not
  accept that one), and one still with its exposure and focus figures
  (:mod:`calib.viewcheck`);
- :func:`probe_controller`: what the controller on a port is, from its own words —
  GRBL / grblHAL (banner, ``$I``, ``$$``: steps per mm ``$100``…, the status report's
  axes) or Marlin / Smoothieware (``M115``, ``M114``'s axes, ``M503``'s ``M92`` steps
  per mm). Only queries are sent (no motion, no setting), but opening a port resets
  many boards (an Arduino's DTR line): :func:`probe_controller` is never called unless
  asked for.
"""

from __future__ import annotations

import contextlib
import glob
import re
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["COMMON_SIZES", "serial_ports", "camera_indices", "cameras", "probe_camera",
           "probe_controller", "parse_grbl", "parse_gcode_firmware"]

#: Resolutions asked of each camera (USB cameras' usual modes), width × height.
COMMON_SIZES: tuple[tuple[int, int], ...] = (
    (640, 480), (800, 600), (1280, 720), (1280, 960), (1600, 1200), (1920, 1080),
    (2592, 1944), (3264, 2448), (3840, 2160))


# =============================================================================== serial
def serial_ports() -> list[dict[str, Any]]:
    """The serial ports of this computer (pyserial's ``list_ports.comports``)."""
    from serial.tools import list_ports

    out = []
    for p in sorted(list_ports.comports(), key=lambda p: p.device):
        out.append({
            "device": p.device, "description": p.description, "hwid": p.hwid,
            "vid": f"{p.vid:04x}" if p.vid is not None else None,
            "pid": f"{p.pid:04x}" if p.pid is not None else None,
            "serial_number": p.serial_number, "manufacturer": p.manufacturer,
            "product": p.product,
        })
    return out


# =============================================================================== cameras
def camera_indices(max_index: int = 9) -> list[int]:
    """The camera indices to try: on Linux those of the ``/dev/video*`` nodes, elsewhere
    0 … ``max_index``."""
    if sys.platform.startswith("linux"):
        nodes = glob.glob("/dev/video*")
        found = sorted({int(m.group(1)) for n in nodes
                        if (m := re.fullmatch(r"/dev/video(\d+)", n))})
        return [i for i in found if i <= max(max_index, 63)]
    return list(range(max_index + 1))


def _open_capture(device: int | str) -> Any:
    from calib.camera import _quiet_capture

    return _quiet_capture(device)


def _fourcc(cap: Any) -> str:
    from calib.camera import _fourcc_of

    return _fourcc_of(cap)


def probe_camera(device: int | str, *, sizes: Sequence[tuple[int, int]] = COMMON_SIZES,
                 still: Path | None = None,
                 open_capture: Callable[[int | str], Any] | None = None
                 ) -> dict[str, Any] | None:
    """One camera: its default size and pixel format, the resolutions it gives (asked
    one by one, plain and in MJPG), and one still's figures; None if it does not open or
    gives no frame (on Linux a camera's second node, its metadata, gives none)."""
    import cv2

    from calib.viewcheck import view_figures

    cap = (open_capture or _open_capture)(device)
    try:
        if not cap.isOpened():
            return None
        ok, frame = cap.read()
        if not ok or frame is None:
            return None
        info: dict[str, Any] = {"device": device, "default": {
            "width": int(frame.shape[1]), "height": int(frame.shape[0]),
            "fourcc": _fourcc(cap)}}
        accepted: list[dict[str, Any]] = []
        for fourcc in ("", "MJPG"):
            if fourcc and not cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc)):
                continue
            for w, h in sizes:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, w)
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
                ok, f = cap.read()
                if ok and f is not None and (f.shape[1], f.shape[0]) == (w, h):
                    got = _fourcc(cap) or fourcc
                    if not any((a["width"], a["height"], a["fourcc"]) == (w, h, got)
                               for a in accepted):
                        accepted.append({"width": w, "height": h, "fourcc": got})
        info["resolutions"] = accepted
        best = max(accepted, key=lambda a: a["width"] * a["height"], default=None)
        if best is not None:  # the still at the largest size it gives
            if best["fourcc"]:
                cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*best["fourcc"]))
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, best["width"])
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, best["height"])
        for _ in range(3):  # (auto-exposure settles on the first frames)
            ok, frame = cap.read()
        if ok and frame is not None:
            from calib.camera import to_gray

            gray = to_gray(frame)
            info["still"] = view_figures(gray).to_dict()
            if still is not None:
                from calib.recording import atomic_write_bytes

                good, buf = cv2.imencode(".png", gray)
                if good:
                    from calib.recording import atomic_write_json

                    atomic_write_bytes(still, buf.tobytes())
                    info["still"]["file"] = str(still)
                    atomic_write_json(still.with_suffix(".json"), {"device": device,
                                                                   **info["still"]})
        return info
    finally:
        with contextlib.suppress(Exception):
            cap.release()


def cameras(indices: Iterable[int], *, sizes: Sequence[tuple[int, int]] = COMMON_SIZES,
            stills: Path | None = None,
            open_capture: Callable[[int | str], Any] | None = None) -> list[dict[str, Any]]:
    """Every camera index that opens and gives frames (:func:`probe_camera`); with
    ``stills`` a folder, one still per camera is saved there as ``camera<i>.png`` with its
    figures beside it (``camera<i>.json``)."""
    out = []
    for i in indices:
        still = None if stills is None else Path(stills) / f"camera{i}.png"
        info = probe_camera(i, sizes=sizes, still=still, open_capture=open_capture)
        if info is not None:
            if sys.platform.startswith("linux"):
                info["path"] = f"/dev/video{i}"
            out.append(info)
    return out


# =============================================================================== controllers
_GRBL_BANNER = re.compile(r"^(Grbl|GrblHAL)\s+(\S+)", re.IGNORECASE)
_SETTING = re.compile(r"^\$(\d+)=([-+]?\d+(?:\.\d*)?)")
_STATUS_POS = re.compile(r"[MW]Pos:([-\d.,]+)")


def parse_grbl(banner: Sequence[str], info: Sequence[str], settings: Sequence[str],
               status: Sequence[str]) -> dict[str, Any]:
    """GRBL / grblHAL from its banner, ``$I``, ``$$`` and a status report."""
    out: dict[str, Any] = {"firmware": "GRBL", "version": None, "axes": None,
                           "steps_per_mm": {}}
    for line in [*banner, *info]:
        m = _GRBL_BANNER.match(line.strip())
        if m:
            out["firmware"] = "grblHAL" if m.group(1).lower() == "grblhal" else "GRBL"
            out["version"] = m.group(2)
        if line.startswith("[VER:"):
            out["version"] = out["version"] or line[5:].split(":")[0].split(".20")[0]
            out["build"] = line.strip("[]\r\n")
        if line.startswith("[AXS:"):  # grblHAL: [AXS:4:XYZA]
            out["axes"] = line.strip("[]\r\n").split(":")[-1]
            out["firmware"] = "grblHAL"
    values = {int(m.group(1)): float(m.group(2)) for s in settings
              if (m := _SETTING.match(s.strip()))}
    letters = out["axes"] or "XYZABC"
    for k in range(6):
        if 100 + k in values:
            out["steps_per_mm"][letters[k] if k < len(letters) else str(k)] = values[100 + k]
    if out["axes"] is None:
        for line in status:
            m = _STATUS_POS.search(line)
            if m:
                n = len(m.group(1).split(","))
                out["axes"] = "XYZABC"[:n]
    return out


def parse_gcode_firmware(m115: Sequence[str], m114: Sequence[str], m503: Sequence[str]
                         ) -> dict[str, Any]:
    """Marlin / Smoothieware from ``M115``, ``M114`` and ``M503``."""
    from drivers.firmware import parse_m115

    fields, caps = parse_m115(m115)
    name = fields.get("FIRMWARE_NAME", "")
    out: dict[str, Any] = {"firmware": name.split(" ")[0].rstrip(",") or None,
                           "version": fields.get("FIRMWARE_VERSION") or
                           (name.split(" ")[1] if " " in name else None),
                           "firmware_name": name or None, "axes": None, "steps_per_mm": {}}
    for line in m114:
        letters = re.findall(r"(?<![A-Za-z])([XYZABCUVW]):\s*[-\d.]+", line.split("Count")[0])
        if letters:
            out["axes"] = "".join(dict.fromkeys(letters))
            break
    for line in m503:
        s = line.split(";")[0].strip()
        if s.startswith("echo:"):
            s = s[5:].strip()
        if s.startswith("M92 "):
            out["steps_per_mm"] = {a: float(v) for a, v in
                                   re.findall(r"([A-Z])([-+]?\d+(?:\.\d*)?)", s[4:])
                                   if a != "E"}
    if caps:
        out["capabilities"] = caps
    return out


class _Port:
    """Line exchange with a port: send one query, read until ``ok`` / ``error`` / time."""

    def __init__(self, ser: Any) -> None:
        self.ser = ser
        self.buf = b""

    def lines_for(self, seconds: float, *, until: Callable[[str], bool] | None = None
                  ) -> list[str]:
        out: list[str] = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            chunk = self.ser.read(self.ser.in_waiting or 1)
            if chunk:
                self.buf += chunk
                while b"\n" in self.buf:
                    raw, self.buf = self.buf.split(b"\n", 1)
                    line = raw.decode("ascii", "replace").strip()
                    if line:
                        out.append(line)
                        if until is not None and until(line):
                            return out
        return out

    def query(self, command: str, seconds: float, *, realtime: bool = False) -> list[str]:
        self.ser.write(command.encode("ascii") + (b"" if realtime else b"\n"))
        if realtime:
            return self.lines_for(seconds, until=lambda s: s.startswith("<"))
        return self.lines_for(seconds, until=lambda s: s.startswith(("ok", "error")))


def probe_controller(url: str, *, baud: int = 115200, boot_s: float = 2.0,
                     timeout_s: float = 2.0, open_port: Callable[..., Any] | None = None
                     ) -> dict[str, Any]:
    """Ask the controller on ``url`` what it is (read-only queries; opening the port
    may reset the board). Returns ``firmware``, ``version``, ``axes``, ``steps_per_mm``
    and the raw replies; ``firmware`` None when nothing answered as a controller."""
    import serial

    opener = open_port or serial.serial_for_url
    out: dict[str, Any] = {"port": url, "baud": baud}
    try:
        ser = opener(url, baudrate=baud, timeout=0.05)
    except (serial.SerialException, OSError, ValueError) as exc:
        out.update(firmware=None, error=f"cannot open: {exc}")
        return out
    try:
        port = _Port(ser)
        banner = port.lines_for(boot_s, until=lambda s: bool(_GRBL_BANNER.match(s))
                                or s.startswith(("start", "Smoothie")))
        m115 = port.query("M115", timeout_s)
        if any("FIRMWARE_NAME" in s for s in m115):
            m114 = port.query("M114", timeout_s)
            m503 = port.query("M503", timeout_s)
            out.update(parse_gcode_firmware(m115, m114, m503))
            out["replies"] = {"banner": banner, "M115": m115, "M114": m114, "M503": m503}
            return out
        info = port.query("$I", timeout_s)
        if any(s.startswith("[VER:") for s in info) or any(_GRBL_BANNER.match(s)
                                                         for s in banner):
            settings = port.query("$$", timeout_s)
            status = port.query("?", timeout_s, realtime=True)
            out.update(parse_grbl(banner, info, settings, status))
            out["replies"] = {"banner": banner, "$I": info, "$$": settings, "?": status}
            return out
        out.update(firmware=None, error="no answer as GRBL, grblHAL, Marlin or Smoothieware "
                   f"at {baud} baud (another baud rate, or not a controller)",
                   replies={"banner": banner, "M115": m115, "$I": info})
        return out
    finally:
        with contextlib.suppress(Exception):
            ser.close()
