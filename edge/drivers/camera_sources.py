"""Where camera frames come from: the Pi camera (picamera2), OpenCV, or files and arrays, behind one primitive.

Each source implements ``_capture(timeout_s) -> (image, t_s) | None`` (the newest frame and its capture
time; the same pair again when nothing new arrived):

- :class:`Picamera2Source`: the Pi camera through picamera2 (libcamera): a small video configuration
  with ``queue=False`` (a capture returns a frame exposed after the request, not a queued old one),
  fixed ``FrameDurationLimits`` for the rate, and the frame's ``SensorTimestamp``.
- :class:`OpenCVSource`: ``cv2.VideoCapture`` (USB webcams, V4L2), the fallback.
- :class:`FileSource`: a video file, a directory of images or an array of frames played at a rate
  on a clock (replaying recordings, tests).

:func:`open_camera` picks the first that works (picamera2, then OpenCV), naming each failure. What
reads a source, marks frames frozen / black / corrupt and preprocesses them is :mod:`edge.drivers.camera`.
"""

from __future__ import annotations

import glob
import math
import os
from typing import Any, Sequence

import numpy as np

from edge.clock import Clock, MonotonicClock
from edge.errors import (
    EdgeValueError,
    InitialisationError,
    OperationError,
    UnavailableError,
    import_optional,
    missing_extra,
)
from edge.lifecycle import Closing

_IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff")


def import_cv2() -> Any:
    """OpenCV, or the error naming the extra that installs it."""
    return import_optional("cv2", "OpenCV (opencv-python-headless)", "drivers")


class FrameSource(Closing):
    """Base of frame sources. Subclasses implement ``_capture(timeout_s)`` returning ``(image, t_s)``
    of the newest frame (the same pair again when nothing new arrived) or ``None``."""

    name = "source"

    def capture(self, timeout_s: float | None = None) -> tuple[np.ndarray, float] | None:
        return self._capture(timeout_s)

    def _capture(self, timeout_s: float | None) -> tuple[np.ndarray, float] | None:  # pragma: no cover - abstract
        raise NotImplementedError

    def close(self) -> None:
        pass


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
                extra = "picamera2 (apt install python3-picamera2 on Raspberry Pi OS)"
                raise missing_extra(extra, "drivers", exc) from exc
        self.clock = clock if clock is not None else MonotonicClock()
        self._sensor_time = isinstance(self.clock, MonotonicClock)
        self.size = (int(size[0]), int(size[1]))
        self.format = format
        frame_us = int(round(1e6 / fps))
        try:
            cam = module.Picamera2(camera_num)
        except Exception as exc:  # picamera2 raises RuntimeError/IndexError when no camera is attached
            raise InitialisationError(
                f"picamera2: no camera {camera_num} ({exc}); check the ribbon and `rpicam-hello --list-cameras`"
            ) from exc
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

    def __init__(
        self,
        device: int | str = 0,
        size: tuple[int, int] | None = None,
        fps: float | None = None,
        *,
        capture: Any = None,
        clock: Clock | None = None,
    ):
        self._cap = None
        cv2 = import_cv2()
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

    def __init__(
        self,
        frames: str | Sequence[np.ndarray] | np.ndarray,
        rate_hz: float = 30.0,
        *,
        clock: Clock | None = None,
        loop: bool = True,
    ):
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
        cv2 = import_cv2()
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
