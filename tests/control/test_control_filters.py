"""Low-pass and complementary filters against analytic responses; the Kalman filter against filterpy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from edge.control.filters import AngleKalmanFilter, ComplementaryFilter, LowPassFilter, accel_tilt_rad, lowpass_alpha
from edge.errors import EdgeValueError


def test_lowpass_step_response_equals_the_analogue_rc_filter_at_the_samples():
    fc, fs = 5.0, 200.0
    lp = LowPassFilter(fc, fs, initial=0.0)
    rc = 1 / (2 * math.pi * fc)
    for n in range(1, 400):
        y = lp.update(1.0)
        assert y == pytest.approx(1 - math.exp(-n / fs / rc), abs=1e-12)


def test_alpha_from_cutoff_and_its_textbook_approximation():
    assert lowpass_alpha(1.0, 100.0) == pytest.approx(1 - math.exp(-2 * math.pi / 100))
    dt, rc = 1 / 1000.0, 1 / (2 * math.pi * 2.0)
    x = dt / rc  # the two agree to first order: relative difference about x/2
    assert lowpass_alpha(2.0, 1000.0) == pytest.approx(dt / (rc + dt), rel=x)
    with pytest.raises(EdgeValueError):
        lowpass_alpha(0.0, 100.0)
    with pytest.raises(EdgeValueError):
        LowPassFilter(alpha=1.5)
    with pytest.raises(EdgeValueError):
        LowPassFilter(5.0)


def test_lowpass_first_sample_initialises_rejects_nan_and_filters_arrays():
    lp = LowPassFilter(alpha=0.5)
    assert lp.value is None and lp.update(4.0) == 4.0
    assert lp.update(float("nan")) == 4.0 and lp.rejected == 1
    assert lp.update(2.0) == 3.0
    arr = LowPassFilter(alpha=0.25)
    arr.update(np.array([0.0, 8.0]))
    out = arr.update(np.array([4.0, np.nan]))
    np.testing.assert_allclose(out, [1.0, 8.0])  # the NaN channel holds, the other one moves
    assert arr.rejected == 1


def test_complementary_filter_analytic_responses():
    tau, dt = 0.5, 0.01
    a = tau / (tau + dt)
    # gyro silent, accelerometer at A: exponential approach theta_n = A + (theta0 - A) a^n
    cf = ComplementaryFilter(tau, initial_angle_rad=0.0)
    for n in range(1, 300):
        theta = cf.update(0.0, 0.2, dt)
        assert theta == pytest.approx(0.2 * (1 - a ** n), abs=1e-12)
    # constant gyro rate w with the accelerometer at 0: steady state a*w*dt/(1-a) = w*tau
    cf = ComplementaryFilter(tau, initial_angle_rad=0.0)
    for _ in range(5000):
        theta = cf.update(0.3, 0.0, dt)
    assert theta == pytest.approx(0.3 * tau, rel=1e-9)
    # first update starts from the accelerometer; a lost accelerometer sample integrates the gyro only
    cf = ComplementaryFilter(tau)
    assert cf.update(1.0, 0.1, dt) == 0.1
    assert cf.update(1.0, float("nan"), dt) == pytest.approx(0.1 + 1.0 * dt) and cf.rejected == 1


def test_accel_tilt():
    g = 9.81
    assert accel_tilt_rad(g * math.sin(0.3), g * math.cos(0.3)) == pytest.approx(0.3)
    assert accel_tilt_rad(0.0, g) == 0.0


def _filterpy_twin(q_angle, q_bias, r_angle, dt, p0=(1.0, 0.1)):
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x = np.zeros((2, 1))
    kf.P = np.diag(p0)
    kf.F = np.array([[1.0, -dt], [0.0, 1.0]])
    kf.B = np.array([[dt], [0.0]])
    kf.Q = np.diag([q_angle, q_bias]) * dt
    kf.H = np.array([[1.0, 0.0]])
    kf.R = np.array([[r_angle]])
    return kf


def _imu_run(n, dt, rng, bias=0.05):
    t = np.arange(n) * dt
    angle = 0.2 * np.sin(2 * np.pi * 0.5 * t)
    rate = np.gradient(angle, dt)
    gyro = rate + bias + rng.normal(0, 0.02, n)
    meas = angle + rng.normal(0, 0.03, n)
    return angle, gyro, meas


def test_kalman_matches_filterpy_step_by_step(rng):
    q_angle, q_bias, r, dt = 0.001, 0.003, 0.03, 0.01
    ours = AngleKalmanFilter(q_angle, q_bias, r)
    ref = _filterpy_twin(q_angle, q_bias, r, dt)
    _, gyro, meas = _imu_run(500, dt, rng)
    for k in range(500):
        ours.predict(gyro[k], dt)
        ref.predict(u=np.array([[gyro[k]]]))
        np.testing.assert_allclose(ours.P, ref.P, rtol=1e-10, atol=1e-14)
        if k % 3 == 0:  # measurements at a third of the gyro rate, like a slower camera
            ours.update(meas[k])
            ref.update(np.array([[meas[k]]]))
        np.testing.assert_allclose(ours.x, ref.x.ravel(), rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(ours.P, ref.P, rtol=1e-10, atol=1e-14)


def test_kalman_estimates_the_gyro_bias(rng):
    dt = 0.01
    kf = AngleKalmanFilter(0.001, 0.003, 0.03)
    angle, gyro, meas = _imu_run(3000, dt, rng, bias=0.05)
    err = []
    for k in range(3000):
        kf.predict(gyro[k], dt)
        kf.update(meas[k])
        err.append(kf.angle_rad - angle[k])
    assert kf.bias_rad_s == pytest.approx(0.05, abs=0.02)
    assert np.sqrt(np.mean(np.square(err[1000:]))) < 0.03  # better than the raw measurement noise


@pytest.mark.parametrize("delay_steps", [1, 4, 12])
def test_delayed_camera_angle_gives_the_on_time_estimate(rng, delay_steps):
    """A measurement delivered `delay_steps` late with its capture time equals filterpy fed on time."""
    q_angle, q_bias, r, dt = 0.001, 0.003, 0.05, 0.01
    n, every = 300, 3
    _, gyro, meas = _imu_run(n, dt, rng)
    ref = _filterpy_twin(q_angle, q_bias, r, dt)
    ours = AngleKalmanFilter(q_angle, q_bias, r, history=64)
    pending = []  # (deliver at step, capture time, value)
    for k in range(n):
        ref.predict(u=np.array([[gyro[k]]]))
        ours.predict(gyro[k], dt)
        if k % every == 0:
            ref.update(np.array([[meas[k]]]))
            pending.append((k + delay_steps, ours.t_s, meas[k]))
        while pending and pending[0][0] == k:
            _, t_capture, z = pending.pop(0)
            assert ours.update(z, t_s=t_capture)
        if not pending or k >= pending[-1][0]:
            pass
    # drain what is still in flight, then compare at the end
    for k in range(n, n + delay_steps + 1):
        ref.predict(u=np.array([[0.0]]))
        ours.predict(0.0, dt)
        while pending and pending[0][0] <= k:
            _, t_capture, z = pending.pop(0)
            assert ours.update(z, t_s=t_capture)
    np.testing.assert_allclose(ours.x, ref.x.ravel(), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ours.P, ref.P, rtol=1e-9, atol=1e-13)
    assert ours.replayed_steps > 0


def test_out_of_order_and_too_old_measurements(rng):
    dt = 0.01
    ref = _filterpy_twin(0.001, 0.003, 0.03, dt)
    ours = AngleKalmanFilter(0.001, 0.003, 0.03, history=16)
    times = []
    for k in range(10):
        ours.predict(0.1, dt)
        ref.predict(u=np.array([[0.1]]))
        times.append(ours.t_s)
        if k == 3:
            ref.update(np.array([[0.02]]))
        if k == 6:
            ref.update(np.array([[0.05]]))
    assert ours.update(0.05, t_s=times[6])  # the newer one first...
    assert ours.update(0.02, t_s=times[3])  # ...then the older one: the replay re-applies the newer
    np.testing.assert_allclose(ours.x, ref.x.ravel(), rtol=1e-9, atol=1e-12)
    for _ in range(20):
        ours.predict(0.0, dt)
    assert not ours.update(0.0, t_s=times[0]) and ours.dropped == 1  # older than the history
    assert not ours.update(float("nan")) and ours.rejected == 1
