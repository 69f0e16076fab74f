"""Seed 003's handling manoeuvres for the hybrid estimator (sideslip, yaw rate) on the van, 100 Hz.

Training (the seed's Table 3): slaloms with 18 m cone spacing at 20–60 km/h and 36 m at 20–100 km/h,
and a double lane change at 20–100 km/h in 20 km/h steps. The seed's training lane change is the
ADAC course, whose dimensions it does not give: :data:`ADAC_LIKE_LENGTHS_M` shortens ISO 3888-1's
sections to an ADAC-like, sharper course (our assumption). Test (the seed's Table 4): the ISO 3888-1
double lane change entered at 90 km/h; we add a 36 m slalom at 70 km/h, a speed between the grid's.
All on μ = 1.0, left first. The vehicle is :data:`~hil_sim.plants.vehicle.VAN` (seed 003 used a
CarMaker passenger car).

Example::

    grid = training_manoeuvres()                 # 3 Manoeuvre batches, 13 runs
    test = test_manoeuvres()["iso_dlc_90kmh"]
"""

from __future__ import annotations

from typing import Any, Mapping

from hil_sim.plants.vehicle import VAN, VehicleParams
from hil_sim.scenarios.manoeuvres import Manoeuvre, double_lane_change, sine_steer, slalom, step_steer

#: Section lengths (entry, change, side lane, change back, exit), m, of the training lane change:
#: shorter and sharper than ISO 3888-1's (15, 30, 25, 25, 30 m), like the ADAC course.
ADAC_LIKE_LENGTHS_M = (12.0, 13.5, 11.0, 12.5, 12.0)

#: Speeds (km/h) of seed 003's Table 3.
TABLE3 = {"slalom18_kmh": (20, 40, 60), "slalom36_kmh": (20, 40, 60, 80, 100), "dlc_kmh": (20, 40, 60, 80, 100)}


def training_manoeuvres(grid: Mapping[str, Any] | None = None, vehicle: VehicleParams = VAN) -> list[Manoeuvre]:
    """The training grid (``grid`` overrides :data:`TABLE3`'s speed lists; an empty list drops one)."""
    g = {**TABLE3, **(grid or {})}
    out = []
    if g["slalom18_kmh"]:
        out.append(slalom(vehicle, speeds_kmh=g["slalom18_kmh"], cone_spacing_m=18.0))
    if g["slalom36_kmh"]:
        out.append(slalom(vehicle, speeds_kmh=g["slalom36_kmh"], cone_spacing_m=36.0))
    if g["dlc_kmh"]:
        out.append(double_lane_change(vehicle, speeds_kmh=g["dlc_kmh"], mu=(1.0,), direction=("left",),
                                      lengths_m=ADAC_LIKE_LENGTHS_M))
    return out


def test_manoeuvres(vehicle: VehicleParams = VAN) -> dict[str, Manoeuvre]:
    """Held out: ``iso_dlc_90kmh`` (the seed's test) and ``slalom36_70kmh``, one run each."""
    return {"iso_dlc_90kmh": double_lane_change(vehicle, speeds_kmh=(90,), mu=(1.0,), direction=("left",)),
            "slalom36_70kmh": slalom(vehicle, speeds_kmh=(70,), cone_spacing_m=36.0)}


def cross_vehicle_manoeuvres(vehicle: VehicleParams = VAN) -> dict[str, Manoeuvre]:
    """The cross-vehicle test set (issue 16), one run each, μ = 1: :func:`test_manoeuvres`, plus two
    manoeuvre types the training grid never has — a sine steer (60° at the steering wheel, 0.5 Hz,
    speed demand 30 → 60 km/h over 15 s) and a J-turn (a 60° steering-wheel step at 60 km/h) — so
    the test is new in vehicle *and* in manoeuvre. Steering-wheel angles go through each vehicle's
    own steering ratio."""
    return {**test_manoeuvres(vehicle),
            "sine_steer_60deg": sine_steer(vehicle, steering_wheel_deg=(60,), frequency_hz=(0.5,), mu=(1.0,),
                                           duration_s=15.0),
            "j_turn_60kmh": step_steer(vehicle, speeds_kmh=(60,), steering_wheel_deg=(60,), mu=(1.0,),
                                       direction=("left",))}
