"""Camera frames with capture timestamps, sequence numbers and health checks, and preprocessing.

Sources (each implements one primitive, ``_capture(timeout_s) -> (image, t_s) | None``):

- :class:`Picamera2Source`: the Pi camera through picamera2 (libcamera): a small video configuration
  with ``queue=False`` (a capture returns a frame exposed after the request, not a queued old one),
  fixed ``FrameDurationLimits`` for the rate, and the frame's ``SensorTimestamp``.
- :class:`OpenCVSource`: ``cv2.VideoCapture`` (USB webcams, V4L2), the fallback.
- :class:`FileSource`: a video file, a directory of images or an array of frames played at a rate
  on a clock (replaying recordings, tests).

:func:`open_camera` picks the first that works (picamera2, then OpenCV), naming each failure.

:class:`Camera` wraps a source with latest-frame semantics (optionally a grabber thread, so ``read``
never waits and never returns a queued old frame) and marks each :class:`Frame`: ``frozen`` (no new
frame for ``freeze_periods`` periods, or identical pixels that long), ``black`` (mean level below
``black_level``), ``corrupt`` (missing, wrong shape or dtype). :class:`Preprocessor` crops, resizes
and normalises with OpenCV into a preallocated buffer.

Wiring: the Pi camera's ribbon into the CSI port (contacts towards the HDMI side on a Pi 4); check
with ``rpicam-hello --list-cameras`` (``libcamera-hello`` on older images).

Example::

    cam = Camera(open_camera(size=(128, 128), fps=100), period_s=0.01, threaded=True)
    pre = Preprocessor((96, 96), crop="center")
    frame = cam.read(); x = pre(frame.image) if frame.valid else None
"""

from __future__ import annotations

import glob
import math
import os
import threading
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from edge.clock import Clock, MonotonicClock
from edge.errors import EdgeTimeoutError, EdgeValueError, InitialisationError, OperationError, UnavailableError, missing_extra

_IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff")


def _cv2() -> Any:
    try:
        import cv2
    except ImportError as exc:
        raise missing_extra("OpenCV (opencv-python-headless)", "drivers", exc) from exc
    return cv2


@dataclass
class Frame:
    """One frame: ``image`` (H×W×3 uint8 RGB, or H×W gray), ``t_s`` capture time on the camera's
    clock, ``seq`` the number of new frames seen (a repeat keeps its seq), ``status`` one of ``ok``,
    ``frozen``, ``black``, ``corrupt``, ``none`` (no frame yet)."""

    image: np.ndarray | None
    t_s: float
    seq: int
    status: str = "ok"

    @property
    def valid(self) -> bool:
        return self.status == "ok"


@dataclass
class CameraStats:
    reads: int = 0
    new_frames: int = 0
    frozen: int = 0
    black: int = 0
    corrupt: int = 0
    errors: int = 0
    extra: dict[str, int] = field(default_factory=dict)


class FrameSource:
    """Base of frame sources. Subclasses implement ``_capture(timeout_s)`` returning ``(image, t_s)``
    of the newest frame (the same pair again when nothing new arrived) or ``None``."""

    name = "source"

    def capture(self, timeout_s: float | None = None) -> tuple[np.ndarray, float] | None:
        return self._capture(timeout_s)

    def _capture(self, timeout_s: float | None) -> tuple[np.ndarray, float] | None:  # pragma: no cover - abstract
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self) -> "FrameSource":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Picamera2Source(FrameSource):
    """The Pi camera through picamera2. ``size`` (w, h) in px, ``fps`` frames per second,
    ``format`` ``"BGR888"`` (numpy arrays in R, G, B order: libcamera names formats by their
    little-endian word layout) or ``"YUV420"`` (the Y plane only, gray). ``module`` injects a
    picamera2-compatible module (tests). Timestamps are the sensor's (CLOCK_MONOTONIC, the same
    axis as :class:`edge.clock.MonotonicClock`) when ``clock`` is a MonotonicClock, else ``clock.now()``."""

    name = "picamera2"

    def __init__(
        self,
        size: tuple[int, int] = (128, 128),
        fps: float = 100.0,
        *,
        format: str = "BGR888",
        camera_num: int = 0,
        buffer_count: int = 2,
        module: Any = None,
        clock: Clock | None = None,
    ):
        self._cam = None
        if format not in ("BGR888", "YUV420"):
            raise EdgeValueError(f"format must be 'BGR888' (RGB arrays) or 'YUV420' (gray), got {format!r}")
        if module is None:
            try:
                import picamera2 as module
            except ImportError as exc:
                raise missing_extra("picamera2 (apt install python3-picamera2 on Raspberry Pi OS)", "drivers", exc) from exc
        self.clock = clock if clock is not None else MonotonicClock()
        self._sensor_time = isinstance(self.clock, MonotonicClock)
        self.size = (int(size[0]), int(size[1]))
        self.format = format
        frame_us = int(round(1e6 / fps))
        try:
            cam = module.Picamera2(camera_num)
        except Exception as exc:  # picamera2 raises RuntimeError/IndexError when no camera is attached
            raise InitialisationError(f"picamera2: no camera {camera_num} ({exc}); check the ribbon and `rpicam-hello --list-cameras`") from exc
        try:
            config = cam.create_video_configuration(
                main={"size": self.size, "format": format},
                buffer_count=buffer_count,
                queue=False,
                controls={"FrameDurationLimits": (frame_us, frame_us)},
            )
            cam.configure(config)
            cam.start()
        except Exception as exc:
            cam.close()
            raise InitialisationError(f"picamera2: cannot configure {self.size} {format} at {fps} fps ({exc})") from exc
        self._cam = cam

    def _capture(self, timeout_s: float | None) -> tuple[np.ndarray, float] | None:
        if self._cam is None:
            raise OperationError("picamera2 source is closed")
        request = self._cam.capture_request()
        try:
            image = request.make_array("main")
            metadata = request.get_metadata()
        finally:
            request.release()  # buffers go back to libcamera at once, or the pipeline stalls
        ts_ns = metadata.get("SensorTimestamp") if self._sensor_time else None
        t_s = ts_ns * 1e-9 if ts_ns else self.clock.now()
        if self.format == "YUV420":
            image = image[: self.size[1], : self.size[0]]
        return image, t_s

    def close(self) -> None:
        cam, self._cam = self._cam, None
        if cam is not None:
            try:
                cam.stop()
            finally:
                cam.close()


class OpenCVSource(FrameSource):
    """``cv2.VideoCapture`` on a device index or URL/path; frames converted to RGB. ``capture``
    injects a VideoCapture-like object (tests). Timestamps are ``clock.now()`` when the read returns."""

    name = "opencv"

    def __init__(self, device: int | str = 0, size: tuple[int, int] | None = None, fps: float | None = None, *, capture: Any = None, clock: Clock | None = None):
        self._cap = None
        cv2 = _cv2()
        self._cv2 = cv2
        self.clock = clock if clock is not None else MonotonicClock()
        cap = capture if capture is not None else cv2.VideoCapture(device)
        if not cap.isOpened():
            cap.release()
            raise InitialisationError(f"OpenCV could not open video device {device!r}; check `v4l2-ctl --list-devices`")
        if size is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, size[0])
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, size[1])
        if fps is not None:
            cap.set(cv2.CAP_PROP_FPS, fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # latest frame, not a queue of old ones (where supported)
        self._cap = cap
        self.device = device

    def _capture(self, timeout_s: float | None) -> tuple[np.ndarray, float] | None:
        if self._cap is None:
            raise OperationError("OpenCV source is closed")
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            return None
        return self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB), self.clock.now()

    def close(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()


class FileSource(FrameSource):
    """Frames from a video file, a directory (or glob) of images, or an array/list of frames (RGB),
    played at ``rate_hz`` on ``clock``: ``capture`` returns the frame due now (latest-frame semantics),
    its timestamp being when it became due. ``loop`` restarts at the end; otherwise the last frame
    repeats (and a :class:`Camera` will call it frozen)."""

    name = "file"

    def __init__(self, frames: str | Sequence[np.ndarray] | np.ndarray, rate_hz: float = 30.0, *, clock: Clock | None = None, loop: bool = True):
        if rate_hz <= 0:
            raise EdgeValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.clock = clock if clock is not None else MonotonicClock()
        self.rate_hz = float(rate_hz)
        self.loop = loop
        self.frames = self._load(frames) if isinstance(frames, (str, os.PathLike)) else [np.asarray(f) for f in frames]
        if not self.frames:
            raise EdgeValueError(f"no frames in {frames!r}; expected a video, an image directory or a list of arrays")
        self._start_s = self.clock.now()

    @staticmethod
    def _load(path: Any) -> list[np.ndarray]:
        cv2 = _cv2()
        path = str(path)
        if os.path.isdir(path) or any(c in path for c in "*?["):
            pattern = os.path.join(path, "*") if os.path.isdir(path) else path
            files = sorted(f for f in glob.glob(pattern) if f.lower().endswith(_IMAGE_EXTENSIONS))
            images = [cv2.imread(f, cv2.IMREAD_COLOR) for f in files]
            return [cv2.cvtColor(im, cv2.COLOR_BGR2RGB) for im in images if im is not None]
        if not os.path.exists(path):
            raise EdgeValueError(f"frame source {path!r} does not exist")
        cap = cv2.VideoCapture(path)
        out = []
        try:
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                out.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        finally:
            cap.release()
        return out

    def _capture(self, timeout_s: float | None) -> tuple[np.ndarray, float] | None:
        k = math.floor((self.clock.now() - self._start_s) * self.rate_hz + 1e-9)
        n = len(self.frames)
        if k >= n and not self.loop:
            k = n - 1
        return self.frames[k % n], self._start_s + k / self.rate_hz


def open_camera(
    kind: str = "auto",
    *,
    size: tuple[int, int] = (128, 128),
    fps: float = 100.0,
    device: int | str = 0,
    clock: Clock | None = None,
    picamera2_module: Any = None,
    cv2_capture: Any = None,
) -> FrameSource:
    """Open a camera source: ``"picamera2"``, ``"opencv"`` or ``"auto"`` (picamera2, then OpenCV).
    A missing or failing backend is skipped under ``auto``; if none opens, the error lists each
    attempt and its reason."""
    if kind not in ("auto", "picamera2", "opencv"):
        raise EdgeValueError(f"camera kind must be 'auto', 'picamera2' or 'opencv', got {kind!r}")
    attempts: list[str] = []
    if kind in ("auto", "picamera2"):
        try:
            return Picamera2Source(size, fps, module=picamera2_module, clock=clock)
        except (UnavailableError, InitialisationError) as exc:
            if kind == "picamera2":
                raise
            attempts.append(f"picamera2: {exc}")
    try:
        return OpenCVSource(device, size, fps, capture=cv2_capture, clock=clock)
    except (UnavailableError, InitialisationError) as exc:
        if kind == "opencv":
            raise
        attempts.append(f"opencv: {exc}")
    raise InitialisationError("no camera could be opened; tried " + "; ".join(attempts))


class Camera:
    """Latest-frame reader with health checks over a :class:`FrameSource`.

    ``period_s`` is the expected frame period; a frame is ``frozen`` when nothing new arrived for
    ``freeze_periods`` periods or the pixels stayed identical for that many new frames; ``black`` when
    its mean level (0..255) is below ``black_level``; ``corrupt`` when it is not a uint8 H×W(×3)
    array of ``expected_shape`` (default: the first good frame's shape). ``threaded`` runs a grabber
    thread (for blocking hardware sources); otherwise ``read`` captures synchronously (lockstep HIL).
    """

    def __init__(
        self,
        source: FrameSource,
        *,
        period_s: float = 0.01,
        freeze_periods: int = 5,
        black_level: float = 10.0,
        expected_shape: tuple[int, ...] | None = None,
        clock: Clock | None = None,
        threaded: bool = False,
        capture_timeout_s: float = 1.0,
    ):
        self._source = None
        if period_s <= 0 or freeze_periods < 1:
            raise EdgeValueError(f"period_s must be > 0 and freeze_periods >= 1, got {period_s}, {freeze_periods}")
        self.clock = clock if clock is not None else getattr(source, "clock", None) or MonotonicClock()
        self.period_s = float(period_s)
        self.freeze_periods = int(freeze_periods)
        self.black_level = float(black_level)
        self.expected_shape = tuple(expected_shape) if expected_shape is not None else None
        self.capture_timeout_s = capture_timeout_s
        self.stats = CameraStats()
        self._seq = 0
        self._last_t_s = -math.inf
        self._last_new_s = self.clock.now()
        self._last_image: np.ndarray | None = None
        self._last_frame = Frame(None, -math.inf, 0, "none")
        self._same_pixels = 0
        self._latest: tuple[np.ndarray, float] | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread_error: BaseException | None = None
        self._source = source
        if threaded:
            self._thread = threading.Thread(target=self._grab_loop, name=f"Camera[{source.name}]", daemon=True)
            self._thread.start()

    # ---- grabbing ---------------------------------------------------------------------------
    def _grab_loop(self) -> None:
        try:
            while not self._stop.is_set():
                got = self._source.capture(self.capture_timeout_s)
                if got is not None:
                    with self._lock:
                        self._latest = got
        except BaseException as exc:  # handed to read(), which raises it in the caller's thread
            self._thread_error = exc

    def _next(self) -> tuple[np.ndarray, float] | None:
        if self._thread is None:
            return self._source.capture(0.0)
        if self._thread_error is not None:
            raise OperationError(f"camera grabber thread failed: {self._thread_error}") from self._thread_error
        with self._lock:
            return self._latest

    def read(self) -> Frame:
        """The newest frame, marked. Never blocks in threaded mode."""
        if self._source is None:
            raise OperationError("camera is closed; open a new one")
        self.stats.reads += 1
        try:
            got = self._next()
        except OperationError:
            self.stats.errors += 1
            raise
        now = self.clock.now()
        if got is None or got[1] == self._last_t_s:
            # Nothing new: repeat the last frame (with its status) while within the freeze limit.
            if now - self._last_new_s > self.freeze_periods * self.period_s + 1e-9:
                self.stats.frozen += 1
                return Frame(self._last_image, self._last_t_s, self._seq, "frozen")
            return self._last_frame
        image, t_s = got
        self._seq += 1
        self.stats.new_frames += 1
        self._last_new_s = now
        self._last_t_s = t_s
        status = self._check(image)
        if status != "corrupt":
            if self._last_image is not None and image.shape == self._last_image.shape and np.array_equal(image, self._last_image):
                self._same_pixels += 1
            else:
                self._same_pixels = 0
            self._last_image = image
            if status == "ok" and self._same_pixels >= self.freeze_periods:
                status = "frozen"
                self.stats.frozen += 1
        self._last_frame = Frame(image if status != "corrupt" else None, t_s, self._seq, status)
        return self._last_frame

    def _check(self, image: Any) -> str:
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3) or image.size == 0:
            self.stats.corrupt += 1
            return "corrupt"
        if self.expected_shape is None:
            self.expected_shape = image.shape
        if image.shape != self.expected_shape:
            self.stats.corrupt += 1
            return "corrupt"
        step = max(1, min(image.shape[0], image.shape[1]) // 32)  # ~1000 pixels decide "black"
        if float(image[::step, ::step].mean()) < self.black_level:
            self.stats.black += 1
            return "black"
        return "ok"

    def wait_frame(self, timeout_s: float = 1.0) -> Frame:
        """Read until a new valid frame arrives or ``timeout_s`` passes (EdgeTimeoutError)."""
        deadline = self.clock.now() + timeout_s
        seq = self._seq
        while True:
            frame = self.read()
            if frame.seq != seq and frame.valid:
                return frame
            if self.clock.now() >= deadline:
                raise EdgeTimeoutError(f"no new valid frame within {timeout_s} s (last status {frame.status}); check the camera")
            self.clock.sleep(min(self.period_s / 4, 0.005))

    # ---- lifecycle -----------------------------------------------------------------------------
    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the grabber (joined within ``timeout_s``) and close the source. Safe to call twice."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout_s)
        source, self._source = self._source, None
        if source is not None:
            source.close()

    def __enter__(self) -> "Camera":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Preprocessor:
    """Crop → resize → normalise into one preallocated buffer (no allocation per frame).

    ``out_size`` (w, h) px; ``crop`` ``None``, ``"center"`` (largest centred square) or (x, y, w, h);
    ``gray`` converts to one channel; ``layout`` ``"nhwc"`` or ``"nchw"``; the output is
    ``(pixel - mean) / std`` per channel in float32 (defaults map 0..255 to 0..1). The returned array
    is the buffer itself: copy it if you keep it past the next call.
    """

    def __init__(
        self,
        out_size: tuple[int, int] = (96, 96),
        *,
        crop: str | tuple[int, int, int, int] | None = None,
        gray: bool = False,
        layout: str = "nhwc",
        mean: float | Sequence[float] = 0.0,
        std: float | Sequence[float] = 255.0,
        interpolation: str = "area",
    ):
        cv2 = _cv2()
        self._cv2 = cv2
        if layout not in ("nhwc", "nchw"):
            raise EdgeValueError(f"layout must be 'nhwc' or 'nchw', got {layout!r}")
        interp = {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}
        if interpolation not in interp:
            raise EdgeValueError(f"interpolation must be one of {', '.join(interp)}, got {interpolation!r}")
        self.out_w, self.out_h = int(out_size[0]), int(out_size[1])
        self.crop = crop
        self.gray = gray
        self.layout = layout
        self.interpolation = interp[interpolation]
        c = 1 if gray else 3
        std_arr = np.broadcast_to(np.asarray(std, dtype=np.float32), (c,))
        if np.any(std_arr == 0):
            raise EdgeValueError("std must be non-zero")
        mean_arr = np.broadcast_to(np.asarray(mean, dtype=np.float32), (c,))
        # Per-pixel tiles of mean and 1/std: numpy's broadcast over a last axis of 3 runs a 3-long
        # inner loop per pixel (about 10x slower than one flat pass over tiled operands).
        # Uniform values (the usual case) stay scalars: one flat pass each, the mean pass skipped at 0.
        n_px = self.out_h * self.out_w
        uniform = bool(np.all(mean_arr == mean_arr[0]) and np.all(std_arr == std_arr[0]))
        self._mean_flat = np.float32(mean_arr[0]) if uniform else np.tile(mean_arr, n_px)
        self._scale_flat = np.float32(1.0 / std_arr[0]) if uniform else np.tile((1.0 / std_arr).astype(np.float32), n_px)
        self._subtract = not (uniform and mean_arr[0] == 0)
        self._resized = np.empty((self.out_h, self.out_w, 3), dtype=np.uint8)
        self._gray = np.empty((self.out_h, self.out_w), dtype=np.uint8)
        self._work = np.empty((self.out_h, self.out_w, c), dtype=np.float32)
        shape = (1, self.out_h, self.out_w, c) if layout == "nhwc" else (1, c, self.out_h, self.out_w)
        self.output = np.empty(shape, dtype=np.float32)

    def _crop(self, image: np.ndarray) -> np.ndarray:
        if self.crop is None:
            return image
        h, w = image.shape[:2]
        if self.crop == "center":
            s = min(h, w)
            y0, x0 = (h - s) // 2, (w - s) // 2
            return image[y0 : y0 + s, x0 : x0 + s]
        x, y, cw, ch = self.crop
        if x < 0 or y < 0 or x + cw > w or y + ch > h:
            raise EdgeValueError(f"crop {self.crop} does not fit a {w}x{h} frame")
        return image[y : y + ch, x : x + cw]

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise EdgeValueError(f"expected a uint8 HxW or HxWx3 image, got {getattr(image, 'dtype', type(image))} {getattr(image, 'shape', '')}")
        cv2 = self._cv2
        view = self._crop(image)
        if view.ndim == 2:
            view = cv2.cvtColor(np.ascontiguousarray(view), cv2.COLOR_GRAY2RGB)
        cv2.resize(view, (self.out_w, self.out_h), dst=self._resized, interpolation=self.interpolation)
        if self.gray:
            cv2.cvtColor(self._resized, cv2.COLOR_RGB2GRAY, dst=self._gray)
            src = self._gray[:, :, None]
        else:
            src = self._resized
        work = self.output[0] if self.layout == "nhwc" else self._work
        np.copyto(work, src, casting="unsafe")
        flat = work.reshape(-1)  # a view: work is contiguous
        if self._subtract:
            np.subtract(flat, self._mean_flat, out=flat)
        np.multiply(flat, self._scale_flat, out=flat)
        if self.layout == "nchw":
            self.output[0] = self._work.transpose(2, 0, 1)
        return self.output
