"""The cascaded hybrid estimator's physical models (seed 003), stepped causally at the sensor rate.

Deliberately simpler than the plant they estimate (the HIL's nonlinear double-track with Pacejka
tyres, roll and load transfer, and the quarter car with tyre lift-off): they are the "physical
model" stage whose output an LSTM then corrects. numpy and stdlib only; the dataset builder of
``export.recipes.hybrid_estimator`` runs this same code over recorded runs, so the network is
trained on exactly what the device computes.

- :class:`SingleTrackModel` — sideslip β (rad) and yaw rate r (rad/s) of the linear single-track
  (bicycle) model, from the road-wheel angle δ and the speed v_x::

      m·v·(β̇ + r) = F_yf + F_yr            F_yf = C_f·(δ − β − a·r/v)
      I_z·ṙ       = a·F_yf − b·F_yr        F_yr = C_r·(−β + b·r/v)

  RK4, one step per sample, inputs held over the step. Below ``min_speed_mps`` the model is held
  at its kinematic state (β = δ·b/L, r = v·δ/L): the linear tyre model means nothing at walking pace.
  The observer below runs this model; on its own it gives the steady states and the low-speed state.
- :class:`SingleTrackObserver` — the vehicle stage the device runs: a Kalman filter on the same
  linear single-track model, stepped by δ and v_x and **corrected every sample by the measured
  lateral acceleration** (closed loop, so nothing drifts). Its measurements are the IMU's a_y
  (divided by ``ay_sensor_gain``: 1 + g·roll gradient, the sprung-mass IMU also reads g·sin φ in a
  steady turn) through the model's ``a_y = (F_yf + F_yr)/m``, and the kinematic pseudo-measurement
  ``r = a_y/v_x`` (exact in a steady turn, whatever the vehicle; its noise
  ``kinematic_yaw_noise_rads`` stands for the transient's v·β̇ term). Because both use a measured
  signal, a vehicle whose mass or tyres differ from the constants is pulled back towards what it
  does rather than integrated away from it. (The version before issue 16 integrated the
  yaw-moment balance open loop, as seed 003 did; its yaw rate drifted by up to 3 rad/s on a
  J-turn of a vehicle other than its constants'.)
- :class:`QuarterCarLoadModel` — the front-left tyre load (N) from a linear quarter car excited by
  the *measured* road height under the tyre (seed 003's low-accuracy model): no tyre damping, no
  lift-off, RK4 in 4 sub-steps per sample with the road interpolated linearly between the last two
  samples. Its load F_z = F_static + k_t·(z_r − z_u) passes the road-height sensor's noise straight
  through, multiplied by the tyre stiffness (0.5 mm → 125 N at 250 kN/m), and it cannot lift off.
  (Against the HIL's quarter car, which has the same linear structure, it is exact on noise-free
  input until the wheel lifts, which no bump of seed 003's grid does: in this simulation the truth
  is a quarter car too, unlike seed 003's full vehicle whose rear wheel the quarter car could not
  see. Here its error is the road-height sensor's noise.)

Units: SI throughout (kg, m, s, N, rad). Re-initialisation: :meth:`VehiclePhysics.reset` puts the
observer into the single-track model's steady state for the current δ and v, with its yaw rate at
a_y/v (a steady turn's), which is how the device app restarts after an input outage.

Example::

    physics = VehiclePhysics(VehicleConstants(**manifest_physics["vehicle"]), dt_s=0.01)
    physics.reset(steer_rad=0.0, vx_mps=20.0, ay_mps2=0.0)
    beta_rad, yaw_rate_rads = physics.step(steer_rad=0.01, vx_mps=20.0, ay_mps2=0.8)
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import numpy as np

from edge.errors import EdgeValueError

GRAVITY_MPS2 = 9.80665


class _PositiveConstants:
    """What both constants dataclasses share: every field a finite number > 0, and a JSON round trip
    (the manifest's ``physics`` block) that refuses unknown keys by name."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise EdgeValueError(f"{type(self).__name__}.{f.name} must be a finite number > 0, got {value!r}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Any:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise EdgeValueError(f"{cls.__name__}: unknown keys {unknown}; expected some of {sorted(known)}")
        return cls(**{k: float(v) for k, v in data.items()})

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class VehicleConstants(_PositiveConstants):
    """What the single-track model and its observer know of the vehicle: mass kg, yaw inertia kg·m²,
    CG to front/rear axle m, axle cornering stiffness N/rad (both tyres of the axle), the lateral
    IMU's gain in a steady turn (1 + g·roll gradient, dimensionless) and the speed below which the
    linear tyre model is not used (m/s); then the observer's noise densities: process noise on β̇
    (rad/s per √s) and ṙ (rad/s² per √s), which stand for the model's error (nonlinear tyres, other
    vehicles), and the measurement noise of a_y (m/s²) and of the kinematic r = a_y/v (rad/s). The
    noise values were chosen on training-grid manoeuvres (slaloms and the ADAC-like lane change) of
    three vehicles, never on the held-out ones."""

    mass_kg: float
    yaw_inertia_kgm2: float
    cg_to_front_m: float
    cg_to_rear_m: float
    cornering_front_n_per_rad: float
    cornering_rear_n_per_rad: float
    ay_sensor_gain: float = 1.0
    min_speed_mps: float = 3.0
    process_noise_sideslip: float = 0.01
    process_noise_yaw_rate: float = 0.3
    ay_noise_mps2: float = 0.5
    kinematic_yaw_noise_rads: float = 0.1

    @property
    def wheelbase_m(self) -> float:
        return self.cg_to_front_m + self.cg_to_rear_m

    @property
    def understeer_gradient_rad_per_mps2(self) -> float:
        """K = (m/L)·(b/C_f − a/C_r): δ = L/R + K·a_y in a steady turn."""
        return self.mass_kg / self.wheelbase_m * (self.cg_to_rear_m / self.cornering_front_n_per_rad
                                                  - self.cg_to_front_m / self.cornering_rear_n_per_rad)

    def steady_state(self, steer_rad: float, vx_mps: float) -> tuple[float, float]:
        """(β rad, r rad/s) of the linear single-track model in a steady turn at δ, v::

            r = v·δ / (L + K·v²)        β = δ·(b − a·m·v²/(C_r·L)) / (L + K·v²)
        """
        v = float(vx_mps)
        L, a, b = self.wheelbase_m, self.cg_to_front_m, self.cg_to_rear_m
        denom = L + self.understeer_gradient_rad_per_mps2 * v * v
        if denom <= 0:  # beyond the critical speed of an oversteering vehicle: no steady state
            raise EdgeValueError(f"no steady turn at {v:.1f} m/s: the vehicle is past its critical speed")
        return (steer_rad * (b - a * self.mass_kg * v * v / (self.cornering_rear_n_per_rad * L)) / denom,
                v * steer_rad / denom)


@dataclasses.dataclass(frozen=True)
class QuarterCarConstants(_PositiveConstants):
    """The quarter car the tyre-load model assumes: sprung and unsprung mass kg, spring N/m, damper
    N·s/m, tyre vertical stiffness N/m (no tyre damping)."""

    sprung_mass_kg: float
    unsprung_mass_kg: float
    spring_n_per_m: float
    damper_n_s_per_m: float
    tyre_n_per_m: float

    @property
    def static_load_n(self) -> float:
        return (self.sprung_mass_kg + self.unsprung_mass_kg) * GRAVITY_MPS2


def _check_dt(dt_s: float) -> float:
    dt = float(dt_s)
    if not (math.isfinite(dt) and dt > 0):
        raise EdgeValueError(f"dt_s must be a finite step > 0 s, got {dt_s!r}")
    return dt


class SingleTrackModel:
    """Linear single-track model: β (rad), r (rad/s); see the module docstring. Scalar, one vehicle."""

    def __init__(self, constants: VehicleConstants, dt_s: float):
        self.constants = constants
        self.dt_s = _check_dt(dt_s)
        self.beta_rad = 0.0
        self.yaw_rate_rads = 0.0

    def reset(self, steer_rad: float = 0.0, vx_mps: float = 0.0) -> None:
        """Start in the steady state for δ, v (the kinematic state below ``min_speed_mps``)."""
        if vx_mps < self.constants.min_speed_mps:
            self.beta_rad, self.yaw_rate_rads = self._kinematic(steer_rad, vx_mps)
        else:
            self.beta_rad, self.yaw_rate_rads = self.constants.steady_state(steer_rad, vx_mps)

    def _kinematic(self, steer_rad: float, vx_mps: float) -> tuple[float, float]:
        c = self.constants
        return steer_rad * c.cg_to_rear_m / c.wheelbase_m, vx_mps * steer_rad / c.wheelbase_m

    def _derivative(self, beta: float, r: float, steer: float, v: float) -> tuple[float, float]:
        c = self.constants
        a, b = c.cg_to_front_m, c.cg_to_rear_m
        fyf = c.cornering_front_n_per_rad * (steer - beta - a * r / v)
        fyr = c.cornering_rear_n_per_rad * (-beta + b * r / v)
        return (fyf + fyr) / (c.mass_kg * v) - r, (a * fyf - b * fyr) / c.yaw_inertia_kgm2

    def front_force_n(self, steer_rad: float, vx_mps: float) -> float:
        """The front axle's lateral force (N) of the current state: C_f·α_f."""
        c = self.constants
        v = max(float(vx_mps), c.min_speed_mps)
        return c.cornering_front_n_per_rad * (steer_rad - self.beta_rad - c.cg_to_front_m * self.yaw_rate_rads / v)

    def step(self, steer_rad: float, vx_mps: float) -> tuple[float, float]:
        """Advance one ``dt_s`` with δ (rad) and v_x (m/s) held; returns (β, r)."""
        if vx_mps < self.constants.min_speed_mps:
            self.beta_rad, self.yaw_rate_rads = self._kinematic(steer_rad, vx_mps)
            return self.beta_rad, self.yaw_rate_rads
        h, b0, r0 = self.dt_s, self.beta_rad, self.yaw_rate_rads
        k1 = self._derivative(b0, r0, steer_rad, vx_mps)
        k2 = self._derivative(b0 + 0.5 * h * k1[0], r0 + 0.5 * h * k1[1], steer_rad, vx_mps)
        k3 = self._derivative(b0 + 0.5 * h * k2[0], r0 + 0.5 * h * k2[1], steer_rad, vx_mps)
        k4 = self._derivative(b0 + h * k3[0], r0 + h * k3[1], steer_rad, vx_mps)
        self.beta_rad = b0 + h / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        self.yaw_rate_rads = r0 + h / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        return self.beta_rad, self.yaw_rate_rads


class SingleTrackObserver:
    """Kalman filter on the linear single-track model, corrected by the measured a_y and by the
    kinematic r = a_y/v_x; see the module docstring. State ``x`` (β rad, r rad/s), covariance ``p``.
    ``nis``: the last step's normalised innovation squared ``eᵀ·S⁻¹·e`` of both measurements (small
    while the linear model explains the vehicle; NaN before the first step after a reset): the
    hybrid's innovation gate (:class:`edge.apps.hybrid_estimator.InnovationGate`) reads it. Written out in scalars (2 states, 2 measurements): numpy's per-call cost on 2×2 arrays was ≈ 10×
    this on the host."""

    def __init__(self, constants: VehicleConstants, dt_s: float):
        self.constants = constants
        self.dt_s = _check_dt(dt_s)
        c = constants
        self._q = (c.process_noise_sideslip ** 2 * self.dt_s, c.process_noise_yaw_rate ** 2 * self.dt_s)
        self._r = (c.ay_noise_mps2 ** 2, c.kinematic_yaw_noise_rads ** 2)
        self.reset(0.0, 0.0)

    @property
    def x(self) -> np.ndarray:
        return np.array([self._beta, self._yaw])

    @property
    def p(self) -> np.ndarray:
        return np.array([[self._p11, self._p12], [self._p12, self._p22]])

    def reset(self, beta_rad: float, yaw_rate_rads: float) -> None:
        """State (β, r); covariance one step's process noise (the reset state is trusted)."""
        self._beta, self._yaw = float(beta_rad), float(yaw_rate_rads)
        self._p11, self._p12, self._p22 = self._q[0], 0.0, self._q[1]
        self.nis = math.nan

    def step(self, steer_rad: float, vx_mps: float, ay_mps2: float) -> tuple[float, float]:
        """Predict one ``dt_s`` with δ, v held (second-order transition of ẋ = A·x + B·δ), then
        correct by this sample's a_y, through ``a_y = C·x + D·δ`` and ``r = a_y/v`` (rad, rad/s
        out). Call only at v ≥ ``min_speed_mps``."""
        c, h, v, d = self.constants, self.dt_s, float(vx_mps), float(steer_rad)
        m, iz, a, b = c.mass_kg, c.yaw_inertia_kgm2, c.cg_to_front_m, c.cg_to_rear_m
        cf, cr = c.cornering_front_n_per_rad, c.cornering_rear_n_per_rad
        moment = b * cr - a * cf
        # A·h and the transition T = I + A·h + (A·h)²/2; input gain G = (I·h + A·h²/2)·B
        x11, x12 = -(cf + cr) / (m * v) * h, (moment / (m * v * v) - 1.0) * h
        x21, x22 = moment / iz * h, -(a * a * cf + b * b * cr) / (iz * v) * h
        t11 = 1.0 + x11 + 0.5 * (x11 * x11 + x12 * x21)
        t12 = x12 + 0.5 * (x11 * x12 + x12 * x22)
        t21 = x21 + 0.5 * (x21 * x11 + x22 * x21)
        t22 = 1.0 + x22 + 0.5 * (x21 * x12 + x22 * x22)
        b1, b2 = cf / (m * v), a * cf / iz
        g1 = h * (b1 + 0.5 * (x11 * b1 + x12 * b2))
        g2 = h * (b2 + 0.5 * (x21 * b1 + x22 * b2))
        beta = t11 * self._beta + t12 * self._yaw + g1 * d
        yaw = t21 * self._beta + t22 * self._yaw + g2 * d
        p11, p12, p22 = self._p11, self._p12, self._p22
        q11 = t11 * p11 + t12 * p12          # (T·P) row 1
        q12 = t11 * p12 + t12 * p22
        q21 = t21 * p11 + t22 * p12          # (T·P) row 2
        q22 = t21 * p12 + t22 * p22
        p11 = q11 * t11 + q12 * t12 + self._q[0]
        p12 = q11 * t21 + q12 * t22
        p22 = q21 * t21 + q22 * t22 + self._q[1]
        # measurements H = [[c1, c2], [0, 1]]: a_y (gain-corrected) and the kinematic r = a_y/v
        c1, c2 = -(cf + cr) / m, moment / (m * v)
        ay = ay_mps2 / c.ay_sensor_gain
        e1 = ay - cf / m * d - (c1 * beta + c2 * yaw)
        e2 = ay / v - yaw
        u1, u2 = p11 * c1 + p12 * c2, p12 * c1 + p22 * c2          # P·Hᵀ, first column
        s11, s12, s22 = c1 * u1 + c2 * u2 + self._r[0], u2, p22 + self._r[1]
        det = s11 * s22 - s12 * s12
        self.nis = (e1 * e1 * s22 - 2.0 * e1 * e2 * s12 + e2 * e2 * s11) / det
        k11, k12 = (u1 * s22 - p12 * s12) / det, (p12 * s11 - u1 * s12) / det
        k21, k22 = (u2 * s22 - p22 * s12) / det, (p22 * s11 - u2 * s12) / det
        self._beta = beta + k11 * e1 + k12 * e2
        self._yaw = yaw + k21 * e1 + k22 * e2
        m11, m12 = 1.0 - k11 * c1, -(k11 * c2 + k12)               # I − K·H
        m21, m22 = -k21 * c1, 1.0 - (k21 * c2 + k22)
        self._p11 = m11 * p11 + m12 * p12
        self._p12 = 0.5 * ((m11 * p12 + m12 * p22) + (m21 * p11 + m22 * p12))
        self._p22 = m21 * p12 + m22 * p22
        return self._beta, self._yaw


class VehiclePhysics:
    """The vehicle's physical stage: :class:`SingleTrackObserver` (sideslip and yaw rate), stepped
    from δ (rad), v_x (m/s) and the IMU's a_y (m/s²); kinematic below ``min_speed_mps``."""

    def __init__(self, constants: VehicleConstants, dt_s: float):
        self.constants = constants
        self.single_track = SingleTrackModel(constants, dt_s)
        self.observer = SingleTrackObserver(constants, dt_s)

    def reset(self, steer_rad: float = 0.0, vx_mps: float = 0.0, ay_mps2: float = 0.0) -> None:
        """Steady state for the current inputs: the single-track model's β for δ and v, the yaw rate
        at a_y/(gain·v) (a steady turn; kinematic below ``min_speed_mps``)."""
        self.single_track.reset(steer_rad, vx_mps)
        c = self.constants
        if vx_mps >= c.min_speed_mps:
            self.single_track.yaw_rate_rads = ay_mps2 / c.ay_sensor_gain / vx_mps
        self.observer.reset(self.single_track.beta_rad, self.single_track.yaw_rate_rads)

    def step(self, steer_rad: float, vx_mps: float, ay_mps2: float) -> tuple[float, float]:
        """One sample: returns (sideslip β_PM rad, yaw rate r_PM rad/s)."""
        if vx_mps < self.constants.min_speed_mps:
            beta, r = self.single_track.step(steer_rad, vx_mps)
            self.observer.reset(beta, r)
            return beta, r
        return self.observer.step(steer_rad, vx_mps, ay_mps2)

    @property
    def nis(self) -> float:
        """The observer's normalised innovation squared of the last step (NaN below ``min_speed_mps``
        or before the first step after a reset)."""
        return self.observer.nis


class QuarterCarLoadModel:
    """Front-left tyre load (N) from a linear quarter car on the road height z_r (m) under the tyre;
    states from static equilibrium, up positive. See the module docstring."""

    def __init__(self, constants: QuarterCarConstants, dt_s: float, substeps: int = 4):
        self.constants = constants
        self.dt_s = _check_dt(dt_s)
        if int(substeps) < 1:
            raise EdgeValueError(f"substeps must be >= 1, got {substeps!r}")
        self.substeps = int(substeps)  # RK4 sub-steps per sample: 2.5 ms resolves the ≈ 13 Hz wheel hop
        self.reset()

    def reset(self, road_height_m: float = 0.0) -> None:
        """At rest on a road at ``road_height_m`` (static equilibrium shifted by the road)."""
        z = float(road_height_m)
        self._z_s = self._z_u = z
        self._v_s = self._v_u = 0.0
        self._road = z

    def load_n(self) -> float:
        return self.constants.static_load_n + self.constants.tyre_n_per_m * (self._road - self._z_u)

    def _derivative(self, y: tuple[float, float, float, float], road: float) -> tuple[float, float, float, float]:
        c = self.constants
        z_s, z_u, v_s, v_u = y
        suspension = c.spring_n_per_m * (z_s - z_u) + c.damper_n_s_per_m * (v_s - v_u)
        tyre = c.tyre_n_per_m * (road - z_u)
        return v_s, v_u, -suspension / c.sprung_mass_kg, (suspension + tyre) / c.unsprung_mass_kg

    def step(self, road_height_m: float) -> float:
        """Advance one ``dt_s`` with the road going linearly from the last sample to ``road_height_m``
        (causal: both ends are known now); returns the tyre load F_z (N)."""
        start, target = self._road, float(road_height_m)
        n = self.substeps
        h = self.dt_s / n
        y = (self._z_s, self._z_u, self._v_s, self._v_u)
        for i in range(n):
            r0 = start + (target - start) * (i / n)
            r1 = start + (target - start) * ((i + 1) / n)
            rm = 0.5 * (r0 + r1)
            k1 = self._derivative(y, r0)
            k2 = self._derivative(tuple(a + 0.5 * h * b for a, b in zip(y, k1, strict=True)), rm)
            k3 = self._derivative(tuple(a + 0.5 * h * b for a, b in zip(y, k2, strict=True)), rm)
            k4 = self._derivative(tuple(a + h * b for a, b in zip(y, k3, strict=True)), r1)
            y = tuple(a + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4, strict=True))
        self._z_s, self._z_u, self._v_s, self._v_u = y
        self._road = target
        return self.load_n()


# -- batch helpers for the dataset builder (same code, looped per run) -------------------------------

def _runs(run: np.ndarray) -> list[np.ndarray]:
    run = np.asarray(run)
    starts = np.flatnonzero(np.r_[True, run[1:] != run[:-1]])
    ends = np.r_[starts[1:], len(run)]
    return [np.arange(s, e) for s, e in zip(starts, ends, strict=True)]


def vehicle_physics_over_runs(constants: VehicleConstants, dt_s: float, run: np.ndarray, steer_rad: np.ndarray,
                              vx_mps: np.ndarray, ay_mps2: np.ndarray, nis: np.ndarray | None = None,
                              ) -> tuple[np.ndarray, np.ndarray]:
    """(β_PM, r_PM) for rows grouped by ``run`` (contiguous), each run started from rest in its own
    first sample's steady state, stepped sample by sample exactly as the device does; ``nis``, an
    optional (N,) array, receives the observer's :attr:`VehiclePhysics.nis` of each step."""
    beta = np.empty(len(run))
    yaw = np.empty(len(run))
    for rows in _runs(run):
        physics = VehiclePhysics(constants, dt_s)
        i0 = rows[0]
        physics.reset(float(steer_rad[i0]), float(vx_mps[i0]), float(ay_mps2[i0]))
        for i in rows:
            beta[i], yaw[i] = physics.step(float(steer_rad[i]), float(vx_mps[i]), float(ay_mps2[i]))
            if nis is not None:
                nis[i] = physics.nis
    return beta, yaw


def quarter_car_over_runs(constants: QuarterCarConstants, dt_s: float, run: np.ndarray,
                          road_height_m: np.ndarray) -> np.ndarray:
    """Tyre load F_z,PM (N) for rows grouped by ``run``, each run from rest on its first road height."""
    out = np.empty(len(run))
    for rows in _runs(run):
        model = QuarterCarLoadModel(constants, dt_s)
        model.reset(float(road_height_m[rows[0]]))
        for i in rows:
            out[i] = model.step(float(road_height_m[i]))
    return out
