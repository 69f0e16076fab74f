"""Recipe: seed 003's cascaded hybrid estimator (physical model → LSTM), simulated data to bundles.

``python -m export.recipes.hybrid_estimator --out models/hybrid_estimator.edgebundle``
(the vehicle task: sideslip + yaw rate) and
``python -m export.recipes.hybrid_estimator --task tyre_load --out models/hybrid_tyre_load.edgebundle``.

1. **Data** — the vehicle task drives the :data:`~hil_sim.plants.vehicle.VAN` plant and
   ``family_vehicles`` vehicles drawn from :data:`~hil_sim.scenarios.vehicle_family.TRAINING_FAMILY`
   through seed 003's Table 3 grid at 100 Hz: slaloms with 18 m (20–60 km/h) and 36 m (20–100 km/h)
   cone spacing and an ADAC-like double lane change (20–100 km/h; :mod:`hil_sim.scenarios.hybrid`),
   unstable runs dropped. The tyre-load task runs the quarter car (:mod:`hil_sim.scenarios.bumps`)
   over the seed's grid (5–11 km/h × 0–8 cm, three equal bumps). Sensor noise is added to the
   measured signals; the **physical models of** :mod:`edge.apps.hybrid_physics` — the device's own
   code, with the VAN's constants for every vehicle — then run causally over the noisy signals of
   each run, and their outputs join the sensor signals as the LSTM's inputs. Targets: for the
   vehicle, the physics' error (truth − physics), which the app adds back bounded
   (:func:`edge.apps.hybrid_estimator.blend_residual`); for the tyre load, the truth itself. 30 % of
   the *runs* are held out for model selection (seed: 70:30). ``--from-log LOG...`` (``--no-sim``: those
   alone) trains on recorded CAN logs too (:func:`logged_table`: the sensors and the truth of each
   log's mapping targets, the same physical models run over them); the held-out runs stay simulated.
2. **Model** — :func:`export.models.recurrent.hybrid_lstm`: two LSTM layers with dropout, FC → ReLU
   → FC, over a window of :attr:`RecipeConfig.window` samples. Window and width are far below the
   seed's optimised 137–184 steps and 83–124 units: the unrolled export form has one set of gate
   matmuls per step and layer, and onnx2tf's conversion time grows with that op count; 20 steps
   (0.2 s) × 2×32 units converts in about a minute.
3. **Export** — :func:`export.export_bundle` with the unrolled export form (FP32 ONNX, INT8 ONNX,
   FP32 and full-INT8 TFLite, parity gates through the device runtime, the training envelope). The
   physical constants and the correction bounds the device needs are in ``training.physics``.
4. **Metrics** — held-out runs never in the grid, simulated afresh with their own noise draw: the
   VAN's (seed 003's test, the ISO 3888-1 double lane change at 90 km/h, and a 36 m slalom at
   70 km/h, with and without noise; tyre load: the seed's test track, 6 km/h over 1 / 7 / 5 cm
   bumps) and, for the vehicle, the **cross-vehicle test**: the held-out vehicles outside the family
   and in-family test vehicles never trained on, each over
   :func:`~hil_sim.scenarios.hybrid.cross_vehicle_manoeuvres`. RMSE of a constant zero, of the
   physical model alone and of the hybrid (torch and every artifact; the physics alone on windows
   outside the envelope, as the app does), on the same samples (those with a full window). Units:
   rad, rad/s and kN (the seed states none). ``--cross-vehicle BUNDLE`` runs that test again on a
   built bundle.

Example::

    result = build(RecipeConfig(), "models/hybrid_estimator.edgebundle")
    print(results_table(result.manifest))
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from edge.apps.hybrid_estimator import LATERAL, RESIDUAL_NAMES, SPEED, blend_residual
from edge.apps.hybrid_gates import ConsistencyGate, InnovationGate
from edge.apps.hybrid_physics import (
    QuarterCarConstants,
    VehicleConstants,
    quarter_car_over_runs,
    vehicle_physics_over_runs,
)
from edge.errors import EdgeValueError
from export.recipes.shared import (
    RegressionRecipe,
    SimulatedConfig,
    SplitData,
    calibration_picks,
    config_from_record,
    int8_gates,
    train_regression,
)
from export.train import Trained
from hil_sim.scenarios.bumps import DEFAULT_BUMP_NOISE

RATE_HZ = 100.0

#: Vehicle task. Inputs per step: the physical models' outputs, then the sensor signals (CAN mapping
#: names). The gyro's yaw rate is *not* an input: the yaw-rate estimate is a virtual sensor.
VEHICLE_SENSORS = ("ax_mps2", "ay_mps2", "roll_rate_rads", "road_wheel_angle_rad", "vx_mps")
VEHICLE_FEATURES = ("sideslip_pm_rad", "yaw_rate_pm_rads", *VEHICLE_SENSORS)
VEHICLE_UNITS = ("rad", "rad/s", "m/s^2", "m/s^2", "rad/s", "rad", "m/s")
#: The network learns the physical models' error (truth − physics), which the app adds back, bounded
#: and weighted (:func:`edge.apps.hybrid_estimator.blend_residual`).
VEHICLE_OUTPUTS = RESIDUAL_NAMES
VEHICLE_TARGETS = ("residual_sideslip_rad", "residual_yaw_rate_rads")
VEHICLE_TRUTH = ("true_sideslip_rad", "true_yaw_rate_rads")
#: The observer's normalised innovation squared per step (:attr:`edge.apps.hybrid_physics.VehiclePhysics.nis`).
OBSERVER_NIS = "observer_nis"

#: Tyre-load task (front-left corner of the quarter car).
TYRE_SENSORS = ("body_accel_mps2", "suspension_deflection_m", "suspension_velocity_mps", "road_height_m", "speed_mps")
TYRE_FEATURES = ("tyre_load_pm_n", *TYRE_SENSORS)
TYRE_UNITS = ("N", "m/s^2", "m", "m/s", "m", "m/s")
TYRE_OUTPUTS = ("tyre_load_n",)
TYRE_TARGETS = ("true_tyre_load_n",)

#: Noise on the quarter car's measured signals: the HIL's (hil_sim.scenarios.bumps.DEFAULT_BUMP_NOISE).
TYRE_NOISE = DEFAULT_BUMP_NOISE

#: Seed 003's Table 11 (the seed gives no units; presumably rad, rad/s and a normalised or kN load).
SEED_FIGURES = {"sideslip": {"physics": 0.0004, "hybrid": 0.0023},
                "yaw_rate": {"physics": 0.0657, "hybrid": 0.0041, "physics_note": "after a static-offset correction"},
                "tyre_load": {"physics": 0.0389, "hybrid": 0.0174}}

@dataclasses.dataclass
class RecipeConfig(SimulatedConfig):
    """Everything that decides a bundle. ``task`` is ``"vehicle"`` or ``"tyre_load"``. The seeds and the
    recordings to train on too: :class:`~export.recipes.shared.SimulatedConfig`."""

    task: str = "vehicle"
    window: int = 20
    hidden: int = 32
    fc: int = 16
    dropout_p: float = 0.2
    epochs: int = 30
    batch_size: int = 128
    lr: float = 3e-3
    weight_decay: float = 1e-6       # the seed's L2 regularisation (≈ 1.3–1.8e-6)
    grad_clip: float = 2.0           # the seed's gradient threshold (≈ 1.7–4.4)
    train_stride: int = 1            # use every n-th window for training
    val_fraction: float = 0.3
    calibration_samples: int = 600
    calibration_extremes: bool = True  # add each feature's / target's extreme rows to the calibration set
    parity_samples: int = 300
    int8_rmse_rel: float = 0.15
    int8_max_abs_rel: float = 1.0
    grid: dict[str, Any] | None = None   # None: the seed's grid (hil_sim.scenarios.hybrid.TABLE3, bumps)
    family_vehicles: int = 4           # vehicle task: vehicles drawn from TRAINING_FAMILY, trained on with the VAN
    family_seed: int = 16              # their draw; the in-family test vehicles are drawn after them
    in_family_test_vehicles: int = 2   # drawn from the family, never trained on
    cross_vehicles: tuple[str, ...] | None = None     # held-out vehicles to test on (None: all HELD_OUT_VEHICLES)
    cross_manoeuvres: tuple[str, ...] | None = None   # of cross_vehicle_manoeuvres (None: all)
    residual_limit_factor: float = 1.5  # the app bounds each correction to this × the largest trained one
    version: str = "1.0.0"

    @classmethod
    def tiny(cls, task: str = "vehicle") -> "RecipeConfig":
        """For tests: two or three runs, a short window, a few epochs."""
        grid = ({"slalom18_kmh": (40,), "slalom36_kmh": (60,), "dlc_kmh": ()} if task == "vehicle"
                else {"speeds_kmh": (7.0, 11.0), "heights_m": (0.04, 0.08)})
        return cls(task=task, window=8, hidden=8, fc=8, epochs=2, calibration_samples=64, parity_samples=32,
                   grid=grid, train_stride=4, version="0.0.1-tiny", family_vehicles=1, in_family_test_vehicles=1,
                   cross_vehicles=("light_city_car",), cross_manoeuvres=("iso_dlc_90kmh", "j_turn_60kmh"))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> "RecipeConfig":
        """The config whose :meth:`to_dict` is ``record`` (a bundle's ``provenance.recipe.config``)."""
        return config_from_record(cls, record)


def task_layout(task: str) -> dict[str, Any]:
    if task == "vehicle":
        return {"features": VEHICLE_FEATURES, "units": VEHICLE_UNITS, "outputs": VEHICLE_OUTPUTS,
                "targets": VEHICLE_TARGETS, "output_units": ("rad", "rad/s"), "physics_columns": (0, 1), "residual": True,
                "short": ("sideslip", "yaw_rate"), "report_scale": (1.0, 1.0), "report_units": ("rad", "rad/s")}
    if task == "tyre_load":
        return {"features": TYRE_FEATURES, "units": TYRE_UNITS, "outputs": TYRE_OUTPUTS, "targets": TYRE_TARGETS,
                "output_units": ("N",), "physics_columns": (0,), "residual": False, "short": ("tyre_load",), "report_scale": (1e-3,),
                "report_units": ("kN",)}
    raise EdgeValueError(f"task must be 'vehicle' or 'tyre_load', got {task!r}")


def vehicle_constants(params: Any = None) -> VehicleConstants:
    """What the device's single-track / yaw-moment models are told about a hil_sim vehicle: its
    masses and geometry, its axles' linear cornering stiffness at static load (μ = 1) and the
    lateral IMU's steady-turn gain 1 + g·(roll gradient)."""
    from hil_sim.plants.vehicle import GRAVITY_MPS2, VAN

    p = params if params is not None else VAN
    cf, cr = p.cornering_stiffness_n_per_rad()
    return VehicleConstants(mass_kg=p.mass_kg, yaw_inertia_kgm2=p.yaw_inertia_kgm2, cg_to_front_m=p.cg_to_front_m,
                            cg_to_rear_m=p.cg_to_rear_m, cornering_front_n_per_rad=float(cf),
                            cornering_rear_n_per_rad=float(cr),
                            ay_sensor_gain=1.0 + GRAVITY_MPS2 * p.roll_gradient_rad_per_mps2())


def quarter_car_constants(params: Any = None) -> QuarterCarConstants:
    from hil_sim.plants.quarter_car import QuarterCarParams

    p = params if params is not None else QuarterCarParams()
    return QuarterCarConstants(p.sprung_mass_kg, p.unsprung_mass_kg, p.spring_n_per_m, p.damper_n_s_per_m, p.tyre_n_per_m)


# --------------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------------


def vehicle_table(manoeuvres: Sequence[Any], noise_seed: int, stable_only: bool = True,
                  noise: bool = True) -> dict[str, np.ndarray]:
    """Simulate at 100 Hz (sensor noise on the inputs), run the device's physical models over each
    run, return the columns the model needs plus ``run``/``t_s`` and the observer's NIS per step
    (:data:`OBSERVER_NIS`, for the app's innovation gate)."""
    from hil_sim.scenarios.dataset import concatenate, run_manoeuvre

    parts = [run_manoeuvre(m, RATE_HZ, noise="default" if noise else None, seed=noise_seed + 100 * i)
             for i, m in enumerate(manoeuvres)]
    data = concatenate(parts)
    if stable_only:
        keep = data["run_stable"].astype(bool)
        data = {k: v[keep] for k, v in data.items()}
    data[OBSERVER_NIS] = np.empty(len(data["run"]))
    beta, yaw = vehicle_physics_over_runs(vehicle_constants(), 1 / RATE_HZ, data["run"], data["road_wheel_angle_rad"],
                                          data["vx_mps"], data["ay_mps2"], nis=data[OBSERVER_NIS])
    data["sideslip_pm_rad"], data["yaw_rate_pm_rads"] = beta, yaw
    for target, truth, pm in zip(VEHICLE_TARGETS, VEHICLE_TRUTH, (beta, yaw), strict=True):
        data[target] = data[truth] - pm
    return data


def training_vehicles(cfg: RecipeConfig) -> list[Any]:
    """The VAN and ``family_vehicles`` draws of :data:`~hil_sim.scenarios.vehicle_family.TRAINING_FAMILY`."""
    from hil_sim.plants.vehicle import VAN
    from hil_sim.scenarios.vehicle_family import TRAINING_FAMILY

    return [VAN, *TRAINING_FAMILY.draw_many(cfg.family_vehicles, np.random.default_rng(cfg.family_seed))]


def test_vehicles(cfg: RecipeConfig) -> dict[str, dict[str, Any]]:
    """``{"held_out": {name: VehicleParams}, "in_family": {...}}``: the named vehicles outside the
    family, and ``in_family_test_vehicles`` draws that follow the training draws in the same stream
    (so never one of them)."""
    from hil_sim.scenarios.vehicle_family import HELD_OUT_VEHICLES, TRAINING_FAMILY

    names = cfg.cross_vehicles if cfg.cross_vehicles is not None else tuple(HELD_OUT_VEHICLES)
    unknown = sorted(set(names) - set(HELD_OUT_VEHICLES))
    if unknown:
        raise EdgeValueError(f"cross_vehicles {unknown} are not held-out vehicles; expected some of {sorted(HELD_OUT_VEHICLES)}")
    rng = np.random.default_rng(cfg.family_seed)
    drawn = TRAINING_FAMILY.draw_many(cfg.family_vehicles + cfg.in_family_test_vehicles, rng)[cfg.family_vehicles:]
    return {"held_out": {n: HELD_OUT_VEHICLES[n] for n in names},
            "in_family": {f"family_test_{i}": v for i, v in enumerate(drawn)}}


def cross_vehicle_tables(cfg: RecipeConfig) -> dict[str, dict[str, np.ndarray]]:
    """``"group/vehicle/manoeuvre"`` -> the noisy table of each cross-vehicle test run (own noise draws)."""
    from hil_sim.scenarios.hybrid import cross_vehicle_manoeuvres

    out = {}
    for g, (group, vehicles) in enumerate(test_vehicles(cfg).items()):
        for i, (name, vehicle) in enumerate(vehicles.items()):
            table = cross_vehicle_manoeuvres(vehicle)
            wanted = cfg.cross_manoeuvres if cfg.cross_manoeuvres is not None else tuple(table)
            for j, m in enumerate(wanted):
                seed = cfg.eval_noise_seed + 10_000 * (g + 1) + 1000 * i + 10 * j
                out[f"{group}/{name}/{m}"] = vehicle_table([table[m]], seed, stable_only=False)
    return out


def tyre_table(speeds_kmh: Sequence[float], heights_m: Sequence[Sequence[float]], noise_seed: int,
               noise: bool = True) -> dict[str, np.ndarray]:
    from hil_sim.scenarios.bumps import run_bump_track

    data = run_bump_track(speeds_kmh, heights_m, rate_hz=RATE_HZ)
    data["speed_mps"] = data["cond_speed_kmh"] / 3.6
    rng = np.random.default_rng(noise_seed)
    if noise:
        for name, std in TYRE_NOISE.items():
            data[name] = data[name] + rng.normal(0.0, std, size=data[name].shape)
    data["tyre_load_pm_n"] = quarter_car_over_runs(quarter_car_constants(), 1 / RATE_HZ, data["run"], data["road_height_m"])
    return data


def windows(data: Mapping[str, np.ndarray], features: Sequence[str], targets: Sequence[str], window: int,
            stride: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x (N, window, F), y (N, T), row index of each window's last sample): every window of
    ``window`` consecutive samples inside one run, ending at rows ``window − 1``, ``window − 1 + stride``…"""
    x_all = np.stack([np.asarray(data[f], dtype=np.float64) for f in features], axis=1)
    y_all = np.stack([np.asarray(data[t], dtype=np.float64) for t in targets], axis=1)
    run = np.asarray(data["run"])
    starts = np.flatnonzero(np.r_[True, run[1:] != run[:-1]])
    ends = np.r_[starts[1:], len(run)]
    last = np.concatenate([np.arange(s + window - 1, e, stride) for s, e in zip(starts, ends, strict=True) if e - s >= window])
    idx = last[:, None] - np.arange(window - 1, -1, -1)[None, :]
    return x_all[idx], y_all[last], last


class Datasets(SplitData):
    """Windows (N, window, F) in the task's feature order (physical units), targets (N, T);
    ``evaluation``: held-out run name -> x, y, x_clean, y_clean (windows)."""


def van_test_tables(cfg: RecipeConfig) -> dict[str, tuple[dict[str, np.ndarray], dict[str, np.ndarray]]]:
    """The VAN's held-out runs (seed 003's test): name -> (noisy table, noise-free table)."""
    from hil_sim.scenarios.hybrid import test_manoeuvres

    return {name: (vehicle_table([m], cfg.eval_noise_seed + 1000 * i, stable_only=False),
                   vehicle_table([m], 0, stable_only=False, noise=False))
            for i, (name, m) in enumerate(test_manoeuvres().items())}


def evaluation_entry(layout: Mapping[str, Any], window: int, noisy: Mapping[str, np.ndarray],
                     clean: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """One evaluation set's windows (``x``, ``y``, ``t_s``; ``x_clean``, ``y_clean`` of a noise-free
    table) and, for the vehicle task, the app's innovation-gate weights at each window's last row
    (``innovation``, ``innovation_clean``)."""
    x, y, last = windows(noisy, layout["features"], layout["targets"], window)
    entry = {"x": x, "y": y, "t_s": noisy["t_s"][last]}
    if layout["residual"]:
        entry["innovation"] = innovation_weights(innovation_means(noisy)[last])
    if clean is not None:
        entry["x_clean"], entry["y_clean"], last_clean = windows(clean, layout["features"], layout["targets"], window)
        if layout["residual"]:
            entry["innovation_clean"] = innovation_weights(innovation_means(clean)[last_clean])
    return entry


def _simulated_vehicle(cfg: RecipeConfig) -> tuple[dict[str, np.ndarray] | None, dict[str, Any], str, dict]:
    """The vehicle task's simulated training table (None without ``cfg.simulate``), its held-out runs
    (always simulated: name -> (noisy, noise-free or None)), the source's description and the family."""
    from hil_sim.scenarios.hybrid import training_manoeuvres
    from hil_sim.scenarios.vehicle_family import TRAINING_FAMILY

    vehicles = training_vehicles(cfg)
    data = (vehicle_table([m for v in vehicles for m in training_manoeuvres(cfg.grid, v)], cfg.noise_seed)
            if cfg.simulate else None)
    evals = van_test_tables(cfg)
    evals.update({k: (v, None) for k, v in cross_vehicle_tables(cfg).items()})
    source = (f"seed 003 Table 3 (slaloms 18/36 m, ADAC-like DLC) on hil_sim.plants.vehicle.VAN and "
              f"{cfg.family_vehicles} vehicles drawn from hil_sim.scenarios.vehicle_family.TRAINING_FAMILY "
              f"(seed {cfg.family_seed}), physics with the VAN's constants, 100 Hz")
    family = {"vehicles": [v.name for v in vehicles] if cfg.simulate else [], "envelope": TRAINING_FAMILY.ranges()}
    return data, evals, source, family


def _simulated_tyre(cfg: RecipeConfig) -> tuple[dict[str, np.ndarray] | None, dict[str, Any], str, None]:
    """The tyre-load task's simulated training table (None without ``cfg.simulate``), its held-out test
    track (always simulated) and the source's description."""
    from hil_sim.scenarios.bumps import seed_003_training_grid

    if cfg.grid is None:
        speeds, heights = seed_003_training_grid()
    else:
        speeds, heights = [], []
        for v in cfg.grid["speeds_kmh"]:
            for h in cfg.grid["heights_m"]:
                speeds.append(float(v))
                heights.append((h, h, h))
    data = tyre_table(speeds, heights, cfg.noise_seed) if cfg.simulate else None
    test = ([6.0], [(0.01, 0.07, 0.05)])
    evals = {"bumps_6kmh_1_7_5cm": (tyre_table(*test, cfg.eval_noise_seed), tyre_table(*test, 0, noise=False))}
    return data, evals, "seed 003 speed-bump grid on hil_sim.plants.quarter_car (5-11 km/h x 0-8 cm), 100 Hz", None


def logged_table(paths: Sequence[str], task: str, segment_s: float = 5.0) -> dict[str, np.ndarray]:
    """The recorded logs' rows as :func:`vehicle_table` / :func:`tyre_table` give the simulated ones.

    The sensor features and the truth come through each log's mapping (:func:`export.from_log.log_signals`,
    the device's CanSource): the sensors as the app holds them (float32), the truth from the mapping's
    ``targets``, which a user must record beside the sensors: for the vehicle task ``true_sideslip_rad``
    (an optical sideslip sensor) and ``true_yaw_rate_rads`` (a reference gyro or INS), for the tyre-load
    task ``true_tyre_load_n`` (a wheel-force transducer), in any unit the mapping converts. The physical
    models (:mod:`edge.apps.hybrid_physics`, the app's code, the VAN's constants as for the simulated
    runs) run over each gap-free stretch, re-initialised after every gap as the app re-initialises
    them; windows and the validation split go by the log's ``run`` (pieces of a stretch, ``segment_s`` long)."""
    from export.from_log import log_signals

    sensors, truth = (VEHICLE_SENSORS, VEHICLE_TRUTH) if task == "vehicle" else (TYRE_SENSORS, TYRE_TARGETS)
    logged = log_signals(paths, sensors + truth, rate_hz=RATE_HZ, segment_s=segment_s)
    data = {n: logged[n].astype(np.float32).astype(np.float64) for n in sensors}
    data.update({n: logged[n] for n in (*truth, "run", "stretch", "t_s")})
    if task == "vehicle":
        beta, yaw = vehicle_physics_over_runs(vehicle_constants(), 1 / RATE_HZ, data["stretch"],
                                              data["road_wheel_angle_rad"], data["vx_mps"], data["ay_mps2"])
        data["sideslip_pm_rad"], data["yaw_rate_pm_rads"] = beta, yaw
        for target, true, pm in zip(VEHICLE_TARGETS, VEHICLE_TRUTH, (beta, yaw), strict=True):
            data[target] = data[true] - pm
    else:
        data["tyre_load_pm_n"] = quarter_car_over_runs(quarter_car_constants(), 1 / RATE_HZ, data["stretch"],
                                                       data["road_height_m"])
    return data


def training_table(cfg: RecipeConfig) -> tuple[dict[str, np.ndarray], dict[str, Any], str, dict | None, int]:
    """(the training rows of the simulated runs (``cfg.simulate``) then of the recorded logs
    (``cfg.from_log``, each log run numbered after the simulated ones), the held-out runs, the source's
    description, the vehicle family, how many rows came from the logs)."""
    cfg.check_training_source()
    layout = task_layout(cfg.task)
    simulated, evals, source, family = (_simulated_vehicle if cfg.task == "vehicle" else _simulated_tyre)(cfg)
    columns = (*layout["features"], *layout["targets"], "run", "t_s")
    parts = [{k: np.asarray(simulated[k]) for k in columns}] if simulated is not None else []
    sources = [source] if simulated is not None else []
    logged_rows = 0
    if cfg.from_log:
        logged = logged_table(cfg.from_log, cfg.task, cfg.log_segment_s)
        logged["run"] = logged["run"] + (int(parts[0]["run"].max()) + 1 if parts else 0)
        logged_rows = len(logged["run"])
        parts.append({k: logged[k] for k in columns})
        sources += cfg.logged_source(VEHICLE_TRUTH if cfg.task == "vehicle" else TYRE_TARGETS)
    data = {k: np.concatenate([p[k] for p in parts]) for k in columns}
    return data, evals, "; ".join(sources), family, logged_rows


def build_datasets(cfg: RecipeConfig, progress: Callable[[str], None] = lambda _m: None) -> Datasets:
    layout = task_layout(cfg.task)
    t0 = time.perf_counter()
    data, evals, source, family, logged_rows = training_table(cfg)
    runs = np.unique(data["run"])
    rng = np.random.default_rng(cfg.split_seed)
    n_val = max(1, int(round(cfg.val_fraction * len(runs))))
    if n_val >= len(runs):
        raise EdgeValueError(f"{len(runs)} runs cannot hold {n_val} out for validation; the grid is too small")
    val_runs = np.sort(rng.choice(runs, n_val, replace=False))
    x, y, last = windows(data, layout["features"], layout["targets"], cfg.window)
    val = np.isin(data["run"][last], val_runs)
    train_rows = np.flatnonzero(~val)[::cfg.train_stride]
    evaluation = {}
    for name, (noisy, clean) in evals.items():
        evaluation[name] = evaluation_entry(layout, cfg.window, noisy, clean)
        progress(f"[data] held out {name}: {len(evaluation[name]['y'])} windows")
    digest = hashlib.sha256()
    for a in (x, y):
        digest.update(np.ascontiguousarray(a).tobytes())
    info = {"source": source, "rate_hz": RATE_HZ, "runs": int(len(runs)), "samples": int(len(data["run"])),
            "recorded_samples": logged_rows,
            "windows": int(len(x)), "window": cfg.window, "validation_runs": [int(r) for r in val_runs],
            "train_windows": int(len(train_rows)), "validation_windows": int(val.sum()),
            "features": list(layout["features"]), "targets": list(layout["targets"]),
            "noise_std": "hil_sim.scenarios.dataset.DEFAULT_SENSOR_NOISE" if cfg.task == "vehicle" else TYRE_NOISE,
            "sha256_inputs_targets": digest.hexdigest(), "simulation_seconds": round(time.perf_counter() - t0, 1)}
    if family is not None:
        info["family"] = family
    progress(f"[data] {len(runs)} runs, {len(x)} windows of {cfg.window} ({time.perf_counter() - t0:.0f} s)")
    return Datasets(x[train_rows], y[train_rows], x[val], y[val], evaluation, info)


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------


def train(cfg: RecipeConfig, data: Datasets, progress: Callable[[str], None] = lambda _m: None) -> Trained:
    """Adam on normalised windows, MSE, gradient clipping, cosine LR (:func:`export.train.fit`); the
    best validation epoch is kept."""
    from export.models.recurrent import hybrid_lstm

    def make_module():
        return hybrid_lstm(n_features=data.x_train.shape[2], window=cfg.window, hidden=cfg.hidden, fc=cfg.fc,
                           n_outputs=data.y_train.shape[1], dropout_p=cfg.dropout_p)

    return train_regression(make_module, data, threads=cfg.threads, torch_seed=cfg.torch_seed, norm="standard",
                            history_digits=7, progress=progress, loss="mse", epochs=cfg.epochs, lr=cfg.lr,
                            batch_size=cfg.batch_size, weight_decay=cfg.weight_decay, cosine=True,
                            clip_grad_norm=cfg.grad_clip, progress_every=5)


def torch_predict(trained: Trained, x: np.ndarray) -> np.ndarray:
    """The trained module in physical units (rad, rad/s or N)."""
    return trained.predict(x)


def run_runtime_model(model: Any, x: np.ndarray) -> np.ndarray:
    """An ``edge.runtime`` model over windows one call at a time (the device's way)."""
    out = np.empty((len(x), np.asarray(model(x[:1].astype(np.float32))).shape[-1]), np.float64)
    for i in range(len(x)):
        out[i] = np.asarray(model(x[i:i + 1].astype(np.float32)))[0]
    return out


# --------------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------------


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2)))


def residual_limits(cfg: RecipeConfig, y_train: np.ndarray) -> list[float]:
    """Per output, the largest correction the app may add: ``residual_limit_factor`` × max |target|."""
    return [float(cfg.residual_limit_factor * np.max(np.abs(y_train[:, j]))) for j in range(y_train.shape[1])]


#: Suffix of the gated hybrid's entries in the metrics: both gates of :mod:`edge.apps.hybrid_gates`, as the app
#: weighs; and of the consistency gate alone (the app before the innovation gate), beside it.
GATED = "+gate"
CONSISTENCY_ONLY = "+consistency"


def gate_weights(x: np.ndarray, physics: np.ndarray, corrected: np.ndarray, inside: np.ndarray | None) -> np.ndarray:
    """(N, 2) confidence weights of the app's :class:`~edge.apps.hybrid_estimator.ConsistencyGate`
    over one run's consecutive windows, stepped as the app steps it: on each window's last row
    (float32, as the app's window holds it), reset on every window outside the envelope."""
    ay, vx = VEHICLE_FEATURES.index(LATERAL), VEHICLE_FEATURES.index(SPEED)
    last = np.asarray(x[:, -1, :], dtype=np.float32)
    gate = ConsistencyGate(1 / RATE_HZ)
    w = np.zeros_like(physics)
    for i in range(len(x)):
        if inside is not None and not inside[i]:
            gate.reset()
            continue
        w[i] = gate.step(float(physics[i, 0]), float(physics[i, 1]), float(corrected[i, 0]), float(corrected[i, 1]),
                         float(last[i, ay]), float(last[i, vx]))
    return w


def innovation_means(table: Mapping[str, np.ndarray], time_constant_s: float | None = None) -> np.ndarray:
    """(N,) the app's :class:`~edge.apps.hybrid_gates.InnovationGate` average of the observer's NIS over
    every row of ``table`` (:data:`OBSERVER_NIS`), updated on every row as the app updates it on every
    cycle the physics steps, restarted at each run's first row (the app's physics restarts there)."""
    gate = InnovationGate(1 / RATE_HZ) if time_constant_s is None else InnovationGate(1 / RATE_HZ, time_constant_s)
    run, nis = np.asarray(table["run"]), np.asarray(table[OBSERVER_NIS], np.float64)
    out = np.empty(len(nis))
    for i in range(len(nis)):
        if i == 0 or run[i] != run[i - 1]:
            gate.reset()
        gate.update(float(nis[i]))
        out[i] = gate.nis_mean
    return out


def innovation_weights(nis_mean: np.ndarray, gate: Any = None) -> np.ndarray:
    """(N, 2) the innovation gate's (w_β, w_r) for averaged NIS values (default: the app's gate)."""
    gate = gate if gate is not None else InnovationGate(1 / RATE_HZ)
    return np.array([gate.weights_at(float(m)) for m in nis_mean], dtype=np.float64).reshape(-1, 2)


def compare(task: str, x: np.ndarray, y: np.ndarray, hybrid: Mapping[str, np.ndarray],
            limits: Sequence[float] | None = None, inside: np.ndarray | None = None, gate: bool = True,
            innovation: np.ndarray | None = None) -> dict[str, Any]:
    """Per output: RMSE of the physical model (its value at each window's last step), of a constant
    zero and of each hybrid prediction, in the report units; the yaw rate's physics also
    offset-corrected, as the seed did. Vehicle task: ``y`` and the predictions are corrections, the
    estimate is :func:`~edge.apps.hybrid_estimator.blend_residual` of them (the app's own code),
    with weight 0 — the physics alone, as the app falls back — on windows outside the training
    envelope (``inside`` False; their share is ``out_of_envelope``); and each prediction again as
    ``name + GATED``, weighted by the app's confidence gates: the smaller of the consistency gate's
    weight (:func:`gate_weights`; ``x`` must then be one run's consecutive windows, as every
    evaluation set is; ``gate=False`` for windows of many runs) and the innovation gate's
    (``innovation``: (N, 2) :func:`innovation_weights` at each window's last row; None: not applied)."""
    layout = task_layout(task)
    cols = list(layout["physics_columns"])
    physics = x[:, -1, cols].astype(np.float64)
    truth = physics + y if layout["residual"] else y
    weight = 1.0 if inside is None else np.asarray(inside, np.float64)[:, None]
    estimates = {name: blend_residual(physics, pred, limits, weight) if layout["residual"] else pred
                 for name, pred in hybrid.items()}
    if layout["residual"] and gate:
        for name, pred in hybrid.items():
            w = gate_weights(x, physics, blend_residual(physics, pred, limits), inside)
            if innovation is not None:
                estimates[name + CONSISTENCY_ONLY] = blend_residual(physics, pred, limits, w * weight)
                w = np.minimum(w, innovation)
            estimates[name + GATED] = blend_residual(physics, pred, limits, w * weight)
    out: dict[str, Any] = {}
    for j, short in enumerate(layout["short"]):
        scale = layout["report_scale"][j]
        entry: dict[str, Any] = {"units": layout["report_units"][j], "physics": rmse(physics[:, j], truth[:, j]) * scale,
                                 "zero": rmse(truth[:, j], 0.0) * scale}
        if short == "yaw_rate":
            err = physics[:, j] - truth[:, j]
            entry["physics_offset_corrected"] = rmse(err - err.mean(), 0.0) * scale
        for name, est in estimates.items():
            entry[name] = rmse(est[:, j], truth[:, j]) * scale
        entry["truth_std"] = float(np.std(truth[:, j]) * scale)
        if inside is not None:
            entry["out_of_envelope"] = round(float(1.0 - np.mean(inside)), 4)
        out[short] = entry
    return out


def inside_envelope(envelope: Any, x: np.ndarray) -> np.ndarray | None:
    """Per window, whether it is inside ``envelope`` (:mod:`edge.runtime.envelope`; None: no envelope)."""
    if envelope is None:
        return None
    return np.array([envelope.inside(x[i:i + 1]) for i in range(len(x))], dtype=bool)


def evaluate_models(cfg: RecipeConfig, evaluation: Mapping[str, Any], predictors: Mapping[str, Callable],
                    limits: Sequence[float] | None, envelope: Any = None) -> dict[str, Any]:
    """``predictors`` (name -> windows -> predictions) over every evaluation set: ``runs`` (the VAN's
    held-out runs, noisy and noise-free) and ``cross_vehicle[group][vehicle][manoeuvre]`` (noisy).
    Vehicle task: windows outside ``envelope`` get the physics alone (the app's fallback)."""
    runs: dict[str, Any] = {}
    cross: dict[str, Any] = {}
    envelope = envelope if task_layout(cfg.task)["residual"] else None
    for name, e in evaluation.items():
        noisy = compare(cfg.task, e["x"], e["y"], {k: f(e["x"]) for k, f in predictors.items()}, limits,
                        inside_envelope(envelope, e["x"]), innovation=e.get("innovation"))
        if "/" in name:
            group, vehicle, manoeuvre = name.split("/")
            cross.setdefault(group, {}).setdefault(vehicle, {})[manoeuvre] = noisy
            continue
        entry = {"windows": int(len(e["y"])), "with_sensor_noise": noisy}
        if "x_clean" in e:
            entry["noise_free"] = compare(cfg.task, e["x_clean"], e["y_clean"],
                                          {k: f(e["x_clean"]) for k, f in predictors.items()}, limits,
                                          inside_envelope(envelope, e["x_clean"]), innovation=e.get("innovation_clean"))
        runs[name] = entry
    return {"runs": runs, "cross_vehicle": cross} if cross else {"runs": runs}


def make_evaluator(cfg: RecipeConfig, trained: Trained, data: Datasets) -> Callable[[Mapping[str, Any]], dict[str, Any]]:
    limits = residual_limits(cfg, data.y_train) if task_layout(cfg.task)["residual"] else None

    def evaluate(models: Mapping[str, Any]) -> dict[str, Any]:
        from edge.runtime.envelope import envelope_of

        envelope = next((e for e in map(envelope_of, models.values()) if e is not None), None)
        predictors = {"torch_fp32": lambda x: torch_predict(trained, x)}
        predictors.update({file: (lambda x, m=model: run_runtime_model(m, x)) for file, model in models.items()})
        return {
            "metrics": "RMSE against the plant's truth on held-out runs and vehicles: constant zero, physical model "
                       "alone and cascaded hybrid (physics + bounded correction), same samples (each window's last step)",
            **evaluate_models(cfg, data.evaluation, predictors, limits, envelope),
            "validation_runs": compare(cfg.task, data.x_val, data.y_val, {"torch_fp32": torch_predict(trained, data.x_val)},
                                       limits, gate=False),
            "seed_figures": SEED_FIGURES,
        }

    return evaluate


# --------------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------------


def physics_record(cfg: RecipeConfig, data: Datasets) -> dict[str, Any]:
    if cfg.task == "vehicle":
        return {"vehicle": vehicle_constants().to_dict(), "dt_s": 1 / RATE_HZ,
                "models": "edge.apps.hybrid_physics.VehiclePhysics (single-track Kalman observer on a_y)",
                "residual_limits": dict(zip(VEHICLE_OUTPUTS, residual_limits(cfg, data.y_train), strict=True))}
    return {"quarter_car": quarter_car_constants().to_dict(), "dt_s": 1 / RATE_HZ,
            "models": "edge.apps.hybrid_physics.QuarterCarLoadModel"}


def spec_dict(cfg: RecipeConfig, trained: Trained, data: Datasets) -> dict[str, Any]:
    layout = task_layout(cfg.task)
    name = "hybrid_estimator" if cfg.task == "vehicle" else "hybrid_tyre_load"
    what = "sideslip + yaw rate of the van" if cfg.task == "vehicle" else "front-left tyre load of a quarter car"
    return {
        "model": {"name": name, "version": cfg.version, "task": "regression",
                  "description": f"cascaded hybrid estimator (seed 003), {what}: physical model -> LSTM "
                                 f"2x{cfg.hidden} + dropout + FC {cfg.fc} + ReLU + FC, {cfg.window} steps at 100 Hz"},
        "rate_hz": RATE_HZ,
        "inputs": [{"name": "window", "shape": [1, cfg.window, len(layout["features"])], "layout": "NTC",
                    "feature_names": list(layout["features"]), "units": list(layout["units"]),
                    "normalisation": trained.norm_x}],
        "outputs": [{"name": "estimate", "shape": [1, len(layout["outputs"])], "feature_names": list(layout["outputs"]),
                     "units": list(layout["output_units"]), "normalisation": trained.norm_y}],
        "training": {
            "recipe": "export.recipes.hybrid_estimator",
            "physics": physics_record(cfg, data),
            "dataset": data.info,
            "optimiser": {"name": "Adam", "lr": cfg.lr, "schedule": "cosine", "batch_size": cfg.batch_size,
                          "epochs": cfg.epochs, "weight_decay": cfg.weight_decay, "grad_clip": cfg.grad_clip,
                          "loss": "MSE on normalised outputs", "selected_epoch": trained.best_epoch + 1},
            "history": trained.history,
            "seconds": round(trained.seconds, 1),
        },
    }


def export_sets(cfg: RecipeConfig, data: Datasets) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(calibration, parity) windows of the export, one random stream (seed ``split_seed + 1``):
    random training windows plus, with ``calibration_extremes``, those holding the extremes of each
    feature at the window's last step and of each target; then parity windows drawn from the
    validation runs (never calibrated on)."""
    rng = np.random.default_rng(cfg.split_seed + 1)
    extremes = (data.x_train[:, -1, :], data.y_train) if cfg.calibration_extremes else ()
    calib = data.x_train[calibration_picks(rng, len(data.x_train), cfg.calibration_samples, extremes)]
    parity = data.x_val[np.sort(rng.choice(len(data.x_val), min(cfg.parity_samples, len(data.x_val)), replace=False))]
    return {"window": calib.astype(np.float32)}, {"window": parity.astype(np.float32)}


#: The recipe's steps (:class:`~export.recipes.shared.RegressionRecipe`).
RECIPE = RegressionRecipe(
    "export.recipes.hybrid_estimator", RecipeConfig, "hybrid.safetensors", "window", build_datasets, train, export_sets,
    spec_dict, make_evaluator, SimulatedConfig.seeds, digest_key="sha256_inputs_targets", gates=int8_gates,
    command_words=lambda cfg: ("--task", cfg.task))


build, requantize = RECIPE.build, RECIPE.requantize   # data → bundle, and --requantize (RegressionRecipe's)


def results_table(manifest: Mapping[str, Any]) -> str:
    """Markdown: physics-only vs hybrid RMSE per held-out run and output, FP32 and INT8, and the seed's."""
    ev = manifest["training"]["evaluation"]
    rows = ["| held-out run | inputs | quantity | physics | hybrid FP32 (ONNX) | hybrid INT8 (TFLite) | truth std |",
            "|---|---|---|---:|---:|---:|---:|"]
    for name, r in ev["runs"].items():
        for inputs, key in (("noisy", "with_sensor_noise"), ("noise-free", "noise_free")):
            for q, m in r[key].items():
                fp32 = m.get("model.onnx", m.get("torch_fp32"))
                int8 = m.get("model_int8.tflite")
                phys = f"{m['physics']:.4f}"
                if "physics_offset_corrected" in m:
                    phys += f" ({m['physics_offset_corrected']:.4f} offset-corr.)"
                rows.append(f"| {name} | {inputs} | {q} [{m['units']}] | {phys} | {fp32:.4f} | "
                            f"{'-' if int8 is None else f'{int8:.4f}'} | {m['truth_std']:.4f} |")
    for q, s in SEED_FIGURES.items():
        if any(q in r["with_sensor_noise"] for r in ev["runs"].values()):
            rows.append(f"| seed 003 Table 11 | CarMaker | {q} | {s['physics']} | {s['hybrid']} | | |")
    if "cross_vehicle" in ev:
        rows += ["", cross_vehicle_table(ev["cross_vehicle"])]
    return "\n".join(rows)


def cross_vehicle_table(cross: Mapping[str, Any], fp32: str = "model.onnx", int8: str = "model_int8.tflite") -> str:
    """Markdown, one row per vehicle, manoeuvre and quantity: zero, physics, the hybrid FP32 and INT8
    ungated, with the consistency gate alone (:data:`CONSISTENCY_ONLY`, "-" in metrics from before it)
    and with both gates (:data:`GATED`, the app), and whether each INT8 one is at or below the physics
    alone; then the count of rows where it is not."""
    rows = ["| group | vehicle | manoeuvre | quantity | zero | physics | hybrid FP32 | hybrid INT8 | consistency FP32 "
            "| consistency INT8 | gated FP32 | gated INT8 | INT8 ≤ physics | consistency INT8 ≤ physics "
            "| gated INT8 ≤ physics | outside envelope |",
            "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|:--:|:--:|:--:|---:|"]
    worse = {"": 0, CONSISTENCY_ONLY: 0, GATED: 0}
    total = 0

    def cell(v: Any) -> str:
        return "-" if v is None else f"{v:.4f}"

    for group, vehicles in cross.items():
        for vehicle, manoeuvres in vehicles.items():
            for manoeuvre, per in manoeuvres.items():
                for q, m in per.items():
                    total += 1
                    oks = {}
                    for suffix in worse:
                        i = m.get(int8 + suffix)
                        oks[suffix] = i is not None and i <= m["physics"]
                        worse[suffix] += not oks[suffix]
                    flags = " | ".join("yes" if oks[s] else "**no**" for s in worse)
                    rows.append(f"| {group} | {vehicle} | {manoeuvre} | {q} [{m['units']}] | {m['zero']:.4f} | "
                                f"{m['physics']:.4f} | {cell(m.get(fp32, m.get('torch_fp32')))} | {cell(m.get(int8))} | "
                                f"{cell(m.get(fp32 + CONSISTENCY_ONLY))} | {cell(m.get(int8 + CONSISTENCY_ONLY))} | "
                                f"{cell(m.get(fp32 + GATED))} | {cell(m.get(int8 + GATED))} | {flags} | "
                                f"{m.get('out_of_envelope', 0.0):.0%} |")
    rows.append(f"\nINT8 hybrid above its physics alone on {worse['']} of {total} rows; with the consistency gate "
                f"alone, on {worse[CONSISTENCY_ONLY]}; gated (both gates, the app), on {worse[GATED]}.")
    return "\n".join(rows)


def van_test_table(runs: Mapping[str, Any], fp32: str = "model.onnx", int8: str = "model_int8.tflite") -> str:
    """Markdown, one row per VAN held-out run, inputs and quantity: physics, then FP32 and INT8 each
    ungated, with the consistency gate alone and with both gates (the app)."""
    rows = ["| held-out run | inputs | quantity | physics | FP32 | FP32 consistency | FP32 gated | INT8 | "
            "INT8 consistency | INT8 gated | truth std |", "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in runs.items():
        for inputs, key in (("noisy", "with_sensor_noise"), ("noise-free", "noise_free")):
            for q, m in r.get(key, {}).items():
                cells = " | ".join("-" if m.get(a + s) is None else f"{m[a + s]:.4f}"
                                   for a in (fp32, int8) for s in ("", CONSISTENCY_ONLY, GATED))
                rows.append(f"| {name} | {inputs} | {q} [{m['units']}] | {m['physics']:.4f} | {cells} | {m['truth_std']:.4f} |")
    return "\n".join(rows)


def cross_vehicle(bundle: str | Path, progress: Callable[[str], None] = lambda _m: None,
                  van_only: bool = False) -> dict[str, Any]:
    """Re-run the cross-vehicle test on an existing bundle: its recorded config's test vehicles and
    manoeuvres simulated afresh (same seeds), its FP32 ONNX and INT8 TFLite artifacts through
    ``edge.runtime``, its manifest's residual limits, the app's gates as they are now; returns
    ``evaluate_models``' ``cross_vehicle``. ``van_only``: the VAN's own held-out runs instead (the
    build's seeds, noisy and noise-free), returning ``evaluate_models``' ``runs``."""
    from edge.bundle import read_bundle
    from edge.runtime import load

    raw = read_bundle(bundle).manifest.raw
    cfg = RecipeConfig.from_record(raw["provenance"]["recipe"]["config"])
    if cfg.task != "vehicle":
        raise EdgeValueError(f"{bundle} is a {cfg.task} bundle; the cross-vehicle test is the vehicle task's")
    limits = [raw["training"]["physics"]["residual_limits"][n] for n in VEHICLE_OUTPUTS]
    layout = task_layout(cfg.task)
    evaluation = {}
    tables = {k: (v, None) for k, v in cross_vehicle_tables(cfg).items()} if not van_only else van_test_tables(cfg)
    for name, (table, clean) in tables.items():
        evaluation[name] = evaluation_entry(layout, cfg.window, table, clean)
        progress(f"[cross] {name}: {len(evaluation[name]['y'])} windows")
    from edge.runtime.envelope import envelope_of

    predictors = {}
    for file in ("model.onnx", "model_int8.tflite"):
        model = load(str(bundle), artifact=file)
        predictors[file] = lambda x, m=model: run_runtime_model(m, x)
    return evaluate_models(cfg, evaluation, predictors, limits, envelope_of(model))["runs" if van_only else "cross_vehicle"]


def main(argv: Sequence[str] | None = None) -> int:
    from export.recipes.cli import (
        add_build_flags,
        add_from_log_flags,
        add_requantize_flag,
        configure,
        print_bundle_table,
        progress_printer,
        requantize_each,
    )

    parser = argparse.ArgumentParser(prog="python -m export.recipes.hybrid_estimator", description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="vehicle", choices=("vehicle", "tyre_load"))
    parser.add_argument("--out", default=None, help="bundle to write (default models/hybrid_estimator.edgebundle "
                                                    "or models/hybrid_tyre_load.edgebundle)")
    add_build_flags(parser, tiny_help="a tiny grid and model (tests, smoke runs)")
    parser.add_argument("--cross-vehicle", metavar="BUNDLE",
                        help="re-run the cross-vehicle test (held-out and in-family test vehicles, per manoeuvre) on "
                             "an existing vehicle bundle and print its table")
    parser.add_argument("--van-test", metavar="BUNDLE",
                        help="re-run the VAN's own held-out runs on an existing vehicle bundle with the app's gates "
                             "as they are now and print physics, ungated, consistency-gated and gated RMSE")
    add_requantize_flag(parser)
    add_from_log_flags(parser)
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    if args.requantize:
        return requantize_each(args.requantize, requantize, args.quiet)
    if args.cross_vehicle:
        print(cross_vehicle_table(cross_vehicle(args.cross_vehicle, progress_printer(args.quiet))))
        return 0
    if args.van_test:
        print(van_test_table(cross_vehicle(args.van_test, progress_printer(args.quiet), van_only=True)))
        return 0
    if args.table:
        return print_bundle_table(args.table, results_table)
    out = args.out or ("models/hybrid_estimator.edgebundle" if args.task == "vehicle" else "models/hybrid_tyre_load.edgebundle")
    cfg = RecipeConfig.tiny(args.task) if args.tiny else RecipeConfig(task=args.task)
    if args.task == "tyre_load" and not args.tiny:
        cfg.epochs, cfg.train_stride = 15, 2
    if args.task == "vehicle" and not args.tiny:   # 5 vehicles' grids: every 4th window keeps training a few minutes
        cfg.epochs, cfg.train_stride = 15, 4
    command = configure(cfg, args, "export.recipes.hybrid_estimator", "--task", args.task, "--out", str(out))
    result = build(cfg, out, progress=progress_printer(args.quiet), command=command)
    print(results_table(result.manifest))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
