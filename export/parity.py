"""Parity of an artifact against the torch module, in output units, and the gates it must pass.

Regression outputs: per column (feature) max abs error and RMSE in the output's units; the relative
gates scale with the output's normalisation (else the reference's spread on the evaluation set). Classification outputs:
argmax agreement with torch and macro-F1 — against the labels when the evaluation set has them
(``f1_delta`` = artifact F1 − torch F1), otherwise against torch's own predictions (``f1_delta`` =
F1 − 1).

Example::

    m = regression_metrics(pred, ref, ["roll_rad", "sideslip_rad"])
    failures = check_gates("model_int8.tflite", "int8", plan, m, Gates(), "regression")
"""

from __future__ import annotations

from typing import Any

import numpy as np

from export.data import SampleSet
from export.spec import ExportSpec, Gates, TensorPlan


def regression_metrics(pred: np.ndarray, ref: np.ndarray, columns: list[str],
                       output_scale: np.ndarray | None = None) -> dict[str, Any]:
    """Per column: max abs error, RMSE (output units), the reference's std, and the scale the
    relative gates use: the output's normalisation scale (the training targets' std, or max − min
    for minmax) when the output has one — the meaningful spread of the quantity, independent of how
    varied the evaluation set happens to be — else the reference's std on the evaluation set."""
    err = (pred.astype(np.float64) - ref.astype(np.float64)).reshape(len(pred), -1)
    ref2 = ref.astype(np.float64).reshape(len(ref), -1)
    width = err.shape[1]
    cols = columns if len(columns) == width else [str(i) for i in range(width)]
    scale = None if output_scale is None else np.broadcast_to(np.asarray(output_scale, np.float64), (width,))
    per = {}
    for j, c in enumerate(cols):
        ref_std = float(np.std(ref2[:, j]))
        per[c] = {
            "max_abs": float(np.max(np.abs(err[:, j]))),
            "rmse": float(np.sqrt(np.mean(err[:, j] ** 2))),
            "reference_std": ref_std,
            "gate_scale": float(scale[j]) if scale is not None else ref_std,
            "gate_scale_basis": "output normalisation" if scale is not None else "reference std",
        }
    return {"kind": "regression", "samples": int(len(pred)), "columns": per}


def macro_f1(pred: np.ndarray, truth: np.ndarray, n_classes: int) -> float:
    scores = []
    for k in range(n_classes):
        tp = np.sum((pred == k) & (truth == k))
        fp = np.sum((pred == k) & (truth != k))
        fn = np.sum((pred != k) & (truth == k))
        if tp + fp + fn == 0:
            continue  # class absent from both: no evidence either way
        scores.append(2 * tp / (2 * tp + fp + fn))
    return float(np.mean(scores)) if scores else 1.0


def classification_metrics(pred_logits: np.ndarray, ref_logits: np.ndarray, labels: np.ndarray | None) -> dict[str, Any]:
    n_classes = pred_logits.shape[-1]
    p = np.argmax(pred_logits.reshape(len(pred_logits), -1), axis=1)
    r = np.argmax(ref_logits.reshape(len(ref_logits), -1), axis=1)
    out: dict[str, Any] = {
        "kind": "classification",
        "samples": int(len(p)),
        "argmax_agreement": float(np.mean(p == r)),
        "logit_max_abs": float(np.max(np.abs(pred_logits - ref_logits))),
    }
    if labels is not None:
        f1 = macro_f1(p, labels, n_classes)
        f1_ref = macro_f1(r, labels, n_classes)
        out.update({"f1_against": "labels", "f1": f1, "f1_torch": f1_ref, "f1_delta": f1 - f1_ref,
                    "accuracy": float(np.mean(p == labels)), "accuracy_torch": float(np.mean(r == labels))})
    else:
        f1 = macro_f1(p, r, n_classes)
        out.update({"f1_against": "torch predictions", "f1": f1, "f1_delta": f1 - 1.0})
    return out


def _abs_gate(table: dict[str, float], output: str, column: str) -> float | None:
    return table.get(f"{output}.{column}", table.get(output))


def check_gates(artifact: str, precision: str, plan: TensorPlan, metrics: dict[str, Any], gates: Gates) -> list[dict[str, Any]]:
    """Failures (dicts with a ``message``) of one artifact's output against the gates; [] if it passes."""
    quantised = precision != "fp32"
    failures = []
    if metrics["kind"] == "classification":
        need = gates.int8_min_agreement if quantised else gates.fp32_min_agreement
        got = metrics["argmax_agreement"]
        if got < need:
            failures.append({"artifact": artifact, "output": plan.name, "metric": "argmax_agreement", "value": got, "gate": need,
                             "message": f"{artifact}: output {plan.name!r}: argmax agrees with torch on {got:.1%} of samples, "
                                        f"gate {need:.1%} (short by {need - got:.1%})"})
        drop = -metrics["f1_delta"]
        if drop > gates.max_f1_drop:
            failures.append({"artifact": artifact, "output": plan.name, "metric": "f1_delta", "value": metrics["f1_delta"],
                             "gate": -gates.max_f1_drop,
                             "message": f"{artifact}: output {plan.name!r}: macro-F1 ({metrics['f1_against']}) drops by "
                                        f"{drop:.3f}, gate {gates.max_f1_drop:.3f}"})
        return failures
    units = None
    for column, m in metrics["columns"].items():
        scale = max(m.get("gate_scale", m["reference_std"]), 1e-12)
        for metric, rel_gate, table in (
            ("rmse", gates.int8_rmse_rel if quantised else gates.fp32_rmse_rel, gates.rmse_abs),
            ("max_abs", gates.int8_max_abs_rel if quantised else gates.fp32_max_abs_rel, gates.max_abs),
        ):
            absolute = _abs_gate(table, plan.name, column)
            limit = absolute if absolute is not None else rel_gate * scale
            value = m[metric]
            if value > limit:
                basis = m.get("gate_scale_basis", "reference std")
                how = "absolute gate" if absolute is not None else f"gate {rel_gate:g} x {basis} scale {scale:.4g}"
                failures.append({
                    "artifact": artifact, "output": plan.name, "column": column, "metric": metric,
                    "value": value, "gate": limit,
                    "message": f"{artifact}: output {plan.name}[{column}]: {metric} {value:.4g} exceeds {limit:.4g} "
                               f"({how}; {value / limit:.1f}x over){' ' + units if units else ''}",
                })
    return failures


def gate_hint(failures: list[dict[str, Any]], per_channel: bool, activations: str, n_calibration: int) -> str:
    quantised = any("int8" in f["artifact"] or "int16" in f["artifact"] for f in failures)
    if not quantised:
        return ("An FP32 artifact differs from torch: this is a conversion bug, not quantisation. Check the "
                "module's layouts (module_layout in the spec) and that it is deterministic in eval().")
    tips = []
    if not per_channel:
        tips.append("per-channel weight quantisation (drop --no-per-channel)")
    tips.append(f"more or more representative calibration data (now {n_calibration} samples; cover the whole "
                "operating range, with real samples rather than noise)")
    if activations != "int16":
        tips.append("int16 activations (--int16-activations: 16-bit activations, 8-bit weights)")
    tips.append("or, if the loss is acceptable, looser gates (--gate)")
    return "What to try: " + "; ".join(tips) + "."


def parity_line(per_output: dict[str, Any]) -> str:
    """One progress line from one artifact's metrics per output (agreement and F1, or RMSE and max per column)."""
    parts = []
    for name, m in per_output.items():
        if m["kind"] == "classification":
            parts.append(f"{name}: agreement {m['argmax_agreement']:.1%}, F1 delta {m['f1_delta']:+.3f}")
        else:
            for col, c in m["columns"].items():
                parts.append(f"{name}[{col}] rmse {c['rmse']:.3g} max {c['max_abs']:.3g}")
    return "; ".join(parts)


def range_coverage(spec: ExportSpec, calib: SampleSet, evalset: SampleSet) -> dict[str, Any]:
    """Per input: how many evaluation samples hold a value outside the calibration set's range (per
    feature of the last axis). Quantised artifacts clip such values, so they explain large errors."""
    out: dict[str, Any] = {}
    for t in spec.inputs:
        width = t.shape[-1]
        c = calib.inputs[t.name].reshape(-1, width)
        lo, hi = c.min(axis=0), c.max(axis=0)
        e = evalset.inputs[t.name].reshape(len(evalset), -1, width)
        outside = (e < lo) | (e > hi)
        names = t.column_names()
        out[t.name] = {
            "samples": int(outside.any(axis=(1, 2)).sum()),
            "features": [names[j] for j in np.flatnonzero(outside.any(axis=(0, 1)))][:12],
        }
    return out
