"""Vehicle manoeuvres like the seeds' grids, each a batch of runs over a cartesian grid of conditions.

Seed 000 (van, TruckSim, 50 Hz): double lane change left/right at 20–120 km/h, J-turns (steering-wheel
steps of 40–120°) at 20–110 km/h, both on μ 0.3 / 0.5 / 1.0, and sine steering ±60° / ±90° at 0.2 and
0.5 Hz while the speed ramps 30 → 60 km/h in 30 s on μ 0.5 / 0.85. Seed 003 (hybrid estimator, 100 Hz):
slaloms with 18 m and 36 m cone spacing at 20–100 km/h and a double lane change. Seed 001 (FS car,
20 Hz): five traction-loss scenarios — standstill launch, braking lock-up, power oversteer, lift-off
oversteer, understeer — labelled by wheel slip with hysteresis (:mod:`hil_sim.scenarios.labels`).

Every factory returns a :class:`Manoeuvre`; :func:`hil_sim.scenarios.dataset.run_manoeuvre` simulates it.
Conditions are recorded per run (``conditions``) and end up as ``cond_*`` columns of the dataset.

The geometry of the double lane change follows ISO 3888-1's section lengths (15 m entry, 30 m change,
25 m side lane, 25 m change back, 30 m exit) with a 3.5 m offset between lane centres; the path between
lanes is a cosine blend. The traction-loss scenarios' thresholds T and β are our choices (the seed
configures one per scenario without publishing them).

Example::

    m = double_lane_change(VAN, speeds_kmh=[40, 80], mu=[1.0, 0.5])
    m.batch                      # 4 runs
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any, Sequence

import numpy as np

from edge.errors import EdgeValueError
from hil_sim.plants.vehicle import FORMULA_STUDENT, Patch, Road, VehicleParams
from hil_sim.scenarios.drivers import (
    CircleFollower,
    Driver,
    OpenLoopSteer,
    PathFollower,
    ScriptedPedals,
    SpeedHold,
    SpeedThenPedals,
    smooth_step,
)

KMH = 1 / 3.6


@dataclasses.dataclass
class TractionEvent:
    """How a traction-loss manoeuvre is labelled: the event's name, T (m/s), β and the prep window."""

    label: str
    threshold_mps: float
    exit_multiplier: float = 0.5
    event_s: float | None = None          # when the scripted trigger happens
    prep_s: float = 0.0                   # label PREP for this long before the trigger (0: none)
    history: int = 5


@dataclasses.dataclass
class Manoeuvre:
    """A batch of runs of one manoeuvre: vehicle, road, initial speeds, driver, duration, conditions."""

    name: str
    vehicle: VehicleParams
    duration_s: float
    initial_speed_mps: np.ndarray
    road: Road
    driver: Driver
    conditions: dict[str, np.ndarray]
    traction_event: TractionEvent | None = None

    @property
    def batch(self) -> int:
        return int(np.asarray(self.initial_speed_mps).size)


def grid(**axes: Sequence[Any]) -> dict[str, np.ndarray]:
    """Cartesian product of the axes, flattened: ``grid(a=[1, 2], b=[3, 4])`` → 4 runs."""
    names = list(axes)
    values = [list(np.atleast_1d(axes[n])) for n in names]
    if any(len(v) == 0 for v in values):
        raise EdgeValueError(f"every grid axis needs at least one value, got {axes}")
    rows = list(itertools.product(*values))
    return {n: np.array([row[i] for row in rows]) for i, n in enumerate(names)}


def _direction(values: Sequence[str] | str) -> np.ndarray:
    out = []
    for v in np.atleast_1d(values):
        if v not in ("left", "right"):
            raise EdgeValueError(f"direction must be 'left' or 'right', got {v!r}")
        out.append(1.0 if v == "left" else -1.0)
    return np.array(out)


# -- seed 000 / 003 handling manoeuvres -----------------------------------------------------------

def double_lane_change(
    vehicle: VehicleParams,
    speeds_kmh: Sequence[float] = (20, 40, 60, 80, 100, 120),
    mu: Sequence[float] = (0.3, 0.5, 1.0),
    direction: Sequence[str] = ("left", "right"),
    offset_m: float = 3.5,
    lengths_m: tuple[float, float, float, float, float] = (15.0, 30.0, 25.0, 25.0, 30.0),
    run_in_m: float = 30.0,
) -> Manoeuvre:
    """Lane change and back at constant speed (path following), ISO 3888-1 section lengths."""
    g = grid(speed_kmh=speeds_kmh, mu=mu, direction=list(direction))
    sign = _direction(g["direction"])
    entry, change, hold, back, exit_ = lengths_m
    x1 = run_in_m + entry
    _x2, x3, x4 = x1 + change, x1 + change + hold, x1 + change + hold + back

    def path_y(x: np.ndarray) -> np.ndarray:
        up = np.clip((x - x1) / change, 0.0, 1.0)
        down = np.clip((x - x3) / back, 0.0, 1.0)
        shape = 0.5 * (1 - np.cos(np.pi * up)) - 0.5 * (1 - np.cos(np.pi * down))
        return sign * offset_m * shape

    speed = g["speed_kmh"] * KMH
    distance = x4 + exit_
    return Manoeuvre(
        name="double_lane_change",
        vehicle=vehicle,
        duration_s=float(np.max(distance / speed)) + 1.0,
        initial_speed_mps=speed,
        road=Road(mu=g["mu"]),
        driver=Driver(PathFollower(path_y), SpeedHold(lambda t: speed)),
        conditions={"speed_kmh": g["speed_kmh"], "mu": g["mu"], "direction": sign},
    )


def step_steer(
    vehicle: VehicleParams,
    speeds_kmh: Sequence[float] = (20, 40, 60, 80, 100),
    steering_wheel_deg: Sequence[float] = (40, 60, 90, 120),
    mu: Sequence[float] = (0.3, 0.5, 1.0),
    direction: Sequence[str] = ("left", "right"),
    step_at_s: float = 1.0,
    ramp_s: float = 0.3,
    duration_s: float = 6.0,
) -> Manoeuvre:
    """J-turn: a steering-wheel step (cosine ramp over ``ramp_s``) at constant speed demand."""
    g = grid(speed_kmh=speeds_kmh, amplitude_deg=steering_wheel_deg, mu=mu, direction=list(direction))
    amplitude = np.radians(g["amplitude_deg"]) * _direction(g["direction"])
    speed = g["speed_kmh"] * KMH
    steer = OpenLoopSteer(lambda t: amplitude * smooth_step(t, step_at_s, ramp_s))
    return Manoeuvre(
        name="step_steer", vehicle=vehicle, duration_s=duration_s, initial_speed_mps=speed,
        road=Road(mu=g["mu"]), driver=Driver(steer, SpeedHold(lambda t: speed)),
        conditions={"speed_kmh": g["speed_kmh"], "amplitude_deg": g["amplitude_deg"], "mu": g["mu"],
                    "direction": _direction(g["direction"])},
    )


def sine_steer(
    vehicle: VehicleParams,
    steering_wheel_deg: Sequence[float] = (60, 90),
    frequency_hz: Sequence[float] = (0.2, 0.5),
    mu: Sequence[float] = (0.5, 0.85),
    speed_from_kmh: float = 30.0,
    speed_to_kmh: float = 60.0,
    duration_s: float = 30.0,
) -> Manoeuvre:
    """Sinusoidal steering while the speed demand ramps (seed 000: 30 → 60 km/h in 30 s)."""
    g = grid(amplitude_deg=steering_wheel_deg, frequency_hz=frequency_hz, mu=mu)
    amplitude = np.radians(g["amplitude_deg"])
    omega = 2 * np.pi * g["frequency_hz"]
    v0, v1 = speed_from_kmh * KMH, speed_to_kmh * KMH
    steer = OpenLoopSteer(lambda t: amplitude * np.sin(omega * t))
    def target(t):
        return v0 + (v1 - v0) * min(t / duration_s, 1.0)
    return Manoeuvre(
        name="sine_steer", vehicle=vehicle, duration_s=duration_s, initial_speed_mps=np.full(amplitude.size, v0),
        road=Road(mu=g["mu"]), driver=Driver(steer, SpeedHold(target)),
        conditions={"amplitude_deg": g["amplitude_deg"], "frequency_hz": g["frequency_hz"], "mu": g["mu"]},
    )


def slalom(
    vehicle: VehicleParams,
    speeds_kmh: Sequence[float] = (20, 40, 60),
    cone_spacing_m: float = 18.0,
    mu: Sequence[float] = (1.0,),
    amplitude_m: float | None = None,
    cones: int = 8,
    run_in_m: float = 30.0,
) -> Manoeuvre:
    """Weave through ``cones`` cones ``cone_spacing_m`` apart (seed 003: 18 m and 36 m), path following."""
    g = grid(speed_kmh=speeds_kmh, mu=mu)
    amp = cone_spacing_m / 18.0 if amplitude_m is None else amplitude_m
    length = cones * cone_spacing_m

    def path_y(x: np.ndarray) -> np.ndarray:
        inside = (x > run_in_m) & (x < run_in_m + length)
        return np.where(inside, amp * np.sin(np.pi * (x - run_in_m) / cone_spacing_m), 0.0)

    speed = g["speed_kmh"] * KMH
    return Manoeuvre(
        name=f"slalom_{cone_spacing_m:g}m", vehicle=vehicle,
        duration_s=float(np.max((run_in_m + length + 20.0) / speed)),
        initial_speed_mps=speed, road=Road(mu=g["mu"]),
        driver=Driver(PathFollower(path_y, lookahead_s=0.6, min_lookahead_m=4.0), SpeedHold(lambda t: speed)),
        conditions={"speed_kmh": g["speed_kmh"], "mu": g["mu"], "cone_spacing_m": np.full(speed.size, cone_spacing_m)},
    )


def constant_radius(
    vehicle: VehicleParams,
    radius_m: float = 40.0,
    mu: Sequence[float] = (0.3, 0.5, 1.0),
    direction: Sequence[str] = ("left",),
    speed_from_kmh: float = 10.0,
    ramp_mps2: float = 0.3,
    duration_s: float = 40.0,
) -> Manoeuvre:
    """Steady-state circle of ``radius_m`` with the speed demand ramping slowly (quasi-steady handling)."""
    g = grid(mu=mu, direction=list(direction))
    sign = _direction(g["direction"])
    v0 = speed_from_kmh * KMH
    return Manoeuvre(
        name="constant_radius", vehicle=vehicle, duration_s=duration_s, initial_speed_mps=np.full(sign.size, v0),
        road=Road(mu=g["mu"]),
        driver=Driver(CircleFollower(radius_m, sign), SpeedHold(lambda t: v0 + ramp_mps2 * t)),
        conditions={"mu": g["mu"], "direction": sign, "radius_m": np.full(sign.size, radius_m)},
    )


def random_steer(
    vehicle: VehicleParams,
    speeds_kmh: Sequence[float] = (30, 60, 90),
    mu: Sequence[float] = (0.3, 0.6, 1.0),
    rms_steering_wheel_deg: float = 30.0,
    bandwidth_hz: float = 1.0,
    duration_s: float = 30.0,
    seed: int = 0,
) -> Manoeuvre:
    """Band-limited random steering (a sum of 24 sinusoids, random frequency and phase per run)."""
    g = grid(speed_kmh=speeds_kmh, mu=mu)
    runs = g["mu"].size
    rng = np.random.default_rng(seed)
    freqs = rng.uniform(0.05, bandwidth_hz, size=(24, runs))
    phases = rng.uniform(0, 2 * np.pi, size=(24, runs))
    # each component's amplitude so the sum has the requested rms
    amp = math.radians(rms_steering_wheel_deg) * math.sqrt(2.0 / 24)
    ramp_in = 2.0
    steer = OpenLoopSteer(lambda t: amp * smooth_step(t, 0.0, ramp_in) * np.sin(2 * np.pi * freqs * t + phases).sum(axis=0))
    speed = g["speed_kmh"] * KMH
    return Manoeuvre(
        name="random_steer", vehicle=vehicle, duration_s=duration_s, initial_speed_mps=speed, road=Road(mu=g["mu"]),
        driver=Driver(steer, SpeedHold(lambda t: speed)),
        conditions={"speed_kmh": g["speed_kmh"], "mu": g["mu"], "seed": np.full(runs, seed)},
    )


# -- seed 001 traction-loss events (Formula Student) ----------------------------------------------

def standstill_launch(
    vehicle: VehicleParams = FORMULA_STUDENT,
    throttle: Sequence[float] = (0.6, 0.8, 1.0),
    mu: Sequence[float] = (0.3, 0.5, 0.7, 1.0),
    launch_at_s: float = 1.0,
    duration_s: float = 4.0,
    threshold_mps: float = 2.0,
) -> Manoeuvre:
    """From rest, the throttle snaps open: the rear wheels spin up before the car gets going."""
    g = grid(throttle=throttle, mu=mu)
    pedal = g["throttle"]
    pedals = ScriptedPedals(throttle=lambda t: pedal * smooth_step(t, launch_at_s, 0.1))
    return Manoeuvre(
        name="standstill", vehicle=vehicle, duration_s=duration_s, initial_speed_mps=np.zeros(pedal.size),
        road=Road(mu=g["mu"]), driver=Driver(PathFollower(lambda x: 0.0 * x), pedals),
        conditions={"throttle": pedal, "mu": g["mu"]},
        traction_event=TractionEvent("STANDSTILL", threshold_mps, 0.5, event_s=launch_at_s, prep_s=0.0),
    )


def braking_lockup(
    vehicle: VehicleParams = FORMULA_STUDENT,
    speeds_kmh: Sequence[float] = (50, 70, 90),
    brake: Sequence[float] = (0.7, 1.0),
    mu: Sequence[float] = (0.3, 0.5, 1.0),
    brake_at_s: float = 1.5,
    low_mu_patch: tuple[float, float, float] | None = None,
    duration_s: float = 5.0,
    threshold_mps: float = 3.0,
) -> Manoeuvre:
    """Straight line at speed, then a hard brake application; on low μ the wheels lock.

    ``low_mu_patch`` = (x0_m, x1_m, μ) puts a slippery stretch across the road (the brake happens on
    whatever surface the car is on).
    """
    g = grid(speed_kmh=speeds_kmh, brake=brake, mu=mu)
    speed = g["speed_kmh"] * KMH
    pedal = g["brake"]
    pedals = SpeedThenPedals(lambda t: speed, brake_at_s, ScriptedPedals(brake=lambda t: pedal * smooth_step(t, brake_at_s, 0.15)))
    patches = () if low_mu_patch is None else (Patch(low_mu_patch[0], low_mu_patch[1], low_mu_patch[2]),)
    return Manoeuvre(
        name="lockup", vehicle=vehicle, duration_s=duration_s, initial_speed_mps=speed,
        road=Road(mu=g["mu"], patches=patches), driver=Driver(PathFollower(lambda x: 0.0 * x), pedals),
        conditions={"speed_kmh": g["speed_kmh"], "brake": pedal, "mu": g["mu"]},
        traction_event=TractionEvent("LOCKUP", threshold_mps, 0.5, event_s=brake_at_s),
    )


def _corner_limit_speed(vehicle: VehicleParams, mu: np.ndarray, radius_m: float, fraction: float) -> np.ndarray:
    return np.sqrt(fraction * mu * vehicle.tyre.peak_friction * vehicle.gravity_mps2 * radius_m)


def power_oversteer(
    vehicle: VehicleParams = FORMULA_STUDENT,
    mu: Sequence[float] = (0.3, 0.5, 0.7, 1.0),
    throttle: Sequence[float] = (0.4, 0.7, 1.0),
    radius_m: float = 15.0,
    corner_fraction: float = 0.6,
    throttle_at_s: float = 4.0,
    pulse_s: float = 1.0,
    duration_s: float = 8.0,
    threshold_mps: float = 1.5,
) -> Manoeuvre:
    """Steady cornering at ``corner_fraction`` of the limit, then the throttle opens mid-corner for
    ``pulse_s`` before the driver lifts (the car may or may not catch the slide)."""
    g = grid(mu=mu, throttle=throttle)
    speed = _corner_limit_speed(vehicle, g["mu"], radius_m, corner_fraction)
    pedal = g["throttle"]
    def pulse(t):
        return pedal * (smooth_step(t, throttle_at_s, 0.1) - smooth_step(t, throttle_at_s + pulse_s, 0.2))
    pedals = SpeedThenPedals(lambda t: speed, throttle_at_s, ScriptedPedals(throttle=pulse))
    return Manoeuvre(
        name="powerover", vehicle=vehicle, duration_s=duration_s, initial_speed_mps=speed, road=Road(mu=g["mu"]),
        driver=Driver(CircleFollower(radius_m, 1.0), pedals),
        conditions={"mu": g["mu"], "throttle": pedal, "speed_kmh": speed / KMH},
        traction_event=TractionEvent("POWEROVER", threshold_mps, 0.5, event_s=throttle_at_s),
    )


def liftoff_oversteer(
    vehicle: VehicleParams = FORMULA_STUDENT,
    mu: Sequence[float] = (0.3, 0.5, 0.7, 1.0),
    corner_fraction: Sequence[float] = (0.85, 0.95),
    radius_m: float = 20.0,
    lift_at_s: float = 4.0,
    duration_s: float = 7.0,
    threshold_mps: float = 1.0,
) -> Manoeuvre:
    """Cornering near the limit on the throttle, then the throttle snaps shut (engine braking on the
    rear, load moves forward)."""
    g = grid(mu=mu, corner_fraction=corner_fraction)
    speed = _corner_limit_speed(vehicle, g["mu"], radius_m, g["corner_fraction"])
    pedals = SpeedThenPedals(lambda t: speed, lift_at_s, ScriptedPedals())
    return Manoeuvre(
        name="liftoff", vehicle=vehicle, duration_s=duration_s, initial_speed_mps=speed, road=Road(mu=g["mu"]),
        driver=Driver(CircleFollower(radius_m, 1.0), pedals),
        conditions={"mu": g["mu"], "corner_fraction": g["corner_fraction"], "speed_kmh": speed / KMH},
        traction_event=TractionEvent("LIFTOFF", threshold_mps, 0.5, event_s=lift_at_s),
    )


def corner_understeer(
    vehicle: VehicleParams = FORMULA_STUDENT,
    mu: Sequence[float] = (0.3, 0.5, 0.7, 1.0),
    overspeed: Sequence[float] = (1.3, 1.6, 1.9),
    radius_m: float = 15.0,
    turn_in_s: float = 2.0,
    duration_s: float = 5.0,
    threshold_mps: float = 0.75,
) -> Manoeuvre:
    """Straight approach ``overspeed`` × faster than the corner's limit, then full turn-in for a circle
    of ``radius_m`` with the throttle held where it was: the fronts saturate and the car runs wide.
    The threshold is lower than the others': sliding fronts turn at u = V·cos α, so their slip only
    reaches ≈1 m/s at α ≈ 20°; ordinary cornering on this radius gives up to ≈0.7 m/s."""
    g = grid(mu=mu, overspeed=overspeed)
    speed = _corner_limit_speed(vehicle, g["mu"], radius_m, 1.0) * g["overspeed"]
    road_wheel = math.atan(vehicle.wheelbase_m / radius_m)
    steer = OpenLoopSteer(lambda t: road_wheel * vehicle.steering_ratio * smooth_step(t, turn_in_s, 0.25))
    return Manoeuvre(
        name="understeer", vehicle=vehicle, duration_s=duration_s, initial_speed_mps=speed, road=Road(mu=g["mu"]),
        driver=Driver(steer, SpeedThenPedals(lambda t: speed, turn_in_s)),   # holds the throttle through the corner
        conditions={"mu": g["mu"], "overspeed": g["overspeed"], "speed_kmh": speed / KMH},
        traction_event=TractionEvent("UNDERSTEER", threshold_mps, 0.5, event_s=turn_in_s),
    )


def lockup_brake_pedal(vehicle: VehicleParams, mu: np.ndarray) -> np.ndarray:
    """The brake pedal (fraction of full) at which the first axle reaches its peak braking force in a
    straight-line stop on road friction ``mu``: quasi-static, with the longitudinal load transfer
    m·a·h/L and the deceleration the brakes alone give (drag, rolling resistance and the tyres' load
    sensitivity ignored). Above it that axle's wheels lock; the normal-driving braking runs stay under it."""
    p = vehicle
    grip = np.asarray(mu, dtype=float) * p.tyre.peak_friction
    # the plant gives each wheel max_brake_torque·(its axle's share) at full pedal (VehicleModel._brake_torques),
    # so the four wheels together get twice max_brake_torque_nm
    wheel_force_per_pedal = 2.0 * p.max_brake_torque_nm / p.wheel_radius_m    # N at full pedal, all wheels
    decel_per_pedal = wheel_force_per_pedal / p.mass_kg
    weight, h, length = p.mass_kg * p.gravity_mps2, p.cg_height_m, p.wheelbase_m
    rear_grip = grip * p.rear_grip_factor
    # axle force at pedal x: share·x·F; axle grip: μ·(static ± m·a(x)·h/L), a(x) = x·F/m
    front_need = wheel_force_per_pedal * p.brake_front_share - grip * p.mass_kg * decel_per_pedal * h / length
    rear_need = wheel_force_per_pedal * (1 - p.brake_front_share) + rear_grip * p.mass_kg * decel_per_pedal * h / length
    front = np.where(front_need > 0, grip * weight * p.cg_to_rear_m / length / np.maximum(front_need, 1e-9), np.inf)
    rear = rear_grip * weight * p.cg_to_front_m / length / rear_need
    return np.minimum(front, rear)


def hard_braking(
    vehicle: VehicleParams = FORMULA_STUDENT,
    speeds_kmh: Sequence[float] = (50, 80),
    lockup_fraction: Sequence[float] = (0.7, 0.85, 0.95),
    mu: Sequence[float] = (0.4, 0.7, 1.0),
    brake_at_s: float = 1.5,
    duration_s: float = 5.0,
    threshold_mps: float = 3.0,
) -> Manoeuvre:
    """Normal driving: a hard stop with the pedal at ``lockup_fraction`` of :func:`lockup_brake_pedal`,
    just under lock-up (the brake false alarms of the foreign car). Labelled like the lock-up runs (same
    T), so a wheel that does slip past T is still a LOCKUP, never called GRIP by fiat."""
    g = grid(speed_kmh=speeds_kmh, lockup_fraction=lockup_fraction, mu=mu)
    speed = g["speed_kmh"] * KMH
    pedal = np.clip(g["lockup_fraction"] * lockup_brake_pedal(vehicle, g["mu"]), 0.0, 1.0)
    pedals = SpeedThenPedals(lambda t: speed, brake_at_s, ScriptedPedals(brake=lambda t: pedal * smooth_step(t, brake_at_s, 0.3)))
    return Manoeuvre(
        name="braking", vehicle=vehicle, duration_s=duration_s, initial_speed_mps=speed,
        road=Road(mu=g["mu"]), driver=Driver(PathFollower(lambda x: 0.0 * x), pedals),
        conditions={"speed_kmh": g["speed_kmh"], "lockup_fraction": g["lockup_fraction"], "brake": pedal, "mu": g["mu"]},
        traction_event=TractionEvent("LOCKUP", threshold_mps, 0.5, event_s=brake_at_s),
    )


def steady_cornering(
    vehicle: VehicleParams = FORMULA_STUDENT,
    mu: Sequence[float] = (0.4, 0.7, 1.0),
    corner_fraction: Sequence[float] = (0.5, 0.7, 0.85),
    radius_m: float = 20.0,
    duration_s: float = 7.0,
    threshold_mps: float = 0.75,
) -> Manoeuvre:
    """Normal driving: a circle of ``radius_m`` at ``corner_fraction`` of the limit speed, held with
    the throttle, no lift and no pulse (the lift-off false alarms of the foreign car). Labelled with
    the understeer runs' T, so a car that does run wide is an UNDERSTEER, not GRIP by fiat."""
    g = grid(mu=mu, corner_fraction=corner_fraction)
    speed = _corner_limit_speed(vehicle, g["mu"], radius_m, g["corner_fraction"])
    return Manoeuvre(
        name="cornering", vehicle=vehicle, duration_s=duration_s, initial_speed_mps=speed, road=Road(mu=g["mu"]),
        driver=Driver(CircleFollower(radius_m, 1.0), SpeedHold(lambda t: speed)),
        conditions={"mu": g["mu"], "corner_fraction": g["corner_fraction"], "speed_kmh": speed / KMH},
        traction_event=TractionEvent("UNDERSTEER", threshold_mps, 0.5, event_s=None),
    )


TRACTION_SCENARIOS = {
    "standstill": standstill_launch,
    "lockup": braking_lockup,
    "powerover": power_oversteer,
    "liftoff": liftoff_oversteer,
    "understeer": corner_understeer,
    "braking": hard_braking,
    "cornering": steady_cornering,
}
