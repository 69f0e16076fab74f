"""The wheeled inverted pendulum plant: physics checks, the motor identification, balanceability."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from edge.errors import EdgeValueError, OperationError
from hil_sim.clock import SimClock
from hil_sim.plants.dc_motor import (
    SEED_GAIN,
    SEED_TIME_CONSTANT,
    DCMotorParams,
    motor_from_first_order,
    seed_identified_response,
)
from hil_sim.plants.wip_robot import WipRobot, WipRobotParams, linearise, upright_pole_rads

scipy_linalg = pytest.importorskip("scipy.linalg")


def frictionless(params: WipRobotParams) -> WipRobotParams:
    motor = dataclasses.replace(params.motor, viscous_nm_s_per_rad=0.0, static_friction_nm=0.0, coulomb_friction_nm=0.0)
    return dataclasses.replace(params, motor=motor, rolling_damping_kg_s=0.0, yaw_damping_nm_s=0.0)


def discrete_lqr(params: WipRobotParams, period_s: float, q=(10.0, 100.0, 1.0, 1.0), r=1.0) -> np.ndarray:
    a, b = linearise(params)
    big = scipy_linalg.expm(np.block([[a, b], [np.zeros((1, 5))]]) * period_s)
    ad, bd = big[:4, :4], big[:4, 4:]
    qm, rm = np.diag(q), np.array([[r]])
    p = scipy_linalg.solve_discrete_are(ad, bd, qm, rm)
    return np.linalg.solve(rm + bd.T @ p @ bd, bd.T @ p @ ad)[0]


def clip_v(params: WipRobotParams, volts: float) -> float:
    limit = params.battery_nominal_v - params.l298n_drop_v
    return max(-limit, min(limit, volts))


# -- conservation and linearisation ---------------------------------------------------------------

def test_energy_is_conserved_without_damping_or_input():
    params = frictionless(WipRobotParams())
    robot = WipRobot(params, theta0_rad=math.radians(10))
    robot.set_motor_voltage(None, None)        # open circuit: no back-EMF braking
    robot.push(impulse_ns=0.05)
    e0 = robot.energy_j()
    scale = params.body_mass_kg * params.gravity_mps2 * params.com_height_m
    energies = []
    for _ in range(330):                       # 0.33 s: falls from 10° to ≈70°, before it lands
        robot.step(0.001)
        energies.append(robot.energy_j())
    assert robot.pitch_rad > math.radians(60) and not robot.on_floor
    assert max(abs(e - e0) for e in energies) / scale < 1e-6


def test_small_angle_growth_matches_the_analytic_unstable_pole():
    params = frictionless(WipRobotParams())
    theta0 = 1e-5
    robot = WipRobot(params, theta0_rad=theta0)
    robot.set_motor_voltage(None, None)
    robot.step(0.5)
    # linear solution from rest: θ(t) = θ0·cosh(p·t)
    measured = math.acosh(robot.pitch_rad / theta0) / 0.5
    expected = upright_pole_rads(params)
    assert measured == pytest.approx(expected, rel=1e-4)
    m_xx, m_xt, m_tt, _ = params.mass_matrix()
    l_eff = (m_xx * m_tt - m_xt**2) / (params.body_mass_kg * params.com_height_m * m_xx)
    assert expected == pytest.approx(math.sqrt(params.gravity_mps2 / l_eff))
    assert 6.0 < expected < 10.0               # the documented design point (≈8 rad/s)


def test_linearised_model_predicts_the_small_signal_response():
    params = frictionless(WipRobotParams())
    params = dataclasses.replace(params, motor=dataclasses.replace(WipRobotParams().motor, static_friction_nm=0.0, coulomb_friction_nm=0.0))
    a, b = linearise(params)
    robot = WipRobot(params, theta0_rad=1e-4)
    robot.set_motor_voltage(0.01, 0.01)
    duration = 0.2
    robot.step(duration)
    big = scipy_linalg.expm(np.block([[a, b], [np.zeros((1, 5))]]) * duration)
    predicted = big[:4, :4] @ np.array([0.0, 1e-4, 0.0, 0.0]) + big[:4, 4] * 0.01
    s = robot.state
    simulated = np.array([s.x_m, s.theta_rad, s.x_dot_mps, s.theta_dot_rads])
    np.testing.assert_allclose(simulated, predicted, rtol=1e-3, atol=1e-9)


# -- the motor ------------------------------------------------------------------------------------

def fit_first_order_step(t: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Final value (mean of the last 10 %) and time constant (63.2 % crossing, interpolated)."""
    final = float(np.mean(y[-len(y) // 10:]))
    target = (1 - math.exp(-1)) * final
    k = int(np.argmax(y >= target))
    tau = t[k - 1] + (target - y[k - 1]) * (t[k] - t[k - 1]) / (y[k] - y[k - 1])
    return final, float(tau)


def free_wheel_step(params: WipRobotParams, volts: float, duration_s: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    robot = WipRobot(params)
    robot.hold(True)
    robot.set_motor_voltage(volts, volts)
    times, speeds = [0.0], [0.0]
    for k in range(int(round(duration_s / 0.001))):
        robot.step(0.001)
        times.append((k + 1) * 0.001)
        speeds.append(robot.state.wheel_rates_rads[0])
    return np.array(times), np.array(speeds)


def test_motor_step_response_matches_the_identified_first_order_model():
    params = WipRobotParams()
    gain_si, tau_si = seed_identified_response(wheel_radius_m=params.wheel_radius_m)
    assert tau_si == pytest.approx(SEED_TIME_CONSTANT * 0.010)
    assert gain_si == pytest.approx(SEED_GAIN * 255 / 9.7 / 0.0385)
    t, w3 = free_wheel_step(params, 3.0)
    _, w6 = free_wheel_step(params, 6.0)
    final3, tau3 = fit_first_order_step(t, w3)
    final6, tau6 = fit_first_order_step(t, w6)
    # dry friction only offsets the steady speed, so the incremental gain is the identified one
    assert (final6 - final3) / 3.0 == pytest.approx(gain_si, rel=0.01)
    assert tau3 == pytest.approx(tau_si, rel=0.01)
    assert tau6 == pytest.approx(tau_si, rel=0.01)
    # and in the seed's own units: m/s per 8-bit PWM count, time in 10 ms samples
    gain_seed_units = (final6 - final3) / 3.0 * params.wheel_radius_m * 9.7 / 255
    assert gain_seed_units == pytest.approx(SEED_GAIN, rel=0.01)
    assert tau6 / 0.010 == pytest.approx(SEED_TIME_CONSTANT, rel=0.01)
    # plausibility against the datasheet: 12 V no-load speed close to the rated 350 rpm
    assert 280 < params.motor.no_load_speed_rads(12.0) * 60 / (2 * math.pi) < 350


def test_literal_seconds_reading_of_the_seed_cannot_balance():
    # Read as seconds, T = 5.428 s with the datasheet's 350 rpm / 12 V gain caps the wheel acceleration
    # of a 12 V step at K·V/T·r, far under the 2.34 m/s² seed 004 eq. 3.2 itself requires.
    datasheet_gain = 350 * 2 * math.pi / 60 / 12.0
    accel = datasheet_gain * 12.0 / SEED_TIME_CONSTANT * WipRobotParams().wheel_radius_m
    assert accel < 0.3 < 2.34
    # while the interpreted motor stalls at several times that
    params = WipRobotParams()
    m_xx, _, _, _ = params.mass_matrix()
    stall_force = 2 * params.motor.stall_torque_nm(9.7) / params.wheel_radius_m
    assert stall_force / m_xx > 2 * 2.34


def test_breakaway_voltage_is_needed_to_start_the_motor():
    params = WipRobotParams()
    v_ba = params.motor.breakaway_voltage_v
    _, below = free_wheel_step(params, 0.95 * v_ba, duration_s=0.2)
    _, above = free_wheel_step(params, 1.2 * v_ba, duration_s=0.2)
    assert np.max(np.abs(below)) < 1e-9
    assert above[-1] > 0.2


def test_motor_from_first_order_rejects_impossible_gains():
    with pytest.raises(EdgeValueError, match="1/K_e"):
        motor_from_first_order(10.0, 0.05, wheel_inertia_kgm2=4e-5)
    with pytest.raises(EdgeValueError, match="shorter than the wheel"):
        motor_from_first_order(2.8, 1e-4, wheel_inertia_kgm2=4e-5)
    with pytest.raises(EdgeValueError, match="coulomb"):
        DCMotorParams(4.0, 0.19, 0.34, 0.0, 1e-4, static_friction_nm=0.01, coulomb_friction_nm=0.02)


# -- closed loop ----------------------------------------------------------------------------------

def test_state_feedback_on_the_true_state_balances_for_30_s_and_recovers_a_5_degree_push():
    params = WipRobotParams()
    gains = discrete_lqr(params, 0.01)
    robot = WipRobot(params, theta0_rad=math.radians(3))
    worst_after_push = 0.0
    for k in range(3000):
        if k == 1500:
            assert robot.push(angle_delta_rad=math.radians(5))
        s = robot.state
        u = clip_v(params, float(-gains @ [s.x_m, s.theta_rad, s.x_dot_mps, s.theta_dot_rads]))
        robot.set_motor_voltage(u, u)
        robot.step(0.01)
        if k >= 1800:                           # 3 s after the push
            worst_after_push = max(worst_after_push, abs(robot.pitch_rad))
        assert not robot.fallen, f"fell at t = {robot.t_s:.2f} s"
    assert worst_after_push < math.radians(0.5)
    assert abs(robot.state.x_m) < 0.5


def test_cascade_pid_on_a_delayed_noisy_camera_angle_at_100_hz_balances():
    """The parameter choice: balanceable by a 100 Hz speed→angle→voltage cascade fed a camera-like
    angle (one frame late, 1° rms noise), with break-away compensation, as in seed 004."""
    params = WipRobotParams()
    rng = np.random.default_rng(7)
    robot = WipRobot(params, theta0_rad=math.radians(2))
    r = params.wheel_radius_m
    kp_angle, kd_angle = 35.0, 4.3                  # V/rad, V/(rad/s)
    kp_speed, ki_speed = 0.54, 0.083                # rad per m/s, rad per m
    period = 0.01
    frames = [0.0, 0.0]
    rate_filtered, previous, integral = 0.0, None, 0.0
    for _ in range(3000):
        s = robot.state
        frames.append(s.theta_rad + math.radians(1.0) * rng.standard_normal())
        angle = frames[-2]                          # one frame of latency
        previous = angle if previous is None else previous
        rate_filtered += 0.3 * ((angle - previous) / period - rate_filtered)
        previous = angle
        wheel_l, wheel_r = s.wheel_angles_rad
        speed = r * (0.5 * sum(s.wheel_rates_rads) + rate_filtered)   # encoders see shaft vs body
        integral += speed * period
        angle_setpoint = -(kp_speed * speed + ki_speed * integral)
        u = kp_angle * (angle - angle_setpoint) + kd_angle * rate_filtered
        if abs(u) > 0.05:
            u += math.copysign(params.motor.breakaway_voltage_v, u)
        u = clip_v(params, u)
        robot.set_motor_voltage(u, u)
        robot.step(period)
        assert not robot.fallen, f"fell at t = {robot.t_s:.2f} s"


def test_unpowered_robot_falls_and_lands_on_the_floor():
    params = WipRobotParams()
    robot = WipRobot(params, theta0_rad=math.radians(3))
    t_fallen = None
    for _ in range(3000):
        robot.step(0.001)
        if robot.fallen and t_fallen is None:
            t_fallen = robot.t_s
    assert t_fallen is not None and 0.2 < t_fallen < 1.5
    assert robot.on_floor
    assert robot.pitch_rad == pytest.approx(params.floor_angle_rad)
    force, rate = robot.imu_truth(robot.t_s)
    g = params.gravity_mps2
    np.testing.assert_allclose(force, [-g * math.sin(robot.pitch_rad), 0.0, g * math.cos(robot.pitch_rad)], atol=1e-9)
    np.testing.assert_allclose(rate, 0.0, atol=1e-12)
    assert not robot.push(angle_delta_rad=0.1)      # nothing to push on the floor
    robot.set_motor_voltage(6.0, 6.0)               # the wheels spin free in the air
    robot.step(0.3)
    assert robot.state.wheel_rates_rads[0] > 5.0


# -- sensors' truth -------------------------------------------------------------------------------

def test_imu_reads_gravity_upright_and_tilted_at_rest():
    params = WipRobotParams()
    robot = WipRobot(params)
    force, rate = robot.imu_truth(0.0)
    np.testing.assert_allclose(force, [0.0, 0.0, params.gravity_mps2], atol=1e-12)
    np.testing.assert_allclose(rate, 0.0, atol=1e-12)
    tilted = WipRobot(params, theta0_rad=math.radians(20))
    tilted.hold(True)                               # lifted: the body stays at 20°
    force, _ = tilted.imu_truth(0.0)
    g = params.gravity_mps2
    np.testing.assert_allclose(force, [-g * math.sin(math.radians(20)), 0.0, g * math.cos(math.radians(20))], atol=1e-12)
    # the accelerometer's pitch formula recovers the lean
    assert math.atan2(-force[0], force[2]) == pytest.approx(math.radians(20))


def test_imu_specific_force_matches_the_second_derivative_of_its_position():
    params = WipRobotParams()
    robot = WipRobot(params, theta0_rad=math.radians(8))
    robot.set_motor_voltage(4.0, 4.0)
    dt, h = 0.001, params.imu_height_m
    positions, forces, pitches = [], [], []
    for _ in range(200):
        s = robot.state
        positions.append((s.x_m + h * math.sin(s.theta_rad), params.wheel_radius_m + h * math.cos(s.theta_rad)))
        forces.append(robot.imu_truth(robot.t_s)[0])
        pitches.append(s.theta_rad)
        robot.step(dt)
    pos = np.array(positions)
    accel = (pos[2:] - 2 * pos[1:-1] + pos[:-2]) / dt**2          # world (forward, up)
    for k in range(5, len(pos) - 1, 12):       # from 5 ms: the break-away step changes the friction once
        th = pitches[k]
        fx, _, fz = forces[k]
        world = np.array([math.cos(th) * fx + math.sin(th) * fz, -math.sin(th) * fx + math.cos(th) * fz])
        np.testing.assert_allclose(world - [0.0, params.gravity_mps2], accel[k - 1], atol=1e-4)


def test_different_wheel_voltages_turn_the_robot_and_the_gyro_sees_it():
    params = WipRobotParams()
    robot = WipRobot(params)
    robot.hold(False)
    gains = discrete_lqr(params, 0.01)
    for _ in range(200):                               # balance while steering with a voltage difference
        s = robot.state
        u = clip_v(params, float(-gains @ [0.0, s.theta_rad, s.x_dot_mps - 0.2, s.theta_dot_rads]))
        robot.set_motor_voltage(u - 1.0, u + 1.0)
        robot.step(0.01)
    s = robot.state
    assert s.yaw_rate_rads > 0.5 and s.yaw_rad > 0.5    # right wheel faster: turns left
    left, right = robot.wheel_angles_rad()
    assert right - left == pytest.approx(s.yaw_rad * params.track_width_m / params.wheel_radius_m, rel=1e-6)
    force, rate = robot.imu_truth(robot.t_s)
    assert rate[2] == pytest.approx(math.cos(s.theta_rad) * s.yaw_rate_rads)
    assert force[1] == pytest.approx(s.yaw_rate_rads * (s.x_dot_mps + params.imu_height_m * math.cos(s.theta_rad) * s.theta_dot_rads)
                                     + robot.accelerations[1] * params.imu_height_m * math.sin(s.theta_rad))
    pose = robot.pose(robot.t_s)
    assert pose["angle_rad"] == robot.pitch_rad and pose["yaw_rad"] == s.yaw_rad
    assert math.hypot(pose["x_m"], pose["y_m"]) > 0.05


# -- interfaces -----------------------------------------------------------------------------------

def test_attach_keeps_plant_time_equal_to_clock_time():
    clock = SimClock()
    robot = WipRobot(theta0_rad=0.01)
    robot.attach(clock, 0.001)
    clock.advance_to(0.25)
    assert robot.t_s == pytest.approx(0.25, abs=1e-12)
    robot.imu_truth(clock.now())
    clock.advance_to(0.2505)                          # between ticks: within tolerance
    robot.pose(clock.now())
    with pytest.raises(OperationError, match="step the plant"):
        robot.imu_truth(1.0)


def test_inputs_are_validated():
    robot = WipRobot()
    with pytest.raises(EdgeValueError, match="finite"):
        robot.set_motor_voltage(float("nan"), 0.0)
    with pytest.raises(EdgeValueError, match="L298N"):
        robot.set_motor_voltage(12.0, 0.0)
    with pytest.raises(EdgeValueError, match="side"):
        robot.set_wheel_voltage("middle", 1.0)
    robot.set_wheel_voltage("left", 3.0)
    robot.set_wheel_voltage("right", 0.0, coast=True)
    robot.hold(True)
    robot.step(0.3)
    w_left, w_right = robot.state.wheel_rates_rads
    assert w_left > 1.0 and w_right == 0.0
    assert robot.motor_currents_a()[1] == 0.0
    with pytest.raises(EdgeValueError):
        WipRobotParams(com_height_m=-0.1)


def test_runs_are_deterministic():
    def run() -> tuple:
        robot = WipRobot(theta0_rad=0.05)
        robot.set_motor_voltage(2.0, 1.5)
        robot.step(0.4)
        return dataclasses.astuple(robot.state)
    assert run() == run()
