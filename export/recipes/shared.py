"""What the recipes share between their data and their bundle (the command line they share is
:mod:`export.recipes.cli`).

- :func:`jsonable` — a recipe's configuration (grids keyed by numbers or tuples, numpy scalars) in
  the JSON form its manifest's provenance records.
- :class:`SplitData` — the training / validation arrays, the held-out evaluation sets and the
  dataset's description, as the regression recipes build them.
- :func:`train_regression` — seeded, single-threaded training of a regression module on normalised
  inputs and targets (:func:`export.train.fit`), returned as an :class:`export.train.Trained`.
- :func:`calibration_picks`, :func:`parity_samples` — which rows calibrate the INT8 artifacts and
  which ones (never calibrated on) measure their parity.
- :func:`calibration_rows`, :func:`split_export_sets` — the calibration and parity sets of the
  recipes that split runs into training and validation arrays the same way (van, EV brake).
- :func:`recipe_provenance`, :func:`recipe_options`, :func:`export_trained` — the provenance block,
  the export options sized to the sets, and the export itself with the trained weights as safetensors.
- :func:`config_from_record`, :func:`requantize_recipe` — a recipe's configuration read back from a
  bundle's provenance, and a bundle's INT8 ONNX artifact rebuilt over the export's own sets,
  regenerated from that configuration without training (:mod:`export.requantize`).
- :class:`FromLogConfig`, :class:`SimulatedConfig` — the configuration fields the vehicle recipes
  share: the recordings they train on (``--from-log``) and the seeds and threads of a simulating recipe.
- :class:`RegressionRecipe` — the build (data → training → export → metrics) and the re-quantisation
  of a regression recipe (van, EV brake, hybrid), from the recipe's own steps.

Example::

    trained = train_regression(make_module, data, threads=1, torch_seed=0, norm="standard", history_digits=7,
                               progress=print, epochs=60, lr=2e-3, batch_size=512, one_cycle=True)
    rows = calibration_picks(np.random.default_rng(1), len(data.x_train), 1500, (data.x_train, data.y_train))
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from export.train import Trained


def jsonable(obj: Any) -> Any:
    """Mappings with string keys (tuple keys joined with '/'), tuples as lists, numpy scalars as
    Python numbers; everything else as it is."""
    if isinstance(obj, Mapping):
        return {("/".join(map(str, k)) if isinstance(k, tuple) else str(k)): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


@dataclasses.dataclass
class SplitData:
    """Physical-unit arrays of a regression recipe: training and validation inputs and targets, the
    held-out evaluation sets (what they hold is the recipe's) and the dataset's description for the
    manifest (``info``)."""

    x_train: np.ndarray
    y_train: np.ndarray
    x_val: np.ndarray
    y_val: np.ndarray
    evaluation: dict[str, Any]
    info: dict[str, Any]


def train_regression(make_module: Callable[[], Any], data: SplitData, *, threads: int, torch_seed: int, norm: str,
                     history_digits: int, progress: Callable[[str], None], **fit_kwargs: Any) -> Trained:
    """``make_module()`` trained on ``norm``-normalised (``standard`` or ``minmax``) inputs and targets
    with MSE (:func:`export.train.fit`, ``fit_kwargs`` passed on), keeping the epoch with the lowest
    validation loss. torch is seeded before the module is made, and that stream is kept."""
    import torch

    from export.train import apply_normalisation, fit, fit_normalisation

    torch.set_num_threads(threads)
    torch.manual_seed(torch_seed)
    norm_x, norm_y = fit_normalisation(data.x_train, norm), fit_normalisation(data.y_train, norm)
    xt = apply_normalisation(data.x_train, norm_x)
    yt = apply_normalisation(data.y_train, norm_y)
    xv = apply_normalisation(data.x_val, norm_x)
    yv = apply_normalisation(data.y_val, norm_y)
    module = make_module()
    fitted = fit(module, xt, yt, x_val=xv, y_val=yv, seed=torch_seed, seed_torch=False, keep_best=True,
                 progress=progress, **fit_kwargs)
    history = {"loss": [round(v, history_digits) for v in fitted.loss],
               "val_loss": [round(v, history_digits) for v in fitted.val_loss]}
    return Trained(module, norm_x, norm_y, history, fitted.best_epoch, fitted.seconds)


def calibration_picks(rng: np.random.Generator, n: int, samples: int, extremes_of: Sequence[np.ndarray]) -> np.ndarray:
    """Sorted row indices: ``samples`` random rows of ``n`` plus, for each array in ``extremes_of``
    (rows on axis 0, features on axis 1), the rows holding each feature's minimum and maximum. INT8
    clips outside the calibration range, so the extremes must be in it."""
    pick = set(rng.choice(n, min(samples, n), replace=False).tolist())
    for a in extremes_of:
        pick |= set(np.argmin(a, axis=0).tolist()) | set(np.argmax(a, axis=0).tolist())
    return np.sort(np.fromiter(pick, dtype=int))


def parity_samples(rng: np.random.Generator, x_val: np.ndarray, rest: np.ndarray, samples: int,
                   from_validation: bool) -> np.ndarray:
    """The parity set (artifact vs torch) from rows the calibration did not see: half from the
    validation runs (``from_validation``), the rest from ``rest`` (training rows outside the
    calibration set), each drawn at random and kept in order."""
    half = samples // 2 if from_validation else 0
    return np.concatenate([
        x_val[np.sort(rng.choice(len(x_val), min(half, len(x_val)), replace=False))],
        rest[np.sort(rng.choice(len(rest), min(samples - half, len(rest)), replace=False))],
    ])


def calibration_rows(cfg: Any, data: SplitData) -> np.ndarray:
    """The training rows that calibrate the INT8 artifacts: ``cfg.calibration_samples`` random rows
    (seed ``cfg.split_seed + 1``) plus every feature's and target's extreme rows (INT8 clips outside
    the calibration range, so the extremes must be in it)."""
    return calibration_picks(np.random.default_rng(cfg.split_seed + 1), len(data.x_train), cfg.calibration_samples,
                             (data.x_train, data.y_train))


def split_export_sets(cfg: Any, data: SplitData,
                      input_name: str) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(calibration, parity) float32 inputs by input name: the :func:`calibration_rows`, and
    ``cfg.parity_samples`` rows the calibration did not see (:func:`parity_samples`, seed
    ``cfg.split_seed + 2``): validation rows and the training rows outside the calibration set."""
    rows = calibration_rows(cfg, data)
    rest = np.delete(data.x_train, rows, axis=0)
    parity = parity_samples(np.random.default_rng(cfg.split_seed + 2), data.x_val, rest, cfg.parity_samples,
                            cfg.parity_from_validation)
    return {input_name: data.x_train[rows].astype(np.float32)}, {input_name: parity.astype(np.float32)}


def recipe_provenance(module: str, command: str, config: Mapping[str, Any], seeds: Mapping[str, int],
                      dataset_sha256: str, git_revision: str | None) -> dict[str, Any]:
    """The recipe's part of the manifest's provenance: how to rebuild the bundle."""
    return {"command": command, "recipe": {"module": module, "config": config}, "seeds": dict(seeds),
            "dataset_sha256": dataset_sha256, "git_revision": git_revision}


def recipe_options(calibration_samples: int, parity_samples: int, gates: Any = None,
                   calibration_clip: float | None = None):
    """Export options that take every calibration sample given and accept small sets (tiny recipes);
    ``calibration_clip``: :attr:`export.ExportOptions.calibration_clip`."""
    from export import ExportOptions, Gates

    return ExportOptions(max_calibration_samples=calibration_samples,
                         min_calibration_samples=min(32, calibration_samples),
                         min_eval_samples=min(16, parity_samples), gates=gates if gates is not None else Gates(),
                         calibration_clip=calibration_clip)


def export_trained(module: Any, weights_name: str, spec: Mapping[str, Any], calibration: Mapping[str, np.ndarray],
                   evaluation: Mapping[str, np.ndarray], out: str | Path, *, keep: str | Path | None = None,
                   **export_kwargs: Any):
    """Save ``module``'s weights as ``weights_name`` (safetensors; in ``keep`` when given, else a
    temporary directory) and export the bundle from them (:func:`export.export_bundle`)."""
    from safetensors.torch import save_file

    from export import export_bundle

    with tempfile.TemporaryDirectory(prefix=f"{Path(weights_name).stem}-") as tmp:
        wdir = Path(keep) if keep is not None else Path(tmp)
        wdir.mkdir(parents=True, exist_ok=True)
        weights = wdir / weights_name
        save_file({k: v.contiguous() for k, v in module.state_dict().items()}, str(weights))
        return export_bundle(module, spec, calibration, out, weights=weights, evaluation=evaluation, **export_kwargs)


def config_from_record(config_class: Any, record: Mapping[str, Any], **fields: Any) -> Any:
    """``config_class`` (a recipe's config dataclass) from the JSON its ``to_dict`` wrote into a bundle's
    provenance: lists back to tuples where the field is a tuple, entries that are no field (derived
    ones) dropped, ``fields`` (the recipe's own inverse of what it wrote out differently) taking
    precedence. A field the record lacks (added after the export) keeps its default."""
    known = {f.name: f for f in dataclasses.fields(config_class)}
    kwargs = {}
    for name, value in record.items():
        if name in known:
            is_tuple = str(known[name].type).startswith("tuple") and isinstance(value, list)
            kwargs[name] = tuple(value) if is_tuple else value
    return config_class(**{**kwargs, **fields})


def requantize_recipe(path: str | Path, module: str, config_of: Callable[[Mapping[str, Any]], Any],
                      export_sets: Callable[[Any], tuple[Mapping[str, np.ndarray], Mapping[str, np.ndarray]]], *,
                      progress: Callable[[str], None] = lambda _m: None) -> Path:
    """Rebuild ``path``'s INT8 ONNX artifact with the current quantisation scheme from its own FP32 ONNX
    (:func:`export.requantize.requantize_bundle`, which also checks the evaluation set is the export's),
    over ``export_sets(cfg)``: the recipe's (calibration, evaluation) arrays by input name (``labels``
    with them for a classifier), as its build passes them to the export, regenerated without training.
    ``cfg = config_of(recorded)`` from the config the bundle's provenance records for ``module``; it must
    write that record back (:func:`jsonable` of ``cfg.to_dict()``) and give the recorded number of
    calibration samples, else nothing is written. Returns the path written (in place)."""
    from edge.bundle import read_bundle
    from export.data import load_samples
    from export.errors import SpecError, StageError
    from export.requantize import INT8_ONNX, requantize_bundle, spec_from_manifest

    manifest = read_bundle(path).manifest
    recipe = manifest.raw.get("provenance", {}).get("recipe")
    if not isinstance(recipe, Mapping) or recipe.get("module") != module:
        raise SpecError(f"{path} was not built by {module}: its provenance records the recipe {recipe!r:.120}")
    recorded = recipe["config"]
    cfg = config_of(recorded)
    rebuilt = json.loads(json.dumps(jsonable(cfg.to_dict())))
    differ = sorted(k for k in recorded if rebuilt.get(k) != recorded[k])
    if differ:
        raise SpecError(f"{path}: the recorded config does not read back into {type(cfg).__name__} "
                        f"(entries {differ} differ): cannot regenerate the export's data")
    added = sorted(set(rebuilt) - set(recorded))
    if added:
        progress(f"[requantize] {Path(path).name}: not recorded at export, taken at their defaults: "
                 + ", ".join(f"{k}={rebuilt[k]!r}" for k in added))
    calibration, evaluation = export_sets(cfg)
    spec = spec_from_manifest(manifest)
    calib, evalset = load_samples(calibration, spec, "calibration"), load_samples(evaluation, spec, "evaluation")
    entry = next((a for a in manifest.raw.get("artifacts", []) if a.get("file") == INT8_ONNX), {})
    want = entry.get("quantisation", {}).get("calibration_samples")
    if want is not None and want != len(calib):
        raise StageError("requantize", f"the regenerated calibration set has {len(calib)} samples, the export's had "
                                       f"{want}: it is not the export's data")
    return requantize_bundle(path, calib, evalset, progress=progress)


@dataclasses.dataclass
class FromLogConfig:
    """The recordings a vehicle recipe trains on (``--from-log LOG...``, ``--no-sim``): ``from_log``
    the recordings / CAN logs (:mod:`export.from_log`, features and targets through each one's
    mapping), ``simulate`` False to train on them alone (the held-out sets stay simulated),
    ``log_segment_s`` the length of the pieces the logs' gap-free stretches are cut into (the
    validation split holds whole pieces out: shorter pieces interleave it with training in a short log)."""

    from_log: tuple[str, ...] = ()
    simulate: bool = True
    log_segment_s: float = 5.0

    def check_training_source(self) -> None:
        """Refuse a config with nothing to train on (no simulation and no recording)."""
        from edge.errors import EdgeValueError

        if not self.simulate and not self.from_log:
            raise EdgeValueError("nothing to train on: simulate=False needs from_log (recordings or CAN logs): pass "
                                 "--from-log LOG..., or drop --no-sim")

    def logged_source(self, targets: Sequence[str]) -> list[str]:
        """The dataset description's part for the recordings (none without ``from_log``)."""
        return [f"recorded CAN logs {list(self.from_log)} through their mappings (targets {list(targets)})"] \
            if self.from_log else []


@dataclasses.dataclass
class SimulatedConfig(FromLogConfig):
    """A simulating recipe's seeds (the training runs' sensor noise, the held-out runs' own noise draw,
    the run-wise split and calibration draws, torch's initial weights and batch order), torch's
    threads and the recordings it trains on too (:class:`FromLogConfig`)."""

    noise_seed: int = 1
    eval_noise_seed: int = 2
    split_seed: int = 0
    torch_seed: int = 0
    threads: int = 1

    def seeds(self) -> dict[str, int]:
        """The seeds as the manifest's provenance records them."""
        return {"noise": self.noise_seed, "evaluation_noise": self.eval_noise_seed, "split": self.split_seed,
                "torch": self.torch_seed}


def int8_gates(cfg: Any) -> Any:
    """The export's :class:`export.Gates` of a recipe whose config says what INT8 may add: within
    ``cfg.int8_rmse_rel`` (RMS) and ``cfg.int8_max_abs_rel`` (peak) of each output's std."""
    from export import Gates

    return Gates(int8_rmse_rel=cfg.int8_rmse_rel, int8_max_abs_rel=cfg.int8_max_abs_rel)


@dataclasses.dataclass
class RegressionRecipe:
    """One regression recipe's steps, and its :meth:`build` and :meth:`requantize` from them.

    ``module`` the recipe's module (``export.recipes.x``, recorded in the provenance); ``config_class``
    its config (``from_record``, ``to_dict``); ``weights_name`` the safetensors file; ``input_name``
    the model's input; ``build_datasets(cfg, progress)`` → :class:`SplitData` (its ``info`` holds the
    dataset digest under ``digest_key``); ``train(cfg, data, progress)`` → :class:`~export.train.Trained`;
    ``export_sets(cfg, data)`` → (calibration, parity); ``spec_dict(cfg, trained, data)``;
    ``evaluator(cfg, trained, data)`` → the export's ``evaluate(models)``; ``seeds(cfg)`` the provenance's
    seeds; ``gates(cfg)`` the export's :class:`export.Gates` (None: the default gates);
    ``command_words(cfg)`` the recipe's options before ``--out`` in the default command line.
    A recipe module names them once (``RECIPE = RegressionRecipe(...)``, ``build = RECIPE.build``).
    """

    module: str
    config_class: Any
    weights_name: str
    input_name: str
    build_datasets: Callable[[Any, Callable[[str], None]], SplitData]
    train: Callable[[Any, SplitData, Callable[[str], None]], Trained]
    export_sets: Callable[[Any, SplitData], tuple[dict[str, np.ndarray], dict[str, np.ndarray]]]
    spec_dict: Callable[[Any, Trained, SplitData], dict[str, Any]]
    evaluator: Callable[[Any, Trained, SplitData], Callable[[Mapping[str, Any]], dict[str, Any]]]
    seeds: Callable[[Any], Mapping[str, int]]
    digest_key: str = "sha256"
    gates: Callable[[Any], Any] = lambda _cfg: None
    command_words: Callable[[Any], Sequence[str]] = lambda _cfg: ()

    def build(self, cfg: Any, out: str | Path, *, progress: Callable[[str], None] = lambda _m: None,
              command: str | None = None, keep: str | Path | None = None):
        """Data → training → export → metrics; returns the :class:`export.ExportResult`. ``command``: the
        command line recorded in the provenance (default ``python -m MODULE [command_words] --out OUT``);
        ``keep``: a directory to keep the trained weights (safetensors) in."""
        import torch  # noqa: F401  (fail early, before minutes of simulation, when the export extra is missing)

        from export.provenance import git_revision

        t0 = time.perf_counter()
        revision = git_revision()  # now, before this run's own output makes the work tree look dirty
        data = self.build_datasets(cfg, progress)
        trained = self.train(cfg, data, progress)
        calib, parity = self.export_sets(cfg, data)
        command = command or " ".join(["python", "-m", self.module, *self.command_words(cfg), "--out", str(out)])
        provenance = recipe_provenance(self.module, command, cfg.to_dict(), self.seeds(cfg), data.info[self.digest_key],
                                       revision)
        options = recipe_options(len(calib[self.input_name]), len(parity[self.input_name]), self.gates(cfg),
                                 calibration_clip=getattr(cfg, "calibration_clip_sigma", None))
        result = export_trained(trained.module, self.weights_name, self.spec_dict(cfg, trained, data), calib, parity,
                                out, keep=keep, options=options, progress=progress, provenance=provenance,
                                evaluate=self.evaluator(cfg, trained, data))
        progress(f"[recipe] done in {time.perf_counter() - t0:.0f} s")
        return result

    def requantize(self, path: str | Path, *, progress: Callable[[str], None] = lambda _m: None) -> Path:
        """Rebuild ``path``'s INT8 ONNX artifact with the current scheme from its own FP32 ONNX over the
        ``export_sets`` of the data made again from the config the bundle records (no training;
        :func:`requantize_recipe`)."""
        return requantize_recipe(path, self.module, self.config_class.from_record,
                                 lambda cfg: self.export_sets(cfg, self.build_datasets(cfg, progress)),
                                 progress=progress)
