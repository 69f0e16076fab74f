"""Running the balancer on a device: the inference role in its own process, the control role in this one.

:func:`run_device` starts :func:`inference_process_main` (also the real-time HIL rig's entry point)
on the real camera, then runs the control loop here on the real pins; both on the monotonic clock.
:func:`align_to_frames` phase-locks the control loop to the camera's exposures.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Callable

from edge.apps.balancer.config import SLOT_FIELDS, BalancerConfig
from edge.apps.balancer.control import ControlRole
from edge.apps.balancer.devices import PiCameraFactory, open_control_devices
from edge.apps.balancer.inference import InferenceRole, default_bundle_path
from edge.apps.balancer.report import latency_budget
from edge.clock import Clock, MonotonicClock
from edge.errors import InitialisationError

__all__ = ["align_to_frames", "inference_process_main", "run_device"]

_ALIGN_SPIN_S = 0.002


def align_to_frames(reader: Any, clock: Clock, frame_period_s: float, phase_s: float) -> float:
    """Wait until ``phase_s`` after the next camera exposure (judged from the newest estimate's capture
    stamp and the frame period), so a control loop started now reads each estimate ``phase_s`` after
    its exposure: set it just above the p99 of exposure → slot and the estimate is never a frame older
    than it needs to be. Returns the time waited until (clock seconds)."""
    stamp = reader.read().stamp_s
    now = clock.now()
    if not math.isfinite(stamp):
        return now
    k = math.ceil((now - stamp - phase_s) / frame_period_s + 1e-9)
    target = stamp + max(k, 0) * frame_period_s + phase_s
    if target - now > _ALIGN_SPIN_S:
        clock.sleep_until(target - _ALIGN_SPIN_S)
    # the last stretch polled, so the loop starting right after has the phase to within microseconds
    # (a plain sleep overshoots by up to a millisecond); a simulated clock does not move while polled
    t = clock.now()
    while t < target:
        t_next = clock.now()
        if t_next == t:
            clock.sleep_until(target)
            break
        t = t_next
    return target


def inference_process_main(slot_name: str, model_path: str, config: BalancerConfig, camera_factory: Callable[..., Any],
                           clock_factory: Callable[[], Clock] | None = None, backend: str = "auto",
                           precision: str | None = None, ready: Any = None, record: Any = None) -> None:
    """Entry point of the inference process: build the camera with ``camera_factory(clock)`` (a
    picklable callable handed in by the caller: the Pi camera on a device, a virtual one in HIL), load
    the model, create the slot ``slot_name`` and run until SIGTERM. ``ready`` (an Event) is set once
    the slot exists. The process owns the slot: it unlinks it on exit. ``model_path`` may be a flash
    target directory: the model flashed there later takes over between frames (hot reload).
    ``record``: (directory, every, scale) to record the frames and estimates into
    (:mod:`edge.record.balancer`; the control process records the rest)."""
    import signal

    from edge.control.handoff import SlotWriter
    from edge.deploy.reload import open_model
    from edge.drivers.camera import Camera

    clock = clock_factory() if clock_factory is not None else MonotonicClock()
    model, reloader = open_model(model_path, backend=backend, precision=precision, clock=clock)
    camera = writer = recorder = None
    try:
        source = camera_factory(clock)
        camera = Camera(source, period_s=config.frame_period_s, clock=clock, threaded=_blocking_source(source))
        writer = SlotWriter(SLOT_FIELDS, name=slot_name, clock=clock, label="angle")
        role_camera, role_writer = camera, writer
        if record is not None:
            from edge.record import Recorder
            from edge.record.balancer import (
                INFERENCE_SUBDIR,
                RecordingCamera,
                RecordingSlotWriter,
                balancer_metadata,
            )

            directory, every, scale = record
            recorder = Recorder(os.path.join(directory, INFERENCE_SUBDIR), metadata=balancer_metadata(
                config, model, source="device inference process", record_every=every, record_scale=scale))
            role_camera = RecordingCamera(camera, recorder, clock, every=every, scale=scale)
            role_writer = RecordingSlotWriter(writer, recorder, clock)
        role = InferenceRole(role_camera, model, role_writer, clock=clock, reloader=reloader,
                             default_variance_rad2=config.kalman_r_camera_rad2)
        signal.signal(signal.SIGTERM, lambda *_: role.stop())
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops us with SIGTERM
        if ready is not None:
            ready.set()
        role.run()
    finally:
        for closer in (camera, writer, reloader, recorder):
            if closer is not None:
                closer.close()


def _blocking_source(source: Any) -> bool:
    """Hardware sources block in capture: give them a grabber thread. Clock-driven ones do not."""
    return type(source).__name__ in ("Picamera2Source", "OpenCVSource")


def _spawn_inference_process(config: BalancerConfig, model_path: str, camera_size_px: int, backend: str,
                             precision: str | None, record: Any = None) -> tuple[Any, str, Any]:
    """Start :func:`inference_process_main` on the Pi camera; returns the process, its slot's name and
    the event it sets once the slot exists."""
    import multiprocessing
    import secrets

    slot_name = f"edge_angle_{os.getpid()}_{secrets.token_hex(3)}"
    ctx = multiprocessing.get_context("spawn")
    ready = ctx.Event()
    camera = PiCameraFactory(camera_size_px, 1.0 / config.frame_period_s)
    proc = ctx.Process(target=inference_process_main, name="edge-inference",
                       args=(slot_name, model_path, config, camera),
                       kwargs={"backend": backend, "precision": precision, "ready": ready, "record": record},
                       daemon=True)
    proc.start()
    return proc, slot_name, ready


def run_device(config: BalancerConfig, *, bundle: str | os.PathLike | None = None, duration_s: float | None = None,
               camera_size_px: int = 128, backend: str = "auto", precision: str | None = None,
               progress: Callable[[str], None] | None = print,
               realtime: Any = None, control_phase_s: float | None = None, record: str | os.PathLike | None = None,
               record_every: int = 1, record_scale: int = 1) -> dict[str, Any]:
    """Run the balancer on the robot: the inference process on the real camera, the control loop here
    on the real pins (and I2C for ``imu``/``fusion``). Returns the loop statistics and counters.
    ``record``: a new directory to record the run into (:mod:`edge.record.balancer`; the inference
    process's frames and estimates in ``DIR/inference``), every ``record_every``-th frame's pixels
    downscaled by ``record_scale``."""
    from edge.control.handoff import SlotReader
    from edge.control.loop import FixedRateLoop

    clock = MonotonicClock()
    proc = reader = recorder = None
    devices = open_control_devices(config, clock=clock)
    try:
        control_devices = devices
        if record is not None:
            from edge.record import Recorder
            from edge.record.balancer import balancer_metadata, recording_devices

            recorder = Recorder(record, metadata=balancer_metadata(config, None, source="device control process"))
            control_devices = recording_devices(devices, recorder, clock)
        if config.estimator != "imu":
            model_path = str(bundle if bundle is not None else default_bundle_path(64))
            if not Path(model_path).exists():
                raise InitialisationError(f"no camera-angle bundle at {model_path}; pass --bundle PATH")
            proc, slot_name, ready = _spawn_inference_process(
                config, model_path, camera_size_px, backend, precision,
                record=None if record is None else (os.fspath(record), record_every, record_scale))
            if not ready.wait(60.0):
                raise InitialisationError("the inference process did not come up within 60 s (camera or model "
                                          "failed; see its error)")
            reader = SlotReader(slot_name, clock=clock, fields=SLOT_FIELDS)
        control = ControlRole(reader, control_devices, config, clock=clock)
        step = control.step
        if recorder is not None:
            from edge.record.balancer import balancer_recording_step

            step = balancer_recording_step(control, recorder, control_devices)
        loop = FixedRateLoop(config.control_period_s, step, clock=clock, safe_action=control.stop_motors,
                             realtime=realtime, name="balancer-control")
        if reader is not None and control_phase_s is not None:
            align_to_frames(reader, clock, config.frame_period_s, control_phase_s)
        stats = loop.run(duration_s=duration_s)
        if progress is not None:
            progress(str(stats))
        result = {"loop": stats, "failsafe": control.failsafe.counters(), "falls": control.fall_count,
                  "latency": latency_budget(control.telemetry)}
        if recorder is not None:
            recorder.message("/summary", clock.now(), {"loop": str(stats)})
            result["recording"] = recorder.stats()
        return result
    finally:
        devices.close()
        if reader is not None:
            reader.close()
        if proc is not None:
            proc.terminate()
            proc.join(5.0)
        if recorder is not None:
            recorder.close()
