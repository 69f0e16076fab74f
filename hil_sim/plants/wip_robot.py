"""The two-wheeled inverted pendulum robot of seed 004: nonlinear pitch, travel and yaw, two gear motors.

Coordinates: ``x`` travel of the axle centre along the heading (m), ``ψ`` yaw (rad, positive turning
left), ``θ`` body pitch from upright (rad, positive leaning forward, i.e. towards +x). Body frame
(the IMU's and the camera's): x forward, y left, z up along the body; θ is a positive rotation about
+y. The wheels roll without slip. Lagrange's equations with the motor torques τ_L, τ_R acting between
body and wheels::

    M_xx·ẍ + M_xθ(θ)·θ̈ = (τ_L + τ_R)/r − b·ẋ + m_b·l·sinθ·θ̇²
    M_xθ(θ)·ẍ + M_θθ·θ̈ = m_b·g·l·sinθ − (τ_L + τ_R)
    M_ψψ·ψ̈            = (τ_R − τ_L)·W/(2r) − b_ψ·ψ̇

    M_xx = m_b + 2m_w + 2(I_w + J_m)/r²     M_xθ = m_b·l·cosθ − 2J_m/r
    M_θθ = I_b + m_b·l² + 2J_m              M_ψψ = I_z + (W²/2)(m_w + (I_w + J_m)/r²)

The first line is seed 004 eq. 2.5, F = M·ẍ + b·ẋ + m_p·L·(−sinθ·θ̇² + cosθ·θ̈), with F = Στ/r, m_p = m_b,
L = l and the cart mass M − m_p = 2m_w + 2(I_w + J_m)/r² (wheels, their inertia and the motors' rotors,
which turn with the wheel relative to the body: hence the −2J_m/r coupling). The second is the
pendulum's rotational equation; unlike the seed's cart, the motor torque reacts on the body (−Στ).
Each motor torque is :func:`~hil_sim.plants.dc_motor.motor_torque_nm` of its terminal voltage and its
shaft speed relative to the body, ω_i = v_i/r − θ̇ (v_L,R = ẋ ∓ ψ̇·W/2), plus dry friction: stuck within
±τ_s when at rest, −τ_c·sign(ω) when turning, decided once per step from the mechanism's inertia
(velocity-level friction) and held over the RK4 step, like the voltage (zero-order hold).

The small-angle unstable pole with the motors open is √(g/L_eff), L_eff = det M(0)/(m_b·l·M_xx)
(:func:`upright_pole_rads`). :func:`linearise` gives the voltage-input model for controller design.

Parameters (:class:`WipRobotParams`) describe a robot like the seed's: three PLA platforms on threaded
rods with a Pi 3B, Coral, 3S 2200 mAh LiPo, L298N and two 12 V 350 rpm gear motors on 77 mm wheels with
1050-ppr encoders. Body mass 1.10 kg with its centre of mass 0.11 m above the axle (the seed gives
neither). With the gear motors' reflected rotor inertia (which dominates the wheels' effective mass)
the upright pole is 8.0 rad/s, a doubling time of 87 ms: a 100 Hz speed→angle→voltage cascade fed an
angle one frame late with 1° rms noise keeps it up (tests/hil/test_plants_robot.py), and so does LQR
at 2° noise. The pole hardly moves with the CoM height (7.5–8.0 rad/s for 0.06–0.16 m) because the
body and rotor inertias grow with it; the seed's remark that more weight on top would have helped
points the same way.

Modes: on the ground (normal); ``hold(True)`` lifts the robot (body fixed, wheels spin free: the
motor identification rig); when |θ| passes ``fall_limit_rad`` the robot is ``fallen`` and when the body
reaches the floor it stays there with the wheels free.

Not modelled: wheel slip, pitch–yaw coupling (centrifugal terms when turning, tilt of the yaw inertia),
uneven floor, the battery's sag and state of charge (terminal voltages are inputs), encoder
quantisation (the device side counts edges), bounce when hitting the floor.

Wiring to the virtual devices: the L298N bridge calls :meth:`WipRobot.set_wheel_voltage` with the
signed terminal voltage (``coast=True`` for an open circuit); the encoders read
:meth:`WipRobot.wheel_angle_rad` (angle of the shaft relative to the body, positive rolling forward,
1050 pulses per revolution); the MPU-6050 reads :meth:`WipRobot.imu_truth`; the camera reads
:meth:`WipRobot.pose`.

Example::

    robot = WipRobot(theta0_rad=math.radians(3))
    robot.attach(clock)                       # stepped at 1 kHz by the SimClock
    robot.set_motor_voltage(2.0, 2.0)
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from edge.errors import EdgeValueError, OperationError
from hil_sim.plants.dc_motor import DCMotorParams, motor_from_first_order, motor_torque_nm, seed_identified_response

GRAVITY_MPS2 = 9.80665

_WHEEL_RADIUS_M = 0.077 / 2
_WHEEL_INERTIA_KGM2 = 4.0e-5
_SIDES = ("left", "right")


def _seed_motor() -> DCMotorParams:
    gain, tau = seed_identified_response(wheel_radius_m=_WHEEL_RADIUS_M)
    return motor_from_first_order(gain, tau, wheel_inertia_kgm2=_WHEEL_INERTIA_KGM2)


@dataclasses.dataclass(frozen=True)
class WipRobotParams:
    """Physical parameters of the robot. Lengths m, masses kg, inertias kg·m², angles rad."""

    body_mass_kg: float = 1.10              # everything that pitches: platforms, rods, Pi, Coral, LiPo, L298N, motors
    com_height_m: float = 0.11              # body centre of mass above the axle
    body_pitch_inertia_kgm2: float = 0.0059  # about the body CoM: a 0.24 m × 0.08 m box of 1.1 kg
    body_yaw_inertia_kgm2: float = 0.0032   # about the vertical axis
    body_top_m: float = 0.22                # highest point of the body above the axle (floor contact)
    wheel_radius_m: float = _WHEEL_RADIUS_M
    wheel_mass_kg: float = 0.045            # each
    wheel_inertia_kgm2: float = _WHEEL_INERTIA_KGM2  # each, about the axle
    track_width_m: float = 0.17             # wheel to wheel
    rolling_damping_kg_s: float = 0.05      # b of seed eq. 2.5 (tyre and floor)
    yaw_damping_nm_s: float = 0.002         # tyre scrub when turning
    motor: DCMotorParams = dataclasses.field(default_factory=_seed_motor)
    battery_full_v: float = 12.6            # 3S LiPo, full
    battery_nominal_v: float = 11.1
    l298n_drop_v: float = 1.4               # the bridge's drop (seed 004 §3.1.2)
    encoder_ppr: int = 1050                 # per wheel revolution
    imu_height_m: float = 0.08              # MPU-6050 above the axle, on the body's centre line
    camera_height_m: float = 0.20
    fall_limit_rad: float = math.radians(45.0)
    stick_speed_rads: float = 0.01          # below this a shaft counts as at rest for static friction
    gravity_mps2: float = GRAVITY_MPS2

    def __post_init__(self) -> None:
        positive = (
            "body_mass_kg", "com_height_m", "body_pitch_inertia_kgm2", "body_yaw_inertia_kgm2", "body_top_m",
            "wheel_radius_m", "wheel_mass_kg", "track_width_m", "battery_full_v", "gravity_mps2",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise EdgeValueError(f"WipRobotParams.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("wheel_inertia_kgm2", "rolling_damping_kg_s", "yaw_damping_nm_s", "l298n_drop_v", "stick_speed_rads"):
            if not getattr(self, name) >= 0:
                raise EdgeValueError(f"WipRobotParams.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 < self.fall_limit_rad < math.pi / 2:
            raise EdgeValueError(f"fall_limit_rad must be in (0, π/2), got {self.fall_limit_rad}")
        if self.body_top_m < self.com_height_m:
            raise EdgeValueError(f"body_top_m ({self.body_top_m}) must be >= com_height_m ({self.com_height_m})")

    # -- derived quantities -------------------------------------------------------------------------
    @property
    def max_terminal_v(self) -> float:
        """Largest terminal voltage the bridge can give on a full battery."""
        return self.battery_full_v - self.l298n_drop_v

    @property
    def floor_angle_rad(self) -> float:
        """|θ| at which the top of the body touches the floor (just past horizontal, the axle is r up)."""
        return math.pi / 2 + math.asin(min(1.0, self.wheel_radius_m / self.body_top_m))

    def mass_matrix(self, theta_rad: float = 0.0) -> tuple[float, float, float, float]:
        """(M_xx, M_xθ, M_θθ, M_ψψ) at pitch ``theta_rad``."""
        r = self.wheel_radius_m
        jm = self.motor.rotor_inertia_kgm2
        m_xx = self.body_mass_kg + 2 * self.wheel_mass_kg + 2 * (self.wheel_inertia_kgm2 + jm) / r**2
        m_xt = self.body_mass_kg * self.com_height_m * math.cos(theta_rad) - 2 * jm / r
        m_tt = self.body_pitch_inertia_kgm2 + self.body_mass_kg * self.com_height_m**2 + 2 * jm
        half_track = self.track_width_m / 2
        m_pp = self.body_yaw_inertia_kgm2 + 2 * half_track**2 * (self.wheel_mass_kg + (self.wheel_inertia_kgm2 + jm) / r**2)
        return m_xx, m_xt, m_tt, m_pp


def upright_pole_rads(params: WipRobotParams) -> float:
    """Unstable pole of the upright robot with the motors open and no damping: √(g/L_eff), 1/s."""
    m_xx, m_xt, m_tt, _ = params.mass_matrix(0.0)
    det = m_xx * m_tt - m_xt**2
    l_eff = det / (params.body_mass_kg * params.com_height_m * m_xx)
    return math.sqrt(params.gravity_mps2 / l_eff)


def linearise(params: WipRobotParams) -> tuple[np.ndarray, np.ndarray]:
    """Continuous small-angle model about upright: ẋ = A·s + B·u, s = (x, θ, ẋ, θ̇), u = voltage on both motors.

    Includes back-EMF and viscous friction of both motors and the rolling damping; dry friction is left
    out (it is not linear). Units: m, rad, m/s, rad/s, V.
    """
    p = params
    m_xx, m_xt, m_tt, _ = p.mass_matrix(0.0)
    det = m_xx * m_tt - m_xt**2
    inv = np.array([[m_tt, -m_xt], [-m_xt, m_xx]]) / det
    r = p.wheel_radius_m
    mot = p.motor
    c = mot.electrical_damping_nm_s_per_rad + mot.viscous_nm_s_per_rad    # per motor, on ω = ẋ/r − θ̇
    k_v = mot.torque_constant_nm_per_a / mot.resistance_ohm                # N·m per V, per motor
    # generalised forces as rows over (x, θ, ẋ, θ̇, u): total torque τ = 2k_v·u − 2c(ẋ/r − θ̇)
    tau = np.array([0.0, 0.0, -2 * c / r, 2 * c, 2 * k_v])
    q_x = tau / r + np.array([0.0, 0.0, -p.rolling_damping_kg_s, 0.0, 0.0])
    q_t = -tau + np.array([0.0, p.body_mass_kg * p.gravity_mps2 * p.com_height_m, 0.0, 0.0, 0.0])
    acc = inv @ np.vstack([q_x, q_t])       # rows: ẍ, θ̈
    a = np.zeros((4, 4))
    a[0, 2] = 1.0
    a[1, 3] = 1.0
    a[2:, :] = acc[:, :4]
    b = np.zeros((4, 1))
    b[2:, 0] = acc[:, 4]
    return a, b


@dataclasses.dataclass(frozen=True)
class RobotState:
    """A snapshot of the robot. Travel and world position in m, angles in rad, rates per second."""

    t_s: float
    x_m: float
    x_dot_mps: float
    theta_rad: float
    theta_dot_rads: float
    yaw_rad: float
    yaw_rate_rads: float
    world_x_m: float
    world_y_m: float
    wheel_angles_rad: tuple[float, float]
    wheel_rates_rads: tuple[float, float]
    motor_currents_a: tuple[float, float]
    fallen: bool
    on_floor: bool
    held: bool


class WipRobot:
    """The robot plant. Step it with :meth:`step` or :meth:`attach` it to a clock.

    ``theta0_rad`` starts it leaning; everything else starts at rest at the origin. The default
    ``max_step_s`` (1 ms) is the integration step; :meth:`step` splits longer intervals.
    """

    def __init__(
        self,
        params: WipRobotParams | None = None,
        theta0_rad: float = 0.0,
        max_step_s: float = 0.001,
    ):
        self._params = params if params is not None else WipRobotParams()
        if not max_step_s > 0:
            raise EdgeValueError(f"max_step_s must be > 0, got {max_step_s}")
        self.max_step_s = float(max_step_s)
        self._k = _Constants(self.params)
        self._voltage: list[float | None] = [0.0, 0.0]
        self.reset(theta0_rad)

    # -- lifecycle ----------------------------------------------------------------------------------
    def reset(self, theta0_rad: float = 0.0) -> None:
        """Back to rest at the origin, upright but for ``theta0_rad``, motors at 0 V, on the ground."""
        theta0 = _finite("theta0_rad", theta0_rad)
        # ground coordinates and rates: x, ψ, θ, ẋ, ψ̇, θ̇
        self._q = [0.0, 0.0, theta0]
        self._qd = [0.0, 0.0, 0.0]
        self._world = [0.0, 0.0]
        self._wheel_angle = [0.0, 0.0]       # shaft relative to body
        self._wheel_rate = [0.0, 0.0]        # used when the wheels are free (held, on the floor)
        self._t_s = 0.0
        self._last_dt_s = self.max_step_s
        self._friction = [0.0, 0.0]
        self._current = [0.0, 0.0]
        self._acc = (0.0, 0.0, 0.0)          # ẍ, ψ̈, θ̈ at the latest state
        self._held = False
        self.fallen = False
        self.on_floor = False
        self._voltage = [0.0, 0.0]
        self._update_outputs()

    def attach(self, clock: Any, period_s: float = 0.001) -> int:
        """Step with ``clock`` (a :class:`hil_sim.clock.SimClock`) every ``period_s``; returns the ticker handle.

        Each tick advances the plant to the tick's time, so plant time equals clock time.
        """
        self._t_s = max(self._t_s, float(clock.now()))
        return clock.add_ticker(period_s, self.advance_to)

    def advance_to(self, t_s: float) -> None:
        """Integrate up to simulated time ``t_s`` (no-op if already there)."""
        remaining = float(t_s) - self._t_s
        if remaining > 1e-12:
            self.step(remaining)

    # -- inputs -------------------------------------------------------------------------------------
    def set_motor_voltage(self, left_v: float | None, right_v: float | None) -> None:
        """Signed terminal voltages after the L298N (V, positive drives forward); None opens the circuit."""
        self._voltage = [self._check_voltage("left_v", left_v), self._check_voltage("right_v", right_v)]

    def set_wheel_voltage(self, side: str, volts: float | None, coast: bool = False) -> None:
        """One side's terminal voltage: the L298N bridge's ``on_voltage(side, volts)``; ``coast`` opens it."""
        index = _side_index(side)
        self._voltage[index] = None if coast else self._check_voltage(f"{side} voltage", volts)

    def hold(self, held: bool = True) -> None:
        """Lift the robot (body fixed, wheels spin free) or put it back down where it is."""
        if held == self._held or self.on_floor:
            self._held = bool(held)      # on the floor the body is fixed and the wheels free either way
            return
        r = self.params.wheel_radius_m
        if held:
            self._wheel_rate = list(self._shaft_rates())
            self._qd = [0.0, 0.0, 0.0]
        else:
            # set down with the body at rest; the wheels' spin becomes travel as they touch the floor
            half = self.params.track_width_m / 2
            v_l, v_r = self._wheel_rate[0] * r, self._wheel_rate[1] * r
            self._qd = [0.5 * (v_l + v_r), (v_r - v_l) / (2 * half), 0.0]
        self._held = bool(held)
        self._update_outputs()

    def push(
        self,
        impulse_ns: float | None = None,
        height_m: float | None = None,
        angle_delta_rad: float | None = None,
    ) -> bool:
        """Disturb the robot: a horizontal impulse (N·s, positive forward) at ``height_m`` above the axle
        (default: the centre of mass), and/or an instant change of pitch by ``angle_delta_rad``.

        Returns False (and does nothing) when the body is not free: held, or lying on the floor.
        """
        if self._held or self.on_floor:
            return False
        if angle_delta_rad is not None:
            delta = _finite("angle_delta_rad", angle_delta_rad)
            self._q[2] += delta
            # the wheels stay where they are, so the shafts turn by −Δθ relative to the body
            self._wheel_angle = [a - delta for a in self._wheel_angle]
        if impulse_ns is not None:
            impulse = _finite("impulse_ns", impulse_ns)
            height = self.params.com_height_m if height_m is None else _finite("height_m", height_m)
            m_xx, m_xt, m_tt, _ = self.params.mass_matrix(self._q[2])
            det = m_xx * m_tt - m_xt**2
            gen_x, gen_t = impulse, impulse * height * math.cos(self._q[2])
            self._qd[0] += (m_tt * gen_x - m_xt * gen_t) / det
            self._qd[2] += (-m_xt * gen_x + m_xx * gen_t) / det
        self._check_fall()
        self._update_outputs()
        return True

    # -- outputs ------------------------------------------------------------------------------------
    @property
    def params(self) -> WipRobotParams:
        """The parameters (fixed for the plant's life: make a new plant to change them)."""
        return self._params

    @property
    def t_s(self) -> float:
        return self._t_s

    @property
    def accelerations(self) -> tuple[float, float, float]:
        """(ẍ m/s², ψ̈ rad/s², θ̈ rad/s²) at the latest state, with the inputs now applied."""
        return self._acc

    @property
    def held(self) -> bool:
        return self._held

    @property
    def pitch_rad(self) -> float:
        return self._q[2]

    @property
    def state(self) -> RobotState:
        return RobotState(
            t_s=self._t_s,
            x_m=self._q[0],
            x_dot_mps=self._qd[0],
            theta_rad=self._q[2],
            theta_dot_rads=self._qd[2],
            yaw_rad=self._q[1],
            yaw_rate_rads=self._qd[1],
            world_x_m=self._world[0],
            world_y_m=self._world[1],
            wheel_angles_rad=(self._wheel_angle[0], self._wheel_angle[1]),
            wheel_rates_rads=self._shaft_rates(),
            motor_currents_a=(self._current[0], self._current[1]),
            fallen=self.fallen,
            on_floor=self.on_floor,
            held=self._held,
        )

    def wheel_angles_rad(self) -> tuple[float, float]:
        """(left, right) shaft angles relative to the body, what the encoders see (rad, positive forward)."""
        return self._wheel_angle[0], self._wheel_angle[1]

    def wheel_angle_rad(self, side: str) -> float:
        return self._wheel_angle[_side_index(side)]

    def motor_currents_a(self) -> tuple[float, float]:
        return self._current[0], self._current[1]

    def energy_j(self) -> float:
        """Kinetic plus potential energy of the mechanism (J), zero potential at the axle height."""
        p = self.params
        if self._held or self.on_floor:
            j = p.wheel_inertia_kgm2 + p.motor.rotor_inertia_kgm2
            kinetic = 0.5 * j * (self._wheel_rate[0] ** 2 + self._wheel_rate[1] ** 2)
        else:
            m_xx, m_xt, m_tt, m_pp = p.mass_matrix(self._q[2])
            xd, pd, td = self._qd
            kinetic = 0.5 * (m_xx * xd * xd + 2 * m_xt * xd * td + m_tt * td * td + m_pp * pd * pd)
        return kinetic + p.body_mass_kg * p.gravity_mps2 * p.com_height_m * math.cos(self._q[2])

    def imu_truth(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """True specific force (m/s², gravity included: upright at rest reads (0, 0, +g)) and angular
        rate (rad/s) in the body frame (x forward, y left, z up) at an IMU ``imu_height_m`` above the axle.

        The plant returns its latest step; ``t_s`` must be within two steps of it, so a device that
        polls a plant nobody steps gets an error instead of stale values.
        """
        self._check_time(t_s)
        p = self.params
        h = p.imu_height_m
        theta = self._q[2]
        xd, psid, thd = self._qd
        xdd, psidd, thdd = self._acc
        s, c = math.sin(theta), math.cos(theta)
        # acceleration of the IMU point in the heading frame (forward, left, up), yaw rate included
        v_fwd = xd + h * c * thd
        a_fwd = xdd + h * (c * thdd - s * thd * thd) - psid * psid * h * s
        a_lat = psid * v_fwd + psidd * h * s
        a_up = -h * (s * thdd + c * thd * thd)
        f_fwd, f_lat, f_up = a_fwd, a_lat, a_up + p.gravity_mps2
        specific_force = np.array([c * f_fwd - s * f_up, f_lat, s * f_fwd + c * f_up])
        angular_rate = np.array([-s * psid, thd, c * psid])
        return specific_force, angular_rate

    def pose(self, t_s: float) -> dict[str, float]:
        """What the camera needs: ``angle_rad`` (the lean, θ) plus where the robot is and faces.

        Keys: ``angle_rad``, ``x_m``/``y_m`` (world position of the axle centre), ``yaw_rad``,
        ``travel_m`` (along the path), ``camera_height_m`` (camera above the floor, tilting with θ).
        """
        self._check_time(t_s)
        p = self.params
        return {
            "angle_rad": self._q[2],
            "x_m": self._world[0],
            "y_m": self._world[1],
            "yaw_rad": self._q[1],
            "travel_m": self._q[0],
            "camera_height_m": p.wheel_radius_m + p.camera_height_m * math.cos(self._q[2]),
        }

    # -- integration --------------------------------------------------------------------------------
    def step(self, dt_s: float) -> None:
        """Advance ``dt_s`` seconds (split into steps of at most ``max_step_s``)."""
        dt_total = float(dt_s)
        if not (math.isfinite(dt_total) and dt_total >= 0):
            raise EdgeValueError(f"step needs a finite dt_s >= 0, got {dt_s!r}")
        n = max(1, math.ceil(dt_total / self.max_step_s - 1e-9))
        h = dt_total / n
        for _ in range(n):
            if h > 0:
                self._step_once(h)
        self._last_dt_s = h if h > 0 else self._last_dt_s

    def _step_once(self, dt: float) -> None:
        if self._held or self.on_floor:
            self._step_free_wheels(dt)
        else:
            self._step_ground(dt)
        self._t_s += dt
        self._update_outputs()

    def _step_ground(self, dt: float) -> None:
        self._friction = self._ground_friction(dt)
        y0 = self._q + self._qd + self._wheel_angle + self._world
        k1 = self._ground_derivative(y0)
        k2 = self._ground_derivative([a + 0.5 * dt * b for a, b in zip(y0, k1, strict=True)])
        k3 = self._ground_derivative([a + 0.5 * dt * b for a, b in zip(y0, k2, strict=True)])
        k4 = self._ground_derivative([a + dt * b for a, b in zip(y0, k3, strict=True)])
        y = [a + dt / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(y0, k1, k2, k3, k4, strict=True)]
        self._q, self._qd = y[0:3], y[3:6]
        self._wheel_angle, self._world = y[6:8], y[8:10]
        self._check_fall()

    def _ground_derivative(self, y: list[float]) -> list[float]:
        x, psi, theta, xd, psid, thd = y[0:6]
        omega_l, omega_r = self._shaft_rates_of(xd, psid, thd)
        tau_l = self._motor_torque(0, omega_l) + self._friction[0]
        tau_r = self._motor_torque(1, omega_r) + self._friction[1]
        xdd, psidd, thdd = self._ground_accel(theta, xd, psid, thd, tau_l, tau_r)
        return [xd, psid, thd, xdd, psidd, thdd, omega_l, omega_r, xd * math.cos(psi), xd * math.sin(psi)]

    def _motor_torque(self, index: int, omega: float) -> float:
        """Same as :func:`motor_torque_nm` (torque only), unrolled: it runs 8 times per step."""
        k = self._k
        volts = self._voltage[index]
        if volts is None:
            return -k.b_v * omega
        return k.k_t_over_r * (volts - k.k_e * omega) - k.b_v * omega

    def _ground_accel(self, theta: float, xd: float, psid: float, thd: float, tau_l: float, tau_r: float):
        k = self._k
        s, c = math.sin(theta), math.cos(theta)
        tau = tau_l + tau_r
        m_xt = k.ml * c - k.m_xt_rotor
        q_x = tau / k.r - k.b_x * xd + k.ml * s * thd * thd
        q_t = k.mgl * s - tau
        det = k.m_xx * k.m_tt - m_xt * m_xt
        xdd = (k.m_tt * q_x - m_xt * q_t) / det
        thdd = (-m_xt * q_x + k.m_xx * q_t) / det
        psidd = ((tau_r - tau_l) * k.yaw_arm - k.b_psi * psid) / k.m_pp
        return xdd, psidd, thdd

    def _shaft_rates_of(self, xd: float, psid: float, thd: float) -> tuple[float, float]:
        k = self._k
        return (xd - psid * k.half) / k.r - thd, (xd + psid * k.half) / k.r - thd

    def _shaft_rates(self) -> tuple[float, float]:
        if self._held or self.on_floor:
            return self._wheel_rate[0], self._wheel_rate[1]
        return self._shaft_rates_of(*self._qd)

    def _ground_friction(self, dt: float) -> list[float]:
        """Dry friction torques for this step: the ones that stop the shafts, within ±τ_s (±τ_c moving)."""
        theta = self._q[2]
        xd, psid, thd = self._qd
        omega = self._shaft_rates_of(xd, psid, thd)
        tau_e = [self._motor_torque(0, omega[0]), self._motor_torque(1, omega[1])]
        base = self._shaft_accel(theta, xd, psid, thd, tau_e[0], tau_e[1])
        unit_l = self._shaft_accel(theta, xd, psid, thd, tau_e[0] + 1.0, tau_e[1])
        unit_r = self._shaft_accel(theta, xd, psid, thd, tau_e[0], tau_e[1] + 1.0)
        coupling = [[unit_l[0] - base[0], unit_r[0] - base[0]], [unit_l[1] - base[1], unit_r[1] - base[1]]]
        return self._solve_friction(omega, base, coupling, dt)

    def _shaft_accel(self, theta, xd, psid, thd, tau_l, tau_r) -> tuple[float, float]:
        xdd, psidd, thdd = self._ground_accel(theta, xd, psid, thd, tau_l, tau_r)
        return self._shaft_rates_of(xdd, psidd, thdd)

    def _solve_friction(self, omega, base, coupling, dt: float) -> list[float]:
        mot = self.params.motor
        limits = [
            mot.static_friction_nm if abs(w) < self.params.stick_speed_rads else mot.coulomb_friction_nm for w in omega
        ]
        friction = [0.0, 0.0]
        # projected Gauss–Seidel on ω_next = ω + dt·(a0 + C·f) = 0 with |f_i| ≤ limit_i
        for _ in range(4):
            for i in range(2):
                j = 1 - i
                want = (-omega[i] / dt - base[i] - coupling[i][j] * friction[j]) / coupling[i][i]
                friction[i] = min(limits[i], max(-limits[i], want))
        return friction

    def _step_free_wheels(self, dt: float) -> None:
        p = self.params
        inertia = p.wheel_inertia_kgm2 + p.motor.rotor_inertia_kgm2
        omega = self._wheel_rate
        tau_e = [motor_torque_nm(p.motor, self._voltage[i], omega[i])[0] for i in range(2)]
        base = [tau_e[i] / inertia for i in range(2)]
        self._friction = self._solve_friction(omega, base, [[1 / inertia, 0.0], [0.0, 1 / inertia]], dt)

        def deriv(w: list[float]) -> list[float]:
            return [(motor_torque_nm(p.motor, self._voltage[i], w[i])[0] + self._friction[i]) / inertia for i in range(2)]

        k1 = deriv(omega)
        k2 = deriv([w + 0.5 * dt * k for w, k in zip(omega, k1, strict=True)])
        k3 = deriv([w + 0.5 * dt * k for w, k in zip(omega, k2, strict=True)])
        k4 = deriv([w + dt * k for w, k in zip(omega, k3, strict=True)])
        new = [w + dt / 6.0 * (a + 2 * b + 2 * c + d) for w, a, b, c, d in zip(omega, k1, k2, k3, k4, strict=True)]
        # angles: exact for the cubic-in-time speed RK4 implies; Simpson's rule on the rate is enough
        mid = [w + 0.5 * dt * k for w, k in zip(omega, k2, strict=True)]
        self._wheel_angle = [a + dt / 6.0 * (w0 + 4 * wm + w1) for a, w0, wm, w1 in zip(self._wheel_angle, omega, mid, new, strict=True)]
        self._wheel_rate = new

    def _check_fall(self) -> None:
        p = self.params
        theta = self._q[2]
        if abs(theta) > p.fall_limit_rad:
            self.fallen = True
        if abs(theta) >= p.floor_angle_rad:
            # the body lands: it stays put, the wheels keep whatever spin they had relative to it
            self._wheel_rate = list(self._shaft_rates_of(*self._qd))
            self._q[2] = math.copysign(p.floor_angle_rad, theta)
            self._qd = [0.0, 0.0, 0.0]
            self.on_floor = True
            self.fallen = True

    def _update_outputs(self) -> None:
        omega = self._shaft_rates()
        self._current = [motor_torque_nm(self.params.motor, self._voltage[i], omega[i])[1] for i in range(2)]
        if self._held or self.on_floor:
            self._acc = (0.0, 0.0, 0.0)
        else:
            theta = self._q[2]
            xd, psid, thd = self._qd
            tau = [motor_torque_nm(self.params.motor, self._voltage[i], omega[i])[0] + self._friction[i] for i in range(2)]
            self._acc = self._ground_accel(theta, xd, psid, thd, tau[0], tau[1])

    # -- checks -------------------------------------------------------------------------------------
    def _check_voltage(self, name: str, volts: float | None) -> float | None:
        if volts is None:
            return None
        value = _finite(name, volts)
        limit = self.params.max_terminal_v
        if abs(value) > limit + 1e-9:
            raise EdgeValueError(
                f"{name} = {value:.3f} V is beyond what the L298N can give from a full battery "
                f"(±{limit:.2f} V = {self.params.battery_full_v} V − {self.params.l298n_drop_v} V drop); "
                "compute it as duty × (battery − drop)"
            )
        return value

    def _check_time(self, t_s: float) -> None:
        tolerance = 2.0 * max(self._last_dt_s, self.max_step_s) + 1e-9
        if not abs(float(t_s) - self._t_s) <= tolerance:
            raise OperationError(
                f"asked for the robot's state at t = {t_s:.6f} s but the plant is at {self._t_s:.6f} s "
                f"(tolerance {tolerance * 1e3:.1f} ms); step the plant with the same clock (WipRobot.attach)"
            )


class _Constants:
    """Parameter combinations the integrator uses every stage (plain attributes: fast to read)."""

    __slots__ = ("r", "half", "ml", "mgl", "m_xx", "m_xt_rotor", "m_tt", "m_pp", "b_x", "b_psi", "yaw_arm",
                 "k_t_over_r", "k_e", "b_v")

    def __init__(self, p: WipRobotParams):
        self.r = p.wheel_radius_m
        self.half = p.track_width_m / 2
        self.ml = p.body_mass_kg * p.com_height_m
        self.mgl = self.ml * p.gravity_mps2
        self.m_xx, _, self.m_tt, self.m_pp = p.mass_matrix(0.0)
        self.m_xt_rotor = 2 * p.motor.rotor_inertia_kgm2 / p.wheel_radius_m
        self.b_x = p.rolling_damping_kg_s
        self.b_psi = p.yaw_damping_nm_s
        self.yaw_arm = p.track_width_m / (2 * p.wheel_radius_m)
        self.k_t_over_r = p.motor.torque_constant_nm_per_a / p.motor.resistance_ohm
        self.k_e = p.motor.back_emf_v_s_per_rad
        self.b_v = p.motor.viscous_nm_s_per_rad


def _finite(name: str, value: Any) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise EdgeValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise EdgeValueError(f"{name} must be finite, got {number}")
    return number


def _side_index(side: str) -> int:
    try:
        return _SIDES.index(side)
    except ValueError:
        raise EdgeValueError(f"side must be 'left' or 'right', got {side!r}") from None
