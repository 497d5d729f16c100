"""Thumbnails: a point's image cropped around the mark, with the detection drawn (OpenCV)."""

from __future__ import annotations

import base64
import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.errors import CalibError
from calib.report.inputs import ReportInput

__all__ = ["THUMB_PX", "draw_detection", "thumbnail"]

FloatArray = NDArray[np.float64]
THUMB_PX = 170


def draw_detection(image: NDArray, corners: Any, center: Any, predicted: Any = None, *,
                   size: int = THUMB_PX, pad: float = 0.35) -> NDArray[np.uint8]:
    """A BGR thumbnail cropped around a detected mark, with the detection drawn.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, 3)
    corners : array_like, shape (4, 2)
        Detected corners (px, OpenCV convention); corner 0 gets a circle.
    center : array_like, shape (2,)
        Detected centre (cross).
    predicted : array_like, shape (2,), optional
        Where the calibration puts the mark (magenta circle).
    size : int
        Thumbnail width and height, px.
    pad : float
        Margin around the mark, as a fraction of its size.

    Returns
    -------
    ndarray, shape (size, size, 3), uint8
    """
    import cv2

    from calib.detect.image import to_gray8

    g = to_gray8(image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
    c = np.asarray(corners, dtype=float).reshape(4, 2)
    lo, hi = c.min(axis=0), c.max(axis=0)
    half = 0.5 * float(np.max(hi - lo)) * (1 + 2 * pad)
    mid = 0.5 * (lo + hi)
    x0, y0 = int(math.floor(mid[0] - half)), int(math.floor(mid[1] - half))
    side = max(int(math.ceil(2 * half)), 8)
    # crop with a border where the window leaves the image
    crop = cv2.copyMakeBorder(g, side, side, side, side, cv2.BORDER_CONSTANT, value=128)
    crop = crop[y0 + side:y0 + 2 * side, x0 + side:x0 + 2 * side]
    f = size / side
    thumb = cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA if f < 1
                       else cv2.INTER_LINEAR)
    thumb = cv2.cvtColor(thumb, cv2.COLOR_GRAY2BGR)

    def to_thumb(p: Any) -> FloatArray:  # pixel centres map to pixel centres
        return (np.asarray(p, dtype=float) - [x0, y0] + 0.5) * f - 0.5

    sh = 4  # sub-pixel drawing: coordinates in 1/16 px
    q = np.round(to_thumb(c) * (1 << sh)).astype(np.int32)
    cv2.polylines(thumb, [q.reshape(-1, 1, 2)], True, (0, 200, 0), 1, cv2.LINE_AA, sh)
    cv2.circle(thumb, tuple(int(v) for v in q[0]), 5 << sh, (0, 200, 0), 1, cv2.LINE_AA, sh)
    ctr = to_thumb(center)
    cv2.drawMarker(thumb, (int(round(ctr[0])), int(round(ctr[1]))), (0, 140, 255),
                   cv2.MARKER_CROSS, 14, 1, cv2.LINE_AA)
    if predicted is not None:
        pp = np.round(to_thumb(predicted) * (1 << sh)).astype(np.int32)
        cv2.circle(thumb, (int(pp[0]), int(pp[1])), 7 << sh, (255, 0, 255), 1, cv2.LINE_AA, sh)
    return thumb


def thumbnail(inp: ReportInput, p: dict[str, Any]) -> tuple[str | None, str]:
    """(base64 PNG or None, caption or the reason there is none) for a point."""
    import cv2

    from calib.detect import detect_one, load_image

    imgs = p.get("images") or []
    if not imgs:
        return None, "no image recorded"
    from calib.observe import leaves_folder

    if leaves_folder(str(imgs[0])):  # a recording's images are inside it: never embed others
        return None, f"image not shown ({imgs[0]} is outside the recorded folder)"
    src = (inp.cal.data.get("source") or {}).get("folder")
    dirs = [inp.folder] + ([Path(src)] if src else [])  # recalibrate --out FILE elsewhere
    path = next((d / imgs[0] for d in dirs if (d / imgs[0]).is_file()), inp.folder / imgs[0])
    try:
        img = load_image(path)
    except CalibError as exc:
        return None, f"image not available ({exc})"
    rec = inp.records.get(int(p["index"]))
    corners = center = None
    if rec is not None:
        fr = next((f for f in rec.get("frames", []) if f.get("image") == imgs[0]), None)
        if fr and fr.get("ok") and fr.get("corners"):
            corners, center = fr["corners"], fr["center"]
    if corners is None:  # a calibration without its records: detect again
        mark = inp.cal.data.get("mark") or {}
        try:
            d = detect_one(img, family=mark.get("family") or "tag36h11", tag_id=mark.get("id"))
        except CalibError as exc:
            return None, f"mark not found again ({exc})"
        corners, center = d.corners, d.center
    predicted = None
    try:
        st = np.asarray(p["stage"], dtype=float)
        cal = inp.cal
        if p.get("theta") in (None, 0, 0.0):
            predicted = (cal.stage_to_pixel(st) if cal.mount_mode == "fixed_camera"
                         else cal.stage_to_pixel(cal.fixed_mark_xy, stage_xy=st))
    except CalibError:
        predicted = None
    thumb = draw_detection(img, corners, center, predicted)
    ok, buf = cv2.imencode(".png", thumb)
    cap = str(path.name)
    if predicted is not None:
        off = float(np.linalg.norm(np.asarray(center, float) - np.asarray(predicted, float)))
        cap += f", {off:.2f} px from the prediction"
    return base64.b64encode(buf.tobytes()).decode("ascii"), cap

