"""The balancer's camera pipeline, INT8 against FP32, side by side in one run.

1. **Frame → angle** (preprocess + CNN, the inference process's work per frame): frames from the
   virtual camera are fed back to back to ``Preprocessor`` + the loaded model, pinned to one CPU;
   p50/p99 per frame and the **sustainable frame rate on one core** (frames per second of that loop).
   Rows for the bundle's INT8 TFLite, FP32 TFLite and FP32 ONNX artifacts (those present), at the
   model's input size and from a 128 px capture (resize included, as on the robot).
2. **Frame → PWM** through the whole pipeline at 100 Hz: the real-time two-process rig
   (:func:`hil_sim.rigs.balancer.run_realtime`: inference process + control process on the wall clock,
   the plant in the control process) balancing for ``--duration`` s; per frame the controller used,
   exposure → pins set, p50/p99, and each stage of the budget. Once with INT8, once with FP32.

The machine is shared and has 2 cores: quote the ratios (INT8 / FP32) measured here side by side.

    python benchmarks/balancer_pipeline.py                       # ~1 min
    python benchmarks/balancer_pipeline.py --frames 2000 --duration 10 --json bench.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np


def _pin_one_core() -> str:
    if hasattr(os, "sched_setaffinity"):
        cpu = sorted(os.sched_getaffinity(0))[-1]
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    return "not pinned (no sched_setaffinity)"


def frames_for(size_px: int, n: int, seed: int = 0) -> list[np.ndarray]:
    from hil_sim.devices.camera import Augment, render

    rng = np.random.default_rng(seed)
    angles = rng.uniform(-0.3, 0.3, n)
    return [render(float(a), size_px, scene_seed=0, augment=Augment(noise_std=2.0, seed=i)) for i, a in enumerate(angles)]


def frame_to_angle(bundle: Path, backend: str, precision: str, frames: list[np.ndarray], warmup: int = 50) -> dict:
    import edge.runtime
    from edge.apps.balancer import preprocessor_for

    model = edge.runtime.load(bundle, backend=backend, precision=precision, num_threads=1)
    pre = preprocessor_for(model)
    for f in frames[:warmup]:
        model(pre(f))
    times = np.empty(len(frames))
    pre_t = np.empty(len(frames))
    perf = time.perf_counter
    t_start = perf()
    for i, f in enumerate(frames):
        t0 = perf()
        x = pre(f)
        t1 = perf()
        float(np.asarray(model(x)).reshape(-1)[0])
        t2 = perf()
        times[i], pre_t[i] = t2 - t0, t1 - t0
    total = perf() - t_start
    return {"selection": str(model.selection.backend) + " " + str(model.selection.precision), "artifact": model.selection.artifact,
            "p50_ms": 1e3 * float(np.percentile(times, 50)), "p99_ms": 1e3 * float(np.percentile(times, 99)),
            "preprocess_p50_ms": 1e3 * float(np.percentile(pre_t, 50)), "fps_one_core": len(frames) / total}


def frame_to_pwm(bundle: Path, precision: str, duration_s: float) -> dict:
    from edge.apps.balancer import BalancerConfig, latency_budget
    from hil_sim.rigs.balancer import run_realtime

    run = run_realtime(BalancerConfig(), bundle=bundle, backend="tflite", precision=precision, duration_s=duration_s,
                       on_progress=lambda _line: None)
    m = run.metrics()
    rows = {r["stage"]: (1e3 * r["p50_s"], 1e3 * r["p99_s"]) for r in latency_budget(run.telemetry)}
    return {"balanced_s": m["balanced_s"], "fell": m["fell"], "frames": int(run.telemetry.n_frames),
            "overruns": m["loop"]["overruns"], "stages_ms": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default=None, help="camera-angle bundle (default models/camera_angle_64.edgebundle)")
    ap.add_argument("--frames", type=int, default=1000, help="frames per frame→angle row (default 1000)")
    ap.add_argument("--duration", type=float, default=8.0, help="seconds of each real-time frame→PWM run (default 8)")
    ap.add_argument("--no-pipeline", action="store_true", help="skip the real-time frame→PWM runs")
    ap.add_argument("--json", default=None, help="write every figure here")
    args = ap.parse_args()

    from edge.apps.balancer import default_bundle_path

    bundle = Path(args.bundle) if args.bundle else default_bundle_path(64)
    import edge.runtime

    probe = edge.runtime.load(bundle, backend="tflite", num_threads=1)
    size = int(probe.inputs[0].shape[1])
    have = {(a.format, a.precision) for a in probe.bundle.manifest.models}
    probe.close()
    results: dict = {"bundle": str(bundle), "input_px": size}

    # -- frame → angle, pinned to one core (in a child process, so the pipeline runs keep both cores)
    import multiprocessing as mp

    configs = [("tflite", "int8"), ("tflite", "fp32"), ("onnx", "fp32")]
    configs = [c for c in configs if (("tflite" if c[0] == "tflite" else "onnx"), c[1]) in have]
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        rows = pool.apply(_frame_rows, (str(bundle), configs, size, args.frames))
    results["frame_to_angle"] = rows
    print(f"frame → angle (preprocess + CNN), back to back, one core; {args.frames} frames; bundle {bundle.name} ({size} px)")
    print(f"{'configuration':<34} {'capture':>8} {'p50 ms':>8} {'p99 ms':>8} {'pre p50':>8} {'fps/core':>9}")
    for r in rows:
        print(f"{r['name']:<34} {r['capture_px']:>6}px {r['p50_ms']:8.3f} {r['p99_ms']:8.3f} {r['preprocess_p50_ms']:8.3f} {r['fps_one_core']:9.0f}")
    by = {(r["name"], r["capture_px"]): r for r in rows}
    for cap in (size, 128):
        i8, f32 = by.get((f"tflite int8", cap)), by.get((f"tflite fp32", cap))
        if i8 and f32:
            print(f"  INT8 / FP32 TFLite at {cap} px capture: latency p50 ratio {i8['p50_ms'] / f32['p50_ms']:.2f}, "
                  f"frame-rate ratio {i8['fps_one_core'] / f32['fps_one_core']:.2f}")

    if not args.no_pipeline:
        print(f"\nframe → PWM through the whole pipeline at 100 Hz (two processes, wall clock, {args.duration:g} s each)")
        results["frame_to_pwm"] = {}
        for precision in ("int8", "fp32"):
            r = frame_to_pwm(bundle, precision, args.duration)
            results["frame_to_pwm"][precision] = r
            print(f"  {precision}: balanced {r['balanced_s']:.1f} s{' (FELL)' if r['fell'] else ''}, {r['frames']} frames used, "
                  f"loop overruns {r['overruns']}")
            for stage, (p50, p99) in r["stages_ms"].items():
                print(f"    {stage:<52} p50 {p50:7.3f} ms  p99 {p99:7.3f} ms")
        a, b = results["frame_to_pwm"]["int8"]["stages_ms"], results["frame_to_pwm"]["fp32"]["stages_ms"]
        key = "frame → PWM, end to end"
        print(f"  INT8 / FP32 frame → PWM p50 ratio {a[key][0] / b[key][0]:.2f}, p99 ratio {a[key][1] / b[key][1]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


def _frame_rows(bundle: str, configs, size: int, n: int) -> list[dict]:
    pinned = _pin_one_core()
    rows = []
    for capture in (size, 128):
        frames = frames_for(capture, n)
        for backend, precision in configs:
            r = frame_to_angle(Path(bundle), backend, precision, frames)
            r.update(name=f"{backend} {precision}", capture_px=capture, pinning=pinned)
            rows.append(r)
    return rows


if __name__ == "__main__":
    main()
