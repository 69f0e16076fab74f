"""Frame-to-angle latency of the camera leaning-angle bundles: preprocess + CNN, on one core.

For each bundle (64 and 96 px) and each TFLite artifact (INT8, the device's, and FP32, the obvious
alternative), one call is what the balancer does per camera frame::

    x = Preprocessor((size, size))(frame)      # 128x128 RGB uint8 -> (1, size, size, 3) float 0..1
    lean_rad = float(model(x)[0, 0])           # edge.runtime model: normalise, quantise, invoke, dequantise
    # (a bundle with a variance output returns (lean, log-variance): both are read, as the app does)

The frames are rendered beforehand by the virtual camera (rendering is the simulator's cost, not the
device's). The configurations run in alternating blocks in one process pinned to one core, so machine
noise hits them alike; the figures to quote are the ratios (INT8 / FP32, 96 / 64 px) and each
configuration's p50/p99 against the 10 ms period of the 100 Hz balancer. "Sustainable frames/s" is
1 / mean latency of back-to-back calls on that one core.

Usage::

    python benchmarks/camera_angle_latency.py [BUNDLE ...] [--calls 300] [--blocks 10] [--core 0] [--json out.json]

Default bundles: models/camera_angle_64.edgebundle and models/camera_angle_96.edgebundle (those present).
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
from edge.bundle import read_bundle  # noqa: E402
from edge.drivers.camera import Preprocessor  # noqa: E402

ARTIFACTS = (("INT8", "model_int8.tflite"), ("FP32", "model_fp32.tflite"))
PERIOD_S = 0.01  # the balancer's 100 Hz


def pin_to_core(core: int | None) -> str:
    if core is None or not hasattr(os, "sched_setaffinity"):
        return "not pinned"
    os.sched_setaffinity(0, {core})
    return f"pinned to core {core}"


def render_frames(n: int, seed: int = 11) -> list[np.ndarray]:
    from hil_sim.devices.camera import Augment, render

    rng = np.random.default_rng(seed)
    return [render(float(np.radians(rng.uniform(-30, 30))), 128, scene_seed=5_000_000 + i // 4,
                   augment=Augment.random(rng)) for i in range(n)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bundles", nargs="*", help="camera-angle bundles (default: the shipped 64 and 96 px ones)")
    p.add_argument("--calls", type=int, default=300, help="frames per configuration per block")
    p.add_argument("--blocks", type=int, default=10, help="alternating blocks")
    p.add_argument("--frames", type=int, default=64, help="distinct rendered frames cycled through")
    p.add_argument("--core", type=int, default=0, help="CPU core to pin to (-1: do not pin)")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    bundles = [Path(b) for b in args.bundles] or [b for b in (ROOT / "models" / "camera_angle_64.edgebundle",
                                                             ROOT / "models" / "camera_angle_96.edgebundle") if b.exists()]
    if not bundles:
        p.error("no bundles given and none shipped in models/")
    pinned = pin_to_core(None if args.core < 0 else args.core)
    frames = render_frames(args.frames)

    configs = []
    for path in bundles:
        size = read_bundle(path).manifest.inputs[0].shape[1]
        pre = Preprocessor((size, size))
        for precision, file in ARTIFACTS:
            model = rt.load(path, artifact=file, num_threads=1)
            configs.append({"bundle": str(path), "size": size, "precision": precision, "artifact": file,
                            "model": model, "pre": pre, "total": [], "preprocess": [], "infer": []})
    for c in configs:  # warm-up
        for f in frames[:20]:
            c["model"](c["pre"](f))

    perf = time.perf_counter
    for _ in range(args.blocks):
        for c in configs:
            model, pre = c["model"], c["pre"]
            tot, prep, inf = c["total"], c["preprocess"], c["infer"]
            for k in range(args.calls):
                frame = frames[k % len(frames)]
                t0 = perf()
                x = pre(frame)
                t1 = perf()
                y = model(x)
                lean_rad = float(y[0][0, 0]) if isinstance(y, tuple) else float(y[0, 0])
                log_var = float(y[1][0, 0]) if isinstance(y, tuple) else 0.0
                t2 = perf()
                tot.append(t2 - t0)
                prep.append(t1 - t0)
                inf.append(t2 - t1)
            c["last_lean_rad"] = lean_rad
            c["last_log_var"] = log_var

    results = []
    for c in configs:
        tot = np.asarray(c["total"]) * 1e3
        row = {
            "size": c["size"], "precision": c["precision"], "artifact": c["artifact"], "calls": int(tot.size),
            "p50_ms": float(np.percentile(tot, 50)), "p99_ms": float(np.percentile(tot, 99)), "mean_ms": float(tot.mean()),
            "preprocess_p50_ms": float(np.percentile(np.asarray(c["preprocess"]) * 1e3, 50)),
            "infer_p50_ms": float(np.percentile(np.asarray(c["infer"]) * 1e3, 50)),
            "frames_per_s": float(1e3 / tot.mean()),
            "within_100hz_period_fraction": float(np.mean(tot < PERIOD_S * 1e3)),
        }
        results.append(row)
    print(f"camera angle frame-to-angle latency, 1 thread, {pinned}, {args.blocks} blocks x {args.calls} calls")
    print(f"{'size':>4} {'prec':>5} {'p50 ms':>8} {'p99 ms':>8} {'pre p50':>8} {'cnn p50':>8} {'frames/s':>9} {'<10ms':>7}")
    for r in results:
        print(f"{r['size']:>4} {r['precision']:>5} {r['p50_ms']:>8.3f} {r['p99_ms']:>8.3f} {r['preprocess_p50_ms']:>8.3f} "
              f"{r['infer_p50_ms']:>8.3f} {r['frames_per_s']:>9.0f} {r['within_100hz_period_fraction']:>7.1%}")
    ratios = {}
    sizes = sorted({r["size"] for r in results})
    for s in sizes:
        i8 = next(r for r in results if r["size"] == s and r["precision"] == "INT8")
        f32 = next(r for r in results if r["size"] == s and r["precision"] == "FP32")
        ratios[f"int8_over_fp32_p50_{s}px"] = i8["p50_ms"] / f32["p50_ms"]
    if len(sizes) >= 2:
        for prec in ("INT8", "FP32"):
            a = next(r for r in results if r["size"] == sizes[-1] and r["precision"] == prec)
            b = next(r for r in results if r["size"] == sizes[0] and r["precision"] == prec)
            ratios[f"{sizes[-1]}px_over_{sizes[0]}px_p50_{prec.lower()}"] = a["p50_ms"] / b["p50_ms"]
    for k, v in ratios.items():
        print(f"  {k}: {v:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"pinned": pinned, "results": results, "ratios": ratios}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
