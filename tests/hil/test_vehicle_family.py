"""The vehicle family (issue 16): seeded draws inside the ranges, physically consistent vehicles, held-out
vehicles outside the family, the leave-one-out split and the JSON envelope."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from edge.errors import EdgeValueError
from hil_sim.plants.vehicle import GRAVITY_MPS2, VAN, VehicleModel
from hil_sim.scenarios.vehicle_family import (
    AXES,
    HELD_OUT_POINTS,
    HELD_OUT_VEHICLES,
    NOMINAL_VEHICLE,
    TRAINING_FAMILY,
    VehicleFamily,
    leave_one_out,
)


def test_draws_are_seeded_and_inside_the_family():
    first = TRAINING_FAMILY.draw_many(20, np.random.default_rng(3))
    again = TRAINING_FAMILY.draw_many(20, np.random.default_rng(3))
    assert first == again
    assert first != TRAINING_FAMILY.draw_many(20, np.random.default_rng(4))
    rng = np.random.default_rng(5)
    points = [TRAINING_FAMILY.draw_point(rng) for _ in range(200)]
    assert all(TRAINING_FAMILY.outside_axes(p) == [] for p in points)
    drivetrains = {p["drivetrain"] for p in points}
    assert drivetrains == {"rwd", "fwd", "awd"}
    assert all(p["cg_height_m"] - p["roll_axis_height_m"] >= 0.15 - 1e-12 for p in points)


def test_a_drawn_vehicle_has_the_roll_gradient_damping_and_geometry_it_was_drawn_with():
    point = TRAINING_FAMILY.draw_point(np.random.default_rng(11))
    v = TRAINING_FAMILY.build(point, "probe")
    assert math.degrees(v.roll_gradient_rad_per_mps2() * GRAVITY_MPS2) == pytest.approx(point["roll_gradient_deg_per_g"])
    effective = v.roll_stiffness_nm_per_rad - v.sprung_mass_kg * GRAVITY_MPS2 * v.sprung_arm_m
    zeta = v.roll_damping_nms_per_rad / (2 * math.sqrt(effective * v.roll_inertia_kgm2))
    assert zeta == pytest.approx(point["roll_damping_ratio"])
    assert v.mass_kg == pytest.approx(point["curb_mass_kg"] + point["payload_kg"])
    assert v.wheelbase_m == pytest.approx(point["wheelbase_m"])
    assert v.static_loads_n()[:2].sum() / v.static_loads_n().sum() == pytest.approx(point["front_weight_share"])
    assert v.tyre.b_lat == point["tyre_b_lat"] and v.steering_ratio == point["steering_ratio"]


def test_the_project_van_lies_inside_the_training_family():
    van_point = {
        "curb_mass_kg": 2200.0, "payload_kg": 300.0, "unsprung_fraction": 1 - VAN.sprung_mass_kg / VAN.mass_kg,
        "wheelbase_m": VAN.wheelbase_m, "front_weight_share": VAN.cg_to_rear_m / VAN.wheelbase_m,
        "track_m": VAN.track_front_m, "cg_height_m": VAN.cg_height_m, "roll_axis_height_m": VAN.roll_axis_height_m,
        "roll_gradient_deg_per_g": math.degrees(VAN.roll_gradient_rad_per_mps2() * GRAVITY_MPS2),
        "roll_damping_ratio": 0.30, "roll_gyration_m": math.sqrt(VAN.roll_inertia_kgm2 / VAN.sprung_mass_kg
                                                                  - VAN.sprung_arm_m**2),
        "yaw_inertia_factor": VAN.yaw_inertia_kgm2 / (VAN.mass_kg * VAN.cg_to_front_m * VAN.cg_to_rear_m),
        "tyre_b_lat": VAN.tyre.b_lat, "tyre_c_lat": VAN.tyre.c_lat, "tyre_e_lat": VAN.tyre.e_lat,
        "tyre_b_long": VAN.tyre.b_long, "tyre_peak_friction": VAN.tyre.peak_friction,
        "rear_cornering_factor": VAN.rear_cornering_factor, "rear_grip_factor": VAN.rear_grip_factor,
        "steering_ratio": VAN.steering_ratio, "wheel_radius_m": VAN.wheel_radius_m,
        "engine_torque_per_kg": VAN.engine_peak_torque_nm / VAN.mass_kg, "drivetrain": "rwd",
    }
    assert TRAINING_FAMILY.outside_axes(van_point) == []
    rebuilt = TRAINING_FAMILY.build(van_point, "van")
    assert rebuilt.roll_stiffness_nm_per_rad == pytest.approx(VAN.roll_stiffness_nm_per_rad, rel=1e-6)
    assert rebuilt.roll_inertia_kgm2 == pytest.approx(VAN.roll_inertia_kgm2, rel=1e-6)
    assert rebuilt.yaw_inertia_kgm2 == pytest.approx(VAN.yaw_inertia_kgm2, rel=1e-6)


def test_held_out_vehicles_are_outside_the_family_on_several_axes_and_drive():
    assert set(HELD_OUT_VEHICLES) == set(HELD_OUT_POINTS)
    for name, point in HELD_OUT_POINTS.items():
        assert len(TRAINING_FAMILY.outside_axes(point)) >= 3, name
    for vehicle in [*HELD_OUT_VEHICLES.values(), NOMINAL_VEHICLE]:
        model = VehicleModel(vehicle, batch=1)
        model.reset(vx_mps=20.0)
        model.set_controls(steer_road_rad=0.03, throttle=0.1)
        model.step(2.0)
        s = model.signals()
        assert 0.5 < s["ay_mps2"][0] < 9.0 and abs(s["true_roll_rad"][0]) < math.radians(6), vehicle.name


def test_ranges_are_plain_json_and_name_every_axis():
    envelope = json.loads(json.dumps(TRAINING_FAMILY.ranges()))
    assert set(envelope["axes"]) == set(AXES)
    assert envelope["axes"]["curb_mass_kg"] == list(TRAINING_FAMILY.axes["curb_mass_kg"])
    assert envelope["drivetrains"] == ["rwd", "fwd", "awd"] and envelope["road_mu"] == [0.3, 1.0]


def test_leave_one_out_holds_each_vehicle_out_once():
    vehicles = TRAINING_FAMILY.draw_many(4, np.random.default_rng(0))
    splits = list(leave_one_out(vehicles))
    assert [held for held, _ in splits] == vehicles
    for held, rest in splits:
        assert len(rest) == 3 and held not in rest
    with pytest.raises(EdgeValueError):
        list(leave_one_out(vehicles[:1]))


def test_a_family_must_name_every_axis_with_ordered_ranges():
    axes = dict(TRAINING_FAMILY.axes)
    axes.pop("payload_kg")
    with pytest.raises(EdgeValueError):
        VehicleFamily("broken", axes)
    with pytest.raises(EdgeValueError):
        VehicleFamily("reversed", {**TRAINING_FAMILY.axes, "payload_kg": (10.0, 0.0)})
    with pytest.raises(EdgeValueError):
        dataclasses.replace(TRAINING_FAMILY, drivetrains=("hover",))


def test_vehicle_named_gives_the_van_the_held_out_vehicles_and_seeded_family_draws():
    from hil_sim.scenarios.vehicle_family import HELD_OUT_VEHICLES, vehicle_named

    assert vehicle_named("VAN") is VAN
    assert vehicle_named("light_city_car") is HELD_OUT_VEHICLES["light_city_car"]
    a, b = vehicle_named("family:3"), vehicle_named("family:3")
    assert a == b and a != vehicle_named("family:4") and a.mass_kg != VAN.mass_kg
    for bad in ("bogus", "family:", "family:-1", "family:x"):
        with pytest.raises(EdgeValueError, match="unknown vehicle"):
            vehicle_named(bad)


def test_the_van_rig_drives_the_vehicle_it_is_given():
    # `edge run van --sim --vehicle NAME` (a campaign's params axis): the plant is that vehicle, not the VAN.
    from hil_sim.rigs.van import VanRig
    from hil_sim.scenarios.vehicle_family import HELD_OUT_VEHICLES

    assert VanRig().plant.model.params is VAN
    city = VanRig("dlc_left_40kmh_mu1.0", vehicle="light_city_car")
    assert city.plant.model.params is HELD_OUT_VEHICLES["light_city_car"]
