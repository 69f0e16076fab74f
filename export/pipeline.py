"""The export pipeline: a trained torch module -> one checked bundle.

Stages, each checked before the next (progress per stage; each stage's output captured in a log):

1. ``onnx``      — the module's export form (``export_form()`` when it has one, e.g. an unrolled GRU;
                   its parity with the trained module is measured first), traced with static shapes
                   and named inputs/outputs at the chosen opset; ``onnx.checker``; onnxruntime vs torch.
2. ``onnx_int8`` — ``onnxruntime.quantization.quantize_static``: QDQ, per-channel, calibration reader
                   over the calibration set.
3. ``tflite``    — onnx2tf -> SavedModel -> TensorFlow's converter: FP32 TFLite, and full-integer TFLite
                   (int8 I/O, every op integer, proved op by op) with a representative dataset drawn
                   from the calibration set; layouts: 2-D kept, 3-D (batch, time, features) kept,
                   4-D NCHW -> NHWC (the user-facing image layout).
4. ``edgetpu``   — ``edgetpu_compiler`` when on PATH (log kept, compiled model bundled); always a
                   compatibility report naming the first op that would fall back to the CPU.
5. ``parity``    — a provisional bundle is written and every artifact is run *through
                   ``edge.runtime.load``* (the device's code path) on the evaluation set held back
                   from calibration; metrics in output units against torch; gates; a miss fails the
                   export with no bundle written.
   ``evaluate``  — (when ``evaluate=`` is given) the task's own metrics, e.g. errors against ground
                   truth per held-out scenario, measured on the same runtime models; they become
                   the manifest's ``training.evaluation``.
6. ``bundle``    — manifest (sizes, op counts, MACs, parity, provenance, probe), probe.npz, final
                   bundle written and read back in the temporary directory, then moved into place.

Everything happens in a temporary directory beside the output; a failure never leaves a half
bundle, and the stage logs of a failed export are kept in ``<out>.export-logs/``.

Example::

    from export import export_bundle, ExportSpec
    result = export_bundle("export.models.mlp:roll_sideslip_mlp", ExportSpec.from_file("spec.json"),
                           calibration="calib.npz", out="models/roll_sideslip.edgebundle",
                           weights="roll_sideslip.safetensors")
    print(result.summary()["parity"])
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import importlib
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from edge.bundle import BUNDLE_SUFFIX, read_bundle, write_bundle
from edge.errors import missing_extra

from export import edgetpu
from export.data import SampleSet, load_samples
from export.errors import CalibrationError, ParityGateError, SpecError, StageError
from export.evaluators import OnnxRaw, TfliteRaw
from export.graph_stats import onnx_stats, tflite_stats
from export.parity import check_gates, classification_metrics, gate_hint, regression_metrics
from export.spec import ExportSpec, Gates, TensorPlan, denormalise, normalise
from export.stages import (StageRecord, convert_tflite, export_onnx, quantize_onnx, stage_log, tflite_bindings,
                           torch_forward)

Progress = Callable[[str], None]
Evaluate = Callable[[Mapping[str, Any]], Mapping[str, Any]]


@dataclass
class ExportOptions:
    """Knobs of one export. Defaults suit the project's models."""

    opset: int = 17
    eval_fraction: float = 0.2  # of the calibration file, held back (the tail) when no eval set is given
    per_channel: bool = True
    activations: str = "int8"  # "int8" or "int16" (16-bit activations, 8-bit weights)
    min_calibration_samples: int = 32
    min_eval_samples: int = 16
    max_calibration_samples: int = 500  # evenly spaced over the calibration set; INT8 ONNX calibration time grows with it
    probe_samples: int = 8
    edgetpu: str = "auto"  # "auto": compile when edgetpu_compiler is on PATH; "off": report only
    gates: Gates = field(default_factory=Gates)
    signing_key: Any = None  # an Ed25519 private key object or a PEM path
    keep_logs: Path | None = None  # copy the stage logs here, success or failure
    export_tolerance_abs: float = 1e-4  # ONNX/TFLite FP32 vs torch, model units, plus 1e-3 relative

    def __post_init__(self) -> None:
        if self.activations not in ("int8", "int16"):
            raise SpecError(f"activations must be 'int8' or 'int16', got {self.activations!r}")
        if self.edgetpu not in ("auto", "off"):
            raise SpecError(f"edgetpu must be 'auto' or 'off', got {self.edgetpu!r}")

    @property
    def quant_precision(self) -> str:
        return "int8" if self.activations == "int8" else "int16x8"


@dataclass
class ExportResult:
    """What an export produced: the bundle path, the manifest written, and per-stage timings."""

    path: Path
    manifest: dict[str, Any]
    stages: list[StageRecord]

    def summary(self) -> dict[str, Any]:
        arts = {}
        for a in self.manifest["artifacts"]:
            if a.get("role", "model") != "model":
                continue
            arts[a["file"]] = {k: a.get(k) for k in ("format", "precision", "size_bytes", "op_total", "macs")}
            arts[a["file"]]["parity"] = a.get("parity")
        return {
            "ok": True,
            "bundle": str(self.path),
            "model": self.manifest["model"],
            "stages": [{"name": s.name, "seconds": round(s.seconds, 3), "ok": s.ok} for s in self.stages],
            "artifacts": arts,
            "edgetpu": self.manifest["parity"].get("edgetpu"),
        }


# --------------------------------------------------------------------------------------------------
# Module loading
# --------------------------------------------------------------------------------------------------


def load_module(target: Any, weights: str | os.PathLike | None = None, factory_kwargs: Mapping[str, Any] | None = None):
    """A torch module from ``package.module:factory`` (called with ``factory_kwargs``) or as given,
    with ``weights`` (safetensors, or a state_dict file read with ``torch.load(weights_only=True)``,
    which refuses arbitrary pickled objects) loaded strictly."""
    try:
        import torch
    except ImportError as exc:
        raise missing_extra("torch", "export", exc) from exc
    if isinstance(target, str):
        if ":" not in target:
            raise SpecError(f"model {target!r}: expected 'package.module:factory'")
        mod_name, attr = target.split(":", 1)
        try:
            factory = getattr(importlib.import_module(mod_name), attr)
        except (ImportError, AttributeError) as exc:
            raise SpecError(f"model {target!r} could not be imported ({exc})") from exc
        module = factory(**dict(factory_kwargs or {}))
    else:
        module = target
    if not isinstance(module, torch.nn.Module):
        raise SpecError(f"model: expected a torch.nn.Module, got {type(module).__name__}")
    if weights is not None:
        path = Path(weights)
        if not path.exists():
            raise SpecError(f"weights file {path} does not exist")
        if path.suffix == ".safetensors":
            try:
                from safetensors.torch import load_file
            except ImportError as exc:
                raise missing_extra("safetensors", "export", exc) from exc
            state = load_file(str(path))
        else:
            try:
                state = torch.load(str(path), map_location="cpu", weights_only=True)
            except Exception as exc:
                raise SpecError(f"weights {path}: not a plain state_dict ({exc}); save with safetensors or torch.save(state_dict)") from exc
        try:
            module.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            raise SpecError(f"weights {path} do not fit {type(module).__name__}: {exc}") from exc
    return module.eval()


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# --------------------------------------------------------------------------------------------------
# The pipeline
# --------------------------------------------------------------------------------------------------


def _to_model_side(spec: ExportSpec, samples: SampleSet) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(normalised in user layout, normalised in module layout) per input."""
    user, module = {}, {}
    for t in spec.inputs:
        x = normalise(samples.inputs[t.name], t.normalisation)
        user[t.name] = x
        perm = t.module_perm
        module[t.name] = x if perm is None else np.ascontiguousarray(np.transpose(x, perm))
    return user, module


def _max_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64)))) if a.size else 0.0


def _check_close(stage: str, what: str, got: list[np.ndarray], ref: list[np.ndarray], spec: ExportSpec, atol: float) -> dict[str, float]:
    out = {}
    for plan, g, r in zip(spec.outputs, got, ref):
        err = _max_err(g, r)
        tol = atol + 1e-3 * float(np.max(np.abs(r)))
        out[plan.name] = err
        if not err <= tol:
            raise StageError(stage, f"{what}: output {plan.name!r} differs by {err:.3g} (model units), tolerance {tol:.3g}. "
                                    "The converted graph does not compute what the module computes: check module_layout "
                                    "in the spec and that forward() is deterministic in eval().")
    return out


def export_bundle(
    model: Any,
    spec: ExportSpec | Mapping[str, Any] | str | os.PathLike,
    calibration: Any,
    out: str | os.PathLike,
    *,
    weights: str | os.PathLike | None = None,
    factory_kwargs: Mapping[str, Any] | None = None,
    evaluation: Any = None,
    options: ExportOptions | None = None,
    progress: Progress | None = None,
    provenance: Mapping[str, Any] | None = None,
    evaluate: Evaluate | None = None,
) -> ExportResult:
    """Export ``model`` (a module, or ``package.module:factory``) to a bundle at ``out``.

    ``calibration``/``evaluation``: a .npy/.npz/.parquet path, an array or a dict of arrays, in
    physical units and the user-facing layout. Without ``evaluation``, the tail ``eval_fraction`` of
    the calibration samples is held back for parity. ``evaluate`` (optional) measures the task
    itself: once the gates pass it is called with ``{artifact file: edge.runtime Model}`` (each
    artifact loaded from the provisional bundle through the device runtime; a call returns reused
    buffers, copy them) and returns a JSON-able dict stored as the manifest's ``training.evaluation``
    (e.g. errors against ground truth per held-out scenario). Raises :class:`SpecError`,
    :class:`CalibrationError`, :class:`TraceError`, :class:`StageError` or :class:`ParityGateError`;
    in every case nothing is written at ``out``.
    """
    options = options or ExportOptions()
    if not isinstance(spec, ExportSpec):
        spec = ExportSpec.from_file(spec) if isinstance(spec, (str, os.PathLike)) else ExportSpec.from_dict(spec)
    out = Path(out)
    if out.suffix != BUNDLE_SUFFIX:
        raise SpecError(f"output {out}: expected a {BUNDLE_SUFFIX} file name")
    out.parent.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda _msg: None)

    # Checks that need no converter, before any work.
    if evaluation is None:
        samples = load_samples(calibration, spec, "calibration", options.min_calibration_samples + options.min_eval_samples)
        calib, evalset = samples.split_tail(options.eval_fraction)
    else:
        calib = load_samples(calibration, spec, "calibration", options.min_calibration_samples)
        evalset = load_samples(evaluation, spec, "evaluation", options.min_eval_samples)
    if len(calib) < options.min_calibration_samples or len(evalset) < options.min_eval_samples:
        raise CalibrationError(f"after holding back the evaluation set: {len(calib)} calibration and {len(evalset)} "
                               f"evaluation samples; need {options.min_calibration_samples} and {options.min_eval_samples}")
    if len(calib) > options.max_calibration_samples:
        pick = np.linspace(0, len(calib) - 1, options.max_calibration_samples).round().astype(int)
        calib = calib.take(pick)
    module = load_module(model, weights, factory_kwargs)

    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.export-", dir=out.parent))
    logdir = tmp / "logs"
    records: list[StageRecord] = []
    try:
        result = _run(module, spec, calib, evalset, out, tmp, logdir, records, options, say, model, weights, provenance,
                      evaluate)
        if options.keep_logs is not None:
            _copy_logs(logdir, Path(options.keep_logs))
        return result
    except BaseException:
        if logdir.exists():
            kept = Path(options.keep_logs) if options.keep_logs is not None else out.with_name(out.name + ".export-logs")
            _copy_logs(logdir, kept)
            say(f"export failed; stage logs kept in {kept}")
        raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _copy_logs(logdir: Path, dest: Path) -> None:
    if dest.exists():
        shutil.rmtree(dest, ignore_errors=True)
    shutil.copytree(logdir, dest)


def _run(module, spec: ExportSpec, calib: SampleSet, evalset: SampleSet, out: Path, tmp: Path, logdir: Path,
         records: list[StageRecord], options: ExportOptions, say: Progress, model_ref: Any, weights: Any,
         provenance: Mapping[str, Any] | None, evaluate: Evaluate | None = None) -> ExportResult:
    qp = options.quant_precision
    cal_user, cal_module = _to_model_side(spec, calib)
    ev_user, ev_module = _to_model_side(spec, evalset)
    parity_extra: dict[str, Any] = {}

    # ---- stage 1: ONNX ------------------------------------------------------------------------
    with stage_log("onnx", logdir, records, say) as rec:
        reference = torch_forward(module, spec, ev_module)  # the trained module, model units
        form = module.export_form() if callable(getattr(module, "export_form", None)) else module
        form.eval()
        if form is not module:
            unrolled = torch_forward(form, spec, ev_module)
            diffs = {p.name: _max_err(u, r) for p, u, r in zip(spec.outputs, unrolled, reference)}
            parity_extra["export_form"] = {"form": type(form).__name__, "vs": type(module).__name__,
                                           "max_abs_model_units": diffs, "samples": len(evalset)}
            _check_close("onnx", f"export form {type(form).__name__} vs the trained module", unrolled, reference, spec,
                         options.export_tolerance_abs)
        onnx_bytes = export_onnx(form, spec, {k: v[:1] for k, v in ev_module.items()}, options.opset)
        onnx_path = tmp / "model.onnx"
        onnx_path.write_bytes(onnx_bytes)
        got = OnnxRaw(onnx_bytes).run_many(ev_module)
        rec.info["onnxruntime_vs_torch_max_abs"] = _check_close("onnx", "onnxruntime vs torch", got, reference, spec,
                                                                options.export_tolerance_abs)
        parity_extra["onnxruntime_vs_torch_max_abs_model_units"] = rec.info["onnxruntime_vs_torch_max_abs"]

    # ---- stage 2: INT8 ONNX -------------------------------------------------------------------
    with stage_log("onnx_int8", logdir, records, say):
        q_path = tmp / f"model_{qp}.onnx"
        q_bytes = quantize_onnx(onnx_path, q_path, cal_module, options.per_channel, options.activations)
        OnnxRaw(q_bytes).run_many({k: v[:2] for k, v in ev_module.items()})  # it loads and runs

    # ---- stage 3: TFLite ----------------------------------------------------------------------
    with stage_log("tflite", logdir, records, say) as rec:
        tfl = convert_tflite(onnx_path, spec, cal_user, tmp / "tflite", options.per_channel, options.activations)
        fp32_map = tflite_bindings(tfl.fp32, spec, tfl.input_perm, tfl.tflite_layout)
        int8_map = tflite_bindings(tfl.int8, spec, tfl.input_perm, tfl.tflite_layout)
        int8_stats = tflite_stats(tfl.int8, activations=options.activations)
        if not int8_stats["integer"]["ok"]:
            raise StageError("tflite", "the quantised TFLite model is not full-integer: "
                             + "; ".join(int8_stats["integer"]["violations"][:8])
                             + ". An op without an integer kernel kept a float (or 64-bit) tensor; express it with other ops in the module.")
        # FP32 TFLite must compute what ONNX computes (catches layout mistakes before quantisation).
        raw = TfliteRaw(tfl.fp32)
        feeds = {}
        for b, t in zip(fp32_map["inputs"], spec.inputs):
            x = ev_user[t.name]
            feeds[b["tensor"]] = x if b["perm"] is None else np.transpose(x, b["perm"])
        n = len(evalset)
        outs = [raw({k: v[i:i + 1] for k, v in feeds.items()}) for i in range(n)]
        got = [np.concatenate([o[b["tensor"]] for o in outs]) for b in fp32_map["outputs"]]
        rec.info["tflite_fp32_vs_torch_max_abs"] = _check_close("tflite", "TFLite FP32 vs torch", got, reference, spec,
                                                                options.export_tolerance_abs)
        rec.info["integer_check"] = int8_stats["integer"]

    # ---- stage 4: EdgeTPU ---------------------------------------------------------------------
    files: dict[str, bytes] = {
        "model.onnx": onnx_bytes,
        f"model_{qp}.onnx": q_bytes,
        "model_fp32.tflite": tfl.fp32,
        f"model_{qp}.tflite": tfl.int8,
    }
    edgetpu_entry = None
    with stage_log("edgetpu", logdir, records, say) as rec:
        report = edgetpu.compatibility_report(tfl.int8)
        files["edgetpu_report.json"] = json.dumps(report, indent=1).encode()
        summary = {k: report[k] for k in ("compatible", "ops_total", "ops_before_first_unsupported", "first_unsupported",
                                          "model_problems", "note")}
        compiler = edgetpu.compiler_path() if options.edgetpu == "auto" else None
        summary["compiler"] = compiler
        if compiler and options.activations == "int8":
            tfl_path = tmp / "model_int8.tflite"
            tfl_path.write_bytes(tfl.int8)
            compiled = edgetpu.compile_edgetpu(tfl_path, tmp / "edgetpu", logdir / "edgetpu_compiler.log")
            files["model_int8_edgetpu.tflite"] = compiled.read_bytes()
            files["edgetpu_compiler.log"] = (logdir / "edgetpu_compiler.log").read_bytes()
            edgetpu_entry = {"file": "model_int8_edgetpu.tflite", "role": "model", "format": "tflite", "precision": "int8",
                             "target": "edgetpu", "tensor_map": int8_map,
                             "parity": {"measured": False, "reason": "needs an EdgeTPU device; the CPU cannot run the custom op"}}
            summary["compiled"] = True
        else:
            summary["compiled"] = False
            summary["reason"] = ("edgetpu_compiler not on PATH (it is x86-64 Debian only; run `edge export` on such a host "
                                 "to bundle a compiled model)" if not compiler else "16-bit activations do not run on the EdgeTPU")
        rec.info.update(summary)
        rec.note(_edgetpu_line(report))

    # ---- manifest skeleton --------------------------------------------------------------------
    artifacts: list[dict[str, Any]] = []
    onnx_map = {
        "inputs": [{"name": t.name, "tensor": t.name, "perm": list(t.module_perm) if t.module_perm else None} for t in spec.inputs],
        "outputs": [{"name": t.name, "tensor": t.name, "perm": None} for t in spec.outputs],
    }
    quant_info = {"per_channel": options.per_channel, "activations": options.activations, "weights": "int8",
                  "calibration_samples": len(calib), "calibration_source": calib.source}
    artifacts.append({"file": "model.onnx", "role": "model", "format": "onnx", "precision": "fp32", "opset": options.opset,
                      "tensor_map": onnx_map, **onnx_stats(onnx_bytes)})
    artifacts.append({"file": f"model_{qp}.onnx", "role": "model", "format": "onnx", "precision": qp, "opset": options.opset,
                      "tensor_map": onnx_map, "quantisation": {"tool": "onnxruntime.quantization.quantize_static",
                                                               "format": "QDQ", "calibration": "MinMax", **quant_info},
                      **onnx_stats(q_bytes)})
    fp32_stats = tflite_stats(tfl.fp32, activations="")
    fp32_stats.pop("integer", None)
    artifacts.append({"file": "model_fp32.tflite", "role": "model", "format": "tflite", "precision": "fp32",
                      "tensor_map": fp32_map, "converter": "onnx2tf -> SavedModel -> TFLiteConverter", **fp32_stats})
    artifacts.append({"file": f"model_{qp}.tflite", "role": "model", "format": "tflite", "precision": qp,
                      "tensor_map": int8_map, "converter": "onnx2tf -> SavedModel -> TFLiteConverter (full integer)",
                      "quantisation": {"tool": "tf.lite.TFLiteConverter", "representative_dataset": "calibration set",
                                       **quant_info},
                      "edgetpu": summary, **int8_stats})
    if edgetpu_entry is not None:
        artifacts.append(edgetpu_entry)
        artifacts.append({"file": "edgetpu_compiler.log", "role": "log", "format": "text"})
    artifacts.append({"file": "edgetpu_report.json", "role": "data", "format": "json"})
    base = {k: v for k, v in spec.manifest_part.items()}
    prov = _provenance(model_ref, weights, calib, evalset, options, provenance)

    # ---- stage 5: parity through the device runtime, on a provisional bundle ------------------
    ref_user = [denormalise(r, t.normalisation) for r, t in zip(reference, spec.outputs)]
    with stage_log("parity", logdir, records, say) as rec:
        provisional = tmp / ("provisional" + BUNDLE_SUFFIX)
        write_bundle(provisional, {**base, "artifacts": artifacts, "provenance": prov}, files)
        failures: list[dict[str, Any]] = []
        parity_by_file: dict[str, Any] = {}
        runners: dict[str, Any] = {}
        for art in artifacts:
            if art.get("role") != "model" or art.get("target") == "edgetpu":
                continue
            run = _runtime_model(provisional, art)
            runners[art["file"]] = run
            preds = _run_user(run, spec, evalset)
            per_output = {}
            for plan, pred, ref in zip(spec.outputs, preds, ref_user):
                if spec.is_classification:
                    m = classification_metrics(pred, ref, evalset.labels)
                else:
                    scale = np.asarray(plan.normalisation.scale) if plan.normalisation is not None else None
                    m = regression_metrics(pred, ref, plan.column_names(), scale)
                    units = _units(spec, plan.name)
                    if units:
                        m["units"] = units
                per_output[plan.name] = m
                failures += check_gates(art["file"], art["precision"], plan, m, options.gates)
            art["parity"] = per_output
            parity_by_file[art["file"]] = per_output
            rec.note(f"{art['file']}: {_parity_line(per_output)}")
        rec.info["failures"] = failures
        coverage = _range_coverage(spec, calib, evalset)
        parity_extra["evaluation_outside_calibration_range"] = coverage
        if failures:
            hint = gate_hint(failures, options.per_channel, options.activations, len(calib))
            clipped = {k: v for k, v in coverage.items() if v["samples"]}
            if clipped:
                hint = ("Quantised inputs clip to the calibration range, and " + "; ".join(
                    f"{v['samples']} of {len(evalset)} evaluation samples of input {k!r} lie outside it "
                    f"(features {v['features']})" for k, v in clipped.items())
                    + ": calibrate on data that covers the whole operating range.\n" + hint)
            raise ParityGateError(failures, hint)

    # ---- stage 5b: the task's own metrics (ground truth), through the device runtime ----------
    if evaluate is not None:
        with stage_log("evaluate", logdir, records, say) as rec:
            task_metrics = evaluate(dict(runners))
            try:
                task_metrics = json.loads(json.dumps(task_metrics))
            except (TypeError, ValueError) as exc:
                raise SpecError(f"evaluate() must return a JSON-able dict (numbers, strings, lists, dicts): {exc}") from exc
            if not isinstance(task_metrics, dict):
                raise SpecError(f"evaluate() must return a dict, got {type(task_metrics).__name__}")
            base["training"] = {**dict(base.get("training") or {}), "evaluation": task_metrics}
            rec.note(f"task metrics for {len(task_metrics)} entries stored in training.evaluation")

    # ---- stage 6: probe, final bundle, read back, move into place -----------------------------
    with stage_log("bundle", logdir, records, say):
        k = min(options.probe_samples, len(evalset))
        probe_set = evalset.take(slice(0, k))
        probe_arrays: dict[str, np.ndarray] = {f"inputs/{t.name}": probe_set.inputs[t.name] for t in spec.inputs}
        tolerance: dict[str, dict[str, float]] = {}
        details = {d["name"]: d for d in TfliteRaw(tfl.int8).outputs}
        steps = {b["name"]: float(details[b["tensor"]]["quantization"][0]) for b in int8_map["outputs"]}
        for file, run in runners.items():
            preds = _run_user(run, spec, probe_set)
            precision = next(a["precision"] for a in artifacts if a["file"] == file)
            tolerance[file] = {}
            for plan, pred in zip(spec.outputs, preds):
                probe_arrays[f"outputs/{file}/{plan.name}"] = pred
                tolerance[file][plan.name] = _probe_tolerance(precision, pred, plan, steps.get(plan.name))
        for plan, ref in zip(spec.outputs, ref_user):
            probe_arrays[f"reference/{plan.name}"] = ref[:k]
        buf = io.BytesIO()
        np.savez(buf, **probe_arrays)
        files["probe.npz"] = buf.getvalue()
        artifacts.append({"file": "probe.npz", "role": "probe", "format": "npz"})
        stage_seconds = {r.name: round(r.seconds, 3) for r in records}
        manifest = {
            **base,
            "artifacts": artifacts,
            "parity": {
                "reference": "the trained torch module (FP32), outputs in output units",
                "evaluation": {"samples": len(evalset), "source": evalset.source,
                               "held_back_from_calibration": True},
                "gates": options.gates.to_dict(),
                "artifacts": parity_by_file,
                "edgetpu": summary,
                **parity_extra,
            },
            "provenance": {**prov, "stage_seconds": stage_seconds},
            "probe": {
                "file": "probe.npz",
                "samples": k,
                "layout": "inputs/<input>: samples stacked on axis 0 in the user-facing layout, physical units; feed "
                          "x[i:i+1]. outputs/<artifact>/<output>: what that artifact gave through edge.runtime at export, "
                          "output units. reference/<output>: the torch module.",
                "tolerance": tolerance,
            },
        }
        final_tmp = tmp / out.name
        write_bundle(final_tmp, manifest, files, signing_key=_signing_key(options.signing_key))
        check = read_bundle(final_tmp)
        _self_test(final_tmp, check, spec, artifacts)
        os.replace(final_tmp, out)
    say(f"[bundle] wrote {out} ({out.stat().st_size} bytes)")
    return ExportResult(out, check.manifest.to_dict(), records)


def _range_coverage(spec: ExportSpec, calib: SampleSet, evalset: SampleSet) -> dict[str, Any]:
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


def _edgetpu_line(report: Mapping[str, Any]) -> str:
    if report["compatible"]:
        return "compatible: every op maps to the EdgeTPU"
    first = report["first_unsupported"]
    if first is None:
        return f"not compatible: {report['model_problems'][0]['reason']}"
    return (f"op #{first['index']} {first['op']} would be the first to run on the CPU "
            f"({first['reason']}); {report['ops_before_first_unsupported']} of {report['ops_total']} ops map")


def _units(spec: ExportSpec, name: str):
    for t in spec.manifest_part.get("outputs", []):
        if t.get("name") == name:
            return t.get("units")
    return None


def _parity_line(per_output: dict[str, Any]) -> str:
    parts = []
    for name, m in per_output.items():
        if m["kind"] == "classification":
            parts.append(f"{name}: agreement {m['argmax_agreement']:.1%}, F1 delta {m['f1_delta']:+.3f}")
        else:
            for col, c in m["columns"].items():
                parts.append(f"{name}[{col}] rmse {c['rmse']:.3g} max {c['max_abs']:.3g}")
    return "; ".join(parts)


def _runtime_model(bundle_path: Path, artifact: Mapping[str, Any]):
    from edge.runtime import load  # the device runtime: the code path that will run on the Pi

    return load(bundle_path, artifact=artifact["file"], num_threads=1)


def _run_user(run, spec: ExportSpec, samples: SampleSet) -> list[np.ndarray]:
    rows = []
    for i in range(len(samples)):
        out = run(*[samples.inputs[t.name][i:i + 1] for t in spec.inputs])
        # The runtime returns its reused output buffers: copy before the next call overwrites them.
        rows.append(tuple(np.array(o, dtype=np.float32) for o in (out if isinstance(out, tuple) else (out,))))
    return [np.concatenate([r[j] for r in rows]) for j in range(len(spec.outputs))]


def _probe_tolerance(precision: str, pred: np.ndarray, plan: TensorPlan, step: float | None) -> float:
    """Allowed |difference| (output units) when the probe is replayed on another machine: FP32 kernels
    differ in summation order; integer kernels may round one step differently (two steps of the
    quantised output tensor allowed, ``step`` being its scale in model units)."""
    if precision == "fp32":
        spread = float(np.max(np.abs(pred))) if pred.size else 1.0
        return 1e-4 + 1e-4 * spread
    norm_scale = max(plan.normalisation.scale) if plan.normalisation is not None else 1.0
    return 2.0 * (step or 1e-3) * norm_scale + 1e-6


def _self_test(path: Path, bundle, spec: ExportSpec, artifacts: list[dict[str, Any]]) -> None:
    """Replay the probe on the final bundle through the runtime, as a device's hot reload will."""
    probe = bundle.probe()
    tol = bundle.manifest.raw["probe"]["tolerance"]
    k = bundle.manifest.raw["probe"]["samples"]
    inputs = SampleSet({t.name: probe[f"inputs/{t.name}"] for t in spec.inputs}, None, "probe")
    for art in artifacts:
        if art.get("role") != "model" or art.get("target") == "edgetpu":
            continue
        preds = _run_user(_runtime_model(path, art), spec, inputs)
        for plan, pred in zip(spec.outputs, preds):
            want = probe[f"outputs/{art['file']}/{plan.name}"]
            err = _max_err(pred, want)
            if err > tol[art["file"]][plan.name]:
                raise StageError("bundle", f"probe replay of {art['file']} output {plan.name!r} on the written bundle differs by "
                                           f"{err:.3g} > {tol[art['file']][plan.name]:.3g} ({k} samples)")


def _signing_key(key):
    if key is None or not isinstance(key, (str, os.PathLike)):
        return key
    from edge.bundle import load_signing_key

    return load_signing_key(key)


def _git_revision() -> str | None:
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        dirty = subprocess.run(["git", "status", "--porcelain"], capture_output=True, text=True, timeout=5,
                               cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if rev.returncode != 0:
        return None
    return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def _versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0], "numpy": np.__version__}
    for name in ("torch", "onnx", "onnxruntime", "onnx2tf", "tensorflow"):
        mod = sys.modules.get(name)
        if mod is None:
            try:
                mod = importlib.import_module(name)
            except ImportError:
                continue
        out[name] = getattr(mod, "__version__", "?")
    return out


def _provenance(model_ref, weights, calib: SampleSet, evalset: SampleSet, options: ExportOptions,
                extra: Mapping[str, Any] | None) -> dict[str, Any]:
    prov: dict[str, Any] = {
        "tool": "edge export",
        "exported_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "git_revision": _git_revision(),
        "module": model_ref if isinstance(model_ref, str) else f"{type(model_ref).__module__}.{type(model_ref).__qualname__}",
        "weights": None if weights is None else {"file": Path(weights).name, "sha256": file_sha256(weights)},
        "calibration": {"source": calib.source, "samples": len(calib)},
        "evaluation": {"source": evalset.source, "samples": len(evalset)},
        "options": {"opset": options.opset, "per_channel": options.per_channel, "activations": options.activations,
                    "eval_fraction": options.eval_fraction},
        "versions": _versions(),
    }
    if extra:
        prov.update(dict(extra))
    return prov
