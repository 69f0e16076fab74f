"""Families of road vehicles for parameter-randomised training and cross-vehicle tests (issue 16).

A :class:`VehicleFamily` is a box of ranges over the physical axes of
:class:`~hil_sim.plants.vehicle.VehicleParams` (:data:`AXES`), plus a set of drivetrains. Its seeded
:meth:`~VehicleFamily.draw` returns a complete, self-consistent ``VehicleParams``: the axes are drawn
uniformly and the dependent quantities follow from them (see :meth:`VehicleFamily.build`), so no draw is
an impossible vehicle (a roll stiffness that cannot hold the body up, a roll axis above the CoG):

- total mass = curb mass + payload; sprung mass = total × (1 − unsprung fraction);
- a = L·(1 − front weight share), b = L·front weight share;
- yaw inertia I_z = m·k_z·a·b (k_z: ``yaw_inertia_factor``; ≈0.9–1.1 for real cars and vans);
- roll inertia about the roll axis I_x = m_s·(k_x² + h_s²) (k_x: ``roll_gyration_m``, about the CoG);
- roll stiffness K_φ from the steady roll gradient: φ/a_y = m_s·h_s/(K_φ − m_s·g·h_s), so
  K_φ = m_s·h_s·(1/gradient + g); roll damping C_φ = 2ζ·sqrt((K_φ − m_s·g·h_s)·I_x);
- engine peak torque = ``engine_torque_per_kg`` × total mass; brakes scale with mass; the final drive
  with the wheel radius (the same road speed per engine rpm as the base); wheel inertia with R²;
- the tyres' nominal load F_z0 = the mean static wheel load (the load sensitivity stays centred);
- road μ is not a vehicle property: :attr:`VehicleFamily.road_mu` is the range the scenarios draw from.

Non-drawn details (gear ratios, engine speeds, drag area, roll-centre split, relaxation lengths) come
from ``base``. :data:`TRAINING_FAMILY` spans light passenger cars to laden vans (the ranges below are
our assumptions from published curb weights, wheelbases and roll gradients of hatchbacks, saloons,
SUVs, Transit/Sprinter-class vans). :data:`HELD_OUT_VEHICLES` are named vehicles outside it on several
axes each (:meth:`VehicleFamily.outside_axes` names which), never to be trained on;
:func:`leave_one_out` is the leave-one-vehicle-out split over any list of vehicles.

Example::

    rng = np.random.default_rng(7)
    vehicles = TRAINING_FAMILY.draw_many(8, rng)        # 8 VehicleParams, names family_0 .. family_7
    TRAINING_FAMILY.ranges()                            # JSON-able envelope for the manifest
    for held, rest in leave_one_out(vehicles): ...
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Iterator, Mapping, Sequence, TypeVar

import numpy as np

from edge.errors import EdgeValueError
from hil_sim.plants.vehicle import FORMULA_STUDENT, GRAVITY_MPS2, VAN, VehicleParams

#: Drawn axes with their units (the key names say the unit; these say what they mean).
AXES: dict[str, str] = {
    "curb_mass_kg": "mass without payload",
    "payload_kg": "load carried, added at the CoG (sprung)",
    "unsprung_fraction": "unsprung mass / total mass",
    "wheelbase_m": "front to rear axle",
    "front_weight_share": "static load on the front axle / total",
    "track_m": "track width (front; the rear is 1.5 % narrower as on the base van)",
    "cg_height_m": "CoG above the road",
    "roll_axis_height_m": "roll axis above the road, under the CoG",
    "roll_gradient_deg_per_g": "steady roll per g of lateral acceleration",
    "roll_damping_ratio": "ζ of the roll mode",
    "roll_gyration_m": "sprung mass's roll radius of gyration about the CoG",
    "yaw_inertia_factor": "I_z / (m·a·b)",
    "tyre_b_lat": "Pacejka B, lateral (per rad), front tyres",
    "tyre_c_lat": "Pacejka C, lateral",
    "tyre_e_lat": "Pacejka E, lateral",
    "tyre_b_long": "Pacejka B, longitudinal (longitudinal slip stiffness ∝ B·C·D)",
    "tyre_peak_friction": "μ_tyre: peak friction on a μ = 1 road",
    "rear_cornering_factor": "rear tyres' B_lat relative to the front",
    "rear_grip_factor": "rear tyres' peak friction relative to the front",
    "steering_ratio": "steering-wheel angle / road-wheel angle",
    "wheel_radius_m": "rolling radius",
    "engine_torque_per_kg": "engine peak torque / total mass, N·m/kg",
}

#: Drivetrains by name -> drive_front_share of the plant (open differentials; AWD splits 50/50).
DRIVETRAINS: dict[str, float] = {"rwd": 0.0, "fwd": 1.0, "awd": 0.5}

Point = Mapping[str, Any]
T = TypeVar("T")


@dataclasses.dataclass(frozen=True)
class VehicleFamily:
    """Ranges ``axes[name] = (low, high)`` over every axis of :data:`AXES`, the drivetrains drawn from,
    the road-μ range for scenarios, and the ``base`` vehicle that gives the non-drawn details."""

    name: str
    axes: Mapping[str, tuple[float, float]]
    drivetrains: tuple[str, ...] = ("rwd", "fwd", "awd")
    road_mu: tuple[float, float] = (0.3, 1.0)
    base: VehicleParams = VAN

    def __post_init__(self) -> None:
        missing = sorted(set(AXES) - set(self.axes))
        extra = sorted(set(self.axes) - set(AXES))
        if missing or extra:
            raise EdgeValueError(f"VehicleFamily {self.name!r} needs exactly the axes of AXES; "
                                 f"missing {missing}, unknown {extra}: add or remove them")
        for axis, (low, high) in self.axes.items():
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                raise EdgeValueError(f"VehicleFamily {self.name!r}: axis {axis} needs finite low <= high, "
                                     f"got ({low}, {high})")
        unknown = [d for d in self.drivetrains if d not in DRIVETRAINS]
        if unknown or not self.drivetrains:
            raise EdgeValueError(f"drivetrains must be a non-empty subset of {sorted(DRIVETRAINS)}, got {self.drivetrains}")

    # -- drawing ------------------------------------------------------------------------------------
    def draw_point(self, rng: np.random.Generator) -> dict[str, Any]:
        """One point of the family: every axis uniform in its range, the drivetrain uniform; the roll
        axis is kept at least 0.15 m under the CoG (both drawn independently otherwise)."""
        point: dict[str, Any] = {axis: float(rng.uniform(*self.axes[axis])) for axis in AXES}
        point["roll_axis_height_m"] = min(point["roll_axis_height_m"], point["cg_height_m"] - 0.15)
        point["drivetrain"] = str(self.drivetrains[int(rng.integers(len(self.drivetrains)))])
        return point

    def draw(self, rng: np.random.Generator, name: str | None = None) -> VehicleParams:
        """A vehicle drawn from the family with ``rng`` (seeded by the caller: the same seed, the same vehicle)."""
        return self.build(self.draw_point(rng), name or f"{self.name}_draw")

    def draw_many(self, count: int, rng: np.random.Generator) -> list[VehicleParams]:
        """``count`` vehicles named ``{family}_{i}``."""
        return [self.draw(rng, f"{self.name}_{i}") for i in range(int(count))]

    def build(self, point: Point, name: str) -> VehicleParams:
        """The vehicle at ``point`` (axes of :data:`AXES` plus ``drivetrain``), inside the family or not."""
        missing = sorted(set(AXES) - set(point))
        if missing or point.get("drivetrain") not in DRIVETRAINS:
            raise EdgeValueError(f"vehicle point {name!r} needs every axis of AXES and a drivetrain in "
                                 f"{sorted(DRIVETRAINS)}; missing {missing}, drivetrain {point.get('drivetrain')!r}")
        return _build(self.base, {k: point[k] for k in AXES}, DRIVETRAINS[point["drivetrain"]], name)

    # -- the envelope -------------------------------------------------------------------------------
    def outside_axes(self, point: Point) -> list[str]:
        """The axes (and ``drivetrain``) on which ``point`` lies outside this family."""
        out = [a for a in AXES if not self.axes[a][0] <= float(point[a]) <= self.axes[a][1]]
        if point.get("drivetrain") not in self.drivetrains:
            out.append("drivetrain")
        return out

    def ranges(self) -> dict[str, Any]:
        """The envelope as plain JSON: ``{"family", "axes": {axis: [low, high]}, "drivetrains", "road_mu", "base"}``."""
        return {
            "family": self.name,
            "axes": {a: [float(self.axes[a][0]), float(self.axes[a][1])] for a in AXES},
            "drivetrains": list(self.drivetrains),
            "road_mu": [float(self.road_mu[0]), float(self.road_mu[1])],
            "base": self.base.name,
        }


def _build(base: VehicleParams, p: Mapping[str, float], drive_front_share: float, name: str) -> VehicleParams:
    g = base.gravity_mps2
    mass = p["curb_mass_kg"] + p["payload_kg"]
    sprung = mass * (1.0 - p["unsprung_fraction"])
    b = p["wheelbase_m"] * p["front_weight_share"]
    a = p["wheelbase_m"] - b
    h_s = p["cg_height_m"] - p["roll_axis_height_m"]
    roll_inertia = sprung * (p["roll_gyration_m"] ** 2 + h_s**2)
    gradient_rad_per_mps2 = math.radians(p["roll_gradient_deg_per_g"]) / GRAVITY_MPS2
    roll_stiffness = sprung * h_s * (1.0 / gradient_rad_per_mps2 + g)
    effective = roll_stiffness - sprung * g * h_s
    roll_damping = 2.0 * p["roll_damping_ratio"] * math.sqrt(effective * roll_inertia)
    radius_scale = p["wheel_radius_m"] / base.wheel_radius_m
    tyre = dataclasses.replace(
        base.tyre, b_lat=p["tyre_b_lat"], c_lat=p["tyre_c_lat"], e_lat=p["tyre_e_lat"], b_long=p["tyre_b_long"],
        peak_friction=p["tyre_peak_friction"], nominal_load_n=mass * g / 4.0,
    )
    axis_scale = p["roll_axis_height_m"] / base.roll_axis_height_m
    return dataclasses.replace(
        base, name=name, mass_kg=mass, sprung_mass_kg=sprung,
        yaw_inertia_kgm2=mass * p["yaw_inertia_factor"] * a * b, roll_inertia_kgm2=roll_inertia,
        cg_to_front_m=a, cg_to_rear_m=b, track_front_m=p["track_m"], track_rear_m=p["track_m"] * 0.985,
        cg_height_m=p["cg_height_m"], roll_axis_height_m=p["roll_axis_height_m"],
        roll_stiffness_nm_per_rad=roll_stiffness, roll_damping_nms_per_rad=roll_damping,
        roll_centre_front_m=base.roll_centre_front_m * axis_scale, roll_centre_rear_m=base.roll_centre_rear_m * axis_scale,
        wheel_radius_m=p["wheel_radius_m"], wheel_inertia_kgm2=base.wheel_inertia_kgm2 * radius_scale**2,
        steering_ratio=p["steering_ratio"], drive_front_share=drive_front_share,
        engine_peak_torque_nm=p["engine_torque_per_kg"] * mass, final_drive_ratio=base.final_drive_ratio * radius_scale,
        max_brake_torque_nm=base.max_brake_torque_nm * mass / base.mass_kg * radius_scale,
        tyre=tyre, rear_cornering_factor=p["rear_cornering_factor"], rear_grip_factor=p["rear_grip_factor"],
    )


#: The training family: light passenger cars to laden vans (see the module docstring).
TRAINING_FAMILY = VehicleFamily(
    name="road_vehicles",
    axes={
        "curb_mass_kg": (1100.0, 2600.0),
        "payload_kg": (0.0, 600.0),
        "unsprung_fraction": (0.09, 0.14),
        "wheelbase_m": (2.45, 3.70),
        "front_weight_share": (0.45, 0.62),
        "track_m": (1.45, 1.78),
        "cg_height_m": (0.50, 1.00),
        "roll_axis_height_m": (0.08, 0.32),
        "roll_gradient_deg_per_g": (3.0, 8.0),
        "roll_damping_ratio": (0.22, 0.45),
        "roll_gyration_m": (0.50, 0.80),
        "yaw_inertia_factor": (0.85, 1.10),
        "tyre_b_lat": (7.0, 11.0),
        "tyre_c_lat": (1.28, 1.50),
        "tyre_e_lat": (-1.4, -0.4),
        "tyre_b_long": (10.0, 15.0),
        "tyre_peak_friction": (0.90, 1.10),
        "rear_cornering_factor": (1.0, 1.35),
        "rear_grip_factor": (1.0, 1.18),
        "steering_ratio": (14.0, 19.5),
        "wheel_radius_m": (0.29, 0.37),
        "engine_torque_per_kg": (0.12, 0.22),
    },
)

#: The nominal vehicle of the family, at the centre of every axis (rear-wheel drive): what the baselines'
#: "nominal parameters" mean when no vehicle is named. The project's own ``VAN`` lies inside the family too.
NOMINAL_POINT: dict[str, Any] = {**{a: 0.5 * (lo + hi) for a, (lo, hi) in TRAINING_FAMILY.axes.items()},
                                 "drivetrain": "rwd"}

#: Vehicles outside :data:`TRAINING_FAMILY` on several axes each (never trained on), as points.
HELD_OUT_POINTS: dict[str, dict[str, Any]] = {
    # A 3.5 t high-roof long-wheelbase van, fully laden: heavier, higher, longer and softer in roll.
    "heavy_high_van": {**NOMINAL_POINT, "curb_mass_kg": 2750.0, "payload_kg": 900.0, "wheelbase_m": 4.30,
                       "cg_height_m": 1.12, "roll_gradient_deg_per_g": 9.5, "roll_gyration_m": 0.85,
                       "steering_ratio": 21.0, "front_weight_share": 0.44, "drivetrain": "rwd"},
    # A small city car: lighter, lower, shorter, stiffer tyres and roll, quick steering.
    "light_city_car": {**NOMINAL_POINT, "curb_mass_kg": 900.0, "payload_kg": 80.0, "wheelbase_m": 2.30,
                       "track_m": 1.40, "cg_height_m": 0.47, "roll_gradient_deg_per_g": 2.4, "tyre_b_lat": 12.0,
                       "steering_ratio": 13.0, "wheel_radius_m": 0.28, "front_weight_share": 0.64,
                       "drivetrain": "fwd"},
    # A tall SUV on soft all-season tyres with worn dampers: low C, soft E, under-damped roll.
    "soft_tyre_suv": {**NOMINAL_POINT, "curb_mass_kg": 2300.0, "payload_kg": 200.0, "cg_height_m": 0.80,
                      "tyre_b_lat": 6.2, "tyre_c_lat": 1.2, "tyre_e_lat": -1.7, "roll_damping_ratio": 0.15,
                      "tyre_peak_friction": 0.85, "wheel_radius_m": 0.39, "drivetrain": "awd"},
    # A rear-driven sports saloon: stiff roll, sticky tyres, little rear-tyre understeer, strong engine.
    "sports_saloon": {**NOMINAL_POINT, "curb_mass_kg": 1500.0, "payload_kg": 100.0, "cg_height_m": 0.47,
                      "roll_gradient_deg_per_g": 2.2, "tyre_peak_friction": 1.18, "rear_cornering_factor": 0.95,
                      "rear_grip_factor": 0.98, "engine_torque_per_kg": 0.30, "yaw_inertia_factor": 0.80,
                      "drivetrain": "rwd"},
}

#: The held-out vehicles as VehicleParams, by name.
HELD_OUT_VEHICLES: dict[str, VehicleParams] = {
    name: TRAINING_FAMILY.build(point, name) for name, point in HELD_OUT_POINTS.items()
}

#: The nominal vehicle (see :data:`NOMINAL_POINT`).
NOMINAL_VEHICLE: VehicleParams = TRAINING_FAMILY.build(NOMINAL_POINT, "road_vehicles_nominal")


def vehicle_named(name: str) -> VehicleParams:
    """A vehicle by the name ``edge run van|hybrid --sim --vehicle NAME`` takes: ``VAN`` (the project's van,
    the default), ``nominal`` (:data:`NOMINAL_VEHICLE`), a :data:`HELD_OUT_VEHICLES` name, or
    ``family:SEED`` (one :data:`TRAINING_FAMILY` vehicle drawn with ``np.random.default_rng(SEED)``)."""
    if name == "VAN":
        return VAN
    if name == "nominal":
        return NOMINAL_VEHICLE
    if name in HELD_OUT_VEHICLES:
        return HELD_OUT_VEHICLES[name]
    if name.startswith("family:"):
        try:
            seed = int(name.split(":", 1)[1])
        except ValueError:
            seed = -1
        if seed >= 0:
            return TRAINING_FAMILY.draw(np.random.default_rng(seed), f"{TRAINING_FAMILY.name}_seed{seed}")
    raise EdgeValueError(f"unknown vehicle {name!r}: expected VAN, nominal, one of {sorted(HELD_OUT_VEHICLES)} "
                         "or family:SEED (a whole number >= 0: a draw from the training family)")


def leave_one_out(items: Sequence[T]) -> Iterator[tuple[T, list[T]]]:
    """Leave-one-vehicle-out: for each item, ``(held_out, every other item)`` in order."""
    if len(items) < 2:
        raise EdgeValueError(f"leave-one-out needs at least 2 vehicles, got {len(items)}")
    for i, held in enumerate(items):
        yield held, [x for j, x in enumerate(items) if j != i]


# -- the traction-loss detector's cars (issue 16, item 6) -------------------------------------------

#: Cars from the Formula-Student car (:data:`~hil_sim.plants.vehicle.FORMULA_STUDENT`, the base: its
#: motorcycle engine map, gearbox and brake balance) toward light passenger cars: mass, wheel radius,
#: drive torque per kg (power), drivetrain and tyre are the axes the detector's signals scale with.
#: Rear- and all-wheel drive; front-wheel drive is held out.
TRACTION_FAMILY = VehicleFamily(
    name="traction_cars",
    axes={
        "curb_mass_kg": (200.0, 1000.0),
        "payload_kg": (60.0, 160.0),
        "unsprung_fraction": (0.09, 0.15),
        "wheelbase_m": (1.53, 2.55),
        "front_weight_share": (0.42, 0.58),
        "track_m": (1.20, 1.52),
        "cg_height_m": (0.27, 0.50),
        "roll_axis_height_m": (0.04, 0.12),
        "roll_gradient_deg_per_g": (0.7, 4.0),
        "roll_damping_ratio": (0.20, 0.45),
        "roll_gyration_m": (0.25, 0.55),
        "yaw_inertia_factor": (0.60, 1.00),
        "tyre_b_lat": (8.5, 12.5),
        "tyre_c_lat": (1.30, 1.45),
        "tyre_e_lat": (-1.6, -0.8),
        "tyre_b_long": (11.0, 15.0),
        "tyre_peak_friction": (1.00, 1.50),
        "rear_cornering_factor": (1.00, 1.20),
        "rear_grip_factor": (1.00, 1.15),
        "steering_ratio": (5.0, 15.0),
        "wheel_radius_m": (0.25, 0.31),
        "engine_torque_per_kg": (0.12, 0.25),
    },
    drivetrains=("rwd", "awd"),
    base=FORMULA_STUDENT,
)

#: The traction family's centre, rear-wheel drive.
TRACTION_NOMINAL_POINT: dict[str, Any] = {**{a: 0.5 * (lo + hi) for a, (lo, hi) in TRACTION_FAMILY.axes.items()},
                                          "drivetrain": "rwd"}

#: Cars outside :data:`TRACTION_FAMILY` on several axes each (never trained on).
TRACTION_HELD_OUT_POINTS: dict[str, dict[str, Any]] = {
    # issue 16's foreign car: a light rear-driven saloon scaled toward Formula-Student power — heavier,
    # longer, higher and softer in roll than the family, bigger wheels, road tyres.
    "light_rwd_saloon": {**TRACTION_NOMINAL_POINT, "curb_mass_kg": 1150.0, "payload_kg": 160.0, "wheelbase_m": 2.65,
                         "track_m": 1.55, "cg_height_m": 0.53, "roll_gradient_deg_per_g": 4.6, "wheel_radius_m": 0.32,
                         "tyre_peak_friction": 0.95, "steering_ratio": 16.0, "engine_torque_per_kg": 0.22,
                         "drivetrain": "rwd"},
    # a front-driven hatchback: the drivetrain the family never has, nose-heavy, weaker engine
    "fwd_hatch": {**TRACTION_NOMINAL_POINT, "curb_mass_kg": 1050.0, "payload_kg": 100.0, "front_weight_share": 0.62,
                  "wheelbase_m": 2.50, "track_m": 1.48, "cg_height_m": 0.52, "roll_gradient_deg_per_g": 4.3,
                  "tyre_peak_friction": 0.95, "engine_torque_per_kg": 0.11, "steering_ratio": 15.5, "drivetrain": "fwd"},
    # lighter and smaller than the Formula-Student car, on small wheels with a strong engine for its mass
    "light_kart_car": {**TRACTION_NOMINAL_POINT, "curb_mass_kg": 170.0, "payload_kg": 60.0, "wheelbase_m": 1.45,
                       "track_m": 1.15, "cg_height_m": 0.25, "roll_axis_height_m": 0.03, "roll_gradient_deg_per_g": 0.6,
                       "wheel_radius_m": 0.23, "engine_torque_per_kg": 0.28, "steering_ratio": 4.5,
                       "tyre_peak_friction": 1.55, "drivetrain": "rwd"},
}

#: The traction held-out cars as VehicleParams, by name.
TRACTION_HELD_OUT_CARS: dict[str, VehicleParams] = {
    name: TRACTION_FAMILY.build(point, name) for name, point in TRACTION_HELD_OUT_POINTS.items()
}
