"""What both balancer roles agree on: the configuration, the gains, the pins and the slot's fields."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from edge.errors import EdgeValueError

__all__ = ["ESTIMATORS", "SLOT_FIELDS", "BalanceGains", "Pins", "BalancerConfig"]

ESTIMATORS = ("camera", "imu", "fusion")

#: The inference → control slot. ``angle_rad`` is NaN for a frame the camera marked invalid. The rest
#: let the control process assemble the per-frame latency budget: ``capture_wait_s`` (exposure → frame
#: in hand, on the shared clock), ``preprocess_s`` and ``inference_s`` (CPU time of those stages) and
#: ``published_s`` (when the value was written, on the shared clock). The slot's stamp is the exposure time.
SLOT_FIELDS = ("angle_rad", "frame_seq", "capture_wait_s", "preprocess_s", "inference_s", "published_s", "angle_var_rad2")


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


#: The configuration's times, angles and lengths that must be finite and > 0.
_POSITIVE_FIELDS = ("control_period_s", "frame_period_s", "max_estimate_age_s", "fusion_max_camera_age_s",
                    "tilt_limit_rad", "max_blind_s", "supply_v", "wheel_radius_m", "complementary_tau_s",
                    "kalman_r_camera_rad2", "camera_max_sigma_rad")


@dataclass(frozen=True)
class BalancerConfig:
    """Everything both roles need to agree on. Times in s, angles in rad, voltages in V.

    ``estimator``: ``camera`` (the headline: the CNN's angle alone, plus encoders for the speed loop),
    ``imu`` (complementary filter on the MPU-6050: the seed's reference), ``fusion`` (gyro + delayed
    camera angle in a Kalman filter). ``fusion_max_camera_age_s``: in fusion the gyro carries the
    estimate through camera gaps up to this age before the failsafe trips. Each camera angle carries
    its variance (the model's, or ``kalman_r_camera_rad2`` for a model without one): fusion takes it
    as the measurement variance; a camera angle whose σ exceeds ``camera_max_sigma_rad`` is no estimate
    (camera: the failsafe's stale path; fusion: the gyro carries on, as through a missing frame).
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
    kalman_r_camera_rad2: float = math.radians(2.0) ** 2   # the camera angle's variance when the model has none
    camera_max_sigma_rad: float = math.radians(8.0)        # a camera angle less sure than this is no estimate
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
        for name in _POSITIVE_FIELDS:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise EdgeValueError(f"BalancerConfig.{name} must be a finite number > 0, got {value!r}")
        if not 0 <= self.bridge_drop_v < self.supply_v:
            raise EdgeValueError(
                f"bridge_drop_v must be in [0, supply_v = {self.supply_v}), got {self.bridge_drop_v}")
        if not 0 <= self.breakaway_v < self.span_v:
            raise EdgeValueError(
                f"breakaway_v must be in [0, {self.span_v:.2f} V) (supply − drop), got {self.breakaway_v}")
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
