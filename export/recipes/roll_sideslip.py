"""Recipe: the van's roll + sideslip estimator (seed 000), from simulated manoeuvres to a shipped bundle.

``python -m export.recipes.roll_sideslip --out models/roll_sideslip.edgebundle``

1. **Data** — seed 000's Table 1 grid (double lane changes, J-turns, sine steering; μ 0.3–1.0; 20–120
   km/h) on the :data:`~hil_sim.plants.vehicle.VAN` plant, sampled at 50 Hz, unstable runs dropped
   (:mod:`hil_sim.scenarios.van`). Sensor noise (:data:`~hil_sim.scenarios.dataset.DEFAULT_SENSOR_NOISE`,
   automotive-grade IMU / steering / speed noise) is added to the six inputs; the targets are the
   plant's true roll and sideslip. 15 % of the runs (not of the samples: neighbouring samples of one
   run are nearly the same sample) are held out for early model selection.
   **Inputs**: the six signals plus, for the lateral acceleration, roll rate, yaw rate and steering
   angle, their running mean and std over the last 10 and 25 samples (0.2 s and 0.5 s;
   :data:`WINDOWED`, :data:`WINDOWS`), computed by :class:`edge.apps.brake_features.WindowFeatures` —
   the device's own code — streaming through each run; rows before the 25-sample window is full are
   dropped (the device app says "warming up" for them). Why: the plant's cornering stiffness scales
   with road μ, which no instantaneous input carries; half a second of the car's response to the
   steering does (a seven-input diagnostic with the true μ cut the held-out sideslip error ~6×). The
   seed's instantaneous six-input model is ``RecipeConfig(windows=())``.
2. **Model** — :func:`export.models.mlp.roll_sideslip_mlp` (F → 30 → 60 → 90 → 180 → 90 → 2, ReLU; F = 22
   with the windows, 6 without), standard per-feature normalisation of inputs and outputs, MSE on
   normalised outputs, Adam with a one-cycle learning-rate schedule; the epoch with the lowest
   validation loss is kept.
3. **Export** — :func:`export.export_bundle` (FP32 ONNX, INT8 ONNX, FP32 TFLite, full-INT8 TFLite,
   parity gates through the device runtime). Calibration: random training samples plus the rows that
   hold every feature's and target's extremes, its normalised inputs clipped at
   ``calibration_clip_sigma`` (8 σ: the one INT8 input scale resolves ordinary values; see
   :class:`RecipeConfig`); the bundle's envelope and training ranges are fitted on them unclipped.
4. **Metrics** — on held-out manoeuvres the grid never contains (the seed's own sine-sweep validation
   at 40 km/h μ 0.85, the Table-1 gap, and intermediate speed/amplitude/μ), simulated afresh with
   their own noise draw: RMSE, max error and the seed's norm error E_t per output, in degrees, for
   the torch module and every exported artifact (noisy inputs), plus torch and INT8 TFLite on
   noise-free inputs. They land in the manifest's ``training.evaluation``.

Every random draw is seeded (:class:`RecipeConfig`), torch runs single-threaded, so the same command
gives the same weights; the seeds, the grid and the dataset's sha256 are in the manifest's provenance.

Example::

    result = build(RecipeConfig(), "models/roll_sideslip.edgebundle")
    print(results_table(result.manifest))
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from edge.apps.brake_features import WindowFeatures, window_feature_name
from edge.apps.vehicle_baselines import BASELINE_SIGNALS, BaselineSignals, baselines_over_runs
from edge.errors import EdgeValueError
from export.recipes.shared import (
    RegressionRecipe,
    SimulatedConfig,
    SplitData,
    calibration_rows,  # noqa: F401  (the recipe's calibration rows, public here)
    config_from_record,
    int8_gates,
    jsonable,
    split_export_sets,
    train_regression,
)
from export.train import Trained

#: Model inputs, in order: the van mapping's feature names (``hil_sim/data/van.mapping.json``), so the
#: device app feeds ``CanSource.features()`` straight in.
FEATURES = ("ax_mps2", "ay_mps2", "roll_rate_rads", "yaw_rate_rads", "road_wheel_angle_rad", "vx_mps")
FEATURE_UNITS = ("m/s^2", "m/s^2", "rad/s", "rad/s", "rad", "m/s")
#: Signals with running statistics (mean and std), and the windows in samples at 50 Hz (0.2 s, 0.5 s).
WINDOWED = ("ay_mps2", "roll_rate_rads", "yaw_rate_rads", "road_wheel_angle_rad")
WINDOWS = (10, 25)
#: Units of every signal a model row may hold: the six CAN + IMU signals and the baselines the device computes from them.
SIGNAL_UNITS = {**dict(zip(FEATURES, FEATURE_UNITS, strict=True)), **{b: "rad" for b in BASELINE_SIGNALS}}
TARGETS = ("true_roll_rad", "true_sideslip_rad")
OUTPUTS = ("roll_rad", "sideslip_rad")
#: With ``residual``: the model's outputs are the corrections to these baselines (roll gradient, Kalman filter).
RESIDUAL_OUTPUTS = ("roll_residual_rad", "sideslip_residual_rad")
RESIDUAL_OF = ("roll_gradient_rad", "kf_sideslip_rad")
SHORT = ("roll", "sideslip")

#: Seed 000's figures (TruckSim van; Tables 2 and 3), degrees. Table 2 pools its training and test
#: split; Table 3's simulation column is the 40 km/h μ 0.85 sine sweep.
SEED_FIGURES = {
    "table2_train_test": {"roll": {"rmse_deg": 0.018, "max_abs_deg": 1.05, "norm_error": 8.11e-5},
                          "sideslip": {"rmse_deg": 0.033, "max_abs_deg": 1.39, "norm_error": 3.83e-4}},
    "table3_sine_sweep_40kmh_mu0.85": {"roll": {"rmse_deg": 0.018, "max_abs_deg": 0.11, "norm_error": 0.017},
                                       "sideslip": {"rmse_deg": 0.024, "max_abs_deg": 0.094, "norm_error": 0.040}},
    "real_van": {"roll": {"rmse_deg": 1.19, "max_abs_deg": 3.5, "norm_error": 1.14},
                 "sideslip": {"rmse_deg": 1.40, "max_abs_deg": 6.36, "norm_error": 0.48}},
}

#: The grid each drawn vehicle runs (a third of Table 1's runs, same span: speeds, steps and μ of every row;
#: the machine's budget, not a choice on results). ``family_table=None`` runs Table 1 on each.
FAMILY_TABLE: dict[str, Any] = {
    "dlc": {0.3: (30, 50, 70), 0.5: (30, 50, 70, 90, 110), 1.0: (40, 60, 80, 100, 120)}, "dlc_missing": {},
    "jturn_speeds_kmh": (30, 50, 70, 90, 110), "jturn_amplitudes_deg": (40, 90, 120), "jturn_mu": (0.3, 0.5, 1.0),
}

#: A grid small enough for a test to simulate in seconds (one DLC speed, one J-turn, no sine steer).
TINY_TABLE: dict[str, Any] = {
    "dlc": {1.0: (60,)}, "dlc_missing": {},
    "jturn_speeds_kmh": (50,), "jturn_amplitudes_deg": (90,), "jturn_mu": (1.0,),
    "sine_amplitudes_deg": (),
}


@dataclasses.dataclass
class RecipeConfig(SimulatedConfig):
    """Everything that decides the bundle. Seeds (:class:`~export.recipes.shared.SimulatedConfig`, with
    the recordings to train on): ``noise_seed`` (training noise), ``eval_noise_seed`` (evaluation noise,
    a different draw), ``split_seed`` (validation runs, calibration rows), ``torch_seed`` (initial
    weights, batch order)."""

    rate_hz: float = 50.0
    table: dict[str, Any] | None = None          # None: seed 000's Table 1 (hil_sim.scenarios.van.TABLE1)
    evaluation: tuple[str, ...] | None = None    # None: every held-out manoeuvre
    noise: dict[str, float] | None = None        # None: DEFAULT_SENSOR_NOISE
    val_fraction: float = 0.15
    epochs: int = 60
    batch_size: int = 512
    lr: float = 2e-3
    weight_decay: float = 0.0
    calibration_samples: int = 1500
    # INT8 against the torch module, relative to each output's std (sideslip ≈ 1.3°, roll ≈ 1.8°).
    # The default gates (5 % RMS, 50 % peak) fail: per-tensor INT8 activations of this five-hidden-
    # layer MLP cost ≈ 0.1° RMS of sideslip, because the calibration keeps the operating range's
    # extremes (a roll estimator must not clip near rollover). These say what INT8 may add.
    int8_rmse_rel: float = 0.15
    int8_max_abs_rel: float = 1.0
    # The INT8 input range, ±σ of the normalised features (ExportOptions.calibration_clip). The 22
    # features share one per-tensor INT8 input scale, and the window std features' tails (a J-turn's
    # roll-rate std reaches 14.7 σ in the calibration rows) stretched it to 0.115 σ a level: U8U8 then
    # missed the sideslip peak gate (max 0.0236 rad against 0.0236). At 8 σ (0.063 σ a level, as the
    # traction recipe) 0.3 % of validation rows saturate in some feature, and the FP32 model on inputs so
    # clipped moves its validation RMSE by 0.0004° roll, 0.0005° sideslip; 6 σ cost 4× that. Chosen on the
    # parity set and validation runs, never on the held-out manoeuvres (models/README.md has the figures).
    # The envelope and training range stay unclipped. None: the calibration set's own range.
    calibration_clip_sigma: float | None = 8.0
    parity_samples: int = 1000
    parity_from_validation: bool = True          # half the parity set from the validation runs
    windowed: tuple[str, ...] = WINDOWED          # signals with running mean/std inputs
    windows: tuple[int, ...] = WINDOWS            # their windows in samples; () = the seed's six inputs
    # Issue 16: train across vehicles. The project's VAN on the whole grid, plus ``family_vehicles``
    # drawn from hil_sim.scenarios.vehicle_family.TRAINING_FAMILY (seed ``family_seed``), each on a random
    # ``family_run_fraction`` of the grid's runs. ``baseline_inputs``: the baselines of
    # edge.apps.vehicle_baselines (nominal: the VAN) as three more input signals.
    # The defaults are the shipped 2.1.0 (the VAN only); AcrossVehiclesConfig (--across-vehicles) is 3.0.0.
    family_vehicles: int = 0
    family_seed: int = 16
    family_run_fraction: float = 0.5
    family_table: dict[str, Any] | None = dataclasses.field(default_factory=lambda: dict(FAMILY_TABLE))
    baseline_inputs: bool = False
    residual: bool = False                        # learn truth − baseline (needs baseline_inputs)
    version: str = "2.1.0"

    @classmethod
    def tiny(cls) -> "RecipeConfig":
        """For tests: a four-run grid, one held-out J-turn, a few epochs."""
        return cls(table=dict(TINY_TABLE), evaluation=("jturn_left_75kmh_75deg_mu0.7",), epochs=4, batch_size=128,
                   lr=3e-3, calibration_samples=200, parity_samples=64, version="0.0.1-tiny", family_vehicles=1,
                   calibration_clip_sigma=None,
                   family_run_fraction=1.0, baseline_inputs=True, residual=True, int8_max_abs_rel=1.5,
                   parity_from_validation=False)  # a four-run grid: the held-out run lies outside the others' range

    def to_dict(self) -> dict[str, Any]:
        """JSON form for the manifest's provenance (the grid written out even when it is Table 1)."""
        from hil_sim.scenarios.van import TABLE1

        out = dataclasses.asdict(self)
        out["table"] = jsonable({**TABLE1, **(self.table or {})})
        out["table_is_seed_table1"] = self.table is None
        out["family_table"] = jsonable(self.family_table) if self.family_table is not None else None
        return out

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> "RecipeConfig":
        """The config whose :meth:`to_dict` is ``record`` (a bundle's ``provenance.recipe.config``): the
        grid's JSON keys back to numbers and (side, μ) pairs, or ``None`` for seed 000's Table 1."""
        table = None
        if not record.get("table_is_seed_table1", record.get("table") is None):
            table = dict(record["table"])
            table["dlc"] = {float(mu): tuple(v) for mu, v in table["dlc"].items()}
            table["dlc_missing"] = {(k.split("/")[0], float(k.split("/")[1])): tuple(v)
                                    for k, v in table.get("dlc_missing", {}).items()}
        family = record.get("family_table")
        if family is not None:
            family = {**{k: tuple(v) if isinstance(v, list) else v for k, v in family.items()},
                      "dlc": {float(mu): tuple(v) for mu, v in family["dlc"].items()}, "dlc_missing": {}}
        return config_from_record(cls, record, table=table, family_table=family)


@dataclasses.dataclass
class AcrossVehiclesConfig(RecipeConfig):
    """Issue 16's 3.0.0 (``--across-vehicles``; not shipped: see models/README.md): the VAN and 6 family
    draws, the baselines as inputs, residual outputs. Its INT8 peak gate is 1.5 x the output's std: the
    residuals' std is a quarter of the angles' (roll 0.47°), so one std is a tighter peak in degrees."""

    family_vehicles: int = 6
    baseline_inputs: bool = True
    residual: bool = True
    int8_max_abs_rel: float = 1.5
    calibration_clip_sigma: float | None = None  # as measured in models/README.md (unclipped calibration)
    version: str = "3.0.0"


# --------------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------------


class Datasets(SplitData):
    """Physical-unit arrays: inputs (N, F) in :func:`feature_names` order (ready rows only), targets (N, 2) in
    rad; ``evaluation``: held-out manoeuvre name -> x (noisy), x_clean, y, t_s, stable, conditions."""


def features_of(data: Mapping[str, np.ndarray]) -> np.ndarray:
    """The six raw signals, (N, 6) in :data:`FEATURES` order."""
    return np.stack([np.asarray(data[f], dtype=np.float64) for f in FEATURES], axis=1)


def signals_of(cfg: "RecipeConfig") -> tuple[str, ...]:
    """The signals a model row is computed from: the six, then (``baseline_inputs``) the baselines."""
    return FEATURES + (BASELINE_SIGNALS if cfg.baseline_inputs else ())


def nominal_baselines(cfg: "RecipeConfig") -> BaselineSignals:
    """The baselines with the nominal vehicle's constants (the project's VAN: what the app is set up for)."""
    from export.recipes.hybrid_estimator import vehicle_constants
    from hil_sim.plants.vehicle import VAN

    return BaselineSignals(vehicle_constants(VAN), 1.0 / cfg.rate_hz)


def feature_names(cfg: "RecipeConfig") -> tuple[str, ...]:
    """The model's input names: the signals (:func:`signals_of`), then mean and std of each windowed
    signal per window (an :mod:`edge.apps.brake_features` layout: the device rebuilds the computation from them)."""
    unknown = [s for s in cfg.windowed if s not in FEATURES]
    if unknown:
        raise EdgeValueError(f"windowed signals must be among {list(FEATURES)}, got {unknown}")
    return signals_of(cfg) + tuple(window_feature_name(s, stat, n) for s in cfg.windowed for n in cfg.windows
                                   for stat in ("mean", "std"))


def raw_signals(cfg: "RecipeConfig", data: Mapping[str, np.ndarray]) -> np.ndarray:
    """(N, len(signals_of(cfg))): the six signals of ``data`` and, with ``baseline_inputs``, the
    baselines computed from them run by run (each run from a fresh state, as the device after a gap)."""
    six = features_of(data)
    if not cfg.baseline_inputs:
        return six
    b = nominal_baselines(cfg)
    base = baselines_over_runs(b.constants, b.dt_s, data["run"], data)
    extra = np.stack([base["roll"]["roll_gradient"], base["sideslip"]["kinematic"], base["sideslip"]["single_track_kf"]],
                     axis=1)
    return np.concatenate([six, extra], axis=1)


def model_rows(names: Sequence[str], raw: np.ndarray, run: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows (N, len(names)) float64, ready (N,)): each run's raw signals streamed through
    :class:`~edge.apps.brake_features.WindowFeatures` from a reset, as the device computes them."""
    feats = WindowFeatures.from_names(names, batch=1)
    assert feats.signals[:len(FEATURES)] == FEATURES, feats.signals  # the raw signals come first, in order
    rows = np.empty((len(raw), len(names)), dtype=np.float64)
    ready = np.zeros(len(raw), dtype=bool)
    run = np.asarray(run)
    starts = np.flatnonzero(np.r_[True, run[1:] != run[:-1]])
    for a, b in zip(starts, np.r_[starts[1:], len(run)], strict=True):
        x, ok = feats.compute(raw[None, a:b])
        rows[a:b], ready[a:b] = x[0], ok[0]
    return rows, ready


def targets_of(data: Mapping[str, np.ndarray]) -> np.ndarray:
    return np.stack([np.asarray(data[t], dtype=np.float64) for t in TARGETS], axis=1)


def family_draws(cfg: RecipeConfig) -> list[Any]:
    """The training family's vehicles of this config (VehicleParams), seeded by ``family_seed``."""
    from hil_sim.scenarios.vehicle_family import TRAINING_FAMILY

    return TRAINING_FAMILY.draw_many(cfg.family_vehicles, np.random.default_rng(cfg.family_seed))


def vehicle_summary(v: Any) -> dict[str, Any]:
    """The figures of a vehicle a reader of the manifest wants to see (SI units)."""
    import math

    return {"name": v.name, "mass_kg": round(v.mass_kg, 1), "wheelbase_m": round(v.wheelbase_m, 3),
            "cg_height_m": round(v.cg_height_m, 3), "drive_front_share": v.drive_front_share,
            "roll_gradient_deg_per_g": round(math.degrees(v.roll_gradient_rad_per_mps2() * v.gravity_mps2), 3),
            "understeer_gradient_deg_per_g": round(math.degrees(v.understeer_gradient_rad_per_mps2() * v.gravity_mps2), 3)}


def training_data(cfg: RecipeConfig, progress: Callable[[str], None]) -> tuple[dict[str, np.ndarray], list[dict[str, Any]]]:
    """The noise-free training runs: the VAN on the whole grid, then the family's draws on a fraction
    of it each (:func:`hil_sim.scenarios.van.family_dataset`); and the vehicles' summaries."""
    from hil_sim.plants.vehicle import VAN
    from hil_sim.scenarios.dataset import concatenate
    from hil_sim.scenarios.van import family_dataset, seed000_dataset, training_manoeuvres

    pieces = [seed000_dataset(training_manoeuvres(VAN, cfg.table), cfg.rate_hz)]
    draws = family_draws(cfg)
    for i, v in enumerate(draws):
        t1 = time.perf_counter()
        table = cfg.table if cfg.table is not None else cfg.family_table  # a test's tiny grid for every vehicle
        pieces.append(family_dataset([v], table, cfg.rate_hz, cfg.family_run_fraction, seed=cfg.family_seed + i))
        progress(f"[data] {v.name}: {len(np.unique(pieces[-1]['run']))} runs ({time.perf_counter() - t1:.0f} s)")
    return concatenate(pieces), [vehicle_summary(v) for v in [VAN, *draws]]


def output_names(cfg: RecipeConfig) -> tuple[str, ...]:
    return RESIDUAL_OUTPUTS if cfg.residual else OUTPUTS


def residual_base(cfg: RecipeConfig, names: Sequence[str], x: np.ndarray) -> np.ndarray:
    """(N, 2) what the model's outputs are added to: the baselines' columns of the rows ``x`` with
    ``residual``, else zeros (the outputs are the estimates)."""
    if not cfg.residual:
        return np.zeros((len(x), len(OUTPUTS)))
    if not cfg.baseline_inputs:
        raise EdgeValueError("residual=True needs baseline_inputs=True: the model adds to the baselines it is given")
    return np.asarray(x, np.float64)[:, [list(names).index(n) for n in RESIDUAL_OF]]


def training_rows(cfg: RecipeConfig, names: Sequence[str],
                  progress: Callable[[str], None] = lambda _m: None) -> tuple[Any, ...]:
    """(rows, targets, run, ready, samples by manoeuvre, vehicles' summaries, vehicle of each row) of the
    training set: the simulated grid on the VAN and the family's draws (with ``cfg.simulate``,
    :func:`training_data`) then the recorded logs (``cfg.from_log``: the mapping's features and its targets
    named like the outputs, :func:`export.from_log.log_signals`), each log run numbered after the grid's."""
    cfg.check_training_source()
    parts, counts, vehicles = [], {}, []
    if cfg.simulate:
        from hil_sim.scenarios.van import add_sensor_noise

        clean, vehicles = training_data(cfg, progress)
        noisy = add_sensor_noise(clean, cfg.noise, seed=cfg.noise_seed)
        x, ready = model_rows(names, raw_signals(cfg, noisy), clean["run"])
        parts.append((x, targets_of(clean), np.asarray(clean["run"]), ready, np.asarray(clean["vehicle"])))
        counts = {str(n): int(np.sum(clean["manoeuvre"] == n)) for n in np.unique(clean["manoeuvre"])}
    if cfg.from_log:
        from export.from_log import log_signals

        logged = log_signals(cfg.from_log, FEATURES + OUTPUTS, rate_hz=cfg.rate_hz, segment_s=cfg.log_segment_s)
        first = int(parts[0][2].max()) + 1 if parts else 0
        x, ready = model_rows(names, raw_signals(cfg, logged), logged["run"])
        parts.append((x, np.stack([logged[o] for o in OUTPUTS], axis=1), logged["run"] + first, ready,
                      np.full(len(x), "recorded")))
        counts["recorded"] = int(len(logged["run"]))
        vehicles = [*vehicles, {"name": "recorded", "logs": list(cfg.from_log)}]
    x, y, run_all, ready, vehicle = (np.concatenate([p[i] for p in parts]) for i in range(5))
    return x, y, run_all, ready, counts, vehicles, vehicle


def build_datasets(cfg: RecipeConfig, progress: Callable[[str], None] = lambda _m: None) -> Datasets:
    """Simulate the training grid and the held-out manoeuvres (see the module docstring)."""
    from hil_sim.plants.vehicle import VAN
    from hil_sim.scenarios.van import add_sensor_noise, evaluation_manoeuvres, seed000_dataset

    t0 = time.perf_counter()
    names = feature_names(cfg)
    x, y, run_all, ready, manoeuvre_counts, vehicles, vehicle_of = training_rows(cfg, names, progress)
    runs = np.unique(run_all)
    rng = np.random.default_rng(cfg.split_seed)
    n_val = max(1, int(round(cfg.val_fraction * len(runs))))
    if n_val >= len(runs):
        raise EdgeValueError(f"the grid has {len(runs)} stable runs; need more than {n_val} to hold {n_val} out for validation")
    val_runs = np.sort(rng.choice(runs, n_val, replace=False))
    val = np.isin(run_all, val_runs)
    x, y, val, run_of_row = x[ready], y[ready], val[ready], run_all[ready]
    y = y - residual_base(cfg, names, x)
    progress(f"[data] training set: {len(runs)} runs, {len(x)} samples at {cfg.rate_hz:g} Hz "
             f"({time.perf_counter() - t0:.0f} s)")
    evaluation = {}
    for i, (name, m) in enumerate(evaluation_manoeuvres(VAN, cfg.evaluation).items()):
        t1 = time.perf_counter()
        e = seed000_dataset([m], cfg.rate_hz, stable_only=False)
        en = add_sensor_noise(e, cfg.noise, seed=cfg.eval_noise_seed + 1000 * i)
        xe, ok = model_rows(names, raw_signals(cfg, en), e["run"])
        xc, _ = model_rows(names, raw_signals(cfg, e), e["run"])
        evaluation[name] = {"x": xe[ok], "x_clean": xc[ok], "y": targets_of(e)[ok], "t_s": e["t_s"][ok],
                            "base": residual_base(cfg, names, xe[ok]), "base_clean": residual_base(cfg, names, xc[ok]),
                            "stable": bool(e["run_stable"].all()),
                            "conditions": {k[5:]: float(v[0]) for k, v in e.items() if k.startswith("cond_")}}
        progress(f"[data] held out {name}: {len(e['t_s'])} samples ({time.perf_counter() - t1:.0f} s)")
    digest = hashlib.sha256()
    for a in (x, y):
        digest.update(np.ascontiguousarray(a).tobytes())
    info = {
        "source": " + ".join(
            ([("hil_sim.scenarios.van.training_manoeuvres (seed 000 Table 1) on hil_sim.plants.vehicle.VAN"
               + (f" and on {len(vehicles) - 1} vehicles drawn from hil_sim.scenarios.vehicle_family.TRAINING_FAMILY "
                  f"(seed {cfg.family_seed}, {cfg.family_run_fraction:g} of the grid's runs each)"
                  if cfg.family_vehicles else ""))] if cfg.simulate else [])
            + cfg.logged_source(OUTPUTS)),
        "vehicles": vehicles,
        "samples_by_vehicle": {v["name"]: int(np.sum(vehicle_of[ready] == v["name"])) for v in vehicles},
        "rate_hz": cfg.rate_hz,
        "stable_runs": int(len(runs)),
        "samples": int(len(x)),
        "samples_by_manoeuvre": manoeuvre_counts,
        "runs_in_rows": int(len(np.unique(run_of_row))),
        "validation_runs": [int(r) for r in val_runs],
        "train_samples": int((~val).sum()),
        "validation_samples": int(val.sum()),
        "noise_std": dict(cfg.noise) if cfg.noise is not None else "hil_sim.scenarios.dataset.DEFAULT_SENSOR_NOISE",
        "features": list(names),
        "warm_up_samples": max((1, *cfg.windows)),
        "rows": "every sample once the longest window is full (the first warm_up_samples - 1 of each run dropped)",
        "targets": list(TARGETS),
        "sha256_inputs_targets": digest.hexdigest(),
        "simulation_seconds": round(time.perf_counter() - t0, 1),
    }
    return Datasets(x[~val], y[~val], x[val], y[val], evaluation, info)


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------


def train(cfg: RecipeConfig, data: Datasets, progress: Callable[[str], None] = lambda _m: None) -> Trained:
    """Train the MLP on normalised data; keep the weights of the epoch with the lowest validation loss."""
    from export.models.mlp import roll_sideslip_mlp

    return train_regression(lambda: roll_sideslip_mlp(in_features=data.x_train.shape[1]), data, threads=cfg.threads,
                            torch_seed=cfg.torch_seed, norm="standard", history_digits=7, progress=progress,
                            epochs=cfg.epochs, lr=cfg.lr, batch_size=cfg.batch_size, weight_decay=cfg.weight_decay,
                            one_cycle=True, progress_every=10)


def torch_predict(trained: Trained, x: np.ndarray) -> np.ndarray:
    """The trained module in physical units (rad)."""
    return trained.predict(x)


# --------------------------------------------------------------------------------------------------
# Metrics (degrees, as the seed reports them)
# --------------------------------------------------------------------------------------------------


def error_metrics(pred_rad: np.ndarray, true_rad: np.ndarray) -> dict[str, dict[str, float]]:
    """Per output: RMSE, max |error| (degrees) and the seed's norm error E_t
    (:func:`hil_sim.scenarios.van.angle_error_metrics`)."""
    from hil_sim.scenarios.van import angle_error_metrics

    return angle_error_metrics(pred_rad, true_rad, SHORT)


def run_runtime_model(model: Any, x: np.ndarray) -> np.ndarray:
    """An ``edge.runtime`` model over samples one call at a time (the device's way), copied out."""
    out = np.empty((len(x), len(OUTPUTS)), np.float64)
    for i in range(len(x)):
        out[i] = model(x[i:i + 1].astype(np.float32))[0]
    return out


def make_evaluator(trained: Trained, data: Datasets) -> Callable[[Mapping[str, Any]], dict[str, Any]]:
    """The pipeline's ``evaluate`` hook: errors against the plant's truth per held-out manoeuvre."""

    def evaluate(models: Mapping[str, Any]) -> dict[str, Any]:
        per = {}
        for name, e in data.evaluation.items():
            entry: dict[str, Any] = {"samples": int(len(e["y"])), "duration_s": float(e["t_s"][-1]),
                                     "conditions": e["conditions"], "stable": e["stable"], "inputs": "with sensor noise",
                                     "torch_fp32": error_metrics(torch_predict(trained, e["x"]) + e["base"], e["y"])}
            for file, model in models.items():
                entry[file] = error_metrics(run_runtime_model(model, e["x"]) + e["base"], e["y"])
            entry["noise_free_inputs"] = {"torch_fp32": error_metrics(torch_predict(trained, e["x_clean"]) + e["base_clean"],
                                                                      e["y"])}
            for file in ("model_int8.tflite",):
                if file in models:
                    entry["noise_free_inputs"][file] = error_metrics(run_runtime_model(models[file], e["x_clean"])
                                                                     + e["base_clean"], e["y"])
            per[name] = entry
        return {
            "units": "deg",
            "metrics": "rmse_deg, max_abs_deg, norm_error E_t (seed 000 eq. 11) per output, against the plant's truth",
            "manoeuvres": per,
            "grid": {
                "training_runs": {"samples": int(len(data.y_train)),
                                  "torch_fp32": error_metrics(torch_predict(trained, data.x_train), data.y_train)},
                "validation_runs": {"samples": int(len(data.y_val)),
                                    "torch_fp32": error_metrics(torch_predict(trained, data.x_val), data.y_val)},
            },
            "seed_figures": SEED_FIGURES,
        }

    return evaluate


# --------------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------------


def spec_dict(cfg: RecipeConfig, trained: Trained, data: Datasets) -> dict[str, Any]:
    names = feature_names(cfg)
    units = [SIGNAL_UNITS[n.split(".")[0]] for n in names]
    return {
        "model": {"name": "roll_sideslip", "version": cfg.version, "task": "regression",
                  "description": f"van roll + sideslip estimator (seed 000): MLP {len(names)}-30-60-90-180-90-2, ReLU, "
                                 "50 Hz; inputs: the six signals"
                                 + (" and the baselines of edge.apps.vehicle_baselines" if cfg.baseline_inputs else "")
                                 + (f" and running mean/std over {list(cfg.windows)} samples of {list(cfg.windowed)}"
                                    if cfg.windows else "")},
        "rate_hz": cfg.rate_hz,
        "inputs": [{"name": "features", "shape": [1, len(names)], "layout": "NC", "feature_names": list(names),
                    "units": units, "normalisation": trained.norm_x,
                    "description": "SIGNAL, SIGNAL.mean[N], SIGNAL.std[N] over the last N samples at rate_hz "
                                   "(edge.apps.brake_features.WindowFeatures)"}],
        "outputs": [{"name": "state", "shape": [1, len(OUTPUTS)], "feature_names": list(output_names(cfg)), "units": ["rad", "rad"],
                     "normalisation": trained.norm_y}],
        "training": {
            "recipe": "export.recipes.roll_sideslip",
            "dataset": data.info,
            "optimiser": {"name": "Adam", "lr_max": cfg.lr, "schedule": "one-cycle", "batch_size": cfg.batch_size,
                          "epochs": cfg.epochs, "weight_decay": cfg.weight_decay, "loss": "MSE on normalised outputs",
                          "selected_epoch": trained.best_epoch + 1},
            "history": trained.history,
            "seconds": round(trained.seconds, 1),
            "baselines": {**nominal_baselines(cfg).to_record(), "nominal_vehicle": "van",
                          "inputs": cfg.baseline_inputs,
                          "residual_of": dict(zip(OUTPUTS, RESIDUAL_OF, strict=True)) if cfg.residual else None},
            "vehicle_envelope": vehicle_envelope(cfg),
        },
    }


def vehicle_envelope(cfg: RecipeConfig) -> dict[str, Any]:
    """What vehicles the model was trained on: the family's ranges (JSON) and the VAN, or the VAN only."""
    from hil_sim.scenarios.vehicle_family import TRAINING_FAMILY

    if not cfg.family_vehicles:
        return {"vehicles": ["van"], "family": None}
    return {"vehicles": ["van", f"{cfg.family_vehicles} draws of {TRAINING_FAMILY.name}"], "family": TRAINING_FAMILY.ranges(),
            "road_mu_trained": "seed 000 Table 1: 0.3, 0.5, 0.85, 1.0"}


def export_sets(cfg: RecipeConfig, data: Datasets) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(calibration, parity) inputs of the export: the :func:`~export.recipes.shared.calibration_rows`
    (random training rows and every feature's and target's extremes), and parity (artifact vs torch)
    rows the calibration did not see, from the validation runs and the other training rows
    (:func:`~export.recipes.shared.split_export_sets`)."""
    return split_export_sets(cfg, data, "features")


#: The recipe's steps (:class:`~export.recipes.shared.RegressionRecipe`).
RECIPE = RegressionRecipe(
    "export.recipes.roll_sideslip", RecipeConfig, "roll_sideslip.safetensors", "features", build_datasets, train,
    export_sets, spec_dict, lambda _cfg, trained, data: make_evaluator(trained, data), SimulatedConfig.seeds,
    digest_key="sha256_inputs_targets", gates=int8_gates)


build, requantize = RECIPE.build, RECIPE.requantize   # data → bundle, and --requantize (RegressionRecipe's)


# --------------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------------


def results_table(manifest: Mapping[str, Any]) -> str:
    """Markdown: RMSE / max error (degrees) per held-out manoeuvre, FP32 and INT8, beside the seed's."""
    ev = manifest["training"]["evaluation"]
    rows = ["| evaluation set | samples | roll RMSE ° FP32 / INT8 | roll max ° FP32 / INT8 | "
            "sideslip RMSE ° FP32 / INT8 | sideslip max ° FP32 / INT8 | E_t roll / sideslip (FP32) |",
            "|---|---:|---|---|---|---|---|"]

    def cell(a, b, key, out):
        return f"{a[out][key]:.3f} / {b[out][key]:.3f}" if b is not None else f"{a[out][key]:.3f} / -"

    for name, m in ev["manoeuvres"].items():
        fp32, int8 = m["model.onnx"] if "model.onnx" in m else m["torch_fp32"], m.get("model_int8.tflite")
        rows.append(f"| {name} | {m['samples']} | {cell(fp32, int8, 'rmse_deg', 'roll')} | {cell(fp32, int8, 'max_abs_deg', 'roll')} | "
                    f"{cell(fp32, int8, 'rmse_deg', 'sideslip')} | {cell(fp32, int8, 'max_abs_deg', 'sideslip')} | "
                    f"{fp32['roll']['norm_error']:.3f} / {fp32['sideslip']['norm_error']:.3f} |")
        clean = m["noise_free_inputs"]
        c32, c8 = clean["torch_fp32"], clean.get("model_int8.tflite")
        rows.append(f"| ↳ same, noise-free inputs | {m['samples']} | {cell(c32, c8, 'rmse_deg', 'roll')} | "
                    f"{cell(c32, c8, 'max_abs_deg', 'roll')} | {cell(c32, c8, 'rmse_deg', 'sideslip')} | "
                    f"{cell(c32, c8, 'max_abs_deg', 'sideslip')} | {c32['roll']['norm_error']:.3f} / {c32['sideslip']['norm_error']:.3f} |")
    for name, g in ev["grid"].items():
        t = g["torch_fp32"]
        rows.append(f"| grid {name.replace('_', ' ')} (FP32 only) | {g['samples']} | {t['roll']['rmse_deg']:.3f} | "
                    f"{t['roll']['max_abs_deg']:.3f} | {t['sideslip']['rmse_deg']:.3f} | {t['sideslip']['max_abs_deg']:.3f} | "
                    f"{t['roll']['norm_error']:.4f} / {t['sideslip']['norm_error']:.4f} |")
    for name, s in SEED_FIGURES.items():
        rows.append(f"| seed 000 {name.replace('_', ' ')} | | {s['roll']['rmse_deg']} | {s['roll']['max_abs_deg']} | "
                    f"{s['sideslip']['rmse_deg']} | {s['sideslip']['max_abs_deg']} | "
                    f"{s['roll']['norm_error']:.3g} / {s['sideslip']['norm_error']:.3g} |")
    return "\n".join(rows)


def main(argv: Sequence[str] | None = None) -> int:
    import sys

    from export.recipes.cli import single_bundle_main

    args = list(sys.argv[1:] if argv is None else argv)
    if "--cross-vehicle" in args:
        from export.recipes.roll_sideslip_cross import main as cross_main

        return cross_main(args)
    config_class: type = RecipeConfig
    if "--across-vehicles" in args:  # issue 16's 3.0.0 config (AcrossVehiclesConfig)
        args.remove("--across-vehicles")
        config_class = AcrossVehiclesConfig

    return single_bundle_main(args, module="export.recipes.roll_sideslip", doc=__doc__, default_out="models/roll_sideslip.edgebundle",
                              tiny_help="a four-run grid and a few epochs (tests, smoke runs)", config_class=config_class, build=build,
                              results_table=results_table, requantize=requantize)


if __name__ == "__main__":
    raise SystemExit(main())
