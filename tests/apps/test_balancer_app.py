"""The balancer app's parts on gpiozero mock pins and a real shared-memory slot, without the plant:
volts → L298N command with break-away, the failsafe's motor stop (stale, non-finite, never written),
the tilt latch and its explicit re-arm, configuration checks, import hygiene."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import pytest

from edge.apps.balancer import SLOT_FIELDS, BalanceController, BalancerConfig, ControlRole, open_control_devices
from edge.control.handoff import SlotReader, SlotWriter
from edge.control.loop import Tick
from edge.errors import EdgeValueError
from hil_sim.clock import SimClock
from hil_sim.devices.gpio import L298NBridge, mock_pin_factory

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


class Bench:
    """Control role on mock pins with a hand-written slot: the test plays the inference process."""

    def __init__(self, **config):
        self.clock = SimClock()
        self.config = BalancerConfig(**config)
        self.factory = mock_pin_factory(self.clock)
        self.devices = open_control_devices(self.config, pin_factory=self.factory, clock=self.clock)
        pins = self.config.pins
        self.bridge = L298NBridge(self.factory, {"left": pins.left_motor, "right": pins.right_motor},
                                  supply_v=self.config.supply_v, drop_v=self.config.bridge_drop_v)
        self.writer = SlotWriter(SLOT_FIELDS, clock=self.clock)
        self.reader = SlotReader(self.writer.name, clock=self.clock, fields=SLOT_FIELDS)
        self.control = ControlRole(self.reader, self.devices, self.config, clock=self.clock)
        self.k = 0
        self.seq = 0

    def publish(self, angle_rad: float, age_s: float = 0.0, variance_rad2: float | None = None) -> None:
        self.seq += 1
        now = self.clock.now()
        variance = self.config.kalman_r_camera_rad2 if variance_rad2 is None else variance_rad2
        self.writer.write_values((angle_rad, self.seq, 0.0, 1e-4, 1e-3, now, variance), stamp_s=now - age_s)

    def step(self) -> None:
        self.clock.advance_to(self.k * self.config.control_period_s)
        now = self.clock.now()
        self.control.step(Tick(self.k, now, now, self.config.control_period_s, 0, self.config.control_period_s))
        self.k += 1

    def modes(self) -> tuple[str, str]:
        return self.bridge.mode("left"), self.bridge.mode("right")

    def close(self) -> None:
        self.devices.close()
        self.reader.close()
        self.writer.close()


@pytest.fixture
def bench():
    b = Bench()
    yield b
    b.close()


def test_requested_voltage_reaches_the_terminals_plus_the_breakaway_voltage():
    b = Bench()
    try:
        ctl = BalanceController(b.config)
        for volts in (0.5, 2.0, -3.0, 6.0):
            cmd = ctl.command(volts)
            b.devices.motors.drive(cmd, cmd)
            terminal = b.bridge.voltage("left")
            assert terminal == pytest.approx(volts + math.copysign(b.config.breakaway_v, volts), abs=1e-9)
        assert ctl.command(0.01) == 0.0                       # inside the zero band: no ±V_ba chatter
        assert ctl.command(100.0) == 1.0 and ctl.command(-100.0) == -1.0
    finally:
        b.close()


def test_no_estimate_yet_keeps_the_motors_braked(bench):
    bench.step()
    assert bench.control.state == "waiting"
    assert bench.modes() == ("brake", "brake")


def test_fresh_estimate_drives_and_stale_one_brakes_in_the_same_cycle(bench):
    bench.publish(math.radians(3))
    t_written = bench.clock.now()
    bench.step()
    assert bench.control.state == "ok" and bench.modes() == ("forward", "forward")   # leaning forward: drive under it
    limit, period = bench.config.max_estimate_age_s, bench.config.control_period_s
    # no new estimate: the cycles go on until the age passes the limit; the first such cycle brakes
    while bench.k * period - t_written <= limit:
        bench.step()
        assert bench.modes() == ("forward", "forward")
    bench.step()
    assert bench.reader.read().age_s > limit
    assert bench.control.state == "lost" and bench.modes() == ("brake", "brake")
    assert bench.control.failsafe.stale_events == 1
    bench.publish(math.radians(1))                           # fresh data: control resumes
    bench.step()
    assert bench.control.state == "ok" and bench.modes() == ("forward", "forward")
    assert bench.control.failsafe.recoveries == 1


def test_non_finite_estimate_brakes_at_once(bench):
    bench.publish(0.02)
    bench.step()
    bench.publish(math.nan)                                  # a frame the camera marked black/corrupt
    bench.step()
    assert bench.control.state == "lost" and bench.modes() == ("brake", "brake")
    assert bench.control.failsafe.nonfinite_events == 1


def test_tilt_beyond_the_limit_latches_until_an_explicit_rearm(bench):
    bench.publish(math.radians(2))
    bench.step()
    bench.publish(math.radians(35))                          # past the 30° limit: it fell
    bench.step()
    assert bench.control.state == "fallen" and bench.modes() == ("brake", "brake")
    for _ in range(20):                                      # upright, fresh estimates: still off
        bench.publish(math.radians(1))
        bench.step()
        assert bench.control.state == "fallen" and bench.modes() == ("brake", "brake")
    bench.control.rearm()
    bench.publish(math.radians(1))
    bench.step()
    assert bench.control.state == "ok" and bench.modes() == ("forward", "forward")
    assert bench.control.fall_count == 1


def test_an_estimate_lost_for_longer_than_max_blind_latches_like_a_fall(bench):
    bench.publish(0.01)
    bench.step()
    blind = bench.config.max_blind_s
    while bench.clock.now() < blind + 0.1:                  # no estimate: lost, then blind too long
        bench.step()
    assert bench.control.state == "fallen" and "no usable estimate" in bench.control.fall_reason
    bench.publish(0.01)                                      # a fresh, upright-looking estimate: still off
    bench.step()
    assert bench.control.state == "fallen" and bench.modes() == ("brake", "brake")


def test_coast_as_the_safe_stop():
    b = Bench(safe_stop="coast")
    try:
        b.step()
        assert b.modes() == ("coast", "coast")
    finally:
        b.close()


def test_telemetry_records_each_cycle_and_each_new_frame(bench):
    for k in range(5):
        bench.publish(0.01 * k, age_s=0.01)
        bench.step()
    bench.step()                                             # no new frame in this cycle
    tel = bench.control.telemetry
    assert tel.n_cycles == 6 and tel.n_frames == 5
    assert list(tel.frames("seq")) == [1, 2, 3, 4, 5]
    # each frame was captured 10 ms before it was written; after the first, written one control period
    # before the cycle that used it (the bench writes between cycles)
    assert tel.frames("frame_to_pwm_s") == pytest.approx([0.01] + [0.01 + bench.config.control_period_s] * 4)


@pytest.mark.parametrize("bad", [dict(estimator="sonar"), dict(safe_stop="explode"), dict(control_period_s=0.0),
                                 dict(max_estimate_age_s=0.005), dict(breakaway_v=20.0), dict(bridge_drop_v=12.0)])
def test_bad_configuration_is_refused(bad):
    with pytest.raises(EdgeValueError):
        BalancerConfig(**bad)


def test_camera_estimator_needs_a_reader_and_imu_estimators_need_an_imu():
    clock = SimClock()
    factory = mock_pin_factory(clock)
    cfg = BalancerConfig(estimator="camera")
    with open_control_devices(cfg, pin_factory=factory, clock=clock) as devices:
        with pytest.raises(EdgeValueError, match="reader"):
            ControlRole(None, devices, cfg, clock=clock)
        with pytest.raises(EdgeValueError, match="MPU-6050"):
            ControlRole(None, devices, cfg.replace(estimator="imu"), clock=clock)


def test_app_module_imports_no_simulator_and_no_optional_library():
    code = (
        "import sys, argparse, edge.apps.balancer, edge.cli.run_cmd, edge.apps.van_estimator\n"
        "edge.cli.run_cmd.add_arguments(argparse.ArgumentParser())  # imports every app's command module\n"
        "bad = [m for m in ('hil_sim', 'cv2', 'gpiozero', 'smbus2', 'matplotlib', 'torch', 'tensorflow', 'ai_edge_litert', 'onnxruntime') if m in sys.modules]\n"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": REPO}, check=True)
    assert out.stdout.strip() == ""


def test_a_camera_angle_less_sure_than_the_limit_stops_the_motors_like_a_stale_one(bench):
    limit = bench.config.camera_max_sigma_rad
    bench.publish(math.radians(3), variance_rad2=(0.9 * limit) ** 2)     # unsure, but inside the limit: drive
    bench.step()
    assert bench.control.state == "ok" and bench.modes() == ("forward", "forward")
    bench.publish(math.radians(3), variance_rad2=(1.1 * limit) ** 2)     # the model cannot tell: no estimate
    bench.step()
    assert bench.control.state == "lost" and bench.modes() == ("brake", "brake")
    assert bench.control.failsafe.stale_events == 1 and bench.control.estimator.unsure_frames == 1
    bench.publish(math.radians(1))                                        # a sure frame again: control resumes
    bench.step()
    assert bench.control.state == "ok" and bench.modes() == ("forward", "forward")
