"""EdgeTPU: compile with ``edgetpu_compiler`` when it is on PATH; always check compatibility.

The check reads the full-integer TFLite model (tensor types, static shapes, ranks, ops in execution
order) against the Coral EdgeTPU requirements: 8-bit tensors (int32 only for biases and shape
operands), shapes fixed at compile time, tensors of at most 3 dimensions larger than 1 (the 3
innermost), and ops from the supported-op table. The compiler maps ops in order and stops at the
first one it cannot map: that op and everything after it run on the CPU. The report names it.

Example::

    report = compatibility_report(tflite_bytes)
    report["first_unsupported"]   # {"index": 3, "op": "GATHER", "reason": "..."} or None
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np

from export.graph_stats import tflite_ops

# The EdgeTPU supported-op table (Coral's "TensorFlow models on the Edge TPU", compiler 16), TFLite
# builtin names -> known limitation checked here (None: none checked).
SUPPORTED_OPS: dict[str, str | None] = {
    "ADD": None, "AVERAGE_POOL_2D": "no fused activation", "CONCATENATION": "no fused activation",
    "CONV_2D": None, "DEPTHWISE_CONV_2D": None, "EXPAND_DIMS": None,
    "FULLY_CONNECTED": "one-dimensional output",
    "L2_NORMALIZATION": None, "LOGISTIC": None, "MAX_POOL_2D": "no fused activation",
    "MAXIMUM": None, "MEAN": "reduction along x/y only", "MINIMUM": None, "MUL": None, "PACK": None,
    "PAD": "padding along x/y only", "PRELU": None, "QUANTIZE": None, "REDUCE_MAX": None,
    "REDUCE_MIN": None, "RELU": None, "RELU6": None, "RELU_N1_TO_1": None, "RESHAPE": None,
    "RESIZE_BILINEAR": None, "RESIZE_NEAREST_NEIGHBOR": None, "RSQRT": None, "SLICE": None,
    "SOFTMAX": "1-D input", "SPACE_TO_DEPTH": None, "SPLIT": None, "SQUARED_DIFFERENCE": None,
    "SQUEEZE": None, "STRIDED_SLICE": None, "SUB": None, "SUM": "reduction along x/y only",
    "TANH": None, "TRANSPOSE": None, "TRANSPOSE_CONV": None,
}
_EIGHT_BIT = {np.dtype(np.int8), np.dtype(np.uint8)}
_SMALL_INT = {np.dtype(np.int32), np.dtype(np.int64)}


def _rank_problem(shape) -> str | None:
    big = [d for d in shape if d > 1]
    if len(shape) > 3 and any(d > 1 for d in shape[:-3]):
        return f"shape {list(shape)} has a dimension > 1 outside the 3 innermost"
    if len(big) > 3:
        return f"shape {list(shape)} has more than 3 dimensions larger than 1"
    return None


def compatibility_report(model_bytes: bytes) -> dict[str, Any]:
    """Check an INT8 TFLite model against the EdgeTPU rules without the compiler."""
    ops, tensors, io = tflite_ops(model_bytes)
    problems: list[dict[str, Any]] = []
    for kind in ("inputs", "outputs"):
        for d in io[kind]:
            if np.dtype(d["dtype"]) not in _EIGHT_BIT:
                problems.append({"index": None, "op": None, "reason": f"model {kind[:-1]} {d['name']!r} is {np.dtype(d['dtype'])}, the EdgeTPU needs 8-bit I/O"})
            if any(s < 0 for s in d.get("shape_signature", d["shape"])):
                problems.append({"index": None, "op": None, "reason": f"model {kind[:-1]} {d['name']!r} has a dynamic shape"})
    # Activations are what ops produce (and the model inputs); everything else is a constant
    # (weights, biases, shape operands), to which the rank rule does not apply.
    activations = {i for op in ops for i in op["outputs"]} | {d["index"] for d in io["inputs"]}
    first = None
    per_op = []
    for op in ops:
        reasons = []
        name = op["op_name"]
        if name not in SUPPORTED_OPS:
            reasons.append(f"{name} is not in the EdgeTPU supported-op table")
        for role, indices in (("input", op["inputs"]), ("output", op["outputs"])):
            for i in indices:
                if i < 0:
                    continue
                t = tensors[i]
                dtype = np.dtype(t["dtype"])
                is_const = i not in activations
                if dtype not in _EIGHT_BIT and not (dtype in _SMALL_INT and is_const):
                    reasons.append(f"{role} tensor {t['name']!r} is {dtype}")
                if any(s < 0 for s in t.get("shape_signature", t["shape"])):
                    reasons.append(f"{role} tensor {t['name']!r} has a dynamic shape")
                rank = _rank_problem(list(t["shape"])) if not is_const else None
                if rank:
                    reasons.append(f"{role} tensor {t['name']!r}: {rank}")
        if name == "FULLY_CONNECTED":
            out = tensors[op["outputs"][0]]["shape"]
            if sum(1 for d in out if d > 1) > 1:
                reasons.append(f"FULLY_CONNECTED output {list(out)} is not one-dimensional")
        entry = {"index": int(op["index"]), "op": name, "ok": not reasons}
        if reasons:
            entry["reasons"] = reasons
            if first is None:
                first = {"index": int(op["index"]), "op": name, "reason": "; ".join(reasons)}
        per_op.append(entry)
    mapped = first["index"] if first else len(ops)
    return {
        "checked_without_compiler": True,
        "compatible": first is None and not problems,
        "model_problems": problems,
        "ops_total": len(ops),
        "ops_before_first_unsupported": mapped,
        "first_unsupported": first,
        "note": ("the EdgeTPU compiler maps ops in order and stops at the first op it cannot map; "
                 "that op and everything after it run on the CPU") if first else "every op maps to the EdgeTPU",
        "ops": per_op,
    }


def report_line(report: dict[str, Any]) -> str:
    """One line for the user from :func:`compatibility_report`: compatible, or where the CPU takes over."""
    if report["compatible"]:
        return "compatible: every op maps to the EdgeTPU"
    first = report["first_unsupported"]
    if first is None:
        return f"not compatible: {report['model_problems'][0]['reason']}"
    return (f"op #{first['index']} {first['op']} would be the first to run on the CPU "
            f"({first['reason']}); {report['ops_before_first_unsupported']} of {report['ops_total']} ops map")


def compiler_path() -> str | None:
    return shutil.which("edgetpu_compiler")


def compile_edgetpu(tflite_path: Path, outdir: Path, log_path: Path, timeout_s: float = 600.0) -> Path:
    """Run ``edgetpu_compiler -s`` on ``tflite_path``, keep its log, return the compiled model's path."""
    from export.errors import StageError

    exe = compiler_path()
    if exe is None:
        raise StageError("edgetpu", "edgetpu_compiler is not on PATH")
    outdir.mkdir(parents=True, exist_ok=True)
    try:
        proc = subprocess.run([exe, "-s", "-o", str(outdir), str(tflite_path)], capture_output=True, text=True,
                              timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired as exc:
        log_path.write_text(f"timed out after {timeout_s} s\n{exc.stdout or ''}{exc.stderr or ''}")
        raise StageError("edgetpu", f"edgetpu_compiler timed out after {timeout_s:.0f} s", log_path) from exc
    log_path.write_text(proc.stdout + proc.stderr)
    compiled = outdir / (tflite_path.stem + "_edgetpu.tflite")
    if proc.returncode != 0 or not compiled.exists():
        raise StageError("edgetpu", f"edgetpu_compiler exited with code {proc.returncode}", log_path)
    return compiled
