"""Virtual devices against a stateful plant that, like hil_sim.plants, answers only about its present
(within two steps of its last step) and raises otherwise."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest

from edge.drivers.camera import Camera
from edge.drivers.can_source import CanSource
from edge.drivers.mpu6050 import MPU6050
from hil_sim.clock import SimClock
from hil_sim.devices.camera import VirtualCamera
from hil_sim.devices.can_node import VirtualCanNode, load_vehicle_db, vehicle_mapping
from hil_sim.devices.i2c import VirtualMPU6050, VirtualSMBus

G = 9.80665


class SwingPlant:
    """θ(t) = A sin(ωt) integrated step by step; its outputs exist only for the current step."""

    def __init__(self, clock, step_s=0.001):
        self.t_s = clock.now()
        self.step_s = step_s
        self.theta = 0.0
        clock.add_ticker(step_s, self.advance_to)

    def advance_to(self, t_s):
        self.t_s = t_s
        self.theta = 0.3 * math.sin(2.0 * t_s)

    def rate(self, t_s):
        return 0.6 * math.cos(2.0 * t_s)

    def _check(self, t_s):
        if abs(t_s - self.t_s) > 2 * self.step_s + 1e-9:
            raise RuntimeError(f"asked about t={t_s:.4f} s, the plant is at {self.t_s:.4f} s")

    def imu_truth(self, t_s):
        self._check(t_s)
        return np.array([-G * math.sin(self.theta), 0.0, G * math.cos(self.theta)]), np.array([0.0, self.rate(self.t_s), 0.0])

    def pose(self, t_s):
        self._check(t_s)
        return {"angle_rad": self.theta}

    def can_signals(self, t_s):
        self._check(t_s)
        return {"ax_mps2": self.theta, "ay_mps2": 0.0, "roll_rate_rads": 0.0, "yaw_rate_rads": 0.0, "road_wheel_angle_rad": 0.0, "vx_mps": 10.0}


def test_imu_with_long_dlpf_delay_and_fifo_never_asks_the_past():
    clock = SimClock()
    plant = SwingPlant(clock)
    chip = VirtualMPU6050(plant.imu_truth, clock, noise=0.0)
    imu = MPU6050(VirtualSMBus({0x68: chip}), clock=clock, dlpf_cfg=6, sample_rate_hz=100, stuck_after=0)
    errs = []
    for _ in range(100):
        clock.sleep(0.01)
        s = imu.read()
        t = round(clock.now(), 6)
        errs.append(s.gyro_rads[1] - plant.rate(t - 0.0186))  # the datasheet's 18.6 ms gyro delay
    assert max(abs(e) for e in errs) < 2e-3
    imu.enable_fifo()
    clock.sleep(0.2)
    batch = imu.read_fifo()
    assert not batch.overflowed and len(batch.t_s) >= 19


def test_camera_read_slower_than_its_rate_never_asks_the_past():
    clock = SimClock()
    plant = SwingPlant(clock)
    cam = Camera(VirtualCamera(plant.pose, clock, size=32, fps=100), period_s=0.01, clock=clock)
    for _ in range(20):
        clock.sleep(0.03)
        assert cam.read().valid


def test_can_node_asks_the_plant_at_tick_times():
    clock = SimClock()
    plant = SwingPlant(clock)
    db = load_vehicle_db()
    mapping = vehicle_mapping("van")
    with can.Bus(interface="virtual", channel="sp") as node_bus, can.Bus(interface="virtual", channel="sp") as app_bus:
        node = VirtualCanNode(node_bus, db, plant.can_signals, clock, messages=["VAN_IMU", "VAN_CHASSIS"], signal_map=mapping)
        src = CanSource(app_bus, db, mapping, clock=clock)
        clock.sleep(0.5)
        src.poll()
        assert src.value("ax_mps2").value == pytest.approx(0.3 * math.sin(2.0 * 0.5), abs=1e-3)
        assert node.sent == 50


def test_can_node_takes_a_batched_plant_without_time_argument():
    clock = SimClock()
    db = load_vehicle_db()
    mapping = vehicle_mapping("van")
    runs = {"ax_mps2": np.array([0.1, 0.2, 0.3]), "ay_mps2": np.array([0.0, -1.0, 0.0]), "roll_rate_rads": np.zeros(3),
            "yaw_rate_rads": np.zeros(3), "road_wheel_angle_rad": np.zeros(3), "vx_mps": np.array([5.0, 6.0, 7.0])}
    with can.Bus(interface="virtual", channel="bp") as node_bus, can.Bus(interface="virtual", channel="bp") as app_bus:
        node = VirtualCanNode(node_bus, db, lambda: runs, clock, messages=["VAN_IMU", "VAN_CHASSIS"], signal_map=mapping, batch_index=1)
        src = CanSource(app_bus, db, mapping, clock=clock)
        clock.sleep(0.05)
        src.poll()
        assert src.value("ay_mps2").value == pytest.approx(-1.0) and src.value("vx_mps").value == pytest.approx(6.0)
        assert node.sent == 4
