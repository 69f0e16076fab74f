"""Graph facts for the manifest: op counts, estimated MACs, and the full-integer check of a TFLite model.

MACs count multiply-accumulates of the matrix ops (Gemm/MatMul/Conv in ONNX; FULLY_CONNECTED,
CONV_2D, DEPTHWISE_CONV_2D, BATCH_MATMUL, TRANSPOSE_CONV in TFLite) for one batch-1 inference;
elementwise ops are not counted.

Example::

    onnx_stats(onnx_bytes)     # {"ops": {"Gemm": 6, ...}, "macs": 38160}
    tflite_stats(tflite_bytes) # {"ops": {...}, "macs": ..., "integer": {"ok": True, ...}}
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from export.evaluators import tflite_interpreter

_INT_TYPES_INT8 = {np.dtype(np.int8), np.dtype(np.int32)}
_INT_TYPES_INT16 = _INT_TYPES_INT8 | {np.dtype(np.int16), np.dtype(np.int64)}


def onnx_stats(model_bytes: bytes) -> dict[str, Any]:
    import onnx
    from onnx import shape_inference

    model = shape_inference.infer_shapes(onnx.load_from_string(model_bytes))
    graph = model.graph
    shapes: dict[str, list[int]] = {}
    for vi in list(graph.value_info) + list(graph.input) + list(graph.output):
        dims = [d.dim_value for d in vi.type.tensor_type.shape.dim]
        shapes[vi.name] = dims
    for init in graph.initializer:
        shapes[init.name] = list(init.dims)
    macs = 0
    for node in graph.node:
        out = shapes.get(node.output[0]) if node.output else None
        if not out:
            continue
        if node.op_type in ("Gemm", "MatMul"):
            a = shapes.get(node.input[0])
            if a:
                trans_a = any(att.name == "transA" and att.i for att in node.attribute)
                k = a[-2] if (node.op_type == "Gemm" and trans_a) else a[-1]
                macs += int(np.prod(out)) * int(k)
        elif node.op_type == "Conv":
            w = shapes.get(node.input[1])
            if w and len(w) >= 3:
                macs += int(np.prod(out)) * int(np.prod(w[1:]))
    ops = Counter(n.op_type for n in graph.node)
    return {"ops": dict(sorted(ops.items())), "op_total": int(sum(ops.values())), "macs": int(macs)}


def tflite_ops(model_bytes: bytes) -> tuple[list[dict], dict[int, dict], dict[str, list[dict]]]:
    """(ops in execution order, tensor details by index, I/O details) read via the interpreter."""
    interpreter_cls, resolver = tflite_interpreter()
    kwargs = {"model_content": model_bytes}
    if resolver is not None:
        kwargs["experimental_op_resolver_type"] = resolver
    it = interpreter_cls(**kwargs)
    it.allocate_tensors()
    ops = [op for op in it._get_ops_details() if op["op_name"] != "DELEGATE"]
    tensors = {t["index"]: t for t in it.get_tensor_details()}
    io = {"inputs": it.get_input_details(), "outputs": it.get_output_details()}
    return ops, tensors, io


def tflite_stats(model_bytes: bytes, activations: str = "int8") -> dict[str, Any]:
    ops, tensors, io = tflite_ops(model_bytes)
    macs = 0
    for op in ops:
        name = op["op_name"]
        outs = [tensors[i] for i in op["outputs"] if i >= 0]
        ins = [tensors[i] for i in op["inputs"] if i >= 0]
        if not outs or not ins:
            continue
        out_elems = int(np.prod(outs[0]["shape"]))
        if name == "FULLY_CONNECTED" and len(ins) > 1:
            macs += out_elems * int(ins[1]["shape"][-1])
        elif name == "CONV_2D" and len(ins) > 1:
            macs += out_elems * int(np.prod(ins[1]["shape"][1:]))
        elif name == "DEPTHWISE_CONV_2D" and len(ins) > 1:
            w = ins[1]["shape"]
            macs += out_elems * int(w[1] * w[2])
        elif name == "BATCH_MATMUL":
            macs += out_elems * int(ins[0]["shape"][-1])
        elif name == "TRANSPOSE_CONV" and len(ins) > 1:
            w = ins[1]["shape"]
            macs += int(np.prod(ins[2]["shape"])) * int(w[0] * w[1] * w[2]) if len(ins) > 2 else 0
    counts = Counter(op["op_name"] for op in ops)
    return {
        "ops": dict(sorted(counts.items())),
        "op_total": int(sum(counts.values())),
        "macs": int(macs),
        "integer": integer_check(ops, io, activations) if activations else None,
    }


def integer_check(ops: list[dict], io: dict, activations: str = "int8") -> dict[str, Any]:
    """Prove every op is integer: each operand and result type of each op, and the I/O tensors.

    Allowed: int8 (and int16 with ``activations="int16"``) activations and weights, int32 biases and
    shape operands. Any float operand anywhere, or a float I/O tensor, is a violation.
    """
    allowed = _INT_TYPES_INT16 if activations == "int16" else _INT_TYPES_INT8
    io_type = np.dtype(np.int16 if activations == "int16" else np.int8)
    violations = []
    for op in ops:
        types = [np.dtype(t) for t in list(op["operand_types"]) + list(op["result_types"])]
        bad = sorted({str(t) for t in types if t not in allowed})
        if bad:
            violations.append(f"op #{op['index']} {op['op_name']} has {', '.join(bad)} tensors")
    for kind in ("inputs", "outputs"):
        for d in io[kind]:
            if np.dtype(d["dtype"]) != io_type:
                violations.append(f"{kind[:-1]} {d['name']!r} is {np.dtype(d['dtype'])}, expected {io_type}")
    return {"ok": not violations, "activations": activations, "ops_checked": len(ops), "violations": violations}
