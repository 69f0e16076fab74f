"""Export wall time per stage and model, and INT8 TFLite vs FP32 ONNX latency through `edge bench --compare`.

Builds the project's model families at their real sizes (the van MLP 6->30->60->90->180->90->2, the
traction GRU 20 steps x 29 features x 64 units, the hybrid 2-layer LSTM, the MobileNetV2-style 64 px
leaning-angle CNN), trains each briefly on synthetic data so its outputs vary (these are *not* the
shipped models: those come from real data in other issues), exports each to a bundle in a temporary
directory, then runs, for each bundle, the exact command

    edge bench BUNDLE --compare onnx,tflite-fp32,tflite-int8 --runs N --threads 1 --quiet --json OUT

and reports latency ratios measured side by side in one process. Usage::

    python benchmarks/export_bench.py [--models mlp,gru,lstm,cnn] [--runs 2000] [--json results.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from export import ExportOptions, export_bundle  # noqa: E402
from export.train import apply_normalisation, fit, fit_normalisation  # noqa: E402


def mlp_case(rng):
    from export.models.mlp import roll_sideslip_mlp

    # Bounded inputs, as real sensor ranges are: the evaluation tail then lies inside the calibration
    # range (a normal draw puts ~2 % of tail samples outside it, where INT8 clips, and fails the gate).
    x = rng.uniform([-6, -6, -0.6, -0.9, -0.3, 0], [6, 6, 0.6, 0.9, 0.3, 30], size=(2000, 6)).astype(np.float32)
    y = np.stack([0.05 * x[:, 1] + 0.1 * x[:, 2] + 0.01 * np.tanh(x[:, 0]),
                  0.02 * x[:, 3] * x[:, 5] / 15 - 0.1 * x[:, 4]], 1).astype(np.float32)
    nx, ny = fit_normalisation(x), fit_normalisation(y)
    model = roll_sideslip_mlp()
    fit(model, apply_normalisation(x, nx), apply_normalisation(y, ny), epochs=20, lr=1e-3)
    spec = {"model": {"name": "roll_sideslip_bench", "version": "0.0.0", "task": "regression"}, "rate_hz": 50,
            "inputs": [{"name": "features", "shape": [1, 6], "normalisation": nx}],
            "outputs": [{"name": "state", "shape": [1, 2], "feature_names": ["roll_rad", "sideslip_rad"],
                         "units": ["rad", "rad"], "normalisation": ny}]}
    return model, spec, {"features": x}


def gru_case(rng):
    from export.models.recurrent import traction_gru

    x = rng.uniform(-2, 2, size=(800, 20, 29)).astype(np.float32)
    labels = ((x[:, -5:, 0].mean(1) + 0.5 * x[:, -3:, 1].mean(1)) > 0.3).astype(np.int64)
    nx = fit_normalisation(x)
    model = traction_gru(n_features=29, window=20, hidden=64, n_classes=2)
    fit(model, apply_normalisation(x, nx), labels, loss="cross_entropy", epochs=8, lr=3e-3)
    spec = {"model": {"name": "traction_gru_bench", "version": "0.0.0", "task": "classification"}, "rate_hz": 20,
            "inputs": [{"name": "sequence", "shape": [1, 20, 29], "layout": "NTC", "normalisation": nx}],
            "outputs": [{"name": "logits", "shape": [1, 2], "class_labels": ["grip", "traction_loss"]}]}
    return model, spec, {"sequence": x, "labels": labels}


def lstm_case(rng):
    from export.models.recurrent import hybrid_lstm

    x = rng.uniform(-2, 2, size=(800, 50, 8)).astype(np.float32)
    y = (x[:, -10:, 0].mean(1) * 0.5 + np.tanh(x[:, -5:, 1].mean(1)))[:, None].astype(np.float32)
    nx, ny = fit_normalisation(x), fit_normalisation(y)
    model = hybrid_lstm(n_features=8, window=50, hidden=96, fc=32)
    fit(model, apply_normalisation(x, nx), apply_normalisation(y, ny), epochs=6, lr=3e-3)
    spec = {"model": {"name": "hybrid_lstm_bench", "version": "0.0.0", "task": "regression"}, "rate_hz": 100,
            "inputs": [{"name": "sequence", "shape": [1, 50, 8], "layout": "NTC", "normalisation": nx}],
            "outputs": [{"name": "yaw_rate_correction", "shape": [1, 1], "units": ["rad/s"], "normalisation": ny}]}
    return model, spec, {"sequence": x}


def cnn_case(rng, size=64):
    from export.models.cnn import mobilenet_v2_angle, tilted_bar_frames

    frames, angle = tilted_bar_frames(rng, 400, size, bar_width=0.06)
    nx, ny = fit_normalisation(frames), fit_normalisation(angle[:, None])
    model = mobilenet_v2_angle(input_size=size, width_mult=0.35)
    fit(model, apply_normalisation(frames, nx), apply_normalisation(angle[:, None], ny), epochs=6, lr=2e-3,
        channels_first=True)
    spec = {"model": {"name": "lean_angle_cnn_bench", "version": "0.0.0", "task": "regression"}, "rate_hz": 100,
            "inputs": [{"name": "image", "shape": [1, size, size, 3], "layout": "NHWC", "normalisation": nx}],
            "outputs": [{"name": "angle", "shape": [1, 1], "feature_names": ["lean_angle_rad"], "units": ["rad"],
                         "normalisation": ny}]}
    return model, spec, {"image": frames}


CASES = {"mlp": mlp_case, "gru": gru_case, "lstm": lstm_case, "cnn": cnn_case}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="mlp,gru,lstm,cnn")
    ap.add_argument("--runs", type=int, default=2000)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    import torch

    torch.manual_seed(0)
    torch.set_num_threads(1)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.models.split(","):
            rng = np.random.default_rng(0)
            t = time.perf_counter()
            model, spec, data = CASES[name](rng)
            train_s = time.perf_counter() - t
            out = Path(tmp) / f"{name}.edgebundle"
            t = time.perf_counter()
            res = export_bundle(model, spec, data, out, options=ExportOptions(),
                                progress=lambda m, name=name: print(f"  {name}: {m}", file=sys.stderr))
            total_s = time.perf_counter() - t
            bench_json = Path(tmp) / f"{name}.bench.json"
            cmd = [sys.executable, "-m", "edge", "bench", str(out), "--compare", "onnx,tflite-fp32,tflite-int8",
                   "--runs", str(args.runs), "--threads", "1", "--quiet", "--json", str(bench_json)]
            subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
            bench = json.loads(bench_json.read_text())
            p50 = {r["name"]: r["p50_ms"] for r in bench["results"]}
            mean = {r["name"]: r["mean_ms"] for r in bench["results"]}
            m = res.manifest
            parity = {}
            for a in m["artifacts"]:
                if a.get("role") != "model":
                    continue
                for _out_name, met in a["parity"].items():
                    if met["kind"] == "classification":
                        parity[a["file"]] = {"agreement": met["argmax_agreement"], "f1_delta": met["f1_delta"]}
                    else:
                        parity[a["file"]] = {c: {"rmse": v["rmse"], "max_abs": v["max_abs"]} for c, v in met["columns"].items()}
            results[name] = {
                "train_s": round(train_s, 2),
                "export_total_s": round(total_s, 2),
                "stage_s": {s.name: round(s.seconds, 2) for s in res.stages},
                "macs": next(a["macs"] for a in m["artifacts"] if a["file"] == "model.onnx"),
                "size_bytes": {a["file"]: a["size_bytes"] for a in m["artifacts"] if a.get("role") == "model"},
                "latency_p50_ms": p50,
                "latency_mean_ms": mean,
                "ratio_int8_tflite_over_fp32_onnx_p50": None,
                "edgetpu": m["parity"]["edgetpu"]["first_unsupported"],
                "parity": parity,
                "bench_command": "edge bench BUNDLE " + " ".join(cmd[5:-2]) + " --json OUT",
            }
            keys = list(p50)
            onnx_key = next(k for k in keys if "onnx" in k)
            int8_key = next(k for k in keys if "int8" in k)
            fp32_key = next(k for k in keys if "fp32" in k and "tflite" in k)
            results[name]["ratio_int8_tflite_over_fp32_onnx_p50"] = round(p50[int8_key] / p50[onnx_key], 3)
            results[name]["ratio_int8_tflite_over_fp32_tflite_p50"] = round(p50[int8_key] / p50[fp32_key], 3)
            print(json.dumps({name: results[name]}, indent=1), flush=True)
    print("\n| model | MACs | export s (onnx / int8 onnx / tflite / parity) | p50 ms ONNX fp32 / TFLite fp32 / TFLite int8 | int8 TFLite / fp32 ONNX |")
    print("|---|---|---|---|---|")
    for name, r in results.items():
        s = r["stage_s"]
        p = list(r["latency_p50_ms"].values())
        print(f"| {name} | {r['macs']} | {r['export_total_s']} ({s['onnx']} / {s['onnx_int8']} / {s['tflite']} / {s['parity']}) "
              f"| {' / '.join(f'{v:.4f}' for v in p)} | {r['ratio_int8_tflite_over_fp32_onnx_p50']} |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
