"""Model-based baselines for roll and sideslip from the van's six CAN + IMU signals, stepped causally
on the device (numpy and stdlib only) and run over recorded runs by the recipe's cross-vehicle test.

Every learnt estimator is judged against these, computed in the same run on the same data (issue 16),
and the van app can fall back to one of them where the learnt one loses. Each knows the vehicle only
through its *nominal* constants (:class:`~edge.apps.hybrid_physics.VehicleConstants`: mass, yaw
inertia, axle positions, axle cornering stiffness at μ = 1 and the lateral IMU's steady-turn gain
1 + g·K_φ, K_φ the roll gradient), as a user would configure them; none is tuned on the truth.

- **zero** — constant 0 (what a roll or sideslip of "nothing happens" scores).
- :class:`RollGradient` — the steady-state roll-gradient model φ = K_φ·a_y. The sprung-mass IMU reads
  a_y + g·sinφ in a steady turn, so a_y = a_y,meas / (1 + g·K_φ) and φ = K_φ·a_y,meas / (1 + g·K_φ).
- :class:`KinematicSideslip` — integrates β̇ = a_y/v_x − r (a_y with the gravity part removed as
  above), with drift correction: a first-order wash-out (β decays to 0 with ``washout_s``, so a
  sensor bias gives a bounded error, bias·washout/v, instead of a ramp) and β = 0 below
  ``min_speed_mps``.
- :class:`SingleTrackKalman` — a linear single-track (bicycle) model observer: a Kalman filter on
  x = (β, r) with the model ẋ = A(v)·x + B·δ from the nominal constants, measuring the yaw rate and
  the lateral acceleration a_y = (F_yf + F_yr)/m. Discretised per sample (second-order series of
  e^{A·dt}); below ``min_speed_mps`` it holds the kinematic state (β = δ·b/L, r = v·δ/L). Its
  normalised innovation squared (``nis``, and ``nis_mean`` averaged over about a second) says whether
  the linear nominal model explains the measurements; :class:`SideslipFallback` reads it.

:func:`baselines_over_runs` runs all of them over pooled runs (a new run restarts every state).

Example::

    c = VehicleConstants(**manifest["baselines"]["vehicle"])
    kf = SingleTrackKalman(c, dt_s=0.02)
    beta_rad = kf.step(steer_rad=0.01, vx_mps=20.0, yaw_rate_rads=0.05, ay_mps2=1.1)
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from edge.apps.hybrid_physics import GRAVITY_MPS2, VehicleConstants
from edge.control.filters import WeightedAverage
from edge.errors import EdgeValueError

#: The baselines :func:`baselines_over_runs` computes, per output.
ROLL_BASELINES = ("zero", "roll_gradient")
SIDESLIP_BASELINES = ("zero", "kinematic", "single_track_kf")

# The van app's sideslip fallback (issue 16, item 3; :class:`SideslipFallback`): the Kalman filter's
# sideslip replaces the network's while the filter's NIS, averaged with NIS_TIME_CONSTANT_S, is under
# KF_HOLDS_BELOW_NIS. Both chosen by ``python -m export.recipes.roll_sideslip_fallback`` on training-family
# data only (4 TRAINING_FAMILY draws, seed 2716, on the recipe's family training grid, 413 runs; never the
# cross-vehicle test's vehicles or manoeuvres), out of 0.25 / 0.5 / 1 s × 0.03 – 2: the lowest mean over runs
# of the fallback's sideslip RMSE relative to the better of network and filter (1.289 for the network
# alone, 1.261 here), among those that keep the VAN's own grid runs no worse than the network on average
# (0.980 here). Without that constraint 0.5 s / 0.7 won (1.200), and it made the VAN's DLC 65 km/h 0.22°
# worse on the cross-vehicle test. The NIS of the nominal van in the linear range is about 0.08.
# Figures in models/README.md.
NIS_TIME_CONSTANT_S = 1.0
KF_HOLDS_BELOW_NIS = 0.15


def _dt(dt_s: float) -> float:
    dt = float(dt_s)
    if not (math.isfinite(dt) and dt > 0):
        raise EdgeValueError(f"dt_s must be a finite time step > 0 in seconds, got {dt_s!r}")
    return dt


def roll_gradient_rad_per_mps2(constants: VehicleConstants) -> float:
    """K_φ from the IMU gain the constants record (gain = 1 + g·K_φ)."""
    return (constants.ay_sensor_gain - 1.0) / GRAVITY_MPS2


class RollGradient:
    """φ = K_φ·a_y,meas / (1 + g·K_φ) (see the module docstring); stateless."""

    def __init__(self, constants: VehicleConstants):
        self.gain_rad_per_mps2 = roll_gradient_rad_per_mps2(constants) / constants.ay_sensor_gain

    def step(self, ay_mps2: float) -> float:
        return self.gain_rad_per_mps2 * float(ay_mps2)


class KinematicSideslip:
    """β from integrating a_y/v_x − r with a wash-out of ``washout_s`` (drift correction)."""

    def __init__(self, constants: VehicleConstants, dt_s: float, washout_s: float = 2.0):
        self.dt = _dt(dt_s)
        if not (math.isfinite(washout_s) and washout_s > 0):
            raise EdgeValueError(f"washout_s must be a time constant > 0 in seconds, got {washout_s!r}")
        self.decay = math.exp(-self.dt / washout_s)
        self.ay_gain = constants.ay_sensor_gain
        self.min_speed_mps = constants.min_speed_mps
        self.beta = 0.0

    def reset(self) -> None:
        self.beta = 0.0

    def step(self, ay_mps2: float, yaw_rate_rads: float, vx_mps: float) -> float:
        v = float(vx_mps)
        if v < self.min_speed_mps:
            self.beta = 0.0
            return 0.0
        rate = float(ay_mps2) / self.ay_gain / v - float(yaw_rate_rads)
        self.beta = self.decay * self.beta + self.dt * rate
        return self.beta


class SingleTrackKalman:
    """Kalman filter on (β, r) of the linear single-track model; see the module docstring.

    Noise (standard deviations): ``process_beta_rad`` and ``process_yaw_rate_rads`` per √s (the model's
    error: the tyres are not linear and the constants nominal), ``yaw_rate_noise_rads`` and
    ``ay_noise_mps2`` on the measurements (sensor noise plus the model's error in a_y)."""

    def __init__(self, constants: VehicleConstants, dt_s: float, *, process_beta_rad: float = 0.02,
                 process_yaw_rate_rads: float = 0.05, yaw_rate_noise_rads: float = 0.003, ay_noise_mps2: float = 0.4,
                 nis_time_constant_s: float = NIS_TIME_CONSTANT_S):
        self.c = constants
        self.dt = _dt(dt_s)
        self.q = (process_beta_rad**2 * self.dt, process_yaw_rate_rads**2 * self.dt)
        self.r_noise = (yaw_rate_noise_rads**2, ay_noise_mps2**2)
        if not (math.isfinite(nis_time_constant_s) and nis_time_constant_s > 0):
            raise EdgeValueError(f"nis_time_constant_s must be a time constant > 0 in seconds, got {nis_time_constant_s!r}")
        self._nis_average = WeightedAverage(nis_time_constant_s, self.dt)
        self.reset()

    def reset(self) -> None:
        self.x = [0.0, 0.0]
        self.p = [[1e-4, 0.0], [0.0, 1e-4]]
        self._running = False
        self._restart_nis()

    def _restart_nis(self) -> None:
        #: This step's normalised innovation squared ν_r²/S_r + ν_a²/S_a (NaN while the filter is not running).
        self.nis = math.nan
        self._nis_average.reset()

    @property
    def nis_mean(self) -> float:
        """The NIS averaged causally with the time constant ``nis_time_constant_s`` (an exponential
        average, normalised by its weight so the first steps after a start are not biased to 0); NaN
        before the first update. Small: the linear nominal model explains the measured yaw rate and
        a_y; large: it does not (saturating tyres, another vehicle's cornering stiffness)."""
        return self._nis_average.value

    def _matrices(self, v: float) -> tuple[list[list[float]], list[float], list[float], float]:
        """A (2×2), B (2), the a_y row H_a (2) and its δ term at speed v."""
        c = self.c
        m, iz, a, b = c.mass_kg, c.yaw_inertia_kgm2, c.cg_to_front_m, c.cg_to_rear_m
        cf, cr = c.cornering_front_n_per_rad, c.cornering_rear_n_per_rad
        A = [[-(cf + cr) / (m * v), (b * cr - a * cf) / (m * v * v) - 1.0],
             [(b * cr - a * cf) / iz, -(a * a * cf + b * b * cr) / (iz * v)]]
        B = [cf / (m * v), a * cf / iz]
        Ha = [-(cf + cr) / m, (b * cr - a * cf) / (m * v)]
        return A, B, Ha, cf / m

    def step(self, steer_rad: float, vx_mps: float, yaw_rate_rads: float, ay_mps2: float) -> float:
        v, delta = float(vx_mps), float(steer_rad)
        c = self.c
        if v < c.min_speed_mps:
            self.x = [delta * c.cg_to_rear_m / c.wheelbase_m, v * delta / c.wheelbase_m]
            self._running = False
            self._restart_nis()
            return self.x[0]
        A, B, Ha, da = self._matrices(v)
        if not self._running:  # start (or restart) in the model's steady state for this δ and v
            self.x = list(_steady_state(c, delta, v))
            self._running = True
        self._predict(A, B, delta)
        self.nis = self._update(Ha, da, delta, float(yaw_rate_rads), float(ay_mps2) / c.ay_sensor_gain)
        self._nis_average.update(self.nis)
        return self.x[0]

    def _predict(self, A: list[list[float]], B: list[float], delta: float) -> None:
        dt = self.dt
        a2 = [[A[i][0] * A[0][j] + A[i][1] * A[1][j] for j in range(2)] for i in range(2)]
        F = [[(i == j) + A[i][j] * dt + 0.5 * a2[i][j] * dt * dt for j in range(2)] for i in range(2)]
        G = [(B[i] + 0.5 * (A[i][0] * B[0] + A[i][1] * B[1]) * dt) * dt for i in range(2)]
        x = self.x
        self.x = [F[i][0] * x[0] + F[i][1] * x[1] + G[i] * delta for i in range(2)]
        p = self.p
        fp = [[F[i][0] * p[0][j] + F[i][1] * p[1][j] for j in range(2)] for i in range(2)]
        self.p = [[fp[i][0] * F[j][0] + fp[i][1] * F[j][1] + (self.q[i] if i == j else 0.0) for j in range(2)]
                  for i in range(2)]

    def _update(self, Ha: list[float], da: float, delta: float, r_meas: float, ay_meas: float) -> float:
        """Both measurements, one after the other (they are uncorrelated): two scalar updates. Returns the
        NIS, the sum of each innovation's square over its variance (that sum is the joint ν'·S⁻¹·ν)."""
        nis = 0.0
        for h, z, noise in (([0.0, 1.0], r_meas, self.r_noise[0]), (Ha, ay_meas - da * delta, self.r_noise[1])):
            p, x = self.p, self.x
            ph = [p[0][0] * h[0] + p[0][1] * h[1], p[1][0] * h[0] + p[1][1] * h[1]]
            s = h[0] * ph[0] + h[1] * ph[1] + noise
            k = [ph[0] / s, ph[1] / s]
            innovation = z - (h[0] * x[0] + h[1] * x[1])
            self.x = [x[0] + k[0] * innovation, x[1] + k[1] * innovation]
            self.p = [[p[i][j] - k[i] * ph[j] for j in range(2)] for i in range(2)]
            nis += innovation * innovation / s
        return nis


def _steady_state(c: VehicleConstants, delta: float, v: float) -> tuple[float, float]:
    try:
        return c.steady_state(delta, v)
    except EdgeValueError:  # past an oversteering vehicle's critical speed: start from straight ahead
        return 0.0, 0.0


#: The baselines' outputs a model may take as input signals (:class:`BaselineSignals`), in this order.
BASELINE_SIGNALS = ("roll_gradient_rad", "kinematic_sideslip_rad", "kf_sideslip_rad")
#: The six CAN + IMU signals they are computed from, in the order :meth:`BaselineSignals.step` takes.
SOURCE_SIGNALS = ("ay_mps2", "yaw_rate_rads", "road_wheel_angle_rad", "vx_mps")


class SideslipFallback:
    """Which sideslip the van app publishes: the network's (source :attr:`NETWORK`) or the single-track
    Kalman filter's (:attr:`BASELINE`) while the filter's averaged NIS (:attr:`SingleTrackKalman.nis_mean`)
    is under ``threshold``: there the linear nominal model explains the measured yaw rate and a_y, and its
    sideslip beats the network's on the training family's low-slip runs. A NaN NIS (the filter not
    running) keeps the network. Works on floats (the device, per cycle) and arrays (the recipe's tables)."""

    NETWORK, BASELINE = 0, 1

    def __init__(self, threshold: float = KF_HOLDS_BELOW_NIS):
        if not (math.isfinite(threshold) and threshold > 0):
            raise EdgeValueError(f"the fallback's NIS threshold must be a finite number > 0, got {threshold!r}")
        self.threshold = float(threshold)

    def source(self, nis_mean: Any) -> Any:
        """:attr:`BASELINE` where ``nis_mean`` < threshold, else :attr:`NETWORK` (an int, or an int array)."""
        if np.ndim(nis_mean):
            return (np.asarray(nis_mean, float) < self.threshold).astype(int)
        return self.BASELINE if float(nis_mean) < self.threshold else self.NETWORK

    def choose(self, network_rad: Any, kf_rad: Any, nis_mean: Any) -> tuple[Any, Any]:
        """(the sideslip published, its source) for the network's and the filter's sideslip, in rad."""
        source = self.source(nis_mean)
        if np.ndim(source):
            return np.where(source == self.BASELINE, kf_rad, network_rad), source
        return (float(kf_rad) if source == self.BASELINE else float(network_rad)), source


class BaselineSignals:
    """The baselines stepped together on the device, as extra model inputs or as a fallback: from
    ``record`` = a bundle's ``baselines`` entry ``{"vehicle": VehicleConstants dict, "dt_s": ...}``."""

    def __init__(self, constants: VehicleConstants, dt_s: float, nis_time_constant_s: float = NIS_TIME_CONSTANT_S):
        self.constants, self.dt_s = constants, _dt(dt_s)
        self.roll = RollGradient(constants)
        self.kinematic = KinematicSideslip(constants, dt_s)
        self.kf = SingleTrackKalman(constants, dt_s, nis_time_constant_s=nis_time_constant_s)

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> "BaselineSignals":
        try:
            return cls(VehicleConstants.from_dict(record["vehicle"]), float(record["dt_s"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise EdgeValueError(f"the bundle's baselines record must hold 'vehicle' (VehicleConstants) and 'dt_s', "
                                 f"got {record!r:.200} ({exc}); re-export the bundle") from exc

    def to_record(self) -> dict[str, Any]:
        return {"vehicle": self.constants.to_dict(), "dt_s": self.dt_s, "signals": list(BASELINE_SIGNALS)}

    def reset(self) -> None:
        """After a gap in the inputs: the integrator and the filter start afresh (as each recorded run)."""
        self.kinematic.reset()
        self.kf.reset()

    def step(self, ay_mps2: float, yaw_rate_rads: float, steer_rad: float, vx_mps: float) -> tuple[float, float, float]:
        """One sample: (φ of the roll gradient, β kinematic, β of the single-track Kalman filter), rad."""
        return (self.roll.step(ay_mps2), self.kinematic.step(ay_mps2, yaw_rate_rads, vx_mps),
                self.kf.step(steer_rad, vx_mps, yaw_rate_rads, ay_mps2))


def baselines_over_runs(constants: VehicleConstants, dt_s: float, run: np.ndarray, signals: Mapping[str, np.ndarray],
                        nis_time_constant_s: float = NIS_TIME_CONSTANT_S) -> dict[str, dict[str, np.ndarray]]:
    """Every baseline over pooled runs (each run from a fresh state): ``{"roll": {name: (N,)},
    "sideslip": {name: (N,)}, "kf_nis": {"nis": (N,), "nis_mean": (N,)}}``, angles in rad, the Kalman
    filter's NIS per step and averaged (:attr:`SingleTrackKalman.nis_mean`). ``signals``: ``ay_mps2``,
    ``yaw_rate_rads``, ``road_wheel_angle_rad``, ``vx_mps`` arrays (N,), as the device decodes them."""
    ay, r = np.asarray(signals["ay_mps2"], float), np.asarray(signals["yaw_rate_rads"], float)
    delta, vx = np.asarray(signals["road_wheel_angle_rad"], float), np.asarray(signals["vx_mps"], float)
    run = np.asarray(run)
    n = len(run)
    out = np.empty((n, len(BASELINE_SIGNALS) + 2))
    starts = np.flatnonzero(np.r_[True, run[1:] != run[:-1]])
    for a, b in zip(starts, np.r_[starts[1:], n], strict=True):
        stepper = BaselineSignals(constants, dt_s, nis_time_constant_s)  # the device's own code, fresh per run
        kf = stepper.kf
        for i in range(a, b):
            out[i, :3] = stepper.step(ay[i], r[i], delta[i], vx[i])
            out[i, 3:] = kf.nis, kf.nis_mean
    return {"roll": {"zero": np.zeros(n), "roll_gradient": out[:, 0]},
            "sideslip": {"zero": np.zeros(n), "kinematic": out[:, 1], "single_track_kf": out[:, 2]},
            "kf_nis": {"nis": out[:, 3], "nis_mean": out[:, 4]}}
