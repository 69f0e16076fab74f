"""The real-time clock mode: tickers paced by the wall clock, one time axis across processes."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from hil_sim.clock import RealTimeClock, SimClock

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_tickers_fire_in_order_at_their_times_scaled_by_rate():
    clock = RealTimeClock(rate=20.0)  # 20x faster than real time: 1 s simulated in 50 ms
    fired = []
    clock.add_ticker(0.1, lambda t: fired.append(("a", t)))
    clock.add_ticker(0.25, lambda t: fired.append(("b", t)))
    t0 = time.monotonic()
    clock.sleep(1.0)
    wall = time.monotonic() - t0
    assert [n for n, _ in fired].count("a") == 10 and [n for n, _ in fired].count("b") == 4
    assert [t for _, t in fired] == sorted(t for _, t in fired)
    assert wall >= 1.0 / 20.0 - 1e-3
    assert clock.now() >= 1.0


def test_same_ticker_schedule_as_the_sim_clock():
    sim, rt = SimClock(), RealTimeClock(rate=50.0)
    log_sim, log_rt = [], []
    for clock, log in ((sim, log_sim), (rt, log_rt)):
        clock.add_ticker(0.01, lambda t, log=log: log.append(round(t, 9)), first_s=0.01)
        clock.add_ticker(0.03, lambda t, log=log: log.append(-round(t, 9)), first_s=0.03)
    sim.sleep_until(0.3)
    rt.sleep_until(0.3)
    assert log_sim == log_rt


def test_child_process_shares_the_time_axis():
    clock = RealTimeClock()
    code = "import sys; from hil_sim.clock import RealTimeClock; print(RealTimeClock(epoch_s=float(sys.argv[1])).now())"
    env = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", "")}
    before = clock.now()
    out = subprocess.run([sys.executable, "-c", code, repr(clock.epoch_s)], capture_output=True, text=True, env=env, check=True)
    after = clock.now()
    assert before <= float(out.stdout) <= after


def test_rate_must_be_positive():
    with pytest.raises(ValueError):
        RealTimeClock(rate=0)


def test_lockstep_imu_run_is_identical_twice():
    """Seeded noise on a SimClock: the same closed loop gives bit-identical samples every run."""
    import numpy as np

    from edge.drivers.mpu6050 import MPU6050
    from hil_sim.devices.i2c import VirtualMPU6050, VirtualSMBus
    from hil_sim.faults import Fault, FaultSchedule

    def run():
        clock = SimClock()
        faults = FaultSchedule([Fault("i2c_error_rate", 0.2, 0.5, magnitude=0.2)], seed=5)
        chip = VirtualMPU6050(lambda t: (np.array([0.0, np.sin(t), 9.8]), np.array([0.0, 0.0, np.cos(3 * t)])), clock, seed=2, faults=faults)
        imu = MPU6050(VirtualSMBus({0x68: chip}), clock=clock, sample_rate_hz=200)
        out = []
        for _ in range(200):
            clock.sleep(0.005)
            s = imu.try_read()
            out.append(repr((s.status, s.accel_mps2.tolist(), s.gyro_rads.tolist())))  # repr: NaN == NaN
        return out

    first, second = run(), run()
    assert first == second
