"""An electric car on a chassis dynamometer with hydraulic brakes and regeneration (seed 002), batched.

Longitudinal only. Per run: speed v, wheel-cylinder pressure p, master-cylinder pressure p_mc (lagged
pedal), battery state of charge. Inputs: accelerator and brake pedal (0..1).

Equations::

    ṗ = k/(π²·r⁴) · C_d·A_v·√(2|Δp|/ρ) · sign(Δp),   Δp = p_mc − p        (seed 002 eq. 20)
    T_hyd = p · Σ_wheels 2·μ_pad·A_piston·r_eff                            (both pad faces)
    T_m   = pedal_a·T_max (≤ P_max/ω_m)  −  regen(pedal_b),  ω_m = v/R·N
    m·v̇   = T_m·N·η^±1/R − T_hyd/R − (f_0 + f_2·v²)                       (dyno road load)
    V_batt = OCV(SoC) − R_i·I,  P_batt = V_batt·I = T_m·ω_m/η_m^±1 + P_aux,  ṠoC = −I/(3600·Q)

Eq. 20 is integrated exactly over each step with p_mc held (√|Δp| falls linearly in time), so the
pressure settles without chatter. Regeneration is parallel to the hydraulics: the brake pedal asks
for regen torque up to a limit (faded out below 10 km/h), the master cylinder follows the pedal
mechanically; with both pedals released a small coast regen acts (motor torque and battery current
turn negative during braking, which is what the seed's features rely on). Brake torque acts as
friction: a stopped car stays stopped. Sensor signals match the seed's CAN list: vehicle speed, motor
speed and torque, battery voltage, current and SoC; the truth is the wheel-cylinder pressure (MPa).

Parameters (:class:`EvParams`): mass 1360 kg, gear 7.881, transmission 96 %, tyre radius 0.295 m,
C_d 0.32, wheelbase 2.50 m, battery 326 V / 66 Ah, motor 144 N·m / 45 kW — all seed 002 Table I.
Assumed (the seed gives none): frontal area 2.3 m², rolling resistance 0.011, battery internal
resistance 0.10 Ω and OCV 300 → 352 V over SoC 0 → 1 (326 V at half charge), auxiliary load 400 W,
motor efficiency 92 %, regen limit 70 N·m / 30 kW, hydraulics k = 4·10⁶ N/m, piston radius 27 mm
front / 19 mm rear, C_d = 0.7, valve area 1 mm², DOT-4 fluid ρ = 1050 kg/m³, pad μ 0.4, effective
radii 0.11 / 0.10 m, master cylinder 10 MPa at full pedal with a 60 ms pedal lag. With these a 5 MPa
step settles in ≈0.1 s and 5 MPa decelerates the car at ≈0.7 g.

Not modelled: ABS valve cycling, the outlet valve and pump, brake fade, tyre slip (the dyno rolls),
motor and inverter thermal limits, battery dynamics beyond R_i (no RC branches), cell balancing.

Example::

    ev = EvOnDyno(batch=4)
    ev.set_pedals(accelerator=0.0, brake=0.5)
    ev.step(0.01); ev.signals()["true_brake_pressure_mpa"]
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from edge.errors import EdgeValueError

GRAVITY_MPS2 = 9.80665


@dataclasses.dataclass(frozen=True)
class HydraulicBrakeParams:
    """Wheel-cylinder pressure dynamics of seed 002 eq. 20 and the torque the pressure makes."""

    spring_stiffness_n_per_m: float = 4.0e6       # k_FW
    piston_radius_m: float = 0.027                # r_FW (front caliper; eq. 20 uses this one)
    rear_piston_radius_m: float = 0.019
    flow_coefficient: float = 0.7                 # C_d
    valve_area_m2: float = 1.0e-6                 # A_v
    fluid_density_kg_m3: float = 1050.0           # ρ, DOT 4
    pad_friction: float = 0.4
    front_effective_radius_m: float = 0.11
    rear_effective_radius_m: float = 0.10
    max_master_pressure_pa: float = 10.0e6
    pedal_lag_s: float = 0.06

    @property
    def rate_constant(self) -> float:
        """K in ṗ = K·√|Δp|: k/(π²r⁴)·C_d·A_v·√(2/ρ), in Pa^½/s."""
        return (self.spring_stiffness_n_per_m / (math.pi**2 * self.piston_radius_m**4)
                * self.flow_coefficient * self.valve_area_m2 * math.sqrt(2.0 / self.fluid_density_kg_m3))

    @property
    def torque_per_pa(self) -> float:
        """Total brake torque on the four wheels per pascal of wheel-cylinder pressure (N·m/Pa)."""
        front = 2 * 2 * self.pad_friction * math.pi * self.piston_radius_m**2 * self.front_effective_radius_m
        rear = 2 * 2 * self.pad_friction * math.pi * self.rear_piston_radius_m**2 * self.rear_effective_radius_m
        return front + rear


def wheel_cylinder_pressure_step(pressure_pa: np.ndarray, master_pa: np.ndarray, dt_s: float, rate_constant: float) -> np.ndarray:
    """Exact solution of ṗ = K·√|p_mc − p|·sign(p_mc − p) over ``dt_s`` with p_mc constant."""
    delta = master_pa - pressure_pa
    root = np.sqrt(np.abs(delta))
    remaining = np.maximum(root - 0.5 * rate_constant * dt_s, 0.0)
    return master_pa - np.sign(delta) * remaining**2


@dataclasses.dataclass(frozen=True)
class EvParams:
    mass_kg: float = 1360.0
    gear_ratio: float = 7.881
    transmission_efficiency: float = 0.96
    tyre_radius_m: float = 0.295
    drag_coefficient: float = 0.32
    wheelbase_m: float = 2.50
    frontal_area_m2: float = 2.3
    rolling_resistance: float = 0.011
    battery_nominal_v: float = 326.0
    battery_capacity_ah: float = 66.0
    battery_resistance_ohm: float = 0.10
    ocv_empty_v: float = 300.0
    ocv_full_v: float = 352.0
    auxiliary_load_w: float = 400.0
    motor_max_torque_nm: float = 144.0
    motor_peak_power_w: float = 45_000.0
    motor_efficiency: float = 0.92
    regen_max_torque_nm: float = 70.0
    regen_max_power_w: float = 30_000.0
    regen_fade_speed_mps: float = 10 / 3.6
    coast_regen_torque_nm: float = 8.0
    brakes: HydraulicBrakeParams = dataclasses.field(default_factory=HydraulicBrakeParams)
    air_density_kg_m3: float = 1.2

    def road_load_n(self, speed_mps: np.ndarray) -> np.ndarray:
        """What the dynamometer emulates: rolling resistance plus aerodynamic drag (N, opposing motion)."""
        drag = 0.5 * self.air_density_kg_m3 * self.drag_coefficient * self.frontal_area_m2 * speed_mps**2
        rolling = self.rolling_resistance * self.mass_kg * GRAVITY_MPS2 * np.tanh(speed_mps / 0.1)
        return rolling + drag

    def ocv_v(self, soc: np.ndarray) -> np.ndarray:
        return self.ocv_empty_v + (self.ocv_full_v - self.ocv_empty_v) * soc


class EvOnDyno:
    """The EV, ``batch`` runs at once. Semi-implicit Euler for speed and charge, exact hydraulics."""

    def __init__(self, params: EvParams | None = None, batch: int = 1, soc0: float | np.ndarray = 0.8):
        if batch < 1:
            raise EdgeValueError(f"batch must be >= 1, got {batch}")
        soc0 = np.asarray(soc0, dtype=float)
        if soc0.shape not in ((), (batch,)) or not np.all((soc0 >= 0.0) & (soc0 <= 1.0)):
            raise EdgeValueError(f"soc0 must be in [0, 1], a scalar or one per run ({batch}), got {soc0}")
        self.params = params if params is not None else EvParams()
        self.batch = int(batch)
        self.t_s = 0.0
        self.speed_mps = np.zeros(batch)
        self.pressure_pa = np.zeros(batch)
        self.master_pa = np.zeros(batch)
        self.soc = np.broadcast_to(soc0, (batch,)).astype(float)
        self.accelerator = np.zeros(batch)
        self.brake = np.zeros(batch)
        self._update_outputs()

    def set_pedals(self, accelerator=None, brake=None) -> None:
        """Pedal positions 0..1 (scalars or one per run); None keeps the current one."""
        if accelerator is not None:
            self.accelerator = self._pedal("accelerator", accelerator)
        if brake is not None:
            self.brake = self._pedal("brake", brake)

    def _pedal(self, name: str, value) -> np.ndarray:
        array = np.broadcast_to(np.asarray(value, dtype=float), (self.batch,)).copy()
        if not np.all(np.isfinite(array)):
            raise EdgeValueError(f"{name} pedal must be finite, got {value}")
        return np.clip(array, 0.0, 1.0)

    def motor_torque_nm(self) -> np.ndarray:
        p = self.params
        omega = self.speed_mps / p.tyre_radius_m * p.gear_ratio
        drive = self.accelerator * p.motor_max_torque_nm
        drive = np.minimum(drive, p.motor_peak_power_w / np.maximum(omega, 1e-3))
        fade = np.clip((self.speed_mps - 0.3 * p.regen_fade_speed_mps) / (0.7 * p.regen_fade_speed_mps), 0.0, 1.0)
        coast = np.where((self.accelerator < 0.02) & (self.brake < 0.02), p.coast_regen_torque_nm, 0.0)
        regen = np.minimum(self.brake * 2.0 * p.regen_max_torque_nm + coast, p.regen_max_torque_nm)
        regen = np.minimum(regen, p.regen_max_power_w / np.maximum(omega, 1e-3)) * fade
        return drive - regen

    def step(self, dt_s: float) -> None:
        dt = float(dt_s)
        if not (math.isfinite(dt) and dt > 0):
            raise EdgeValueError(f"step needs a finite dt_s > 0, got {dt_s!r}")
        p, b = self.params, self.params.brakes
        lag = 1.0 - math.exp(-dt / b.pedal_lag_s)
        self.master_pa = self.master_pa + lag * (self.brake * b.max_master_pressure_pa - self.master_pa)
        self.pressure_pa = wheel_cylinder_pressure_step(self.pressure_pa, self.master_pa, dt, b.rate_constant)
        torque = self.motor_torque_nm()
        efficiency = np.where(torque >= 0, p.transmission_efficiency, 1.0 / p.transmission_efficiency)
        drive_force = torque * p.gear_ratio * efficiency / p.tyre_radius_m
        brake_force = self.pressure_pa * b.torque_per_pa / p.tyre_radius_m
        net = drive_force - p.road_load_n(self.speed_mps)
        # brakes are friction: they stop the car and hold it, never push it backwards
        stopping = self.speed_mps * p.mass_kg / dt + net
        applied = np.minimum(brake_force, np.maximum(stopping, 0.0))
        self.speed_mps = np.maximum(self.speed_mps + dt * (net - applied) / p.mass_kg, 0.0)
        self._update_outputs(torque)
        self.soc = np.clip(self.soc - self._current * dt / (3600.0 * p.battery_capacity_ah), 0.0, 1.0)
        self.t_s += dt

    def _update_outputs(self, torque: np.ndarray | None = None) -> None:
        p = self.params
        torque = self.motor_torque_nm() if torque is None else torque
        omega = self.speed_mps / p.tyre_radius_m * p.gear_ratio
        mechanical = torque * omega
        electrical = np.where(mechanical >= 0, mechanical / p.motor_efficiency, mechanical * p.motor_efficiency)
        power = electrical + p.auxiliary_load_w
        ocv = p.ocv_v(self.soc)
        # P = (OCV − R·I)·I  →  I = (OCV − √(OCV² − 4RP)) / 2R
        disc = np.maximum(ocv**2 - 4 * p.battery_resistance_ohm * power, 0.0)
        self._current = (ocv - np.sqrt(disc)) / (2 * p.battery_resistance_ohm)
        self._voltage = ocv - p.battery_resistance_ohm * self._current
        self._torque = torque
        self._omega = omega

    def signals(self) -> dict[str, np.ndarray]:
        """CAN-style readings (B,) and the truth: ``true_brake_pressure_mpa`` (wheel cylinder)."""
        p = self.params
        return {
            "vehicle_speed_kmh": self.speed_mps * 3.6,
            "motor_speed_rpm": self._omega * 60 / (2 * math.pi),
            "motor_torque_nm": self._torque.copy(),
            "battery_voltage_v": self._voltage.copy(),
            "battery_current_a": self._current.copy(),
            "soc_pct": self.soc * 100.0,
            "accelerator_pedal": self.accelerator.copy(),
            "true_brake_pressure_mpa": self.pressure_pa / 1e6,
            "true_master_pressure_mpa": self.master_pa / 1e6,
            "true_hydraulic_torque_nm": self.pressure_pa * p.brakes.torque_per_pa,
            "true_brake_pedal": self.brake.copy(),
        }
