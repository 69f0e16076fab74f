"""HIL rig for the balancer app: the WIP plant, its virtual devices, and the app's two roles.

:class:`BalancerRig` runs the closed loop in **lockstep**: one process, one
:class:`~hil_sim.clock.SimClock`, deterministic and faster than real time. The app's inference and
control roles are still separate objects that talk only through a real shared-memory
:class:`~edge.control.handoff.SlotWriter` / :class:`~edge.control.handoff.SlotReader`. At every instant
the clock fires its tickers in registration order:

1. the plant (:class:`~hil_sim.plants.wip_robot.WipRobot`, 1 kHz RK4);
2. the L298N bridge (the gpiozero mock pins → terminal voltages, coast as an open circuit);
3. the quadrature encoders (wheel angles → A/B edges that gpiozero's ``RotaryEncoder`` counts);
4. the virtual MPU-6050 and camera recording the plant's present (their own tickers);
5. the truth recorder (pitch every 1 ms, for the report);
6. the inference poller (1 kHz): publish a finished result that is due, then, when idle, take the
   newest frame and run the real model on it;
7. scheduled events (pushes, a killed inference role);

then the control loop's step, which :class:`~edge.control.loop.FixedRateLoop` runs at its deadline
after every ticker due by then has fired.

**Inference latency.** The model runs at once on this CPU, but its result is published only
``inference_latency_s`` of simulated time after the frame's exposure (``"frame"``: one frame period,
the default; ``"measured"``: the CPU time preprocess + inference just took here; or a number of
seconds). While a result is pending the role is busy and takes no new frame, as a single-threaded
inference process would: a latency above the frame period lowers the frame rate. So "one frame of
estimator delay" is exactly what the control role sees: every angle it reads is ≥ 10 ms old.

:func:`run_realtime` (a :class:`RealtimeSession`) runs the same roles as **two OS processes** paced by
the wall clock: this process holds the plant, the pins, the encoders and the control loop on a
:class:`~hil_sim.clock.RealTimeClock`; a spawned process runs
:func:`edge.apps.balancer.inference_process_main` (the device's own entry point) with a virtual camera
fed the plant's pose through a second shared-memory slot. Killing that process is then a real kill.

Not modelled here (see the plant's and devices' docstrings for theirs): camera exposure time and
rolling shutter, the camera's own latency before a frame is readable (0 in lockstep), the inference
process's scheduling jitter in lockstep, battery sag.

Example::

    rig = BalancerRig(BalancerConfig(estimator="camera"), bundle="models/camera_angle_64.edgebundle")
    run = rig.run(30.0)
    print(run.format_report()); run.plot("balancer.png")
"""

from __future__ import annotations

import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from edge.apps.balancer import (
    SLOT_FIELDS,
    STATE_CODES,
    BalancerConfig,
    ControlRole,
    InferenceRole,
    Telemetry,
    align_to_frames,
    camera_size_for,
    default_bundle_path,
    format_latency_table,
    inference_process_main,
    latency_budget,
    open_control_devices,
)
from edge.control.handoff import SlotReader, SlotWriter
from edge.control.loop import FixedRateLoop, LoopStats
from edge.errors import EdgeValueError, InitialisationError
from edge.lifecycle import close_quietly
from hil_sim.clock import RealTimeClock, SimClock
from hil_sim.faults import FaultSchedule
from hil_sim.plants.wip_robot import WipRobot, WipRobotParams

__all__ = ["Push", "BalancerRig", "BalancerRun", "RealtimeSession", "run_realtime", "motor_stop_time", "UNSEEN_SCENE",
           "PoseSlotCamera", "SharedClock"]

_PLANT_PERIOD_S = 0.001

#: The default room: the first scene seed the shipped CNN never saw in training, validation or test
#: (the export recipe records ``never_used_scene_seeds_from`` = 3 000 000 in the bundle).
UNSEEN_SCENE = 3_000_000


@dataclass(frozen=True)
class Push:
    """A disturbance at ``t_s``: an instant change of lean by ``angle_delta_rad`` and/or a horizontal
    impulse ``impulse_ns`` (N·s) at the centre of mass (see :meth:`WipRobot.push`)."""

    t_s: float
    angle_delta_rad: float | None = None
    impulse_ns: float | None = None


# --------------------------------------------------------------------------------------------------
# The plant side: robot, pins, bridge, encoders, IMU (shared by lockstep and real time)
# --------------------------------------------------------------------------------------------------


class _PlantSide:
    """The robot and every virtual device the control role touches, attached to ``clock``."""

    def __init__(self, config: BalancerConfig, clock: SimClock, *, theta0_rad: float, params: WipRobotParams | None,
                 faults: FaultSchedule, imu_noise: float, gyro_bias_rads: float, capacity_s: float):
        from hil_sim.devices.gpio import L298NBridge, QuadratureEncoder, mock_pin_factory
        from hil_sim.devices.i2c import VirtualMPU6050, VirtualSMBus

        self.clock = clock
        self.robot = WipRobot(params, theta0_rad=theta0_rad)
        self.robot.hold(True)                 # held still while the devices are set up, as by hand
        self.robot.attach(clock, _PLANT_PERIOD_S)
        pins = config.pins
        self.factory = mock_pin_factory(clock)
        self.bridge = L298NBridge(self.factory, {"left": pins.left_motor, "right": pins.right_motor},
                                  on_voltage=self.robot.set_wheel_voltage, supply_v=config.supply_v,
                                  drop_v=config.bridge_drop_v, with_coast=True)
        # The bridge reads the pins only when the ordered pin log says one changed: the same voltages
        # as reading them every tick (they change only when a driver writes a pin), for a tenth of the cost.
        self._pin_events_seen = -1
        clock.add_ticker(_PLANT_PERIOD_S, self._update_bridge)
        self.bus = None
        if config.estimator in ("imu", "fusion"):
            bias = np.array([0.0, gyro_bias_rads, 0.0])
            chip = VirtualMPU6050(self.robot.imu_truth, clock, noise=imu_noise, gyro_bias_rads=bias, faults=faults, name="imu")
            self.bus = VirtualSMBus({config.imu_address: chip})
        self.devices = open_control_devices(config, pin_factory=self.factory, bus=self.bus, clock=clock)
        # Encoders after the drivers: gpiozero's RotaryEncoder has set up its pins' pull-ups by now.
        self.encoders = [
            QuadratureEncoder(self.factory, *pins.left_encoder, lambda: self.robot.wheel_angle_rad("left"), ppr=config.encoder_ppr),
            QuadratureEncoder(self.factory, *pins.right_encoder, lambda: self.robot.wheel_angle_rad("right"), ppr=config.encoder_ppr),
        ]
        for enc in self.encoders:
            enc.attach(clock, _PLANT_PERIOD_S)
        n = int(capacity_s / _PLANT_PERIOD_S) + 16
        self.truth = np.full((n, 3), np.nan)    # t_s, θ rad, x m
        self.n_truth = 0
        clock.add_ticker(_PLANT_PERIOD_S, self._record_truth)

    def _update_bridge(self, t_s: float) -> None:
        n = len(self.factory.event_log.events)
        if n != self._pin_events_seen:
            self._pin_events_seen = n
            self.bridge.update(t_s)

    def _record_truth(self, t_s: float) -> None:
        if self.n_truth < len(self.truth):
            r = self.robot
            self.truth[self.n_truth] = (t_s, r.pitch_rad, r.state.x_m if self.n_truth % 10 == 0 else math.nan)
            self.n_truth += 1

    def truth_at(self, t_s: np.ndarray) -> np.ndarray:
        t = self.truth[: self.n_truth, 0]
        return np.interp(t_s, t, self.truth[: self.n_truth, 1], left=np.nan, right=np.nan)

    def release(self) -> None:
        """Put the robot down: the run starts."""
        self.robot.hold(False)

    def close(self) -> None:
        self.devices.close()


def _load_model(bundle: str | os.PathLike | None, backend: str, precision: str | None = None) -> Any:
    import edge.runtime

    path = Path(bundle) if bundle is not None else default_bundle_path(64)
    if not path.exists():
        raise InitialisationError(
            f"no camera-angle bundle at {path}; the camera estimator needs the shipped CNN "
            "(models/camera_angle_64.edgebundle) or --bundle PATH; --estimator imu runs without one"
        )
    return edge.runtime.load(path, backend=backend, precision=precision, num_threads=1)


class _OneShot:
    """A one-shot event on ``clock`` at ``t_s``: a ticker that removes itself, then runs ``action(t_s)``."""

    def __init__(self, clock: Any, t_s: float, action: Callable[[float], Any]):
        self.clock = clock
        self.action = action
        self.handle = clock.add_ticker(3600.0, self._fire, first_s=t_s)

    def _fire(self, t_s: float) -> None:
        self.clock.remove_ticker(self.handle)
        self.action(t_s)


class _RunWatch:
    """Runs after each control step of a rig: notes when the plant fell, stops the loop
    ``stop_after_fall_s`` later (None: never), and hands ``on_progress`` the line
    ``progress_line(t_rel_s, wall_s)`` every ``progress_every_s`` of clock time (None: never)."""

    def __init__(self, robot: WipRobot, loop: FixedRateLoop, t_start_s: float, *, stop_after_fall_s: float | None,
                 progress_every_s: float | None, progress_line: Callable[[float, float], str],
                 on_progress: Callable[[str], Any]):
        self.robot = robot
        self.loop = loop
        self.t_start_s = t_start_s
        self.stop_after_fall_s = stop_after_fall_s
        self.progress_every_s = progress_every_s
        self.progress_line = progress_line
        self.on_progress = on_progress
        self.fell_at_s = math.nan
        self.next_progress_s = t_start_s + (progress_every_s or math.inf)
        self.wall0_s = time.perf_counter()

    def after_step(self, now_s: float) -> None:
        if self.robot.fallen and not math.isfinite(self.fell_at_s):
            self.fell_at_s = now_s
        if (self.stop_after_fall_s is not None and math.isfinite(self.fell_at_s)
                and now_s - self.fell_at_s >= self.stop_after_fall_s):
            self.loop.request_stop("the robot fell")
        if now_s >= self.next_progress_s:
            self.next_progress_s += self.progress_every_s
            self.on_progress(self.progress_line(now_s - self.t_start_s, time.perf_counter() - self.wall0_s))

    def wall_s(self) -> float:
        """Wall-clock seconds since the watch was set up (just before the loop started)."""
        return time.perf_counter() - self.wall0_s


def _check_latency(inference_latency_s: float | str) -> float | str:
    if isinstance(inference_latency_s, str):
        if inference_latency_s not in ("frame", "measured"):
            raise EdgeValueError(
                f"inference_latency_s must be 'frame', 'measured' or seconds >= 0, got {inference_latency_s!r}")
    elif not (inference_latency_s >= 0 and math.isfinite(inference_latency_s)):
        raise EdgeValueError(f"inference_latency_s must be >= 0 s, got {inference_latency_s!r}")
    return inference_latency_s


# --------------------------------------------------------------------------------------------------
# Lockstep
# --------------------------------------------------------------------------------------------------


class BalancerRig:
    """The balancer app on the virtual robot, in lockstep (see the module docstring).

    ``config`` the app's :class:`~edge.apps.balancer.BalancerConfig`; ``bundle`` / ``backend`` the
    camera-angle model to load (or ``model``, an already loaded one); ``theta0_rad`` the lean at
    release; ``inference_latency_s`` ``"frame"``, ``"measured"`` or seconds; ``camera_size_px`` the
    rendered frame (default: the model's input size); ``camera_noise_std`` sensor noise (0..255 units);
    ``faults`` a :class:`~hil_sim.faults.FaultSchedule` (camera faults target ``"camera"``, IMU
    faults ``"imu"``); ``pushes`` :class:`Push` events; ``kill_inference_at_s`` stops the inference
    role for good at that time (as if its process died); ``stop_after_fall_s`` ends the run that long
    after the robot falls (None: run the full duration); ``photo`` (H×W×3 uint8 RGB, e.g. from
    :func:`export.photos.load`) puts a real photograph behind the robot instead of the procedural room
    (:func:`hil_sim.devices.camera.render_photo`). ``record``: a new directory to record the run
    into (:mod:`edge.record.balancer`: frames, estimates, IMU samples, cycles, and the plant's lean as
    the truth), every ``record_every``-th frame's pixels downscaled by ``record_scale``.
    """

    def __init__(
        self,
        config: BalancerConfig | None = None,
        *,
        bundle: str | os.PathLike | None = None,
        model: Any = None,
        backend: str = "auto",
        precision: str | None = None,
        theta0_rad: float = math.radians(2.0),
        inference_latency_s: float | str = "frame",
        camera_size_px: int | None = None,
        scene_seed: int = UNSEEN_SCENE,
        camera_noise_std: float = 2.0,
        camera_seed: int = 0,
        faults: FaultSchedule | None = None,
        pushes: Sequence[Push] = (),
        kill_inference_at_s: float | None = None,
        imu_noise: float = 1.0,
        gyro_bias_rads: float = 0.01,
        robot_params: WipRobotParams | None = None,
        max_duration_s: float = 600.0,
        stop_after_fall_s: float | None = 1.0,
        record: str | os.PathLike | None = None,
        record_every: int = 1,
        record_scale: int = 1,
        photo: Any = None,
    ):
        self.config = config if config is not None else BalancerConfig()
        self.photo = photo  # H×W×3 uint8 RGB: the camera sees this photograph instead of a procedural room
        cfg = self.config
        self.inference_latency = _check_latency(inference_latency_s)
        self.faults = faults if faults is not None else FaultSchedule()
        self.pushes = tuple(sorted(pushes, key=lambda p: p.t_s))
        self.kill_inference_at_s = kill_inference_at_s
        self.stop_after_fall_s = stop_after_fall_s
        self.max_duration_s = float(max_duration_s)
        self.clock = SimClock()
        self.plant: _PlantSide | None = None
        self.model = None
        self.reloader = None  # a ModelReloader when ``bundle`` is a flash target directory
        self.camera = None
        self.writer = self.reader = None
        self.inference: InferenceRole | None = None
        self._pending = None
        self._pending_due_s = math.inf
        self.inference_alive = False
        self.inference_killed_at_s = math.nan
        self.estimates: list[tuple[float, float, str, float]] = []   # capture_t_s, angle_rad, status, compute_s
        self.recorder = self.recorded_devices = None
        self._record = (record, record_every, record_scale)
        try:
            self.plant = _PlantSide(cfg, self.clock, theta0_rad=theta0_rad, params=robot_params, faults=self.faults,
                                    imu_noise=imu_noise, gyro_bias_rads=gyro_bias_rads, capacity_s=max_duration_s + 1.0)
            if cfg.estimator in ("camera", "fusion"):
                self._build_inference(bundle, model, backend, precision, camera_size_px, scene_seed, camera_noise_std,
                                      camera_seed)
            devices = self.plant.devices
            if record is not None:
                from edge.record.balancer import recording_devices

                self._start_recording()
                devices = self.recorded_devices = recording_devices(devices, self.recorder, self.clock)
            self.telemetry = Telemetry(cycles=int(max_duration_s / cfg.control_period_s) + 16,
                                       frames=int(max_duration_s / cfg.frame_period_s) + 16)
            self.control = ControlRole(self.reader, devices, cfg, clock=self.clock, telemetry=self.telemetry)
            if self.plant.devices.imu is not None:
                self.plant.devices.imu.calibrate_gyro(n_samples=100)   # held still: the bias comes out
            self._schedule_events()
        except BaseException:
            self.close()
            raise

    def _schedule_events(self) -> None:
        """The pushes and the inference kill, as one-shot events on the simulated clock."""
        for push in self.pushes:
            self.at(push.t_s, lambda _t, p=push: self.plant.robot.push(impulse_ns=p.impulse_ns,
                                                                       angle_delta_rad=p.angle_delta_rad))
        if self.kill_inference_at_s is not None:
            self.at(self.kill_inference_at_s, lambda _t: self._kill_inference())

    def _build_inference(self, bundle, model, backend, precision, camera_size_px, scene_seed, noise_std, seed) -> None:
        from edge.drivers.camera import Camera
        from hil_sim.devices.camera import VirtualCamera

        cfg = self.config
        if model is None and bundle is not None and os.path.isdir(bundle):
            # A flash target: the device's hot-reload path, on the simulated clock.
            from edge.deploy.reload import ModelReloader

            self.reloader = ModelReloader(bundle, backend=backend, precision=precision, num_threads=1, clock=self.clock)
            model = self.reloader.model
        self.model = model if model is not None else _load_model(bundle, backend, precision)
        size = camera_size_px if camera_size_px is not None else camera_size_for(self.model)
        vcam = VirtualCamera(self.plant.robot.pose, self.clock, size=size, fps=1.0 / cfg.frame_period_s,
                             scene_seed=scene_seed, noise_std=noise_std, seed=seed, faults=self.faults, name="camera",
                             photo=self.photo)
        self.camera = Camera(vcam, period_s=cfg.frame_period_s, clock=self.clock)
        self.writer = SlotWriter(SLOT_FIELDS, clock=self.clock, label="angle")
        self.reader = SlotReader(self.writer.name, clock=self.clock, fields=SLOT_FIELDS)
        camera, writer = self.camera, self.writer
        if self._record[0] is not None:
            from edge.record.balancer import RecordingCamera, RecordingSlotWriter

            self._start_recording()
            camera = RecordingCamera(camera, self.recorder, self.clock, every=self._record[1], scale=self._record[2])
            writer = RecordingSlotWriter(writer, self.recorder, self.clock)
        self.inference = InferenceRole(camera, self.model, writer, clock=self.clock, reloader=self.reloader,
                                       default_variance_rad2=cfg.kalman_r_camera_rad2)
        self.inference_alive = True
        self.clock.add_ticker(_PLANT_PERIOD_S, self._inference_tick)

    def _start_recording(self) -> None:
        """The run's Recorder (once; after the model is loaded: the metadata names it)."""
        if self.recorder is not None:
            return
        from edge.record import Recorder
        from edge.record.balancer import balancer_metadata

        directory, every, scale = self._record
        self.recorder = Recorder(directory, metadata=balancer_metadata(
            self.config, self.model, source="hil_sim BalancerRig (lockstep)", record_every=every, record_scale=scale))

    def at(self, t_s: float, action: Callable[[float], Any]) -> None:
        """A one-shot event at simulated time ``t_s`` (a ticker removed after it fires): ``action(t_s)``
        runs with the simulated clock standing still (e.g. a flash, a fault, a push)."""
        _OneShot(self.clock, t_s, action)

    def _kill_inference(self) -> None:
        self.inference_alive = False
        self.inference_killed_at_s = self.clock.now()
        self._pending = None

    def _latency_for(self, estimate) -> float:
        if self.inference_latency == "frame":
            return self.config.frame_period_s
        if self.inference_latency == "measured":
            return estimate.compute_s
        return float(self.inference_latency)

    def _inference_tick(self, t_s: float) -> None:
        if not self.inference_alive:
            return
        if self._pending is not None and t_s >= self._pending_due_s - 1e-9:
            self.inference.publish(self._pending)
            self._pending = None
        if self._pending is None:
            estimate = self.inference.poll()
            if estimate is not None:
                self.estimates.append((estimate.capture_t_s, estimate.angle_rad, estimate.status, estimate.compute_s))
                due = estimate.capture_t_s + self._latency_for(estimate)
                if due <= t_s + 1e-9:
                    self.inference.publish(estimate)
                else:
                    self._pending, self._pending_due_s = estimate, due

    # -- running ------------------------------------------------------------------------------------
    def run(self, duration_s: float, *, progress_every_s: float | None = None,
            on_progress: Callable[[str], Any] = print) -> "BalancerRun":
        """Release the robot and run the closed loop for ``duration_s`` of simulated time."""
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise EdgeValueError(f"duration_s: expected a finite number of simulated seconds > 0, got {duration_s}")
        if duration_s > self.max_duration_s:
            raise EdgeValueError(
                f"duration_s {duration_s:g} s is longer than this rig's recording buffers hold: it was built with "
                f"max_duration_s={self.max_duration_s:g} s (telemetry and plant records are preallocated for it); "
                "build the rig with a larger max_duration_s")
        cfg = self.config
        t_start = self.clock.now()
        self.plant.release()
        loop = FixedRateLoop(cfg.control_period_s, clock=self.clock, safe_action=self.control.stop_motors,
                             name="balancer-control")
        watch = _RunWatch(self.plant.robot, loop, t_start, stop_after_fall_s=self.stop_after_fall_s,
                          progress_every_s=progress_every_s, progress_line=self._progress_line, on_progress=on_progress)

        control_step = self.control.step
        if self.recorder is not None:
            from edge.record.balancer import TRUTH_TOPIC, balancer_recording_step

            recorded_step = balancer_recording_step(self.control, self.recorder, self.recorded_devices)
            robot, recorder = self.plant.robot, self.recorder

            def control_step(tick) -> None:
                recorder.message(TRUTH_TOPIC, self.clock.now(), {"pitch_rad": robot.pitch_rad})
                recorded_step(tick)

        def step(tick) -> None:
            control_step(tick)
            watch.after_step(tick.start_s)

        stats = loop.run(step, duration_s=duration_s)
        if self.recorder is not None:
            self.recorder.message("/summary", self.clock.now(), {"loop": str(stats)})
        return BalancerRun(self, stats, t_start, duration_s, watch.wall_s(), mode="lockstep")

    def _progress_line(self, t_rel: float, wall_s: float) -> str:
        c = self.control
        true_deg = math.degrees(self.plant.robot.pitch_rad)
        est_deg = math.degrees(c.angle_rad) if math.isfinite(c.angle_rad) else math.nan
        tel = self.telemetry
        recent = (tel.cycles("read_cpu_s") + tel.cycles("control_cpu_s") + tel.cycles("pwm_cpu_s"))[-100:]
        exec_us = 1e6 * float(np.median(recent)) if recent.size else math.nan
        return (f"t {t_rel:6.1f} s  true {true_deg:+6.2f}°  est {est_deg:+6.2f}°  cmd {c.command:+.2f}  "
                f"state {c.state:<7}  frames {self.inference.published if self.inference else 0:5d}  "
                f"control step {exec_us:4.0f} µs  {t_rel / max(wall_s, 1e-9):4.1f}× real time")

    def close(self) -> None:
        """Release every resource (motors coast, slot unlinked, the recording finished). Safe to call twice."""
        close_quietly(getattr(self, "camera", None), getattr(self, "reader", None), getattr(self, "writer", None),
                      getattr(self, "reloader", None))
        self.camera = self.reader = self.writer = self.reloader = None
        if getattr(self, "plant", None) is not None:
            self.plant.close()
        recorder, self.recorder = getattr(self, "recorder", None), None
        if recorder is not None:
            recorder.close()   # last: it raises if the writer failed, after everything else is released

    def __enter__(self) -> "BalancerRig":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------------


def motor_stop_time(events: Sequence[Any], pins: Sequence[Any], after_s: float) -> float:
    """The first time at or after ``after_s`` from which, on the ordered pin log ``events``, every
    motor (``pins``: (IN1, IN2, ENA) per motor) is off (ENA 0: coast, or IN1 = IN2: brake) and stays
    off to the end of the log; NaN if that never happens."""
    names = [tuple(f"GPIO{p}" for p in m) for m in pins]
    level: dict[str, float] = {}
    off_since = math.nan
    for e in events:
        level[e.pin] = e.state
        off = all(level.get(ena, 0.0) <= 0.0 or (level.get(in1, 0.0) > 0) == (level.get(in2, 0.0) > 0)
                  for in1, in2, ena in names)
        if off and not math.isfinite(off_since) and e.t_s >= after_s - 1e-12:
            off_since = e.t_s
        elif not off:
            off_since = math.nan
    if not math.isfinite(off_since):
        # already off before after_s and never driven again
        off_now = all(level.get(ena, 0.0) <= 0.0 or (level.get(in1, 0.0) > 0) == (level.get(in2, 0.0) > 0)
                      for in1, in2, ena in names)
        last_drive = max((e.t_s for e in events), default=-math.inf)
        return after_s if off_now and last_drive <= after_s else math.nan
    return off_since


@dataclass
class BalancerRun:
    """One run's record and its report. ``t`` arrays are relative to the release."""

    rig: Any
    loop: LoopStats
    t_start_s: float
    duration_s: float
    wall_s: float
    mode: str
    extra: dict[str, Any] = field(default_factory=dict)
    #: Real-time runs: the ordered motor pin log (a lockstep rig has it live, ``rig.plant.factory.event_log``).
    pin_events: list[Any] | None = None
    #: Real-time runs: the capture stamp (clock seconds) of the last estimate the slot held at the end.
    last_stamp_s: float = math.nan

    # -- the series ---------------------------------------------------------------------------------
    @property
    def telemetry(self) -> Telemetry:
        return self.rig.telemetry

    def series(self) -> dict[str, np.ndarray]:
        tel = self.telemetry
        t = tel.cycles("t_s")
        return {
            "t_s": t - self.t_start_s,
            "true_rad": self.rig.plant.truth_at(t),
            "est_rad": tel.cycles("angle_rad"),
            "command": tel.cycles("command"),
            "volts": tel.cycles("volts"),
            "state": tel.cycles("state"),
            "age_s": tel.cycles("age_s"),
        }

    @property
    def fell_at_s(self) -> float:
        """Release-relative time the plant passed its fall limit (NaN: it did not)."""
        truth = self.rig.plant.truth[: self.rig.plant.n_truth]
        fallen = np.abs(truth[:, 1]) > self.rig.plant.robot.params.fall_limit_rad
        return float(truth[np.argmax(fallen), 0] - self.t_start_s) if fallen.any() else math.nan

    def metrics(self) -> dict[str, Any]:
        s = self.series()
        t = s["t_s"]
        fell = self.fell_at_s
        balanced = self.duration_s if not math.isfinite(fell) else fell
        up = np.isfinite(s["true_rad"]) & (t <= balanced)
        true = s["true_rad"][up]
        used = np.isfinite(s["est_rad"]) & up & (s["state"] == STATE_CODES["ok"])
        tel = self.telemetry
        cap = tel.frames("capture_t_s")
        est = tel.frames("angle_rad")
        truth_cap = self.rig.plant.truth_at(cap)
        ok = np.isfinite(est) & np.isfinite(truth_cap) & (cap - self.t_start_s <= balanced)
        err_frame = np.abs(est[ok] - truth_cap[ok])
        err_used = np.abs(s["est_rad"][used] - s["true_rad"][used])
        plant = self.rig.plant
        x = plant.truth[: plant.n_truth, 2]
        fs = self.rig.control.failsafe
        cpu = tel.cycles("read_cpu_s") + tel.cycles("control_cpu_s") + tel.cycles("pwm_cpu_s")
        cpu = cpu[np.isfinite(cpu)]
        return {
            "mode": self.mode,
            "estimator": self.rig.config.estimator,
            "duration_s": self.duration_s,
            "wall_s": self.wall_s,
            "balanced_s": float(balanced),
            "fell": bool(math.isfinite(fell)),
            "rms_tilt_deg": float(np.degrees(np.sqrt(np.mean(true**2)))) if true.size else math.nan,
            "max_tilt_deg": float(np.degrees(np.max(np.abs(true)))) if true.size else math.nan,
            "estimator_mae_deg": float(np.degrees(err_frame.mean())) if err_frame.size else math.nan,
            "estimator_frames": int(err_frame.size),
            "control_error_mae_deg": float(np.degrees(err_used.mean())) if err_used.size else math.nan,
            "max_travel_m": float(np.nanmax(np.abs(x))) if np.isfinite(x).any() else math.nan,
            "loop": {"cycles": self.loop.cycles, "overruns": self.loop.overruns, "missed": self.loop.missed_cycles,
                     "step_cpu_p50_us": 1e6 * float(np.percentile(cpu, 50)) if cpu.size else math.nan,
                     "step_cpu_p99_us": 1e6 * float(np.percentile(cpu, 99)) if cpu.size else math.nan,
                     "period_error_p99_us": 1e6 * self.loop.period_error_p99_s,
                     "stop_reason": self.loop.stop_reason},
            "failsafe": fs.counters(),
            "falls_detected": self.rig.control.fall_count,
            "estimator_modes": getattr(self.rig.control.estimator, "counters", dict)(),
            "latency": latency_budget(tel),
            **self.extra,
        }

    def format_report(self) -> str:
        m = self.metrics()
        rig = self.rig
        est = m["estimator"]
        model = getattr(rig, "model", None)
        sel = getattr(model, "selection", None)
        what = est + (f" ({sel.backend} {sel.precision or ''} {Path(model.source).name})" if sel is not None else "")
        speed = m["duration_s"] / m["wall_s"] if m["wall_s"] > 0 else math.nan
        lines = [
            f"balancer, {self.mode}, estimator {what}",
            f"  simulated {m['duration_s']:.1f} s in {m['wall_s']:.1f} s of wall time ({speed:.1f}× real time)",
            f"  time balanced      {m['balanced_s']:.2f} s of {m['duration_s']:.2f} s" + ("  (FELL)" if m["fell"] else "  (did not fall)"),
            f"  RMS tilt           {m['rms_tilt_deg']:.2f}°  (max {m['max_tilt_deg']:.2f}°)",
        ]
        if est != "imu":
            lines.append(f"  estimator MAE      {m['estimator_mae_deg']:.2f}° per frame against the truth at capture "
                         f"({m['estimator_frames']} frames)")
        lines += [
            f"  control-time error {m['control_error_mae_deg']:.2f}° MAE of the angle the controller used against the truth "
            "then (delay included)",
            f"  travel             max {m['max_travel_m']:.3f} m from the start",
            f"  control loop       {m['loop']['cycles']} cycles at {1 / rig.config.control_period_s:.0f} Hz, overruns "
            f"{m['loop']['overruns']}; control step wall-clock exec p50 {m['loop']['step_cpu_p50_us']:.0f} µs p99 "
            f"{m['loop']['step_cpu_p99_us']:.0f} µs"
            + (f"; period error p99 {m['loop']['period_error_p99_us']:.0f} µs" if self.mode != "lockstep" else ""),
            "  failsafe           " + ", ".join(f"{k} {v}" for k, v in m["failsafe"].items()) + f"; falls detected {m['falls_detected']}"
            + (f" ({rig.control.fall_reason})" if rig.control.fall_reason else ""),
        ]
        if m["estimator_modes"]:
            lines.append("  estimator modes    " + ", ".join(f"{k} {v}" for k, v in m["estimator_modes"].items())
                         + f"; now {rig.control.estimator.mode}")
        if est != "imu":
            note = "simulated clock (lockstep): modelled, not measured" if self.mode == "lockstep" else "wall clock"
            lines += ["", "latency budget (per frame the controller used)",
                      format_latency_table(m["latency"], rig.config.control_period_s, clock_note=note)]
        return "\n".join(lines)

    def plot(self, path: str | os.PathLike) -> Path:
        """True vs estimated angle and the motor command over time, as a PNG (matplotlib, Agg)."""
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError as exc:
            from edge.errors import missing_extra

            raise missing_extra("matplotlib", "plot", exc) from exc
        s = self.series()
        t = s["t_s"]
        m = self.metrics()
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 2]})
        ax1.plot(t, np.degrees(s["true_rad"]), color="black", lw=1.2, label="true lean (plant)")
        ax1.plot(t, np.degrees(s["est_rad"]), color="tab:orange", lw=0.8, alpha=0.85,
                 label=f"estimate the controller used ({m['estimator']})")
        lost = s["state"] != STATE_CODES["ok"]
        if lost.any():
            ax1.fill_between(t, 0, 1, where=lost, transform=ax1.get_xaxis_transform(), color="tab:red", alpha=0.12,
                             label="motors off (failsafe / fallen / waiting)")
        for p in getattr(self.rig, "pushes", ()):
            ax1.axvline(p.t_s, color="tab:blue", ls="--", lw=0.8)
        lim = max(3.0, min(50.0, 1.2 * np.nanmax(np.abs(np.degrees(s["true_rad"]))) if np.isfinite(s["true_rad"]).any() else 3.0))
        ax1.set_ylim(-lim, lim)
        ax1.set_ylabel("lean angle (°)")
        ax1.grid(alpha=0.3)
        ax1.legend(loc="upper right", fontsize=8)
        title = (f"balancer ({self.mode}, {m['estimator']}): balanced {m['balanced_s']:.1f} of {m['duration_s']:.1f} s, "
                 f"RMS tilt {m['rms_tilt_deg']:.2f}°")
        if m["estimator"] != "imu":
            title += f", estimator MAE {m['estimator_mae_deg']:.2f}°"
        ax1.set_title(title, fontsize=10)
        ax2.plot(t, s["command"], color="tab:green", lw=0.8, label="L298N command (−1..1)")
        ax2.set_ylabel("motor command")
        ax2.set_xlabel("time since release (s)")
        ax2.set_ylim(-1.05, 1.05)
        ax2.grid(alpha=0.3)
        ax2b = ax2.twinx()
        ax2b.plot(t, s["volts"], color="tab:purple", lw=0.6, alpha=0.6, label="requested voltage")
        ax2b.set_ylabel("requested voltage (V)")
        span = self.rig.config.span_v
        ax2b.set_ylim(-1.05 * span, 1.05 * span)
        ax2.legend(loc="upper left", fontsize=8)
        ax2b.legend(loc="upper right", fontsize=8)
        fig.tight_layout()
        out = Path(path)
        fig.savefig(out, dpi=110)
        plt.close(fig)
        return out


# --------------------------------------------------------------------------------------------------
# Real time: two OS processes
# --------------------------------------------------------------------------------------------------

POSE_FIELDS = ("angle_rad",)


@dataclass(frozen=True)
class SharedClock:
    """Picklable: a :class:`~hil_sim.clock.RealTimeClock` on the parent's time axis (same epoch)."""

    epoch_s: float

    def __call__(self) -> RealTimeClock:
        return RealTimeClock(epoch_s=self.epoch_s, spin_s=0.0)


@dataclass(frozen=True)
class PoseSlotCamera:
    """Picklable camera factory for the inference process: a :class:`~hil_sim.devices.VirtualCamera`
    whose pose is the plant's lean read from the shared-memory slot ``pose_slot`` (written by the
    plant process every millisecond; the camera reads it when a frame is taken, ≤ 1 poll late)."""

    pose_slot: str
    size_px: int
    fps: float
    scene_seed: int = 0
    noise_std: float = 2.0
    seed: int = 0

    def __call__(self, clock: Any) -> Any:
        from hil_sim.devices.camera import VirtualCamera

        reader = SlotReader(self.pose_slot, clock=clock, fields=POSE_FIELDS)
        return VirtualCamera(lambda _t: reader.read().values[0], clock, size=self.size_px, fps=self.fps,
                             scene_seed=self.scene_seed, noise_std=self.noise_std, seed=self.seed, record_pose=False)


def _reclaim_slot(name: str) -> None:
    """Unlink the slot of an inference process that was killed (it could not unlink it itself) and
    tell the resource tracker it shares with us, so it does not warn about a leak at exit."""
    from multiprocessing import resource_tracker

    from edge.control.handoff import sweep_stale_segments

    if name in sweep_stale_segments():
        try:
            resource_tracker.unregister("/" + name, "shared_memory")
        except Exception:
            pass


@dataclass
class _RealtimeRig:
    """What :class:`BalancerRun` reads from a real-time run (the same attributes as a lockstep rig)."""

    config: BalancerConfig
    plant: _PlantSide
    control: ControlRole
    telemetry: Telemetry
    model_path: Path
    pushes: tuple[Push, ...]
    model: Any = None


@dataclass
class RealtimeSession:
    """The balancer as on the robot: the inference role in its own OS process, the control role here,
    both on the wall clock (one shared time axis). Build it with the run's options, then :meth:`run`
    once; it releases everything it opened before returning (or raising).

    ``kill_inference_at_s`` (release-relative) sends the inference process SIGKILL. The returned run's
    ``extra`` holds the kill time (release-relative), the clock's worst lateness and the inference
    process's exit code; ``run.pin_events`` is the ordered motor pin log and ``run.last_stamp_s`` the
    capture stamp of the last estimate the slot held (clock seconds). ``control_phase_s``: start the
    control loop that long after a camera exposure (:func:`edge.apps.balancer.align_to_frames`); None
    leaves the phase to chance, as a plain start does. ``startup_timeout_s``: how long the inference
    process may take to publish its first estimate.
    """

    config: BalancerConfig = field(default_factory=BalancerConfig)
    bundle: str | os.PathLike | None = None
    backend: str = "auto"
    precision: str | None = None
    duration_s: float = 5.0
    theta0_rad: float = math.radians(1.0)
    camera_size_px: int = 128
    scene_seed: int = UNSEEN_SCENE
    camera_noise_std: float = 2.0
    pushes: Sequence[Push] = ()
    kill_inference_at_s: float | None = None
    progress_every_s: float | None = None
    on_progress: Callable[[str], Any] = print
    startup_timeout_s: float = 90.0
    stop_after_fall_s: float | None = 1.0
    control_phase_s: float | None = None
    # -- what a run holds (set by run(), released by close()) -----------------------------------
    clock: RealTimeClock | None = field(default=None, init=False)
    pose: SlotWriter | None = field(default=None, init=False)         # the plant's lean, for the camera
    slot_name: str = field(default="", init=False)                     # the inference process's slot
    proc: Any = field(default=None, init=False)                        # the inference process
    reader: SlotReader | None = field(default=None, init=False)
    plant: _PlantSide | None = field(default=None, init=False)
    rig: _RealtimeRig | None = field(default=None, init=False)
    t_start_s: float = field(default=math.nan, init=False)            # release time (clock seconds)
    killed_at_s: float = field(default=math.nan, init=False)          # when SIGKILL was sent (clock seconds)
    result: BalancerRun | None = field(default=None, init=False)

    def run(self) -> BalancerRun:
        """Start the inference process, build the plant and the control role, run, release everything."""
        model_path = self._model_path()
        try:
            self._start_inference(model_path)
            self._build_control(model_path)
            self._schedule_events()
            return self._run_loop()
        finally:
            self.close()

    def _model_path(self) -> Path:
        if self.config.estimator == "imu":
            raise EdgeValueError("the real-time two-process mode runs the camera pipeline; use estimator 'camera' "
                                 "or 'fusion'")
        model_path = Path(self.bundle) if self.bundle is not None else default_bundle_path(64)
        if not model_path.exists():
            raise InitialisationError(f"no camera-angle bundle at {model_path}; pass bundle=PATH")
        return model_path

    def _start_inference(self, model_path: Path) -> None:
        """Spawn the device's inference entry point on a camera fed the plant's pose; wait for its
        first estimate (the camera and the model work)."""
        import multiprocessing
        import secrets

        cfg = self.config
        epoch = time.monotonic()
        self.clock = RealTimeClock(epoch_s=epoch, spin_s=0.0)
        self.pose = SlotWriter(POSE_FIELDS, clock=self.clock, label="pose")
        self.slot_name = f"edge_angle_{os.getpid()}_{secrets.token_hex(3)}"
        self.pose.write_values((self.theta0_rad,))               # what the camera sees until the plant runs
        ctx = multiprocessing.get_context("spawn")
        ready = ctx.Event()
        camera = PoseSlotCamera(self.pose.name, self.camera_size_px, 1.0 / cfg.frame_period_s, self.scene_seed,
                                self.camera_noise_std)
        self.proc = ctx.Process(target=inference_process_main, name="edge-inference",
                                args=(self.slot_name, str(model_path), cfg, camera),
                                kwargs={"clock_factory": SharedClock(epoch), "backend": self.backend,
                                        "precision": self.precision, "ready": ready}, daemon=True)
        self.proc.start()
        deadline = time.monotonic() + self.startup_timeout_s
        while not ready.wait(0.05):
            if not self.proc.is_alive() or time.monotonic() > deadline:
                raise InitialisationError(f"the inference process did not start (exit code {self.proc.exitcode}); "
                                          "see its error above")
        self.reader = SlotReader(self.slot_name, clock=self.clock, fields=SLOT_FIELDS)
        while self.reader.read().seq == 0:
            if not self.proc.is_alive() or time.monotonic() > deadline:
                raise InitialisationError(f"the inference process published nothing (exit code {self.proc.exitcode})")
            time.sleep(0.01)

    def _build_control(self, model_path: Path) -> None:
        # The plant and its devices join the clock only now, so no backlog of ticks piles up while the
        # inference process starts (it imports OpenCV and the interpreter and loads the model).
        cfg, clock = self.config, self.clock
        plant = self.plant = _PlantSide(cfg, clock, theta0_rad=self.theta0_rad, params=None, faults=FaultSchedule(),
                                        imu_noise=1.0, gyro_bias_rads=0.0, capacity_s=self.duration_s + 5.0)
        telemetry = Telemetry(cycles=int(self.duration_s / cfg.control_period_s) + 64,
                              frames=int(self.duration_s / cfg.frame_period_s) + 64)
        control = ControlRole(self.reader, plant.devices, cfg, clock=clock, telemetry=telemetry)
        pose = self.pose
        clock.add_ticker(_PLANT_PERIOD_S, lambda _t: pose.write_values((plant.robot.pitch_rad,)))
        self.rig = _RealtimeRig(cfg, plant, control, telemetry, model_path, tuple(self.pushes))

    def _schedule_events(self) -> None:
        """Phase-lock if asked, take the release time, and schedule the pushes and the kill from it."""
        if self.control_phase_s is not None:
            align_to_frames(self.reader, self.clock, self.config.frame_period_s, self.control_phase_s)
        self.t_start_s = self.clock.now()
        robot = self.plant.robot
        for p in self.pushes:
            _OneShot(self.clock, self.t_start_s + p.t_s,
                     lambda _t, p=p: robot.push(impulse_ns=p.impulse_ns, angle_delta_rad=p.angle_delta_rad))
        if self.kill_inference_at_s is not None:
            _OneShot(self.clock, self.t_start_s + self.kill_inference_at_s, self._kill_inference)

    def _kill_inference(self, _t_s: float) -> None:
        self.killed_at_s = self.clock.now()
        os.kill(self.proc.pid, signal.SIGKILL)

    def _run_loop(self) -> BalancerRun:
        cfg, clock, plant, control = self.config, self.clock, self.plant, self.rig.control
        plant.release()
        loop = FixedRateLoop(cfg.control_period_s, clock=clock, safe_action=control.stop_motors, name="balancer-control")
        watch = _RunWatch(plant.robot, loop, self.t_start_s, stop_after_fall_s=self.stop_after_fall_s,
                          progress_every_s=self.progress_every_s, progress_line=self._progress_line,
                          on_progress=self.on_progress)

        def step(tick) -> None:
            control.step(tick)
            watch.after_step(tick.start_s)

        stats = loop.run(step, duration_s=self.duration_s)
        wall = watch.wall_s()
        killed = self.killed_at_s - self.t_start_s if math.isfinite(self.killed_at_s) else math.nan
        extra: dict[str, Any] = {"inference_killed_at_s": killed, "clock_lag_s": clock.lag_s}
        self.result = BalancerRun(self.rig, stats, self.t_start_s, self.duration_s, wall,
                                  mode="real time, two processes", extra=extra,
                                  pin_events=list(plant.factory.event_log.events),
                                  last_stamp_s=self.reader.read().stamp_s)
        return self.result

    def _progress_line(self, t_rel_s: float, _wall_s: float) -> str:
        robot, control = self.plant.robot, self.rig.control
        return (f"t {t_rel_s:6.1f} s  true {math.degrees(robot.pitch_rad):+6.2f}°  "
                f"est {math.degrees(control.angle_rad):+6.2f}°  cmd {control.command:+.2f}  state {control.state}")

    def close(self) -> None:
        """Stop the inference process (reclaiming its slot if it was killed), release the plant's
        devices and the pose slot. Records the process's exit code in the run's ``extra``."""
        if self.reader is not None:
            self.reader.close()
            self.reader = None
        proc, self.proc = self.proc, None
        if proc is not None and proc.pid is not None:
            if proc.is_alive():
                proc.terminate()
            proc.join(10.0)
            if proc.exitcode not in (0, None):
                _reclaim_slot(self.slot_name)
            if self.result is not None:
                self.result.extra["inference_exit_code"] = proc.exitcode
        plant, self.plant = self.plant, None
        if plant is not None:
            plant.close()
        pose, self.pose = self.pose, None
        if pose is not None:
            pose.close()


def run_realtime(config: BalancerConfig | None = None, **options: Any) -> BalancerRun:
    """Run one :class:`RealtimeSession` (``options``: its fields, e.g. ``bundle``, ``duration_s``,
    ``kill_inference_at_s``, ``on_progress``) and return its :class:`BalancerRun`."""
    return RealtimeSession(config if config is not None else BalancerConfig(), **options).run()
