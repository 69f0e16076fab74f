"""Brushed DC gear motor, referred to the gearbox output shaft, and the seed's identified response.

Model (armature inductance neglected, as in seed 004 eq. 3.5–3.8; the electrical time constant of a
small gear motor is about a millisecond, below the 1 kHz plant step)::

    i   = (V − K_e·ω) / R                 armature current, A (0 when the bridge coasts: open circuit)
    τ_m = K_t·i − b_v·ω                   torque on the wheel from the motor, N·m
    J·ω̇ = τ_m + τ_f − τ_load              τ_f: dry friction, |τ_f| ≤ τ_s at rest, = −τ_c·sign(ω) moving

ω is the output shaft speed relative to the motor housing (rad/s). K_t already includes the gearbox
efficiency (so K_t < K_e). J is the rotor inertia reflected through the gearbox (N²·J_rotor); the
plant that carries the motor adds the wheel and everything else the shaft drives. Dry friction is the
plant's job (it needs the whole mechanism's inertia to decide stick or slip), the parameters live here.

With friction ignored, a free wheel of inertia J_w on the shaft responds to a voltage step as the first
order G(s) = K/(1 + T·s), with K = K_t/(K_t·K_e + R·b_v) (rad/s per V) and T = (J + J_w)·R/(K_t·K_e + R·b_v).
Dry friction adds the break-away voltage V_ba = τ_s·R/K_t below which a stalled motor does not start
(seed 004 §5.1.2: adding it to the controller output worked better than more gain).

The seed's identified response and its units
--------------------------------------------
Seed 004 eq. 3.9 gives G(s) = 0.004124/(1 + 5.428 s) without units. Read literally (seconds, rad/s or
m/s per volt) it cannot be this motor: 350 rpm at 12 V is 3.05 rad/s per volt, and a 5.4 s time
constant would limit a 12 V step to ≈0.26 m/s² of wheel acceleration, far below the 2.34 m/s² the same
seed requires for balancing (eq. 3.2). One reading makes every number consistent: the input is the
8-bit PWM command (0..255 = full duty, i.e. 11.1 V battery − 1.4 V L298N drop = 9.7 V at the
terminals), the output wheel rim speed in m/s, and time in 10 ms control samples. Then
K = 0.004124·255/9.7/0.0385 m = 2.82 rad/s per V (323 rpm at 12 V, just under the rated no-load
350 rpm) and T = 54 ms, a normal mechanical time constant for a 37 mm gear motor with a wheel.
:func:`seed_identified_response` applies this reading; its arguments say the assumptions, so another
reading is one call away. :func:`motor_from_first_order` builds motor parameters whose free-wheel step
matches a given (K, T).

Not modelled: armature inductance, gear backlash and compliance, brush voltage drop, heating, current
limit of the driver (the L298N's ≈2 A is not enforced), cogging.

Example::

    gain, tau = seed_identified_response(wheel_radius_m=0.0385)
    motor = motor_from_first_order(gain, tau, wheel_inertia_kgm2=4e-5)
    motor.breakaway_voltage_v       # ≈ 0.9 V
"""

from __future__ import annotations

import dataclasses
import math

from edge.errors import EdgeValueError

#: Seed 004 eq. 3.9, as printed: G(s) = SEED_GAIN / (1 + SEED_TIME_CONSTANT·s), units not stated.
SEED_GAIN = 0.004124
SEED_TIME_CONSTANT = 5.428


@dataclasses.dataclass(frozen=True)
class DCMotorParams:
    """One gear motor at its output shaft. Units in the names; see the module docstring for the model."""

    resistance_ohm: float
    torque_constant_nm_per_a: float     # K_t, gearbox efficiency included
    back_emf_v_s_per_rad: float         # K_e
    viscous_nm_s_per_rad: float         # b_v, gearbox and bearing viscous friction
    rotor_inertia_kgm2: float           # J, rotor reflected through the gearbox
    static_friction_nm: float           # τ_s, break-away torque at rest
    coulomb_friction_nm: float          # τ_c, dry friction while turning (≤ τ_s)
    rated_voltage_v: float = 12.0

    def __post_init__(self) -> None:
        for name in ("resistance_ohm", "torque_constant_nm_per_a", "back_emf_v_s_per_rad", "rated_voltage_v"):
            if not getattr(self, name) > 0:
                raise EdgeValueError(f"DCMotorParams.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("viscous_nm_s_per_rad", "rotor_inertia_kgm2", "static_friction_nm", "coulomb_friction_nm"):
            if not getattr(self, name) >= 0:
                raise EdgeValueError(f"DCMotorParams.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.coulomb_friction_nm > self.static_friction_nm:
            raise EdgeValueError(
                f"coulomb_friction_nm ({self.coulomb_friction_nm}) must not exceed static_friction_nm "
                f"({self.static_friction_nm}); set them equal for plain Coulomb friction"
            )

    @property
    def electrical_damping_nm_s_per_rad(self) -> float:
        """K_t·K_e/R: the braking torque per rad/s of a motor whose terminals are held at a fixed voltage."""
        return self.torque_constant_nm_per_a * self.back_emf_v_s_per_rad / self.resistance_ohm

    @property
    def breakaway_voltage_v(self) -> float:
        """Voltage below which a stalled motor stays stalled: τ_s·R/K_t."""
        return self.static_friction_nm * self.resistance_ohm / self.torque_constant_nm_per_a

    def stall_torque_nm(self, voltage_v: float) -> float:
        """Electrical torque at standstill for a terminal voltage (before friction)."""
        return self.torque_constant_nm_per_a * voltage_v / self.resistance_ohm

    def no_load_speed_rads(self, voltage_v: float) -> float:
        """Steady speed of the bare shaft at ``voltage_v`` with kinetic friction, rad/s (0 below break-away)."""
        drive = self.stall_torque_nm(abs(voltage_v)) - self.coulomb_friction_nm
        if abs(voltage_v) * self.torque_constant_nm_per_a / self.resistance_ohm <= self.static_friction_nm:
            return 0.0
        speed = drive / (self.electrical_damping_nm_s_per_rad + self.viscous_nm_s_per_rad)
        return math.copysign(speed, voltage_v)

    def time_constant_s(self, load_inertia_kgm2: float = 0.0) -> float:
        """T of the linear first-order response with ``load_inertia_kgm2`` on the shaft."""
        damping = self.electrical_damping_nm_s_per_rad + self.viscous_nm_s_per_rad
        return (self.rotor_inertia_kgm2 + load_inertia_kgm2) / damping


def motor_torque_nm(motor: DCMotorParams, voltage_v: float | None, speed_rads: float) -> tuple[float, float]:
    """Smooth motor torque (electrical minus viscous, no dry friction) and armature current.

    ``voltage_v`` None is an open circuit (the bridge coasting): no current, only viscous drag.
    Returns ``(torque_nm, current_a)``.
    """
    if voltage_v is None:
        current = 0.0
    else:
        current = (voltage_v - motor.back_emf_v_s_per_rad * speed_rads) / motor.resistance_ohm
    return motor.torque_constant_nm_per_a * current - motor.viscous_nm_s_per_rad * speed_rads, current


def seed_identified_response(
    wheel_radius_m: float,
    pwm_full_scale: float = 255.0,
    full_scale_voltage_v: float = 11.1 - 1.4,
    sample_period_s: float = 0.010,
    gain: float = SEED_GAIN,
    time_constant: float = SEED_TIME_CONSTANT,
) -> tuple[float, float]:
    """Seed 004's G(s) in SI units under the reading the module docstring argues for.

    The gain is taken as wheel rim speed (m/s) per PWM count, the time constant in control samples.
    Returns ``(gain_radps_per_v, time_constant_s)`` at the motor terminals.
    """
    if not (wheel_radius_m > 0 and pwm_full_scale > 0 and full_scale_voltage_v > 0 and sample_period_s > 0):
        raise EdgeValueError(
            "seed_identified_response needs positive wheel_radius_m, pwm_full_scale, full_scale_voltage_v and "
            f"sample_period_s, got {wheel_radius_m}, {pwm_full_scale}, {full_scale_voltage_v}, {sample_period_s}"
        )
    gain_radps_per_v = gain * pwm_full_scale / full_scale_voltage_v / wheel_radius_m
    return gain_radps_per_v, time_constant * sample_period_s


def motor_from_first_order(
    gain_radps_per_v: float,
    time_constant_s: float,
    wheel_inertia_kgm2: float,
    resistance_ohm: float = 4.0,
    back_emf_v_s_per_rad: float = 0.340,
    torque_constant_nm_per_a: float = 0.19,
    breakaway_voltage_v: float = 0.9,
    coulomb_fraction: float = 0.8,
    rated_voltage_v: float = 12.0,
) -> DCMotorParams:
    """Motor parameters whose free-wheel voltage→speed step is K/(1 + T·s) with a wheel of the given inertia.

    R, K_e and K_t are datasheet-style choices (defaults: a 12 V, 350 rpm, 37 mm planetary gear motor:
    ideal no-load speed 12/0.34 = 35 rad/s ≈ 337 rpm, stall 3 A and 0.57 N·m at 12 V, rated 1 A);
    the viscous friction b_v makes the steady gain K, and the reflected rotor inertia makes the time
    constant T. ``breakaway_voltage_v`` (an assumption: the seed reports the effect, not the value)
    sets the static friction; kinetic friction is ``coulomb_fraction`` of it.
    """
    if not (gain_radps_per_v > 0 and time_constant_s > 0 and wheel_inertia_kgm2 >= 0):
        raise EdgeValueError(
            f"need gain > 0, time constant > 0 and wheel inertia >= 0, got {gain_radps_per_v}, "
            f"{time_constant_s}, {wheel_inertia_kgm2}"
        )
    damping_total = torque_constant_nm_per_a / (resistance_ohm * gain_radps_per_v)   # K_t·K_e/R + b_v, N·m·s/rad
    electrical = torque_constant_nm_per_a * back_emf_v_s_per_rad / resistance_ohm
    viscous = damping_total - electrical
    if viscous < 0:
        raise EdgeValueError(
            f"a gain of {gain_radps_per_v:.3f} rad/s/V is above 1/K_e = {1 / back_emf_v_s_per_rad:.3f}: "
            "no passive motor has it; lower back_emf_v_s_per_rad or check the gain's units"
        )
    rotor_inertia = time_constant_s * damping_total - wheel_inertia_kgm2
    if rotor_inertia < 0:
        raise EdgeValueError(
            f"time constant {time_constant_s} s is shorter than the wheel alone gives "
            f"({wheel_inertia_kgm2 / damping_total:.4f} s); check the units of the identified response"
        )
    static = breakaway_voltage_v * torque_constant_nm_per_a / resistance_ohm
    return DCMotorParams(
        resistance_ohm=resistance_ohm,
        torque_constant_nm_per_a=torque_constant_nm_per_a,
        back_emf_v_s_per_rad=back_emf_v_s_per_rad,
        viscous_nm_s_per_rad=viscous,
        rotor_inertia_kgm2=rotor_inertia,
        static_friction_nm=static,
        coulomb_friction_nm=coulomb_fraction * static,
        rated_voltage_v=rated_voltage_v,
    )
