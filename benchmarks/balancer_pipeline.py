"""The balancer's camera pipeline, INT8 against FP32, side by side in one run.

1. **Frame → angle** (preprocess + CNN, the inference process's work per frame): virtual-camera frames
   at the bundle's capture size (128 px, area-resized to the model's 64 px) go back to back through
   ``Preprocessor`` + the loaded model, one thread, pinned to one CPU, every artifact interleaved frame
   by frame; p50/p99 per frame and the **sustainable frame rate on one core** (1 / mean). Rows for the
   bundle's INT8 TFLite, FP32 TFLite, FP32 and INT8 ONNX artifacts (those present).
2. **Frame → PWM** through the whole pipeline at 100 Hz: the real-time two-process rig
   (:func:`hil_sim.rigs.balancer.run_realtime`: inference process + control process on the wall clock,
   the plant in the control process) balancing for ``--duration`` s, the control loop phase-locked
   ``--phase`` after each exposure; per frame the controller used, every stage of the budget and
   exposure → pins set, p50/p99. Once with INT8, once with FP32. (Camera capture here includes the
   virtual camera's rendering, a HIL cost.)

The machine is shared and has 2 cores: quote the ratios (INT8 / FP32) measured here side by side.

    python benchmarks/balancer_pipeline.py                       # ~1 min
    python benchmarks/balancer_pipeline.py --frames 2000 --duration 10 --json bench.json
"""

from __future__ import annotations

import argparse
import json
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


def frame_to_angle(bundle: Path, configs: list[tuple[str, str]], frames: list[np.ndarray], warmup: int = 50) -> list[dict]:
    """Preprocess + model call per frame for every configuration, interleaved frame by frame (the
    order rotating), so a load change on the shared machine hits every configuration alike."""
    import edge.runtime
    from edge.apps.balancer import preprocessor_for

    models = [edge.runtime.load(bundle, backend=b, precision=p, num_threads=1) for b, p in configs]
    pres = [preprocessor_for(m) for m in models]
    for m, pre in zip(models, pres, strict=True):
        for f in frames[:warmup]:
            m(pre(f))
    n, k = len(frames), len(models)
    total = np.empty((k, n))
    pre_t = np.empty((k, n))
    perf = time.perf_counter
    for i, f in enumerate(frames):
        for j in range(k):
            c = (i + j) % k
            t0 = perf()
            x = pres[c](f)
            t1 = perf()
            float(np.asarray(models[c](x)).reshape(-1)[0])
            t2 = perf()
            total[c, i], pre_t[c, i] = t2 - t0, t1 - t0
    rows = []
    for c, (m, (b, p)) in enumerate(zip(models, configs, strict=True)):
        rows.append({"name": f"{b} {p}", "artifact": m.selection.artifact,
                     "p50_ms": 1e3 * float(np.percentile(total[c], 50)), "p99_ms": 1e3 * float(np.percentile(total[c], 99)),
                     "mean_ms": 1e3 * float(total[c].mean()), "preprocess_p50_ms": 1e3 * float(np.percentile(pre_t[c], 50)),
                     "fps_one_core": 1.0 / float(total[c].mean())})
        m.close()
    return rows


def frame_to_pwm(bundle: Path, precision: str, duration_s: float, phase_s: float) -> dict:
    from edge.apps.balancer import BalancerConfig, latency_budget
    from hil_sim.rigs.balancer import run_realtime

    run = run_realtime(BalancerConfig(), bundle=bundle, backend="tflite", precision=precision, duration_s=duration_s,
                       on_progress=lambda _line: None, control_phase_s=phase_s)
    m = run.metrics()
    rows = {r["stage"]: (1e3 * r["p50_s"], 1e3 * r["p99_s"]) for r in latency_budget(run.telemetry)}
    return {"balanced_s": m["balanced_s"], "fell": m["fell"], "frames": int(run.telemetry.n_frames),
            "overruns": m["loop"]["overruns"], "stages_ms": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default=None, help="camera-angle bundle (default models/camera_angle_64.edgebundle)")
    ap.add_argument("--frames", type=int, default=1000, help="frames per frame→angle row (default 1000)")
    ap.add_argument("--duration", type=float, default=8.0, help="seconds of each real-time frame→PWM run (default 8)")
    ap.add_argument("--phase", type=float, default=0.008, help="control loop phase after each exposure, s (default 0.008)")
    ap.add_argument("--no-pipeline", action="store_true", help="skip the real-time frame→PWM runs")
    ap.add_argument("--json", default=None, help="write every figure here")
    args = ap.parse_args()

    from edge.apps.balancer import default_bundle_path

    bundle = Path(args.bundle) if args.bundle else default_bundle_path(64)
    import edge.runtime

    probe = edge.runtime.load(bundle, backend="tflite", num_threads=1)
    size = int(probe.inputs[0].shape[1])
    have = {(a.format, a.precision) for a in probe.bundle.manifest.models if "edgetpu" not in a.file}
    probe.close()
    results: dict = {"bundle": str(bundle), "input_px": size}

    # -- frame → angle, pinned to one core (in a child process, so the pipeline runs keep both cores)
    import multiprocessing as mp

    from edge.apps.balancer import camera_size_for

    probe = edge.runtime.load(bundle, backend="tflite", num_threads=1)
    capture = camera_size_for(probe)
    probe.close()
    configs = [("tflite", "int8"), ("tflite", "fp32"), ("onnx", "fp32"), ("onnx", "int8")]
    configs = [c for c in configs if (c[0], c[1]) in have]
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        rows, pinned = pool.apply(_frame_rows, (str(bundle), configs, capture, args.frames))
    results["frame_to_angle"] = {"capture_px": capture, "pinning": pinned, "rows": rows}
    print(f"frame → angle (preprocess {capture} px → {size} px + CNN), back to back, interleaved, one core ({pinned}); "
          f"{args.frames} frames; {bundle.name}")
    print(f"{'configuration':<14} {'p50 ms':>8} {'p99 ms':>8} {'mean ms':>8} {'pre p50':>8} {'fps/core':>9}")
    for r in rows:
        print(f"{r['name']:<14} {r['p50_ms']:8.3f} {r['p99_ms']:8.3f} {r['mean_ms']:8.3f} {r['preprocess_p50_ms']:8.3f} {r['fps_one_core']:9.0f}")
    by = {r["name"]: r for r in rows}
    if "tflite int8" in by and "tflite fp32" in by:
        i8, f32 = by["tflite int8"], by["tflite fp32"]
        print(f"  INT8 / FP32 (TFLite): p50 latency ratio {i8['p50_ms'] / f32['p50_ms']:.2f}, "
              f"p99 {i8['p99_ms'] / f32['p99_ms']:.2f}, frame-rate ratio {i8['fps_one_core'] / f32['fps_one_core']:.2f}")

    if not args.no_pipeline:
        print(f"\nframe → PWM through the whole pipeline at 100 Hz (two processes, wall clock, {args.duration:g} s each; "
              f"control loop phase-locked {1e3 * args.phase:.0f} ms after each exposure)")
        results["frame_to_pwm"] = {}
        for precision in ("int8", "fp32"):
            r = frame_to_pwm(bundle, precision, args.duration, args.phase)
            results["frame_to_pwm"][precision] = r
            print(f"  {precision}: balanced {r['balanced_s']:.1f} s{' (FELL)' if r['fell'] else ''}, {r['frames']} frames used, "
                  f"loop overruns {r['overruns']}")
            for stage, (p50, p99) in r["stages_ms"].items():
                print(f"    {stage:<52} p50 {p50:7.3f} ms  p99 {p99:7.3f} ms")
        a, b = results["frame_to_pwm"]["int8"]["stages_ms"], results["frame_to_pwm"]["fp32"]["stages_ms"]
        for key in ("frame → angle in the slot (the three above + write)", "frame → PWM, end to end"):
            print(f"  INT8 / FP32 {key}: p50 ratio {a[key][0] / b[key][0]:.2f}, p99 ratio {a[key][1] / b[key][1]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


def _frame_rows(bundle: str, configs, capture_px: int, n: int) -> tuple[list[dict], str]:
    pinned = _pin_one_core()
    return frame_to_angle(Path(bundle), configs, frames_for(capture_px, n)), pinned


if __name__ == "__main__":
    main()
