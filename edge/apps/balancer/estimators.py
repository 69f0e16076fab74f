"""The lean-angle estimators the control role chooses from, behind one small interface.

Each cycle the control role hands the estimator what it read (:meth:`Estimator.measure`), asks the
failsafe to judge the age and values it returns, and only if they pass takes the estimate
(:meth:`Estimator.accept`). :meth:`Estimator.reset` runs when control resumes after a loss or a rearm.

* :class:`CameraEstimator` — the slot's angle as it is; the rate is the filtered difference of
  successive frames at their capture times. An angle less sure than ``config.camera_max_sigma_rad``
  (its variance in the slot) counts as no estimate: the failsafe's stale path.
* :class:`ImuEstimator` — a complementary filter on the MPU-6050's gyro and accelerometer.
* :class:`FusionEstimator` — a Kalman filter that integrates the gyro every cycle and fuses each new
  camera angle at its capture time, with the angle's own variance from the slot as the measurement
  variance; the gyro carries it through camera gaps and through angles less sure than
  ``config.camera_max_sigma_rad``.

Example::

    estimator = make_estimator(config, devices.imu)
    age_s, values = estimator.measure(sample, new_frame, now_s, dt_s)
    if failsafe.check_values(age_s, values):
        angle_rad, rate_rads = estimator.accept()
"""

from __future__ import annotations

import logging
import math
from typing import Any, Sequence

from edge.apps.balancer.config import BalancerConfig
from edge.control import AngleKalmanFilter, ComplementaryFilter, LowPassFilter

__all__ = ["Estimator", "CameraEstimator", "ImuEstimator", "FusionEstimator", "ESTIMATOR_TYPES", "imu_problem",
           "make_estimator"]

log = logging.getLogger("edge.apps.balancer")


class Estimator:
    """The interface. ``max_age_s``: the failsafe's limit on the age :meth:`measure` returns (s)."""

    max_age_s: float

    def measure(self, sample: Any, new_frame: bool, now_s: float, dt_s: float) -> tuple[float, Sequence[float]]:
        """Take this cycle's inputs: the slot's ``sample`` (None without a slot), whether it holds a
        frame not seen before, the clock's ``now_s`` and the cycle's ``dt_s``. Returns the estimate's
        age (s) and the values the failsafe checks for finiteness."""
        raise NotImplementedError

    def accept(self) -> tuple[float, float]:
        """The estimate from this cycle's :meth:`measure`, once the failsafe passed it: (angle_rad, rate_rads)."""
        raise NotImplementedError

    def reset(self) -> None:
        """Control resumes (after a loss or a rearm): forget what would make a jump out of the gap."""


def usable_camera_variance(sample: Any, max_variance_rad2: float) -> float | None:
    """The slot sample's camera variance (rad²) if its angle is finite and the variance finite and at
    most ``max_variance_rad2``; else None (the frame is no measurement)."""
    variance = sample["angle_var_rad2"]
    if not (math.isfinite(sample["angle_rad"]) and math.isfinite(variance)) or variance > max_variance_rad2:
        return None
    return variance


class CameraEstimator(Estimator):
    """The CNN's angle from the slot, its rate from successive frames (low-passed at the derivative
    cutoff). Needs no IMU (``imu`` is accepted for the common constructor and ignored)."""

    def __init__(self, config: BalancerConfig, imu: Any = None):
        self.max_age_s = config.max_estimate_age_s
        self.max_variance_rad2 = config.camera_max_sigma_rad ** 2
        self.unsure_frames = 0
        self._rate_filter = LowPassFilter(cutoff_hz=config.gains.derivative_cutoff_hz,
                                          sample_rate_hz=1.0 / config.control_period_s)
        self.rate_rads = 0.0
        self._prev_angle: float | None = None
        self._prev_angle_t: float | None = None
        self._sample: Any = None
        self._new_frame = False

    def measure(self, sample: Any, new_frame: bool, now_s: float, dt_s: float) -> tuple[float, Sequence[float]]:
        self._sample, self._new_frame = sample, new_frame
        if sample.seq == 0:            # nothing written yet
            return math.inf, ()
        variance = sample["angle_var_rad2"]
        if math.isfinite(sample["angle_rad"]) and variance > self.max_variance_rad2:
            # The model says this frame does not show which way is up: as good as no frame (stale).
            self.unsure_frames += new_frame
            return math.inf, ()
        return sample.age_s, sample.values

    def accept(self) -> tuple[float, float]:
        sample = self._sample
        if self._new_frame:
            self.track(sample)
        return sample["angle_rad"], self.rate_rads

    def track(self, sample: Any) -> None:
        """Take a new frame's (finite) angle into the rate: the low-passed difference of successive
        frames at their capture times. Fusion calls it on every usable frame, so the rate is warm
        when it has to fall back to the camera alone."""
        angle = sample["angle_rad"]
        if self._prev_angle is not None and sample.stamp_s > self._prev_angle_t:
            raw_rate = (angle - self._prev_angle) / (sample.stamp_s - self._prev_angle_t)
            self.rate_rads = self._rate_filter.update(raw_rate)
        self._prev_angle, self._prev_angle_t = angle, sample.stamp_s

    def reset(self) -> None:
        self._rate_filter.reset()
        self._prev_angle = None
        self.rate_rads = 0.0


def _imu_rates(reading: Any) -> tuple[float, float]:
    """(pitch rate rad/s from the gyro's y axis, tilt rad from the accelerometer); NaN for an invalid read.
    The MPU-6050 sits x forward, z up along the body."""
    if not reading.valid:
        return math.nan, math.nan
    return float(reading.gyro_rads[1]), math.atan2(-float(reading.accel_mps2[0]), float(reading.accel_mps2[2]))


def imu_problem(reading: Any, now_s: float, max_age_s: float) -> str:
    """Why the MPU-6050 ``reading`` cannot drive the fusion filter this cycle ("" when it can): the
    driver marked it invalid (bus error, stuck, reset, recovering, no data), its gyro rate is not
    finite, or it is older than ``max_age_s`` (s)."""
    if not reading.valid:
        return f"imu {getattr(reading, 'status', 'invalid')}"
    if not math.isfinite(float(reading.gyro_rads[1])):
        return "imu gyro non-finite"
    age_s = now_s - reading.t_s
    if not age_s <= max_age_s:
        return f"imu stale (age {age_s:.4f} s, limit {max_age_s} s)"
    return ""


class ImuEstimator(Estimator):
    """A complementary filter (time constant ``config.complementary_tau_s``) on the MPU-6050."""

    def __init__(self, config: BalancerConfig, imu: Any):
        self.max_age_s = config.max_estimate_age_s
        self.imu = imu
        self._cf = ComplementaryFilter(config.complementary_tau_s)
        self._estimate = (math.nan, math.nan)

    def measure(self, sample: Any, new_frame: bool, now_s: float, dt_s: float) -> tuple[float, Sequence[float]]:
        reading = self.imu.try_read()
        gyro_rate, accel_angle = _imu_rates(reading)
        angle = self._cf.update(gyro_rate, accel_angle, dt_s) if reading.valid else math.nan
        self._estimate = (angle, gyro_rate)
        return now_s - reading.t_s, (angle if angle is not None else math.nan,)

    def accept(self) -> tuple[float, float]:
        return self._estimate


class FusionEstimator(Estimator):
    """Gyro + delayed camera angle in an :class:`~edge.control.AngleKalmanFilter`, started at the first
    finite camera angle. The age is the time since the last *usable* camera angle (NaN frames do not
    count), judged against ``config.fusion_max_camera_age_s``.

    When the MPU-6050's reading cannot drive the filter (:func:`imu_problem`: invalid, stuck, stale or
    non-finite) the estimate degrades to the camera alone (a :class:`CameraEstimator`, whose rate is
    kept warm on every usable frame): ``mode`` is ``"camera_only"``, ``reason`` says why, and the age
    limit (:attr:`max_age_s`) is the camera's ``config.max_estimate_age_s``, since no gyro carries the
    estimate through a camera gap. Nothing non-finite ever reaches the filter. Once the IMU is good
    again the filter is re-seeded from the camera angle, as at the start, and ``mode`` is ``"fusion"``.
    If neither source is usable the camera's stale or non-finite estimate goes to the failsafe, which
    stops the motors as for the camera alone. Counted in :meth:`counters`.
    """

    def __init__(self, config: BalancerConfig, imu: Any):
        self.config = config
        self.imu = imu
        self._kf: AngleKalmanFilter | None = None
        self._last_camera_fix_s = -math.inf
        self._gyro_rate = math.nan
        self.max_variance_rad2 = config.camera_max_sigma_rad ** 2
        self._fused_unsure_frames = 0
        self._camera = CameraEstimator(config)
        self.mode = "waiting"                 # "waiting" (no filter yet), "fusion" or "camera_only"
        self.reason = ""                      # why the mode is camera_only
        self.camera_only_events = 0           # fusion (or waiting) → camera_only transitions
        self.camera_only_cycles = 0
        self.fusion_resumes = 0               # camera_only → fusion: the filter re-seeded

    @property
    def max_age_s(self) -> float:  # type: ignore[override]
        """The failsafe's age limit in the current mode (s)."""
        cfg = self.config
        return cfg.max_estimate_age_s if self.mode == "camera_only" else cfg.fusion_max_camera_age_s

    @property
    def unsure_frames(self) -> int:
        """Finite camera angles less sure than the limit, in either mode."""
        return self._fused_unsure_frames + self._camera.unsure_frames

    def measure(self, sample: Any, new_frame: bool, now_s: float, dt_s: float) -> tuple[float, Sequence[float]]:
        reading = self.imu.try_read()       # every cycle, the filter started or not
        problem = imu_problem(reading, now_s, self.config.max_estimate_age_s)
        if problem:
            return self._camera_only(sample, new_frame, now_s, dt_s, problem)
        gyro_rate, _ = _imu_rates(reading)
        self._gyro_rate = gyro_rate
        variance = None if sample is None or sample.seq == 0 else usable_camera_variance(sample, self.max_variance_rad2)
        if self._kf is None:
            if variance is None:
                if self.mode == "camera_only":    # the IMU is back but there is no camera angle to seed from
                    return self._camera_only(sample, new_frame, now_s, dt_s, "no usable camera angle to re-seed from")
                return math.inf, ()
            self._start(sample, now_s, variance)
        kf = self._kf
        kf.predict(gyro_rate, dt_s, t_s=now_s)
        if new_frame and variance is not None:
            kf.update(sample["angle_rad"], r=variance, t_s=sample.stamp_s)
            self._last_camera_fix_s = sample.stamp_s
            self._camera.track(sample)
        elif new_frame and math.isfinite(sample["angle_rad"]):
            self._fused_unsure_frames += 1
        return now_s - self._last_camera_fix_s, (kf.angle_rad, gyro_rate)

    def _camera_only(self, sample: Any, new_frame: bool, now_s: float, dt_s: float,
                     reason: str) -> tuple[float, Sequence[float]]:
        if self.mode != "camera_only":
            self.camera_only_events += 1
            log.warning("fusion: %s; the camera alone carries the estimate (age limit %s s)", reason,
                        self.config.max_estimate_age_s)
        self.mode, self.reason = "camera_only", reason
        self.camera_only_cycles += 1
        self._kf = None                       # re-seeded from the camera once the IMU is good again
        if sample is None:
            return math.inf, ()
        return self._camera.measure(sample, new_frame, now_s, dt_s)

    def _start(self, sample: Any, now_s: float, variance_rad2: float) -> None:
        cfg = self.config
        self._kf = AngleKalmanFilter(cfg.kalman_q_angle, cfg.kalman_q_bias, cfg.kalman_r_camera_rad2,
                                     angle_rad=sample["angle_rad"], initial_variance=(variance_rad2, 0.01),
                                     t0_s=now_s, history=64)
        self._last_camera_fix_s = sample.stamp_s
        if self.mode == "camera_only":
            self.fusion_resumes += 1
            log.info("fusion: the IMU is good again; filter re-seeded from the camera angle (resume %d)",
                     self.fusion_resumes)
        self.mode, self.reason = "fusion", ""

    def accept(self) -> tuple[float, float]:
        if self.mode == "camera_only":
            return self._camera.accept()
        return self._kf.angle_rad, self._gyro_rate - self._kf.bias_rad_s

    def reset(self) -> None:
        self._camera.reset()

    def counters(self) -> dict[str, int]:
        return {"camera_only_events": self.camera_only_events, "camera_only_cycles": self.camera_only_cycles,
                "fusion_resumes": self.fusion_resumes}


#: The estimator classes by the name ``BalancerConfig.estimator`` takes.
ESTIMATOR_TYPES = {"camera": CameraEstimator, "imu": ImuEstimator, "fusion": FusionEstimator}


def make_estimator(config: BalancerConfig, imu: Any = None) -> Estimator:
    """The estimator ``config.estimator`` names; ``imu`` the MPU-6050 for ``imu`` and ``fusion``."""
    return ESTIMATOR_TYPES[config.estimator](config, imu)
