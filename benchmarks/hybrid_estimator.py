"""The cascaded hybrid estimator (S4): its figures against seed 003's, and its per-cycle cost.

1. **Figures** — from the shipped bundles' manifests (measured by the recipe on held-out runs, through
   ``edge.runtime``): RMSE of the physical model alone and of the hybrid, FP32 ONNX and INT8 TFLite,
   beside seed 003's Table 11 (which gives no units; ours are rad, rad/s, kN).
2. **Cost of one 100 Hz cycle's compute**, timed in interleaved blocks in one process so machine noise
   hits all alike, for both bundles (vehicle and tyre load): the physical model's step (pure Python,
   ``edge.apps.hybrid_physics``: the single-track Kalman observer, or the quarter car's 4 RK4 sub-steps), and the
   LSTM window through ``edge.runtime`` as INT8 TFLite (what the device runs), FP32 TFLite and FP32
   ONNX (onnxruntime) — the obvious alternatives — reported as medians and as ratios to INT8 TFLite.
   On this x86 machine INT8 need not be faster than FP32 (DESIGN: XNNPACK); the ratio is what is
   measured, not assumed.

Usage::

    python benchmarks/hybrid_estimator.py [--bundle models/hybrid_estimator.edgebundle] [--calls 2000] [--blocks 10]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import edge.runtime as rt  # noqa: E402
from edge.apps.hybrid_estimator import physics_constants  # noqa: E402
from edge.apps.hybrid_gates import ConsistencyGate, InnovationGate  # noqa: E402
from edge.apps.hybrid_physics import QuarterCarLoadModel, VehiclePhysics  # noqa: E402
from edge.apps.tyre_load_estimator import quarter_car_constants  # noqa: E402
from edge.bundle import read_bundle  # noqa: E402


def figures(paths: list[Path]) -> None:
    from export.recipes.hybrid_estimator import SEED_FIGURES

    print("## Figures: RMSE on held-out runs, physics alone -> hybrid (from the manifests)\n")
    print("| bundle | run | inputs | quantity | physics | hybrid FP32 | hybrid INT8 | hybrid/physics FP32 | seed physics -> hybrid |")
    print("|---|---|---|---|---:|---:|---:|---:|---|")
    for path in paths:
        if not path.exists():
            print(f"| {path.name} | (missing) | | | | | | | |")
            continue
        ev = read_bundle(path).manifest.raw["training"]["evaluation"]
        for run, r in ev["runs"].items():
            for inputs, key in (("noisy", "with_sensor_noise"), ("noise-free", "noise_free")):
                for q, m in r[key].items():
                    fp32 = m.get("model.onnx", m.get("torch_fp32"))
                    int8 = m.get("model_int8.tflite")
                    seed = SEED_FIGURES[q]
                    phys = f"{m['physics']:.4f}" + (f" ({m['physics_offset_corrected']:.4f} offset-corr.)"
                                                     if "physics_offset_corrected" in m else "")
                    ratio = f"{fp32 / m['physics']:.2f}" if m["physics"] > 1e-3 * fp32 else "physics exact"
                    print(f"| {path.name} | {run} | {inputs} | {q} [{m['units']}] | {phys} | {fp32:.4f} | "
                          f"{'-' if int8 is None else f'{int8:.4f}'} | {ratio} | "
                          f"{seed['physics']} -> {seed['hybrid']} ({seed['hybrid'] / seed['physics']:.2f}) |")
    print()


def timed_blocks(candidates: dict[str, callable], calls: int, blocks: int) -> dict[str, np.ndarray]:
    """Per-call times (s) of each candidate, in interleaved blocks of ``calls`` calls."""
    out = {name: [] for name in candidates}
    for _ in range(blocks):
        for name, fn in candidates.items():
            t0 = time.perf_counter()
            for _ in range(calls):
                fn()
            out[name].append((time.perf_counter() - t0) / calls)
    return {k: np.array(v) for k, v in out.items()}


def physics_step(model) -> callable:
    """One cycle of the bundle's physical model (what the app steps before the LSTM)."""
    if "quarter_car" in model.manifest.raw["training"]["physics"]:
        corner = QuarterCarLoadModel(quarter_car_constants(model), 0.01)
        corner.reset(0.0)
        road = iter(np.tile(np.linspace(0.0, 0.05, 50), 10**6))  # a ramp: each step sees a new height
        return lambda: corner.step(next(road))
    physics = VehiclePhysics(physics_constants(model), 0.01)
    physics.reset(0.01, 20.0, 1.0)
    return lambda: physics.step(0.01, 20.0, 1.0)


def cost(path: Path, calls: int, blocks: int) -> None:
    models = {}
    for label, backend, artifact in (("INT8 TFLite", "tflite", "model_int8.tflite"),
                                     ("FP32 TFLite", "tflite", "model_fp32.tflite"),
                                     ("FP32 ONNX (onnxruntime)", "onnx", "model.onnx")):
        try:
            models[label] = rt.load(path, backend=backend, artifact=artifact, num_threads=1)
        except Exception as exc:  # a backend that is not installed: say so, time the rest
            print(f"(skipping {label}: {exc})")
    first = next(iter(models.values()))
    shape = tuple(first.inputs[0].shape)
    rng = np.random.default_rng(0)
    norm = first.manifest.raw["inputs"][0]["normalisation"]
    x = (rng.normal(size=shape) * np.asarray(norm["std"]) + np.asarray(norm["mean"])).astype(np.float32)
    candidates = {"physics step (Python)": physics_step(first)}
    if "vehicle" in first.manifest.raw["training"]["physics"]:  # the app's two confidence gates, per cycle
        consistency, innovation = ConsistencyGate(0.01), InnovationGate(0.01)
        candidates["consistency gate step (Python)"] = lambda: consistency.step(0.001, 0.05, 0.0012, 0.051, 1.0, 20.0)
        candidates["innovation gate update + weights (Python)"] = lambda: (innovation.update(0.05), innovation.weights())
    for label, model in models.items():
        candidates[f"LSTM {label}"] = (lambda m=model: m(x))
    for fn in candidates.values():  # warm-up
        for _ in range(50):
            fn()
    times = timed_blocks(candidates, calls, blocks)
    ref = np.median(times["LSTM INT8 TFLite"]) if "LSTM INT8 TFLite" in times else None
    print(f"## Cost per 100 Hz cycle of {path.name}: window {shape[1]} x {shape[2]} features, one thread, "
          f"{blocks} interleaved blocks of {calls} calls\n")
    print("| stage | median us | min us | ratio to LSTM INT8 TFLite | share of the 10 ms period |")
    print("|---|---:|---:|---:|---:|")
    for name, t in times.items():
        med = float(np.median(t))
        ratio = f"{med / ref:.2f}" if ref else "-"
        print(f"| {name} | {med * 1e6:.1f} | {float(t.min()) * 1e6:.1f} | {ratio} | {med / 0.01 * 100:.2f} % |")
    print()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bundle", default=str(ROOT / "models" / "hybrid_estimator.edgebundle"))
    parser.add_argument("--tyre-bundle", default=str(ROOT / "models" / "hybrid_tyre_load.edgebundle"))
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--blocks", type=int, default=10)
    args = parser.parse_args(argv)
    figures([Path(args.bundle), Path(args.tyre_bundle)])
    for path in (Path(args.bundle), Path(args.tyre_bundle)):
        cost(path, args.calls, args.blocks)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
