"""The runtime's call against the raw backend call on the same model, interleaved in one process.

For each backend it times, in alternating blocks so that machine noise hits all of them alike:

- ``raw``: the bare backend call on input already in the model's native form (ORT ``run_with_iobinding``
  on bound buffers; TFLite ``set_tensor`` / ``invoke`` / ``get_tensor``);
- ``raw+numpy``: the same plus the normalisation, INT8 quantise/dequantise a user would write by hand in
  numpy (the obvious alternative to using edge's model API);
- ``edge``: ``model(x)`` with floats in physical units, validation (shape, dtype, finiteness) included.

Usage::

    python benchmarks/runtime_overhead.py [BUNDLE] [--calls 20000] [--blocks 20]

Without BUNDLE it builds the 6-input MLP of ``tests/model_factory.py`` (the worst case: the model is so
small that overhead dominates).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import edge.runtime as rt  # noqa: E402
from edge.bundle import read_bundle  # noqa: E402


def raw_onnx(bundle, artifact):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(bundle.file(artifact.file), opts, providers=["CPUExecutionProvider"])
    i, o = sess.get_inputs()[0], sess.get_outputs()[0]
    x = np.zeros(i.shape, np.float32)
    y = np.zeros(o.shape, np.float32)
    binding = sess.io_binding()
    binding.bind_input(i.name, "cpu", 0, np.float32, x.shape, x.ctypes.data)
    binding.bind_output(o.name, "cpu", 0, np.float32, y.shape, y.ctypes.data)
    run = sess.run_with_iobinding

    def call(_x):
        run(binding)
        return y

    return call, x, y


def raw_tflite(bundle, artifact):
    Interpreter = rt.import_tflite().Interpreter
    it = Interpreter(model_content=bundle.file(artifact.file), num_threads=1)
    it.allocate_tensors()
    di, do = it.get_input_details()[0], it.get_output_details()[0]
    x = np.zeros(di["shape"], di["dtype"])
    set_tensor, invoke, get_tensor, ii, oi = it.set_tensor, it.invoke, it.get_tensor, di["index"], do["index"]

    def call(_x):
        set_tensor(ii, x)
        invoke()
        return get_tensor(oi)

    return call, x, (di, do, set_tensor, invoke, get_tensor)


def hand_written(bundle, artifact, model):
    """What a user writes without edge: normalise, quantise, invoke, dequantise, denormalise."""
    spec_in, spec_out = model.inputs[0], model.outputs[0]
    mean = np.asarray(spec_in.normalisation.offset, np.float32)
    std = np.asarray(spec_in.normalisation.scale, np.float32)
    omean = np.asarray(spec_out.normalisation.offset, np.float32) if spec_out.normalisation else np.float32(0)
    ostd = np.asarray(spec_out.normalisation.scale, np.float32) if spec_out.normalisation else np.float32(1)
    if artifact.format == "onnx":
        call, xbuf, y = raw_onnx(bundle, artifact)

        def run(x):
            xbuf[...] = (x - mean) / std
            return call(None) * ostd + omean

        return run
    call, xbuf, (di, do, set_tensor, invoke, get_tensor) = raw_tflite(bundle, artifact)
    s_in, z_in = di["quantization"]
    s_out, z_out = do["quantization"]
    ii, oi = di["index"], do["index"]

    if s_in == 0.0:  # a float model

        def run_float(x):
            set_tensor(ii, ((x - mean) / std).astype(np.float32))
            invoke()
            return get_tensor(oi) * ostd + omean

        return run_float

    def run(x):
        q = np.clip(np.rint((x - mean) / std / s_in + z_in), -128, 127).astype(np.int8)
        set_tensor(ii, q)
        invoke()
        return (get_tensor(oi).astype(np.float32) - z_out) * s_out * ostd + omean

    return run


def time_block(fn, x, n):
    out = np.empty(n)
    clock = time.perf_counter_ns
    for k in range(n):
        t = clock()
        fn(x)
        out[k] = clock() - t
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("bundle", nargs="?")
    ap.add_argument("--calls", type=int, default=20000, help="timed calls per variant (default 20000)")
    ap.add_argument("--blocks", type=int, default=20, help="interleaved blocks (default 20)")
    args = ap.parse_args()
    if args.bundle:
        path = Path(args.bundle)
    else:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
        from tests.model_factory import build_mlp_bundle, make_mlp

        path, _ = build_mlp_bundle(Path(tempfile.mkdtemp()), make_mlp(n_in=6, hidden=32, n_out=2))
    bundle = read_bundle(path)
    rng = np.random.default_rng(0)
    print(f"bundle {path.name}: runtime call vs raw backend call, {args.calls} calls each in {args.blocks} interleaved blocks, 1 thread")
    print(f"{'backend':<14}{'variant':<12}{'p50 µs':>9}{'p99 µs':>9}{'p50 ratio':>11}{'p99 ratio':>11}")
    for backend, precision in (("onnx", "fp32"), ("tflite", "fp32"), ("tflite", "int8")):
        try:
            model = rt.load(bundle, backend=backend, precision=precision, num_threads=1)
        except Exception as exc:  # an artifact this bundle does not carry
            print(f"{backend}-{precision}: skipped ({exc})")
            continue
        art = model.artifact
        raw = (raw_onnx if art.format == "onnx" else raw_tflite)(bundle, art)[0]
        variants = {"raw": raw, "raw+numpy": hand_written(bundle, art, model), "edge": model}
        spec = model.inputs[0]
        norm = spec.normalisation
        x = (np.asarray(norm.offset) + rng.standard_normal(spec.shape) * np.asarray(norm.scale)).astype(np.float32) \
            if norm else rng.standard_normal(spec.shape).astype(np.float32)
        samples = {k: [] for k in variants}
        per_block = max(1, args.calls // args.blocks)
        for fn in variants.values():
            time_block(fn, x, 200)  # warm-up
        for _ in range(args.blocks):
            for name, fn in variants.items():
                samples[name].append(time_block(fn, x, per_block))
        stats = {k: (np.percentile(np.concatenate(v), 50) / 1e3, np.percentile(np.concatenate(v), 99) / 1e3) for k, v in samples.items()}
        base50, base99 = stats["raw"]
        for name, (p50, p99) in stats.items():
            print(f"{backend + '-' + precision:<14}{name:<12}{p50:>9.2f}{p99:>9.2f}{p50 / base50:>10.2f}x{p99 / base99:>10.2f}x")
        e50, h50 = stats["edge"][0], stats["raw+numpy"][0]
        print(f"{'':<14}edge / raw+numpy: p50 {e50 / h50:.2f}x; edge overhead over raw: {e50 - base50:.1f} µs p50")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
