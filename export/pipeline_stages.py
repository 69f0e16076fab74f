"""The export pipeline's stages, one function each, over one :class:`ExportRun` state.

:mod:`export.pipeline` is the front (options, result, :func:`~export.pipeline.export_bundle`) and
lists these stages in order; :mod:`export.stages` holds the per-tool primitives they call (torch ->
ONNX, ONNX quantisation, onnx2tf/TFLite conversion, stage logging). Each stage reads what earlier
stages left on the :class:`ExportRun`, checks its own result and leaves its output there for the
next; each runs inside :func:`~export.stages.stage_log`, so its output lands in its log and a crash
becomes a :class:`~export.errors.StageError` naming it:

``stage_onnx`` -> ``stage_onnx_int8`` -> ``stage_tflite`` -> ``stage_edgetpu`` -> ``manifest_skeleton``
(no log: the artifact entries) -> ``stage_parity`` -> ``stage_task_metrics`` (with ``evaluate=``) ->
``stage_bundle`` (probe, final bundle, read back, moved into place).

Example::

    run = ExportRun(module, spec, calib, evalset, options, tmp, print)
    for stage in (stage_onnx, stage_onnx_int8, stage_tflite, stage_edgetpu, manifest_skeleton, stage_parity):
        stage(run)
"""

from __future__ import annotations

import io
import json
import os
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping

import numpy as np

from edge.bundle import BUNDLE_SUFFIX, read_bundle, write_bundle
from edge.runtime.envelope import fit_envelope
from export import edgetpu
from export.data import SampleSet
from export.errors import ParityGateError, SpecError, StageError
from export.evaluators import OnnxRaw, TfliteRaw
from export.graph_stats import onnx_stats, tflite_stats
from export.parity import (
    check_gates,
    classification_metrics,
    gate_hint,
    parity_line,
    range_coverage,
    regression_metrics,
)
from export.provenance import export_provenance
from export.spec import ExportSpec, TensorPlan, denormalise, normalise
from export.stages import (
    StageRecord,
    TfliteResult,
    convert_tflite,
    export_onnx,
    measured_on,
    onnx_quantisation_record,
    quantize_onnx,
    stage_log,
    tflite_bindings,
    torch_forward,
)

if TYPE_CHECKING:  # the options live with the pipeline's front, which imports this module
    from export.pipeline import ExportOptions

Progress = Callable[[str], None]
Evaluate = Callable[[Mapping[str, Any]], Mapping[str, Any]]


@dataclass
class ExportRun:
    """One export in progress: what goes in (the first fields) and what each stage hands to the next.

    Sample sets are in physical units and the user-facing layout; ``*_user`` / ``*_module`` are the
    same normalised, in the user's and in the module's layout. ``reference`` is the trained module's
    output on the evaluation set in model (normalised) units, ``reference_user`` in output units."""

    module: Any
    spec: ExportSpec
    calib: SampleSet
    evalset: SampleSet
    options: ExportOptions
    tmp: Path                                    # the export's temporary directory, beside the output
    say: Progress
    model_ref: Any = None                        # the model as the caller named it (provenance)
    weights: str | os.PathLike | None = None
    extra_provenance: Mapping[str, Any] | None = None
    evaluate: Evaluate | None = None
    records: list[StageRecord] = field(default_factory=list)
    # stage onnx
    reference: list[np.ndarray] = field(default_factory=list)
    parity_extra: dict[str, Any] = field(default_factory=dict)  # joins the manifest's "parity"
    onnx_bytes: bytes = b""
    # stage onnx_int8
    q_bytes: bytes = b""
    # stage tflite
    tfl: TfliteResult | None = None
    fp32_map: dict[str, list[dict]] = field(default_factory=dict)
    int8_map: dict[str, list[dict]] = field(default_factory=dict)
    int8_stats: dict[str, Any] = field(default_factory=dict)
    # stage edgetpu
    files: dict[str, bytes] = field(default_factory=dict)  # bundle member name -> contents
    edgetpu_summary: dict[str, Any] = field(default_factory=dict)
    edgetpu_entry: dict[str, Any] | None = None
    # manifest skeleton
    artifacts: list[dict[str, Any]] = field(default_factory=list)
    base: dict[str, Any] = field(default_factory=dict)  # the spec's manifest part
    provenance: dict[str, Any] = field(default_factory=dict)
    # stage parity
    reference_user: list[np.ndarray] = field(default_factory=list)
    runners: dict[str, Any] = field(default_factory=dict)  # artifact file -> edge.runtime model
    parity_by_file: dict[str, Any] = field(default_factory=dict)
    # stage bundle
    bundle: Any = None  # the final bundle, read back

    def __post_init__(self) -> None:
        self.cal_user, self.cal_module = _to_model_side(self.spec, self.calib, self.options.calibration_clip)
        self.ev_user, self.ev_module = _to_model_side(self.spec, self.evalset)

    @property
    def logdir(self) -> Path:
        return self.tmp / "logs"

    @property
    def qp(self) -> str:
        """The quantised artifacts' precision: ``int8`` or ``int16x8``."""
        return self.options.quant_precision

    def stage(self, name: str) -> AbstractContextManager[StageRecord]:
        return stage_log(name, self.logdir, self.records, self.say)


# --------------------------------------------------------------------------------------------------
# The stages
# --------------------------------------------------------------------------------------------------


def stage_onnx(run: ExportRun) -> None:
    """The module's export form (its parity with the trained module measured first) -> ONNX, checked
    with onnxruntime against torch."""
    spec, options = run.spec, run.options
    with run.stage("onnx") as rec:
        run.reference = torch_forward(run.module, spec, run.ev_module)  # the trained module, model units
        form = run.module.export_form() if callable(getattr(run.module, "export_form", None)) else run.module
        form.eval()
        if form is not run.module:
            unrolled = torch_forward(form, spec, run.ev_module)
            diffs = {p.name: _max_err(u, r) for p, u, r in zip(spec.outputs, unrolled, run.reference, strict=True)}
            run.parity_extra["export_form"] = {"form": type(form).__name__, "vs": type(run.module).__name__,
                                               "max_abs_model_units": diffs, "samples": len(run.evalset)}
            _check_close("onnx", f"export form {type(form).__name__} vs the trained module", unrolled, run.reference,
                         spec, options.export_tolerance_abs)
        run.onnx_bytes = export_onnx(form, spec, {k: v[:1] for k, v in run.ev_module.items()}, options.opset)
        (run.tmp / "model.onnx").write_bytes(run.onnx_bytes)
        got = OnnxRaw(run.onnx_bytes).run_many(run.ev_module)
        rec.info["onnxruntime_vs_torch_max_abs"] = _check_close("onnx", "onnxruntime vs torch", got, run.reference,
                                                                spec, options.export_tolerance_abs)
        run.parity_extra["onnxruntime_vs_torch_max_abs_model_units"] = rec.info["onnxruntime_vs_torch_max_abs"]


def stage_onnx_int8(run: ExportRun) -> None:
    """Static QDQ quantisation of the ONNX model over the calibration set; the result must load and run."""
    with run.stage("onnx_int8"):
        run.q_bytes = quantize_onnx(run.tmp / "model.onnx", run.tmp / f"model_{run.qp}.onnx", run.cal_module,
                                    run.options.per_channel, run.options.activations)
        OnnxRaw(run.q_bytes).run_many({k: v[:2] for k, v in run.ev_module.items()})  # it loads and runs


def stage_tflite(run: ExportRun) -> None:
    """FP32 and full-integer TFLite; the integer one proved integer op by op, the FP32 one checked
    against torch (which catches layout mistakes before quantisation)."""
    spec, options = run.spec, run.options
    with run.stage("tflite") as rec:
        tfl = run.tfl = convert_tflite(run.tmp / "model.onnx", spec, run.cal_user, run.tmp / "tflite",
                                       options.per_channel, options.activations)
        run.fp32_map = tflite_bindings(tfl.fp32, spec, tfl.input_perm, tfl.tflite_layout)
        run.int8_map = tflite_bindings(tfl.int8, spec, tfl.input_perm, tfl.tflite_layout)
        run.int8_stats = tflite_stats(tfl.int8, activations=options.activations)
        if not run.int8_stats["integer"]["ok"]:
            raise StageError("tflite", "the quantised TFLite model is not full-integer: "
                             + "; ".join(run.int8_stats["integer"]["violations"][:8])
                             + ". An op without an integer kernel kept a float (or 64-bit) tensor; "
                               "express it with other ops in the module.")
        raw = TfliteRaw(tfl.fp32)
        feeds = {}
        for b, t in zip(run.fp32_map["inputs"], spec.inputs, strict=True):
            x = run.ev_user[t.name]
            feeds[b["tensor"]] = x if b["perm"] is None else np.transpose(x, b["perm"])
        outs = [raw({k: v[i:i + 1] for k, v in feeds.items()}) for i in range(len(run.evalset))]
        got = [np.concatenate([o[b["tensor"]] for o in outs]) for b in run.fp32_map["outputs"]]
        rec.info["tflite_fp32_vs_torch_max_abs"] = _check_close("tflite", "TFLite FP32 vs torch", got, run.reference,
                                                                spec, options.export_tolerance_abs)
        rec.info["integer_check"] = run.int8_stats["integer"]


def stage_edgetpu(run: ExportRun) -> None:
    """The EdgeTPU compatibility report (always) and, with ``edgetpu_compiler`` on PATH and 8-bit
    activations, the compiled model and its log."""
    qp, tfl = run.qp, run.tfl
    run.files = {"model.onnx": run.onnx_bytes, f"model_{qp}.onnx": run.q_bytes, "model_fp32.tflite": tfl.fp32,
                 f"model_{qp}.tflite": tfl.int8}
    with run.stage("edgetpu") as rec:
        report = edgetpu.compatibility_report(tfl.int8)
        run.files["edgetpu_report.json"] = json.dumps(report, indent=1).encode()
        summary = run.edgetpu_summary = {k: report[k] for k in ("compatible", "ops_total",
                                                                "ops_before_first_unsupported", "first_unsupported",
                                                                "model_problems", "note")}
        compiler = edgetpu.compiler_path() if run.options.edgetpu == "auto" else None
        summary["compiler"] = compiler
        if compiler and run.options.activations == "int8":
            tfl_path = run.tmp / "model_int8.tflite"
            tfl_path.write_bytes(tfl.int8)
            log = run.logdir / "edgetpu_compiler.log"
            compiled = edgetpu.compile_edgetpu(tfl_path, run.tmp / "edgetpu", log)
            run.files["model_int8_edgetpu.tflite"] = compiled.read_bytes()
            run.files["edgetpu_compiler.log"] = log.read_bytes()
            run.edgetpu_entry = {"file": "model_int8_edgetpu.tflite", "role": "model", "format": "tflite",
                                 "precision": "int8", "target": "edgetpu", "tensor_map": run.int8_map,
                                 "parity": {"measured": False,
                                            "reason": "needs an EdgeTPU device; the CPU cannot run the custom op"}}
            summary["compiled"] = True
        else:
            summary["compiled"] = False
            summary["reason"] = ("edgetpu_compiler not on PATH (it is x86-64 Debian only; run `edge export` on such a "
                                 "host to bundle a compiled model)" if not compiler
                                 else "16-bit activations do not run on the EdgeTPU")
        rec.info.update(summary)
        rec.note(edgetpu.report_line(report))


def manifest_skeleton(run: ExportRun) -> None:
    """The artifact entries (format, precision, tensor map, quantisation, sizes, op counts, MACs), the
    spec's manifest part and the provenance; parity and the probe are added by later stages."""
    spec, options, calib, qp = run.spec, run.options, run.calib, run.qp
    onnx_map = {
        "inputs": [{"name": t.name, "tensor": t.name, "perm": list(t.module_perm) if t.module_perm else None}
                   for t in spec.inputs],
        "outputs": [{"name": t.name, "tensor": t.name, "perm": None} for t in spec.outputs],
    }
    quant_info = {"per_channel": options.per_channel, "activations": options.activations, "weights": "int8",
                  "calibration_samples": len(calib), "calibration_source": calib.source,
                  **({} if options.calibration_clip is None else {"calibration_clip": options.calibration_clip})}
    onnx_quant = {**quant_info, **onnx_quantisation_record(options.activations)}
    fp32_stats = tflite_stats(run.tfl.fp32, activations="")
    fp32_stats.pop("integer", None)
    run.artifacts = [
        {"file": "model.onnx", "role": "model", "format": "onnx", "precision": "fp32", "opset": options.opset,
         "tensor_map": onnx_map, **onnx_stats(run.onnx_bytes)},
        {"file": f"model_{qp}.onnx", "role": "model", "format": "onnx", "precision": qp, "opset": options.opset,
         "tensor_map": onnx_map, "quantisation": {"tool": "onnxruntime.quantization.quantize_static", "format": "QDQ",
                                                  "calibration": "MinMax", **onnx_quant},
         **onnx_stats(run.q_bytes)},
        {"file": "model_fp32.tflite", "role": "model", "format": "tflite", "precision": "fp32",
         "tensor_map": run.fp32_map, "converter": "onnx2tf -> SavedModel -> TFLiteConverter", **fp32_stats},
        {"file": f"model_{qp}.tflite", "role": "model", "format": "tflite", "precision": qp,
         "tensor_map": run.int8_map, "converter": "onnx2tf -> SavedModel -> TFLiteConverter (full integer)",
         "quantisation": {"tool": "tf.lite.TFLiteConverter", "representative_dataset": "calibration set", **quant_info},
         "edgetpu": run.edgetpu_summary, **run.int8_stats},
    ]
    if run.edgetpu_entry is not None:
        run.artifacts.append(run.edgetpu_entry)
        run.artifacts.append({"file": "edgetpu_compiler.log", "role": "log", "format": "text"})
    run.artifacts.append({"file": "edgetpu_report.json", "role": "data", "format": "json"})
    run.base = dict(spec.manifest_part)
    run.base["inputs"] = [{**t, "training_range": _training_range(calib.inputs[t["name"]]),
                           **_envelope(t, calib.inputs[t["name"]])} for t in run.base["inputs"]]
    run.provenance = export_provenance(run.model_ref, run.weights, calib, run.evalset, options, run.extra_provenance)


def stage_parity(run: ExportRun) -> None:
    """Every CPU artifact of a provisional bundle run through ``edge.runtime.load`` (the device's code
    path) on the evaluation set; metrics in output units against torch; a gate miss raises
    :class:`~export.errors.ParityGateError` with a hint."""
    spec, evalset = run.spec, run.evalset
    run.reference_user = [denormalise(r, t.normalisation) for r, t in zip(run.reference, spec.outputs, strict=True)]
    with run.stage("parity") as rec:
        provisional = run.tmp / ("provisional" + BUNDLE_SUFFIX)
        write_bundle(provisional, {**run.base, "artifacts": run.artifacts, "provenance": run.provenance}, run.files)
        failures: list[dict[str, Any]] = []
        for art in _cpu_models(run.artifacts):
            model = _runtime_model(provisional, art)
            run.runners[art["file"]] = model
            preds = run_on_samples(model, spec, evalset)
            per_output = {}
            for plan, pred, ref in zip(spec.outputs, preds, run.reference_user, strict=True):
                if spec.is_classification:
                    m = classification_metrics(pred, ref, evalset.labels)
                else:
                    scale = np.asarray(plan.normalisation.scale) if plan.normalisation is not None else None
                    m = regression_metrics(pred, ref, plan.column_names(), scale)
                    units = _units(spec, plan.name)
                    if units:
                        m["units"] = units
                per_output[plan.name] = m
                failures += check_gates(art["file"], art["precision"], plan, m, run.options.gates)
            art["parity"] = per_output
            run.parity_by_file[art["file"]] = per_output
            rec.note(f"{art['file']}: {parity_line(per_output)}")
        rec.info["failures"] = failures
        run.parity_extra["measured_on"] = measured_on()
        coverage = range_coverage(spec, run.calib, evalset)
        run.parity_extra["evaluation_outside_calibration_range"] = coverage
        if failures:
            raise ParityGateError(failures, _gate_failure_hint(run, failures, coverage))


def stage_task_metrics(run: ExportRun) -> None:
    """The task's own metrics (``evaluate(models)``, e.g. errors against ground truth), measured on the
    runtime models of the parity stage, stored as the manifest's ``training.evaluation``."""
    with run.stage("evaluate") as rec:
        task_metrics = run.evaluate(dict(run.runners))
        try:
            task_metrics = json.loads(json.dumps(task_metrics))
        except (TypeError, ValueError) as exc:
            raise SpecError(f"evaluate() must return a JSON-able dict (numbers, strings, lists, dicts): {exc}") from exc
        if not isinstance(task_metrics, dict):
            raise SpecError(f"evaluate() must return a dict, got {type(task_metrics).__name__}")
        run.base["training"] = {**dict(run.base.get("training") or {}), "evaluation": task_metrics}
        rec.note(f"task metrics for {len(task_metrics)} entries stored in training.evaluation")


def stage_bundle(run: ExportRun, out: Path) -> None:
    """The probe, the final manifest and bundle written in the temporary directory, read back, its
    probe replayed through the runtime, then moved to ``out``."""
    with run.stage("bundle"):
        k, tolerance = _add_probe(run)
        run.artifacts.append({"file": "probe.npz", "role": "probe", "format": "npz"})
        manifest = _final_manifest(run, k, tolerance)
        final_tmp = run.tmp / out.name
        write_bundle(final_tmp, manifest, run.files, signing_key=_signing_key(run.options.signing_key))
        run.bundle = read_bundle(final_tmp)
        _self_test(final_tmp, run.bundle, run.spec, run.artifacts)
        os.replace(final_tmp, out)


# --------------------------------------------------------------------------------------------------
# What the stages share
# --------------------------------------------------------------------------------------------------


def _to_model_side(spec: ExportSpec, samples: SampleSet,
                   clip: float | None = None) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(normalised in user layout, normalised in module layout) per input; ``clip``: normalised values
    clipped to ±clip (the quantisers' calibration, :attr:`ExportOptions.calibration_clip`)."""
    user, module = {}, {}
    for t in spec.inputs:
        x = normalise(samples.inputs[t.name], t.normalisation)
        if clip is not None:
            x = np.clip(x, -clip, clip)
        user[t.name] = x
        perm = t.module_perm
        module[t.name] = x if perm is None else np.ascontiguousarray(np.transpose(x, perm))
    return user, module


def _max_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64)))) if a.size else 0.0


def _check_close(stage: str, what: str, got: list[np.ndarray], ref: list[np.ndarray], spec: ExportSpec,
                 atol: float) -> dict[str, float]:
    out = {}
    for plan, g, r in zip(spec.outputs, got, ref, strict=True):
        err = _max_err(g, r)
        tol = atol + 1e-3 * float(np.max(np.abs(r)))
        out[plan.name] = err
        if not err <= tol:
            raise StageError(stage, f"{what}: output {plan.name!r} differs by {err:.3g} (model units), tolerance "
                                    f"{tol:.3g}. The converted graph does not compute what the module computes: check "
                                    "module_layout in the spec and that forward() is deterministic in eval().")
    return out


def _training_range(samples: np.ndarray) -> dict[str, Any]:
    """Per feature of the last axis: the calibration set's min and max in physical units, the range the
    device's range guard (:mod:`edge.runtime.range_guard`) holds inputs to."""
    flat = np.asarray(samples, dtype=np.float64).reshape(-1, samples.shape[-1])
    return {"min": [float(v) for v in flat.min(axis=0)], "max": [float(v) for v in flat.max(axis=0)],
            "source": "calibration set (drawn from the training data)"}


#: Inputs wider than this get no envelope (a k x k whitening matrix in the manifest; images are not windows).
ENVELOPE_MAX_FEATURES = 128


def _envelope(entry: Mapping[str, Any], samples: np.ndarray) -> dict[str, Any]:
    """``{"envelope": ...}`` for an input of layout NC or NTC whose rows are up to :data:`ENVELOPE_MAX_FEATURES`
    wide: the Mahalanobis envelope of the calibration set's rows (:func:`edge.runtime.envelope.fit_envelope`),
    which the device checks input windows against; ``{}`` for other inputs (images)."""
    shape = entry.get("shape") or []
    rank_layout = {2: "NC", 3: "NTC"}.get(len(shape))
    if rank_layout is None or entry.get("layout", rank_layout) != rank_layout or not 1 <= int(shape[-1]) <= ENVELOPE_MAX_FEATURES:
        return {}
    return {"envelope": fit_envelope(samples, source="calibration set (drawn from the training data)")}


def _cpu_models(artifacts: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The model artifacts this machine can run (the EdgeTPU's compiled model needs the device)."""
    return [a for a in artifacts if a.get("role") == "model" and a.get("target") != "edgetpu"]


def _gate_failure_hint(run: ExportRun, failures: list[dict[str, Any]], coverage: Mapping[str, Any]) -> str:
    hint = gate_hint(failures, run.options.per_channel, run.options.activations, len(run.calib))
    clipped = {k: v for k, v in coverage.items() if v["samples"]}
    if clipped:
        hint = ("Quantised inputs clip to the calibration range, and " + "; ".join(
            f"{v['samples']} of {len(run.evalset)} evaluation samples of input {k!r} lie outside it "
            f"(features {v['features']})" for k, v in clipped.items())
            + ": calibrate on data that covers the whole operating range.\n" + hint)
    return hint


def _add_probe(run: ExportRun) -> tuple[int, dict[str, dict[str, float]]]:
    """``probe.npz`` into the bundle's files: the first evaluation samples, what each runtime model
    gave for them and torch's reference. Returns (samples, tolerance per artifact and output)."""
    spec = run.spec
    k = min(run.options.probe_samples, len(run.evalset))
    probe_set = run.evalset.take(slice(0, k))
    probe_arrays: dict[str, np.ndarray] = {f"inputs/{t.name}": probe_set.inputs[t.name] for t in spec.inputs}
    tolerance: dict[str, dict[str, float]] = {}
    details = {d["name"]: d for d in TfliteRaw(run.tfl.int8).outputs}
    steps = {b["name"]: float(details[b["tensor"]]["quantization"][0]) for b in run.int8_map["outputs"]}
    for file, model in run.runners.items():
        preds = run_on_samples(model, spec, probe_set)
        precision = next(a["precision"] for a in run.artifacts if a["file"] == file)
        tolerance[file] = {}
        for plan, pred in zip(spec.outputs, preds, strict=True):
            probe_arrays[f"outputs/{file}/{plan.name}"] = pred
            tolerance[file][plan.name] = _probe_tolerance(precision, pred, plan, steps.get(plan.name))
    for plan, ref in zip(spec.outputs, run.reference_user, strict=True):
        probe_arrays[f"reference/{plan.name}"] = ref[:k]
    buf = io.BytesIO()
    np.savez(buf, **probe_arrays)
    run.files["probe.npz"] = buf.getvalue()
    return k, tolerance


def _final_manifest(run: ExportRun, k: int, tolerance: dict[str, dict[str, float]]) -> dict[str, Any]:
    stage_seconds = {r.name: round(r.seconds, 3) for r in run.records}
    return {
        **run.base,
        "artifacts": run.artifacts,
        "parity": {
            "reference": "the trained torch module (FP32), outputs in output units",
            "evaluation": {"samples": len(run.evalset), "source": run.evalset.source,
                           "held_back_from_calibration": True},
            "gates": run.options.gates.to_dict(),
            "artifacts": run.parity_by_file,
            "edgetpu": run.edgetpu_summary,
            **run.parity_extra,
        },
        "provenance": {**run.provenance, "stage_seconds": stage_seconds},
        "probe": {
            "file": "probe.npz",
            "samples": k,
            "layout": "inputs/<input>: samples stacked on axis 0 in the user-facing layout, physical units; feed "
                      "x[i:i+1]. outputs/<artifact>/<output>: what that artifact gave through edge.runtime at export, "
                      "output units. reference/<output>: the torch module.",
            "tolerance": tolerance,
        },
    }


def _units(spec: ExportSpec, name: str):
    for t in spec.manifest_part.get("outputs", []):
        if t.get("name") == name:
            return t.get("units")
    return None


def _runtime_model(bundle_path: Path, artifact: Mapping[str, Any]):
    from edge.runtime import load  # the device runtime: the code path that will run on the Pi

    return load(bundle_path, artifact=artifact["file"], num_threads=1)


def run_on_samples(run, spec: ExportSpec, samples: SampleSet) -> list[np.ndarray]:
    """``run`` (a runtime model) over ``samples`` one at a time, as the device calls it; outputs stacked."""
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
    for art in _cpu_models(artifacts):
        preds = run_on_samples(_runtime_model(path, art), spec, inputs)
        for plan, pred in zip(spec.outputs, preds, strict=True):
            want = probe[f"outputs/{art['file']}/{plan.name}"]
            err = _max_err(pred, want)
            if err > tol[art["file"]][plan.name]:
                raise StageError("bundle", f"probe replay of {art['file']} output {plan.name!r} on the written bundle "
                                           f"differs by {err:.3g} > {tol[art['file']][plan.name]:.3g} ({k} samples)")


def _signing_key(key):
    if key is None or not isinstance(key, (str, os.PathLike)):
        return key
    from edge.bundle import load_signing_key

    return load_signing_key(key)
