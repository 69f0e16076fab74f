"""EV brake pressure (seed 002 eq. 20) with regeneration on a dyno, and the quarter-car tyre load."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.errors import EdgeValueError
from hil_sim.plants.ev_brake import EvOnDyno, HydraulicBrakeParams, wheel_cylinder_pressure_step
from hil_sim.plants.quarter_car import QuarterCar, QuarterCarParams
from hil_sim.scenarios.bumps import bump_profile, run_bump_track
from hil_sim.scenarios.ev_cycles import random_speed_profiles, run_ev_cycles


def test_rate_constant_is_seed_002_equation_20():
    b = HydraulicBrakeParams()
    k, r, cd, av, rho = b.spring_stiffness_n_per_m, b.piston_radius_m, b.flow_coefficient, b.valve_area_m2, b.fluid_density_kg_m3
    delta = 3e6
    assert b.rate_constant * math.sqrt(delta) == pytest.approx(k / (math.pi**2 * r**4) * cd * av * math.sqrt(2 * delta / rho))


def test_exact_pressure_step_matches_fine_integration_and_never_overshoots():
    k = HydraulicBrakeParams().rate_constant
    master = np.array([5e6, 0.0, 2e6])
    start = np.array([0.0, 4e6, 2e6])
    exact = wheel_cylinder_pressure_step(start, master, 0.05, k)
    fine = start.copy()
    for _ in range(50000):                            # explicit Euler at 1 µs
        delta = master - fine
        fine = fine + 1e-6 * k * np.sign(delta) * np.sqrt(np.abs(delta))
    np.testing.assert_allclose(exact, fine, rtol=1e-3, atol=2e3)
    # settles in finite time 2√Δp/K and stays
    settle = 2 * math.sqrt(5e6) / k
    assert wheel_cylinder_pressure_step(np.array([0.0]), np.array([5e6]), settle * 1.001, k)[0] == 5e6
    p = np.array([0.0])
    for _ in range(100):
        p = wheel_cylinder_pressure_step(p, np.array([5e6]), 0.01, k)
        assert p[0] <= 5e6
    assert 0.05 < settle < 0.2                        # the documented ≈0.1 s


def test_brake_pressure_decelerates_the_car_and_holds_it_at_rest():
    ev = EvOnDyno(batch=1)
    ev.speed_mps[:] = 10.0
    ev.set_pedals(brake=0.5)
    for _ in range(200):                              # 0.4 s: pedal lag and eq. 20 have settled
        ev.step(0.002)
    s = ev.signals()
    p = ev.params
    expected = (s["true_hydraulic_torque_nm"][0] / p.tyre_radius_m - s["motor_torque_nm"][0] * p.gear_ratio
                / p.transmission_efficiency / p.tyre_radius_m + p.road_load_n(ev.speed_mps)[0]) / p.mass_kg
    before = ev.speed_mps[0]
    ev.step(0.002)
    assert (before - ev.speed_mps[0]) / 0.002 == pytest.approx(expected, rel=0.02)
    assert s["true_brake_pressure_mpa"][0] == pytest.approx(5.0, rel=0.02)
    for _ in range(2000):
        ev.step(0.002)
    assert ev.speed_mps[0] == 0.0                     # stopped, not reversing


def test_braking_regenerates_current_into_the_battery():
    ev = EvOnDyno(batch=1)
    ev.speed_mps[:] = 40 / 3.6
    ev.set_pedals(accelerator=0.0, brake=0.3)
    soc0 = ev.soc[0]
    for _ in range(500):
        ev.step(0.002)
    s = ev.signals()
    assert s["motor_torque_nm"][0] < -20.0 and s["battery_current_a"][0] < -5.0
    assert ev.soc[0] > soc0
    assert s["battery_voltage_v"][0] > ev.params.ocv_v(ev.soc)[0]    # charging lifts the terminal voltage
    with pytest.raises(EdgeValueError):
        ev.set_pedals(brake=float("nan"))


def test_random_cycles_dataset_tracks_its_profile_and_is_reproducible():
    target, accel = random_speed_profiles(3, 60.0, 0.01, seed=2)
    assert target.max() <= 45 / 3.6 + 1e-9 and target.min() >= 0
    data = run_ev_cycles(runs=2, duration_s=25.0, seed=5)
    assert len(data["t_s"]) == 2 * 2501
    np.testing.assert_allclose(np.diff(data["t_s"][:2501]), 0.01)
    error = data["vehicle_speed_kmh"] - data["true_target_speed_kmh"]
    assert np.sqrt(np.mean(error**2)) < 2.0
    assert data["true_brake_pressure_mpa"].min() >= 0 and data["true_brake_pressure_mpa"].max() > 0.5
    for name in ("motor_speed_rpm", "motor_torque_nm", "battery_voltage_v", "battery_current_a", "soc_pct"):
        assert np.all(np.isfinite(data[name])), name
    noisy = run_ev_cycles(runs=1, duration_s=5.0, seed=5, noise="default")
    clean = run_ev_cycles(runs=1, duration_s=5.0, seed=5)
    again = run_ev_cycles(runs=1, duration_s=5.0, seed=5, noise="default")
    np.testing.assert_array_equal(noisy["battery_current_a"], again["battery_current_a"])
    assert not np.array_equal(noisy["battery_current_a"], clean["battery_current_a"])
    np.testing.assert_array_equal(noisy["true_brake_pressure_mpa"], clean["true_brake_pressure_mpa"])


def test_quarter_car_static_load_and_settling_on_a_road_step():
    params = QuarterCarParams()
    car = QuarterCar(params, batch=2)
    for _ in range(5000):
        car.step(0.001, road_height_m=[0.0, 0.03])
    s = car.signals()
    assert s["true_tyre_load_n"][0] == pytest.approx(params.static_load_n)
    assert s["true_tyre_load_n"][1] == pytest.approx(params.static_load_n, rel=1e-3)
    np.testing.assert_allclose([s["true_body_height_m"][1], s["true_wheel_height_m"][1]], 0.03, atol=1e-4)
    body, wheel = params.natural_frequencies_hz()
    assert 1.0 < body < 1.5 and 11.0 < wheel < 15.0


def test_quarter_car_wheel_hop_frequency_matches_the_linear_model():
    params = QuarterCarParams(damper_n_s_per_m=1e-6)
    car = QuarterCar(params, batch=1)
    car._y[1] = 0.001                                  # wheel displaced, body at rest: mostly the hop mode
    heights = []
    for _ in range(2000):
        car.step(0.0005, road_height_m=0.0)
        heights.append(car.signals()["true_wheel_height_m"][0])
    spectrum = np.abs(np.fft.rfft(np.array(heights) - np.mean(heights)))
    freqs = np.fft.rfftfreq(len(heights), 0.0005)
    assert freqs[np.argmax(spectrum * (freqs > 5))] == pytest.approx(params.natural_frequencies_hz()[1], abs=0.6)


def test_bump_track_loads_grow_with_bump_height():
    data = run_bump_track(speeds_kmh=[6.0], heights_m=[(0.01, 0.07, 0.05)], track_length_m=26.0)
    x, load = data["x_m"], data["true_tyre_load_n"]
    peaks = [load[(x > 5 + 8 * i - 0.5) & (x < 5 + 8 * i + 2.0)].max() for i in range(3)]
    assert peaks[1] > peaks[2] > peaks[0] > QuarterCarParams().static_load_n
    assert load.min() >= 0.0
    assert bump_profile(np.array([5.25]), [0.04])[0] == pytest.approx(0.04)
    with pytest.raises(EdgeValueError):
        run_bump_track(speeds_kmh=[6.0, 7.0], heights_m=[(0.01,)])
