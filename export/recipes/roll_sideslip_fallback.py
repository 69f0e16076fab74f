"""Choose the van app's sideslip fallback (issue 16, item 3) on training-family data only.

``python -m export.recipes.roll_sideslip_fallback models/roll_sideslip.edgebundle --cache DIR [--json OUT]``

The van app publishes the single-track Kalman filter's sideslip instead of the network's while the
filter's averaged normalised innovation squared (NIS) stays under a threshold
(:class:`edge.apps.vehicle_baselines.SideslipFallback`). This picks that threshold and the averaging
time on data that no test uses:

- **vehicles**: ``SELECTION_VEHICLES`` draws from
  :data:`~hil_sim.scenarios.vehicle_family.TRAINING_FAMILY` with seed :data:`SELECTION_DRAW_SEED`
  (the training draws use 16, the cross-vehicle test's in-family draws 1016, the hybrid's after 16);
- **manoeuvres**: the recipe's training grid for family vehicles (``FAMILY_TABLE``: DLCs, J-turns and
  sine steering on μ 0.3 / 0.5 / 1.0 and 0.5 / 0.85), never the cross-vehicle test's four held-out
  manoeuvres; stable runs only, as the training; sensor noise ``DEFAULT_SENSOR_NOISE`` (seed
  :data:`SELECTION_NOISE_SEED` + vehicle index);
- **the network**: the bundle's INT8 artifact through ``edge.runtime``; the filter and its NIS from the
  device's own code (:func:`edge.apps.vehicle_baselines.baselines_over_runs`).

- **the in-family constraint**: the project's ``VAN`` (the bundle's own vehicle) on the same grid, a
  fresh noise draw (seed :data:`VAN_NOISE_SEED`) of runs the network was trained on: issue 16 forbids
  making the in-family figures worse, and the drawn vehicles alone cannot see that.

Criterion, per candidate (threshold, averaging time): the mean over the drawn vehicles' runs of the
fallback's sideslip RMSE divided by the better of the network's and the filter's on that run (1.0: it
always picked the better one; every run counts the same, so the long low-μ J-turns do not outweigh the
DLCs), among the candidates that keep the VAN's runs no worse than the network alone on average
(mean per-run RMSE ratio to the network ≤ :data:`VAN_MAX_RATIO`). The lowest wins; the chosen values are
written into :mod:`edge.apps.vehicle_baselines` by hand, with this command's figures in models/README.md.

History (models/README.md): the first choice had no VAN constraint and chose 0.7 / 0.5 s; on the
cross-vehicle test it moved the VAN's DLC 65 km/h sideslip 0.082 → 0.302°. The constraint was added
after seeing that, so the cross-vehicle figures of the second choice are not blind to it.
"""

from __future__ import annotations

import json
import os
from typing import Any, Mapping, Sequence

import numpy as np

#: The seeds nobody else uses: the draws of the selection vehicles, and their sensor noise (+ index).
SELECTION_DRAW_SEED = 2716
SELECTION_NOISE_SEED = 2717
SELECTION_VEHICLES = 4
VAN_NOISE_SEED = 2799
#: The in-family constraint: on the VAN's runs, the fallback's mean per-run sideslip RMSE / the network's.
VAN_MAX_RATIO = 1.0
#: The candidates searched: averaging time constants (s) and NIS thresholds (the NIS of a 2-measurement
#: filter whose model holds averages 2 when its noise figures are right; the filter's are generous).
TIME_CONSTANTS_S = (0.25, 0.5, 1.0)
THRESHOLDS = (0.03, 0.04, 0.05, 0.06, 0.08, 0.1, 0.12, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.7, 1.0, 2.0)


def selection_vehicles() -> list[Any]:
    """The drawn vehicles (VehicleParams) the choice is made on, named ``fallback_select_{i}``."""
    from hil_sim.scenarios.vehicle_family import TRAINING_FAMILY

    rng = np.random.default_rng(SELECTION_DRAW_SEED)
    return [TRAINING_FAMILY.draw(rng, f"fallback_select_{i}") for i in range(SELECTION_VEHICLES)]


def selection_runs(cfg: Any, vehicle: Any, index: int, cache: str | None, noise_seed: int | None = None) -> dict[str, np.ndarray]:
    """The vehicle's stable runs of the family grid with sensor noise (seed ``noise_seed``, default
    :data:`SELECTION_NOISE_SEED` + ``index``), cached as ``.npz`` in ``cache``."""
    from export.recipes.roll_sideslip import FAMILY_TABLE
    from hil_sim.scenarios.dataset import load_npz, save_npz
    from hil_sim.scenarios.van import add_sensor_noise, family_dataset

    seed = SELECTION_NOISE_SEED + index if noise_seed is None else noise_seed
    path = os.path.join(cache, f"{vehicle.name}-{SELECTION_DRAW_SEED}-{seed}.npz") if cache else None
    if path and os.path.exists(path):
        return load_npz(path)
    clean = family_dataset([vehicle], FAMILY_TABLE, cfg.rate_hz, 1.0)
    noisy = add_sensor_noise(clean, cfg.noise, seed=seed)
    if path:
        os.makedirs(cache, exist_ok=True)
        save_npz(noisy, path)
    return noisy


def main(argv: Sequence[str] | None = None) -> int:
    from export.recipes.cli import selection_parser

    args = selection_parser("export.recipes.roll_sideslip_fallback", __doc__,
                            "the roll_sideslip bundle ('-': only simulate the runs into --cache)",
                            "keep the simulated runs here (.npz) and reuse them").parse_args(argv)
    from export.recipes.roll_sideslip import RecipeConfig

    cfg = RecipeConfig()
    from hil_sim.plants.vehicle import VAN

    for i, vehicle in enumerate(selection_vehicles()):
        data = selection_runs(cfg, vehicle, i, args.cache)
        print(f"[fallback] {vehicle.name}: {len(np.unique(data['run']))} runs, {len(data['run'])} rows", flush=True)
    data = selection_runs(cfg, VAN, -1, args.cache, VAN_NOISE_SEED)
    print(f"[fallback] {VAN.name} (the constraint): {len(np.unique(data['run']))} runs", flush=True)
    if args.bundle == "-":
        return 0
    report = choose(args.bundle, args.cache, progress=lambda m: print(m, flush=True))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    print(json.dumps(report["chosen"], indent=1))
    return 0


def _per_run_rmse(pred: np.ndarray, truth: np.ndarray, run: np.ndarray) -> np.ndarray:
    """Sideslip RMSE (degrees) of each run, in the order of ``np.unique(run)``."""
    runs, index = np.unique(run, return_inverse=True)
    sq = np.bincount(index, (pred - truth) ** 2, len(runs)) / np.bincount(index, minlength=len(runs))
    return np.degrees(np.sqrt(sq))


def vehicle_figures(cfg: Any, model: Any, data: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """One vehicle's rows scored as the recipe scores them (windows full): per run the network's and the
    filter's sideslip RMSE, and per averaging time the filter's NIS mean, the filter's and the network's
    sideslip on the scored rows (rad)."""
    from edge.apps.vehicle_baselines import baselines_over_runs
    from export.recipes.roll_sideslip import feature_names, model_rows, nominal_baselines, raw_signals, residual_base
    from export.recipes.roll_sideslip_cross import _run_model

    names = feature_names(cfg)
    x, ready = model_rows(names, raw_signals(cfg, data), data["run"])
    network = (_run_model(model, x[ready]) + residual_base(cfg, names, x[ready]))[:, 1]
    b = nominal_baselines(cfg)
    nis_mean = {}
    for tau in TIME_CONSTANTS_S:
        base = baselines_over_runs(b.constants, b.dt_s, data["run"], data, nis_time_constant_s=tau)
        nis_mean[tau] = base["kf_nis"]["nis_mean"][ready]
    kf = base["sideslip"]["single_track_kf"][ready]  # the filter's sideslip does not depend on the averaging
    return {"run": np.asarray(data["run"])[ready], "truth": np.asarray(data["true_sideslip_rad"])[ready],
            "network": network, "kf": kf, "nis_mean": nis_mean}


def score_candidates(figures: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Every (averaging time, threshold) on the pooled vehicles' runs: the criterion of the module
    docstring (``mean_ratio``), the mean per-run RMSE ratio to the network alone (``ratio_to_network``),
    the runs where the fallback is no worse than the better of the two (``runs_at_best``, within 1 %),
    the rows on the baseline, and the same for the network alone and the filter alone."""
    from edge.apps.vehicle_baselines import SideslipFallback

    truth = np.concatenate([f["truth"] for f in figures])
    run = np.concatenate([f["run"] + 100_000 * i for i, f in enumerate(figures)])
    network, kf = np.concatenate([f["network"] for f in figures]), np.concatenate([f["kf"] for f in figures])
    net_rmse, kf_rmse = _per_run_rmse(network, truth, run), _per_run_rmse(kf, truth, run)
    best = np.minimum(net_rmse, kf_rmse)

    def row(pred: np.ndarray, on_baseline: float, **what: Any) -> dict[str, Any]:
        rmse = _per_run_rmse(pred, truth, run)
        return {**what, "mean_ratio": float(np.mean(rmse / best)), "ratio_to_network": float(np.mean(rmse / net_rmse)),
                "runs_at_best": int(np.sum(rmse <= 1.01 * best)),
                "runs_beating_network": int(np.sum(rmse < net_rmse)), "runs": len(best),
                "rows_on_baseline": float(on_baseline), "pooled_rmse_deg": float(np.degrees(np.sqrt(np.mean(
                    (pred - truth) ** 2))))}
    out = [row(network, 0.0, time_constant_s=None, threshold=None, what="network alone"),
           row(kf, 1.0, time_constant_s=None, threshold=None, what="Kalman filter alone")]
    for tau in TIME_CONSTANTS_S:
        nis = np.concatenate([f["nis_mean"][tau] for f in figures])
        for threshold in THRESHOLDS:
            pred, source = SideslipFallback(threshold).choose(network, kf, nis)
            out.append(row(pred, float(np.mean(source)), time_constant_s=tau, threshold=threshold, what="fallback"))
    return out


def choose(bundle: str, cache: str | None, progress: Any = lambda _m: None) -> Mapping[str, Any]:
    """The candidates scored on the selection vehicles and the VAN, and the one chosen (module docstring)."""
    import edge.runtime
    from edge.bundle import read_bundle
    from export.recipes.roll_sideslip import RecipeConfig
    from hil_sim.plants.vehicle import VAN

    cfg = RecipeConfig.from_record(read_bundle(bundle).manifest.raw["provenance"]["recipe"]["config"])
    model = edge.runtime.load(bundle, artifact="model_int8.tflite", num_threads=1)
    figures = []
    for i, vehicle in enumerate(selection_vehicles()):
        figures.append(vehicle_figures(cfg, model, selection_runs(cfg, vehicle, i, cache)))
        progress(f"[fallback] {vehicle.name}: scored")
    van = score_candidates([vehicle_figures(cfg, model, selection_runs(cfg, VAN, -1, cache, VAN_NOISE_SEED))])
    candidates = score_candidates(figures)
    for c, v in zip(candidates, van, strict=True):
        c["van"] = {k: v[k] for k in ("ratio_to_network", "mean_ratio", "rows_on_baseline", "pooled_rmse_deg")}
    fallbacks = [c for c in candidates if c["what"] == "fallback" and c["van"]["ratio_to_network"] <= VAN_MAX_RATIO]
    chosen = min(fallbacks, key=lambda c: c["mean_ratio"]) if fallbacks else None
    return {"bundle": str(bundle), "draw_seed": SELECTION_DRAW_SEED, "noise_seed": SELECTION_NOISE_SEED,
            "van_noise_seed": VAN_NOISE_SEED, "vehicles": [v.name for v in selection_vehicles()],
            "candidates": candidates, "chosen": chosen}


if __name__ == "__main__":
    raise SystemExit(main())
