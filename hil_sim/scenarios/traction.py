"""Seed 001's Formula-Student traction-loss dataset: scenario grids → runs → 29 features → 20-step windows.

The five events of :data:`hil_sim.scenarios.manoeuvres.TRACTION_SCENARIOS` (standstill launch,
braking lock-up, power oversteer, lift-off oversteer, understeer) on
:data:`~hil_sim.plants.vehicle.FORMULA_STUDENT`, sampled at 20 Hz with the default sensor noise
(:data:`~hil_sim.scenarios.dataset.DEFAULT_SENSOR_NOISE`), labelled per sample by the slip
hysteresis rule (:mod:`hil_sim.scenarios.labels`: enter at T on the instantaneous max slip, leave when
the rolling mean falls under β·T; T per scenario in :mod:`~hil_sim.scenarios.manoeuvres`).

- :data:`TRAINING_GRID` — per scenario, the factory's keyword arguments (grids over μ, speeds,
  throttle / brake, corner fraction, overspeed). Validation runs are drawn from it run-wise.
- :data:`HELD_OUT_GRID` — the same scenarios at conditions the training grid does not contain
  (intermediate μ, speeds, pedals), simulated with their own noise draw: the evaluation set.

Features come from :func:`edge.apps.traction_features.features_of_run` — the device app's own code —
per run (differences restart at each run). Windows follow seed 001 §2.5: the first sample repeated
``window − 1`` times as pre-padding, stride 1, the window's label is its last sample's.

Classes (:data:`edge.apps.traction_features.CLASSES`): 0 = GRIP, then one per event type.

Example::

    runs = simulate_runs(TRAINING_GRID, noise_seed=1)
    x, y, run_of = windows(runs)              # (N, 20, 29), (N,), (N,)
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import numpy as np

from edge.apps.traction_features import CLASSES, EVENT_CLASSES, FEATURES, RAW_CHANNELS, features_of_run
from edge.errors import EdgeValueError
from hil_sim.plants.vehicle import FORMULA_STUDENT, VehicleParams
from hil_sim.scenarios.dataset import run_manoeuvre
from hil_sim.scenarios.manoeuvres import TRACTION_SCENARIOS

RATE_HZ = 20.0
WINDOW = 20

#: The class a scenario's slip-labelled stretches get. The two normal-driving scenarios (hard braking just
#: under lock-up, steady cornering) are mostly GRIP; where their slip does pass T they are labelled like
#: the event they border on.
CLASS_OF_SCENARIO = {"standstill": 1, "lockup": 2, "powerover": 3, "liftoff": 4, "understeer": 5,
                     "braking": 2, "cornering": 5}

#: Training conditions, per scenario: keyword arguments of the TRACTION_SCENARIOS factory.
TRAINING_GRID: dict[str, Any] = {
    "standstill": {"throttle": (0.5, 0.6, 0.7, 0.8, 0.9, 1.0), "mu": (0.3, 0.5, 0.7, 0.9, 1.0)},
    "lockup": {"speeds_kmh": (40, 55, 70, 85, 100), "brake": (0.5, 0.7, 0.85, 1.0), "mu": (0.3, 0.5, 0.7, 1.0)},
    "powerover": {"mu": (0.3, 0.5, 0.7, 0.9, 1.0), "throttle": (0.3, 0.5, 0.7, 0.85, 1.0)},
    # the cornering events are the rare, subtle ones: two corner radii each
    "liftoff": [{"mu": (0.3, 0.5, 0.7, 0.9, 1.0), "corner_fraction": (0.8, 0.85, 0.9, 0.95)},
                {"mu": (0.3, 0.5, 0.7, 0.9, 1.0), "corner_fraction": (0.85, 0.9, 0.95), "radius_m": 30.0}],
    "understeer": [{"mu": (0.3, 0.5, 0.7, 0.9, 1.0), "overspeed": (1.2, 1.4, 1.6, 1.8, 2.0)},
                   {"mu": (0.3, 0.5, 0.7, 0.9, 1.0), "overspeed": (1.35, 1.55, 1.75, 2.1), "radius_m": 25.0}],
    # normal driving, GRIP unless the slip says otherwise: what made the foreign car's false alarms
    "braking": {"speeds_kmh": (45, 70, 95), "lockup_fraction": (0.6, 0.8, 0.9), "mu": (0.3, 0.6, 1.0)},
    "cornering": [{"mu": (0.3, 0.6, 1.0), "corner_fraction": (0.5, 0.7, 0.85)},
                  {"mu": (0.3, 0.6, 1.0), "corner_fraction": (0.6, 0.8), "radius_m": 35.0}],
}

#: Evaluation conditions: none of these μ / pedal / speed values is in TRAINING_GRID (radii: the defaults).
HELD_OUT_GRID: dict[str, Any] = {
    "standstill": {"throttle": (0.55, 0.75, 0.95), "mu": (0.4, 0.6, 0.85)},
    "lockup": {"speeds_kmh": (48, 78, 95), "brake": (0.6, 0.9), "mu": (0.4, 0.6, 0.85)},
    "powerover": {"mu": (0.4, 0.6, 0.85), "throttle": (0.4, 0.6, 0.9)},
    "liftoff": {"mu": (0.4, 0.6, 0.85), "corner_fraction": (0.83, 0.88, 0.93)},
    "understeer": {"mu": (0.4, 0.6, 0.85), "overspeed": (1.3, 1.5, 1.7, 1.9)},
    "braking": {"speeds_kmh": (55, 85), "lockup_fraction": (0.75, 0.85, 0.95), "mu": (0.4, 0.85)},
    "cornering": {"mu": (0.4, 0.85), "corner_fraction": (0.6, 0.75, 0.9), "radius_m": 25.0},
}

#: A grid for tests: one or two runs per scenario.
TINY_GRID: dict[str, Any] = {
    "standstill": {"throttle": (0.9,), "mu": (0.5,)},
    "lockup": {"speeds_kmh": (70,), "brake": (1.0,), "mu": (0.5,)},
    "powerover": {"mu": (0.5,), "throttle": (1.0,)},
    "liftoff": {"mu": (0.5,), "corner_fraction": (0.95,)},
    "understeer": {"mu": (0.5,), "overspeed": (1.9,)},
}


@dataclasses.dataclass
class TractionRun:
    """One simulated run: ``raw`` (T, 12) in RAW_CHANNELS order (with sensor noise), ``features``
    (T, 29), ``labels`` (T,) class ids, ``t_s`` (T,), the scenario, its conditions and the vehicle's name."""

    scenario: str
    conditions: dict[str, float]
    t_s: np.ndarray
    raw: np.ndarray
    features: np.ndarray
    labels: np.ndarray
    max_slip_mps: np.ndarray
    vehicle: str = FORMULA_STUDENT.name


def simulate_runs(grid: Mapping[str, Mapping[str, Any]], noise: str | Mapping[str, float] | None = "default",
                  noise_seed: int = 1, rate_hz: float = RATE_HZ,
                  vehicle: VehicleParams = FORMULA_STUDENT) -> list[TractionRun]:
    """Simulate every scenario of ``grid`` (scenario name → factory kwargs, or a list of them for
    several batches, e.g. two corner radii) on ``vehicle`` and split it into runs (each run keeps the vehicle's name)."""
    runs: list[TractionRun] = []
    batches = [(scenario, kw) for scenario, value in grid.items()
               for kw in (value if isinstance(value, (list, tuple)) else [value])]
    for i, (scenario, kwargs) in enumerate(batches):
        if scenario not in TRACTION_SCENARIOS:
            raise EdgeValueError(f"unknown traction scenario {scenario!r}; known: {sorted(TRACTION_SCENARIOS)}")
        manoeuvre = TRACTION_SCENARIOS[scenario](vehicle=vehicle, **dict(kwargs))
        data = run_manoeuvre(manoeuvre, rate_hz, noise=noise, seed=noise_seed + 7919 * i)
        event_class = CLASS_OF_SCENARIO[scenario]
        for r in np.unique(data["run"]):
            rows = data["run"] == r
            raw = np.stack([np.asarray(data[c], dtype=np.float64)[rows] for c in RAW_CHANNELS], axis=1)
            labels = np.where(data["is_event"][rows], event_class, 0).astype(np.int64)
            conditions = {k[5:]: float(v[rows][0]) for k, v in data.items() if k.startswith("cond_")}
            runs.append(TractionRun(scenario, conditions, data["t_s"][rows], raw, features_of_run(raw), labels,
                                    data["max_slip_mps"][rows], vehicle.name))
    return runs


def run_windows(features: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """A run's features (T, F) → its windows (T, window, F): window k ends at sample k; the first
    sample is repeated ``window − 1`` times in front (seed 001 §2.5)."""
    pad = np.repeat(features[:1], window - 1, axis=0)
    padded = np.concatenate([pad, features], axis=0)
    idx = np.arange(len(features))[:, None] + np.arange(window)[None, :]
    return padded[idx]


def windows(runs: Sequence[TractionRun], window: int = WINDOW) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All runs' windows, labels (class of each window's last sample) and run index per window."""
    if not runs:
        raise EdgeValueError("windows() needs at least one run")
    xs = [run_windows(r.features, window) for r in runs]
    ys = [r.labels for r in runs]
    ids = [np.full(len(r.labels), i) for i, r in enumerate(runs)]
    return (np.concatenate(xs).astype(np.float32), np.concatenate(ys), np.concatenate(ids))


def event_segments(labels: np.ndarray) -> list[tuple[int, int, int]]:
    """Contiguous non-GRIP stretches of a run's labels: (start, end exclusive, class)."""
    out = []
    k, n = 0, len(labels)
    while k < n:
        if labels[k] != 0:
            j = k
            while j < n and labels[j] == labels[k]:
                j += 1
            out.append((k, j, int(labels[k])))
            k = j
        else:
            k += 1
    return out


def time_to_detect(pred: np.ndarray, labels: np.ndarray, rate_hz: float = RATE_HZ,
                   lookback_s: float = 1.0) -> tuple[list[float], int]:
    """Seed 001 §4.2.1's time-to-detect over one run: for each labelled event, the time of the first
    prediction of the event's class, from ``lookback_s`` before the label onset (but not before the
    previous event ended) to the event's end, minus the onset (s; negative = before the label).
    Returns (TTDs of the detected events, number missed)."""
    ttd: list[float] = []
    missed = 0
    previous_end = 0
    lookback = int(round(lookback_s * rate_hz))
    for start, end, cls in event_segments(labels):
        lo = max(previous_end, start - lookback)
        hits = np.flatnonzero(pred[lo:end] == cls)
        if hits.size:
            ttd.append((lo + int(hits[0]) - start) / rate_hz)
        else:
            missed += 1
        previous_end = end
    return ttd, missed


def time_to_detect_summary(pred: np.ndarray, labels: np.ndarray, runs: np.ndarray) -> dict[str, Any]:
    """:func:`time_to_detect` over every run of ``runs`` (the run of each window): events, detected,
    missed, and the mean and median TTD (s; None when nothing was detected)."""
    ttd: list[float] = []
    missed = 0
    for r in np.unique(runs):
        sel = runs == r
        t, m = time_to_detect(pred[sel], labels[sel])
        ttd += t
        missed += m
    return {"events": len(ttd) + missed, "detected": len(ttd), "missed": missed,
            "mean_s": float(np.mean(ttd)) if ttd else None, "median_s": float(np.median(ttd)) if ttd else None}


#: Seed of the in-family cars of the cross-car test (the recipe's training draws use another: RecipeConfig).
CROSS_CAR_FAMILY_SEED = 1616


def family_cars(count: int, seed: int) -> list[VehicleParams]:
    """``count`` cars drawn from :data:`~hil_sim.scenarios.vehicle_family.TRACTION_FAMILY` with ``seed``."""
    from hil_sim.scenarios.vehicle_family import TRACTION_FAMILY

    return TRACTION_FAMILY.draw_many(count, np.random.default_rng(seed))


def cross_car_set(in_family: int = 2) -> dict[str, tuple[VehicleParams, str]]:
    """The cross-car test's cars, name → (VehicleParams, role): the Formula-Student car (``nominal``, the
    original training car), ``in_family`` draws of the traction family on a seed no training uses
    (``in-family``), and the held-out cars outside it (``held-out``)."""
    from hil_sim.scenarios.vehicle_family import TRACTION_HELD_OUT_CARS

    cars = {FORMULA_STUDENT.name: (FORMULA_STUDENT, "nominal")}
    for i, car in enumerate(family_cars(in_family, CROSS_CAR_FAMILY_SEED)):
        car = dataclasses.replace(car, name=f"family_test_{i}")
        cars[car.name] = (car, "in-family")
    cars.update({name: (car, "held-out") for name, car in TRACTION_HELD_OUT_CARS.items()})
    return cars


def class_counts(labels: np.ndarray) -> dict[str, int]:
    return {c: int(np.sum(labels == i)) for i, c in enumerate(CLASSES)}


__all__ = ["CLASSES", "CROSS_CAR_FAMILY_SEED", "cross_car_set", "family_cars", "EVENT_CLASSES", "FEATURES", "HELD_OUT_GRID", "RATE_HZ", "TINY_GRID", "TRAINING_GRID",
           "TractionRun", "WINDOW", "class_counts", "event_segments", "run_windows", "simulate_runs",
           "time_to_detect", "windows"]
