"""Recipe: the EV's sensorless brake-pressure estimator (seed 002), from simulated drive cycles to a bundle.

``python -m export.recipes.brake_pressure --out models/brake_pressure.edgebundle``

1. **Data** — random urban cycles up to 45 km/h on the EV-on-dynamometer plant
   (:func:`hil_sim.scenarios.ev_cycles.run_ev_cycles`, 100 Hz like the seed's CAN log), each run
   with its own initial state of charge (30–95 %), sensor noise on the powertrain signals, then what
   the CAN wire does to them: clipped to the DBC range and rounded to the DBC resolution of
   ``EV_DRIVE`` / ``EV_BATTERY`` (the device only ever sees decoded frames). Speed in m/s as on the
   wire. Features: :data:`FEATURE_NAMES`, computed by :class:`edge.apps.brake_features.WindowFeatures`
   — the device's own code — streaming through each run; rows before the longest window is full are
   dropped. Target: the plant's wheel-cylinder pressure (MPa). Whole runs are held out for
   validation (model selection), and the evaluation cycles are a *different* seed's cycles with
   their own noise draw, never seen in training.
2. **Model** — :func:`export.models.mlp.brake_pressure_mlp` (18 → 60 → 40 → 20 → 1, ReLU, dropout on
   the input and hidden layers), inputs and output scaled 0..1 by their training min..max (the
   bundle's ``minmax`` normalisation), MSE, Adam with a one-cycle schedule; the epoch with the lowest
   validation loss is kept.
3. **Export** — :func:`export.export_bundle`: FP32 ONNX, INT8 ONNX, FP32 and full-INT8 TFLite,
   parity gates through the device runtime. Calibration: random training rows plus every feature's
   and the target's extreme rows.
4. **Metrics** — RMSE (MPa), R² and max |error| on the held-out cycles for the torch module and every
   exported artifact (through ``edge.runtime``, one sample per call like the device), also over
   the braking samples only (true pressure > 0.05 MPa), beside the seed's figures; in the manifest's
   ``training.evaluation``.

Every random draw is seeded (:class:`RecipeConfig`); torch runs single-threaded.

Example::

    result = build(RecipeConfig(), "models/brake_pressure.edgebundle")
    print(results_table(result.manifest))
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from edge.apps.brake_features import WindowFeatures, window_feature_name
from export.recipes.shared import (
    FromLogConfig,
    RegressionRecipe,
    SplitData,
    config_from_record,
    split_export_sets,
    train_regression,
)
from export.train import Trained

#: The raw CAN signals (the ev_dyno mapping's feature names, ``hil_sim/data/ev_dyno.mapping.json``).
SIGNALS = ("vehicle_speed_mps", "motor_speed_rpm", "motor_torque_nm", "battery_voltage_v", "battery_current_a", "soc_pct")
SIGNAL_UNITS = {"vehicle_speed_mps": "m/s", "motor_speed_rpm": "rpm", "motor_torque_nm": "N*m", "battery_voltage_v": "V",
                "battery_current_a": "A", "soc_pct": "%"}
#: Signals with running statistics, and the windows in samples at 100 Hz (0.1 s and 0.5 s). Speed
#: minus its running mean measures the deceleration (the only cue below regen fade-out); torque
#: and current statistics see regeneration build up and fade.
WINDOWED = ("vehicle_speed_mps", "motor_torque_nm", "battery_current_a")
WINDOWS = (10, 50)
FEATURE_NAMES = SIGNALS + tuple(window_feature_name(s, stat, n) for s in WINDOWED for n in WINDOWS for stat in ("mean", "std"))
TARGET = "true_brake_pressure_mpa"
OUTPUT = "brake_pressure_mpa"
#: Plant signal → mapping signal, with the unit conversion the ECU applies.
PLANT_TO_SIGNAL = {"vehicle_speed_mps": ("vehicle_speed_kmh", 1 / 3.6)} | {s: (s, 1.0) for s in SIGNALS[1:]}

#: Seed 002's figures (real EV on a chassis dynamometer, 20 % of its samples held out).
SEED_FIGURES = {"rmse_mpa": 0.048, "r2": 0.994}
BRAKING_MPA = 0.05


@dataclasses.dataclass
class RecipeConfig(FromLogConfig):
    """Everything that decides the bundle. Seeds: ``cycle_seed`` (training cycles and their noise),
    ``eval_seed`` (held-out cycles, a different draw), ``split_seed`` (validation runs,
    calibration rows), ``torch_seed`` (initial weights, dropout, batch order). Recordings to train on
    too: :class:`~export.recipes.shared.FromLogConfig` (the held-out cycles stay simulated)."""

    rate_hz: float = 100.0
    runs: int = 24
    duration_s: float = 300.0
    eval_runs: int = 4
    eval_duration_s: float = 300.0
    soc_train: tuple[float, float] = (0.2, 1.0)     # training runs: evenly spaced over this range
    soc_eval: tuple[float, float] = (0.3, 0.95)     # held-out runs: drawn at random inside it
    noise: str | dict[str, float] | None = "default"
    cycle_seed: int = 11
    eval_seed: int = 1011
    split_seed: int = 0
    torch_seed: int = 0
    val_runs: int = 3
    train_stride: int = 2                 # every 2nd 10 ms row: neighbours are nearly the same sample
    epochs: int = 30
    batch_size: int = 256
    lr: float = 3e-3
    dropout_p: float = 0.05
    threads: int = 1
    calibration_samples: int = 1500
    parity_samples: int = 1000
    parity_from_validation: bool = True
    version: str = "1.0.0"

    @classmethod
    def tiny(cls) -> "RecipeConfig":
        """For tests: four short runs, one held-out run, two epochs."""
        return cls(runs=4, duration_s=40.0, eval_runs=1, eval_duration_s=30.0, val_runs=1, epochs=2, batch_size=256,
                   calibration_samples=200, parity_samples=64, version="0.0.1-tiny",
                   parity_from_validation=False)  # four runs: the validation run's SoC lies outside the others'

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> "RecipeConfig":
        """The config whose :meth:`to_dict` is ``record`` (a bundle's ``provenance.recipe.config``)."""
        return config_from_record(cls, record)


# --------------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------------


def can_quantiser(names: Sequence[str] = SIGNALS) -> Callable[[np.ndarray], np.ndarray]:
    """What the wire does to the signals ``names`` (ev_dyno mapping): clip to the DBC range, round to
    the DBC resolution (cantools encodes to the nearest raw value). Works on (..., len(names))."""
    from hil_sim.devices.can_node import load_vehicle_db, vehicle_mapping

    db, mapping = load_vehicle_db(), vehicle_mapping("ev_dyno")
    scale, offset, lo, hi = [], [], [], []
    for name in names:
        msg_name, _, sig_name = mapping.features[name].partition(".")
        signal = db.get_message_by_name(msg_name).get_signal_by_name(sig_name)
        scale.append(float(signal.scale))
        offset.append(float(signal.offset))
        lo.append(-math.inf if signal.minimum is None else float(signal.minimum))
        hi.append(math.inf if signal.maximum is None else float(signal.maximum))
    scale, offset, lo, hi = map(np.asarray, (scale, offset, lo, hi))

    def quantise(x: np.ndarray) -> np.ndarray:
        clipped = np.clip(np.asarray(x, dtype=np.float64), lo, hi)
        return np.round((clipped - offset) / scale) * scale + offset

    return quantise


def plant_signals(data: Mapping[str, np.ndarray]) -> np.ndarray:
    """The run table's sensor columns as the mapping's signals, (N, len(SIGNALS)), before the wire."""
    return np.stack([np.asarray(data[src], dtype=np.float64) * k for src, k in (PLANT_TO_SIGNAL[s] for s in SIGNALS)], axis=1)


def cycle_features(runs: int, duration_s: float, seed: int, cfg: RecipeConfig, soc0: Any) -> dict[str, np.ndarray]:
    """Simulate ``runs`` random cycles and compute the device's features: ``x`` (N, F) float32,
    ``y`` (N,) MPa, ``run`` (N,), ``t_s`` (N,), ``speed_kmh`` (N,) over the ready rows only."""
    from hil_sim.scenarios.ev_cycles import run_ev_cycles

    data = run_ev_cycles(runs=runs, duration_s=duration_s, rate_hz=cfg.rate_hz, seed=seed, noise=cfg.noise,
                         soc0=soc0)
    wire = can_quantiser()(plant_signals(data))
    steps = len(data["run"]) // runs
    feats = WindowFeatures.from_names(FEATURE_NAMES, batch=runs)
    x, ready = feats.compute(wire.reshape(runs, steps, len(SIGNALS)))
    keep = ready.reshape(-1)
    return {"x": x.reshape(-1, len(FEATURE_NAMES))[keep], "y": np.asarray(data[TARGET])[keep],
            "run": np.asarray(data["run"])[keep], "t_s": np.asarray(data["t_s"])[keep],
            "speed_kmh": np.asarray(data["vehicle_speed_kmh"])[keep]}


def logged_features(paths: Sequence[str], rate_hz: float, segment_s: float = 5.0) -> dict[str, np.ndarray]:
    """The recorded logs' rows as :func:`cycle_features` gives the simulated ones (``x``, ``y``,
    ``run``, ``t_s``; ready rows only): the mapping's :data:`SIGNALS` and its ``brake_pressure_mpa``
    target decoded by the device's CanSource (:func:`export.from_log.log_signals`), then the device's
    :class:`~edge.apps.brake_features.WindowFeatures` streamed through each run of the logs (``segment_s`` long)."""
    from export.from_log import log_signals

    logged = log_signals(paths, SIGNALS + (OUTPUT,), rate_hz=rate_hz, segment_s=segment_s)
    wire = np.stack([logged[s] for s in SIGNALS], axis=1)
    parts: dict[str, list] = {"x": [], "y": [], "run": [], "t_s": []}
    for run in np.unique(logged["run"]):
        rows = logged["run"] == run
        x, ready = WindowFeatures.from_names(FEATURE_NAMES, batch=1).compute(wire[rows][None])
        keep = ready[0]
        parts["x"].append(x[0][keep].astype(np.float32))
        parts["y"].append(logged[OUTPUT][rows][keep])
        parts["run"].append(np.full(int(keep.sum()), run, dtype=np.int64))
        parts["t_s"].append(logged["t_s"][rows][keep])
    out = {k: np.concatenate(v) for k, v in parts.items()}
    if not len(out["y"]):
        raise ValueError(f"no run of {list(paths)} is longer than the longest feature window ({max(WINDOWS)} "
                         f"samples at {rate_hz:g} Hz): nothing to train on")
    return out


def training_rows(cfg: RecipeConfig) -> tuple[dict[str, np.ndarray], int]:
    """(the training rows x, y, run of the simulated cycles (``cfg.simulate``) then of the recorded logs
    (``cfg.from_log``, each log run numbered after the cycles), how many rows came from the logs)."""
    cfg.check_training_source()
    parts = []
    if cfg.simulate:
        socs = np.random.default_rng(cfg.cycle_seed).permutation(np.linspace(*cfg.soc_train, cfg.runs))
        parts.append(cycle_features(cfg.runs, cfg.duration_s, cfg.cycle_seed, cfg, socs))
    logged_rows = 0
    if cfg.from_log:
        logged = logged_features(cfg.from_log, cfg.rate_hz, cfg.log_segment_s)
        logged["run"] = logged["run"] + (int(parts[0]["run"].max()) + 1 if parts else 0)
        logged_rows = len(logged["y"])
        parts.append(logged)
    return {k: np.concatenate([p[k] for p in parts]) for k in ("x", "y", "run")}, logged_rows


class Datasets(SplitData):
    """Inputs (N, 18) in :data:`FEATURE_NAMES` order (physical units), targets (N, 1) MPa; ``evaluation``:
    the held-out cycles' :func:`cycle_features` (x, y, run, t_s, speed_kmh)."""


def build_datasets(cfg: RecipeConfig, progress: Callable[[str], None] = lambda _m: None) -> Datasets:
    t0 = time.perf_counter()
    train, logged_rows = training_rows(cfg)
    rng = np.random.default_rng(cfg.split_seed)
    runs = np.unique(train["run"])     # 0..cfg.runs-1 for the simulated cycles alone: the same draw as a count
    if not 0 < cfg.val_runs < len(runs):
        raise ValueError(f"val_runs must be in 1..runs-1 ({len(runs) - 1}), got {cfg.val_runs}")
    val_runs = np.sort(rng.choice(runs, cfg.val_runs, replace=False))
    val = np.isin(train["run"], val_runs)
    stride = np.zeros(len(val), dtype=bool)
    stride[:: max(1, cfg.train_stride)] = True
    fit = ~val & stride
    progress(f"[data] {len(runs)} training runs ({logged_rows} rows recorded): {len(train['y'])} ready rows at "
             f"{cfg.rate_hz:g} Hz ({time.perf_counter() - t0:.0f} s)")
    t1 = time.perf_counter()
    evaluation = cycle_features(cfg.eval_runs, cfg.eval_duration_s, cfg.eval_seed, cfg, tuple(cfg.soc_eval))
    progress(f"[data] {cfg.eval_runs} held-out cycles (seed {cfg.eval_seed}): {len(evaluation['y'])} rows "
             f"({time.perf_counter() - t1:.0f} s)")
    x, y = train["x"], train["y"][:, None]
    digest = hashlib.sha256()
    for a in (x, y, evaluation["x"], evaluation["y"]):
        digest.update(np.ascontiguousarray(a).tobytes())
    info = {
        "source": " + ".join(
            (["hil_sim.scenarios.ev_cycles.run_ev_cycles on hil_sim.plants.ev_brake.EvOnDyno, CAN-quantised (DBC)"]
             if cfg.simulate else [])
            + cfg.logged_source([OUTPUT])),
        "recorded_samples": logged_rows,
        "rate_hz": cfg.rate_hz,
        "training_cycles": cfg.runs, "cycle_duration_s": cfg.duration_s,
        "validation_runs": [int(r) for r in val_runs],
        "train_samples": int(fit.sum()), "validation_samples": int(val.sum()),
        "evaluation_cycles": cfg.eval_runs, "evaluation_samples": int(len(evaluation["y"])),
        "features": list(FEATURE_NAMES), "target": TARGET,
        "noise_std": cfg.noise if cfg.noise != "default" else "hil_sim.scenarios.ev_cycles.DEFAULT_EV_NOISE",
        "target_range_mpa": [float(y.min()), float(y.max())],
        "sha256": digest.hexdigest(),
        "simulation_seconds": round(time.perf_counter() - t0, 1),
    }
    return Datasets(x[fit], y[fit], x[val], y[val], evaluation, info)


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------


def train(cfg: RecipeConfig, data: Datasets, progress: Callable[[str], None] = lambda _m: None) -> Trained:
    """Adam on 0..1-scaled inputs and target; keep the epoch with the lowest validation loss."""
    from export.models.mlp import brake_pressure_mlp

    def make_module():
        return brake_pressure_mlp(in_features=len(FEATURE_NAMES), dropout_p=cfg.dropout_p, input_dropout=True)

    return train_regression(make_module, data, threads=cfg.threads, torch_seed=cfg.torch_seed, norm="minmax",
                            history_digits=8, progress=progress, epochs=cfg.epochs, lr=cfg.lr,
                            batch_size=cfg.batch_size, one_cycle=True, progress_every=5)


def torch_predict(trained: Trained, x: np.ndarray) -> np.ndarray:
    """The trained module in MPa, (N,)."""
    return trained.predict(x)[:, 0]


# --------------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------------


def regression_figures(pred_mpa: np.ndarray, true_mpa: np.ndarray) -> dict[str, float]:
    """RMSE, max |error| (MPa) and R² (seed 002 eq. 23: 1 − SS_res / SS_tot)."""
    pred, true = np.asarray(pred_mpa, np.float64).ravel(), np.asarray(true_mpa, np.float64).ravel()
    err = pred - true
    ss_tot = float(np.sum((true - true.mean()) ** 2))
    return {"rmse_mpa": float(np.sqrt(np.mean(err**2))), "max_abs_mpa": float(np.max(np.abs(err))),
            "r2": float(1.0 - np.sum(err**2) / ss_tot) if ss_tot > 0 else math.nan, "samples": int(len(true))}


def run_runtime_model(model: Any, x: np.ndarray) -> np.ndarray:
    """An ``edge.runtime`` model one sample per call (the device's way), (N,) MPa."""
    out = np.empty(len(x), np.float64)
    for i in range(len(x)):
        out[i] = model(x[i:i + 1])[0, 0]
    return out


def figures_by_subset(pred: np.ndarray, e: Mapping[str, np.ndarray]) -> dict[str, Any]:
    braking = e["y"] > BRAKING_MPA
    return {"all": regression_figures(pred, e["y"]), "braking": regression_figures(pred[braking], e["y"][braking])}


def make_evaluator(trained: Trained, data: Datasets) -> Callable[[Mapping[str, Any]], dict[str, Any]]:
    def evaluate(models: Mapping[str, Any]) -> dict[str, Any]:
        e = data.evaluation
        out: dict[str, Any] = {"torch_fp32": figures_by_subset(torch_predict(trained, e["x"]), e)}
        for file, model in models.items():
            out[file] = figures_by_subset(run_runtime_model(model, e["x"]), e)
        return {
            "units": "MPa",
            "metrics": "rmse_mpa, max_abs_mpa, r2 against the plant's wheel-cylinder pressure; 'braking': true p > "
                       f"{BRAKING_MPA} MPa",
            "held_out_cycles": {"cycles": data.info["evaluation_cycles"], "seed": None, "samples": int(len(e["y"])),
                                "target_std_mpa": float(np.std(e["y"])), **out},
            "validation_runs": {"torch_fp32": regression_figures(torch_predict(trained, data.x_val), data.y_val)},
            "seed_figures": SEED_FIGURES,
        }

    return evaluate


# --------------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------------


def spec_dict(cfg: RecipeConfig, trained: Trained, data: Datasets) -> dict[str, Any]:
    units = [SIGNAL_UNITS[n.split(".")[0]] for n in FEATURE_NAMES]
    return {
        "model": {"name": "brake_pressure", "version": cfg.version, "task": "regression",
                  "description": "EV sensorless wheel-cylinder pressure estimator (seed 002): CAN powertrain signals and "
                                 "their running mean/std, scaled 0..1, MLP 18-60-40-20-1, ReLU, dropout, 100 Hz"},
        "rate_hz": cfg.rate_hz,
        "inputs": [{"name": "features", "shape": [1, len(FEATURE_NAMES)], "layout": "NC", "feature_names": list(FEATURE_NAMES),
                    "units": units, "normalisation": trained.norm_x,
                    "description": "SIGNAL, SIGNAL.mean[N], SIGNAL.std[N] over the last N samples at rate_hz "
                                   "(edge.apps.brake_features.WindowFeatures)"}],
        "outputs": [{"name": "pressure", "shape": [1, 1], "feature_names": [OUTPUT], "units": ["MPa"],
                     "normalisation": trained.norm_y}],
        "training": {
            "recipe": "export.recipes.brake_pressure",
            "dataset": data.info,
            "optimiser": {"name": "Adam", "lr_max": cfg.lr, "schedule": "one-cycle", "batch_size": cfg.batch_size,
                          "epochs": cfg.epochs, "dropout_p": cfg.dropout_p, "dropout_on": "input and hidden layers",
                          "loss": "MSE on the 0..1-scaled pressure", "selected_epoch": trained.best_epoch + 1},
            "history": trained.history,
            "seconds": round(trained.seconds, 1),
        },
    }


def export_sets(cfg: RecipeConfig, data: Datasets) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(calibration, parity) inputs of the export: random training rows plus every feature's and the
    target's extreme rows, and parity rows the calibration did not see, from the validation runs and
    the other training rows (:func:`~export.recipes.shared.split_export_sets`)."""
    return split_export_sets(cfg, data, "features")


def _evaluator(cfg: RecipeConfig, trained: Trained, data: Datasets) -> Callable[[Mapping[str, Any]], dict[str, Any]]:
    """The export's evaluation (:func:`make_evaluator`), recording the held-out cycles' seed."""
    evaluate = make_evaluator(trained, data)
    return lambda models: _with_seed(evaluate(models), cfg.eval_seed)


def _with_seed(ev: dict[str, Any], seed: int) -> dict[str, Any]:
    ev["held_out_cycles"]["seed"] = seed
    return ev


#: The recipe's steps (:class:`~export.recipes.shared.RegressionRecipe`).
RECIPE = RegressionRecipe(
    "export.recipes.brake_pressure", RecipeConfig, "brake_pressure.safetensors", "features", build_datasets, train,
    export_sets, spec_dict, _evaluator,
    lambda cfg: {"cycles": cfg.cycle_seed, "evaluation": cfg.eval_seed, "split": cfg.split_seed,
                 "torch": cfg.torch_seed})


build, requantize = RECIPE.build, RECIPE.requantize   # data → bundle, and --requantize (RegressionRecipe's)


# --------------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------------


def results_table(manifest: Mapping[str, Any]) -> str:
    """Markdown: RMSE / R² / max error on the held-out cycles per artifact, beside the seed's."""
    ev = manifest["training"]["evaluation"]
    h = ev["held_out_cycles"]
    rows = [f"Held-out cycles: {h['cycles']} (seed {h['seed']}), {h['samples']} samples at 100 Hz, "
            f"target std {h['target_std_mpa']:.3f} MPa",
            "", "| model | RMSE MPa | R² | max abs MPa | braking only: RMSE MPa | R² |", "|---|---:|---:|---:|---:|---:|"]
    for name in ("torch_fp32", "model.onnx", "model_int8.onnx", "model_fp32.tflite", "model_int8.tflite"):
        if name in h:
            a, b = h[name]["all"], h[name]["braking"]
            rows.append(f"| {name} | {a['rmse_mpa']:.4f} | {a['r2']:.4f} | {a['max_abs_mpa']:.3f} | "
                        f"{b['rmse_mpa']:.4f} | {b['r2']:.4f} |")
    rows.append(f"| seed 002 (real EV, 20 % of samples held out) | {SEED_FIGURES['rmse_mpa']} | {SEED_FIGURES['r2']} | | | |")
    return "\n".join(rows)


def main(argv: Sequence[str] | None = None) -> int:
    from export.recipes.cli import single_bundle_main

    return single_bundle_main(argv, module="export.recipes.brake_pressure", doc=__doc__, default_out="models/brake_pressure.edgebundle",
                              tiny_help="four short cycles and two epochs (tests, smoke runs)", config_class=RecipeConfig, build=build,
                              results_table=results_table, requantize=requantize)


if __name__ == "__main__":
    raise SystemExit(main())
