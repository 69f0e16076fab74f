"""The camera angle's variance through the balancer: the inference role publishes the model's own
variance (or the fixed default for a model without one), the fusion Kalman filter weighs each camera
angle by it, and an angle less sure than ``camera_max_sigma_rad`` is no measurement."""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from edge.apps.balancer import BalancerConfig
from edge.apps.balancer.estimators import FusionEstimator
from edge.apps.balancer.inference import InferenceRole, variance_output_for


@dataclass
class FakeSample:
    """What a SlotReader sample offers the estimators: seq, stamp, fields by name."""

    seq: int
    stamp_s: float
    fields: dict

    def __getitem__(self, name):
        return self.fields[name]


class StillImu:
    """An MPU-6050 reading held still: zero rate, level."""

    def try_read(self):
        return SimpleNamespace(valid=True, gyro_rads=(0.0, 0.0, 0.0), accel_mps2=(0.0, 0.0, 9.81), t_s=0.0)


def _fused_after(second_angle_rad: float, second_variance_rad2: float, config: BalancerConfig) -> tuple[float, int]:
    est = FusionEstimator(config, StillImu())
    first = FakeSample(1, 0.0, {"angle_rad": 0.0, "angle_var_rad2": math.radians(1.0) ** 2})
    est.measure(first, True, 0.0, 0.01)
    second = FakeSample(2, 0.01, {"angle_rad": second_angle_rad, "angle_var_rad2": second_variance_rad2})
    est.measure(second, True, 0.01, 0.01)
    return est.accept()[0], est.unsure_frames


def test_fusion_weighs_each_camera_angle_by_its_own_variance():
    cfg = BalancerConfig(estimator="fusion")
    sure, _ = _fused_after(0.1, math.radians(0.5) ** 2, cfg)
    unsure, _ = _fused_after(0.1, math.radians(6.0) ** 2, cfg)
    assert 0.0 < unsure < sure < 0.1          # both pulled towards the new angle, the sure one much further
    assert sure > 0.05 and unsure < 0.03


def test_fusion_ignores_a_camera_angle_less_sure_than_the_limit():
    cfg = BalancerConfig(estimator="fusion")
    beyond = (1.01 * cfg.camera_max_sigma_rad) ** 2
    angle, unsure = _fused_after(0.1, beyond, cfg)
    assert angle == pytest.approx(0.0, abs=1e-9) and unsure == 1   # the gyro carried it: still level


@dataclass
class Frame:
    seq: int
    t_s: float
    image: np.ndarray
    valid: bool = True
    status: str = "ok"


class OneFrameCamera:
    def __init__(self):
        self.frame = Frame(1, 0.0, np.zeros((4, 4, 3), np.uint8))

    def read(self):
        return self.frame


class Writer:
    def __init__(self):
        self.rows = []

    def write(self, **fields):
        self.rows.append(fields)
        return len(self.rows)


def _spec(name, unit):
    return SimpleNamespace(name=name, units=[unit])


class TwoOutputModel:
    """A model with (angle rad, log-variance ln(rad²)) outputs, as the export recipe's variance bundle."""

    outputs = (_spec("lean_rad", "rad"), _spec("lean_log_variance", "ln(rad^2)"))

    def __call__(self, x):
        return np.array([[0.05]], np.float32), np.array([[math.log(0.02 ** 2)]], np.float32)


class OneOutputModel:
    outputs = (_spec("lean_rad", "rad"),)

    def __call__(self, x):
        return np.array([[0.05]], np.float32)


def _published(model, **kwargs) -> dict:
    writer = Writer()
    role = InferenceRole(OneFrameCamera(), model, writer, preprocessor=lambda image: image, output_scale=1.0,
                         clock=SimpleNamespace(now=lambda: 0.001), **kwargs)
    role.publish(role.poll())
    return writer.rows[-1]


def test_the_inference_role_publishes_the_models_variance():
    assert variance_output_for(TwoOutputModel()) == (1, True)
    row = _published(TwoOutputModel())
    assert row["angle_rad"] == pytest.approx(0.05, rel=1e-6)
    assert row["angle_var_rad2"] == pytest.approx(0.02 ** 2, rel=1e-5)


def test_a_model_without_a_variance_output_keeps_the_fixed_variance():
    assert variance_output_for(OneOutputModel()) is None
    cfg = BalancerConfig()
    assert _published(OneOutputModel())["angle_var_rad2"] == pytest.approx(cfg.kalman_r_camera_rad2)
    assert _published(OneOutputModel(), default_variance_rad2=1e-3)["angle_var_rad2"] == pytest.approx(1e-3)
