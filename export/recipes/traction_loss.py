"""Recipe: the Formula-Student traction-loss detector (seed 001), from simulated events to shipped bundles.

``python -m export.recipes.traction_loss --out-dir models``

1. **Data** — :mod:`hil_sim.scenarios.traction`: the five events (standstill launch, braking lock-up,
   power oversteer, lift-off oversteer, understeer) and normal driving next to their limits (hard
   braking just under the lock-up pedal, steady cornering) over
   :data:`~hil_sim.scenarios.traction.TRAINING_GRID`, on FORMULA_STUDENT and ``family_cars`` draws of
   :data:`hil_sim.scenarios.vehicle_family.TRACTION_FAMILY` (the Formula-Student car toward light
   passenger cars: mass, wheel radius, drive torque, drivetrain, tyre; the family's ranges go into the
   manifest), at 20 Hz with sensor noise, labelled by slip hysteresis; the 29 features by
   :mod:`edge.apps.traction_features` (the device's code); 20-step windows, stride 1, label of the
   last step. A fifth of the runs per scenario (run-wise, never window-wise) is the validation set.
   The training set's GRIP windows are undersampled to ``grip_ratio`` × the event windows (seed 001:
   1.0), then at most ``train_window_cap`` windows are kept (drawn uniformly); validation and held-out
   keep their natural distribution.
2. **Models** (:func:`export.models.recurrent.traction_gru`, one GRU layer of ``hidden`` units, last
   hidden state → linear head; class-weighted cross-entropy, Adam; the epoch with the best
   validation macro F1 is kept):

   - *single stage*: GRIP + the five events (6 classes) → ``traction_gru.edgebundle``;
   - *two stage*: stage 1 GRIP / EVENT (``traction_stage1.edgebundle``), stage 2 which event, trained
     on event windows only (``traction_stage2.edgebundle``). The stage-1 threshold on P(EVENT) is
     tuned on the validation set with seed 001 §3.3's score ``detection − 2 × GRIP FP rate`` and
     stored in stage 1's manifest (``training.two_stage.threshold``). A bundle holds one model
     (its artifacts are precisions of that model), so the two stages are two bundles.
3. **Export** — :func:`export.export_bundle` per model: the GRU's unrolled export form → FP32 ONNX,
   INT8 ONNX, FP32 and full-INT8 TFLite, parity gates through the device runtime.
4. **Metrics** on the held-out scenarios (:data:`~hil_sim.scenarios.traction.HELD_OUT_GRID`, conditions
   absent from training, their own noise draw, on FORMULA_STUDENT), for torch and every artifact through
   ``edge.runtime``: accuracy, macro F1, per-class F1, confusion matrix, false negatives (event windows
   called GRIP), GRIP false-positive rate, time-to-detect (:func:`~hil_sim.scenarios.traction.time_to_detect`);
   stage 2's bundle carries the two-stage pipeline's figures and its false-negative change against
   the single-stage model of the same precision.

Recordings: ``--from-log LOG...`` (``--no-sim``: those alone) trains on recorded CAN logs too
(:func:`logged_runs`: each log's raw channels and its ``traction_class`` target, a reference
labeller's class id per cycle, through the log's mapping); the held-out scenarios stay simulated.

Other cars: ``--cross-car DIR`` (:mod:`export.recipes.traction_cross_car`) runs the built bundles on
in-family draws and held-out cars outside the family, per car.

Seeded throughout; torch single-threaded.

Example::

    results = build(RecipeConfig(), "models")
    print(results_table(results))
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from edge.apps.traction_features import FEATURE_UNITS, FEATURES
from edge.errors import EdgeValueError
from export.recipes.shared import (
    SimulatedConfig,
    config_from_record,
    export_trained,
    jsonable,
    recipe_options,
    recipe_provenance,
    requantize_recipe,
)

#: Seed 001's figures for the GRU, controls omitted (§4.1, §4.2).
SEED_FIGURES = {"accuracy": 0.9544, "macro_f1": 0.904, "mean_ttd_s": -0.264, "two_stage_fn_reduction": 0.20}

BUNDLES = {"single": "traction_gru.edgebundle", "stage1": "traction_stage1.edgebundle",
           "stage2": "traction_stage2.edgebundle"}
#: Each bundle's role by its model name (the bundle's file stem).
ROLES = {Path(file).stem: role for role, file in BUNDLES.items()}
STAGE1_CLASSES = ("GRIP", "EVENT")
INPUT_NAME = "sequence"
OUTPUT_NAME = "logits"


@dataclasses.dataclass
class RecipeConfig(SimulatedConfig):
    """Everything that decides the bundles. The seeds and the recordings to train on too:
    :class:`~export.recipes.shared.SimulatedConfig`."""

    grid: dict[str, dict[str, Any]] | None = None        # None: TRAINING_GRID
    held_out: dict[str, dict[str, Any]] | None = None    # None: HELD_OUT_GRID
    family_cars: int = 4                # draws of TRACTION_FAMILY trained on, next to FORMULA_STUDENT
    family_seed: int = 16
    train_window_cap: int | None = 24000    # training windows after GRIP undersampling (epoch time)
    val_fraction: float = 0.2
    grip_ratio: float = 1.0
    hidden: int = 64
    epochs: int = 16
    batch_size: int = 128
    lr: float = 3e-3
    calibration_samples: int = 1000
    # the INT8 input range, ±σ of the normalised features (ExportOptions.calibration_clip): see export_sets
    calibration_clip_sigma: float | None = 8.0
    parity_samples: int = 1500
    # the export's classification gates on every artifact against torch (export.Gates)
    int8_min_agreement: float = 0.93
    max_f1_drop: float = 0.03
    thresholds: tuple[float, ...] = tuple(np.round(np.arange(0.05, 0.96, 0.05), 2))
    version: str = "1.0.0"

    @classmethod
    def tiny(cls) -> "RecipeConfig":
        from hil_sim.scenarios.traction import TINY_GRID

        # no input clip: one run per scenario gives no population σ (its parity windows lie mostly beyond 8 σ)
        return cls(grid=dict(TINY_GRID), held_out=dict(TINY_GRID), family_cars=1, hidden=8, epochs=2, val_fraction=0.5,
                   calibration_samples=64, parity_samples=64, calibration_clip_sigma=None, version="0.0.1-tiny")

    def to_dict(self) -> dict[str, Any]:
        from hil_sim.scenarios.traction import HELD_OUT_GRID, TRAINING_GRID

        out = dataclasses.asdict(self)
        out["grid"] = jsonable(self.grid or TRAINING_GRID)
        out["held_out"] = jsonable(self.held_out or HELD_OUT_GRID)
        out["thresholds"] = [float(t) for t in self.thresholds]
        return out

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> "RecipeConfig":
        """The config whose :meth:`to_dict` is ``record`` (a bundle's ``provenance.recipe.config``): the
        default grids (written out in full) back to ``None``."""
        from hil_sim.scenarios.traction import HELD_OUT_GRID, TRAINING_GRID

        grids = {name: None if record[name] == jsonable(default) else record[name]
                 for name, default in (("grid", TRAINING_GRID), ("held_out", HELD_OUT_GRID))}
        # a record from before the car family trained on FORMULA_STUDENT alone, uncapped
        before_family = {"family_cars": 0, "train_window_cap": None} if "family_cars" not in record else {}
        return config_from_record(cls, record, **grids, **before_family)


# --------------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Datasets:
    """Windows (N, 20, 29) float32 in physical units and class ids; held-out kept per run for TTD."""

    x_train: np.ndarray
    y_train: np.ndarray
    x_val: np.ndarray
    y_val: np.ndarray
    x_test: np.ndarray
    y_test: np.ndarray
    test_run: np.ndarray          # run index of each held-out window
    info: dict[str, Any]


def training_cars(cfg: RecipeConfig) -> list[Any]:
    """FORMULA_STUDENT and ``cfg.family_cars`` draws of the traction family (seed ``cfg.family_seed``)."""
    from hil_sim.plants.vehicle import FORMULA_STUDENT
    from hil_sim.scenarios.traction import family_cars

    return [FORMULA_STUDENT, *family_cars(cfg.family_cars, cfg.family_seed)]


def _cap_windows(rng: np.random.Generator, keep: np.ndarray, cap: int | None) -> np.ndarray:
    """At most ``cap`` of the kept training windows, drawn uniformly (the class mix stays as it is)."""
    if cap is None or len(keep) <= cap:
        return keep
    return np.sort(rng.choice(keep, cap, replace=False))


#: The mapping target a recording must carry for :func:`logged_runs`: the class id of each cycle.
LABEL_TARGET = "traction_class"


def logged_runs(paths: Sequence[str], rate_hz: float = 20.0, segment_s: float = 5.0) -> list[Any]:
    """The recorded logs as the simulator's runs (:class:`~hil_sim.scenarios.traction.TractionRun`,
    scenario ``"recorded"``): the raw channels (:data:`~edge.apps.traction_features.RAW_CHANNELS`)
    through each log's mapping (:func:`export.from_log.log_signals`, the device's CanSource), the
    features by :class:`~edge.apps.traction_features.TractionFeatures` (the device's code) over each
    gap-free stretch, restarted after every gap as the app restarts them, then cut into the log's runs
    (``segment_s`` long).

    The labels come from the mapping's target :data:`LABEL_TARGET`, which a user must record beside
    the sensors: each cycle's class id (0 GRIP, 1 STANDSTILL, 2 LOCKUP, 3 POWEROVER, 4 LIFTOFF,
    5 UNDERSTEER), e.g. seed 001's slip hysteresis run on a logger from a ground-speed reference (an
    optical sensor) and the wheel speeds, as the HIL's ``FS_REFERENCE`` carries it."""
    from edge.apps.traction_features import RAW_CHANNELS, features_of_run
    from export.from_log import log_signals
    from hil_sim.scenarios.traction import CLASSES, TractionRun

    logged = log_signals(paths, RAW_CHANNELS + (LABEL_TARGET,), rate_hz=rate_hz, segment_s=segment_s)
    labels = logged[LABEL_TARGET]
    bad = ~np.isin(labels, np.arange(len(CLASSES)))
    if bad.any():
        raise EdgeValueError(f"{LABEL_TARGET} must be a class id 0..{len(CLASSES) - 1} ({', '.join(CLASSES)}) each "
                             f"cycle; {int(bad.sum())} cycles carry others (e.g. {labels[bad][0]!r}): check the "
                             f"mapping's target {LABEL_TARGET!r} against the log (`edge can check`)")
    raw = np.stack([logged[c] for c in RAW_CHANNELS], axis=1)
    features = np.empty((len(raw), len(FEATURES)), np.float64)
    for stretch in np.unique(logged["stretch"]):
        rows = logged["stretch"] == stretch
        features[rows] = features_of_run(raw[rows])
    return [TractionRun("recorded", {}, logged["t_s"][rows], raw[rows], features[rows], labels[rows].astype(np.int64),
                        np.full(int(rows.sum()), np.nan), vehicle="recorded")
            for rows in (logged["run"] == run for run in np.unique(logged["run"]))]


def training_runs(cfg: RecipeConfig) -> tuple[list[Any], list[Any]]:
    """(the training-grid runs: simulated on the training cars with ``cfg.simulate``, then the recorded
    logs' (``cfg.from_log``, :func:`logged_runs`); the cars simulated)."""
    from hil_sim.scenarios.traction import TRAINING_GRID, simulate_runs

    cfg.check_training_source()
    cars = training_cars(cfg) if cfg.simulate else []
    runs = [run for i, car in enumerate(cars)
            for run in simulate_runs(cfg.grid or TRAINING_GRID, noise_seed=cfg.noise_seed + 104729 * i, vehicle=car)]
    return runs + (logged_runs(cfg.from_log, segment_s=cfg.log_segment_s) if cfg.from_log else []), cars


def build_datasets(cfg: RecipeConfig, progress: Callable[[str], None] = lambda _m: None) -> Datasets:
    from hil_sim.scenarios.traction import HELD_OUT_GRID, class_counts, simulate_runs, windows
    from hil_sim.scenarios.vehicle_family import TRACTION_FAMILY

    t0 = time.perf_counter()
    runs, cars = training_runs(cfg)
    held = simulate_runs(cfg.held_out or HELD_OUT_GRID, noise_seed=cfg.eval_noise_seed)
    rng = np.random.default_rng(cfg.split_seed)
    val_ids: list[int] = []
    for scenario in sorted({r.scenario for r in runs}):     # stratified by scenario, run-wise
        ids = [i for i, r in enumerate(runs) if r.scenario == scenario]
        n_val = int(round(cfg.val_fraction * len(ids)))
        if len(ids) > 1:
            n_val = min(max(1, n_val), len(ids) - 1)
            val_ids += rng.choice(ids, n_val, replace=False).tolist()
    val_set = set(val_ids)
    train_runs = [r for i, r in enumerate(runs) if i not in val_set]
    val_runs = [r for i, r in enumerate(runs) if i in val_set] or train_runs
    x_tr, y_tr, _ = windows(train_runs)
    x_val, y_val, _ = windows(val_runs)
    x_te, y_te, run_te = windows(held)
    natural = class_counts(y_tr)
    # undersample GRIP windows of the training set to grip_ratio × event windows (seed 001 §2.5)
    grip = np.flatnonzero(y_tr == 0)
    events = np.flatnonzero(y_tr != 0)
    keep_grip = min(len(grip), int(round(cfg.grip_ratio * len(events)))) if len(events) else len(grip)
    keep = np.sort(np.concatenate([rng.choice(grip, keep_grip, replace=False), events]))
    keep = _cap_windows(rng, keep, cfg.train_window_cap)
    x_tr, y_tr = x_tr[keep], y_tr[keep]
    digest = hashlib.sha256()
    for a in (x_tr, y_tr, x_te, y_te):
        digest.update(np.ascontiguousarray(a).tobytes())
    sources = (["hil_sim.scenarios.traction (seed 001 events + normal driving) on hil_sim.plants.vehicle."
                "FORMULA_STUDENT and draws of hil_sim.scenarios.vehicle_family.TRACTION_FAMILY, 20 Hz, "
                "DEFAULT_SENSOR_NOISE"] if cfg.simulate else []) + \
        cfg.logged_source([LABEL_TARGET])
    info = {
        "source": "; ".join(sources) + "; features edge.apps.traction_features; held out: FORMULA_STUDENT",
        "vehicles": [car.name for car in cars] + (["recorded"] if cfg.from_log else []),
        "recorded_runs": sum(r.scenario == "recorded" for r in runs),
        "vehicle_family": TRACTION_FAMILY.ranges(),
        "runs": {"train": len(train_runs), "validation": len(val_runs), "held_out": len(held)},
        "windows": {"train": int(len(y_tr)), "validation": int(len(y_val)), "held_out": int(len(y_te))},
        "train_classes_before_undersampling": natural,
        "train_classes": class_counts(y_tr),
        "validation_classes": class_counts(y_val),
        "held_out_classes": class_counts(y_te),
        "held_out_runs": [{"scenario": r.scenario, **r.conditions} for r in held],
        "grip_ratio": cfg.grip_ratio,
        "sha256": digest.hexdigest(),
        "simulation_seconds": round(time.perf_counter() - t0, 1),
    }
    progress(f"[data] {len(runs)} training-grid runs ({len(val_runs)} validation), {len(held)} held out; "
             f"windows train {len(y_tr)} / val {len(y_val)} / held-out {len(y_te)} ({time.perf_counter() - t0:.0f} s)")
    return Datasets(x_tr, y_tr, x_val, y_val, x_te, y_te, run_te, info)


# --------------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------------


def confusion(pred: np.ndarray, labels: np.ndarray, n_classes: int) -> np.ndarray:
    m = np.zeros((n_classes, n_classes), np.int64)
    np.add.at(m, (labels, pred), 1)
    return m


def classification_report(pred: np.ndarray, labels: np.ndarray, class_names: Sequence[str],
                          runs: np.ndarray | None = None) -> dict[str, Any]:
    """Accuracy, macro F1 (over classes present in labels or predictions), per-class F1, confusion
    (rows = truth), false negatives (event windows predicted GRIP), GRIP FP rate and — with ``runs`` —
    time-to-detect per event."""
    from hil_sim.scenarios.traction import time_to_detect_summary

    n = len(class_names)
    cm = confusion(pred, labels, n)
    f1 = {}
    for k, name in enumerate(class_names):
        tp, fp, fn = cm[k, k], cm[:, k].sum() - cm[k, k], cm[k, :].sum() - cm[k, k]
        if tp + fp + fn:
            f1[name] = float(2 * tp / (2 * tp + fp + fn))
    out = {
        "windows": int(len(labels)),
        "accuracy": float(np.mean(pred == labels)),
        "macro_f1": float(np.mean(list(f1.values()))) if f1 else 1.0,
        "f1": f1,
        "confusion": cm.tolist(),
    }
    if class_names[0] == "GRIP":
        event = labels != 0
        out["false_negatives"] = int(np.sum(event & (pred == 0)))
        out["grip_fp_rate"] = float(np.mean(pred[~event] != 0)) if (~event).any() else 0.0
        out["event_detection_rate"] = float(np.mean(pred[event] != 0)) if event.any() else 1.0
    if runs is not None:
        out["time_to_detect"] = time_to_detect_summary(pred, labels, runs)
    return out


def tune_threshold(p_event: np.ndarray, is_event: np.ndarray, thresholds: Sequence[float]) -> tuple[float, list[dict]]:
    """Seed 001 §3.3: the threshold maximising ``detection − 2 × GRIP FP rate`` on validation."""
    sweep = []
    for t in thresholds:
        called = p_event >= t
        detection = float(np.mean(called[is_event])) if is_event.any() else 1.0
        fp = float(np.mean(called[~is_event])) if (~is_event).any() else 0.0
        sweep.append({"threshold": float(t), "event_detection": detection, "grip_fp_rate": fp,
                      "score": detection - 2 * fp})
    best = max(sweep, key=lambda s: (s["score"], -abs(s["threshold"] - 0.5)))
    return best["threshold"], sweep


def softmax(logits: np.ndarray) -> np.ndarray:
    z = logits - logits.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def two_stage_predict(stage1_logits: np.ndarray, stage2_logits: np.ndarray, threshold: float) -> np.ndarray:
    """GRIP (0) when P(EVENT) < threshold, else 1 + stage 2's argmax (the full class ids)."""
    p_event = softmax(stage1_logits)[:, 1]
    return np.where(p_event >= threshold, 1 + np.argmax(stage2_logits, axis=1), 0)


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Trained:
    name: str
    module: Any
    norm: dict[str, Any]
    classes: tuple[str, ...]
    history: dict[str, list[float]]
    best_epoch: int
    seconds: float
    class_weights: list[float]


def train_classifier(name: str, cfg: RecipeConfig, x: np.ndarray, y: np.ndarray, x_val: np.ndarray, y_val: np.ndarray,
                     classes: Sequence[str], norm: dict[str, Any], progress: Callable[[str], None],
                     weight_scale: Sequence[float] | None = None) -> Trained:
    """Class-weighted cross-entropy (weights ∝ 1/frequency × ``weight_scale`` per class, mean 1), Adam
    with a one-cycle LR and gradient clipping (:func:`export.train.fit`); keeps the best-val-F1 epoch."""
    import torch

    from export.models.recurrent import traction_gru
    from export.train import apply_normalisation, fit

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.torch_seed)
    n = len(classes)
    counts = np.bincount(y, minlength=n).astype(np.float64)
    weights = np.where(counts > 0, counts.sum() / np.maximum(counts, 1) / n, 0.0)
    if weight_scale is not None:
        weights = weights * np.asarray(weight_scale, dtype=np.float64)
    weights = weights / weights[counts > 0].mean()
    xv = torch.from_numpy(apply_normalisation(x_val, norm))
    module = traction_gru(n_features=len(FEATURES), window=x.shape[1], hidden=cfg.hidden, n_classes=n)

    def macro_f1(m) -> float:
        return classification_report(m(xv).argmax(1).numpy(), y_val, classes)["macro_f1"]

    # torch was seeded above, before the module's initialisation: keep that stream (seed_torch=False)
    fitted = fit(module, apply_normalisation(x, norm), y, loss="cross_entropy", epochs=cfg.epochs, lr=cfg.lr,
                 batch_size=cfg.batch_size, seed=cfg.torch_seed, seed_torch=False, one_cycle=True,
                 class_weights=weights, clip_grad_norm=5.0, val_score=macro_f1, keep_best=True, progress=progress,
                 progress_every=1, label=name)
    history = {"loss": [round(v, 5) for v in fitted.loss], "val_macro_f1": [round(v, 5) for v in fitted.val_score]}
    return Trained(name, module, norm, tuple(classes), history, fitted.best_epoch, fitted.seconds,
                   [float(w) for w in weights])


def torch_logits(trained: Trained, x: np.ndarray) -> np.ndarray:
    import torch

    from export.train import apply_normalisation

    with torch.no_grad():
        return trained.module(torch.from_numpy(apply_normalisation(x, trained.norm))).numpy().astype(np.float64)


def runtime_logits(model: Any, x: np.ndarray) -> np.ndarray:
    """An ``edge.runtime`` model over windows one call at a time (the device's way), copied out."""
    out = None
    for i in range(len(x)):
        y = np.asarray(model(x[i:i + 1]), dtype=np.float64).reshape(-1)
        if out is None:
            out = np.empty((len(x), y.size), np.float64)
        out[i] = y
    return out


# --------------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------------


def spec_dict(cfg: RecipeConfig, trained: Trained, data: Datasets, description: str,
              extra_training: Mapping[str, Any]) -> dict[str, Any]:
    window = data.x_train.shape[1]
    return {
        "model": {"name": trained.name, "version": cfg.version, "task": "classification", "description": description},
        "rate_hz": 20.0,
        "inputs": [{"name": INPUT_NAME, "shape": [1, window, len(FEATURES)], "layout": "NTC",
                    "feature_names": list(FEATURES), "units": list(FEATURE_UNITS), "normalisation": trained.norm}],
        "outputs": [{"name": OUTPUT_NAME, "shape": [1, len(trained.classes)], "class_labels": list(trained.classes)}],
        "training": {
            "recipe": "export.recipes.traction_loss",
            "dataset": data.info,
            "model": {"family": "export.models.recurrent.traction_gru", "hidden": cfg.hidden, "layers": 1,
                      "window": window, "features": len(FEATURES)},
            "optimiser": {"name": "Adam", "lr_max": cfg.lr, "schedule": "one-cycle", "batch_size": cfg.batch_size,
                          "epochs": cfg.epochs, "loss": "class-weighted cross-entropy",
                          "class_weights": trained.class_weights, "selected_epoch": trained.best_epoch + 1,
                          "selection": "best validation macro F1"},
            "history": trained.history,
            "seconds": round(trained.seconds, 1),
            **extra_training,
        },
    }


def role_split(data: Datasets, role: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x_train, y_train, x_val, y_val) of the model with ``role`` (:data:`BUNDLES`): ``single``, every
    window and class id; ``stage1``, every window, GRIP (0) or EVENT (1); ``stage2``, the event windows
    only, their event index (class id − 1)."""
    if role == "single":
        return data.x_train, data.y_train, data.x_val, data.y_val
    if role == "stage1":
        return data.x_train, (data.y_train != 0).astype(np.int64), data.x_val, (data.y_val != 0).astype(np.int64)
    if role == "stage2":
        ev_tr, ev_val = data.y_train != 0, data.y_val != 0
        return data.x_train[ev_tr], data.y_train[ev_tr] - 1, data.x_val[ev_val], data.y_val[ev_val] - 1
    raise EdgeValueError(f"role must be one of {sorted(BUNDLES)}, got {role!r}")


#: Each role's calibration and parity draw: seed ``split_seed + offset``.
_SET_SEED_OFFSET = {"single": 1, "stage1": 2, "stage2": 3}


def export_sets(cfg: RecipeConfig, data: Datasets, role: str) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(calibration, parity) sets of the export of ``role``'s model, over its :func:`role_split`.
    Calibration: random training windows. The INT8 input is quantised per tensor over all 29
    normalised features, and the heavy tails (axle ratio and yaw gain reach 40 σ in random
    training windows: a launch's ratio over a speed just above 0.1 m/s) stretched that one scale
    to 0.26 σ a level; the standstill before a launch then lost the small offsets that tell it from
    wheelspin, and INT8 called three quarters of those GRIP windows an event (the FP32 model on
    inputs so quantised does the same; it was why stage 1 failed its TFLite gate). So the export
    clips the quantisers' calibration at ``cfg.calibration_clip_sigma`` (8 σ: 0.063 σ a level;
    beyond it a feature saturates, which changed 0.3 % of held-out FP32 decisions): see
    :attr:`export.ExportOptions.calibration_clip`. The envelope and training range stay unclipped.
    Parity: validation windows (never calibrated on), with their labels (the F1 check's truth)."""
    x, _, x_val, y_val = role_split(data, role)
    rng = np.random.default_rng(cfg.split_seed + _SET_SEED_OFFSET[role])
    calib = x[np.sort(rng.choice(len(x), min(cfg.calibration_samples, len(x)), replace=False))]
    sel = np.sort(rng.choice(len(x_val), min(cfg.parity_samples, len(x_val)), replace=False))
    return {INPUT_NAME: calib}, {INPUT_NAME: x_val[sel], "labels": y_val[sel]}


def requantize(path: str | Path, *, progress: Callable[[str], None] = lambda _m: None,
               datasets: dict[str, Datasets] | None = None) -> Path:
    """Rebuild ``path``'s INT8 ONNX artifact (any of the three bundles, by its model name) with the current
    scheme from its own FP32 ONNX over its :func:`export_sets`, the data simulated again from the config
    the bundle records (no training; :func:`export.recipes.shared.requantize_recipe`). ``datasets``: a
    cache of the simulated data by config, so the three bundles of one build simulate once."""
    from edge.bundle import read_bundle
    from export.errors import SpecError

    name = read_bundle(path).manifest.raw["model"]["name"]
    if name not in ROLES:
        raise SpecError(f"{path} holds {name!r}, not one of the traction models {sorted(ROLES)}")
    cache = {} if datasets is None else datasets

    def sets(cfg: RecipeConfig) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        key = json.dumps(jsonable(cfg.to_dict()), sort_keys=True)
        if key not in cache:
            cache[key] = build_datasets(cfg, progress)
        return export_sets(cfg, cache[key], ROLES[name])

    return requantize_recipe(path, "export.recipes.traction_loss", RecipeConfig.from_record, sets, progress=progress)


def _export(trained: Trained, out: Path, spec: dict[str, Any], calib, parity, evaluate, provenance: dict[str, Any],
            progress, cfg: RecipeConfig) -> Any:
    from export import Gates

    gates = Gates(int8_min_agreement=cfg.int8_min_agreement, max_f1_drop=cfg.max_f1_drop)
    options = recipe_options(len(calib[INPUT_NAME]), len(parity["labels"]), gates,
                             calibration_clip=cfg.calibration_clip_sigma)
    return export_trained(trained.module, f"{trained.name}.safetensors", spec, calib, parity, out,
                          options=options, progress=progress, provenance=provenance, evaluate=evaluate)


@dataclasses.dataclass
class BuildResult:
    bundles: dict[str, Path]
    manifests: dict[str, dict[str, Any]]


@dataclasses.dataclass
class _Build:
    """What the three models' builds share: the data, the input normalisation, where the bundles go,
    the provenance, and the single-stage predictions the two-stage figures compare against."""

    cfg: RecipeConfig
    data: Datasets
    norm: dict[str, Any]
    paths: dict[str, Path]
    provenance: dict[str, Any]
    progress: Callable[[str], None]
    single_preds: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # artifact -> held-out class ids


def build(cfg: RecipeConfig, out_dir: str | Path, *, progress: Callable[[str], None] = lambda _m: None,
          command: str | None = None) -> BuildResult:
    """Data → three models → three bundles in ``out_dir`` (see the module docstring)."""
    import torch  # noqa: F401  (fail before the simulation when the export extra is missing)

    from export.errors import ParityGateError
    from export.provenance import git_revision
    from export.train import fit_normalisation

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    revision = git_revision()
    data = build_datasets(cfg, progress)
    norm = fit_normalisation(data.x_train)
    provenance = recipe_provenance(
        "export.recipes.traction_loss", command or f"python -m export.recipes.traction_loss --out-dir {out_dir}",
        cfg.to_dict(), cfg.seeds(), data.info["sha256"], revision)
    b = _Build(cfg, data, norm, {k: out_dir / v for k, v in BUNDLES.items()}, provenance, progress)
    manifests = {"single": _build_single(b)}
    try:
        stage1, threshold, manifests["stage1"] = _build_stage1(b)
        manifests["stage2"] = _build_stage2(b, stage1, threshold)
    except ParityGateError as exc:
        raise ParityGateError(exc.failures, exc.hint + _two_stage_failed_note(b)) from exc
    progress(f"[recipe] done in {time.perf_counter() - t0:.0f} s")
    return BuildResult(b.paths, manifests)


def _two_stage_failed_note(b: _Build) -> str:
    """What a two-stage gate failure leaves behind, and what to do: appended to the gate's own hint."""
    return (f"\nThe recipe stopped at the two-stage models: {b.paths['single']} (the single stage, the traction "
            f"app's default) is written and passed its gates; {b.paths['stage1'].name} and "
            f"{b.paths['stage2'].name} are not (a previous build's stay as they were, and no longer match the "
            "single stage's data). Ship the single stage alone if it is what you need; otherwise look at the "
            "INT8 input first (its range is calibration_clip_sigma, now "
            f"{b.cfg.calibration_clip_sigma} σ: the FP32 model on inputs quantised that way must keep its "
            "decisions) before loosening a gate.")


def _build_single(b: _Build) -> dict[str, Any]:
    """GRIP + the five events in one GRU; its held-out predictions are kept in ``b.single_preds``."""
    from hil_sim.scenarios.traction import CLASSES

    cfg, data = b.cfg, b.data
    single = train_classifier("traction_gru", cfg, *role_split(data, "single"), CLASSES, b.norm, b.progress)

    def evaluate_single(models: Mapping[str, Any]) -> dict[str, Any]:
        b.single_preds["torch_fp32"] = torch_logits(single, data.x_test).argmax(1)
        for file, model in models.items():
            b.single_preds[file] = runtime_logits(model, data.x_test).argmax(1)
        return {"set": "held-out scenarios (HELD_OUT_GRID), natural class distribution",
                "classes": list(CLASSES),
                "models": {k: classification_report(p, data.y_test, CLASSES, data.test_run)
                           for k, p in b.single_preds.items()},
                "seed_figures": SEED_FIGURES}

    calib, parity = export_sets(cfg, data, "single")
    spec = spec_dict(cfg, single, data, "traction-loss detector (seed 001): GRU over 20 x 29 features at 20 Hz, "
                     "GRIP + 5 event types", {})
    return _export(single, b.paths["single"], spec, calib, parity, evaluate_single, b.provenance, b.progress,
                   cfg).manifest


def _build_stage1(b: _Build) -> tuple[Trained, float, dict[str, Any]]:
    """Stage 1, event or not, and its P(EVENT) threshold tuned on validation: (model, threshold, manifest)."""
    cfg, data = b.cfg, b.data
    x1, y1, x1_val, y1_val = role_split(data, "stage1")
    stage1 = train_classifier("traction_stage1", cfg, x1, y1, x1_val, y1_val, STAGE1_CLASSES, b.norm, b.progress)
    p_val = softmax(torch_logits(stage1, data.x_val))[:, 1]
    threshold, sweep = tune_threshold(p_val, y1_val.astype(bool), cfg.thresholds)
    b.progress(f"[two-stage] threshold {threshold:.2f} (validation score detection − 2·FP)")
    y1_test = (data.y_test != 0).astype(np.int64)

    def evaluate_stage1(models: Mapping[str, Any]) -> dict[str, Any]:
        per = {"torch_fp32": softmax(torch_logits(stage1, data.x_test))[:, 1]}
        for file, model in models.items():
            per[file] = softmax(runtime_logits(model, data.x_test))[:, 1]
        return {"set": "held-out scenarios", "threshold": threshold,
                "models": {k: classification_report((p >= threshold).astype(np.int64), y1_test, STAGE1_CLASSES)
                           for k, p in per.items()}}

    calib1, parity1 = export_sets(cfg, data, "stage1")
    spec1 = spec_dict(cfg, stage1, data, "traction-loss detector, two-stage GRU, stage 1: GRIP or EVENT",
                      {"two_stage": {"role": "stage1", "threshold": threshold, "threshold_on": "softmax P(EVENT)",
                                     "stage2_bundle": BUNDLES["stage2"], "validation_sweep": sweep}})
    result = _export(stage1, b.paths["stage1"], spec1, calib1, parity1, evaluate_stage1, b.provenance, b.progress,
                     cfg)
    return stage1, threshold, result.manifest


def _build_stage2(b: _Build, stage1: Trained, threshold: float) -> dict[str, Any]:
    """Stage 2, which event (trained on event windows only); its bundle carries the two-stage figures."""
    from edge.runtime import load
    from hil_sim.scenarios.traction import CLASSES, EVENT_CLASSES

    cfg, data = b.cfg, b.data
    stage2 = train_classifier("traction_stage2", cfg, *role_split(data, "stage2"), EVENT_CLASSES, b.norm, b.progress)

    def evaluate_stage2(models: Mapping[str, Any]) -> dict[str, Any]:
        ev_te = data.y_test != 0
        per: dict[str, Any] = {}
        s1 = {"torch_fp32": torch_logits(stage1, data.x_test)}
        s2 = {"torch_fp32": torch_logits(stage2, data.x_test)}
        for file, model in models.items():
            s2[file] = runtime_logits(model, data.x_test)
            with load(b.paths["stage1"], artifact=file) as m1:
                s1[file] = runtime_logits(m1, data.x_test)
        for k in s2:
            pred = two_stage_predict(s1[k], s2[k], threshold)
            report = classification_report(pred, data.y_test, CLASSES, data.test_run)
            base = b.single_preds.get(k)
            if base is not None:
                fn1 = int(np.sum((data.y_test != 0) & (base == 0)))
                report["single_stage_false_negatives"] = fn1
                report["false_negative_change"] = (report["false_negatives"] - fn1) / fn1 if fn1 else None
            report["stage2_alone_on_event_windows"] = classification_report(
                np.argmax(s2[k][ev_te], axis=1), data.y_test[ev_te] - 1, EVENT_CLASSES)
            per[k] = report
        return {"set": "held-out scenarios; two-stage pipeline = stage1 bundle (same artifact file) + this bundle",
                "threshold": threshold, "classes": list(CLASSES), "models": per, "seed_figures": SEED_FIGURES}

    calib2, parity2 = export_sets(cfg, data, "stage2")
    spec2 = spec_dict(cfg, stage2, data, "traction-loss detector, two-stage GRU, stage 2: which event",
                      {"two_stage": {"role": "stage2", "stage1_bundle": BUNDLES["stage1"], "threshold": threshold}})
    return _export(stage2, b.paths["stage2"], spec2, calib2, parity2, evaluate_stage2, b.provenance,
                   b.progress, cfg).manifest


# --------------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------------


def results_table(manifests: Mapping[str, Mapping[str, Any]]) -> str:
    """Markdown: held-out accuracy, macro F1, mean TTD, false negatives per model and artifact."""
    rows = ["| model | artifact | accuracy | macro F1 | mean TTD s | events detected | false negatives | FN change vs single |",
            "|---|---|---:|---:|---:|---:|---:|---:|"]
    for key, title in (("single", "single-stage GRU"), ("stage2", "two-stage GRU")):
        if key not in manifests:
            continue
        ev = manifests[key]["training"]["evaluation"]["models"]
        for art in ("torch_fp32", "model.onnx", "model_int8.onnx", "model_fp32.tflite", "model_int8.tflite"):
            if art not in ev:
                continue
            m = ev[art]
            ttd = m["time_to_detect"]
            change = m.get("false_negative_change")
            mean_ttd = "-" if ttd["mean_s"] is None else f"{ttd['mean_s']:+.3f}"
            rows.append(f"| {title} | {art} | {m['accuracy']:.4f} | {m['macro_f1']:.3f} | "
                        f"{mean_ttd} | {ttd['detected']}/{ttd['events']} | {m['false_negatives']} | "
                        f"{'' if change is None else f'{change:+.1%}'} |")
    s = SEED_FIGURES
    rows.append(f"| seed 001 GRU (controls omitted) | | {s['accuracy']:.4f} | {s['macro_f1']:.3f} | {s['mean_ttd_s']:+.3f} | "
                f"| | > −20 % (two-stage) |")
    return "\n".join(rows)


def _cross_car(models_dir: str, json_path: str | None, say: Callable[[str], None]) -> int:
    from export.recipes.traction_cross_car import cross_car_table, detectors_in, evaluate_cars
    from hil_sim.scenarios.traction import cross_car_set

    if not detectors_in(Path(models_dir)):
        raise EdgeValueError(f"--cross-car needs traction bundles in {models_dir} ({BUNDLES['single']}, or "
                             f"{BUNDLES['stage1']} with {BUNDLES['stage2']}); found none: build them first (--out-dir)")
    report = evaluate_cars(models_dir, cross_car_set(), progress=say)
    if json_path:
        Path(json_path).write_text(json.dumps(jsonable(report), indent=1, sort_keys=True))
    print(cross_car_table(report))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from export.recipes.cli import (
        add_build_flags,
        add_from_log_flags,
        add_requantize_flag,
        configure,
        progress_printer,
        requantize_each,
    )

    parser = argparse.ArgumentParser(prog="python -m export.recipes.traction_loss", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out-dir", default="models", help="directory for the three bundles")
    add_build_flags(parser, tiny_help="one run per scenario, a tiny GRU (tests, smoke runs)", table_metavar="DIR",
                    table_help="print the results table of existing bundles in DIR and exit")
    parser.add_argument("--cross-car", metavar="DIR",
                        help="evaluate the bundles in DIR on other cars (in-family and held-out), print the table, exit")
    parser.add_argument("--json", metavar="PATH", help="with --cross-car: also write the full report here")
    add_requantize_flag(parser)
    add_from_log_flags(parser)
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    if args.requantize:  # one simulation for the bundles of one config
        return requantize_each(args.requantize, functools.partial(requantize, datasets={}), args.quiet)
    if args.cross_car:
        return _cross_car(args.cross_car, args.json, progress_printer(args.quiet))
    if args.table:
        from edge.bundle import read_bundle

        found = {k: read_bundle(Path(args.table) / v).manifest.raw for k, v in BUNDLES.items()
                 if (Path(args.table) / v).exists()}
        if not found:
            raise EdgeValueError(f"no traction bundles ({', '.join(BUNDLES.values())}) in {args.table}")
        print(results_table(found))
        return 0
    cfg = RecipeConfig.tiny() if args.tiny else RecipeConfig()
    command = configure(cfg, args, "export.recipes.traction_loss", "--out-dir", str(args.out_dir))
    result = build(cfg, args.out_dir, progress=progress_printer(args.quiet), command=command)
    print(results_table(result.manifests))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
