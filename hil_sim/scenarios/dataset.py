"""Run a manoeuvre through the vehicle plant and return a columnar dataset (dict of numpy arrays).

The driver updates at ``control_hz`` (the smallest multiple of the output rate that is ≥ 100 Hz), the
vehicle integrates in RK4 steps of ≤ 5 ms, and samples are taken at the output rate (no anti-alias
filter: like a CAN logger reading the latest values). Rows are runs × time, run-major; every row has
``run``, ``t_s``, the sensor channels (optionally with Gaussian noise), the ``true_*`` labels, the
run's ``cond_*`` conditions, ``manoeuvre`` and ``vehicle`` names and ``run_stable`` (|β| < 15°
whenever faster than 3 m/s, never rolling backwards: seed 000 discarded runs in which the van lost
stability). Traction-loss
manoeuvres add ``max_slip_mps``, ``label`` and ``is_event`` (seed 001's hysteresis rule).

Noise (``noise="default"``) uses :data:`DEFAULT_SENSOR_NOISE` — automotive-grade IMU, steering and
wheel-speed sensor noise, our assumptions — or a dict of channel → standard deviation. The noise is
drawn from ``np.random.default_rng(seed)``, so a dataset is reproducible.

Example::

    data = run_manoeuvre(double_lane_change(VAN, speeds_kmh=[60], mu=[1.0]), rate_hz=50, noise="default")
    save_npz(data, "dlc.npz")
"""

from __future__ import annotations

import math
import os
from typing import Mapping

import numpy as np

from edge.errors import EdgeValueError
from hil_sim.plants.vehicle import WHEELS, VehicleModel
from hil_sim.scenarios.labels import slip_hysteresis_labels
from hil_sim.scenarios.manoeuvres import Manoeuvre

#: Standard deviations of the sensor noise (units of each channel).
DEFAULT_SENSOR_NOISE: dict[str, float] = {
    "ax_mps2": 0.05,
    "ay_mps2": 0.05,
    "az_mps2": 0.05,
    "roll_rate_rads": math.radians(0.1),
    "pitch_rate_rads": math.radians(0.1),
    "yaw_rate_rads": math.radians(0.1),
    "steering_wheel_angle_rad": math.radians(0.2),
    "road_wheel_angle_rad": math.radians(0.2) / 15.0,
    "vx_mps": 0.05,
    "engine_rpm": 10.0,
    **{f"wheel_speed_{w}_mps": 0.03 for w in WHEELS},
}


def control_rate_hz(rate_hz: float) -> float:
    """Driver update rate: the smallest integer multiple of ``rate_hz`` that is at least 100 Hz."""
    return rate_hz * math.ceil(100.0 / rate_hz - 1e-9)


def run_manoeuvre(
    manoeuvre: Manoeuvre,
    rate_hz: float,
    noise: str | Mapping[str, float] | None = None,
    seed: int = 0,
    max_step_s: float = 0.005,
) -> dict[str, np.ndarray]:
    """Simulate every run of ``manoeuvre`` and sample it at ``rate_hz``. See the module docstring."""
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise EdgeValueError(f"rate_hz must be a positive number, got {rate_hz}")
    noise_std = noise_table(noise)
    control_hz = control_rate_hz(rate_hz)
    per_sample = int(round(control_hz / rate_hz))
    dt = 1.0 / control_hz
    samples = int(math.floor(manoeuvre.duration_s * rate_hz + 1e-9)) + 1
    model = VehicleModel(manoeuvre.vehicle, batch=manoeuvre.batch, road=manoeuvre.road, max_step_s=max_step_s)
    model.reset(vx_mps=manoeuvre.initial_speed_mps)
    driver = manoeuvre.driver
    driver.reset()
    records: dict[str, list[np.ndarray]] = {}
    for k in range(samples):
        for name, value in model.signals().items():
            records.setdefault(name, []).append(value)
        if k == samples - 1:
            break
        for j in range(per_sample):
            t = (k * per_sample + j) * dt
            steer, throttle, brake = driver.commands(t, model, dt)
            model.set_controls(steer_road_rad=steer, throttle=throttle, brake=brake)
            model.step(dt)
    # (T, B) → run-major rows
    columns = {name: np.stack(values, axis=1) for name, values in records.items()}
    runs, steps = manoeuvre.batch, samples
    t = np.arange(steps) / rate_hz
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {
        "run": np.repeat(np.arange(runs), steps),
        "t_s": np.tile(t, runs),
        "manoeuvre": np.full(runs * steps, manoeuvre.name),
        "vehicle": np.full(runs * steps, manoeuvre.vehicle.name),
    }
    for name, array in columns.items():
        flat = array.reshape(-1)
        std = noise_std.get(name)
        if std:
            flat = flat + rng.normal(0.0, std, size=flat.shape)
        out[name] = flat
    for name, values in manoeuvre.conditions.items():
        out[f"cond_{name}"] = np.repeat(np.asarray(values), steps)
    moving = columns["true_ground_speed_mps"] > 3.0          # sideslip means little at walking pace
    sideslip = np.where(moving, np.abs(columns["true_sideslip_rad"]), 0.0)
    stable = (np.max(sideslip, axis=1) < math.radians(15.0)) & (np.min(columns["true_vx_mps"], axis=1) > -0.5)
    out["run_stable"] = np.repeat(stable, steps)
    event = manoeuvre.traction_event
    if event is not None:
        slips = np.stack([columns[f"true_slip_{w}_mps"] for w in WHEELS])        # (4, B, T)
        max_slip = np.max(np.abs(slips), axis=0)
        labels = []
        for run in range(runs):
            prep = None
            if event.event_s is not None and event.prep_s > 0:
                prep = (t >= event.event_s - event.prep_s) & (t < event.event_s)
            labels.append(slip_hysteresis_labels(max_slip[run], event.threshold_mps, event.exit_multiplier,
                                                 event.label, event.history, prep))
        out["max_slip_mps"] = max_slip.reshape(-1)
        out["label"] = np.concatenate(labels)
        out["is_event"] = out["label"] == event.label
    return out


def concatenate(datasets: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack datasets row-wise, renumbering runs; columns missing in some datasets are filled
    (NaN for numbers, "" for strings, False for flags) so different manoeuvres can be pooled."""
    if not datasets:
        raise EdgeValueError("concatenate needs at least one dataset")
    names: list[str] = []
    for d in datasets:
        names += [n for n in d if n not in names]
    pieces: dict[str, list[np.ndarray]] = {n: [] for n in names}
    offset = 0
    for d in datasets:
        rows = len(d["t_s"])
        for n in names:
            if n == "run":
                pieces[n].append(d["run"] + offset)
            elif n in d:
                pieces[n].append(d[n])
            else:
                kind = next(x[n].dtype for x in datasets if n in x)
                fill = "" if kind.kind == "U" else (False if kind.kind == "b" else np.nan)
                pieces[n].append(np.full(rows, fill, dtype=kind if kind.kind in "Ub" else float))
        offset += int(d["run"].max()) + 1
    return {n: np.concatenate(v) for n, v in pieces.items()}


def save_npz(dataset: Mapping[str, np.ndarray], path: str | os.PathLike) -> None:
    """Write the columns to a compressed ``.npz`` (no pickles: strings are fixed-width unicode)."""
    arrays = {name: np.asarray(value) for name, value in dataset.items()}
    for name, array in arrays.items():
        if array.dtype == object:
            raise EdgeValueError(f"column {name!r} has dtype object; convert it to numbers or fixed-width strings")
    np.savez_compressed(path, **arrays)


def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as archive:
        return {name: archive[name] for name in archive.files}


def noise_table(noise: str | Mapping[str, float] | None,
                default: Mapping[str, float] = DEFAULT_SENSOR_NOISE) -> dict[str, float]:
    """Sensor-noise standard deviations (channel → std, in the channel's units): ``None`` for none,
    ``"default"`` for ``default`` (the training set's), or a mapping (each std finite and ≥ 0; never on a
    ``true_`` column, which would corrupt the labels). The dataset and the CAN rigs' ECU both use it."""
    if noise is None:
        return {}
    if isinstance(noise, str):
        if noise != "default":
            raise EdgeValueError(f"noise must be None, 'default' or a dict of channel → std, got {noise!r}")
        return dict(default)
    table = {}
    for name, std in noise.items():
        if name.startswith("true_"):
            raise EdgeValueError(f"noise on truth column {name!r} would corrupt the labels; add it to a sensor channel")
        if not (float(std) >= 0 and math.isfinite(float(std))):
            raise EdgeValueError(f"noise std for {name!r} must be finite and >= 0, got {std}")
        table[name] = float(std)
    return table
