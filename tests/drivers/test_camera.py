"""Camera driver: latest-frame semantics and health checks against the virtual camera, preprocessing
against a plain reference, source selection with injected picamera2 / OpenCV stand-ins, file replay."""

from __future__ import annotations

import math
import time
import types

import cv2
import numpy as np
import pytest

from edge.clock import MonotonicClock
from edge.drivers.camera import Camera, FileSource, OpenCVSource, Picamera2Source, Preprocessor, open_camera
from edge.errors import EdgeTimeoutError, EdgeValueError, InitialisationError, UnavailableError
from hil_sim.clock import SimClock
from hil_sim.devices.camera import VirtualCamera
from hil_sim.faults import Fault, FaultSchedule


def make(faults=None, fps=100.0, **cam_kwargs):
    clock = SimClock()
    source = VirtualCamera(lambda t: 0.2 * math.sin(t), clock, size=64, fps=fps, faults=faults)
    return Camera(source, period_s=1 / fps, clock=clock, **cam_kwargs), clock


def test_frames_carry_grid_timestamps_and_sequence_numbers():
    cam, clock = make()
    seqs, times = [], []
    for _ in range(10):
        clock.sleep(0.01)
        f = cam.read()
        assert f.valid and f.image.shape == (64, 64, 3) and f.image.dtype == np.uint8
        seqs.append(f.seq)
        times.append(f.t_s)
    assert seqs == list(range(1, 11))
    np.testing.assert_allclose(np.diff(times), 0.01, atol=1e-9)
    again = cam.read()  # same period: the same frame, not a new one
    assert again.seq == 10 and again.t_s == times[-1]


def test_reading_slower_than_the_camera_gets_the_latest_frame():
    cam, clock = make(fps=100)
    clock.sleep(0.1)
    first = cam.read()
    clock.sleep(0.05)  # five frames go by unread
    latest = cam.read()
    assert latest.t_s == pytest.approx(first.t_s + 0.05) and latest.seq == first.seq + 1


def test_freeze_is_flagged_after_n_periods_and_clears():
    faults = FaultSchedule([Fault("camera_freeze", onset_s=0.2, duration_s=0.2, target="camera")])
    cam, clock = make(faults, freeze_periods=3)
    status = {}
    while clock.now() < 0.6:
        clock.sleep(0.01)
        status[round(clock.now(), 2)] = cam.read().status
    assert status[0.2] == "ok" and status[0.22] == "ok"  # within 3 periods: a repeat, not yet frozen
    assert all(status[t] == "frozen" for t in (0.25, 0.3, 0.39))
    assert status[0.41] == "ok" and cam.stats.frozen > 0


def test_black_and_corrupt_frames_are_invalid():
    faults = FaultSchedule([
        Fault("black_frames", onset_s=0.105, duration_s=0.05),
        Fault("camera_corrupt", onset_s=0.305, duration_s=0.05),
    ])
    cam, clock = make(faults)
    seen = set()
    while clock.now() < 0.5:
        clock.sleep(0.01)
        f = cam.read()
        seen.add(f.status)
        if f.status == "corrupt":
            assert f.image is None
    assert seen == {"ok", "black", "corrupt"}
    assert cam.stats.black == 5 and cam.stats.corrupt == 5


def test_identical_pixels_for_n_new_frames_count_as_frozen():
    clock = SimClock()
    still = np.full((32, 32, 3), 100, np.uint8)
    cam = Camera(FileSource([still] * 3, rate_hz=100, clock=clock), period_s=0.01, freeze_periods=2, clock=clock)
    statuses = []
    for _ in range(3):
        clock.sleep(0.01)
        statuses.append(cam.read().status)
    assert statuses[-1] == "frozen"


def test_wait_frame_times_out_with_a_clear_error():
    clock = SimClock()
    src = FileSource([np.zeros((8, 8, 3), np.uint8)], rate_hz=10, clock=clock, loop=False)
    cam = Camera(src, period_s=0.1, clock=clock)
    with pytest.raises(EdgeTimeoutError, match="no new valid frame"):
        cam.wait_frame(timeout_s=0.5)


def test_file_source_plays_arrays_and_an_image_directory(tmp_path):
    clock = SimClock()
    frames = [np.full((16, 16, 3), 40 + 10 * i, np.uint8) for i in range(5)]
    for i, f in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), f)
    for make_source in (lambda: FileSource(frames, rate_hz=10, clock=clock), lambda: FileSource(str(tmp_path), rate_hz=10, clock=clock)):
        src = make_source()
        cam = Camera(src, period_s=0.1, clock=clock)
        clock.sleep(0.25)
        f = cam.read()
        assert f.image[0, 0, 0] == 60  # frame index 2 at t = 0.25 s after the start
    with pytest.raises(EdgeValueError):
        FileSource(str(tmp_path / "missing.mp4"), clock=clock)


def test_threaded_camera_never_blocks_and_closes_within_its_deadline():
    class SlowSource(Picamera2Source.__mro__[1]):  # a FrameSource whose capture blocks like hardware
        name = "slow"

        def __init__(self):
            self.clock = MonotonicClock()
            self.n = 0

        def _capture(self, timeout_s):
            time.sleep(0.005)
            self.n += 1
            return np.full((8, 8, 3), 50 + self.n % 100, np.uint8), self.clock.now()

    cam = Camera(SlowSource(), period_s=0.005, threaded=True)
    try:
        frame = cam.wait_frame(timeout_s=2.0)
        assert frame.valid and frame.seq >= 1
    finally:
        t0 = time.monotonic()
        cam.close(timeout_s=1.0)
        assert time.monotonic() - t0 < 1.0
    cam.close()


# ---- preprocessing --------------------------------------------------------------------------
def test_preprocessor_matches_a_plain_reference_into_one_buffer(rng):
    image = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    pre = Preprocessor((64, 64), crop="center", mean=(0.5 * 255,) * 3, std=(0.25 * 255,) * 3)
    out = pre(image)
    ref = cv2.resize(image[:, 20:140], (64, 64), interpolation=cv2.INTER_AREA).astype(np.float32)
    ref = (ref - 127.5) / 63.75
    assert out.shape == (1, 64, 64, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out[0], ref, atol=1e-5)
    assert pre(image[::-1].copy()) is out  # the same preallocated buffer every call


def test_preprocessor_per_channel_normalisation(rng):
    image = rng.integers(0, 256, (40, 40, 3), dtype=np.uint8)
    mean, std = (10.0, 20.0, 30.0), (50.0, 60.0, 70.0)
    out = Preprocessor((40, 40), mean=mean, std=std)(image)
    np.testing.assert_allclose(out[0], (image.astype(np.float32) - mean) / std, rtol=1e-5, atol=1e-5)


def test_preprocessor_layouts_gray_and_explicit_crop(rng):
    image = rng.integers(0, 256, (100, 100, 3), dtype=np.uint8)
    nchw = Preprocessor((32, 16), crop=(10, 20, 50, 40), layout="nchw")(image)
    assert nchw.shape == (1, 3, 16, 32)
    ref = cv2.resize(image[20:60, 10:60], (32, 16), interpolation=cv2.INTER_AREA) / 255.0
    np.testing.assert_allclose(nchw[0].transpose(1, 2, 0), ref, atol=1e-6)
    gray = Preprocessor((16, 16), gray=True)(image)
    assert gray.shape == (1, 16, 16, 1) and 0 <= gray.min() and gray.max() <= 1
    with pytest.raises(EdgeValueError, match="does not fit"):
        Preprocessor((8, 8), crop=(90, 90, 20, 20))(image)
    with pytest.raises(EdgeValueError, match="uint8"):
        Preprocessor((8, 8))(image.astype(np.float32))


# ---- source selection with injected backends --------------------------------------------------
class FakeRequest:
    def __init__(self, cam):
        self.cam = cam

    def make_array(self, name):
        assert name == "main"
        w, h = self.cam.config["main"]["size"]
        return np.full((h, w, 3), 77, np.uint8)

    def get_metadata(self):
        return {"SensorTimestamp": 123_456_789_000}

    def release(self):
        self.cam.released += 1


def fake_picamera2(fail_open=False):
    calls = []

    class Picamera2:
        def __init__(self, camera_num=0):
            if fail_open:
                raise RuntimeError("Camera __init__ sequence did not complete.")
            self.released = 0
            calls.append(("init", camera_num))

        def create_video_configuration(self, main, buffer_count, queue, controls):
            calls.append(("config", main, buffer_count, queue, controls))
            return {"main": main, "controls": controls}

        def configure(self, config):
            self.config = config

        def start(self):
            calls.append(("start",))

        def capture_request(self):
            return FakeRequest(self)

        def stop(self):
            calls.append(("stop",))

        def close(self):
            calls.append(("close",))

    return types.SimpleNamespace(Picamera2=Picamera2), calls


class FakeCapture:
    def __init__(self, opened=True):
        self.opened = opened
        self.props = {}

    def isOpened(self):
        return self.opened

    def set(self, prop, value):
        self.props[prop] = value
        return True

    def read(self):
        bgr = np.zeros((24, 32, 3), np.uint8)
        bgr[..., 0] = 255  # blue in BGR
        return True, bgr

    def release(self):
        self.opened = False


def test_picamera2_is_configured_as_documented_and_preferred():
    module, calls = fake_picamera2()
    src = open_camera(size=(128, 96), fps=100, picamera2_module=module, clock=MonotonicClock())
    assert isinstance(src, Picamera2Source)
    config = next(c for c in calls if c[0] == "config")
    assert config[1] == {"size": (128, 96), "format": "BGR888"} and config[3] is False
    assert config[4] == {"FrameDurationLimits": (10000, 10000)}
    image, t_s = src.capture()
    assert image.shape == (96, 128, 3) and t_s == pytest.approx(123.456789)
    assert src._cam.released == 1  # every request goes back to libcamera
    src.close()
    src.close()
    assert calls[-2:] == [("stop",), ("close",)]


def test_auto_falls_back_to_opencv_and_names_every_failure():
    module, _ = fake_picamera2(fail_open=True)
    src = open_camera(picamera2_module=module, cv2_capture=FakeCapture())
    assert isinstance(src, OpenCVSource)
    image, _ = src.capture()
    assert tuple(image[0, 0]) == (0, 0, 255)  # converted to RGB
    with pytest.raises(InitialisationError) as info:
        open_camera(picamera2_module=module, cv2_capture=FakeCapture(opened=False))
    assert "picamera2:" in str(info.value) and "opencv:" in str(info.value)
    with pytest.raises(InitialisationError):
        open_camera("picamera2", picamera2_module=module)


def test_missing_picamera2_says_how_to_install_it():
    try:
        import picamera2  # noqa: F401
    except ImportError:
        with pytest.raises(UnavailableError, match="picamera2"):
            Picamera2Source()
    else:  # pragma: no cover - on a Pi
        pytest.skip("picamera2 is installed here")
