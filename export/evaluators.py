"""Thin raw-tensor evaluators for the stage checks inside the pipeline.

They run one artifact on *model-side* tensors (normalised, in the artifact's own layout) and return
float outputs; the TFLite one quantises and dequantises with each tensor's own scale/zero-point.
User-facing parity on the finished bundle goes through :func:`edge.runtime.load` instead, the code
path the device runs; these only gate the intermediate stages before a bundle exists.

Example::

    run = OnnxRaw(onnx_bytes)
    outs = run({"features": x_norm})        # list of arrays in graph output order
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from edge.errors import missing_extra


class OnnxRaw:
    """onnxruntime session over model bytes, one thread, CPU."""

    def __init__(self, model: bytes) -> None:
        try:
            import onnxruntime as ort
        except ImportError as exc:
            raise missing_extra("onnxruntime", "export", exc) from exc
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        self.session = ort.InferenceSession(model, sess_options=opts, providers=["CPUExecutionProvider"])
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]

    def __call__(self, feeds: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        return [np.asarray(o, dtype=np.float32) for o in self.session.run(None, {k: np.asarray(v, np.float32) for k, v in feeds.items()})]

    def run_many(self, feeds: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        """Run sample by sample (static batch 1); arrays are stacked on axis 0 with batch squeezed."""
        return _run_many(self, feeds)


class TfliteRaw:
    """ai-edge-litert interpreter over model bytes, without default delegates (reference kernels
    give the numbers the device's CPU path gives), quantising int8/int16 I/O from the tensor's own
    parameters."""

    def __init__(self, model: bytes) -> None:
        interpreter_cls, resolver = tflite_interpreter()
        kwargs = {"model_content": model, "num_threads": 1}
        if resolver is not None:
            kwargs["experimental_op_resolver_type"] = resolver
        self.interpreter = interpreter_cls(**kwargs)
        self.interpreter.allocate_tensors()
        self.inputs = self.interpreter.get_input_details()
        self.outputs = self.interpreter.get_output_details()
        self.input_names = [d["name"] for d in self.inputs]
        self.output_names = [d["name"] for d in self.outputs]

    def __call__(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        for d in self.inputs:
            self.interpreter.set_tensor(d["index"], quantise(np.asarray(feeds[d["name"]], np.float32), d))
        self.interpreter.invoke()
        return {d["name"]: dequantise(self.interpreter.get_tensor(d["index"]), d) for d in self.outputs}


def tflite_interpreter():
    """(Interpreter class, op resolver without default delegates or None)."""
    try:
        from ai_edge_litert import interpreter as litert
    except ImportError as exc:
        raise missing_extra("ai-edge-litert (TFLite interpreter)", "export", exc) from exc
    resolver = getattr(getattr(litert, "OpResolverType", None), "BUILTIN_WITHOUT_DEFAULT_DELEGATES", None)
    return litert.Interpreter, resolver


def quantise(x: np.ndarray, detail: Mapping) -> np.ndarray:
    dtype = np.dtype(detail["dtype"])
    if dtype.kind == "f":
        return x.astype(dtype)
    scale, zero = detail["quantization"]
    info = np.iinfo(dtype)
    return np.clip(np.round(x / scale) + zero, info.min, info.max).astype(dtype)


def dequantise(q: np.ndarray, detail: Mapping) -> np.ndarray:
    if np.dtype(detail["dtype"]).kind == "f":
        return np.asarray(q, dtype=np.float32)
    scale, zero = detail["quantization"]
    return ((q.astype(np.float32) - zero) * scale).astype(np.float32)


def _run_many(run, feeds: Mapping[str, np.ndarray]) -> list[np.ndarray]:
    n = len(next(iter(feeds.values())))
    rows: list[Sequence[np.ndarray]] = []
    for i in range(n):
        out = run({k: v[i:i + 1] for k, v in feeds.items()})
        rows.append(list(out.values()) if isinstance(out, dict) else out)
    return [np.concatenate([r[j] for r in rows], axis=0) for j in range(len(rows[0]))]
