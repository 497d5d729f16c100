"""OpenPnP's pixel-to-machine mapping, transcribed from its Java source, for the tests.

Independent of ``calib.openpnp``: it reads a machine.xml the way OpenPnP's serializer
names things and reproduces, on points, what OpenPnP computes (``openpnp/openpnp``,
``src/main/java/org/openpnp/``):

- ``machine/reference/camera/ReferenceCamera.java`` ``transformImage()``: undistort
  (``initUndistortRectifyMap(K, D, I, K)`` + ``remap``: a raw point ``u`` lands where the
  lens maps it back, ``cv2.undistortPoints(u, K, D, P=K)``), ``rotate()``
  (``Imgproc.getRotationMatrix2D(new Point(w / 2D, h / 2D), rotation, 1.0)``, shifted onto
  ``new RotatedRect(center, mat.size(), rotation).boundingRect()``, whose Java code is
  transcribed below), ``flip()`` (``flipX && flipY`` → −1, ``flipX`` → 0 (vertical),
  else 1 (horizontal));
- ``util/VisionUtils.java`` ``getPixelCenterOffsets()`` / ``getPixelOffsets()`` /
  ``getPixelLocation()``; the offsets scaled by ``camera.getUnitsPerPixelAtZ()``, which is
  ``spi/base/AbstractCamera.java`` ``getUnitsPerPixel(viewingPlaneZ)`` (openpnp/openpnp
  5bd404c): with ``enableUnitsPerPixel3D`` and ``isUnitsPerPixelAtZCalibrated()`` (a
  secondary upp with x, y ≠ 0, ``cameraPrimaryZ``, ``cameraSecondaryZ`` and ``defaultZ``
  set) the two measurements interpolated linearly in camera-relative Z (``viewingPlaneZ −
  getCameraPhysicalLocation().z``; that location has a virtual axis's coordinate replaced
  by 0, ``AbstractHeadMountable.getApproximativeLocation(…, ReplaceVirtual)``, so a fixed
  camera's Z is its ``head-offsets`` z), at ``defaultZ`` when no viewing plane is given;
- ``machine/reference/axis/ReferenceControllerAxis.java`` and
  ``machine/reference/driver/AbstractMotionPlanner.java``
  ``createBacklashCompensatedMotion()``: the moves an axis makes onto a target under each
  backlash compensation method;
- ``spi/base/AbstractHeadMountable.java`` ``getLocation()`` (head + head-offsets);
- ``machine/reference/ReferenceNozzle.java`` ``toHeadLocation()`` and
  ``ReferenceNozzleTipCalibration.java`` ``getCalibratedOffset()`` /
  ``ModelBasedRunout*Compensation.getOffset()`` / ``getRunout()``.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import cv2
import numpy as np


def java_bounding_rect(cx: float, cy: float, w: float, h: float, angle: float
                       ) -> tuple[int, int, int, int]:
    """``org.opencv.core.RotatedRect.boundingRect()`` (Java), line by line."""
    _angle = angle * math.pi / 180.0
    b = math.cos(_angle) * 0.5
    a = math.sin(_angle) * 0.5
    pt0 = (cx - a * h - b * w, cy + b * h - a * w)
    pt1 = (cx + a * h - b * w, cy - b * h - a * w)
    pt2 = (2 * cx - pt0[0], 2 * cy - pt0[1])
    pt3 = (2 * cx - pt1[0], 2 * cy - pt1[1])
    x = int(math.floor(min(min(min(pt0[0], pt1[0]), pt2[0]), pt3[0])))
    y = int(math.floor(min(min(min(pt0[1], pt1[1]), pt2[1]), pt3[1])))
    width = int(math.ceil(max(max(max(pt0[0], pt1[0]), pt2[0]), pt3[0])))
    height = int(math.ceil(max(max(max(pt0[1], pt1[1]), pt2[1]), pt3[1])))
    width -= x - 1
    height -= y - 1
    return x, y, width, height


def _loc(el: ET.Element | None) -> np.ndarray:
    assert el is not None and el.get("units", "Millimeters") == "Millimeters"
    return np.array([float(el.get("x")), float(el.get("y"))])


@dataclass
class RefCamera:
    """A ReferenceCamera as OpenPnP reads it from the machine.xml."""

    looking: str
    rotation: float
    flip_x: bool
    flip_y: bool
    upp: np.ndarray
    head_offsets: np.ndarray
    lens: tuple[np.ndarray, np.ndarray] | None
    raw_size: tuple[int, int]
    upp_z: float = 0.0
    upp_secondary: np.ndarray | None = None  # x, y, z
    camera_primary_z: float | None = None
    camera_secondary_z: float | None = None
    default_z: float | None = None
    enable_3d: bool = False
    physical_z: float = 0.0

    @classmethod
    def from_xml(cls, el: ET.Element, raw_size: tuple[int, int]) -> RefCamera:
        cal = el.find("calibration")
        lens = None
        if cal is not None and cal.get("enabled") == "true":
            k = np.array([float(v) for v in cal.find("camera-matrix").text.split(",")])
            d = np.array([float(v) for v in cal.find("distortion-coefficients").text.split(",")])
            lens = (k.reshape(3, 3), d)
        def length(tag: str) -> float | None:
            e = el.find(tag)
            if e is None:
                return None
            assert e.get("units", "Millimeters") == "Millimeters"
            return float(e.get("value"))

        upp = el.find("units-per-pixel")
        sec = el.find("units-per-pixel-secondary")
        if sec is not None:
            assert sec.get("units", "Millimeters") == "Millimeters"
            sec = np.array([float(sec.get(k, "0")) for k in ("x", "y", "z")])
        return cls(el.get("looking", "Down"), float(el.get("rotation", "0")),
                   el.get("flip-x", "false") == "true", el.get("flip-y", "false") == "true",
                   _loc(upp), _loc(el.find("head-offsets")), lens, raw_size,
                   float(upp.get("z", "0")), sec, length("camera-primary-z"),
                   length("camera-secondary-z"), length("default-z"),
                   el.get("enable-units-per-pixel-3-d", "false") == "true",
                   float(el.find("head-offsets").get("z", "0")))

    def calibrated_3d(self) -> bool:
        """isUnitsPerPixelAtZCalibrated()."""
        return (self.enable_3d and self.upp_secondary is not None
                and self.upp_secondary[0] != 0 and self.upp_secondary[1] != 0
                and self.camera_primary_z is not None and self.camera_secondary_z is not None
                and self.default_z is not None)

    def units_per_pixel(self, viewing_z: float | None = None) -> np.ndarray:
        """getUnitsPerPixel(viewingPlaneZ), line by line."""
        if not self.calibrated_3d():
            return self.upp
        if viewing_z is None:
            viewing_z = self.default_z
        cal1 = np.array([self.upp[0], self.upp[1], self.upp_z])
        cal2 = self.upp_secondary
        rel1 = cal1[2] - self.camera_primary_z
        rel2 = cal2[2] - self.camera_secondary_z
        if rel1 == rel2:
            return self.upp
        rel = viewing_z - self.physical_z  # getCameraRelativeZ(viewingPlaneZ)
        k = (rel - rel2) / (rel1 - rel2)
        return np.array([k * (cal1[0] - cal2[0]) + cal2[0], k * (cal1[1] - cal2[1]) + cal2[1]])

    def transform_points(self, raw_uv: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
        """Where raw pixels are in the transformed image, and that image's size."""
        pts = np.asarray(raw_uv, float).reshape(-1, 2)
        w, h = self.raw_size
        if self.lens is not None:
            k, d = self.lens
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
            pts = cv2.undistortPoints(pts.reshape(-1, 1, 2), k, d, R=None, P=k,
                                      criteria=crit).reshape(-1, 2)
        if self.rotation != 0.0:
            center = (w / 2.0, h / 2.0)
            m = cv2.getRotationMatrix2D(center, self.rotation, 1.0)
            _, _, bw, bh = java_bounding_rect(center[0], center[1], w, h, self.rotation)
            m[0, 2] += bw / 2.0 - center[0]
            m[1, 2] += bh / 2.0 - center[1]
            pts = pts @ m[:, :2].T + m[:, 2]
            w, h = bw, bh
        if self.flip_x or self.flip_y:
            code = -1 if (self.flip_x and self.flip_y) else (0 if self.flip_x else 1)
            pts = pts.copy()
            if code in (1, -1):
                pts[:, 0] = (w - 1) - pts[:, 0]
            if code in (0, -1):
                pts[:, 1] = (h - 1) - pts[:, 1]
        return pts, (w, h)

    def location(self, head_xy: np.ndarray | None) -> np.ndarray:
        """getLocation(): head + head-offsets (a camera with no axes: the offsets)."""
        return self.head_offsets if head_xy is None else np.asarray(head_xy, float) + \
            self.head_offsets

    def pixel_location(self, raw_uv: np.ndarray, head_xy: np.ndarray | None,
                       viewing_z: float | None = None) -> np.ndarray:
        """VisionUtils.getPixelLocation(camera, x, y) for raw pixels seen by the camera,
        of an object at ``viewing_z`` (None: OpenPnP's defaultZ)."""
        q, (w, h) = self.transform_points(raw_uv)
        off_x = q[:, 0] - (w / 2)
        off_y = q[:, 1] - (h / 2)
        upp = self.units_per_pixel(viewing_z)
        off = np.column_stack([off_x * upp[0], -(off_y * upp[1])])
        return self.location(head_xy) + off


@dataclass
class RefNozzle:
    """A ReferenceNozzle with its tip's runout compensation for it."""

    head_offsets: np.ndarray
    runout: tuple[str, float, float, float, float] | None  # class, cx, cy, radius, phase

    @classmethod
    def from_xml(cls, root: ET.Element, nozzle_id: str) -> RefNozzle:
        noz = next(n for n in root.iter("nozzle") if n.get("id") == nozzle_id)
        tip_id = noz.get("current-nozzle-tip-id")
        tip = next(t for t in root.iter("nozzle-tip") if t.get("id") == tip_id)
        cal = tip.find("calibration")
        runout = None
        if cal is not None and cal.get("enabled") == "true":
            for e in cal.findall("runout-compensation-lookup/entry"):
                if e.find("string").text == nozzle_id:
                    rc = e.find("runout-compensation")
                    runout = (rc.get("class").rsplit("$", 1)[-1], float(rc.get("center-x", 0)),
                              float(rc.get("center-y", 0)), float(rc.get("radius", 0)),
                              float(rc.get("phase-shift", 0)))
        return cls(_loc(noz.find("head-offsets")), runout)

    def correction(self, angle: float) -> np.ndarray:
        """getCalibratedOffset(nozzle, angle)."""
        if self.runout is None:
            return np.zeros(2)
        cls, cx, cy, radius, phase = self.runout
        a = math.radians(angle - phase)
        r = np.array([radius * math.cos(a), radius * math.sin(a)])
        if cls == "ModelBasedRunoutCompensation":
            return r + np.array([cx, cy])
        return r  # NoOffset / CameraOffset models: the runout alone

    def head_location(self, location_xy: np.ndarray, rotation: float) -> np.ndarray:
        """ReferenceNozzle.toHeadLocation: location − runout(rotation) − head-offsets."""
        return np.asarray(location_xy, float) - self.correction(rotation) - self.head_offsets


def camera(root: ET.Element, camera_id: str, raw_size: tuple[int, int]) -> RefCamera:
    el = next(c for c in root.iter("camera") if c.get("id") == camera_id)
    return RefCamera.from_xml(el, raw_size)


def backlash_final_position(method: str, offset: float, start: float, target: float,
                            play: float, last_direction: int) -> tuple[float, int]:
    """Where an axis with ``play`` ends up after OpenPnP moves it from ``start`` to
    ``target`` (createBacklashCompensatedMotion), and the direction of its last move.

    The play model: the carriage lags ``play`` behind the command after a + move, and
    sits at the command after a − move (``last_direction`` of the move before).
    """
    moves = [target]
    if method == "OneSidedPositioning" or (
            method == "OneSidedOptimizedPositioning"
            and np.sign(target - start) == np.sign(offset)):
        moves = [target + offset, target]
    elif method in ("DirectionalCompensation", "DirectionalSneakUp"):
        moves = [target + offset if np.sign(target - start) == np.sign(offset) else target]
    pos, d = start, last_direction
    for m in moves:
        if m != pos:
            d = 1 if m > pos else -1
        pos = m
    return pos - (play if d > 0 else 0.0), d
