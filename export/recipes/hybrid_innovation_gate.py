"""Choose the hybrid estimator's innovation gate (issue 16, item 5) on training-family validation draws only.

``python -m export.recipes.hybrid_innovation_gate models/hybrid_estimator.edgebundle --cache DIR [--json OUT]``

The hybrid app weighs the network's correction by the smaller of two gates
(:mod:`edge.apps.hybrid_gates`): the kinematic :class:`~edge.apps.hybrid_gates.ConsistencyGate`
and the :class:`~edge.apps.hybrid_gates.InnovationGate`, a smoothstep of the single-track
observer's averaged normalised innovation squared (NIS). This picks the innovation gate's averaging
time and its NIS ranges (per quantity) on data that no test and no other choice uses:

- **vehicles**: :data:`SELECTION_VEHICLES` draws of
  :data:`~hil_sim.scenarios.vehicle_family.TRAINING_FAMILY` with seed :data:`SELECTION_DRAW_SEED`
  (the training draws and the cross-vehicle test's in-family vehicles use 16, the consistency gate's
  choice 1616, the van fallback's 2716): never trained on, never a held-out vehicle;
- **manoeuvres**: :func:`~hil_sim.scenarios.hybrid.cross_vehicle_manoeuvres` of each drawn vehicle
  (as the consistency gate was chosen), with their own sensor noise (seed :data:`SELECTION_NOISE_SEED`
  + 1000·vehicle + 10·manoeuvre): new vehicles, so none of them is one of the cross-vehicle test's runs;
- **the network**: the bundle's FP32 ONNX and INT8 TFLite artifacts through ``edge.runtime``, the
  physics, the NIS and both gates from the app's own code (via the recipe's evaluation helpers).

Criterion, per candidate: first the number of rows (vehicle × manoeuvre × quantity × artifact) on
which the gated hybrid's RMSE is above the physics alone's, then the mean over the rows of gated RMSE
/ physics RMSE (1.0: the physics alone, which the candidate "never correct" reaches with no row above).
The lowest wins; the chosen values are written into :mod:`edge.apps.hybrid_gates` by hand, with
this command's figures in models/README.md.
"""

from __future__ import annotations

import json
import os
from typing import Any, Callable, Sequence

import numpy as np

SELECTION_DRAW_SEED = 3116
SELECTION_NOISE_SEED = 3117
SELECTION_VEHICLES = 3
ARTIFACTS = ("model.onnx", "model_int8.tflite")
#: The candidates: averaging time constants (s), and per quantity the NIS (low, high) of the
#: smoothstep (w = 0 at low, 1 at high; low = 0 with the highs of ZERO_LOW_HIGHS); (inf, inf) stands
#: for "never correct". The observer's noise figures are generous, so its averaged NIS stays far
#: below 2 (10–90 % of it 0.006–0.8 on these runs; a first grid from 0.5 up saw only that).
TIME_CONSTANTS_S = (0.25, 0.5, 1.0, 2.0)
LOWS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.08, 0.12, 0.2, 0.3, 0.5)
HIGH_FACTORS = (1.5, 3.0, 6.0)
ZERO_LOW_HIGHS = (0.01, 0.03, 0.1, 0.3, 1.0)


def selection_vehicles() -> list[Any]:
    """The drawn vehicles (VehicleParams), named ``gate_select_{i}``."""
    from hil_sim.scenarios.vehicle_family import TRAINING_FAMILY

    rng = np.random.default_rng(SELECTION_DRAW_SEED)
    return [TRAINING_FAMILY.draw(rng, f"gate_select_{i}") for i in range(SELECTION_VEHICLES)]


def selection_runs(bundle: str, cache: str | None,
                   progress: Callable[[str], None] = lambda _m: None) -> dict[str, dict[str, np.ndarray]]:
    """``"vehicle/manoeuvre"`` -> what the choice needs of each run, cached as ``.npz`` in ``cache``:
    the physics and truth at each window's last row, the NIS of every row and the windows' last rows,
    and per artifact the bounded ungated correction and the consistency gate's weights."""
    from edge.apps.hybrid_estimator import blend_residual
    from edge.bundle import read_bundle
    from edge.runtime import load
    from edge.runtime.envelope import envelope_of
    from export.recipes.hybrid_estimator import (
        OBSERVER_NIS,
        VEHICLE_FEATURES,
        VEHICLE_OUTPUTS,
        VEHICLE_TARGETS,
        RecipeConfig,
        gate_weights,
        inside_envelope,
        run_runtime_model,
        vehicle_table,
        windows,
    )
    from hil_sim.scenarios.hybrid import cross_vehicle_manoeuvres

    raw = read_bundle(bundle).manifest.raw
    cfg = RecipeConfig.from_record(raw["provenance"]["recipe"]["config"])
    limits = np.array([raw["training"]["physics"]["residual_limits"][n] for n in VEHICLE_OUTPUTS])
    models = {a: load(str(bundle), artifact=a) for a in ARTIFACTS}
    envelope = envelope_of(models[ARTIFACTS[-1]])
    out = {}
    for i, vehicle in enumerate(selection_vehicles()):
        for j, (name, manoeuvre) in enumerate(cross_vehicle_manoeuvres(vehicle).items()):
            key = f"{vehicle.name}/{name}"
            path = os.path.join(cache, f"{vehicle.name}-{name}-{SELECTION_DRAW_SEED}.npz") if cache else None
            if path and os.path.exists(path):
                out[key] = dict(np.load(path))
                continue
            table = vehicle_table([manoeuvre], SELECTION_NOISE_SEED + 1000 * i + 10 * j, stable_only=False)
            x, y, last = windows(table, VEHICLE_FEATURES, VEHICLE_TARGETS, cfg.window)
            physics = x[:, -1, :2].astype(np.float64)
            inside = inside_envelope(envelope, x)
            rec = {"physics": physics, "truth": physics + y, "nis": table[OBSERVER_NIS], "run": table["run"],
                   "last": last, "inside": inside.astype(np.float64)}
            for a, model in models.items():
                corrected = blend_residual(physics, run_runtime_model(model, x), limits)
                rec[a + ":corrected"] = corrected
                rec[a + ":consistency"] = gate_weights(x, physics, corrected, inside)
            if path:
                os.makedirs(cache, exist_ok=True)
                np.savez(path, **rec)
            out[key] = rec
            progress(f"[gate] {key}: {len(y)} windows")
    return out


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


def score_runs(runs: dict[str, dict[str, np.ndarray]], time_constant_s: float, sideslip_nis: tuple[float, float],
               yaw_rate_nis: tuple[float, float]) -> list[dict[str, Any]]:
    """Per run, quantity and artifact: physics, consistency-gated and both-gated RMSE (rad, rad/s)."""
    from edge.apps.hybrid_gates import InnovationGate
    from export.recipes.hybrid_estimator import RATE_HZ, innovation_means, innovation_weights

    gate = InnovationGate(1 / RATE_HZ, time_constant_s, sideslip_nis, yaw_rate_nis) \
        if np.isfinite(sideslip_nis[0]) and np.isfinite(yaw_rate_nis[0]) else None
    rows = []
    for key, r in runs.items():
        means = _means(r, time_constant_s, innovation_means)
        w_inn = innovation_weights(means, gate) if gate is not None else _split_weights(
            means, time_constant_s, sideslip_nis, yaw_rate_nis, innovation_weights)
        physics, truth, inside = r["physics"], r["truth"], r["inside"][:, None]
        for a in ARTIFACTS:
            residual = r[a + ":corrected"] - physics
            w_c = r[a + ":consistency"] * inside
            only_c = physics + w_c * residual
            both = physics + np.minimum(w_c, w_inn) * residual
            for q, short in enumerate(("sideslip", "yaw_rate")):
                rows.append({"run": key, "quantity": short, "artifact": a,
                             "physics": _rmse(physics[:, q], truth[:, q]), "consistency": _rmse(only_c[:, q], truth[:, q]),
                             "gated": _rmse(both[:, q], truth[:, q])})
    return rows


_MEANS: dict[tuple[int, float], np.ndarray] = {}


def _means(r: dict[str, np.ndarray], time_constant_s: float, innovation_means: Callable) -> np.ndarray:
    key = (id(r["nis"]), time_constant_s)
    if key not in _MEANS:
        _MEANS[key] = innovation_means({"run": r["run"], "observer_nis": r["nis"]}, time_constant_s)[r["last"]]
    return _MEANS[key]


def _split_weights(means: np.ndarray, time_constant_s: float, sideslip_nis: tuple[float, float],
                   yaw_rate_nis: tuple[float, float], innovation_weights: Callable) -> np.ndarray:
    """Weights when one quantity is "never correct" (an infinite range): 0 for it, the gate's for the other."""
    from edge.apps.hybrid_gates import InnovationGate
    from export.recipes.hybrid_estimator import RATE_HZ

    finite = [r if np.isfinite(r[0]) else (1.0, 2.0) for r in (sideslip_nis, yaw_rate_nis)]
    w = innovation_weights(means, InnovationGate(1 / RATE_HZ, time_constant_s, *finite))
    for q, r in enumerate((sideslip_nis, yaw_rate_nis)):
        if not np.isfinite(r[0]):
            w[:, q] = 0.0
    return w


def _criterion(rows: list[dict[str, Any]], quantity: str) -> tuple[int, float]:
    mine = [r for r in rows if r["quantity"] == quantity]
    return (sum(r["gated"] > r["physics"] for r in mine), float(np.mean([r["gated"] / r["physics"] for r in mine])))


def choose(runs: dict[str, dict[str, np.ndarray]], progress: Callable[[str], None] = lambda _m: None) -> dict[str, Any]:
    """The grid search: per averaging time the best range of each quantity on its own rows, then the
    averaging time with the lowest summed criterion. Returns the chosen values and every figure."""
    ranges = ([(0.0, hi) for hi in ZERO_LOW_HIGHS] + [(lo, lo * f) for lo in LOWS for f in HIGH_FACTORS]
              + [(np.inf, np.inf)])
    per_tau = {}
    for tau in TIME_CONSTANTS_S:
        best = {}
        for q, quantity in enumerate(("sideslip", "yaw_rate")):
            scored = []
            for rng in ranges:
                pair = (rng, (np.inf, np.inf)) if q == 0 else ((np.inf, np.inf), rng)
                scored.append((_criterion(score_runs(runs, tau, *pair), quantity), rng))
            best[quantity] = min(scored, key=lambda s: s[0])
        total = (best["sideslip"][0][0] + best["yaw_rate"][0][0], best["sideslip"][0][1] + best["yaw_rate"][0][1])
        per_tau[tau] = {"total": total, **{k: {"rows_above_physics": v[0][0], "mean_ratio_to_physics": v[0][1],
                                               "nis_range": list(v[1])} for k, v in best.items()}}
        progress(f"[gate] tau {tau} s: {per_tau[tau]}")
    tau = min(per_tau, key=lambda t: per_tau[t]["total"])
    chosen = per_tau[tau]
    rows = score_runs(runs, tau, tuple(chosen["sideslip"]["nis_range"]), tuple(chosen["yaw_rate"]["nis_range"]))
    return {"chosen": {"time_constant_s": tau, "sideslip_nis": chosen["sideslip"]["nis_range"],
                       "yaw_rate_nis": chosen["yaw_rate"]["nis_range"]},
            "per_time_constant": {str(k): v for k, v in per_tau.items()}, "rows": rows,
            "consistency_only_rows_above_physics": sum(r["consistency"] > r["physics"] for r in rows),
            "gated_rows_above_physics": sum(r["gated"] > r["physics"] for r in rows), "total_rows": len(rows)}


def nis_summary(runs: dict[str, dict[str, np.ndarray]], time_constant_s: float) -> dict[str, list[float]]:
    """Per run, the 10/50/90 % percentiles of the averaged NIS on the scored windows (to read the scale)."""
    from export.recipes.hybrid_estimator import innovation_means

    return {k: [round(float(v), 3) for v in np.nanpercentile(_means(r, time_constant_s, innovation_means), [10, 50, 90])]
            for k, r in runs.items()}


def main(argv: Sequence[str] | None = None) -> int:
    from export.recipes.cli import selection_parser

    args = selection_parser("export.recipes.hybrid_innovation_gate", __doc__, "the hybrid_estimator bundle",
                            "keep the simulated and scored runs here (.npz) and reuse them").parse_args(argv)
    runs = selection_runs(args.bundle, args.cache, progress=lambda m: print(m, flush=True))
    print(json.dumps({"nis_percentiles_10_50_90_at_0.5s": nis_summary(runs, 0.5)}, indent=1), flush=True)
    report = choose(runs, progress=lambda m: print(m, flush=True))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1, default=float)
    print(json.dumps({k: v for k, v in report.items() if k != "rows"}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
