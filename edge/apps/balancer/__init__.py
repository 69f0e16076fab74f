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
  angle at its capture time, and degrades to the camera alone, at the camera's age limit, while the
  IMU's readings are invalid, stuck or stale), run the cascade (speed loop → lean-angle setpoint →
  angle loop → motor voltage, :class:`BalanceController`), turn volts into L298N commands with break-away compensation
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

One module per job: :mod:`~edge.apps.balancer.config` (what both roles agree on, the slot's fields),
:mod:`~edge.apps.balancer.devices` (the control role's drivers and the Pi camera, built on what they
are handed), :mod:`~edge.apps.balancer.inference` (the inference role and what it needs from the
model), :mod:`~edge.apps.balancer.estimators` (camera / imu / fusion behind one interface),
:mod:`~edge.apps.balancer.control` (the cascade, the failsafe and fall latch, the step),
:mod:`~edge.apps.balancer.telemetry` (per-cycle and per-frame records),
:mod:`~edge.apps.balancer.report` (the latency budget) and :mod:`~edge.apps.balancer.on_device`
(the two processes on the robot). Everything is importable from ``edge.apps.balancer``.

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

from edge.apps.balancer.config import ESTIMATORS, SLOT_FIELDS, BalanceGains, BalancerConfig, Pins
from edge.apps.balancer.control import BalanceController, ControlRole
from edge.apps.balancer.devices import BalancerDevices, PiCameraFactory, open_control_devices
from edge.apps.balancer.estimators import (
    ESTIMATOR_TYPES,
    CameraEstimator,
    Estimator,
    FusionEstimator,
    ImuEstimator,
    make_estimator,
)
from edge.apps.balancer.inference import (
    AngleEstimate,
    InferenceRole,
    camera_size_for,
    default_bundle_path,
    preprocessor_for,
)
from edge.apps.balancer.on_device import align_to_frames, inference_process_main, run_device
from edge.apps.balancer.report import LATENCY_STAGES, format_latency_table, latency_budget
from edge.apps.balancer.telemetry import STATE_CODES, Telemetry

__all__ = [
    "ESTIMATORS",
    "SLOT_FIELDS",
    "STATE_CODES",
    "BalanceGains",
    "BalancerConfig",
    "Pins",
    "BalancerDevices",
    "PiCameraFactory",
    "open_control_devices",
    "preprocessor_for",
    "camera_size_for",
    "AngleEstimate",
    "InferenceRole",
    "Estimator",
    "CameraEstimator",
    "ImuEstimator",
    "FusionEstimator",
    "ESTIMATOR_TYPES",
    "make_estimator",
    "BalanceController",
    "ControlRole",
    "Telemetry",
    "LATENCY_STAGES",
    "latency_budget",
    "format_latency_table",
    "default_bundle_path",
    "inference_process_main",
    "align_to_frames",
    "run_device",
]
