"""The EV brake-pressure estimator (S3): its figures against seed 002's, and its per-cycle cost.

Figures: RMSE (MPa) and R² on the recipe's held-out cycles, FP32 ONNX and INT8 TFLite, read from the
bundle's manifest (measured at export through ``edge.runtime``), as ratios to seed 002's 0.048 MPa and
0.994 (RMSE ratio < 1 beats the seed); then a live lockstep-HIL run of the app over ``edge_sim`` CAN
on a held-out cycle (``hil_sim.rigs.ev_brake``), INT8, over its valid cycles.

Cost, side by side in one process, alternating blocks so machine noise hits all alike:

- model call: INT8 TFLite (the device's artifact) vs FP32 ONNX vs FP32 TFLite, one (1, 18) sample
  per call through ``edge.runtime`` (normalise, quantise, invoke, dequantise);
- features: the app's O(1) sliding-window statistics (``WindowFeatures.push``) vs the obvious
  alternative, recomputing np.mean / np.std over each window from a history buffer every sample;
- the whole app cycle ``BrakeEstimator.step`` (CAN poll/decode, features, model, CAN publish, slot)
  against the 10 ms period.

Quote the ratios; absolute microseconds depend on this shared 2-core machine.

Usage::

    python benchmarks/brake_pressure.py [--bundle models/brake_pressure.edgebundle] [--calls 2000] [--blocks 5]
                                        [--hil-seconds 120] [--core 0] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import edge.runtime as rt  # noqa: E402
from edge.apps.brake_features import WindowFeatures  # noqa: E402
from edge.bundle import read_bundle  # noqa: E402

SEED = {"rmse_mpa": 0.048, "r2": 0.994}
PERIOD_S = 0.01


def pin_to_core(core: int | None) -> str:
    if core is None or not hasattr(os, "sched_setaffinity"):
        return "not pinned"
    os.sched_setaffinity(0, {core})
    return f"pinned to core {core}"


class NaiveFeatures:
    """The obvious alternative: keep the last samples, recompute every window's mean/std each sample."""

    def __init__(self, names):
        self.layout = WindowFeatures.from_names(names).layout
        self.history = np.zeros((self.layout.longest_window, len(self.layout.signals)))
        self.count = 0
        self.out = np.zeros(len(self.layout.names), np.float32)
        self.cols = [(i, self.layout.signals.index(s), k, n) for i, (s, k, n) in enumerate(self.layout.columns)]

    def push(self, raw):
        self.history = np.roll(self.history, -1, axis=0)
        self.history[-1] = raw
        self.count = min(self.count + 1, len(self.history))
        for i, c, kind, n in self.cols:
            if kind == "value":
                self.out[i] = raw[c]
            else:
                w = self.history[-min(n, self.count):, c]
                self.out[i] = w.mean() if kind == "mean" else w.std()
        return self.out


def timed(fn, items) -> np.ndarray:
    out = np.empty(len(items))
    for i, item in enumerate(items):
        t0 = time.perf_counter_ns()
        fn(item)
        out[i] = time.perf_counter_ns() - t0
    return out / 1e3  # us


def summary(us: np.ndarray) -> dict[str, float]:
    return {"mean_us": float(us.mean()), "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99))}


def figures(manifest) -> dict:
    h = manifest["training"]["evaluation"]["held_out_cycles"]
    out = {"held_out": {"cycles": h["cycles"], "seed": h["seed"], "samples": h["samples"]}}
    for label, art in (("FP32 ONNX", "model.onnx"), ("INT8 TFLite", "model_int8.tflite")):
        a = h[art]["all"]
        out[label] = {"rmse_mpa": a["rmse_mpa"], "r2": a["r2"], "rmse_vs_seed": a["rmse_mpa"] / SEED["rmse_mpa"],
                      "r2_vs_seed": a["r2"] / SEED["r2"], "braking_rmse_mpa": h[art]["braking"]["rmse_mpa"]}
    return out


def hil_figures(bundle: str, seconds: float) -> dict:
    import tempfile

    from hil_sim.rigs.ev_brake import run_ev_brake_sim

    with tempfile.TemporaryDirectory(prefix="evb", dir="/tmp") as root:
        r = run_ev_brake_sim(bundle, duration_s=seconds, backend="tflite", can_root=root)
    m = r.metrics
    return {"cycle_seed": r.seed, "seconds": seconds, "artifact": r.artifact, "valid_fraction": m["valid_fraction"],
            "rmse_mpa": m["rmse_mpa"], "r2": m["r2"], "max_abs_mpa": m["max_abs_mpa"],
            "rmse_vs_seed": m["rmse_mpa"] / SEED["rmse_mpa"], "r2_vs_seed": m["r2"] / SEED["r2"]}


def app_cycle_cost(bundle: str, calls: int) -> dict:
    """Time BrakeEstimator.step in the lockstep rig (the step only, not the plant or the ECU)."""
    import tempfile

    from hil_sim.rigs.ev_brake import run_ev_brake_sim

    times: list[float] = []

    def hook(app, plant, t_s):
        if not hasattr(app, "_timed"):
            inner = app.step

            def step(tick=None):
                t0 = time.perf_counter_ns()
                est = inner(tick)
                times.append((time.perf_counter_ns() - t0) / 1e3)
                return est

            app.step = step
            app._timed = True

    with tempfile.TemporaryDirectory(prefix="evb", dir="/tmp") as root:
        run_ev_brake_sim(bundle, duration_s=calls / 100.0, backend="tflite", can_root=root, step_hook=hook)
    us = np.array(times[60:])  # past the warm-up (the model runs from cycle 50 on)
    return {**summary(us), "of_period": float(us.mean() * 1e-6 / PERIOD_S)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", default=str(ROOT / "models" / "brake_pressure.edgebundle"))
    p.add_argument("--calls", type=int, default=2000, help="calls per configuration per block")
    p.add_argument("--blocks", type=int, default=5)
    p.add_argument("--hil-seconds", type=float, default=120.0)
    p.add_argument("--core", type=int, default=None)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    pinned = pin_to_core(args.core)
    manifest = read_bundle(args.bundle).manifest.raw
    names = manifest["inputs"][0]["feature_names"]

    # inputs: real held-out features (the recipe's first held-out cycle, as the device computes them)
    from export.recipes.brake_pressure import RecipeConfig, can_quantiser, cycle_features, plant_signals
    from hil_sim.scenarios.ev_cycles import run_ev_cycles

    cfg = RecipeConfig()
    x = cycle_features(1, args.calls / 100.0 + 1.0, cfg.eval_seed, cfg, tuple(cfg.soc_eval))["x"][: args.calls]
    raw = can_quantiser()(plant_signals(run_ev_cycles(1, args.calls / 100.0, seed=cfg.eval_seed, noise="default")))
    rows = [x[i:i + 1].copy() for i in range(len(x))]
    raws = [raw[i] for i in range(len(raw))]

    models = {"INT8 TFLite": rt.load(args.bundle, backend="tflite", artifact="model_int8.tflite", num_threads=1),
              "FP32 ONNX": rt.load(args.bundle, backend="onnx", artifact="model.onnx", num_threads=1),
              "FP32 TFLite": rt.load(args.bundle, backend="tflite", artifact="model_fp32.tflite", num_threads=1)}
    fast, naive = WindowFeatures.from_names(names), NaiveFeatures(names)
    for row_in in raws[:200]:  # the two feature computations agree (float32)
        assert np.allclose(fast.push(row_in), naive.push(row_in), rtol=1e-5, atol=1e-4)
    runs: dict[str, list[np.ndarray]] = {k: [] for k in (*models, "features O(1)", "features naive")}
    for _ in range(args.blocks):
        for name, m in models.items():
            runs[name].append(timed(m, rows))
        runs["features O(1)"].append(timed(fast.push, raws))
        runs["features naive"].append(timed(naive.push, raws))
    cost = {k: summary(np.concatenate(v)) for k, v in runs.items()}
    ratios = {
        "INT8 TFLite / FP32 ONNX (mean)": cost["INT8 TFLite"]["mean_us"] / cost["FP32 ONNX"]["mean_us"],
        "INT8 TFLite / FP32 TFLite (mean)": cost["INT8 TFLite"]["mean_us"] / cost["FP32 TFLite"]["mean_us"],
        "features O(1) / naive (mean)": cost["features O(1)"]["mean_us"] / cost["features naive"]["mean_us"],
    }
    result = {"bundle": args.bundle, "pinned": pinned, "figures": figures(manifest),
              "hil": hil_figures(args.bundle, args.hil_seconds), "cost_us": cost, "ratios": ratios,
              "app_cycle": app_cycle_cost(args.bundle, args.calls)}

    f = result["figures"]
    print(f"EV brake-pressure estimator ({Path(args.bundle).name}), {pinned}")
    print(f"held-out cycles: {f['held_out']['cycles']} (seed {f['held_out']['seed']}), {f['held_out']['samples']} samples; "
          f"seed 002: RMSE {SEED['rmse_mpa']} MPa, R² {SEED['r2']}")
    for label in ("FP32 ONNX", "INT8 TFLite"):
        a = f[label]
        print(f"  {label:12s} RMSE {a['rmse_mpa']:.4f} MPa ({a['rmse_vs_seed']:.2f}x seed)  R² {a['r2']:.4f} "
              f"({a['r2_vs_seed']:.4f}x seed)  braking-only RMSE {a['braking_rmse_mpa']:.4f}")
    h = result["hil"]
    print(f"HIL (edge_sim CAN, cycle {h['cycle_seed']}, {h['seconds']:g} s, {h['artifact']}): RMSE {h['rmse_mpa']:.4f} MPa "
          f"({h['rmse_vs_seed']:.2f}x seed)  R² {h['r2']:.4f}  max {h['max_abs_mpa']:.3f} MPa  valid {h['valid_fraction']:.3f}")
    print("cost per call (us): " + "; ".join(f"{k} mean {v['mean_us']:.1f} p99 {v['p99_us']:.1f}" for k, v in cost.items()))
    print("ratios: " + "; ".join(f"{k} {v:.2f}" for k, v in ratios.items()))
    c = result["app_cycle"]
    print(f"app cycle (BrakeEstimator.step, INT8): mean {c['mean_us']:.0f} us, p99 {c['p99_us']:.0f} us = "
          f"{100 * c['of_period']:.1f} % of the 10 ms period")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
