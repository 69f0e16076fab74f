"""Re-quantise a bundle's INT8 ONNX artifact from the bundle's own FP32 ONNX, without the torch module.

Why: the INT8 ONNX artifact's answers depend on the quantisation scheme and the CPU's integer kernels.
Bundles exported with S8S8 gave their export answers on AVX-512-VNNI and ARM hosts but not on AVX2-only
x86 hosts, where onnxruntime's U8S8 kernel (VPMADDUBSW) saturates, so their probe failed there. The
current scheme (:data:`export.stages.ONNX_INT8_SCHEME`) does not saturate on any kernel. Re-training
would change every artifact and figure; this keeps ``model.onnx``, both TFLite artifacts, the EdgeTPU
report and every other artifact's parity byte for byte, and rebuilds only:

- ``model_int8.onnx`` (quantised over the export's own calibration set, which the recipe regenerates);
- its manifest entry (quantisation scheme, op counts, parity measured through ``edge.runtime`` on the
  export's own evaluation set, against the bundle's FP32 ONNX, which matched torch to
  ``parity.onnxruntime_vs_torch_max_abs_model_units`` at export);
- its probe outputs and tolerance, and ``parity.measured_on``;
- ``provenance.requantised`` (when, the old artifact's sha256, the scheme, the calibration source).

The regenerated evaluation set is checked against the bundle first: the unchanged FP32 ONNX artifact
must reproduce its recorded parity figures, otherwise the data is not the export's own and nothing
is written.

Example (a recipe's ``--requantize BUNDLE`` does this with its own data)::

    requantize_bundle("models/camera_angle_64.edgebundle", calibration, evaluation)
"""

from __future__ import annotations

import copy
import io
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from edge.bundle import Manifest, read_bundle, write_bundle
from export.data import SampleSet
from export.errors import ParityGateError, SpecError, StageError
from export.evaluators import OnnxRaw
from export.parity import check_gates, classification_metrics, parity_line, regression_metrics
from export.pipeline_stages import run_on_samples
from export.spec import ExportSpec, Gates, denormalise, normalise
from export.stages import measured_on, onnx_quantisation_record, quantize_onnx

Progress = Callable[[str], None]
Evaluate = Callable[[Mapping[str, Any]], Mapping[str, Any]]
FP32_ONNX = "model.onnx"
INT8_ONNX = "model_int8.onnx"
#: The unchanged artifact whose recorded parity proves the regenerated evaluation set is the export's.
CHECK_ARTIFACT = "model_int8.tflite"
#: How far its parity on the regenerated set may move from the recorded figure (relative).
DATA_CHECK_RTOL = 0.02


def spec_from_manifest(manifest: Manifest | Mapping[str, Any]) -> ExportSpec:
    """The export spec a bundle was built from: its manifest sections, with each input's module layout
    read back from the FP32 ONNX artifact's tensor map (``perm``: user-facing -> module axes)."""
    raw = manifest.to_dict() if isinstance(manifest, Manifest) else copy.deepcopy(dict(manifest))
    onnx_art = next((a for a in raw.get("artifacts", []) if a.get("file") == FP32_ONNX), None)
    if onnx_art is None:
        raise SpecError(f"the bundle has no {FP32_ONNX}: nothing to quantise from")
    perms = {b["name"]: b.get("perm") for b in onnx_art.get("tensor_map", {}).get("inputs", [])}
    data = {k: raw[k] for k in ("model", "rate_hz", "inputs", "outputs", "training") if k in raw}
    for t in data["inputs"]:
        perm = perms.get(t["name"])
        layout = t.get("layout")
        t["module_layout"] = layout if not perm else "".join(layout[p] for p in perm)
    return ExportSpec.from_dict(data)


def requantize_bundle(path: str | os.PathLike, calibration: SampleSet, evaluation: SampleSet,
                      out: str | os.PathLike | None = None, *, progress: Progress | None = None,
                      per_channel: bool | None = None, evaluate: Evaluate | None = None) -> Path:
    """Rebuild ``path``'s INT8 ONNX artifact with the current scheme (see the module docstring) and
    write the bundle to ``out`` (default: in place, atomically). Returns the path written.

    ``evaluate`` is the recipe's task evaluation (errors against ground truth): given
    ``{"model_int8.onnx": model}`` it returns the entries of the manifest's ``training.evaluation`` to
    replace; without it those entries keep the old artifact's figures and say so.

    Raises :class:`~export.errors.SpecError` when the bundle cannot be re-quantised (no INT8 ONNX,
    16-bit activations, a signed bundle), :class:`~export.errors.StageError` when the evaluation set
    is not the export's own, :class:`~export.errors.ParityGateError` when the new artifact misses the
    bundle's own gates."""
    say = progress or (lambda _m: None)
    path = Path(path)
    out = Path(out) if out is not None else path
    bundle = read_bundle(path)
    raw = bundle.manifest.to_dict()
    art = _int8_onnx_entry(raw, _carries_signature(path))
    spec = spec_from_manifest(raw)
    quant = art.get("quantisation", {})
    per_channel = bool(quant.get("per_channel", True)) if per_channel is None else per_channel
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="requantize-", dir=out.parent) as tmp_name:
        tmp = Path(tmp_name)
        fp32 = bundle.file(FP32_ONNX)
        (tmp / FP32_ONNX).write_bytes(fp32)
        reference = _reference(spec, fp32, evaluation)
        _check_evaluation_is_the_exports(path, raw, spec, reference, evaluation)
        say(f"[requantize] {path.name}: the regenerated evaluation set reproduces {CHECK_ARTIFACT}'s recorded parity")
        clip = quant.get("calibration_clip")  # the export's own clip (ExportOptions.calibration_clip)
        q_bytes = quantize_onnx(tmp / FP32_ONNX, tmp / INT8_ONNX, _model_side(spec, calibration, clip), per_channel)
        files = {name: bundle.file(name) for name in bundle.files}
        files[INT8_ONNX] = q_bytes
        manifest = _requantised_manifest(raw, art, q_bytes, calibration, per_channel)
        provisional = write_bundle(tmp / ("provisional" + path.suffix), manifest, files)
        model = _runtime(provisional)
        per_output, failures = _parity(spec, model, evaluation, reference, Gates.from_dict(raw["parity"].get("gates")))
        say(f"[requantize] {INT8_ONNX}: {parity_line(per_output)}")
        if failures:
            raise ParityGateError(failures, "the re-quantised artifact misses the bundle's own gates")
        _entry(manifest, INT8_ONNX)["parity"] = per_output
        manifest["parity"]["artifacts"][INT8_ONNX] = per_output
        manifest["parity"]["measured_on"] = measured_on()
        _task_metrics(manifest, model, evaluate, say)
        files["probe.npz"] = _probe_with(bundle, spec, model)
        final = write_bundle(tmp / out.name, manifest, files)
        _self_test(final, spec)
        os.replace(final, out)
    say(f"[requantize] wrote {out} in {time.perf_counter() - t0:.1f} s")
    return out


def _carries_signature(path: Path) -> bool:
    import tarfile

    from edge.bundle.manifest import SIGNATURE_NAME

    with tarfile.open(path, mode="r:") as tar:
        return SIGNATURE_NAME in tar.getnames()


def _task_metrics(manifest: dict[str, Any], model, evaluate: Evaluate | None, say: Progress) -> None:
    training = manifest.setdefault("training", {})
    if evaluate is None:
        if training.get("evaluation"):
            training["evaluation_note"] = (f"{INT8_ONNX} was re-quantised without re-running the task evaluation: "
                                           "its entries here are the previous artifact's")
        return
    result = evaluate({INT8_ONNX: model})
    if not isinstance(result, Mapping):
        raise SpecError(f"evaluate() must return a dict of training.evaluation entries, got {type(result).__name__}")
    training["evaluation"] = {**dict(training.get("evaluation") or {}), **json.loads(json.dumps(result))}
    say(f"[requantize] task metrics of {INT8_ONNX} re-measured: {sorted(result)}")


def _int8_onnx_entry(raw: Mapping[str, Any], signed: bool) -> dict[str, Any]:
    if signed:
        raise SpecError("the bundle is signed: re-quantising would void its signature; re-export it with "
                        "`edge export --sign`, or re-quantise the unsigned bundle and sign the result")
    art = next((a for a in raw["artifacts"] if a.get("file") == INT8_ONNX), None)
    if art is None:
        raise SpecError(f"the bundle has no {INT8_ONNX} (16-bit activations keep int8 weights and are not re-quantised)")
    return art


def _model_side(spec: ExportSpec, samples: SampleSet, clip: float | None = None) -> dict[str, np.ndarray]:
    """Normalised, module layout; ``clip``: clipped to ±clip (a calibration set, as the export clipped it)."""
    out = {}
    for t in spec.inputs:
        x = normalise(samples.inputs[t.name], t.normalisation)
        if clip is not None:
            x = np.clip(x, -clip, clip)
        out[t.name] = x if t.module_perm is None else np.ascontiguousarray(np.transpose(x, t.module_perm))
    return out


def _reference(spec: ExportSpec, fp32_onnx: bytes, samples: SampleSet) -> list[np.ndarray]:
    """The FP32 ONNX artifact's outputs (output units) on ``samples``: the parity reference here."""
    got = OnnxRaw(fp32_onnx).run_many(_model_side(spec, samples))
    return [denormalise(g, t.normalisation) for g, t in zip(got, spec.outputs, strict=True)]


def _check_evaluation_is_the_exports(path: Path, raw: Mapping[str, Any], spec: ExportSpec,
                                     reference: list[np.ndarray], evaluation: SampleSet) -> None:
    """The regenerated evaluation set must be the export's own: the unchanged INT8 TFLite artifact,
    measured against the FP32 ONNX (which matched torch to about 1e-6 at export), must reproduce the
    parity recorded for it against torch: each column's RMSE (regression), or the argmax agreement and
    the largest logit difference (classification), within :data:`DATA_CHECK_RTOL`."""
    recorded = raw["parity"]["artifacts"].get(CHECK_ARTIFACT)
    samples = raw["parity"].get("evaluation", {}).get("samples")
    if recorded is None or samples != len(evaluation):
        raise StageError("requantize", f"the evaluation set has {len(evaluation)} samples, the export's had {samples} "
                                       f"(parity of {CHECK_ARTIFACT} recorded: {recorded is not None}): regenerate it "
                                       "with the recipe's own settings")
    from edge.runtime import load

    now, _ = _parity(spec, load(path, artifact=CHECK_ARTIFACT, num_threads=1), evaluation, reference, None)
    for plan in spec.outputs:
        was, got = recorded[plan.name], now[plan.name]
        if was["kind"] == "classification":
            pairs = [("argmax_agreement", was["argmax_agreement"], got["argmax_agreement"], 2.0 / len(evaluation)),
                     ("logit_max_abs", was["logit_max_abs"], got["logit_max_abs"],
                      DATA_CHECK_RTOL * was["logit_max_abs"])]
        else:
            pairs = [(f"{name} rmse", was["columns"][name]["rmse"], got["columns"][name]["rmse"],
                      DATA_CHECK_RTOL * was["columns"][name]["rmse"] + 1e-12) for name in plan.column_names()]
        for what, want, have, tol in pairs:
            if abs(have - want) > tol:
                raise StageError("requantize", f"{CHECK_ARTIFACT} output {plan.name} {what}: {have:.6g} on the "
                                               f"regenerated evaluation set, {want:.6g} at export: it is not the "
                                               "export's data (other recipe settings, seed or renderer?)")


def _requantised_manifest(raw: Mapping[str, Any], art: Mapping[str, Any], q_bytes: bytes, calibration: SampleSet,
                          per_channel: bool) -> dict[str, Any]:
    from export.graph_stats import onnx_stats

    manifest = copy.deepcopy(dict(raw))
    entry = _entry(manifest, INT8_ONNX)
    old_sha = entry.get("sha256")
    entry.update(onnx_stats(q_bytes))
    entry["quantisation"] = {**dict(art.get("quantisation", {})), "per_channel": per_channel,
                             "calibration_samples": len(calibration), "calibration_source": calibration.source,
                             **onnx_quantisation_record("int8")}
    entry.pop("parity", None)
    manifest["provenance"] = {**dict(manifest.get("provenance", {})), "requantised": {
        "artifact": INT8_ONNX, "at_unix_s": round(time.time()), "previous_sha256": old_sha,
        "scheme": onnx_quantisation_record("int8")["scheme"], "tool": "export.requantize",
        "reference": f"{FP32_ONNX} (the torch module is not part of a bundle)"}}
    return manifest


def _entry(manifest: Mapping[str, Any], file: str) -> dict[str, Any]:
    return next(a for a in manifest["artifacts"] if a.get("file") == file)


def _runtime(bundle_path: Path):
    from edge.runtime import load

    return load(bundle_path, artifact=INT8_ONNX, num_threads=1)


def _parity(spec: ExportSpec, model, evaluation: SampleSet, reference: list[np.ndarray],
            gates: Gates | None) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    per_output, failures = {}, []
    for plan, pred, ref in zip(spec.outputs, run_on_samples(model, spec, evaluation), reference, strict=True):
        if spec.is_classification:
            m = classification_metrics(pred, ref, evaluation.labels)
        else:
            scale = np.asarray(plan.normalisation.scale) if plan.normalisation is not None else None
            m = regression_metrics(pred, ref, plan.column_names(), scale)
        per_output[plan.name] = m
        if gates is not None:
            failures += check_gates(INT8_ONNX, "int8", plan, m, gates)
    return per_output, failures


def _probe_with(bundle, spec: ExportSpec, model) -> bytes:
    """The bundle's probe with the new artifact's outputs on the same inputs. Its tolerance stays as
    recorded: two steps of the quantised output, the rule the export uses for every INT8 artifact."""
    probe = dict(bundle.probe() or {})
    inputs = SampleSet({t.name: probe[f"inputs/{t.name}"] for t in spec.inputs}, None, "probe")
    for plan, pred in zip(spec.outputs, run_on_samples(model, spec, inputs), strict=True):
        probe[f"outputs/{INT8_ONNX}/{plan.name}"] = pred
    buf = io.BytesIO()
    np.savez(buf, **probe)
    return buf.getvalue()


def _self_test(path: Path, spec: ExportSpec) -> None:
    """Every CPU artifact of the written bundle replays its probe, as a device's hot reload will."""
    from edge.deploy.probe import probe_check
    from edge.runtime import load

    bundle = read_bundle(path)
    for art in bundle.manifest.models:
        if art.raw.get("target") == "edgetpu":
            continue
        result = probe_check(load(bundle, artifact=art.file, num_threads=1))
        if not result.passed:
            raise StageError("requantize", f"probe replay of {art.file} on the written bundle failed: {result}")
