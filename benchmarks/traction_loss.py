"""The traction-loss detector (S2): its figures against seed 001's, and its latency against the obvious
alternatives, measured side by side in one run.

1. **Figures** — accuracy, macro F1, mean time-to-detect and the two-stage false-negative change on
   the held-out scenarios, as the recipe measured them (the bundles' ``training.evaluation``), FP32
   and INT8, beside the seed's (95.44 %, 0.904, −0.26 s, FN −20 %). ``--fresh`` re-measures them on
   a new noise draw of the held-out grid through ``edge.runtime`` (slower). ``--equal-fp`` adds the
   two-stage pipeline at a second threshold: the single-stage model's validation false-alarm rate.
2. **Latency** — one 20 × 29 window through ``edge.runtime``: INT8 TFLite, FP32 TFLite, FP32 ONNX
   and INT8 ONNX, in interleaved blocks (machine noise hits all alike), as ratios to FP32 ONNX; the
   two-stage pair (two calls) against the single-stage model; and one whole app cycle's feature
   work (:class:`~edge.apps.traction_features.TractionFeatures` + ring write) against the model call.

Usage::

    python benchmarks/traction_loss.py [--models models] [--calls 2000] [--blocks 10] [--fresh] [--equal-fp]

Quote the ratios, not the microseconds: the machine is shared.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import edge.runtime as rt  # noqa: E402
from edge.apps.traction_features import N_FEATURES, RAW_CHANNELS, TractionFeatures  # noqa: E402
from edge.bundle import read_bundle  # noqa: E402

ARTIFACTS = ("model_int8.tflite", "model_fp32.tflite", "model.onnx", "model_int8.onnx")
SEED = {"accuracy": 0.9544, "macro_f1": 0.904, "mean_ttd_s": -0.264, "two_stage_fn_change": -0.20}


def figures(models_dir: Path) -> dict:
    single = read_bundle(models_dir / "traction_gru.edgebundle").manifest.raw["training"]["evaluation"]["models"]
    two = read_bundle(models_dir / "traction_stage2.edgebundle").manifest.raw["training"]["evaluation"]["models"]
    out = {}
    for art in ("model.onnx", "model_int8.tflite"):
        s, t = single[art], two[art]
        out[art] = {"single": {"accuracy": s["accuracy"], "macro_f1": s["macro_f1"],
                               "mean_ttd_s": s["time_to_detect"]["mean_s"], "false_negatives": s["false_negatives"]},
                    "two_stage": {"accuracy": t["accuracy"], "macro_f1": t["macro_f1"],
                                  "mean_ttd_s": t["time_to_detect"]["mean_s"], "false_negatives": t["false_negatives"],
                                  "fn_change": t["false_negative_change"]}}
    return out


def fresh_figures(models_dir: Path, seed: int) -> dict:
    from export.recipes.traction_loss import classification_report, two_stage_predict
    from hil_sim.scenarios.traction import CLASSES, HELD_OUT_GRID, simulate_runs, windows

    x, y, run = windows(simulate_runs(HELD_OUT_GRID, noise_seed=seed))
    out = {}
    for art in ("model.onnx", "model_int8.tflite"):
        logits = {}
        for name in ("traction_gru", "traction_stage1", "traction_stage2"):
            with rt.load(models_dir / f"{name}.edgebundle", artifact=art, num_threads=1) as m:
                logits[name] = np.array([np.array(m(x[i:i + 1]))[0] for i in range(len(x))])
        threshold = read_bundle(models_dir / "traction_stage1.edgebundle").manifest.raw["training"]["two_stage"]["threshold"]
        s = classification_report(logits["traction_gru"].argmax(1), y, CLASSES, run)
        t = classification_report(two_stage_predict(logits["traction_stage1"], logits["traction_stage2"], threshold),
                                  y, CLASSES, run)
        out[art] = {"windows": int(len(y)),
                    "single": {"accuracy": s["accuracy"], "macro_f1": s["macro_f1"],
                               "mean_ttd_s": s["time_to_detect"]["mean_s"], "false_negatives": s["false_negatives"]},
                    "two_stage": {"accuracy": t["accuracy"], "macro_f1": t["macro_f1"],
                                  "mean_ttd_s": t["time_to_detect"]["mean_s"], "false_negatives": t["false_negatives"],
                                  "fn_change": (t["false_negatives"] - s["false_negatives"]) / max(1, s["false_negatives"])}}
    return out


def equal_false_alarm_point(models_dir: Path) -> dict:
    """The two-stage pipeline at a second operating point: the lowest stage-1 threshold whose GRIP
    false-positive rate on the recipe's *validation* windows does not exceed the single-stage model's
    there (the same false-alarm budget), then measured on the held-out windows. The recipe's data
    are rebuilt with its own seeds (deterministic); FP32 ONNX and INT8 TFLite through edge.runtime."""
    from export.recipes.traction_loss import RecipeConfig, build_datasets, classification_report, softmax
    from hil_sim.scenarios.traction import CLASSES

    data = build_datasets(RecipeConfig())
    out = {}
    for art in ("model.onnx", "model_int8.tflite"):
        lg = {}
        for name in ("traction_gru", "traction_stage1", "traction_stage2"):
            with rt.load(models_dir / f"{name}.edgebundle", artifact=art, num_threads=1) as m:
                for split, x in (("val", data.x_val), ("test", data.x_test)):
                    lg[name, split] = np.array([np.array(m(x[i:i + 1]))[0] for i in range(len(x))])
        single_val = lg["traction_gru", "val"].argmax(1)
        budget = float(np.mean(single_val[data.y_val == 0] != 0))
        p_val = softmax(lg["traction_stage1", "val"])[:, 1]
        grid = np.round(np.arange(0.01, 1.0, 0.01), 2)
        ok = [t for t in grid if np.mean(p_val[data.y_val == 0] >= t) <= budget]
        threshold = float(min(ok)) if ok else 0.99
        p_test = softmax(lg["traction_stage1", "test"])[:, 1]
        pred = np.where(p_test >= threshold, 1 + lg["traction_stage2", "test"].argmax(1), 0)
        two = classification_report(pred, data.y_test, CLASSES, data.test_run)
        single = classification_report(lg["traction_gru", "test"].argmax(1), data.y_test, CLASSES, data.test_run)
        out[art] = {"validation_fp_budget": budget, "threshold": threshold,
                    "single": {k: single[k] for k in ("accuracy", "macro_f1", "false_negatives", "grip_fp_rate")},
                    "two_stage": {k: two[k] for k in ("accuracy", "macro_f1", "false_negatives", "grip_fp_rate")},
                    "fn_change": (two["false_negatives"] - single["false_negatives"]) / max(1, single["false_negatives"]),
                    "two_stage_mean_ttd_s": two["time_to_detect"]["mean_s"]}
    return out


def latency(models_dir: Path, calls: int, blocks: int) -> dict:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1, 20, N_FEATURES)).astype(np.float32)
    runners = {}
    for art in ARTIFACTS:
        runners[f"single {art}"] = [rt.load(models_dir / "traction_gru.edgebundle", artifact=art, num_threads=1)]
    runners["two-stage model_int8.tflite"] = [rt.load(models_dir / f"traction_stage{k}.edgebundle",
                                                      artifact="model_int8.tflite", num_threads=1) for k in (1, 2)]
    runners["two-stage model.onnx"] = [rt.load(models_dir / f"traction_stage{k}.edgebundle", artifact="model.onnx",
                                               num_threads=1) for k in (1, 2)]
    feats = TractionFeatures()
    ring = np.zeros((40, N_FEATURES), np.float32)
    raw = rng.normal(size=len(RAW_CHANNELS)) + 10.0

    def feature_cycle(_x):
        row = feats.update(raw)
        ring[5] = row
        ring[25] = row

    timings = {name: [] for name in list(runners) + ["features + ring (one cycle)"]}
    per_block = max(1, calls // blocks)
    for _ in range(blocks):
        for name, ms in list(runners.items()) + [("features + ring (one cycle)", None)]:
            if ms is None:
                fn = feature_cycle
            elif len(ms) == 1:
                fn = ms[0]
            else:
                def fn(w, a=ms[0], b=ms[1]):
                    return (a(w), b(w))
            fn(x)
            t0 = time.perf_counter()
            for _ in range(per_block):
                fn(x)
            timings[name].append((time.perf_counter() - t0) / per_block)
    for ms in runners.values():
        for m in ms:
            m.close()
    med = {k: float(np.median(v)) for k, v in timings.items()}
    ref = med["single model.onnx"]
    return {"median_us": {k: round(v * 1e6, 1) for k, v in med.items()},
            "ratio_to_single_fp32_onnx": {k: round(v / ref, 3) for k, v in med.items()},
            "two_stage_over_single_int8_tflite": round(med["two-stage model_int8.tflite"] / med["single model_int8.tflite"], 3),
            "budget_fraction_at_20hz_int8_two_stage": round(med["two-stage model_int8.tflite"] / 0.05, 5)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", default=str(Path(__file__).resolve().parents[1] / "models"))
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--blocks", type=int, default=10)
    ap.add_argument("--fresh", action="store_true", help="re-measure the figures on a new noise draw (slower)")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--equal-fp", action="store_true",
                    help="also the two-stage pipeline at the single-stage model's validation false-alarm rate")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    models_dir = Path(args.models)
    result = {"seed_001": SEED, "recipe_held_out": figures(models_dir)}
    if args.fresh:
        result["fresh_noise_draw"] = fresh_figures(models_dir, args.seed)
    if args.equal_fp:
        result["two_stage_at_single_stage_fp_budget"] = equal_false_alarm_point(models_dir)
    result["latency"] = latency(models_dir, args.calls, args.blocks)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print("| set | artifact | model | accuracy | macro F1 | mean TTD s | false negatives | FN change |")
    print("|---|---|---|---:|---:|---:|---:|---:|")
    for section in ("recipe_held_out", "fresh_noise_draw"):
        for art, r in result.get(section, {}).items():
            for kind in ("single", "two_stage"):
                f = r[kind]
                ttd = "-" if f["mean_ttd_s"] is None else f"{f['mean_ttd_s']:+.3f}"
                change = f.get("fn_change")
                print(f"| {section} | {art} | {kind} | {f['accuracy']:.4f} | {f['macro_f1']:.3f} | {ttd} | "
                      f"{f['false_negatives']} | {'' if change is None else f'{change:+.1%}'} |")
    print(f"| seed 001 | | GRU | {SEED['accuracy']:.4f} | {SEED['macro_f1']:.3f} | {SEED['mean_ttd_s']:+.3f} | | "
          f"{SEED['two_stage_fn_change']:+.0%} |")
    for art, r in result.get("two_stage_at_single_stage_fp_budget", {}).items():
        print(f"\ntwo-stage at the single stage's validation false-alarm rate ({r['validation_fp_budget']:.2%}), {art}: "
              f"threshold {r['threshold']:.2f}; held-out FN {r['two_stage']['false_negatives']} vs single "
              f"{r['single']['false_negatives']} ({r['fn_change']:+.1%}), GRIP FP rate {r['two_stage']['grip_fp_rate']:.2%} vs "
              f"{r['single']['grip_fp_rate']:.2%}, accuracy {r['two_stage']['accuracy']:.4f}, macro F1 {r['two_stage']['macro_f1']:.3f}")
    lat = result["latency"]
    print("\nlatency per window (median of blocks), ratio to single-stage FP32 ONNX:")
    for k, v in lat["median_us"].items():
        print(f"  {k:32s} {v:9.1f} us   x{lat['ratio_to_single_fp32_onnx'][k]:.3f}")
    print(f"  two-stage / single (INT8 TFLite): x{lat['two_stage_over_single_int8_tflite']:.3f}; "
          f"two-stage INT8 uses {lat['budget_fraction_at_20hz_int8_two_stage']:.2%} of the 50 ms period")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
