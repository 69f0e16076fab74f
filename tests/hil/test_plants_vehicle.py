"""The double-track vehicle: linear-range handling against the bicycle model, roll, conventions,
wheel lock and wheelspin, μ-split, integration step, the lockstep wrapper."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from edge.errors import EdgeValueError, OperationError
from hil_sim.clock import SimClock
from hil_sim.plants.vehicle import FORMULA_STUDENT, VAN, Patch, Road, VehicleModel, VehiclePlant
from hil_sim.scenarios.drivers import Driver, OpenLoopSteer, SpeedHold


def hold_speed_and_steer(params, speeds, steer_rad, seconds, road=None, max_step_s=0.005):
    model = VehicleModel(params, batch=len(speeds), road=road, max_step_s=max_step_s)
    model.reset(vx_mps=speeds)
    driver = Driver(OpenLoopSteer(lambda t: steer_rad * params.steering_ratio), SpeedHold(lambda t: np.asarray(speeds)))
    for k in range(int(round(seconds / 0.01))):
        model.set_controls(*driver.commands(k * 0.01, model, 0.01))
        model.step(0.01)
    return model


@pytest.mark.parametrize("params, steer", [(VAN, 0.01), (FORMULA_STUDENT, 0.005)])
def test_steady_cornering_matches_the_linear_bicycle_model_and_the_roll_gradient(params, steer):
    speeds = [10.0, 20.0, 30.0]
    model = hold_speed_and_steer(params, speeds, steer, 6.0)
    s = model.signals()
    v = model.vx
    k_us = params.understeer_gradient_rad_per_mps2()
    length = params.wheelbase_m
    yaw_rate = v * steer / (length + k_us * v**2)
    np.testing.assert_allclose(model.r, yaw_rate, rtol=0.03)
    c_rear = params.cornering_stiffness_n_per_rad()[1]
    beta = (params.cg_to_rear_m - params.mass_kg * params.cg_to_front_m * v**2 / (length * c_rear)) * yaw_rate / v
    np.testing.assert_allclose(s["true_sideslip_rad"], beta, rtol=0.05, atol=2e-5)
    np.testing.assert_allclose(model.roll, params.roll_gradient_rad_per_mps2() * s["true_ay_mps2"], rtol=0.01)


def test_documented_handling_figures_of_the_presets():
    assert math.degrees(VAN.roll_gradient_rad_per_mps2() * 9.81) == pytest.approx(7.0, abs=0.1)
    assert math.degrees(FORMULA_STUDENT.roll_gradient_rad_per_mps2() * 9.81) == pytest.approx(0.8, abs=0.05)
    assert 1.5 < math.degrees(VAN.understeer_gradient_rad_per_mps2() * 9.81) < 3.0
    assert 0.0 < math.degrees(FORMULA_STUDENT.understeer_gradient_rad_per_mps2() * 9.81) < 1.0


def test_sign_conventions_in_a_left_turn_and_the_imu_sees_gravity_through_roll():
    model = hold_speed_and_steer(VAN, [20.0], 0.03, 4.0)
    s = model.signals()
    assert s["true_yaw_rate_rads"][0] > 0 and s["true_ay_mps2"][0] > 0
    assert s["true_roll_rad"][0] > 0                                  # right side down
    assert s["true_load_fr_n"][0] > s["true_load_fl_n"][0]
    assert s["true_load_rr_n"][0] > s["true_load_rl_n"][0]
    # the rolled accelerometer reads more than the true lateral acceleration, by ≈ g·sinφ
    assert s["ay_mps2"][0] - s["true_ay_mps2"][0] == pytest.approx(9.80665 * math.sin(s["true_roll_rad"][0]), rel=0.02)
    assert s["steering_wheel_angle_rad"][0] == pytest.approx(0.03 * VAN.steering_ratio)
    assert sum(s[f"true_load_{w}_n"][0] for w in ("fl", "fr", "rl", "rr")) == pytest.approx(VAN.mass_kg * 9.80665, rel=1e-6)


def test_straight_running_stays_symmetric():
    model = VehicleModel(VAN, batch=2, road=Road(mu=[1.0, 0.3]))
    model.reset(vx_mps=25.0)
    model.set_controls(steer_road_rad=0.0, throttle=0.2)
    model.step(2.0)
    assert np.max(np.abs(model.vy)) < 1e-12 and np.max(np.abs(model.r)) < 1e-12 and np.max(np.abs(model.roll)) < 1e-12
    assert np.all(model.vx > 25.0)                                     # 20 % throttle accelerates on both surfaces


def test_integration_step_converges():
    def run(step):
        model = VehicleModel(FORMULA_STUDENT, batch=1, max_step_s=step)
        model.reset(vx_mps=20.0)
        trace = []
        for k in range(150):
            model.set_controls(steer_road_rad=0.08 * min(1.0, k / 20), throttle=0.1)
            model.step(0.01)
            trace.append((model.r[0], model.roll[0], model.vy[0]))
        return np.array(trace)
    coarse, fine = run(0.005), run(0.001)
    error = np.max(np.abs(coarse - fine), axis=0) / np.max(np.abs(fine), axis=0)
    assert np.all(error < 5e-3), error


def test_hard_braking_locks_the_wheels_on_low_mu_but_not_a_gentle_stop_on_dry():
    model = VehicleModel(FORMULA_STUDENT, batch=2, road=Road(mu=[0.3, 1.0]))
    model.reset(vx_mps=20.0)
    model.set_controls(brake=[1.0, 0.2])
    model.step(0.5)
    s = model.signals()
    assert s["true_ground_speed_mps"][0] > 10.0
    assert s["wheel_speed_fl_mps"][0] < 0.05 and s["wheel_speed_rl_mps"][0] < 0.05      # locked, sliding
    assert s["true_slip_fl_mps"][0] < -10.0
    assert abs(s["wheel_speed_fl_mps"][1] / s["true_ground_speed_mps"][1] - 1) < 0.05    # rolling
    assert -s["ax_mps2"][0] < 0.3 * 1.5 * 9.81 * 1.05                 # sliding friction bounds the deceleration
    model.step(6.5)                                                   # comes to rest without rolling back
    assert np.all(np.abs(model.vx) < 0.05)


def test_full_throttle_from_rest_spins_the_rear_wheels_on_low_mu():
    model = VehicleModel(FORMULA_STUDENT, batch=2, road=Road(mu=[0.3, 1.0]))
    model.reset(vx_mps=0.0)
    model.set_controls(throttle=1.0)
    model.step(1.0)
    s = model.signals()
    rear_spin = s["wheel_speed_rl_mps"] - s["true_ground_speed_mps"]
    assert rear_spin[0] > 10.0                                        # wheelspin on μ 0.3
    assert abs(s["wheel_speed_fl_mps"][0] - s["true_ground_speed_mps"][0]) < 0.3   # undriven fronts roll
    assert s["true_ground_speed_mps"][1] > 2 * s["true_ground_speed_mps"][0]
    assert s["gear"][0] == 1.0                                        # shifts on road speed, not on the spinning wheels
    assert s["engine_rpm"][0] > 0.9 * FORMULA_STUDENT.engine_max_rpm


def test_braking_on_a_split_mu_patch_yaws_towards_the_grippy_side():
    # left wheels (y > 0) on ice from x = 5 m on: braking pulls the car to the right (negative yaw)
    road = Road(mu=1.0, patches=[Patch(5.0, 200.0, 0.2, y0_m=0.0, y1_m=5.0)])
    model = VehicleModel(VAN, batch=1, road=road)
    model.reset(vx_mps=20.0)
    model.step(0.5)
    model.set_controls(brake=0.6)
    model.step(1.0)
    s = model.signals()
    assert s["true_mu_fl"][0] == pytest.approx(0.2) and s["true_mu_fr"][0] == pytest.approx(1.0)
    assert s["true_yaw_rate_rads"][0] < -0.02


def test_inputs_and_configuration_are_validated():
    with pytest.raises(EdgeValueError, match="road.mu"):
        VehicleModel(VAN, batch=3, road=Road(mu=[1.0, 0.5]))
    with pytest.raises(EdgeValueError, match="friction"):
        Road(mu=-0.1)
    model = VehicleModel(VAN)
    with pytest.raises(EdgeValueError, match="finite"):
        model.set_controls(steer_road_rad=float("nan"))
    with pytest.raises(EdgeValueError):
        dataclasses.replace(VAN, sprung_mass_kg=3000.0)
    model.set_controls(steer_road_rad=10.0)                           # clipped to the steering lock
    assert model.steer[0] == pytest.approx(VAN.max_road_wheel_angle_rad)


def test_vehicle_plant_runs_in_lockstep_with_a_sim_clock():
    clock = SimClock()
    driver = Driver(OpenLoopSteer(lambda t: 0.5 if t > 0.5 else 0.0), SpeedHold(lambda t: 15.0))
    plant = VehiclePlant(VAN, initial_speed_mps=15.0, driver=driver)
    plant.attach(clock)
    clock.advance_to(2.0)
    assert plant.t_s == pytest.approx(2.0)
    signals = plant.signals(clock.now())
    assert isinstance(signals["ay_mps2"], float) and signals["yaw_rate_rads"] > 0.05
    with pytest.raises(OperationError, match="same clock"):
        plant.signals(5.0)
