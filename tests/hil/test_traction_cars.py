"""The traction detector's cars and normal-driving scenarios (issue 16, item 6): the lock-up pedal the
hard-braking runs stay under, steady cornering that holds its circle, the seeded family draws and the
held-out cars outside the family."""

from __future__ import annotations

import numpy as np

from hil_sim.plants.vehicle import FORMULA_STUDENT
from hil_sim.scenarios.manoeuvres import lockup_brake_pedal
from hil_sim.scenarios.traction import CLASSES, cross_car_set, family_cars, simulate_runs
from hil_sim.scenarios.vehicle_family import (
    TRACTION_FAMILY,
    TRACTION_HELD_OUT_CARS,
    TRACTION_HELD_OUT_POINTS,
)

LOCKUP = CLASSES.index("LOCKUP")


def test_hard_braking_under_the_lockup_pedal_keeps_grip_and_over_it_the_wheels_lock():
    runs = simulate_runs({"braking": {"speeds_kmh": (55,), "lockup_fraction": (0.8, 1.5), "mu": (0.85,)}},
                         noise=None)
    under, over = runs
    assert under.conditions["brake"] < over.conditions["brake"]
    assert np.all(under.labels == 0) and under.max_slip_mps.max() < 1.5, under.max_slip_mps.max()
    assert np.any(over.labels == LOCKUP) and over.max_slip_mps.max() > 10.0
    # the car stops hard either way: more than half the deceleration the road allows
    decel = -np.min(under.raw[:, 4])
    assert decel > 0.5 * 0.85 * FORMULA_STUDENT.tyre.peak_friction * 9.81, decel


def test_lockup_pedal_scales_with_road_friction_and_the_brakes():
    mu = np.array([0.3, 0.6, 1.0])
    pedal = lockup_brake_pedal(FORMULA_STUDENT, mu)
    assert np.all(np.diff(pedal) > 0) and np.all((pedal > 0) & (pedal < 1))
    import dataclasses

    strong = dataclasses.replace(FORMULA_STUDENT, max_brake_torque_nm=2 * FORMULA_STUDENT.max_brake_torque_nm)
    np.testing.assert_allclose(lockup_brake_pedal(strong, mu), pedal / 2)


def test_steady_cornering_holds_its_circle_with_grip():
    (run,) = simulate_runs({"cornering": {"mu": (0.85,), "corner_fraction": (0.7,)}}, noise=None)
    assert np.all(run.labels == 0)
    steady = run.t_s > 3.0
    speed = run.conditions["speed_kmh"] / 3.6
    ay = run.raw[steady, 5]
    # a_y ≈ v²/R on the 20 m circle, within 10 %
    np.testing.assert_allclose(np.median(ay), speed**2 / 20.0, rtol=0.1)


def test_family_draws_are_seeded_and_the_held_out_cars_lie_outside_the_family():
    assert family_cars(2, 5) == family_cars(2, 5)
    assert family_cars(2, 5) != family_cars(2, 6)
    for car in family_cars(4, 5):
        assert 200 + 60 <= car.mass_kg <= 1000 + 160
        assert car.drive_front_share in (0.0, 0.5)
    for name, point in TRACTION_HELD_OUT_POINTS.items():
        assert len(TRACTION_FAMILY.outside_axes(point)) >= 3, name
    assert TRACTION_HELD_OUT_CARS["fwd_hatch"].drive_front_share == 1.0
    roles = {name: role for name, (_car, role) in cross_car_set().items()}
    assert roles[FORMULA_STUDENT.name] == "nominal"
    assert sorted(n for n, r in roles.items() if r == "held-out") == sorted(TRACTION_HELD_OUT_CARS)
    assert sum(r == "in-family" for r in roles.values()) == 2


def test_runs_on_another_car_carry_its_name_and_its_signals():
    grid = {"lockup": {"speeds_kmh": (70,), "brake": (1.0,), "mu": (0.5,)}}
    saloon = TRACTION_HELD_OUT_CARS["light_rwd_saloon"]
    (fs,) = simulate_runs(grid, noise=None)
    (other,) = simulate_runs(grid, noise=None, vehicle=saloon)
    assert fs.vehicle == FORMULA_STUDENT.name and other.vehicle == saloon.name
    # same speed, bigger wheels: the engine turns slower on the saloon before the brake
    assert other.raw[10, 10] < fs.raw[10, 10]
