"""Camera frames with capture timestamps, sequence numbers and health checks, and preprocessing.

The sources (:class:`Picamera2Source`, :class:`OpenCVSource`, :class:`FileSource`, each a
:class:`FrameSource`) and :func:`open_camera`, which picks the first that works, live in
:mod:`edge.drivers.camera_sources` and are importable from here.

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

import math
import threading
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from edge.clock import Clock, MonotonicClock
from edge.drivers.camera_sources import FileSource as FileSource  # "X as X": re-exported, callers import
from edge.drivers.camera_sources import FrameSource, import_cv2  # the sources from edge.drivers.camera
from edge.drivers.camera_sources import OpenCVSource as OpenCVSource
from edge.drivers.camera_sources import Picamera2Source as Picamera2Source
from edge.drivers.camera_sources import open_camera as open_camera
from edge.errors import EdgeTimeoutError, EdgeValueError, OperationError
from edge.lifecycle import Closing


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


class Camera(Closing):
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
        cv2 = import_cv2()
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
