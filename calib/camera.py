"""Image sources: a real camera through OpenCV, a folder replay, a simulated camera.

Every source is a :class:`Camera`: ``open()``/``close()`` (or a ``with`` block) and
``capture(k, tag=...)`` returning ``k`` grayscale frames taken after the stage
has settled. :class:`SimCamera` renders the mark where the simulated stage
*really* is (the controller's ``true_position``), so lost steps and ringing show
up in the images exactly as they would on a machine.
"""

from __future__ import annotations

import abc
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.errors import CameraError
from calib.transform import Transform2D

__all__ = [
    "CameraError",
    "Camera",
    "OpenCVCamera",
    "FolderCamera",
    "SimCamera",
    "IMAGE_SUFFIXES",
    "to_gray",
]

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm")


def to_gray(frame: NDArray) -> NDArray:
    """A grayscale view of a frame (BGR or BGRA converted, grayscale passed through)."""
    if frame.ndim == 2:
        return frame
    import cv2

    code = cv2.COLOR_BGRA2GRAY if frame.shape[2] == 4 else cv2.COLOR_BGR2GRAY
    return cv2.cvtColor(frame, code)


class Camera(abc.ABC):
    """An image source.

    Attributes
    ----------
    id : str
        Identifier recorded in calibration.json.
    exposure_accounted_s : float
        Total exposure time of the frames captured so far (wall seconds), for
        the session's timing account.
    """

    id: str = "camera"

    def __init__(self) -> None:
        self.exposure_accounted_s = 0.0

    def open(self) -> None:  # noqa: B027 - optional hook
        """Open the device (idempotent)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the device (idempotent)."""

    def __enter__(self) -> Camera:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @abc.abstractmethod
    def capture(self, k: int = 1, *, tag: int | None = None) -> list[NDArray]:
        """Capture ``k`` frames now (the stage is settled).

        Parameters
        ----------
        k : int
            Number of frames.
        tag : int, optional
            The point index; simulated sources seed their noise with it, so a
            resumed session renders exactly the images it would have.

        Returns
        -------
        list of ndarray, each shape (H, W), uint8 or uint16
        """


def _quiet_capture(device: int | str) -> Any:
    """``cv2.VideoCapture(device)`` without OpenCV's ``[ WARN:0@…]`` lines on stderr when
    it fails (the :class:`~calib.errors.CameraError` says what went wrong)."""
    import cv2

    log = getattr(getattr(cv2, "utils", None), "logging", None)
    if log is None:  # pragma: no cover - every OpenCV 4 has cv2.utils.logging
        return cv2.VideoCapture(device)
    level = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_ERROR)
    try:
        return cv2.VideoCapture(device)
    finally:
        log.setLogLevel(level)


class OpenCVCamera(Camera):
    """A camera (or stream) through :class:`cv2.VideoCapture`.

    Parameters
    ----------
    device : int or str
        Camera index, or a URL / pipeline / file name OpenCV accepts.
    width, height : int
        Requested resolution (0 = the camera's default).
    exposure : float, optional
        ``CAP_PROP_EXPOSURE`` value in the backend's units (V4L2: 100 µs steps;
        DirectShow: log2 seconds). Auto-exposure is switched off when given.
    flush_frames : int
        Frames grabbed and discarded before each capture: drivers buffer frames,
        and those were exposed while the stage was still moving.
    fourcc : str
        Pixel format asked of the camera (``CAP_PROP_FOURCC``), four characters such as
        ``"MJPG"``: most USB cameras deliver their full resolution only compressed; empty =
        the driver's choice. Set before the resolution (V4L2 picks the sizes a format has).
    where : str
        How the configuration names this camera (``"head_camera"``), for messages.

    Raises
    ------
    CameraError
        From :meth:`open`: the device does not open, refuses the exposure or the pixel
        format, gives no frame, or gives frames of another size than asked (the message
        says what came and what to set).
    """

    def __init__(self, device: int | str = 0, *, width: int = 0, height: int = 0,
                 exposure: float | None = None, flush_frames: int = 2,
                 camera_id: str | None = None, fourcc: str = "", where: str = "camera"
                 ) -> None:
        super().__init__()
        if isinstance(device, str) and device.strip().isdigit():
            device = int(device)
        self.device = device
        self.width, self.height = int(width), int(height)
        self.exposure = exposure
        self.flush_frames = int(flush_frames)
        self.fourcc = str(fourcc)
        if self.fourcc and (len(self.fourcc) != 4 or not self.fourcc.isascii()):
            raise CameraError(f"{where}.fourcc = {self.fourcc!r}: expected four ASCII "
                              "characters such as \"MJPG\" or \"YUYV\"")
        self.where = where
        self.id = camera_id or f"opencv:{device}"
        self._cap: Any = None
        #: (width, height) of the frames the camera gives (known once open).
        self.size_wh: tuple[int, int] | None = None

    def open(self) -> None:
        if self._cap is not None:
            return
        cap = _quiet_capture(self.device)
        if not cap.isOpened():
            raise CameraError(f"camera {self.device!r}: cannot open with OpenCV VideoCapture "
                              "(wrong index or URL, or in use by another program)")
        try:
            self._configure(cap)
        except BaseException:
            cap.release()
            raise
        self._cap = cap

    def _configure(self, cap: Any) -> None:
        """Pixel format, resolution and exposure; with a resolution asked, one frame to
        check that it comes at that size."""
        import cv2

        if self.fourcc:
            code = cv2.VideoWriter_fourcc(*self.fourcc)
            if not cap.set(cv2.CAP_PROP_FOURCC, code) and _fourcc_of(cap) != self.fourcc:
                raise CameraError(f"camera {self.device!r}: the backend refused pixel format "
                                  f"{self.fourcc!r} ({self.where}.fourcc; `calib devices` "
                                  "lists what the camera accepts)")
        if self.width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        if self.height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        if self.exposure is not None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, _manual_exposure(cap))
            if not cap.set(cv2.CAP_PROP_EXPOSURE, float(self.exposure)):
                raise CameraError(f"camera {self.device!r}: the backend refused exposure "
                                  f"{self.exposure!r} ({self.where}.exposure)")
        if not (self.width or self.height):
            return
        ok, frame = cap.read()
        if not ok or frame is None:
            raise CameraError(f"camera {self.device!r}: opened, but gives no frame (another "
                              "program may hold it, or the stream is down)")
        h, w = frame.shape[:2]
        self.size_wh = (int(w), int(h))
        if (self.width and w != self.width) or (self.height and h != self.height):
            fmt = _fourcc_of(cap)
            hint = (f"set `{self.where}.fourcc = \"MJPG\"`: most USB cameras give their "
                    "full resolution only in MJPG" if self.fourcc != "MJPG"
                    else "choose a resolution the camera offers (`calib devices` lists "
                    "them)")
            raise CameraError(
                f"camera {self.device!r}: asked for {self.width or w}×{self.height or h}, "
                f"it gives {w}×{h}{f' ({fmt})' if fmt else ''}: {hint}, or set "
                f"`{self.where}.width` / `.height` to {w} / {h}")

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def capture(self, k: int = 1, *, tag: int | None = None) -> list[NDArray]:
        if self._cap is None:
            self.open()
        for _ in range(self.flush_frames):
            self._cap.grab()
        out = []
        for j in range(k):
            t0 = time.perf_counter()
            ok, frame = self._cap.read()
            if not ok or frame is None:
                raise CameraError(f"camera {self.device!r}: no frame (frame {j + 1} of {k})")
            self.exposure_accounted_s += time.perf_counter() - t0
            self.size_wh = (int(frame.shape[1]), int(frame.shape[0]))
            out.append(to_gray(frame))
        return out


def _manual_exposure(cap: Any) -> float:
    """The ``CAP_PROP_AUTO_EXPOSURE`` value that switches auto-exposure off: OpenCV's V4L2
    backend passes it to ``V4L2_CID_EXPOSURE_AUTO`` as is (1 = ``V4L2_EXPOSURE_MANUAL``,
    3 = aperture priority); DirectShow and the old libv4l mapping take 0.25 (opencv/opencv
    issue 9738)."""
    try:
        name = str(cap.getBackendName())
    except Exception:  # noqa: BLE001 - a backend without a name: the classic value
        name = ""
    return 1.0 if name.upper() == "V4L2" else 0.25


def _fourcc_of(cap: Any) -> str:
    """The pixel format a capture reports (``"MJPG"``), or "" when it reports none."""
    import cv2

    try:
        code = int(cap.get(cv2.CAP_PROP_FOURCC))
    except (TypeError, ValueError):
        return ""
    text = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4))
    return text if code > 0 and text.isprintable() else ""


class FolderCamera(Camera):
    """Replays the images of a folder in name order, one per captured frame.

    Raises :class:`CameraError` when the folder is empty or runs out of images.
    """

    def __init__(self, folder: str | Path, *, camera_id: str | None = None) -> None:
        super().__init__()
        self.folder = Path(folder)
        self.id = camera_id or f"folder:{self.folder.name}"
        self._files: list[Path] = []
        self._next = 0

    def open(self) -> None:
        if self._files:
            return
        if not self.folder.is_dir():
            raise CameraError(f"{self.folder}: not a folder")
        self._files = sorted(p for p in self.folder.iterdir()
                             if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self._files:
            raise CameraError(f"{self.folder}: no images ({', '.join(IMAGE_SUFFIXES)})")

    def capture(self, k: int = 1, *, tag: int | None = None) -> list[NDArray]:
        from calib.detect import load_image

        self.open()
        out = []
        for _ in range(k):
            if self._next >= len(self._files):
                raise CameraError(f"{self.folder}: out of images after {len(self._files)}")
            out.append(to_gray(load_image(self._files[self._next])))
            self._next += 1
        return out


class SimCamera(Camera):
    """Renders the mark where the simulated stage really is.

    Parameters
    ----------
    true_pose : callable
        Returns the stage's true ``(x, y, theta)`` now (``SimController.true_position``).
    truth : Transform2D
        The ground-truth map ``stage_T_pixel`` (or ``head_T_pixel``).
    mode : {"fixed_camera", "camera_on_stage"}
    family, tag_id, size_mm : str, int, float
        The mark.
    size_wh : (int, int)
        Image size.
    mark_offset, fixed_mark_xy, mark_theta_deg
        Geometry, see :func:`calib.mount.mark_in_target`.
    exposure_s : float
        Wall seconds per frame. Rendering happens during the exposure: a frame
        takes ``max(exposure_s, render time)``.
    seed : int
        Noise seed; frame j of point ``tag`` uses ``(seed, tag, j)``.
    render_options : dict
        Passed to :func:`calib.render.render_marks` (blur_sigma, noise_sigma, ...).
    lens : calib.lens.Lens or None
        The camera's lens (OpenCV's model): ``truth`` maps *ideal* pixels to the stage
        and the image is rendered through the lens, so a raw pixel p sees the stage
        point ``truth(lens.undistort(p))``.

    Notes
    -----
    Without vignetting (which depends on the absolute pixel position; a lens is
    rendered in a window by shifting its principal point) a frame is a window
    around the mark pasted into one of a few pre-rendered
    noisy backgrounds. The window is rendered noise-free once per true pose (the
    k frames of a settled point share it; a ringing stage renders every frame)
    and each frame gets fresh noise with the renderer's model (Gaussian read
    noise ``noise_sigma`` plus shot noise at 40 e⁻/DN, 8-bit): the same image
    statistics where the detector looks, many times faster than rendering whole
    frames.
    """

    def __init__(
        self,
        true_pose: Callable[[], Sequence[float | None]],
        *,
        truth: Transform2D,
        mode: str,
        family: str,
        tag_id: int,
        size_mm: float,
        size_wh: tuple[int, int] = (1280, 1024),
        mark_offset: Sequence[float] = (0.0, 0.0),
        fixed_mark_xy: Sequence[float] = (0.0, 0.0),
        mark_theta_deg: float = 0.0,
        exposure_s: float = 0.0,
        seed: int = 0,
        camera_id: str = "sim",
        render_options: dict[str, Any] | None = None,
        lens: Any = None,
    ) -> None:
        super().__init__()
        self.lens = lens
        self.true_pose = true_pose
        self.truth = truth
        self.mode = mode
        self.family, self.tag_id, self.size_mm = family, int(tag_id), float(size_mm)
        self.size_wh = (int(size_wh[0]), int(size_wh[1]))
        self.mark_offset = tuple(mark_offset)
        self.fixed_mark_xy = tuple(fixed_mark_xy)
        self.mark_theta_deg = float(mark_theta_deg)
        self.exposure_s = float(exposure_s)
        self.seed = int(seed)
        self.id = camera_id
        self.render_options = dict(render_options or {})
        self.render_s = 0.0  # wall time spent rendering (simulation overhead)
        self.last_truth: list[Any] = []
        self._bank: dict[int, NDArray] = {}
        self._window: tuple[bytes, Any] | None = None
        self._frames_of: dict[int, int] = {}  # frames captured so far per tag

    #: Backgrounds kept in the bank.
    BANK = 4

    def open(self) -> None:
        for j in range(self.BANK):  # render the paper now, not during the first exposure
            self._background(j)

    def pixel_H_mark(self, x: float, y: float, theta: float | None) -> NDArray[np.float64]:
        """The homography mark plane -> pixels for a true stage pose."""
        from calib.mount import mark_in_target

        t_mark = mark_in_target(
            self.mode, (x, y), 0.0 if theta is None else float(theta),
            mark_offset=self.mark_offset, fixed_mark_xy=self.fixed_mark_xy,
            mark_theta_deg=self.mark_theta_deg, mirrored=self.truth.mirrored,
        )
        return (self.truth.inverse() @ t_mark).matrix

    def _background(self, j: int) -> NDArray:
        """Pre-rendered noisy paper (a small bank, reused outside the mark's window)."""
        from calib.render import render_marks

        b = j % self.BANK
        if b not in self._bank:
            seed = np.random.SeedSequence([self.seed, 2**31, b])
            self._bank[b] = render_marks(self.size_wh, [], seed=np.random.default_rng(seed),
                                         **self.render_options).image
        return self._bank[b]

    def _clean_window(self, h: NDArray[np.float64]) -> tuple[Any, ...] | None:
        """Noise-free window around the mark (float DN) and its truth; cached per pose."""
        from calib.render import MarkSpec, render_marks

        key = h.tobytes()
        if self._window is not None and self._window[0] == key:
            return self._window[1]
        w, hh = self.size_wh
        opts = self.render_options
        s = self.size_mm / 2
        c = np.array([[-s, -s, 1.0], [s, -s, 1.0], [s, s, 1.0], [-s, s, 1.0]]) @ h.T
        c = c[:, :2] / c[:, 2:]
        if self.lens is not None:  # the outline bends: its image, 8 points per edge
            t = np.linspace(0.0, 1.0, 8, endpoint=False)[:, None, None]
            c = self.lens.distort((c + t * (np.roll(c, -1, axis=0) - c)).reshape(-1, 2))
        pad = int(4 * float(opts.get("blur_sigma", 1.0))) + 8
        x0 = max(int(np.floor(c[:, 0].min())) - pad, 0)
        y0 = max(int(np.floor(c[:, 1].min())) - pad, 0)
        x1 = min(int(np.ceil(c[:, 0].max())) + pad + 1, w)
        y1 = min(int(np.ceil(c[:, 1].max())) + pad + 1, hh)
        if x1 - x0 < 2 or y1 - y0 < 2:  # the mark is out of view
            out = None
        else:
            shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
            clean_opts = {**opts, "noise_sigma": 0.0, "shot_noise": False, "bit_depth": 16}
            if self.lens is not None:  # the same lens seen from the window's origin
                clean_opts["lens"] = replace(self.lens, cx=self.lens.cx - x0,
                                             cy=self.lens.cy - y0)
            r = render_marks((x1 - x0, y1 - y0),
                             [MarkSpec(self.family, self.tag_id, self.size_mm, shift @ h)],
                             **clean_opts)
            m = r.marks[0]
            off = np.array([x0, y0], dtype=float)
            truth = type(m)(m.tag_id, m.family, m.corners + off, m.center + off,
                            m.corners_ideal + off, m.center_ideal + off)
            out = (x0, y0, x1, y1, r.image.astype(np.float32) / np.float32(257.0), truth)
        self._window = (key, out)
        return out

    def _render(self, h: NDArray[np.float64], rng: np.random.Generator, j: int) -> tuple[
            NDArray, Any]:
        from calib.render import MarkSpec, render_marks

        opts = self.render_options
        if opts.get("vignetting") or opts.get("radial_k1"):
            r = render_marks(self.size_wh, [MarkSpec(self.family, self.tag_id, self.size_mm, h)],
                             seed=rng, lens=self.lens, **opts)
            return r.image, r.marks[0]
        win = self._clean_window(h)
        img = self._background(j).copy()
        if win is None:
            return img, None
        x0, y0, x1, y1, clean, truth = win
        # the renderer's noise model: read noise plus shot noise (40 e-/DN)
        var = np.float32(float(opts.get("noise_sigma", 2.0)) ** 2) + np.maximum(
            clean, 0) / np.float32(40.0)
        noisy = clean + rng.standard_normal(clean.shape, dtype=np.float32) * np.sqrt(var)
        img[y0:y1, x0:x1] = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        return img, truth

    def capture(self, k: int = 1, *, tag: int | None = None) -> list[NDArray]:
        out = []
        self.last_truth = []
        # frames of one tag captured in several calls (settling by sight) continue its
        # frame numbers: each frame its own noise
        j0 = 0 if tag is None else self._frames_of.get(int(tag), 0)
        if tag is not None:
            self._frames_of[int(tag)] = j0 + k
        for j in range(j0, j0 + k):
            t0 = time.perf_counter()
            x, y, th = self.true_pose()
            h = self.pixel_H_mark(float(x), float(y), th)
            seed = np.random.SeedSequence([self.seed, 0 if tag is None else int(tag) + 1, j])
            img, truth = self._render(h, np.random.default_rng(seed), j)
            out.append(img)
            self.last_truth.append(truth)
            spent = time.perf_counter() - t0
            self.render_s += spent
            if spent < self.exposure_s:
                time.sleep(self.exposure_s - spent)
            self.exposure_accounted_s += self.exposure_s
        return out
