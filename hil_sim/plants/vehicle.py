"""One road-vehicle model for the van (seed 000), the Formula-Student car (seed 001) and the hybrid
estimator's truth (seed 003): a nonlinear double-track model with a roll degree of freedom, transient
Pacejka tyres and four wheel-spin degrees of freedom, vectorised over a batch of independent runs.

States per run (body frame x forward, y left, z up; yaw and roll right-handed): v_x, v_y (m/s at the
centre of gravity), yaw rate r, yaw ψ, world position X, Y, roll φ (positive: right side down, as in a
left turn) and φ̇, wheel speeds ω_i and the tyres' transient slips κ_i, s_i (i = FL, FR, RL, RR).

Equations::

    m·(v̇_x − r·v_y) = ΣF_x,i − ½ρ·C_dA·v_x|v_x|
    m·(v̇_y + r·v_x) − m_s·h_s·φ̈ = ΣF_y,i
    I_x·φ̈ − m_s·h_s·(v̇_y + r·v_x) = m_s·g·h_s·sinφ − K_φ·φ − C_φ·φ̇      (sprung mass about the roll axis)
    I_z·ṙ = Σ(x_i·F_y,i − y_i·F_x,i)
    J_i·ω̇_i = T_drive,i − T_brake,i − R·F_x,i − f_r·F_z,i·R·tanh(ω_i/1 rad/s)
    σ_x·κ̇_i + max(|u_i|, u_0)·κ_i = ω_i·R − u_i           (transient longitudinal slip)
    σ_y·ṡ_i + max(|u_i|, u_0)·s_i = −w_i                   (transient lateral slip, s ≈ tan α)
    σ → σ·max(|u_i|/u_0, 0.25) below u_0                   (low-speed damping: no roll-back at rest)

u_i, w_i are the wheel hub's velocity along and across the wheel (front wheels steered by δ); F_x,i,
F_y,i the tyre forces rotated into the body frame. Tyre forces: Pacejka's magic formula
F = D·sin(C·atan(B·s − E·(B·s − atan(B·s)))) with D = μ_road·μ_tyre·F_z, combined slip by normalising
κ and s with their peak slips and sharing one resultant (a friction ellipse). Loads F_z,i: static
share, longitudinal transfer m·a_x·h/L and per-axle lateral transfer (roll-stiffness share of
K_φ·φ + C_φ·φ̇ plus the roll-centre share of m·a_y), with the accelerations of the previous step
(a one-step lag that breaks the algebraic loop). Driveline: engine torque map × throttle through the
selected gear (automatic up/down shifts on engine speed) and an open differential on the driven axle,
engine inertia reflected onto the driven wheels; below the launch speed the clutch slips and the
engine holds its launch rpm. Brakes: a torque per wheel (front share), applied as dry friction
(decided once per step: a braked wheel stops and stays locked while the brake can hold it).

Sensors (:meth:`VehicleModel.signals`): an IMU at the centre of gravity on the sprung mass, so the
lateral accelerometer reads (a_y − h_s·φ̈)·cosφ + g·sinφ and the gyro r·cosφ; roll rate φ̇; steering
wheel and road wheel angle; wheel speeds ω·R; engine rpm; and the truth: roll, sideslip
β = atan(v_y/v_x), loads, forces, slips and the μ under each wheel.

Parameter sets (:data:`VAN`, :data:`FORMULA_STUDENT`) are assumptions for a Ford-Transit/Mercedes-
Sprinter-class rear-wheel-drive van (seed 000 used a TruckSim van fitted to a Sprinter) and a
Formula-Student car with a 600 cc engine and no aero (seed 001 removed the downforce); their comments
give the reasoning. The road (:class:`Road`) has a base μ per run and rectangular patches of other μ.

Not modelled: pitch and heave (no pitch angle; load transfer is quasi-static), suspension kinematics,
compliance steer, camber, Ackermann geometry (both front wheels at δ), aligning torque, aerodynamic
downforce, road grade and bank, tyre temperature, gear-shift time, differential locking.

Example::

    model = VehicleModel(VAN, batch=3, road=Road(mu=[1.0, 0.5, 0.3]))
    model.reset(vx_mps=20.0)
    model.set_controls(steer_road_rad=0.02, throttle=0.2, brake=0.0)
    model.step(0.002); model.signals()["ay_mps2"]
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import numpy as np

from edge.errors import EdgeValueError, OperationError

GRAVITY_MPS2 = 9.80665
AIR_DENSITY_KG_M3 = 1.2
WHEELS = ("fl", "fr", "rl", "rr")


@dataclasses.dataclass(frozen=True)
class TyreParams:
    """Magic-formula coefficients (pure slip), peak friction of the tyre on a μ = 1 road, relaxation."""

    b_long: float = 12.0
    c_long: float = 1.65
    e_long: float = 0.0
    b_lat: float = 8.5          # per rad
    c_lat: float = 1.4
    e_lat: float = -1.0
    peak_friction: float = 1.0  # μ_tyre: D = μ_road·μ_tyre·F_z
    relaxation_long_m: float = 0.15
    relaxation_lat_m: float = 0.45
    rolling_resistance: float = 0.012
    low_speed_mps: float = 2.0  # u_0: below it the slip speed is held at u_0 and the relaxation shortens
    low_speed_relaxation_fraction: float = 0.25  # σ at standstill as a fraction of σ (low-speed damping)
    nominal_load_n: float = 6000.0   # F_z0 of the load sensitivity below
    stiffness_load_exponent: float = 0.3   # cornering/slip stiffness ∝ F_z^(1 − q): B = B0·(F_z0/F_z)^q
    friction_load_sensitivity: float = 0.08  # μ falls by this fraction per F_z0 of extra load

    def peak_slips(self) -> tuple[float, float]:
        """(κ at peak F_x, s at peak F_y), found numerically."""
        return _mf_peak(self.b_long, self.c_long, self.e_long), _mf_peak(self.b_lat, self.c_lat, self.e_lat)


def _mf(slip: np.ndarray, b: float, c: float, e: float) -> np.ndarray:
    x = b * slip
    return np.sin(c * np.arctan(x - e * (x - np.arctan(x))))


def _mf_peak(b: float, c: float, e: float) -> float:
    grid = np.linspace(1e-4, 2.0, 40001)
    return float(grid[int(np.argmax(_mf(grid, b, c, e)))])


@dataclasses.dataclass(frozen=True)
class VehicleParams:
    """A vehicle: masses kg, lengths m, inertias kg·m², stiffness N·m/rad, damping N·m·s/rad, torques N·m."""

    name: str
    mass_kg: float
    sprung_mass_kg: float
    yaw_inertia_kgm2: float
    roll_inertia_kgm2: float            # sprung mass about the roll axis
    cg_to_front_m: float                # a
    cg_to_rear_m: float                 # b
    track_front_m: float
    track_rear_m: float
    cg_height_m: float
    roll_axis_height_m: float           # roll axis under the CG; h_s = cg_height − roll_axis_height
    roll_stiffness_nm_per_rad: float
    roll_stiffness_front_share: float
    roll_damping_nms_per_rad: float
    roll_centre_front_m: float
    roll_centre_rear_m: float
    wheel_radius_m: float
    wheel_inertia_kgm2: float           # per wheel: wheel, tyre, brake disc, half-shaft
    steering_ratio: float               # steering-wheel angle / road-wheel angle
    max_road_wheel_angle_rad: float
    drive_front_share: float            # 0 rear-wheel drive, 1 front-wheel drive
    engine_peak_torque_nm: float
    engine_peak_torque_rpm: float
    engine_max_rpm: float
    engine_idle_rpm: float
    engine_launch_rpm: float            # clutch slip holds the engine here while the wheels are slower
    engine_inertia_kgm2: float
    engine_drag_torque_nm: float        # engine braking at max rpm with the throttle shut
    gear_ratios: tuple[float, ...]
    final_drive_ratio: float
    driveline_efficiency: float
    upshift_rpm: float
    downshift_rpm: float
    max_brake_torque_nm: float          # all four wheels together at full pedal
    brake_front_share: float
    drag_area_m2: float                 # C_d·A
    tyre: TyreParams
    rear_cornering_factor: float = 1.0  # rear tyres' B_lat relative to the front (wider/stiffer rears: understeer)
    rear_grip_factor: float = 1.0       # rear tyres' peak friction relative to the front (limit balance)
    gravity_mps2: float = GRAVITY_MPS2

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise EdgeValueError(f"VehicleParams.{f.name} must be finite, got {value}")
        if not self.sprung_mass_kg < self.mass_kg:
            raise EdgeValueError(f"sprung mass {self.sprung_mass_kg} kg must be below the total {self.mass_kg} kg")
        if not self.roll_axis_height_m < self.cg_height_m:
            raise EdgeValueError("the roll axis must lie below the centre of gravity")
        if not 0 <= self.drive_front_share <= 1 or not 0 <= self.brake_front_share <= 1:
            raise EdgeValueError("drive_front_share and brake_front_share must be in [0, 1]")
        if not self.gear_ratios or any(g <= 0 for g in self.gear_ratios):
            raise EdgeValueError(f"gear_ratios must be positive, got {self.gear_ratios}")
        if not self.downshift_rpm < self.upshift_rpm <= self.engine_max_rpm:
            raise EdgeValueError("need downshift_rpm < upshift_rpm <= engine_max_rpm")

    @property
    def wheelbase_m(self) -> float:
        return self.cg_to_front_m + self.cg_to_rear_m

    @property
    def sprung_arm_m(self) -> float:
        """h_s: centre of gravity above the roll axis."""
        return self.cg_height_m - self.roll_axis_height_m

    def roll_gradient_rad_per_mps2(self) -> float:
        """Steady roll per unit lateral acceleration, m_s·h_s/(K_φ − m_s·g·h_s)."""
        msh = self.sprung_mass_kg * self.sprung_arm_m
        return msh / (self.roll_stiffness_nm_per_rad - msh * self.gravity_mps2)

    def static_loads_n(self) -> np.ndarray:
        """(FL, FR, RL, RR) loads at rest."""
        w = self.mass_kg * self.gravity_mps2
        front = w * self.cg_to_rear_m / self.wheelbase_m / 2
        rear = w * self.cg_to_front_m / self.wheelbase_m / 2
        return np.array([front, front, rear, rear])

    def cornering_stiffness_n_per_rad(self, road_mu: float = 1.0) -> tuple[float, float]:
        """Axle cornering stiffness (front, rear) at the static loads: 2·B·C·D with the load sensitivity."""
        loads = self.static_loads_n()
        t = self.tyre
        out = []
        for fz, factor, grip in ((loads[0], 1.0, 1.0), (loads[2], self.rear_cornering_factor, self.rear_grip_factor)):
            ratio = fz / t.nominal_load_n
            b = factor * t.b_lat / ratio**t.stiffness_load_exponent
            mu = road_mu * grip * t.peak_friction * min(1.2, max(0.5, 1.0 - t.friction_load_sensitivity * (ratio - 1.0)))
            out.append(2 * b * t.c_lat * mu * fz)
        return out[0], out[1]

    def understeer_gradient_rad_per_mps2(self, road_mu: float = 1.0) -> float:
        """Linear-range understeer gradient K = (m/L)·(b/C_f − a/C_r); δ = L/R + K·a_y in steady turns."""
        c_front, c_rear = self.cornering_stiffness_n_per_rad(road_mu)
        return self.mass_kg / self.wheelbase_m * (self.cg_to_rear_m / c_front - self.cg_to_front_m / c_rear)


# A Ford-Transit / Mercedes-Sprinter-class panel van, rear-wheel drive, 2.2 l diesel, 6-speed manual,
# part-laden. Roll stiffness for ≈7°/g (a soft, high van, seed 000), roll mode ≈1.2 Hz, ζ ≈ 0.3.
VAN = VehicleParams(
    name="van",
    mass_kg=2500.0,
    sprung_mass_kg=2200.0,
    yaw_inertia_kgm2=7000.0,
    roll_inertia_kgm2=2300.0,
    cg_to_front_m=1.50,
    cg_to_rear_m=2.00,
    track_front_m=1.73,
    track_rear_m=1.70,
    cg_height_m=0.95,
    roll_axis_height_m=0.25,
    roll_stiffness_nm_per_rad=138_800.0,
    roll_stiffness_front_share=0.65,
    roll_damping_nms_per_rad=10_000.0,
    roll_centre_front_m=0.10,
    roll_centre_rear_m=0.45,
    wheel_radius_m=0.35,
    wheel_inertia_kgm2=1.5,
    steering_ratio=18.0,
    max_road_wheel_angle_rad=math.radians(35.0),
    drive_front_share=0.0,
    engine_peak_torque_nm=385.0,
    engine_peak_torque_rpm=2000.0,
    engine_max_rpm=4200.0,
    engine_idle_rpm=800.0,
    engine_launch_rpm=1500.0,
    engine_inertia_kgm2=0.25,
    engine_drag_torque_nm=40.0,
    gear_ratios=(5.44, 2.83, 1.72, 1.22, 1.00, 0.79),
    final_drive_ratio=3.73,
    driveline_efficiency=0.90,
    upshift_rpm=3500.0,
    downshift_rpm=1200.0,
    max_brake_torque_nm=12_000.0,
    brake_front_share=0.65,
    drag_area_m2=1.65,
    tyre=TyreParams(),
    rear_cornering_factor=1.3,      # with the rear grip factor: ≈2°/g understeer in the linear range
    rear_grip_factor=1.15,          # heavier-duty rear tyres: the van ploughs at the limit rather than spins
)

# A Formula-Student car: ≈280 kg with driver, 47 % front, 600 cc motorcycle engine (65 N·m, 13 500 rpm,
# primary 2.1 and chain 3.0 folded into the final drive), racing slicks (μ_tyre 1.5), no aero package.
# Stiff roll: ≈0.8°/g, roll mode ≈6 Hz.
FORMULA_STUDENT = VehicleParams(
    name="formula_student",
    mass_kg=280.0,
    sprung_mass_kg=240.0,
    yaw_inertia_kgm2=110.0,
    roll_inertia_kgm2=28.0,
    cg_to_front_m=0.82,
    cg_to_rear_m=0.73,
    track_front_m=1.24,
    track_rear_m=1.20,
    cg_height_m=0.28,
    roll_axis_height_m=0.05,
    roll_stiffness_nm_per_rad=39_300.0,
    roll_stiffness_front_share=0.65,
    roll_damping_nms_per_rad=1_040.0,
    roll_centre_front_m=0.03,
    roll_centre_rear_m=0.07,
    wheel_radius_m=0.26,
    wheel_inertia_kgm2=0.30,
    steering_ratio=5.0,
    max_road_wheel_angle_rad=math.radians(30.0),
    drive_front_share=0.0,
    engine_peak_torque_nm=65.0,
    engine_peak_torque_rpm=10_500.0,
    engine_max_rpm=13_500.0,
    engine_idle_rpm=1_500.0,
    engine_launch_rpm=7_000.0,
    engine_inertia_kgm2=0.012,
    engine_drag_torque_nm=12.0,
    gear_ratios=(2.67, 1.94, 1.55, 1.32, 1.18, 1.07),
    final_drive_ratio=2.1 * 3.0,
    driveline_efficiency=0.88,
    upshift_rpm=12_500.0,
    downshift_rpm=6_000.0,
    max_brake_torque_nm=1_600.0,
    brake_front_share=0.65,
    drag_area_m2=0.8,
    tyre=TyreParams(b_long=14.0, c_long=1.6, e_long=0.0, b_lat=12.0, c_lat=1.35, e_lat=-1.5,
                    peak_friction=1.5, relaxation_long_m=0.10, relaxation_lat_m=0.25, rolling_resistance=0.015,
                    nominal_load_n=700.0),
    rear_cornering_factor=1.15,     # wider rears: with the grip factor ≈0.5°/g understeer
    rear_grip_factor=1.12,          # limit understeer at steady speed; throttle or a lift still oversteers
)


@dataclasses.dataclass(frozen=True)
class Patch:
    """A rectangle of road [x0, x1] × [y0, y1] (world m) with friction ``mu`` (scalar or one per run)."""

    x0_m: float
    x1_m: float
    mu: float | Sequence[float]
    y0_m: float = -math.inf
    y1_m: float = math.inf


class Road:
    """Flat road: base friction ``mu`` (scalar or one per run, 0.3–1.0 in the seeds' grids) and patches.

    The first patch that contains a wheel's contact point gives its μ.
    """

    def __init__(self, mu: float | Sequence[float] = 1.0, patches: Sequence[Patch] = ()):
        self.mu = np.atleast_1d(np.asarray(mu, dtype=float))
        self.patches = tuple(patches)
        for value in [self.mu, *[np.asarray(p.mu, dtype=float) for p in self.patches]]:
            if not np.all(np.isfinite(value)) or np.any(value <= 0):
                raise EdgeValueError(f"road friction must be finite and > 0, got {value}")

    def mu_at(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """μ at contact points, arrays of shape (4, B)."""
        mu = np.broadcast_to(self.mu, x_m.shape).copy()
        claimed = np.zeros(x_m.shape, dtype=bool)
        for patch in self.patches:
            inside = (x_m >= patch.x0_m) & (x_m <= patch.x1_m) & (y_m >= patch.y0_m) & (y_m <= patch.y1_m) & ~claimed
            mu = np.where(inside, np.broadcast_to(np.asarray(patch.mu, dtype=float), x_m.shape), mu)
            claimed |= inside
        return mu


class VehicleModel:
    """The vehicle, ``batch`` independent runs stepped together. See the module docstring.

    Inputs are held between :meth:`set_controls` calls (zero-order hold). :meth:`step` integrates with
    RK4 in sub-steps of at most ``max_step_s`` (5 ms; the stiffest modes are the tyre–wheel modes,
    ≈40–70 Hz at standstill where the low-speed damping shortens the relaxation length). Against 1 ms
    steps, measured: < 0.05 % on yaw rate, roll and a_y in a 120 km/h lane change, 0.6 % on v_x and
    3 % on wheel speed through a lock-up, ≈5 % on a_y in a spin.
    """

    def __init__(self, params: VehicleParams, batch: int = 1, road: Road | None = None, max_step_s: float = 0.005):
        if batch < 1:
            raise EdgeValueError(f"batch must be >= 1, got {batch}")
        self._params = params
        self.batch = int(batch)
        self.road = road if road is not None else Road()
        if self.road.mu.size not in (1, self.batch):
            raise EdgeValueError(f"road.mu has {self.road.mu.size} values for a batch of {self.batch}")
        self.max_step_s = float(max_step_s)
        p = params
        half_f, half_r = p.track_front_m / 2, p.track_rear_m / 2
        self._wx = np.array([p.cg_to_front_m, p.cg_to_front_m, -p.cg_to_rear_m, -p.cg_to_rear_m])[:, None]
        self._wy = np.array([half_f, -half_f, half_r, -half_r])[:, None]
        self._kappa_peak, slip_peak = p.tyre.peak_slips()
        self._b_lat = p.tyre.b_lat * np.array([1.0, 1.0, p.rear_cornering_factor, p.rear_cornering_factor])[:, None]
        self._slip_peak = slip_peak * p.tyre.b_lat / self._b_lat
        self._grip = np.array([1.0, 1.0, p.rear_grip_factor, p.rear_grip_factor])[:, None]
        self._drive_share = np.array([p.drive_front_share / 2] * 2 + [(1 - p.drive_front_share) / 2] * 2)[:, None]
        self._brake_share = np.array([p.brake_front_share / 2] * 2 + [(1 - p.brake_front_share) / 2] * 2)[:, None]
        self._driven = self._drive_share[:, 0] > 0
        self._driven_mean = (self._driven / self._driven.sum())[None, :]     # (1, 4): mean driven wheel
        self._ratios = np.asarray(p.gear_ratios) * p.final_drive_ratio
        self._static_loads = p.static_loads_n()[:, None]
        self._msh = p.sprung_mass_kg * p.sprung_arm_m
        self._lat_det = p.mass_kg * p.roll_inertia_kgm2 - self._msh**2
        self.reset()

    # -- state --------------------------------------------------------------------------------------
    def reset(self, vx_mps: float | Sequence[float] = 0.0, yaw_rad: float = 0.0) -> None:
        """All runs straight ahead at ``vx_mps`` (scalar or per run), wheels rolling, steady loads."""
        b = self.batch
        vx = np.broadcast_to(np.asarray(vx_mps, dtype=float), (b,)).copy()
        if not np.all(np.isfinite(vx)):
            raise EdgeValueError(f"vx_mps must be finite, got {vx_mps}")
        self.t_s = 0.0
        self._y = np.zeros((20, b))
        self._y[0] = vx
        self._y[3] = float(yaw_rad)
        self._y[8:12] = vx / self.params.wheel_radius_m
        self.gear = np.ones(b, dtype=int)
        self._select_gear(initial=True)
        self.steer = np.zeros(b)
        self.throttle = np.zeros(b)
        self.brake = np.zeros(b)
        self._ax, self._ay = np.zeros(b), np.zeros(b)
        self._brake_torque = np.zeros((4, b))

    def set_controls(self, steer_road_rad: Any = None, throttle: Any = None, brake: Any = None) -> None:
        """Road-wheel steering angle (rad, positive left), throttle and brake pedal (0..1); None keeps."""
        p = self.params
        if steer_road_rad is not None:
            steer = self._per_run("steer_road_rad", steer_road_rad)
            self.steer = np.clip(steer, -p.max_road_wheel_angle_rad, p.max_road_wheel_angle_rad)
        if throttle is not None:
            self.throttle = np.clip(self._per_run("throttle", throttle), 0.0, 1.0)
        if brake is not None:
            self.brake = np.clip(self._per_run("brake", brake), 0.0, 1.0)

    def _per_run(self, name: str, value: Any) -> np.ndarray:
        array = np.broadcast_to(np.asarray(value, dtype=float), (self.batch,)).copy()
        if not np.all(np.isfinite(array)):
            raise EdgeValueError(f"{name} must be finite, got {value}")
        return array

    # -- integration --------------------------------------------------------------------------------
    def step(self, dt_s: float) -> None:
        dt_total = float(dt_s)
        if not (math.isfinite(dt_total) and dt_total >= 0):
            raise EdgeValueError(f"step needs a finite dt_s >= 0, got {dt_s!r}")
        n = max(1, math.ceil(dt_total / self.max_step_s - 1e-9))
        for _ in range(n):
            self._step_once(dt_total / n)

    @property
    def params(self) -> VehicleParams:
        """The parameters (fixed for the model's life: derived constants are cached at construction)."""
        return self._params

    # The state lives in one (20, B) array; these read-only views name its rows.
    vx = property(lambda self: self._y[0], doc="longitudinal speed at the CG, body frame, m/s (B,)")
    vy = property(lambda self: self._y[1], doc="lateral speed at the CG, body frame (left), m/s (B,)")
    r = property(lambda self: self._y[2], doc="yaw rate, rad/s (B,)")
    yaw = property(lambda self: self._y[3], doc="yaw angle, rad (B,)")
    X = property(lambda self: self._y[4], doc="world x of the CG, m (B,)")
    Y = property(lambda self: self._y[5], doc="world y of the CG, m (B,)")
    roll = property(lambda self: self._y[6], doc="roll angle, rad, positive right side down (B,)")
    roll_rate = property(lambda self: self._y[7], doc="roll rate, rad/s (B,)")
    omega = property(lambda self: self._y[8:12], doc="wheel speeds FL, FR, RL, RR, rad/s (4, B)")
    kappa = property(lambda self: self._y[12:16], doc="transient longitudinal slips (4, B)")
    slip_lat = property(lambda self: self._y[16:20], doc="transient lateral slips, ≈ tan α (4, B)")

    def _pack(self) -> np.ndarray:
        return self._y

    def _unpack(self, y: np.ndarray) -> None:
        self._y = y

    def _step_once(self, dt: float) -> None:
        if dt <= 0:
            return
        self._select_gear()
        held = self._held_inputs()
        y0 = self._pack()
        k1, extra = self._derivative(y0, held, with_brake=False)
        self._brake_torque = self._brake_torques(y0, held, extra, dt)
        k1[8:12] -= self._brake_torque / held["inertia"]
        self._ax, self._ay = extra["ax"], extra["ay"]
        k2, _ = self._derivative(y0 + 0.5 * dt * k1, held)
        k3, _ = self._derivative(y0 + 0.5 * dt * k2, held)
        k4, _ = self._derivative(y0 + dt * k3, held)
        y = y0 + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        if not np.all(np.isfinite(y)):
            raise OperationError(
                f"vehicle state became non-finite at t = {self.t_s:.3f} s; the step ({dt} s) is too long "
                "for these parameters or an input is extreme"
            )
        self._unpack(y)
        self.t_s += dt

    def _held_inputs(self) -> dict[str, np.ndarray]:
        """What stays fixed over one step: loads (from the last accelerations), the road μ under the
        wheels, the tyres' load-dependent coefficients, drive torque, steering, wheel inertia."""
        p = self.params
        t = p.tyre
        cos_y, sin_y = np.cos(self.yaw), np.sin(self.yaw)
        wx_world = self.X + self._wx * cos_y - self._wy * sin_y
        wy_world = self.Y + self._wx * sin_y + self._wy * cos_y
        mu_road = self.road.mu_at(wx_world, wy_world)
        fz = self._loads(self._ax, self._ay)
        load_ratio = np.maximum(fz, 1.0) / t.nominal_load_n
        # load sensitivity: stiffness grows less than the load, friction falls slightly with it
        stretch = load_ratio ** t.stiffness_load_exponent
        mu = mu_road * self._grip * t.peak_friction * np.clip(1.0 - t.friction_load_sensitivity * (load_ratio - 1.0), 0.5, 1.2)
        steer = np.zeros((4, self.batch))
        steer[0] = steer[1] = self.steer
        return {
            "mu_road": mu_road, "fz": fz, "peak_force": mu * fz,
            "b_long": t.b_long / stretch, "b_lat": self._b_lat / stretch,
            "kappa_peak": self._kappa_peak * stretch, "slip_peak": self._slip_peak * stretch,
            "rolling_torque": t.rolling_resistance * fz * p.wheel_radius_m,
            "drive": self._drive_torque(), "cos_d": np.cos(steer), "sin_d": np.sin(steer),
            "inertia": self._wheel_inertia(),
        }

    def _loads(self, ax: np.ndarray, ay: np.ndarray) -> np.ndarray:
        p = self.params
        static = self._static_loads
        d_long = p.mass_kg * ax * p.cg_height_m / p.wheelbase_m / 2          # per wheel, rear gains
        roll_moment = p.roll_stiffness_nm_per_rad * self.roll + p.roll_damping_nms_per_rad * self.roll_rate
        share_f = p.roll_stiffness_front_share
        m_front = p.mass_kg * p.cg_to_rear_m / p.wheelbase_m
        m_rear = p.mass_kg - m_front
        d_front = (share_f * roll_moment + m_front * p.roll_centre_front_m * ay) / p.track_front_m
        d_rear = ((1 - share_f) * roll_moment + m_rear * p.roll_centre_rear_m * ay) / p.track_rear_m
        # a left turn (a_y > 0, φ > 0) loads the right-hand wheels
        fz = static + np.stack([-d_long - d_front, -d_long + d_front, d_long - d_rear, d_long + d_rear])
        return np.maximum(fz, 0.0)

    def _engine_ratio(self) -> np.ndarray:
        """Overall ratio engine : wheel in the selected gear (B,)."""
        return self._ratios[self.gear - 1]

    def _driven_speed(self) -> np.ndarray:
        return (self._driven_mean @ self.omega)[0]

    def _wheel_rpm_engine(self) -> np.ndarray:
        return self._driven_speed() * self._engine_ratio() * (60 / (2 * math.pi))

    def engine_rpm(self) -> np.ndarray:
        """Engine speed (rpm): from the driven wheels, held at idle/launch rpm while the clutch slips."""
        rpm = self._wheel_rpm_engine()
        p = self.params
        floor = np.where(self.throttle > 0.05, p.engine_launch_rpm, p.engine_idle_rpm)
        return np.clip(np.maximum(rpm, floor), 0.0, p.engine_max_rpm)

    def _drive_torque(self) -> np.ndarray:
        """Wheel torque from the engine, per wheel (4, B)."""
        p = self.params
        rpm = self.engine_rpm()
        shape = np.clip(1.0 - ((rpm - p.engine_peak_torque_rpm) / (p.engine_max_rpm * 0.9)) ** 2, 0.3, 1.0)
        torque = self.throttle * p.engine_peak_torque_nm * shape
        drag = p.engine_drag_torque_nm * (rpm / p.engine_max_rpm) * (self.throttle < 0.05)
        over_rev = rpm >= p.engine_max_rpm
        engine = np.where(over_rev, -drag - p.engine_drag_torque_nm, torque - drag)
        axle = engine * self._engine_ratio() * np.where(engine > 0, p.driveline_efficiency, 1.0)
        return self._drive_share * axle * 2

    def _select_gear(self, initial: bool = False) -> None:
        """Shift on the road speed (the undriven wheels, as a gearbox controller would use vehicle
        speed), so a spinning wheel hits the rev limiter instead of shifting up."""
        p = self.params
        n = len(p.gear_ratios)
        reference = self._reference_speed()
        for _ in range(n if initial else 1):
            rpm = reference * self._engine_ratio() * (60 / (2 * math.pi))
            lower = self._ratios[np.maximum(self.gear - 2, 0)] * reference * (60 / (2 * math.pi))
            up = (rpm > p.upshift_rpm) & (self.gear < n)
            down = (rpm < p.downshift_rpm) & (self.gear > 1) & (lower < p.upshift_rpm)
            self.gear = self.gear + up.astype(int) - down.astype(int)

    def _reference_speed(self) -> np.ndarray:
        if self._driven.all():
            return self._driven_speed()
        undriven = ~self._driven
        return self.omega[undriven].mean(axis=0)

    def _wheel_inertia(self) -> np.ndarray:
        """Per wheel (4, B): its own inertia plus its drive share of the engine's, reflected (ratio²)."""
        reflected = self.params.engine_inertia_kgm2 * self._engine_ratio() ** 2
        return self.params.wheel_inertia_kgm2 + self._drive_share * reflected

    def _brake_torques(self, y: np.ndarray, held: dict, extra: dict, dt: float) -> np.ndarray:
        """Brake torque per wheel for this step: the one that stops the wheel, within the pedal's torque."""
        capacity = self.brake * self.params.max_brake_torque_nm * self._brake_share * 2
        omega = y[8:12]
        other = extra["wheel_torque_without_brake"]
        stopping = held["inertia"] * omega / dt + other
        return np.clip(stopping, -capacity, capacity)

    def _derivative(self, y: np.ndarray, held: dict, with_brake: bool = True) -> tuple[np.ndarray, dict]:
        p = self.params
        t = p.tyre
        vx, vy, r, yaw, roll, roll_rate = y[0], y[1], y[2], y[3], y[6], y[7]
        omega, kappa, slip = y[8:12], y[12:16], y[16:20]
        cos_d, sin_d = held["cos_d"], held["sin_d"]
        hub_x = vx - r * self._wy
        hub_y = vy + r * self._wx
        u = hub_x * cos_d + hub_y * sin_d
        w = hub_y * cos_d - hub_x * sin_d
        speed = np.abs(u)
        relax_speed = np.maximum(speed, t.low_speed_mps)
        # below u_0 the relaxation length shrinks, so the slips follow the kinematic slip quickly and the
        # tyre acts as a damper, not a spring, when the car comes to rest (no roll-back after a stop)
        shorten = np.maximum(speed / t.low_speed_mps, t.low_speed_relaxation_fraction)
        rate = relax_speed / np.minimum(shorten, 1.0)
        out = np.empty_like(y)
        out[12:16] = (omega * p.wheel_radius_m - u - relax_speed * kappa) / t.relaxation_long_m * (rate / relax_speed)
        out[16:20] = (-w - relax_speed * slip) / t.relaxation_lat_m * (rate / relax_speed)
        # combined slip: one resultant on the normalised slip vector (friction ellipse)
        kappa_peak, slip_peak = held["kappa_peak"], held["slip_peak"]
        kn, sn = kappa / kappa_peak, slip / slip_peak
        rho = np.sqrt(kn * kn + sn * sn) + 1e-9
        scale = held["peak_force"] / rho
        fx_t = scale * kn * _mf(rho * kappa_peak, held["b_long"], t.c_long, t.e_long)
        fy_t = scale * sn * _mf(rho * slip_peak, held["b_lat"], t.c_lat, t.e_lat)
        fx = fx_t * cos_d - fy_t * sin_d
        fy = fx_t * sin_d + fy_t * cos_d
        fx_sum = fx.sum(axis=0) - 0.5 * AIR_DENSITY_KG_M3 * p.drag_area_m2 * vx * np.abs(vx)
        fy_sum = fy.sum(axis=0)
        mz = (self._wx * fy - self._wy * fx).sum(axis=0)
        m, msh, ix = p.mass_kg, self._msh, p.roll_inertia_kgm2
        # lateral and roll, coupled: [[m, −msh], [−msh, I_x]]·[v̇_y, φ̈] = rhs
        rhs_y = fy_sum - m * r * vx
        rhs_roll = msh * (r * vx + p.gravity_mps2 * np.sin(roll)) - p.roll_stiffness_nm_per_rad * roll \
            - p.roll_damping_nms_per_rad * roll_rate
        vy_dot = (ix * rhs_y + msh * rhs_roll) / self._lat_det
        roll_acc = (msh * rhs_y + m * rhs_roll) / self._lat_det
        vx_dot = fx_sum / m + r * vy
        wheel_torque = held["drive"] - p.wheel_radius_m * fx_t - held["rolling_torque"] * np.tanh(omega)
        if with_brake:
            out[8:12] = (wheel_torque - self._brake_torque) / held["inertia"]
        else:
            out[8:12] = wheel_torque / held["inertia"]
        cos_y, sin_y = np.cos(yaw), np.sin(yaw)
        out[0] = vx_dot
        out[1] = vy_dot
        out[2] = mz / p.yaw_inertia_kgm2
        out[3] = r
        out[4] = vx * cos_y - vy * sin_y
        out[5] = vx * sin_y + vy * cos_y
        out[6] = roll_rate
        out[7] = roll_acc
        extra = {
            "ax": vx_dot - r * vy, "ay": vy_dot + r * vx, "roll_acc": roll_acc,
            "fx": fx_t, "fy": fy_t, "wheel_torque_without_brake": wheel_torque,
        }
        return out, extra

    # -- outputs ------------------------------------------------------------------------------------
    def signals(self) -> dict[str, np.ndarray]:
        """Sensor readings (noise-free) and truth at the current state, arrays of shape (B,).

        Sensor keys: ``ax_mps2``, ``ay_mps2``, ``az_mps2`` (IMU at the CG on the sprung mass, gravity
        included), ``roll_rate_rads``, ``pitch_rate_rads``, ``yaw_rate_rads`` (gyro),
        ``steering_wheel_angle_rad``, ``road_wheel_angle_rad``, ``vx_mps``, ``wheel_speed_{fl,fr,rl,rr}_mps``,
        ``engine_rpm``, ``gear``, ``throttle``, ``brake``. Truth keys start with ``true_``: roll, sideslip,
        yaw rate, v_x, v_y, ground speed, world pose, per-wheel load/forces/slip ratio/slip angle/μ, and
        the seed-001 slip ``true_slip_{wheel}_mps`` = wheel speed − ground speed.
        """
        p = self.params
        held = self._held_inputs()
        _, extra = self._derivative(self._pack(), held)
        g = p.gravity_mps2
        cos_r, sin_r = np.cos(self.roll), np.sin(self.roll)
        ay_sprung = extra["ay"] - p.sprung_arm_m * extra["roll_acc"]
        ground = np.hypot(self.vx, self.vy)
        out = {
            "ax_mps2": extra["ax"],
            "ay_mps2": ay_sprung * cos_r + g * sin_r,
            "az_mps2": -ay_sprung * sin_r + g * cos_r,
            "roll_rate_rads": self.roll_rate.copy(),
            "pitch_rate_rads": self.r * sin_r,
            "yaw_rate_rads": self.r * cos_r,
            "steering_wheel_angle_rad": self.steer * p.steering_ratio,
            "road_wheel_angle_rad": self.steer.copy(),
            "vx_mps": self.vx.copy(),
            "engine_rpm": self.engine_rpm(),
            "gear": self.gear.astype(float),
            "throttle": self.throttle.copy(),
            "brake": self.brake.copy(),
            "true_roll_rad": self.roll.copy(),
            "true_sideslip_rad": np.arctan2(self.vy, np.maximum(np.abs(self.vx), 1e-3)),
            "true_yaw_rate_rads": self.r.copy(),
            "true_vx_mps": self.vx.copy(),
            "true_vy_mps": self.vy.copy(),
            "true_ax_mps2": extra["ax"],
            "true_ay_mps2": extra["ay"],
            "true_ground_speed_mps": ground,
            "true_x_m": self.X.copy(),
            "true_y_m": self.Y.copy(),
            "true_yaw_rad": self.yaw.copy(),
        }
        for i, wheel in enumerate(WHEELS):
            speed = self.omega[i] * p.wheel_radius_m
            out[f"wheel_speed_{wheel}_mps"] = speed
            out[f"true_slip_{wheel}_mps"] = speed - ground
            out[f"true_slip_ratio_{wheel}"] = self.kappa[i].copy()
            out[f"true_slip_angle_{wheel}_rad"] = -np.arctan(self.slip_lat[i])
            out[f"true_load_{wheel}_n"] = held["fz"][i].copy()
            out[f"true_fx_{wheel}_n"] = extra["fx"][i]
            out[f"true_fy_{wheel}_n"] = extra["fy"][i]
            out[f"true_mu_{wheel}"] = held["mu_road"][i].copy()
        return out


class VehiclePlant:
    """One vehicle for lockstep HIL: stepped by a clock, read by a virtual CAN node.

    ``driver`` (optional) is anything with ``commands(t_s, model, dt_s) -> (steer_road_rad, throttle,
    brake)`` and ``reset()`` — a :class:`hil_sim.scenarios.drivers.Driver`, or a manoeuvre's driver
    built for a batch of one — and is called every ``control_period_s``; without one, call
    :meth:`set_controls`. :meth:`signals` returns floats keyed like :meth:`VehicleModel.signals`
    (the virtual CAN node maps them onto DBC signal names).

    Example::

        plant = VehiclePlant(VAN, initial_speed_mps=20.0, driver=manoeuvre.driver)
        plant.attach(clock)                  # 100 Hz control, RK4 sub-steps of <= 5 ms
        plant.signals(clock.now())["ay_mps2"]
    """

    def __init__(
        self,
        params: VehicleParams,
        road: Road | None = None,
        initial_speed_mps: float = 0.0,
        driver: Any = None,
        control_period_s: float = 0.01,
    ):
        self.model = VehicleModel(params, batch=1, road=road)
        self.model.reset(vx_mps=initial_speed_mps)
        self.driver = driver
        if driver is not None:
            driver.reset()
        self.control_period_s = float(control_period_s)
        self._cache: tuple[float, dict[str, float]] | None = None

    @property
    def t_s(self) -> float:
        return self.model.t_s

    def set_controls(self, steer_road_rad: float | None = None, throttle: float | None = None, brake: float | None = None) -> None:
        self.model.set_controls(steer_road_rad, throttle, brake)

    def attach(self, clock: Any) -> int:
        """Advance with ``clock`` every ``control_period_s`` (driver update, then integration)."""
        return clock.add_ticker(self.control_period_s, self.advance_to)

    def advance_to(self, t_s: float) -> None:
        dt = float(t_s) - self.model.t_s
        if dt <= 1e-12:
            return
        if self.driver is not None:
            steer, throttle, brake = self.driver.commands(self.model.t_s, self.model, dt)
            self.model.set_controls(steer, throttle, brake)
        self.model.step(dt)
        self._cache = None

    def signals(self, t_s: float | None = None) -> dict[str, float]:
        """Current readings as floats. ``t_s`` must not be more than two control periods off the plant."""
        if t_s is not None and abs(float(t_s) - self.model.t_s) > 2 * self.control_period_s + 1e-9:
            raise OperationError(
                f"asked for the vehicle's signals at t = {t_s:.4f} s but the plant is at {self.model.t_s:.4f} s; "
                "step the plant with the same clock (VehiclePlant.attach)"
            )
        if self._cache is None or self._cache[0] != self.model.t_s:
            self._cache = (self.model.t_s, {k: float(v[0]) for k, v in self.model.signals().items()})
        return dict(self._cache[1])
