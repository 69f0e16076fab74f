"""The camera-balanced two-wheeled robot: an inference role and a control role joined by one slot.

Two roles, each an object that is handed its devices (they never open hardware themselves):

* :class:`InferenceRole` — camera → :class:`~edge.drivers.camera.Preprocessor` → model → the lean
  angle, written into a shared-memory :class:`~edge.control.handoff.SlotWriter` stamped with the
  frame's *capture* time (so a reader's ``age_s`` is the age of the measurement, inference included).
  A new frame the camera marks frozen (identical pixels), black or corrupt is published as a NaN
  angle (the control role's failsafe then trips on "non-finite" in its next cycle); no new frame means
  no write (it trips on "stale").
* :class:`ControlRole` — the 100 Hz step of a :class:`~edge.control.loop.FixedRateLoop`: read the
  slot and the wheel encoders, estimate (``camera``: the slot's angle; ``imu``: a complementary filter
  on the MPU-6050; ``fusion``: a Kalman filter that integrates the gyro and fuses the delayed camera
  angle at its capture time), run the cascade (speed loop → lean-angle setpoint → angle loop → motor
  voltage, :class:`BalanceController`), turn volts into L298N commands with break-away compensation
  in the driver's deadband, and drive both wheels.

Failsafe (:class:`~edge.control.failsafe.Failsafe` plus a fall latch): an estimate older than
``max_estimate_age_s``, a non-finite one, or none yet → motors off in that same cycle, so within one
control period of the age crossing the limit; fresh data resumes control with the PIDs reset. A
lean estimate beyond ``tilt_limit_rad`` (20°) means the robot fell: motors off and *latched*, whatever
the estimate does next, until :meth:`ControlRole.rearm` (an explicit reset). So does an estimate lost
for longer than ``max_blind_s`` (0.3 s): unpowered for that long the robot cannot be assumed upright,
and a CNN looking at the floor need not read beyond the tilt limit (it was trained on leans within
±30°). "Off" is ``safe_stop``: ``"brake"`` (default: ENA high, IN1 = IN2 = low, terminals shorted, so
the wheels resist turning and a falling robot does not roll away) or ``"coast"`` (ENA low, open
circuit). Closing always coasts.

Default estimate age limit: 35 ms = the 10 ms control period + one 10 ms frame of inference latency
+ 15 ms of slack; a model slower than one frame needs it raised (``--max-age-ms``).

Two ways to run it: on a device, :func:`run_device` starts the inference role in its own process
(:func:`inference_process_main`) and runs the control role in this one, both on the monotonic clock;
in HIL, ``hil_sim.rigs.balancer`` hands the same roles virtual devices (lockstep on a simulated clock,
or two OS processes in real time). ``edge run balancer`` is the command for both.

Wiring (Pi): left L298N channel IN1/IN2/ENA → GPIO 5/6/12, right → GPIO 20/21/13 (ENA on the hardware
PWM pins, jumpers removed); encoders A/B → GPIO 17/27 (left) and 22/23 (right); MPU-6050 on I2C bus 1
at 0x68 (``fusion``/``imu`` only), x forward, z up along the body; the camera looks along the axle.

Example::

    config = BalancerConfig(estimator="camera")
    control = ControlRole(SlotReader(slot_name), open_control_devices(config), config)
    FixedRateLoop(config.control_period_s, control.step, safe_action=control.stop_motors).run()
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from edge.clock import Clock, MonotonicClock
from edge.control import PID, AngleKalmanFilter, CascadePID, ComplementaryFilter, Failsafe, LowPassFilter
from edge.errors import EdgeValueError, InitialisationError

__all__ = [
    "ESTIMATORS",
    "SLOT_FIELDS",
    "BalanceGains",
    "BalancerConfig",
    "Pins",
    "BalancerDevices",
    "open_control_devices",
    "preprocessor_for",
    "camera_size_for",
    "AngleEstimate",
    "InferenceRole",
    "BalanceController",
    "ControlRole",
    "Telemetry",
    "latency_budget",
    "format_latency_table",
    "default_bundle_path",
    "inference_process_main",
    "align_to_frames",
    "run_device",
]

ESTIMATORS = ("camera", "imu", "fusion")

#: The inference → control slot. ``angle_rad`` is NaN for a frame the camera marked invalid. The rest
#: let the control process assemble the per-frame latency budget: ``capture_wait_s`` (exposure → frame
#: in hand, on the shared clock), ``preprocess_s`` and ``inference_s`` (CPU time of those stages) and
#: ``published_s`` (when the value was written, on the shared clock). The slot's stamp is the exposure time.
SLOT_FIELDS = ("angle_rad", "frame_seq", "capture_wait_s", "preprocess_s", "inference_s", "published_s")

#: Control-state codes in the telemetry.
STATE_CODES = {"waiting": 0, "ok": 1, "lost": 2, "fallen": 3}

_perf = time.perf_counter
_ALIGN_SPIN_S = 0.002
log = logging.getLogger("edge.apps.balancer")


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BalanceGains:
    """The cascade's gains, in physical units (the inner loop outputs volts at the motor terminals).

    Angle loop: ``V = kp·(θ − θ_sp) + ki·∫(θ − θ_sp) + kd·θ̇`` (θ̇ from the filtered derivative of the
    angle estimate, cutoff ``derivative_cutoff_hz``). Speed loop: ``θ_sp = −(kp·v + ki·∫v)`` with v the
    ground speed in m/s, limited to ±``max_lean_setpoint_rad``. Chosen on the HIL plant at 100 Hz with
    the shipped 64 px CNN in six rooms it never saw, the estimate one and two frames late
    (``benchmarks/balancer_rooms.py``; the README's balancer section has the figures).
    """

    angle_kp_v_per_rad: float = 25.0
    angle_ki_v_per_rad_s: float = 0.0
    angle_kd_v_s_per_rad: float = 2.8
    derivative_cutoff_hz: float = 6.0
    speed_kp_rad_per_mps: float = 0.54
    speed_ki_rad_per_m: float = 0.15
    max_lean_setpoint_rad: float = math.radians(8.0)
    speed_cutoff_hz: float = 5.0


@dataclass(frozen=True)
class Pins:
    """BCM pin numbers: motors (IN1, IN2, ENA), encoders (A, B); ``invert_*`` for mirrored mounting."""

    left_motor: tuple[int, int, int] = (5, 6, 12)
    right_motor: tuple[int, int, int] = (20, 21, 13)
    left_encoder: tuple[int, int] = (17, 27)
    right_encoder: tuple[int, int] = (22, 23)
    invert_left: bool = False
    invert_right: bool = False


@dataclass(frozen=True)
class BalancerConfig:
    """Everything both roles need to agree on. Times in s, angles in rad, voltages in V.

    ``estimator``: ``camera`` (the headline: the CNN's angle alone, plus encoders for the speed loop),
    ``imu`` (complementary filter on the MPU-6050: the seed's reference), ``fusion`` (gyro + delayed
    camera angle in a Kalman filter). ``fusion_max_camera_age_s``: in fusion the gyro carries the
    estimate through camera gaps up to this age before the failsafe trips.
    """

    estimator: str = "camera"
    control_period_s: float = 0.01
    frame_period_s: float = 0.01
    max_estimate_age_s: float = 0.035
    fusion_max_camera_age_s: float = 0.25
    tilt_limit_rad: float = math.radians(20.0)
    max_blind_s: float = 0.3
    safe_stop: str = "brake"
    supply_v: float = 11.1              # 3S LiPo, nominal
    bridge_drop_v: float = 1.4          # L298N saturation drop
    breakaway_v: float = 0.9            # below this a stalled gear motor does not start
    zero_band_v: float = 0.05           # |V| under this is a zero command (no chatter at ±break-away)
    wheel_radius_m: float = 0.0385
    encoder_ppr: int = 1050
    complementary_tau_s: float = 2.0          # long: the accelerometer reads the catch accelerations as tilt
    kalman_q_angle: float = 1e-3
    kalman_q_bias: float = 3e-3
    kalman_r_camera_rad2: float = math.radians(2.0) ** 2
    imu_address: int = 0x68
    imu_sample_rate_hz: float = 200.0
    imu_dlpf_cfg: int = 3
    gains: BalanceGains = field(default_factory=BalanceGains)
    pins: Pins = field(default_factory=Pins)

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise EdgeValueError(f"estimator must be one of {ESTIMATORS}, got {self.estimator!r}")
        if self.safe_stop not in ("brake", "coast"):
            raise EdgeValueError(f"safe_stop must be 'brake' or 'coast', got {self.safe_stop!r}")
        for name in ("control_period_s", "frame_period_s", "max_estimate_age_s", "fusion_max_camera_age_s",
                     "tilt_limit_rad", "max_blind_s", "supply_v", "wheel_radius_m", "complementary_tau_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise EdgeValueError(f"BalancerConfig.{name} must be a finite number > 0, got {value!r}")
        if not 0 <= self.bridge_drop_v < self.supply_v:
            raise EdgeValueError(f"bridge_drop_v must be in [0, supply_v = {self.supply_v}), got {self.bridge_drop_v}")
        if not 0 <= self.breakaway_v < self.span_v:
            raise EdgeValueError(f"breakaway_v must be in [0, {self.span_v:.2f} V) (supply − drop), got {self.breakaway_v}")
        if self.max_estimate_age_s < self.control_period_s:
            raise EdgeValueError(
                f"max_estimate_age_s ({self.max_estimate_age_s}) is shorter than one control period "
                f"({self.control_period_s}): every estimate would be stale by the time it is read"
            )

    @property
    def span_v(self) -> float:
        """Terminal voltage at full duty: supply − bridge drop."""
        return self.supply_v - self.bridge_drop_v

    @property
    def deadband_duty(self) -> float:
        """The L298N driver's deadband: the duty that gives the break-away voltage."""
        return self.breakaway_v / self.span_v

    def replace(self, **changes: Any) -> "BalancerConfig":
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------------------------------
# Devices (handed in; these factories only build drivers on what they are given)
# --------------------------------------------------------------------------------------------------


@dataclass
class BalancerDevices:
    """The control role's devices: a :class:`~edge.drivers.l298n.MotorPair`, two
    :class:`~edge.drivers.l298n.WheelEncoder` and, for ``imu``/``fusion``, an
    :class:`~edge.drivers.mpu6050.MPU6050`. ``close()`` coasts the motors first; safe twice."""

    motors: Any
    left_encoder: Any
    right_encoder: Any
    imu: Any = None

    def close(self) -> None:
        motors, self.motors = self.motors, None
        try:
            if motors is not None:
                motors.close()
        finally:
            for attr in ("left_encoder", "right_encoder", "imu"):
                dev = getattr(self, attr)
                setattr(self, attr, None)
                if dev is not None:
                    try:
                        dev.close()
                    except Exception:
                        pass

    def __enter__(self) -> "BalancerDevices":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_control_devices(config: BalancerConfig, *, pin_factory: Any = None, bus: Any = None, clock: Clock | None = None) -> BalancerDevices:
    """Build the motor, encoder and (if the estimator needs it) IMU drivers on the given pins and bus.

    ``pin_factory`` None is gpiozero's default (the Pi's pins); ``bus`` an ``smbus2.SMBus``-like bus,
    opened as ``smbus2.SMBus(1)`` when None and the estimator needs the IMU. Everything opened is
    closed again if a later device fails.
    """
    from edge.drivers.l298n import L298N, MotorPair, WheelEncoder

    clock = clock if clock is not None else MonotonicClock()
    p = config.pins
    opened: list[Any] = []
    try:
        left = L298N(*p.left_motor, pin_factory=pin_factory, deadband=config.deadband_duty, invert=p.invert_left,
                     clock=clock, name="left")
        opened.append(left)
        right = L298N(*p.right_motor, pin_factory=pin_factory, deadband=config.deadband_duty, invert=p.invert_right,
                      clock=clock, name="right")
        opened.append(right)
        enc_l = WheelEncoder(*p.left_encoder, ppr=config.encoder_ppr, invert=p.invert_left, pin_factory=pin_factory, clock=clock)
        opened.append(enc_l)
        enc_r = WheelEncoder(*p.right_encoder, ppr=config.encoder_ppr, invert=p.invert_right, pin_factory=pin_factory, clock=clock)
        opened.append(enc_r)
        imu = None
        if config.estimator in ("imu", "fusion"):
            from edge.drivers.mpu6050 import MPU6050

            if bus is None:
                from edge.drivers.mpu6050 import open_mpu6050

                imu = open_mpu6050(1, config.imu_address, clock=clock, dlpf_cfg=config.imu_dlpf_cfg,
                                   sample_rate_hz=config.imu_sample_rate_hz)
            else:
                imu = MPU6050(bus, config.imu_address, clock=clock, dlpf_cfg=config.imu_dlpf_cfg,
                              sample_rate_hz=config.imu_sample_rate_hz)
        return BalancerDevices(MotorPair(left, right), enc_l, enc_r, imu)
    except BaseException:
        for dev in reversed(opened):
            try:
                dev.close()
            except Exception:
                pass
        raise


def preprocessor_for(model: Any) -> Any:
    """A :class:`~edge.drivers.camera.Preprocessor` producing what ``model``'s image input takes.

    The input must be one NHWC image ``(1, H, W, C)``, C = 3 (RGB) or 1 (gray): the whole frame is
    area-resized to W×H (no crop) and handed over in the input's physical units, pixel/255 in 0..1
    (unit ``"1"``, the export recipe's contract) or 0..255 when the manifest's unit says so
    (``"0..255"``, ``"px"``, ``"pixel"``, ``"uint8"``). Any normalisation the manifest states happens
    inside the model call (folded into the INT8 quantisation).
    """
    from edge.drivers.camera import Preprocessor

    spec = model.inputs[0]
    shape = tuple(spec.shape)
    layout = (spec.layout or "NHWC").upper()
    if len(shape) != 4 or layout != "NHWC" or shape[0] != 1 or shape[3] not in (1, 3):
        raise EdgeValueError(
            f"the balancer needs a model whose input is one NHWC image (1, H, W, 1 or 3); "
            f"{getattr(model, 'source', 'the model')} takes {spec.name!r} of shape {list(shape)} layout {layout}"
        )
    unit = (spec.units[0] if spec.units else "1").strip().lower()
    std = 1.0 if unit in ("0..255", "px", "pixel", "pixels", "uint8") else 255.0
    return Preprocessor((shape[2], shape[1]), crop=None, gray=shape[3] == 1, layout="nhwc", mean=0.0, std=std)


def camera_size_for(model: Any, default_px: int = 128) -> int:
    """The camera frame size the model was trained on (the bundle's ``training.data.camera_px``,
    recorded by the export recipe), else ``default_px``: capture at that size, then preprocess."""
    raw = getattr(getattr(model, "manifest", None), "raw", None) or {}
    try:
        return int(raw["training"]["data"]["camera_px"])
    except (KeyError, TypeError, ValueError):
        return int(default_px)


def _angle_output_scale(model: Any) -> float:
    """Multiplier from the model's output to radians, from the manifest's units (rad or deg)."""
    spec = model.outputs[0]
    unit = (spec.units[0] if spec.units else "rad").strip().lower()
    if unit in ("rad", "radian", "radians"):
        return 1.0
    if unit in ("deg", "degree", "degrees", "°"):
        return math.pi / 180.0
    raise EdgeValueError(f"the angle model's output {spec.name!r} is in {unit!r}; expected 'rad' or 'deg'")


def default_bundle_path(size_px: int = 64) -> Path:
    """The shipped camera-angle bundle: ``models/camera_angle_<size>.edgebundle`` in the working
    directory, else next to the installed source tree (an editable install or a checkout)."""
    name = f"camera_angle_{int(size_px)}.edgebundle"
    candidates = [Path.cwd() / "models" / name, Path(__file__).resolve().parents[2] / "models" / name]
    for c in candidates:
        if c.exists():
            return c
    return candidates[-1]


# --------------------------------------------------------------------------------------------------
# The inference role
# --------------------------------------------------------------------------------------------------


@dataclass
class AngleEstimate:
    """One frame's result: ``angle_rad`` (NaN for an invalid frame), the frame's ``seq`` and capture
    time ``capture_t_s`` (clock seconds), its ``status``, and the stage times: ``capture_wait_s``
    (capture → frame in hand, clock), ``preprocess_s`` and ``inference_s`` (CPU seconds)."""

    angle_rad: float
    frame_seq: int
    capture_t_s: float
    status: str
    capture_wait_s: float
    preprocess_s: float
    inference_s: float

    @property
    def compute_s(self) -> float:
        return self.preprocess_s + self.inference_s


class InferenceRole:
    """The inference process's work: newest camera frame → preprocess → model → angle → slot.

    ``camera`` is an :class:`~edge.drivers.camera.Camera`; ``model`` a loaded
    :class:`~edge.runtime.Model` (or any callable mapping the preprocessed image to an array whose
    first element is the angle in ``output_scale`` units); ``writer`` a
    :class:`~edge.control.handoff.SlotWriter` with :data:`SLOT_FIELDS`. :meth:`poll` processes a new
    frame if there is one; :meth:`publish` writes a result; :meth:`run` loops both on ``clock``.
    ``reloader``: a :class:`~edge.deploy.reload.ModelReloader` whose model is ``model``; each new frame
    first asks its ``update()`` (never blocks), so a newly flashed model takes over between frames.

    Example::

        role = InferenceRole(Camera(source, threaded=True), model, SlotWriter(SLOT_FIELDS, name))
        role.run()                      # until SIGTERM / stop()
    """

    def __init__(self, camera: Any, model: Callable[[np.ndarray], Any], writer: Any, *,
                 preprocessor: Any = None, clock: Clock | None = None, output_scale: float | None = None,
                 reloader: Any = None):
        if reloader is not None and reloader.model is not model:
            raise EdgeValueError("InferenceRole: the reloader's current model must be the model passed in")
        self.camera = camera
        self.model = model
        self.reloader = reloader
        self.model_swaps = 0
        self.writer = writer
        self.clock = clock if clock is not None else getattr(camera, "clock", None) or MonotonicClock()
        self.preprocessor = preprocessor if preprocessor is not None else preprocessor_for(model)
        self.output_scale = float(output_scale) if output_scale is not None else _angle_output_scale(model)
        self.frames = 0
        self.invalid_frames = 0
        self.published = 0
        self._last_seq = 0
        self._stop = False

    def poll(self) -> AngleEstimate | None:
        """Read the camera; for a new frame, run the model and return the result (not yet published)."""
        frame = self.camera.read()
        if frame.seq == self._last_seq:
            return None  # nothing new (a repeat, or a camera that stopped delivering: the slot goes stale)
        self._last_seq = frame.seq
        in_hand_s = self.clock.now()
        self.frames += 1
        if not frame.valid:
            self.invalid_frames += 1
            return AngleEstimate(math.nan, frame.seq, frame.t_s, frame.status, in_hand_s - frame.t_s, 0.0, 0.0)
        if self.reloader is not None:
            # Same inputs and outputs are guaranteed by the reloader's interface check, so the
            # preprocessor and output scale stay valid across a swap.
            model = self.reloader.update()
            if model is not self.model:
                self.model = model
                self.model_swaps += 1
        t0 = _perf()
        x = self.preprocessor(frame.image)
        t1 = _perf()
        y = self.model(x)
        angle = float(np.asarray(y).reshape(-1)[0]) * self.output_scale
        t2 = _perf()
        return AngleEstimate(angle, frame.seq, frame.t_s, "ok", in_hand_s - frame.t_s, t1 - t0, t2 - t1)

    def publish(self, estimate: AngleEstimate) -> int:
        """Write ``estimate`` into the slot, stamped with its capture time. Returns the slot's seq."""
        self.published += 1
        return self.writer.write_values(
            (estimate.angle_rad, float(estimate.frame_seq), estimate.capture_wait_s, estimate.preprocess_s,
             estimate.inference_s, self.clock.now()),
            stamp_s=estimate.capture_t_s,
        )

    def run(self, *, duration_s: float | None = None, poll_s: float = 0.001) -> None:
        """Poll and publish until :meth:`stop` or ``duration_s`` of clock time; sleeps ``poll_s``
        between polls that found nothing new (a threaded Camera never blocks in ``read``)."""
        end = None if duration_s is None else self.clock.now() + duration_s
        self._stop = False
        while not self._stop and (end is None or self.clock.now() < end):
            estimate = self.poll()
            if estimate is not None:
                self.publish(estimate)
            else:
                self.clock.sleep(poll_s)

    def stop(self) -> None:
        self._stop = True


# --------------------------------------------------------------------------------------------------
# The controller and the control role
# --------------------------------------------------------------------------------------------------


class BalanceController:
    """The cascade: ground speed → lean-angle setpoint → angle loop → terminal voltage → L298N command.

    Built on :class:`~edge.control.pid.CascadePID` (outer: speed, inner: angle; gains from
    :class:`BalanceGains`). :meth:`command` maps volts onto the L298N's signed command: the driver's
    deadband supplies the break-away voltage, so a command ``c`` gives ``V_ba + |c|·(span − V_ba)`` at
    the terminals and a requested ``V`` becomes ``c = (|V| − 0)/(span − V_ba)``: the motor sees
    ``V + sign(V)·V_ba`` (seed 004: adding the break-away voltage worked better than more gain).
    """

    def __init__(self, config: BalancerConfig):
        g = config.gains
        self.config = config
        limit = config.span_v
        speed = PID(g.speed_kp_rad_per_mps, g.speed_ki_rad_per_m, 0.0,
                    output_limits=(-g.max_lean_setpoint_rad, g.max_lean_setpoint_rad), name="speed")
        # Reverse-acting: leaning forward (θ > θ_sp) needs a forward (positive) voltage.
        angle = PID(-g.angle_kp_v_per_rad, -g.angle_ki_v_per_rad_s, -g.angle_kd_v_s_per_rad,
                    output_limits=(-limit, limit), derivative_cutoff_hz=g.derivative_cutoff_hz, name="angle")
        self.cascade = CascadePID(speed, angle)
        self.volts = 0.0

    def update(self, speed_mps: float, angle_rad: float, dt_s: float) -> float:
        """One step; returns the requested terminal voltage (V, before break-away compensation)."""
        self.volts = self.cascade.update(0.0, speed_mps, angle_rad, dt_s)
        return self.volts

    @property
    def lean_setpoint_rad(self) -> float:
        return self.cascade.inner_setpoint

    def command(self, volts: float) -> float:
        """The L298N command in [-1, 1] for a requested voltage (0 inside the zero band)."""
        c = self.config
        if abs(volts) < c.zero_band_v:
            return 0.0
        return max(-1.0, min(1.0, volts / (c.span_v - c.breakaway_v)))

    def reset(self) -> None:
        self.cascade.reset()
        self.volts = 0.0


class Telemetry:
    """Preallocated per-cycle and per-frame records (no allocation in the loop; the oldest are kept,
    later ones counted in ``dropped_*`` once full).

    Cycle fields: :attr:`CYCLE_FIELDS`; frame fields (one row per new camera estimate the control
    role saw): :attr:`FRAME_FIELDS`. Times on the control clock; ``*_cpu_s`` are CPU durations.
    """

    CYCLE_FIELDS = ("t_s", "angle_rad", "rate_rads", "speed_mps", "lean_setpoint_rad", "volts", "command",
                    "state", "age_s", "read_cpu_s", "control_cpu_s", "pwm_cpu_s")
    FRAME_FIELDS = ("seq", "capture_t_s", "angle_rad", "capture_wait_s", "preprocess_s", "inference_s",
                    "handoff_s", "read_cpu_s", "control_cpu_s", "pwm_cpu_s", "frame_to_slot_s", "frame_to_pwm_s")

    def __init__(self, cycles: int = 100_000, frames: int | None = None):
        self.cycle = np.full((int(cycles), len(self.CYCLE_FIELDS)), np.nan)
        self.frame = np.full((int(frames if frames is not None else cycles), len(self.FRAME_FIELDS)), np.nan)
        self.n_cycles = 0
        self.n_frames = 0
        self.dropped_cycles = 0
        self.dropped_frames = 0
        self._ci = {f: i for i, f in enumerate(self.CYCLE_FIELDS)}
        self._fi = {f: i for i, f in enumerate(self.FRAME_FIELDS)}

    def add_cycle(self, row: Sequence[float]) -> None:
        if self.n_cycles < len(self.cycle):
            self.cycle[self.n_cycles] = row
            self.n_cycles += 1
        else:
            self.dropped_cycles += 1

    def add_frame(self, row: Sequence[float]) -> None:
        if self.n_frames < len(self.frame):
            self.frame[self.n_frames] = row
            self.n_frames += 1
        else:
            self.dropped_frames += 1

    def cycles(self, name: str) -> np.ndarray:
        return self.cycle[: self.n_cycles, self._ci[name]]

    def frames(self, name: str) -> np.ndarray:
        return self.frame[: self.n_frames, self._fi[name]]


class ControlRole:
    """The control process's step (call it from a 100 Hz :class:`~edge.control.loop.FixedRateLoop`).

    ``reader`` is the inference slot's :class:`~edge.control.handoff.SlotReader` (None for the ``imu``
    estimator); ``devices`` a :class:`BalancerDevices`. ``state`` is ``waiting`` (no estimate yet),
    ``ok``, ``lost`` (failsafe: motors off until fresh data) or ``fallen`` (tilt beyond the limit:
    motors off until :meth:`rearm`). ``stop_motors`` is the safe action (brake or coast per config).
    """

    def __init__(self, reader: Any, devices: BalancerDevices, config: BalancerConfig, *, clock: Clock | None = None,
                 telemetry: Telemetry | None = None):
        if reader is None and config.estimator != "imu":
            raise EdgeValueError(f"the {config.estimator!r} estimator needs the inference slot's reader")
        if devices.imu is None and config.estimator != "camera":
            raise EdgeValueError(f"the {config.estimator!r} estimator needs an MPU-6050 (devices.imu)")
        self.reader = reader
        self.devices = devices
        self.config = config
        self.clock = clock if clock is not None else MonotonicClock()
        self.telemetry = telemetry if telemetry is not None else Telemetry()
        self.controller = BalanceController(config)
        max_age = config.fusion_max_camera_age_s if config.estimator == "fusion" else config.max_estimate_age_s
        self.failsafe = Failsafe(max_age, self.stop_motors, on_recover=self._on_recover, name=f"{config.estimator} estimate")
        g = config.gains
        rate_hz = 1.0 / config.control_period_s
        self._speed_filter = LowPassFilter(cutoff_hz=g.speed_cutoff_hz, sample_rate_hz=rate_hz)
        self._rate_filter = LowPassFilter(cutoff_hz=g.derivative_cutoff_hz, sample_rate_hz=rate_hz)
        self._cf = ComplementaryFilter(config.complementary_tau_s)
        self._kf = AngleKalmanFilter(config.kalman_q_angle, config.kalman_q_bias, config.kalman_r_camera_rad2,
                                     t0_s=self.clock.now(), history=64)
        self.fallen = False
        self.fall_count = 0
        self.fallen_at_s = math.nan
        self.fall_reason = ""
        self._lost_since = math.nan
        self.angle_rad = math.nan
        self.rate_rads = 0.0
        self.speed_mps = 0.0
        self.command = 0.0
        self.last_camera_seq = 0
        self._prev_angle: float | None = None
        self._prev_angle_t: float | None = None
        self._imu_last_t: float | None = None
        self._kf_started = False
        self._last_camera_fix_s = -math.inf

    # -- safety ------------------------------------------------------------------------------------
    def stop_motors(self) -> None:
        """The safe action: brake or coast both wheels (``config.safe_stop``). Never raises past a
        failing side: the other side is still stopped."""
        motors = self.devices.motors
        if motors is None:
            return
        self.command = 0.0
        if self.config.safe_stop == "brake":
            try:
                motors.brake()
                return
            except Exception:
                pass
        motors.coast()

    def _on_recover(self) -> None:
        self.controller.reset()
        self._speed_filter.reset()
        self._rate_filter.reset()
        self._prev_angle = None
        self.rate_rads = 0.0

    def _latch_fall(self, now: float, reason: str) -> None:
        self.fallen = True
        self.fall_count += 1
        self.fallen_at_s = now
        self.fall_reason = reason
        log.warning("balancer: fall latched (%s); motors off until rearm()", reason)
        self.stop_motors()

    def rearm(self) -> None:
        """The explicit reset after a fall: control resumes with fresh PIDs once the estimate is good
        and within the tilt limit."""
        self.fallen = False
        self._lost_since = math.nan
        self._on_recover()

    @property
    def state(self) -> str:
        return "fallen" if self.fallen else self.failsafe.state

    # -- the step ----------------------------------------------------------------------------------
    def step(self, tick: Any) -> None:
        """One control cycle. ``tick`` is the loop's :class:`~edge.control.loop.Tick` (``dt_s`` used)."""
        c0 = _perf()
        cfg = self.config
        dt = tick.dt_s if tick.dt_s > 0 else cfg.control_period_s
        now = self.clock.now()
        sample = self.reader.read() if self.reader is not None else None
        new_frame = False
        if sample is not None and sample.seq > 0:
            seq = int(sample.values[1])
            if seq != self.last_camera_seq:
                new_frame = True
                self.last_camera_seq = seq
        wheel_rads = 0.5 * (self.devices.left_encoder.speed_rads() + self.devices.right_encoder.speed_rads())
        c1 = _perf()

        usable, age = self._estimate(sample, new_frame, now, dt)
        if not self.fallen:
            if usable:
                self._lost_since = math.nan
                if abs(self.angle_rad) > cfg.tilt_limit_rad:
                    self._latch_fall(now, f"tilt {math.degrees(self.angle_rad):+.1f}° beyond ±{math.degrees(cfg.tilt_limit_rad):.0f}°")
            elif self.failsafe.state == "lost":
                if not math.isfinite(self._lost_since):
                    self._lost_since = now
                elif now - self._lost_since > cfg.max_blind_s:
                    self._latch_fall(now, f"no usable estimate for {now - self._lost_since:.2f} s (> {cfg.max_blind_s} s)")
        volts = 0.0
        if usable and not self.fallen:
            speed = cfg.wheel_radius_m * (wheel_rads + self.rate_rads)
            self.speed_mps = self._speed_filter.update(speed)
            volts = self.controller.update(self.speed_mps, self.angle_rad, dt)
            self.command = self.controller.command(volts)
        c2 = _perf()
        if usable and not self.fallen:
            self.devices.motors.drive(self.command, self.command)
        elif self.fallen:
            self.stop_motors()
        # (not usable: the failsafe has already run the safe action this cycle)
        c3 = _perf()

        tel = self.telemetry
        state = STATE_CODES[self.state]
        tel.add_cycle((now, self.angle_rad, self.rate_rads, self.speed_mps, self.controller.lean_setpoint_rad, volts,
                       self.command, state, age, c1 - c0, c2 - c1, c3 - c2))
        if new_frame:
            v = sample.values
            tel.add_frame((v[1], sample.stamp_s, v[0], v[2], v[3], v[4], now - v[5], c1 - c0, c2 - c1, c3 - c2,
                           v[5] - sample.stamp_s, self.clock.now() - sample.stamp_s))

    def _estimate(self, sample: Any, new_frame: bool, now: float, dt: float) -> tuple[bool, float]:
        """Update ``angle_rad`` / ``rate_rads`` from the chosen estimator; returns (usable, age_s)."""
        cfg = self.config
        if cfg.estimator == "camera":
            usable = self.failsafe.check(sample)
            age = sample.age_s
            if usable:
                angle = sample.values[0]
                if new_frame:
                    if self._prev_angle is not None and sample.stamp_s > self._prev_angle_t:
                        raw_rate = (angle - self._prev_angle) / (sample.stamp_s - self._prev_angle_t)
                        self.rate_rads = self._rate_filter.update(raw_rate)
                    self._prev_angle, self._prev_angle_t = angle, sample.stamp_s
                self.angle_rad = angle
            return usable, age

        imu = self.devices.imu.try_read()
        gyro_rate = float(imu.gyro_rads[1]) if imu.valid else math.nan
        accel_angle = math.atan2(-float(imu.accel_mps2[0]), float(imu.accel_mps2[2])) if imu.valid else math.nan
        if cfg.estimator == "imu":
            angle = self._cf.update(gyro_rate, accel_angle, dt) if imu.valid else math.nan
            usable = self.failsafe.check_values(now - imu.t_s, (angle if angle is not None else math.nan,))
            if usable:
                self.angle_rad, self.rate_rads = angle, gyro_rate
            return usable, now - imu.t_s

        # fusion: gyro every cycle, the camera angle at its capture time when a new one arrives
        if not self._kf_started:
            if sample is None or sample.seq == 0 or not math.isfinite(sample.values[0]):
                usable = self.failsafe.check_values(math.inf, ())
                return usable, math.inf
            self._kf = AngleKalmanFilter(cfg.kalman_q_angle, cfg.kalman_q_bias, cfg.kalman_r_camera_rad2,
                                         angle_rad=sample.values[0], initial_variance=(cfg.kalman_r_camera_rad2, 0.01),
                                         t0_s=now, history=64)
            self._kf_started = True
            self._last_camera_fix_s = sample.stamp_s
        self._kf.predict(gyro_rate, dt, t_s=now)
        if new_frame and math.isfinite(sample.values[0]):
            self._kf.update(sample.values[0], t_s=sample.stamp_s)
            self._last_camera_fix_s = sample.stamp_s
        age = now - self._last_camera_fix_s          # since the last *usable* camera angle (NaN frames don't count)
        usable = self.failsafe.check_values(age, (self._kf.angle_rad, gyro_rate))
        if usable:
            self.angle_rad = self._kf.angle_rad
            self.rate_rads = gyro_rate - self._kf.bias_rad_s
        return usable, age


# --------------------------------------------------------------------------------------------------
# The latency budget
# --------------------------------------------------------------------------------------------------

#: (row label, frame field, kind): the pipeline's stages in order.
LATENCY_STAGES = (
    ("camera capture (exposure → frame in hand)", "capture_wait_s", "clock"),
    ("preprocess (crop, resize, normalise)", "preprocess_s", "cpu"),
    ("inference (model call)", "inference_s", "cpu"),
    ("frame → angle in the slot (the three above + write)", "frame_to_slot_s", "clock"),
    ("slot (write → control reads it)", "handoff_s", "clock"),
    ("control (slot read, encoders, estimator, cascade)", "control_s", "cpu"),
    ("PWM (driver sets the pins)", "pwm_cpu_s", "cpu"),
    ("frame → PWM, end to end", "frame_to_pwm_s", "clock"),
)


def latency_budget(telemetry: Telemetry) -> list[dict[str, Any]]:
    """p50/p99 of each pipeline stage over the frames the control role used, in seconds."""
    rows = []
    for label, name, kind in LATENCY_STAGES:
        if name == "control_s":
            data = telemetry.frames("read_cpu_s") + telemetry.frames("control_cpu_s")
        else:
            data = telemetry.frames(name)
        data = data[np.isfinite(data)]
        if data.size == 0:
            rows.append({"stage": label, "kind": kind, "n": 0, "p50_s": math.nan, "p99_s": math.nan})
            continue
        rows.append({"stage": label, "kind": kind, "n": int(data.size),
                     "p50_s": float(np.percentile(data, 50)), "p99_s": float(np.percentile(data, 99))})
    return rows


def format_latency_table(rows: list[dict[str, Any]], period_s: float, clock_note: str = "") -> str:
    """The budget as a text table against the control period."""
    width = max(len(r["stage"]) for r in rows)
    lines = [f"{'stage'.ljust(width)}  {'p50 ms':>8}  {'p99 ms':>8}  {'p99 / period':>12}  measured on",
             f"{'-' * width}  {'-' * 8}  {'-' * 8}  {'-' * 12}  -----------"]
    for r in rows:
        kind = "CPU time" if r["kind"] == "cpu" else ("clock" + (f" ({clock_note})" if clock_note else ""))
        share = f"{100 * r['p99_s'] / period_s:11.1f}%" if math.isfinite(r["p99_s"]) else f"{'-':>12}"
        lines.append(f"{r['stage'].ljust(width)}  {1e3 * r['p50_s']:8.3f}  {1e3 * r['p99_s']:8.3f}  {share}  {kind}")
    lines.append(f"(control period {1e3 * period_s:.1f} ms)")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# Running on a device: two processes
# --------------------------------------------------------------------------------------------------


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
                           precision: str | None = None, ready: Any = None) -> None:
    """Entry point of the inference process: build the camera with ``camera_factory(clock)`` (a
    picklable callable handed in by the caller: the Pi camera on a device, a virtual one in HIL), load
    the model, create the slot ``slot_name`` and run until SIGTERM. ``ready`` (an Event) is set once
    the slot exists. The process owns the slot: it unlinks it on exit. ``model_path`` may be a flash
    target directory: the model flashed there later takes over between frames (hot reload)."""
    import signal

    import edge.runtime
    from edge.control.handoff import SlotWriter
    from edge.drivers.camera import Camera

    clock = clock_factory() if clock_factory is not None else MonotonicClock()
    reloader = None
    if os.path.isdir(model_path):
        from edge.deploy.reload import ModelReloader

        reloader = ModelReloader(model_path, backend=backend, precision=precision, num_threads=1, clock=clock)
        model = reloader.model
    else:
        model = edge.runtime.load(model_path, backend=backend, precision=precision, num_threads=1)
    camera = writer = None
    try:
        source = camera_factory(clock)
        camera = Camera(source, period_s=config.frame_period_s, clock=clock, threaded=_blocking_source(source))
        writer = SlotWriter(SLOT_FIELDS, name=slot_name, clock=clock, label="angle")
        role = InferenceRole(camera, model, writer, clock=clock, reloader=reloader)
        signal.signal(signal.SIGTERM, lambda *_: role.stop())
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops us with SIGTERM
        if ready is not None:
            ready.set()
        role.run()
    finally:
        for closer in (camera, writer, reloader):
            if closer is not None:
                closer.close()


def _blocking_source(source: Any) -> bool:
    """Hardware sources block in capture: give them a grabber thread. Clock-driven ones do not."""
    return type(source).__name__ in ("Picamera2Source", "OpenCVSource")


def _pi_camera(size_px: int, fps: float) -> Callable[[Clock], Any]:
    return _CameraFactory(size_px, fps)


@dataclass(frozen=True)
class _CameraFactory:
    """Picklable: opens the real camera in the inference process."""

    size_px: int
    fps: float

    def __call__(self, clock: Clock) -> Any:
        from edge.drivers.camera import open_camera

        return open_camera(size=(self.size_px, self.size_px), fps=self.fps, clock=clock)


def run_device(config: BalancerConfig, *, bundle: str | os.PathLike | None = None, duration_s: float | None = None,
               camera_size_px: int = 128, backend: str = "auto", precision: str | None = None,
               progress: Callable[[str], None] | None = print,
               realtime: Any = None, control_phase_s: float | None = None) -> dict[str, Any]:
    """Run the balancer on the robot: the inference process on the real camera, the control loop here
    on the real pins (and I2C for ``imu``/``fusion``). Returns the loop statistics and counters."""
    import multiprocessing
    import secrets

    from edge.control.handoff import SlotReader
    from edge.control.loop import FixedRateLoop

    clock = MonotonicClock()
    proc = None
    reader = None
    devices = open_control_devices(config, clock=clock)
    try:
        if config.estimator != "imu":
            model_path = str(bundle if bundle is not None else default_bundle_path(64))
            if not Path(model_path).exists():
                raise InitialisationError(f"no camera-angle bundle at {model_path}; pass --bundle PATH")
            slot_name = f"edge_angle_{os.getpid()}_{secrets.token_hex(3)}"
            ctx = multiprocessing.get_context("spawn")
            ready = ctx.Event()
            proc = ctx.Process(target=inference_process_main, name="edge-inference",
                               args=(slot_name, model_path, config, _pi_camera(camera_size_px, 1.0 / config.frame_period_s)),
                               kwargs={"backend": backend, "precision": precision, "ready": ready}, daemon=True)
            proc.start()
            if not ready.wait(60.0):
                raise InitialisationError("the inference process did not come up within 60 s (camera or model failed; see its error)")
            reader = SlotReader(slot_name, clock=clock, fields=SLOT_FIELDS)
        control = ControlRole(reader, devices, config, clock=clock)
        loop = FixedRateLoop(config.control_period_s, control.step, clock=clock, safe_action=control.stop_motors,
                             realtime=realtime, name="balancer-control")
        if reader is not None and control_phase_s is not None:
            align_to_frames(reader, clock, config.frame_period_s, control_phase_s)
        stats = loop.run(duration_s=duration_s)
        if progress is not None:
            progress(str(stats))
        return {"loop": stats, "failsafe": control.failsafe.counters(), "falls": control.fall_count,
                "latency": latency_budget(control.telemetry)}
    finally:
        devices.close()
        if reader is not None:
            reader.close()
        if proc is not None:
            proc.terminate()
            proc.join(5.0)
