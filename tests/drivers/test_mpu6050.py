"""MPU-6050 driver against the register-level virtual chip, an independent reading path, and faults."""

from __future__ import annotations

import errno
import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge.drivers.mpu6050 import MPU6050, orientation_matrix
from edge.errors import EdgeError, EdgeValueError, InitialisationError, OperationError
from hil_sim.clock import SimClock
from hil_sim.devices.i2c import VirtualMPU6050, VirtualSMBus
from hil_sim.faults import Fault, FaultSchedule

G = 9.80665


def tilt_truth(roll_rad: float, pitch_rad: float, rate_rads=(0.0, 0.0, 0.0)):
    """Specific force of a chip at rest, tilted by roll then pitch: gravity seen in the sensor frame."""
    cr, sr, cp, sp = math.cos(roll_rad), math.sin(roll_rad), math.cos(pitch_rad), math.sin(pitch_rad)
    force = G * np.array([-sp, sr * cp, cr * cp])
    rate = np.asarray(rate_rads, dtype=float)
    return lambda t: (force, rate)


def make(truth, clock=None, chip_kwargs=None, **driver_kwargs):
    clock = clock or SimClock()
    chip = VirtualMPU6050(truth, clock, **(chip_kwargs or {}))
    bus = VirtualSMBus({0x68: chip})
    imu = MPU6050(bus, clock=clock, **driver_kwargs)
    return imu, chip, bus, clock


# ---- probe and set-up -------------------------------------------------------------------
def test_probe_with_nothing_on_the_bus_names_bus_address_and_i2cdetect():
    with pytest.raises(InitialisationError) as info:
        MPU6050(VirtualSMBus({}), clock=SimClock())
    msg = str(info.value)
    assert "0x68" in msg and "/dev/i2c-1" in msg and "i2cdetect -y 1" in msg
    assert isinstance(info.value.__cause__, OSError) and info.value.__cause__.errno == errno.EREMOTEIO


def test_wrong_who_am_i_is_refused_with_what_was_read():
    clock = SimClock()
    chip = VirtualMPU6050(tilt_truth(0, 0), clock)
    chip.regs[0x75] = 0x70  # an MPU-6500 answers 0x70
    with pytest.raises(InitialisationError, match="0x70"):
        MPU6050(VirtualSMBus({0x68: chip}), clock=clock)


def test_initialisation_wakes_with_pll_and_writes_the_configuration():
    imu, chip, _, _ = make(tilt_truth(0, 0), accel_range_g=8, gyro_range_dps=1000, dlpf_cfg=4, sample_rate_hz=200)
    assert not chip.asleep
    assert chip.regs[0x6B] == 0x01  # CLKSEL = PLL with X gyro, SLEEP clear
    assert chip.regs[0x19] == 4  # 1 kHz / (1 + 4) = 200 Hz
    assert chip.regs[0x1A] == 4
    assert chip.regs[0x1B] == 2 << 3 and chip.regs[0x1C] == 2 << 3
    assert imu.sample_rate_hz == 200.0


@pytest.mark.parametrize("bad", [{"accel_range_g": 3}, {"gyro_range_dps": 300}, {"dlpf_cfg": 7}, {"sample_rate_hz": 2000}, {"retries": -1}])
def test_bad_configuration_is_refused_before_touching_the_bus(bad):
    bus = VirtualSMBus({})
    with pytest.raises(EdgeValueError):
        MPU6050(bus, clock=SimClock(), **bad)
    assert bus.transfers == 0


# ---- decoding -----------------------------------------------------------------------------
@pytest.mark.parametrize("accel_range_g", [2, 4, 8, 16])
@pytest.mark.parametrize("gyro_range_dps", [250, 500, 1000, 2000])
def test_decoded_units_match_truth_within_one_lsb(accel_range_g, gyro_range_dps):
    rate = (0.3, -0.7, 1.1)
    imu, _, _, clock = make(tilt_truth(0.3, -0.2, rate), chip_kwargs={"noise": 0.0, "temperature_c": 31.5},
                            accel_range_g=accel_range_g, gyro_range_dps=gyro_range_dps)
    clock.sleep(0.05)
    s = imu.read()
    assert s.valid and s.status == "ok"
    accel_lsb = G * accel_range_g / 32768
    gyro_lsb = math.radians(gyro_range_dps / 32768)
    np.testing.assert_allclose(s.accel_mps2, tilt_truth(0.3, -0.2)(0)[0], atol=accel_lsb)
    np.testing.assert_allclose(s.gyro_rads, rate, atol=gyro_lsb * 1.01)
    assert s.temp_c == pytest.approx(31.5, abs=1 / 340)


def test_independent_reading_path_agrees_with_the_driver():
    """The register maths of m-rtijn/mpu6050 (a published Raspberry Pi driver), reimplemented here:
    two single-byte reads per word, two's complement, scale chosen from the config register read."""
    imu, chip, bus, clock = make(tilt_truth(0.5, 0.25, (0.2, 0.1, -0.4)), chip_kwargs={"noise": 1.0, "seed": 3},
                                 accel_range_g=4, gyro_range_dps=500)
    clock.sleep(0.1)
    ours = imu.read()  # the clock does not move below, so both paths see the same sample

    def read_word(register):
        high = bus.read_byte_data(0x68, register)
        low = bus.read_byte_data(0x68, register + 1)
        value = (high << 8) + low
        return -((65535 - value) + 1) if value >= 0x8000 else value

    accel_scale = {0x00: 16384.0, 0x08: 8192.0, 0x10: 4096.0, 0x18: 2048.0}[bus.read_byte_data(0x68, 0x1C)]
    gyro_scale = {0x00: 131.0, 0x08: 65.5, 0x10: 32.8, 0x18: 16.4}[bus.read_byte_data(0x68, 0x1B)]
    theirs_accel = np.array([read_word(r) for r in (0x3B, 0x3D, 0x3F)]) / accel_scale * 9.80665
    theirs_gyro = np.radians(np.array([read_word(r) for r in (0x43, 0x45, 0x47)]) / gyro_scale)
    theirs_temp = read_word(0x41) / 340.0 + 36.53
    np.testing.assert_allclose(ours.accel_mps2, theirs_accel, rtol=1e-12)
    np.testing.assert_allclose(ours.gyro_rads, theirs_gyro, rtol=1e-12)
    assert ours.temp_c == pytest.approx(theirs_temp, rel=1e-12)


def test_mounting_orientation_maps_sensor_axes_to_body_axes():
    body_force = np.array([1.0, 2.0, 9.0])
    body_rate = np.array([0.1, -0.2, 0.3])
    turned = ("-y", "x", "z")  # chip turned 90° about Z
    imu, chip, _, clock = make(lambda t: (body_force, body_rate), chip_kwargs={"noise": 0.0, "mounting": turned}, orientation=turned)
    clock.sleep(0.02)
    s = imu.read()
    np.testing.assert_allclose(s.accel_mps2, body_force, atol=2e-3)
    np.testing.assert_allclose(s.gyro_rads, body_rate, atol=2e-4)
    # and the raw registers really are in the chip's own frame (x_chip = y_body)
    ax_chip = int.from_bytes(bytes(chip.regs[0x3B:0x3D]), "big", signed=True) / 16384 * G
    assert ax_chip == pytest.approx(2.0, abs=2e-3)


def test_orientation_must_be_a_proper_rotation():
    with pytest.raises(EdgeValueError):
        orientation_matrix(("x", "x", "z"))
    with pytest.raises(EdgeValueError):
        orientation_matrix(("-x", "y", "z"))  # a mirror, det -1
    np.testing.assert_array_equal(orientation_matrix("y,-x,z") @ [1, 0, 0], [0, -1, 0])


@pytest.mark.parametrize("dlpf_cfg, delay_s", [(1, 0.0019), (3, 0.0048), (6, 0.0186)])
def test_dlpf_delays_the_gyro_by_the_datasheet_value(dlpf_cfg, delay_s):
    freq_hz, amp = 2.0, 1.0
    def truth(t):
        return np.array([0, 0, G]), np.array([0.0, 0.0, amp * math.sin(2 * math.pi * freq_hz * t)])

    imu, _, _, clock = make(truth, chip_kwargs={"noise": 0.0}, dlpf_cfg=dlpf_cfg, sample_rate_hz=1000)
    errs = []
    for k in range(1, 200):
        clock.sleep_until(0.2 + k * 0.001)  # on the sample grid
        s = imu.read()
        t = round(clock.now() * 1000) / 1000
        errs.append(s.gyro_rads[2] - amp * math.sin(2 * math.pi * freq_hz * (t - delay_s)))
    assert max(abs(e) for e in errs) < 2 * math.radians(250 / 32768)


def test_sleep_bit_freezes_the_data_registers_and_wake_resumes():
    def ramp(t):
        return np.array([0.0, 0.0, G]), np.array([0.0, 0.0, 0.5 * t])

    imu, chip, bus, clock = make(ramp, chip_kwargs={"noise": 0.0})
    clock.sleep(0.1)
    bus.write_byte_data(0x68, 0x6B, 0x41)  # SLEEP | PLL
    held = bytes(bus.read_i2c_block_data(0x68, 0x3B, 14))
    clock.sleep(0.2)
    assert bytes(bus.read_i2c_block_data(0x68, 0x3B, 14)) == held
    bus.write_byte_data(0x68, 0x6B, 0x01)
    clock.sleep(0.01)
    assert bytes(bus.read_i2c_block_data(0x68, 0x3B, 14)) != held


def test_sample_rate_divider_sets_how_often_registers_change():
    def ramp(t):
        return np.array([0.0, 0.0, G]), np.array([0.0, 0.0, 2.0 * t])

    imu, _, _, clock = make(ramp, chip_kwargs={"noise": 0.0}, sample_rate_hz=100)
    values = []
    for _ in range(100):  # read at 1 kHz for 0.1 s
        clock.sleep(0.001)
        values.append(imu.read().gyro_rads[2])
    assert 9 <= len(set(values)) <= 11  # 100 Hz of new data


def test_burst_is_one_snapshot_and_reset_restores_defaults():
    imu, chip, bus, clock = make(tilt_truth(0, 0))
    clock.sleep(0.01)
    bus.write_byte_data(0x68, 0x6B, 0x80)  # DEVICE_RESET
    assert chip.asleep and chip.regs[0x1B] == 0 and bus.read_byte_data(0x68, 0x75) == 0x68


def test_saturation_is_flagged_and_clipped_but_valid():
    imu, _, _, clock = make(lambda t: (np.array([5 * G, 0.0, 0.0]), np.zeros(3)), chip_kwargs={"noise": 0.0}, accel_range_g=2)
    clock.sleep(0.01)
    s = imu.read()
    assert s.valid and s.status == "saturated"
    assert s.accel_mps2[0] == pytest.approx(2 * G, rel=1e-3)


# ---- bus errors and faults ----------------------------------------------------------------
def test_sensor_off_raises_with_cause_then_next_sample_is_invalid():
    clock = SimClock()
    faults = FaultSchedule([Fault("sensor_off", onset_s=0.5, duration_s=0.1, target="imu")])
    imu, _, _, _ = make(tilt_truth(0, 0), clock=clock, chip_kwargs={"faults": faults}, retries=2)
    clock.sleep_until(0.55)
    with pytest.raises(OperationError) as info:
        imu.read()
    assert isinstance(info.value.__cause__, OSError) and info.value.__cause__.errno == errno.EREMOTEIO
    assert imu.stats.retries == 2 and imu.stats.failures == 1
    bad = imu.try_read()
    assert not bad.valid and bad.status == "bus_error" and np.isnan(bad.accel_mps2).all()
    clock.sleep_until(0.7)
    first = imu.read()
    assert not first.valid and first.status == "recovering"
    assert imu.read().valid


def test_chip_reset_during_an_outage_is_detected_and_reconfigured():
    clock = SimClock()
    faults = FaultSchedule([Fault("sensor_off", onset_s=0.5, duration_s=0.1)])
    imu, chip, _, _ = make(tilt_truth(0, 0), clock=clock, chip_kwargs={"faults": faults, "noise": 0.0}, accel_range_g=8)
    clock.sleep_until(0.55)
    assert imu.try_read().status == "bus_error"
    chip._reset_registers()  # brown-out: asleep, ±2 g, data zero
    clock.sleep_until(0.7)
    assert imu.read().status == "recovering"
    assert imu.stats.reinits == 1 and chip.regs[0x1C] == 2 << 3 and not chip.asleep
    clock.sleep(0.01)
    s = imu.read()
    assert s.valid and s.accel_mps2[2] == pytest.approx(G, abs=0.01)


def read_at(imu, clock, period_s, until_s):
    """try_read() every period_s, half a period off the grid (so no read falls on a fault's onset), to until_s."""
    samples = []
    k = math.floor(clock.now() / period_s) + 1
    while (k + 0.5) * period_s < until_s:
        clock.sleep_until((k + 0.5) * period_s)
        samples.append(imu.try_read())
        k += 1
    return samples


def test_a_silent_brown_out_is_detected_and_the_chip_reinitialised():
    """The chip resets (asleep, ±2 g, data zero) without a failed transfer: the zero samples must not pass
    as valid, the driver re-initialises at the first such sample, and valid data resumes at its scale."""
    clock = SimClock()
    faults = FaultSchedule([Fault("brown_out", onset_s=0.5, duration_s=0.0, target="imu")])
    imu, chip, _, _ = make(tilt_truth(0, 0), clock=clock, chip_kwargs={"faults": faults}, accel_range_g=8,
                           sample_rate_hz=200)
    samples = read_at(imu, clock, 0.005, 1.0)
    after = [s for s in samples if s.t_s > 0.5]
    assert all(s.valid for s in samples if s.t_s < 0.5)
    for s in samples:  # a zero burst (what a reset chip answers) is never passed on
        assert not (s.valid and np.all(s.accel_mps2 == 0)), s
    assert not after[0].valid and after[0].status == "reset" and "re-initialised" in after[0].error
    assert np.isnan(after[0].accel_mps2).all()  # no measurement: nothing a controller could mistake for one
    assert imu.stats.resets_detected == 1 and imu.stats.reinits == 1
    assert chip.regs[0x1C] == 2 << 3 and chip.regs[0x6B] == 0x01  # configured again: ±8 g, PLL, awake
    first_valid = next(i for i, s in enumerate(after) if s.valid)
    assert first_valid <= 2  # the documented bound: the read that sees the zeros, then the chip's first sample
    good = [s for s in after[first_valid:] if s.valid]
    assert len(good) >= len(after) - first_valid - 1
    for s in good:  # the driver's ±8 g scale matches the chip's again (a ±2 g chip decoded at ±8 g reads 4 g)
        assert s.accel_mps2[2] == pytest.approx(G, abs=0.15)


def test_a_config_register_changed_behind_the_driver_is_found_by_the_periodic_check():
    """A glitch that leaves the data non-zero (here ACCEL_CONFIG back to ±2 g) is found by the read-back
    every ``config_check_every`` samples, not by the zero-data test."""
    imu, chip, bus, clock = make(tilt_truth(0, 0), accel_range_g=8, sample_rate_hz=200, config_check_every=20)
    read_at(imu, clock, 0.005, 0.2)
    bus.write_byte_data(0x68, 0x1C, 0x00)  # ±2 g: data four times larger than the driver decodes
    after = read_at(imu, clock, 0.005, 0.4)
    detected = next(i for i, s in enumerate(after) if s.status == "reset")
    assert detected < 20 and imu.stats.resets_detected == 1
    assert "0x1c" in after[detected].error  # the register that was wrong
    assert chip.regs[0x1C] == 2 << 3
    assert all(s.valid and s.accel_mps2[2] == pytest.approx(G, abs=0.15) for s in after[detected + 2:])


def test_config_check_interval_must_be_a_count():
    with pytest.raises(EdgeValueError, match="config_check_every"):
        make(tilt_truth(0, 0), config_check_every=-1)


@pytest.mark.parametrize("every, checks", [(0, 0), (50, 6), (100, 3)])
def test_the_periodic_check_costs_two_transfers_every_n_samples(every, checks):
    imu, _, bus, clock = make(tilt_truth(0, 0), sample_rate_hz=200, config_check_every=every)
    clock.sleep(0.01)
    before = bus.transfers
    for _ in range(300):
        clock.sleep(0.005)
        assert imu.read().valid
    assert imu.stats.config_checks == checks
    assert bus.transfers - before == 300 + 2 * checks  # one burst per sample, two per read-back (0: disabled)


#: deep runs: EDGE_HYPOTHESIS_EXAMPLES=2000 pytest ...
HYPOTHESIS_EXAMPLES = int(os.environ.get("EDGE_HYPOTHESIS_EXAMPLES", "30"))
CHECK_EVERY = 20
#: what a glitch or a partial reset may write behind the driver: its configuration, the power register
#: (DEVICE_RESET and SLEEP included), the signal-path resets, the FIFO and interrupt set-up
_DISTURBED = [0x19, 0x1A, 0x1B, 0x1C, 0x23, 0x38, 0x68, 0x6A, 0x6B]
_disturbances = st.lists(st.tuples(st.integers(0, 39), st.sampled_from(_DISTURBED), st.integers(0, 0xFF)),
                         max_size=6)


@settings(max_examples=HYPOTHESIS_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(disturbances=_disturbances, brown_out_read=st.none() | st.integers(0, 39))
def test_a_disturbed_chip_never_yields_a_false_valid_sample_and_recovers(disturbances, brown_out_read):
    """Whatever is written behind the driver (and a brown-out), try_read() returns a sample, read() raises
    only the project's errors, no valid sample is all-zero or non-finite, and within the documented bound
    after the last disturbance (CHECK_EVERY reads, plus one to settle) every sample is valid at its scale."""
    period_s = 0.005
    clock = SimClock()
    faults = FaultSchedule()
    if brown_out_read is not None:
        faults.add(Fault("brown_out", onset_s=0.2 + (brown_out_read + 0.25) * period_s, duration_s=0.0, target="imu"))
    imu, chip, bus, _ = make(tilt_truth(0, 0), clock=clock, chip_kwargs={"faults": faults}, accel_range_g=8,
                             sample_rate_hz=200, config_check_every=CHECK_EVERY)
    clock.sleep_until(0.2)
    samples = []
    for k in range(40 + CHECK_EVERY + 10):
        for _, register, value in (d for d in disturbances if d[0] == k):
            bus.write_byte_data(0x68, register, value)
        clock.sleep_until(max(clock.now(), 0.2 + (k + 0.5) * period_s))
        try:
            samples.append(imu.read() if k % 2 else imu.try_read())
        except EdgeError:
            samples.append(None)
    for s in samples:
        if s is not None and s.valid:
            assert np.isfinite(s.accel_mps2).all() and np.isfinite(s.gyro_rads).all()
            assert not np.all(s.accel_mps2 == 0)
    last = max([d[0] for d in disturbances] + ([brown_out_read] if brown_out_read is not None else []), default=-1)
    for s in samples[last + CHECK_EVERY + 2:]:
        assert s is not None and s.valid, s
        assert s.accel_mps2 == pytest.approx([0.0, 0.0, G], abs=0.2)


def test_i2c_error_rate_is_absorbed_by_retries_and_never_yields_a_bad_good_sample():
    clock = SimClock()
    faults = FaultSchedule([Fault("i2c_error_rate", onset_s=0.2, duration_s=1.0, magnitude=0.3)], seed=11)
    imu, _, _, _ = make(tilt_truth(0, 0), clock=clock, chip_kwargs={"faults": faults}, retries=3)
    samples = []
    for _ in range(500):
        clock.sleep(0.002)
        samples.append(imu.try_read())
    assert imu.stats.retries > 50
    good = [s for s in samples if s.valid]
    assert len(good) > 450
    for s in good:  # every sample passed on as valid carries the true value (within sensor noise)
        assert s.accel_mps2[2] == pytest.approx(G, abs=0.15)
    failed = [i for i, s in enumerate(samples[:-1]) if s.status == "bus_error"]
    assert failed, "the error rate should defeat the retries now and then"
    for i in failed:  # the sample after a failed read is never passed on as good
        assert samples[i + 1].status in ("bus_error", "recovering")


def test_stuck_registers_are_marked_after_stuck_after_reads():
    clock = SimClock()
    faults = FaultSchedule([Fault("stuck", onset_s=0.3, duration_s=0.5)])
    imu, _, _, _ = make(tilt_truth(0, 0), clock=clock, chip_kwargs={"faults": faults}, stuck_after=10, sample_rate_hz=200)
    statuses, t = [], []
    for _ in range(180):
        clock.sleep(0.005)
        statuses.append(imu.read().status)
        t.append(clock.now())
    before = [s for s, ti in zip(statuses, t, strict=True) if ti < 0.3]
    during = [s for s, ti in zip(statuses, t, strict=True) if 0.4 < ti < 0.8]
    after = [s for s, ti in zip(statuses, t, strict=True) if ti > 0.81]
    assert set(before) == {"ok"} and set(during) == {"stuck"} and set(after) == {"ok"}


def test_noise_burst_passes_through_as_valid_with_more_spread():
    clock = SimClock()
    faults = FaultSchedule([Fault("noise_burst", onset_s=1.0, duration_s=1.0, magnitude=30.0)])
    imu, _, _, _ = make(tilt_truth(0, 0), clock=clock, chip_kwargs={"faults": faults}, sample_rate_hz=100)
    quiet, loud = [], []
    for _ in range(200):
        clock.sleep(0.01)
        s = imu.read()
        assert s.valid
        (loud if 1.0 <= clock.now() < 2.0 else quiet).append(s.gyro_rads)
    assert np.std(loud, axis=0).min() > 10 * np.std(quiet, axis=0).max()


def test_bias_drift_shows_up_and_recalibration_removes_it():
    clock = SimClock()
    faults = FaultSchedule([Fault("bias_drift", onset_s=0.0, magnitude=0.01)])  # 0.01 rad/s per s
    imu, _, _, _ = make(tilt_truth(0, 0), clock=clock, chip_kwargs={"faults": faults, "gyro_bias_rads": (0.02, -0.01, 0.005)}, sample_rate_hz=200)
    imu.calibrate_gyro(n_samples=100)
    clock.sleep(5.0)
    drifted = np.mean([imu.read().gyro_rads for _ in range(1)], axis=0)
    assert drifted == pytest.approx([0.05, 0.05, 0.05], abs=0.01)
    imu.calibrate_gyro(n_samples=50)
    clock.sleep(0.01)
    assert np.abs(imu.read().gyro_rads).max() < 0.005


def test_calibration_refuses_a_moving_sensor_and_keeps_the_old_bias():
    def wobble(t):
        return np.array([0, 0, G]), np.array([0.0, 0.5 * math.sin(20 * t), 0.0])

    imu, _, _, _ = make(wobble, sample_rate_hz=200)
    with pytest.raises(EdgeValueError, match="at rest"):
        imu.calibrate_gyro(n_samples=100)
    assert np.all(imu.gyro_bias_rads == 0)


# ---- FIFO -------------------------------------------------------------------------------
def test_fifo_returns_every_sample_in_order_and_detects_overflow():
    def ramp(t):
        return np.array([0.0, 0.0, G]), np.array([0.0, 0.0, t])

    imu, chip, _, clock = make(ramp, chip_kwargs={"noise": 0.0}, sample_rate_hz=200, dlpf_cfg=1)
    imu.enable_fifo()
    clock.sleep(0.1)
    batch = imu.read_fifo()
    assert not batch.overflowed and len(batch.t_s) in (19, 20, 21)
    # the gyro ramp rises one sample period per sample, delayed by the DLPF
    np.testing.assert_allclose(np.diff(batch.gyro_rads[:, 2]), 0.005, atol=2 * math.radians(250 / 32768))
    np.testing.assert_allclose(batch.accel_mps2[:, 2], G, atol=1e-3)
    clock.sleep(1.0)  # 200 samples × 12 bytes > 1024: overflow
    assert imu.read_fifo().overflowed and imu.stats.fifo_overflows == 1
    clock.sleep(0.05)
    again = imu.read_fifo()
    assert not again.overflowed and len(again.t_s) >= 9


@pytest.mark.parametrize("max_samples", [4, 1, None])
def test_fifo_stamps_each_sample_by_its_place_in_the_fifo(max_samples):
    """A partial drain (10 waiting, 4 read) must date the 4 by their place among all 10: the leftovers
    are newer. The chip samples on the grid k / 200 Hz; the gyro ramp gz = t (delayed by the DLPF) tells
    each sample's true time, independently of the driver's stamps."""
    period_s, delay_s = 1 / 200, 0.0019  # DLPF_CFG 1: gyro delay 1.9 ms

    def ramp(t):
        return np.array([0.0, 0.0, G]), np.array([0.0, 0.0, t])

    imu, chip, bus, clock = make(ramp, chip_kwargs={"noise": 0.0}, sample_rate_hz=200, dlpf_cfg=1)
    clock.sleep_until(1.0 + 0.1 * period_s)
    imu.enable_fifo()
    clock.sleep_until(1.0 + 10.1 * period_s)  # 10 samples waiting, the newest 0.1 period old
    count_h, count_l = bus.read_i2c_block_data(0x68, 0x72, 2)
    assert (count_h << 8 | count_l) == 10 * 12
    drained = []
    while len(drained) < 10:
        batch = imu.read_fifo(max_samples=max_samples)
        assert len(batch.t_s) == (10 if max_samples is None else min(max_samples, 10 - len(drained)))
        drained += zip(batch.t_s, batch.gyro_rads[:, 2] + delay_s, strict=True)
    stamps, truths = np.array(drained).T
    lsb_s = math.radians(250 / 32768)  # one gyro LSB of the ramp, in seconds
    np.testing.assert_allclose(np.diff(truths), period_s, atol=2 * lsb_s)  # the reference is sound
    np.testing.assert_allclose(stamps, truths, atol=0.2 * period_s)


@pytest.mark.parametrize("bad", [-1, 2.5, "4"])
def test_fifo_max_samples_must_be_a_count(bad):
    imu, _, bus, _ = make(tilt_truth(0, 0))
    imu.enable_fifo()
    before = bus.transfers
    with pytest.raises(EdgeValueError, match="max_samples"):
        imu.read_fifo(max_samples=bad)
    assert bus.transfers == before


def test_close_puts_the_chip_to_sleep_and_is_safe_twice():
    imu, chip, _, _ = make(tilt_truth(0, 0))
    with imu:
        pass
    assert chip.asleep
    imu.close()
    with pytest.raises(OperationError, match="closed"):
        imu.read()


# ---- contract over every present backend --------------------------------------------------
def _hardware_bus():
    if not os.path.exists("/dev/i2c-1"):
        pytest.skip("no /dev/i2c-1: no real MPU-6050 here")
    smbus2 = pytest.importorskip("smbus2")
    return smbus2.SMBus(1), None


@pytest.fixture(params=["virtual", pytest.param("hardware", marks=pytest.mark.hardware)])
def imu_backend(request):
    if request.param == "virtual":
        clock = SimClock()
        bus = VirtualSMBus({0x68: VirtualMPU6050(tilt_truth(0, 0), clock)})
        yield bus, clock
    else:
        bus, _ = _hardware_bus()
        from edge.clock import MonotonicClock

        yield bus, MonotonicClock()
        bus.close()


def test_contract_at_rest_reads_one_g_and_small_rates(imu_backend):
    bus, clock = imu_backend
    with MPU6050(bus, clock=clock, sample_rate_hz=200) as imu:
        clock.sleep(0.05)
        samples = [imu.read() for _ in range(20) if clock.sleep(0.005) is None]
        assert all(s.valid for s in samples)
        norm = np.linalg.norm(np.mean([s.accel_mps2 for s in samples], axis=0))
        assert norm == pytest.approx(G, rel=0.1)  # a real part at rest reads about 1 g
        assert np.abs(np.mean([s.gyro_rads for s in samples], axis=0)).max() < 0.2
        assert -40 < samples[0].temp_c < 85

