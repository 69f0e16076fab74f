"""The van estimator's cross-vehicle test (issue 16): the bundle and the baselines on vehicles it was
never trained on, per manoeuvre, next to in-family, INT8 and FP32.

``python -m export.recipes.roll_sideslip --cross-vehicle models/roll_sideslip.edgebundle [--json OUT]``

Vehicles (every one simulated afresh, with a sensor-noise draw of its own, ``noise_seed``):

- **in-family**: the project's ``VAN`` (the bundle's own held-out manoeuvres; today's figures) and
  ``IN_FAMILY_DRAWS`` fresh draws from :data:`~hil_sim.scenarios.vehicle_family.TRAINING_FAMILY` with a
  seed the training never used (``draw_seed``): inside the training ranges, never trained on;
- **held-out**: :data:`~hil_sim.scenarios.vehicle_family.HELD_OUT_VEHICLES`, outside the family on
  several axes each.

Manoeuvres: the recipe's four held-out ones (:func:`hil_sim.scenarios.van.evaluation_manoeuvres`:
sine sweep 40 km/h μ 0.85, DLC left 40 km/h μ 1.0, DLC right 65 km/h μ 0.7, J-turn 75 km/h 75° μ 0.7),
none in the training grid, on each vehicle. Rows are scored once the windows are full, as in the
recipe. A run in which the vehicle lost stability (|β| ≥ 15°) is reported and marked, and left out of
the goals, as the training left such runs out.

Per (vehicle, manoeuvre): RMSE of roll and sideslip in degrees for ``model_int8.tflite`` and
``model.onnx`` through ``edge.runtime`` (one call per row, the device's way), the truth's own RMS, the
baselines of :mod:`edge.apps.vehicle_baselines` with the nominal (VAN) constants the bundle records
(zero; roll gradient; kinematic; single-track Kalman filter), all on the same rows, and the fraction
of windows outside the bundle's envelope (:mod:`edge.runtime.envelope`). For a bundle that records the
baselines (2.1.0 on), also what the van app publishes with its sideslip fallback on (``int8+fallback``:
the INT8 sideslip, or the Kalman filter's where its averaged NIS is under the threshold, by the app's
own :class:`~edge.apps.vehicle_baselines.SideslipFallback`) and the fraction of rows on the baseline;
the goals are counted for INT8 and for INT8 with the fallback.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any, Mapping, Sequence

import numpy as np

IN_FAMILY_DRAWS = 3
GOAL_ROLL_RMSE_DEG = 0.15
ROLL_BASELINES = ("zero", "roll_gradient")
SIDESLIP_BASELINES = ("zero", "kinematic", "single_track_kf")


def evaluation_vehicles(draw_seed: int = 1016) -> dict[str, dict[str, Any]]:
    """``{"in_family": {name: VehicleParams}, "held_out": {...}}`` (see the module docstring)."""
    from hil_sim.plants.vehicle import VAN
    from hil_sim.scenarios.vehicle_family import HELD_OUT_VEHICLES, TRAINING_FAMILY

    rng = np.random.default_rng(draw_seed)
    draws = [TRAINING_FAMILY.draw(rng, f"family_eval_{i}") for i in range(IN_FAMILY_DRAWS)]
    return {"in_family": {"van": VAN, **{v.name: v for v in draws}}, "held_out": dict(HELD_OUT_VEHICLES)}


def _rmse_deg(pred: np.ndarray, truth: np.ndarray) -> float:
    return float(np.degrees(np.sqrt(np.mean((np.asarray(pred) - np.asarray(truth)) ** 2))))


def _run_model(model: Any, x: np.ndarray) -> np.ndarray:
    from export.recipes.roll_sideslip import run_runtime_model

    return run_runtime_model(model, x)


FALLBACK = "int8+fallback"


def score_run(cfg: Any, models: Mapping[str, Any], envelope: Any, data: Mapping[str, np.ndarray],
              fallback: Any = None) -> dict[str, Any]:
    """Every figure of one simulated run (noisy ``data``, one run): see the module docstring.
    ``fallback``: the app's :class:`~edge.apps.vehicle_baselines.SideslipFallback` (None: no such row)."""
    from edge.apps.vehicle_baselines import baselines_over_runs
    from export.recipes.roll_sideslip import feature_names, model_rows, nominal_baselines, raw_signals, residual_base

    names = feature_names(cfg)
    x, ready = model_rows(names, raw_signals(cfg, data), data["run"])
    x = x[ready]
    truth = np.stack([data["true_roll_rad"], data["true_sideslip_rad"]], axis=1)[ready]
    b = nominal_baselines(cfg)
    base = baselines_over_runs(b.constants, b.dt_s, data["run"], data)
    adds = residual_base(cfg, names, x)
    out: dict[str, Any] = {
        "samples": int(len(x)), "stable": bool(np.all(data["run_stable"])),
        "truth_rms_deg": {"roll": _rmse_deg(0, truth[:, 0]), "sideslip": _rmse_deg(0, truth[:, 1])},
        "baselines": {"roll": {k: _rmse_deg(base["roll"][k][ready], truth[:, 0]) for k in ROLL_BASELINES},
                      "sideslip": {k: _rmse_deg(base["sideslip"][k][ready], truth[:, 1]) for k in SIDESLIP_BASELINES}},
    }
    for label, model in models.items():
        pred = _run_model(model, x) + adds
        out[label] = {"roll": _rmse_deg(pred[:, 0], truth[:, 0]), "sideslip": _rmse_deg(pred[:, 1], truth[:, 1])}
        if label == "int8" and fallback is not None:
            sideslip, source = fallback.choose(pred[:, 1], base["sideslip"]["single_track_kf"][ready],
                                               base["kf_nis"]["nis_mean"][ready])
            out[FALLBACK] = {"roll": out[label]["roll"], "sideslip": _rmse_deg(sideslip, truth[:, 1]),
                             "on_baseline": float(np.mean(source))}
    if envelope is not None:
        out["out_of_envelope"] = float(np.mean([not envelope.inside(row[None]) for row in x.astype(np.float32)]))
    return out


def simulated_run(cfg: Any, manoeuvre: Any, seed: int, cache: str | None = None) -> dict[str, np.ndarray]:
    """One manoeuvre simulated with the recipe's rate and its noise (draw ``seed``); with ``cache``
    (a directory) kept as ``.npz`` and read back on the next call (the simulation is deterministic)."""
    import os

    from hil_sim.scenarios.dataset import load_npz, save_npz
    from hil_sim.scenarios.van import add_sensor_noise, seed000_dataset

    path = os.path.join(cache, f"{manoeuvre.vehicle.name}-{manoeuvre.name}-{manoeuvre.duration_s:g}-{seed}.npz") if cache else None
    if path and os.path.exists(path):
        return load_npz(path)
    noisy = add_sensor_noise(seed000_dataset([manoeuvre], cfg.rate_hz, stable_only=False), cfg.noise, seed=seed)
    if path:
        os.makedirs(cache, exist_ok=True)
        save_npz(noisy, path)
    return noisy


def cross_vehicle(bundle: str | None, *, noise_seed: int = 7, draw_seed: int = 1016, vehicles: Sequence[str] | None = None,
                  manoeuvres: Sequence[str] | None = None, cache: str | None = None,
                  progress: Any = lambda _m: None) -> dict[str, Any]:
    """The whole test on ``bundle`` (a roll_sideslip bundle): ``{group: {vehicle: {manoeuvre: figures}}}``;
    ``vehicles``/``manoeuvres`` pick some (a smoke run); ``bundle`` None only simulates (into ``cache``)."""
    import edge.runtime
    from edge.bundle import read_bundle
    from edge.runtime.envelope import envelope_of
    from export.recipes.roll_sideslip import RecipeConfig
    from hil_sim.scenarios.van import evaluation_manoeuvres

    manifest = read_bundle(bundle).manifest.raw if bundle else {"model": {"version": None}}
    cfg = RecipeConfig.from_record(manifest["provenance"]["recipe"]["config"]) if bundle else RecipeConfig()
    models = {"int8": edge.runtime.load(bundle, artifact="model_int8.tflite", num_threads=1),
              "fp32": edge.runtime.load(bundle, artifact="model.onnx", num_threads=1)} if bundle else {}
    envelope = envelope_of(models["fp32"]) if bundle else None
    fallback = None
    if bundle and manifest.get("training", {}).get("baselines"):  # the app falls back there by default
        from edge.apps.vehicle_baselines import SideslipFallback

        fallback = SideslipFallback()
    results: dict[str, Any] = {}
    for group, group_vehicles in evaluation_vehicles(draw_seed).items():
        for k, (name, vehicle) in enumerate(group_vehicles.items()):
            if vehicles is not None and name not in vehicles:
                continue
            per = {}
            for j, (m_name, m) in enumerate(evaluation_manoeuvres(vehicle, manoeuvres).items()):
                noisy = simulated_run(cfg, m, noise_seed + 100 * k + j + (50 if group == "held_out" else 0), cache)
                if bundle:
                    per[m_name] = score_run(cfg, models, envelope, noisy, fallback)
            results.setdefault(group, {})[name] = per
            progress(f"[cross-vehicle] {group} {name}: done")
    if not bundle:
        return {}
    report = {"bundle": str(bundle), "version": manifest["model"]["version"], "noise_seed": noise_seed,
              "draw_seed": draw_seed, "units": "deg", "results": results, "goals": goals(results)}
    if fallback is not None:
        report["fallback"] = {"nis_threshold": fallback.threshold, "goals": goals(results, FALLBACK)}
    return report


def goals(results: Mapping[str, Any], label: str = "int8") -> dict[str, Any]:
    """Per (group, vehicle, manoeuvre) of the stable runs: does ``label`` (INT8, or INT8 with the
    fallback) meet roll ≤ 0.15°, sideslip ≤ half the truth's RMS and below the best sideslip baseline
    (zero, kinematic, Kalman)? Also counted: the runs below the best baseline, all and the VAN's own."""
    misses, checked, below, van_below, van_runs, not_worse, van_not_worse = [], 0, 0, 0, 0, 0, 0
    for group, vehicles in results.items():
        for vehicle, per in vehicles.items():
            for m, r in per.items():
                if not r["stable"]:
                    continue
                checked += 1
                best = min(r["baselines"]["sideslip"].values())
                e = r[label]
                below += e["sideslip"] < best
                van_runs += vehicle == "van"
                van_below += vehicle == "van" and e["sideslip"] < best
                not_worse += e["sideslip"] <= best  # a tie: the fallback published the best baseline itself
                van_not_worse += vehicle == "van" and e["sideslip"] <= best
                why = []
                if not e["roll"] <= GOAL_ROLL_RMSE_DEG:
                    why.append(f"roll {e['roll']:.3f} > {GOAL_ROLL_RMSE_DEG}")
                if not e["sideslip"] <= 0.5 * r["truth_rms_deg"]["sideslip"]:
                    why.append(f"sideslip {e['sideslip']:.3f} > half the truth's RMS "
                               f"{0.5 * r['truth_rms_deg']['sideslip']:.3f}")
                if not e["sideslip"] < best:
                    why.append(f"sideslip {e['sideslip']:.3f} >= best baseline {best:.3f}")
                if why:
                    misses.append({"group": group, "vehicle": vehicle, "manoeuvre": m, "why": why})
    return {"estimate": label, "runs_checked": checked, "runs_missed": len(misses), "runs_below_best_baseline": below,
            "runs_not_worse_than_best_baseline": not_worse, "van_runs": van_runs,
            "van_runs_below_best_baseline": van_below, "van_runs_not_worse_than_best_baseline": van_not_worse,
            "misses": misses}


def tables(report: Mapping[str, Any]) -> str:
    """Markdown: one row per (vehicle, manoeuvre), grouped in-family / held-out."""
    with_fallback = "fallback" in report
    head = ("| group | vehicle | manoeuvre | roll RMSE ° INT8 / FP32 | roll: gradient / zero (truth RMS) | "
            "sideslip RMSE ° INT8 / FP32 | " + ("sideslip INT8+fallback (rows on the baseline) | " if with_fallback else "")
            + "sideslip: kinematic / Kalman / zero (truth RMS) | out of envelope |")
    rows = [head, "|---|---|---|---|---|---|" + ("---|" if with_fallback else "") + "---|---:|"]
    for group, vehicles in report["results"].items():
        for vehicle, per in vehicles.items():
            for m, r in per.items():
                b = r["baselines"]
                env = f"{100 * r['out_of_envelope']:.1f} %" if "out_of_envelope" in r else "-"
                mark = "" if r["stable"] else " (unstable: not scored in the goals)"
                fb = r.get(FALLBACK)
                fb_cell = f"{fb['sideslip']:.3f} ({100 * fb['on_baseline']:.0f} %) | " if with_fallback and fb else ""
                rows.append(f"| {group} | {vehicle} | {m}{mark} | {r['int8']['roll']:.3f} / {r['fp32']['roll']:.3f} | "
                            f"{b['roll']['roll_gradient']:.3f} / {b['roll']['zero']:.3f} | "
                            f"{r['int8']['sideslip']:.3f} / {r['fp32']['sideslip']:.3f} | {fb_cell}"
                            f"{b['sideslip']['kinematic']:.3f} / {b['sideslip']['single_track_kf']:.3f} / "
                            f"{b['sideslip']['zero']:.3f} | {env} |")
    for g in [report["goals"]] + ([report["fallback"]["goals"]] if with_fallback else []):
        rows.append("")
        rows.append(f"Goals ({g['estimate'].upper()}, stable runs): {g['runs_checked'] - g['runs_missed']} of "
                    f"{g['runs_checked']} met; sideslip below the best baseline on {g['runs_below_best_baseline']}, "
                    f"at or below it on {g['runs_not_worse_than_best_baseline']} (the VAN's own: "
                    f"{g['van_runs_below_best_baseline']} and {g['van_runs_not_worse_than_best_baseline']} of "
                    f"{g['van_runs']}).")
        rows += [f"- missed: {x['group']} / {x['vehicle']} / {x['manoeuvre']}: {'; '.join(x['why'])}" for x in g["misses"]]
    return "\n".join(rows)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m export.recipes.roll_sideslip --cross-vehicle",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--cross-vehicle", metavar="BUNDLE", required=True,
                        help="the roll_sideslip bundle to test ('-': only simulate the runs into --cache)")
    parser.add_argument("--cache", metavar="DIR", help="keep the simulated runs here (.npz) and reuse them")
    parser.add_argument("--json", metavar="OUT", help="write the figures as JSON here too")
    parser.add_argument("--noise-seed", type=int, default=7)
    parser.add_argument("--draw-seed", type=int, default=1016)
    parser.add_argument("--vehicles", nargs="+", help="only these vehicles (a smoke run)")
    parser.add_argument("--manoeuvres", nargs="+", help="only these manoeuvres (a smoke run)")
    args = parser.parse_args(argv)
    report = cross_vehicle(None if args.cross_vehicle == "-" else args.cross_vehicle, noise_seed=args.noise_seed, draw_seed=args.draw_seed,
                           vehicles=args.vehicles, manoeuvres=args.manoeuvres, cache=args.cache,
                           progress=lambda m: print(m, flush=True))
    if not report:
        return 0
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1, default=lambda v: None if isinstance(v, float) and math.isnan(v) else v)
    print(tables(report))
    return 0
