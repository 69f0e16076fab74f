"""Fusion's fallback to the camera alone: when the MPU-6050's reading cannot drive the Kalman filter
(invalid, stuck, stale, non-finite) the estimate is the camera's, judged at the camera's age limit,
nothing non-finite reaches the filter, and fusion resumes, re-seeded from the camera, once the IMU is good."""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace

import pytest

from edge.apps.balancer import BalancerConfig
from edge.apps.balancer.estimators import FusionEstimator
from edge.control import Failsafe

CFG = BalancerConfig(estimator="fusion")
PERIOD = CFG.control_period_s
SIGMA2 = math.radians(1.0) ** 2


@dataclass
class CameraSample:
    """What a SlotReader sample offers the estimators (age on the reader's clock)."""

    seq: int
    stamp_s: float
    angle_rad: float
    now_s: float

    @property
    def age_s(self) -> float:
        return self.now_s - self.stamp_s

    @property
    def values(self) -> tuple[float, float]:
        return (self.angle_rad, SIGMA2)

    def __getitem__(self, name):
        return {"angle_rad": self.angle_rad, "angle_var_rad2": SIGMA2}[name]


class ScriptedImu:
    """An MPU-6050 whose next reading the test sets: ``status`` ("ok" valid, else the driver's invalid
    status), ``gyro_rads`` (pitch rate), ``age_s`` behind the clock."""

    def __init__(self):
        self.status, self.gyro_rads, self.age_s, self.now_s = "ok", 0.0, 0.0, 0.0

    def try_read(self):
        valid = self.status == "ok"
        gyro = self.gyro_rads if valid else math.nan
        return SimpleNamespace(valid=valid, status=self.status, gyro_rads=(0.0, gyro, 0.0),
                               accel_mps2=(0.0, 0.0, 9.81), t_s=self.now_s - self.age_s)


class Run:
    """Steps a FusionEstimator and a Failsafe the way the control role does, one camera frame a cycle."""

    def __init__(self):
        self.imu = ScriptedImu()
        self.est = FusionEstimator(CFG, self.imu)
        self.failsafe = Failsafe(self.est.max_age_s, lambda: None)
        self.now_s, self.seq = 0.0, 0

    def step(self, angle_rad: float | None, frame_age_s: float = PERIOD):
        """One cycle; ``angle_rad`` None: no new frame. Returns (usable, (angle, rate) or None)."""
        self.now_s += PERIOD
        self.imu.now_s = self.now_s
        if angle_rad is not None:
            self.seq += 1
            self.sample = CameraSample(self.seq, self.now_s - frame_age_s, angle_rad, self.now_s)
        else:
            self.sample.now_s = self.now_s
        age, values = self.est.measure(self.sample, angle_rad is not None, self.now_s, PERIOD)
        usable = self.failsafe.check_values(age, values, max_age_s=self.est.max_age_s)
        return usable, (self.est.accept() if usable else None)


def _fused(run: Run, cycles: int = 20, angle_rad: float = 0.02) -> None:
    for _ in range(cycles):
        usable, _ = run.step(angle_rad)
        assert usable
    assert run.est.mode == "fusion"


@pytest.mark.parametrize("status", ["bus_error", "stuck", "recovering", "reset"])
def test_an_invalid_imu_degrades_to_the_camera_alone_and_fusion_resumes_reseeded(status):
    run = Run()
    _fused(run)
    run.imu.status = status
    usable, (angle, rate) = run.step(0.05)
    assert usable and run.est.mode == "camera_only" and status in run.est.reason
    assert angle == 0.05 and math.isfinite(rate)                 # the camera's own angle, the rate from frames
    assert run.est.max_age_s == CFG.max_estimate_age_s
    for _ in range(9):
        usable, (angle, _) = run.step(0.06)
        assert usable and angle == 0.06
    run.imu.status = "ok"
    usable, (angle, rate) = run.step(0.07)
    assert usable and run.est.mode == "fusion" and run.est.max_age_s == CFG.fusion_max_camera_age_s
    assert angle == pytest.approx(0.07, abs=0.005) and math.isfinite(rate)   # re-seeded from the camera, not NaN
    assert run.est.counters() == {"camera_only_events": 1, "camera_only_cycles": 10, "fusion_resumes": 1}
    assert run.failsafe.lost_events == 0


def test_a_non_finite_or_stale_gyro_never_reaches_the_filter():
    run = Run()
    _fused(run)
    run.imu.status, run.imu.gyro_rads = "ok", math.nan         # valid by the driver's flag, NaN all the same
    usable, _ = run.step(0.02)
    assert usable and run.est.mode == "camera_only" and "non-finite" in run.est.reason
    run.imu.gyro_rads, run.imu.age_s = 0.0, 2 * CFG.max_estimate_age_s   # a reading from long ago
    usable, _ = run.step(0.02)
    assert usable and run.est.mode == "camera_only" and "stale" in run.est.reason
    run.imu.age_s = 0.0
    usable, (angle, _) = run.step(0.02)
    assert usable and run.est.mode == "fusion" and math.isfinite(angle)


def test_camera_only_is_judged_at_the_camera_age_limit_where_fusion_rides_the_gap():
    fusion, degraded = Run(), Run()
    for run in (fusion, degraded):
        _fused(run)
    degraded.imu.status = "bus_error"
    for run in (fusion, degraded):
        assert run.step(0.02)[0]
        for _ in range(4):                    # 50 ms without a new frame: past 35 ms, within 250 ms
            usable, _ = run.step(None)
    assert usable is False and degraded.failsafe.stale_events == 1
    assert fusion.step(None)[0] and fusion.failsafe.lost_events == 0


def test_neither_source_usable_is_a_loss_for_the_failsafe():
    run = Run()
    _fused(run)
    run.imu.status = "bus_error"
    usable, _ = run.step(math.nan)            # the camera marked this frame invalid too
    assert not usable and run.failsafe.nonfinite_events == 1
    run.imu.status = "ok"                     # the IMU back, but no camera angle to seed the filter from
    usable, _ = run.step(math.nan)
    assert not usable and run.est.mode == "camera_only"
    usable, (angle, _) = run.step(0.03)
    assert usable and run.est.mode == "fusion" and angle == pytest.approx(0.03, abs=0.005)
