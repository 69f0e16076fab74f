"""Random urban driving cycles for the EV on the dynamometer (seed 002) and their dataset.

Seed 002 drove random cycles up to 45 km/h for 10 000 s in total and logged CAN at 100 Hz. A cycle
here is a random sequence of phases, each drawn independently per run: accelerate (0.5–2.0 m/s²) to
a target of 10–45 km/h, cruise 2–10 s, then either slow to a lower target or stop (0.5–3.0 m/s²) and
wait 1–5 s. A driver model tracks the profile: a PI loop on speed with the profile's acceleration as
feed-forward becomes accelerator pedal when positive and brake pedal when negative.

Example::

    data = run_ev_cycles(runs=4, duration_s=120.0, seed=1)     # 100 Hz rows, run-major
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from edge.errors import EdgeValueError
from hil_sim.plants.ev_brake import EvOnDyno, EvParams

KMH = 1 / 3.6

DEFAULT_EV_NOISE: dict[str, float] = {
    "vehicle_speed_kmh": 0.05,
    "motor_speed_rpm": 2.0,
    "motor_torque_nm": 0.5,
    "battery_voltage_v": 0.2,
    "battery_current_a": 0.3,
}


def random_speed_profiles(runs: int, duration_s: float, dt_s: float, seed: int = 0,
                          max_speed_kmh: float = 45.0) -> tuple[np.ndarray, np.ndarray]:
    """Target speed (m/s) and its acceleration (m/s²), shaped (runs, steps) on a ``dt_s`` grid."""
    if runs < 1 or not duration_s > 0 or not dt_s > 0:
        raise EdgeValueError(f"need runs >= 1, duration_s > 0, dt_s > 0; got {runs}, {duration_s}, {dt_s}")
    rng = np.random.default_rng(seed)
    steps = int(round(duration_s / dt_s)) + 1
    speed = np.zeros((runs, steps))
    accel = np.zeros((runs, steps))
    for run in range(runs):
        v, k = 0.0, int(round(rng.uniform(1.0, 3.0) / dt_s))         # start at rest for 1–3 s
        while k < steps:
            target = rng.uniform(10.0, max_speed_kmh) * KMH
            if target < v or rng.random() < 0.35:                    # slow down or stop
                target = 0.0 if rng.random() < 0.5 else rng.uniform(0.0, max(v - 2.0, 0.0))
                rate = -rng.uniform(0.5, 3.0)
            else:
                rate = rng.uniform(0.5, 2.0)
            n = max(1, int(math.ceil(abs(target - v) / abs(rate) / dt_s)))
            ramp = v + rate * dt_s * np.arange(1, n + 1)
            ramp = np.minimum(ramp, target) if rate > 0 else np.maximum(ramp, target)
            end = min(steps, k + n)
            speed[run, k:end] = ramp[: end - k]
            accel[run, k:end] = rate
            v, k = target, end
            hold = int(round((rng.uniform(1.0, 5.0) if v == 0.0 else rng.uniform(2.0, 10.0)) / dt_s))
            speed[run, k:k + hold] = v
            k += hold
    return speed, accel


class CycleDriver:
    """The driver model of the cycles: a PI loop on speed with the profile's acceleration (and the
    road load) as feed-forward; positive demand becomes accelerator pedal, negative brake pedal;
    stopped on a zero target it holds the brake at 25 %. ``target_mps``/``accel_mps2``: (runs, steps)
    on the ``dt_s`` grid (:func:`random_speed_profiles`); past the last step the last one holds.

    Example::

        driver = CycleDriver(*random_speed_profiles(1, 60.0, 0.005, seed=3), 0.005, ev.params)
        driver.apply(ev, k); ev.step(0.005)
    """

    KP_PER_S = 0.8      # m/s² per m/s of speed error
    KI_PER_S2 = 0.3     # m/s² per m of integrated error

    def __init__(self, target_mps: np.ndarray, accel_mps2: np.ndarray, dt_s: float, params: EvParams):
        self.target_mps = np.atleast_2d(np.asarray(target_mps, dtype=float))
        self.accel_mps2 = np.atleast_2d(np.asarray(accel_mps2, dtype=float))
        self.dt_s = float(dt_s)
        self.params = params
        self._integral = np.zeros(self.target_mps.shape[0])
        p = params
        self._decel_per_brake = p.brakes.max_master_pressure_pa * p.brakes.torque_per_pa / p.tyre_radius_m / p.mass_kg
        self._accel_per_pedal = p.motor_max_torque_nm * p.gear_ratio * p.transmission_efficiency / p.tyre_radius_m / p.mass_kg

    @property
    def steps(self) -> int:
        return self.target_mps.shape[1]

    def apply(self, ev: EvOnDyno, k: int) -> None:
        """Set the pedals of ``ev`` for step ``k`` of the profile (call once per step, in order)."""
        k = min(int(k), self.steps - 1)
        p, dt = self.params, self.dt_s
        target = self.target_mps[:, k]
        error = target - ev.speed_mps
        self._integral = np.clip(self._integral + error * dt, -2.0, 2.0)
        demand = self.accel_mps2[:, k] + self.KP_PER_S * error + self.KI_PER_S2 * self._integral \
            + p.road_load_n(ev.speed_mps) / p.mass_kg
        stopped = (target == 0.0) & (ev.speed_mps < 0.3)
        ev.set_pedals(accelerator=np.clip(demand / self._accel_per_pedal, 0.0, 1.0) * ~stopped,
                      brake=np.where(stopped, 0.25, np.clip(-demand / self._decel_per_brake * 1.5, 0.0, 1.0)))


def run_ev_cycles(
    runs: int = 8,
    duration_s: float = 300.0,
    rate_hz: float = 100.0,
    seed: int = 0,
    noise: str | Mapping[str, float] | None = None,
    params: EvParams | None = None,
    dt_s: float = 0.005,
    soc0: float | tuple[float, float] | np.ndarray = 0.8,
) -> dict[str, np.ndarray]:
    """Simulate ``runs`` random cycles and sample at ``rate_hz`` (100 Hz like the seed's CAN log).

    The plant and the driver step every ``dt_s`` (5 ms: the hydraulics are integrated exactly, the
    pedal lag is 60 ms and the car's speed changes slowly). ``soc0``: the battery's initial state of
    charge (0..1): one value, one per run (an array), or a (low, high) range each run draws its own
    from (seeded by ``seed``), so the battery voltage and SoC a model sees span more than one level."""
    per_sample = int(round(1.0 / (rate_hz * dt_s)))
    if per_sample < 1 or abs(per_sample * dt_s * rate_hz - 1.0) > 1e-9:
        raise EdgeValueError(f"rate_hz ({rate_hz}) must divide 1/dt_s ({1 / dt_s:g} Hz)")
    target, accel = random_speed_profiles(runs, duration_s, dt_s, seed)
    if isinstance(soc0, (tuple, list)) and len(soc0) == 2:
        lo, hi = soc0
        soc0 = np.random.default_rng(seed + 2).uniform(lo, hi, runs)
    ev = EvOnDyno(params, batch=runs, soc0=soc0)
    driver = CycleDriver(target, accel, dt_s, ev.params)
    samples = []
    steps = target.shape[1]
    for k in range(steps):
        if k % per_sample == 0:
            samples.append(ev.signals())
        if k == steps - 1:
            break
        driver.apply(ev, k)
        ev.step(dt_s)
    names = list(samples[0])
    count = len(samples)
    rng = np.random.default_rng(seed + 1)
    table = _noise(noise)
    out: dict[str, np.ndarray] = {
        "run": np.repeat(np.arange(runs), count),
        "t_s": np.tile(np.arange(count) / rate_hz, runs),
    }
    for name in names:
        flat = np.stack([s[name] for s in samples], axis=1).reshape(-1)
        if table.get(name):
            flat = flat + rng.normal(0.0, table[name], size=flat.shape)
        out[name] = flat
    out["true_target_speed_kmh"] = (target[:, ::per_sample][:, :count] * 3.6).reshape(-1)
    return out


def _noise(noise: str | Mapping[str, float] | None) -> dict[str, float]:
    if noise is None:
        return {}
    if noise == "default":
        return dict(DEFAULT_EV_NOISE)
    if isinstance(noise, str):
        raise EdgeValueError(f"noise must be None, 'default' or a dict of channel → std, got {noise!r}")
    if any(name.startswith("true_") for name in noise):
        raise EdgeValueError("noise on a truth column would corrupt the labels")
    return {k: float(v) for k, v in noise.items()}
