"""MPU-6050 driver edges found by mutation testing: the calibration's bounds, cadence and rollback, and
the FIFO's count above 255 bytes, a zero-sample drain, the empty batch's shapes and the read counter."""

from __future__ import annotations

import numpy as np
import pytest

from tests.drivers.test_mpu6050 import G, make, tilt_truth


def test_calibration_takes_ten_samples_at_the_sample_rate():
    imu, _, _, clock = make(tilt_truth(0, 0, (0.02, -0.01, 0.03)), chip_kwargs={"noise": 0.0}, sample_rate_hz=200)
    start_s = clock.now()
    bias = imu.calibrate_gyro(n_samples=10, max_std_rads=1e-9)  # the smallest count; a constant rate: std ~0
    assert clock.now() - start_s == pytest.approx(10 / 200, abs=1 / 200)
    np.testing.assert_allclose(bias, (0.02, -0.01, 0.03), atol=2 * np.radians(250 / 32768))
    np.testing.assert_allclose(imu.gyro_bias_rads, bias)


def test_a_calibration_interrupted_by_a_failing_read_restores_the_previous_bias():
    imu, _, _, _ = make(tilt_truth(0, 0), chip_kwargs={"noise": 0.0}, sample_rate_hz=200)
    previous = np.array([0.1, 0.2, 0.3])
    imu.gyro_bias_rads = previous
    read, calls = imu.read, []

    def failing_read():
        calls.append(1)
        if len(calls) == 5:
            raise OSError(121, "Remote I/O error")
        return read()

    imu.read = failing_read
    with pytest.raises(OSError):
        imu.calibrate_gyro(n_samples=20)
    np.testing.assert_array_equal(imu.gyro_bias_rads, previous)


def _fifo_with(seconds: float):
    def ramp(t):
        return np.array([0.0, 0.0, G]), np.array([0.0, 0.0, t])

    imu, chip, bus, clock = make(ramp, chip_kwargs={"noise": 0.0}, sample_rate_hz=200, dlpf_cfg=1)
    imu.enable_fifo()
    clock.sleep(seconds)
    return imu, bus


def test_a_fifo_count_above_255_bytes_is_read_whole_and_counted():
    imu, bus = _fifo_with(0.15)  # about 30 packets: 360 bytes, the count's high byte is 1
    count_h, count_l = bus.read_i2c_block_data(0x68, 0x72, 2)
    waiting = (count_h << 8 | count_l) // 12
    assert count_h >= 1 and waiting >= 25
    before = imu.stats.reads
    batch = imu.read_fifo()
    assert len(batch.t_s) == waiting and batch.gyro_rads.shape == (waiting, 3)
    assert imu.stats.reads - before == waiting


def test_a_zero_sample_drain_reads_nothing_and_leaves_the_fifo():
    imu, bus = _fifo_with(0.05)
    batch = imu.read_fifo(max_samples=0)
    assert batch.t_s.shape == (0,) and batch.accel_mps2.shape == (0, 3) and not batch.overflowed
    assert len(imu.read_fifo().t_s) >= 9


def test_an_overflow_returns_an_empty_batch_of_the_usual_shapes():
    imu, _ = _fifo_with(1.0)  # 200 packets > 1024 bytes
    batch = imu.read_fifo()
    assert batch.overflowed
    assert batch.t_s.shape == (0,) and batch.accel_mps2.shape == (0, 3) and batch.gyro_rads.shape == (0, 3)


def test_a_failed_read_is_a_whole_invalid_sample_numbered_and_counted():
    from edge.errors import OperationError
    from hil_sim.clock import SimClock
    from hil_sim.faults import Fault, FaultSchedule

    clock = SimClock()
    faults = FaultSchedule([Fault("sensor_off", onset_s=0.5, duration_s=0.1, target="imu")])
    imu, _, _, _ = make(tilt_truth(0, 0), clock=clock, chip_kwargs={"faults": faults}, retries=0)
    clock.sleep_until(0.45)
    good = imu.try_read()
    invalid_before = imu.stats.invalid
    clock.sleep_until(0.55)
    with pytest.raises(OperationError):
        imu.read()  # raises: numbers no sample
    bad = imu.try_read()
    assert bad.status == "bus_error" and bad.valid is False and bad.seq == good.seq + 1
    assert bad.t_s == clock.now() and "Errno 121" in bad.error  # the bus's own errno, passed on
    assert bad.accel_mps2.shape == bad.gyro_rads.shape == (3,) and np.isnan(bad.gyro_rads).all()
    assert np.isnan(bad.temp_c)
    assert imu.stats.invalid == invalid_before + 1
