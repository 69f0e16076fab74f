"""Seed 000's van data sets on our plant: the training grid (its Table 1) and held-out evaluation runs.

Training (:func:`training_manoeuvres`, Table 1 of the roll/sideslip study, TruckSim van):

============  =================  ========================================  ==============================
manoeuvre     road μ             speeds (km/h)                             steering-wheel angle
============  =================  ========================================  ==============================
DLC left      0.3 / 0.5 / 1.0    20–70 / 20–120 / 20–120 (step 10)         path following (ISO 3888-1)
DLC right     0.3 / 0.5 / 1.0    20–70 / 20–120 / 20–120                   path following
J-turn L + R  0.3, 0.5, 1.0      20–110 (step 10)                          40, 60, 90, 100, 120°
sine steer    0.5, 0.85          ramp 30 → 60 in 30 s                      ±60°, ±90° at 0.2 and 0.5 Hz
============  =================  ========================================  ==============================

The table lists no 40 km/h left DLC on μ 1.0; we follow it and use that gap as one of the held-out
runs. Runs in which the van loses stability are dropped afterwards (``run_stable`` in the dataset), as
the study discarded them.

Evaluation (:func:`evaluation_manoeuvres`), one run each, none of them in the training grid:

- ``sine_sweep_40kmh_mu0.85`` — the study's own validation test (its Table 3, Figure 10): a handling
  sine sweep, steering-wheel amplitude ±90° → ±10° while the frequency falls 0.5 → 0.2 Hz, μ 0.85,
  40 km/h. The study gives neither the duration nor the sweep law; we sweep both linearly over 40 s.
- ``dlc_left_40kmh_mu1.0`` — the gap in Table 1.
- ``dlc_right_65kmh_mu0.7`` and ``jturn_left_75kmh_75deg_mu0.7`` — a speed, amplitude and μ between
  the grid's values (μ 0.7 appears nowhere in the grid).

Example::

    train = add_sensor_noise(seed000_dataset(training_manoeuvres(VAN)), seed=1)   # columns, 50 Hz
    evaluation = evaluation_manoeuvres(VAN)         # name -> Manoeuvre (batch of one)
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from edge.errors import EdgeValueError
from hil_sim.plants.vehicle import VAN, Road, VehicleParams
from hil_sim.scenarios.dataset import DEFAULT_SENSOR_NOISE, concatenate, run_manoeuvre
from hil_sim.scenarios.drivers import Driver, OpenLoopSteer, SpeedHold, smooth_step
from hil_sim.scenarios.manoeuvres import KMH, Manoeuvre, double_lane_change, sine_steer, step_steer

#: Table 1 of seed 000 (speeds in km/h, steering-wheel amplitudes in degrees).
TABLE1: dict[str, object] = {
    "dlc": {0.3: tuple(range(20, 71, 10)), 0.5: tuple(range(20, 121, 10)), 1.0: tuple(range(20, 121, 10))},
    "dlc_missing": {("left", 1.0): (40,)},  # absent from the table's left-DLC row on μ 1.0
    "jturn_speeds_kmh": tuple(range(20, 111, 10)),
    "jturn_amplitudes_deg": (40, 60, 90, 100, 120),
    "jturn_mu": (0.3, 0.5, 1.0),
    "sine_amplitudes_deg": (60, 90),
    "sine_frequencies_hz": (0.2, 0.5),
    "sine_mu": (0.5, 0.85),
}


def sine_sweep(
    vehicle: VehicleParams = VAN,
    speed_kmh: float = 40.0,
    mu: float = 0.85,
    amplitude_deg: tuple[float, float] = (90.0, 10.0),
    frequency_hz: tuple[float, float] = (0.5, 0.2),
    duration_s: float = 40.0,
    ramp_in_s: float = 0.5,
) -> Manoeuvre:
    """Handling sine sweep at constant speed: the steering-wheel amplitude goes linearly from
    ``amplitude_deg[0]`` to ``[1]`` and the frequency from ``frequency_hz[0]`` to ``[1]`` over
    ``duration_s`` (phase integrated, so the frequency change is smooth); cosine ramp-in."""
    a0, a1 = (math.radians(a) for a in amplitude_deg)
    f0, f1 = frequency_hz
    if duration_s <= 0 or min(f0, f1) <= 0:
        raise EdgeValueError(f"sine_sweep needs duration_s > 0 and frequencies > 0, got {duration_s}, {frequency_hz}")
    rate = (f1 - f0) / duration_s

    def steering_wheel_rad(t: float) -> float:
        t = min(t, duration_s)
        phase = 2 * math.pi * (f0 * t + 0.5 * rate * t * t)
        return smooth_step(t, 0.0, ramp_in_s) * (a0 + (a1 - a0) * t / duration_s) * math.sin(phase)

    speed = np.array([speed_kmh * KMH])
    return Manoeuvre(
        name="sine_sweep", vehicle=vehicle, duration_s=duration_s, initial_speed_mps=speed, road=Road(mu=[mu]),
        driver=Driver(OpenLoopSteer(steering_wheel_rad), SpeedHold(lambda t: speed)),
        conditions={"speed_kmh": np.array([speed_kmh]), "mu": np.array([mu]),
                    "amplitude_from_deg": np.array([amplitude_deg[0]]), "frequency_from_hz": np.array([f0])},
    )


def training_manoeuvres(
    vehicle: VehicleParams = VAN,
    table: Mapping[str, object] | None = None,
) -> list[Manoeuvre]:
    """Seed 000's Table 1 as batched manoeuvres: one double-lane-change batch over every (speed, μ,
    direction) of the table's DLC rows (simulating one batch is as fast as simulating one run; the
    runs the table does not list are marked ``cond_in_table`` 0 and dropped by :func:`seed000_dataset`),
    one J-turn grid and one sine-steer grid. ``table`` overrides entries of :data:`TABLE1` (tests pass
    a tiny grid)."""
    t = {**TABLE1, **(table or {})}
    out: list[Manoeuvre] = []
    dlc: Mapping[float, Sequence[float]] = t["dlc"]  # type: ignore[assignment]
    missing: Mapping = t.get("dlc_missing", {})  # type: ignore[assignment]
    speeds = sorted({s for row in dlc.values() for s in row})
    if speeds:
        m = double_lane_change(vehicle, speeds_kmh=speeds, mu=sorted(dlc), direction=("left", "right"))
        c = m.conditions
        listed = [
            float(s) in dlc[float(mu)] and float(s) not in missing.get(("left" if d > 0 else "right", float(mu)), ())
            for s, mu, d in zip(c["speed_kmh"], c["mu"], c["direction"], strict=True)
        ]
        c["in_table"] = np.array(listed, dtype=float)
        out.append(m)
    if t["jturn_speeds_kmh"]:
        out.append(step_steer(vehicle, speeds_kmh=t["jturn_speeds_kmh"], steering_wheel_deg=t["jturn_amplitudes_deg"],
                              mu=t["jturn_mu"], direction=("left", "right")))
    if t["sine_amplitudes_deg"]:
        out.append(sine_steer(vehicle, steering_wheel_deg=t["sine_amplitudes_deg"], frequency_hz=t["sine_frequencies_hz"],
                              mu=t["sine_mu"]))
    return out


def seed000_dataset(
    manoeuvres: Sequence[Manoeuvre],
    rate_hz: float = 50.0,
    stable_only: bool = True,
) -> dict[str, np.ndarray]:
    """Simulate ``manoeuvres`` noise-free at ``rate_hz`` and pool them (:func:`concatenate`), keeping
    the runs Table 1 lists and, with ``stable_only``, those in which the van stayed stable. Add the
    sensor noise afterwards with :func:`add_sensor_noise` (one simulation gives clean and noisy sets)."""
    pieces = []
    for m in manoeuvres:
        data = run_manoeuvre(m, rate_hz, noise=None)
        keep = np.ones(len(data["t_s"]), dtype=bool)
        if "cond_in_table" in data:
            keep &= data["cond_in_table"] > 0.5
        if stable_only:
            keep &= data["run_stable"]
        if keep.any():
            pieces.append({k: v[keep] for k, v in data.items()})
    if not pieces:
        raise EdgeValueError("no stable run left in the manoeuvres given")
    return concatenate(pieces)


def family_dataset(
    vehicles: Sequence[VehicleParams],
    table: Mapping[str, object] | None = None,
    rate_hz: float = 50.0,
    run_fraction: float = 1.0,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Table 1 (or ``table``) on every vehicle of ``vehicles`` (e.g. draws of a
    :class:`~hil_sim.scenarios.vehicle_family.VehicleFamily`), pooled: each vehicle's stable runs, of
    which a random ``run_fraction`` is kept (``np.random.default_rng(seed)``; at least one run per
    vehicle). Rows carry the ``vehicle`` name and ``vehicle_index`` (position in ``vehicles``)."""
    if not 0 < run_fraction <= 1:
        raise EdgeValueError(f"run_fraction must be in (0, 1], got {run_fraction}")
    rng = np.random.default_rng(seed)
    pieces = []
    for index, vehicle in enumerate(vehicles):
        data = seed000_dataset(training_manoeuvres(vehicle, table), rate_hz)
        runs = np.unique(data["run"])
        keep_runs = runs if run_fraction >= 1 else rng.choice(runs, max(1, int(round(run_fraction * len(runs)))),
                                                              replace=False)
        keep = np.isin(data["run"], keep_runs)
        piece = {k: v[keep] for k, v in data.items()}
        piece["vehicle_index"] = np.full(int(keep.sum()), index, dtype=int)
        pieces.append(piece)
    return concatenate(pieces)


def add_sensor_noise(
    dataset: Mapping[str, np.ndarray],
    noise: Mapping[str, float] | None = None,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """A copy of ``dataset`` with Gaussian noise (``noise``: channel -> std, default
    :data:`~hil_sim.scenarios.dataset.DEFAULT_SENSOR_NOISE`) on its sensor channels, drawn from
    ``np.random.default_rng(seed)``; truth columns (``true_*``) are never touched."""
    table = dict(DEFAULT_SENSOR_NOISE if noise is None else noise)
    rng = np.random.default_rng(seed)
    out = dict(dataset)
    for name in sorted(table):
        if name.startswith("true_"):
            raise EdgeValueError(f"noise on truth column {name!r} would corrupt the labels")
        if name in out and table[name] > 0:
            out[name] = out[name] + rng.normal(0.0, table[name], size=out[name].shape)
    return out


def evaluation_manoeuvres(vehicle: VehicleParams = VAN, names: Sequence[str] | None = None) -> dict[str, Manoeuvre]:
    """The held-out runs (see the module docstring), by name; ``names`` picks some of them."""
    builders = {
        "sine_sweep_40kmh_mu0.85": lambda: sine_sweep(vehicle, 40.0, 0.85),
        "dlc_left_40kmh_mu1.0": lambda: double_lane_change(vehicle, speeds_kmh=[40], mu=[1.0], direction=["left"]),
        "dlc_right_65kmh_mu0.7": lambda: double_lane_change(vehicle, speeds_kmh=[65], mu=[0.7], direction=["right"]),
        "jturn_left_75kmh_75deg_mu0.7": lambda: step_steer(vehicle, speeds_kmh=[75], steering_wheel_deg=[75], mu=[0.7],
                                                           direction=["left"]),
    }
    chosen = list(builders) if names is None else list(names)
    unknown = [n for n in chosen if n not in builders]
    if unknown:
        raise EdgeValueError(f"unknown evaluation manoeuvre(s) {unknown}; known: {list(builders)}")
    return {n: builders[n]() for n in chosen}


def angle_error_metrics(estimate_rad: np.ndarray, truth_rad: np.ndarray,
                        names: Sequence[str] = ("roll", "sideslip")) -> dict[str, dict[str, float | None]]:
    """Per column of (N, k) arrays in rad: RMSE and max |error| in degrees (as seed 000 reports them)
    and its norm error E_t = sqrt(∫(true − est)² dt) / sqrt(∫(true − mean(true))² dt) (its eq. 11,
    equal sample spacing)."""
    err = np.degrees(np.asarray(estimate_rad, np.float64) - np.asarray(truth_rad, np.float64)).reshape(len(truth_rad), -1)
    truth = np.degrees(np.asarray(truth_rad, np.float64)).reshape(len(truth_rad), -1)
    out: dict[str, dict[str, float | None]] = {}
    for j, name in enumerate(names):
        if len(err) == 0:
            out[name] = {"rmse_deg": None, "max_abs_deg": None, "norm_error": None}
            continue
        spread = float(np.sum((truth[:, j] - truth[:, j].mean()) ** 2))
        out[name] = {
            "rmse_deg": float(np.sqrt(np.mean(err[:, j] ** 2))),
            "max_abs_deg": float(np.max(np.abs(err[:, j]))),
            "norm_error": float(np.sqrt(np.sum(err[:, j] ** 2) / spread)) if spread > 0 else None,
        }
    return out
